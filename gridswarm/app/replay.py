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
from itertools import chain
from pathlib import Path

import msgspec
import numpy as np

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
                    self.rows["meas", dg].append((pub, log, *(getattr(m, f) for f in _MEAS.values())))
                case ["plant", "cmd", dg]:
                    m = M.decode(M.SetPoint, data)
                    self.rows["cmd", dg].append((pub, log, m.omega_star, m.e_star))
                case ["plant", "clock"]:
                    m = M.decode(M.Clock, data)
                    self.rows["clock",].append((pub, log, *(getattr(m, f) for f in _CLOCK)))
                    if m.pcc is not None:
                        self.rows["pcc",].append((pub, log, math.degrees(m.pcc.theta_diff), float(m.pcc.closed)))
                case ["agent", dg, "dispatch"]:
                    m = M.decode(M.DispatchStatus, data)
                    self.rows["dispatch", dg].append((pub, log, m.lam_v, m.p_mw))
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
                case ["bridge", "stats"]:
                    self.stats.append((pub, log, M.decode(M.LinkStats, data).links))
                case ["events"]:
                    m = M.decode(M.Event, data)
                    self.rows["events",].append(
                        (pub, log, f"{m.source}: {m.text}", _LEVELS.get(m.level.lower(), "INFO"))
                    )
                case ["alive"]:
                    a = msgspec.json.decode(data)
                    gone = str(a.get("kind", "")).lower() == "delete"
                    who = str(a.get("key", "")).split("/alive/", 1)[-1]
                    self.rows["alive",].append(
                        (None, log, f"{who} {'gone' if gone else 'up'}", "WARN" if gone else "INFO")
                    )
        except (M.BadMessage, msgspec.DecodeError, AttributeError):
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


def _log_layers(w: _Writer, run: _Run) -> None:
    """The tertiary layer (lambda_v and P* per agent, the cost of the operating point against the
    centralised re-dispatch of the same total, Figs. 5.8, 5.10) and the re-synchronisation
    (theta_diff, the leader's mode, the grid breaker, Fig. 4.8), when the run has them."""
    for (dg,) in run.names("dispatch"):
        pub, log, (lam, p) = _columns(run.rows["dispatch", dg])
        w.scalars(f"dispatch/lambda_v/{dg}", pub, log, lam, dg, step=True)
        w.scalars(f"dispatch/p_star/{dg}", pub, log, p, dg, step=True)
    if run.names("dispatch") and run.scenario:
        try:
            sc = load_scenario(run.scenario)
        except GridswarmError as exc:
            logger.warning("no cost curves: the run's scenario %s does not load (%s)", run.scenario, exc)
            sc = None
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


def _log_all(w: _Writer, run: _Run) -> None:
    rr = w.rr
    _log_layers(w, run)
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


def _blueprint(run: _Run):
    import rerun.blueprint as rrb

    dgs = sorted({dg for (dg,) in run.names("meas")} | {dg for (dg,) in run.names("cmd")})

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
            *_layer_views(run),
            column_shares=[3, 2, 2][: 2 + bool(_layer_views(run))],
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
