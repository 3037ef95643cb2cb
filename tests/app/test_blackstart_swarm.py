"""The black start of Chapter 6 as the swarm runs it: the plant dark, the DSO's plan through the
plant's switching service, the DGs' protocol over the links that come up as their PCCs are
energised, the follower's synchronisation before its contactor closes, the secondary on the graph
built so far. The in-process reference first; over Zenoh in lockstep it equals the reference, and a
DSO killed mid-restoration leaves the feeder as it was while a new one resumes the plan."""

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from swarm_helpers import assert_equal_to_reference, fast, launch, messages, when_running

from gridswarm.agents.blackstart_messages import Announce
from gridswarm.app.reference import reference_summary, run_reference
from gridswarm.bridge.links import LinkEmulator
from gridswarm.bridge.recorder import read_messages
from gridswarm.bridge.routes import Routes


@pytest.mark.slow
def test_the_first_segment_restores_in_the_reference(tmp_path):
    sc = fast(tmp_path)
    ref = run_reference(sc, sc.run.duration)
    r = reference_summary(sc)["blackstart"]
    assert r["connection_order"] == ["DG1", "DG2", "DG3"]
    assert r["final_graph"] == [["DG1", "DG2"], ["DG2", "DG3"], ["DG3", "DG4"]] and r["orphans"] == []
    assert r["switch_times_s"] == {"10-11": 0.0, "20-21": 0.0, "30-31": 6.0}
    stages = {s["action"]: s for s in r["stages"]}
    for dg in ("DG2", "DG3"):
        s = stages[f"{dg} connected"]
        assert s["max_freq_hz"] > 51.0  # the synchronisation peak of the unconnected DG (Fig. 6.4)
        assert 0 < s["sync_time_s"] < 5
    assert r["messages_by_dg"]["DG1"]["D2"] == r["messages_by_dg"]["DG1"]["8"] == 3  # DG2, DG3, and DG4 at 10.7 s
    assert sum(ref.refused.values()) == 0 and not ref.refused_closes
    last = {m.dg: m for m in ref.meas[-1]}
    assert [last[dg].pcc_closed for dg in sc.needs_swarm().agents] == [True] * 3 + [False] * 4
    assert last["DG4"].v_pcc > 0.9 and last["DG5"].v_pcc == 0.0  # 30-31 closed, 40-41 still open


def test_links_are_up_only_between_powered_dgs(tmp_path):
    """The link-up rule of Section 6.3: a broadcast reaches only powered neighbours, and a message
    due on a link that went down meanwhile is lost (counted as dropped)."""
    sc = fast(tmp_path)
    routes = Routes(sc)
    emu = LinkEmulator(routes.links, routes.edges(), 0)
    agents = set(sc.needs_swarm().agents) | {"dso"}
    routes.power(["DG2"], agents)  # DG1 is powered anyway (its own supply)
    hello = Announce(2, 0, 2, 1, 0.0, 1.0, True, False, 0.0)
    assert routes.destinations("DG2", hello) == ["DG1"]  # DG3 is dark
    emu.send("DG2", 0.0, hello, routes.destinations("DG2", hello))
    routes.power([], agents)  # DG2's PCC goes dark before the message arrives
    assert emu.due(1.0, routes.link_up) == []
    assert {(s.src, s.dst): s.dropped for s in emu.state()}[("DG2", "DG1")] == 1
    routes.power(["DG2", "DG3"], agents - {"DG3"})  # DG3 left the run: its links are down
    assert routes.up["DG2"] == {"DG1"} and routes.link_up("DG1", "dso")


@pytest.mark.zenoh
@pytest.mark.slow
def test_black_start_over_zenoh_equals_the_reference(tmp_path):
    sc = fast(tmp_path)
    res = launch(str(tmp_path / "bs.toml"), out=tmp_path / "run", duration=7.0)
    ref = run_reference(sc, 7.0)
    assert assert_equal_to_reference(messages(tmp_path / "run" / "run.mcap"), ref) == 7 * 700
    mine = reference_summary(sc, duration=7.0)["blackstart"]
    assert res["completed"] and res["blackstart"] == mine
    assert mine["connection_order"] == ["DG1", "DG2"]


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_killed_dso_leaves_the_feeder_and_a_new_one_resumes(tmp_path):
    """kill -9 of the DSO after the first grid action: no switch moves while it is gone (the leader
    repeats its unanswered request); a DSO started anew reads the plant's switch states, resumes
    after step 0 without operating its switches again, and carries out step 1."""
    fast(tmp_path, step1=8.0, extra="[plant]\nstall_s = 60.0\n")
    path = tmp_path / "bs.toml"
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "gridswarm", "run", str(path), "--json", "--duration", "11", "--out", str(out)]
    run = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    restarted: list[subprocess.Popen] = []

    def kill_and_restart(z, keys, cur):
        import psutil

        dso = next(c for c in psutil.Process(run.pid).children() if c.cmdline()[3] == "dso")
        dso.kill()
        time.sleep(1.0)  # the run goes on without it
        own = Path(cur["out"]) / ".zenoh" / "deploy" / "clients" / "dso.json5"  # the run's DSO credentials
        restarted.append(
            subprocess.Popen(
                [sys.executable, "-m", "gridswarm", "dso", str(path)]
                + ["--run", cur["run"], "--endpoint", cur["endpoint"]],
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                env=dict(os.environ, GS_ZENOH_CONFIG=str(own)),
            )
        )

    th = threading.Thread(target=when_running, args=(2.0, kill_and_restart), daemon=True)
    th.start()
    stdout, stderr = run.communicate(timeout=240)
    th.join(5)
    assert restarted, stderr
    dso_log, _ = restarted[0].communicate(timeout=30)
    res = json.loads(stdout)
    assert res["completed"] and res["roles"]["dso"]["exit_code"] == -9, stderr
    assert restarted[0].returncode == 0, dso_log
    statuses = [d for topic, _, _, d in read_messages(out / "run.mcap") if topic.endswith("/dso/status")]
    t_resumed = next(s["t"] for s in statuses if any(n.startswith("resumed: steps 0..0") for n in s["notes"]))
    plant = (out / "logs" / "plant.log").read_text()
    for switch in ("10-11", "20-21", "30-31"):
        assert plant.count(f"{switch} closed at t =") == 1, switch  # each operated once, by one DSO or the other
    b = res["blackstart"]
    # at its time, or as soon as the new DSO runs if that is later
    assert b["switch_times_s"]["30-31"] == pytest.approx(max(8.0, t_resumed), abs=0.015)
    assert b["connection_order"][:2] == ["DG1", "DG2"]


@pytest.mark.zenoh
@pytest.mark.slow
def test_an_agent_killed_mid_restoration_is_left_behind(tmp_path):
    """kill -9 of DG3 while it waits to be started: its links go down with it, DG2's round finds
    nobody, the restoration goes on without it, and DG4 (whose only neighbours are DG3 and the dark
    DG5) is left an orphan; the summary says all of it."""
    import psutil

    path = tmp_path / "bs.toml"
    fast(tmp_path)

    def kill_dg3(z, keys, cur):
        me = psutil.Process()
        agent = next(c for c in me.children() if "agent" in c.cmdline() and "DG3" in c.cmdline())
        agent.kill()

    th = threading.Thread(target=when_running, args=(2.5, kill_dg3), daemon=True)
    th.start()
    res = launch(str(path), out=tmp_path / "run", duration=11.0)
    th.join(5)
    b = res["blackstart"]
    assert res["completed"] and res["roles"]["DG3"]["exit_code"] == -9
    assert b["processes_lost"] == ["DG3"] and b["connection_order"] == ["DG1", "DG2"]
    assert b["orphans"] == ["DG4"] and b["switch_times_s"]["30-31"] == 6.0
    assert ["DG2", "DG3"] not in b["final_graph"]
