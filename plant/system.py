"""The electrical system as data: one table per element type, every value in per unit.

This is what a scenario file becomes (plant/scenario.py), what the power flow solves
(plant/powerflow.py) and what the dynamic model is assembled from (plant/assembly.py). Each table holds
NumPy arrays, one entry per element, so a block of any size costs the same code (thesis §A.2.1).

Conventions (thesis §2.3.1-2.3.2): power-invariant d-q (2.12)-(2.13), pu on the case bases
(2.23)-(2.29), reactances at the
base frequency (X_pu = L_pu), bus indices are 0-based positions in ``AcNetwork.bus_ids``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from .units import Bases

F = np.ndarray  # float64 array, one entry per element
I = np.ndarray  # noqa: E741 (I for integer, next to F and B) int64 array
B = np.ndarray  # bool array


def _n(a: ArrayLike) -> int:
    return int(np.asarray(a).shape[0])


@dataclass
class AcNetwork:
    """Buses and branches (Pi lines without or with lumped charging) of one or more AC areas."""

    bus_ids: I  # external bus numbers as in the case data (e.g. 1..69)
    br_from: I  # bus index of the "from" end
    br_to: I  # bus index of the "to" end
    br_r: F  # series resistance [pu]
    br_x: F  # series reactance at base frequency [pu] (= L in pu)
    br_b: F  # total line charging [pu] of the Pi line (§A.7), lumped half at each end
    br_closed: B  # line switch state
    br_dynamic: B  # series RL as a state (True) or algebraic (B.9)
    bus_g: F  # shunt conductance [pu]
    bus_b: F  # shunt susceptance [pu]
    bus_c_extra: F  # extra shunt capacitance [pu]; VFlexP's 1e-6 pu "tiny shunt" (§A.4.1)
    br_names: list[str] = field(default_factory=list)

    @property
    def n_bus(self) -> int:
        return _n(self.bus_ids)

    @property
    def n_branch(self) -> int:
        return _n(self.br_from)

    def bus_index(self, bus_id: int) -> int:
        hits = np.flatnonzero(self.bus_ids == bus_id)
        if hits.size != 1:
            raise KeyError(f"bus {bus_id} is not in the network")
        return int(hits[0])

    def bus_capacitance(self) -> F:
        """C_bus = B_s + sum(b/2) + extra, pu (each Pi line lumps half its charging at each end);
        zero means an algebraic bus."""
        c = self.bus_b + self.bus_c_extra
        half = 0.5 * self.br_b * self.br_closed
        c = c + np.bincount(self.br_from, half, self.n_bus) + np.bincount(self.br_to, half, self.n_bus)
        return c


@dataclass
class Loads:
    """Constant-impedance loads (§A.7): series or parallel R-L from bus to ground.

    ``p``, ``q`` are the powers the load draws at ``v_sizing`` [pu]; the impedance is sized from them.
    ``v_sizing`` NaN means "at the power-flow voltage" (VFlexP's re-sizing, §A.3.1); 1.0 means
    nominal (our reconstruction for the 69-bus case: it reproduces the operating point of Table C.1
    within 0.5 %, sizing at the power-flow voltage would not). The power flow treats a
    load whose ``constant_power`` flag is set as constant P/Q (the --slack-only cross-check).
    """

    bus: I
    p: F
    q: F
    v_sizing: F
    parallel: B  # parallel R||L (Case 1 of App. A) instead of series R-L
    dynamic: B
    closed: B
    constant_power: B
    names: list[str] = field(default_factory=list)

    @property
    def n(self) -> int:
        return _n(self.bus)


@dataclass
class GFr:
    """Grid-forming VSC block (§2.4-2.5, Figs. 2.10-2.12): LCL filter, V/I PI loops, droop, LPF.

    Power-flow role per converter (``pf``): "share" (secondary steady state: omega = 1 pu,
    m_P P and n_Q Q equal among sharing converters, the first sharing converter's |v_o| = ``v_set``
    at angle ``theta_set``), "slack" (|v_o| = v_set, angle = ``theta_set``), "pq" (P = p_set,
    Q = q_set at the capacitor node), "pv" (P = p_set, |v_o| = v_set), "droop" (given omega_star,
    e_star: P = (omega* - omega)/m_P, |v_o| = E* - n_Q Q, common omega unknown, reactances at omega).
    """

    names: list[str]
    bus: I  # PCC bus index
    m_p: F
    n_q: F
    tau_f: F  # power low-pass filter time constant [s]
    k_pv: F
    k_iv: F  # [1/s]
    k_pc: F
    k_ic: F  # [1/s]
    f_i: F  # current feed-forward gain
    r_f: F
    l_f: F
    c_f: F
    r_cf: F
    r_c: F
    l_c: F
    r_vi: F  # virtual impedance (quasi-stationary, D'Arco, §2.5.2 Fig. 2.15); 0 disables
    l_vi: F
    m_d: F  # derivative droop [pu angle per pu power], (4.3); 0 disables
    # v_o feed-forward in the current controller. Our choice: a switch, on in the shipped cases as in
    # VFlexP's GFr block (whose initialisation implies it); Fig. 2.11 (after Bidram et al.) has none.
    voltage_ff: B
    pcc_closed: B
    pf: list[str]
    p_set: F
    q_set: F
    v_set: F
    theta_set: F  # rad
    # Droop set points omega*_i, E*_i [pu] for the "droop" power-flow role (quasi-static droop
    # prediction); the initialiser overwrites them with the values consistent with the PF (§A.3.1).
    omega_star: F
    e_star: F
    # Flexible complexity (App. B.2): "full", "static_cc" (B.12), "ideal" (B.12 + B.13); one for all
    # converters or a sequence with one per converter (see ``levels``)
    level: str | Sequence[str] = "full"
    lpf: bool = True
    lc_dynamic: bool = True
    # Washout cut-off [rad/s] of a transient virtual impedance, v_VI = (R_VI + j omega L_VI) HPF(i_o)
    # ((2.51), Paquette & Divan; with L_VI = 0 the transient virtual resistor of
    # Qoria, variant 5). None or 0: the quasi-stationary variant 3 (D'Arco).
    vi_wc: F | None = None

    @property
    def n(self) -> int:
        return _n(self.bus)

    @property
    def levels(self) -> np.ndarray:
        """Complexity level of every converter (n,)."""
        return np.broadcast_to(np.asarray(self.level, dtype=object), (self.n,))


@dataclass
class GFl:
    """Grid-following VSC / interlinking converter (§2.4, Figs. 2.6-2.9, §A.7): PLL, (A.8)-(A.9) power
    controller, PI current control, L filter; optional DC side with losses (A.6) and DC-voltage PI
    (A.10)."""

    names: list[str]
    bus: I
    r_f: F
    l_f: F
    k_pc: F
    k_ic: F
    k_p_pll: F
    k_i_pll: F
    p_ref: F  # injection into the AC grid [pu]
    q_ref: F
    voltage_ff: B
    dc_bus: I  # DC bus index, -1 for none (ideal DC side)
    loss_a: F  # (A.6) alpha, beta, gamma
    loss_b: F
    loss_c: F
    k_p_dc: F  # (A.10); both 0 means constant P_ref
    k_i_dc: F
    v_dc_ref: F
    closed: B

    @property
    def n(self) -> int:
        return _n(self.bus)


@dataclass
class SyncGen:
    """Second-order synchronous generator (Table A.2; our reconstruction of its equations, which
    reproduces the eigenvalues of Tables A.3-A.4): constant flux behind R_s + jL_s."""

    names: list[str]
    bus: I
    h: F  # inertia constant [s], used as 2H d(omega)/dt
    d: F  # damping [pu]
    r_s: F
    l_s: F
    pf: list[str]  # "slack" or "pv"
    p_set: F
    v_set: F
    theta_set: F

    @property
    def n(self) -> int:
        return _n(self.bus)


@dataclass
class MainGrid:
    """Stiff source v_g behind R_g + jX_g, joined to its bus by the main-grid PCC switch."""

    names: list[str]
    bus: I
    v: F
    theta: F  # rad, angle of the source in the common frame at t = 0
    f_pu: F  # source frequency [pu]
    r: F
    x: F
    closed: B

    @property
    def n(self) -> int:
        return _n(self.bus)


@dataclass
class DcNetwork:
    """DC buses, lines and loads (Table A.2; the equations are our reconstruction), pu on the DC bases."""

    bus_ids: I
    bus_c: F  # capacitance [pu]; 0 means a static bus
    bus_g: F
    line_from: I
    line_to: I
    line_r: F
    line_l: F  # 0 means a static (resistive) line
    load_bus: I
    load_p: F  # power drawn [pu]
    load_kind: list[str]  # "r", "p", "i"

    @property
    def n_bus(self) -> int:
        return _n(self.bus_ids)

    def bus_index(self, bus_id: int) -> int:
        hits = np.flatnonzero(self.bus_ids == bus_id)
        if hits.size != 1:
            raise KeyError(f"DC bus {bus_id} is not in the network")
        return int(hits[0])


@dataclass
class Buck:
    """Current-controlled buck DC-DC converter feeding a DC bus (Table A.7 data; the model is our
    reconstruction after the SimplusGT buck the thesis takes it from)."""

    names: list[str]
    dc_bus: I
    r: F
    # L in the L/omega_b convention: Table A.7's L = 0.00016 is already wL/omega_0 (pu s), so 0.00016 omega_b
    l: F  # noqa: E741 (L, the thesis' symbol)
    k_p: F
    k_i: F
    p_ref: F

    @property
    def n(self) -> int:
        return _n(self.dc_bus)


@dataclass
class System:
    """A whole case: bases, AC network, loads, sources and the optional DC side."""

    name: str
    bases: Bases
    net: AcNetwork
    loads: Loads
    gfr: GFr | None = None
    gfl: GFl | None = None
    sg: SyncGen | None = None
    grid: MainGrid | None = None
    dc: DcNetwork | None = None
    buck: Buck | None = None
    # Common reference frame ("fixed": omega_com = 1 pu; "device": the first GFr or SG).
    frame: str = "fixed"
