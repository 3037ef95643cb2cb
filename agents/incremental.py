"""Decentralised incremental secondary control (thesis Section 2.8, eqs. (2.80)-(2.100)).

The secondary layer acts only on deviations from the tertiary set points x^ref,T_i (the economic
dispatch of Chapter 5), like an AGC. All quantities are pu on the case bases (omega, |v|, P, Q),
time in s; the dispatch set point arrives in MW and the cost data are in MW and $/h. For
x in {omega, P, v, Q}, Delta x_i = x_i - x^ref,T_i is the measured deviation and Delta x^ref_i the
state (the increment of the set point). The laws, each with its own graph A^x and pinning g^x:

    dDw^ref_i/dt = c_w [ sum_j a^w_ij (Dw^ref_j - Dw^ref_i) - g^w_i Dw^ref_i ]                      (2.80)
    dDP^ref_i/dt = c_P [ sum_j a^P_ij ((Dw_j - Dw_i)/m_Pi + k_j DP_j - k_i DP_i) - g^P_i DP_i
                         - g^w_i Dw_i ]                                         (2.81), as printed
    dDv^ref_i/dt = c_v [ sum_j a^v_ij (Dv_j - Dv_i) - g^v_i Dv_i ]                                  (2.82)
    dDQ^ref_i/dt = c_Q [ sum_j a^Q_ij (DQ_j - DQ_i) - g^Q_i DQ_i ]                                  (2.83)

The thesis writes them with unit gains; c_x (default 1 /s) are ours, since it says the secondary
was slowed down for delay robustness without a value.

Units of (2.81), our reconstruction. As printed, the bracket adds a power, (Dw_j - Dw_i)/m_Pi, to
frequencies, k_j DP_j - k_i DP_i with k_i = m_Pi, and the pinning -g^w_i Dw_i is a frequency too.
Read literally in pu, the frequency is restored with the time constant sum_i (1/m_Pi) / c_P: 80 s on
the 4-DG system (m_P = 0.05 pu) and about two hours on the 69-bus one (m_P = 9.5e-4 pu), and the
deviations are shared at the rate c_P m_P: no result of Chapter 5 (frequency "recovered after each
disturbance", consensus "in a few seconds", Section 5.3.3) could come out of it. We read the 1/m_Pi
as converting the whole bracket into power:

    dDP^ref_i/dt = (c_P / m_Pi) [ sum_j a^P_ij ((Dw_j - Dw_i) + k_j DP_j - k_i DP_i) - g^w_i Dw_i ]   (2.81)

Multiplied by m_Pi this is, on the increments, the law (2.68) of Section 2.7 (d omega*_i/dt =
m_Pi dDP^ref_i/dt, with the same pinning and the same k_i = m_Pi sharing term), so the incremental
secondary settles like the consensus secondary: the frequency with the time constant
m_Pk sum_i (1/m_Pi) / c_P (N / c_P for equal droops: 4 s and 7 s on the two systems), whatever
the droop's magnitude. The steady state is the thesis's: Dw = 0, k_i DP_i equal.

Pinning: one leader k with g^w_k = g^v_k = 1 (2.91) and no power pinning, g^P = g^Q = 0 (2.92).
Reactive power, our reading of Section 5.3.3 ("the reactive power sharing is set equal to all
converters except DG1", the leader; a "voltage leader" has a_kj = 0 in Section 2.6): the leader
holds its DQ^ref_k and the followers leave it out of their sums of (2.83). With the leader in A^Q
as (2.99) prints it ("all"), E*_k carries two conditions, |v_k| = v^ref and DQ_k equal to its
neighbours', that the plant does not meet together: Dv^ref_k and n_Qk DQ^ref_k then run apart
without end (0.10 and -0.10 pu after 40 s on ed_4dg_hour), the followers' voltages with them.
The primary receives x^ref,T_i + Dx^ref_i (thesis footnote 8) in the set-point droop form (2.65);
for the plant's omega* / E* interface:

    omega*_i = omega^ref,T + Dw^ref_i + m_Pi (P^ref,T_i + DP^ref_i)
    E*_i     = v^ref,T     + Dv^ref_i + n_Qi (Q^ref,T_i + DQ^ref_i)

Every law is the pinned first-order consensus of Section 2.7.1, so the right-hand sides are
computed by :func:`gridswarm.agents.secondary.consensus_rates` (its frequency channel for
(2.80)-(2.83); for (2.81) with omega := Dw and m_P P := k DP, divided by m_Pi).

Cost-based sharing (2.93)-(2.96): k_i is replaced by k^cost_i = k_i dc_i / dc_ref with dc_i = 2 c_a
P_i + c_b when DP_i > 0 and 1/(2 c_a P_i + c_b) when DP_i < 0 (2.96), P_i the measured power in MW.
Eq. (2.94) is garbled in the thesis (a free index j); our reconstruction normalises by one
common reference, dc_ref = lambda* (or 1/lambda* on the lower branch), the consensus price of the
last dispatch, which every agent knows: expensive units then rise least and fall most, as the text
asks, and k^cost_i = k_i at the dispatch point, so the branch switch at DP_i = 0 is smooth.

Limits and hand-over: P^ref,T_i + DP^ref_i is clamped to [P_min, P_max] (anti-windup). A clamped
agent advertises the weighted mean of its neighbours' k DP instead of its own (the feed-forward
of (5.22), our choice for the secondary; "exclude" drops it from its neighbours' sums instead), and
leaves the limit when its own rate (2.81) points inward. A saturated leader passes the role to
"the next DG that is not saturated": the next agent in the case order, cyclically, not known to be
saturated (our reading); the token (leader, epoch) floods through the broadcasts.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

from gridswarm.agents.dispatch import UnitCost
from gridswarm.agents.graph import pinned_laplacian
from gridswarm.agents.secondary import LocalMeas, NeighbourValue, Reading, SecondaryParams, consensus_rates

_T_EPS = 1e-9  # [s]
SHARING = ("cost", "droop")
ON_DISPATCH = ("reset", "bumpless")
SATURATED = ("relay", "exclude")
Q_SHARING = ("followers", "all")


@dataclass(frozen=True)
class IncrementalParams:
    """Gains, references and options of the incremental secondary (defaults: Section 2.8.3)."""

    c_w: float = 1.0  # gain of (2.80) [1/s]
    c_p: float = 1.0  # gain of (2.81) [1/s]
    c_v: float = 1.0  # gain of (2.82) [1/s]
    c_q: float = 1.0  # gain of (2.83) [1/s]
    omega_ref: float = 1.0  # omega^ref,T: nominal frequency [pu]
    v_ref: float = 1.0  # v^ref,T: nominal voltage [pu]
    sharing: str = "cost"  # "cost": k^cost of (2.94)-(2.96); "droop": k_i = m_Pi ("Default SecC")
    deadband_pu: float = 1e-4  # |DP_i| below this keeps the previous branch of (2.96) [pu]
    on_dispatch: str = "reset"  # at a new P^ref,T: "reset" DP^ref := 0, or "bumpless"
    saturated: str = "relay"  # a clamped agent relays its neighbours' k DP, or is "exclude"d
    q_sharing: str = "followers"  # (2.83) among the followers only (Section 5.3.3), or "all" of A^Q
    s_base_mw: float = 100.0  # power base [MW] to convert the dispatch (MW) to pu
    t_on: float = 0.0  # switched on at [s]; passive before

    def __post_init__(self):
        for key, allowed in (
            ("sharing", SHARING),
            ("on_dispatch", ON_DISPATCH),
            ("saturated", SATURATED),
            ("q_sharing", Q_SHARING),
        ):
            if getattr(self, key) not in allowed:
                raise ValueError(f"{key} must be one of {', '.join(allowed)}, got {getattr(self, key)!r}")
        if not self.s_base_mw > 0:
            raise ValueError(f"s_base_mw must be > 0, got {self.s_base_mw!r}")


class IncReport(Protocol):
    """What agent j told its out-neighbours (the fields of :class:`IncBroadcast` plus ``src``)."""

    src: str
    seq: int
    dw_ref: float
    dw: float
    k_dp: float
    dv: float
    dq: float
    sat: int
    leader: str
    epoch: int
    active: bool


class IncBroadcast(NamedTuple):
    """Agent i's message for period ``seq`` (sent at ``t`` [s]); all values pu.

    * ``dw_ref``: Dw^ref_i (for (2.80)); ``dw``: Dw_i = omega_i - omega^ref,T;
    * ``k_dp``: k_i DP_i (k^cost_i with cost-based sharing), or the relay value while clamped;
    * ``dv``: Dv_i = |v_i| - v^ref,T; ``dq``: DQ_i = Q_i - Q^ref,T_i;
    * ``dc``: dc_i of (2.96) (information, NaN without cost data);
    * ``sat``: 0, or +1 / -1 when P^ref,T_i + DP^ref_i is clamped at P_max / P_min;
    * ``leader``, ``epoch``: the leader token as this agent knows it (highest epoch wins);
    * ``active``: False once its converter is out of service (receivers drop it).
    """

    seq: int
    t: float
    dw_ref: float
    dw: float
    k_dp: float
    dv: float
    dq: float
    dc: float
    sat: int
    leader: str
    epoch: int
    active: bool = True


class Output(NamedTuple):
    """One step's result: the set points for [t_k, t_{k+1}) [pu] and the message, if any."""

    omega_star: float
    e_star: float
    broadcast: IncBroadcast | None


def frequency_modes(A_w, leader: int) -> np.ndarray:
    """Eigenvalues of L^w + G^w (2.88) with the single leader of (2.91), sorted by real part: the
    consensus (2.80) converges iff all have a positive real part (2.90) (Table 2.4)."""
    g = np.zeros(len(A_w))
    g[leader] = 1.0
    lam = np.linalg.eigvals(pinned_laplacian(A_w, g))
    return lam[np.argsort(lam.real)]


def dc_measure(unit: UnitCost, p_mw: float, branch: int) -> float:
    """dc_i of (2.96): the marginal cost (2.95) on the upper branch, its inverse on the lower."""
    mc = unit.marginal(p_mw)
    return mc if branch >= 0 else 1.0 / mc


def _pinned(x_own: float, x_nbrs: dict, a: Mapping[str, float], g: float, p: SecondaryParams) -> float:
    """c [ sum_j a_ij (x_j - x_i) - g x_i ]: consensus_rates' frequency channel with omega := x,
    omega_ref = 0 and no power term (c = p.c_f)."""
    own = LocalMeas(x_own, 0.0, 0.0, 0.0, 0.0, 0.0)
    nb = {j: NeighbourValue(x, 0.0, 0.0, 0.0) for j, x in x_nbrs.items()}
    return consensus_rates(own, nb, a, g, p)[0]


class IncrementalAgent:
    """Agent i of the incremental secondary, one ``step`` per control period T_s (forward Euler),
    with the interface of :class:`gridswarm.agents.secondary.SecondaryAgent`.

    * Construction: the case's agent order (for the leader hand-over), the in-neighbour weights of
      A^w, A^P, A^v, A^Q (name -> a_ij), the initial leader, the unit's cost and limits (None: no
      cost-based sharing and no limits) and :class:`IncrementalParams`.
    * ``set_dispatch(p_mw, lam)``: a new tertiary set point P^ref,T_i [MW] and the dispatch price
      lambda* [$/MWh] (the agent's converged lambda_v); applied at the next ``step``: "reset" sets
      DP^ref_i := 0, "bumpless" DP^ref_i -= (new - old) so that the primary set point is continuous.
    * ``step(reading, reports)``: ``reading`` has the fields of secondary's ``Reading``; ``reports``
      those of :class:`IncBroadcast` plus ``src``. Before activation (t < t_on) the agent is
      passive and returns the set points in force; at activation it takes P^ref,T_i (unless a
      dispatch came first) and Q^ref,T_i from the measurement and starts bumpless (the offsets of
      the set points in force go into DP^ref_i and DQ^ref_i).
    * Receive buffer: zero-order hold of the newest report per in-neighbour; neighbours without a
      report, inactive ones and (option "exclude") clamped ones are left out of the sums.
    """

    def __init__(
        self,
        name: str,
        order: Sequence[str],
        a_w: Mapping[str, float],
        a_p: Mapping[str, float],
        a_v: Mapping[str, float],
        a_q: Mapping[str, float],
        leader: str,
        unit: UnitCost | None,
        params: IncrementalParams,
        period_s: float,
    ):
        if leader not in order or name not in order:
            raise ValueError(f"{name!r} and the leader {leader!r} must be among the agents {', '.join(order)}")
        self.name, self.order, self.unit, self.params = name, tuple(order), unit, params
        self.period_s = float(period_s)
        self.a_w, self.a_p, self.a_v, self.a_q = (
            {j: float(w) for j, w in a.items() if w > 0} for a in (a_w, a_p, a_v, a_q)
        )
        self.leader, self.epoch = leader, 0
        self._pw = SecondaryParams(c_f=params.c_w, omega_ref=0.0)
        self._pp = SecondaryParams(c_f=params.c_p, omega_ref=0.0)
        self._pv = SecondaryParams(c_f=params.c_v, omega_ref=0.0)
        self._pq = SecondaryParams(c_f=params.c_q, omega_ref=0.0)
        sb = params.s_base_mw
        self.p_min = unit.p_min / sb if unit is not None else -math.inf  # [pu]
        self.p_max = unit.p_max / sb if unit is not None else math.inf
        self.held: dict[str, IncReport] = {}
        self.p_ref_t: float | None = None  # P^ref,T_i [pu]
        self.q_ref_t = 0.0  # Q^ref,T_i [pu]
        self.lam: float | None = None  # lambda* of the last dispatch [$/MWh]
        self.dw_ref = self.dp_ref = self.dv_ref = self.dq_ref = 0.0
        self.branch = 1
        self.k = math.nan  # the sharing coefficient in use (k_i or k^cost_i)
        self.sat = 0
        self.active = False
        self.tripped = False
        self.sent = self.received = self.ignored = 0
        self.handovers = 0
        self._pending: tuple[float, float | None] | None = None
        self._nbrs = set(self.a_w) | set(self.a_p) | set(self.a_v) | set(self.a_q)
        self.a = {j: 1.0 for j in sorted(self._nbrs)}  # every agent it listens to, for liveness
        self.dropped: set[str] = set()

    # -- tertiary input

    def set_dispatch(self, p_mw: float, lam: float | None = None) -> None:
        """New tertiary set point P^ref,T_i [MW] (and lambda* [$/MWh]); applied at the next step."""
        self._pending = (float(p_mw) / self.params.s_base_mw, None if lam is None else float(lam))

    def _apply_dispatch(self) -> None:
        p_new, lam = self._pending
        self._pending = None
        if lam is not None:
            self.lam = lam
        if self.active and self.p_ref_t is not None:
            if self.params.on_dispatch == "reset":
                self.dp_ref = 0.0
            else:
                self.dp_ref -= p_new - self.p_ref_t
        self.p_ref_t = p_new
        self.dp_ref = min(max(self.dp_ref, self.p_min - p_new), self.p_max - p_new)

    # -- messages

    @property
    def is_leader(self) -> bool:
        return self.leader == self.name

    def receive(self, reports: Iterable[IncReport]) -> None:
        for m in reports:
            held = self.held.get(m.src)
            if m.src not in self._nbrs or (held is not None and m.seq < held.seq):
                self.ignored += 1
                continue
            self.held[m.src] = m
            self.received += 1
            if m.epoch > self.epoch:
                self.leader, self.epoch = m.leader, m.epoch

    def drop_neighbour(self, name: str) -> None:
        """j left the run: it leaves every sum (its held report is kept for a return)."""
        self.dropped.add(name)

    def restore_neighbour(self, name: str) -> None:
        self.dropped.discard(name)

    # -- the law

    def _k(self, p_pu: float, dp: float, m_p: float) -> tuple[float, float]:
        """(k_i in use, dc_i): (2.94)-(2.96) with our normalisation dc_ref = lambda* (see the module)."""
        u = self.unit
        if u is None:
            return m_p, math.nan
        if abs(dp) >= self.params.deadband_pu:
            self.branch = 1 if dp > 0 else -1
        dc = dc_measure(u, p_pu * self.params.s_base_mw, self.branch)
        if self.params.sharing == "droop" or self.lam is None:  # no dispatch price yet: droop sharing
            return m_p, dc
        dc_ref = self.lam if self.branch >= 0 else 1.0 / self.lam
        return m_p * dc / dc_ref, dc

    def step(self, r: Reading, reports: Iterable[IncReport] = ()) -> Output:
        prm = self.params
        self.receive(reports)
        if not r.in_service:
            msg = None
            if not self.tripped and self.active:
                msg = IncBroadcast(r.seq, r.t, 0.0, 0.0, 0.0, 0.0, 0.0, math.nan, 0, self.leader, self.epoch, False)
                self.sent += 1
            self.tripped = True
            return Output(r.w_star, r.e_star, msg)
        if not self.active:
            if r.t < prm.t_on - _T_EPS:
                if self._pending is not None:
                    self._apply_dispatch()
                return Output(r.w_star, r.e_star, None)
            self.active = True
            if self._pending is not None:
                self._apply_dispatch()
            if self.p_ref_t is None:
                self.p_ref_t = r.p_f
            self.q_ref_t = r.q_f
            self.dw_ref = self.dv_ref = 0.0
            self.dp_ref = (r.w_star - prm.omega_ref) / r.m_p - self.p_ref_t
            self.dq_ref = (r.e_star - prm.v_ref) / r.n_q - self.q_ref_t
        elif self._pending is not None:
            self._apply_dispatch()

        dw, dp = r.freq - prm.omega_ref, r.p_f - self.p_ref_t
        dv, dq = r.v - prm.v_ref, r.q_f - self.q_ref_t
        self.k, dc = self._k(r.p_f, dp, r.m_p)
        y = self.k * dp
        nb = {j: m for j, m in self.held.items() if m.active and j not in self.dropped}
        lead = self.is_leader
        g = 1.0 if lead else 0.0  # (2.91); g^P = g^Q = 0 (2.92)

        a_p = self.a_p
        nb_p = {j: m for j, m in nb.items() if j in a_p and not (prm.saturated == "exclude" and m.sat)}
        own = LocalMeas(dw, 0.0, y, 0.0, 1.0, 0.0)
        nb_vals = {j: NeighbourValue(m.dw, m.k_dp, 0.0, 0.0) for j, m in nb_p.items()}
        r_p = consensus_rates(own, nb_vals, a_p, g, self._pp)[0] / r.m_p  # (2.81), the bracket over m_Pi
        r_w = _pinned(self.dw_ref, {j: m.dw_ref for j, m in nb.items() if j in self.a_w}, self.a_w, g, self._pw)
        r_v = _pinned(dv, {j: m.dv for j, m in nb.items() if j in self.a_v}, self.a_v, g, self._pv)
        r_q = self._q_rate(dq, nb, lead)

        h = self.period_s
        self.dw_ref += h * r_w
        self.dv_ref += h * r_v
        self.dq_ref += h * r_q
        hi, lo = self.p_max - self.p_ref_t, self.p_min - self.p_ref_t
        dp_ref = self.dp_ref + h * r_p
        self.sat = 1 if dp_ref >= hi else (-1 if dp_ref <= lo else 0)
        self.dp_ref = min(max(dp_ref, lo), hi)  # clamped integrator: anti-windup

        if lead and self.sat:  # hand the leader role on (2.8: "the next DG that is not saturated")
            self._hand_over()
        k_dp = y
        if self.sat and prm.saturated == "relay":
            w = [(a_p[j], m.k_dp) for j, m in nb_p.items()]
            den = sum(a for a, _ in w)
            k_dp = sum(a * v for a, v in w) / den if den else y
        msg = IncBroadcast(r.seq, r.t, self.dw_ref, dw, k_dp, dv, dq, dc, self.sat, self.leader, self.epoch)
        self.sent += 1
        w_star = prm.omega_ref + self.dw_ref + r.m_p * (self.p_ref_t + self.dp_ref)
        e_star = prm.v_ref + self.dv_ref + r.n_q * (self.q_ref_t + self.dq_ref)
        return Output(w_star, e_star, msg)

    def _q_rate(self, dq: float, nb: Mapping[str, IncReport], lead: bool) -> float:
        """(2.83) with g^Q = 0. With "followers" the voltage leader holds its DQ^ref and leaves the
        followers' sums: a leader pinned in |v| and also sharing Q has both conditions on one set
        point E*_k, and the two integrators run against each other without end."""
        shared = self.params.q_sharing == "all"
        if lead and not shared:
            return 0.0
        q = {j: m.dq for j, m in nb.items() if j in self.a_q and (shared or j != self.leader)}
        return _pinned(dq, q, self.a_q, 0.0, self._pq)

    def _hand_over(self) -> None:
        n = len(self.order)
        i = self.order.index(self.name)
        for step in range(1, n):
            cand = self.order[(i + step) % n]
            m = self.held.get(cand)
            if m is not None and (m.sat or not m.active):
                continue
            self.leader, self.epoch = cand, self.epoch + 1
            self.handovers += 1
            return

    @property
    def p_ref_mw(self) -> float:
        """The active-power set point P^ref,T_i + DP^ref_i handed to the primary [MW]."""
        return (self.p_ref_t + self.dp_ref) * self.params.s_base_mw if self.p_ref_t is not None else math.nan


__all__ = [
    "IncBroadcast",
    "IncReport",
    "IncrementalAgent",
    "IncrementalParams",
    "Output",
    "dc_measure",
    "frequency_modes",
]
