"""The offline dispatch benchmark (thesis Section 5.3.1, Tables 5.2-5.3) and the [dispatch] section.

Table 5.3 numbers are the thesis's: 994.4726 $/h at 202.9 MW for the centralised optimum and both
triggered algorithms in every delay case; "icost" ends at consensus on a drifted total (optimal for
that total); "Base" (the non-triggered reference) diverges, ending at a common limit.
"""

import dataclasses
import json
import textwrap
import warnings

import numpy as np
import pytest

from gridswarm.agents import dispatch as ed
from gridswarm.app import dispatch as app
from gridswarm.scenario import ScenarioError, load_scenario
from gridswarm.scenario.swarm import LinkParams, Links

TABLE_5_2 = [0.05, 0.1, 0.2]


@pytest.fixture(scope="module")
def bench():
    return load_scenario("ed_4dg_benchmark").dispatch


def test_benchmark_scenario(bench):
    assert bench.names == ("DG1", "DG2", "DG3", "DG4") and bench.demand_mw == 202.9
    assert list(bench.delays_s) == TABLE_5_2
    np.testing.assert_array_equal(bench.costs.c_a, [0.04, 0.03, 0.035, 0.03])  # Table 5.1
    np.testing.assert_array_equal(bench.costs.c_b, [2, 3, 4, 4])
    assert bench.graph.adjacency().tolist() == [[0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0]]  # (5.28)
    assert bench.gamma == pytest.approx(4.1667 / 2, abs=1e-4)


def test_triggered_side_by_side(bench):
    """Table 5.3, triggered rows: 994.4726 $/h at 202.9 MW in every case, the same iteration count
    at 50, 100 and 200 ms, a wall-clock time of K tau, and T. icost with fewer iterations than T. ref."""
    r = app.run_settings(bench, TABLE_5_2, algorithms=("triggered_icost", "triggered_ref"))
    assert r["centralised"]["cost_per_h"] == pytest.approx(994.4726, abs=1e-4) and r["centralised"]["feasible"]
    assert r["centralised"]["lambda"] == pytest.approx(6.681901, abs=1e-6)
    its = {}
    for run in r["runs"]:
        assert run["converged"] and not run["diverged"]
        assert run["cost_per_h"] == pytest.approx(994.4726, abs=1e-4)
        assert run["p_gen_mw"] == pytest.approx(202.9, abs=1e-4) and abs(run["e_bal_mw"]) < 1e-4
        assert run["wall_time_to_converge_s"] == pytest.approx(run["iterations"] * run["delay_s"], rel=1e-9)
        its.setdefault(run["algorithm"], set()).add((run["iterations"], run["messages"]))
    assert len(its["triggered_icost"]) == 1 and len(its["triggered_ref"]) == 1  # same in every case
    (k_icost, m_icost), (k_ref, m_ref) = its["triggered_icost"].pop(), its["triggered_ref"].pop()
    assert k_icost < k_ref and m_icost < m_ref


def test_json_contract(bench):
    r = app.run_settings(dataclasses.replace(bench, sample_s=0.01, horizon_s=2.0), [0.05])
    json.dumps(r)
    assert set(r["centralised"]) == {"lambda", "p_mw", "cost_per_h", "feasible"}
    assert set(r["centralised"]["p_mw"]) == set(bench.names)
    assert [x["algorithm"] for x in r["runs"]] == ["triggered_icost", "icost", "triggered_ref", "ref"]
    need = {
        "algorithm",
        "delay_s",
        "cost_per_h",
        "p_gen_mw",
        "p_mw",
        "lambda",
        "iterations",
        "messages",
        "converged",
        "e_bal_mw",
        "wall_time_to_converge_s",
    }
    for x in r["runs"]:
        assert need <= set(x) and set(x["p_mw"]) == set(x["lambda"]) == set(bench.names)
    text = app.format_table(r)
    assert "Centralised" in text and "Triggered icost" in text and "994.4726" in text and "50 ms" in text


@pytest.mark.slow
def test_nontriggered_icost_drifts_with_the_delay(bench):
    """icost: consensus is reached, at a total below 202.9 MW that falls further as the delay grows,
    and the result is the optimum for its own total (Table 5.3's icost rows)."""
    s = dataclasses.replace(bench, sample_s=0.01, horizon_s=150.0)
    short = []
    for d in (0.05, 0.2):
        o = app.run_periodic(s, "icost", d, s.initial_mw(), record=False)
        assert o.converged and not o.diverged
        total = o.p.sum()
        own = ed.centralised(s.costs, total)
        assert s.costs.total_cost(o.p) == pytest.approx(own.cost_per_h, abs=1e-3)
        np.testing.assert_allclose(o.lam, own.lam, atol=1e-4)  # consensus on one lambda
        short.append(202.9 - total)
    assert 0 < short[0] < short[1]


@pytest.mark.slow
def test_nontriggered_reference_diverges_above_its_threshold(bench):
    """ref.: converges for a delay of a few update periods, ends at a common limit beyond a threshold
    (between 5 and 10 ms with T_s = 1 ms in this model), like Table 5.3's Base rows (0/0, 1904/320)."""
    s = dataclasses.replace(bench, horizon_s=12.0)
    ok = app.run_periodic(s, "ref", 0.002, s.initial_mw(), record=False)
    assert ok.converged and ok.p.sum() == pytest.approx(202.9, abs=1e-3)
    assert s.costs.total_cost(ok.p) == pytest.approx(994.4726, abs=1e-3)
    bad = app.run_periodic(s, "ref", 0.05, s.initial_mw(), record=True)
    assert bad.diverged and not bad.converged
    t, p = bad.series.t, bad.series.p
    at_limit = np.all(p == 0, axis=1) | np.all(p == 80, axis=1)
    assert at_limit[t > 1.0].mean() > 0.5  # most of the time every unit sits at one common limit


@pytest.mark.slow
@pytest.mark.extended
def test_table_5_3_full():
    """All five approaches for the three delay cases of Table 5.2 with the default settings."""
    r = app.run("ed_4dg_benchmark")
    rows = {(x["algorithm"], x["delay_s"]): x for x in r["runs"]}
    drift = []
    for d in TABLE_5_2:
        for alg in ("triggered_icost", "triggered_ref"):
            assert rows[alg, d]["cost_per_h"] == pytest.approx(994.4726, abs=1e-4)
        ic = rows["icost", d]
        assert ic["converged"] and ic["p_gen_mw"] < 202.9
        assert ic["cost_per_h"] == pytest.approx(ic["optimal_cost_at_p_gen_per_h"], abs=1e-3)
        drift.append(202.9 - ic["p_gen_mw"])
        assert not rows["ref", d]["converged"]
    assert drift[0] < drift[1] < drift[2]
    assert rows["triggered_icost", 0.05]["iterations"] < rows["triggered_ref", 0.05]["iterations"]


def test_per_link_delays_and_jitter_do_not_change_the_triggered_result(bench):
    base = app.run_triggered(bench, "triggered_icost", 0.1, bench.initial_mw(), record=False)
    links = Links(
        default=LinkParams(delay_s=0.05, jitter_s=0.03),
        edges={("DG1", "DG2"): LinkParams(delay_s=0.2), ("DG3", "DG4"): LinkParams(delay_s=0.12)},
    )
    o = app.run_triggered(bench, "triggered_icost", links, bench.initial_mw(), seed=3, record=False)
    np.testing.assert_array_equal(o.p, base.p)  # the iterates do not depend on the delays or their order
    assert o.iterations == base.iterations and o.messages == base.messages
    assert 0.05 * o.iterations < o.t_converged <= 0.2 * o.iterations + 1e-9  # about K max tau


def test_saturating_demand_offline(bench):
    """5 % load from equal sharing (three adjacent saturated agents): KKT for the demand itself."""
    s = dataclasses.replace(bench, p0_mw=np.full(4, 10.145 / 4), demand_mw=10.145)
    o = app.run_triggered(s, "triggered_icost", 0.05, s.initial_mw(), record=False)
    assert o.converged and ed.is_kkt(s.costs, o.p) and abs(o.p.sum() - 10.145) < 1e-4
    np.testing.assert_allclose(o.p, [10.145, 0, 0, 0], atol=1e-4)


def test_plots(bench, tmp_path):
    s = dataclasses.replace(bench, sample_s=0.01, horizon_s=3.0)
    r = app.run_settings(s, [0.1], plot_dir=tmp_path, name="t")
    assert sorted(p.split("/")[-1] for p in r["plots"]) == ["t_100ms_agents.png", "t_100ms_totals.png"]
    for p in r["plots"]:
        with open(p, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_bench_100_agents():
    """The benchmark's run is right; its time is `gridswarm dispatch --bench`'s to print, not a test's."""
    r = app.bench()
    assert r["agents"] == 100
    for c in r["cases"]:
        assert c["converged"] and c["messages"] > 0 and abs(c["cost_gap_rel"]) < 1e-6
        assert abs(c["e_bal_mw"]) < 1e-3 * r["demand_mw"]
    assert len({c["iterations"] for c in r["cases"]}) == 1


# ---------------------------------------------------------------------------------------------
# binding limits: the 69-bus cost draws and a seeded sweep (limits "carry" keeps the balance)

JITTER = Links(default=LinkParams(delay_s=0.005, jitter_s=0.02), edges={("G1", "G2"): LinkParams(delay_s=0.2)})


@pytest.fixture(scope="module")
def ed69():
    return load_scenario("ed_69bus").dispatch


def _kkt_and_balanced(costs, o, demand):
    """Converged, the optimum for the true demand (KKT: one lambda over the free units within the
    accumulated stopping tolerance, (5.5) for the others) and |e_bal| <= 1e-6 relative."""
    return (
        o.converged
        and ed.is_kkt(costs, o.p, tol_lam=1e-4)
        and abs(o.p.sum() - demand) <= 1e-6 * demand
        and costs.total_cost(o.p) == pytest.approx(ed.centralised(costs, demand).cost_per_h, rel=1e-6)
    )


@pytest.mark.slow
def test_ed_69bus_cost_draws_keep_the_balance(ed69):
    """The first cost draws of ed_69bus at 3.71 MW from 0.53 MW each: seven units on a path with
    marginal costs flat over 0-0.8 MW, so that most units saturate and clusters of saturated units
    separate the free ones. With limits "carry" every run is the optimum for the true demand
    (|e_bal| <= 1e-6 relative) in the same iterations at 10 ms and 50 ms; "clip" loses 0.03-0.11 MW.
    (The first draw, t = 100 s, has two free units three links apart: at this gamma (5.24) needs
    about 4150 iterations whatever the limits do, see the slow test below.)"""
    demand, p0 = 3.71, np.full(7, 0.53)
    A = ed69.graph.adjacency()
    for t, c in ed69.cost_changes[1:8]:
        assert ed.active_set_iterations(c, A, ed69.gamma, demand) == 0  # one free unit at the optimum
        s = dataclasses.replace(ed69, costs=c)
        o = app.run_triggered(s, "triggered_icost", 0.01, p0, record=False)
        assert _kkt_and_balanced(c, o, demand), t
        assert o.iterations < 600, t
        slow = app.run_triggered(s, "triggered_icost", 0.05, p0, record=False)
        assert slow.iterations == o.iterations and np.array_equal(slow.p, o.p), t
        clip = app.run_triggered(
            dataclasses.replace(s, params=dataclasses.replace(s.params, limits="clip")), "triggered_icost", 0.01, p0
        )
        assert abs(clip.p.sum() - demand) > 0.02, t


@pytest.mark.slow
def test_ed_69bus_two_free_units_far_apart(ed69):
    """t = 100 s: the optimum has DG2 and DG5 free with DG3, DG4 saturated between them; the free
    units see each other through a Kron-reduced link of weight 1/3, and (5.24) at gamma = 0.053 needs
    about 4150 iterations: beyond the default k_max, done (KKT, balance kept) with k_max 8000."""
    t, c = ed69.cost_changes[0]
    assert t == 100.0 and ed.active_set_iterations(c, ed69.graph.adjacency(), ed69.gamma, 3.71) > 2000
    s = dataclasses.replace(ed69, costs=c, params=dataclasses.replace(ed69.params, k_max=8000))
    o = app.run_triggered(s, "triggered_icost", 0.01, np.full(7, 0.53), record=False)
    assert _kkt_and_balanced(c, o, 3.71) and 2000 < o.iterations < 8000


def sweep_instance(seed: int, span_mw=(10.0, 80.0)):
    """A seeded instance of the sweep: 3-12 units (random_instance, the Section 5.3.2 ranges by
    default), a path, a ring or a ring with chords by seed, a load of 3-97 % of the range, half of
    them from a random split, gamma 0.5-3 times "auto" (to 1.5 times the bound (5.27))."""
    rng = np.random.default_rng(10_000 + seed)
    n = int(rng.integers(3, 13))
    s = app.random_instance(
        n,
        seed,
        extra_degree=float(rng.uniform(0.5, 2)),
        load=float(rng.uniform(0.03, 0.97)),
        uneven=bool(rng.random() < 0.5),
        graph=("path", "ring", "random")[seed % 3],
        span_mw=span_mw,
    )
    return dataclasses.replace(s, gamma=s.gamma * float(rng.uniform(0.5, 3.0)))


def _binding(s, demand):
    p = ed.centralised(s.costs, demand).p_mw
    return bool(np.any(np.isclose(p, s.costs.p_min, atol=1e-9) | np.isclose(p, s.costs.p_max, atol=1e-9)))


def _sweep(seeds, span_mw=(10.0, 80.0), every=10):
    """(done, too slow for k_max, failures): the instances with binding limits that (5.24) can finish
    in k_max (active_set_iterations); every ``every``-th also through jittered links."""
    done, slow, bad = 0, 0, []
    for seed in seeds:
        s = sweep_instance(seed, span_mw)
        p0 = s.initial_mw()
        demand = float(p0.sum())
        if not _binding(s, demand):
            continue
        if ed.active_set_iterations(s.costs, s.graph.adjacency(), s.gamma, demand) > s.params.k_max:
            slow += 1
            continue
        o = app.run_triggered(s, "triggered_icost", 0.01, p0, record=False)
        if not _kkt_and_balanced(s.costs, o, demand):
            bad.append(seed)
        elif done % every == 0:
            j = app.run_triggered(s, "triggered_icost", JITTER, p0, seed=seed, record=False)
            if j.iterations != o.iterations or not np.array_equal(j.p, o.p):
                bad.append(seed)
        done += 1
    return done, slow, bad


@pytest.mark.parametrize("seed", [138, 315])
def test_saturated_tail_outlives_its_free_unit(seed):
    """Paths of 11 units with a tail of five or six saturated ones beyond the free unit next to it:
    that unit stops while the tail still holds a little carry, and the tail, left with nobody to
    take it and relaying on a closed cluster, used to run to k_max (its Jacobi relay oscillating).
    Now the tail settles and stops, and the balance is kept."""
    s = sweep_instance(seed)
    p0 = s.initial_mw()
    o = app.run_triggered(s, "triggered_icost", 0.01, p0, record=False)
    assert _kkt_and_balanced(s.costs, o, float(p0.sum())) and o.iterations < 500


@pytest.mark.slow
def test_sweep_with_binding_limits_short():
    """A few sweep instances, among them paths whose free units are cut off by saturated clusters."""
    done, _, bad = _sweep(range(20), every=4)
    assert done >= 12 and not bad


@pytest.mark.slow
@pytest.mark.extended
def test_sweep_with_binding_limits():
    """The first 175 of the 700 seeded instances of docs/dispatch.md, about 145 with binding limits
    (paths, rings, random graphs): converged within
    k_max, the optimum for the true demand with |e_bal| <= 1e-6 relative, and (one in ten) the same
    iterates through jittered links. Instances that (5.24) itself cannot finish in k_max at their
    gamma (active_set_iterations; about 1 %) are counted, not run."""
    done, slow, bad = _sweep(range(5000, 5175))
    assert done >= 125 and slow <= 0.03 * done and not bad, bad


@pytest.mark.slow
@pytest.mark.extended
def test_sweep_with_flat_marginal_costs():
    """The 69-bus kind: spans of 0.2-2 MW, so that most units end at a limit, some clusters with no
    free unit left (their carry has no price: the unit it points into takes it). About 15 % are
    too slow for k_max at their gamma (two free units far apart), and of the rest 3 in 256 (1 %)
    end off: two slow transients with two free units far apart that active_set_iterations (which
    looks at the optimum only) does not flag, and one e_bal of 1.4e-6 relative."""
    done, slow, bad = _sweep(range(100), span_mw=(0.2, 2.0), every=20)  # the first 100 of docs/dispatch.md's 300
    assert done >= 66 and len(bad) <= 0.03 * done, bad


# ---------------------------------------------------------------------------------------------
# [dispatch] in a scenario file


def write(tmp_path, body, name="d.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(body))
    return p


INLINE = """\
[case]
name = "t"

[dispatch]
costs = [
  { name = "A", c_a = 0.04, c_b = 2, p_min_mw = 0, p_max_mw = 80 },
  { name = "B", c_a = 0.03, c_b = 3, p_min_mw = 0, p_max_mw = 80 },
  { name = "C", c_a = 0.035, c_b = 4, p_min_mw = 0, p_max_mw = 80 },
]
demand_mw = 120.0
"""


def test_dispatch_only_file_with_inline_costs(tmp_path):
    sc = load_scenario(write(tmp_path, INLINE))
    d = sc.dispatch
    assert sc.system is None and sc.swarm is None
    assert d.names == ("A", "B", "C") and d.costs.c_c.tolist() == [0, 0, 0] and d.p0_mw is None
    assert d.initial_mw().tolist() == [40.0, 40.0, 40.0] and d.secondary == "incremental"
    assert d.params.limits == "carry" and d.gamma == pytest.approx(ed.auto_gamma(d.costs, d.graph.adjacency()))
    r = app.run_settings(d, [0.0], algorithms=["triggered_icost"])
    assert r["runs"][0]["cost_per_h"] == pytest.approx(ed.centralised(d.costs, 120.0).cost_per_h, abs=1e-6)


def test_names_follow_the_case_converters(tmp_path):
    """With a network the rows must be the converters of the case (order: the case's)."""
    base = load_scenario("ch3_case1")
    assert base.swarm.agents == ("DG1", "DG2")
    write(tmp_path, "name,c_a,c_b,p_min_mw,p_max_mw\nDG2,0.03,3,0,1\nDG1,0.04,2,0,1\n", "c.csv")
    p = write(
        tmp_path,
        f"""\
        extends = "{base.path}"
        [dispatch]
        costs = "c.csv"
        [dispatch.incremental]
        leader = "DG2"
        c_p = 5.0
        """,
    )
    d = load_scenario(p).dispatch
    assert d.names == ("DG1", "DG2") and d.costs.c_b.tolist() == [2.0, 3.0]
    agent = d.incremental_agent("DG1", 0.01)
    assert agent.leader == "DG2" and agent.params.c_p == 5.0 and agent.a_p == {"DG2": 1.0} and agent.a_v == {}
    assert agent.params.s_base_mw == pytest.approx(base.system.bases.s_va / 1e6)


@pytest.mark.parametrize(
    "patch, where, msg",
    [
        ("demand_mw = 120.0\nfoo = 1", "foo", "unknown key 'foo'"),
        ('demand_mw = "x"', "demand_mw", "must be a number"),
        ("demand_mw = 120.0\ngamma = 9.0", "gamma", "unstable"),
        ("demand_mw = 120.0\ngamma = { A = 1.0, B = 2.0, C = 1.0 }", "gamma", "unequal gamma"),
        ('demand_mw = 120.0\ngraph = [["A", "B"], ["B", "A"], ["B", "C"]]', "graph", "C->B|B->C"),
        ('demand_mw = 120.0\ngraph = [["A", "Z"]]', "graph", "'Z' is not a unit"),
        ("demand_mw = 120.0\ndelay_s = [0.1, -1]", "delay_s", "delay >= 0"),
        ('demand_mw = 120.0\nlimits = "cut"', "limits", "must be one of"),
        ('demand_mw = 120.0\nsecondary = "none"\n[dispatch.incremental]\nc_p = 2', "dispatch.incremental", "needs"),
        ('demand_mw = 120.0\n[dispatch.incremental]\nleader = "Q"', "leader", "not a unit"),
        ('demand_mw = 120.0\n[dispatch.incremental]\nsharing = "x"', "sharing", "must be one of"),
    ],
)
def test_bad_dispatch_values(tmp_path, patch, where, msg):
    text = INLINE.replace("demand_mw = 120.0", patch)
    p = write(tmp_path, text)
    lines = text.splitlines()
    key = where.split(".")[-1] if where != "dispatch.incremental" else "[dispatch.incremental]"
    line = next(i for i, s in enumerate(lines, 1) if s.startswith(key))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ScenarioError, match=msg) as ei:
            load_scenario(p)
    assert str(ei.value).startswith(f"{p}:{line}:")


def test_directed_but_balanced_graph_warns(tmp_path):
    ring3 = 'demand_mw = 120.0\ngraph = [["A", "B"], ["B", "C"], ["C", "A"]]'
    p = write(tmp_path, INLINE.replace("demand_mw = 120.0", ring3))
    with pytest.warns(UserWarning, match=r"d\.toml:\d+: \[dispatch\] dispatch graph not symmetric"):
        d = load_scenario(p).dispatch
    r = app.run_settings(d, [0.0], algorithms=["triggered_icost"])
    assert r["runs"][0]["p_gen_mw"] == pytest.approx(120.0, abs=1e-6)  # balanced: the total is kept


def test_bad_costs_rows_name_the_file_and_line(tmp_path):
    write(tmp_path, "name,c_a,c_b,p_min_mw,p_max_mw\nA,0.04,2,0,80\nB,0.0,3,0,80\n", "c.csv")
    p = write(tmp_path, '[dispatch]\ncosts = "c.csv"\ndemand_mw = 50.0\n')
    with pytest.raises(ScenarioError, match=r"c\.csv:3: c_a = 0 .* must be > 0"):
        load_scenario(p)
    write(tmp_path, "name,c_a,c_b,p_min_mw\nA,0.04,2,0\n", "c.csv")
    with pytest.raises(ScenarioError, match=r"c\.csv:2: missing column 'p_max_mw'"):
        load_scenario(p)
    write(tmp_path, "name,c_a,c_b,p_min_mw,p_max_mw\nA,0.04,2,0,80\nA,0.04,2,0,80\n", "c.csv")
    with pytest.raises(ScenarioError, match=r"c\.csv:3: unit name 'A' is empty or repeated"):
        load_scenario(p)
    p = write(tmp_path, "[dispatch]\ndemand_mw = 50.0\n")
    with pytest.raises(ScenarioError, match=r"d\.toml:1: \[dispatch\] missing required key 'costs'"):
        load_scenario(p)
    p = write(tmp_path, INLINE.replace("c_b = 3,", 'c_b = "x",'))
    with pytest.raises(ScenarioError, match=r"d\.toml:5: \[dispatch\] costs row 2: column 'c_b' has bad value"):
        load_scenario(p)


def test_rows_must_match_the_converters(tmp_path):
    base = load_scenario("ch3_case1")
    write(tmp_path, "name,c_a,c_b,p_min_mw,p_max_mw\nDG1,0.04,2,0,1\nDG7,0.04,2,0,1\n", "c.csv")
    p = write(tmp_path, f'extends = "{base.path}"\n[dispatch]\ncosts = "c.csv"\n')
    with pytest.raises(ScenarioError, match=r"c\.csv:3: 'DG7' is not a converter of the case"):
        load_scenario(p)
