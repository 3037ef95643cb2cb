"""Reading a scenario file: TOML with ``extends``, shipped names, and the file line of every table
and key, so that each section parser can raise a :class:`ScenarioError` that names the file, the
line and what is wrong."""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path

import gridswarm.scenarios
from gridswarm.errors import GridswarmError

SCENARIO_DIR = Path(gridswarm.scenarios.__file__).resolve().parent
# Table-valued keys whose string values are CSV paths, relative to the file that gives them.
TABLE_KEYS = {
    "network": ("branches", "buses", "shunts"),
    "loads": ("table",),
    "dc": ("buses", "lines", "loads"),
    "dispatch": ("costs",),
}

_HEADER = re.compile(r"^\s*(\[\[?)\s*([A-Za-z_][\w.\-]*)\s*\]\]?")
_KEY = re.compile(r"^\s*([A-Za-z0-9_\-]+)\s*=")


class ScenarioError(GridswarmError, ValueError):
    """A scenario file (or one of its CSV tables) is malformed; the message says where and why."""


class Source:
    """Positions of the tables and keys of one TOML text (tomllib gives none, so scan the text)."""

    def __init__(self, path: Path, text: str):
        self.path = path
        self.tables: list[tuple[str, int, dict[str, int]]] = [("", 1, {})]  # (name, line, keys)
        for no, line in enumerate(text.splitlines(), 1):
            if m := _HEADER.match(line):
                self.tables.append((m.group(2), no, {}))
            elif m := _KEY.match(line):
                self.tables[-1][2].setdefault(m.group(1), no)

    def line(self, section: str, key: str | None = None, index: int = 0) -> int:
        hits = [t for t in self.tables if t[0] == section]
        if index >= len(hits):
            return 1
        _, no, keys = hits[index]
        return keys.get(key, no) if key else no

    def err(self, msg: str, section: str, key: str | None = None, index: int = 0) -> ScenarioError:
        """A ScenarioError at the line of ``[section] key`` (the ``index``-th table of that name)."""
        where = f"[{section}] " if section else ""
        return ScenarioError(f"{self.path}:{self.line(section, key, index)}: {where}{msg}")


def resolve_scenario(name_or_path: str | Path) -> Path:
    """An existing path as given, else a bare name ("ieee69") looked up in :data:`SCENARIO_DIR`."""
    p = Path(name_or_path)
    if p.is_file():
        return p.resolve()
    for cand in (SCENARIO_DIR / p, SCENARIO_DIR / f"{p}.toml"):
        if cand.is_file():
            return cand
    known = ", ".join(sorted(q.stem for q in SCENARIO_DIR.glob("*.toml")))
    raise ScenarioError(f"{name_or_path}: no such scenario file or shipped scenario (shipped: {known})")


def read_toml(path: Path, text: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{path}: invalid TOML: {e}") from None


def extend(src: Source, path: Path, raw: dict, depth: int = 0) -> dict:
    """``extends = "base.toml"``: start from the base scenario (path relative to this file) and
    override it table by table, key by key; arrays such as [[events]] replace the base's. CSV paths
    of the base stay relative to the base file."""
    if not isinstance(raw["extends"], str) or not (path.parent / raw["extends"]).resolve().is_file():
        raise src.err(f"extends: no scenario file {raw['extends']!r} next to this one", "", "extends")
    if depth > 8:
        raise src.err("extends: the chain of base scenarios is too long (a cycle?)", "", "extends")
    base_path = (path.parent / raw["extends"]).resolve()
    base = read_toml(base_path, base_path.read_text())
    for sec, keys in TABLE_KEYS.items():
        for key in keys:
            val = base.get(sec, {}).get(key)
            if isinstance(val, str):
                base[sec][key] = str((base_path.parent / val).resolve())
    if "extends" in base:
        base = extend(src, base_path, base, depth + 1)
    merged = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    merged.get("case", {}).pop("name", None)  # an extending file is its own case (default: its file name)
    for sec, val in raw.items():
        if sec == "extends":
            continue
        merged[sec] = {**merged[sec], **val} if isinstance(val, dict) and isinstance(merged.get(sec), dict) else val
    return merged


class Table:
    """Typed access to one table, errors at its file line (``parent`` for an inline table)."""

    def __init__(
        self,
        src: Source,
        raw: dict,
        section: str,
        allowed: set[str],
        index: int = 0,
        parent: tuple[str, str] | None = None,
    ):
        self.src, self.raw, self.section, self.index, self.parent = src, raw, section, index, parent
        if not isinstance(raw, dict):
            raise self.err(f"[{section}] must be a table")
        for key in raw:
            if key not in allowed:
                raise self.err(f"unknown key '{key}' (known: {', '.join(sorted(allowed))})", key)

    def err(self, msg: str, key: str | None = None) -> ScenarioError:
        if self.parent is not None and not any(t[0] == self.section for t in self.src.tables):
            return self.src.err(f"{self.parent[1]}: {msg}", self.parent[0], self.parent[1])
        return self.src.err(msg, self.section, key, self.index)

    def num(
        self,
        key: str,
        default=None,
        *,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
        required: bool = False,
    ):
        """The number at ``key`` (float), within [lo, hi] (lo excluded with ``lo_open``); ``default``
        when absent, an error when absent and ``required``."""
        if key not in self.raw:
            if required:
                raise self.err(f"missing key '{key}'")
            return default
        val = self.raw[key]
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
            raise self.err(f"key '{key}' must be a number, got {val!r}", key)
        val = float(val)
        if lo is not None and (val < lo or (lo_open and val == lo)):
            raise self.err(f"key '{key}' must be {'>' if lo_open else '>='} {lo:g}, got {val:g}", key)
        if hi is not None and val > hi:
            raise self.err(f"key '{key}' must be <= {hi:g}, got {val:g}", key)
        return val

    def pos(self, key: str, default):
        return self.num(key, default, lo=0, lo_open=True)

    def choice(self, key: str, default, options: tuple):
        val = self.raw.get(key, default)
        if val not in options or isinstance(val, bool):
            raise self.err(f"key '{key}' must be one of {', '.join(map(repr, options))}, got {val!r}", key)
        return val

    def flag(self, key: str, default: bool) -> bool:
        val = self.raw.get(key, default)
        if not isinstance(val, bool):
            raise self.err(f"key '{key}' must be true or false, got {val!r}", key)
        return val
