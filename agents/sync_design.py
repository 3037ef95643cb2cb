"""Design and analysis of the synchronisation PI on the two-DG model (thesis Sections 4.3.3-4.4).

The model of Fig. 4.4: the leader DG1 (the only one that sees the grid) and one follower DG2,
joined by the reactance X_12 between their internal voltages, with the droop and derivative droop
(4.20)-(4.21), the linearised pair power flow (4.22) and the consensus filter with the link delay
(4.17):

    P_12 = K_12 delta_12,  K_12 = v_1 v_2 / X_12,    theta_i = phi_i - m_Di P_i,  dphi_i/dt = omega*_i - m_Pi P_i
    omega*_2 = e^{-s T_d} / (1 + s/c_f) omega*_1

(P_1 = P_12, P_2 = -P_12; the load is left out, as in Table 4.2). Fig. 4.4 is lost from the
thesis text; the plant between "Plant input" Delta omega*_1 and "Plant output" is our
reconstruction, taking the output as DG1's voltage angle theta_1 (the leader sits next to the
contactor). With K' = K_12 / (1 + K_12 (m_D1 + m_D2)) and G(s) = e^{-s T_d} / (1 + s/c_f), eliminating
the algebraic P_12 gives

    theta_1 / Delta omega*_1 = 1/s - K' (1 - G) (m_P1/s + m_D1) / (s + (m_P1 + m_P2) K')
    P_12 / Delta omega*_1    = K' (1 - G) / (s + (m_P1 + m_P2) K')

(times 180/pi when the PI takes degrees, Table 4.3's unit). The pair's power transient comes only
from the leader-follower set-point mismatch (1 - G) omega*_1, and the derivative droop divides the
synchronising gain by 1 + K_12 (m_D1 + m_D2) (3.71 for Table 4.2 with m_D = 5.33e-5 rad/W).

:func:`design_pi` is the frequency-response design (4.23)-(4.27) (Pagola, 2016) with a feasibility
check; :func:`simulate_two_dg` integrates the model in time with an exact delay line and the
leader's PI law of :mod:`gridswarm.agents.sync`; the metrics take plain arrays. Units: SI (W,
rad/s, s), angles at the PI input in ``angle_unit``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from gridswarm.agents.sync import DEG, pi_law, wrap_angle
from gridswarm.plant.linear.pade import pade

OMEGA_50 = 2.0 * math.pi * 50.0


# ----------------------------------------------------------------------------------------------
# The reduced model


@dataclass(frozen=True)
class TwoDGPlant:
    """The two-DG synchronisation model of Fig. 4.4 (SI units)."""

    k12: float  # v_1 v_2 / X_12 [W/rad]
    m_p1: float  # [rad/s/W]
    m_p2: float
    m_d1: float = 0.0  # derivative droop [rad/W]
    m_d2: float = 0.0
    c_f: float = 30.0  # consensus gain [1/s]
    t_d: float = 0.0  # link delay DG1 -> DG2 [s]
    angle_unit: str = "deg"  # unit of the plant output (the PI input)

    @classmethod
    def from_line(
        cls,
        v1_v: float,
        v2_v: float,
        x12_ohm: float,
        m_p: float,
        m_d: float = 0.0,
        c_f: float = 30.0,
        t_d: float = 0.0,
        angle_unit: str = "deg",
        m_p2: float | None = None,
        m_d2: float | None = None,
    ) -> TwoDGPlant:
        """From the two voltage moduli [V, line-to-line RMS] and the reactance between them [ohm];
        equal droops unless ``m_p2`` / ``m_d2`` are given."""
        return cls(
            v1_v * v2_v / x12_ohm,
            m_p,
            m_p if m_p2 is None else m_p2,
            m_d,
            m_d if m_d2 is None else m_d2,
            c_f,
            t_d,
            angle_unit,
        )

    @property
    def k_eff(self) -> float:
        """K' = K_12 / (1 + K_12 (m_D1 + m_D2)) [W/rad]."""
        return self.k12 / (1.0 + self.k12 * (self.m_d1 + self.m_d2))

    @property
    def scale(self) -> float:
        """Plant output per rad: 180/pi for degrees."""
        return 1.0 / DEG if self.angle_unit == "deg" else 1.0

    def consensus(self, s):
        """G(s) = e^{-s T_d} / (1 + s / c_f) (4.17)."""
        s = np.asarray(s, complex)
        return np.exp(-s * self.t_d) / (1.0 + s / self.c_f)

    def __call__(self, s):
        """Plant frequency response theta_1 / Delta omega*_1 [angle unit per rad/s] at complex s."""
        s = np.asarray(s, complex)
        k, a = self.k_eff, (self.m_p1 + self.m_p2) * self.k_eff
        return self.scale * (1.0 / s - k * (1.0 - self.consensus(s)) * (self.m_p1 / s + self.m_d1) / (s + a))

    def p12(self, s):
        """P_12 / Delta omega*_1 [W per rad/s] at complex s."""
        s = np.asarray(s, complex)
        k = self.k_eff
        return k * (1.0 - self.consensus(s)) / (s + (self.m_p1 + self.m_p2) * k)

    def state_space(self, pade_order: int = 3):
        """(A, B, C, D) with the delay as an order-``pade_order`` Padé block: input Delta omega*_1
        [rad/s]; outputs theta_1 [angle unit] and P_12 [W]; states phi_1, phi_2, omega*_2, Padé."""
        Ad, Bd, Cd, Dd = pade(self.t_d, pade_order)
        nd = Ad.shape[0]
        k = self.k_eff
        A = np.zeros((3 + nd, 3 + nd))
        B = np.zeros((3 + nd, 1))
        A[0, :2] = [-self.m_p1 * k, self.m_p1 * k]  # dphi_1 = u - m_P1 K' (phi_1 - phi_2)
        B[0, 0] = 1.0
        A[1, :3] = [self.m_p2 * k, -self.m_p2 * k, 1.0]  # dphi_2 = omega*_2 + m_P2 K' (phi_1 - phi_2)
        A[2, 2] = -self.c_f  # domega*_2 = c_f (y_delay - omega*_2)
        A[2, 3:] = self.c_f * Cd[0]
        B[2, 0] = self.c_f * Dd[0, 0]
        A[3:, 3:] = Ad
        B[3:, :] = Bd
        C = np.zeros((2, 3 + nd))
        C[0, :2] = [self.scale * (1.0 - self.m_d1 * k), self.scale * self.m_d1 * k]  # theta_1 = phi_1 - m_D1 P_12
        C[1, :2] = [k, -k]
        return A, B, C, np.zeros((2, 1))

    def transfer_function(self, pade_order: int = 3) -> tuple[np.ndarray, np.ndarray]:
        """theta_1 / Delta omega*_1 as (num, den) polynomial coefficients in s (highest power first),
        the delay by Padé; the cancelled pole-zero pairs of the state space are kept."""
        from scipy import signal  # imported here: scipy.signal is slow to import for scenario loading

        A, B, C, D = self.state_space(pade_order)
        num, den = signal.ss2tf(A, B, C[:1], D[:1])
        return np.trim_zeros(num[0], "f"), den


# ----------------------------------------------------------------------------------------------
# PI design (4.23)-(4.27)


class InfeasibleDesign(ValueError):
    """No PI gives the requested crossover frequency and phase margin on this plant."""


class PIDesign(NamedTuple):
    k_ps: float  # K = K_PS (4.24) [(rad/s) per angle unit]
    k_is: float  # K / I [(rad/s) per (angle unit s)]
    integral_time: float  # I [s]
    omega_0: float  # [rad/s]
    phi_m: float  # [rad]
    a_p: float  # |P(j omega_0)|
    phi_p: float  # ang P(j omega_0), unwrapped from low frequency [rad]
    phi_c: float  # ang C(j omega_0) (4.25) [rad]


def plant_phase(plant, omega: float, omega_low: float = 1e-4, points_per_decade: int = 400) -> float:
    """ang P(j omega) [rad], unwrapped continuously from ``omega_low`` (where an integrating plant
    sits at -pi/2), so that a delay's lag beyond -pi is not folded back."""
    if omega <= omega_low:
        return float(np.angle(plant(1j * omega)))
    n = max(8, int(points_per_decade * math.log10(omega / omega_low)))
    w = np.geomspace(omega_low, omega, n)
    return float(np.unwrap(np.angle(plant(1j * w)))[-1])


def design_pi(plant, omega_0: float, phi_m: float) -> PIDesign:
    """K_PS, K_IS of C(s) = K (1 + I s) / (I s) for crossover ``omega_0`` [rad/s] and phase margin
    ``phi_m`` [rad] (4.23)-(4.27); ``plant`` maps complex s to P(s) (a :class:`TwoDGPlant` or any
    callable, output in the PI's input unit per rad/s).

        phi_c = phi_m - pi - phi_p;  I = tan(phi_c + pi/2) / omega_0;  K = I omega_0 / sqrt(1 + (I omega_0)^2) / A_p

    Raises :class:`InfeasibleDesign` when a PI cannot give that phase (it only lags, by less than
    90 deg: phi_c must lie in (-pi/2, 0)), naming the phase margins reachable at ``omega_0``, or
    when the designed loop crosses 0 dB again elsewhere with a phase margin of no more than 0
    (the specification is then met at omega_0 but the loop is unstable)."""
    if not omega_0 > 0:
        raise InfeasibleDesign(f"omega_0 must be > 0 rad/s, got {omega_0!r}")
    if not 0 < phi_m < math.pi:
        hint = f" (in degrees? use {math.radians(phi_m):.4g} rad)" if 1 < phi_m < 180 else ""
        raise InfeasibleDesign(f"phi_m must be in (0, pi) rad, got {phi_m!r}{hint}")
    resp = complex(plant(1j * omega_0))
    a_p, phi_p = abs(resp), plant_phase(plant, omega_0)
    phi_c = phi_m - math.pi - phi_p  # (4.25)
    lo, hi = math.pi / 2 + phi_p, math.pi + phi_p  # the phase margins a PI can give at omega_0
    if not -math.pi / 2 < phi_c < 0:
        if hi <= 0:
            raise InfeasibleDesign(
                f"no PI gives a positive phase margin at omega_0 = {omega_0:g} rad/s: the plant's phase there is "
                f"{math.degrees(phi_p):.1f} deg (<= -180 deg); lower omega_0"
            )
        raise InfeasibleDesign(
            f"phase margin {math.degrees(phi_m):.1f} deg at omega_0 = {omega_0:g} rad/s needs a controller phase of "
            f"{math.degrees(phi_c):.1f} deg, but a PI gives only (-90, 0) deg: the plant's phase there is "
            f"{math.degrees(phi_p):.1f} deg, so reachable margins are ({max(math.degrees(lo), 0.0):.1f}, "
            f"{math.degrees(hi):.1f}) deg"
        )
    integral_time = math.tan(phi_c + math.pi / 2) / omega_0  # (4.26)
    x = integral_time * omega_0
    k = x / math.sqrt(1.0 + x * x) / a_p  # (4.27)
    d = PIDesign(k, k / integral_time, integral_time, omega_0, phi_m, a_p, phi_p, phi_c)
    others = [(w, pm) for w, pm in crossovers(plant, d.k_ps, d.k_is) if abs(w / omega_0 - 1) > 1e-3 and pm <= 0]
    if others:
        w, pm = others[0]
        raise InfeasibleDesign(
            f"the PI for omega_0 = {omega_0:g} rad/s, phi_m = {math.degrees(phi_m):.1f} deg (K_PS = {d.k_ps:.4g}, "
            f"K_IS = {d.k_is:.4g}) also crosses 0 dB at {w:.4g} rad/s with a phase margin of {math.degrees(pm):.1f} "
            f"deg: the closed loop would be unstable"
        )
    return d


def loop(plant, k_ps: float, k_is: float):
    """L(s) = (K_PS + K_IS / s) P(s) as a callable."""
    return lambda s: (k_ps + k_is / np.asarray(s, complex)) * plant(s)


def crossovers(
    plant, k_ps: float, k_is: float, w_min: float = 1e-3, w_max: float = 1e4, points_per_decade: int = 200
) -> list[tuple[float, float]]:
    """Every gain crossover |L(j w)| = 1 in [w_min, w_max]: (w [rad/s], phase margin [rad]); the
    plant's phase is unwrapped from ``w_min`` (as in :func:`plant_phase`), the PI's is in (-pi/2, 0]."""
    from scipy import optimize  # imported here: slow to import for scenario loading

    L = loop(plant, k_ps, k_is)
    w = np.geomspace(w_min, w_max, int(points_per_decade * math.log10(w_max / w_min)))
    resp_p = plant(1j * w)
    mag = np.log(np.abs((k_ps + k_is / (1j * w)) * resp_p))
    phase_p = np.unwrap(np.angle(resp_p))
    out = []
    for i in np.flatnonzero(np.sign(mag[:-1]) != np.sign(mag[1:])):
        lw = optimize.brentq(lambda x: math.log(abs(L(1j * math.exp(x)))), math.log(w[i]), math.log(w[i + 1]))
        wc = math.exp(lw)
        ph_p = phase_p[i] + float(np.angle(plant(1j * wc) / resp_p[i]))  # continue the unwrapped phase
        ph_c = math.atan2(-k_is / wc, k_ps)
        out.append((wc, float(math.pi + ph_p + ph_c)))
    return out


def margins(plant, k_ps: float, k_is: float) -> tuple[float, float]:
    """(crossover frequency [rad/s], phase margin [rad]) of the loop with these gains: the first
    crossover (the only one for a sensible design)."""
    cs = crossovers(plant, k_ps, k_is)
    if not cs:
        raise ValueError("the loop gain does not cross 0 dB in [1e-3, 1e4] rad/s")
    return cs[0]


def closed_loop_poles(plant: TwoDGPlant, k_ps: float, k_is: float, pade_order: int = 3) -> np.ndarray:
    """Eigenvalues [1/s] of the angle loop closed with the PI (4.10), the delay by Padé: theta_g = 0,
    Delta omega*_1 = K_PS theta_diff + x_I, dx_I/dt = K_IS theta_diff, theta_diff = -theta_1."""
    A, B, C, _ = plant.state_space(pade_order)
    c = C[:1]
    n = A.shape[0]
    Acl = np.zeros((n + 1, n + 1))
    Acl[:n, :n] = A - k_ps * B @ c
    Acl[:n, n:] = B
    Acl[n, :n] = -k_is * c[0]
    return np.linalg.eigvals(Acl)


# ----------------------------------------------------------------------------------------------
# Time domain


class TwoDGRun(NamedTuple):
    t: np.ndarray  # [s]
    theta_diff: np.ndarray  # wrapped theta_g - theta_1 [rad]
    p12: np.ndarray  # [W]
    omega1: np.ndarray  # DG1's frequency d theta_1 / dt [rad/s] (with the derivative droop)
    omega_star1: np.ndarray  # [rad/s]
    omega_star2: np.ndarray  # [rad/s]


def simulate_two_dg(
    plant: TwoDGPlant,
    k_ps: float,
    k_is: float,
    t_end: float = 30.0,
    dt: float = 1e-4,
    theta_diff0: float = math.pi,
    omega_star0: float = 2 * math.pi * 49.5,
    omega_g: float = OMEGA_50,
    clip_pu: float | None = None,
    omega_b: float = OMEGA_50,
    t_on: float = 0.0,
    record_every: int = 10,
) -> TwoDGRun:
    """The two-DG model in time (forward Euler, exact delay line of round(T_d / dt) steps): both DGs
    start at rest at ``omega_star0`` [rad/s] with P_12 = 0, the grid ``theta_diff0`` ahead and
    turning at ``omega_g``; the leader's PI (the law :func:`~gridswarm.agents.sync.pi_law`, with the
    clip (4.28) ``clip_pu`` of ``omega_b``) acts from ``t_on`` on the wrapped theta_diff. Table 4.2's
    set-up is the default (MG at 49.5 Hz, grid at 50 Hz, theta_diff(0) = pi)."""
    n = int(round(t_end / dt))
    nd = int(round(plant.t_d / dt))
    k, scale = plant.k_eff, plant.scale
    limit = None if clip_pu is None else clip_pu * omega_b
    hist = np.full(nd + 1, omega_star0)  # omega*_1 over the last T_d (ring buffer)
    phi1 = phi2 = x_i = 0.0
    w2 = omega_star0
    m = n // record_every + 1
    rec = np.empty((6, m))
    j = 0
    for i in range(n + 1):
        t = i * dt
        p12 = k * (phi1 - phi2)
        theta1 = phi1 - plant.m_d1 * p12
        th = wrap_angle(theta_diff0 + omega_g * t - theta1)
        if t >= t_on - 1e-12:
            u, dx = pi_law(x_i, th * scale, k_ps, k_is, limit)
        else:
            u, dx = 0.0, 0.0
        w1 = omega_star0 + u
        hist[i % (nd + 1)] = w1
        w1_delayed = hist[(i + 1) % (nd + 1)] if nd else w1  # the value written nd steps ago
        dphi1 = w1 - plant.m_p1 * p12
        dphi2 = w2 + plant.m_p2 * p12
        if i % record_every == 0:
            # theta_1 = phi_1 - m_D1 K' (phi_1 - phi_2): its rate is DG1's electrical frequency
            rec[:, j] = (t, th, p12, dphi1 - plant.m_d1 * k * (dphi1 - dphi2), w1, w2)
            j += 1
        phi1 += dt * dphi1
        phi2 += dt * dphi2
        w2 += dt * plant.c_f * (w1_delayed - w2)
        x_i += dt * dx
    return TwoDGRun(*rec[:, :j])


# ----------------------------------------------------------------------------------------------
# Metrics on time series


def sync_time(t, theta_diff, tol_deg: float = 2.0, t_start: float | None = None) -> float:
    """Time [s] from ``t_start`` (default t[0]) until |theta_diff| [rad, wrapped here] stays below
    ``tol_deg`` to the end of the series (Section 4.4.1: "a persistent angle difference smaller
    than two degrees"); inf if the last sample is outside. A series that ends soon after entering
    the band cannot tell "persistent": simulate well past it."""
    t = np.asarray(t, float)
    bad = np.abs(wrap_angle(np.asarray(theta_diff, float))) >= math.radians(tol_deg)
    t0 = t[0] if t_start is None else t_start
    sel = t >= t0
    if not sel.any() or bad[sel][-1]:
        return math.inf
    idx = np.flatnonzero(bad & sel)
    if idx.size == 0:
        return 0.0
    return float(t[idx[-1] + 1] - t0)


def peak_abs(x) -> float:
    """max |x| (e.g. the pair's power P_12 in Fig. 4.5c-f)."""
    return float(np.max(np.abs(np.asarray(x, float))))


def peak_deviation(t, p, t_ref: float, t_end: float | None = None) -> float:
    """max over converters and t in [t_ref, t_end] of |P_i(t) - P_i(t_ref)|: our definition of the
    "active power peak needed for synchronisation" of the detailed model (Fig. 4.6), P_i(t_ref)
    taken at the last sample at or before ``t_ref``. ``p`` is (samples,) or (samples, converters)."""
    t = np.asarray(t, float)
    p = np.asarray(p, float).reshape(len(t), -1)
    k0 = max(int(np.searchsorted(t, t_ref, "right")) - 1, 0)
    sel = (t >= t[k0]) & (t <= (np.inf if t_end is None else t_end))
    return float(np.max(np.abs(p[sel] - p[k0])))


class CloseTransient(NamedTuple):
    """Largest deviation from the pre-close value within the window after the contactor closed (over
    every converter when the series have one column per converter)."""

    dp: float
    dq: float
    df: float


def close_transient(t, t_close: float, p, q, f, window_s: float = 1.0) -> CloseTransient:
    """Close-instant transients (Fig. 4.8 "Close 1": "negligible" P, ~0.3 kVAr of Q): for each of P,
    Q, f, max |x(t) - x(t_close^-)| over t in [t_close, t_close + window_s], x(t_close^-) being the
    last sample before ``t_close``. Units as given."""
    t = np.asarray(t, float)
    k0 = int(np.searchsorted(t, t_close, "left")) - 1
    if k0 < 0:
        raise ValueError("the series must start before t_close")
    sel = (t >= t_close) & (t <= t_close + window_s)

    def dev(x):
        x = np.asarray(x, float).reshape(len(t), -1)
        return float(np.max(np.abs(x[sel] - x[k0]))) if sel.any() else 0.0

    return CloseTransient(dev(p), dev(q), dev(f))
