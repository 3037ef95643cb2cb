"""``gridswarm sweep`` (gridswarm/app/sweep.py): the grid, runs on a real Dask cluster (a local one,
and ``dask scheduler`` / ``dask worker`` processes on loopback), a failed run failing alone,
``--resume``, and a swept run equal to the single run number for number."""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

import gridswarm as gs
from gridswarm.app import sweep as sw
from gridswarm.app.cli import main
from gridswarm.app.launcher import free_port
from gridswarm.app.replay import _read, _scenario
from gridswarm.errors import InputError
from gridswarm.scenario import ScenarioError

NUMBERS = ("freq_error_pu", "p_sharing_error_pu", "q_sharing_error_pu", "v_spread_pu", "final", "refused_setpoints")
RUN_KEYS = {"id", "params", "status", "error", "worker", "wall_s", "summary", "out"}  # of --json's runs
# the values of a summary that measure the wall clock (how fast the machine went), not the run
WALL = ("cpu_share.", "lag.meas_age_at_agent_s.", "lag.setpoint_age_at_plant_s.", "late_max_s")
WHERE = {"run", "files"}  # the run's name and the paths it wrote


def run_numbers(summary: dict) -> dict:
    """Every value of a run's summary (nested ones by dotted name) but the wall clock's and where it ran."""
    vals = sw._values(summary).items()
    return {k: v for k, v in vals if not (k.startswith(WALL) or k.endswith("wall_s") or k in WHERE)}


@pytest.mark.parametrize(
    "text, values",
    [
        ("0.01,0.02,0.05", [0.01, 0.02, 0.05]),
        ('"ring","chain"', ["ring", "chain"]),
        ("ring,chain", ["ring", "chain"]),
        ("[1, 2],[3, 4]", [[1, 2], [3, 4]]),
        ("0.05:0.08:0.01", [0.05, 0.06, 0.07, 0.08]),  # the stop included, no 0.060000000000000005
        ("0:4:2,7", [0, 2, 4, 7]),
        ('"a,b",c', ["a,b", "c"]),
    ],
)
def test_values_of_a_swept_key(text, values):
    assert sw.parse_values(text) == values


def test_the_grid():
    sc = gs.load_scenario("ch4_two_dg")
    sets = {"links.delay_s": [0.01, 0.02], "secondary.c_f": [1.0, 2.0, 1.0]}
    pts = sw.grid(sc, sets, 2, "reference", None)
    assert [p.params for p in pts[:3]] == [
        {"links.delay_s": 0.01, "secondary.c_f": 1.0, "seed": 0},
        {"links.delay_s": 0.01, "secondary.c_f": 1.0, "seed": 1},
        {"links.delay_s": 0.01, "secondary.c_f": 2.0, "seed": 0},
    ]
    assert len(pts) == 2 * 2 * 2 == len({p.id for p in pts})  # the repeated c_f = 1.0 runs once
    assert [p.id for p in sw.grid(sc, sets, 2, "reference", None)] == [p.id for p in pts]  # the same runs, the same ids
    assert not {p.id for p in pts} & {p.id for p in sw.grid(sc, sets, 2, "lockstep", None)}
    assert not {p.id for p in pts} & {p.id for p in sw.grid(sc, sets, 2, "reference", 1.0)}


def test_the_results_table(tmp_path):
    """One row per run: its parameters, then the summary's values by dotted name, a list as JSON
    text, a column of mixed types as JSON text (Parquet takes one type per column)."""
    rows = [
        dict(
            id="a",
            status="done",
            error=None,
            worker="tcp://w1",
            wall_s=1.0,
            out="a",
            params={"x": 0.1, "seed": 0},
            summary={
                "freq_error_pu": 1e-3,
                "ended_by": "completed",
                "blackstart": {"orphans": ["DG2", "DG3"]},
                "sync": {"sync_time_s": None},
                "odd": 1,
                "links": [{"src": "DG1"}],
            },
        ),
        dict(
            id="b",
            status="failed",
            error="boom",
            worker=None,
            wall_s=None,
            out="b",
            params={"x": 0.2, "seed": 0},
            summary={},
        ),
        dict(
            id="c",
            status="done",
            error=None,
            worker="tcp://w2",
            wall_s=2.0,
            out="c",
            params={"x": 0.3, "seed": 0},
            summary={
                "freq_error_pu": 2e-3,
                "ended_by": "completed",
                "blackstart": {"orphans": []},
                "sync": {"sync_time_s": 12.9},
                "odd": "one",
            },
        ),
    ]
    df = sw.SweepResult("tcp://s", tmp_path, rows).table()
    assert list(df.columns) == [
        "id",
        "status",
        "error",
        "worker",
        "wall_s",
        "out",
        "x",
        "seed",
        "freq_error_pu",
        "ended_by",
        "blackstart.orphans",
        "sync.sync_time_s",
        "odd",
    ]
    assert list(df["blackstart.orphans"][[0, 2]]) == ['["DG2", "DG3"]', "[]"] and df["sync.sync_time_s"][2] == 12.9
    assert list(df["odd"][[0, 2]]) == ["1", '"one"']
    df.to_parquet(tmp_path / "t.parquet")
    back = pd.read_parquet(tmp_path / "t.parquet")
    assert list(back["freq_error_pu"][[0, 2]]) == [1e-3, 2e-3] and list(back["odd"][[0, 2]]) == ["1", '"one"']


@pytest.mark.slow
def test_the_plot(tmp_path):
    """--plot METRIC: a PNG of METRIC against the first swept key (numbers or names), a failed run
    left out; a METRIC that is no number of the summaries is one line listing some that are."""

    def row(i, x, ok=True):
        summary = {"freq_error_pu": 1e-3 * (i + 1), "ended_by": "completed"} if ok else {}
        params = {"x": x, "g": "ring", "seed": i % 2}
        return dict(
            id=str(i),
            status="done" if ok else "failed",
            error=None,
            worker=None,
            wall_s=1.0,
            out=str(i),
            params=params,
            summary=summary,
        )

    numeric = sw.SweepResult(None, tmp_path, [row(0, 0.1), row(1, 0.1), row(2, 0.2), row(3, 0.3, ok=False)])
    png = sw.plot(numeric, "freq_error_pu")
    assert png == tmp_path / "freq_error_pu.png" and png.read_bytes()[:4] == b"\x89PNG"
    names = sw.SweepResult(None, tmp_path, [row(0, "literal"), row(1, "hardened")])
    assert sw.plot(names, "freq_error_pu", tmp_path / "names.png").stat().st_size > 1000
    with pytest.raises(InputError, match=r"^--plot ended_by: not a number of the summaries \(e.g. freq_error_pu"):
        sw.plot(numeric, "ended_by")


def test_a_sweep_none_of_whose_values_loads_runs_nothing(tmp_path):
    with pytest.raises(ScenarioError, match=r"^--set links.delay_s=-1: \[links\]"):
        gs.sweep("ch4_two_dg", {"links.delay_s": [-1, -2]}, mode="reference", out=tmp_path / "s")
    assert not (tmp_path / "s").exists()
    with pytest.raises(ScenarioError, match="want SECTION.KEY=VALUE"):
        gs.sweep("ch4_two_dg", {"links..delay_s": [0.01]}, mode="reference", out=tmp_path / "s")
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "runs.jsonl").write_text("")
    with pytest.raises(InputError, match="holds a sweep; --resume"):
        gs.sweep("ch4_two_dg", {"links.delay_s": [0.01]}, mode="reference", out=tmp_path / "t")


@pytest.mark.slow
def test_a_failed_run_does_not_stop_the_sweep(tmp_path, capsys):
    """run.step = -1 fails on the client (the loader), 0.004 on the worker (the plant refuses a
    control period that is no multiple of the step); 5e-5 runs, equal to the single run. --resume
    skips the finished run and tries the failed one again."""
    out = tmp_path / "sweep"
    argv = ["sweep", "ch4_two_dg", "--set", "run.step=5e-5,-1,0.004", "--reference", "--duration", "0.05"]
    argv += ["--workers", "1", "--out", str(out), "--json"]
    assert main(argv) == 1
    printed = json.loads(capsys.readouterr().out)
    assert printed.keys() == {"engine", "scheduler", "runs"} and printed["engine"] == "dask"
    assert printed["scheduler"].startswith("tcp://127.0.0.1:")  # the local cluster's
    runs = printed["runs"]
    assert all(r.keys() == RUN_KEYS for r in runs) and len({r["id"] for r in runs}) == 3
    assert [(r["params"]["run.step"], r["status"]) for r in runs] == [(5e-5, "done"), (-1, "failed"), (0.004, "failed")]
    assert runs[1]["error"].startswith("--set run.step=-1: [run]") and runs[1]["worker"] is None
    assert "multiple of the integration step" in runs[2]["error"] and runs[2]["worker"].startswith("tcp://")
    assert main(["run", "ch4_two_dg", "--reference", "--set", "run.step=5e-5", "--duration", "0.05", "--json"]) == 0
    single = json.loads(capsys.readouterr().out)
    assert run_numbers(runs[0]["summary"]) == run_numbers(single) and len(run_numbers(single)) > 20
    assert json.loads((Path(runs[0]["out"]) / "summary.json").read_text()) == runs[0]["summary"]
    table = pd.read_parquet(out / "results.parquet")
    assert list(table["status"]) == ["done", "failed", "failed"] and list(table["run.step"]) == [5e-5, -1, 0.004]
    assert table["freq_error_pu"][0] == single["freq_error_pu"]
    done = Path(runs[0]["out"]) / "summary.json"
    stamp = done.stat().st_mtime_ns
    argv[3] = "run.step=5e-5,-1"
    assert main([*argv, "--resume"]) == 1
    again = json.loads(capsys.readouterr().out)
    assert [r["status"] for r in again["runs"]] == ["done", "failed"] and done.stat().st_mtime_ns == stamp
    assert again["scheduler"] is None  # nothing went to a cluster
    assert len((out / "runs.jsonl").read_text().splitlines()) == 3 + 1


@pytest.fixture
def dask_cluster(tmp_path):
    """A real ``dask scheduler`` on a free loopback port and two ``dask worker tcp://127.0.0.1:PORT``
    processes (one thread each); stopped (and waited for) afterwards."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    common = ["--no-dashboard", "--host", "127.0.0.1"]
    dask = [sys.executable, "-m", "dask"]
    procs = [subprocess.Popen([*dask, "scheduler", "--port", str(port), *common], stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), 0.2).close()
                break
            except OSError:
                assert time.monotonic() < deadline and procs[0].poll() is None, "the dask scheduler did not come up"
                time.sleep(0.1)
        for i in range(2):
            cmd = [*dask, "worker", address, "--nthreads", "1", *common, "--local-directory", str(tmp_path / f"w{i}")]
            procs.append(subprocess.Popen(cmd, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
            workers = set(client.scheduler_info()["workers"])
        yield address, workers
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.mark.slow
@pytest.mark.zenoh
def test_a_sweep_on_a_dask_scheduler(tmp_path, dask_cluster):
    """Two lockstep swarm runs through --scheduler, one on each worker, at the same time on one host
    (own run ids, own router ports). Each equals the single run with its --set number for number
    (the reference's numbers and measurements; for one, every number of `gridswarm run --set` in
    lockstep); its MCAP carries its scenario, and replays after the user's file is gone."""
    address, workers = dask_cluster
    mine = tmp_path / "mine.toml"
    mine.write_text('extends = "ch4_two_dg"\n[links]\njitter_s = 0.002\n')
    delays = (0.01, 0.03)
    singles = {d: gs.run(gs.load_scenario(mine, {"links.delay_s": d}), mode="reference", duration=0.2) for d in delays}
    cmd = [sys.executable, "-m", "gridswarm", "run", str(mine), "--set", "links.delay_s=0.03", "--mode", "lockstep"]
    cmd += ["--duration", "0.2", "--out", str(tmp_path / "single"), "--json"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=os.environ)
    assert done.returncode == 0, done.stderr
    single_run = gs.RunResult(singles[0.03].scenario, json.loads(done.stdout), mcap=tmp_path / "single" / "run.mcap")
    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "gridswarm", "sweep", str(mine), "--set", "links.delay_s=0.01,0.03"]
    cmd += ["--mode", "lockstep", "--duration", "0.2", "--scheduler", address, "--out", str(out), "--json"]
    t0 = time.monotonic()
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=os.environ)
    took = time.monotonic() - t0
    assert done.returncode == 0, done.stderr
    res = json.loads(done.stdout)
    assert res.keys() == {"engine", "scheduler", "runs"} and res["engine"] == "dask" and res["scheduler"] == address
    runs = res["runs"]
    assert all(r.keys() == RUN_KEYS and r["error"] is None for r in runs)
    assert [r["status"] for r in runs] == ["done", "done"] and {r["worker"] for r in runs} == workers
    assert took < sum(r["wall_s"] for r in runs)  # side by side, not one after the other
    assert len({r["summary"]["run"] for r in runs}) == 2
    mine.unlink()
    for r in runs:
        d, folder = r["params"]["links.delay_s"], Path(r["out"])
        single = singles[d]
        assert {k: r["summary"][k] for k in NUMBERS} == {k: single.summary[k] for k in NUMBERS}
        swept = gs.RunResult(single.scenario, r["summary"], folder, folder / "run.mcap")
        pd.testing.assert_frame_equal(swept.measurements(), single.measurements())
        if d == 0.03:  # and the same `gridswarm run --set` in lockstep, number for number
            assert run_numbers(r["summary"]) == run_numbers(single_run.summary)
            pd.testing.assert_frame_equal(swept.measurements(), single_run.measurements())
        (folder / "scenario.toml").unlink()
        recorded = _scenario(_read(folder / "run.mcap"), folder / "run.mcap")
        assert recorded.swarm.links.default.delay_s == d and recorded.swarm.links.default.jitter_s == 0.002
    table = pd.read_parquet(out / "results.parquet")
    assert list(table["links.delay_s"]) == list(delays) and set(table["worker"]) == workers
