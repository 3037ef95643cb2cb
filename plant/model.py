"""The plant as one semi-explicit model: state layout, right-hand side, measurements, events.

``Model(system)`` assembles the network block (plant/network.py) and the device blocks
(plant/devices/) into x' = f(t, x): algebraic bus voltages are eliminated inside ``rhs`` by the
exact-KCL solve of ``BusAlgebra`` (so every integrator, scipy's included, sees an ODE). The state
vector is real: complex d-q quantities are stored as consecutive (d, q) pairs. Units: pu, seconds.

The set-point interface of later issues acts through ``set_setpoints`` (omega*_i, E*_i) and
``measurements`` (per converter: omega, |v_o|, P_f, Q_f, |v_pcc|, PCC phase, own-voltage phase,
PCC breaker).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from gridswarm.errors import InputError, ModelError

from . import powerflow
from .devices.base import Block
from .devices.dc import DcBlock
from .devices.gfl import GflBlock
from .devices.gfr import GFrBlock
from .devices.grid import GridBlock
from .devices.sg import SgBlock
from .network import GROUND, Branches, BusAlgebra, incidence
from .system import System

# Largest model whose initial state gets the least-squares polish (``Model.initial_state``): a step
# costs 0.03 s at 337 states (the 69-bus case) and 0.7 s at 1015; the 690-bus case has 3388.
POLISH_MAX_STATES = 2000


def load_scale_error(factor: float) -> str | None:
    """Why a load_scale ``factor`` cannot apply, or None: the one rule for the scenario loader and
    for events that arrive during a run. A load is an impedance scaled by 1/factor (factor 1
    restores it as given), so the factor is finite and > 0; a load is opened by load_set with
    p = q = 0."""
    if math.isfinite(factor) and factor > 0:
        return None
    return "must be a finite number > 0 (a load is opened by a load_set event with p = 0, q = 0)"


@dataclass
class Layout:
    """Names and offsets of the state vector: dynamic-branch currents, bus-capacitor voltages,
    then each device block's states."""

    names: list[str]
    branch_states: np.ndarray  # branch index of each dynamic-branch state pair
    branch_slice: slice
    buscap_nodes: np.ndarray
    buscap_slice: slice
    block_slices: list[slice]

    @property
    def n(self) -> int:
        return len(self.names)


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


def _pairs(sl: slice) -> tuple[slice, slice]:
    return slice(sl.start, sl.stop, 2), slice(sl.start + 1, sl.stop, 2)


def make_blocks(system: System, omega_b: float) -> list[Block]:
    """One block per device type present in the case, in case order (GFr, machines, grids, GFl, DC)."""
    blocks: list[Block] = []
    if system.gfr is not None:
        blocks.append(GFrBlock(system.gfr, omega_b, frame_reference=system.frame == "device"))
    if system.sg is not None:
        blocks.append(SgBlock(system.sg, omega_b, frame_reference=system.frame == "device" and system.gfr is None))
    if system.grid is not None:
        blocks.append(GridBlock(system.grid, omega_b))
    if system.gfl is not None:
        blocks.append(GflBlock(system.gfl, omega_b))
    if system.dc is not None:
        blocks.append(DcBlock(system.dc, system.buck, omega_b))
    return blocks


class Model:
    """The microgrid DAE of a ``System`` with its algebraic part solved inside ``rhs``."""

    def __init__(self, system: System, pf: powerflow.PowerFlowResult | None = None):
        self.given = system
        self.system = system = copy.deepcopy(system)
        self.bases = system.bases
        self.omega_b = system.bases.omega_b
        self.pf = pf if pf is not None else powerflow.solve(system)
        if not self.pf.converged:
            raise ModelError(f"{system.name}: the power flow did not converge")
        net, loads = system.net, system.loads
        nb = net.n_bus
        br = Branches.empty()
        names = net.br_names or [f"{net.bus_ids[f]}-{net.bus_ids[t]}" for f, t in zip(net.br_from, net.br_to)]
        self.line_br = br.add(names, net.br_from, net.br_to, net.br_r, net.br_x, net.br_dynamic, net.br_closed, "line")
        # Loads: impedance sized by the power flow (§A.3.1); parallel loads are R (static) || L.
        r_l, x_l = np.asarray(self.pf.load_r), np.asarray(self.pf.load_x)
        lnames = loads.names or [f"L{net.bus_ids[b]}" for b in loads.bus]
        self.load_names = lnames
        self.load_br = np.full(loads.n, -1)
        self.load_br_r = np.full(loads.n, -1)
        for par in (False, True):
            sel = np.flatnonzero(loads.parallel == par)
            if not sel.size:
                continue
            gnd = np.full(sel.size, GROUND)
            if par:
                self.load_br[sel] = br.add(
                    [lnames[k] for k in sel],
                    loads.bus[sel],
                    gnd,
                    np.zeros(sel.size),
                    x_l[sel],
                    loads.dynamic[sel],
                    loads.closed[sel],
                    "load",
                )
                self.load_br_r[sel] = br.add(
                    [lnames[k] + "/R" for k in sel],
                    loads.bus[sel],
                    gnd,
                    r_l[sel],
                    np.zeros(sel.size),
                    np.zeros(sel.size, bool),
                    loads.closed[sel],
                    "load",
                )
            else:
                self.load_br[sel] = br.add(
                    [lnames[k] for k in sel],
                    loads.bus[sel],
                    gnd,
                    r_l[sel],
                    x_l[sel],
                    loads.dynamic[sel],
                    loads.closed[sel],
                    "load",
                )
        self.blocks = make_blocks(system, self.omega_b)
        node = nb
        for b in self.blocks:
            node = b.attach(br, node, nb)
        for b in self.blocks:
            b.operating_point(self.pf)
        self.gfr: GFrBlock | None = next((b for b in self.blocks if isinstance(b, GFrBlock)), None)
        self.grid: GridBlock | None = next((b for b in self.blocks if isinstance(b, GridBlock)), None)
        self.frame_ref: GFrBlock | SgBlock | None = None
        if system.frame == "device":
            self.frame_ref = next((b for b in self.blocks if isinstance(b, (GFrBlock, SgBlock))), None)
            if self.frame_ref is None:
                raise ModelError("frame 'device' needs a grid-forming converter or a machine as the reference")
            if self.grid is not None:
                raise ModelError(
                    "a main grid needs the fixed common frame (frame = 'fixed'): its phasor would "
                    "turn with the integral of the reference device's frequency"
                )
        self.br, self.n_nodes, self.n_bus = br, node, nb
        self._z0 = (br.r.copy(), br.l.copy())  # impedances as given, for load events
        self.bus_c = net.bus_capacitance()
        self.bus_g = net.bus_g.copy()
        self.injection_buses = np.concatenate([np.zeros(0, int)] + [b.injection_buses for b in self.blocks])
        self.layout = self._layout()
        self._rebuild()

    # ------------------------------------------------------------------ structure
    def _layout(self) -> Layout:
        br = self.br
        names: list[str] = []
        dyn = np.flatnonzero(br.dynamic)
        for k in dyn:
            sfx = ("iod", "ioq") if br.kind[k] == "coupling" else ("id", "iq")
            names += [f"{br.name[k]}/{sfx[0]}", f"{br.name[k]}/{sfx[1]}"]
        bsl = slice(0, len(names))
        caps = np.flatnonzero(self.bus_c > 0)
        for bus in caps:
            names += [f"bus{self.system.net.bus_ids[bus]}/vd", f"bus{self.system.net.bus_ids[bus]}/vq"]
        csl = slice(bsl.stop, len(names))
        slices = []
        for b in self.blocks:
            start = len(names)
            names += b.state_names()
            slices.append(slice(start, len(names)))
        return Layout(names, dyn, bsl, caps, csl, slices)

    def _rebuild(self):
        """Mark the algebraic network stale after a topology or impedance change; it is refactored
        when next needed (the EMT and reduced solvers keep matrices of their own)."""
        self._net = None

    def _network(self):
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
            self._net = (
                alg,
                np.searchsorted(self.layout.branch_states, alg.dyn),
                incidence(self.br.frm[closed], self.br.to[closed], self.n_nodes),
                closed,
            )
        return self._net

    @property
    def alg(self) -> BusAlgebra:
        return self._network()[0]

    @property
    def n(self) -> int:
        return self.layout.n

    def fresh(self) -> Model:
        """A new model of the system as given (events mutate a model), reusing the power flow."""
        return Model(self.given, self.pf)

    def need_gfr(self) -> GFrBlock:
        """The grid-forming converters' block; a ValueError for a case without any."""
        if self.gfr is None:
            raise ModelError(f"{self.system.name}: the case has no grid-forming converter")
        return self.gfr

    @property
    def grid_node(self) -> np.ndarray:
        if self.grid is None:
            raise ModelError(f"{self.system.name}: the case has no main grid")
        return self.grid.terminal_nodes

    def state_names(self) -> list[str]:
        return list(self.layout.names)

    def block_states(self, x: np.ndarray, block: Block) -> np.ndarray:
        return x[self.layout.block_slices[self.blocks.index(block)]]

    # ------------------------------------------------------------------ evaluation
    def network_solution(
        self, t: float, x: np.ndarray, ctx: dict | None = None, bus_injection: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """Node voltages and branch currents (complex, common frame, pu) for the state x, and the
        common-frame speed omega_com [pu]. ``bus_injection``: an extra constant current injection
        into each AC bus (complex, pu; zero by default), the input of ``linearize``."""
        L = self.layout
        ctx = {} if ctx is None else ctx
        d, q = _pairs(L.branch_slice)
        i_br = np.zeros(self.br.n, complex)
        i_br[L.branch_states] = x[d] + 1j * x[q]
        v = np.zeros(self.n_nodes, complex)
        cd, cq = _pairs(L.buscap_slice)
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
        alg, dyn_pos, A_closed, closed = self._network()
        di[dyn_pos] = alg.dynamic_derivative(v, i_br[alg.dyn], w_com)
        d, q = _pairs(L.branch_slice)
        dx[d], dx[q] = di.real, di.imag
        if L.buscap_nodes.size:
            # (2.31): (C/omega_b) dv/dt = i_in - G v - j omega_com C v, i_in = inj - (A i) over closed branches
            cb = L.buscap_nodes
            i_in = ctx["inj"][cb] - (A_closed @ i_br[closed])[cb]
            dv = self.omega_b / self.bus_c[cb] * (i_in - self.bus_g[cb] * v[cb] - 1j * w_com * self.bus_c[cb] * v[cb])
            cd, cq = _pairs(L.buscap_slice)
            dx[cd], dx[cq] = dv.real, dv.imag
        for b, sl in zip(self.blocks, L.block_slices):
            b.publish(x[sl], v, i_br, t, ctx)
        for b, sl in zip(self.blocks, L.block_slices):
            dx[sl] = b.derivatives(x[sl], v, i_br, w_com, t, ctx)
        return dx

    # ------------------------------------------------------------------ exact linearisation (§A.3.2)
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
        d, q = _pairs(L.branch_slice)
        i_br = np.zeros(self.br.n, complex)
        i_br[L.branch_states] = x[d] + 1j * x[q]
        di_br = np.zeros((self.br.n, k), complex)
        di_br[L.branch_states] = dx[d] + 1j * dx[q]
        v = np.zeros(self.n_nodes, complex)
        dv = np.zeros((self.n_nodes, k), complex)
        cd, cq = _pairs(L.buscap_slice)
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
        alg, dyn_pos, A_closed, closed = self._network()
        di = np.zeros(L.branch_states.size, complex)
        ddi = np.zeros((L.branch_states.size, dx.shape[1]), complex)
        di[dyn_pos] = alg.dynamic_derivative(v, i_br[alg.dyn], w_com)
        ddi[dyn_pos] = alg.dynamic_derivative_jvp(dv, i_br[alg.dyn], di_br[alg.dyn], w_com, dw_com)
        if dadm is not None:  # d/dt i = a (Ad^T v) - ...: a moves, a R does not
            ddi[dyn_pos] += alg.admittance_tangents(dadm)[1] * (alg.AdT @ v)[:, None]
        d, q = _pairs(L.branch_slice)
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
            cd, cq = _pairs(L.buscap_slice)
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

    def injection_buses_admissible(self) -> np.ndarray:
        """AC buses where a current injection is a well-posed input: capacitor-state and index-1
        buses. At an index-2 bus (only inductive branches) exact KCL makes a current step an impulse
        in the bus voltage, so a constant injection there has no state-space input matrix."""
        alg = self.alg
        ok = np.union1d(self.layout.buscap_nodes, alg.rows1)
        return ok[ok < self.n_bus]

    def linearize(  # noqa: C901
        self,
        t: float,
        x: np.ndarray,
        inputs: Sequence[str] = ("injection",),
        outputs: Sequence[str] = ("freq", "v", "p_f", "q_f"),
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str], list[str]]:
        """Exact linearisation x' = A x + B u, y = C x + D u at (t, x) (§A.3.2, (A.5)).

        inputs: "injection" (d and q current injections [pu] into every admissible AC bus, see
        ``injection_buses_admissible``; names "bus<id>/id", "bus<id>/iq"), "load" (the relative
        admittance change u of every load, all its branches scaled by 1 + u, so u = 0.1 is +10 % of
        P and Q at given voltage; names "<load>/scale"), "w_star"/"e_star" (the GFr
        set points, "<DG>/w*", "<DG>/E*": B holds the columns of A for those states, which stay in x
        with zero rows, as held set points). outputs: GFr measurement names ("freq", "v", "p_f", "q_f",
        "p", "q", "v_pcc", "theta_pcc", "theta_o", "w_star", "e_star"), one per GFr, named "<DG>/<name>"; other
        blocks' outputs prefixed with their kind as in ``measurements`` ("sg.freq", "gfl.p",
        "grid.p", "dc.v"), named "<device>/<name>" (or "<kind>[i]/<name>").
        Returns (A, B, C, D, input_names, output_names)."""
        x = np.asarray(x, float)
        n = self.n
        A = self.jacobian(t, x)
        names = self.layout.names
        in_names: list[str] = []
        dx_cols, dinj_cols, dadm_cols = [], [], []
        ids = self.system.net.bus_ids
        for inp in inputs:
            if inp == "injection":
                for bus in self.injection_buses_admissible():
                    for sfx, val in (("id", 1.0), ("iq", 1j)):
                        e = np.zeros(self.n_bus, complex)
                        e[bus] = val
                        dinj_cols.append((len(in_names), e))
                        in_names.append(f"bus{ids[bus]}/{sfx}")
            elif inp == "load":
                for nm in self.load_names:
                    dadm_cols.append((len(in_names), self.element_branches(nm)))
                    in_names.append(f"{nm}/scale")
            elif inp in ("w_star", "e_star"):
                row = {"w_star": "w*", "e_star": "E*"}[inp]
                for nm in self.need_gfr().names:
                    k = names.index(f"{nm}/{row}")
                    dx_cols.append((len(in_names), k))
                    in_names.append(f"{nm}/{row}")
            else:
                raise InputError(f"unknown input {inp!r}: use 'injection', 'load', 'w_star' or 'e_star'")
        m = len(in_names)
        dxu = np.zeros((n, m))
        for j, k in dx_cols:
            dxu[k, j] = 1.0
        dinj = np.zeros((self.n_bus, m), complex)
        for j, e in dinj_cols:
            dinj[:, j] = e
        dadm = np.zeros((self.br.n, m))
        for j, ks in dadm_cols:
            dadm[ks, j] = 1.0
        _, B = self.rhs_jvp(t, x, dxu, dbus_injection=dinj, dadm=dadm)
        # Set points are states: their input columns act through x, so B takes A's columns and the
        # state itself is held (its row of A is zero in the open-loop plant).
        seeds = np.concatenate([np.eye(n), dxu], axis=1)
        dinj_all = np.concatenate([np.zeros((self.n_bus, n), complex), dinj], axis=1)
        dadm_all = np.concatenate([np.zeros((self.br.n, n)), dadm], axis=1)
        meas, dmeas = self.measurements_jvp(t, x, seeds, dbus_injection=dinj_all, dadm=dadm_all)
        out_names: list[str] = []
        C_rows, D_rows = [], []
        for o in outputs:
            if o not in dmeas:
                raise InputError(f"unknown output {o!r}: one of {sorted(dmeas)}")
            tan = np.atleast_2d(dmeas[o])
            kind, _, key = o.rpartition(".")
            blk: Block = self.need_gfr() if not kind else next(bl for bl in self.blocks if bl.kind == kind)
            dev = list(blk.names) if len(blk.names) == tan.shape[0] else [f"{kind}[{i}]" for i in range(tan.shape[0])]
            for i in range(tan.shape[0]):
                C_rows.append(tan[i, :n])
                D_rows.append(tan[i, n:])
                out_names.append(f"{dev[i]}/{key}")
        C = np.array(C_rows).reshape(len(out_names), n)
        D = np.array(D_rows).reshape(len(out_names), m)
        return A, B, C, D, in_names, out_names

    # ------------------------------------------------------------------ initialisation (§A.3.1)
    def initial_state(self, polish: bool = True) -> np.ndarray:
        """States from the power flow (§A.3.1, with each block's closed form): the steady state, in which dx/dt equals
        ``rest_derivative`` (zero at a 1 pu power flow, a rigid rotation otherwise) to round-off.

        The power flow is exact only to its round-off floor (~1e-11 pu with the 1e5-pu admittances of
        the shortest lines), which the fastest branch modes (omega_b / L ~ 1e5 1/s) amplify; with
        ``polish`` up to two least-squares Newton steps on the model's own equations lower the
        residual (on the 69-bus case from 1.9e-9 to 1.2e-9 per state), each kept only if it does.
        A step is a dense Jacobian and a dense least-squares solve, O(n^3): above
        ``POLISH_MAX_STATES`` states it is skipped (3388 states, the 690-bus case: about 13 s for a
        step that raised the residual)."""
        x = self._initial_from_pf()
        R, c = self._rest_operator()
        scale = None
        for _ in range(2 if polish and self.n <= POLISH_MAX_STATES else 0):
            g = self.rhs(0.0, x) - (R @ x + c)
            if np.max(np.abs(g)) < 1e-12:
                break
            J = self.jacobian(0.0, x) - R.toarray()
            # Judge the residual per state as g / (1 + |J_kk|): a state error, not a rate, so that the
            # very fast tiny-shunt and short-line modes do not dominate the comparison.
            scale = 1.0 + np.abs(np.diag(J)) if scale is None else scale
            x_new = x - np.linalg.lstsq(J, g, rcond=1e-12)[0]
            if np.max(np.abs(self.rhs(0.0, x_new) - (R @ x_new + c)) / scale) >= np.max(np.abs(g) / scale):
                break
            x = x_new
        return x

    def _rest_operator(self):
        """(R, c) with rest(x) = R x + c. At a power-flow frequency omega != 1 pu in the fixed frame
        the steady state is a rigid rotation: network phasors (branch currents, bus voltages) turn at
        omega_b (omega - 1) rad/s and every frame angle grows at that rate; all else is at rest."""
        n, L = self.n, self.layout
        rate = self.omega_b * (self.pf.omega - 1.0) if self.frame_ref is None else 0.0
        rows, cols, vals = [], [], []
        c = np.zeros(n)
        if rate != 0.0:
            for sl in (L.branch_slice, L.buscap_slice):
                d = np.arange(sl.start, sl.stop, 2)
                rows += [d, d + 1]
                cols += [d + 1, d]
                vals += [np.full(d.size, -rate), np.full(d.size, rate)]
            c[[k for k, name in enumerate(L.names) if name.endswith("/theta")]] = rate
        cat = (lambda a: np.concatenate(a)) if rows else (lambda a: np.zeros(0))
        R = sp.csr_matrix((cat(vals), (cat(rows).astype(int), cat(cols).astype(int))), shape=(n, n))
        return R, c

    def rest_derivative(self, x: np.ndarray) -> np.ndarray:
        """dx/dt of the steady state the power flow describes (zero at 1 pu): see _rest_operator."""
        R, c = self._rest_operator()
        return R @ x + c

    def _initial_from_pf(self) -> np.ndarray:
        pf, L = self.pf, self.layout
        rot: complex = 1.0
        if self.frame_ref is not None:
            rot = self.frame_ref.reference_rotation(pf)
        v_bus = pf.v_bus * rot
        w = pf.omega  # reactances at the power-flow frequency (a droop island runs below 1 pu)
        i_br = np.zeros(self.br.n, complex)
        net = self.system.net
        zl = net.br_r + 1j * net.br_x * w
        i_br[self.line_br] = (v_bus[net.br_from] - v_bus[net.br_to]) / zl * net.br_closed
        loads = self.system.loads
        vl = v_bus[loads.bus] * loads.closed
        br = self.br
        ser = ~loads.parallel
        k = self.load_br[ser]
        i_br[k] = vl[ser] / (br.r[k] + 1j * w * br.l[k])
        k = self.load_br[loads.parallel]
        i_br[k] = vl[loads.parallel] / (1j * w * br.l[k])
        x = np.zeros(self.n)
        ctx: dict = {}
        for b, sl in zip(self.blocks, L.block_slices):
            x[sl] = b.initial(pf, rot, i_br, ctx)
        d, q = _pairs(L.branch_slice)
        x[d], x[q] = i_br[L.branch_states].real, i_br[L.branch_states].imag
        cd, cq = _pairs(L.buscap_slice)
        x[cd], x[cq] = v_bus[L.buscap_nodes].real, v_bus[L.buscap_nodes].imag
        return x

    # ------------------------------------------------------------------ set points and measurements
    def set_setpoints(
        self, x: np.ndarray, omega_star: ArrayLike | None = None, e_star: ArrayLike | None = None
    ) -> np.ndarray:
        """Write the secondary set points omega*_i, E*_i [pu] of the GFr (NaN keeps a value)."""
        g = self.need_gfr()
        x = x.copy()
        sl = self.layout.block_slices[self.blocks.index(g)]
        x[sl] = g.set_setpoints(x[sl], omega_star, e_star)
        return x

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

    # ------------------------------------------------------------------ events
    def element(self, target: str) -> tuple[str, int]:
        """(kind, index) of a named element: a load, a line, a GFr or the main grid."""
        for b in self.blocks:
            if target in b.names:
                return b.kind, b.names.index(target)
        names = self.br.name
        if target in names:
            k = names.index(target)
            return self.br.kind[k], k
        raise InputError(f"no element named {target!r} in case {self.system.name}")

    def element_branches(self, name: str) -> list[int]:
        """Branch indices of a line or load (a parallel load's L branch and its "/R" branch)."""
        return [i for i, n in enumerate(self.br.name) if n in (name, name + "/R")]

    def apply_event(self, kind: str, target: str, params: dict, x: np.ndarray) -> tuple[np.ndarray, bool]:  # noqa: C901
        """Apply one event to the plant; returns the new state and whether the network changed
        (a structural event, after which fixed-step solvers restart their history)."""
        what, k = self.element(target)
        if kind == "setpoint":
            if what != "gfr":
                raise InputError(f"setpoint event: {target!r} is not a grid-forming converter")
            sel = np.full(self.need_gfr().n, np.nan)
            w, e = sel.copy(), sel.copy()
            w[k] = params.get("omega_star", np.nan)
            e[k] = params.get("e_star", np.nan)
            return self.set_setpoints(x, w, e), False
        opened: list[int] = []
        if kind in ("load_scale", "load_set"):
            if what != "load":
                raise InputError(f"{kind} event: {target!r} is not a load")
            ks = self.element_branches(target)
            if kind == "load_scale":  # relative to the load as given: factor 1 restores it
                f = float(params["factor"])
                if why := load_scale_error(f):
                    raise InputError(f"load_scale event: 'factor' {why}, got {f}")
                self.br.r[ks] = self._z0[0][ks] / f
                self.br.l[ks] = self._z0[1][ks] / f
            else:
                s = complex(params.get("p", 0.0), params.get("q", 0.0))
                if s == 0:
                    opened = [b for b in ks if self.br.closed[b]]
                    self.br.closed[ks] = False
                else:
                    z = 1.0 / np.conj(s)  # drawn at 1 pu voltage
                    if len(ks) == 1:
                        self.br.r[ks[0]], self.br.l[ks[0]] = z.real, z.imag
                    else:  # parallel R || L: R = 1/p, X = 1/q
                        self.br.r[ks[1]], self.br.l[ks[0]] = 1.0 / s.real, 1.0 / s.imag
                    self.br.closed[ks] = True
        elif kind in ("breaker", "trip"):
            closed = bool(params.get("closed", False)) if kind == "breaker" else False
            blk = next((bl for bl in self.blocks if bl.kind == what), None)
            if isinstance(blk, GflBlock):  # no branch of its own: it stops injecting and its states freeze
                blk.p.closed[k] = closed
                return x, False
            if blk is not None:
                bs = [blk.branches[k]]
            else:  # a line, or a load with all its branches (R and L of a parallel load)
                bs = self.element_branches(target)
            opened = [b for b in bs if self.br.closed[b] and not closed]
            self.br.closed[bs] = closed
            if isinstance(blk, GFrBlock):
                blk.p.pcc_closed[k] = closed
                if kind == "trip":
                    blk.in_service[k] = False
        else:
            raise InputError(f"unknown event kind {kind!r}")
        self._rebuild()
        return self._open_branches(x, opened), True

    def _open_branches(self, x: np.ndarray, opened: list[int]) -> np.ndarray:
        """Zero the currents of opened dynamic branches and restore KCL at index-2 buses with the
        smallest L-weighted change of the other branch currents (flux-linkage conservation at the
        switching instant: the ideal breaker's impulse redistributes the interrupted current)."""
        if not opened:
            return x
        L = self.layout
        x = x.copy()
        d, q = _pairs(L.branch_slice)
        i = x[d] + 1j * x[q]
        for b in opened:
            pos = np.flatnonzero(L.branch_states == b)
            i[pos] = 0.0
        i[~self.br.closed[L.branch_states]] = 0.0
        alg, dyn_pos, _, _ = self._network()
        rows2 = alg.rows2
        if rows2.size:
            A2 = alg.Ad[rows2]
            res = -(A2 @ i[dyn_pos])
            if np.max(np.abs(res), initial=0.0) > 0:
                w = self.br.l[alg.dyn]
                S = (A2 @ (A2.T.multiply(1.0 / w[:, None]))).toarray()
                lam = np.linalg.lstsq(S, res, rcond=None)[0]
                i[dyn_pos] += (A2.T @ lam) / w
        x[d], x[q] = i.real, i.imag
        return x
