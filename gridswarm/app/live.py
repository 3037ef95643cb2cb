"""The live view: a run's dashboard in Rerun while the run goes on.

``gridswarm run ... --view [native|web] [--web-port P]`` starts, before the recorder and the plant:

* a Rerun viewer server, the viewer binary of rerun_cli as a child in its own process group bound to
  127.0.0.1: ``web`` serves the web viewer over HTTP (``--web-port``, default a free one) and a gRPC
  proxy on a free port; ``native`` opens the native viewer (needs a display) with its own gRPC
  server. The launcher prints the URL;
* the viewer process, ``gridswarm view SCENARIO --run R --endpoint E --connect URL``
  (``ViewerRole``, on the role skeleton of bridge/role.py): principal ``viewer`` (subscribe only),
  it listens to the keys the dashboard shows and streams them to the viewer server as they arrive.

The entities, the ``sim_time`` and ``wall`` timelines and the blueprint are the replay's
(gridswarm/app/dashboard.py), with these differences, all for cost (the viewer's and the
browser's): the periodic series (Meas, SetPoint, AgentOut, Clock) have one point every ``EVERY_S``
of sim time (the replay has every period); the delivered count per link comes from the bridge's
LinkStats (once a wall second) instead of every Delivery; the black start's message sequence chart
and the dispatch's cost curves are left to the replay. Everything else (profiles, link changes,
events, liveliness, the upper layers' status messages) is logged as it comes. The converters are
in Hz, kV, kW and kvar, rounded to 1 % of the replay's least panel span (``Units.rounded``: the
live view cannot fix a y axis from data it has not seen, and round-off rounded away is a flat
line); an event's markers sit at each converter's newest value shown.

It must not slow the plant, so:

* every subscription goes into a ring buffer inside Zenoh (``RING`` messages, no Python callback:
  a callback needs the GIL, and a callback thread that waits for it lets the router's queue to the
  viewer fill, and the publishers block on a full queue). The viewer's loop drains the buffers,
  decodes and logs; the scalar series go to Rerun in columns every ``FLUSH_EVERY`` wall seconds,
  not one call per value. A full buffer drops its oldest message: the router never waits on the
  viewer. The measurements the buffers dropped are counted (``lost``, from gaps in each
  converter's ``seq``);
* when a buffer was full since the last flush (the viewer is behind), the periodic series (Meas,
  SetPoint, Clock) are thinned before they are decoded: only every ``every``-th message of each key is logged,
  ``every`` doubling while it stays behind and halving back to 1 once it keeps up. What is thinned
  out is counted (``skipped``). Both counters are in the viewer's stopped event, with ``lag_s``
  (from the plant's put of each Clock shown, its ``wall``, to the flush that sends its values);
* the viewer process and the viewer server run at a lower CPU priority (``NICE``).

The viewer is not essential: if it dies the run goes on without it. After the run, a web viewer
stays up (the server keeps what it was sent) while the launcher holds it: ``--view-hold``, or by
default when stdin is a terminal, until Ctrl-C. The native viewer is a window of its own and stays
open until it is closed.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from collections import defaultdict

import msgspec
import numpy as np

from gridswarm.agents import blackstart as B
from gridswarm.app.dashboard import (
    CLOCK,
    ENERGISED_PU,
    LEVELS,
    MEAS,
    PANELS,
    QUANTITY,
    SETPOINT,
    Dashboard,
    Layers,
    scenario_links,
)
from gridswarm.app.event_text import is_change, sentence
from gridswarm.bridge import messages as M
from gridswarm.bridge.lag import Lag
from gridswarm.bridge.role import Item, Role, die_with_parent
from gridswarm.errors import InputError

log = logging.getLogger("gridswarm.view")
APP_ID = "gridswarm"
EVERY_S = 0.05  # [sim s] the live view's resolution of the periodic series (20 points a second)
FLUSH_EVERY = 0.5  # [wall s] how often the buffered scalar series go to the viewer
RING = 1000  # messages each subscription buffers for the viewer (1.4 s of the default case's measurements)
POLL = 0.02  # [wall s] the viewer's loop sleeps this long when nothing is waiting
MAX_EVERY = 64  # the thinnest: one message in 64 per key
NICE = 10  # the viewer's and the viewer server's niceness: the run's roles go first
_THINNED = ("meas", "cmd", "clock")  # not AgentOut: each one counts in "sent per agent"
# What the viewer listens to (relative to gs/<run>/), each with its tag; not the deliveries and ticks.
SUBSCRIPTIONS = (
    ("plant/meas/*", "meas"),
    ("plant/cmd/*", "cmd"),
    ("plant/clock", "clock"),
    ("agent/*/out", "out"),
    ("plant/profile", "other"),
    ("agent/*/dispatch", "other"),
    ("agent/*/sync", "other"),
    ("agent/*/blackstart", "other"),
    ("dso/status", "other"),
    ("bridge/stats", "other"),
    ("bridge/links", "other"),
    ("events/*/*", "other"),
)


def _ns(t: float) -> int:
    return round(t * 1e9)


class LiveLog:
    """The dashboard of one run logged message by message into the recording ``rec``: ``add`` each
    message as it arrives (its key relative to ``gs/<run>/``, its payload, its arrival [ns since the
    epoch]), ``flush`` now and then. ``start`` logs what the dashboard logs once."""

    def __init__(self, rec, scenario, every_s: float = EVERY_S):
        self.rec, self.scenario, self.every_s = rec, scenario, every_s
        self.last_t: dict[str, float] = {}
        agents = list(scenario.swarm.agents) if scenario is not None and scenario.swarm is not None else []
        self.dash = Dashboard(agents, scenario)
        self.rr = self.dash.rr
        self.layers = Layers.of(scenario)
        # series that share their times (one message's fields): (sim times, wall times, {entity: values})
        self.cols: dict[tuple, tuple[list, list, dict]] = defaultdict(lambda: ([], [], defaultdict(list)))
        self.styled: set[str] = set()
        self.sent: dict[str, int] = defaultdict(int)
        self.p_served: dict[str, float] = {}  # black start: P_f of each converter with its PCC closed
        self.phases: dict[str, tuple] = {}
        self.switches: dict[str, bool] | None = None
        self.shown: dict[str, float] = {}  # the newest value of each converter series, as shown
        self.t = 0.0  # newest sim time seen [s]
        self.bad = 0
        self.clocks: list[float] = []  # the plant's wall time [s] of each Clock logged since the last flush
        self.lag = Lag()  # [wall s] from the plant's Clock to its values going to the viewer

    def start(self, wall_ns: int | None = None) -> None:
        self.rec.send_blueprint(self.dash.blueprint(self.layers))
        self.dash.start(self.rec)
        links = scenario_links(self.scenario) if self.scenario is not None else None
        if links:
            self._at(0.0, wall_ns or time.time_ns())
            self.dash.link_table(self.rec, links)

    # -- one message -----------------------------------------------------------------------------
    def add(self, key: str, data, wall_ns: int) -> None:
        """One message on ``key`` (relative to the run's root; ``alive/<role>/<ident>`` with
        ``data`` True or False for a liveliness change). A payload that does not decode is counted
        and skipped (the run's roles report it)."""
        try:
            self._add(key.split("/"), data, wall_ns)
        except (M.BadMessage, msgspec.DecodeError, KeyError, AttributeError, TypeError, ValueError):
            self.bad += 1

    def _add(self, parts: list[str], data, wall: int) -> None:  # noqa: C901
        match parts:
            case ["plant", "meas", dg]:
                m = M.decode(M.Meas, data)
                if not self._due(parts, m.t):
                    return
                self._values(f"dg/{dg}", MEAS, m, m.t, wall)
                if self.layers.blackstart:
                    self.p_served[dg] = m.p_f if m.pcc_closed else 0.0
            case ["plant", "cmd", dg]:
                m = M.decode(M.SetPoint, data)
                if not self._due(parts, m.t):
                    return
                self._values(f"dg/{dg}", SETPOINT, m, m.t, wall)
            case ["plant", "clock"]:
                self._clock(M.decode(M.Clock, data), wall)
            case ["plant", "profile"]:
                m = M.decode(M.Profile, data)
                self._at(m.t, wall)
                self.dash.profile(self.rec, m)
                if self.layers.blackstart:
                    n = int(np.count_nonzero(np.asarray(m.v) > ENERGISED_PU))
                    self._scalar("blackstart/energised_buses", m.t, wall, n, "energised buses", step=True)
            case ["agent", dg, "out"]:
                m = M.decode(M.AgentOut, data)
                self.sent[dg] += len(m.msgs)
                if m.msgs and self._due(parts, m.t):
                    self._scalar(f"messages/sent_per_agent/{dg}", m.t, wall, self.sent[dg], dg, step=True)
            case ["bridge", "stats"]:
                m = M.decode(M.LinkStats, data)
                for ls in m.links:
                    name, colour = f"{ls.src}->{ls.dst}", self.dash.colour(ls.src)
                    self._scalar(f"links/delivered/{name}", m.t, wall, ls.delivered, name, True, colour)
                    self._scalar(f"links/dropped/{name}", m.t, wall, ls.dropped, f"{name} dropped", True, colour)
            case ["bridge", "links"]:
                m = M.decode(M.LinkTable, data)
                self._at(m.t, wall)
                self.dash.link_table(self.rec, m.links)
            case ["events", role, ident]:  # the key names the source
                m = M.decode(M.Event, data)
                self._text("events", m.t, wall, sentence(f"{role}/{ident}", m.text), m.level)
                if is_change(f"{role}/{ident}", m.text):
                    self._marker(m.t, wall)
            case ["alive", role, ident]:
                self._text("events/alive", self.t, wall, f"{role}/{ident} {'up' if data else 'gone'}", "info")
            case ["agent", dg, "dispatch"]:
                m = M.decode(M.DispatchStatus, data)
                self._scalar(f"dispatch/lambda_v/{dg}", m.t, wall, m.lam_v, dg, step=True)
                self._scalar(f"dispatch/p_star/{dg}", m.t, wall, m.p_mw, dg, step=True)
            case ["agent", _, "sync"]:
                m = M.decode(M.SyncStatus, data)
                self._scalar("sync/leader_state", m.t, wall, float(m.state), "leader mode S0-S5", step=True)
            case ["agent", dg, "blackstart"]:
                self._blackstart(M.decode(M.BlackStartStatus, data), wall)
            case ["dso", "status"]:
                m = M.decode(M.DsoStatus, data)
                level = "warn" if m.state == "BLOCKED" else "info"
                for note in m.notes:
                    self._text("blackstart/notes", m.t, wall, f"dso ({m.state}): {note}", level)

    def _clock(self, c: M.Clock, wall: int) -> None:
        self.t = max(self.t, c.t)
        due = self._due(["plant", "clock"], c.t)
        if due:
            self._values("plant", CLOCK, c, c.t, wall)
            self.clocks.append(c.wall)
        if c.pcc is not None and due:
            self._scalar("sync/theta_diff_deg", c.t, wall, np.degrees(c.pcc.theta_diff), "θ_diff [deg]")
            self._scalar("sync/breaker_closed", c.t, wall, float(c.pcc.closed), "grid breaker closed", step=True)
        if c.switches is not None:
            for name, closed in c.switches.items():
                if self.switches is None or self.switches.get(name) != closed:
                    self._scalar(f"blackstart/switches/{name}", c.t, wall, float(closed), name, step=True)
            self.switches = dict(c.switches)
        if due and self.layers.blackstart and self.p_served and self.scenario is not None:
            kw = sum(self.p_served.values()) * self.scenario.needs_system().bases.s_va / 1e3
            self._scalar("blackstart/p_served_kw", c.t, wall, kw, "P served [kW]")

    def _blackstart(self, m: M.BlackStartStatus, wall: int) -> None:
        phase = B.Phase[m.phase]
        self._scalar(f"blackstart/phase/{m.src}", m.t, wall, int(phase), m.src, step=True)
        for note in m.notes:
            self._text("blackstart/notes", m.t, wall, f"{m.src}: {note}", "info")
        if self.phases.get(m.src) == (phase, m.following):
            return
        self.phases[m.src] = (phase, m.following)
        self._at(m.t, wall)
        self.dash.used_graph(self.rec, self.phases)

    # -- buffers ---------------------------------------------------------------------------------
    def _due(self, parts: list[str], t: float) -> bool:
        """Whether the periodic series of this key are due at sim time ``t``: one point every
        ``every_s`` at most (the run's period sets the replay's resolution, not the live view's)."""
        key = "/".join(parts)
        last = self.last_t.get(key)
        if last is not None and last <= t < last + self.every_s - 1e-6:
            return False
        self.last_t[key] = t
        return True

    def _values(self, prefix: str, table: dict, msg, t: float, wall: int) -> None:
        """The series of ``table`` (entity -> (field, factor)) of ``msg``, in the dashboard's units
        at the live view's precision; their styles are the dashboard's (``Dashboard.start``)."""
        pub, wall_ns, values = self.cols[prefix, id(table)]
        pub.append(_ns(t))
        wall_ns.append(wall)
        for entity, (field, factor) in table.items():
            v = self.dash.units.rounded(entity, getattr(msg, field) * factor)
            values[f"{prefix}/{entity}"].append(v)
            if entity in QUANTITY:
                self.shown[f"{prefix}/{entity}"] = v

    def _marker(self, t: float, wall: int) -> None:
        """An event on the converters' curves, at their newest values."""
        self._at(t, wall)
        nan = float("nan")
        self.dash.marker(
            self.rec, {e: [self.shown.get(f"dg/{dg}/{e}", nan) for dg in self.dash.dgs] for e, _ in PANELS}
        )

    def _scalar(self, entity: str, t: float, wall: int, value, name: str, step: bool = False, colour=None) -> None:
        """One value of a series styled here on its first value (``colour``: the DG ``name``'s)."""
        if entity not in self.styled:
            self.styled.add(entity)
            self.dash.style(self.rec, entity, name, colour or self.dash.colour(name), step)
        pub, wall_ns, values = self.cols[(entity,)]
        pub.append(_ns(t))
        wall_ns.append(wall)
        values[entity].append(value)

    def _text(self, entity: str, t: float, wall: int, text: str, level: str) -> None:
        self._at(t, wall)
        self.rec.log(entity, self.rr.TextLog(text, level=LEVELS.get(level.lower(), "INFO")))

    def _at(self, t: float, wall: int) -> None:
        self.rec.set_time("sim_time", duration=np.timedelta64(_ns(t), "ns"))
        self.rec.set_time("wall", timestamp=np.datetime64(wall, "ns"))

    def flush(self) -> int:
        """Send every buffered series in columns; returns how many values went."""
        rr, n = self.rr, 0
        now = time.time()
        for w in self.clocks:
            self.lag.add(now - w)
        self.clocks.clear()
        for pub, wall, values in self.cols.values():
            if not pub:
                continue
            indexes = [
                rr.TimeColumn("sim_time", duration=np.asarray(pub, np.int64).astype("timedelta64[ns]")),
                rr.TimeColumn("wall", timestamp=np.asarray(wall, np.int64).astype("datetime64[ns]")),
            ]
            for entity, v in values.items():
                self.rec.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=np.asarray(v)))
                n += len(v)
                v.clear()
            pub.clear(), wall.clear()
        return n


class ViewerRole(Role):
    """The viewer process of run ``run``: its messages into the Rerun viewer server at ``connect``
    (a ``rerun+http://.../proxy`` URL), or into the recording ``rec`` (tests)."""

    role = "viewer"

    def __init__(
        self, scenario, run: str, endpoint: str, connect: str | None = None, rec=None, every_s: float = EVERY_S, **kw
    ):
        super().__init__(run, endpoint, "viewer", **kw)
        import rerun as rr

        self.scenario = scenario
        if rec is None:
            rec = rr.RecordingStream(APP_ID, recording_id=run)
            if connect:
                rec.connect_grpc(connect)
        self.rec = rec
        self.live = LiveLog(rec, scenario, every_s)
        self.subs: list[tuple[str, object]] = []
        self.every = 1
        self.skipped = 0  # thinned out while behind
        self.lost = 0  # measurements the ring buffers dropped (gaps in each converter's seq)
        self.logged = 0
        self.seen: dict[str, int] = defaultdict(int)
        self.last_seq: dict[str, int] = {}

    def declare(self) -> None:
        """One subscriber per kind of message, each into a ring buffer in Zenoh (no Python, no GIL
        on the way in; when full it drops the oldest, so the router never waits on the viewer)."""
        import zenoh

        assert self.session is not None
        for key, tag in SUBSCRIPTIONS:
            sub = self.session.declare_subscriber(f"{self.keys.root}/{key}", zenoh.handlers.RingChannel(RING))
            self._declared.append(sub)
            self.subs.append((tag, sub))
        self.listen_alive()

    def counters(self) -> dict:
        n = dict(logged=self.logged, skipped=self.skipped, lost=self.lost, undecodable=self.live.bad)
        return n | {"lag_s": self.live.lag.report(), "malformed": self.malformed}

    def handle(self, item: Item) -> None:
        """One message into the dashboard, unless the viewer is behind and it is one to thin."""
        if item.tag == "alive":
            self.live.add(f"alive/{item.key}", item.data, item.received_ns)
            return
        if item.tag in _THINNED and self.every > 1:
            n = self.seen[item.key] = self.seen[item.key] + 1
            if n % self.every:
                self.skipped += 1
                return
        self.live.add(item.key[len(self.keys.root) + 1 :], item.data, item.received_ns)

    def drain(self) -> tuple[int, bool]:
        """Everything waiting in the ring buffers and the inbox; (how many, whether a ring was full)."""
        n, full = 0, False
        for tag, sub in self.subs:
            k = 0
            while (s := sub.try_recv()) is not None:
                k += 1
                key, data = str(s.key_expr), s.payload.to_bytes()
                if tag == "meas":
                    self._gap(key, data)
                self.handle(Item(tag, key, data, 0.0, time.time_ns()))
            n, full = n + k, full or k >= RING
        while (item := self.next(0)) is not None:
            self.handle(item)
            n += 1
        return n, full

    def _gap(self, key: str, data: bytes) -> None:
        try:
            seq = msgspec.json.decode(data, type=_Seq).seq
        except (msgspec.DecodeError, msgspec.ValidationError):
            return  # counted where it is decoded
        if seq is not None:
            last = self.last_seq.get(key)
            if last is not None and seq > last + 1:
                self.lost += seq - last - 1
            self.last_seq[key] = seq

    def pace(self, behind: bool) -> None:
        """Thin more while the viewer falls behind, less once it keeps up."""
        if behind and self.every < MAX_EVERY:
            self.every *= 2
            self.event(f"behind: logging one in {self.every} periodic messages", "warn")
        elif not behind and self.every > 1:
            self.every //= 2

    def main(self) -> int:
        self.live.start()
        next_flush, behind = time.monotonic() + FLUSH_EVERY, False
        while not self.stop.is_set():
            n, full = self.drain()
            behind = behind or full
            if not n:
                time.sleep(POLL)
            if time.monotonic() >= next_flush:
                self.logged += self.live.flush()
                self.pace(behind)
                next_flush, behind = time.monotonic() + FLUSH_EVERY, False
        self.drain()  # what came before the stop
        self.logged += self.live.flush()
        self.rec.flush()
        return 0


class _Seq(msgspec.Struct):
    seq: int | None = None


# -- the viewer server ---------------------------------------------------------------------------
def _lower_priority() -> None:
    """In the viewer's process before exec: a lower priority, and an end with the launcher (a
    launcher killed with SIGKILL cannot stop it)."""
    die_with_parent()
    try:
        os.nice(NICE)
    except OSError:
        pass


def check_view(kind: str) -> None:
    """InputError unless the live view ``kind`` can be shown here."""
    if kind not in ("web", "native"):
        raise InputError(f"--view {kind!r} must be native or web")
    if (
        kind == "native"
        and sys.platform.startswith("linux")
        and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    ):
        raise InputError("--view native needs a display (DISPLAY or WAYLAND_DISPLAY); use --view web instead")


class ViewerServer:
    """The Rerun viewer the live view streams to: ``kind`` "web" (web viewer on ``web_port``, 0 = a
    free one) or "native" (a window; needs a display), bound to 127.0.0.1, a child in its own process
    group. ``grpc`` is the URL the viewer process connects to, ``url`` what a person opens."""

    def __init__(self, kind: str, web_port: int = 0, log_path=None):
        from gridswarm.app.replay import _free_port, _viewer_binary

        check_view(kind)
        self.kind = kind
        grpc_port = _free_port()
        self.grpc = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        cmd = [_viewer_binary(), "--bind", "127.0.0.1", "--port", str(grpc_port)]
        if kind == "web":
            web_port = web_port or _free_port()
            cmd += ["--serve-web", "--web-viewer-port", str(web_port)]
            self.url = f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"
        else:
            cmd += ["--expect-data-soon"]
            self.url = self.grpc
        self.port = grpc_port
        out = open(log_path, "wb") if log_path else subprocess.DEVNULL
        try:
            self.proc = subprocess.Popen(
                cmd,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                preexec_fn=_lower_priority,
                env={**os.environ, "RUST_LOG": "warn"},
            )
        finally:
            if log_path:
                out.close()

    def up(self) -> bool:
        """The gRPC port accepts connections."""
        import socket

        with socket.socket() as s:
            return s.connect_ex(("127.0.0.1", self.port)) == 0

    def alive(self) -> bool:
        return self.proc.poll() is None

    def hold(self) -> None:
        """Block until Ctrl-C (SIGINT, SIGTERM, SIGHUP) or the viewer server ends."""
        old = {sig: signal.signal(sig, signal.default_int_handler) for sig in (signal.SIGTERM, signal.SIGHUP)}
        try:
            self.proc.wait()
        except KeyboardInterrupt:
            pass
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)

    def stop(self) -> None:
        """Stop a web viewer (a native window is left open: it is the user's to close)."""
        if self.kind != "web":
            return
        from gridswarm.app.replay import _stop

        _stop(self.proc)


def view(scenario, run: str, endpoint: str, connect: str) -> int:
    """``gridswarm view``: the viewer process of a run (started by ``gridswarm run --view``)."""
    _lower_priority()
    return ViewerRole(scenario, run, endpoint, connect).run()
