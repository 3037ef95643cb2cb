"""The hierarchy of Chapter 5 on the plant: the consensus dispatch hands its set points to the
incremental secondary of Section 2.8, which must hold every DG at its dispatched set point while
the load is the one dispatched (only the losses the new dispatch moves are shared) and restore the
frequency after each change. Runs of the shipped studies, shortened, in the in-process reference
(`gridswarm run SCENARIO --reference`, the same laws and plant as the swarm)."""

import json
import subprocess
import sys

import pytest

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
    puts DG3 and DG6 at P_min, four DGs at P_max. 16 s later every DG is within 10 kW of its set
    point (what is left is the change of the feeder losses with the new dispatch); with (2.81) read
    literally in pu the largest gap was still 0.20 MW (its frequency loop took hours to settle)."""
    d = reference(tmp_path, "ed_69bus", "[run]\nduration = 20.01\n")
    (r,) = d["rounds"]
    assert r["converged"] and r["t_done_s"] < 10.0 and r["checked_at_s"] == 20.0
    assert max(abs(e) for e in r["p_tracking_mw"].values()) < 0.01
    assert r["cost_gap"] < 1e-3
