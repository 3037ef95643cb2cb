"""DC network and buck DC-DC converters (Tables A.2, A.7; the equations are our reconstruction, the
buck after SimplusGT's), pu on the DC bases, seconds.

    DC bus k:           (C_k/omega_b) dv_k/dt = i_buck - (A i_line)_k - G_k v_k - P_k/v_k - I_k
                                               - sum P_DC/v_k (interlinking GFls)
    DC line:            static i = (v_f - v_t)/R, or (L/omega_b) di/dt = v_f - v_t - R i (L > 0)
    DC loads:           "r" constant conductance sized at 1 pu (G = P), "p" constant power P/v,
                        "i" constant current
    buck:               (L/omega_b) di/dt = u - v - R i,  u = v + K_P (i* - i) + K_I zeta,
                        d zeta/dt = i* - i,  i* = P_ref / v

Every DC bus is a capacitor state (static DC buses are not supported). States: dc<id>/v per bus,
dc<from>-<to>/i per dynamic line, <buck>/i and <buck>/PIi (zeta) per buck converter. Exchange
with the GFl block through ``ctx``: ``publish`` writes ctx["v_dc"] from the states and
``derivatives`` reads ctx["gfl_dc"] = (DC bus index, P_DC) of the interlinking converters.
"""

from __future__ import annotations

import numpy as np

from gridswarm.errors import ModelError

from ..network import incidence
from ..system import Buck, DcNetwork
from .base import Block


class DcBlock(Block):
    kind = "dc"

    def __init__(self, dc: DcNetwork, buck: Buck | None, omega_b: float):
        if np.any(dc.bus_c <= 0):
            bad = dc.bus_ids[dc.bus_c <= 0].tolist()
            raise ModelError(
                f"DC bus(es) {bad} have zero capacitance; static DC buses are not supported, "
                "give every DC bus a capacitance c > 0"
            )
        if buck is not None and np.any(buck.k_i <= 0):
            raise ModelError("buck k_i must be > 0: its integrator holds R i at the operating point")
        self.dc, self.buck, self.omega_b = dc, buck, omega_b
        self.names = list(buck.names) if buck is not None else []
        nd = dc.n_bus
        self.A = incidence(dc.line_from, dc.line_to, nd)
        self.dyn = dc.line_l > 0
        kind = np.asarray(dc.load_kind)
        self.g = dc.bus_g + np.bincount(dc.load_bus[kind == "r"], dc.load_p[kind == "r"], nd)
        self.p_load = np.bincount(dc.load_bus[kind == "p"], dc.load_p[kind == "p"], nd)
        self.i_load = np.bincount(dc.load_bus[kind == "i"], dc.load_p[kind == "i"], nd)
        self.nb = buck.n if buck is not None else 0
        ids = dc.bus_ids
        self._names = (
            [f"dc{b}/v" for b in ids]
            + [f"dc{ids[f]}-{ids[t]}/i" for f, t in zip(dc.line_from[self.dyn], dc.line_to[self.dyn])]
            + [f"{b}/i" for b in self.names]
            + [f"{b}/PIi" for b in self.names]
        )

    def state_names(self) -> list[str]:
        return list(self._names)

    def _split(self, xb):
        nd, nl = self.dc.n_bus, int(self.dyn.sum())
        v = xb[:nd]
        i_dyn = xb[nd : nd + nl]
        i_b, zeta = xb[nd + nl : nd + nl + self.nb], xb[nd + nl + self.nb :]
        return v, i_dyn, i_b, zeta

    def _line_currents(self, v, i_dyn):
        dc = self.dc
        i = (v[dc.line_from] - v[dc.line_to]) / dc.line_r
        i[self.dyn] = i_dyn
        return i

    def publish(self, xb, v, i_br, t, ctx):
        ctx["v_dc"] = self._split(xb)[0].copy()

    def derivatives(self, xb, v, i_br, omega_com, t, ctx):
        dc, wb, nd = self.dc, self.omega_b, self.dc.n_bus
        vd, i_dyn, i_b, zeta = self._split(xb)
        bus, p_dc = ctx.get("gfl_dc", (np.zeros(0, int), np.zeros(0)))
        p_draw = self.p_load + np.bincount(bus, p_dc, nd)
        inj = -(self.A @ self._line_currents(vd, i_dyn)) - self.g * vd - p_draw / vd - self.i_load
        f, to, r = dc.line_from[self.dyn], dc.line_to[self.dyn], dc.line_r[self.dyn]
        di_line = wb / dc.line_l[self.dyn] * (vd[f] - vd[to] - r * i_dyn)
        di_b = err = np.zeros(0)
        bk = self.buck
        if bk is not None and self.nb:
            err = bk.p_ref / vd[bk.dc_bus] - i_b  # i* - i
            di_b = wb / bk.l * (bk.k_p * err + bk.k_i * zeta - bk.r * i_b)  # u - v - R i
            inj += np.bincount(bk.dc_bus, i_b, nd)
        return np.concatenate([wb / dc.bus_c * inj, di_line, di_b, err])

    # ---- tangents (forward mode, last axis k) for the exact linearisation
    def publish_jvp(self, xb, dxb, v, dv, i_br, di_br, t, ctx):
        self.publish(xb, v, i_br, t, ctx)
        ctx["dv_dc"] = self._split(dxb)[0].copy()

    def derivatives_jvp(self, xb, dxb, v, dv, i_br, di_br, omega_com, domega_com, t, ctx):
        dc, wb, nd = self.dc, self.omega_b, self.dc.n_bus
        k = dxb.shape[-1]
        K = lambda a: np.asarray(a)[:, None]
        f = self.derivatives(xb, v, i_br, omega_com, t, ctx)
        vd, i_dyn, i_b, zeta = self._split(xb)
        dvd, di_dyn, di_b, dzeta = self._split(dxb)
        bus, p_dc = ctx.get("gfl_dc", (np.zeros(0, int), np.zeros(0)))
        dp_dc = ctx.get("dgfl_dc", np.zeros((0, k)))
        p_draw = self.p_load + np.bincount(bus, p_dc, nd)
        dp_draw = np.zeros((nd, k))
        np.add.at(dp_draw, bus, dp_dc)
        # line currents: static i = (v_f - v_t)/R, dynamic ones are states
        dil = (dvd[dc.line_from] - dvd[dc.line_to]) / K(dc.line_r)
        dil[self.dyn] = di_dyn
        # inj = -(A i_line) - G v - P/v - I (the DC bus equation above), quotient rule on P/v
        dinj = -(self.A @ dil) - K(self.g) * dvd - (dp_draw / K(vd) - K(p_draw / vd**2) * dvd)
        fr, to, r = dc.line_from[self.dyn], dc.line_to[self.dyn], dc.line_r[self.dyn]
        # (L/omega_b) di/dt = v_f - v_t - R i
        ddi_line = wb / K(dc.line_l[self.dyn]) * (dvd[fr] - dvd[to] - K(r) * di_dyn)
        ddi_b = derr = np.zeros((0, k))
        bk = self.buck
        if bk is not None and self.nb:
            vb = vd[bk.dc_bus]
            derr = -K(bk.p_ref / vb**2) * dvd[bk.dc_bus] - di_b  # i* - i, i* = P_ref / v
            ddi_b = wb / K(bk.l) * (K(bk.k_p) * derr + K(bk.k_i) * dzeta - K(bk.r) * di_b)  # u - v - R i
            np.add.at(dinj, bk.dc_bus, di_b)
        return f, np.concatenate([wb / K(dc.bus_c) * dinj, ddi_line, ddi_b, derr])

    def measure_jvp(self, xb, dxb, v, dv, i_br, di_br, ctx):
        return self.measure(xb, v, i_br, ctx), {"v": self._split(dxb)[0].copy()}

    def initial(self, pf, rot, i_br, ctx):
        """PF DC voltages and line currents; buck i = P_ref / v, zeta = R i / K_I (its steady state)."""
        bk = self.buck
        i_b = bk.p_ref / pf.v_dc[bk.dc_bus] if bk is not None and self.nb else np.zeros(0)
        zeta = bk.r * i_b / bk.k_i if bk is not None and self.nb else np.zeros(0)
        return np.concatenate([pf.v_dc, pf.dc_i[self.dyn], i_b, zeta])

    def measure(self, xb, v, i_br, ctx):
        vd, i_dyn, i_b, _ = self._split(xb)
        out = {"v": vd.copy(), "i_line": self._line_currents(vd, i_dyn)}
        if self.buck is not None and self.nb:
            out.update(buck_i=i_b.copy(), buck_p=vd[self.buck.dc_bus] * i_b)
        return out
