"""The plants of the Chapter 5 tertiary-layer studies: ed_4dg (the hybrid AC/DC microgrid of
Figs. 2.26/5.2, Table 2.5) and ed_69bus (Section 5.4 on the Appendix C microgrid). Both load with
their swarm settings and start at rest. The 4-DG power flow is checked by hand: Ohm's law on the
solved voltages, KCL at every AC bus, the DC link with the loss law (2.97), and equal sharing."""

import numpy as np
import pytest

from gridswarm.app.analyze import kcl_basis, linear_model
from gridswarm.plant import powerflow
from gridswarm.plant.model import Model
from gridswarm.scenario import load_scenario

RING_5_28 = np.array([[0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0]])  # (2.99) = (5.28)


@pytest.fixture(scope="module")
def ed4():
    return load_scenario("ed_4dg")


@pytest.fixture(scope="module")
def ed69():
    return load_scenario("ed_69bus")


def loss(p):
    """(2.97) with the Table 2.5 coefficients, beta on |P^AC| (the plant's reading)."""
    return 0.0001 + 0.015 * abs(p) + 0.2 * p**2


def adjacency(graph):
    """a_ij = weight of the edge j -> i (i receives from j)."""
    names = list(graph.agents)
    a = np.zeros((len(names), len(names)))
    for src, dst, w in graph.edges:
        a[names.index(dst), names.index(src)] = w
    return a


@pytest.mark.parametrize("name", ["ed_4dg", "ed_69bus"])
def test_starts_at_rest(name):
    model = Model(load_scenario(name).system)
    x0 = model.initial_state()
    # both power flows run at omega = 1 pu, so rest is dx/dt = 0 (the 69-bus floor is round-off:
    # omega_b / L of its 0.0012-ohm line times 1e-16)
    assert np.max(np.abs(model.rhs(0.0, x0))) < 1e-7


def test_4dg_table_2_5_and_swarm(ed4):
    s, sw = ed4.system, ed4.swarm
    assert s.bases.s_va == 100e6
    g = s.gfr
    assert g.names == ["DG1", "DG2", "DG3", "DG4"] and list(s.net.bus_ids[g.bus]) == [1, 2, 6, 5]
    for key, val in dict(m_p=0.05, n_q=0.05, r_f=0.01, l_f=0.1, c_f=0.1, r_cf=1e3, r_c=0.05, l_c=0.5).items():
        np.testing.assert_array_equal(getattr(g, key), val)
    for key, val in dict(k_pv=1, k_iv=10, k_pc=1, k_ic=10, f_i=1, tau_f=0.01).items():
        np.testing.assert_array_equal(getattr(g, key), val)
    inv = s.gfl
    np.testing.assert_array_equal(inv.l_f, [0.15, 0.35])
    np.testing.assert_array_equal(inv.r_f, [0.0001, 0.0002])
    np.testing.assert_array_equal(inv.k_p_dc, [0.0, 0.5])
    np.testing.assert_array_equal(inv.k_i_dc, [0.0, 10.0])
    assert s.loads.p.sum() * 100 == pytest.approx(202.9)  # MW
    assert np.array_equal(adjacency(sw.graph), RING_5_28) and sw.graph.pinning == {"DG1": 1.0}
    assert sw.secondary.trigger == "periodic" and (sw.secondary.B, sw.secondary.beta) == (1.0, 0.0)
    assert sw.links.default.delay_s == 0.1 and not sw.links.edges and sw.plant.period_s == 0.01
    assert [(e.t, e.kind, e.target, e.params["factor"]) for e in ed4.events] == [
        (1.0, "load_scale", "L2", 1.1),
        (1.0, "load_scale", "L5", 1.1),
    ]


def test_4dg_power_flow_by_hand(ed4):
    s = ed4.system
    pf = powerflow.solve(s)
    assert pf.converged and pf.omega == pytest.approx(1.0, abs=1e-12)
    bus = {int(b): k for k, b in enumerate(s.net.bus_ids)}
    V = {b: pf.v_bus[k] for b, k in bus.items()}

    def flow(a, b, zz):  # S sent from bus a towards bus b
        return V[a] * np.conj((V[a] - V[b]) / zz)

    z12, z25, z56 = 0.001 + 0.1j, 0.05 + 0.5j, 0.001 + 0.1j  # Table 2.5; omega = 1 pu, so X = L

    # loads: the sized series R-L at the solved voltage
    s_load = {}
    for k, b in enumerate(s.net.bus_ids[s.loads.bus]):
        s_load[int(b)] = abs(V[int(b)]) ** 2 / np.conj(pf.load_r[k] + 1j * pf.load_x[k])
    assert s_load[2].real * 100 == pytest.approx(122.9, abs=1e-9)  # MW on 100 MVA
    assert s_load[5].real * 100 == pytest.approx(80.0, abs=1e-9)
    assert (s_load[2] + s_load[5]).imag * 100 == pytest.approx(0.8, abs=1e-9)  # MVAr

    # DGs: P, Q at the filter capacitor through the coupling inductor R_c + jL_c
    zc = 0.05 + 0.5j
    pcc = {name: int(s.net.bus_ids[b]) for name, b in zip(s.gfr.names, s.gfr.bus)}
    i_o = {n: (pf.gfr_v_o[k] - V[pcc[n]]) / zc for k, n in enumerate(s.gfr.names)}
    s_pc = np.array([pf.gfr_v_o[k] * np.conj(i_o[n]) for k, n in enumerate(s.gfr.names)])
    s_bus = {n: V[pcc[n]] * np.conj(i_o[n]) for n in s.gfr.names}
    # equal m_P and n_Q with the secondary at rest: equal P and equal Q; the leader at |v_o| = 1
    np.testing.assert_allclose(s_pc.real, s_pc.real.mean(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(s_pc.imag, s_pc.imag.mean(), rtol=0, atol=1e-10)
    assert abs(pf.gfr_v_o[0]) == pytest.approx(1.0, abs=1e-12)

    # KCL at every AC bus; INV1 injects its set point, INV2's injection follows from bus 5
    p_inv1 = 0.2145
    s_inv2 = s_load[5] + flow(5, 2, z25) + flow(5, 6, z56) - s_bus["DG4"]
    assert abs(s_bus["DG1"] - flow(1, 2, z12)) < 1e-10
    assert abs(s_bus["DG3"] - flow(6, 5, z56)) < 1e-10
    assert abs(s_bus["DG2"] + p_inv1 - s_load[2] - flow(2, 1, z12) - flow(2, 5, z25)) < 1e-10
    assert abs(s_inv2.imag) < 1e-10  # Q_ref = 0

    # the DC link: (2.97) with beta |P| drawn from each DC bus, the resistive line 3-4
    p_inv2 = s_inv2.real
    v3, v4 = pf.v_dc
    assert v4 == pytest.approx(1.0, abs=1e-12)  # INV2 holds v_DC^ref (2.98)
    i34 = (v3 - v4) / 0.05
    assert v3 * i34 == pytest.approx(-(p_inv1 + loss(p_inv1)), abs=1e-10)  # bus 3 feeds INV1
    assert v4 * i34 == pytest.approx(p_inv2 + loss(p_inv2), abs=1e-10)  # bus 4 is fed by INV2 (P_AC < 0)

    # the balance: 202.9 MW of load plus every loss, shared equally
    ac_loss = sum(
        (abs(V[a] - V[b]) ** 2 / abs(zz) ** 2) * zz.real for a, b, zz in ((1, 2, z12), (2, 5, z25), (5, 6, z56))
    )
    ac_loss += sum(abs(i) ** 2 * zc.real for i in i_o.values())
    link_loss = loss(p_inv1) + loss(p_inv2) + i34**2 * 0.05
    total = 2.029 + ac_loss + link_loss
    assert s_pc.real.sum() == pytest.approx(total, abs=1e-10)
    np.testing.assert_allclose(s_pc.real * 100, total * 100 / 4, atol=1e-8)  # MW each
    assert 50.725 < s_pc.real[0] * 100 < 54  # 202.9 / 4 plus a quarter of the losses


def test_4dg_closed_loop_stable_over_the_fig_2_27_delays():
    build, model = linear_model("ed_4dg")
    for delay in (0.05, 0.1, 0.2):  # Fig. 2.27 sweeps 50-200 ms; the case runs at 100 ms
        lin = build(delay)
        basis = kcl_basis(model, lin.A.shape[0])
        lam = np.linalg.eigvals(basis.T @ lin.A @ basis)
        assert lam.real.max() < -0.05, delay


def test_69bus_is_ieee69_with_the_section_5_4_swarm(ed69, ieee69):
    a, b = ed69.system, ieee69.system
    np.testing.assert_array_equal(a.net.br_r, b.net.br_r)
    np.testing.assert_array_equal(a.loads.p, b.loads.p)
    np.testing.assert_array_equal(a.gfr.m_p, b.gfr.m_p)
    assert list(a.net.bus_ids[a.gfr.bus]) == [1, 11, 21, 31, 41, 51, 61]
    sw = ed69.swarm
    chain = np.diag(np.ones(6), -1)  # Table C.1: a_ij = 1 for j = i - 1
    assert np.array_equal(adjacency(sw.graph), chain) and sw.graph.pinning == {"DG1": 1.0}
    assert (sw.secondary.c_f, sw.secondary.c_v, sw.secondary.B, sw.secondary.beta) == (1.0, 1.0, 1.0, 0.0)
    assert sw.links.default.delay_s == 0.01 and sw.plant.period_s == 0.01
    assert ed69.run.duration == 3000.0 and ed69.run.solver == "emt"
    d = ed69.dispatch  # Section 5.4: the undirected path, P_max = 0.8 MW, a dispatch every 100 s
    assert {(s, t) for s, t, _ in d.graph.edges} == {(f"DG{i}", f"DG{i + 1}") for i in range(1, 7)} | {
        (f"DG{i + 1}", f"DG{i}") for i in range(1, 7)
    }
    assert np.all(d.costs.p_max == 0.8) and d.period_s == 100.0 and d.incremental is not None
    assert len(d.cost_changes) == 29 and {e.kind for e in ed69.events} == {"load_scale"}
