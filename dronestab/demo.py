"""`dronestab demo`: the main job until the simulator lands — the real link process against the scripted fake
drone on loopback, with a recording to look at.

What it does, with progress on stdout: an in-process Zenoh router on a free loopback port; `FakeDrone` (the
drone side of the wire protocol, `services/link/fakedrone.py`) on 127.0.0.1; `dronestab link` as its own OS
process; then take-off over `ops/takeoff`, a few seconds of commands (a short yaw, then silence so the link falls
back to hover), landing, and a clean stop. Leaves in OUT: `navdata.jsonl` (every link/navdata message),
`status.jsonl`, `video.mp4` (the H.264 the link published, remuxed), `summary.json`.
No physics here: the fake drone's telemetry is scripted. The simulator issue replaces it with a flying model.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec

from dronestab.bus import Bus, BusOptions, open_router
from schemas import ControlCommand, LinkStatus, Navdata, VideoFrame, now_ns


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _say(msg: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def run_demo(out_dir: Path, duration_s: float = 6.0) -> int:
    from services.link.fakedrone import FakeDrone
    from services.link.video_decode import Mp4Writer

    out_dir.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    summary: dict[str, object] = {"router": endpoint}
    with open_router((endpoint,)), FakeDrone("127.0.0.1", navdata_port=0, at_port=0, video_port=0) as drone:
        _say(
            f"router {endpoint}; fake drone at 127.0.0.1 (navdata {drone.navdata_port}, "
            f"AT {drone.at_port}, video {drone.video_port})"
        )
        bus = Bus.open(BusOptions(connect=(endpoint,)), "ardrone", "demo")
        nav_q = bus.subscribe_fifo("link/navdata", Navdata, maxlen=100_000)
        vid_q = bus.subscribe_fifo("link/video", VideoFrame, maxlen=10_000)
        status_q = bus.subscribe_fifo("link/status", LinkStatus, maxlen=1000)
        cmd_pub = bus.publisher("control/command", ControlCommand)
        link = subprocess.Popen(
            [sys.executable, "-m", "dronestab", "link", "--drone", "127.0.0.1",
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
            _say(f"commands stop: the link falls back to hover after 150 ms; hovering {duration_s:.0f} s")
            pump(duration_s)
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
        pcmds = [c for c in list(drone.applied) if c.name == "PCMD"]
        summary.update(
            link_exit_code=link_rc,
            navdata_messages=len(navs),
            video_frames=frames,
            video_frames_in_mp4=mp4.frames_written,
            at_datagrams_received_by_drone=len(drone.received),
            pcmd_motion=sum(1 for c in pcmds if c.int_arg(0) & 1),
            pcmd_hover=sum(1 for c in pcmds if not c.int_arg(0) & 1),
            drone_config=dict(drone.config),
            last_status=msgspec.to_builtins(statuses[-1]) if statuses else None,
        )
    with (out_dir / "navdata.jsonl").open("w") as f:
        for m in navs:
            f.write(json.dumps(msgspec.to_builtins(m)) + "\n")
    with (out_dir / "status.jsonl").open("w") as f:
        for st in statuses:
            f.write(json.dumps(msgspec.to_builtins(st)) + "\n")
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    _say(
        f"navdata messages {len(navs)}, video frames {frames} (mp4: {mp4.frames_written}), "
        f"PCMD motion/hover {summary['pcmd_motion']}/{summary['pcmd_hover']}, link exit {link_rc}"
    )
    _say(f"wrote {out_dir}/navdata.jsonl, status.jsonl, video.mp4, summary.json")
    return rc if link_rc == 0 else 1
