"""bridge/replay.py: MCAP (in the recorder's format) -> .rrd whose series match the MCAP.

The MCAP is written here with the mcap Writer the way bridge/recorder.py writes it: one channel per
key with the JSON Schema of its type, publish_time = round(t * 1e9) for messages with a ``t`` and
the wall time otherwise (Delivery, Tick, liveliness), liveliness on channel "alive", metadata "run".
XDG directories point at a temp dir (tests/conftest.py), so the Rerun CLI writes no analytics.
"""

import json
import subprocess
import sys
import time
import urllib.request
from collections import Counter

import numpy as np
import psutil
import pytest
from gridswarm.bridge import messages as M
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.recorder import read_messages
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from rerun.chunk import RrdReader
from swarm_helpers import fast

from gridswarm.app.cli import main
from gridswarm.app.launcher import Launcher
from gridswarm.app.replay import _stop, _viewer_binary, read_rrd_scalars, replay, serve_web
from gridswarm.errors import InputError

RUN, DGS, PERIODS, TS = "t1", ("DG1", "DG2", "DG3"), 400, 0.01
LINKS = [("DG1", "DG2"), ("DG2", "DG1"), ("DG2", "DG3"), ("DG3", "DG2")]
CUT_AT = 250  # DG2->DG3 and DG3->DG2 cut from this period on
WALL0 = 1_700_000_000_000_000_000


def _write_mcap(path):
    """A 4 s run of three converters: Meas, SetPoint, AgentOut (DG1/DG2 periodic, DG3 event
    triggered), Delivery one period later, Tick, Clock, Profile, LinkStats, Event, liveliness."""
    keys, rng = Keys(RUN), np.random.default_rng(1)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=16 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        w.add_metadata("run", {"run": RUN, "clock": "publish_time = sim time", "log_time": "wall time"})
        schemas, channels = {}, {}

        def put(topic, msg, wall, t=None):
            typ = type(msg)
            if typ not in schemas:
                schemas[typ] = w.register_schema(
                    typ.__name__, SchemaEncoding.JSONSchema, json.dumps(M.json_schema(typ)).encode()
                )
            if topic not in channels:
                channels[topic] = w.register_channel(topic, MessageEncoding.JSON, schemas[typ])
            t = getattr(msg, "t", None)
            w.add_message(
                channels[topic], log_time=wall, publish_time=wall if t is None else round(t * 1e9), data=M.encode(msg)
            )

        def alive(key, kind, wall):
            if "alive" not in channels:
                channels["alive"] = w.register_channel("alive", MessageEncoding.JSON, 0)
            w.add_message(
                channels["alive"],
                log_time=wall,
                publish_time=wall,
                data=json.dumps({"key": key, "kind": kind}).encode(),
            )

        for dg in DGS:
            alive(keys.alive("agent", dg), "put", WALL0 - 10**8)
        queued = []  # deliveries due next period
        sent, delivered, dropped = Counter(), Counter(), Counter()
        for k in range(PERIODS):
            t, wall = k * TS, WALL0 + k * 4_000_000
            for dg in DGS:
                put(
                    keys.meas(dg),
                    M.Meas(
                        dg,
                        k,
                        t,
                        1 + 1e-3 * rng.standard_normal(),
                        1 + 0.01 * rng.random(),
                        rng.random(),
                        rng.random() - 0.5,
                        0.99,
                        0.01,
                        1.0,
                        1.0,
                        0.05,
                        0.1,
                    ),
                    wall + 1,
                )
            put(keys.clock, M.Clock(k, t, wall / 1e9, 2.5 + 0.1 * rng.random(), k // 100, 0), wall + 2)
            for src, dst, msg in queued:
                put(keys.link(src, dst), M.Delivery(src, dst, k, t - TS, t, msg), wall + 3)
                delivered[src, dst] += 1
            queued = []
            for dg in DGS:
                put(keys.tick(dg), M.Tick(dg, k, 1), wall + 4)
            for dg in DGS:
                msg = None
                if dg != "DG3" or rng.random() < 0.2:
                    msg = M.Consensus(dg, k, t, 1.0, 0.02, 0.01, 1.0)
                put(keys.agent_out(dg), M.AgentOut(dg, k, t, [msg] if msg else []), wall + 5)
                for src, dst in LINKS:
                    if msg and src == dg:
                        sent[src, dst] += 1
                        if k >= CUT_AT and "DG3" in (src, dst):
                            dropped[src, dst] += 1
                        else:
                            queued.append((src, dst, msg))
                put(keys.cmd(dg), M.SetPoint(dg, k, t, 1 + 1e-4 * k, 1 + 1e-5 * k), wall + 6)
            if k % 50 == 0:
                put(keys.profile, M.Profile(t, list(range(1, 14)), (1 - 0.002 * np.arange(13)).tolist()), wall + 7)
            if k % 100 == 99 or k == CUT_AT:
                put(
                    keys.link_stats,
                    M.LinkStats(
                        t,
                        [
                            M.LinkState(
                                s,
                                d,
                                0.01,
                                0,
                                0,
                                k >= CUT_AT and "DG3" in (s, d),
                                sent[s, d],
                                delivered[s, d],
                                dropped[s, d],
                            )
                            for s, d in LINKS
                        ],
                    ),
                    wall + 8,
                )
            if k == CUT_AT:
                put(keys.events("bridge", "bridge"), M.Event(t, "bridge", "cut DG2<->DG3", "warn"), wall + 9)
                alive(keys.alive("agent", "DG3"), "delete", wall + 9)
        w.finish()


def _mcap_series(path, topic, field):
    """(sim time [s], values) of ``field`` on ``topic`` straight from the MCAP."""
    with open(path, "rb") as f:
        rows = [(m.publish_time, json.loads(m.data)[field]) for _, _, m in make_reader(f).iter_messages(topics=[topic])]
    return np.array([r[0] for r in rows], np.int64) / 1e9, np.array([r[1] for r in rows])


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    d = tmp_path_factory.mktemp("replay")
    mcap = d / "run.mcap"
    _write_mcap(mcap)
    t0 = time.perf_counter()
    rrd = replay(mcap)
    seconds = time.perf_counter() - t0
    print(f"\nreplay of {PERIODS} periods ({mcap.stat().st_size} B of MCAP) took {seconds:.2f} s")
    return mcap, rrd


@pytest.mark.parametrize(
    "entity, topic, field",
    [
        ("dg/DG1/frequency", "plant/meas/DG1", "freq"),
        ("dg/DG2/P", "plant/meas/DG2", "p_f"),
        ("dg/DG3/omega_star", "plant/cmd/DG3", "omega_star"),
        ("plant/rtf", "plant/clock", "rtf"),
    ],
)
def test_scalars_match_mcap(replayed, entity, topic, field):
    mcap, rrd = replayed
    assert rrd == mcap.with_suffix(".rrd") and rrd.exists()
    t, v = read_rrd_scalars(rrd, entity)
    t_ref, v_ref = _mcap_series(mcap, f"gs/{RUN}/{topic}", field)
    assert len(t) == PERIODS
    np.testing.assert_array_equal(t, t_ref)
    np.testing.assert_array_equal(v, v_ref)


def test_link_counters(replayed):
    mcap, rrd = replayed
    for src, dst in LINKS:
        _, t_ref = _mcap_series(mcap, f"gs/{RUN}/link/{src}/{dst}", "t_delivered")
        t, count = read_rrd_scalars(rrd, f"links/{src}->{dst}/delivered")
        np.testing.assert_allclose(t, t_ref, rtol=0, atol=1e-9)  # sim time, not the wall publish_time
        np.testing.assert_array_equal(count, np.arange(1, len(t_ref) + 1))
    _, dropped = read_rrd_scalars(rrd, "links/DG3->DG2/dropped")
    assert dropped[0] == 0 and dropped[-1] > 0
    _, sent = read_rrd_scalars(rrd, "messages/sent_per_agent/DG1")
    assert sent[-1] == PERIODS


def test_recording_contents(replayed):
    """Recording id = run, a blueprint, every entity kind present, and `rerun rrd verify` passes."""
    _, rrd = replayed
    reader = RrdReader(rrd)
    (recording,) = reader.recordings()
    assert recording.recording_id == RUN and recording.application_id == "gridswarm"
    assert reader.blueprints()
    entities = {c.entity_path for c in reader.stream()}
    assert {
        "/feeder/voltage",
        "/comm/graph",
        "/events",
        "/events/alive",
        "/plant/deadline_misses",
        "/dg/DG2/applied/E_star",
    } <= entities
    graph = [c.to_record_batch() for c in RrdReader(rrd).stream().filter(content="/comm/graph")]
    edges = [e for b in graph for e in b.column("GraphEdges:edges").to_pylist() if e is not None]
    assert [len(e) for e in edges] == [4, 2]  # all links live, then DG2<->DG3 cut
    (alive,) = [c.to_record_batch() for c in RrdReader(rrd).stream().filter(content="/events/alive")]
    t_alive = alive.column("sim_time").cast("int64").to_numpy() / 1e9
    np.testing.assert_allclose(t_alive, [0, 0, 0, CUT_AT * TS], atol=TS)  # wall time mapped to sim time
    verify = subprocess.run([_viewer_binary(), "rrd", "verify", str(rrd)], capture_output=True, text=True, check=False)
    assert verify.returncode == 0, verify.stderr


def test_truncated_mcap_replays(replayed, tmp_path):
    mcap, _ = replayed
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    rrd = tmp_path / "cut.rrd"
    assert main(["replay", str(cut), "--rrd", str(rrd)]) == 0
    t, v = read_rrd_scalars(rrd, "dg/DG1/frequency")
    t_ref, v_ref = _mcap_series(mcap, f"gs/{RUN}/plant/meas/DG1", "freq")
    assert 0 < len(t) < PERIODS
    np.testing.assert_array_equal(t, t_ref[: len(t)])
    np.testing.assert_array_equal(v, v_ref[: len(t)])


def test_web_viewer_loopback_only(replayed):
    _, rrd = replayed
    proc, url = serve_web(rrd)
    try:
        for _ in range(100):
            try:
                with urllib.request.urlopen(url, timeout=1) as r:
                    assert r.status == 200
                break
            except OSError:
                time.sleep(0.1)
        else:
            pytest.fail(f"web viewer at {url} did not answer")
        listening = [c.laddr for c in psutil.Process(proc.pid).net_connections("tcp") if c.status == "LISTEN"]
        assert len(listening) == 2 and all(a.ip == "127.0.0.1" for a in listening)
    finally:
        _stop(proc)
    assert proc.poll() is not None and not psutil.pid_exists(proc.pid)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the display check is for Linux")
def test_spawn_needs_display(replayed, monkeypatch):
    mcap, _ = replayed
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(InputError, match="display"):
        replay(mcap, spawn=True)


@pytest.mark.parametrize("content", [b"", b"\x89MCAP0\r\n", bytes(range(256)) * 40])
def test_replay_of_what_is_not_a_recording_is_refused(tmp_path, capsys, content):
    """An empty file, an MCAP with nothing in it and random bytes: one line, exit 2, no .rrd."""
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    assert main(["replay", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gridswarm replay: error: ") and str(bad) in err[0]
    assert not bad.with_suffix(".rrd").exists()


def _blueprint_names(rrd):
    """{display name: (view class, origin)} of the .rrd's blueprint; containers have no class."""
    reader = RrdReader(rrd)
    out = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        for row in chunk.to_record_batch().to_pylist():
            for kind in ("ViewBlueprint", "ContainerBlueprint"):
                if name := row.get(f"{kind}:display_name"):
                    out[name[0]] = (
                        (row.get(f"{kind}:class_identifier") or [None])[0],
                        (row.get(f"{kind}:space_origin") or [None])[0],
                    )
    return out


def test_no_black_start_panels_without_a_black_start(replayed):
    _, rrd = replayed
    assert not [c.entity_path for c in RrdReader(rrd).stream() if c.entity_path.startswith("/blackstart")]
    assert "Black start" not in _blueprint_names(rrd)


_LABELS = {"FollowMe": "1", "IFollow": "2", "LeaderFollowMe": "3", "StartupOrder": "8"}


def _changes(v):
    return v[np.r_[True, v[1:] != v[:-1]]].tolist()


def _sequence_chart(rrd):
    """The static arrows of the sequence chart as {(label, src, dst, t_sent, t_delivered)}, each end's
    DG the one whose row (the label at the start of its lifeline) is nearest."""

    def static(entity):
        (batch,) = [c.to_record_batch() for c in RrdReader(rrd).stream().filter(content=entity)]
        assert "sim_time" not in batch.schema.names  # static: the whole chart at any time
        return lambda field: batch[field][0].as_py()

    dgs, arrows = static("/blackstart/sequence/dgs"), static("/blackstart/sequence/messages")
    rows = {y: name for (_, y), name in zip(dgs("Points2D:positions"), dgs("Points2D:labels"))}

    def dg(y):
        return rows[min(rows, key=lambda r: abs(r - y))]

    out = set()
    for (x, y), (dx, dy), label in zip(
        arrows("Arrows2D:origins"), arrows("Arrows2D:vectors"), arrows("Arrows2D:labels")
    ):
        out.add((label, dg(y), dg(y + dy), round(x, 4), round(x + dx, 4)))
    return out


@pytest.mark.zenoh
@pytest.mark.slow
def test_black_start_panels(tmp_path):
    """A real black start, replayed: the plan's switches, the energised buses, the P served, DG2's
    phases, the graph as built and the sequence chart of Fig. 6.5, in a column of their own."""
    res = Launcher(fast(tmp_path), progress=False, out=tmp_path / "run", duration=7.0).run()
    mcap = tmp_path / "run" / "run.mcap"
    rrd = replay(mcap)
    t, closed = read_rrd_scalars(rrd, "blackstart/switches/10-11")
    assert _changes(closed) == [0, 1] and t[np.argmax(closed)] == pytest.approx(0.01)  # first reported closed
    _, closed = read_rrd_scalars(rrd, "blackstart/switches/30-31")
    assert _changes(closed) == [0, 1]
    _, n = read_rrd_scalars(rrd, "blackstart/energised_buses")
    assert _changes(n) == [0, 51, 56]  # sections A, B, C (the initial segment), then D (30-31)
    _, phase = read_rrd_scalars(rrd, "blackstart/phase/DG2")
    assert _changes(phase) == [0, 1, 2, 3, 4]  # UNPOWERED, IDLE, SELECTED, SYNCING, CONNECTED
    t, served = read_rrd_scalars(rrd, "blackstart/p_served_kw")
    ends = [s["end"] for s in res["blackstart"]["stages"] if "end" in s]
    assert ends and served[0] == 0
    for end in ends:  # the report's P served at the end of each stage
        assert served[np.searchsorted(t, end["t_s"] - 1e-9)] == pytest.approx(end["p_served_kw"], rel=1e-12)
    graph = [c.to_record_batch() for c in RrdReader(rrd).stream().filter(content="/blackstart/graph")]
    edges = sorted(
        (ts, [[e["first"], e["second"]] for e in es])
        for b in graph
        for ts, es in zip(b.column("sim_time").cast("int64").to_pylist(), b.column("GraphEdges:edges").to_pylist())
    )
    assert edges[0] == (0, []) and edges[-1][1] == res["blackstart"]["final_graph"]
    assert all(all(e in b for e in a) for (_, a), (_, b) in zip(edges, edges[1:]))  # it only grew
    (notes,) = [c.to_record_batch() for c in RrdReader(rrd).stream().filter(content="/blackstart/notes")]
    notes = [n for ns in notes.column("TextLog:text").to_pylist() for n in ns]
    assert "DG1: DG2 follows me" in notes and "dso (WAITING): step 0 done" in notes
    chart = _sequence_chart(rrd)
    recorded = {
        (_LABELS[d["msg"]["type"]], d["src"], d["dst"], round(d["t_sent"], 4), round(d["t_delivered"], 4))
        for topic, _, _, d in read_messages(mcap)
        if "/link/" in topic and d["msg"]["type"] in _LABELS
    }
    assert chart == recorded
    first: dict[tuple, tuple] = {}
    for arrow in sorted(chart, key=lambda a: a[3]):
        first.setdefault(arrow[:3], arrow)
    invite, answer, order = first["3", "DG1", "DG2"], first["2", "DG2", "DG1"], first["8", "DG1", "DG2"]
    assert invite[4] <= answer[3] and answer[4] <= order[3]  # the invitation, its answer, then the order
    views = _blueprint_names(rrd)
    assert views["Black start"] == (None, None)
    assert views["Message sequence: types 1, 2, 3, 8 (x: t [s])"] == ("2D", "blackstart/sequence")
    assert views["Used communication graph (phase)"] == ("Graph", "blackstart/graph")
