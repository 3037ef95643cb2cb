"""How the plant serves the swarm: the [plant] section of a scenario, as data (kept apart from
plant/core.py so that loading a scenario does not import the solvers)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PlantSettings:
    """How the plant serves the swarm (the [plant] section of a scenario)."""

    period_s: float = 0.01  # control period T_s [s]
    mode: str = "lockstep"  # or "realtime"
    scale: float = 1.0  # realtime: simulated seconds per wall second
    profile_every: int = 10  # publish the feeder voltage profile every n periods
    omega_star_range: tuple[float, float] = (0.95, 1.05)  # accepted set points [pu]
    e_star_range: tuple[float, float] = (0.8, 1.2)  # a black start needs E* from 0 (Section 6.1.1)
    # A DG's own contactor (its PCC breaker, PlantCore.contactor): a forced close only onto a PCC
    # below contactor_dead_pu (a dead bus, Section 6.1.1); a normal close only onto a PCC above
    # contactor_live_pu with |v_o - v_pcc| below contactor_sync_pu [pu] (the plant's own interlock,
    # looser than the agent's check (6.6)).
    contactor_dead_pu: float = 0.1
    contactor_live_pu: float = 0.5
    contactor_sync_pu: float = 0.05
    stale_periods: int = 50  # realtime: a set point older than this many periods is refused
    stall_s: float = 30.0  # lockstep: a period still open after this long [wall s] ends the run
    # lockstep: an agent (or the DSO) that has not answered a period after this long [wall s] is
    # dropped from the run as a dead one is (a frozen or hung process must not end the run)
    answer_s: float = 15.0
