"""The agent process: one ``SecondaryAgent`` behind one Zenoh session (README "The swarm").

Subscribes to its measurements, its in-links, its lockstep tick, the run's liveliness tokens
and the control key. An in-neighbour whose agent is gone leaves the consensus sums until it is back
(an ``Event`` says so each time): in realtime as soon as its liveliness token disappears; in
lockstep from the period whose ``Tick.dead`` lists it, so that the run stays deterministic.
Zenoh callbacks only enqueue (notes/middleware.md pitfall 4); the main loop
decodes and steps. Every period it publishes ``AgentOut(seq=k)`` (with its ``Consensus`` message
if it sends one) and then ``SetPoint(seq=k)``.

* lockstep: period k is stepped once ``Meas(k)``, ``Tick(k)`` and the tick's n deliveries of
  period k are all in (any arrival order).
* realtime: every ``Meas`` is stepped at once with the deliveries received since the last step.

A malformed or unexpected message (undecodable, for another DG, unknown control op) is counted,
logged as an ``Event`` on the events key and dropped. ``Control("stop")`` ends the process.

    python -m agents.process --scenario ch3_case1 --dg DG2 --run R --endpoint tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import logging
import queue
import signal
import sys
import threading

import zenoh

from gridswarm.agents.secondary import SecondaryAgent
from gridswarm.scenario.swarm import RunConfig
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.messages import AgentOut, BadMessage, Event, decode, encode
from gridswarm.bridge.session import DEFAULT_ENDPOINT, open_session

log = logging.getLogger("gridswarm.agent")


def run_agent(cfg: RunConfig, dg: str, run: str, endpoint: str, mode: str,
              stop: threading.Event | None = None) -> dict:
    """Run agent ``dg`` until ``Control("stop")`` or ``stop`` is set; returns its counters."""
    if mode not in ("lockstep", "realtime"):
        raise ValueError(f"mode must be 'lockstep' or 'realtime', got {mode!r}")
    if dg not in cfg.agents:
        raise ValueError(f"{dg!r} is not a converter of the case ({', '.join(cfg.agents)})")
    stop = stop or threading.Event()
    keys, agent, inbox = Keys(run), SecondaryAgent.from_config(cfg, dg), queue.SimpleQueue()
    stats = dict(steps=0, malformed=0)
    meas, ticks, dels = {}, {}, {}  # lockstep buffers by seq
    pending, last = [], [-1, 0.0]  # realtime deliveries; last stepped seq and t

    with open_session(endpoint) as s:
        def pub(key):
            return s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK, express=True)

        out_pub, cmd_pub, ev_pub = pub(keys.agent_out(dg)), pub(keys.cmd(dg)), pub(keys.events)

        def bad(text: str):
            stats["malformed"] += 1
            log.warning("%s: %s", dg, text)
            ev_pub.put(encode(Event(last[1], f"agent/{dg}", text, "warn")))

        held = []  # subscribers and the liveliness token live as long as the session (dropped = undeclared)

        def listen(key, kind):
            held.append(s.declare_subscriber(key, lambda smp: inbox.put((kind, str(smp.key_expr),
                                                                          smp.payload.to_bytes()))))

        listen(keys.meas(dg), "Meas")
        listen(keys.tick(dg), "Tick")
        listen(keys.control, "Control")
        for src in agent.a:
            listen(keys.link(src, dg), "Delivery")
        held.append(s.liveliness().declare_subscriber(
            keys.all_alive, lambda smp: inbox.put(("alive", str(smp.key_expr), smp.kind == zenoh.SampleKind.PUT)),
            history=True))
        held.append(s.liveliness().declare_token(keys.alive("agent", dg)))

        def notice(j: str, alive: bool, t: float):
            if alive == (j in agent.dropped):
                (agent.restore_neighbour if alive else agent.drop_neighbour)(j)
                ev_pub.put(encode(Event(t, f"agent/{dg}", f"in-neighbour {j} "
                                        f"{'back in' if alive else 'left'} the consensus sums")))

        def step(m, deliveries):
            sp, msg = agent.step(m, deliveries)
            out_pub.put(encode(AgentOut(dg, m.seq, m.t, msg)))
            cmd_pub.put(encode(sp))
            stats["steps"] += 1
            last[:] = [m.seq, m.t]

        while not stop.is_set():
            try:
                kind, key, payload = inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            if kind == "alive":
                role, ident = key.split("/")[-2:]
                if mode == "realtime" and role == "agent" and ident in agent.a:
                    notice(ident, payload, last[1])
                continue
            try:
                msg = decode(kind, payload)
            except BadMessage as exc:
                bad(f"{key}: {exc}")
                continue
            if kind == "Control":
                if msg.op == "stop":
                    break
                bad(f"{key}: unknown control op {msg.op!r}")
            elif getattr(msg, "dg", None) not in (None, dg) or getattr(msg, "dst", dg) != dg:
                bad(f"{key}: {kind} addressed to another DG: {msg}")
            elif mode == "realtime":
                if kind == "Delivery":
                    pending.append(msg)
                elif kind == "Meas" and msg.seq > last[0]:
                    step(msg, pending)
                    pending = []
            elif msg.seq <= last[0]:
                bad(f"{key}: stale {kind} seq {msg.seq} (last stepped {last[0]})")
            else:
                k = msg.seq
                if kind == "Meas":
                    meas[k] = msg
                elif kind == "Tick":
                    ticks[k] = msg
                else:
                    dels.setdefault(k, []).append(msg)
                if k in meas and k in ticks and len(dels.get(k, ())) >= ticks[k].n:
                    for j in agent.a:
                        notice(j, j not in ticks[k].dead, meas[k].t)
                    step(meas.pop(k), dels.pop(k, []))
                    for buf in (meas, ticks, dels):
                        for j in [j for j in buf if j <= k]:
                            del buf[j]
        stats.update(sent=agent.sent, received=agent.received, ignored=agent.ignored)
        ev_pub.put(encode(Event(last[1], f"agent/{dg}", f"stopped: {stats}")))
    return stats


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m agents.process", description="One secondary-control agent.")
    ap.add_argument("--scenario", required=True, help="scenario file or shipped name")
    ap.add_argument("--dg", required=True, help="converter name, e.g. DG3")
    ap.add_argument("--run", required=True, help="run name (key prefix gs/<run>/)")
    ap.add_argument("--endpoint", default=DEFAULT_ENDPOINT, help="Zenoh router endpoint")
    ap.add_argument("--mode", choices=("lockstep", "realtime"), help="clock mode (default: the scenario's [plant] mode)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from gridswarm.scenario.swarm import run_config
    from gridswarm.scenario import ScenarioError, load_scenario, resolve_scenario

    try:
        cfg = run_config(load_scenario(resolve_scenario(args.scenario)))
        if args.dg not in cfg.agents:
            raise ScenarioError(f"{args.dg!r} is not a converter of the case ({', '.join(cfg.agents)})")
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    stats = run_agent(cfg, args.dg, args.run, args.endpoint, args.mode or cfg.plant.mode, stop)
    log.info("%s stopped: %s", args.dg, stats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
