"""The offline discrete-event harness of the black start (thesis Chapter 6): N protocol agents
(``agents.blackstart``) and a DSO (``dso.plan``) over a feeder's switch topology, without the plant
and without processes, in seconds.

A period of ``dt``: the DSO restarts and agent deaths due now, the switching service operates what
arrived, the energisation model (``dso.feeder``: a bus is live when closed line switches join it to
a running converter whose contactor is closed) gives every DG its measurements, the messages due
now are delivered over the links that are up (both ends alive and powered: the leader always, a
follower when v_PCC > threshold), then the DSO and every agent step and their messages are queued
with fixed per-hop delays. The converters are ideal: output voltage = its set point, angle the
integral of the (6.4) term, frequency 1 pu once connected. Impairments: lost messages and replies,
refused switchings, shuffled same-instant deliveries, power-up offsets, deaths, DSO restarts.

Voltages in pu, angles in rad, frequencies in pu (traces in Hz), loads in kW and kVAr, times in s.
Layer 4: ``gridswarm blackstart`` (``app.blackstart_offline``) and the tests run it.
"""

from __future__ import annotations

import math
import random
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

from gridswarm.agents.blackstart import Actions, BlackStartAgent, Measurement, Phase, StepOutput
from gridswarm.agents.blackstart_messages import BROADCAST
from gridswarm.agents.sync import wrap_angle
from gridswarm.dso.feeder import Feeder
from gridswarm.dso.plan import Dso
from gridswarm.scenario.blackstart import BlackStartSettings

_T_EPS = 1e-9  # [s] tolerance on time comparisons for t = k T_s in floating point
DSO_ID = -1  # the DSO as a message endpoint (logs, loss hooks)


class SwitchAck(NamedTuple):
    """The harness plant's answer to a switch operation (the fields the DSO reads)."""

    op_id: int
    switch: str
    ok: bool
    reason: str  # "" when operated; "already closed" when nothing had to be done; a refusal's reason
    operated: bool  # the switch physically changed state


class DsoLike(Protocol):
    def step(
        self, t: float, inbox: Iterable = (), switches: Mapping[str, bool] | None = None, replies: Iterable = ()
    ): ...


@dataclass
class HarnessConfig:
    """Offline run settings (time step, delays, impairments)."""

    dt: float = 0.05  # harness period [s]; delays are rounded to whole periods
    t_end: float = 300.0  # [s]
    delay_s: float = 0.1  # per DG-DG hop (Section 6.3: 100 ms on every link)
    dso_delay_s: float = 0.1  # DSO <-> leader
    plant_delay_s: float = 0.0  # DSO <-> switching service, each way
    shuffle_seed: int | None = None  # random order of same-instant deliveries; None: in send order
    power_offsets_s: Mapping[int, float] = field(default_factory=dict)  # extra power-up delay of a DG [s]
    theta0: float | Mapping[int, float] = -3.0  # a follower converter's angle at start vs the grid [rad]
    drop: Callable[[object, int, int, float], bool] | None = None  # (msg, src, dst, t) -> lose it (DSO = -1)
    drop_reply: Callable[[object], bool] | None = None  # lose a switching-service reply
    refuse: Callable[[object], str] | None = None  # a refusal reason for a switch request, "" to operate
    die: Mapping[int, float] = field(default_factory=dict)  # agent ID -> time it dies [s]
    dso_restarts: Sequence[float] = ()  # times at which the DSO is replaced by a fresh instance [s]
    stop_after_end_s: float | None = 5.0  # stop this long after the DSO ended; None: run to t_end


class DgTrace(NamedTuple):
    powered: float | None  # v_PCC first above the threshold [s]
    selected: float | None  # start-up order received [s]
    sync_start: float | None  # (6.4)-(6.5) on [s]
    connected: float | None  # contactor closed [s]
    sync_restarts: int  # (6.6) timer restarts
    f_max_hz: float  # highest own frequency while synchronising [Hz] (nominal if it never synchronised)
    f_min_hz: float  # lowest [Hz]


@dataclass
class HarnessResult:
    t_end: float
    agents: dict[int, BlackStartAgent]
    dso: object
    dg: dict[int, DgTrace]
    switch_times: dict[str, float]  # first time each switch closed [s]
    switch_operations: Counter  # physical operations per switch
    energised_kw: list[tuple[float, float, float]]  # (t, P kW, Q kVAr) after each switching
    messages: list[tuple[float, float, str, int, int]]  # (t sent, t delivered, label, src, dst) per delivery
    lost: Counter  # messages lost, by label (loss hook or link down at arrival)
    dso_ended_at: float | None
    dead: set[int]

    def connection_order(self) -> list[int]:
        done = [(tr.connected, k) for k, tr in self.dg.items() if tr.connected is not None]
        return [k for _, k in sorted(done)]

    def used_graph(self) -> list[tuple[int, int]]:
        """The used communication graph as (j, i) pairs, information flowing j -> i (a_ij = 1)."""
        return sorted((a.following, i) for i, a in self.agents.items() if a.following and i not in self.dead)

    def orphans(self) -> list[int]:
        """Living, powered DGs that the leader's data does not reach (no chain of ``following`` to it)."""
        out = []
        for i, a in self.agents.items():
            if a.is_leader or not a.powered or i in self.dead:
                continue
            j, hops = i, 0
            while j and not self.agents[j].is_leader and hops <= len(self.agents):
                j, hops = self.agents[j].following, hops + 1
            if not j or j in self.dead or not self.agents[j].is_leader:  # detached, cut or a cycle
                out.append(i)
        return out

    def spanning_tree(self) -> bool:
        return not self.orphans()

    def counts(self, what: str = "sent") -> dict[int, dict[str, int]]:
        """Per DG and label: "sent" (written), "forwarded", "tx" (link transmissions)."""
        return {i: dict(getattr(a, what)) for i, a in self.agents.items()}

    def totals(self, what: str = "sent") -> Counter:
        out: Counter = Counter()
        for a in self.agents.values():
            out.update(getattr(a, what))
        return out


class _Gear:
    """The harness's switching service: idempotent per op_id and per state."""

    def __init__(self, closed: dict[str, bool], refuse):
        self.closed = closed
        self.refuse = refuse
        self.replies: dict[int, SwitchAck] = {}
        self.operations: Counter = Counter()

    def handle(self, req) -> SwitchAck:
        old = self.replies.get(req.op_id)
        if old is not None:  # a repeated request: answer again, operate nothing
            return old._replace(operated=False, reason=old.reason or "repeated request")
        if req.switch not in self.closed:
            ack = SwitchAck(req.op_id, req.switch, False, "unknown switch", False)
        elif self.refuse is not None and (why := self.refuse(req)):
            ack = SwitchAck(req.op_id, req.switch, False, why, False)
        elif self.closed[req.switch] == bool(req.close):
            ack = SwitchAck(req.op_id, req.switch, True, "already " + ("closed" if req.close else "open"), False)
        else:
            self.closed[req.switch] = bool(req.close)
            self.operations[req.switch] += 1
            ack = SwitchAck(req.op_id, req.switch, True, "", True)
        if ack.ok:
            self.replies[req.op_id] = ack
        return ack


class Harness:
    """Runs N :class:`BlackStartAgent` and a DSO (anything with ``step(t, inbox, switches,
    replies)`` returning ``to_leader``, ``requests`` and ``ended``) over a :class:`Feeder`, with
    fixed per-hop delays, an ideal converter model (output voltage = its set point, angle the
    integral of the (6.4) term, frequency 1 pu once connected) and the link-up rule: a link is up
    when both ends are alive and powered (the leader always, a follower when v_PCC > threshold).
    ``make_dso`` builds a DSO (called again at each restart in ``config.dso_restarts``)."""

    def __init__(
        self,
        agents: Sequence[BlackStartAgent],
        make_dso: Callable[[], DsoLike],
        feeder: Feeder,
        edges: Iterable[tuple[int, int]],
        config: HarnessConfig | None = None,
        switches: Iterable[str] = (),
    ):
        self.agents = {a.id: a for a in agents}
        self.leader = next(a.id for a in agents if a.is_leader)
        self.make_dso = make_dso
        self.feeder = feeder
        self.cfg = config or HarnessConfig()
        self.nbrs: dict[int, set[int]] = {i: set() for i in self.agents}
        for a, b in edges:
            self.nbrs[a].add(b)
            self.nbrs[b].add(a)
        self.switches = tuple(switches)

    @classmethod
    def from_settings(cls, bs: BlackStartSettings, system, config: HarnessConfig | None = None) -> Harness:
        """The offline run of a scenario's [blackstart] settings on ``system`` (default config: their
        delays). The DSO is made again, with a new session, at every restart of ``config.dso_restarts``."""
        cfg = config or HarnessConfig(delay_s=bs.delay_s, dso_delay_s=bs.dso_delay_s)
        sessions = iter(range(1, 1_000))
        feeder = bs.feeder(system)
        agents = [bs.make_agent(n) for n in bs.agents]
        return cls(
            agents,
            lambda: Dso(bs.plan, feeder, bs.dso, bs.leader_id, next(sessions)),
            feeder,
            bs.edge_ids(),
            cfg,
            bs.plan.switches,
        )

    def run(self) -> HarnessResult:
        run = _Run(self)
        for k in range(run.n_end + 1):
            if run.period(k):
                break
        return run.result()


class _Item(NamedTuple):
    """A queued delivery: a DG-DG message ("dg"), DSO <-> leader ("to_leader", "to_dso"), a switch
    request to the switching service ("plant") or its reply ("reply")."""

    kind: str
    dst: int
    msg: Any
    src: int


@dataclass
class _Converter:
    """One DG's ideal converter and its contactor."""

    on: bool = False
    closed: bool = False  # the DG's own contactor
    theta: float = 0.0  # angle against the grid [rad]
    v: float = 0.0  # output voltage [pu]
    w: float = 1.0  # frequency [pu]

    def actuate(self, act: Actions, theta0: float, v_ref: float, omega_b: float, dt: float) -> bool:
        """This period's actions; True when the contactor has just closed."""
        if act.converter_on and not self.on:
            self.theta = theta0
        self.on = act.converter_on
        closing = act.close_contactor and self.on and not self.closed
        if closing:
            self.closed = True
        if not self.on:
            self.v = 0.0
            return closing
        base = act.e_ref if act.e_ref is not None else v_ref
        self.v = base + (act.d_v if not self.closed else 0.0)
        if self.closed:
            self.theta, self.w = 0.0, 1.0
        else:
            self.theta = wrap_angle(self.theta + omega_b * act.d_omega * dt)
            self.w = 1.0 + act.d_omega
        return closing


@dataclass
class _Trace:
    """What one DG's run is summed up by (:class:`DgTrace`), filled in period by period."""

    f_max: float  # [Hz]
    f_min: float  # [Hz]
    powered: float | None = None
    selected: float | None = None
    sync_start: float | None = None
    connected: float | None = None
    restarts: int = 0

    def period(
        self, t: float, o: StepOutput, c: _Converter, powered: bool, closing: bool, restarts: int, f_b: float
    ) -> None:
        if powered and self.powered is None:
            self.powered = t
        if closing:
            self.connected = t
        if o.phase == Phase.SYNCING and c.on and not c.closed:
            self.f_max = max(self.f_max, c.w * f_b)
            self.f_min = min(self.f_min, c.w * f_b)
        if o.phase == Phase.SELECTED and self.selected is None:
            self.selected = t
        if o.phase == Phase.SYNCING and self.sync_start is None:
            self.sync_start = t
        self.restarts = max(self.restarts, restarts)

    def dg(self) -> DgTrace:
        return DgTrace(
            self.powered, self.selected, self.sync_start, self.connected, self.restarts, self.f_max, self.f_min
        )


class _Run:
    """The state of one :meth:`Harness.run`, advanced one period at a time."""

    def __init__(self, h: Harness):
        cfg = h.cfg
        self.h, self.cfg, self.ag, self.feeder = h, cfg, h.agents, h.feeder
        dt = self.dt = cfg.dt
        self.n_end = int(round(cfg.t_end / dt))
        self.hop = max(1, int(round(cfg.delay_s / dt)))
        self.dso_hop = max(0, int(round(cfg.dso_delay_s / dt)))
        self.plant_hop = max(0, int(round(cfg.plant_delay_s / dt)))
        self.rng = random.Random(cfg.shuffle_seed) if cfg.shuffle_seed is not None else None
        self.restarts = sorted(int(round(t / dt)) for t in cfg.dso_restarts)
        self.die = {i: int(round(t / dt)) for i, t in cfg.die.items()}
        self.closed = dict(h.feeder.closed)
        self.controllable = h.switches or tuple(sorted(n for n, c in self.closed.items() if not c))
        self.gear = _Gear(self.closed, cfg.refuse)
        self.dso = h.make_dso()
        self.queue: dict[int, list[_Item]] = {}
        first = next(iter(self.ag.values())).p
        self.v_ref, self.omega_b = first.v_ref, first.omega_base
        self.f_b = self.omega_b / (2 * math.pi)
        self.conv = {i: _Converter() for i in self.ag}
        self.theta0 = {i: 0.0 if a.is_leader else self._theta0(i) for i, a in self.ag.items()}
        self.live_since: dict[int, float] = {}
        self.trace = {i: _Trace(self.f_b, self.f_b) for i in self.ag}
        self.switch_times: dict[str, float] = {}
        self.energised: list[tuple[float, float, float]] = []
        self.messages: list[tuple[float, float, str, int, int]] = []
        self.lost: Counter = Counter()
        self.dead: set[int] = set()
        self.dso_end: float | None = None
        self.last_live: frozenset = frozenset()
        self.t = 0.0

    def _theta0(self, i: int) -> float:
        th = self.cfg.theta0
        return th if isinstance(th, (int, float)) else th.get(i, -3.0)

    def _put(self, k: int, item: _Item) -> None:
        self.queue.setdefault(k, []).append(item)

    def _lose(self, m, src: int, dst: int) -> bool:
        """The loss hook's verdict on ``m`` (counted when lost)."""
        if self.cfg.drop is not None and self.cfg.drop(m, src, dst, self.t):
            self.lost[m.LABEL] += 1
            return True
        return False

    def period(self, k: int) -> bool:
        """Period k; True when the run is to stop (``stop_after_end_s`` after the DSO ended)."""
        self.t = t = k * self.dt
        while self.restarts and self.restarts[0] <= k:
            self.restarts.pop(0)
            self.dso = self.h.make_dso()
        for i, kd in self.die.items():
            if kd == k and i not in self.dead:
                self.dead.add(i)
                self.conv[i].on = self.conv[i].closed = False
        items = self.queue.pop(k, [])
        if self.rng is not None:
            self.rng.shuffle(items)
        replies = self._operate(k, items)
        readings, powered = self._measure()
        up = {i: {j for j in self.h.nbrs[i] if powered[i] and powered[j]} for i in self.ag}
        inbox, dso_inbox = self._deliver(items, up)
        self._dso_step(k, dso_inbox, replies)
        for i, a in self.ag.items():
            if i not in self.dead:
                self._agent_step(k, a, readings[i], inbox[i], up[i], powered[i])
        stop = self.cfg.stop_after_end_s
        return self.dso_end is not None and stop is not None and t >= self.dso_end + stop

    def _operate(self, k: int, items: list[_Item]) -> list:
        """The switching service on the requests due now; the replies the DSO reads this period."""
        replies = [x.msg for x in items if x.kind == "reply"]
        for x in items:
            if x.kind != "plant":
                continue
            req = x.msg
            ack = self.gear.handle(req)
            if ack.operated and req.close and req.switch not in self.switch_times:
                self.switch_times[req.switch] = self.t
            if self.cfg.drop_reply is not None and self.cfg.drop_reply(ack):
                self.lost["reply"] += 1
            elif self.plant_hop == 0:
                replies.append(ack)
            else:
                self._put(k + self.plant_hop, _Item("reply", DSO_ID, ack, DSO_ID))
        return replies

    def _measure(self) -> tuple[dict[int, Measurement], dict[int, bool]]:
        """The energisation model: every DG's measurements, and whether its communications work."""
        t, ag = self.t, self.ag
        on = [i for i in ag if self.conv[i].on and self.conv[i].closed and i not in self.dead]
        sources = [self.feeder.dg_bus[i] for i in on]
        live = self.feeder.live({n: self.closed[n] for n in self.controllable}, sources)
        v_isl = max((self.conv[i].v for i in on), default=0.0)
        if live != self.last_live and sources:
            self.energised.append((t, *self.feeder.load_kw(live)))
        self.last_live = live
        readings, powered = {}, {}
        for i, a in ag.items():
            v_pcc = v_isl if self.feeder.dg_bus[i] in live else 0.0
            if v_pcc > a.p.v_powered_pu:  # a power-up offset holds v_PCC at the threshold a little longer
                self.live_since.setdefault(i, t)
                if t < self.live_since[i] + self.cfg.power_offsets_s.get(i, 0.0) - _T_EPS:
                    v_pcc = a.p.v_powered_pu
            else:
                self.live_since.pop(i, None)
            c = self.conv[i]
            running = c.on and i not in self.dead
            readings[i] = Measurement(
                v_pcc,
                0.0,
                c.v if running else 0.0,
                0.0 if c.closed else c.theta,
                c.w if running and not c.closed else 1.0,
                c.closed,
            )
            powered[i] = i not in self.dead and (a.is_leader or v_pcc > a.p.v_powered_pu)
        return readings, powered

    def _deliver(self, items: list[_Item], up: dict[int, set[int]]) -> tuple[dict[int, list], list]:
        """The messages due now, to the agents (over an up link) and to the DSO."""
        t, leader = self.t, self.h.leader
        inbox: dict[int, list] = {i: [] for i in self.ag}
        dso_inbox = []
        for x in items:
            m = x.msg
            if x.kind == "dg":
                if x.dst in self.dead or x.src not in up.get(x.dst, ()):
                    self.lost[m.LABEL] += 1
                    continue
                inbox[x.dst].append(m)
                self.messages.append((t - self.hop * self.dt, t, m.LABEL, x.src, x.dst))
            elif x.kind == "to_leader":
                if leader in self.dead:
                    continue
                inbox[leader].append(m)
                self.messages.append((t - self.dso_hop * self.dt, t, m.LABEL, DSO_ID, leader))
            elif x.kind == "to_dso":
                dso_inbox.append(m)
                self.messages.append((t - self.dso_hop * self.dt, t, m.LABEL, leader, DSO_ID))
        return inbox, dso_inbox

    def _dso_step(self, k: int, inbox: list, replies: list) -> None:
        out = self.dso.step(self.t, inbox, {n: self.closed[n] for n in self.controllable}, replies)
        leader = self.h.leader
        for m in out.to_leader:
            if not self._lose(m, DSO_ID, leader):
                self._put(k + self.dso_hop, _Item("to_leader", leader, m, DSO_ID))
        for req in out.requests:  # operated at the next period at the earliest
            self._put(k + max(1, self.plant_hop), _Item("plant", DSO_ID, req, DSO_ID))
        if out.ended and self.dso_end is None:
            self.dso_end = self.t

    def _agent_step(
        self, k: int, a: BlackStartAgent, reading: Measurement, inbox: list, up: set[int], powered: bool
    ) -> None:
        i = a.id
        o = a.step(self.t, reading, inbox, up)
        for m in o.send:
            for j in sorted(up) if m.dst == BROADCAST else [m.dst]:
                if not self._lose(m, i, j):
                    self._put(k + self.hop, _Item("dg", j, m, i))
        for m in o.to_dso:
            if not self._lose(m, i, DSO_ID):
                self._put(k + self.dso_hop, _Item("to_dso", DSO_ID, m, i))
        c = self.conv[i]
        closing = c.actuate(o.actions, self.theta0[i], self.v_ref, self.omega_b, self.dt)
        self.trace[i].period(self.t, o, c, powered, closing, a.sync.restarts, self.f_b)

    def result(self) -> HarnessResult:
        h = self.h
        return HarnessResult(
            self.t,
            dict(h.agents),
            self.dso,
            {i: tr.dg() for i, tr in self.trace.items()},
            self.switch_times,
            self.gear.operations,
            self.energised,
            self.messages,
            self.lost,
            self.dso_end,
            self.dead,
        )
