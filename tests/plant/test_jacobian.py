"""Exact linearisation (§A.3.2: block by block, no finite differences): Model.jacobian / rhs_jvp /
measurements_jvp / linearize against
central finite differences of Model.rhs and Model.measurements (the only place FD is used)."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
from test_gfr import stiff_bus_system

from gridswarm.plant import levels
from gridswarm.plant.devices.base import Block
from gridswarm.plant.events import LoadScale, Trip
from gridswarm.plant.linear.statespace import injection_buses_admissible, linearize
from gridswarm.plant.model import Model, fd_jacobian
from gridswarm.scenario import load_scenario


def _sys(name):
    return load_scenario(f"scenarios/{name}.toml").system


def _variants():
    s3, s4, s69, a3 = _sys("ch3_case1"), _sys("ch4_four_dg"), _sys("ieee69"), _sys("appA_case3")
    return {
        "ch3_case1": s3,
        "ch3_case1/device": dataclasses.replace(s3, frame="device"),
        "ch3_case1/static_cc": levels.with_levels(s3, gfr="static_cc"),
        "ch3_case1/ideal": levels.with_levels(s3, gfr="ideal"),
        "ch3_case1/no_lpf": levels.with_levels(s3, lpf=False),
        "ch3_case1/static_cc_no_lpf_device": dataclasses.replace(
            levels.with_levels(s3, gfr="static_cc", lpf=False), frame="device"
        ),
        "ch4_four_dg": s4,
        "ch4_four_dg/static_lc": levels.with_levels(s4, lc="static", lines="static", loads="static"),
        # transient (washout) virtual impedance, variants 4/5, with R_VI, mixed voltage feed-forward
        "ch4_four_dg/washout_vi": dataclasses.replace(
            s4,
            gfr=dataclasses.replace(
                s4.gfr,
                vi_wc=np.array([20.0, 20.0, 0.0, 50.0]),
                r_vi=np.full(4, 0.05),
                voltage_ff=np.array([True, False, True, False]),
            ),
        ),
        "ch4_four_dg/static_cc_washout": levels.with_levels(
            dataclasses.replace(s4, gfr=dataclasses.replace(s4.gfr, vi_wc=np.full(4, 30.0))), gfr="static_cc"
        ),
        "ch4_four_dg/ideal_vi": levels.with_levels(s4, gfr="ideal"),
        # one level per converter (the RC-informed models of section 3.6.2)
        "ch4_four_dg/mixed_levels": levels.with_levels(s4, gfr={"DG2": "static_cc", "DG3": "ideal"}),
        "ieee69": s69,
        "ieee69/reduced": levels.reduced(s69),
        "ieee69/static_net": levels.with_levels(s69, lines="static", loads="static", lc="static"),
        "appA_case1": _sys("appA_case1"),
        "appA_case2": _sys("appA_case2"),
        "appA_case3": a3,
        # dynamic DC line, a constant-power DC load, converter losses (A.6), fixed frame
        "appA_case3/variant": dataclasses.replace(
            a3,
            frame="fixed",
            dc=dataclasses.replace(
                a3.dc, line_l=np.full(a3.dc.line_l.shape, 0.05), load_kind=["p"] + list(a3.dc.load_kind[1:])
            ),
            gfl=dataclasses.replace(
                a3.gfl, loss_a=np.full(a3.gfl.n, 1e-3), loss_b=np.full(a3.gfl.n, 0.01), loss_c=np.full(a3.gfl.n, 0.02)
            ),
        ),
    }


VARIANTS = _variants()


def _assert_close(J, Jf, rtol=1e-5):
    """Elementwise |J - J_fd| <= rtol max(1, |J|) + 1e-8 max_row |J| (FD round-off grows with the
    largest entries of a row: the tiny-shunt and short-line rows reach 1e15 1/s)."""
    row = np.max(np.abs(J), axis=1, keepdims=True)
    tol = rtol * np.maximum(1.0, np.abs(J)) + 1e-8 * row
    bad = np.abs(J - Jf) > tol
    worst = np.unravel_index(np.argmax(np.abs(J - Jf) - tol), J.shape)
    assert not bad.any(), f"{bad.sum()} entries differ, worst at {worst}"


@pytest.mark.slow
@pytest.mark.parametrize("name", list(VARIANTS))
def test_jacobian_matches_finite_differences(name):
    m = Model(VARIANTS[name])
    x0 = m.initial_state(polish=False)
    rng = np.random.default_rng(7)
    # The 69-bus network has admittances ~1e5 pu: a 1e-6 step is round-off dominated there, while the
    # rhs is nearly linear, so a larger step is the accurate one.
    step = 1e-3 if name.startswith("ieee69") else 1e-6
    for x in (x0, x0 + 1e-3 * rng.standard_normal(x0.size)):
        J = m.jacobian(0.0, x)
        assert J.shape == (m.n, m.n)
        _assert_close(J, fd_jacobian(m.rhs, 0.0, x, step=step))


def test_rhs_jvp_value_and_single_direction():
    m = Model(VARIANTS["ch4_four_dg"])
    x = m.initial_state()
    dx = np.random.default_rng(0).standard_normal(m.n)
    f, df = m.rhs_jvp(0.0, x, dx)
    assert np.array_equal(f, m.rhs(0.0, x)) or np.allclose(f, m.rhs(0.0, x), rtol=0, atol=1e-12)
    assert np.allclose(df, m.jacobian(0.0, x) @ dx, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize(
    "voltage_ff, expected",
    [
        (True, [-8.7, -9.9 + 1.6j, -9.9 - 1.6j, -11.9]),
        (False, [-4.9 + 5.0j, -4.9 - 5.0j, -5.7 + 5.0j, -5.7 - 5.0j]),
    ],
)
def test_exact_eigenvalues_of_the_stiff_bus_gfr(voltage_ff, expected):
    m = Model(stiff_bus_system(voltage_ff))
    lam = np.linalg.eigvals(m.jacobian(0.0, m.initial_state()))
    lam = lam[np.abs(lam) > 1e-6]
    lam = lam[np.argsort(np.abs(lam))][:4]
    assert np.all(lam.real < 0)
    for e in expected:
        assert np.min(np.abs(lam - e)) < 0.15


def _meas_inj(m, x, inj):
    """Model.measurements with a bus injection (the value path of measurements_jvp)."""
    ctx: dict = {}
    v, i_br, _ = m.network_solution(0.0, x, ctx, inj)
    out = {}
    for b, sl in zip(m.blocks, m.layout.block_slices):
        meas = b.measure(x[sl], v, i_br, ctx)
        out.update(meas if b is m.gfr else {f"{b.kind}.{k}": val for k, val in meas.items()})
    return out


@pytest.mark.parametrize(
    "name, inputs",
    [
        ("ch4_four_dg", ("injection", "w_star", "e_star")),
        ("ch4_four_dg/static_lc", ("injection", "w_star")),
        ("ch3_case1/device", ("w_star", "e_star")),
    ],
)
def test_linearize_matches_finite_differences(name, inputs):
    outputs = ("freq", "v", "p_f", "q_f", "p", "q", "v_pcc", "theta_pcc")
    m = Model(VARIANTS[name])
    x = m.initial_state()
    x = x + 1e-4 * np.random.default_rng(3).standard_normal(x.size)
    A, B, C, D, un, yn = linearize(m, 0.0, x, inputs=inputs, outputs=outputs)
    ng = m.gfr.n
    assert A.shape == (m.n, m.n) and B.shape == (m.n, len(un)) and C.shape == (len(yn), m.n)
    assert D.shape == (len(yn), len(un)) and len(yn) == ng * len(outputs)
    assert yn[0] == f"{m.gfr.names[0]}/freq"
    np.testing.assert_array_equal(A, m.jacobian(0.0, x))

    def y(xx, inj=None):
        meas = _meas_inj(m, xx, inj)
        return np.concatenate([np.atleast_1d(meas[o]) for o in outputs])

    h = 1e-6
    Cf = np.empty_like(C)
    for k in range(m.n):
        dx = np.zeros(m.n)
        dx[k] = h * max(1.0, abs(x[k]))
        Cf[:, k] = (y(x + dx) - y(x - dx)) / (2 * dx[k])
    _assert_close(C, Cf)
    ids = list(m.system.net.bus_ids)
    for j, nm in enumerate(un):
        if nm.startswith("bus"):
            bus_id, comp = nm[3:].split("/")
            e = np.zeros(m.n_bus, complex)
            e[ids.index(type(ids[0])(bus_id))] = h * (1.0 if comp == "id" else 1j)
            b_fd = (m.rhs(0.0, x, e) - m.rhs(0.0, x, -e)) / (2 * h)
            d_fd = (y(x, e) - y(x, -e)) / (2 * h)
        else:  # a set point: an input through its state
            k = m.layout.names.index(nm)
            dx = np.zeros(m.n)
            dx[k] = h
            b_fd = (m.rhs(0.0, x + dx) - m.rhs(0.0, x - dx)) / (2 * h)
            d_fd = (y(x + dx) - y(x - dx)) / (2 * h)
        _assert_close(B[:, [j]], b_fd[:, None])
        _assert_close(D[:, [j]], d_fd[:, None])
    if "injection" in inputs:
        assert any(nm.startswith("bus") for nm in un)


@pytest.mark.parametrize(
    "name, outputs",
    [
        ("ch4_four_dg", ("freq", "v", "p_f", "q_f")),
        ("ch4_four_dg/static_lc", ("freq", "v", "p", "q")),
        ("ch3_case1", ("freq", "p_f")),
        ("appA_case1", ("sg.freq", "sg.p", "sg.v")),
    ],
)
def test_linearize_load_inputs_match_load_scale_events(name, outputs):
    """A load input column is the derivative of the plant under a load_scale event: dynamic and
    static load branches, parallel R || L loads (Appendix A case 1)."""
    m = Model(VARIANTS[name])
    x = m.initial_state()
    A, B, C, D, un, yn = linearize(m, 0.0, x, inputs=("load",), outputs=outputs)
    assert un == [f"{nm}/scale" for nm in m.load_names] and len(un) > 0

    def scaled(load, factor):
        mm = m.fresh()
        mm.apply_event(LoadScale(load, factor), x)
        meas = mm.measurements(0.0, x)
        return mm.rhs(0.0, x), np.concatenate([np.atleast_1d(meas[o]) for o in outputs])

    h = 1e-6
    for j, nm in enumerate(un):
        (fp, yp), (fm, ym) = scaled(nm[: -len("/scale")], 1 + h), scaled(nm[: -len("/scale")], 1 - h)
        _assert_close(B[:, [j]], ((fp - fm) / (2 * h))[:, None])
        _assert_close(D[:, [j]], ((yp - ym) / (2 * h))[:, None])
        assert np.abs(B[:, j]).max() > 0


def test_measurements_jvp_values_equal_measurements():
    m = Model(VARIANTS["ch4_four_dg"])
    x = m.initial_state()
    meas = m.measurements(0.0, x)
    val, tan = m.measurements_jvp(0.0, x, np.eye(m.n))
    for k in ("freq", "v", "p_f", "q_f", "p", "q", "v_pcc", "theta_pcc"):
        np.testing.assert_allclose(val[k], meas[k], rtol=0, atol=1e-12)
        assert tan[k].shape == (m.gfr.n, m.n)


def test_block_without_tangents_raises():
    class Bare(Block):
        kind = "bare"
        names: list = []

    m = Model(_sys("appA_case1"))
    m.blocks.append(Bare())
    m.layout.block_slices.append(slice(m.n, m.n))
    with pytest.raises(NotImplementedError, match="Bare"):
        m.jacobian(0.0, m.initial_state(polish=False))


def test_linearize_appendix_a_case3_injection_and_gfl_outputs():
    """Capacitor buses take current injections; other blocks' outputs come prefixed ("gfl.freq")."""
    m = Model(VARIANTS["appA_case3"])
    x = m.initial_state()
    A, B, C, D, un, yn = linearize(m, 0.0, x, inputs=("injection",), outputs=("gfl.freq", "sg.freq"))
    assert len(un) == 2 * m.n_bus and un[0].startswith("bus")
    gfl_name = f"{m.blocks[1].names[0]}/freq" if m.blocks[1].names else "gfl[0]/freq"
    assert yn == [gfl_name, f"{m.blocks[0].names[0]}/freq"]
    assert [b.kind for b in m.blocks][:2] == ["sg", "gfl"]
    h = 1e-6
    for j in range(len(un)):
        bus = j // 2
        e = np.zeros(m.n_bus, complex)
        e[bus] = h * (1.0 if j % 2 == 0 else 1j)
        b_fd = (m.rhs(0.0, x, e) - m.rhs(0.0, x, -e)) / (2 * h)
        _assert_close(B[:, [j]], b_fd[:, None])
        y = lambda inj: np.concatenate([_meas_inj(m, x, inj)[o] for o in ("gfl.freq", "sg.freq")])
        _assert_close(D[:, [j]], ((y(e) - y(-e)) / (2 * h))[:, None])
    for k in range(m.n):
        dx = np.zeros(m.n)
        dx[k] = h * max(1.0, abs(x[k]))
        y = lambda xx: np.concatenate([m.measurements(0.0, xx)[o] for o in ("gfl.freq", "sg.freq")])
        _assert_close(C[:, [k]], ((y(x + dx) - y(x - dx)) / (2 * dx[k]))[:, None])


def test_linearize_ieee69_with_tiny_shunts():
    """All 69 buses are index-2 (only inductive branches) as shipped, where a current injection has no
    state-space input; VFlexP's tiny-shunt option makes each bus a capacitor state that takes one."""
    s = copy.deepcopy(VARIANTS["ieee69"])
    s.net.bus_c_extra = np.full(s.net.n_bus, 1e-4)
    m = Model(s)
    x = m.initial_state(polish=False)
    A, B, C, D, un, yn = linearize(m, 0.0, x)
    assert len(un) == 2 * 69 and un[:2] == ["bus1/id", "bus1/iq"] and len(yn) == 4 * m.gfr.n
    h = 1e-3
    for j in (0, 1, 51, 137):
        e = np.zeros(m.n_bus, complex)
        e[j // 2] = h * (1.0 if j % 2 == 0 else 1j)
        _assert_close(B[:, [j]], ((m.rhs(0.0, x, e) - m.rhs(0.0, x, -e)) / (2 * h))[:, None])
    assert injection_buses_admissible(Model(VARIANTS["ieee69"])).size == 0


def test_jacobian_after_events():
    """Tripped GFr (frozen states), scaled load, opened GFl: the model's current topology."""
    m = Model(VARIANTS["ch4_four_dg"])
    x = m.initial_state()
    x, _ = m.apply_event(Trip(m.gfr.names[1]), x)
    x, _ = m.apply_event(LoadScale(m.system.loads.names[0] if m.system.loads.names else "L1", 1.5), x)
    _assert_close(m.jacobian(0.0, x), fd_jacobian(m.rhs, 0.0, x))
    m = Model(VARIANTS["appA_case3"])
    x = m.initial_state()
    x, _ = m.apply_event(Trip(m.blocks[1].names[0]), x)
    _assert_close(m.jacobian(0.0, x), fd_jacobian(m.rhs, 0.0, x))
