"""What every verb of the ``gridswarm`` command shares, without loading a model: option errors as
one line, and the exit statuses of the command (gridswarm/app/cli.py's docstring lists them)."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable

from gridswarm.errors import GridswarmError


class OneLineParser(argparse.ArgumentParser):
    """Bad options are one line (no usage block), exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def exit_status(verb: str, call: Callable[[], int]) -> int:
    """The exit status of ``call()``, the job of ``verb``: its own, 2 for bad input and 1 for a
    job that failed (a GridswarmError, one line on stderr), 130 interrupted, 141 when the reader of
    stdout went away (quietly, as ``ls`` does)."""
    try:
        status = call()
        sys.stdout.flush()  # a reader that went away shows here, not as a traceback at the interpreter's exit
        return status
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except GridswarmError as exc:
        print(f"gridswarm {verb}: error: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, ValueError) else 1
    except KeyboardInterrupt:
        print(f"gridswarm {verb}: interrupted", file=sys.stderr)
        return 130
