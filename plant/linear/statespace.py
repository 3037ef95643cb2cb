"""Exact linearisation of the plant model (§A.3.2, (A.5)): x' = A x + B u, y = C x + D u at (t, x).

A is the model's exact Jacobian; B, C and D come from the same forward-mode tangents
(``Model.rhs_jvp``, ``Model.measurements_jvp``) seeded with the inputs, so no finite difference
enters. Inputs and outputs are named; units are those of the model (pu, seconds, rad).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from gridswarm.errors import InputError

if TYPE_CHECKING:
    from ..devices.base import Block
    from ..model import Model


class StateSpace(NamedTuple):
    """x' = A x + B u, y = C x + D u, with the names of the inputs u and the outputs y."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    inputs: list[str]
    outputs: list[str]


class _Seeds(NamedTuple):
    """The input directions: names, state seeds (n, m), bus-injection seeds (n_bus, m) and relative
    branch-admittance seeds (n_branches, m)."""

    names: list[str]
    dx: np.ndarray
    dinj: np.ndarray
    dadm: np.ndarray


def injection_buses_admissible(model: Model) -> np.ndarray:
    """AC buses where a current injection is a well-posed input: capacitor-state and index-1
    buses. At an index-2 bus (only inductive branches) exact KCL makes a current step an impulse
    in the bus voltage, so a constant injection there has no state-space input matrix."""
    ok = np.union1d(model.layout.buscap_nodes, model.alg.rows1)
    return ok[ok < model.n_bus]


def linearize(
    model: Model,
    t: float,
    x: np.ndarray,
    inputs: Sequence[str] = ("injection",),
    outputs: Sequence[str] = ("freq", "v", "p_f", "q_f"),
) -> StateSpace:
    """Exact linearisation of ``model`` at (t, x) (§A.3.2, (A.5)).

    inputs: "injection" (d and q current injections [pu] into every admissible AC bus, see
    ``injection_buses_admissible``; names "bus<id>/id", "bus<id>/iq"), "load" (the relative
    admittance change u of every load, all its branches scaled by 1 + u, so u = 0.1 is +10 % of
    P and Q at given voltage; names "<load>/scale"), "w_star"/"e_star" (the GFr
    set points, "<DG>/w*", "<DG>/E*": B holds the columns of A for those states, which stay in x
    with zero rows, as held set points). outputs: GFr measurement names ("freq", "v", "p_f", "q_f",
    "p", "q", "v_pcc", "theta_pcc", "theta_o", "w_star", "e_star"), one per GFr, named "<DG>/<name>"; other
    blocks' outputs prefixed with their kind as in ``measurements`` ("sg.freq", "gfl.p",
    "grid.p", "dc.v"), named "<device>/<name>" (or "<kind>[i]/<name>")."""
    x = np.asarray(x, float)
    n = model.n
    A = model.jacobian(t, x)
    u = _input_seeds(model, inputs)
    _, B = model.rhs_jvp(t, x, u.dx, dbus_injection=u.dinj, dadm=u.dadm)
    # Set points are states: their input columns act through x, so B takes A's columns and the
    # state itself is held (its row of A is zero in the open-loop plant).
    seeds = np.concatenate([np.eye(n), u.dx], axis=1)
    dinj_all = np.concatenate([np.zeros((model.n_bus, n), complex), u.dinj], axis=1)
    dadm_all = np.concatenate([np.zeros((model.br.n, n)), u.dadm], axis=1)
    _, dmeas = model.measurements_jvp(t, x, seeds, dbus_injection=dinj_all, dadm=dadm_all)
    out_names: list[str] = []
    C_rows, D_rows = [], []
    for o in outputs:
        if o not in dmeas:
            raise InputError(f"unknown output {o!r}: one of {sorted(dmeas)}")
        tan = np.atleast_2d(dmeas[o])
        kind, _, key = o.rpartition(".")
        blk: Block = model.need_gfr() if not kind else next(bl for bl in model.blocks if bl.kind == kind)
        dev = list(blk.names) if len(blk.names) == tan.shape[0] else [f"{kind}[{i}]" for i in range(tan.shape[0])]
        for i in range(tan.shape[0]):
            C_rows.append(tan[i, :n])
            D_rows.append(tan[i, n:])
            out_names.append(f"{dev[i]}/{key}")
    m = len(u.names)
    C = np.array(C_rows).reshape(len(out_names), n)
    D = np.array(D_rows).reshape(len(out_names), m)
    return StateSpace(A, B, C, D, u.names, out_names)


def _input_seeds(model: Model, inputs: Sequence[str]) -> _Seeds:
    names = model.layout.names
    in_names: list[str] = []
    dx_cols, dinj_cols, dadm_cols = [], [], []
    ids = model.system.net.bus_ids
    for inp in inputs:
        if inp == "injection":
            for bus in injection_buses_admissible(model):
                for sfx, val in (("id", 1.0), ("iq", 1j)):
                    e = np.zeros(model.n_bus, complex)
                    e[bus] = val
                    dinj_cols.append((len(in_names), e))
                    in_names.append(f"bus{ids[bus]}/{sfx}")
        elif inp == "load":
            for nm in model.load_names:
                dadm_cols.append((len(in_names), model.element_branches(nm)))
                in_names.append(f"{nm}/scale")
        elif inp in ("w_star", "e_star"):
            row = {"w_star": "w*", "e_star": "E*"}[inp]
            for nm in model.need_gfr().names:
                k = names.index(f"{nm}/{row}")
                dx_cols.append((len(in_names), k))
                in_names.append(f"{nm}/{row}")
        else:
            raise InputError(f"unknown input {inp!r}: use 'injection', 'load', 'w_star' or 'e_star'")
    m = len(in_names)
    dxu = np.zeros((model.n, m))
    for j, k in dx_cols:
        dxu[k, j] = 1.0
    dinj = np.zeros((model.n_bus, m), complex)
    for j, e in dinj_cols:
        dinj[:, j] = e
    dadm = np.zeros((model.br.n, m))
    for j, ks in dadm_cols:
        dadm[ks, j] = 1.0
    return _Seeds(in_names, dxu, dinj, dadm)
