"""Plant events as typed values: what happens to which element, with its parameters.

An event is checked once, where it enters: a value checks its parameters when it is made (a
scenario's [[events]] when the file loads, gridswarm/scenario/case.py; an operation that arrives
during a run), and ``target_error`` says whether its target is an element it may act on (the loader
asks it of the scenario's elements, ``PlantCore.operate`` of the model's). ``apply`` then carries it
out on a model without a second check.

| value | kind | target | parameters |
| --- | --- | --- | --- |
| ``LoadScale`` | load_scale | a load | ``factor`` (finite, > 0): impedance as given / factor (1 restores it) |
| ``LoadSet`` | load_set | a load | ``p``, ``q`` [pu] (finite): drawn at 1 pu voltage; p = q = 0 opens it |
| ``Breaker`` | breaker | a line, a load, a GFr's or GFl's PCC, the main grid | ``closed`` |
| ``Setpoint`` | setpoint | a GFr | ``omega_star``, ``e_star`` [pu] (finite); either may be left out |
| ``Trip`` | trip | a GFr, a GFl, a machine | none |
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, fields
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from gridswarm.errors import InputError

from .assembly import pairs
from .devices.gfl import GflBlock
from .devices.gfr import GFrBlock

if TYPE_CHECKING:
    from .model import Model


class EventError(InputError):
    """A parameter out of its range: ``key`` names it, ``why`` says what is wrong."""

    def __init__(self, key: str, why: str):
        super().__init__(f"key '{key}' {why}")
        self.key, self.why = key, why


def _finite(key: str, value: float) -> None:
    if not math.isfinite(value):
        raise EventError(key, f"must be a finite number, got {value}")


@dataclass(frozen=True)
class LoadScale:
    """Every branch of load ``target`` at its impedance as given / ``factor``."""

    target: str
    factor: float
    kind: ClassVar[str] = "load_scale"
    targets: ClassVar[tuple[str, ...]] = ("load",)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.factor) and self.factor > 0):
            raise EventError(
                "factor",
                "must be a finite number > 0 (a load is opened by a load_set event with p = 0, q = 0), "
                f"got {self.factor}",
            )


@dataclass(frozen=True)
class LoadSet:
    """Load ``target`` drawing p + jq [pu] at 1 pu voltage; p = q = 0 opens it."""

    target: str
    p: float
    q: float
    kind: ClassVar[str] = "load_set"
    targets: ClassVar[tuple[str, ...]] = ("load",)

    def __post_init__(self) -> None:
        _finite("p", self.p)
        _finite("q", self.q)


@dataclass(frozen=True)
class Breaker:
    """The breaker of ``target`` closed or opened."""

    target: str
    closed: bool
    kind: ClassVar[str] = "breaker"
    targets: ClassVar[tuple[str, ...]] = ("line", "load", "gfr", "gfl", "grid")


@dataclass(frozen=True)
class Setpoint:
    """Secondary set points omega*, E* [pu] of grid-forming converter ``target`` (NaN keeps one)."""

    target: str
    omega_star: float = math.nan
    e_star: float = math.nan
    kind: ClassVar[str] = "setpoint"
    targets: ClassVar[tuple[str, ...]] = ("gfr",)

    def __post_init__(self) -> None:
        given = [(k, v) for k, v in (("omega_star", self.omega_star), ("e_star", self.e_star)) if not math.isnan(v)]
        if not given:
            raise EventError("omega_star", "or 'e_star' must be given for a setpoint event")
        for key, value in given:
            _finite(key, value)


@dataclass(frozen=True)
class Trip:
    """Device ``target`` out of service: its PCC opens for good (a GFl stops injecting)."""

    target: str
    kind: ClassVar[str] = "trip"
    targets: ClassVar[tuple[str, ...]] = ("gfr", "gfl", "sg")


Action = LoadScale | LoadSet | Breaker | Setpoint | Trip
ACTIONS: dict[str, type[Action]] = {a.kind: a for a in (LoadScale, LoadSet, Breaker, Setpoint, Trip)}


def parameters(action: type[Action]) -> dict[str, tuple[str, bool]]:
    """The parameters of an event kind: name -> (type name, required); the type names are the
    annotations as written ("float", "bool"), which this module keeps as strings."""
    return {f.name: (str(f.type), f.default is MISSING) for f in fields(action) if f.name != "target"}


def params_of(ev: Action) -> dict:
    """The parameters ``ev`` was made with (a set point left out is not listed)."""
    out = {f.name: getattr(ev, f.name) for f in fields(ev) if f.name != "target"}
    return {k: v for k, v in out.items() if not (isinstance(ev, Setpoint) and math.isnan(v))}


def target_error(ev: Action, element_kind: str | None) -> str | None:
    """Why ``ev`` cannot act on its target, an element of kind ``element_kind`` (None: no element
    of that name), or None: the one rule for the scenario loader and for operations during a run."""
    if element_kind in ev.targets:
        return None
    what = f"is a {element_kind}" if element_kind is not None else "is not an element of the scenario"
    return f"target {ev.target!r} {what}; a {ev.kind} event needs a {' or '.join(ev.targets)}"


def setpoint_vectors(ev: Setpoint, index: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(omega*, E*) over the ``n`` grid-forming converters: ``ev``'s values at ``index``, NaN
    (kept) elsewhere."""
    w, e = np.full(n, np.nan), np.full(n, np.nan)
    w[index], e[index] = ev.omega_star, ev.e_star
    return w, e


def apply(model: Model, ev: Action, x: np.ndarray) -> tuple[np.ndarray, bool]:
    """Carry out ``ev`` on ``model`` at state ``x``: the new state and whether the network changed
    (a structural event, after which fixed-step solvers restart their history)."""
    what, k = model.element(ev.target)
    if isinstance(ev, Setpoint):
        return model.set_setpoints(x, *setpoint_vectors(ev, k, model.need_gfr().n)), False
    br = model.br
    opened: list[int] = []
    if isinstance(ev, LoadScale):  # relative to the load as given: factor 1 restores it
        ks = model.element_branches(ev.target)
        br.r[ks] = model.z0[0][ks] / ev.factor
        br.l[ks] = model.z0[1][ks] / ev.factor
    elif isinstance(ev, LoadSet):
        opened = _set_load(model, ev)
    else:
        closed = isinstance(ev, Breaker) and ev.closed
        blk = next((bl for bl in model.blocks if bl.kind == what), None)
        if isinstance(blk, GflBlock):  # no branch of its own: it stops injecting and its states freeze
            blk.p.closed[k] = closed
            return x, False
        # a device's own branch, or a line, or a load with all its branches (R and L of a parallel load)
        bs = [blk.branches[k]] if blk is not None else model.element_branches(ev.target)
        opened = [b for b in bs if br.closed[b] and not closed]
        br.closed[bs] = closed
        if isinstance(blk, GFrBlock):
            blk.p.pcc_closed[k] = closed
            if isinstance(ev, Trip):
                blk.in_service[k] = False
    model.network_changed()
    return _open_branches(model, x, opened), True


def _set_load(model: Model, ev: LoadSet) -> list[int]:
    """Size load ``ev.target`` for p + jq at 1 pu voltage (open it at 0); the branches it opened."""
    br, ks = model.br, model.element_branches(ev.target)
    s = complex(ev.p, ev.q)
    if s == 0:
        opened = [b for b in ks if br.closed[b]]
        br.closed[ks] = False
        return opened
    z = 1.0 / np.conj(s)  # drawn at 1 pu voltage
    if len(ks) == 1:
        br.r[ks[0]], br.l[ks[0]] = z.real, z.imag
    else:  # parallel R || L: R = 1/p, X = 1/q
        br.r[ks[1]], br.l[ks[0]] = 1.0 / s.real, 1.0 / s.imag
    br.closed[ks] = True
    return []


def _open_branches(model: Model, x: np.ndarray, opened: list[int]) -> np.ndarray:
    """Zero the currents of opened dynamic branches and restore KCL at index-2 buses with the
    smallest L-weighted change of the other branch currents (flux-linkage conservation at the
    switching instant: the ideal breaker's impulse redistributes the interrupted current)."""
    if not opened:
        return x
    L = model.layout
    x = x.copy()
    d, q = pairs(L.branch_slice)
    i = x[d] + 1j * x[q]
    for b in opened:
        pos = np.flatnonzero(L.branch_states == b)
        i[pos] = 0.0
    i[~model.br.closed[L.branch_states]] = 0.0
    alg, dyn_pos, _, _ = model.network()
    rows2 = alg.rows2
    if rows2.size:
        A2 = alg.Ad[rows2]
        res = -(A2 @ i[dyn_pos])
        if np.max(np.abs(res), initial=0.0) > 0:
            w = model.br.l[alg.dyn]
            S = (A2 @ (A2.T.multiply(1.0 / w[:, None]))).toarray()
            lam = np.linalg.lstsq(S, res, rcond=None)[0]
            i[dyn_pos] += (A2.T @ lam) / w
    x[d], x[q] = i.real, i.imag
    return x
