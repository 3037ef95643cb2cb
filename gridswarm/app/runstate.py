"""The state files of the runs in progress: how ``gridswarm links`` finds a run on this machine.

While it runs, the launcher keeps ``<XDG_STATE_HOME>/gridswarm/runs/<run>.json`` (run, endpoint,
operator's Zenoh configuration, agents, folder, launcher pid, start time). A run is live when its
launcher is alive and its router accepts a connection: a file left by a killed launcher whose pid
has been reused, or a run whose router has died while the launcher winds down, is not. Imports no
Zenoh and no model, so a command that only looks runs up starts fast.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

from gridswarm.errors import InputError

PROBE_S = 0.5  # [wall s] the longest wait for a router to accept a TCP connection


def state_dir() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or os.path.expanduser("~/.local/state")
    return Path(base) / "gridswarm" / "runs"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def live_runs() -> list[dict]:
    """The runs of this user whose launcher is alive, newest first (their routers unchecked)."""
    runs = []
    for path in state_dir().glob("*.json"):
        try:
            info = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if _pid_alive(int(info.get("pid", -1))):
            runs.append(info)
    return sorted(runs, key=lambda r: r.get("started", 0), reverse=True)


def router_answers(endpoint: str, timeout: float = PROBE_S) -> bool:
    """Whether something accepts a TCP connection at a ``tcp/`` or ``tls/`` Zenoh endpoint
    (``tcp/127.0.0.1:7447``, ``tls/[::1]:7447``); an endpoint of another protocol is not probed."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.split("#")[0].rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit():
        return True
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout).close()
    except OSError:
        return False
    return True


def find_run(name: str | None) -> dict:
    """The live run called ``name``, or the only live one; InputError otherwise, naming the runs
    whose launcher is alive but whose router does not answer."""
    runs = live_runs()
    if name:
        info = next((r for r in runs if r["run"] == name), None)
        if info is None:
            listed = f" (in progress: {', '.join(r['run'] for r in runs)})" if runs else ""
            raise InputError(f"no run {name!r} in progress{listed}")
        if not router_answers(info["endpoint"]):
            raise InputError(
                f"run {name!r}: no router answers at {info['endpoint']} (the run is starting or ending, or its "
                "router died)"
            )
        return info
    up = [r for r in runs if router_answers(r["endpoint"])]
    if not up:
        why = "; ".join(f"{r['run']} has no router answering at {r['endpoint']}" for r in runs)
        raise InputError(f"no run in progress: {why}" if runs else "no run in progress (start one with gridswarm run)")
    if len(up) > 1:
        raise InputError(f"{len(up)} runs in progress: choose one with --run ({', '.join(r['run'] for r in up)})")
    return up[0]
