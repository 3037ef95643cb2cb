"""``gridswarm scenarios``: the shipped scenarios, each a SCENARIO by name."""

from __future__ import annotations

import argparse

from gridswarm.app.cli.options import add_json, show, verb


def add(sub: argparse._SubParsersAction) -> None:
    sl = verb(
        sub,
        "scenarios",
        _scenarios,
        "list the shipped scenarios with their descriptions",
        'Any of them is a SCENARIO by name. --json prints [{"name", "description", "extends", "path"}].',
        scenario=False,
    )
    add_json(sl, "print the list as JSON")


def _scenarios(args) -> int:
    from gridswarm.app import api

    show(args, api.list_scenarios(), _table)
    return 0


def _table(rows: list[dict]) -> str:
    width = max(len(r["name"]) for r in rows)
    return "\n".join(f"{r['name']:<{width}}  {r['description']}" for r in rows)
