"""Turn a run's MCAP (bridge/recorder.py) into a Rerun recording with a ready-made layout.

``gridswarm replay RUN.mcap [--rrd OUT.rrd] [--units si|pu] [--spawn | --web [--web-port P]]``

The recording (application id "gridswarm", recording id = the run) has two timelines: ``sim_time``
(duration: the message's ``t``; ``t_delivered`` for a Delivery; interpolated from the Clock
messages for liveliness changes) and ``wall`` (timestamp: the MCAP ``log_time``, the wall time of
the put; older recordings: of receipt). The sim time comes from the message, not from the MCAP's
``publish_time``, so recordings from before ``publish_time`` became the wall time replay as well.
The per-message logging and the blueprint are gridswarm/app/dashboard.py's. Entities:

* ``dg/<dg>/frequency``, ``voltage``, ``P``, ``Q`` (Meas), ``dg/<dg>/omega_star``, ``E_star`` (the
  agent's SetPoint), ``dg/<dg>/applied/omega_star``, ``applied/E_star`` (set points in force, Meas):
  in Hz, kV, kW, kvar on the run's bases (``pu``: in pu; no scenario, no bases: pu); each panel's y
  axis is the whole run's range of its curves, at least ``MIN_SPAN_PU`` wide;
* ``markers/<entity>`` (one per converter panel): at each change of the grid or the network (an
  Event that ``event_text.is_change``), each converter's value then, a black cross on its curve;
* ``links/delivered/<src>-><dst>`` (cumulative Delivery count), ``links/dropped/<src>-><dst>``
  (LinkStats), coloured by the sender; ``messages/sent_per_agent/<dg>`` (cumulative AgentOut
  carrying a message);
* ``plant/rtf``, ``plant/deadline_misses``, ``plant/refused_setpoints``, ``plant/late_max_ms``
  (Clock), one panel each;
* ``feeder/profile/...`` (Profile: |V| over bus number with the 0.95 and 1.05 pu limits);
* ``comm/...`` (the communication graph on the feeder's layout, gridswarm/app/dashboard.py): the
  links as started (the scenario's; else the first LinkStats), then at each LinkTable, the moment
  the bridge changed a link (runs recorded before LinkTable existed: at the LinkStats);
* ``events`` (Event, TextLog: a sentence, gridswarm/app/event_text.py) and ``events/alive``
  (liveliness puts and deletes).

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

The scenario (the feeder layout, the cost curves, S_base) is the one recorded in the MCAP
(attachment ``scenario.toml``, bridge/recorder.py), so a replay needs no other file; a recording
made before the recorder attached it falls back to the file its metadata names.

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
from gridswarm.app.dashboard import (
    CLOCK,
    ENERGISED_PU,
    LEVELS,
    MEAS,
    PANELS,
    SETPOINT,
    Dashboard,
    Layers,
    natural,
    scenario_links,
)
from gridswarm.app.event_text import is_change, sentence
from gridswarm.app.progress import Progress
from gridswarm.bridge import messages as M
from gridswarm.bridge.recorder import SCENARIO_ATTACHMENT, sim_time
from gridswarm.errors import GridswarmError, InputError
from gridswarm.scenario import load_scenario, load_scenario_text

logger = logging.getLogger("gridswarm.replay")
APP_ID = "gridswarm"
MCAP_MAGIC = b"\x89MCAP0\r\n"
# The types of the sequence chart (Fig. 6.5), each with its colour.
_CHART = {
    M.FollowMe: (70, 130, 230),
    M.IFollow: (40, 170, 70),
    M.LeaderFollowMe: (160, 80, 210),
    M.StartupOrder: (220, 60, 50),
}


class _Run:
    """Everything replay needs from one pass over the MCAP, keyed by kind."""

    def __init__(self):
        self.run: str | None = None
        self.rows: dict[tuple, list] = defaultdict(list)  # (kind, name...) -> [(pub, log, *values)]
        self.stats: list[tuple[int, int, list[M.LinkState]]] = []
        self.bad = 0
        self.cut: str | None = None  # a recording cut short: how much of it was read
        self.scenario = ""  # the scenario file the run was launched with (the MCAP's metadata)
        self.scenario_toml = ""  # the scenario as run (attachment scenario.toml; older recordings have none)

    def add(self, topic: str, data: bytes, log: int) -> None:  # noqa: C901
        """One message recorded at wall time ``log`` [ns]; its sim time is its own."""
        parts = topic.split("/")
        if parts[-1] == "alive":
            parts = ["alive"]
        elif len(parts) >= 3 and parts[0] == "gs":
            self.run, parts = self.run or parts[1], parts[2:]
        else:
            return
        try:
            t = sim_time(data)
            pub = None if t is None else round(t * 1e9)
            match parts:
                case ["plant", "meas", dg]:
                    m = M.decode(M.Meas, data)
                    # pcc_closed after the _MEAS columns: a black start's P served counts closed PCCs only
                    self.rows["meas", dg].append((pub, log, *_fields(m, MEAS), m.pcc_closed))
                case ["plant", "cmd", dg]:
                    m = M.decode(M.SetPoint, data)
                    self.rows["cmd", dg].append((pub, log, *_fields(m, SETPOINT)))
                case ["plant", "clock"]:
                    m = M.decode(M.Clock, data)
                    self.rows["clock",].append((pub, log, *_fields(m, CLOCK)))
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
                case ["link", _, _]:  # realtime
                    self.delivered(M.decode(M.Delivery, data), log)
                case ["bridge", "tick", _]:  # lockstep: the period's deliveries are in the tick
                    for d in M.decode(M.Tick, data).deliveries:
                        self.delivered(d, log)
                case ["bridge", "stats"]:
                    self.stats.append((pub, log, M.decode(M.LinkStats, data).links))
                case ["bridge", "links"]:
                    self.rows["links",].append((pub, log, M.decode(M.LinkTable, data).links))
                case ["events", role, ident]:  # the key names the source: only it may write there
                    m = M.decode(M.Event, data)
                    source = f"{role}/{ident}"
                    level = LEVELS.get(m.level.lower(), "INFO")
                    self.rows["events",].append((pub, log, sentence(source, m.text), level))
                    if is_change(source, m.text):
                        self.rows["changes",].append((pub, log))
                case ["alive"]:
                    a = msgspec.json.decode(data)
                    gone = str(a.get("kind", "")).lower() == "delete"
                    who = str(a.get("key", "")).split("/alive/", 1)[-1]
                    self.rows["alive",].append(
                        (None, log, f"{who} {'gone' if gone else 'up'}", "WARN" if gone else "INFO")
                    )
        except (M.BadMessage, msgspec.DecodeError, AttributeError, KeyError, ValueError, OverflowError):
            self.bad += 1

    def delivered(self, d: M.Delivery, log: int) -> None:
        self.rows["delivered", d.src, d.dst].append((round(d.t_delivered * 1e9), log))
        if type(d.msg) in _CHART:
            self.rows["chart",].append((round(d.t_delivered * 1e9), log, d))

    def add_metadata(self, metadata: dict) -> None:
        self.run = metadata.get("run") or self.run
        self.scenario = metadata.get("scenario") or self.scenario

    def add_attachment(self, name: str, data: bytes) -> None:
        if name == SCENARIO_ATTACHMENT:
            self.scenario_toml = data.decode("utf-8", "replace")

    def sim_time_of(self, log: list) -> np.ndarray:
        """Sim time [ns] at wall times ``log`` [ns], interpolated between Clock messages (for
        liveliness changes, which the recorder stamps with wall time only)."""
        clock = sorted((r[1], r[0]) for r in self.rows["clock",])
        if not clock:
            return np.full(len(log), self.t0()[0], np.int64)
        wall, sim = np.array(clock, np.int64).T
        return np.interp(np.asarray(log, np.int64), wall, sim).round().astype(np.int64)

    def layers(self) -> Layers:
        """The upper layers the run's messages show."""
        return Layers(
            dispatch=bool(self.names("dispatch")),
            sync=bool(self.rows.get(("pcc",)) or self.rows.get(("sync",))),
            blackstart=bool(self.rows.get(("blackstart",)) or self.rows.get(("switches",))),
        )

    def dgs(self, scenario) -> list[str]:
        """The converters, in the scenario's order (then any others the run has)."""
        agents = list(scenario.swarm.agents) if scenario is not None and scenario.swarm is not None else []
        seen = {dg for kind in ("meas", "cmd") for (dg,) in self.names(kind)}
        return agents + sorted(seen - set(agents), key=natural)

    def names(self, kind: str) -> list[tuple]:
        return sorted(k[1:] for k in self.rows if k[0] == kind)

    def t0(self) -> tuple[int, int]:
        """(sim time, wall time) of the earliest message."""
        return min(((r[0], r[1]) for r in chain(*self.rows.values(), self.stats) if r[0] is not None), default=(0, 0))


READ_EVERY = 1000  # messages read between two updates of the progress


def _read(mcap_path: Path) -> _Run:
    """Read every message; if the indexed read fails (truncated file), re-read linearly up to the
    first broken record."""
    from mcap.exceptions import McapError
    from zstandard import ZstdError

    try:
        return _read_indexed(mcap_path)
    except (McapError, ZstdError, ValueError, OSError, struct.error):  # no summary or a damaged file: read linearly
        return _read_linear(mcap_path)


def _read_indexed(mcap_path: Path) -> _Run:
    from mcap.reader import make_reader

    run = _Run()
    with open(mcap_path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        stats = summary.statistics if summary is not None else None
        total = stats.message_count if stats is not None else None
        with Progress(f"replay: reading {mcap_path.name}", total, "messages") as bar:
            for k, (_, channel, msg) in enumerate(reader.iter_messages(log_time_order=False), 1):
                run.add(channel.topic, msg.data, msg.log_time)
                if k % READ_EVERY == 0:
                    bar.set(k)
        for md in reader.iter_metadata():
            run.add_metadata(md.metadata)
        for att in reader.iter_attachments():
            run.add_attachment(att.name, att.data)
    return run


def _read_linear(mcap_path: Path) -> _Run:
    """Every record up to the first broken one (where the file was cut)."""
    from mcap.exceptions import McapError
    from mcap.records import Attachment, Channel, Message, Metadata
    from mcap.stream_reader import StreamReader
    from zstandard import ZstdError

    run = _Run()
    topics: dict[int, str] = {}
    n = 0
    size = os.path.getsize(mcap_path)
    with open(mcap_path, "rb") as f, Progress(f"replay: reading {mcap_path.name}", size / 1e6, "MB", decimals=1) as bar:
        try:
            for k, rec in enumerate(StreamReader(f, validate_crcs=False).records, 1):
                if k % READ_EVERY == 0:
                    bar.set(f.tell() / 1e6)
                if isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Message) and rec.channel_id in topics:
                    run.add(topics[rec.channel_id], rec.data, rec.log_time)
                    n += 1
                elif isinstance(rec, Metadata):
                    run.add_metadata(rec.metadata)
                elif isinstance(rec, Attachment):
                    run.add_attachment(rec.name, rec.data)
        except (
            McapError,
            ZstdError,
            ValueError,
            OSError,
            struct.error,
        ):  # the incomplete record where the file was cut
            pass
    t_max = max((r[0] for r in chain(*run.rows.values(), run.stats) if r[0] is not None), default=0)
    run.cut = f"{n} messages up to t = {t_max * 1e-9:.2f} s read, from a file of {size} bytes"
    return run


def _fields(msg, table: dict) -> tuple:
    """The values of ``msg`` for the series of ``table`` (entity -> (field, factor))."""
    return tuple(getattr(msg, f) * k for f, k in table.values())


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
    def __init__(self, rec, dash: Dashboard, bar: Progress):
        self.rr, self.rec, self.dash, self.bar = dash.rr, rec, dash, bar  # bar: counts the series sent

    def indexes(self, pub, log):
        return [
            self.rr.TimeColumn("sim_time", duration=pub.astype("timedelta64[ns]")),
            self.rr.TimeColumn("wall", timestamp=log.astype("datetime64[ns]")),
        ]

    def scalars(self, entity: str, pub, log, values, name: str, step: bool = False, colour=None) -> None:
        """A series with its style (name, colour, steps); ``colour`` defaults to the DG ``name``'s."""
        self.dash.style(self.rec, entity, name, colour or self.dash.colour(name), step)
        self.columns(entity, pub, log, values)

    def columns(self, entity: str, pub, log, values) -> None:
        """The values of a series whose style is logged already (Dashboard.start)."""
        self.rec.send_columns(
            entity,
            indexes=self.indexes(pub, log),
            columns=self.rr.Scalars.columns(scalars=np.asarray(values, np.float64)),
        )
        self.bar.advance()

    def text(self, entity: str, rows: list) -> None:
        pub, log, (text, level) = _columns(rows)
        self.rec.send_columns(
            entity,
            indexes=self.indexes(pub, log),
            columns=self.rr.TextLog.columns(text=text.tolist(), level=level.tolist()),
        )
        self.bar.advance()

    def at(self, pub: int, log: int) -> None:
        self.rec.set_time("sim_time", duration=np.timedelta64(pub, "ns"))
        self.rec.set_time("wall", timestamp=np.datetime64(log, "ns"))


def _scenario(run: _Run, mcap_path: Path):
    """The run's scenario: the one recorded in the MCAP, else (a recording without it) the file its
    metadata names; None (with a warning of what is left out) if it does not load."""
    if not run.scenario_toml and not run.scenario:
        return None
    origin = f"{mcap_path}:{SCENARIO_ATTACHMENT}" if run.scenario_toml else run.scenario
    try:
        if run.scenario_toml:
            return load_scenario_text(run.scenario_toml, origin)
        return load_scenario(run.scenario)
    except GridswarmError as exc:
        logger.warning(
            "the run's scenario %s does not load (%s): no feeder layout, cost curves or P served", origin, exc
        )
        return None


def _log_layers(w: _Writer, run: _Run) -> None:
    """The tertiary layer (lambda_v and P* per agent, the cost of the operating point against the
    centralised re-dispatch of the same total, Figs. 5.8, 5.10) and the re-synchronisation
    (theta_diff, the leader's mode, the grid breaker, Fig. 4.8), when the run has them."""
    for (dg,) in run.names("dispatch"):
        pub, log, (lam, p) = _columns(run.rows["dispatch", dg])
        w.scalars(f"dispatch/lambda_v/{dg}", pub, log, lam, dg, step=True)
        w.scalars(f"dispatch/p_star/{dg}", pub, log, p, dg, step=True)
    sc = w.dash.scenario
    if run.names("dispatch") and sc is not None and sc.dispatch is not None:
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
            w.scalars("dispatch/cost/operating_point", pub, log, cost, "cost [$/h]", colour=(31, 119, 180))
            w.scalars("dispatch/cost/optimal", pub, log, best, "optimal cost [$/h]", colour=(255, 127, 14))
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
    if rows := run.rows.get(("switches",)):
        pub, log, (states,) = _columns(rows)
        for name in dict.fromkeys(n for s in states for n in s):  # the plan's order
            w.scalars(f"blackstart/switches/{name}", pub, log, [float(s.get(name, 0)) for s in states], name, step=True)
    if rows := run.rows.get(("profile",)):
        pub, log, (n,) = _columns([(p, lg, np.count_nonzero(np.asarray(v) > ENERGISED_PU)) for p, lg, _, v in rows])
        w.scalars("blackstart/energised_buses", pub, log, n, "energised buses", step=True)
    meas = [_columns(run.rows["meas", dg]) for (dg,) in run.names("meas")]
    if meas and (sc := w.dash.scenario) is not None:
        pub, log = np.concatenate([m[0] for m in meas]), np.concatenate([m[1] for m in meas])
        p = np.concatenate([m[2][2] * m[2][len(MEAS)] for m in meas])  # P_f where the PCC is closed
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
        w.at(pub, group[-1][1])
        w.dash.used_graph(w.rec, state)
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


def _log_all(w: _Writer, run: _Run, converters: dict) -> None:  # noqa: C901
    w.dash.start(w.rec)
    _log_layers(w, run)
    if run.layers().blackstart:
        _log_black_start(w, run)
    for entity, by_dg in converters.items():
        for dg, (pub, log, v) in by_dg.items():
            w.columns(f"dg/{dg}/{entity}", pub, log, v * w.dash.units.scale(entity))
    _log_markers(w, run, converters)
    for (dg,) in run.names("sent"):
        rows = sorted(run.rows["sent", dg], key=lambda r: r[0])
        counts = np.cumsum([sent for _, _, sent in rows])
        pub, log, (count,) = _columns([(p, w, n) for (p, w, _), n in zip(rows, counts)], collapse=True)
        w.scalars(f"messages/sent_per_agent/{dg}", pub, log, count, dg, step=True)
    for src, dst in run.names("delivered"):
        rows = sorted(run.rows["delivered", src, dst], key=lambda r: r[0])
        pub, log, (count,) = _columns([(*r, n) for n, r in enumerate(rows, 1)], collapse=True)
        w.scalars(f"links/delivered/{_link(src, dst)}", pub, log, count, _link(src, dst), True, w.dash.colour(src))
    dropped = defaultdict(list)
    for pub, log, links in run.stats:
        for ls in links:
            dropped[ls.src, ls.dst].append((pub, log, ls.dropped))
    for (src, dst), rows in sorted(dropped.items()):
        pub, log, (n,) = _columns(rows, collapse=True)
        w.scalars(
            f"links/dropped/{_link(src, dst)}", pub, log, n, f"{_link(src, dst)} dropped", True, w.dash.colour(src)
        )
    if run.rows["clock",]:
        pub, log, vals = _columns(run.rows["clock",])
        for entity, v in zip(CLOCK, vals):
            w.columns(f"plant/{entity}", pub, log, v)
    for pub, log, bus, v in sorted(run.rows["profile",], key=lambda r: r[0]):
        w.at(pub, log)
        w.dash.profile(w.rec, M.Profile(pub / 1e9, bus, v))
    _log_graph(w, run)
    if run.rows["events",]:
        w.text("events", run.rows["events",])
    if alive := run.rows["alive",]:
        sim = run.sim_time_of([r[1] for r in alive])
        w.text("events/alive", [(int(t), *r[1:]) for t, r in zip(sim, alive)])


def _converter_columns(run: _Run) -> dict[str, dict[str, tuple]]:
    """The converters' series of Meas and SetPoint [pu]: entity -> {dg: (sim time, wall [ns], values)}."""
    out: dict[str, dict] = defaultdict(dict)
    for kind, table in (("meas", MEAS), ("cmd", SETPOINT)):
        for (dg,) in run.names(kind):
            pub, log, vals = _columns(run.rows[kind, dg])
            for entity, v in zip(table, vals):
                out[entity][dg] = (pub, log, np.asarray(v, np.float64))
    return out


def _y_ranges(converters: dict, units) -> dict[str, tuple[float, float]]:
    """The y axis of each converter panel, as shown: the whole run's range of its curves, at least
    the least span (so that round-off stays flat)."""
    return {
        entity: units.y_range(entity, np.concatenate([v for _, _, v in converters[entity].values()]))
        for entity, _ in PANELS
        if converters.get(entity)
    }


def _log_markers(w: _Writer, run: _Run, converters: dict) -> None:
    """A marker on each converter's curve at every change of the grid or the network (a scenario
    event, a breaker operated, a link changed), at its value then as drawn (linear in between)."""
    changes = {pub: log for pub, log in sorted(run.rows.get(("changes",), []), reverse=True)}  # the first put
    for pub, log in sorted(changes.items()):
        w.at(pub, log)
        shown = {}
        for entity, _ in PANELS:
            by_dg = converters.get(entity, {})
            shown[entity] = [
                np.interp(pub, by_dg[dg][0], by_dg[dg][2]) * w.dash.units.scale(entity) if dg in by_dg else np.nan
                for dg in w.dash.dgs
            ]
        w.dash.marker(w.rec, shown)


def _log_graph(w: _Writer, run: _Run) -> None:
    """The communication graph: the links as the run started them (the scenario's, else the first
    table the run has), then at each LinkTable, the moment the bridge changed a link. A run without
    LinkTables (older recordings) changes the graph at the LinkStats, up to a wall second late;
    without either, the links are those that delivered, of unknown state."""
    tables = sorted(run.rows.get(("links",)) or _state_changes(run.stats), key=lambda r: r[0])
    start = scenario_links(w.dash.scenario) if w.dash.scenario is not None else None
    if start is None:
        first = min(tables + sorted(run.stats, key=lambda r: r[0]), key=lambda r: r[0], default=None)
        start = first[2] if first else run.names("delivered")
    if not start and not run.names("meas"):
        return
    for pub, log, links in [(*run.t0(), start), *tables]:
        w.at(pub, log)
        w.dash.link_table(w.rec, links)


def _state_changes(stats: list) -> list:
    """The LinkStats at which a link's delay, jitter, loss or cut differs from the one before."""
    out, shown = [], None
    for row in sorted(stats, key=lambda r: r[0]):
        state = [(s.src, s.dst, s.delay_s, s.jitter_s, s.loss, s.cut) for s in row[2]]
        if state != shown:
            out.append(row)
            shown = state
    return out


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
    mcap_path: str | Path,
    rrd_path: str | Path | None = None,
    spawn: bool = False,
    web: bool = False,
    web_port: int = 0,
    pu: bool = False,
) -> Path:
    """Write the Rerun recording of ``mcap_path`` to ``rrd_path`` (default: the MCAP's path with
    suffix .rrd) and return its path. ``spawn``: open it in the native viewer (needs a display;
    returns at once, the viewer keeps running). ``web``: serve it on 127.0.0.1 and block until
    Ctrl-C, then stop the viewer. ``pu``: the converters in pu (default: Hz, kV, kW, kvar on the
    run's bases)."""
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
    if run.cut:
        logger.warning("%s is truncated (no summary or footer: the recorder did not finish it): %s", mcap_path, run.cut)
    if run.bad:
        logger.warning("%s: skipped %d messages that do not decode to their key's type", mcap_path, run.bad)
    rec = rr.RecordingStream(APP_ID, recording_id=run.run or mcap_path.stem)
    rec.save(rrd_path)
    sc = _scenario(run, mcap_path)
    dash = Dashboard(run.dgs(sc), sc, pu)
    converters = _converter_columns(run)
    rec.send_blueprint(dash.blueprint(Layers.of(sc) | run.layers(), _y_ranges(converters, dash.units)))
    with Progress(f"replay: writing {rrd_path.name}", None, "series") as bar:
        _log_all(_Writer(rec, dash, bar), run, converters)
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
