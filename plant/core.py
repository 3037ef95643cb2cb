"""The plant stepped one control period at a time, without I/O: solver, timed events, set-point
checks, operations, readings. The plant role (plant/role.py) wraps it in a process; the
in-process reference (gridswarm/app/reference.py) drives the very same object.

Set points for DG i are accepted only from agent i's key, when finite, inside the configured
ranges, and current (lockstep: for this very period; realtime: in [k - stale_periods, k] and
newer than the last one accepted). A refused set point is counted; the last good one stays in
force, and so it does when an agent goes silent. For the black start of Chapter 6 the plant also
operates each DG's own contactor on request (``contactor``: forced onto a dead bus, else only in
synchronism) and says which PCCs are energised (``powered``). Units: pu on the case bases, seconds.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import NamedTuple

import numpy as np

from gridswarm.errors import InputError, ModelError
from gridswarm.plant.events import Action, Breaker, target_error
from gridswarm.plant.model import Model
from gridswarm.plant.settings import PlantSettings
from gridswarm.plant.simulate import make_solver
from gridswarm.plant.system import System


class Readings(NamedTuple):
    """Per grid-forming converter, case order, at t = k T_s [pu, rad]."""

    freq: np.ndarray  # omega_i, the droop frequency
    v: np.ndarray  # |v_o,i|
    p_f: np.ndarray  # filtered P_i
    q_f: np.ndarray  # filtered Q_i
    v_pcc: np.ndarray  # |v_pcc,i|
    theta_pcc: np.ndarray  # PCC voltage angle against the 1 pu reference [rad]
    w_star: np.ndarray  # set points in force
    e_star: np.ndarray
    m_p: np.ndarray  # droop gains
    n_q: np.ndarray
    in_service: np.ndarray  # bool: False once the converter has tripped
    theta_o: np.ndarray  # angle of the converter's own voltage v_o, same frame as theta_pcc [rad]
    pcc_closed: np.ndarray  # bool: its PCC breaker (the DG's own contactor) is closed


class PccReading(NamedTuple):
    """The two sides of the main grid's breaker at t (its PCC measurement unit, Section 4.2.1)."""

    t: float  # [s]
    theta_diff: float  # theta_g - theta_mg wrapped to (-pi, pi] [rad] (4.11)
    dfreq: float  # f_g - f_mg [pu of f_b]: the slip, the change of theta_diff over one period (NaN at first)
    dv: float  # |v_g| - |v_mg| [pu]
    p_pcc: float  # active power the microgrid exports into the grid [pu]
    closed: bool


class Command(NamedTuple):
    """A set point as the plant checks it: for converter ``dg``, computed for period ``seq``."""

    dg: str
    seq: int
    omega_star: float  # [pu]
    e_star: float  # [pu]
    contactor: str | None = None  # "close" or "force": close the converter's own contactor (``contactor``)


CONTACTOR_REQUESTS = (None, "close", "force")


class PlantCore:
    """Solver + events + set-point interface of ``system``, stepped one control period at a time.

    ``events`` are objects with t [s] and action (the scenario's [[events]], checked when they
    loaded); ``step`` [s] is the integration step, ``solver`` a name for
    ``plant.simulate.make_solver``."""

    def __init__(self, system: System, events, step: float, solver: str, settings: PlantSettings):
        if system.gfr is None:
            raise ModelError("the plant of a swarm needs grid-forming converters")
        self.settings = settings
        self.model = Model(system)
        self.h = step
        self.per_period = int(round(settings.period_s / step))
        if self.per_period < 1 or abs(self.per_period * step - settings.period_s) > 1e-9:
            raise ModelError(
                f"the control period {settings.period_s} s must be a multiple of the integration step {step} s"
            )
        self.solver = make_solver(self.model, solver, step)
        self.solver.load_state(0.0, self.model.initial_state())
        self.k = 0
        self.names = list(system.gfr.names)
        self.index = {dg: i for i, dg in enumerate(self.names)}
        self.m_p, self.n_q = system.gfr.m_p, system.gfr.n_q
        self.events = sorted(events, key=lambda e: e.t)
        self.last_seq = {dg: -1 for dg in self.names}
        self.refused: Counter[str] = Counter()  # refused set points per converter
        self.contactor_refused: Counter[str] = Counter()  # refused contactor requests per converter
        self.last_pcc: PccReading | None = None

    @property
    def t(self) -> float:
        return self.k * self.settings.period_s

    @property
    def rejected(self) -> int:
        return sum(self.refused.values())

    def readings(self) -> Readings:
        m = self.solver.measure()
        return Readings(
            m["freq"],
            m["v"],
            m["p_f"],
            m["q_f"],
            m["v_pcc"],
            m["theta_pcc"],
            m["w_star"],
            m["e_star"],
            self.m_p,
            self.n_q,
            self.model.gfr.in_service.copy(),
            m["theta_o"],
            m["pcc_closed"],
        )

    def powered(self, threshold_pu: float) -> np.ndarray:
        """Per converter (bool): |v_pcc| > ``threshold_pu`` [pu] now. The link-up rule of Section
        6.3: a follower's communications are fed from the grid and work when its PCC is energised
        (above 0.5 pu in the thesis)."""
        return np.asarray(self.solver.measure()["v_pcc"]) > threshold_pu

    def contactor(self, dg: str, close: bool, forced: bool = False) -> str | None:
        """Operate converter ``dg``'s own contactor, its PCC breaker between the coupling inductor
        L_c and the PCC bus (the DG's contactor of Section 6.3): None when done, else why it was
        refused (then nothing was operated).

        * ``forced`` close: only onto a dead PCC, |v_pcc| < ``contactor_dead_pu`` (the leader's black
          start on a dead bus, where no synchronism check is possible, Section 6.1.1);
        * normal close: only onto a live PCC, |v_pcc| > ``contactor_live_pu``, and in synchronism,
          |v_o - v_pcc| < ``contactor_sync_pu`` with both phasors in the common frame (the plant's
          own interlock behind the follower's check (6.6));
        * closing a closed contactor or opening an open one is refused ("already closed", "already
          open"), so a repeated request never operates twice; a tripped converter is not closed.

        The switching is the breaker event of the model (flux-conserving opening, restarted solver
        history), so the DAE state stays consistent."""
        i = self.index.get(dg)
        if i is None:
            return f"no grid-forming converter named {dg!r}"
        closed = self.breaker_closed(dg)
        if close == closed:
            return f"{dg}: contactor already {'closed' if closed else 'open'}"
        if close:
            s = self.settings
            if not self.model.need_gfr().in_service[i]:
                return f"{dg}: the converter has tripped"
            m = self.solver.measure()
            v_pcc = m["v_pcc"][i] * np.exp(1j * m["theta_pcc"][i])
            if forced and abs(v_pcc) >= s.contactor_dead_pu:
                return (
                    f"{dg}: forced close refused: the PCC is live (|v_pcc| = {abs(v_pcc):.3f} pu); "
                    f"a forced close needs a dead bus (< {s.contactor_dead_pu:g} pu)"
                )
            if not forced:
                if abs(v_pcc) <= s.contactor_live_pu:
                    return (
                        f"{dg}: close refused: the PCC is not energised (|v_pcc| = {abs(v_pcc):.3f} pu, "
                        f"needs > {s.contactor_live_pu:g} pu); a dead bus takes a forced close"
                    )
                dv = abs(m["v"][i] * np.exp(1j * m["theta_o"][i]) - v_pcc)
                if dv >= s.contactor_sync_pu:
                    return (
                        f"{dg}: close refused: out of synchronism (|v_o - v_pcc| = {dv:.3f} pu, "
                        f"needs < {s.contactor_sync_pu:g} pu)"
                    )
        self.operate(Breaker(dg, close))
        return None

    def profile(self) -> tuple[np.ndarray, np.ndarray]:
        """(bus ids, |V| per bus [pu]) of the feeder now."""
        v, _, _ = self.model.network_solution(self.t, self.solver.state())
        bus = self.model.system.net.bus_ids
        return bus, np.abs(v[: bus.size])

    def pcc(self) -> PccReading | None:
        """The main grid's breaker now (None without a main grid); kept as ``last_pcc``. The grid
        side is the source behind the breaker, the microgrid side the bus it connects to."""
        grid = self.model.grid
        if grid is None:
            return None
        v, i_br, _ = self.model.network_solution(self.t, self.solver.state())
        v_g, v_mg = complex(grid.source(self.t)[0]), complex(v[grid.p.bus[0]])
        branch = grid.branches[0]
        theta = float(np.angle(v_g * np.conj(v_mg)))
        prev = self.last_pcc
        dfreq = math.nan
        if prev is not None and self.t > prev.t:
            slip = (theta - prev.theta_diff + math.pi) % (2 * math.pi) - math.pi
            dfreq = slip / (self.model.omega_b * (self.t - prev.t))
        self.last_pcc = PccReading(
            self.t,
            theta,
            dfreq,
            abs(v_g) - abs(v_mg),
            -float((v_mg * np.conj(i_br[branch])).real),
            bool(self.model.br.closed[branch]),
        )
        return self.last_pcc

    def check(self, key_dg: str, c: Command, lockstep: bool) -> str | None:
        """Why the set point ``c`` that arrived on ``key_dg``'s key must be refused, or None."""
        s = self.settings
        if c.dg != key_dg or key_dg not in self.last_seq:
            return f"set point for {c.dg!r} arrived on the key of {key_dg!r}"
        if not (math.isfinite(c.omega_star) and math.isfinite(c.e_star)):
            return f"{c.dg}: non-finite set point"
        if not s.omega_star_range[0] <= c.omega_star <= s.omega_star_range[1]:
            return f"{c.dg}: omega* = {c.omega_star} pu outside {s.omega_star_range}"
        if not s.e_star_range[0] <= c.e_star <= s.e_star_range[1]:
            return f"{c.dg}: E* = {c.e_star} pu outside {s.e_star_range}"
        if c.contactor not in CONTACTOR_REQUESTS:
            return f"{c.dg}: contactor request {c.contactor!r} is none of 'close', 'force'"
        if lockstep and c.seq != self.k:
            return f"{c.dg}: set point for period {c.seq} during period {self.k}"
        return self.check_age(c)

    def check_age(self, c: Command) -> str | None:
        """Why ``c`` is not current in realtime, or None: its period must lie in [k - W, k] with W =
        ``stale_periods`` (a set point for a period the plant has not published is forged: taken,
        it would make every genuine one look stale) and be newer than the last one applied."""
        if c.seq > self.k:
            return f"{c.dg}: set point for period {c.seq} from the future (now {self.k})"
        if c.seq <= self.last_seq[c.dg] or self.k - c.seq > self.settings.stale_periods:
            return f"{c.dg}: stale set point (period {c.seq}, now {self.k})"
        return None

    def breaker_closed(self, target: str) -> bool:
        """Whether the breaker of ``target`` (a line "10-11", a load, a converter's PCC, "grid") is
        closed; InputError naming the target when there is no such element."""
        what, k = self.model.element(target)
        blk = next((b for b in self.model.blocks if b.kind == what), None)
        if blk is not None and what == "gfl":
            return bool(blk.p.closed[k])
        branches = [blk.branches[k]] if blk is not None else self.model.element_branches(target)
        return bool(self.model.br.closed[branches[0]])

    def refuse(self, dg: str) -> None:
        self.refused[dg] += 1

    def apply_setpoints(self, commands) -> list[tuple[str, str]]:
        """Put accepted ``Command``s in force from now on (the others keep their last good one).
        A command's contactor request is carried out first, on the state at t_k, unless the
        contactor is closed already; returns (dg, why) for the requests refused (counted in
        ``contactor_refused``; the set points still apply)."""
        refused = []
        for c in commands:
            if c.contactor is not None and not self.breaker_closed(c.dg):
                why = self.contactor(c.dg, True, forced=c.contactor == "force")
                if why is not None:
                    self.contactor_refused[c.dg] += 1
                    refused.append((c.dg, why))
        w = np.full(len(self.names), np.nan)
        e = w.copy()
        for c in commands:
            i = self.index[c.dg]
            w[i], e[i] = c.omega_star, c.e_star
            self.last_seq[c.dg] = c.seq
        if np.isfinite(w).any():
            self.solver.set_setpoints(w, e)
        return refused

    def operate(self, ev: Action) -> None:
        """Carry out an operation that arrived during the run (a breaker, a load step), checked here
        as the loader checks a scenario's events: InputError if its target is none it may act on."""
        found = self.model.find(ev.target)
        if why := target_error(ev, found[0] if found else None):
            raise InputError(why)
        self.solver.apply_event(ev)

    def advance(self) -> list:
        """Integrate one control period, applying scenario events at their steps; returns them."""
        t_end = (self.k + 1) * self.settings.period_s
        done, step0 = [], self.k * self.per_period
        while self.events and self.events[0].t < t_end - 0.5 * self.h:
            ev = self.events.pop(0)
            at = max(int(round(ev.t / self.h)), step0)
            if at > step0:
                self.solver.advance(at - step0)
                step0 = at
            self.solver.apply_event(ev.action)
            done.append(ev)
        self.solver.advance((self.k + 1) * self.per_period - step0)
        self.k += 1
        return done
