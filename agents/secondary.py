"""Consensus-based secondary control (thesis Sections 2.7.1-2.7.3, eqs. (2.68)-(2.79)).

All quantities are pu on the case bases, time in s. The continuous-time law (Figures 2.17, 2.18)
of agent i, with neighbour values received over the links (delayed / zero-order held):

    d omega*_i/dt = -c_f [ sum_j a_ij (omega_i - omega_j) + g_i (omega_i - omega_ref)
                           + sum_j a_ij (m_Pi P_i - m_Pj P_j) ]                          (2.68)-(2.71)
    d E*_i/dt     = -c_v [ sum_j a_ij (beta (|v_i| - |v_j|) + B (n_Qi Q_i - n_Qj Q_j))
                           + g_i (|v_i| - v_ref) ]                                       (2.72)-(2.76)

Own quantities are used as measured; neighbours send omega_j, m_Pj P_j, n_Qj Q_j and |v_j|.
``consensus_rates`` is this right-hand side as a pure function (also read off, coefficient by
coefficient, by the linearised closed-loop model); ``SecondaryAgent`` wraps it with the state, the
receive buffer, activation, the trigger and forward Euler over one control period. It is the one
implementation used by the agent process and the in-process reference.

Inputs are read structurally (``Reading``, ``Report``): the wire's measurement and consensus
messages have these fields, and so can any test double; this layer imports no message type.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

from gridswarm.agents.trigger import EventTrigger

_T_EPS = 1e-9  # [s] tolerance on t >= t_on for t = k T_s in floating point


@dataclass(frozen=True)
class SecondaryParams:
    """Gains and references of (2.68)-(2.79) (Table C.1 defaults), common to every agent."""

    c_f: float = 1.0  # frequency consensus gain [1/s]
    c_v: float = 1.0  # voltage consensus gain [1/s]
    B: float = 1.0  # reactive-power-sharing weight (2.72)
    beta: float = 0.0  # voltage-consensus weight (2.72)
    omega_ref: float = 1.0  # [pu]
    v_ref: float = 1.0  # [pu]
    t_on: float = 0.0  # secondary control switched on at [s]; set points frozen before
    trigger: str = "periodic"  # "periodic" or "event" (2.79)
    gains: dict = field(default_factory=lambda: dict(v=1e3, w=1e3, p=1e3, q=1e3))  # A^x_sec of (2.79)
    dwell_s: float = 0.0  # minimum time between two triggered messages [s]


class Reading(Protocol):
    """What agent i reads of its own converter at period ``seq`` (t = seq T_s)."""

    seq: int
    t: float
    freq: float  # omega_i [pu]
    v: float  # |v_o,i| [pu]
    p_f: float  # filtered P_i [pu]
    q_f: float  # filtered Q_i [pu]
    w_star: float  # set points in force [pu]
    e_star: float
    m_p: float  # droop gains [pu]
    n_q: float
    in_service: bool


class Report(Protocol):
    """What agent j told its out-neighbours (the fields of ``NeighbourValue`` plus identity)."""

    src: str
    seq: int
    omega: float
    mp_p: float
    nq_q: float
    v: float
    active: bool


class LocalMeas(NamedTuple):
    """Agent i's own signals [pu]: droop frequency omega_i, |v_oi|, filtered P_i, Q_i, droop gains."""

    omega: float
    v: float
    p: float
    q: float
    m_p: float
    n_q: float

    @classmethod
    def of(cls, r: Reading) -> LocalMeas:
        return cls(r.freq, r.v, r.p_f, r.q_f, r.m_p, r.n_q)


class NeighbourValue(NamedTuple):
    """What agent j sends [pu]."""

    omega: float
    mp_p: float
    nq_q: float
    v: float


class Broadcast(NamedTuple):
    """Agent i's message to its out-neighbours for period ``seq`` (sent at ``t``); ``active`` False:
    its converter is out of service and the receivers drop it from their sums."""

    seq: int
    t: float
    omega: float
    mp_p: float
    nq_q: float
    v: float
    active: bool = True


class Output(NamedTuple):
    """One step's result: the set points for [t_k, t_{k+1}) and the message, if one is sent."""

    omega_star: float
    e_star: float
    broadcast: Broadcast | None


def consensus_rates(own: LocalMeas, neighbours: dict, a: dict, g: float, p: SecondaryParams) -> tuple:
    """(d omega*_i/dt, d E*_i/dt) [pu/s] of (2.68)-(2.76) for agent i.

    ``neighbours`` maps j to its received (delayed / held) values, anything with the fields of
    ``NeighbourValue``; ``a`` maps j to a_ij (only the j in ``neighbours`` enter the sums); ``g`` is
    the pinning gain g_i. Pure: no state; works element-wise on NumPy arrays too.
    """
    e_w = g * (own.omega - p.omega_ref)
    e_v = g * (own.v - p.v_ref)
    for j, x in neighbours.items():
        e_w = e_w + a[j] * ((own.omega - x.omega) + (own.m_p * own.p - x.mp_p))
        e_v = e_v + a[j] * (p.beta * (own.v - x.v) + p.B * (own.n_q * own.q - x.nq_q))
    return -p.c_f * e_w, -p.c_v * e_v


class SecondaryAgent:
    """Agent i of the consensus secondary control, one ``step`` per control period T_s.

    * State omega*_i, E*_i [pu]. Before activation (t < ``params.t_on``) the agent is passive: its
      state follows the set points in force (``Reading.w_star``, ``e_star``, so it starts from the
      plant's consistent initial set points), it returns them unchanged and sends nothing. From the
      first period with t >= t_on it integrates and communicates (the thesis switches the whole
      secondary, consensus included, on at t = 10 s).
    * Receive buffer: zero-order hold of the newest report per in-neighbour (a report with an older
      ``seq`` than the held one is ignored). In-neighbours with no report yet, and neighbours
      dropped by ``drop_neighbour`` (they left the run), are left out of the sums; a follower with
      no neighbour value at all therefore holds its set points.
    * ``step``: forward Euler, x_{k+1} = x_k + T_s f(reading_k, held_k); the returned set points
      carry x_{k+1}, applied by the plant over [t_k, t_{k+1}).
    * Messages: ``params.trigger`` "periodic" sends every period from activation on, "event" when
      the trigger (2.79) fires (first message at activation). ``sent`` counts broadcasts.
    """

    def __init__(self, name: str, in_neighbours: dict, g: float, params: SecondaryParams, period_s: float):
        self.name = name
        self.a = dict(in_neighbours)
        self.g = float(g)
        self.params = params
        self.period_s = float(period_s)
        self.trigger = EventTrigger(params.gains, params.dwell_s) if params.trigger == "event" else None
        self.held: dict[str, Report] = {}
        self.dropped: set[str] = set()
        self.w_star: float | None = None
        self.e_star: float | None = None
        self.active = False
        self.tripped = False  # own converter out of service: told the neighbours once, then silent
        self.sent = 0  # broadcasts
        self.received = 0  # reports accepted into the buffer
        self.ignored = 0  # reports from a non-neighbour or older than the held one

    def receive(self, reports: Iterable[Report]) -> None:
        for m in reports:
            held = self.held.get(m.src)
            if m.src not in self.a or (held is not None and m.seq < held.seq):
                self.ignored += 1
                continue
            self.held[m.src] = m
            self.received += 1

    def neighbour_values(self) -> dict[str, Report]:
        """The held values that enter the sums (in-neighbours still in the run, with a report)."""
        return {j: m for j, m in self.held.items() if j not in self.dropped and m.active}

    def drop_neighbour(self, name: str) -> None:
        """j left the run: it leaves the sums; its held value is kept (used again on restore until a
        newer report arrives, e.g. the first message of a restarted agent)."""
        self.dropped.add(name)

    def restore_neighbour(self, name: str) -> None:
        self.dropped.discard(name)

    def rewire(self, in_neighbours: dict, g: float) -> None:
        """New in-neighbours {j: a_ij} and pinning g_i (a black start builds the graph as it goes,
        Section 6.3); the held value of a former in-neighbour is forgotten."""
        self.a = dict(in_neighbours)
        self.g = float(g)
        self.held = {j: m for j, m in self.held.items() if j in self.a}

    def activate(self, w_star: float, e_star: float) -> None:
        """Switch the law on now from the set points omega*_i, E*_i [pu] (a black-start DG when it
        connects, with the bumpless transfer of its synchronisation PIs)."""
        self.w_star, self.e_star, self.active = float(w_star), float(e_star), True

    def step(self, r: Reading, reports: Iterable[Report] = ()) -> Output:
        self.receive(reports)
        if not r.in_service:  # a tripped converter: hold, and tell the out-neighbours to drop us
            msg = None
            if not self.tripped and self.active:
                msg = Broadcast(r.seq, r.t, r.freq, 0.0, 0.0, r.v, active=False)
                self.sent += 1
            self.tripped = True
            return Output(r.w_star, r.e_star, msg)
        if not self.active:
            self.w_star, self.e_star = r.w_star, r.e_star
            self.active = r.t >= self.params.t_on - _T_EPS
            if not self.active:
                return Output(r.w_star, r.e_star, None)
        dw, de = consensus_rates(LocalMeas.of(r), self.neighbour_values(), self.a, self.g, self.params)
        self.w_star += self.period_s * dw
        self.e_star += self.period_s * de
        msg = None
        if self.trigger is None or self.trigger.fire(r.t, r.v, r.freq, r.p_f, r.q_f):
            msg = Broadcast(r.seq, r.t, r.freq, r.m_p * r.p_f, r.n_q * r.q_f, r.v)
            self.sent += 1
        return Output(self.w_star, self.e_star, msg)
