"""The gridswarm command: one verb per job, the only command-line front-end of the project.

SCENARIO is a scenario file (TOML) or the name of a shipped one (default, ieee69, ch3_case1, ...;
"gridswarm scenarios" lists them); --set SECTION.KEY=VALUE (repeatable) overrides a value of it.
Every verb that produces numbers has --json. A job that takes more than a few seconds shows its
progress on stderr: a bar on a terminal, else a line every 5 s (none with --json). Exit status:
0 done, 1 the job ran but failed (a role died, no convergence), 2 bad input (the message names the
file, line or option at fault), 130 interrupted, 141 the reader of stdout went away; run also 3
when the run's health verdict is "degraded" and 4 when it is "unstable" (docs/wire.md). The verbs
call the Python API (gridswarm/app/api.py).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import warnings
from pathlib import Path

import numpy as np

from gridswarm import __version__
from gridswarm.app import progress
from gridswarm.app.tables import num
from gridswarm.errors import GridswarmError, InputError
from gridswarm.scenario import SOLVERS, Scenario, load_scenario
from gridswarm.scenario.source import parse_set, parse_value

RUN_DEFAULT = "default"  # the scenario of a bare `gridswarm run`
DISPATCH_DEFAULT = "ed_4dg_benchmark"  # of a bare `gridswarm dispatch`: Table 5.3 of the thesis
SCENARIO_HELP = "a scenario file (.toml) or the name of a shipped one (gridswarm scenarios lists them)"
SET_HELP = (
    "override a value of the scenario, after its extends, validated like the file (repeatable): "
    "--set links.delay_s=0.05, --set 'secondary.graph=\"ring\"', --set 'gfr.m_p=[1e-7, 2e-7]' "
    "(TOML values; a bare word is a string)"
)


def _positive(name: str):
    def parse(text: str) -> float:
        try:
            val = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not val > 0:
            raise argparse.ArgumentTypeError(f"{name} must be > 0, got {text}")
        return val

    return parse


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """A warning as one line (no source line): the API's about an operating point as it words
    them, any other (a library's) with its kind."""
    from gridswarm.app.api import OperatingPointWarning

    kind = "" if issubclass(category, OperatingPointWarning) else f"{category.__name__}: "
    print(f"gridswarm: warning: {kind}{message}", file=sys.stderr)


def _scenario(args, default: str | None = None) -> Scenario:
    """SCENARIO (or ``default``) with its ``--set`` overrides."""
    overrides = {}
    for text in getattr(args, "set", None) or []:
        path, value = parse_set(text)
        overrides[path] = parse_value(value)
    return load_scenario(args.scenario or default, overrides)


def _powerflow(args) -> int:
    from gridswarm.app import api

    sc = _scenario(args)
    rep = api.powerflow(sc, slack_only=args.slack_only)
    if args.json:
        print(json.dumps(rep, indent=1))
        return 0
    print(f"{sc.needs_system().name}: converged in {rep['iterations']} iterations")
    print(f"losses {rep['losses_kw']:.3f} kW, {rep['losses_kvar']:.3f} kvar")
    for src in rep["sources"]:
        print(f"  {src.get('name', ''):>8} bus {src['bus']:>3}: {src['p_kw']:10.3f} kW {src['q_kvar']:10.3f} kvar")
    vm = np.array([b["vm_pu"] for b in rep["buses"]])
    k = int(np.argmin(vm))
    print(f"  min |V| = {vm[k]:.5f} pu at bus {rep['buses'][k]['bus']}")
    return 0


def _simulate(args) -> int:
    from gridswarm.app import api

    summary = api.simulate(_scenario(args), args.duration, args.step, args.solver, args.out, args.plot)
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    final = summary["final"]
    print(
        f"{summary['scenario']}: {summary['states']} states, {summary['duration_s']} s with {summary['solver']} at "
        f"h = {summary['step_s']:g} s: wall {summary['wall_s']:.3f} s, RTF {summary['rtf']:.1f}, "
        f"max |dx/dt(0)| = {summary['max_abs_initial_derivative']:.2e}"
    )
    for name in final["freq_pu"]:
        print(
            f"  {name:>6}: f = {final['freq_pu'][name]:.8f} pu  P = {final['p_pu'][name]:.5f}  "
            f"Q = {final['q_pu'][name]:.5f}  |v| = {final['v_pu'][name]:.5f}"
        )
    if "dc_v_pu" in final:
        print("  DC buses: v = " + ", ".join(f"{v:.5f}" for v in final["dc_v_pu"]) + " pu")
    for f in summary["files"]:
        print(f"  wrote {f}")
    return 0


def _sweep(text: str, option: str = "--delay-sweep") -> np.ndarray:
    """'start:stop:step' -> the values of the sweep (stop included)."""
    try:
        a, b, c = (float(v) for v in text.split(":"))
    except ValueError:
        raise InputError(f"{option} wants start:stop:step, e.g. 0:0.1:0.005, got {text!r}") from None
    if not (0 <= a < b and c > 0):
        raise InputError(f"{option} {text!r}: need 0 <= start < stop and step > 0")
    return np.round(a + c * np.arange(int((b - a) / c + 1e-9) + 1), 12)  # 0.4, not 0.39999999999999997


def _sync_analysis(args) -> int:
    """``analyze --sync-sweeps`` / ``--md-sweep``: the re-synchronisation studies of Chapter 4."""
    from gridswarm.app import sync_analysis as sa

    out = {}
    sc = _scenario(args)
    if args.sync_sweeps:
        out["sync_sweeps"] = sa.sync_sweeps(sc, plots=args.plots)
    if args.md_sweep:
        out["md_sweep"] = sa.md_sweep(sc, list(_sweep(args.md_sweep, "--md-sweep")), plots=args.plots)
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    parts = [sa.format_md_sweep(out["md_sweep"])] if "md_sweep" in out else []
    parts += [sa.format_sync_sweeps(out["sync_sweeps"])] if "sync_sweeps" in out else []
    print("\n".join(parts))
    return 0


def _analyze(args) -> int:
    from gridswarm.app.analyze import format_report, report

    if args.sync_sweeps or args.md_sweep:
        return _sync_analysis(args)
    eig = args.eig or not (args.participation or args.relevance or args.delay_sweep)
    rep = report(
        _scenario(args),
        eig=eig or args.participation,
        participation=args.participation,
        rel=args.relevance or args.reduce is not None,
        delays=_sweep(args.delay_sweep) if args.delay_sweep else None,
        plots=args.plots,
        reduce=args.reduce,
        inputs=args.inputs.split(","),
        outputs=args.outputs.split(","),
    )
    print(json.dumps(rep, indent=1) if args.json else format_report(rep))
    return 0


def _bench(args) -> int:
    if args.swarm:
        from gridswarm.app import bench_swarm

        res = bench_swarm.run(duration_s=args.duration or (1.0 if args.quick else 5.0))
        print(json.dumps(res, indent=1) if args.json else bench_swarm.format_table(res))
        return 0
    from gridswarm.app import bench

    if args.scaling:
        kw = dict(feeders=(1, 2), duration=0.05, repeats=1) if args.quick else dict(repeats=args.repeats)
        result = bench.scaling(**kw)
        print(json.dumps(result, indent=1) if args.json else bench.format_scaling(result))
        return 0
    result = bench.run(quick=args.quick, repeats=args.repeats)
    print(json.dumps(result, indent=1) if args.json else bench.format_table(result))
    return 0


def _run(args) -> int:
    from gridswarm.app import api
    from gridswarm.app.launcher import new_run_name
    from gridswarm.app.run_text import format_run

    sc = _scenario(args, RUN_DEFAULT)
    if args.reference and args.view:
        raise InputError("--view watches the processes of a run; --reference has none")
    out = args.out
    if args.reference and out is None:  # the run folder of a swarm run (no MCAP, no logs: no processes)
        out = Path("runs") / new_run_name(f"{sc.name}-reference")
    res = api.run(
        sc,
        "reference" if args.reference else args.mode,
        args.duration,
        out,
        seed=args.seed,
        scale=args.scale,
        force=args.force,
        progress=not args.json,
        deployment=args.deployment,
        agents_per_process=args.agents_per_process,
        view=args.view,
        web_port=args.web_port,
        view_hold=args.view_hold if args.view_hold is not None else sys.stdin.isatty(),
    )
    try:
        print(json.dumps(res.summary, indent=1) if args.json else format_run(res.summary, sc))
    finally:
        res.hold_view()
    return _run_status(res.summary)


RUN_EXIT = {"ok": 0, "error": 1, "degraded": 3, "unstable": 4, "interrupted": 130}  # by summary.json "status"


def _run_status(res: dict) -> int:
    status = res["status"]
    if status == "error":
        print(f"gridswarm run: {res['ended_by']}", file=sys.stderr)
    elif status in ("degraded", "unstable"):
        print(f"gridswarm run: {status}: {'; '.join(res['health']['reasons'])}", file=sys.stderr)
    return RUN_EXIT[status]


def _scenarios(args) -> int:
    from gridswarm.app import api

    rows = api.list_scenarios()
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    width = max(len(r["name"]) for r in rows)
    for r in rows:
        print(f"{r['name']:<{width}}  {r['description']}")
    return 0


def _sweep_verb(args) -> int:
    from gridswarm.app import api
    from gridswarm.app import sweep as sw

    result = api.sweep(
        args.scenario,  # its --set are the sweep's lists
        sw.parse_sets(args.set),
        seeds=args.seeds,
        mode="reference" if args.reference else args.mode,
        duration=args.duration,
        workers=args.workers,
        scheduler=args.scheduler,
        out=args.out,
        resume=args.resume,
        progress=not args.json,
    )
    plotted = sw.plot(result, args.plot) if args.plot else None
    if args.json:
        print(json.dumps(result.to_json(), indent=1))
    else:
        print(f"{len(result.rows)} runs on dask ({result.scheduler or 'nothing left to run'}), in {result.folder}")
        for r in result.rows:
            params = ", ".join(f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v}" for k, v in r["params"].items())
            s = r["summary"] or {}
            got = r["error"] if r["status"] != "done" else f"frequency error {num(s.get('freq_error_pu'))} pu"
            print(f"  {r['id']}  {params}: {r['status']}; {got}")
        print(f"  wrote {result.folder / 'results.parquet'}, {result.folder / 'results.csv'}")
        if plotted:
            print(f"  wrote {plotted}")
    if result.failed:
        print(f"gridswarm sweep: {len(result.failed)} of {len(result.rows)} runs failed", file=sys.stderr)
        return 1
    return 0


def _deploy(args) -> int:
    from gridswarm.app.deploy import write

    sc = _scenario(args)
    dep = write(
        sc,
        args.out,
        args.run,
        args.endpoint,
        "tls",
        args.listen,
        args.cert_root,
        args.certs,
        compose=True,
        overwrite=args.force,
    )
    print(f"wrote {dep.folder} ({len(dep.principals)} principals: {', '.join(dep.principals)})")
    print(f"run {dep.run!r}: router listens on {dep.listen}, processes connect to {dep.endpoint}")
    return 0


def _links(args) -> int:
    from gridswarm.agents.graph import parse_edges
    from gridswarm.app.launcher import find_run
    from gridswarm.app.links import links_command, parse_duration

    if args.endpoint and args.run:
        run, endpoint, agents, config = args.run, args.endpoint, None, None  # the operator's: $GS_ZENOH_CONFIG
    else:
        info = find_run(args.run)
        run, endpoint, agents = info["run"], args.endpoint or info["endpoint"], info["agents"]
        config = info.get("zenoh_config")
    if args.op == "show":
        edges = []
    else:
        if agents is None:  # no state file: the bridge knows the run's converters
            shown = links_command(endpoint, run, "show", config=config)
            if not shown.ok:
                raise InputError(f"links {args.op}: {shown.text}")
            agents = sorted({n for ln in shown.links for n in (ln.src, ln.dst)})
        try:
            edges = parse_edges(args.edges, agents) if args.edges else []
        except ValueError as exc:
            raise InputError(f"links {args.op}: {exc}") from None
    if args.op == "set" and args.delay is None and args.jitter is None and args.loss is None:
        raise InputError("links set needs at least one of --delay, --jitter, --loss")
    rep = links_command(
        endpoint,
        run,
        args.op,
        edges,
        parse_duration(args.delay) if args.delay else None,
        parse_duration(args.jitter) if args.jitter else None,
        args.loss,
        config=config,
    )
    if args.json:
        print(
            json.dumps(
                dict(
                    ok=rep.ok,
                    text=rep.text,
                    links=[
                        dict(
                            src=ln.src,
                            dst=ln.dst,
                            delay_s=ln.delay_s,
                            jitter_s=ln.jitter_s,
                            loss=ln.loss,
                            cut=ln.cut,
                            sent=ln.sent,
                            delivered=ln.delivered,
                            dropped=ln.dropped,
                        )
                        for ln in rep.links
                    ],
                ),
                indent=1,
            )
        )
    else:
        print(rep.text, file=sys.stdout if rep.ok else sys.stderr)
        for ln in rep.links:
            state = "CUT" if ln.cut else f"{ln.delay_s * 1e3:.1f} ms +{ln.jitter_s * 1e3:.1f} ms, loss {ln.loss:.0%}"
            print(f"  {ln.src}->{ln.dst}: {state}; sent {ln.sent}, delivered {ln.delivered}, dropped {ln.dropped}")
    return 0 if rep.ok else 2  # refused by the bridge: bad input (no answer at all raises RunError)


def _delays(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"--delays wants comma-separated seconds, e.g. 0.05,0.1,0.2; got {text!r}") from None
    if any(not v >= 0 for v in vals):
        raise InputError(f"--delays must be >= 0 s, got {text!r}")
    return vals


def _dispatch(args) -> int:
    from gridswarm.app import api, dispatch

    if args.bench:
        result = dispatch.bench()
        print(json.dumps(result, indent=1) if args.json else dispatch.format_bench(result))
        return 0
    result = api.dispatch(
        _scenario(args, DISPATCH_DEFAULT), _delays(args.delays) if args.delays else None, plot=args.plot
    )
    print(json.dumps(result, indent=1) if args.json else dispatch.format_table(result))
    return dispatch.exit_code(result)


def _blackstart(args) -> int:
    from gridswarm.app import blackstart_offline as bo

    sc = _scenario(args)
    if args.orderings is not None:
        r = bo.orphan_race(sc, args.orderings, args.protocol, args.horizon or 8.0)
        if args.json:
            print(json.dumps(r, indent=1))
            return 0
        print(
            f"{sc.name}, {r['protocol']} protocol: {r['with_orphans']}/{r['orderings']} seeded orderings end with "
            f"an orphan within {r['horizon_s']:g} s ({', '.join(r['energised_together'])} energised together)"
        )
        for row in r["runs"]:
            if row["orphans"]:
                print(f"  seed {row['seed']}: orphans {', '.join(row['orphans'])}")
        return 0
    r = bo.harness_run(sc, args.protocol, args.horizon)
    if args.json:
        print(json.dumps(r, indent=1))
        return 0
    print(f"{sc.name}, {r['protocol']} protocol, offline harness (ideal converters, no plant):")
    print(f"  connection order: {' '.join(r['connection_order'])}")
    print(f"  used graph: {', '.join(f'{a}->{b}' for a, b in r['used_graph'])}; orphans: {r['orphans'] or 'none'}")
    print(f"  switches: {', '.join(f'{s} at {t:g} s' for s, t in r['switch_times_s'].items())}")
    end = "did not end" if r["dso_ended_s"] is None else f"ended at {r['dso_ended_s']:.2f} s"
    print(f"  DSO {end}; messages by type: {', '.join(f'{k} {n}' for k, n in r['messages_by_type'].items())}")
    return 0


def _replay(args) -> int:
    from gridswarm.app.replay import replay

    mcap = args.mcap
    if args.repair:
        from gridswarm.bridge.recorder import repair

        mcap, n = repair(args.mcap)
        print(f"wrote {mcap}: a finished copy of {args.mcap} ({n} messages)")
    out = replay(mcap, args.rrd, spawn=args.spawn, web=args.web, web_port=args.web_port)
    print(out)
    return 0


def _role_logging() -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(levelname)s %(message)s")


def _plant(args) -> int:
    from gridswarm.plant.role import PlantRole

    sc = _scenario(args)
    swarm = sc.needs_swarm()
    _role_logging()
    return PlantRole(
        sc,
        args.run,
        args.endpoint,
        args.mode or swarm.plant.mode,
        args.scale or swarm.plant.scale,
        args.duration if args.duration is not None else sc.run.duration,
    ).run()


def _agent(args) -> int:
    from gridswarm.agents.role import AgentRole
    from gridswarm.bridge.role import run_together

    sc = _scenario(args)
    mode = args.mode or sc.needs_swarm().plant.mode
    try:
        roles = [AgentRole(sc, dg.strip(), args.run, args.endpoint, mode) for dg in args.dg.split(",")]
    except ValueError as exc:
        raise InputError(f"--dg: {exc}") from None
    _role_logging()
    return roles[0].run() if len(roles) == 1 else run_together(roles)


def _bridge(args) -> int:
    from gridswarm.bridge.network import BridgeRole

    sc = _scenario(args)
    swarm = sc.needs_swarm()
    _role_logging()
    return BridgeRole(
        sc, args.run, args.endpoint, args.mode or swarm.plant.mode, args.scale or swarm.plant.scale, args.seed
    ).run()


def _dso(args) -> int:
    from gridswarm.dso.role import DsoRole

    sc = _scenario(args)
    try:
        role = DsoRole(sc, args.run, args.endpoint, args.mode or sc.needs_swarm().plant.mode)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    _role_logging()
    return role.run()


def _record(args) -> int:
    from gridswarm.bridge.recorder import RecorderRole

    text = _scenario(args).to_toml() if args.scenario else ""
    _role_logging()
    return RecorderRole(args.run, args.endpoint, args.out, str(args.scenario or ""), text, args.until_end).run()


def _view(args) -> int:
    from gridswarm.app.live import view

    sc = _scenario(args)
    _role_logging()
    return view(sc, args.run, args.endpoint, args.connect)


def _router(args) -> int:
    from gridswarm.bridge.router import RouterRole

    _role_logging()
    return RouterRole(args.run, args.endpoint).run()


# -- the parser --------------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """Bad options are one line (no usage block), exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def parser() -> argparse.ArgumentParser:  # noqa: C901
    fmt = argparse.RawDescriptionHelpFormatter
    p = _Parser(prog="gridswarm", description=__doc__, formatter_class=fmt)
    p.add_argument("--version", action="version", version=f"gridswarm {__version__}")
    sub = p.add_subparsers(dest="verb", required=True, metavar="VERB", parser_class=_Parser)

    def verb(name: str, func, summary: str, detail: str, scenario: bool | str = True, sets: bool = True):
        """``scenario``: True (required), False (none) or the name of the shipped one it defaults to."""
        q = sub.add_parser(name, help=summary, description=f"{summary}.\n\n{detail}", formatter_class=fmt)
        if isinstance(scenario, str):
            q.add_argument("scenario", nargs="?", metavar="SCENARIO", help=f"{SCENARIO_HELP} (default: {scenario})")
        elif scenario:
            q.add_argument("scenario", metavar="SCENARIO", help=SCENARIO_HELP)
        if scenario and sets:
            q.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help=SET_HELP)
        q.set_defaults(func=func)
        return q

    sl = verb(
        "scenarios",
        _scenarios,
        "list the shipped scenarios with their descriptions",
        'Any of them is a SCENARIO by name. --json prints [{"name", "description", "extends", "path"}].',
        scenario=False,
    )
    sl.add_argument("--json", action="store_true", help="print the list as JSON")

    pf = verb(
        "powerflow",
        _powerflow,
        "Newton power flow of a scenario's network",
        "Prints the losses, every source's injection and the lowest bus voltage; warns about bus\n"
        "voltages outside 0.9-1.1 pu and loads that no source serves. --json prints\n"
        '{"converged", "iterations", "buses": [{"bus", "vm_pu", "va_deg"}], "losses_kw", "losses_kvar",\n'
        '"sources": [{"bus", "name", "kind", "p_kw", "q_kvar", ...}]}. Exit 1 if it does not converge.',
    )
    pf.add_argument(
        "--slack-only",
        action="store_true",
        help="all converters removed, bus 1 the only source at 1.0 pu, loads constant P/Q",
    )
    pf.add_argument("--json", action="store_true", help="print the result as JSON")

    sm = verb(
        "simulate",
        _simulate,
        "run the plant alone (no middleware, no control above droop)",
        "Integrates the scenario's model with its [[events]] and prints the final frequency, P, Q and\n"
        '|v| of every source. --json prints {"states", "duration_s", "wall_s", "rtf", "solver",\n'
        '"step_s", "max_abs_initial_derivative", "final": {"freq_pu", "p_pu", "q_pu", "v_pu"}, "files"}.',
    )
    sm.add_argument("--duration", type=_positive("--duration"), help="simulated time [s] (default: the scenario's)")
    sm.add_argument("--step", type=_positive("--step"), help="integration step [s] (default: the scenario's)")
    sm.add_argument("--solver", choices=SOLVERS, help="integrator (default: the scenario's, usually auto)")
    sm.add_argument("--out", type=Path, help="trajectory file (.npz, load with numpy.load)")
    sm.add_argument("--plot", type=Path, help="standard plots (.png)")
    sm.add_argument("--json", action="store_true", help="print the summary as JSON")

    bn = verb(
        "bench",
        _bench,
        "plant speed and accuracy against scipy's solve_ivp",
        "Times the integrators on the shipped cases against solve_ivp (BDF) in the same run, and the\n"
        "Appendix A 50-s runs. --json prints the whole result (cases, machine, targets).",
        scenario=False,
    )
    bn.add_argument("--quick", action="store_true", help="short runs (seconds), same report shape")
    bn.add_argument("--repeats", type=int, default=3, help="best of this many runs (default 3)")
    bn.add_argument(
        "--swarm",
        action="store_true",
        help="the whole swarm as processes instead: lockstep and realtime cases, ms per period, RTF, messages/s, "
        'CPU per role, misses, lag; --json prints {"cases": [{"name", "agents", "mode", "period_s", '
        '"ms_per_period", "rtf", "messages_per_s", "deadline_misses", "lag_p99_s", "cpu_share"}]}',
    )
    bn.add_argument("--duration", type=_positive("--duration"), help="--swarm: simulated seconds per case (default 5)")
    bn.add_argument("--json", action="store_true", help="print the result as JSON")
    bn.add_argument(
        "--scaling",
        action="store_true",
        help="the plant's EMT cost per simulated second on 1, 2, 5, 10 copies of the 69-bus feeder "
        "(69..690 buses) and the exponent of its fit",
    )

    an = verb(
        "analyze",
        _analyze,
        "small-signal analysis: eigenvalues, participation, state relevance, delay sweep",
        "Linearises the plant exactly at its operating point, closes it with every agent's secondary\n"
        'law and Pade link delays, and reports. --json prints {"scenario", "states", "eigenvalues",\n'
        '"relevance", "relevance_by_element", "reduction", "delay_sweep", "critical_delay_s", ...}\n'
        "(every key present, empty when not asked).",
    )
    an.add_argument("--eig", action="store_true", help="eigenvalue table sorted by damping")
    an.add_argument("--participation", action="store_true", help="dominant participating states per mode")
    an.add_argument("--relevance", action="store_true", help="relevance coefficient of every state")
    an.add_argument("--delay-sweep", metavar="START:STOP:STEP", help="link delays [s]; finds the critical delay")
    an.add_argument("--plots", type=Path, help="folder for PNG plots")
    an.add_argument(
        "--reduce",
        type=float,
        metavar="RC",
        help="make every element type whose states all have RC below this algebraic; simulate to check",
    )
    an.add_argument(
        "--inputs",
        default="injection,references",
        metavar="LIST",
        help="relevance inputs, comma-separated: injection, load, references or input names (omega_ref)",
    )
    an.add_argument(
        "--outputs",
        default="freq,v,p_f,q_f",
        metavar="LIST",
        help="relevance outputs: measurements (freq, p_f filtered P, p instantaneous p, theta_pcc, ...), "
        "names (DG3/p_f) or coi",
    )
    an.add_argument(
        "--sync-sweeps",
        action="store_true",
        help="re-synchronisation (a [sync] scenario): sync time and peak power against omega_0, phi_m, T_d, m_D "
        "on the reduced two-DG model (Figs. 4.5, 4.6)",
    )
    an.add_argument(
        "--md-sweep",
        metavar="START:STOP:STEP",
        help="re-synchronisation: closed-loop eigenvalues against the derivative droop m_D [rad/W] (Fig. 4.7)",
    )
    an.add_argument("--json", action="store_true", help="print the report as JSON")

    rn = verb(
        "run",
        _run,
        "launch the swarm (router, recorder, bridge, agents, plant) and summarise it",
        "The main job. Writes the run folder (run.mcap, summary.json, scenario.toml, logs/; with\n"
        "--reference summary.json and scenario.toml) and prints the study's summary: the steady state,\n"
        "or the re-synchronisation, the black start's stages, the economic dispatch against its optimum.\n"
        "While it runs, `gridswarm links` changes its links. --json prints summary.json:\n"
        '{"scenario", "mode", "seed", "sim_s", "wall_s", "freq_error_pu", "freq_error_hz",\n'
        '"p_sharing_error_pu", "p_sharing_error_kw", "q_sharing_error_pu", "q_sharing_error_kvar",\n'
        '"v_spread_pu", "final", "links", "deadline_misses", "refused_setpoints", "completed",\n'
        '"interrupted", "ended_by", "health": {"verdict", "reasons", ...}, "status", "roles": {name:\n'
        '{"exit_code", "died_at_s", ...}}, "cpu_share", "files"; "sync", "blackstart", "dispatch" for\n'
        "those studies}. Exit 1 if a process the run needs died, 3 if its health verdict is degraded,\n"
        "4 if unstable, 130 if interrupted.",
        scenario=RUN_DEFAULT,
    )
    rn.add_argument("--mode", choices=("lockstep", "realtime"), help="clock mode (default: the scenario's)")
    rn.add_argument(
        "--scale", type=_positive("--scale"), help="realtime: simulated seconds per wall second (1 = real time)"
    )
    rn.add_argument("--seed", type=int, default=0, help="seed of the link emulator (loss, jitter)")
    rn.add_argument("--out", type=Path, help="run folder (default: a new runs/<run>)")
    rn.add_argument("--force", action="store_true", help="replace the run in an existing --out folder")
    rn.add_argument("--duration", type=_positive("--duration"), help="simulated time [s] (default: the scenario's)")
    rn.add_argument(
        "--reference",
        action="store_true",
        help="run the in-process reference instead of processes (same result as lockstep; its run folder has "
        "no MCAP and no logs)",
    )
    rn.add_argument(
        "--deployment",
        type=Path,
        metavar="DIR",
        help="use the Zenoh configuration `gridswarm deploy` wrote in DIR (TLS, its run name and endpoint) "
        "instead of the run's own loopback one",
    )
    rn.add_argument(
        "--agents-per-process",
        type=int,
        metavar="N",
        help="agents hosted by one process, each still its own Zenoh session and identity (default: 1 while "
        "agents <= 4 per core, else about two agent processes per core)",
    )
    rn.add_argument(
        "--view",
        nargs="?",
        const="native",
        choices=("native", "web"),
        help="live view while the run goes on: the replay's dashboard in the native Rerun viewer (--view) or "
        "the web viewer on 127.0.0.1 (--view web; the URL is printed)",
    )
    rn.add_argument("--web-port", type=int, default=0, help="--view web: HTTP port (default: a free one)")
    rn.add_argument(
        "--view-hold",
        action=argparse.BooleanOptionalAction,
        help="--view web: keep the viewer up after the run until Ctrl-C (default: when stdin is a terminal)",
    )
    rn.add_argument("--json", action="store_true", help="print summary.json")

    sw = verb(
        "sweep",
        _sweep_verb,
        "a family of runs on Dask: the grid of --set lists x seeds, each run its own folder",
        "Runs every combination of the --set value lists (times --seeds) on dask.distributed: a local\n"
        "cluster of --workers processes, or the scheduler of `dask scheduler` / `dask worker` on several\n"
        "machines (--scheduler). Each run is the single run `gridswarm run SCENARIO --set ...` would be,\n"
        "in DIR/<id> (summary.json, scenario.toml; run.mcap for swarm runs); a bad value fails only its\n"
        "own run. Writes DIR/results.parquet and .csv (one row per run: its parameters, status, worker,\n"
        'wall time, the summary\'s numbers). --json prints {"engine": "dask", "scheduler", "runs": [{"id",\n'
        '"params", "status", "error", "worker", "wall_s", "summary", "out"}]}. Exit 1 if a run failed.\n'
        "See docs/sweeps.md.",
        sets=False,
    )
    sw.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help='a swept value: its values comma-separated (TOML values, e.g. 0.01,0.02 or \'"ring","chain"\'), '
        "or START:STOP:STEP (the stop included); repeatable: the grid is their product",
    )
    sw.add_argument("--seeds", type=int, default=1, metavar="N", help="seeds 0..N-1 of the link emulator per point")
    how = sw.add_mutually_exclusive_group()
    how.add_argument("--reference", action="store_true", help="the in-process reference (no processes, no MCAP)")
    how.add_argument("--mode", choices=("lockstep", "realtime"), help="clock mode (default: the scenario's)")
    sw.add_argument("--duration", type=_positive("--duration"), help="simulated time [s] (default: the scenario's)")
    where = sw.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=int, metavar="N", help="local worker processes (default: one per core; 1 for realtime)"
    )
    where.add_argument("--scheduler", metavar="ADDR", help="a running Dask scheduler, e.g. tcp://10.0.0.5:8786")
    sw.add_argument("--out", type=Path, metavar="DIR", help="the sweep's folder (default: a new sweeps/<name>)")
    sw.add_argument("--resume", action="store_true", help="go on with the sweep in DIR: skip the runs that finished")
    sw.add_argument("--plot", metavar="METRIC", help="plot a summary number against the swept parameter (PNG in DIR)")
    sw.add_argument("--json", action="store_true", help="print the runs as JSON")

    de = verb(
        "deploy",
        _deploy,
        "write a run's deployment: Zenoh router and client configurations, access control, compose file",
        "Writes DIR/deploy/router.json5 (listener, authentication, access control: deny by default, each\n"
        "process only its own keys), DIR/deploy/clients/<principal>.json5 (one per process, given to it\n"
        "as GS_ZENOH_CONFIG), DIR/deploy/deployment.json and DIR/docker-compose.yml (one service per\n"
        "process, each mounting only its own key); with --certs, DIR/certs/ (one key and certificate per\n"
        "principal, keys 0600, signed by the deployment's CA in DIR/ca: made once, then kept). A DIR that\n"
        "holds a deployment is rewritten only with --force, keeping the CA and the certificates that are\n"
        "still right: that is how a deployment grows. See docs/deployment.md and docs/security.md.",
    )
    de.add_argument("--out", type=Path, required=True, help="folder to write into")
    de.add_argument("--run", default="demo", help="run name: the key prefix gs/<run>/ (default: demo)")
    de.add_argument(
        "--endpoint", default="tls/router:7447", help="where the processes reach the router (default: tls/router:7447)"
    )
    de.add_argument("--listen", help="where the router listens (default: the endpoint's port on every interface)")
    de.add_argument(
        "--cert-root",
        default="/certs",
        help="where the processes find the certificates (default: /certs, where the compose services mount them)",
    )
    de.add_argument(
        "--certs", action="store_true", help="also write the per-principal certificates (the CA too, the first time)"
    )
    de.add_argument(
        "--force",
        action="store_true",
        help="rewrite a deployment already in DIR, keeping its CA and the certificates still right",
    )

    ln = verb(
        "links",
        _links,
        "show or change the link impairments of a run in progress",
        "Finds the run in progress (or the one named by --run) and asks its bridge. Quote the edges:\n"
        "`gridswarm links cut 'DG3->DG4'` (-> is a shell redirect otherwise). --json prints\n"
        '{"ok", "text", "links": [{"src", "dst", "delay_s", "jitter_s", "loss", "cut", "sent", "delivered",\n'
        '"dropped"}]}.',
        scenario=False,
    )
    ln.add_argument("op", choices=("set", "cut", "restore", "show"))
    ln.add_argument(
        "edges",
        nargs="?",
        default="",
        help="'3->4' or 'DG3->DG4' (one direction), '2-3' (both), comma-separated; none: every link",
    )
    ln.add_argument("--delay", help="link delay, e.g. 50ms")
    ln.add_argument("--jitter", help="uniform extra delay, e.g. 5ms")
    ln.add_argument("--loss", type=float, help="loss probability 0..1")
    ln.add_argument("--run", help="run name (default: the one run in progress)")
    ln.add_argument("--endpoint", help="Zenoh router of the run (default: from the run's state file)")
    ln.add_argument("--json", action="store_true", help="print the reply as JSON")

    dp = verb(
        "dispatch",
        _dispatch,
        "economic dispatch offline: the centralised optimum and the consensus algorithms side by side",
        "Runs the centralised dispatch and, on links with the given delays, the proposed consensus ED\n"
        "(triggered and not) and the reference algorithm of Yang et al. (triggered and not): Table 5.3 of\n"
        "the thesis. SCENARIO needs a [dispatch] section (it may have no network). --json prints\n"
        '{"demand_mw", "start", "status", "failed", "centralised": {"lambda", "p_mw", "cost_per_h", "feasible"},\n'
        '"runs": [{"algorithm", "delay_s", "cost_per_h", "p_gen_mw", "p_mw", "lambda", "iterations", "messages",\n'
        '"converged", "e_bal_mw", "status", "must_balance", "wall_time_to_converge_s"}]}; with --bench, the\n'
        '100-agent timing {"agents", "links", "cases": [...]}. Exit status 1 when a run that keeps the demand\n'
        "by construction (triggered icost with limits = carry, triggered ref.) ends unbalanced or not converged\n"
        "(docs/dispatch.md), 2 on bad input.",
        scenario=DISPATCH_DEFAULT,
    )
    dp.add_argument("--delays", metavar="S,S,...", help="link delays [s] (default: the scenario's delay_s)")
    dp.add_argument("--plot", type=Path, metavar="DIR", help="folder for PNG plots")
    dp.add_argument("--bench", action="store_true", help="time the consensus on 100 agents (no SCENARIO)")
    dp.add_argument("--json", action="store_true", help="print the result as JSON")

    bk = verb(
        "blackstart",
        _blackstart,
        "the black-start protocol offline (Chapter 6): one run, or the orphan race over seeded orderings",
        "Runs the DG agents and the DSO of a [blackstart] scenario on the offline harness: ideal\n"
        "converters, the feeder's switch topology, the per-hop delays; no plant, no processes (for the\n"
        "plant-coupled black start use `gridswarm run`). With --orderings N, N runs with seeded orders of\n"
        "same-instant deliveries and random power-up offsets count how often the first grid action's\n"
        'simultaneous energisation leaves an orphan. --json prints {"protocol", "connection_order",\n'
        '"used_graph", "orphans", "switch_times_s", "dso_ended_s", "messages_by_type"} or, with --orderings,\n'
        '{"protocol", "orderings", "horizon_s", "energised_together", "with_orphans", "runs": [{"seed", "orphans"}]}.',
    )
    bk.add_argument("--protocol", choices=("hardened", "literal"), help="override [blackstart] protocol")
    bk.add_argument("--orderings", type=int, metavar="N", help="the orphan race over N seeded orderings")
    bk.add_argument(
        "--horizon", type=float, metavar="S", help="simulated time [s] (default: [run] duration; 8 with --orderings)"
    )
    bk.add_argument("--json", action="store_true", help="print the result as JSON")

    rp = verb(
        "replay",
        _replay,
        "turn a run's MCAP into a Rerun recording (and view it)",
        "Writes the .rrd (default: next to the MCAP) with a ready-made layout and prints its path.",
        scenario=False,
    )
    rp.add_argument("mcap", type=Path, help="the run's run.mcap")
    rp.add_argument("--rrd", type=Path, help="output .rrd (default: next to the MCAP)")
    rp.add_argument(
        "--repair",
        action="store_true",
        help="first write a finished copy of an MCAP cut short (recorder killed), MCAP.repaired.mcap, "
        "that every MCAP reader opens; replay that",
    )
    view = rp.add_mutually_exclusive_group()
    view.add_argument("--spawn", action="store_true", help="open the native viewer (needs a display)")
    view.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 until Ctrl-C")
    rp.add_argument("--web-port", type=int, default=0, help="HTTP port of the web viewer (default: a free one)")

    roles = (
        "One process of a run, started by `gridswarm run` (or docker-compose); stops on SIGTERM/SIGINT/SIGHUP\n"
        'or Control("stop") on the run\'s control key.'
    )
    for name, func, summary in (
        ("plant", _plant, "the plant process"),
        ("agent", _agent, "one agent process"),
        ("bridge", _bridge, "the communication network process"),
        ("dso", _dso, "the DSO process (grid breaker and, in a black start, the line switches)"),
        ("record", _record, "record every message of a run to MCAP"),
        ("router", _router, "the run's Zenoh router (no zenohd binary needed)"),
        ("view", _view, "the live view's process: the run's messages into a Rerun viewer (gridswarm run --view)"),
    ):
        q = verb(name, func, summary, roles, scenario=name in ("plant", "agent", "bridge", "dso", "view"))
        q.add_argument("--run", required=True, help="run name (key prefix gs/<run>/)")
        q.add_argument(
            "--endpoint", default="tcp/127.0.0.1:17447", help="Zenoh router endpoint (router: where it listens)"
        )
        if name in ("plant", "agent", "bridge", "dso"):
            q.add_argument("--mode", choices=("lockstep", "realtime"), help="clock mode (default: the scenario's)")
        if name in ("plant", "bridge"):
            q.add_argument("--scale", type=_positive("--scale"), help="realtime: sim seconds per wall second")
        if name == "agent":
            q.add_argument(
                "--dg",
                required=True,
                help="converter name, e.g. DG3; several (DG1,DG2,...) run in one process, each its own "
                "session (GS_ZENOH_CONFIG may name the file as .../{principal}.json5)",
            )
        if name == "bridge":
            q.add_argument("--seed", type=int, default=0, help="seed of loss and jitter")
        if name == "plant":
            q.add_argument("--duration", type=_positive("--duration"), help="simulated time [s]")
        if name == "record":
            q.add_argument("--out", type=Path, required=True, help="MCAP file to write (never overwritten)")
            q.add_argument(
                "--scenario",
                help="the run's scenario (a file or a shipped name): named in the MCAP's metadata, and written "
                "into it, resolved, as the attachment scenario.toml",
            )
            q.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help=SET_HELP)
            q.add_argument(
                "--until-end",
                action="store_true",
                help="also stop, the file finished, once the run has ended: the plant's last Clock said done, "
                "the plant has left and so have the roles that end with it (docker compose: no launcher stops it)",
            )
        if name == "view":
            q.add_argument("--connect", required=True, help="the Rerun viewer's gRPC URL (rerun+http://.../proxy)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    warnings.showwarning = _show_warning
    progress.enable(not getattr(args, "json", False))
    try:
        status = args.func(args)
        sys.stdout.flush()  # a reader that went away shows here, not as a traceback at the interpreter's exit
        return status
    except BrokenPipeError:  # stdout's reader went away (`gridswarm scenarios | head`): stop quietly, as `ls` does
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except GridswarmError as exc:
        print(f"gridswarm {args.verb}: error: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, ValueError) else 1
    except KeyboardInterrupt:
        print(f"gridswarm {args.verb}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
