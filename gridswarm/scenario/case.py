"""The electrical case of a scenario file: [case], [bases], [network], [loads], the device
sections, [dc], [[events]] and [run] -> a per-unit :class:`~gridswarm.plant.system.System`, its
timed events and the run settings (format: docs/scenarios.md).

SI -> pu conversions follow the thesis per-unit system, eqs. (2.23)-(2.29), through
:class:`~gridswarm.plant.units.Bases`. Every bad input raises :class:`ScenarioError` naming the
file, the line and what is wrong.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from gridswarm.plant.events import ACTIONS, Action, EventError, LoadScale, parameters, params_of, target_error
from gridswarm.plant.system import AcNetwork, Buck, DcNetwork, GFl, GFr, Loads, MainGrid, SyncGen, System
from gridswarm.plant.units import Bases
from gridswarm.scenario.source import ScenarioError, Source, csv_rows

EVENT_KINDS = (*ACTIONS, "load_profile")  # a load_profile stands for load_scale steps
SOLVERS = ("auto", "emt", "reduced", "implicit", "adaptive")
ELECTRICAL = ("bases", "network", "loads", "gfr", "gfl", "sg", "grid", "dc", "buck", "events")


@dataclass(frozen=True)
class Event:
    """A timed plant event: ``action`` (plant/events.py: what happens to which element, checked
    when the file loaded) at ``t``."""

    t: float  # s
    action: Action
    line: int  # line of the event in the scenario file, for error messages

    @property
    def kind(self) -> str:
        return self.action.kind

    @property
    def target(self) -> str:
        return self.action.target

    @property
    def params(self) -> dict:
        return params_of(self.action)


@dataclass(frozen=True)
class RunSettings:
    duration: float = 2.0  # [s]
    step: float = 1e-4  # integration step [s]
    solver: str = "auto"  # one of SOLVERS
    record_every: int = 1  # keep every n-th step in the trajectory


@dataclass(frozen=True)
class Case:
    name: str
    description: str
    system: System | None  # None: a file without a network (e.g. [case] and [dispatch] only)
    events: list[Event]
    run: RunSettings


def parse_case(src: Source, raw: dict) -> Case:
    """The electrical case of the (``extends``-resolved) TOML tables ``raw``. A file with none of
    the electrical sections has no system; one with any of them needs [bases] and [network]."""
    case = _scalars(src, raw, "case")
    name = case["name"] or src.path.stem
    r = _scalars(src, raw, "run")
    for key in ("duration", "step", "record_every"):
        if r[key] <= 0:
            raise src.err(f"key '{key}' must be > 0", "run", key)
    run = RunSettings(**r)
    if not any(sec in raw for sec in ELECTRICAL):
        return Case(name, case["description"], None, [], run)
    for sec in ("bases", "network"):
        if sec not in raw:
            raise src.err(f"missing required section [{sec}]", "")
    system, names = _system(src, raw, name, case["frame"])
    return Case(name, case["description"], system, _events(src, raw, names), run)


# ----------------------------------------------------------------------------------------------
# Section schemas. Per key: (type, default (REQ = required), SI -> pu conversion or None).
# Set points (p_set, v_set, ...) are always pu; only physical parameters follow `units`.

REQ = object()
_M_D = lambda b, v: v * b.s_va  # rad/W -> rad per pu power, (4.3)  # noqa: E731
_OMEGA = lambda b, v: v * b.v_v / b.omega_b  # PLL gain (rad/s)/V -> pu  # noqa: E731

_GFR = {
    "bus": ("int", REQ, None),
    "names": ("str", None, None),
    "units": ("str", "pu", None),
    "m_p": ("float", REQ, Bases.m_p),
    "n_q": ("float", REQ, Bases.n_q),
    "tau_f": ("float", REQ, None),
    "k_pv": ("float", REQ, Bases.k_v_to_a),
    "k_iv": ("float", REQ, Bases.k_v_to_a),
    "k_pc": ("float", REQ, Bases.k_a_to_v),
    "k_ic": ("float", REQ, Bases.k_a_to_v),
    "f_i": ("float", REQ, None),
    "r_f": ("float", REQ, Bases.r),
    "l_f": ("float", REQ, Bases.l),
    "c_f": ("float", REQ, Bases.c),
    "r_cf": ("float", REQ, Bases.r),
    "r_c": ("float", REQ, Bases.r),
    "l_c": ("float", REQ, Bases.l),
    "r_vi": ("float", 0.0, Bases.r),
    "l_vi": ("float", 0.0, Bases.l),
    "vi_wc": ("float", 0.0, None),
    "m_d": ("float", 0.0, _M_D),
    "voltage_ff": ("bool", True, None),
    "pcc_closed": ("bool", True, None),
    "pf": ("str", "share", None),
    "p_set": ("float", 0.0, None),
    "q_set": ("float", 0.0, None),
    "v_set": ("float", 1.0, None),
    "theta_set": ("float", 0.0, None),
    "omega_star": ("float", 1.0, None),
    "e_star": ("float", 1.0, None),
    "level": ("str", "full", None),
    "lpf": ("scalar_bool", True, None),
    "lc_dynamic": ("scalar_bool", True, None),
}
_GFL = {
    "bus": ("int", REQ, None),
    "names": ("str", None, None),
    "units": ("str", "pu", None),
    "r_f": ("float", REQ, Bases.r),
    "l_f": ("float", REQ, Bases.l),
    "k_pc": ("float", REQ, Bases.k_a_to_v),
    "k_ic": ("float", REQ, Bases.k_a_to_v),
    "k_p_pll": ("float", REQ, _OMEGA),
    "k_i_pll": ("float", REQ, _OMEGA),
    "p_ref": ("float", 0.0, None),
    "q_ref": ("float", 0.0, None),
    "voltage_ff": ("bool", True, None),
    "dc_bus": ("int", -1, None),
    "loss_a": ("float", 0.0, None),
    "loss_b": ("float", 0.0, None),
    "loss_c": ("float", 0.0, None),
    "k_p_dc": ("float", 0.0, None),
    "k_i_dc": ("float", 0.0, None),
    "v_dc_ref": ("float", 1.0, None),
    "closed": ("bool", True, None),
}
_SG = {
    "bus": ("int", REQ, None),
    "names": ("str", None, None),
    "units": ("str", "pu", None),
    "h": ("float", REQ, None),
    "d": ("float", REQ, None),
    "r_s": ("float", REQ, Bases.r),
    "l_s": ("float", REQ, Bases.l),
    "pf": ("str", "slack", None),
    "p_set": ("float", 0.0, None),
    "v_set": ("float", 1.0, None),
    "theta_set": ("float", 0.0, None),
}
_GRID = {
    "bus": ("int", REQ, None),
    "names": ("str", None, None),
    "units": ("str", "pu", None),
    "v": ("float", 1.0, None),
    "theta": ("float", 0.0, None),
    "f_pu": ("float", 1.0, None),
    "r": ("float", REQ, Bases.r),
    "x": ("float", REQ, Bases.r),
    "closed": ("bool", True, None),
}
_BUCK = {
    "dc_bus": ("int", REQ, None),
    "names": ("str", None, None),
    "r": ("float", REQ, None),
    "l": ("float", REQ, None),
    "k_p": ("float", REQ, None),
    "k_i": ("float", REQ, None),
    "p_ref": ("float", 0.0, None),
}
_SCALARS = {
    "case": {"name": ("str", None), "description": ("str", ""), "frame": ("str", "fixed")},
    "bases": {"s_va": ("float", REQ), "v_v": ("float", REQ), "f_hz": ("float", 50.0)},
    "network": {
        "branches": ("table", None),
        "buses": ("table", None),
        "shunts": ("table", None),
        "units": ("str", "ohm"),
        "tiny_shunt_c": ("float", 0.0),
        "dynamic": ("bool", True),
        "open": ("list", None),
    },
    "loads": {
        "table": ("table", REQ),
        "units": ("str", "kw"),
        "sizing": ("str", "nominal"),
        "connection": ("str", "series"),
        "dynamic": ("bool", True),
        "constant_power": ("bool", False),
    },
    "dc": {"buses": ("table", REQ), "lines": ("table", None), "loads": ("table", None)},
    "run": {"duration": ("float", 2.0), "step": ("float", 1e-4), "solver": ("str", "auto"), "record_every": ("int", 1)},
}
_DEVICES = {"gfr": _GFR, "gfl": _GFL, "sg": _SG, "grid": _GRID, "buck": _BUCK}
_PREFIX = {"gfr": "DG", "gfl": "INV", "sg": "SG", "grid": "grid", "buck": "BUCK"}
_CHOICES = {
    ("case", "frame"): ("fixed", "device"),
    ("network", "units"): ("ohm", "pu"),
    ("loads", "units"): ("kw", "pu"),
    ("loads", "sizing"): ("nominal", "powerflow"),
    ("loads", "connection"): ("series", "parallel"),
    ("run", "solver"): SOLVERS,
    ("sg", "pf"): ("slack", "pv"),
    ("units",): ("si", "pu"),
    ("pf",): ("share", "slack", "pq", "pv", "droop"),
    ("level",): ("full", "static_cc", "ideal"),
}
_TYPES = {"float": (int, float), "int": (int,), "bool": (bool,), "str": (str,), "table": (str, list), "list": (list,)}


def _check_type(src: Source, sec: str, key: str, val, typ: str):
    ok = isinstance(val, _TYPES[typ]) and not (typ in ("float", "int") and isinstance(val, bool))
    if not ok:
        raise src.err(f"key '{key}' must be {typ}, got {type(val).__name__} {val!r}", sec, key)
    choices = _CHOICES.get((sec, key)) or _CHOICES.get((key,))
    if choices and typ == "str" and val not in choices:
        raise src.err(f"key '{key}' = {val!r} is not one of {', '.join(choices)}", sec, key)
    return float(val) if typ == "float" else val


def _scalars(src: Source, raw: dict, sec: str) -> dict:
    """Validate a section of scalar keys; returns key -> value with defaults filled in."""
    schema, got = _SCALARS[sec], raw.get(sec, {})
    for key in got:
        if key not in schema:
            raise src.err(f"unknown key '{key}' (known: {', '.join(schema)})", sec, key)
    out = {}
    for key, (typ, default) in schema.items():
        if key not in got:
            if default is REQ:
                raise src.err(f"missing required key '{key}'", sec)
            out[key] = default
        else:
            out[key] = _check_type(src, sec, key, got[key], typ)
    return out


def _device(src: Source, raw: dict, sec: str, bases: Bases, bus_of) -> dict | None:  # noqa: C901
    """A device section: every key a scalar (all devices) or a list (one per device); SI -> pu."""
    if sec not in raw:
        return None
    schema, got = _DEVICES[sec], raw[sec]
    for key in got:
        if key not in schema:
            raise src.err(f"unknown key '{key}' (known: {', '.join(schema)})", sec, key)
    idkey = "dc_bus" if sec == "buck" else "bus"
    if idkey not in got:
        raise src.err(f"missing required key '{idkey}'", sec)
    n = len(got[idkey]) if isinstance(got[idkey], list) else 1
    units = _check_type(src, sec, "units", got.get("units", "pu"), "str")
    out = {}
    for key, (typ, default, conv) in schema.items():
        if key == "units":
            continue
        if key not in got:
            if default is REQ:
                raise src.err(f"missing required key '{key}'", sec)
            if key == "names":
                default = "grid" if sec == "grid" and n == 1 else [f"{_PREFIX[sec]}{i + 1}" for i in range(n)]
            val = default
        else:
            val = got[key]
        if typ.startswith("scalar_"):
            out[key] = _check_type(src, sec, key, val, typ[7:])
            continue
        vals = val if isinstance(val, list) else [val] * n
        if len(vals) != n:
            raise src.err(f"key '{key}' has {len(vals)} entries, expected {n} (one per device)", sec, key)
        vals = [_check_type(src, sec, key, v, typ) for v in vals]
        if units == "si" and conv is not None:
            vals = [conv(bases, v) for v in vals]
        if typ == "float" and key in _POSITIVE and min(vals) <= 0:
            raise src.err(f"key '{key}' must be > 0", sec, key)
        if typ == "float" and key in _NONNEG and min(vals) < 0:
            raise src.err(f"key '{key}' must be >= 0", sec, key)
        out[key] = np.asarray(vals, {"float": float, "bool": bool, "int": np.int64}[typ]) if typ != "str" else vals
    if len(set(out["names"])) != n:
        raise src.err("names must be unique", sec, "names")
    out[idkey] = np.asarray([bus_of(int(b), sec, idkey) for b in out[idkey]], np.int64)
    return out


_POSITIVE = {"tau_f", "l_f", "c_f", "r_cf", "l_c", "h", "l_s", "l"}
_NONNEG = {
    "vi_wc",
    "m_p",
    "n_q",
    "m_d",
    "k_pv",
    "k_iv",
    "k_pc",
    "k_ic",
    "r_f",
    "r_c",
    "r_vi",
    "l_vi",
    "d",
    "r_s",
    "r",
    "x",
    "k_p",
    "k_i",
    "k_p_pll",
    "k_i_pll",
    "k_p_dc",
    "k_i_dc",
}


# ----------------------------------------------------------------------------------------------
# Tables: a CSV path (relative to the TOML file) or an inline array of tables, one per row.

_BOOL = {"true": True, "false": False, "1": True, "0": False, "yes": True, "no": False}


def table(src: Source, sec: str, key: str, value, required: list[str], optional: dict) -> dict:  # noqa: C901
    """Rows -> column lists. ``optional`` maps column -> default. Numbers are floats unless the
    default is an int/bool/str, in which case that type is parsed."""
    if isinstance(value, str):
        path = (src.path.parent / value).resolve()
        try:
            rows = [(f"{path}:{no}", r) for no, r in csv_rows(path)]
        except OSError as e:
            raise src.err(f"key '{key}': cannot read CSV {path}: {e.strerror}", sec, key) from None
    else:
        if not all(isinstance(r, dict) for r in value):
            raise src.err(f"key '{key}' must be a CSV path or an array of inline tables", sec, key)
        rows = [(f"{src.path}:{src.line(sec, key)}: [{sec}] {key} row {i}", r) for i, r in enumerate(value, 1)]
    cols = {c: [] for c in [*required, *optional]}
    for where, row in rows:
        for c in required + list(optional):
            v = row.get(c)
            if v is None or v == "":
                if c in required:
                    raise ScenarioError(f"{where}: missing column '{c}' (needs {', '.join(required)})")
                v = optional[c]
            proto = optional.get(c, 0.0)
            try:
                if isinstance(proto, bool):
                    v = v if isinstance(v, bool) else _BOOL[str(v).strip().lower()]
                elif isinstance(proto, int) or c in ("bus", "from", "to"):
                    v = int(v) if isinstance(v, int) and not isinstance(v, bool) else int(str(v).strip())
                elif isinstance(proto, str):
                    v = str(v).strip()
                else:
                    v = float(v)
            except (KeyError, ValueError, TypeError):
                raise ScenarioError(f"{where}: column '{c}' has bad value {v!r}") from None
            cols[c].append(v)
        unknown = set(row) - set(cols) - {None}
        if unknown:
            raise ScenarioError(f"{where}: unknown column(s) {', '.join(sorted(map(str, unknown)))}")
    cols["_where"] = [w for w, _ in rows]
    return cols


# ----------------------------------------------------------------------------------------------


def _system(src: Source, raw: dict, name: str, frame: str) -> tuple[System, dict[str, str]]:  # noqa: C901
    """The per-unit System and the element names (name -> element kind) for the events."""
    b = _scalars(src, raw, "bases")
    for key in b:
        if b[key] <= 0:
            raise src.err(f"key '{key}' must be > 0", "bases", key)
    bases = Bases(b["s_va"], b["v_v"], b["f_hz"])
    net, names = _network(src, raw, bases)
    ids = {int(v): i for i, v in enumerate(net.bus_ids)}

    def bus_of(bid, sec, key):
        if bid not in ids:
            raise src.err(f"key '{key}': bus {bid} is not in the network", sec, key)
        return ids[bid]

    loads = _loads(src, raw, bases, net)
    names.update({n: "load" for n in loads.names})
    dc = _dc(src, raw) if "dc" in raw else None
    dc_ids = {} if dc is None else {int(v): i for i, v in enumerate(dc.bus_ids)}

    def dc_of(bid, sec, key):
        if bid == -1 and sec == "gfl":
            return -1
        if bid not in dc_ids:
            raise src.err(f"key '{key}': DC bus {bid} is not in the DC network", sec, key)
        return dc_ids[bid]

    dev = {s: _device(src, raw, s, bases, dc_of if s == "buck" else bus_of) for s in _DEVICES}
    if dev["gfl"] is not None:
        dev["gfl"]["dc_bus"] = np.asarray([dc_of(int(v), "gfl", "dc_bus") for v in dev["gfl"]["dc_bus"]], np.int64)
    for key in ("gfr", "gfl", "sg", "grid"):
        if dev[key] is not None:
            bad = [n for n in dev[key]["names"] if n in names]
            if bad:
                raise src.err(f"name {bad[0]!r} is already used by another element", key, "names")
            names.update({n: key for n in dev[key]["names"]})
    if dev["buck"] is not None:
        names.update({n: "buck" for n in dev["buck"]["names"]})
    system = System(
        name=name,
        bases=bases,
        net=net,
        loads=loads,
        gfr=_mk(GFr, dev["gfr"]),
        gfl=_mk(GFl, dev["gfl"]),
        sg=_mk(SyncGen, dev["sg"]),
        grid=_mk(MainGrid, dev["grid"]),
        dc=dc,
        buck=_mk(Buck, dev["buck"]),
        frame=frame,
    )
    if frame == "device" and system.gfr is None and system.sg is None:
        raise src.err("frame = 'device' needs a GFr or an SG", "case", "frame")
    return system, names


def _mk(cls, d: dict | None):
    return None if d is None else cls(**d)


def _network(src: Source, raw: dict, bases: Bases) -> tuple[AcNetwork, dict]:
    """[network]: branches (r, x at f_b, total charging b; thesis Table C.2 and App. A.2), extra buses, shunts."""
    s = _scalars(src, raw, "network")
    u = s["units"]
    sfx = "ohm" if u == "ohm" else "pu"
    opt = {f"b_{'s' if u == 'ohm' else 'pu'}": 0.0, "dynamic": s["dynamic"], "closed": True}
    br = table(src, "network", "branches", s["branches"] or [], ["from", "to", f"r_{sfx}", f"x_{sfx}"], opt)
    extra = table(src, "network", "buses", s["buses"] or [], ["bus"], {}) if s["buses"] else {"bus": []}
    sh = table(src, "network", "shunts", s["shunts"] or [], ["bus"], {"g_pu": 0.0, "b_pu": 0.0, "c_pu": 0.0})
    bus_ids = np.asarray(sorted(set(br["from"]) | set(br["to"]) | set(extra["bus"]) | set(sh["bus"])), np.int64)
    if bus_ids.size == 0:
        raise src.err("the network has no buses (give 'branches' or 'buses')", "network")
    idx = {int(v): i for i, v in enumerate(bus_ids)}
    r = np.asarray(br[f"r_{sfx}"], float)
    x = np.asarray(br[f"x_{sfx}"], float)
    bb = np.asarray(br["b_s" if u == "ohm" else "b_pu"], float)
    if u == "ohm":
        r, x, bb = r / bases.z_ohm, x / bases.z_ohm, bb * bases.z_ohm
    names: dict[str, str] = {}
    for k, w in enumerate(br["_where"]):
        if r[k] < 0 or x[k] < 0 or bb[k] < 0:
            raise ScenarioError(f"{w}: negative impedance or charging")
        if r[k] == 0 and x[k] == 0:
            raise ScenarioError(f"{w}: zero series impedance (r = x = 0)")
        if br["from"][k] == br["to"][k]:
            raise ScenarioError(f"{w}: branch from bus {br['from'][k]} to itself")
        name = f"{br['from'][k]}-{br['to'][k]}"
        if name in names:
            raise ScenarioError(f"{w}: duplicate branch {name}")
        names[name] = "line"
    closed = np.asarray(br["closed"], bool)
    for k in _open_lines(src, s["open"], list(names)):
        closed[k] = False
    nb = bus_ids.size
    g, bsh, c = np.zeros(nb), np.zeros(nb), np.full(nb, s["tiny_shunt_c"])
    for k, bus in enumerate(sh["bus"]):
        g[idx[bus]] += sh["g_pu"][k]
        bsh[idx[bus]] += sh["b_pu"][k]
        c[idx[bus]] += sh["c_pu"][k]
    if s["tiny_shunt_c"] < 0:
        raise src.err("key 'tiny_shunt_c' must be >= 0", "network", "tiny_shunt_c")
    net = AcNetwork(
        bus_ids=bus_ids,
        br_from=np.asarray([idx[v] for v in br["from"]], np.int64),
        br_to=np.asarray([idx[v] for v in br["to"]], np.int64),
        br_r=r,
        br_x=x,
        br_b=bb,
        br_closed=closed,
        br_dynamic=np.asarray(br["dynamic"], bool),
        bus_g=g,
        bus_b=bsh,
        bus_c_extra=c,
        br_names=list(names),
    )
    return net, names


def _open_lines(src: Source, value: list | None, lines: list[str]) -> list[int]:
    """[network] open: lines ("from-to", as named by the branches table) whose switch is open at
    t = 0, e.g. the controllable switches of a black-start plan (Table 6.3), all open after the
    blackout. Returns their branch indices."""
    out: list[int] = []
    for name in value or []:
        if not isinstance(name, str):
            raise src.err(f"key 'open' must list line names such as \"10-11\", got {name!r}", "network", "open")
        if name not in lines:
            a, _, b = name.partition("-")
            hint = f" (the line is named {b}-{a})" if f"{b}-{a}" in lines else ""
            raise src.err(f"key 'open': {name!r} is not a line of the network{hint}", "network", "open")
        k = lines.index(name)
        if k in out:
            raise src.err(f"key 'open': line {name!r} is listed twice", "network", "open")
        out.append(k)
    return out


_DEFAULT_LOADS = {k: d for k, (_, d) in _SCALARS["loads"].items()}


def _loads(src: Source, raw: dict, bases: Bases, net: AcNetwork) -> Loads:
    """[loads]: constant-impedance series/parallel R-L sized at v_sizing (thesis eq. (A.7), App. C)."""
    s = _scalars(src, raw, "loads") if "loads" in raw else {**_DEFAULT_LOADS, "table": []}
    pk, qk = ("p_kw", "q_kvar") if s["units"] == "kw" else ("p_pu", "q_pu")
    t = table(
        src,
        "loads",
        "table",
        s["table"],
        ["bus", pk, qk],
        {"connection": s["connection"], "dynamic": s["dynamic"], "closed": True, "constant_power": s["constant_power"]},
    )
    scale = 1e3 / bases.s_va if s["units"] == "kw" else 1.0
    seen = set()
    for w, bus, conn in zip(t["_where"], t["bus"], t["connection"]):
        if bus not in {int(v) for v in net.bus_ids}:
            raise ScenarioError(f"{w}: bus {bus} is not in the network")
        if bus in seen:
            raise ScenarioError(f"{w}: second load at bus {bus} (one load per bus, named L<bus>)")
        if conn not in ("series", "parallel"):
            raise ScenarioError(f"{w}: connection {conn!r} is not series or parallel")
        seen.add(bus)
    for w, p, q in zip(t["_where"], t[pk], t[qk]):
        if not (math.isfinite(p) and math.isfinite(q)):
            raise ScenarioError(f"{w}: load {pk} = {p!r}, {qk} = {q!r}: both must be finite numbers")
    n = len(t["bus"])
    return Loads(
        bus=np.asarray([net.bus_index(b) for b in t["bus"]], np.int64),
        p=np.asarray(t[pk], float) * scale,
        q=np.asarray(t[qk], float) * scale,
        v_sizing=np.full(n, 1.0 if s["sizing"] == "nominal" else math.nan),
        parallel=np.asarray([c == "parallel" for c in t["connection"]], bool),
        dynamic=np.asarray(t["dynamic"], bool),
        closed=np.asarray(t["closed"], bool),
        constant_power=np.asarray(t["constant_power"], bool),
        names=[f"L{b}" for b in t["bus"]],
    )


def _dc(src: Source, raw: dict) -> DcNetwork:
    """[dc]: DC buses, lines and loads, all in pu on the DC bases (thesis Table A.2, App. B.2)."""
    s = _scalars(src, raw, "dc")
    bt = table(src, "dc", "buses", s["buses"], ["bus"], {"c": 0.0, "g": 0.0})
    lt = table(src, "dc", "lines", s["lines"] or [], ["from", "to", "r"], {"l": 0.0})
    ld = table(src, "dc", "loads", s["loads"] or [], ["bus", "p"], {"kind": "p"})
    ids = {b: i for i, b in enumerate(bt["bus"])}
    for tab, cols in ((lt, ("from", "to")), (ld, ("bus",))):
        for k, w in enumerate(tab["_where"]):
            for c in cols:
                if tab[c][k] not in ids:
                    raise ScenarioError(f"{w}: DC bus {tab[c][k]} is not in [dc] buses")
    for k, w in enumerate(lt["_where"]):
        if lt["r"][k] <= 0 or lt["l"][k] < 0:
            raise ScenarioError(f"{w}: DC line needs r > 0 and l >= 0")
    for k, w in enumerate(ld["_where"]):
        if ld["kind"][k] not in ("r", "p", "i"):
            raise ScenarioError(f"{w}: DC load kind {ld['kind'][k]!r} is not r, p or i")
    return DcNetwork(
        bus_ids=np.asarray(bt["bus"], np.int64),
        bus_c=np.asarray(bt["c"], float),
        bus_g=np.asarray(bt["g"], float),
        line_from=np.asarray([ids[v] for v in lt["from"]], np.int64),
        line_to=np.asarray([ids[v] for v in lt["to"]], np.int64),
        line_r=np.asarray(lt["r"], float),
        line_l=np.asarray(lt["l"], float),
        load_bus=np.asarray([ids[v] for v in ld["bus"]], np.int64),
        load_p=np.asarray(ld["p"], float),
        load_kind=list(ld["kind"]),
    )


_PROFILE_KEYS = {"every_s": ("float", True), "points": ("list", True)}  # key -> (type, required)


def _event_error(src: Source, index: int, msg: str, key: str | None = None) -> ScenarioError:
    return src.err(msg, "events", key, index)


def _events(src: Source, raw: dict, names: dict) -> list[Event]:
    """[[events]]: t [s], kind, target and the kind's parameters, sorted by time (stable). A kind's
    parameters and its rules are those of its value in plant/events.py."""
    evs = raw.get("events", [])
    if not isinstance(evs, list):
        raise src.err("events must be an array of tables [[events]]", "events")
    out = []
    for i, e in enumerate(evs):
        line = src.line("events", None, i)
        err = functools.partial(_event_error, src, i)
        for key in ("t", "kind", "target"):
            if key not in e:
                raise err(f"missing required key '{key}'")
        t = e["t"]
        if not isinstance(t, (int, float)) or isinstance(t, bool) or t < 0:
            raise err(f"key 't' must be a time >= 0 in s, got {t!r}", "t")
        kind, target = e["kind"], e["target"]
        if kind not in EVENT_KINDS:
            raise err(f"unknown event kind {kind!r} (known: {', '.join(EVENT_KINDS)})", "kind")
        if kind == "load_profile":
            if target != "all" and names.get(target) != "load":
                what = f"is a {names[target]}" if target in names else "is not an element of the scenario"
                raise err(f"target {target!r} {what}; a load_profile event needs a load or all", "target")
            params = _event_params(err, kind, e, _PROFILE_KEYS)
            loads = [n for n, k in names.items() if k == "load"] if target == "all" else [target]
            out += _load_profile(err, float(t), loads, params, line)
            continue
        params = _event_params(err, kind, e, parameters(ACTIONS[kind]))
        try:
            action = ACTIONS[kind](target, **params)
        except EventError as exc:
            raise err(str(exc), exc.key) from None
        if why := target_error(action, names.get(target)):
            raise err(why, "target")
        out.append(Event(float(t), action, line))
    return sorted(out, key=lambda ev: ev.t)


def _event_params(err, kind: str, e: dict, spec: dict[str, tuple[str, bool]]) -> dict:
    """The keys of event table ``e`` but t, kind and target, each of the type ``spec`` gives."""
    params = {}
    for key, val in e.items():
        if key in ("t", "kind", "target"):
            continue
        if key not in spec:
            raise err(f"unknown key '{key}' for a {kind} event (known: {', '.join(spec) or 'none'})", key)
        typ = spec[key][0]
        if not isinstance(val, _TYPES[typ]) or (typ == "float" and isinstance(val, bool)):
            raise err(f"key '{key}' must be {typ}, got {val!r}", key)
        params[key] = float(val) if typ == "float" else val
    missing = [k for k, (_, req) in spec.items() if req and k not in params]
    if missing:
        raise err(f"missing required key '{missing[0]}' for a {kind} event")
    return params


def _load_profile(err, t0: float, loads: list[str], params: dict, line: int) -> list[Event]:
    """A load profile as the load_scale steps it stands for: ``points`` = [[t, factor], ...] (t [s]
    from the event's time t0, factors of the scenario's loads, interpolated linearly), sampled every
    ``every_s`` from t0 + every_s to the last point (a staircase: the loads of Section 5.3.2 are
    "changed linearly every 20 s"). Each step is checked as the load_scale event it is."""
    pts = params["points"]
    if not (
        len(pts) >= 2
        and all(
            isinstance(q, list)
            and len(q) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in q)
            for q in pts
        )
    ):
        raise err("key 'points' must be a list of at least two [t, factor] pairs", "points")
    ts, fs = np.array([q[0] for q in pts], float), np.array([q[1] for q in pts], float)
    if ts[0] != 0 or np.any(np.diff(ts) <= 0):
        raise err("key 'points': times must start at 0 and increase", "points")
    every = params["every_s"]
    if not every > 0:
        raise err("key 'every_s' must be > 0", "every_s")
    out = []
    for ts_k in every * np.arange(1, int(ts[-1] / every + 0.5) + 1):
        factor = float(np.interp(ts_k, ts, fs))
        try:  # times rounded to 1 ns: 30 x 0.1 is 3.0000000000000004, which a run of 3 s would miss
            out += [Event(round(t0 + float(ts_k), 9), LoadScale(name, factor), line) for name in loads]
        except EventError as exc:
            raise err(f"key 'points': every factor {exc.why} (the step at {float(ts_k):g} s)", "points") from None
    return out
