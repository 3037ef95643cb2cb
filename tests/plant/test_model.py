"""Model assembly, state count, initialisation from the power flow, flat runs."""

import numpy as np
import pytest

from gridswarm.plant.levels import reduced, with_levels
from gridswarm.plant.model import Model
from gridswarm.plant.simulate import simulate
from gridswarm.scenario import SCENARIO_DIR, load_scenario


def test_ieee69_has_the_thesis_state_count(ieee69_model):
    names = ieee69_model.state_names()
    assert len(names) == 337  # 7 x 15 + 68 x 2 + 48 x 2 (Table 3.7)
    per_dg = [n for n in names if n.startswith("DG3/")]
    assert len(per_dg) == 15  # 13 converter states + the L_c current pair
    assert sum(n.endswith("/id") or n.endswith("/iq") for n in names) == 2 * (68 + 48)


def test_initial_state_has_the_operating_point_of_table_c1(ieee69_model):
    """The instantaneous powers at the initial state (capacitor voltages times coupling currents from
    the network solution) are Table C.1's P_i = 532.54 kW, Q_i = 374.82 kVAr, equal for the seven
    DGs (our loads, sized at the nominal voltage, draw 0.5 % less active power); the power filters
    are at rest and the frame angles do not move (omega = 1 pu, the secondary steady state)."""
    m = ieee69_model
    x0 = m.initial_state()
    meas = m.measurements(0.0, x0)
    kw = m.bases.s_va / 1e3
    np.testing.assert_allclose(meas["p"] * kw, 532.54, rtol=6e-3)
    np.testing.assert_allclose(meas["q"] * kw, 374.82, rtol=1e-3)
    assert np.ptp(meas["p"]) < 1e-9 and np.ptp(meas["q"]) < 1e-9
    np.testing.assert_allclose(meas["p"], meas["p_f"], atol=1e-10)  # filters at rest
    np.testing.assert_allclose(meas["q"], meas["q_f"], atol=1e-10)
    theta = [k for k, name in enumerate(m.state_names()) if name.endswith("/theta")]
    assert len(theta) == 7 and np.max(np.abs(m.rhs(0.0, x0)[theta])) < 1e-9


@pytest.mark.parametrize(
    "levels",
    [dict(), dict(lines="static", loads="static"), "reduced", dict(gfr="static_cc"), dict(gfr="full", lpf=False)],
)
def test_initial_derivatives_vanish(ieee69, levels):
    system = reduced(ieee69.system) if levels == "reduced" else with_levels(ieee69.system, **levels)
    m = Model(system)
    f = m.rhs(0.0, m.initial_state())
    # Round-off floor: omega_b / L of the shortest line (~1.4e7 1/s) times eps on the bus voltages.
    assert np.max(np.abs(f)) < 1e-8


@pytest.mark.parametrize("path", sorted(SCENARIO_DIR.glob("*.toml")), ids=lambda p: p.stem)
def test_every_shipped_scenario_starts_at_rest(path):
    sc = load_scenario(path)
    if sc.system is None:
        pytest.skip("a scenario without an electrical network")
    m = Model(sc.system)
    x0 = m.initial_state()
    f = m.rhs(0.0, x0) - m.rest_derivative(x0)  # a droop power flow below 1 pu rotates rigidly
    # With VFlexP's 1e-6 pu tiny shunts (App. A cases) dv/dt = omega_b / C (3e8 1/s) times the current
    # mismatch at the bus: judge those states by the current mismatch (C / omega_b) dv/dt instead.
    caps = np.r_[m.layout.buscap_slice]
    assert np.max(np.abs(np.delete(f, caps)), initial=0.0) < 1e-7
    mismatch = np.abs(f[caps]) * m.bus_c[m.layout.buscap_nodes].repeat(2) / m.omega_b
    assert np.max(mismatch, initial=0.0) < 1e-8


def test_the_polish_is_kept_only_where_it_lowers_the_residual_and_is_affordable(ieee69, monkeypatch):
    """On the 69-bus case the Newton polish lowers the largest state residual; above
    POLISH_MAX_STATES it is skipped: the power-flow state as it is, no dense Jacobian (whose step
    at 690 buses cost about 13 s)."""
    from gridswarm.plant import initial

    m = Model(ieee69.system)
    raw, polished = m.initial_state(polish=False), m.initial_state()
    rest = lambda x: np.max(np.abs(m.rhs(0.0, x) - m.rest_derivative(x)))
    assert rest(polished) < rest(raw)
    monkeypatch.setattr(initial, "POLISH_MAX_STATES", m.n - 1)
    monkeypatch.setattr(Model, "jacobian", lambda *a: pytest.fail("a dense Jacobian above the limit"))
    assert np.array_equal(m.initial_state(), raw)


def test_ten_second_run_stays_flat(ieee69_model):
    m = ieee69_model
    x0 = m.initial_state()
    tr = simulate(m, 10.0, 2e-4, "emt", record_every=500)
    assert np.max(np.abs(tr.x - x0)) < 1e-9
    assert np.max(np.abs(tr.outputs["freq"] - 1.0)) < 1e-12
