"""Several copies of the 69-bus feeder joined at a common bus: the large cases of the scaling study.

``scenario_files(n)`` gives the TOML text and the two CSV tables of ``n`` copies of the shipped
``ieee69`` feeder (``scenarios/ieee69.toml``, ``scenarios/data/ieee69/*.csv``); ``write(n, out)``
writes them. The shipped ``scenarios/ieee69x10.toml`` and ``scenarios/data/ieee69x10/`` are
``write(10, SCENARIO_DIR)`` (a test checks that they are up to date); the bench builds the other
sizes in a temporary folder.

Construction (n feeders, 69 n buses, 7 n grid-forming converters):

* Feeder f (1..n) keeps the data of Table C.2; its bus b becomes bus ``(f - 1) * 69 + b``, so
  feeder 1 is the shipped feeder, bus numbers unchanged, and ``n = 1`` is ``ieee69`` itself.
* The common bus is bus 1 (feeder 1's bus 1). Every other feeder's bus 1 (70, 139, ...) is tied to
  it through a line with the impedance of the feeder's own trunk from its first converter to its
  second (lines 1-2 ... 10-11 in series, 1.9224 + j0.8206 ohm): the feeders' first converters are
  as far apart electrically as two neighbours in a feeder. The network stays radial: one tree of
  69 n buses, 69 n - 1 lines. A tie as short as line 1-2 (0.0005 + j0.0012 ohm) put the first
  converters of the feeders practically in parallel, and their reactive-power loops then
  oscillate: the linearised plant with its secondary control had a mode at +10.6 +- j195 1/s
  (31 Hz, DG1/Q_f and DG8/Q_f) with two feeders, +11.4 with ten, and the 690-bus run left the
  voltage range after about 3 s.
* Loads are copied with their feeder (loads ``L<bus>`` at the new bus numbers), and so are the
  converters: feeder f's k-th converter is ``DG<7 (f - 1) + k>`` at bus ``(f - 1) * 69 + b_k``
  (b_k = 1, 11, ..., 61), all with the Table C.1 parameters of ``ieee69``. The power flow is the
  secondary-control steady state: every converter shares alike (pf "share"), DG1 the leader.
* The consensus graph: within each feeder the chain of Fig. C.3 (its first converter -> ... ->
  its seventh), and across feeders a ring in both directions over the feeders' first converters
  (DG1, DG8, DG15, ...). DG1 is the pinned leader, so every agent is reached from it within
  n / 2 + 6 hops (a chain over all 7 n converters would take 7 n - 1).
* Everything else (bases, converter parameters, the +20 % step of load L61 at 0.5 s, the run
  settings) comes from ``ieee69.toml`` through ``extends``.
"""

from __future__ import annotations

import csv
import io
import tomllib
from pathlib import Path

from gridswarm.scenario.source import SCENARIO_DIR

BASE = SCENARIO_DIR / "ieee69.toml"


def name(n: int) -> str:
    return "ieee69" if n == 1 else f"ieee69x{n}"


def _base() -> tuple[list[dict], list[dict], list[int], int]:
    raw = tomllib.loads(BASE.read_text())
    rows = lambda key: list(csv.DictReader(_nocomment((BASE.parent / key).read_text())))
    branches, loads = rows(raw["network"]["branches"]), rows(raw["loads"]["table"])
    buses = {int(r[c]) for r in branches for c in ("from", "to")}
    if buses != set(range(1, len(buses) + 1)):
        raise ValueError(f"{BASE}: the feeder's buses must be numbered 1..n")
    return branches, loads, list(raw["gfr"]["bus"]), len(buses)


def tie_ohm(branches: list[dict], gfr_bus: list[int]) -> tuple[float, float]:
    """(R, X) [ohm] of the feeder's path from its first converter's bus to its second's, in series."""
    parent = {int(r["to"]): (int(r["from"]), float(r["r_ohm"]), float(r["x_ohm"])) for r in branches}
    r = x = 0.0
    bus = gfr_bus[1]
    while bus != gfr_bus[0]:
        if bus not in parent:
            raise ValueError(f"{BASE}: bus {gfr_bus[0]} is not upstream of bus {gfr_bus[1]}")
        bus, dr, dx = parent[bus]
        r, x = r + dr, x + dx
    return round(r, 10), round(x, 10)


def _nocomment(text: str) -> io.StringIO:
    return io.StringIO("".join(ln for ln in text.splitlines(keepends=True) if not ln.lstrip().startswith("#")))


def _csv(header: list[str], rows: list[list]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def graph(n: int, per_feeder: int = 7) -> list[list[str]]:
    """The consensus graph of n feeders (module docstring): [src, dst] edges."""
    dg = lambda f, k: f"DG{per_feeder * f + k + 1}"
    edges = [[dg(f, k), dg(f, k + 1)] for f in range(n) for k in range(per_feeder - 1)]
    if n == 2:
        edges += [[dg(0, 0), dg(1, 0)], [dg(1, 0), dg(0, 0)]]
    elif n > 2:
        for f in range(n):
            g = (f + 1) % n
            edges += [[dg(f, 0), dg(g, 0)], [dg(g, 0), dg(f, 0)]]
    return edges


def scenario_files(n: int, extends: str = "ieee69.toml", data: str | None = None) -> dict[str, str]:
    """The files of the n-feeder case by relative path: ``<name>.toml`` (extending ``extends``,
    a path relative to the TOML file) and its tables under ``data`` (default ``data/<name>``)."""
    if n < 1:
        raise ValueError("at least one feeder")
    branches, loads, gfr_bus, nb = _base()
    nm = name(n) if n > 1 else "ieee69x1"
    data = data or f"data/{nm}"
    br_rows, ld_rows = [], []
    tie = tie_ohm(branches, gfr_bus)
    for f in range(n):
        off = f * nb
        if f:
            br_rows.append([1, off + 1, *tie])
        br_rows += [[int(r["from"]) + off, int(r["to"]) + off, r["r_ohm"], r["x_ohm"]] for r in branches]
        ld_rows += [[int(r["bus"]) + off, r["p_kw"], r["q_kvar"]] for r in loads]
    k = len(gfr_bus)
    names = [f"DG{i + 1}" for i in range(n * k)]
    buses = [f * nb + b for f in range(n) for b in gfr_bus]
    edges = graph(n, k)
    toml = "\n".join(
        [
            f"# {n} copies of the modified IEEE 69-bus feeder joined at bus 1: {n * nb} buses, {n * k} GFr-VSCs.",
            "# Written by gridswarm.scenario.feeders.write (do not edit: rerun it); the construction is in",
            "# that module's docstring and docs/scenarios.md. Everything not set here is ieee69.toml's.",
            f'extends = "{extends}"',
            "",
            "[case]",
            f'name = "{nm}"',
            f'description = "{n} x the 69-bus feeder at a common bus: {n * nb} buses, {n * k} GFr, consensus '
            'chain per feeder + ring over the feeder leaders"',
            "",
            "[network]",
            f'branches = "{data}/branches.csv"   # feeder f bus b -> (f-1)*69 + b; tie 1-(f-1)*69+1',
            "",
            "[loads]",
            f'table = "{data}/loads.csv"',
            "",
            "[gfr]",
            "names = [" + ", ".join(f'"{x}"' for x in names) + "]",
            "bus = [" + ", ".join(str(b) for b in buses) + "]",
            "",
            "[secondary]   # the Table C.1 gains of default.toml",
            "c_f = 1.0",
            "c_v = 1.0",
            "B = 1.0",
            "beta = 0.0",
            'leader = "DG1"',
            "# chain within each feeder (Fig. C.3), ring in both directions over DG1, DG8, DG15, ...",
            "graph = [" + ", ".join(f'["{a}", "{b}"]' for a, b in edges) + "]",
            'trigger = "periodic"',
            "",
            "[links]",
            "delay_s = 0.01",
            "",
            "[plant]",
            "period_s = 0.01",
            'mode = "lockstep"',
            "",
        ]
    )
    return {
        f"{nm}.toml": toml,
        f"{data}/branches.csv": _csv(["from", "to", "r_ohm", "x_ohm"], br_rows),
        f"{data}/loads.csv": _csv(["bus", "p_kw", "q_kvar"], ld_rows),
    }


def write(n: int, out: Path, extends: str | None = None) -> Path:
    """Write the n-feeder case into ``out`` (``extends``: the path of ieee69.toml relative to
    ``out``; default: the shipped one, relative when ``out`` is the shipped folder); returns the
    TOML file's path."""
    out = Path(out)
    if extends is None:
        extends = "ieee69.toml" if out.resolve() == SCENARIO_DIR.resolve() else str(BASE.resolve())
    files = scenario_files(n, extends)
    for rel, text in files.items():
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_text(text)
    return out / next(iter(files))


if __name__ == "__main__":  # python -m gridswarm.scenario.feeders [N]: regenerate the shipped case
    import sys

    print(write(int(sys.argv[1]) if len(sys.argv) > 1 else 10, SCENARIO_DIR))
