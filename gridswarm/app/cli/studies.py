"""``gridswarm dispatch`` and ``gridswarm blackstart``: the economic dispatch (Chapter 5) and the
black-start protocol (Chapter 6) offline, without the plant's processes."""

from __future__ import annotations

import argparse
from pathlib import Path

from gridswarm.app.cli.options import add_json, scenario_of, show, verb
from gridswarm.errors import InputError

DISPATCH_DEFAULT = "ed_4dg_benchmark"  # of a bare `gridswarm dispatch`: Table 5.3 of the thesis


def add(sub: argparse._SubParsersAction) -> None:
    dp = verb(
        sub,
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
    add_json(dp)

    bk = verb(
        sub,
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
    add_json(bk)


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
        show(args, dispatch.bench(), dispatch.format_bench)
        return 0
    result = api.dispatch(
        scenario_of(args, DISPATCH_DEFAULT), _delays(args.delays) if args.delays else None, plot=args.plot
    )
    show(args, result, dispatch.format_table)
    return dispatch.exit_code(result)


def _blackstart(args) -> int:
    from gridswarm.app import blackstart_offline as bo

    sc = scenario_of(args)
    if args.orderings is not None:
        race = bo.orphan_race(sc, args.orderings, args.protocol, args.horizon or 8.0)
        show(args, race, lambda r: _race_text(sc.name, r))
        return 0
    show(args, bo.harness_run(sc, args.protocol, args.horizon), lambda r: _harness_text(sc.name, r))
    return 0


def _race_text(name: str, r: dict) -> str:
    lines = [
        f"{name}, {r['protocol']} protocol: {r['with_orphans']}/{r['orderings']} seeded orderings end with "
        f"an orphan within {r['horizon_s']:g} s ({', '.join(r['energised_together'])} energised together)"
    ]
    lines += [f"  seed {row['seed']}: orphans {', '.join(row['orphans'])}" for row in r["runs"] if row["orphans"]]
    return "\n".join(lines)


def _harness_text(name: str, r: dict) -> str:
    end = "did not end" if r["dso_ended_s"] is None else f"ended at {r['dso_ended_s']:.2f} s"
    return "\n".join(
        (
            f"{name}, {r['protocol']} protocol, offline harness (ideal converters, no plant):",
            f"  connection order: {' '.join(r['connection_order'])}",
            f"  used graph: {', '.join(f'{a}->{b}' for a, b in r['used_graph'])}; orphans: {r['orphans'] or 'none'}",
            f"  switches: {', '.join(f'{s} at {t:g} s' for s, t in r['switch_times_s'].items())}",
            f"  DSO {end}; messages by type: {', '.join(f'{k} {n}' for k, n in r['messages_by_type'].items())}",
        )
    )
