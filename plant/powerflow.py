"""Newton-Raphson power flow of AC and hybrid AC/DC systems: the first step of the initialisation of
§A.3.1 (VFlexP uses MATPOWER with FUBM; this is our own rectangular formulation of the same problem).

Formulation (rectangular, one joint Newton for AC and DC). The AC *nodes* are the buses followed by
one filter-capacitor node "PC" per connected GFr (voltage v_o, behind R_c + j omega L_c to its PCC)
and one source node per connected main grid with a non-zero impedance. Unknowns

    x = [e (N), f (N), omega, v_dc (N_dc), P_AC of the DC-voltage-controlling GFls]

with V = e + j f. Node injections are S = V conj(Y(omega) V)  (PF.1), where Y is the sparse nodal
admittance of Pi branches (r + j x omega, charging j b omega / 2 per end), coupling and grid
impedances, bus shunts g + j (b + c_extra) omega and constant-impedance loads. Each node contributes
two real equations chosen by its role:

    PQ bus        P = P_spec, Q = Q_spec                                            (PF.2)
    PV bus/PC     P = P_spec, |V| = v_set                                           (PF.3)
    reference     e = v cos(theta), f = v sin(theta)                                (PF.4)
    share PC i    m_P,i P_i = m_P,r P_r, n_Q,i Q_i = n_Q,r Q_r  (r: island reference) (PF.5)
    droop PC i    P_i = (omega*_i - omega) / m_P,i, |v_o,i| = E*_i - n_Q,i Q_i      (PF.6)
    dead island   e = f = 0 (no source at all: de-energised)                        (PF.7)

plus one frequency equation: omega = 1, or, in a droop-only island, the angle of its first droop
GFr equals theta_set, Im(v_o e^{-j theta}) = 0 (PF.8). DC side, per DC bus k (power form):

    v_k (G v)_k + P_p + I_i v_k - P_buck + sum P_DC = 0,  P_DC = P_AC + converter_loss(P_AC)  (PF.9)

with G from DC lines, bus conductances and constant-R loads (sized at 1 pu); a DC bus whose GFl
controls the DC voltage adds v_k = v_dc_ref and that GFl's P_AC becomes an unknown (PF.10).
The Jacobian is analytic and sparse: dS/de = diag(conj I) + diag(V) conj(Y),
dS/df = j (diag(conj I) - diag(V) conj(Y)), dS/domega = V conj(dY/domega V).

Choices: GFr P, Q are measured at the PC node (R_cf is inside the converter and not in the PF);
omega is 1 pu unless a droop-only island sets it (a grid's f_pu is not used); a load with
``v_sizing`` NaN or ``constant_power`` is constant P/Q here and is reported with the impedance that
draws that power at the PF voltage and omega; an island without any source is de-energised, not an
error; an energised island without a voltage reference is (PowerFlowError).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components

from gridswarm.errors import ModelError

from .system import GFl, MainGrid, System

GFR_ROLES = ("share", "slack", "pq", "pv", "droop")
SG_ROLES = ("slack", "pv")


class PowerFlowError(ModelError):
    """The power-flow problem is ill-posed (not square, no reference, conflicting sources)."""


def converter_loss(p_ac, a, b, c):
    """Interlinking-converter loss (A.6) with |P_AC|: a + b |P_AC| + c P_AC^2. Our choice: (A.6) is
    written with a signed P_AC, whose linear term would turn negative in rectifier mode."""
    return a + b * np.abs(p_ac) + c * np.square(p_ac)


def _loss_slope(p_ac, b, c):
    return b * np.sign(p_ac) + 2.0 * c * p_ac


@dataclass
class PowerFlowResult:
    """Power-flow solution, pu on the case bases, phasors in the common frame.

    Power conventions: GFr ``p``, ``q`` at the PC node, v_o conj(i_o) (where the droop measures
    them, Fig. 2.12); GFl, SG and
    grid ``p``, ``q`` are injections into their bus; loads ``p``, ``q`` are drawn. ``br_i`` is the
    series current from -> to (charging excluded; zero for open branches), ``dc_i`` the DC line
    current from -> to. ``loss_p``/``loss_q``: sum over the closed branches (including their
    charging) and the GFr coupling impedances; loads, bus shunts and the grid source impedances
    (grid p, q are taken at the bus) are excluded, so that sum(gfr_p) + sum(sg_p) + sum(grid_p) +
    sum(gfl_p) = sum(load_p) + loss_p + bus-shunt power. An open GFr reports its no-load state
    v_o = v_set e^{j theta_set}, i_o = 0.
    """

    v_bus: np.ndarray
    omega: float
    gfr_v_o: np.ndarray
    gfr_p: np.ndarray
    gfr_q: np.ndarray
    gfr_i_o: np.ndarray
    gfl_p: np.ndarray
    gfl_q: np.ndarray
    sg_p: np.ndarray
    sg_q: np.ndarray
    grid_p: np.ndarray
    grid_q: np.ndarray
    load_r: np.ndarray  # sized series/parallel R [pu]
    load_x: np.ndarray  # sized X at base frequency (= L) [pu]
    load_p: np.ndarray
    load_q: np.ndarray
    br_i: np.ndarray
    v_dc: np.ndarray
    dc_i: np.ndarray
    gfl_p_dc: np.ndarray  # power drawn from the DC bus, P_AC + P_loss (0 without DC side)
    loss_p: float
    loss_q: float
    iterations: int
    converged: bool
    mismatch: float


def _load_impedance(p, q, v, parallel):
    """Series (R + jX) or parallel (R || jX) load drawing p + jq at |V| = v (the re-sizing of §A.3.1)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        s2 = p * p + q * q
        r = np.where(parallel, v * v / p, v * v * p / s2)
        x = np.where(parallel, v * v / q, v * v * q / s2)
        dead = ~parallel & (s2 == 0)
    return np.where(dead, np.inf, r), np.where(dead, np.inf, x)


def _load_admittance(r, x, w, parallel):
    """Y(omega) of a sized load and dY/domega."""
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = r + 1j * x * w
        ys = np.where(np.isinf(r) | np.isinf(x), 0.0, 1.0 / zs)
        dys = -1j * x * ys * ys
        g = np.where(np.isinf(r), 0.0, 1.0 / r)
        bl = np.where(np.isinf(x), 0.0, 1.0 / (x * w))
        yp = g - 1j * bl
        dyp = 1j * bl / w
    return np.where(parallel, yp, ys), np.where(parallel, dyp, np.nan_to_num(dys))


def _no_gfl() -> GFl:
    """An empty GFl table: the power flow indexes it like any other (a DC network may have no
    interlinking converter)."""
    f, i, b = np.zeros(0), np.zeros(0, int), np.zeros(0, bool)
    return GFl([], i, f, f, f, f, f, f, f, f, b, i, f, f, f, f, f, f, b)


class _Problem:
    """Index bookkeeping, residual and Jacobian of one system."""

    def __init__(self, s: System):
        self.s = s
        self.gfl = s.gfl if s.gfl is not None else _no_gfl()
        net, ld = s.net, s.loads
        n = net.n_bus
        gfr_on = np.flatnonzero(s.gfr.pcc_closed) if s.gfr else np.zeros(0, int)
        grid_on = np.flatnonzero(s.grid.closed) if s.grid else np.zeros(0, int)
        zg = (s.grid.r[grid_on] ** 2 + s.grid.x[grid_on] ** 2) if s.grid else np.zeros(0)
        grid_node = grid_on[zg > 0]  # grids with their own source node
        self.gfr_on, self.grid_on, self.grid_node = gfr_on, grid_on, grid_node
        self.gfr_pc = np.full(s.gfr.n if s.gfr else 0, -1)
        self.gfr_pc[gfr_on] = n + np.arange(gfr_on.size)
        self.grid_src = np.full(s.grid.n if s.grid else 0, -1)
        self.grid_src[grid_node] = n + gfr_on.size + np.arange(grid_node.size)
        self.N = N = n + gfr_on.size + grid_node.size

        # series elements: closed branches, GFr couplings, grid impedances
        br = np.flatnonzero(net.br_closed)
        self.br_on = br
        self.se_f = np.concatenate([net.br_from[br], self.gfr_pc[gfr_on], self.grid_src[grid_node]]).astype(int)
        self.se_t = np.concatenate(
            [net.br_to[br], s.gfr.bus[gfr_on] if s.gfr else [], s.grid.bus[grid_node] if s.grid else []]
        ).astype(int)
        self.se_r = np.concatenate(
            [net.br_r[br], s.gfr.r_c[gfr_on] if s.gfr else [], s.grid.r[grid_node] if s.grid else []]
        )
        self.se_x = np.concatenate(
            [net.br_x[br], s.gfr.l_c[gfr_on] if s.gfr else [], s.grid.x[grid_node] if s.grid else []]
        )
        self.se_b = np.concatenate([net.br_b[br], np.zeros(gfr_on.size + grid_node.size)])

        # islands and live/dead classification
        adj = sp.coo_matrix((np.ones(self.se_f.size), (self.se_f, self.se_t)), shape=(N, N))
        self.n_isl, self.isl = connected_components(adj, directed=False)
        live_nodes = list(self.gfr_pc[gfr_on]) + list(self.grid_src[grid_node])
        live_nodes += list(s.grid.bus[grid_on]) if s.grid else []
        live_nodes += list(s.sg.bus) if s.sg else []
        live_nodes += list(s.gfl.bus[s.gfl.closed]) if s.gfl else []
        self.live = np.zeros(self.n_isl, bool)
        self.live[self.isl[np.asarray(live_nodes, int)]] = True
        node_live = self.live[self.isl]

        # loads: constant impedance in Y, or constant P/Q in S_spec
        on = ld.closed & node_live[ld.bus]
        self.load_on = on
        self.load_pq = on & (ld.constant_power | np.isnan(ld.v_sizing))
        self.load_z = on & ~self.load_pq
        self.load_rz, self.load_xz = _load_impedance(ld.p, ld.q, np.nan_to_num(ld.v_sizing, nan=1.0), ld.parallel)

        self._assign_roles()
        self._dc_setup()
        self.C, self.Cp, self.rhs = self._equations()

    # ----------------------------------------------------------------------------------- roles
    def _assign_roles(self):  # noqa: C901
        s, N = self.s, self.N
        kind = np.array(["pq"] * N, dtype=object)
        kind[~self.live[self.isl]] = "dead"
        self.vset, self.th = np.ones(N), np.zeros(N)
        self.sspec = np.zeros(N, complex)
        self.ref = np.full(N, -1)  # share reference node
        self.mp, self.nq = np.zeros(N), np.zeros(N)
        self.wstar, self.estar = np.zeros(N), np.zeros(N)
        owner: dict[int, str] = {}  # node -> name of the source fixing its voltage

        def fix(node, k, v, th, who):
            if node in owner:
                raise PowerFlowError(
                    f"node {self._node_name(node)} has more than one voltage-controlling source: "
                    f"{owner[node]} and {who}"
                )
            owner[node] = who
            kind[node], self.vset[node], self.th[node] = k, v, th

        ld = s.loads
        np.add.at(self.sspec, ld.bus[self.load_pq], -(ld.p + 1j * ld.q)[self.load_pq])
        g = self.gfl
        self.dc_ctrl = np.flatnonzero(g.closed & (g.k_i_dc > 0) & (g.dc_bus >= 0))
        const = g.closed.copy()
        const[self.dc_ctrl] = False
        np.add.at(self.sspec, g.bus[const], (g.p_ref + 1j * g.q_ref)[const])
        np.add.at(self.sspec, g.bus[self.dc_ctrl], 1j * g.q_ref[self.dc_ctrl])
        self.sspec_other = self.sspec.copy()  # S_spec without SG set points (for SG residuals)
        if s.grid:
            for i in self.grid_on:
                node = self.grid_src[i] if self.grid_src[i] >= 0 else s.grid.bus[i]
                fix(node, "vt", s.grid.v[i], s.grid.theta[i], s.grid.names[i])
        if s.sg:
            for i, role in enumerate(s.sg.pf):
                if role not in SG_ROLES:
                    raise PowerFlowError(f"SG {s.sg.names[i]}: power-flow role {role!r} not in {SG_ROLES}")
                b = s.sg.bus[i]
                fix(b, "vt" if role == "slack" else "pv", s.sg.v_set[i], s.sg.theta_set[i], s.sg.names[i])
                if role == "pv":
                    self.sspec[b] += s.sg.p_set[i]
        shares: dict[int, list[tuple[int, int]]] = {}  # island -> (PC node, GFr index) of its sharing GFr
        droops: dict[int, list[int]] = {}  # island -> PC nodes of its droop GFr
        if s.gfr:
            gf = s.gfr
            for i in self.gfr_on:
                role, k = gf.pf[i], self.gfr_pc[i]
                if role not in GFR_ROLES:
                    raise PowerFlowError(f"GFr {gf.names[i]}: power-flow role {role!r} not in {GFR_ROLES}")
                self.mp[k], self.nq[k] = gf.m_p[i], gf.n_q[i]
                if role == "slack":
                    fix(k, "vt", gf.v_set[i], gf.theta_set[i], gf.names[i])
                elif role == "pq":
                    self.sspec[k] = gf.p_set[i] + 1j * gf.q_set[i]
                elif role == "pv":
                    fix(k, "pv", gf.v_set[i], 0.0, gf.names[i])
                    self.sspec[k] = gf.p_set[i]
                elif role == "droop":
                    kind[k], self.wstar[k], self.estar[k], self.th[k] = (
                        "droop",
                        gf.omega_star[i],
                        gf.e_star[i],
                        gf.theta_set[i],
                    )
                    droops.setdefault(int(self.isl[k]), []).append(int(k))
                else:
                    shares.setdefault(int(self.isl[k]), []).append((int(k), int(i)))
            for members in shares.values():
                (r, i0), rest = members[0], members[1:]
                fix(r, "vt", gf.v_set[i0], gf.theta_set[i0], gf.names[i0])
                for k, _ in rest:
                    kind[k], self.ref[k] = "share", r
        fixed_isl = {self.isl[k] for k in owner if kind[k] == "vt"}
        self.w_ref = -1  # node whose angle closes the frequency equation (PF.8)
        for isl in map(int, np.flatnonzero(self.live)):
            if isl in fixed_isl:
                continue
            if isl not in droops:
                raise PowerFlowError(
                    f"island with buses {self._island_buses(isl)} has no voltage reference "
                    "(no slack, sharing, droop GFr, SG slack or main grid)"
                )
            if self.w_ref >= 0 or self.live.sum() > 1:
                raise PowerFlowError(
                    f"droop-only island with buses {self._island_buses(isl)} needs its own frequency; "
                    "the power flow has one omega, so it must be the only energised island"
                )
            self.w_ref = droops[isl][0]
        self.kind = kind

    def _node_name(self, k):
        n = self.s.net.n_bus
        return f"bus {self.s.net.bus_ids[k]}" if k < n else f"internal node {k}"

    def _island_buses(self, isl):
        k = np.flatnonzero(self.isl[: self.s.net.n_bus] == isl)
        return [int(b) for b in self.s.net.bus_ids[k]]

    # -------------------------------------------------------------------------------------- DC
    def _dc_setup(self):
        s, g = self.s, self.gfl
        ic = np.flatnonzero(g.closed & (g.dc_bus >= 0))
        if ic.size and s.dc is None:
            raise PowerFlowError(f"GFl {[g.names[i] for i in ic]} have a DC bus but the system has no DC network")
        self.ic = ic  # interlinking converters with a DC side
        dc = s.dc
        nd = dc.n_bus if dc is not None else 0
        self.nd = nd
        if dc is None or nd == 0:
            return
        slack_bus = g.dc_bus[self.dc_ctrl]
        if np.unique(slack_bus).size != slack_bus.size:
            raise PowerFlowError(f"DC bus(es) {sorted(set(dc.bus_ids[slack_bus]))} controlled by more than one GFl")
        kinds = np.asarray(dc.load_kind)
        if not set(kinds) <= {"r", "p", "i"}:
            raise PowerFlowError(f"DC load kinds {sorted(set(kinds) - {'r', 'p', 'i'})} not in ('r', 'p', 'i')")
        gl = 1.0 / dc.line_r
        m = np.arange(gl.size)
        A = sp.csr_matrix(
            (np.r_[np.ones_like(gl), -np.ones_like(gl)], (np.r_[dc.line_from, dc.line_to], np.r_[m, m])),
            shape=(nd, gl.size),
        )
        gr = np.bincount(dc.load_bus[kinds == "r"], dc.load_p[kinds == "r"], nd)
        self.G = (A @ sp.diags(gl) @ A.T + sp.diags(dc.bus_g + gr)).tocsr()
        self.dc_pp = np.bincount(dc.load_bus[kinds == "p"], dc.load_p[kinds == "p"], nd)
        self.dc_ii = np.bincount(dc.load_bus[kinds == "i"], dc.load_p[kinds == "i"], nd)
        self.dc_buck = np.bincount(s.buck.dc_bus, s.buck.p_ref, nd) if s.buck else np.zeros(nd)

    # ------------------------------------------------------------------------------- residual
    def _equations(self):
        """Constant selector C, pac coupling Cp and right-hand side: F_ac = C z + Cp pac - rhs,
        z = [P, Q, e, f, |V|] per node and omega (PF.2)-(PF.8)."""
        N, k = self.N, self.kind
        iP, iQ, iE, iF, iA, iW = 0, N, 2 * N, 3 * N, 4 * N, 5 * N
        nodes = np.arange(N)
        rows, cols, vals = [], [], []
        rhs = np.zeros(2 * N + 1)

        def put(row, col, val):
            row = np.atleast_1d(row)
            rows.append(row)
            cols.append(np.atleast_1d(col))
            vals.append(np.broadcast_to(val, row.shape))

        for kinds, c1, c2 in ((("pq",), iP, iQ), (("pv",), iP, iA), (("vt", "dead"), iE, iF)):
            m = nodes[np.isin(k, kinds)]
            put(2 * m, c1 + m, 1.0), put(2 * m + 1, c2 + m, 1.0)
        m = nodes[np.isin(k, ("pq", "pv"))]
        rhs[2 * m] = self.sspec.real[m]
        m = nodes[k == "pq"]
        rhs[2 * m + 1] = self.sspec.imag[m]
        m = nodes[k == "pv"]
        rhs[2 * m + 1] = self.vset[m]
        m = nodes[k == "vt"]
        rhs[2 * m], rhs[2 * m + 1] = self.vset[m] * np.cos(self.th[m]), self.vset[m] * np.sin(self.th[m])
        m = nodes[k == "share"]
        r = self.ref[m]
        put(2 * m, iP + m, self.mp[m]), put(2 * m, iP + r, -self.mp[r])
        put(2 * m + 1, iQ + m, self.nq[m]), put(2 * m + 1, iQ + r, -self.nq[r])
        m = nodes[k == "droop"]
        put(2 * m, iP + m, 1.0), put(2 * m, np.full(m.size, iW), 1.0 / self.mp[m])
        put(2 * m + 1, iA + m, 1.0), put(2 * m + 1, iQ + m, self.nq[m])
        rhs[2 * m], rhs[2 * m + 1] = self.wstar[m] / self.mp[m], self.estar[m]
        if self.w_ref >= 0:
            kr, th = self.w_ref, self.th[self.w_ref]
            put([2 * N, 2 * N], [iE + kr, iF + kr], np.array([-np.sin(th), np.cos(th)]))
        else:
            put(2 * N, iW, 1.0)
            rhs[2 * N] = 1.0
        C = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(2 * N + 1, 5 * N + 1)
        )
        ns = self.dc_ctrl.size
        bus = self.gfl.bus[self.dc_ctrl]
        p_row = np.isin(k[bus], ("pq", "pv")).astype(float)  # at a reference bus P_AC only moves the slack
        Cp = sp.csr_matrix((-p_row, (2 * bus, np.arange(ns))), shape=(2 * N + 1, ns))
        return C, Cp, rhs

    def admittance(self, w):
        """Y(omega) and dY/domega of the extended node set (PF.1)."""
        N, f, t = self.N, self.se_f, self.se_t
        z = self.se_r + 1j * self.se_x * w
        y, dy = 1.0 / z, -1j * self.se_x / z**2
        net, ld = self.s.net, self.s.loads
        n, lz = net.n_bus, self.load_z
        bsh = net.bus_b + net.bus_c_extra
        yl, dyl = _load_admittance(self.load_rz[lz], self.load_xz[lz], w, ld.parallel[lz])
        d, dd = np.zeros(N, complex), np.zeros(N, complex)
        np.add.at(d, np.arange(n), net.bus_g + 1j * bsh * w)
        np.add.at(dd, np.arange(n), 1j * bsh)
        np.add.at(d, ld.bus[lz], yl)
        np.add.at(dd, ld.bus[lz], dyl)
        rows = np.r_[f, t, f, t, np.arange(N)]
        cols = np.r_[f, t, t, f, np.arange(N)]
        half = 0.5j * self.se_b
        Y = sp.csr_matrix((np.r_[y + half * w, y + half * w, -y, -y, d], (rows, cols)), shape=(N, N))
        dY = sp.csr_matrix((np.r_[dy + half, dy + half, -dy, -dy, dd], (rows, cols)), shape=(N, N))
        return Y, dY

    def x0(self):
        """Flat start; reference nodes at their set points, DC slacks at v_dc_ref."""
        vt = self.kind == "vt"
        e = np.where(self.kind == "dead", 0.0, 1.0)
        e[vt] = self.vset[vt] * np.cos(self.th[vt])
        f = np.where(vt, self.vset * np.sin(self.th), 0.0)
        vdc = np.ones(self.nd)
        g = self.gfl
        if self.nd:
            vdc[g.dc_bus[self.dc_ctrl]] = g.v_dc_ref[self.dc_ctrl]
        return np.r_[e, f, 1.0, vdc, g.p_ref[self.dc_ctrl]]

    def split(self, x):
        N, nd = self.N, self.nd
        return x[:N] + 1j * x[N : 2 * N], x[2 * N], x[2 * N + 1 : 2 * N + 1 + nd], x[2 * N + 1 + nd :]

    def residual(self, x):
        """F(x) and the sparse Jacobian dF/dx, (PF.1)-(PF.10)."""
        N, nd, ns = self.N, self.nd, self.dc_ctrl.size
        V, w, vdc, pac = self.split(x)
        Y, dY = self.admittance(w)
        I_node = Y @ V  # injected currents
        S = V * np.conj(I_node)
        a = np.abs(V)
        ia = np.divide(1.0, a, out=np.zeros(N), where=a > 0)
        z = np.r_[S.real, S.imag, V.real, V.imag, a, w]
        dI, dV = sp.diags(np.conj(I_node)), sp.diags(V) @ Y.conj()
        dSe, dSf, dSw = dI + dV, 1j * (dI - dV), (V * np.conj(dY @ V))[:, None]
        one, zero, col0 = sp.identity(N), sp.csr_matrix((N, N)), sp.csr_matrix((N, 1))
        Jz = sp.bmat(
            [
                [dSe.real, dSf.real, dSw.real],
                [dSe.imag, dSf.imag, dSw.imag],
                [one, zero, col0],
                [zero, one, col0],
                [sp.diags(V.real * ia), sp.diags(V.imag * ia), col0],
                [sp.csr_matrix((1, N)), sp.csr_matrix((1, N)), sp.csr_matrix(np.ones((1, 1)))],
            ]
        )
        F_ac = self.C @ z + self.Cp @ pac - self.rhs
        F_dc, J_dc_v, J_dc_p = self._dc(vdc, pac)
        J = sp.bmat(
            [
                [self.C @ Jz, sp.csr_matrix((2 * N + 1, nd)), self.Cp],
                [sp.csr_matrix((nd + ns, 2 * N + 1)), J_dc_v, J_dc_p],
            ],
            format="csc",
        )
        return np.r_[F_ac, F_dc], J

    def _dc(self, v, pac):
        """DC balance (PF.9) and DC-voltage set points (PF.10) with their Jacobians."""
        nd, ns = self.nd, self.dc_ctrl.size
        if nd == 0:
            return np.zeros(0), sp.csr_matrix((0, 0)), sp.csr_matrix((0, ns))
        g = self.gfl
        p_ac = self.p_ac_all(pac)
        pdc = p_ac + converter_loss(p_ac, g.loss_a, g.loss_b, g.loss_c)
        Gv = self.G @ v
        F = v * Gv + self.dc_pp + self.dc_ii * v - self.dc_buck + np.bincount(g.dc_bus[self.ic], pdc[self.ic], nd)
        Jv = sp.diags(Gv + self.dc_ii) + sp.diags(v) @ self.G
        cb, c = g.dc_bus[self.dc_ctrl], self.dc_ctrl
        Jp = sp.csr_matrix((1.0 + _loss_slope(pac, g.loss_b[c], g.loss_c[c]), (cb, np.arange(ns))), shape=(nd, ns))
        Jsv = sp.csr_matrix((np.ones(ns), (np.arange(ns), cb)), shape=(ns, nd))
        return np.r_[F, v[cb] - g.v_dc_ref[c]], sp.vstack([Jv, Jsv]), sp.vstack([Jp, sp.csr_matrix((ns, ns))])

    def p_ac_all(self, pac):
        """AC power of every GFl: p_ref, or the unknown P_AC of the DC-voltage controllers."""
        g = self.gfl
        p = np.where(g.closed, g.p_ref, 0.0)
        p[self.dc_ctrl] = pac
        return p

    # --------------------------------------------------------------------------------- result
    def result(self, x: np.ndarray, iterations: int, converged: bool, mismatch: float) -> PowerFlowResult:
        s, n, N = self.s, self.s.net.n_bus, self.N
        V, w, vdc, pac = self.split(x)
        Y, _ = self.admittance(w)
        S = V * np.conj(Y @ V)
        pac_bus = self.gfl.bus[self.dc_ctrl]
        # what a voltage-fixing source at a bus injects: all that the specified injections leave
        s_src = S - self.sspec_other - np.bincount(pac_bus, pac, N)

        # series currents and losses
        zs = self.se_r + 1j * self.se_x * w
        i_se = (V[self.se_f] - V[self.se_t]) / zs
        loss = np.abs(V[self.se_f] - V[self.se_t]) ** 2 / np.conj(zs) - 0.5j * self.se_b * w * (
            np.abs(V[self.se_f]) ** 2 + np.abs(V[self.se_t]) ** 2
        )
        nb = self.br_on.size
        ncl = nb + self.gfr_on.size  # loss elements: branches and couplings, not grid impedances
        br_i = np.zeros(s.net.n_branch, complex)
        br_i[self.br_on] = i_se[:nb]

        gf = s.gfr
        ng = gf.n if gf else 0
        v_o = (gf.v_set * np.exp(1j * gf.theta_set)).astype(complex) if gf else np.zeros(0, complex)
        i_o = np.zeros(ng, complex)
        if ng:
            v_o[self.gfr_on] = V[self.gfr_pc[self.gfr_on]]
            i_o[self.gfr_on] = i_se[nb : nb + self.gfr_on.size]
        s_o = v_o * np.conj(i_o)

        gr = s.grid
        s_grid = np.zeros(gr.n if gr else 0, complex)
        if gr:
            s_grid[self.grid_on] = s_src[gr.bus[self.grid_on]]  # zero-impedance grids: bus residual
            gn = self.grid_node
            s_grid[gn] = V[gr.bus[gn]] * np.conj(i_se[nb + self.gfr_on.size :])
        s_sg = s_src[s.sg.bus] if s.sg else np.zeros(0, complex)

        g = self.gfl
        p_gfl = self.p_ac_all(pac)
        q_gfl = np.where(g.closed, g.q_ref, 0.0)
        p_dc = np.zeros(g.n)
        if self.ic.size:
            p_dc[self.ic] = p_gfl[self.ic] + converter_loss(
                p_gfl[self.ic], g.loss_a[self.ic], g.loss_b[self.ic], g.loss_c[self.ic]
            )

        ld = s.loads
        vl = np.abs(V[ld.bus])
        r, xl = self.load_rz.copy(), self.load_xz.copy()
        pq = self.load_pq
        r[pq], xl[pq] = _load_impedance(ld.p[pq], ld.q[pq], vl[pq], ld.parallel[pq])
        xl[pq] /= w  # sized at omega: X_L is the reactance at base frequency (= L)
        yl, _ = _load_admittance(r, xl, w, ld.parallel)
        s_load = np.where(self.load_on, vl**2 * np.conj(yl), 0.0)
        s_load[pq] = (ld.p + 1j * ld.q)[pq]

        dc = s.dc
        dc_i = (vdc[dc.line_from] - vdc[dc.line_to]) / dc.line_r if dc else np.zeros(0)
        return PowerFlowResult(
            v_bus=V[:n],
            omega=float(w),
            gfr_v_o=v_o,
            gfr_p=s_o.real,
            gfr_q=s_o.imag,
            gfr_i_o=i_o,
            gfl_p=p_gfl,
            gfl_q=q_gfl,
            sg_p=s_sg.real,
            sg_q=s_sg.imag,
            grid_p=s_grid.real,
            grid_q=s_grid.imag,
            load_r=r,
            load_x=xl,
            load_p=s_load.real,
            load_q=s_load.imag,
            br_i=br_i,
            v_dc=vdc,
            dc_i=dc_i,
            gfl_p_dc=p_dc,
            loss_p=float(loss[:ncl].real.sum()),
            loss_q=float(loss[:ncl].imag.sum()),
            iterations=iterations,
            converged=converged,
            mismatch=mismatch,
        )


def solve(system: System, *, tol: float = 1e-11, max_iter: int = 30) -> PowerFlowResult:
    """Joint AC/DC Newton-Raphson (one Newton over all unknowns, sparse LU per step).

    Stops when max |F| < ``tol`` (pu power, voltage or frequency), or when the Newton step has
    reached round-off with max |F| < 1e-8: |dx| <= 1e-13 (1 + |x|), or three steps in a row
    |dx| <= 1e-10 (1 + |x|) and no longer shrinking (each more than a tenth of the one before:
    Newton near a solution shrinks it quadratically, round-off does not). Very short lines or stiff
    sources (admittances ~1e6 pu) put the round-off floor of F above ``tol``, and it grows with the
    size of the network (the 690-bus ieee69x10 wanders at 2e-11..1e-10 pu with steps ~5e-13, where
    the 69-bus case happens to meet the first test). Returns
    ``converged=False`` after ``max_iter`` steps or a singular Jacobian. Raises :class:`PowerFlowError`
    if the problem is not
    square (an energised island without a voltage reference, two voltage sources on one node, ...).
    """
    prob = _Problem(system)
    x = prob.x0()
    F, J = prob.residual(x)
    it, at_roundoff, step, stalled = 0, False, np.inf, 0
    while np.max(np.abs(F), initial=0.0) >= tol and it < max_iter and not at_roundoff:
        dx = spla.spsolve(J, -F)
        if not np.all(np.isfinite(dx)):
            break
        x = x + dx
        it += 1
        F, J = prob.residual(x)
        scale = 1.0 + np.max(np.abs(x))
        last, step = step, np.max(np.abs(dx))
        stalled = stalled + 1 if step <= 1e-10 * scale and step > 0.1 * last else 0
        at_roundoff = step <= 1e-13 * scale or stalled >= 3
    mis = float(np.max(np.abs(F), initial=0.0))
    return prob.result(x, it, bool(mis < tol or (at_roundoff and mis < 1e-8)), mis)


def slack_only(system: System) -> System:
    """Copy with every converter, generator, grid and the DC side removed, a zero-impedance slack
    (1 pu, angle 0) at bus index 0 and every load constant P/Q (the Table C.2 values)."""
    loads = copy.deepcopy(system.loads)
    loads.constant_power = np.ones(loads.n, bool)
    one = lambda v: np.array([v], float)
    grid = MainGrid(
        names=["slack"],
        bus=np.array([0]),
        v=one(1.0),
        theta=one(0.0),
        f_pu=one(1.0),
        r=one(0.0),
        x=one(0.0),
        closed=np.array([True]),
    )
    return dataclasses.replace(
        system, net=copy.deepcopy(system.net), loads=loads, gfr=None, gfl=None, sg=None, grid=grid, dc=None, buck=None
    )


def report(system: System, result: PowerFlowResult) -> dict:
    """JSON contract of ``gridswarm powerflow --json``: buses, losses and source injections into
    their bus in kW/kVAr, in case order GFr, SG, grids, GFl (GFr also give p/q at the PC node)."""
    kw = system.bases.s_va / 1e3
    ids = system.net.bus_ids
    v = result.v_bus
    sources = []
    if system.gfr:
        g = system.gfr
        s_bus = v[g.bus] * np.conj(result.gfr_i_o)
        for i, name in enumerate(g.names):
            sources.append(
                {
                    "bus": int(ids[g.bus[i]]),
                    "name": name,
                    "kind": "gfr",
                    "p_kw": float(s_bus[i].real * kw),
                    "q_kvar": float(s_bus[i].imag * kw),
                    "p_pc_kw": float(result.gfr_p[i] * kw),
                    "q_pc_kvar": float(result.gfr_q[i] * kw),
                    "vo_pu": float(abs(result.gfr_v_o[i])),
                }
            )
    for kind, dev, p, q in (
        ("sg", system.sg, result.sg_p, result.sg_q),
        ("grid", system.grid, result.grid_p, result.grid_q),
        ("gfl", system.gfl, result.gfl_p, result.gfl_q),
    ):
        if dev is not None:
            sources += [
                {
                    "bus": int(ids[dev.bus[i]]),
                    "name": name,
                    "kind": kind,
                    "p_kw": float(p[i] * kw),
                    "q_kvar": float(q[i] * kw),
                }
                for i, name in enumerate(dev.names)
            ]
    return {
        "converged": bool(result.converged),
        "iterations": int(result.iterations),
        "buses": [
            {"bus": int(b), "vm_pu": float(abs(x)), "va_deg": float(np.degrees(np.angle(x)))} for b, x in zip(ids, v)
        ],
        "losses_kw": result.loss_p * kw,
        "losses_kvar": result.loss_q * kw,
        "sources": sources,
    }
