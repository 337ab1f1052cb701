"""`dronestab bench vision`: the monocular SLAM's tracker, map and bundle adjustment on a simulated hover.

    .venv/bin/dronestab bench vision [--quick] [--json out/bench/vision.json]
    .venv/bin/python -m dronestab.bench.vision [--frames N] [--peer orbslam3] [--json PATH] [--quick]

1. Sequence (rendered once, cached under out/bench/): 640x360 college-room at 30 Hz with ground-truth camera poses:
   the take-off pose (keyframe 1), the paper's 10 cm move to the right over 10 frames (smooth, at rest at both
   ends; keyframe 2), then a hover: a few cm of sway on three axes, +-2 deg of yaw, a 20 cm sideways push and return
   over 2 s (the drone tilts with its acceleration; these frames are rendered with the renderer's motion blur over
   a 20 ms exposure), the renderer's default optics blur and noise.
2. The real pipeline, bus-free: `TrackerCore` + `MapperCore` exactly as tests/unit/test_vision_core.py (keyframe
   requests for the initialisation, no navdata: the map is level with yaw 0 at keyframe 1 and metric from the
   10 cm baseline), every later frame tracked, keyframe candidates handed to the mapper *synchronously in this
   process* (the mapper's keyframe work and one idle step — global BA — run between two frames, so the tracker's
   map changes as in the real system but the mapper's time is not in the tracker's; on the drone they are two
   processes). Reported: `track()` wall ms per frame (median, p99; the tracker's own `timings["total"]`), its thread
   CPU, per-stage medians, tracked fraction, map size, pose error against truth — position RMS / max without
   alignment (the map should be metric and gravity-aligned: map frame = world shifted to keyframe 1), after a rigid
   SE(3) alignment, and the Sim(3)-aligned RMS with its scale (the ATE the ORB-SLAM3 peer reports) — and rotation.
3. Baselines in the same run, same frames: pyramid + FAST alone (`build_pyramid` + `detect_corners`, a lower bound
   of any tracker here) and OpenCV ORB with 1000 features (the peer's CPU speed reference).
4. Bundle adjustment on a synthetic map (5 keyframes x 1000 points, 0.5 px noise, perturbed start): local BA of the
   newest keyframe (PTAM's window; target <= 150 ms, PTAM 170 ms) and global BA, medians of repetitions.
5. Optional `--peer orbslam3`: ORB-SLAM3 monocular (pyorbslam3 wheel, /work/shared/peers/orbslam3/run_peer.py) on the
   same frames undistorted to a pinhole covering the whole FOV, with the same ground truth; skipped with the reason
   when the wheel cannot be imported.

Timings are noisy on a shared 2-core machine: medians and p99 of every frame, baselines measured in the same run.
The machine's speed changes by 1.5-2x with its load (the same code measured 7.2 and 11.2 ms in one session), so each
tracker line also gives its median as a multiple of its own pyramid + FAST stage's (`track_over_pyramid_fast`: the
same frames at the same moment, and that stage's work does not depend on the tracker's logic; those two session-2
runs: 9.1x and 9.4x), and the result records the load average at the start and the end. Under a load above the two
cores preemption still inflates the multiple (9.8-19x at load 8): compare runs at a low load.
"""

from __future__ import annotations

import argparse
import copy
import gzip
import hashlib
import inspect
import json
import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from dronestab.bench.common import REPO_ROOT, result_header, stats
from dronestab.rotations import rotation_world_body
from services.vision.camera import R_BODY_CAM_ARDRONE2, FovCamera
from services.vision.config import TrackerConfig
from services.vision.features import build_pyramid
from services.vision.map import Map
from services.vision.se3 import log_so3, make_pose
from services.vision.synthetic import ba_problem
from services.vision.tracker import detect_corners

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]

CAMERA = FovCamera.ardrone2_front()
PEER_DIR = Path("/work/shared/peers/orbslam3")
SEQUENCE_VERSION = 2  # bump when the trajectory or rendering changes (invalidates the cache)
TARGETS = {"track_median_ms": 10.0, "track_p99_ms": 25.0, "map_points": 300, "local_ba_ms": 150.0,
           "hold_position_rms_mm": 15.0, "flight_position_rms_mm": 30.0}  # fmt: skip
PTAM_LOCAL_BA_MS = 170.0  # Klein & Murray 2007, 5 keyframes x 1000 points


# --- the sequence -----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SequenceSpec:
    """The simulated flight: init move, then a hover with sway, yaw and a push (units in the names)."""

    frames: int = 360
    fps: float = 30.0
    scene: str = "college-room"
    seed: int = 0
    init_frames: int = 10  # the 10 cm move takes this many frames; keyframe 2 is frame `init_frames`
    init_baseline_m: float = 0.10
    sway_m: tuple[float, float, float] = (0.03, 0.02, 0.015)  # amplitude right, forward, up
    sway_hz: tuple[float, float, float] = (0.23, 0.17, 0.31)
    yaw_deg: float = 2.0
    yaw_hz: float = 0.11
    push_m: float = 0.20  # sideways (to the left), out and back (peak tilt ~7 deg)
    push_s: float = 2.0  # out in half of it, back in the other half
    push_at: float = 0.45  # the push starts at this fraction of the hover
    exposure_s: float = 0.02  # motion-blur exposure of the push frames
    # A flight instead of the hover (`--flight M`): after the init, one elliptical loop of this path length [m]
    # (semi-axes right : forward = 4 : 3, so 5 m is 0.9 m right / 0.68 m forward and back) from rest to rest, no
    # sway, yaw or push; the drone tilts with its acceleration. 0: the hover.
    flight_m: float = 0.0
    flight_speed_m_s: float = 0.25  # [m/s] mean speed along the loop (peak ~1.6x)

    def key(self) -> str:
        """Cache key: every field, the version and the trajectory code (editing it re-renders)."""
        code = inspect.getsource(_offset) + inspect.getsource(camera_pose)
        blob = json.dumps({**asdict(self), "v": SEQUENCE_VERSION, "code": code}, sort_keys=True).encode()
        return hashlib.sha1(blob).hexdigest()[:12]

    @property
    def push_start_s(self) -> float:
        hover_s = (self.frames - 1 - self.init_frames) / self.fps
        return self.init_frames / self.fps + self.push_at * hover_s

    def is_push(self, t: float) -> bool:
        return self.push_start_s - 0.05 <= t <= self.push_start_s + self.push_s + 0.05


def _smoothstep(s: float) -> float:
    """0 -> 1 with zero slope at both ends (half a cosine)."""
    s = min(max(s, 0.0), 1.0)
    return 0.5 - 0.5 * math.cos(math.pi * s)


def flight_semi_axes(path_m: float) -> tuple[float, float]:
    """(a, b) [m] of the ellipse with b = 0.75 a whose perimeter (Ramanujan) is `path_m`."""
    a, b = 1.0, 0.75
    perim = math.pi * (3 * (a + b) - math.sqrt((3 * a + b) * (a + 3 * b)))
    return path_m / perim * a, path_m / perim * b


def _offset(spec: SequenceSpec, t: float) -> tuple[FloatArray, float]:
    """Camera offset from the take-off pose at time t [s]: (right, forward, up) [m] and yaw [rad]."""
    t_init = spec.init_frames / spec.fps
    right = spec.init_baseline_m * _smoothstep(t / t_init)
    off = np.array([right, 0.0, 0.0])
    yaw = 0.0
    if t > t_init and spec.flight_m > 0.0:
        a, b = flight_semi_axes(spec.flight_m)
        theta = 2.0 * math.pi * _smoothstep((t - t_init) / (spec.flight_m / spec.flight_speed_m_s))
        off[0] += a * (1.0 - math.cos(theta))
        off[1] += b * math.sin(theta)
        return off, yaw
    if t > t_init:
        tau = t - t_init
        ramp = _smoothstep(tau / 1.0)  # sway fades in over the first second of the hover
        for i in range(3):
            off[i] += ramp * spec.sway_m[i] * math.sin(2 * math.pi * spec.sway_hz[i] * tau + i)
        yaw = ramp * math.radians(spec.yaw_deg) * math.sin(2 * math.pi * spec.yaw_hz * tau)
        tp = (t - spec.push_start_s) / spec.push_s
        if 0.0 < tp < 1.0:
            # 64 s^3 (1 - s)^3: out and back, zero velocity and acceleration (tilt) at both ends, peak 1 at s = 0.5.
            off[0] -= spec.push_m * 64.0 * (tp * (1.0 - tp)) ** 3
    return off, yaw


def camera_pose(spec: SequenceSpec, T0: FloatArray, t: float) -> FloatArray:
    """Ground-truth T_world_cam at time t: the offset in the take-off camera's (level) axes, yaw about world z, and
    in the hover the tilt a multirotor needs for its horizontal acceleration (roll/pitch = atan(a / g))."""
    right_w = T0[:3, 0]
    fwd_w = np.array([T0[0, 2], T0[1, 2], 0.0])
    fwd_w /= np.linalg.norm(fwd_w)
    h = 1e-3
    o_m, _ = _offset(spec, t - h)
    o_0, yaw = _offset(spec, t)
    o_p, _ = _offset(spec, t + h)
    acc = (o_p - 2 * o_0 + o_m) / (h * h)
    if t <= spec.init_frames / spec.fps:
        acc[:] = 0.0  # the init move is a level translation, as in the paper (keyframe 2 level like keyframe 1)
    roll = math.atan(acc[0] / 9.81)  # accelerating right: right side down (body y is left)
    pitch = math.atan(acc[1] / 9.81)  # accelerating forward: nose down
    yaw0 = math.atan2(fwd_w[1], fwd_w[0])
    R = rotation_world_body(roll, pitch, yaw0 + yaw) @ R_BODY_CAM_ARDRONE2
    c = T0[:3, 3] + o_0[0] * right_w + o_0[1] * fwd_w + np.array([0.0, 0.0, o_0[2]])
    return make_pose(R, c)


def _render_sequence(
    spec: SequenceSpec,
) -> tuple[npt.NDArray[np.uint8], FloatArray, npt.NDArray[np.bool_], npt.NDArray[np.float32], float]:
    from services.sim.renderer import Renderer
    from services.sim.scene import load_scene

    scene = load_scene(spec.scene)
    renderer = Renderer(scene, CAMERA)
    rng = np.random.default_rng(spec.seed)
    T0 = scene.takeoff_camera_pose()
    images = np.empty((spec.frames, CAMERA.height, CAMERA.width), np.uint8)
    poses = np.empty((spec.frames, 4, 4))
    blurred = np.zeros(spec.frames, bool)
    ms = []
    for k in range(spec.frames):
        t = k / spec.fps
        T = camera_pose(spec, T0, t)
        motion = None
        if spec.is_push(t):
            e = spec.exposure_s / 2
            motion = (camera_pose(spec, T0, t - e), camera_pose(spec, T0, t + e))
            blurred[k] = True
        t0 = time.perf_counter()
        images[k] = renderer.render(T, motion=motion, rng=rng)
        ms.append((time.perf_counter() - t0) * 1e3)
        poses[k] = T
    inv_depth0 = renderer.render_layers(poses[0]).inverse_depth.astype(np.float32)
    return images, poses, blurred, inv_depth0, float(np.median(ms))


def load_sequence(spec: SequenceSpec, cache_dir: Path) -> dict[str, Any]:
    """The rendered frames (N, H, W) uint8, true T_world_cam (N, 4, 4), motion-blur flags and frame 0's clean
    inverse depth (for the ground-truth map), from the cache or rendered (and cached). The cache is keyed by every
    field of the spec and the trajectory code."""
    stem = cache_dir / f"vision_seq_{spec.key()}"
    img_path, meta_path = stem.with_suffix(".npy"), stem.with_suffix(".npz")
    if img_path.exists() and meta_path.exists():
        images = np.load(img_path, mmap_mode="r")
        meta = np.load(meta_path)
        if images.shape[0] == spec.frames:
            return {"images": images, "poses": meta["poses"], "blurred": meta["blurred"], "cached": True,
                    "inv_depth0": meta["inv_depth0"], "render_ms": float(meta["render_ms"]),
                    "path": str(img_path)}  # fmt: skip
    images, poses, blurred, inv_depth0, render_ms = _render_sequence(spec)
    cache_dir.mkdir(parents=True, exist_ok=True)
    np.save(img_path, images)
    np.savez(meta_path, poses=poses, blurred=blurred, inv_depth0=inv_depth0, render_ms=render_ms)
    return {"images": images, "poses": poses, "blurred": blurred, "cached": False, "inv_depth0": inv_depth0,
            "render_ms": render_ms, "path": str(img_path)}  # fmt: skip


def truth_map(seq: dict[str, Any], config: TrackerConfig, half_window_px: int = 3) -> Map:
    """A ground-truth map at frame 0: one fixed keyframe (`make_keyframe`: FAST corners at every level) and a point
    at each corner with an exact position and patch normal from the clean render's inverse depth
    (`services.vision.synthetic.truth_map`). Stands in for a grown PTAM map (points at all four levels, so the
    coarse stage runs), which the two-keyframe initialisation alone does not give."""
    from services.vision import synthetic
    from services.vision.tracker import make_keyframe

    T = np.asarray(seq["poses"][0], dtype=np.float64)
    kf = make_keyframe(np.ascontiguousarray(seq["images"][0]), T, CAMERA, keyframe_id=0, config=config)
    kf.fixed = True
    return synthetic.truth_map(kf, seq["inv_depth0"], half_window_px)


def over_pyramid_fast(stages_ms: dict[str, float]) -> float:
    """Median tracker time per frame as a multiple of its own pyramid + FAST stage's median (stage medians [ms]):
    a figure far less sensitive than the milliseconds to the machine's speed at the time (module docstring)."""
    pf = stages_ms.get("pyramid_fast", 0.0)
    return stages_ms["total"] / pf if pf > 0 else math.nan


def run_truth_map(seq: dict[str, Any], spec: SequenceSpec, config: TrackerConfig) -> dict[str, Any]:
    """The tracker alone on every frame after frame 0 against `truth_map` (world frame: no alignment needed)."""
    from services.vision.tracker import Tracker

    m = truth_map(seq, config)
    tracker = Tracker(m, CAMERA, config)
    dt_ns = round(1e9 / spec.fps)
    wall, cpu, quality, est, true = [], [], [], [], []
    stages: dict[str, list[float]] = {}
    levels = np.bincount([p.source_level for p in m.points.values()], minlength=config.pyramid_levels)
    found = []
    for k in range(1, spec.frames):
        img = np.ascontiguousarray(seq["images"][k])
        c0 = time.thread_time()
        res = tracker.track(img, (k + 1) * dt_ns, k)
        cpu.append((time.thread_time() - c0) * 1e3)
        wall.append(res.timings["total"])
        for name, v in res.timings.items():
            stages.setdefault(name, []).append(v)
        quality.append(res.quality)
        found.append(len(res.found.ids))
        if res.quality != "lost":
            est.append(res.T_world_cam)
            true.append(seq["poses"][k])
    n = len(quality)
    out: dict[str, Any] = {"map_points": len(m.points), "map_levels": [int(v) for v in levels], "tracked_frames": n,
                           "track_ms": stats(wall), "track_cpu_ms": stats(cpu),
                           "stages_ms": {k: float(np.median(v)) for k, v in stages.items()},
                           "tracked_fraction": sum(q != "lost" for q in quality) / n,
                           "good_fraction": sum(q == "good" for q in quality) / n,
                           "found_median": float(np.median(found))}  # fmt: skip
    out["track_over_pyramid_fast"] = over_pyramid_fast(out["stages_ms"])
    if len(est) >= 3:
        out["accuracy"] = pose_errors(np.array(est), np.array(true))
    return out


# --- alignment --------------------------------------------------------------------------------------------------------


def umeyama(src: FloatArray, dst: FloatArray, with_scale: bool) -> tuple[float, FloatArray, FloatArray]:
    """s, R, t minimising |dst - (s R src + t)|^2 over (n, 3) point sets (s = 1 without `with_scale`)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    U, D, Vt = np.linalg.svd(xd.T @ xs / len(src))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / ((xs**2).sum() / len(src))) if with_scale else 1.0
    return s, R, mu_d - s * R @ mu_s


def pose_errors(est: FloatArray, truth: FloatArray) -> dict[str, float]:
    """Position errors [mm] (raw, SE(3)-aligned, Sim(3)-aligned with its scale) and rotation errors [deg] of
    estimated vs true T_world_cam (n, 4, 4) in the same (map) frame."""
    pe, pt = est[:, :3, 3], truth[:, :3, 3]
    raw = np.linalg.norm(pe - pt, axis=1)
    out: dict[str, float] = {"position_rms_mm": 1e3 * float(np.sqrt(np.mean(raw**2))),
                             "position_max_mm": 1e3 * float(raw.max())}  # fmt: skip
    if len(pe) >= 3:
        _, R, t = umeyama(pe, pt, False)
        e = np.linalg.norm(pt - (pe @ R.T + t), axis=1)
        out["aligned_rms_mm"] = 1e3 * float(np.sqrt(np.mean(e**2)))
        out["aligned_max_mm"] = 1e3 * float(e.max())
        s, R, t = umeyama(pe, pt, True)
        e = np.linalg.norm(pt - (s * pe @ R.T + t), axis=1)
        out["sim3_rms_mm"] = 1e3 * float(np.sqrt(np.mean(e**2)))
        out["sim3_scale"] = s
        out["scale_error"] = abs(s - 1.0)
    rot = np.array([np.linalg.norm(log_so3(a[:3, :3].T @ b[:3, :3])) for a, b in zip(est, truth, strict=True)])
    out["rotation_rms_deg"] = math.degrees(float(np.sqrt(np.mean(rot**2))))
    out["rotation_max_deg"] = math.degrees(float(rot.max()))
    return out


# --- the pipeline run -------------------------------------------------------------------------------------------------


def run_pipeline(seq: dict[str, Any], spec: SequenceSpec, config: TrackerConfig | None = None) -> dict[str, Any]:
    """Initialise as the paper does and track every frame; the mapper runs synchronously (module docstring)."""
    from services.vision.core import TrackerCore
    from services.vision.mapper_core import MapperCore
    from services.vision.mapsync import pose_matrix

    images, poses = seq["images"], seq["poses"]
    core, mapper = TrackerCore(CAMERA, config), MapperCore(CAMERA)
    dt_ns = round(1e9 / spec.fps)
    c1 = poses[0][:3, 3]
    to_map = np.eye(4)
    to_map[:3, 3] = -c1  # no navdata: the map is the world shifted to keyframe 1's centre (yaw 0 at take-off)
    mapper_ms: list[float] = []
    idle_ms: list[float] = []
    init: dict[str, Any] = {"ok": False}

    def send(c: Any) -> Any:
        if c is None:
            return None
        t0 = time.perf_counter()
        up = mapper.on_candidate(c)
        if up is not None:
            core.on_map(up)
        mapper_ms.append((time.perf_counter() - t0) * 1e3)
        return up

    wall, cpu, frames, est, true, quality = [], [], [], [], [], []
    stages: dict[str, list[float]] = {}
    n_candidates = 0
    for k in range(spec.frames):
        img = np.ascontiguousarray(images[k])
        t_ns = (k + 1) * dt_ns
        c0, w0 = time.thread_time(), time.perf_counter()
        pose, cand = core.on_frame(img, t_ns, k)
        w1, c1_ = time.perf_counter(), time.thread_time()
        if k == 0:
            send(core.request_keyframe().candidate)
            continue
        if k == spec.init_frames:
            out = core.request_keyframe()
            up = send(out.candidate)
            init = {"ok": up is not None and up.event == "init", "message": up.message if up is not None else "",
                    "points": len(core.map.points), "frame": k}  # fmt: skip
            if init["ok"] and out.candidate is not None:
                i = up.keyframe_ids.index(out.candidate.keyframe_id)
                x, y, z = up.keyframe_poses[7 * i : 7 * i + 3]
                init["scale_error"] = abs(math.hypot(x, y, z) - spec.init_baseline_m) / spec.init_baseline_m
            continue
        if k < spec.init_frames or core.state != "tracking":
            continue
        res = core.tracker.last_result
        assert res is not None
        wall.append(res.timings["total"])
        cpu.append((c1_ - c0) * 1e3)
        frames.append((w1 - w0) * 1e3)
        for name, v in res.timings.items():
            stages.setdefault(name, []).append(v)
        quality.append(pose.quality)
        if pose.quality != "lost":
            est.append(pose_matrix(pose.T_map_cam))
            true.append(to_map @ poses[k])
        if cand is not None:
            n_candidates += 1
            up = send(cand)
            if up is not None and up.event == "keyframe":
                t0 = time.perf_counter()
                up2 = mapper.idle(lambda: False)
                if up2 is not None:
                    core.on_map(up2)
                idle_ms.append((time.perf_counter() - t0) * 1e3)

    n = len(quality)
    out_: dict[str, Any] = {"init": init, "tracked_frames": n}
    if n == 0:
        return out_
    out_["track_ms"] = stats(wall)
    out_["on_frame_ms"] = stats(frames)
    out_["track_cpu_ms"] = stats(cpu)
    out_["stages_ms"] = {name: float(np.median(v)) for name, v in stages.items()}
    out_["track_over_pyramid_fast"] = over_pyramid_fast(out_["stages_ms"])
    out_["tracked_fraction"] = sum(q != "lost" for q in quality) / n
    out_["good_fraction"] = sum(q == "good" for q in quality) / n
    out_["lost_frames"] = sum(q == "lost" for q in quality)
    out_["relocalised"] = core.stats.relocalised
    out_["map"] = {"points": len(core.map.points), "keyframes": len(core.map.keyframes), "candidates": n_candidates,
                   "mapper_keyframe_ms": stats(mapper_ms[2:]) if len(mapper_ms) > 2 else None,
                   "mapper_init_ms": mapper_ms[1] if len(mapper_ms) > 1 else None,
                   "mapper_idle_ms": stats(idle_ms) if idle_ms else None}  # fmt: skip
    if len(est) >= 3:
        out_["accuracy"] = pose_errors(np.array(est), np.array(true))
    # The trajectory in the map frame (for the peer's comparison and plots).
    out_["_trajectory"] = (np.array(est), np.array(true))
    return out_


def bench_baselines(images: npt.NDArray[np.uint8], config: TrackerConfig, n: int) -> dict[str, Any]:
    """Pyramid + FAST alone (the tracker's first stage; a lower bound) and OpenCV ORB-1000 (the peer's CPU speed
    reference), on the same frames."""
    step = max(1, len(images) // n)
    pf, orb_ms = [], []
    orb = cv2.ORB_create(nfeatures=1000, scaleFactor=1.2, nlevels=8, fastThreshold=20)  # type: ignore[attr-defined]
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        for k in range(0, len(images), step):
            img = np.ascontiguousarray(images[k])
            t0 = time.perf_counter()
            detect_corners(build_pyramid(img, config.pyramid_levels), config.fast_threshold, config.fast_border_px)
            t1 = time.perf_counter()
            orb.detectAndCompute(img, None)
            t2 = time.perf_counter()
            pf.append((t1 - t0) * 1e3)
            orb_ms.append((t2 - t1) * 1e3)
    finally:
        cv2.setNumThreads(threads)
    return {"pyramid_fast_ms": stats(pf), "orb1000_ms": stats(orb_ms)}


# --- bundle adjustment ------------------------------------------------------------------------------------------------


def bench_bundle(repeats: int) -> dict[str, Any]:
    from services.vision.bundle import global_bundle_adjust, local_bundle_adjust

    base = ba_problem()  # 5 keyframes x 1000 points, 0.5 px noise, perturbed by 1 cm / 0.5 deg / 2 cm
    out: dict[str, Any] = {}
    for name, fn in (("local", lambda m: local_bundle_adjust(m, 4)), ("global", global_bundle_adjust)):
        ms, res = [], None
        for _ in range(repeats):
            m = copy.deepcopy(base)
            t0 = time.perf_counter()
            res = fn(m)
            ms.append((time.perf_counter() - t0) * 1e3)
        assert res is not None
        out[name] = {"ms": stats(ms), "points": res.n_points, "measurements": res.n_measurements,
                     "keyframes": res.n_keyframes, "adjustable": res.n_adjustable, "iterations": res.iterations,
                     "initial_rms_px": res.initial_rms_px, "final_rms_px": res.final_rms_px}  # fmt: skip
    return out


# --- the ORB-SLAM3 peer -----------------------------------------------------------------------------------------------


def _peer_available() -> str | None:
    """None if `import pyorbslam3` works in this interpreter (checked in a child: it is a large C++ module), else
    the reason."""
    if not (PEER_DIR / "run_peer.py").exists():
        return f"{PEER_DIR}/run_peer.py not found"
    done = subprocess.run([sys.executable, "-c", "import pyorbslam3"], capture_output=True, text=True, timeout=60)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["import failed"])[-1]
        return f"pyorbslam3 not importable ({last}); `pip install pyorbslam3==0.1.1` to compare"
    return None


def _quat_xyzw(R: FloatArray) -> FloatArray:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (largest-eigenvector method)."""
    K = np.array([
        [R[0, 0] - R[1, 1] - R[2, 2], R[1, 0] + R[0, 1], R[2, 0] + R[0, 2], R[2, 1] - R[1, 2]],
        [R[1, 0] + R[0, 1], R[1, 1] - R[0, 0] - R[2, 2], R[2, 1] + R[1, 2], R[0, 2] - R[2, 0]],
        [R[2, 0] + R[0, 2], R[2, 1] + R[1, 2], R[2, 2] - R[0, 0] - R[1, 1], R[1, 0] - R[0, 1]],
        [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], R[0, 0] + R[1, 1] + R[2, 2]],
    ]) / 3.0  # fmt: skip
    w, V = np.linalg.eigh(K)
    q: FloatArray = V[:, int(np.argmax(w))]
    return q if q[3] >= 0 else -q


def _tum_line(t: float, T: FloatArray) -> str:
    q = _quat_xyzw(T[:3, :3])
    return f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], *q))


def run_peer(seq: dict[str, Any], spec: SequenceSpec, cache_dir: Path) -> dict[str, Any]:
    """ORB-SLAM3 on the frames undistorted to a pinhole covering the lens' whole field (focal 0.8 x ours, so the
    image is about as large as ours), ground truth in the same map frame as our tracker's."""
    reason = _peer_available()
    if reason is not None:
        return {"skipped": reason}
    K, size = CAMERA.pinhole_covering(scale=0.8)
    mx, my = CAMERA.undistort_map(K, size)
    root = cache_dir / f"vision_peer_{spec.key()}"
    img_dir = root / "images"
    if not (root / "groundtruth.txt").exists():
        if img_dir.exists():
            shutil.rmtree(img_dir)
        img_dir.mkdir(parents=True)
        for k in range(spec.frames):
            und = cv2.remap(np.ascontiguousarray(seq["images"][k]), mx, my, cv2.INTER_LINEAR)
            cv2.imwrite(str(img_dir / f"{k:06d}.png"), und)
        c1 = seq["poses"][0][:3, 3]
        lines = []
        for k in range(spec.frames):
            T = seq["poses"][k].copy()
            T[:3, 3] -= c1
            lines.append(_tum_line(k / spec.fps, T))
        (root / "times.txt").write_text("".join(f"{k / spec.fps:.6f}\n" for k in range(spec.frames)))
        (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    vocab = cache_dir / "ORBvoc_small.txt"
    if not vocab.exists():
        with gzip.open(PEER_DIR / "ORBvoc_small.txt.gz", "rb") as src, open(vocab, "wb") as dst:
            shutil.copyfileobj(src, dst)
    cmd = [sys.executable, str(PEER_DIR / "run_peer.py"), "--images", str(img_dir), "--fps", str(spec.fps),
           "--fx", f"{K[0, 0]:.6f}", "--fy", f"{K[1, 1]:.6f}", "--cx", f"{K[0, 2]:.6f}", "--cy", f"{K[1, 2]:.6f}",
           "--vocab", str(vocab), "--log", str(root / "orbslam3.log"), "--out-dir", str(root / "run")]  # fmt: skip
    t0 = time.monotonic()
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    if done.returncode != 0:
        return {"skipped": f"run_peer.py failed (rc {done.returncode}): {done.stderr.strip()[-400:]}"}
    out: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    out["elapsed_s"] = time.monotonic() - t0
    out["pinhole"] = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": size[0], "height": size[1]}
    return out


# --- the whole benchmark ----------------------------------------------------------------------------------------------


def flight_frames(spec: SequenceSpec) -> int:
    """Frames for the init, the loop and 1 s at rest after it."""
    return spec.init_frames + round((spec.flight_m / spec.flight_speed_m_s + 1.0) * spec.fps)


def run(
    out_json: Path | None,
    frames: int = 360,
    *,
    quick: bool = False,
    peer: str | None = None,
    cache_dir: Path | None = None,
    config: TrackerConfig | None = None,
    flight_m: float = 0.0,
    hover_s: float = 0.0,
) -> dict[str, Any]:
    t_start = time.monotonic()
    cache = cache_dir if cache_dir is not None else REPO_ROOT / "out" / "bench"
    spec = SequenceSpec(frames=frames)
    if flight_m > 0.0:
        spec = SequenceSpec(flight_m=flight_m, push_m=0.0)
        spec = SequenceSpec(frames=flight_frames(spec), flight_m=flight_m, push_m=0.0)
    cfg = config or TrackerConfig()
    result: dict[str, Any] = {
        **result_header("vision", quick),
        "load_avg_start": list(os.getloadavg()),  # 1, 5, 15 min (module docstring: the machine's speed varies)
        "targets": TARGETS,
        "mapper_in_process": "synchronous: keyframe candidates and one idle step (global BA) between two frames",
    }
    seq = load_sequence(spec, cache)
    result["sequence"] = {**asdict(spec), "width": CAMERA.width, "height": CAMERA.height, "cached": seq["cached"],
                          "render_ms_median": seq["render_ms"], "motion_blur_frames": int(seq["blurred"].sum()),
                          "cache": seq["path"]}  # fmt: skip
    pipe = run_pipeline(seq, spec, cfg)
    traj = pipe.pop("_trajectory", None)
    result["pipeline"] = pipe
    result["truth_map"] = run_truth_map(seq, spec, cfg)
    result["baselines"] = bench_baselines(seq["images"], cfg, 60 if quick else 200)
    result["bundle"] = bench_bundle(1 if quick else 5)
    from dronestab.bench import vision_mapper  # the mapper's epipolar search and the long hover

    result["epipolar"] = vision_mapper.bench_epipolar(seq, spec.init_frames, 1 if quick else 3)
    if hover_s > 0:
        result["hover"] = vision_mapper.bench_hover(hover_s)
    if peer == "orbslam3":
        result["peer"] = {"name": "orbslam3", **run_peer(seq, spec, cache)}
        if traj is not None and len(traj[0]) >= 3:
            s, R, t = umeyama(traj[0][:, :3, 3], traj[1][:, :3, 3], True)
            e = traj[1][:, :3, 3] - (s * traj[0][:, :3, 3] @ R.T + t)
            result["peer"]["ours_ate_cm"] = 100 * float(np.sqrt(np.mean(np.sum(e**2, axis=1))))
    result["elapsed_s"] = time.monotonic() - t_start
    result["load_avg_end"] = list(os.getloadavg())
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps(result, indent=2, default=float) + "\n")
    return result


def _ok(v: float | None, target: float, less: bool = True) -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    return "ok" if (v <= target if less else v >= target) else "MISSED"


def format_table(r: dict[str, Any]) -> str:
    p = r["pipeline"]
    sq = r["sequence"]
    tg = r["targets"]
    lines = [
        f"dronestab vision bench  {r['date']}  {'quick' if r['quick'] else 'full'} run, {r['elapsed_s']:.1f} s",
        f"sequence: {sq['scene']} {sq['width']}x{sq['height']} @ {sq['fps']:.0f} Hz, {sq['frames']} frames "
        f"({sq['motion_blur_frames']} motion-blurred){' (cached)' if sq['cached'] else ''}",
    ]
    if "load_avg_start" in r:
        lines.append(f"load average (1 min) {r['load_avg_start'][0]:.2f} at the start, "
                     f"{r.get('load_avg_end', [math.nan])[0]:.2f} at the end")  # fmt: skip
    lines.append("")
    init = p.get("init", {})
    lines.append(f"1. initialisation: {'ok' if init.get('ok') else 'FAILED'} at frame {init.get('frame')}: "
                 f"{init.get('message', '')}")  # fmt: skip
    if "scale_error" in init:
        lines.append(f"   keyframe-2 baseline scale error {100 * init['scale_error']:.2f} %")
    if "track_ms" not in p:
        lines.append("   no frame tracked")
        return "\n".join(lines)
    tm, cpu = p["track_ms"], p["track_cpu_ms"]
    lines += [
        "",
        f"2. tracker, {p['tracked_frames']} frames after init (wall ms per frame, the tracker's own timing)",
        f"   median {tm['median']:6.2f}   target <= {tg['track_median_ms']:.0f}   "
        f"{_ok(tm['median'], tg['track_median_ms'])}",
        f"   p99    {tm['p99']:6.2f}   target <= {tg['track_p99_ms']:.0f}   {_ok(tm['p99'], tg['track_p99_ms'])}",
        f"   p90 {tm['p90']:.2f}, max {tm['max']:.2f}; thread CPU median {cpu['median']:.2f}; on_frame() median "
        f"{p['on_frame_ms']['median']:.2f}; {p.get('track_over_pyramid_fast', math.nan):.1f}x its pyramid + FAST",
        "   stages (median ms): " + ", ".join(f"{k} {v:.2f}" for k, v in p["stages_ms"].items() if k != "total"),
        "",
        f"3. tracking: {100 * p['tracked_fraction']:.1f} % tracked ({100 * p['good_fraction']:.1f} % good), "
        f"{p['lost_frames']} lost, {p['relocalised']} relocalised",
    ]
    mp = p["map"]
    lines.append(f"   map {mp['points']} points (>= {tg['map_points']} {_ok(mp['points'], tg['map_points'], False)}), "
                 f"{mp['keyframes']} keyframes, {mp['candidates']} candidates")  # fmt: skip
    if mp.get("mapper_keyframe_ms"):
        lines.append(f"   mapper (synchronous here): keyframe median {mp['mapper_keyframe_ms']['median']:.0f} ms"
                     + (f", idle/global BA median {mp['mapper_idle_ms']['median']:.0f} ms" if mp.get("mapper_idle_ms")
                        else ""))  # fmt: skip
    acc = p.get("accuracy")
    if acc:
        if sq.get("flight_m", 0.0) > 0.0:
            target, what = tg["flight_position_rms_mm"], f"a {sq['flight_m']:.1f} m flight"
        else:
            target, what = tg["hold_position_rms_mm"], f"a {sq['frames'] / sq['fps']:.0f} s hold with a push"
        lines.append(f"   pose vs truth over {what}: raw position RMS {acc['position_rms_mm']:.1f} mm, target <= "
                     f"{target:.0f} mm {_ok(acc['position_rms_mm'], target)}")  # fmt: skip
        lines += [
            f"   position vs truth (mm): raw RMS {acc['position_rms_mm']:.1f} / max {acc['position_max_mm']:.1f}; "
            f"SE(3)-aligned RMS {acc['aligned_rms_mm']:.1f} / max {acc['aligned_max_mm']:.1f}; Sim(3) RMS "
            f"{acc['sim3_rms_mm']:.1f}",
            f"   scale error {100 * acc['scale_error']:.2f} %; rotation RMS {acc['rotation_rms_deg']:.3f} / max "
            f"{acc['rotation_max_deg']:.3f} deg",
        ]
    tmap = r.get("truth_map")
    if tmap:
        tt, ta = tmap["track_ms"], tmap.get("accuracy", {})
        lines += [
            "",
            f"4. tracker alone on a ground-truth map at frame 0 ({tmap['map_points']} points, per level "
            f"{tmap['map_levels']}: the coarse stage runs; {tmap['tracked_frames']} frames)",
            f"   median {tt['median']:6.2f} {_ok(tt['median'], tg['track_median_ms'])}, p99 {tt['p99']:6.2f} "
            f"{_ok(tt['p99'], tg['track_p99_ms'])}, CPU median {tmap['track_cpu_ms']['median']:.2f}; "
            f"{100 * tmap['tracked_fraction']:.1f} % tracked, {100 * tmap['good_fraction']:.1f} % good, "
            f"{tmap['found_median']:.0f} found per frame; {tmap.get('track_over_pyramid_fast', math.nan):.1f}x its "
            "pyramid + FAST",
            "   stages (median ms): " + ", ".join(f"{k} {v:.2f}" for k, v in tmap["stages_ms"].items() if k != "total"),
        ]
        if ta:
            lines.append(f"   position vs truth RMS {ta['position_rms_mm']:.2f} / max {ta['position_max_mm']:.2f} mm, "
                         f"rotation max {ta['rotation_max_deg']:.3f} deg")  # fmt: skip
    b = r["baselines"]
    lines += [
        "",
        "5. baselines, same frames (median ms)",
        f"   pyramid + FAST      {b['pyramid_fast_ms']['median']:6.2f}   (lower bound; tracker = "
        f"{tm['median'] / b['pyramid_fast_ms']['median']:.1f}x)",
        f"   OpenCV ORB-1000     {b['orb1000_ms']['median']:6.2f}   (CPU speed reference, 1 thread)",
    ]
    ba = r["bundle"]
    lo, gl = ba["local"], ba["global"]
    lines += [
        "",
        f"6. bundle adjustment, synthetic {gl['keyframes']} keyframes x {gl['points']} points (median ms of "
        f"{lo['ms']['n']})",
        f"   local  {lo['ms']['median']:7.1f}   ({lo['adjustable']} adjustable, {lo['measurements']} measurements, "
        f"{lo['iterations']} it.) target <= {tg['local_ba_ms']:.0f} {_ok(lo['ms']['median'], tg['local_ba_ms'])}; "
        f"PTAM {PTAM_LOCAL_BA_MS:.0f}",
        f"   global {gl['ms']['median']:7.1f}   ({gl['adjustable']} adjustable, {gl['iterations']} it., RMS "
        f"{gl['initial_rms_px']:.2f} -> {gl['final_rms_px']:.3f} px)",
    ]
    peer = r.get("peer")
    if peer is not None:
        lines.append("")
        if "skipped" in peer:
            lines.append(f"7. peer {peer['name']}: skipped: {peer['skipped']}")
        else:
            d = peer.get("details", {})
            lines += [
                f"7. peer {peer['name']} (undistorted {peer['pinhole']['width']}x{peer['pinhole']['height']}, "
                "paced at 30 Hz, its own threads)",
                f"   {'':18s} {'ours':>9s} {'ORB-SLAM3':>10s}",
                f"   {'median ms':18s} {tm['median']:9.2f} {peer['median_ms']:10.2f}",
                f"   {'p99 ms':18s} {tm['p99']:9.2f} {peer['p99_ms']:10.2f}",
                f"   {'tracked fraction':18s} {p['tracked_fraction']:9.3f} {peer['tracked_fraction']:10.3f}",
                f"   {'ATE Sim(3) cm':18s} {peer.get('ours_ate_cm', float('nan')):9.2f} "
                f"{peer['ate_cm'] if peer['ate_cm'] is not None else float('nan'):10.2f}",
                f"   ORB-SLAM3: initialised at frame {peer['initialised_frame']}, steady median "
                f"{d.get('steady_median_ms')} ms, {d.get('process_cpu_cores')} cores, other load "
                f"{d.get('foreign_cpu_cores')} cores, ORB-1000 calibration {d.get('calib_cv2_orb1000_ms')} ms",
            ]
    from dronestab.bench import vision_mapper

    lines += vision_mapper.format_lines(r)
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="dronestab bench vision", description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=Path("out/bench/vision.json"))
    ap.add_argument("--frames", type=int, default=None, help="sequence length (default 360; --quick 120)")
    ap.add_argument("--quick", action="store_true", help="fewer frames and repetitions")
    ap.add_argument("--peer", choices=("orbslam3",), help="also run this peer on the same frames")
    ap.add_argument("--hover", type=float, default=0.0, metavar="S",
                    help="also hover S simulated seconds with a keyframe a second, with and without keyframe "
                    "culling (map size, mapper time; dronestab/bench/vision_mapper.py)")  # fmt: skip
    ap.add_argument("--flight", type=float, default=0.0, metavar="M",
                    help="fly an elliptical loop of M metres after the init instead of the hover")  # fmt: skip
    args = ap.parse_args(argv)
    frames = args.frames if args.frames is not None else (120 if args.quick else 360)
    if frames < 20:
        ap.error("--frames must be >= 20 (the initialisation takes 11)")
    if not 0.0 <= args.flight <= 20.0:
        ap.error(f"--flight must be in [0, 20] m, got {args.flight}")
    np.seterr(all="ignore")
    if args.hover < 0:
        ap.error(f"--hover must be >= 0 s, got {args.hover}")
    r = run(args.json, frames, quick=args.quick, peer=args.peer, flight_m=args.flight, hover_s=args.hover)
    print(format_table(r))
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
