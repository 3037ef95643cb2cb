"""Distributed black start of a 100 % grid-forming microgrid: the DG side (thesis Chapter 6, Section 6.3).

The DSO decides the order of the grid actions (closings of controllable line switches, ``dso.plan``);
the DGs decide among themselves which energised DG starts next, synchronise it and grow the
communication graph used by the consensus secondary control (Figure 6.1). This module holds one
DG's protocol agent, :class:`BlackStartAgent`: the state of Algorithms 2 (follower) and 3 (leader),
stepped once per control period with the DG's own measurements, the messages it received and the
time. Its parts live beside it:

* the messages (types 0-10, D1-D6): :mod:`gridswarm.agents.blackstart_messages`;
* the end-of-transient test (6.1) and the synchronisation PIs and closing check (6.4)-(6.6):
  :mod:`gridswarm.agents.blackstart_detectors`;
* the switch topology and its energisation: :mod:`gridswarm.dso.feeder`;
* the offline discrete-event harness that runs the whole procedure without the plant:
  :mod:`gridswarm.app.blackstart_harness`.

The agent's period work depends on its :class:`Phase` (Algorithm 1): one handler per phase, chosen
from a table; the messages are handled by one method per type, chosen the same way.

Units: voltages in pu of the case's V_base (power-invariant dq magnitude, so 1 pu at nominal line
voltage), frequencies in pu of omega_base, angles in rad in a frame common to both sides of the
DG's contactor, capacities in pu of S_base, times in s. Agent IDs are 1..N in the order of the
case's converters (DG1 = 1); 0 means "nobody" and, as a destination, "broadcast".

Protocol modes. ``literal`` transcribes Algorithms 2 and 3 as printed, races included. ``hardened``
(the default) closes them: H1 only an agent attached to the leader invites a newcomer; H2 an
unattached DG re-broadcasts every T_rb; H3 messages of one instant are processed in the order 3, 5,
4, 2, 1, 0, 6, 7, 8, 9, 10, then by source ID; H4 a detachment cascades downstream and the orphans
re-broadcast; H5 the leader answers a request for start-up data and a round ends on a timeout; H6
only the token holder (the last DG to connect) starts a round; H7 "attached to the leader" (rooted)
is passed down explicitly with a type-0 data message. Ours, beyond these: an invitation or an
attachment that is not confirmed within T_reply expires; a lost link is handled as a type 4 or 5;
H8 an orphan that found no free attached neighbour for T_branch may be adopted as a second follower
(the graph becomes a tree rooted at the leader instead of a chain, which still has the spanning tree
consensus needs); H9 the leader takes the token back when the DG it holds does not report for
T_token (it died or a message was lost). Thesis Algorithm 3 has no handler for type 6; without an
answer the first follower's round never ends, so in both modes the leader answers it (naming no
candidate of its own).

Layer 1: no middleware, no process; the agent needs nothing but its own measurements, the messages
it receives and the time.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import NamedTuple, Protocol

from msgspec.structs import replace

from gridswarm.agents.blackstart_detectors import (
    SteadyParams,
    SteadyStateDetector,
    SyncCheckParams,
    SyncController,
    SyncStatus,
)
from gridswarm.agents.blackstart_messages import (
    BROADCAST,
    NOBODY,
    Announce,
    BlackStart,
    ConnectDeny,
    ConnectGrant,
    ConnectRequest,
    ControlData,
    FollowMe,
    GridActionDone,
    IFollow,
    LeaderFollowMe,
    Ready,
    Reject,
    RoundResult,
    StartupData,
    StartupOrder,
    StartupRequest,
    StepDone,
    Unfollow,
)

_T_EPS = 1e-9  # [s] tolerance on time comparisons for t = k T_s in floating point
_H3 = {3: 0, 5: 1, 4: 2, 2: 3, 1: 4, 0: 5, 6: 6, 7: 7, 8: 8, 9: 9, 10: 10}  # H3 processing order
_D_ORDER = {"D1": 11, "D3": 12, "D4": 13, "D6": 14}


def _order_key(m) -> tuple:
    mt = getattr(m, "MTYPE", None)
    return (_H3[mt], m.src) if mt is not None else (_D_ORDER.get(m.LABEL, 20), 0)


# ----------------------------------------------------------------------------------------------
# Parameters


@dataclass(frozen=True)
class ProtocolParams:
    """Everything a DG agent needs besides its identity and neighbours (defaults: our
    reconstructions of what Chapter 6 leaves open; see docs/blackstart.md)."""

    protocol: str = "hardened"  # "hardened" or "literal" (Algorithms 2-3 as printed)
    permission: str = ""  # "explicit" (type 9 -> leader -> D2/D3 -> type 8) or "implicit"
    #                       (Alg. 2 line 38: the decider orders directly); "": by protocol
    leader_invite: int = 3  # the leader's "follow me": type 3 or type 1 (Fig. 6.5 shows only 1)
    v_powered_pu: float = 0.5  # a follower's communications work when v_PCC > this [pu]
    v_ref: float = 1.0  # nominal voltage set point [pu]
    omega_base: float = 2.0 * math.pi * 50.0  # [rad/s], converts the sync PI (rad/s) to pu
    t_ramp_s: float = 5.0  # leader voltage ramp 0 -> v_ref [s]
    t_rb_s: float = 1.0  # H2 re-broadcast period [s]
    t_reply_s: float = 1.0  # H5 round timeout; expiry of unconfirmed invitations/attachments [s]
    t_join_s: float = 2.0  # a round waits this long after a newcomer joined / a grid action [s]
    t_branch_s: float | None = 5.0  # H8: adopt an orphan as a second follower after this; None: never
    t_token_s: float = 30.0  # H9: the leader takes the token back after this without a report [s]
    t_dso_retry_s: float = 2.0  # the leader repeats an unanswered D2 after this [s]
    h3_order: bool = True  # hardened only; False processes same-instant messages as delivered
    steady: SteadyParams = field(default_factory=SteadyParams)
    sync: SyncCheckParams = field(default_factory=SyncCheckParams)

    def __post_init__(self):
        if self.protocol not in ("hardened", "literal"):
            raise ValueError(f"protocol must be 'hardened' or 'literal', got {self.protocol!r}")
        if self.permission not in ("", "explicit", "implicit"):
            raise ValueError(f"permission must be 'explicit' or 'implicit', got {self.permission!r}")
        if self.leader_invite not in (1, 3):
            raise ValueError(f"leader_invite must be 1 or 3, got {self.leader_invite!r}")

    @property
    def hardened(self) -> bool:
        return self.protocol == "hardened"

    @property
    def explicit(self) -> bool:
        """Explicit DSO permission: the default of the hardened protocol; literal means implicit."""
        return (self.permission or ("explicit" if self.hardened else "implicit")) == "explicit"


# ----------------------------------------------------------------------------------------------
# Agent inputs and outputs


class BlackStartReading(Protocol):
    """What a DG measures at its own contactor each control period (read structurally)."""

    v_pcc: float  # |v| on the grid (PCC) side [pu]
    theta_pcc: float  # its angle [rad], same frame as theta_own
    v_own: float  # |v| on the converter side (filter capacitor v_o) [pu]; 0 while the converter is off
    theta_own: float  # [rad]
    omega: float  # own frequency [pu]: the converter's while it runs, else the PCC's
    contactor_closed: bool  # the plant's state of the DG's own contactor


class Measurement(NamedTuple):
    """A plain :class:`BlackStartReading` (harness, tests)."""

    v_pcc: float = 0.0
    theta_pcc: float = 0.0
    v_own: float = 0.0
    theta_own: float = 0.0
    omega: float = 1.0
    contactor_closed: bool = False


class Phase(IntEnum):
    """Lifecycle of a DG during black start (Section 6.3, Algorithm 1)."""

    UNPOWERED = 0  # follower, v_PCC <= 0.5 pu: no communication
    IDLE = 1  # powered, in (or joining) the graph, a start-up candidate; the leader before D1
    SELECTED = 2  # start-up order received: converter on, contactor open, voltage ramp
    SYNCING = 3  # (6.4)-(6.5) active, checking (6.6)
    CONNECTED = 4  # contactor closed; never opened during black start (Section 6.2)
    BLACK_START = 5  # leader: forced close on the dead segment, voltage ramp 0 -> 1 pu


class Actions(NamedTuple):
    """Actuator requests for the next period (states, not edges: repeating them is harmless)."""

    converter_on: bool  # run the converter (leader after D1; follower from SELECTED)
    close_contactor: bool  # the DG's own contactor closed (latched; never opened again, Section 6.2)
    forced_close: bool  # close without synchronism check (leader on a dead bus, Section 6.1.1)
    e_ref: float | None  # voltage set point override during a ramp [pu]; None: the droop/secondary E*
    d_omega: float  # synchronisation term of (6.4) [pu], added to the droop frequency
    d_v: float  # synchronisation term of (6.5) [pu], added to the droop voltage
    transfer_omega: float  # one-shot at connection: add to omega*_i [pu] (bumpless transfer)
    transfer_v: float  # one-shot at connection: add to E*_i [pu]
    secondary_on: bool  # run the consensus secondary law (connected and, for the leader, ramp over)
    pinning: float  # g_i of the secondary law: 1 for the leader after its ramp, else 0


class ConsensusReport(NamedTuple):
    """A received type-0 data message in the shape ``SecondaryAgent.receive`` reads (its ``Report``):
    ``src`` is the in-neighbour's name (the relay's, when relayed)."""

    src: str
    seq: int
    omega: float
    mp_p: float
    nq_q: float
    v: float
    active: bool = True


class StepOutput(NamedTuple):
    send: tuple  # DG-to-DG messages (dst 0 = every neighbour whose link is up)
    to_dso: tuple  # D2, D5 (leader only)
    actions: Actions
    reports: tuple  # ConsensusReport received this period from the in-neighbour
    phase: Phase
    graph_version: int  # changes whenever following/followers change: rebuild the secondary law


class _Cached(NamedTuple):
    capacity_pu: float
    candidate: bool
    rooted: bool


class _Round:
    def __init__(self, no: int, t0: float, waiting: set[int]):
        self.no, self.t0, self.waiting = no, t0, waiting
        self.replies: dict[int, tuple[int, float]] = {}
        self.asked_again = False


class _Pending(NamedTuple):
    dg: int
    capacity_pu: float
    seq: int
    t_sent: float


def _best(cands: Mapping[int, float]) -> tuple[int, float]:
    """argmax C, ties to the lowest ID (all DGs of the case study are equal); (0, 0) if none."""
    if not cands:
        return NOBODY, 0.0
    k = min(cands, key=lambda j: (-cands[j], j))
    return k, cands[k]


# ----------------------------------------------------------------------------------------------
# The agent


class BlackStartAgent:
    """One DG's black-start protocol agent (Algorithm 2 for a follower, Algorithm 3 for the leader).

    Construction: ``my_id`` (1..N), ``names`` (every agent's name, index = ID - 1), ``neighbours``
    (IDs of the available-communication graph, Fig. 6.3), ``params``, the leader's ID and this DG's
    available capacity C_i [pu of S_base].

    :meth:`step` once per control period: ``t`` [s], the DG's :class:`BlackStartReading`, the
    messages received since the last step (DG-to-DG and, for the leader, D1/D3/D4/D6), the IDs of
    the neighbours whose link is up (both ends powered; None: every neighbour) and, once connected,
    the secondary law's broadcast of this period (anything with seq, omega, mp_p, nq_q, v). It
    returns the messages to send, the D-messages for the DSO, the actuator requests, the consensus
    reports for the secondary law and the phase. State of Algorithms 2-3: ``following`` (0 = none),
    ``followers`` (the thesis's ``sending``; more than one only after an H8 adoption), ``rooted``,
    ``token``, the round's ``left`` (``rnd.waiting``), the neighbour ``cache``; the secondary law's
    graph is :meth:`in_neighbours` and :meth:`pinning`.
    """

    def __init__(
        self,
        my_id: int,
        names: Sequence[str],
        neighbours: Iterable[int],
        params: ProtocolParams,
        leader: int = 1,
        capacity_pu: float = 1.0,
    ):
        if not 1 <= my_id <= len(names):
            raise ValueError(f"agent ID {my_id} is not in 1..{len(names)}")
        self.id = int(my_id)
        self.names = tuple(names)
        self.name = self.names[self.id - 1]
        self.nbrs = frozenset(int(j) for j in neighbours) - {self.id}
        self.p = params
        self.hard = params.hardened
        self.explicit = params.explicit
        self.leader_id = int(leader)
        self.is_leader = self.id == self.leader_id
        self.capacity = float(capacity_pu)
        # Graph state (Algorithms 2-3)
        self.following = NOBODY
        self.followers: list[int] = []
        self.rooted = self.is_leader
        self.powered = self.is_leader
        self.phase = Phase.IDLE if self.is_leader else Phase.UNPOWERED
        self.token = self.is_leader
        self.cache: dict[int, _Cached] = {}
        self.invites: dict[int, tuple[float, bool]] = {}  # j -> (t sent, as an H8 adoption)
        self.up: frozenset[int] = frozenset()
        self.t_attach: float | None = None  # following set, not yet rooted (hardened)
        self.t_orphan0: float | None = None
        self.t_next_rb = math.inf
        self.graph_version = 0
        self._seen: dict[tuple[int, int], None] = {}
        self.seq = 0
        # Rounds
        self.rnd: _Round | None = None
        self.round_no = 0
        self.round_due: float | None = None
        self.pending_up: list[RoundResult] = []
        # Leader
        self.started = False
        self.ramp_done = False
        self.t_start: float | None = None
        self.d2: _Pending | None = None
        self.d2_hold_until = -math.inf
        self.d_seq = 0
        self.proposals: dict[int, float] = {}
        self.starting: dict[int, float] = {}  # ordered, not yet reported -> t ordered
        self.connected_known: set[int] = set()
        self.lost: set[int] = set()
        self.denied: set[int] = set()
        self.token_at = self.id if self.is_leader else NOBODY
        self.await_until: float | None = None
        self.ready_due = False
        self.last_step = -1
        # Lifecycle and actuators
        self.converter_on = False
        self.close_req = False
        self.e_ref: float | None = None
        self.d_omega = 0.0
        self.d_v = 0.0
        self.t_sel: float | None = None
        self.t_sync: float | None = None
        self.t_connected: float | None = None
        self.sync = SyncController(params.sync, params.omega_base)
        self.last_sync: SyncStatus | None = None
        self.detector = SteadyStateDetector(params.steady)
        self.steady = False
        self.held_data: ControlData | None = None
        self.own_data = None
        # Counters and log
        self.sent: Counter = Counter()  # messages written by this DG, by label (a broadcast counts once)
        self.forwarded: Counter = Counter()  # messages of others passed on, by label
        self.tx: Counter = Counter()  # link transmissions (a broadcast counts once per up link)
        self.received: Counter = Counter()
        self.dropped: Counter = Counter()  # duplicates, stale or unsolicited messages, by label
        self.undeliverable: Counter = Counter()  # no up link on the route, by label
        self.sent_dso: Counter = Counter()
        self.log: list[tuple[float, str]] = []
        self.t = -math.inf
        self._out: list = []
        self._dso_out: list = []
        self._reports: list = []
        self._transfer = (0.0, 0.0)

    # -- identity and graph ----------------------------------------------------------------

    def in_neighbours(self) -> dict[str, float]:
        """The secondary law's in-neighbours {name: a_ij}: the DG this one follows (a_ij = 1)."""
        return {self.names[self.following - 1]: 1.0} if self.following else {}

    def pinning(self) -> float:
        """g_i: 1 for the leader once its ramp is over (the secondary pins it to omega_ref, v_ref)."""
        return 1.0 if self.is_leader and self.ramp_done else 0.0

    def orphan_s(self) -> float:
        return 0.0 if self.t_orphan0 is None else max(0.0, self.t - self.t_orphan0)

    def eligible(self) -> bool:
        """Powered, not started, not connected, C > 0 (what an announcement tells the neighbours)."""
        return not self.is_leader and self.powered and self.phase == Phase.IDLE and self.capacity > 0

    def candidate(self) -> bool:
        """Start-up candidate: eligible and, in the hardened protocol, rooted (it can be reached)."""
        return self.eligible() and (self.rooted or not self.hard)

    def _note(self, text: str) -> None:
        self.log.append((self.t, text))

    def _graph(self) -> None:
        self.graph_version += 1

    # -- sending ---------------------------------------------------------------------------

    def _write(self, cls, dst: int, **payload):
        self.seq += 1
        return cls(self.id, dst, self.id, self.seq, self.t, **payload)

    def _transmit(self, m, forwarded: bool = False) -> bool:
        if m.dst != BROADCAST and m.dst not in self.up:
            self.undeliverable[m.LABEL] += 1
            return False
        self._out.append(m)
        (self.forwarded if forwarded else self.sent)[m.LABEL] += 1
        self.tx[m.LABEL] += len(self.up) if m.dst == BROADCAST else 1
        return True

    def _send(self, cls, dst: int, **payload) -> bool:
        return self._transmit(self._write(cls, dst, **payload))

    def _fresh(self, m) -> bool:
        key = (m.origin, m.seq)
        if key in self._seen:
            self.dropped[m.LABEL] += 1
            return False
        self._seen[key] = None
        if len(self._seen) > 4096:
            for k in list(self._seen)[:1024]:
                del self._seen[k]
        return True

    def _route_down(self, m, forwarded: bool) -> None:
        """Type 8/10 toward ``m.target``: direct when it is a neighbour with an up link, else to every
        follower (our reconstruction of "forward to optimal DG")."""
        if m.target in self.up:
            self._transmit(replace(m, src=self.id, dst=m.target), forwarded)
            return
        hops = [f for f in self.followers if f in self.up and f != m.src]
        for f in hops:
            self._transmit(replace(m, src=self.id, dst=f), forwarded)
        if not hops:
            self.undeliverable[m.LABEL] += 1
            self._note(f"type {m.MTYPE} for DG{m.target}: no route")

    def _route_up(self, m, forwarded: bool) -> None:
        """Type 9 up the ``following`` chain to the leader; held until attached (hardened)."""
        if self.following and self.following in self.up:
            self._transmit(replace(m, src=self.id, dst=self.following), forwarded)
        elif self.hard:
            self.pending_up.append(m)
        else:
            self.undeliverable[m.LABEL] += 1

    def _announce(self) -> None:
        self._send(
            Announce,
            BROADCAST,
            capacity_pu=self.capacity,
            candidate=self.eligible(),
            rooted=self.rooted,
            orphan_s=self.orphan_s(),
        )
        self.t_next_rb = self.t + self.p.t_rb_s

    def _to_dso(self, m) -> None:
        self._dso_out.append(m)
        self.sent_dso[m.LABEL] += 1

    def _dso_msg(self, cls, **payload):
        self.d_seq += 1
        return cls(self.t, self.d_seq, **payload)

    # -- graph operations ------------------------------------------------------------------

    def _attach(self, j: int) -> None:
        self.following = j
        self.t_attach = self.t
        self._graph()
        self._send(IFollow, j)

    def _accept(self, j: int) -> None:
        self.followers.append(j)
        self._graph()
        self._note(f"DG{j} follows me")
        if self.hard:
            c = self.cache.get(j)
            self.cache[j] = _Cached(c.capacity_pu if c else self.capacity, c.candidate if c else False, True)
            self._rooted_notice(j)
        if self.token and self.round_due is None:  # a new DG has joined next to me (Section 6.3)
            self.round_due = self.t + self.p.t_join_s

    def _rooted_notice(self, j: int) -> None:
        d = self.own_data if self.phase == Phase.CONNECTED and self.own_data is not None else self.held_data
        if d is None:
            vals = dict(omega=0.0, mp_p=0.0, nq_q=0.0, v=0.0, valid=False)
            seq = 0
        else:
            vals = dict(omega=d.omega, mp_p=d.mp_p, nq_q=d.nq_q, v=d.v, valid=True)
            seq = d.seq
        m = ControlData(
            self.id, j, self.id, seq, self.t, connected=self.phase == Phase.CONNECTED, rooted=self.rooted, **vals
        )
        self._transmit(m)

    def _detach(self, reason: str) -> None:
        """H4: leave the chain; tell my followers; re-broadcast (H2)."""
        self._note(f"detached from DG{self.following}: {reason}")
        self.following = NOBODY
        self.rooted = self.is_leader
        self.t_attach = None
        self.held_data = None
        for f in self.followers:
            self._send(Reject, f, reason="upstream detached")
        self.followers = []
        self.invites.clear()
        self.t_orphan0 = self.t
        self._graph()
        if not self.is_leader:
            self._announce()

    def _became_rooted(self) -> None:
        self.rooted = True
        self.t_attach = None
        self.t_orphan0 = None
        self._note(f"rooted through DG{self.following}")
        pend, self.pending_up = self.pending_up, []
        for m in pend:
            self._route_up(m, m.origin != self.id)

    def _lost_link(self, j: int) -> None:
        self.invites.pop(j, None)
        self.cache.pop(j, None)
        if j == self.following:
            self._detach(f"link to DG{j} lost")
        if j in self.followers:
            self.followers.remove(j)
            self._graph()
            self._note(f"link to follower DG{j} lost")
        if self.rnd is not None and j in self.rnd.waiting:
            self.rnd.waiting.discard(j)
            if not self.rnd.waiting:
                self._finalise()

    # -- message handlers ------------------------------------------------------------------

    def _on_announce(self, m: Announce) -> None:
        self.cache[m.src] = _Cached(m.capacity_pu, m.candidate, m.rooted)
        if not self.hard:  # Alg. 2 line 2 / Alg. 3 line 5: a new DG and I have no follower
            if not self.followers:
                self._invite(m.src, False)
            return
        if m.src in self.followers:  # my follower says it is not attached: it gave up on me
            self.followers.remove(m.src)
            self._graph()
        if m.rooted or m.src == self.following or not self.rooted or m.src in self.invites:
            return  # H1
        free = not self.followers and not any(not b for _, b in self.invites.values())
        adopt = self.p.t_branch_s is not None and m.orphan_s >= self.p.t_branch_s - _T_EPS
        if free or adopt:
            self._invite(m.src, not free)

    def _invite(self, j: int, adoption: bool) -> None:
        cls = LeaderFollowMe if self.is_leader and self.p.leader_invite == 3 else FollowMe
        if self._send(cls, j):
            self.invites[j] = (self.t, adoption)
            if adoption:
                self._note(f"H8: inviting orphan DG{j} as an extra follower")

    def _on_control_data(self, m: ControlData) -> None:
        if m.src != self.following:
            self.dropped[m.LABEL] += 1
            return
        c = self.cache.get(m.src)
        if c is not None:  # what my in-neighbour says of itself
            self.cache[m.src] = c._replace(candidate=c.candidate and not m.connected, rooted=m.rooted)
        if self.hard and m.rooted and not self.rooted:
            self._became_rooted()
        if not m.valid:
            return
        self.held_data = m
        self._reports.append(ConsensusReport(self.names[m.src - 1], m.seq, m.omega, m.mp_p, m.nq_q, m.v))
        if self.phase != Phase.CONNECTED:  # relay (our reconstruction): a transparent repeater of the values;
            for f in self.followers:  # what the header says of the sender (connected, rooted) is the relay's own
                if f in self.up:
                    self._transmit(replace(m, src=self.id, dst=f, connected=False, rooted=self.rooted), True)

    def _on_follow_me(self, m: FollowMe) -> None:
        if self.is_leader:
            return  # Alg. 3 has no type-1 handler
        if self.following == NOBODY and m.src not in self.followers:  # Alg. 2 lines 8-9
            self._attach(m.src)

    def _on_leader_follow_me(self, m: LeaderFollowMe) -> None:
        if self.is_leader:
            return
        if self.following != NOBODY and self.following != m.src:  # Alg. 2 lines 18-19
            self._send(Reject, m.src, reason="I follow another DG")
        elif self.following == m.src:
            self._send(IFollow, m.src)  # repeated invitation: confirm again
        else:
            self._attach(m.src)  # Alg. 2 line 21

    def _on_i_follow(self, m: IFollow) -> None:
        j = m.src
        if self.hard:
            if j in self.followers:
                self._rooted_notice(j)  # a repeated confirmation: repeat the notice
                return
            inv = self.invites.pop(j, None)
            if self.rooted and inv is not None and j != self.following and (not self.followers or inv[1]):
                self._accept(j)
            else:
                why = "not invited" if inv is None else "occupied" if self.followers else "not attached"
                self._send(Reject, j, reason=why)
            return
        if self.is_leader:  # Alg. 3 lines 2-4 and 8-9: one follower only
            if not self.followers:
                self._accept(j)
            else:
                self._send(Reject, j, reason="one follower only")
        elif self.following != NOBODY and self.following != j:  # Alg. 2 lines 12-13
            self.followers = []
            self._accept(j)
        else:
            self._send(Reject, j, reason="you cannot follow me")  # Alg. 2 line 15

    def _on_unfollow(self, m: Unfollow) -> None:
        if self.hard:
            if m.src in self.followers:
                self.followers.remove(m.src)
                self._graph()
        elif self.followers:  # Alg. 2 line 24: sending = 0
            self.followers = []
            self._graph()

    def _on_reject(self, m: Reject) -> None:
        j = m.src
        if self.hard:
            self.invites.pop(j, None)
            if j == self.following:
                self._detach(f"DG{j}: {m.reason}")
            elif j in self.followers:
                self.followers.remove(j)
                self._graph()
            return
        if self.is_leader:
            return  # Alg. 3 has no type-5 handler
        if self.following == j:  # Alg. 2 lines 26-30 (sending is not cleared)
            self.following = NOBODY
            self._graph()
            self._note(f"rejected by DG{j} ({m.reason})")
            if self.followers:
                self._send(Reject, self.followers[0], reason="upstream detached")

    def _best_known(self, exclude: int) -> tuple[int, float]:
        cands = {self.id: self.capacity} if self.candidate() else {}
        for j, c in self.cache.items():
            if j != exclude and j in self.up and c.candidate and c.capacity_pu > 0 and (c.rooted or not self.hard):
                cands[j] = c.capacity_pu
        return _best(cands)

    def _on_startup_request(self, m: StartupRequest) -> None:
        k, c = self._best_known(m.src)  # Alg. 2 lines 33-35 (the leader answers too, see the docstring)
        self._send(
            StartupData,
            m.src,
            round_no=m.round_no,
            best_id=k,
            best_capacity_pu=c,
            sender_connected=self.phase == Phase.CONNECTED,
        )

    def _on_startup_data(self, m: StartupData) -> None:
        if m.round_no == 0:  # unsolicited: the sender is no longer a candidate
            c = self.cache.get(m.src)
            if c is not None:
                self.cache[m.src] = c._replace(candidate=m.best_id == m.src)
            return
        if self.is_leader and m.sender_connected and m.src not in self.connected_known:
            self.connected_known.add(m.src)
            self.starting.pop(m.src, None)
            if self.token_at == m.src:
                self.await_until = None
        r = self.rnd
        if r is None or m.round_no != r.no or m.src not in r.waiting:
            self.dropped[m.LABEL] += 1
            return
        r.waiting.discard(m.src)
        r.replies[m.src] = (m.best_id, m.best_capacity_pu)
        if not r.waiting:  # left == 0 (Alg. 2 line 37, Alg. 3 line 11)
            self._finalise()

    def _on_startup_order(self, m: StartupOrder) -> None:
        if not self._fresh(m):
            return
        if m.target != self.id:
            self._route_down(m, True)  # Alg. 2 line 44
        elif self.phase == Phase.IDLE and not self.is_leader and self.powered:
            self._select()  # Alg. 2 line 42
        else:
            self.dropped[m.LABEL] += 1
            self._note(f"start-up order ignored in phase {self.phase.name}")

    def _on_round_result(self, m: RoundResult) -> None:
        if not self._fresh(m):
            return
        if self.is_leader:
            self._result(m.best_id, m.best_capacity_pu, m.origin)
        else:
            self._route_up(m, True)

    def _on_grid_action_done(self, m: GridActionDone) -> None:
        if not self._fresh(m):
            return
        if m.target != self.id:
            self._route_down(m, True)
        elif self.token and self.phase == Phase.CONNECTED:
            if self.round_due is None:
                self.round_due = self.t + self.p.t_join_s
        else:
            self._note("grid action notice, but I do not hold the token")

    # DSO messages (leader)

    def _on_black_start(self, m: BlackStart) -> None:
        self.last_step = max(self.last_step, m.step)
        if not self.is_leader:
            return
        if self.started:  # repeated (a DSO restart or a nudge)
            if self.ramp_done:
                self._nudge(m.step)
            return
        self.started = True
        self.t_start = self.t
        self.phase = Phase.BLACK_START
        self.converter_on = self.close_req = True
        self.connected_known.add(self.id)
        self.detector.event(self.t)
        self._note("D1: black start, forced close, voltage ramp")

    def _on_grant(self, m: ConnectGrant) -> None:
        if not self.explicit:
            return
        if self.d2 is not None and self.d2.dg == m.dg:
            self.d2 = None
            self._order(m.dg)
        else:
            self.dropped[m.LABEL] += 1

    def _on_deny(self, m: ConnectDeny) -> None:
        if self.d2 is None or self.d2.dg != m.dg:
            self.dropped[m.LABEL] += 1
            return
        c = self.d2.capacity_pu
        self.d2 = None
        self._note(f"D4 for DG{m.dg}: {m.reason}")
        if m.reason.startswith("busy"):
            self.proposals[m.dg] = c
            self.d2_hold_until = self.t + self.p.t_dso_retry_s
        else:
            self.denied.add(m.dg)
            self._reclaim("permission denied")
            self.ready_due = True

    def _on_step_done(self, m: StepDone) -> None:
        new = m.step > self.last_step
        self.last_step = max(self.last_step, m.step)
        if new:
            self.denied.clear()
        self._nudge(m.step)

    def _nudge(self, step: int) -> None:
        """A grid action was done (D6), or the DSO repeats D1/D6 because it heard nothing: make sure a
        round runs, so that D2 or D5 follows."""
        self.ready_due = False
        if self.d2 is not None:
            self._to_dso(self.d2_msg())  # a nudge while a request is open: repeat it
            return
        if self.starting or not self.started:
            return  # the starting DG's round follows its connection
        if self.token_at == self.id:
            if self.round_due is None:
                self.round_due = self.t + self.p.t_join_s
        else:
            m10 = self._write(GridActionDone, NOBODY, step=step, target=self.token_at)
            self._seen[(m10.origin, m10.seq)] = None
            self._route_down(m10, False)
            if self.await_until is None:  # a repeated D6 does not re-arm the watchdog (H9)
                self.await_until = self.t + self.p.t_token_s

    def d2_msg(self) -> ConnectRequest:
        d = self.d2
        return ConnectRequest(self.t, d.seq, d.dg, d.capacity_pu)

    _HANDLERS = {
        Announce: _on_announce,
        ControlData: _on_control_data,
        FollowMe: _on_follow_me,
        IFollow: _on_i_follow,
        LeaderFollowMe: _on_leader_follow_me,
        Unfollow: _on_unfollow,
        Reject: _on_reject,
        StartupRequest: _on_startup_request,
        StartupData: _on_startup_data,
        StartupOrder: _on_startup_order,
        RoundResult: _on_round_result,
        GridActionDone: _on_grid_action_done,
        BlackStart: _on_black_start,
        ConnectGrant: _on_grant,
        ConnectDeny: _on_deny,
        StepDone: _on_step_done,
    }

    # -- rounds and leader logic -----------------------------------------------------------

    def _start_round(self) -> None:
        self.round_due = None
        self.round_no += 1
        targets = sorted(self.up)
        self.rnd = _Round(self.round_no, self.t, set(targets))
        self._note(f"round {self.round_no}: asking {', '.join(f'DG{j}' for j in targets) or 'nobody'}")
        for j in targets:
            self._send(StartupRequest, j, round_no=self.round_no)
        if not targets:
            self._finalise()

    def _finalise(self) -> None:
        r, self.rnd = self.rnd, None
        cands = {k: c for k, c in r.replies.values() if k and k != self.id}
        k, c = _best(cands)
        late = f" ({len(r.waiting)} without answer)" if r.waiting else ""
        self._note(f"round {r.no}: {'DG' + str(k) if k else 'no candidate'}{late}")
        if self.is_leader:
            self._result(k, c, self.id)
            return
        if k:
            self.token = False  # handed over: the chosen DG takes it when it connects
        if not self.explicit and k:
            m8 = self._write(StartupOrder, NOBODY, target=k)  # Alg. 2 line 38
            self._seen[(m8.origin, m8.seq)] = None
            self._route_down(m8, False)
        m9 = self._write(RoundResult, NOBODY, round_no=r.no, best_id=k, best_capacity_pu=c)
        self._seen[(m9.origin, m9.seq)] = None
        self._route_up(m9, False)

    def _order(self, k: int) -> None:
        self.starting[k] = self.t
        self.token_at = k
        self.token = False
        m8 = self._write(StartupOrder, NOBODY, target=k)
        self._seen[(m8.origin, m8.seq)] = None
        self._route_down(m8, False)
        self._note(f"start-up order for DG{k}")

    def _reclaim(self, why: str) -> None:
        if self.token_at != self.id:
            self._note(f"H9: token back from DG{self.token_at} ({why})")
        self.token_at = self.id
        self.token = True
        self.await_until = None
        if self.round_due is None:
            self.round_due = self.t

    def _result(self, k: int, c: float, origin: int) -> None:
        """A round's result at the leader (its own or a type 9)."""
        if origin != self.id:
            self.connected_known.add(origin)
            self.starting.pop(origin, None)
            self.lost.discard(origin)
            if origin == self.token_at:
                self.await_until = None
        if k and (self._spoken_for(k) or k == self.id):
            k = NOBODY
        if not self.explicit:
            if k:
                if origin == self.id:
                    self._order(k)
                else:
                    self.starting[k], self.token_at = self.t, k
                self._to_dso(self._dso_msg(ConnectRequest, dg=k, capacity_pu=c))  # a notice
            else:
                self.ready_due = True
            return
        if k:
            self.proposals[k] = c
        self.ready_due = True

    def _spoken_for(self, k: int) -> bool:
        """DG ``k`` is connected, ordered to start or refused by the DSO: no candidate any more."""
        return k in self.connected_known or k in self.starting or k in self.denied

    def _settled(self) -> bool:
        """Steady after the ramp, and no round running or due: what D5 waits for."""
        return self.steady and self.ramp_done and self.rnd is None and self.round_due is None

    def _leader_tick(self) -> None:
        """The leader's period after its phase's: the H9 watchdogs, then the DSO's permission (D2)
        or, with implicit permission, D5 once every ordered DG has reported."""
        self._watch_token()
        if self.explicit:
            self._ask_permission()
        elif self.ready_due and not self.starting and self._settled():
            self._ready()

    def _watch_token(self) -> None:
        """H9: a DG ordered to start that does not report within T_token is lost; the token comes
        back when its holder does not report or the grid-action notice goes unanswered."""
        t, p = self.t, self.p
        for k, t0 in list(self.starting.items()):
            if t - t0 >= p.t_token_s - _T_EPS:
                del self.starting[k]
                self.lost.add(k)
                self._note(f"H9: DG{k} did not report within {p.t_token_s:g} s")
                if self.token_at == k:
                    self._reclaim("no report")
        if self.await_until is not None and t >= self.await_until - _T_EPS:
            self._reclaim("no answer to the grid-action notice")

    def _ask_permission(self) -> None:
        """Explicit permission: repeat an unanswered D2, else ask for the best proposal once nobody
        is starting, else D5 when settled."""
        t = self.t
        if self.d2 is not None:
            if t - self.d2.t_sent >= self.p.t_dso_retry_s - _T_EPS:
                self.d2 = self.d2._replace(t_sent=t)
                self._to_dso(self.d2_msg())
            return
        for k in [k for k in self.proposals if self._spoken_for(k)]:
            del self.proposals[k]
        if self.starting:
            return
        if self.proposals and t >= self.d2_hold_until - _T_EPS:
            k, c = _best(self.proposals)
            del self.proposals[k]
            self.d_seq += 1
            self.d2 = _Pending(k, c, self.d_seq, t)
            self._to_dso(self.d2_msg())
            self._note(f"D2: asking the DSO to connect DG{k}")
            return
        if self.ready_due and not self.proposals and self._settled():
            self._ready()

    def _ready(self) -> None:
        self.ready_due = False
        self._to_dso(self._dso_msg(Ready, step=self.last_step, connected=tuple(sorted(self.connected_known))))
        self._note("D5: ready")

    def _rounds(self) -> None:
        t = self.t
        if self.rnd is not None:
            r = self.rnd
            if self.hard and t - r.t0 >= self.p.t_reply_s - _T_EPS:  # H5
                if r.asked_again:
                    self._finalise()
                else:  # ours: ask the silent neighbours once more before giving up on them
                    r.asked_again, r.t0 = True, t
                    for j in sorted(r.waiting):
                        self._send(StartupRequest, j, round_no=r.no)
            return
        if not (self.token and self.round_due is not None and t >= self.round_due - _T_EPS and self.steady):
            return
        if (self.is_leader and not self.ramp_done) or (not self.is_leader and self.phase != Phase.CONNECTED):
            return
        self._start_round()

    # -- lifecycle -------------------------------------------------------------------------

    def _select(self) -> None:
        self.phase = Phase.SELECTED
        self.t_sel = self.t
        self.converter_on = True
        self.e_ref = 0.0
        self._note("selected: converter on, contactor open")
        self._send(StartupData, BROADCAST, round_no=0, best_id=NOBODY, best_capacity_pu=0.0, sender_connected=False)

    def _power(self, meas: BlackStartReading) -> bool:
        """Track the link-up rule's "powered"; True when the DG has just been powered."""
        if self.is_leader:
            return False
        on = meas.v_pcc > self.p.v_powered_pu
        if on and not self.powered:
            self.powered = True
            if self.phase == Phase.UNPOWERED:
                self.phase = Phase.IDLE
            self.t_orphan0 = self.t if not self.following else None
            self.detector.clear()
            self.detector.event(self.t)
            self._note(f"powered (v_PCC = {meas.v_pcc:.3f} pu)")
            return True
        if not on and self.powered:
            self.powered = False
            self.up = frozenset()
            self._note("communications lost (v_PCC <= threshold)")
            if self.phase != Phase.CONNECTED:
                self.following, self.followers, self.rooted = NOBODY, [], False
                self.invites.clear()
                self.cache.clear()
                self.rnd, self.round_due, self.pending_up = None, None, []
                self.phase = Phase.UNPOWERED
                self.converter_on = self.close_req = False
                self.e_ref, self.d_omega, self.d_v = None, 0.0, 0.0
                self.sync.active = False
                self._graph()
        return False

    def _connect(self) -> None:
        self._transfer = self.sync.transfer()
        self.d_omega = self.d_v = 0.0
        self.phase = Phase.CONNECTED
        self.t_connected = self.t
        self.token = True
        if self.round_due is None:
            self.round_due = self.t  # Alg. 1 line 6: wait for psi < 1, then ask the neighbours
        self.detector.event(self.t)
        self._note("connected (contactor closed); token")

    # -- the phases (Algorithm 1): what each does by the period ----------------------------

    def _rest(self, dt: float, meas: BlackStartReading) -> None:
        """UNPOWERED, IDLE, CONNECTED: nothing by the period (messages and timers move them on)."""

    def _black_start(self, dt: float, meas: BlackStartReading) -> None:
        """BLACK_START, the leader after D1: the voltage ramp 0 -> v_ref onto the dead segment,
        then CONNECTED and the first round once psi < 1 (Alg. 1 line 2)."""
        t, p = self.t, self.p
        if t - self.t_start >= p.t_ramp_s - _T_EPS:
            self.e_ref = None
            self.ramp_done = True
            self.phase = Phase.CONNECTED
            self.t_connected = t
            if self.round_due is None:
                self.round_due = t
            self._note("ramp done")
        else:
            self.e_ref = p.v_ref * max(0.0, (t - self.t_start) / p.t_ramp_s)

    def _start_up(self, dt: float, meas: BlackStartReading) -> None:
        """SELECTED: the converter's voltage ramped 0 -> v_PCC with the contactor open, then
        SYNCING from this very period."""
        t, p = self.t, self.p.sync
        r = 1.0 if p.t_start_ramp_s <= 0 else (t - self.t_sel) / p.t_start_ramp_s
        if r >= 1.0 - _T_EPS:
            self.phase = Phase.SYNCING
            self.t_sync = t
            self.e_ref = None
            self.sync.start(meas.v_pcc, self.p.v_ref)
            self._note("synchronising (6.4)-(6.6)")
            self._synchronise(dt, meas)
        else:
            self.e_ref = max(0.0, r) * meas.v_pcc

    def _synchronise(self, dt: float, meas: BlackStartReading) -> None:
        """SYNCING: the PIs (6.4)-(6.5) until (6.6) has held for tau_sync, then the closing request;
        CONNECTED once the plant reports the contactor closed."""
        if meas.contactor_closed:
            self._connect()
            return
        st = self.sync.update(self.t, dt, meas.v_pcc, meas.theta_pcc, meas.v_own, meas.theta_own)
        self.last_sync = st
        self.d_omega, self.d_v = st.d_omega, st.d_v
        if st.ready and not self.close_req:
            self.close_req = True
            self._note(
                f"(6.6) held for {st.held_s:.2f} s: closing (|dtheta| = {abs(st.theta_err):.4f} rad, "
                f"|dv| = {abs(st.v_err):.4f} pu, {self.sync.restarts} restarts)"
            )

    _PHASES: dict[Phase, Callable[[BlackStartAgent, float, BlackStartReading], None]] = {
        Phase.UNPOWERED: _rest,
        Phase.IDLE: _rest,
        Phase.SELECTED: _start_up,
        Phase.SYNCING: _synchronise,
        Phase.CONNECTED: _rest,
        Phase.BLACK_START: _black_start,
    }

    # -- the period ------------------------------------------------------------------------

    def step(
        self,
        t: float,
        meas: BlackStartReading,
        inbox: Iterable = (),
        links_up: Iterable[int] | None = None,
        secondary=None,
    ) -> StepOutput:
        """One control period (above). The order is part of the protocol: a follower's phase acts
        before (6.1) sees the period (closing its contactor is a switching event), the leader's after
        the round check (its first round waits for the period after its ramp)."""
        dt = 0.0 if self.t == -math.inf else max(0.0, t - self.t)
        self.t = t
        self._out, self._dso_out, self._reports = [], [], []
        self._transfer = (0.0, 0.0)
        fresh = self._power(meas)
        if self.powered:
            self._links(links_up)
            if fresh:
                self._announce()  # Section 6.3: a type-0 broadcast as soon as v_PCC > 0.5 pu
            self._receive(inbox)
            self._timers()
        if not self.is_leader:
            self._PHASES[self.phase](self, dt, meas)
        if self.powered:
            v = meas.v_own if meas.contactor_closed else meas.v_pcc
            self.steady = self.detector.update(t, v, meas.omega)
            self._rounds()
            if self.is_leader:
                self._PHASES[self.phase](self, dt, meas)
                self._leader_tick()
            if secondary is not None:
                self._data(secondary)
        return StepOutput(
            tuple(self._out),
            tuple(self._dso_out),
            self._actions(),
            tuple(self._reports),
            self.phase,
            self.graph_version,
        )

    def _links(self, links_up: Iterable[int] | None) -> None:
        """The neighbours whose link is up now (None: all); a lost one is a type 4 or 5 (hardened)."""
        up = self.nbrs if links_up is None else self.nbrs & frozenset(links_up)
        lost, self.up = self.up - up, up
        for j in sorted(lost):
            if self.hard:
                self._lost_link(j)
            else:
                self.cache.pop(j, None)

    def _receive(self, inbox: Iterable) -> None:
        """Every message of the period to its type's handler, in the H3 order when hardened."""
        msgs = list(inbox)
        if self.hard and self.p.h3_order:
            msgs.sort(key=_order_key)
        for m in msgs:
            self.received[m.LABEL] += 1
            self._HANDLERS[type(m)](self, m)

    def _actions(self) -> Actions:
        return Actions(
            self.converter_on,
            self.close_req,
            self.is_leader and self.close_req,
            self.e_ref,
            self.d_omega,
            self.d_v,
            self._transfer[0],
            self._transfer[1],
            self.phase == Phase.CONNECTED and (self.ramp_done or not self.is_leader),
            self.pinning(),
        )

    def _data(self, b) -> None:
        if self.phase != Phase.CONNECTED or not self.powered:
            return
        self.own_data = b
        for f in self.followers:
            if f in self.up:
                self._transmit(
                    ControlData(
                        self.id, f, self.id, b.seq, self.t, b.omega, b.mp_p, b.nq_q, b.v, True, self.rooted, True
                    )
                )

    def control_data(self, secondary) -> tuple:
        """The type-0 unicasts of the secondary law's broadcast of this period (seq, omega, mp_p,
        nq_q, v) to every follower with an up link, once connected. For a caller that steps the
        secondary law with this period's reports (``StepOutput.reports``): call after :meth:`step`."""
        self._out = []
        self._data(secondary)
        return tuple(self._out)

    def _timers(self) -> None:
        t, p = self.t, self.p
        if not self.hard:
            return
        for j, (t0, _) in list(self.invites.items()):
            if t - t0 >= p.t_reply_s - _T_EPS:
                del self.invites[j]
        if (
            self.following
            and not self.rooted
            and self.t_attach is not None
            and t - self.t_attach >= p.t_reply_s - _T_EPS
        ):
            self._note(f"attachment to DG{self.following} not confirmed: leaving it")
            self._send(Unfollow, self.following)
            self.following = NOBODY
            self.t_attach = None
            self._graph()
            self._announce()
        if not self.is_leader and not self.following and t >= self.t_next_rb - _T_EPS:
            self._announce()  # H2
