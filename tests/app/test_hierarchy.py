"""The hierarchy of Chapter 5 on the plant: the consensus dispatch hands its set points to the
incremental secondary of Section 2.8, which must hold every DG at its dispatched set point while
the load is the one dispatched (only the losses the new dispatch moves are shared) and restore the
frequency after each change. Runs of the shipped studies, shortened, in the in-process reference
(`gridswarm run SCENARIO --reference`, the same laws and plant as the swarm)."""

import json
import subprocess
import sys

import pytest

import gridswarm as gs
from gridswarm.scenario import SCENARIO_DIR


def reference(tmp_path, parent: str, body: str) -> dict:
    toml = tmp_path / "case.toml"
    toml.write_text(f'extends = "{SCENARIO_DIR / parent}.toml"\n{body}')
    out = subprocess.run(
        [sys.executable, "-m", "gridswarm", "run", str(toml), "--reference", "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)["dispatch"]


@pytest.mark.slow
def test_69_bus_dgs_hold_their_dispatched_set_points(tmp_path):
    """ed_69bus up to its first load step (20 s): the dispatch at t = 0 converges in about 4 s and
    puts DG3 and DG6 at P_min, four DGs at P_max. 16 s later every DG is within 20 kW of its set
    point: what is left is the change of the feeder losses with the new dispatch (25 kW more),
    taken by the units free to move up, DG4 and DG3 and DG6 off P_min. With (2.81) read literally
    in pu the largest gap was still 0.20 MW (its frequency loop took hours to settle)."""
    d = reference(tmp_path, "ed_69bus", "[run]\nduration = 20.01\n")
    (r,) = d["rounds"]
    assert r["converged"] and r["t_done_s"] < 10.0 and r["checked_at_s"] == 20.0
    assert max(abs(e) for e in r["p_tracking_mw"].values()) < 0.02
    assert r["freq_error_at_check_pu"] < 1e-5
    assert r["cost_gap"] < 2e-3


@pytest.mark.slow
def test_4_dg_voltages_and_frequency_settle_after_a_dispatch(tmp_path):
    """ed_4dg_hour with the load held (a profile step only every 100 s), 20 s: the dispatch at t = 0
    moves its set points at about 5.5 s. The leader DG1 holds 1 pu, no voltage runs away, and the
    frequency error falls below 5e-5 pu by 20 s (1e-5 by about 38 s, exponentially). With the leader
    also in the Q consensus ("all", (2.99) as printed) its Dv^ref had reached 0.048 pu at 20 s and
    was still rising, DG3 at 1.035 pu, and the frequency error was 1.5e-4 pu."""
    toml = tmp_path / "held.toml"
    toml.write_text(
        'extends = "ed_4dg_hour"\n[[events]]\nt = 0.0\nkind = "load_profile"\ntarget = "all"\nevery_s = 100.0\n'
        "points = [[0.0, 1.0], [1800.0, 0.05], [3600.0, 1.4]]\n"
    )
    res = gs.run(gs.load_scenario(toml), mode="reference", duration=20.0)
    m = res.measurements()
    late = m[m["t_s"] > 19.5]
    assert late["freq_pu"].sub(1.0).abs().max() < 5e-5
    assert late[late["dg"] == "DG1"]["v_pu"].sub(1.0).abs().max() < 1e-3
    assert late["v_pu"].max() < 1.025
