"""Second-order synchronous generator: constant flux psi_f behind R_s + jL_s, pu, s. Table A.2
names the model (Y. Li & Gu 2024); its equations below are our reconstruction, which reproduces the
eigenvalues of Tables A.3-A.4.

Voltage type. Each machine owns an EMF node with e^c = j omega psi_f e^{j delta} (common frame)
and a stator branch (kind "stator", R_s + jL_s, from the EMF node to its bus) that the network
block integrates in the common frame. That is an exact change of variables of the rotor-frame
stator equation (L_s/omega_b) di/dt = e - v - R_s i - j omega L_s i: with i^c = i e^{j delta} and
d delta/dt = omega_b (omega - omega_com), the j omega L_s i term becomes j omega_com L_s i^c.

States per machine: theta (rotor angle delta; absent for the frame reference), omega, with
    2H d(omega)/dt = T_m - T_e - D (omega - 1),  T_e = Re(e conj(i)) / omega  (= psi_f i_q)
    d(delta)/dt = omega_b (omega - omega_com).
psi_f and T_m are operating-point constants taken from the power flow when the model is built.
"""

from __future__ import annotations

import numpy as np

from ..network import Branches
from ..powerflow import PowerFlowResult
from ..system import SyncGen
from .base import Block


class SgBlock(Block):
    kind = "sg"

    def __init__(self, p: SyncGen, omega_b: float, frame_reference: bool):
        self.p, self.omega_b, self.n, self.names = p, omega_b, p.n, list(p.names)
        self.has_theta = np.ones(self.n, bool)
        self.has_theta[0] = not frame_reference  # the first machine's rotor defines the common frame
        self.psi_f = np.full(self.n, np.nan)  # set by ``operating_point``
        self.t_m = np.full(self.n, np.nan)

    # ----------------------------------------------------------------- layout
    def state_names(self) -> list[str]:
        th = [f"{self.names[i]}/theta" for i in np.flatnonzero(self.has_theta)]
        return th + [f"{nm}/omega" for nm in self.names]

    def _split(self, xb):
        """(delta, omega) of every machine from the block states."""
        nt = int(self.has_theta.sum())
        delta = np.zeros(self.n)
        delta[self.has_theta] = xb[:nt]
        return delta, xb[nt:]

    def attach(self, br: Branches, next_node: int, n_bus: int) -> int:
        self.terminal_nodes = np.arange(next_node, next_node + self.n)
        self.branches = br.add(
            self.names,
            self.terminal_nodes,
            self.p.bus,
            self.p.r_s,
            self.p.l_s,
            np.ones(self.n, bool),
            np.ones(self.n, bool),
            "stator",
        )
        return next_node + self.n

    # ----------------------------------------------------------------- equations
    def _emf(self, delta, omega):
        return 1j * omega * self.psi_f * np.exp(1j * delta)  # e^c = j omega psi_f e^{j delta}

    def terminal_voltage(self, xb, i_br, t, ctx):
        return self._emf(*self._split(xb))

    def frequency(self, xb, i_br):
        return self._split(xb)[1]

    def derivatives(self, xb, v, i_br, omega_com, t, ctx):
        p = self.p
        delta, omega = self._split(xb)
        t_e = (self._emf(delta, omega) * np.conj(i_br[self.branches])).real / omega
        d_omega = (self.t_m - t_e - p.d * (omega - 1.0)) / (2.0 * p.h)
        d_delta = self.omega_b * (omega - omega_com)
        return np.concatenate([d_delta[self.has_theta], d_omega])

    # ---- tangents (forward mode, last axis k) for the exact linearisation
    def _split_jvp(self, dxb):
        nt = int(self.has_theta.sum())
        ddelta = np.zeros((self.n, dxb.shape[-1]))
        ddelta[self.has_theta] = dxb[:nt]
        return ddelta, dxb[nt:]

    def _emf_jvp(self, delta, omega, ddelta, domega):
        e = self._emf(delta, omega)
        # e = j omega psi_f e^{j delta}: de = j psi_f e^{j delta} domega + j e ddelta
        return e, 1j * (self.psi_f * np.exp(1j * delta))[:, None] * domega + 1j * e[:, None] * ddelta

    def terminal_voltage_jvp(self, xb, dxb, i_br, di_br, t, ctx):
        return self._emf_jvp(*self._split(xb), *self._split_jvp(dxb))

    def frequency_jvp(self, xb, dxb, i_br, di_br):
        return self._split(xb)[1], self._split_jvp(dxb)[1]

    def derivatives_jvp(self, xb, dxb, v, dv, i_br, di_br, omega_com, domega_com, t, ctx):
        p = self.p
        f = self.derivatives(xb, v, i_br, omega_com, t, ctx)
        delta, omega = self._split(xb)
        ddelta, domega = self._split_jvp(dxb)
        e, de = self._emf_jvp(delta, omega, ddelta, domega)
        i, di = i_br[self.branches], di_br[self.branches]
        t_e = (e * np.conj(i)).real / omega
        # T_e = Re(e conj(i)) / omega (quotient and product rules)
        dt_e = ((de * np.conj(i)[:, None] + e[:, None] * np.conj(di)).real - t_e[:, None] * domega) / omega[:, None]
        # 2H d(omega)/dt = T_m - T_e - D (omega - 1)
        dd_omega = (-dt_e - p.d[:, None] * domega) / (2.0 * p.h[:, None])
        # d(delta)/dt = omega_b (omega - omega_com)
        dd_delta = self.omega_b * (domega - np.asarray(domega_com)[None, :])
        return f, np.concatenate([dd_delta[self.has_theta], dd_omega])

    def measure_jvp(self, xb, dxb, v, dv, i_br, di_br, ctx):
        vb, dvb = v[self.p.bus], dv[self.p.bus]
        i, di = i_br[self.branches], di_br[self.branches]
        ds = dvb * np.conj(i)[:, None] + vb[:, None] * np.conj(di)  # s = v conj(i)
        return self.measure(xb, v, i_br, ctx), {
            "freq": self._split_jvp(dxb)[1].copy(),
            "p": ds.real,
            "q": ds.imag,
            "v": (np.conj(vb)[:, None] * dvb).real / np.abs(vb)[:, None],
        }

    # ----------------------------------------------------------------- initialisation and output
    def _e0(self, pf, rot=1.0):
        """EMF at the power-flow point, e0 = v + (R_s + jL_s) i, i = conj(S / v) (omega = 1 pu)."""
        p = self.p
        v = pf.v_bus[p.bus] * rot
        i = np.conj((pf.sg_p + 1j * pf.sg_q) / v)
        return v + (p.r_s + 1j * p.l_s) * i, i

    def reference_rotation(self, pf: PowerFlowResult) -> complex:
        """Rotation by -delta_0 of the first machine, so that its EMF lies on the common q-axis."""
        return np.exp(-1j * (np.angle(self._e0(pf)[0][0]) - np.pi / 2))

    def operating_point(self, pf: PowerFlowResult) -> None:
        e0, i = self._e0(pf)
        self.psi_f = np.abs(e0)
        self.t_m = (e0 * np.conj(i)).real  # T_m = T_e at omega = 1 (both invariant to the frame rotation)

    def initial(self, pf, rot, i_br, ctx):
        e0, i = self._e0(pf, rot)
        i_br[self.branches] = i
        delta = np.angle(e0) - np.pi / 2
        return np.concatenate([delta[self.has_theta], np.ones(self.n)])

    def measure(self, xb, v, i_br, ctx):
        s = v[self.p.bus] * np.conj(i_br[self.branches])
        return {"freq": self._split(xb)[1].copy(), "p": s.real, "q": s.imag, "v": np.abs(v[self.p.bus])}
