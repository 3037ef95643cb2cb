"""Consensus secondary control (thesis Sections 2.7.1-2.7.3) on a quasi-static toy microgrid.

Toy network (pu, lossless, algebraic; our choice): N droop sources share one load bus.
* Frequency: omega_i = omega*_i - m_Pi P_i with a common omega and sum_i P_i = P_load, hence
  omega = (sum omega*_i / m_Pi - P_load) / sum 1/m_Pi and P_i = (omega*_i - omega) / m_Pi.
* Voltage: v_i = E*_i - n_Qi Q_i, source i reaches the load bus (voltage V_L) through a reactance
  X_i with the linearised flow Q_i = (v_i - V_L) / X_i, and sum_i Q_i = Q_load. So
  Q_i = (E*_i - V_L) / (X_i + n_Qi). Unequal X_i make voltage consensus and Q sharing exclusive,
  as in the thesis (Section 2.7.1).
Lockstep like the swarm: every agent steps on Meas(k) with the deliveries due at k, then the set
points change; a message sent at k is delivered at k + delay (in periods).
"""

import numpy as np
import pytest

from gridswarm.agents.graph import CommGraph
from gridswarm.agents.secondary import LocalMeas, NeighbourValue, SecondaryAgent, SecondaryParams, consensus_rates
from gridswarm.bridge.messages import Consensus, Meas

T_S = 0.01
M_P = np.array([0.05, 0.04, 0.03, 0.06])
N_Q = np.array([0.05, 0.04, 0.05, 0.03])
X = np.array([0.05, 0.10, 0.15, 0.08])
NAMES = ["DG1", "DG2", "DG3", "DG4"]
CHAIN = tuple((NAMES[i - 1], NAMES[i], 1.0) for i in range(1, 4))
GRAPH = CommGraph(tuple(NAMES), CHAIN, {"DG1": 1.0})


def toy(w_star, e_star, p_load, q_load):
    omega = (np.sum(w_star / M_P) - p_load) / np.sum(1 / M_P)
    p = (w_star - omega) / M_P
    v_load = (np.sum(e_star / (X + N_Q)) - q_load) / np.sum(1 / (X + N_Q))
    q = (e_star - v_load) / (X + N_Q)
    return omega, p, e_star - N_Q * q, q


def params(**kw):
    return SecondaryParams(**kw)


def simulate(par, steps, delay=1, load=lambda t: (1.0, 0.6)):
    """Run the swarm; returns (agents, history of (t, omega, p, v, q, w_star, e_star))."""
    agents = [SecondaryAgent(n, GRAPH.in_neighbours(n), GRAPH.pinning.get(n, 0.0), par, T_S) for n in NAMES]
    w_star = 1.0 + M_P * np.array([0.3, 0.2, 0.4, 0.1]) + 0.01  # consistent but unshared, off-nominal
    e_star = np.array([1.05, 1.04, 1.06, 1.03])
    queue, hist = [], []
    for k in range(steps):
        t = k * T_S
        omega, p, v, q = toy(w_star, e_star, *load(t))
        hist.append((t, omega, p, v, q, w_star.copy(), e_star.copy()))
        due = [(dst, msg) for at, dst, msg in queue if at == k]
        queue = [x for x in queue if x[0] > k]
        new_w, new_e = w_star.copy(), e_star.copy()
        for i, ag in enumerate(agents):
            meas = Meas(ag.name, k, t, omega, v[i], p[i], q[i], v[i], 0.0, w_star[i], e_star[i], M_P[i], N_Q[i])
            out = ag.step(meas, [msg for dst, msg in due if dst == ag.name])
            new_w[i], new_e[i] = out.omega_star, out.e_star
            if out.broadcast is not None:
                msg = Consensus(ag.name, *out.broadcast)
                queue += [(k + delay, dst, msg) for dst in GRAPH.out_neighbours(ag.name)]
        w_star, e_star = new_w, new_e
    return agents, hist


def spread(x):
    return float(np.max(x) - np.min(x))


def test_rates_formula_and_pinning():
    p = params(c_f=2.0, c_v=3.0, B=1.0, beta=0.5, omega_ref=1.0, v_ref=1.02)
    own = LocalMeas(omega=0.998, v=1.01, p=0.4, q=0.2, m_p=0.05, n_q=0.04)
    nb = {"a": NeighbourValue(0.997, 0.03, 0.01, 0.99), "b": NeighbourValue(0.999, 0.01, 0.005, 1.0)}
    a = {"a": 1.0, "b": 0.5, "c": 1.0}  # c has sent nothing: not in the sums
    dw, de = consensus_rates(own, nb, a, 1.0, p)
    ew = (0.998 - 1.0) + 1.0 * ((0.998 - 0.997) + (0.02 - 0.03)) + 0.5 * ((0.998 - 0.999) + (0.02 - 0.01))
    ev = (1.01 - 1.02) + 1.0 * (0.5 * (1.01 - 0.99) + (0.008 - 0.01)) + 0.5 * (0.5 * (1.01 - 1.0) + (0.008 - 0.005))
    assert dw == pytest.approx(-2.0 * ew, abs=1e-15) and de == pytest.approx(-3.0 * ev, abs=1e-15)
    arr = consensus_rates(LocalMeas(*(np.full(2, x) for x in own)), nb, a, 1.0, p)  # vectorises
    assert np.allclose(arr[0], dw) and np.allclose(arr[1], de)


def test_follower_error_is_plain_consensus_on_omega_star():
    """With omega_j + m_Pj P_j = omega*_j (the droop at steady state), e_i = sum a_ij (w*_i - w*_j)."""
    rng = np.random.default_rng(1)
    p = params(c_f=1.7)
    for _ in range(20):
        w_i, w_j, m_i, m_j, p_i, p_j = rng.uniform(0.01, 1.1, 6)
        own = LocalMeas(w_i - m_i * p_i, 1.0, p_i, 0.0, m_i, 0.0)
        nb = {"j": NeighbourValue(w_j - m_j * p_j, m_j * p_j, 0.0, 1.0)}
        assert consensus_rates(own, nb, {"j": 0.8}, 0.0, p)[0] == pytest.approx(-1.7 * 0.8 * (w_i - w_j), abs=1e-12)
    # and in closed loop with a 3-period delay: w*_i(k+1) = w*_i(k) - T_s c_f (w*_i(k) - w*_j(k - 3))
    _, hist = simulate(params(), 300, delay=3)
    w = np.array([h[5] for h in hist])
    for i in (1, 2, 3):
        pred = w[3:-1, i] - T_S * (w[3:-1, i] - w[:-4, i - 1])
        assert np.allclose(w[4:, i], pred, atol=1e-13)


def test_step_is_euler_of_rates_and_buffers():
    p = params(c_f=1.0, c_v=1.0, t_on=0.05)
    ag = SecondaryAgent("DG2", GRAPH.in_neighbours("DG2"), 0.0, p, T_S)

    def meas(k, w_star=1.02, e_star=1.03):
        return Meas("DG2", k, k * T_S, 0.999, 1.01, 0.4, 0.3, 1.0, 0.0, w_star, e_star, 0.05, 0.04)

    def dlv(seq, omega, mp_p=0.02):
        return Consensus("DG1", seq, seq * T_S, omega, mp_p, 0.01, 1.0)

    # before t_on: follows the plant's set points, sends nothing
    for k, ws in enumerate((1.02, 1.021, 1.022, 1.023, 1.024)):
        sp, _, msg = ag.step(meas(k, w_star=ws), [])
        assert msg is None and sp == ws and not ag.active
    # activation: starts from the set points in force; no neighbour value yet -> holds
    sp = ag.step(meas(5, w_star=1.025), [])
    msg = sp.broadcast
    assert ag.active and msg is not None and msg.mp_p == pytest.approx(0.02) and msg.nq_q == pytest.approx(0.012)
    assert msg.seq == 5 and sp.omega_star == 1.025 and sp.e_star == 1.03 and ag.sent == 1
    # with a held neighbour value: Euler of consensus_rates
    sp = ag.step(meas(6), [dlv(5, 0.998)])
    dw, de = consensus_rates(
        LocalMeas.of(meas(6)), {"DG1": NeighbourValue(0.998, 0.02, 0.01, 1.0)}, {"DG1": 1.0}, 0.0, p
    )
    assert sp.omega_star == pytest.approx(1.025 + T_S * dw, abs=1e-15) and sp.e_star == pytest.approx(
        1.03 + T_S * de, abs=1e-15
    )
    w0 = sp.omega_star
    sp = ag.step(meas(7), [dlv(4, 0.9)])  # older than the held one: ignored
    assert ag.held["DG1"].seq == 5 and ag.ignored == 1
    assert sp.omega_star == pytest.approx(w0 + T_S * dw, abs=1e-15)
    ag.drop_neighbour("DG1")  # liveliness lost: leaves the sums, set points held
    w1 = ag.step(meas(8), [])[0]
    assert ag.step(meas(9), [])[0] == w1
    ag.restore_neighbour("DG1")
    assert ag.step(meas(10), [])[0] != w1
    assert ag.sent == 6 and ag.received == 1


@pytest.mark.parametrize("delay", [1, 5])
def test_frequency_restoration_and_p_sharing(delay):
    """(2.68)-(2.71): leader omega = omega_ref, hence all omega = omega_ref; m_P P equal along the chain."""
    agents, hist = simulate(params(t_on=0.5), 6000, delay=delay, load=lambda t: (1.0 if t < 20 else 1.3, 0.6))
    _, omega, p, _, _, _, _ = hist[-1]
    assert abs(omega - 1.0) < 1e-6 and spread(M_P * p) < 1e-6 and p.sum() == pytest.approx(1.3)
    assert abs(hist[1990][1] - 1.0) < 1e-4 and abs(hist[2010][1] - 1.0) > 1e-3  # restored before the step, hit by it
    assert abs(hist[40][1] - hist[0][1]) == 0.0  # frozen before t_on
    assert all(a.sent == 6000 - 50 for a in agents)  # periodic: every period from activation on


def test_q_sharing_mode():
    """B = 1, beta = 0 (2.75): n_Q Q equal, leader |v| = v_ref, the other voltages set by the grid."""
    _, hist = simulate(params(B=1.0, beta=0.0), 6000)
    _, _, _, v, q, _, _ = hist[-1]
    assert spread(N_Q * q) < 1e-6 and v[0] == pytest.approx(1.0, abs=1e-6) and spread(v) > 1e-3


def test_voltage_consensus_mode():
    """B = 0, beta = 1 (2.76): all |v| = v_ref of the leader, Q sharing set by the grid."""
    _, hist = simulate(params(B=0.0, beta=1.0), 6000)
    _, _, _, v, q, _, _ = hist[-1]
    assert np.allclose(v, 1.0, atol=1e-6) and spread(N_Q * q) > 1e-3


@pytest.mark.slow
def test_both_mode_in_between():
    """B = beta = 1: voltage spread below the Q-sharing mode, Q spread below the V-consensus mode."""
    res = {}
    for B, beta in ((1.0, 0.0), (0.0, 1.0), (1.0, 1.0)):
        _, _, _, v, q, _, _ = simulate(params(B=B, beta=beta), 6000)[1][-1]
        res[B, beta] = spread(v), spread(N_Q * q)
        assert v[0] == pytest.approx(1.0, abs=1e-6)
    assert res[1, 1][0] < res[1, 0][0] and res[1, 1][1] < res[0, 1][1]
    assert res[1, 1][0] > 1e-4 and res[1, 1][1] > 1e-4  # neither exact


@pytest.mark.slow
def test_event_triggered_counts_and_residual():
    """(2.79): fewer messages for smaller gains; residual error of the order of 1/A."""
    load = lambda t: (1.0 if t < 20 else 1.3, 0.6 if t < 20 else 0.7)
    count, err = {}, {}
    for A in (1e2, 1e3, 1e4):
        agents, hist = simulate(params(trigger="event", gains=dict(v=A, w=A, p=A, q=A)), 5000, load=load)
        count[A] = sum(a.sent for a in agents)
        _, omega, p, v, q, _, _ = hist[-1]
        err[A] = max(abs(omega - 1.0), spread(M_P * p), spread(N_Q * q), abs(v[0] - 1.0))
    assert count[1e2] < count[1e3] < count[1e4] < 4 * 5000
    for A in count:
        assert err[A] < 10 / A
    assert err[1e2] > err[1e4]
