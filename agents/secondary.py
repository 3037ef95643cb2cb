"""Consensus-based secondary control (thesis 2.7.1-2.7.3, eqs. (2.68)-(2.79); spec 02b 3, 5, 8).

All quantities are pu on the case bases, time in s. The continuous-time law (Figures 2.17, 2.18)
of agent i, with neighbour values received over the links (delayed / zero-order held):

    d omega*_i/dt = -c_f [ sum_j a_ij (omega_i - omega_j) + g_i (omega_i - omega_ref)
                           + sum_j a_ij (m_Pi P_i - m_Pj P_j) ]                          (2.68)-(2.71)
    d E*_i/dt     = -c_v [ sum_j a_ij (beta (|v_i| - |v_j|) + B (n_Qi Q_i - n_Qj Q_j))
                           + g_i (|v_i| - v_ref) ]                                       (2.72)-(2.76)

Own quantities are used as measured (spec 02b A10 default), neighbours send omega_j, m_Pj P_j,
n_Qj Q_j and |v_j| (spec 02b 8.1, ``messages.Consensus``). ``consensus_rates`` is this right-hand
side as a pure function (used by the linearised closed-loop model); ``SecondaryAgent`` wraps it
with the state, the receive buffers, activation, the trigger and forward Euler over one control
period. It is the one implementation used by the agent process and the in-process reference.
"""

from __future__ import annotations

from typing import NamedTuple

from gridswarm.agents.trigger import EventTrigger
from gridswarm.bridge.config import RunConfig, Secondary
from gridswarm.bridge.messages import Consensus, Delivery, Meas, SetPoint

SecondaryParams = Secondary  # c_f, c_v, B, beta, omega_ref, v_ref, t_on, trigger, gains, dwell_s

_T_EPS = 1e-9  # [s] tolerance on t >= t_on for t = k T_s in floating point


class LocalMeas(NamedTuple):
    """Agent i's own signals [pu]: droop frequency omega_i, |v_oi|, filtered P_i, Q_i, droop gains."""

    omega: float
    v: float
    p: float
    q: float
    m_p: float
    n_q: float

    @classmethod
    def from_meas(cls, m: Meas) -> LocalMeas:
        return cls(m.freq, m.v, m.p, m.q, m.m_p, m.n_q)


class NeighbourValue(NamedTuple):
    """What agent j sends (same field names as ``messages.Consensus``, which can be passed as is)."""

    omega: float
    mp_p: float
    nq_q: float
    v: float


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
      state follows the set points in force (``Meas.w_star``, ``e_star``, so it starts from the
      plant's consistent initial set points), it returns them unchanged and sends nothing. From the
      first period with t >= t_on it integrates and communicates (the thesis switches the whole
      secondary, consensus included, on at t = 10 s).
    * Receive buffer: zero-order hold of the newest ``Consensus`` per in-neighbour (a message with an
      older ``seq`` than the held one is ignored). In-neighbours with no message yet, and neighbours
      dropped by ``drop_neighbour`` (liveliness lost), are left out of the sums; a follower with no
      neighbour value at all therefore holds its set points.
    * ``step``: forward Euler, x_{k+1} = x_k + T_s f(meas_k, held_k); the returned ``SetPoint``
      (seq = meas.seq) carries x_{k+1}, applied by the plant over [t_k, t_{k+1}).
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
        self.held: dict[str, Consensus] = {}
        self.dropped: set[str] = set()
        self.w_star: float | None = None
        self.e_star: float | None = None
        self.active = False
        self.tripped = False  # own converter out of service: told the neighbours once, then silent
        self.sent = 0  # broadcasts
        self.received = 0  # deliveries accepted into the buffer
        self.ignored = 0  # deliveries not for us, from a non-neighbour, or older than the held one

    @classmethod
    def from_config(cls, cfg: RunConfig, dg: str) -> SecondaryAgent:
        s = cfg.secondary
        return cls(dg, s.in_neighbours(dg), s.pinning.get(dg, 0.0), s, cfg.plant.period_s)

    def receive(self, deliveries) -> None:
        for d in deliveries:
            m = d.msg
            held = self.held.get(m.src)
            if d.dst != self.name or m.src not in self.a or (held is not None and m.seq < held.seq):
                self.ignored += 1
                continue
            self.held[m.src] = m
            self.received += 1

    def neighbour_values(self) -> dict[str, Consensus]:
        """The held values that enter the sums (live in-neighbours with a message)."""
        return {j: m for j, m in self.held.items() if j not in self.dropped and m.active}

    def drop_neighbour(self, name: str) -> None:
        """Liveliness lost: j leaves the sums; its held value is kept (used again on restore until a
        newer message arrives, e.g. the first message of a restarted agent)."""
        self.dropped.add(name)

    def restore_neighbour(self, name: str) -> None:
        self.dropped.discard(name)

    def step(self, meas: Meas, deliveries: list[Delivery]) -> tuple[SetPoint, Consensus | None]:
        self.receive(deliveries)
        if not meas.in_service:  # a tripped converter: hold, and tell the out-neighbours to drop us
            msg = None
            if not self.tripped and self.active:
                msg = Consensus(self.name, meas.seq, meas.t, meas.freq, 0.0, 0.0, meas.v, active=False)
                self.sent += 1
            self.tripped = True
            return SetPoint(self.name, meas.seq, meas.t, meas.w_star, meas.e_star), msg
        if not self.active:
            self.w_star, self.e_star = meas.w_star, meas.e_star
            self.active = meas.t >= self.params.t_on - _T_EPS
            if not self.active:
                return SetPoint(self.name, meas.seq, meas.t, self.w_star, self.e_star), None
        dw, de = consensus_rates(LocalMeas.from_meas(meas), self.neighbour_values(), self.a, self.g, self.params)
        self.w_star += self.period_s * dw
        self.e_star += self.period_s * de
        msg = None
        if self.trigger is None or self.trigger.fire(meas.t, meas.v, meas.freq, meas.p, meas.q):
            msg = Consensus(self.name, meas.seq, meas.t, meas.freq, meas.m_p * meas.p, meas.n_q * meas.q, meas.v)
            self.sent += 1
        return SetPoint(self.name, meas.seq, meas.t, self.w_star, self.e_star), msg
