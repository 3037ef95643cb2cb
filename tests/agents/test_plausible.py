"""What an agent accepts from a neighbour (agents/plausible.py, AgentCore): a value that is not
finite or out of its range, or a period from the future, is counted per sender and ignored; the
sender's last good value is kept and its next genuine message is taken."""

import math

import pytest

from gridswarm.agents.blackstart_messages import ControlData
from gridswarm.agents.plausible import bounds_of, future, implausible
from gridswarm.agents.role import AgentCore
from gridswarm.bridge.messages import Consensus, Delivery, Dispatch, Incremental, Meas
from gridswarm.scenario import load_scenario


@pytest.fixture(scope="module")
def ch3():
    return load_scenario("ch3_case1")


def test_bounds_follow_the_set_point_ranges(ch3):
    b = bounds_of(ch3)  # omega* in [0.95, 1.05], E* in [0.8, 1.2] pu; T_s = 1 ms
    assert b.omega == pytest.approx((0.85, 1.15)) and b.v == pytest.approx((0.0, 1.6))
    assert b.f_dev == pytest.approx(0.2) and b.v_dev == pytest.approx(1.2)
    assert b.power == pytest.approx(max(0.2 / 0.029985, 1.2 / 0.030))
    assert b.ahead == round(2.0 / ch3.swarm.plant.period_s)
    assert math.isinf(b.lam_v)  # no [dispatch]: finite is all that is asked


def test_implausible_values(ch3):
    b = bounds_of(ch3)
    good = Consensus("DG1", 5, 0.005, 0.999, 0.024, 0.0135, 1.0)
    assert implausible(good, b) is None
    assert "not finite" in implausible(Consensus("DG1", 5, 0.005, math.nan, 0.024, 0.0135, 1.0), b)
    assert "omega = 1e+308 outside" in implausible(Consensus("DG1", 5, 0.005, 1e308, 0.024, 0.0135, 1.0), b)
    assert "mp_p" in implausible(Consensus("DG1", 5, 0.005, 1.0, 0.5, 0.0, 1.0), b)
    assert "not finite" in implausible(Dispatch("DG1", 0, 1, 0, math.inf), b)
    inc = Incremental("DG1", 5, 0.005, 0.0, 0.0, 0.0, 0.0, 0.0, None, 0, "DG1", 0)
    assert implausible(inc, b) is None and "sat" in implausible(Incremental(**{**_d(inc), "sat": 7}), b)
    cd = dict(src=1, dst=2, origin=1, seq=3, t=0.0, connected=True, rooted=True)
    assert implausible(ControlData(**cd, omega=0.0, mp_p=0.0, nq_q=0.0, v=0.0, valid=False), b) is None
    assert "omega" in implausible(ControlData(**cd, omega=0.0, mp_p=0.0, nq_q=0.0, v=0.0, valid=True), b)
    assert future(5 + b.ahead, 5, b) is None and "seq" in future(2**70, 5, b) and "seq" in future(-1, 5, b)


def _d(s):
    return {f: getattr(s, f) for f in s.__struct_fields__}


def meas(k, ts):
    return Meas("DG2", k, k * ts, 0.9985, 0.98, 0.7, 0.55, 0.97, -0.02, 1.02, 1.01, 0.03, 0.03)


def delivery(k, ts, omega=0.999, seq=None):
    msg = Consensus("DG1", k - 1 if seq is None else seq, (k - 1) * ts, omega, 0.03 * 0.8, 0.03 * 0.45, 1.0)
    return Delivery("DG1", "DG2", k, (k - 1) * ts, k * ts, msg)


@pytest.mark.parametrize("bad", [dict(omega=1e308), dict(omega=math.nan), dict(seq=2**70)])
def test_agent_ignores_an_implausible_delivery_and_takes_the_next_genuine_one(ch3, bad):
    ts = ch3.swarm.plant.period_s
    core, twin = AgentCore(ch3, "DG2"), AgentCore(ch3, "DG2")  # twin: the same run with the sender silent
    for k in (1, 2):
        assert core.step(meas(k, ts), [delivery(k, ts)])[1] == twin.step(meas(k, ts), [delivery(k, ts)])[1]
    _, sp, _ = core.step(meas(3, ts), [delivery(3, ts, **bad)])
    assert sp == twin.step(meas(3, ts), [])[1]  # as if DG1 had been silent: its last good value held
    assert math.isfinite(sp.omega_star) and math.isfinite(sp.e_star)
    assert core.counters()["implausible"] == {"DG1": 1} and len(core.notes) == 1
    assert core.law.held["DG1"].seq == 1
    _, sp, _ = core.step(meas(4, ts), [delivery(4, ts, omega=0.998)])
    assert core.law.held["DG1"].seq == 3 and core.law.held["DG1"].omega == 0.998  # taken again
    assert sp == twin.step(meas(4, ts), [delivery(4, ts, omega=0.998)])[1]


def test_realtime_agent_steps_on_the_newest_measurement_and_counts_the_stale(ch3):
    """Measurements queued behind each other, or arriving while a step is computed, are replaced by
    the newest (counted stale); an older one after a step is dropped too."""
    from gridswarm.agents.role import AgentRole
    from gridswarm.bridge.messages import encode
    from gridswarm.bridge.role import Item

    ts = ch3.swarm.plant.period_s
    role = AgentRole(ch3, "DG2", "t", "tcp/127.0.0.1:1", "realtime")
    for k in (1, 2, 3):
        role.take(Item("Meas", "gs/t/plant/meas/DG2", encode(meas(k, ts)), 0.0))
    assert role.pending[0].seq == 3 and role.stale == 2
    role.last_seq, role.pending = 3, None  # stepped on 3
    role.take(Item("Meas", "gs/t/plant/meas/DG2", encode(meas(2, ts)), 0.0))
    assert role.pending is None and role.stale == 3
