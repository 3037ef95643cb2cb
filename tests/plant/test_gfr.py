"""The GFr block on its own: one converter with the Table 3.1 parameters (in pu) on a stiff bus.

The slowest eigenvalues are regression values from an independent derivation of our model (single
GFr, common frame at 1 pu, set points held), not thesis numbers."""

import numpy as np
import pytest

from gridswarm.plant.model import Model
from gridswarm.plant.system import AcNetwork, GFr, Loads, MainGrid, System
from gridswarm.plant.units import Bases

E0, F0 = np.zeros(0), np.zeros(0, int)


def stiff_bus_system(voltage_ff: bool) -> System:
    """Table 3.1 in pu (R_f = R_c = 0.01, L_f = L_c = 0.1, C_f = 1, R_cf = 100, K_PV 1, K_IV 10,
    K_PC 1, K_IC 10, m_P = n_Q = 0.03), P = 0.5, Q = 0.2, on a 1/0 bus."""
    one = np.ones(1)
    net = AcNetwork(
        bus_ids=np.array([1]),
        br_from=F0,
        br_to=F0,
        br_r=E0,
        br_x=E0,
        br_b=E0,
        br_closed=np.zeros(0, bool),
        br_dynamic=np.zeros(0, bool),
        bus_g=np.zeros(1),
        bus_b=np.zeros(1),
        bus_c_extra=np.zeros(1),
    )
    loads = Loads(
        bus=F0,
        p=E0,
        q=E0,
        v_sizing=E0,
        parallel=np.zeros(0, bool),
        dynamic=np.zeros(0, bool),
        closed=np.zeros(0, bool),
        constant_power=np.zeros(0, bool),
    )
    gfr = GFr(
        names=["DG1"],
        bus=np.array([0]),
        m_p=0.03 * one,
        n_q=0.03 * one,
        tau_f=0.01 * one,
        k_pv=one,
        k_iv=10 * one,
        k_pc=one,
        k_ic=10 * one,
        f_i=one,
        r_f=0.01 * one,
        l_f=0.1 * one,
        c_f=one,
        r_cf=100 * one,
        r_c=0.01 * one,
        l_c=0.1 * one,
        r_vi=0 * one,
        l_vi=0 * one,
        m_d=0 * one,
        voltage_ff=np.array([voltage_ff]),
        pcc_closed=np.array([True]),
        pf=["pq"],
        p_set=0.5 * one,
        q_set=0.2 * one,
        v_set=one,
        theta_set=0 * one,
        omega_star=one,
        e_star=one,
    )
    grid = MainGrid(
        names=["grid"],
        bus=np.array([0]),
        v=one,
        theta=0 * one,
        f_pu=one,
        r=1e-6 * one,
        x=0 * one,
        closed=np.array([True]),
    )
    return System("stiff", Bases(10e3, 400.0, 50.0), net, loads, gfr=gfr, grid=grid)


def slow_eigenvalues(voltage_ff: bool, n: int) -> np.ndarray:
    m = Model(stiff_bus_system(voltage_ff))
    x0 = m.initial_state()
    J = np.empty((m.n, m.n))
    for k in range(m.n):
        d = 1e-7
        xp, xm = x0.copy(), x0.copy()
        xp[k] += d
        xm[k] -= d
        J[:, k] = (m.rhs(0, xp) - m.rhs(0, xm)) / (2 * d)
    lam = np.linalg.eigvals(J)
    lam = lam[np.abs(lam) > 1e-6]  # the held set points omega*, E* are pure integrators (zero rows)
    return lam[np.argsort(np.abs(lam))][:n]


def test_initialisation_is_an_equilibrium():
    m = Model(stiff_bus_system(True))
    x0 = m.initial_state()
    assert np.max(np.abs(m.rhs(0, x0))) < 1e-12
    meas = m.measurements(0, x0)
    assert meas["p_f"][0] == pytest.approx(0.5, abs=1e-12) and meas["q_f"][0] == pytest.approx(0.2, abs=1e-12)


@pytest.mark.parametrize(
    "voltage_ff, expected",
    [
        (True, [-8.7, -9.9 + 1.6j, -9.9 - 1.6j, -11.9]),
        (False, [-4.9 + 5.0j, -4.9 - 5.0j, -5.7 + 5.0j, -5.7 - 5.0j]),
    ],
)
def test_slowest_modes_match_the_independent_derivation(voltage_ff, expected):
    lam = slow_eigenvalues(voltage_ff, 4)
    assert np.all(lam.real < 0)
    for e in expected:
        assert np.min(np.abs(lam - e)) < 0.15
