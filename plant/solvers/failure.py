"""What a solver says when it cannot go on: the states that diverged and the physical reason.

``diverged(model, t, x, y)`` compares the last state reached, x at t, with the solver's failed
attempt y (a Newton iterate, or a state that left the finite numbers). It names the states that
moved most relative to their size (non-finite ones first), with the kind of device they belong to
and both values, and then looks for a cause in the plant's measurements at x:

* a voltage below VOLTAGE_COLLAPSE: a load the sources cannot supply pulls its bus down, and a
  grid-following converter's constant-power current reference i* = P_ref v / |v|^2 (A.8)-(A.9)
  then grows without bound;
* a frequency more than FREQUENCY_BAND from 1 pu: a machine or converter pulled out of step.

The devices that own the diverging states are examined first. Units: pu.

The explicit solvers (``emt``, ``reduced``) have no step to refuse: a step too large for their
explicit parts (the droop, filter and frame predictor) shows up as states that grow until they
leave the finite numbers, where no measurement says anything physical any more. Their kernels
return a probe, a sum over the state that is not finite once any state is not; ``Rewind`` keeps a
copy of the solver's state, replays from it to the first step that left the finite numbers, and
names the states that did (``moved``).
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any, Protocol

import numpy as np

from gridswarm.errors import RunError

from ..devices.gfl import GflBlock
from ..devices.gfr import GFrBlock
from ..model import Model

VOLTAGE_COLLAPSE = 0.5  # pu
FREQUENCY_BAND = 0.1  # pu from 1 pu
N_STATES = 3  # the states named in a report
REWIND_STEPS = 10_000  # the copy an explicit solver replays from is at most this many steps old
REPLAY_CHUNK = 1_000  # steps per kernel call of a replay, before the single steps that find the failure

KINDS = {
    "gfr": "grid-forming converter",
    "gfl": "grid-following converter",
    "sg": "machine",
    "grid": "main grid",
    "dc": "DC network",
    "line": "line",
    "load": "load",
    "coupling": "coupling inductor",
    "stator": "machine stator",
    "bus": "bus capacitor",
}
QUANTITIES = {"v": "voltage", "v_pcc": "PCC voltage", "freq": "frequency"}


def state_kinds(model: Model) -> list[str]:
    """The kind of element every state belongs to (``KINDS`` keys), in the model layout."""
    L = model.layout
    kinds = [""] * model.n
    kinds[L.branch_slice] = [model.br.kind[k] for k in L.branch_states for _ in range(2)]
    kinds[L.buscap_slice] = ["bus"] * (L.buscap_slice.stop - L.buscap_slice.start)
    for b, sl in zip(model.blocks, L.block_slices):
        kinds[sl] = [b.kind] * (sl.stop - sl.start)
    return kinds


def _readings(model: Model, t: float, x: np.ndarray) -> list[tuple[str, str, str, float]]:
    """(device, quantity, kind, value) of every voltage and frequency measurement at (t, x)."""
    with np.errstate(all="ignore"):
        out = model.measurements(t, x)
    rows = []
    for key, val in out.items():
        kind, _, q = key.rpartition(".")
        if q not in QUANTITIES:
            continue
        val = np.atleast_1d(np.asarray(val, float))
        blk = model.gfr if not kind else next(b for b in model.blocks if b.kind == kind)
        if kind == "dc" and model.system.dc is not None:
            names = [f"DC bus {b}" for b in model.system.dc.bus_ids]
        else:
            names = list(blk.names) if blk is not None and len(blk.names) == val.size else []
        names += [f"{kind or 'gfr'}[{i}]" for i in range(len(names), val.size)]
        live = np.ones(val.size, bool)  # a dark, tripped or blocked converter has no voltage to lose
        if isinstance(blk, GFrBlock):
            live = blk.in_service & (q == "freq" or np.asarray(out["pcc_closed"], bool))
        elif isinstance(blk, GflBlock):
            live = np.asarray(blk.p.closed, bool)
        rows += [(names[i], q, kind or "gfr", float(val[i])) for i in range(val.size) if live[i]]
    return rows


def cause(model: Model, t: float, x: np.ndarray, suspects: Collection[str] = ()) -> str | None:
    """The physical reason the plant has no solution near (t, x), or None. ``suspects``: device
    names examined first."""
    rows = _readings(model, t, x)
    rows.sort(key=lambda r: (r[0] not in suspects, r[3] if r[1] != "freq" else 0.0))
    for dev, q, kind, val in rows:
        if q != "freq" and not val >= VOLTAGE_COLLAPSE:
            return f"the {QUANTITIES[q]} of {KINDS.get(kind, kind)} {dev} collapsed to {val:.3g} pu"
    for dev, q, kind, val in rows:
        if q == "freq" and not abs(val - 1.0) <= FREQUENCY_BAND:
            return f"the frequency of {KINDS.get(kind, kind)} {dev} ran away to {val:.4g} pu"
    return None


def moved(model: Model, x: np.ndarray, y: np.ndarray) -> tuple[str, set[str]]:
    """The N_STATES states that moved most from x (finite) to y, relative to their size (non-finite
    ones first, the largest in x first among them), as text with their kind and both values; and
    the devices they belong to."""
    names, kinds = model.state_names(), state_kinds(model)
    with np.errstate(all="ignore"):
        move = np.where(np.isfinite(y), np.abs(y - x) / (1.0 + np.abs(x)), np.inf)
    worst = np.lexsort((-np.abs(x), -move))[:N_STATES]
    text = ", ".join(f"{names[k]} ({KINDS.get(kinds[k], kinds[k])}) {x[k]:.4g} -> {y[k]:.4g}" for k in worst)
    return text, {names[k].split("/")[0] for k in worst}


def diverged(model: Model, t: float, x: np.ndarray, y: np.ndarray) -> str:
    """One line: the states that diverged from x (at t, finite) to y, and why (see the module)."""
    states, devices = moved(model, x, y)
    why = cause(model, t, x, devices)
    return f"{states} diverged; " + (why or "no physical limit was reached (no solution of the step nearby)")


class Replayable(Protocol):
    """What ``Rewind`` needs of an explicit solver (times in s, states in the model layout)."""

    name: str
    model: Model
    t: float
    h: float

    def snapshot(self) -> Any: ...  # a copy of everything ``steps`` advances

    def restore(self, snap: Any) -> None: ...

    def steps(self, n: int) -> bool: ...  # n steps of h, unrecorded; False if the probe is not finite

    def state(self) -> np.ndarray: ...


class Rewind:
    """The copy of an explicit solver's state that a failure is replayed from. ``keep`` before
    every kernel call renews it when it is REWIND_STEPS old or ``reset`` (by whatever changes the
    state outside the kernel: set points, events, load_state), so the replay repeats the kernel
    calls exactly; a normal step costs nothing more."""

    def __init__(self) -> None:
        self.snap: Any = None
        self.age = 0  # steps of h since the copy

    def reset(self) -> None:
        self.snap = None

    def keep(self, solver: Replayable, n_steps: int) -> None:
        # not on a call without steps (the compile at set-up): the emt kernel drops its pending
        # backward-Euler restart even then, so a copy taken before it would replay a different run
        if n_steps > 0 and (self.snap is None or self.age >= REWIND_STEPS):
            self.snap, self.age = solver.snapshot(), 0
        self.age += n_steps

    def failure(self, solver: Replayable) -> RunError:
        """Replay from the copy to the first step whose state is not finite; the solver is left at
        the state before that step, and the error names the states that diverged in it."""
        t_end = solver.t
        solver.restore(self.snap)
        left = self.age
        while left > 0:
            k = min(left, REPLAY_CHUNK)
            start = solver.snapshot()
            if solver.steps(k):
                left -= k
                continue
            solver.restore(start)
            for _ in range(k):
                before, t, x = solver.snapshot(), solver.t, solver.state()
                if not solver.steps(1):
                    states, _ = moved(solver.model, x, solver.state())
                    solver.restore(before)
                    self.reset()
                    return RunError(
                        f"{solver.name} solver: the state left the finite numbers in the step from t = {t:.6f} s: "
                        f"{states} grew without bound; an explicit solver takes every step, so h = {solver.h:.3g} s "
                        "is too large for the model's fastest modes, or the model is unstable (gridswarm analyze --eig)"
                    )
        self.reset()  # the kernels are deterministic, so the replay fails where the run did
        return RunError(f"{solver.name} solver: the state left the finite numbers by t = {t_end:.6f} s")
