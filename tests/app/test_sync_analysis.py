"""Chapter 4 analysis (gridswarm/app/sync_analysis.py): the two-DG sweeps of Figs. 4.5 and 4.6 and the
eigenvalues of the linearised microgrid with the synchronisation PI over m_D (Fig. 4.7), against the
thesis.

Thesis numbers used: Section 4.4.2 (m_D = 5.33e-5 rad/W roughly halves the peak power, leaves the
synchronisation time almost unaffected and greatly reduces the effect of the delay), Section 4.4.1
(faster and larger peaks with a higher crossover omega_0; the peak grows with the delay; faster with
a lower phase margin), Section 4.5.2 (Fig. 4.6: the peak falls strongly with m_D, the time stays
almost constant; Fig. 4.7: <1> real with a modulus falling as m_D rises, <2> real, <3> and <4> complex,
both damped at about 0.5 at 5.33e-5, the system stable for m_D <= 6.7e-5 rad/W, the LCL-resonance pair
close to 90 deg), Table 4.3. The thesis's figures are lost, so where it gives no number the expected
values are our model's, noted as such. Our stability limit in m_D is not the thesis's: about 3.9e-4
rad/W against 6.7e-5 (docs/resync.md says why as far as we could find out); the tests pin ours.
"""

import json
import math

import numpy as np
import pytest

from gridswarm.agents.sync import SyncGains, SyncParams, sync_gains, sync_pi_state_space
from gridswarm.agents.sync_design import TwoDGPlant, closed_loop_poles
from gridswarm.app.closed_loop import LinearModel, drive_setpoint, max_real
from gridswarm.app.sync_analysis import (
    SyncLinear,
    delay_sweep_two_dg,
    design_pair,
    md_sweep,
    md_sweep_two_dg,
    phase_margin_sweep,
    sync_sweeps,
    two_dg_metrics,
)

X12 = 2 * math.pi * 50 * 20e-3  # Table 4.2
M_D = 5.33e-5  # Table 4.3
TABLE_4_2 = dict(theta_diff0=math.pi, omega_star0=2 * math.pi * 49.5, omega_g=2 * math.pi * 50.0)


def pair(t_d=0.03, m_d=0.0):
    return TwoDGPlant.from_line(400.0, 400.0, X12, 2e-4, m_d, 30.0, t_d)


# ------------------------------------------------------------------------------ drive_setpoint


def test_drive_setpoint_closes_the_sync_pi_around_an_integrating_angle():
    """A leader whose angle integrates its set point, theta' = omega_b (w* - 1), with the sync PI of
    Table 4.3 on theta_diff = -theta: the closed loop is s^2 + omega_b (k_p s + k_i) = 0, with
    k_p = 0.0155 (rad/s)/deg = 0.0155 * 180/pi / omega_b pu/rad (and k_i alike)."""
    wb = 2 * math.pi * 50
    A = np.array([[0.0, wb], [0.0, 0.0]])  # states theta, w*; the set point held open loop
    lin = LinearModel(A, np.zeros((2, 0)), np.eye(2), np.zeros((2, 0)), ["DG1/theta", "DG1/w*"], [], ["th", "w"])
    law = sync_pi_state_space(sync_gains(SyncParams(), wb, 10e3, 0.006))
    cl = drive_setpoint(lin, "DG1/w*", law, np.array([-1.0, 0.0]))
    kp, ki = 0.0155 * 180 / math.pi, 0.0062 * 180 / math.pi  # (rad/s)/rad, as omega_b * pu
    expected = np.roots([1.0, kp, ki])
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(cl.A)), np.sort_complex(expected), rtol=1e-10)
    assert cl.state_names == lin.state_names and cl.output_names == lin.output_names


@pytest.mark.parametrize("m_d", [0.0, M_D])
def test_drive_setpoint_reproduces_the_two_dg_loop(m_d):
    """The reduced two-DG model (Fig. 4.4) as a plant with a held set point Delta omega*_1, closed by
    drive_setpoint with the law's PI, has the poles that agents/sync_design.py's own closure gives."""
    p = pair(0.03, m_d)
    A, B, C, _ = p.state_space(3)
    n = A.shape[0]
    Ap = np.zeros((n + 1, n + 1))
    Ap[:n, :n], Ap[:n, n:] = A, B  # the set point is a state the plant reads
    names = [f"x{k}" for k in range(n)] + ["DG1/w*"]
    lin = LinearModel(Ap, np.zeros((n + 1, 0)), np.zeros((0, n + 1)), np.zeros((0, 0)), names, [], [])
    law = sync_pi_state_space(SyncGains(0.0155, 0.0062, None, 0.0, 0.0, 0.0, 0.0))  # SI, theta in deg
    theta = np.concatenate([-C[0], [0.0]])  # theta_diff = theta_g - theta_1 with theta_g = 0
    cl = drive_setpoint(lin, "DG1/w*", law, theta)
    want = closed_loop_poles(p, 0.0155, 0.0062)
    got = np.linalg.eigvals(cl.A)
    got = got[np.abs(got) > 1e-9]  # the closure of sync_design has no state for the held set point's offset
    for lam in want:
        assert np.min(np.abs(got - lam)) < 1e-6 * max(1.0, abs(lam))


def test_drive_setpoint_pcc_delay_is_a_pade_block_on_theta_diff():
    """With a 30 ms delay on theta_diff the slow closed-loop pair satisfies 1 + C(s) P(s) e^{-sT} = 0
    (the Pade block of order 3 is exact to ~(sT)^7 there)."""
    p = pair(0.03, M_D)
    A, B, C, _ = p.state_space(3)
    n = A.shape[0]
    Ap = np.zeros((n + 1, n + 1))
    Ap[:n, :n], Ap[:n, n:] = A, B
    lin = LinearModel(
        Ap, np.zeros((n + 1, 0)), np.zeros((0, n + 1)), np.zeros((0, 0)), [f"x{k}" for k in range(n)] + ["w"], [], []
    )
    law = sync_pi_state_space(SyncGains(0.0155, 0.0062, None, 0.0, 0.0, 0.0, 0.0))
    cl = drive_setpoint(lin, "w", law, np.concatenate([-C[0], [0.0]]), delay_s=0.03, label="theta_diff")
    assert cl.state_names[-3:] == ["Delay-theta_diff(1)", "Delay-theta_diff(2)", "Delay-theta_diff(3)"]
    lam = np.linalg.eigvals(cl.A)
    slow = lam[(np.abs(lam) > 1e-6) & (np.abs(lam) < 2.0) & (lam.imag > 0)]
    assert slow.size == 1
    s = slow[0]
    assert abs(1 + (0.0155 + 0.0062 / s) * p(s) * np.exp(-s * 0.03)) < 1e-4


def test_drive_setpoint_needs_a_pi():
    lin = LinearModel(np.zeros((1, 1)), np.zeros((1, 0)), np.zeros((0, 1)), np.zeros((0, 0)), ["w"], [], [])
    with pytest.raises(ValueError):
        drive_setpoint(lin, "w", (np.array([[-1.0]]), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1))), np.ones(1))


# ------------------------------------------------------------------------------ Figs. 4.5, 4.6 (reduced model)


@pytest.mark.slow
def test_derivative_droop_cuts_the_peak_and_keeps_the_time():
    """Section 4.4.2 with the Table 4.3 gains on Table 4.2: the peak is "halved" and the synchronisation
    time "almost unaffected". Ours: divided by 2.7, the time unchanged to 0.1 %."""
    t0, p0 = two_dg_metrics(pair(0.03, 0.0), 0.0155, 0.0062, dt=5e-4, **TABLE_4_2)
    t1, p1 = two_dg_metrics(pair(0.03, M_D), 0.0155, 0.0062, dt=5e-4, **TABLE_4_2)
    assert 1.6 < p0 / p1 < 3.5
    assert abs(t1 - t0) < 0.02 * t0
    assert 11.0 < t0 < 15.0  # our reduced model: 12.9 s (Table 4.3's gains, 30 ms)


@pytest.mark.slow
def test_fig_4_5e_f_peak_grows_with_the_delay_less_so_with_m_d():
    """Fig. 4.5e: the peak grows with T_d (phi_m = 60 deg); Fig. 4.5f: the derivative droop greatly
    reduces the delay's effect. Ours at omega_0 = 1 rad/s: 1.28 -> 4.30 kW over 0-100 ms without m_D,
    0.45 -> 1.78 kW with it."""
    rows = delay_sweep_two_dg(pair(0.03), (0.0, 0.01, 0.03, 0.1), (1.0,), 60.0, (0.0, M_D), TABLE_4_2, dt=5e-4)
    for m in (0.0, M_D):
        peaks = [r["peak_w"] for r in rows if r["m_d"] == m]
        assert all(b > a for a, b in zip(peaks, peaks[1:]))
    without = [r["peak_w"] for r in rows if r["m_d"] == 0.0]
    with_md = [r["peak_w"] for r in rows if r["m_d"] == M_D]
    assert with_md[-1] - with_md[0] < 0.6 * (without[-1] - without[0])
    assert all(r["feasible"] for r in rows)


@pytest.mark.slow
def test_fig_4_5a_c_omega_0_and_phase_margin_trends():
    """Fig. 4.5a, c (T_d = 30 ms, no m_D): a higher omega_0 synchronises faster with a larger peak (here
    between 1 and 1.5 rad/s; below 1 rad/s the PI does not stop Table 4.2's 0.5 Hz slip before theta_diff
    wraps, and the wrap's jump of the proportional term sets the peak, so it is not monotonic there); a
    lower phase margin synchronises faster (80 -> 70 deg). The thesis's "lower phi_m: larger peak" is
    not reproduced: ours falls with phi_m (2.65, 2.41, 2.17 kW at 80, 60, 50 deg; docs/resync.md)."""
    rows = phase_margin_sweep(pair(0.03), (1.0, 1.5), (50.0, 60.0, 70.0, 80.0), (0.0,), TABLE_4_2, dt=5e-4)
    at = {(r["omega_0"], r["phi_m_deg"]): r for r in rows}
    for ph in (50.0, 60.0, 70.0, 80.0):
        assert at[1.5, ph]["sync_time_s"] < at[1.0, ph]["sync_time_s"]
        assert at[1.5, ph]["peak_w"] > at[1.0, ph]["peak_w"]
    for w in (1.0, 1.5):
        assert at[w, 70.0]["sync_time_s"] < at[w, 80.0]["sync_time_s"]
    # our (not the thesis's) phase-margin trend of the peak at 1 rad/s
    assert at[1.0, 50.0]["peak_w"] < at[1.0, 60.0]["peak_w"] < at[1.0, 80.0]["peak_w"]


@pytest.mark.slow
def test_fig_4_6_peak_falls_with_m_d_time_constant():
    """Fig. 4.6 (simplified model, Table 4.3 gains): the peak falls strongly as m_D rises, the
    synchronisation time stays almost constant."""
    rows = md_sweep_two_dg(pair(0.0032), 0.0155, 0.0062, (0.0, 2e-5, M_D, 1e-4), TABLE_4_2, dt=2e-4)
    peaks = [r["peak_w"] for r in rows]
    times = [r["sync_time_s"] for r in rows]
    assert all(b < a for a, b in zip(peaks, peaks[1:]))
    assert peaks[-1] < 0.4 * peaks[0]
    assert max(times) - min(times) < 0.01 * min(times)


def test_design_pair_is_table_4_2_for_the_two_dg_scenario():
    p, info = design_pair("ch4_two_dg_sync")
    assert info["pair"] == ["DG1", "DG2"]
    assert info["x12_ohm"] == pytest.approx(X12, rel=1e-4)  # 2 x 0.6912 + 4.9009 ohm
    assert (p.m_p1, p.m_d1, p.c_f, p.t_d) == pytest.approx((2e-4, M_D, 30.0, 0.03))


@pytest.mark.slow
def test_sync_sweeps_report_is_json():
    r = sync_sweeps(
        "ch4_two_dg_sync",
        omega_0s=(1.0,),
        phi_m_degs=(60.0,),
        delays_s=(0.03,),
        delay_omega_0s=(1.0,),
        m_d_values=(0.0, M_D),
        dt=5e-4,
    )
    json.dumps(r, allow_nan=False)
    assert set(r) >= {"pair", "start", "gains", "fig4_5_phase_margin", "fig4_5_delay", "fig4_6_m_d", "thesis"}
    assert r["start"]["f_mg_hz"] == pytest.approx(49.5) and r["start"]["f_g_hz"] == pytest.approx(50.0)
    g = r["gains"]["without_m_d"]  # Table 4.3's gains on Table 4.2: inside the design ranges of Fig. 4.5
    assert 0.5 < g["omega_c"] < 1.5 and 50 < g["phase_margin_deg"] < 80
    assert len(r["fig4_5_phase_margin"]) == 2 and len(r["fig4_6_m_d"]) == 2


# ------------------------------------------------------------------------------ Fig. 4.7 (full model)


@pytest.fixture(scope="module")
def lab_sweep():
    """The Table 4.3 microgrid (resistive load, 3.2 ms mean delay), m_D from 0 to 4e-4 rad/W."""
    return md_sweep("ch4_lab", [0.0, 1e-5, 2e-5, 3e-5, 4e-5, M_D, 6.7e-5, 1e-4, 2e-4, 4e-4, 8e-4])


def _group(sweep, label):
    (g,) = [g for g in sweep["groups"] if g["thesis_label"] == label]
    return g


@pytest.mark.slow
def test_stable_at_the_chosen_m_d_with_the_thesis_damping(lab_sweep):
    """Section 4.5.2: stable at m_D = 5.33e-5, <3> and <4> damped at about 0.5 there (ours 0.58 and
    0.47); the two dampings trade against each other (one rises, the other falls with m_D)."""
    row = next(r for r in lab_sweep["sweep"] if r["m_d"] == M_D)
    assert row["stable"]
    z3 = [t["damping"] for t in _group(lab_sweep, "<3>")["track"]]
    z4 = [t["damping"] for t in _group(lab_sweep, "<4>")["track"]]
    k = lab_sweep["m_d_values"].index(M_D)
    assert 0.4 < z3[k] < 0.65 and 0.4 < z4[k] < 0.65
    assert z3[-3] > z3[0] and z4[-3] < z4[0]  # over 0 .. 2e-4
    assert _group(lab_sweep, "<3>")["kind"] == _group(lab_sweep, "<4>")["kind"] == "complex"


def test_mode_1_is_real_and_slows_with_m_d(lab_sweep):
    """<1>: real, its modulus falls as m_D rises; it lives in the converters' angles (the integral of
    the frequency). <2>: real, the power measurement filter (1/T_c = 667 1/s at m_D = 0)."""
    g1, g2 = _group(lab_sweep, "<1>"), _group(lab_sweep, "<2>")
    assert g1["kind"] == "real" and g1["element"] == "frame"
    mags = [t["modulus"] for t in g1["track"]]
    assert all(b < a for a, b in zip(mags, mags[1:]))
    assert g2["kind"] == "real" and g2["element"] == "LPFP"
    assert g2["track"][0]["modulus"] == pytest.approx(1 / 1.5e-3, rel=0.02)


def test_our_stability_limit_in_m_d(lab_sweep):
    """The thesis: stable for m_D <= 6.7e-5 rad/W. Ours (this model): 3.9e-4 rad/W, where a 330 Hz mode
    of the current loop and LC filter with the power filter crosses the axis; still stable at
    6.7e-5 (docs/resync.md: the operating point, the delays, the frame and m_P do not explain it)."""
    lim = lab_sweep["limit_m_d"]
    assert lim is not None and 3.5e-4 < lim < 4.5e-4
    assert next(r for r in lab_sweep["sweep"] if r["m_d"] == 6.7e-5)["stable"]
    mode = lab_sweep["limit_mode"]
    assert abs(mode["re"]) < 1.0 and 200 < mode["freq_hz"] < 500
    assert any(s.endswith("/Pf") for s in mode["dominant_states"])
    assert not next(r for r in lab_sweep["sweep"] if r["m_d"] == 8e-4)["stable"]


def test_lcl_resonance_is_lightly_damped(lab_sweep):
    """Section 4.5.2: the LCL-resonance pair sits close to 90 deg (lightly damped): ours at 1.5 kHz."""
    lcl = [m for m in lab_sweep["reference"]["modes"] if m["freq_hz"] > 1000]
    assert lcl and min(m["damping"] for m in lcl) < 0.05 and all(m["re"] < 0 for m in lcl)


@pytest.mark.slow
def test_sync_mode_and_the_limit_do_not_depend_on_the_pcc_or_link_delays():
    """The synchronisation loop's own mode (0.6 rad/s, led by omega*_1) barely moves with a delay on
    the PCC measurement or the links, and the limit in m_D not at all: it is a fast converter mode."""
    vals = [0.0, M_D, 3e-4, 4e-4, 5e-4]
    base = md_sweep("ch4_lab", vals)
    assert base["sync_mode"]["dominant_states"][0] == "DG1/w*"
    assert 0.3 < base["sync_mode"]["modulus"] < 1.0
    for kw in (dict(pcc_delay_s=0.03), dict(delay_s=0.0), dict(delay_s=0.03)):
        r = md_sweep("ch4_lab", vals, **kw)
        assert r["limit_m_d"] == pytest.approx(base["limit_m_d"], rel=2e-3)
        assert r["sync_mode"]["modulus"] == pytest.approx(base["sync_mode"]["modulus"], rel=0.05)
    assert r["delays"]["link_delay_s"] == 0.03


def test_mean_delay_of_the_stochastic_links():
    b = SyncLinear("ch4_lab")
    assert b.swarm.links.default.delay_s == pytest.approx(3.2e-3)  # 2.2 ms + U[0, 2 ms) -> mean 3.2 ms
    assert b.pf.omega == pytest.approx(1.0, abs=1e-12)  # linearised at the grid's frequency


def test_the_sync_loop_removes_the_rotation_mode_of_the_fixed_frame():
    """The sync PI is what ties the microgrid's angle to the grid: with the leader's set point held
    (S1, no PI) the fixed frame keeps the zero eigenvalue of a common rotation of every angle, and the
    held set point omega*_1 is one more; the loop turns the two into the synchronisation pair, the
    slowest non-structural mode."""
    b = SyncLinear("ch4_lab")
    held = np.linalg.eigvals(b.build(M_D, sync=False)[0].A)
    closed = np.linalg.eigvals(b.build(M_D)[0].A)
    assert np.sum(np.abs(held) < 1e-5) == np.sum(np.abs(closed) < 1e-5) + 2
    slow = closed[np.abs(closed) > 1e-5]
    assert 0.3 < np.min(np.abs(slow)) < 1.0 and max_real(b.build(M_D)[0].A) < 0


@pytest.mark.slow
def test_md_sweep_report_is_json_and_plots(tmp_path):
    r = md_sweep("ch4_four_dg_sync", [0.0, M_D, 4e-4], plots=tmp_path)
    json.dumps(r, allow_nan=False)
    assert (tmp_path / "fig4_7.png").stat().st_size > 0
    assert r["operating_point"]["breaker"] == "open" and r["operating_point"]["f_pu"] == pytest.approx(1.0)
    assert r["delays"]["pcc_delay_s"] == 0.0 and r["delays"]["link_delays_s"]["DG1->DG2"] == pytest.approx(3.2e-3)
    # the Fig. 4.8 load (10 kVAr) lowers our limit a little (3.3e-4 against 3.9e-4 resistive)
    assert 2.8e-4 < r["limit_m_d"] < 4e-4


@pytest.mark.slow
def test_69_bus_limit_is_far_below_the_droop_ratio():
    """Section 4.7 reuses the four-converter parameters. Keeping m_D / m_P = 0.2665 s gives 2.7e-8 rad/W
    on the 69-bus case, unstable in our model; the limit is 3.8e-9 rad/W (a 30 Hz mode of DG1's current
    loop and power filter) and the scenario's 1e-9 is stable."""
    r = md_sweep("ieee69_sync", [0.0, 1e-9, 2e-9, 5e-9, 2.67e-8])
    assert r["limit_m_d"] == pytest.approx(3.8e-9, rel=0.05)
    assert [row["stable"] for row in r["sweep"]] == [True, True, True, False, False]
    assert 20 < r["limit_mode"]["freq_hz"] < 40
