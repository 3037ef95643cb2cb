"""Grid-forming VSC with droop, power low-pass filters and cascaded V/I PI control (§2.4-2.5,
Figs. 2.10-2.12, (2.64)).

One block holds every GFr of a case; each equation below runs over all converters at once.
Space vectors are complex (x = x_d + j x_q); quantities without superscript are in the
converter's own frame, which turns at the droop frequency; ``_c`` marks the common frame.
The coupling inductor R_c + jL_c is a branch of the network block (common frame, as VFlexP),
so the block sees its current i_o^c and returns its filter-capacitor voltage v_o^c.

States per converter (the groups of Table 3.7), in this order:
    theta (frame angle delta), Pf, Qf, PIvd, PIvq, PIid, PIiq, ild, ilq, vod, voq, [VIzd, VIzq], w*, E*.
VIz is the washout state of a transient virtual impedance (only when ``vi_wc`` > 0).
w* and E* are the secondary set points omega*_i, E*_i: held by the plant (zero derivative), moved
by agents through the set-point interface, integrated by the consensus laws in closed-loop analysis.

Complexity levels (App. B.2): "full"; "static_cc" (B.12: i_l = i_l*, no PIi, Lf states);
"ideal" (B.12 + B.13: v_o = v_o*, no PIv, Cf states either); ``lpf=False`` drops Pf, Qf (P_f = p).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from gridswarm.errors import ModelError

from ..network import Branches
from ..powerflow import PowerFlowResult
from ..system import GFr
from .base import RowBlock

ROWS = ("theta", "Pf", "Qf", "PIvd", "PIvq", "PIid", "PIiq", "ild", "ilq", "vod", "voq", "VIzd", "VIzq", "w*", "E*")
INNER = ("PIvd", "PIid", "ild", "vod", "VIzd")  # complex inner states, in inner_derivatives' order
R = {name: k for k, name in enumerate(ROWS)}
LEVELS = ("full", "static_cc", "ideal")


def _c(full: np.ndarray, name: str) -> np.ndarray:
    """Complex space vector stored as the rows ``name`` (d) and the next one (q); works on a
    tangent (rows, n, k) too."""
    k = R[name]
    return full[k] + 1j * full[k + 1]


def _k(a: ArrayLike) -> np.ndarray:
    """Per-converter parameter (n,) broadcast against a tangent (n, k)."""
    return np.asarray(a)[..., None]


class GFrBlock(RowBlock):
    """Vectorised GFr model; ``present`` masks the (state row, converter) pairs that are states."""

    kind = "gfr"
    rows = ROWS

    def __init__(self, p: GFr, omega_b: float, frame_reference: bool):
        levels = p.levels
        bad = sorted(set(levels) - set(LEVELS))
        if bad:
            raise ModelError(f"GFr level {bad[0]!r} is not one of {LEVELS}")
        # Per converter: current-loop and L_f states (level full), voltage-loop and C_f states (not ideal).
        self.cc, self.ideal = levels == "full", levels == "ideal"
        if not p.lpf and (self.ideal.any() or np.any(p.m_d != 0)):
            raise ModelError(
                "a GFr without power filters needs its voltage loop (level full or static_cc) "
                "and no derivative droop: otherwise the droop equations form an algebraic loop"
            )
        self.p, self.omega_b, self.n, self.names = p, omega_b, p.n, list(p.names)
        self.wc = np.zeros(self.n) if p.vi_wc is None else np.asarray(p.vi_wc, float)
        keep = {
            "PIid": self.cc,
            "ild": self.cc,
            "PIvd": ~self.ideal,
            "vod": ~self.ideal,
            "Pf": np.full(self.n, p.lpf),
            "VIzd": np.full(self.n, np.any(self.wc > 0)),
        }
        keep.update(
            {
                "PIiq": self.cc,
                "ilq": self.cc,
                "PIvq": ~self.ideal,
                "voq": ~self.ideal,
                "Qf": keep["Pf"],
                "VIzq": keep["VIzd"],
            }
        )
        self.present = np.array([keep.get(name, np.ones(self.n, bool)) for name in ROWS])
        # With the common frame tied to the first converter (frame "device"), its angle is not a state.
        if frame_reference:
            self.present[R["theta"], 0] = False
        self.in_service = np.ones(self.n, bool)

    # ----------------------------------------------------------------- equations
    def _frame_angle(self, full):
        return full[R["theta"]] - self.p.m_d * full[R["Pf"]]  # (4.3): theta_i = delta_i - m_D P_f

    def _frame_angle_jvp(self, dfull):
        return dfull[R["theta"]] - _k(self.p.m_d) * dfull[R["Pf"]]  # (4.3), linear

    def _vi_drop_jvp(self, omega, domega, i_o, di_o, z, dz):
        """Tangent of ``_vi_drop`` (product rule on (R_VI + j omega L_VI) hpf)."""
        p, wc = self.p, _k(self.wc)
        hpf = np.where(self.wc > 0, i_o - z, i_o)
        dhpf = np.where(wc > 0, di_o - dz, di_o)  # HPF(i_o) = i_o - z
        return 1j * _k(p.l_vi) * domega * _k(hpf) + _k(p.r_vi + 1j * omega * p.l_vi) * dhpf

    def v_o_ideal_jvp(self, full, dfull, i_o, di_o):
        """Tangent of (B.13) v_o = E* - n_Q Q_f - Z_VI(omega) i_o."""
        p = self.p
        omega = full[R["w*"]] - p.m_p * full[R["Pf"]]
        domega = dfull[R["w*"]] - _k(p.m_p) * dfull[R["Pf"]]  # omega = w* - m_P P_f
        return (dfull[R["E*"]] - _k(p.n_q) * dfull[R["Qf"]]) - self._vi_drop_jvp(
            omega, domega, i_o, di_o, _c(full, "VIzd"), _c(dfull, "VIzd")
        )

    def _vi_drop(self, omega, i_o, z):
        """Virtual-impedance drop (§2.5.2): (R_VI + j omega L_VI) times i_o (quasi-stationary, D'Arco,
        Fig. 2.15) or times its washout HPF(i_o) = i_o - z ((2.51), Paquette & Divan; the transient virtual
        resistor of Fig. 2.16 with L_VI = 0) where ``vi_wc`` > 0."""
        hpf = np.where(self.wc > 0, i_o - z, i_o)
        return (self.p.r_vi + 1j * omega * self.p.l_vi) * hpf

    def v_o_ideal(self, full, i_o):
        """(B.13): v_o = v_o* = E* - n_Q Q_f - Z_VI i_o, omega taken from the droop."""
        omega = full[R["w*"]] - self.p.m_p * full[R["Pf"]]
        return (full[R["E*"]] - self.p.n_q * full[R["Qf"]]) - self._vi_drop(omega, i_o, _c(full, "VIzd"))

    def _v_o(self, full, i_o):
        """Own-frame capacitor voltage: the state, or (B.13) for the ideal-source converters."""
        v = _c(full, "vod")
        return np.where(self.ideal, self.v_o_ideal(full, i_o), v) if self.ideal.any() else v

    def _v_o_jvp(self, full, dfull, i_o, di_o):
        dv = _c(dfull, "vod")
        return np.where(_k(self.ideal), self.v_o_ideal_jvp(full, dfull, i_o, di_o), dv) if self.ideal.any() else dv

    def terminal_voltage_full(self, full: np.ndarray, i_o_c: np.ndarray) -> np.ndarray:
        """Capacitor voltage in the common frame, v_o^c = v_o e^{j theta} [pu]."""
        rot = np.exp(1j * self._frame_angle(full))
        return self._v_o(full, i_o_c / rot) * rot

    def terminal_voltage_full_jvp(self, full, dfull, i_o_c, di_o_c):
        """(v_o^c, dv_o^c): tangent of ``terminal_voltage_full`` for dfull (rows, n, k), di_o_c (n, k)."""
        v = self.terminal_voltage_full(full, i_o_c)
        theta = self._frame_angle(full)
        dtheta = self._frame_angle_jvp(dfull)
        rot = np.exp(1j * theta)
        drot = 1j * _k(rot) * dtheta  # d exp(j theta) = j exp(j theta) dtheta
        i_o = i_o_c / rot
        di_o = (di_o_c - _k(i_o) * drot) / _k(rot)  # quotient rule
        v_o, dv_o = self._v_o(full, i_o), self._v_o_jvp(full, dfull, i_o, di_o)
        return v, dv_o * _k(rot) + _k(v_o) * drot  # v_o^c = v_o e^{j theta}

    def algebraic_jvp(
        self, full: np.ndarray, dfull: np.ndarray, i_o_c: np.ndarray, di_o_c: np.ndarray
    ) -> tuple[dict, dict]:
        """``algebraic`` and its tangent (same keys; tangents (n, k))."""
        p = self.p
        a = self.algebraic(full, i_o_c)
        da = {}
        da["theta"] = self._frame_angle_jvp(dfull)
        # i_o = i_o^c e^{-j theta}
        da["i_o"] = di_o_c * np.exp(-1j * _k(a["theta"])) - 1j * _k(a["i_o"]) * da["theta"]
        da["v_o"] = self._v_o_jvp(full, dfull, a["i_o"], da["i_o"])
        # s = v_o conj(i_o)  (2.32)-(2.34)
        ds = da["v_o"] * _k(np.conj(a["i_o"])) + _k(a["v_o"]) * np.conj(da["i_o"])
        da["p"], da["q"] = ds.real, ds.imag
        da["pf"] = dfull[R["Pf"]] if p.lpf else ds.real
        da["qf"] = dfull[R["Qf"]] if p.lpf else ds.imag
        da["omega"] = dfull[R["w*"]] - _k(p.m_p) * da["pf"]  # (2.64a)
        da["e"] = dfull[R["E*"]] - _k(p.n_q) * da["qf"]  # (2.64b)
        return a, da

    def derivatives_full_jvp(
        self,
        full: np.ndarray,
        dfull: np.ndarray,
        i_o_c: np.ndarray,
        di_o_c: np.ndarray,
        omega_com: float,
        domega_com: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(d, dd): ``derivatives_full`` and its tangent (rows, n, k); domega_com (k,)."""
        p, wb = self.p, self.omega_b
        a, da = self.algebraic_jvp(full, dfull, i_o_c, di_o_c)
        d = self.derivatives_full(full, i_o_c, omega_com)
        dd = np.zeros(dfull.shape)
        dd[R["theta"]] = wb * (da["omega"] - np.asarray(domega_com)[None, :])  # frame angle, (3.16)
        if p.lpf:
            dd[R["Pf"]] = (da["p"] - da["pf"]) / _k(p.tau_f)
            dd[R["Qf"]] = (da["q"] - da["qf"]) / _k(p.tau_f)
        w_fr = a["omega"] - p.m_d * d[R["Pf"]] / wb
        dw_fr = da["omega"] - _k(p.m_d) * dd[R["Pf"]] / wb  # frame speed, (4.3)
        xc = np.stack([_c(full, name) for name in INNER])
        dxc = np.stack([_c(dfull, name) for name in INNER])
        _, ddxc = self.inner_derivatives(
            xc, a["e"], a["i_o"], a["omega"], w_fr, tan=(dxc, da["e"], da["i_o"], da["omega"], dw_fr)
        )
        for k, name in enumerate(INNER):
            dd[R[name]], dd[R[name] + 1] = ddxc[k].real, ddxc[k].imag
        dd[:, ~self.in_service] = 0.0  # _gated
        return d, dd

    def algebraic(self, full: np.ndarray, i_o_c: np.ndarray) -> dict:
        """Own-frame quantities shared by the derivatives and the measurements."""
        p = self.p
        theta = self._frame_angle(full)
        i_o = i_o_c * np.exp(-1j * theta)
        v_o = self._v_o(full, i_o)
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
        d[R["theta"]] = wb * (a["omega"] - omega_com)  # frame angle, (3.16) against the common frame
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

    def inner_derivatives(self, xc, e, i_o, omega, omega_fr, tan=None):
        """Inner loops and LC filter in the own frame (Fig. 2.11, (2.30)-(2.31)).

        ``xc`` stacks the complex states (phi, gamma, i_l, v_o, z); inputs: the droop voltage set point
        e = E* - n_Q Q_f, the output current i_o, the droop frequency omega (controller decoupling: our
        choice, as VFlexP; Fig. 2.11 writes omega, Bidram et al. the nominal value) and the frame speed
        omega_fr (plant cross-coupling). Linear in (xc, e, i_o) and
        affine in (omega, omega_fr): the EMT solver takes its companion matrices from this function.
        Rows of absent states (reduced levels) come back as zero.

        With ``tan = (dxc, de, di_o, domega, domega_fr)`` (tangents with a last axis k) it returns
        (value, tangent): the tangent line ("t_" names) sits under each equation."""
        p, wb = self.p, self.omega_b
        phi, gam, i_l, v_o, z = xc
        T = tan is not None
        if T:
            (t_phi, t_gam, t_il, t_vo, t_z), t_e, t_io, t_w, t_wfr = tan
            phi_, gam_, i_l_, v_o_, i_o_, omega_, omega_fr_ = (
                _k(a) for a in (phi, gam, i_l, v_o, i_o, omega, omega_fr)
            )
        dz = self.wc * (i_o - z)  # washout low-pass state: HPF(i_o) = i_o - z
        if T:
            t_dz = _k(self.wc) * (t_io - t_z)
        v_ref = e - self._vi_drop(omega, i_o, z)
        dphi = v_ref - v_o
        if T:
            t_dphi = t_e - self._vi_drop_jvp(omega, t_w, i_o, t_io, z, t_z) - t_vo
        i_l_ref = p.k_pv * dphi + p.k_iv * phi + p.f_i * i_o + 1j * omega * p.c_f * v_o
        if T:
            t_ilref = (
                _k(p.k_pv) * t_dphi
                + _k(p.k_iv) * t_phi
                + _k(p.f_i) * t_io
                + 1j * _k(p.c_f) * (t_w * v_o_ + omega_ * t_vo)
            )
        cc = self.cc
        dgam = i_l_ref - i_l
        v_i = p.k_pc * dgam + p.k_ic * gam + 1j * omega * p.l_f * i_l + p.voltage_ff * v_o  # [+ v_o] feed-forward
        di_l = wb / p.l_f * (v_i - v_o - p.r_f * i_l - 1j * omega_fr * p.l_f * i_l)  # (2.30)
        if T:
            t_dgam = t_ilref - t_il
            t_vi = (
                _k(p.k_pc) * t_dgam
                + _k(p.k_ic) * t_gam
                + 1j * _k(p.l_f) * (t_w * i_l_ + omega_ * t_il)
                + _k(p.voltage_ff) * t_vo
            )  # [+ v_o] feed-forward
            t_dil = (
                wb / _k(p.l_f) * (t_vi - t_vo - _k(p.r_f) * t_il - 1j * _k(p.l_f) * (t_wfr * i_l_ + omega_fr_ * t_il))
            )  # (2.30)
        if not cc.all():  # (B.12) where the current loop is static: i_l = i_l*
            i_l, dgam, di_l = np.where(cc, i_l, i_l_ref), np.where(cc, dgam, 0), np.where(cc, di_l, 0)
            if T:
                kc = _k(cc)
                i_l_, t_il = np.where(kc, i_l_, _k(i_l_ref)), np.where(kc, t_il, t_ilref)
                t_dgam, t_dil = np.where(kc, t_dgam, 0), np.where(kc, t_dil, 0)
        dv_o = wb / p.c_f * (i_l - i_o - v_o / p.r_cf - 1j * omega_fr * p.c_f * v_o)  # (2.31)
        val = np.stack([dphi, dgam, di_l, dv_o, dz])
        val[:4, self.ideal] = 0  # (B.13): an ideal source has no inner-loop or filter states
        if not T:
            return val
        t_dvo = (
            wb / _k(p.c_f) * (t_il - t_io - t_vo / _k(p.r_cf) - 1j * _k(p.c_f) * (t_wfr * v_o_ + omega_fr_ * t_vo))
        )  # (2.31)
        tan = np.stack([t_dphi, t_dgam, t_dil, t_dvo, t_dz])
        tan[:4, self.ideal] = 0
        return val, tan

    def _gated(self, d):
        d[:, ~self.in_service] = 0.0  # a tripped converter is blocked: its states freeze
        return d

    # ----------------------------------------------------------------- Block protocol
    def attach(self, br: Branches, next_node: int, n_bus: int) -> int:
        p = self.p
        if not p.lc_dynamic and np.any(self.ideal & ((p.r_vi != 0) | (p.l_vi != 0))):
            raise ModelError("an ideal-source GFr with a virtual impedance needs a dynamic L_c")
        if np.any(self.ideal & (self.wc > 0)):
            raise ModelError("a transient virtual impedance needs the GFr voltage loop (level full or static_cc)")
        self.terminal_nodes = np.arange(next_node, next_node + self.n)
        self.branches = br.add(
            self.names,
            self.terminal_nodes,
            p.bus,
            p.r_c,
            p.l_c,
            np.full(self.n, p.lc_dynamic),
            p.pcc_closed,
            "coupling",
        )
        return next_node + self.n

    def terminal_voltage(self, xb, i_br, t, ctx):
        return self.terminal_voltage_full(self.unpack(xb), i_br[self.branches])

    def frequency(self, xb, i_br):
        return self.algebraic(self.unpack(xb), i_br[self.branches])["omega"]

    # ---- tangent (forward-mode) versions for the exact linearisation: tangents have a last axis k
    def terminal_voltage_jvp(self, xb, dxb, i_br, di_br, t, ctx):
        b = self.branches
        return self.terminal_voltage_full_jvp(self.unpack(xb), self.unpack_jvp(dxb), i_br[b], di_br[b])

    def frequency_jvp(self, xb, dxb, i_br, di_br):
        b = self.branches
        a, da = self.algebraic_jvp(self.unpack(xb), self.unpack_jvp(dxb), i_br[b], di_br[b])
        return a["omega"], da["omega"]

    def derivatives_jvp(self, xb, dxb, v, dv, i_br, di_br, omega_com, domega_com, t, ctx):
        b = self.branches
        d, dd = self.derivatives_full_jvp(
            self.unpack(xb), self.unpack_jvp(dxb), i_br[b], di_br[b], omega_com, domega_com
        )
        return self.pack(d), dd[self.present]

    def measure_jvp(self, xb, dxb, v, dv, i_br, di_br, ctx):
        """(measure, tangent of freq, v, p_f, q_f, p, q, v_pcc, theta_pcc, theta_o, w_star, e_star);
        the breaker state ``pcc_closed`` has no tangent."""
        full, dfull = self.unpack(xb), self.unpack_jvp(dxb)
        b = self.branches
        a, da = self.algebraic_jvp(full, dfull, i_br[b], di_br[b])
        m = self.measure(xb, v, i_br, ctx)
        v_pcc, dv_pcc = _k(v[self.p.bus]), dv[self.p.bus]
        absv = lambda z, dz: (np.conj(z) * dz).real / np.abs(z)  # d|a| = Re(conj(a) da)/|a|
        dm = dict(
            freq=da["omega"],
            v=absv(_k(a["v_o"]), da["v_o"]),
            p_f=da["pf"],
            q_f=da["qf"],
            p=da["p"],
            q=da["q"],
            v_pcc=absv(v_pcc, dv_pcc),
            theta_pcc=(dv_pcc / v_pcc).imag,  # d angle(a) = Im(da / a)
            theta_o=(dv[self.terminal_nodes] / _k(v[self.terminal_nodes])).imag,
            w_star=dfull[R["w*"]].copy(),
            e_star=dfull[R["E*"]].copy(),
        )
        return m, dm

    def derivatives(self, xb, v, i_br, omega_com, t, ctx):
        return self.pack(self.derivatives_full(self.unpack(xb), i_br[self.branches], omega_com))

    def initial(self, pf, rot, i_br, ctx):
        i_o = pf.gfr_i_o * rot * self.p.pcc_closed
        i_br[self.branches] = i_o
        return self.pack(self.initial_full(pf.gfr_v_o * rot, i_o, pf.omega))

    def reference_rotation(self, pf: PowerFlowResult) -> complex:
        """Rotation that puts the first converter's own d-axis on the common d-axis (frame "device")."""
        p = self.p
        z_vi = 0.0 if self.wc[0] > 0 else p.r_vi[0] + 1j * p.l_vi[0]
        return np.exp(-1j * np.angle(pf.gfr_v_o[0] + z_vi * pf.gfr_i_o[0]))

    def measure(self, xb, v, i_br, ctx):
        """Per converter: omega, |v_o|, P_f, Q_f, p, q, |v_pcc|, the angles of v_pcc and of the
        converter's own voltage v_o (both in the common frame, so that a DG compares the two sides of
        its open PCC breaker directly, (6.6)), the breaker state and the set points."""
        full = self.unpack(xb)
        a = self.algebraic(full, i_br[self.branches])
        v_pcc = v[self.p.bus]
        return dict(
            freq=a["omega"],
            v=np.abs(a["v_o"]),
            p_f=a["pf"],
            q_f=a["qf"],
            p=a["p"],
            q=a["q"],
            v_pcc=np.abs(v_pcc),
            theta_pcc=np.angle(v_pcc),
            theta_o=np.angle(v[self.terminal_nodes]),  # v_o^c = v_o e^{j theta}, the terminal node
            pcc_closed=self.p.pcc_closed.copy(),
            w_star=full[R["w*"]].copy(),
            e_star=full[R["E*"]].copy(),
        )

    def set_setpoints(self, xb, omega_star=None, e_star=None):
        """Write omega*_i, E*_i [pu] (NaN keeps a value)."""
        full = self.unpack(xb)
        for row, val in (("w*", omega_star), ("E*", e_star)):
            if val is not None:
                val = np.broadcast_to(np.asarray(val, float), (self.n,))
                full[R[row]] = np.where(np.isnan(val), full[R[row]], val)
        return self.pack(full)

    # ----------------------------------------------------------------- initialisation (§A.3.1)
    def initial_full(self, v_o_c: np.ndarray, i_o_c: np.ndarray, omega: float = 1.0) -> np.ndarray:
        """Steady state at the power-flow frequency ``omega`` [pu] from the PF capacitor voltage and
        coupling current: our closed form of the block-wise initialisation of §A.3.1 (VFlexP's takes
        omega = 1)."""
        p = self.p
        full = np.zeros(self.present.shape)
        # Own d-axis on v_o + Z_VI i_o, so that v_o* has no q-component (Fig. 2.12: v*_oq = 0); a
        # washout virtual impedance has no drop in steady state.
        z_vi = np.where(self.wc > 0, 0.0, p.r_vi + 1j * omega * p.l_vi)
        e = v_o_c + z_vi * i_o_c
        theta = np.where(e == 0, p.theta_set, np.angle(e))  # a converter that is off keeps the angle it is given
        v_o, i_o = v_o_c * np.exp(-1j * theta), i_o_c * np.exp(-1j * theta)
        s = v_o * np.conj(i_o)
        i_l = i_o + v_o / p.r_cf + 1j * omega * p.c_f * v_o  # C_f at rest, (2.31)
        phi = (i_l - p.f_i * i_o - 1j * omega * p.c_f * v_o) / p.k_iv  # voltage PI output = i_l (Fig. 2.11)
        gam = (p.r_f * i_l + (~p.voltage_ff) * v_o) / p.k_ic  # current PI output = v_i, L_f at rest
        full[R["Pf"]], full[R["Qf"]] = s.real, s.imag
        full[R["theta"]] = theta + p.m_d * s.real
        full[R["w*"]] = omega + p.m_p * s.real  # droop (2.64a) at the power-flow frequency
        full[R["E*"]] = (v_o + z_vi * i_o).real + p.n_q * s.imag
        for name, val in (("PIvd", phi), ("PIid", gam), ("ild", i_l), ("vod", v_o), ("VIzd", i_o)):
            full[R[name]], full[R[name] + 1] = val.real, val.imag
        return full
