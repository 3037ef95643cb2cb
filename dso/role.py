"""The DSO role: the distribution system operator's process (docs/wire.md, "The DSO").

``DsoCore`` is the DSO without I/O; the in-process reference drives the same object.

* Re-synchronisation (Chapter 4): it answers the sync leader's requests to close the grid breaker.
  It receives the PCC measurement unit's readings itself (over their own link, as the leader does)
  and judges synchronism on them, not on the values the leader reports: the breaker must be the one
  the [sync] section names, the request not older than the leader's own time-out, and its own
  newest reading fresh (``pcc_stale_s``) with the closing conditions held on its readings for
  ``hold_s``. Only then does it have the plant operate the breaker (which checks once more, on its
  measurement of the period), and it tells the leader the outcome with the reason. A request it has
  answered already (a retry after a lost reply) gets the same answer again and is never carried out
  twice; the plant refuses to close a closed breaker anyway.
* Black start (Chapter 6): it runs the restoration plan (``gridswarm.dso.plan.Dso``): every period
  it reads the plan's switch states as the plant reports them (the bridge's Tick), the leader's
  D2/D5 and the plant's answers to its last switch operations, and sends D1/D3/D4/D6 to the leader
  and its switch operations to the plant (``BreakerCommand`` with the operation's ``op_id``, which
  the plant answers once). It is the only role that operates line switches. A DSO started anew
  (after a crash) resumes from the plant's switch states and never re-closes a closed switch.

``DsoRole`` is a participant of the run like an agent: it receives its requests through the
bridge, with the links' delay: in lockstep it steps period k on the bridge's Tick(k), which
carries the period's deliveries; it operates the plant by a query (plant/breaker) before it
publishes its answers of period k (``AgentOut`` on dso/out), so that an operation lands in the
period it was decided in. In realtime the bridge ticks it every period too (with no deliveries:
those come on link/<src>/dso): it steps on every tick with what was delivered since.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

from gridswarm.agents.sync import ClosingCheck, ClosingStatus
from gridswarm.bridge import messages as M
from gridswarm.bridge.role import Role
from gridswarm.scenario import Scenario

NAME = "dso"
QUERY_TIMEOUT = 5.0  # [wall s] for the plant's answer to a breaker operation

Operate = Callable[[M.BreakerCommand], M.Reply]


class SwitchReply(NamedTuple):
    """The plant's answer to a switch operation, as the plan reads it."""

    op_id: int
    switch: str
    ok: bool
    reason: str


class DsoCore:
    """The DSO of scenario ``sc``; ``session`` numbers this DSO instance (a restarted DSO gets a new
    one, so that its switch operations never reuse an ``op_id``; default random)."""

    def __init__(self, sc: Scenario, session: int | None = None):
        if sc.sync is None and sc.blackstart is None:
            raise ValueError(f"{sc.name}: the DSO has nothing to do without [sync] or [blackstart]")
        self.sync = sc.sync.params if sc.sync is not None else None
        self.f_b = sc.needs_system().bases.f_hz if sc.sync is not None else math.nan  # [Hz]
        self.pcc: M.Pcc | None = None  # the newest PCC reading delivered to the DSO (by measurement time)
        self.pcc_check = ClosingCheck(self.sync) if self.sync is not None else None
        self.pcc_status: ClosingStatus | None = None  # the closing conditions on that reading
        bs = sc.blackstart
        self.plan = bs.make_dso(sc.needs_system(), session) if bs is not None else None
        self.replies: list[SwitchReply] = []  # the plant's answers to the last period's operations
        self.status: M.DsoStatus | None = None  # the plan's state after the last step, when it changed
        self.last_state: tuple | None = None
        self.answered: dict[tuple[str, int], M.CloseReply] = {}
        self.requests = self.closes = self.refused = self.repeats = 0

    def counters(self) -> dict:
        out = dict(requests=self.requests, closes=self.closes, refused=self.refused, repeats=self.repeats)
        if self.plan is not None:
            out.update(plan=self.plan.summary())
        return out

    def refusal(self, t: float, req: M.CloseRequest) -> str | None:
        """Why the DSO itself turns ``req`` down, or None."""
        assert self.sync is not None
        if req.target != self.sync.breaker:
            return f"{req.src} may close only {self.sync.breaker!r}, not {req.target!r}"
        if t - req.t > self.sync.close_timeout_s:
            return f"request {req.id} of t = {req.t:.3f} s is older than the leader's {self.sync.close_timeout_s:g} s"
        pcc, status = self.pcc, self.pcc_status
        if pcc is None or status is None:
            return "no PCC measurement has reached the DSO"
        if t - pcc.t > self.sync.pcc_stale_s:
            return f"its newest PCC measurement, of t = {pcc.t:.3f} s, is older than {self.sync.pcc_stale_s:g} s"
        if not status.ready:
            return (
                f"the PCC it measures is not in synchronism: {status.reason}, held {status.held_s:.3g} s "
                f"(needs {self.sync.hold_s:g} s)"
            )
        return None

    def measure(self, pcc: M.Pcc) -> None:
        """Take a PCC reading delivered to the DSO (an older one than the newest is ignored) and
        follow the closing conditions on it (4.11) with their hold time."""
        assert self.pcc_check is not None
        if self.pcc is not None and pcc.t <= self.pcc.t:
            return
        self.pcc = pcc
        dfreq_hz = pcc.dfreq * self.f_b if pcc.dfreq is not None else math.nan
        self.pcc_status = self.pcc_check.update(pcc.t, pcc.theta_diff, dfreq_hz, pcc.dv)

    def answer(self, t: float, req: M.CloseRequest, operate: Operate) -> M.CloseReply:
        key = (req.src, req.id)
        if key in self.answered:
            self.repeats += 1
            return self.answered[key]
        self.requests += 1
        if self.sync is None:
            reply = M.CloseReply(NAME, req.id, t, False, "refused by the DSO: this run has no [sync] section")
        elif req.kind == "cancel_close":
            reply = M.CloseReply(NAME, req.id, t, True, f"close request of {req.src} cancelled")
        elif (why := self.refusal(t, req)) is not None:
            reply = M.CloseReply(NAME, req.id, t, False, f"refused by the DSO: {why}")
        else:
            r = operate(M.BreakerCommand(req.target, True))
            reply = M.CloseReply(NAME, req.id, t, r.ok, r.text)
        if reply.ok and req.kind == "close":
            self.closes += 1
        elif not reply.ok:
            self.refused += 1
        self.answered[key] = reply
        return reply

    def step(
        self,
        seq: int,
        t: float,
        deliveries: list[M.Delivery],
        operate: Operate,
        switches: dict[str, bool] | None = None,
    ) -> M.AgentOut:
        """Period ``seq`` (t [s]): take the PCC readings delivered, then answer every close request
        delivered, in one order whatever the arrival order; step the black-start plan with the
        leader's messages and ``switches`` (the plant's switch states at t, None if not known) and
        carry out its switch operations. The messages go out in the returned AgentOut; ``status``
        says what the plan did."""
        ordered = sorted(deliveries, key=lambda d: (d.src, d.t_sent))
        if self.pcc_check is not None:
            for pcc in sorted((d.msg for d in ordered if isinstance(d.msg, M.Pcc)), key=lambda m: m.t):
                self.measure(pcc)
        msgs: list = [self.answer(t, d.msg, operate) for d in ordered if isinstance(d.msg, M.CloseRequest)]
        self.status = None
        if self.plan is not None:
            inbox = [d.msg for d in ordered if isinstance(d.msg, (M.ConnectRequest, M.Ready))]
            out = self.plan.step(t, inbox, switches, self.replies)
            msgs += out.to_leader
            self.replies = []
            for req in out.requests:
                r = operate(M.BreakerCommand(req.switch, req.close, req.op_id))
                self.replies.append(SwitchReply(req.op_id, req.switch, r.ok, r.text))
            self.status = self.plan_status(t, list(out.notes))
        return M.AgentOut(NAME, seq, t, msgs)

    def plan_status(self, t: float, notes: list[str]) -> M.DsoStatus | None:
        d = self.plan
        assert d is not None
        key = (d.state, d.cur, tuple(d.done_at), tuple(sorted(d.connected)))
        if key == self.last_state and not notes:
            return None
        self.last_state = key
        return M.DsoStatus(
            t,
            d.state.name,
            d.cur,
            list(d.done_at),
            sorted(d.connected),
            d.ended,
            list(d.not_restored),
            d.blocked_reason,
            notes,
        )


class DsoRole(Role):
    role = NAME

    def __init__(self, scenario: Scenario, run: str, endpoint: str, mode: str, **kw):
        super().__init__(run, endpoint, NAME, **kw)
        self.core = DsoCore(scenario)
        self.period_s = scenario.needs_swarm().plant.period_s
        self.lockstep = mode == "lockstep"
        self.received: list[M.Delivery] = []  # realtime: deliveries since the last tick
        self.last_seq = -1
        self.plant_seen = False

    def declare(self) -> None:
        self.pub_out = self.publisher(self.keys.dso_out)
        self.pub_status = self.publisher(self.keys.dso_status)
        self.listen(self.keys.tick(NAME), "Tick")
        if not self.lockstep:  # lockstep: in the Tick
            self.listen(f"{self.keys.root}/link/*/{NAME}", "Delivery")
        self.listen_alive()

    def counters(self) -> dict:
        return dict(malformed=self.malformed, **self.core.counters())

    def operate(self, cmd: M.BreakerCommand) -> M.Reply:
        """The plant's answer to ``cmd`` (its breaker queryable)."""
        assert self.session is not None
        for r in self.session.get(self.keys.breaker, payload=M.encode(cmd), timeout=QUERY_TIMEOUT):
            if r.ok is not None:
                reply = self.decode_reply(r.ok.payload.to_bytes())
                if reply is not None:
                    self.event(f"{cmd.target} {'close' if cmd.closed else 'open'}: {reply.text}")
                    return reply
        return M.Reply(False, f"the plant did not answer the {cmd.target} operation in {QUERY_TIMEOUT:g} s", self.t)

    def decode_reply(self, data: bytes) -> M.Reply | None:
        try:
            return M.decode(M.Reply, data)
        except M.BadMessage as exc:
            self.bad(f"plant breaker reply: {exc}")
            return None

    def main(self) -> int:
        while not self.stop.is_set():
            item = self.next(0.1)
            if item is None:
                continue
            if item.tag == "alive":
                role = item.key.partition("/")[0]
                if role == "plant":
                    self.plant_seen |= item.data
                    if not item.data and self.plant_seen:
                        self.event("the plant left the run: stopping")
                        return 0
                continue
            msg = self.decode(item, M.Tick if item.tag == "Tick" else M.Delivery)
            if msg is None:
                continue
            if getattr(msg, "dst", NAME) != NAME:
                self.bad(f"{item.key}: addressed to {msg.dst!r}")
            elif not self.lockstep:
                self.realtime_item(msg)
            elif msg.seq <= self.last_seq:
                self.bad(f"{item.key}: stale seq {msg.seq} (last stepped {self.last_seq})")
            elif any(d.dst != NAME for d in msg.deliveries):
                self.bad(f"{item.key}: Tick {msg.seq} carries deliveries to another agent")
            else:
                self.step(msg, msg.deliveries)
        return 0

    def realtime_item(self, msg) -> None:
        """Realtime: deliveries wait for the next tick, which steps the DSO (at most a period later)."""
        if isinstance(msg, M.Delivery):
            self.received.append(msg)
        elif msg.seq > self.last_seq:
            self.step(msg, self.received)
            self.received = []

    def step(self, tick: M.Tick, deliveries: list[M.Delivery]) -> None:
        """Period ``tick.seq``: the answers and switch operations, then AgentOut and the plan's status."""
        self.t = tick.seq * self.period_s
        out = self.core.step(tick.seq, self.t, deliveries, self.operate, tick.switches)
        self.pub_out.put(M.encode(out))
        if self.core.status is not None:
            self.pub_status.put(M.encode(self.core.status))
            for note in self.core.status.notes:
                self.event(note)
        self.last_seq = tick.seq
