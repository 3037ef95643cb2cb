"""Re-synchronisation of an islanded microgrid with the main grid (thesis Chapter 4, Sections 4.2-4.5).

The leader (DG1 in the thesis, the converter electrically nearest the grid contactor) is the only
agent that receives the PCC measurement: the wrapped angle across the open contactor

    theta_diff = theta_g - theta_mg = ang(v_g conj(v_mg))  in (-pi, pi]                      (4.11)

(positive: the grid leads). Followers keep the consensus (4.5), which is the secondary law of
Chapter 2 without pinning, so they are plain :class:`~gridswarm.agents.secondary.SecondaryAgent`
objects (``g = 0``): nothing of theirs is written here. The leader's frequency set point is

    islanded, secondary:  omega*_1 = omega*_1,0 (4-DG case) or pinned to omega_ref (IEEE 69-bus case)
    synchronising:        omega*_1 = omega*_1,0 + (K_PS + K_IS/s) theta_diff,  optionally clipped (4.10), (4.28)
    grid-connected:       omega*_1 = omega*_1,0 + (K_PP + K_IP/s) (P*_1 - P_1)                   (4.12)
    P*_1 from the MG set point:  P*_1 = P*_g / sum_i (m_P1 / m_Pi)                               (4.14)

and :class:`SyncLeader` runs the procedure around them (Sections 4.5.3, 4.6.2 and 4.7 give the stages;
the six modes S0-S5 are our reconstruction of them): islanded primary,
islanded secondary, synchronising, closing (a close request to the operator/DSO once the closing
conditions have held for a hold time), grid-connected (bumpless switch to (4.12)) and power
tracking. The derivative droop m_D of (4.1)-(4.3) belongs to the converter (the plant's GFr model).

Units. The agent side is pu on the case bases like the rest of the swarm: omega*, P, |v| in pu,
angles in rad, time in s. Parameters (:class:`SyncParams`) are in the thesis's units: the sync PI
of Table 4.3 (K_PS = 0.0155, K_IS = 0.0062) takes theta_diff in degrees and gives rad/s (our
reconstruction: only that reading gives a crossover near 1 rad/s and a phase margin near 66 deg,
inside the design ranges of Fig. 4.5, and the ~10 s synchronisation of Fig. 4.13; read in rad
the same gains cross over at 0.08 rad/s with 11 deg of margin). :func:`sync_gains` converts them
to pu once. The power PI is given relative to the leader's droop, K_PP / m_P1 = 0.1 and
K_IP / m_P1 = 1 1/s (Table 4.3: 2e-5 / 2e-4 and 2e-4 / 2e-4); the ratio is the same in SI and pu,
so the same gains fit any system size (the IEEE 69-bus case of Section 4.7 has m_P = 1e-7 rad/s/W).

Inputs are read structurally: the leader's own reading has the fields of
:class:`~gridswarm.agents.secondary.Reading`, the PCC measurement those of :class:`PccReading`, the
DSO's answer to a close request those of :class:`CloseReply`. Outputs are NamedTuples.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple, Protocol

import numpy as np

from gridswarm.agents.secondary import Broadcast, Reading, Report, SecondaryAgent, SecondaryParams

_T_EPS = 1e-9  # [s] tolerance on time comparisons for t = k T_s in floating point
DEG = math.pi / 180.0


# ----------------------------------------------------------------------------------------------
# Measurement law at the contactor


def wrap_angle(x):
    """Principal value in (-pi, pi] [rad] (element-wise on arrays)."""
    if isinstance(x, np.ndarray):
        return x - 2.0 * np.pi * np.ceil((x - np.pi) / (2.0 * np.pi))
    return x - 2.0 * math.pi * math.ceil((x - math.pi) / (2.0 * math.pi))


def angle_difference(v_g, v_mg):
    """theta_diff = ang(v_g conj(v_mg)) in (-pi, pi] [rad] (4.11): grid-side minus MG-side angle of
    the voltage space vectors at the contactor, in any common frame (dq, alpha-beta)."""
    z = np.asarray(v_g) * np.conj(np.asarray(v_mg))
    return wrap_angle(np.angle(z)) if z.ndim else wrap_angle(float(np.angle(z)))


# ----------------------------------------------------------------------------------------------
# Parameters


class PowerStep(NamedTuple):
    """A change of the MG active-power set point P*_g, ``after_close_s`` after the contactor closed:
    absolute ``p_g_w`` [W] or relative ``dp_g_w`` [W] (exactly one is not None). P*_g is the total
    MG generation of (4.13) (with ``p_feedback = "leader"``) or the power exported at the PCC (with
    ``"pcc"``)."""

    after_close_s: float
    p_g_w: float | None = None
    dp_g_w: float | None = None


@dataclass(frozen=True)
class SyncParams:
    """Parameters of the leader's re-synchronisation procedure (Table 4.3 defaults where it gives
    them; the closing thresholds are our choice, see docs/resync.md)."""

    t_start: float | None = None  # [s] sync controller switched on ("synchro"); None: on command
    # Synchronisation PI (4.10), in the thesis's units (see the module docstring)
    k_ps: float = 0.0155  # (rad/s) per angle unit
    k_is: float = 0.0062  # (rad/s) per (angle unit * s)
    angle_unit: str = "deg"  # unit of theta_diff at the PI input: "deg" (Table 4.3) or "rad"
    clip_pu: float | None = None  # (4.28): |Delta omega*_1| <= clip_pu [pu of omega_b]; thesis 0.003
    # Closing conditions (S2 -> S3)
    phase_tol_deg: float = 2.0  # |theta_diff| < this (the thesis's 2 deg synchronisation criterion)
    freq_tol_hz: float = 0.02  # |f_g - f_mg| < this
    volt_tol_pu: float | None = 0.05  # ||v_g| - |v_mg|| < this; None: not checked
    hold_s: float = 1.0  # the three must hold continuously this long (in PCC measurement time)
    close_timeout_s: float = 2.0  # no answer / no closed breaker this long after a request: retry
    pcc_stale_s: float = 0.25  # a PCC measurement older than this (at the leader's t) blocks closing
    slip_filter_s: float = 0.05  # time constant of the slip estimate when the PCC sends no f_g - f_mg
    # Grid-connected power PI (4.12)
    k_pp_per_mp: float = 0.1  # K_PP / m_P1 [1] (Table 4.3: 2e-5 / 2e-4)
    k_ip_per_mp: float = 1.0  # K_IP / m_P1 [1/s] (Table 4.3: 2e-4 / 2e-4)
    k_pp: float | None = None  # or explicit K_PP [(rad/s)/W], overriding the ratio
    k_ip: float | None = None  # K_IP [(rad/s)/(W s)]
    p_feedback: str = "leader"  # "leader": P_1 in (4.12); "pcc": measured PCC export (Section 4.2.5)
    setpoints: tuple[PowerStep, ...] = ()
    # Optional voltage-amplitude PI on E*_1 during synchronisation (Section 4.2.4; the thesis gives no gains)
    k_pv: float = 0.0  # [pu/pu]
    k_iv: float = 0.0  # [pu/(pu s)]
    breaker: str = "grid"  # name of the grid contactor the close request is for

    def __post_init__(self):
        if self.angle_unit not in ("deg", "rad"):
            raise ValueError(f"angle_unit must be 'deg' or 'rad', got {self.angle_unit!r}")
        if self.p_feedback not in ("leader", "pcc"):
            raise ValueError(f"p_feedback must be 'leader' or 'pcc', got {self.p_feedback!r}")


class SyncGains(NamedTuple):
    """The leader's PI gains in pu: sync PI per rad of theta_diff, power PI per pu of P, voltage PI."""

    k_ps: float  # [pu omega / rad]
    k_is: float  # [pu omega / (rad s)]
    clip: float | None  # [pu omega]
    k_pp: float  # [pu omega / pu P]
    k_ip: float  # [pu omega / (pu P s)]
    k_pv: float  # [pu E / pu v]
    k_iv: float  # [pu E / (pu v s)]


def sync_gains(p: SyncParams, omega_b: float, s_base: float, m_p1: float) -> SyncGains:
    """:class:`SyncParams` -> pu gains. ``omega_b`` [rad/s], ``s_base`` [VA], ``m_p1`` the leader's
    droop in pu (the power PI's ratio form scales with it; the ratio is unit-free)."""
    per_rad = 1.0 / DEG if p.angle_unit == "deg" else 1.0
    k_pp = p.k_pp * s_base / omega_b if p.k_pp is not None else p.k_pp_per_mp * m_p1
    k_ip = p.k_ip * s_base / omega_b if p.k_ip is not None else p.k_ip_per_mp * m_p1
    return SyncGains(p.k_ps * per_rad / omega_b, p.k_is * per_rad / omega_b, p.clip_pu, k_pp, k_ip, p.k_pv, p.k_iv)


# ----------------------------------------------------------------------------------------------
# Laws (pure)


def pi_law(x_i, e, k_p: float, k_i: float, limit: float | None = None):
    """A PI with optional symmetric clamp and clamping anti-windup: (u, dx_i/dt).

    u = clip(k_p e + x_i, -limit, limit); dx_i/dt = k_i e, except 0 while u is clamped and e would
    drive it further out (the thesis describes no anti-windup for (4.28); clamping is our choice).
    Unit-agnostic; without ``limit`` it is affine in (x_i, e), so a linear model reads its
    coefficients off it. Works element-wise on NumPy arrays."""
    u = k_p * e + x_i
    dx = k_i * e
    if limit is None:
        return u, dx
    if isinstance(u, np.ndarray):
        sat = np.abs(u) > limit
        dx = np.where(sat & (np.sign(e) == np.sign(u)), 0.0, dx)
        return np.clip(u, -limit, limit), dx
    if abs(u) > limit:
        if e * u > 0:
            dx = 0.0 * dx
        u = math.copysign(limit, u)
    return u, dx


def sync_pi(x_i, theta_diff, g: SyncGains):
    """(Delta omega*_1 [pu], dx_i/dt [pu/s]) of (4.10) with the clip (4.28); ``theta_diff`` [rad]."""
    return pi_law(x_i, theta_diff, g.k_ps, g.k_is, g.clip)


def power_pi(x_i, p_set, p, g: SyncGains):
    """(Delta omega*_1 [pu], dx_i/dt [pu/s]) of (4.12); P*_1 and P_1 [pu]."""
    return pi_law(x_i, p_set - p, g.k_pp, g.k_ip)


def leader_power_setpoint(p_g, droop_sum: float):
    """P*_1 = P*_g / sum_i (m_P1 / m_Pi) (4.14) [same unit as P*_g]."""
    return p_g / droop_sum


def droop_ratio_sum(m_p, leader: int = 0) -> float:
    """sum_i m_P,leader / m_Pi over every converter (the divisor of (4.14); 4 for four equal droops)."""
    m = np.asarray(m_p, float)
    return float(np.sum(m[leader] / m))


def closing_conditions(theta_diff: float, dfreq_hz: float, dv_pu: float, p: SyncParams) -> tuple[bool, str]:
    """(all hold, why): |theta_diff| < phase tolerance, |f_g - f_mg| < freq_tol_hz and, unless
    ``volt_tol_pu`` is None, ||v_g| - |v_mg|| < volt_tol_pu. A NaN (not measured) fails its check."""
    checks = [
        (abs(theta_diff) / DEG, p.phase_tol_deg, "|theta_diff|", "deg"),
        (abs(dfreq_hz), p.freq_tol_hz, "|f_g - f_mg|", "Hz"),
    ]
    if p.volt_tol_pu is not None:
        checks.append((abs(dv_pu), p.volt_tol_pu, "||v_g| - |v_mg||", "pu"))
    parts, ok = [], True
    for val, tol, name, unit in checks:
        good = bool(val < tol)  # False for NaN
        ok &= good
        parts.append(f"{name} = {val:.3g} {unit} {'<' if good else 'not <'} {tol:g} {unit}")
    return ok, ", ".join(parts)


# ----------------------------------------------------------------------------------------------
# Inputs and outputs


class PccReading(Protocol):
    """What the PCC measurement unit sends the leader (Section 4.2.1), as received (possibly late)."""

    t: float  # measurement time [s]
    theta_diff: float  # theta_g - theta_mg wrapped to (-pi, pi] [rad] (4.11)
    dfreq: float  # f_g - f_mg [pu of f_b]; NaN: not measured (the leader estimates it from theta_diff)
    dv: float  # |v_g| - |v_mg| [pu]; NaN: not measured
    p_pcc: float  # active power exported by the MG at the PCC [pu]; NaN: not measured


class CloseReply(Protocol):
    """The operator's / DSO's answer to a close request (the fields of the wire's ``Reply``)."""

    ok: bool
    text: str


class SyncState(IntEnum):
    """The leader's modes (Sections 4.2.4, 4.2.5, 4.7)."""

    ISLANDED_PRIMARY = 0  # S0: droop only, secondary not yet on
    ISLANDED_SECONDARY = 1  # S1: consensus; the leader held at omega*_1,0 or pinned
    SYNCHRONISING = 2  # S2: sync PI (4.10) on theta_diff
    CLOSING = 3  # S3: close requested, (4.10) kept until the breaker reports closed
    GRID_CONNECTED = 4  # S4: power PI (4.12) holding P*_1 = P_1(t_close)
    POWER_TRACKING = 5  # S5: power PI with P*_1 from P*_g (4.14)


class Request(NamedTuple):
    """A request from the leader to the operator / DSO, with the reason."""

    kind: str  # "close" (close ``target``) or "cancel_close" (conditions lost before it closed)
    target: str  # the contactor
    t: float  # [s]
    reason: str
    theta_diff: float  # [rad] at the decision
    dfreq_hz: float  # f_g - f_mg [Hz]
    dv: float  # [pu]
    held_s: float  # how long the conditions had held [s]


class ClosingStatus(NamedTuple):
    ok: bool  # the conditions hold in this measurement
    held_s: float  # for how long they have held continuously (measurement time) [s]
    ready: bool  # ok and held_s >= hold_s
    reason: str


class LeaderOutput(NamedTuple):
    """One period's result: set points for [t_k, t_{k+1}) [pu], the consensus message (as a
    follower would send it), the mode, and a request to the operator / DSO if any."""

    omega_star: float
    e_star: float
    broadcast: Broadcast | None
    state: SyncState
    delta_omega: float  # the PI contribution omega*_1 - omega*_1,0 [pu] (0 in S0, S1)
    request: Request | None = None
    note: str | None = None  # a mode change or refusal worth logging


# ----------------------------------------------------------------------------------------------
# Stateful parts


class SlipEstimator:
    """f_g - f_mg [Hz] from successive theta_diff samples (for a PCC unit that sends no frequency
    difference): the wrapped increment over the time step, low-pass filtered with ``tau_s``."""

    def __init__(self, tau_s: float):
        self.tau = float(tau_s)
        self.last: tuple[float, float] | None = None
        self.value = math.nan

    def update(self, t: float, theta_diff: float) -> float:
        if self.last is not None and t > self.last[0] + _T_EPS:
            dt = t - self.last[0]
            raw = wrap_angle(theta_diff - self.last[1]) / (2 * math.pi * dt)
            a = dt / (self.tau + dt) if self.tau > 0 else 1.0
            self.value = raw if math.isnan(self.value) else self.value + a * (raw - self.value)
        if self.last is None or t > self.last[0] + _T_EPS:
            self.last = (t, theta_diff)
        return self.value


class ClosingCheck:
    """The closing-condition evaluator: :func:`closing_conditions` plus the hold time. The hold runs
    on the measurements' own time stamps, so a repeated (held) measurement does not lengthen it and
    a delayed one is judged at the time it describes."""

    def __init__(self, p: SyncParams):
        self.p = p
        self.since: float | None = None  # first time of the current run of good measurements

    def reset(self) -> None:
        self.since = None

    def update(self, t_meas: float, theta_diff: float, dfreq_hz: float, dv_pu: float) -> ClosingStatus:
        ok, why = closing_conditions(theta_diff, dfreq_hz, dv_pu, self.p)
        if not ok:
            self.since = None
            return ClosingStatus(False, 0.0, False, why)
        if self.since is None or t_meas < self.since:
            self.since = t_meas
        held = t_meas - self.since
        return ClosingStatus(True, held, held >= self.p.hold_s - _T_EPS, why)


class SyncLeader:
    """The leader agent of Chapter 4, one ``step`` per control period T_s.

    It wraps the leader's own :class:`SecondaryAgent` (its in-neighbours and pinning from the
    scenario's graph): in S0 and S1 that agent alone sets omega*_1 (constant without pinning, the
    4-DG case; pinned to omega_ref in the IEEE 69-bus case), and in every mode it keeps E*_1 (the
    v-Q consensus, where configured), the receive buffer and the consensus broadcast
    (omega_1, m_P1 P_1, ...) that the followers' (4.5) needs. From S2 on this class sets omega*_1 and
    writes it into the wrapped agent's state, so that a return to S1 (the grid breaker opening) is
    bumpless.

    Transitions (the sync command is ``params.t_start`` or :meth:`command` ("sync")):
      S0 -> S1  the secondary switches on (``SecondaryParams.t_on``);
      S1 -> S2  sync commanded: omega*_1,0 := omega*_1, sync PI integrator reset;
      S2 -> S3  the closing conditions have held for ``hold_s`` on fresh PCC measurements: ``Request("close")``;
      S3 -> S2  the request is refused, or unanswered for ``close_timeout_s``, or the conditions are
                lost before the breaker reports closed (``Request("cancel_close")``);
      S2/S3 -> S4  the breaker reports closed: bumpless switch to (4.12), P*_1 := P_1 (or P*_g := P_pcc),
                the power-PI integrator := the last Delta omega*_1, so omega*_1 is continuous;
      S1 -> S4  the breaker reports closed without a synchronisation (a case that starts grid-connected);
      S4 -> S5  the first P*_g (``params.setpoints`` after the close, or :meth:`set_p_g`);
      S4/S5 -> S1  the breaker reports open: islanded again, omega*_1 held where it is; a new
                synchronisation needs a new "sync" command.
    """

    def __init__(
        self,
        name: str,
        in_neighbours: dict,
        g: float,
        secondary: SecondaryParams,
        params: SyncParams,
        period_s: float,
        omega_b: float,
        s_base: float,
        f_base_hz: float,
        m_p1: float,
        droop_sum: float,
    ):
        self.name = name
        self.params = params
        self.period_s = float(period_s)
        self.inner = SecondaryAgent(name, in_neighbours, g, secondary, period_s)
        self.gains = sync_gains(params, omega_b, s_base, m_p1)
        self.s_base, self.f_base = float(s_base), float(f_base_hz)
        self.droop_sum = float(droop_sum)
        self.check = ClosingCheck(params)
        self.slip = SlipEstimator(params.slip_filter_s)
        self.state = SyncState.ISLANDED_PRIMARY
        self.sync_on = False  # synchronisation commanded and not yet begun
        self.started = False  # ``t_start`` has passed (it commands the synchronisation once)
        self.pcc: PccReading | None = None  # newest PCC measurement received
        self.breaker_closed = False  # as last reported
        self.w0 = math.nan  # omega*_1,0 [pu]
        self.e0 = math.nan  # E*_1,0 [pu] (voltage PI)
        self.x_i = 0.0  # integrator of the PI in force [pu]
        self.x_v = 0.0  # voltage-PI integrator [pu]
        self.delta = 0.0  # last Delta omega*_1 [pu]
        self.p_set = math.nan  # P*_1 [pu] (or P*_g at the PCC with p_feedback "pcc")
        self.t_closed: float | None = None
        self.t_request: float | None = None
        self.pending_steps = list(params.setpoints)
        self.log: list[tuple[float, str]] = []  # (t, note): every note also returned once in the output

    @classmethod
    def from_scenario(cls, sc) -> SyncLeader:
        """The leader of ``sc.sync`` (a loaded :class:`~gridswarm.scenario.Scenario` with a [sync]
        section), with its graph and secondary parameters from ``sc.swarm``."""
        sync, sw, system = sc.sync, sc.needs_swarm(), sc.needs_system()
        k = list(system.gfr.names).index(sync.leader)
        return cls(
            sync.leader,
            sw.graph.in_neighbours(sync.leader),
            sw.graph.pinning.get(sync.leader, 0.0),
            sw.secondary,
            sync.params,
            sw.plant.period_s,
            system.bases.omega_b,
            system.bases.s_va,
            system.bases.f_hz,
            float(system.gfr.m_p[k]),
            droop_ratio_sum(system.gfr.m_p, k),
        )

    # ---------------------------------------------------------------- the SecondaryAgent interface
    # (in-neighbours, their liveness, counters), so that the agent role drives either law alike
    @property
    def a(self) -> dict:
        return self.inner.a

    @property
    def dropped(self) -> set:
        return self.inner.dropped

    def drop_neighbour(self, name: str) -> None:
        self.inner.drop_neighbour(name)

    def restore_neighbour(self, name: str) -> None:
        self.inner.restore_neighbour(name)

    @property
    def sent(self) -> int:
        return self.inner.sent

    @property
    def received(self) -> int:
        return self.inner.received

    @property
    def ignored(self) -> int:
        return self.inner.ignored

    # ---------------------------------------------------------------- commands
    def command(self, op: str) -> bool:
        """Operator command: "sync" switches the synchronisation controller on at the next step (at
        once in S1, or as soon as the secondary is on in S0). Ignored (False) while synchronising or
        grid-connected, so that it cannot start a synchronisation after a later opening."""
        if op != "sync":
            raise ValueError(f"unknown command {op!r} (known: 'sync')")
        if self.state > SyncState.ISLANDED_SECONDARY:
            return False
        self.sync_on = True
        return True

    def set_p_g(self, p_g: float, relative: bool = False) -> None:
        """A new MG set point P*_g [pu] (or a change of it, ``relative``): applied at the next step
        once grid-connected (kept until then)."""
        self.pending_steps.append(
            PowerStep(-math.inf, None if relative else p_g * self.s_base, p_g * self.s_base if relative else None)
        )

    # ---------------------------------------------------------------- helpers
    def _note(self, t: float, text: str, notes: list) -> None:
        self.log.append((t, text))
        notes.append(text)

    def _enter(self, state: SyncState, t: float, notes: list, why: str = "") -> None:
        self._note(t, f"{self.state.name} -> {state.name}" + (f": {why}" if why else ""), notes)
        self.state = state

    def _pcc_fresh(self, t: float) -> bool:
        return self.pcc is not None and t - self.pcc.t <= self.params.pcc_stale_s + _T_EPS

    def _dfreq_hz(self) -> float:
        df = self.pcc.dfreq
        return df * self.f_base if not math.isnan(df) else self.slip.value

    def _switch_to_power(self, r: Reading, t: float, notes: list) -> None:
        """Bumpless transfer to (4.12): zero error at the switch, integrator = the last Delta."""
        if self.params.p_feedback == "pcc":
            self.p_set = self.pcc.p_pcc if self.pcc is not None else math.nan
            if math.isnan(self.p_set):
                self._note(t, "no PCC power measured: the power PI holds until an absolute P*_g", notes)
        else:
            self.p_set = r.p_f
        if math.isnan(self.w0):  # grid-connected without a synchronisation: start from the set point in force
            self.w0, self.delta = self._w_now(r), 0.0
        self.x_i = self.delta
        self.t_closed = t
        self._enter(
            SyncState.GRID_CONNECTED,
            t,
            notes,
            f"breaker closed; power PI (4.12) from P* = {self.p_set:.4g} pu, Delta omega*_1 = {self.delta:.3g} pu",
        )

    def _w_now(self, r: Reading) -> float:
        return self.inner.w_star if self.inner.w_star is not None else r.w_star

    def _apply_power_steps(self, t: float, notes: list) -> None:
        if self.t_closed is None:
            return
        due = [s for s in self.pending_steps if t >= self.t_closed + s.after_close_s - _T_EPS]
        for s in due:
            self.pending_steps.remove(s)
            pcc = self.params.p_feedback == "pcc"
            # P*_1 in pu of the leader (4.14), or P*_g at the PCC
            conv = 1.0 if pcc else 1.0 / self.droop_sum
            if s.p_g_w is not None:
                self.p_set = s.p_g_w / self.s_base * conv
            else:
                self.p_set += s.dp_g_w / self.s_base * conv
            if self.state == SyncState.GRID_CONNECTED:
                self._enter(SyncState.POWER_TRACKING, t, notes)
            self._note(t, f"P*_g step: {'P*_g' if pcc else 'P*_1'} = {self.p_set:.4g} pu", notes)

    # ---------------------------------------------------------------- the period
    def step(  # noqa: C901
        self,
        r: Reading,
        reports: Iterable[Report] = (),
        pcc: PccReading | None = None,
        breaker_closed: bool | None = None,
        reply: CloseReply | None = None,
    ) -> LeaderOutput:
        """One control period at t = r.t.

        ``r``: the leader's own reading (the fields of ``Reading``); ``reports``: its in-neighbours'
        consensus reports delivered this period; ``pcc``: the newest PCC measurement delivered this
        period (None: none arrived; the last one is held); ``breaker_closed``: the grid contactor's
        state if reported this period (None: no news); ``reply``: the answer to a close request."""
        t = r.t
        notes: list[str] = []
        request = None
        w_before = self._w_now(r)
        out = self.inner.step(r, reports)  # S0/S1 law, E*_1, receive buffer, broadcast
        if not r.in_service:
            return LeaderOutput(out.omega_star, out.e_star, out.broadcast, self.state, 0.0)
        if pcc is not None and (self.pcc is None or pcc.t >= self.pcc.t):
            self.pcc = pcc
            if math.isnan(pcc.dfreq):
                self.slip.update(pcc.t, pcc.theta_diff)
        if breaker_closed is not None:
            self.breaker_closed = bool(breaker_closed)
        if self.params.t_start is not None and not self.started and t >= self.params.t_start - _T_EPS:
            self.started = True
            self.sync_on = self.state <= SyncState.ISLANDED_SECONDARY  # like a command at t_start
        st = SyncState
        p = self.params

        # ---- transitions
        if self.state == st.ISLANDED_PRIMARY and self.inner.active:
            self._enter(st.ISLANDED_SECONDARY, t, notes, "secondary control on")
        if self.state == st.ISLANDED_SECONDARY:
            if self.breaker_closed:
                self._switch_to_power(r, t, notes)
            elif self.sync_on:
                self.w0, self.x_i, self.delta = w_before, 0.0, 0.0
                self.e0, self.x_v = (self.inner.e_star if self.inner.e_star is not None else r.e_star), 0.0
                self.check.reset()
                self.sync_on = False
                self._enter(st.SYNCHRONISING, t, notes, f"sync PI (4.10) on, omega*_1,0 = {self.w0:.6g} pu")
        if self.state in (st.SYNCHRONISING, st.CLOSING) and self.breaker_closed:
            self._switch_to_power(r, t, notes)
        elif self.state in (st.SYNCHRONISING, st.CLOSING):
            fresh = self._pcc_fresh(t)
            if fresh:
                status = self.check.update(self.pcc.t, self.pcc.theta_diff, self._dfreq_hz(), self.pcc.dv)
            else:
                self.check.reset()
                status = ClosingStatus(False, 0.0, False, "no fresh PCC measurement")
            if self.state == st.SYNCHRONISING and status.ready:
                request = Request(
                    "close",
                    p.breaker,
                    t,
                    f"{status.reason}, held {status.held_s:.3g} s >= {p.hold_s:g} s",
                    self.pcc.theta_diff,
                    self._dfreq_hz(),
                    self.pcc.dv,
                    status.held_s,
                )
                self.t_request = t
                self._enter(st.CLOSING, t, notes, "closing conditions held")
            elif self.state == st.CLOSING:
                back = None
                if reply is not None and not reply.ok:
                    back = f"close refused: {reply.text}"
                elif not status.ok:
                    back = f"closing conditions lost ({status.reason})"
                    request = Request(
                        "cancel_close",
                        p.breaker,
                        t,
                        status.reason,
                        self.pcc.theta_diff if self.pcc is not None else math.nan,
                        self._dfreq_hz() if self.pcc is not None else math.nan,
                        self.pcc.dv if self.pcc is not None else math.nan,
                        0.0,
                    )
                elif t - self.t_request >= p.close_timeout_s - _T_EPS:
                    back = f"no closed breaker {p.close_timeout_s:g} s after the request"
                if back is not None:
                    self.check.reset()
                    self._enter(st.SYNCHRONISING, t, notes, back)
        elif self.state in (st.GRID_CONNECTED, st.POWER_TRACKING) and not self.breaker_closed:
            self._enter(st.ISLANDED_SECONDARY, t, notes, f"breaker open: omega*_1 held at {w_before:.6g} pu")
            self.w0, self.delta = math.nan, 0.0
            self.inner.w_star = w_before
            return LeaderOutput(w_before, out.e_star, out.broadcast, self.state, 0.0, request, "; ".join(notes) or None)
        if self.state in (st.GRID_CONNECTED, st.POWER_TRACKING):
            self._apply_power_steps(t, notes)

        # ---- set points
        if self.state <= st.ISLANDED_SECONDARY:
            return LeaderOutput(
                out.omega_star, out.e_star, out.broadcast, self.state, 0.0, request, "; ".join(notes) or None
            )
        g, e_star = self.gains, out.e_star
        if self.state in (st.SYNCHRONISING, st.CLOSING):
            # A stale PCC measurement (link lost) freezes the PI instead of integrating an old angle.
            if self._pcc_fresh(t):
                theta = self.pcc.theta_diff
                _, dx = sync_pi(self.x_i, theta, g)
                self.x_i += self.period_s * dx
                self.delta, _ = sync_pi(self.x_i, theta, g)
                dv = self.pcc.dv
                if (g.k_pv or g.k_iv) and not math.isnan(dv):
                    _, dxv = pi_law(self.x_v, dv, g.k_pv, g.k_iv)
                    self.x_v += self.period_s * dxv
                    e_star = self.e0 + pi_law(self.x_v, dv, g.k_pv, g.k_iv)[0]
                    self.inner.e_star = e_star
            elif g.k_pv or g.k_iv:
                e_star = self.inner.e_star = self.e0 + pi_law(self.x_v, 0.0, g.k_pv, g.k_iv)[0]
        else:
            if self.params.p_feedback == "pcc":
                # the PCC export responds to omega*_1 with sum(m_P1/m_Pi) times the leader's gain: scale
                # the error back so that (4.12) keeps its loop gain on P_1 (our reconstruction)
                meas = self.pcc.p_pcc if self._pcc_fresh(t) else math.nan
                err = (self.p_set - meas) / self.droop_sum
            else:
                err = self.p_set - r.p_f
            if not math.isnan(err):  # no PCC power: hold
                _, dx = pi_law(self.x_i, err, g.k_pp, g.k_ip)
                self.x_i += self.period_s * dx
                self.delta, _ = pi_law(self.x_i, err, g.k_pp, g.k_ip)
        w = self.w0 + self.delta
        self.inner.w_star = w  # the wrapped agent's state follows (bumpless return to S1)
        return LeaderOutput(w, e_star, out.broadcast, self.state, self.delta, request, "; ".join(notes) or None)


# ----------------------------------------------------------------------------------------------
# For the linearised closed-loop model


def sync_pi_state_space(g: SyncGains):
    """(A, B, C, D) of the unclipped sync PI (4.10): input theta_diff [rad], output Delta omega*_1
    [pu], one state (the integrator). Read off :func:`sync_pi`, not re-derived."""
    u0, d0 = sync_pi(0.0, 0.0, g._replace(clip=None))
    ux, dx = sync_pi(1.0, 0.0, g._replace(clip=None))
    ue, de = sync_pi(0.0, 1.0, g._replace(clip=None))
    return (np.array([[dx - d0]]), np.array([[de - d0]]), np.array([[ux - u0]]), np.array([[ue - u0]]))


def power_pi_state_space(g: SyncGains):
    """(A, B, C, D) of the power PI (4.12): input P*_1 - P_1 [pu], output Delta omega*_1 [pu]."""
    u0, d0 = power_pi(0.0, 0.0, 0.0, g)
    ux, dx = power_pi(1.0, 0.0, 0.0, g)
    ue, de = power_pi(0.0, 1.0, 0.0, g)
    return (np.array([[dx - d0]]), np.array([[de - d0]]), np.array([[ux - u0]]), np.array([[ue - u0]]))


def leader_reaches_all(graph, leader: str) -> bool:
    """True iff every agent of ``graph`` (a CommGraph) is reachable from ``leader`` along the links:
    then the followers' (4.5) carries the leader's omega*_1 to everyone (Section 4.2.1: a lost link
    breaks this in the chain graph and the graph must be rebuilt)."""
    from gridswarm.agents.graph import reachable_from

    idx = list(graph.agents).index(leader)
    return len(reachable_from(graph.adjacency(), idx)) == len(graph.agents)
