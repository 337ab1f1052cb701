"""`dronestab record` / `replay` / `record --info`: the round trip through real processes, a recorder killed
mid-run, and the pure pieces (pattern filter, drone-id swap, schema registration, the tolerant reader).

The issue's round trip publishes for ~10 s; the default test publishes for `PUBLISH_S` = 3 s to keep CI fast (same
code paths, ~1400 messages, ~8 MB); `DRONESTAB_RECORDER_TEST_S=10` runs the issue's length. Processes are waited
for on events: the recorder's liveliness token (declared after its subscriber), its progress lines, process exit,
subscriber counts — never a fixed sleep.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import msgspec
import pytest
import zenoh
from mcap.reader import make_reader

from dronestab.bus import BusOptions, make_config, open_router
from dronestab.cli import main as cli_main
from schemas import codec, topics
from schemas.base import Message, now_ns
from schemas.control_command import ControlCommand
from schemas.export import schema_of
from schemas.fusion_state import FusionState
from schemas.link_status import LinkStatus
from schemas.navdata import Navdata
from schemas.sim_truth import SimTruth
from schemas.video import VideoFrame
from services.recorder import split_key, swap_drone_id, topic_matches
from services.recorder.record import McapSink, Recorder
from services.recorder.replay import RecordedMessage, RecordingError, RecordingReader, ReplayConfig, output_key
from tests.conftest import free_port
from tests.integration.conftest import wait_until

PUBLISH_S = float(os.environ.get("DRONESTAB_RECORDER_TEST_S", "3"))  # [s] the 10 s, shortened for CI
ENV = {**os.environ, "RUST_LOG": "error"}
UNKNOWN_TOPIC = "debug/blob"  # not in schemas.topics.TOPICS: recorded on a schema-less channel


# --- what the test publishes -------------------------------------------------------------------------------------
def _video(i: int) -> VideoFrame:
    size = 230_000 if i % 15 == 0 else 20_000  # an IDR frame every 15, P frames between
    return VideoFrame(frame_number=i, frame_type=1 if i % 15 == 0 else 3, data=random.Random(i).randbytes(size))


PLAN: list[tuple[str, float, Callable[[int], Message | bytes]]] = [  # relative topic, [Hz], i -> message
    ("link/navdata", 200.0, lambda i: Navdata(sequence=i, altitude=0.001 * i)),
    ("fusion/state", 100.0, lambda i: FusionState(reset_counter=i)),
    ("sim/truth", 100.0, lambda i: SimTruth(sim_time_s=0.01 * i)),
    ("link/video", 30.0, _video),
    ("control/command", 30.0, lambda i: ControlCommand(sequence=i, hover=False, roll=0.1)),
    ("link/status", 2.0, lambda i: LinkStatus(navdata_packets=i)),
    (UNKNOWN_TOPIC, 5.0, lambda i: b"raw bytes %d" % i),
]


@dataclass(frozen=True)
class Sent:
    key: str
    payload: bytes
    t_mono_ns: int  # [ns] monotonic clock, when put


class Publisher:
    """Publishes PLAN's mix from one thread on a fixed schedule; keeps every payload as it was put."""

    def __init__(self, endpoint: str, drone_id: str = "ardrone") -> None:
        self.session = zenoh.open(make_config(BusOptions(connect=(endpoint,))))
        self.pubs = {
            t: self.session.declare_publisher(topics.key(drone_id, t), congestion_control=zenoh.CongestionControl.BLOCK)
            for t, _, _ in PLAN
        }
        self.drone_id = drone_id
        self.sent: list[Sent] = []

    def run(self, duration_s: float, until: threading.Event | None = None) -> None:
        events = sorted((i / rate, n, t) for n, (t, rate, _) in enumerate(PLAN) for i in range(int(duration_s * rate)))
        counters = dict.fromkeys(self.pubs, 0)
        factories = {t: f for t, _, f in PLAN}
        t0 = time.monotonic()
        for due, _, t in events:
            if until is not None and until.is_set():
                return
            left = t0 + due - time.monotonic()
            if left > 0:
                time.sleep(left)
            msg = factories[t](counters[t])
            counters[t] += 1
            payload = msg if isinstance(msg, bytes) else codec.encode(msgspec.structs.replace(msg, t_pub_ns=now_ns()))
            self.pubs[t].put(payload)
            self.sent.append(Sent(topics.key(self.drone_id, t), payload, time.monotonic_ns()))

    def close(self) -> None:
        self.session.close()


class Collector:
    """A subscriber on `dronestab/**` that keeps (key, payload, arrival monotonic ns)."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.session = zenoh.open(make_config(BusOptions(connect=(endpoint,))))
        self.got: list[tuple[str, bytes, int]] = []
        self._sub = self.session.declare_subscriber("dronestab/**", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        self.got.append((str(sample.key_expr), sample.payload.to_bytes(), time.monotonic_ns()))

    def wait_routed(self, key: str, timeout: float) -> None:
        """Wait until the router knows this subscriber: a probe publisher in another session sees a match."""
        probe = zenoh.open(make_config(BusOptions(connect=(self.endpoint,))))
        try:
            pub = probe.declare_publisher(key)
            wait_until(lambda: bool(getattr(pub.matching_status, "matching", False)), timeout, f"a route to {key}")
        finally:
            probe.close()

    def close(self) -> None:
        self.session.close()


# --- processes ---------------------------------------------------------------------------------------------------
class Proc:
    """A `python -m dronestab ...` child whose stdout lines are collected by a thread (to wait on)."""

    def __init__(self, *args: str) -> None:
        self.p = subprocess.Popen(
            [sys.executable, "-m", "dronestab", *args], env=ENV, stdout=subprocess.PIPE, text=True, bufsize=1
        )
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._eof = False
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._eof = True
            self._cond.notify_all()

    def wait_line(self, pred: Callable[[str], bool], timeout: float, what: str) -> str:
        with self._cond:
            ok = self._cond.wait_for(lambda: self._eof or any(pred(x) for x in self.lines), timeout)
            hits = [x for x in self.lines if pred(x)]
            if not ok or not hits:
                raise AssertionError(f"timed out waiting for {what}; output so far:\n" + "\n".join(self.lines))
            return hits[-1]

    def stop(self, sig: int, timeout: float = 20.0) -> int:
        self.p.send_signal(sig)
        return self.wait(timeout)

    def wait(self, timeout: float) -> int:
        try:
            return self.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
            raise

    def output(self) -> str:
        with self._cond:
            self._cond.wait_for(lambda: self._eof, 5.0)
            return "\n".join(self.lines)


def _received(line: str) -> int:
    m = re.search(r"received (\d+)", line)
    return int(m.group(1)) if m else -1


def _start_recorder(path: Path, endpoint: str, bus_factory, *extra: str) -> Proc:
    rec = Proc("record", str(path), "--connect", endpoint, *extra)
    tester = bus_factory("tester")
    assert tester.wait_alive("recorder", 30.0), "the recorder never declared alive/recorder"
    return rec


def _read(path: Path) -> tuple[RecordingReader, list[RecordedMessage]]:
    reader = RecordingReader(path)
    return reader, list(reader)


# --- the round trip ----------------------------------------------------------------------------------------------
@pytest.mark.integration
def test_record_then_replay_round_trip(tmp_path, router_endpoint, bus_factory) -> None:
    path = tmp_path / "flight.mcap"
    rec = _start_recorder(path, router_endpoint, bus_factory)
    pub = Publisher(router_endpoint)
    try:
        pub.run(PUBLISH_S)
        n = len(pub.sent)
        # Every message reached the recorder (its progress line says so) before it is stopped.
        rec.wait_line(lambda x: _received(x) >= n, 10.0, f"the recorder to receive {n} messages")
    finally:
        pub.close()
    assert rec.stop(signal.SIGINT) == 0, rec.output()
    final = rec.wait_line(lambda x: "written" in x and x.startswith("recorder: received"), 5.0, "the final count")
    assert f"received {n} messages, written {n} " in final

    reader, msgs = _read(path)
    assert reader.complete and reader.end_reason == ""
    assert [(m.key, m.payload) for m in msgs] == [(s.key, s.payload) for s in pub.sent]  # all, same bytes, order
    log_times = [m.log_time_ns for m in msgs]
    assert log_times == sorted(log_times)
    for m in msgs:
        if split_key(m.key)[1] == UNKNOWN_TOPIC:  # type: ignore[index]
            assert m.schema is None and m.publish_time_ns == m.log_time_ns
        else:
            t_pub = msgspec.msgpack.decode(m.payload)["t_pub_ns"]
            assert m.publish_time_ns == t_pub <= m.log_time_ns
            assert m.schema is not None and m.schema.encoding == "jsonschema"

    # Replay into a fresh router (a separate bus) with a subscriber that notes arrival times.
    endpoint2 = f"tcp/127.0.0.1:{free_port()}"
    with open_router((endpoint2,)):
        col = Collector(endpoint2)
        try:
            col.wait_routed(topics.key("ardrone", "link/navdata"), 10.0)
            rep = Proc("replay", str(path), "--connect", endpoint2)
            assert rep.wait(60.0) == 0, rep.output()
            wait_until(lambda: len(col.got) >= n, 10.0, f"{n} replayed messages")
        finally:
            col.close()
    out = rep.output()
    assert f"sent {n} messages" in out and "complete file" in out, out
    assert [(k, p) for k, p, _ in col.got] == [(m.key, m.payload) for m in msgs]

    errors_ms = [
        abs((col.got[i][2] - col.got[i - 1][2]) - (msgs[i].log_time_ns - msgs[i - 1].log_time_ns)) / 1e6
        for i in range(1, n)
    ]
    median = statistics.median(errors_ms)
    p95 = statistics.quantiles(errors_ms, n=20)[-1]
    print(f"\nreplay timing |dt_replay - dt_original| over {n - 1} gaps: median {median:.3f} ms, p95 {p95:.3f} ms, "
          f"max {max(errors_ms):.3f} ms; {out.splitlines()[-1]}")  # fmt: skip
    assert median <= 2.0
    assert p95 <= 5.0


# --- a recorder killed mid-run -----------------------------------------------------------------------------------
@pytest.mark.integration
def test_killed_recorder_leaves_a_readable_file(tmp_path, router_endpoint, bus_factory, capsys) -> None:
    path = tmp_path / "crash.mcap"
    rec = _start_recorder(path, router_endpoint, bus_factory)
    pub = Publisher(router_endpoint)
    stop = threading.Event()
    worker = threading.Thread(target=pub.run, args=(10.0, stop))
    worker.start()
    try:
        wait_until(lambda: len(pub.sent) and pub.sent[-1].t_mono_ns - pub.sent[0].t_mono_ns > 2.5e9, 10, "2.5 s")
        kill_ns = time.monotonic_ns()
        assert rec.stop(signal.SIGKILL) == -signal.SIGKILL
    finally:
        stop.set()
        worker.join()
        pub.close()

    reader, msgs = _read(path)
    assert not reader.complete and reader.end_reason
    assert [(m.key, m.payload) for m in msgs] == [(s.key, s.payload) for s in pub.sent[: len(msgs)]]  # a prefix
    old = sum(1 for s in pub.sent if s.t_mono_ns < kill_ns - 1_000_000_000)
    assert len(msgs) >= old, f"recovered {len(msgs)} messages, {old} were published more than 1 s before the kill"

    assert cli_main(["record", "--info", str(path)]) == 1
    out = capsys.readouterr().out
    assert "TRUNCATED" in out and f"recovered {len(msgs)} messages" in out
    assert re.search(r"dronestab/ardrone/link/navdata\s+Navdata\s+\d+", out)

    # The truncated file replays too: only link/*, under another drone id, 4x faster.
    endpoint2 = f"tcp/127.0.0.1:{free_port()}"
    with open_router((endpoint2,)):
        col = Collector(endpoint2)
        try:
            col.wait_routed(topics.key("d2", "link/navdata"), 10.0)
            rep = Proc("replay", str(path), "--connect", endpoint2, "--only", "link/*", "--drone-id", "d2",
                       "--speed", "4")  # fmt: skip
            assert rep.wait(60.0) == 0, rep.output()
            want = [(swap_drone_id(m.key, "d2"), m.payload) for m in msgs if split_key(m.key)[1].startswith("link/")]  # type: ignore[index]
            wait_until(lambda: len(col.got) >= len(want), 10.0, "the replayed link/* messages")
        finally:
            col.close()
    assert [(k, p) for k, p, _ in col.got] == want
    assert "TRUNCATED file" in rep.output()


# --- pure pieces -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("topic", "patterns", "expected"),
    [
        ("link/video", (), True),
        ("link/video", ("link/*",), True),
        ("link/navdata", ("link/*",), True),
        ("sim/truth", ("link/*",), False),
        ("sim/truth", ("link/*", "sim/truth"), True),
        ("vision/map", ("vision/pose",), False),
        ("fusion/state", ("*/state",), True),
        ("Link/video", ("link/*",), False),  # case-sensitive, like Zenoh keys
    ],
)
def test_topic_filter(topic: str, patterns: tuple[str, ...], expected: bool) -> None:
    assert topic_matches(topic, patterns) is expected


def test_drone_id_swap(tmp_path) -> None:
    assert swap_drone_id("dronestab/ardrone/link/video", "d2") == "dronestab/d2/link/video"
    assert swap_drone_id("dronestab/ardrone/vision/map", None) == "dronestab/ardrone/vision/map"
    assert split_key("dronestab/a/b/c") == ("a", "b/c") and split_key("other/a/b") is None
    with pytest.raises(ValueError, match="drone id"):
        swap_drone_id("dronestab/ardrone/link/video", "bad id")
    with pytest.raises(ValueError, match="no drone id"):
        swap_drone_id("elsewhere/x", "d2")
    f = tmp_path / "x.mcap"
    f.write_bytes(b"")
    cfg = ReplayConfig(path=f, only=("link/*",), drone_id="d2")
    assert output_key("dronestab/ardrone/link/navdata", cfg) == "dronestab/d2/link/navdata"
    assert output_key("dronestab/ardrone/sim/truth", cfg) is None
    with pytest.raises(ValueError, match="speed"):
        ReplayConfig(path=f, speed=0.0)


def _write_sample(path: Path, chunk_size_b: int = 64 * 1024) -> list[tuple[str, bytes, int]]:
    """A small recording: navdata, video, an unknown key, and a navdata key carrying garbage."""
    written: list[tuple[str, bytes, int]] = []
    base = 1_700_000_000_000_000_000
    with open(path, "wb") as f:
        sink = McapSink(f, chunk_size_b=chunk_size_b, metadata={"key_expr": "dronestab/ardrone/**"})
        for i in range(200):
            t = base + i * 5_000_000
            item = [
                ("dronestab/ardrone/link/navdata", codec.encode(Navdata(sequence=i, t_pub_ns=t - 1000)), t),
                ("dronestab/ardrone/debug/blob", b"\x01\x02 not msgpack", t + 1),
            ][i % 2]
            if i % 20 == 0:
                item = ("dronestab/ardrone/link/video", codec.encode(VideoFrame(frame_number=i, data=b"x" * 3000)), t)
            if i == 7:
                item = ("dronestab/ardrone/link/navdata", b"\xc1garbage", t)
            sink.write(*item)
            written.append(item)
        sink.finish()
    return written


def test_schema_registration(tmp_path) -> None:
    path = tmp_path / "s.mcap"
    written = _write_sample(path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        by_topic = {c.topic: c for c in summary.channels.values()}
        assert set(by_topic) == {f"dronestab/ardrone/{t}" for t in ("link/navdata", "link/video", "debug/blob")}
        assert all(c.message_encoding == "msgpack" for c in by_topic.values())
        assert by_topic["dronestab/ardrone/debug/blob"].schema_id == 0
        assert by_topic["dronestab/ardrone/link/navdata"].metadata == {"drone_id": "ardrone",
                                                                        "relative_topic": "link/navdata"}  # fmt: skip
        for topic, msg_type in (("link/navdata", Navdata), ("link/video", VideoFrame)):
            schema = summary.schemas[by_topic[f"dronestab/ardrone/{topic}"].schema_id]
            assert (schema.name, schema.encoding) == (msg_type.__name__, "jsonschema")
            assert json.loads(schema.data) == schema_of(msg_type)
        assert len(summary.schemas) == 2
        assert summary.statistics is not None and summary.statistics.message_count == 200
        msgs = [(c.topic, m.data, m.log_time, m.publish_time) for _, c, m in reader.iter_messages(log_time_order=False)]
    assert [(k, p, t) for k, p, t, _ in msgs] == written
    for key, payload, t, t_pub in msgs:
        if key.endswith("navdata") and payload != b"\xc1garbage":
            assert t_pub == codec.decode(payload, Navdata).t_pub_ns == t - 1000
        elif not key.endswith("video"):
            assert t_pub == t  # no t_pub_ns to read: receipt time


def test_recorder_counts_and_filter(tmp_path) -> None:
    with open(tmp_path / "f.mcap", "wb") as f:
        rec = Recorder(McapSink(f), only=("link/*",))
        rec.start()
        rec.offer("dronestab/ardrone/link/navdata", codec.encode(Navdata()), 1)
        rec.offer("dronestab/ardrone/fusion/state", codec.encode(FusionState()), 2)
        rec.offer("dronestab/ardrone/link/video", codec.encode(VideoFrame()), 3)
        rec.close()
    assert (rec.received, rec.ignored, rec.written, rec.error) == (2, 1, 2, None)
    assert [m.key for m in RecordingReader(tmp_path / "f.mcap")] == [
        "dronestab/ardrone/link/navdata",
        "dronestab/ardrone/link/video",
    ]


def test_reader_stops_cleanly_wherever_the_file_is_cut(tmp_path) -> None:
    path = tmp_path / "full.mcap"
    written = _write_sample(path, chunk_size_b=1024)  # many small chunks
    data = path.read_bytes()
    reader, full = _read(path)
    assert reader.complete and len(full) == len(written)
    cut = tmp_path / "cut.mcap"
    last = 0
    for size in [*range(8, len(data), 61), len(data) - 1]:
        cut.write_bytes(data[:size])
        r, msgs = _read(cut)
        assert not r.complete and r.end_reason and r.end_offset <= size
        assert [(m.key, m.payload) for m in msgs] == [(k, p) for k, p, _ in written[: len(msgs)]]
        assert len(msgs) >= last  # more file, never fewer messages
        last = len(msgs)
    assert last == len(written)  # only the summary was missing


def test_reader_stops_cleanly_on_damage(tmp_path) -> None:
    path = tmp_path / "d.mcap"
    written = _write_sample(path, chunk_size_b=1024)
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0xFF  # a byte inside some chunk in the data section
    path.write_bytes(bytes(data))
    r, msgs = _read(path)
    assert not r.complete and r.end_reason
    assert 0 < len(msgs) < len(written)
    assert [(m.key, m.payload) for m in msgs] == [(k, p) for k, p, _ in written[: len(msgs)]]
    path.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        list(RecordingReader(path))
