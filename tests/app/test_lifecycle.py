"""A run cannot hang and cannot orphan: each role type killed with SIGKILL in each clock mode, and
each stop signal sent to the launcher, against the real processes (``gridswarm run`` as a user
starts it). Outcomes are checked in seconds: the run ends, says why, writes summary.json and
leaves no process behind."""

import json
import re
import signal
import subprocess
import sys
import time

import psutil
import pytest
from mcap.reader import make_reader

from gridswarm.app.launcher import EXIT_GRACE
from gridswarm.app.runstate import live_runs
from gridswarm.scenario import SCENARIO_DIR

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]
ENDS_WITHIN = 6.0  # [s] from the kill to the launcher's exit (the run ends, children stopped; 2-3 s on a busy machine)


class Run:
    """``gridswarm run SCENARIO`` in the background, with its children found by role verb."""

    def __init__(self, tmp_path, mode="lockstep", duration=60.0, scenario="default", extra=()):
        self.out = tmp_path / "run"
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "gridswarm",
                "run",
                scenario,
                "--mode",
                mode,
                "--json",
                "--duration",
                str(duration),
                "--out",
                str(self.out),
                *extra,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.children: list[psutil.Process] = []

    def wait_running(self, timeout=60.0):
        """Until the plant has stepped a few periods (its log says so) and every child is known."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.proc.communicate()
            log = self.out / "logs" / "plant.log"
            if log.exists() and "started" in log.read_text() and live_runs():
                time.sleep(1.0)
                self.children = psutil.Process(self.proc.pid).children()
                return
            time.sleep(0.1)
        pytest.fail("the run did not start")

    def role(self, verb: str, dg: str | None = None) -> psutil.Process:
        for c in self.children:
            cmd = c.cmdline()
            if cmd[3] == verb and (dg is None or dg in cmd):
                return c
        raise LookupError(verb)

    def finish(self, timeout=30.0) -> tuple[int, dict, str]:
        out, err = self.proc.communicate(timeout=timeout)
        summary = json.loads((self.out / "summary.json").read_text())
        assert json.loads(out) == summary
        assert not [c for c in self.children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE], "orphans"
        assert "Traceback" not in err, err
        return self.proc.returncode, summary, err


@pytest.mark.parametrize("mode", ["lockstep", pytest.param("realtime", marks=pytest.mark.extended)])
@pytest.mark.parametrize(
    "verb, name", [("plant", "plant"), ("bridge", "bridge"), ("record", "recorder"), ("router", "router")]
)
def test_a_role_the_run_needs_dies(tmp_path, mode, verb, name):
    run = Run(tmp_path, mode)
    run.wait_running()
    victim = run.role(verb)
    victim.kill()
    t_kill = time.monotonic()
    code, summary, err = run.finish()
    took = time.monotonic() - t_kill
    print(f"{mode}: {name} killed, the run ended {took:.2f} s later: {summary['ended_by']}")
    assert took < ENDS_WITHIN
    assert code == 1 and not summary["completed"] and not summary["interrupted"]
    assert f"the {name} process ended (killed by SIGKILL)" in summary["ended_by"]
    assert summary["roles"][name]["exit_code"] == -9 and summary["roles"][name]["died_at_s"] is not None
    assert err.strip().splitlines()[-1] == f"gridswarm run: {summary['ended_by']}"
    if name != "router":  # without the router the others cannot say anything any more
        # the others end by themselves or on the launcher's SIGTERM, none killed while exiting,
        # and every agent's last counters ("stopped") reach the summary
        assert {n: r["exit_code"] for n, r in summary["roles"].items() if r["exit_code"] < 0} == {name: -9}
        assert len(summary["lag"]["meas_age_at_agent_s"]["per_agent"]) == 7


@pytest.mark.parametrize("mode", ["lockstep", pytest.param("realtime", marks=pytest.mark.extended)])
def test_an_agent_dies_and_the_run_goes_on(tmp_path, mode):
    run = Run(tmp_path, mode, duration=4.0)
    run.wait_running()
    run.role("agent", "DG4").kill()
    code, summary, err = run.finish(timeout=120)
    assert code == 0 and summary["completed"] and summary["sim_s"] == pytest.approx(4.0)
    dg4 = summary["roles"]["DG4"]
    assert dg4["exit_code"] == -9 and 0 < dg4["died_at_s"] < 4.0
    assert all(r["exit_code"] == 0 for n, r in summary["roles"].items() if n != "DG4")
    assert "agent DG4 ended (killed by SIGKILL)" in err


EXTENDED = pytest.mark.extended


@pytest.mark.parametrize(
    "sig", [signal.SIGTERM, pytest.param(signal.SIGINT, marks=EXTENDED), pytest.param(signal.SIGHUP, marks=EXTENDED)]
)
def test_a_stop_signal_to_the_launcher_stops_every_child(tmp_path, sig):
    run = Run(tmp_path, "realtime")
    run.wait_running()
    run.proc.send_signal(sig)
    t_sig = time.monotonic()
    code, summary, _ = run.finish()
    assert time.monotonic() - t_sig < ENDS_WITHIN + 3.0  # a clean stop: SIGTERM, then a grace
    assert code == 130 and summary["interrupted"] and summary["ended_by"] == f"interrupted by {sig.name}"
    assert summary["roles"]["plant"]["exit_code"] is not None


def test_ctrl_c_during_start_up(tmp_path):
    """SIGINT before the plant has started: no traceback, no orphan, a summary that says so."""
    run = Run(tmp_path, "lockstep")
    deadline = time.monotonic() + 30
    while not (run.out / "logs" / "recorder.log").exists():
        assert time.monotonic() < deadline
        time.sleep(0.02)
    run.children = psutil.Process(run.proc.pid).children()
    run.proc.send_signal(signal.SIGINT)
    code, summary, _ = run.finish()
    assert code == 130 and summary["interrupted"] and summary["sim_s"] == 0.0


def test_a_frozen_bridge_ends_a_lockstep_run(tmp_path):
    """SIGSTOP: the bridge is alive (its liveliness lasts) but answers nothing. The plant gives the
    period [plant] stall_s and ends the run naming what it waited for, instead of hanging."""
    scenario = tmp_path / "stall.toml"
    scenario.write_text(
        'extends = "default.toml"\n[plant]\nstall_s = 3.0\n'.replace("default.toml", str(SCENARIO_DIR / "default.toml"))
    )
    run = Run(tmp_path, "lockstep", scenario=str(scenario))
    run.wait_running()
    bridge = run.role("bridge")
    bridge.suspend()
    t_stop = time.monotonic()
    try:
        code, summary, err = run.finish()
    finally:
        bridge.resume() if bridge.is_running() else None
    took = time.monotonic() - t_stop
    assert 3.0 < took < 3.0 + ENDS_WITHIN + 1.0 + EXIT_GRACE  # a role that is exiting is waited for, not killed
    assert code == 1 and "the plant process ended (exit status 1)" in summary["ended_by"]
    log = (run.out / "logs" / "plant.log").read_text()
    # without the bridge's Ticks the agents cannot answer (those it ticked before it froze may have);
    # the bridge itself may be a period behind
    who = r"(DG\d+|the bridge's Tick)"
    assert re.search(rf"has waited 3 s for {who}(, {who})*: lockstep cannot go on", log), log


@pytest.mark.parametrize(
    "view", [(), pytest.param(("--view", "web", "--no-view-hold"), marks=pytest.mark.extended)], ids=["", "view"]
)
def test_sigkill_of_the_launcher_leaves_nothing_running(tmp_path, view):
    """The launcher killed with SIGKILL can stop nobody: every child watches it and stops on its
    own, the recorder finishing its file (summary and footer); so does the live view's viewer."""
    run = Run(tmp_path, "lockstep", extra=view)
    run.wait_running()
    run.proc.kill()
    run.proc.communicate(timeout=10)
    t_kill = time.monotonic()
    _, alive = psutil.wait_procs(run.children, timeout=10)
    left = [p.cmdline()[3] for p in alive]
    for p in alive:
        p.kill()
    assert not left, f"still running: {left}"
    print(f"every child gone {time.monotonic() - t_kill:.2f} s after the launcher's SIGKILL")
    with open(run.out / "run.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count > 0


def test_a_frozen_agent_is_dropped_in_lockstep_and_the_run_goes_on(tmp_path):
    """SIGSTOP: the agent is still in the run (its liveliness lasts a while) but answers nothing.
    After [plant] answer_s it is dropped as a dead one is; the summary says so."""
    scenario = tmp_path / "frozen.toml"
    scenario.write_text(f'extends = "{SCENARIO_DIR / "default.toml"}"\n[plant]\nanswer_s = 1.5\n')
    run = Run(tmp_path, "lockstep", duration=6.0, scenario=str(scenario))
    run.wait_running()
    agent = run.role("agent", "DG3")
    agent.suspend()
    t_stop = time.monotonic()
    try:
        code, summary, err = run.finish(timeout=60)
    finally:
        agent.resume() if agent.is_running() else None
    print(f"DG3 frozen; the run ended {time.monotonic() - t_stop:.2f} s later: {summary['ended_by']}")
    assert code == 0 and summary["completed"], summary["ended_by"]
    dg3 = summary["roles"]["DG3"]
    assert re.match(r"no (AgentOut|set point) for period \d+ within 1.5 s", dg3["dropped"]), dg3["dropped"]
    assert dg3["died_at_s"] is not None and dg3["died_at_s"] < 6.0
    assert all(r["dropped"] is None for n, r in summary["roles"].items() if n != "DG3")
    assert "dropped DG3" in err
    for role in ("plant", "bridge"):  # each stops waiting for it
        assert "dropped DG3: " in (run.out / "logs" / f"{role}.log").read_text(), role
