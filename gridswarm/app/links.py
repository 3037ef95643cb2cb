"""``gridswarm links``: show or change the link impairments of a run in progress, as its operator,
through the bridge's ``admin/links`` queryable (docs/wire.md, "The bridge").

An operator's command must answer at once (under a second on a small machine), so this path loads
no model: ``gridswarm/__main__.py`` runs this verb without gridswarm/app/cli.py, whose scenario
layer (numpy, scipy) costs more than a second of CPU to import. A call is one Zenoh session to the
run's router, opened directly (no scouting), and one query that ends with the bridge's reply.
"""

from __future__ import annotations

import argparse
import json
import re
import sys

import msgspec
import zenoh

from gridswarm.agents.graph import parse_edges
from gridswarm.app.command import OneLineParser, exit_status
from gridswarm.app.runstate import find_run
from gridswarm.bridge import messages as M
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.session import open_session
from gridswarm.errors import InputError, RunError

TIMEOUT_S = 5.0  # [wall s] for the bridge's reply; a lockstep run gives it at its next period start
SUMMARY = "show or change the link impairments of a run in progress"
DETAIL = (
    "Finds the run in progress (or the one named by --run; one whose router does not answer is\n"
    "refused) and asks its bridge, which says the sim time t the change took effect at (lockstep:\n"
    "the next period start). Quote the edges: `gridswarm links cut 'DG3->DG4'` (-> is a shell\n"
    'redirect otherwise). --json prints {"ok", "text", "t", "links": [{"src", "dst", "delay_s",\n'
    '"jitter_s", "loss", "cut", "sent", "delivered", "dropped"}]}. Exit 2 if the bridge refuses it.'
)

_UNITS = {"": 1.0, "s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6}


def parse_duration(text: str) -> float:
    """Seconds from "50ms", "10 ms", "0.05", "0.05s", "200us" (a bare number is in seconds)."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*([a-zµ]*)\s*", str(text))
    if not m or m.group(2) not in _UNITS:
        raise InputError(f"duration {text!r} must be a non-negative number with unit s, ms or us (e.g. 50ms)")
    val = float(m.group(1)) * _UNITS[m.group(2)]
    if not val <= M.MAX_DELAY_S:
        raise InputError(f"duration {text!r}: a link delay or jitter is at most {M.MAX_DELAY_S:g} s")
    return val


def command(op: str, edges=(), delay_s=None, jitter_s=None, loss=None) -> M.LinkCommand:
    if loss is not None and not 0 <= loss <= 1:
        raise InputError(f"--loss must be a probability in [0, 1], got {loss!r}")
    return M.LinkCommand(op, [list(e) for e in edges], delay_s, jitter_s, loss)


def ask(session: zenoh.Session, run: str, cmd: M.LinkCommand, timeout: float = TIMEOUT_S) -> M.Reply:
    """The bridge's Reply to ``cmd`` (ok=False: refused), as soon as it is in; RunError if no
    bridge answered within ``timeout`` s."""
    key = Keys(run).admin_links
    for r in session.get(key, payload=M.encode(cmd), timeout=timeout):
        if r.ok is not None:
            return M.decode(M.Reply, r.ok.payload.to_bytes())
    raise RunError(f"no bridge answered on {key} within {timeout:g} s")


def links_command(
    endpoint: str,
    run: str,
    op: str,
    edges=(),
    delay_s: float | None = None,
    jitter_s: float | None = None,
    loss: float | None = None,
    timeout: float = TIMEOUT_S,
    config: str | None = None,
) -> M.Reply:
    """Send a LinkCommand to the bridge of ``run`` as its operator (Zenoh configuration ``config``,
    default ``$GS_ZENOH_CONFIG``); its Reply (``t``: the sim time it took effect at [s])."""
    cmd = command(op, edges, delay_s, jitter_s, loss)
    with open_session(endpoint, path=config) as s:
        return ask(s, run, cmd, timeout)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The verb's arguments (also the ones gridswarm/app/cli.py lists)."""
    p.add_argument("op", choices=("set", "cut", "restore", "show"))
    p.add_argument(
        "edges",
        nargs="?",
        default="",
        help="'3->4' or 'DG3->DG4' (one direction), '2-3' (both), comma-separated; none: every link",
    )
    p.add_argument("--delay", help="link delay, e.g. 50ms")
    p.add_argument("--jitter", help="uniform extra delay, e.g. 5ms")
    p.add_argument("--loss", type=float, help="loss probability 0..1")
    p.add_argument("--run", help="run name (default: the one run in progress)")
    p.add_argument("--endpoint", help="Zenoh router of the run (default: from the run's state file)")
    p.add_argument("--json", action="store_true", help="print the reply as JSON")


def run(args: argparse.Namespace) -> int:
    """The verb: 0, or 2 when the bridge refused the command (no reply at all raises RunError)."""
    if args.op == "set" and args.delay is None and args.jitter is None and args.loss is None:
        raise InputError("links set needs at least one of --delay, --jitter, --loss")
    delay_s = parse_duration(args.delay) if args.delay else None
    jitter_s = parse_duration(args.jitter) if args.jitter else None
    if args.endpoint and args.run:  # the operator's configuration: $GS_ZENOH_CONFIG
        run_name, endpoint, agents, config = args.run, args.endpoint, None, None
    else:
        info = find_run(args.run)
        run_name, endpoint, agents = info["run"], args.endpoint or info["endpoint"], info["agents"]
        config = info.get("zenoh_config")
    with open_session(endpoint, path=config) as s:
        if args.op != "show" and args.edges and agents is None:  # no state file: the bridge knows the converters
            shown = ask(s, run_name, M.LinkCommand("show"))
            agents = sorted({n for ln in shown.links for n in (ln.src, ln.dst)})
        try:
            edges = parse_edges(args.edges, agents) if args.op != "show" and args.edges else []
        except ValueError as exc:
            raise InputError(f"links {args.op}: {exc}") from None
        rep = ask(s, run_name, command(args.op, edges, delay_s, jitter_s, args.loss))
    show(rep, args.json)
    return 0 if rep.ok else 2


def show(rep: M.Reply, as_json: bool) -> None:
    """The reply on stdout (a refusal's text on stderr): the change and the sim time it took effect
    at, then every link."""
    if as_json:
        print(json.dumps(msgspec.to_builtins(rep), indent=1))
        return
    print(f"{rep.text} at t = {rep.t:.4f} s" if rep.ok else rep.text, file=sys.stdout if rep.ok else sys.stderr)
    for ln in rep.links:
        state = "CUT" if ln.cut else f"{ln.delay_s * 1e3:.1f} ms +{ln.jitter_s * 1e3:.1f} ms, loss {ln.loss:.0%}"
        print(f"  {ln.src}->{ln.dst}: {state}; sent {ln.sent}, delivered {ln.delivered}, dropped {ln.dropped}")


def main(argv: list[str]) -> int:
    """``gridswarm links ARGS`` (``argv``: the arguments after the verb); the exit status."""
    fmt = argparse.RawDescriptionHelpFormatter
    p = OneLineParser(prog="gridswarm links", description=f"{SUMMARY}.\n\n{DETAIL}", formatter_class=fmt)
    add_arguments(p)
    args = p.parse_args(argv)
    return exit_status("links", lambda: run(args))
