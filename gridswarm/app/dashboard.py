"""The Rerun dashboard of a run: its blueprint and the logging of each message that is not a plain
scalar series, one message at a time.

Everything here logs at the recording's current time (the caller sets ``sim_time``), so the replay
(gridswarm/app/replay.py, a whole MCAP) and a live logger (messages as they arrive) share it:

* ``Dashboard(nodes, scenario, pu)``: the DG colours, ``units`` (engineering units on the run's
  bases, or pu), ``start`` (the static styles of the series, logged once), ``link_table`` (the
  communication graph for one link table: a ``LinkTable``, the scenario's links at the start, or
  a ``LinkStats``), ``profile`` (one ``Profile``), ``marker`` (an event on the converters' curves)
  and ``blueprint``;
* ``feeder_layout``: a deterministic 2-D layout of a feeder, the converters drawn at their buses.

The messages carry pu (bridge/messages.py); the converters' panels show Hz, kV, kW and kvar on the
run's bases unless ``pu`` (``Units``). Every time-series view shows the whole run: past 60 s of
data Rerun's default is the 60 s around the time cursor, which hides the start of a run.

The entities and panels are listed in docs/wire.md ("Replay").
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from gridswarm.agents import blackstart as B
from gridswarm.bridge import messages as M
from gridswarm.errors import GridswarmError
from gridswarm.plant.units import Bases

# Scalar series of one message: entity (under dg/<dg>/ or plant/) -> (field, factor); Meas and
# SetPoint in pu, shown in the dashboard's units (Units).
MEAS = {
    "frequency": ("freq", 1.0),
    "voltage": ("v", 1.0),
    "P": ("p_f", 1.0),
    "Q": ("q_f", 1.0),
    "applied/omega_star": ("w_star", 1.0),
    "applied/E_star": ("e_star", 1.0),
}
SETPOINT = {"omega_star": ("omega_star", 1.0), "E_star": ("e_star", 1.0)}
CLOCK = {
    "rtf": ("rtf", 1.0),
    "deadline_misses": ("deadline_misses", 1.0),
    "refused_setpoints": ("rejected", 1.0),
    "late_max_ms": ("late_max_s", 1e3),
}
# The quantity of each converter series: f frequency, v voltage, p active and q reactive power.
QUANTITY = {
    "frequency": "f",
    "voltage": "v",
    "P": "p",
    "Q": "q",
    "applied/omega_star": "f",
    "applied/E_star": "v",
    "omega_star": "f",
    "E_star": "v",
}
# [pu] the least y span of a converter panel (0.5 mHz, 1.26 V, 0.3 kW, 0.3 kvar in the 69-bus case):
# round-off (1e-12) stays a flat line, while the default case's 2 mHz frequency dip after its load
# step, its smallest real swing, is wider and fills the panel.
MIN_SPAN_PU = {"f": 1e-5, "v": 1e-4, "p": 1e-4, "q": 1e-4}
SHOWN_DIGITS = 100  # the live view rounds to MIN_SPAN_PU / SHOWN_DIGITS: 1 % of the least panel height
# The converters' panels: (entity, title without its unit).
PANELS = (
    ("frequency", "Frequency"),
    ("voltage", "Voltage |v|"),
    ("P", "Active power P"),
    ("Q", "Reactive power Q"),
    ("omega_star", "Set point ω*"),
    ("E_star", "Set point E*"),
)
MARKER = (0, 0, 0)  # the event markers on the curves
# tab10: the DG colours, the same in every panel, so one legend serves them all
PALETTE = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
]
AS_STARTED, CHANGED, CUT = (60, 90, 150), (240, 150, 30), (220, 40, 40)  # a link's colour on the graph
_FEEDER, _TEXT = (175, 175, 175), (90, 90, 90)
# Shared by the replay and the live view:
LEVELS = {  # an Event's level as a Rerun TextLog level
    "trace": "TRACE",
    "debug": "DEBUG",
    "info": "INFO",
    "warn": "WARN",
    "warning": "WARN",
    "error": "ERROR",
    "critical": "CRITICAL",
}
ENERGISED_PU = 0.5  # a bus is energised above this |V| (the DGs' v_powered_pu, Section 6.3)
PHASE_COLOURS = {
    B.Phase.UNPOWERED: (90, 90, 90),
    B.Phase.IDLE: (60, 120, 220),
    B.Phase.SELECTED: (240, 150, 30),
    B.Phase.SYNCING: (240, 150, 30),
    B.Phase.CONNECTED: (40, 170, 70),
    B.Phase.BLACK_START: (40, 170, 70),
}
V_LIMITS = (0.95, 1.05)  # [pu] the feeder's voltage band, drawn on the profile
_V_SHOWN = (0.9, 1.1)  # [pu] the profile's fixed axis; a value outside sits on its edge
_ROW = 1.0  # [layout units] between two rows of the feeder layout; a branch is 1 long
_LANE = 0.15  # [layout units] offset of each direction of a link from the line between its nodes
_NODE = 0.22  # [layout units] a node's radius; its name is drawn just below it
# A label's box as Rerun draws it (centred below its point), in layout units at the 69-bus case's
# scale in the default window (20 to 25 px a unit): the link labels are moved off the nodes with it.
_CHAR, _PAD, _LINE_H = 0.35, 0.6, 0.9
_PLACES = (0.5, 0.4, 0.6, 0.3, 0.7, 0.2, 0.8)  # where along its line a link label may go, best first
_CELL = (170.0, 45.0)  # [graph view units, about px] a node's cell in the used graph: "DG2 3 syncing" fits


def natural(name: str) -> tuple:
    """Sort key that puts DG2 before DG10."""
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name))


# -- units -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Units:
    """How the converters' series are shown: on ``bases`` in Hz, kV (line-to-line RMS), kW and
    kvar, or in pu (``pu``, or a run without bases: its scenario did not load). Every other series
    is shown as it is logged."""

    bases: Bases | None = None
    pu: bool = False

    @classmethod
    def of(cls, scenario, pu: bool = False) -> Units:
        system = getattr(scenario, "system", None)
        return cls(system.bases if system is not None else None, pu)

    @property
    def si(self) -> bool:
        return self.bases is not None and not self.pu

    def unit(self, entity: str) -> str:
        return {"f": "Hz", "v": "kV", "p": "kW", "q": "kvar"}[QUANTITY[entity]] if self.si else "pu"

    def scale(self, entity: str) -> float:
        """Shown value per pu of a converter series (1 for any other series)."""
        if not self.si or entity not in QUANTITY:
            return 1.0
        b = self.bases
        assert b is not None
        return {"f": b.f_hz, "v": b.v_v / 1e3, "p": b.s_va / 1e3, "q": b.s_va / 1e3}[QUANTITY[entity]]

    def rounded(self, entity: str, value: float) -> float:
        """``value`` [pu] as shown, rounded to 1 % of the panel's least span (the live view: it
        cannot know a panel's range, and round-off rounded away stays flat)."""
        if entity not in QUANTITY:
            return value
        step = MIN_SPAN_PU[QUANTITY[entity]] / SHOWN_DIGITS
        return round(value / step) * step * self.scale(entity)

    def y_range(self, entity: str, values) -> tuple[float, float]:
        """The y axis of a panel of ``values`` [pu] as shown: their range and 5 % either side, at
        least ``MIN_SPAN_PU`` wide."""
        lo, hi = float(np.min(values)), float(np.max(values))
        half = 0.55 * max(hi - lo, MIN_SPAN_PU[QUANTITY[entity]])
        mid, k = 0.5 * (lo + hi), self.scale(entity)
        return ((mid - half) * k, (mid + half) * k)

    def text(self) -> str:
        """The bases, as the dashboard states them."""
        if self.bases is None:
            return "pu (no scenario, no bases)"
        b = self.bases
        bases = f"S_b = {_prefixed(b.s_va, 'VA')}, V_b = {_prefixed(b.v_v, 'V')}, f_b = {b.f_hz:g} Hz"
        return f"pu of {bases}" if self.pu else bases


def _prefixed(value: float, unit: str) -> str:
    """3e6, "VA" -> "3 MVA"."""
    for prefix, k in (("M", 1e6), ("k", 1e3)):
        if abs(value) >= k:
            return f"{value / k:g} {prefix}{unit}"
    return f"{value:g} {unit}"


# -- the feeder's layout -----------------------------------------------------------------------------
def feeder_layout(bus_ids: Sequence[int], br_from: Sequence[int], br_to: Sequence[int]) -> dict[int, tuple]:
    """Position (x, y) of every bus of a feeder given as branches between bus indices: a spanning
    tree from the lowest-numbered bus of each connected part, x = branches from that root, y = row
    (down, ``_ROW`` apart). At each bus the child with the longest way down continues the row; every other child
    opens a new row, so no two buses share a position and the main feeder is the top row. The
    result depends only on the bus numbers and branches."""
    n = len(bus_ids)
    adj: list[list[int]] = [[] for _ in range(n)]
    for a, b in zip(br_from, br_to):
        adj[a].append(b)
        adj[b].append(a)
    order = sorted(range(n), key=lambda i: bus_ids[i])
    pos: dict[int, tuple] = {}
    seen = [False] * n
    row = 0
    for root in order:
        if seen[root]:
            continue
        children, depth = _spanning_tree(root, adj, seen, bus_ids)
        height = _heights(root, children)
        stack = [(root, row)]
        while stack:
            i, r = stack.pop()
            pos[int(bus_ids[i])] = (float(depth[i]), _ROW * r)
            kids = sorted(children[i], key=lambda c: (-height[c], bus_ids[c]))
            rows = [r] + [0] * (len(kids) - 1)
            for k in range(1, len(kids)):
                row += 1
                rows[k] = row
            stack += reversed(list(zip(kids, rows)))  # depth first, the row's continuation first
        row += 2  # a blank row between the parts
    return pos


def _spanning_tree(root: int, adj: list[list[int]], seen: list[bool], bus_ids) -> tuple[dict, dict]:
    """Breadth-first tree from ``root``: children of each bus index, and its depth."""
    children: dict[int, list[int]] = {root: []}
    depth = {root: 0}
    seen[root] = True
    queue = [root]
    for i in queue:
        for j in sorted(adj[i], key=lambda j: bus_ids[j]):
            if not seen[j]:
                seen[j] = True
                children[i].append(j)
                children[j] = []
                depth[j] = depth[i] + 1
                queue.append(j)
    return children, depth


def _heights(root: int, children: dict) -> dict[int, int]:
    """Branches from each bus down to its deepest descendant."""
    order, height = [root], {}
    for i in order:
        order += children[i]
    for i in reversed(order):
        height[i] = 1 + max((height[c] for c in children[i]), default=-1)
    return height


def node_positions(nodes: Iterable[str], scenario=None) -> dict[str, tuple]:
    """Where each graph node is drawn: a converter at its bus of the feeder layout (several on one
    bus a little apart), any other node (the DSO, the PCC unit) in a row above the feeder; without
    a network (or with a converter it does not place), every node on a circle."""
    nodes = sorted(set(nodes), key=natural)
    buses = _converter_buses(scenario)
    net = scenario.system.net if buses else None
    if net is None or not any(n in buses for n in nodes):
        r = max(1.0, len(nodes) / math.pi)  # about two units between neighbours
        step = 2 * math.pi / max(1, len(nodes))
        return {n: (r * math.sin(k * step), -r * math.cos(k * step)) for k, n in enumerate(nodes)}
    layout = feeder_layout(net.bus_ids, net.br_from, net.br_to)
    pos, at_bus, others = {}, {}, []
    for n in nodes:
        if n in buses:
            x, y = layout[buses[n]]
            k = at_bus.setdefault(buses[n], 0)
            at_bus[buses[n]] += 1
            pos[n] = (x, y + 0.5 * k)
        else:
            others.append(n)
    for k, n in enumerate(others):  # clear of the top row's names
        pos[n] = (3.0 * k, -1.5 * _ROW)
    return pos


def _converter_buses(scenario) -> dict[str, int]:
    """Bus number of each grid-forming converter of the scenario, none without a network."""
    system = getattr(scenario, "system", None)
    if system is None or system.gfr is None:
        return {}
    return {name: int(system.net.bus_ids[b]) for name, b in zip(system.gfr.names, system.gfr.bus)}


def scenario_links(scenario) -> list[M.LinkState] | None:
    """The links as the bridge starts them (None if the scenario has no swarm)."""
    from gridswarm.bridge.links import LinkEmulator
    from gridswarm.bridge.routes import Routes

    try:
        routes = Routes(scenario)
    except GridswarmError:
        return None
    return LinkEmulator(routes.links, routes.edges(), 0).state()


# -- the communication graph -------------------------------------------------------------------------
def link_label(s: M.LinkState | None) -> str:
    """The state of one direction of a link, as short as it goes: "cut", "10 ms", "50 ms, 20 % loss"."""
    if s is None:
        return ""
    if s.cut:
        return "cut"
    text = f"{s.delay_s * 1e3:g} ms" + (f" ± {s.jitter_s * 1e3:g}" if s.jitter_s else "")
    return text + (f", {s.loss * 100:g} % loss" if s.loss else "")


def _params(s: M.LinkState) -> tuple:
    return (s.delay_s, s.jitter_s, s.loss, s.cut)


class CommGraph:
    """The communication graph at ``comm/``: the feeder's lines (static), the converters at their
    buses in their DG colours (``nodes``, a node's radius in layout units so that its name,
    ``names``, just below it, clears it at any zoom), and each directed link as an arrow in its own
    lane, coloured by its state (grey-blue as at the start, orange changed, red cut) and labelled
    with its delay and loss (once per pair while both directions agree) where the label covers no
    node and no name."""

    def __init__(self, rr, scenario, colours: dict[str, tuple]):
        self.rr, self.scenario, self.colours = rr, scenario, colours
        self.start: dict[tuple[str, str], tuple] | None = None
        self.pos: dict[str, tuple] = {}

    def feeder(self, rec) -> None:
        """The feeder's lines and buses, static (nothing without a network)."""
        rr = self.rr
        net = self.scenario.system.net if _converter_buses(self.scenario) else None
        if net is None:
            return
        layout = feeder_layout(net.bus_ids, net.br_from, net.br_to)
        lines = [
            _branch(layout[int(net.bus_ids[a])], layout[int(net.bus_ids[b])]) for a, b in zip(net.br_from, net.br_to)
        ]
        rec.log(
            "comm/feeder/lines",
            rr.LineStrips2D(lines, colors=[_FEEDER], radii=rr.components.Radius.ui_points(1.0)),
            static=True,
        )
        rec.log(
            "comm/feeder/buses",
            rr.Points2D(list(layout.values()), colors=[_FEEDER], radii=rr.components.Radius.ui_points(1.5)),
            static=True,
        )

    def log(self, rec, links: Sequence[M.LinkState | tuple[str, str]]) -> None:
        """The graph for one table of links: LinkStates, or bare (src, dst) pairs of unknown state.
        The first table with states is the "as started" reference of the colours."""
        rr = self.rr
        state = {(s.src, s.dst): s for s in links if isinstance(s, M.LinkState)}
        pairs = sorted({(s.src, s.dst) if isinstance(s, M.LinkState) else tuple(s) for s in links})
        if self.start is None and state:
            self.start = {k: _params(s) for k, s in state.items()}
        nodes = set(self.colours) | {n for p in pairs for n in p}
        if not nodes <= set(self.pos):
            self.pos = node_positions(nodes, self.scenario)
        names = sorted(nodes, key=natural)
        at = [self.pos[n] for n in names]
        rec.log(
            "comm/nodes",
            rr.Points2D(
                at, labels=names, show_labels=False, colors=[self.colours.get(n, _FEEDER) for n in names], radii=_NODE
            ),
        )
        rec.log(
            "comm/names",
            rr.Points2D(
                [(x, y + _NODE) for x, y in at], labels=names, colors=[_TEXT], radii=rr.components.Radius.ui_points(0.1)
            ),
        )
        origins, vectors, colours = [], [], []
        for src, dst in pairs:
            a, b = self._lane(src, dst)
            origins.append(a)
            vectors.append((b[0] - a[0], b[1] - a[1]))
            colours.append(self._colour(state.get((src, dst))))
        rec.log(
            "comm/links",
            rr.Arrows2D(origins=origins, vectors=vectors, colors=colours, radii=rr.components.Radius.ui_points(1.5)),
        )
        at, labels = self._labels(pairs, state)
        rec.log(
            "comm/labels", rr.Points2D(at, labels=labels, colors=[_TEXT], radii=rr.components.Radius.ui_points(0.1))
        )

    def _lane(self, src: str, dst: str) -> tuple[tuple, tuple]:
        """Start and end of the arrow src -> dst: on the right of the line between the nodes, the
        ends kept clear of the nodes."""
        (x0, y0), (x1, y1) = self.pos[src], self.pos[dst]
        dx, dy = x1 - x0, y1 - y0
        length = math.hypot(dx, dy) or 1.0
        ox, oy = -dy / length * _LANE, dx / length * _LANE
        gap = min(0.3, 0.25 * length) / length
        return (x0 + dx * gap + ox, y0 + dy * gap + oy), (x1 - dx * gap + ox, y1 - dy * gap + oy)

    def _colour(self, s: M.LinkState | None) -> tuple:
        if s is None:
            return AS_STARTED
        if s.cut:
            return CUT
        return AS_STARTED if (self.start or {}).get((s.src, s.dst)) == _params(s) else CHANGED

    def _labels(self, pairs: list, state: dict) -> tuple[list, list]:
        """One label on the line of each pair whose directions agree, else one beside each lane;
        as near the middle as it goes without covering a node or its name."""
        at, labels = [], []
        for src, dst in pairs:
            back = state.get((dst, src))
            if (dst, src) in pairs and src > dst and _same(state.get((src, dst)), back):
                continue  # labelled with its reverse
            text = link_label(state.get((src, dst)))
            if not text:
                continue
            (x0, y0), (x1, y1) = self.pos[src], self.pos[dst]
            shift = (0.0, 0.0)
            if (dst, src) in pairs and not _same(state.get((src, dst)), back):
                (ax, ay), (bx, by) = self._lane(src, dst)
                shift = ((ax + bx) - (x0 + x1), (ay + by) - (y0 + y1))  # twice the lane's offset
                text = f"{src}→{dst}: {text}"
            at.append(self._place((x0 + shift[0], y0 + shift[1]), (x1 + shift[0], y1 + shift[1]), text))
            labels.append(text)
        return at, labels

    def _place(self, a: tuple, b: tuple, text: str) -> tuple:
        """Where the label of the line a-b goes: on the line, else beside it (a short line between
        two nodes has no room), as near its middle as it goes without covering a node or a name;
        the middle if nowhere is clear."""
        (x0, y0), (x1, y1) = a, b
        length = math.hypot(x1 - x0, y1 - y0) or 1.0
        box = _box((0.0, 0.0), text)
        # the normal (one label width or height away, whichever it faces), each side, y first down
        nx, ny = -(y1 - y0) / length, (x1 - x0) / length
        aside = abs(nx) * (box[2] - box[0]) / 2 + abs(ny) * (box[3] - box[1]) + _NODE
        on = [(x0 + f * (x1 - x0), y0 + f * (y1 - y0)) for f in _PLACES]
        beside = [(x + k * nx * aside, y + k * ny * aside) for k in (1, -1, 2, -2) for x, y in on]
        return next((p for p in on + beside if not self._covers(p, text)), on[0])

    def _covers(self, p: tuple, text: str) -> bool:
        """Whether a label ``text`` at ``p`` covers a node or a node's name (each box below its point)."""
        box = _box(p, text)
        return any(
            _overlap(box, (x - _NODE, y - _NODE, x + _NODE, y + _NODE)) or _overlap(box, _box((x, y + _NODE), n))
            for n, (x, y) in self.pos.items()
        )


def _branch(a: tuple, b: tuple) -> list[tuple]:
    """A feeder branch as a one-line diagram draws it: down from the upper end's row, then along."""
    (x0, y0), (x1, y1) = sorted([a, b], key=lambda p: p[1])
    return [(x0, y0), (x0, y1), (x1, y1)] if y0 != y1 else [a, b]


def _box(p: tuple, text: str) -> tuple:
    """(x0, y0, x1, y1) of a label drawn centred below ``p`` (y down)."""
    half = 0.5 * (_CHAR * len(text) + _PAD)
    return (p[0] - half, p[1], p[0] + half, p[1] + _LINE_H)


def _overlap(a: tuple, b: tuple) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _same(a: M.LinkState | None, b: M.LinkState | None) -> bool:
    return a is not None and b is not None and _params(a) == _params(b)


# -- the feeder's voltage profile --------------------------------------------------------------------
class FeederProfile:
    """|V| over bus number at ``feeder/profile``, in a 2-D view with the axis fixed to 0.9-1.1 pu and
    the 0.95 and 1.05 pu limits drawn: y = (1 - |V|) scaled so that the axis is about 0.4 times as
    high as the feeder is long (a 2-D view keeps the aspect ratio)."""

    def __init__(self, rr):
        self.rr = rr
        self.scale: float | None = None

    def y(self, v) -> np.ndarray:
        return (1.0 - np.clip(np.asarray(v, np.float64), *_V_SHOWN)) * self.scale

    def log(self, rec, msg: M.Profile) -> None:
        rr = self.rr
        order = np.argsort(msg.bus)
        bus, v = np.asarray(msg.bus, np.float64)[order], np.asarray(msg.v, np.float64)[order]
        if self.scale is None:
            self._axes(rec, bus)
        points = np.column_stack([bus, self.y(v)])
        rec.log(
            "feeder/profile/v",
            rr.LineStrips2D([points], colors=[(31, 119, 180)], radii=rr.components.Radius.ui_points(1.5)),
            rr.Points2D(points, colors=[(31, 119, 180)], radii=rr.components.Radius.ui_points(2.5)),
        )

    def _axes(self, rec, bus: np.ndarray) -> None:
        """The frame, static: the limit lines, the 1 pu line, the voltage ticks, the bus ticks."""
        rr = self.rr
        b0, b1 = float(bus.min()), float(bus.max())
        self.scale = 0.4 * max(b1 - b0, 1.0) / (_V_SHOWN[1] - _V_SHOWN[0])
        levels = [V_LIMITS[0], 1.0, V_LIMITS[1]]
        rec.log(
            "feeder/profile/limits",
            rr.LineStrips2D(
                [[(b0, y), (b1, y)] for y in self.y(levels)],
                colors=[(220, 40, 40), (150, 150, 150), (220, 40, 40)],
                radii=rr.components.Radius.ui_points(1.0),
            ),
            static=True,
        )
        ticks = list(self.y(np.arange(_V_SHOWN[0], _V_SHOWN[1] + 1e-9, 0.05)))
        step = max(1, round((b1 - b0) / 6 / 5) * 5)
        buses = [b for b in range(int(b0), int(b1) + 1) if b == b0 or b % step == 0]
        below = float(self.y(_V_SHOWN[0])) + 0.05 * (b1 - b0 or 1)
        rec.log(
            "feeder/profile/ticks",
            rr.Points2D(
                [(b0 - 0.08 * (b1 - b0 or 1), y) for y in ticks] + [(b, below) for b in buses],
                labels=[f"{v:.2f} pu" for v in np.arange(_V_SHOWN[0], _V_SHOWN[1] + 1e-9, 0.05)]
                + [f"bus {b}" if b == b0 else str(b) for b in buses],
                colors=[_TEXT],
                radii=rr.components.Radius.ui_points(0.1),
            ),
            static=True,
        )


# -- the blueprint -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Layers:
    """The upper layers whose panels the dashboard lays out."""

    dispatch: bool = False
    sync: bool = False
    blackstart: bool = False

    @classmethod
    def of(cls, scenario) -> Layers:
        if scenario is None:
            return cls()
        return cls(scenario.dispatch is not None, scenario.sync is not None, scenario.blackstart is not None)

    def __or__(self, other: Layers) -> Layers:
        return Layers(self.dispatch or other.dispatch, self.sync or other.sync, self.blackstart or other.blackstart)


def _series(name: str, origin: str = "/", contents=None, y_range: tuple[float, float] | None = None):
    """A time-series view of the whole run (its x axis from the recording's first time to its last,
    both ends open) without the legend that would cover the curves (the DG colours have one legend,
    the communication graph and the "DG colours" strip); ``y_range`` fixes its y axis (else Rerun
    fits it to the data)."""
    import rerun.blueprint as rrb

    whole = rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    return rrb.TimeSeriesView(
        name=name,
        origin=origin,
        contents=contents if contents is not None else "$origin/**",
        plot_legend=rrb.PlotLegend(visible=False),
        axis_x=rrb.TimeAxis(view_range=whole),
        axis_y=rrb.ScalarAxis(range=y_range) if y_range is not None else None,
    )


def _text_log(name: str, origin: str = "/", contents=None):
    """A text log of levels and sentences: the entity path is left out (each line names its source)."""
    import rerun.blueprint as rrb

    return rrb.TextLogView(
        name=name,
        origin=origin,
        contents=contents if contents is not None else "$origin/**",
        columns=rrb.TextLogColumns(text_log_columns=["LogLevel", "Body"]),
    )


class Dashboard:
    """The dashboard of one run: ``dgs`` are the converters (their colours follow this order),
    ``scenario`` (or None) places them on the feeder, gives the links as started and the bases of
    the units (``pu``: show the converters in pu)."""

    def __init__(self, dgs: Sequence[str], scenario=None, pu: bool = False):
        import rerun as rr

        self.rr, self.scenario = rr, scenario
        self.dgs = list(dgs)
        self.units = Units.of(scenario, pu)
        self.colours = {dg: PALETTE[k % len(PALETTE)] for k, dg in enumerate(self.dgs)}
        self.graph = CommGraph(rr, scenario, self.colours)
        self.feeder_profile = FeederProfile(rr)

    def colour(self, name: str) -> tuple | None:
        return self.colours.get(name)

    def start(self, rec) -> None:
        """What is logged once: the static series styles, the feeder, the DG colour strip."""
        rr = self.rr
        for dg in self.dgs:
            for entity in (*MEAS, *SETPOINT):
                self.style(rec, f"dg/{dg}/{entity}", dg, self.colours[dg])
        for entity in CLOCK:
            self.style(rec, f"plant/{entity}", entity.replace("_", " "), (31, 119, 180))
        if self.dgs:
            for entity, _ in PANELS:
                rec.log(
                    f"markers/{entity}",
                    rr.SeriesPoints(
                        names=[f"event, {dg}" for dg in self.dgs], colors=[MARKER], markers="cross", marker_sizes=5.0
                    ),
                    static=True,
                )
        self.graph.feeder(rec)
        rec.log(
            "legend/dgs",
            rr.Points2D(
                [(2.0 * k, 0.0) for k in range(len(self.dgs))],
                labels=self.dgs,
                colors=[self.colours[dg] for dg in self.dgs],
                radii=rr.components.Radius.ui_points(6.0),
            ),
            static=True,
        )

    def style(self, rec, entity: str, name: str, colour: tuple | None = None, step: bool = False) -> None:
        """The static name, colour and interpolation of one scalar series."""
        rec.log(
            entity,
            self.rr.SeriesLines(
                names=name, colors=colour, interpolation_mode="StepAfter" if step else None, widths=1.5
            ),
            static=True,
        )

    def link_table(self, rec, links: Sequence[M.LinkState | tuple[str, str]]) -> None:
        self.graph.log(rec, links)

    def profile(self, rec, msg: M.Profile) -> None:
        self.feeder_profile.log(rec, msg)

    def used_graph(self, rec, state: dict[str, tuple[B.Phase, str | None]]) -> None:
        """The black start's used graph at ``blackstart/graph`` (DG -> (phase, the DG it follows)):
        each node at a fixed place of a grid in DG order, its label in its phase's colour, an arrow
        from the DG followed. Fixed places keep the nodes still while the graph grows, and cells
        wider than a label keep the labels apart (a force layout lets them cover each other)."""
        rr = self.rr
        nodes = sorted(state, key=natural)
        columns = max(1, round(math.sqrt(len(nodes) / 3)))
        rec.log(
            "blackstart/graph",
            rr.GraphNodes(
                nodes,
                positions=[(_CELL[0] * (k % columns), _CELL[1] * (k // columns)) for k in range(len(nodes))],
                labels=[phase_label(dg, state[dg][0]) for dg in nodes],
                colors=[PHASE_COLOURS[state[dg][0]] for dg in nodes],
            ),
            rr.GraphEdges([(state[dg][1], dg) for dg in nodes if state[dg][1]], graph_type="directed"),
        )

    def marker(self, rec, shown: dict[str, Sequence[float]]) -> None:
        """An event at the current time on the converters' curves: per panel entity, each DG's value
        as shown (NaN: none yet, no marker)."""
        for entity, values in shown.items():
            rec.log(f"markers/{entity}", self.rr.Scalars(np.asarray(values, np.float64)))

    def blueprint(self, layers: Layers = Layers(), y_ranges: dict[str, tuple[float, float]] | None = None):
        """The layout; ``y_ranges`` fixes the y axes of the converters' panels (entity -> range as
        shown; the replay's, from the whole run)."""
        import rerun.blueprint as rrb

        columns = _layer_views(layers) + _black_start_views(layers)
        y_ranges = y_ranges or {}
        converters = [
            _series(
                f"{title} [{self.units.unit(entity)}]",
                contents=[f"dg/{dg}/{entity}" for dg in self.dgs] + [f"markers/{entity}"],
                y_range=y_ranges.get(entity),
            )
            for entity, title in PANELS
        ]
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial2DView(
                        name=f"DG colours; {self.units.text()}",
                        origin="legend",
                        visual_bounds=rrb.VisualBounds2D(
                            x_range=(-1.0, 2.0 * len(self.dgs) - 1.0), y_range=(-0.6, 0.9)
                        ),
                    ),
                    rrb.Grid(*converters, grid_columns=2),
                    row_shares=[1, 12],
                    name="Converters",
                ),
                rrb.Vertical(
                    rrb.Spatial2DView(name="Communication graph on the feeder (link: delay, loss)", origin="comm"),
                    rrb.Spatial2DView(name="Feeder voltage profile |V| [pu] over bus number", origin="feeder/profile"),
                    rrb.Horizontal(
                        _series("Delivered/link", "links/delivered"),
                        _series("Dropped/link", "links/dropped"),
                        _series("Sent/agent", "messages/sent_per_agent"),
                    ),
                    rrb.Grid(
                        _series("Real-time factor", "plant/rtf"),
                        _series("Deadline misses", "plant/deadline_misses"),
                        _series("Refused set points", "plant/refused_setpoints"),
                        _series("Worst lateness [ms]", "plant/late_max_ms"),
                        grid_columns=2,
                    ),
                    _text_log("Events", "events"),
                    row_shares=[5, 3, 2, 3, 2],
                    name="Network and plant",
                ),
                *columns,
                column_shares=[3, 3] + [2] * len(columns),
            ),
            rrb.TimePanel(timeline="sim_time", state="collapsed"),
            rrb.BlueprintPanel(state="collapsed"),  # the panels get the room; both open from the top bar
            rrb.SelectionPanel(state="collapsed"),
        )


def _layer_views(layers: Layers) -> list:
    """A column for the upper layers of the run (dispatch, re-synchronisation), or none."""
    import rerun.blueprint as rrb

    views = []
    if layers.dispatch:
        views += [
            _series("Dispatch: λ_v per agent [$/MWh]", "dispatch/lambda_v"),
            _series("Dispatch: P* per DG [MW]", "dispatch/p_star"),
            _series("Cost [$/h]: blue run, orange optimal", "dispatch/cost"),
        ]
    if layers.sync:
        views += [
            _series("Re-synchronisation: θ_diff [deg]", "sync/theta_diff_deg"),
            _series("Grid breaker closed", "sync/breaker_closed"),
            _series("Leader mode S0-S5", "sync/leader_state"),
        ]
    return [rrb.Vertical(*views, name="Upper layers")] if views else []


def phase_label(dg: str, phase: B.Phase) -> str:
    """A node of the used graph: "DG2 3 syncing" (the phase's code is its value in the phase panel)."""
    return f"{dg} {int(phase)} {phase.name.lower().replace('_', ' ')}"


def _black_start_views(layers: Layers) -> list:
    """A column for the black start (Figs. 6.4-6.6), or none: one panel a row, so that each title
    fits (about 40 characters in a quarter of a 1600 px window)."""
    import rerun.blueprint as rrb

    if not layers.blackstart:
        return []
    return [
        rrb.Vertical(
            rrb.GraphView(name="Used communication graph (phase)", origin="blackstart/graph"),
            _series("Phase per DG (the codes of the graph)", "blackstart/phase"),
            rrb.Spatial2DView(name="Messages 1, 2, 3, 8 over t [s]", origin="blackstart/sequence"),
            _series("Plan switches closed", "blackstart/switches"),
            _series("Energised buses (|V| > 0.5 pu)", "blackstart/energised_buses"),
            _series("P served [kW]", "blackstart/p_served_kw"),
            _text_log("Protocol", contents=["blackstart/notes", "blackstart/messages"]),
            row_shares=[3, 2, 3, 2, 2, 2, 3],
            name="Black start",
        )
    ]
