"""Zenoh session set-up with the project's defaults (docs/wire.md, "Sessions").

Default: every process is a client of one router (a Python session in router mode: no zenohd
binary is needed) at ``tcp/127.0.0.1:<port>``; multicast scouting off; nothing listens beyond
127.0.0.1. ``GS_ZENOH_CONFIG`` (a json5 file: ``gridswarm deploy`` writes one per role, and
``gridswarm run`` one per child with the run's credentials) replaces these defaults: TLS,
user/password authentication, access control. The mode and the endpoint a process is given always
win over the file's. Always close sessions (``with open_session(...)``): a live callback
subscriber keeps a process from exiting.
"""

from __future__ import annotations

import json
import os
import re

import zenoh

from gridswarm.errors import RunError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:17447"
CONFIG_ENV = "GS_ZENOH_CONFIG"


def config(mode: str = "client", connect=(DEFAULT_ENDPOINT,), listen=(), path: str | None = None) -> zenoh.Config:
    """The session configuration: the file ``path`` (default: ``$GS_ZENOH_CONFIG``) or the
    project's defaults, with ``mode`` and the endpoints given here."""
    path = path or os.environ.get(CONFIG_ENV)
    if path:
        try:
            c = zenoh.Config.from_file(path)
        except (zenoh.ZError, OSError) as exc:
            raise RunError(f"{CONFIG_ENV}={path}: not a Zenoh configuration: {zenoh_error(exc)}") from None
    else:
        c = defaults()
    c.insert_json5("mode", json.dumps(mode))
    if connect or not path:
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen or not path:
        c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return c


def config_file(principal: str) -> str | None:
    """``$GS_ZENOH_CONFIG`` for ``principal``: a path, or a template with ``{principal}`` in it
    (one process hosting several agents gives each agent session its own file)."""
    path = os.environ.get(CONFIG_ENV)
    return path.replace("{principal}", principal) if path else None


def defaults() -> zenoh.Config:
    """The project's session settings; ``gridswarm deploy`` writes the same ones into its files."""
    c = zenoh.Config()
    for key, value in DEFAULTS.items():
        c.insert_json5(key, json.dumps(value))
    return c


DEFAULTS = {
    "scouting/multicast/enabled": False,
    # Shared memory (on by default above 3 kB) stalled the plant's larger profile messages by ~0.1 s
    # every few seconds in realtime runs; loopback TCP is fast enough for this traffic.
    "transport/shared_memory/enabled": False,
    # Publishers stamp their samples (HLC time): the bridge times link delays from the sender's put.
    "timestamping/enabled": {"router": True, "peer": True, "client": True},
}


# Zenoh's runtimes (app, acc, tx, rx, net) on one worker thread, unless ZENOH_RUNTIME says
# otherwise. With the default pools a message crosses threads inside each process it passes; on a
# small machine running a dozen sessions those hand-overs cost more than the work
# (docs/benchmarks.md: lockstep 4.4 -> 3.5 ms per period on 2 cores). A router keeps its receive
# pool: there a put that blocks (BLOCK, a full queue towards a slow subscriber) waits on the receive
# thread for the queue to drain, and on one thread for everything nothing would drain it (a burst
# was lost).
RUNTIME_ENV = "ZENOH_RUNTIME"
ONE_THREAD_RUNTIME = (
    "(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), rx: (handover: app), net: (handover: app))"
)
ROUTER_RUNTIME = "(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), net: (handover: app))"


def _open(c: zenoh.Config, runtime: str) -> zenoh.Session:
    """``zenoh.open`` with the runtime ``runtime`` unless the user chose one. Zenoh reads the
    variable once, when the process's first session opens; it is not left in the environment, so
    the processes this one starts choose for themselves."""
    if RUNTIME_ENV in os.environ:
        return zenoh.open(c)
    os.environ[RUNTIME_ENV] = runtime
    try:
        return zenoh.open(c)
    finally:
        del os.environ[RUNTIME_ENV]


def zenoh_error(exc: Exception) -> str:
    """Zenoh's error text without the Rust source location it appends ("... at /root/.cargo/...")."""
    return re.sub(r"\s+at \S+\.rs:\d+(:\d+)?\.?", "", str(exc)).strip()


def open_session(endpoint: str = DEFAULT_ENDPOINT, mode: str = "client", path=None) -> zenoh.Session:
    """A client (or peer) session connected to ``endpoint`` (with the configuration file ``path``,
    default ``$GS_ZENOH_CONFIG``); RunError if it cannot connect: unreachable, or refused."""
    try:
        return _open(config(mode, connect=[endpoint], path=str(path) if path else None), ONE_THREAD_RUNTIME)
    except zenoh.ZError as exc:
        raise RunError(f"cannot reach the Zenoh router at {endpoint}: {zenoh_error(exc)}") from None


def open_router(endpoint: str) -> zenoh.Session:
    """A session in router mode listening on ``endpoint`` (and connecting nowhere)."""
    try:
        return _open(config("router", connect=[], listen=[endpoint]), ROUTER_RUNTIME)
    except zenoh.ZError as exc:
        raise RunError(f"cannot listen on {endpoint}: {zenoh_error(exc)}") from None
