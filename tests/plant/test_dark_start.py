"""What the plant provides for the distributed black start of Chapter 6: the dark start (the plan's
line switches open, every converter off with its PCC breaker open), the DG's own contactor as a
plant service (forced onto a dead bus, else only in synchronism), the measurements on both sides of
the contactor (theta_o, theta_pcc, pcc_closed), powered() and the [plant] set-point ranges."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gridswarm.plant.core import Command, PlantCore
from gridswarm.plant.events import Breaker
from gridswarm.plant.linear.statespace import linearize
from gridswarm.plant.model import Model
from gridswarm.scenario import SCENARIO_DIR, ScenarioError, load_scenario

PLAN = ["10-11", "20-21", "30-31", "40-41", "8-51", "60-61"]  # Table 6.3


@pytest.fixture(scope="module")
def bs():
    return load_scenario("blackstart_ieee69")


def _core(bs) -> PlantCore:
    return PlantCore(bs.system, [], bs.run.step, "emt", bs.swarm.plant)


def _run(core: PlantCore, n: int, w: np.ndarray, e: np.ndarray) -> None:
    """n control periods with the set points (omega*, E*) [pu] sent as the agents would."""
    for _ in range(n):
        cmds = [Command(dg, core.k, float(w[i]), float(e[i])) for i, dg in enumerate(core.names)]
        for c in cmds:
            assert core.check(c.dg, c, lockstep=True) is None
        core.apply_setpoints(cmds)
        core.advance()


def _energise(bs, ramp_s: float = 1.0):
    """The initial segment of Table 6.3: 10-11 and 20-21 closed dead, the leader's forced close, then
    its voltage ramp E* 0 -> 1 pu, then 1 s at rest. Returns (core, omega*, E*)."""
    core = _core(bs)
    for sw in ("10-11", "20-21"):
        core.operate(Breaker(sw, closed=True))
    assert core.contactor("DG1", True, forced=True) is None
    w, e = np.ones(7), np.zeros(7)
    n = int(round(ramp_s / core.settings.period_s))
    for k in range(n):
        e[0] = (k + 1) / n
        _run(core, 1, w, e)
    _run(core, 100, w, e)
    return core, w, e


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _synchronise(core: PlantCore, dg: str, w, e, eps_rad=1e-3, eps_v=1e-3):
    """A follower started by hand: E* ramped to |v_pcc| over 1 s, then PIs on the angle and voltage
    differences across its open contactor ((6.4)-(6.5)) until both stay small for 0.5 s."""
    i, T, wb = core.names.index(dg), core.settings.period_s, core.model.omega_b
    v0 = float(core.readings().v_pcc[i])
    for k in range(100):
        e[i] = v0 * (k + 1) / 100
        _run(core, 1, w, e)
    iw = iv = held = 0.0
    for _ in range(3000):
        r = core.readings()
        dth, dv = _wrap(r.theta_pcc[i] - r.theta_o[i]), r.v_pcc[i] - r.v[i]
        held = held + T if abs(dth) < eps_rad and abs(dv) < eps_v else 0.0
        if held >= 0.5 - 1e-9:
            w[i], e[i] = 1.0 + iw / wb, v0 + iv  # the integrators stay in force: bumpless
            return
        iw += 1.0 * dth * T
        iv += 5.0 * dv * T
        w[i], e[i] = 1.0 + (2.0 * dth + iw) / wb, v0 + 0.5 * dv + iv
        _run(core, 1, w, e)
    raise AssertionError(f"{dg} did not synchronise")


def test_the_dark_case_starts_at_rest_and_stays_dark(bs):
    s = bs.system
    names = s.net.br_names
    assert [nm for nm, c in zip(names, s.net.br_closed) if not c] == [nm for nm in names if nm in PLAN]
    assert not s.gfr.pcc_closed.any()
    m = Model(s)
    assert m.pf.converged and np.all(m.pf.v_bus == 0) and np.all(m.pf.gfr_v_o == 0)
    x = m.initial_state()
    names = m.state_names()
    held = [k for k, nm in enumerate(names) if nm.endswith("/w*")]
    angle = [k for k, nm in enumerate(names) if nm.endswith("/theta")]
    np.testing.assert_array_equal(x[held], 1.0)  # omega* = 1 pu
    np.testing.assert_array_equal(x[angle], s.gfr.theta_set)  # an off converter keeps the angle it is given
    assert np.all(np.delete(x, held + angle) == 0.0)  # every other state zero
    assert np.max(np.abs(m.rhs(0.0, x))) == 0.0
    v, i_br, _ = m.network_solution(0.0, x)
    assert np.all(v == 0) and np.all(i_br == 0)
    meas = m.measurements(0.0, x)
    assert np.all(meas["e_star"] == 0) and np.all(meas["v"] == 0) and not meas["pcc_closed"].any()

    core = _core(bs)
    core.advance()
    x1 = core.solver.state()
    for _ in range(99):
        core.advance()
    np.testing.assert_array_equal(core.solver.state(), x1)  # no event: 1 s and nothing moves
    np.testing.assert_array_equal(x1, x)
    r = core.readings()
    for k in ("v", "v_pcc", "p_f", "q_f", "e_star"):
        assert np.all(getattr(r, k) == 0), k
    assert not r.pcc_closed.any() and not core.powered(0.0).any()


def test_e_star_from_zero_needs_the_scenario_range(bs):
    c = Command("DG1", 0, 1.0, 0.0)
    assert _core(bs).check("DG1", c, lockstep=True) is None
    ieee = load_scenario("ieee69")
    assert ieee.swarm.plant.e_star_range == (0.8, 1.2)
    core = PlantCore(ieee.system, [], ieee.run.step, "emt", ieee.swarm.plant)
    assert "outside (0.8, 1.2)" in core.check("DG1", c, lockstep=True)


def test_forced_close_only_onto_a_dead_bus_and_never_twice(bs):
    core = _core(bs)
    why = core.contactor("DG1", True)  # no forced flag: a dead bus cannot be synchronised to
    assert why is not None and "not energised" in why and not core.breaker_closed("DG1")
    assert core.contactor("DG1", True, forced=True) is None
    assert core.breaker_closed("DG1") and core.readings().pcc_closed.tolist() == [True] + [False] * 6
    assert core.contactor("DG1", True, forced=True) == "DG1: contactor already closed"
    assert core.contactor("DG9", True) == "no grid-forming converter named 'DG9'"

    core, w, e = _energise(bs)
    r = core.readings()
    assert r.v_pcc[1] > 0.9 and r.v[1] == 0.0  # DG2's PCC is live, its converter is off
    why = core.contactor("DG2", True, forced=True)
    assert why is not None and "PCC is live" in why and not core.breaker_closed("DG2")
    # opening, and opening again
    assert core.contactor("DG1", False) is None and not core.breaker_closed("DG1")
    assert core.contactor("DG1", False) == "DG1: contactor already open"


def test_the_converter_is_a_quiet_source_until_its_voltage_is_raised(bs):
    core, w, e = _energise(bs)
    r = core.readings()
    # the leader's own voltage rose with its ramp and energised the initial segment of Table 6.3:
    # sections A (1-10, 28-30, 36-40, 47-50, 53-60), B (11-20, 66-69) and C (21-27)
    assert 0.98 < r.v[0] < 1.0 and 0.97 < r.v_pcc[0] < r.v[0]
    bus, v = core.profile()
    live = {int(b) for b in bus[v > 0.9]}
    sections = [(1, 27), (28, 30), (36, 40), (47, 50), (53, 60), (66, 69)]
    assert live == {b for lo, hi in sections for b in range(lo, hi + 1)}
    assert np.all(v[v <= 0.9] == 0)
    # the followers are off: v_o = 0 exactly behind their open contactors, whatever their PCC does
    np.testing.assert_array_equal(r.v[1:], 0.0)
    assert r.p_f[0] > 0.6  # DG1 carries the segment, ~2 MW (Section 5.5)


@pytest.mark.slow
def test_normal_close_is_refused_out_of_sync_and_accepted_in_sync(bs):
    core, w, e = _energise(bs)
    i = 1
    e[i] = float(core.readings().v_pcc[i])  # DG2 at the PCC voltage, but at its own angle
    _run(core, 100, w, e)
    r = core.readings()
    assert abs(r.v[i] - r.v_pcc[i]) < 0.01 and abs(_wrap(r.theta_pcc[i] - r.theta_o[i])) > 0.1
    why = core.contactor("DG2", True)
    assert why is not None and "out of synchronism" in why and not core.breaker_closed("DG2")

    _synchronise(core, "DG2", w, e)
    r0 = core.readings()
    assert core.contactor("DG2", True) is None and core.breaker_closed("DG2")
    assert core.contactor("DG2", True) == "DG2: contactor already closed"
    peak = 0.0
    for _ in range(10):  # the first 100 ms, sampled every integration step
        cmds = [Command(dg, core.k, float(w[k]), float(e[k])) for k, dg in enumerate(core.names)]
        core.apply_setpoints(cmds)
        rec = core.solver.advance(core.per_period, 1)
        core.k += 1
        for t, x in zip(rec.t, rec.x):
            peak = max(peak, abs(core.model.measurements(t, x)["p"][i]))
    assert peak < 0.02  # [pu]: a small transient (60 kW on 3 MVA)
    _run(core, 200, w, e)
    r = core.readings()
    assert abs(r.p_f[i]) < 0.01 and abs(r.v_pcc[i] - r0.v_pcc[i]) < 0.005
    assert r.pcc_closed[:2].all() and not r.pcc_closed[2:].any()
    # the state is still consistent with the model's equations after the switching: the currents
    # turn at the droop slip omega_b (omega - 1) (rad/s), no branch is out of KCL by its omega_b / L
    x = core.solver.state()
    br = core.model.layout.branch_slice
    slip = core.model.omega_b * abs(r.freq[0] - 1.0)
    rate = np.abs(core.model.rhs(core.t, x)[br]) / np.max(np.abs(x[br]))
    assert rate.max() < 2 * slip


def test_theta_o_is_the_converter_voltage_in_the_common_frame(ieee69):
    """At the steady state of the connected 69-bus case: theta_o is the angle of the power flow's
    capacitor voltage (the PC node), theta_pcc that of its bus; and the model's own network solution
    closes the coupling branch v_o = v_pcc + (R_c + j L_c) i_o between them."""
    m = Model(ieee69.system)
    core = PlantCore(ieee69.system, [], ieee69.run.step, "emt", ieee69.swarm.plant)
    for _ in range(10):
        core.advance()
    r = core.readings()
    pf = core.model.pf
    np.testing.assert_allclose(r.theta_o, np.angle(pf.gfr_v_o), atol=1e-7)
    np.testing.assert_allclose(r.theta_pcc, np.angle(pf.v_bus[ieee69.system.gfr.bus]), atol=1e-7)
    assert np.min(np.abs(r.theta_o - r.theta_pcc)) > 1e-4  # the L_c drop: not the same angle
    v, i_br, _ = m.network_solution(core.t, core.solver.state())
    g = m.gfr
    v_o = v[g.p.bus] + (g.p.r_c + 1j * g.p.l_c) * i_br[g.branches]
    np.testing.assert_allclose(r.theta_o, np.angle(v_o), atol=1e-7)
    meas = m.measurements(core.t, core.solver.state())
    np.testing.assert_allclose(meas["theta_o"], r.theta_o, atol=1e-9)
    assert meas["pcc_closed"].all() and r.pcc_closed.all()


def test_theta_o_tangent_matches_finite_differences():
    m = Model(load_scenario("ch3_case1").system)
    x = m.initial_state()
    x = x + 1e-4 * np.random.default_rng(1).standard_normal(x.size)
    _, _, C, _, _, yn = linearize(m, 0.0, x, inputs=("w_star",), outputs=("theta_o",))
    assert yn == [f"{nm}/theta_o" for nm in m.gfr.names]
    Cf = np.empty_like(C)
    for k in range(m.n):
        d = np.zeros(m.n)
        d[k] = 1e-6 * max(1.0, abs(x[k]))
        Cf[:, k] = (m.measurements(0.0, x + d)["theta_o"] - m.measurements(0.0, x - d)["theta_o"]) / (2 * d[k])
    assert np.abs(C).max() >= 0.5
    np.testing.assert_allclose(C, Cf, rtol=0, atol=1e-6 * np.abs(C).max())


def test_powered_follows_the_switches(bs):
    core, w, e = _energise(bs, ramp_s=0.5)
    assert core.powered(0.5).tolist() == [True, True, True, False, False, False, False]
    core.operate(Breaker("30-31", closed=True))
    _run(core, 20, w, e)
    assert core.powered(0.5).tolist() == [True] * 4 + [False] * 3
    core.operate(Breaker("10-11", closed=False))  # sections B and C (DG2, DG3) are behind it
    _run(core, 20, w, e)
    assert core.powered(0.5).tolist() == [True, False, False, True, False, False, False]
    assert core.powered(1.5).sum() == 0


def _write(tmp_path, body: str, base: str = "blackstart_ieee69.toml"):
    p = tmp_path / "case.toml"
    p.write_text(f'extends = "{SCENARIO_DIR / base}"\n{body}')
    return p


@pytest.mark.parametrize(
    "body, line, text",
    [
        ("[plant]\nperiod_s = 0.01\ne_star_range = [1.2, 0.8]\n", 4, "lo must be below hi"),
        ("[plant]\ne_star_range = [-0.1, 1.2]\n", 3, "lo must be >= 0"),
        ("[plant]\nomega_star_range = [0.0, 1.05]\n", 3, "lo must be > 0"),
        ("[plant]\ne_star_range = 0.5\n", 3, "must be [lo, hi]"),
        ("[plant]\ne_star_range = [0.0, 1.2, 1.3]\n", 3, "must be [lo, hi]"),
        ('[plant]\nomega_star_range = [0.9, "1.1"]\n', 3, "must be [lo, hi]"),
        ("[plant]\ne_star_range = [0.0, nan]\n", 3, "must be [lo, hi]"),
        ("[plant]\ncontactor_dead_pu = 0.6\n", 3, "must be below contactor_live_pu"),
        ("[plant]\ncontactor_sync_pu = 0.0\n", 3, "contactor_sync_pu must be > 0"),
        ('[network]\nopen = ["10-12"]\n', 3, "'10-12' is not a line of the network"),
        ('[network]\nopen = ["11-10"]\n', 3, "(the line is named 10-11)"),
        ('[network]\nopen = ["10-11", "10-11"]\n', 3, "listed twice"),
        ('[network]\nopen = "10-11"\n', 3, "key 'open' must be list"),
        ("[network]\nopen = [10]\n", 3, "must list line names"),
    ],
)
def test_bad_plant_ranges_and_open_lines_name_file_and_line(tmp_path, body, line, text):
    p = _write(tmp_path, body)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}:{line}: ") and text in msg, msg


def test_good_ranges_and_open_lines(tmp_path):
    p = _write(
        tmp_path,
        '[network]\nopen = ["3-4"]\n[plant]\nomega_star_range = [0.9, 1.1]\ne_star_range = [0, 1.3]\n'
        "contactor_sync_pu = 0.02\n",
        base="ieee69.toml",
    )
    sc = load_scenario(p)
    assert sc.swarm.plant.omega_star_range == (0.9, 1.1) and sc.swarm.plant.e_star_range == (0.0, 1.3)
    assert sc.swarm.plant.contactor_sync_pu == 0.02 and sc.swarm.plant.contactor_dead_pu == 0.1
    open_now = [nm for nm, c in zip(sc.system.net.br_names, sc.system.net.br_closed) if not c]
    assert open_now == ["3-4"]  # this file's list replaces the base's
