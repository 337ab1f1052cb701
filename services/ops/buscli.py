"""The bus side of `dronestab bus list|echo|hz|schema` and `dronestab alive` (the logic is in `businfo`).

Runs on the CLI's main thread with one `Bus` session (service name `bus-<pid>`). Zenoh callbacks only stamp each
sample with its receipt time and append it to a bounded queue (`_Tap`); decoding, statistics and printing happen
here. Exit codes: 0 ok, 1 nothing seen (no message, no service), 2 bad usage (unknown key or type).
"""

from __future__ import annotations

import collections
import os
import sys
import threading
import time
from dataclasses import dataclass
from typing import TextIO

import zenoh

from dronestab.bus import Bus
from schemas import codec, topics
from schemas.base import Message, now_ns
from services.ops import businfo

REPORT_PERIOD_S = 1.0  # [s] `bus hz` prints this often (as rostopic hz)
TAP_MAXLEN = 10_000  # samples queued between the Zenoh callback and the main thread before the oldest is dropped
POLL_S = 0.1  # [s] longest wait of the main loop between checks of stop/deadline


@dataclass(frozen=True)
class _Sample:
    key: str  # relative to dronestab/<drone_id>/
    payload: bytes
    t_recv_ns: int  # [ns] bus clock at receipt
    t_recv_s: float  # [s] monotonic at receipt


class _Tap:
    """A raw subscription on a key expression: the callback queues (key, payload, receipt times), never blocks."""

    def __init__(self, bus: Bus, rel_key_expr: str) -> None:
        self._drone_id = bus.drone_id
        self._q: collections.deque[_Sample] = collections.deque(maxlen=TAP_MAXLEN)
        self._cond = threading.Condition()
        self.dropped = 0
        self._sub = bus.session.declare_subscriber(topics.key(bus.drone_id, rel_key_expr), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        s = _Sample(
            businfo.relative_key(str(sample.key_expr), self._drone_id),
            sample.payload.to_bytes(),
            now_ns(),
            time.monotonic(),
        )
        with self._cond:
            if len(self._q) == self._q.maxlen:
                self.dropped += 1
            self._q.append(s)
            self._cond.notify_all()

    def drain(self, timeout_s: float) -> list[_Sample]:
        """Everything queued, waiting up to `timeout_s` for the first one."""
        with self._cond:
            if not self._q and timeout_s > 0:
                self._cond.wait(timeout_s)
            out = list(self._q)
            self._q.clear()
            return out

    def close(self) -> None:
        self._sub.undeclare()


def _decode(s: _Sample) -> Message | Exception | None:
    """The decoded message, the decode error, or None for a key outside `schemas.topics.TOPICS`."""
    msg_type = topics.TOPICS.get(s.key)
    if msg_type is None:
        return None
    try:
        return codec.decode(s.payload, msg_type)
    except codec.SchemaError as exc:
        return exc


class _OutputClosed(Exception):
    """The reader of our output went away (`bus echo ... | head`)."""


def _emit(out: TextIO, text: str) -> None:
    try:
        out.write(text + "\n")
        out.flush()
    except BrokenPipeError:
        # Point stdout at /dev/null so the interpreter's final flush does not fail again, then stop quietly.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        raise _OutputClosed from None


def _others_alive(bus: Bus) -> list[str]:
    return sorted(bus.alive_services(timeout_s=1.0) - {bus.service})


def _no_message_hint(bus: Bus, what: str, waited_s: float) -> str:
    alive = _others_alive(bus)
    return (
        f"no message on {what} (drone {bus.drone_id!r}) within {waited_s:.1f} s; "
        f"services alive: {', '.join(alive) or 'none'}"
    )


# --- bus list ------------------------------------------------------------------------------------------------------
def run_list(bus: Bus, window_s: float, out: TextIO) -> int:
    """Listen on `dronestab/<id>/**` for `window_s` and print every live key: type, publisher, rate, age, size."""
    tap = _Tap(bus, "**")
    meters: dict[str, businfo.TopicMeter] = {}
    sources: dict[str, set[str]] = collections.defaultdict(set)
    t_end = time.monotonic() + window_s
    try:
        while (left := t_end - time.monotonic()) > 0:
            for s in tap.drain(min(left, POLL_S)):
                m = meters.setdefault(s.key, businfo.TopicMeter(window_s))
                msg = _decode(s)
                age = transport = None
                if isinstance(msg, Message):
                    age, transport = businfo.ages_s(s.t_recv_ns, msg)
                    src = getattr(msg, "source", None)
                    if isinstance(src, str):
                        sources[s.key].add(src)
                m.add(s.t_recv_s, age_s=age, transport_s=transport, size_b=len(s.payload),
                      bad=isinstance(msg, Exception))  # fmt: skip
    finally:
        tap.close()
    alive = _others_alive(bus)
    graph = bus.publishers(timeout_s=1.0)
    now_s = time.monotonic()
    _emit(out, f"drone {bus.drone_id}: {len(meters)} live key(s) in {window_s:.1f} s; "
               f"services alive: {', '.join(alive) or 'none'}")  # fmt: skip
    if not meters:
        return 1
    rows = [("key", "type", "publisher", "rate Hz", "age ms", "size B", "bad")]
    for key in sorted(meters):
        st = meters[key].stats(now_s)
        rate = f"{st.rate_hz:.1f}" if st.rate_hz is not None else f"{st.count} msg"
        age_ms = f"{st.age_median_s * 1e3:.0f}" if st.age_median_s is not None else "-"
        size = f"{st.bandwidth_bps / st.rate_hz:.0f}" if st.rate_hz else f"{st.bandwidth_bps * st.window_s:.0f}"
        rows.append((key, businfo.type_for(key, graph), businfo.publishers_for(key, graph, sources[key]), rate, age_ms,
                     size, str(st.bad)))  # fmt: skip
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        _emit(
            out, "  ".join(c.ljust(w) if i < 3 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True)))
        )
    silent = [k for k in topics.TOPICS if k not in meters]
    if silent:
        _emit(out, f"silent: {', '.join(silent)}")
    quiet = sorted({t.topic for t in graph} - set(meters))
    if quiet:  # declared publishers that sent nothing in the window (e.g. control/command before a hold)
        _emit(out, "declared, silent: " + "; ".join(f"{k} by {businfo.publishers_for(k, graph)}" for k in quiet))
    _emit(out, "publisher: service@host from the publisher graph (liveliness tokens); age: median now - t_sample_ns")
    return 0


# --- bus echo ------------------------------------------------------------------------------------------------------
def run_echo(
    bus: Bus,
    key: str,
    out: TextIO,
    *,
    as_json: bool = False,
    count: int | None = None,
    timeout_s: float | None = None,
    max_items: int = businfo.DEFAULT_MAX_ITEMS,
    stop: threading.Event | None = None,
) -> int:
    """Print messages on `key` (wildcards allowed) until `count` were printed, `stop`, or `timeout_s` passes with
    none at all (then exit 1)."""
    tap = _Tap(bus, key)
    try:
        return _echo_loop(bus, tap, key, out, as_json, count, timeout_s, max_items, stop or threading.Event())
    except _OutputClosed:
        return 0
    finally:
        tap.close()


def _echo_loop(
    bus: Bus, tap: _Tap, key: str, out: TextIO, as_json: bool, count: int | None, timeout_s: float | None,
    max_items: int, stop: threading.Event,
) -> int:  # fmt: skip
    printed = 0
    t0 = time.monotonic()
    while not stop.is_set() and (count is None or printed < count):
        if printed == 0 and timeout_s is not None and time.monotonic() - t0 > timeout_s:
            print(_no_message_hint(bus, key, timeout_s), file=sys.stderr)
            return 1
        for s in tap.drain(POLL_S):
            msg = _decode(s)
            if isinstance(msg, Exception):
                _emit(out, f"--- {s.key}: undecodable ({len(s.payload)} bytes): {msg}")
                continue
            if msg is None:
                _emit(out, f"--- {s.key}: <{len(s.payload)} bytes, not a key of schemas.topics>")
            elif as_json:
                _emit(out, businfo.format_json(s.key, msg, s.t_recv_ns, max_items))
            else:
                _emit(out, businfo.format_text(s.key, msg, s.t_recv_ns, max_items))
            printed += 1
            if count is not None and printed >= count:
                break
    if tap.dropped:
        _emit(out, f"(dropped {tap.dropped} messages: output slower than the stream)")
    return 0


# --- bus hz --------------------------------------------------------------------------------------------------------
def run_hz(
    bus: Bus,
    key: str,
    out: TextIO,
    *,
    window_s: float = businfo.DEFAULT_HZ_WINDOW_S,
    reports: int | None = None,
    duration_s: float | None = None,
    stop: threading.Event | None = None,
    period_s: float = REPORT_PERIOD_S,
) -> int:
    """Every `period_s`, the rate, jitter and age of `key` (per key for a wildcard) over the last `window_s`.
    Stops after `reports` reports, `duration_s`, or `stop`; 1 if no message arrived at all."""
    tap = _Tap(bus, key)
    meters: dict[str, businfo.TopicMeter] = {}
    stop = stop or threading.Event()
    t0 = time.monotonic()
    next_report = t0 + period_s
    done = 0
    try:
        _emit(out, f"subscribed to {topics.key(bus.drone_id, key)}; window {window_s:.1f} s")
        while not stop.is_set() and (reports is None or done < reports):
            if duration_s is not None and time.monotonic() - t0 >= duration_s:
                break
            for s in tap.drain(max(0.0, min(POLL_S, next_report - time.monotonic()))):
                msg = _decode(s)
                age, transport = businfo.ages_s(s.t_recv_ns, msg) if isinstance(msg, Message) else (None, None)
                meters.setdefault(s.key, businfo.TopicMeter(window_s)).add(
                    s.t_recv_s, age_s=age, transport_s=transport, size_b=len(s.payload),
                    bad=isinstance(msg, Exception),
                )  # fmt: skip
            now_s = time.monotonic()
            if now_s >= next_report:
                next_report += period_s
                done += 1
                if not meters:
                    _emit(out, f"{key}: no messages yet")
                for k in sorted(meters):
                    _emit(out, businfo.format_hz(k, meters[k].stats(now_s)))
    except _OutputClosed:
        return 0
    finally:
        tap.close()
    if not meters:
        print(_no_message_hint(bus, key, time.monotonic() - t0), file=sys.stderr)
        return 1
    return 0


# --- bus schema ----------------------------------------------------------------------------------------------------
def run_schema(name: str, out: TextIO) -> int:
    """Print one message definition (no bus)."""
    _emit(out, businfo.format_schema(businfo.resolve_type(name)))
    return 0


# --- alive ---------------------------------------------------------------------------------------------------------
def run_alive(bus: Bus, out: TextIO, *, watch_s: float = 0.0, stop: threading.Event | None = None) -> int:
    """Which services hold a liveliness token; with `watch_s` > 0, follow them that long (changes printed as they
    happen, restarts counted as disappear/reappear cycles), then the table. 1 if none is alive."""
    stop = stop or threading.Event()
    tracker = businfo.AliveTracker(now_ns(), own=bus.service)
    events: collections.deque[tuple[str, bool, int]] = collections.deque()
    lock = threading.Lock()
    prefix = topics.alive_key(bus.drone_id, "")

    def on_token(sample: zenoh.Sample) -> None:
        with lock:
            events.append((str(sample.key_expr)[len(prefix) :], sample.kind == zenoh.SampleKind.PUT, now_ns()))

    starts: collections.deque[topics.ServiceStart] = collections.deque()

    def on_start(sample: zenoh.Sample) -> None:
        st = topics.parse_alive_since_key(bus.drone_id, str(sample.key_expr))
        if st is not None and sample.kind == zenoh.SampleKind.PUT:
            with lock:
                starts.append(st)

    sub = bus.session.liveliness().declare_subscriber(topics.alive_key(bus.drone_id, "*"), on_token)
    sub_starts = bus.session.liveliness().declare_subscriber(topics.key(bus.drone_id, "alive/*/*/*/*"), on_start)
    try:
        alive = bus.alive_services(timeout_s=1.0)
        tracker.seed(alive, now_ns(), bus.service_starts(timeout_s=1.0, expect=alive - {bus.service}))
        deadline = time.monotonic() + watch_s

        def pump() -> None:
            with lock:
                batch = list(events)
                events.clear()
                new_starts = list(starts)
                starts.clear()
            for name, up, t_ns in batch:
                line = tracker.on_token(name, up, t_ns)
                if line is not None and watch_s > 0:
                    _emit(out, line)
            for st in new_starts:
                tracker.on_start(st)

        pump()
        if watch_s > 0:
            _emit(out, f"watching alive/* of drone {bus.drone_id} for {watch_s:g} s (Ctrl-C to stop)")
        while watch_s > 0 and not stop.is_set() and time.monotonic() < deadline:
            stop.wait(min(POLL_S, max(0.0, deadline - time.monotonic())))
            pump()
        pump()
    finally:
        sub.undeclare()
        sub_starts.undeclare()
    _emit(out, f"drone {bus.drone_id}: liveliness tokens alive/<service>")
    _emit(out, tracker.table(now_ns()))
    if watch_s <= 0:
        _emit(out, "(since: from each service's start token; `alive --watch S` counts restarts seen while watching)")
    return 0 if any(s.up for s in tracker.services.values()) else 1
