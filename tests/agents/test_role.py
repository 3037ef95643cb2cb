"""Integration: a real router and one ``gridswarm agent`` process over real Zenoh on loopback.

The test session plays plant and bridge for DG2 of ch3_case1 (chain DG1 -> DG2) and checks the
answers against ``SecondaryAgent`` run in-process on the same inputs.
"""

import queue
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest
import zenoh

from gridswarm.agents.role import AgentCore
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.messages import (
    AgentOut,
    Consensus,
    Control,
    Delivery,
    Event,
    Meas,
    SetPoint,
    Tick,
    decode,
    encode,
)
from gridswarm.bridge.session import open_session
from gridswarm.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = "ch3_case1"


def start_agent(run, router, mode):
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "gridswarm",
            "agent",
            SCENARIO,
            "--dg",
            "DG2",
            "--run",
            run,
            "--endpoint",
            router,
            "--mode",
            mode,
        ],
        cwd=ROOT,
    )


@pytest.mark.slow
@pytest.mark.zenoh
def test_agent_process_lockstep(router):
    sc = load_scenario(SCENARIO)
    ts = sc.swarm.plant.period_s
    keys, run = Keys("t1"), "t1"
    ref = AgentCore(sc, "DG2")  # the in-process expectation
    got: queue.Queue = queue.Queue()
    alive: queue.Queue = queue.Queue()
    block = dict(congestion_control=zenoh.CongestionControl.BLOCK)

    def meas(k, freq=0.9985, p=0.7, q=0.55):
        return Meas("DG2", k, k * ts, freq, 0.98, p, q, 0.97, -0.02, 1.02, 1.01, 0.03, 0.03)

    def delivery(k, omega=0.999):
        msg = Consensus("DG1", k - 1, (k - 1) * ts, omega, 0.03 * 0.8, 0.03 * 0.45, 1.0)
        return Delivery("DG1", "DG2", k, (k - 1) * ts, k * ts, msg)

    with open_session(router) as s:
        watched = (keys.agent_out("DG2"), keys.cmd("DG2"), keys.events("agent", "DG2"))

        def on_sample(x):  # one subscriber (one callback thread), so arrival order is kept
            key = str(x.key_expr)
            if key in watched and b'"started (pid' not in x.payload.to_bytes():
                got.put(decode(keys.message_type(key), x.payload.to_bytes()))

        s.declare_subscriber(keys.everything, on_sample)
        s.liveliness().declare_subscriber(keys.alive("agent", "DG2"), lambda x: alive.put(x.kind), history=True)
        dg1 = s.liveliness().declare_token(keys.alive("agent", "DG1"))
        agent = start_agent(run, router, "lockstep")
        try:
            assert alive.get(timeout=20) == zenoh.SampleKind.PUT
            time.sleep(0.3)  # let the agent's subscriptions reach the router

            def send(*items):
                for key, m in items:
                    s.put(key, m if isinstance(m, bytes) else encode(m), **block)

            def answer(m, deliveries):
                sp, out = got.get(timeout=5), got.get(timeout=5)  # the set point first: the plant waits for it
                exp_out, exp_sp, _ = ref.step(m, deliveries)
                assert isinstance(out, AgentOut) and out == exp_out
                assert isinstance(sp, SetPoint) and sp == exp_sp  # bit-identical through JSON

            M, T, L = keys.meas("DG2"), keys.tick("DG2"), keys.link("DG1", "DG2")
            send((M, meas(0)), (T, Tick("DG2", 0, 0)))  # no delivery yet: holds
            answer(meas(0), [])
            send((T, Tick("DG2", 1, 1, deliveries=[delivery(1)])))  # the tick first: waits for the meas
            time.sleep(0.3)
            assert got.empty()
            send((M, meas(1)))
            answer(meas(1), [delivery(1)])
            # lockstep deliveries come in the tick only: one on the link key is not listened to
            send(
                (L, delivery(2, 0.5)),
                (M, meas(2, freq=0.9990)),
                (T, Tick("DG2", 2, 1, deliveries=[delivery(2, 0.9995)])),
            )
            answer(meas(2, freq=0.9990), [delivery(2, 0.9995)])
            # malformed payloads, and a tick carrying another DG's delivery, are counted, logged and ignored
            other = msgspec.structs.replace(delivery(3), dst="DG3")
            send((M, b"{not json"), (M, b'{"dg": "DG2", "seq": "x"}'), (T, Tick("DG2", 3, 1, deliveries=[other])))
            evs = [got.get(timeout=5) for _ in range(3)]  # two keys, two subscribers: any order
            assert all(isinstance(ev, Event) and ev.level == "warn" for ev in evs)
            assert sorted("another DG" in ev.text for ev in evs) == [False, False, True]
            assert sum("Meas" in ev.text for ev in evs) == 2
            send((T, Tick("DG2", 3, 0)), (M, meas(3)))
            answer(meas(3), [])
            # DG1's liveliness token goes: in lockstep DG1 stays in DG2's sums until a tick lists it
            # dead (every agent drops it in the same period), then it leaves them (set points held)
            dg1.undeclare()
            time.sleep(0.5)
            send((M, meas(4)), (T, Tick("DG2", 4, 0)))
            answer(meas(4), [])
            send((M, meas(5)), (T, Tick("DG2", 5, 0, ("DG1",))))
            ev = got.get(timeout=5)
            assert isinstance(ev, Event) and ev.text == "in-neighbour DG1 left the consensus sums" and ev.t == 5 * ts
            ref.drop_neighbour("DG1")
            answer(meas(5), [])
            assert got.empty()
            send((keys.control, Control("stop")))
            assert agent.wait(timeout=5) == 0
            ev = got.get(timeout=5)
            assert isinstance(ev, Event) and "stopped" in ev.text and "'malformed': 3" in ev.text
        finally:
            if agent.poll() is None:
                agent.kill()
                agent.wait()


@pytest.mark.slow
@pytest.mark.zenoh
def test_agent_process_realtime(router):
    """Realtime: every Meas is answered at once with the deliveries received so far."""
    sc = load_scenario(SCENARIO)
    keys, run = Keys("t2"), "t2"
    ref = AgentCore(sc, "DG2")
    got: queue.Queue = queue.Queue()
    alive: queue.Queue = queue.Queue()
    m = [Meas("DG2", k, k * 0.01, 0.998, 0.99, 0.6, 0.5, 0.98, 0.0, 1.02, 1.01, 0.03, 0.03) for k in range(3)]
    d = Delivery("DG1", "DG2", 0, 0.0, 0.01, Consensus("DG1", 0, 0.0, 0.9995, 0.02, 0.015, 1.0))
    with open_session(router) as s:
        s.declare_subscriber(keys.cmd("DG2"), lambda x: got.put(decode(SetPoint, x.payload.to_bytes())))
        s.liveliness().declare_subscriber(keys.alive("agent", "DG2"), lambda x: alive.put(x.kind), history=True)
        agent = start_agent(run, router, "realtime")
        try:
            assert alive.get(timeout=20) == zenoh.SampleKind.PUT
            time.sleep(0.3)
            for k, dels in ((0, []), (1, [d]), (2, [])):
                for x in dels:
                    s.put(keys.link("DG1", "DG2"), encode(x))
                time.sleep(0.1)
                s.put(keys.meas("DG2"), encode(m[k]))
                assert got.get(timeout=5) == ref.step(m[k], dels)[1]
            s.put(keys.control, encode(Control("stop")))
            assert agent.wait(timeout=5) == 0
        finally:
            if agent.poll() is None:
                agent.kill()
                agent.wait()
