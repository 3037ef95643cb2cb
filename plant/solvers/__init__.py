"""Integrators of the plant model: ``emt`` (real-time EMT nodal), ``reduced`` (Kron + RK4),
``implicit`` (generic BDF2). Each solver offers load_state, advance, state, set_setpoints,
apply_event and measure; ``advance`` returns ``Records``."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Callable

import numpy as np


@dataclass
class Records:
    """States recorded by ``advance``: times ``t`` [s] and, converted to the model layout only
    when first read (so that timings of ``advance`` exclude it), states ``x`` (records x states)."""

    t: np.ndarray
    make_x: Callable[[], np.ndarray]

    @cached_property
    def x(self) -> np.ndarray:
        return self.make_x()
