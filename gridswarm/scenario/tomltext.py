"""TOML text of a parsed scenario table (the inverse of ``tomllib.loads`` for what scenarios hold).

``dumps(table)``: a root table -> TOML text that ``tomllib.loads`` turns back into an equal table:
scalars and arrays of the root first, then one ``[section]`` per table (``[a.b]`` for a table in a
table), then the root's arrays of tables as ``[[name]]`` blocks; an array of tables inside a
section is written inline, one table per line. Floats are written with
``repr`` (the shortest text that reads back to the same double), so the text round-trips bit for
bit. Values: str, bool, int, float (inf and nan included), lists and dicts of them.
"""

from __future__ import annotations

import json
import math
import re

_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def key(k: str) -> str:
    return k if _BARE.match(k) else _string(k)


def _string(s: str) -> str:
    # JSON's escapes (\" \\ \n \t \uXXXX ...) are TOML's; DEL is the one character TOML wants escaped
    # that JSON leaves alone.
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")


def value(v) -> str:
    """One value as TOML (inline: tables as ``{k = v, ...}``)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{key(k)} = {value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"no TOML form for {type(v).__name__} {v!r}")


def _is_table_array(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _body(table: dict, path: tuple[str, ...], out: list[str]) -> None:
    """The key/value lines of ``table`` under the header ``path``, then its sub-tables."""
    subs = {k: v for k, v in table.items() if isinstance(v, dict)}
    if path and (len(subs) < len(table) or not subs):
        out.append(f"\n[{'.'.join(key(p) for p in path)}]")
    for k, v in table.items():
        if k in subs:
            continue
        if _is_table_array(v):
            rows = "".join(f"    {value(x)},\n" for x in v)
            out.append(f"{key(k)} = [\n{rows}]")
        else:
            out.append(f"{key(k)} = {value(v)}")
    for k, v in subs.items():
        _body(v, (*path, k), out)


def dumps(table: dict) -> str:
    out: list[str] = []
    blocks = {k: v for k, v in table.items() if _is_table_array(v)}  # [[events]]: one block each, at the end
    _body({k: v for k, v in table.items() if k not in blocks}, (), out)
    for k, rows in blocks.items():
        for row in rows:
            out.append(f"\n[[{key(k)}]]")
            out += [f"{key(c)} = {value(x)}" for c, x in row.items()]
    return "\n".join(out).lstrip("\n") + "\n"
