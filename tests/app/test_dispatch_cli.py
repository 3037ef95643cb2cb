"""`gridswarm dispatch` on a user's own instances and the shipped plant cases, and the balance
verdict of a plant run's summary: the demand is kept from any start (units whose equal share lies
outside their limits, a start outside the limits), a result that does not balance says so
(status, exit status 1), and input the dispatch cannot use is one line with exit status 2."""

import json
import textwrap

import numpy as np
import pytest

from gridswarm.agents import dispatch as ed
from gridswarm.app.cli import main
from gridswarm.app.reference import reference_summary, run_reference
from gridswarm.scenario import load_scenario
from gridswarm.scenario.source import SCENARIO_DIR

# Five units on a ring; at 231.7 MW the equal share (46.34 MW) is above G1's and G5's P_max, at
# 57.3 MW (11.46 MW) below G1's and G2's P_min. Short non-triggered runs: they are not what is
# checked here.
UNITS = """\
[case]
name = "{name}"

[dispatch]
costs = [
  {{ name = "G1", c_a = 0.04, c_b = 2.0, p_min_mw = {lo1}, p_max_mw = {hi1} }},
  {{ name = "G2", c_a = 0.03, c_b = 3.0, p_min_mw = {lo2}, p_max_mw = 80 }},
  {{ name = "G3", c_a = 0.035, c_b = 4.0, p_min_mw = 0, p_max_mw = 80 }},
  {{ name = "G4", c_a = 0.03, c_b = 4.0, p_min_mw = 0, p_max_mw = 80 }},
  {{ name = "G5", c_a = 0.02, c_b = 3.0, p_min_mw = 0, p_max_mw = 40 }},
]
demand_mw = {demand}
delay_s = 0.05
sample_s = 0.01
horizon_s = 3.0
secondary = "none"
{extra}
"""
AT_P_MAX = dict(name="at_p_max", lo1=0, hi1=30, lo2=0, demand=231.7)
AT_P_MIN = dict(name="at_p_min", lo1=20, hi1=80, lo2=15, demand=57.3)
TRIGGERED = ("triggered_icost", "triggered_ref")


def write(tmp_path, text, name="five.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def dispatch_json(capsys, path, *more):
    code = main(["dispatch", str(path), "--json", *more])
    return code, json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("case", [AT_P_MAX, AT_P_MIN], ids=["P_max-bound", "P_min-bound"])
def test_saturating_units_keep_the_demand(tmp_path, capsys, case):
    """Both triggered algorithms serve the whole demand at the centralised optimum and say so
    (before: from the clipped equal share, 22.68 MW lost at P_max, 12.08 MW too much at P_min,
    printed as "converged" beside the optimum for the full demand)."""
    code, r = dispatch_json(capsys, write(tmp_path, UNITS.format(extra="", **case)))
    costs = load_scenario(tmp_path / "five.toml").dispatch.costs
    cen = ed.centralised(costs, case["demand"])
    runs = {x["algorithm"]: x for x in r["runs"]}
    for alg in TRIGGERED:
        x = runs[alg]
        assert abs(x["p_gen_mw"] - case["demand"]) <= 5 * 1e-6, alg  # n x tolerance
        assert x["cost_per_h"] == pytest.approx(cen.cost_per_h, rel=1e-6), alg
        assert ed.is_kkt(costs, list(x["p_mw"].values()), tol_lam=1e-4), alg
        assert x["status"] == "balanced" and x["must_balance"], alg
    assert not runs["icost"]["must_balance"] and not runs["ref"]["must_balance"]
    assert code == 0 and r["status"] == "ok" and r["failed"] == [] and r["balance_tolerance_mw"] == pytest.approx(5e-6)
    assert r["demand_mw"] == case["demand"] and r["start"]["rule"] == "balanced_share"
    start = np.array(list(r["start"]["p_mw"].values()))
    assert np.all((start >= costs.p_min) & (start <= costs.p_max)) and start.sum() == pytest.approx(case["demand"])


def test_a_run_that_does_not_converge_fails_the_command(tmp_path, capsys):
    """max_iterations = 3: the triggered runs stop at k_max, off the optimum: exit status 1, the
    table says which runs failed."""
    p = write(tmp_path, UNITS.format(extra="max_iterations = 3", **AT_P_MAX))
    code, r = dispatch_json(capsys, p)
    assert code == 1 and r["status"] == "failed"
    assert r["failed"] == ["triggered_icost at 0.05 s", "triggered_ref at 0.05 s"]
    assert {x["status"] for x in r["runs"] if x["algorithm"] in TRIGGERED} == {"not converged"}
    assert main(["dispatch", str(p)]) == 1
    assert "FAILED: triggered_icost at 0.05 s, triggered_ref at 0.05 s" in capsys.readouterr().out


def test_clip_is_a_finding_not_a_failure(tmp_path, capsys):
    """limits = "clip" (the equations as printed) loses what crosses a limit: T. icost's row says
    "unbalanced", and the command still succeeds (the reference algorithm balanced)."""
    p = write(tmp_path, UNITS.format(extra='limits = "clip"\nrelay_rounds = 0', **AT_P_MIN))
    code, r = dispatch_json(capsys, p)
    icost = next(x for x in r["runs"] if x["algorithm"] == "triggered_icost")
    assert code == 0 and icost["status"] == "unbalanced" and not icost["must_balance"]
    assert abs(icost["e_bal_mw"]) > 0.1


@pytest.mark.parametrize(
    "patch, words",
    [
        ("demand_mw = 400.0", "demand_mw = 400 MW, outside what the units can give together: 0 to 310 MW"),
        ("", "needs demand_mw or a p0_mw column"),
    ],
)
def test_a_demand_the_dispatch_cannot_use_is_one_line(tmp_path, capsys, patch, words):
    p = write(tmp_path, UNITS.format(extra="", **AT_P_MAX).replace("demand_mw = 231.7", patch))
    assert main(["dispatch", str(p)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gridswarm dispatch: error: ") and words in err[0], err


def test_a_single_unit_is_one_line(tmp_path, capsys):
    """One unit has no neighbour to agree with (before: a ZeroDivisionError in the gamma bounds)."""
    p = write(tmp_path, '[dispatch]\ncosts = [{ name = "A", c_a = 0.04, c_b = 2, p_min_mw = 0, p_max_mw = 80 }]\n')
    assert main(["dispatch", str(p)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"gridswarm dispatch: error: {p}:2:") and "one unit" in err[0], err


@pytest.mark.slow
def test_ed_69bus_takes_its_demand_from_the_power_flow(tmp_path, capsys):
    """ed_69bus has no demand_mw and no p0_mw column (a plant run dispatches from the measured
    point): offline the start is the converters' P in the power flow, 7 x 0.5297 MW (before: a
    traceback). Shorter non-triggered runs and 10 ms links, as the plant's [links]."""
    p = write(
        tmp_path,
        f"""\
        extends = "{SCENARIO_DIR / "ed_69bus.toml"}"
        [dispatch]
        delay_s = 0.01
        sample_s = 0.01
        horizon_s = 2.0
        """,
        "ed69.toml",
    )
    code, r = dispatch_json(capsys, p)
    assert code == 0 and r["start"]["rule"] == "power_flow"
    np.testing.assert_allclose(list(r["start"]["p_mw"].values()), 0.529704, atol=1e-6)
    for x in r["runs"]:
        if x["algorithm"] in TRIGGERED:
            assert x["status"] == "balanced" and abs(x["e_bal_mw"]) <= r["balance_tolerance_mw"]
            assert x["cost_per_h"] == pytest.approx(x["optimal_cost_at_p_gen_per_h"], rel=1e-9)


@pytest.mark.slow
def test_gridswarm_dispatch_ed_69bus(capsys):
    """The command of the issue, as it stands (about 11 s, the non-triggered runs' 120 s at 1 ms)."""
    assert main(["dispatch", "ed_69bus"]) == 0
    out = capsys.readouterr().out
    assert "start: the converters' P in the power flow" in out and "FAILED" not in out


# ---------------------------------------------------------------------------------------------
# the agents in a plant run: their start is the measured P, which may lie outside the limits

PLANT = """\
extends = "{base}"

[dispatch]
costs = [
  {{ name = "DG1", c_a = 50.0, c_b = 2.0, p_min_mw = 0.0, p_max_mw = 0.005 }},
  {{ name = "DG2", c_a = 60.0, c_b = 2.1, p_min_mw = 0.0, p_max_mw = 0.02 }},
]
period_s = 10.0
secondary = "none"
{extra}

[run]
duration = 0.1
"""


@pytest.mark.slow
@pytest.mark.parametrize("limits", ["carry", "clip"])
def test_plant_run_summary_judges_the_balance(tmp_path, limits):
    """Chapter 3's two converters at 6.57 kW each with DG1's P_max at 5 kW: DG1 starts above its
    limit. With "carry" the dispatch keeps the measured total (before: the 1.57 kW above the
    limit were clipped at the start and lost, and the summary's e_bal, against the clipped start,
    read 0); with "clip" the summary says the run is unbalanced. About 1.5 s."""
    p = write(tmp_path, PLANT.format(base=SCENARIO_DIR / "ch3_case1.toml", extra=f'limits = "{limits}"'), "p.toml")
    sc = load_scenario(p)
    ref = run_reference(sc, 0.1)
    base_mw = sc.system.bases.s_va / 1e6
    start = {m.dg: m.p_f * base_mw for m in ref.meas[0]}  # the dispatch starts at t = 0
    assert start["DG1"] > 0.005 + 1e-3
    final = {s.src: s.p_mw for s in ref.status if s.done}
    e_bal = sum(final.values()) - sum(start.values())
    if limits == "carry":
        assert abs(e_bal) <= 2e-6 and final["DG1"] == 0.005  # n x tolerance
    else:
        assert e_bal < -1e-3
    d = reference_summary(sc, duration=0.1)["dispatch"]
    assert d["completed"] and d["demand_mw"] == pytest.approx(sum(start.values()), abs=1e-12)
    assert d["e_bal_mw"] == pytest.approx(e_bal, abs=1e-12) and d["balance_tolerance_mw"] == pytest.approx(2e-6)
    if limits == "carry":
        assert d["status"] == "balanced" and d["balanced"] and d["not_balanced"] == []
    else:
        assert d["status"] == "unbalanced" and not d["balanced"] and d["not_balanced"] == [0]
