"""Appendix A device blocks (SG, GFl, DC network, buck) on the shipped cases (thesis §A.4.1: the
systems of Figs. A.3, A.5 and A.7, data of Tables A.6-A.7).

Eigenvalues come from a central-difference linearisation of Model.rhs (a test helper) and are
compared in Hz with the VFlexP column of Tables A.3 and A.4; every case starts at rest (no initial
transient, the point of §A.3.1).
"""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from gridswarm.plant.devices.gfl import GflBlock
from gridswarm.plant.events import LoadScale
from gridswarm.plant.linear.statespace import linearize
from gridswarm.plant.model import Model
from gridswarm.plant.system import GFl
from gridswarm.scenario import load_scenario

CASES = ("appA_case1", "appA_case2", "appA_case3")
N_STATES = {"appA_case1": 9, "appA_case2": 11, "appA_case3": 20}


def _system(case):
    return load_scenario(case).system


def _jacobian(f, x0):
    cols = []
    for k in range(x0.size):
        h = 1e-6 * max(1.0, abs(x0[k]))
        e = np.zeros(x0.size)
        e[k] = h
        cols.append((f(x0 + e) - f(x0 - e)) / (2 * h))
    return np.array(cols).T


def _block_rows(m, kinds):
    return np.concatenate([np.r_[sl] for b, sl in zip(m.blocks, m.layout.block_slices) if b.kind in kinds])


@pytest.fixture(scope="module", params=CASES)
def built(request):
    m = Model(_system(request.param))
    return request.param, m, m.initial_state()


def test_states_and_zero_initial_transient(built):
    case, m, x0 = built
    assert m.n == N_STATES[case], m.state_names()
    f = m.rhs(0.0, x0)
    assert np.all(np.isfinite(f))
    # Device states from the closed-form initialisation alone (no Newton polish): zero to round-off.
    rows = _block_rows(m, ("sg", "gfl", "dc"))
    assert np.max(np.abs(m.rhs(0.0, m.initial_state(polish=False))[rows])) < 1e-10
    # Whole state: x0 is an equilibrium to 1e-9 (one Newton correction) ...
    J = _jacobian(lambda x: m.rhs(0.0, x), x0)
    assert np.max(np.abs(np.linalg.solve(J, f))) < 1e-9
    # ... and |dx/dt| < 1e-8 except on the 1e-6 pu tiny-shunt bus capacitors, where dv/dt is
    # omega_b / C = 3e8 times the KCL residual: one ulp of a 0.5 pu current is already 2e-8 pu/s, and
    # with case 1's 1e-7 pu line one ulp of a bus voltage is 1e-9 pu of line current (~0.3 pu/s).
    # There the KCL residual (C / omega_b) dv/dt is checked instead. Case 1's other rows: the Newton
    # polish of Model.initial_state leaves ~1e-8 there (< 1e-12 without the polish).
    caps = np.r_[m.layout.buscap_slice]
    assert np.max(np.abs(np.delete(f, caps))) < (1e-7 if case == "appA_case1" else 1e-8)
    assert np.max(np.abs(f[caps] * m.bus_c[m.layout.buscap_nodes].repeat(2))) / m.omega_b < 1e-8


def test_state_names_case3():
    m = Model(_system("appA_case3"))
    assert m.state_names() == [
        "1-2/id",
        "1-2/iq",
        "SG1/id",
        "SG1/iq",
        "bus1/vd",
        "bus1/vq",
        "bus2/vd",
        "bus2/vq",
        "SG1/omega",
        "INV1/theta",
        "INV1/PLL",
        "INV1/PIid",
        "INV1/PIiq",
        "INV1/id",
        "INV1/iq",
        "INV1/PIdc",
        "dc3/v",
        "dc4/v",
        "BUCK1/i",
        "BUCK1/PIi",
    ]


def _eig_hz(m):
    x0 = m.initial_state()
    return np.linalg.eigvals(_jacobian(lambda x: m.rhs(0.0, x), x0)) / (2 * np.pi)


def _half_unit(printed: str) -> float:
    """Half a unit in the last digit of a number as printed ("-0.0487" -> 5e-5, "-1.1e02" -> 5)."""
    mantissa, _, exp = printed.lower().partition("e")
    decimals = len(mantissa.partition(".")[2])
    return 0.5 * 10.0 ** (int(exp or 0) - decimals)


# Table A.3 (Fig. A.3) and Table A.4 (Fig. A.5), VFlexP column, as printed (Re, Im) in Hz; the
# -1e15 and -3.5e07 modes come from VFlexP's 1e-6 pu bus capacitors and 1e-7 pu line, which the
# shipped cases reproduce. Table A.3 prints -49.99 for both members of the second pair (a sign typo).
TABLE_A3 = [("-0.0340", "0.0000"), ("-0.0487", "49.99"), ("-2020.2", "50.00"), ("-1e15", "0.0000")]
TABLE_A4 = [("-0.0304", "0.0000"), ("-0.0632", "50.00"), ("-1.1e02", "50.00"), ("-3.5e07", "50.00")]


@pytest.mark.parametrize("case, table", [("appA_case1", TABLE_A3), ("appA_case2", TABLE_A4)])
def test_eigenvalues_of_tables_a3_a4(case, table):
    """Each printed eigenvalue, and its conjugate, within 2 % or half a unit of its last printed digit."""
    lam = _eig_hz(Model(_system(case)))
    assert np.all(lam.real < 0)
    for re, im in table:
        r = complex(float(re), float(im))
        tol_re = max(0.02 * abs(r.real), _half_unit(re))
        tol_im = max(0.02 * max(abs(r.imag), 1.0), _half_unit(im))
        for target in (r, np.conj(r)):
            near = lam[np.argmin(np.abs(lam.real - target.real) / tol_re + np.abs(lam.imag - target.imag) / tol_im)]
            assert abs(near.real - target.real) <= tol_re and abs(near.imag - target.imag) <= tol_im, (target, near)
    if case == "appA_case2":
        # The bus-1 capacitor resonance with L_s || X_12, printed -3.3e01 +- j2.3e05 twice (the d-q pair
        # omega_r +- omega_0): its frequency; its damping depends on resistive details the thesis does not
        # give (our reconstruction: -8.6 Hz).
        res = lam[np.abs(lam.imag) > 1e5]
        assert res.size == 4
        np.testing.assert_allclose(np.abs(res.imag), 2.3e5, atol=_half_unit("2.3e05"))


def _gfl(sign):
    one = lambda v: np.array([v], float)
    no = np.array([False])
    p = GFl(
        ["INV1"],
        np.array([0]),
        r_f=one(1e-4),
        l_f=one(0.15),
        k_pc=one(1.0),
        k_ic=one(10.0),
        k_p_pll=one(sign * 1.0),
        k_i_pll=one(sign * 20.0),
        p_ref=one(0.5),
        q_ref=one(0.1),
        voltage_ff=~no,
        dc_bus=np.array([-1]),
        loss_a=one(0),
        loss_b=one(0),
        loss_c=one(0),
        k_p_dc=one(0),
        k_i_dc=one(0),
        v_dc_ref=one(1),
        closed=~no,
    )
    return GflBlock(p, 100 * np.pi)


@pytest.mark.parametrize("sign", [1, -1])
def test_gfl_on_stiff_bus(sign):
    """The Table A.7 interface converter on a stiff bus 1 at 0.3 rad, P = 0.5, Q = 0.1, feed-forward on.
    PLL error +v_oq (the sign that locks with the Park convention (2.8)): about -293, -21.5, -10.0 (x2),
    -2085 (x2) 1/s; -v_oq: one eigenvalue +333. Regression values from an independent derivation of
    our model, not thesis numbers."""
    b = _gfl(sign)
    v = np.array([np.exp(0.3j)])
    x0 = b.initial(SimpleNamespace(v_bus=v, gfl_p=np.array([0.5]), gfl_q=np.array([0.1]), omega=1.0), 1.0, None, {})
    f = lambda x: b.derivatives(x, v, None, 1.0, 0.0, {})
    assert np.max(np.abs(f(x0))) < 1e-11
    lam = np.sort(np.linalg.eigvals(_jacobian(f, x0)).real)
    if sign > 0:
        np.testing.assert_allclose(lam, [-2084.6, -2084.6, -292.7, -21.47, -10.05, -10.05], rtol=2e-3)
    else:
        assert lam[-1] == pytest.approx(333.0, rel=1e-2)


@pytest.mark.parametrize("variant", ["fixed_frame", "dc_line_l", "dc_loads_p_i"])
def test_variants_start_flat(variant):
    """The SG angle state (frame 'fixed'), a dynamic DC line and constant-P / constant-I DC loads."""
    s = _system("appA_case3")
    if variant == "fixed_frame":
        s.frame = "fixed"
    elif variant == "dc_line_l":
        s.dc.line_l[:] = 0.02
    else:
        s.dc.load_kind = ["p", "i"]
    m = Model(s)
    x0 = m.initial_state(polish=False)
    names = m.state_names()
    assert ("SG1/theta" in names) == (variant == "fixed_frame")
    assert ("dc3-4/i" in names) == (variant == "dc_line_l")
    assert np.max(np.abs(m.rhs(0.0, x0)[_block_rows(m, ("sg", "gfl", "dc"))])) < 1e-10


def test_dc_bus_without_capacitance_is_rejected():
    s = _system("appA_case3")
    s.dc = dataclasses.replace(s.dc, bus_c=np.array([0.8, 0.0]))
    with pytest.raises(ValueError, match="zero capacitance"):
        Model(s)


@pytest.mark.slow
@pytest.mark.extended
def test_case3_load_pulse_returns_to_steady_state():
    """+10 % at bus 2 for 1.2 s (the scenario's 25-26.2 s pulse, moved to 1-2.2 s), Radau on Model.rhs."""
    m = Model(_system("appA_case3"))
    x0 = m.initial_state()
    J0 = _jacobian(lambda x: m.rhs(0.0, x), x0)
    assert np.max(np.linalg.eigvals(J0).real) < 0
    iw = m.state_names().index("SG1/omega")
    x, dev, w_min = x0, [], []
    for t0, t1, factor in ((0.0, 1.0, None), (1.0, 2.2, 1.1), (2.2, 25.0, 1.0)):
        if factor is not None:
            x, _ = m.apply_event(LoadScale("L2", factor), x)
        r = solve_ivp(m.rhs, (t0, t1), x, method="Radau", rtol=1e-5, atol=1e-6, jac=J0)
        assert r.success and np.all(np.isfinite(r.y))
        x = r.y[:, -1]
        dev.append(np.max(np.abs(r.y - x0[:, None])))
        w_min.append(np.min(r.y[iw]))
    assert dev[0] < 1e-9  # flat before the event
    assert w_min[1] < 1 - 5e-3  # the pulse slows the machine (about -7.5e-3 pu)
    assert np.max(np.abs(x - x0)) < 2e-3 * dev[1]  # back at the operating point


def _pulse(t_on=0.5, t_off=1.7):
    """The scenarios' +10 % pulse at bus 2, moved earlier to keep the runs short."""
    from gridswarm.scenario import Event

    return [Event(t_on, LoadScale("L2", 1.1), 0), Event(t_off, LoadScale("L2", 1.0), 0)]


@pytest.mark.slow
@pytest.mark.extended
@pytest.mark.parametrize("case", ["appA_case1_exact", "appA_case3_exact"])
def test_adaptive_solver_follows_the_fixed_step_one(case):
    """The variable-step BDF (restarted at each event, dense output on the record grid) against the
    fixed-step BDF2 at 50 us on the same model and pulse; both start from a fresh model (a machine's
    operating-point constants come with the model, not with its initial state)."""
    from gridswarm.plant.simulate import simulate

    m = Model(_system(case))
    a = simulate(m, 2.5, 1e-4, "adaptive", _pulse(), record_every=10)
    b = simulate(m, 2.5, 5e-5, "implicit", _pulse(), record_every=20)
    assert a.meta["solver"] == "adaptive" and a.t.size == b.t.size and np.allclose(a.t, b.t)
    f_a, f_b = a.outputs["sg.freq"][:, 0], b.outputs["sg.freq"][:, 0]
    exc = np.max(np.abs(f_b - f_b[0]))
    assert exc > 3e-3
    assert np.max(np.abs(f_a - f_b)) < 2e-4 * exc  # measured 1.9e-5 (case 1), 2.2e-7 (case 3)


@pytest.mark.slow
def test_nonlinear_and_linearised_responses_to_the_pulse_overlap():
    """Fig. A.4(f) (§A.4.1): the machine frequency after the small load pulse, non-linear (adaptive
    BDF) against the exact linearisation with the load input L2/scale = 0.1 during the pulse."""
    from scipy.linalg import expm

    from gridswarm.plant.simulate import simulate

    m = Model(_system("appA_case1_exact"))
    x0 = m.initial_state()
    A, B, C, D, ins, outs = linearize(m, 0.0, x0, inputs=("load",), outputs=("sg.freq",))
    u_col, y_row = ins.index("L2/scale"), outs.index("SG1/freq")
    tr = simulate(m, 4.0, 1e-4, "adaptive", _pulse(), record_every=10, x0=x0)
    h, n = 1e-3, A.shape[0]
    E = expm(np.block([[A, B[:, [u_col]]], [np.zeros((1, n + 1))]]) * h)  # zero-order hold on u
    Phi, Gam = E[:n, :n], E[:n, n]
    dx, y_lin = np.zeros(n), [0.0]
    for t in tr.t[:-1]:
        u = 0.1 if 0.5 - 1e-9 <= t < 1.7 - 1e-9 else 0.0
        dx = Phi @ dx + Gam * u
        y_lin.append(C[y_row] @ dx + D[y_row, u_col] * (0.1 if 0.5 - 1e-9 <= t + h < 1.7 - 1e-9 else 0.0))
    dy = tr.outputs["sg.freq"][:, 0] - tr.outputs["sg.freq"][0, 0]
    exc = np.max(np.abs(dy))
    assert exc > 3e-3
    assert np.max(np.abs(dy - np.array(y_lin))) < 0.02 * exc  # measured 0.6 % of the 7.4e-3 pu dip
