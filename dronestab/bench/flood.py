"""`dronestab bench flood`: does a flood of small messages on unrelated bus keys slow down or drop the control loop?

    .venv/bin/dronestab bench flood [--rate 10000] [--seconds 20] [--processes 1] [--json out/bench/flood.json]

The closed loop of tests/integration/test_hold_mock_link.py: a router in this process, `dronestab link --mock
college-room --oracle-vision --no-video --navdata-mode full` (the simulator inside the link, the stand-in visual
pose, 200 Hz navdata as `eval hold` flies), `dronestab fusion` and `dronestab control`, each its own process;
take off, wait until fusion uses the visual pose, hold (`ops/hold`). Then two phases of `--seconds`
each in the same run:

1. baseline: the loop alone;
2. flood: `--processes` flooder processes (this module, `flooder` role) put `--rate` messages/s in total, 48-byte
   payloads round-robin over `--keys` keys `dronestab/<id>/flood/<process>/<n>`, paced in 1 ms batches, while a
   counting sink process (`sink` role) subscribes to `dronestab/<id>/flood/**`.

The sink is what makes the flood real: a Zenoh 1.x client does not send a put that no subscriber matches (write-side
filtering), so without it the flood would never leave the flooders. With it every flood message crosses the router
to the sink — and to nothing else: fusion and control subscribe to their own keys only, and the only wildcard
subscribers in the stack are the recorder (`dronestab/<id>/**`, not running here: recording everything under a flood
is what the recorder count check is about) and the `bus list`/`bus echo` tools.

Per phase, from this process's own subscriptions (`fusion/state`, `control/command`, `link/status`): the
state→command latency (a command's t_pub − the t_pub of the newest fusion/state published before the command's
t_sample_ns, as `dronestab eval hold`'s `state_to_command_ms`; hover commands left out) median / p99 / max, the
command and state rates, `control/command` sequence gaps (ControlCommand.sequence is +1 per command: a gap is a
command this subscriber never got), the link's hover fallbacks (sender ticks with no fresh command) — and for the
flood the rate the flooders achieved (puts/s) and the rate the sink received. Criteria (issue 7): flood p99 ≤ 5 ms,
0 gaps.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dronestab.bench.common import result_header, stats
from dronestab.bus import Bus, BusOptions, make_config, open_router
from schemas import ControlCommand, ControlStatus, FusionState, LinkStatus, Navdata, OpsRequest, topics
from services.eval.hold import _free_port, _spawn, _stop
from services.ops.mission import hold_here

DRONE_ID = "ardrone"
PAYLOAD_B = 48  # [B] one flood message
BATCH_PERIOD_S = 0.001  # [s] the flooders' pacing step
P99_LIMIT_MS = 5.0  # [ms] the limit on the state→command latency p99 under the flood
READY_TIMEOUT_S = 20.0  # [s] for a flooder or the sink to declare itself


@dataclass
class Phase:
    name: str
    seconds: float = 0.0  # [s] measured
    commands: int = 0
    command_rate_hz: float = math.nan
    state_rate_hz: float = math.nan
    latency_ms: dict[str, float] = field(default_factory=dict)  # stats(): median, p90, p99, min, max, n
    sequence_gaps: int = 0  # commands missing between the first and last sequence seen
    sequence_backwards: int = 0  # a sequence not above the one before (a restarted controller, reordering)
    hover_fallbacks: int = 0  # link sender ticks without a fresh command during the phase
    flood_sent: int = 0
    flood_rate_hz: float = 0.0  # achieved by the flooders
    flood_received: int = 0
    flood_received_rate_hz: float = 0.0  # at the sink


def state_to_command_latencies_ms(states: Sequence[FusionState], commands: Sequence[ControlCommand]) -> list[float]:
    """[ms] Per motion command: its t_pub − the t_pub of the newest state published before its t_sample_ns (the
    state the controller answered; `services.eval.hold.state_to_command_ms` is the median of these)."""
    pubs = np.array(sorted(s.t_pub_ns for s in states if s.t_pub_ns > 0), dtype=np.int64)
    out: list[float] = []
    if not len(pubs):
        return out
    for c in commands:
        i = int(np.searchsorted(pubs, c.t_sample_ns, side="right")) - 1
        if i >= 0 and c.t_pub_ns > 0 and not c.hover:
            out.append((c.t_pub_ns - int(pubs[i])) / 1e6)
    return out


def sequence_gaps(sequences: Sequence[int]) -> tuple[int, int]:
    """(missing numbers between consecutive sequences, steps that did not go up) of a sender's +1 counter."""
    gaps = back = 0
    for a, b in itertools.pairwise(sequences):
        if b > a:
            gaps += b - a - 1
        else:
            back += 1
    return gaps, back


# --- the flooder and the sink (their own processes) ------------------------------------------------------------------
def _ready(role: str) -> None:
    print(json.dumps({"ready": role, "t_ns": time.time_ns()}), flush=True)


def run_flooder(connect: str, rate_hz: float, seconds: float, keys: int, index: int) -> dict[str, Any]:
    """Put `rate_hz` messages/s for `seconds` round-robin on `keys` keys, paced in BATCH_PERIOD_S batches."""
    import zenoh

    session = zenoh.open(make_config(BusOptions(connect=(connect,))))
    try:
        pubs = [session.declare_publisher(topics.key(DRONE_ID, f"flood/{index}/{n}"),
                                          congestion_control=zenoh.CongestionControl.DROP)
                for n in range(keys)]  # fmt: skip
        payload = bytes(range(PAYLOAD_B))
        _ready("flooder")
        sent, t0, t0_ns = 0, time.monotonic(), time.time_ns()
        cpu0 = time.process_time()
        late_batches = 0
        while (elapsed := time.monotonic() - t0) < seconds:
            due = int(rate_hz * elapsed)
            if due - sent > rate_hz * 10 * BATCH_PERIOD_S:
                late_batches += 1  # more than 10 batches behind: the publisher cannot keep up
            while sent < due:
                pubs[sent % keys].put(payload)
                sent += 1
            time.sleep(BATCH_PERIOD_S)
        t1_ns = time.time_ns()
        cpu = time.process_time() - cpu0
        return {"sent": sent, "t0_ns": t0_ns, "t1_ns": t1_ns, "rate_hz": sent / ((t1_ns - t0_ns) / 1e9),
                "cpu_s": cpu, "late_batches": late_batches}  # fmt: skip
    finally:
        session.close()


def run_sink(connect: str, stop: threading.Event) -> dict[str, Any]:
    """Count every message on `flood/**` until `stop`; first and last receipt times."""
    import zenoh

    lock = threading.Lock()
    box = {"received": 0, "first_ns": 0, "last_ns": 0}

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.time_ns()
        with lock:
            box["received"] += 1
            box["first_ns"] = box["first_ns"] or now
            box["last_ns"] = now

    session = zenoh.open(make_config(BusOptions(connect=(connect,))))
    try:
        sub = session.declare_subscriber(topics.key(DRONE_ID, "flood/**"), on_sample)
        _ready("sink")
        while not stop.wait(0.2):  # woken by the SIGTERM handler of the main thread
            pass
        sub.undeclare()
    finally:
        session.close()
    return dict(box)


# --- the benchmark ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FloodOptions:
    rate_hz: float = 10_000.0
    seconds: float = 20.0
    processes: int = 1
    keys: int = 100

    def __post_init__(self) -> None:
        if not 1.0 <= self.rate_hz <= 200_000.0:
            raise ValueError(f"rate {self.rate_hz} msg/s must be in [1, 200000]")
        if not 2.0 <= self.seconds <= 600.0:
            raise ValueError(f"phase length {self.seconds} s must be in [2, 600] s")
        if not 1 <= self.processes <= 8:
            raise ValueError(f"flooder processes {self.processes} must be in [1, 8]")
        if not 1 <= self.keys <= 10_000:
            raise ValueError(f"keys {self.keys} must be in [1, 10000]")


def _role(args: list[str], endpoint: str, log: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "dronestab.bench.flood", *args, "--connect", endpoint],
        stdout=subprocess.PIPE, stderr=log.open("ab"), text=True, env={**os.environ, "RUST_LOG": "error"},
    )  # fmt: skip


def _wait_ready(proc: subprocess.Popen[str], what: str) -> None:
    """Block on the process's first output line (its `ready`), bounded by the process exiting."""
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line or "ready" not in line:
        raise RuntimeError(f"{what} did not start (exit {proc.poll()}): {line!r}")


def _result(proc: subprocess.Popen[str], timeout_s: float) -> dict[str, Any]:
    out, _ = proc.communicate(timeout=timeout_s)
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    return dict(json.loads(lines[-1])) if lines else {}


class _Loop:
    """The closed loop's streams as this process sees them."""

    def __init__(self, bus: Bus) -> None:
        self.states = bus.subscribe_fifo("fusion/state", FusionState, maxlen=200_000)
        self.commands = bus.subscribe_fifo("control/command", ControlCommand, maxlen=200_000)
        self.link = bus.subscribe_latest("link/status", LinkStatus)

    def drain(self) -> tuple[list[FusionState], list[ControlCommand]]:
        s: list[FusionState] = []
        c: list[ControlCommand] = []
        while (m := self.states.get()) is not None:
            s.append(m)
        while (k := self.commands.get()) is not None:
            c.append(k)
        return s, c


def _measure(name: str, loop: _Loop, t0_ns: int, t1_ns: int, fallbacks0: int) -> Phase:
    states, commands = loop.drain()
    states = [s for s in states if t0_ns <= s.t_pub_ns <= t1_ns]
    commands = [c for c in commands if t0_ns <= c.t_pub_ns <= t1_ns]
    secs = (t1_ns - t0_ns) / 1e9
    ph = Phase(name, secs, len(commands), len(commands) / secs, len(states) / secs)
    lat = state_to_command_latencies_ms(states, commands)
    if lat:
        ph.latency_ms = stats(lat)
    ph.sequence_gaps, ph.sequence_backwards = sequence_gaps([c.sequence for c in commands])
    ls = loop.link.get()
    ph.hover_fallbacks = (ls.hover_fallbacks if ls is not None else 0) - fallbacks0
    return ph


def _fallbacks(loop: _Loop) -> int:
    ls = loop.link.get()
    return ls.hover_fallbacks if ls is not None else 0


def _take_off_and_hold(bus: Bus) -> str:
    for service in ("link", "fusion", "control"):
        if not bus.wait_alive(service, 30.0):
            return f"{service} never came up"
    nav = bus.subscribe_latest("link/navdata", Navdata)
    state = bus.subscribe_latest("fusion/state", FusionState)
    status = bus.subscribe_latest("control/status", ControlStatus)
    if nav.wait_newer(0, timeout=20.0)[0] is None:
        return "no navdata"
    up = bus.request("takeoff", OpsRequest(verb="takeoff", timeout_s=15.0), timeout_s=16.0)
    if not up.ok:
        return f"takeoff: {up.message}"
    deadline = time.monotonic() + 15.0
    while not ((s := state.get()) is not None and s.vision_used):  # the oracle's pose in use: hold may be asked
        if time.monotonic() > deadline:
            return "fusion never used the visual pose"
        state.wait_newer(state.count, timeout=0.5)
    hold = hold_here(bus, lambda r: None)
    if not hold.ok:
        return f"hold: {hold.message}"
    while not ((st := status.get()) is not None and st.mode == "hold" and not st.hovering_reason):
        if time.monotonic() > deadline + 10.0:
            return "control never held in its own loop"
        status.wait_newer(status.count, timeout=0.5)
    return ""


def run(opts: FloodOptions, work: Path) -> dict[str, Any]:
    work.mkdir(parents=True, exist_ok=True)
    log = work / "flood.log"
    log.write_bytes(b"")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    out: dict[str, Any] = {**result_header("flood", False), "options": asdict(opts), "phases": [], "ok": False}
    procs: list[subprocess.Popen[bytes]] = []
    with open_router((endpoint,)):
        link = [
            "link",
            "--mock",
            "college-room",
            "--seed",
            "1",
            "--oracle-vision",
            "--no-video",
            "--navdata-mode",
            "full",
        ]
        for argv in (link, ["fusion"], ["control"]):
            procs.append(_spawn(argv, endpoint, log))
        bus = Bus.open(BusOptions(connect=(endpoint,)), DRONE_ID, "bench", wait_s=10.0)
        try:
            why = _take_off_and_hold(bus)
            if why:
                out["message"] = why
                return out
            loop = _Loop(bus)
            loop.drain()
            fb0, t0 = _fallbacks(loop), time.time_ns()
            time.sleep(opts.seconds)
            base = _measure("baseline", loop, t0, time.time_ns(), fb0)
            sink = _role(["sink"], endpoint, log)
            _wait_ready(sink, "the flood sink")
            flooders = [_role(["flooder", "--rate", str(opts.rate_hz / opts.processes), "--seconds",
                               str(opts.seconds), "--keys", str(opts.keys), "--index", str(i)], endpoint, log)
                        for i in range(opts.processes)]  # fmt: skip
            for f in flooders:
                _wait_ready(f, "a flooder")
            loop.drain()
            fb0, t0 = _fallbacks(loop), time.time_ns()
            sent = [_result(f, opts.seconds + 30.0) for f in flooders]
            t1 = time.time_ns()
            flood = _measure("flood", loop, t0, t1, fb0)
            sink.send_signal(signal.SIGTERM)
            got = _result(sink, 15.0)
            flood.flood_sent = sum(int(s.get("sent", 0)) for s in sent)
            flood.flood_rate_hz = sum(float(s.get("rate_hz", 0.0)) for s in sent)
            flood.flood_received = int(got.get("received", 0))
            if got.get("last_ns") and got.get("first_ns"):
                span = (int(got["last_ns"]) - int(got["first_ns"])) / 1e9
                flood.flood_received_rate_hz = flood.flood_received / span if span > 0 else 0.0
            out["flooders"], out["sink"] = sent, got
            out["phases"] = [asdict(base), asdict(flood)]
            p99 = flood.latency_ms.get("p99", math.inf)
            out["criteria"] = {"flood_p99_le_5ms": p99 <= P99_LIMIT_MS, "no_command_gaps": flood.sequence_gaps == 0,
                               "flood_rate_reached": flood.flood_rate_hz >= 0.95 * opts.rate_hz}  # fmt: skip
            out["ok"] = all(out["criteria"].values())
            bus.request("land", OpsRequest(verb="land", timeout_s=10.0), timeout_s=11.0)
        finally:
            bus.close()
            _stop(procs)
    return out


def format_table(r: dict[str, Any]) -> str:
    o = r["options"]
    lines = [f"flood: {o['rate_hz']:.0f} msg/s of {PAYLOAD_B} B on {o['keys'] * o['processes']} unrelated keys "
             f"({o['processes']} process(es)), {o['seconds']:g} s per phase; mock link, fusion, control"]  # fmt: skip
    if not r["phases"]:
        return "\n".join([*lines, f"FAILED: {r.get('message', '')}"])
    lines.append(f"{'phase':<9} {'cmds':>6} {'cmd Hz':>7} {'state Hz':>9} {'lat p50':>8} {'p99':>7} {'max':>7} "
                 f"{'gaps':>5} {'fallbk':>7} {'flood sent/s':>13} {'recv/s':>9}")  # fmt: skip
    for p in r["phases"]:
        lat = p["latency_ms"]
        lines.append(
            f"{p['name']:<9} {p['commands']:>6} {p['command_rate_hz']:>7.1f} {p['state_rate_hz']:>9.1f} "
            f"{lat.get('median', math.nan):>8.2f} {lat.get('p99', math.nan):>7.2f} {lat.get('max', math.nan):>7.2f} "
            f"{p['sequence_gaps']:>5} {p['hover_fallbacks']:>7} {p['flood_rate_hz']:>13.0f} "
            f"{p['flood_received_rate_hz']:>9.0f}"
        )
    crit = ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in r.get("criteria", {}).items())
    lines.append(f"latency: state->command [ms]; criteria: {crit}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dronestab bench flood", description=__doc__.splitlines()[0])
    p.add_argument("role", nargs="?", choices=("bench", "flooder", "sink"), default="bench", help=argparse.SUPPRESS)
    p.add_argument("--rate", type=float, default=10_000.0, help="[msg/s] flood rate, all flooders together")
    p.add_argument("--seconds", type=float, default=20.0, help="[s] per phase (baseline, flood)")
    p.add_argument("--processes", type=int, default=1, help="flooder processes sharing the rate")
    p.add_argument("--keys", type=int, default=100, help="keys per flooder")
    p.add_argument("--index", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--connect", help=argparse.SUPPRESS)
    p.add_argument("--json", type=Path, default=Path("out/bench/flood.json"))
    p.add_argument("--work", type=Path, default=Path("out/bench/flood"), help="the services' log")
    p.add_argument("--quick", action="store_true", help="5 s phases")
    args = p.parse_args(argv)
    if args.role == "flooder":
        print(json.dumps(run_flooder(args.connect, args.rate, args.seconds, args.keys, args.index)), flush=True)
        return 0
    if args.role == "sink":
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        print(json.dumps(run_sink(args.connect, stop)), flush=True)
        return 0
    opts = FloodOptions(rate_hz=args.rate, seconds=5.0 if args.quick else args.seconds, processes=args.processes,
                        keys=args.keys)  # fmt: skip
    r = run(opts, args.work)
    print(format_table(r))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(r, indent=2, default=float) + "\n")
    print(f"\nwrote {args.json}")
    return 0 if r["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
