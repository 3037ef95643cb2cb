"""Incremental secondary control (thesis Section 2.8, eqs. (2.80)-(2.100)) on the 4-DG system of
Table 2.3 / 2.5, closed around a quasi-static lossless single-bus plant (a test double: all
converters at one frequency and one voltage, droop omega = omega* - m_P P, v = E* - n_Q Q).

Expected values: Table 2.4 (eigenvalues of L^w + G^w under link loss, as printed in the thesis),
and the steady states of (2.81) on this lossless model from the derivation tables (default /
cost-based sharing at 0.8 and 1.2 times the 202.9 MW dispatch), which the Figure 2.30 claim
(cost-based always cheaper) rests on.
"""

from typing import NamedTuple

import numpy as np
import pytest

from gridswarm.agents import dispatch as ed
from gridswarm.agents.graph import remove_links_from, ring
from gridswarm.agents.incremental import IncrementalAgent, IncrementalParams, frequency_modes

NAMES = ("DG1", "DG2", "DG3", "DG4")
RING = ring(NAMES)  # (2.99)
A = np.array([[0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0]], float)
COSTS = ed.Costs.table_5_1()  # = Table 2.3
M_P = N_Q = 0.05  # Table 2.5 [pu]
SB = 100.0  # MW
P_STAR = ed.centralised(COSTS, 202.9)


class Reading(NamedTuple):
    seq: int
    t: float
    freq: float
    v: float
    p_f: float
    q_f: float
    w_star: float
    e_star: float
    m_p: float
    n_q: float
    in_service: bool = True


class Report(NamedTuple):
    src: str
    seq: int
    t: float
    dw_ref: float
    dw: float
    k_dp: float
    dv: float
    dq: float
    dc: float
    sat: int
    leader: str
    epoch: int
    active: bool = True


def plant(w_star, e_star, p_load, q_load):
    """One bus, lossless: sum P = P_load, sum Q = Q_load, common omega and |v| [pu]."""
    w_star, e_star = np.asarray(w_star), np.asarray(e_star)
    omega = (np.sum(w_star / M_P) - p_load) / (len(w_star) / M_P)
    v = (np.sum(e_star / N_Q) - q_load) / (len(e_star) / N_Q)
    return omega, v, (w_star - omega) / M_P, (e_star - v) / N_Q


def make_agents(params, costs=COSTS, period=0.01, leader="DG1"):
    agents = []
    for n in NAMES:
        a = {s: w for s, d, w in RING if d == n}
        agents.append(IncrementalAgent(n, NAMES, a, a, {}, a, leader, costs.unit(n), params, period))
    return agents


def simulate(agents, p_load, q_load, t_end, load_at=None, period=0.01, delay_steps=0, dispatch=P_STAR):
    """Closed loop from the dispatch operating point; ``load_at`` = (t, p_load, q_load) steps the load."""
    p0 = dispatch.p_mw / SB
    q0 = np.full(4, q_load / 4)
    w = 1.0 + M_P * p0  # steady state at omega = 1 pu with P = the dispatch
    e = 1.0 + N_Q * q0
    for a, p in zip(agents, dispatch.p_mw):
        a.set_dispatch(p, dispatch.lam)
    queue = [[] for _ in range(delay_steps + 1)]
    log = []
    for k in range(int(round(t_end / period))):
        t = k * period
        if load_at is not None and t >= load_at[0]:
            p_load, q_load = load_at[1], load_at[2]
        omega, v, p, q = plant(w, e, p_load, q_load)
        due = queue.pop(0)
        queue.append([])
        outs = []
        for i, a in enumerate(agents):
            r = Reading(k, t, omega, v, p[i], q[i], w[i], e[i], M_P, N_Q)
            outs.append(a.step(r, [m for m in due if m.src in a._nbrs]))
        for i, o in enumerate(outs):
            w[i], e[i] = o.omega_star, o.e_star
            if o.broadcast is not None:
                queue[-1].append(Report(NAMES[i], *o.broadcast))
        log.append((t, omega, v, p.copy(), q.copy()))
    return log


@pytest.mark.parametrize(
    "lost, eigs",
    [
        ((), [0.1864, 2, 2.4707, 4.3429]),  # Table 2.4, case 1
        ((1,), [0.1981, 1.555, 2, 3.247]),  # case 2: links from DG2 lost
        ((1, 3), [0, 1, 2, 2]),  # case 3: links from DG2 and DG4 lost (no spanning tree from DG1)
    ],
)
def test_table_2_4_eigenvalues(lost, eigs):
    lam = frequency_modes(remove_links_from(A, lost), leader=0)
    np.testing.assert_allclose(np.sort(lam.real), eigs, atol=1e-4)
    assert np.allclose(lam.imag, 0)
    assert bool(np.all(lam.real > 1e-9)) is (len(lost) < 2)  # (2.90): consensus guaranteed in cases 1, 2


@pytest.mark.parametrize(
    "factor, sharing, expect",
    [
        (0.8, "droop", [48.379, 51.220, 28.168, 34.553]),
        (0.8, "cost", [48.569, 51.105, 28.208, 34.438]),
        (1.2, "droop", [68.669, 71.510, 48.458, 54.843]),
        (1.2, "cost", [68.512, 71.606, 48.424, 54.939]),
    ],
)
def test_steady_state_sharing(factor, sharing, expect):
    """A load change away from the dispatch: the leader DG1 restores 1 pu (2.81), the deviations
    are shared as k_i DP_i = const: equally with k_i = m_P ("Default SecC"), by cost with (2.94)-(2.96)
    (expensive units rise least, fall most). With the default c_P = 1 /s the frequency comes back
    with the time constant N / c_P = 4 s of (2.81): within 1e-5 pu 26 s after this 20 % step."""
    agents = make_agents(IncrementalParams(c_v=5.0, c_q=40.0, sharing=sharing, s_base_mw=SB))
    log = simulate(agents, 2.029, 0.008, 40.0, load_at=(1.0, 2.029 * factor, 0.0096))
    dev = np.array([abs(x[1] - 1.0) for x in log])
    assert dev.max() > 4e-3 and np.all(dev[2700:] < 1e-5)
    t, omega, v, p, q = log[-1]
    assert abs(omega - 1.0) < 1e-6 and abs(v - 1.0) < 1e-6  # frequency and (leader) voltage restored
    np.testing.assert_allclose(p * SB, expect, atol=2e-3)
    assert np.ptp(q[1:]) < 1e-6  # equal reactive-power deviations (2.83) among the followers
    assert all(a.leader == "DG1" and not a.sat for a in agents)


@pytest.mark.parametrize("q_sharing", ["followers", "all"])
def test_the_voltage_leader_shares_reactive_power_only_when_asked(q_sharing):
    """Section 5.3.3: "the reactive power sharing is set equal to all converters except DG1", the
    voltage leader. With "followers" DG1 holds its DQ^ref and leaves the followers' sums; with
    "all" (A^Q of (2.99) read literally) it shares too. Either way |v| comes back to 1 pu."""
    agents = make_agents(IncrementalParams(c_v=5.0, c_q=40.0, q_sharing=q_sharing, s_base_mw=SB))
    dq_ref0 = agents[0].dq_ref
    log = simulate(agents, 2.029, 0.008, 30.0, load_at=(1.0, 2.029, 0.4))
    t, omega, v, p, q = log[-1]
    assert abs(v - 1.0) < 1e-6
    assert np.ptp(q[1:]) < 1e-6
    if q_sharing == "followers":
        assert agents[0].dq_ref == dq_ref0 and q[0] - q[1] > 0.01
    else:
        assert np.ptp(q) < 1e-6


def test_cost_based_is_cheaper_than_equal_sharing():
    cost = {}
    for sharing in ("droop", "cost"):
        for f in (0.7, 1.3):
            agents = make_agents(IncrementalParams(sharing=sharing, s_base_mw=SB))
            p = simulate(agents, 2.029, 0.008, 25.0, load_at=(0.5, 2.029 * f, 0.008))[-1][3]
            cost[sharing, f] = COSTS.total_cost(p * SB)
    for f in (0.7, 1.3):
        opt = ed.centralised(COSTS, 202.9 * f).cost_per_h
        assert opt < cost["cost", f] < cost["droop", f] < opt * 1.01  # Figure 2.30: cheaper, both close


def test_delayed_links_still_restore_frequency():
    """100 ms on every link (Section 2.8.3). With delayed neighbour values the terms (Dw_j - Dw_i)
    and k_j DP_j - k_i DP_i no longer cancel in the sum over the agents: they act like a derivative
    of the frequency error and slow the restoration (27 s to 1e-5 pu after this 10 % step, against
    23 s without delay) - the frequency still goes back to 1 pu, monotonically."""
    agents = make_agents(IncrementalParams(sharing="cost", s_base_mw=SB))
    log = simulate(agents, 2.029, 0.008, 40.0, load_at=(1.0, 2.029 * 0.9, 0.008), delay_steps=10)
    dev = np.array([abs(x[1] - 1.0) for x in log])
    assert np.all(dev[2900:] < 1e-5) and np.all(np.diff(dev[1000:]) <= 1e-12)
    assert log[-1][3].sum() == pytest.approx(2.029 * 0.9, abs=1e-9)


def test_limits_and_leader_hand_over():
    """DG1 (the leader) can only give 60 MW: after a load increase its set point is clamped, the role
    passes to the next unsaturated DG (DG2), and the frequency is still restored."""
    small = ed.Costs(NAMES, COSTS.c_a, COSTS.c_b, COSTS.c_c, COSTS.p_min, np.array([60.0, 80, 80, 80]))
    dispatch = ed.centralised(small, 202.9)
    agents = make_agents(IncrementalParams(sharing="droop", s_base_mw=SB), costs=small)
    log = simulate(agents, 2.029, 0.008, 60.0, load_at=(1.0, 2.029 * 1.2, 0.008), dispatch=dispatch)
    t, omega, v, p, q = log[-1]
    assert all(a.leader == "DG2" for a in agents) and agents[0].handovers == 1
    assert abs(omega - 1.0) < 1e-6 and abs(v - 1.0) < 1e-3
    assert agents[0].p_ref_mw == pytest.approx(60.0, abs=1e-9) and agents[0].sat == 1
    np.testing.assert_allclose(p[0] * SB, 60.0, atol=1e-4)
    rest = p[1:] * SB - dispatch.p_mw[1:]
    np.testing.assert_allclose(rest, rest.mean(), atol=1e-4)  # the others share the rest equally
    for a in agents:
        assert a.p_min - 1e-12 <= a.p_ref_t + a.dp_ref <= a.p_max + 1e-12


def test_reset_and_bumpless_dispatch_update():
    out = {}
    for mode in ("reset", "bumpless"):
        agents = make_agents(IncrementalParams(on_dispatch=mode, s_base_mw=SB))
        simulate(agents, 2.029, 0.008, 5.0, load_at=(0.5, 2.029 * 0.9, 0.008))
        a = agents[1]
        before = a.p_ref_mw
        assert abs(a.dp_ref) > 1e-3  # the secondary carries the load change
        a.set_dispatch(50.0, 6.5)
        r = Reading(9999, 99.99, 1.0, 1.0, before / SB, 0.002, 0.0, 0.0, M_P, N_Q)
        a.step(r)
        out[mode] = (a.p_ref_t * SB, a.p_ref_mw, before)
    # (after the reset / offset, the step also integrates once: a fraction of a MW)
    p_t, p_ref, before = out["reset"]
    assert before - 50.0 > 5.0
    assert p_t == pytest.approx(50.0) and p_ref == pytest.approx(50.0, abs=0.5)  # DP^ref := 0
    p_t, p_ref, before = out["bumpless"]
    assert p_t == pytest.approx(50.0) and p_ref == pytest.approx(before, abs=0.5)  # set point continuous


def test_passive_before_activation_and_bumpless_start():
    agents = make_agents(IncrementalParams(t_on=1.0, s_base_mw=SB))
    a = agents[2]
    r = Reading(0, 0.0, 1.001, 0.99, 0.4, 0.002, 1.03, 1.01, M_P, N_Q)
    o = a.step(r)
    assert (o.omega_star, o.e_star, o.broadcast) == (1.03, 1.01, None)
    o = a.step(r._replace(seq=100, t=1.0))
    assert o.broadcast is not None and o.broadcast.seq == 100
    # activation takes the set points in force: only the first Euler step moves them
    assert o.omega_star == pytest.approx(1.03, abs=0.01 * 1.0 * 0.05) and o.e_star == pytest.approx(1.01, abs=1e-3)


def test_rate_is_the_law_in_power_units():
    """One Euler step of (2.81) for DG2 (follower, in-neighbours DG1, DG3) against the law with the
    whole bracket over m_Pi (agents/incremental.py: the printed form mixes power and frequency)."""
    prm = IncrementalParams(c_p=3.0, sharing="droop", s_base_mw=SB)
    a = make_agents(prm)[1]
    a.set_dispatch(60.0, 6.7)
    r = Reading(0, 0.0, 1.002, 1.0, 0.62, 0.0, 1.0 + M_P * 0.6, 1.0, M_P, N_Q)
    a.step(r)  # activation
    dp_ref0 = a.dp_ref
    nb = [
        Report("DG1", 0, 0.0, 0.0, 0.003, 0.05 * 0.01, 0.0, 0.0, 0.0, 0, "DG1", 0),
        Report("DG3", 0, 0.0, 0.0, 0.001, 0.05 * -0.02, 0.0, 0.0, 0.0, 0, "DG1", 0),
    ]
    a.step(r._replace(seq=1, t=0.01), nb)
    dw_i, k_dp_i = 0.002, 0.05 * (0.62 - 0.60)
    law = 3.0 / M_P * sum((m.dw - dw_i) + m.k_dp - k_dp_i for m in nb)  # (2.81) in power units, g^w = g^P = 0
    assert (a.dp_ref - dp_ref0) / 0.01 == pytest.approx(law, rel=1e-12)
