"""Tertiary control: consensus-based economic dispatch (thesis Chapter 5, eqs. (5.1)-(5.29)).

Units: active power P in MW, cost C in $/h, marginal cost lambda in $/MWh. The cost of unit i is
C_i(P) = c_a P^2 + c_b P + c_c (5.1), (2.93): c_a is the quadratic coefficient [$/MW^2h], c_b the
linear one [$/MWh] (Table 5.1 prints them as "$/MW^2" and "$/MW"). Eq. (5.29) prints the two
swapped; that is a typo: only c_a quadratic reproduces the 994.4726 $/h of Table 5.3.

Contents:

* cost records: :class:`UnitCost` (one unit: what its agent knows) and :class:`Costs` (all units,
  vectorised arrays with names);
* the centralised baseline "Centr." of Section 5.3.1: :func:`centralised` (bisection on lambda,
  feasibility) and :func:`qp` (scipy cross-check);
* the proposed consensus ED ("T. icost", (5.24)-(5.25) with the saturation feed-forward (5.22)):
  the pure law (:func:`ed_increment`, :func:`relay_value`, :func:`stays_saturated`) and the
  per-agent class :class:`IcostAgent`; its non-triggered variant "icost" ((5.23) sampled):
  :class:`IcostPeriodicAgent`;
* the reference algorithm "ref." of S. Yang, Tan & Xu (2013): :func:`ref_lambda`,
  :func:`ref_mismatch`, :class:`RefAgent` (triggered, "T. ref.") and :class:`RefPeriodicAgent`;
* analysis: :func:`check_balance` (the weight-balance condition behind (5.21)), the Lyapunov
  function W of (5.10) and dW/dt of (5.18), the ED iteration matrix I - gamma 2 C_A L and the gamma
  bounds of (5.27).

The agent classes need only their own cost and limits, the weights a_ij of their in-neighbours,
the common gain and the messages of their in-neighbours: the same class runs offline
(gridswarm.app.dispatch) and in an agent process. Every message is a small NamedTuple
(:class:`EdMsg`, :class:`RefMsg`) whose fields are the wire fields.

Our reconstructions where the thesis is silent (all parameters):

* exit from saturation: (5.22) has no exit rule; we use the KKT conditions (5.5): a unit at P_max
  stays there while the weighted mean of its neighbours' virtual costs is >= its own marginal
  cost at P_max (at P_min: <=), and otherwise takes its increments and advertises its own
  marginal cost again (for at least one iteration, whatever the sign of its next step);
* adjacent saturated agents make (5.22) an implicit equation; we solve it by a few relay
  sub-rounds (Jacobi) inside an iteration, warm-started from the previous iteration, so that a
  saturated agent's own increment is (almost) zero and the total sum P* is kept (5.21);
* a unit whose step crosses a limit is clipped. Clipped as printed ("clip"), that part is lost
  from sum P* and the run ends with an imbalance e_bal = sum P*(K) - P_L (it grows with gamma: 4.3
  MW at 5 % load with the default gamma on Table 5.1, tens of MW on 100 units). The thesis states
  that the feed-forward (5.22) keeps the balance; that holds in continuous time, where a unit
  reaches its limit without overshoot. Our default "carry" keeps it in the discrete form too: the
  unit keeps what it could not take and hands it to the free units through a second scalar of
  the message (:attr:`EdMsg.carry`), solved for in the same relay sub-rounds; e_bal is logged in
  both cases;
* a stopped agent takes no increment any more: its in-neighbours leave it out of (5.24) (its held
  value would otherwise inject power for ever);
* the start: a measured P_i can lie outside [P_min, P_max], and no part of it may be lost (the
  sum (5.21) keeps is the demand). The proposed ED starts from P*_i(0) = P_i as it is (5.20):
  its first step brings the unit within its limits like any step that crosses one (carried on
  with limits "carry", lost and counted with "clip" and in the non-triggered "icost"). The
  reference algorithm starts within the limits with the excess in its mismatch y_i(0). Clipping
  at the start, as we did, lost it silently. Offline runs with a demand but no start use
  :func:`balanced_start`;
* stopping rule: the thesis states none (see :class:`EdParams`); a run balances when |e_bal| is
  within :func:`balance_tolerance`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from gridswarm.agents.graph import adjacency, laplacian

# ----------------------------------------------------------------------------------------------
# Cost records


class UnitCost(NamedTuple):
    """One generating unit: C(P) = c_a P^2 + c_b P + c_c [$/h], P in [p_min, p_max] MW (5.1)."""

    c_a: float  # quadratic coefficient [$/MW^2h], > 0
    c_b: float  # linear coefficient [$/MWh]
    c_c: float  # constant [$/h]
    p_min: float  # [MW]
    p_max: float  # [MW]

    def cost(self, p: float) -> float:
        """C_i(P) [$/h] (5.1), (2.93)."""
        return (self.c_a * p + self.c_b) * p + self.c_c

    def marginal(self, p: float) -> float:
        """lambda_i = dC_i/dP = 2 c_a P + c_b [$/MWh] (5.4), (5.7), (5.9), (2.95)."""
        return 2.0 * self.c_a * p + self.c_b

    def power_at(self, lam: float) -> float:
        """The unit's optimal output at price lambda: clip((lambda - c_b) / (2 c_a), p_min, p_max)."""
        return min(max((lam - self.c_b) / (2.0 * self.c_a), self.p_min), self.p_max)

    def clip(self, p: float) -> float:
        return min(max(p, self.p_min), self.p_max)


@dataclass(frozen=True)
class Costs:
    """The cost data of n units (Table 5.1 layout), as float arrays in ``names`` order."""

    names: tuple[str, ...]
    c_a: np.ndarray  # [$/MW^2h]
    c_b: np.ndarray  # [$/MWh]
    c_c: np.ndarray  # [$/h]
    p_min: np.ndarray  # [MW]
    p_max: np.ndarray  # [MW]

    def __post_init__(self):
        n = len(self.names)
        for f in ("c_a", "c_b", "c_c", "p_min", "p_max"):
            v = np.array(getattr(self, f), dtype=float).reshape(-1)
            if v.shape != (n,):
                raise ValueError(f"{f} has {v.size} values for {n} units")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"{f} must be finite numbers")
            v.setflags(write=False)
            object.__setattr__(self, f, v)
        if len(set(self.names)) != n:
            raise ValueError(f"unit names must be unique: {', '.join(self.names)}")
        for i, name in enumerate(self.names):
            if not self.c_a[i] > 0:
                raise ValueError(
                    f"{name}: c_a = {self.c_a[i]:g} $/MW^2h must be > 0 (strictly convex cost: the "
                    "consensus on marginal costs needs lambda to grow with P)"
                )
            if not self.p_min[i] <= self.p_max[i]:
                raise ValueError(f"{name}: p_min = {self.p_min[i]:g} MW is above p_max = {self.p_max[i]:g} MW")

    @classmethod
    def of(cls, rows: Mapping[str, UnitCost]) -> Costs:
        """From name -> UnitCost (dict order kept)."""
        names = tuple(rows)
        return cls(names, *(np.array([getattr(rows[n], f) for n in names], float) for f in UnitCost._fields))

    @classmethod
    def table_5_1(cls) -> Costs:
        """Table 5.1 (= Table 2.3): DG1-DG4, c_c = 0 (the thesis gives none; Table 5.3 needs 0)."""
        return cls(
            ("DG1", "DG2", "DG3", "DG4"),
            np.array([0.04, 0.03, 0.035, 0.03]),
            np.array([2.0, 3.0, 4.0, 4.0]),
            np.zeros(4),
            np.zeros(4),
            np.full(4, 80.0),
        )

    @property
    def n(self) -> int:
        return len(self.names)

    def unit(self, name: str) -> UnitCost:
        i = self.names.index(name)
        return UnitCost(*(float(getattr(self, f)[i]) for f in UnitCost._fields))

    def units(self) -> dict[str, UnitCost]:
        return {n: self.unit(n) for n in self.names}

    def cost(self, p) -> np.ndarray:
        """C_i(P_i) per unit [$/h]."""
        p = np.asarray(p, float)
        return (self.c_a * p + self.c_b) * p + self.c_c

    def total_cost(self, p) -> float:
        """J = sum_i C_i(P_i) [$/h] (5.8)."""
        return float(self.cost(p).sum())

    def marginal(self, p) -> np.ndarray:
        """lambda_i = 2 c_a P_i + c_b [$/MWh] (5.9)."""
        return 2.0 * self.c_a * np.asarray(p, float) + self.c_b

    def power_at(self, lam: float) -> np.ndarray:
        """P_i(lambda) = clip((lambda - c_b) / (2 c_a), p_min, p_max) [MW]."""
        return np.clip((lam - self.c_b) / (2.0 * self.c_a), self.p_min, self.p_max)


# ----------------------------------------------------------------------------------------------
# Centralised baseline ("Centr.", Section 5.3.1)


class Dispatch(NamedTuple):
    """A dispatch: price lambda [$/MWh], outputs P_i [MW] (names order), cost [$/h], feasibility."""

    lam: float
    p_mw: np.ndarray
    cost_per_h: float
    feasible: bool


def centralised(costs: Costs, demand_mw: float, tol_mw: float = 1e-10) -> Dispatch:
    """The optimum of (5.1) for demand P_L [MW] by bisection on lambda.

    Feasible when sum P_min <= P_L <= sum P_max (``tol_mw`` slack); otherwise every unit sits at
    the nearer bound, ``feasible`` is False and ``lam`` is the end of the price range. Otherwise
    g(lambda) = sum_i P_i(lambda) - P_L is monotone on [min_i lambda_i(P_min), max_i
    lambda_i(P_max)] and the bisection runs until |g| <= ``tol_mw`` or the bracket has shrunk to
    round-off. The thesis names no solver (it calls this "the conventional centralised approach").
    """
    lo = float(np.min(costs.marginal(costs.p_min)))
    hi = float(np.max(costs.marginal(costs.p_max)))
    if demand_mw < costs.p_min.sum() - tol_mw:
        return Dispatch(lo, costs.p_min.copy(), costs.total_cost(costs.p_min), False)
    if demand_mw > costs.p_max.sum() + tol_mw:
        return Dispatch(hi, costs.p_max.copy(), costs.total_cost(costs.p_max), False)
    lam = 0.5 * (lo + hi)
    for _ in range(400):
        lam = 0.5 * (lo + hi)
        g = float(costs.power_at(lam).sum()) - demand_mw
        if abs(g) <= tol_mw or hi - lo <= 4e-16 * max(1.0, abs(lam)):
            break
        if g < 0:
            lo = lam
        else:
            hi = lam
    p = costs.power_at(lam)
    return Dispatch(lam, p, costs.total_cost(p), True)


def qp(costs: Costs, demand_mw: float) -> Dispatch:
    """Cross-check of :func:`centralised`: (5.1) as a QP solved by scipy's SLSQP. ``lam`` is the
    mean marginal cost of the units strictly inside their limits (NaN if there is none)."""
    from scipy.optimize import minimize

    x0 = np.clip(np.full(costs.n, demand_mw / costs.n), costs.p_min, costs.p_max)
    res = minimize(
        costs.total_cost,
        x0,
        jac=lambda p: costs.marginal(p),
        method="SLSQP",
        bounds=list(zip(costs.p_min, costs.p_max)),
        constraints=[{"type": "eq", "fun": lambda p: p.sum() - demand_mw, "jac": lambda p: np.ones_like(p)}],
        options={"ftol": 1e-15, "maxiter": 1000},
    )
    p = np.clip(res.x, costs.p_min, costs.p_max)
    free = (p > costs.p_min + 1e-7) & (p < costs.p_max - 1e-7)
    lam = float(costs.marginal(p)[free].mean()) if free.any() else math.nan
    return Dispatch(lam, p, costs.total_cost(p), bool(res.success) and abs(p.sum() - demand_mw) < 1e-6)


def is_kkt(costs: Costs, p, tol_lam: float = 1e-5, tol_p: float = 1e-7) -> bool:
    """True iff ``p`` is a KKT point of (5.1) for its own total sum(p): every unit strictly inside
    its limits at one lambda (5.4) and the others satisfying (5.5) against it."""
    p = np.asarray(p, float)
    lam_i = costs.marginal(p)
    at_max, at_min = p >= costs.p_max - tol_p, p <= costs.p_min + tol_p
    free = ~(at_max | at_min)
    if free.any():
        lam = lam_i[free].mean()
        if np.ptp(lam_i[free]) > tol_lam:
            return False
    else:
        lam = centralised(costs, float(p.sum())).lam
    return bool(np.all(lam_i[at_max] <= lam + tol_lam) and np.all(lam_i[at_min & ~at_max] >= lam - tol_lam))


def balanced_start(costs: Costs, demand_mw: float) -> np.ndarray:
    """The equal share of ``demand_mw`` [MW] projected onto {sum P = P_L, P_min <= P <= P_max}: every
    unit at one common output c, clipped to its limits, with c such that the outputs sum to P_L
    (the Euclidean projection of the equal share, what equal droops give when the units have
    limits). It is the balanced feasible start the invariance of sum P* (5.21) needs: with the plain
    equal share a unit outside its limits would start the run off balance. Raises ValueError when
    P_L is outside [sum P_min, sum P_max] (no start, and no dispatch, can serve it)."""
    lo, hi = costs.p_min, costs.p_max
    if not lo.sum() - 1e-9 <= demand_mw <= hi.sum() + 1e-9:
        raise ValueError(
            f"a demand of {demand_mw:g} MW is outside what the units can give together "
            f"({lo.sum():g} to {hi.sum():g} MW)"
        )
    # sum_i clip(c, lo_i, hi_i) is piecewise linear in c with its breaks at the limits: find the
    # segment holding P_L and solve the linear piece (no bisection residue in the sum)
    breaks = np.unique(np.concatenate([lo, hi]))
    total = np.array([np.clip(c, lo, hi).sum() for c in breaks])
    j = int(np.searchsorted(total, demand_mw))
    if j == 0:
        c = breaks[0]
    elif j == len(breaks):
        c = breaks[-1]
    else:
        c0, c1, g0, g1 = breaks[j - 1], breaks[j], total[j - 1], total[j]
        c = c0 + (demand_mw - g0) * (c1 - c0) / (g1 - g0)
    return np.clip(np.full(costs.n, c), lo, hi)


def balance_tolerance(n_units: int, eps_p: float) -> float:
    """The |e_bal| [MW] within which a dispatch run balances: n eps_p. The local stopping rule lets
    every agent stop with up to eps_p MW of its balance unsettled (its step |Gamma_i|, the carry in
    transit, or the reference's mismatch |y_i|), so n eps_p bounds what a correct run can leave;
    anything beyond is power the run lost or made up."""
    return n_units * eps_p


# ----------------------------------------------------------------------------------------------
# Graph conditions and analysis


def check_balance(names: Sequence[str], edges: Iterable, gamma, tol: float = 1e-12) -> None:
    """The condition under which the proposed ED keeps sum P* constant ((5.21) for any lambda):
    the matrix [gamma_i a_ij] is weight-balanced, sum_i gamma_i a_ij = gamma_j sum_i a_ji at every
    agent j. The thesis does not state it; it holds with a symmetric graph and a common gamma,
    as in every case study (our reconstruction).

    ``edges`` are (src, dst, a) with a = a_{dst,src} (information src -> dst); ``gamma`` a number
    or a mapping name -> gamma_i. Raises ValueError naming an offending edge when the balance
    fails (the total would drift); warns (UserWarning) when the graph is balanced but not
    symmetric (the Lyapunov proof (5.10)-(5.18) assumes a symmetric A).
    """
    names = tuple(names)
    edges = [(e[0], e[1], float(e[2]) if len(e) > 2 else 1.0) for e in edges]
    g = {n: float(gamma) for n in names} if not isinstance(gamma, Mapping) else {n: float(gamma[n]) for n in names}
    for n, v in g.items():
        if not v > 0:
            raise ValueError(f"gamma of {n} must be > 0, got {v:g}")
    A = adjacency(edges, names)
    G = np.array([g[n] for n in names])[:, None] * A  # G[i, j] = gamma_i a_ij
    imbalance = G.sum(axis=0) - G.sum(axis=1)  # per agent j: what others take from j minus what j takes
    if np.any(np.abs(imbalance) > tol * max(1.0, float(np.abs(G).max(initial=0.0)))):
        j = int(np.argmax(np.abs(imbalance)))
        for i in range(len(names)):  # an edge at j whose two directions differ
            if abs(G[i, j] - G[j, i]) > tol:
                raise ValueError(
                    f"the proposed dispatch needs gamma_i a_ij = gamma_j a_ji (weight balance: otherwise sum P* "
                    f"drifts, (5.21)); edge {names[j]}->{names[i]}: gamma_{names[i]} a = {G[i, j]:g} but "
                    f"{names[i]}->{names[j]}: gamma_{names[j]} a = {G[j, i]:g}"
                    + (" (unequal gamma: use one common gamma)" if A[i, j] == A[j, i] else "")
                )
        raise ValueError(
            f"the proposed dispatch needs a weight-balanced graph; agent {names[j]} is off by {imbalance[j]:g}"
        )
    for i in range(len(names)):
        for j in range(len(names)):
            if abs(G[i, j] - G[j, i]) > tol:
                warnings.warn(
                    f"dispatch graph not symmetric (edge {names[j]}->{names[i]} has no equal reverse): "
                    "sum P* is kept (weight-balanced) but the Lyapunov proof (5.10)-(5.18) assumes a "
                    "symmetric graph",
                    UserWarning,
                    stacklevel=2,
                )
                return


def diameter(A) -> int:
    """The most hops information needs from one agent to another over the graph A (a_ij > 0: j -> i),
    the longest shortest path; n - 1 if some agent cannot reach another (no finite bound)."""
    A = np.asarray(A, float) > 0
    n = len(A)
    reach = np.eye(n, dtype=bool)
    for hops in range(n):
        if reach.all():
            return hops
        reach = reach | (A.astype(int) @ reach.astype(int) > 0)
    return max(n - 1, 0)


def lyapunov_w(A, lam) -> float:
    """W = 1/2 sum_i sum_j a_ij (lambda_i - lambda_j)^2 (5.10) [($/MWh)^2]."""
    A, lam = np.asarray(A, float), np.asarray(lam, float)
    return float(0.5 * np.sum(A * (lam[:, None] - lam[None, :]) ** 2))


def lyapunov_dw(A, c_a, gamma, lam) -> float:
    """dW/dt = -4 sum_i c_a,i gamma_i delta_i^2, delta_i = sum_k a_ik (lambda_i - lambda_k) (5.14),
    (5.18), for the continuous law (5.6) with symmetric A; gamma in MW/s per $/MWh."""
    A, lam = np.asarray(A, float), np.asarray(lam, float)
    delta = laplacian(A) @ lam
    return float(-4.0 * np.sum(np.asarray(c_a) * np.broadcast_to(gamma, lam.shape) * delta**2))


def iteration_matrix(costs: Costs, A, gamma: float) -> np.ndarray:
    """The unsaturated triggered iteration lambda(k+1) = (I - gamma 2 C_A L) lambda(k) ((5.24)
    with (5.9)); C_A = diag(c_a)."""
    return np.eye(costs.n) - gamma * 2.0 * np.diag(costs.c_a) @ laplacian(A)


def iteration_eigs(costs: Costs, A) -> np.ndarray:
    """Eigenvalues of 2 C_A L, sorted (real for a symmetric A): the iteration matrix has
    1 - gamma x for each of them."""
    L = laplacian(A)
    if np.allclose(L, L.T):  # similar to the symmetric S L S, S = sqrt(2 C_A)
        S = np.sqrt(2.0 * costs.c_a)
        return np.linalg.eigvalsh(S[:, None] * L * S[None, :])
    return np.sort(np.linalg.eigvals(2.0 * np.diag(costs.c_a) @ L).real)


def active_set_iterations(costs: Costs, A, gamma: float, demand_mw: float, contraction: float = 1e-5) -> float:
    """Iterations the triggered law (5.24) needs to shrink its slowest mode by ``contraction``
    near the optimum for ``demand_mw``, with the units at a limit there relaying exactly (5.22):
    the free units U then see the Kron-reduced graph L_UU - L_US L_SS^-1 L_SU, and the iteration
    matrix is I - gamma 2 C_A,U of it. 0 with fewer than two free units, inf if that iteration is
    not stable. It depends on gamma and the instance only, not on the treatment of the limits: no
    treatment finishes sooner (flat marginal costs with free units far apart on a path need
    thousands of iterations at the default gamma)."""
    c = costs
    A = np.asarray(A, float)
    p = centralised(c, demand_mw).p_mw
    free = (p > c.p_min + 1e-9) & (p < c.p_max - 1e-9)
    u, s = np.flatnonzero(free), np.flatnonzero(~free)
    if len(u) < 2:
        return 0.0
    L = laplacian(A)
    red = L[np.ix_(u, u)]
    if len(s):
        red = red - L[np.ix_(u, s)] @ np.linalg.solve(L[np.ix_(s, s)], L[np.ix_(s, u)])
    x = np.sort(np.linalg.eigvals(2.0 * np.diag(c.c_a[u]) @ red).real)
    rho = max(abs(1.0 - gamma * x[1]), abs(1.0 - gamma * x[-1]))
    return math.log(contraction) / math.log(rho) if rho < 1 else math.inf


class GammaBounds(NamedTuple):
    """Upper bounds on the common gain gamma [MW per $/MWh per iteration]."""

    printed: float  # (5.27) as printed: min_i (P_max - P_min)/(c_b + c_a P_max^2) / max_i d_i
    reconstructed: float  # (5.27) dimensionally consistent: ... /(c_b + 2 c_a P_max) / max_i d_i
    stability: float  # 2 / rho(2 C_A L): linear stability of the unsaturated iteration


def gamma_bounds(costs: Costs, A) -> GammaBounds:
    """The three bounds. (5.27) as printed adds $/MWh to $/h; our reconstruction bounds
    |Gamma_i| <= gamma d_i max lambda with lambda_max,i = c_b + 2 c_a P_max (Table 5.1 with the
    ring (5.28): 0.1550, 4.1667 and 7.385)."""
    d_max = float(np.max(np.asarray(A, float).sum(axis=1)))
    span = costs.p_max - costs.p_min
    printed = float(np.min(span / (costs.c_b + costs.c_a * costs.p_max**2))) / d_max
    recon = float(np.min(span / (costs.c_b + 2.0 * costs.c_a * costs.p_max))) / d_max
    rho = float(np.max(np.abs(iteration_eigs(costs, A))))
    return GammaBounds(printed, recon, 2.0 / rho if rho > 0 else math.inf)


def auto_gamma(costs: Costs, A) -> float:
    """Our default gamma when none is given: half the reconstructed bound (5.27), and never more
    than half the stability bound. The thesis reports no value."""
    b = gamma_bounds(costs, A)
    return 0.5 * min(b.reconstructed, b.stability)


# ----------------------------------------------------------------------------------------------
# The proposed law, pure functions (scalars; they also work element-wise on NumPy arrays)


def ed_increment(lam_v_own, received: Iterable[tuple], gamma):
    """Gamma_i = gamma_i sum_j a_ij (lambda_v,j - lambda_v,i) (5.24) [MW]; ``received`` holds the
    (a_ij, lambda_v,j) of the in-neighbours. With gamma in MW/s per $/MWh it is the rate dP*_i/dt of
    (5.6) / (5.23)."""
    s = 0.0
    for a, lam in received:
        s = s + a * (lam - lam_v_own)
    return gamma * s


def relay_value(received: Iterable[tuple]):
    """lambda_bar_i = sum_j a_ij lambda_v,j / sum_j a_ij: what a saturated agent advertises (5.22)."""
    num = den = 0.0
    for a, lam in received:
        num = num + a * lam
        den = den + a
    return num / den if den else math.nan


def stays_saturated(sat: int, lam_bar: float, unit: UnitCost) -> bool:
    """Exit rule (our reconstruction from the KKT conditions (5.5)): a unit at P_max (sat = +1)
    stays while lambda_bar >= its marginal cost at P_max; at P_min (sat = -1) while lambda_bar <= its
    marginal cost at P_min."""
    if sat > 0:
        return lam_bar >= unit.marginal(unit.p_max)
    if sat < 0:
        return lam_bar <= unit.marginal(unit.p_min)
    return False


def _limit_state(unit: UnitCost, p: float) -> int:
    return 1 if p >= unit.p_max else (-1 if p <= unit.p_min else 0)


def _start_state(unit: UnitCost, p: float) -> int:
    """The limit state at the start: saturated when P_i(0) is at a limit, free otherwise, and also
    free beyond a limit, so that the first step (5.25) takes it across like any other step."""
    return _limit_state(unit, p) if unit.p_min <= p <= unit.p_max else 0


# ----------------------------------------------------------------------------------------------
# Messages


class EdMsg(NamedTuple):
    """Proposed ED message of agent ``src`` to its out-neighbours: the price lam_v, plus (limits
    "carry", saturated agents only) the carry potential.

    * ``run``: dispatch run id; messages of another run are never mixed (a newer run is buffered).
    * ``k``: iteration index (triggered) or update period index (non-triggered).
    * ``sub``: relay sub-round within iteration k: 0 is the first value of the iteration; a
      saturated agent follows with sub 1, 2, ... (its relay value refined from its neighbours'
      values of sub - 1). Always 0 in the non-triggered variant.
    * ``lam_v``: lambda_v,src(k) [$/MWh]: own marginal cost, or the relay value of (5.22).
    * ``last``: no further sub-round of iteration k follows from src (this value is final for k).
    * ``sat``: src's limit state for iteration k: 0 free, +1 at P_max, -1 at P_min.
    * ``quiet``: src's local convergence test held at iteration k - 1.
    * ``done``: src has stopped (it takes no increment any more: its in-neighbours leave it out).
    * ``carry``: src's carry potential psi_src for (k, sub) [MW per unit link weight], limits
      "carry" only (0 from a free agent and with "clip"): out-neighbour j takes a_j,src (carry -
      psi_j) of power, psi_j its own potential, from src's final message of k; a saturated j also
      uses it in its own Jacobi sub-rounds. See :class:`IcostAgent`.
    """

    src: str
    run: int
    k: int
    sub: int
    lam_v: float
    last: bool = True
    sat: int = 0
    quiet: bool = False
    done: bool = False
    carry: float = 0.0


class RefMsg(NamedTuple):
    """Reference-algorithm message (Yang et al. 2013) of agent ``src``: two scalars per iteration.

    * ``run``, ``k``, ``done``: as in :class:`EdMsg`.
    * ``quiet``: src's quiet level after iteration k - 1: 0 if its local test failed, else 1 + the
      lowest level of its running in-neighbours (level q says that every agent within q - 1 hops
      passed its test in the last iterations; see :class:`RefAgent`).
    * ``lam``: lambda_src[k], its incremental-cost estimate [$/MWh].
    * ``y_share``: p_ij y_src[k] [MW], the share of its demand-generation mismatch estimate that
      src passes to each out-neighbour (column-stochastic weight p_ij = 1/(1 + |N_src^out|),
      applied by the sender so that the receiver needs no data of src).
    """

    src: str
    run: int
    k: int
    lam: float
    y_share: float
    quiet: int = 0
    done: bool = False


# ----------------------------------------------------------------------------------------------
# Per-agent classes


LIMITS = ("clip", "carry")
_RELAY_SETTLED = 0.1  # a relay sub-round has settled when it moves Gamma_i (and the carry) this far below eps_p
_CARRY_QUIET = 0.01  # limits "carry": quiet only while the carry held or taken is this far below eps_p


@dataclass(frozen=True)
class EdParams:
    """Stopping rule and relay settings of the dispatch agents (our reconstruction: the thesis
    states no stopping rule). An agent stops when its local test holds and all its in-neighbours
    reported ``quiet``, ``m_quiet`` iterations in a row, at ``k_max``, or once all its
    in-neighbours have stopped (nothing is left to exchange). The local test: |Gamma_i| < eps_p,
    max_j |lambda_v,j - lambda_v,i| < eps_lam over the in-neighbours still running,
    |lambda_v,i(k) - lambda_v,i(k-1)| < eps_lam (a saturated agent's increment and spread are ~0 by
    construction of (5.22): without this it would stop while the free agents it relays still
    move), and with limits "carry" the carry it holds and takes below 1 % of eps_p (a unit at a
    limit may also stop holding a carry that no free agent can take and that moves no more).
    ``relay_rounds``: the most sub-rounds of a saturated agent that has a saturated in-neighbour
    (one is exact when none of its in-neighbours is saturated); 0 is the lagged variant (the relay
    value of the previous iteration; kept for ablation).
    ``limits``: what happens to the part of an increment a unit at its limit cannot take, see
    :class:`IcostAgent`."""

    eps_p: float = 1e-6  # [MW]
    eps_lam: float = 1e-6  # [$/MWh]
    m_quiet: int = 3
    k_max: int = 2000
    relay_rounds: int = 4
    limits: str = "carry"  # "carry" (default, see IcostAgent) or "clip" (the equations as printed)

    def __post_init__(self):
        if not (
            self.eps_p > 0
            and self.eps_lam > 0
            and self.m_quiet >= 1
            and self.k_max >= 1
            and self.relay_rounds >= 0
            and self.limits in LIMITS
        ):
            raise ValueError(f"bad dispatch agent parameters {self}")


class EdResult(NamedTuple):
    """An agent's state at the end of (or during) a run."""

    run: int
    k: int  # iterations done
    p_mw: float  # P*_i(k): the tertiary set point P^ref,T_i once done
    lam_v: float  # lambda_v,i(k) [$/MWh]
    sat: int  # 0, +1 (at P_max), -1 (at P_min)
    done: bool
    converged: bool  # stopped by the local rule (False: k_max reached or still running)
    clipped_mw: float  # sum of the parts of Gamma_i lost at the limits (limits "clip"; e_bal = -sum)
    carry_mw: float  # power held at the last iteration (limits "carry"; once done, handed on in the last message) [MW]


class IcostAgent:
    """Agent i of the proposed consensus ED, triggered discrete form (5.24)-(5.25) ("T. icost").

    Protocol of run ``r`` (message-driven; ``start`` and ``receive`` return the messages to send
    to every out-neighbour):

    * ``start(r, p_mw)``: P*_i(0) = the measured P_i (5.20), k = 0; sends lambda_v,i(0). A unit at
      a limit starts saturated; a unit outside its limits (a measured output can be) starts free,
      and its first step (5.25) takes it across its limit like any other step, so that with
      "carry" sum (P* + carry) = sum_i P_i(0) from the start (with "clip" the part beyond the
      limit is lost and counted in ``clipped_mw``).
    * iteration k: once the final iteration-k value of every in-neighbour is in (messages of other
      iterations are buffered, never mixed), Gamma_i(k) = gamma sum_j a_ij (lambda_v,j(k) -
      lambda_v,i(k)) (5.24) over the in-neighbours still running. A free agent sets P*_i(k+1) =
      P*_i(k) + Gamma_i(k) (5.25), clipped to [P_min, P_max] (for the clipped part see ``limits``
      below); crossing a limit makes it saturated. A saturated agent stays at its limit and
      advertises the relay value (5.22); when the exit rule :func:`stays_saturated` releases it, it
      takes its increment like a free agent and advertises its own marginal cost again, for at least
      one iteration (re-entering at once on a step that points outwards, it would relay for ever a
      value that should release it).
    * relay sub-rounds: a saturated agent sends a provisional value (sub 0: the relay value of the
      previous iteration), then sub 1 = the weighted mean of its in-neighbours' sub-0 values; if one
      of them is saturated too it goes on (Jacobi on the implicit (5.22)) until its value has
      settled (it moves Gamma_i a tenth of eps_p or less) or to sub ``relay_rounds``. A free agent
      sends one message per iteration.
    * stop: the local rule of :class:`EdParams`; the last message has ``done`` set. A stopped agent
      takes no increment any more, so its in-neighbours leave it out of (5.24) and (5.22) from then
      on (a held value still counted would inject gamma a_ij (lambda_v,j - lambda_v,i) every
      iteration: (5.21) would fail, and a saturated agent stopped early would pin the price of the
      others). ``result()`` is then the set point P^ref,T_i = P*_i(K).
    * limits "clip" (the equations as printed): the part of Gamma_i beyond the limit, and the small
      increment a saturated agent has when its relay value is not exact, are lost
      (``clipped_mw``; sum P* ends off by e_bal = -sum clipped_mw).
    * limits "carry" (default, our reconstruction): the agent keeps every part of its increments it
      cannot take (the overshoot when it runs into its limit, then the relay residuals) as
      ``carry_mw`` and hands it on until a free agent takes it into P*. The carry travels in its
      own field of the message (:attr:`EdMsg.carry`), never in lambda_v: lambda_v,i stays the
      relay value (5.22), so that the exit rule and the free agents' consensus see marginal costs
      only. Transport: the saturated agents solve L_SS psi = c_S (psi = 0 at the free agents) by
      Jacobi in the relay sub-rounds, started afresh every iteration from psi_i = c_i / d_i (one
      sub-round is the plain hand-over c_i a_ji / d_i; the exact solution would deliver every
      carry to the free agents in one iteration), and agent j takes sum_i a_ji (psi_i - psi_j).
      Whatever the psi, the pairwise terms cancel (symmetric graph, one gamma): sum (P* + carry) is
      kept exactly, and what the last sub-round leaves is carried on. Both Jacobi iterations
      (psi and the relay) are damped from sub 2 on. The local test asks for a negligible carry, so
      that what is still in transit when the agents stop (e_bal) stays far below eps_p. A cluster
      of saturated agents with no free agent (the last free one ran into its limit) has no price:
      a unit there holding a carry that points inwards (power to take at P_min, to shed at P_max)
      that has stopped moving takes it and is free again.

    Why not the carry in lambda_v (our earlier reconstruction: advertise lambda_bar_i +
    carry_mw / (gamma d_i), one scalar)? The price relay is warm-started from the previous
    iteration, which is right for prices but wrong for a carry that has just been delivered; with
    a few sub-rounds on a cluster of three or more saturated agents the carry then comes back
    amplified (in a one-mode model the residual obeys r(k+1) ~ rho^K (r(k-1) - r(k)) with rho the
    Jacobi contraction over the cluster and K the sub-rounds: unstable for rho^K > 1/2), the
    offsets c/(gamma d) (large with a small gamma) trip the exit rule of the neighbours, and the
    stopped agents' held values injected power: on the 69-bus instances the run then ended at
    k_max with sum P* 0.2 MW off.
    """

    def __init__(
        self, name: str, unit: UnitCost, in_neighbours: Mapping[str, float], gamma: float, params: EdParams = EdParams()
    ):
        if not gamma > 0:
            raise ValueError(f"{name}: gamma must be > 0, got {gamma!r}")
        self.name, self.unit, self.gamma, self.params = name, unit, float(gamma), params
        self._carry = params.limits == "carry"
        self.set_neighbours(in_neighbours)
        self.run: int | None = None
        self.k = 0
        self.p = self.lam_v = math.nan
        self.psi = 0.0  # carry potential of the current sub-round [MW per unit link weight]
        self.sat = 0
        self.done = True
        self.converged = False
        self.clipped_mw = 0.0
        self.carry_mw = 0.0
        self.entries = 0  # times the unit ran into a limit during the run
        self.sent = 0  # broadcasts
        self.history: list[tuple[int, float, float]] | None = None  # (k, P*, lambda_v) if enabled
        self._sub = 0  # last sub-round sent in iteration k
        self._last_sub = 0  # sub-round that will be final for this agent in iteration k
        self._quiet = False  # local test held at the last completed iteration
        self._streak = 0
        self._lam_prev = math.nan  # final lambda_v,i of the previous iteration
        self._run_w = 0.0  # weight of the in-neighbours that ran the last iteration
        self._held: dict[str, EdMsg] = {}  # in-neighbours that are done (their last message)
        self._fin: dict[str, EdMsg] = {}  # final messages of iteration k, by in-neighbour
        self._vals: dict[str, dict[int, EdMsg]] = {}  # messages of iteration k by in-neighbour and sub-round
        self._count: dict[int, int] = {}  # messages of iteration k per sub-round
        self._nbr_sat = False  # an in-neighbour is saturated in iteration k
        self._ahead: dict[int, list[EdMsg]] = {}  # messages of later iterations
        self._future: list[EdMsg] = []  # messages of a later run

    # -- public API

    def start(self, run: int, p_mw: float) -> list[EdMsg]:
        """Begin run ``run`` from the measured output ``p_mw`` [MW]; returns the first message."""
        self.run, self.k = int(run), 0
        self.p = float(p_mw)
        self.clipped_mw = self.carry_mw = self.psi = 0.0
        self.entries = 0
        self.sat = _start_state(self.unit, self.p) if self.a else 0
        self.lam_v = self.unit.marginal(self.p)
        self.done = self.converged = False
        self._quiet, self._streak, self._lam_prev = False, 0, math.nan
        self._run_w = sum(self.a.values())
        self._held, self._ahead = {}, {}
        self.history = [] if self.history is not None else None
        out = self._open_iteration()
        pending, self._future = [m for m in self._future if m.run == run], [m for m in self._future if m.run > run]
        for m in pending:
            out += self.receive(m)
        return out + self._advance()

    def receive(self, msg: EdMsg) -> list[EdMsg]:
        """Take one in-neighbour message; returns what this agent sends as a consequence."""
        if self.run is None or msg.run > self.run:
            self._future.append(msg)
            return []
        if msg.run != self.run or msg.src not in self.a or self.done:
            return []
        if msg.done:
            self._held[msg.src] = msg
            if msg.k <= self.k:
                self._fin[msg.src] = msg
        elif msg.k == self.k:
            self._add(msg)
        elif msg.k > self.k:
            self._ahead.setdefault(msg.k, []).append(msg)
        return self._advance()

    def set_neighbours(self, in_neighbours: Mapping[str, float]) -> None:
        """The in-neighbours a_ij of the next run (between runs only: e.g. without one that left)."""
        self.a = {j: float(w) for j, w in in_neighbours.items() if w > 0}
        d = sum(self.a.values())
        # a relay sub-round has settled when its change moves Gamma_i (and, limits "carry", the carry
        # handed over) well below the stopping tolerance
        eps = self.params.eps_p * (_CARRY_QUIET if self._carry else 1.0)
        self._settled = _RELAY_SETTLED * min(eps / (self.gamma * d) if d else math.inf, self.params.eps_lam)
        self._settled_psi = _RELAY_SETTLED * eps / d if d else math.inf

    @property
    def progress(self) -> tuple:
        """(run, k, sub-round, done): changes whenever the agent moves on."""
        return (self.run, self.k, self._sub, self.done)

    @property
    def neighbours_done(self) -> bool:
        """Every in-neighbour has stopped (none of them needs this agent's messages any more)."""
        return set(self._held) >= set(self.a)

    def result(self) -> EdResult:
        return EdResult(
            self.run if self.run is not None else -1,
            self.k,
            self.p,
            self.lam_v,
            self.sat,
            self.done,
            self.converged,
            self.clipped_mw,
            self.carry_mw,
        )

    # -- internals

    def _msg(self, sub: int, last: bool) -> EdMsg:
        self.sent += 1
        return EdMsg(self.name, self.run, self.k, sub, self.lam_v, last, self.sat, self._quiet, self.done, self.psi)

    def _add(self, m: EdMsg) -> None:
        if m.sub == 0 and m.sat:
            self._nbr_sat = True
        vals = self._vals.setdefault(m.src, {})
        if m.sub in vals:  # a duplicate delivery
            return
        vals[m.sub] = m
        self._count[m.sub] = self._count.get(m.sub, 0) + 1
        if m.last:
            self._fin[m.src] = m

    def _open_iteration(self) -> list[EdMsg]:
        if self.history is not None:
            self.history.append((self.k, self.p, self.lam_v))
        self._sub = 0
        relay = bool(self.sat) and self.params.relay_rounds > 0 and not self.done
        self._last_sub = 1 if relay else 0
        self._fin = {j: h for j, h in self._held.items() if h.k <= self.k}
        # sub 0 of the carry transport: the plain hand-over c_i / d_i over the in-neighbours that ran
        # the last iteration (those known to have stopped by now depend on the delays)
        d = self._run_w
        self.psi = self.carry_mw / d if self.sat and self.carry_mw and d else 0.0
        out = [self._msg(0, not relay)]
        self._vals, self._count, self._nbr_sat = {}, {}, False
        for m in self._ahead.pop(self.k, ()):
            self._add(m)
        return out

    def _message(self, j: str, sub: int) -> EdMsg | None:
        """In-neighbour j's message for (k, sub): that of the sub-round, its final one if it sends no
        sub-round that far, or its last one once done."""
        f = self._fin.get(j)
        if f is not None and (f.sub <= sub or f.done):
            return f
        v = self._vals.get(j)
        return v.get(sub) if v else None

    def _advance(self) -> list[EdMsg]:
        out: list[EdMsg] = []
        while not self.done:
            if self._sub < self._last_sub:  # saturated: the next relay sub-round
                s = self._sub
                n, need = self._count.get(s, 0), len(self.a)
                if n + len(self._fin) < need or n + sum(1 for m in self._fin.values() if m.sub < s or m.done) < need:
                    return out
                ms = [(a, self._message(j, s)) for j, a in self.a.items()]
                ms = [(a, m) for a, m in ms if not m.done]  # stopped in-neighbours take no part
                if s == 0 and self.params.relay_rounds > 1 and self._nbr_sat:
                    self._last_sub = self.params.relay_rounds
                self._sub = s + 1
                v = relay_value([(a, m.lam_v) for a, m in ms]) if ms else self.lam_v
                psi = self.psi
                if self._carry and ms:
                    # Jacobi on L_SS psi = c_S (the free agents send psi = 0); both it and the relay are
                    # damped from sub 2 on: their plain Jacobi steps have negative modes on clusters
                    # of saturated agents, which never die out on a cluster with no free agent left
                    psi = (self.carry_mw + sum(a * m.carry for a, m in ms)) / sum(a for a, _ in ms)
                    if s > 0:
                        psi = 0.5 * (psi + self.psi)
                        if self._last_sub > 1:
                            v = 0.5 * (v + self.lam_v)
                # settled (its effect on the increment and the carry below tolerance): end the relay early
                if s > 0 and abs(v - self.lam_v) <= self._settled and abs(psi - self.psi) <= self._settled_psi:
                    self._last_sub = self._sub
                self.lam_v, self.psi = v, psi
                out.append(self._msg(self._sub, self._sub == self._last_sub))
                continue
            if len(self._fin) < len(self.a):
                return out
            out += self._iterate(self._fin)
        return out

    def _iterate(self, finals: dict[str, EdMsg]) -> list[EdMsg]:
        u, prm, k = self.unit, self.params, self.k
        # in-neighbour order, not arrival order: the same sums to the last bit whatever the delays
        finals = {j: finals[j] for j in self.a}
        # only the in-neighbours still running take part: a stopped one takes nothing any more
        run = {j: m for j, m in finals.items() if not m.done}
        self._run_w = sum(self.a[j] for j in run)
        vals = [(self.a[j], m.lam_v) for j, m in run.items()]
        gam = ed_increment(self.lam_v, vals, self.gamma)
        lam_bar = relay_value(vals) if vals else self.lam_v
        spread = max((abs(m.lam_v - self.lam_v) for m in run.values()), default=0.0)
        moved = abs(self.lam_v - self._lam_prev) if k else 0.0
        self._lam_prev = self.lam_v
        take = 0.0  # carry handed to this agent, net of what it hands on
        if self._carry:
            # sum_j a_ij (psi_j - psi_i) over the running in-neighbours, plus the hand-over of those
            # that stopped at this iteration (their last psi); minus nothing to those (left out)
            take = sum(self.a[j] * m.carry for j, m in finals.items() if m.k == k) - self.psi * self._run_w
        stay = bool(self.sat) and stays_saturated(self.sat, lam_bar, u)
        tiny = _CARRY_QUIET * prm.eps_p
        settled = abs(take) < tiny  # no carry moves through this agent any more
        cut_off = all(m.sat for m in run.values())  # no free in-neighbour left to take its carry
        if stay and self._carry and cut_off and settled and (gam + take + self.carry_mw) * self.sat < -prm.eps_p:
            # a carry that points inwards and that no free agent can take (all units of the cluster at
            # a limit, their relay values then no price at all): the unit takes it and is free again
            stay = False
        if stay:  # at its limit: Gamma_i ~ 0 by (5.22); "carry" keeps the rest, "clip" loses it
            if self._carry:
                self.carry_mw += gam + take
            else:
                self.clipped_mw += gam
        else:  # free, or leaving its limit by the exit rule: it takes its increment (5.25)
            p = self.p + gam + take + self.carry_mw
            side = 1 if p > u.p_max else (-1 if p < u.p_min else 0)
            released, self.carry_mw, self.sat = self.sat, 0.0, 0
            if side:
                lim = u.p_max if side > 0 else u.p_min
                if self._carry:
                    self.carry_mw = p - lim
                else:
                    self.clipped_mw += p - lim
                # a unit just released stays free (at its limit) for one iteration whatever the sign of
                # its step, so that it advertises its own marginal cost: re-entering at once on a residual
                # pointing outwards, it would relay for ever a value that should release it
                if side != released:
                    self.sat = side
                    self.entries += 1
                p = lim
            self.p = p
        test = abs(gam) < prm.eps_p and spread < prm.eps_lam and moved < prm.eps_lam
        if self._carry:
            # the carry negligible, or (at a limit) held where nothing can take it and moving nowhere
            held = abs(self.carry_mw) < tiny
            test = test and ((held or (cut_off and settled)) if stay else (held and settled))
        self._streak = self._streak + 1 if test and all(m.quiet or m.done for m in finals.values()) else 0
        self._quiet = test
        self.k += 1
        alone = bool(self.a) and not run  # every in-neighbour has stopped: nothing left to exchange
        if self._streak >= prm.m_quiet or self.k >= prm.k_max or alone:
            self.done = True
            self.converged = self._streak >= prm.m_quiet or (alone and self.k < prm.k_max)
        # the next value: own marginal cost, or (saturated) the relay of this iteration's values, which
        # is the provisional sub-0 value of the relay sub-rounds (and the whole value if relay_rounds = 0,
        # the lagged variant kept for ablation)
        self.lam_v = lam_bar if self.sat else u.marginal(self.p)
        return self._open_iteration()


class IcostPeriodicAgent:
    """Agent i of the non-triggered proposed ED ("icost"): (5.23) sampled every T_s.

    Every period it uses the newest value received from each in-neighbour (zero-order hold,
    initialised to 0 until the first message: the default output of a transport delay; the offline
    driver can pre-load the holds with the senders' initial values instead) and its own current
    value, so delayed and undelayed values mix and sum P* drifts (the thesis's "icost" rows of
    Table 5.3):

        P*_i(k+1) = clip(P*_i(k) + gamma_c T_s sum_j a_ij (lambda_v,j(held) - lambda_v,i(k)))

    with gamma_c in MW/s per $/MWh. Saturation: the relay value (5.22) of the held values and the
    exit rule of :class:`IcostAgent`. ``step`` returns the message of the period.
    """

    def __init__(self, name: str, unit: UnitCost, in_neighbours: Mapping[str, float], gamma_c: float, period_s: float):
        self.name, self.unit = name, unit
        self.a = {j: float(w) for j, w in in_neighbours.items() if w > 0}
        self.gamma = float(gamma_c) * float(period_s)  # per period
        self.period_s = float(period_s)
        self.run = -1
        self.p = self.lam_v = math.nan
        self.sat = 0
        self.clipped_mw = 0.0
        self.sent = 0
        self.held: dict[str, float] = {}
        self._held_k: dict[str, int] = {}

    def start(self, run: int, p_mw: float) -> None:
        """P*_i(0) = ``p_mw`` [MW] as :meth:`IcostAgent.start`: outside the limits, the first step
        clips it (and ``clipped_mw`` counts what is lost)."""
        self.run = int(run)
        self.p = float(p_mw)
        self.sat = _start_state(self.unit, self.p) if self.a else 0
        self.lam_v = self.unit.marginal(self.p)
        self.clipped_mw = 0.0
        self.held = {j: 0.0 for j in self.a}
        self._held_k = {j: -1 for j in self.a}

    def receive(self, msg: EdMsg) -> None:
        if msg.run == self.run and msg.src in self.a and msg.k >= self._held_k[msg.src]:
            self.held[msg.src], self._held_k[msg.src] = msg.lam_v, msg.k

    def step(self, k: int) -> EdMsg:
        u = self.unit
        vals = [(a, self.held[j]) for j, a in self.a.items()]
        if self.sat:
            self.lam_v = relay_value(vals)
            if not stays_saturated(self.sat, self.lam_v, u):
                self.sat = 0
        else:
            self.lam_v = u.marginal(self.p)
            p = self.p + ed_increment(self.lam_v, vals, self.gamma)
            if p > u.p_max:
                self.clipped_mw += p - u.p_max
                p, self.sat = u.p_max, 1
            elif p < u.p_min:
                self.clipped_mw += p - u.p_min
                p, self.sat = u.p_min, -1
            self.p = p
        self.sent += 1
        return EdMsg(self.name, self.run, k, 0, self.lam_v, True, self.sat)


# -- Reference algorithm (S. Yang, S. Tan, J.-X. Xu, IEEE Trans. Power Syst. 28(4), 2013)


def ref_lambda(lam_own: float, lam_in: Sequence[float], eps: float, y_own: float) -> float:
    """lambda_i[k+1] = sum_j d_ij lambda_j[k] + eps y_i[k], with the row-stochastic uniform weights
    d_ij = 1/(1 + |N_i^in|) over i and its in-neighbours; eps is the learning gain."""
    return (lam_own + sum(lam_in)) / (1 + len(lam_in)) + eps * y_own


def ref_mismatch(y_own_share: float, y_in: Iterable[float], dp_mw: float) -> float:
    """y_i[k+1] = sum_j p_ij y_j[k] - (P_i[k+1] - P_i[k]) [MW]: ``y_own_share`` = p_ii y_i[k],
    ``y_in`` the shares p_ij y_j[k] received."""
    return y_own_share + sum(y_in) - dp_mw


@dataclass
class _RefState:
    p: float = math.nan
    lam: float = math.nan
    y: float = 0.0


def _ref_start(unit: UnitCost, p_demand_mw: float) -> _RefState:
    """Yang et al.'s initial state for the local demand P_D,i [MW]: P_i[0] = P_D,i within the
    limits, lambda_i[0] = its marginal cost, y_i[0] = P_D,i - P_i[0]."""
    p = unit.clip(float(p_demand_mw))
    return _RefState(p, unit.marginal(p), float(p_demand_mw) - p)


class RefAgent:
    """Agent i of the reference algorithm, triggered ("T. ref."): the (lambda, y) iteration of Yang et
    al. (2013) with the wait-for-all-in-neighbours rule of :class:`IcostAgent`.

    ``start(r, p_mw)``: the initialisation of Yang et al. with the local demand P_D,i = the measured
    P_i (the demand is the present generation, our reading for the thesis setting): P_i[0] = P_i
    clipped to the limits, lambda_i[0] = its marginal cost, y_i[0] = P_D,i - P_i[0] (0 unless the
    measured P_i is outside the limits), so that sum y + sum P = sum_i P_D,i is kept. Iteration k
    (all iteration-k messages in):

        lambda_i[k+1] = ref_lambda(...);  P_i[k+1] = P_i(lambda_i[k+1]) (clip of the inverse
        marginal cost);  y_i[k+1] = ref_mismatch(...)

    Stop: the local test |P_i[k+1] - P_i[k]| < eps_p, |y_i| < eps_p and max_j |lambda_j - lambda_i|
    < eps_lam gives the quiet level q_i = 0 if it fails, else 1 + min_j q_j of the running
    in-neighbours (their levels of the iteration before); the agent stops once q_i >= m_quiet +
    ``hops``, ``hops`` a bound on the hops between any two agents (the graph's diameter), or when
    every in-neighbour has stopped. So it stops only when every agent's test has held for about
    m_quiet iterations: the mismatch y left in a part of the graph where no unit can take it (a
    tail of units at their limits) must reach a free unit first, and a local rule (own test and
    quiet in-neighbours, as :class:`IcostAgent`) stopped the free units before it had.

    The stop keeps sum y + sum P (our reconstruction: Yang et al. run a fixed number of
    iterations). An agent j that stops at iteration K_j holds its y_j whole (the share in its last
    message is not used) and takes into it the shares its in-neighbours sent it for iteration K_j;
    from iteration K_j + 1 on, an agent that has heard j stop (the graph is symmetric) splits its
    y among its running out-neighbours only, p = 1/(1 + their number). The rule depends on the
    iteration indices only, not on when the messages arrive. Before, the agents that ran on after
    a cluster had stopped handed shares into it every iteration, and a run could end 200 eps_p
    MW off; now |e_bal| = |the sum of the y the stopped agents hold| < n eps_p. On a directed
    graph an agent does not hear every out-neighbour, and what it sends one that has stopped is
    still lost."""

    def __init__(
        self,
        name: str,
        unit: UnitCost,
        in_neighbours: Iterable[str],
        out_neighbours: Iterable[str],
        eps: float,
        params: EdParams = EdParams(),
        hops: int = 1,
    ):
        if not eps > 0:
            raise ValueError(f"{name}: the learning gain epsilon must be > 0, got {eps!r}")
        self.name, self.unit, self.eps, self.params = name, unit, float(eps), params
        self.hops = int(hops)
        self.nbrs = tuple(in_neighbours)
        self.outs = frozenset(out_neighbours)
        self.share = 1.0 / (1 + len(self.outs))  # p_ji for every running out-neighbour j, and p_ii
        self.s = _RefState()
        self.run: int | None = None
        self.k = 0
        self.done, self.converged = True, False
        self.sent = 0
        self.history: list[tuple[int, float, float]] | None = None
        self._quiet = 0  # quiet level after the last iteration
        self._inbox: dict[int, dict[str, RefMsg]] = {}
        self._held: dict[str, RefMsg] = {}
        self._taken: set[str] = set()  # once stopped: the in-neighbours whose last share it took
        self._future: list[RefMsg] = []

    @property
    def p(self) -> float:
        return self.s.p

    @property
    def lam_v(self) -> float:
        return self.s.lam

    def start(self, run: int, p_mw: float) -> list[RefMsg]:
        self.run, self.k = int(run), 0
        self.s = _ref_start(self.unit, p_mw)
        self.share = 1.0 / (1 + len(self.outs))
        self.done = self.converged = False
        self._quiet = 0
        self._inbox, self._held, self._taken = {}, {}, set()
        self.history = [] if self.history is not None else None
        out = [self._msg()]
        pending, self._future = [m for m in self._future if m.run == run], [m for m in self._future if m.run > run]
        for m in pending:
            out += self.receive(m)
        return out

    def receive(self, msg: RefMsg) -> list[RefMsg]:
        if self.run is None or msg.run > self.run:
            self._future.append(msg)
            return []
        if msg.run != self.run or msg.src not in self.nbrs:
            return []
        if self.done:
            self._take(msg)
            return []
        if msg.done:
            self._held[msg.src] = msg
        elif msg.k >= self.k:
            self._inbox.setdefault(msg.k, {})[msg.src] = msg
        out: list[RefMsg] = []
        while not self.done:
            got = self._inbox.get(self.k, {})
            ms = {}
            for j in self.nbrs:
                h = self._held.get(j)
                m = h if h is not None and h.k <= self.k else got.get(j)
                if m is None:
                    return out
                ms[j] = m
            out.append(self._iterate(ms))
        return out

    def result(self) -> EdResult:
        return EdResult(
            self.run if self.run is not None else -1,
            self.k,
            self.s.p,
            self.s.lam,
            _limit_state(self.unit, self.s.p),
            self.done,
            self.converged,
            0.0,
            0.0,
        )

    def _msg(self) -> RefMsg:
        if self.history is not None:
            self.history.append((self.k, self.s.p, self.s.lam))
        self.sent += 1
        return RefMsg(self.name, self.run, self.k, self.s.lam, self.share * self.s.y, self._quiet, self.done)

    def _take(self, msg: RefMsg) -> None:
        """Stopped at iteration k: take the share an in-neighbour sent for k (once; a later one, or
        one from a stopped sender, is not meant for it)."""
        if msg.k == self.k and not msg.done and msg.src not in self._taken:
            self._taken.add(msg.src)
            self.s = _RefState(self.s.p, self.s.lam, self.s.y + msg.y_share)

    def _iterate(self, ms: dict[str, RefMsg]) -> RefMsg:
        s, prm = self.s, self.params
        lams = [m.lam for m in ms.values()]
        lam = ref_lambda(s.lam, lams, self.eps, s.y)
        p = self.unit.power_at(lam)
        # a done neighbour's mismatch share is not used: it keeps its y whole
        y = ref_mismatch(self.share * s.y, [0.0 if m.done else m.y_share for m in ms.values()], p - s.p)
        running = [m for m in ms.values() if not m.done]
        spread = max((abs(m.lam - s.lam) for m in running), default=0.0)
        test = abs(p - s.p) < prm.eps_p and abs(y) < prm.eps_p and spread < prm.eps_lam
        self._quiet = 1 + min((m.quiet for m in running), default=prm.m_quiet + self.hops) if test else 0
        self.s = _RefState(p, lam, y)
        self._inbox.pop(self.k, None)
        self.k += 1
        stop = self._quiet >= prm.m_quiet + self.hops or (bool(self.nbrs) and not running)
        if stop or self.k >= prm.k_max:
            self.done, self.converged = True, stop
            for m in self._inbox.get(self.k, {}).values():  # shares for k that came in early
                self._take(m)
        else:  # split y among the out-neighbours still running: those not stopped before iteration k
            gone = sum(1 for j in self.outs if j in self._held and self._held[j].k < self.k)
            self.share = 1.0 / (1 + len(self.outs) - gone)
        return self._msg()


class RefPeriodicAgent:
    """Agent i of the non-triggered reference algorithm ("ref."): the (lambda, y) iteration every
    T_s with the newest received lambda_j (zero-order hold, 0 until the first message) and the
    mismatch shares received since the previous period (each share used once, so sum y is only
    lost to messages in flight)."""

    def __init__(self, name: str, unit: UnitCost, in_neighbours: Iterable[str], out_degree: int, eps: float):
        self.name, self.unit, self.eps = name, unit, float(eps)
        self.nbrs = tuple(in_neighbours)
        self.share = 1.0 / (1 + int(out_degree))
        self.s = _RefState()
        self.run = -1
        self.sent = 0
        self.held: dict[str, float] = {}
        self._held_k: dict[str, int] = {}
        self._y_in = 0.0

    @property
    def p(self) -> float:
        return self.s.p

    @property
    def lam_v(self) -> float:
        return self.s.lam

    def start(self, run: int, p_mw: float) -> None:
        """The initialisation of :meth:`RefAgent.start`."""
        self.run = int(run)
        self.s = _ref_start(self.unit, p_mw)
        self.held = {j: 0.0 for j in self.nbrs}
        self._held_k = {j: -1 for j in self.nbrs}
        self._y_in = 0.0

    def receive(self, msg: RefMsg) -> None:
        if msg.run == self.run and msg.src in self.held:
            self._y_in += msg.y_share
            if msg.k >= self._held_k[msg.src]:
                self.held[msg.src], self._held_k[msg.src] = msg.lam, msg.k

    def step(self, k: int) -> RefMsg:
        """Send lambda_i[k], y-share of y_i[k]; then update to k + 1."""
        s = self.s
        out = RefMsg(self.name, self.run, k, s.lam, self.share * s.y)
        lam = ref_lambda(s.lam, list(self.held.values()), self.eps, s.y)
        p = self.unit.power_at(lam)
        y = ref_mismatch(self.share * s.y, (self._y_in,), p - s.p)
        self._y_in = 0.0
        self.s = _RefState(p, lam, y)
        self.sent += 1
        return out


__all__ = [
    "LIMITS",
    "Costs",
    "Dispatch",
    "EdMsg",
    "EdParams",
    "EdResult",
    "GammaBounds",
    "IcostAgent",
    "IcostPeriodicAgent",
    "RefAgent",
    "RefMsg",
    "RefPeriodicAgent",
    "UnitCost",
    "active_set_iterations",
    "auto_gamma",
    "balance_tolerance",
    "balanced_start",
    "centralised",
    "check_balance",
    "diameter",
    "ed_increment",
    "gamma_bounds",
    "is_kkt",
    "iteration_eigs",
    "iteration_matrix",
    "lyapunov_dw",
    "lyapunov_w",
    "qp",
    "ref_lambda",
    "ref_mismatch",
    "relay_value",
    "stays_saturated",
]
