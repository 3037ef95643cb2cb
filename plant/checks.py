"""Warnings about a legal but suspect operating point: the power flow's bus voltages outside the
usual band and loads that no source serves. Returned as one line each; the caller shows them."""

from __future__ import annotations

import numpy as np

from gridswarm.plant.powerflow import PowerFlowResult
from gridswarm.plant.system import System

V_LOW, V_HIGH = 0.9, 1.1  # [pu] the band outside which a bus voltage is worth a warning


def operating_point_warnings(system: System, pf: PowerFlowResult, limit: int = 5) -> list[str]:
    """One line per problem: unserved loads (their bus is in an island without a source, at 0 V)
    and energised buses outside [V_LOW, V_HIGH] pu (the ``limit`` worst named)."""
    out = []
    ids = system.net.bus_ids
    vm = np.abs(pf.v_bus[: ids.size])
    loads = system.loads
    if loads is not None and loads.names:
        dead = [n for n, b, closed in zip(loads.names, loads.bus, loads.closed) if closed and vm[b] == 0.0]
        if dead:
            more = f" and {len(dead) - limit} more" if len(dead) > limit else ""
            out.append(
                f"{len(dead)} load(s) in islands without a source, unserved at 0 V: {', '.join(dead[:limit])}{more}"
            )
    for name, bad in (("below", (vm > 0) & (vm < V_LOW)), ("above", vm > V_HIGH)):
        k = np.flatnonzero(bad)
        if k.size:
            worst = k[np.argsort(vm[k])] if name == "below" else k[np.argsort(-vm[k])]
            shown = ", ".join(f"bus {ids[i]} at {vm[i]:.3f} pu" for i in worst[:limit])
            more = f" and {k.size - limit} more" if k.size > limit else ""
            out.append(
                f"{k.size} bus voltage(s) {name} the {V_LOW if name == 'below' else V_HIGH} pu band: {shown}{more}"
            )
    return out
