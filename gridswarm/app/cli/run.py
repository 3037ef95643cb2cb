"""``gridswarm run``: launch the swarm (or its in-process reference), summarise the run, and say
its health in the exit status."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gridswarm.app.cli.options import add_duration, add_json, add_mode, positive, scenario_of, show, verb
from gridswarm.errors import InputError

RUN_DEFAULT = "default"  # the scenario of a bare `gridswarm run`
RUN_EXIT = {"ok": 0, "error": 1, "degraded": 3, "unstable": 4, "interrupted": 130}  # by summary.json "status"


def add(sub: argparse._SubParsersAction) -> None:
    rn = verb(
        sub,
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
    add_mode(rn)
    rn.add_argument(
        "--scale", type=positive("--scale"), help="realtime: simulated seconds per wall second (1 = real time)"
    )
    rn.add_argument("--seed", type=int, default=0, help="seed of the link emulator (loss, jitter)")
    rn.add_argument("--out", type=Path, help="run folder (default: a new runs/<run>)")
    rn.add_argument("--force", action="store_true", help="replace the run in an existing --out folder")
    add_duration(rn)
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
    add_json(rn, "print summary.json")


def _run(args) -> int:
    from gridswarm.app import api
    from gridswarm.app.launcher import new_run_name
    from gridswarm.app.run_text import format_run

    sc = scenario_of(args, RUN_DEFAULT)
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
        show(args, res.summary, lambda summary: format_run(summary, sc))
    finally:
        res.hold_view()
    return _run_status(res.summary)


def _run_status(res: dict) -> int:
    status = res["status"]
    if status == "error":
        print(f"gridswarm run: {res['ended_by']}", file=sys.stderr)
    elif status in ("degraded", "unstable"):
        print(f"gridswarm run: {status}: {'; '.join(res['health']['reasons'])}", file=sys.stderr)
    return RUN_EXIT[status]
