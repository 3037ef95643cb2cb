"""The two local tests a DG runs during the black start on its own measurements (thesis Section
6.3): the end of a transient, (6.1), before it asks its neighbours for a round or tells the DSO it
is ready; and the synchronisation of a follower to its PCC before it closes its contactor, the PIs
(6.4)-(6.5) and the closing check (6.6).

Voltages in pu of V_base, frequencies in pu of omega_base (the sync PIs work in rad/s inside),
angles in rad, times in s. Layer 1: no middleware, no process; both read nothing but the samples
they are given.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

from gridswarm.agents.sync import pi_law, wrap_angle

_T_EPS = 1e-9  # [s] tolerance on time comparisons for t = k T_s in floating point


@dataclass(frozen=True)
class SteadyParams:
    """End of transient (6.1): psi_ss = A_v (v(t) - v(t - tau))^2 + A_w (w(t) - w(t - tau))^2 < 1.

    The thesis gives no values; ours: |dv| < 0.01 pu and |dw| < 1e-3 pu (0.05 Hz) over tau = 1 s.
    It lists the parameter roles in a mismatched order; we read tau as the duration, A_w as the
    frequency gain and A_v as the voltage gain. The hold window and the peak-to-peak check are ours
    (a two-point difference is blind to an oscillation whose period divides tau)."""

    a_v: float = 1e4  # [1/pu^2]
    a_w: float = 1e6  # [1/pu^2]
    tau_s: float = 1.0  # look-back of (6.1) [s]
    hold_s: float = 1.0  # psi must stay < 1 this long [s]
    after_event_s: float = 1.0  # and this long after the last known switching event [s]
    spread: bool = True  # also bound the peak-to-peak excursion over [t - tau, t] with the same gains


@dataclass(frozen=True)
class SyncCheckParams:
    """Synchronisation of a follower before it closes its contactor, (6.4)-(6.6). The thesis gives no
    values for Chapter 6; ours make a near-pi initial angle error give a ~1 Hz excursion (the
    "above 51 Hz" peaks of Figure 6.4). Chapter 4's K_PS, K_IS belong to another loop."""

    k_p_w: float = 2.0  # K_P,sync,w [(rad/s)/rad]
    k_i_w: float = 1.0  # K_I,sync,w [(rad/s^2)/rad]
    k_p_v: float = 0.5  # K_P,sync,v [pu/pu]
    k_i_v: float = 5.0  # K_I,sync,v [1/s]
    eps_v_pu: float = 0.01  # epsilon_v [pu]
    eps_theta_rad: float = math.radians(2.0)  # epsilon_theta [rad]
    tau_sync_s: float = 0.5  # tau_sync [s]
    t_start_ramp_s: float = 1.0  # follower start-up: output voltage ramped 0 -> v_PCC over this [s]

    @property
    def slip_bound_rad_s(self) -> float:
        """The thesis's (6.7): |w_grid - w_own| < epsilon_theta / tau_sync [rad/s]."""
        return self.eps_theta_rad / self.tau_sync_s

    @property
    def mean_slip_bound_rad_s(self) -> float:
        """What (6.6) actually bounds: the mean slip over tau_sync, 2 epsilon_theta / tau_sync (the
        angle may travel from -epsilon to +epsilon) [rad/s]."""
        return 2.0 * self.eps_theta_rad / self.tau_sync_s


# ----------------------------------------------------------------------------------------------
# End of transient (6.1)


class _Extrema:
    """Running max and min of a sampled signal over a sliding time window (monotonic deques)."""

    def __init__(self):
        self.hi: deque = deque()
        self.lo: deque = deque()

    def clear(self):
        self.hi.clear()
        self.lo.clear()

    def push(self, t: float, x: float, t_from: float) -> tuple[float, float]:
        hi, lo = self.hi, self.lo
        while hi and hi[-1][1] <= x:
            hi.pop()
        hi.append((t, x))
        while lo and lo[-1][1] >= x:
            lo.pop()
        lo.append((t, x))
        while hi[0][0] < t_from - _T_EPS:
            hi.popleft()
        while lo[0][0] < t_from - _T_EPS:
            lo.popleft()
        return hi[0][1], lo[0][1]


class SteadyStateDetector:
    """Local end-of-transient test (6.1) on the agent's own voltage amplitude and frequency [pu].

    ``psi`` is (6.1) with the sample at t - tau (the newest sample not later than it); with
    ``spread`` the peak-to-peak excursions over [t - tau, t] are bounded with the same gains
    (psi_pp), and the index used is max(psi, psi_pp). Steady when that index has stayed < 1 for
    ``hold_s`` and ``after_event_s`` has passed since the last :meth:`event`. Not steady before tau
    of history exists. Works at any (also irregular) sampling."""

    def __init__(self, p: SteadyParams):
        self.p = p
        self.lag: deque = deque()
        self.v_ext = _Extrema()
        self.w_ext = _Extrema()
        self.t_event = -math.inf
        self.since: float | None = None
        self.psi = math.inf  # (6.1)
        self.psi_pp = math.inf  # peak-to-peak index
        self.steady = False

    def clear(self) -> None:
        """Forget the history (the signal was not measured, e.g. before power-up)."""
        self.lag.clear()
        self.v_ext.clear()
        self.w_ext.clear()
        self.since = None
        self.steady = False

    def event(self, t: float) -> None:
        """A switching event the agent knows of (its own contactor, its power-up): no steady state for
        ``after_event_s`` (the signals themselves decide after that)."""
        self.t_event = t
        self.steady = False

    def update(self, t: float, v: float, omega: float) -> bool:
        p = self.p
        lag = self.lag
        lag.append((t, v, omega))
        t_lag = t - p.tau_s
        while len(lag) > 1 and lag[1][0] <= t_lag + _T_EPS:
            lag.popleft()
        v_hi, v_lo = self.v_ext.push(t, v, t_lag)
        w_hi, w_lo = self.w_ext.push(t, omega, t_lag)
        if lag[0][0] <= t_lag + _T_EPS:
            _, v0, w0 = lag[0]
            self.psi = p.a_v * (v - v0) ** 2 + p.a_w * (omega - w0) ** 2
            self.psi_pp = p.a_v * (v_hi - v_lo) ** 2 + p.a_w * (w_hi - w_lo) ** 2
        else:
            self.psi = self.psi_pp = math.inf
        index = max(self.psi, self.psi_pp) if p.spread else self.psi
        if index < 1.0:
            if self.since is None:
                self.since = t
        else:
            self.since = None
        self.steady = (
            self.since is not None
            and t - self.since >= p.hold_s - _T_EPS
            and t - self.t_event >= p.after_event_s - _T_EPS
        )
        return self.steady


# ----------------------------------------------------------------------------------------------
# Synchronisation (6.4)-(6.6)


class SyncStatus(NamedTuple):
    d_omega: float  # PI term of (6.4) [pu of omega_base], added to the droop frequency
    d_v: float  # PI term of (6.5) [pu], added to the droop voltage
    theta_err: float  # theta_grid - theta_own wrapped to (-pi, pi] [rad]
    v_err: float  # v_grid - v_own [pu]
    ok: bool  # both inequalities of (6.6) hold now
    held_s: float  # since t_0 [s]
    ready: bool  # (6.6) has held for tau_sync: close the contactor


class SyncController:
    """The synchronisation PIs of (6.4)-(6.5) and the closing check (6.6) of one follower.

    Both voltages are local measurements at the two terminals of the DG's own contactor (the PCC or
    grid side and the converter side), so nothing is communicated (unlike Chapter 4). The v-PI
    integrator starts at v_grid - v_ref, so that the hand-over from the start-up ramp (which ends at
    v_grid) is bumpless; at closing, :meth:`transfer` gives the integrator outputs to add into the
    secondary states (our reconstruction of a bumpless transfer), after which the PIs stop. If
    either inequality of (6.6) breaks, the timer restarts (t_0 := the next instant both hold)."""

    def __init__(self, p: SyncCheckParams, omega_base: float):
        self.p = p
        self.omega_base = float(omega_base)
        self.x_w = 0.0  # [rad/s]
        self.x_v = 0.0  # [pu]
        self.t0: float | None = None
        self.restarts = 0
        self.active = False

    def start(self, v_grid: float, v_ref: float) -> None:
        self.x_w, self.x_v = 0.0, v_grid - v_ref
        self.t0, self.restarts, self.active = None, 0, True

    def update(
        self, t: float, dt: float, v_grid: float, theta_grid: float, v_own: float, theta_own: float
    ) -> SyncStatus:
        p = self.p
        e_th = wrap_angle(theta_grid - theta_own)
        e_v = v_grid - v_own
        u_w, dx_w = pi_law(self.x_w, e_th, p.k_p_w, p.k_i_w)
        u_v, dx_v = pi_law(self.x_v, e_v, p.k_p_v, p.k_i_v)
        self.x_w += dt * dx_w
        self.x_v += dt * dx_v
        ok = abs(e_v) < p.eps_v_pu and abs(e_th) < p.eps_theta_rad
        if ok:
            if self.t0 is None:
                self.t0 = t
            held = t - self.t0
        else:
            if self.t0 is not None:
                self.restarts += 1
            self.t0, held = None, 0.0
        return SyncStatus(u_w / self.omega_base, u_v, e_th, e_v, ok, held, ok and held >= p.tau_sync_s - _T_EPS)

    def transfer(self) -> tuple[float, float]:
        """(d omega*, d E*) [pu] to add into the secondary states at closing; stops the PIs."""
        out = (self.x_w / self.omega_base, self.x_v)
        self.x_w = self.x_v = 0.0
        self.t0, self.active = None, False
        return out
