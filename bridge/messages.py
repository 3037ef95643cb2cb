"""Every message of a run, defined once: wire format (JSON), validation, and MCAP JSON Schema
(``bridge/schema.py`` adds each field's description and unit).

Units: times in seconds of simulated time (``t``) unless named ``wall``; electrical quantities in
pu on the case bases; angles in rad. ``seq`` is the control-period index k (t = k T_s).
``decode(kind, payload)`` raises ``BadMessage`` naming the type and the field at fault; a process
counts and logs those and never passes them on.

The black start's DG-to-DG messages (types 0-10) and the DSO-leader messages D1-D6 are the very
structs of ``gridswarm.agents.blackstart_messages`` (agent IDs, not names, as in Section 6.3): the
protocol (layer 1) speaks them, so it defines them; the wire carries them unchanged in ``Payload``
and re-exports them, so that the rest of the wire and the roles find every message type here.
"""

from __future__ import annotations

import msgspec
from msgspec import Struct

# re-exported, as are the Structs: the routes and the roles read them here
from gridswarm.agents.blackstart_messages import BROADCAST as BROADCAST
from gridswarm.agents.blackstart_messages import DG_MESSAGES as DG_MESSAGES
from gridswarm.agents.blackstart_messages import DSO_MESSAGES as DSO_MESSAGES
from gridswarm.agents.blackstart_messages import (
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


class BadMessage(ValueError):
    pass


class Meas(Struct, frozen=True):
    """Plant -> agent i (key plant/meas/<dg>): converter i's measurements at t."""

    dg: str
    seq: int
    t: float
    freq: float  # omega_i, droop frequency [pu]
    v: float  # |v_o,i| [pu]
    p_f: float  # filtered P_i, the droop's input [pu]
    q_f: float  # filtered Q_i [pu]
    v_pcc: float  # |v_pcc| [pu]
    theta_pcc: float  # PCC voltage angle against the 1 pu reference [rad]
    w_star: float  # set points in force [pu]
    e_star: float
    m_p: float  # droop gains, so agents need no plant data [pu]
    n_q: float
    in_service: bool = True  # False once the converter has tripped
    theta_o: float = 0.0  # angle of the converter's own voltage v_o, same frame as theta_pcc [rad]
    pcc_closed: bool = True  # the converter's PCC breaker (its own contactor, Chapter 6) is closed


class SetPoint(Struct, frozen=True):
    """Agent i -> plant (key plant/cmd/<dg>): secondary set points for the period after ``seq``."""

    dg: str
    seq: int
    t: float
    omega_star: float  # [pu]
    e_star: float  # [pu]
    contactor: str | None = None  # black start: "close" (in synchronism) or "force" (onto a dead bus) its contactor


# -- what agents tell each other, carried by the bridge over the links (tagged: "type" on the wire)


class Consensus(Struct, frozen=True, tag=True):
    """Agent j's message to its out-neighbours (Figures 2.17, 2.18): the values of (2.68)-(2.76)."""

    src: str
    seq: int
    t: float  # send time
    omega: float  # omega_j [pu]
    mp_p: float  # m_Pj P_j [pu]
    nq_q: float  # n_Qj Q_j [pu]
    v: float  # |v_oj| [pu]
    active: bool = True  # False: the sender's converter is out of service; receivers drop it


class Incremental(Struct, frozen=True, tag=True):
    """Agent j's message in the incremental secondary of Section 2.8 ((2.80)-(2.83)); pu."""

    src: str
    seq: int
    t: float
    dw_ref: float  # Delta omega^ref_j
    dw: float  # Delta omega_j = omega_j - omega^ref,T
    k_dp: float  # k_j Delta P_j (k^cost with cost-based sharing), or the relay value while clamped
    dv: float  # Delta |v_j|
    dq: float  # Delta Q_j
    dc: float | None  # dc_j of (2.96), None without cost data
    sat: int  # 0, +1 / -1: the secondary P set point clamped at P_max / P_min
    leader: str  # the leader as j knows it
    epoch: int  # leader hand-overs so far (highest wins)
    active: bool = True


class Dispatch(Struct, frozen=True, tag=True):
    """Agent j's message in the consensus economic dispatch (5.24): only lambda_v,j of iteration k."""

    src: str
    run: int  # dispatch run id (one run every [dispatch] period_s)
    k: int  # iteration
    sub: int  # relay sub-round within iteration k (0 first)
    lam_v: float  # lambda_v,j(k) [$/MWh]
    last: bool = True  # no further sub-round of iteration k follows from j
    sat: int = 0  # 0 free, +1 at P_max, -1 at P_min
    quiet: bool = False  # j's local convergence test held at iteration k - 1
    done: bool = False  # j has stopped: its receivers leave it out of (5.22), (5.24) from now on
    carry: float = 0.0  # limits = "carry": j's carry potential psi for (k, sub) [MW per unit link weight]


class Pcc(Struct, frozen=True, tag=True):
    """The PCC measurement unit at the grid breaker -> the sync leader (Section 4.2.1), through its
    own link: the two sides of the open (or closed) breaker at ``t``."""

    t: float  # measurement time [s]
    theta_diff: float  # theta_g - theta_mg wrapped to (-pi, pi] [rad] (4.11)
    dfreq: float | None  # f_g - f_mg [pu of f_b] (the slip, from theta_diff over one period); None at first
    dv: float  # |v_g| - |v_mg| [pu]
    p_pcc: float  # active power the microgrid exports at the PCC [pu]
    closed: bool  # the grid breaker is closed


class CloseRequest(Struct, frozen=True, tag=True):
    """The sync leader -> the DSO: close (or cancel the close of) the grid breaker, and why."""

    src: str
    id: int  # request number of the leader (a retry of the same request keeps it)
    t: float  # [s]
    kind: str  # "close" or "cancel_close"
    target: str  # the breaker, "grid"
    reason: str
    theta_diff: float  # [rad] when the leader decided
    dfreq_hz: float  # f_g - f_mg [Hz]
    dv: float  # [pu]
    held_s: float  # how long the closing conditions had held [s]


class CloseReply(Struct, frozen=True, tag=True):
    """The DSO -> the sync leader: what became of request ``id`` (the plant's answer when it was
    carried out, or the DSO's refusal)."""

    src: str
    id: int
    t: float
    ok: bool
    text: str


Payload = (
    Consensus
    | Incremental
    | Dispatch
    | Pcc
    | CloseRequest
    | CloseReply
    | Announce
    | ControlData
    | FollowMe
    | IFollow
    | LeaderFollowMe
    | Unfollow
    | Reject
    | StartupRequest
    | StartupData
    | StartupOrder
    | RoundResult
    | GridActionDone
    | BlackStart
    | ConnectRequest
    | ConnectGrant
    | ConnectDeny
    | Ready
    | StepDone
)


class AgentOut(Struct, frozen=True):
    """Agent -> bridge (key agent/<dg>/out), once per period: the messages it sends for period
    ``seq`` (each goes to the out-neighbours of its layer's graph)."""

    src: str
    seq: int
    t: float
    msgs: list[Payload] = []


class Delivery(Struct, frozen=True):
    """A message after the link's delay, bridge -> agent dst: realtime on key link/<src>/<dst>,
    lockstep in the dst's Tick of period ``seq``."""

    src: str
    dst: str
    seq: int  # the period at whose start it is delivered (lockstep) or 0 (realtime)
    t_sent: float
    t_delivered: float
    msg: Payload


class SyncStatus(Struct, frozen=True):
    """The sync leader -> all (key agent/<dg>/sync), every period: its mode and what it sees."""

    src: str
    t: float  # [s]
    state: int  # SyncState: 0 islanded primary ... 5 power tracking (docs/resync.md)
    theta_diff: float | None  # the newest PCC measurement's angle difference [rad], None before one
    delta_omega: float  # the leader's PI contribution omega*_1 - omega*_1,0 [pu]
    note: str | None = None  # a mode change or a refusal


class DispatchStatus(Struct, frozen=True):
    """Agent -> all (key agent/<dg>/dispatch): where its dispatch run stands, at every iteration
    it completes (at most once a period) and when it is done."""

    src: str
    t: float  # [s]
    run: int
    k: int  # iterations done
    p_mw: float  # P*_i(k) [MW]
    lam_v: float  # lambda_v,i(k) [$/MWh]
    sat: int
    done: bool
    converged: bool
    sent: int  # dispatch messages sent in this run (retransmissions included)


class BlackStartStatus(Struct, frozen=True):
    """Agent -> all (key agent/<dg>/blackstart) during a black start, whenever its protocol state
    changes or it notes something: where it stands in Algorithms 2-3 (docs/blackstart.md)."""

    src: str
    t: float  # [s]
    phase: str  # UNPOWERED, IDLE, SELECTED, SYNCING, CONNECTED, BLACK_START
    following: str | None  # the DG it follows (its in-neighbour, a_ij = 1), None for none
    followers: list[str]  # the DGs that follow it
    rooted: bool  # its chain of "following" ends at the leader
    token: bool  # it runs the next selection round
    powered: bool  # its communications work (v_PCC above the threshold; the leader always)
    steady: bool  # its end-of-transient test (6.1) holds
    notes: list[str] = []  # what it did this period, for the log


class DsoStatus(Struct, frozen=True):
    """The DSO -> all (key dso/status) during a black start, whenever its state changes or it notes
    something."""

    t: float  # [s]
    state: str  # INIT, ACTING, WAITING, ENDED, BLOCKED
    next_step: int  # the plan step it executes next
    steps_done: list[float | None]  # [s] when each plan step was done
    connected: list[int]  # agent IDs it knows to be connected
    ended: bool
    not_restored: list[int] = []  # energised DGs that never connected (at the end)
    blocked: str = ""  # why the plan is blocked
    notes: list[str] = []


class Tick(Struct, frozen=True):
    """Bridge -> agent dst (key bridge/tick/<dst>): period ``seq`` may begin. In lockstep it
    carries the ``n`` deliveries due to dst by period ``seq`` (one message a period instead of one
    per link and message; to the plant, ``n`` is their total and ``deliveries`` is empty);
    ``dead``: the agents whose liveliness the bridge has seen end by then. A lockstep agent takes
    its neighbours' liveness from here, not from its own liveliness events, so that every agent
    drops a dead neighbour in the same period. Lockstep only, except in a black start, where every
    period's tick also says which links are up (realtime too, with ``n`` = 0: realtime deliveries
    go on link/<src>/<dst>).

    Black start: ``up`` are the neighbours of dst whose link is up at t_k (both ends powered and
    in the run, Section 6.3); ``switches`` (to the DSO) the plan's line switches as the plant
    reports them at t_k (name -> closed)."""

    dst: str
    seq: int
    n: int
    dead: tuple[str, ...] = ()
    up: tuple[str, ...] | None = None
    switches: dict[str, bool] | None = None
    deliveries: list[Delivery] = []


class Clock(Struct, frozen=True):
    """Plant clock and health (key plant/clock), once per period."""

    seq: int
    t: float
    wall: float  # wall-clock time [s since the epoch]
    rtf: float  # real-time factor over the last second of wall time
    deadline_misses: int
    rejected: int  # set points refused so far
    late_max_s: float = 0.0  # realtime: the worst lateness of a period end against its deadline [wall s]
    done: bool = False  # the last Clock of a run that reached its end: the run is complete
    pcc: Pcc | None = None  # the grid breaker's measurement of this period (cases with [sync])
    powered: tuple[str, ...] | None = None  # black start: converters whose PCC is above v_powered_pu now
    switches: dict[str, bool] | None = None  # black start: the plan's line switches (name -> closed) now


class Profile(Struct, frozen=True):
    """Feeder voltage profile (key plant/profile), every profile period."""

    t: float
    bus: list[int]
    v: list[float]  # |V| per bus [pu]


class LinkState(Struct, frozen=True):
    src: str
    dst: str
    delay_s: float
    jitter_s: float
    loss: float
    cut: bool
    sent: int
    delivered: int
    dropped: int


class LinkStats(Struct, frozen=True):
    """Bridge -> all (key bridge/stats), about once a second of wall time and at the end."""

    t: float
    links: list[LinkState]


class LinkTable(Struct, frozen=True):
    """Bridge -> all (key bridge/links): every link right after a change (a scheduled
    [[links.event]] or an admin/links query), stamped with the sim time the bridge applied it at."""

    t: float
    change: str  # the change as its Event words it, e.g. "DG2->DG3, DG3->DG2: delay_s = 0.05"
    links: list[LinkState]


MAX_DELAY_S = 60.0  # [s] the longest delay or jitter a LinkCommand may set (the laws' periods are ms)


class LinkCommand(Struct, frozen=True):
    """Request to the bridge's queryable admin/links: op "set", "cut", "restore" or "show".
    ``edges`` are [src, dst] pairs (both directions listed for an undirected cut). In lockstep a
    change waits for the next period start; its Reply's ``t`` is that period's sim time."""

    op: str
    edges: list[list[str]] = []
    delay_s: float | None = None
    jitter_s: float | None = None
    loss: float | None = None


class BreakerCommand(Struct, frozen=True):
    """Request to the plant's queryable plant/breaker: open or close a switch."""

    target: str  # "DG4" (PCC switch), "10-11" (line), "grid" (main-grid PCC)
    closed: bool
    op_id: int | None = None  # the DSO's operation: a repeat gets the first answer and operates nothing


class Reply(Struct, frozen=True):
    """Answer of a queryable (admin/links, plant/breaker): ``t`` [s] is the sim time the request
    took effect at (a refusal: the sim time it was refused at)."""

    ok: bool
    text: str
    t: float = 0.0
    links: list[LinkState] = []


class Event(Struct, frozen=True):
    """Event log line (key events): what happened, from which process."""

    t: float
    source: str
    text: str
    level: str = "info"


class Control(Struct, frozen=True):
    """Launcher -> all (key control): "stop" ends every process cleanly."""

    op: str


TYPES: dict[str, type] = {
    c.__name__: c
    for c in (
        Meas,
        SetPoint,
        Consensus,
        Incremental,
        Dispatch,
        AgentOut,
        DispatchStatus,
        SyncStatus,
        BlackStartStatus,
        DsoStatus,
        Pcc,
        CloseRequest,
        CloseReply,
        Delivery,
        Tick,
        Clock,
        Profile,
        LinkState,
        LinkStats,
        LinkTable,
        LinkCommand,
        BreakerCommand,
        Reply,
        Event,
        Control,
    )
}
_ENC = msgspec.json.Encoder()
_DEC = {name: msgspec.json.Decoder(t) for name, t in TYPES.items()}


def encode(msg: Struct) -> bytes:
    return _ENC.encode(msg)


def decode(kind: type | str, payload: bytes):
    name = kind if isinstance(kind, str) else kind.__name__
    try:
        return _DEC[name].decode(payload)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise BadMessage(f"bad {name} message: {exc}") from None
