"""`dronestab demo`: the main job — the simulator and the link as real processes, a scripted flight, and a
recording to look at.

What it does, with progress on stdout: an in-process Zenoh router on a free loopback port; `dronestab sim` (the
simulated AR.Drone 2 behind the real wire protocol) on a loopback address, or with `--fake-drone` the scripted
fake drone in process; `dronestab link` as its own OS process; then take-off over `ops/takeoff`, a second of yaw
commands, the firmware's onboard hover (the link falls back to PCMD flag 0 once the commands stop), optionally a
push, landing, and a clean stop. Leaves in OUT: `video.mp4` (the H.264 the link published, remuxed),
`truth.tum` (ground truth at every physics step, simulator only), `navdata.jsonl`, `status.jsonl`, `truth.jsonl`,
`summary.json` (with the onboard hover's drift against ground truth).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import msgspec

from dronestab.bus import Bus, BusOptions, open_router
from schemas import ControlCommand, LinkStatus, Navdata, OpsRequest, SimTruth, VideoFrame, now_ns


def _drift(truths: list[SimTruth]) -> dict[str, float] | None:
    """Horizontal distance of the body from where the onboard hover started, against ground truth."""
    if len(truths) < 2:
        return None
    p0 = truths[0].T_world_body.position
    dists = [math.hypot(t.T_world_body.position.x - p0.x, t.T_world_body.position.y - p0.y) for t in truths]
    return {
        "drift_m": dists[-1],
        "max_m": max(dists),
        "window_s": (truths[-1].t_sample_ns - truths[0].t_sample_ns) / 1e9,
    }


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _say(msg: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


class _SimProcess:
    """`dronestab sim` as a child process, with the attributes the demo reads from a FakeDrone."""

    navdata_port, at_port, video_port = 5554, 5556, 5555

    def __init__(self, scene: str, address: str, endpoint: str, out_dir: Path, seed: int) -> None:
        self.address = address
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "dronestab", "sim", "--scene", scene, "--address", address, "--seed", str(seed),
             "--truth-file", str(out_dir / "truth.tum"), "--connect", endpoint],
            env={**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "error")},
        )  # fmt: skip

    def __enter__(self) -> _SimProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def run_demo(
    out_dir: Path,
    duration_s: float = 8.0,
    *,
    scene: str | None = "college-room",
    address: str = "127.0.0.1",
    seed: int = 0,
    push_m: float = 0.0,
) -> int:
    """Fly the scripted demo; `scene=None` uses the scripted fake drone instead of the simulator."""
    from services.link.fakedrone import FakeDrone
    from services.link.video_decode import Mp4Writer

    out_dir.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    summary: dict[str, object] = {"router": endpoint, "scene": scene or "fake-drone"}
    with contextlib.ExitStack() as stack:
        stack.enter_context(open_router((endpoint,)))
        drone: Any
        if scene is None:
            drone = stack.enter_context(FakeDrone("127.0.0.1", navdata_port=0, at_port=0, video_port=0))
            drone.address = "127.0.0.1"
            _say(f"router {endpoint}; fake drone at 127.0.0.1 (navdata {drone.navdata_port}, "
                 f"AT {drone.at_port}, video {drone.video_port})")  # fmt: skip
        else:
            drone = stack.enter_context(_SimProcess(scene, address, endpoint, out_dir, seed))
            _say(f"router {endpoint}; simulated drone in {scene!r} at {address} (seed {seed})")
        bus = Bus.open(BusOptions(connect=(endpoint,)), "ardrone", "demo")
        nav_q = bus.subscribe_fifo("link/navdata", Navdata, maxlen=100_000)
        vid_q = bus.subscribe_fifo("link/video", VideoFrame, maxlen=10_000)
        status_q = bus.subscribe_fifo("link/status", LinkStatus, maxlen=1000)
        truth_q = bus.subscribe_fifo("sim/truth", SimTruth, maxlen=100_000)
        truths: list[SimTruth] = []
        cmd_pub = bus.publisher("control/command", ControlCommand)
        link = subprocess.Popen(
            [sys.executable, "-m", "dronestab", "link", "--drone", drone.address,
             "--navdata-port", str(drone.navdata_port), "--at-port", str(drone.at_port),
             "--video-port", str(drone.video_port), "--connect", endpoint],
            env={**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "error")},
        )  # fmt: skip
        navs: list[Navdata] = []
        statuses: list[LinkStatus] = []
        mp4 = Mp4Writer(out_dir / "video.mp4")
        frames = 0

        def drain() -> None:
            nonlocal frames
            while (m := nav_q.get()) is not None:
                navs.append(m)
            while (v := vid_q.get()) is not None:
                frames += 1
                mp4.write(v.data, v.drone_timestamp_ms, v.frame_type)
            while (s := status_q.get()) is not None:
                statuses.append(s)
            while (tr := truth_q.get()) is not None:
                if not tr.camera_exposure:
                    truths.append(tr)

        def pump(seconds: float, cmd: ControlCommand | None = None) -> None:
            end = time.monotonic() + seconds
            seq = 0
            while time.monotonic() < end:
                if cmd is not None:
                    seq += 1
                    cmd_pub.put(msgspec.structs.replace(cmd, t_sample_ns=now_ns(), sequence=seq))
                drain()
                time.sleep(1 / 30)

        rc = 0
        try:
            if not bus.wait_alive("link", 30.0):
                raise RuntimeError("the link process never came up on the bus")
            _say("link is alive; waiting for navdata (bootstrap -> demo handshake)")
            deadline = time.monotonic() + 20
            while not navs and time.monotonic() < deadline:
                pump(0.1)
            if not navs:
                raise RuntimeError("no navdata reached the bus within 20 s")
            _say(f"navdata flowing: {navs[-1].ctrl_state_name}, battery {navs[-1].battery_pct:.0f} %")
            reply = bus.request("takeoff", timeout_s=15)
            _say(f"takeoff -> ok={reply.ok}: {reply.message} ({reply.elapsed_s:.2f} s)")
            summary["takeoff"] = msgspec.to_builtins(reply)
            _say("yaw left at 30 % for 1 s (control/command at 30 Hz)")
            pump(1.0, ControlCommand(hover=False, yaw_rate=0.3))
            _say(f"commands stop: the link falls back to hover after 150 ms; onboard hover for {duration_s:.0f} s")
            hover_start = len(truths)
            if push_m:
                reply = bus.request("push", OpsRequest(verb="push", dx=0.0, dy=push_m, timeout_s=2.0), timeout_s=3)
                _say(f"push {push_m:+.2f} m sideways -> ok={reply.ok}: {reply.message}")
            pump(duration_s)
            drift = _drift(truths[hover_start:])
            summary["onboard_hover"] = drift
            if drift:
                _say(f"onboard hover drift against ground truth: {drift['drift_m']:.3f} m over "
                     f"{drift['window_s']:.1f} s (max {drift['max_m']:.3f} m)")  # fmt: skip
            reply = bus.request("land", timeout_s=20)
            _say(f"land -> ok={reply.ok}: {reply.message} ({reply.elapsed_s:.2f} s)")
            summary["land"] = msgspec.to_builtins(reply)
            pump(1.5)
            if not (summary["takeoff"]["ok"] and summary["land"]["ok"]):  # type: ignore[index]
                rc = 1
        except RuntimeError as exc:
            _say(f"FAILED: {exc}")
            rc = 1
        finally:
            link.send_signal(signal.SIGTERM)
            try:
                link_rc = link.wait(timeout=15)
            except subprocess.TimeoutExpired:
                link.kill()
                link_rc = link.wait()
            drain()
            mp4.close()
            bus.close()
        summary.update(
            link_exit_code=link_rc,
            navdata_messages=len(navs),
            video_frames=frames,
            video_frames_in_mp4=mp4.frames_written,
            truth_messages=len(truths),
            last_status=msgspec.to_builtins(statuses[-1]) if statuses else None,
        )
        if scene is None:  # the in-process fake drone records what it received
            pcmds = [c for c in list(drone.applied) if c.name == "PCMD"]
            summary.update(
                at_datagrams_received_by_drone=len(drone.received),
                pcmd_motion=sum(1 for c in pcmds if c.int_arg(0) & 1),
                pcmd_hover=sum(1 for c in pcmds if not c.int_arg(0) & 1),
                drone_config=dict(drone.config),
            )
    with (out_dir / "navdata.jsonl").open("w") as f:
        for m in navs:
            f.write(json.dumps(msgspec.to_builtins(m)) + "\n")
    with (out_dir / "truth.jsonl").open("w") as f:
        for tr in truths:
            f.write(json.dumps(msgspec.to_builtins(tr)) + "\n")
    with (out_dir / "status.jsonl").open("w") as f:
        for st in statuses:
            f.write(json.dumps(msgspec.to_builtins(st)) + "\n")
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    _say(
        f"navdata messages {len(navs)}, video frames {frames} (mp4: {mp4.frames_written}), "
        f"ground-truth messages {len(truths)}, link exit {link_rc}"
    )
    written = ["video.mp4", "navdata.jsonl", "status.jsonl", "summary.json"]
    if scene is not None:
        written[1:1] = ["truth.tum", "truth.jsonl"]
    _say(f"wrote in {out_dir}: {', '.join(written)}")
    return rc if link_rc == 0 else 1
