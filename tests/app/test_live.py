"""gridswarm/app/live.py: the live view. Messages through the viewer's handler into a Rerun
recording (the replay's entities and blueprint), thinning when it falls behind, the options of
`gridswarm run --view`, and (slow) a real run watched in headless Chromium while it goes on."""

import io
import os
import re
import subprocess
import sys
import threading
import time

import numpy as np
import psutil
import pytest
from browser import Browser, find_chromium
from rerun.chunk import RrdReader
from swarm_helpers import launch, when_running
from test_replay import _blueprint_names, _panel_pixels, _wait_for

from gridswarm.app import live
from gridswarm.app.cli import main, parser
from gridswarm.app.dashboard import MIN_SPAN_PU, PALETTE, SHOWN_DIGITS, Dashboard, Layers
from gridswarm.app.launcher import free_port
from gridswarm.app.live import ViewerRole
from gridswarm.app.replay import read_rrd_scalars
from gridswarm.bridge import messages as M
from gridswarm.bridge.role import Item
from gridswarm.scenario import load_scenario

RUN, DGS, PERIODS, TS = "live", ("DG1", "DG2", "DG3", "DG4", "DG5", "DG6", "DG7"), 50, 0.01
STEP_AT = 20  # the period of a scenario event
F_B = 50.0  # [Hz] the default case's base frequency: the live view shows Hz
WALL0 = 1_700_000_000_000_000_000


@pytest.fixture(scope="module")
def default():
    return load_scenario("default")


def _meas(dg, k, f):
    return M.Meas(dg, k, k * TS, f, 1.0, 0.1, 0.02, 1.0, 0.0, 1.0, 1.0, 0.01, 0.01)


def _items(role: ViewerRole):
    """A short run of the default case's messages as the viewer's inbox gets them."""
    root = role.keys.root
    put = lambda tag, key, msg, k: Item(tag, f"{root}/{key}", M.encode(msg), 0.0, WALL0 + k * 10_000_000)
    yield Item("alive", "plant/plant", True, 0.0, WALL0)
    for k in range(PERIODS):
        for i, dg in enumerate(DGS):
            yield put("meas", f"plant/meas/{dg}", _meas(dg, k, 1.0 - 1e-4 * i * k), k)
            yield put("cmd", f"plant/cmd/{dg}", M.SetPoint(dg, k, k * TS, 1.0 + 1e-5 * k, 1.0), k)
            out = [M.Consensus(dg, k, k * TS, 1.0, 0.0, 0.0, 1.0)] if k % 2 == 0 else []
            yield put("out", f"agent/{dg}/out", M.AgentOut(dg, k, k * TS, out), k)
        yield put("clock", "plant/clock", M.Clock(k, k * TS, WALL0 / 1e9, 1.0, k // 10, 0, 1e-3), k)
        if k == STEP_AT:
            yield put(
                "other", "events/plant/plant", M.Event(k * TS, "plant/plant", "event breaker L1 {'closed': True}"), k
            )
        if k % 10 == 0:
            yield put("other", "plant/profile", M.Profile(k * TS, [1, 2, 3], [1.0, 0.99, 0.97]), k)
    state = lambda src, dst, n, cut=False: M.LinkState(src, dst, 0.01, 0.0, 0.0, cut, n, n - 1, 1)
    links = [state(f"DG{i}", f"DG{i + 1}", PERIODS) for i in range(1, 7)]
    yield put("other", "bridge/stats", M.LinkStats(0.3, links), PERIODS)
    yield put("other", "bridge/links", M.LinkTable(0.4, "DG1->DG2: cut", [state("DG1", "DG2", 40, True)]), PERIODS)


@pytest.mark.slow
def test_messages_become_the_replays_entities(default, tmp_path):
    """Each message through the viewer's handler lands on the replay's entity at its sim time, with
    the replay's blueprint; the scalar series carry every value shown, in Hz (rounded to 1 % of the
    least panel span); the scenario event is a sentence and a marker on the curves."""
    import rerun as rr

    rec = rr.RecordingStream("gridswarm", recording_id=RUN)
    rec.save(tmp_path / "live.rrd")
    role = ViewerRole(default, RUN, "tcp/127.0.0.1:1", rec=rec)
    role.live.start(WALL0)
    for item in _items(role):
        role.handle(item)
    role.live.flush()
    rec.flush()
    rec.disconnect()
    rrd = tmp_path / "live.rrd"

    shown = np.arange(0, PERIODS, round(live.EVERY_S / TS))  # the periods the live view shows
    t, v = read_rrd_scalars(rrd, "dg/DG3/frequency")
    np.testing.assert_allclose(t, shown * TS)
    quantum = MIN_SPAN_PU["f"] / SHOWN_DIGITS * F_B
    np.testing.assert_allclose(v, [F_B * (1.0 - 2e-4 * k) for k in shown], rtol=0, atol=quantum / 2)
    t, v = read_rrd_scalars(rrd, "dg/DG1/omega_star")
    np.testing.assert_allclose(v, [F_B * (1.0 + 1e-5 * k) for k in shown], rtol=0, atol=quantum / 2)
    (marker,) = [
        c.to_record_batch()
        for c in RrdReader(rrd).stream().filter(content="/markers/frequency", has_timeline="sim_time")
    ]
    assert marker["sim_time"].cast("int64").to_pylist() == [round(STEP_AT * TS * 1e9)]
    on_curves = [F_B * (1.0 - 1e-4 * i * STEP_AT) for i in range(len(DGS))]  # the values shown then
    np.testing.assert_allclose(marker["Scalars:scalars"][0].as_py(), on_curves, rtol=0, atol=quantum / 2)
    (events,) = [c.to_record_batch() for c in RrdReader(rrd).stream().filter(content="/events")]
    assert events["TextLog:text"].to_pylist() == [["plant: scenario event: breaker of L1 closed"]]
    _, v = read_rrd_scalars(rrd, "plant/deadline_misses")
    np.testing.assert_array_equal(v, shown // 10)
    t, v = read_rrd_scalars(rrd, "messages/sent_per_agent/DG2")
    assert len(t) >= PERIODS * TS / live.EVERY_S - 1
    np.testing.assert_array_equal(v, np.round(t / TS) // 2 + 1)  # cumulative: every AgentOut counts
    t, v = read_rrd_scalars(rrd, "links/delivered/DG1->DG2")
    assert list(t) == [0.3] and list(v) == [PERIODS - 1]
    entities = {c.entity_path for c in RrdReader(rrd).stream()}
    assert {
        "/comm/links",
        "/comm/nodes",
        "/comm/feeder/lines",
        "/feeder/profile/v",
        "/events",
        "/events/alive",
        "/legend/dgs",
        "/links/dropped/DG6-\\>DG7",  # the entity path escapes ">"
        "/plant/rtf",
        "/plant/late_max_ms",
    } <= entities
    assert not role.live.bad and not role.skipped
    assert role.counters()["lag_s"]["n"] == len(shown)  # from each Clock shown to its flush

    other = tmp_path / "replay-blueprint.rrd"
    rec = rr.RecordingStream("gridswarm")
    rec.save(other)
    rec.send_blueprint(Dashboard(list(DGS), default).blueprint(Layers.of(default)))
    rec.flush()
    rec.disconnect()
    assert _blueprint_names(rrd) == _blueprint_names(other)


def test_a_viewer_behind_thins_the_periodic_series_only(default, tmp_path):
    """While behind (a ring buffer was full), one periodic message in ``every`` per key is logged, the rest
    counted as skipped; the other messages all go through; once drained it logs every one again."""
    import rerun as rr

    rec = rr.RecordingStream("gridswarm", recording_id=RUN)
    rec.save(tmp_path / "behind.rrd")
    role = ViewerRole(default, RUN, "tcp/127.0.0.1:1", rec=rec, every_s=0.0)  # every period shown
    role.pace(behind=True)
    role.pace(behind=True)
    assert role.every == 4
    items = list(_items(role))
    for item in items:
        role.handle(item)
    periodic = [i.key for i in items if i.tag in ("meas", "cmd", "clock")]
    assert role.skipped == len(periodic) - len(set(periodic)) * (PERIODS // 4)  # PERIODS of each key
    role.live.flush()
    rec.flush()
    rec.disconnect()
    assert len(read_rrd_scalars(tmp_path / "behind.rrd", "dg/DG1/frequency")[0]) == PERIODS // 4
    assert read_rrd_scalars(tmp_path / "behind.rrd", "links/delivered/DG1->DG2")[1].size == 1
    role.pace(behind=False)
    role.pace(behind=False)
    assert role.every == 1


def test_undecodable_payloads_are_counted(default):
    import rerun as rr

    role = ViewerRole(default, RUN, "tcp/127.0.0.1:1", rec=rr.RecordingStream("gridswarm"))
    role.handle(Item("meas", f"gs/{RUN}/plant/meas/DG1", b'{"dg": 1}'))
    role.handle(Item("other", f"gs/{RUN}/plant/profile", b"not json"))
    assert role.live.bad == 2


def test_run_view_options(tmp_path, capsys):
    args = parser().parse_args(["run", "default", "--view"])
    assert args.view == "native" and args.web_port == 0 and args.view_hold is None
    args = parser().parse_args(["run", "default", "--view", "web", "--web-port", "8123", "--no-view-hold"])
    assert (args.view, args.web_port, args.view_hold) == ("web", 8123, False)
    assert main(["run", "default", "--reference", "--view", "web"]) == 2
    assert "--reference has none" in capsys.readouterr().err


def test_native_view_needs_a_display(monkeypatch):
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is for Linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(live.InputError, match="display"):
        live.ViewerServer("native")


# -- a real run ------------------------------------------------------------------------------------
def _viewer_pids() -> list[int]:
    me = psutil.Process()
    return [
        p.pid
        for p in me.children(recursive=True)
        if "view" in p.cmdline()[3:4] and "--connect" in p.cmdline()  # python -m gridswarm view ...
    ]


@pytest.mark.zenoh
@pytest.mark.slow
def test_the_run_goes_on_when_the_viewer_dies(tmp_path):
    """The viewer is not essential: killed at 1 s, the run completes and records its death."""
    killed = []

    def kill(*_):
        for pid in _viewer_pids():
            os.kill(pid, 9)
            killed.append(pid)

    t = threading.Thread(target=when_running, args=(1.0, kill), daemon=True)
    t.start()
    res = launch("default", out=tmp_path / "run", duration=2.0, view="web")
    t.join(10)
    assert killed and res["completed"], res["ended_by"]
    assert res["roles"]["viewer"]["exit_code"] == -9 and res["roles"]["viewer"]["died_at_s"] >= 1.0
    assert "viewer-server" in res["cpu_share"]


def _frequency_pixels(png: bytes) -> np.ndarray:
    from PIL import Image  # matplotlib's dependency

    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    region = _panel_pixels(image, "frequency")
    return np.stack([np.all(np.abs(region.astype(int) - c) <= 40, axis=-1) for c in PALETTE[:7]])


def _curve_drawn(px: np.ndarray) -> bool:
    """Some DG colour runs across a quarter of the panel's width: a curve (they lie on top of each
    other before the step, so one may hide the others). A count of pixels is not enough: the empty
    viewer that the browser shows before the first data has DG-coloured patches there (the blue of
    a selected recording)."""
    return bool((px.any(axis=1).mean(axis=1) >= 0.25).any())


def test_a_curve_is_told_from_a_coloured_patch():
    px = np.zeros((7, 200, 280), bool)
    px[5, 40:60, 10:60] = True  # a filled patch, as in the empty viewer
    assert not _curve_drawn(px)
    px[2, 100 + (np.arange(280) // 40), np.arange(280)] = True  # a thin line across the panel
    assert _curve_drawn(px)


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.extended  # failed 1 run in 3 on 2026-12-25 (cause not found): out of CI until it is
@pytest.mark.skipif(  # CI installs chromium and sets GS_REQUIRE_BROWSER: there it must run
    find_chromium() is None and not os.environ.get("GS_REQUIRE_BROWSER"),
    reason="no chromium binary (chromium, chromium-browser, google-chrome) on PATH",
)
def test_live_view_in_a_real_browser(tmp_path):
    """`gridswarm run --view web` while the run goes on, opened in headless Chromium: the
    frequency panel shows the DG curves, and a later screenshot differs there (the curves move; the
    software-rendered viewer's intake can lag the run by 40 s and more, so it is given the time).
    Lockstep, so that the browser's software rendering (SwiftShader) on a small
    machine slows the run but cannot fail it. 1200 s simulated outlast the 240 s of screenshots up to
    5x real time (at 3x a 120 s run once ended before the viewer, slowed by the browser, drew its
    second frame); the run is stopped after the second screenshot.
    Screenshots kept in tmp_path."""
    port = free_port()
    run = subprocess.Popen(
        [sys.executable, "-m", "gridswarm", "run", "default", "--duration", "1200", "--mode", "lockstep"]
        + ["--view", "web", "--web-port", str(port), "--no-view-hold", "--out", str(tmp_path / "run")],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    browser, shots = None, []
    try:
        url = next(m.group(1) for line in run.stderr if (m := re.search(r"live view .*: (http://\S+)", line)))
        assert f"127.0.0.1:{port}/" in url
        threading.Thread(target=run.stderr.read, daemon=True).start()  # keep the pipe drained
        _wait_for(url)
        browser = Browser(find_chromium(), tmp_path / "chromium")
        browser.open(url)
        t0 = time.monotonic()
        while run.poll() is None and time.monotonic() - t0 < 240:
            png = browser.screenshot()
            print(f"{time.monotonic() - t0:.0f} s: screenshot", flush=True)
            running = run.poll() is None  # the run went on until the screenshot was taken
            (tmp_path / "last.png").write_bytes(png)
            px = _frequency_pixels(png)
            if _curve_drawn(px):
                if shots and np.logical_xor(shots[0][2], px).sum() < 50:
                    time.sleep(3)  # not moved yet: the viewer is behind
                    continue
                shots.append((time.monotonic() - t0, running, px))
                (tmp_path / f"live-{len(shots)}.png").write_bytes(png)
                if len(shots) == 2:
                    break
                time.sleep(3)
            else:
                time.sleep(1)
    finally:
        if browser is not None:
            browser.close()
        if run.poll() is None:
            run.terminate()
        run.wait(60)
    print(f"\nlive view screenshots at {[round(s[0]) for s in shots]} s: {tmp_path}")
    assert shots, f"the frequency panel never showed the curves; see {tmp_path}"
    assert len(shots) == 2, f"the curves did not move in 240 s; see {tmp_path}"
    assert shots[1][1], "the run ended before the second screenshot"
    changed = np.logical_xor(shots[0][2], shots[1][2]).sum()
    assert changed >= 50, f"the curves did not move ({changed} pixels changed); see {tmp_path}"
