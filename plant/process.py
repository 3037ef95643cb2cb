"""The plant behind Zenoh: measurements out, set points in, breakers on request, a clock.

``PlantCore`` is the plant's logic without I/O (also driven by the in-process reference,
bridge/reference.py): the solver, the scenario's timed events, the set-point checks, the
measurement messages. ``run_plant`` wraps it in a Zenoh process following the lockstep or
realtime protocol of README.md ("The swarm").

Set points for DG i are accepted only from agent i's key, when finite, inside the configured
ranges, and current (lockstep: for this very period; realtime: newer than the last one accepted and
at most ``stale_periods`` old). A refused set point is counted and logged; the last good one stays
in force, and so it does when an agent goes silent.
"""

from __future__ import annotations

import math
import os
import queue
import signal
import threading
import time

import numpy as np
import zenoh

from gridswarm.bridge import messages as M
from gridswarm.scenario.swarm import PlantSettings, RunConfig
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.session import open_session
from gridswarm.plant.model import Model
from gridswarm.plant.simulate import make_solver


class PlantCore:
    """Solver + events + set-point interface, stepped one control period at a time."""

    def __init__(self, cfg: RunConfig):
        sc = cfg.scenario
        self.settings: PlantSettings = cfg.plant
        self.model = Model(sc.system)
        self.h = sc.run.step
        self.per_period = int(round(self.settings.period_s / self.h))
        if self.per_period < 1 or abs(self.per_period * self.h - self.settings.period_s) > 1e-9:
            raise ValueError(f"the control period {self.settings.period_s} s must be a multiple of the "
                             f"integration step {self.h} s")
        self.solver = make_solver(self.model, sc.run.solver, self.h)
        self.solver.load_state(0.0, self.model.initial_state())
        self.k = 0
        self.names = list(sc.system.gfr.names)
        self.g = sc.system.gfr
        self.events = sorted(sc.events, key=lambda e: e.t)
        self.last_seq = {dg: -1 for dg in self.names}
        self.rejected = 0

    @property
    def t(self) -> float:
        return self.k * self.settings.period_s

    def measurements(self) -> list[M.Meas]:
        m = self.solver.measure()
        return [M.Meas(dg=dg, seq=self.k, t=self.t, freq=float(m["freq"][i]), v=float(m["v"][i]),
                       p=float(m["p_f"][i]), q=float(m["q_f"][i]), v_pcc=float(m["v_pcc"][i]),
                       theta_pcc=float(m["theta_pcc"][i]), w_star=float(m["w_star"][i]),
                       e_star=float(m["e_star"][i]), m_p=float(self.g.m_p[i]), n_q=float(self.g.n_q[i]),
                       in_service=bool(self.model.gfr.in_service[i]))
                for i, dg in enumerate(self.names)]

    def profile(self) -> M.Profile:
        v, _, _ = self.model.network_solution(self.t, self.solver.state())
        bus = self.model.system.net.bus_ids
        return M.Profile(t=self.t, bus=[int(b) for b in bus], v=[float(x) for x in np.abs(v[:bus.size])])

    def check(self, key_dg: str, sp: M.SetPoint, lockstep: bool) -> str | None:
        """Why the set point must be refused, or None."""
        s = self.settings
        if sp.dg != key_dg or key_dg not in self.last_seq:
            return f"set point for {sp.dg!r} arrived on the key of {key_dg!r}"
        if not (math.isfinite(sp.omega_star) and math.isfinite(sp.e_star)):
            return f"{sp.dg}: non-finite set point"
        if not s.omega_star_range[0] <= sp.omega_star <= s.omega_star_range[1]:
            return f"{sp.dg}: omega* = {sp.omega_star} pu outside {s.omega_star_range}"
        if not s.e_star_range[0] <= sp.e_star <= s.e_star_range[1]:
            return f"{sp.dg}: E* = {sp.e_star} pu outside {s.e_star_range}"
        if lockstep and sp.seq != self.k:
            return f"{sp.dg}: set point for period {sp.seq} during period {self.k}"
        if sp.seq <= self.last_seq[sp.dg] or self.k - sp.seq > s.stale_periods:
            return f"{sp.dg}: stale set point (period {sp.seq}, now {self.k})"
        return None

    def apply_setpoints(self, sps: dict[str, M.SetPoint]):
        if not sps:
            return
        w = np.full(len(self.names), np.nan)
        e = w.copy()
        for dg, sp in sps.items():
            i = self.names.index(dg)
            w[i], e[i] = sp.omega_star, sp.e_star
            self.last_seq[dg] = sp.seq
        self.solver.set_setpoints(w, e)

    def apply(self, kind: str, target: str, params: dict):
        self.solver.apply_event(kind, target, params)

    def advance(self) -> list:
        """Integrate one control period, applying scenario events at their steps; returns them."""
        t_end = (self.k + 1) * self.settings.period_s
        done, step0 = [], self.k * self.per_period
        while self.events and self.events[0].t < t_end - 0.5 * self.h:
            ev = self.events.pop(0)
            at = max(int(round(ev.t / self.h)), step0)
            if at > step0:
                self.solver.advance(at - step0)
                step0 = at
            self.apply(ev.kind, ev.target, ev.params)
            done.append(ev)
        self.solver.advance((self.k + 1) * self.per_period - step0)
        self.k += 1
        return done


def _realtime_priority() -> str | None:
    """Ask for SCHED_FIFO (priority 10) so that the plant meets its period deadlines next to the
    agents on a small machine; None when the OS refuses (not root, no CAP_SYS_NICE)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        return "SCHED_FIFO priority 10"
    except (PermissionError, OSError, AttributeError):
        return None


def _decode_cmd(keys: Keys, sample) -> tuple[str, M.SetPoint]:
    return str(sample.key_expr).rsplit("/", 1)[-1], M.decode(M.SetPoint, sample.payload.to_bytes())


def run_plant(cfg: RunConfig, run: str, endpoint: str, mode: str, scale: float, duration: float,
              stop: threading.Event | None = None, wait_for_peers: float = 60.0) -> int:
    """Serve the plant until ``duration`` simulated seconds have passed (or a stop)."""
    stop = stop or threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    keys, core = Keys(run), PlantCore(cfg)
    lockstep = mode == "lockstep"
    priority = None if lockstep else _realtime_priority()
    inbox: queue.Queue = queue.Queue()
    alive: set[str] = set()
    alive_lock = threading.Lock()

    def on_alive(s):
        parts = str(s.key_expr).split("/")[-2:]
        with alive_lock:
            (alive.add if s.kind == zenoh.SampleKind.PUT else alive.discard)("/".join(parts))
        inbox.put(("alive", None))

    with open_session(endpoint) as z:
        pubs = {dg: z.declare_publisher(keys.meas(dg), congestion_control=zenoh.CongestionControl.BLOCK,
                                        express=True) for dg in core.names}
        pub_clock = z.declare_publisher(keys.clock, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        pub_profile = z.declare_publisher(keys.profile, congestion_control=zenoh.CongestionControl.BLOCK)
        pub_events = z.declare_publisher(keys.events, congestion_control=zenoh.CongestionControl.BLOCK)

        def log(text, level="info"):
            pub_events.put(M.encode(M.Event(t=core.t, source="plant", text=text, level=level)))

        def on_cmd(s):
            try:
                inbox.put(("cmd", _decode_cmd(keys, s)))
            except M.BadMessage as exc:
                inbox.put(("bad", f"{s.key_expr}: {exc}"))

        def on_tick(s):
            try:
                inbox.put(("tick", M.decode(M.Tick, s.payload.to_bytes())))
            except M.BadMessage as exc:
                inbox.put(("bad", f"{s.key_expr}: {exc}"))

        def on_breaker(q):
            done = threading.Event()
            try:
                cmd = M.decode(M.BreakerCommand, q.payload.to_bytes() if q.payload else b"")
            except M.BadMessage as exc:
                q.reply(keys.breaker, M.encode(M.Reply(ok=False, text=str(exc), t=core.t)))
                return
            box: dict = {}
            inbox.put(("breaker", (cmd, box, done)))
            done.wait(10.0)
            q.reply(keys.breaker, M.encode(M.Reply(ok=box.get("ok", False), text=box.get("text", "timed out"),
                                                   t=core.t)))

        subs = [z.declare_subscriber(f"{keys.root}/plant/cmd/*", on_cmd),
                z.declare_subscriber(keys.tick("plant"), on_tick),
                z.liveliness().declare_subscriber(keys.all_alive, on_alive, history=True),
                z.declare_subscriber(keys.control, lambda s: stop.set()),
                z.declare_queryable(keys.breaker, on_breaker)]
        token = z.liveliness().declare_token(keys.alive("plant", "plant"))
        expected = {f"agent/{dg}" for dg in core.names} | {"bridge/bridge"}
        deadline = time.monotonic() + wait_for_peers
        while not stop.is_set() and time.monotonic() < deadline:
            with alive_lock:
                if expected <= alive:
                    break
            time.sleep(0.01)
        with alive_lock:
            missing = sorted(expected - alive)
            consumed = [pubs[dg] for dg in core.names if f"agent/{dg}" in alive]
            if "recorder/recorder" in alive:  # it records every key from period 0 on
                consumed += [*pubs.values(), pub_clock, pub_profile, pub_events]
        # A live peer's subscription reaches this session through the router some time after its
        # liveliness token may have: a put before that is dropped here, so wait for the routes.
        deadline = time.monotonic() + wait_for_peers
        while not stop.is_set() and time.monotonic() < deadline:
            if all(pub.matching_status.matching for pub in consumed):
                break
            time.sleep(0.005)
        if missing:
            log(f"starting without {missing}", "warn")
        if not lockstep:
            log(f"real-time scheduling: {priority or 'not permitted, normal priority'}")
        n_periods = int(round(duration / core.settings.period_s))
        pending: dict[str, M.SetPoint] = {}
        ticks: set[int] = set()
        misses, late_max, wall0, rtf = 0, 0.0, time.monotonic(), 0.0
        rate_mark = (wall0, 0.0)

        def drain(block: float | None):
            try:
                item = inbox.get(timeout=block) if block else inbox.get_nowait()
            except queue.Empty:
                return False
            kind, val = item
            if kind == "cmd":
                key_dg, sp = val
                why = core.check(key_dg, sp, lockstep)
                if why:
                    core.rejected += 1
                    log(f"refused set point: {why}", "warn")
                else:
                    pending[sp.dg] = sp
            elif kind == "tick":
                ticks.add(val.seq)
            elif kind == "bad":
                core.rejected += 1
                log(f"malformed message ignored: {val}", "warn")
            elif kind == "breaker":
                cmd, box, done = val
                try:
                    core.apply("breaker", cmd.target, {"closed": cmd.closed})
                    box.update(ok=True, text=f"{cmd.target} {'closed' if cmd.closed else 'opened'} at t = {core.t:.4f} s")
                    log(box["text"])
                except (KeyError, ValueError) as exc:
                    box.update(ok=False, text=str(exc))
                done.set()
            return True

        while core.k < n_periods and not stop.is_set():
            t_wall = wall0 + core.t / scale
            if not lockstep:
                delay = t_wall - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            for dg, msg in zip(core.names, core.measurements()):
                pubs[dg].put(M.encode(msg))
            if core.k % core.settings.profile_every == 0:
                pub_profile.put(M.encode(core.profile()))
            now = time.monotonic()
            if now - rate_mark[0] >= 1.0:
                rtf = (core.t - rate_mark[1]) / (now - rate_mark[0])
                rate_mark = (now, core.t)
            pub_clock.put(M.encode(M.Clock(seq=core.k, t=core.t, wall=time.time(), rtf=rtf, deadline_misses=misses,
                                           rejected=core.rejected, late_max_s=late_max)))
            if lockstep:
                while not stop.is_set():
                    with alive_lock:
                        need = {dg for dg in core.names if f"agent/{dg}" in alive}
                        bridge = "bridge/bridge" in alive
                    if need <= {dg for dg, sp in pending.items() if sp.seq == core.k} and (
                            not bridge or core.k in ticks):
                        break
                    drain(0.05)
            while drain(None):
                pass
            core.apply_setpoints({dg: sp for dg, sp in pending.items() if sp.seq > core.last_seq[dg]})
            ticks.discard(core.k)
            for ev in core.advance():
                log(f"event {ev.kind} {ev.target} {ev.params}")
            late = time.monotonic() - (wall0 + core.t / scale)
            if not lockstep and late > 0:
                misses += 1
                late_max = max(late_max, late)
        pub_clock.put(M.encode(M.Clock(seq=core.k, t=core.t, wall=time.time(), rtf=rtf, deadline_misses=misses,
                                       rejected=core.rejected, late_max_s=late_max)))
        log(f"plant done at t = {core.t:.3f} s ({misses} deadline misses, {core.rejected} refused)")
        token.undeclare()
        for s in subs:
            s.undeclare()
    return 0
