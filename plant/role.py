"""The plant role: ``PlantCore`` behind Zenoh (docs/wire.md, "Lockstep" and "Realtime").

Every period k it publishes ``Meas(k)`` per converter, the ``Clock`` and, every
``profile_every`` periods, the feeder ``Profile``; it takes ``SetPoint``s from each agent's own
key, breaker operations as queries (``BreakerCommand`` -> ``Reply``), and integrates to t_{k+1}.

* lockstep: period k ends when every live agent has answered for k (a refused set point is an
  answer: the plant keeps the previous one and logs the refusal) and the bridge's ``Tick(k)``
  says every delivery of period k is out. A lockstep run needs its bridge: one that is missing at
  the start or leaves during the run ends the run with an error (``RunError``). An agent is
  dropped, as if it had left, when the bridge's Tick names it in ``dead`` (it did not answer the
  bridge) or when its set point is still missing ``answer_s`` wall seconds after the bridge
  closed the period; its converter holds its last set point.
* realtime: period k starts at wall time t_k / scale; whatever arrived by then is used; late
  periods are counted as deadline misses. The bridge leaving ends the run too (the agents would
  go deaf).

The last ``Clock`` of a run that reached its end has ``done`` set: that, not an event, tells the
other processes the run is complete.
"""

from __future__ import annotations

import math
import os
import time

from gridswarm.agents.sync import SyncParams, closing_conditions
from gridswarm.bridge import messages as M
from gridswarm.bridge.lag import Lag
from gridswarm.bridge.role import Item, Role
from gridswarm.bridge.routes import ticks_ahead
from gridswarm.errors import RunError
from gridswarm.plant.core import Command, PccReading, PlantCore, Readings
from gridswarm.plant.events import Breaker
from gridswarm.scenario import Scenario

BRIDGE = "bridge/bridge"
LOG_REFUSED_EVERY = 100  # after the first refusal of a converter, log every n-th


def meas_messages(k: int, t: float, names: list[str], r: Readings) -> list[M.Meas]:
    """The ``Meas`` messages of period k (t = k T_s [s]) from the plant's readings."""
    return [
        M.Meas(
            dg=dg,
            seq=k,
            t=t,
            freq=float(r.freq[i]),
            v=float(r.v[i]),
            p_f=float(r.p_f[i]),
            q_f=float(r.q_f[i]),
            v_pcc=float(r.v_pcc[i]),
            theta_pcc=float(r.theta_pcc[i]),
            w_star=float(r.w_star[i]),
            e_star=float(r.e_star[i]),
            m_p=float(r.m_p[i]),
            n_q=float(r.n_q[i]),
            in_service=bool(r.in_service[i]),
            theta_o=float(r.theta_o[i]),
            pcc_closed=bool(r.pcc_closed[i]),
        )
        for i, dg in enumerate(names)
    ]


def pcc_message(p: PccReading | None) -> M.Pcc | None:
    """The wire form of the plant's PCC reading (a slip not measured yet goes as None)."""
    if p is None:
        return None
    return M.Pcc(p.t, p.theta_diff, None if math.isnan(p.dfreq) else p.dfreq, p.dv, p.p_pcc, p.closed)


def command(sp: M.SetPoint) -> Command:
    return Command(sp.dg, sp.seq, sp.omega_star, sp.e_star, sp.contactor)


def black_start_state(core: PlantCore, bs) -> dict:
    """The Clock's black-start fields now: the converters whose PCC is powered (above the
    protocol's v_powered_pu) and the plan's line switches (name -> closed)."""
    if bs is None:
        return {}
    on = core.powered(bs.protocol.v_powered_pu)
    return dict(
        powered=tuple(dg for dg, p in zip(core.names, on) if p),
        switches={s: core.breaker_closed(s) for s in bs.plan.switches},
    )


class BreakerService:
    """The plant's switching service (the plant/breaker queryable; the reference calls it too).

    A command with an ``op_id`` it has answered before gets the same answer again and operates
    nothing (the DSO repeats a request whose reply it did not get)."""

    def __init__(self, core: PlantCore, sync: SyncParams | None):
        self.core, self.sync = core, sync
        self.answered: dict[int, M.Reply] = {}

    def __call__(self, cmd: M.BreakerCommand) -> M.Reply:
        if cmd.op_id is not None and cmd.op_id in self.answered:
            first = self.answered[cmd.op_id]
            return M.Reply(first.ok, f"repeated operation {cmd.op_id}: {first.text}", self.core.t)
        reply = operate_breaker(self.core, self.sync, cmd)
        if cmd.op_id is not None:
            self.answered[cmd.op_id] = reply
        return reply


def operate_breaker(core: PlantCore, sync: SyncParams | None, cmd: M.BreakerCommand) -> M.Reply:
    """Carry out ``cmd`` on the plant, or refuse it with the reason: a breaker already in the asked
    state is not operated again, and (cases with [sync]) the grid breaker is closed only while the
    closing conditions hold at the plant's own PCC measurement of this period."""
    t = core.t
    try:
        now = core.breaker_closed(cmd.target)
    except ValueError as exc:
        return M.Reply(False, str(exc), t)
    if now == cmd.closed:
        return M.Reply(False, f"{cmd.target} is {'closed' if now else 'open'} already: not operated", t)
    if cmd.closed and cmd.target == "grid" and sync is not None:
        pcc = core.last_pcc
        if pcc is None:
            return M.Reply(False, "grid close refused: no PCC measurement yet", t)
        ok, why = closing_conditions(pcc.theta_diff, pcc.dfreq * core.model.system.bases.f_hz, pcc.dv, sync)
        if not ok:
            return M.Reply(False, f"grid close refused by the plant at t = {t:.4f} s: {why}", t)
    try:
        core.operate(Breaker(cmd.target, cmd.closed))
    except ValueError as exc:
        return M.Reply(False, str(exc), t)
    return M.Reply(True, f"{cmd.target} {'closed' if cmd.closed else 'opened'} at t = {t:.4f} s", t)


def realtime_priority() -> str | None:
    """Ask for SCHED_FIFO (priority 10) so that the plant meets its period deadlines next to the
    agents on a small machine; None when the OS refuses (not root, no CAP_SYS_NICE)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        return "SCHED_FIFO priority 10"
    except (PermissionError, OSError, AttributeError):
        return None


class PlantRole(Role):
    role = "plant"

    def __init__(
        self,
        scenario: Scenario,
        run: str,
        endpoint: str,
        mode: str,
        scale: float,
        duration: float,
        wait_for_peers: float = 60.0,
        **kw,
    ):
        super().__init__(run, endpoint, "plant", **kw)
        swarm = scenario.needs_swarm()
        self.core = PlantCore(
            scenario.needs_system(), scenario.events, scenario.run.step, scenario.run.solver, swarm.plant
        )
        self.sync = scenario.sync.params if scenario.sync is not None else None
        self.blackstart = scenario.blackstart
        self.breakers = BreakerService(self.core, self.sync)
        self.mode, self.scale, self.lockstep = mode, scale, mode == "lockstep"
        self.n_periods = int(round(duration / swarm.plant.period_s))
        self.wait_for_peers = wait_for_peers
        self.alive: set[str] = set()
        self.agent_of = {f"agent/{dg}": dg for dg in self.core.names}
        self.live_agents: set[str] = set()  # the converters whose agent is in the run
        self.unanswering: set[str] = set()  # lockstep: agents dropped for not answering, for good
        self.pending: dict[str, Command] = {}  # newest accepted set point per converter, not yet applied
        self.answered: set[str] = set()  # lockstep: agents that answered for the current period
        self.ticks: set[int] = set()  # lockstep: periods the bridge has closed
        self.bridge_lag = 1 if self.lockstep and ticks_ahead(scenario) else 0  # periods it may close late
        self.misses, self.late_max, self.rtf = 0, 0.0, 0.0
        self.published: dict[int, int] = {}  # period -> when its measurements went out [ns since the epoch]
        self.setpoint_age = Lag()  # [wall s] from the measurements of period k to a set point for k
        self.refused_late = 0  # set points refused for being older than stale_periods

    def declare(self) -> None:
        k = self.keys
        self.pub_meas = {dg: self.publisher(k.meas(dg)) for dg in self.core.names}
        self.pub_clock = self.publisher(k.clock)
        self.pub_profile = self.publisher(k.profile)
        self.listen(f"{k.root}/plant/cmd/*", "cmd")
        self.listen(k.tick("plant"), "tick")
        self.listen_alive()
        self.serve(k.breaker, "breaker")

    def counters(self) -> dict:
        return dict(
            periods=self.core.k,
            deadline_misses=self.misses,
            refused=dict(self.core.refused),
            refused_late=self.refused_late,
            setpoint_age_s=self.setpoint_age.report(),
            contactor_refused=dict(self.core.contactor_refused),
            malformed=self.malformed,
        )

    # -- start-up ------------------------------------------------------------------------------
    def wait_for(self, ready, timeout: float) -> bool:
        """Handle inbox items until ``ready()`` or ``timeout`` s or a stop; returns ready()."""
        deadline = time.monotonic() + timeout
        while not ready() and not self.stop.is_set() and time.monotonic() < deadline:
            self.handle(self.next(0.01))
        return ready()

    def start_up(self) -> None:
        agents = set(self.agent_of)
        self.wait_for(lambda: agents | {BRIDGE} <= self.alive, self.wait_for_peers)
        if self.stop.is_set():
            return
        if BRIDGE not in self.alive:
            raise RunError(f"no bridge came up within {self.wait_for_peers:g} s: the swarm cannot run without it")
        missing = sorted(agents - self.alive)
        if missing:
            self.event(f"starting without {', '.join(missing)} (their converters hold their set points)", "warn")
        consumed = [self.pub_meas[dg] for dg in self.core.names if dg in self.live_agents]
        if "recorder/recorder" in self.alive:  # it records every key from period 0 on
            consumed += [*self.pub_meas.values(), self.pub_clock, self.pub_profile]
        # A live peer's subscription reaches this session through the router some time after its
        # liveliness token may have: a put before that is dropped, so wait for the routes.
        self.wait_for(lambda: all(p.matching_status.matching for p in consumed), self.wait_for_peers)
        if not self.lockstep:
            self.event(f"real-time scheduling: {realtime_priority() or 'not permitted, normal priority'}")

    # -- the inbox -----------------------------------------------------------------------------
    def handle(self, item: Item | None) -> None:
        if item is None:
            return
        if item.tag == "alive":
            self.on_alive(item.key, item.data)
        elif item.tag == "cmd":
            sp = self.decode(item, M.SetPoint)
            if sp is not None:
                self.on_setpoint(item.key.rsplit("/", 1)[-1], sp, item.received_ns)
        elif item.tag == "tick":
            tick = self.decode(item, M.Tick)
            if tick is not None:
                self.ticks.add(tick.seq)
                for dg in set(tick.dead) & self.live_agents:
                    self.drop(dg, f"the bridge dropped it in period {tick.seq}")
        elif item.tag == "breaker":
            self.on_breaker(item.data)

    def on_alive(self, who: str, up: bool) -> None:
        dg = self.agent_of.get(who)
        if up:
            self.alive.add(who)
            if dg is not None and dg not in self.unanswering:
                self.live_agents.add(dg)
            return
        self.alive.discard(who)
        self.live_agents.discard(dg)
        if who == BRIDGE and self.core.k > 0:
            raise RunError(f"the bridge left at t = {self.core.t:.3f} s: the agents can no longer talk")
        if who.startswith("agent/") and self.core.k > 0:
            self.event(f"{who} left at t = {self.core.t:.3f} s: its converter holds its last set point", "warn")

    def drop(self, dg: str, why: str) -> None:
        """Lockstep: agent ``dg`` no longer answers; the run goes on without it, for good."""
        self.live_agents.discard(dg)
        self.unanswering.add(dg)
        self.dropped(dg, f"{why} (t = {self.core.t:.3f} s); its converter holds its last set point")

    def on_setpoint(self, key_dg: str, sp: M.SetPoint, received_ns: int) -> None:
        if key_dg in self.unanswering:
            return
        c = command(sp)
        if c.dg == key_dg and c.seq in self.published:
            self.setpoint_age.add((received_ns - self.published[c.seq]) * 1e-9)
        why = self.core.check(key_dg, c, self.lockstep)
        held = self.pending.get(c.dg)
        if why is None and held is not None and held.seq >= c.seq:
            why = f"{c.dg}: stale set point (period {c.seq}, period {held.seq} already taken)"
        if why is not None and c.dg == key_dg and c.seq < self.core.k - self.core.settings.stale_periods:
            self.refused_late += 1
        if self.lockstep and c.dg == key_dg and c.seq == self.core.k:
            self.answered.add(key_dg)
        if why is None:
            self.pending[c.dg] = c
            return
        self.core.refuse(key_dg)
        n = self.core.refused[key_dg]
        if n == 1 or n % LOG_REFUSED_EVERY == 0:
            self.event(f"refused set point #{n} of {key_dg} (the previous one stays in force): {why}", "warn")

    def on_breaker(self, query) -> None:
        try:
            cmd = M.decode(M.BreakerCommand, query.payload.to_bytes() if query.payload else b"")
        except M.BadMessage as exc:
            return self.reply(query, self.keys.breaker, M.Reply(False, str(exc), self.core.t))
        reply = self.breakers(cmd)
        self.event(reply.text, "info" if reply.ok else "warn")
        self.reply(query, self.keys.breaker, reply)

    # -- the periods ---------------------------------------------------------------------------
    def clock(self, done: bool = False) -> None:
        c = self.core
        self.pub_clock.put(
            M.encode(
                M.Clock(
                    seq=c.k,
                    t=c.t,
                    wall=time.time(),
                    rtf=self.rtf,
                    deadline_misses=self.misses,
                    rejected=c.rejected,
                    late_max_s=self.late_max,
                    done=done,
                    pcc=None if done else pcc_message(c.last_pcc),  # the last Clock closes the run: no period
                    **({} if done else black_start_state(c, self.blackstart)),
                )
            )
        )

    def publish(self) -> None:
        c = self.core
        if self.sync is not None:
            c.pcc()  # the grid breaker's measurement of this period: in the Clock, and for closing
        msgs = meas_messages(c.k, c.t, c.names, c.readings())
        self.published[c.k] = time.time_ns()
        self.published.pop(c.k - c.settings.stale_periods - 1, None)
        for dg, msg in zip(c.names, msgs):
            self.pub_meas[dg].put(M.encode(msg))
        if c.k % c.settings.profile_every == 0:
            bus, v = c.profile()
            self.pub_profile.put(M.encode(M.Profile(t=c.t, bus=bus.tolist(), v=v.tolist())))

    def waiting_for(self) -> list[str]:
        """Who has not answered for the current period (lockstep)."""
        live = [dg for dg in self.core.names if dg in self.live_agents and dg not in self.answered]
        return live + ([] if self.bridge_closed() else ["the bridge's Tick"])

    def bridge_closed(self) -> bool:
        """The bridge has closed the period it must have closed before this one ends: this one, or
        the one before when it ticks ahead (``bridge.routes.ticks_ahead``)."""
        k = self.core.k - self.bridge_lag
        return k < 0 or k in self.ticks

    def period_closed(self) -> bool:
        return self.live_agents <= self.answered and self.bridge_closed()

    def main(self) -> int:  # noqa: C901
        self.start_up()
        c = self.core
        wall0 = time.monotonic()
        mark = (wall0, 0.0)
        while c.k < self.n_periods and not self.stop.is_set():
            if not self.lockstep:
                delay = wall0 + c.t / self.scale - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            self.publish()
            now = time.monotonic()
            if now - mark[0] >= 1.0:
                self.rtf, mark = (c.t - mark[1]) / (now - mark[0]), (now, c.t)
            self.clock()
            if self.lockstep:
                waited, ticked = time.monotonic(), None
                while not self.period_closed() and not self.stop.is_set():
                    self.handle(self.next(0.05))
                    now = time.monotonic()
                    ticked = ticked or (now if self.bridge_closed() else None)
                    if ticked is not None and now - ticked > c.settings.answer_s:
                        for dg in sorted(self.live_agents - self.answered):
                            self.drop(dg, f"no set point for period {c.k} within {c.settings.answer_s:g} s")
                    if now - waited > c.settings.stall_s:
                        raise RunError(
                            f"period {c.k} (t = {c.t:.3f} s) has waited {c.settings.stall_s:g} s for "
                            f"{', '.join(self.waiting_for())}: lockstep cannot go on"
                        )
            while (item := self.next(0)) is not None:
                self.handle(item)
            if self.stop.is_set():
                break
            for dg, why in self.core.apply_setpoints(self.pending.values()):
                n = self.core.contactor_refused[dg]
                if n == 1 or n % LOG_REFUSED_EVERY == 0:
                    self.event(f"contactor request #{n} of {dg} refused (it may ask again): {why}", "warn")
            self.pending.clear()
            self.answered.clear()
            self.ticks.discard(c.k - self.bridge_lag)
            self.t = c.t
            for ev in c.advance():
                self.event(f"event {ev.kind} {ev.target} {ev.params}")
            self.t = c.t
            late = time.monotonic() - (wall0 + c.t / self.scale)
            if not self.lockstep and late > 0:
                self.misses += 1
                self.late_max = max(self.late_max, late)
        done = c.k >= self.n_periods
        self.clock(done=done)
        self.event(
            f"plant {'done' if done else 'stopped'} at t = {c.t:.3f} s ({self.misses} deadline misses, "
            f"{c.rejected} set points refused)"
        )
        return 0
