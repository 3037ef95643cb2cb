"""Initialisation from the power flow (§A.3.1): the state at which the model is at rest.

``initial_state(model)`` takes the branch currents and bus voltages of the power flow and each
block's closed form, then polishes the result with the model's own equations; ``rest_derivative``
is dx/dt of that steady state (zero at a 1 pu power flow, a rigid rotation otherwise). Units: pu,
seconds.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

from .assembly import pairs

if TYPE_CHECKING:
    from .model import Model

# Largest model whose initial state gets the least-squares polish (``initial_state``): a step
# costs 0.03 s at 337 states (the 69-bus case) and 0.7 s at 1015; the 690-bus case has 3388.
POLISH_MAX_STATES = 2000


def initial_state(model: Model, polish: bool = True) -> np.ndarray:
    """States from the power flow (§A.3.1, with each block's closed form): the steady state, in which dx/dt equals
    ``rest_derivative`` (zero at a 1 pu power flow, a rigid rotation otherwise) to round-off.

    The power flow is exact only to its round-off floor (~1e-11 pu with the 1e5-pu admittances of
    the shortest lines), which the fastest branch modes (omega_b / L ~ 1e5 1/s) amplify; with
    ``polish`` up to two least-squares Newton steps on the model's own equations lower the
    residual (on the 69-bus case from 1.9e-9 to 1.2e-9 per state), each kept only if it does.
    A step is a dense Jacobian and a dense least-squares solve, O(n^3): above
    ``POLISH_MAX_STATES`` states it is skipped (3388 states, the 690-bus case: about 13 s for a
    step that raised the residual)."""
    x = _from_power_flow(model)
    R, c = rest_operator(model)
    scale = None
    for _ in range(2 if polish and model.n <= POLISH_MAX_STATES else 0):
        g = model.rhs(0.0, x) - (R @ x + c)
        if np.max(np.abs(g)) < 1e-12:
            break
        J = model.jacobian(0.0, x) - R.toarray()
        # Judge the residual per state as g / (1 + |J_kk|): a state error, not a rate, so that the
        # very fast tiny-shunt and short-line modes do not dominate the comparison.
        scale = 1.0 + np.abs(np.diag(J)) if scale is None else scale
        x_new = x - np.linalg.lstsq(J, g, rcond=1e-12)[0]
        if np.max(np.abs(model.rhs(0.0, x_new) - (R @ x_new + c)) / scale) >= np.max(np.abs(g) / scale):
            break
        x = x_new
    return x


def rest_operator(model: Model) -> tuple[sp.csr_matrix, np.ndarray]:
    """(R, c) with rest(x) = R x + c. At a power-flow frequency omega != 1 pu in the fixed frame
    the steady state is a rigid rotation: network phasors (branch currents, bus voltages) turn at
    omega_b (omega - 1) rad/s and every frame angle grows at that rate; all else is at rest."""
    n, L = model.n, model.layout
    rate = model.omega_b * (model.pf.omega - 1.0) if model.frame_ref is None else 0.0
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


def rest_derivative(model: Model, x: np.ndarray) -> np.ndarray:
    """dx/dt of the steady state the power flow describes (zero at 1 pu): see ``rest_operator``."""
    R, c = rest_operator(model)
    return R @ x + c


def _from_power_flow(model: Model) -> np.ndarray:
    pf, L = model.pf, model.layout
    rot: complex = 1.0
    if model.frame_ref is not None:
        rot = model.frame_ref.reference_rotation(pf)
    v_bus = pf.v_bus * rot
    w = pf.omega  # reactances at the power-flow frequency (a droop island runs below 1 pu)
    i_br = np.zeros(model.br.n, complex)
    net = model.system.net
    zl = net.br_r + 1j * net.br_x * w
    i_br[model.line_br] = (v_bus[net.br_from] - v_bus[net.br_to]) / zl * net.br_closed
    loads = model.system.loads
    vl = v_bus[loads.bus] * loads.closed
    br = model.br
    ser = ~loads.parallel
    k = model.load_br[ser]
    i_br[k] = vl[ser] / (br.r[k] + 1j * w * br.l[k])
    k = model.load_br[loads.parallel]
    i_br[k] = vl[loads.parallel] / (1j * w * br.l[k])
    x = np.zeros(model.n)
    ctx: dict = {}
    for b, sl in zip(model.blocks, L.block_slices):
        x[sl] = b.initial(pf, rot, i_br, ctx)
    d, q = pairs(L.branch_slice)
    x[d], x[q] = i_br[L.branch_states].real, i_br[L.branch_states].imag
    cd, cq = pairs(L.buscap_slice)
    x[cd], x[cq] = v_bus[L.buscap_nodes].real, v_bus[L.buscap_nodes].imag
    return x
