"""The DSO role: the distribution system operator's process (docs/wire.md, "The DSO").

``DsoCore`` is the DSO without I/O; the in-process reference drives the same object. With
re-synchronisation (Chapter 4) it answers the sync leader's requests to close the grid breaker:
it checks the request (the breaker is the one the [sync] section names, the conditions the leader
reports hold, the request is not older than the leader's own time-out), has the plant operate the
breaker, and tells the leader the outcome with the reason. A request it has answered already (a
retry after a lost reply) gets the same answer again and is never carried out twice; the plant
refuses to close a closed breaker anyway.

``DsoRole`` is a participant of the run like an agent: it receives its requests through the
bridge (link/<src>/dso, with the links' delay), and in lockstep steps period k once the bridge's
Tick(k) and its n deliveries are in; it operates the plant by a query (plant/breaker) before it
publishes its answers of period k (``AgentOut`` on dso/out), so that an operation lands in the
period it was decided in. In realtime it answers each request as it arrives.
"""

from __future__ import annotations

from collections.abc import Callable

from gridswarm.agents.sync import closing_conditions
from gridswarm.bridge import messages as M
from gridswarm.bridge.role import Role

from gridswarm.scenario import Scenario

NAME = "dso"
QUERY_TIMEOUT = 5.0  # [wall s] for the plant's answer to a breaker operation

Operate = Callable[[M.BreakerCommand], M.Reply]


class DsoCore:
    def __init__(self, sc: Scenario):
        if sc.sync is None:
            raise ValueError(f"{sc.name}: the DSO has nothing to do without [sync]")
        self.sync = sc.sync.params
        self.answered: dict[tuple[str, int], M.CloseReply] = {}
        self.requests = self.closes = self.refused = self.repeats = 0

    def counters(self) -> dict:
        return dict(requests=self.requests, closes=self.closes, refused=self.refused, repeats=self.repeats)

    def refusal(self, t: float, req: M.CloseRequest) -> str | None:
        """Why the DSO itself turns ``req`` down, or None."""
        if req.target != self.sync.breaker:
            return f"{req.src} may close only {self.sync.breaker!r}, not {req.target!r}"
        if t - req.t > self.sync.close_timeout_s:
            return f"request {req.id} of t = {req.t:.3f} s is older than the leader's {self.sync.close_timeout_s:g} s"
        ok, why = closing_conditions(req.theta_diff, req.dfreq_hz, req.dv, self.sync)
        return None if ok else f"the conditions reported do not hold: {why}"

    def answer(self, t: float, req: M.CloseRequest, operate: Operate) -> M.CloseReply:
        key = (req.src, req.id)
        if key in self.answered:
            self.repeats += 1
            return self.answered[key]
        self.requests += 1
        if req.kind == "cancel_close":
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

    def step(self, seq: int, t: float, deliveries: list[M.Delivery], operate: Operate) -> M.AgentOut:
        """Period ``seq`` (t [s]): answer every request delivered, in one order whatever the
        arrival order; the answers go out in the returned AgentOut."""
        msgs = [
            self.answer(t, d.msg, operate)
            for d in sorted(deliveries, key=lambda d: (d.src, d.t_sent))
            if isinstance(d.msg, M.CloseRequest)
        ]
        return M.AgentOut(NAME, seq, t, msgs)


class DsoRole(Role):
    role = NAME

    def __init__(self, scenario: Scenario, run: str, endpoint: str, mode: str, **kw):
        super().__init__(run, endpoint, NAME, **kw)
        self.core = DsoCore(scenario)
        self.period_s = scenario.needs_swarm().plant.period_s
        self.lockstep = mode == "lockstep"
        self.ticks: dict[int, M.Tick] = {}
        self.deliveries: dict[int, list[M.Delivery]] = {}
        self.last_seq = -1
        self.plant_seen = False

    def declare(self) -> None:
        self.pub_out = self.publisher(self.keys.dso_out)
        self.listen(self.keys.tick(NAME), "Tick")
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
                if isinstance(msg, M.Delivery):
                    self.t = msg.t_delivered
                    self.publish(self.core.step(0, msg.t_delivered, [msg], self.operate))
            elif msg.seq <= self.last_seq:
                self.bad(f"{item.key}: stale seq {msg.seq} (last stepped {self.last_seq})")
            else:
                self.lockstep_item(msg)
        return 0

    def lockstep_item(self, msg) -> None:
        k = msg.seq
        if isinstance(msg, M.Tick):
            self.ticks[k] = msg
        else:
            self.deliveries.setdefault(k, []).append(msg)
        if k in self.ticks and len(self.deliveries.get(k, ())) >= self.ticks[k].n:
            self.t = k * self.period_s
            self.publish(self.core.step(k, self.t, self.deliveries.pop(k, []), self.operate))
            self.last_seq = k
            for buf in (self.ticks, self.deliveries):
                for j in [j for j in buf if j <= k]:
                    del buf[j]

    def publish(self, out: M.AgentOut) -> None:
        self.pub_out.put(M.encode(out))
