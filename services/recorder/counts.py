"""The recording count check: did the MCAP recording of a run get every message the bus carried?

Three witnesses of the same run, compared per key:
- the recorder's own account: the MCAP summary's per-channel message counts (`Statistics.channel_message_counts`;
  a file without a summary — a crashed recorder — is counted by reading it front to back);
- a separate counting subscriber (`BusCounter`: its own Zenoh session on `dronestab/<id>/**`, the recorder's key
  expression, keeping every message's publish time — its `t_pub_ns`, else the receipt time, as the recorder's
  `publish_time`);
- the publishers' own counters where messages carry one: `control/command` `sequence` (+1 per command from its
  sender: a gap is a command lost before anyone saw it) must have no gap in the recording; `link/navdata`
  `sequence` (the drone's packet counter, which a fault may skip on purpose) must be the same list in the recording
  as at the counter.

`check_counts(mcap, counter.stamps(), window)`: with no window, total counts (the recorder and the counter listened
to the same whole run: started before the first publisher, stopped after the last); with a window `(t0_ns, t1_ns)`,
only messages published inside it, for runs where the two did not start and stop together (`dronestab eval
record-check` takes the window from its own start to the recorder's end, a margin in from both).

Threads: `BusCounter.on_sample` runs on Zenoh's threads and only appends under a lock.
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, TextIO

import msgspec
import zenoh
from mcap.reader import make_reader

from services.recorder import split_key
from services.recorder.record import publish_time_ns
from services.recorder.replay import RecordingReader

PUBLISHER_COUNTERS: Final = ("control/command",)  # +1 per message from its sender: no gap allowed
SOURCE_COUNTERS: Final = ("link/navdata",)  # the drone's counter: recording and counter must agree, gaps allowed


class _Seq(msgspec.Struct):
    """Only `sequence` of a dronestab message; every other field skipped."""

    sequence: int = -1


_seq_decoder: Final = msgspec.msgpack.Decoder(_Seq)


def sequence_of(payload: bytes) -> int | None:
    """The payload's `sequence` field, None when it does not decode or has none (garbage on the key)."""
    try:
        seq = _seq_decoder.decode(payload).sequence
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None
    return seq if seq >= 0 else None


def _sequenced(key: str) -> bool:
    parts = split_key(key)
    return parts is not None and parts[1] in PUBLISHER_COUNTERS + SOURCE_COUNTERS


class BusCounter:
    """A counting subscriber: per key, every message's publish time (and sequence, on the sequenced keys)."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self._lock = threading.Lock()
        self._stamps: dict[str, list[int]] = defaultdict(list)
        self._seqs: dict[str, list[tuple[int, int]]] = defaultdict(list)  # (publish ns, sequence)
        self._sub = session.declare_subscriber(key_expr, self.on_sample)

    def on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        now = time.time_ns()
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        t = publish_time_ns(payload, now)
        seq = sequence_of(payload) if _sequenced(key) else None
        with self._lock:
            self._stamps[key].append(t)
            if seq is not None:
                self._seqs[key].append((t, seq))

    @property
    def total(self) -> int:
        with self._lock:
            return sum(len(v) for v in self._stamps.values())

    def stamps(self) -> dict[str, list[int]]:
        with self._lock:
            return {k: list(v) for k, v in self._stamps.items()}

    def sequences(self) -> dict[str, list[tuple[int, int]]]:
        with self._lock:
            return {k: list(v) for k, v in self._seqs.items()}

    def close(self) -> None:
        self._sub.undeclare()


def summary_counts(path: Path) -> dict[str, int] | None:
    """Per key, the message count of the MCAP summary; None when the file has no summary (cut short)."""
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception:  # mcap raises its own errors for a file without footer
            return None
    if summary is None or summary.statistics is None:
        return None
    out: dict[str, int] = defaultdict(int)
    for cid, n in summary.statistics.channel_message_counts.items():
        out[summary.channels[cid].topic] += n
    return dict(out)


@dataclass
class Recorded:
    """What the file holds, read front to back: per key the publish times, and (publish ns, sequence) pairs."""

    stamps: dict[str, list[int]] = field(default_factory=dict)
    sequences: dict[str, list[tuple[int, int]]] = field(default_factory=dict)
    complete: bool = False


def read_recording(path: Path) -> Recorded:
    reader = RecordingReader(path)
    stamps: dict[str, list[int]] = defaultdict(list)
    seqs: dict[str, list[tuple[int, int]]] = defaultdict(list)
    for m in reader:
        stamps[m.key].append(m.publish_time_ns)
        if _sequenced(m.key) and (s := sequence_of(m.payload)) is not None:
            seqs[m.key].append((m.publish_time_ns, s))
    return Recorded(dict(stamps), dict(seqs), reader.complete)


def sequence_gaps(sequences: Sequence[int]) -> int:
    """Numbers missing between consecutive values of a +1 counter (a step down — a restarted sender — starts anew)."""
    return sum(b - a - 1 for a, b in itertools.pairwise(sequences) if b > a)


@dataclass
class KeyCount:
    key: str
    recorded: int  # in the window (the MCAP summary's count with no window)
    seen: int  # by the counting subscriber, in the window
    sequence_gaps: int = -1  # in the recording, on a sequenced key (-1: the key carries none)
    sequences_match: bool = True  # recording and counter hold the same sequence numbers (sequenced keys)
    ok: bool = True


@dataclass
class CountReport:
    ok: bool
    keys: list[KeyCount]
    window_ns: tuple[int, int] | None
    complete: bool  # the recording had its footer and summary
    source: str  # where `recorded` came from: "summary" or "messages" (read front to back, or in a window)

    @property
    def recorded_total(self) -> int:
        return sum(k.recorded for k in self.keys)

    @property
    def seen_total(self) -> int:
        return sum(k.seen for k in self.keys)

    def failures(self) -> list[str]:
        out = []
        for k in self.keys:
            if k.recorded != k.seen:
                out.append(f"{k.key}: recorded {k.recorded}, seen {k.seen}")
            if k.sequence_gaps > 0 and split_key(k.key) and split_key(k.key)[1] in PUBLISHER_COUNTERS:  # type: ignore[index]
                out.append(f"{k.key}: {k.sequence_gaps} sequence numbers missing in the recording")
            if not k.sequences_match:
                out.append(f"{k.key}: the recording's sequence numbers differ from the counter's")
        return out


def _in(stamps: Sequence[int], window: tuple[int, int] | None) -> list[int]:
    return list(stamps) if window is None else [t for t in stamps if window[0] <= t <= window[1]]


def check_counts(
    path: Path,
    seen: Mapping[str, Sequence[int]],
    seen_sequences: Mapping[str, Sequence[tuple[int, int]]] | None = None,
    window_ns: tuple[int, int] | None = None,
) -> CountReport:
    """Compare the recording at `path` with a counting subscriber's publish times per key (see the module doc)."""
    rec = read_recording(path)
    summary = summary_counts(path) if window_ns is None else None
    source = "summary" if summary is not None else "messages"
    keys = sorted(set(rec.stamps) | set(seen) | set(summary or {}))
    rows = []
    for key in keys:
        recorded = summary.get(key, 0) if summary is not None else len(_in(rec.stamps.get(key, []), window_ns))
        row = KeyCount(key, recorded, len(_in(seen.get(key, []), window_ns)))
        if _sequenced(key):
            mine = [s for t, s in rec.sequences.get(key, []) if window_ns is None or window_ns[0] <= t <= window_ns[1]]
            row.sequence_gaps = sequence_gaps(mine)
            if seen_sequences is not None:
                theirs = [s for t, s in seen_sequences.get(key, [])
                          if window_ns is None or window_ns[0] <= t <= window_ns[1]]  # fmt: skip
                row.sequences_match = sorted(mine) == sorted(theirs)
        parts = split_key(key)
        publisher_counter = parts is not None and parts[1] in PUBLISHER_COUNTERS
        row.ok = row.recorded == row.seen and row.sequences_match and not (publisher_counter and row.sequence_gaps > 0)
        rows.append(row)
    report = CountReport(all(r.ok for r in rows) and bool(rows), rows, window_ns, rec.complete, source)
    return report


def format_report(r: CountReport) -> str:
    where = (
        "whole run"
        if r.window_ns is None
        else f"messages published in a {(r.window_ns[1] - r.window_ns[0]) / 1e9:.1f} s window"
    )
    state = "complete" if r.complete else "CUT SHORT"
    lines = [f"recording count check ({where}; recorded = {r.source}; file {state})",
             f"  {'key':<40} {'recorded':>9} {'seen':>9} {'seq gaps':>9}  ok"]  # fmt: skip
    for k in r.keys:
        gaps = str(k.sequence_gaps) if k.sequence_gaps >= 0 else "-"
        lines.append(f"  {k.key:<40} {k.recorded:>9} {k.seen:>9} {gaps:>9}  {'yes' if k.ok else 'NO'}")
    lines.append(f"  total {r.recorded_total} recorded, {r.seen_total} seen: {'ALL EQUAL' if r.ok else 'MISMATCH'}")
    lines += [f"  {f}" for f in r.failures()]
    return "\n".join(lines)


# --- `dronestab eval record-check`: the counting subscriber beside a running recorder ---------------------------------
MARGIN_S: Final = 1.0  # [s] the window starts this long after the counter and the recorder are both up, and ends
# this long before the recorder went away: a message in flight at either edge is in neither or in both
FINISH_WAIT_S: Final = 30.0  # [s] for the recorder to write the footer after it left the bus


def run_record_check(path: Path, bus: Any, out: TextIO, duration_s: float | None = None,
                     stop: threading.Event | None = None) -> int:  # fmt: skip
    """Count beside the recorder (`dronestab record`, `dronestab up --mcap`) until it leaves the bus (or `duration_s`,
    or `stop`), wait for its file to be finished, then check the messages published in the window both listened
    through. 0 when every count is equal."""
    from schemas import topics

    stop = stop or threading.Event()
    counter = BusCounter(bus.session, f"{topics.PREFIX}/{bus.drone_id}/**")
    gone = threading.Event()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            gone.set()

    print(
        f"record-check: counting dronestab/{bus.drone_id}/** beside the recorder writing {path}", file=out, flush=True
    )
    if not bus.wait_alive("recorder", 60.0):
        print("record-check: no recorder on the bus (alive/recorder) within 60 s", file=out, flush=True)
        counter.close()
        return 2
    watch = bus.session.liveliness().declare_subscriber(topics.alive_key(bus.drone_id, "recorder"), on_token)
    t0_ns = time.time_ns()
    deadline = math.inf if duration_s is None else time.monotonic() + duration_s
    while not (gone.wait(1.0) or stop.is_set() or time.monotonic() >= deadline):
        pass
    t1_ns = time.time_ns()
    watch.undeclare()
    counter.close()
    if not gone.is_set():
        print(
            "record-check: stopped before the recorder: the counts cover only the window so far", file=out, flush=True
        )
    finish = time.monotonic() + FINISH_WAIT_S
    while gone.is_set() and summary_counts(path) is None and time.monotonic() < finish:
        time.sleep(0.2)  # the recorder drains its queue and writes the summary after it left the bus
    margin = int(MARGIN_S * 1e9)
    window = (t0_ns + margin, t1_ns - margin)
    if window[1] <= window[0]:
        print("record-check: the run was too short for a window", file=out, flush=True)
        return 2
    report = check_counts(path, counter.stamps(), counter.sequences(), window)
    print(format_report(report), file=out, flush=True)
    return 0 if report.ok else 1
