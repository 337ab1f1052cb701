"""`dronestab record`: every message on `dronestab/<id>/**` (or `dronestab/**`) into an MCAP file, as it arrived.

Threads: Zenoh's callback thread(s) run `Recorder.on_sample`, which only stamps the receipt time and appends
(payload bytes, key, receipt ns) to an unbounded `queue.SimpleQueue` — it never blocks the bus and never drops. One
writer thread owns the `McapSink` (the mcap `Writer`): it registers schemas and channels on first sight of a key,
adds messages, and closes the current chunk when it passes `chunk_size_b` or at least every `flush_period_s`, then
flushes the file, so a recorder killed by a crash leaves a file readable up to the last flush
(`services.recorder.replay.RecordingReader` reads it without footer or summary). The main thread prints progress
once per second and, on SIGINT/SIGTERM or `--duration`, stops the subscription, lets the writer drain the queue and
writes the summary and footer. Received and written counts are printed at the end; they must be equal.

The file format is described in `services/recorder/__init__.py`.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Final, Literal, TextIO

import msgspec
import zenoh
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from dronestab.bus import BusError, BusOptions, make_config
from schemas import topics
from schemas.base import Message
from schemas.export import schema_of
from services.recorder import MESSAGE_ENCODING, METADATA_NAME, SCHEMA_ENCODING, split_key, topic_matches

log = logging.getLogger(__name__)

SERVICE_NAME: Final = "recorder"
CHUNK_SIZE_B: Final = 64 * 1024  # [B] a chunk closes once its uncompressed records pass this size
FLUSH_PERIOD_S: Final = 0.5  # [s] the open chunk is closed and the file flushed at least this often
PROGRESS_PERIOD_S: Final = 1.0  # [s] between progress lines

_COMPRESSION: Final = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


@dataclass(frozen=True)
class RecorderConfig:
    """What to record and how. Tunables with units and ranges; validated on construction."""

    path: Path
    drone_id: str | None = topics.DEFAULT_DRONE_ID  # None: every drone (`dronestab/**`)
    only: tuple[str, ...] = ()  # fnmatch patterns on the relative topic (`link/*`); empty: everything
    duration_s: float | None = None  # [s] > 0: stop after this long; None: until SIGINT/SIGTERM
    chunk_size_b: int = CHUNK_SIZE_B  # [B] 1 KiB - 64 MiB
    flush_period_s: float = FLUSH_PERIOD_S  # [s] 0.05 - 10: at most this much is lost when the recorder dies
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    progress_period_s: float = PROGRESS_PERIOD_S  # [s] 0.1 - 60

    def __post_init__(self) -> None:
        if not self.path.parent.is_dir():
            raise ValueError(f"cannot record to {self.path}: folder {self.path.parent} does not exist")
        if self.path.is_dir():
            raise ValueError(f"cannot record to {self.path}: it is a folder")
        if self.drone_id is not None:
            topics.validate_drone_id(self.drone_id)
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"duration must be > 0 s, got {self.duration_s}")
        if not 1024 <= self.chunk_size_b <= 64 * 1024 * 1024:
            raise ValueError(f"chunk size must be in [1 KiB, 64 MiB], got {self.chunk_size_b} B")
        if not 0.05 <= self.flush_period_s <= 10.0:
            raise ValueError(f"flush period must be in [0.05, 10] s, got {self.flush_period_s}")
        if self.compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {', '.join(_COMPRESSION)}, got {self.compression!r}")
        if not 0.1 <= self.progress_period_s <= 60.0:
            raise ValueError(f"progress period must be in [0.1, 60] s, got {self.progress_period_s}")

    @property
    def key_expr(self) -> str:
        """The Zenoh key expression subscribed to."""
        return f"{topics.PREFIX}/{self.drone_id}/**" if self.drone_id else f"{topics.PREFIX}/**"


class _Stamp(msgspec.Struct):
    """Only `t_pub_ns` of any dronestab message; every other field is skipped without being decoded."""

    t_pub_ns: int = 0


_stamp_decoder: Final = msgspec.msgpack.Decoder(_Stamp)


def publish_time_ns(payload: bytes, default_ns: int) -> int:
    """The payload's `t_pub_ns` if it decodes as a dronestab message and is set, else `default_ns`."""
    try:
        t_pub: int = _stamp_decoder.decode(payload).t_pub_ns
    except (msgspec.DecodeError, msgspec.ValidationError):
        return default_ns
    return t_pub if t_pub > 0 else default_ns


def message_type_of(key: str) -> type[Message] | None:
    """The message type carried on a full key, if its relative topic is in `schemas.topics.TOPICS`."""
    parts = split_key(key)
    return topics.TOPICS.get(parts[1]) if parts else None


class McapSink:
    """The MCAP side of the recorder: one schema per message type, one channel per key, the flush policy.

    Used by one thread only (the writer thread). `stream` stays open after `finish()`; the caller closes it.
    """

    def __init__(
        self,
        stream: IO[bytes],
        *,
        chunk_size_b: int = CHUNK_SIZE_B,
        compression: Literal["zstd", "lz4", "none"] = "zstd",
        flush_period_s: float = FLUSH_PERIOD_S,
        metadata: dict[str, str] | None = None,
    ) -> None:
        self._stream = stream
        self._writer = Writer(stream, chunk_size=chunk_size_b, compression=_COMPRESSION[compression])
        self._writer.start(profile="", library=f"dronestab-recorder; {LIBRARY_IDENTIFIER}")
        if metadata:
            self._writer.add_metadata(METADATA_NAME, metadata)
        self._flush_period_s = flush_period_s
        self._schema_ids: dict[type[Message], int] = {}
        self._channel_ids: dict[str, int] = {}
        self._sequence: Counter[int] = Counter()
        self._last_flush = time.monotonic()
        self._dirty = False
        self.messages = 0  # written so far
        self.payload_bytes = 0  # [B] message payloads written so far
        self.file_bytes = 0  # [B] file size at the last flush

    def channel_id(self, key: str) -> int:
        """The channel of a key, registered (with its schema, if the topic is known) on first use."""
        cid = self._channel_ids.get(key)
        if cid is not None:
            return cid
        msg_type = message_type_of(key)
        schema_id = 0
        if msg_type is not None:
            schema_id = self._schema_ids.get(msg_type, 0)
            if not schema_id:
                data = json.dumps(schema_of(msg_type), sort_keys=True).encode()
                schema_id = self._writer.register_schema(name=msg_type.__name__, encoding=SCHEMA_ENCODING, data=data)
                self._schema_ids[msg_type] = schema_id
        parts = split_key(key)
        meta = {"drone_id": parts[0], "relative_topic": parts[1]} if parts else {}
        cid = self._writer.register_channel(
            topic=key, message_encoding=MESSAGE_ENCODING, schema_id=schema_id, metadata=meta
        )
        self._channel_ids[key] = cid
        return cid

    def write(self, key: str, payload: bytes, receipt_ns: int) -> None:
        """Add one message: log_time = receipt, publish_time = its `t_pub_ns` (else receipt), payload as is."""
        cid = self.channel_id(key)
        self._sequence[cid] += 1
        self._writer.add_message(
            channel_id=cid,
            log_time=receipt_ns,
            data=payload,
            publish_time=publish_time_ns(payload, receipt_ns),
            sequence=self._sequence[cid],
        )
        self.messages += 1
        self.payload_bytes += len(payload)
        self._dirty = True

    def maybe_flush(self, now_monotonic_s: float) -> None:
        """Close the open chunk and flush the file if it is older than the flush period."""
        if self._dirty and now_monotonic_s - self._last_flush >= self._flush_period_s:
            self.flush()

    def flush(self) -> None:
        self._writer.flush()  # closes the chunk in progress and flushes the stream
        self._last_flush = time.monotonic()
        self._dirty = False
        self.file_bytes = self._stream.tell()

    def finish(self) -> None:
        """Write the last chunk, the summary and the footer."""
        self._writer.finish()
        self._stream.flush()
        self.file_bytes = self._stream.tell()


_STOP: Final = None  # the queue's end-of-recording sentinel


class Recorder:
    """The queue between Zenoh's callback and the writer thread, and the received/written counts."""

    def __init__(self, sink: McapSink, only: tuple[str, ...] = (), flush_period_s: float = FLUSH_PERIOD_S) -> None:
        self._sink = sink
        self._only = only
        self._flush_period_s = flush_period_s
        self._queue: queue.SimpleQueue[tuple[bytes, str, int] | None] = queue.SimpleQueue()
        self._accept: dict[str, bool] = {}  # key -> recorded? (the --only filter, cached per key)
        self._lock = threading.Lock()  # guards the counters below, written by Zenoh's threads
        self._received = 0
        self._ignored = 0
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self.error: BaseException | None = None  # set if the writer thread failed

    # --- Zenoh's threads -----------------------------------------------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: stamp, enqueue, return. Never blocks, never drops."""
        receipt_ns = time.time_ns()
        if sample.kind != zenoh.SampleKind.PUT:
            with self._lock:
                self._ignored += 1
            return
        self.offer(str(sample.key_expr), sample.payload.to_bytes(), receipt_ns)

    def offer(self, key: str, payload: bytes, receipt_ns: int) -> None:
        """Enqueue one received message (the bus-free half of `on_sample`)."""
        accept = self._accept.get(key)
        if accept is None:
            parts = split_key(key)
            accept = self._accept[key] = topic_matches(parts[1] if parts else key, self._only)
        with self._lock:
            if not accept:
                self._ignored += 1
                return
            self._received += 1
        self._queue.put((payload, key, receipt_ns))

    # --- counters (any thread) -----------------------------------------------------------------------------
    @property
    def received(self) -> int:
        """Messages accepted from the bus (after the --only filter)."""
        return self._received

    @property
    def ignored(self) -> int:
        """Samples not recorded on purpose: filtered out by --only, or deletes."""
        return self._ignored

    @property
    def written(self) -> int:
        return self._sink.messages

    @property
    def backlog(self) -> int:
        """Messages received but not yet written."""
        return self._queue.qsize()

    @property
    def sink(self) -> McapSink:
        return self._sink

    # --- the writer thread ---------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        """Write everything still queued, finish the file, join the writer thread. Call after unsubscribing."""
        self._queue.put(_STOP)
        self._thread.join()

    def _run(self) -> None:
        sink = self._sink
        try:
            while True:
                try:
                    item = self._queue.get(timeout=self._flush_period_s)
                except queue.Empty:
                    sink.maybe_flush(time.monotonic())
                    continue
                if item is _STOP:
                    break
                payload, key, receipt_ns = item
                sink.write(key, payload, receipt_ns)
                sink.maybe_flush(time.monotonic())
            sink.finish()
        except BaseException as exc:  # disk full, closed file: reported by the main thread, never silent
            log.exception("recorder writer thread failed")
            self.error = exc


def run_record(cfg: RecorderConfig, opts: BusOptions, stop: threading.Event, out: TextIO) -> int:
    """Record until `stop` is set or the duration ends; 0 if every received message was written."""
    token_drone = cfg.drone_id or topics.DEFAULT_DRONE_ID
    stream = open(cfg.path, "wb")  # noqa: SIM115 - closed below, after the writer thread is done with it
    try:
        sink = McapSink(
            stream,
            chunk_size_b=cfg.chunk_size_b,
            compression=cfg.compression,
            flush_period_s=cfg.flush_period_s,
            metadata={"key_expr": cfg.key_expr, "drone_id": cfg.drone_id or "*", "only": " ".join(cfg.only),
                      "started_ns": str(time.time_ns())},
        )  # fmt: skip
        sink.flush()
        recorder = Recorder(sink, cfg.only, cfg.flush_period_s)
        recorder.start()
        try:
            session = zenoh.open(make_config(opts))
        except Exception as exc:  # zenoh raises its own ZError
            recorder.close()
            raise BusError(f"cannot open the Zenoh session ({opts}): {exc}") from exc
        try:
            sub = session.declare_subscriber(cfg.key_expr, recorder.on_sample)
            # Declared after the subscriber: whoever sees this token knows the subscription reached the router.
            token = session.liveliness().declare_token(topics.alive_key(token_drone, SERVICE_NAME))
            print(f"recording {cfg.key_expr} to {cfg.path} (SIGINT/SIGTERM to stop)", file=out, flush=True)
            _progress_loop(cfg, recorder, stop, out)
            sub.undeclare()
            token.undeclare()
        finally:
            session.close()
            recorder.close()
    finally:
        stream.close()
    sink = recorder.sink
    print(
        f"recorder: received {recorder.received} messages, written {recorder.written} "
        f"({sink.payload_bytes / 1e6:.1f} MB of payload, file {sink.file_bytes / 1e6:.1f} MB) to {cfg.path}"
        + (f"; ignored {recorder.ignored} (--only filter, deletes)" if recorder.ignored else ""),
        file=out,
        flush=True,
    )
    if recorder.error is not None:
        print(f"recorder: FAILED while writing: {recorder.error}", file=out, flush=True)
        return 1
    if recorder.received != recorder.written:
        print(f"recorder: LOST {recorder.received - recorder.written} messages", file=out, flush=True)
        return 1
    return 0


def _progress_loop(cfg: RecorderConfig, recorder: Recorder, stop: threading.Event, out: TextIO) -> None:
    """Once per progress period: messages/s, MB written, backlog; returns on stop, duration or writer failure."""
    t0 = time.monotonic()
    deadline = t0 + cfg.duration_s if cfg.duration_s is not None else float("inf")
    last_t, last_written = t0, 0
    while True:
        now = time.monotonic()
        if now >= deadline or recorder.error is not None:
            return
        if stop.wait(min(cfg.progress_period_s, deadline - now)):
            return
        now = time.monotonic()
        written = recorder.written
        rate = (written - last_written) / max(now - last_t, 1e-9)
        print(
            f"recorder: {now - t0:6.1f} s  received {recorder.received}  written {written}  {rate:7.0f} msg/s  "
            f"{recorder.sink.payload_bytes / 1e6:8.1f} MB  backlog {recorder.backlog}",
            file=out,
            flush=True,
        )
        last_t, last_written = now, written
