"""``gridswarm links``: show or change the link impairments of a run in progress, through its
bridge."""

from __future__ import annotations

import argparse
import json
import sys

from gridswarm.app.cli.options import add_json, verb
from gridswarm.errors import InputError


def add(sub: argparse._SubParsersAction) -> None:
    ln = verb(
        sub,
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
    add_json(ln, "print the reply as JSON")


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
