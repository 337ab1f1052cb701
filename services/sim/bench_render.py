"""Benchmark of the simulator's front-camera renderer (`dronestab bench sim`).

    .venv/bin/python -m services.sim.bench_render [--quick] [--json out/bench/sim_render.json]

For every built-in scene, from its take-off camera pose (640 x 360, `FovCamera.ardrone2_front()`, default
`RenderConfig`: optics blur 0.6 px, noise sigma 2):

- `setup_ms`: building the `Renderer` (face preparation, textures, rip-map level 0, noise bank).
- `static`: `render(T)` of a hovering frame [ms, median / p90 over the repetitions].
- `hover_jitter`: an exposure with the motion of a drone holding still (0.05 m/s, 0.05 rad/s over 20 ms: well under
  a pixel): the adaptive sub-frame count stays 1, so the cost is one render plus the motion estimate.
- `blurred`: an exposure while pushed (0.5 m/s sideways and 1 rad/s yaw over 20 ms, ~10 px of image motion): several
  sub-frames are averaged (`subframes` says how many).
- `fast_keypoints`: FAST-20 (non-max suppression) count on the static frame, beside the scene's documented band.

The poses of consecutive repetitions are perturbed by a millimetre so nothing can be cached between frames.
`run(quick)` returns the results as a dict (and the machine description); `main()` prints a table.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.sim.renderer import Renderer, interpolate_pose
from services.sim.scene import builtin_scene_names, load_scene
from services.vision.camera import FovCamera

EXPOSURE_S = 0.020  # [s] exposure time assumed for the motion cases
JITTER = (0.05, 0.05)  # (m/s sideways, rad/s yaw) of a drone holding still
PUSHED = (0.5, 1.0)  # (m/s sideways, rad/s yaw) of a drone being pushed


def _moved(T: np.ndarray, speed_mps: float, yaw_rate_rps: float, dt_s: float) -> np.ndarray:
    """T_world_cam after moving along the camera's x axis and yawing about world z for dt_s."""
    out = T.copy()
    out[:3, 3] = T[:3, 3] + T[:3, 0] * speed_mps * dt_s
    a = yaw_rate_rps * dt_s
    Rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    out[:3, :3] = Rz @ T[:3, :3]
    return out


def _stats_ms(samples: list[float]) -> dict[str, float]:
    arr = np.asarray(samples) * 1e3
    return {
        "median_ms": round(float(np.median(arr)), 3),
        "p90_ms": round(float(np.percentile(arr, 90)), 3),
        "min_ms": round(float(arr.min()), 3),
    }


def bench_scene(name: str, repetitions: int) -> dict[str, Any]:
    camera = FovCamera.ardrone2_front()
    t0 = time.perf_counter()
    scene = load_scene(name)
    renderer = Renderer(scene, camera)
    setup_ms = (time.perf_counter() - t0) * 1e3
    T0 = scene.takeoff_camera_pose()
    rng = np.random.default_rng(1)
    fast = cv2.FastFeatureDetector.create(20, True)
    keypoints = len(fast.detect(renderer.render(T0, rng=np.random.default_rng(0))))
    result: dict[str, Any] = {
        "faces": len(scene.faces),
        "setup_ms": round(setup_ms, 1),
        "fast_keypoints": keypoints,
        "fast_band": list(scene.fast_keypoints) if scene.fast_keypoints else None,
    }
    for case, motion in (("static", None), ("hover_jitter", JITTER), ("blurred", PUSHED)):
        times: list[float] = []
        subframes: list[int] = []
        bands: list[int] = []
        for k in range(repetitions + 2):
            T = T0.copy()
            T[:3, 3] += 1e-3 * np.array([k % 3, (k // 3) % 3, 0.0])
            if motion is None:
                t = time.perf_counter()
                renderer.render(T, rng=rng)
            else:
                half = EXPOSURE_S / 2
                start = _moved(T, motion[0], motion[1], -half)
                end = _moved(T, motion[0], motion[1], half)
                mid = interpolate_pose(start, end, 0.5)
                t = time.perf_counter()
                renderer.render(mid, motion=(start, end), rng=rng)
            if k >= 2:  # warm-up
                times.append(time.perf_counter() - t)
                subframes.append(renderer.stats.subframes)
                bands.append(renderer.stats.bands)
        entry: dict[str, Any] = _stats_ms(times)
        entry["subframes"] = int(np.median(subframes))
        entry["bands"] = int(np.median(bands))
        result[case] = entry
    return result


def machine() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "opencv": cv2.__version__,
        "opencv_threads": cv2.getNumThreads(),
        "numpy": np.__version__,
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


def run(quick: bool = False) -> dict[str, Any]:
    """Render timings per built-in scene (see the module docstring)."""
    repetitions = 20 if quick else 150
    scenes = {name: bench_scene(name, repetitions) for name in builtin_scene_names()}
    return {
        "benchmark": "sim_render",
        "repetitions": repetitions,
        "exposure_s": EXPOSURE_S,
        "machine": machine(),
        "scenes": scenes,
    }


def format_table(results: dict[str, Any]) -> str:
    lines = [
        f"{'scene':<16} {'FAST':>5} {'band':>9} {'setup':>7} "
        f"{'static med/p90 ms':>18} {'jitter med/p90':>15} {'blurred med/p90 (N)':>21}"
    ]
    for name, r in results["scenes"].items():
        band = "-" if r["fast_band"] is None else f"{r['fast_band'][0]}-{r['fast_band'][1]}"
        st, ji, bl = r["static"], r["hover_jitter"], r["blurred"]
        lines.append(
            f"{name:<16} {r['fast_keypoints']:>5} {band:>9} {r['setup_ms']:>6.0f}m "
            f"{st['median_ms']:>8.2f} / {st['p90_ms']:>6.2f} {ji['median_ms']:>6.2f} / {ji['p90_ms']:>6.2f} "
            f"{bl['median_ms']:>7.2f} / {bl['p90_ms']:>6.2f} ({bl['subframes']})"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    parser.add_argument("--json", type=Path, help="where to write the JSON results")
    args = parser.parse_args(argv)
    results = run(args.quick)
    print(format_table(results))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
