"""The progress of a long job on stderr, the one helper every verb uses.

On a terminal it is a tqdm bar (done/total, elapsed, ETA, a note); anywhere else (a pipe, a log
file, CI) one plain line every ``PLAIN_EVERY_S`` wall seconds (``$GRIDSWARM_PROGRESS_S`` sets
another), the first after that long, so that a job shorter than that prints nothing. The Python
API shows none unless asked: a job shows its progress when its caller passes ``show=True``, or
with ``show=None`` when the command line has turned progress on (:func:`enable`; off with
``--json``).
"""

from __future__ import annotations

import os
import sys
import time
from typing import TextIO

PLAIN_EVERY_S = 5.0  # [wall s] between two plain lines
EVERY_ENV = "GRIDSWARM_PROGRESS_S"  # overrides it (a CI log may want fewer)
_enabled = False  # the command line's choice for the jobs that are not told


def enable(on: bool = True) -> None:
    """Show the progress of every job that is not told otherwise (the command line's default)."""
    global _enabled
    _enabled = on


class Progress:
    """``total`` units of ``unit`` (None: not known beforehand; ``decimals`` after the point: 0
    counts, 2 simulated seconds), labelled ``what``. ``set(n)`` or ``advance(k)``, each with an
    optional note (rates, the item at hand; ``doing(note)`` names the item before it is done);
    ``delay_s``: a terminal's bar appears only once the job has taken that long. A context manager:
    leaving it closes the display."""

    def __init__(
        self,
        what: str,
        total: float | None,
        unit: str,
        *,
        decimals: int = 0,
        show: bool | None = None,
        delay_s: float = 1.0,
        file: TextIO | None = None,
        every_s: float | None = None,
    ):
        self.what, self.total, self.unit = what, total, unit
        self.every_s = every_s if every_s is not None else _plain_every()
        self.file = file if file is not None else sys.stderr
        self.on = _enabled if show is None else show
        self.n, self.note, self.t0 = 0.0, "", time.monotonic()
        self.last = self.t0  # when the last plain line went out (the start: none yet)
        self.printed = False
        if total is None:  # an open count: no bar, no ETA
            num = f"{{n:.{decimals}f}} {unit}"
            self.bar_format = f"{{desc}}: {num} [{{elapsed}}{{postfix}}]"
            self.plain_format = f"{{desc}}: {num}, {{elapsed}} elapsed{{postfix}}"
        else:
            num = f"{{n:.{decimals}f}}/{{total:.{decimals}f}} {unit}"
            self.bar_format = f"{{desc}}: {{percentage:3.0f}}%|{{bar}}| {num} [{{elapsed}}<{{remaining}}{{postfix}}]"
            self.plain_format = (
                f"{{desc}}: {num} ({{percentage:.0f}} %), {{elapsed}} elapsed, ETA {{remaining}}{{postfix}}"
            )
        self.bar = None
        if self.on and _is_terminal(self.file):
            from tqdm import tqdm  # here: every process of a run starts through the CLI, most show nothing

            self.bar = tqdm(
                total=total, desc=what, bar_format=self.bar_format, file=self.file, delay=delay_s, leave=False
            )

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, kind, *_) -> None:
        self.close(done=kind is None)

    def advance(self, k: float = 1, note: str | None = None) -> None:
        self.set(self.n + k, note)

    def doing(self, note: str) -> None:
        """Name the item at hand (before it is done)."""
        self.set(self.n, note)

    def set(self, n: float, note: str | None = None) -> None:
        """``n`` units done (of ``total``); ``note`` replaces the previous one (None keeps it)."""
        if not self.on:
            return
        self.n = n if self.total is None else min(n, self.total)
        if note is not None:
            self.note = note
        if self.bar is not None:
            self.bar.set_postfix_str(self.note, refresh=False)
            self.bar.update(self.n - self.bar.n)  # tqdm redraws at most every 0.1 s
            return
        now = time.monotonic()
        if now - self.last >= self.every_s:
            self.last = now
            self.printed = True
            print(self.line(now - self.t0), file=self.file, flush=True)

    def line(self, elapsed: float) -> str:
        """The plain line after ``elapsed`` wall seconds."""
        from tqdm import tqdm

        return tqdm.format_meter(
            self.n, self.total, elapsed, prefix=self.what, postfix=self.note or None, bar_format=self.plain_format
        )

    def close(self, done: bool = True) -> None:
        """The bar goes; a plain display that printed says the job is done (not when it failed)."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        elif self.on and self.printed and done:
            from tqdm import tqdm

            took = tqdm.format_interval(time.monotonic() - self.t0)
            print(f"{self.what}: done, {took} elapsed", file=self.file, flush=True)
        self.on = False


def _plain_every() -> float:
    try:
        return float(os.environ.get(EVERY_ENV, PLAIN_EVERY_S))
    except ValueError:
        return PLAIN_EVERY_S


def _is_terminal(file: TextIO) -> bool:
    try:
        return file.isatty()
    except (AttributeError, ValueError):  # a closed or file-like stream
        return False
