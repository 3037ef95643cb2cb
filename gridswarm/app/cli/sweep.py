"""``gridswarm sweep``: a family of runs on Dask, the grid of --set value lists times seeds."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gridswarm.app.cli.options import add_duration, add_json, add_mode, verb
from gridswarm.app.tables import num


def add(sub: argparse._SubParsersAction) -> None:
    sw = verb(
        sub,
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
    add_mode(how)
    add_duration(sw)
    where = sw.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=int, metavar="N", help="local worker processes (default: one per core; 1 for realtime)"
    )
    where.add_argument("--scheduler", metavar="ADDR", help="a running Dask scheduler, e.g. tcp://10.0.0.5:8786")
    sw.add_argument("--out", type=Path, metavar="DIR", help="the sweep's folder (default: a new sweeps/<name>)")
    sw.add_argument("--resume", action="store_true", help="go on with the sweep in DIR: skip the runs that finished")
    sw.add_argument("--plot", metavar="METRIC", help="plot a summary number against the swept parameter (PNG in DIR)")
    add_json(sw, "print the runs as JSON")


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
    print(json.dumps(result.to_json(), indent=1) if args.json else _text(result, plotted))
    if result.failed:
        print(f"gridswarm sweep: {len(result.failed)} of {len(result.rows)} runs failed", file=sys.stderr)
        return 1
    return 0


def _text(result, plotted: Path | None) -> str:
    lines = [f"{len(result.rows)} runs on dask ({result.scheduler or 'nothing left to run'}), in {result.folder}"]
    for r in result.rows:
        params = ", ".join(f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v}" for k, v in r["params"].items())
        s = r["summary"] or {}
        got = r["error"] if r["status"] != "done" else f"frequency error {num(s.get('freq_error_pu'))} pu"
        lines.append(f"  {r['id']}  {params}: {r['status']}; {got}")
    lines.append(f"  wrote {result.folder / 'results.parquet'}, {result.folder / 'results.csv'}")
    if plotted:
        lines.append(f"  wrote {plotted}")
    return "\n".join(lines)
