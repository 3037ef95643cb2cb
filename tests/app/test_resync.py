"""Re-synchronisation with the main grid as the swarm runs it (Chapter 4): the plant's PCC
measurement, the leader's close request through the DSO, the plant's own check of the closing
conditions; over Zenoh in lockstep it equals the in-process reference."""

import dataclasses
import math

import msgspec
import numpy as np
import pytest

from gridswarm.agents.sync_design import peak_deviation
from gridswarm.app.reference import reference_summary, run_reference
from gridswarm.bridge import messages as M
from gridswarm.dso.role import DsoCore
from gridswarm.plant.core import PlantCore
from gridswarm.plant.model import Model
from gridswarm.plant.role import operate_breaker, pcc_message
from gridswarm.scenario import SCENARIO_DIR, LinkParams, Links, load_scenario

CASE = f"""extends = "{SCENARIO_DIR / "ch4_four_dg.toml"}"
[secondary]
c_f = 30.0
c_v = 0.0
leader = []
[sync]
leader = "DG1"
t_start = {{t_start}}
pcc_delay_s = 0.01
[grid]
theta = {{theta}}
f_pu = {{f_pu}}
[run]
duration = 12.0
step = 5e-5
[[events]]
t = 0.5
kind = "load_scale"
target = "L5"
factor = 1.0
"""


def case(tmp_path, t_start=2.0, theta_deg=0.0, f_pu=1.0):
    """The 4-DG case of Fig. 4.8 (the island at 49.92 Hz); the grid ``theta_deg`` ahead at t = 0 and
    at ``f_pu``."""
    path = tmp_path / "sync.toml"
    path.write_text(CASE.format(t_start=t_start, theta=math.radians(theta_deg), f_pu=f_pu))
    return load_scenario(path)


def test_the_plant_refuses_an_unsafe_close(tmp_path):
    """A close asked with |theta_diff| = 30 deg is refused by the plant with the reason, and the
    breaker stays open; a breaker already in the asked state is not operated again."""
    sc = case(tmp_path, theta_deg=30.0)
    core = PlantCore(sc.system, sc.events, sc.run.step, sc.run.solver, sc.swarm.plant)
    pcc = core.pcc()
    assert abs(math.degrees(pcc.theta_diff) - 30.0) < 1.0 and not pcc.closed
    reply = operate_breaker(core, sc.sync.params, M.BreakerCommand("grid", True))
    assert not reply.ok and "refused by the plant" in reply.text and "|theta_diff| = 3" in reply.text
    assert not core.breaker_closed("grid")
    again = operate_breaker(core, sc.sync.params, M.BreakerCommand("grid", False))
    assert not again.ok and "open already" in again.text


def in_sync(t0, t1, period=0.01):
    """PCC readings of a breaker in synchronism from t0 to t1 [s] (0.06 deg, a slip of 0.5 mHz)."""
    return [
        M.Delivery("PCC", "dso", 0, t, t, M.Pcc(t, 1e-3, 1e-5, 0.0, 0.0, False))
        for t in np.arange(t0, t1 + period / 2, period)
    ]


def test_the_dso_answers_a_retry_without_operating_again(tmp_path):
    sc = case(tmp_path)
    dso, calls = DsoCore(sc), []

    def operate(cmd):
        calls.append(cmd)
        return M.Reply(True, "grid closed at t = 5 s", 5.0)

    req = M.CloseRequest("DG1", 1, 5.0, "close", "grid", "conditions held 1 s", 0.001, 0.001, 0.0, 1.0)
    d = M.Delivery("DG1", "dso", 500, 5.0, 5.01, req)
    first = dso.step(501, 5.01, in_sync(3.9, 5.0) + [d], operate).msgs
    retry = dso.step(700, 7.0, [d], operate).msgs
    assert first == retry and first[0].ok and len(calls) == 1
    bad = msgspec.structs.replace(req, id=2, t=7.0)
    out = M.Pcc(7.0, math.radians(20), 1e-5, 0.0, 0.0, False)
    (no,) = dso.step(
        702, 7.02, [M.Delivery("PCC", "dso", 0, 7.0, 7.0, out), msgspec.structs.replace(d, msg=bad)], operate
    ).msgs
    assert not no.ok and "not in synchronism" in no.text and len(calls) == 1


def test_the_dso_judges_the_close_on_its_own_pcc_measurement(tmp_path):
    """A leader that claims synchronism (0.06 deg, held 1 s) while the plant's PCC measurement says
    30 deg is refused by the DSO itself, which never asks the plant to operate; a DSO with no PCC
    reading, or only a stale one, refuses as well; with the breaker in synchronism for the hold
    time it closes, through the plant's own check."""
    sc = case(tmp_path, theta_deg=30.0)
    core = PlantCore(sc.system, sc.events, sc.run.step, sc.run.solver, sc.swarm.plant)
    calls = []

    def operate(cmd):
        calls.append(cmd)
        return operate_breaker(core, sc.sync.params, cmd)

    claim = M.CloseRequest("DG1", 1, 0.0, "close", "grid", "conditions held 1 s", 1e-3, 1e-3, 0.0, 1.0)
    dso = DsoCore(sc)
    (blind,) = dso.step(0, 0.0, [M.Delivery("DG1", "dso", 0, 0.0, 0.0, claim)], operate).msgs
    assert not blind.ok and "no PCC measurement" in blind.text
    pcc = pcc_message(core.pcc())
    assert abs(math.degrees(pcc.theta_diff) - 30.0) < 1.0
    req = msgspec.structs.replace(claim, id=2)
    (no,) = dso.step(
        1, 0.0, [M.Delivery("PCC", "dso", 0, 0.0, 0.0, pcc), M.Delivery("DG1", "dso", 0, 0.0, 0.0, req)], operate
    ).msgs
    assert (
        not no.ok
        and "refused by the DSO" in no.text
        and "not in synchronism" in no.text
        and "|theta_diff| = 3" in no.text
    )
    assert calls == [] and not core.breaker_closed("grid")
    late = msgspec.structs.replace(claim, id=3, t=2.0)
    (stale,) = dso.step(200, 2.0, in_sync(0.5, 1.5) + [M.Delivery("DG1", "dso", 0, 2.0, 2.0, late)], operate).msgs
    assert not stale.ok and "older than" in stale.text and calls == []

    synced = case(tmp_path, f_pu=Model(sc.system).pf.omega)  # the grid in phase, at the island's frequency
    core = PlantCore(synced.system, synced.events, synced.run.step, synced.run.solver, synced.swarm.plant)
    dso = DsoCore(synced)
    readings = []
    while core.t < 1.05:
        readings.append(M.Delivery("PCC", "dso", 0, core.t, core.t, pcc_message(core.pcc())))
        core.advance()
    ask = msgspec.structs.replace(claim, id=4, t=core.t)
    (yes,) = dso.step(core.k, core.t, readings + [M.Delivery("DG1", "dso", 0, core.t, core.t, ask)], operate).msgs
    assert yes.ok and core.breaker_closed("grid") and len(calls) == 1


@pytest.mark.slow
def test_resync_closes_with_a_small_transient(tmp_path):
    """The 4-DG case of Fig. 4.8 in the reference: synchronised a few seconds after the start,
    closed once the conditions held, no refused close, a small step at the close."""
    s = reference_summary(case(tmp_path))["sync"]
    print(s)
    assert s["t_sync_start_s"] == pytest.approx(2.0)
    assert 2.0 < s["t_close_s"] < 12.0 and s["sync_time_s"] < s["t_close_s"] - 2.0 + 1e-9
    assert s["refused_closes"] == 0 and s["close_dp_pu"] < 0.1 and s["close_df_hz"] < 0.05


@pytest.mark.slow
def test_lossy_leader_links_still_close_safely(tmp_path):
    """20 % loss on every link of the leader (to the DSO and back, to its neighbours): requests and
    answers get lost, the leader retries, the breaker closes once and only with the conditions
    held at the plant."""
    sc = case(tmp_path)
    lossy = {e: LinkParams(delay_s=0.01, loss=0.2) for e in (("DG1", "dso"), ("dso", "DG1"), ("DG1", "DG2"))}
    sc = dataclasses.replace(sc, swarm=dataclasses.replace(sc.swarm, links=Links(LinkParams(), lossy)))
    ref = run_reference(sc, 25.0, seed=5)
    closed = [p for p in ref.pcc if p.closed]
    assert closed, "did not close"
    before = [p for p in ref.pcc if p.t < closed[0].t][-1]
    assert abs(math.degrees(before.theta_diff)) < sc.sync.params.phase_tol_deg
    assert np.all(np.diff([p.closed for p in ref.pcc]) >= 0)  # closed once, never reopened


@pytest.mark.zenoh
@pytest.mark.slow
def test_resync_over_zenoh_equals_the_reference(tmp_path):
    from gridswarm.app.launcher import Launcher
    from gridswarm.bridge.recorder import read_messages

    sc = case(tmp_path)
    res = Launcher(sc, seed=2, out=tmp_path / "run", progress=False, duration=8.0).run()
    ref = run_reference(sc, 8.0, seed=2)
    rows = [d for topic, _, _, d in read_messages(tmp_path / "run" / "run.mcap") if "/plant/meas/" in topic]
    got = {(d["dg"], d["seq"]): (d["freq"], d["p_f"], d["q_f"], d["v"], d["w_star"]) for d in rows}
    for period in ref.meas:
        for m in period:
            assert got[(m.dg, m.seq)] == (m.freq, m.p_f, m.q_f, m.v, m.w_star), (m.dg, m.seq)
    mine = reference_summary(sc, seed=2, duration=8.0)["sync"]
    assert res["completed"] and res["sync"] == mine and res["sync"]["t_close_s"] is not None
    from gridswarm.app.replay import read_rrd_scalars, replay

    rrd = replay(tmp_path / "run" / "run.mcap")
    t, theta = read_rrd_scalars(rrd, "sync/theta_diff_deg")
    _, closed = read_rrd_scalars(rrd, "sync/breaker_closed")
    _, state = read_rrd_scalars(rrd, "sync/leader_state")
    assert len(t) == len(ref.pcc) and set(np.unique(state)) >= {1.0, 2.0, 4.0} and closed[-1] == 1.0


@pytest.mark.slow
def test_ieee69_resync_from_the_slip_before_the_secondary():
    """Section 4.7's timeline on the 69-bus case (about 10 s): the angle across the open switch at
    30 s is what the island slipped before the secondary restored 50 Hz (31 deg), the switch closes
    through the DSO within 10 s, and the peak exchange on DG1 is the proportional kick's, 3.0 MW
    (about 0.1 MW per degree of the starting angle)."""
    sc = load_scenario("ieee69_sync")
    ref = run_reference(sc, 40.0)
    start = next(p for p in ref.pcc if p.t >= 30.0)
    assert math.degrees(start.theta_diff) == pytest.approx(31.1, abs=0.5)
    close = next(p.t for p in ref.pcc if p.closed)
    assert 30.0 < close < 40.0 and not ref.refused_closes
    t = np.array([ms[0].t for ms in ref.meas])
    p_mw = np.array([[m.p_f for m in ms] for ms in ref.meas]) * sc.system.bases.s_va / 1e6
    assert peak_deviation(t, p_mw, 30.0, close) == pytest.approx(3.0, abs=0.2)
