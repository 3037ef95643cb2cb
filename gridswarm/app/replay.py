"""Turn a run's MCAP (bridge/recorder.py) into a Rerun recording with a ready-made layout.

``gridswarm replay RUN.mcap [--rrd OUT.rrd] [--spawn | --web [--web-port P]]``

The recording (application id "gridswarm", recording id = the run) has two timelines: ``sim_time``
(duration: the MCAP ``publish_time``, i.e. the message's ``t``; ``t_delivered`` for a Delivery;
interpolated from the Clock messages for liveliness changes) and ``wall`` (timestamp: ``log_time``).
Entities:

* ``dg/<dg>/frequency``, ``voltage``, ``P``, ``Q`` (Meas), ``dg/<dg>/omega_star``, ``E_star`` (the
  agent's SetPoint), ``dg/<dg>/applied/omega_star``, ``applied/E_star`` (set points in force, Meas);
* ``links/<src>-><dst>/delivered`` (cumulative Delivery count), ``links/<src>-><dst>/dropped``
  (LinkStats); ``messages/sent_per_agent/<dg>`` (cumulative AgentOut carrying a message);
* ``plant/rtf``, ``plant/deadline_misses``, ``plant/rejected`` (Clock);
* ``feeder/voltage`` (Profile, bar chart over bus numbers);
* ``comm/graph`` (GraphNodes + directed GraphEdges of the links not cut; a node touching a cut link
  is red and its label counts the cut links), from LinkStats, or from the Delivery topics if the
  run has no LinkStats;
* ``events`` (Event, TextLog) and ``events/alive`` (liveliness puts and deletes).

A black start (the run has BlackStartStatus messages or Clock.switches; Chapter 6, Figs. 6.4-6.6)
adds, in a column "Black start" of the blueprint:

* ``blackstart/switches/<switch>`` (each plan switch, 0 open / 1 closed, from Clock.switches);
* ``blackstart/energised_buses`` (buses with |V| > 0.5 pu, Profile) and ``blackstart/p_served_kw``
  (the P_f of the converters whose PCC is closed, Meas, times S_base of the run's scenario; left
  out if the scenario does not load);
* ``blackstart/phase/<dg>`` (0 UNPOWERED, 1 IDLE, 2 SELECTED, 3 SYNCING, 4 CONNECTED, 5
  BLACK_START) and ``blackstart/graph`` (the used graph, following -> dg, a node coloured by its
  phase: grey unpowered, blue idle, orange selected or synchronising, green connected), at every
  change of BlackStartStatus;
* ``blackstart/notes`` (TextLog of the notes of BlackStartStatus and DsoStatus);
* ``blackstart/sequence/...`` (static, the message sequence chart of Fig. 6.5: ``messages``, one
  arrow per Delivery of a type 1, 2, 3 or 8 message from (t_sent, src) to (t_delivered, dst),
  labelled and coloured by type; ``lifelines`` and ``dgs``, one row per DG, DG1 at the top;
  ``time``, tick labels [s]) and ``blackstart/messages`` (TextLog of the same deliveries).

The .rrd is always written (default: next to the MCAP) and carries the blueprint. ``--spawn``
opens it in the native viewer, which needs a display (DISPLAY or WAYLAND_DISPLAY on Linux).
``--web`` serves it to a browser on 127.0.0.1 only: ``rr.serve_web_viewer`` binds 0.0.0.0, so the
viewer binary of rerun_cli is run as a child in its own process group (``--bind 127.0.0.1``) and
that group is stopped on Ctrl-C. The Rerun CLI keeps analytics settings in the XDG directories
(the tests point them at a temporary folder).

A truncated MCAP (recorder killed) replays up to its last complete chunk.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import socket
import struct
import subprocess
import sys
from collections import defaultdict
from itertools import chain, groupby
from pathlib import Path

import msgspec
import numpy as np

from gridswarm.agents import blackstart as B
from gridswarm.agents.dispatch import centralised
from gridswarm.bridge import messages as M
from gridswarm.errors import GridswarmError, InputError
from gridswarm.scenario import load_scenario

logger = logging.getLogger("gridswarm.replay")
APP_ID = "gridswarm"
MCAP_MAGIC = b"\x89MCAP0\r\n"
_MEAS = {
    "frequency": "freq",
    "voltage": "v",
    "P": "p_f",
    "Q": "q_f",
    "applied/omega_star": "w_star",
    "applied/E_star": "e_star",
}
_CMD = {"omega_star": "omega_star", "E_star": "e_star"}
_CLOCK = ("rtf", "deadline_misses", "rejected")
_LEVELS = {
    "trace": "TRACE",
    "debug": "DEBUG",
    "info": "INFO",
    "warn": "WARN",
    "warning": "WARN",
    "error": "ERROR",
    "critical": "CRITICAL",
}
_LIVE, _CUT = (80, 140, 220), (220, 50, 50)
_ENERGISED_PU = 0.5  # a bus is energised above this |V| (the DGs' v_powered_pu, Section 6.3)
_PHASE_COLOURS = {
    B.Phase.UNPOWERED: (90, 90, 90),
    B.Phase.IDLE: (60, 120, 220),
    B.Phase.SELECTED: (240, 150, 30),
    B.Phase.SYNCING: (240, 150, 30),
    B.Phase.CONNECTED: (40, 170, 70),
    B.Phase.BLACK_START: (40, 170, 70),
}
# The types of the sequence chart (Fig. 6.5), each with its colour.
_CHART = {
    B.FollowMe: (70, 130, 230),
    B.IFollow: (40, 170, 70),
    B.LeaderFollowMe: (160, 80, 210),
    B.StartupOrder: (220, 60, 50),
}


class _Run:
    """Everything replay needs from one pass over the MCAP, keyed by kind."""

    def __init__(self):
        self.run: str | None = None
        self.rows: dict[tuple, list] = defaultdict(list)  # (kind, name...) -> [(pub, log, *values)]
        self.stats: list[tuple[int, int, list[M.LinkState]]] = []
        self.bad = 0
        self.scenario = ""  # the scenario file the run was launched with (the MCAP's metadata)

    def add(self, topic: str, data: bytes, pub: int, log: int) -> None:
        parts = topic.split("/")
        if parts[-1] == "alive":
            parts = ["alive"]
        elif len(parts) >= 3 and parts[0] == "gs":
            self.run, parts = self.run or parts[1], parts[2:]
        else:
            return
        try:
            match parts:
                case ["plant", "meas", dg]:
                    m = M.decode(M.Meas, data)
                    # pcc_closed after the _MEAS columns: a black start's P served counts closed PCCs only
                    self.rows["meas", dg].append((pub, log, *(getattr(m, f) for f in _MEAS.values()), m.pcc_closed))
                case ["plant", "cmd", dg]:
                    m = M.decode(M.SetPoint, data)
                    self.rows["cmd", dg].append((pub, log, m.omega_star, m.e_star))
                case ["plant", "clock"]:
                    m = M.decode(M.Clock, data)
                    self.rows["clock",].append((pub, log, *(getattr(m, f) for f in _CLOCK)))
                    if m.pcc is not None:
                        self.rows["pcc",].append((pub, log, math.degrees(m.pcc.theta_diff), float(m.pcc.closed)))
                    if m.switches is not None:
                        self.rows["switches",].append((pub, log, m.switches))
                case ["agent", dg, "dispatch"]:
                    m = M.decode(M.DispatchStatus, data)
                    self.rows["dispatch", dg].append((pub, log, m.lam_v, m.p_mw))
                case ["agent", dg, "blackstart"]:
                    m = M.decode(M.BlackStartStatus, data)
                    self.rows["blackstart",].append((pub, log, m, B.Phase[m.phase]))  # KeyError: not a phase
                case ["dso", "status"]:
                    self.rows["dso",].append((pub, log, M.decode(M.DsoStatus, data)))
                case ["agent", dg, "sync"]:
                    m = M.decode(M.SyncStatus, data)
                    self.rows["sync",].append((pub, log, float(m.state)))
                case ["plant", "profile"]:
                    m = M.decode(M.Profile, data)
                    self.rows["profile",].append((pub, log, m.bus, m.v))
                case ["agent", dg, "out"]:
                    self.rows["sent", dg].append((pub, log, len(M.decode(M.AgentOut, data).msgs)))
                case ["link", src, dst]:
                    m = M.decode(M.Delivery, data)
                    self.rows["delivered", src, dst].append((round(m.t_delivered * 1e9), log))
                    if type(m.msg) in _CHART:
                        self.rows["chart",].append((round(m.t_delivered * 1e9), log, m))
                case ["bridge", "stats"]:
                    self.stats.append((pub, log, M.decode(M.LinkStats, data).links))
                case ["events", role, ident]:  # the key names the source: only it may write there
                    m = M.decode(M.Event, data)
                    self.rows["events",].append(
                        (pub, log, f"{role}/{ident}: {m.text}", _LEVELS.get(m.level.lower(), "INFO"))
                    )
                case ["alive"]:
                    a = msgspec.json.decode(data)
                    gone = str(a.get("kind", "")).lower() == "delete"
                    who = str(a.get("key", "")).split("/alive/", 1)[-1]
                    self.rows["alive",].append(
                        (None, log, f"{who} {'gone' if gone else 'up'}", "WARN" if gone else "INFO")
                    )
        except (M.BadMessage, msgspec.DecodeError, AttributeError, KeyError):
            self.bad += 1

    def add_metadata(self, metadata: dict) -> None:
        self.run = metadata.get("run") or self.run
        self.scenario = metadata.get("scenario") or self.scenario

    def sim_time_of(self, log: list) -> np.ndarray:
        """Sim time [ns] at wall times ``log`` [ns], interpolated between Clock messages (for
        liveliness changes, which the recorder stamps with wall time only)."""
        clock = sorted((r[1], r[0]) for r in self.rows["clock",])
        if not clock:
            return np.full(len(log), self.t0()[0], np.int64)
        wall, sim = np.array(clock, np.int64).T
        return np.interp(np.asarray(log, np.int64), wall, sim).round().astype(np.int64)

    def black_start(self) -> bool:
        return bool(self.rows.get(("blackstart",)) or self.rows.get(("switches",)))

    def names(self, kind: str) -> list[tuple]:
        return sorted(k[1:] for k in self.rows if k[0] == kind)

    def t0(self) -> tuple[int, int]:
        """(sim time, wall time) of the earliest message."""
        return min(((r[0], r[1]) for r in chain(*self.rows.values(), self.stats) if r[0] is not None), default=(0, 0))


def _read(mcap_path: Path) -> _Run:
    """Read every message; if the indexed read fails (truncated file), re-read linearly up to the
    first broken record."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import StreamReader
    from zstandard import ZstdError

    run = _Run()
    try:
        with open(mcap_path, "rb") as f:
            reader = make_reader(f)
            for _, channel, msg in reader.iter_messages(log_time_order=False):
                run.add(channel.topic, msg.data, msg.publish_time, msg.log_time)
            for md in reader.iter_metadata():
                run.add_metadata(md.metadata)
        return run
    except (McapError, ZstdError, ValueError, OSError, struct.error):  # no summary or a damaged file: read linearly
        run = _Run()
    topics: dict[int, str] = {}
    with open(mcap_path, "rb") as f:
        try:
            for rec in StreamReader(f, validate_crcs=False).records:
                if isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Message) and rec.channel_id in topics:
                    run.add(topics[rec.channel_id], rec.data, rec.publish_time, rec.log_time)
                elif isinstance(rec, Metadata):
                    run.add_metadata(rec.metadata)
        except (
            McapError,
            ZstdError,
            ValueError,
            OSError,
            struct.error,
        ):  # the incomplete record where the file was cut
            pass
    return run


def _link(src: str, dst: str) -> str:
    return f"{src}->{dst}"


def _columns(rows: list, collapse: bool = False):
    """(sim_time, wall, values...) columns of ``rows`` sorted by sim time; with ``collapse`` keep
    only the last row of each sim time (for counters)."""
    rows = sorted(rows, key=lambda r: r[0])
    cols = list(zip(*rows))
    pub, log = np.asarray(cols[0], np.int64), np.asarray(cols[1], np.int64)
    keep = np.r_[pub[1:] != pub[:-1], True] if collapse else slice(None)
    return pub[keep], log[keep], [np.asarray(c)[keep] for c in cols[2:]]


class _Writer:
    def __init__(self, rec):
        import rerun as rr

        self.rr, self.rec = rr, rec

    def indexes(self, pub, log):
        return [
            self.rr.TimeColumn("sim_time", duration=pub.astype("timedelta64[ns]")),
            self.rr.TimeColumn("wall", timestamp=log.astype("datetime64[ns]")),
        ]

    def scalars(self, entity: str, pub, log, values, name: str, step: bool = False) -> None:
        rr = self.rr
        self.rec.log(entity, rr.SeriesLines(names=name, interpolation_mode="StepAfter" if step else None), static=True)
        self.rec.send_columns(
            entity, indexes=self.indexes(pub, log), columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64))
        )

    def text(self, entity: str, rows: list) -> None:
        pub, log, (text, level) = _columns(rows)
        self.rec.send_columns(
            entity,
            indexes=self.indexes(pub, log),
            columns=self.rr.TextLog.columns(text=text.tolist(), level=level.tolist()),
        )

    def at(self, pub: int, log: int) -> None:
        self.rec.set_time("sim_time", duration=np.timedelta64(pub, "ns"))
        self.rec.set_time("wall", timestamp=np.datetime64(log, "ns"))


def _scenario(run: _Run, what: str):
    """The run's scenario, or None (with a warning that ``what`` is left out) if it does not load."""
    if not run.scenario:
        return None
    try:
        return load_scenario(run.scenario)
    except GridswarmError as exc:
        logger.warning("no %s: the run's scenario %s does not load (%s)", what, run.scenario, exc)
        return None


def _log_layers(w: _Writer, run: _Run) -> None:
    """The tertiary layer (lambda_v and P* per agent, the cost of the operating point against the
    centralised re-dispatch of the same total, Figs. 5.8, 5.10) and the re-synchronisation
    (theta_diff, the leader's mode, the grid breaker, Fig. 4.8), when the run has them."""
    for (dg,) in run.names("dispatch"):
        pub, log, (lam, p) = _columns(run.rows["dispatch", dg])
        w.scalars(f"dispatch/lambda_v/{dg}", pub, log, lam, dg, step=True)
        w.scalars(f"dispatch/p_star/{dg}", pub, log, p, dg, step=True)
    sc = _scenario(run, "cost curves") if run.names("dispatch") else None
    if sc is not None and sc.dispatch is not None:
        d, base_mw = sc.dispatch, sc.needs_system().bases.s_va / 1e6
        series = [_columns(run.rows["meas", n]) for n in d.names if run.rows.get(("meas", n))]
        if len(series) == len(d.names):
            pub, log = series[0][0], series[0][1]
            every = max(1, len(pub) // 4000)  # a few thousand points are plenty for a curve
            pub, log = pub[::every], log[::every]
            p = np.array([s[2][2][::every] for s in series]) * base_mw  # P_f [MW], agents x samples
            cost, best = [], []
            for k, t in enumerate(pub / 1e9):
                c = d.costs_at(float(t))
                cost.append(c.total_cost(p[:, k]))
                best.append(centralised(c, float(p[:, k].sum())).cost_per_h)
            w.scalars("dispatch/cost/operating_point", pub, log, cost, "cost [$/h]")
            w.scalars("dispatch/cost/optimal", pub, log, best, "optimal cost [$/h]")
    if run.rows.get(("pcc",)):
        pub, log, (theta, closed) = _columns(run.rows["pcc",])
        w.scalars("sync/theta_diff_deg", pub, log, theta, "θ_diff [deg]")
        w.scalars("sync/breaker_closed", pub, log, closed, "grid breaker closed", step=True)
    if run.rows.get(("sync",)):
        pub, log, (state,) = _columns(run.rows["sync",])
        w.scalars("sync/leader_state", pub, log, state, "leader mode S0-S5", step=True)


def _log_black_start(w: _Writer, run: _Run) -> None:
    """The black start (Figs. 6.4-6.6): the plan's switches, the energised buses and the P served,
    each DG's phase and the used graph as it grows, the protocol's notes, the sequence chart."""
    rr = w.rr
    if rows := run.rows.get(("switches",)):
        pub, log, (states,) = _columns(rows)
        for name in dict.fromkeys(n for s in states for n in s):  # the plan's order
            w.scalars(f"blackstart/switches/{name}", pub, log, [float(s.get(name, 0)) for s in states], name, step=True)
    if rows := run.rows.get(("profile",)):
        pub, log, (n,) = _columns([(p, lg, np.count_nonzero(np.asarray(v) > _ENERGISED_PU)) for p, lg, _, v in rows])
        w.scalars("blackstart/energised_buses", pub, log, n, "energised buses", step=True)
    meas = [_columns(run.rows["meas", dg]) for (dg,) in run.names("meas")]
    if meas and (sc := _scenario(run, "P served")) is not None:
        pub, log = np.concatenate([m[0] for m in meas]), np.concatenate([m[1] for m in meas])
        p = np.concatenate([m[2][2] * m[2][len(_MEAS)] for m in meas])  # P_f where the PCC is closed
        t, first, at = np.unique(pub, return_index=True, return_inverse=True)
        served = np.bincount(at, p, len(t)) * sc.needs_system().bases.s_va / 1e3
        w.scalars("blackstart/p_served_kw", t, log[first], served, "P served [kW]")
    statuses = sorted(run.rows.get(("blackstart",), []), key=lambda r: r[0])
    for dg in sorted({s.src for _, _, s, _ in statuses}):
        pub, log, (phase,) = _columns([(p, lg, int(ph)) for p, lg, s, ph in statuses if s.src == dg])
        w.scalars(f"blackstart/phase/{dg}", pub, log, phase, dg, step=True)
    state: dict[str, tuple] = {}
    shown = None
    for pub, group in groupby(statuses, key=lambda r: r[0]):  # one graph per instant, after all its statuses
        group = list(group)
        state.update({s.src: (phase, s.following) for _, _, s, phase in group})
        if state == shown:
            continue
        shown = dict(state)
        nodes = sorted(state)
        w.at(pub, group[-1][1])
        w.rec.log(
            "blackstart/graph",
            rr.GraphNodes(
                nodes,
                labels=[f"{dg} {state[dg][0].name}" for dg in nodes],
                colors=[_PHASE_COLOURS[state[dg][0]] for dg in nodes],
            ),
            rr.GraphEdges([(state[dg][1], dg) for dg in nodes if state[dg][1]], graph_type="directed"),
        )
    notes = [(p, lg, f"{s.src}: {note}", "INFO") for p, lg, s, _ in statuses for note in s.notes]
    notes += [
        (p, lg, f"dso ({s.state}): {note}", "WARN" if s.state == "BLOCKED" else "INFO")
        for p, lg, s in run.rows.get(("dso",), [])
        for note in s.notes
    ]
    if notes:
        w.text("blackstart/notes", notes)
    if chart := run.rows.get(("chart",)):
        _log_sequence(w, chart)


def _ticks(t0: float, t1: float) -> np.ndarray:
    """Round times in [t0, t1], at most about six: steps of 1, 2 or 5 times a power of ten [s]."""
    step = 10.0 ** math.floor(math.log10((t1 - t0) / 6 or 1.0))
    step *= next(m for m in (1, 2, 5, 10) if t1 - t0 <= 6 * m * step)
    return np.arange(math.ceil(t0 / step), math.floor(t1 / step) + 1) * step


def _log_sequence(w: _Writer, chart: list) -> None:
    """The message sequence chart (Fig. 6.5), static so that it is whole at any time: x = time [s],
    y = the DG's row (DG k is k rows down). A Spatial2DView keeps the aspect ratio, so a row is sized
    to make the chart about twice as wide as high whatever the run's length (zoom in on a burst;
    the TextLog has the exact times)."""
    rr = w.rr
    chart = sorted(chart, key=lambda r: r[0])
    ds = [d for _, _, d in chart]
    names = {d.msg.src: d.src for d in ds} | {d.msg.dst: d.dst for d in ds}  # agent ID -> name
    ids = sorted(names)
    t0, t1 = min(d.t_sent for d in ds), max(d.t_delivered for d in ds)
    row = (t1 - t0) / (2 * ids[-1]) or 1.0
    w.rec.log(
        "blackstart/sequence/messages",
        rr.Arrows2D(
            origins=[(d.t_sent, d.msg.src * row) for d in ds],
            vectors=[(d.t_delivered - d.t_sent, (d.msg.dst - d.msg.src) * row) for d in ds],
            labels=[d.msg.LABEL for d in ds],
            colors=[_CHART[type(d.msg)] for d in ds],
        ),
        static=True,
    )
    w.rec.log(
        "blackstart/sequence/lifelines",
        rr.LineStrips2D(
            [[(t0, k * row), (t1, k * row)] for k in ids],
            colors=[(150, 150, 150)],
            radii=rr.components.Radius.ui_points(0.5),
        ),
        static=True,
    )
    w.rec.log(
        "blackstart/sequence/dgs",
        rr.Points2D([(t0 - row, k * row) for k in ids], labels=[names[k] for k in ids]),
        static=True,
    )
    ticks = _ticks(t0, t1)
    w.rec.log(
        "blackstart/sequence/time",
        rr.Points2D([(t, (ids[-1] + 1) * row) for t in ticks], labels=[f"{round(t, 9):g} s" for t in ticks]),
        static=True,
    )
    w.text(
        "blackstart/messages",
        [
            (p, lg, f"{d.t_delivered:8.2f} s  {d.msg.LABEL:>2} {type(d.msg).__name__}  {d.src} -> {d.dst}", "INFO")
            for p, lg, d in chart
        ],
    )


def _log_all(w: _Writer, run: _Run) -> None:
    rr = w.rr
    _log_layers(w, run)
    if run.black_start():
        _log_black_start(w, run)
    for (dg,) in run.names("meas"):
        pub, log, vals = _columns(run.rows["meas", dg])
        for entity, v in zip(_MEAS, vals):
            w.scalars(f"dg/{dg}/{entity}", pub, log, v, dg)
    for (dg,) in run.names("cmd"):
        pub, log, vals = _columns(run.rows["cmd", dg])
        for entity, v in zip(_CMD, vals):
            w.scalars(f"dg/{dg}/{entity}", pub, log, v, dg)
    for (dg,) in run.names("sent"):
        rows = sorted(run.rows["sent", dg], key=lambda r: r[0])
        counts = np.cumsum([sent for _, _, sent in rows])
        pub, log, (count,) = _columns([(p, w, n) for (p, w, _), n in zip(rows, counts)], collapse=True)
        w.scalars(f"messages/sent_per_agent/{dg}", pub, log, count, dg, step=True)
    for src, dst in run.names("delivered"):
        rows = sorted(run.rows["delivered", src, dst], key=lambda r: r[0])
        pub, log, (count,) = _columns([(*r, n) for n, r in enumerate(rows, 1)], collapse=True)
        w.scalars(f"links/{_link(src, dst)}/delivered", pub, log, count, _link(src, dst), step=True)
    dropped = defaultdict(list)
    for pub, log, links in run.stats:
        for ls in links:
            dropped[ls.src, ls.dst].append((pub, log, ls.dropped))
    for (src, dst), rows in sorted(dropped.items()):
        pub, log, (n,) = _columns(rows, collapse=True)
        w.scalars(f"links/{_link(src, dst)}/dropped", pub, log, n, f"{_link(src, dst)} dropped", step=True)
    if run.rows["clock",]:
        pub, log, vals = _columns(run.rows["clock",])
        for name, v in zip(_CLOCK, vals):
            w.scalars(f"plant/{name}", pub, log, v, name)
    for pub, log, bus, v in sorted(run.rows["profile",], key=lambda r: r[0]):
        w.at(pub, log)
        w.rec.log("feeder/voltage", rr.BarChart(np.asarray(v, np.float64), abscissa=np.asarray(bus, np.float64)))
    _log_graph(w, run)
    if run.rows["events",]:
        w.text("events", run.rows["events",])
    if alive := run.rows["alive",]:
        sim = run.sim_time_of([r[1] for r in alive])
        w.text("events/alive", [(int(t), *r[1:]) for t, r in zip(sim, alive)])


def _log_graph(w: _Writer, run: _Run) -> None:
    """The communication graph: one state at the run's start (the first LinkStats' cut flags, all
    live without LinkStats), then one at each LinkStats that changes the set of cut links."""
    rr = w.rr
    links = set(run.names("delivered")) | {(ls.src, ls.dst) for _, _, lss in run.stats for ls in lss}
    nodes = sorted({n for link in links for n in link} | {dg for (dg,) in run.names("meas")})
    if not nodes:
        return
    states = [(p, w, {(ls.src, ls.dst) for ls in lss if ls.cut}) for p, w, lss in sorted(run.stats, key=lambda s: s[0])]
    states.insert(0, (*run.t0(), states[0][2] if states else set()))
    shown = None
    for pub, log, cut in states:
        if cut == shown:
            continue
        shown = cut
        n_cut = {n: sum(n in link for link in cut) for n in nodes}
        w.at(pub, log)
        w.rec.log(
            "comm/graph",
            rr.GraphNodes(
                nodes,
                labels=[f"{n} ({n_cut[n]} cut)" if n_cut[n] else n for n in nodes],
                colors=[_CUT if n_cut[n] else _LIVE for n in nodes],
            ),
            rr.GraphEdges(sorted(links - cut), graph_type="directed"),
        )


def _layer_views(run: _Run) -> list:
    """A column for the upper layers the run has (dispatch, re-synchronisation), or none."""
    import rerun.blueprint as rrb

    views = []
    if run.names("dispatch"):
        views += [
            rrb.TimeSeriesView(name="Dispatch: λ_v per agent [$/MWh]", origin="dispatch/lambda_v"),
            rrb.TimeSeriesView(name="Dispatch: P* per DG [MW]", origin="dispatch/p_star"),
            rrb.TimeSeriesView(name="Cost against the optimal cost [$/h]", origin="dispatch/cost"),
        ]
    if run.rows.get(("pcc",)) or run.rows.get(("sync",)):
        views += [
            rrb.TimeSeriesView(name="Re-synchronisation: θ_diff [deg]", origin="sync/theta_diff_deg"),
            rrb.TimeSeriesView(
                name="Leader mode and grid breaker", origin="/", contents=["sync/leader_state", "sync/breaker_closed"]
            ),
        ]
    return [rrb.Vertical(*views, name="Upper layers")] if views else []


def _black_start_views(run: _Run) -> list:
    """A column for the black start (Figs. 6.4-6.6), or none."""
    import rerun.blueprint as rrb

    if not run.black_start():
        return []
    return [
        rrb.Vertical(
            rrb.Horizontal(
                rrb.GraphView(name="Used communication graph (phase)", origin="blackstart/graph"),
                rrb.TimeSeriesView(
                    name="Phase: 0 unpowered, 1 idle, 2 selected, 3 syncing, 4 connected, 5 black start",
                    origin="blackstart/phase",
                ),
            ),
            rrb.Spatial2DView(name="Message sequence: types 1, 2, 3, 8 (x: t [s])", origin="blackstart/sequence"),
            rrb.TimeSeriesView(name="Plan switches closed", origin="blackstart/switches"),
            rrb.Horizontal(
                rrb.TimeSeriesView(name="Energised buses (|V| > 0.5 pu)", origin="blackstart/energised_buses"),
                rrb.TimeSeriesView(name="P served [kW]", origin="blackstart/p_served_kw"),
            ),
            rrb.TextLogView(name="Protocol", origin="/", contents=["blackstart/notes", "blackstart/messages"]),
            row_shares=[3, 3, 2, 2, 3],
            name="Black start",
        )
    ]


def _blueprint(run: _Run):
    import rerun.blueprint as rrb

    dgs = sorted({dg for (dg,) in run.names("meas")} | {dg for (dg,) in run.names("cmd")})
    columns = _layer_views(run) + _black_start_views(run)

    def per_dg(name: str, quantity: str):
        return rrb.TimeSeriesView(name=name, origin="/", contents=[f"dg/{dg}/{quantity}" for dg in dgs])

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Grid(
                per_dg("Frequency ω [pu]", "frequency"),
                per_dg("Voltage |v| [pu]", "voltage"),
                per_dg("Active power P [pu]", "P"),
                per_dg("Reactive power Q [pu]", "Q"),
                per_dg("Set point ω* [pu]", "omega_star"),
                per_dg("Set point E* [pu]", "E_star"),
                grid_columns=2,
                name="Converters",
            ),
            rrb.Vertical(
                rrb.Horizontal(
                    rrb.GraphView(name="Communication graph", origin="comm"),
                    rrb.BarChartView(name="Feeder voltage profile [pu]", origin="feeder/voltage"),
                ),
                rrb.TimeSeriesView(name="Messages per link (delivered, dropped)", origin="links"),
                rrb.TimeSeriesView(name="Messages sent per agent", origin="messages/sent_per_agent"),
                rrb.Horizontal(
                    rrb.TextLogView(name="Events", origin="events"),
                    rrb.TimeSeriesView(name="Plant clock", origin="plant"),
                ),
                name="Network and plant",
            ),
            *columns,
            column_shares=[3, 2] + [2] * len(columns),
        ),
        rrb.TimePanel(timeline="sim_time"),
    )


def _viewer_binary() -> str:
    import rerun_cli

    return str(Path(rerun_cli.__file__).parent / "rerun")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_web(rrd_path: str | Path, web_port: int = 0) -> tuple[subprocess.Popen, str]:
    """Start the web viewer for ``rrd_path`` on 127.0.0.1 (HTTP ``web_port``, 0 = a free one, and a
    free gRPC port) as a child in its own process group; return it and the URL to open. Stop it
    with ``os.killpg(proc.pid, signal.SIGTERM)``."""
    web_port, grpc_port = web_port or _free_port(), _free_port()
    proc = subprocess.Popen(
        [
            _viewer_binary(),
            "--serve-web",
            "--bind",
            "127.0.0.1",
            "--port",
            str(grpc_port),
            "--web-viewer-port",
            str(web_port),
            str(rrd_path),
        ],
        start_new_session=True,
        env={**os.environ, "RUST_LOG": "warn"},
    )
    return proc, f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"


def _stop(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=5)
    except ProcessLookupError:
        pass
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def replay(
    mcap_path: str | Path, rrd_path: str | Path | None = None, spawn: bool = False, web: bool = False, web_port: int = 0
) -> Path:
    """Write the Rerun recording of ``mcap_path`` to ``rrd_path`` (default: the MCAP's path with
    suffix .rrd) and return its path. ``spawn``: open it in the native viewer (needs a display;
    returns at once, the viewer keeps running). ``web``: serve it on 127.0.0.1 and block until
    Ctrl-C, then stop the viewer."""
    import rerun as rr

    mcap_path = Path(mcap_path)
    rrd_path = Path(rrd_path) if rrd_path else mcap_path.with_suffix(".rrd")
    if (
        spawn
        and sys.platform.startswith("linux")
        and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    ):
        raise InputError("--spawn needs a display (DISPLAY or WAYLAND_DISPLAY); use --web instead")
    try:
        with open(mcap_path, "rb") as f:
            magic = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise InputError(f"{mcap_path}: {exc.strerror}") from None
    if magic != MCAP_MAGIC:
        raise InputError(f"{mcap_path}: not an MCAP recording (a run's run.mcap)")
    run = _read(mcap_path)
    if not run.rows and not run.stats:
        raise InputError(f"{mcap_path}: holds no messages of a gridswarm run")
    if run.bad:
        logger.warning("%s: skipped %d messages that do not decode to their key's type", mcap_path, run.bad)
    rec = rr.RecordingStream(APP_ID, recording_id=run.run or mcap_path.stem)
    rec.save(rrd_path)
    rec.send_blueprint(_blueprint(run))
    _log_all(_Writer(rec), run)
    rec.flush()
    rec.disconnect()
    if spawn:
        subprocess.Popen(
            [_viewer_binary(), "--bind", "127.0.0.1", "--port", "auto", str(rrd_path)],
            start_new_session=True,
            env={**os.environ, "RUST_LOG": "warn"},
        )
    if web:
        signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM stops the viewer like Ctrl-C
        proc, url = serve_web(rrd_path, web_port)
        print(f"web viewer (127.0.0.1 only): {url}  - Ctrl-C to stop", flush=True)
        try:
            proc.wait()
        except KeyboardInterrupt:
            pass
        finally:
            _stop(proc)
    return rrd_path


def read_rrd_scalars(rrd_path: str | Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """The scalar series logged at ``entity`` (e.g. "dg/DG1/frequency") in a saved .rrd, read back
    with the Rerun SDK: (sim time [s], values), sorted by sim time. (rerun-sdk 0.41 has no
    rerun.dataframe; rerun.chunk.RrdReader streams the stored chunks.)"""
    import pyarrow as pa
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    t, v = [np.zeros(0, np.int64)], [np.zeros(0)]
    stream = (
        RrdReader(rrd_path)
        .stream()
        .filter(content="/" + entity.lstrip("/"), has_timeline="sim_time", components="Scalars:scalars")
    )
    for chunk in stream:
        batch = chunk.to_record_batch()
        t.append(batch.column("sim_time").cast(pa.int64()).to_numpy())
        v.append(pc.list_flatten(batch.column("Scalars:scalars")).to_numpy())
    t, v = np.concatenate(t), np.concatenate(v)
    order = np.argsort(t, kind="stable")
    return t[order] / 1e9, v[order]
