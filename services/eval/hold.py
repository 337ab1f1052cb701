"""`dronestab eval hold`: the paper's experiment on the simulator, with ground truth.

Per run (one seed, one mode): a router in process; `dronestab sim` (+ `--oracle-vision` in oracle mode), the
link, and for the closed-loop modes `dronestab fusion` and `dronestab control`, each its own process; take off,
settle, hold (`ops/hold`, or the firmware's own hover in `onboard` mode), push the drone `push_m` sideways
(`ops/push`), and measure the horizontal distance from the hold point against `sim/truth` for `duration_s`.
Metrics per run: `error_after_m` (the paper's figure: the distance `duration_s` after the push), `rms_m` over
that window, `max_excursion_m`, `settle_s` (time after the push until the error stays under `settle_band_m`), and
the filter's own horizontal estimation error against truth (RMS about its mean offset — the frame offset from
the moment vision was first used — with the offset reported too), and the command latency
where control runs: `latency_state_to_command_ms` (median, a fusion/state's publication to the publication of the
control/command answering it: each command is paired with the newest state published before the command's
t_sample_ns), `latency_command_to_send_ms` (the link's own median from a command's publication to its first PCMD
datagram, link/status) and their sum `latency_state_to_send_ms` (new fusion state → command leaving the link).
The JSON has every run and the medians per mode; a PNG (top view + error over time) when asked.

Modes (the baselines, in one run): `onboard` — PCMD flag 0, the firmware's hover on its bottom camera;
`navdata` — our fusion + control with no visual pose; `oracle` — the simulator's stand-in visual pose;
`vision` — the real vision service (tracker + mapper processes), after the paper's map initialisation
(`ops/init`: keyframe, 10 cm to the right, keyframe).
"""

from __future__ import annotations

import collections
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dronestab.bus import Bus, BusOptions, open_router
from dronestab.runner import interrupt_on_stop_signals
from schemas import ControlCommand, ControlStatus, FusionState, LinkStatus, Navdata, OpsRequest, SimTruth
from schemas.geometry import Vec3
from services.ops.mission import INIT_ATTEMPTS, hold_here, init_map

MODES = ("onboard", "navdata", "oracle", "vision")
HOLD_POINT_WINDOW_S = 2.0  # [s] the hold point is the mean true position over this long before the push
METRICS = (
    "error_after_m",
    "rms_m",
    "max_excursion_m",
    "settle_s",
    "filter_rms_m",
    "filter_offset_m",
    "latency_state_to_command_ms",
    "latency_command_to_send_ms",
    "latency_state_to_send_ms",
)


@dataclass(frozen=True)
class HoldOptions:
    scene: str = "college-room"
    modes: tuple[str, ...] = ("onboard", "navdata", "oracle")
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    push_m: float = 0.2  # [m] sideways (world +y) push, the paper's 20 cm
    duration_s: float = 20.0  # [s] measured after the push (the paper: 20 s)
    settle_before_push_s: float = 4.0  # [s] hold before the push
    settle_band_m: float = 0.05  # [m] settle_s: the error stays below this
    video: bool = False  # render the camera (needed for vision mode; costs CPU otherwise)

    def __post_init__(self) -> None:
        bad = [m for m in self.modes if m not in MODES]
        if bad:
            raise ValueError(f"unknown mode(s) {bad}; known: {', '.join(MODES)}")
        if not 0.0 <= abs(self.push_m) <= 1.0:
            raise ValueError(f"push {self.push_m} m must be within ±1 m")
        if not 1.0 <= self.duration_s <= 600.0:
            raise ValueError(f"duration {self.duration_s} s must be in [1, 600] s")


@dataclass
class RunResult:
    mode: str
    seed: int
    ok: bool
    message: str = ""
    error_after_m: float = math.nan
    rms_m: float = math.nan
    max_excursion_m: float = math.nan
    settle_s: float = math.nan
    filter_rms_m: float = math.nan  # [m] horizontal, fusion − truth about its mean over the window
    filter_offset_m: float = math.nan  # [m] that mean: the frame offset (≈ 0 with the oracle's world-frame map)
    latency_state_to_command_ms: float = math.nan
    latency_command_to_send_ms: float = math.nan
    latency_state_to_send_ms: float = math.nan
    track: list[tuple[float, float, float]] = field(default_factory=list)  # (t after push [s], x, y)


def hold_point_xy(truths: list[SimTruth]) -> tuple[float, float]:
    """[m] The hold point: the mean true horizontal position over the last `HOLD_POINT_WINDOW_S` of `truths` (body
    samples, time order) — one sample would carry the turbulence wander of that instant into every later error."""
    t_last = truths[-1].t_sample_ns
    recent = [t.T_world_body.position for t in truths if t.t_sample_ns >= t_last - int(HOLD_POINT_WINDOW_S * 1e9)]
    return float(np.mean([p.x for p in recent])), float(np.mean([p.y for p in recent]))


def hold_metrics(t_rel_s: np.ndarray, err_m: np.ndarray, settle_band_m: float) -> dict[str, float]:
    """The experiment's figures from the horizontal error to the hold point over the window after the push:
    `error_after_m` (its last sample, the paper's figure), `rms_m`, `max_excursion_m`, and `settle_s` (time after
    the push until the error stays inside `settle_band_m`)."""
    outside = np.nonzero(err_m > settle_band_m)[0]
    return {
        "error_after_m": float(err_m[-1]),
        "rms_m": float(np.sqrt(np.mean(err_m**2))),
        "max_excursion_m": float(err_m.max()),
        "settle_s": float(t_rel_s[outside[-1]]) if len(outside) else 0.0,
    }


# The paper's Table 1: the hold's error 20 s after the push, per scene (ANCHORS.md).
PAPER_ERROR_AFTER = {"college-room": "0.07 m", "house-frontage": "0.10 m", "gymnasium": "0.03 m",
                     "bare-wall": "lost within seconds"}  # fmt: skip


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _spawn(args: list[str], endpoint: str, log: Path) -> subprocess.Popen[bytes]:
    f = log.open("ab")
    return subprocess.Popen(
        [sys.executable, "-m", "dronestab", *args, "--connect", endpoint],
        stdout=f, stderr=subprocess.STDOUT, env={**os.environ, "RUST_LOG": "error"},
    )  # fmt: skip


def _stop(procs: list[subprocess.Popen[bytes]]) -> None:
    for p in reversed(procs):
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in reversed(procs):
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def run_one(opts: HoldOptions, mode: str, seed: int, work: Path) -> RunResult:
    """One take-off, hold, push, measure, land."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    address = f"127.0.0.{50 + (seed * 7 + MODES.index(mode)) % 200}"
    log = work / f"{mode}-seed{seed}.log"
    procs: list[subprocess.Popen[bytes]] = []
    with open_router((endpoint,)):
        sim_args = ["sim", "--scene", opts.scene, "--address", address, "--seed", str(seed)]
        if mode == "oracle":
            sim_args.append("--oracle-vision")
        if not opts.video and mode != "vision":
            sim_args.append("--no-video")
        procs.append(_spawn(sim_args, endpoint, log))
        link_args = ["link", "--drone", address, "--navdata-mode", "full"]  # 200 Hz navdata for the filter
        if not opts.video and mode != "vision":
            link_args.append("--no-video")
        procs.append(_spawn(link_args, endpoint, log))
        if mode != "onboard":
            procs.append(_spawn(["fusion"], endpoint, log))
            procs.append(_spawn(["control"] + (["--no-require-map"] if mode == "navdata" else []), endpoint, log))
        if mode == "vision":
            procs.append(_spawn(["vision"], endpoint, log))
        bus = Bus.open(BusOptions(connect=(endpoint,)), "ardrone", "eval", wait_s=10.0)
        try:
            return _fly(opts, mode, seed, bus)
        finally:
            bus.close()
            _stop(procs)


def _fly(opts: HoldOptions, mode: str, seed: int, bus: Bus) -> RunResult:
    needed = (
        ["sim", "link"]
        + (["fusion", "control"] if mode != "onboard" else [])
        + (["vision"] if mode == "vision" else [])
    )
    for service in needed:
        if not bus.wait_alive(service, 30.0):
            return RunResult(mode, seed, False, f"{service} never came up")
    nav = bus.subscribe_latest("link/navdata", Navdata)
    first, _ = nav.wait_newer(0, timeout=20.0)
    if first is None:
        return RunResult(mode, seed, False, "no navdata reached the bus")
    truth_q = bus.subscribe_fifo("sim/truth", SimTruth, maxlen=200_000)
    fusion_q = bus.subscribe_fifo("fusion/state", FusionState, maxlen=200_000)
    status_q = bus.subscribe_fifo("control/status", ControlStatus, maxlen=200_000)
    command_q = bus.subscribe_fifo("control/command", ControlCommand, maxlen=200_000)
    link_status = bus.subscribe_latest("link/status", LinkStatus)
    up = bus.request("takeoff", OpsRequest(verb="takeoff", timeout_s=15.0), timeout_s=16.0)
    if not up.ok:
        return RunResult(mode, seed, False, f"takeoff: {up.message}")
    time.sleep(2.0)  # the firmware's climb settles
    if mode == "vision":  # the paper's map initialisation: keyframe, 10 cm to the right, keyframe (ops/init)
        init = init_map(bus, lambda r: None)
        if not init.ok:
            return RunResult(mode, seed, False, f"init ({INIT_ATTEMPTS} attempts): {init.message}")
    if mode != "onboard":
        hold = hold_here(bus, lambda r: None)
        if not hold.ok:
            return RunResult(mode, seed, False, f"hold: {hold.message}")
    time.sleep(opts.settle_before_push_s)
    truths: list[SimTruth] = []
    while (t := truth_q.get()) is not None:
        if not t.camera_exposure:
            truths.append(t)
    if not truths:
        return RunResult(mode, seed, False, "no ground truth")
    # The hold point: where the drone hovered before the push.
    hold_point = Vec3(*hold_point_xy(truths), 0.0)
    push = bus.request("push", OpsRequest(verb="push", dx=0.0, dy=opts.push_m, timeout_s=2.0), timeout_s=3.0)
    if not push.ok:
        return RunResult(mode, seed, False, f"push: {push.message}")
    t_push_ns = time.time_ns()
    while fusion_q.get() is not None:  # only the states after the push count
        pass
    time.sleep(opts.duration_s)
    window: list[SimTruth] = []
    while (t := truth_q.get()) is not None:
        if not t.camera_exposure and t.t_sample_ns >= t_push_ns:
            window.append(t)
    states: list[FusionState] = []
    while (s := fusion_q.get()) is not None:
        states.append(s)
    commands: list[ControlCommand] = []
    while (c := command_q.get()) is not None:
        if c.t_sample_ns >= t_push_ns:
            commands.append(c)
    ls = link_status.get()
    reasons: collections.Counter[str] = collections.Counter()
    while (cs := status_q.get()) is not None:
        if cs.t_sample_ns >= t_push_ns:
            reasons[f"{cs.mode}:{cs.hovering_reason or 'flying'}"] += 1
    bus.request("land", OpsRequest(verb="land", timeout_s=15.0), timeout_s=16.0)
    if len(window) < 10:
        return RunResult(mode, seed, False, "too little ground truth after the push")
    t_rel = np.array([(t.t_sample_ns - t_push_ns) / 1e9 for t in window])
    xy = np.array([[t.T_world_body.position.x, t.T_world_body.position.y] for t in window])
    err = np.hypot(xy[:, 0] - hold_point.x, xy[:, 1] - hold_point.y)
    res = RunResult(
        mode, seed, True, "control after the push: " + ", ".join(f"{k} x{v}" for k, v in reasons.most_common(4)),
        **hold_metrics(t_rel, err, opts.settle_band_m),
        track=[(float(a), float(b), float(c)) for a, (b, c) in zip(t_rel[::20], xy[::20], strict=True)],
    )  # fmt: skip
    if states:
        t_truth = np.array([t.t_sample_ns for t in window], dtype=float)
        est = np.array([[s.t_sample_ns, s.state.x, s.state.y] for s in states if s.t_sample_ns >= t_truth[0]])
        if len(est):
            tx = np.interp(est[:, 0], t_truth, xy[:, 0])
            ty = np.interp(est[:, 0], t_truth, xy[:, 1])
            # The filter's world frame is where its navdata-only estimate stood when vision was first used (the
            # visual map is aligned to it then): a constant offset from truth is not an estimation error, its
            # change is. The offset is reported on its own.
            d = np.stack([est[:, 1] - tx, est[:, 2] - ty], axis=1)
            off = d.mean(axis=0)
            res.filter_offset_m = float(np.hypot(*off))
            res.filter_rms_m = float(np.sqrt(np.mean(np.sum((d - off) ** 2, axis=1))))
    res.latency_state_to_command_ms = state_to_command_ms(states, commands)
    if ls is not None and ls.command_send_latency_ms is not None and mode != "onboard":
        res.latency_command_to_send_ms = ls.command_send_latency_ms
    res.latency_state_to_send_ms = res.latency_state_to_command_ms + res.latency_command_to_send_ms
    return res


def state_to_command_ms(states: list[FusionState], commands: list[ControlCommand]) -> float:
    """[ms] Median of command t_pub − t_pub of the newest state published before the command's t_sample_ns
    (the state the controller answered); NaN without both."""
    pubs = np.array(sorted(s.t_pub_ns for s in states if s.t_pub_ns > 0), dtype=np.int64)
    if not len(pubs):
        return math.nan
    lat = []
    for c in commands:
        i = int(np.searchsorted(pubs, c.t_sample_ns, side="right")) - 1
        if i >= 0 and c.t_pub_ns > 0 and not c.hover:
            lat.append((c.t_pub_ns - pubs[i]) / 1e6)
    return float(np.median(lat)) if lat else math.nan


def summarise(results: list[RunResult]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for mode in dict.fromkeys(r.mode for r in results):
        ok = [r for r in results if r.mode == mode and r.ok]
        out[mode] = {"runs": len([r for r in results if r.mode == mode]), "ok": len(ok)}
        for key in METRICS:
            vals = [getattr(r, key) for r in ok if math.isfinite(getattr(r, key))]
            out[mode][key] = float(np.median(vals)) if vals else math.nan
    return out


def format_table(summary: dict[str, dict[str, float]], scene: str) -> str:
    head = (
        f"{'mode':<9} {'runs':>5} {'error_after_m':>14} {'rms_m':>8} {'max_m':>8} {'settle_s':>9} {'filter_rms_m':>13}"
        f" {'state->send_ms':>15}"
    )
    paper = PAPER_ERROR_AFTER.get(scene, "not flown")
    lines = [f"hold in {scene}: medians over seeds (the paper in this scene, 20 s after the push: {paper})", head]
    for mode, s in summary.items():
        lines.append(
            f"{mode:<9} {int(s['ok'])}/{int(s['runs']):<3} {s['error_after_m']:>14.3f} {s['rms_m']:>8.3f} "
            f"{s['max_excursion_m']:>8.3f} {s['settle_s']:>9.1f} {s['filter_rms_m']:>13.3f}"
            f" {s['latency_state_to_send_ms']:>15.2f}"
        )
    return "\n".join(lines)


def plot(results: list[RunResult], path: Path) -> None:
    """Top-view tracks and the error over time, one colour per mode (OpenCV drawing: no plotting dependency)."""
    import cv2

    w, h = 900, 450
    img = np.full((h, w, 3), 255, np.uint8)
    colours = {"onboard": (40, 40, 220), "navdata": (40, 160, 40), "oracle": (200, 120, 0), "vision": (160, 0, 160)}
    cv2.putText(img, "top view (m, relative to hold point)", (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.putText(img, "error (m) vs time after push (s)", (460, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    for r in results:
        if not r.ok or not r.track:
            continue
        c = colours.get(r.mode, (0, 0, 0))
        x0, y0 = r.track[0][1], r.track[0][2] - 0.0
        pts_top = [(int(220 + (tx - x0) * 400), int(240 - (ty - y0) * 400)) for _, tx, ty in r.track]
        cv2.polylines(img, [np.array(pts_top, np.int32)], False, c, 1, cv2.LINE_AA)
        t_end = max(p[0] for p in r.track) or 1.0
        errs = [(t, math.hypot(tx - x0, ty - y0)) for t, tx, ty in r.track]
        pts_err = [(int(460 + t / t_end * 420), int(420 - min(e, 0.35) / 0.35 * 380)) for t, e in errs]
        cv2.polylines(img, [np.array(pts_err, np.int32)], False, c, 1, cv2.LINE_AA)
    for i, (mode, c) in enumerate(colours.items()):
        cv2.putText(img, mode, (10 + 90 * i, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, c, 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


def run_eval(opts: HoldOptions, out_json: Path | None, png: Path | None, work: Path) -> int:
    work.mkdir(parents=True, exist_ok=True)
    results: list[RunResult] = []
    total = len(opts.modes) * len(opts.seeds)
    t0 = time.monotonic()
    for i, (mode, seed) in enumerate(((m, s) for m in opts.modes for s in opts.seeds), 1):
        r = run_one(opts, mode, seed, work)
        results.append(r)
        done = (
            f"error after {r.error_after_m:.3f} m, rms {r.rms_m:.3f} m; {r.message}" if r.ok else f"FAILED: {r.message}"
        )
        print(f"[{i}/{total}] {mode:<8} seed {seed}: {done}   ({time.monotonic() - t0:.0f} s)", flush=True)
    summary = summarise(results)
    print(format_table(summary, opts.scene))
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps({"options": asdict(opts), "summary": summary,
                                        "runs": [asdict(r) for r in results]}, indent=2) + "\n")  # fmt: skip
    if png is not None:
        plot(results, png)
    return 0 if all(r.ok for r in results) else 1


def main_args(args: Any) -> int:
    interrupt_on_stop_signals()  # a SIGTERM or SIGINT stops the processes this run started
    if getattr(args, "in_process", False):
        from services.eval.hold_inprocess import InprocessOptions, run_seeds

        modes = set(args.mode or ("oracle",))
        if modes != {"oracle"}:
            raise SystemExit("eval hold --in-process models the oracle mode only (use --mode oracle)")
        ip = InprocessOptions(scene=args.scene, push_m=args.push, duration_s=args.duration)
        return run_seeds(ip, tuple(range(args.seeds)), args.json)
    opts = HoldOptions(
        scene=args.scene,
        modes=tuple(args.mode or ("onboard", "navdata", "oracle")),
        seeds=tuple(range(args.seeds)),
        push_m=args.push,
        duration_s=args.duration,
        video=args.video,
    )
    return run_eval(opts, args.json, args.plot, args.work)
