"""Synthetic maps and problems with ground truth for tests and benchmarks.

- `truth_map`: a one-keyframe map whose points sit exactly on the rendered surface, from the renderer's inverse-depth
  buffer (tests/unit/test_vision_patch.py, the tracker and relocaliser tests, `dronestab bench vision`).
- `ba_truth_map`, `perturb_map`, `ba_problem`: keyframes and points with exact (or noisy) measurements, and a
  perturbed start for bundle adjustment (tests/unit/test_vision_bundle.py, `dronestab bench vision`).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from services.vision.camera import R_BODY_CAM_ARDRONE2, FovCamera
from services.vision.features import level_to_zero
from services.vision.map import Camera, Keyframe, Map
from services.vision.se3 import exp_se3, exp_so3, make_pose, transform

FloatArray = npt.NDArray[np.float64]


def truth_map(keyframe: Keyframe, inv_depth: npt.ArrayLike, half_window_px: int = 3) -> Map:
    """A map of `keyframe` (added as it is) and a point at each of its corners (every level) with an exact position
    and patch normal from the keyframe's inverse-depth image (H, W; <= 0 where nothing was drawn): a plane fit over a
    (2 half_window_px + 1)^2 window gives the depth along the corner's ray and the true surface normal (turned
    towards the camera); corners near the border, on undrawn pixels or on depth edges (not one plane) are skipped."""
    T = keyframe.T_world_cam
    camera = keyframe.camera
    m = Map()
    m.add_keyframe(keyframe)
    inv = np.asarray(inv_depth, dtype=np.float64)
    h, w = inv.shape
    hw = half_window_px
    uu, vv = np.meshgrid(np.arange(-hw, hw + 1), np.arange(-hw, hw + 1))
    for level, c in enumerate(keyframe.corners):
        for uv_l in c.uv:
            uv0 = level_to_zero(uv_l, level)
            x0, y0 = round(float(uv0[0])), round(float(uv0[1]))
            if x0 - hw < 0 or y0 - hw < 0 or x0 + hw >= w or y0 + hw >= h:
                continue
            win = inv[y0 - hw : y0 + hw + 1, x0 - hw : x0 + hw + 1]
            if np.any(win <= 0):
                continue
            xy = camera.unproject(np.stack([(uu + x0).ravel(), (vv + y0).ravel()], axis=1))
            z = 1.0 / win.ravel()
            P = np.c_[xy * z[:, None], z]
            centre = P.mean(axis=0)
            _, sv, vt = np.linalg.svd(P - centre)
            if sv[2] > 0.02 * sv[1]:  # not one plane: a depth edge
                continue
            n = vt[2]
            ray = np.r_[camera.unproject(uv0[None])[0], 1.0]
            p_cam = ray * (n @ centre) / (n @ ray)
            if n @ p_cam > 0:
                n = -n
            m.add_point(T[:3, :3] @ p_cam + T[:3, 3], keyframe.id, level, uv0, T[:3, :3] @ n)
    return m


def ba_truth_map(
    rng: np.random.Generator,
    n_kf: int = 5,
    n_points: int = 1000,
    noise_px: float = 0.0,
    camera: Camera | None = None,
) -> Map:
    """Keyframes 10 cm apart sideways (and a little up/forward), looking along world +x into a 2-4.5 m deep volume;
    every point measured in every keyframe whose image it falls in (at least two), exactly or with `noise_px` of
    Gaussian noise per axis (drawn from `rng` as the points are made; none drawn when 0). Keyframe 0 is fixed; the
    camera defaults to the AR.Drone 2 front camera."""
    cam = FovCamera.ardrone2_front() if camera is None else camera
    m = Map()
    for i in range(n_kf):
        R = exp_so3(rng.normal(0.0, 0.02, 3)) @ R_BODY_CAM_ARDRONE2
        c = np.array([0.03 * rng.normal(), -0.1 * i, 0.9 + 0.03 * rng.normal()])
        m.add_keyframe(Keyframe(i, make_pose(R, c), cam, pyramid=[], fixed=(i == 0)))
    n = 0
    while n < n_points:
        p = np.array([rng.uniform(2.0, 4.5), rng.uniform(-2.0, 2.0), rng.uniform(-0.3, 2.2)])
        obs: dict[int, FloatArray] = {}
        for k, kf in m.keyframes.items():
            uv, valid = cam.project_valid(transform(kf.T_cam_world, p))
            if valid[0] and cam.in_image(uv, 4.0)[0]:
                obs[k] = uv[0] + rng.normal(0.0, noise_px, 2) if noise_px > 0 else uv[0]
        if len(obs) < 2:
            continue
        src = min(obs)
        mp = m.add_point(p, src, 0, obs[src])
        mp.observations = obs
        n += 1
    return m


def perturb_map(
    m: Map, rng: np.random.Generator, pose_m: float = 0.01, pose_deg: float = 0.5, point_m: float = 0.02
) -> None:
    """Perturb, in place, every non-fixed keyframe pose (a twist of ~pose_m / pose_deg RMS; keyframe 1 keeps its
    distance from keyframe 0: it is the scale gauge) and every point (~point_m RMS)."""
    c0 = m.keyframes[0].centre
    for k, kf in m.keyframes.items():
        if kf.fixed:
            continue
        xi = np.r_[rng.normal(0.0, pose_m / np.sqrt(3), 3), np.radians(rng.normal(0.0, pose_deg / np.sqrt(3), 3))]
        d0 = np.linalg.norm(kf.centre - c0)
        kf.T_world_cam = kf.T_world_cam @ exp_se3(xi)
        if k == 1:
            off = kf.centre - c0
            kf.T_world_cam[:3, 3] = c0 + off / np.linalg.norm(off) * d0
    for p in m.points.values():
        p.p_world = p.p_world + rng.normal(0.0, point_m / np.sqrt(3), 3)


def ba_problem(n_kf: int = 5, n_points: int = 1000, noise_px: float = 0.5, seed: int = 0) -> Map:
    """A bundle-adjustment start: `ba_truth_map` with `noise_px` measurement noise, then `perturb_map` (1 cm /
    0.5 deg / 2 cm), both from one generator seeded with `seed`."""
    rng = np.random.default_rng(seed)
    m = ba_truth_map(rng, n_kf, n_points, noise_px)
    perturb_map(m, rng)
    return m
