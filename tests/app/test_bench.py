"""gridswarm.app.bench: the quick bench returns every case with the contract's keys, finite numbers and
accurate solvers (no timing assertions: timings depend on the machine and its load)."""

import json
import math

import pytest

from gridswarm.app import bench

CASE_NAMES = ("ieee69-full", "ieee69-algebraic", "ieee69-reduced", "ch3-case1")

pytestmark = pytest.mark.slow  # runs the quick bench once (about 10 s)


@pytest.fixture(scope="module")
def quick():
    return bench.run(quick=True)


def test_machine_block(quick):
    m = quick["machine"]
    for key in ("cpu", "python", "numpy", "scipy", "numba"):
        assert m[key]
    json.dumps(quick)  # the result is plain JSON


def test_every_case_has_the_contract_keys(quick):
    cases = {c["name"]: c for c in quick["cases"]}
    assert tuple(cases) == CASE_NAMES
    for name, c in cases.items():
        keys = bench.KEYS + (bench.REDUCED_KEYS if name == "ieee69-reduced" else ())
        missing = [k for k in keys if k not in c]
        assert not missing, f"{name}: missing {missing}"
        for k in keys:
            if k not in ("name", "reference"):
                assert isinstance(c[k], (int, float)) and math.isfinite(c[k]), f"{name}.{k} = {c[k]!r}"
        assert isinstance(c["reference"], str) and c["reference"]


def test_states_steps_and_positive_rates(quick):
    cases = {c["name"]: c for c in quick["cases"]}
    assert cases["ieee69-full"]["states"] == 337
    assert cases["ieee69-algebraic"]["states"] < cases["ieee69-full"]["states"]
    assert cases["ieee69-reduced"]["step_s"] == pytest.approx(1e-3)
    for c in cases.values():
        assert c["rtf"] > 0 and c["baseline_rtf"] > 0 and c["baseline_chunked_rtf"] > 0
        assert c["wall_per_sim_s"] == pytest.approx(1.0 / c["rtf"])


def test_errors_below_loose_bounds(quick):
    cases = {c["name"]: c for c in quick["cases"]}
    for name, c in cases.items():
        assert c["freq_excursion_pu"] > 0, name  # the event happened
        assert c["freq_error_pu"] < 1e-6, name
        assert c["p_error_pu"] < 1e-3, name
        assert c["baseline_freq_error_pu"] < 1e-6, name
        assert c["baseline_p_error_pu"] < 1e-3, name
    for name in ("ieee69-full", "ieee69-algebraic"):
        assert cases[name]["freq_error_pu"] < 0.01 * cases[name]["freq_excursion_pu"]
    red = cases["ieee69-reduced"]
    # the reduced model's model error is real (~11 % of the excursion) but bounded
    assert 0 < red["model_freq_error_pu"] < 2e-5
    assert red["model_freq_error_rel"] < 0.5


def test_format_table(quick):
    text = bench.format_table(quick)
    for name in CASE_NAMES:
        assert name in text
    assert "{" not in text and "issue" not in text  # no dict reprs, no tracker's words
    assert "the plant's targets" in text


def test_appendix_a_runs(quick):
    """Spec A B5: the 50-s run (quick: case 3), accurate against its tight reference, with VFlexP's
    published time beside it (a ratio, not a target: the machines differ)."""
    (a,) = quick["appendix_a"]
    assert a["name"] == "appA_case3_exact" and a["states"] == 16 and a["duration_s"] == 50.0
    assert a["vflexp_s"] == 11.687 and a["x_vflexp"] == pytest.approx(a["vflexp_s"] / a["wall_s"])
    assert a["freq_excursion_pu"] > 5e-3  # the pulse happened
    assert a["freq_error_rel"] < 1e-2  # measured 1.4e-4
    assert 0 < a["steps"] < 50 / 1e-4 / 10  # variable steps: far fewer than a 100 us fixed step takes
