"""The recorder process: every message of a run into one MCAP file, and a reader for it.

MCAP layout:

* one channel per Zenoh key (topic = the full key, e.g. ``gs/<run>/plant/meas/DG1``), JSON message
  encoding, with the JSON Schema of the key's type (``Keys.message_type``, ``messages.json_schema``;
  schema name = type name); keys without a type get a schemaless JSON channel;
* channel ``alive``: liveliness changes as JSON ``{"key": ..., "kind": "put" | "delete"}``;
* channel ``bad``: payloads that do not decode to their key's type, as JSON
  ``{"key", "error", "payload"}`` (payload as UTF-8 text, undecodable bytes replaced);
* times: ``log_time`` = wall time of receipt [ns since the epoch]; ``publish_time`` = sim time
  [ns] from the message's ``t`` (a Delivery's ``t_delivered``) when it has one, else the wall
  time (Tick, Control, liveliness). Metadata record ``run``:
  ``{"run", "clock": "publish_time = sim time", "log_time": "wall time"}``.

zstd chunks of at most 256 KiB, also closed after 1 s of wall time, each handed to the OS at once:
after a SIGKILL every complete chunk is readable with :func:`read_messages`. SIGTERM, SIGINT, ``stop`` or
``Control("stop")`` (after a 1 s grace for the last messages) finish the file (summary, footer).
Zenoh callbacks only enqueue; one writer thread does the decoding and writing (GIL, notes pitfall 4).
"""

from __future__ import annotations

import argparse
import json
import struct
import logging
import queue
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import zenoh
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from gridswarm.bridge import messages as M
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.session import DEFAULT_ENDPOINT, open_session

log = logging.getLogger("gridswarm.recorder")

CHUNK_BYTES = 256 * 1024  # uncompressed chunk size limit
FLUSH_EVERY = 1.0  # [wall s] close the open chunk at least this often
STOP_GRACE = 1.0  # [wall s] keep recording after Control("stop")


class _Writer:
    """Owns the MCAP writer; called from the writer thread only."""

    def __init__(self, f, keys: Keys):
        self.keys, self.f = keys, f
        self.w = Writer(f, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self.w.start(profile="", library="gridswarm recorder")
        self.w.add_metadata("run", {"run": keys.run, "clock": "publish_time = sim time", "log_time": "wall time"})
        self.schemas: dict[type, int] = {}
        self.channels: dict[str, int] = {}
        self.seq: dict[int, int] = {}
        self.count = 0

    def channel(self, topic: str, typ: type | None) -> int:
        ch = self.channels.get(topic)
        if ch is None:
            sid = 0
            if typ is not None:
                sid = self.schemas.get(typ)
                if sid is None:
                    sid = self.schemas[typ] = self.w.register_schema(
                        typ.__name__, SchemaEncoding.JSONSchema, json.dumps(M.json_schema(typ)).encode())
            ch = self.channels[topic] = self.w.register_channel(topic, MessageEncoding.JSON, sid)
        return ch

    def add(self, topic: str, typ: type | None, data: bytes, log_ns: int, pub_ns: int) -> None:
        ch = self.channel(topic, typ)
        seq = self.seq[ch] = self.seq.get(ch, -1) + 1
        self.w.add_message(ch, log_time=log_ns, publish_time=pub_ns, data=data, sequence=seq)
        self.f.flush()  # a chunk the writer just closed goes to the OS now (no syscall otherwise)
        self.count += 1

    def sample(self, key: str, payload: bytes, wall_ns: int) -> None:
        typ = self.keys.message_type(key)
        try:
            obj = M.decode(typ, payload) if typ else msgspec.json.decode(payload)
        except (M.BadMessage, msgspec.DecodeError) as exc:
            bad = {"key": key, "error": str(exc), "payload": payload.decode("utf-8", "replace")}
            return self.add("bad", None, json.dumps(bad).encode(), wall_ns, wall_ns)
        t = obj.get("t") if isinstance(obj, dict) else getattr(obj, "t", getattr(obj, "t_delivered", None))
        pub_ns = round(t * 1e9) if isinstance(t, (int, float)) and not isinstance(t, bool) else wall_ns
        self.add(key, typ, payload, wall_ns, pub_ns)

    def alive(self, key: str, kind: str, wall_ns: int) -> None:
        self.add("alive", None, json.dumps({"key": key, "kind": kind}).encode(), wall_ns, wall_ns)


def _drain(inbox: queue.SimpleQueue, w: _Writer) -> None:
    """Writer thread: write queued items until the None sentinel, closing a chunk every FLUSH_EVERY s."""
    last_flush = time.monotonic()
    while True:
        try:
            item = inbox.get(timeout=FLUSH_EVERY)
        except queue.Empty:
            item = ()
        if item is None:
            return
        if item:
            getattr(w, item[0])(*item[1:])
        if time.monotonic() - last_flush >= FLUSH_EVERY:
            w.w.flush()
            last_flush = time.monotonic()


def _is_stop(payload: bytes) -> bool:
    try:
        return M.decode(M.Control, payload).op == "stop"
    except M.BadMessage:
        return False


def run_recorder(run: str, endpoint: str, path: Path, stop: threading.Event | None = None) -> int:
    """Record run ``run`` into ``path`` until SIGTERM/SIGINT (main thread only), ``stop`` or
    Control("stop"); returns the number of messages written."""
    keys, stop = Keys(run), stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    inbox: queue.SimpleQueue = queue.SimpleQueue()

    def on_sample(s: zenoh.Sample) -> None:
        key = str(s.key_expr)
        inbox.put(("sample", key, s.payload.to_bytes(), time.time_ns()))
        if key == keys.control and _is_stop(s.payload.to_bytes()):
            timer = threading.Timer(STOP_GRACE, stop.set)
            timer.daemon = True
            timer.start()

    def on_alive(s: zenoh.Sample) -> None:
        kind = "put" if s.kind == zenoh.SampleKind.PUT else "delete"
        inbox.put(("alive", str(s.key_expr), kind, time.time_ns()))

    with open(path, "wb") as f:
        w = _Writer(f, keys)
        writer = threading.Thread(target=_drain, args=(inbox, w), name="mcap-writer")
        writer.start()
        try:
            with open_session(endpoint) as session:
                subs = [session.declare_subscriber(keys.everything, on_sample),
                        session.liveliness().declare_subscriber(keys.all_alive, on_alive, history=True)]
                token = session.liveliness().declare_token(keys.alive("recorder", "recorder"))
                log.info("recorder of run %r ready, writing %s", run, path)
                while not stop.wait(0.1):
                    pass
                token.undeclare()
                for s in subs:
                    s.undeclare()
        finally:
            inbox.put(None)
            writer.join()
            w.w.finish()
    log.info("recorder wrote %d messages to %s", w.count, path)
    return w.count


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bridge.recorder", description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="run name (key prefix gs/<run>/)")
    ap.add_argument("--endpoint", default=DEFAULT_ENDPOINT, help="Zenoh router endpoint")
    ap.add_argument("--out", required=True, type=Path, help="MCAP file to write")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s recorder %(levelname)s %(message)s", stream=sys.stderr)
    run_recorder(args.run, args.endpoint, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
