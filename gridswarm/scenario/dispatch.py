"""The [dispatch] section of a scenario: the tertiary layer (thesis Chapter 5) and the incremental
secondary that follows its set points (Section 2.8). Format: docs/dispatch.md.

    [dispatch]
    costs = "data/ed_4dg/costs.csv"   # or an inline array of tables; columns
                                      # name, c_a, c_b, c_c, p_min_mw, p_max_mw (+ optional p0_mw)
    demand_mw = 202.9                 # optional; default: the measured operating point (5.20)
                                      # (offline: the p0_mw column, else the case's power flow)
    graph = "ring"                    # "ring", "chain" (both directions) or [[src, dst(, a)], ...]
    gamma = "auto"                    # common gain [MW per $/MWh per iteration] or "auto"
    epsilon = 0.008                   # learning gain of the reference algorithm (Yang et al. 2013)
    period_s = 100.0                  # how often the dispatch runs in a plant run (Section 5.3.2)
    tolerance = 1e-6                  # local stopping rule: MW and $/MWh
    limits = "carry"                  # or "clip": what happens to a step beyond a limit
    delay_s = [0.05, 0.1, 0.2]        # offline link delay(s) [s] (Table 5.2)
    secondary = "incremental"         # or "none": the set points feed the incremental secondary

    [dispatch.incremental]            # optional, Section 2.8 (see IncrementalParams)
    leader = "DG1"
    c_p = 1.0

Layer 1: names come from the case's converters when it has a network, else from the costs
table; every mistake raises ScenarioError with file and line.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, fields

import numpy as np

from gridswarm.agents.dispatch import (
    LIMITS,
    Costs,
    EdParams,
    IcostAgent,
    IcostPeriodicAgent,
    RefAgent,
    RefPeriodicAgent,
    auto_gamma,
    balanced_start,
    check_balance,
    diameter,
    gamma_bounds,
)
from gridswarm.agents.graph import CommGraph, chain, ring
from gridswarm.agents.incremental import (
    ON_DISPATCH,
    Q_SHARING,
    SATURATED,
    SHARING,
    IncrementalAgent,
    IncrementalParams,
)
from gridswarm.scenario.case import table
from gridswarm.scenario.source import ScenarioError, Source

SEC = "dispatch"
INC = "dispatch.incremental"
BUFFERS = ("zero", "initial_value")
_KEYS = {
    "costs",
    "demand_mw",
    "graph",
    "gamma",
    "epsilon",
    "period_s",
    "tolerance",
    "delay_s",
    "max_iterations",
    "relay_rounds",
    "quiet_iterations",
    "limits",
    "sample_s",
    "gamma_c",
    "buffer",
    "horizon_s",
    "secondary",
    "incremental",
    "start_s",
    "retransmit_s",
    "random_costs",
}
_RANDOM_KEYS = {"every_s", "seed", "c_a", "c_b"}
_INC_KEYS = {
    "leader",
    "graph",
    "voltage_graph",
    "c_w",
    "c_p",
    "c_v",
    "c_q",
    "omega_ref",
    "v_ref",
    "sharing",
    "deadband_pu",
    "on_dispatch",
    "saturated",
    "q_sharing",
    "s_base_mva",
    "t_on",
}
_INC_CHOICES = {"sharing": SHARING, "on_dispatch": ON_DISPATCH, "saturated": SATURATED, "q_sharing": Q_SHARING}


@dataclass(frozen=True)
class IncrementalSettings:
    """The incremental secondary of Section 2.8: graphs (2.99)-(2.100), leader (2.91), parameters."""

    graph: CommGraph  # A^w = A^P = A^Q (2.99), pinning: the leader
    voltage_graph: CommGraph  # A^v; no edges by default (2.100)
    leader: str
    params: IncrementalParams


@dataclass(frozen=True)
class DispatchSettings:
    """Everything the tertiary layer of a scenario needs (SI units as named, powers in MW)."""

    costs: Costs
    graph: CommGraph  # the tertiary graph A^Ter (5.28), weight-balanced
    gamma: float  # common gain of (5.24) [MW per $/MWh per iteration]
    epsilon: float  # learning gain of the reference algorithm
    params: EdParams  # stopping rule, k_max, relay sub-rounds
    demand_mw: float | None = None  # None: the measured operating point (5.20)
    p0_mw: np.ndarray | None = None  # offline initial operating point (costs column p0_mw), None: see initial_mw
    period_s: float = 100.0  # dispatch period in a plant run [s]
    delays_s: tuple[float, ...] = (0.1,)  # offline link delays [s]
    sample_s: float = 1e-3  # update period T_s of the non-triggered variants [s]
    gamma_c: float = 1.0  # gain of the non-triggered proposed ED [MW/s per $/MWh]
    buffer: str = "zero"  # hold before the first message in the non-triggered variants
    horizon_s: float = 120.0  # longest offline non-triggered run [s]
    gamma_auto: bool = True  # gamma was "auto" (half the reconstructed bound (5.27))
    secondary: str = "incremental"  # or "none"
    incremental: IncrementalSettings | None = None
    names: tuple[str, ...] = field(default=())
    start_s: float = 0.0  # first dispatch run of a plant run [s]; then one every period_s
    retransmit_s: float = 1.0  # a waiting agent re-sends its last messages after this long [s]
    cost_changes: tuple[tuple[float, Costs], ...] = ()  # (t [s], the costs from then on), by time

    def costs_at(self, t: float) -> Costs:
        """The cost table in force at sim time ``t`` [s]."""
        costs = self.costs
        for t_change, c in self.cost_changes:
            if t_change <= t + 1e-9:
                costs = c
        return costs

    def __post_init__(self):
        if not self.names:
            object.__setattr__(self, "names", self.costs.names)

    # -- factories: one agent each, from nothing but the scenario and its own name

    def in_neighbours(self, name: str) -> dict[str, float]:
        return self.graph.in_neighbours(name)

    def initial_mw(self) -> np.ndarray:
        """The offline operating point P_i(0) [MW]: the p0_mw column as given (a measured point: it
        may lie outside the limits, the agents take it as they would in a plant run), else the equal
        share of demand_mw projected onto the limits (:func:`balanced_start`: equal droops share
        equally, and the sum P* that (5.21) keeps is then the demand). A scenario with neither takes
        its start from its power flow (gridswarm.app.dispatch); here that is a ValueError."""
        if self.p0_mw is not None:
            return np.array(self.p0_mw, float)
        if self.demand_mw is None:
            raise ValueError("an offline dispatch run needs demand_mw or a p0_mw column in the costs table")
        return balanced_start(self.costs, self.demand_mw)

    def icost_agent(self, name: str) -> IcostAgent:
        return IcostAgent(name, self.costs.unit(name), self.in_neighbours(name), self.gamma, self.params)

    def icost_periodic_agent(self, name: str) -> IcostPeriodicAgent:
        return IcostPeriodicAgent(name, self.costs.unit(name), self.in_neighbours(name), self.gamma_c, self.sample_s)

    def ref_agent(self, name: str) -> RefAgent:
        return RefAgent(
            name,
            self.costs.unit(name),
            list(self.in_neighbours(name)),
            self.graph.out_neighbours(name),
            self.epsilon,
            self.params,
            diameter(self.graph.adjacency()),
        )

    def ref_periodic_agent(self, name: str) -> RefPeriodicAgent:
        return RefPeriodicAgent(
            name,
            self.costs.unit(name),
            list(self.in_neighbours(name)),
            len(self.graph.out_neighbours(name)),
            self.epsilon,
        )

    def incremental_agent(self, name: str, period_s: float) -> IncrementalAgent:
        """The incremental secondary agent of ``name`` with control period ``period_s`` [s]."""
        if self.incremental is None:
            raise ValueError("this scenario has no incremental secondary ([dispatch] secondary = 'none')")
        inc = self.incremental
        a = inc.graph.in_neighbours(name)
        return IncrementalAgent(
            name,
            self.names,
            a,
            a,
            inc.voltage_graph.in_neighbours(name),
            a,
            inc.leader,
            self.costs.unit(name),
            inc.params,
            period_s,
        )


# ----------------------------------------------------------------------------------------------


def _num(src: Source, sec: str, raw: dict, key: str, default, positive: bool = True, integer: bool = False):
    v = raw.get(key, default)
    if v is None:
        return None
    ok = isinstance(v, int) if integer else isinstance(v, (int, float))
    if not ok or isinstance(v, bool) or not math.isfinite(v) or (positive and not v > 0):
        kind = "an integer" if integer else "a number"
        raise src.err(f"key '{key}' must be {kind}{' > 0' if positive else ''}, got {v!r}", sec, key)
    return int(v) if integer else float(v)


def _choice(src: Source, sec: str, raw: dict, key: str, default: str, allowed) -> str:
    v = raw.get(key, default)
    if v not in allowed:
        raise src.err(f"key '{key}' must be one of {', '.join(map(repr, allowed))}, got {v!r}", sec, key)
    return v


def _edges(src: Source, sec: str, raw: dict, key: str, names: tuple[str, ...], default):
    g = raw.get(key, default)
    if g == "ring":
        return ring(names)
    if g == "chain":  # the chain of Fig. C.3 in both directions: the proposed ED needs a balanced graph
        fwd = chain(names)
        return fwd + tuple((d, s, a) for s, d, a in fwd)
    if g == "none":
        return ()
    if isinstance(g, list):
        out = []
        for e in g:
            if not (
                isinstance(e, list)
                and len(e) in (2, 3)
                and all(isinstance(v, str) for v in e[:2])
                and (len(e) == 2 or (isinstance(e[2], (int, float)) and not isinstance(e[2], bool) and e[2] > 0))
            ):
                raise src.err(f"graph edge {e!r} must be [src, dst] or [src, dst, weight > 0]", sec, key)
            for v in e[:2]:
                if v not in names:
                    raise src.err(f"graph edge {e!r}: {v!r} is not a unit ({', '.join(names)})", sec, key)
            if e[0] == e[1]:
                raise src.err(f"graph edge {e!r} joins {e[0]} to itself", sec, key)
            out.append((e[0], e[1], float(e[2]) if len(e) == 3 else 1.0))
        return tuple(out)
    extra = ", 'none'" if default == "none" else ""
    raise src.err(
        f"key '{key}' must be 'ring', 'chain'{extra} or a list of [src, dst(, weight)] edges, got {g!r}", sec, key
    )


def _costs(src: Source, raw: dict, agents: tuple[str, ...]) -> tuple[Costs, np.ndarray | None]:  # noqa: C901
    if "costs" not in raw:
        raise src.err(
            "missing required key 'costs' (a CSV path or an inline array of tables with columns "
            "name, c_a, c_b, c_c, p_min_mw, p_max_mw)",
            SEC,
        )
    val = raw["costs"]
    if not isinstance(val, (str, list)):
        raise src.err("key 'costs' must be a CSV path or an inline array of tables", SEC, "costs")
    cols = table(
        src, SEC, "costs", val, ["c_a", "c_b", "p_min_mw", "p_max_mw"], {"name": "", "c_c": 0.0, "p0_mw": math.nan}
    )
    names, where = cols["name"], cols["_where"]
    if not names:
        raise src.err("the costs table has no rows", SEC, "costs")
    for i, n in enumerate(names):
        if not n or names.index(n) != i:
            raise ScenarioError(f"{where[i]}: unit name {n!r} is empty or repeated")
        if agents and n not in agents:
            raise ScenarioError(f"{where[i]}: {n!r} is not a converter of the case ({', '.join(agents)})")
        c_a, lo, hi = cols["c_a"][i], cols["p_min_mw"][i], cols["p_max_mw"][i]
        if not c_a > 0:
            raise ScenarioError(f"{where[i]}: c_a = {c_a:g} $/MW^2h must be > 0 (strictly convex cost)")
        if not lo <= hi:
            raise ScenarioError(f"{where[i]}: p_min_mw = {lo:g} is above p_max_mw = {hi:g}")
        if any(not math.isfinite(cols[c][i]) for c in ("c_a", "c_b", "c_c", "p_min_mw", "p_max_mw")):
            raise ScenarioError(f"{where[i]}: cost coefficients and limits must be finite numbers")
    if agents and set(names) != set(agents):
        missing = [a for a in agents if a not in names]
        raise src.err(f"the costs table has no row for {', '.join(missing)} (one row per converter)", SEC, "costs")
    order = list(agents) if agents else names
    idx = [names.index(n) for n in order]
    pick = lambda c: np.array([cols[c][i] for i in idx], float)  # noqa: E731
    costs = Costs(tuple(order), pick("c_a"), pick("c_b"), pick("c_c"), pick("p_min_mw"), pick("p_max_mw"))
    p0 = pick("p0_mw")
    if np.all(np.isnan(p0)):
        return costs, None
    if np.any(np.isnan(p0)):
        raise src.err("column p0_mw must be given for every unit or for none", SEC, "costs")
    return costs, p0


def _incremental(src: Source, raw: dict, names: tuple[str, ...], ed_graph, s_base_mva: float) -> IncrementalSettings:
    sub = raw.get("incremental", {})
    if not isinstance(sub, dict):
        raise src.err("'incremental' must be a table [dispatch.incremental]", SEC, "incremental")
    for key in sub:
        if key not in _INC_KEYS:
            raise src.err(f"unknown key '{key}' (known: {', '.join(sorted(_INC_KEYS))})", INC, key)
    leader = sub.get("leader", names[0])
    if leader not in names:
        raise src.err(f"leader {leader!r} is not a unit ({', '.join(names)})", INC, "leader")
    edges = _edges(src, INC, sub, "graph", names, None) if "graph" in sub else ed_graph
    v_edges = _edges(src, INC, sub, "voltage_graph", names, "none")
    kw = {}
    for f in fields(IncrementalParams):
        key = {"s_base_mw": "s_base_mva"}.get(f.name, f.name)
        if key not in sub:
            continue
        if f.name in _INC_CHOICES:
            kw[f.name] = _choice(src, INC, sub, key, f.default, _INC_CHOICES[f.name])
        else:
            kw[f.name] = _num(src, INC, sub, key, f.default, positive=f.name not in ("t_on",))
            if f.name == "t_on" and kw[f.name] < 0:
                raise src.err("key 't_on' must be >= 0 s", INC, key)
    kw.setdefault("s_base_mw", s_base_mva)
    graph = CommGraph(names, tuple(edges), {leader: 1.0})
    return IncrementalSettings(graph, CommGraph(names, tuple(v_edges), {leader: 1.0}), leader, IncrementalParams(**kw))


def _random_costs(src: Source, d: dict, costs: Costs, duration_s: float) -> tuple:
    """[dispatch.random_costs]: every ``every_s`` seconds each unit draws c_a ~ U[c_a] and
    c_b ~ U[c_b] (Section 5.3.2: c_b in [2, 4] $/MWh, c_a in [0.02, 0.04] $/MW^2h), from one
    seeded generator, limits and c_c kept; the schedule up to the run's duration."""
    r = d.get("random_costs")
    if r is None:
        return ()
    sec = f"{SEC}.random_costs"
    if not isinstance(r, dict):
        raise src.err("random_costs must be a table", SEC, "random_costs")
    for key in r:
        if key not in _RANDOM_KEYS:
            raise src.err(f"unknown key '{key}' (known: {', '.join(sorted(_RANDOM_KEYS))})", sec, key)
    every = _num(src, sec, r, "every_s", 100.0)
    seed = _num(src, sec, r, "seed", 0, positive=False, integer=True)
    ranges = {}
    for key, default in (("c_a", [0.02, 0.04]), ("c_b", [2.0, 4.0])):
        lo_hi = r.get(key, default)
        if not (
            isinstance(lo_hi, list)
            and len(lo_hi) == 2
            and all(isinstance(v, (int, float)) for v in lo_hi)
            and 0 <= lo_hi[0] <= lo_hi[1]
        ):
            raise src.err(f"key '{key}' must be [low, high] with 0 <= low <= high, got {lo_hi!r}", sec, key)
        ranges[key] = lo_hi
    if ranges["c_a"][0] <= 0:
        raise src.err("key 'c_a': the quadratic coefficient must stay > 0", sec, "c_a")
    rng = np.random.default_rng(seed)
    out = []
    t = every
    while t < duration_s - 1e-9:
        c_b = rng.uniform(*ranges["c_b"], costs.n)
        c_a = rng.uniform(*ranges["c_a"], costs.n)
        out.append((float(t), Costs(costs.names, c_a, c_b, costs.c_c.copy(), costs.p_min.copy(), costs.p_max.copy())))
        t += every
    return tuple(out)


def _check_servable(src: Source, costs: Costs, demand: float | None, p0: np.ndarray | None) -> None:
    """A demand (demand_mw, or the sum of p0_mw) the units cannot serve together: no dispatch can
    balance it, so it is bad input rather than a run that ends off balance."""
    total, key = (demand, "demand_mw") if demand is not None else (None if p0 is None else float(p0.sum()), "costs")
    lo, hi = float(costs.p_min.sum()), float(costs.p_max.sum())
    if total is not None and not lo - 1e-9 <= total <= hi + 1e-9:
        what = "demand_mw =" if key == "demand_mw" else "the p0_mw column sums to"
        raise src.err(
            f"{what} {total:g} MW, outside what the units can give together: {lo:g} to {hi:g} MW "
            "(the sums of p_min_mw and p_max_mw)",
            SEC,
            key,
        )


def parse_dispatch(src: Source, raw: dict, agents: tuple[str, ...]) -> DispatchSettings | None:  # noqa: C901
    """The [dispatch] section of the (``extends``-resolved) TOML tables ``raw``, or None without one.
    ``agents``: the case's converter names, or () for a file without a network (names then come
    from the costs table)."""
    if SEC not in raw:
        return None
    d = raw[SEC]
    for key in d:
        if key not in _KEYS:
            raise src.err(
                f"unknown key '{key}' (known: {', '.join(sorted(_KEYS - {'incremental'}))}, "
                "and the sub-table [dispatch.incremental])",
                SEC,
                key,
            )
    costs, p0 = _costs(src, d, tuple(agents))
    names = costs.names
    if len(names) < 2:
        raise src.err("the costs table has one unit: a consensus dispatch needs two or more", SEC, "costs")
    edges = _edges(src, SEC, d, "graph", names, "ring")
    if not edges and len(names) > 1:
        raise src.err("the dispatch graph has no edges", SEC, "graph")
    graph = CommGraph(names, tuple(edges))
    A = graph.adjacency()

    g = d.get("gamma", "auto")
    if g == "auto":
        gamma, auto = auto_gamma(costs, A), True
    elif isinstance(g, dict):
        bad = set(g) - set(names)
        if bad:
            raise src.err(f"gamma: {', '.join(sorted(bad))} not among the units", SEC, "gamma")
        gammas = {n: _num(src, SEC, g, n, None) for n in names if n in g}
        if len(gammas) != len(names):
            raise src.err("gamma as a table needs a value for every unit", SEC, "gamma")
        gamma, auto = None, False
    else:
        gamma, auto = _num(src, SEC, d, "gamma", None), False
        gammas = None
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_balance(names, edges, gamma if gamma is not None else gammas)
    except ValueError as e:
        raise src.err(str(e), SEC, "gamma" if gamma is None else "graph") from None
    for w in caught:
        warnings.warn(f"{src.path}:{src.line(SEC, 'graph')}: [dispatch] {w.message}", UserWarning, stacklevel=2)
    if gamma is None:  # a table of equal values passed the balance check
        gamma = next(iter(gammas.values()))
    bounds = gamma_bounds(costs, A)
    if not gamma < bounds.stability:
        raise src.err(
            f"gamma = {gamma:g} makes the dispatch iteration unstable: it must be below "
            f"2 / rho(2 C_A L) = {bounds.stability:.4g} (the bound (5.27) is {bounds.reconstructed:.4g})",
            SEC,
            "gamma",
        )

    demand = _num(src, SEC, d, "demand_mw", None, positive=False)
    if demand is not None and demand < 0:
        raise src.err("key 'demand_mw' must be >= 0", SEC, "demand_mw")
    if p0 is not None and demand is not None and abs(p0.sum() - demand) > 1e-6 * max(1.0, demand):
        raise src.err(
            f"the p0_mw column sums to {p0.sum():g} MW but demand_mw = {demand:g}: the dispatch demand "
            "is the measured operating point (5.20); give one of them",
            SEC,
            "demand_mw",
        )
    _check_servable(src, costs, demand, p0)
    if demand is None and p0 is None and not agents:
        raise src.err(
            "a dispatch without a network needs demand_mw or a p0_mw column in the costs table "
            "(there is no power flow to take the demand from)",
            SEC,
        )
    tol = _num(src, SEC, d, "tolerance", 1e-6)
    rounds = _num(src, SEC, d, "relay_rounds", EdParams.relay_rounds, positive=False, integer=True)
    limits = _choice(src, SEC, d, "limits", EdParams.limits, LIMITS)
    if rounds < (1 if limits == "carry" else 0):
        raise src.err(
            f"key 'relay_rounds' must be >= {1 if limits == 'carry' else 0}"
            + (" with limits = 'carry'" if limits == "carry" else ""),
            SEC,
            "relay_rounds",
        )
    params = EdParams(
        eps_p=tol,
        eps_lam=tol,
        m_quiet=_num(src, SEC, d, "quiet_iterations", 3, integer=True),
        k_max=_num(src, SEC, d, "max_iterations", 2000, integer=True),
        relay_rounds=rounds,
        limits=limits,
    )
    delays = d.get("delay_s", 0.1)
    delays = delays if isinstance(delays, list) else [delays]
    if not delays or any(not isinstance(v, (int, float)) or isinstance(v, bool) or not v >= 0 for v in delays):
        raise src.err(
            f"key 'delay_s' must be a delay >= 0 s or a list of them, got {d.get('delay_s')!r}", SEC, "delay_s"
        )
    secondary = _choice(src, SEC, d, "secondary", "incremental", ("incremental", "none"))
    if secondary == "none" and "incremental" in d:
        raise src.err("[dispatch.incremental] needs secondary = 'incremental'", INC)
    s_base = raw.get("bases", {}).get("s_va")
    s_base_mva = float(s_base) / 1e6 if isinstance(s_base, (int, float)) and s_base > 0 else 100.0
    inc = _incremental(src, d, names, edges, s_base_mva) if secondary == "incremental" else None
    start = _num(src, SEC, d, "start_s", 0.0, positive=False)
    if start < 0:
        raise src.err("key 'start_s' must be >= 0 s", SEC, "start_s")
    return DispatchSettings(
        start_s=start,
        retransmit_s=_num(src, SEC, d, "retransmit_s", 1.0),
        cost_changes=_random_costs(src, d, costs, float(raw.get("run", {}).get("duration", 2.0))),
        costs=costs,
        graph=graph,
        gamma=float(gamma),
        epsilon=_num(src, SEC, d, "epsilon", 0.008),
        params=params,
        demand_mw=demand,
        p0_mw=p0,
        period_s=_num(src, SEC, d, "period_s", 100.0),
        delays_s=tuple(float(v) for v in delays),
        sample_s=_num(src, SEC, d, "sample_s", 1e-3),
        gamma_c=_num(src, SEC, d, "gamma_c", 1.0),
        buffer=_choice(src, SEC, d, "buffer", "zero", BUFFERS),
        horizon_s=_num(src, SEC, d, "horizon_s", 120.0),
        gamma_auto=auto,
        secondary=secondary,
        incremental=inc,
        names=names,
    )
