"""Reduced-order plant solver: algebraic network Kron-reduced to the converter terminals, RK4.

The reduced model (our choice for fast runs; App. B.2 levels): every line, load and coupling inductor static (B.9),
every GFr an ideal source at its filter capacitor (B.12 + B.13) with its droop, power filters and
frame angle as the only states (3 per converter plus the held set points). The network collapses
to i_o^c = Y_red v_o^c over the terminals (GFr capacitor nodes and grid sources), recomputed on
every structural event; classic RK4 with a fixed step, compiled with numba. Units: pu, seconds.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from numba import njit
from numpy.typing import ArrayLike

from gridswarm.errors import InputError

from ..devices.gfr import R as ROW
from ..events import Action
from ..model import Model
from ..network import incidence
from . import Records, failure


def supports(model: Model) -> str | None:
    s = model.system
    if s.frame != "fixed":
        return "the reduced solver needs the fixed common frame"
    if any(b.kind not in ("gfr", "grid") for b in model.blocks):
        return "the reduced solver handles grid-forming converters and main-grid sources only"
    g = s.gfr
    if g is None or not np.all(g.levels == "ideal") or not g.lpf or g.lc_dynamic:
        return "the reduced solver needs ideal-source GFr (level 'ideal', power filters, static L_c)"
    if np.any(model.br.dynamic & model.br.closed) or np.any(model.bus_c > 0):
        return "the reduced solver needs a static network (no dynamic branch, no bus capacitor)"
    return None


# Columns of the state table y (converters x 3); module-level integers, folded by numba.
Y_DELTA = 0  # frame angle delta [rad]
Y_PF = 1  # filtered active power P_f [pu]
Y_QF = 2  # filtered reactive power Q_f [pu]
N_Y = 3
Y_ROWS = ((Y_DELTA, "theta"), (Y_PF, "Pf"), (Y_QF, "Qf"))  # the model rows behind the columns


class ReducedNetwork(NamedTuple):
    """The Kron-reduced network: converter rows of Y_red over the terminals (converters first, then
    the grid sources), and the grid sources v e^{j w t} (w [rad/s])."""

    Yr: np.ndarray
    vg: np.ndarray
    wg: np.ndarray


class ReducedConverters(NamedTuple):
    """Droop and filter constants of every converter and its held set points omega*, E* [pu]."""

    m_p: np.ndarray
    n_q: np.ndarray
    m_d: np.ndarray
    tau: np.ndarray
    wstar: np.ndarray
    estar: np.ndarray


@njit(cache=True)
def _deriv(y, t, net, cv, wb, out):
    """dy/dt into ``out``: ``net`` a ReducedNetwork and ``cv`` ReducedConverters as plain tuples,
    unpacked once in field order (a tuple field read inside the loops takes a new reference)."""
    Yr, vg, wg = net
    m_p, n_q, m_d, tau, wstar, estar = cv
    n = m_p.shape[0]
    ng = vg.shape[0]
    v = np.empty(n + ng, np.complex128)
    for i in range(n):
        # (B.13) ideal source v_o = E* - n_Q Q_f at the frame angle theta = delta - m_D P_f (4.3)
        v[i] = (estar[i] - n_q[i] * y[i, Y_QF]) * np.exp(1j * (y[i, Y_DELTA] - m_d[i] * y[i, Y_PF]))
    for k in range(ng):
        v[n + k] = vg[k] * np.exp(1j * wg[k] * t)
    for i in range(n):
        cur = 0.0j
        for k in range(n + ng):
            cur += Yr[i, k] * v[k]
        s = v[i] * np.conj(cur)
        out[i, Y_DELTA] = wb * (wstar[i] - m_p[i] * y[i, Y_PF] - 1.0)
        out[i, Y_PF] = (s.real - y[i, Y_PF]) / tau[i]
        out[i, Y_QF] = (s.imag - y[i, Y_QF]) / tau[i]


@njit(cache=True)
def _rk4(n_steps, h, t0, y, net, cv, wb, rec_every, rec_t, rec_y):
    """Classic RK4 from (t0, y), y updated in place; records every ``rec_every`` steps. Returns (t,
    number of records, a probe: the sum of y, not finite once any state is not)."""
    k1 = np.empty_like(y)
    k2 = np.empty_like(y)
    k3 = np.empty_like(y)
    k4 = np.empty_like(y)
    t = t0
    nrec = 0
    for step in range(n_steps):
        _deriv(y, t, net, cv, wb, k1)
        _deriv(y + 0.5 * h * k1, t + 0.5 * h, net, cv, wb, k2)
        _deriv(y + 0.5 * h * k2, t + 0.5 * h, net, cv, wb, k3)
        _deriv(y + h * k3, t + h, net, cv, wb, k4)
        y += (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        t += h
        if rec_every > 0 and (step + 1) % rec_every == 0 and nrec < rec_t.shape[0]:
            rec_t[nrec] = t
            rec_y[nrec] = y
            nrec += 1
    return t, nrec, np.sum(y)


class ReducedSolver:
    name = "reduced"

    def __init__(self, model: Model, h: float):
        why = supports(model)
        if why:  # the case asked for a solver that cannot run it
            raise InputError(why)
        self.model, self.gfr, self.h, self.t = model, model.need_gfr(), float(h), 0.0
        self.rewind = failure.Rewind()
        self._inputs: tuple[tuple, tuple] | None = None  # the kernel's network and converter inputs
        self._build()
        self.load_state(0.0, model.initial_state(polish=False))
        self.advance(0)  # compile (or load from cache) before anything is timed

    def _build(self) -> None:
        """Y_red = Y_KK - Y_KU Y_UU^-1 Y_UK over the known terminal nodes K (Kron reduction)."""
        m = self.model
        br = m.br
        on = np.flatnonzero(br.closed)
        A = incidence(br.frm[on], br.to[on], m.n_nodes)
        Y = (A @ sp.diags(1.0 / (br.r[on] + 1j * br.l[on])) @ A.T).toarray()
        Y[np.arange(m.n_bus), np.arange(m.n_bus)] += m.bus_g
        K = np.concatenate([self.gfr.terminal_nodes] + ([m.grid.terminal_nodes] if m.grid is not None else []))
        U = np.setdiff1d(np.arange(m.n_bus), m.alg.isolated)
        Yuu, Yuk = Y[np.ix_(U, U)], Y[np.ix_(U, K)]
        self.Yr = (Y[np.ix_(K, K)] - Y[np.ix_(K, U)] @ np.linalg.solve(Yuu, Yuk))[: self.gfr.n].copy()
        if m.grid is not None:
            self.vg = (m.grid.p.v * np.exp(1j * m.grid.p.theta)).astype(complex)
            self.wg = m.omega_b * (m.grid.p.f_pu - 1.0)
        else:
            self.vg, self.wg = np.zeros(0, complex), np.zeros(0)
        self._inputs = None

    def load_state(self, t: float, x: np.ndarray) -> None:
        g = self.gfr
        full = g.unpack(self.model.block_states(x, g))
        self.t = float(t)
        self.y = np.zeros((g.n, N_Y))
        for col, row in Y_ROWS:
            self.y[:, col] = full[ROW[row]]
        self.wstar, self.estar = full[ROW["w*"]].copy(), full[ROW["E*"]].copy()
        self._inputs = None
        self.rewind.reset()

    def state(self) -> np.ndarray:
        return self._to_x(self.y[None])[0]

    def _to_x(self, y: np.ndarray) -> np.ndarray:
        """Batch (records x converters x 3) -> states in the model layout."""
        m, g = self.model, self.gfr
        full = np.zeros((y.shape[0],) + g.present.shape)
        for col, row in Y_ROWS:
            full[:, ROW[row]] = y[..., col]
        full[:, ROW["w*"]], full[:, ROW["E*"]] = self.wstar, self.estar
        x = np.zeros((y.shape[0], m.n))
        x[:, m.layout.block_slices[m.blocks.index(g)]] = g.pack(full)
        return x

    def advance(self, n_steps: int, record_every: int = 0) -> Records:
        """Advance n_steps of h, recording every ``record_every`` steps. A state that leaves the
        finite numbers ends the run with a RunError (``failure.Rewind``)."""
        nrec = n_steps // record_every if record_every else 0
        rec_t, rec_y = np.zeros(nrec), np.zeros((nrec,) + self.y.shape)
        self.rewind.keep(self, n_steps)
        got = self._kernel(n_steps, record_every, rec_t, rec_y)
        if got < 0:
            raise self.rewind.failure(self)
        return Records(rec_t[:got], lambda: self._to_x(rec_y[:got]))

    def _kernel(self, n_steps: int, record_every: int, rec_t: np.ndarray, rec_y: np.ndarray) -> int:
        """n_steps of h in the kernel; the number of records, or -1 if the state is not finite."""
        if self._inputs is None:  # plain tuples: numba dispatches them twice as fast as named ones
            p = self.gfr.p
            net = ReducedNetwork(self.Yr, self.vg, self.wg)
            cv = ReducedConverters(p.m_p, p.n_q, p.m_d, p.tau_f, self.wstar, self.estar)
            self._inputs = (tuple(net), tuple(cv))
        self.t, got, probe = _rk4(
            n_steps, self.h, self.t, self.y, *self._inputs, self.model.omega_b, record_every, rec_t, rec_y
        )
        return got if math.isfinite(probe) else -1

    # ------------------------------------------------------------------ replay (failure.Rewind)
    def snapshot(self) -> tuple[float, np.ndarray]:
        return self.t, self.y.copy()

    def restore(self, snap: tuple[float, np.ndarray]) -> None:
        self.t, self.y = snap[0], snap[1].copy()

    def steps(self, n: int) -> bool:
        return self._kernel(n, 0, np.zeros(0), np.zeros((0,) + self.y.shape)) >= 0

    def set_setpoints(self, omega_star: ArrayLike | None = None, e_star: ArrayLike | None = None) -> None:
        """Change omega*_i, E*_i [pu] in place (NaN keeps a value)."""
        for arr, val in ((self.wstar, omega_star), (self.estar, e_star)):
            if val is not None:
                new = np.broadcast_to(np.asarray(val, float), arr.shape)
                arr[:] = np.where(np.isnan(new), arr, new)
        self.rewind.reset()

    def apply_event(self, ev: Action) -> None:
        x, structural = self.model.apply_event(ev, self.state())
        self.load_state(self.t, x)
        if structural:
            self._build()

    def measure(self) -> dict[str, np.ndarray]:
        return self.model.measurements(self.t, self.state())
