"""Forged traffic in a real realtime run: every receiver rejects what it must not use.

A separate Zenoh session joins the run (same run, same router) and puts an ``AgentOut`` of DG1
whose consensus value is 1e308 (for the bridge), two deliveries to DG2 that did not come through
the bridge, one with omega = 1e308 and one from period 2**70 (for DG2), and a valid set point of
DG1 for period 2**70 (for the plant). Each is counted once, no non-finite set point is sent, DG1's
genuine set points are still applied, and the frequency follows the lockstep reference as closely
as a realtime run does without faults.
"""

import math
import threading

import numpy as np
import pytest
from swarm_helpers import launch, messages, open_as, when_running

from gridswarm.app.reference import run_reference
from gridswarm.bridge import messages as M
from gridswarm.bridge.routes import Routes
from gridswarm.scenario import SCENARIO_DIR, load_scenario

pytestmark = [pytest.mark.zenoh, pytest.mark.slow, pytest.mark.realtime]

SCENARIO = f'''extends = "{SCENARIO_DIR / "default.toml"}"
[run]
duration = 2.0
step = 1e-4
solver = "emt"
[[events]]
t = 0.3
kind = "breaker"
target = "L1"
closed = true
'''


def _forge(z, keys, cur):
    """Each forgery from the principal allowed to write its key (access control stops the rest):
    a faulty agent DG1, and a faulty bridge."""
    t = 0.8
    huge = M.Consensus("DG1", 80, t, 1e308, 0.01, 0.01, 1.0)
    future = M.Consensus("DG1", 2**70, t, 1.0, 0.01, 0.01, 1.0)
    with open_as(cur, "agent-DG1") as dg1, open_as(cur, "bridge") as bridge:
        dg1.put(keys.agent_out("DG1"), M.encode(M.AgentOut("DG1", 80, t, [huge])))
        bridge.put(keys.link("DG1", "DG2"), M.encode(M.Delivery("DG1", "DG2", 0, t, t + 0.01, huge)))
        bridge.put(keys.link("DG1", "DG2"), M.encode(M.Delivery("DG1", "DG2", 0, t, t + 0.01, future)))
        dg1.put(keys.cmd("DG1"), M.encode(M.SetPoint("DG1", 2**70, t, 1.0, 1.0)))


def test_forged_values_and_periods_are_rejected_where_they_arrive(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(SCENARIO)
    th = threading.Thread(target=when_running, args=(0.8, _forge), daemon=True)
    th.start()
    res = launch(str(path), mode="realtime", scale=1.0, seed=7, out=tmp_path / "rt")
    th.join(10)
    rej = res["rejected"]
    assert rej["by_bridge"] == {"DG1": 1}
    assert rej["by_agents"]["DG2"] == {"DG1": 2}
    assert all(not r for dg, r in rej["by_agents"].items() if dg != "DG2")
    assert rej["setpoints_by_dg"] == {"DG1": 1}  # the forged one only: DG1's genuine ones still go in
    rows = messages(tmp_path / "rt" / "run.mcap")
    cmds = [d for topic, ds in rows.items() if "/plant/cmd/" in topic for d in ds]
    assert cmds and all(d["omega_star"] is not None and math.isfinite(d["omega_star"]) for d in cmds)
    applied = [d["w_star"] for d in rows["/plant/meas/DG1"] if d["t"] > 1.0]
    assert len(set(applied)) > 10  # DG1's set point keeps moving after the forgery
    ref = run_reference(load_scenario(path), 2.0, seed=7)
    rt = {(d["dg"], d["seq"]): d["freq"] for topic, ds in rows.items() if "/plant/meas/" in topic for d in ds}
    ls = np.array([[m.freq for m in ms] for ms in ref.meas])
    got = np.array([[rt[(m.dg, m.seq)] for m in ms] for ms in ref.meas])
    assert np.max(np.abs(got - ls)) < 0.1 * np.max(np.abs(ls - 1.0))
    assert res["lag"]["meas_age_at_agent_s"]["p50"] is not None
    print(res["lag"], rej)


def _flood(z, keys, cur):
    """One valid AgentOut of DG2 (its own credentials) carrying 60 000 consensus messages."""
    msg = M.Consensus("DG2", 80, 0.8, 1.0, 0.01, 0.01, 1.0)
    with open_as(cur, "agent-DG2") as dg2:
        dg2.put(keys.agent_out("DG2"), M.encode(M.AgentOut("DG2", 80, 0.8, [msg] * 60_000)))


def test_an_agent_out_carries_no_more_messages_than_the_graph_allows(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(f'extends = "{SCENARIO_DIR / "default.toml"}"\n[run]\nduration = 5.0\n')
    th = threading.Thread(target=when_running, args=(0.8, _flood), daemon=True)
    th.start()
    res = launch(str(path), mode="realtime", scale=1.0, seed=7, out=tmp_path / "rt")
    th.join(10)
    from_dg2 = sum(len(ds) for key, ds in messages(tmp_path / "rt" / "run.mcap").items() if "/link/DG2/" in key)
    assert from_dg2 < 2 * 500 + 100  # (at most) two out-neighbours, a message a period each, and the capped burst
    cap = Routes(load_scenario(path)).max_msgs("DG2")
    assert cap < 100 and res["rejected"]["excess_msgs"] == {"DG2": 60_000 - cap}, res["rejected"]
