"""A long synthetic hover through the whole vision pipeline in one process, for the map-size tests and benchmarks.

`hover_run` initialises a map the paper's way (keyframe 1 at the take-off pose of a simulator scene, 10 cm to the
right, keyframe 2) with `TrackerCore` and `MapperCore` exchanging their bus messages through MessagePack, then hovers
near keyframe 2 (a few millimetres of slow sinusoidal wander, as a held drone does) for `duration_s` of simulated
time while a keyframe is forced every `keyframe_every_s` (`ops/keyframe` requests: the tracker alone would want none
while the drone stays put) and the tracker's point statistics (`vision/stats`) go to the mapper every
`stats_every_s`; the mapper's idle global bundle adjustment runs every `idle_every_s`. Optionally `bad_points` wrong
points are injected into the mapper's map after the initialisation (copies of good points at half their depth along
the same ray, with the same patch: the tracker searches them where they do not image and never finds them).

Frames: `frame_rate_hz` frames per simulated second (below the camera's 30 Hz to keep it fast), each a render of the
true pose; the truth poses repeat over a small pool of rendered images (`image_pool`) with fresh noise added per
frame, so a 2-minute hover costs seconds of rendering. No navdata: the map is level with yaw 0 at keyframe 1, so the
map frame is the scene's world frame translated to keyframe 1's camera centre and tracked positions compare with the
truth directly.

Used by tests/unit/test_vision_map_bounds.py and `dronestab bench vision --hover`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from schemas.codec import decode, encode
from schemas.keyframe import KeyframeCandidate
from schemas.map_update import MapUpdate
from schemas.point_stats import PointStats
from services.vision.camera import FovCamera
from services.vision.config import TrackerConfig
from services.vision.core import TrackerCore
from services.vision.mapper_config import MapperConfig
from services.vision.mapper_core import MapperCore
from services.vision.mapsync import pose_matrix

FloatArray = npt.NDArray[np.float64]


@dataclass
class HoverSample:
    """The state once per simulated second."""

    t_s: float  # [s] since the hover began
    mapper_keyframes: int
    mapper_points: int
    tracker_keyframes: int
    tracker_points: int
    tracker_store: int  # keyframe images the tracker holds
    injected_left: int = 0  # injected bad points still in the mapper's map


@dataclass
class HoverResult:
    frames: int = 0
    keyframes_requested: int = 0
    lost_frames: int = 0
    errors_m: list[float] = field(default_factory=list)  # per hover frame: |tracked - true camera centre| [m]
    samples: list[HoverSample] = field(default_factory=list)
    injected: list[int] = field(default_factory=list)  # ids of the injected bad points
    injected_left: int = 0  # ... still in the mapper's map at the end
    injected_in_tracker: int = 0  # ... still in the tracker's mirror at the end
    injected_counts: dict[int, tuple[int, int]] = field(default_factory=dict)  # left ones: (found, attempted)
    cull_updates: int = 0  # "cull" snapshots the tracker applied
    keyframes_culled: int = 0
    points_culled: int = 0
    keyframe_ms: list[float] = field(default_factory=list)  # the mapper's time per forced keyframe
    idle_ms: list[float] = field(default_factory=list)  # ... per idle run (global BA)
    frame_ms: list[float] = field(default_factory=list)  # the tracker's time per frame
    wall_s: float = 0.0

    def rms_mm(self, first_s: float | None = None, last_s: float | None = None, rate_hz: float = 10.0) -> float:
        """RMS position error [mm] over the first or last seconds of the hover (all without either)."""
        e = np.asarray(self.errors_m)
        if first_s is not None:
            e = e[: max(1, round(first_s * rate_hz))]
        if last_s is not None:
            e = e[-max(1, round(last_s * rate_hz)) :]
        return float(np.sqrt(np.mean(np.square(e)))) * 1e3 if len(e) else math.nan


def _shift(T0: FloatArray, right_m: float, up_m: float = 0.0, fwd_m: float = 0.0) -> FloatArray:
    T = T0.copy()
    T[:3, 3] = T0[:3, 3] + T0[:3, :3] @ np.array([right_m, 0.0, fwd_m]) + np.array([0.0, 0.0, up_m])
    return T


def inject_bad_points(mapper: MapperCore, n: int, rng: np.random.Generator, min_depth_m: float = 2.0) -> list[int]:
    """Copies of `n` random good points of the first keyframe (depth >= min_depth_m) at half their depth along the
    same ray, with the same patch and only the source observation (bundle adjustment ignores them). Returns ids."""
    m = mapper.map
    k0 = min(m.keyframes)
    kf0 = m.keyframes[k0]
    c0 = kf0.centre
    src = [p for p in m.points.values() if p.source_kf == k0 and k0 in p.observations]
    src = [p for p in src if float((kf0.T_cam_world[:3, :3] @ p.p_world + kf0.T_cam_world[:3, 3])[2]) >= min_depth_m]
    pick = rng.choice(len(src), size=min(n, len(src)), replace=False)
    ids = []
    for i in pick.tolist():
        p = src[i]
        q = m.add_point(c0 + 0.5 * (p.p_world - c0), k0, p.source_level, p.source_uv, p.normal_world)
        q.observations[k0] = p.observations[k0].copy()
        ids.append(q.id)
    return ids


def hover_run(
    duration_s: float = 120.0,
    *,
    frame_rate_hz: float = 10.0,
    keyframe_every_s: float = 1.0,
    stats_every_s: float = 1.0,
    idle_every_s: float = 10.0,
    mapper_config: MapperConfig | None = None,
    tracker_config: TrackerConfig | None = None,
    bad_points: int = 0,
    wander_m: float = 0.005,
    image_pool: int = 24,
    scene: str = "college-room",
    seed: int = 0,
) -> HoverResult:
    """See the module docstring."""
    from services.sim.renderer import Renderer
    from services.sim.scene import load_scene

    t_wall = time.perf_counter()
    cam = FovCamera.ardrone2_front()
    sc = load_scene(scene)
    renderer = Renderer(sc, cam)
    rng = np.random.default_rng(seed)
    T0 = sc.takeoff_camera_pose()
    core = TrackerCore(cam, tracker_config)
    mapper = MapperCore(cam, mapper_config)
    out = HoverResult()
    dt_ns = round(1e9 / frame_rate_hz)
    t_ns = 0

    def deliver(up: MapUpdate | None) -> MapUpdate | None:
        if up is None:
            return None
        up = decode(encode(up), MapUpdate)
        core.on_map(up)
        out.cull_updates += up.event == "cull"
        return up

    def send(c: KeyframeCandidate | None) -> MapUpdate | None:
        if c is None:
            return None
        return deliver(mapper.on_candidate(decode(encode(c), KeyframeCandidate)))

    def frame(image: npt.NDArray[np.uint8]):  # type: ignore[no-untyped-def]
        nonlocal t_ns
        t_ns += dt_ns
        return core.on_frame(image, t_ns, t_ns // dt_ns)

    # Initialisation: keyframe 1, 10 cm to the right in 1 cm steps (trail frames to the mapper), keyframe 2.
    frame(renderer.render(T0, rng=rng))
    send(core.request_keyframe().candidate)
    for k in range(1, 11):
        _, trail = frame(renderer.render(_shift(T0, 0.01 * k), rng=rng))
        send(trail)
    up = send(core.request_keyframe().candidate)
    if up is None or up.event != "init":
        raise RuntimeError(f"the map did not initialise: {up.message if up else 'no answer'}")
    if bad_points:
        out.injected = inject_bad_points(mapper, bad_points, rng)
        deliver(mapper._update(t_ns, "snapshot"))

    # The hover: a slow wander around keyframe 2's pose; truth poses from a pool of rendered images.
    phases = rng.uniform(0.0, 2.0 * math.pi, 3)
    period_s = 7.0

    def truth(t_s: float) -> FloatArray:
        w = [math.sin(2.0 * math.pi * t_s / (period_s * (1 + 0.3 * i)) + phases[i]) for i in range(3)]
        return _shift(T0, 0.10 + wander_m * w[0], wander_m * w[1], wander_m * w[2])

    pool_t = np.linspace(0.0, period_s * 4.0, image_pool, endpoint=False)
    pool = [(truth(float(t)), renderer.render(truth(float(t)), noise_sigma=0.0)) for t in pool_t]
    n_frames = round(duration_s * frame_rate_hz)
    per_kf = max(1, round(keyframe_every_s * frame_rate_hz))
    per_stats = max(1, round(stats_every_s * frame_rate_hz))
    per_idle = max(1, round(idle_every_s * frame_rate_hz))
    per_sample = max(1, round(frame_rate_hz))
    c1 = T0[:3, 3]
    for i in range(1, n_frames + 1):
        T_true, clean = pool[i % image_pool]
        noisy = np.clip(clean + rng.normal(0.0, 2.0, clean.shape), 0, 255).astype(np.uint8)
        t0 = time.perf_counter()
        pose, cand = frame(noisy)
        out.frame_ms.append((time.perf_counter() - t0) * 1e3)
        out.frames += 1
        send(cand)
        if pose.quality == "lost":
            out.lost_frames += 1
        else:
            est = pose_matrix(pose.T_map_cam)
            out.errors_m.append(float(np.linalg.norm(est[:3, 3] - (T_true[:3, 3] - c1))))
        if i % per_stats == 0:
            report = core.point_stats(t_ns)
            if report is not None:
                deliver(mapper.on_stats(decode(encode(report), PointStats)))
        if i % per_kf == 0:
            c = core.request_keyframe().candidate
            if c is not None:
                out.keyframes_requested += 1
                t1 = time.perf_counter()
                send(c)
                out.keyframe_ms.append((time.perf_counter() - t1) * 1e3)
        if i % per_idle == 0:
            t2 = time.perf_counter()
            deliver(mapper.idle(lambda: False))
            out.idle_ms.append((time.perf_counter() - t2) * 1e3)
        if i % per_sample == 0:
            left = sum(1 for p in out.injected if p in mapper.map.points)
            out.samples.append(HoverSample(i / frame_rate_hz, len(mapper.map.keyframes), len(mapper.map.points),
                                           len(core.map.keyframes), len(core.map.points), len(core.store),
                                           left))  # fmt: skip
    out.injected_left = sum(1 for p in out.injected if p in mapper.map.points)
    out.injected_counts = {
        p: (mapper.map.points[p].n_found, mapper.map.points[p].n_attempted)
        for p in out.injected
        if p in mapper.map.points
    }
    out.injected_in_tracker = sum(1 for p in out.injected if p in core.map.points)
    out.keyframes_culled = mapper.stats.keyframes_culled
    out.points_culled = mapper.stats.points_culled
    out.wall_s = time.perf_counter() - t_wall
    return out
