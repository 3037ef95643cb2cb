"""The process skeleton every role of a run stands on (plant, agent, dso, bridge, recorder).

A role is a small class: ``declare`` says what it publishes and listens to, ``main`` is its loop.
The skeleton owns the rest, once for all roles:

* the Zenoh session (``session.open_session``), opened in ``run`` and closed on every way out;
* the liveliness token ``alive/<role>/<ident>``, declared after ``declare`` (so a peer that sees
  the token finds the role's subscriptions in place) and undeclared before the session closes;
* SIGTERM, SIGINT and SIGHUP (in the main thread) and ``Control("stop")`` on the run's control
  key all set ``self.stop``; ``main`` returns when it sees it;
* a child of ``gridswarm run`` (``$GS_LAUNCHER_PID`` set) watches its launcher: when the launcher
  is gone, even killed by SIGKILL, the role stops as on SIGTERM (Linux: ``PR_SET_PDEATHSIG``;
  elsewhere: a look at the parent pid every second), so nothing is left running and the recorder
  finishes its file;
* one inbox: Zenoh callbacks only enqueue (a callback holds the GIL, so it must be short), and
  ``main`` takes items with ``next``; ``decode`` turns a payload into its message type or counts,
  logs and drops it (a malformed message never reaches a law and never ends a process);
* health events on its own events key ``events/<role>/<ident>``: started, stopped (with the
  role's counters), every malformed message (rate-limited), every warning raised through ``event``;
* a clean end: the "stopped" event goes out express (not batched: a batch still open when the
  session closes is lost, and with it the role's counters); from then on the stop signals are
  ignored (the process is on its way out: a late SIGTERM would only turn its exit status into
  "killed by SIGTERM"); every declared entity is undeclared in reverse order (a live callback
  subscriber would keep the process from exiting).

``run`` returns the process exit status: 0 after a stop or a normal end, 1 when the role ended
because the run cannot go on (``RunError``: its message is the last event and goes to stderr).
"""

from __future__ import annotations

import ctypes
import logging
import os
import queue
import signal
import sys
import threading
import time
from typing import Any, ClassVar, NamedTuple

import zenoh

from gridswarm.bridge import messages as M
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.session import DEFAULT_ENDPOINT, config_file, open_session
from gridswarm.errors import RunError

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
BAD_EVENTS, BAD_EVENT_EVERY = 10, 1000
DROPPED = "dropped "  # event text of a lockstep peer dropped for not answering: "dropped <DG | dso>: why"
LAUNCHER_ENV = "GS_LAUNCHER_PID"  # set by `gridswarm run` for its children
PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(sig: int = signal.SIGTERM) -> bool:
    """Linux: have the kernel send this process ``sig`` when its parent dies (PR_SET_PDEATHSIG;
    also usable as a ``preexec_fn``, it survives exec). False elsewhere."""
    if not sys.platform.startswith("linux"):
        return False
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, sig)
    return True


def watch_launcher(stop: threading.Event) -> None:
    """Set ``stop`` when the launcher that started this process is gone (see the module docstring).
    Called in the main thread, after the stop signals are trapped (the death signal is SIGTERM)."""
    pid = os.environ.get(LAUNCHER_ENV)
    if not pid:
        return
    launcher = int(pid)
    if not die_with_parent():

        def watch() -> None:
            while not stop.wait(1.0):
                if os.getppid() != launcher:
                    stop.set()

        threading.Thread(target=watch, name="launcher-watch", daemon=True).start()
    if os.getppid() != launcher:  # it was gone before the watch began
        stop.set()


class Item(NamedTuple):
    """One inbox entry: what arrived (``tag`` given at ``listen``), on which key, its payload, when
    it was put [s, this process's monotonic clock; ``listen(timed=True)`` only] and when it arrived
    [ns since the epoch]."""

    tag: str
    key: str
    data: Any
    sent_at: float = 0.0
    received_ns: int = 0


def sent_at(sample: zenoh.Sample) -> float:
    """When ``sample`` was put, on this process's monotonic clock [s]: its Zenoh timestamp (the
    publisher's clock: the same one on one machine, synchronised ones across machines), or the
    arrival time if it carries none."""
    now = time.monotonic()
    if sample.timestamp is None:
        return now
    age = time.time() - sample.timestamp.get_time().timestamp()
    return now - min(max(age, 0.0), 1.0)  # a skewed clock can make it late, never early or stale


class Role:
    """Base of the process roles; see the module docstring for what it owns."""

    role: ClassVar[str]  # "plant", "agent", "dso", "bridge", "recorder", "router"
    stop_grace: ClassVar[float] = 0.0  # [wall s] between Control("stop") and the stop (signals: none)

    def __init__(
        self, run: str, endpoint: str = DEFAULT_ENDPOINT, ident: str | None = None, stop: threading.Event | None = None
    ):
        self.keys = Keys(run)
        self.endpoint = endpoint
        self.ident = ident or self.role
        self.name = f"{self.role}/{self.ident}"
        self.stop = stop or threading.Event()
        self.inbox: queue.SimpleQueue[Item] = queue.SimpleQueue()
        self.session: zenoh.Session | None = None
        self.malformed = 0
        self.t = 0.0  # newest sim time this role knows [s]; stamps its events
        self.log = logging.getLogger(f"gridswarm.{self.role}")
        self._declared: list = []
        self._events: zenoh.Publisher | None = None

    # -- what a role declares ------------------------------------------------------------------
    def declare(self) -> None:
        """Declare publishers, subscribers and queryables (called with the session open)."""

    def main(self) -> int:
        """The role's loop; returns the exit status. Must return soon after ``self.stop`` is set."""
        raise NotImplementedError

    @property
    def principal(self) -> str:
        """Its identity in the run's access control (``gridswarm.bridge.access``)."""
        return self.role

    def open(self) -> zenoh.Session:
        """The role's session: a client of the run's router, with its principal's configuration."""
        return open_session(self.endpoint, path=config_file(self.principal))

    def counters(self) -> dict:
        """The role's counters, reported in its "stopped" event."""
        return {"malformed": self.malformed}

    # -- wiring helpers ------------------------------------------------------------------------
    def publisher(self, key: str) -> zenoh.Publisher:
        """A publisher that blocks rather than drops (Zenoh's default drops bursts silently). Not
        express: Zenoh batches what a role puts in a burst (the plant's measurements and clock, the
        bridge's ticks) into one write per link, where express costs a write and a wake-up per
        message (a third more CPU and 1.3 ms more per lockstep period of the default case, with no
        lower latency at these rates: docs/benchmarks.md)."""
        assert self.session is not None
        pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        self._declared.append(pub)
        return pub

    def listen(self, key: str, tag: str, timed: bool = False) -> None:
        """Enqueue every sample on ``key`` as Item(tag, key, payload bytes[, sent_at])."""
        assert self.session is not None
        put = self.inbox.put
        if timed:
            cb = lambda s: put(Item(tag, str(s.key_expr), s.payload.to_bytes(), sent_at(s), time.time_ns()))
        else:
            cb = lambda s: put(Item(tag, str(s.key_expr), s.payload.to_bytes(), 0.0, time.time_ns()))
        self._declared.append(self.session.declare_subscriber(key, cb))

    def listen_alive(self) -> None:
        """Enqueue the run's liveliness changes as Item("alive", "<role>/<ident>", True | False)."""
        assert self.session is not None
        root = len(self.keys.root) + len("/alive/")

        def cb(s: zenoh.Sample) -> None:
            self.inbox.put(Item("alive", str(s.key_expr)[root:], s.kind == zenoh.SampleKind.PUT, 0.0, time.time_ns()))

        self._declared.append(self.session.liveliness().declare_subscriber(self.keys.all_alive, cb, history=True))

    def serve(self, key: str, tag: str) -> None:
        """Enqueue every query on ``key`` as Item(tag, key, query); the loop replies (``reply``)."""
        assert self.session is not None
        self._declared.append(
            self.session.declare_queryable(key, lambda q: self.inbox.put(Item(tag, str(q.key_expr), q)))
        )

    def reply(self, query: zenoh.Query, key: str, msg) -> None:
        query.reply(key, M.encode(msg), encoding=zenoh.Encoding.APPLICATION_JSON)
        query.drop()

    # -- runtime helpers -----------------------------------------------------------------------
    def next(self, timeout: float | None) -> Item | None:
        """The next inbox item, waiting up to ``timeout`` s (None: forever; 0: no wait)."""
        try:
            item = self.inbox.get(timeout=timeout) if timeout else self.inbox.get_nowait()
        except queue.Empty:
            return None
        if item.tag == "bad":
            self.bad(item.data)
            return None
        return item

    def decode(self, item: Item, kind: type):
        """``item``'s payload as a ``kind`` message, or None after counting and logging it."""
        try:
            return M.decode(kind, item.data)
        except M.BadMessage as exc:
            self.bad(f"{item.key}: {exc}")
            return None

    def bad(self, text: str) -> None:
        """A malformed or unexpected message: counted, logged, dropped. The first ``BAD_EVENTS``
        and then every ``BAD_EVENT_EVERY``-th become an event: a flood cannot flood the event log."""
        self.malformed += 1
        if self.malformed <= BAD_EVENTS or self.malformed % BAD_EVENT_EVERY == 0:
            self.event(f"ignored: {text} (#{self.malformed})", "warn")

    def dropped(self, who: str, why: str) -> None:
        """The event that says lockstep has dropped agent ``who`` (or the DSO) for not answering;
        the launcher stops its process and reports it as ended."""
        self.event(f"{DROPPED}{who}: {why}; the run goes on without it", "warn")

    def event(self, text: str, level: str = "info", express: bool = False) -> None:
        getattr(self.log, "warning" if level in ("warn", "error") else "info")("%s: %s", self.name, text)
        if self._events is None:
            return
        payload = M.encode(M.Event(self.t, self.name, text, level))
        if express and self.session is not None:
            key = self.keys.events(self.role, self.ident)
            self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        else:
            self._events.put(payload)

    # -- lifecycle -----------------------------------------------------------------------------
    def run(self) -> int:
        """Open the session, declare, announce liveliness, run ``main``, and always clean up."""
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                signal.signal(sig, lambda *_: self.stop.set())
            watch_launcher(self.stop)
        with self.open() as session:
            self.session = session
            self._events = self.publisher(self.keys.events(self.role, self.ident))
            self._declared.append(session.declare_subscriber(self.keys.control, self._on_control))
            status = 1
            try:
                self.declare()
                token = session.liveliness().declare_token(self.keys.alive(self.role, self.ident))
                self._declared.append(token)
                self.event(f"started (pid {os.getpid()})")
                status = self.main()
            except RunError as exc:
                self.event(f"cannot go on: {exc}", "error")
                print(f"gridswarm {self.role}: error: {exc}", file=sys.stderr)
            finally:
                self.event(f"stopped: {self.counters()}", express=True)
                if threading.current_thread() is threading.main_thread():
                    for sig in STOP_SIGNALS:
                        signal.signal(sig, signal.SIG_IGN)
                    if os.environ.get(LAUNCHER_ENV):  # a launcher that dies now still ends a hung exit
                        die_with_parent(signal.SIGKILL)
                for entity in reversed(self._declared):
                    entity.undeclare()
                self._declared.clear()
                self._events = None
                self.session = None
        return status

    def _on_control(self, sample: zenoh.Sample) -> None:
        try:
            op = M.decode(M.Control, sample.payload.to_bytes()).op
        except M.BadMessage as exc:
            self.inbox.put(Item("bad", str(sample.key_expr), str(exc)))
            return
        if op == "stop":
            if self.stop_grace > 0:
                timer = threading.Timer(self.stop_grace, self.stop.set)
                timer.daemon = True
                timer.start()
            else:
                self.stop.set()
        else:
            self.inbox.put(Item("bad", str(sample.key_expr), f"unknown control op {op!r}"))


def run_together(roles: list[Role]) -> int:
    """Run several roles in one process (e.g. many agents on few cores), each in its own thread
    with its own session, identity and liveliness, so the wire does not change. A stop signal
    stops all of them; the exit status is the worst of theirs."""
    stop = threading.Event()
    for r in roles:
        r.stop = stop
    if threading.current_thread() is threading.main_thread():
        for sig in STOP_SIGNALS:
            signal.signal(sig, lambda *_: stop.set())
        watch_launcher(stop)
    status: dict[str, int] = {}
    threads = [threading.Thread(target=lambda r=r: status.update({r.name: r.run()}), name=r.name) for r in roles]
    for t in threads:
        t.start()
    for t in threads:
        while t.is_alive():  # a timed join keeps the main thread responsive to signals
            t.join(0.2)
    if threading.current_thread() is threading.main_thread():
        for sig in STOP_SIGNALS:  # every role has stopped: the process is on its way out
            signal.signal(sig, signal.SIG_IGN)
    return max(status.values(), default=1)
