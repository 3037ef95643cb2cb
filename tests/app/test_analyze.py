"""Small-signal analysis of scenarios: the closed loop with the consensus laws, relevance, delays."""

import dataclasses

import numpy as np
import pytest

from gridswarm.app.analyze import kcl_basis, linear_model, report, restricted_modes
from gridswarm.app.closed_loop import critical_delay, max_real
from gridswarm.app.reference import run_reference
from gridswarm.plant.linear.relevance import relevance_on_subspace
from gridswarm.plant.linear.statespace import linearize
from gridswarm.scenario import LinkParams, Links, load_scenario, resolve_scenario

# Table 3.3 (case 1, no time-scale separation): the eight states "Rel." keeps.
TABLE_3_3_REL = {"DG2/theta", "DG2/E*", "DG2/w*", "DG1/Pf", "DG2/PIvd", "DG2/PIid", "DG1/w*", "DG1/E*"}


def test_chapter3_case1_closed_loop_and_relevance():
    build, model = linear_model("ch3_case1")
    lin = build()
    assert lin.A.shape == (44, 44)  # 2 x 14 + DG2/theta + line, loads (6) + 9 Pade states (Table 3.3)
    assert sum(name.startswith("Delay-") for name in lin.state_names) == 9
    N = kcl_basis(model, lin.A.shape[0])
    assert lin.A.shape[0] - N.shape[1] == 4  # KCL at the two buses (d, q): constants of the motion
    assert np.all(restricted_modes(lin.A, N, lin.state_names).lam.real < 0)
    r = relevance_on_subspace(lin.A, lin.B, lin.C, N, lin.D, names=lin.state_names)
    ranking = [s for s, _ in r.ranking()]
    assert ranking[0] == "DG2/theta" and r.rc_max.max() == 1.0  # the thesis's most relevant state
    # Inputs here are the two references only (the thesis adds an unspecified load disturbance, spec 03 A7):
    # the top eight share six states with the thesis's "Rel." selection.
    assert len(TABLE_3_3_REL & set(ranking[:8])) >= 6
    assert np.isclose(r.rc_sum.sum(), 1.0)


def test_report_json_contract():
    rep = report("ch3_case1", eig=True, participation=True, rel=True)
    e = rep["eigenvalues"][0]
    assert set(e) >= {"re", "im", "freq_hz", "damping", "dominant_states"} and len(e["dominant_states"]) == 3
    assert [d["damping"] for d in rep["eigenvalues"]] == sorted(d["damping"] for d in rep["eigenvalues"])
    r = rep["relevance"][0]
    assert set(r) >= {"state", "element", "rc_max", "rc_sum"} and r["state"] == "DG2/theta" and r["element"] == "frame"
    assert rep["critical_delay_s"] is None


@pytest.fixture(scope="module")
def ieee69():
    return linear_model("default")


def test_69_bus_critical_delay(ieee69):
    """The thesis finds about 60 ms (Fig. 2.22) on its model; with the Table C.1 gains (c_f = c_v = 1) and
    the chain graph our closed loop loses stability near 0.7 s, on a 0.35 rad/s consensus mode."""
    build, model = ieee69
    n = build(0.0).A.shape[0]
    assert n == 336  # 337 less the reference converter's angle (device frame)
    T_c = critical_delay(lambda T: _restricted(build, model, T), np.arange(0.3, 1.01, 0.1), tol=1e-3)
    assert 0.6 < T_c < 0.8
    A = _restricted(build, model, T_c + 0.01).A
    lam = np.linalg.eigvals(A)
    top = lam[np.argmax(lam.real)]
    assert 0.2 < abs(top.imag) < 0.5


@pytest.mark.slow
@pytest.mark.extended
def test_69_bus_critical_delay_falls_to_the_thesis_value_with_faster_loops():
    """c_f = c_v = 7.5 puts the critical delay at the thesis's ~60 ms (scenario fig2_22_gain_7p5), on a
    0.3 Hz mode; the non-linear reference runs decay at 50 ms and grow at 75 ms (Fig. 2.22's pair)."""
    build, model = linear_model("fig2_22_gain_7p5")
    T_c = critical_delay(lambda T: _restricted(build, model, T), np.arange(0.02, 0.12, 0.02), tol=1e-3)
    assert 0.055 < T_c < 0.07
    assert _growth(load_scenario("fig2_22_gain_7p5"), (0.05, 0.075)) == [False, True]


def _growth(sc, delays, duration=200.0):
    """Whether the frequency oscillation of a reference run grows, for each link delay [s]: its peak
    after 150 s against its peak in 50-100 s (the load step at 2 s excites it)."""
    grows = []
    for T in delays:
        swarm = dataclasses.replace(sc.swarm, links=Links(LinkParams(delay_s=T)))
        ref = run_reference(dataclasses.replace(sc, swarm=swarm), duration)
        t = np.array([ms[0].t for ms in ref.meas])
        dev = np.array([max(abs(m.freq - 1.0) for m in ms) for ms in ref.meas])
        grows.append(bool(dev[t >= 150].max() > dev[(t >= 50) & (t < 100)].max()))
    return grows


def _restricted(build, model, T):
    lin = build(T)
    N = kcl_basis(model, lin.A.shape[0])
    return dataclasses.replace(lin, A=N.T @ lin.A @ N)


@pytest.mark.slow
@pytest.mark.extended
def test_nonlinear_runs_either_side_of_the_critical_delay(ieee69):
    """The lockstep-equivalent reference run: the slow oscillation decays at 0.6 s and grows at 0.8 s."""
    build, model = ieee69
    assert max_real(_restricted(build, model, 0.6).A) < 0 < max_real(_restricted(build, model, 0.8).A)
    assert _growth(load_scenario("default"), (0.6, 0.8)) == [False, True]


def test_levels_from_relevance():
    from gridswarm.plant.levels import levels_from_relevance

    groups = {
        "omega*": 1.0,
        "E*": 0.4,
        "frame": 0.2,
        "LPFP": 2e-3,
        "LPFQ": 1e-3,
        "Lc": 3e-4,
        "VC": 1e-4,
        "CC": 9e-5,
        "Lines": 7e-5,
        "Lf": 4e-5,
        "Cf": 3e-5,
        "Loads": 8e-6,
    }
    assert levels_from_relevance(groups, 1e-3) == dict(lines="static", loads="static", lc="static", gfr="ideal")
    assert levels_from_relevance(groups, 1e-4) == dict(lines="static", loads="static", gfr="static_cc")
    assert levels_from_relevance(groups, 1e-6) == {}
    slow_vsc1 = dict(groups, VC=0.4, Cf=0.4, CC=0.2, Lf=0.05)
    per = levels_from_relevance(slow_vsc1, 1e-3, {"DG1": slow_vsc1, "DG2": groups})
    assert per == dict(lines="static", loads="static", lc="static", gfr={"DG1": "full", "DG2": "ideal"})
    assert levels_from_relevance(groups, 1e-3, {"DG1": groups, "DG2": groups})["gfr"] == "ideal"


@pytest.mark.slow
def test_reduction_chosen_from_the_relevance_report_69_bus():
    """Every element type below RC 1e-3 made algebraic: the reduced model follows the full one's load
    step within a stated error, on the fast Kron-reduced solver (its speed is a benchmark, not a test)."""
    rep = report("default", eig=False, participation=False, rel=True, reduce=1e-3)
    assert rep["eigenvalues"] == [] and rep["critical_delay_s"] is None  # the contract's keys, not asked
    red = rep["reduction"]
    assert red["levels"]["gfr"] == "ideal" and red["states_reduced"] == 35 and red["states_full"] == 337
    assert red["freq_error_rel"] < 0.2 and red["p_error_pu"] < 1e-2  # measured: 9.7 %, 3.7e-3 pu
    # past the switching transient (50 ms) the slow response is what the reduction keeps: 2.3 %, 8.9e-4 pu
    assert red["freq_error_slow_rel"] < 0.05 and red["p_error_slow_pu"] < 2e-3
    assert red["solver_full"] == "emt" and red["solver_reduced"] == "reduced" and red["step_reduced_s"] == 1e-3


def test_chapter3_case1_with_time_scale_separation_selects_the_thesis_states():
    """Table 3.4: all three methods keep the same nine states (secondary control, power filters, the
    follower's frame); our relevance ranking selects exactly these nine, with a gap to the tenth."""
    table_3_4 = {"DG1/w*", "DG2/w*", "DG1/E*", "DG2/E*", "DG1/Pf", "DG2/Pf", "DG1/Qf", "DG2/Qf", "DG2/theta"}
    build, model = linear_model("ch3_case1_separated")
    lin = build()
    r = relevance_on_subspace(lin.A, lin.B, lin.C, kcl_basis(model, lin.A.shape[0]), lin.D, names=lin.state_names)
    ranking = r.ranking()
    assert {s for s, _ in ranking[:9]} == table_3_4
    assert ranking[9][1] < 0.1 * ranking[8][1]  # measured 0.0083 after 0.26 (thesis: 0.044 after 0.18)


@pytest.mark.parametrize(
    "case, expected_hz",
    [
        ("appA_case1", [-0.03415, -0.0496 + 50j, -2020.27 + 50j]),
        ("appA_case2", [-0.03043, -0.06319 + 50j, -113.0 + 50j]),
    ],
)
def test_appendix_a_eigenvalues_from_the_exact_linearisation(case, expected_hz):
    """Tables A.3 / A.4 (spec A B1, B2): the physical modes of the exact A, in Hz."""
    from gridswarm.plant.model import Model

    m = Model(load_scenario(resolve_scenario(case)).system)
    lam = np.linalg.eigvals(m.jacobian(0.0, m.initial_state())) / (2 * np.pi)
    for e in expected_hz:
        assert np.min(np.abs(lam - e) / abs(e)) < 0.02


def _relevance_69(scenario: str = "ieee69"):
    """RC of the 69-bus closed loop as in section 3.6: T_d = 0 (Table C.1), inputs the references and
    the bus injections available, outputs frequency, voltage, P, Q of every converter."""
    from gridswarm.app.closed_loop import closed_loop
    from gridswarm.plant.model import Model

    sc = load_scenario(resolve_scenario(scenario))
    g = sc.system.gfr
    m = Model(dataclasses.replace(sc.system, frame="device"))
    A, B, C, D, un, yn = linearize(m, 0.0, m.initial_state())
    lin = closed_loop(
        A, C, m.state_names(), yn, sc.swarm, g.m_p, g.n_q, delay_s=0.0, B=B, D=D, input_names=un, references=True
    )
    return relevance_on_subspace(
        lin.A, lin.B, lin.C, kcl_basis(m, lin.A.shape[0]), lin.D, names=lin.state_names
    ).ranking()


@pytest.mark.slow
def test_69_bus_rc_informed_model_keeps_what_the_conventional_one_loses():
    """Section 3.6.2, Fig. 3.19 (scenario fig3_19_slow_vsc1: VSC1's voltage loop at 0.01 K, load 61
    disconnected at 0.5 s). The relevance report at 1e-3 keeps VSC1's VC, CC, C_f and L_f and makes
    the other converters ideal sources (43 states): it follows the full 337-state model, while the
    conventional reduction (every converter ideal, 35 states) misses VSC1's slow voltage dynamics."""
    from gridswarm.app.analyze import compare_levels

    red = report("fig3_19_slow_vsc1", eig=False, participation=False, rel=True, reduce=1e-3)["reduction"]
    assert red["levels"]["gfr"] == {"DG1": "full"} | {f"DG{i}": "ideal" for i in range(2, 8)}
    assert red["states_reduced"] == 43 and red["solver_reduced"] == "emt"  # mixed levels on the EMT kernel
    sc = load_scenario(resolve_scenario("fig3_19_slow_vsc1"))
    conventional = compare_levels(sc.system, dict(red["levels"], gfr="ideal"), sc.events, 2.0, sc.run.step)
    assert conventional["states_reduced"] == 35
    # measured: 0.24 % against 4.1 % of the frequency excursion past the switching transient
    assert red["freq_error_slow_rel"] < 0.01 and conventional["freq_error_slow_rel"] > 0.02


def test_69_bus_relevance_keeps_secondary_and_frame_states():
    """Section 3.6.1: the secondary control and frame states dominate; a large gap after the 20th
    state, so 20 of 337 are kept (here: 7 omega*, 7 E*, the 6 follower frames)."""
    ranking = _relevance_69()
    top20 = {s.split("/")[1] for s, _ in ranking[:20]}
    assert top20 == {"w*", "E*", "theta"} and len(ranking) == 336
    assert ranking[20][1] < ranking[19][1] / 5  # measured 0.0022 after 0.0155


def test_69_bus_slow_voltage_loop_of_vsc1_becomes_relevant():
    """Section 3.6.2, (3.17): slowing VSC1's voltage PI makes its VC and CC states relevant. The thesis
    uses 0.005 K; our model is already unstable there (0.26 +- j5.1 1/s), so 0.01 K, which is lightly
    damped (-0.034 1/s), shows the effect."""
    ranking = _relevance_69("fig3_19_slow_vsc1")
    rank = {s: i for i, (s, _) in enumerate(ranking)}
    assert max(rank[f"DG1/{x}"] for x in ("PIvd", "PIvq", "PIid", "PIiq")) < 20
    assert min(rank[f"DG2/{x}"] for x in ("PIvd", "PIvq", "PIid", "PIiq")) > 40


def test_chapter3_case2_coi_frequency_relevance_selects_table_3_6_case_3():
    """Ten GFr in a chain (268 states with the 1 ms Pade links): with the COI frequency as the only
    output and the leader's frequency set point as the only input, the 26 most relevant states are
    the 9 follower frames, the 10 omega* and the P_f of every DG except DG7, DG8 and DG9, exactly the
    thesis's 26-state model (Table 3.6, case 3), and DG10's frame ranks first (RC 1) as there."""
    rep = report("ch3_case2", eig=False, participation=False, rel=True, inputs=["omega_ref"], outputs=["coi"])
    assert rep["states"] == 268
    assert rep["relevance_inputs"] == ["omega_ref"] and rep["relevance_outputs"] == ["coi/freq"]
    ranking = [d["state"] for d in rep["relevance"]]
    expected = (
        {f"DG{i}/theta" for i in range(2, 11)}
        | {f"DG{i}/w*" for i in range(1, 11)}
        | {f"DG{i}/Pf" for i in (1, 2, 3, 4, 5, 6, 10)}
    )
    assert set(ranking[:26]) == expected and ranking[0] == "DG10/theta"


def test_report_input_and_output_selection():
    rep = report(
        "ch3_case1", eig=False, participation=False, rel=True, inputs=["load", "v_ref"], outputs=["p", "DG1/freq"]
    )
    assert rep["relevance_inputs"] == ["L1/scale", "L2/scale", "v_ref"]
    assert rep["relevance_outputs"] == ["DG1/p", "DG2/p", "DG1/freq"]
    # single names of a group that is linearised only on demand
    rep = report("ch3_case1", eig=False, participation=False, rel=True, inputs=["L2/scale"], outputs=["DG2/theta_pcc"])
    assert rep["relevance_inputs"] == ["L2/scale"] and rep["relevance_outputs"] == ["DG2/theta_pcc"]
    assert rep["relevance"][0]["rc_max"] == 1.0
    for bad in (dict(inputs=["bogus"]), dict(outputs=["nothing"])):
        with pytest.raises(ValueError, match="bogus|nothing"):
            report("ch3_case1", eig=False, participation=False, rel=True, **bad)


def test_eigenvalue_sensitivity_to_a_plant_parameter():
    """d lambda / d K_IV of DG1 (the parameter of the Fig. A.12 sweep) on the chapter 3 closed loop, against the
    eigenvalue shift of an actual parameter change."""
    from gridswarm.app.closed_loop import closed_loop
    from gridswarm.plant.linear.modal import parameter_sensitivity
    from gridswarm.plant.model import Model

    sc = load_scenario(resolve_scenario("ch3_case1"))
    cfg = sc.swarm

    def build(k_iv1):
        s = dataclasses.replace(sc.system, frame="device")
        k = s.gfr.k_iv.copy()
        k[0] = k_iv1
        s = dataclasses.replace(s, gfr=dataclasses.replace(s.gfr, k_iv=k))
        m = Model(s)
        A, B, C, D, un, yn = linearize(m, 0.0, m.initial_state())
        lin = closed_loop(A, C, m.state_names(), yn, cfg, s.gfr.m_p, s.gfr.n_q, delay_s=0.0)
        N = kcl_basis(m, lin.A.shape[0])
        return N.T @ lin.A @ N

    k0 = sc.system.gfr.k_iv[0]
    lam, dlam = parameter_sensitivity(build, k0)
    i = int(np.argmax(lam.real))  # the slowest mode
    lam2 = np.linalg.eigvals(build(1.001 * k0))
    shift = lam2[np.argmin(np.abs(lam2 - lam[i]))] - lam[i]
    assert abs(shift - 0.001 * k0 * dlam[i]) < 0.02 * abs(shift)
