"""Distributed black start of a 100 % grid-forming microgrid: the DG side (thesis Chapter 6, Section 6.3).

The DSO decides the order of the grid actions (closings of controllable line switches, ``dso.plan``);
the DGs decide among themselves which energised DG starts next, synchronise it and grow the
communication graph used by the consensus secondary control (Figure 6.1). This module holds, for one
DG, everything Algorithms 1-3 need, plus an offline discrete-event harness that runs the whole
procedure without the plant:

* the messages: the thesis's DG-to-DG types 0-8 (Section 6.3), our type 9 (a selection round's
  result, sent up to the leader) and type 10 (a grid action was done: run a round), and the DSO-leader
  messages D1-D6 (Figure 6.1 implies them; their names and fields are our reconstruction);
* :class:`SteadyStateDetector`: the end-of-transient test (6.1) with a hold window;
* :class:`SyncController`: the synchronisation PIs (6.4)-(6.5) and the closing check (6.6);
* :class:`BlackStartAgent`: the per-DG state of Algorithms 2 (follower) and 3 (leader), stepped once
  per control period with the DG's own measurements, the messages it received and the time;
* :class:`Feeder` and :class:`Harness`: the switch topology and an energisation model (a bus is live
  when closed line switches join it to a running converter whose contactor is closed), per-link
  delays, losses, agent deaths and DSO restarts.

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
it receives and the time. The DSO is :mod:`gridswarm.dso.plan`; the harness takes it structurally.
"""

from __future__ import annotations

import math
import random
from collections import Counter, deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import NamedTuple, Protocol

from msgspec import Struct
from msgspec.structs import replace

from gridswarm.agents.sync import pi_law, wrap_angle

_T_EPS = 1e-9  # [s] tolerance on time comparisons for t = k T_s in floating point
BROADCAST = 0  # destination 0: every neighbour whose link is up (Section 6.3, footnote)
NOBODY = 0  # "none" in following, sending, best_id
DSO_ID = -1  # the DSO as a message endpoint (harness logs, loss hooks)


# ----------------------------------------------------------------------------------------------
# Messages. DG-to-DG messages share a header:
#   src     sender of this hop (agent ID)
#   dst     receiver of this hop (agent ID; 0 = broadcast to every neighbour with an up link)
#   origin  the agent that wrote the message (differs from src once forwarded)
#   seq     origin's message counter; (origin, seq) identifies a message (duplicate suppression)
#   t       time the origin wrote it [s]
# ``MTYPE`` is the thesis's message type, ``LABEL`` the name used in the counters and logs.


class Hop(Struct, frozen=True, tag=True):
    """The header every DG-to-DG message starts with (above); each type adds its payload. Tagged by
    the type's class name on the wire."""

    src: int
    dst: int
    origin: int
    seq: int
    t: float


class Announce(Hop):
    """Type 0 broadcast: "a new DG" (Section 6.3). Sent as soon as v_PCC > 0.5 pu and, in the
    hardened protocol, every T_rb while the sender is not attached (H2)."""

    capacity_pu: float  # available active-power capacity C_i [pu of S_base]
    candidate: bool  # powered, not started, not connected, C_i > 0 (a start-up candidate once attached)
    rooted: bool  # the sender's chain of "following" ends at the leader
    orphan_s: float  # how long the sender has been powered without being attached [s] (H8)
    MTYPE = 0
    LABEL = "0b"


class ControlData(Hop):
    """Type 0 unicast: secondary-control data from j to its follower i (a_ij = 1), Section 6.3 and
    (2.68)-(2.76). A DG that is not connected relays its in-neighbour's values unchanged (our
    reconstruction, so that a follower of an unconnected DG still sees data rooted at the leader);
    the first one after an acceptance tells the new follower that it is rooted (H7). Its ``seq`` is
    the origin's control-period index (``SecondaryAgent``'s ``Broadcast.seq``)."""

    omega: float  # omega_j [pu]
    mp_p: float  # m_Pj P_j [pu]
    nq_q: float  # n_Qj Q_j [pu]
    v: float  # |v_oj| [pu]
    connected: bool  # the sender's contactor is closed
    rooted: bool  # the sender is attached to the leader (H7)
    valid: bool  # False: no values yet (a rooted notice from a DG that has none to relay)
    MTYPE = 0
    LABEL = "0u"


class FollowMe(Hop):
    """Type 1: "I want you to follow me" (an attached DG invites a newcomer)."""

    MTYPE = 1
    LABEL = "1"


class IFollow(Hop):
    """Type 2: "I confirm I follow you" (the sender sets following = dst)."""

    MTYPE = 2
    LABEL = "2"


class LeaderFollowMe(Hop):
    """Type 3: "follow me", and the sender confirms it is the leader."""

    MTYPE = 3
    LABEL = "3"


class Unfollow(Hop):
    """Type 4: "I no longer follow you"."""

    MTYPE = 4
    LABEL = "4"


class Reject(Hop):
    """Type 5: "stop following me" / "you cannot follow me" / "I cannot follow you"."""

    reason: str  # short text for the logs ("occupied", "upstream detached", ...)
    MTYPE = 5
    LABEL = "5"


class StartupRequest(Hop):
    """Type 6: request for the start-up data (available capacity) of dst and its neighbours."""

    round_no: int  # the requester's round counter (origin = requester)
    MTYPE = 6
    LABEL = "6"


class StartupData(Hop):
    """Type 7: start-up data: the best candidate the sender knows (itself or a neighbour).

    ``round_no`` 0 is an unsolicited update broadcast by a DG that stops being a candidate (it was
    ordered to start), so that its neighbours' caches do not name it again (our reconstruction)."""

    round_no: int
    best_id: int  # 0 = no candidate known
    best_capacity_pu: float  # its C [pu of S_base]
    sender_connected: bool  # the sender's contactor is closed (lets the leader learn it, H9)
    MTYPE = 7
    LABEL = "7"


class StartupOrder(Hop):
    """Type 8: start-up order for ``target``, forwarded hop by hop (direct when the target is a
    neighbour with an up link, else down the followers), duplicates suppressed by (origin, seq)."""

    target: int
    MTYPE = 8
    LABEL = "8"


class RoundResult(Hop):
    """Type 9 (ours): the result of a selection round, sent up the ``following`` chain to the
    leader, which asks the DSO's permission (D2). Its arrival also tells the leader that the origin
    has connected (only a connected token holder runs rounds)."""

    round_no: int
    best_id: int  # 0 = no candidate
    best_capacity_pu: float
    MTYPE = 9
    LABEL = "9"


class GridActionDone(Hop):
    """Type 10 (ours): the leader tells the token holder that the DSO did a grid action (D6), so
    the newly energised DGs are looked for ("the last DG to connect asks its neighbours")."""

    step: int  # the plan step the DSO executed
    target: int  # the token holder as the leader knows it
    MTYPE = 10
    LABEL = "10"


# DSO <-> leader (our reconstruction of the arrows of Figure 6.1). Header: t [s] at the sender,
# seq the sender's counter (a repeated message keeps its seq).


class DsoMessage(Struct, frozen=True, tag=True):
    """The header of the DSO-leader messages: ``t`` [s] at the sender, ``seq`` its counter."""

    t: float
    seq: int


class BlackStart(DsoMessage):
    """D1, DSO -> leader: the initial segment is configured; start the black start."""

    step: int  # the plan step just executed (0)
    LABEL = "D1"


class ConnectRequest(DsoMessage):
    """D2, leader -> DSO: permission to start and connect DG ``dg`` (or, with implicit permission,
    the notice that it was ordered)."""

    dg: int
    capacity_pu: float
    LABEL = "D2"


class ConnectGrant(DsoMessage):
    """D3, DSO -> leader: DG ``dg`` may connect."""

    dg: int
    request_seq: int  # the D2 answered
    LABEL = "D3"


class ConnectDeny(DsoMessage):
    """D4, DSO -> leader: DG ``dg`` may not connect; ``reason`` starting with "busy" means "ask
    again later"."""

    dg: int
    request_seq: int
    reason: str
    LABEL = "D4"


class Ready(DsoMessage):
    """D5, leader -> DSO: steady state, and no energised DG waiting to connect."""

    step: int  # the last plan step the leader has heard of (D1/D6), so a stale D5 is recognised
    connected: tuple[int, ...]  # the DGs the leader knows to be connected (itself included)
    LABEL = "D5"


class StepDone(DsoMessage):
    """D6, DSO -> leader: grid action (plan step ``step``) done. Repeated with the same step as a
    nudge when the DSO hears nothing for a while."""

    step: int
    LABEL = "D6"


DG_MESSAGES = (
    Announce,
    ControlData,
    FollowMe,
    IFollow,
    LeaderFollowMe,
    Unfollow,
    Reject,
    StartupRequest,
    StartupData,
    StartupOrder,
    RoundResult,
    GridActionDone,
)
DSO_MESSAGES = (BlackStart, ConnectRequest, ConnectGrant, ConnectDeny, Ready, StepDone)
LABELS = ("0b", "0u", "1", "2", "3", "4", "5", "6", "7", "8", "9", "10")
_H3 = {3: 0, 5: 1, 4: 2, 2: 3, 1: 4, 0: 5, 6: 6, 7: 7, 8: 8, 9: 9, 10: 10}  # H3 processing order
_D_ORDER = {"D1": 11, "D3": 12, "D4": 13, "D6": 14}


def _order_key(m) -> tuple:
    mt = getattr(m, "MTYPE", None)
    return (_H3[mt], m.src) if mt is not None else (_D_ORDER.get(m.LABEL, 20), 0)


# ----------------------------------------------------------------------------------------------
# Parameters


@dataclass(frozen=True)
class SteadyParams:
    """End of transient (6.1): psi_ss = A_v (v(t) - v(t - tau))^2 + A_w (w(t) - w(t - tau))^2 < 1.

    The thesis gives no values; ours: |dv| < 0.01 pu and |dw| < 1e-3 pu (0.05 Hz) over tau = 1 s.
    It lists the parameter roles in a mismatched order; we read tau as the duration, A_w as the
    frequency gain and A_v as the voltage gain. The hold window and the peak-to-peak check are ours
    (a two-point difference is blind to an oscillation whose period divides tau)."""

    a_v: float = 1e4  # [1/pu^2]
    a_w: float = 1e6  # [1/pu^2]
    tau_s: float = 1.0  # look-back of (6.1) [s]
    hold_s: float = 1.0  # psi must stay < 1 this long [s]
    after_event_s: float = 1.0  # and this long after the last known switching event [s]
    spread: bool = True  # also bound the peak-to-peak excursion over [t - tau, t] with the same gains


@dataclass(frozen=True)
class SyncCheckParams:
    """Synchronisation of a follower before it closes its contactor, (6.4)-(6.6). The thesis gives no
    values for Chapter 6; ours make a near-pi initial angle error give a ~1 Hz excursion (the
    "above 51 Hz" peaks of Figure 6.4). Chapter 4's K_PS, K_IS belong to another loop."""

    k_p_w: float = 2.0  # K_P,sync,w [(rad/s)/rad]
    k_i_w: float = 1.0  # K_I,sync,w [(rad/s^2)/rad]
    k_p_v: float = 0.5  # K_P,sync,v [pu/pu]
    k_i_v: float = 5.0  # K_I,sync,v [1/s]
    eps_v_pu: float = 0.01  # epsilon_v [pu]
    eps_theta_rad: float = math.radians(2.0)  # epsilon_theta [rad]
    tau_sync_s: float = 0.5  # tau_sync [s]
    t_start_ramp_s: float = 1.0  # follower start-up: output voltage ramped 0 -> v_PCC over this [s]

    @property
    def slip_bound_rad_s(self) -> float:
        """The thesis's (6.7): |w_grid - w_own| < epsilon_theta / tau_sync [rad/s]."""
        return self.eps_theta_rad / self.tau_sync_s

    @property
    def mean_slip_bound_rad_s(self) -> float:
        """What (6.6) actually bounds: the mean slip over tau_sync, 2 epsilon_theta / tau_sync (the
        angle may travel from -epsilon to +epsilon) [rad/s]."""
        return 2.0 * self.eps_theta_rad / self.tau_sync_s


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
# End of transient (6.1)


class _Extrema:
    """Running max and min of a sampled signal over a sliding time window (monotonic deques)."""

    def __init__(self):
        self.hi: deque = deque()
        self.lo: deque = deque()

    def clear(self):
        self.hi.clear()
        self.lo.clear()

    def push(self, t: float, x: float, t_from: float) -> tuple[float, float]:
        hi, lo = self.hi, self.lo
        while hi and hi[-1][1] <= x:
            hi.pop()
        hi.append((t, x))
        while lo and lo[-1][1] >= x:
            lo.pop()
        lo.append((t, x))
        while hi[0][0] < t_from - _T_EPS:
            hi.popleft()
        while lo[0][0] < t_from - _T_EPS:
            lo.popleft()
        return hi[0][1], lo[0][1]


class SteadyStateDetector:
    """Local end-of-transient test (6.1) on the agent's own voltage amplitude and frequency [pu].

    ``psi`` is (6.1) with the sample at t - tau (the newest sample not later than it); with
    ``spread`` the peak-to-peak excursions over [t - tau, t] are bounded with the same gains
    (psi_pp), and the index used is max(psi, psi_pp). Steady when that index has stayed < 1 for
    ``hold_s`` and ``after_event_s`` has passed since the last :meth:`event`. Not steady before tau
    of history exists. Works at any (also irregular) sampling."""

    def __init__(self, p: SteadyParams):
        self.p = p
        self.lag: deque = deque()
        self.v_ext = _Extrema()
        self.w_ext = _Extrema()
        self.t_event = -math.inf
        self.since: float | None = None
        self.psi = math.inf  # (6.1)
        self.psi_pp = math.inf  # peak-to-peak index
        self.steady = False

    def clear(self) -> None:
        """Forget the history (the signal was not measured, e.g. before power-up)."""
        self.lag.clear()
        self.v_ext.clear()
        self.w_ext.clear()
        self.since = None
        self.steady = False

    def event(self, t: float) -> None:
        """A switching event the agent knows of (its own contactor, its power-up): no steady state for
        ``after_event_s`` (the signals themselves decide after that)."""
        self.t_event = t
        self.steady = False

    def update(self, t: float, v: float, omega: float) -> bool:
        p = self.p
        lag = self.lag
        lag.append((t, v, omega))
        t_lag = t - p.tau_s
        while len(lag) > 1 and lag[1][0] <= t_lag + _T_EPS:
            lag.popleft()
        v_hi, v_lo = self.v_ext.push(t, v, t_lag)
        w_hi, w_lo = self.w_ext.push(t, omega, t_lag)
        if lag[0][0] <= t_lag + _T_EPS:
            _, v0, w0 = lag[0]
            self.psi = p.a_v * (v - v0) ** 2 + p.a_w * (omega - w0) ** 2
            self.psi_pp = p.a_v * (v_hi - v_lo) ** 2 + p.a_w * (w_hi - w_lo) ** 2
        else:
            self.psi = self.psi_pp = math.inf
        index = max(self.psi, self.psi_pp) if p.spread else self.psi
        if index < 1.0:
            if self.since is None:
                self.since = t
        else:
            self.since = None
        self.steady = (
            self.since is not None
            and t - self.since >= p.hold_s - _T_EPS
            and t - self.t_event >= p.after_event_s - _T_EPS
        )
        return self.steady


# ----------------------------------------------------------------------------------------------
# Synchronisation (6.4)-(6.6)


class SyncStatus(NamedTuple):
    d_omega: float  # PI term of (6.4) [pu of omega_base], added to the droop frequency
    d_v: float  # PI term of (6.5) [pu], added to the droop voltage
    theta_err: float  # theta_grid - theta_own wrapped to (-pi, pi] [rad]
    v_err: float  # v_grid - v_own [pu]
    ok: bool  # both inequalities of (6.6) hold now
    held_s: float  # since t_0 [s]
    ready: bool  # (6.6) has held for tau_sync: close the contactor


class SyncController:
    """The synchronisation PIs of (6.4)-(6.5) and the closing check (6.6) of one follower.

    Both voltages are local measurements at the two terminals of the DG's own contactor (the PCC or
    grid side and the converter side), so nothing is communicated (unlike Chapter 4). The v-PI
    integrator starts at v_grid - v_ref, so that the hand-over from the start-up ramp (which ends at
    v_grid) is bumpless; at closing, :meth:`transfer` gives the integrator outputs to add into the
    secondary states (our reconstruction of a bumpless transfer), after which the PIs stop. If
    either inequality of (6.6) breaks, the timer restarts (t_0 := the next instant both hold)."""

    def __init__(self, p: SyncCheckParams, omega_base: float):
        self.p = p
        self.omega_base = float(omega_base)
        self.x_w = 0.0  # [rad/s]
        self.x_v = 0.0  # [pu]
        self.t0: float | None = None
        self.restarts = 0
        self.active = False

    def start(self, v_grid: float, v_ref: float) -> None:
        self.x_w, self.x_v = 0.0, v_grid - v_ref
        self.t0, self.restarts, self.active = None, 0, True

    def update(
        self, t: float, dt: float, v_grid: float, theta_grid: float, v_own: float, theta_own: float
    ) -> SyncStatus:
        p = self.p
        e_th = wrap_angle(theta_grid - theta_own)
        e_v = v_grid - v_own
        u_w, dx_w = pi_law(self.x_w, e_th, p.k_p_w, p.k_i_w)
        u_v, dx_v = pi_law(self.x_v, e_v, p.k_p_v, p.k_i_v)
        self.x_w += dt * dx_w
        self.x_v += dt * dx_v
        ok = abs(e_v) < p.eps_v_pu and abs(e_th) < p.eps_theta_rad
        if ok:
            if self.t0 is None:
                self.t0 = t
            held = t - self.t0
        else:
            if self.t0 is not None:
                self.restarts += 1
            self.t0, held = None, 0.0
        return SyncStatus(u_w / self.omega_base, u_v, e_th, e_v, ok, held, ok and held >= p.tau_sync_s - _T_EPS)

    def transfer(self) -> tuple[float, float]:
        """(d omega*, d E*) [pu] to add into the secondary states at closing; stops the PIs."""
        out = (self.x_w / self.omega_base, self.x_v)
        self.x_w = self.x_v = 0.0
        self.t0, self.active = None, False
        return out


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
        if k and (k in self.connected_known or k in self.starting or k in self.denied or k == self.id):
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

    def _leader_tick(self) -> None:  # noqa: C901
        t, p = self.t, self.p
        if self.phase == Phase.BLACK_START:
            if t - self.t_start >= p.t_ramp_s - _T_EPS:
                self.e_ref = None
                self.ramp_done = True
                self.phase = Phase.CONNECTED
                self.t_connected = t
                if self.round_due is None:
                    self.round_due = t  # Alg. 1 line 2: wait for psi < 1, then the first round
                self._note("ramp done")
            else:
                self.e_ref = p.v_ref * max(0.0, (t - self.t_start) / p.t_ramp_s)
        for k, t0 in list(self.starting.items()):
            if t - t0 >= p.t_token_s - _T_EPS:
                del self.starting[k]
                self.lost.add(k)
                self._note(f"H9: DG{k} did not report within {p.t_token_s:g} s")
                if self.token_at == k:
                    self._reclaim("no report")
        if self.await_until is not None and t >= self.await_until - _T_EPS:
            self._reclaim("no answer to the grid-action notice")
        if not self.explicit:
            if (
                self.ready_due
                and not self.starting
                and self.steady
                and self.ramp_done
                and self.rnd is None
                and self.round_due is None
            ):
                self._ready()
            return
        if self.d2 is not None:
            if t - self.d2.t_sent >= p.t_dso_retry_s - _T_EPS:
                self.d2 = self.d2._replace(t_sent=t)
                self._to_dso(self.d2_msg())
            return
        for k in [k for k in self.proposals if k in self.connected_known or k in self.starting or k in self.denied]:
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
        if (
            self.ready_due
            and not self.proposals
            and self.steady
            and self.ramp_done
            and self.rnd is None
            and self.round_due is None
        ):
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

    def _lifecycle(self, dt: float, meas: BlackStartReading) -> None:
        if self.is_leader:
            return
        t, p = self.t, self.p.sync
        if self.phase == Phase.SELECTED:
            r = 1.0 if p.t_start_ramp_s <= 0 else (t - self.t_sel) / p.t_start_ramp_s
            if r >= 1.0 - _T_EPS:
                self.phase = Phase.SYNCING
                self.t_sync = t
                self.e_ref = None
                self.sync.start(meas.v_pcc, self.p.v_ref)
                self._note("synchronising (6.4)-(6.6)")
            else:
                self.e_ref = max(0.0, r) * meas.v_pcc
                return
        if self.phase == Phase.SYNCING:
            if meas.contactor_closed:
                self._connect()
                return
            st = self.sync.update(t, dt, meas.v_pcc, meas.theta_pcc, meas.v_own, meas.theta_own)
            self.last_sync = st
            self.d_omega, self.d_v = st.d_omega, st.d_v
            if st.ready and not self.close_req:
                self.close_req = True
                self._note(
                    f"(6.6) held for {st.held_s:.2f} s: closing (|dtheta| = {abs(st.theta_err):.4f} rad, "
                    f"|dv| = {abs(st.v_err):.4f} pu, {self.sync.restarts} restarts)"
                )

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

    # -- the period ------------------------------------------------------------------------

    def step(
        self,
        t: float,
        meas: BlackStartReading,
        inbox: Iterable = (),
        links_up: Iterable[int] | None = None,
        secondary=None,
    ) -> StepOutput:
        dt = 0.0 if self.t == -math.inf else max(0.0, t - self.t)
        self.t = t
        self._out, self._dso_out, self._reports = [], [], []
        self._transfer = (0.0, 0.0)
        fresh = self._power(meas)
        if self.powered:
            up = self.nbrs if links_up is None else self.nbrs & frozenset(links_up)
            lost, self.up = self.up - up, up
            for j in sorted(lost):
                if self.hard:
                    self._lost_link(j)
                else:
                    self.cache.pop(j, None)
            if fresh:
                self._announce()  # Section 6.3: a type-0 broadcast as soon as v_PCC > 0.5 pu
            msgs = list(inbox)
            if self.hard and self.p.h3_order:
                msgs.sort(key=_order_key)
            for m in msgs:
                self.received[m.LABEL] += 1
                self._HANDLERS[type(m)](self, m)
            self._timers()
        self._lifecycle(dt, meas)
        if self.powered:
            v = meas.v_own if meas.contactor_closed else meas.v_pcc
            self.steady = self.detector.update(t, v, meas.omega)
            self._rounds()
            if self.is_leader:
                self._leader_tick()
            if secondary is not None:
                self._data(secondary)
        a = Actions(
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
        return StepOutput(
            tuple(self._out), tuple(self._dso_out), a, tuple(self._reports), self.phase, self.graph_version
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


# ----------------------------------------------------------------------------------------------
# Offline harness: switch topology, energisation, per-link delays


class Feeder:
    """The switch topology of a feeder: buses (external IDs), branches (from, to, name "a-b") with
    their default state, each DG's PCC bus, and optional bus loads [kW, kVAr] for reports.

    :meth:`live` is the energisation model of the offline harness (the plant's job in a plant run): a
    bus is live when a path of closed branches joins it to the PCC of a source (a running converter
    with its contactor closed). The DSO uses the same reachability on its own topology."""

    def __init__(
        self,
        bus_ids: Iterable[int],
        branches: Iterable[tuple[int, int, str]],
        closed: Mapping[str, bool],
        dg_bus: Mapping[int, int],
        loads_kw: Mapping[int, tuple[float, float]] | None = None,
    ):
        self.bus_ids = tuple(int(b) for b in bus_ids)
        self.branches = tuple((int(a), int(b), str(n)) for a, b, n in branches)
        self.closed = {n: bool(closed.get(n, True)) for _, _, n in self.branches}
        self.dg_bus = {int(k): int(v) for k, v in dg_bus.items()}
        self.loads_kw = dict(loads_kw or {})
        self.names = {n for _, _, n in self.branches}
        self._adj: dict[int, list[tuple[int, str]]] = {b: [] for b in self.bus_ids}
        for a, b, n in self.branches:
            self._adj[a].append((b, n))
            self._adj[b].append((a, n))
        self._memo: dict = {}

    @classmethod
    def from_system(cls, system, open_switches: Iterable[str] = ()) -> Feeder:
        """From a :class:`gridswarm.plant.system.System`: ``net.br_from``/``br_to`` (indices into
        ``bus_ids``), ``br_names`` ("10-11"), ``br_closed``; DG k = the k-th converter of ``gfr``;
        ``open_switches`` are open whatever the case says (the state after the blackout)."""
        net = system.net
        ids = [int(b) for b in net.bus_ids]
        names = list(net.br_names) or [f"{ids[a]}-{ids[b]}" for a, b in zip(net.br_from, net.br_to)]
        shut = set(open_switches)
        unknown = shut - set(names)
        if unknown:
            raise KeyError(f"no such line switch: {', '.join(sorted(unknown))}")
        closed = {n: bool(c) and n not in shut for n, c in zip(names, net.br_closed)}
        dg_bus = {k + 1: ids[int(b)] for k, b in enumerate(system.gfr.bus)} if system.gfr is not None else {}
        loads: dict[int, tuple[float, float]] = {}
        if system.loads is not None:
            s_kw = system.bases.s_va / 1e3
            for b, p, q in zip(system.loads.bus, system.loads.p, system.loads.q):
                old = loads.get(ids[int(b)], (0.0, 0.0))
                loads[ids[int(b)]] = (old[0] + float(p) * s_kw, old[1] + float(q) * s_kw)
        return cls(ids, [(ids[a], ids[b], n) for a, b, n in zip(net.br_from, net.br_to, names)], closed, dg_bus, loads)

    def live(self, closed: Mapping[str, bool], sources: Iterable[int]) -> frozenset[int]:
        """Buses joined to a source bus by closed branches (``closed`` overrides the defaults)."""
        key = (tuple(sorted((n, bool(v)) for n, v in closed.items())), tuple(sorted(set(sources))))
        hit = self._memo.get(key)
        if hit is not None:
            return hit
        state = {**self.closed, **closed}
        seen = set(key[1])
        todo = list(seen)
        while todo:
            b = todo.pop()
            for nb, n in self._adj.get(b, ()):
                if nb not in seen and state.get(n, True):
                    seen.add(nb)
                    todo.append(nb)
        out = frozenset(seen)
        if len(self._memo) > 256:
            self._memo.clear()
        self._memo[key] = out
        return out

    def load_kw(self, buses: Iterable[int]) -> tuple[float, float]:
        """Nominal P [kW], Q [kVAr] of the loads at ``buses``."""
        p = q = 0.0
        for b in buses:
            lp, lq = self.loads_kw.get(b, (0.0, 0.0))
            p, q = p + lp, q + lq
        return p, q


class SwitchAck(NamedTuple):
    """The harness plant's answer to a switch operation (the fields the DSO reads)."""

    op_id: int
    switch: str
    ok: bool
    reason: str  # "" when operated; "already closed" when nothing had to be done; a refusal's reason
    operated: bool  # the switch physically changed state


class DsoLike(Protocol):
    def step(
        self, t: float, inbox: Iterable = (), switches: Mapping[str, bool] | None = None, replies: Iterable = ()
    ): ...


@dataclass
class HarnessConfig:
    """Offline run settings (time step, delays, impairments)."""

    dt: float = 0.05  # harness period [s]; delays are rounded to whole periods
    t_end: float = 300.0  # [s]
    delay_s: float = 0.1  # per DG-DG hop (Section 6.3: 100 ms on every link)
    dso_delay_s: float = 0.1  # DSO <-> leader
    plant_delay_s: float = 0.0  # DSO <-> switching service, each way
    shuffle_seed: int | None = None  # random order of same-instant deliveries; None: in send order
    power_offsets_s: Mapping[int, float] = field(default_factory=dict)  # extra power-up delay of a DG [s]
    theta0: float | Mapping[int, float] = -3.0  # a follower converter's angle at start vs the grid [rad]
    drop: Callable[[object, int, int, float], bool] | None = None  # (msg, src, dst, t) -> lose it (DSO = -1)
    drop_reply: Callable[[object], bool] | None = None  # lose a switching-service reply
    refuse: Callable[[object], str] | None = None  # a refusal reason for a switch request, "" to operate
    die: Mapping[int, float] = field(default_factory=dict)  # agent ID -> time it dies [s]
    dso_restarts: Sequence[float] = ()  # times at which the DSO is replaced by a fresh instance [s]
    stop_after_end_s: float | None = 5.0  # stop this long after the DSO ended; None: run to t_end


class DgTrace(NamedTuple):
    powered: float | None  # v_PCC first above the threshold [s]
    selected: float | None  # start-up order received [s]
    sync_start: float | None  # (6.4)-(6.5) on [s]
    connected: float | None  # contactor closed [s]
    sync_restarts: int  # (6.6) timer restarts
    f_max_hz: float  # highest own frequency while synchronising [Hz] (nominal if it never synchronised)
    f_min_hz: float  # lowest [Hz]


@dataclass
class HarnessResult:
    t_end: float
    agents: dict[int, BlackStartAgent]
    dso: object
    dg: dict[int, DgTrace]
    switch_times: dict[str, float]  # first time each switch closed [s]
    switch_operations: Counter  # physical operations per switch
    energised_kw: list[tuple[float, float, float]]  # (t, P kW, Q kVAr) after each switching
    messages: list[tuple[float, float, str, int, int]]  # (t sent, t delivered, label, src, dst) per delivery
    lost: Counter  # messages lost, by label (loss hook or link down at arrival)
    dso_ended_at: float | None
    dead: set[int]

    def connection_order(self) -> list[int]:
        done = [(tr.connected, k) for k, tr in self.dg.items() if tr.connected is not None]
        return [k for _, k in sorted(done)]

    def used_graph(self) -> list[tuple[int, int]]:
        """The used communication graph as (j, i) pairs, information flowing j -> i (a_ij = 1)."""
        return sorted((a.following, i) for i, a in self.agents.items() if a.following and i not in self.dead)

    def orphans(self) -> list[int]:
        """Living, powered DGs that the leader's data does not reach (no chain of ``following`` to it)."""
        out = []
        for i, a in self.agents.items():
            if a.is_leader or not a.powered or i in self.dead:
                continue
            j, hops = i, 0
            while j and not self.agents[j].is_leader and hops <= len(self.agents):
                j, hops = self.agents[j].following, hops + 1
            if not j or j in self.dead or not self.agents[j].is_leader:  # detached, cut or a cycle
                out.append(i)
        return out

    def spanning_tree(self) -> bool:
        return not self.orphans()

    def counts(self, what: str = "sent") -> dict[int, dict[str, int]]:
        """Per DG and label: "sent" (written), "forwarded", "tx" (link transmissions)."""
        return {i: dict(getattr(a, what)) for i, a in self.agents.items()}

    def totals(self, what: str = "sent") -> Counter:
        out: Counter = Counter()
        for a in self.agents.values():
            out.update(getattr(a, what))
        return out


class _Gear:
    """The harness's switching service: idempotent per op_id and per state."""

    def __init__(self, closed: dict[str, bool], refuse):
        self.closed = closed
        self.refuse = refuse
        self.replies: dict[int, SwitchAck] = {}
        self.operations: Counter = Counter()

    def handle(self, req) -> SwitchAck:
        old = self.replies.get(req.op_id)
        if old is not None:  # a repeated request: answer again, operate nothing
            return old._replace(operated=False, reason=old.reason or "repeated request")
        if req.switch not in self.closed:
            ack = SwitchAck(req.op_id, req.switch, False, "unknown switch", False)
        elif self.refuse is not None and (why := self.refuse(req)):
            ack = SwitchAck(req.op_id, req.switch, False, why, False)
        elif self.closed[req.switch] == bool(req.close):
            ack = SwitchAck(req.op_id, req.switch, True, "already " + ("closed" if req.close else "open"), False)
        else:
            self.closed[req.switch] = bool(req.close)
            self.operations[req.switch] += 1
            ack = SwitchAck(req.op_id, req.switch, True, "", True)
        if ack.ok:
            self.replies[req.op_id] = ack
        return ack


class Harness:
    """Runs N :class:`BlackStartAgent` and a DSO (anything with ``step(t, inbox, switches,
    replies)`` returning ``to_leader``, ``requests`` and ``ended``) over a :class:`Feeder`, with
    fixed per-hop delays, an ideal converter model (output voltage = its set point, angle the
    integral of the (6.4) term, frequency 1 pu once connected) and the link-up rule: a link is up
    when both ends are alive and powered (the leader always, a follower when v_PCC > threshold).
    ``make_dso`` builds a DSO (called again at each restart in ``config.dso_restarts``)."""

    def __init__(
        self,
        agents: Sequence[BlackStartAgent],
        make_dso: Callable[[], DsoLike],
        feeder: Feeder,
        edges: Iterable[tuple[int, int]],
        config: HarnessConfig | None = None,
        switches: Iterable[str] = (),
    ):
        self.agents = {a.id: a for a in agents}
        self.leader = next(a.id for a in agents if a.is_leader)
        self.make_dso = make_dso
        self.feeder = feeder
        self.cfg = config or HarnessConfig()
        self.nbrs: dict[int, set[int]] = {i: set() for i in self.agents}
        for a, b in edges:
            self.nbrs[a].add(b)
            self.nbrs[b].add(a)
        self.switches = tuple(switches)

    def run(self) -> HarnessResult:  # noqa: C901
        cfg, ag, feeder = self.cfg, self.agents, self.feeder
        dt = cfg.dt
        n_end = int(round(cfg.t_end / dt))
        hop = max(1, int(round(cfg.delay_s / dt)))
        dso_hop = max(0, int(round(cfg.dso_delay_s / dt)))
        plant_hop = max(0, int(round(cfg.plant_delay_s / dt)))
        rng = random.Random(cfg.shuffle_seed) if cfg.shuffle_seed is not None else None
        restarts = sorted(int(round(t / dt)) for t in cfg.dso_restarts)
        die = {i: int(round(t / dt)) for i, t in cfg.die.items()}
        closed = dict(feeder.closed)
        controllable = self.switches or tuple(sorted(n for n, c in closed.items() if not c))
        gear = _Gear(closed, cfg.refuse)
        dso = self.make_dso()
        queue: dict[int, list] = {}
        order = 0
        v_ref = next(iter(ag.values())).p.v_ref
        omega_b = next(iter(ag.values())).p.omega_base
        conv = {i: False for i in ag}
        cont = {i: False for i in ag}
        theta = {i: 0.0 for i in ag}
        v_conv = {i: 0.0 for i in ag}
        w_conv = {i: 1.0 for i in ag}
        live_since: dict[int, float] = {}
        f_b = omega_b / (2 * math.pi)
        trace = {
            i: dict(powered=None, selected=None, sync_start=None, connected=None, restarts=0, f_max=f_b, f_min=f_b)
            for i in ag
        }
        switch_times: dict[str, float] = {}
        energised: list[tuple[float, float, float]] = []
        messages: list[tuple[float, float, str, int, int]] = []
        lost: Counter = Counter()
        dead: set[int] = set()
        dso_end: float | None = None
        last_live: frozenset = frozenset()

        def put(k, kind, dst, msg, src):
            nonlocal order
            order += 1
            queue.setdefault(k, []).append((order, kind, dst, msg, src, k))

        t = 0.0
        for k in range(n_end + 1):
            t = k * dt
            while restarts and restarts[0] <= k:
                restarts.pop(0)
                dso = self.make_dso()
            for i, kd in die.items():
                if kd == k and i not in dead:
                    dead.add(i)
                    conv[i] = cont[i] = False
            items = queue.pop(k, [])
            if rng is not None:
                rng.shuffle(items)
            plant_reqs = [x for x in items if x[1] == "plant"]
            replies = [x[3] for x in items if x[1] == "reply"]
            for _, _, _, req, _, _ in plant_reqs:
                ack = gear.handle(req)
                if ack.operated and req.close and req.switch not in switch_times:
                    switch_times[req.switch] = t
                if cfg.drop_reply is not None and cfg.drop_reply(ack):
                    lost["reply"] += 1
                    continue
                if plant_hop == 0:
                    replies.append(ack)
                else:
                    put(k + plant_hop, "reply", DSO_ID, ack, DSO_ID)
            # energisation and measurements
            sources = [feeder.dg_bus[i] for i in ag if conv[i] and cont[i] and i not in dead]
            live = feeder.live({n: closed[n] for n in controllable}, sources)
            v_isl = max((v_conv[i] for i in ag if conv[i] and cont[i] and i not in dead), default=0.0)
            if live != last_live and sources:
                energised.append((t, *feeder.load_kw(live)))
            last_live = live
            readings, powered = {}, {}
            for i, a in ag.items():
                v_pcc = v_isl if feeder.dg_bus[i] in live else 0.0
                if v_pcc > a.p.v_powered_pu:  # a power-up offset holds v_PCC at the threshold a little longer
                    live_since.setdefault(i, t)
                    if t < live_since[i] + cfg.power_offsets_s.get(i, 0.0) - _T_EPS:
                        v_pcc = a.p.v_powered_pu
                else:
                    live_since.pop(i, None)
                running = conv[i] and i not in dead
                readings[i] = Measurement(
                    v_pcc,
                    0.0,
                    v_conv[i] if running else 0.0,
                    0.0 if cont[i] else theta[i],
                    w_conv[i] if running and not cont[i] else 1.0,
                    cont[i],
                )
                powered[i] = i not in dead and (a.is_leader or v_pcc > a.p.v_powered_pu)
            up = {i: {j for j in self.nbrs[i] if powered[i] and powered[j]} for i in ag}
            inbox: dict[int, list] = {i: [] for i in ag}
            dso_inbox = []
            for _, kind, dst, msg, src, _ in items:
                if kind == "dg":
                    if dst in dead or src not in up.get(dst, ()):
                        lost[msg.LABEL] += 1
                        continue
                    inbox[dst].append(msg)
                    messages.append((t - hop * dt, t, msg.LABEL, src, dst))
                elif kind == "to_leader":
                    if self.leader in dead:
                        continue
                    inbox[self.leader].append(msg)
                    messages.append((t - dso_hop * dt, t, msg.LABEL, DSO_ID, self.leader))
                elif kind == "to_dso":
                    dso_inbox.append(msg)
                    messages.append((t - dso_hop * dt, t, msg.LABEL, self.leader, DSO_ID))
            # DSO
            out = dso.step(t, dso_inbox, {n: closed[n] for n in controllable}, replies)
            for m in out.to_leader:
                if cfg.drop is not None and cfg.drop(m, DSO_ID, self.leader, t):
                    lost[m.LABEL] += 1
                    continue
                put(k + dso_hop, "to_leader", self.leader, m, DSO_ID)
            for req in out.requests:  # operated at the next period at the earliest
                put(k + max(1, plant_hop), "plant", DSO_ID, req, DSO_ID)
            if out.ended and dso_end is None:
                dso_end = t
            # agents
            for i, a in ag.items():
                if i in dead:
                    continue
                o = a.step(t, readings[i], inbox[i], up[i])
                for m in o.send:
                    dsts = sorted(up[i]) if m.dst == BROADCAST else [m.dst]
                    for j in dsts:
                        if cfg.drop is not None and cfg.drop(m, i, j, t):
                            lost[m.LABEL] += 1
                            continue
                        put(k + hop, "dg", j, m, i)
                for m in o.to_dso:
                    if cfg.drop is not None and cfg.drop(m, i, DSO_ID, t):
                        lost[m.LABEL] += 1
                        continue
                    put(k + dso_hop, "to_dso", DSO_ID, m, i)
                act = o.actions
                tr = trace[i]
                if powered[i] and tr["powered"] is None:
                    tr["powered"] = t
                if act.converter_on and not conv[i]:
                    theta[i] = (
                        0.0
                        if a.is_leader
                        else (cfg.theta0 if isinstance(cfg.theta0, (int, float)) else cfg.theta0.get(i, -3.0))
                    )
                conv[i] = act.converter_on
                if act.close_contactor and conv[i] and not cont[i]:
                    cont[i] = True
                    tr["connected"] = t
                if conv[i]:
                    base = act.e_ref if act.e_ref is not None else v_ref
                    v_conv[i] = base + (act.d_v if not cont[i] else 0.0)
                    if not cont[i]:
                        theta[i] = wrap_angle(theta[i] + omega_b * act.d_omega * dt)
                        w_conv[i] = 1.0 + act.d_omega
                        if o.phase == Phase.SYNCING:
                            tr["f_max"] = max(tr["f_max"], w_conv[i] * f_b)
                            tr["f_min"] = min(tr["f_min"], w_conv[i] * f_b)
                    else:
                        theta[i], w_conv[i] = 0.0, 1.0
                else:
                    v_conv[i] = 0.0
                if o.phase == Phase.SELECTED and tr["selected"] is None:
                    tr["selected"] = t
                if o.phase == Phase.SYNCING and tr["sync_start"] is None:
                    tr["sync_start"] = t
                tr["restarts"] = max(tr["restarts"], a.sync.restarts)
            if dso_end is not None and cfg.stop_after_end_s is not None and t >= dso_end + cfg.stop_after_end_s:
                break
        dg = {
            i: DgTrace(
                tr["powered"],
                tr["selected"],
                tr["sync_start"],
                tr["connected"],
                tr["restarts"],
                tr["f_max"],
                tr["f_min"],
            )
            for i, tr in trace.items()
        }
        return HarnessResult(
            t, dict(ag), dso, dg, switch_times, gear.operations, energised, messages, lost, dso_end, dead
        )
