"""The recorder process: every message of a run into one MCAP file, and a reader for it.

MCAP layout:

* one channel per Zenoh key (topic = the full key, e.g. ``gs/<run>/plant/meas/DG1``), JSON message
  encoding, with the JSON Schema of the key's type (``Keys.message_type``, ``messages.json_schema``;
  schema name = type name); keys without a type get a schemaless JSON channel;
* channel ``alive``: liveliness changes as JSON ``{"key": ..., "kind": "put" | "delete"}``;
* channel ``bad``: payloads that do not decode to their key's type, as JSON
  ``{"key", "error", "payload"}`` (payload as UTF-8 text, undecodable bytes replaced);
* times: ``log_time`` = wall time of receipt [ns since the epoch, to within ``DRAIN_EVERY``];
  ``publish_time`` = sim time [ns] from the message's ``t`` (a Delivery's ``t_delivered``) when it
  has one, else the wall time (Tick, Control, liveliness). Metadata record ``run``:
  ``{"run", "clock": "publish_time = sim time", "log_time": "wall time"}``.

zstd chunks of at most 256 KiB, also closed after 1 s of wall time, each handed to the OS at once:
after a SIGKILL every complete chunk is readable with :func:`read_messages`. SIGTERM, SIGINT, ``stop`` or
``Control("stop")`` (after a 1 s grace for the last messages) finish the file (summary, footer).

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
from gridswarm.bridge import messages as M
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.role import Role
from mcap.exceptions import McapError
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from gridswarm.errors import RunError

log = logging.getLogger("gridswarm.recorder")

CHUNK_BYTES = 256 * 1024  # uncompressed chunk size limit
FLUSH_EVERY = 1.0  # [wall s] close the open chunk at least this often
STOP_GRACE = 1.0  # [wall s] keep recording after Control("stop")
DRAIN_EVERY = 0.005  # [wall s] how often the loop takes what has come in
BACKLOG = 1 << 20  # samples the subscription holds between two drains before it holds the senders back


class _Stamp(msgspec.Struct):
    """The sim time of any recorded message [s]: ``t``, or a delivery's ``t_delivered``."""

    t: float | None = None
    t_delivered: float | None = None


_STAMP = msgspec.json.Decoder(_Stamp)


class _Writer:
    """Owns the MCAP writer; called from the writer thread only."""

    def __init__(self, f, keys: Keys, scenario: str = ""):
        self.keys, self.f = keys, f
        self.w = Writer(f, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self.w.start(profile="", library="gridswarm recorder")
        self.w.add_metadata(
            "run", {"run": keys.run, "clock": "publish_time = sim time", "log_time": "wall time", "scenario": scenario}
        )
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
                        typ.__name__, SchemaEncoding.JSONSchema, json.dumps(M.json_schema(typ)).encode()
                    )
            ch = self.channels[topic] = self.w.register_channel(topic, MessageEncoding.JSON, sid)
        return ch

    def add(self, ch: int, data: bytes, log_ns: int, pub_ns: int) -> None:
        seq = self.seq[ch] = self.seq.get(ch, -1) + 1
        self.w.add_message(ch, log_time=log_ns, publish_time=pub_ns, data=data, sequence=seq)
        self.f.flush()  # a chunk the writer just closed goes to the OS now (no syscall otherwise)
        self.count += 1

    def sample(self, key: str, payload: bytes, wall_ns: int) -> None:
        ch = self.channels.get(key)  # per message: the key's channel, its type looked up once
        if ch is None:
            ch = self.channel(key, self.keys.message_type(key))
        try:  # only the sim time is read here: the roles that use a message validate all of it
            stamp = _STAMP.decode(payload)
        except msgspec.DecodeError as exc:
            bad = {"key": key, "error": str(exc), "payload": payload.decode("utf-8", "replace")}
            return self.add(self.channel("bad", None), json.dumps(bad).encode(), wall_ns, wall_ns)
        t = stamp.t if stamp.t is not None else stamp.t_delivered
        self.add(ch, payload, wall_ns, wall_ns if t is None else round(t * 1e9))

    def alive(self, key: str, kind: str, wall_ns: int) -> None:
        self.add(self.channel("alive", None), json.dumps({"key": key, "kind": kind}).encode(), wall_ns, wall_ns)


class RecorderRole(Role):
    """Records run ``run`` into the MCAP file ``path`` until a stop (Control("stop") after a grace
    of STOP_GRACE s for the last messages; a signal at once); the file is finished on every way out."""

    role = "recorder"
    stop_grace = STOP_GRACE

    def __init__(self, run: str, endpoint: str, path: Path, scenario: str = "", **kw):
        super().__init__(run, endpoint, "recorder", **kw)
        self.path, self.scenario = Path(path), scenario
        self.writer: _Writer | None = None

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
            w = self.writer = _Writer(f, self.keys, self.scenario)
            last_flush = time.monotonic()
            try:
                while True:
                    stopping = self.stop.is_set()  # after a stop: only what has come in already
                    if not self.drain(w) and not stopping:
                        time.sleep(DRAIN_EVERY)
                    while (item := self.next(0)) is not None:  # liveliness changes
                        kind = "put" if item.data else "delete"
                        w.alive(f"{self.keys.root}/alive/{item.key}", kind, item.received_ns)
                    if stopping:
                        break
                    if time.monotonic() - last_flush >= FLUSH_EVERY:
                        w.w.flush()
                        last_flush = time.monotonic()
            finally:
                w.w.finish()
        self.log.info("recorder wrote %d messages to %s", w.count, self.path)
        return 0

    def drain(self, w: _Writer) -> int:
        """Write every sample that has come in; how many there were (stamped with this drain's wall time)."""
        now, n = time.time_ns(), 0
        while (s := self.samples.try_recv()) is not None:
            w.sample(str(s.key_expr), s.payload.to_bytes(), now)
            n += 1
        return n


def read_messages(path: Path) -> Iterator[tuple[str, int, int, dict]]:
    """(topic, log_time [ns], publish_time [ns], decoded JSON) of every message in file order.

    Reads sequentially, so it works on a finished file and on one cut short by SIGKILL (no
    summary, no footer, a partial last chunk): it stops quietly at the first incomplete record."""
    topics: dict[int, str] = {}
    with open(path, "rb") as f:
        records = StreamReader(f, validate_crcs=False).records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                return
            except (McapError, zstandard.ZstdError, struct.error, EOFError) as exc:
                log.info("%s ends in an incomplete record (%s): stopped there", path, exc)
                return
            if isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                yield topics[rec.channel_id], rec.log_time, rec.publish_time, json.loads(rec.data)
