"""Grid-following VSC / interlinking converter (§2.4, Figs. 2.6-2.9; §A.7, (A.6)-(A.10)), pu, seconds.

Current type: it injects i e^{j delta} into its bus (common frame). Quantities without superscript
are in the converter's PLL frame (angle delta, speed omega_PLL); v_o = v_bus^c e^{-j delta}.

    PLL (Fig. 2.7):      dx_PLL/dt = K_I,PLL v_oq,  omega_PLL = x_PLL + K_P,PLL v_oq,
                         d delta/dt = omega_b (omega_PLL - omega_com)
    power control (A.8)-(A.9):  i* = (P_ref - j Q_ref) v_o / |v_o|^2   (v_o conj(i*) = P_ref + jQ_ref)
    current PI (Fig. 2.9): d gamma/dt = i* - i,
                         v_i = K_PC (i* - i) + K_IC gamma + j omega_PLL L_f i [+ v_o]
    L filter (2.30):     (L_f/omega_b) di/dt = v_i - v_o - R_f i - j omega_PLL L_f i
    DC side (A.6):       P_AC = Re(v_o conj(i)),  P_DC = P_AC + alpha + beta |P_AC| + gamma P_AC^2
    DC-voltage PI (A.10): dz/dt = v_DC - v_DC^ref,  P_ref = K_P,DC (v_DC - v_DC^ref) + K_I,DC z
                         (present when k_i_dc > 0 and the converter has a DC bus, as in the PF)

States per converter: theta (delta), PLL (x_PLL), PIid, PIiq (gamma), id, iq, and PIdc (z) for DC-
voltage controllers. Exchange with the DC block through ``ctx``: ``publish`` writes
ctx["gfl_dc"] = (DC bus index, P_DC) of the interlinking converters; ``derivatives`` reads
ctx["v_dc"] (DC-bus voltages, written by DcBlock.publish from its states), so block order does not
matter. A converter with ``closed`` False is blocked: no injection, no DC power, frozen states.
"""

from __future__ import annotations

import numpy as np

from gridswarm.errors import ModelError

from ..powerflow import _loss_slope, converter_loss
from ..system import GFl
from .base import RowBlock

ROWS = ("theta", "PLL", "PIid", "PIiq", "id", "iq", "PIdc")
R = {name: k for k, name in enumerate(ROWS)}


def _c(full, name):
    return full[R[name]] + 1j * full[R[name] + 1]


class GflBlock(RowBlock):
    kind = "gfl"
    rows = ROWS

    def __init__(self, p: GFl, omega_b: float):
        if np.any(p.k_ic <= 0):
            raise ModelError("GFl k_ic must be > 0: its current integrator holds the operating point")
        self.dc_pi = (p.k_i_dc > 0) & (p.dc_bus >= 0)
        if np.any((p.k_p_dc > 0) & ~self.dc_pi):
            raise ModelError("GFl with k_p_dc > 0 needs k_i_dc > 0 and a DC bus (A.10 is a PI)")
        self.p, self.omega_b, self.n, self.names = p, omega_b, p.n, list(p.names)
        self.injection_buses = p.bus.copy()
        self.present = np.ones((len(ROWS), self.n), bool)
        self.present[R["PIdc"]] = self.dc_pi
        self.ic = np.flatnonzero(p.dc_bus >= 0)  # interlinking converters

    # ----------------------------------------------------------------- equations
    def algebraic(self, full, v, v_dc):
        """PLL-frame PCC voltage, omega_PLL, current reference, AC and DC-side power."""
        p = self.p
        v_o = v[p.bus] * np.exp(-1j * full[R["theta"]])
        omega = full[R["PLL"]] + p.k_p_pll * v_o.imag
        p_ref = p.p_ref.astype(float)
        if v_dc is not None:
            e_dc = v_dc[p.dc_bus] - p.v_dc_ref
            p_ref = np.where(self.dc_pi, p.k_p_dc * e_dc + p.k_i_dc * full[R["PIdc"]], p_ref)
        i = _c(full, "id")
        i_ref = (p_ref - 1j * p.q_ref) * v_o / np.abs(v_o) ** 2  # (A.8)-(A.9)
        s = v_o * np.conj(i) * p.closed
        p_dc = (s.real + converter_loss(s.real, p.loss_a, p.loss_b, p.loss_c)) * p.closed  # (A.6)
        return {"v_o": v_o, "omega": omega, "i": i, "i_ref": i_ref, "s": s, "p_dc": p_dc}

    def derivatives_full(self, full, v, omega_com, v_dc):
        p, wb = self.p, self.omega_b
        a = self.algebraic(full, v, v_dc)
        v_o, w, i, err = a["v_o"], a["omega"], a["i"], a["i_ref"] - a["i"]
        v_i = p.k_pc * err + p.k_ic * _c(full, "PIid") + 1j * w * p.l_f * i + p.voltage_ff * v_o
        di = wb / p.l_f * (v_i - v_o - p.r_f * i - 1j * w * p.l_f * i)
        d = np.zeros_like(full)
        d[R["theta"]] = wb * (w - omega_com)
        d[R["PLL"]] = p.k_i_pll * v_o.imag
        d[R["PIid"]], d[R["PIiq"]] = err.real, err.imag
        d[R["id"]], d[R["iq"]] = di.real, di.imag
        if v_dc is not None:
            d[R["PIdc"]] = v_dc[p.dc_bus] - p.v_dc_ref
        d[:, ~p.closed] = 0.0
        return d

    # ---- tangents (forward mode, last axis k) for the exact linearisation
    def algebraic_jvp(self, full, dfull, v, dv, v_dc, dv_dc):
        """``algebraic`` and its tangent (same keys, (n, k))."""
        p = self.p
        K = lambda a: np.asarray(a)[:, None]
        a = self.algebraic(full, v, v_dc)
        da = {}
        v_o, th = K(a["v_o"]), full[R["theta"]]
        # v_o = v_bus e^{-j delta}
        da["v_o"] = dv[p.bus] * K(np.exp(-1j * th)) - 1j * v_o * dfull[R["theta"]]
        # omega_PLL = x_PLL + K_P,PLL v_oq
        da["omega"] = dfull[R["PLL"]] + K(p.k_p_pll) * da["v_o"].imag
        p_ref = p.p_ref.astype(float)
        dp_ref = np.zeros_like(da["omega"])
        if v_dc is not None:
            e_dc = v_dc[p.dc_bus] - p.v_dc_ref
            p_ref = np.where(self.dc_pi, p.k_p_dc * e_dc + p.k_i_dc * full[R["PIdc"]], p_ref)
            # P_ref = K_P,DC (v_DC - v_DC^ref) + K_I,DC z  (A.10)
            dp_ref = np.where(K(self.dc_pi), K(p.k_p_dc) * dv_dc[p.dc_bus] + K(p.k_i_dc) * dfull[R["PIdc"]], 0.0)
        da["i"] = _c(dfull, "id")
        # i* = (P_ref - j Q_ref) v_o / |v_o|^2  (A.8)-(A.9), quotient rule
        c = K(p_ref - 1j * p.q_ref)
        m2 = np.abs(v_o) ** 2
        dm2 = 2.0 * (np.conj(v_o) * da["v_o"]).real
        da["i_ref"] = (dp_ref * v_o + c * da["v_o"]) / m2 - c * v_o * dm2 / m2**2
        # s = v_o conj(i)
        ds = (da["v_o"] * K(np.conj(a["i"])) + v_o * np.conj(da["i"])) * K(p.closed)
        da["s"] = ds
        # P_DC = P_AC + a + b |P_AC| + c P_AC^2  (A.6)
        pac = a["s"].real
        da["p_dc"] = ds.real * K(1.0 + _loss_slope(pac, p.loss_b, p.loss_c)) * K(p.closed)
        return a, da

    def injection_jvp(self, xb, dxb, t, ctx):
        full, dfull = self.unpack(xb), self.unpack_jvp(dxb)
        rot = np.exp(1j * full[R["theta"]])[:, None]
        # i^c = i e^{j delta}: di^c = (di + j i ddelta) e^{j delta}
        tan = (_c(dfull, "id") + 1j * _c(full, "id")[:, None] * dfull[R["theta"]]) * rot * self.p.closed[:, None]
        return self.injection(xb, t, ctx), tan

    def publish_jvp(self, xb, dxb, v, dv, i_br, di_br, t, ctx):
        self.publish(xb, v, i_br, t, ctx)
        _, da = self.algebraic_jvp(self.unpack(xb), self.unpack_jvp(dxb), v, dv, None, None)
        ctx["dgfl_dc"] = da["p_dc"][self.ic]

    def derivatives_jvp(self, xb, dxb, v, dv, i_br, di_br, omega_com, domega_com, t, ctx):
        p, wb = self.p, self.omega_b
        K = lambda a: np.asarray(a)[:, None]
        full, dfull = self.unpack(xb), self.unpack_jvp(dxb)
        v_dc, dv_dc = ctx.get("v_dc"), ctx.get("dv_dc")
        d = self.derivatives_full(full, v, omega_com, v_dc)
        a, da = self.algebraic_jvp(full, dfull, v, dv, v_dc, dv_dc)
        w, i = K(a["omega"]), K(a["i"])
        dw, di, dv_o = da["omega"], da["i"], da["v_o"]
        derr = da["i_ref"] - da["i"]  # i* - i
        # v_i = K_PC (i* - i) + K_IC gamma + j omega_PLL L_f i + [v_o]
        dv_i = (
            K(p.k_pc) * derr
            + K(p.k_ic) * _c(dfull, "PIid")
            + 1j * K(p.l_f) * (dw * i + w * di)
            + K(p.voltage_ff) * dv_o
        )
        # (L_f/omega_b) di/dt = v_i - v_o - R_f i - j omega_PLL L_f i  (2.30)
        ddi = wb / K(p.l_f) * (dv_i - dv_o - K(p.r_f) * di - 1j * K(p.l_f) * (dw * i + w * di))
        dd = np.zeros(dfull.shape)
        dd[R["theta"]] = wb * (dw - np.asarray(domega_com)[None, :])  # d delta/dt = omega_b (omega_PLL - omega_com)
        dd[R["PLL"]] = K(p.k_i_pll) * dv_o.imag  # dx_PLL/dt = K_I,PLL v_oq
        dd[R["PIid"]], dd[R["PIiq"]] = derr.real, derr.imag
        dd[R["id"]], dd[R["iq"]] = ddi.real, ddi.imag
        if v_dc is not None:
            dd[R["PIdc"]] = dv_dc[p.dc_bus]  # dz/dt = v_DC - v_DC^ref
        dd[:, ~p.closed] = 0.0
        return d[self.present], dd[self.present]

    def measure_jvp(self, xb, dxb, v, dv, i_br, di_br, ctx):
        a, da = self.algebraic_jvp(self.unpack(xb), self.unpack_jvp(dxb), v, dv, None, None)
        v_o = a["v_o"][:, None]
        return self.measure(xb, v, i_br, ctx), {
            "freq": da["omega"],
            "p": da["s"].real,
            "q": da["s"].imag,
            "v": (np.conj(v_o) * da["v_o"]).real / np.abs(v_o),
            "p_dc": da["p_dc"],
        }

    # ----------------------------------------------------------------- Block protocol
    def injection(self, xb, t, ctx):
        full = self.unpack(xb)
        return _c(full, "id") * np.exp(1j * full[R["theta"]]) * self.p.closed

    def publish(self, xb, v, i_br, t, ctx):
        p_dc = self.algebraic(self.unpack(xb), v, None)["p_dc"]
        ctx["gfl_dc"] = (self.p.dc_bus[self.ic], p_dc[self.ic])

    def derivatives(self, xb, v, i_br, omega_com, t, ctx):
        d = self.derivatives_full(self.unpack(xb), v, omega_com, ctx.get("v_dc"))
        return d[self.present]

    def initial(self, pf, rot, i_br, ctx):
        """The closed-form steady state (§A.3.1): PLL on the bus voltage (v_oq = 0), x_PLL = omega, i = conj(S / v_o),
        K_IC gamma = R_f i [+ v_o without feed-forward], K_I,DC z = PF P_AC."""
        p = self.p
        v_c = pf.v_bus[p.bus] * rot
        v_o = np.abs(v_c)
        i = (pf.gfl_p - 1j * pf.gfl_q) / v_o * p.closed
        gam = (p.r_f * i + (~p.voltage_ff) * v_o) / p.k_ic
        full = np.zeros(self.present.shape)
        full[R["theta"]], full[R["PLL"]] = np.angle(v_c), pf.omega
        full[R["PIid"]], full[R["PIiq"]] = gam.real, gam.imag
        full[R["id"]], full[R["iq"]] = i.real, i.imag
        full[R["PIdc"]] = np.divide(pf.gfl_p, p.k_i_dc, out=np.zeros(self.n), where=self.dc_pi)
        return full[self.present]

    def measure(self, xb, v, i_br, ctx):
        a = self.algebraic(self.unpack(xb), v, None)
        return {"freq": a["omega"], "p": a["s"].real, "q": a["s"].imag, "v": np.abs(a["v_o"]), "p_dc": a["p_dc"]}
