"""Linear small-signal toolbox (plant.linear): thesis §3.2-3.3, §A.3.3, App. B, §2.7.2."""

import warnings

import numpy as np
import pytest
from scipy.interpolate import pade as scipy_pade

from gridswarm.plant.linear import (
    accumulated_relevance,
    balanced_realization,
    balanced_reduce,
    eig_order,
    eigenvalue_sensitivity,
    gramians,
    hankel_singular_values,
    modal_reduce,
    modes,
    pade,
    pade3,
    pade_coefficients,
    phase_magnitude,
    relevance,
    residualise,
    root_locus,
    select_by_threshold,
    series_delay,
    truncate,
)

try:
    import control
except ImportError:  # the "test" extra installs python-control (and slycot); the rest runs without it
    control = None
needs_control = pytest.mark.skipif(control is None, reason="python-control not installed")

# G(s) = 1/((s+2)(s+3)) in controllable canonical form: every quantity of the RC has a closed form
A0 = np.array([[-5.0, -6.0], [1.0, 0.0]])
B0 = np.array([[1.0], [0.0]])
C0 = np.array([[0.0, 1.0]])


def random_stable(n, m, p, seed, margin=0.5):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A -= (np.linalg.eigvals(A).real.max() + margin) * np.eye(n)
    return A, rng.standard_normal((n, m)), rng.standard_normal((p, n)), rng.standard_normal((p, m))


def stiff_system(seed=7):
    """Time constants 1e-6..1e-1 s (the spread of a microgrid model, thesis Fig. 3.4), with weak
    coupling and a well-conditioned basis."""
    rng = np.random.default_rng(seed)
    n = 8
    rates = np.logspace(1, 6, n)
    core = np.diag(-rates) + np.triu(rng.standard_normal((n, n)), 1) * rates[None, :] * 0.1
    S = np.eye(n) + 0.3 * rng.standard_normal((n, n))
    return S @ core @ np.linalg.inv(S), rng.standard_normal((n, 2)), rng.standard_normal((3, n))


def freqresp(A, B, C, D, s):
    return C @ np.linalg.solve(s * np.eye(A.shape[0]) - A, B) + D if A.size else D.astype(complex)


# ---------------------------------------------------------------- closed-form example


def test_closed_form_example():
    r = relevance(A0, B0, C0)
    np.testing.assert_allclose(r.modal.lam, [-3, -2], atol=1e-12)
    np.testing.assert_allclose(r.hsv, [0.1, 1 / 60], rtol=1e-9)
    np.testing.assert_allclose(r.modal.P, [[0.6, 0.4], [0.4, 0.6]], atol=1e-9)
    np.testing.assert_allclose(r.Pbar, [[0.36, 0.64], [0.64, 0.36]], atol=1e-9)
    np.testing.assert_allclose(r.r_lambda_hat, [0.0466667, 0.07], atol=1e-7)
    np.testing.assert_allclose(r.r_lambda, [2 / 3, 1], atol=1e-9)
    np.testing.assert_allclose(r.rx_hat, [0.8, 0.8666667], atol=1e-7)
    np.testing.assert_allclose(r.rc_max, [12 / 13, 1], atol=1e-9)  # the thesis (max) normalisation
    np.testing.assert_allclose(r.rc_sum, [12 / 25, 13 / 25], atol=1e-9)  # VFlexP (sum) normalisation
    assert r.rc is r.rc_max
    np.testing.assert_allclose(relevance(A0, B0, C0, normalisation="sum").rc, [12 / 25, 13 / 25], atol=1e-9)
    np.testing.assert_allclose(np.abs(r.Ab), [[0.714286, 1.714286], [1.714286, 4.285714]], atol=1e-6)
    np.testing.assert_allclose(np.abs(r.Bb).ravel(), 0.377964, atol=1e-6)
    np.testing.assert_allclose(np.abs(r.Cb).ravel(), 0.377964, atol=1e-6)
    np.testing.assert_allclose(r.T @ r.Tinv, np.eye(2), atol=1e-12)
    assert [name for name, _ in r.ranking()] == ["x2", "x1"]
    ap = relevance(A0, B0, C0, method="rel_approx")
    np.testing.assert_allclose(ap.r_lambda, [2 / 3, 1], atol=1e-12)
    np.testing.assert_allclose(ap.rc_max, [12 / 13, 1], atol=1e-12)
    assert list(eig_order(r.modal)) == [2, 1]  # slowest mode (-2) takes x2, its largest participation


def test_random_six_state_diagonal_similarity():
    """The RC is invariant to a diagonal state scaling 1e-3..1e3 (P (3.6) is, and the balanced
    realisation does not depend on the coordinates), to a permutation and to a uniform I/O scaling."""
    A, B, C, _ = random_stable(6, 2, 3, seed=1)
    rng = np.random.default_rng(2)
    d = 10.0 ** rng.uniform(-3, 3, 6)
    rc = relevance(A, B, C).rc_max
    rc_s = relevance(A * d[:, None] / d[None, :], B * d[:, None], C / d[None, :]).rc_max
    np.testing.assert_allclose(rc_s, rc, rtol=1e-8, atol=1e-10)
    perm = rng.permutation(6)
    np.testing.assert_allclose(relevance(A[np.ix_(perm, perm)], B[perm], C[:, perm]).rc_max, rc[perm], rtol=1e-8)
    np.testing.assert_allclose(relevance(A, 3.7 * B, 0.2 * C).rc_max, rc, rtol=1e-8)  # uniform I/O scaling


# ---------------------------------------------------------------- Gramians, HSVs, balancing vs python-control


@needs_control
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gramians_hsv_match_python_control(seed):
    A, B, C, D = random_stable(7, 2, 3, seed)
    sys = control.ss(A, B, C, D)
    Wc, Wo = gramians(A, B, C)
    np.testing.assert_allclose(Wc, control.gram(sys, "c"), rtol=1e-8, atol=1e-12 * np.abs(Wc).max())
    np.testing.assert_allclose(Wo, control.gram(sys, "o"), rtol=1e-8, atol=1e-12 * np.abs(Wo).max())
    g = hankel_singular_values(A, B, C)
    np.testing.assert_allclose(g, control.hsvd(sys), rtol=1e-8)
    np.testing.assert_allclose(g, np.sqrt(np.sort(np.linalg.eigvals(Wc @ Wo).real)[::-1]), rtol=1e-8)
    bal = balanced_realization(A, B, C)
    np.testing.assert_allclose(bal.T @ bal.Tinv, np.eye(7), atol=1e-10)
    np.testing.assert_allclose(bal.T @ Wc @ bal.T.T, np.diag(g), atol=1e-9 * g[0])
    np.testing.assert_allclose(bal.Tinv.T @ Wo @ bal.Tinv, np.diag(g), atol=1e-9 * g[0])
    for method, ctl in (("truncate", "truncate"), ("residualise", "matchdc")):
        red = balanced_reduce(A, B, C, D, 4, method=method)
        ref = control.balred(sys, 4, method=ctl)
        for s in (0.0, 0.7j, 5j):
            np.testing.assert_allclose(
                freqresp(*red.ss, s), freqresp(ref.A, ref.B, ref.C, ref.D, s), rtol=1e-6, atol=1e-9
            )


@needs_control
def test_stiff_hsv_match_python_control():
    """Time constants 1e-6..1e-1: HSVs over many decades agree with SLICOT (via python-control).

    The error of a computed HSV scales with the largest one (they are singular values of a product of
    Gramian factors), so the small ones are compared relative to g_1: 1e-9 g_1 is 4e-4 of the smallest
    here (the two libraries differ by about 3e-11 g_1 with numpy 2.4 / scipy 1.17 / slycot 0.7)."""
    A, B, C = stiff_system()
    g = hankel_singular_values(A, B, C)
    ref = control.hsvd(control.ss(A, B, C, 0))
    assert ref[-1] < 1e-5 * ref[0]  # the HSVs do span many decades
    np.testing.assert_allclose(g, ref, rtol=1e-5, atol=1e-9 * ref[0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = relevance(A, B, C)
        d = 10.0 ** np.random.default_rng(0).uniform(-3, 3, A.shape[0])
        rs = relevance(A * d[:, None] / d[None, :], B * d[:, None], C / d[None, :])
    np.testing.assert_allclose(r.modal.P.sum(axis=0), 1, atol=1e-12)
    assert np.all(np.isfinite(r.rc_max)) and r.rc_max.max() == 1
    np.testing.assert_allclose(rs.rc_max, r.rc_max, atol=1e-9)


# ---------------------------------------------------------------- modal analysis


def test_participation_properties():
    A = random_stable(8, 1, 1, seed=3)[0]
    m = modes(A)
    np.testing.assert_allclose(m.W @ m.V, np.eye(8), atol=1e-10)
    np.testing.assert_allclose(np.einsum("ij,ji->i", m.W, m.V), 1, atol=1e-10)
    np.testing.assert_allclose(m.P.sum(axis=0), 1, atol=1e-12)
    assert np.all((m.P >= 0) & (m.P <= 1))
    pos = np.flatnonzero(m.lam.imag > 0)
    assert pos.size
    for i in pos:
        j = np.argmin(np.abs(m.lam - m.lam[i].conj()))
        np.testing.assert_allclose(m.P[:, i], m.P[:, j], atol=1e-10)
    top = m.dominant_states(0, 2)
    assert top[0][1] == m.P[:, 0].max() and top[0][1] >= top[1][1]


def test_damping_and_frequency_of_a_known_oscillator():
    """x'' + 2 zeta w_n x' + w_n^2 x = 0 (zeta = 0.3, w_n = 2 pi 50 rad/s) and a real mode at -7 1/s,
    in coordinates scrambled by a similarity: damping ratio zeta, damped frequency
    50 sqrt(1 - zeta^2) Hz, eigenvalues in Hz -15 +- j 50 sqrt(0.91); a real mode has damping 1, and so,
    by convention, has a zero eigenvalue."""
    zeta, wn = 0.3, 2 * np.pi * 50
    core = np.zeros((3, 3))
    core[:2, :2] = [[0.0, 1.0], [-(wn**2), -2 * zeta * wn]]
    core[2, 2] = -7.0
    S = np.eye(3) + 0.3 * np.random.default_rng(16).standard_normal((3, 3))
    m = modes(S @ core @ np.linalg.inv(S))
    osc = np.abs(m.lam.imag) > 1.0
    assert osc.sum() == 2
    np.testing.assert_allclose(m.damping[osc], zeta, rtol=1e-9)
    np.testing.assert_allclose(np.abs(m.freq_hz[osc]), 50 * np.sqrt(1 - zeta**2), rtol=1e-9)
    np.testing.assert_allclose(
        np.sort_complex(m.lam_hz[osc]), [-15 - 50j * np.sqrt(0.91), -15 + 50j * np.sqrt(0.91)], rtol=1e-9
    )
    np.testing.assert_allclose(m.lam_hz[~osc], -7 / (2 * np.pi), rtol=1e-9)
    np.testing.assert_allclose(m.damping[~osc], 1.0, rtol=1e-12)
    np.testing.assert_array_equal(modes(np.diag([0.0, -2.0])).damping, [1.0, 1.0])


def test_eigenvalue_sensitivity_finite_difference():
    A = random_stable(6, 1, 1, seed=4)[0]
    dA = np.random.default_rng(5).standard_normal((6, 6))
    m = modes(A)
    h = 1e-6
    lp, lm = (np.linalg.eigvals(A + s * h * dA) for s in (1, -1))
    match = lambda lam: lam[[np.argmin(np.abs(lam - l0)) for l0 in m.lam]]
    np.testing.assert_allclose(
        eigenvalue_sensitivity(m.W, m.V, dA), (match(lp) - match(lm)) / (2 * h), rtol=1e-5, atol=1e-7
    )


def test_root_locus_tracks_modes():
    rng = np.random.default_rng(6)
    S = np.eye(5) + 0.4 * rng.standard_normal((5, 5))

    def build(a):
        re, im = -3 + 0.5 * a, 1 + a
        core = np.zeros((5, 5))
        core[0, 0], core[1, 1], core[4, 4] = -1 - a, -8 + a, -12
        core[2:4, 2:4] = [[re, im], [-im, re]]
        return S @ core @ np.linalg.inv(S)

    vals = np.linspace(0, 2, 21)
    tracks = root_locus(build, vals)
    exact = np.array([[-1 - a, -8 + a, -3 + 0.5 * a + 1j * (1 + a), -3 + 0.5 * a - 1j * (1 + a), -12] for a in vals])
    for k in range(5):
        col = np.argmin(np.abs(exact[0] - tracks[0, k]))
        np.testing.assert_allclose(tracks[:, k], exact[:, col], atol=1e-8)


def test_phase_magnitude_display():
    phase, mag, stable = phase_magnitude(np.array([-1 + 1j, -1 - 1j, 1 + 1j, -2.0, 1j * 0 + 0.5]))
    np.testing.assert_allclose(phase, [135, 45, 180, 0])
    np.testing.assert_allclose(mag, [np.sqrt(2), np.sqrt(2), 2, 0.5])
    assert list(stable) == [True, False, True, False]


# ---------------------------------------------------------------- numerical care


def test_unstable_and_marginal_modes():
    A, B, C, _ = random_stable(5, 1, 2, seed=8)
    Ai = np.block([[A, np.zeros((5, 1))], [np.ones((1, 5)), np.zeros((1, 1))]])  # appended integrator
    Bi, Ci = np.vstack([B, [[0.0]]]), np.hstack([C, np.ones((2, 1))])
    with pytest.raises(ValueError, match="unstable or marginal eigenvalues"):
        relevance(Ai, Bi, Ci)
    with pytest.raises(ValueError, match="Re\\(lambda\\) < 0"):
        relevance(Ai, Bi, Ci, method="rel_approx")
    with pytest.warns(UserWarning, match="unstable/marginal"):
        r = relevance(Ai, Bi, Ci, g_unstable=1e6)
    # with VFlexP's HSV of 1e6 for unstable modes the marginal mode dominates the RC
    assert r.hsv[-1] == 1e6 and r.rc_max[-1] == 1 and r.rc_max[:-1].max() < 1e-5
    np.testing.assert_allclose(r.T @ r.Tinv, np.eye(6), atol=1e-9)
    np.testing.assert_allclose(r.Ab[:5, 5], 0, atol=1e-9)  # stable part split off (block diagonal) ...
    np.testing.assert_allclose(r.Ab[5, :5], 0, atol=1e-9)
    assert abs(r.Ab[5, 5]) < 1e-9
    Wc, Wo = gramians(r.Ab[:5, :5], r.Bb[:5], r.Cb[:, :5])  # ... and balanced
    np.testing.assert_allclose(Wc, np.diag(r.hsv[:5]), atol=1e-9 * r.hsv[0])
    np.testing.assert_allclose(Wo, np.diag(r.hsv[:5]), atol=1e-9 * r.hsv[0])


def test_nonminimal_state_flagged_and_zero():
    A, B, C, _ = random_stable(5, 2, 2, seed=9)
    An = np.block([[A, np.zeros((5, 1))], [np.zeros((1, 5)), -0.3 * np.ones((1, 1))]])  # decoupled, uncontrollable
    Bn, Cn = np.vstack([B, np.zeros((1, 2))]), np.hstack([C, np.ones((2, 1))])
    with pytest.warns(UserWarning, match="floored"):
        r = relevance(An, Bn, Cn)
    flagged = r.modal.lam[r.flagged_modes]
    np.testing.assert_allclose(flagged, [-0.3])
    assert r.rc_max[-1] < 1e-9
    np.testing.assert_allclose(r.rc_max[:5], relevance(A, B, C).rc_max, rtol=1e-6)


def test_grouped_and_accumulated():
    A, B, C, _ = random_stable(6, 2, 2, seed=10)
    r = relevance(A, B, C, names=["a1", "a2", "b1", "b2", "b3", "c"])
    groups = {"a1": "A", "a2": "A", "b1": "B", "b2": "B", "b3": "B"}
    s, mx = r.grouped(groups), r.grouped(groups, how="max")
    np.testing.assert_allclose(s["A"], r.rc_max[:2].sum())
    np.testing.assert_allclose(mx["B"], r.rc_max[2:5].max())
    assert set(s) == {"A", "B", "c"} and list(s.values()) == sorted(s.values(), reverse=True)
    acc = accumulated_relevance(r.rc_max)
    assert acc[-1] == pytest.approx(1) and np.all(np.diff(acc) >= 0)
    # by hand: RC (0.1, 0.4, 0.2, 0.3) sorted 0.4, 0.3, 0.2, 0.1 accumulate to 0.4, 0.7, 0.9, 1
    np.testing.assert_allclose(accumulated_relevance(np.array([0.1, 0.4, 0.2, 0.3])), [0.4, 0.7, 0.9, 1.0])
    np.testing.assert_array_equal(select_by_threshold(np.array([0.2, 0.9, 0.5, 0.01, 1.0]), 0.5), [1, 2, 4])


# ---------------------------------------------------------------- reduction (App. B, §A.4.2)


@needs_control
def test_residualisation_dc_gain_and_python_control():
    A, B, C, D = random_stable(7, 2, 3, seed=11)
    keep = [0, 2, 3, 6]
    red = residualise(A, B, C, D, keep)
    g0 = D - C @ np.linalg.solve(A, B)
    np.testing.assert_allclose(red.D - red.C @ np.linalg.solve(red.A, red.B), g0, rtol=1e-10, atol=1e-12)
    ref = control.model_reduction(control.ss(A, B, C, D), [1, 4, 5], method="matchdc")
    for M, R in zip(red.ss, (ref.A, ref.B, ref.C, ref.D)):
        np.testing.assert_allclose(M, R, rtol=1e-10, atol=1e-12)
    x_r, u = np.random.default_rng(0).standard_normal(4), np.random.default_rng(1).standard_normal(2)
    x_lr = red.Kx @ x_r + red.Ku @ u
    lr = [1, 4, 5]
    np.testing.assert_allclose((A[lr][:, keep] @ x_r + A[np.ix_(lr, lr)] @ x_lr + B[lr] @ u), 0, atol=1e-10)
    tr = truncate(A, B, C, D, keep)
    ref_t = control.model_reduction(control.ss(A, B, C, D), [1, 4, 5], method="truncate")
    for M, R in zip(tr.ss, (ref_t.A, ref_t.B, ref_t.C, ref_t.D)):
        np.testing.assert_allclose(M, R, rtol=1e-12, atol=0)
    Ai = A.copy()
    Ai[5, :] = 0  # state 5 is a pure integrator of nothing: A22 singular
    with pytest.raises(ValueError, match="singular"):
        residualise(Ai, B, C, D, keep)


def test_truncation_keeps_decoupled_modes():
    A1, B1, C1, _ = random_stable(3, 1, 1, seed=12)
    A2, B2, C2, _ = random_stable(2, 1, 1, seed=13, margin=20)
    A = np.block([[A1, np.zeros((3, 2))], [np.ones((2, 3)), A2]])  # kept block does not see the rest
    tr = truncate(A, np.vstack([B1, B2]), np.hstack([C1, C2]), None, [0, 1, 2])
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(tr.A)), np.sort_complex(np.linalg.eigvals(A1)))
    assert tr.D.shape == (1, 1) and tr.D[0, 0] == 0


def test_modal_reduce():
    A, B, C, D = random_stable(6, 2, 2, seed=14)
    m = modes(A)
    keep = np.flatnonzero(m.lam.real > np.sort(m.lam.real)[2])  # closed under conjugation by construction
    red = modal_reduce(A, B, C, D, keep)
    assert np.isrealobj(red.A) and red.A.shape == (len(keep),) * 2
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(red.A)), np.sort_complex(m.lam[keep]), atol=1e-9)
    np.testing.assert_allclose(freqresp(*red.ss, 0), freqresp(A, B, C, D, 0), rtol=1e-9, atol=1e-12)
    pos = np.flatnonzero(m.lam.imag > 0)
    with pytest.raises(ValueError, match="conjugation"):
        modal_reduce(A, B, C, D, pos[:1])


# ---------------------------------------------------------------- Padé (§2.7.2)


@pytest.mark.parametrize("T", [1e-3, 1e-2, 0.1])
def test_pade3_properties(T):
    A, B, C, D = pade3(T)
    # the (3, 3) approximant of e^{-p} tends to -1 as p -> infinity (leading coefficients -1/120, 1/120)
    assert freqresp(A, B, C, D, 1j * 1e7 / T)[0, 0] == pytest.approx(-1, abs=1e-5)
    w = np.logspace(-2, 2, 41) / T
    H = np.array([freqresp(A, B, C, D, 1j * wk)[0, 0] for wk in w])
    np.testing.assert_allclose(np.abs(H), 1, atol=1e-9)
    low = w * T <= 3
    assert np.max(np.abs(np.unwrap(np.angle(H))[low] + w[low] * T)) < 0.02
    np.testing.assert_allclose(
        np.sort_complex(np.linalg.eigvals(A) * T),
        np.sort_complex([-4.6444, -3.6778 + 3.5088j, -3.6778 - 3.5088j]),
        atol=1e-4,
    )
    assert freqresp(A, B, C, D, 0)[0, 0].real == pytest.approx(1, rel=1e-12)
    np.testing.assert_allclose(freqresp(*pade(T, 3), 1j * 2.1 / T), freqresp(A, B, C, D, 1j * 2.1 / T), rtol=1e-10)


def test_pade_phase_errors_and_orders():
    """Phase error of the third-order approximant against -wT (from its closed form), and orders
    1..5 against scipy.interpolate.pade."""
    A, B, C, D = pade(1.0, 3)
    np.testing.assert_allclose(A, [[-12, -60, -120], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_allclose(C, [[24, 0, 240]])
    np.testing.assert_allclose(pade_coefficients(3), [1, 1 / 2, 1 / 10, 1 / 120])
    for wT, err in ((1, 1e-5), (2, 1.1e-3), (3, 0.015), (5, 0.26)):
        ph = np.angle(freqresp(A, B, C, D, 1j * wT)[0, 0] * np.exp(1j * wT))
        assert abs(ph) == pytest.approx(err, rel=0.25)
    taylor = [(-1.0) ** k / np.prod(np.arange(1, k + 1)) for k in range(11)]
    T = 0.02
    for N in range(1, 6):
        p, q = scipy_pade(taylor, N, N)
        Ap, Bp, Cp, Dp = pade(T, N)
        assert Ap.shape == (N, N)
        assert freqresp(Ap, Bp, Cp, Dp, 1j * 1e7 / T)[0, 0] == pytest.approx((-1) ** N, abs=1e-4)  # p -> infinity
        for wT in (0.3, 1.7, 6.0):
            np.testing.assert_allclose(freqresp(Ap, Bp, Cp, Dp, 1j * wT / T)[0, 0], p(1j * wT) / q(1j * wT), rtol=1e-9)
            assert abs(freqresp(Ap, Bp, Cp, Dp, 1j * wT / T)[0, 0]) == pytest.approx(1, abs=1e-9)
    for f in (pade3, lambda t: pade(t, 4)):
        A, B, C, D = f(0.0)
        assert A.shape == (0, 0) and B.shape == (0, 1) and C.shape == (1, 0) and D[0, 0] == 1
    with pytest.raises(ValueError):
        pade(1.0, 6)


def test_series_delay():
    A, B, C, D = random_stable(3, 2, 1, seed=15)
    T = 0.05
    As, Bs, Cs, Ds = series_delay(A, B, C, D, T)
    assert As.shape == (9, 9)
    Rp = pade(T, 3)
    for w in (0.5, 20.0):
        r = freqresp(*Rp, 1j * w)[0, 0]
        np.testing.assert_allclose(freqresp(As, Bs, Cs, Ds, 1j * w), freqresp(A, B, C, D, 1j * w) * r, rtol=1e-9)
