"""Flexible complexity (App. B.2, spec A 1.5): derive a system with chosen levels per element type.

``with_levels(system, lines="static", loads="static", gfr="ideal", lc="static", lpf=True)``
returns a copy; ``None`` keeps an element type as it is. Levels: lines/loads/lc "dynamic" or
"static" (B.9); gfr "full", "static_cc" (B.12) or "ideal" (B.12 + B.13); lpf False drops the
power filters.
"""

from __future__ import annotations

import copy

import numpy as np

from plant.system import System

_RL = {"dynamic": True, "static": False}


def _flag(name: str, value: str) -> bool:
    if value not in _RL:
        raise ValueError(f"{name} level must be 'dynamic' or 'static', got {value!r}")
    return _RL[value]


def with_levels(system: System, *, lines: str | None = None, loads: str | None = None, gfr: str | None = None,
                lc: str | None = None, lpf: bool | None = None) -> System:
    s = copy.deepcopy(system)
    if lines is not None:
        s.net.br_dynamic = np.full(s.net.n_branch, _flag("lines", lines))
    if loads is not None:
        s.loads.dynamic = np.full(s.loads.n, _flag("loads", loads))
    if s.gfr is not None:
        if gfr is not None:
            s.gfr.level = gfr
        if lc is not None:
            s.gfr.lc_dynamic = _flag("lc", lc)
        if lpf is not None:
            s.gfr.lpf = bool(lpf)
    return s


def reduced(system: System) -> System:
    """The reduced model of the benchmarks: algebraic network, ideal-source converters with filters."""
    return with_levels(system, lines="static", loads="static", gfr="ideal", lc="static", lpf=True)
