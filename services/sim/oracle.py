"""`dronestab sim --oracle-vision`: a stand-in visual pose from ground truth, degraded the way a real tracker is.

Until the vision service exists this lets fusion and control be built, tuned and measured. Never on by default;
every message says `source: "oracle"`. The map frame is the world frame (metric, gravity-aligned), where the real
tracker's map would start at its first keyframe.

Degradation (all seeded): position noise σ = `sigma_base_m` + `sigma_per_m` × depth of the scene along the
optical axis (a far wall gives a worse pose), rotation noise `sigma_rot_rad` per axis; latency = the video
capture-to-arrival latency (0.12 s) + processing (`processing_s` ± `processing_jitter_s`); 30 Hz (one pose per
camera exposure) with random dropouts (`dropout`) and occasional bursts of `burst_frames` lost frames. The pose is
published when it is due (from the simulator's truth thread), stamped with the exposure time.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from dronestab.rotations import quaternion_from_matrix
from schemas.geometry import Pose, Quat, Vec3
from schemas.vision_pose import VisionPose
from services.sim.scene import Scene

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class OracleConfig:
    """Tunables of the stand-in visual pose (units in the names)."""

    sigma_base_m: float = 0.003  # [m] 0-0.1: position noise at zero depth
    sigma_per_m: float = 0.002  # [m per m] 0-0.05: growth of the position noise with scene depth
    sigma_rot_rad: float = 0.002  # [rad] 0-0.05: rotation noise per axis
    video_latency_s: float = 0.12  # [s] capture to arrival (the paper's ~120 ms)
    processing_s: float = 0.015  # [s] 0-0.2: tracker processing time
    processing_jitter_s: float = 0.005  # [s] 0-0.1: uniform ± jitter of the processing time
    dropout: float = 0.03  # [-] 0-1: probability a frame gives no pose
    burst_probability: float = 0.005  # [-] 0-1: per frame, probability a burst of lost frames starts
    burst_frames: int = 10  # frames lost in a burst
    max_depth_m: float = 30.0  # [m] depth used when the optical axis hits nothing

    def __post_init__(self) -> None:
        for name, lo, hi in (("sigma_base_m", 0, 0.1), ("sigma_per_m", 0, 0.05), ("sigma_rot_rad", 0, 0.05),
                             ("processing_s", 0, 0.2), ("processing_jitter_s", 0, 0.1), ("dropout", 0, 1),
                             ("burst_probability", 0, 1)):  # fmt: skip
            v = getattr(self, name)
            if not lo <= v <= hi:
                raise ValueError(f"oracle.{name} = {v} is outside [{lo}, {hi}]")


def _rot(axis_angle: Array) -> Array:
    theta = float(np.linalg.norm(axis_angle))
    if theta < 1e-12:
        return np.eye(3)
    k = axis_angle / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R: Array = np.eye(3) + math.sin(theta) * K + (1 - math.cos(theta)) * K @ K
    return R


class OracleVision:
    """Turns camera exposures (true T_world_cam) into delayed, noisy `VisionPose` messages."""

    def __init__(self, scene: Scene, config: OracleConfig | None = None, seed: int = 0) -> None:
        self.cfg = config or OracleConfig()
        self.scene = scene
        self._rng = np.random.default_rng((seed, 0x0A11CE))
        self._due: list[tuple[float, int, VisionPose]] = []
        self._burst_left = 0
        self._count = 0
        faces = scene.faces
        self._origins = np.array([f.origin_m for f in faces], dtype=float).reshape(-1, 3)
        self._u = np.array([f.u_axis for f in faces], dtype=float).reshape(-1, 3)
        self._v = np.array([f.v_axis for f in faces], dtype=float).reshape(-1, 3)
        self._size = np.array([f.size_m for f in faces], dtype=float).reshape(-1, 2)

    def depth(self, T_world_cam: Array) -> float:
        """[m] Distance along the optical axis to the nearest scene face (max_depth_m if none)."""
        o = T_world_cam[:3, 3]
        d = T_world_cam[:3, 2]
        n = np.cross(self._v, self._u)
        denom = n @ d
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.einsum("ij,ij->i", n, self._origins - o) / denom
            hit = o + t[:, None] * d  # faces parallel to the ray: inf/nan, masked out below
        rel = hit - self._origins
        s = np.einsum("ij,ij->i", rel, self._u)
        r = np.einsum("ij,ij->i", rel, self._v)
        ok = (
            (np.abs(denom) > 1e-9)
            & (t > 0.05)
            & (s >= 0)
            & (s <= self._size[:, 0])
            & (r >= 0)
            & (r <= self._size[:, 1])
        )
        return float(t[ok].min()) if ok.any() else self.cfg.max_depth_m

    def on_exposure(self, T_world_cam: Array, exposure_s: float, t_sample_ns: int, frame_number: int) -> None:
        """A camera exposure at sim time `exposure_s` with the true camera pose: maybe queue a pose."""
        c = self.cfg
        rng = self._rng
        if self._burst_left > 0:
            self._burst_left -= 1
            return
        if rng.random() < c.burst_probability:
            self._burst_left = c.burst_frames - 1
            return
        if rng.random() < c.dropout:
            return
        depth = self.depth(T_world_cam)
        sigma_p = c.sigma_base_m + c.sigma_per_m * depth
        p = T_world_cam[:3, 3] + rng.normal(0.0, sigma_p, 3)
        R = _rot(rng.normal(0.0, c.sigma_rot_rad, 3)) @ T_world_cam[:3, :3]
        cov = np.diag([sigma_p**2] * 3 + [c.sigma_rot_rad**2] * 3)
        msg = VisionPose(
            t_sample_ns=t_sample_ns,
            frame_number=frame_number,
            T_map_cam=Pose(position=Vec3(*map(float, p)), orientation=Quat(*quaternion_from_matrix(R))),
            covariance=[float(x) for x in cov.ravel()],
            quality="good",
            inliers=300,
            attempted=320,
            scale_status="metric",
            source="oracle",
        )
        delay = c.video_latency_s + c.processing_s + rng.uniform(-c.processing_jitter_s, c.processing_jitter_s)
        self._count += 1
        heapq.heappush(self._due, (exposure_s + delay, self._count, msg))

    def due(self, now_s: float) -> list[VisionPose]:
        """The poses whose latency has elapsed at sim time `now_s`, in order."""
        out = []
        while self._due and self._due[0][0] <= now_s:
            out.append(heapq.heappop(self._due)[2])
        return out
