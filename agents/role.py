"""The agent role: one converter's control laws behind one Zenoh session (docs/wire.md).

It listens to its measurements, its in-links (deliveries from the bridge), its lockstep tick and
the run's liveliness, and every period publishes ``AgentOut(seq=k)`` (with its ``Consensus``
message if the law sends one) and then ``SetPoint(seq=k)``.

* lockstep: period k is stepped once ``Meas(k)``, ``Tick(k)`` and the tick's n deliveries of
  period k are all in (any arrival order). An in-neighbour leaves the consensus sums from the
  period whose ``Tick.dead`` lists it, so that every agent drops it in the same period.
* realtime: the newest ``Meas`` is stepped at once with the deliveries received since the last
  step; older measurements still queued are dropped (counted as ``stale``), so a late agent
  catches up instead of answering the past. A neighbour leaves the sums when its liveliness
  token goes.

The agent ends on a stop (signal or ``Control("stop")``) or when the plant leaves the run.
"""

from __future__ import annotations

from gridswarm.agents.secondary import Output, SecondaryAgent
from gridswarm.bridge import messages as M
from gridswarm.bridge.role import Role

from gridswarm.scenario import Scenario


def agent_messages(dg: str, meas: M.Meas, out: Output) -> tuple[M.AgentOut, M.SetPoint]:
    """What agent ``dg`` publishes for the period of ``meas`` after its law returned ``out``."""
    b = out.broadcast
    msg = None if b is None else M.Consensus(dg, b.seq, b.t, b.omega, b.mp_p, b.nq_q, b.v, b.active)
    return M.AgentOut(dg, meas.seq, meas.t, msg), M.SetPoint(dg, meas.seq, meas.t, out.omega_star, out.e_star)


def secondary_law(scenario: Scenario, dg: str) -> SecondaryAgent:
    """Agent ``dg``'s secondary control as the scenario configures it."""
    swarm = scenario.needs_swarm()
    if dg not in swarm.agents:
        raise ValueError(f"{dg!r} is not a converter of {scenario.name} ({', '.join(swarm.agents)})")
    return SecondaryAgent(
        dg, swarm.graph.in_neighbours(dg), swarm.graph.pinning.get(dg, 0.0), swarm.secondary, swarm.plant.period_s
    )


class AgentRole(Role):
    role = "agent"

    def __init__(self, scenario: Scenario, dg: str, run: str, endpoint: str, mode: str, **kw):
        super().__init__(run, endpoint, dg, **kw)
        self.law = secondary_law(scenario, dg)
        self.dg, self.lockstep = dg, mode == "lockstep"
        self.meas: dict[int, M.Meas] = {}  # lockstep buffers by period
        self.ticks: dict[int, M.Tick] = {}
        self.deliveries: dict[int, list[M.Delivery]] = {}
        self.received: list[M.Delivery] = []  # realtime: deliveries since the last step
        self.last_seq = -1
        self.steps = self.stale = 0
        self.plant_seen = False

    def declare(self) -> None:
        k = self.keys
        self.pub_out, self.pub_cmd = self.publisher(k.agent_out(self.dg)), self.publisher(k.cmd(self.dg))
        self.listen(k.meas(self.dg), "Meas")
        self.listen(k.tick(self.dg), "Tick")
        for src in self.law.a:
            self.listen(k.link(src, self.dg), "Delivery")
        self.listen_alive()

    def counters(self) -> dict:
        law = self.law
        return dict(
            steps=self.steps,
            stale=self.stale,
            malformed=self.malformed,
            sent=law.sent,
            received=law.received,
            ignored=law.ignored,
        )

    def main(self) -> int:
        while not self.stop.is_set():
            item = self.next(0.1)
            if item is None:
                continue
            if item.tag == "alive":
                if self.on_alive(item.key, item.data):
                    return 0
                continue
            msg = self.decode(item, {"Meas": M.Meas, "Tick": M.Tick, "Delivery": M.Delivery}[item.tag])
            if msg is None:
                continue
            if getattr(msg, "dg", self.dg) != self.dg or getattr(msg, "dst", self.dg) != self.dg:
                self.bad(f"{item.key}: {item.tag} addressed to another DG: {msg}")
            elif self.lockstep:
                self.lockstep_item(item.key, msg)
            elif isinstance(msg, M.Delivery):
                self.received.append(msg)
            elif msg.seq > self.last_seq:
                self.step(self.newest(msg), self.received)
                self.received = []
        return 0

    def on_alive(self, who: str, up: bool) -> bool:
        """Track the plant and (realtime) the in-neighbours; True when the plant has left."""
        role, _, ident = who.partition("/")
        if role == "plant":
            self.plant_seen |= up
            if not up and self.plant_seen:
                self.event("the plant left the run: stopping")
                return True
        elif role == "agent" and not self.lockstep and ident in self.law.a:
            self.notice(ident, up)
        return False

    def newest(self, meas: M.Meas) -> M.Meas:
        """Realtime: the newest measurement among ``meas`` and those already queued (the older are
        dropped and counted); the deliveries queued meanwhile are kept for this step."""
        later = []
        while (item := self.next(0)) is not None:
            if item.tag == "Meas" and (m := self.decode(item, M.Meas)) is not None and m.dg == self.dg:
                if m.seq > meas.seq:
                    meas, self.stale = m, self.stale + 1
                else:
                    self.stale += 1
            elif item.tag == "Delivery" and (d := self.decode(item, M.Delivery)) is not None and d.dst == self.dg:
                self.received.append(d)
            else:
                later.append(item)
        for item in later:
            self.inbox.put(item)
        return meas

    def lockstep_item(self, key: str, msg) -> None:
        if msg.seq <= self.last_seq:
            return self.bad(f"{key}: stale {type(msg).__name__} seq {msg.seq} (last stepped {self.last_seq})")
        k = msg.seq
        if isinstance(msg, M.Meas):
            self.meas[k] = msg
        elif isinstance(msg, M.Tick):
            self.ticks[k] = msg
        else:
            self.deliveries.setdefault(k, []).append(msg)
        if k in self.meas and k in self.ticks and len(self.deliveries.get(k, ())) >= self.ticks[k].n:
            self.t = self.meas[k].t
            for j in self.law.a:
                self.notice(j, j not in self.ticks[k].dead)
            self.step(self.meas.pop(k), self.deliveries.pop(k, []))
            for buf in (self.meas, self.ticks, self.deliveries):
                for j in [j for j in buf if j <= k]:
                    del buf[j]

    def notice(self, j: str, alive: bool) -> None:
        """In-neighbour j joined or left: it enters or leaves the consensus sums (an event says so)."""
        if alive == (j in self.law.dropped):
            (self.law.restore_neighbour if alive else self.law.drop_neighbour)(j)
            self.event(f"in-neighbour {j} {'back in' if alive else 'left'} the consensus sums")

    def step(self, meas: M.Meas, deliveries: list[M.Delivery]) -> None:
        self.t = meas.t
        out, sp = agent_messages(self.dg, meas, self.law.step(meas, [d.msg for d in deliveries]))
        self.pub_out.put(M.encode(out))
        self.pub_cmd.put(M.encode(sp))
        self.steps += 1
        self.last_seq = meas.seq
