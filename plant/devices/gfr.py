"""Grid-forming VSC with droop, power low-pass filters and cascaded V/I PI control (spec 02a 6).

One block holds every GFr of a case; each equation below runs over all converters at once.
Space vectors are complex (x = x_d + j x_q); quantities without superscript are in the
converter's own frame, which turns at the droop frequency; ``_c`` marks the common frame.
The coupling inductor R_c + jL_c is a branch of the network block (common frame, as VFlexP),
so the block sees its current i_o^c and returns its filter-capacitor voltage v_o^c.

States per converter (spec 02a 6.8, Table 3.7 groups), in this order:
    theta (frame angle delta), Pf, Qf, PIvd, PIvq, PIid, PIiq, ild, ilq, vod, voq, [VIzd, VIzq], w*, E*.
VIz is the washout state of a transient virtual impedance (only when ``vi_wc`` > 0).
w* and E* are the secondary set points omega*_i, E*_i: held by the plant (zero derivative), moved
by agents through the set-point interface, integrated by the consensus laws in closed-loop analysis.

Complexity levels (App. B.2): "full"; "static_cc" (B.12: i_l = i_l*, no PIi, Lf states);
"ideal" (B.12 + B.13: v_o = v_o*, no PIv, Cf states either); ``lpf=False`` drops Pf, Qf (P_f = p).
"""

from __future__ import annotations

import numpy as np

from plant.devices.base import Block
from plant.network import Branches
from plant.system import GFr

ROWS = ("theta", "Pf", "Qf", "PIvd", "PIvq", "PIid", "PIiq", "ild", "ilq", "vod", "voq", "VIzd", "VIzq", "w*", "E*")
INNER = ("PIvd", "PIid", "ild", "vod", "VIzd")  # complex inner states, in inner_derivatives' order
R = {name: k for k, name in enumerate(ROWS)}
LEVELS = ("full", "static_cc", "ideal")


def _c(full: np.ndarray, name: str) -> np.ndarray:
    """Complex space vector stored as the rows ``name`` (d) and the next one (q)."""
    k = R[name]
    return full[k] + 1j * full[k + 1]


class GFrBlock(Block):
    """Vectorised GFr model; ``present`` masks the (state row, converter) pairs that are states."""

    kind = "gfr"

    def __init__(self, p: GFr, omega_b: float, frame_reference: bool):
        if p.level not in LEVELS:
            raise ValueError(f"GFr level {p.level!r} is not one of {LEVELS}")
        if not p.lpf and (p.level == "ideal" or np.any(p.m_d != 0)):
            raise ValueError("a GFr without power filters needs its voltage loop (level full or static_cc) "
                             "and no derivative droop: otherwise the droop equations form an algebraic loop")
        self.p, self.omega_b, self.n, self.names = p, omega_b, p.n, list(p.names)
        absent = set()
        if p.level != "full":
            absent |= {"PIid", "PIiq", "ild", "ilq"}
        if p.level == "ideal":
            absent |= {"PIvd", "PIvq", "vod", "voq"}
        if not p.lpf:
            absent |= {"Pf", "Qf"}
        self.wc = np.zeros(self.n) if p.vi_wc is None else np.asarray(p.vi_wc, float)
        if not np.any(self.wc > 0):
            absent |= {"VIzd", "VIzq"}
        self.present = np.array([[name not in absent] * self.n for name in ROWS])
        # With the common frame tied to the first converter (frame "device"), its angle is not a state.
        if frame_reference:
            self.present[R["theta"], 0] = False
        self.in_service = np.ones(self.n, bool)
        self.template = np.zeros((len(ROWS), self.n))

    # ----------------------------------------------------------------- layout
    def state_names(self) -> list[str]:
        return [f"{self.p.names[i]}/{ROWS[k]}" for k, i in zip(*np.nonzero(self.present))]

    @property
    def n_states(self) -> int:
        return int(self.present.sum())

    def unpack(self, xb: np.ndarray) -> np.ndarray:
        full = self.template.copy()
        full[self.present] = xb
        return full

    def pack(self, full: np.ndarray) -> np.ndarray:
        """Rows x converters -> state vector; a leading batch axis is kept."""
        return full[..., self.present]

    # ----------------------------------------------------------------- equations
    def _frame_angle(self, full):
        return full[R["theta"]] - self.p.m_d * full[R["Pf"]]  # (4.3): theta_i = delta_i - m_D P_f

    def _vi_drop(self, omega, i_o, z):
        """Virtual-impedance drop (spec 02a 7): (R_VI + j omega L_VI) times i_o (variant 3) or
        times its washout HPF(i_o) = i_o - z (variants 4 and 5) where ``vi_wc`` > 0."""
        hpf = np.where(self.wc > 0, i_o - z, i_o)
        return (self.p.r_vi + 1j * omega * self.p.l_vi) * hpf

    def _v_o_ideal(self, full, i_o):
        """(B.13): v_o = v_o* = E* - n_Q Q_f - Z_VI i_o, omega taken from the droop."""
        omega = full[R["w*"]] - self.p.m_p * full[R["Pf"]]
        return (full[R["E*"]] - self.p.n_q * full[R["Qf"]]) - self._vi_drop(omega, i_o, _c(full, "VIzd"))

    def terminal_voltage_full(self, full: np.ndarray, i_o_c: np.ndarray) -> np.ndarray:
        """Capacitor voltage in the common frame, v_o^c = v_o e^{j theta} [pu]."""
        rot = np.exp(1j * self._frame_angle(full))
        if self.p.level == "ideal":
            return self._v_o_ideal(full, i_o_c / rot) * rot
        return _c(full, "vod") * rot

    def algebraic(self, full: np.ndarray, i_o_c: np.ndarray) -> dict:
        """Own-frame quantities shared by the derivatives and the measurements."""
        p = self.p
        theta = self._frame_angle(full)
        i_o = i_o_c * np.exp(-1j * theta)
        v_o = self._v_o_ideal(full, i_o) if p.level == "ideal" else _c(full, "vod")
        s = v_o * np.conj(i_o)  # (2.32)-(2.34) at the point of control
        pf = full[R["Pf"]] if p.lpf else s.real
        qf = full[R["Qf"]] if p.lpf else s.imag
        omega = full[R["w*"]] - p.m_p * pf  # (2.64a)
        e = full[R["E*"]] - p.n_q * qf  # (2.64b), d-axis set point
        return dict(theta=theta, i_o=i_o, v_o=v_o, p=s.real, q=s.imag, pf=pf, qf=qf, omega=omega, e=e)

    def derivatives_full(self, full: np.ndarray, i_o_c: np.ndarray, omega_com: float) -> np.ndarray:
        """d(full)/dt for every row (absent rows are discarded by ``pack``)."""
        p, wb = self.p, self.omega_b
        a = self.algebraic(full, i_o_c)
        d = np.zeros_like(full)
        d[R["theta"]] = wb * (a["omega"] - omega_com)  # spec 02a 6.7
        if p.lpf:
            d[R["Pf"]] = (a["p"] - a["pf"]) / p.tau_f
            d[R["Qf"]] = (a["q"] - a["qf"]) / p.tau_f
        # Speed of the own frame: droop frequency minus the derivative-droop term of (4.3).
        w_fr = a["omega"] - p.m_d * d[R["Pf"]] / wb
        xc = np.stack([_c(full, name) for name in INNER])
        dxc = self.inner_derivatives(xc, a["e"], a["i_o"], a["omega"], w_fr)
        for k, name in enumerate(INNER):
            d[R[name]], d[R[name] + 1] = dxc[k].real, dxc[k].imag
        return self._gated(d)

    def inner_derivatives(self, xc, e, i_o, omega, omega_fr):
        """Inner loops and LC filter in the own frame (Fig. 2.11, (2.30)-(2.31)).

        ``xc`` stacks the complex states (phi, gamma, i_l, v_o, z); inputs: the droop voltage set point
        e = E* - n_Q Q_f, the output current i_o, the droop frequency omega (controller decoupling,
        [AMBIG] A5) and the frame speed omega_fr (plant cross-coupling). Linear in (xc, e, i_o) and
        affine in (omega, omega_fr): the EMT solver takes its companion matrices from this function.
        Rows of absent states (reduced levels) come back as zero."""
        p, wb = self.p, self.omega_b
        phi, gam, i_l, v_o, z = xc
        dz = self.wc * (i_o - z)  # washout low-pass state: HPF(i_o) = i_o - z
        if p.level == "ideal":
            return np.stack([0 * phi, 0 * gam, 0 * i_l, 0 * v_o, dz])
        v_ref = e - self._vi_drop(omega, i_o, z)
        dphi = v_ref - v_o
        i_l_ref = p.k_pv * dphi + p.k_iv * phi + p.f_i * i_o + 1j * omega * p.c_f * v_o
        if p.level == "full":
            dgam = i_l_ref - i_l
            v_i = p.k_pc * dgam + p.k_ic * gam + 1j * omega * p.l_f * i_l + p.voltage_ff * v_o  # (A4)
            di_l = wb / p.l_f * (v_i - v_o - p.r_f * i_l - 1j * omega_fr * p.l_f * i_l)  # (2.30)
        else:
            i_l, dgam, di_l = i_l_ref, 0 * i_l, 0 * i_l  # (B.12)
        dv_o = wb / p.c_f * (i_l - i_o - v_o / p.r_cf - 1j * omega_fr * p.c_f * v_o)  # (2.31)
        return np.stack([dphi, dgam, di_l, dv_o, dz])

    def _gated(self, d):
        d[:, ~self.in_service] = 0.0  # a tripped converter is blocked: its states freeze
        return d

    # ----------------------------------------------------------------- Block protocol
    def attach(self, br: Branches, next_node: int, n_bus: int) -> int:
        p = self.p
        if p.level == "ideal" and not p.lc_dynamic and np.any((p.r_vi != 0) | (p.l_vi != 0)):
            raise ValueError("an ideal-source GFr with a virtual impedance needs a dynamic L_c")
        if p.level == "ideal" and np.any(self.wc > 0):
            raise ValueError("a transient virtual impedance needs the GFr voltage loop (level full or static_cc)")
        self.terminal_nodes = np.arange(next_node, next_node + self.n)
        self.branches = br.add(self.names, self.terminal_nodes, p.bus, p.r_c, p.l_c,
                               np.full(self.n, p.lc_dynamic), p.pcc_closed, "coupling")
        return next_node + self.n

    def terminal_voltage(self, xb, i_br, t, ctx):
        return self.terminal_voltage_full(self.unpack(xb), i_br[self.branches])

    def frequency(self, xb, i_br):
        return self.algebraic(self.unpack(xb), i_br[self.branches])["omega"]

    def derivatives(self, xb, v, i_br, omega_com, t, ctx):
        return self.pack(self.derivatives_full(self.unpack(xb), i_br[self.branches], omega_com))

    def initial(self, pf, rot, i_br, ctx):
        i_o = pf.gfr_i_o * rot * self.p.pcc_closed
        i_br[self.branches] = i_o
        return self.pack(self.initial_full(pf.gfr_v_o * rot, i_o, pf.omega))

    def reference_rotation(self, pf) -> complex:
        """Rotation that puts the first converter's own d-axis on the common d-axis (frame "device")."""
        p = self.p
        z_vi = 0.0 if self.wc[0] > 0 else p.r_vi[0] + 1j * p.l_vi[0]
        return np.exp(-1j * np.angle(pf.gfr_v_o[0] + z_vi * pf.gfr_i_o[0]))

    def measure(self, xb, v, i_br, ctx):
        full = self.unpack(xb)
        a = self.algebraic(full, i_br[self.branches])
        v_pcc = v[self.p.bus]
        return dict(freq=a["omega"], v=np.abs(a["v_o"]), P=a["pf"], Q=a["qf"], p=a["p"], q=a["q"],
                    v_pcc=np.abs(v_pcc), theta_pcc=np.angle(v_pcc), w_star=full[R["w*"]].copy(),
                    e_star=full[R["E*"]].copy())

    def set_setpoints(self, xb, omega_star=None, e_star=None):
        """Write omega*_i, E*_i [pu] (NaN keeps a value)."""
        full = self.unpack(xb)
        for row, val in (("w*", omega_star), ("E*", e_star)):
            if val is not None:
                val = np.broadcast_to(np.asarray(val, float), (self.n,))
                full[R[row]] = np.where(np.isnan(val), full[R[row]], val)
        return self.pack(full)

    # ----------------------------------------------------------------- initialisation (spec 02a 12)
    def initial_full(self, v_o_c: np.ndarray, i_o_c: np.ndarray, omega: float = 1.0) -> np.ndarray:
        """Steady state at the power-flow frequency ``omega`` [pu] from the PF capacitor voltage and
        coupling current (spec 02a 12, which takes omega = 1)."""
        p = self.p
        full = self.template.copy()
        # Own d-axis on v_o + Z_VI i_o, so that v_o* has no q-component (spec 02a 12, step 3); a
        # washout virtual impedance has no drop in steady state.
        z_vi = np.where(self.wc > 0, 0.0, p.r_vi + 1j * omega * p.l_vi)
        theta = np.angle(v_o_c + z_vi * i_o_c)
        v_o, i_o = v_o_c * np.exp(-1j * theta), i_o_c * np.exp(-1j * theta)
        s = v_o * np.conj(i_o)
        i_l = i_o + v_o / p.r_cf + 1j * omega * p.c_f * v_o  # step 4
        phi = (i_l - p.f_i * i_o - 1j * omega * p.c_f * v_o) / p.k_iv  # step 8
        gam = (p.r_f * i_l + (~p.voltage_ff) * v_o) / p.k_ic  # step 9
        full[R["Pf"]], full[R["Qf"]] = s.real, s.imag
        full[R["theta"]] = theta + p.m_d * s.real
        full[R["w*"]] = omega + p.m_p * s.real  # step 7
        full[R["E*"]] = (v_o + z_vi * i_o).real + p.n_q * s.imag
        for name, val in (("PIvd", phi), ("PIid", gam), ("ild", i_l), ("vod", v_o), ("VIzd", i_o)):
            full[R[name]], full[R[name] + 1] = val.real, val.imag
        return full
