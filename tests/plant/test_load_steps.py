"""Load steps of any size the physics survives: every solver takes them (issue 18).

The implicit solver retries a step whose Newton iteration fails (full Newton, then backward-Euler
sub-steps down to h / 1024); a step that fails even then, because the plant has no solution nearby,
ends the run with a one-line RunError naming the states that diverged. The explicit solvers (emt,
reduced) take every step; a state that leaves the finite numbers (a step h too large for them)
ends the run the same way, at the step where it happened. The slow family steps the loads of every
distinct shipped plant to 10 %-190 % of their size."""

import numpy as np
import pytest

from gridswarm.errors import RunError
from gridswarm.plant.events import LoadScale
from gridswarm.plant.levels import reduced
from gridswarm.plant.model import Model
from gridswarm.plant.simulate import make_solver, simulate
from gridswarm.plant.solvers import failure
from gridswarm.plant.solvers.adaptive import AdaptiveSolver
from gridswarm.plant.solvers.implicit import ImplicitSolver
from gridswarm.scenario import SCENARIO_DIR, Event, load_scenario

FACTORS = (0.1, 0.5, 1.5, 1.9)  # 90 % and 50 % down and up


def load_steps(model: Model, t: float, factor: float) -> list[Event]:
    """Every load of the case scaled to ``factor`` of its size at t [s]."""
    return [Event(t, LoadScale(name, factor), 0) for name in model.load_names]


@pytest.fixture(scope="module")
def ed4():
    sc = load_scenario("ed_4dg")
    model = Model(sc.needs_system())
    return model, model.initial_state(), sc.run.step


def test_implicit_solver_takes_the_70_percent_load_drop_of_the_issue(ed4):
    """Both loads of ed_4dg to 30 % (the old solver stopped at the first step after it: the matrix
    factored before the step did not make Newton contract, and its retry refactored the same one).
    The frequency rises by droop as the converters unload."""
    base, x0, h = ed4
    m = base.fresh()
    tr = simulate(m, 0.03, h, ImplicitSolver(m, h), load_steps(m, 0.005, 0.3), record_every=2, x0=x0)
    assert np.all(np.isfinite(tr.x))
    assert np.all(tr.outputs["freq"][-1] > 1.005)


def test_implicit_solver_takes_substeps_where_full_newton_fails(ed4):
    """The 90 % drop at h = 2 ms, four times the case's step: full Newton fails on the step after
    the event as well, and backward-Euler sub-steps cover it."""
    base, x0, _ = ed4
    m, h = base.fresh(), 2e-3
    sol = ImplicitSolver(m, h)
    tr = simulate(m, 0.05, h, sol, load_steps(m, 0.01, 0.1), record_every=5, x0=x0)
    assert sol.n_substeps > 0
    assert tr.t[-1] == pytest.approx(0.05) and np.all(np.isfinite(tr.x))
    assert np.all(tr.outputs["freq"][-1] > 1.01)


def test_a_load_the_converters_cannot_supply_stops_with_the_states_that_diverged(ed4):
    """Ten times the load: bus 5 falls below 0.1 pu and the DC-voltage-controlling INV2's constant-
    power current reference has no solution (Radau stops there too). One line, naming its states."""
    base, x0, h = ed4
    m = base.fresh()
    sol = ImplicitSolver(m, h)
    with pytest.raises(RunError) as err:
        simulate(m, 0.02, h, sol, load_steps(m, 0.005, 10.0), x0=x0)
    msg = str(err.value)
    assert "\n" not in msg
    assert any(name in msg for name in m.state_names() if name.startswith("INV2/"))
    assert sol.t < 0.0055 and np.all(np.isfinite(sol.state()))  # it stays at the last grid point


@pytest.mark.slow
def test_adaptive_solver_names_the_states_where_its_step_size_vanishes(ed4):
    base, x0, h = ed4
    m = base.fresh()
    with pytest.raises(RunError) as err:
        simulate(m, 0.02, h, AdaptiveSolver(m, h), load_steps(m, 0.005, 10.0), x0=x0)
    msg = str(err.value)
    assert "\n" not in msg
    assert any(name in msg for name in m.state_names() if name.startswith("INV2/"))


def test_a_dark_converter_is_no_voltage_collapse():
    """The black-start case at t = 0: every converter dark behind an open PCC, at 0 V. The failure
    report must not give that as the reason a step failed."""
    m = Model(load_scenario("blackstart_ieee69").needs_system())
    x = m.initial_state()
    assert np.all(m.measurements(0.0, x)["v"] < 0.5)
    assert failure.cause(m, 0.0, x) is None


@pytest.mark.parametrize("solver", ["emt", "reduced"])
def test_explicit_solvers_stop_where_the_state_leaves_the_finite_numbers(solver):
    """ch3_case1 at h = 50 ms, far beyond what the explicit droop and filter predictor take (10 ms
    runs): the run stops with one line naming the step and the states, and the solver stays at the
    last finite state (the old solvers ran on with NaN). Advanced one step per call, the run stops
    in the call that took that step; advanced in calls of 100, it replays to the same step."""
    system = load_scenario("ch3_case1").needs_system()
    m = Model(reduced(system) if solver == "reduced" else system)
    h = 0.05

    def run(steps_per_call):
        sol = make_solver(m.fresh(), solver, h)
        with pytest.raises(RunError) as err:
            for _ in range(200):
                t_call = sol.t
                sol.advance(steps_per_call)
        return sol, t_call, str(err.value)

    one, t_call, msg = run(1)
    assert "\n" not in msg and msg.startswith(f"{solver} solver: the state left the finite numbers")
    assert f"from t = {t_call:.6f} s" in msg and one.t == t_call
    assert any(f"{name} (" in msg for name in m.state_names())
    assert np.all(np.isfinite(one.state()))
    many, _, msg_many = run(100)
    assert msg_many == msg and np.array_equal(many.state(), one.state())
    with pytest.raises(RunError):  # the same step, once more
        many.advance(1)


@pytest.mark.slow
def test_ed_4dg_hour_runs_its_load_profile_compressed(tmp_path):
    """The issue's compressed profile of ed_4dg_hour's plant, plant alone: the loads from 100 % to
    5 % and on to 140 % in 30 steps of 6.3 % and 9 %, here every 1/16 s instead of every 10 s (the
    old solver stopped at 0.7505 s here, at the step from 30 % to 24 %, and at 140.0005 s of the
    10-s staircase, which runs to its end as well but takes 25 min). It reaches the end, and the
    droop frequency follows the loads: above 1 pu near 5 % load, below it at 140 %, the same at
    every converter."""
    path = tmp_path / "compressed.toml"
    path.write_text(
        f'extends = "{SCENARIO_DIR / "ed_4dg_hour.toml"}"\n\n'
        '[[events]]\nt = 0.0\nkind = "load_profile"\ntarget = "all"\nevery_s = 0.0625\n'
        "points = [[0.0, 1.0], [0.9375, 0.05], [1.875, 1.4]]\n"
    )
    sc = load_scenario(path)
    m = Model(sc.needs_system())
    h, end = sc.run.step, 1.9375
    sol = ImplicitSolver(m.fresh(), h)
    tr = simulate(sol.model, end, h, sol, sc.events, record_every=25)
    assert tr.t[-1] == pytest.approx(end) and np.all(np.isfinite(tr.x))
    f = tr.outputs["freq"]
    assert np.all(f[np.searchsorted(tr.t, 0.99)] > 1.0) and np.all(f[-1] < 1.0)
    assert np.ptp(f[-1]) < 1e-3


# --------------------------------------------------------------------------- the family (slow)
# Every distinct shipped plant with its scenario's solver, appA_case3_exact for the adaptive ones, and
# the reduced 69-bus model (every other scenario extends one of these; ch4_two_dg has no load,
# ieee69x10 is ten copies of ieee69): (scenario, solver, step [s], time after the step [s]).
PLANTS = {
    "ed_4dg": ("ed_4dg", "implicit", 5e-4, 0.2),  # GFr, GFl and DC link; also ed_4dg_hour's plant
    "appA_case1": ("appA_case1", "implicit", 1e-4, 0.03),  # machine and load
    "appA_case2": ("appA_case2", "implicit", 1e-4, 0.03),  # machine, dynamic line, tiny shunts
    "appA_case3": ("appA_case3", "implicit", 1e-4, 0.03),  # machine, GFl, DC network and buck
    "appA_case3_exact": ("appA_case3_exact", "adaptive", 1e-4, 0.3),  # the same, exact KCL
    "ieee69": ("ieee69", "emt", 1e-4, 0.3),  # also default, fig2_*, ed_69bus, blackstart_*
    "ieee69-reduced": ("ieee69", "reduced", 1e-3, 0.3),  # plant.levels.reduced, as in the bench
    "ch3_case1": ("ch3_case1", "emt", 1e-4, 0.3),  # two converters, two loads
    "ch3_case2": ("ch3_case2", "emt", 1e-4, 0.3),  # ten converters
    "ch4_four_dg": ("ch4_four_dg", "emt", 5e-5, 0.3),  # converters and the main grid: ch4_*
}


@pytest.fixture(scope="module")
def plants():
    cache: dict = {}

    def get(key):
        if key not in cache:
            name, solver, h, after = PLANTS[key]
            system = load_scenario(name).needs_system()
            model = Model(reduced(system) if solver == "reduced" else system)
            cache[key] = (model, model.initial_state(), solver, h, after)
        return cache[key]

    return get


def _freq(tr) -> np.ndarray:
    return tr.outputs["freq"] if "freq" in tr.outputs else tr.outputs["sg.freq"]


@pytest.mark.slow
@pytest.mark.parametrize("factor", FACTORS)
@pytest.mark.parametrize("plant", list(PLANTS))
def test_every_solver_takes_load_steps_from_10_to_190_percent(plants, plant, factor):
    """The run reaches its end with finite states and the frequency moves the way the droop (or
    the machine's inertia) says: up when load is shed, down when it is added."""
    base, x0, solver, h, after = plants(plant)
    m = base.fresh()
    t_step = 0.01
    tr = simulate(m, t_step + after, h, make_solver(m, solver, h), load_steps(m, t_step, factor), 10, x0)
    assert np.all(np.isfinite(tr.x))
    f = _freq(tr)
    k = np.searchsorted(tr.t, t_step)
    assert np.all(np.sign(f[-1] - f[k]) == np.sign(1.0 - factor))


@pytest.mark.slow
@pytest.mark.parametrize("factor", [0.1, 1.9])
def test_implicit_solver_across_a_large_step_agrees_with_radau(plants, factor):
    """ed_4dg against solve_ivp (Radau, rtol 1e-9) on the same model: the frequency within 1 % of
    its excursion over the step (measured: 0.3 % at the case's 0.5 ms step)."""
    base, x0, _, h, _ = plants("ed_4dg")
    t_step, dur = 0.01, 0.06
    runs = []
    for sol in (ImplicitSolver(base.fresh(), h), AdaptiveSolver(base.fresh(), h, "Radau", rtol=1e-9, atol=1e-11)):
        runs.append(_freq(simulate(sol.model, dur, h, sol, load_steps(sol.model, t_step, factor), 10, x0)))
    got, ref = runs
    assert np.max(np.abs(got - ref)) < 0.01 * np.max(np.abs(ref - ref[0]))
