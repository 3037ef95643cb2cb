"""``gridswarm replay``: turn a run's MCAP into a Rerun recording (and view it)."""

from __future__ import annotations

import argparse
from pathlib import Path

from gridswarm.app.cli.options import verb


def add(sub: argparse._SubParsersAction) -> None:
    rp = verb(
        sub,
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
    rp.add_argument(
        "--units",
        choices=("si", "pu"),
        default="si",
        help="the converters' panels in Hz, kV, kW and kvar on the run's bases (si) or in pu",
    )


def _replay(args) -> int:
    from gridswarm.app.replay import replay

    mcap = args.mcap
    if args.repair:
        from gridswarm.bridge.recorder import repair

        mcap, n = repair(args.mcap)
        print(f"wrote {mcap}: a finished copy of {args.mcap} ({n} messages)")
    out = replay(mcap, args.rrd, spawn=args.spawn, web=args.web, web_port=args.web_port, pu=args.units == "pu")
    print(out)
    return 0
