"""The Chapter 4 scenarios: each loads, starts islanded and at rest, and carries the settings of the
thesis's case (Tables 4.2, 4.3, Sections 4.5.3, 4.6.2, 4.7). Where the thesis gives no value (the grid's
initial phase, the 69-bus start and derivative droop) the expected value is the scenario's documented
choice."""

import math

import numpy as np
import pytest

from gridswarm.agents.sync import wrap_angle
from gridswarm.plant.model import Model
from gridswarm.scenario import SCENARIO_DIR, load_scenario

NEW = ["ch4_two_dg_sync", "ch4_four_dg_sync", "ch4_four_dg_sync_clip", "ch4_lab", "ieee69_sync"]


@pytest.fixture(scope="module", params=NEW)
def case(request):
    sc = load_scenario(request.param)
    model = Model(sc.system)
    return sc, model, model.initial_state()


def test_starts_islanded_and_at_rest(case):
    """The contactor is open at t = 0, the power flow is the island's (no grid power) and the initial
    state is its steady state (a rigid rotation when the island runs below 50 Hz)."""
    sc, model, x0 = case
    assert not sc.system.grid.closed.any()
    assert np.all(model.pf.grid_p == 0.0)
    resid = model.rhs(0.0, x0) - model.rest_derivative(x0)
    assert np.max(np.abs(resid)) < 1e-8
    assert sc.sync is not None and sc.sync.leader == "DG1"
    assert sc.sync.params.freq_tol_hz == 0.005  # our closing tolerance for the Chapter 4 cases
    assert sc.run.duration >= sc.sync.params.t_start + 15.0  # the synchronisation fits (9-13 s from 180 deg)


def theta_diff_at(sc, model, x0, t):
    """theta_g - theta_mg [rad] at time t, from the island's power-flow frequency (constant before the
    synchronisation): the MG-side angle turns at omega_b (omega - 1), the grid's at omega_b (f_g - 1)."""
    wb = sc.system.bases.omega_b
    th_mg = model.measurements(0.0, x0)["grid.theta_pcc"][0] + wb * (model.pf.omega - 1.0) * t
    th_g = sc.system.grid.theta[0] + wb * (sc.system.grid.f_pu[0] - 1.0) * t
    return float(wrap_angle(th_g - th_mg))


@pytest.mark.parametrize(
    "name, deg",
    [("ch4_two_dg_sync", 179.0), ("ch4_four_dg_sync", 179.0), ("ch4_lab", -150.0)],
)
def test_angle_when_the_synchronisation_starts(name, deg):
    """Table 4.2's initial angle of 180 deg (one degree short of the wrap) at "synchro"; the lab case
    starts just after a wrap (Fig. 4.14's "jump in the angle before 10 seconds"). The 69-bus case
    chooses no angle: it follows from the slip before the secondary restores 50 Hz."""
    sc = load_scenario(name)
    model = Model(sc.system)
    x0 = model.initial_state()
    assert math.degrees(theta_diff_at(sc, model, x0, sc.sync.params.t_start)) == pytest.approx(deg, abs=0.05)


def test_two_dg_is_table_4_2():
    sc = load_scenario("ch4_two_dg_sync")
    model = Model(sc.system)
    assert model.pf.omega * 50 == pytest.approx(49.5)  # omega*_1,0 = omega*_2,0 = 2 pi 49.5 rad/s
    assert sc.system.grid.f_pu[0] == 1.0
    assert sc.swarm.links.default.delay_s == 0.03  # Figs. 4.5a-d
    assert (sc.swarm.secondary.c_f, sc.swarm.secondary.c_v, sc.swarm.graph.pinning) == (30.0, 0.0, {})
    assert sc.system.gfr.m_d[0] / sc.system.bases.s_va == pytest.approx(5.33e-5)
    assert (sc.sync.params.k_ps, sc.sync.params.k_is) == (0.0155, 0.0062)


@pytest.mark.parametrize("name", ["ch4_four_dg_sync", "ch4_four_dg_sync_clip", "ch4_lab"])
def test_four_dg_is_table_4_3(name):
    sc = load_scenario(name)
    sw, p = sc.swarm, sc.sync.params
    assert (sw.secondary.c_f, sw.secondary.c_v, sw.graph.pinning) == (30.0, 0.0, {})  # no pinning, no v secondary
    assert sw.graph.edges == (("DG1", "DG2", 1.0), ("DG2", "DG3", 1.0), ("DG3", "DG4", 1.0))  # a_i(i-1) = 1
    link = sw.links.default
    assert link.delay_s + link.jitter_s / 2 == pytest.approx(3.2e-3)  # T_d (the lab's mean)
    assert (p.k_ps, p.k_is, p.k_pp_per_mp, p.k_ip_per_mp) == (0.0155, 0.0062, 0.1, 1.0)
    assert p.t_start == 10.0
    (step,) = p.setpoints
    assert step.dp_g_w == 4e3  # +1 kW for DG1, +4 kW for the microgrid
    assert p.clip_pu == (0.003 if name.endswith("clip") else None)  # (4.28)
    g = sc.system.gfr
    assert g.m_d[0] / sc.system.bases.s_va == pytest.approx(5.33e-5)


def test_four_dg_runs_below_50_hz_before_the_synchronisation():
    """Section 4.5.3: 2 pi 50 - m_P 2502 W = 313.66 rad/s, 49.92 Hz, with the Table 4.3 load (the lab
    case), a little less power (and a higher frequency) with Fig. 4.8's 10 kVAr at nominal impedance."""
    lab = Model(load_scenario("ch4_lab").system)
    assert lab.pf.omega * 50 == pytest.approx(49.920, abs=2e-3)
    assert lab.pf.gfr_p * 10 == pytest.approx(np.full(4, 2.502), abs=0.02)  # kW, Table 4.3
    fig48 = load_scenario("ch4_four_dg_sync")
    assert fig48.system.loads.q[0] == pytest.approx(1.0)  # 10 kVAr on 10 kVA
    assert 49.9 < Model(fig48.system).pf.omega * 50 < 49.95


def test_lab_delay_is_stochastic():
    link = load_scenario("ch4_lab").swarm.links.default
    assert link.jitter_s > 0 and link.delay_s > 0


def test_ieee69_is_section_4_7():
    sc = load_scenario("ieee69_sync")
    s, sw, p = sc.system, sc.swarm, sc.sync.params
    assert s.net.bus_ids[s.grid.bus[0]] == 33  # the controllable switch at bus 33
    assert sw.secondary.t_on == 10.0 and p.t_start == 30.0
    (step,) = p.setpoints
    assert (step.after_close_s, step.p_g_w) == (10.0, 5.25e6)
    assert sw.links.default.delay_s == 0.01
    assert sw.graph.pinning == {"DG1": 1.0} and sw.secondary.c_v == 1.0  # nominal frequency while islanded
    # the droop power flow, in phase with the grid at t = 0: the island slips at 49.9914 Hz until the
    # secondary restores 50 Hz from 10 s
    assert Model(s).pf.omega * 50 == pytest.approx(49.9914, abs=1e-4) and s.grid.theta[0] == 0.0
    assert s.gfr.m_d[0] / s.bases.s_va == pytest.approx(1e-9)


def test_ch4_files_cite_the_thesis_not_the_spec():
    for name in NEW + ["ch4_two_dg", "ch4_four_dg"]:
        text = (SCENARIO_DIR / f"{name}.toml").read_text().lower()
        assert "spec" not in text and "[r]" not in text, name


@pytest.mark.slow
@pytest.mark.extended
def test_fig_4_8_sequence_in_the_reference_run():
    """Fig. 4.8 as the in-process reference runs it: below 50 Hz before "synchro" (10 s), "Close 1" at
    about 20 s with a negligible P transient, the clipped PI (4.28) closing later ("Close 2"; with our
    closing tolerance of 0.005 Hz, see docs/resync.md), and the
    +1 kW step of DG1 giving +4 kW for the microgrid, shared equally."""
    from gridswarm.app.reference import run_reference

    closes = {}
    for name in ("ch4_four_dg_sync", "ch4_four_dg_sync_clip"):
        sc = load_scenario(name)
        ref = run_reference(sc, 25.0 if name.endswith("clip") else 32.0)
        t = np.array([p.t for p in ref.pcc])
        closed = np.array([p.closed for p in ref.pcc])
        assert closed.any()
        closes[name] = t[np.argmax(closed)]
        p = np.array([[m.p_f for m in ms] for ms in ref.meas]) * sc.system.bases.s_va
        tm = np.array([ms[0].t for ms in ref.meas])
        k = np.searchsorted(tm, closes[name])
        # within 1 s of the close: "negligible" for Close 1 (ours 64 W per converter); the clipped case
        # closes with more of the 2 deg window used up (ours 0.31 kW)
        assert np.max(np.abs(p[k : k + 2500] - p[k - 1])) < (400.0 if name.endswith("clip") else 100.0)
        if name == "ch4_four_dg_sync":
            f = np.array([ms[0].freq for ms in ref.meas]) * 50
            assert f[np.searchsorted(tm, 9.9)] == pytest.approx(49.92, abs=0.01)
            dp = p[-1] - p[np.searchsorted(tm, closes[name] + 4.9)]
            assert dp == pytest.approx(np.full(4, 1e3), abs=30.0)  # +1 kW each, +4 kW in all
    assert 18.0 < closes["ch4_four_dg_sync"] < 22.0
    assert closes["ch4_four_dg_sync_clip"] > closes["ch4_four_dg_sync"] + 1.0
