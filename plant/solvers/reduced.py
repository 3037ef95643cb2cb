"""Reduced-order plant solver: algebraic network Kron-reduced to the converter terminals, RK4.

The model of plant-performance.md section 7: every line, load and coupling inductor static (B.9),
every GFr an ideal source at its filter capacitor (B.12 + B.13) with its droop, power filters and
frame angle as the only states (3 per converter plus the held set points). The network collapses
to i_o^c = Y_red v_o^c over the terminals (GFr capacitor nodes and grid sources), recomputed on
every structural event; classic RK4 with a fixed step, compiled with numba. Units: pu, seconds.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numba import njit

from gridswarm.plant.devices.gfr import R as ROW
from gridswarm.plant.model import Model
from gridswarm.plant.network import incidence
from gridswarm.plant.solvers import Records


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


@njit(cache=True)
def _deriv(y, t, Yr, vg, wg, m_p, n_q, m_d, tau, wstar, estar, wb, out):
    n = m_p.shape[0]
    ng = vg.shape[0]
    v = np.empty(n + ng, np.complex128)
    for i in range(n):
        v[i] = (estar[i] - n_q[i] * y[i, 2]) * np.exp(1j * (y[i, 0] - m_d[i] * y[i, 1]))
    for k in range(ng):
        v[n + k] = vg[k] * np.exp(1j * wg[k] * t)
    for i in range(n):
        cur = 0.0j
        for k in range(n + ng):
            cur += Yr[i, k] * v[k]
        s = v[i] * np.conj(cur)
        out[i, 0] = wb * (wstar[i] - m_p[i] * y[i, 1] - 1.0)
        out[i, 1] = (s.real - y[i, 1]) / tau[i]
        out[i, 2] = (s.imag - y[i, 2]) / tau[i]


@njit(cache=True)
def _rk4(n_steps, h, t0, y, Yr, vg, wg, m_p, n_q, m_d, tau, wstar, estar, wb, rec_every, rec_t, rec_y):
    k1 = np.empty_like(y)
    k2 = np.empty_like(y)
    k3 = np.empty_like(y)
    k4 = np.empty_like(y)
    t = t0
    nrec = 0
    for step in range(n_steps):
        _deriv(y, t, Yr, vg, wg, m_p, n_q, m_d, tau, wstar, estar, wb, k1)
        _deriv(y + 0.5 * h * k1, t + 0.5 * h, Yr, vg, wg, m_p, n_q, m_d, tau, wstar, estar, wb, k2)
        _deriv(y + 0.5 * h * k2, t + 0.5 * h, Yr, vg, wg, m_p, n_q, m_d, tau, wstar, estar, wb, k3)
        _deriv(y + h * k3, t + h, Yr, vg, wg, m_p, n_q, m_d, tau, wstar, estar, wb, k4)
        y += (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        t += h
        if rec_every > 0 and (step + 1) % rec_every == 0 and nrec < rec_t.shape[0]:
            rec_t[nrec] = t
            rec_y[nrec] = y
            nrec += 1
    return t, nrec


class ReducedSolver:
    name = "reduced"

    def __init__(self, model: Model, h: float):
        why = supports(model)
        if why:
            raise ValueError(why)
        self.model, self.h, self.t = model, float(h), 0.0
        self._build()
        self.load_state(0.0, model.initial_state(polish=False))
        self.advance(0)  # compile (or load from cache) before anything is timed

    def _build(self):
        """Y_red = Y_KK - Y_KU Y_UU^-1 Y_UK over the known terminal nodes K (Kron reduction)."""
        m = self.model
        br = m.br
        on = np.flatnonzero(br.closed)
        A = incidence(br.frm[on], br.to[on], m.n_nodes)
        Y = (A @ sp.diags(1.0 / (br.r[on] + 1j * br.l[on])) @ A.T).toarray()
        Y[np.arange(m.n_bus), np.arange(m.n_bus)] += m.bus_g
        K = np.concatenate([m.gfr.terminal_nodes] + ([m.grid.terminal_nodes] if m.grid is not None else []))
        U = np.setdiff1d(np.arange(m.n_bus), m.alg.isolated)
        Yuu, Yuk = Y[np.ix_(U, U)], Y[np.ix_(U, K)]
        self.Yr = (Y[np.ix_(K, K)] - Y[np.ix_(K, U)] @ np.linalg.solve(Yuu, Yuk))[: m.gfr.n].copy()
        if m.grid is not None:
            self.vg = (m.grid.p.v * np.exp(1j * m.grid.p.theta)).astype(complex)
            self.wg = m.omega_b * (m.grid.p.f_pu - 1.0)
        else:
            self.vg, self.wg = np.zeros(0, complex), np.zeros(0)

    def load_state(self, t: float, x: np.ndarray):
        m = self.model
        full = m.gfr.unpack(m.block_states(x, m.gfr))
        self.t = float(t)
        self.y = np.ascontiguousarray(np.stack([full[ROW["theta"]], full[ROW["Pf"]], full[ROW["Qf"]]], axis=1))
        self.wstar, self.estar = full[ROW["w*"]].copy(), full[ROW["E*"]].copy()

    def state(self) -> np.ndarray:
        return self._to_x(self.y[None])[0]

    def _to_x(self, y):
        """Batch (records x converters x 3) -> states in the model layout."""
        m = self.model
        full = np.zeros((y.shape[0],) + m.gfr.present.shape)
        full[:, ROW["theta"]], full[:, ROW["Pf"]], full[:, ROW["Qf"]] = y[..., 0], y[..., 1], y[..., 2]
        full[:, ROW["w*"]], full[:, ROW["E*"]] = self.wstar, self.estar
        x = np.zeros((y.shape[0], m.n))
        x[:, m.layout.block_slices[m.blocks.index(m.gfr)]] = m.gfr.pack(full)
        return x

    def advance(self, n_steps: int, record_every: int = 0):
        g = self.model.system.gfr
        nrec = n_steps // record_every if record_every else 0
        rec_t, rec_y = np.zeros(nrec), np.zeros((nrec,) + self.y.shape)
        self.t, got = _rk4(n_steps, self.h, self.t, self.y, self.Yr, self.vg, self.wg, g.m_p, g.n_q, g.m_d,
                           g.tau_f, self.wstar, self.estar, self.model.omega_b, record_every, rec_t, rec_y)
        return Records(rec_t[:got], lambda: self._to_x(rec_y[:got]))

    def set_setpoints(self, omega_star=None, e_star=None):
        for arr, val in ((self.wstar, omega_star), (self.estar, e_star)):
            if val is not None:
                val = np.broadcast_to(np.asarray(val, float), arr.shape)
                arr[:] = np.where(np.isnan(val), arr, val)

    def apply_event(self, kind: str, target: str, params: dict):
        x, structural = self.model.apply_event(kind, target, params, self.state())
        self.load_state(self.t, x)
        if structural:
            self._build()

    def measure(self) -> dict:
        return self.model.measurements(self.t, self.state())
