"""`gridswarm links` as an operator types it: only a live run is picked (its launcher alive and its
router answering), a call answers within a second or two, and the reply's sim time is the period
start at which the recorded change took effect."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from gridswarm.app import links
from gridswarm.app.launcher import free_port
from gridswarm.app.runstate import find_run, state_dir
from gridswarm.bridge.recorder import read_messages
from gridswarm.errors import GridswarmError, InputError
from gridswarm.scenario import SCENARIO_DIR

PERIOD = 0.01  # [s] the default case's control period
CALL_S = 2.5  # [wall s] bound on one call, generous for a busy machine (idle: ~0.3 s)


def state_file(run: str, endpoint: str, started: float = 0.0):
    """A state file of a run whose launcher is alive (this test's process)."""
    path = state_dir() / f"{run}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    info = dict(run=run, endpoint=endpoint, agents=["DG1", "DG2"], pid=os.getpid(), started=started)
    path.write_text(json.dumps(info))
    return path


def test_a_run_whose_router_is_gone_is_skipped_or_refused(capsys):
    """Without --run the one run whose router answers is picked; named, a silent one is refused
    in one line (status 2); two that answer need --run; only silent ones: none is in progress."""
    with socket.socket() as up, socket.socket() as other:
        for s in (up, other):
            s.bind(("127.0.0.1", 0))
            s.listen()
        ghost = state_file("ghost", f"tcp/127.0.0.1:{free_port()}", 2.0)  # the newest, and silent
        files = [ghost, state_file("up", f"tcp/127.0.0.1:{up.getsockname()[1]}", 1.0)]
        try:
            assert find_run(None)["run"] == "up"
            assert links.main(["show", "--run", "ghost"]) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0].startswith("gridswarm links: error: run 'ghost': no router answers")
            files.append(state_file("other", f"tcp/127.0.0.1:{other.getsockname()[1]}"))
            with pytest.raises(InputError, match="2 runs in progress: choose one with --run"):
                find_run(None)
            for f in files[1:]:
                f.unlink()
            with pytest.raises(InputError, match="no run in progress: ghost has no router answering"):
                find_run(None)
        finally:
            for f in files:
                f.unlink(missing_ok=True)


def gridswarm_links(*args) -> tuple[subprocess.CompletedProcess, float]:
    """``gridswarm links ARGS`` as a new process; it and its wall time [s]."""
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "gridswarm", "links", *args], capture_output=True, text=True, timeout=60)
    return p, time.monotonic() - t0


def wait_running(t_sim: float) -> dict:
    """The state of the one live run once its bridge says its sim time has passed ``t_sim``."""
    end = time.monotonic() + 180
    while time.monotonic() < end:
        try:
            info = find_run(None)
            rep = links.links_command(info["endpoint"], info["run"], "show", config=info["zenoh_config"], timeout=1)
            if rep.t >= t_sim:
                return info
        except GridswarmError:
            pass
        time.sleep(0.2)
    raise AssertionError("the run did not get going")


@pytest.mark.zenoh
@pytest.mark.slow
def test_links_of_a_real_run_answer_fast_and_say_when(tmp_path):
    """A lockstep run of the default case: `links cut` picks the live run (a silent one beside it
    is skipped), answers within CALL_S, and its t is the period start from which nothing sent on
    the link arrives, as the recording shows; the silent run named is refused."""
    out = tmp_path / "run"
    launcher = subprocess.Popen(
        [sys.executable, "-m", "gridswarm", "run", str(SCENARIO_DIR / "default.toml"), "--duration", "600"]
        + ["--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    ghost = None
    try:
        wait_running(0.5)
        ghost = state_file("ghost", f"tcp/127.0.0.1:{free_port()}", time.time() + 1)
        shown, show_s = gridswarm_links("show")
        cut, cut_s = gridswarm_links("cut", "1->2", "--json")
        refused, _ = gridswarm_links("show", "--run", "ghost")
        print(f"gridswarm links: show {show_s:.2f} s, cut {cut_s:.2f} s (wall, new process each)")
        assert shown.returncode == 0 and " at t = " in shown.stdout.splitlines()[0], shown.stderr
        assert cut.returncode == 0, cut.stderr
        assert show_s < CALL_S and cut_s < CALL_S
        assert refused.returncode == 2 and "'ghost': no router answers" in refused.stderr
        assert len(refused.stderr.strip().splitlines()) == 1
    finally:
        if ghost is not None:
            ghost.unlink()
        launcher.send_signal(signal.SIGINT)
        launcher.wait(60)
    rep = json.loads(cut.stdout)
    t_cut = rep["t"]
    assert rep["ok"] and rep["text"] == "DG1->DG2: cut" and [ln["cut"] for ln in rep["links"]].count(True) == 1
    assert abs(t_cut / PERIOD - round(t_cut / PERIOD)) < 1e-6  # a period start
    tables, sent = [], []
    for topic, _, _, d in read_messages(out / "run.mcap"):
        if topic.endswith("/bridge/links"):
            tables.append((d["t"], d["change"]))
        elif topic.endswith("/bridge/tick/DG2"):
            sent += [x["t_sent"] for x in d["deliveries"] if x["src"] == "DG1"]
    assert tables == [(t_cut, "DG1->DG2: cut")]
    assert max(sent) == pytest.approx(t_cut - PERIOD)  # the period before still got through, none after
