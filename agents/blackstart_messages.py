"""The black start's messages (thesis Section 6.3, Figure 6.1): what the DGs tell each other and
what the leader and the DSO exchange, one msgspec Struct per type.

* the thesis's DG-to-DG types 0-8, our type 9 (a selection round's result, sent up to the leader)
  and type 10 (a grid action was done: run a round);
* the DSO-leader messages D1-D6 (Figure 6.1 implies them; their names and fields are our
  reconstruction).

They are the protocol's vocabulary, so the laws that speak it (``agents.blackstart``,
``dso.plan``) and the wire (``bridge.messages``, which carries them unchanged) share this one
definition. Agent IDs are 1..N in the order of the case's converters (DG1 = 1); 0 means "nobody"
and, as a destination, "broadcast". Times in s, capacities in pu of S_base, frequencies and
voltages in pu. Layer 1: data only, no middleware, no process.
"""

from __future__ import annotations

from msgspec import Struct

BROADCAST = 0  # destination 0: every neighbour whose link is up (Section 6.3, footnote)
NOBODY = 0  # "none" in following, sending, best_id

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
