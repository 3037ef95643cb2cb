"""Re-synchronisation laws of Chapter 4 (agents/sync.py): angle measurement, PIs, the closing-condition
evaluator, the leader's state machine S0-S5 with its safety properties, and a closed-loop run of the
leader and three consensus followers on a toy microgrid.

Toy microgrid (pu on S_b = 10 kVA, quasi-static, our choice): four droop converters with the Table 4.3
droops (m_P = 2e-4 rad/s/W, m_D = 5.33e-5 rad/W) behind x_i = 0.24 pu (X_o + X_V = 3.83 ohm on
Z_b = 16 ohm) on one bus with a 1 pu (10 kW) constant-power load; the main grid at 1 pu frequency
behind x_g = 0.01 pu and the contactor. DC power flow: P_i = (delta_i - theta_c) / (x_i + m_D) (the
derivative droop theta_i = delta_i - m_D P_i is solved with the flow), the bus angle theta_c from the
load balance; d delta_i / dt = omega_b (omega*_i - m_P P_f,i - 1) with the T_c = 1.5 ms power filter.
"""

import math
from types import SimpleNamespace as NS
from typing import NamedTuple

import numpy as np
import pytest

from gridswarm.agents.secondary import LocalMeas, NeighbourValue, SecondaryAgent, SecondaryParams, consensus_rates
from gridswarm.agents.sync import (
    ClosingCheck,
    PowerStep,
    SyncLeader,
    SyncParams,
    SyncState,
    angle_difference,
    closing_conditions,
    droop_ratio_sum,
    leader_power_setpoint,
    pi_law,
    power_pi,
    power_pi_state_space,
    sync_gains,
    sync_pi,
    sync_pi_state_space,
    wrap_angle,
)

OMEGA_B = 2 * math.pi * 50
S_B = 10e3
F_B = 50.0
T_S = 0.01
M_P = 2e-4 * S_B / OMEGA_B  # Table 4.3 droop in pu
DEG = math.pi / 180


def reading(t, p_f=0.25, w_star=1.0, seq=None, freq=None, e_star=1.0, in_service=True):
    seq = int(round(t / T_S)) if seq is None else seq
    return NS(
        seq=seq,
        t=t,
        freq=w_star - M_P * p_f if freq is None else freq,
        v=1.0,
        p_f=p_f,
        q_f=0.0,
        w_star=w_star,
        e_star=e_star,
        m_p=M_P,
        n_q=1e-3,
        in_service=in_service,
    )


def pcc(t, theta_deg, df_hz=0.0, dv=0.0, p_pcc=math.nan):
    return NS(t=t, theta_diff=math.radians(theta_deg), dfreq=df_hz / F_B, dv=dv, p_pcc=p_pcc)


def leader(params=None, g=0.0, secondary=None, **kw):
    params = params or SyncParams(**kw)
    return SyncLeader(
        "DG1", {}, g, secondary or SecondaryParams(c_f=30.0, c_v=0.0), params, T_S, OMEGA_B, S_B, F_B, M_P, 4.0
    )


# ---------------------------------------------------------------------------------------- measurement


def test_wrap_angle_principal_value():
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)  # (-pi, pi]
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_angle(math.radians(359.0)) == pytest.approx(math.radians(-1.0))
    x = np.array([-7.0, -math.pi, 0.5, math.pi, 7.0])
    w = wrap_angle(x)
    assert np.all((w > -math.pi) & (w <= math.pi + 1e-15))
    assert np.allclose(np.cos(w), np.cos(x)) and np.allclose(np.sin(w), np.sin(x))


def test_angle_difference_is_frame_independent_and_signed():
    """(4.11): grid at +170 deg, MG at -170 deg -> the grid leads by -20 deg after wrapping, in any frame."""
    vg, vmg = 1.02 * np.exp(1j * math.radians(170)), 0.98 * np.exp(-1j * math.radians(170))
    assert angle_difference(vg, vmg) == pytest.approx(math.radians(-20))
    rot = np.exp(1j * 1.234)  # another common frame
    assert angle_difference(vg * rot, vmg * rot) == pytest.approx(math.radians(-20))
    assert angle_difference(-1 + 0j, 1 + 0j) == pytest.approx(math.pi)
    assert angle_difference(complex(-1, -0.0), 1 + 0j) == pytest.approx(math.pi)  # -pi folds to +pi
    assert angle_difference(np.exp(1j * 0.1), 1.0) > 0  # grid ahead: positive


# ---------------------------------------------------------------------------------------- PI laws


def test_table_4_3_gains_in_their_units():
    """K_PS = 0.0155: 1 deg of theta_diff gives 0.0155 rad/s; K_PP = 2e-5: 1 W of error gives 2e-5 rad/s
    (K_PP / m_P1 = 0.1 of Table 4.3), and per second the integrators add K_IS, K_IP."""
    g = sync_gains(SyncParams(), OMEGA_B, S_B, M_P)
    u, dx = sync_pi(0.0, math.radians(1.0), g)
    assert u * OMEGA_B == pytest.approx(0.0155) and dx * OMEGA_B == pytest.approx(0.0062)
    u, dx = power_pi(0.0, 1.0 / S_B, 0.0, g)
    assert u * OMEGA_B == pytest.approx(2e-5) and dx * OMEGA_B == pytest.approx(2e-4)
    g_si = sync_gains(SyncParams(k_pp=2e-5, k_ip=2e-4), OMEGA_B, S_B, 123.0)  # explicit SI: droop ignored
    assert g_si.k_pp == pytest.approx(g.k_pp) and g_si.k_ip == pytest.approx(g.k_ip)
    g_rad = sync_gains(SyncParams(angle_unit="rad"), OMEGA_B, S_B, M_P)
    assert sync_pi(0.0, 1.0, g_rad)[0] * OMEGA_B == pytest.approx(0.0155)


def test_state_space_read_off_the_laws():
    g = sync_gains(SyncParams(clip_pu=0.003), OMEGA_B, S_B, M_P)
    A, B, C, D = sync_pi_state_space(g)  # the clip is not part of the linear model
    assert (A[0, 0], C[0, 0]) == (0.0, 1.0)
    assert B[0, 0] * OMEGA_B * DEG == pytest.approx(0.0062) and D[0, 0] * OMEGA_B * DEG == pytest.approx(0.0155)
    A, B, C, D = power_pi_state_space(g)
    assert B[0, 0] == pytest.approx(M_P * 1.0) and D[0, 0] == pytest.approx(M_P * 0.1)


def test_clip_and_anti_windup():
    """(4.28) clamps Delta omega*_1 at 0.003 pu; while clamped the integrator stops, so the output
    leaves the limit as soon as the error reverses (an unclamped integrator would stay wound up)."""
    lim, kp, ki, dt = 0.003, 0.01, 0.5, 0.01
    x = 0.0
    for _ in range(1000):  # a long large positive error
        u, dx = pi_law(x, 1.0, kp, ki, lim)
        x += dt * dx
    assert u == lim
    assert x <= lim + ki * dt  # stopped near the limit, not 5 pu
    u, _ = pi_law(x, -0.2, kp, ki, lim)
    assert u < lim  # out of saturation at once
    u, dx = pi_law(0.0, -1.0, kp, ki, lim)
    assert (u, dx) == (-lim, 0.0)  # clamped by the proportional part alone: no integration outward
    u, dx = pi_law(0.0, 0.1, kp, ki, lim)
    assert (u, dx) == (pytest.approx(0.001), ki * 0.1)  # inside the limits: a plain PI
    un, _ = pi_law(np.array([0.0, 0.0]), np.array([1.0, -1.0]), kp, ki, lim)
    assert list(un) == [0.003, -0.003]


def test_leader_power_setpoint_4_14():
    """Four equal droops: a 4 kW MG step is 1 kW for DG1; a twice-as-stiff DG3 (m_P halved) takes twice."""
    assert droop_ratio_sum([M_P] * 4) == 4.0
    assert leader_power_setpoint(4000.0, 4.0) == 1000.0
    m = [M_P, M_P, M_P / 2, M_P]
    assert leader_power_setpoint(5000.0, droop_ratio_sum(m)) == pytest.approx(1000.0)


# ---------------------------------------------------------------------------------------- closing conditions


def test_closing_conditions_each_tolerance():
    p = SyncParams()
    assert closing_conditions(math.radians(1.9), 0.019, 0.049, p)[0]
    ok, why = closing_conditions(math.radians(2.1), 0.0, 0.0, p)
    assert not ok and "theta_diff" in why and "not <" in why
    assert not closing_conditions(0.0, -0.021, 0.0, p)[0]
    assert not closing_conditions(0.0, 0.0, -0.06, p)[0]
    assert not closing_conditions(0.0, math.nan, 0.0, p)[0]  # not measured: not satisfied
    assert not closing_conditions(0.0, 0.0, math.nan, p)[0]
    assert closing_conditions(0.0, 0.0, math.nan, SyncParams(volt_tol_pu=None))[0]  # voltage not checked


def test_closing_check_hold_uses_measurement_time():
    c = ClosingCheck(SyncParams(hold_s=0.5))
    st = [c.update(0.01 * k, 0.0, 0.0, 0.0) for k in range(50)]
    assert not any(s.ready for s in st) and st[-1].held_s == pytest.approx(0.49)
    assert c.update(0.49, 0.0, 0.0, 0.0).held_s == pytest.approx(0.49)  # the same measurement again: no progress
    assert c.update(0.50, 0.0, 0.0, 0.0).ready
    assert not c.update(0.51, math.radians(3), 0.0, 0.0).ok  # one bad sample restarts the hold
    assert not c.update(0.52, 0.0, 0.0, 0.0).ready and c.update(1.02, 0.0, 0.0, 0.0).ready


# ---------------------------------------------------------------------------------------- state machine


def run_script(
    ld,
    theta_deg,
    t_end,
    df_hz=lambda t: 0.0,
    dv=lambda t: 0.0,
    delay=0,
    p_f=lambda t: 0.25,
    dso=lambda req, k: ("close", 1),
):
    """Step ``ld`` with scripted PCC angles; the DSO answers a close request after n periods (closing the
    breaker: ``("close", n)``), refuses it (``("refuse", n)``) or ignores it (None)."""
    out, answer, closed = [], None, False
    for k in range(int(round(t_end / T_S))):
        t = k * T_S
        m = pcc(t - delay * T_S, theta_deg(t - delay * T_S), df_hz(t), dv(t)) if t >= delay * T_S else None
        breaker, reply = None, None
        if answer is not None and k >= answer[1]:
            if answer[0] == "close":
                closed, breaker, reply = True, True, NS(ok=True, text="closed")
            else:
                reply = NS(ok=False, text="not permitted")
            answer = None
        o = ld.step(
            reading(t, p_f(t), w_star=ld.inner.w_star if ld.inner.w_star is not None else 1.0), [], m, breaker, reply
        )
        if o.request is not None and o.request.kind == "close":
            a = dso(o.request, k)
            answer = None if a is None else (a[0], k + a[1])
        out.append((t, o, closed))
    return out


def first(out, cond):
    return next((t, o) for t, o, _ in out if cond(o))


def test_sequence_s0_to_s5_with_bumpless_switch():
    ld = leader(
        t_start=1.0,
        hold_s=1.0,
        setpoints=(PowerStep(2.0, None, 4000.0),),
        secondary=SecondaryParams(c_f=30.0, c_v=0.0, t_on=0.5),
    )
    theta = lambda t: max(0.0, 30.0 * (4.0 - t) / 3.0)  # 30 deg at 1 s, 0 from 4 s on
    out = run_script(ld, theta, 10.0)
    states = [o.state for _, o, _ in out]
    assert states[0] == SyncState.ISLANDED_PRIMARY
    assert first(out, lambda o: o.state == SyncState.ISLANDED_SECONDARY)[0] == pytest.approx(0.5)
    assert first(out, lambda o: o.state == SyncState.SYNCHRONISING)[0] == pytest.approx(1.0)
    # |theta| < 2 deg from t > 3.8 s; the request comes once that has held 1 s
    t_req, o_req = first(out, lambda o: o.request is not None)
    assert o_req.request.kind == "close" and o_req.request.target == "grid"
    assert 4.79 < t_req < 4.82 and o_req.request.held_s >= 1.0 - 1e-9 and "held" in o_req.request.reason
    assert o_req.state == SyncState.CLOSING
    t_gc, o_gc = first(out, lambda o: o.state == SyncState.GRID_CONNECTED)
    assert t_gc == pytest.approx(t_req + T_S)
    k = int(round(t_gc / T_S))
    assert out[k][1].omega_star == pytest.approx(out[k - 1][1].omega_star, abs=1e-15)  # bumpless
    t5, o5 = first(out, lambda o: o.state == SyncState.POWER_TRACKING)
    assert t5 == pytest.approx(t_gc + 2.0)
    assert ld.p_set == pytest.approx(0.25 + 4000.0 / S_B / 4)  # (4.14): +4 kW MG -> +1 kW for DG1
    assert sum(1 for _, o, _ in out if o.request is not None) == 1
    # the ramp of theta is followed by the PI: omega* moved up while theta > 0
    assert out[int(3.0 / T_S)][1].delta_omega > 0


@pytest.mark.slow
def test_never_requests_close_without_the_hold():
    """Random PCC data (angles, slips, voltage errors, 0-2 periods of delay, gaps): a close request is
    only ever sent when every PCC measurement of the last hold_s satisfied all three tolerances
    (checked here on the raw values, not through the evaluator)."""
    rng = np.random.default_rng(7)
    hold, tol = 0.3, (2.0, 0.02, 0.05)
    ld = leader(t_start=0.0, hold_s=hold, close_timeout_s=0.2)
    delivered, requests, theta = [], 0, 0.0  # (measurement time, all tolerances met)
    for k in range(6000):
        t = k * T_S
        theta = float(np.clip(theta + rng.normal(0, 0.4), -5, 5))
        m = None
        tm = t - T_S * int(rng.integers(0, 3))
        if rng.random() > 0.1 and (not delivered or tm > delivered[-1][0]):  # in order; 10 % gaps
            m = pcc(tm, theta, rng.normal(0, 0.008), rng.normal(0, 0.02))
            delivered.append((tm, abs(theta) < tol[0] and abs(m.dfreq * F_B) < tol[1] and abs(m.dv) < tol[2]))
        o = ld.step(reading(t), [], m, None, None)
        if o.request is not None and o.request.kind == "close":
            requests += 1
            t_new = delivered[-1][0]
            bad = [tm for tm, good in delivered if not good]
            run_start = min(tm for tm, good in delivered if tm > (max(bad) if bad else -1.0))
            assert delivered[-1][1] and t_new - run_start >= hold - 1e-9, t
    assert requests >= 3  # the test did exercise requests (and timeouts back to S2)


def test_refusal_and_timeout_restart_the_hold():
    ld = leader(t_start=0.0, hold_s=0.5, close_timeout_s=0.3)
    out = run_script(ld, lambda t: 0.0, 3.0, dso=lambda req, k: ("refuse", 2))
    reqs = [t for t, o, _ in out if o.request is not None and o.request.kind == "close"]
    assert reqs[0] == pytest.approx(0.5)
    # refused 2 periods later; the hold starts again with the next measurement
    assert reqs[1] - reqs[0] == pytest.approx(3 * T_S + 0.5)
    assert "refused" in ld.log[-1][1] or any("refused" in txt for _, txt in ld.log)
    ld = leader(t_start=0.0, hold_s=0.5, close_timeout_s=0.3)
    out = run_script(ld, lambda t: 0.0, 3.0, dso=lambda req, k: None)
    reqs = [t for t, o, _ in out if o.request is not None and o.request.kind == "close"]
    assert reqs[1] - reqs[0] == pytest.approx(0.3 + T_S + 0.5)
    assert all(o.state in (SyncState.SYNCHRONISING, SyncState.CLOSING) for t, o, _ in out if t >= 0.01)


def test_conditions_lost_while_closing_cancel():
    ld = leader(t_start=0.0, hold_s=0.5)
    out = run_script(ld, lambda t: 0.0 if t < 0.55 else 5.0, 1.0, dso=lambda req, k: None)
    cancel = [(t, o) for t, o, _ in out if o.request is not None and o.request.kind == "cancel_close"]
    assert len(cancel) == 1 and cancel[0][0] == pytest.approx(0.55)
    assert cancel[0][1].state == SyncState.SYNCHRONISING


def test_stale_pcc_freezes_the_pi_and_blocks_closing():
    ld = leader(t_start=0.0, hold_s=0.1, pcc_stale_s=0.05)
    outs = []
    for k in range(100):
        t = k * T_S
        m = pcc(t, 10.0 if k < 20 else 0.0) if k < 20 else None  # the PCC link dies at 0.2 s
        outs.append(ld.step(reading(t), [], m))
    w = [o.omega_star for o in outs]
    assert w[19] > w[0]  # the PI acted on the 10 deg
    assert w[30] == w[99]  # frozen once the measurement is stale (not winding up on an old angle)
    assert all(o.request is None for o in outs)


def test_clip_limits_the_sync_kick():
    """A 180 deg start: (4.10) kicks omega*_1 by K_PS * 180 deg = 2.79 rad/s; (4.28) limits it to 0.003 pu."""
    free, clipped = leader(t_start=0.0), leader(t_start=0.0, clip_pu=0.003)
    o1 = free.step(reading(0.0), [], pcc(0.0, 180.0))
    o2 = clipped.step(reading(0.0), [], pcc(0.0, 180.0))
    assert o1.delta_omega * OMEGA_B == pytest.approx(0.0155 * 180 + 0.0062 * 180 * T_S)
    assert o2.delta_omega == pytest.approx(0.003)
    for k in range(1, 500):
        o2 = clipped.step(reading(k * T_S), [], pcc(k * T_S, 180.0))
    assert o2.delta_omega == pytest.approx(0.003) and clipped.x_i < 0.0031


def test_breaker_open_returns_to_island_and_holds():
    ld = leader(t_start=0.0, hold_s=0.1)
    out = run_script(ld, lambda t: 0.0, 1.0)
    assert out[-1][1].state == SyncState.GRID_CONNECTED
    w_before = out[-1][1].omega_star
    o = ld.step(reading(1.0, p_f=0.3), [], pcc(1.0, 0.0), breaker_closed=False)
    assert o.state == SyncState.ISLANDED_SECONDARY and o.omega_star == w_before
    for k in range(1, 50):  # no new synchronisation without a new command
        o = ld.step(reading(1.0 + k * T_S), [], pcc(1.0 + k * T_S, 30.0))
    assert o.state == SyncState.ISLANDED_SECONDARY and o.omega_star == w_before
    ld.command("sync")
    o = ld.step(reading(1.5), [], pcc(1.5, 30.0))
    assert o.state == SyncState.SYNCHRONISING and o.delta_omega > 0


def test_starting_grid_connected_tracks_power():
    ld = leader()
    ld.set_p_g(0.4)  # absolute P*_g = 4 kW total generation -> P*_1 = 1 kW
    o = ld.step(reading(0.0), [], None, breaker_closed=True)
    assert o.state == SyncState.POWER_TRACKING and ld.p_set == pytest.approx(0.1)
    o = ld.step(reading(0.01, p_f=0.25), [])
    assert o.delta_omega < 0  # P_1 above P*_1: lower the set point


def test_pinned_leader_freezes_at_sync_start():
    """IEEE 69-bus style: in S1 the leader's own consensus pins omega to omega_ref (g = 1); the sync PI
    starts from the set point that pinning reached."""
    sec = SecondaryParams(c_f=1.0, c_v=0.0, t_on=0.0)
    ld = leader(SyncParams(t_start=0.5), g=1.0, secondary=sec)
    w = 1.0
    for k in range(50):
        o = ld.step(reading(k * T_S, w_star=w, freq=0.998), [], pcc(k * T_S, 0.0))
        w = o.omega_star
    assert w == pytest.approx(1.0 + 50 * T_S * 0.002)  # d omega*/dt = -c_f g (omega - omega_ref) = +0.002 pu/s
    o = ld.step(reading(0.5, w_star=w, freq=0.998), [], pcc(0.5, 0.0))
    assert o.state == SyncState.SYNCHRONISING and ld.w0 == pytest.approx(w)
    assert o.omega_star == pytest.approx(w)  # theta_diff = 0: no PI action, pinning no longer moves it


def test_voltage_pi_optional():
    ld = leader(t_start=0.0, k_pv=0.5, k_iv=1.0, hold_s=10.0)
    o = ld.step(reading(0.0), [], pcc(0.0, 0.0, dv=0.02))
    assert o.e_star == pytest.approx(1.0 + 0.5 * 0.02 + 1.0 * 0.02 * T_S)
    plain = leader(t_start=0.0).step(reading(0.0), [], pcc(0.0, 0.0, dv=0.02))
    assert plain.e_star == 1.0


def test_followers_are_the_consensus_agent_4_5():
    """(4.5) for a follower with one in-neighbour is the Chapter 2 law without pinning:
    d omega*_i/dt = -c_f [(omega_i - omega_j) + (m_Pi P_i - m_Pj P_j)]."""
    p = SecondaryParams(c_f=30.0, c_v=0.0)
    own = LocalMeas(omega=0.998, v=1.0, p=0.3, q=0.0, m_p=M_P, n_q=0.0)
    nb = {"DG1": NeighbourValue(omega=0.999, mp_p=M_P * 0.2, nq_q=0.0, v=1.0)}
    dw, de = consensus_rates(own, nb, {"DG1": 1.0}, 0.0, p)
    assert dw == pytest.approx(-30.0 * ((0.998 - 0.999) + M_P * (0.3 - 0.2)))
    assert de == 0.0  # no voltage secondary in the 4-DG case (c_v = 0)


# ---------------------------------------------------------------------------------------- closed loop on a toy MG


class Report(NamedTuple):
    src: str
    seq: int
    omega: float
    mp_p: float
    nq_q: float
    v: float
    active: bool


class ToyMG:
    def __init__(self, n=4, x=0.24, x_g=0.01, p_load=1.0, theta_g0=math.pi, tau_f=1.5e-3):
        self.n, self.x, self.x_g, self.p_load, self.theta_g0, self.tau = n, x, x_g, p_load, theta_g0, tau_f
        self.m_p, self.m_d = np.full(n, M_P), np.full(n, 5.33e-5 * S_B)
        self.w_star, self.closed, self.t = np.ones(n), False, 0.0
        self.pf = np.full(n, p_load / n)
        self.delta = (x + self.m_d) * self.pf  # islanded steady state, bus angle 0

    def flows(self):
        y = 1 / (self.x + self.m_d)
        c = 1.0 if self.closed else 0.0
        th_i = (np.sum(self.delta * y) - self.p_load) / np.sum(y)
        th_g = self.theta_g0 + 2 * np.pi * np.round((th_i - self.theta_g0) / (2 * np.pi))  # grid at 1 pu frequency
        th_c = (np.sum(self.delta * y) + c * th_g / self.x_g - self.p_load) / (np.sum(y) + c / self.x_g)
        return (self.delta - th_c) * y, wrap_angle(th_g - th_c), c * (th_g - th_c) / self.x_g

    def advance(self, dt, h=5e-4):
        for _ in range(int(round(dt / h))):
            p, _, _ = self.flows()
            self.delta = self.delta + h * OMEGA_B * (self.w_star - self.m_p * self.pf - 1.0)
            self.pf = self.pf + h * (p - self.pf) / self.tau
            self.t += h


@pytest.mark.slow
def test_closed_loop_sync_close_and_track():
    """Leader + three chain followers (one-period link delay) on the toy MG, islanded at 49.92 Hz with
    the grid 180 deg ahead (the 4-DG situation of Fig. 4.8): the leader synchronises, asks to close, the
    breaker closes with a small transient, and a +4 kW MG step is shared equally (Sections 4.5.3, 4.6.2)."""
    mg = ToyMG()
    names = ["DG1", "DG2", "DG3", "DG4"]
    sec = SecondaryParams(c_f=30.0, c_v=0.0)
    ld = SyncLeader(
        "DG1",
        {},
        0.0,
        sec,
        SyncParams(t_start=1.0, setpoints=(PowerStep(5.0, None, 4000.0),)),
        T_S,
        OMEGA_B,
        S_B,
        F_B,
        M_P,
        droop_ratio_sum(mg.m_p),
    )
    fol = [SecondaryAgent(names[i], {names[i - 1]: 1.0}, 0.0, sec, T_S) for i in range(1, 4)]
    inbox, close_at, hist = {n: [] for n in names}, None, []
    for k in range(int(round(26.0 / T_S))):
        p, th, p_grid = mg.flows()
        rs = [
            NS(
                seq=k,
                t=mg.t,
                freq=mg.w_star[i] - M_P * mg.pf[i],
                v=1.0,
                p_f=mg.pf[i],
                q_f=0.0,
                w_star=mg.w_star[i],
                e_star=1.0,
                m_p=M_P,
                n_q=0.0,
                in_service=True,
            )
            for i in range(4)
        ]
        m = NS(t=mg.t, theta_diff=th, dfreq=math.nan, dv=0.0, p_pcc=-p_grid)  # slip estimated by the leader
        breaker = None
        if close_at is not None and k >= close_at:
            mg.closed, breaker, close_at = True, True, None
        o = ld.step(rs[0], [], m, breaker, NS(ok=True, text="") if breaker else None)
        if o.request is not None and o.request.kind == "close":
            close_at = k + 1
        outs = [o] + [f.step(rs[i], inbox[names[i]]) for i, f in enumerate(fol, 1)]
        inbox = {n: [] for n in names}
        for i, oi in enumerate(outs[:-1]):
            if oi.broadcast is not None:
                b = oi.broadcast
                inbox[names[i + 1]].append(Report(names[i], b.seq, b.omega, b.mp_p, b.nq_q, b.v, b.active))
        hist.append((mg.t, th, *mg.pf, o.omega_star, int(o.state)))
        mg.w_star = np.array([oi.omega_star for oi in outs])
        mg.advance(T_S)
    h = np.array(hist)
    t, th, pf, w1, state = h[:, 0], h[:, 1], h[:, 2:6], h[:, 6], h[:, 7]
    k_close = int(np.argmax(state == SyncState.GRID_CONNECTED))
    t_close = t[k_close]
    # synchronised in about the reduced model's 8.6-8.9 s (thesis lab: "ten seconds, approximately")
    assert 7.0 < t_close - 1.0 < 11.0
    assert np.all(np.abs(th[k_close - int(1.0 / T_S) : k_close]) < math.radians(2.0))
    assert abs(w1[k_close] - w1[k_close - 1]) < 1e-12  # bumpless switch to (4.12)
    dp = np.max(np.abs(pf[k_close : k_close + 100] - pf[k_close - 1]))
    assert dp < 0.02  # < 200 W per converter at the close ("negligible")
    # +4 kW for the MG: every converter +1 kW = 0.1 pu, shared equally (4.9), (4.13)
    assert np.allclose(pf[-1], pf[k_close - 1].mean() + 0.1, atol=2e-3)
    # P-tracking loop: P_1 / P*_1 = (0.1 s + 1) / (1.1 s + 1) with a stiff grid: 63 % near 1.1 s
    k5 = int(np.argmax(state == SyncState.POWER_TRACKING))
    rise = (pf[k5:, 0] - pf[k5 - 1, 0]) / 0.1
    t63 = t[k5 + int(np.argmax(rise > 0.63))] - t[k5]
    assert 0.6 < t63 < 1.6


# ---------------------------------------------------------------------------------------- the [sync] section


def write(tmp_path, body):
    from gridswarm.scenario import SCENARIO_DIR

    f = tmp_path / "case.toml"
    f.write_text(
        f'extends = "{SCENARIO_DIR / "ch4_four_dg.toml"}"\n\n[secondary]\nc_f = 30.0\nc_v = 0.0\nleader = []\n\n{body}'
    )
    return f


def test_sync_section_loads(tmp_path):
    from gridswarm.scenario import load_scenario

    sc = load_scenario(
        write(
            tmp_path,
            """[sync]
t_start = 5.0
clip_pu = 0.003
volt_tol_pu = false
pcc_delay_s = 0.0032

[sync.design]
omega_0 = 0.96
phi_m_deg = 65.6
x12_ohm = 6.2832
m_p = 2e-4
m_d = 5.33e-5
c_f = 30.0
delay_s = 0.03

[[sync.setpoint]]
after_close_s = 10.0
p_g_kw = 14.0

[[sync.setpoint]]
after_close_s = 5.0
dp_g_kw = 4.0
""",
        )
    )
    s = sc.sync
    assert s.leader == "DG1" and s.pcc_delay_s == 0.0032 and s.params.volt_tol_pu is None
    assert s.params.k_ps == pytest.approx(0.0155, rel=0.005) and s.params.k_is == pytest.approx(0.0062, rel=0.01)
    assert [st.after_close_s for st in s.params.setpoints] == [5.0, 10.0]
    assert s.params.setpoints[0].dp_g_w == 4000.0 and s.params.setpoints[1].p_g_w == 14000.0
    ld = SyncLeader.from_scenario(sc)
    assert ld.droop_sum == pytest.approx(4.0) and ld.inner.a == {} and ld.inner.g == 0.0
    assert ld.gains.k_ps * OMEGA_B * DEG == pytest.approx(s.params.k_ps)
    assert ld.gains.k_pp * OMEGA_B / S_B == pytest.approx(2e-5, rel=1e-6)  # Table 4.3 K_PP via K_PP / m_P1 = 0.1
    assert load_scenario(write(tmp_path, "")).sync is None


@pytest.mark.parametrize(
    "body, match",
    [
        ("[sync]\nleader = 'DG9'\n", "leader 'DG9' is not a converter"),
        ("[sync]\nk_pss = 0.1\n", "unknown key 'k_pss'"),
        ("[sync]\nhold_s = -1\n", "hold_s' must be >= 0"),
        ("[sync]\nk_ps = 0.01\n[sync.design]\nomega_0 = 1.0\n", "either k_ps and k_is or a"),
        (
            "[sync]\n[sync.design]\nomega_0 = 1.0\nphi_m_deg = 95\nx12_ohm = 6.2832\nm_p = 2e-4\nc_f = 30\n"
            "delay_s = 0.03\n",
            "no PI meets this design.*reachable margins",
        ),
        ("[sync]\n[sync.design]\nomega_0 = 1.0\nphi_m_deg = 60\n", "missing key 'x12_ohm'"),
        ("[sync]\n[[sync.setpoint]]\nafter_close_s = 1\np_g_kw = 1\ndp_g_kw = 1\n", "exactly one of p_g_kw"),
        ("[sync]\npcc_delay_s = 0.3\n", "pcc_stale_s .* must exceed pcc_delay_s"),
        ("[sync]\nleader = 'DG3'\n", "no spanning tree rooted at the sync leader DG3"),
        ("[sync]\nk_pp = 2e-5\n", "give both k_pp and k_ip"),
        ("[sync]\np_feedback = 'grid'\n", "p_feedback' must be one of"),
    ],
)
def test_sync_section_errors(tmp_path, body, match):
    from gridswarm.scenario import ScenarioError, load_scenario

    with pytest.raises(ScenarioError, match=match) as exc:
        load_scenario(write(tmp_path, body))
    assert str(exc.value).startswith(f"{tmp_path / 'case.toml'}:")


def test_sync_error_names_the_line(tmp_path):
    from gridswarm.scenario import ScenarioError, load_scenario

    f = write(tmp_path, "[sync]\nt_start = 1.0\nfreq_tol_hz = -0.1\n")
    line = f.read_text().splitlines().index("freq_tol_hz = -0.1") + 1
    with pytest.raises(ScenarioError, match=f"case.toml:{line}: \\[sync\\] key 'freq_tol_hz'"):
        load_scenario(f)
