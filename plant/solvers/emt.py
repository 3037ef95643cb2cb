"""EMT-style nodal solver in the common d-q frame: the plant's real-time integrator.

Our choice, by measurement on a prototype of the 69-bus model: a monolithic implicit step spends
85 % of its time in a 4k-nnz sparse LU solve, and explicit controls with a one-step delay are
unstable at 100 us; this form solves a complex nodal system over the buses only (a tree: no
fill-in), compiled with numba.

* Every R-L branch becomes its trapezoidal (TR) companion i_{n+1} = G v_{n+1} + H_n, with
  G = (h a / 2) / (1 + h a z / 2), a = omega_b / L, z = R + jL (omega_com = 1 pu), static branches
  G = 1 / z. Bus capacitors likewise.
* Each GFr's inner loops and LC filter are linear in its own frame and complex-linear (rotation
  invariant): x_c' = A x_c + B_e e + B_o i_o (+ small remainders of order omega - 1). Their TR
  companion, joined with the coupling inductor's, is a Norton equivalent at the PCC bus with a
  constant admittance, so the nodal matrix is constant and factored once per topology. A, B come
  from ``GFrBlock.inner_derivatives`` (the model's own equations) evaluated on unit inputs.
* The droop, power filters and frame angle (nonlinear) use a second-order predictor before the
  network solve and a trapezoidal corrector after it.
* After every discontinuity (a switching or impedance event, and at start) two backward-Euler
  half steps (critical damping adjustment) restart the TR history consistently; they use the same
  matrix as TR.

* A static network (lines, loads and the main grid's impedance algebraic, no bus capacitor) is
  Kron-reduced to the converter buses: the kernel then solves a few nodes instead of every bus
  (7 instead of 69 on the 69-bus case, 3.4x faster per step).
* The reduced GFr levels (App. B.2) are the same companion with fewer states: "static_cc" (B.12)
  is still linear in its own frame (zero rows for the current loop, i_l = i_l* inside
  ``inner_derivatives``); an "ideal" source (B.13) has no inner states: v_o = E* - n_Q Q_f -
  Z_VI i_o is a Thevenin source (E* - n_Q Q_f at the predicted Q_f, the omega - 1 part of Z_VI
  explicit) behind Z_VI(omega = 1). L_c dynamic or static.

Units: pu, seconds. Supports GFr of any level (per converter) with power filters, the fixed common
frame, lines/loads/L_c dynamic or static, bus capacitors and main-grid sources; any other model
goes to the implicit solver (plant/solvers/implicit.py).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numba import njit
from numpy.typing import ArrayLike

from gridswarm.errors import InputError

from ..assembly import pairs
from ..devices.gfr import INNER
from ..devices.gfr import R as ROW
from ..events import Action, Setpoint, setpoint_vectors
from ..model import Model
from . import Records, failure


def supports(model: Model) -> str | None:
    """None if the EMT solver can integrate ``model``, else the reason it cannot."""
    s = model.system
    if s.frame != "fixed":
        return "the EMT solver needs the fixed common frame (omega_com = 1 pu)"
    for block in ("gfl", "sg", "dc", "buck"):
        if getattr(s, block) is not None:
            return f"the EMT solver has no {block} model"
    if s.gfr is None:
        return "the EMT solver needs at least one grid-forming converter"
    g = s.gfr
    if not g.lpf:
        return "the EMT solver needs the GFr power filters"
    return None


# ---------------------------------------------------------------------------- kernel inputs
# Columns of the per-converter tables (module-level integers: numba folds them at compile time).
# sc: the droop, filter and frame states and the powers the corrector needs.
SC_DELTA = 0  # frame angle delta [rad]
SC_PF = 1  # filtered active power P_f [pu]
SC_QF = 2  # filtered reactive power Q_f [pu]
SC_W_STAR = 3  # frequency set point omega* [pu]
SC_E_STAR = 4  # voltage set point E* [pu]
SC_P = 5  # instantaneous p at the end of the last step [pu]
SC_Q = 6  # instantaneous q at the end of the last step [pu]
N_SC = 7
# The model rows behind the first five columns (the last two are outputs, not states).
SC_ROWS = ((SC_DELTA, "theta"), (SC_PF, "Pf"), (SC_QF, "Qf"), (SC_W_STAR, "w*"), (SC_E_STAR, "E*"))
# hist: rates at the last two points for the second-order predictor.
HIST_DPF = 0  # dP_f/dt at the last point [pu/s]
HIST_DQF = 1  # dQ_f/dt at the last point [pu/s]
HIST_DW = 2  # omega - 1 at the last point [pu]
HIST_DPF_PREV = 3  # the same three at the point before
HIST_DQF_PREV = 4
HIST_DW_PREV = 5
HIST_HAS_PREV = 6  # 1.0 when the point before came from a TR step (else the predictor is first order)
N_HIST = 7
# xc: the complex inner states in ``INNER`` order; the capacitor voltage v_o is the one the network sees.
XC_VO = INNER.index("vod")
# Branch roles in the kernel's network.
ROLE_BUS = 0  # between buses, or from a bus to ground
ROLE_KNOWN = 1  # from a known-voltage node (a main-grid source) to a bus
ROLE_COUPLING = 2  # a converter's coupling inductor: enters through the converter's Norton equivalent


class KernelBranches(NamedTuple):
    """The kernel's branches: ends as kernel node indices (``to`` -1: ground), ``role`` one of
    ROLE_BUS, ROLE_KNOWN, ROLE_COUPLING, and the TR companion i_{n+1} = G v_{n+1} + H_n with history
    H_n = c2 i_n + G v_n (TR) or c1 i_n (BE half step); c1 = 0 for a static or open branch."""

    frm: np.ndarray
    to: np.ndarray
    role: np.ndarray
    G: np.ndarray
    c1: np.ndarray
    c2: np.ndarray


class KernelLU(NamedTuple):
    """SuperLU factors Pr Y Pc = L U of the nodal matrix (CSC, L with its unit diagonal first);
    ``Uinv`` the reciprocals of U's diagonal."""

    Lp: np.ndarray
    Li: np.ndarray
    Lx: np.ndarray
    Up: np.ndarray
    Ui: np.ndarray
    Ux: np.ndarray
    Uinv: np.ndarray
    perm_r: np.ndarray
    perm_c: np.ndarray


class KernelCapacitors(NamedTuple):
    """Bus capacitors: kernel bus, k = 2 C / (omega_b h) and the TR companion admittance G = k + j C."""

    bus: np.ndarray
    k: np.ndarray
    G: np.ndarray


class KernelSources(NamedTuple):
    """Known-voltage nodes (main-grid sources): v_node = v e^{j w t}, w [rad/s]."""

    node: np.ndarray
    v: np.ndarray
    w: np.ndarray


class KernelConverters(NamedTuple):
    """Per GFr: PCC bus and coupling branch (kernel indices), the TR companion of its inner loops
    (x_{n+1} = Xh + PBo i_o,{n+1}: P = (I - h A / 2)^-1, Q = P (I + h A / 2), PBe, PBo the input
    columns, PDw, PDfr, PDwo, PDfro the omega and frame-speed slopes), its Norton equivalent at the
    PCC (i_o = Yn (v_o - v_pcc) + Kc H), the droop and filter constants, whether it is an ideal source
    (B.13) with the omega slope ``zvi_w`` of its virtual impedance, and whether it is in service."""

    bus: np.ndarray
    br: np.ndarray
    Pm: np.ndarray
    Qm: np.ndarray
    PBe: np.ndarray
    PBo: np.ndarray
    Yn: np.ndarray
    Kc: np.ndarray
    PDw: np.ndarray
    PDwo: np.ndarray
    PDfr: np.ndarray
    PDfro: np.ndarray
    m_p: np.ndarray
    n_q: np.ndarray
    m_d: np.ndarray
    tau: np.ndarray
    ideal: np.ndarray
    zvi_w: np.ndarray
    active: np.ndarray


class KernelState(NamedTuple):
    """What the kernel advances in place: branch currents and node voltages (common frame), bus
    capacitor currents, the converters' inner states ``xc`` (own frame), their ``sc`` and ``hist``
    tables (columns SC_*, HIST_*) and ``rot`` = e^{j theta} of the last step's rotations."""

    i_br: np.ndarray
    v_node: np.ndarray
    i_cap: np.ndarray
    xc: np.ndarray
    sc: np.ndarray
    hist: np.ndarray
    rot: np.ndarray


class KernelRecords(NamedTuple):
    """Recorded samples: times and copies of the state arrays (records first)."""

    t: np.ndarray
    i_br: np.ndarray
    v_node: np.ndarray
    xc: np.ndarray
    sc: np.ndarray


# ---------------------------------------------------------------------------- compiled kernel
@njit(cache=True, fastmath=True)
def _lu_solve(lu, b, work, out):
    """Solve Y x = b from the factors in ``lu`` (a KernelLU as a plain tuple)."""
    Lp, Li, Lx, Up, Ui, Ux, Uinv, perm_r, perm_c = lu
    n = b.shape[0]
    for i in range(n):
        work[perm_r[i]] = b[i]
    for j in range(n):
        yj = work[j]
        for k in range(Lp[j] + 1, Lp[j + 1]):
            work[Li[k]] -= Lx[k] * yj
    for j in range(n - 1, -1, -1):
        d = Up[j + 1] - 1
        work[j] *= Uinv[j]
        zj = work[j]
        for k in range(Up[j], d):
            work[Ui[k]] -= Ux[k] * zj
    for i in range(n):
        out[i] = work[perm_c[i]]


@njit(cache=True, fastmath=True)
def _run(n_steps, n_be, h, wb, t0, rec_every, br, lu, caps, src, cv, st, rec):  # noqa: C901
    """Advance ``n_steps`` steps of size h (the first ``n_be`` are backward-Euler half steps) from
    t0: ``br`` a KernelBranches, ``lu`` a KernelLU, ``caps`` KernelCapacitors, ``src`` KernelSources,
    ``cv`` KernelConverters, ``st`` the KernelState (updated in place) and ``rec`` the KernelRecords
    (filled every ``rec_every`` steps), each as a plain tuple. Returns (t, number of records, a
    probe: a sum over the state, not finite once any state is not)."""
    # Each input is unpacked once, in its field order, into locals named after the fields: numba
    # dispatches plain tuples twice as fast as named ones (5 us per call), and a tuple field read
    # inside the loops would take a new reference each time (slower, and a different fast-math
    # rounding). tests/plant/test_dynamics.py checks these lines against the field definitions.
    br_frm, br_to, br_role, br_G, br_c1, br_c2 = br
    cap_bus, cap_k, cap_G = caps
    src_node, src_v, src_w = src
    (cv_bus, cv_br, Pm, Qm, PBe, PBo, Yn, Kc, PDw, PDwo, PDfr, PDfro, m_p, n_q, m_d, tau, ideal, zvi_w, active) = cv
    i_br, v_node, i_cap, xc, sc, hist, rot = st
    rec_t, rec_i_br, rec_v_node, rec_xc, rec_sc = rec
    nbr = br_frm.shape[0]
    ncv = cv_bus.shape[0]
    n_bus = lu[-1].shape[0]  # perm_c: the nodal system is over the kernel's buses
    inj = np.zeros(n_bus, np.complex128)
    work = np.zeros(n_bus, np.complex128)
    vb = np.zeros(n_bus, np.complex128)
    H = np.zeros(nbr, np.complex128)
    Jc = np.zeros(cap_bus.shape[0], np.complex128)
    ni = xc.shape[1]
    Xh = np.zeros((ncv, ni), np.complex128)
    nrec = 0
    t = t0
    done = 0.0  # completed time in units of h
    for step in range(n_steps):
        be = step < n_be
        hs = 0.5 * h if be else h
        t += hs
        for k in range(src_node.shape[0]):
            v_node[src_node[k]] = src_v[k] * np.exp(1j * src_w[k] * t)
        inj[:] = 0.0
        # ---- companion sources of the branches
        for k in range(nbr):
            f, to = br_frm[k], br_to[k]
            if br_c1[k] == 0.0:  # static or open branch: no history
                H[k] = 0.0
            elif be:
                H[k] = br_c1[k] * i_br[k]
            else:
                vf = v_node[f]
                vt = v_node[to] if to >= 0 else 0.0
                H[k] = br_c2[k] * i_br[k] + br_G[k] * (vf - vt)
            if br_role[k] == ROLE_COUPLING:
                continue  # enters through its converter's Norton equivalent
            if br_role[k] == ROLE_BUS:
                inj[f] -= H[k]
            else:  # ROLE_KNOWN: the known voltage drives the bus end
                inj[to] += br_G[k] * v_node[f]
            if to >= 0:
                inj[to] += H[k]
        for c in range(cap_bus.shape[0]):
            b = cap_bus[c]
            if be:
                Jc[c] = cap_k[c] * v_node[b]
            else:
                Jc[c] = (2.0 * cap_k[c] - cap_G[c]) * v_node[b] + i_cap[c]
            inj[b] += Jc[c]
        # ---- converters: predictor, inner-loop history, Norton source at the PCC
        for i in range(ncv):
            if not active[i]:
                continue
            if be or hist[i, HIST_HAS_PREV] < 0.5:
                pf_p = sc[i, SC_PF] + hs * hist[i, HIST_DPF]
                qf_p = sc[i, SC_QF] + hs * hist[i, HIST_DQF]
                dl_p = sc[i, SC_DELTA] + hs * wb * hist[i, HIST_DW]
            else:
                pf_p = sc[i, SC_PF] + 0.5 * hs * (3.0 * hist[i, HIST_DPF] - hist[i, HIST_DPF_PREV])
                qf_p = sc[i, SC_QF] + 0.5 * hs * (3.0 * hist[i, HIST_DQF] - hist[i, HIST_DQF_PREV])
                dl_p = sc[i, SC_DELTA] + 0.5 * hs * wb * (3.0 * hist[i, HIST_DW] - hist[i, HIST_DW_PREV])
            # own-frame output current at t_n with the rotation it was computed with last step
            k = cv_br[i]
            io_n = i_br[k] * np.conj(rot[i])
            rot[i] = np.exp(1j * (dl_p - m_d[i] * pf_p))  # (4.3): theta = delta - m_D P_f
            e_n = sc[i, SC_E_STAR] - n_q[i] * sc[i, SC_QF]  # (2.64b) at t_n and predicted
            e_p = sc[i, SC_E_STAR] - n_q[i] * qf_p
            # remainders of order (omega - 1), explicit: (c_w P D_w + c_fr P D_fr) applied to (x_n, i_o,n)
            dw = hist[i, HIST_DW]  # omega_n - 1
            dfr = dw - m_d[i] * hist[i, HIST_DPF] / wb  # frame speed - 1
            cw = (0.5 * hs if be else hs) * dw
            cf = (0.5 * hs if be else hs) * dfr
            for a in range(0 if ideal[i] else ni):  # an ideal source has only its Thevenin v_o
                acc = (cw * PDwo[i, a] + cf * PDfro[i, a]) * io_n
                if be:
                    for b2 in range(ni):
                        acc += (Pm[i, a, b2] + cw * PDw[i, a, b2] + cf * PDfr[i, a, b2]) * xc[i, b2]
                    acc += PBe[i, a] * e_p
                else:
                    for b2 in range(ni):
                        acc += (Qm[i, a, b2] + cw * PDw[i, a, b2] + cf * PDfr[i, a, b2]) * xc[i, b2]
                    acc += PBe[i, a] * (e_n + e_p) + PBo[i, a] * io_n
                Xh[i, a] = acc
            if ideal[i]:  # (B.13) at the end of the step; no other inner state
                Xh[i, XC_VO] = e_p + zvi_w[i] * dw * io_n
            if Yn[i] != 0.0:
                inj[cv_bus[i]] += Yn[i] * Xh[i, XC_VO] * rot[i] + Kc[i] * H[k]
        # ---- network solve
        _lu_solve(lu, inj, work, vb)
        v_node[:n_bus] = vb
        for k in range(nbr):
            if br_role[k] != ROLE_COUPLING:
                vt = v_node[br_to[k]] if br_to[k] >= 0 else 0.0
                i_br[k] = br_G[k] * (v_node[br_frm[k]] - vt) + H[k]
        for c in range(cap_bus.shape[0]):
            i_cap[c] = cap_G[c] * v_node[cap_bus[c]] - Jc[c]
        # ---- converters: inner update, powers, corrector
        for i in range(ncv):
            k = cv_br[i]
            if not active[i]:
                continue
            if Yn[i] != 0.0:
                io_c = Yn[i] * (Xh[i, XC_VO] * rot[i] - v_node[cv_bus[i]]) + Kc[i] * H[k]
            else:
                io_c = 0.0j
            i_br[k] = io_c
            io = io_c * np.conj(rot[i])
            for a in range(ni):
                xc[i, a] = Xh[i, a] + PBo[i, a] * io
            v_node[br_frm[k]] = xc[i, XC_VO] * rot[i]
            s = xc[i, XC_VO] * np.conj(io)  # (2.34) at the point of control
            c = 0.5 * hs / tau[i]
            w_old = sc[i, SC_W_STAR] - m_p[i] * sc[i, SC_PF]  # (2.64a)
            if be:
                pf_new = (sc[i, SC_PF] + 2.0 * c * s.real) / (1.0 + 2.0 * c)
                qf_new = (sc[i, SC_QF] + 2.0 * c * s.imag) / (1.0 + 2.0 * c)
                w_new = sc[i, SC_W_STAR] - m_p[i] * pf_new
                sc[i, SC_DELTA] += hs * wb * (w_new - 1.0)
            else:
                pf_new = (sc[i, SC_PF] * (1.0 - c) + c * (sc[i, SC_P] + s.real)) / (1.0 + c)
                qf_new = (sc[i, SC_QF] * (1.0 - c) + c * (sc[i, SC_Q] + s.imag)) / (1.0 + c)
                w_new = sc[i, SC_W_STAR] - m_p[i] * pf_new
                sc[i, SC_DELTA] += 0.5 * hs * wb * (w_old + w_new - 2.0)
            hist[i, HIST_DPF_PREV] = hist[i, HIST_DPF]
            hist[i, HIST_DQF_PREV] = hist[i, HIST_DQF]
            hist[i, HIST_DW_PREV] = hist[i, HIST_DW]
            hist[i, HIST_DPF] = (s.real - pf_new) / tau[i]
            hist[i, HIST_DQF] = (s.imag - qf_new) / tau[i]
            hist[i, HIST_DW] = w_new - 1.0
            hist[i, HIST_HAS_PREV] = 0.0 if be else 1.0
            sc[i, SC_PF], sc[i, SC_QF], sc[i, SC_P], sc[i, SC_Q] = pf_new, qf_new, s.real, s.imag
        done += hs / h
        if nrec < rec_t.shape[0] and done >= (nrec + 1) * rec_every - 1e-9:
            rec_t[nrec] = t
            rec_i_br[nrec] = i_br
            rec_v_node[nrec] = v_node
            rec_xc[nrec] = xc
            rec_sc[nrec] = sc
            nrec += 1
    z = np.sum(i_br) + np.sum(v_node) + np.sum(i_cap) + np.sum(xc)
    return t, nrec, np.sum(sc) + z.real + z.imag


# ---------------------------------------------------------------------------- Python side
def _inner_matrices(model: Model, ni: int) -> tuple[np.ndarray, ...]:
    """A, B_e, B_o at omega = omega_fr = 1 and their omega / omega_fr slopes, exact, from the GFr
    block's own inner-loop equations (they are linear in the states and inputs, affine in omega).
    ``ni`` = 4 leaves out the washout state of a transient virtual impedance when no GFr has one."""
    g = model.need_gfr()
    n = g.n
    one = np.ones(n)

    def f(xc, e, io, w, wf):
        full = np.zeros((len(INNER), n), complex)
        full[:ni] = xc
        return g.inner_derivatives(full, e, io, w * one, wf * one)[:ni]  # (ni, n)

    zero_x, zero = np.zeros((ni, n), complex), np.zeros(n, complex)
    A, Dw, Dfr = (np.zeros((n, ni, ni), complex) for _ in range(3))
    for b in range(ni):
        xc = zero_x.copy()
        xc[b] = 1.0
        base = f(xc, zero, zero, 1.0, 1.0)
        if not np.allclose(f(1j * xc, zero, zero, 1.0, 1.0), 1j * base, rtol=0, atol=1e-9 * np.abs(base).max()):
            raise ValueError("the GFr inner loops are not complex-linear: use the implicit solver")
        A[:, :, b] = base.T
        Dw[:, :, b] = (f(xc, zero, zero, 2.0, 1.0) - base).T
        Dfr[:, :, b] = (f(xc, zero, zero, 1.0, 2.0) - base).T
    Be = f(zero_x, one + 0j, zero, 1.0, 1.0).T
    Bo = f(zero_x, zero, one + 0j, 1.0, 1.0).T
    Dwo = (f(zero_x, zero, one + 0j, 2.0, 1.0) - Bo.T).T
    Dfro = (f(zero_x, zero, one + 0j, 1.0, 2.0) - Bo.T).T
    return A, Be, Bo, Dw, Dwo, Dfr, Dfro


def _ideal_source(model: Model) -> tuple[np.ndarray, np.ndarray]:
    """Each ideal source's v_o = e + (S + (omega - 1) S_w) i_o (B.13: S = -Z_VI at omega = 1):
    (S, S_w) read off the GFr block's own equation on unit inputs, zero for the other converters."""
    g = model.need_gfr()
    full = np.zeros(g.present.shape)
    full[ROW["w*"]] = 1.0
    one = np.ones(g.n, complex)
    s1 = g.v_o_ideal(full, one)
    full[ROW["w*"]] = 2.0
    s_w = g.v_o_ideal(full, one) - s1
    return np.where(g.ideal, s1, 0.0), np.where(g.ideal, s_w, 0.0)


class KernelNetwork(NamedTuple):
    """The network the kernel integrates: its branches, the model node and branch behind each
    kernel node and branch (-1: a Kron transfer branch), and the nodal matrix over the kernel's buses
    without the converters' Norton admittances."""

    branches: KernelBranches
    node_model: np.ndarray
    br_model: np.ndarray
    Y: sp.csc_matrix


class EmtSolver:
    """Fixed-step EMT integration of a ``Model`` (see the module docstring); keeps its internal
    state between calls so that a co-simulation can step it, read measurements and change set
    points without restarting it."""

    name = "emt"

    def __init__(self, model: Model, h: float):
        why = supports(model)
        if why:  # the case asked for a solver that cannot run it
            raise InputError(why)
        self.model, self.h = model, float(h)
        g = self.gfr = model.need_gfr()
        self.ni = len(INNER) if np.any(g.wc > 0) else len(INNER) - 1  # v_o is the fourth
        self.inner = INNER[: self.ni]
        self.A, self.Be, self.Bo, self.Dw, self.Dwo, self.Dfr, self.Dfro = _inner_matrices(model, self.ni)
        self.t = 0.0
        self.rewind = failure.Rewind()
        self._build()
        self.load_state(0.0, model.initial_state(polish=False))
        self.advance(0)  # compile (or load from cache) before anything is timed

    # ------------------------------------------------------------------ matrices
    def _build(self) -> None:
        m, h, wb = self.model, self.h, self.model.omega_b
        g = self.gfr
        br, nb = m.br, m.n_bus
        alpha = np.where(br.dynamic & br.closed, 0.5 * h * wb / np.where(br.l > 0, br.l, 1.0), 0.0)
        z = br.r + 1j * br.l
        dyn = br.dynamic & br.closed
        G = np.where(dyn, alpha / (1 + alpha * z), np.where(br.closed, 1.0 / np.where(z != 0, z, 1.0), 0.0))
        c1 = np.where(dyn, 1.0 / (1 + alpha * z), 0.0).astype(complex)
        c2 = np.where(dyn, (1 - alpha * z) / (1 + alpha * z), 0.0).astype(complex)
        role = np.full(br.n, ROLE_BUS, np.int64)
        role[(br.frm >= nb)] = ROLE_KNOWN
        role[g.branches] = ROLE_COUPLING
        # converter companions (own frame), TR with step h
        I4 = np.eye(self.ni)
        P = np.linalg.inv(I4[None] - 0.5 * h * self.A)
        self.Pm = P
        self.Qm = P @ (I4[None] + 0.5 * h * self.A)
        self.PBe = 0.5 * h * np.einsum("nab,nb->na", P, self.Be)
        self.PBo = 0.5 * h * np.einsum("nab,nb->na", P, self.Bo)
        self.PDw, self.PDfr = P @ self.Dw, P @ self.Dfr
        self.PDwo = np.einsum("nab,nb->na", P, self.Dwo)
        self.PDfro = np.einsum("nab,nb->na", P, self.Dfro)
        s1, self.zvi_w = _ideal_source(m)
        self.PBo[g.ideal, XC_VO] = s1[g.ideal]  # v_o = Xh + PBo i_o, as for the other levels
        zeq = self.PBo[:, XC_VO]
        Gc = G[g.branches]
        closed = br.closed[g.branches] & g.in_service
        self.Yn = np.where(closed, Gc / (1 - Gc * zeq), 0.0).astype(complex)
        self.Kc = np.where(closed, 1.0 / (1 - Gc * zeq), 0.0).astype(complex)
        # bus capacitors
        caps = np.flatnonzero(m.bus_c > 0)
        cp = m.bus_c[caps] / wb
        self.caps = KernelCapacitors(
            caps.astype(np.int64), (2 * cp / h).astype(complex), (2 * cp / h + 1j * m.bus_c[caps]).astype(complex)
        )
        # nodal matrix over the buses: branch companions, capacitors, static shunts
        on = (role != ROLE_COUPLING) & (G != 0)
        f, t, y = br.frm[on], br.to[on], G[on]
        from_bus = role[on] == ROLE_BUS  # a branch from a known-voltage node stamps only its bus end
        both = from_bus & (t >= 0)
        gb = np.flatnonzero(m.bus_g != 0)
        rows = np.concatenate([f[from_bus], t[t >= 0], f[both], t[both], caps, gb])
        cols = np.concatenate([f[from_bus], t[t >= 0], t[both], f[both], caps, gb])
        vals = np.concatenate([y[from_bus], y[t >= 0], -y[both], -y[both], self.caps.G, m.bus_g[gb].astype(complex)])
        Y = sp.csc_matrix((vals, (rows, cols)), shape=(nb, nb))
        net = KernelNetwork(
            KernelBranches(br.frm.astype(np.int64), br.to.astype(np.int64), role, G.astype(complex), c1, c2),
            np.arange(m.n_nodes),
            np.arange(br.n),
            Y,
        )
        if not np.any(dyn & (role != ROLE_COUPLING)) and caps.size == 0:
            net = self._kron(net)
        self.branches = net.branches
        self.node_model, self.br_model, Y = net.node_model, net.br_model, net.Y
        self.k_nbus = Y.shape[0]
        self.node_of = np.full(m.n_nodes, -1, np.int64)
        self.node_of[self.node_model] = np.arange(self.node_model.size)
        self.br_of = np.full(br.n, -1, np.int64)
        self.br_of[self.br_model[self.br_model >= 0]] = np.flatnonzero(self.br_model >= 0)
        self.cv_bus = self.node_of[g.p.bus]
        Y = (Y + sp.csc_matrix((self.Yn, (self.cv_bus, self.cv_bus)), shape=Y.shape)).tocsc()
        lu = spla.splu(Y, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
        L, U = lu.L.tocsc(), lu.U.tocsc()
        L.sort_indices(), U.sort_indices()
        Ud = U.data[U.indptr[1:] - 1]  # the diagonal is the last entry of each sorted column
        self.lu = KernelLU(
            L.indptr.astype(np.int64),
            L.indices.astype(np.int64),
            L.data.astype(complex),
            U.indptr.astype(np.int64),
            U.indices.astype(np.int64),
            U.data.astype(complex),
            (1.0 / Ud).astype(complex),
            lu.perm_r.astype(np.int64),
            lu.perm_c.astype(np.int64),
        )
        self.nnz = L.nnz + U.nnz
        self.y_nnz = Y.nnz  # the LU adds fill-in when nnz > y_nnz + k_nbus (L's unit diagonal)
        if m.grid is not None:
            self.sources = KernelSources(
                self.node_of[np.asarray(m.grid_node, np.int64)],
                (m.grid.p.v * np.exp(1j * m.grid.p.theta)).astype(complex),
                (wb * (m.grid.p.f_pu - 1.0)).astype(float),
            )
        else:
            self.sources = KernelSources(np.zeros(0, np.int64), np.zeros(0, complex), np.zeros(0))
        self.conv = self._converters()
        # The kernel takes its inputs as plain tuples (see _run); these change only here.
        self._kernel_inputs: tuple[tuple, tuple, tuple, tuple, tuple] = (
            tuple(self.branches),
            tuple(self.lu),
            tuple(self.caps),
            tuple(self.sources),
            tuple(self.conv),
        )
        self.n_be = 2

    def _kron(self, net: KernelNetwork) -> KernelNetwork:
        """A static network (every branch but the coupling inductors algebraic, no bus capacitor)
        seen from the converters' buses K only: Y_red = Y_KK - Y_KU Y_UU^-1 Y_UK, each known-voltage
        source entering through one transfer branch per K bus (static, G = its share of the source
        current at that bus); the kernel then solves |K| nodes and loops over the coupling and
        transfer branches alone. Isolated buses carry no voltage and leave the system."""
        m, g = self.model, self.gfr
        frm, to, role, G, c1, c2 = net.branches
        Y = net.Y
        nb = m.n_bus
        K = np.unique(g.p.bus)
        U = np.setdiff1d(np.arange(nb), np.concatenate([K, m.alg.isolated]))
        Yd = Y.toarray()
        X = np.linalg.solve(Yd[np.ix_(U, U)], Yd[np.ix_(U, K)]) if U.size else np.zeros((0, K.size))
        Yred = Yd[np.ix_(K, K)] - Yd[np.ix_(K, U)] @ X
        T = np.zeros((K.size, nb), complex)  # bus injection -> equivalent injection at K
        T[:, K] = np.eye(K.size)
        T[:, U] = -X.T  # Y symmetric: (Y_KU Y_UU^-1) = X^T
        src = np.flatnonzero(role == ROLE_KNOWN)
        cpl = g.branches
        known = np.unique(frm[src])
        node_model = np.concatenate([K, g.terminal_nodes, known])
        node_of = np.full(m.n_nodes, -1, np.int64)
        node_of[node_model] = np.arange(node_model.size)
        n_cpl, n_tr = cpl.size, src.size * K.size
        k_frm = np.concatenate([node_of[frm[cpl]], np.repeat(node_of[frm[src]], K.size)])
        k_to = np.concatenate([node_of[to[cpl]], np.tile(np.arange(K.size), src.size)])
        k_G = np.concatenate([G[cpl], (T[:, to[src]] * G[src]).T.ravel()])
        zeros = np.zeros(n_tr, complex)
        k_role = np.concatenate([np.full(n_cpl, ROLE_COUPLING), np.full(n_tr, ROLE_KNOWN)]).astype(np.int64)
        branches = KernelBranches(
            k_frm.astype(np.int64),
            k_to.astype(np.int64),
            k_role,
            k_G.astype(complex),
            np.concatenate([c1[cpl], zeros]),
            np.concatenate([c2[cpl], zeros]),
        )
        return KernelNetwork(branches, node_model, np.concatenate([cpl, np.full(n_tr, -1)]), sp.csc_matrix(Yred))

    # ------------------------------------------------------------------ state exchange
    def load_state(self, t: float, x: np.ndarray) -> None:
        """Take the model state x at time t (restarts the TR history with two BE half steps)."""
        m = self.model
        v, i_br, _ = m.network_solution(t, x)
        g = self.gfr
        full = g.unpack(m.block_states(x, g))
        a = g.algebraic(full, i_br[g.branches])
        self.t = float(t)
        self.i_br = np.where(self.br_model >= 0, i_br[self.br_model], 0.0).astype(complex)
        self.v_node = v[self.node_model].astype(complex)
        self.i_cap = np.zeros(self.caps.bus.size, complex)
        self.xc = np.stack([full[ROW[n]] + 1j * full[ROW[n] + 1] for n in self.inner], axis=1).astype(complex)
        self.xc[:, XC_VO] = a["v_o"]  # the state, or the ideal source's (B.13)
        self.sc = np.zeros((g.n, N_SC))
        for col, row in SC_ROWS:
            self.sc[:, col] = full[ROW[row]]
        self.sc[:, SC_P], self.sc[:, SC_Q] = a["p"], a["q"]
        self.hist = np.zeros((g.n, N_HIST))
        self.hist[:, HIST_DPF] = (a["p"] - a["pf"]) / g.p.tau_f
        self.hist[:, HIST_DQF] = (a["q"] - a["qf"]) / g.p.tau_f
        self.hist[:, HIST_DW] = a["omega"] - 1.0
        self.rot = np.exp(1j * a["theta"])
        self.n_be = 2
        self.rewind.reset()

    def state(self) -> np.ndarray:
        """The current state in the model's layout."""
        return self._to_x(self.i_br[None], self.xc[None], self.sc[None], self.v_node[None])[0]

    def _to_x(self, i_br: np.ndarray, xc: np.ndarray, sc: np.ndarray, v_node: np.ndarray) -> np.ndarray:
        """Batches of internal arrays (records first) -> states in the model layout."""
        m, g = self.model, self.gfr
        L = m.layout
        x = np.zeros((i_br.shape[0], m.n))
        d, q = pairs(L.branch_slice)
        kb, kn = self.br_of[L.branch_states], self.node_of[L.buscap_nodes]
        x[:, d], x[:, q] = i_br[:, kb].real, i_br[:, kb].imag
        cd, cq = pairs(L.buscap_slice)
        x[:, cd], x[:, cq] = v_node[:, kn].real, v_node[:, kn].imag
        full = np.zeros((i_br.shape[0],) + g.present.shape)
        for k, name in enumerate(self.inner):
            full[:, ROW[name]], full[:, ROW[name] + 1] = xc[..., k].real, xc[..., k].imag
        for col, row in SC_ROWS:
            full[:, ROW[row]] = sc[..., col]
        x[:, L.block_slices[m.blocks.index(g)]] = g.pack(full)
        return x

    def set_setpoints(self, omega_star: ArrayLike | None = None, e_star: ArrayLike | None = None) -> None:
        """Change omega*_i, E*_i [pu] between steps (NaN keeps a value); no refactorisation."""
        for col, val in ((SC_W_STAR, omega_star), (SC_E_STAR, e_star)):
            if val is not None:
                new = np.broadcast_to(np.asarray(val, float), (self.sc.shape[0],))
                self.sc[:, col] = np.where(np.isnan(new), self.sc[:, col], new)
        self.rewind.reset()

    def apply_event(self, ev: Action) -> None:
        if isinstance(ev, Setpoint):
            self.set_setpoints(*setpoint_vectors(ev, self.model.element(ev.target)[1], self.sc.shape[0]))
            return
        x = self.state()
        x_new, _ = self.model.apply_event(ev, x)
        layout = (self.node_model, self.br_model)
        self._build()
        same = all(np.array_equal(a, b) for a, b in zip(layout, (self.node_model, self.br_model)))
        if same and np.array_equal(x_new, x):  # no current interrupted: the solver's own state carries over
            self.n_be = 2
            self.rewind.reset()
        else:
            self.load_state(self.t, x_new)

    # ------------------------------------------------------------------ stepping
    def _converters(self) -> KernelConverters:
        """The converters' kernel inputs. The droop constants and the service flags are the model's
        own arrays (a trip changes ``in_service`` in place)."""
        g, p = self.gfr, self.gfr.p
        return KernelConverters(
            self.cv_bus,
            self.br_of[g.branches],
            self.Pm,
            self.Qm,
            self.PBe,
            self.PBo,
            self.Yn,
            self.Kc,
            self.PDw,
            self.PDwo,
            self.PDfr,
            self.PDfro,
            p.m_p,
            p.n_q,
            p.m_d,
            p.tau_f,
            g.ideal,
            self.zvi_w,
            g.in_service,
        )

    def advance(self, n_steps: int, record_every: int = 0) -> Records:
        """Advance n_steps of h; returns (times [s], states in the model layout) every
        ``record_every`` steps. A state that leaves the finite numbers ends the run with a RunError
        (``failure.Rewind``)."""
        rec = self._records(n_steps // record_every if record_every else 0)
        self.rewind.keep(self, n_steps)
        got = self._kernel(n_steps, max(record_every, 1), rec)
        if got < 0:
            raise self.rewind.failure(self)
        return Records(rec.t[:got], lambda: self._to_x(rec.i_br[:got], rec.xc[:got], rec.sc[:got], rec.v_node[:got]))

    def _records(self, nrec: int) -> KernelRecords:
        nbr, nn, ncv = self.i_br.size, self.v_node.size, self.sc.shape[0]
        return KernelRecords(
            np.zeros(nrec),
            np.zeros((nrec, nbr), complex),
            np.zeros((nrec, nn), complex),
            np.zeros((nrec, ncv, self.ni), complex),
            np.zeros((nrec, ncv, N_SC)),
        )

    def _kernel(self, n_steps: int, rec_every: int, rec: KernelRecords) -> int:
        """n_steps of h in the kernel; the number of records, or -1 if the state is not finite."""
        state = KernelState(self.i_br, self.v_node, self.i_cap, self.xc, self.sc, self.hist, self.rot)
        n_half = self.n_be if n_steps > 0 else 0  # two BE half steps replace the first TR step
        t, got, probe = _run(
            n_steps + n_half // 2,
            n_half,
            self.h,
            self.model.omega_b,
            self.t,
            rec_every,
            *self._kernel_inputs,
            tuple(state),
            tuple(rec),
        )
        self.t = t
        self.n_be = 0
        return got if math.isfinite(probe) else -1

    # ------------------------------------------------------------------ replay (failure.Rewind)
    def snapshot(self) -> tuple:
        arrays = (self.i_br, self.v_node, self.i_cap, self.xc, self.sc, self.hist, self.rot)
        return (self.t, self.n_be) + tuple(a.copy() for a in arrays)

    def restore(self, snap: tuple) -> None:
        self.t, self.n_be = snap[:2]
        self.i_br, self.v_node, self.i_cap, self.xc, self.sc, self.hist, self.rot = (a.copy() for a in snap[2:])

    def steps(self, n: int) -> bool:
        return self._kernel(n, 1, self._records(0)) >= 0

    def measure(self) -> dict[str, np.ndarray]:
        """Measurements at the current step, from the solver's own arrays (no network solve)."""
        p = self.gfr.p
        sc = self.sc
        v_pcc = self.v_node[self.cv_bus]
        v_o = self.v_node[self.node_of[self.gfr.terminal_nodes]]  # v_o^c, as the network saw it
        return dict(
            freq=sc[:, SC_W_STAR] - p.m_p * sc[:, SC_PF],
            v=np.abs(self.xc[:, XC_VO]),
            p_f=sc[:, SC_PF].copy(),
            q_f=sc[:, SC_QF].copy(),
            p=sc[:, SC_P].copy(),
            q=sc[:, SC_Q].copy(),
            v_pcc=np.abs(v_pcc),
            theta_pcc=np.angle(v_pcc),
            theta_o=np.angle(v_o),
            pcc_closed=p.pcc_closed.copy(),
            w_star=sc[:, SC_W_STAR].copy(),
            e_star=sc[:, SC_E_STAR].copy(),
        )
