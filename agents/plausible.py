"""What a receiver accepts from a neighbour: finite values inside ranges that follow from the
scenario, and sequence numbers that are not from the future (docs/wire.md, "What each receiver
accepts"). One definition, used by the agents on every delivery and by the bridge on every
``AgentOut`` it forwards.

The ranges come from the plant's accepted set points, [omega*_min, omega*_max] and [E*_min,
E*_max] ([plant] ``omega_star_range``, ``e_star_range``), with s_omega and s_E their widths:

* omega_j in [omega*_min - s_omega, omega*_max + s_omega]: the droop moves a converter's frequency
  away from its set point by m_P P, and no plausible operating point moves it by more than the
  set-point range itself;
* |v_j| in [0, E*_max + s_E] (0 is legal: a black start begins on a dead bus);
* a frequency deviation (Delta omega_j, Delta omega^ref_j of (2.80)-(2.81), m_Pj P_j of (2.68),
  since omega = omega* - m_P P) at most F = the largest distance between a plausible frequency
  and a set point, 2 s_omega; a voltage deviation (Delta |v_j|, n_Qj Q_j of (2.72)) at most V =
  max(E*_max + s_E - E*_min, E*_max);
* k_j Delta P_j of (2.81) at most ``COST_MARGIN`` F (k^cost_i = k_i dc_i / dc_ref of (2.94) may
  exceed the droop gain); a power [pu of S_base] (Delta Q_j, a capacity C_i) at most F / min m_P
  or V / min n_Q, whichever is larger (the power that would take a droop to the edge);
* lambda_v,j of (5.24) at most ``COST_MARGIN`` times the largest marginal cost (5.4) of any unit
  at its limits, in any cost set of the run [$/MWh];
* a period index ``seq`` (Consensus, Incremental, the black start's control data) at most
  ``ahead`` periods after the receiver's own period k: every sender steps on the plant's clock, so
  a message from further ahead is forged or corrupt (``ahead`` = ``AHEAD_S`` / T_s, at least 2).

Every float of a payload must be finite, whatever its field. Layer 1: payloads are read by their
field names (msgspec Structs), no message type is imported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import msgspec

COST_MARGIN = 10.0  # headroom of the cost-scaled quantities (k^cost Delta P, lambda_v)
# [s] of sim time a neighbour's period may be ahead of the receiver's: a receiver working off a
# backlog (a flood, an overloaded host) sees its own period late by up to this much.
AHEAD_S = 2.0
LOG_EVERY = 100  # after the first implausible message of a neighbour, log every n-th


@dataclass(frozen=True)
class Bounds:
    """The plausible ranges of the values a neighbour sends [pu, $/MWh] and the period window."""

    omega: tuple[float, float]  # omega_j [pu]
    v: tuple[float, float]  # |v_j| [pu]
    f_dev: float  # F: frequency deviations and m_P P [pu]
    v_dev: float  # V: voltage deviations and n_Q Q [pu]
    power: float  # powers and capacities [pu of S_base]
    lam_v: float  # lambda_v [$/MWh]
    ahead: int  # periods a neighbour's seq may be ahead of the receiver's

    @cached_property
    def limits(self) -> dict[str, tuple[float, float]]:
        """Field name -> [lo, hi] for the fields with a physical range (the others: finite only)."""
        f, v, p = self.f_dev, self.v_dev, self.power
        return dict(
            omega=self.omega,
            v=self.v,
            mp_p=(-f, f),
            dw=(-f, f),
            dw_ref=(-f, f),
            nq_q=(-v, v),
            dv=(-v, v),
            k_dp=(-COST_MARGIN * f, COST_MARGIN * f),
            dq=(-p, p),
            capacity_pu=(0.0, p),
            best_capacity_pu=(0.0, p),
            lam_v=(-self.lam_v, self.lam_v),
            sat=(-1, 1),
        )


def bounds_of(sc) -> Bounds:
    """The bounds of scenario ``sc`` (its [plant] ranges, droop gains and, with [dispatch], costs)."""
    s = sc.needs_swarm().plant
    (w_lo, w_hi), (e_lo, e_hi) = s.omega_star_range, s.e_star_range
    s_w, s_e = w_hi - w_lo, e_hi - e_lo
    f_dev, v_dev = 2.0 * s_w, max(e_hi + s_e - e_lo, e_hi)
    gfr = sc.needs_system().gfr
    power = float(max(f_dev / min(m for m in gfr.m_p if m > 0), v_dev / min(n for n in gfr.n_q if n > 0)))
    lam = 0.0
    if sc.dispatch is not None:
        for c in (sc.dispatch.costs, *(c for _, c in sc.dispatch.cost_changes)):
            for p in (c.p_min, c.p_max):
                lam = max(lam, float(abs(2.0 * c.c_a * p + c.c_b).max()))
    return Bounds(
        omega=(w_lo - s_w, w_hi + s_w),
        v=(0.0, e_hi + s_e),
        f_dev=f_dev,
        v_dev=v_dev,
        power=power,
        lam_v=COST_MARGIN * lam if lam > 0 else math.inf,
        ahead=max(2, math.ceil(AHEAD_S / s.period_s - 1e-9)),
    )


def implausible(msg, b: Bounds) -> str | None:
    """Why the values of ``msg`` (a payload Struct) are implausible, or None. A message that says
    its values are not valid yet (the black start's ``valid`` False) is only checked for finiteness."""
    ranged = getattr(msg, "valid", True)
    limits = b.limits
    for name in msg.__struct_fields__:
        x = getattr(msg, name)
        if isinstance(x, float) and not math.isfinite(x):
            return f"{name} = {x!r} is not finite"
        lim = limits.get(name) if ranged else None
        if lim is not None and isinstance(x, (int, float)) and not lim[0] <= x <= lim[1]:
            return f"{name} = {x!r} outside [{lim[0]:g}, {lim[1]:g}]"
        if isinstance(x, msgspec.Struct) and (why := implausible(x, b)) is not None:
            return f"{name}.{why}"
    return None


def future(seq: int, k: int, b: Bounds) -> str | None:
    """Why a period index ``seq`` sent by a neighbour is implausible at the receiver's period k."""
    if not 0 <= seq <= k + b.ahead:
        return f"seq {seq} outside [0, {k + b.ahead}] at period {k}"
    return None
