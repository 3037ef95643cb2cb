"""Scenario files: one TOML file (plus CSV tables) -> everything a study needs, loaded once.

Layer 1 (models and laws): imports the plant model, the agents' laws and the DSO's plan logic for
their parameter types, never Zenoh, a message type or a process. The file format is documented
in docs/scenarios.md; every mistake raises :class:`ScenarioError` with file, line and field.

* :mod:`.source`: TOML, ``extends``, shipped names, overrides (``--set``), file positions;
* :mod:`.case`: the electrical case ([bases], [network], devices, [[events]], [run]);
* :mod:`.swarm`: the swarm ([secondary], [links], [plant]);
* :mod:`.health`: the bands a run is judged against ([health]).
* :mod:`.tomltext`: the resolved scenario written back as TOML (``Scenario.to_toml``).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from gridswarm.plant.system import System
from gridswarm.scenario.blackstart import BlackStartSettings, parse_blackstart
from gridswarm.scenario.case import EVENT_KINDS, SOLVERS, Event, RunSettings, parse_case
from gridswarm.scenario.dispatch import DispatchSettings, parse_dispatch
from gridswarm.scenario.health import HealthSettings, parse_health
from gridswarm.scenario.source import (
    SCENARIO_DIR,
    ScenarioError,
    Source,
    extend,
    inline_tables,
    overrides_of,
    read_toml,
    resolve_scenario,
)
from gridswarm.scenario.swarm import LinkChange, LinkParams, Links, PlantSettings, Swarm, parse_swarm
from gridswarm.scenario.sync import SyncSettings, parse_sync

__all__ = [
    "EVENT_KINDS",
    "SCENARIO_DIR",
    "SOLVERS",
    "Event",
    "HealthSettings",
    "LinkChange",
    "LinkParams",
    "Links",
    "PlantSettings",
    "RunSettings",
    "Scenario",
    "ScenarioError",
    "Swarm",
    "load_scenario",
    "load_scenario_text",
    "resolve_scenario",
]

SECTIONS = (
    "case",
    "bases",
    "network",
    "loads",
    "gfr",
    "gfl",
    "sg",
    "grid",
    "dc",
    "buck",
    "events",
    "run",
    "secondary",
    "links",
    "plant",
    "sync",
    "dispatch",
    "blackstart",
    "health",
)


@dataclass
class Scenario:
    path: Path
    name: str
    description: str
    system: System | None  # None for a file without a network
    events: list[Event]
    run: RunSettings
    swarm: Swarm | None  # None without grid-forming converters
    raw: dict  # the whole parsed TOML (extends resolved)
    source: Source
    dispatch: DispatchSettings | None = None  # [dispatch]: the tertiary layer (Chapter 5)
    sync: SyncSettings | None = None  # [sync]: re-synchronisation with the main grid (Chapter 4)
    blackstart: BlackStartSettings | None = None  # [blackstart]: distributed black start (Chapter 6)
    health: HealthSettings = HealthSettings()  # [health]: the bands the run is judged against

    def needs_system(self) -> System:
        """The electrical system, or a ScenarioError for a file that has none."""
        if self.system is None:
            raise self.source.err("this needs an electrical network ([bases], [network])", "")
        return self.system

    def needs_swarm(self) -> Swarm:
        """The swarm settings, or a ScenarioError for a case without grid-forming converters."""
        if self.swarm is None:
            raise self.source.err("the swarm needs grid-forming converters ([gfr])", "")
        return self.swarm

    def to_toml(self) -> str:
        """The scenario as run: one TOML text, ``extends`` and overrides resolved, its CSV tables
        written in, its name explicit. It needs no other file, and ``load_scenario_text`` turns it
        back into the same scenario (what a run records and replays)."""
        from gridswarm.scenario.tomltext import dumps

        raw = inline_tables(self.raw, self.path.parent)
        raw["case"] = {"name": self.name, **{k: v for k, v in raw.get("case", {}).items() if k != "name"}}
        return dumps(raw)


def load_scenario(scenario: str | Path | Scenario, overrides: Mapping[str, object] | None = None) -> Scenario:
    """Parse and validate a scenario file (a path or a shipped name such as "ieee69"), or derive one
    from a loaded ``Scenario``, with ``overrides`` (dotted path -> value, ``{"links.delay_s": 0.05}``)
    applied after ``extends`` and validated like the file; an error names the override at fault."""
    if isinstance(scenario, Scenario):
        if not overrides:
            return scenario
        path, src, raw = scenario.path, scenario.source, copy.deepcopy(scenario.raw)
    else:
        path = resolve_scenario(scenario)
        text = path.read_text()
        raw = read_toml(path, text)
        src = Source(path, text)
        if "extends" in raw:
            raw = extend(src, path, raw)
    return _parse(path, src, raw, overrides)


def load_scenario_text(text: str, origin: str | Path, overrides: Mapping[str, object] | None = None) -> Scenario:
    """A scenario from its TOML text (e.g. ``Scenario.to_toml``'s); ``origin`` names it in errors,
    and relative paths in it (``extends``, CSV tables) are taken from its folder."""
    path = Path(origin)
    raw = read_toml(path, text)
    src = Source(path, text)
    if "extends" in raw:
        raw = extend(src, path, raw)
    return _parse(path, src, raw, overrides)


def _parse(path: Path, src: Source, raw: dict, overrides: Mapping[str, object] | None) -> Scenario:
    if overrides:
        changes = overrides_of(overrides)
        src = src.with_overrides(changes)
        for o in changes:
            o.apply(raw)
    for sec, val in raw.items():
        if sec not in SECTIONS:
            if not isinstance(val, dict):
                raise src.err(f"unknown top-level key '{sec}' (keys belong in a section)", "", sec)
            raise src.err(f"unknown section [{sec}] (known: {', '.join(SECTIONS)})", sec)
        if sec != "events" and not isinstance(val, dict):
            raise src.err(f"'{sec}' must be a table [{sec}]", "", sec)
    case = parse_case(src, raw)
    agents = tuple(case.system.gfr.names) if case.system is not None and case.system.gfr is not None else ()
    return Scenario(
        path,
        case.name,
        case.description,
        case.system,
        case.events,
        case.run,
        parse_swarm(src, raw, agents),
        raw,
        src,
        sync=parse_sync(src, raw, agents),
        dispatch=parse_dispatch(src, raw, agents),
        blackstart=parse_blackstart(src, raw, agents, case.system),
        health=parse_health(src, raw, agents),
    )
