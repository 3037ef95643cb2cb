"""Closed-loop small-signal model: the linearised plant, the consensus secondary laws of every agent
and a Pade block on every delayed (link, signal) pair (thesis Section 2.7.2, Figs. 2.17 and 2.22).

The laws are not rewritten here: ``agents.secondary.consensus_rates`` is affine in the signals it
combines, so its coefficients are read off exactly by evaluating it on unit signals. Agent i
receives from each in-neighbour j, through a link of delay T, the signals it broadcasts
(omega_j, m_Pj P_j, n_Qj Q_j and, when beta != 0, |v_j|), each through its own Pade block as
Fig. 2.17 draws it; its own signals enter undelayed. The plant's secondary set-point states
omega*_i, E*_i (zero rows in the open-loop plant) get the law's rates.

A leader whose frequency set point follows a PI on a measured signal instead of its consensus row
(Chapter 4: the synchronisation PI (4.10) on theta_diff, the power PI (4.12)) is added around the
closed loop by ``drive_setpoint``, with a Pade block on that measurement's link.

Units: pu, seconds, eigenvalues in rad/s.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from gridswarm.agents.secondary import LocalMeas, NeighbourValue, consensus_rates
from gridswarm.app.progress import Progress
from gridswarm.plant.linear.pade import pade
from gridswarm.scenario import Swarm

OWN = ("omega", "v", "p", "q")  # LocalMeas fields the law reads from the agent's own converter
SENT = ("omega", "mp_p", "nq_q", "v")  # Consensus fields a neighbour sends


@dataclass
class LinearModel:
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    state_names: list[str]
    input_names: list[str]
    output_names: list[str]


def reference_coefficients(swarm: Swarm, dg: str, m_p: float, n_q: float) -> dict:
    """d(rates)/d(omega_ref) and d(rates)/d(v_ref) of agent ``dg`` (non-zero for pinned agents)."""
    sec = swarm.secondary
    a, g = swarm.graph.in_neighbours(dg), swarm.graph.pinning.get(dg, 0.0)
    me = LocalMeas(0.0, 0.0, 0.0, 0.0, m_p, n_q)
    nb = {j: NeighbourValue(0.0, 0.0, 0.0, 0.0) for j in a}
    base = np.array(consensus_rates(me, nb, a, g, sec))
    return {
        ref: tuple(
            np.array(consensus_rates(me, nb, a, g, dataclasses.replace(sec, **{ref: getattr(sec, ref) + 1}))) - base
        )
        for ref in ("omega_ref", "v_ref")
    }


def law_coefficients(swarm: Swarm, dg: str, m_p: float, n_q: float):
    """Coefficients of (d omega*/dt, d E*/dt) of agent ``dg`` [pu/s per pu]: on its own signals
    (dict field -> (cw, ce)) and on each in-neighbour's sent signals (dict (j, field) -> (cw, ce)).
    The law is affine, so rate(unit signal) - rate(0) is its coefficient exactly."""
    sec = swarm.secondary
    a, g = swarm.graph.in_neighbours(dg), swarm.graph.pinning.get(dg, 0.0)

    def rates(own: dict, sent: dict) -> np.ndarray:
        me = LocalMeas(*(own.get(f, 0.0) for f in OWN), m_p, n_q)
        nb = {j: NeighbourValue(*(sent.get((j, f), 0.0) for f in SENT)) for j in a}
        return np.array(consensus_rates(me, nb, a, g, sec))

    base = rates({}, {})
    own = {f: tuple(rates({f: 1.0}, {}) - base) for f in OWN}
    nb = {(j, f): tuple(rates({}, {(j, f): 1.0}) - base) for j in a for f in SENT}
    return own, {k: c for k, c in nb.items() if any(c)}


def closed_loop(  # noqa: C901
    A: np.ndarray,
    C: np.ndarray,
    state_names: list[str],
    output_names: list[str],
    swarm: Swarm,
    m_p: np.ndarray,
    n_q: np.ndarray,
    delay_s: float | None = None,
    order: int = 3,
    B: np.ndarray | None = None,
    D: np.ndarray | None = None,
    input_names: list[str] | None = None,
    references: bool = False,
) -> LinearModel:
    """The closed loop around the open-loop plant (A, B, C, D).

    ``C`` must contain, for every converter, the outputs "<dg>/freq", "<dg>/v", "<dg>/p_f", "<dg>/q_f";
    ``state_names`` must name the set-point states "<dg>/w*" and "<dg>/E*". ``delay_s`` is the delay
    of every link (default: the scenario's [links] delay); per-link delays come from ``swarm.links``
    when ``delay_s`` is None. The closed-loop outputs are the plant's. ``references`` appends the
    secondary references omega_ref and v_ref as inputs (Chapter 3's leader set-point inputs)."""
    n = A.shape[0]
    row = {name: k for k, name in enumerate(state_names)}
    out = {name: k for k, name in enumerate(output_names)}
    agents = list(swarm.agents)
    signal_row = {}  # (dg, sent field) -> output row giving it from the plant state
    for i, dg in enumerate(agents):
        f, v, p, q = (C[out[f"{dg}/{k}"]] for k in ("freq", "v", "p_f", "q_f"))
        signal_row[dg] = dict(omega=f, v=v, p=p, q=q, mp_p=m_p[i] * p, nq_q=n_q[i] * q)
    blocks = []  # (i, j, field, Ap, Bp, Cp, Dp)
    rows_w, rows_e = np.zeros((len(agents), n)), np.zeros((len(agents), n))
    for i, dg in enumerate(agents):
        own, nb = law_coefficients(swarm, dg, float(m_p[i]), float(n_q[i]))
        for fld, (cw, ce) in own.items():
            rows_w[i] += cw * signal_row[dg][fld]
            rows_e[i] += ce * signal_row[dg][fld]
        for (j, fld), (cw, ce) in nb.items():
            T = swarm.links.params(j, dg).delay_s if delay_s is None else delay_s
            blocks.append((i, j, fld, cw, ce) + pade(T, order))
    nz = sum(b[5].shape[0] for b in blocks)
    Acl = np.zeros((n + nz, n + nz))
    Acl[:n, :n] = A
    names = list(state_names)
    k = n
    for i, j, fld, cw, ce, Ap, Bp, Cp, Dp in blocks:
        m = Ap.shape[0]
        u = signal_row[j][fld]  # the delayed signal's input: a row over the plant state
        Acl[k : k + m, k : k + m] = Ap
        Acl[k : k + m, :n] += np.outer(np.ravel(Bp), u)
        y_z, y_x = np.ravel(Cp), float(np.ravel(Dp)[0]) * u  # delayed output = Cp z + Dp u
        for r, c in ((row[f"{agents[i]}/w*"], cw), (row[f"{agents[i]}/E*"], ce)):
            Acl[r, k : k + m] += c * y_z
            Acl[r, :n] += c * y_x
        names += [f"Delay-{fld}({j}->{agents[i]})({s + 1})" for s in range(m)]
        k += m
    for i, dg in enumerate(agents):  # the agent's own, undelayed signals
        Acl[row[f"{dg}/w*"], :n] += rows_w[i]
        Acl[row[f"{dg}/E*"], :n] += rows_e[i]
    u_names = list(input_names or [])
    nu = 0 if B is None else B.shape[1]
    Bcl = np.zeros((n + nz, nu + (2 if references else 0)))
    if B is not None:
        Bcl[:n, :nu] = B
    if references:
        for i, dg in enumerate(agents):
            ref = reference_coefficients(swarm, dg, float(m_p[i]), float(n_q[i]))
            for col, key in ((nu, "omega_ref"), (nu + 1, "v_ref")):
                Bcl[row[f"{dg}/w*"], col] += ref[key][0]
                Bcl[row[f"{dg}/E*"], col] += ref[key][1]
        u_names += ["omega_ref", "v_ref"]
    Ccl = np.zeros((C.shape[0], n + nz))
    Ccl[:, :n] = C
    Dcl = np.zeros((C.shape[0], Bcl.shape[1]))
    if D is not None:
        Dcl[:, :nu] = D
    return LinearModel(Acl, Bcl, Ccl, Dcl, names, u_names, list(output_names))


def drive_setpoint(
    lin: LinearModel,
    state: str,
    law: tuple,
    signal: np.ndarray,
    signal_d: np.ndarray | None = None,
    delay_s: float = 0.0,
    order: int = 3,
    label: str = "signal",
) -> LinearModel:
    """``lin`` with the set-point state ``state`` (e.g. a leader's "DG1/w*") driven by a PI on a
    measured signal instead of its consensus row: the leader's synchronisation PI (4.10) on
    theta_diff (thesis Section 4.2.4), or its power PI (4.12) on P*_1 - P_1.

    ``law`` is the PI as (A_p, B_p, C_p, D_p), read off the law (``agents.sync.sync_pi_state_space``
    or ``power_pi_state_space``): one integrator (A_p = 0), so that the set point is
    x* = x*_0 + C_p xi + D_p y with dxi/dt = B_p y. ``signal`` is the row over ``lin``'s states that
    gives the measured signal (``signal_d`` its row over the inputs, default none); it reaches the
    agent through a Pade block of ``delay_s`` [s] and ``order`` (states "Delay-<label>(k)", appended).
    The PI needs no state of its own: the set-point state is its integrator, in velocity form

        dx*/dt = C_p B_p y + D_p dy/dt,   dy/dt = Y dX/dt  (y = Y X + Y_u u),

    exact for the linear model between input steps (an input step would give D_p an impulse,
    which the linear model leaves out). The state's former row (and its reference inputs, if it was
    pinned) are replaced; the other laws, the outputs and the state names are kept."""
    Ap, Bp, Cp, Dp = (np.atleast_2d(np.asarray(m, float)) for m in law)
    if Ap.shape != (1, 1) or Ap[0, 0] != 0.0 or Cp[0, 0] == 0.0:
        raise ValueError("drive_setpoint takes a PI: one integrator state (A_p = 0, C_p != 0)")
    kp, ki = float(Dp[0, 0]), float(Cp[0, 0] * Bp[0, 0])
    n, nu = lin.A.shape[0], lin.B.shape[1]
    c = np.asarray(signal, float).reshape(n)
    d = np.zeros(nu) if signal_d is None else np.asarray(signal_d, float).reshape(nu)
    Ad, Bd, Cd, Dd = pade(delay_s, order)
    nz = Ad.shape[0]
    A = np.zeros((n + nz, n + nz))
    A[:n, :n] = lin.A
    A[n:, n:] = Ad
    A[n:, :n] = np.outer(np.ravel(Bd), c)
    B = np.zeros((n + nz, nu))
    B[:n] = lin.B
    B[n:] = np.outer(np.ravel(Bd), d)
    dd = float(np.ravel(Dd)[0])
    Y = np.concatenate([dd * c, np.ravel(Cd)])  # the received signal y = Y X + Y_u u
    Yu = dd * d
    k = lin.state_names.index(state)
    A[k], B[k] = 0.0, 0.0
    den = 1.0 - kp * Y[k]  # non-zero unless the signal feeds straight through the set point
    A[k] = (ki * Y + kp * (Y @ A)) / den
    B[k] = (ki * Yu + kp * (Y @ B)) / den
    C = np.zeros((lin.C.shape[0], n + nz))
    C[:, :n] = lin.C
    names = list(lin.state_names) + [f"Delay-{label}({s + 1})" for s in range(nz)]
    return LinearModel(A, B, C, lin.D.copy(), names, list(lin.input_names), list(lin.output_names))


def structural(lam: np.ndarray, tol: float = 1e-7) -> np.ndarray:
    """Mask of the structural zero eigenvalues (the angle reference of a fixed frame, integrators of
    states no law moves), which do not decide stability."""
    return np.abs(lam) < tol


def max_real(A: np.ndarray) -> float:
    """Largest real part among the non-structural eigenvalues (-inf if there are none)."""
    lam = np.linalg.eigvals(A)
    return float(np.max(lam[~structural(lam)].real, initial=-np.inf))


def delay_sweep(build, delays) -> list[tuple[float, np.ndarray]]:
    """Eigenvalues of ``build(T).A`` for every delay T [s] (Figure 2.22)."""
    out = []
    with Progress("delay sweep", len(delays), "delays") as bar:
        for T in delays:
            out.append((float(T), np.linalg.eigvals(build(T).A)))
            bar.advance(note=f"T = {T * 1e3:g} ms")
    return out


def critical_delay(build, delays, tol: float = 1e-4, max_re=None) -> float | None:
    """The smallest delay [s] at which an eigenvalue crosses into Re > 0: first unstable point of the
    sweep, refined by bisection to ``tol``; None if the whole sweep is stable. ``max_re``: the
    largest non-structural real part at each of ``delays`` when a sweep has them already."""
    stable_T = None
    for k, T in enumerate(delays):
        if (max_re[k] if max_re is not None else max_real(build(T).A)) > 0:
            lo, hi = (stable_T if stable_T is not None else 0.0), float(T)
            while hi - lo > tol:
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if max_real(build(mid).A) <= 0 else (lo, mid)
            return hi
        stable_T = float(T)
    return None
