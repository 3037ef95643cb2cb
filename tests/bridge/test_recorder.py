"""The recorder as a real process over real Zenoh: a finished MCAP after SIGTERM, a readable one
after SIGKILL."""

import json
import signal
import subprocess
import sys
import time

import pytest
import zenoh
from gridswarm.bridge import messages as M
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.recorder import read_messages
from gridswarm.bridge.session import open_session
from mcap.exceptions import McapError
from mcap.reader import make_reader

BLOCK = zenoh.CongestionControl.BLOCK


@pytest.fixture
def session(endpoint):
    with open_session(endpoint) as s:
        yield s


def start_recorder(endpoint, run, out, session):
    proc = subprocess.Popen(
        [sys.executable, "-m", "gridswarm", "record", "--run", run, "--endpoint", endpoint, "--out", str(out)]
    )
    key = Keys(run).alive("recorder", "recorder")
    end = time.monotonic() + 15
    while not any(r.ok for r in session.liveliness().get(key, timeout=0.5)):
        assert proc.poll() is None and time.monotonic() < end, "recorder did not come up"
        time.sleep(0.05)
    return proc


def meas(dg, k):
    return M.Meas(dg, k, k * 0.01, 1.0, 1.0, 0.5, 0.2, 1.0, 0.0, 1.0, 1.0, 0.03, 0.03)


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
    assert short.pop("events/recorder/recorder") == 1  # its own "started"
    assert short == {"plant/meas/DG1": 100, "plant/meas/DG2": 100, "plant/clock": 100, "custom/thing": 20, "bad": 1}
    meas_schema = summary.schemas[topics[keys.meas("DG1")].schema_id]
    assert meas_schema.name == "Meas" and meas_schema.encoding == "jsonschema"
    assert "v_pcc" in json.dumps(json.loads(meas_schema.data))
    assert topics[f"{keys.root}/custom/thing"].schema_id == 0 and topics["alive"].message_encoding == "json"
    assert metadata["run"]["run"] == run and metadata["run"]["clock"] == "publish_time = sim time"

    msgs = list(read_messages(out))
    assert len(msgs) == summary.statistics.message_count
    clock = [(pub, d) for topic, _, pub, d in msgs if topic == keys.clock]
    assert [pub for pub, _ in clock] == [round(d["t"] * 1e9) for _, d in clock] and clock[-1][1]["seq"] == 99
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
