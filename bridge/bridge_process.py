"""The bridge process: the swarm's communication network (README "The swarm: processes, keys and
clock modes"), plus the client side of ``gridswarm links``.

One Zenoh session. Every callback only enqueues; one loop thread owns the link emulator and does
all the work, so there is no shared state and no lock.

* lockstep: on ``Clock(k)`` release the deliveries due by t_k on ``link/<src>/<dst>``
  (``Delivery.seq = k``, ``t_delivered = t_k``), then ``Tick(dst, k, n, dead)`` to every live agent;
  queue the message of each ``AgentOut(k)`` at its sim time t; once every live agent has answered
  (or vanished: liveliness DELETE), ``Tick("plant", k, total)`` with total = deliveries of period k.
* realtime: the emulator runs on scaled wall time ``time.monotonic() * scale`` [sim s], so a
  sim delay d costs d / scale wall seconds, counted from the sender's put (the sample's Zenoh
  timestamp, ``sent_at``); ``Delivery.seq = 0`` and
  ``t_delivered = t_sent + elapsed wall time * scale``. The loop sleeps until the next due message.

A payload that does not decode to its key's type is counted, logged as an ``Event`` on ``events``
and ignored. ``LinkStats`` go out about once a wall second and at the end. Stops on
``Control("stop")``, SIGTERM/SIGINT, or ``stop``.
"""

from __future__ import annotations

import argparse
import logging
import queue
import re
import signal
import sys
import threading
import time
from collections import Counter

import zenoh

from gridswarm.bridge import messages as M
from gridswarm.scenario.swarm import RunConfig
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.links import LinkEmulator
from gridswarm.bridge.session import DEFAULT_ENDPOINT, open_session

log = logging.getLogger("gridswarm.bridge")

STATS_EVERY = 1.0  # [wall s] LinkStats period
POLL = 0.1  # [wall s] longest sleep of the loop, bounds the reaction to ``stop``
JSON = zenoh.Encoding.APPLICATION_JSON


def sent_at(sample) -> float:
    """When ``sample`` was put, on this process's monotonic clock [s]: its Zenoh timestamp (the
    publisher's clock: the same one on one machine, synchronised ones across machines), so that a
    link's delay runs from the sender's put and the inbound hop is not added to it; the arrival
    time if the sample carries no timestamp."""
    now = time.monotonic()
    if sample.timestamp is None:
        return now
    age = time.time() - sample.timestamp.get_time().timestamp()
    return now - min(max(age, 0.0), 1.0)  # a skewed clock can make it late, never early or stale


class _Bridge:
    def __init__(self, cfg: RunConfig, run: str, session: zenoh.Session, mode: str, scale: float, seed: int):
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be 'lockstep' or 'realtime', got {mode!r}")
        if not scale > 0:
            raise ValueError(f"scale must be > 0 (sim seconds per wall second), got {scale!r}")
        self.keys, self.session, self.mode, self.scale = Keys(run), session, mode, scale
        self.emu = LinkEmulator(cfg.links, cfg.secondary.edges, seed)
        self.agents = set(cfg.agents)
        self.live: set[str] = set()
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.pubs: dict[str, zenoh.Publisher] = {}
        self.bad = 0  # malformed payloads so far
        self.t = 0.0  # newest sim time seen [s]
        self.period = None  # lockstep: [seq, agents still to answer, deliveries] of period in progress
        self.pending = sorted(cfg.links.events, key=lambda e: e[0])  # scheduled (t, LinkCommand)
        self.running = True

    # -- wiring ------------------------------------------------------------------------------
    def declare(self):
        """Subscribe and serve; returns the declared entities (kept alive by the caller)."""
        k, s, put = self.keys, self.session, self.inbox.put
        return [
            s.declare_subscriber(k.clock, lambda x: put(("clock", str(x.key_expr), x.payload.to_bytes()))),
            s.declare_subscriber(f"{k.root}/agent/*/out",
                                 lambda x: put(("out", str(x.key_expr), x.payload.to_bytes(), sent_at(x)))),
            s.declare_subscriber(k.control, lambda x: put(("control", str(x.key_expr), x.payload.to_bytes()))),
            s.liveliness().declare_subscriber(k.all_alive, lambda x: put(("alive", str(x.key_expr), x.kind)),
                                              history=True),
            s.declare_queryable(k.admin_links, lambda q: put(("query", str(q.key_expr), q))),
        ]

    def put(self, key: str, msg) -> None:
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.session.declare_publisher(
                key, encoding=JSON, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        pub.put(M.encode(msg))

    def event(self, text: str, level: str = "info") -> None:
        getattr(log, "warning" if level == "warn" else "info")(text)
        self.put(self.keys.events, M.Event(self.t, "bridge", text, level))

    def stats(self) -> None:
        self.put(self.keys.link_stats, M.LinkStats(self.t, self.emu.state()))

    # -- the loop ----------------------------------------------------------------------------
    def loop(self, stop: threading.Event) -> None:
        next_stats = time.monotonic() + STATS_EVERY
        while self.running and not stop.is_set():
            timeout = min(POLL, next_stats - time.monotonic())
            nd = self.emu.next_due() if self.mode == "realtime" else None
            if nd is not None:
                timeout = min(timeout, nd / self.scale - time.monotonic())
            try:
                self.handle(*self.inbox.get(timeout=max(timeout, 0.0)))
            except queue.Empty:
                pass
            if self.mode == "realtime":
                self.release_realtime()
            if time.monotonic() >= next_stats:
                self.stats()
                next_stats = time.monotonic() + STATS_EVERY
        self.stats()

    def handle(self, kind: str, key: str, data, t_sent: float = 0.0) -> None:
        """One inbox item; ``t_sent`` [monotonic wall s] is when an AgentOut was put (``sent_at``)."""
        if kind == "alive":
            return self.on_alive(key, data)
        if kind == "query":
            return self.on_query(data)
        typ = {"clock": M.Clock, "out": M.AgentOut, "control": M.Control}[kind]
        try:
            msg = M.decode(typ, data)
            if kind == "out" and msg.src != key.split("/")[-2]:
                raise M.BadMessage(f"AgentOut from {msg.src!r} on another agent's key")
        except M.BadMessage as exc:
            self.bad += 1
            return self.event(f"ignored bad message #{self.bad} on {key}: {exc}", "warn")
        if kind == "clock":
            self.on_clock(msg)
        elif kind == "out":
            self.on_out(msg, t_sent)
        elif msg.op == "stop":
            self.running = False

    def on_alive(self, key: str, kind) -> None:
        parts = key[len(self.keys.root) + 1:].split("/")  # alive/<role>/<id>
        if len(parts) != 3 or parts[1] != "agent":
            return
        dg = parts[2]
        if dg not in self.agents:
            return self.event(f"liveliness of unknown agent {dg!r} ignored", "warn")
        if kind == zenoh.SampleKind.PUT:
            self.live.add(dg)
            self.event(f"agent {dg} joined")
        else:
            self.live.discard(dg)
            self.event(f"agent {dg} left", "warn")
            if self.period is not None:
                self.period[1].discard(dg)
                self.finish_period()

    def on_clock(self, c: M.Clock) -> None:
        self.t = c.t
        self.scheduled(c.t)
        if self.mode != "lockstep":
            return
        if self.period is not None:
            self.event(f"Clock({c.seq}) before all AgentOut({self.period[0]}); still waiting for "
                       f"{sorted(self.period[1])}, period abandoned", "warn")
        due = self.emu.due(c.t)
        n = Counter()
        for d in due:
            self.put(self.keys.link(d.src, d.dst), M.Delivery(d.src, d.dst, c.seq, d.t_sent, c.t, d.msg))
            n[d.dst] += 1
        dead = tuple(sorted(set(self.agents) - self.live))
        for dg in sorted(self.live):
            self.put(self.keys.tick(dg), M.Tick(dg, c.seq, n[dg], dead))
        self.period = [c.seq, set(self.live), len(due)]
        self.finish_period()

    def on_out(self, out: M.AgentOut, t_sent: float) -> None:
        if out.msg is not None:
            if self.mode == "lockstep":
                self.emu.send(out.src, out.t, out.msg)
            else:
                self.emu.send(out.src, t_sent * self.scale, (out.t, out.msg))
        if self.period is not None and out.seq == self.period[0]:
            self.period[1].discard(out.src)
            self.finish_period()

    def finish_period(self) -> None:
        seq, waiting, total = self.period
        if not waiting:
            self.put(self.keys.tick("plant"), M.Tick("plant", seq, total))
            self.period = None

    def release_realtime(self) -> None:
        now = time.monotonic() * self.scale
        for d in self.emu.due(now):
            t_sent, msg = d.msg
            self.put(self.keys.link(d.src, d.dst), M.Delivery(d.src, d.dst, 0, t_sent, t_sent + now - d.t_sent, msg))

    # -- admin -------------------------------------------------------------------------------
    def on_query(self, query: zenoh.Query) -> None:
        try:
            cmd = M.decode(M.LinkCommand, query.payload.to_bytes() if query.payload is not None else b"")
            reply = M.Reply(True, self.apply(cmd), self.t, self.emu.state())
        except ValueError as exc:  # BadMessage included
            reply = M.Reply(False, str(exc), self.t, self.emu.state())
        query.reply(self.keys.admin_links, M.encode(reply), encoding=JSON)
        query.drop()

    def apply(self, cmd: M.LinkCommand) -> str:
        """Carry out a LinkCommand (bridge.links.LinkEmulator.command) and log it."""
        text = self.emu.command(cmd)
        if cmd.op != "show":
            self.event(f"links {text}")
        return text

    def scheduled(self, t: float) -> None:
        """Apply the scenario's link events due by sim time t ([[links.event]])."""
        while self.pending and self.pending[0][0] <= t + 1e-12:
            self.apply(self.pending.pop(0)[1])


def run_bridge(cfg: RunConfig, run: str, endpoint: str = DEFAULT_ENDPOINT, mode: str = "lockstep",
               scale: float = 1.0, seed: int = 0, stop: threading.Event | None = None) -> None:
    """Serve as the bridge of ``run`` until Control("stop"), SIGTERM/SIGINT (main thread only) or
    ``stop``. ``scale`` [sim s per wall s] matters in realtime only; ``seed`` seeds loss and jitter."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    with open_session(endpoint) as session:
        bridge = _Bridge(cfg, run, session, mode, scale, seed)
        entities = bridge.declare()
        token = session.liveliness().declare_token(bridge.keys.alive("bridge", "bridge"))
        log.info("bridge of run %r ready (%s, %d links)", run, mode, len(bridge.emu.edges))
        bridge.loop(stop)
        log.info("bridge stopping: %d bad messages, %s", bridge.bad,
                 ", ".join(f"{s.src}->{s.dst} {s.sent}/{s.delivered}/{s.dropped}" for s in bridge.emu.state()))
        token.undeclare()
        for e in entities:
            e.undeclare()


# -- client side of ``gridswarm links`` -------------------------------------------------------

def links_command(endpoint: str, run: str, op: str, edges=(), delay_s: float | None = None,
                  jitter_s: float | None = None, loss: float | None = None, timeout: float = 2.0) -> M.Reply:
    """Send a LinkCommand to the bridge of ``run``; its Reply, or ok=False if none came in ``timeout`` s."""
    cmd = M.LinkCommand(op, [list(e) for e in edges], delay_s, jitter_s, loss)
    key = Keys(run).admin_links
    try:
        with open_session(endpoint) as s:
            replies = list(s.get(key, payload=M.encode(cmd), timeout=timeout))
    except zenoh.ZError as exc:
        return M.Reply(False, f"cannot reach the Zenoh router at {endpoint}: {exc}")
    for r in replies:
        if r.ok is not None:
            return M.decode(M.Reply, r.ok.payload.to_bytes())
    return M.Reply(False, f"no bridge answered on {key} within {timeout:g} s")


def _agent_name(token: str, agents) -> str:
    token = token.strip()
    if token in agents:
        return token
    if token.isdigit() and f"DG{token}" in agents:
        return f"DG{token}"
    raise ValueError(f"{token!r} is not a converter (known: {', '.join(agents)}; a number n means DGn)")


def parse_edges(text: str, agents) -> list[list[str]]:
    """Parse "3->4" (directed; numbers mean DG3/DG4, or give full names), "2-3" (both directions)
    and comma-separated lists of these into [src, dst] pairs, duplicates removed."""
    out: list[list[str]] = []
    for part in text.split(","):
        if "->" in part:
            a, b = part.split("->", 1)
            pairs = [(a, b)]
        elif "-" in part:
            a, b = part.split("-", 1)
            pairs = [(a, b), (b, a)]
        else:
            raise ValueError(f"link {part.strip()!r} must be 'A->B' (directed) or 'A-B' (both directions)")
        for a, b in pairs:
            e = [_agent_name(a, agents), _agent_name(b, agents)]
            if e[0] == e[1]:
                raise ValueError(f"link {part.strip()!r} joins {e[0]} to itself")
            if e not in out:
                out.append(e)
    return out


_UNITS = {"": 1.0, "s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6}


def parse_duration(text: str) -> float:
    """Seconds from "50ms", "10 ms", "0.05", "0.05s", "200us" (a bare number is in seconds)."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*([a-zµ]*)\s*", str(text))
    if not m or m.group(2) not in _UNITS:
        raise ValueError(f"duration {text!r} must be a non-negative number with unit s, ms or us (e.g. 50ms)")
    return float(m.group(1)) * _UNITS[m.group(2)]


def main(argv=None) -> int:
    from gridswarm.scenario.swarm import run_config
    from gridswarm.scenario import ScenarioError, load_scenario, resolve_scenario

    ap = argparse.ArgumentParser(prog="python -m bridge.bridge_process", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", required=True, help="scenario file or shipped name")
    ap.add_argument("--run", required=True, help="run name (key prefix gs/<run>/)")
    ap.add_argument("--endpoint", default=DEFAULT_ENDPOINT, help="Zenoh router endpoint")
    ap.add_argument("--mode", choices=("lockstep", "realtime"), help="clock mode (default: the scenario's)")
    ap.add_argument("--scale", type=float, help="realtime: sim seconds per wall second (default: the scenario's)")
    ap.add_argument("--seed", type=int, default=0, help="seed of loss and jitter")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s bridge %(levelname)s %(message)s", stream=sys.stderr)
    try:
        cfg = run_config(load_scenario(resolve_scenario(args.scenario)))
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    run_bridge(cfg, args.run, args.endpoint, args.mode or cfg.plant.mode, args.scale or cfg.plant.scale, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
