"""One DG during the black start (thesis Chapter 6): its protocol agent and its consensus secondary
control, stepped together once per control period, from its own measurements to its set points.

:class:`BlackStartDG` drives a :class:`~gridswarm.agents.blackstart.BlackStartAgent` (Algorithms
2-3, the synchronisation (6.4)-(6.6), the end-of-transient test (6.1)) and the event-triggered
:class:`~gridswarm.agents.secondary.SecondaryAgent` of Sections 2.7.1-2.7.3 on the graph the agent
builds (a_ij = 1 for the DG it follows, g_i = 1 for the leader once its ramp is over), and turns the
agent's actuator requests into what the plant takes:

* converter off: omega* = omega_ref, E* = 0 (no-load |v_o| = 0);
* a voltage ramp (the leader's black start, a follower's start-up): E* = the ramp, omega* = omega_ref;
* synchronising: omega* = omega_ref + the (6.4) term, E* = v_ref + the (6.5) term, with the
  contactor open the droop adds nothing (P = Q = 0);
* connected: the secondary law's omega*_i, E*_i, switched on from omega_ref and v_ref plus the
  integrators of the synchronisation PIs (the bumpless transfer), its broadcasts sent as type-0
  unicasts to the followers;
* the contactor: "force" (the leader onto its dead bus) or "close" (a follower once (6.6) has held
  for tau_sync), asked for every period until the plant reports it closed.

Set points in pu of the case bases, angles in rad, times in s. Layer 1: no middleware; the agent
process and the in-process reference drive the same object.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import NamedTuple, Protocol

from gridswarm.agents.blackstart import BlackStartAgent, Measurement
from gridswarm.agents.blackstart_messages import NOBODY
from gridswarm.agents.secondary import SecondaryAgent, SecondaryParams


class Reading(Protocol):
    """What the DG reads of its converter at period ``seq`` (the fields of the wire's ``Meas``)."""

    seq: int
    t: float
    freq: float  # omega_i [pu]
    v: float  # |v_o,i| [pu]
    p_f: float  # filtered P_i, Q_i [pu]
    q_f: float
    w_star: float  # set points in force [pu]
    e_star: float
    m_p: float  # droop gains [pu]
    n_q: float
    in_service: bool
    v_pcc: float  # |v_pcc| [pu]
    theta_pcc: float  # PCC voltage angle [rad]
    theta_o: float  # own voltage angle, same frame [rad]
    pcc_closed: bool  # the DG's own contactor


class ProtocolState(NamedTuple):
    """Where the DG stands in Algorithms 2-3 (names, not IDs), and what it noted this period."""

    phase: str
    following: str | None
    followers: list[str]
    rooted: bool
    token: bool
    powered: bool
    steady: bool
    notes: list[str]


class Period(NamedTuple):
    send: tuple  # DG-DG messages (agent IDs; dst 0 = every neighbour with an up link)
    to_dso: tuple  # D2, D5 (the leader)
    omega_star: float  # [pu]
    e_star: float  # [pu]
    contactor: str | None  # "close", "force" or None
    state: ProtocolState | None  # when it changed or the agent noted something this period


class BlackStartDG:
    """The protocol agent ``agent`` and a secondary law with ``secondary``'s gains (its trigger
    included), stepped every ``period_s`` [s]."""

    def __init__(self, agent: BlackStartAgent, secondary: SecondaryParams, period_s: float):
        self.agent = agent
        self.law = SecondaryAgent(agent.name, {}, 0.0, secondary, period_s)
        self.omega_ref = secondary.omega_ref
        self.wiring: tuple[dict, float] | None = None  # (a_ij, g_i) in the law
        self.noted = 0  # entries of agent.log already reported
        self.last: tuple | None = None

    def name(self, k: int) -> str | None:
        return None if k == NOBODY else self.agent.names[k - 1]

    def step(self, r: Reading, inbox: Iterable = (), up: Iterable[str] | None = None) -> Period:
        """Period ``r.seq``: ``inbox`` the black-start messages delivered, ``up`` the names of the
        neighbours whose link is up (None: all)."""
        a = self.agent
        ids = None if up is None else [a.names.index(n) + 1 for n in up]
        out = a.step(r.t, Measurement(r.v_pcc, r.theta_pcc, r.v, r.theta_o, r.freq, r.pcc_closed), inbox, ids)
        act = out.actions
        wiring = (a.in_neighbours(), act.pinning)
        if wiring != self.wiring:
            self.law.rewire(*wiring)
            self.wiring = wiring
        send = out.send
        if not act.converter_on:
            w, e = self.omega_ref, 0.0
        elif act.secondary_on:
            if not self.law.active:
                self.law.activate(self.omega_ref + act.transfer_omega, a.p.v_ref + act.transfer_v)
            s = self.law.step(r, out.reports)
            w, e = s.omega_star, s.e_star
            if s.broadcast is not None:
                send += a.control_data(s.broadcast)
        else:
            w = self.omega_ref + act.d_omega
            e = act.e_ref if act.e_ref is not None else a.p.v_ref + act.d_v
        if not act.secondary_on:
            self.law.receive(out.reports)  # held for the connection (a relay passes the leader's data on)
        contactor = None if r.pcc_closed or not act.close_contactor else "force" if act.forced_close else "close"
        return Period(send, out.to_dso, w, e, contactor, self.state())

    def state(self) -> ProtocolState | None:
        a = self.agent
        key = (a.phase, a.following, tuple(a.followers), a.rooted, a.token, a.powered, a.steady)
        notes = [text for _, text in a.log[self.noted :]]
        self.noted = len(a.log)
        if key == self.last and not notes:
            return None
        self.last = key
        return ProtocolState(
            a.phase.name,
            self.name(a.following),
            [self.name(f) for f in a.followers],
            a.rooted,
            a.token,
            a.powered,
            a.steady,
            notes,
        )
