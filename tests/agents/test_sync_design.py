"""Synchronisation PI design on the two-DG model (agents/sync_design.py), against the thesis.

Thesis numbers used: Table 4.2 (v = 400 V, Z_12 = j 2 pi 50 20 mH, m_P = 2e-4 rad/s/W, MG at 49.5 Hz,
theta_diff(0) = pi, T_d = 30 ms in Figs. 4.5a-d), Table 4.3 (K_PS = 0.0155, K_IS = 0.0062, T_d = 3.2 ms,
c_f = 30, m_D = 5.33e-5 rad/W), the design ranges of Fig. 4.5 (omega_0 = 0.5-1.5 rad/s, phi_m = 50-80 deg),
Section 4.4.2 (the derivative droop roughly halves the peak, leaves the synchronisation time almost
unchanged and greatly reduces the effect of the delay), Section 4.4.1 (the peak grows with T_d and omega_0)
and Section 4.6.2 (about ten seconds to synchronise). The grid frequency of the Table 4.2 study is not
given: 50 Hz (our reading). The thesis prints the Fig. 4.5 values only in the lost figures, so the
synchronisation times and peaks of the Table 4.3 design below are our reduced model's, kept as
regression values (noted where they are).
"""

import math

import numpy as np
import pytest

from gridswarm.agents.sync_design import (
    InfeasibleDesign,
    TwoDGPlant,
    close_transient,
    closed_loop_poles,
    crossovers,
    design_pi,
    margins,
    peak_abs,
    peak_deviation,
    plant_phase,
    simulate_two_dg,
    sync_time,
)

X12 = 2 * math.pi * 50 * 20e-3  # Table 4.2: j 6.2832 ohm
M_P, M_D = 2e-4, 5.33e-5


def table_4_2(t_d=0.03, m_d=0.0, unit="deg"):
    return TwoDGPlant.from_line(400.0, 400.0, X12, M_P, m_d, 30.0, t_d, unit)


# ---------------------------------------------------------------------------------------- the model


def test_derived_constants():
    """K_12 = 400^2 / 6.2832 = 25 465 W/rad; 1 + 2 m_D K_12 = 3.714 with the Table 4.3 m_D."""
    p = table_4_2(m_d=M_D)
    assert p.k12 == pytest.approx(25465, rel=1e-4)
    assert p.k12 / p.k_eff == pytest.approx(3.714, rel=1e-3)


def test_closed_form_matches_the_state_space():
    """The closed form (eliminating P_12 algebraically) against the state-space realisation built from the
    differential equations, the delay by Padé-3 (accurate for omega T_d << 1)."""
    for m_d in (0.0, M_D):
        p = table_4_2(t_d=0.03, m_d=m_d)
        A, B, C, D = p.state_space(3)
        for w in (0.05, 0.5, 2.0, 10.0):
            s = 1j * w
            h = C @ np.linalg.solve(s * np.eye(A.shape[0]) - A, B) + D
            assert h[0, 0] == pytest.approx(p(s), rel=2e-5)
            assert h[1, 0] == pytest.approx(p.p12(s), rel=2e-4)
        num, den = p.transfer_function(3)
        assert np.polyval(num, 1j) / np.polyval(den, 1j) == pytest.approx(p(1j), rel=2e-5)


def test_low_frequency_limits():
    """The leader's angle integrates its set point (P -> 180/pi / s) and the pair exchanges no power in
    steady state (P_12 -> 0); a set-point step moves (T_d + 1/c_f) / (m_P1 + m_P2) W s of energy between
    the two DGs (the final value of P_12(s) / s)."""
    p = table_4_2(t_d=0.03, m_d=M_D)
    s = 1e-6j
    assert p(s) * s == pytest.approx(180 / math.pi, rel=1e-4)
    assert abs(p.p12(s) / s) == pytest.approx((0.03 + 1 / 30) / (2 * M_P), rel=1e-4)


# ---------------------------------------------------------------------------------------- PI design


def test_table_4_3_gains_have_the_design_margins():
    """Table 4.3's K_PS = 0.0155, K_IS = 0.0062 on the Table 4.2 pair, theta in degrees: a crossover of
    0.96 rad/s and a 66 deg phase margin (65.6 deg at T_d = 30 ms, 66.4 deg at 3.2 ms), inside the design
    ranges of Fig. 4.5. Read in radians they would cross over at 0.08 rad/s with 11 deg, outside them."""
    for t_d, pm_deg in ((0.03, 65.6), (0.0032, 66.4)):
        for m_d in (0.0, M_D):
            wc, pm = margins(table_4_2(t_d, m_d), 0.0155, 0.0062)
            assert wc == pytest.approx(0.96, abs=0.005)
            assert math.degrees(pm) == pytest.approx(pm_deg, abs=0.15)
    wc, pm = margins(table_4_2(0.03, 0.0, "rad"), 0.0155, 0.0062)
    assert wc == pytest.approx(0.08, abs=0.002) and math.degrees(pm) == pytest.approx(11.1, abs=0.3)


def test_design_reproduces_table_4_3():
    """(4.23)-(4.27) for omega_0 = 0.96 rad/s, phi_m = 65.6 deg on the Table 4.2 pair at T_d = 30 ms gives
    Table 4.3's gains (I = K_PS / K_IS = 2.5 s)."""
    d = design_pi(table_4_2(0.03, M_D), 0.96, math.radians(65.6))
    assert d.k_ps == pytest.approx(0.0155, rel=0.005)
    assert d.k_is == pytest.approx(0.0062, rel=0.01)
    assert d.integral_time == pytest.approx(2.5, rel=0.01)
    wc, pm = margins(table_4_2(0.03, M_D), d.k_ps, d.k_is)
    assert wc == pytest.approx(0.96, rel=1e-6) and pm == pytest.approx(math.radians(65.6), rel=1e-6)


def test_design_on_an_integrator_by_hand():
    """P = 1/s, omega_0 = 2 rad/s, phi_m = 60 deg: phi_p = -90 deg, phi_c = -30 deg, I = tan 60 deg / omega_0,
    K = sin 60 deg * omega_0 (A_p = 1/omega_0): K_PS = sqrt(3), K_IS = K / I = 2."""
    d = design_pi(lambda s: 1 / s, 2.0, math.radians(60))
    assert math.degrees(d.phi_c) == pytest.approx(-30.0)
    assert d.k_ps == pytest.approx(math.sqrt(3)) and d.k_is == pytest.approx(2.0)
    L = (d.k_ps + d.k_is / 2j) / 2j
    assert abs(L) == pytest.approx(1.0) and math.degrees(np.angle(L)) == pytest.approx(-120.0)


def test_feasibility_check():
    p = table_4_2(0.03)
    with pytest.raises(InfeasibleDesign, match=r"reachable margins are \(0.0, 88.2\) deg"):
        design_pi(p, 1.0, math.radians(95))  # a PI only lags: at most 88 deg of margin at 1 rad/s here
    # at 30 rad/s the pair's dynamics lift the plant's phase to -81 deg: 95 deg becomes reachable
    assert math.degrees(plant_phase(p, 30.0)) == pytest.approx(-81.3, abs=0.2)
    d = design_pi(p, 30.0, math.radians(95))
    assert margins(p, d.k_ps, d.k_is)[1] == pytest.approx(math.radians(95), rel=1e-6)
    with pytest.raises(InfeasibleDesign, match="in degrees"):
        design_pi(p, 1.0, 60.0)
    with pytest.raises(InfeasibleDesign, match="no PI gives a positive phase margin"):
        design_pi(lambda s: np.exp(-s) / s, 2.0, math.radians(30))  # phase -205 deg at 2 rad/s
    resonant = lambda s: (1 / s) * 100 / (s * s + 0.2 * s + 100)  # lightly damped mode at 10 rad/s
    with pytest.raises(InfeasibleDesign, match="also crosses 0 dB"):
        design_pi(resonant, 1.0, math.radians(60))


def test_designs_over_the_fig_4_5_ranges_are_stable():
    for t_d in (0.0032, 0.03, 0.1):
        p = table_4_2(t_d, 0.0)
        for w0 in (0.5, 1.0, 1.5):
            for pm in (50, 65, 80):
                d = design_pi(p, w0, math.radians(pm))
                assert closed_loop_poles(p, d.k_ps, d.k_is).real.max() < 0
                assert len(crossovers(p, d.k_ps, d.k_is)) == 1


# ---------------------------------------------------------------------------------------- time domain


def test_time_domain_model_matches_the_linear_closed_loop():
    """Small signals (a 5 deg start, no frequency offset, no wrapping): the Euler run with the exact delay
    line against the closed loop of the Padé state space (scipy lsim), theta_diff and P_12."""
    from scipy import signal

    for m_d in (0.0, M_D):
        p = table_4_2(0.0032, m_d)
        r = simulate_two_dg(
            p,
            0.0155,
            0.0062,
            t_end=8.0,
            dt=1e-4,
            record_every=10,
            theta_diff0=math.radians(5.0),
            omega_star0=2 * math.pi * 50,
        )
        A, B, C, _ = p.state_space(3)
        n = A.shape[0]
        Acl = np.zeros((n + 1, n + 1))  # states: plant, PI integrator; input theta_g [deg]
        Acl[:n, :n] = A - 0.0155 * B @ C[:1]
        Acl[:n, n:] = B
        Acl[n, :n] = -0.0062 * C[0]
        Bcl = np.vstack([0.0155 * B, [[0.0062]]])
        Ccl = np.vstack([np.hstack([-C[:1], [[0.0]]]), np.hstack([C[1:], [[0.0]]])])  # theta_diff, P_12
        _, y, _ = signal.lsim((Acl, Bcl, Ccl, np.array([[1.0], [0.0]])), np.full(r.t.size, 5.0), r.t)
        assert np.max(np.abs(np.degrees(r.theta_diff) - y[:, 0])) < 0.005  # measured 1e-4 deg
        assert np.max(np.abs(r.p12 - y[:, 1])) < 0.005 * np.max(np.abs(y[:, 1]))  # measured 0.07 %


@pytest.mark.slow
@pytest.mark.parametrize(
    "t_d, m_d, ts, peak_kw",
    [(0.03, 0.0, 12.9, 2.40), (0.03, M_D, 12.9, 0.88), (0.0032, 0.0, 13.0, 1.41), (0.0032, M_D, 13.0, 0.51)],
)
def test_table_4_3_design_transient(t_d, m_d, ts, peak_kw):
    """The Table 4.2 transient (MG at 49.5 Hz, grid 180 deg ahead) with the Table 4.3 gains. Sync time and
    peak are our reduced model's values (the thesis gives them only in Fig. 4.5), kept as regression anchors."""
    r = simulate_two_dg(table_4_2(t_d, m_d), 0.0155, 0.0062, t_end=25.0, dt=2e-4, record_every=5)
    assert sync_time(r.t, r.theta_diff) == pytest.approx(ts, abs=0.15)
    assert peak_abs(r.p12) / 1e3 == pytest.approx(peak_kw, rel=0.03)
    assert abs(r.omega1[-1] - 2 * math.pi * 50) < 1e-3  # synchronised: the MG at the grid frequency


def test_derivative_droop_halves_the_peak():
    """Section 4.4.2: with m_D = 5.33e-5 the peak is (at least) halved - here cut 2.7 times - while the
    synchronisation time is almost unchanged."""
    runs = {
        m: simulate_two_dg(table_4_2(0.03, m), 0.0155, 0.0062, t_end=25.0, dt=2e-4, record_every=5) for m in (0.0, M_D)
    }
    ratio = peak_abs(runs[0.0].p12) / peak_abs(runs[M_D].p12)
    assert 2.0 < ratio < 3.5
    ts = [sync_time(r.t, r.theta_diff) for r in runs.values()]
    assert abs(ts[0] - ts[1]) < 0.05 * ts[0]


def test_four_dg_like_start_takes_about_ten_seconds():
    """The lab start (Section 4.6.2: theta_diff settles "in ten seconds, approximately"): the MG below the
    grid at 49.92 Hz (2 pi 50 - m_P * 2502 W), Table 4.3 gains and delay. Ours: 8.9 s from +180 deg,
    8.6 s from -180 deg; the peak 0.54 kW with m_D."""
    p = table_4_2(0.0032, M_D)
    w0 = 2 * math.pi * 50 - M_P * 2502
    for theta0, ts in ((math.pi, 8.94), (-math.pi + 1e-9, 8.58)):
        r = simulate_two_dg(p, 0.0155, 0.0062, t_end=20.0, dt=2e-4, record_every=5, omega_star0=w0, theta_diff0=theta0)
        assert sync_time(r.t, r.theta_diff) == pytest.approx(ts, abs=0.1)
        assert 7.0 < ts < 12.0
    assert peak_abs(r.p12) == pytest.approx(530, rel=0.05)


@pytest.mark.slow
def test_fig_4_5_trends():
    """Fig. 4.5 (Section 4.4.1-4.4.2): the peak grows with the delay and with omega_0 (phi_m = 60 deg); a
    higher omega_0 synchronises faster; with m_D the delay's effect on the peak is much smaller."""
    peaks, times = {}, {}
    for m_d in (0.0, M_D):
        for t_d in (0.0, 0.03, 0.1):
            p = table_4_2(t_d, m_d)
            for w0 in (1.0, 1.5):
                d = design_pi(p, w0, math.radians(60))
                r = simulate_two_dg(p, d.k_ps, d.k_is, t_end=20.0, dt=2e-4, record_every=5)
                peaks[m_d, t_d, w0], times[m_d, t_d, w0] = peak_abs(r.p12), sync_time(r.t, r.theta_diff)
    for m_d in (0.0, M_D):
        for w0 in (1.0, 1.5):
            assert peaks[m_d, 0.0, w0] < peaks[m_d, 0.03, w0] < peaks[m_d, 0.1, w0]
        for t_d in (0.0, 0.03, 0.1):
            assert peaks[m_d, t_d, 1.0] < peaks[m_d, t_d, 1.5]
            assert times[m_d, t_d, 1.5] < times[m_d, t_d, 1.0]
    spread = lambda m: peaks[m, 0.1, 1.0] - peaks[m, 0.0, 1.0]
    assert spread(M_D) < 0.5 * spread(0.0)


@pytest.mark.slow
def test_clip_synchronises_more_slowly():
    """Fig. 4.8 (red): the saturated PI (4.28) also synchronises but later ("Close 2" after "Close 1")."""
    p = table_4_2(0.0032, M_D)
    w0 = 2 * math.pi * 50 - M_P * 2502
    free = simulate_two_dg(p, 0.0155, 0.0062, t_end=40.0, dt=2e-4, record_every=5, omega_star0=w0)
    sat = simulate_two_dg(p, 0.0155, 0.0062, t_end=40.0, dt=2e-4, record_every=5, omega_star0=w0, clip_pu=0.003)
    assert np.max(np.abs(sat.omega_star1 - w0)) <= 0.003 * 2 * math.pi * 50 + 1e-9
    assert sync_time(free.t, free.theta_diff) < sync_time(sat.t, sat.theta_diff) < 40.0


# ---------------------------------------------------------------------------------------- metrics


def test_sync_time_on_known_series():
    t = np.arange(0, 10, 1e-3)
    th = np.radians(10.0) * np.exp(-t / 2.0)  # below 2 deg from t = 2 ln 5 = 3.219 s
    assert sync_time(t, th) == pytest.approx(2 * math.log(5), abs=2e-3)
    bump = th + np.radians(3.0) * ((t > 6.0) & (t < 6.5))  # leaves the band again until 6.5 s
    assert sync_time(t, bump) == pytest.approx(6.5, abs=2e-3)
    assert sync_time(t, bump, t_start=1.0) == pytest.approx(5.5, abs=2e-3)
    assert sync_time(t, th + 2 * np.pi) == pytest.approx(2 * math.log(5), abs=2e-3)  # wrapped
    assert sync_time(t, np.radians(5.0) * np.cos(t)) == math.inf  # never settles
    assert sync_time(t, np.zeros_like(t)) == 0.0


def test_peaks_on_known_series():
    t = np.linspace(0, 1, 1001)
    assert peak_abs(-3.0 * np.sin(2 * np.pi * t)) == pytest.approx(3.0, rel=1e-5)
    p = np.stack([1.0 + 0.5 * (t >= 0.5) * np.exp(-(t - 0.5) * 10), 2.0 - 0.8 * (t > 0.6)], axis=1)
    assert peak_deviation(t, p, 0.4) == pytest.approx(0.8)
    assert peak_deviation(t, p[:, 0], 0.4) == pytest.approx(0.5, rel=1e-3)
    assert peak_deviation(t, p, 0.4, t_end=0.55) == pytest.approx(0.5, rel=1e-3)


def test_close_transient_on_known_series():
    """A close at 2 s: P rises 0.05 and decays, Q steps by 0.3 kVAr (as at "Close 1"), f dips 0.01 Hz."""
    t = np.arange(0, 4, 1e-3)
    after = t >= 2.0
    p = 2.5 + 0.05 * after * np.exp(-(t - 2.0) * 20)
    q = 0.027 + 0.3 * after
    f = 50.0 - 0.01 * after * np.sin(np.pi * np.clip(t - 2.0, 0, 0.5) / 0.5)
    tr = close_transient(t, 2.0, p, q, f, window_s=1.0)
    assert tr.dp == pytest.approx(0.05) and tr.dq == pytest.approx(0.3) and tr.df == pytest.approx(0.01, rel=1e-3)
    two = close_transient(t, 2.0, np.stack([p, 2 * p], 1), np.stack([q, q], 1), f)
    assert two.dp == pytest.approx(0.1)
    with pytest.raises(ValueError):
        close_transient(t, 0.0, p, q, f)
