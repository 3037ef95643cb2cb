"""The swarm settings of a scenario: [secondary], [links] and [plant] (format: docs/scenarios.md).

Defaults follow Table C.1: c_f = c_v = 1, B = 1, beta = 0, leader DG1 pinned to omega_ref =
v_ref = 1 pu, the chain graph DG1 -> DG2 -> ... (Fig. C.3), 10 ms links, periodic messages every
control period. The control period T_s = 10 ms is our choice: the consensus loops cross over near
1 rad/s, so T_s omega = 0.01 and the sampled laws follow the continuous ones of the thesis; it
also makes the 10 ms delay of Section 2.7.2 exactly one period. Bad values raise ScenarioError
naming the file line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from gridswarm.agents.graph import CommGraph, chain, parse_edges, ring
from gridswarm.agents.secondary import SecondaryParams
from gridswarm.plant.settings import PlantSettings
from gridswarm.scenario.source import ScenarioError, Source

MODES = ("lockstep", "realtime")


@dataclass(frozen=True)
class LinkParams:
    """Impairment of one directed link: delay and uniform extra jitter [s], loss probability, cut."""

    delay_s: float = 0.01
    jitter_s: float = 0.0
    loss: float = 0.0
    cut: bool = False


@dataclass(frozen=True)
class LinkChange:
    """A [[links.event]]: at sim time ``t`` [s] apply ``op`` ("set", "cut", "restore") to ``edges``
    ((src, dst) pairs; empty: every link), for "set" with the given parameters."""

    t: float
    op: str
    edges: tuple[tuple[str, str], ...] = ()
    delay_s: float | None = None
    jitter_s: float | None = None
    loss: float | None = None


@dataclass(frozen=True)
class Links:
    default: LinkParams = LinkParams()
    edges: dict = field(default_factory=dict)  # (src, dst) -> LinkParams
    events: tuple[LinkChange, ...] = ()  # impairment changes during the run, by time

    def params(self, src: str, dst: str) -> LinkParams:
        return self.edges.get((src, dst), self.default)


@dataclass(frozen=True)
class Swarm:
    """Everything the processes of a run share besides the electrical case."""

    agents: tuple[str, ...]  # converter names, case order: one agent each
    graph: CommGraph  # the secondary layer's communication graph and pinning
    secondary: SecondaryParams
    links: Links
    plant: PlantSettings


class _Section:
    """Typed access to one table of the TOML, errors at its file line."""

    def __init__(self, src: Source, raw: dict, name: str, allowed: set[str]):
        self.src, self.name, self.raw = src, name, raw.get(name, {})
        for key in self.raw:
            if key not in allowed:
                raise self.err(f"unknown key '{key}' (known: {', '.join(sorted(allowed))})", key)

    def err(self, msg: str, key: str | None = None, index: int = 0) -> ScenarioError:
        return self.src.err(msg, self.name, key, index)

    def get(self, key: str, default, kind: type):
        val = self.raw.get(key, default)
        if kind is float and isinstance(val, int) and not isinstance(val, bool):
            val = float(val)
        if not isinstance(val, kind) or (kind in (int, float) and isinstance(val, bool)):
            raise self.err(f"key '{key}' must be {kind.__name__}, got {val!r}", key)
        return val


def _graph(sec: _Section, agents: tuple[str, ...]) -> tuple:
    graph = sec.raw.get("graph", "chain")
    if graph == "chain":
        return chain(agents)
    if graph == "ring":
        return ring(agents)
    if isinstance(graph, list):
        out = []
        for e in graph:
            if not (isinstance(e, list) and len(e) in (2, 3) and all(isinstance(v, str) for v in e[:2])):
                raise sec.err(f"graph edge {e!r} must be [src, dst] or [src, dst, weight]", "graph")
            for v in e[:2]:
                if v not in agents:
                    raise sec.err(f"graph edge {e!r}: {v!r} is not a converter of the case", "graph")
            out.append((e[0], e[1], float(e[2]) if len(e) == 3 else 1.0))
        return tuple(out)
    raise sec.err(f"graph must be 'chain', 'ring' or a list of edges, got {graph!r}", "graph")


def _secondary(src: Source, raw: dict, agents: tuple[str, ...]) -> tuple[SecondaryParams, CommGraph]:
    sec = _Section(
        src,
        raw,
        "secondary",
        {
            "c_f",
            "c_v",
            "B",
            "beta",
            "omega_ref",
            "v_ref",
            "t_on",
            "leader",
            "graph",
            "trigger",
            "trigger_gains",
            "dwell_s",
        },
    )
    leader = sec.raw.get("leader", agents[0])
    leaders = [leader] if isinstance(leader, str) else leader
    for ld in leaders:
        if ld not in agents:
            raise sec.err(f"leader {ld!r} is not a converter of the case", "leader")
    trig = sec.get("trigger", "periodic", str)
    if trig not in ("periodic", "event"):
        raise sec.err(f"trigger must be 'periodic' or 'event', got {trig!r}", "trigger")
    g = sec.raw.get("trigger_gains", 1e3)
    gains = {k: g for k in "vwpq"} if isinstance(g, (int, float)) and not isinstance(g, bool) else g
    if (
        not isinstance(gains, dict)
        or set(gains) != set("vwpq")
        or any(not isinstance(v, (int, float)) or isinstance(v, bool) or v < 0 for v in gains.values())
    ):
        raise sec.err("trigger_gains must be a number or a table {v, w, p, q} of non-negative numbers", "trigger_gains")
    params = SecondaryParams(
        **{
            k: sec.get(k, getattr(SecondaryParams, k), float)
            for k in ("c_f", "c_v", "B", "beta", "omega_ref", "v_ref", "t_on", "dwell_s")
        },
        trigger=trig,
        gains={k: float(v) for k, v in gains.items()},
    )
    return params, CommGraph(agents, _graph(sec, agents), {ld: 1.0 for ld in leaders})


def _link_params(sec: _Section, r: dict, index: int, base: LinkParams, where: str) -> LinkParams:
    try:
        p = LinkParams(
            *(float(r.get(k, getattr(base, k))) for k in ("delay_s", "jitter_s", "loss")), bool(r.get("cut", base.cut))
        )
    except (TypeError, ValueError):
        raise sec.src.err(f"link parameters must be numbers: {r}", where, None, index) from None
    if p.delay_s < 0 or p.jitter_s < 0 or not 0 <= p.loss <= 1:
        raise sec.src.err(
            f"link parameters out of range (delay_s, jitter_s >= 0 s, 0 <= loss <= 1): {p}", where, None, index
        )
    return p


def _links(src: Source, raw: dict, agents: tuple[str, ...]) -> Links:
    sec = _Section(src, raw, "links", {"delay_s", "jitter_s", "loss", "edge", "event"})
    default = _link_params(sec, sec.raw, 0, LinkParams(), "links")
    edges = {}
    for i, e in enumerate(sec.raw.get("edge", [])):
        if e.get("src") not in agents or e.get("dst") not in agents:
            raise src.err(f"link edge needs src and dst among {list(agents)}, got {e}", "links.edge", None, i)
        edges[(e["src"], e["dst"])] = _link_params(sec, e, i, default, "links.edge")
    events = []
    for i, e in enumerate(sec.raw.get("event", [])):
        bad = set(e) - {"t", "op", "edges", "delay_s", "jitter_s", "loss"}
        t = e.get("t")
        if (
            bad
            or not isinstance(t, (int, float))
            or isinstance(t, bool)
            or t < 0
            or e.get("op") not in ("set", "cut", "restore")
        ):
            raise src.err(
                "link event needs t >= 0 [s] and op set, cut or restore"
                + (f" (unknown keys: {', '.join(sorted(bad))})" if bad else ""),
                "links.event",
                None,
                i,
            )
        try:
            pairs = tuple(parse_edges(e.get("edges", []), agents))
        except ValueError as exc:
            raise src.err(f"edges: {exc}", "links.event", "edges", i) from None
        vals = {k: e.get(k) for k in ("delay_s", "jitter_s", "loss")}
        if e["op"] == "set":
            if all(v is None for v in vals.values()):
                raise src.err(
                    "a 'set' link event needs at least one of delay_s, jitter_s, loss", "links.event", None, i
                )
            _link_params(sec, {k: v for k, v in vals.items() if v is not None}, i, LinkParams(), "links.event")
        events.append(LinkChange(float(t), e["op"], pairs, *(None if v is None else float(v) for v in vals.values())))
    return Links(default, edges, tuple(sorted(events, key=lambda c: c.t)))


def _plant(src: Source, raw: dict) -> PlantSettings:
    ranges = ("omega_star_range", "e_star_range")
    limits = ("contactor_dead_pu", "contactor_live_pu", "contactor_sync_pu")
    keys = {"period_s", "mode", "scale", "profile_every", "stale_periods", "stall_s", "answer_s", *ranges, *limits}
    sec = _Section(src, raw, "plant", keys)
    d = PlantSettings()
    got: dict[str, tuple[float, float]] = {}
    for key in ranges:  # [lo, hi] in pu: the set points the plant accepts
        val = sec.raw.get(key, list(getattr(d, key)))
        if not (
            isinstance(val, list)
            and len(val) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in val)
        ):
            raise sec.err(f"{key} must be [lo, hi], two numbers in pu, got {val!r}", key)
        lo, hi = float(val[0]), float(val[1])
        if not lo < hi:
            raise sec.err(f"{key} = {val!r}: lo must be below hi", key)
        if lo < 0 or (key == "omega_star_range" and lo == 0):
            raise sec.err(f"{key} = {val!r}: lo must be {'> 0' if key == 'omega_star_range' else '>= 0'} pu", key)
        got[key] = (lo, hi)
    plant = PlantSettings(
        period_s=sec.get("period_s", 0.01, float),
        mode=sec.get("mode", "lockstep", str),
        scale=sec.get("scale", 1.0, float),
        profile_every=sec.get("profile_every", 10, int),
        stale_periods=sec.get("stale_periods", 50, int),
        stall_s=sec.get("stall_s", 30.0, float),
        answer_s=sec.get("answer_s", d.answer_s, float),
        omega_star_range=got["omega_star_range"],
        e_star_range=got["e_star_range"],
        contactor_dead_pu=sec.get("contactor_dead_pu", d.contactor_dead_pu, float),
        contactor_live_pu=sec.get("contactor_live_pu", d.contactor_live_pu, float),
        contactor_sync_pu=sec.get("contactor_sync_pu", d.contactor_sync_pu, float),
    )
    if plant.mode not in MODES:
        raise sec.err(f"mode must be 'lockstep' or 'realtime', got {plant.mode!r}", "mode")
    for key in ("period_s", "scale", "profile_every", "stale_periods", "stall_s", "answer_s", *limits):
        if not getattr(plant, key) > 0:
            raise sec.err(f"{key} must be > 0, got {getattr(plant, key)!r}", key)
    if not plant.contactor_dead_pu < plant.contactor_live_pu:
        raise sec.err(
            f"contactor_dead_pu ({plant.contactor_dead_pu}) must be below contactor_live_pu "
            f"({plant.contactor_live_pu})",
            "contactor_dead_pu" if "contactor_dead_pu" in sec.raw else "contactor_live_pu",
        )
    return plant


def parse_swarm(src: Source, raw: dict, agents: tuple[str, ...]) -> Swarm | None:
    """The swarm of a case whose grid-forming converters are ``agents`` (None without any)."""
    if not agents:
        for name in ("secondary", "links", "plant"):
            if name in raw:
                raise src.err("the swarm needs grid-forming converters ([gfr])", name)
        return None
    secondary, graph = _secondary(src, raw, agents)
    return Swarm(agents, graph, secondary, _links(src, raw, agents), _plant(src, raw))
