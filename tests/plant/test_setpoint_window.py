"""The plant takes a realtime set point only for a period in [k - stale_periods, k]: one from the
future (seq 2**70) is refused and counted, and the genuine set points that follow still apply."""

import pytest

from gridswarm.bridge.messages import SetPoint
from gridswarm.plant.core import Command, PlantCore
from gridswarm.plant.role import PlantRole
from gridswarm.scenario import load_scenario


@pytest.fixture(scope="module")
def ch3():
    return load_scenario("ch3_case1")


def test_plant_core_window(ch3):
    core = PlantCore(ch3.system, [], ch3.run.step, ch3.run.solver, ch3.swarm.plant)
    core.advance()
    core.advance()  # k = 2
    w = ch3.swarm.plant.stale_periods
    assert "from the future" in core.check("DG1", Command("DG1", 2**70, 1.0, 1.0), lockstep=False)
    assert "from the future" in core.check("DG1", Command("DG1", 3, 1.0, 1.0), lockstep=False)
    assert core.check("DG1", Command("DG1", 2, 1.0, 1.0), lockstep=False) is None
    core.k = w + 5
    assert "stale" in core.check("DG1", Command("DG1", 4, 1.0, 1.0), lockstep=False)
    assert core.check("DG1", Command("DG1", 5, 1.0, 1.0), lockstep=False) is None


def test_plant_role_refuses_a_future_set_point_and_keeps_taking_genuine_ones(ch3):
    role = PlantRole(ch3, "t", "tcp/127.0.0.1:1", "realtime", 1.0, 1.0)
    c = role.core
    c.advance()  # k = 1
    role.on_setpoint("DG1", SetPoint("DG1", 2**70, 0.0, 1.001, 1.0), 0)
    assert "DG1" not in role.pending and c.refused["DG1"] == 1
    for k in (1, 2, 3):
        role.on_setpoint("DG1", SetPoint("DG1", k, k * 1e-3, 1.002, 1.0), 0)
        assert role.pending["DG1"].seq == k
        c.apply_setpoints(role.pending.values())
        role.pending.clear()
        c.advance()
    assert c.refused["DG1"] == 1 and c.last_seq["DG1"] == 3
