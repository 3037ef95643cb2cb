"""Zenoh session set-up with the project's defaults (docs/wire.md, "Sessions").

Default: every process is a client of one router (a Python session in router mode: no zenohd
binary is needed) at ``tcp/127.0.0.1:<port>``; multicast scouting off; nothing listens beyond
127.0.0.1. ``GS_ZENOH_CONFIG`` (a json5 file) replaces these defaults for multi-machine
deployments (routers, TLS, access control); an endpoint given explicitly still wins over the
file's connect endpoints. Always close sessions (``with open_session(...)``): a live callback
subscriber keeps a process from exiting.
"""

from __future__ import annotations

import json
import os
import re

import zenoh

from gridswarm.errors import RunError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:17447"


def config(mode: str = "client", connect=(DEFAULT_ENDPOINT,), listen=()) -> zenoh.Config:
    path = os.environ.get("GS_ZENOH_CONFIG")
    if path:
        c = zenoh.Config.from_file(path)
        if connect:
            c.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if listen:
            c.insert_json5("listen/endpoints", json.dumps(list(listen)))
        return c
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


def zenoh_error(exc: Exception) -> str:
    """Zenoh's error text without the Rust source location it appends ("... at /root/.cargo/...")."""
    return re.sub(r"\s+at \S+\.rs:\d+(:\d+)?\.?", "", str(exc)).strip()


def open_session(endpoint: str = DEFAULT_ENDPOINT, mode: str = "client") -> zenoh.Session:
    """A client (or peer) session connected to ``endpoint``; RunError if it cannot connect."""
    try:
        return zenoh.open(config(mode, connect=[endpoint]))
    except zenoh.ZError as exc:
        raise RunError(f"cannot reach the Zenoh router at {endpoint}: {zenoh_error(exc)}") from None


def open_router(endpoint: str) -> zenoh.Session:
    """A session in router mode listening on ``endpoint`` (and connecting nowhere)."""
    try:
        return zenoh.open(config("router", connect=[], listen=[endpoint]))
    except zenoh.ZError as exc:
        raise RunError(f"cannot listen on {endpoint}: {zenoh_error(exc)}") from None
