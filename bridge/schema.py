"""The JSON Schema of each message type as the MCAP carries it: an object schema at the top level
(the type's own definition inlined, the types it refers to under ``$defs``), each field described
with its unit in brackets (``FIELDS``), so that standard MCAP tools (Foxglove, ``mcap``) decode and
label every channel.

Units: ``[s]`` simulated time, ``[wall s]`` wall-clock time, ``[pu]`` on the case bases
(omega_b, V_base, S_base), ``[rad]``, ``[Hz]``, ``[MW]``, ``[$/MWh]``; ``[1]`` a pure number
(a count, an index, an ID, a ratio).
"""

from __future__ import annotations

import msgspec

SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"  # what msgspec.json.schema writes

# One description per field name, or per "Type.field" where the same name means something else.
FIELDS: dict[str, str] = {
    # headers
    "t": "simulated time of the message [s]",
    "seq": "control-period index k, t = k T_s [1]",
    "type": "message type (the tag of the tagged union)",
    "src": "the sender: a converter's name, or dso",
    "dst": "the receiver: a converter's name, or dso",
    "Hop.src": "agent ID of the sender [1]",
    "Hop.dst": "agent ID of the receiver, 0 broadcast [1]",
    "origin": "agent ID of the DG that first sent the message [1]",
    "dg": "the converter's name",
    "ConnectRequest.dg": "agent ID of the DG to start and connect [1]",
    "ConnectGrant.dg": "agent ID of the DG that may connect [1]",
    "ConnectDeny.dg": "agent ID of the DG that may not connect [1]",
    "Hop.seq": "the origin's message counter (a control-period index for ControlData) [1]",
    "DsoMessage.seq": "the sender's message counter (a repeat keeps it) [1]",
    "DsoMessage.t": "simulated time at the sender [s]",
    # Meas, SetPoint
    "freq": "omega_i, the droop frequency [pu]",
    "v": "|v_o|, the converter's output voltage magnitude [pu]",
    "p_f": "filtered active power P_i, the droop's input [pu]",
    "q_f": "filtered reactive power Q_i [pu]",
    "v_pcc": "|v_pcc|, the voltage magnitude at the converter's PCC [pu]",
    "theta_pcc": "PCC voltage angle against the 1 pu reference [rad]",
    "w_star": "frequency set point omega* in force [pu]",
    "e_star": "voltage set point E* (in force, or for the period after seq) [pu]",
    "m_p": "P-f droop gain m_P [pu]",
    "n_q": "Q-V droop gain n_Q [pu]",
    "in_service": "false once the converter has tripped",
    "theta_o": "angle of the converter's voltage v_o, in the frame of theta_pcc [rad]",
    "pcc_closed": "the converter's own PCC contactor is closed",
    "omega_star": "frequency set point omega* for the period after seq [pu]",
    "contactor": "black start: close (in synchronism) or force (onto a dead bus) the contactor, else null",
    # Consensus, ControlData, Incremental
    "omega": "omega_j, the sender's frequency [pu]",
    "mp_p": "m_Pj P_j [pu]",
    "nq_q": "n_Qj Q_j [pu]",
    "active": "false: the sender's converter is out of service; receivers drop the message",
    "dw_ref": "Delta omega^ref_j [pu]",
    "dw": "Delta omega_j = omega_j - omega^ref,T [pu]",
    "k_dp": "k_j Delta P_j (k^cost with cost-based sharing), or the relay value while clamped [pu]",
    "dv": "Delta |v_j|, the voltage change [pu]",
    "dq": "Delta Q_j [pu]",
    "dc": "dc_j of (2.96): the marginal cost on the upper branch [$/MWh], its inverse on the lower "
    "[MWh/$]; null without cost data",
    "sat": "0 free, +1 at P_max, -1 at P_min [1]",
    "leader": "the leader as the sender knows it",
    "epoch": "leader hand-overs so far (highest wins) [1]",
    # Dispatch, DispatchStatus
    "run": "dispatch run id (one run every [dispatch] period_s) [1]",
    "k": "dispatch iteration [1]",
    "Dispatch.k": "dispatch iteration of lam_v [1]",
    "DispatchStatus.k": "dispatch iterations done [1]",
    "sub": "relay sub-round within iteration k, 0 first [1]",
    "lam_v": "lambda_v, the incremental cost of (5.24) [$/MWh]",
    "last": "no further sub-round of iteration k follows from the sender",
    "quiet": "the sender's local convergence test held at iteration k - 1",
    "done": "the sender has stopped its dispatch run",
    "carry": "limits = carry: the sender's carry potential psi for (k, sub) [MW per unit link weight]",
    "p_mw": "P*_i(k), the dispatched active power [MW]",
    "converged": "the run ended by the convergence test",
    "sent": "dispatch messages sent in this run, retransmissions included [1]",
    # Pcc, CloseRequest, CloseReply, SyncStatus
    "theta_diff": "theta_g - theta_mg across the grid breaker, wrapped to (-pi, pi] (4.11) [rad]",
    "SyncStatus.theta_diff": "the newest PCC measurement's theta_g - theta_mg, null before one [rad]",
    "dfreq": "f_g - f_mg, the slip, null at first [pu]",
    "Pcc.dv": "|v_g| - |v_mg| across the grid breaker [pu]",
    "CloseRequest.dv": "|v_g| - |v_mg| when the leader decided [pu]",
    "p_pcc": "active power the microgrid exports at the PCC [pu]",
    "closed": "the breaker is closed",
    "Pcc.closed": "the grid breaker is closed",
    "id": "the leader's request number (a retry keeps it) [1]",
    "kind": "close or cancel_close",
    "target": "what the message is about",
    "CloseRequest.target": "the breaker: grid",
    "StartupOrder.target": "agent ID of the DG ordered to start [1]",
    "GridActionDone.target": "agent ID of the token holder as the leader knows it [1]",
    "BreakerCommand.target": "the switch: a DG name (its PCC switch), a line (10-11) or grid (main-grid PCC)",
    "reason": "why, in words",
    "dfreq_hz": "f_g - f_mg when the leader decided [Hz]",
    "held_s": "how long the closing conditions had held [s]",
    "ok": "the request was carried out",
    "text": "the answer or the event, in words",
    "state": "the sender's state",
    "SyncStatus.state": "SyncState: 0 islanded primary ... 5 power tracking (docs/resync.md) [1]",
    "DsoStatus.state": "INIT, ACTING, WAITING, ENDED or BLOCKED",
    "delta_omega": "the leader's PI contribution omega*_1 - omega*_1,0 [pu]",
    "note": "a mode change or a refusal, or null",
    # black start
    "capacity_pu": "available active-power capacity C_i [pu]",
    "candidate": "powered, not started, not connected, C_i > 0",
    "rooted": "the sender's chain of following ends at the leader",
    "orphan_s": "how long the sender has been powered without being attached [s]",
    "connected": "the sender's contactor is closed",
    "Ready.connected": "agent IDs of the DGs the leader knows to be connected [1]",
    "DsoStatus.connected": "agent IDs of the DGs the DSO knows to be connected [1]",
    "valid": "false: no values yet",
    "round_no": "the requester's selection-round counter [1]",
    "best_id": "agent ID of the best start-up candidate, 0 for none [1]",
    "best_capacity_pu": "its capacity C [pu]",
    "sender_connected": "the sender's contactor is closed",
    "step": "plan step [1]",
    "request_seq": "seq of the ConnectRequest answered [1]",
    "phase": "UNPOWERED, IDLE, SELECTED, SYNCING, CONNECTED or BLACK_START",
    "following": "the DG it follows (its in-neighbour), null for none",
    "followers": "the DGs that follow it",
    "token": "it runs the next selection round",
    "powered": "its communications work (v_PCC above the threshold)",
    "Clock.powered": "black start: the converters whose PCC voltage is above v_powered_pu, else null",
    "steady": "its end-of-transient test (6.1) holds",
    "notes": "what it did or noted, for the log",
    "next_step": "the plan step it executes next [1]",
    "steps_done": "when each plan step was done, null for not yet [s]",
    "ended": "the plan has ended",
    "not_restored": "agent IDs of energised DGs that never connected [1]",
    "blocked": "why the plan is blocked, empty if it is not",
    # Delivery, Tick, AgentOut
    "msgs": "the messages the sender sends for period seq, of every layer",
    "t_sent": "simulated time the sender sent the message [s]",
    "t_delivered": "simulated time the bridge delivered it [s]",
    "msg": "the message delivered",
    "Delivery.seq": "the period at whose start it is delivered (lockstep), 0 in realtime [1]",
    "Tick.seq": "control-period index k that may begin [1]",
    "n": "deliveries due by period seq (to the plant: their total) [1]",
    "dead": "the agents whose liveliness has ended by then",
    "up": "black start: the neighbours of dst whose link is up, else null",
    "switches": "black start: the plan's line switches, name -> closed, else null",
    "deliveries": "lockstep: the deliveries due to dst by period seq",
    # Clock, Profile
    "wall": "wall-clock time of the period's end [wall s since the Unix epoch]",
    "rtf": "real-time factor over the last second of wall time [1]",
    "deadline_misses": "realtime periods that ended after their deadline so far [1]",
    "rejected": "set points refused so far [1]",
    "late_max_s": "realtime: the worst lateness of a period end against its deadline [wall s]",
    "pcc": "the grid breaker's measurement of this period (cases with [sync]), else null",
    "bus": "bus numbers [1]",
    "Profile.v": "|V| per bus, in the order of bus [pu]",
    # links
    "delay_s": "link delay [s]",
    "jitter_s": "link jitter, uniform on [0, jitter_s] [s]",
    "loss": "probability that a message is lost [1]",
    "cut": "the link is cut",
    "delivered": "messages delivered so far [1]",
    "dropped": "messages dropped so far [1]",
    "LinkState.sent": "messages sent on the link so far [1]",
    "links": "every directed link and its counters",
    "change": "the change as its Event words it",
    "op": "the operation",
    "edges": "the [src, dst] pairs it applies to",
    "op_id": "the DSO's operation number: a repeat gets the first answer [1]",
    "source": "the process that wrote it",
    "level": "debug, info, warn or error",
    # the recorder's own channels
    "key": "the Zenoh key",
    "Alive.kind": "put (the token appeared) or delete (it vanished)",
    "error": "why the recorder could not index it",
    "payload": "the payload as UTF-8 text, undecodable bytes replaced",
}


def json_schema(kind: type) -> dict:
    """The JSON Schema of message type ``kind`` for its MCAP channel: ``{"type": "object",
    "properties": ..., "$defs": ...}``, every field described with its unit from ``FIELDS``."""
    schema = msgspec.json.schema(kind)
    defs = schema.pop("$defs")
    classes = _classes(msgspec.inspect.type_info(kind), {})
    for name, d in defs.items():
        # a field is looked up on the type, then on its bases (Announce.seq is Hop.seq), then by name
        owners = [c.__name__ for c in classes[name].__mro__ if issubclass(c, msgspec.Struct)]
        for field, prop in d["properties"].items():
            keys = [f"{o}.{field}" for o in owners] + [field]
            text = next((FIELDS[k] for k in keys if k in FIELDS), None)
            if text is not None:
                prop["description"] = text
    root = defs.pop(kind.__name__)
    return {"$schema": SCHEMA_DIALECT, **root, **({"$defs": defs} if defs else {})}


def _classes(info, found: dict[str, type]) -> dict[str, type]:
    """Every Struct type within the type ``info`` (msgspec.inspect), by name."""
    if isinstance(info, msgspec.inspect.StructType):
        if info.cls.__name__ in found:
            return found
        found[info.cls.__name__] = info.cls
    for value in msgspec.structs.asdict(info).values():
        for sub in value if isinstance(value, tuple) else (value,):
            if isinstance(sub, msgspec.inspect.Field):
                sub = sub.type
            if isinstance(sub, msgspec.inspect.Type):
                _classes(sub, found)
    return found
