"""The plant as one semi-explicit model: state layout, right-hand side, measurements, events.

``Model(system)`` assembles the network block (plant/network.py) and the device blocks
(plant/devices/) into x' = f(t, x): algebraic bus voltages are eliminated inside ``rhs`` by the
exact-KCL solve of ``BusAlgebra`` (so every integrator, scipy's included, sees an ODE). The state
vector is real: complex d-q quantities are stored as consecutive (d, q) pairs. Units: pu, seconds.

The set-point interface of later issues acts through ``set_setpoints`` (omega*_i, E*_i) and
``measurements`` (per converter: omega, |v_o|, P_f, Q_f, |v_pcc|, PCC phase).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from plant import powerflow
from plant.devices.gfr import R as GFR_ROW, GFrBlock
from plant.network import GROUND, Branches, BusAlgebra, incidence
from plant.system import System


@dataclass
class Layout:
    """Names and offsets of the state vector."""

    names: list[str]
    branch_states: np.ndarray  # branch index of each dynamic-branch state pair
    branch_slice: slice
    buscap_nodes: np.ndarray
    buscap_slice: slice
    gfr_slice: slice

    @property
    def n(self) -> int:
        return len(self.names)


def _pairs(sl: slice) -> tuple[slice, slice]:
    return slice(sl.start, sl.stop, 2), slice(sl.start + 1, sl.stop, 2)


class Model:
    """The microgrid DAE of a ``System`` with its algebraic part solved inside ``rhs``."""

    def __init__(self, system: System, pf: "powerflow.PowerFlowResult | None" = None):
        self.system = system = copy.deepcopy(system)
        self.bases = system.bases
        self.omega_b = system.bases.omega_b
        self.pf = pf if pf is not None else powerflow.solve(system)
        if not self.pf.converged:
            raise ValueError(f"{system.name}: the power flow did not converge")
        net, loads = system.net, system.loads
        nb = net.n_bus
        br = Branches.empty()
        names = net.br_names or [f"{net.bus_ids[f]}-{net.bus_ids[t]}" for f, t in zip(net.br_from, net.br_to)]
        self.line_br = br.add(names, net.br_from, net.br_to, net.br_r, net.br_x, net.br_dynamic, net.br_closed, "line")
        # Loads: impedance sized by the power flow (spec 02a 4.4); parallel loads are R (static) || L.
        r_l, x_l = np.asarray(self.pf.load_r), np.asarray(self.pf.load_x)
        lnames = loads.names or [f"L{net.bus_ids[b]}" for b in loads.bus]
        ser = ~loads.parallel
        self.load_br = np.full(loads.n, -1)
        self.load_br[ser] = br.add([lnames[k] for k in np.flatnonzero(ser)], loads.bus[ser],
                                   np.full(ser.sum(), GROUND), r_l[ser], x_l[ser], loads.dynamic[ser],
                                   loads.closed[ser], "load")
        par = loads.parallel
        self.load_br_l = np.full(loads.n, -1)
        self.load_br_r = np.full(loads.n, -1)
        pn = [lnames[k] for k in np.flatnonzero(par)]
        self.load_br_l[par] = br.add(pn, loads.bus[par], np.full(par.sum(), GROUND), np.zeros(par.sum()),
                                     x_l[par], loads.dynamic[par], loads.closed[par], "load")
        self.load_br_r[par] = br.add([n + "/R" for n in pn], loads.bus[par], np.full(par.sum(), GROUND),
                                     r_l[par], np.zeros(par.sum()), np.zeros(par.sum(), bool), loads.closed[par],
                                     "load")
        node = nb
        self.gfr = None
        if system.gfr is not None:
            g = system.gfr
            if g.level == "ideal" and not g.lc_dynamic and np.any((g.r_vi != 0) | (g.l_vi != 0)):
                raise ValueError("an ideal-source GFr with a virtual impedance needs a dynamic L_c")
            self.gfr = GFrBlock(g, self.omega_b, frame_reference=system.frame == "device")
            self.gfr_node = np.arange(node, node + g.n)
            node += g.n
            self.gfr_br = br.add(list(g.names), self.gfr_node, g.bus, g.r_c, g.l_c,
                                 np.full(g.n, g.lc_dynamic), g.pcc_closed, "coupling")
        self.grid = system.grid
        if self.grid is not None:
            self.grid_node = np.arange(node, node + self.grid.n)
            node += self.grid.n
            self.grid_br = br.add(list(self.grid.names), self.grid_node, self.grid.bus, self.grid.r, self.grid.x,
                                  np.ones(self.grid.n, bool), self.grid.closed, "grid")
        if system.frame == "device" and self.gfr is None:
            raise ValueError("frame 'device' needs a grid-forming converter as the frame reference")
        self.br, self.n_nodes, self.n_bus = br, node, nb
        self._z0 = (br.r.copy(), br.l.copy())  # impedances as given, for load events
        self.bus_c = net.bus_capacitance()
        self.bus_g = net.bus_g.copy()
        self.layout = self._layout()
        self._rebuild()

    # ------------------------------------------------------------------ structure
    def _layout(self) -> Layout:
        br = self.br
        names: list[str] = []
        dyn = np.flatnonzero(br.dynamic)
        for k in dyn:
            pre = br.name[k]
            sfx = ("iod", "ioq") if br.kind[k] == "coupling" else ("id", "iq")
            names += [f"{pre}/{sfx[0]}", f"{pre}/{sfx[1]}"]
        bsl = slice(0, len(names))
        caps = np.flatnonzero(self.bus_c > 0)
        for b in caps:
            names += [f"bus{self.system.net.bus_ids[b]}/vd", f"bus{self.system.net.bus_ids[b]}/vq"]
        csl = slice(bsl.stop, len(names))
        gsl = slice(len(names), len(names))
        if self.gfr is not None:
            names += self.gfr.state_names()
            gsl = slice(csl.stop, len(names))
        return Layout(names, dyn, bsl, caps, csl, gsl)

    def _rebuild(self):
        """Refactor the algebraic network after a topology or impedance change."""
        self.alg = BusAlgebra(self.br, self.n_nodes, self.n_bus, self.bus_g, self.bus_c, self.omega_b,
                              injection_buses=np.zeros(0, int))
        # position of each closed dynamic branch inside the layout's dynamic-branch list
        self._dyn_pos = np.searchsorted(self.layout.branch_states, self.alg.dyn)
        self._on_dyn = self.br.closed[self.layout.branch_states]
        closed = np.flatnonzero(self.br.closed)
        self._A_closed = incidence(self.br.frm[closed], self.br.to[closed], self.n_nodes)
        self._closed = closed

    @property
    def n(self) -> int:
        return self.layout.n

    def state_names(self) -> list[str]:
        return list(self.layout.names)

    # ------------------------------------------------------------------ evaluation
    def _unpack(self, x: np.ndarray):
        L = self.layout
        d, q = _pairs(L.branch_slice)
        i_br = np.zeros(self.br.n, complex)
        i_br[L.branch_states] = x[d] + 1j * x[q]
        full = self.gfr.unpack(x[L.gfr_slice]) if self.gfr is not None else None
        return i_br, full

    def omega_com(self, full, i_br) -> float:
        if self.system.frame != "device":
            return 1.0
        a = self.gfr.algebraic(full, i_br[self.gfr_br])
        return float(a["omega"][0])

    def network_solution(self, t: float, x: np.ndarray):
        """All node voltages and branch currents (complex, common frame) for the state x."""
        L = self.layout
        i_br, full = self._unpack(x)
        v = np.zeros(self.n_nodes, complex)
        cd, cq = _pairs(L.buscap_slice)
        v[L.buscap_nodes] = x[cd] + 1j * x[cq]
        if self.gfr is not None:
            v[self.gfr_node] = self.gfr.terminal_voltage(full, i_br[self.gfr_br])
        if self.grid is not None:
            v[self.grid_node] = self.grid.v * np.exp(1j * (self.grid.theta + self.omega_b * (self.grid.f_pu - 1) * t))
        w_com = self.omega_com(full, i_br)
        zeros = np.zeros(self.n_nodes, complex)
        self.alg.solve(v, i_br[self.alg.dyn], zeros, zeros, w_com)
        i_br[self.alg.sta] = self.alg.static_currents(v)
        return v, i_br, full, w_com

    def rhs(self, t: float, x: np.ndarray) -> np.ndarray:
        """dx/dt [pu/s, rad/s for angles]."""
        L = self.layout
        x = np.ascontiguousarray(x)
        v, i_br, full, w_com = self.network_solution(t, x)
        dx = np.zeros_like(x)
        di = np.zeros(L.branch_states.size, complex)
        di[self._dyn_pos] = self.alg.dynamic_derivative(v, i_br[self.alg.dyn], w_com)
        d, q = _pairs(L.branch_slice)
        dx[d], dx[q] = di.real, di.imag
        if L.buscap_nodes.size:
            # (2.31): (C/omega_b) dv/dt = i_in - v G - j omega C v, i_in = -(A i) over closed branches
            out = self._A_closed @ i_br[self._closed]
            b = L.buscap_nodes
            dv = self.omega_b / self.bus_c[b] * (-out[b] - self.bus_g[b] * v[b] - 1j * w_com * self.bus_c[b] * v[b])
            cd, cq = _pairs(L.buscap_slice)
            dx[cd], dx[cq] = dv.real, dv.imag
        if self.gfr is not None:
            dx[L.gfr_slice] = self.gfr.pack(self.gfr.derivatives(full, i_br[self.gfr_br], w_com))
        return dx

    # ------------------------------------------------------------------ initialisation (spec 02a 12)
    def initial_state(self) -> np.ndarray:
        """States from the power flow: every derivative is zero to round-off."""
        pf, L = self.pf, self.layout
        rot = 1.0
        if self.system.frame == "device":
            g = self.system.gfr
            rot = np.exp(-1j * np.angle(pf.gfr_v_o[0] + (g.r_vi[0] + 1j * g.l_vi[0]) * pf.gfr_i_o[0]))
        v_bus = pf.v_bus * rot
        i_br = np.zeros(self.br.n, complex)
        net = self.system.net
        zl = net.br_r + 1j * net.br_x
        i_br[self.line_br] = (v_bus[net.br_from] - v_bus[net.br_to]) / zl * net.br_closed
        loads = self.system.loads
        vl = v_bus[loads.bus] * loads.closed
        ser = self.load_br >= 0
        i_br[self.load_br[ser]] = vl[ser] / (self.br.r[self.load_br[ser]] + 1j * self.br.l[self.load_br[ser]])
        par = self.load_br_l >= 0
        i_br[self.load_br_l[par]] = vl[par] / (1j * self.br.l[self.load_br_l[par]])
        x = np.zeros(self.n)
        if self.gfr is not None:
            i_o = pf.gfr_i_o * rot * self.system.gfr.pcc_closed
            i_br[self.gfr_br] = i_o
            x[L.gfr_slice] = self.gfr.pack(self.gfr.initial_full(pf.gfr_v_o * rot, i_o))
        if self.grid is not None:
            i_br[self.grid_br] = np.asarray(pf.grid_i) * rot * self.grid.closed
        d, q = _pairs(L.branch_slice)
        x[d], x[q] = i_br[L.branch_states].real, i_br[L.branch_states].imag
        cd, cq = _pairs(L.buscap_slice)
        x[cd], x[cq] = v_bus[L.buscap_nodes].real, v_bus[L.buscap_nodes].imag
        return x

    # ------------------------------------------------------------------ set points and measurements
    def set_setpoints(self, x: np.ndarray, omega_star=None, e_star=None) -> np.ndarray:
        """Write the secondary set points omega*_i, E*_i [pu] (one per GFr, NaN keeps a value)."""
        x = x.copy()
        full = self.gfr.unpack(x[self.layout.gfr_slice])
        for row, val in (("w*", omega_star), ("E*", e_star)):
            if val is not None:
                val = np.broadcast_to(np.asarray(val, float), (self.gfr.n,))
                keep = np.isnan(val)
                full[GFR_ROW[row]] = np.where(keep, full[GFR_ROW[row]], val)
        x[self.layout.gfr_slice] = self.gfr.pack(full)
        return x

    def measurements(self, t: float, x: np.ndarray) -> dict[str, np.ndarray]:
        """Per GFr, in case order: frequency omega [pu], |v_o| [pu], filtered P, Q [pu],
        instantaneous p, q [pu], |v_pcc| [pu], PCC voltage angle [rad] against a 1 pu reference
        turning with the common frame, and the set points omega*, E*."""
        v, i_br, full, _ = self.network_solution(t, x)
        a = self.gfr.algebraic(full, i_br[self.gfr_br])
        v_pcc = v[self.system.gfr.bus]
        return dict(freq=a["omega"], v=np.abs(a["v_o"]), P=a["pf"], Q=a["qf"], p=a["p"], q=a["q"],
                    v_pcc=np.abs(v_pcc), theta_pcc=np.angle(v_pcc), w_star=full[GFR_ROW["w*"]].copy(),
                    e_star=full[GFR_ROW["E*"]].copy())

    # ------------------------------------------------------------------ events
    def element(self, target: str) -> tuple[str, int]:
        """(kind, index) of a named element: a load, a line, a GFr or the main grid."""
        if self.gfr is not None and target in self.system.gfr.names:
            return "gfr", self.system.gfr.names.index(target)
        if self.grid is not None and target in self.grid.names:
            return "grid", self.grid.names.index(target)
        names = self.br.name
        if target in names:
            k = names.index(target)
            return self.br.kind[k], k
        raise KeyError(f"no element named {target!r} in case {self.system.name}")

    def apply_event(self, kind: str, target: str, params: dict, x: np.ndarray) -> tuple[np.ndarray, bool]:
        """Apply one event to the plant; returns the new state and whether the network changed
        (a structural event, after which fixed-step solvers restart their history)."""
        what, k = self.element(target)
        if kind == "setpoint":
            if what != "gfr":
                raise ValueError(f"setpoint event: {target!r} is not a grid-forming converter")
            sel = np.full(self.gfr.n, np.nan)
            w, e = sel.copy(), sel.copy()
            w[k] = params.get("omega_star", np.nan)
            e[k] = params.get("e_star", np.nan)
            return self.set_setpoints(x, w, e), False
        opened = []
        if kind in ("load_scale", "load_set"):
            if what != "load":
                raise ValueError(f"{kind} event: {target!r} is not a load")
            ks = [i for i, n in enumerate(self.br.name) if n in (target, target + "/R")]
            if kind == "load_scale":  # relative to the load as given: factor 1 restores it
                f = float(params["factor"])
                if f <= 0:
                    raise ValueError(f"load_scale factor must be positive, got {f}")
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
            b = {"gfr": lambda: self.gfr_br[k], "grid": lambda: self.grid_br[k]}.get(what, lambda: k)()
            if self.br.closed[b] and not closed:
                opened = [b]
            self.br.closed[b] = closed
            if what == "gfr":
                self.system.gfr.pcc_closed[k] = closed
                if kind == "trip":
                    self.gfr.in_service[k] = False
        else:
            raise ValueError(f"unknown event kind {kind!r}")
        self._rebuild()
        return self._open_branches(x, opened), True

    def _open_branches(self, x: np.ndarray, opened: list[int]) -> np.ndarray:
        """Zero the currents of opened dynamic branches and restore KCL at index-2 buses with the
        smallest L-weighted change of the other branch currents (flux-linkage conservation at the
        switching instant: the ideal breaker's impulse redistributes the interrupted current)."""
        L = self.layout
        x = x.copy()
        d, q = _pairs(L.branch_slice)
        i = x[d] + 1j * x[q]
        for b in opened:
            pos = np.flatnonzero(L.branch_states == b)
            i[pos] = 0.0
        i[~self.br.closed[L.branch_states]] = 0.0
        rows2 = self.alg.rows2
        if rows2.size:
            A2 = self.alg.Ad[rows2]
            res = -(A2 @ i[self._dyn_pos])
            if np.max(np.abs(res), initial=0.0) > 0:
                w = self.br.l[self.alg.dyn]
                S = (A2 @ (A2.T.multiply(1.0 / w[:, None]))).toarray()
                lam = np.linalg.lstsq(S, res, rcond=None)[0]
                i[self._dyn_pos] += (A2.T @ lam) / w
        x[d], x[q] = i.real, i.imag
        return x
