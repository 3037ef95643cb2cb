"""What several verbs share: the verb's parser with its SCENARIO and --set, the scenario they
name, the numbers and clock options they take, and the --json output."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from typing import Any

from gridswarm.scenario import Scenario, load_scenario
from gridswarm.scenario.source import parse_set, parse_value

MODES = ("lockstep", "realtime")
SCENARIO_HELP = "a scenario file (.toml) or the name of a shipped one (gridswarm scenarios lists them)"
SET_HELP = (
    "override a value of the scenario, after its extends, validated like the file (repeatable): "
    "--set links.delay_s=0.05, --set 'secondary.graph=\"ring\"', --set 'gfr.m_p=[1e-7, 2e-7]' "
    "(TOML values; a bare word is a string)"
)
Job = Callable[[argparse.Namespace], int]  # what a verb does, given its arguments; its exit status


def verb(
    sub: argparse._SubParsersAction,
    name: str,
    func: Job,
    summary: str,
    detail: str,
    scenario: bool | str = True,
    sets: bool = True,
) -> argparse.ArgumentParser:
    """The parser of verb ``name``. ``scenario``: True (required), False (none) or the name of the
    shipped one it defaults to; ``sets``: with the scenario's --set."""
    q = sub.add_parser(
        name, help=summary, description=f"{summary}.\n\n{detail}", formatter_class=argparse.RawDescriptionHelpFormatter
    )
    if isinstance(scenario, str):
        q.add_argument("scenario", nargs="?", metavar="SCENARIO", help=f"{SCENARIO_HELP} (default: {scenario})")
    elif scenario:
        q.add_argument("scenario", metavar="SCENARIO", help=SCENARIO_HELP)
    if scenario and sets:
        add_sets(q)
    q.set_defaults(func=func)
    return q


def add_sets(q: argparse.ArgumentParser) -> None:
    q.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help=SET_HELP)


def scenario_of(args: argparse.Namespace, default: str | None = None) -> Scenario:
    """SCENARIO (or ``default``) with its ``--set`` overrides."""
    overrides = {}
    for text in getattr(args, "set", None) or []:
        path, value = parse_set(text)
        overrides[path] = parse_value(value)
    return load_scenario(args.scenario or default, overrides)


def positive(name: str) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            val = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not val > 0:
            raise argparse.ArgumentTypeError(f"{name} must be > 0, got {text}")
        return val

    return parse


def add_mode(q: argparse.ArgumentParser | argparse._MutuallyExclusiveGroup) -> None:
    q.add_argument("--mode", choices=MODES, help="clock mode (default: the scenario's)")


def add_duration(q: argparse.ArgumentParser, help: str = "simulated time [s] (default: the scenario's)") -> None:
    q.add_argument("--duration", type=positive("--duration"), help=help)


def add_json(q: argparse.ArgumentParser, help: str = "print the result as JSON") -> None:
    q.add_argument("--json", action="store_true", help=help)


def show(args: argparse.Namespace, result: Any, text: Callable[[Any], str]) -> None:
    """The result on stdout: indented JSON with --json, else as ``text`` words it."""
    print(json.dumps(result, indent=1) if args.json else text(result))
