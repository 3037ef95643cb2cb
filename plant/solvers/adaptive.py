"""Variable-step stiff integration of any ``Model``: scipy's BDF (or Radau) with the exact Jacobian.

The offline counterpart of VFlexP's variable-step Simulink runs (§A.3.4): once the d-q variables
settle to constants the step grows to seconds, so long runs of small systems (Appendix A, 50 s with
a load pulse) cost a fraction of a fixed step. ``advance(n)`` integrates to t + n h in one call and
samples the dense output every ``record_every`` h (h only sets the time grid); every event
restarts the integration, as it must at a discontinuity. Each call restarts too, so a co-simulation
that advances one control period at a time is better served by the fixed-step solvers.
Units: pu, seconds.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike
from scipy.integrate import solve_ivp

from gridswarm.errors import RunError

from ..events import Action
from ..model import Model
from . import Records, failure


class AdaptiveSolver:
    name = "adaptive"

    def __init__(
        self,
        model: Model,
        h: float,
        method: str = "BDF",
        rtol: float = 1e-6,
        atol: float = 1e-9,
        jac: str | Callable[[float, np.ndarray], np.ndarray] | None = "exact",
    ):
        """``jac``: "exact" (``Model.jacobian``), any jac(t, x), or None (scipy's own finite differences)."""
        self.model, self.h, self.method, self.rtol, self.atol = model, float(h), method, rtol, atol
        if isinstance(jac, str) and jac != "exact":
            raise ValueError(f"jac must be 'exact', a function jac(t, x) or None, got {jac!r}")
        self.jac = model.jacobian if isinstance(jac, str) else jac
        self.stats = dict(steps=0, nfev=0, njev=0, nlu=0)  # summed over all calls
        self.load_state(0.0, model.initial_state(polish=False))

    def load_state(self, t: float, x: np.ndarray) -> None:
        self.t, self.x = float(t), np.array(x, float)

    def state(self) -> np.ndarray:
        return self.x.copy()

    def advance(self, n_steps: int, record_every: int = 0) -> Records:
        if n_steps <= 0:
            return Records(np.zeros(0), lambda: np.zeros((0, self.x.size)))
        t_end = self.t + n_steps * self.h
        nrec = n_steps // record_every if record_every else 0
        t_rec = self.t + self.h * record_every * np.arange(1, nrec + 1)
        # Time counted from the start of the call: the tiny-shunt transient after an event needs steps
        # far below the float spacing of an absolute time of tens of seconds.
        t0, m, jac = self.t, self.model, self.jac
        sol = solve_ivp(
            lambda tau, x: m.rhs(t0 + tau, x),
            (0.0, t_end - t0),
            self.x,
            method=self.method,
            jac=None if jac is None else (lambda tau, x: jac(t0 + tau, x)),
            rtol=self.rtol,
            atol=self.atol,
            dense_output=nrec > 0,
        )
        if not sol.success:  # the states named are those that the last rates would move most in h
            t_fail, x_fail = t0 + sol.t[-1], sol.y[:, -1]
            with np.errstate(all="ignore"):
                ahead = x_fail + self.h * m.rhs(t_fail, x_fail)
            raise RunError(
                f"adaptive solver ({self.method}) failed at t = {t_fail:.6f} s ({sol.message.rstrip('.')}): "
                + failure.diverged(m, t_fail, x_fail, ahead)
            )
        self.stats["steps"] += sol.t.size - 1
        for key in ("nfev", "njev", "nlu"):
            self.stats[key] += int(getattr(sol, key))
        self.t, self.x = t_end, sol.y[:, -1].copy()
        x_rec = sol.sol(np.minimum(t_rec, t_end) - t0).T if nrec else np.zeros((0, self.x.size))
        return Records(t_rec, lambda: x_rec)

    def set_setpoints(self, omega_star: ArrayLike | None = None, e_star: ArrayLike | None = None) -> None:
        self.x = self.model.set_setpoints(self.x, omega_star, e_star)

    def apply_event(self, ev: Action) -> None:
        self.x, _ = self.model.apply_event(ev, self.x)

    def measure(self) -> dict[str, np.ndarray]:
        return self.model.measurements(self.t, self.x)
