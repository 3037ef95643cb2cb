"""Plant events as typed values (plant/events.py): one rule per parameter and per target, checked
where an event enters (the scenario loader, ``PlantCore.operate``), none again when it applies."""

import math

import numpy as np
import pytest

from gridswarm.errors import InputError
from gridswarm.plant.core import PlantCore
from gridswarm.plant.events import Breaker, EventError, LoadScale, LoadSet, Setpoint, Trip, params_of
from gridswarm.scenario import SCENARIO_DIR, ScenarioError, load_scenario


@pytest.mark.parametrize(
    "make, key",
    [
        (lambda: LoadScale("L61", 0.0), "factor"),  # the loader took 0 once, the model refused it mid-run
        (lambda: LoadScale("L61", math.inf), "factor"),
        (lambda: LoadSet("L61", math.nan, 0.1), "p"),
        (lambda: Setpoint("DG1"), "omega_star"),
        (lambda: Setpoint("DG1", e_star=math.inf), "e_star"),
    ],
)
def test_a_parameter_out_of_range_cannot_be_made(make, key):
    with pytest.raises(EventError) as ei:
        make()
    assert ei.value.key == key and f"key '{key}'" in str(ei.value)


def test_params_list_what_the_event_was_made_with():
    assert params_of(LoadScale("L61", 1.2)) == {"factor": 1.2}
    assert params_of(Setpoint("DG1", e_star=1.01)) == {"e_star": 1.01}
    assert params_of(Trip("DG4")) == {}


def _scenario(tmp_path, event: str):
    p = tmp_path / "case.toml"
    p.write_text(f'extends = "{SCENARIO_DIR / "ieee69.toml"}"\n\n[[events]]\nt = 0.1\n{event}\n')
    return p


@pytest.fixture(scope="module")
def core(ieee69):
    return PlantCore(ieee69.system, [], ieee69.run.step, "emt", ieee69.swarm.plant)


@pytest.mark.parametrize(
    "event, toml",
    [
        (LoadScale("10-11", 1.2), 'kind = "load_scale"\ntarget = "10-11"\nfactor = 1.2'),
        (Setpoint("L61", omega_star=1.0), 'kind = "setpoint"\ntarget = "L61"\nomega_star = 1.0'),
        (Breaker("L61/R", closed=False), 'kind = "breaker"\ntarget = "L61/R"\nclosed = false'),
    ],
)
def test_an_operation_during_the_run_meets_the_loaders_rule(tmp_path, core, event, toml):
    """The same target refused with the same words at load and during a run ("L61/R" is a branch
    of the model, no element of the case)."""
    with pytest.raises(ScenarioError) as at_load:
        load_scenario(_scenario(tmp_path, toml))
    x = core.solver.state()
    with pytest.raises(InputError) as mid_run:
        core.operate(event)
    assert str(mid_run.value) in str(at_load.value)
    assert np.array_equal(core.solver.state(), x)  # refused before anything was operated


def test_a_trip_of_a_buck_is_refused_at_load(tmp_path):
    """The model has no trip of a DC converter: the loader refuses one (it used to fail mid-run)."""
    p = tmp_path / "case.toml"
    p.write_text(
        f'extends = "{SCENARIO_DIR / "appA_case3.toml"}"\n\n[[events]]\nt = 0.1\nkind = "trip"\ntarget = "BUCK1"\n'
    )
    with pytest.raises(ScenarioError, match="'BUCK1' is a buck; a trip event needs a gfr or gfl or sg"):
        load_scenario(p)


def test_a_loaded_event_applies_as_it_loaded(tmp_path, ieee69_model):
    (ev,) = [
        e
        for e in load_scenario(_scenario(tmp_path, 'kind = "load_scale"\ntarget = "L61"\nfactor = 0.5')).events
        if e.t == 0.1
    ]
    assert ev.action == LoadScale("L61", 0.5) and (ev.kind, ev.target, ev.params) == (
        "load_scale",
        "L61",
        {"factor": 0.5},
    )
    m = ieee69_model.fresh()
    x, structural = m.apply_event(ev.action, m.initial_state(polish=False))
    k = m.element_branches("L61")
    assert structural and np.array_equal(m.br.r[k], m.z0[0][k] / 0.5)
