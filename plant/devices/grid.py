"""The main grid: a stiff source v_g e^{j omega_b (f_g - 1) t} behind R_g + jX_g (§4.2.1).

Its branch is switched by the main-grid PCC breaker. No states; the source phasor turns in the
common frame when the grid frequency differs from 1 pu.
"""

from __future__ import annotations

import numpy as np

from gridswarm.errors import ModelError

from ..network import Branches
from ..system import MainGrid
from .base import Block


class GridBlock(Block):
    kind = "grid"

    def __init__(self, p: MainGrid, omega_b: float):
        self.p, self.omega_b, self.names, self.n = p, omega_b, list(p.names), p.n

    def attach(self, br: Branches, next_node: int, n_bus: int) -> int:
        self.terminal_nodes = np.arange(next_node, next_node + self.n)
        if np.any((self.p.r <= 0) & (self.p.x <= 0)):
            raise ModelError("a main grid needs a non-zero source impedance (r or x)")
        # A purely resistive source impedance is a static branch (no inductor state).
        self.branches = br.add(
            self.names, self.terminal_nodes, self.p.bus, self.p.r, self.p.x, self.p.x > 0, self.p.closed, "grid"
        )
        return next_node + self.n

    def source(self, t: float) -> np.ndarray:
        return self.p.v * np.exp(1j * (self.p.theta + self.omega_b * (self.p.f_pu - 1.0) * t))

    def terminal_voltage(self, xb, i_br, t, ctx):
        return self.source(t)

    def frequency(self, xb, i_br):
        return self.p.f_pu.astype(float)

    # ---- tangents (forward mode, last axis k): the source is independent of the states
    def terminal_voltage_jvp(self, xb, dxb, i_br, di_br, t, ctx):
        return self.source(t), np.zeros((self.n, di_br.shape[-1]), complex)

    def frequency_jvp(self, xb, dxb, i_br, di_br):
        return self.frequency(xb, i_br), np.zeros((self.n, di_br.shape[-1]))

    def derivatives_jvp(self, xb, dxb, v, dv, i_br, di_br, omega_com, domega_com, t, ctx):
        return np.zeros(0), np.zeros((0, di_br.shape[-1]))

    def measure_jvp(self, xb, dxb, v, dv, i_br, di_br, ctx):
        i, di = i_br[self.branches], di_br[self.branches]
        vb, dvb = v[self.p.bus], dv[self.p.bus]
        ds = dvb * np.conj(i)[:, None] + vb[:, None] * np.conj(di)  # s = v conj(i)
        return self.measure(xb, v, i_br, ctx), dict(
            p=ds.real,
            q=ds.imag,
            v_pcc=(np.conj(vb)[:, None] * dvb).real / np.abs(vb)[:, None],
            theta_pcc=(dvb / vb[:, None]).imag,
        )

    def initial(self, pf, rot, i_br, ctx):
        v_b = pf.v_bus[self.p.bus]
        i_br[self.branches] = (self.source(0.0) - v_b) / (self.p.r + 1j * self.p.x) * self.p.closed * rot
        return np.zeros(0)

    def measure(self, xb, v, i_br, ctx):
        i = i_br[self.branches]
        s = v[self.p.bus] * np.conj(i)
        return dict(p=s.real, q=s.imag, v_pcc=np.abs(v[self.p.bus]), theta_pcc=np.angle(v[self.p.bus]))
