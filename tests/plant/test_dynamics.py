"""Dynamic behaviour of the 69-bus plant: droop sharing, integrator accuracy, switching, set points."""

import dataclasses

import numpy as np
import pytest

from gridswarm.plant import powerflow
from gridswarm.plant.events import Breaker, LoadScale
from gridswarm.plant.model import Model
from gridswarm.plant.simulate import make_solver, simulate
from gridswarm.scenario import Event

STEP = Event(t=0.05, action=LoadScale("L61", 1.2), line=0)


def test_droop_load_step_matches_the_quasi_static_prediction(ieee69, ieee69_model):
    """+20 % at bus 61 with droop only: one common frequency, shares in inverse proportion to m_P."""
    m = ieee69_model
    tr = simulate(m, 10.0, 2e-4, "emt", [dataclasses.replace(STEP, t=0.5)], record_every=1000)
    w, P = tr.outputs["freq"][-1], tr.outputs["p_f"][-1]
    assert np.ptp(w) < 1e-9
    # Quasi-static droop prediction: the droop power flow with the initial set points and the new load.
    s = dataclasses.replace(ieee69.system)
    s.loads = dataclasses.replace(s.loads, p=s.loads.p.copy(), q=s.loads.q.copy())
    k = list(s.net.bus_ids[s.loads.bus]).index(61)
    s.loads.p[k] *= 1.2
    s.loads.q[k] *= 1.2
    x0 = m.initial_state()
    meas = m.measurements(0.0, x0)
    s.gfr = dataclasses.replace(s.gfr, pf=["droop"] * s.gfr.n, omega_star=meas["w_star"], e_star=meas["e_star"])
    pred = powerflow.solve(s)
    assert pred.converged
    dev = 1.0 - pred.omega
    assert dev > 5e-6  # the excursion is small with the thesis's m_P: judge errors relative to it
    assert abs(w.mean() - pred.omega) < 0.01 * dev
    mp = s.gfr.m_p
    assert np.ptp(mp * P) / mp.mean() < 1e-4  # m_P P equal: P shared in inverse proportion to m_P
    np.testing.assert_allclose(P, pred.gfr_p, atol=1e-4)


def _step_run(model, h, t_end=0.3, solver="emt", events=(STEP,)):
    return simulate(model, t_end, h, solver, events, record_every=int(round(1e-3 / h)))


@pytest.mark.slow
def test_emt_accuracy_over_the_load_step(ieee69_model):
    """100 us against a 5 us run of the same solver (the trapezoidal reference of the issue)."""
    ref = _step_run(ieee69_model, 5e-6)
    run = _step_run(ieee69_model, 1e-4)
    exc = np.max(np.abs(ref.outputs["freq"] - 1.0))
    err_w = np.max(np.abs(run.outputs["freq"] - ref.outputs["freq"]))
    err_p = np.max(np.abs(run.outputs["p"] - ref.outputs["p"]))
    assert exc > 3e-5
    assert err_w <= 1e-7 and err_w <= 0.005 * exc
    assert err_p <= 1e-4


@pytest.mark.slow
def test_emt_agrees_with_the_implicit_solver_on_the_model_equations(ieee69_model):
    """The EMT kernel discretises the same equations as Model.rhs: compare with the generic BDF2."""
    emt = _step_run(ieee69_model, 2e-5, t_end=0.12)
    imp = _step_run(ieee69_model, 2e-5, t_end=0.12, solver="implicit")
    exc = np.max(np.abs(emt.outputs["freq"] - 1.0))
    assert np.max(np.abs(emt.outputs["freq"] - imp.outputs["freq"])) < 0.005 * exc
    assert np.max(np.abs(emt.outputs["p"] - imp.outputs["p"])) < 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("target", ["60-61", "DG4"])
def test_breaker_open_and_close_keeps_a_consistent_state(ieee69_model, target):
    """Open at 50 ms, reclose at 150 ms: finite, KCL held, and second-order convergence afterwards."""
    events = [Event(0.05, Breaker(target, closed=False), 0), Event(0.15, Breaker(target, closed=True), 0)]
    runs = {h: _step_run(ieee69_model, h, t_end=0.25, events=events) for h in (1e-4, 5e-5, 1.25e-5)}
    for tr in runs.values():
        assert np.all(np.isfinite(tr.x))
    ref = runs[1.25e-5].outputs["freq"]
    e1 = np.max(np.abs(runs[1e-4].outputs["freq"] - ref))
    e2 = np.max(np.abs(runs[5e-5].outputs["freq"] - ref))
    assert e1 / e2 > 3.0  # halving h quarters the error: the order survives both events
    # the frequency excursion stays within the physics (an islanding/reclosing transient, not a spike)
    assert np.max(np.abs(ref - 1.0)) < 5e-3
    m = ieee69_model.fresh()
    sol = make_solver(m, "emt", 1e-4)
    sol.load_state(0.0, m.initial_state())
    sol.advance(100)
    sol.apply_event(Breaker(target, closed=False))
    x = sol.state()
    _, k = m.element(target)
    b = m.gfr.branches[k] if target.startswith("DG") else k
    pos = np.flatnonzero(m.layout.branch_states == b)[0]
    assert x[2 * pos] == 0.0 and x[2 * pos + 1] == 0.0


def test_chunked_stepping_equals_one_shot(ieee69_model):
    """A co-simulation steps the solver in chunks: same result as one call."""
    a = make_solver(ieee69_model, "emt", 1e-4)
    b = make_solver(ieee69_model, "emt", 1e-4)
    x0 = ieee69_model.initial_state()
    a.load_state(0.0, x0), b.load_state(0.0, x0)
    a.set_setpoints(omega_star=1.001)
    b.set_setpoints(omega_star=1.001)
    a.advance(300)
    for _ in range(3):
        b.advance(100)
    np.testing.assert_array_equal(a.state(), b.state())


def test_a_run_that_reports_its_progress_records_the_same_trajectory(ieee69_model):
    """simulate(progress=...) advances in chunks of whole recording intervals and reports the sim
    time after each: the same samples as one call, across an event and a tail shorter than a
    chunk."""
    events = [Event(0.0123, LoadScale(ieee69_model.load_names[0], 1.5), 0)]
    seen = []
    a = simulate(ieee69_model, 0.0307, 1e-4, "emt", events, record_every=7)
    b = simulate(ieee69_model, 0.0307, 1e-4, "emt", events, record_every=7, progress=seen.append)
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.x, b.x)
    assert len(seen) > 10 and seen == sorted(seen) and seen[-1] == pytest.approx(0.0307)


def test_setpoint_step_moves_the_frequency(ieee69_model):
    """Raising every omega* by 1e-4 pu raises the common frequency by 1e-4 pu (same load)."""
    m = ieee69_model
    sol = make_solver(m, "emt", 2e-4)
    x0 = m.initial_state()
    sol.load_state(0.0, x0)
    w0 = m.measurements(0.0, x0)["w_star"]
    sol.set_setpoints(omega_star=w0 + 1e-4)
    sol.advance(10000)
    np.testing.assert_allclose(sol.measure()["freq"], 1.0 + 1e-4, atol=1e-8)


@pytest.mark.slow
def test_reduced_kernel_integrates_the_reduced_model(ieee69):
    """The compiled Kron/RK4 kernel against the generic implicit solver on the same reduced model."""
    from gridswarm.plant.levels import reduced

    m = Model(reduced(ieee69.system))
    fast = simulate(m, 0.3, 1e-3, "reduced", [STEP], record_every=1)
    slow = simulate(m, 0.3, 1e-4, "implicit", [STEP], record_every=10)
    exc = np.max(np.abs(slow.outputs["freq"] - 1.0))
    assert np.max(np.abs(fast.outputs["freq"] - slow.outputs["freq"])) < 0.01 * exc
    assert np.max(np.abs(fast.outputs["p_f"] - slow.outputs["p_f"])) < 1e-4


MIXED = dict(
    lines="static", loads="static", lc="static", gfr={"DG1": "full"} | {f"DG{i}": "ideal" for i in range(2, 8)}
)


@pytest.mark.parametrize(
    "levels, kron",
    [
        (MIXED, True),
        pytest.param(dict(lines="static", loads="static", gfr="static_cc"), True, marks=pytest.mark.extended),
        pytest.param(dict(lines="static", gfr={"DG3": "static_cc", "DG5": "ideal"}), False, marks=pytest.mark.extended),
    ],
)
@pytest.mark.slow
def test_emt_integrates_reduced_levels(ieee69, levels, kron):
    """Reduced GFr levels (App. B.2), per converter, on the EMT kernel against BDF2 on the model
    equations; a static network is solved over the converter buses only (Kron: 7 nodes, not 69)."""
    from gridswarm.plant.levels import with_levels

    m = Model(with_levels(ieee69.system, **levels))
    assert (make_solver(m, "emt", 1e-4).k_nbus == 7) == kron
    emt = _step_run(m, 2e-5, t_end=0.12)
    imp = _step_run(m, 2e-5, t_end=0.12, solver="implicit")
    exc = np.max(np.abs(emt.outputs["freq"] - 1.0))
    assert exc > 1e-5
    assert np.max(np.abs(emt.outputs["freq"] - imp.outputs["freq"])) < 0.005 * exc
    assert np.max(np.abs(emt.outputs["p_f"] - imp.outputs["p_f"])) < 1e-4
    assert np.max(np.abs(emt.outputs["v"] - imp.outputs["v"])) < 1e-5


@pytest.mark.slow
@pytest.mark.parametrize("grid_x", [0.0, pytest.param(0.01, marks=pytest.mark.extended)])
def test_emt_kron_network_with_a_main_grid(grid_x):
    """Chapter 4's system with an algebraic network: a resistive main grid enters the Kron-reduced
    network as known-voltage transfer branches; an inductive one, closed at 20 ms, turns the network
    dynamic again (the solver leaves the Kron form mid-run). EMT against BDF2."""
    from gridswarm.plant.levels import with_levels
    from gridswarm.scenario import load_scenario, resolve_scenario

    sc = load_scenario(resolve_scenario("ch4_four_dg"))
    s = with_levels(sc.system, lines="static", loads="static", gfr="static_cc")
    s.grid = dataclasses.replace(
        s.grid, x=np.full(s.grid.n, grid_x), r=np.full(s.grid.n, 0.02), closed=np.full(s.grid.n, grid_x == 0.0)
    )
    m = Model(s)
    sol = make_solver(m, "emt", 5e-5)
    assert sol.k_nbus == len(set(s.gfr.bus)) and sol.sources.node.size == 1
    ev = [Event(0.02, Breaker(m.grid.names[0], closed=True), 0)] if grid_x else []
    ev.append(dataclasses.replace(sc.events[0], t=0.04))
    a = simulate(m, 0.1, 2e-5, "emt", ev, record_every=50)
    b = simulate(m, 0.1, 2e-5, "implicit", ev, record_every=50)
    exc = np.max(np.abs(b.outputs["p_f"] - b.outputs["p_f"][0]))
    assert exc > 0.01  # measured: 0.012 pu (resistive grid), 0.057 pu (inductive, closed at 20 ms)
    assert np.max(np.abs(a.outputs["p_f"] - b.outputs["p_f"])) < 1e-3 * exc  # measured 6e-5, 4e-5 of it
    w_exc = np.max(np.abs(b.outputs["freq"] - 1.0))
    assert np.max(np.abs(a.outputs["freq"] - b.outputs["freq"])) < 1e-3 * w_exc


@pytest.mark.slow
@pytest.mark.parametrize(
    "washout, level",
    [
        (None, "full"),
        pytest.param(20.0, "full", marks=pytest.mark.extended),
        pytest.param(None, "ideal", marks=pytest.mark.extended),
    ],
)
def test_emt_with_virtual_impedance_and_derivative_droop(washout, level):
    """Chapter 4's converters (virtual inductance, derivative droop m_D): EMT against BDF2 on the
    model equations, with the quasi-stationary (variant 3) and the washout (variant 4) virtual
    impedance, and as ideal sources behind the virtual impedance (B.13)."""
    from gridswarm.plant.levels import with_levels
    from gridswarm.scenario import load_scenario, resolve_scenario

    sc = load_scenario(resolve_scenario("ch4_four_dg"))
    s = with_levels(sc.system, gfr=level)
    if level == "ideal":  # with m_D an ideal source behind L_VI + L_c is unstable (354 +- j1967 1/s)
        s = dataclasses.replace(s, gfr=dataclasses.replace(s.gfr, m_d=np.zeros(s.gfr.n)))
    if washout:
        s = dataclasses.replace(s, gfr=dataclasses.replace(s.gfr, vi_wc=np.full(s.gfr.n, washout)))
    m = Model(s)
    x0 = m.initial_state()
    assert np.max(np.abs(m.rhs(0.0, x0) - m.rest_derivative(x0))) < 1e-8  # droop steady state below 1 pu
    ev = [dataclasses.replace(sc.events[0], t=0.02)]
    a = simulate(m, 0.08, 2e-5, "emt", ev, record_every=50)
    b = simulate(m, 0.08, 2e-5, "implicit", ev, record_every=50)
    exc = np.max(np.abs(a.outputs["freq"] - 1.0))
    assert exc > 1e-4
    assert np.max(np.abs(a.outputs["freq"] - b.outputs["freq"])) < 0.002 * exc
    if level == "ideal":  # the Thevenin source's omega-dependent Z_VI: 1e-3 of the Q excursion (9e-3 without it)
        q_exc = np.max(np.abs(b.outputs["q_f"] - b.outputs["q_f"][0]))
        assert np.max(np.abs(a.outputs["q_f"] - b.outputs["q_f"])) < 3e-3 * q_exc


def test_kernels_unpack_their_inputs_in_field_order():
    """The compiled kernels take their NamedTuple inputs as plain tuples (numba dispatches those twice
    as fast) and unpack each one by position into locals named after the fields (a prefix aside, as
    br_frm for KernelBranches.frm): every such unpacking must list the fields in their defined order."""
    import ast
    import inspect
    import textwrap

    from gridswarm.plant.solvers import emt, reduced

    expected = {
        (emt._run, "br"): emt.KernelBranches,
        (emt._run, "caps"): emt.KernelCapacitors,
        (emt._run, "src"): emt.KernelSources,
        (emt._run, "cv"): emt.KernelConverters,
        (emt._run, "st"): emt.KernelState,
        (emt._run, "rec"): emt.KernelRecords,
        (emt._lu_solve, "lu"): emt.KernelLU,
        (reduced._deriv, "net"): reduced.ReducedNetwork,
        (reduced._deriv, "cv"): reduced.ReducedConverters,
    }
    seen = set()
    for kernel in {k for k, _ in expected}:
        tree = ast.parse(textwrap.dedent(inspect.getsource(kernel.py_func)))
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Assign)
                and isinstance(node.value, ast.Name)
                and isinstance(node.targets[0], ast.Tuple)
            ):
                cls = expected.get((kernel, node.value.id))
                if cls is None:
                    continue
                names = [t.id for t in node.targets[0].elts]
                assert len(names) == len(cls._fields), (cls.__name__, names)
                for name, field in zip(names, cls._fields):
                    assert name == field or name.endswith("_" + field), (cls.__name__, name, field)
                seen.add((kernel, node.value.id))
    assert seen == set(expected)
