"""Benchmark of the link service's hot paths and of the bus between two processes.

    .venv/bin/python -m dronestab.bench.link [--json out/bench/link.json] [--quick]

Measures, each against a baseline timed in the same run (ratios are time ratios: > 1 means slower than the
baseline):

1. navdata `parse_packet` [µs/packet] on the real 1916-byte full-mode capture, on a 500-byte demo-mode packet
   (header + Demo + VisionDetect + checksum: what the firmware sends by default) and on a 180-byte packet
   (header + Demo + Time + checksum). Baseline: `struct.unpack_from` of the 16-byte header plus the byte sum
   the checksum needs, the irreducible cost of touching a packet from Python.
2. PaVE framing [MB/s, 1 MB = 10^6 bytes]: the 5-record real capture repeated (≈5 MB) through
   `PaveStreamParser.feed` in 4096-byte chunks (as a TCP socket delivers it) and in one shot. Baseline: a
   `bytes.find(b"PaVE")` scan for every signature of the same buffer. Also H.264 decode [ms/frame] of the
   5 records with `H264Decoder` (gray output), for information.
3. Zenoh publish→receive latency between two processes (client → loopback router → client, the services'
   topology): a full-mode `Navdata` (≈500 bytes encoded) on `link/navdata` and a 230 kB `VideoFrame` on
   `link/video`, published with `Bus.publisher`, received with `Bus.subscribe` in a spawned child process that
   echoes each message back on `bench/echo/...` (ping-pong, one message in flight). One-way = RTT/2; also the
   one-way latency from the `t_pub_ns` stamps (both processes read the same wall clock), forward (bench →
   child) and back. Baseline column: `codec.encode` + `codec.decode` of the message alone, in process.

Batches of every measurement are interleaved with their baseline's so machine noise hits both alike; the JSON
keeps medians, p90/p99 and the machine description. Without `../shared/fixtures` the navdata full packet and the
PaVE records are built with `navdata.build_packet` / `pave.build_record` (random payloads: no H.264 decode), and
the output says so.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import multiprocessing
import random
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Final

import msgspec

from dronestab.bench.common import git_info, machine_info
from dronestab.bench.common import stats as _stats
from dronestab.bus import Bus, BusOptions, TypedPublisher, open_router
from schemas import codec, topics
from schemas.base import Message, now_ns
from schemas.geometry import Vec3
from schemas.navdata import Navdata
from schemas.video import VideoFrame
from services.link import navdata, pave
from services.link.pave import FrameType, PaveStreamParser
from services.link.video_decode import H264Decoder

REPO_ROOT: Final = Path(__file__).resolve().parents[2]
FIXTURES_DIR: Final = REPO_ROOT.parent / "shared" / "fixtures"
NAVDATA_FIXTURE: Final = FIXTURES_DIR / "navdata_full_landed.bin"
PAVE_FIXTURE: Final = FIXTURES_DIR / "pave68_front_camera.bin"
DEFAULT_JSON: Final = Path("out/bench/link.json")

BENCH_DRONE_ID: Final = "bench"
PING_SERVICE: Final = "bench-ping"
ECHO_SERVICE: Final = "bench-echo"
ECHO_TOPICS: Final = {"navdata": "bench/echo/navdata", "video": "bench/echo/video"}
VIDEO_PAYLOAD_BYTES: Final = 230_000  # [bytes] a large video I-frame-sized message
CHILD_IDLE_S: Final = 120.0  # [s] the echo child exits if the bench sends nothing for this long
_HEADER: Final = struct.Struct("<IIIi")


class BenchError(RuntimeError):
    """A benchmark could not run (child not ready, no echo, wrong fixture content)."""


@dataclass(frozen=True)
class BenchCounts:
    """Repetitions of every measurement. `FULL` takes ~30-40 s on 2 cores, `QUICK` ~5-10 s."""

    nav_batches: int = 60
    nav_batch_s: float = 0.010  # [s] target duration of one timed batch (calls per batch are calibrated)
    pave_repeat: int = 200  # capture repetitions in the stream (200 × 24971 B ≈ 5 MB)
    pave_runs: int = 15
    pave_chunk: int = 4096  # [bytes] TCP read size
    h264_runs: int = 50  # decoder runs over the 5 records (one more, discarded, warms FFmpeg up)
    zenoh_small: int = 2000  # measured navdata round trips
    zenoh_large: int = 300  # measured video round trips
    zenoh_warmup: int = 50  # round trips discarded before measuring, per message kind
    codec_batches: int = 30
    ready_timeout_s: float = 30.0  # [s] the echo child must be up and echoing within this
    echo_timeout_s: float = 5.0  # [s] one round trip counts as lost after this


FULL: Final = BenchCounts()
QUICK: Final = BenchCounts(
    nav_batches=10,
    nav_batch_s=0.003,
    pave_repeat=40,
    pave_runs=3,
    h264_runs=3,
    zenoh_small=100,
    zenoh_large=20,
    zenoh_warmup=10,
    codec_batches=5,
)


# --- statistics and timing -------------------------------------------------------------------------------------


def _calls_per_batch(fn: Callable[[], object], batch_s: float) -> int:
    """How many calls of fn fill about batch_s seconds (measured by doubling until 1/10 of it is filled)."""
    fn()
    n = 1
    while True:
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        dt = time.perf_counter_ns() - t0
        if dt >= batch_s * 1e8 or n >= 1 << 20:
            return max(1, int(batch_s * 1e9 * n / max(dt, 1)))
        n *= 2


def _interleaved_batches(fns: dict[str, Callable[[], object]], batches: int, batch_s: float) -> dict[str, list[float]]:
    """[µs/call] of every batch of every fn; batch i of each fn runs back to back so noise hits all alike."""
    per_batch = {name: _calls_per_batch(fn, batch_s) for name, fn in fns.items()}
    out: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(batches):
        for name, fn in fns.items():
            n = per_batch[name]
            t0 = time.perf_counter_ns()
            for _ in range(n):
                fn()
            out[name].append((time.perf_counter_ns() - t0) / n / 1e3)
    return out


# --- 1. navdata ------------------------------------------------------------------------------------------------


def _navdata_packets() -> tuple[dict[str, bytes], str]:
    """The packets to parse, and where the full one comes from."""
    state = 0x4F8000D0
    if NAVDATA_FIXTURE.is_file():
        full = NAVDATA_FIXTURE.read_bytes()
        source = f"real capture {NAVDATA_FIXTURE.name}"
    else:
        # Every SDK 2.0.1 option at its struct size, zero-filled: same layout and size as the real packet.
        options = [
            navdata.RawOption(tag=tag, data=bytes(size - navdata.OPTION_HEADER_SIZE)).pack()
            for tag, size in navdata.SDK201_OPTION_SIZES.items()
            if tag != navdata.OptionTag.CHECKSUM
        ]
        full = navdata.build_packet(state, 1000, 0, options)
        source = "BUILT with navdata.build_packet (fixture absent)"
    demo = navdata.Demo(
        ctrl_state=0x00020000,
        vbat_flying_percentage=50,
        theta=2974.0,
        phi=550.0,
        psi=1933.0,
        altitude=0,
        vx=0.0585,
        vy=-0.8818,
        vz=0.0,
        num_frames=0,
        detection_raw=bytes(104),
    ).pack()
    vision_detect = navdata.RawOption(
        tag=navdata.OptionTag.VISION_DETECT,
        data=bytes(navdata.SDK201_OPTION_SIZES[navdata.OptionTag.VISION_DETECT] - navdata.OPTION_HEADER_SIZE),
    ).pack()
    demo_state = state | navdata.ArdroneState.NAVDATA_DEMO
    packets = {
        "full": full,
        "demo": navdata.build_packet(demo_state, 1001, 0, [demo, vision_detect]),
        "demo_time": navdata.build_packet(demo_state, 1002, 0, [demo, navdata.Time.from_parts(362, 979125).pack()]),
    }
    for name, pkt in packets.items():
        if navdata.parse_packet(pkt).checksum_ok is not True:
            raise BenchError(f"navdata {name} packet does not parse with a valid checksum")
    return packets, source


def bench_navdata(counts: BenchCounts) -> dict[str, Any]:
    packets, source = _navdata_packets()
    out: dict[str, Any] = {"source_full": source, "packets": {}}
    for name, pkt in packets.items():

        def parse(pkt: bytes = pkt) -> object:
            return navdata.parse_packet(pkt)

        def baseline(pkt: bytes = pkt) -> object:
            return _HEADER.unpack_from(pkt, 0), sum(pkt) & 0xFFFFFFFF

        us = _interleaved_batches({"parse": parse, "baseline": baseline}, counts.nav_batches, counts.nav_batch_s)
        parse_s, base_s = _stats(us["parse"]), _stats(us["baseline"])
        out["packets"][name] = {
            "bytes": len(pkt),
            "parse_us": parse_s,
            "packets_per_s": 1e6 / parse_s["median"],
            "baseline_us": base_s,
            "ratio_vs_baseline": parse_s["median"] / base_s["median"],
        }
    return out


# --- 2. PaVE and H.264 -----------------------------------------------------------------------------------------


def _pave_capture() -> tuple[bytes, str, bool]:
    """(stream bytes, source, whether the payloads are real H.264)."""
    if PAVE_FIXTURE.is_file():
        return PAVE_FIXTURE.read_bytes(), f"real capture {PAVE_FIXTURE.name}", True
    rng = random.Random(5555)
    sizes = (10180, 3806, 3338, 3890, 3417)  # the real capture's payload sizes
    stream = b"".join(
        pave.build_record(
            rng.randbytes(size),
            frame_type=FrameType.P,
            frame_number=i,
            timestamp_ms=33 * i,
            header_size=pave.PAVE_HEADER_SIZE_FIRMWARE,
        )
        for i, size in enumerate(sizes)
    )
    return stream, "BUILT with pave.build_record, random payloads (fixture absent)", False


def bench_pave(counts: BenchCounts) -> tuple[dict[str, Any], dict[str, Any]]:
    capture, source, real_h264 = _pave_capture()
    records = PaveStreamParser().feed(capture)
    stream = capture * counts.pave_repeat
    expected = len(records) * counts.pave_repeat
    view = memoryview(stream)
    chunk = counts.pave_chunk
    mbps: dict[str, list[float]] = {"chunked": [], "one_shot": [], "baseline_find": []}
    signatures = 0
    for _ in range(counts.pave_runs):
        parser = PaveStreamParser()
        got = 0
        t0 = time.perf_counter_ns()
        for i in range(0, len(stream), chunk):
            got += len(parser.feed(view[i : i + chunk]))
        mbps["chunked"].append(len(stream) / 1e6 / ((time.perf_counter_ns() - t0) / 1e9))
        if got != expected:
            raise BenchError(f"PaVE chunked parse returned {got} records, expected {expected}")

        parser = PaveStreamParser()
        t0 = time.perf_counter_ns()
        got = len(parser.feed(stream))
        mbps["one_shot"].append(len(stream) / 1e6 / ((time.perf_counter_ns() - t0) / 1e9))
        if got != expected:
            raise BenchError(f"PaVE one-shot parse returned {got} records, expected {expected}")

        t0 = time.perf_counter_ns()
        signatures = 0
        pos = stream.find(pave.PAVE_SIGNATURE)
        while pos >= 0:
            signatures += 1
            pos = stream.find(pave.PAVE_SIGNATURE, pos + 1)
        mbps["baseline_find"].append(len(stream) / 1e6 / ((time.perf_counter_ns() - t0) / 1e9))
    base = _stats(mbps["baseline_find"])
    pave_out: dict[str, Any] = {
        "source": source,
        "stream_bytes": len(stream),
        "records": expected,
        "chunk_bytes": chunk,
        "baseline_signatures_found": signatures,
        "baseline_find_mb_s": base,
    }
    for name in ("chunked", "one_shot"):
        s = _stats(mbps[name])
        pave_out[name] = {"mb_s": s, "ratio_vs_baseline": base["median"] / s["median"]}

    h264: dict[str, Any] = {"source": source}
    if not real_h264:
        h264["skipped"] = "no real H.264 capture"
        return pave_out, h264
    all_ms: list[float] = []
    idr_ms: list[float] = []
    p_ms: list[float] = []
    for run in range(counts.h264_runs + 1):  # run 0 warms FFmpeg up and is discarded
        decoder = H264Decoder("gray")
        for rec in records:
            t0 = time.perf_counter_ns()
            frames = decoder.decode(rec.payload, rec.header.frame_type)
            ms = (time.perf_counter_ns() - t0) / 1e6
            if len(frames) != 1:
                raise BenchError(f"H.264 record {rec.header.frame_number} gave {len(frames)} frames, expected 1")
            if run:
                all_ms.append(ms)
                (idr_ms if rec.header.frame_type == FrameType.IDR else p_ms).append(ms)
    h264.update(
        {
            "frames_per_run": len(records),
            "runs": counts.h264_runs,
            "width": frames[0].width,
            "height": frames[0].height,
            "ms_per_frame": _stats(all_ms),
            "idr_ms": _stats(idr_ms),
            "p_ms": _stats(p_ms),
        }
    )
    return pave_out, h264


# --- 3. Zenoh between two processes ----------------------------------------------------------------------------


def _navdata_message() -> Navdata:
    """A full-mode Navdata as the link publishes it (every optional field set)."""
    return Navdata(
        t_sample_ns=now_ns(),
        sequence=0,
        drone_time_s=362.979125,
        state_flags=0x4F8000D0,
        ctrl_state=0x00020000,
        ctrl_state_name="LANDED",
        battery_pct=50.0,
        roll=0.0096,
        pitch=-0.0519,
        yaw=-0.0337,
        altitude=0.0,
        v_body=Vec3(5.85e-5, 8.818e-4, 0.0),
        acc_body=Vec3(0.12, -0.05, 9.79),
        gyro_body=Vec3(0.0012, -0.0021, 0.0004),
        magneto_body=Vec3(-41.0, 12.0, -83.0),
        pressure_pa=101_325.0,
        wind_speed=0.0,
        wind_angle=0.0,
        wifi_link_quality=1,
    )


def _video_message() -> VideoFrame:
    return VideoFrame(
        t_sample_ns=now_ns(),
        frame_number=0,
        drone_timestamp_ms=362_979,
        frame_type=int(FrameType.IDR),
        width=640,
        height=360,
        encoded_width=640,
        encoded_height=368,
        data=random.Random(230).randbytes(VIDEO_PAYLOAD_BYTES),
    )


def _with_seq(kind: str, msg: Message, seq: int) -> Message:
    if kind == "navdata":
        return msgspec.structs.replace(msg, sequence=seq)
    return msgspec.structs.replace(msg, frame_number=seq)


def _seq_of(msg: Message) -> int:
    if isinstance(msg, Navdata):
        return msg.sequence
    if isinstance(msg, VideoFrame):
        return msg.frame_number
    raise TypeError(f"no sequence number in {type(msg).__name__}")


def _echo_child(endpoint: str, conn: Connection) -> None:
    """The child process: subscribe to link/navdata and link/video, note the one-way latency from each message's
    `t_pub_ns`, publish the message back on its echo topic. Serves "report" and "stop" on the pipe."""
    bus = Bus.open(BusOptions(connect=(endpoint,)), BENCH_DRONE_ID, ECHO_SERVICE)
    forward: dict[str, dict[int, int]] = {"navdata": {}, "video": {}}  # seq -> [ns] receive - t_pub_ns
    try:
        echo_nav = bus.publisher(ECHO_TOPICS["navdata"], Navdata)
        echo_video = bus.publisher(ECHO_TOPICS["video"], VideoFrame)

        def on_navdata(msg: Navdata) -> None:
            forward["navdata"][msg.sequence] = now_ns() - msg.t_pub_ns
            echo_nav.put(msg)

        def on_video(msg: VideoFrame) -> None:
            forward["video"][msg.frame_number] = now_ns() - msg.t_pub_ns
            echo_video.put(msg)

        bus.subscribe(topics.LINK_NAVDATA, Navdata, on_navdata)
        bus.subscribe(topics.LINK_VIDEO, VideoFrame, on_video)
        conn.send("ready")
        while conn.poll(CHILD_IDLE_S):
            command = conn.recv()
            if command == "report":
                conn.send({kind: dict(seqs) for kind, seqs in forward.items()})
            elif command == "stop":
                break
    except (EOFError, OSError):
        pass  # the bench went away: just leave
    finally:
        bus.close()
        conn.close()


class _EchoSink:
    """Bench side of the ping-pong: the callback notes when the echo of the awaited sequence number arrived."""

    def __init__(self) -> None:
        self.expected = -1
        self.event = threading.Event()
        self.t_recv_ns = 0  # perf_counter_ns at receipt (after decode)
        self.back_ns = 0  # [ns] receipt wall clock - the echo's t_pub_ns

    def on_echo(self, msg: Message) -> None:
        t = time.perf_counter_ns()
        wall = now_ns()
        if _seq_of(msg) == self.expected:
            self.t_recv_ns = t
            self.back_ns = wall - msg.t_pub_ns
            self.event.set()


def _round_trip(pub: TypedPublisher[Any], sink: _EchoSink, msg: Message, seq: int, timeout_s: float) -> int | None:
    """Publish one message, wait for its echo; [ns] round trip or None if it did not come back in time."""
    sink.expected = seq
    sink.event.clear()
    t0 = time.perf_counter_ns()
    pub.put(msg)
    if not sink.event.wait(timeout_s):
        return None
    return sink.t_recv_ns - t0


def _free_loopback_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_ready(proc: multiprocessing.process.BaseProcess, conn: Connection, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if conn.poll(0.1):
            if conn.recv() == "ready":
                return
        elif not proc.is_alive():
            raise BenchError(f"the echo child exited with code {proc.exitcode} before it was ready")
    raise BenchError(f"the echo child was not ready within {timeout_s} s")


def _stop_child(proc: multiprocessing.process.BaseProcess, conn: Connection) -> None:
    with contextlib.suppress(OSError, ValueError):
        conn.send("stop")
    proc.join(timeout=5.0)
    if proc.is_alive():
        proc.terminate()
        proc.join(timeout=3.0)
    if proc.is_alive():
        proc.kill()
        proc.join(timeout=3.0)
    conn.close()


def bench_zenoh(counts: BenchCounts) -> dict[str, Any]:
    messages: dict[str, Message] = {"navdata": _navdata_message(), "video": _video_message()}
    types: dict[str, type[Message]] = {"navdata": Navdata, "video": VideoFrame}
    ping_topics = {"navdata": topics.LINK_NAVDATA, "video": topics.LINK_VIDEO}
    n_measured = {"navdata": counts.zenoh_small, "video": counts.zenoh_large}

    out: dict[str, Any] = {"topology": "client -> loopback TCP router -> client, child process (spawn)"}
    for kind, msg in messages.items():

        def enc_dec(msg: Message = msg, msg_type: type[Message] = types[kind]) -> object:
            return codec.decode(codec.encode(msg), msg_type)

        out[kind] = {
            "payload_bytes": len(codec.encode(msg)),
            "encode_decode_us": _stats(
                _interleaved_batches({"c": enc_dec}, counts.codec_batches, counts.nav_batch_s)["c"]
            ),
        }

    endpoint = f"tcp/127.0.0.1:{_free_loopback_port()}"
    out["router"] = endpoint
    ctx = multiprocessing.get_context("spawn")
    with open_router(listen=(endpoint,)):
        conn, child_conn = ctx.Pipe()
        proc = ctx.Process(target=_echo_child, args=(endpoint, child_conn), name="dronestab-bench-echo", daemon=True)
        bus: Bus | None = None
        proc.start()
        child_conn.close()
        try:
            bus = Bus.open(BusOptions(connect=(endpoint,)), BENCH_DRONE_ID, PING_SERVICE)
            sinks = {kind: _EchoSink() for kind in messages}
            pubs: dict[str, TypedPublisher[Any]] = {}
            for kind in messages:
                bus.subscribe(ECHO_TOPICS[kind], types[kind], sinks[kind].on_echo)
                pubs[kind] = bus.publisher(ping_topics[kind], types[kind])
            _wait_ready(proc, conn, counts.ready_timeout_s)
            if not bus.wait_alive(ECHO_SERVICE, counts.ready_timeout_s):
                raise BenchError("the echo child's liveliness token never appeared")
            measured_seqs: dict[str, range] = {}
            for kind, msg in messages.items():
                # Readiness of the whole path: ping until one echo comes back (declarations propagate through
                # the router asynchronously), every wait bounded.
                seq = 0
                deadline = time.monotonic() + counts.ready_timeout_s
                while _round_trip(pubs[kind], sinks[kind], _with_seq(kind, msg, seq), seq, 0.2) is None:
                    seq += 1
                    if time.monotonic() > deadline:
                        raise BenchError(f"no {kind} echo within {counts.ready_timeout_s} s")
                for _ in range(counts.zenoh_warmup):
                    seq += 1
                    _round_trip(pubs[kind], sinks[kind], _with_seq(kind, msg, seq), seq, counts.echo_timeout_s)
                first = seq + 1
                measured_seqs[kind] = range(first, first + n_measured[kind])
                rtt_ns: list[int] = []
                back_ns: list[int] = []
                for seq in measured_seqs[kind]:
                    one = _with_seq(kind, msg, seq)  # built before the clock starts
                    rtt = _round_trip(pubs[kind], sinks[kind], one, seq, counts.echo_timeout_s)
                    if rtt is not None:
                        rtt_ns.append(rtt)
                        back_ns.append(sinks[kind].back_ns)
                out[kind].update(
                    {
                        "n": len(rtt_ns),
                        "lost": n_measured[kind] - len(rtt_ns),
                        "warmup": counts.zenoh_warmup,
                        "rtt_us": _stats([v / 1e3 for v in rtt_ns]),
                        "one_way_rtt_half_us": _stats([v / 2e3 for v in rtt_ns]),
                        "stamp_one_way_back_us": _stats([v / 1e3 for v in back_ns]),
                    }
                )
            conn.send("report")
            if not conn.poll(counts.ready_timeout_s):
                raise BenchError("the echo child did not send its report")
            forward: dict[str, dict[int, int]] = conn.recv()
            for kind, seqs in measured_seqs.items():
                fwd = [forward[kind][s] / 1e3 for s in seqs if s in forward[kind]]
                out[kind]["stamp_one_way_forward_us"] = _stats(fwd)
        finally:
            _stop_child(proc, conn)
            if bus is not None:
                bus.close()
    out["child_exitcode"] = proc.exitcode
    return out


# --- machine, table, entry point -------------------------------------------------------------------------------


def _table(r: dict[str, Any]) -> str:
    m = r["machine"]
    p = m["packages"]
    lines = [
        f"dronestab link bench  {r['date']}  {'QUICK' if r['quick'] else 'full'} run, {r['elapsed_s']:.1f} s",
        f"{m['cpu_count']} CPUs ({m['cpu_model']}), load {m['loadavg_before']}, Python {m['python']}, "
        f"zenoh {p['eclipse-zenoh']}, msgspec {p['msgspec']}, av {p['av']} (FFmpeg {m['ffmpeg']})",
        f"git {r['git']['commit']}{' (dirty tree)' if r['git']['dirty'] else ''}",
        "",
        f"1. navdata parse_packet  (full packet: {r['navdata_parse']['source_full']})",
        f"   {'packet':<28}{'bytes':>6}{'median µs':>11}{'p90 µs':>9}{'packets/s':>11}{'baseline µs':>13}{'ratio':>7}",
    ]
    labels = {
        "full": "full mode (all options)",
        "demo": "demo (Demo+VisionDetect)",
        "demo_time": "Demo+Time",
    }
    for name, row in r["navdata_parse"]["packets"].items():
        lines.append(
            f"   {labels.get(name, name):<28}{row['bytes']:>6}{row['parse_us']['median']:>11.2f}"
            f"{row['parse_us']['p90']:>9.2f}{row['packets_per_s']:>11.0f}{row['baseline_us']['median']:>13.3f}"
            f"{row['ratio_vs_baseline']:>6.1f}x"
        )
    pv = r["pave"]
    lines += [
        "   baseline: struct.unpack_from of the 16-byte header + byte sum of the packet",
        "",
        f"2. PaVE framing  ({pv['source']}; {pv['stream_bytes'] / 1e6:.2f} MB, {pv['records']} records)",
        f"   {'feed':<28}{'MB/s median':>12}{'min':>9}{'max':>9}{'find MB/s':>11}{'ratio':>8}",
    ]
    base = pv["baseline_find_mb_s"]
    for name, label in (("chunked", f"{pv['chunk_bytes']}-byte chunks"), ("one_shot", "one shot")):
        s = pv[name]["mb_s"]
        lines.append(
            f"   {label:<28}{s['median']:>12.1f}{s['min']:>9.1f}{s['max']:>9.1f}{base['median']:>11.0f}"
            f"{pv[name]['ratio_vs_baseline']:>7.1f}x"
        )
    h = r["h264_decode"]
    lines.append("   baseline: bytes.find(b'PaVE') over the whole buffer, every signature")
    if "skipped" in h:
        lines.append(f"   H.264 decode: skipped ({h['skipped']})")
    else:
        lines.append(
            f"   H.264 decode {h['width']}x{h['height']} gray: {h['ms_per_frame']['median']:.2f} ms/frame median "
            f"(IDR {h['idr_ms']['median']:.2f} ms, P {h['p_ms']['median']:.2f} ms; {h['runs']} runs × "
            f"{h['frames_per_run']} frames)"
        )
    z = r["zenoh"]
    lines += [
        "",
        f"3. Zenoh publish→receive, 2 processes ({z['topology']}, {z['router']})",
        f"   {'message':<22}{'bytes':>8}{'n':>5}{'lost':>5}{'RTT/2 med':>11}{'RTT/2 p99':>11}"
        f"{'stamp fwd med':>15}{'fwd p99':>9}{'back med':>10}{'enc+dec':>9}",
    ]
    for kind, label in (("navdata", "Navdata (link/navdata)"), ("video", "VideoFrame (link/video)")):
        k = z[kind]
        lines.append(
            f"   {label:<22}{k['payload_bytes']:>8}{k['n']:>5}{k['lost']:>5}{k['one_way_rtt_half_us']['median']:>11.0f}"
            f"{k['one_way_rtt_half_us']['p99']:>11.0f}{k['stamp_one_way_forward_us']['median']:>15.0f}"
            f"{k['stamp_one_way_forward_us']['p99']:>9.0f}{k['stamp_one_way_back_us']['median']:>10.0f}"
            f"{k['encode_decode_us']['median']:>9.1f}"
        )
    lines.append(
        "   all µs; one-way = RTT/2; stamp = receiver wall clock - t_pub_ns (fwd bench→child, back child→bench);"
    )
    lines.append("   enc+dec = codec.encode + codec.decode of the message alone, in process")
    return "\n".join(lines)


def run(out_json: Path | None, quick: bool = False, counts: BenchCounts | None = None) -> dict[str, Any]:
    """Run every measurement, print the table, write the JSON (if out_json) and return the results."""
    counts = counts or (QUICK if quick else FULL)
    t0 = time.monotonic()
    result: dict[str, Any] = {
        "benchmark": "dronestab.bench.link",
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "quick": quick,
        "counts": dataclasses.asdict(counts),
        "machine": machine_info(),
        "git": git_info(),
    }
    result["navdata_parse"] = bench_navdata(counts)
    result["pave"], result["h264_decode"] = bench_pave(counts)
    result["zenoh"] = bench_zenoh(counts)
    result["elapsed_s"] = time.monotonic() - t0
    print(_table(result), flush=True)
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {out_json}")
    return result


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dronestab.bench.link", description=(__doc__ or "").split("\n\n")[0]
    )
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON, help=f"results file (default {DEFAULT_JSON})")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (~10 s instead of ~40 s)")
    args = parser.parse_args(argv)
    try:
        run(args.json, quick=args.quick)
    except BenchError as exc:
        print(f"benchmark failed: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
