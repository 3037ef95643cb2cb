"""Economic-dispatch laws (thesis Chapter 5): the centralised optimum of Table 5.1 / Table 5.3, the
proposed consensus ED per agent (5.24)-(5.25) with the saturation feed-forward (5.22), the
reference algorithm of Yang et al. (2013), the Lyapunov function (5.10)-(5.18), the iteration
eigenvalues and gamma bounds (5.27), and the weight-balance check.

Expected values come from the thesis (Table 5.3: 994.4726 $/h at 202.9 MW; Figure 5.7: lambda* =
6.6819) or from an independent solution of (5.1) (the equal-lambda optimum worked out by hand in
the derivation tables, e.g. lambda* = 6.681901, P* = [58.5238, 61.3650, 38.3129, 44.6984]); the
random instances are checked against the centralised solver, itself cross-checked with scipy.
"""

import warnings
from collections import deque

import numpy as np
import pytest

from gridswarm.agents import dispatch as ed
from gridswarm.agents.graph import adjacency, chain, ring

T51 = ed.Costs.table_5_1()
RING = ring(T51.names)  # (5.28)
A_RING = adjacency(RING, T51.names)


DEFAULT = ed.EdParams()


def network(costs, edges, gamma, p0, params=DEFAULT, kind="icost", eps=0.008, copies=1, shuffle=None):
    """Run triggered agents with direct FIFO delivery (a test double of the links: the triggered
    iterates do not depend on delays), or with ``shuffle`` (a numpy Generator) in a random order
    of all deliveries pending (any delays). Returns (agents, deliveries)."""
    names = costs.names
    ins = {n: {s: a for s, d, a in edges if d == n} for n in names}
    outs = {n: [d for s, d, _ in edges if s == n] for n in names}
    if kind == "icost":
        agents = {n: ed.IcostAgent(n, costs.unit(n), ins[n], gamma, params) for n in names}
    else:
        hops = ed.diameter(adjacency(edges, names))
        agents = {n: ed.RefAgent(n, costs.unit(n), list(ins[n]), outs[n], eps, params, hops) for n in names}
    q = deque()

    def send(src, msgs):
        q.extend((dst, m) for m in msgs for dst in outs[src])

    for n, p in zip(names, p0):
        send(n, agents[n].start(7, p))
    delivered = 0
    while q:
        if shuffle is not None:
            q.rotate(-int(shuffle.integers(len(q))))
        dst, msg = q.popleft()
        delivered += 1
        for _ in range(copies):
            send(dst, agents[dst].receive(msg))
    return agents, delivered


def final(agents):
    return np.array([a.p for a in agents.values()]), max(a.k for a in agents.values())


# ---------------------------------------------------------------------------------------------
# centralised


def test_centralised_table_5_1():
    d = ed.centralised(T51, 202.9)
    assert d.feasible
    assert d.lam == pytest.approx(6.681901, abs=1e-6)  # Figure 5.7: 6.6819
    np.testing.assert_allclose(d.p_mw, [58.5238, 61.3650, 38.3129, 44.6984], atol=1e-4)
    assert d.cost_per_h == pytest.approx(994.4726, abs=1e-4)  # Table 5.3, "Centralised"
    assert d.p_mw.sum() == pytest.approx(202.9, abs=1e-9)


@pytest.mark.parametrize(
    "demand, lam, p, cost",
    [
        (10.145, 2.811600, [10.145, 0, 0, 0], 24.406841),  # 5 % load: DG2-DG4 at P_min
        (202.9, 6.681901, [58.523762, 61.365017, 38.312871, 44.698350], 994.472585),
        (284.06, 8.120833, [76.510411, 80, 58.869041, 68.680548], 1592.178167),  # 140 %: DG2 at P_max
    ],
)
def test_centralised_load_extremes(demand, lam, p, cost):
    d = ed.centralised(T51, demand)
    assert d.feasible and d.lam == pytest.approx(lam, abs=1e-6)
    np.testing.assert_allclose(d.p_mw, p, atol=1e-6)
    assert d.cost_per_h == pytest.approx(cost, abs=1e-6)
    assert ed.is_kkt(T51, d.p_mw)


def test_centralised_infeasible():
    hi = ed.centralised(T51, 400.0)
    assert not hi.feasible and np.all(hi.p_mw == 80) and hi.cost_per_h == pytest.approx(1904.0)  # Table 5.3, Base II
    lo = ed.centralised(T51, -1.0)
    assert not lo.feasible and np.all(lo.p_mw == 0) and lo.cost_per_h == 0


@pytest.mark.parametrize("demand", [10.145, 150.0, 202.9, 284.06, 315.0])
def test_qp_cross_check_table_5_1(demand):
    a, b = ed.centralised(T51, demand), ed.qp(T51, demand)
    assert b.feasible
    np.testing.assert_allclose(b.p_mw, a.p_mw, atol=1e-6)
    assert b.cost_per_h == pytest.approx(a.cost_per_h, abs=1e-6)


def test_qp_cross_check_random():
    rng = np.random.default_rng(5)
    for _ in range(20):
        n = int(rng.integers(2, 9))
        lo = rng.uniform(0, 10, n)
        c = ed.Costs(
            tuple(f"G{i}" for i in range(n)),
            rng.uniform(0.02, 0.04, n),
            rng.uniform(2, 4, n),
            rng.uniform(0, 5, n),
            lo,
            lo + rng.uniform(10, 80, n),
        )
        demand = c.p_min.sum() + rng.uniform(0.05, 0.95) * (c.p_max - c.p_min).sum()
        a, b = ed.centralised(c, demand), ed.qp(c, demand)
        np.testing.assert_allclose(b.p_mw, a.p_mw, atol=1e-6)
        assert b.cost_per_h == pytest.approx(a.cost_per_h, rel=1e-9)


def test_costs_validation():
    with pytest.raises(ValueError, match="c_a"):
        ed.Costs(("a",), [0.0], [1.0], [0.0], [0.0], [1.0])
    with pytest.raises(ValueError, match="p_min"):
        ed.Costs(("a",), [0.1], [1.0], [0.0], [2.0], [1.0])
    u = T51.unit("DG3")
    assert (u.c_a, u.c_b, u.p_max) == (0.035, 4.0, 80.0)
    assert u.marginal(38.312871) == pytest.approx(6.681901, abs=1e-6) and u.power_at(100.0) == 80.0


# ---------------------------------------------------------------------------------------------
# the proposed consensus ED, triggered (5.24)-(5.25)


def test_triggered_icost_reaches_the_optimum():
    agents, delivered = network(T51, RING, 2.0, [50.725] * 4)
    p, k = final(agents)
    np.testing.assert_allclose(p, [58.5238, 61.3650, 38.3129, 44.6984], atol=1e-4)
    assert T51.total_cost(p) == pytest.approx(994.4726, abs=1e-4)
    assert p.sum() == pytest.approx(202.9, abs=1e-8)  # (5.21): no limit entered, no imbalance
    lam = [a.lam_v for a in agents.values()]
    np.testing.assert_allclose(lam, 6.6819, atol=1e-4)  # Figure 5.7
    assert all(a.converged and a.done for a in agents.values()) and 20 < k < 200
    # one scalar per iteration and agent while nobody is saturated: 2 links each
    assert delivered <= 2 * 4 * (k + 1)


def test_iterates_are_the_thesis_law():
    """The first iterate against (5.24)-(5.25) written out for DG1 (in-neighbours DG2, DG4)."""
    gamma, p0 = 0.5, [50.725] * 4
    lam0 = T51.marginal(p0)
    agents = {n: ed.IcostAgent(n, T51.unit(n), {s: a for s, d, a in RING if d == n}, gamma) for n in T51.names}
    msgs = {n: agents[n].start(1, 50.725) for n in T51.names}
    assert [m[0].lam_v for m in msgs.values()] == pytest.approx(lam0)
    for src in ("DG2", "DG4"):
        agents["DG1"].receive(msgs[src][0])
    expect = 50.725 + gamma * ((lam0[1] - lam0[0]) + (lam0[3] - lam0[0]))
    assert agents["DG1"].k == 1 and agents["DG1"].p == pytest.approx(expect, rel=1e-15)


def test_messages_of_other_runs_and_iterations_are_not_mixed():
    a = ed.IcostAgent("DG1", T51.unit("DG1"), {"DG2": 1.0, "DG4": 1.0}, 1.0)
    a.start(3, 50.0)
    assert a.receive(ed.EdMsg("DG2", 2, 0, 0, 100.0)) == []  # an older run: ignored
    assert a.receive(ed.EdMsg("DG2", 3, 1, 0, 100.0)) == []  # iteration 1 before 0: buffered
    assert a.k == 0
    assert a.receive(ed.EdMsg("DG9", 3, 0, 0, 100.0)) == []  # not an in-neighbour
    a.receive(ed.EdMsg("DG2", 3, 0, 0, 6.0))
    out = a.receive(ed.EdMsg("DG4", 3, 0, 0, 6.0))
    assert a.k == 1 and len(out) == 1 and out[0].k == 1 and out[0].src == "DG1"
    # a message of a later run waits for that run to start
    a.receive(ed.EdMsg("DG2", 4, 0, 0, 6.0))
    a.start(4, 50.0)
    assert a.k == 0
    out = a.receive(ed.EdMsg("DG4", 4, 0, 0, 6.0))
    assert a.k == 1


@pytest.mark.parametrize("demand", [10.145, 284.06, 314.5])
@pytest.mark.parametrize("limits", ["clip", "carry"])
def test_saturation_ends_at_a_kkt_point(demand, limits):
    """With gamma = 0.155 (the bound (5.27) as printed) from equal sharing: consensus among the free
    units and (5.5) for the saturated ones, for the run's own total; small imbalance."""
    params = ed.EdParams(limits=limits)
    agents, _ = network(T51, RING, 0.155, [demand / 4] * 4, params)
    p, _ = final(agents)
    assert all(a.converged for a in agents.values())
    assert ed.is_kkt(T51, p)
    own = ed.centralised(T51, p.sum())
    assert T51.total_cost(p) == pytest.approx(own.cost_per_h, rel=1e-6)
    e_bal = p.sum() - demand
    assert abs(e_bal) <= (0.15 if limits == "clip" else 1e-6 * demand)
    assert sum(a.entries for a in agents.values()) >= 1
    if limits == "clip":  # e_bal is what was clipped away
        assert e_bal == pytest.approx(-sum(a.clipped_mw for a in agents.values()), abs=1e-6)


def test_clip_imbalance_grows_with_gamma_and_carry_removes_it():
    """5 % load (DG2-DG4 at P_min, three adjacent saturated agents): the clipped part at the entry
    into saturation is lost with "clip" and grows with gamma; "carry" hands it back."""
    e = {}
    for limits in ("clip", "carry"):
        for gamma in (0.155, 1.0, 2.0):
            agents, _ = network(T51, RING, gamma, [10.145 / 4] * 4, ed.EdParams(limits=limits))
            p, _ = final(agents)
            assert ed.is_kkt(T51, p)
            e[limits, gamma] = p.sum() - 10.145
    assert 0 < e["clip", 0.155] < e["clip", 1.0] < e["clip", 2.0]
    assert e["clip", 1.0] > 1.0  # MW
    assert all(abs(e["carry", g]) < 1e-6 * 10.145 for g in (0.155, 1.0, 2.0))


def test_relay_sub_rounds_for_adjacent_saturated_agents():
    """DG3 has two saturated neighbours at 5 % load: it refines its relay value over sub-rounds,
    and more sub-rounds bring the clip imbalance down towards the exact (harmonic) relay."""
    seen = []
    for rounds in (0, 1, 8, 30):  # (limits "clip": the plain Jacobi relay)
        agents, _ = network(T51, RING, 0.155, [10.145 / 4] * 4, ed.EdParams(limits="clip", relay_rounds=rounds))
        p, _ = final(agents)
        seen.append(abs(p.sum() - 10.145))
    assert seen[0] > seen[1] > seen[2] >= seen[3] - 1e-3
    assert seen[3] == pytest.approx(0.125, abs=0.01)  # the exact relay: about +0.12 MW at gamma = 0.155


def test_carry_travels_beside_the_price():
    """5 % load (DG2-DG4 run into P_min, DG3 between two saturated neighbours): what a unit could not
    take rides in the carry field, never in lambda_v. Free agents send no carry, the saturated ones
    end on the relay value (5.22) of their in-neighbours, and the total is kept to round-off."""
    names = T51.names
    ins = {n: {s: a for s, d, a in RING if d == n} for n in names}
    agents = {n: ed.IcostAgent(n, T51.unit(n), ins[n], 1.0) for n in names}
    sent, q = [], deque()
    for n in names:
        q.extend(agents[n].start(1, 10.145 / 4))
    while q:
        m = q.popleft()
        sent.append(m)
        for dst in (d for s, d, _ in RING if s == m.src):
            q.extend(agents[dst].receive(m))
    assert all(m.carry == 0.0 for m in sent if not m.sat)
    assert max(abs(m.carry) for m in sent if m.sat) > 0.1  # the overshoot at the entry into P_min [MW]
    p, k = final(agents)
    assert ed.is_kkt(T51, p) and abs(p.sum() - 10.145) < 1e-8 and k < 100
    lam = {n: a.lam_v for n, a in agents.items()}
    for n in ("DG2", "DG3", "DG4"):
        assert agents[n].sat == -1
        assert lam[n] == pytest.approx(ed.relay_value([(1.0, lam[j]) for j in ins[n]]), abs=1e-6)


def test_stopped_in_neighbour_is_left_out():
    """A stopped in-neighbour takes no increment any more, so the edge to it carries none (its held
    value would inject gamma a_ij (lambda_v,j - lambda_v,i) every iteration, (5.21)); once every
    in-neighbour has stopped, the agent stops too."""
    u = T51.unit("DG1")
    a = ed.IcostAgent("DG1", u, {"DG2": 1.0, "DG4": 1.0}, 1.0)
    a.start(1, 50.0)
    a.receive(ed.EdMsg("DG2", 1, 0, 0, 9.0, done=True))
    a.receive(ed.EdMsg("DG4", 1, 0, 0, 6.0))
    assert a.k == 1 and a.p == pytest.approx(50.0 + (6.0 - u.marginal(50.0)), rel=1e-15)
    assert not a.done
    a.receive(ed.EdMsg("DG4", 1, 1, 0, 6.0, done=True))
    assert a.done and a.converged and a.k == 2


def test_released_unit_advertises_its_own_cost():
    """The exit rule releases a unit at P_min (its in-neighbours' mean is above its marginal cost
    there) while its step still points outwards (here the residual of its relay sub-rounds): it
    stays free at P_min for that iteration, keeps the rest as carry and advertises its own marginal
    cost, so that its neighbours can pull it up (re-entering at once, it would relay for ever a
    value that should release it)."""
    u = ed.UnitCost(0.05, 4.0, 0.0, 10.0, 50.0)  # marginal cost 5 at P_min
    a = ed.IcostAgent("A", u, {"B": 1.0}, 0.5)
    a.start(1, 10.0)
    assert a.sat == -1
    a.receive(ed.EdMsg("B", 1, 0, 0, 5.2, last=False, sat=1))  # B saturated too: relay sub-rounds
    a.receive(ed.EdMsg("B", 1, 0, 1, 5.1, sat=1))
    assert a.k == 1 and a.sat == 0 and a.p == 10.0 and a.carry_mw < 0
    assert a.lam_v == pytest.approx(5.0)


@pytest.mark.parametrize("kind", ["icost", "ref"])
def test_duplicate_deliveries_change_nothing(kind):
    """A message delivered twice (a retransmission) is taken once; 5 % load has relay sub-rounds."""
    once, _ = network(T51, RING, 1.0, [10.145 / 4] * 4, kind=kind)
    twice, _ = network(T51, RING, 1.0, [10.145 / 4] * 4, kind=kind, copies=2)
    np.testing.assert_array_equal(final(once)[0], final(twice)[0])
    assert final(once)[1] == final(twice)[1]


def test_exit_rule_releases_units_that_should_leave_their_limits():
    """Start with DG1, DG2 at P_max and DG4 at P_min: at 202.9 MW the optimum has no unit at a
    limit, so without an exit from saturation (5.22) would keep them there for ever."""
    agents, _ = network(T51, RING, 1.0, [80.0, 80.0, 42.9, 0.0])
    p, _ = final(agents)
    np.testing.assert_allclose(p, [58.5238, 61.3650, 38.3129, 44.6984], atol=1e-4)
    assert abs(p.sum() - 202.9) < 1e-6


def test_stays_saturated_rule():
    u = T51.unit("DG2")  # marginal cost 3 at P_min, 7.8 at P_max
    assert ed.stays_saturated(1, 8.0, u) and not ed.stays_saturated(1, 7.7, u)
    assert ed.stays_saturated(-1, 2.9, u) and not ed.stays_saturated(-1, 3.1, u)
    assert ed.relay_value([(1.0, 4.0), (3.0, 8.0)]) == pytest.approx(7.0)
    assert ed.ed_increment(5.0, [(1.0, 6.0), (2.0, 4.0)], 0.5) == pytest.approx(0.5 * (1.0 - 2.0))


def _random_case(rng, from_optimum: bool):
    """Random units (Section 5.3.2 ranges), a ring plus random chords, and an operating point: a
    random split of the demand, or (``from_optimum``) the optimum with the free units' outputs
    perturbed, so that the units at a binding limit start there."""
    n = int(rng.integers(3, 8))
    names = tuple(f"G{i}" for i in range(n))
    lo = rng.uniform(0, 10, n)
    costs = ed.Costs(
        names, rng.uniform(0.02, 0.04, n), rng.uniform(2, 4, n), np.zeros(n), lo, lo + rng.uniform(10, 80, n)
    )
    edges = set(ring(names))
    for _ in range(int(rng.integers(0, n))):
        i, j = rng.choice(n, 2, replace=False)
        edges |= {(names[i], names[j], 1.0), (names[j], names[i], 1.0)}
    demand = lo.sum() + rng.uniform(0.05, 0.95) * (costs.p_max - lo).sum()
    if from_optimum:
        p0 = ed.centralised(costs, demand).p_mw.copy()
        free = np.flatnonzero((p0 > costs.p_min + 1e-6) & (p0 < costs.p_max - 1e-6))
        if len(free) >= 2:
            room = np.minimum(p0[free] - costs.p_min[free], costs.p_max[free] - p0[free])
            d = rng.uniform(-1, 1, len(free)) * room
            d -= d.mean()
            p0[free] += np.clip(d, -room, room) * 0.9
    else:
        p0 = np.clip(lo + rng.dirichlet(np.ones(n)) * (demand - lo.sum()), lo, costs.p_max)
    return costs, sorted(edges), p0


def _binding(costs, demand):
    d = ed.centralised(costs, demand)
    return np.any(np.isclose(d.p_mw, costs.p_min, atol=1e-9) | np.isclose(d.p_mw, costs.p_max, atol=1e-9))


@pytest.mark.slow
def test_random_instances_with_binding_limits():
    """200 seeded instances whose optimum has binding limits, default settings: the triggered
    consensus ends at the centralised optimum for its own final total (1e-6 relative), and at the
    one for the true demand whenever no unit ran into a limit during the run; with the default
    limits "carry" the total is in fact kept in every instance."""
    rng = np.random.default_rng(2024)
    done = untouched = 0
    while done < 200:
        costs, edges, p0 = _random_case(rng, from_optimum=done % 3 == 0)
        demand = float(p0.sum())
        if not _binding(costs, demand):
            continue
        gamma = ed.auto_gamma(costs, adjacency(edges, costs.names)) * rng.uniform(0.5, 3.0)  # to 1.5x (5.27)
        agents, _ = network(costs, edges, gamma, p0)
        p, _ = final(agents)
        assert all(a.converged for a in agents.values()), done
        own = ed.centralised(costs, float(p.sum()))
        assert costs.total_cost(p) == pytest.approx(own.cost_per_h, rel=1e-6), done
        true = ed.centralised(costs, demand)
        if sum(a.entries for a in agents.values()) == 0:
            untouched += 1
            assert costs.total_cost(p) == pytest.approx(true.cost_per_h, rel=1e-6), done
        assert p.sum() == pytest.approx(demand, rel=1e-6), done
        done += 1
    assert untouched >= 30


@pytest.mark.slow
def test_random_instances_clip():
    """The equations as printed (limits "clip"): optimal for the run's own total, and the imbalance
    is exactly what was clipped away."""
    rng = np.random.default_rng(99)
    done = 0
    while done < 60:
        costs, edges, p0 = _random_case(rng, from_optimum=False)
        demand = float(p0.sum())
        if not _binding(costs, demand):
            continue
        gamma = ed.auto_gamma(costs, adjacency(edges, costs.names))
        agents, _ = network(costs, edges, gamma, p0, ed.EdParams(limits="clip", relay_rounds=8))
        p, _ = final(agents)
        assert all(a.converged for a in agents.values())
        own = ed.centralised(costs, float(p.sum()))
        assert costs.total_cost(p) == pytest.approx(own.cost_per_h, rel=1e-6)
        assert p.sum() - demand == pytest.approx(-sum(a.clipped_mw for a in agents.values()), abs=1e-5)
        done += 1


def test_random_instances_interior_optimum():
    """Instances with no binding limit at the optimum, started inside the limits: the optimum for
    the true demand whenever no limit is entered on the way."""
    rng = np.random.default_rng(7)
    done = 0
    while done < 50:
        costs, edges, p0 = _random_case(rng, from_optimum=False)
        demand = float(p0.sum())
        if _binding(costs, demand) or np.any((p0 <= costs.p_min) | (p0 >= costs.p_max)):
            continue
        agents, _ = network(costs, edges, ed.auto_gamma(costs, adjacency(edges, costs.names)), p0)
        p, _ = final(agents)
        if sum(a.entries for a in agents.values()):
            continue
        true = ed.centralised(costs, demand)
        assert costs.total_cost(p) == pytest.approx(true.cost_per_h, rel=1e-6)
        np.testing.assert_allclose(p, true.p_mw, atol=1e-4)
        done += 1


# ---------------------------------------------------------------------------------------------
# reference algorithm (Yang et al. 2013)


def test_triggered_reference_converges_with_more_iterations():
    ref, _ = network(T51, RING, None, [50.725] * 4, kind="ref", eps=0.008)
    p, k_ref = final(ref)
    assert T51.total_cost(p) == pytest.approx(994.4726, abs=1e-4) and p.sum() == pytest.approx(202.9, abs=1e-4)
    assert all(a.converged for a in ref.values())
    icost, _ = network(T51, RING, ed.auto_gamma(T51, A_RING), [50.725] * 4)
    assert final(icost)[1] < k_ref


def test_reference_keeps_the_balance_with_limits():
    ref, _ = network(T51, RING, None, [284.06 / 4] * 4, kind="ref", eps=0.008)
    p, _ = final(ref)
    assert p.sum() == pytest.approx(284.06, abs=1e-4)
    np.testing.assert_allclose(p, [76.510411, 80, 58.869041, 68.680548], atol=1e-3)


def test_reference_update_is_column_stochastic():
    """y keeps sum y + sum P: shares 1/(1 + out-degree) (the ring: 1/3 everywhere)."""
    assert ed.ref_lambda(3.0, [6.0, 9.0], 0.01, 100.0) == pytest.approx(6.0 + 1.0)
    assert ed.ref_mismatch(1.0, [2.0, 3.0], 0.5) == pytest.approx(5.5)
    a = ed.RefAgent("DG1", T51.unit("DG1"), ["DG2", "DG4"], ["DG2", "DG4"], 0.008)
    (m,) = a.start(1, 50.0)
    assert m.lam == pytest.approx(T51.unit("DG1").marginal(50.0)) and m.y_share == 0.0
    assert a.share == pytest.approx(1 / 3)


# ---------------------------------------------------------------------------------------------
# from any start: the demand kept and the optimum reached (seeded random instances)

STARTS = ("balanced", "split", "beyond")


def _symmetric_graph(rng, names, kind):
    """A random connected symmetric graph: a path, a ring with chords, or a random tree (each unit
    joins an earlier one) with chords."""
    n = len(names)
    chords = [tuple(int(v) for v in rng.choice(n, 2, replace=False)) for _ in range(int(rng.integers(0, n)))]
    pairs = {
        "path": [(i, i + 1) for i in range(n - 1)],
        "ring": [(i, (i + 1) % n) for i in range(n)] + chords,
        "tree": [(int(rng.integers(0, i)), i) for i in range(1, n)] + chords,
    }[kind]
    return sorted({e for i, j in pairs for e in ((names[i], names[j], 1.0), (names[j], names[i], 1.0))})


def saturating_instance(seed):
    """(costs, edges, gamma, start, demand): 3-10 units with the ranges of Section 5.3.2, a demand
    whose optimum has a unit at a limit, a graph of :func:`_symmetric_graph` (by seed), gamma 0.5-2
    times "auto", and a start with the same total: the balanced start (the equal share within
    the limits), a random split, or every unit beyond a limit (by seed; both of the latter put
    units outside [P_min, P_max], as a measured point can be)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 11))
    names = tuple(f"G{i + 1}" for i in range(n))
    lo = rng.uniform(0, 10, n)
    costs = ed.Costs(
        names, rng.uniform(0.02, 0.04, n), rng.uniform(2, 4, n), np.zeros(n), lo, lo + rng.uniform(10, 80, n)
    )
    while True:
        demand = float(lo.sum() + rng.uniform(0.03, 0.97) * (costs.p_max - lo).sum())
        if _binding(costs, demand):
            break
    edges = _symmetric_graph(rng, names, ("path", "ring", "tree")[seed % 3])
    gamma = ed.auto_gamma(costs, adjacency(edges, names)) * rng.uniform(0.5, 2.0)
    start = STARTS[(seed // 3) % 3]
    if start == "balanced":
        p0 = ed.balanced_start(costs, demand)
    elif start == "split":
        p0 = demand * rng.dirichlet(np.full(n, 0.5)) + rng.normal(0, 10, n)
    else:
        p0 = np.where(rng.random(n) < 0.5, lo - rng.uniform(1, 20, n), costs.p_max + rng.uniform(1, 20, n))
    if start != "balanced":
        p0 = p0 + (demand - p0.sum()) / n
    return costs, edges, gamma, p0, demand


def _demand_kept_at_the_optimum(costs, p, demand, agents):
    """Converged, sum P = P_L within n eps_p (balance_tolerance), inside the limits, and the
    optimum for P_L (KKT (5.4)-(5.5) within the accumulated stopping tolerance, the cost of the
    centralised bisection and of scipy's QP)."""
    tol = ed.balance_tolerance(costs.n, DEFAULT.eps_p)
    cost = ed.centralised(costs, demand).cost_per_h
    return (
        all(a.converged for a in agents.values())
        and abs(p.sum() - demand) <= tol
        and bool(np.all((p >= costs.p_min) & (p <= costs.p_max)))
        and ed.is_kkt(costs, p, tol_lam=1e-4)
        and costs.total_cost(p) == pytest.approx(cost, rel=1e-6)
        and ed.qp(costs, demand).cost_per_h == pytest.approx(cost, rel=1e-7)
    )


def _projection(target, lo, hi, total):
    """scipy's min |P - target|^2 on {sum P = total, lo <= P <= hi} (SLSQP)."""
    from scipy.optimize import minimize

    res = minimize(
        lambda x: 0.5 * np.sum((x - target) ** 2),
        np.clip(target, lo, hi),
        jac=lambda x: x - target,
        bounds=list(zip(lo, hi)),
        constraints=[{"type": "eq", "fun": lambda x: x.sum() - total}],
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 500},
    )
    return res.x


def test_balanced_start_is_the_projection_of_the_equal_share():
    """sum = P_L within the limits, and the Euclidean projection of the equal share onto that set
    (scipy's QP as the independent check)."""
    for seed in range(40):
        costs, _, _, _, demand = saturating_instance(seed)
        p = ed.balanced_start(costs, demand)
        assert p.sum() == pytest.approx(demand, rel=1e-13) and np.all((p >= costs.p_min) & (p <= costs.p_max))
        share = np.full(costs.n, demand / costs.n)
        np.testing.assert_allclose(p, _projection(share, costs.p_min, costs.p_max, demand), atol=1e-6)
    with pytest.raises(ValueError, match="outside what the units can give"):
        ed.balanced_start(T51, 321.0)


@pytest.mark.parametrize("kind", ["icost", "ref"])
def test_any_start_keeps_the_demand_at_the_optimum(kind):
    """Seeded random instances with units bound at P_max and at P_min, starts inside and outside
    the limits, paths, rings with chords and trees: both triggered algorithms end at the optimum
    for the demand of the start, sum P within n eps_p of it (before: a start outside the limits
    was clipped, and that part of the demand was lost)."""
    bound = set()
    for seed in (0, 1, 2, 3, 4, 5, 6, 16, 8):  # every graph with every start
        costs, edges, gamma, p0, demand = saturating_instance(seed)
        agents, _ = network(costs, edges, gamma, p0, kind=kind)
        p, _ = final(agents)
        assert _demand_kept_at_the_optimum(costs, p, demand, agents), seed
        opt = ed.centralised(costs, demand).p_mw
        bound |= {"max"} if np.any(opt >= costs.p_max) else set()
        bound |= {"min"} if np.any(opt <= costs.p_min) else set()
    assert bound == {"max", "min"}


@pytest.mark.parametrize("kind", ["icost", "ref"])
def test_any_start_same_iterates_in_any_delivery_order(kind):
    """The result does not depend on the order in which the messages arrive (any link delays):
    the same P and iterations to the last bit, also for the reference algorithm's stop."""
    for seed in (1, 4, 16):
        costs, edges, gamma, p0, _ = saturating_instance(seed)
        fifo, _ = network(costs, edges, gamma, p0, kind=kind)
        mixed, _ = network(costs, edges, gamma, p0, kind=kind, shuffle=np.random.default_rng(seed))
        assert np.array_equal(final(fifo)[0], final(mixed)[0]) and final(fifo)[1] == final(mixed)[1], seed


def test_start_beyond_a_limit_with_clip_is_counted():
    """limits = "clip" (the equations as printed) loses what crosses a limit, the start included:
    e_bal is exactly minus what the agents clipped."""
    for seed in (4, 5, 13, 14):
        costs, edges, gamma, p0, demand = saturating_instance(seed)
        agents, _ = network(costs, edges, gamma, p0, ed.EdParams(limits="clip", relay_rounds=8))
        p, _ = final(agents)
        assert all(a.converged for a in agents.values()) and ed.is_kkt(costs, p, tol_lam=1e-4)
        assert p.sum() - demand == pytest.approx(-sum(a.clipped_mw for a in agents.values()), abs=1e-5)


def test_start_is_reported_as_given():
    """P*_i(0) is the measured P_i as it is (5.20), also beyond a limit: what an agent reports at
    k = 0 (its DispatchStatus in a plant run) sums to the demand the run must keep."""
    a = ed.IcostAgent("DG1", T51.unit("DG1"), {"DG2": 1.0, "DG4": 1.0}, 1.0)
    a.start(1, 95.0)
    assert a.result().p_mw == 95.0 and a.result().k == 0 and a.sat == 0
    a.receive(ed.EdMsg("DG2", 1, 0, 0, 6.0))
    a.receive(ed.EdMsg("DG4", 1, 0, 0, 6.0))
    assert a.p == 80.0 and a.sat == 1 and a.carry_mw == pytest.approx(95.0 + 2 * (6.0 - 9.6) - 80.0)
    r = ed.RefAgent("DG1", T51.unit("DG1"), ["DG2"], ["DG2"], 0.008)
    (m,) = r.start(1, 95.0)
    assert r.p == 80.0 and m.lam == pytest.approx(8.4) and m.y_share == pytest.approx(15.0 / 2)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["icost", "ref"])
def test_any_start_sweep(kind):
    """200 instances of the kind above (about 15 s of CPU for T. icost, 5 s for T. ref.). Counted,
    not checked (4 and 2 of them): the instances that (5.24) itself cannot finish in k_max at
    their gamma (active_set_iterations), and those the reference algorithm does not finish in
    k_max at epsilon = 0.008 (its own speed: they converge, balanced, with a larger k_max)."""
    done, slow = 0, []
    for seed in range(1000, 1200):
        costs, edges, gamma, p0, demand = saturating_instance(seed)
        if kind == "icost" and ed.active_set_iterations(costs, adjacency(edges, costs.names), gamma, demand) > 2000:
            slow.append(seed)
            continue
        agents, _ = network(costs, edges, gamma, p0, kind=kind)
        p, _ = final(agents)
        if kind == "ref" and not all(a.converged for a in agents.values()):
            slow.append(seed)
            continue
        assert _demand_kept_at_the_optimum(costs, p, demand, agents), seed
        done += 1
    assert len(slow) <= 0.03 * done, slow


# ---------------------------------------------------------------------------------------------
# Lyapunov function, eigenvalues, gamma bounds


def test_lyapunov_non_increasing_continuous():
    """(5.6)-(5.7) without limits or delays, integrated with RK4 from an uneven start: W of (5.10)
    never increases, dW/dt of (5.18) matches the slope of W, and the sum of P* is kept (5.21)."""
    wide = ed.Costs(T51.names, T51.c_a, T51.c_b, T51.c_c, np.full(4, -1e3), np.full(4, 1e3))
    units = [wide.unit(n) for n in wide.names]
    ins = [[(a, wide.names.index(s)) for s, d, a in RING if d == n] for n in wide.names]
    gamma_c = 1.5  # MW/s per $/MWh

    def rate(p):
        lam = [u.marginal(x) for u, x in zip(units, p)]
        return np.array([ed.ed_increment(lam[i], [(a, lam[j]) for a, j in ins[i]], gamma_c) for i in range(4)])

    p, h = np.array([90.0, 20.0, 60.0, 32.9]), 0.02
    ws, dws = [], []
    for _ in range(5000):  # 100 s: the slowest mode decays as exp(-0.12 gamma_c t)
        lam = wide.marginal(p)
        ws.append(ed.lyapunov_w(A_RING, lam))
        dws.append(ed.lyapunov_dw(A_RING, wide.c_a, gamma_c, lam))
        k1 = rate(p)
        k2 = rate(p + h / 2 * k1)
        k3 = rate(p + h / 2 * k2)
        k4 = rate(p + h * k3)
        p = p + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    ws = np.array(ws)
    assert ws[0] > 10 and np.all(np.diff(ws) <= 1e-12)
    slope = (ws[2:] - ws[:-2]) / (2 * h)
    np.testing.assert_allclose(slope[:200], np.array(dws)[1:201], rtol=1e-3, atol=1e-9)
    assert p.sum() == pytest.approx(202.9, abs=1e-9)
    np.testing.assert_allclose(p, [58.5238, 61.3650, 38.3129, 44.6984], atol=1e-3)


def test_iteration_eigenvalues_and_gamma_bounds():
    x = ed.iteration_eigs(T51, A_RING)
    np.testing.assert_allclose(x, [0, 0.1200, 0.14917, 0.27083], atol=1e-5)
    gamma = 2.0
    np.testing.assert_allclose(
        np.sort(np.linalg.eigvals(ed.iteration_matrix(T51, A_RING, gamma)).real), np.sort(1 - gamma * x), atol=1e-12
    )
    b = ed.gamma_bounds(T51, A_RING)
    assert b.printed == pytest.approx(0.1550, abs=1e-4)
    assert b.reconstructed == pytest.approx(4.1667, abs=1e-4)
    assert b.stability == pytest.approx(7.385, abs=1e-3)
    assert ed.auto_gamma(T51, A_RING) == pytest.approx(4.1667 / 2, abs=1e-4)


def test_gamma_above_the_stability_bound_does_not_converge():
    params = ed.EdParams(k_max=300)
    ok, _ = network(T51, RING, 7.0, [50.725] * 4, params)
    bad, _ = network(T51, RING, 7.8, [50.725] * 4, params)
    assert all(a.converged for a in ok.values())
    assert not any(a.converged for a in bad.values())


# ---------------------------------------------------------------------------------------------
# the condition behind (5.21)


def test_balance_check_rejects_asymmetric_graph_and_unequal_gamma():
    names = T51.names
    with pytest.raises(ValueError, match=r"DG1->DG2|DG2->DG1"):
        ed.check_balance(names, chain(names), 1.0)  # the directed chain of Fig. C.3
    with pytest.raises(ValueError, match="unequal gamma"):
        ed.check_balance(names, RING, {"DG1": 1.0, "DG2": 2.0, "DG3": 1.0, "DG4": 1.0})
    with pytest.raises(ValueError, match=r"DG3->DG2|DG2->DG3"):
        ed.check_balance(names, [e for e in RING if e[:2] != ("DG3", "DG2")], 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ed.check_balance(names, RING, 1.0)
    directed_ring = [(names[i], names[(i + 1) % 4], 1.0) for i in range(4)]
    with pytest.warns(UserWarning, match="not symmetric"):
        ed.check_balance(names, directed_ring, 1.0)  # weight-balanced: sum P* is still kept


def test_directed_unbalanced_graph_loses_the_balance():
    """Why the check exists: on the directed chain DG1 -> DG2 -> DG3 -> DG4 the total drifts."""
    agents, _ = network(T51, chain(T51.names), 0.5, [50.725] * 4, ed.EdParams(k_max=400))
    p, _ = final(agents)
    assert abs(p.sum() - 202.9) > 1.0
