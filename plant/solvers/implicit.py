"""Generic fixed-step implicit integrator for any ``Model``: BDF2 started by backward Euler.

The fallback and validation path for every model the specialised kernels do not cover (machines,
grid-following and DC devices, mixed complexity levels). Each step solves
x_{n+1} - gamma h f(x_{n+1}) = base by a simplified Newton iteration whose matrix I - gamma h J is
factored once and reused while it converges (one or two iterations per step); J is the model's exact
Jacobian (``Model.jacobian``), refreshed at the start, after every event and whenever Newton stalls.
BDF2 is L-stable enough for the very fast network and tiny-shunt modes, where the trapezoidal rule
would ring. After an event the history restarts with one BE step.

Step-size control. A large event moves the operating point so far within one step that the matrix
factored before it no longer makes the iteration contract (a 70 % load step on ed_4dg changes the
converters' currents by 40 %, and with them the frame-rotation and constant-power terms of J), and
the linear predictor of the step after it extrapolates the jump of the fast states. So a step whose
simplified Newton fails is retried by full Newton (the matrix refactored at every iterate) from the
last sound point: the last iterate if it was still contracting, else the state at the start. If
that fails too, the interval is taken as backward-Euler sub-steps (the same two stages, a fresh
matrix for each size), halved on every failure down to ``h_min`` = h / 2^MIN_SUBSTEP and doubled
after every success; the next step is a nominal BE step and BDF2 follows. A step that fails even at
``h_min`` ends the run with a RunError naming the states that diverged and why (``failure.diverged``).
Without failures the computation is that of plain constant-step BDF2, bit for bit.
"""

from __future__ import annotations

from enum import Enum
from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike

from gridswarm.errors import RunError

from ..events import Action
from ..model import Model
from . import Records, failure

MIN_SUBSTEP = 10  # the smallest step is h / 2^10 (0.5 us at the 0.5 ms step of ed_4dg)


class Newton(Enum):
    CONVERGED = 0
    STALLED = 1  # still contracting, but not within max_newton iterations
    DIVERGED = 2  # an update grew, or left the finite numbers


class ImplicitSolver:
    name = "implicit"

    def __init__(self, model: Model, h: float, tol: float = 1e-10, max_newton: int = 6):
        self.model, self.h, self.tol, self.max_newton = model, float(h), tol, max_newton
        self.h_min = self.h / 2.0**MIN_SUBSTEP
        self.n_jac = 0
        self.n_substeps = 0  # sub-steps taken by the step-size control (0 on a run without failures)
        self._lu: tuple[Any, float] | None = None  # LU factors of I - gamma h J and their gamma h
        self.load_state(0.0, model.initial_state(polish=False))

    def load_state(self, t: float, x: np.ndarray) -> None:
        self.t, self.x = float(t), np.array(x, float)
        self.x_prev: np.ndarray | None = None  # the state one step back (BDF2); None: restart with BE
        self._lu = None

    def state(self) -> np.ndarray:
        return self.x.copy()

    def jacobian(self, t: float, x: np.ndarray) -> np.ndarray:
        self.n_jac += 1
        return self.model.jacobian(t, x)

    def _factor(self, t: float, x: np.ndarray, gh: float) -> Any:
        """Factor I - gh J(t, x) and keep it for the steps that follow."""
        self._lu = (sla.lu_factor(np.eye(x.size) - gh * self.jacobian(t, x)), gh)
        return self._lu[0]

    def _newton(self, t1: float, y: np.ndarray, base: np.ndarray, gh: float, lu: Any = None) -> Newton:
        """Newton on y - base - gh f(t1, y) = 0 from y (updated in place): simplified, with the
        factored matrix ``lu``, or without it full, with the matrix refactored at every iterate."""
        prev = np.inf
        for _ in range(self.max_newton):
            res = y - base - gh * self.model.rhs(t1, y)
            dy = sla.lu_solve(lu if lu is not None else self._factor(t1, y, gh), -res, check_finite=False)
            y += dy
            size, scale = np.max(np.abs(dy)), np.max(np.abs(y))
            if size <= self.tol * (1.0 + scale) and scale < np.inf:
                return Newton.CONVERGED
            if not size < prev:  # growing, or not finite
                return Newton.DIVERGED
            prev = size
        return Newton.STALLED

    def _solve(self, t: float, hs: float, gamma: float, base: np.ndarray, guess: np.ndarray) -> tuple[np.ndarray, bool]:
        """Solve y - gamma hs f(t + hs, y) = base from ``guess``: simplified Newton with the kept
        matrix (factored at (t, x) if it is for another gamma hs), then full Newton from the last
        sound point. Returns the solution and True, or Newton's last iterate and False."""
        gh = gamma * hs
        lu = self._lu[0] if self._lu is not None and self._lu[1] == gh else self._factor(t, self.x, gh)
        y = guess.copy()
        got = self._newton(t + hs, y, base, gh, lu)
        if got is not Newton.CONVERGED:
            y = y if got is Newton.STALLED else self.x.copy()  # the predictor may extrapolate a jump
            got = self._newton(t + hs, y, base, gh)
        return y, got is Newton.CONVERGED

    def _step(self) -> None:
        x, xp = self.x, self.x_prev
        with np.errstate(all="ignore"):  # a diverging iterate may overflow: it is judged, not warned about
            if xp is None:
                y, ok = self._solve(self.t, self.h, 1.0, x, x)  # backward Euler
            else:  # BDF2, linear predictor
                y, ok = self._solve(self.t, self.h, 2.0 / 3.0, (4.0 * x - xp) / 3.0, x + (x - xp))
            if ok:
                self.x_prev, self.x, self.t = x, y, self.t + self.h
            else:
                self._substeps()

    def _substeps(self) -> None:
        """Cover the interval h from (t, x) by backward-Euler sub-steps, halved after a failure down
        to h_min and doubled after a success; their sizes are h / 2^j, so they end exactly on t + h.
        The history restarts: the next step is a nominal BE step."""
        t0, x0 = self.t, self.x
        done, frac = 0.0, 0.5  # in units of h (sums of powers of 1/2: exact)
        while done < 1.0:
            frac = min(frac, 1.0 - done)
            t, hs = t0 + done * self.h, frac * self.h
            y, ok = self._solve(t, hs, 1.0, self.x, self.x)
            if ok:
                self.x, done, frac = y, done + frac, 2.0 * frac
                self.n_substeps += 1
            elif hs / 2.0 < self.h_min:
                x_fail = self.x
                self.x = x0  # the solver stays at the last grid point
                raise RunError(
                    f"implicit solver: no step from t = {t:.6f} s, not even one of {hs * 1e6:.3g} us: "
                    + failure.diverged(self.model, t, x_fail, y)
                )
            else:
                frac /= 2.0
        self.x_prev, self.t = None, t0 + self.h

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

    def apply_event(self, ev: Action) -> None:
        self.x, structural = self.model.apply_event(ev, self.x)
        self.x_prev = None
        self._lu = None if structural else self._lu

    def measure(self) -> dict[str, np.ndarray]:
        return self.model.measurements(self.t, self.x)
