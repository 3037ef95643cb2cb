"""The ``gridswarm`` command: one verb per job. Every verb that produces numbers has ``--json``.

Scenario arguments accept a path or a shipped name (``ieee69``, ``ch3_case1``...); see
``plant.scenario.resolve_scenario``. Bad input exits with status 2 and a message naming the file,
line and field at fault.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from gridswarm.scenario import SOLVERS


def _load(name: str):
    from gridswarm.scenario import load_scenario, resolve_scenario

    return load_scenario(resolve_scenario(name))


def _powerflow(args) -> int:
    from gridswarm.plant import powerflow

    system = _load(args.scenario).system
    if args.slack_only:
        system = powerflow.slack_only(system)
    result = powerflow.solve(system)
    rep = powerflow.report(system, result)
    if args.json:
        print(json.dumps(rep, indent=1))
        return 0 if result.converged else 1
    print(f"{system.name}: {'converged' if result.converged else 'NOT converged'} in {rep['iterations']} iterations")
    print(f"losses {rep['losses_kw']:.3f} kW, {rep['losses_kvar']:.3f} kvar")
    for src in rep["sources"]:
        print(f"  {src.get('name', ''):>8} bus {src['bus']:>3}: {src['p_kw']:10.3f} kW {src['q_kvar']:10.3f} kvar")
    vm = np.array([b["vm_pu"] for b in rep["buses"]])
    k = int(np.argmin(vm))
    print(f"  min |V| = {vm[k]:.5f} pu at bus {rep['buses'][k]['bus']}")
    return 0 if result.converged else 1


def _simulate(args) -> int:
    from gridswarm.plant.model import Model
    from gridswarm.plant.simulate import simulate

    sc = _load(args.scenario)
    duration = args.duration if args.duration is not None else sc.run.duration
    step = args.step if args.step is not None else sc.run.step
    solver = args.solver or sc.run.solver
    model = Model(sc.system)
    x0 = model.initial_state()
    # deviation from the power flow's steady state (a rigid rotation if it runs below 1 pu)
    f0 = float(np.max(np.abs(model.rhs(0.0, x0) - model.rest_derivative(x0))))
    events = [e for e in sc.events if e.t <= duration]
    traj = simulate(model, duration, step, solver, events, record_every=sc.run.record_every, x0=x0)
    files = []
    if args.out:
        files.append(str(traj.save(args.out)))
    if args.plot:
        files.append(str(traj.plot(args.plot)))
    final = {label: dict(traj.series(g, sfx)) for label, g, sfx in (("freq_pu", "freq", "freq"), ("p_pu", "p_f", "p"),
                                                                     ("q_pu", "q_f", "q"), ("v_pu", "v", "v"))}
    final = {label: {name: float(y[-1]) for name, y in series.items()} for label, series in final.items()}
    summary = dict(states=model.n, duration_s=duration, wall_s=traj.meta["wall_s"], rtf=traj.meta["rtf"],
                   solver=traj.meta["solver"], step_s=step, max_abs_initial_derivative=f0, final=final,
                   files=files)
    if "dc.v" in traj.outputs:
        summary["final"]["dc_v_pu"] = traj.outputs["dc.v"][-1].tolist()
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    print(f"{sc.name}: {model.n} states, {duration} s with {summary['solver']} at h = {step:g} s: "
          f"wall {summary['wall_s']:.3f} s, RTF {summary['rtf']:.1f}, max |dx/dt(0)| = {f0:.2e}")
    for name in final["freq_pu"]:
        print(f"  {name:>6}: f = {final['freq_pu'][name]:.8f} pu  P = {final['p_pu'][name]:.5f}  "
              f"Q = {final['q_pu'][name]:.5f}  |v| = {final['v_pu'][name]:.5f}")
    if "dc_v_pu" in summary["final"]:
        print("  DC buses: v = " + ", ".join(f"{v:.5f}" for v in summary["final"]["dc_v_pu"]) + " pu")
    for f in files:
        print(f"  wrote {f}")
    return 0


def _sweep(text: str) -> np.ndarray:
    """'start:stop:step' [s] -> the delays of the sweep (stop included)."""
    try:
        a, b, c = (float(v) for v in text.split(":"))
    except ValueError:
        raise ValueError(f"--delay-sweep wants start:stop:step in s, e.g. 0:0.1:0.005, got {text!r}") from None
    if not (0 <= a < b and c > 0):
        raise ValueError(f"--delay-sweep {text!r}: need 0 <= start < stop and step > 0")
    return np.arange(a, b + 0.5 * c, c)


def _analyze(args) -> int:
    from gridswarm.app.analyze import report

    eig = args.eig or not (args.participation or args.relevance or args.delay_sweep)
    rep = report(args.scenario, eig=eig or args.participation, participation=args.participation,
                 rel=args.relevance or args.reduce is not None,
                 delays=_sweep(args.delay_sweep) if args.delay_sweep else None, plots=args.plots, reduce=args.reduce,
                 inputs=args.inputs.split(","), outputs=args.outputs.split(","))
    if args.json:
        print(json.dumps(rep, indent=1))
        return 0
    print(f"{rep['scenario']}: {rep['states']} states (closed loop with the consensus secondary and Pade links)")
    for e in rep.get("eigenvalues", [])[:25]:
        dom = ", ".join(e["dominant_states"])
        print(f"  {e['re']:12.4f} {e['im']:+12.4f}j  {e['freq_hz']:9.3f} Hz  zeta {e['damping']:7.4f}  {dom}")
    for d in rep.get("relevance", [])[:20]:
        print(f"  RC {d['rc_max']:.5f} (sum-norm {d['rc_sum']:.2e})  {d['state']}  [{d['element']}]")
    if "relevance_by_element" in rep:
        print("  by element: " + ", ".join(f"{k} {v:.3f}" for k, v in rep["relevance_by_element"].items()))
    if "reduction" in rep:
        r = rep["reduction"]
        print(f"  reduction at RC < {r['threshold']:g}: {r['levels']} -> {r['states_reduced']} of {r['states_full']} "
              f"states; frequency error {r['freq_error_pu']:.2e} pu ({100 * (r['freq_error_rel'] or 0):.1f} % of the "
              f"excursion), P error {r['p_error_pu']:.2e} pu; 50 ms after each event on: frequency "
              f"{100 * (r['freq_error_slow_rel'] or 0):.2f} %, P {r['p_error_slow_pu']:.2e} pu; "
              f"RTF {r['rtf_reduced']:.0f} ({r['solver_reduced']}) "
              f"against {r['rtf_full']:.0f} ({r['solver_full']})")
    if "delay_sweep" in rep:
        crit = rep["critical_delay_s"]
        print(f"  critical delay: {'none in the sweep' if crit is None else f'{crit * 1e3:.1f} ms'}")
    return 0


def _bench(args) -> int:
    from gridswarm.app import bench

    result = bench.run(quick=args.quick, repeats=args.repeats)
    print(json.dumps(result, indent=1) if args.json else bench.format_table(result))
    return 0


def _run(args) -> int:
    from gridswarm.app.launcher import launch, run_in_process

    if args.reference:
        res = run_in_process(args.scenario, args.seed, args.out, args.duration)
    else:
        res = launch(args.scenario, args.mode, args.scale, args.seed, args.out, args.duration, progress=not args.json)
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        print(f"{res['scenario']} ({res['mode']}, seed {res['seed']}): {res['sim_s']:.2f} s simulated in "
              f"{res['wall_s']:.1f} s wall, {res['deadline_misses']} deadline misses"
              + (" (interrupted: every process stopped, files finished)" if res.get("interrupted") else ""))
        print(f"  frequency error {res['freq_error_pu']:.3e} pu, m_P P sharing error {res['p_sharing_error_pu']:.3e} pu,"
              f" n_Q Q sharing error {res['q_sharing_error_pu']:.3e} pu, |v| spread {res['v_spread_pu']:.4f} pu")
        for ln in res["links"]:
            print(f"  link {ln['src']}->{ln['dst']}: sent {ln['sent']}, delivered {ln['delivered']}, "
                  f"dropped {ln['dropped']}")
        for f in res["files"]:
            print(f"  wrote {f}")
    return 130 if res.get("interrupted") else 0


def _role_common(p):
    p.add_argument("--run", required=True, help="run name (key prefix gs/<run>/)")
    p.add_argument("--endpoint", default="tcp/127.0.0.1:17447", help="Zenoh router endpoint")


def _plant(args) -> int:
    from gridswarm.scenario.swarm import run_config
    from gridswarm.plant.process import run_plant

    cfg = run_config(_load(args.scenario))
    duration = args.duration if args.duration is not None else cfg.scenario.run.duration
    return run_plant(cfg, args.run, args.endpoint, args.mode or cfg.plant.mode, args.scale or cfg.plant.scale,
                     duration)


def _agent(args) -> int:
    from gridswarm.agents.process import run_agent
    from gridswarm.scenario.swarm import run_config

    cfg = run_config(_load(args.scenario))
    return run_agent(cfg, args.dg, args.run, args.endpoint, args.mode or cfg.plant.mode) or 0


def _bridge(args) -> int:
    from gridswarm.bridge.bridge_process import run_bridge
    from gridswarm.scenario.swarm import run_config

    cfg = run_config(_load(args.scenario))
    return run_bridge(cfg, args.run, args.endpoint, args.mode or cfg.plant.mode, args.scale or cfg.plant.scale,
                      args.seed) or 0


def _record(args) -> int:
    from gridswarm.bridge.recorder import run_recorder

    return run_recorder(args.run, args.endpoint, args.out) or 0


def _router(args) -> int:
    from gridswarm.bridge.session import run_router

    run_router(args.endpoint)
    return 0


def _links(args) -> int:
    from gridswarm.bridge.bridge_process import links_command, parse_duration, parse_edges
    from gridswarm.app.launcher import current_run_file

    cur = json.loads(current_run_file().read_text()) if current_run_file().exists() else {}
    run, endpoint = args.run or cur.get("run"), args.endpoint or cur.get("endpoint")
    if not run or not endpoint:
        raise ValueError("no run in progress: pass --run and --endpoint")
    edges = parse_edges(args.edges, cur.get("agents", [])) if args.op != "show" else []
    rep = links_command(endpoint, run, args.op, edges, parse_duration(args.delay) if args.delay else None,
                        parse_duration(args.jitter) if args.jitter else None, args.loss)
    if args.json:
        print(json.dumps(dict(ok=rep.ok, text=rep.text, links=[dict(src=ln.src, dst=ln.dst, delay_s=ln.delay_s,
                                                                       jitter_s=ln.jitter_s, loss=ln.loss, cut=ln.cut,
                                                                       sent=ln.sent, delivered=ln.delivered,
                                                                       dropped=ln.dropped) for ln in rep.links]),
                         indent=1))
    else:
        print(rep.text)
        for ln in rep.links:
            state = "CUT" if ln.cut else f"{ln.delay_s * 1e3:.1f} ms +{ln.jitter_s * 1e3:.1f} ms, loss {ln.loss:.0%}"
            print(f"  {ln.src}->{ln.dst}: {state}; sent {ln.sent}, delivered {ln.delivered}, dropped {ln.dropped}")
    return 0 if rep.ok else 1


def _replay(args) -> int:
    from gridswarm.app.replay import main

    argv = [str(args.mcap)] + (["--rrd", str(args.rrd)] if args.rrd else []) + (["--spawn"] if args.spawn else []) \
        + (["--web"] if args.web else [])
    return main(argv)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gridswarm", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="verb", required=True)

    pf = sub.add_parser("powerflow", help="Newton power flow of a scenario")
    pf.add_argument("scenario")
    pf.add_argument("--slack-only", action="store_true",
                    help="all converters removed, bus 1 the only source at 1.0 pu, loads constant P/Q")
    pf.add_argument("--json", action="store_true")
    pf.set_defaults(func=_powerflow)

    sm = sub.add_parser("simulate", help="run the plant alone (no middleware)")
    sm.add_argument("scenario")
    sm.add_argument("--duration", type=float, help="simulated time [s] (default: the scenario's)")
    sm.add_argument("--step", type=float, help="integration step [s] (default: the scenario's)")
    sm.add_argument("--solver", choices=SOLVERS)
    sm.add_argument("--out", type=Path, help="trajectory file (.npz, load with numpy.load)")
    sm.add_argument("--plot", type=Path, help="standard plots (.png)")
    sm.add_argument("--json", action="store_true")
    sm.set_defaults(func=_simulate)

    bn = sub.add_parser("bench", help="plant speed and accuracy against scipy's solve_ivp")
    bn.add_argument("--quick", action="store_true", help="short runs (seconds), same report shape")
    bn.add_argument("--repeats", type=int, default=3)
    bn.add_argument("--json", action="store_true")
    bn.set_defaults(func=_bench)

    an = sub.add_parser("analyze", help="eigenvalues, participation, state relevance, delay sweep")
    an.add_argument("scenario")
    an.add_argument("--eig", action="store_true", help="eigenvalue table sorted by damping")
    an.add_argument("--participation", action="store_true", help="dominant participating states per mode")
    an.add_argument("--relevance", action="store_true", help="relevance coefficient of every state")
    an.add_argument("--delay-sweep", metavar="START:STOP:STEP", help="link delays [s]; finds the critical delay")
    an.add_argument("--plots", type=Path, help="folder for PNG plots")
    an.add_argument("--reduce", type=float, metavar="RC",
                    help="make every element type whose states all have RC below this algebraic; simulate to check")
    an.add_argument("--inputs", default="injection,references", metavar="LIST",
                    help="relevance inputs, comma-separated: injection, load, references or input names (omega_ref)")
    an.add_argument("--outputs", default="freq,v,p_f,q_f", metavar="LIST",
                    help="relevance outputs: measurements (freq, p_f filtered P, p instantaneous p, theta_pcc, ...), names (DG3/p_f) or coi")
    an.add_argument("--json", action="store_true")
    an.set_defaults(func=_analyze)

    rn = sub.add_parser("run", help="launch the swarm (plant, agents, bridge, recorder) and summarise it")
    rn.add_argument("scenario", nargs="?", help="default: scenarios/default.toml")
    rn.add_argument("--mode", choices=("lockstep", "realtime"))
    rn.add_argument("--scale", type=float, help="realtime: simulated seconds per wall second (1 = real time)")
    rn.add_argument("--seed", type=int, default=0, help="seed of the link emulator (loss, jitter)")
    rn.add_argument("--out", type=Path, help="run folder (default runs/<run>)")
    rn.add_argument("--duration", type=float, help="simulated time [s] (default: the scenario's)")
    rn.add_argument("--reference", action="store_true",
                    help="run the in-process reference instead of processes (same result as lockstep, no MCAP)")
    rn.add_argument("--json", action="store_true")
    rn.set_defaults(func=_run)

    for verb, func, text in (("plant", _plant, "the plant process"), ("agent", _agent, "one agent process"),
                             ("bridge", _bridge, "the communication network process")):
        q = sub.add_parser(verb, help=text)
        q.add_argument("scenario")
        _role_common(q)
        q.add_argument("--mode", choices=("lockstep", "realtime"))
        if verb != "agent":
            q.add_argument("--scale", type=float)
        if verb == "agent":
            q.add_argument("--dg", required=True, help="converter name, e.g. DG3")
        if verb == "bridge":
            q.add_argument("--seed", type=int, default=0)
        if verb == "plant":
            q.add_argument("--duration", type=float)
        q.set_defaults(func=func)

    rc = sub.add_parser("record", help="record every message of a run to MCAP")
    _role_common(rc)
    rc.add_argument("--out", type=Path, required=True)
    rc.set_defaults(func=_record)

    ro = sub.add_parser("router", help="a Zenoh router (no zenohd binary needed)")
    ro.add_argument("--endpoint", default="tcp/127.0.0.1:17447")
    ro.set_defaults(func=_router)

    ln = sub.add_parser("links", help="show or change link impairments of the run in progress")
    ln.add_argument("op", choices=("set", "cut", "restore", "show"))
    ln.add_argument("edges", nargs="?", default="", help="'3->4' (one direction), '2-3' (both), comma-separated")
    ln.add_argument("--delay", help="e.g. 50ms")
    ln.add_argument("--jitter", help="e.g. 5ms")
    ln.add_argument("--loss", type=float, help="loss probability 0..1")
    ln.add_argument("--run")
    ln.add_argument("--endpoint")
    ln.add_argument("--json", action="store_true")
    ln.set_defaults(func=_links)

    rp = sub.add_parser("replay", help="turn a run's MCAP into a Rerun recording")
    rp.add_argument("mcap", type=Path)
    rp.add_argument("--rrd", type=Path)
    view = rp.add_mutually_exclusive_group()
    view.add_argument("--spawn", action="store_true", help="open the native viewer (needs a display)")
    view.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1")
    rp.set_defaults(func=_replay)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, KeyError, FileNotFoundError, RuntimeError) as exc:  # RuntimeError: a solver gave up
        print(f"gridswarm {args.verb}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
