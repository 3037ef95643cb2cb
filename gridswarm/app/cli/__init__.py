"""The gridswarm command: one verb per job, the only command-line front-end of the project.

SCENARIO is a scenario file (TOML) or the name of a shipped one (default, ieee69, ch3_case1, ...;
"gridswarm scenarios" lists them); --set SECTION.KEY=VALUE (repeatable) overrides a value of it.
Every verb that produces numbers has --json. A job that takes more than a few seconds shows its
progress on stderr: a bar on a terminal, else a line every 5 s (none with --json). Exit status:
0 done, 1 the job ran but failed (a role died, no convergence), 2 bad input (the message names the
file, line or option at fault), 130 interrupted, 141 the reader of stdout went away; run also 3
when the run's health verdict is "degraded" and 4 when it is "unstable" (docs/wire.md). The verbs
call the Python API (gridswarm/app/api.py).
"""

from __future__ import annotations

import argparse
import sys
import warnings

from gridswarm import __version__
from gridswarm.app import progress
from gridswarm.app.cli import (
    analysis,
    bench,
    deploy,
    links,
    offline,
    replay,
    roles,
    run,
    scenarios,
    studies,
    sweep,
)
from gridswarm.app.cli.run import RUN_DEFAULT
from gridswarm.app.cli.studies import DISPATCH_DEFAULT
from gridswarm.app.command import OneLineParser, exit_status

__all__ = ["DISPATCH_DEFAULT", "RUN_DEFAULT", "main", "parser"]
# The docstring above is `gridswarm --help`. Each module holds a group of verbs and adds their
# parsers (add); GROUPS is the order --help lists them in.
GROUPS = (scenarios, offline, bench, analysis, run, sweep, deploy, links, studies, replay, roles)


def parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="gridswarm", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"gridswarm {__version__}")
    sub = p.add_subparsers(dest="verb", required=True, metavar="VERB", parser_class=OneLineParser)
    for group in GROUPS:
        group.add(sub)
    return p


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """A warning as one line (no source line): the API's about an operating point as it words
    them, any other (a library's) with its kind."""
    from gridswarm.app.api import OperatingPointWarning

    kind = "" if issubclass(category, OperatingPointWarning) else f"{category.__name__}: "
    print(f"gridswarm: warning: {kind}{message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    warnings.showwarning = _show_warning
    progress.enable(not getattr(args, "json", False))
    return exit_status(args.verb, lambda: args.func(args))
