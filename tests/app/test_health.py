"""The health verdict on the physics (gridswarm/app/health.py): the watch fed synthetic
measurement series, one converter quantity at a time, then real runs that blow up or do not,
judged the same way by the in-process reference and over Zenoh, with the exit status of
`gridswarm run`."""

import json
import math
import subprocess
import sys

import msgspec
import numpy as np
import pytest

from gridswarm.app.health import HealthWatch, run_status
from gridswarm.app.launcher import Launcher, nonfinite_meas
from gridswarm.app.reference import reference_summary
from gridswarm.bridge import messages as M
from gridswarm.scenario import SCENARIO_DIR, HealthSettings, load_scenario

PERIOD = 0.01  # [s]


def series(seconds: float, **given) -> list[M.Meas]:
    """DG1's measurements every PERIOD for ``seconds``: each quantity (freq, v, p_f, q_f, e_star
    [pu], in_service, pcc_closed) a constant or a function of the time array t [s]."""
    t = np.arange(round(seconds / PERIOD)) * PERIOD
    cols = dict(freq=1.0, v=1.0, p_f=0.5, q_f=0.1, e_star=1.0, in_service=True, pcc_closed=True)
    cols.update({k: f(t) if callable(f) else f for k, f in given.items()})
    cols = {k: np.broadcast_to(x, t.shape).tolist() for k, x in cols.items()}
    fixed = dict(v_pcc=1.0, theta_pcc=0.0, w_star=1.0, m_p=1e-3, n_q=1e-3)
    return [
        M.Meas(dg="DG1", seq=k, t=tk, **fixed, **{q: x[k] for q, x in cols.items()}) for k, tk in enumerate(t.tolist())
    ]


def judge(ms, refused=0, **settings) -> dict:
    w = HealthWatch(HealthSettings(**settings), ("DG1",), 50.0)
    for m in ms:
        w.see(m)
    return w.verdict(refused)


def between(t, t0, t1, inside, outside):
    return np.where((t >= t0) & (t < t1), outside, inside)


def test_a_steady_converter_is_ok_and_its_extremes_are_reported():
    h = judge(series(3.0, freq=lambda t: 1.0 + 0.01 * np.sin(t)))
    assert (h["verdict"], h["reasons"], h["violations"]) == ("ok", [], [])
    c = h["converters"]["DG1"]
    assert c["judged_s"] == pytest.approx(2.99) and c["s_max_pu"] == pytest.approx(math.hypot(0.5, 0.1))
    assert c["freq_pu"] == pytest.approx([1.0, 1.01])


def test_a_transient_that_comes_back_is_no_verdict():
    """0.5 s beyond the frequency limits, 0.9 s below the operating band: both back in time."""
    dip = series(5.0, freq=lambda t: between(t, 1.0, 1.5, 1.0, 0.85) + between(t, 3.0, 3.9, 0.0, -0.03))
    assert judge(dip)["verdict"] == "ok"


def test_out_of_the_operating_band_for_the_dwell_is_degraded_with_the_reason():
    h = judge(series(4.0, freq=lambda t: between(t, 1.0, 2.5, 1.0, 0.97)))
    assert h["verdict"] == "degraded"
    (v,) = h["violations"]
    assert (v["dg"], v["quantity"], v["band"], v["from_s"], v["extreme"]) == ("DG1", "freq", [0.98, 1.02], 1.0, 0.97)
    assert v["out_s"] == pytest.approx(1.5)
    (why,) = h["reasons"]
    assert why.startswith("DG1: frequency outside 0.98-1.02 pu for 1.50 s net from t = 1.000 s"), why
    assert "reached 0.97 pu, 48.5 Hz" in why


def test_beyond_the_limits_is_unstable_and_only_the_worse_level_is_given():
    h = judge(series(3.0, v=lambda t: between(t, 1.0, 2.2, 1.0, 1.6)))
    assert h["verdict"] == "unstable"
    (v,) = h["violations"]
    assert (v["quantity"], v["level"], v["band"]) == ("v", "unstable", [0.5, 1.5])
    assert h["reasons"][0].startswith("DG1: voltage outside 0.5-1.5 pu for 1.20 s net from t = 1.000 s")


def test_the_net_time_catches_an_oscillation_that_spends_more_time_out_than_in():
    """A 10 Hz square wave of omega: 60 % of each cycle outside the band nets 0.02 s a cycle, 50 %
    nets nothing."""
    for share, verdict in ((0.6, "degraded"), (0.5, "ok")):
        h = judge(series(8.0, freq=lambda t, s=share: np.where((t * 10 + 1e-9) % 1 < s, 0.95, 1.0)))
        assert h["verdict"] == verdict, (share, h["reasons"])


def test_power_against_each_converters_rating():
    w = HealthWatch(HealthSettings(s_rated_pu=(1.0, 0.5)), ("DG1", "DG2"), 50.0)
    for m in series(2.0, p_f=0.8, q_f=0.3):
        w.see(m)
        w.see(msgspec.structs.replace(m, dg="DG2", p_f=0.6, q_f=0.0))
    h = w.verdict(0)
    assert h["verdict"] == "degraded" and [v["dg"] for v in h["violations"]] == ["DG2"]
    assert h["reasons"][0].startswith("DG2: |S| above 0.5 pu for 1.99 s net from t = 0.000 s (reached 0.6 pu)")
    blown = judge(series(2.0, p_f=lambda t: between(t, 0.5, 2.0, 0.5, -3.5)), s_rated_pu=1.0)
    assert blown["verdict"] == "unstable" and "|S| above 3 pu" in blown["reasons"][0]


def test_a_non_finite_measurement_is_unstable():
    h = judge(series(1.0, q_f=lambda t: np.where(t >= 0.3, np.nan, 0.1)))
    assert h["verdict"] == "unstable" and h["reasons"] == ["DG1: non-finite measurement at t = 0.300 s"]


def test_a_converter_out_of_service_disconnected_or_ramping_up_is_not_judged():
    dead = dict(freq=0.5, v=0.0, p_f=0.0, q_f=0.0)
    assert judge(series(3.0, in_service=False, **dead))["verdict"] == "ok"
    assert judge(series(3.0, pcc_closed=False, **dead))["verdict"] == "ok"
    ramp = series(
        8.0,
        freq=lambda t: np.where(t < 5, 0.9, 1.0),
        v=lambda t: np.minimum(t / 5, 1.0),
        e_star=lambda t: np.minimum(t / 5, 1.0),
    )
    assert judge(ramp)["verdict"] == "ok"  # a black-start leader's ramp of E* from 0 (Section 6.1.1)
    low = judge(series(3.0, v=0.85))  # asked for E* = 1 pu, never inside the band: judged
    assert low["verdict"] == "degraded" and low["reasons"][0].startswith("DG1: voltage outside 0.9-1.1 pu")


def test_a_flood_of_refused_set_points_is_degraded():
    ms = series(2.0)  # 200 set points due
    assert judge(ms, refused=2)["verdict"] == "ok"
    h = judge(ms, refused=3)
    assert h["verdict"] == "degraded" and h["reasons"] == ["3 set points refused (1.5 % of those due)"]
    w = HealthWatch(HealthSettings(), ("DG1", "DG2"), 50.0)
    for m in ms:
        w.see(m)
        w.see(msgspec.structs.replace(m, dg="DG2"))
    h = w.verdict(8, {"DG1": 0, "DG2": 8})
    assert h["reasons"] == ["8 set points refused (2.0 % of those due; DG2 8)"]
    assert judge(ms, refused=3, refused_max=0.02)["verdict"] == "ok"


def test_the_status_of_a_run():
    assert run_status(True, False, "ok") == "ok" and run_status(True, False, "unstable") == "unstable"
    assert run_status(False, False, "ok") == "error" and run_status(False, True, "unstable") == "interrupted"


def test_a_non_finite_measurement_on_the_wire_reaches_the_launchers_watch():
    """JSON has no NaN: msgspec sends null, which fails to decode as a Meas."""
    m = series(0.02)[0]
    raw = M.encode(msgspec.structs.replace(m, freq=math.nan))
    with pytest.raises(M.BadMessage):
        M.decode(M.Meas, raw)
    got = nonfinite_meas(raw)
    assert math.isnan(got.freq) and msgspec.structs.replace(got, freq=1.0) == m
    assert nonfinite_meas(b'{"dg": null}') is None and nonfinite_meas(b"[1, 2]") is None
    assert nonfinite_meas(M.encode(m)) is None  # a good one is the decoder's


# --- real runs. The issue's case: ch4_two_dg_sync with m_D = 0 closes at t = 15.9 s and blows up;
# |S| of DG1 leaves 3 x its rating at 16.6 s, so 18 s shows a second of it.

MD0 = f'extends = "{SCENARIO_DIR / "ch4_two_dg_sync.toml"}"\n[gfr]\nm_d = {{m_d}}\n'
# The same close, sooner and cheaper: the islanded pair at the grid's 50 Hz, the grid 1.1 deg
# ahead, the sync PI on at 0.1 s, a 10 ms control period (the 30 ms link is 3 of them); it closes
# at 1.14 s, and with m_D = 0 |S| of DG1 leaves 3 x its rating at 1.99 s.
QUICK = MD0 + "omega_star = 1.0\n[grid]\ntheta = 0.02\n[sync]\nt_start = 0.1\n[plant]\nperiod_s = 0.01\n"


def gridswarm_run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gridswarm", "run", *map(str, args)], capture_output=True, text=True)


@pytest.mark.slow
def test_the_issues_blow_up_is_unstable_with_exit_status_4(tmp_path):
    path = tmp_path / "md0.toml"
    path.write_text(MD0.format(m_d=0.0))
    r = gridswarm_run(path, "--reference", "--duration", 18, "--out", tmp_path / "run")
    assert r.returncode == 4, r.stderr
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["completed"] and s["status"] == "unstable" and s["health"]["verdict"] == "unstable"
    reasons = s["health"]["reasons"]
    assert any(w.startswith("DG1: |S| above 4.5 pu") for w in reasons), reasons
    assert any(w.startswith("DG1: frequency outside") for w in reasons), reasons
    assert "status unstable" in r.stdout and "  health: unstable" in r.stdout and reasons[0] in r.stdout
    assert r.stderr.splitlines()[-1].startswith("gridswarm run: unstable: DG1: ")  # after the progress lines


@pytest.mark.slow
def test_the_same_close_with_the_derivative_droop_is_ok(tmp_path):
    path = tmp_path / "quick.toml"
    path.write_text(QUICK.format(m_d=5.33e-5))
    s = reference_summary(load_scenario(path), duration=3.1)
    assert s["sync"]["t_close_s"] == pytest.approx(1.14, abs=0.01)
    assert (s["status"], s["health"]["reasons"]) == ("ok", [])


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ch3_case1", "ch3_case1_separated", "ch3_case2", "ch4_four_dg", "ieee69"])
def test_the_short_shipped_studies_are_ok(name):
    """Among them the two whose plant refused set points the secondary needs (Table 3.4's omega*
    at 1.2 pu, Table 3.5's E* up to 1.255 pu) until their [plant] ranges were widened."""
    s = reference_summary(load_scenario(name))
    assert (s["status"], s["health"]["reasons"], s["refused_setpoints"]) == ("ok", [], 0)


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_shipped_study_over_zenoh_is_ok_with_exit_status_0(tmp_path):
    r = gridswarm_run("ch4_two_dg", "--out", tmp_path / "run", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["mode"] == "lockstep" and s["completed"] and (s["status"], s["health"]["reasons"]) == ("ok", [])
    assert set(s["health"]["converters"]) == {"DG1", "DG2"}
    assert all(c["judged_s"] > 1.9 for c in s["health"]["converters"].values())


@pytest.mark.zenoh
@pytest.mark.slow
def test_over_zenoh_the_blow_up_gets_the_references_verdict(tmp_path):
    path = tmp_path / "quick.toml"
    path.write_text(QUICK.format(m_d=0.0))
    sc = load_scenario(path)
    res = Launcher(sc, out=tmp_path / "run", progress=False, duration=3.1).run()
    ref = reference_summary(sc, duration=3.1)
    assert res["status"] == "unstable" and res["health"] == ref["health"]
    assert any(w.startswith("DG1: |S| above 4.5 pu") for w in res["health"]["reasons"])
