"""``gridswarm powerflow`` and ``gridswarm simulate``: the plant alone, offline (no middleware, no
control above droop)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from gridswarm.app.cli.options import add_duration, add_json, positive, scenario_of, show, verb
from gridswarm.scenario import SOLVERS


def add(sub: argparse._SubParsersAction) -> None:
    pf = verb(
        sub,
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
    add_json(pf)

    sm = verb(
        sub,
        "simulate",
        _simulate,
        "run the plant alone (no middleware, no control above droop)",
        "Integrates the scenario's model with its [[events]] and prints the final frequency, P, Q and\n"
        '|v| of every source. --json prints {"states", "duration_s", "wall_s", "rtf", "solver",\n'
        '"step_s", "max_abs_initial_derivative", "final": {"freq_pu", "p_pu", "q_pu", "v_pu"}, "files"}.',
    )
    add_duration(sm)
    sm.add_argument("--step", type=positive("--step"), help="integration step [s] (default: the scenario's)")
    sm.add_argument("--solver", choices=SOLVERS, help="integrator (default: the scenario's, usually auto)")
    sm.add_argument("--out", type=Path, help="trajectory file (.npz, load with numpy.load)")
    sm.add_argument("--plot", type=Path, help="standard plots (.png)")
    add_json(sm, "print the summary as JSON")


def _powerflow(args) -> int:
    from gridswarm.app import api

    sc = scenario_of(args)
    show(args, api.powerflow(sc, slack_only=args.slack_only), lambda rep: _powerflow_text(sc.needs_system().name, rep))
    return 0


def _powerflow_text(name: str, rep: dict) -> str:
    lines = [
        f"{name}: converged in {rep['iterations']} iterations",
        f"losses {rep['losses_kw']:.3f} kW, {rep['losses_kvar']:.3f} kvar",
    ]
    for src in rep["sources"]:
        lines.append(
            f"  {src.get('name', ''):>8} bus {src['bus']:>3}: {src['p_kw']:10.3f} kW {src['q_kvar']:10.3f} kvar"
        )
    vm = np.array([b["vm_pu"] for b in rep["buses"]])
    k = int(np.argmin(vm))
    lines.append(f"  min |V| = {vm[k]:.5f} pu at bus {rep['buses'][k]['bus']}")
    return "\n".join(lines)


def _simulate(args) -> int:
    from gridswarm.app import api

    summary = api.simulate(scenario_of(args), args.duration, args.step, args.solver, args.out, args.plot)
    show(args, summary, _simulate_text)
    return 0


def _simulate_text(summary: dict) -> str:
    final = summary["final"]
    lines = [
        f"{summary['scenario']}: {summary['states']} states, {summary['duration_s']} s with {summary['solver']} at "
        f"h = {summary['step_s']:g} s: wall {summary['wall_s']:.3f} s, RTF {summary['rtf']:.1f}, "
        f"max |dx/dt(0)| = {summary['max_abs_initial_derivative']:.2e}"
    ]
    for name in final["freq_pu"]:
        lines.append(
            f"  {name:>6}: f = {final['freq_pu'][name]:.8f} pu  P = {final['p_pu'][name]:.5f}  "
            f"Q = {final['q_pu'][name]:.5f}  |v| = {final['v_pu'][name]:.5f}"
        )
    if "dc_v_pu" in final:
        lines.append("  DC buses: v = " + ", ".join(f"{v:.5f}" for v in final["dc_v_pu"]) + " pu")
    lines += [f"  wrote {f}" for f in summary["files"]]
    return "\n".join(lines)
