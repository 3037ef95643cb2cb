"""The recorder as a real process over real Zenoh: a finished MCAP after SIGTERM, a readable one
after SIGKILL, and with --until-end after the run's end (not after a plant that only leaves)."""

import json
import signal
import subprocess
import sys
import time

import pytest
import zenoh
from mcap.exceptions import McapError
from mcap.reader import make_reader

from gridswarm.bridge import messages as M
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.recorder import CLOCK, END_WAIT, STOP_GRACE, RunEnd, read_messages, repair
from gridswarm.bridge.session import open_session
from gridswarm.errors import RunError

BLOCK = zenoh.CongestionControl.BLOCK


@pytest.fixture
def session(endpoint):
    with open_session(endpoint) as s:
        yield s


def start_recorder(endpoint, run, out, session, *more):
    proc = subprocess.Popen(
        [sys.executable, "-m", "gridswarm", "record", "--run", run, "--endpoint", endpoint, "--out", str(out), *more]
    )
    key = Keys(run).alive("recorder", "recorder")
    end = time.monotonic() + 15
    while not any(r.ok for r in session.liveliness().get(key, timeout=0.5)):
        assert proc.poll() is None and time.monotonic() < end, "recorder did not come up"
        time.sleep(0.05)
    return proc


def meas(dg, k):
    return M.Meas(dg, k, k * 0.01, 1.0, 1.0, 0.5, 0.2, 1.0, 0.0, 1.0, 1.0, 0.03, 0.03)


@pytest.mark.slow
@pytest.mark.zenoh
def test_sigterm_gives_finished_file(endpoint, session, tmp_path):
    run, out = "rec", tmp_path / "run.mcap"
    keys = Keys(run)
    proc = start_recorder(endpoint, run, out, session)
    try:
        tok = session.liveliness().declare_token(keys.alive("agent", "DG1"))
        for k in range(100):
            for dg in ("DG1", "DG2"):
                session.put(keys.meas(dg), M.encode(meas(dg, k)), congestion_control=BLOCK)
            session.put(keys.clock, M.encode(M.Clock(k, k * 0.01, time.time(), 1.0, 0, 0)), congestion_control=BLOCK)
        for k in range(20):
            event = M.encode(M.Event(0.5, "test", f"event {k}"))
            session.put(keys.events("agent", "DG1"), event, congestion_control=BLOCK)
            session.put(f"{keys.root}/custom/thing", json.dumps({"a": k}), congestion_control=BLOCK)
        session.put(keys.clock, b"garbage", congestion_control=BLOCK)
        tok.undeclare()
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    with open(out, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        counts = {c.topic: summary.statistics.channel_message_counts[i] for i, c in summary.channels.items()}
        metadata = {m.name: m.metadata for m in r.iter_metadata()}
    short = {t.removeprefix(keys.root + "/"): n for t, n in counts.items()}
    assert short.pop("alive") >= 2  # DG1 put and delete (and the recorder's own token)
    assert short.pop("events/agent/DG1") == 20
    assert short.pop("events/recorder/recorder") == 2  # its own "started", and the garbage counted as malformed
    assert short == {"plant/meas/DG1": 100, "plant/meas/DG2": 100, "plant/clock": 100, "custom/thing": 20, "bad": 1}
    meas_schema = summary.schemas[topics[keys.meas("DG1")].schema_id]
    assert meas_schema.name == "Meas" and meas_schema.encoding == "jsonschema"
    assert "v_pcc" in json.dumps(json.loads(meas_schema.data))
    assert topics[f"{keys.root}/custom/thing"].schema_id == 0 and topics["alive"].message_encoding == "json"
    assert metadata["run"]["run"] == run and metadata["run"]["clock"] == CLOCK

    msgs = list(read_messages(out))
    assert len(msgs) == summary.statistics.message_count
    clock = [(log, pub, d) for topic, log, pub, d in msgs if topic == keys.clock]
    assert all(log == pub for log, pub, _ in clock) and clock[-1][2]["seq"] == 99
    # stamped with the put (the Clock's wall is taken just before it), not the sim time t
    assert all(0 <= pub - d["wall"] * 1e9 < 0.1e9 for _, pub, d in clock)
    alive = [d for topic, _, _, d in msgs if topic == "alive" and d["key"] == keys.alive("agent", "DG1")]
    assert [d["kind"] for d in alive] == ["put", "delete"]
    (bad,) = [d for topic, _, _, d in msgs if topic == "bad"]
    assert bad["key"] == keys.clock and bad["payload"] == "garbage"


@pytest.mark.slow
@pytest.mark.zenoh
def test_sigkill_leaves_readable_chunks(endpoint, session, tmp_path):
    run, out = "kill", tmp_path / "killed.mcap"
    keys = Keys(run)
    proc = start_recorder(endpoint, run, out, session)
    try:
        pub = session.declare_publisher(keys.meas("DG1"), congestion_control=BLOCK)
        for k in range(3000):
            pub.put(M.encode(meas("DG1", k)))
        time.sleep(2.5)  # the writer closes a chunk at least once a second
        for k in range(3000, 4000):
            pub.put(M.encode(meas("DG1", k)))
        proc.kill()
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    with open(out, "rb") as f, pytest.raises(McapError):  # no footer: the seeking reader gives up
        make_reader(f).get_summary()
    msgs = list(read_messages(out))
    got = [M.decode(M.Meas, json.dumps(d).encode()) for topic, _, _, d in msgs if topic == keys.meas("DG1")]
    assert 3000 <= len(got) <= 4000
    assert [m.seq for m in got] == list(range(len(got)))
    # repaired: a finished copy the seeking reader opens, with every message read up to the cut
    fixed, n = repair(out)
    assert fixed == tmp_path / "killed.repaired.mcap" and n == len(msgs)
    with open(fixed, "rb") as f:
        r = make_reader(f)
        assert r.get_summary().statistics.message_count == n
        seqs = [json.loads(m.data)["seq"] for _, _, m in r.iter_messages(topics=[keys.meas("DG1")])]
    assert seqs == [m.seq for m in got]
    assert list(read_messages(fixed)) == msgs
    with pytest.raises(RunError, match="cannot write"):
        repair(out)  # never overwritten


@pytest.mark.slow
@pytest.mark.zenoh
def test_an_existing_recording_is_never_overwritten(endpoint, tmp_path):
    out = tmp_path / "run.mcap"
    out.write_bytes(b"an earlier run")
    proc = subprocess.run(
        [sys.executable, "-m", "gridswarm", "record", "--run", "again", "--endpoint", endpoint, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 1 and "cannot write the recording" in proc.stderr
    assert out.read_bytes() == b"an earlier run"


@pytest.mark.slow
@pytest.mark.zenoh
def test_a_time_it_cannot_index_is_malformed_not_fatal(endpoint, session, tmp_path):
    """Any principal may put its own events: a sim time the recording cannot index (negative, past uint64
    ns, 1e308, NaN) goes to the bad channel and the malformed count, and the recorder goes on."""
    run, out = "badtime", tmp_path / "run.mcap"
    keys = Keys(run)
    proc = start_recorder(endpoint, run, out, session)
    try:
        for t in (-1.0, 2e10, 1e308):
            session.put(keys.events("viewer", "viewer"), M.encode(M.Event(t, "viewer", "x")), congestion_control=BLOCK)
        session.put(keys.events("viewer", "viewer"), b'{"t": NaN}', congestion_control=BLOCK)
        session.put(keys.events("viewer", "viewer"), b'{"t": 1e400}', congestion_control=BLOCK)
        for k in range(10):
            session.put(keys.meas("DG1"), M.encode(meas("DG1", k)), congestion_control=BLOCK)
        time.sleep(0.5)
        assert proc.poll() is None, "the recorder died of a message"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    msgs = list(read_messages(out))
    bad = [d for topic, _, _, d in msgs if topic == "bad"]
    assert len(bad) == 5 and {b["key"] for b in bad} == {keys.events("viewer", "viewer")}
    assert [d["seq"] for topic, _, _, d in msgs if topic == keys.meas("DG1")] == list(range(10))
    ignored = [
        d["text"] for topic, _, _, d in msgs if topic == keys.events("recorder", "recorder") and "ignored" in d["text"]
    ]
    assert len(ignored) == 5 and ignored[-1].endswith("(#5)") and "outside" in ignored[0]


def clock(k, done=False):
    return M.encode(M.Clock(k, k * 0.01, time.time(), 1.0, 0, 0, done=done))


def test_the_run_ends_with_the_done_clock_and_the_plant_gone_in_either_order():
    for order in ("clock first", "token first"):
        end = RunEnd()
        for who in ("router/router", "recorder/recorder", "plant/plant", "bridge/bridge", "agent/DG1"):
            end.token(who, True)
        end.clock(clock(0))
        if order == "clock first":
            end.clock(clock(1, done=True))
        end.token("plant/plant", False)
        assert not end.over(10.0), order
        if order == "token first":
            end.clock(clock(1, done=True))
        end.token("bridge/bridge", False)
        end.token("agent/DG1", False)  # the roles that end with the plant have gone: the router stays
        assert not end.over(11.0) and not end.over(11.0 + STOP_GRACE - 0.01), order
        assert end.over(11.0 + STOP_GRACE), order


def test_a_plant_that_leaves_without_done_or_is_slow_ends_nothing():
    end = RunEnd()
    end.token("plant/plant", True)
    end.clock(clock(0))
    end.clock(b"garbage")
    assert not end.over(1e6)  # slow: no Clock for a long time
    end.token("plant/plant", False)  # stopped, failed or restarting: no done Clock
    assert not end.over(2e6)
    end.token("plant/plant", True)
    end.clock(clock(1, done=True))
    assert not end.over(3e6)  # done, but the plant is still in the run
    end.token("plant/plant", False)
    assert not end.over(4e6) and end.over(4e6 + STOP_GRACE)  # no role left: only the grace


@pytest.mark.slow
def test_a_role_that_does_not_leave_holds_the_end_back_at_most_end_wait():
    end = RunEnd()
    end.token("agent/DG1", True)
    end.clock(clock(1, done=True))
    assert not end.over(0.0) and not end.over(END_WAIT - 0.01)
    assert not end.over(END_WAIT) and end.over(END_WAIT + STOP_GRACE)


@pytest.mark.slow
@pytest.mark.zenoh
def test_until_end_finishes_the_file_and_exits_after_the_run(endpoint, session, tmp_path):
    """A plant that leaves without a done Clock (a restart) does not end the recording; the one
    that ends the run does, once the agent that ends with it has left too."""
    run, out = "ends", tmp_path / "run.mcap"
    keys = Keys(run)
    proc = start_recorder(endpoint, run, out, session, "--until-end")
    try:
        agent = session.liveliness().declare_token(keys.alive("agent", "DG1"))
        plant = session.liveliness().declare_token(keys.alive("plant", "plant"))
        session.put(keys.clock, clock(0), congestion_control=BLOCK)
        plant.undeclare()
        time.sleep(STOP_GRACE + 0.5)
        assert proc.poll() is None, "a plant that left without a done Clock ended the recording"
        plant = session.liveliness().declare_token(keys.alive("plant", "plant"))
        for k in range(10):
            session.put(keys.clock, clock(k, done=k == 9), congestion_control=BLOCK)
        plant.undeclare()
        time.sleep(STOP_GRACE + 0.5)
        assert proc.poll() is None, "the recording ended before the agent left"
        stopped = M.encode(M.Event(0.09, "agent/DG1", "stopped: {}"))
        session.put(keys.events("agent", "DG1"), stopped, congestion_control=BLOCK)
        agent.undeclare()
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    with open(out, "rb") as f:
        assert make_reader(f).get_summary() is not None  # finished: summary and footer
    msgs = [(topic, d) for topic, _, _, d in read_messages(out)]
    assert [d["seq"] for topic, d in msgs if topic == keys.clock] == [0, *range(10)]
    assert (keys.events("agent", "DG1"), "stopped: {}") in [(topic, d.get("text")) for topic, d in msgs]
    alive = [d for topic, d in msgs if topic == "alive" and d["key"] == keys.alive("agent", "DG1")]
    assert [d["kind"] for d in alive] == ["put", "delete"]
