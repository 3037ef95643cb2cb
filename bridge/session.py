"""Zenoh session set-up with the project's defaults (shared/notes/middleware.md sections 1, 7).

Default: every process is a client of one router (a Python session in router mode: no zenohd
binary is needed) at ``tcp/127.0.0.1:<port>``; multicast scouting off; nothing listens beyond
127.0.0.1. ``GS_ZENOH_CONFIG`` (a json5 file) replaces these defaults for multi-machine
deployments (routers, TLS, access control). Always close sessions (``with open_session(...)``):
a live callback subscriber keeps a process from exiting.
"""

from __future__ import annotations

import json
import os
import signal
import threading

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:17447"


def config(mode: str = "client", connect=(DEFAULT_ENDPOINT,), listen=()) -> zenoh.Config:
    path = os.environ.get("GS_ZENOH_CONFIG")
    if path:
        return zenoh.Config.from_file(path)
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    # Shared memory (on by default above 3 kB) stalled the plant's larger profile messages by ~0.1 s
    # every few seconds in realtime runs; loopback TCP is fast enough for this traffic.
    c.insert_json5("transport/shared_memory/enabled", "false")
    # Publishers stamp their samples (HLC time): the bridge times link delays from the sender's put.
    c.insert_json5("timestamping/enabled", '{"router": true, "peer": true, "client": true}')
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return c


def open_session(endpoint: str = DEFAULT_ENDPOINT, mode: str = "client") -> zenoh.Session:
    """A client (or peer) session connected to ``endpoint``."""
    return zenoh.open(config(mode, connect=[endpoint]))


def run_router(endpoint: str = DEFAULT_ENDPOINT, stop: threading.Event | None = None) -> None:
    """Serve as the run's Zenoh router until SIGTERM/SIGINT (or ``stop`` is set)."""
    stop = stop or threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(config("router", connect=[], listen=[endpoint])):
        stop.wait()
