"""The operator's side of ``gridswarm links``: change or show the link impairments of a run in
progress, through the bridge's ``admin/links`` queryable."""

from __future__ import annotations

import re

from gridswarm.bridge import messages as M
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.links import MAX_DELAY_S
from gridswarm.bridge.session import open_session
from gridswarm.errors import InputError, RunError

_UNITS = {"": 1.0, "s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6}


def parse_duration(text: str) -> float:
    """Seconds from "50ms", "10 ms", "0.05", "0.05s", "200us" (a bare number is in seconds)."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*([a-zµ]*)\s*", str(text))
    if not m or m.group(2) not in _UNITS:
        raise InputError(f"duration {text!r} must be a non-negative number with unit s, ms or us (e.g. 50ms)")
    val = float(m.group(1)) * _UNITS[m.group(2)]
    if not val <= MAX_DELAY_S:
        raise InputError(f"duration {text!r}: a link delay or jitter is at most {MAX_DELAY_S:g} s")
    return val


def links_command(
    endpoint: str,
    run: str,
    op: str,
    edges=(),
    delay_s: float | None = None,
    jitter_s: float | None = None,
    loss: float | None = None,
    timeout: float = 2.0,
    config: str | None = None,
) -> M.Reply:
    """Send a LinkCommand to the bridge of ``run`` as its operator (Zenoh configuration ``config``,
    default ``$GS_ZENOH_CONFIG``); its Reply (ok=False: the bridge refused it); RunError if no
    bridge answered within ``timeout`` s."""
    if loss is not None and not 0 <= loss <= 1:
        raise InputError(f"--loss must be a probability in [0, 1], got {loss!r}")
    cmd = M.LinkCommand(op, [list(e) for e in edges], delay_s, jitter_s, loss)
    key = Keys(run).admin_links
    with open_session(endpoint, path=config) as s:
        replies = list(s.get(key, payload=M.encode(cmd), timeout=timeout))
    for r in replies:
        if r.ok is not None:
            return M.decode(M.Reply, r.ok.payload.to_bytes())
    raise RunError(f"no bridge answered on {key} within {timeout:g} s")
