"""bridge/replay.py: MCAP (in the recorder's format) -> .rrd whose series match the MCAP.

The MCAP is written here with the mcap Writer the way bridge/recorder.py writes it: one channel per
key with the JSON Schema of its type, publish_time = round(t * 1e9) for messages with a ``t`` and
the wall time otherwise (Delivery, Tick, liveliness), liveliness on channel "alive", metadata "run".
XDG directories point at a temp dir (tests/conftest.py), so the Rerun CLI writes no analytics.
"""

import io
import json
import os
import re
import subprocess
import sys
import time
import urllib.request
from collections import Counter, defaultdict

import msgspec
import numpy as np
import psutil
import pytest
from browser import Browser, find_chromium
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from rerun.chunk import RrdReader
from swarm_helpers import assert_messages_match_schemas, fast, launch

from gridswarm.app.cli import main
from gridswarm.app.dashboard import (
    _NODE,
    AS_STARTED,
    CHANGED,
    CUT,
    MIN_SPAN_PU,
    PALETTE,
    Dashboard,
    Layers,
    Units,
    _box,
    _overlap,
    feeder_layout,
    node_positions,
    scenario_links,
)
from gridswarm.app.event_text import is_change, sentence
from gridswarm.app.launcher import Launcher
from gridswarm.app.replay import _stop, _viewer_binary, read_rrd_scalars, replay, serve_web
from gridswarm.bridge import messages as M
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.recorder import read_messages
from gridswarm.bridge.schema import json_schema
from gridswarm.errors import InputError
from gridswarm.scenario import SCENARIO_DIR, load_scenario

RUN, DGS, PERIODS, TS = "t1", ("DG1", "DG2", "DG3"), 400, 0.01
LINKS = [("DG1", "DG2"), ("DG2", "DG1"), ("DG2", "DG3"), ("DG3", "DG2")]
CUT_AT = 250  # DG2->DG3 and DG3->DG2 cut from this period on
SLOW_AT = 150  # DG1->DG2 and DG2->DG1 at 50 ms, 20 % loss from this period on (in the link tables only)
STEP_AT = 100  # a scenario event (the plant's Event only: the synthetic measurements do not change)
WALL0 = 1_700_000_000_000_000_000


def _write_mcap(path):  # noqa: C901
    """A 4 s run of three converters: Meas, SetPoint, AgentOut (DG1/DG2 periodic, DG3 event
    triggered), Delivery one period later, Tick, Clock, Profile, LinkStats, LinkTable at each link
    change, Event (a scenario event, the cut), liveliness; no scenario (so: pu); in the layout
    of the recordings made before log_time and publish_time both became the wall time of the put
    (publish_time = sim time, liveliness without a schema), which the replay still reads."""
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
                    typ.__name__, SchemaEncoding.JSONSchema, json.dumps(json_schema(typ)).encode()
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
            table = [
                M.LinkState(
                    s,
                    d,
                    0.05 if k >= SLOW_AT and "DG1" in (s, d) else 0.01,
                    0,
                    0.2 if k >= SLOW_AT and "DG1" in (s, d) else 0,
                    k >= CUT_AT and "DG3" in (s, d),
                    sent[s, d],
                    delivered[s, d],
                    dropped[s, d],
                )
                for s, d in LINKS
            ]
            if k % 100 == 99 or k == CUT_AT:
                put(keys.link_stats, M.LinkStats(t, table), wall + 8)
            if k in (SLOW_AT, CUT_AT):
                put(keys.link_table, M.LinkTable(t, "a change", table), wall + 8)
            if k == STEP_AT:
                put(
                    keys.events("plant", "plant"),
                    M.Event(t, "plant/plant", "event breaker L1 {'closed': True}"),
                    wall + 9,
                )
            if k == CUT_AT:
                put(
                    keys.events("bridge", "bridge"),
                    M.Event(t, "bridge", "links DG2->DG3, DG3->DG2: cut", "warn"),
                    wall + 9,
                )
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


@pytest.mark.slow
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
        t, count = read_rrd_scalars(rrd, f"links/delivered/{src}->{dst}")
        np.testing.assert_allclose(t, t_ref, rtol=0, atol=1e-9)  # sim time, not the wall publish_time
        np.testing.assert_array_equal(count, np.arange(1, len(t_ref) + 1))
    _, dropped = read_rrd_scalars(rrd, "links/dropped/DG3->DG2")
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
        "/feeder/profile/v",
        "/feeder/profile/limits",
        "/comm/nodes",
        "/comm/links",
        "/comm/labels",
        "/events",
        "/events/alive",
        "/plant/rtf",
        "/plant/deadline_misses",
        "/plant/refused_setpoints",
        "/plant/late_max_ms",
        "/dg/DG2/applied/E_star",
    } <= entities
    (alive,) = [c.to_record_batch() for c in RrdReader(rrd).stream().filter(content="/events/alive")]
    t_alive = alive.column("sim_time").cast("int64").to_numpy() / 1e9
    np.testing.assert_allclose(t_alive, [0, 0, 0, CUT_AT * TS], atol=TS)  # wall time mapped to sim time
    verify = subprocess.run([_viewer_binary(), "rrd", "verify", str(rrd)], capture_output=True, text=True, check=False)
    assert verify.returncode == 0, verify.stderr


def _rgb(packed: int) -> tuple:
    return packed >> 24, (packed >> 16) & 255, (packed >> 8) & 255


def _graph_states(rrd):
    """[(sim time [s], edge labels, link colours)] of the communication graph, one per state logged."""

    def by_time(entity, field):
        out = {}
        for chunk in RrdReader(rrd).stream().filter(content=entity):
            batch = chunk.to_record_batch()
            out.update(zip(batch.column("sim_time").cast("int64").to_pylist(), batch.column(field).to_pylist()))
        return out

    labels, colours = by_time("/comm/labels", "Points2D:labels"), by_time("/comm/links", "Arrows2D:colors")
    return [(t / 1e9, sorted(labels[t]), [_rgb(c) for c in colours[t]]) for t in sorted(colours)]


def test_events_read_as_sentences_and_mark_the_curves(replayed):
    """The event log says what happened in words (no dict repr); each change of the grid or the
    network (the scenario event, the cut) puts a marker on every converter's curve in each
    converter panel, at its value then."""
    mcap, rrd = replayed
    (events,) = [c.to_record_batch() for c in RrdReader(rrd).stream().filter(content="/events")]
    texts = [t for ts in events.column("TextLog:text").to_pylist() for t in ts]
    assert "plant: scenario event: breaker of L1 closed" in texts
    assert "bridge: links DG2->DG3, DG3->DG2: cut" in texts
    assert not any("{" in t for t in texts)
    for entity, topic, field in [("frequency", "plant/meas", "freq"), ("omega_star", "plant/cmd", "omega_star")]:
        rows = sorted(
            (t / 1e9, v)
            for c in RrdReader(rrd).stream().filter(content=f"/markers/{entity}", has_timeline="sim_time")
            for t, v in zip(
                c.to_record_batch()["sim_time"].cast("int64").to_pylist(),
                c.to_record_batch()["Scalars:scalars"].to_pylist(),
            )
        )
        np.testing.assert_allclose([t for t, _ in rows], [STEP_AT * TS, CUT_AT * TS], atol=1e-9)
        for ts, values in rows:
            on_curves = [np.interp(ts, *_mcap_series(mcap, f"gs/{RUN}/{topic}/{dg}", field)) for dg in DGS]
            np.testing.assert_allclose(values, on_curves, rtol=1e-12)
    props = _view_properties(rrd)
    assert props["Frequency [pu]"]["ViewContents:query"] == [f"dg/{dg}/frequency" for dg in DGS] + ["markers/frequency"]


@pytest.mark.parametrize(
    "source, text, said, change",
    [
        ("plant/plant", "event breaker L1 {'closed': True}", "plant: scenario event: breaker of L1 closed", True),
        ("plant/plant", "event load_scale L3 {'factor': 1.5}", "plant: scenario event: load L3 scaled by 1.5", True),
        (
            "plant/plant",
            "event setpoint DG1 {'e_star': 1.02}",
            "plant: scenario event: set points of DG1: E* = 1.02 pu",
            True,
        ),
        ("plant/plant", "event trip DG4 {}", "plant: scenario event: DG4 tripped", True),
        ("plant/plant", "L1 opened at t = 2.0000 s", "plant: L1 opened at t = 2.0000 s", True),
        ("bridge/bridge", "links DG4->DG5: cut", "bridge: links DG4->DG5: cut", True),
        (
            "agent/DG3",
            "stopped: {'steps': 300, 'meas_age_s': {'n': 300, 'p50': 0.0044668}, 'implausible': {}}",
            "agent DG3: stopped: steps 300, meas age [s] (n 300, p50 0.004467), implausible none",
            False,
        ),
        (
            "bridge/bridge",
            "stopped: {'links': {'DG1->DG2': (300, 299, 1)}, 'ok': True}",
            "bridge: stopped: links (DG1->DG2 (300, 299, 1)), ok yes",
            False,
        ),
        ("viewer/viewer", "a {brace} that is no dict", "viewer: a {brace} that is no dict", False),
    ],
)
def test_event_text(source, text, said, change):
    assert sentence(source, text) == said and is_change(source, text) == change


def test_converter_panels_span_their_data(replayed):
    """A converter panel's y axis is the whole run's range of its curves, 5 % either side."""
    mcap, rrd = replayed
    f = np.concatenate([_mcap_series(mcap, f"gs/{RUN}/plant/meas/{dg}", "freq")[1] for dg in DGS])
    ((lo, hi),) = _view_properties(rrd)["Frequency [pu]"]["ScalarAxis:range"]
    assert (lo, hi) == pytest.approx((f.min() - 0.05 * np.ptp(f), f.max() + 0.05 * np.ptp(f)), rel=1e-12)


def test_engineering_units_by_default_pu_on_request(tmp_path):
    """A run of the default case (S_b = 3 MVA, V_b = 12.6 kV, f_b = 50 Hz) shows its converters in
    Hz, kV, kW and kvar with the bases in the strip's title, in pu with ``pu``; round-off in the
    frequency stays a flat line in the middle of a panel of the least span."""
    mcap = tmp_path / "run.mcap"
    _record(mcap, "default", load_scenario("default").to_toml())
    for pu, scale, legend in [
        (False, {"frequency": 50, "voltage": 12.6, "P": 3000, "Q": 3000}, "S_b = 3 MVA, V_b = 12.6 kV, f_b = 50 Hz"),
        (True, {"frequency": 1, "voltage": 1, "P": 1, "Q": 1}, "pu of S_b = 3 MVA, V_b = 12.6 kV, f_b = 50 Hz"),
    ]:
        rrd = replay(mcap, tmp_path / f"pu-{pu}.rrd", pu=pu)
        for entity, pu_value in [("frequency", 1.0), ("voltage", 1.0), ("P", 0.5), ("Q", 0.1)]:
            _, v = read_rrd_scalars(rrd, f"dg/DG2/{entity}")
            np.testing.assert_allclose(v, pu_value * scale[entity], rtol=1e-9)
        views, props = _blueprint_names(rrd), _view_properties(rrd)
        units = ["pu"] * 6 if pu else ["Hz", "kV", "kW", "kvar", "Hz", "kV"]
        titles = ["Frequency", "Voltage |v|", "Active power P", "Reactive power Q", "Set point ω*", "Set point E*"]
        assert all(f"{t} [{u}]" in views for t, u in zip(titles, units))
        assert f"DG colours; {legend}" in views
        ((lo, hi),) = props[f"Frequency [{units[0]}]"]["ScalarAxis:range"]
        assert hi - lo == pytest.approx(1.1 * MIN_SPAN_PU["f"] * scale["frequency"], rel=1e-6)
        assert (lo + hi) / 2 == pytest.approx(scale["frequency"], rel=1e-11)


def test_units():
    """The conversions, the live view's rounding and the least span."""
    units = Units.of(load_scenario("default"))
    assert (units.scale("frequency"), units.scale("E_star"), units.scale("Q"), units.scale("rtf")) == (
        50.0,
        12.6,
        3000.0,
        1.0,
    )
    assert units.rounded("frequency", 1.0 + 3e-12) == units.rounded("frequency", 1.0 - 3e-12) == 50.0
    assert units.rounded("P", 0.123456789) == pytest.approx(370.37, abs=0.003)
    assert units.y_range("P", [0.1, 0.2]) == pytest.approx((285.0, 615.0))
    assert Units.of(None).unit("P") == Units.of(load_scenario("default"), pu=True).unit("P") == "pu"


def _title_budget(node, width: float) -> list[tuple[str, float]]:
    """(title, width [px]) of every view under a blueprint node ``width`` px wide."""
    if not hasattr(node, "kind"):
        return [(str(node.name), width)]
    kind, parts = str(node.kind), node.contents
    if kind == "Horizontal":
        shares = node.column_shares or [1] * len(parts)
        return [v for p, sh in zip(parts, shares) for v in _title_budget(p, width * sh / sum(shares))]
    if kind == "Grid":
        return [v for p in parts for v in _title_budget(p, width / (node.grid_columns or 1))]
    return [v for p in parts for v in _title_budget(p, width)]


@pytest.mark.parametrize("layers", [Layers(), Layers(dispatch=True), Layers(sync=True), Layers(blackstart=True)])
def test_titles_fit(layers):
    """Every panel's title fits its title bar in a 1600 px window (about 7.5 px a character, 90 px
    for the icon and the buttons), with the upper layers that the shipped scenarios have."""
    dash = Dashboard([f"DG{k}" for k in range(1, 8)], load_scenario("default"))
    budget = _title_budget(dash.blueprint(layers).root_container, 1600.0)
    assert len(budget) >= 17
    cut = [(title, round(w)) for title, w in budget if 7.5 * len(title) + 90 > w]
    assert not cut, f"titles cut: {cut}"


def test_graph_labels_clear_the_nodes(tmp_path):
    """On the default case's graph (a chain of one-way links), with a link changed and two cut, no
    link label covers a node or a node's name (the boxes Rerun draws them in, as modelled), and
    each name sits just below its node."""
    import rerun as rr

    sc = load_scenario("default")
    links = [
        msgspec.structs.replace(s, delay_s=0.05, loss=0.2) if (s.src, s.dst) == ("DG2", "DG3") else s
        for s in scenario_links(sc)
    ]
    links = [msgspec.structs.replace(s, cut=True) if "DG5" in (s.src, s.dst) else s for s in links]
    rec = rr.RecordingStream("gridswarm")
    rec.save(tmp_path / "graph.rrd")
    dash = Dashboard(sc.swarm.agents, sc)
    dash.link_table(rec, links)
    rec.flush()
    rec.disconnect()

    def points(entity):
        (batch,) = [c.to_record_batch() for c in RrdReader(tmp_path / "graph.rrd").stream().filter(content=entity)]
        return batch["Points2D:positions"][0].as_py(), batch["Points2D:labels"][0].as_py()

    (nodes, _), (names, named), (at, labels) = points("/comm/nodes"), points("/comm/names"), points("/comm/labels")
    assert "50 ms, 20 % loss" in labels and "cut" in labels
    assert named == list(sc.swarm.agents) and np.allclose(np.subtract(names, nodes), (0, _NODE))
    taken = [(x - _NODE, y - _NODE, x + _NODE, y + _NODE) for x, y in nodes] + [
        _box(p, n) for p, n in zip(names, named)
    ]
    assert not [(t, p) for p, t in zip(at, labels) if any(_overlap(_box(p, t), b) for b in taken)]


def test_used_graph_is_a_grid_of_labels(tmp_path):
    """The black start's used graph: each DG in a cell of its own, wider than its label, in DG order."""
    import rerun as rr

    from gridswarm.agents.blackstart import Phase

    rec = rr.RecordingStream("gridswarm")
    rec.save(tmp_path / "used.rrd")
    state = {f"DG{k}": (Phase.IDLE, None) for k in range(1, 8)} | {"DG2": (Phase.SYNCING, "DG1")}
    Dashboard(list(state)).used_graph(rec, state)
    rec.flush()
    rec.disconnect()
    (batch,) = [
        c.to_record_batch() for c in RrdReader(tmp_path / "used.rrd").stream() if c.entity_path == "/blackstart/graph"
    ]
    xy = np.array(batch["GraphNodes:positions"][0].as_py())
    labels = batch["GraphNodes:labels"][0].as_py()
    assert labels[:2] == ["DG1 1 idle", "DG2 3 syncing"]
    dx, dy = np.abs(xy[:, None] - xy[None]).transpose(2, 0, 1)
    apart = (dx >= 8 * max(map(len, labels))) | (dy >= 30)  # a label is about 7 px a character, 20 px high
    assert apart[~np.eye(len(xy), dtype=bool)].all()
    assert batch["GraphEdges:edges"][0].as_py() == [{"first": "DG1", "second": "DG2"}]


def test_link_changes_on_the_graph(replayed):
    """The graph changes at each LinkTable's sim time, not at the next LinkStats: the links as they
    started, DG1<->DG2 slowed (orange, one label for both directions), then DG2<->DG3 cut (red)."""
    _, rrd = replayed
    states = _graph_states(rrd)
    assert [t for t, _, _ in states] == pytest.approx([0, SLOW_AT * TS, CUT_AT * TS], abs=1e-9)
    (_, labels0, colours0), (_, labels1, colours1), (_, labels2, colours2) = states
    assert labels0 == ["10 ms", "10 ms"] and set(colours0) == {AS_STARTED}
    assert labels1 == ["10 ms", "50 ms, 20 % loss"] and sorted(colours1) == sorted([AS_STARTED] * 2 + [CHANGED] * 2)
    assert labels2 == ["50 ms, 20 % loss", "cut"] and sorted(colours2) == sorted([CHANGED] * 2 + [CUT] * 2)


def test_feeder_layout_of_the_69_bus_case():
    """The converters sit at their buses of the feeder's one-line layout: the main feeder (buses 1 to
    27) is the top row, every bus has a place of its own, no two converters are closer than one
    branch, and the layout depends on the network only (not on the order of its branches)."""
    sc = load_scenario("default")
    net = sc.system.net
    layout = feeder_layout(net.bus_ids, net.br_from, net.br_to)
    assert layout == feeder_layout(net.bus_ids, net.br_from[::-1], net.br_to[::-1])
    assert len(set(layout.values())) == len(net.bus_ids) == 69
    assert sorted(b for b, (_, y) in layout.items() if y == 0) == list(range(1, 28))
    pos = node_positions(sc.swarm.agents, sc)
    assert pos == node_positions(reversed(sc.swarm.agents), load_scenario("default"))
    assert [pos[dg] for dg in ("DG1", "DG2", "DG3")] == [layout[1], layout[11], layout[21]]
    xy = np.array([pos[dg] for dg in sc.swarm.agents])
    gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1)[np.triu_indices(len(xy), 1)]
    assert gaps.min() >= 1.0


def test_layout_without_a_network_is_a_circle():
    pos = node_positions(["DG3", "DG1", "DG2", "DG10"])
    assert list(pos) == ["DG1", "DG2", "DG3", "DG10"]
    xy = np.array(list(pos.values()))
    np.testing.assert_allclose(np.linalg.norm(xy, axis=1), np.linalg.norm(xy[0]))
    assert min(np.linalg.norm(a - b) for i, a in enumerate(xy) for b in xy[i + 1 :]) > 1.5


def test_dashboard_panels(replayed):
    """The panels of a run without upper layers, each with its origin (a run without its scenario:
    in pu, no bases); every time series shows the whole run and carries no legend over its curves;
    the text logs leave out the entity path."""
    _, rrd = replayed
    views = _blueprint_names(rrd)
    assert {
        "DG colours; pu (no scenario, no bases)": ("2D", "legend"),
        "Frequency [pu]": ("TimeSeries", "/"),
        "Set point E* [pu]": ("TimeSeries", "/"),
        "Communication graph on the feeder (link: delay, loss)": ("2D", "comm"),
        "Feeder voltage profile |V| [pu] over bus number": ("2D", "feeder/profile"),
        "Delivered/link": ("TimeSeries", "links/delivered"),
        "Dropped/link": ("TimeSeries", "links/dropped"),
        "Real-time factor": ("TimeSeries", "plant/rtf"),
        "Deadline misses": ("TimeSeries", "plant/deadline_misses"),
        "Refused set points": ("TimeSeries", "plant/refused_setpoints"),
        "Worst lateness [ms]": ("TimeSeries", "plant/late_max_ms"),
        "Events": ("TextLog", "events"),
    }.items() <= views.items()
    assert "Upper layers" not in views
    props = _view_properties(rrd)
    series = [name for name, (kind, _) in views.items() if kind == "TimeSeries"]
    assert all(props[name]["PlotLegend:visible"] == [False] for name in series)
    whole_run = [{"start": None, "end": None}]  # both ends infinite: the recording's first to last time
    assert all(props[name]["TimeAxis:view_range"] == whole_run for name in series)
    columns = [{"visible": True, "kind": 2}, {"visible": True, "kind": 3}]  # level, body
    assert props["Events"]["TextLogColumns:text_log_columns"] == columns


def test_upper_layer_panels(tmp_path):
    """A scenario's upper layers each have their panels from the start (a live view fills them as
    the messages come); the layers are read off the scenario."""
    import rerun as rr

    assert Layers.of(load_scenario("ed_69bus")) == Layers(dispatch=True)
    assert Layers.of(load_scenario("ieee69_sync")).sync and Layers.of(load_scenario("blackstart_ieee69")).blackstart
    rec = rr.RecordingStream("gridswarm")
    rec.save(tmp_path / "bp.rrd")
    rec.send_blueprint(Dashboard(["DG1", "DG2"]).blueprint(Layers(True, True, True)))
    rec.flush()
    rec.disconnect()
    views = _blueprint_names(tmp_path / "bp.rrd")
    assert views["Upper layers"] == views["Black start"] == (None, None)
    assert {
        "Dispatch: λ_v per agent [$/MWh]": ("TimeSeries", "dispatch/lambda_v"),
        "Cost [$/h]: blue run, orange optimal": ("TimeSeries", "dispatch/cost"),
        "Re-synchronisation: θ_diff [deg]": ("TimeSeries", "sync/theta_diff_deg"),
        "Grid breaker closed": ("TimeSeries", "sync/breaker_closed"),
        "Energised buses (|V| > 0.5 pu)": ("TimeSeries", "blackstart/energised_buses"),
        "Messages 1, 2, 3, 8 over t [s]": ("2D", "blackstart/sequence"),
    }.items() <= views.items()


@pytest.mark.slow
def test_truncated_mcap_replays(replayed, tmp_path, caplog):
    mcap, _ = replayed
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    rrd = tmp_path / "cut.rrd"
    assert main(["replay", str(cut), "--rrd", str(rrd)]) == 0
    (said,) = [r.getMessage() for r in caplog.records if "truncated" in r.getMessage()]  # and how much was read
    assert re.search(
        rf"is truncated .*: \d+ messages up to t = [\d.]+ s read, from a file of {cut.stat().st_size} bytes", said
    )
    t, v = read_rrd_scalars(rrd, "dg/DG1/frequency")
    t_ref, v_ref = _mcap_series(mcap, f"gs/{RUN}/plant/meas/DG1", "freq")
    assert 0 < len(t) < PERIODS
    np.testing.assert_array_equal(t, t_ref[: len(t)])
    np.testing.assert_array_equal(v, v_ref[: len(t)])
    # --repair: a finished copy (the seeking reader needs its summary and footer), replayed alike
    assert main(["replay", str(cut), "--repair", "--rrd", str(tmp_path / "fixed.rrd")]) == 0
    with open(tmp_path / "cut.repaired.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count > 0
    np.testing.assert_array_equal(read_rrd_scalars(tmp_path / "fixed.rrd", "dg/DG1/frequency")[1], v)


def _wait_for(url: str) -> None:
    for _ in range(100):
        try:
            with urllib.request.urlopen(url, timeout=1) as r:
                assert r.status == 200
            return
        except OSError:
            time.sleep(0.1)
    pytest.fail(f"web viewer at {url} did not answer")


def test_web_viewer_loopback_only(replayed):
    _, rrd = replayed
    proc, url = serve_web(rrd)
    try:
        _wait_for(url)
        listening = [c.laddr for c in psutil.Process(proc.pid).net_connections("tcp") if c.status == "LISTEN"]
        assert len(listening) == 2 and all(a.ip == "127.0.0.1" for a in listening)
    finally:
        _stop(proc)
    assert proc.poll() is not None and not psutil.pid_exists(proc.pid)


def test_cli_passes_the_web_port(monkeypatch, tmp_path):
    import gridswarm.app.replay as replay_module

    seen = {}
    monkeypatch.setattr(replay_module, "replay", lambda *a, **kw: seen.update(kw) or tmp_path / "run.rrd")
    assert main(["replay", str(tmp_path / "run.mcap"), "--web", "--web-port", "8123"]) == 0
    assert seen["web"] and seen["web_port"] == 8123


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


def _view_properties(rrd) -> dict[str, dict]:
    """{view name: {component: value}} of the view properties in the .rrd's blueprint
    ("TimeAxis:view_range", "ScalarAxis:range", ...)."""
    reader = RrdReader(rrd)
    names, props = {}, defaultdict(dict)
    for chunk in reader.stream(store=reader.blueprints()[0]):
        for row in chunk.to_record_batch().to_pylist():
            if name := row.get("ViewBlueprint:display_name"):
                names[chunk.entity_path] = name[0]
            elif chunk.entity_path.startswith("/view/"):
                view = chunk.entity_path.rsplit("/", 1)[0]
                props[view] |= {k: v for k, v in row.items() if ":" in k and v is not None}
    return {name: props[path] for path, name in names.items()}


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
    counts = assert_messages_match_schemas(mcap)
    assert {"BlackStartStatus", "DsoStatus", "AgentOut", "Tick"} <= set(counts)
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
    stages = res["blackstart"]["stages"]
    assert stages and served[0] == 0
    for s in stages:  # the report's P served at the end of each stage
        assert served[np.searchsorted(t, s["end"]["t_s"] - 1e-9)] == pytest.approx(s["p_served_kw"], rel=1e-12)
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
    ticks = [d for topic, _, _, d in read_messages(mcap) if "/bridge/tick/" in topic]
    assert not any("/link/" in topic for topic, _, _, _ in read_messages(mcap))  # lockstep: in the ticks
    recorded = {
        (_LABELS[d["msg"]["type"]], d["src"], d["dst"], round(d["t_sent"], 4), round(d["t_delivered"], 4))
        for tick in ticks
        for d in tick["deliveries"]
        if d["msg"]["type"] in _LABELS
    }
    assert chart == recorded
    first: dict[tuple, tuple] = {}
    for arrow in sorted(chart, key=lambda a: a[3]):
        first.setdefault(arrow[:3], arrow)
    invite, answer, order = first["3", "DG1", "DG2"], first["2", "DG2", "DG1"], first["8", "DG1", "DG2"]
    assert invite[4] <= answer[3] and answer[4] <= order[3]  # the invitation, its answer, then the order
    views = _blueprint_names(rrd)
    assert views["Black start"] == (None, None)
    assert views["Messages 1, 2, 3, 8 over t [s]"] == ("2D", "blackstart/sequence")
    assert views["Used communication graph (phase)"] == ("Graph", "blackstart/graph")


LINK_EVENTS = """
[[links.event]]
t = 0.2
op = "set"
edges = "DG2->DG3"
delay_s = 0.05
loss = 0.2
[[links.event]]
t = 0.4
op = "cut"
edges = "DG4->DG5"
[run]
duration = 0.6
[[events]]
t = 0.1
kind = "breaker"
target = "L1"
closed = true
"""
PERIOD = 0.01  # [s] the default case's control period


@pytest.fixture(scope="module")
def links_run(tmp_path_factory):
    """A short lockstep run of the default case, a load step at 0.1 s, a `links set` at 0.2 s and a
    `links cut` at 0.4 s; its .rrd."""
    tmp = tmp_path_factory.mktemp("links")
    path = tmp / "links.toml"
    path.write_text(f'extends = "{SCENARIO_DIR / "default.toml"}"\n{LINK_EVENTS}')
    launch(str(path), out=tmp / "run")
    return replay(tmp / "run" / "run.mcap")


@pytest.mark.zenoh
@pytest.mark.slow
def test_link_set_and_cut_of_a_run_on_the_graph(links_run):
    """The replayed graph shows the set and the cut of a real run within one period of their sim
    times: DG2->DG3 orange and labelled, then DG4->DG5 red."""
    (t0, _, colours0), (t1, labels1, colours1), (t2, labels2, colours2) = _graph_states(links_run)
    assert t0 == 0 and set(colours0) == {AS_STARTED}
    assert abs(t1 - 0.2) <= PERIOD + 1e-12 and colours1.count(CHANGED) == 1 and "50 ms, 20 % loss" in labels1
    assert abs(t2 - 0.4) <= PERIOD + 1e-12 and colours2.count(CUT) == 1 and colours2.count(CHANGED) == 1
    assert "cut" in labels2


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_real_run_matches_its_schemas_and_is_stamped_with_wall_time(links_run):
    """Every message of a real run is valid against its channel's JSON Schema, and the MCAP times
    are the wall time of the put (log_time = publish_time), the sim time the message's own."""
    mcap = links_run.with_suffix(".mcap")
    counts = assert_messages_match_schemas(mcap)
    wanted = {"Meas", "SetPoint", "AgentOut", "Tick", "Clock", "Profile", "LinkStats", "LinkTable", "Event", "Alive"}
    assert wanted <= set(counts), f"missing channels: {wanted - set(counts)}"
    clocks = [(log, pub, d) for topic, log, pub, d in read_messages(mcap) if topic.endswith("/plant/clock")]
    assert all(log == pub for log, pub, _ in clocks)
    assert all(0 <= pub - d["wall"] * 1e9 < 1e9 for _, pub, d in clocks)  # put just after its wall stamp
    assert clocks[-1][2]["t"] == pytest.approx(0.6) and clocks[0][1] > 1.6e18  # not 1970


# Where each panel of a run without upper layers sits, as fractions (x0, y0, x1, y1) of the area
# between the viewer's top bar and its time bar: the blueprint's column and row shares.
_CONVERTER_ROWS = [(1 + 4 * k) / 13 for k in range(4)]
_PANELS = {
    **{
        name: (0.25 * col, _CONVERTER_ROWS[row], 0.25 * (col + 1), _CONVERTER_ROWS[row + 1])
        for row, pair in enumerate([("frequency", "voltage"), ("P", "Q"), ("omega_star", "E_star")])
        for col, name in enumerate(pair)
    },
    "graph": (0.5, 0, 1, 5 / 15),
    "profile": (0.5, 5 / 15, 1, 8 / 15),
    "delivered": (0.5, 8 / 15, 4 / 6, 10 / 15),
    "dropped": (4 / 6, 8 / 15, 5 / 6, 10 / 15),
    "sent": (5 / 6, 8 / 15, 1, 10 / 15),
    "rtf": (0.5, 10 / 15, 0.75, 11.5 / 15),
    "deadline_misses": (0.75, 10 / 15, 1, 11.5 / 15),
    "refused_setpoints": (0.5, 11.5 / 15, 0.75, 13 / 15),
    "late_max_ms": (0.75, 11.5 / 15, 1, 13 / 15),
    "events": (0.5, 13 / 15, 1, 1),
}
_LINE = (31, 119, 180)  # the profile's and the plant panels' line (and DG1's)
_RED = (220, 40, 40)  # the profile's limits


def _panel_pixels(image: np.ndarray, panel: str) -> np.ndarray:
    """The inside of one panel of a screenshot (its title bar, its sides and its axis labels left
    out), H x W x 3."""
    top, bottom = 40, image.shape[0] - 40  # the viewer's top bar and collapsed time panel
    x0, y0, x1, y1 = _PANELS[panel]
    w = image.shape[1]
    (x0, x1), (y0, y1) = (x0 * w, x1 * w), (top + y0 * (bottom - top), top + y1 * (bottom - top))
    dx, dy = 0.15 * (x1 - x0), 0.05 * (y1 - y0)
    return image[int(y0 + 30) : int(y1 - dy), int(x0 + dx) : int(x1 - dx)]


def _run_on_the_time_axis(image: np.ndarray) -> tuple[float, list[float]]:
    """In the frequency panel of a screenshot: the share of the panel's width that the DG curves
    span, and where the (black) event markers sit along them, 0 at the first sample, 1 at the last."""
    top, bottom = 40, image.shape[0] - 40
    x0, y0, x1, y1 = _PANELS["frequency"]
    w = image.shape[1]
    region = image[int(top + y0 * (bottom - top) + 30) : int(top + y1 * (bottom - top)), int(x0 * w) : int(x1 * w)]
    near = [np.all(np.abs(region.astype(int) - c) <= 40, axis=-1) for c in PALETTE[:7]]
    drawn = np.any(near, axis=0) & (np.ptp(region.astype(int), axis=-1) >= 40)  # not the grey of the text
    cols, rows = np.flatnonzero(drawn.any(axis=0)), np.flatnonzero(drawn.any(axis=1))
    a, b = cols.min(), cols.max()
    black = (region.max(axis=-1) <= 100) & (np.ptp(region.astype(int), axis=-1) <= 30)  # dark grey to black
    black[:, : a + 2] = black[:, b - 4 :] = False  # the axis labels left of the curves, the time cursor at their end
    black[: max(rows.min() - 6, 0)] = black[rows.max() + 6 :] = False  # a marker is on a curve; the time axis' labels
    marked = np.flatnonzero(black.any(axis=0))
    groups = np.split(marked, np.flatnonzero(np.diff(marked) > 3) + 1) if marked.size else []
    return (b - a) / region.shape[1], [float((g.mean() - a) / (b - a)) for g in groups]


def _pixels_near(region: np.ndarray, colour, tol: int = 40) -> int:
    return int(np.all(np.abs(region.astype(int) - colour) <= tol, axis=-1).sum())


def _empty_panels(image: np.ndarray) -> list[str]:
    """The panels that do not show what they should: (some of) the DG colours in the per-DG panels
    and the message counters, the link colours in the graph, the line and its limits in the
    profile, the line of each plant figure, lines of text in the event log."""
    dgs = PALETTE[:7]
    want = {name: (dgs, 3) for name in ("frequency", "voltage", "P", "Q", "E_star", "delivered")}
    want |= {name: (dgs, 1) for name in ("omega_star", "dropped", "sent")}  # curves on top of each other
    want |= {"graph": ([CHANGED, CUT, *dgs], 9), "profile": ([_LINE, _RED], 2)}
    want |= {name: ([_LINE], 1) for name in ("rtf", "deadline_misses", "refused_setpoints", "late_max_ms")}
    empty = []
    for panel, (colours, n) in want.items():
        region = _panel_pixels(image, panel)
        shown = sum(_pixels_near(region, c) >= 10 for c in colours)
        if shown < n:
            empty.append(f"{panel} ({shown} of {n} colours)")
    if (_panel_pixels(image, "events").max(axis=-1) < 110).sum() < 200:  # dark text on the light theme
        empty.append("events (no text)")
    return empty


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.skipif(  # CI installs chromium and sets GS_REQUIRE_BROWSER: there it must run
    find_chromium() is None and not os.environ.get("GS_REQUIRE_BROWSER"),
    reason="no chromium binary (chromium, chromium-browser, google-chrome) on PATH",
)
def test_dashboard_in_a_real_browser(links_run, tmp_path):
    """The replay's web viewer, opened in headless Chromium over the DevTools protocol, shows every
    panel with its data (not the loading screen), and the first frame with data shows the whole
    run: the frequency curves span the panel, and the markers of the load step (0.1 s), the link
    set (0.2 s) and the cut (0.4 s) sit at those times of the 0.6 s run along them. The screenshot
    is kept as dashboard.png."""
    from PIL import Image  # matplotlib's dependency

    server, url = serve_web(links_run)
    t0 = time.monotonic()
    browser = Browser(find_chromium(), tmp_path / "chromium")
    try:
        _wait_for(url)
        browser.open(url)
        while True:
            png = browser.screenshot()
            image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
            empty = _empty_panels(image)
            if not empty or time.monotonic() - t0 > 180:
                break
            time.sleep(2)
    finally:
        browser.close()
        _stop(server)
    (tmp_path / "dashboard.png").write_bytes(png)
    print(f"\ndashboard loaded in {time.monotonic() - t0:.0f} s: {tmp_path / 'dashboard.png'}")
    assert not empty, f"empty panels: {empty}; see {tmp_path / 'dashboard.png'}"
    share, marks = _run_on_the_time_axis(image)
    t_last = read_rrd_scalars(links_run, "dg/DG1/frequency")[0][-1]
    assert share > 0.7 and marks == pytest.approx([0.1 / t_last, 0.2 / t_last, 0.4 / t_last], abs=0.04), (
        f"the curves span {share:.0%} of the panel, markers at {marks} of them; see {tmp_path / 'dashboard.png'}"
    )


def _record(path, scenario: str, toml: str, periods: int = 30):
    """An MCAP as the recorder's writer makes it (bridge/recorder.py), the default case's Meas
    (f, |v|, P, Q = 1, 1, 0.5, 0.1 pu; f with round-off)."""
    from gridswarm.bridge.recorder import _Writer

    keys = Keys("self-contained")
    with open(path, "wb") as f:
        w = _Writer(f, keys, scenario, toml)
        for k in range(periods):
            for dg in DGS:
                f = 1.0 + 1e-12 * (k % 3)  # round-off only
                m = M.Meas(dg, k, k * TS, f, 1.0, 0.5, 0.1, 0.99, 0.0, 1.0, 1.0, 0.05, 0.1)
                w.sample(keys.meas(dg), M.encode(m), WALL0 + k * 10**7)
        w.w.finish()


def test_a_replay_needs_no_scenario_file(tmp_path, caplog):
    """The MCAP carries the scenario as run (after extends and overrides): the replay reads it from
    there once the user's TOML is gone, also from a file cut short."""
    from gridswarm.app.replay import _read, _scenario

    mine = tmp_path / "mine.toml"
    mine.write_text('extends = "default"\n[gfr]\nbus = [1, 11, 21, 31, 41, 51, 69]\n')
    sc = load_scenario(mine, {"links.delay_s": 0.04})
    mcap = tmp_path / "run.mcap"
    _record(mcap, str(mine), sc.to_toml())
    mine.unlink()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(mcap.read_bytes()[: mcap.stat().st_size * 2 // 3])
    for path in (mcap, cut):
        got = _scenario(_read(path), path)
        assert got.to_toml() == sc.to_toml() and got.swarm.links.default.delay_s == 0.04
        assert list(got.system.net.bus_ids[got.system.gfr.bus]) == [1, 11, 21, 31, 41, 51, 69]
        assert node_positions(got.swarm.agents, got) == node_positions(sc.swarm.agents, sc)
    with caplog.at_level("WARNING", logger="gridswarm.replay"):
        replay(mcap)
    assert not caplog.records


def test_a_recording_without_its_scenario_falls_back_to_the_file(tmp_path, caplog):
    """A recording made before the scenario went into it: its metadata names the file, as before."""
    from gridswarm.app.replay import _read, _scenario

    mine = tmp_path / "mine.toml"
    mine.write_text('extends = "default"\n[links]\ndelay_s = 0.03\n')
    mcap = tmp_path / "old.mcap"
    _record(mcap, str(mine), "")
    assert _scenario(_read(mcap), mcap).swarm.links.default.delay_s == 0.03
    mine.unlink()
    with caplog.at_level("WARNING", logger="gridswarm.replay"):
        assert _scenario(_read(mcap), mcap) is None
    assert caplog.records  # a warning of what the replay leaves out
