"""gridswarm bench --swarm: a real run per case, reported with the contract's keys (no timing
assertions: timings depend on the machine and its load); agents grouped into processes."""

import json

import pytest

from gridswarm.app import bench_swarm
from gridswarm.app.launcher import agent_processes
from gridswarm.errors import InputError

AGENTS = [f"DG{i}" for i in range(1, 71)]


def test_agents_are_grouped_only_when_asked_or_many(monkeypatch):
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert agent_processes(AGENTS[:7], None) == {dg: [dg] for dg in AGENTS[:7]}
    groups = agent_processes(AGENTS, None)
    assert len(groups) == 4 and sum(groups.values(), []) == AGENTS  # about two per core, case order
    assert agent_processes(AGENTS[:7], 3) == {
        "agents-DG1-DG3": ["DG1", "DG2", "DG3"],
        "agents-DG4-DG6": ["DG4", "DG5", "DG6"],
        "agents-DG7-DG7": ["DG7"],
    }
    with pytest.raises(InputError, match="--agents-per-process"):
        agent_processes(AGENTS[:7], 0)


@pytest.mark.slow
@pytest.mark.zenoh
def test_a_case_reports_the_contract_keys():
    res = bench_swarm.run([bench_swarm.Case("ring 7", bench_swarm.RING, "lockstep", 0.3, agents_per_process=7)])
    (case,) = res["cases"]
    keys = {"name", "agents", "mode", "period_s", "ms_per_period", "rtf", "messages_per_s", "deadline_misses"}
    assert keys | {"lag_p99_s", "cpu_share"} <= set(case)
    assert case["agents"] == 7 and case["completed"] and case["ms_per_period"] > 0 and case["rtf"] > 0
    assert case["messages_per_s"] > 0 and "agents-DG1-DG7" in case["cpu_share"]
    json.dumps(res)
    assert "| ring 7 | 7 | lockstep |" in bench_swarm.format_table(res)
