"""The recorder process: every message of a run into one MCAP file, and a reader for it.

MCAP layout:

* one channel per Zenoh key (topic = the full key, e.g. ``gs/<run>/plant/meas/DG1``), JSON message
  encoding, with the JSON Schema of the key's type (``Keys.message_type``, ``schema.json_schema``:
  an object schema, every field described with its unit; schema name = type name); keys without a
  type get a schemaless JSON channel;
* channel ``alive``: liveliness changes as :class:`Alive`;
* channel ``bad``: payloads whose sim time cannot be read or indexed (not JSON, a ``t`` that is
  not a number, or one outside ``[0, MAX_T]``: a sim time in ns must fit an unsigned 64-bit
  integer, as older recordings' ``publish_time`` holds it), as :class:`Bad`, counted as
  malformed: no payload can end the recorder;
* times: ``log_time`` = ``publish_time`` = the wall time the publisher put the message [ns since
  the Unix epoch] (its Zenoh timestamp; the time of receipt, to within ``DRAIN_EVERY``, for
  liveliness changes and a sample without one). The sim time is the message's own ``t`` (a
  Delivery's ``t_delivered``). Metadata record ``run``: ``{"run", "clock": CLOCK, "scenario"}``
  (the scenario as named at the start). Older recordings have ``publish_time`` = sim time and
  ``clock`` = ``"publish_time = sim time"``; :func:`sim_time` reads the sim time of both;
* attachment ``scenario.toml`` (media type ``application/toml``): the scenario the run ran, as one
  self-contained TOML text (``extends`` and ``--set`` resolved, CSV tables written in), so that a
  replay needs no other file (``mcap get attachment run.mcap --name scenario.toml`` prints it).

zstd chunks of at most 256 KiB, also closed after 1 s of wall time, each handed to the OS at once:
after a SIGKILL every complete chunk is readable with :func:`read_messages`, and :func:`repair`
writes a finished copy that any MCAP reader opens (``gridswarm replay --repair``). SIGTERM, SIGINT, ``stop`` or
``Control("stop")`` (after a 1 s grace for the last messages) finish the file (summary, footer).
With ``until_end`` (``gridswarm record --until-end``: compose has no launcher to stop it) the
recorder also finishes the file and exits 0 once the run has ended (:class:`RunEnd`).

The recorder is never on a run's critical path, so it does not take its samples one callback at a
time as the other roles do (a thread wake-up and a GIL hand-over per message, the largest cost per
message on a small machine): its loop drains a FIFO subscription every ``DRAIN_EVERY`` s of wall
time, all that came in since at once.
"""

from __future__ import annotations

import json
import logging
import struct
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import zenoh
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from gridswarm.bridge.keys import Keys
from gridswarm.bridge.role import Role
from gridswarm.bridge.schema import json_schema
from gridswarm.errors import RunError

log = logging.getLogger("gridswarm.recorder")

CHUNK_BYTES = 256 * 1024  # uncompressed chunk size limit
FLUSH_EVERY = 1.0  # [wall s] close the open chunk at least this often
STOP_GRACE = 1.0  # [wall s] keep recording after Control("stop"), and after the end of the run
END_WAIT = 10.0  # [wall s] after the plant's end, at most this long for the roles that end with it
DRAIN_EVERY = 0.005  # [wall s] how often the loop takes what has come in
BACKLOG = 1 << 20  # samples the subscription holds between two drains before it holds the senders back
SCENARIO_ATTACHMENT = "scenario.toml"
MAX_T = (2**64 - 1) / 1e9  # [s] the latest sim time kept: as ns, an unsigned 64-bit count (the MCAP times' type)
CLOCK = "log_time = publish_time = wall time of the put; sim time = the message's t"


class Alive(msgspec.Struct, frozen=True):
    """Channel ``alive``: a liveliness token appeared or vanished."""

    key: str
    kind: str


class Bad(msgspec.Struct, frozen=True):
    """Channel ``bad``: a payload the recorder could not index by its sim time."""

    key: str
    error: str
    payload: str


class _Stamp(msgspec.Struct):
    """The sim time of any recorded message [s]: ``t``, or a delivery's ``t_delivered``."""

    t: float | None = None
    t_delivered: float | None = None


_STAMP = msgspec.json.Decoder(_Stamp)


class _Done(msgspec.Struct):
    """Whether a Clock is the last one of a run that reached its end (``Clock.done``)."""

    done: bool = False


_DONE = msgspec.json.Decoder(_Done)


def sim_time(payload: bytes) -> float | None:
    """The sim time [s] of a recorded payload (its ``t``, a Delivery's ``t_delivered``), None for
    a message without one (Tick, Control, liveliness); msgspec.DecodeError if it is not JSON."""
    stamp = _STAMP.decode(payload)
    return stamp.t if stamp.t is not None else stamp.t_delivered


class _Writer:
    """Owns the MCAP writer; called from the writer thread only."""

    def __init__(self, f, keys: Keys, scenario: str = "", scenario_toml: str = ""):
        self.keys, self.f = keys, f
        self.w = Writer(f, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self.w.start(profile="", library="gridswarm recorder")
        self.w.add_metadata("run", {"run": keys.run, "clock": CLOCK, "scenario": scenario})
        if scenario_toml:  # before the first chunk: a file cut short by SIGKILL keeps it
            now = time.time_ns()
            self.w.add_attachment(now, now, SCENARIO_ATTACHMENT, "application/toml", scenario_toml.encode())
        self.schemas: dict[type, int] = {}
        self.channels: dict[str, int] = {}
        self.seq: dict[int, int] = {}
        self.count = 0

    def channel(self, topic: str, typ: type | None) -> int:
        """The channel of ``topic``, registered (with the schema of ``typ``) the first time."""
        ch = self.channels.get(topic)
        if ch is None:
            sid = 0
            if typ is not None:
                sid = self.schemas.get(typ)
                if sid is None:
                    sid = self.schemas[typ] = self.w.register_schema(
                        typ.__name__, SchemaEncoding.JSONSchema, json.dumps(json_schema(typ)).encode()
                    )
            ch = self.channels[topic] = self.w.register_channel(topic, MessageEncoding.JSON, sid)
        return ch

    def add(self, ch: int, data: bytes, put_ns: int) -> None:
        seq = self.seq[ch] = self.seq.get(ch, -1) + 1
        self.w.add_message(ch, log_time=put_ns, publish_time=put_ns, data=data, sequence=seq)
        self.f.flush()  # a chunk the writer just closed goes to the OS now (no syscall otherwise)
        self.count += 1

    def sample(self, key: str, payload: bytes, put_ns: int) -> str | None:
        """Record one payload put at wall time ``put_ns``; why it went to the ``bad`` channel
        instead, or None."""
        ch = self.channels.get(key)  # per message: the key's channel, its type looked up once
        if ch is None:
            ch = self.channel(key, self.keys.message_type(key))
        try:  # only the sim time is read here: the roles that use a message validate all of it
            t = sim_time(payload)
        except msgspec.DecodeError as exc:
            return self.bad(key, str(exc), payload, put_ns)
        if t is not None and not 0.0 <= t <= MAX_T:  # also NaN; a sender may put any number
            return self.bad(key, f"sim time {t!r} s outside [0, {MAX_T:.4g}]", payload, put_ns)
        self.add(ch, payload, put_ns)
        return None

    def bad(self, key: str, error: str, payload: bytes, wall_ns: int) -> str:
        bad = Bad(key, error, payload.decode("utf-8", "replace"))
        self.add(self.channel("bad", Bad), msgspec.json.encode(bad), wall_ns)
        return error

    def alive(self, key: str, kind: str, wall_ns: int) -> None:
        self.add(self.channel("alive", Alive), msgspec.json.encode(Alive(key, kind)), wall_ns)


class RunEnd:
    """When a recorder that ends by itself stops (``until_end``): from the plant's Clocks and the
    run's liveliness, as the recorder sees them.

    The run has ended when the plant's last Clock said ``done`` (the run reached its end: the
    signal the other processes take too, plant/role.py) and the plant's liveliness token has gone
    (in either order: data and liveliness travel apart). Then every role still in the run but the
    recorder and the router (the bridge, the agents, the DSO: they stop when the plant leaves) has
    up to END_WAIT s to leave too, so that their "stopped" events are in the file; the recorder
    stops STOP_GRACE s after that, for the last messages. A plant that is slow changes nothing; one
    that leaves without a ``done`` Clock (stopped, failed, killed, or restarting) ends nothing: the
    recorder goes on, and records a plant that comes back, until a signal or Control("stop")."""

    STAYS = frozenset({"recorder/recorder", "router/router"})  # tokens that outlive the roles

    def __init__(self) -> None:
        self.alive: set[str] = set()  # "<role>/<ident>" of every token in the run now
        self.done = False
        self.plant_gone_at: float | None = None  # [monotonic s] when done and without a plant
        self.stop_at: float | None = None  # [monotonic s]

    def clock(self, payload: bytes) -> None:
        try:
            self.done |= _DONE.decode(payload).done
        except msgspec.DecodeError:  # no Clock: no end (a payload that is not JSON is recorded as bad)
            pass

    def token(self, who: str, up: bool) -> None:
        (self.alive.add if up else self.alive.discard)(who)

    def over(self, now: float) -> bool:
        """Whether the recorder should stop now (``now``: monotonic [s])."""
        if self.stop_at is None and self.done and "plant/plant" not in self.alive:
            if self.plant_gone_at is None:
                self.plant_gone_at = now
            if not self.alive - self.STAYS or now - self.plant_gone_at >= END_WAIT:
                self.stop_at = now + STOP_GRACE
        return self.stop_at is not None and now >= self.stop_at


class RecorderRole(Role):
    """Records run ``run`` into the MCAP file ``path`` until a stop (Control("stop") after a grace
    of STOP_GRACE s for the last messages; a signal at once; with ``until_end`` also the end of the
    run, :class:`RunEnd`); the file is finished on every way out. ``scenario`` names the run's
    scenario, ``scenario_toml`` is its resolved text (both optional)."""

    role = "recorder"
    stop_grace = STOP_GRACE

    def __init__(
        self,
        run: str,
        endpoint: str,
        path: Path,
        scenario: str = "",
        scenario_toml: str = "",
        until_end: bool = False,
        **kw,
    ):
        super().__init__(run, endpoint, "recorder", **kw)
        self.path, self.scenario, self.scenario_toml = Path(path), scenario, scenario_toml
        self.writer: _Writer | None = None
        self.end = RunEnd() if until_end else None

    def declare(self) -> None:
        assert self.session is not None
        self.samples = self.session.declare_subscriber(self.keys.everything, zenoh.handlers.FifoChannel(BACKLOG))
        self._declared.append(self.samples)
        self.listen_alive()

    def counters(self) -> dict:
        return dict(messages=self.writer.count if self.writer else 0, malformed=self.malformed)

    def main(self) -> int:
        try:
            f = open(self.path, "xb")  # a recording is never overwritten
        except OSError as exc:
            raise RunError(f"cannot write the recording {self.path}: {exc.strerror}") from None
        with f:
            w = self.writer = _Writer(f, self.keys, self.scenario, self.scenario_toml)
            last_flush = time.monotonic()
            try:
                while True:
                    stopping = self.stop.is_set()  # after a stop: only what has come in already
                    if not self.drain(w) and not stopping:
                        time.sleep(DRAIN_EVERY)
                    while (item := self.next(0)) is not None:  # liveliness changes
                        kind = "put" if item.data else "delete"
                        w.alive(f"{self.keys.root}/alive/{item.key}", kind, item.received_ns)
                        if self.end is not None:
                            self.end.token(item.key, item.data)
                    if stopping:
                        break
                    if self.end is not None and self.end.over(time.monotonic()):
                        self.event("the run has ended: the recording is complete")
                        self.stop.set()
                    if time.monotonic() - last_flush >= FLUSH_EVERY:
                        w.w.flush()
                        last_flush = time.monotonic()
            finally:
                w.w.finish()
        self.log.info("recorder wrote %d messages to %s", w.count, self.path)
        return 0

    def drain(self, w: _Writer) -> int:
        """Write every sample that has come in, stamped with its publisher's wall time (this
        drain's for one without a timestamp); how many there were."""
        now, n = time.time_ns(), 0
        while (s := self.samples.try_recv()) is not None:
            key = str(s.key_expr)
            put_ns = now if s.timestamp is None else s.timestamp.get_time_as_ntp64().as_nanos()
            payload = s.payload.to_bytes()
            if (error := w.sample(key, payload, put_ns)) is not None:
                self.bad(f"{key}: {error}")
            elif self.end is not None and key == self.keys.clock:
                self.end.clock(payload)
            n += 1
        return n


def complete_records(f, path: Path) -> Iterator:
    """The records of the open MCAP file ``f`` in file order, up to the first incomplete one (a
    file cut short by SIGKILL: no summary, no footer, a partial last chunk), where it stops quietly."""
    records = StreamReader(f, validate_crcs=False).records
    while True:
        try:
            yield next(records)
        except StopIteration:
            return
        except (McapError, zstandard.ZstdError, struct.error, EOFError) as exc:
            log.info("%s ends in an incomplete record (%s): stopped there", path, exc)
            return


def read_messages(path: Path) -> Iterator[tuple[str, int, int, dict]]:
    """(topic, log_time [ns], publish_time [ns], decoded JSON) of every message in file order.

    Reads sequentially, so it works on a finished file and on one cut short by SIGKILL (no
    summary, no footer, a partial last chunk): it stops quietly at the first incomplete record."""
    topics: dict[int, str] = {}
    with open(path, "rb") as f:
        for rec in complete_records(f, path):
            if isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                yield topics[rec.channel_id], rec.log_time, rec.publish_time, json.loads(rec.data)


def repair(path: Path, out: Path | None = None) -> tuple[Path, int]:
    """A finished copy of the recording ``path`` cut short (recorder killed: no summary, no footer,
    which the seeking readers need): every complete record up to the cut, with a summary and a
    footer, in ``out`` (default ``<stem>.repaired.mcap`` beside it; never overwritten). Returns the
    copy's path and how many messages it holds."""
    out = Path(out) if out else path.with_name(f"{path.stem}.repaired.mcap")
    try:
        f = open(out, "xb")
    except OSError as exc:
        raise RunError(f"cannot write the repaired recording {out}: {exc.strerror}") from None
    schemas, channels, n = {0: 0}, {}, 0
    with open(path, "rb") as src, f:
        w = Writer(f, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        w.start(profile="", library="gridswarm recorder (repaired)")
        for rec in complete_records(src, path):
            if isinstance(rec, Schema):
                schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                channels[rec.id] = w.register_channel(
                    rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0), rec.metadata
                )
            elif isinstance(rec, Message) and rec.channel_id in channels:
                w.add_message(channels[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                n += 1
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, rec.metadata)
        w.finish()
    return out, n
