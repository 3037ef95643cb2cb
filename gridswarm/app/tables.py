"""Plain-text tables and numbers for the terminal: what the verbs print instead of dicts."""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence

_NUMBER = re.compile(r"^[+-]?(\d[\d,]*\.?\d*|\.\d+)(e[+-]?\d+)?( ?%)?$|^-?$")  # and "-" or blank


def num(x: float | int | None, spec: str = ".3g") -> str:
    """``x`` formatted by ``spec``; "-" for a value the study did not produce (None)."""
    return "-" if x is None else format(x, spec)


def table(headers: Sequence[str], rows: Iterable[Sequence[str]], indent: str = "  ") -> list[str]:
    """The lines of a table: the header, a rule, one line per row of cells (text). A column of
    numbers (and "-" or blank cells) is right-aligned, any other left-aligned; each as wide as its widest cell."""
    rows = [list(r) for r in rows]
    widths = [max([len(h)] + [len(r[k]) for r in rows]) for k, h in enumerate(headers)]
    right = [bool(rows) and all(_NUMBER.match(r[k]) for r in rows) for k in range(len(headers))]

    def line(cells: Sequence[str]) -> str:
        text = "  ".join(c.rjust(w) if r else c.ljust(w) for c, w, r in zip(cells, widths, right))
        return (indent + text).rstrip()

    return [line(headers), indent + "-" * (sum(widths) + 2 * (len(widths) - 1))] + [line(r) for r in rows]
