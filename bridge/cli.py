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


def _load(name: str):
    from plant.scenario import load_scenario, resolve_scenario

    return load_scenario(resolve_scenario(name))


def _powerflow(args) -> int:
    from plant import powerflow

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
    from plant.model import Model
    from plant.simulate import simulate

    sc = _load(args.scenario)
    duration = args.duration if args.duration is not None else sc.run.duration
    step = args.step if args.step is not None else sc.run.step
    solver = args.solver or sc.run.solver
    model = Model(sc.system)
    x0 = model.initial_state()
    f0 = float(np.max(np.abs(model.rhs(0.0, x0))))
    events = [e for e in sc.events if e.t <= duration]
    traj = simulate(model, duration, step, solver, events, record_every=sc.run.record_every, x0=x0)
    files = []
    if args.out:
        files.append(str(traj.save(args.out)))
    if args.plot:
        files.append(str(traj.plot(args.plot)))
    o = traj.outputs
    summary = dict(states=model.n, duration_s=duration, wall_s=traj.meta["wall_s"], rtf=traj.meta["rtf"],
                   solver=traj.meta["solver"], step_s=step, max_abs_initial_derivative=f0,
                   final=dict(freq_pu=o["freq"][-1].tolist(), p_pu=o["P"][-1].tolist(), q_pu=o["Q"][-1].tolist(),
                              v_pu=o["v"][-1].tolist()),
                   files=files)
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    print(f"{sc.name}: {model.n} states, {duration} s with {summary['solver']} at h = {step:g} s: "
          f"wall {summary['wall_s']:.3f} s, RTF {summary['rtf']:.1f}, max |dx/dt(0)| = {f0:.2e}")
    for k, name in enumerate(traj.converter_names):
        print(f"  {name:>6}: f = {o['freq'][-1][k]:.8f} pu  P = {o['P'][-1][k]:.5f}  Q = {o['Q'][-1][k]:.5f}  "
              f"|v| = {o['v'][-1][k]:.5f}")
    for f in files:
        print(f"  wrote {f}")
    return 0


def _bench(args) -> int:
    from plant import bench

    result = bench.run(quick=args.quick, repeats=args.repeats)
    print(json.dumps(result, indent=1) if args.json else bench.format_table(result))
    return 0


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
    sm.add_argument("--solver", choices=("auto", "emt", "reduced", "implicit"))
    sm.add_argument("--out", type=Path, help="trajectory file (.npz, load with numpy.load)")
    sm.add_argument("--plot", type=Path, help="standard plots (.png)")
    sm.add_argument("--json", action="store_true")
    sm.set_defaults(func=_simulate)

    bn = sub.add_parser("bench", help="plant speed and accuracy against scipy's solve_ivp")
    bn.add_argument("--quick", action="store_true", help="short runs (seconds), same report shape")
    bn.add_argument("--repeats", type=int, default=3)
    bn.add_argument("--json", action="store_true")
    bn.set_defaults(func=_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        print(f"gridswarm {args.verb}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
