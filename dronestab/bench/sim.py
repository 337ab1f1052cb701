"""`dronestab bench sim`: the simulator's real-time budget on this machine.

    .venv/bin/dronestab bench sim [--quick] [--json out/bench/sim.json]

Measures (medians and p90 over repetitions, in one run):
1. render [ms/frame] per built-in scene: static pose, hovering (small jitter), motion-blurred (services/sim/
   bench_render.py);
2. render + H.264 encode [ms/frame] of a 2 s hovering sequence in college-room through the wire server's own
   libx264 encoder — the number the ≤ 15 ms target is about (30 fps leaves 33 ms per frame; the stack needs the
   other core); baseline: the encode alone of the same frames;
3. physics step [µs per 5 ms step] of SimDrone while hovering, and one full-mode navdata packet build [µs]
   (every option from the physics + checksum).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dronestab.bench.common import result_header, stats
from services.link import navdata as nd
from services.sim import bench_render
from services.sim.drone import SimDrone
from services.sim.model import SimModel
from services.sim.renderer import Renderer
from services.sim.scene import load_scene
from services.sim.wire import H264Encoder
from services.vision.camera import FovCamera


def _hovering_drone(seconds: float = 8.0) -> SimDrone:
    drone = SimDrone(seed=1)
    t = 0.0
    while t < seconds:
        drone.on_at_traffic()
        drone.on_ref(0x11540000 | 1 << 9)
        drone.on_pcmd(0, 0.0, 0.0, 0.0, 0.0)
        drone.step(1 / 30)
        t += 1 / 30
    return drone


def bench_render_encode(frames: int) -> dict[str, Any]:
    drone = _hovering_drone()
    renderer = Renderer(load_scene("college-room"), FovCamera.ardrone2_front())
    encoder = H264Encoder(30, 1_500_000)
    render_ms, encode_ms, total_ms = [], [], []
    images = []
    for _ in range(frames):
        drone.on_at_traffic()
        drone.on_pcmd(0, 0.0, 0.0, 0.0, 0.0)
        drone.step(1 / 30)
        mid, start, end = drone.camera_pose(-1 / 120), drone.camera_pose(-1 / 60), drone.camera_pose(0.0)
        t0 = time.perf_counter()
        img = renderer.render(mid, motion=(start, end))
        t1 = time.perf_counter()
        encoder.encode(img)
        t2 = time.perf_counter()
        render_ms.append((t1 - t0) * 1e3)
        encode_ms.append((t2 - t1) * 1e3)
        total_ms.append((t2 - t0) * 1e3)
        images.append(img)
    return {"render_ms": stats(render_ms), "encode_ms": stats(encode_ms), "render_encode_ms": stats(total_ms)}


def bench_physics(steps: int) -> dict[str, Any]:
    drone = _hovering_drone()
    model = SimModel(drone, renderer=None)
    per_step = []
    for _ in range(steps // 100):
        drone.on_at_traffic()  # keep the firmware's watchdog fed: the drone stays in the air
        drone.on_ref(0x11540000 | 1 << 9)
        drone.on_pcmd(0, 0.0, 0.0, 0.0, 0.0)
        t0 = time.perf_counter()
        for _ in range(100):
            drone.step(drone.config.physics_dt_s)
        per_step.append((time.perf_counter() - t0) / 100 * 1e6)
    build = []
    for i in range(max(50, steps // 100)):
        t0 = time.perf_counter()
        opts = [o for tag in range(28) if (o := model.option(tag, drone.t + i)) is not None]
        nd.build_packet(int(model.state_bits(drone.t)), i, 0, opts)
        build.append((time.perf_counter() - t0) * 1e6)
    return {"physics_step_us": stats(per_step), "full_navdata_packet_us": stats(build)}


def run(out_json: Path | None, quick: bool = False) -> dict[str, Any]:
    t0 = time.monotonic()
    result: dict[str, Any] = result_header("sim", quick)
    result["render"] = bench_render.run(quick)
    result["render_encode"] = bench_render_encode(20 if quick else 60)
    result["physics"] = bench_physics(2000 if quick else 20000)
    result["elapsed_s"] = time.monotonic() - t0
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps(result, indent=2, default=float) + "\n")
    return result


def format_table(r: dict[str, Any]) -> str:
    re_ = r["render_encode"]
    ph = r["physics"]
    lines = [
        f"dronestab sim bench  {r['date']}  {'quick' if r['quick'] else 'full'} run, {r['elapsed_s']:.1f} s",
        "",
        "1. render per scene",
        bench_render.format_table(r["render"]),
        "",
        "2. college-room hovering, 640x360: median / p90 ms per frame",
        f"   render            {re_['render_ms']['median']:7.2f} / {re_['render_ms']['p90']:.2f}",
        f"   encode (libx264)  {re_['encode_ms']['median']:7.2f} / {re_['encode_ms']['p90']:.2f}   (baseline)",
        f"   render + encode   {re_['render_encode_ms']['median']:7.2f} / {re_['render_encode_ms']['p90']:.2f}"
        f"   target <= 15 ms; {re_['render_encode_ms']['median'] / re_['encode_ms']['median']:.1f}x the encode",
        "",
        "3. physics and navdata",
        f"   physics step (5 ms of sim time)  {ph['physics_step_us']['median']:7.1f} us median",
        f"   full-mode navdata packet         {ph['full_navdata_packet_us']['median']:7.1f} us median",
    ]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dronestab bench sim", description=__doc__.splitlines()[0])
    p.add_argument("--json", type=Path, default=Path("out/bench/sim.json"))
    p.add_argument("--quick", action="store_true")
    args = p.parse_args(argv)
    r = run(args.json, args.quick)
    print(format_table(r))
    print(f"\nwrote {args.json}")
    np.seterr(all="ignore")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
