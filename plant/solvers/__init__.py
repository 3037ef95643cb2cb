"""Integrators of the plant model: ``emt`` (real-time EMT nodal), ``reduced`` (Kron + RK4),
``implicit`` (generic BDF2). Each solver offers load_state, advance, state, set_setpoints,
apply_event and measure; ``advance`` returns ``Records``."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    from ..events import Action
    from ..model import Model


@dataclass
class Records:
    """States recorded by ``advance``: times ``t`` [s] and, converted to the model layout only
    when first read (so that timings of ``advance`` exclude it), states ``x`` (records x states)."""

    t: np.ndarray
    make_x: Callable[[], np.ndarray]

    @cached_property
    def x(self) -> np.ndarray:
        return self.make_x()


class Solver(Protocol):
    """What ``simulate`` and the plant process need of an integrator (times in s, states in the
    model layout, set points in pu)."""

    name: str
    model: Model

    def load_state(self, t: float, x: np.ndarray) -> None: ...

    def advance(self, n_steps: int, record_every: int = 0) -> Records: ...

    def state(self) -> np.ndarray: ...

    def set_setpoints(self, omega_star: ArrayLike | None = None, e_star: ArrayLike | None = None) -> None: ...

    def apply_event(self, ev: Action) -> None: ...

    def measure(self) -> dict[str, np.ndarray]: ...
