"""What a user sees of ``gridswarm run`` with stdout and stderr piped (a log, CI): plain progress
lines on stderr, the study's own summary on stdout with Hz and kW beside pu, the run folder and
summary.json of a swarm run for ``--reference`` too, and in summary.json no null where the study
produced the value."""

import json
import os
import re
import subprocess
import sys

import pytest
from swarm_helpers import FAST

PLAIN = re.compile(r"^(?P<what>.+): (?P<n>[\d.]+)/(?P<total>[\d.]+) (?P<unit>.+?) \(\d+ %\), \d\d:\d\d elapsed, ETA ")


def cli(tmp_path, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``gridswarm ARGS`` in ``tmp_path`` (its runs/ there), both streams piped, a plain progress
    line every 0.2 s."""
    env = dict(os.environ, GRIDSWARM_PROGRESS_S="0.2")
    cmd = [sys.executable, "-m", "gridswarm", *args]
    return subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=timeout)


def progress_lines(stderr: str, what: str) -> list[re.Match]:
    return [m for m in map(PLAIN.match, stderr.splitlines()) if m and m["what"] == what]


def nulls(x, path=""):
    """The paths of the None values in a summary."""
    if x is None:
        yield path
    elif isinstance(x, dict):
        for k, v in x.items():
            yield from nulls(v, f"{path}.{k}")
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from nulls(v, f"{path}[{i}]")


def only_run_folder(tmp_path) -> dict:
    (folder,) = (tmp_path / "runs").iterdir()
    assert sorted(p.name for p in folder.iterdir()) == ["scenario.toml", "summary.json"]
    res = json.loads((folder / "summary.json").read_text())
    rel = folder.relative_to(tmp_path)  # as a swarm run's: the folder as given, runs/<run> by default
    assert res["run"] == folder.name and res["files"] == [str(rel / "summary.json"), str(rel / "scenario.toml")]
    return res


@pytest.mark.slow
def test_a_reference_sync_run_prints_its_progress_and_the_resynchronisation(tmp_path):
    p = cli(tmp_path, "run", "ch4_two_dg_sync", "--reference", "--duration", "17")
    assert p.returncode == 0, p.stderr
    lines = progress_lines(p.stderr, "reference ch4_two_dg_sync")
    assert lines and all(m["total"] == "17.00" and m["unit"] == "sim s" for m in lines), p.stderr
    assert [float(m["n"]) for m in lines] == sorted(float(m["n"]) for m in lines)
    assert p.stderr.splitlines()[-1].startswith("reference ch4_two_dg_sync: done, ")
    assert "Traceback" not in p.stderr and "warning" not in p.stderr
    out = p.stdout
    assert "the grid breaker closed at 15.95 s" in out
    assert re.search(r"sync time \(\|theta_diff\| < 2 deg\) +12\.91 s", out)
    assert re.search(r"peak P while synchronising +0\.89 kW \(0\.089 pu\)", out)
    assert re.search(r"close requests refused +0", out)
    assert "sharing" not in out  # the droop shares are the islanded secondary's study, not this one's
    assert re.search(r"^  link +sent +delivered +dropped$", out, re.M)
    res = only_run_folder(tmp_path)
    assert list(nulls(res["sync"])) == []  # the breaker closed: every number of the study is there


@pytest.mark.slow
def test_a_black_start_prints_its_stages_and_fills_every_stage(tmp_path):
    (tmp_path / "bs.toml").write_text(FAST.format(step1=6.0))
    p = cli(tmp_path, "run", "bs.toml", "--reference")
    assert p.returncode == 0, p.stderr
    assert progress_lines(p.stderr, "reference bs")
    out = p.stdout
    assert re.search(r"connection order +DG1 DG2 DG3", out)
    head = next(ln for ln in out.splitlines() if ln.strip().startswith("t [s]"))
    columns = "t [s]|stage|buses energised|load [kW]|sync [s]|f max [Hz]|close P [kW]|P served [kW]|f error [Hz]"
    assert re.split(r"  +", head.strip()) == columns.split("|") + ["P spread [%]"]
    assert re.search(r"^ +5\.54 +DG2 connected +3\.15 +51\.\d+ +\d+\.\d +20\d\d\.\d ", out, re.M)
    b = only_run_folder(tmp_path)["blackstart"]
    for s in b["stages"]:
        assert s["p_served_kw"] >= 0 and s["q_served_kvar"] is not None
        connected = s["end"]["connected"]
        allowed = set()
        if not connected:  # nothing serves yet: no frequency to judge
            allowed |= {".end.freq_error_hz"}
        if len(connected) < 2:  # one DG shares with nobody
            allowed |= {".end.p_spread_pct", ".end.q_spread_pct"}
        assert set(nulls(s)) <= allowed, s
        if s["action"].endswith(" connected"):
            assert {"sync_time_s", "max_freq_hz", "close_peak_p_kw"} <= set(s), s
    assert b["stages"][0]["p_served_kw"] == 0.0 and b["stages"][-1]["p_served_kw"] > 2000
    assert set(nulls({k: v for k, v in b.items() if k != "stages"})) == {".t_complete_s"}  # the plan is not done


@pytest.mark.slow
def test_a_dispatch_run_prints_its_cost_against_the_optimum(tmp_path):
    p = cli(tmp_path, "run", "ed_69bus", "--reference", "--duration", "11", "--set", "dispatch.period_s=5")
    assert p.returncode == 0, p.stderr
    out = p.stdout
    assert re.search(r"economic dispatch +3 dispatch runs; the last still running when the run ended", out)
    assert re.search(r"cost at the end +\d+\.\d\d \$/h against the optimum \d+\.\d\d \$/h \([+-]\d\.\d{3} %\)", out)
    assert re.search(r"worst just before a change +frequency error [\d.e-]+ Hz \([\d.e-]+ pu\) at 5\.00 s", out)
    assert re.search(r"^ +0 +0\.00 +3\.\d\d +balanced +[+-]\d\.\d\de-\d\d +\d\.\d\de-\d\d +[+-]\d\.\d{3}$", out, re.M)
    d = only_run_folder(tmp_path)["dispatch"]
    running = {"demand_mw", "e_bal_mw", "t_done_s", "checked_at_s", "freq_error_at_check_pu", "cost_per_h"}
    running |= {"optimal_cost_per_h", "cost_gap", "freq_error_before_next_pu"}
    # only the run still going at the end lacks its balance and its check (and so the top level's)
    assert set(nulls(d)) == {".demand_mw", ".e_bal_mw"} | {f".rounds[2].{k}" for k in running}


@pytest.mark.slow
def test_the_steady_state_is_in_hz_and_kw_beside_pu(tmp_path):
    p = cli(tmp_path, "run", "default", "--reference", "--duration", "0.5")
    assert p.returncode == 0, p.stderr
    assert re.search(r"frequency error at the end +[\d.e-]+ Hz \([\d.e-]+ pu\)", p.stdout)
    assert re.search(r"P sharing error +[\d.e+-]+ kW off the droop share \(m_P P spread [\d.e-]+ pu\)", p.stdout)
    assert re.search(r"Q sharing error +[\d.e+-]+ kvar off the droop share", p.stdout)
    res = only_run_folder(tmp_path)
    assert res["freq_error_hz"] == pytest.approx(res["freq_error_pu"] * 50.0)
    assert res["p_sharing_error_kw"] > 0 and res["q_sharing_error_kvar"] > 0


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_swarm_run_piped_prints_plain_progress_with_the_link_rate(tmp_path):
    """The default case's 6 links carry one message each per 10 ms period: 600 per simulated
    second, whatever the wall rate, from the bridge's counters' own sim-time stamps."""
    p = cli(tmp_path, "run", "default", "--duration", "4", timeout=240)
    assert p.returncode == 0, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("run default: ") and "elapsed, ETA" in ln]
    assert lines and all(PLAIN.match(ln)["total"] == "4.00" for ln in lines), p.stderr
    rates = [int(m) for ln in lines for m in re.findall(r"links (\d+) msg/sim s", ln)]
    assert rates and all(500 <= r <= 700 for r in rates), lines
    assert all(re.search(r", RTF \d+\.\d\d, links (\d+|-) msg/sim s, misses \d+$", ln) for ln in lines), lines
    assert p.stderr.splitlines()[-1].startswith("run default: done, ")
    assert "P sharing error" in p.stdout and "wrote " in p.stdout


@pytest.mark.parametrize("name", ["default", "ch4_two_dg_sync", "ed_69bus", "blackstart_ieee69"])
def test_a_run_cut_short_before_any_measurement_still_prints_its_study(name):
    from gridswarm.app.run_text import format_run
    from gridswarm.app.summary import Observed, summary
    from gridswarm.scenario import load_scenario

    sc = load_scenario(name)
    res = dict(summary(sc, Observed(), "lockstep", 0, 1.0, []), ended_by="interrupted by SIGINT", status="interrupted")
    text = format_run(res, sc)
    assert "no measurement came from the plant" in text or "NOT completed" in text
    assert "{" not in text and "None" not in text
