"""``gridswarm bench``: the plant's speed and accuracy against scipy's solve_ivp, its scaling with
the feeder's size, or the whole swarm's as processes."""

from __future__ import annotations

import argparse

from gridswarm.app.cli.options import add_duration, add_json, show, verb


def add(sub: argparse._SubParsersAction) -> None:
    bn = verb(
        sub,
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
    add_duration(bn, "--swarm: simulated seconds per case (default 5)")
    add_json(bn)
    bn.add_argument(
        "--scaling",
        action="store_true",
        help="the plant's EMT cost per simulated second on 1, 2, 5, 10 copies of the 69-bus feeder "
        "(69..690 buses) and the exponent of its fit",
    )


def _bench(args) -> int:
    if args.swarm:
        from gridswarm.app import bench_swarm

        show(args, bench_swarm.run(duration_s=args.duration or (1.0 if args.quick else 5.0)), bench_swarm.format_table)
        return 0
    from gridswarm.app import bench

    if args.scaling:
        kw = dict(feeders=(1, 2), duration=0.05, repeats=1) if args.quick else dict(repeats=args.repeats)
        show(args, bench.scaling(**kw), bench.format_scaling)
        return 0
    show(args, bench.run(quick=args.quick, repeats=args.repeats), bench.format_table)
    return 0
