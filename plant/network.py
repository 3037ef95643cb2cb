"""The AC network as one vectorised block of R-L branches and bus nodes, in the common frame.

Every current path is an R-L branch ((2.14)-(2.21), (2.30), (A.1)-(A.4)): lines, loads (to ground),
each GFr's coupling inductor L_c (our choice, as VFlexP's block: in the common frame, an exact change
of variables of the own-frame equation), the main grid's
impedance, a synchronous machine's stator. A branch is dynamic (its current is a state,
(L/omega_b) di/dt = v_from - v_to - R i - j omega_com L i) or static (B.9, i = v / (R + j omega L)).

Nodes are the AC buses followed by the *terminal nodes* of voltage-type devices (a GFr's filter
capacitor, a grid source, a machine EMF), whose voltage the device states fix. A bus with a shunt
capacitance has a voltage state ((2.31), the VFlexP tiny-shunt option); every other bus voltage is
algebraic. The algebraic voltages solve one linear system per right-hand-side evaluation
(``BusAlgebra``): KCL itself at a bus touched by a static element (index 1), the time derivative of
KCL at a bus joined only by dynamic branches (index 2, exact KCL by index reduction: our
formulation; a shunt resistor at every bus instead biases P and makes adaptive solvers crawl).
Linear methods preserve the KCL invariant of index-2 buses.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike

from gridswarm.errors import ModelError

GROUND = -1


@dataclass
class Branches:
    """All R-L branches; ``to == GROUND`` for shunt branches (loads)."""

    name: list[str]
    frm: np.ndarray  # node index
    to: np.ndarray  # node index or GROUND
    r: np.ndarray  # pu
    l: np.ndarray  # noqa: E741 (L) pu (reactance at base frequency)
    dynamic: np.ndarray  # bool
    closed: np.ndarray  # bool
    kind: list[str] = field(default_factory=list)  # "line", "load", "coupling", "grid", "stator"

    @property
    def n(self) -> int:
        return len(self.name)

    def add(
        self,
        name: Sequence[str],
        frm: ArrayLike,
        to: ArrayLike,
        r: ArrayLike,
        l: ArrayLike,  # noqa: E741 (L)
        dynamic: ArrayLike,
        closed: ArrayLike,
        kind: str,
    ) -> np.ndarray:
        """Append branches; returns their indices. A branch without inductance is static (a resistor
        has no state)."""
        k = np.arange(self.n, self.n + len(name))
        dynamic = np.asarray(dynamic, bool) & (np.asarray(l, float) > 0)
        self.name += list(name)
        self.kind += [kind] * len(name)
        self.frm = np.concatenate([self.frm, np.asarray(frm, int)])
        self.to = np.concatenate([self.to, np.asarray(to, int)])
        self.r = np.concatenate([self.r, np.asarray(r, float)])
        self.l = np.concatenate([self.l, np.asarray(l, float)])
        self.dynamic = np.concatenate([self.dynamic, np.asarray(dynamic, bool)])
        self.closed = np.concatenate([self.closed, np.asarray(closed, bool)])
        return k

    @classmethod
    def empty(cls) -> Branches:
        z = np.zeros(0)
        return cls([], z.astype(int), z.astype(int), z, z, z.astype(bool), z.astype(bool), [])


def incidence(frm: np.ndarray, to: np.ndarray, n_nodes: int) -> sp.csr_matrix:
    """Node-branch incidence: +1 at the from node, -1 at the to node (ground rows dropped)."""
    nb = frm.shape[0]
    rows = np.concatenate([frm, to])
    cols = np.concatenate([np.arange(nb), np.arange(nb)])
    vals = np.concatenate([np.ones(nb), -np.ones(nb)])
    keep = rows >= 0
    return sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(n_nodes, nb))


class BusAlgebra:
    """Solves the algebraic bus voltages for given states (complex, common frame, pu).

    Unknowns: voltages of buses without a capacitance state. With ``Ad`` the incidence of closed
    dynamic branches, ``As`` of closed static ones, and ``a = omega_b / L`` per dynamic branch:

    * index-1 bus (touches a static branch or a shunt G): KCL,
      ``(As Ys As^T + G) v = inj - Ad i_d``;
    * index-2 bus: d/dt of KCL, ``Ad diag(a) Ad^T v = d inj/dt + Ad (a R + j omega_b omega_com) i_d``.

    Current-type device injections (``inj``) must sit at index-1 or capacitor buses (their time
    derivative would make the index-2 rows nonlinear); the constructor checks it.
    """

    def __init__(
        self,
        br: Branches,
        n_nodes: int,
        n_bus: int,
        bus_g: np.ndarray,
        bus_c: np.ndarray,
        omega_b: float,
        injection_buses: np.ndarray,
    ):
        self.n_nodes, self.n_bus = n_nodes, n_bus
        on = br.closed
        self.dyn = np.flatnonzero(on & br.dynamic)
        self.sta = np.flatnonzero(on & ~br.dynamic)
        self.Ad = incidence(br.frm[self.dyn], br.to[self.dyn], n_nodes)
        self.As = incidence(br.frm[self.sta], br.to[self.sta], n_nodes)
        self.a = omega_b / br.l[self.dyn]
        self.r_dyn = br.r[self.dyn]
        # Static branches (B.9) use the base-frequency reactance: our choice, VFlexP's level "static"
        # (its "static omega" would use the frame speed omega(t)).
        self.ys = 1.0 / (br.r[self.sta] + 1j * br.l[self.sta])
        self.omega_b = omega_b
        is_bus = np.arange(n_nodes) < n_bus
        g = np.zeros(n_nodes)
        g[:n_bus] = bus_g
        c = np.zeros(n_nodes)
        c[:n_bus] = bus_c
        touched_static = (abs(self.As).sum(axis=1).A1 > 0) | (g != 0)
        touched_dyn = abs(self.Ad).sum(axis=1).A1 > 0
        self.alg = np.flatnonzero(is_bus & (c == 0) & (touched_static | touched_dyn))
        self.isolated = np.flatnonzero(is_bus & (c == 0) & ~touched_static & ~touched_dyn)
        idx1 = touched_static[self.alg]
        bad = np.intersect1d(injection_buses, self.alg[~idx1])
        if bad.size:
            raise ModelError(
                f"bus index {bad.tolist()} carries a current-type injection but has neither a "
                "shunt capacitance nor a static element; give it a (tiny) shunt capacitor"
            )
        self.known = np.setdiff1d(np.arange(n_nodes), np.concatenate([self.alg, self.isolated]))
        rows1, rows2 = self.alg[idx1], self.alg[~idx1]
        self.rows1, self.rows2 = rows1, rows2
        Ys = (self.As @ sp.diags(self.ys) @ self.As.T + sp.diags(g.astype(complex))).tocsr()
        K = (self.Ad @ sp.diags(self.a.astype(complex)) @ self.Ad.T).tocsr()
        M = sp.vstack([Ys[rows1], K[rows2]]).tocsc()
        self.M_known = M[:, self.known].tocsr()
        self.lu = None
        if self.alg.size:
            try:
                self.lu = spla.splu(M[:, self.alg].tocsc())
            except RuntimeError as exc:
                raise ModelError(
                    "the algebraic bus equations are singular: a part of the network has no voltage reference"
                ) from exc
        self.AdT, self.AsT = self.Ad.T.tocsr(), self.As.T.tocsr()
        self.Ad1 = self.Ad[rows1]
        self.Ad2_r = self.Ad[rows2] @ sp.diags(self.a * self.r_dyn)
        self.Ad2_w = self.Ad[rows2] * (1j * omega_b)

    def solve(
        self, v_nodes: np.ndarray, i_dyn: np.ndarray, inj: np.ndarray, dinj: np.ndarray, omega_com: float
    ) -> np.ndarray:
        """Fill the algebraic entries of ``v_nodes`` (known entries already set) and return it.

        ``i_dyn``: currents of the closed dynamic branches; ``inj``/``dinj``: net current-type
        injections into every node [pu] and their time derivatives [pu/s]."""
        if self.lu is None:
            return v_nodes
        rhs1 = inj[self.rows1] - self.Ad1 @ i_dyn
        rhs2 = self.Ad2_r @ i_dyn + omega_com * (self.Ad2_w @ i_dyn) + dinj[self.rows2]
        rhs = np.concatenate([rhs1, rhs2]) - self.M_known @ v_nodes[self.known]
        v_nodes[self.alg] = self.lu.solve(rhs)
        v_nodes[self.isolated] = 0.0
        return v_nodes

    def solve_jvp(
        self,
        dv_nodes: np.ndarray,
        v_nodes: np.ndarray,
        i_dyn: np.ndarray,
        di_dyn: np.ndarray,
        dinj: np.ndarray,
        omega_com: float,
        domega_com: np.ndarray,
        dadm: np.ndarray | None = None,
    ) -> np.ndarray:
        """Tangent of ``solve`` for k seed directions at once (last axis k): fill the algebraic rows of
        ``dv_nodes`` (n_nodes, k) (known rows already set) and return it. ``v_nodes`` is the solved
        value, ``di_dyn`` (n_dyn, k), ``dinj`` (n_nodes, k) the tangent injections, ``domega_com`` (k,),
        ``dadm`` (n_branches, k) optional relative admittance tangents (see ``admittance_tangents``).
        The same factored matrix, k right-hand sides; the omega_com term is bilinear. The injections'
        time derivative is zero here as in ``solve`` (current injections sit at index-1 buses)."""
        if self.lu is None:
            return dv_nodes
        i_dyn = i_dyn[:, None]
        # rhs1 = inj - Ad1 i_d (KCL at index-1 buses)
        drhs1 = dinj[self.rows1] - self.Ad1 @ di_dyn
        # rhs2 = Ad2 (a R) i_d + omega_com Ad2 (j omega_b) i_d (d/dt KCL at index-2 buses)
        drhs2 = (
            self.Ad2_r @ di_dyn
            + omega_com * (self.Ad2_w @ di_dyn)
            + (self.Ad2_w @ i_dyn) * np.asarray(domega_com)[None, :]
        )
        if dadm is not None:
            d_ys, d_a = self.admittance_tangents(dadm)
            # The matrix itself moves: d(Ys v) at index-1 rows, d(K v) at index-2 rows.
            drhs1 = drhs1 - (self.As[self.rows1] @ (d_ys * (self.AsT @ v_nodes)[:, None]))
            drhs2 = drhs2 - (self.Ad[self.rows2] @ (d_a * (self.AdT @ v_nodes)[:, None]))
        drhs = np.concatenate([drhs1, drhs2]) - self.M_known @ dv_nodes[self.known]
        dv_nodes[self.alg] = self.lu.solve(np.ascontiguousarray(drhs.astype(complex)))
        dv_nodes[self.isolated] = 0.0
        return dv_nodes

    def admittance_tangents(self, dadm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tangents of y_s and of a = omega_b / L for relative admittance changes ``dadm`` (n_branches,
        k): scaling a branch's admittance by (1 + u) divides R and L by it, so y_s and a scale with it
        while a R (the dynamic branch's time constant) stays."""
        return self.ys[:, None] * dadm[self.sta], self.a[:, None] * dadm[self.dyn]

    def static_currents(self, v_nodes: np.ndarray) -> np.ndarray:
        """i_s = y_s (As^T v) (B.9); also the tangent for v_nodes (n_nodes, k) (linear)."""
        ys = self.ys if v_nodes.ndim == 1 else self.ys[:, None]
        return ys * (self.AsT @ v_nodes)

    def dynamic_derivative(self, v_nodes: np.ndarray, i_dyn: np.ndarray, omega_com: float) -> np.ndarray:
        """d i/dt of the closed dynamic branches [pu/s], (2.30) in the common frame."""
        return self.a * (self.AdT @ v_nodes - self.r_dyn * i_dyn) - 1j * self.omega_b * omega_com * i_dyn

    def dynamic_derivative_jvp(
        self, dv_nodes: np.ndarray, i_dyn: np.ndarray, di_dyn: np.ndarray, omega_com: float, domega_com: np.ndarray
    ) -> np.ndarray:
        """Tangent of (2.30) for k directions: (n_dyn, k)."""
        a, r = self.a[:, None], self.r_dyn[:, None]
        # d/dt i = a (Ad^T v - R i) - j omega_b omega_com i  (product rule in omega_com i)
        return (
            a * (self.AdT @ dv_nodes - r * di_dyn)
            - 1j * self.omega_b * omega_com * di_dyn
            - 1j * self.omega_b * i_dyn[:, None] * np.asarray(domega_com)[None, :]
        )
