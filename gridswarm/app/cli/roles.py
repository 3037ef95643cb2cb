"""The processes of a run, one verb each (plant, agent, bridge, dso, record, router, view): started
by ``gridswarm run`` or by a deployment's compose file, never by hand in the ordinary case."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from gridswarm.app.cli.options import add_duration, add_mode, add_sets, positive, scenario_of, verb
from gridswarm.errors import InputError

ROLES_HELP = (
    "One process of a run, started by `gridswarm run` (or docker-compose); stops on SIGTERM/SIGINT/SIGHUP\n"
    'or Control("stop") on the run\'s control key.'
)


def add(sub: argparse._SubParsersAction) -> None:
    for name, func, summary in (
        ("plant", _plant, "the plant process"),
        ("agent", _agent, "one agent process"),
        ("bridge", _bridge, "the communication network process"),
        ("dso", _dso, "the DSO process (grid breaker and, in a black start, the line switches)"),
        ("record", _record, "record every message of a run to MCAP"),
        ("router", _router, "the run's Zenoh router (no zenohd binary needed)"),
        ("view", _view, "the live view's process: the run's messages into a Rerun viewer (gridswarm run --view)"),
    ):
        q = verb(sub, name, func, summary, ROLES_HELP, scenario=name in ("plant", "agent", "bridge", "dso", "view"))
        q.add_argument("--run", required=True, help="run name (key prefix gs/<run>/)")
        q.add_argument(
            "--endpoint", default="tcp/127.0.0.1:17447", help="Zenoh router endpoint (router: where it listens)"
        )
        if name in ("plant", "agent", "bridge", "dso"):
            add_mode(q)
        if name in ("plant", "bridge"):
            q.add_argument("--scale", type=positive("--scale"), help="realtime: sim seconds per wall second")
        if name == "agent":
            q.add_argument(
                "--dg",
                required=True,
                help="converter name, e.g. DG3; several (DG1,DG2,...) run in one process, each its own "
                "session (GS_ZENOH_CONFIG may name the file as .../{principal}.json5)",
            )
        if name == "bridge":
            q.add_argument("--seed", type=int, default=0, help="seed of loss and jitter")
        if name == "plant":
            add_duration(q, "simulated time [s]")
        if name == "record":
            q.add_argument("--out", type=Path, required=True, help="MCAP file to write (never overwritten)")
            q.add_argument(
                "--scenario",
                help="the run's scenario (a file or a shipped name): named in the MCAP's metadata, and written "
                "into it, resolved, as the attachment scenario.toml",
            )
            add_sets(q)
            q.add_argument(
                "--until-end",
                action="store_true",
                help="also stop, the file finished, once the run has ended: the plant's last Clock said done, "
                "the plant has left and so have the roles that end with it (docker compose: no launcher stops it)",
            )
        if name == "view":
            q.add_argument("--connect", required=True, help="the Rerun viewer's gRPC URL (rerun+http://.../proxy)")


def _role_logging() -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(levelname)s %(message)s")


def _plant(args) -> int:
    from gridswarm.plant.role import PlantRole

    sc = scenario_of(args)
    swarm = sc.needs_swarm()
    _role_logging()
    return PlantRole(
        sc,
        args.run,
        args.endpoint,
        args.mode or swarm.plant.mode,
        args.scale or swarm.plant.scale,
        args.duration if args.duration is not None else sc.run.duration,
    ).run()


def _agent(args) -> int:
    from gridswarm.agents.role import AgentRole
    from gridswarm.bridge.role import run_together

    sc = scenario_of(args)
    mode = args.mode or sc.needs_swarm().plant.mode
    try:
        roles = [AgentRole(sc, dg.strip(), args.run, args.endpoint, mode) for dg in args.dg.split(",")]
    except ValueError as exc:
        raise InputError(f"--dg: {exc}") from None
    _role_logging()
    return roles[0].run() if len(roles) == 1 else run_together(roles)


def _bridge(args) -> int:
    from gridswarm.bridge.network import BridgeRole

    sc = scenario_of(args)
    swarm = sc.needs_swarm()
    _role_logging()
    return BridgeRole(
        sc, args.run, args.endpoint, args.mode or swarm.plant.mode, args.scale or swarm.plant.scale, args.seed
    ).run()


def _dso(args) -> int:
    from gridswarm.dso.role import DsoRole

    sc = scenario_of(args)
    try:
        role = DsoRole(sc, args.run, args.endpoint, args.mode or sc.needs_swarm().plant.mode)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    _role_logging()
    return role.run()


def _record(args) -> int:
    from gridswarm.bridge.recorder import RecorderRole

    text = scenario_of(args).to_toml() if args.scenario else ""
    _role_logging()
    return RecorderRole(args.run, args.endpoint, args.out, str(args.scenario or ""), text, args.until_end).run()


def _view(args) -> int:
    from gridswarm.app.live import view

    sc = scenario_of(args)
    _role_logging()
    return view(sc, args.run, args.endpoint, args.connect)


def _router(args) -> int:
    from gridswarm.bridge.router import RouterRole

    _role_logging()
    return RouterRole(args.run, args.endpoint).run()
