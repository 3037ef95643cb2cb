"""Reading a scenario file: TOML with ``extends`` (a path next to the file or a shipped name),
overrides (``--set SECTION.KEY=VALUE``), and the file line of every table and key, so that each
section parser can raise a :class:`ScenarioError` that names the file and line, or the override,
and what is wrong."""

from __future__ import annotations

import copy
import csv
import math
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path

import gridswarm.scenarios
from gridswarm.errors import GridswarmError
from gridswarm.scenario import tomltext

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
_PATH = re.compile(r"^[A-Za-z_][\w\-]*(\.[\w\-]+)*$")


class ScenarioError(GridswarmError, ValueError):
    """A scenario file (or one of its CSV tables) is malformed; the message says where and why."""


class Override:
    """``--set PATH=VALUE``: the value at a dotted path of tables (``links.delay_s``, ``gfr.m_p``;
    a number picks an element of an array of tables, from 0: ``events.0.t``), replacing the file's."""

    def __init__(self, path: str, value):
        if not isinstance(path, str) or not _PATH.match(path):
            raise ScenarioError(f"--set {path}: want SECTION.KEY=VALUE (a dotted path of tables and keys)")
        self.path, self.value = path, _plain(path, value)
        self.parts = path.split(".")
        if self.parts[0] == "extends":
            raise ScenarioError(f"--set {path}: 'extends' is resolved before any --set (name the base in a file)")
        names = [p for p in self.parts if not p.isdigit()]
        self.names = tuple(names)  # the path without array indexes, as the parsers name tables
        self.index = next((int(p) for p in reversed(self.parts) if p.isdigit()), None)

    def __str__(self) -> str:
        return f"--set {self.path}={tomltext.value(self.value)}"

    def covers(self, names: tuple[str, ...], index: int) -> bool:
        """Whether this override set the value at ``names`` (or a table holding it)."""
        return names[: len(self.names)] == self.names and self.index in (None, index)

    def within(self, names: tuple[str, ...], index: int) -> bool:
        """Whether this override set something inside the table ``names``."""
        return self.names[: len(names)] == names and self.index in (None, index)

    def apply(self, raw: dict) -> None:
        node = raw
        for i, part in enumerate(self.parts[:-1]):
            here = ".".join(self.parts[: i + 1])
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
                    raise ScenarioError(f"{self}: {here} is not an element of the array ({len(node)} elements)")
                node = node[int(part)]
            elif isinstance(node, dict):
                node = node.setdefault(part, {})
            if not isinstance(node, (dict, list)):
                raise ScenarioError(f"{self}: {here} is a value, not a table")
        last = self.parts[-1]
        if isinstance(node, list):
            if not last.isdigit() or int(last) >= len(node):
                raise ScenarioError(f"{self}: {self.path} is not an element of the array ({len(node)} elements)")
            node[int(last)] = self.value
        else:
            node[last] = self.value


def _plain(path: str, v):
    """A Python value as the TOML value it stands for (numpy scalars -> numbers, tuples -> lists)."""
    if isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, (list, tuple)):
        return [_plain(path, x) for x in v]
    if isinstance(v, dict):
        return {str(k): _plain(path, x) for k, x in v.items()}
    if hasattr(v, "item") and callable(v.item):  # a numpy scalar
        return _plain(path, v.item())
    raise ScenarioError(f"--set {path}: a value must be a number, a string, a boolean or a list, got {v!r}")


def parse_value(text: str):
    """The value of ``--set KEY=TEXT``: TOML literal syntax (``0.05``, ``"ring"``, ``[1, 2]``,
    ``true``), or the text itself when it is not a TOML value (``--set secondary.graph=ring``)."""
    try:
        parsed = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        return text
    return parsed["v"] if list(parsed) == ["v"] else text


def parse_set(text: str) -> tuple[str, str]:
    """``SECTION.KEY=VALUE`` -> (path, value text)."""
    path, eq, val = text.partition("=")
    if not eq or not _PATH.match(path.strip()):
        raise ScenarioError(f"--set {text}: want SECTION.KEY=VALUE, e.g. --set links.delay_s=0.05")
    return path.strip(), val.strip()


def overrides_of(overrides: Mapping[str, object] | None) -> list[Override]:
    """The overrides of a mapping path -> value (values as given, e.g. by ``parse_value``). A CSV
    path among them is taken relative to the working directory, where the user typed it."""
    out = []
    for path, val in (overrides or {}).items():
        o = Override(path, val)
        if len(o.parts) == 2 and o.parts[1] in TABLE_KEYS.get(o.parts[0], ()) and isinstance(o.value, str):
            o.value = str(Path(o.value).resolve())
        out.append(o)
    return out


class Source:
    """Positions of the tables and keys of one TOML text (tomllib gives none, so scan the text),
    and the overrides applied on top of it: an error names the override that set the value."""

    def __init__(self, path: Path, text: str, overrides: tuple[Override, ...] = ()):
        self.path, self.overrides = path, overrides
        self.tables: list[tuple[str, int, dict[str, int]]] = [("", 1, {})]  # (name, line, keys)
        for no, line in enumerate(text.splitlines(), 1):
            if m := _HEADER.match(line):
                self.tables.append((m.group(2), no, {}))
            elif m := _KEY.match(line):
                self.tables[-1][2].setdefault(m.group(1), no)

    def with_overrides(self, overrides: list[Override]) -> Source:
        src = copy.copy(self)
        src.overrides = (*self.overrides, *overrides)
        return src

    def line(self, section: str, key: str | None = None, index: int = 0) -> int:
        hits = [t for t in self.tables if t[0] == section]
        if index >= len(hits):
            return 1
        _, no, keys = hits[index]
        return keys.get(key, no) if key else no

    def origin(self, section: str, key: str | None, index: int) -> str | None:
        """The override(s) behind ``[section] key``: the one that set it, or, for the table as a
        whole, every override inside it."""
        names = tuple(section.split(".")) if section else ()
        names += (key,) if key else ()
        hit = [o for o in self.overrides if o.covers(names, index)]
        if not hit and key is None:
            hit = [o for o in self.overrides if o.within(names, index)]
        return ", ".join(map(str, hit[-1:] if key else hit)) or None

    def err(self, msg: str, section: str, key: str | None = None, index: int = 0) -> ScenarioError:
        """A ScenarioError at the line of ``[section] key`` (the ``index``-th table of that name),
        or naming the override that set it."""
        where = f"[{section}] " if section else ""
        origin = self.origin(section, key, index) or f"{self.path}:{self.line(section, key, index)}"
        return ScenarioError(f"{origin}: {where}{msg}")


def resolve_scenario(name_or_path: str | Path) -> Path:
    """An existing path as given, else a bare name ("ieee69") looked up in :data:`SCENARIO_DIR`."""
    p = Path(name_or_path)
    if p.is_file():
        return p.resolve()
    shipped = _shipped(str(name_or_path))
    if shipped is not None:
        return shipped
    known = ", ".join(sorted(q.stem for q in SCENARIO_DIR.glob("*.toml")))
    raise ScenarioError(f"{name_or_path}: no such scenario file or shipped scenario (shipped: {known})")


def _shipped(name: str) -> Path | None:
    for cand in (SCENARIO_DIR / name, SCENARIO_DIR / f"{name}.toml"):
        if cand.is_file():
            return cand
    return None


def read_toml(path: Path, text: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{path}: invalid TOML: {e}") from None


def extend(src: Source, path: Path, raw: dict, depth: int = 0) -> dict:
    """``extends = "base.toml"``: start from the base scenario (a path relative to this file, else
    a shipped name such as "default") and override it table by table, key by key; arrays such as
    [[events]] replace the base's. CSV paths of the base stay relative to the base file."""
    base_path = (path.parent / raw["extends"]).resolve() if isinstance(raw["extends"], str) else None
    if base_path is not None and not base_path.is_file():
        base_path = _shipped(raw["extends"])
    if base_path is None:
        raise src.err(
            f"extends: {raw['extends']!r} is neither a scenario file next to this one nor a shipped scenario",
            "",
            "extends",
        )
    if depth > 8:
        raise src.err("extends: the chain of base scenarios is too long (a cycle?)", "", "extends")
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


def csv_rows(path: Path) -> list[tuple[int, dict]]:
    """(file line, row) of every data row of a CSV table (header first; ``#`` lines are comments)."""
    with open(path, newline="") as f:
        lines = [(no, line) for no, line in enumerate(f, 1) if line.strip() and not line.lstrip().startswith("#")]
    rows = csv.DictReader(line for _, line in lines)
    return [(lines[i + 1][0], r) for i, r in enumerate(rows)]


def inline_tables(raw: dict, folder: Path) -> dict:
    """``raw`` with every CSV table (a path relative to ``folder``) written in as an array of
    inline tables, the cells as the CSV's text: the same table without the file."""
    out = copy.deepcopy(raw)
    for sec, keys in TABLE_KEYS.items():
        for key in keys:
            val = out.get(sec, {}).get(key)
            if isinstance(val, str):
                rows = csv_rows((folder / val).resolve())
                out[sec][key] = [{c: v for c, v in r.items() if c is not None and v is not None} for _, r in rows]
    return out


def shipped_scenarios() -> list[dict]:
    """The shipped scenarios: name, description (after ``extends``), what they extend, file."""
    out = []
    for path in sorted(SCENARIO_DIR.glob("*.toml")):
        raw = read_toml(path, path.read_text())
        base = raw.get("extends")
        if base is not None:
            raw = extend(Source(path, ""), path, raw)
        case = raw.get("case", {})
        out.append(
            dict(
                name=path.stem,
                description=case.get("description", ""),
                extends=Path(base).stem if isinstance(base, str) else None,
                path=str(path),
            )
        )
    return out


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
        inline = self.parent is not None and not any(t[0] == self.section for t in self.src.tables)
        if inline and self.src.origin(self.section, key, self.index) is None:
            assert self.parent is not None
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
