"""Grid-following VSC / interlinking converter (spec 02a 9, spec A 6.2-6.3), pu, seconds.

Current type: it injects i e^{j delta} into its bus (common frame). Quantities without superscript
are in the converter's PLL frame (angle delta, speed omega_PLL); v_o = v_bus^c e^{-j delta}.

    PLL (02a 9.2):       dx_PLL/dt = K_I,PLL v_oq,  omega_PLL = x_PLL + K_P,PLL v_oq,
                         d delta/dt = omega_b (omega_PLL - omega_com)
    power control (A.8)-(A.9):  i* = (P_ref - j Q_ref) v_o / |v_o|^2   (v_o conj(i*) = P_ref + jQ_ref)
    current PI (02a 9.4): d gamma/dt = i* - i,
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

from plant.devices.base import Block
from plant.powerflow import converter_loss
from plant.system import GFl

ROWS = ("theta", "PLL", "PIid", "PIiq", "id", "iq", "PIdc")
R = {name: k for k, name in enumerate(ROWS)}


def _c(full, name):
    return full[R[name]] + 1j * full[R[name] + 1]


class GflBlock(Block):
    kind = "gfl"

    def __init__(self, p: GFl, omega_b: float):
        if np.any(p.k_ic <= 0):
            raise ValueError("GFl k_ic must be > 0: its current integrator holds the operating point")
        self.dc_pi = (p.k_i_dc > 0) & (p.dc_bus >= 0)
        if np.any((p.k_p_dc > 0) & ~self.dc_pi):
            raise ValueError("GFl with k_p_dc > 0 needs k_i_dc > 0 and a DC bus (A.10 is a PI)")
        self.p, self.omega_b, self.n, self.names = p, omega_b, p.n, list(p.names)
        self.injection_buses = p.bus.copy()
        self.present = np.ones((len(ROWS), self.n), bool)
        self.present[R["PIdc"]] = self.dc_pi
        self.ic = np.flatnonzero(p.dc_bus >= 0)  # interlinking converters
        self.template = np.zeros((len(ROWS), self.n))

    # ----------------------------------------------------------------- layout
    def state_names(self) -> list[str]:
        return [f"{self.names[i]}/{ROWS[k]}" for k, i in zip(*np.nonzero(self.present))]

    @property
    def n_states(self) -> int:
        return int(self.present.sum())

    def unpack(self, xb):
        full = self.template.copy()
        full[self.present] = xb
        return full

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
        """Spec A 6.2: PLL on the bus voltage (v_oq = 0), x_PLL = omega, i = conj(S / v_o),
        K_IC gamma = R_f i [+ v_o without feed-forward], K_I,DC z = PF P_AC."""
        p = self.p
        v_c = pf.v_bus[p.bus] * rot
        v_o = np.abs(v_c)
        i = (pf.gfl_p - 1j * pf.gfl_q) / v_o * p.closed
        gam = (p.r_f * i + (~p.voltage_ff) * v_o) / p.k_ic
        full = self.template.copy()
        full[R["theta"]], full[R["PLL"]] = np.angle(v_c), pf.omega
        full[R["PIid"]], full[R["PIiq"]] = gam.real, gam.imag
        full[R["id"]], full[R["iq"]] = i.real, i.imag
        full[R["PIdc"]] = np.divide(pf.gfl_p, p.k_i_dc, out=np.zeros(self.n), where=self.dc_pi)
        return full[self.present]

    def measure(self, xb, v, i_br, ctx):
        a = self.algebraic(self.unpack(xb), v, None)
        return {"freq": a["omega"], "p": a["s"].real, "q": a["s"].imag, "v": np.abs(a["v_o"]), "p_dc": a["p_dc"]}
