"""``gridswarm links`` in the command's help: the verb itself is gridswarm/app/links.py, which
``python -m gridswarm links`` runs without the rest of the command line."""

from __future__ import annotations

import argparse

from gridswarm.app import links
from gridswarm.app.cli.options import verb


def add(sub: argparse._SubParsersAction) -> None:
    links.add_arguments(verb(sub, "links", links.run, links.SUMMARY, links.DETAIL, scenario=False))
