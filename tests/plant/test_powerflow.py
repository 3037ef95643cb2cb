"""Power flow: pandapower cross-check, the Table C.1 operating point, droop, hybrid AC/DC, errors."""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest

from gridswarm.plant.powerflow import PowerFlowError, converter_loss, report, slack_only, solve
from gridswarm.plant.system import (
    AcNetwork,
    Buck,
    DcNetwork,
    GFl,
    GFr,
    Loads,
    MainGrid,
    SyncGen,
    System,
)
from gridswarm.plant.units import Bases
from gridswarm.scenario import SCENARIO_DIR, load_scenario

DATA = SCENARIO_DIR / "data" / "ieee69"  # the CSVs the scenario reads, in ohm and kW at 12.6 kV
BASES = Bases(3e6, 12.6e3, 50.0)


def _csv(name):
    with open(DATA / name) as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def _net(bus_ids, frm, to, r, x, b=None, g=None):
    nb, n = len(frm), len(bus_ids)
    z = np.zeros(n)
    return AcNetwork(
        bus_ids=np.asarray(bus_ids),
        br_from=np.asarray(frm),
        br_to=np.asarray(to),
        br_r=np.asarray(r, float),
        br_x=np.asarray(x, float),
        br_b=np.zeros(nb) if b is None else np.asarray(b, float),
        br_closed=np.ones(nb, bool),
        br_dynamic=np.ones(nb, bool),
        bus_g=z if g is None else np.asarray(g, float),
        bus_b=z,
        bus_c_extra=z,
    )


def _loads(bus, p, q, v_sizing=np.nan, parallel=False, constant_power=False):
    n = len(bus)
    full = lambda v, t=float: np.full(n, v, t)
    return Loads(
        bus=np.asarray(bus),
        p=np.asarray(p, float),
        q=np.asarray(q, float),
        v_sizing=full(v_sizing),
        parallel=full(parallel, bool),
        dynamic=full(True, bool),
        closed=full(True, bool),
        constant_power=full(constant_power, bool),
    )


def _gfr(bus, r_c, l_c, m_p, n_q, pf, v_set=1.0, omega_star=1.0, e_star=1.0):
    n = len(bus)
    full = lambda v: np.full(n, v, float)
    return GFr(
        names=[f"DG{i + 1}" for i in range(n)],
        bus=np.asarray(bus),
        m_p=full(m_p),
        n_q=full(n_q),
        tau_f=full(0.01),
        k_pv=full(1.0),
        k_iv=full(10.0),
        k_pc=full(1.0),
        k_ic=full(10.0),
        f_i=full(1.0),
        r_f=full(r_c),
        l_f=full(l_c),
        c_f=full(1.1),
        r_cf=full(907.0),
        r_c=full(r_c),
        l_c=full(l_c),
        r_vi=full(0),
        l_vi=full(0),
        m_d=full(0),
        voltage_ff=np.ones(n, bool),
        pcc_closed=np.ones(n, bool),
        pf=list(pf),
        p_set=full(0),
        q_set=full(0),
        v_set=full(v_set),
        theta_set=full(0),
        omega_star=full(omega_star),
        e_star=full(e_star),
    )


@pytest.fixture(scope="module")
def ieee69() -> System:
    """Tables C.1/C.2 (App. C): 7 sharing GFr, series R-L loads sized at 1 pu."""
    return load_scenario(SCENARIO_DIR / "ieee69.toml").system


@pytest.mark.slow
def test_slack_only_matches_pandapower(ieee69):
    pp = pytest.importorskip("pandapower")
    net = pp.create_empty_network(sn_mva=3.0, f_hz=50.0)
    for b in range(1, 70):
        pp.create_bus(net, vn_kv=12.6, name=b, index=b)
    pp.create_ext_grid(net, bus=1, vm_pu=1.0, va_degree=0.0)
    for r in _csv("branches.csv"):
        pp.create_line_from_parameters(
            net,
            int(r["from"]),
            int(r["to"]),
            length_km=1.0,
            r_ohm_per_km=r["r_ohm"],
            x_ohm_per_km=r["x_ohm"],
            c_nf_per_km=0.0,
            max_i_ka=10.0,
        )
    for r in _csv("loads.csv"):
        pp.create_load(net, int(r["bus"]), p_mw=r["p_kw"] / 1e3, q_mvar=r["q_kvar"] / 1e3)
    pp.runpp(net, algorithm="nr", tolerance_mva=1e-10, max_iteration=30, calculate_voltage_angles=True)

    res = solve(slack_only(ieee69))
    rep = report(slack_only(ieee69), res)
    assert res.converged and rep["converged"]
    vm = np.array([b["vm_pu"] for b in rep["buses"]])
    va = np.array([b["va_deg"] for b in rep["buses"]])
    assert np.max(np.abs(vm - net.res_bus.vm_pu.loc[1:69].to_numpy())) < 1e-8
    assert np.max(np.abs(va - net.res_bus.va_degree.loc[1:69].to_numpy())) < 1e-6
    assert rep["losses_kw"] == pytest.approx(net.res_line.pl_mw.sum() * 1e3, abs=1e-6)
    assert rep["losses_kvar"] == pytest.approx(net.res_line.ql_mvar.sum() * 1e3, abs=1e-6)
    (src,) = rep["sources"]
    assert src["bus"] == 1
    assert src["p_kw"] == pytest.approx(net.res_ext_grid.p_mw.iloc[0] * 1e3, abs=1e-6)
    assert src["q_kvar"] == pytest.approx(net.res_ext_grid.q_mvar.iloc[0] * 1e3, abs=1e-6)


def test_ieee69_share_operating_point(ieee69):
    """Table C.1's operating point, P_i = 532.54 kW and Q_i = 374.82 kVAr for every DG: our loads,
    constant impedances sized at the nominal voltage, give 529.70 kW (0.5 % less) and 374.66 kVAr
    (regression values of an independent solve, with its |v_o| per DG and minimum bus voltage)."""
    res = solve(ieee69)
    assert res.converged and res.omega == pytest.approx(1.0, abs=1e-14)
    kw = ieee69.bases.s_va / 1e3
    np.testing.assert_allclose(res.gfr_p * kw, 532.54, rtol=6e-3)
    np.testing.assert_allclose(res.gfr_q * kw, 374.82, rtol=1e-3)
    np.testing.assert_allclose(res.gfr_p * kw, 529.70, atol=0.01)
    np.testing.assert_allclose(res.gfr_q * kw, 374.66, atol=0.01)
    np.testing.assert_allclose(np.abs(res.gfr_v_o), [1.0000, 0.9985, 1.0061, 1.0023, 1.0048, 0.9969, 0.9589], atol=5e-5)
    vm = np.abs(res.v_bus)
    assert ieee69.net.bus_ids[np.argmin(vm)] == 65
    assert vm.min() == pytest.approx(0.9548, abs=5e-5)
    # power balance: sources at PC = loads + losses (coupling impedances included in the losses)
    assert res.gfr_p.sum() == pytest.approx(res.load_p.sum() + res.loss_p, abs=1e-10)
    assert res.gfr_q.sum() == pytest.approx(res.load_q.sum() + res.loss_q, abs=1e-10)
    # a constant impedance sized for (P, Q) at 1 pu draws (P, Q) |V|^2 at the power-flow voltage
    v = np.abs(res.v_bus[ieee69.loads.bus])
    np.testing.assert_allclose(res.load_p, ieee69.loads.p * v**2, rtol=1e-12)
    np.testing.assert_allclose(res.load_q, ieee69.loads.q * v**2, rtol=1e-12)


def _two_gfr(pf, **kw):
    """Two GFr on buses 0 and 1 of a short line, loads at both buses."""
    net = _net([1, 2], [0], [1], [0.02], [0.05])
    loads = _loads([0, 1], [0.3, 0.5], [0.1, 0.2], v_sizing=1.0)
    gfr = _gfr([0, 1], 0.002, 0.02, 0.01, 0.02, pf, **kw)
    gfr.m_p = np.array([0.01, 0.02])
    return System("two", BASES, net, loads, gfr=gfr)


def test_droop_analytic_frequency():
    """r_c = 0 and constant P/Q loads at one bus: sum P_i = P_L, so omega = (sum w*_i/m_i - P_L)/sum 1/m_i."""
    s = _two_gfr(["droop", "droop"])
    s.net.br_closed[:] = True
    s.net.br_r[:] = 0.0  # lossless line
    s.gfr.r_c[:] = 0.0
    s.gfr.omega_star = np.array([1.004, 1.006])
    s.loads.constant_power[:] = True
    res = solve(s)
    m = s.gfr.m_p
    w = (np.sum(s.gfr.omega_star / m) - s.loads.p.sum()) / np.sum(1 / m)
    assert res.converged
    assert res.omega == pytest.approx(w, abs=1e-12)
    np.testing.assert_allclose(res.gfr_p, (s.gfr.omega_star - w) / m, atol=1e-12)
    np.testing.assert_allclose(np.abs(res.gfr_v_o), s.gfr.e_star - s.gfr.n_q * res.gfr_q, atol=1e-12)


def test_droop_reproduces_share():
    share = _two_gfr(["share", "share"])
    a = solve(share)
    assert a.converged
    np.testing.assert_allclose(share.gfr.m_p * a.gfr_p, share.gfr.m_p[0] * a.gfr_p[0], rtol=1e-12)
    droop = _two_gfr(["droop", "droop"])
    droop.gfr.omega_star = 1.0 + droop.gfr.m_p * a.gfr_p  # (2.64a) at omega = 1: the share steady state
    droop.gfr.e_star = np.abs(a.gfr_v_o) + droop.gfr.n_q * a.gfr_q
    b = solve(droop)
    assert b.converged
    assert b.omega == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(b.v_bus, a.v_bus, atol=1e-11)
    np.testing.assert_allclose(b.gfr_v_o, a.gfr_v_o, atol=1e-11)
    # a different omega* shifts omega: the droop role really has omega as an unknown
    droop.gfr.omega_star = droop.gfr.omega_star + 1e-3
    c = solve(droop)
    assert c.converged and c.omega == pytest.approx(1.0 + 1e-3, abs=1e-5)  # X(omega) moves it slightly
    np.testing.assert_allclose(c.gfr_p, (droop.gfr.omega_star - c.omega) / droop.gfr.m_p, atol=1e-11)


def _hybrid(loss=(0.001, 0.01, 0.05)):
    """AC: grid behind 0.01 + j0.05 at bus 1, line to bus 2 with a load; interlinking GFl at bus 2
    controls DC bus 1 at 1.02 pu; DC line to DC bus 2 with a constant-P and a constant-R load and a
    buck injecting 0.8 pu."""
    net = _net([1, 2], [0], [1], [0.01], [0.04], b=[0.02])
    loads = _loads([1], [0.4], [0.1], v_sizing=1.0)
    one = lambda v: np.array([v], float)
    grid = MainGrid(["grid"], np.array([0]), one(1.0), one(0.0), one(1.0), one(0.01), one(0.05), np.array([True]))
    gfl = GFl(
        ["IC1"],
        np.array([1]),
        one(0.01),
        one(0.05),
        one(1),
        one(10),
        one(10),
        one(100),
        one(0.0),
        one(0.05),
        np.array([True]),
        np.array([0]),
        one(loss[0]),
        one(loss[1]),
        one(loss[2]),
        one(0.5),
        one(10),
        one(1.02),
        np.array([True]),
    )
    dc = DcNetwork(
        bus_ids=np.array([1, 2]),
        bus_c=np.zeros(2),
        bus_g=np.zeros(2),
        line_from=np.array([0]),
        line_to=np.array([1]),
        line_r=one(0.02),
        line_l=one(0.0),
        load_bus=np.array([1, 1]),
        load_p=np.array([0.2, 0.15]),
        load_kind=["p", "r"],
    )
    buck = Buck(["B1"], np.array([1]), one(0.01), one(0.05), one(0.6), one(565), one(0.8))
    return System("hybrid", BASES, net, loads, gfl=gfl, grid=grid, dc=dc, buck=buck)


def test_hybrid_ac_dc_balance():
    s = _hybrid()
    res = solve(s)
    assert res.converged
    v = res.v_dc
    assert v[0] == pytest.approx(1.02, abs=1e-12)
    # DC side: buck = loads + line loss + P_DC; P_DC = P_AC + a + b|P_AC| + c P_AC^2 ((A.6) with |P_AC|)
    p_line = res.dc_i[0] ** 2 * s.dc.line_r[0]
    p_loads = 0.2 + 0.15 * v[1] ** 2
    assert 0.8 == pytest.approx(p_loads + p_line + res.gfl_p_dc[0], abs=1e-10)
    p_ac = res.gfl_p[0]
    assert p_ac > 0  # the DC surplus is exported
    assert res.gfl_p_dc[0] == pytest.approx(p_ac + 0.001 + 0.01 * abs(p_ac) + 0.05 * p_ac**2, abs=1e-14)
    # the loss is even in P_AC: 0.001 + 0.01 * 0.5 + 0.05 * 0.25 = 0.0185 either way
    np.testing.assert_allclose(converter_loss(np.array([0.5, -0.5]), 0.001, 0.01, 0.05), 0.0185, rtol=1e-14)
    assert res.dc_i[0] * v[0] == pytest.approx(-res.gfl_p_dc[0], abs=1e-10)  # DC bus 1: line carries P_DC in
    # AC side: grid + GFl = load + losses
    assert res.grid_p[0] + p_ac == pytest.approx(res.load_p.sum() + res.loss_p, abs=1e-10)
    assert res.grid_q[0] + res.gfl_q[0] == pytest.approx(res.load_q.sum() + res.loss_q, abs=1e-10)
    # rectifier mode (DC deficit): the loss formula uses |P_AC|
    s.buck.p_ref[:] = 0.1
    r2 = solve(s)
    assert r2.converged and r2.gfl_p[0] < 0
    assert r2.gfl_p_dc[0] == pytest.approx(
        r2.gfl_p[0] + 0.001 - 0.01 * r2.gfl_p[0] + 0.05 * r2.gfl_p[0] ** 2, abs=1e-14
    )


def test_island_without_reference():
    s = _hybrid()
    s.grid.closed[:] = False  # the GFl's island now has no voltage reference
    with pytest.raises(PowerFlowError, match=r"island with buses \[1, 2\] has no voltage reference"):
        solve(s)


def test_conflicting_and_unknown_roles():
    s = _two_gfr(["share", "share"])
    s.gfr.bus[:] = 0
    s.gfr.r_c[:] = 0.0
    s.gfr.pf = ["bogus", "share"]
    with pytest.raises(PowerFlowError, match="role 'bogus'"):
        solve(s)
    s = _hybrid()
    s.grid.r[:] = s.grid.x[:] = 0.0  # zero-impedance grid at bus 1 and a slack SG at bus 1
    s.sg = dataclasses.replace(_sg(), bus=np.array([0]))
    with pytest.raises(PowerFlowError, match="bus 1 has more than one voltage-controlling source"):
        solve(s)


def _sg():
    one = lambda v: np.array([v], float)
    return SyncGen(
        ["SG1"], np.array([0]), one(3.5), one(1.0), one(0.01), one(0.05), ["slack"], one(0.0), one(1.0), one(0.0)
    )


def test_dead_island_is_deenergised(ieee69):
    """Black-start start: only DG1 connected; the rest, cut off at 10-11, has no source and is dead."""
    s = dataclasses.replace(
        ieee69,
        net=dataclasses.replace(ieee69.net, br_closed=ieee69.net.br_closed.copy()),
        gfr=dataclasses.replace(ieee69.gfr, pcc_closed=np.arange(7) == 0),
    )
    cut = [(10, 11), (20, 21), (30, 31), (40, 41), (8, 51), (60, 61), (3, 28), (3, 36), (4, 47), (9, 53)]
    for a, b in cut:
        k = np.flatnonzero((s.net.br_from == a - 1) & (s.net.br_to == b - 1))
        s.net.br_closed[k] = False
    res = solve(s)
    assert res.converged
    live = np.abs(res.v_bus) > 0
    assert set(s.net.bus_ids[live]) == set(range(1, 11))
    assert res.gfr_p[0] == pytest.approx(res.load_p.sum() + res.loss_p, abs=1e-10)
    np.testing.assert_allclose(res.gfr_p[1:], 0.0)


def test_dc_network_without_an_interlinking_converter():
    """A DC network on its own (a buck feeding a DC line and loads, no GFl to the AC side) is a
    well-posed power flow: the buck's power covers the loads and the line loss."""
    s = _hybrid()
    s.gfl = None
    s.grid.closed[:] = True
    res = solve(s)
    assert res.converged and res.gfl_p.size == 0
    v = res.v_dc
    p_loads = 0.2 + 0.15 * v[1] ** 2  # constant P and a constant R sized at 1 pu
    assert 0.8 == pytest.approx(p_loads + res.dc_i[0] ** 2 * s.dc.line_r[0], abs=1e-10)
