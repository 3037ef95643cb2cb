"""Generic fixed-step implicit integrator for any ``Model``: BDF2 started by backward Euler.

The fallback and validation path for every model the specialised kernels do not cover (machines,
grid-following and DC devices, mixed complexity levels). Each step solves
x_{n+1} - gamma h f(x_{n+1}) = rhs by a simplified Newton iteration whose matrix I - gamma h J is
factored once and reused while it converges (one or two iterations per step); J is the model's exact
Jacobian (``Model.jacobian``), refreshed at the start, after every event and whenever Newton stalls.
BDF2 is L-stable enough for the very fast network and tiny-shunt modes,
where the trapezoidal rule would ring. After an event the history restarts with one BE step.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike

from gridswarm.errors import RunError

from ..model import Model
from . import Records


class ImplicitSolver:
    name = "implicit"

    def __init__(self, model: Model, h: float, tol: float = 1e-10, max_newton: int = 6):
        self.model, self.h, self.tol, self.max_newton = model, float(h), tol, max_newton
        self.n_jac = 0
        self.x_prev: np.ndarray | None = None  # the previous step's state (BDF2); None after a restart
        self._lu: tuple[Any, float] | None = None  # LU factors of I - gamma h J and their gamma
        self.load_state(0.0, model.initial_state(polish=False))

    def load_state(self, t: float, x: np.ndarray) -> None:
        self.t, self.x, self.x_prev = float(t), np.array(x, float), None
        self._lu = None

    def state(self) -> np.ndarray:
        return self.x.copy()

    def jacobian(self, t: float, x: np.ndarray) -> np.ndarray:
        self.n_jac += 1
        return self.model.jacobian(t, x)

    def _factor(self, t: float, x: np.ndarray, gamma: float) -> tuple[Any, float]:
        J = self.jacobian(t, x)
        self._lu = (sla.lu_factor(np.eye(x.size) - gamma * self.h * J), gamma)
        return self._lu

    def _step(self) -> None:
        h, t1 = self.h, self.t + self.h
        if self.x_prev is None:
            gamma, base = 1.0, self.x  # backward Euler
        else:
            gamma, base = 2.0 / 3.0, (4.0 * self.x - self.x_prev) / 3.0  # BDF2
        for _ in range(2):
            lu = self._lu
            if lu is None or lu[1] != gamma:
                lu = self._factor(self.t, self.x, gamma)
            y = self.x + (self.x - self.x_prev if self.x_prev is not None else 0.0)  # predictor
            for _ in range(self.max_newton):
                res = y - base - gamma * h * self.model.rhs(t1, y)
                dy = sla.lu_solve(lu[0], -res)
                y += dy
                if np.max(np.abs(dy)) <= self.tol * (1.0 + np.max(np.abs(y))):
                    self.x_prev, self.x, self.t = self.x, y, t1
                    return
            self._lu = None  # stale matrix: refresh once and retry
        raise RunError(f"implicit solver: Newton did not converge at t = {t1:.6f} s")

    def advance(self, n_steps: int, record_every: int = 0) -> Records:
        nrec = n_steps // record_every if record_every else 0
        t_rec, x_rec = np.zeros(nrec), np.zeros((nrec, self.x.size))
        for k in range(n_steps):
            self._step()
            if record_every and (k + 1) % record_every == 0:
                t_rec[(k + 1) // record_every - 1] = self.t
                x_rec[(k + 1) // record_every - 1] = self.x
        return Records(t_rec, lambda: x_rec)

    def set_setpoints(self, omega_star: ArrayLike | None = None, e_star: ArrayLike | None = None) -> None:
        self.x = self.model.set_setpoints(self.x, omega_star, e_star)
        self.x_prev = None

    def apply_event(self, kind: str, target: str, params: dict) -> None:
        self.x, structural = self.model.apply_event(kind, target, params, self.x)
        self.x_prev = None
        self._lu = None if structural else self._lu

    def measure(self) -> dict[str, np.ndarray]:
        return self.model.measurements(self.t, self.x)
