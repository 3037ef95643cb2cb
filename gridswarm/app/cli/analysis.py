"""``gridswarm analyze``: the small-signal analysis of the closed loop (eigenvalues, participation,
state relevance, delay sweep) and the re-synchronisation studies of Chapter 4."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from gridswarm.app.cli.options import add_json, scenario_of, show, verb
from gridswarm.errors import InputError


def add(sub: argparse._SubParsersAction) -> None:
    an = verb(
        sub,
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
    add_json(an, "print the report as JSON")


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
    sc = scenario_of(args)
    if args.sync_sweeps:
        out["sync_sweeps"] = sa.sync_sweeps(sc, plots=args.plots)
    if args.md_sweep:
        out["md_sweep"] = sa.md_sweep(sc, list(_sweep(args.md_sweep, "--md-sweep")), plots=args.plots)

    def text(res: dict) -> str:
        parts = [sa.format_md_sweep(res["md_sweep"])] if "md_sweep" in res else []
        parts += [sa.format_sync_sweeps(res["sync_sweeps"])] if "sync_sweeps" in res else []
        return "\n".join(parts)

    show(args, out, text)
    return 0


def _analyze(args) -> int:
    from gridswarm.app.analyze import format_report, report

    if args.sync_sweeps or args.md_sweep:
        return _sync_analysis(args)
    eig = args.eig or not (args.participation or args.relevance or args.delay_sweep)
    rep = report(
        scenario_of(args),
        eig=eig or args.participation,
        participation=args.participation,
        rel=args.relevance or args.reduce is not None,
        delays=_sweep(args.delay_sweep) if args.delay_sweep else None,
        plots=args.plots,
        reduce=args.reduce,
        inputs=args.inputs.split(","),
        outputs=args.outputs.split(","),
    )
    show(args, rep, format_report)
    return 0
