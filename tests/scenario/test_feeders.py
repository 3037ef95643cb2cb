"""The large case: n copies of the 69-bus feeder at a common bus (gridswarm.scenario.feeders), the
shipped ieee69x10 its output, its power flow, the plant-scaling bench in a reduced form, and (slow)
0.05 s of ieee69x10 on the EMT solver."""

import numpy as np
import pytest

from gridswarm.agents.graph import tracks_reference
from gridswarm.app import bench
from gridswarm.plant import powerflow
from gridswarm.scenario import SCENARIO_DIR, load_scenario
from gridswarm.scenario import feeders as fd


def test_shipped_ieee69x10_is_the_generators_output():
    for rel, text in fd.scenario_files(10).items():
        assert (SCENARIO_DIR / rel).read_text() == text, f"{rel} is stale: python -m gridswarm.scenario.feeders 10"


@pytest.fixture(scope="module")
def x10():
    return load_scenario("ieee69x10")


def test_ieee69x10_loads(x10):
    s, b = x10.system, x10.system.bases
    one = load_scenario("ieee69").system
    assert (s.net.n_bus, s.net.n_branch, s.loads.n) == (690, 689, 480)  # radial: a tree
    assert s.gfr.names == [f"DG{i}" for i in range(1, 71)]
    assert list(s.net.bus_ids[s.gfr.bus][:8]) == [1, 11, 21, 31, 41, 51, 61, 70]
    assert s.loads.p.sum() == pytest.approx(10 * one.loads.p.sum(), rel=1e-12)
    assert s.net.br_r.sum() * b.z_ohm == pytest.approx(10 * 23.6252 + 9 * 1.9224, abs=1e-9)  # ties: lines 1-11
    np.testing.assert_array_equal(s.gfr.m_p, np.full(70, one.gfr.m_p[0]))
    g = x10.swarm.graph
    assert x10.swarm.agents == tuple(s.gfr.names) and g.pinning == {"DG1": 1.0}
    assert len(g.edges) == 10 * 6 + 2 * 10  # chain per feeder + two-way ring of the feeder leaders
    assert tracks_reference(g.adjacency(), [g.pinning.get(a, 0.0) for a in g.agents])
    (ev,) = x10.events  # ieee69's step of L61, in feeder 1
    assert (ev.t, ev.target) == (0.5, "L61")


def test_feeder_tie_is_the_trunk_to_the_second_converter():
    branches, _, gfr_bus, _ = fd._base()
    assert fd.tie_ohm(branches, gfr_bus) == (1.9224, 0.8206)  # lines 1-2 ... 10-11 of Table C.2


@pytest.mark.slow
def test_two_feeders_with_their_secondary_are_small_signal_stable(tmp_path):
    """The linearised plant of two feeders closed with every agent's secondary law and the Pade
    link delays: every mode decays (with a tie as short as line 1-2 the feeders' first converters
    had a 31 Hz mode at +10.6 1/s)."""
    from gridswarm.app.analyze import report

    r = report(str(fd.write(2, tmp_path)), participation=False, rel=False)
    worst = max(r["eigenvalues"], key=lambda e: e["re"])
    assert worst["re"] < -0.01, worst


def test_ieee69x10_power_flow_converges_to_ten_copies(x10):
    r = powerflow.solve(x10.system)
    one = powerflow.solve(load_scenario("ieee69").system)
    assert r.converged and r.mismatch < 1e-9
    v = np.abs(r.v_bus)
    assert 0.95 < v.min() < v.max() < 1.01
    # identical feeders: each is the single feeder, the ties carry nothing
    np.testing.assert_allclose(v.reshape(10, 69), np.tile(np.abs(one.v_bus), (10, 1)), atol=1e-9)
    np.testing.assert_allclose(r.gfr_p, np.tile(one.gfr_p, 10), rtol=1e-8)
    assert r.loss_p == pytest.approx(10 * one.loss_p, rel=1e-8)


def test_one_feeder_is_ieee69(tmp_path):
    s = load_scenario(fd.write(1, tmp_path)).system
    one = load_scenario("ieee69").system
    np.testing.assert_array_equal(s.net.br_r, one.net.br_r)
    np.testing.assert_array_equal(s.net.br_from, one.net.br_from)
    np.testing.assert_array_equal(s.loads.p, one.loads.p)
    assert s.gfr.names == one.gfr.names and list(s.gfr.bus) == list(one.gfr.bus)


def test_graph_of_two_and_three_feeders():
    assert fd.graph(1) == [[f"DG{k}", f"DG{k + 1}"] for k in range(1, 7)]
    assert fd.graph(2)[-2:] == [["DG1", "DG8"], ["DG8", "DG1"]]
    ring = fd.graph(3)[18:]
    assert ring == [["DG1", "DG8"], ["DG8", "DG1"], ["DG8", "DG15"], ["DG15", "DG8"], ["DG15", "DG1"], ["DG1", "DG15"]]


def test_scaling_bench_reduced():
    r = bench.scaling(feeders=(1, 2), duration=0.005, repeats=1)
    assert [s["buses"] for s in r["sizes"]] == [69, 138]
    assert [s["gfr"] for s in r["sizes"]] == [7, 14]
    for s in r["sizes"]:
        assert s["fill_in"] == 0 and s["lu_nnz"] == 4 * s["nodes"] - 2  # a tree's LU, no fill-in
        assert s["wall_per_sim_s"] > 0 and s["max_freq_dev_pu"] < 1e-9
    assert np.isfinite(r["exponent"])
    assert "buses^" in bench.format_scaling(r)


@pytest.mark.slow
def test_ieee69x10_emt_is_stable_through_a_load_step(x10):
    """0.05 s of the 690-bus plant on the EMT solver at 100 us, with ieee69's +20 % step of L61
    moved to 10 ms: every state finite, every converter's frequency within 1e-3 pu of 1 pu (the
    droop's own step is ~5e-5 pu) and every |v_o| within 0.9-1.1 pu."""
    from gridswarm.plant.model import Model
    from gridswarm.plant.simulate import make_solver, simulate

    model = Model(x10.system)
    ev = [e.__class__(**{**e.__dict__, "t": 0.01}) for e in x10.events]
    x0 = model.initial_state()
    tr = simulate(model, 0.05, 1e-4, make_solver(model, "emt", 1e-4), ev, 10, x0)
    f = tr.outputs["freq"]
    assert f.shape[1] == 70 and np.all(np.isfinite(tr.x))
    assert 1e-6 < np.max(np.abs(f - 1.0)) < 1e-3  # the step moved the droop, and not far
    v = np.abs(tr.outputs["v"])
    assert np.all((v > 0.9) & (v < 1.1))
