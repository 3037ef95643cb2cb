"""The DSO's side of the distributed black start (thesis Chapter 6, Section 6.3, left of Figure 6.1).

The DSO owns the topology and the restoration plan: an ordered list of grid actions, each a group of
controllable line switches to close (Table 6.3 for the case study: 10-11 and 20-21 with the leader's
black start at t = 0, then 30-31 at 50 s, 40-41 at 80 s, 8-51 at 150 s and 60-61 at 200 s). How the
plan is optimised is outside the thesis; :class:`Dso` executes it, grants or denies the leader's
requests to connect a DG (D2 -> D3/D4), waits for the end of the transients and declares the end of
the restoration. Two modes:

* ``scripted`` (reproduces Section 6.4): every step at its fixed time, whatever the DGs report; every
  request naming a planned DG that is not already connected is granted;
* ``events``: a step runs once the leader has reported ready (D5) after the previous one, no DG is
  synchronising (a granted DG has not reported yet: the switching would disturb the PCC voltage it is
  locking onto), and ``min_gap_s`` has passed since the last grid action. A request is granted when
  the DG's PCC is energised in the DSO's topology, the DG is in the plan and no switching is in
  progress (else D4 with the reason).

The DSO decides; it does not operate the plant. A switch operation is *requested*
(:class:`SwitchRequest`, with an ``op_id``), then *acknowledged* or *refused (reason)* by the
plant's switching service (any reply with ``op_id``, ``switch``, ``ok``, ``reason``). A request
without a reply is re-sent with the same ``op_id`` (the service answers a repeated ``op_id`` without
operating again), and a switch the plant reports closed counts as done, so a lost reply never
causes a second operation. A refusal is final for its ``op_id``; the DSO tries again with a new one
after ``retry_s``, and blocks the plan after ``max_attempts``. A restarted DSO resumes from the
plant's switch states: steps whose switches are all closed are done, it never re-closes or opens a
closed switch, and it re-sends D1 (and, past step 0, D6 for the last done step) so that the leader
reports again. The energisation test of the plant is not repeated here: the DSO only reasons on its
own topology (which DG PCCs are joined to the leader's bus by closed branches).

Messages D1-D6 are defined in :mod:`gridswarm.agents.blackstart_messages`, the topology in
:mod:`gridswarm.dso.feeder`. Layer 1: no middleware, no process.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple, Protocol

from msgspec.structs import replace

from gridswarm.agents.blackstart_messages import (
    BlackStart,
    ConnectDeny,
    ConnectGrant,
    ConnectRequest,
    Ready,
    StepDone,
)
from gridswarm.dso.feeder import Feeder

_T_EPS = 1e-9
MODES = ("scripted", "events")


@dataclass(frozen=True)
class PlanStep:
    """One grid action: close ``switches`` (line names "from-to"); ``t_s`` is its time in scripted
    mode [s] (ignored in event-driven mode)."""

    switches: tuple[str, ...]
    t_s: float | None = None
    label: str = ""


@dataclass(frozen=True)
class Plan:
    """The ordered switch groups. Step 0 energises the initial segment, the one with the leader; D1
    follows it. ``dgs``: the agent IDs the plan expects to connect (empty: every DG of the feeder)."""

    steps: tuple[PlanStep, ...]
    dgs: tuple[int, ...] = ()

    @property
    def switches(self) -> tuple[str, ...]:
        return tuple(s for st in self.steps for s in st.switches)


# Table 6.3 (the switching times of the case study, Section 6.4).
TABLE_6_3 = Plan(
    (
        PlanStep(("10-11", "20-21"), 0.0, "initial segment: leader black start, 10-11, 20-21"),
        PlanStep(("30-31",), 50.0, "30-31"),
        PlanStep(("40-41",), 80.0, "40-41"),
        PlanStep(("8-51",), 150.0, "8-51"),
        PlanStep(("60-61",), 200.0, "60-61"),
    )
)


@dataclass(frozen=True)
class DsoParams:
    """The DSO's timings (our reconstructions: the thesis gives none)."""

    mode: str = "scripted"  # "scripted" (Table 6.3 times) or "events" (D5, minimum gap, interlock)
    min_gap_s: float = 5.0  # events: minimum time between two grid actions [s]
    op_timeout_s: float = 1.0  # no reply this long: re-send the same op_id [s]
    max_attempts: int = 3  # sends of one op, and refusals of one switch, before the plan blocks
    retry_s: float = 2.0  # wait after a refusal before trying again [s]
    sync_timeout_s: float = 60.0  # a granted DG that never reports releases the interlock after this [s]
    poll_s: float = 10.0  # no D2/D5 this long after D1/D6: send it again [s]
    end_quiet_s: float = 30.0  # plan done and D5 received, some energised DGs never connect: end after this [s]

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")


class SwitchRequest(NamedTuple):
    """To the plant's switching service: set ``switch`` to closed (``close`` True) or open."""

    op_id: int  # unique per operation across DSO sessions; a repeat keeps it
    switch: str  # line name "from-to"
    close: bool
    t: float  # [s]
    attempt: int  # 1 for the first send


class SwitchReply(Protocol):
    """The switching service's answer (read structurally)."""

    op_id: int
    switch: str
    ok: bool  # acknowledged (also when the switch was already in the requested state)
    reason: str  # why it was refused


class OpState(IntEnum):
    REQUESTED = 0
    ACKNOWLEDGED = 1
    REFUSED = 2
    FAILED = 3  # no reply after max_attempts sends


@dataclass
class SwitchOp:
    op_id: int
    switch: str
    step: int
    t_sent: float
    attempts: int = 1
    state: OpState = OpState.REQUESTED
    reason: str = ""
    t_done: float | None = None


class DsoState(IntEnum):
    INIT = 0
    ACTING = 1  # a step's switch operations are in flight
    WAITING = 2  # waiting for the time (scripted) or for D5, the gap and the interlock (events)
    ENDED = 3  # every step done, the leader ready, every energised planned DG connected (or quiet)
    BLOCKED = 4  # a switch was refused or never answered max_attempts times: needs an operator


class DsoOutput(NamedTuple):
    to_leader: tuple  # D1, D3, D4, D6
    requests: tuple[SwitchRequest, ...]
    notes: tuple[str, ...]  # what happened this period, for the log
    state: DsoState
    ended: bool


class _Grant(NamedTuple):
    dg: int
    t: float
    request_seq: int


class Dso:
    """The DSO, one :meth:`step` per period.

    Inputs: ``t`` [s]; the leader's messages (D2, D5); the plant's states of the plan's switches
    (``switches``: name -> closed; None if unknown: the DSO then trusts its acknowledgements); the
    switching service's replies; optionally the DGs' contactor states (ID -> closed) if the plant
    reports them. Output: :class:`DsoOutput`. ``leader``: the leader's agent ID; ``session``: a number
    unique to this DSO instance (op IDs are ``session * 1_000_000 + n``, so a restarted DSO never
    reuses one; default random)."""

    def __init__(
        self, plan: Plan, feeder: Feeder, params: DsoParams | None = None, leader: int = 1, session: int | None = None
    ):
        self.plan = plan
        self.feeder = feeder
        self.p = params or DsoParams()
        self.leader = int(leader)
        unknown = [s for s in plan.switches if s not in feeder.names]
        if unknown:
            raise KeyError(f"plan switches not in the network: {', '.join(unknown)}")
        if self.leader not in feeder.dg_bus:
            raise KeyError(f"leader DG{self.leader} has no PCC bus in the feeder")
        self.dgs = tuple(plan.dgs) or tuple(sorted(feeder.dg_bus))
        self.session = random.getrandbits(30) if session is None else int(session)
        self.closed: dict[str, bool] = {s: False for s in plan.switches}
        self.ops: dict[int, SwitchOp] = {}
        self.refusals: dict[str, int] = {}
        self.retry_at: dict[str, float] = {}
        self.n_op = 0
        self.seq = 0
        self.state = DsoState.INIT
        self.cur = 0  # next step to execute
        self.done_at: list[float | None] = [None] * len(plan.steps)
        self.acting = False
        self.t_last_action = -math.inf
        self.t_announced = -math.inf  # last D1/D6 sent
        self.announced_step = -1
        self.ready_step = -1  # step of the last D5 received
        self.t_ready = -math.inf
        self.t_heard = -math.inf  # last D2/D5
        self.grant: _Grant | None = None
        self.answers: dict[int, object] = {}  # D2 seq -> answer sent (repeated requests get the same)
        self.connected: set[int] = set()
        self.not_restored: tuple[int, ...] = ()
        self.resumed = False
        self.blocked_reason = ""
        self.log: list[tuple[float, str]] = []
        self.t = -math.inf
        self._msgs: list = []
        self._reqs: list[SwitchRequest] = []
        self._notes: list[str] = []

    @property
    def ended(self) -> bool:
        return self.state == DsoState.ENDED

    def _note(self, text: str) -> None:
        self._notes.append(text)
        self.log.append((self.t, text))

    def _send(self, cls, **payload) -> None:
        self.seq += 1
        self._msgs.append(cls(self.t, self.seq, **payload))

    # -- topology ----------------------------------------------------------------------------

    def energised_dgs(self) -> set[int]:
        """DGs whose PCC is joined to the leader's bus by closed branches (the DSO's own topology)."""
        live = self.feeder.live(self.closed, [self.feeder.dg_bus[self.leader]])
        return {k for k, b in self.feeder.dg_bus.items() if b in live}

    # -- switch operations -------------------------------------------------------------------

    def _request(self, switch: str, step: int) -> None:
        self.n_op += 1
        op = SwitchOp(self.session * 1_000_000 + self.n_op, switch, step, self.t)
        self.ops[op.op_id] = op
        self._reqs.append(SwitchRequest(op.op_id, switch, True, self.t, 1))
        self._note(f"close {switch} requested (op {op.op_id})")

    def _open_op(self, switch: str) -> SwitchOp | None:
        for op in self.ops.values():
            if op.switch == switch and op.state == OpState.REQUESTED:
                return op
        return None

    def _reply(self, r) -> None:
        op = self.ops.get(r.op_id)
        if op is None:
            self._note(f"reply for unknown op {r.op_id} ({r.switch}): ignored")
            return
        if op.state != OpState.REQUESTED:
            return  # a repeated reply
        op.t_done = self.t
        if r.ok:
            op.state = OpState.ACKNOWLEDGED
            self.closed[op.switch] = True
            self._note(f"close {op.switch} acknowledged" + (f" ({r.reason})" if r.reason else ""))
            return
        op.state, op.reason = OpState.REFUSED, r.reason
        n = self.refusals[op.switch] = self.refusals.get(op.switch, 0) + 1
        self._note(f"close {op.switch} refused: {r.reason}")
        if n >= self.p.max_attempts:
            self._block(f"{op.switch} refused {n} times (last: {r.reason})")
        else:
            self.retry_at[op.switch] = self.t + self.p.retry_s

    def _block(self, why: str) -> None:
        self.state = DsoState.BLOCKED
        self.blocked_reason = why
        self._note(f"plan blocked: {why}")

    def _ops(self) -> None:
        for op in list(self.ops.values()):
            if op.state != OpState.REQUESTED:
                continue
            if self.closed.get(op.switch):  # the plant reports it closed: the reply was lost
                op.state, op.t_done = OpState.ACKNOWLEDGED, self.t
                self._note(f"{op.switch} reported closed: op {op.op_id} done (reply lost)")
            elif self.t - op.t_sent >= self.p.op_timeout_s - _T_EPS:
                if op.attempts >= self.p.max_attempts:
                    op.state = OpState.FAILED
                    self._block(f"no reply for {op.switch} after {op.attempts} sends")
                    return
                op.attempts += 1
                op.t_sent = self.t
                self._reqs.append(SwitchRequest(op.op_id, op.switch, True, self.t, op.attempts))
                self._note(f"no reply for {op.switch}: op {op.op_id} sent again ({op.attempts})")

    # -- plan --------------------------------------------------------------------------------

    def _resume(self, switches_known: bool) -> None:
        self.state = DsoState.WAITING
        if not switches_known:
            return
        steps = self.plan.steps
        full = [bool(st.switches) and all(self.closed[s] for s in st.switches) for st in steps]
        for i, st in enumerate(steps):  # the done prefix; a step without switches is done if a later one is
            if not (full[i] or (not st.switches and any(full[i + 1 :]))):
                break
            self.done_at[i] = self.t
            self.cur = i + 1
        if self.cur == 0:
            return
        self.resumed = True
        self.t_last_action = self.t
        self._note(f"resumed: steps 0..{self.cur - 1} already done (switches closed)")
        self._send(BlackStart, step=0)  # idempotent at the leader
        self.connected.add(self.leader)
        if self.cur > 1:
            self._send(StepDone, step=self.cur - 1)  # the leader reports again (D2 or D5)
        self.announced_step, self.t_announced = self.cur - 1, self.t

    def _may_start(self, step: int) -> bool:
        s = self.plan.steps[step]
        if self.p.mode == "scripted":
            return s.t_s is None or self.t >= s.t_s - _T_EPS
        if step == 0:
            return True
        return (
            self.ready_step >= step - 1
            and self.grant is None
            and self.t >= self.t_last_action + self.p.min_gap_s - _T_EPS
        )

    def _advance(self) -> None:
        if self.state in (DsoState.ENDED, DsoState.BLOCKED) or self.cur >= len(self.plan.steps):
            return
        s = self.plan.steps[self.cur]
        if not self.acting:
            if not self._may_start(self.cur):
                return
            self.acting = True
            self.state = DsoState.ACTING
            self._note(f"step {self.cur} ({s.label or ', '.join(s.switches)})")
        for sw in s.switches:
            if self.closed[sw] or self._open_op(sw) is not None:
                continue
            if self.t >= self.retry_at.get(sw, -math.inf) - _T_EPS:
                self._request(sw, self.cur)
        if not all(self.closed[sw] for sw in s.switches):
            return
        self.done_at[self.cur] = self.t
        self.t_last_action = self.t
        self.acting = False
        self.state = DsoState.WAITING
        if self.cur == 0:
            self._send(BlackStart, step=0)
            self.connected.add(self.leader)
        else:
            self._send(StepDone, step=self.cur)
        self.announced_step, self.t_announced = self.cur, self.t
        self._note(f"step {self.cur} done")
        self.cur += 1

    # -- the leader's messages ---------------------------------------------------------------

    def _release(self, why: str) -> None:
        if self.grant is not None:
            self._note(f"DG{self.grant.dg}: {why}")
            self.grant = None

    def _deny_reason(self, k: int) -> str:
        if k not in self.dgs:
            return "not in the plan"
        if k in self.connected:
            return "already connected"
        if self.p.mode == "scripted":
            return ""
        if self.acting:
            return "busy: switching in progress"
        if k not in self.energised_dgs():
            return "PCC not energised"
        return ""

    def _on_request(self, m: ConnectRequest) -> None:
        self.t_heard = self.t
        if m.seq in self.answers:  # the leader repeated it: same answer, no new decision
            self._msgs.append(replace(self.answers[m.seq], t=self.t))
            return
        if self.grant is not None and self.grant.dg != m.dg:
            self._release("its start is over (the leader asks for the next DG)")
        why = self._deny_reason(m.dg)
        self.seq += 1
        if why:
            ans = ConnectDeny(self.t, self.seq, m.dg, m.seq, why)
            self._note(f"D4: DG{m.dg} denied ({why})")
        else:
            ans = ConnectGrant(self.t, self.seq, m.dg, m.seq)
            self.grant = _Grant(m.dg, self.t, m.seq)
            self._note(f"D3: DG{m.dg} may connect")
        self.answers[m.seq] = ans
        self._msgs.append(ans)

    def _on_ready(self, m: Ready) -> None:
        self.t_heard = self.t
        self.connected.update(m.connected)
        if self.grant is not None and self.grant.dg in m.connected:
            self._release("connected")
        elif self.grant is not None:
            self._release("not reported connected; the leader is ready")
        if m.step >= self.announced_step:
            self.ready_step = max(self.ready_step, m.step)
            self.t_ready = self.t
            self._note(f"D5: leader ready after step {m.step} (connected: {', '.join(map(str, m.connected))})")
        else:
            self._note(f"D5 for step {m.step} is older than step {self.announced_step}: not counted")

    # -- the period --------------------------------------------------------------------------

    def step(
        self,
        t: float,
        inbox: Iterable = (),
        switches: Mapping[str, bool] | None = None,
        replies: Iterable = (),
        contactors: Mapping[int, bool] | None = None,
    ) -> DsoOutput:
        self.t = t
        self._msgs, self._reqs, self._notes = [], [], []
        if switches is not None:
            for s in self.closed:
                if s in switches:
                    self.closed[s] = bool(switches[s])
        if contactors:
            self.connected.update(k for k, c in contactors.items() if c)
        if self.state == DsoState.INIT:
            self._resume(switches is not None)
        for r in replies:
            self._reply(r)
        for m in inbox:
            if isinstance(m, ConnectRequest):
                self._on_request(m)
            elif isinstance(m, Ready):
                self._on_ready(m)
            else:
                self._note(f"unexpected message {type(m).__name__}")
        if self.state != DsoState.BLOCKED:
            self._ops()
        self._advance()
        if self.grant is not None and (
            self.grant.dg in self.connected or t - self.grant.t >= self.p.sync_timeout_s - _T_EPS
        ):
            self._release(
                "connected"
                if self.grant.dg in self.connected
                else f"did not report within {self.p.sync_timeout_s:g} s; interlock released"
            )
        self._poll()
        self._end()
        return DsoOutput(tuple(self._msgs), tuple(self._reqs), tuple(self._notes), self.state, self.ended)

    def _poll(self) -> None:
        if self.state not in (DsoState.WAITING,) or self.announced_step < 0 or self.grant is not None:
            return
        if self.ready_step >= self.announced_step:
            return
        if self.t - max(self.t_announced, self.t_heard) >= self.p.poll_s - _T_EPS:
            if self.announced_step == 0:
                self._send(BlackStart, step=0)
            else:
                self._send(StepDone, step=self.announced_step)
            self.t_announced = self.t
            self._note(f"no report since step {self.announced_step}: sent it again")

    def _end(self) -> None:
        if self.state in (DsoState.ENDED, DsoState.BLOCKED) or self.cur < len(self.plan.steps) or self.acting:
            return
        if self.ready_step < len(self.plan.steps) - 1 or self.grant is not None:
            return
        missing = tuple(sorted(k for k in self.energised_dgs() if k in self.dgs and k not in self.connected))
        if missing and self.t - self.t_ready < self.p.end_quiet_s - _T_EPS:
            return
        self.state = DsoState.ENDED
        self.not_restored = missing
        self._note(
            "end of the black-start sequence"
            + (f"; not connected: {', '.join(f'DG{k}' for k in missing)}" if missing else ": all demand connected")
        )

    def summary(self) -> dict:
        return dict(
            state=self.state.name,
            steps_done=[t for t in self.done_at],
            connected=sorted(self.connected),
            not_restored=list(self.not_restored),
            ops={o.op_id: (o.switch, o.state.name, o.attempts, o.reason) for o in self.ops.values()},
            blocked=self.blocked_reason,
            resumed=self.resumed,
        )
