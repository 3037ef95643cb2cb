"""The bridge as a real process over real Zenoh (a router on loopback); the test's own session
plays the plant and the agents by hand, following the README protocol."""

import re
import statistics
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from gridswarm.agents.graph import parse_edges
from gridswarm.app.links import links_command, parse_duration
from gridswarm.bridge import messages as M
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.session import open_session
from gridswarm.errors import InputError, RunError
from gridswarm.scenario import SCENARIO_DIR

# 3 converters; DG2 -> DG1 has a 20 ms link, every other link 10 ms (= T_s).
GRAPH = """
[plant]
period_s = 0.01

[secondary]
graph = [["DG1", "DG2"], ["DG2", "DG3"], ["DG2", "DG1"], ["DG3", "DG1"]]

[links]
delay_s = 0.01

[[links.edge]]
src = "DG2"
dst = "DG1"
delay_s = 0.02
"""


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    path = tmp_path_factory.mktemp("sc") / "three.toml"  # ch3_case1 with a third converter on bus 2
    path.write_text(
        f'extends = "{SCENARIO_DIR / "ch3_case1.toml"}"\n[gfr]\nnames = ["DG1", "DG2", "DG3"]\n'
        f"bus = [1, 2, 2]\n" + GRAPH
    )
    return path


@pytest.fixture
def session(endpoint):
    with open_session(endpoint) as s:
        yield s


class Collector:
    """Every sample under a key expression, in arrival order (one subscriber, one thread)."""

    def __init__(self, session, key):
        self.items, self.cv = [], threading.Condition()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, s):
        with self.cv:
            self.items.append((str(s.key_expr), s.payload.to_bytes(), time.monotonic()))
            self.cv.notify_all()

    def wait(self, pred, n=1, timeout=5.0, start=0):
        """The first n items from index ``start`` for which pred(key, payload) holds."""
        with self.cv:
            ok = self.cv.wait_for(lambda: len(self.match(pred, start)) >= n, timeout)
            assert ok, f"timeout; got {self.keys()}"
            return self.match(pred, start)[:n]

    def match(self, pred, start=0):
        return [(k, p) for k, p, _ in self.items[start:] if pred(k, p)]

    def keys(self):
        return [k.split("/", 2)[2] for k, _, _ in self.items]


def start_bridge(scenario, endpoint, run, session, mode="lockstep"):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "gridswarm",
            "bridge",
            str(scenario),
            "--run",
            run,
            "--endpoint",
            endpoint,
            "--mode",
            mode,
            "--scale",
            "1",
            "--seed",
            "3",
        ]
    )
    key = Keys(run).alive("bridge", "bridge")
    end = time.monotonic() + 30
    while not any(r.ok for r in session.liveliness().get(key, timeout=0.5)):
        assert proc.poll() is None and time.monotonic() < end, "bridge did not come up"
        time.sleep(0.05)
    return proc


def stop_proc(proc):
    """SIGTERM, then the exit status must be 0 within 10 s (killed otherwise)."""
    if proc.poll() is None:
        proc.terminate()
    try:
        assert proc.wait(10) == 0
    except subprocess.TimeoutExpired:
        proc.kill()
        raise


def consensus(src, k):
    return M.Consensus(src, k, k * 0.01, 1.0, 1e-4 * k, 0.0, 1.0)


@pytest.mark.slow
@pytest.mark.zenoh
def test_lockstep_protocol(scenario, endpoint, session):
    run = "lock"
    keys = Keys(run)
    col = Collector(session, keys.everything)
    agents = ["DG1", "DG2", "DG3"]
    tokens = {dg: session.liveliness().declare_token(keys.alive("agent", dg)) for dg in agents}
    proc = start_bridge(scenario, endpoint, run, session)
    try:
        col.wait(lambda k, p: k == keys.events("bridge", "bridge") and b"joined" in p, n=3)
        pub = lambda key, msg: session.put(key, M.encode(msg), congestion_control=zenoh.CongestionControl.BLOCK)

        of = lambda k, kind, part: lambda key, p: part in key and M.decode(kind, p).seq == k

        def period(k, senders, live=agents):
            """Clock(k); the agents' Ticks of period k with their deliveries (the bridge ticks ahead:
            they go out when period k - 1 closes, Clock(0) aside); AgentOut(k) of every live agent, the
            last one after a pause in which no plant Tick may come; returns ({dst: n}, deliveries,
            plant Tick)."""
            pub(keys.clock, M.Clock(k, k * 0.01, time.time(), 1.0, 0, 0))
            got = col.wait(of(k, M.Tick, "/bridge/tick/DG"), n=len(live))
            ticks = [M.decode(M.Tick, p) for _, p in got]
            dels = [d for t in ticks for d in t.deliveries]
            assert all(d.dst == t.dst for t in ticks for d in t.deliveries) and len(dels) == sum(t.n for t in ticks)
            assert not col.match(lambda key, p: "/link/" in key), "lockstep deliveries go in the ticks only"
            plant_tick = lambda key, p: key == keys.tick("plant") and M.decode(M.Tick, p).seq == k
            for dg in live:
                if dg == live[-1]:
                    time.sleep(0.1)
                    assert not col.match(plant_tick), "plant Tick too early"
                pub(keys.agent_out(dg), M.AgentOut(dg, k, k * 0.01, [consensus(dg, k)] if dg in senders else []))
            (plant,) = col.wait(plant_tick)
            assert {t.seq for t in ticks} == {k}
            return {t.dst: t.n for t in ticks}, dels, M.decode(M.Tick, plant[1])

        n, dels, plant = period(0, agents)
        assert n == {"DG1": 0, "DG2": 0, "DG3": 0} and dels == [] and plant == M.Tick("plant", 0, 0)
        n, dels, plant = period(1, [])
        assert n == {"DG1": 1, "DG2": 1, "DG3": 1} and plant.n == 3  # the 10 ms links, one period later
        assert sorted((d.src, d.dst, d.seq, d.t_sent, d.t_delivered) for d in dels) == [
            ("DG1", "DG2", 1, 0.0, 0.01),
            ("DG2", "DG3", 1, 0.0, 0.01),
            ("DG3", "DG1", 1, 0.0, 0.01),
        ]
        assert all(d.msg == consensus(d.src, 0) for d in dels)
        # a malformed payload and a message on another agent's key: counted, logged, ignored
        session.put(keys.agent_out("DG1"), b"not json")
        session.put(keys.agent_out("DG2"), M.encode(M.AgentOut("DG1", 2, 0.02)))
        bad = col.wait(lambda k, p: k == keys.events("bridge", "bridge") and b"ignored: " in p, n=2)
        assert b"agent/DG1/out" in bad[0][1] and b"agent/DG2/out" in bad[1][1] and b"another agent" in bad[1][1]
        n, dels, plant = period(2, [])
        assert n == {"DG1": 1, "DG2": 0, "DG3": 0} and [(d.src, d.dst, d.seq) for d in dels] == [("DG2", "DG1", 2)]
        # DG3 dies mid-period: the plant Tick comes without its AgentOut
        pub(keys.clock, M.Clock(3, 0.03, time.time(), 1.0, 0, 0))
        col.wait(lambda k, p: k == keys.tick("DG3") and M.decode(M.Tick, p).seq == 3)
        pub(keys.agent_out("DG1"), M.AgentOut("DG1", 3, 0.03))
        pub(keys.agent_out("DG2"), M.AgentOut("DG2", 3, 0.03))
        time.sleep(0.1)
        assert not col.match(lambda k, p: k == keys.tick("plant") and M.decode(M.Tick, p).seq == 3)
        tokens.pop("DG3").undeclare()
        col.wait(lambda k, p: k == keys.tick("plant") and M.decode(M.Tick, p).seq == 3)
        n, _, _ = period(4, [], live=["DG1", "DG2"])
        assert set(n) == {"DG1", "DG2"}
        # stop by Control: exit 0 after a last LinkStats
        pub(keys.control, M.Control("stop"))
        assert proc.wait(5) == 0
        counters = lambda p: {(s.src, s.dst): (s.sent, s.delivered) for s in M.decode(M.LinkStats, p).links}
        col.wait(
            lambda k, p: (
                k == keys.link_stats
                and counters(p)
                == {("DG1", "DG2"): (1, 1), ("DG2", "DG3"): (1, 1), ("DG2", "DG1"): (1, 1), ("DG3", "DG1"): (1, 1)}
            )
        )
    finally:
        for t in tokens.values():
            t.undeclare()
        stop_proc(proc)


@pytest.mark.zenoh
def test_links_command(scenario, endpoint, session):
    run = "admin"
    tables = Collector(session, Keys(run).link_table)
    proc = start_bridge(scenario, endpoint, run, session)
    try:
        agents = ["DG1", "DG2", "DG3"]
        r = links_command(endpoint, run, "set", parse_edges("1->2", agents), delay_s=parse_duration("50ms"), loss=0.2)
        assert r.ok, r.text
        st = {(s.src, s.dst): s for s in r.links}
        assert (st["DG1", "DG2"].delay_s, st["DG1", "DG2"].loss, st["DG2", "DG3"].delay_s) == (0.05, 0.2, 0.01)
        r = links_command(endpoint, run, "cut", parse_edges("2-3", agents))  # DG3->DG2 is no link: skipped
        assert r.ok and "skipped" in r.text and "DG3->DG2" in r.text
        r = links_command(endpoint, run, "show", [])
        assert r.ok and [(s.src, s.dst) for s in r.links if s.cut] == [("DG2", "DG3")]
        r = links_command(endpoint, run, "restore", [["DG2", "DG3"]])
        assert r.ok and not any(s.cut for s in r.links)
        # one LinkTable per change (none for "show"), each with every link as the reply had it
        changes = [M.decode(M.LinkTable, p) for _, p in tables.wait(lambda k, p: True, n=3)]
        assert [c.change.split(": ")[1].split(" ")[0] for c in changes] == ["delay_s", "cut", "restore"]
        assert changes[-1].links == r.links
        for op, edges, kw, word in [
            ("bogus", [], {}, "op"),
            ("set", [], {"jitter_s": -1.0}, "jitter_s"),
            ("set", [], {}, "delay_s"),
            ("cut", [["DG3", "DG2"]], {}, "edges"),
        ]:
            r = links_command(endpoint, run, op, edges, **kw)
            assert not r.ok and word in r.text, r.text
        with pytest.raises(InputError, match="loss"):
            links_command(endpoint, run, "set", [], loss=2.0)
        with pytest.raises(RunError, match="no bridge answered"):
            links_command(endpoint, "nobody", "show", [], timeout=0.5)
    finally:
        stop_proc(proc)


@pytest.mark.slow
@pytest.mark.zenoh
def test_links_cli_refuses_bad_input(scenario, endpoint, session):
    """As the user types it: a link that does not exist and an absurd delay are bad input (2)."""
    run = "admin-cli"
    proc = start_bridge(scenario, endpoint, run, session)
    try:
        cli = [sys.executable, "-m", "gridswarm", "links", "--run", run, "--endpoint", endpoint]
        for args, word in [(["cut", "1->3"], "is a link"), (["set", "1->2", "--delay", "1e300s"], "at most 60 s")]:
            p = subprocess.run(cli + args, capture_output=True, text=True, timeout=30)
            assert p.returncode == 2 and word in p.stderr and "Traceback" not in p.stderr, (args, p.stderr)
            assert not re.search(r"\d{20}", p.stdout + p.stderr), p.stderr  # no 300-digit echo
    finally:
        stop_proc(proc)


def test_parsers():
    agents = ["DG1", "DG2", "DG3", "DG4"]
    assert parse_edges("3->4", agents) == [("DG3", "DG4")]
    assert parse_edges("DG2-3, 1->2", agents) == [("DG2", "DG3"), ("DG3", "DG2"), ("DG1", "DG2")]
    assert parse_edges(["DG2-3", "1->2"], agents) == parse_edges("DG2-3, 1->2", agents)
    for bad in ("3", "3->9", "x-1", "2->2"):
        with pytest.raises(ValueError):
            parse_edges(bad, agents)
    assert [parse_duration(t) for t in ("50ms", "0.05", "10 ms", "2s", "100us")] == pytest.approx(
        [0.05, 0.05, 0.01, 2.0, 1e-4]
    )
    for bad in ("-1ms", "ten ms", "5 min", "", "1e300s", "61 s"):
        with pytest.raises(ValueError, match="duration"):
            parse_duration(bad)


@pytest.mark.zenoh
@pytest.mark.realtime
def test_realtime_latency(scenario, endpoint, session):
    run = "rt"
    keys = Keys(run)
    arrived = {}
    sub = session.declare_subscriber(
        keys.link("DG1", "DG2"),
        lambda s: arrived.setdefault(M.decode(M.Delivery, s.payload.to_bytes()).msg.seq, time.monotonic()),
    )
    token = session.liveliness().declare_token(keys.alive("agent", "DG2"))  # deliveries go to live agents only
    proc = start_bridge(scenario, endpoint, run, session, mode="realtime")
    try:
        time.sleep(0.2)
        pub = session.declare_publisher(
            keys.agent_out("DG1"), congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )
        sent = {}
        for k in range(200):
            sent[k] = time.monotonic()
            pub.put(M.encode(M.AgentOut("DG1", k, k * 0.01, [consensus("DG1", k)])))
            time.sleep(0.005)
        time.sleep(0.1)
        lat = sorted((arrived[k] - sent[k]) * 1e3 for k in arrived)
        med = statistics.median(lat)
        print(
            f"realtime one-way latency over a 10 ms link [ms]: n={len(lat)} min={lat[0]:.3f} median={med:.3f} "
            f"p90={lat[int(0.9 * len(lat))]:.3f} max={lat[-1]:.3f}"
        )
        # never early; late by the scheduler: 0.3-0.5 ms idle, 1.1-3 ms on a busy 2-core machine
        assert len(lat) == 200 and abs(med - 10.0) < 2.0 and lat[0] >= 10.0
    finally:
        sub.undeclare()
        token.undeclare()
        stop_proc(proc)
