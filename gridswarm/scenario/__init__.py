"""Scenario files: one TOML file (plus CSV tables) -> everything a study needs, loaded once.

Layer 1 (models and laws): imports the plant model, the agents' laws and the DSO's plan logic for
their parameter types, never Zenoh, a message type or a process. The file format is documented
in docs/scenarios.md; every mistake raises :class:`ScenarioError` with file, line and field.

* :mod:`.source`: TOML, ``extends``, shipped names, file positions;
* :mod:`.case`: the electrical case ([bases], [network], devices, [[events]], [run]);
* :mod:`.swarm`: the swarm ([secondary], [links], [plant]).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from gridswarm.plant.system import System
from gridswarm.scenario.blackstart import BlackStartSettings, parse_blackstart
from gridswarm.scenario.case import EVENT_KINDS, SOLVERS, Event, RunSettings, parse_case
from gridswarm.scenario.dispatch import DispatchSettings, parse_dispatch
from gridswarm.scenario.source import SCENARIO_DIR, ScenarioError, Source, extend, read_toml, resolve_scenario
from gridswarm.scenario.swarm import LinkChange, LinkParams, Links, PlantSettings, Swarm, parse_swarm
from gridswarm.scenario.sync import SyncSettings, parse_sync

__all__ = [
    "EVENT_KINDS",
    "SCENARIO_DIR",
    "SOLVERS",
    "Event",
    "LinkChange",
    "LinkParams",
    "Links",
    "PlantSettings",
    "RunSettings",
    "Scenario",
    "ScenarioError",
    "Swarm",
    "load_scenario",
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


def load_scenario(path: str | Path) -> Scenario:
    """Parse and validate a scenario file (a path or a shipped name such as "ieee69")."""
    path = resolve_scenario(path)
    text = path.read_text()
    raw = read_toml(path, text)
    src = Source(path, text)
    if "extends" in raw:
        raw = extend(src, path, raw)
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
    )
