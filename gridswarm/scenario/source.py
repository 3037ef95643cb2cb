"""Reading a scenario file: TOML with ``extends``, shipped names, and the file line of every table
and key, so that each section parser can raise a :class:`ScenarioError` that names the file, the
line and what is wrong."""

from __future__ import annotations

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
