"""Per-unit system of the thesis, (2.23)-(2.29), and the SI -> pu conversions of its tabulated
controller and droop values (Tables 3.1, C.1; our derivation from the bases, the thesis does not
write them).

Power-invariant d-q (K = sqrt(3/2)): |x_dq| equals the line-to-line RMS voltage, so V_b is the
nominal line-to-line RMS voltage and S_b = V_b * I_b is the three-phase apparent power.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Bases:
    """S_b [VA], V_b [V line-to-line RMS], f_b [Hz]; derived I_b, Z_b, L_b, C_b, omega_b."""

    s_va: float
    v_v: float
    f_hz: float = 50.0

    @property
    def omega_b(self) -> float:  # rad/s
        return 2.0 * math.pi * self.f_hz

    @property
    def z_ohm(self) -> float:  # (2.27) Z_b = V_b^2 / S_b
        return self.v_v**2 / self.s_va

    @property
    def l_h(self) -> float:  # (2.29) L_b = Z_b / omega_b
        return self.z_ohm / self.omega_b

    @property
    def c_f(self) -> float:  # C_b = 1 / (omega_b Z_b)
        return 1.0 / (self.omega_b * self.z_ohm)

    # SI -> pu (derived from the bases above)
    def r(self, ohm: float) -> float:
        return ohm / self.z_ohm

    def l(self, henry: float) -> float:  # noqa: E743 (L, the thesis' symbol; r, l, c for R, L, C)
        return henry / self.l_h

    def c(self, farad: float) -> float:
        return farad / self.c_f

    def power(self, watt: float) -> float:
        return watt / self.s_va

    def m_p(self, rad_s_per_w: float) -> float:
        """P-omega droop: (rad/s)/W -> pu frequency per pu power."""
        return rad_s_per_w * self.s_va / self.omega_b

    def n_q(self, v_per_var: float) -> float:
        """Q-V droop: V/VAr -> pu. Our choice: V_b is the d-q (line-to-line RMS) base of (2.23), as for
        every other quantity, although Table 3.1's n_Q = 1.14e-3 V/VAr is a round 0.03 pu only per
        380 V (the phase voltage)."""
        return v_per_var * self.s_va / self.v_v

    def k_v_to_a(self, a_per_v: float) -> float:
        """Voltage-PI gain (A/V or A/(V s)) -> pu."""
        return a_per_v * self.z_ohm

    def k_a_to_v(self, v_per_a: float) -> float:
        """Current-PI gain (V/A or V/(A s)) -> pu."""
        return v_per_a / self.z_ohm
