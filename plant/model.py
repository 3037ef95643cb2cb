"""The plant as one semi-explicit model: the right-hand side x' = f(t, x) the solvers call, its
exact Jacobian and the measurements.

``Model(system)`` solves the power flow and assembles the plant (plant/assembly.py: branches,
nodes, device blocks, state layout); algebraic bus voltages are eliminated inside ``rhs`` by the
exact-KCL solve of ``BusAlgebra`` (plant/network.py), so every integrator, scipy's included, sees an
ODE. The state vector is real: complex d-q quantities are stored as consecutive (d, q) pairs.
Units: pu, seconds.

The other jobs live beside it: the initial state in plant/initial.py, events as typed values in
plant/events.py, the state-space linearisation in plant/linear/statespace.py. The set-point
interface of later issues acts through ``set_setpoints`` (omega*_i, E*_i) and ``measurements``
(per converter: omega, |v_o|, P_f, Q_f, |v_pcc|, PCC phase, own-voltage phase, PCC breaker).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from gridswarm.errors import ModelError

from . import events, initial, powerflow
from .assembly import Assembly, pairs
from .network import BusAlgebra, incidence
from .system import System


def fd_jacobian(
    rhs: Callable[[float, np.ndarray], np.ndarray],
    t: float,
    x: np.ndarray,
    central: bool = True,
    step: float | None = None,
) -> np.ndarray:
    """Dense finite-difference Jacobian of rhs(t, x), increments 1e-6 max(1, |x_k|) (central) or
    1e-7 max(1, |x_k|) (forward), or ``step`` max(1, |x_k|): for Newton iterations and tests, not
    for the analysis (which uses the exact ``Model.jacobian``)."""
    n = x.size
    J = np.empty((n, n))
    f0 = None if central else rhs(t, x)
    for k in range(n):
        d = (step if step is not None else 1e-6 if central else 1e-7) * max(1.0, abs(x[k]))
        xp = x.copy()
        xp[k] += d
        if central:
            xm = x.copy()
            xm[k] -= d
            J[:, k] = (rhs(t, xp) - rhs(t, xm)) / (2 * d)
        else:
            J[:, k] = (rhs(t, xp) - f0) / d
    return J


class Network(NamedTuple):
    """The algebraic network as it is now (after the events so far)."""

    alg: BusAlgebra
    dyn_pos: np.ndarray  # position of each of alg's dynamic branches among the branch states
    incidence: sp.csr_matrix  # nodes x closed branches
    closed: np.ndarray  # indices of the closed branches


class Model(Assembly):
    """The microgrid DAE of a ``System`` with its algebraic part solved inside ``rhs``."""

    _net: Network | None

    def __init__(self, system: System, pf: powerflow.PowerFlowResult | None = None):
        pf = pf if pf is not None else powerflow.solve(system)
        if not pf.converged:
            raise ModelError(f"{system.name}: the power flow did not converge")
        super().__init__(system, pf)
        self.network_changed()

    def fresh(self) -> Model:
        """A new model of the system as given (events mutate a model), reusing the power flow."""
        return Model(self.given, self.pf)

    # ------------------------------------------------------------------ the algebraic network
    def network_changed(self) -> None:
        """Mark the algebraic network stale after a topology or impedance change; it is refactored
        when next needed (the EMT and reduced solvers keep matrices of their own)."""
        self._net = None

    def network(self) -> Network:
        """The algebraic network as it is now, factored on first use after a change."""
        if self._net is None:
            alg = BusAlgebra(
                self.br,
                self.n_nodes,
                self.n_bus,
                self.bus_g,
                self.bus_c,
                self.omega_b,
                injection_buses=self.injection_buses,
            )
            closed = np.flatnonzero(self.br.closed)
            self._net = Network(
                alg,
                np.searchsorted(self.layout.branch_states, alg.dyn),
                incidence(self.br.frm[closed], self.br.to[closed], self.n_nodes),
                closed,
            )
        return self._net

    @property
    def alg(self) -> BusAlgebra:
        return self.network()[0]

    # ------------------------------------------------------------------ evaluation
    def network_solution(
        self, t: float, x: np.ndarray, ctx: dict | None = None, bus_injection: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """Node voltages and branch currents (complex, common frame, pu) for the state x, and the
        common-frame speed omega_com [pu]. ``bus_injection``: an extra constant current injection
        into each AC bus (complex, pu; zero by default), an input of ``plant.linear.linearize``."""
        L = self.layout
        ctx = {} if ctx is None else ctx
        d, q = pairs(L.branch_slice)
        i_br = np.zeros(self.br.n, complex)
        i_br[L.branch_states] = x[d] + 1j * x[q]
        v = np.zeros(self.n_nodes, complex)
        cd, cq = pairs(L.buscap_slice)
        v[L.buscap_nodes] = x[cd] + 1j * x[cq]
        inj = np.zeros(self.n_nodes, complex)
        for b, sl in zip(self.blocks, L.block_slices):
            if b.terminal_nodes.size:
                v[b.terminal_nodes] = b.terminal_voltage(x[sl], i_br, t, ctx)
            if b.injection_buses.size:
                np.add.at(inj, b.injection_buses, b.injection(x[sl], t, ctx))
        if bus_injection is not None:
            inj[: self.n_bus] += bus_injection
        w_com = 1.0
        if self.frame_ref is not None:
            w_com = float(self.frame_ref.frequency(self.block_states(x, self.frame_ref), i_br)[0])
        # Current-type injections sit on capacitor or index-1 buses, so their derivative is not needed.
        self.alg.solve(v, i_br[self.alg.dyn], inj, np.zeros(self.n_nodes, complex), w_com)
        i_br[self.alg.sta] = self.alg.static_currents(v)
        ctx["inj"] = inj
        return v, i_br, w_com

    def rhs(self, t: float, x: np.ndarray, bus_injection: np.ndarray | None = None) -> np.ndarray:
        """dx/dt [pu/s; rad/s for angles]."""
        L = self.layout
        x = np.ascontiguousarray(x)
        ctx: dict = {}
        v, i_br, w_com = self.network_solution(t, x, ctx, bus_injection)
        dx = np.zeros_like(x)
        di = np.zeros(L.branch_states.size, complex)
        alg, dyn_pos, A_closed, closed = self.network()
        di[dyn_pos] = alg.dynamic_derivative(v, i_br[alg.dyn], w_com)
        d, q = pairs(L.branch_slice)
        dx[d], dx[q] = di.real, di.imag
        if L.buscap_nodes.size:
            # (2.31): (C/omega_b) dv/dt = i_in - G v - j omega_com C v, i_in = inj - (A i) over closed branches
            cb = L.buscap_nodes
            i_in = ctx["inj"][cb] - (A_closed @ i_br[closed])[cb]
            dv = self.omega_b / self.bus_c[cb] * (i_in - self.bus_g[cb] * v[cb] - 1j * w_com * self.bus_c[cb] * v[cb])
            cd, cq = pairs(L.buscap_slice)
            dx[cd], dx[cq] = dv.real, dv.imag
        for b, sl in zip(self.blocks, L.block_slices):
            b.publish(x[sl], v, i_br, t, ctx)
        for b, sl in zip(self.blocks, L.block_slices):
            dx[sl] = b.derivatives(x[sl], v, i_br, w_com, t, ctx)
        return dx

    def measurements(self, t: float, x: np.ndarray) -> dict[str, np.ndarray]:
        """Per GFr, in case order: frequency omega [pu], |v_o| [pu], filtered P, Q [pu],
        instantaneous p, q [pu], |v_pcc| [pu], PCC voltage angle ``theta_pcc`` [rad] against a 1 pu
        reference turning with the common frame, the angle ``theta_o`` [rad] of the converter's own
        voltage v_o in that same frame, ``pcc_closed`` (bool, its PCC breaker), and the set points
        omega*, E* [pu]. Other blocks' outputs come prefixed with their kind (e.g. "grid.p")."""
        ctx: dict = {}
        v, i_br, _ = self.network_solution(t, x, ctx)
        out: dict[str, np.ndarray] = {}
        for b, sl in zip(self.blocks, self.layout.block_slices):
            m = b.measure(x[sl], v, i_br, ctx)
            out.update(m if b is self.gfr else {f"{b.kind}.{k}": val for k, val in m.items()})
        return out

    # ------------------------------------------------------------------ exact Jacobian (§A.3.2)
    def _check_jvp(self) -> None:
        for b in self.blocks:
            if not b.has_tangents():
                raise b._no_tangent()

    def network_solution_jvp(
        self,
        t: float,
        x: np.ndarray,
        dx: np.ndarray,
        ctx: dict | None = None,
        bus_injection: np.ndarray | None = None,
        dbus_injection: np.ndarray | None = None,
        dadm: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, np.ndarray]:
        """``network_solution`` and its tangent for the k seed directions ``dx`` (n, k) (and optional
        tangent bus injections ``dbus_injection`` (n_bus, k), complex, and relative branch admittance
        tangents ``dadm`` (n_branches, k)): (v, dv, i_br, di_br, w_com, dw_com)."""
        self._check_jvp()
        L = self.layout
        ctx = {} if ctx is None else ctx
        k = dx.shape[1]
        d, q = pairs(L.branch_slice)
        i_br = np.zeros(self.br.n, complex)
        i_br[L.branch_states] = x[d] + 1j * x[q]
        di_br = np.zeros((self.br.n, k), complex)
        di_br[L.branch_states] = dx[d] + 1j * dx[q]
        v = np.zeros(self.n_nodes, complex)
        dv = np.zeros((self.n_nodes, k), complex)
        cd, cq = pairs(L.buscap_slice)
        v[L.buscap_nodes] = x[cd] + 1j * x[cq]
        dv[L.buscap_nodes] = dx[cd] + 1j * dx[cq]
        inj = np.zeros(self.n_nodes, complex)
        dinj = np.zeros((self.n_nodes, k), complex)
        for b, sl in zip(self.blocks, L.block_slices):
            if b.terminal_nodes.size:
                v[b.terminal_nodes], dv[b.terminal_nodes] = b.terminal_voltage_jvp(x[sl], dx[sl], i_br, di_br, t, ctx)
            if b.injection_buses.size:
                val, tan = b.injection_jvp(x[sl], dx[sl], t, ctx)
                np.add.at(inj, b.injection_buses, val)
                np.add.at(dinj, b.injection_buses, tan)
        if bus_injection is not None:
            inj[: self.n_bus] += bus_injection
        if dbus_injection is not None:
            dinj[: self.n_bus] += dbus_injection
        w_com, dw_com = 1.0, np.zeros(k)
        if self.frame_ref is not None:
            sl = self.layout.block_slices[self.blocks.index(self.frame_ref)]
            w, dw = self.frame_ref.frequency_jvp(x[sl], dx[sl], i_br, di_br)
            w_com, dw_com = float(w[0]), np.asarray(dw[0], float)
        alg = self.alg
        alg.solve(v, i_br[alg.dyn], inj, np.zeros(self.n_nodes, complex), w_com)
        alg.solve_jvp(dv, v, i_br[alg.dyn], di_br[alg.dyn], dinj, w_com, dw_com, dadm)
        i_br[alg.sta] = alg.static_currents(v)
        di_br[alg.sta] = alg.static_currents(dv)  # linear in v
        if dadm is not None:
            di_br[alg.sta] += alg.admittance_tangents(dadm)[0] * (alg.AsT @ v)[:, None]
        ctx["inj"], ctx["dinj"] = inj, dinj
        return v, dv, i_br, di_br, w_com, dw_com

    def rhs_jvp(
        self,
        t: float,
        x: np.ndarray,
        dx: np.ndarray,
        bus_injection: np.ndarray | None = None,
        dbus_injection: np.ndarray | None = None,
        dadm: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(rhs(t, x), J dx) for k seed directions dx (n, k) at once: forward-mode derivative of
        ``rhs``, mirroring it line by line (plus the tangents of ``bus_injection`` and of the relative
        branch admittances ``dadm``, see ``BusAlgebra.admittance_tangents``)."""
        L = self.layout
        x = np.ascontiguousarray(x, float)
        dx = np.asarray(dx, float)
        if dx.ndim == 1:
            f, df = self.rhs_jvp(
                t, x, dx[:, None], bus_injection, dbus_injection, None if dadm is None else dadm[:, None]
            )
            return f, df[:, 0]
        ctx: dict = {}
        v, dv, i_br, di_br, w_com, dw_com = self.network_solution_jvp(
            t, x, dx, ctx, bus_injection, dbus_injection, dadm
        )
        f = np.zeros_like(x)
        df = np.zeros((x.size, dx.shape[1]))
        alg, dyn_pos, A_closed, closed = self.network()
        di = np.zeros(L.branch_states.size, complex)
        ddi = np.zeros((L.branch_states.size, dx.shape[1]), complex)
        di[dyn_pos] = alg.dynamic_derivative(v, i_br[alg.dyn], w_com)
        ddi[dyn_pos] = alg.dynamic_derivative_jvp(dv, i_br[alg.dyn], di_br[alg.dyn], w_com, dw_com)
        if dadm is not None:  # d/dt i = a (Ad^T v) - ...: a moves, a R does not
            ddi[dyn_pos] += alg.admittance_tangents(dadm)[1] * (alg.AdT @ v)[:, None]
        d, q = pairs(L.branch_slice)
        f[d], f[q] = di.real, di.imag
        df[d], df[q] = ddi.real, ddi.imag
        if L.buscap_nodes.size:
            cb = L.buscap_nodes
            wb_c = self.omega_b / self.bus_c[cb]
            i_in = ctx["inj"][cb] - (A_closed @ i_br[closed])[cb]
            di_in = ctx["dinj"][cb] - (A_closed @ di_br[closed])[cb]
            dvb = wb_c * (i_in - self.bus_g[cb] * v[cb] - 1j * w_com * self.bus_c[cb] * v[cb])
            # (2.31): (C/omega_b) dv/dt = i_in - G v - j omega_com C v (product rule in omega_com v)
            ddvb = wb_c[:, None] * (
                di_in
                - self.bus_g[cb][:, None] * dv[cb]
                - 1j * self.bus_c[cb][:, None] * (w_com * dv[cb] + v[cb][:, None] * dw_com[None, :])
            )
            cd, cq = pairs(L.buscap_slice)
            f[cd], f[cq] = dvb.real, dvb.imag
            df[cd], df[cq] = ddvb.real, ddvb.imag
        for b, sl in zip(self.blocks, L.block_slices):
            b.publish_jvp(x[sl], dx[sl], v, dv, i_br, di_br, t, ctx)
        for b, sl in zip(self.blocks, L.block_slices):
            f[sl], df[sl] = b.derivatives_jvp(x[sl], dx[sl], v, dv, i_br, di_br, w_com, dw_com, t, ctx)
        return f, df

    def jacobian(self, t: float, x: np.ndarray) -> np.ndarray:
        """Exact d rhs / d x (dense n x n): ``rhs_jvp`` seeded with the identity (all columns at once)."""
        return self.rhs_jvp(t, x, np.eye(self.n))[1]

    def measurements_jvp(
        self,
        t: float,
        x: np.ndarray,
        dx: np.ndarray,
        bus_injection: np.ndarray | None = None,
        dbus_injection: np.ndarray | None = None,
        dadm: np.ndarray | None = None,
    ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """(measurements, tangents): the GFr's freq, v, p_f, q_f, p, q, v_pcc, theta_pcc, theta_o,
        w_star, e_star (and pcc_closed, without a tangent) and their tangents (n_gfr, k) for seeds
        dx (n, k); other blocks' prefixed as in ``measurements`` where they provide ``measure_jvp``."""
        ctx: dict = {}
        v, dv, i_br, di_br, _, _ = self.network_solution_jvp(
            t, x, np.asarray(dx, float), ctx, bus_injection, dbus_injection, dadm
        )
        out, dout = {}, {}
        for b, sl in zip(self.blocks, self.layout.block_slices):
            m, dm = b.measure_jvp(x[sl], dx[sl], v, dv, i_br, di_br, ctx)
            if b is self.gfr:
                out.update(m), dout.update(dm)
            else:
                out.update({f"{b.kind}.{k}": val for k, val in m.items()})
                dout.update({f"{b.kind}.{k}": val for k, val in dm.items()})
        return out, dout

    # ------------------------------------------------------------------ set points, initial state, events
    def set_setpoints(
        self, x: np.ndarray, omega_star: ArrayLike | None = None, e_star: ArrayLike | None = None
    ) -> np.ndarray:
        """Write the secondary set points omega*_i, E*_i [pu] of the GFr (NaN keeps a value)."""
        g = self.need_gfr()
        x = x.copy()
        sl = self.layout.block_slices[self.blocks.index(g)]
        x[sl] = g.set_setpoints(x[sl], omega_star, e_star)
        return x

    def initial_state(self, polish: bool = True) -> np.ndarray:
        """The steady state of the power flow (§A.3.1): see ``plant.initial.initial_state``."""
        return initial.initial_state(self, polish)

    def rest_derivative(self, x: np.ndarray) -> np.ndarray:
        """dx/dt of the power flow's steady state (zero at 1 pu): see ``plant.initial.rest_operator``."""
        return initial.rest_derivative(self, x)

    def apply_event(self, ev: events.Action, x: np.ndarray) -> tuple[np.ndarray, bool]:
        """Carry out ``ev`` (checked when it was made): the new state and whether the network
        changed; see ``plant.events.apply``."""
        return events.apply(self, ev, x)
