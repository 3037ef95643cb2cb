"""The agent role: one converter's control laws behind one Zenoh session (docs/wire.md).

``AgentCore`` is the agent without I/O: its secondary law (the consensus secondary of Section 2.7,
or the incremental secondary of Section 2.8 under a dispatch), its economic-dispatch runs (Chapter
5), or, in a black start, its protocol agent and secondary together (Chapter 6, ``BlackStartDG``),
and the messages it publishes; the in-process reference drives the very same object.
``AgentRole`` wraps it in a process: it listens to its measurements, its in-links (deliveries from
the bridge), its lockstep tick and the run's liveliness, and every period publishes
``AgentOut(seq=k)`` (the messages of every layer it sends for period k) and then ``SetPoint(seq=k)``.

* lockstep: period k is stepped once ``Meas(k)`` and ``Tick(k)``, which carries the period's
  deliveries, are both in (either order). An in-neighbour leaves the consensus sums from the
  period whose ``Tick.dead`` lists it, so that every agent drops it in the same period.
* realtime: the newest ``Meas`` is stepped at once with the deliveries received since the last
  step; older measurements still queued are dropped (counted as ``stale``), so a late agent
  catches up instead of answering the past. A neighbour leaves the sums when its liveliness
  token goes.

In a black start the tick also says which of the DG's links are up (both ends powered), in
realtime too: the agent steps with the newest it has.

The agent ends on a stop (signal or ``Control("stop")``) or when the plant leaves the run.
"""

from __future__ import annotations

import math
import time
from collections import Counter

import msgspec

from gridswarm.agents import plausible
from gridswarm.agents.blackstart_dg import BlackStartDG
from gridswarm.agents.incremental import IncrementalAgent
from gridswarm.agents.secondary import Broadcast, SecondaryAgent
from gridswarm.agents.sync import SyncLeader
from gridswarm.bridge import messages as M
from gridswarm.bridge.access import agent_principal
from gridswarm.bridge.lag import Lag
from gridswarm.bridge.role import Role
from gridswarm.scenario import Scenario

_T_EPS = 1e-9  # [s] tolerance on t >= t_next for t = k T_s in floating point
PERIOD_SEQ = (M.Consensus, M.Incremental, M.ControlData)  # payloads whose seq is the sender's period k


def payload(dg: str, b) -> M.Consensus | M.Incremental:
    """The wire message of a secondary law's broadcast ``b`` of agent ``dg``."""
    if isinstance(b, Broadcast):
        return M.Consensus(dg, b.seq, b.t, b.omega, b.mp_p, b.nq_q, b.v, b.active)
    return M.Incremental(
        dg,
        b.seq,
        b.t,
        b.dw_ref,
        b.dw,
        b.k_dp,
        b.dv,
        b.dq,
        None if math.isnan(b.dc) else b.dc,
        b.sat,
        b.leader,
        b.epoch,
        b.active,
    )


class AgentCore:
    """Agent ``dg`` of scenario ``sc``, stepped once per control period: ``step(meas, deliveries)``
    returns the period's ``AgentOut``, its ``SetPoint`` and any ``DispatchStatus`` to publish.

    Dispatch runs (when the scenario has [dispatch]): run n starts at t = start_s + n period_s from
    the measured P_i (5.20), after the unit's cost in force at that time is taken; dispatch messages
    are handled as they are delivered; when the agent's run is done its P* and lambda_v go to the
    incremental secondary as the tertiary set point. A waiting agent re-sends the messages of its
    last two iterations every ``retransmit_s`` without progress (a lost message is sent again; a
    neighbour is never more than one iteration ahead, and the receivers drop duplicates), until it
    and all its neighbours are done. In-neighbours that have left the run are left out of the next
    run (they leave every neighbour's graph together, which keeps it balanced).

    Every delivery is checked first (``agents/plausible.py``): one with a non-finite or
    out-of-range value, a period index from the future or a dispatch run that has not begun is
    counted per sender (``implausible``), noted for the log (``notes``: the first and every
    ``plausible.LOG_EVERY``-th per sender) and dropped, as if the sender had been silent: the laws
    keep its last good value, and its next genuine message is taken again."""

    def __init__(self, sc: Scenario, dg: str):
        swarm = sc.needs_swarm()
        if dg not in swarm.agents:
            raise ValueError(f"{dg!r} is not a converter of {sc.name} ({', '.join(swarm.agents)})")
        self.dg, self.period_s = dg, swarm.plant.period_s
        d = sc.dispatch
        self.dispatch = d if d is not None and dg in d.names else None
        self.sync_leader = sc.sync is not None and sc.sync.leader == dg
        bs = sc.blackstart
        self.blackstart = BlackStartDG(bs.make_agent(dg), swarm.secondary, self.period_s) if bs is not None else None
        if self.blackstart is not None:
            self.law = self.blackstart.law
        elif self.dispatch is not None and self.dispatch.incremental is not None:
            self.law = self.dispatch.incremental_agent(dg, self.period_s)
        elif self.sync_leader:
            self.law = SyncLeader.from_scenario(sc)
        else:
            self.law = SecondaryAgent(
                dg, swarm.graph.in_neighbours(dg), swarm.graph.pinning.get(dg, 0.0), swarm.secondary, self.period_s
            )
        self.s_base_mw = sc.needs_system().bases.s_va / 1e6
        self.ed = self.dispatch.icost_agent(dg) if self.dispatch is not None else None
        self.ed_graph = dict(self.ed.a) if self.ed is not None else {}
        self.run = -1  # the newest dispatch run started
        self.costs = self.dispatch.costs if self.dispatch is not None else None
        self.ed_kept: list[M.Dispatch] = []  # this run's messages of the last two iterations
        self.ed_mark: tuple = ()  # (run, k, sub, done) at the last progress
        self.ed_quiet_since = 0.0  # [s] sim time of the last progress
        self.ed_sent = self.ed_resent = 0
        self.ed_applied = -1  # the run whose result the secondary has
        self.ed_reported: tuple = ()  # (run, k, done) of the last DispatchStatus
        self.request_id = 0  # the sync leader's close requests so far
        self.bounds = plausible.bounds_of(sc)
        self.implausible: Counter[str] = Counter()  # deliveries dropped as implausible, per sender
        self.notes: list[str] = []  # what the role should log (implausible deliveries, rate-limited)

    # -- the secondary law's neighbours (liveness) -----------------------------------------------
    @property
    def a(self) -> dict:
        return self.law.a

    @property
    def dropped(self) -> set:
        return self.law.dropped

    def drop_neighbour(self, j: str) -> None:
        self.law.drop_neighbour(j)

    def restore_neighbour(self, j: str) -> None:
        self.law.restore_neighbour(j)

    def counters(self) -> dict:
        law = self.law
        out = dict(sent=law.sent, received=law.received, ignored=law.ignored, implausible=dict(self.implausible))
        if self.ed is not None:
            out.update(dispatch_runs=self.run + 1, dispatch_sent=self.ed_sent, dispatch_resent=self.ed_resent)
        if self.blackstart is not None:
            bs = self.blackstart.agent
            out.update(protocol_sent=dict(bs.sent), protocol_forwarded=dict(bs.forwarded), dso_sent=dict(bs.sent_dso))
        return out

    # -- one period ----------------------------------------------------------------------------
    def step(
        self, meas: M.Meas, deliveries: list[M.Delivery], up: tuple[str, ...] | None = None
    ) -> tuple[M.AgentOut, M.SetPoint, list]:
        """Period ``meas.seq``; ``up``: in a black start, the neighbours whose link is up."""
        # one order whatever the arrival order across links (each link keeps its own order)
        deliveries = sorted((d for d in deliveries if self.plausible(d, meas.seq)), key=lambda d: d.src)
        if self.blackstart is not None:
            return self.black_start_step(meas, deliveries, up)
        reports = [d.msg for d in deliveries if isinstance(d.msg, (M.Consensus, M.Incremental))]
        status: list = []
        if self.sync_leader:
            out = self.leader_step(meas, reports, deliveries, status)
        else:
            out = self.law.step(meas, reports)
        msgs: list = [] if out.broadcast is None else [payload(self.dg, out.broadcast)]
        if self.sync_leader and out.request is not None:
            q = out.request
            self.request_id += 1
            msgs.append(
                M.CloseRequest(
                    self.dg, self.request_id, q.t, q.kind, q.target, q.reason, q.theta_diff, q.dfreq_hz, q.dv, q.held_s
                )
            )
        if self.ed is not None:
            msgs += self.dispatch_step(meas, [d.msg for d in deliveries if isinstance(d.msg, M.Dispatch)])
            status += self.dispatch_status(meas.t)
        return (
            M.AgentOut(self.dg, meas.seq, meas.t, msgs),
            M.SetPoint(self.dg, meas.seq, meas.t, out.omega_star, out.e_star),
            status,
        )

    def plausible(self, d: M.Delivery, k: int) -> bool:
        """Whether delivery ``d`` may reach the laws at period k; if not, it is counted and noted."""
        msg = d.msg
        why = plausible.implausible(msg, self.bounds)
        if why is None and isinstance(msg, PERIOD_SEQ):
            why = plausible.future(msg.seq, k, self.bounds)
        if why is None and isinstance(msg, M.Dispatch) and not 0 <= msg.run <= self.run + 1:
            why = f"dispatch run {msg.run} while run {self.run} is the newest begun"
        if why is None:
            return True
        self.implausible[d.src] += 1
        n = self.implausible[d.src]
        if n == 1 or n % plausible.LOG_EVERY == 0:
            self.notes.append(
                f"implausible {type(msg).__name__} #{n} from {d.src} dropped (its last good value is kept): {why}"
            )
        return False

    def black_start_step(self, meas: M.Meas, deliveries: list[M.Delivery], up: tuple[str, ...] | None):
        assert self.blackstart is not None
        inbox = [d.msg for d in deliveries if isinstance(d.msg, M.DG_MESSAGES + M.DSO_MESSAGES)]
        p = self.blackstart.step(meas, inbox, up)
        status = [] if p.state is None else [M.BlackStartStatus(self.dg, meas.t, *p.state)]
        return (
            M.AgentOut(self.dg, meas.seq, meas.t, [*p.send, *p.to_dso]),
            M.SetPoint(self.dg, meas.seq, meas.t, p.omega_star, p.e_star, p.contactor),
            status,
        )

    def leader_step(self, meas: M.Meas, reports: list, deliveries: list[M.Delivery], status: list):
        """The sync leader's period: the newest PCC measurement delivered (with the breaker state it
        reports) and the DSO's answer to the newest close request go to the law; its mode and what
        it saw go out as a SyncStatus."""
        pcc = max((d.msg for d in deliveries if isinstance(d.msg, M.Pcc)), key=lambda p: p.t, default=None)
        if pcc is not None and pcc.dfreq is None:  # the law takes NaN for "not measured"
            pcc = msgspec.structs.replace(pcc, dfreq=math.nan)
        replies = [d.msg for d in deliveries if isinstance(d.msg, M.CloseReply) and d.msg.id == self.request_id]
        out = self.law.step(
            meas,
            reports,
            pcc=pcc,
            breaker_closed=None if pcc is None else pcc.closed,
            reply=replies[-1] if replies else None,
        )
        held = self.law.pcc
        status.append(
            M.SyncStatus(
                self.dg, meas.t, int(out.state), None if held is None else held.theta_diff, out.delta_omega, out.note
            )
        )
        return out

    def dispatch_step(self, meas: M.Meas, received: list[M.Dispatch]) -> list[M.Dispatch]:
        d, ed, t = self.dispatch, self.ed, meas.t
        costs = d.costs_at(t)
        if costs is not self.costs:
            self.costs = costs
            ed.unit = costs.unit(self.dg)
            if isinstance(self.law, IncrementalAgent):
                self.law.unit = ed.unit
        out = []
        if t >= d.start_s + (self.run + 1) * d.period_s - _T_EPS:
            self.run += 1
            self.ed_kept = []
            ed.set_neighbours({j: w for j, w in self.ed_graph.items() if j not in self.law.dropped})
            out += ed.start(self.run, meas.p_f * self.s_base_mw)
        for m in received:
            out += ed.receive(m)
        wire = [M.Dispatch(**m._asdict()) for m in out]
        self.ed_kept = [m for m in self.ed_kept if m.k >= ed.k - 1] + wire
        again = []
        if ed.progress != self.ed_mark:
            self.ed_mark, self.ed_quiet_since = ed.progress, t
        elif t - self.ed_quiet_since >= d.retransmit_s - _T_EPS and not (ed.done and ed.neighbours_done):
            again = [m for m in self.ed_kept if m not in wire]
            self.ed_resent += len(again)
            self.ed_quiet_since = t
        self.ed_sent += len(wire) + len(again)
        if ed.done and self.ed_applied < ed.run and isinstance(self.law, IncrementalAgent):
            r = ed.result()
            self.law.set_dispatch(r.p_mw, r.lam_v)
            self.ed_applied = ed.run
        return wire + again

    def dispatch_status(self, t: float) -> list[M.DispatchStatus]:
        ed = self.ed
        if self.run < 0 or self.ed_reported == (ed.run, ed.k, ed.done):
            return []
        self.ed_reported = (ed.run, ed.k, ed.done)
        r = ed.result()
        return [M.DispatchStatus(self.dg, t, r.run, r.k, r.p_mw, r.lam_v, r.sat, r.done, r.converged, self.ed_sent)]


def black_start_sources(sc: Scenario, dg: str) -> set[str]:
    """Whom ``dg`` hears from in a black start: its available neighbours, and the DSO for the leader."""
    bs = sc.blackstart
    if bs is None:
        return set()
    return {bs.agents[k - 1] for k in bs.neighbours(dg)} | ({"dso"} if bs.leader == dg else set())


class AgentRole(Role):
    role = "agent"

    def __init__(self, scenario: Scenario, dg: str, run: str, endpoint: str, mode: str, **kw):
        super().__init__(run, endpoint, dg, **kw)
        self.core = AgentCore(scenario, dg)
        self.dg, self.lockstep = dg, mode == "lockstep"
        self.meas: dict[int, M.Meas] = {}  # lockstep buffers by period
        self.meas_sent: dict[int, float] = {}  # when the plant put each [s, monotonic]
        self.ticks: dict[int, M.Tick] = {}
        self.received: list[M.Delivery] = []  # realtime: deliveries since the last step
        self.pending: tuple[M.Meas, float] | None = None  # realtime: the newest measurement not stepped yet
        self.meas_age = Lag()  # [wall s] from the plant's put of a measurement to the step on it
        self.last_seq = -1
        self.steps = self.stale = 0
        self.plant_seen = False
        self.up: tuple[str, ...] | None = None  # realtime black start: the newest tick's up links
        self.sources = sorted(
            set(self.core.a)
            | set(self.core.ed_graph)
            | ({"PCC", "dso"} if self.core.sync_leader else set())
            | black_start_sources(scenario, dg)
        )

    @property
    def principal(self) -> str:
        return agent_principal(self.dg)

    def declare(self) -> None:
        k = self.keys
        self.pub_out, self.pub_cmd = self.publisher(k.agent_out(self.dg)), self.publisher(k.cmd(self.dg))
        self.pub_status = self.publisher(k.dispatch_status(self.dg))
        self.pub_sync = self.publisher(k.sync_status(self.dg))
        self.pub_blackstart = self.publisher(k.blackstart_status(self.dg))
        self.listen(k.meas(self.dg), "Meas", timed=True)
        self.listen(k.tick(self.dg), "Tick")
        for src in self.sources if not self.lockstep else ():  # lockstep: in the Tick
            self.listen(k.link(src, self.dg), "Delivery")
        self.listen_alive()

    def counters(self) -> dict:
        return dict(
            steps=self.steps,
            stale=self.stale,
            malformed=self.malformed,
            meas_age_s=self.meas_age.report(),
            **self.core.counters(),
        )

    def main(self) -> int:
        while not self.stop.is_set():
            item = self.next(0.1)
            if item is not None and self.take(item):
                return 0
            if self.pending is not None and self.inbox.empty():  # realtime: nothing newer queued
                (meas, sent_at), self.pending = self.pending, None
                self.step(meas, self.received, self.up, sent_at)
                self.received = []
        return 0

    def take(self, item) -> bool:
        """Handle one inbox item; True when the plant has left the run."""
        if item.tag == "alive":
            return self.on_alive(item.key, item.data)
        msg = self.decode(item, {"Meas": M.Meas, "Tick": M.Tick, "Delivery": M.Delivery}[item.tag])
        if msg is None:
            return False
        if getattr(msg, "dg", self.dg) != self.dg or getattr(msg, "dst", self.dg) != self.dg:
            self.bad(f"{item.key}: {item.tag} addressed to another DG: {msg}")
        elif self.lockstep:
            self.lockstep_item(item.key, msg, item.sent_at)
        elif isinstance(msg, M.Delivery):
            self.received.append(msg)
        elif isinstance(msg, M.Tick):
            self.up = msg.up
        else:
            self.newest(msg, item.sent_at)
        return False

    def on_alive(self, who: str, up: bool) -> bool:
        """Track the plant and (realtime) the in-neighbours; True when the plant has left."""
        role, _, ident = who.partition("/")
        if role == "plant":
            self.plant_seen |= up
            if not up and self.plant_seen:
                self.event("the plant left the run: stopping")
                return True
        elif role == "agent" and not self.lockstep and ident in self.core.a:
            self.notice(ident, up)
        return False

    def newest(self, meas: M.Meas, sent_at: float) -> None:
        """Realtime: keep ``meas`` for the next step if it is the newest measurement; an older one,
        or the one it replaces, is dropped and counted as ``stale`` (the step waits until nothing
        is queued, so a measurement that arrives while a step is computed replaces its
        predecessor too, and a late agent catches up instead of answering the past)."""
        newest = self.pending[0].seq if self.pending is not None else self.last_seq
        if meas.seq <= newest:
            self.stale += 1
            return
        if self.pending is not None:
            self.stale += 1
        self.pending = (meas, sent_at)

    def lockstep_item(self, key: str, msg, sent_at: float) -> None:
        if msg.seq <= self.last_seq:
            return self.bad(f"{key}: stale {type(msg).__name__} seq {msg.seq} (last stepped {self.last_seq})")
        k = msg.seq
        if isinstance(msg, M.Meas):
            self.meas[k], self.meas_sent[k] = msg, sent_at
        elif isinstance(msg, M.Tick):
            if any(d.dst != self.dg for d in msg.deliveries):
                return self.bad(f"{key}: Tick {k} carries deliveries to another DG")
            self.ticks[k] = msg
        if k in self.meas and k in self.ticks:
            tick = self.ticks[k]
            self.t = self.meas[k].t
            for j in self.core.a:
                self.notice(j, j not in tick.dead)
            self.step(self.meas.pop(k), tick.deliveries, tick.up, self.meas_sent.pop(k))
            for buf in (self.meas, self.meas_sent, self.ticks):
                for j in [j for j in buf if j <= k]:
                    del buf[j]

    def notice(self, j: str, alive: bool) -> None:
        """In-neighbour j joined or left: it enters or leaves the consensus sums (an event says so)."""
        if alive == (j in self.core.dropped):
            (self.core.restore_neighbour if alive else self.core.drop_neighbour)(j)
            self.event(f"in-neighbour {j} {'back in' if alive else 'left'} the consensus sums")

    def step(self, meas: M.Meas, deliveries: list[M.Delivery], up: tuple[str, ...] | None, sent_at: float) -> None:
        """Period ``meas.seq``; ``sent_at``: when the plant put ``meas`` [s, monotonic], for its age."""
        self.t = meas.t
        self.meas_age.add(time.monotonic() - sent_at)
        out, sp, status = self.core.step(meas, deliveries, up)
        for note in self.core.notes:
            self.event(note, "warn")
        self.core.notes.clear()
        self.pub_cmd.put(M.encode(sp))  # first: the plant's period waits for it
        self.pub_out.put(M.encode(out))
        for s in status:
            pub = {M.SyncStatus: self.pub_sync, M.BlackStartStatus: self.pub_blackstart}.get(type(s), self.pub_status)
            pub.put(M.encode(s))
        self.steps += 1
        self.last_seq = meas.seq
