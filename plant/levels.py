"""Flexible complexity (App. B.2, §A.2.2): derive a system with chosen levels per element type.

``with_levels(system, lines="static", loads="static", gfr="ideal", lc="static", lpf=True)``
returns a copy; ``None`` keeps an element type as it is. Levels: lines/loads/lc "dynamic" or
"static" (B.9); gfr "full", "static_cc" (B.12) or "ideal" (B.12 + B.13), for all converters or
per converter as a dict {name: level} (the others keep theirs); lpf False drops the power filters.
"""

from __future__ import annotations

import copy

import numpy as np

from .system import System

_RL = {"dynamic": True, "static": False}


def _flag(name: str, value: str) -> bool:
    if value not in _RL:
        raise ValueError(f"{name} level must be 'dynamic' or 'static', got {value!r}")
    return _RL[value]


def with_levels(
    system: System,
    *,
    lines: str | None = None,
    loads: str | None = None,
    gfr: str | dict | None = None,
    lc: str | None = None,
    lpf: bool | None = None,
) -> System:
    s = copy.deepcopy(system)
    if lines is not None:
        s.net.br_dynamic = np.full(s.net.n_branch, _flag("lines", lines))
    if loads is not None:
        s.loads.dynamic = np.full(s.loads.n, _flag("loads", loads))
    if s.gfr is not None:
        if isinstance(gfr, dict):
            unknown = sorted(set(gfr) - set(s.gfr.names))
            if unknown:
                raise ValueError(f"gfr levels for {unknown}: no such converter (converters: {list(s.gfr.names)})")
            s.gfr.level = tuple(gfr.get(nm, lv) for nm, lv in zip(s.gfr.names, s.gfr.levels))
        elif gfr is not None:
            s.gfr.level = gfr
        if lc is not None:
            s.gfr.lc_dynamic = _flag("lc", lc)
        if lpf is not None:
            s.gfr.lpf = bool(lpf)
    return s


def reduced(system: System) -> System:
    """The reduced model of the benchmarks: algebraic network, ideal-source converters with filters."""
    return with_levels(system, lines="static", loads="static", gfr="ideal", lc="static", lpf=True)


def levels_from_relevance(
    groups: dict[str, float], threshold: float, converters: dict[str, dict[str, float]] | None = None
) -> dict:
    """Complexity levels for ``with_levels`` from the largest relevance coefficient of each element
    type (``groups``: the element names of gridswarm.app.analyze.element_of, the groups of Table 3.7):
    an element type whose every state is below ``threshold`` becomes algebraic (App. B.2). Lines,
    Loads, Lc -> static; CC with Lf -> static current loop (B.12), with VC and Cf too -> ideal source
    (B.13); LPFP and LPFQ -> no power filters (kept when a converter is an ideal source, whose
    droop would otherwise form an algebraic loop). With ``converters`` (converter name -> its own
    groups) the converter level is chosen per converter, as the RC-informed model of section 3.6.2
    keeps the inner loops of VSC1 only; a dict {name: level} when they differ."""
    low = {g for g, rc in groups.items() if rc < threshold}
    kw: dict = {}
    for group, key in (("Lines", "lines"), ("Loads", "loads"), ("Lc", "lc")):
        if group in low:
            kw[key] = "static"

    def level(low_set: set) -> str:
        if not {"CC", "Lf"} <= low_set:
            return "full"
        return "ideal" if {"VC", "Cf"} <= low_set and kw.get("lc") == "static" else "static_cc"

    per = (
        {name: level({g for g, rc in own.items() if rc < threshold}) for name, own in converters.items()}
        if converters
        else {"all": level(low)}
    )
    if len(set(per.values())) > 1:
        kw["gfr"] = per
    elif set(per.values()) != {"full"}:
        kw["gfr"] = next(iter(per.values()))
    if {"LPFP", "LPFQ"} <= low and "ideal" not in per.values():
        kw["lpf"] = False
    return kw
