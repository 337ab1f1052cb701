"""`dronestab replay` and `dronestab record --info`: read a recording (complete or cut short) and republish it.

`RecordingReader` walks the file front to back, record by record, without the summary or footer: it is how a
recording left by a crashed recorder is read. It checks every record's length against the file size before
reading it and every chunk's CRC, and stops cleanly at the first record the file cuts short or that is damaged,
reporting where and why; every message before that point is returned.

Replay threads: a prefetch thread reads ahead into a bounded queue (the clock starts once it is full); the main
thread sends. Message i is due at `start + (log_time_i - log_time_0) / speed` on the monotonic clock, so lateness
never accumulates: the sender sleeps until each due time (or sends at once if it is late) and the worst lateness
is reported. The GIL switch interval is lowered while replaying so the sender is not held up by the reader.
Payloads are put unchanged on the recorded key, or on the same topic under another drone id. Publishers use
congestion control BLOCK: a replay loses nothing on a slow link, it runs late instead (and says so).
"""

from __future__ import annotations

import contextlib
import io
import logging
import queue
import struct
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, TextIO

import zenoh
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import MCAP0_MAGIC

from dronestab.bus import BusError, BusOptions, make_config
from schemas import topics
from services.recorder import split_key, swap_drone_id, topic_matches

log = logging.getLogger(__name__)

_RECORD_HEADER: Final = struct.Struct("<BQ")  # opcode, record length
PROGRESS_PERIOD_S: Final = 1.0  # [s] between progress lines
PREFETCH_MESSAGES: Final = 256  # messages read ahead of the sender (256 video frames of 230 KB: ~60 MB)
WAIT_SUBSCRIBERS_S: Final = 2.0  # [s] how long a replay waits for a subscriber before it starts anyway
PRIME_TIMEOUT_S: Final = 10.0  # [s] longest wait for the read-ahead queue to fill before the clock starts
SWITCH_INTERVAL_S: Final = 0.0005  # [s] GIL switch interval while replaying: the sender wakes on time (default 5 ms)


class RecordingError(ValueError):
    """A file is not a recording at all (no MCAP magic, no header). A cut-short file is not an error."""


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording: its key (the channel topic), payload bytes and the two times."""

    key: str
    payload: bytes
    log_time_ns: int  # [ns] bus clock: receipt on the recorder
    publish_time_ns: int  # [ns] bus clock: the message's t_pub_ns (receipt if it had none)
    channel: Channel
    schema: Schema | None


@dataclass
class RecordingReader:
    """Front-to-back reader that needs no summary; iterate once, then read `complete`, `end_reason`, ..."""

    path: Path
    complete: bool = False  # the footer and the closing magic were read
    end_reason: str = ""  # why reading stopped before a footer ("" when complete)
    end_offset: int = 0  # [B] where the usable part of the file ends (the file size when complete)
    file_size: int = 0  # [B]
    messages: int = 0  # messages returned so far
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    def __iter__(self) -> Iterator[RecordedMessage]:
        with open(self.path, "rb") as f:
            self.file_size = f.seek(0, io.SEEK_END)
            f.seek(0)
            if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
                raise RecordingError(f"{self.path} is not an MCAP file (bad magic)")
            yield from self._records(f)

    def _stop(self, offset: int, reason: str) -> None:
        self.end_offset = offset
        self.end_reason = reason

    def _records(self, f: io.BufferedReader) -> Iterator[RecordedMessage]:
        in_summary = False  # after DataEnd: summary records repeat what the data section held
        first = True
        while True:
            offset = f.tell()
            head = f.read(_RECORD_HEADER.size)
            if len(head) < _RECORD_HEADER.size:
                self._stop(offset, "the file ends without a footer" if not head else "cut inside a record header")
                return
            opcode, length = _RECORD_HEADER.unpack(head)
            if length > self.file_size - offset - _RECORD_HEADER.size:
                self._stop(offset, f"cut inside a {_opcode_name(opcode)} record ({length} B announced)")
                return
            body = f.read(length)
            if first and opcode != Opcode.HEADER:
                raise RecordingError(f"{self.path}: first record is {_opcode_name(opcode)}, not a header")
            first = False
            try:
                records = self._parse(opcode, body)
            except Exception as exc:  # any failure inside a record means the file is unusable from here on
                self._stop(offset, f"damaged {_opcode_name(opcode)} record: {type(exc).__name__}: {exc}")
                return
            for rec in records:
                if isinstance(rec, Footer):
                    if f.read(len(MCAP0_MAGIC)) == MCAP0_MAGIC:
                        self.complete = True
                        self._stop(f.tell(), "")
                    else:
                        self._stop(f.tell(), "footer without the closing magic")
                    return
                if in_summary:
                    continue
                if isinstance(rec, Schema):
                    self.schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    self.channels[rec.id] = rec
                elif isinstance(rec, Metadata):
                    self.metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Message):
                    channel = self.channels.get(rec.channel_id)
                    if channel is None:
                        self._stop(offset, f"message on unknown channel {rec.channel_id}")
                        return
                    self.messages += 1
                    yield RecordedMessage(
                        key=channel.topic,
                        payload=rec.data,
                        log_time_ns=rec.log_time,
                        publish_time_ns=rec.publish_time,
                        channel=channel,
                        schema=self.schemas.get(channel.schema_id),
                    )
            if opcode == Opcode.DATA_END:
                in_summary = True

    @staticmethod
    def _parse(opcode: int, body: bytes) -> list[object]:
        stream = ReadDataStream(io.BytesIO(body))
        if opcode == Opcode.CHUNK:
            return list(breakup_chunk(Chunk.read(stream), validate_crc=True))
        if opcode == Opcode.SCHEMA:
            return [Schema.read(stream)]
        if opcode == Opcode.CHANNEL:
            return [Channel.read(stream)]
        if opcode == Opcode.MESSAGE:
            return [Message.read(stream, len(body))]
        if opcode == Opcode.METADATA:
            return [Metadata.read(stream)]
        if opcode == Opcode.FOOTER:
            return [Footer.read(stream)]
        return []  # header, indexes, statistics, data end, attachments: nothing a replay needs


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name
    except ValueError:
        return f"unknown (0x{opcode:02x})"


# --- info --------------------------------------------------------------------------------------------------------
def info(path: Path, out: TextIO) -> int:
    """Per-channel counts, duration, complete or truncated. 0 for a complete file, 1 for a truncated one."""
    reader = RecordingReader(path)
    counts: Counter[int] = Counter()
    sizes: Counter[int] = Counter()
    t_first = t_last = 0
    for m in reader:
        counts[m.channel.id] += 1
        sizes[m.channel.id] += len(m.payload)
        t_first = m.log_time_ns if not t_first else min(t_first, m.log_time_ns)
        t_last = max(t_last, m.log_time_ns)
    print(f"{path}: {reader.file_size / 1e6:.1f} MB", file=out)
    width = max((len(c.topic) for c in reader.channels.values()), default=5)
    print(f"  {'topic':<{width}}  {'schema':<18} {'messages':>9} {'MB':>8}", file=out)
    for cid, ch in sorted(reader.channels.items(), key=lambda kv: kv[1].topic):
        schema = reader.schemas.get(ch.schema_id)
        name = schema.name if schema else "(none)"
        print(f"  {ch.topic:<{width}}  {name:<18} {counts[cid]:>9} {sizes[cid] / 1e6:>8.2f}", file=out)
    duration = (t_last - t_first) / 1e9 if reader.messages else 0.0
    print(f"  {reader.messages} messages on {len(reader.channels)} channels over {duration:.3f} s", file=out)
    if reader.complete:
        print("  complete (footer and summary present)", file=out)
        return 0
    print(
        f"  TRUNCATED at byte {reader.end_offset} of {reader.file_size}: {reader.end_reason}; "
        f"recovered {reader.messages} messages",
        file=out,
    )
    return 1


# --- replay ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ReplayConfig:
    """What to replay and how. Tunables with units and ranges; validated on construction."""

    path: Path
    speed: float = 1.0  # [x] 0.01 - 100: log-time deltas are divided by this
    only: tuple[str, ...] = ()  # fnmatch patterns on the relative topic (`link/*`); empty: everything
    drone_id: str | None = None  # republish under this drone id; None: the recorded keys
    wait_subscribers_s: float = WAIT_SUBSCRIBERS_S  # [s] 0 - 60: wait for a matching subscriber before starting
    progress_period_s: float = PROGRESS_PERIOD_S  # [s] 0.1 - 60

    def __post_init__(self) -> None:
        if not 0.01 <= self.speed <= 100.0:
            raise ValueError(f"speed must be in [0.01, 100], got {self.speed}")
        if self.drone_id is not None:
            topics.validate_drone_id(self.drone_id)
        if not 0.0 <= self.wait_subscribers_s <= 60.0:
            raise ValueError(f"wait for subscribers must be in [0, 60] s, got {self.wait_subscribers_s}")
        if not 0.1 <= self.progress_period_s <= 60.0:
            raise ValueError(f"progress period must be in [0.1, 60] s, got {self.progress_period_s}")
        if not self.path.is_file():
            raise ValueError(f"recording {self.path} does not exist")


@dataclass
class ReplayReport:
    sent: int = 0
    skipped: int = 0  # filtered out by --only
    duration_s: float = 0.0  # [s] wall time from the first to the last send
    max_late_s: float = 0.0  # [s] worst (send time - due time)
    sum_late_s: float = 0.0
    complete_file: bool = True
    interrupted: bool = False

    @property
    def mean_late_s(self) -> float:
        return self.sum_late_s / self.sent if self.sent else 0.0


def recorded_keys(path: Path) -> list[str]:
    """Every channel topic of a recording: from the summary if the file has one, else by reading it through."""
    with contextlib.suppress(Exception), open(path, "rb") as f:  # no usable summary: read the data section
        summary = make_reader(f).get_summary()
        if summary is not None and summary.channels:
            return [c.topic for c in summary.channels.values()]
    reader = RecordingReader(path)
    for _ in reader:
        pass
    return [c.topic for c in reader.channels.values()]


def output_key(key: str, cfg: ReplayConfig) -> str | None:
    """The key a recorded key is replayed on, or None if --only filters it out."""
    parts = split_key(key)
    if not topic_matches(parts[1] if parts else key, cfg.only):
        return None
    return swap_drone_id(key, cfg.drone_id) if parts else key


def _prefetch(
    reader: RecordingReader, q: queue.Queue[RecordedMessage | None], primed: threading.Event, stop: threading.Event
) -> None:
    """Read ahead into q; `primed` is set once q is full or the file is read, so the clock starts on a full queue."""
    try:
        for m in reader:
            while not stop.is_set():
                try:
                    q.put(m, timeout=0.1)
                    break
                except queue.Full:
                    primed.set()
            if stop.is_set():
                return
    except Exception:  # the main thread reports the end state; a bad file is not a reason to hang it
        log.exception("reading %s failed", reader.path)
    finally:
        primed.set()
        while not stop.is_set():
            try:
                q.put(None, timeout=0.1)
                break
            except queue.Full:
                continue


def _wait_subscribers(pubs: dict[str, zenoh.Publisher], timeout_s: float) -> int:
    """Wait (on matching events) until some publisher has a subscriber; return how many keys have one."""
    if timeout_s <= 0 or not pubs:
        return 0
    matched = threading.Event()

    def on_status(status: zenoh.MatchingStatus) -> None:
        if status.matching:
            matched.set()

    listeners = [pub.declare_matching_listener(on_status) for pub in pubs.values()]
    if any(_has_subscriber(p) for p in pubs.values()):
        matched.set()
    matched.wait(timeout_s)
    for lst in listeners:
        with contextlib.suppress(Exception):
            lst.undeclare()
    return sum(1 for p in pubs.values() if _has_subscriber(p))


def _has_subscriber(pub: zenoh.Publisher) -> bool:
    # zenoh 1.10 returns a MatchingStatus object although its stub says bool.
    status: object = pub.matching_status
    return bool(getattr(status, "matching", status))


def run_replay(cfg: ReplayConfig, opts: BusOptions, stop: threading.Event, out: TextIO) -> int:
    """Republish a recording with its original timing; 0 when done (also for a truncated file)."""
    keys = {k: ok for k in recorded_keys(cfg.path) if (ok := output_key(k, cfg)) is not None}
    print(f"replaying {cfg.path}: {len(keys)} keys at speed {cfg.speed:g}", file=out, flush=True)
    try:
        session = zenoh.open(make_config(opts))
    except Exception as exc:  # zenoh raises its own ZError
        raise BusError(f"cannot open the Zenoh session ({opts}): {exc}") from exc
    old_switch = sys.getswitchinterval()
    reader_stop = threading.Event()
    try:
        pubs = {
            out_key: session.declare_publisher(
                out_key, congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA
            )
            for out_key in set(keys.values())
        }
        n_matched = _wait_subscribers(pubs, cfg.wait_subscribers_s)
        if cfg.wait_subscribers_s > 0:
            print(f"replay: {n_matched} of {len(pubs)} keys have subscribers", file=out, flush=True)
        reader = RecordingReader(cfg.path)
        q: queue.Queue[RecordedMessage | None] = queue.Queue(maxsize=PREFETCH_MESSAGES)
        primed = threading.Event()
        prefetch = threading.Thread(
            target=_prefetch, args=(reader, q, primed, reader_stop), name="replay-read", daemon=True
        )
        prefetch.start()
        primed.wait(PRIME_TIMEOUT_S)
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        report = _send_all(cfg, pubs, keys, q, stop, out)
        reader_stop.set()
        prefetch.join(timeout=5.0)
        report.complete_file = reader.complete
        for pub in pubs.values():
            pub.undeclare()
    finally:
        sys.setswitchinterval(old_switch)
        reader_stop.set()
        session.close()
    state = "complete file" if report.complete_file else f"TRUNCATED file ({reader.end_reason})"
    print(
        f"replay: sent {report.sent} messages over {report.duration_s:.3f} s ({state}); "
        f"lateness max {report.max_late_s * 1e3:.2f} ms, mean {report.mean_late_s * 1e3:.3f} ms"
        + (f"; skipped {report.skipped} (--only)" if report.skipped else "")
        + ("; interrupted" if report.interrupted else ""),
        file=out,
        flush=True,
    )
    return 0


def _send_all(
    cfg: ReplayConfig,
    pubs: dict[str, zenoh.Publisher],
    keys: dict[str, str],
    q: queue.Queue[RecordedMessage | None],
    stop: threading.Event,
    out: TextIO,
) -> ReplayReport:
    """The timing loop: each message at start + (log_time - first log_time) / speed, monotonic clock."""
    report = ReplayReport()
    t_log0: int | None = None
    start_ns = first_sent_ns = last_sent_ns = 0
    next_progress = time.monotonic() + cfg.progress_period_s
    while True:
        if stop.is_set():
            report.interrupted = True
            break
        try:
            m = q.get(timeout=0.1)
        except queue.Empty:
            continue
        if m is None:
            break
        out_key = keys.get(m.key)
        if out_key is None:
            report.skipped += 1
            continue
        if t_log0 is None:
            t_log0 = m.log_time_ns
            start_ns = time.monotonic_ns()
        due_ns = start_ns + round((m.log_time_ns - t_log0) / cfg.speed)
        if not _sleep_until(due_ns, stop):
            report.interrupted = True
            break
        now_ns = time.monotonic_ns()
        pubs[out_key].put(m.payload)
        late_s = max(now_ns - due_ns, 0) / 1e9
        report.max_late_s = max(report.max_late_s, late_s)
        report.sum_late_s += late_s
        if not report.sent:
            first_sent_ns = now_ns
        last_sent_ns = now_ns
        report.sent += 1
        if time.monotonic() >= next_progress:
            next_progress += cfg.progress_period_s
            print(
                f"replay: {(m.log_time_ns - t_log0) / 1e9:7.1f} s of recording  sent {report.sent}  "
                f"max lateness {report.max_late_s * 1e3:.2f} ms",
                file=out,
                flush=True,
            )
    report.duration_s = (last_sent_ns - first_sent_ns) / 1e9
    return report


def _sleep_until(due_ns: int, stop: threading.Event) -> bool:
    """Sleep until the monotonic clock reaches due_ns; False if stop was set meanwhile."""
    while True:
        left_ns = due_ns - time.monotonic_ns()
        if left_ns <= 0:
            return True
        if stop.wait(min(left_ns / 1e9, 0.2)):
            return False
