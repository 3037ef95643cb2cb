"""Run configuration of the swarm: the [secondary], [links] and [plant] sections of a scenario.

Defaults follow Table C.1 and spec 02b: c_f = c_v = 1, B = 1, beta = 0, leader DG1 pinned to
omega_ref = v_ref = 1 pu, the chain graph DG1 -> DG2 -> ... (Fig. C.3), 10 ms links, periodic
messages every control period. The control period T_s = 10 ms is our choice: the consensus loops
cross over near 1 rad/s (spec 02b 10.2), so T_s omega = 0.01 and the sampled laws follow the
continuous ones of the thesis; it also makes the 10 ms delay of the thesis exactly one period.
Bad values raise ScenarioError naming the file line.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from gridswarm.plant.scenario import Scenario, scenario_error


@dataclass(frozen=True)
class Secondary:
    c_f: float = 1.0
    c_v: float = 1.0
    B: float = 1.0  # reactive-power-sharing weight (2.72)
    beta: float = 0.0  # voltage-consensus weight
    omega_ref: float = 1.0  # [pu]
    v_ref: float = 1.0  # [pu]
    t_on: float = 0.0  # secondary control switched on at [s]; set points frozen before
    pinning: dict = field(default_factory=dict)  # dg -> g_i
    edges: tuple = ()  # (src, dst, a_ij): information flows src -> dst
    trigger: str = "periodic"  # "periodic" or "event" (2.79)
    gains: dict = field(default_factory=lambda: dict(v=1e3, w=1e3, p=1e3, q=1e3))  # A^x_sec
    dwell_s: float = 0.0  # minimum time between two triggered messages

    def in_neighbours(self, dg: str) -> dict[str, float]:
        return {s: a for s, d, a in self.edges if d == dg}

    def out_neighbours(self, dg: str) -> list[str]:
        return [d for s, d, _ in self.edges if s == dg]


@dataclass(frozen=True)
class LinkParams:
    delay_s: float = 0.01
    jitter_s: float = 0.0
    loss: float = 0.0
    cut: bool = False


@dataclass(frozen=True)
class Links:
    default: LinkParams = LinkParams()
    edges: dict = field(default_factory=dict)  # (src, dst) -> LinkParams
    events: tuple = ()  # (t [s], messages.LinkCommand): impairment changes during the run

    def params(self, src: str, dst: str) -> LinkParams:
        return self.edges.get((src, dst), self.default)


@dataclass(frozen=True)
class PlantSettings:
    period_s: float = 0.01  # control period T_s
    mode: str = "lockstep"  # or "realtime"
    scale: float = 1.0  # realtime: simulated seconds per wall second
    profile_every: int = 10  # publish the feeder voltage profile every n periods
    omega_star_range: tuple = (0.95, 1.05)  # accepted set points [pu]
    e_star_range: tuple = (0.8, 1.2)
    stale_periods: int = 50  # a set point older than this many periods is refused


@dataclass(frozen=True)
class RunConfig:
    scenario: Scenario
    agents: tuple  # DG names, case order
    secondary: Secondary
    links: Links
    plant: PlantSettings


def _get(sc: Scenario, sec: str, raw: dict, key: str, default, kind):
    val = raw.get(key, default)
    if kind is float and isinstance(val, int) and not isinstance(val, bool):
        val = float(val)
    if not isinstance(val, kind) or (kind is float and isinstance(val, bool)):
        raise scenario_error(sc, f"key '{key}' must be {kind.__name__}, got {val!r}", sec, key)
    return val


def _check_keys(sc: Scenario, sec: str, raw: dict, allowed: set):
    for key in raw:
        if key not in allowed:
            raise scenario_error(sc, f"unknown key '{key}' (known: {', '.join(sorted(allowed))})", sec, key)


def _edges(sc: Scenario, raw: dict, agents: tuple) -> tuple:
    graph = raw.get("graph", "chain")
    if graph == "chain":
        return tuple((agents[i - 1], agents[i], 1.0) for i in range(1, len(agents)))
    if graph == "ring":  # undirected ring: both directions
        n = len(agents)
        return tuple((agents[i], agents[(i + 1) % n], 1.0) for i in range(n)) + \
            tuple((agents[(i + 1) % n], agents[i], 1.0) for i in range(n))
    if isinstance(graph, list):
        out = []
        for e in graph:
            if not (isinstance(e, list) and len(e) in (2, 3) and all(isinstance(v, str) for v in e[:2])):
                raise scenario_error(sc, f"graph edge {e!r} must be [src, dst] or [src, dst, weight]",
                                     "secondary", "graph")
            for v in e[:2]:
                if v not in agents:
                    raise scenario_error(sc, f"graph edge {e!r}: {v!r} is not a converter of the case",
                                         "secondary", "graph")
            out.append((e[0], e[1], float(e[2]) if len(e) == 3 else 1.0))
        return tuple(out)
    raise scenario_error(sc, f"graph must be 'chain', 'ring' or a list of edges, got {graph!r}", "secondary", "graph")


def _link_events(sc: Scenario, raw: dict, agents: tuple) -> tuple:
    """[[links.event]]: t [s], op = set | cut | restore, edges = ["DG3->DG4", "DG2-DG3", ...] ("a-b"
    both directions; empty: all links), and for set any of delay_s, jitter_s, loss."""
    from gridswarm.bridge.messages import LinkCommand

    out = []
    for i, e in enumerate(raw.get("event", [])):
        bad = set(e) - {"t", "op", "edges", "delay_s", "jitter_s", "loss"}
        if bad or not isinstance(e.get("t"), (int, float)) or e.get("op") not in ("set", "cut", "restore"):
            raise scenario_error(sc, f"link event needs t [s] and op set/cut/restore (unknown keys: {sorted(bad)})",
                                 "links.event", None, i)
        pairs = []
        for text in e.get("edges", []):
            sep = "->" if "->" in text else "-"
            a, b = (x.strip() for x in text.split(sep, 1)) if sep in text else (text, "")
            if a not in agents or b not in agents:
                raise scenario_error(sc, f"link event edge {text!r}: use 'DGa->DGb' or 'DGa-DGb' with converters "
                                         f"of the case", "links.event", None, i)
            pairs += [[a, b]] + ([[b, a]] if sep == "-" else [])
        out.append((float(e["t"]), LinkCommand(e["op"], pairs, e.get("delay_s"), e.get("jitter_s"), e.get("loss"))))
    return tuple(sorted(out, key=lambda x: x[0]))


def run_config(sc: Scenario) -> RunConfig:
    if sc.system.gfr is None:
        raise scenario_error(sc, "the swarm needs grid-forming converters ([gfr])", "")
    agents = tuple(sc.system.gfr.names)
    raw = sc.raw.get("secondary", {})
    keys = {"c_f", "c_v", "B", "beta", "omega_ref", "v_ref", "t_on", "leader", "graph", "trigger",
            "trigger_gains", "dwell_s"}
    _check_keys(sc, "secondary", raw, keys)
    leader = raw.get("leader", agents[0])
    leaders = [leader] if isinstance(leader, str) else leader
    for ld in leaders:
        if ld not in agents:
            raise scenario_error(sc, f"leader {ld!r} is not a converter of the case", "secondary", "leader")
    trig = _get(sc, "secondary", raw, "trigger", "periodic", str)
    if trig not in ("periodic", "event"):
        raise scenario_error(sc, f"trigger must be 'periodic' or 'event', got {trig!r}", "secondary", "trigger")
    g = raw.get("trigger_gains", 1e3)
    gains = {k: float(g) for k in "vwpq"} if isinstance(g, (int, float)) else dict(g)
    if set(gains) != set("vwpq") or any(not isinstance(v, (int, float)) or v < 0 for v in gains.values()):
        raise scenario_error(sc, "trigger_gains must be a number or a table {v, w, p, q} of non-negative numbers",
                             "secondary", "trigger_gains")
    secondary = Secondary(
        **{k: _get(sc, "secondary", raw, k, getattr(Secondary, k), float)
           for k in ("c_f", "c_v", "B", "beta", "omega_ref", "v_ref", "t_on", "dwell_s")},
        pinning={ld: 1.0 for ld in leaders}, edges=_edges(sc, raw, agents), trigger=trig,
        gains={k: float(v) for k, v in gains.items()})

    raw = sc.raw.get("links", {})
    _check_keys(sc, "links", raw, {"delay_s", "jitter_s", "loss", "edge", "event"})

    def params(r: dict, sec: str, index: int, base: LinkParams) -> LinkParams:
        p = LinkParams(*(float(r.get(k, getattr(base, k))) for k in ("delay_s", "jitter_s", "loss")),
                       bool(r.get("cut", base.cut)))
        if p.delay_s < 0 or p.jitter_s < 0 or not 0 <= p.loss <= 1:
            raise scenario_error(sc, f"link parameters out of range: {p}", sec, None, index)
        return p

    default = params(raw, "links", 0, LinkParams())
    edges = {}
    for i, e in enumerate(raw.get("edge", [])):
        if e.get("src") not in agents or e.get("dst") not in agents:
            raise scenario_error(sc, f"link edge needs src and dst among {list(agents)}, got {e}", "links.edge", None, i)
        edges[(e["src"], e["dst"])] = params(e, "links.edge", i, default)
    links = Links(default, edges, _link_events(sc, raw, agents))

    raw = sc.raw.get("plant", {})
    _check_keys(sc, "plant", raw, {"period_s", "mode", "scale", "profile_every", "stale_periods"})
    plant = PlantSettings(period_s=_get(sc, "plant", raw, "period_s", 0.01, float),
                          mode=_get(sc, "plant", raw, "mode", "lockstep", str),
                          scale=_get(sc, "plant", raw, "scale", 1.0, float),
                          profile_every=_get(sc, "plant", raw, "profile_every", 10, int),
                          stale_periods=_get(sc, "plant", raw, "stale_periods", 50, int))
    if plant.mode not in ("lockstep", "realtime"):
        raise scenario_error(sc, f"mode must be 'lockstep' or 'realtime', got {plant.mode!r}", "plant", "mode")
    if plant.period_s <= 0 or plant.scale <= 0:
        raise scenario_error(sc, "period_s and scale must be > 0", "plant")
    return RunConfig(sc, agents, secondary, links, plant)
