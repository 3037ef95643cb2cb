"""The bridge role: the swarm's communication network (docs/wire.md, "The bridge").

One loop owns the link emulator (bridge/links.py) and does all the work; Zenoh callbacks only
enqueue, so there is no shared state and no lock.

* lockstep: on ``Clock(k)`` release the deliveries due by t_k (``Delivery.seq = k``,
  ``t_delivered = t_k``) in ``Tick(dst, k, n, dead, deliveries)``, one to every live agent;
  queue the message of each ``AgentOut(k)`` at its sim time t; once every live agent has answered
  (or left: liveliness DELETE), ``Tick("plant", k, total)`` with total = deliveries of period k.
  One that has not answered ``[plant] answer_s`` wall seconds after its Tick is dropped as a dead
  one is (an event says so; it is not taken back), and the plant's Tick names it in ``dead``.
* realtime: the emulator runs on scaled wall time ``time.monotonic() * scale`` [sim s], so a sim
  delay d costs d / scale wall seconds, counted from the sender's put (the sample's Zenoh
  timestamp); ``Delivery.seq = 0`` and ``t_delivered = t_sent + elapsed wall time * scale``.
  The loop sleeps until the next due message.

An ``AgentOut`` carries at most ``Routes.max_msgs(src)`` messages (a few per kind and destination its
graphs allow): the first are taken, the rest counted per sender as ``excess`` (an event for the
sender's first such ``AgentOut``), so one valid but huge ``AgentOut`` cannot swamp the links.
What an agent sends is checked before it is queued (``agents/plausible.py``): an ``AgentOut`` with
a non-finite or out-of-range value, or a period from the future, is not forwarded at all (counted
per sender as ``implausible``, one event for the first and every ``LOG_EVERY``-th). Messages to an
agent that has left (its liveliness token is gone) are dropped at delivery and counted as
``to_dead``, in both modes. The achieved link delay (put by the sender to release here, sim s) is
kept as a streaming histogram and reported in the counters beside the configured one.
``LinkStats`` go out about once a wall second and at the end; every change of a link (a scheduled
[[links.event]] or an ``admin/links`` query) is an ``Event`` and a ``LinkTable`` with every link as
it is now, stamped with the sim time it took effect at. In lockstep an ``admin/links`` change waits
for the next period start t_k, as a [[links.event]] does, so it applies to every message of period
k and after, and its ``Reply`` is sent then, with t = t_k (before the first period and after the
last it applies at once). In realtime it applies on arrival, stamped with the newest Clock's t.
The bridge ends on a stop or when the plant leaves the run.
"""

from __future__ import annotations

import time
from collections import Counter

import msgspec

from gridswarm.agents import plausible
from gridswarm.bridge import messages as M
from gridswarm.bridge.lag import Lag
from gridswarm.bridge.links import LinkEmulator
from gridswarm.bridge.role import Item, Role
from gridswarm.bridge.routes import DSO, PCC, Routes, ticks_ahead
from gridswarm.errors import InputError
from gridswarm.scenario import Scenario

STATS_EVERY = 1.0  # [wall s] LinkStats period
POLL = 0.1  # [wall s] longest sleep of the loop, bounds the reaction to a stop
LAST_WORDS = 0.2  # [wall s] after the plant has left, what is still on its way is handled until this quiet


class BridgeRole(Role):
    role = "bridge"

    def __init__(
        self,
        scenario: Scenario,
        run: str,
        endpoint: str,
        mode: str = "lockstep",
        scale: float = 1.0,
        seed: int = 0,
        **kw,
    ):
        super().__init__(run, endpoint, "bridge", **kw)
        if not scale > 0:
            raise InputError(f"scale must be > 0 (sim seconds per wall second), got {scale!r}")
        if not 0 <= seed < 2**63:
            raise InputError(f"--seed must be an integer in [0, 2**63), got {seed!r}")
        swarm = scenario.needs_swarm()
        self.mode, self.scale = mode, scale
        self.routes = Routes(scenario)
        self.ahead = mode == "lockstep" and ticks_ahead(scenario)
        self.period_s = swarm.plant.period_s
        self.emu = LinkEmulator(self.routes.links, self.routes.edges(), seed)
        self.agents = set(swarm.agents) | ({DSO} if self.routes.has_dso else set())  # who answers each period
        self.live: set[str] = set()
        self.answer_s = swarm.plant.answer_s
        self.unanswering: set[str] = set()  # lockstep: dropped for not answering, for good
        self.released_at = 0.0  # [monotonic s] when the open period's Ticks went out
        self.pubs: dict[str, object] = {}
        self.period: tuple[int, set[str], int] | None = None  # lockstep: seq, agents still to answer, deliveries
        self.scheduled = list(swarm.links.events)  # [[links.event]], by time
        self.queued: list = []  # lockstep: admin/links queries of changes, for the next period start
        self.done = False  # the plant's last Clock is in: no period starts any more
        self.plant_seen = False
        self.ended = False
        self.bounds = plausible.bounds_of(scenario)
        self.k: int | None = None  # the newest period the plant has announced (None: no Clock yet)
        self.implausible: Counter[str] = Counter()  # AgentOuts not forwarded, per sender
        self.excess: Counter[str] = Counter()  # messages beyond an AgentOut's cap, per sender
        self.cap = {src: self.routes.max_msgs(src) for src in self.agents}
        self.to_dead = 0  # deliveries dropped because their receiver has left
        self.delay = Lag()  # achieved link delay [sim s]

    def declare(self) -> None:
        k = self.keys
        self.listen(k.clock, "clock", timed=True)
        self.listen(f"{k.root}/agent/*/out", "out", timed=True)
        if self.routes.has_dso:
            self.listen(k.dso_out, "out", timed=True)
        self.listen_alive()
        self.serve(k.admin_links, "query")

    def counters(self) -> dict:
        links = self.emu.state()
        return dict(
            malformed=self.malformed,
            links={f"{s.src}->{s.dst}": (s.sent, s.delivered, s.dropped) for s in links},
            implausible=dict(self.implausible),
            excess=dict(self.excess),
            to_dead=self.to_dead,
            link_delay_s=dict(  # configured: the mean expected delay and the largest possible one
                configured=round(sum(s.delay_s + s.jitter_s / 2 for s in links) / len(links), 6) if links else None,
                configured_max=max((s.delay_s + s.jitter_s for s in links), default=None),
                achieved=self.delay.report(),
            ),
        )

    def put(self, key: str, msg) -> None:
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.publisher(key)
        pub.put(M.encode(msg))

    def stats(self) -> None:
        self.put(self.keys.link_stats, M.LinkStats(self.t, self.emu.state()))

    # -- the loop ------------------------------------------------------------------------------
    def main(self) -> int:
        next_stats = time.monotonic() + STATS_EVERY
        while not self.stop.is_set() and not self.ended:
            timeout = min(POLL, next_stats - time.monotonic())
            nd = self.emu.next_due() if self.mode == "realtime" else None
            if nd is not None:
                timeout = min(timeout, nd / self.scale - time.monotonic())
            self.handle(self.next(max(timeout, 1e-4)))
            if self.mode == "realtime":
                self.release_realtime()
            elif self.period is not None and time.monotonic() - self.released_at > self.answer_s:
                self.drop_silent()
            if time.monotonic() >= next_stats:
                self.stats()
                next_stats = time.monotonic() + STATS_EVERY
        # The plant's leaving can overtake the last period's AgentOuts (liveliness and data travel
        # apart): close that period all the same, so that every run of a seed ends on the same ticks.
        while self.ended and not self.stop.is_set() and (item := self.next(LAST_WORDS)) is not None:
            self.handle(item)
        for query, _ in self.queued:
            refused = M.Reply(False, "the bridge stopped before the next period start", self.t, self.emu.state())
            self.reply(query, self.keys.admin_links, refused)
        self.stats()
        return 0

    def handle(self, item: Item | None) -> None:
        if item is None:
            return
        if item.tag == "alive":
            return self.on_alive(item.key, item.data)
        if item.tag == "query":
            return self.on_query(item.data)
        msg = self.decode(item, M.Clock if item.tag == "clock" else M.AgentOut)
        if msg is None:
            return
        if item.tag == "clock":
            return self.on_clock(msg, item.sent_at)
        if msg.src != item.key.split("/")[-2]:
            return self.bad(f"{item.key}: AgentOut from {msg.src!r} on another agent's key")
        cap = self.cap.get(msg.src, 0)
        if len(msg.msgs) > cap:
            if not self.excess[msg.src]:
                self.event(f"AgentOut of {msg.src} with {len(msg.msgs)} messages: only the first {cap} taken", "warn")
            self.excess[msg.src] += len(msg.msgs) - cap
            msg = msgspec.structs.replace(msg, msgs=msg.msgs[:cap])
        why = self.implausible_out(msg)
        if why is not None:
            self.implausible[msg.src] += 1
            n = self.implausible[msg.src]
            if n == 1 or n % plausible.LOG_EVERY == 0:
                self.event(f"implausible AgentOut #{n} of {msg.src} not forwarded: {why}", "warn")
            return self.answered(msg)
        self.on_out(msg, item.sent_at)

    def implausible_out(self, out: M.AgentOut) -> str | None:
        """Why ``out`` must not be forwarded: a period from the future, or a message of it with an
        implausible value or period (``agents/plausible.py``); None when it may go. Periods are
        judged once the plant's first Clock is in."""
        seqs = [out.seq] + [m.seq for m in out.msgs if isinstance(m, (M.Consensus, M.Incremental, M.ControlData))]
        for seq in seqs if self.k is not None else ():
            if (why := plausible.future(seq, self.k, self.bounds)) is not None:
                return why
        return next((w for m in out.msgs if (w := plausible.implausible(m, self.bounds)) is not None), None)

    def on_alive(self, who: str, up: bool) -> None:
        role, _, dg = who.partition("/")
        if role == "plant":
            self.plant_seen |= up
            self.ended = self.plant_seen and not up
            return self.apply_queued() if self.ended else None
        if role == DSO:
            dg = DSO
        elif role != "agent":
            return
        if dg not in self.agents:
            return self.event(f"liveliness of unknown agent {dg!r} ignored", "warn")
        if up:
            if dg not in self.unanswering:
                self.live.add(dg)
                self.event(f"agent {dg} joined")
            return
        self.live.discard(dg)
        self.event(f"agent {dg} left", "warn")
        if self.period is not None:
            self.period[1].discard(dg)
            self.finish_period()

    def on_clock(self, c: M.Clock, t_sent: float) -> None:
        self.t, self.k = max(self.t, c.t), max(self.k or 0, c.seq)  # ticking ahead, it may be there already
        if c.done:  # the run's last Clock closes it: no period follows, nothing to release or tick
            self.done = True
            return self.apply_queued()
        self.apply_scheduled(c.t)
        self.routes.power(c.powered, self.live)
        if self.mode != "lockstep":
            if c.pcc is not None and self.routes.sync_leader is not None:
                self.emu.send(PCC, t_sent * self.scale, (c.t, c.pcc), self.routes.destinations(PCC, c.pcc))
            ticked = ({DSO} if self.routes.has_dso else set()) | (self.agents if self.routes.blackstart else set())
            dead = tuple(sorted(self.agents - self.live))
            for dst in sorted(ticked & self.live):
                self.put(self.keys.tick(dst), self.tick(dst, c.seq, [], dead, c.switches))
            return
        if self.ahead and c.seq > 0:  # released when the previous period closed
            if self.period is not None and self.period[0] == c.seq:  # the agents can answer it from now
                self.released_at = time.monotonic()  # (its Meas go out with this Clock)
            return
        self.apply_queued()
        if self.period is not None:
            self.event(
                f"Clock({c.seq}) before all AgentOut({self.period[0]}); still waiting for "
                f"{sorted(self.period[1])}, period abandoned",
                "warn",
            )
        self.release(c.seq, c.t, c.switches)
        if c.pcc is not None and self.routes.sync_leader is not None:  # queued after the release: >= 1 period
            self.emu.send(PCC, c.t, c.pcc, self.routes.destinations(PCC, c.pcc))
        self.finish_period()

    def release(self, seq: int, t: float, switches: dict | None = None) -> None:
        """Lockstep: tick every live agent for period ``seq`` (sim time t) with what is due to it."""
        due: dict[str, list[M.Delivery]] = {dg: [] for dg in self.live}
        for d in self.emu.due(t, self.routes.link_up):
            if self.deliverable(d.dst):
                self.delay.add(t - d.t_sent)
                due[d.dst].append(M.Delivery(d.src, d.dst, seq, d.t_sent, t, d.msg))
        dead = tuple(sorted(self.agents - self.live))
        for dg in sorted(self.live):
            self.put(self.keys.tick(dg), self.tick(dg, seq, due[dg], dead, switches))
        self.period = (seq, set(self.live), sum(map(len, due.values())))
        self.released_at = time.monotonic()

    def drop_silent(self) -> None:
        """Lockstep: who has not answered the open period within ``answer_s`` leaves the run."""
        assert self.period is not None
        seq, waiting, _ = self.period
        for dg in sorted(waiting):
            self.live.discard(dg)
            self.unanswering.add(dg)
            self.dropped(dg, f"no AgentOut for period {seq} within {self.answer_s:g} s")
        waiting.clear()
        self.finish_period()

    def tick(
        self, dst: str, seq: int, deliveries: list[M.Delivery], dead: tuple[str, ...], switches: dict | None = None
    ) -> M.Tick:
        """The Tick of period ``seq`` to ``dst``; in a black start with its up links (an agent) or
        the plant's switch states (the DSO)."""
        black_start = self.routes.blackstart is not None
        up = tuple(sorted(self.routes.up.get(dst, ()))) if black_start and dst != DSO else None
        return M.Tick(dst, seq, len(deliveries), dead, up, switches if black_start and dst == DSO else None, deliveries)

    def on_out(self, out: M.AgentOut, t_sent: float) -> None:
        for msg in out.msgs:
            dsts = self.routes.destinations(out.src, msg)
            if self.mode == "lockstep":
                self.emu.send(out.src, out.t, msg, dsts)
            else:
                self.emu.send(out.src, t_sent * self.scale, (out.t, msg), dsts)
        self.answered(out)

    def answered(self, out: M.AgentOut) -> None:
        """Lockstep: ``out.src`` has answered for its period (forwarded or not)."""
        if self.period is not None and out.seq == self.period[0]:
            self.period[1].discard(out.src)
            self.finish_period()

    def finish_period(self) -> None:
        assert self.period is not None
        seq, waiting, total = self.period
        if not waiting:
            self.put(self.keys.tick("plant"), M.Tick("plant", seq, total, tuple(sorted(self.unanswering))))
            self.period = None
            if self.ahead:  # period seq + 1 begins here for the bridge: link changes are stamped with it
                nxt = seq + 1
                self.t = nxt * self.period_s
                self.apply_scheduled(self.t)
                self.apply_queued()
                self.release(nxt, self.t)

    def release_realtime(self) -> None:
        now = time.monotonic() * self.scale
        for d in self.emu.due(now, self.routes.link_up):
            t_sent, msg = d.msg
            if self.deliverable(d.dst):
                self.delay.add(now - d.t_sent)
                self.put(
                    self.keys.link(d.src, d.dst), M.Delivery(d.src, d.dst, 0, t_sent, t_sent + now - d.t_sent, msg)
                )

    def deliverable(self, dst: str) -> bool:
        """Whether ``dst`` is still in the run; a delivery to one that has left is counted and dropped."""
        if dst in self.live:
            return True
        self.to_dead += 1
        return False

    # -- link changes --------------------------------------------------------------------------
    def on_query(self, query) -> None:
        """Answer a link command: at once (show, a malformed one, realtime, no period to come) or,
        in lockstep during a run, at the next period start (``apply_queued``)."""
        try:
            cmd = M.decode(M.LinkCommand, query.payload.to_bytes() if query.payload is not None else b"")
        except M.BadMessage as exc:
            return self.reply(query, self.keys.admin_links, M.Reply(False, str(exc), self.t, self.emu.state()))
        periods_to_come = self.mode == "lockstep" and self.k is not None and not (self.done or self.ended)
        if periods_to_come and cmd.op != "show":
            return self.queued.append((query, cmd))
        self.answer(query, cmd)

    def answer(self, query, cmd: M.LinkCommand) -> None:
        try:
            reply = M.Reply(True, self.change(cmd), self.t, self.emu.state())
        except ValueError as exc:
            reply = M.Reply(False, str(exc), self.t, self.emu.state())
        self.reply(query, self.keys.admin_links, reply)

    def apply_queued(self) -> None:
        """Lockstep, at a period start (``self.t``): carry out the queued link commands, in order."""
        queued, self.queued = self.queued, []
        for query, cmd in queued:
            self.answer(query, cmd)

    def change(self, cmd) -> str:
        """Carry out a link command (``LinkEmulator.command``) and log it."""
        text = self.emu.command(cmd)
        if cmd.op != "show":
            self.event(f"links {text}")
            self.put(self.keys.link_table, M.LinkTable(self.t, text, self.emu.state()))
        return text

    def apply_scheduled(self, t: float) -> None:
        """Apply the scenario's link events due by sim time t ([[links.event]])."""
        while self.scheduled and self.scheduled[0].t <= t + 1e-12:
            self.change(self.scheduled.pop(0))
