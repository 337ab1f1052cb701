"""Map initialisation from two keyframes with a known baseline (PTAM's stereo initialisation, as in the paper).

Procedure (the paper: the operator presses "init", the drone moves 10 cm to the right, "init" again):
1. `Initialiser.start(kf1_image, camera, R_world_cam1)`: keyframe 1's pyramid and FAST corners (features.py); up to
   `max_corners` level-0 corners, spread over the image by Shi-Tomasi score, start the correspondence trails.
2. `add_frame(image)` (optional, any number): the trails are tracked frame to frame (pyramidal Lucas-Kanade with a
   forward-backward check), as PTAM does with its intermediate frames; without it, `finish` tracks keyframe 1
   directly into keyframe 2.
3. `finish(kf2_image, camera2, baseline_m, motion_prior_cam1=None)`: track into keyframe 2, drop ambiguous tracks
   (`ambiguous_tracks`: repeated texture such as a radiator's fins, where LK and its forward-backward check lock one
   period off, and edges), unproject both ends to undistorted normalised coordinates (`camera.unproject`, any lens
   model; the second camera may differ, e.g. EuRoC cam1), then both models with RANSAC (identity K, the threshold
   scaled from pixels by the local focal length): the five-point essential matrix — or, given the navdata's relative
   rotation (`rotation_prior_cam2_cam1`), the essential matrix with that rotation known (known_rotation.py; keyframe
   2 keeps it as a soft prior through the bundle adjustment) — and a homography. As in ORB-SLAM,
   the homography is chosen when S_H / (S_H + S_E) > `homography_ratio` (a plane, the essential matrix's degenerate
   case; PTAM initialises from a homography always). The chosen model's decompositions are ranked by cheirality;
   a motion prior (the filter's direction of the move, keyframe-1 camera frame) rejects solutions farther than
   `max_prior_angle_deg` from it and decides a plane's twofold ambiguity (without a prior such an ambiguity fails);
   a planar choice whose solutions all contradict the prior falls back to the essential matrix. Then degeneracy
   checks (below, plus: the tracks must fix the translation direction, `max_direction_sigma_deg`), triangulation with
   cheirality, parallax and reprojection checks, and a bundle adjustment (bundle.py) with keyframe 1 fixed and the
   scale held by the baseline.

Degeneracy. A pure rotation (or a move too small for the scene depth) makes the essential matrix meaningless. Two
tests, both on the essential-matrix inliers: a rotation-only model (the best rotation between the rays, Kabsch)
leaves residual angles: if their median, in pixels, is below `min_rotation_residual_px`, or less than
`rotation_residual_ratio` times the essential matrix's own median (Sampson) residual, a rotation explains the
motion (measured on college-room: 0.09 px for a pure 3 deg rotation, 1.5 px for the 10 cm move, whose mean flow a
rotation absorbs, leaving only the depth variation); and the triangulation angle (parallax) of each correspondence
under the recovered relative pose must have a median of at least `min_median_parallax_deg` (10 cm at 3.5 m: 1.6 deg;
1 cm: 0.16 deg). Each failure (too few tracks, inliers, points, too little parallax, a poor final BA) returns
`InitResult(ok=False, reason=...)` and no map.

Frames and scale. The map frame is gravity-aligned: its rotation is the caller's `R_world_cam1` (camera-to-world,
from navdata roll/pitch, the camera mount and any yaw convention the caller wants), its origin keyframe 1's camera
centre; keyframe 1 is `fixed`. The relative translation's norm is set to `baseline_m` (the drone's known move), so
the map is metric: `Map.scale_metric = True`. `T_cam2_cam1` in the result maps keyframe-1 camera coordinates to
keyframe-2 camera coordinates (OpenCV's recoverPose convention x2 = R x1 + t).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from services.vision import known_rotation
from services.vision.bundle import BundleResult, global_bundle_adjust, unproject_with_scale
from services.vision.epipolar import parallax_deg, reprojection_px, triangulate
from services.vision.features import Corners, build_pyramid, detect_fast, half_sample, scene_fast_threshold
from services.vision.known_rotation import KnownRotationPose
from services.vision.map import Camera, Keyframe, Map, new_keyframe
from services.vision.mapper_config import BundleConfig, InitConfig
from services.vision.se3 import exp_so3, hat, inverse, make_pose

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]


def build_keyframe(
    kf_id: int,
    image: Image,
    T_world_cam: npt.ArrayLike,
    camera: Camera,
    *,
    n_levels: int = 4,
    fast_threshold: int = 12,
    corners_per_level: int | None = 1500,
    fixed: bool = False,
    frame_number: int = 0,
    t_sample_ns: int = 0,
) -> Keyframe:
    """A keyframe with its image pyramid and FAST corners on every level (level pixels)."""
    pyr = build_pyramid(image, n_levels)
    corners: list[Corners] = []
    for lv, im in enumerate(pyr):
        n = None if corners_per_level is None else max(10, corners_per_level >> lv)
        corners.append(detect_fast(im, fast_threshold, border_px=8, max_corners=n, grid_px=max(8, 32 >> lv)))
    return new_keyframe(
        kf_id, T_world_cam, camera, pyr, corners, frame_number=frame_number, t_sample_ns=t_sample_ns, fixed=fixed
    )


def near_corners(uv: FloatArray, corners: FloatArray, radius_px: float) -> npt.NDArray[np.bool_]:
    """Which of `uv` (N, 2) have one of `corners` (M, 2) within `radius_px` (a 1-px grid hash, no O(N·M))."""
    if len(uv) == 0 or len(corners) == 0:
        return np.zeros(len(uv), dtype=bool)
    r = int(np.ceil(radius_px))
    occupied: set[tuple[int, int]] = {(int(x), int(y)) for x, y in np.rint(corners).astype(np.int64)}
    cells = np.rint(uv).astype(np.int64)
    out = np.zeros(len(uv), dtype=bool)
    for i, (cx, cy) in enumerate(cells):
        for dx in range(-r, r + 1):
            for dy in range(-r, r + 1):
                if (int(cx) + dx, int(cy) + dy) in occupied:
                    out[i] = True
                    break
            if out[i]:
                break
    return out


def _rotation(R: npt.ArrayLike) -> FloatArray:
    M = np.asarray(R, dtype=np.float64).reshape(3, 3)
    if not np.all(np.isfinite(M)):
        raise ValueError("R_world_cam1 must be finite")
    u, _, vt = np.linalg.svd(M)
    Rn: FloatArray = u @ vt
    if np.linalg.det(Rn) < 0 or np.abs(Rn - M).max() > 1e-3:
        raise ValueError("R_world_cam1 must be a rotation matrix (orthonormal, det +1)")
    return Rn


def track_lk(prev: Image, nxt: Image, uv: FloatArray, config: InitConfig) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """Pyramidal LK from `prev` to `nxt` with a forward-backward check: (new positions, ok). `nxt` is first given
    `prev`'s global mean and contrast: LK minimises a plain SSD, and a gain/exposure difference (two cameras, or
    auto-exposure between frames) biases and breaks it (EuRoC cam0 -> cam1: 568 -> 1013 of 2000 corners pass)."""
    if len(uv) == 0:
        return uv.copy(), np.zeros(0, dtype=bool)
    nxt = _match_brightness(nxt, prev)
    p0 = uv.astype(np.float32).reshape(-1, 1, 2)
    win = (config.lk_window_px, config.lk_window_px)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, config.lk_iterations, 0.01)
    lv, eig = config.lk_levels - 1, config.lk_min_eig
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, nxt, p0, p0.copy(), winSize=win, maxLevel=lv, criteria=crit,
                                          minEigThreshold=eig)  # fmt: skip
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(nxt, prev, p1, p0.copy(), winSize=win, maxLevel=lv, criteria=crit,
                                           minEigThreshold=eig)  # fmt: skip
    fb = np.linalg.norm(p0b.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
    out = p1.reshape(-1, 2).astype(np.float64)
    h, w = nxt.shape
    inside = (out[:, 0] >= 0) & (out[:, 0] <= w - 1) & (out[:, 1] >= 0) & (out[:, 1] <= h - 1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb <= config.fb_max_px) & inside
    return out, ok


def ambiguous_tracks(
    img1: Image, img2: Image, uv1: FloatArray, uv2: FloatArray, config: InitConfig
) -> npt.NDArray[np.bool_]:
    """Which tracks are ambiguous: keyframe 1's patch at `uv1` matches keyframe 2 (zero-mean SSD, on pyramid level
    `ambiguity_level`) about as well somewhere farther than `ambiguity_exclusion_px` from `uv2` (within
    `ambiguity_radius_px`) as at `uv2` itself. That is repeated texture (a radiator's fins: LK and its
    forward-backward check both lock one period off, consistently) and the aperture problem (an edge: the match
    slides along it). Both are invisible to LK's own checks."""
    out = np.zeros(len(uv1), dtype=bool)
    if len(uv1) == 0 or config.ambiguity_radius_px <= 0:
        return out
    a, b = img1, _match_brightness(img2, img1)
    for _ in range(config.ambiguity_level):
        a, b = half_sample(a), half_sample(b)
    sc = float(1 << config.ambiguity_level)
    u1, u2 = (uv1 + 0.5) / sc - 0.5, (uv2 + 0.5) / sc - 0.5
    fa, fb = a.astype(np.float32), b.astype(np.float32)
    hw = config.ambiguity_half_px
    R = max(1, math.ceil(config.ambiguity_radius_px / sc))
    n = (2 * hw + 1) ** 2
    yy, xx = np.mgrid[-R : R + 1, -R : R + 1]
    d2 = (xx * xx + yy * yy).astype(np.float64)
    near = d2 <= (config.ambiguity_exclusion_px / sc) ** 2
    far = ~near & (d2 <= (config.ambiguity_radius_px / sc) ** 2)
    side = 2 * hw + 1
    ones = np.ones((side, side), np.float32)
    for i in range(len(uv1)):
        T = cv2.getRectSubPix(fa, (side, side), (float(u1[i, 0]), float(u1[i, 1])))
        T = T - T.mean()
        S = cv2.getRectSubPix(fb, (side + 2 * R, side + 2 * R), (float(u2[i, 0]), float(u2[i, 1])))
        sq = cv2.matchTemplate(S, T, cv2.TM_SQDIFF)  # sum (S - T)^2 = ZMSSD + (sum S)^2 / n (T has zero mean)
        s1 = cv2.matchTemplate(S, ones, cv2.TM_CCORR)
        z = sq - s1 * s1 / n
        best = float(z[near].min())
        out[i] = best > config.ambiguity_ratio * max(float(z[far].min()), 1e-6)
    return out


def _match_brightness(image: Image, reference: Image) -> Image:
    """`image` with `reference`'s global mean and standard deviation (affine photometric normalisation)."""
    mi, si = float(image.mean()), float(image.std())
    mr, sr = float(reference.mean()), float(reference.std())
    if si < 1e-6 or (abs(mi - mr) < 0.5 and abs(si - sr) < 0.5):
        return image
    out = np.clip((image.astype(np.float32) - mi) * (sr / si) + mr + 0.5, 0, 255)
    return np.asarray(out, dtype=np.uint8)


def _kabsch(a: FloatArray, b: FloatArray) -> FloatArray:
    """Rotation R minimising sum |b - R a|^2 for unit vectors (N, 3)."""
    H = a.T @ b
    u, _, vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    R: FloatArray = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return R


def _angles_deg(a: FloatArray, b: FloatArray) -> FloatArray:
    c = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    out: FloatArray = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    return out


_CHI2_1DOF_95 = 3.841  # chi-square 95 % quantiles (ORB-SLAM's thresholds: a point-line distance has 1 dof, ...
_CHI2_2DOF_95 = 5.991  # ... a point-point transfer 2)


def homography_score(H: FloatArray, xy1: FloatArray, xy2: FloatArray, sigma: float) -> float:
    """ORB-SLAM's score of a homography (x2 ~ H x1, normalised coordinates): the sum over both transfer directions of
    chi2_2dof - d^2 / sigma^2 for the correspondences whose squared transfer error is below the threshold."""
    try:
        Hi = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return 0.0
    total = 0.0
    for M, a, b in ((H, xy1, xy2), (Hi, xy2, xy1)):
        q = np.c_[a, np.ones(len(a))] @ M.T
        with np.errstate(divide="ignore", invalid="ignore"):
            e2 = np.sum((q[:, :2] / q[:, 2:3] - b) ** 2, axis=1) / sigma**2
        e2 = np.where(np.isfinite(e2), e2, np.inf)
        total += float(np.sum(np.where(e2 < _CHI2_2DOF_95, _CHI2_2DOF_95 - e2, 0.0)))
    return total


def essential_score(E: FloatArray, xy1: FloatArray, xy2: FloatArray, sigma: float) -> float:
    """ORB-SLAM's score of an essential matrix: per image, chi2_2dof - d^2 / sigma^2 for the correspondences whose
    squared distance d^2 to the epipolar line is below the 1-dof threshold (the same offset as the homography's, so
    the two scores compare)."""
    h1, h2 = np.c_[xy1, np.ones(len(xy1))], np.c_[xy2, np.ones(len(xy2))]
    total = 0.0
    for ln, x in ((h1 @ E.T, h2), (h2 @ E, h1)):  # epipolar lines in image 2, then in image 1
        with np.errstate(divide="ignore", invalid="ignore"):
            e2 = np.sum(ln * x, axis=1) ** 2 / (ln[:, 0] ** 2 + ln[:, 1] ** 2) / sigma**2
        e2 = np.where(np.isfinite(e2), e2, np.inf)
        total += float(np.sum(np.where(e2 < _CHI2_1DOF_95, _CHI2_2DOF_95 - e2, 0.0)))
    return total


@dataclass
class _Solution:
    """A relative pose hypothesis: x2 = R x1 + t with |t| = 1, and its cheirality count."""

    model: str  # "essential" | "homography"
    R: FloatArray
    t: FloatArray
    good: npt.NDArray[np.bool_]  # of the model's inliers: triangulated in front of both cameras, not too far
    prior_angle_deg: float = math.nan

    @property
    def n_good(self) -> int:
        return int(self.good.sum())

    @property
    def centre_dir(self) -> FloatArray:
        """Direction of keyframe 2's centre in keyframe 1's camera frame (-R^T t)."""
        c: FloatArray = -self.R.T @ self.t
        return c / max(float(np.linalg.norm(c)), 1e-12)


def _essential_poses(E: FloatArray) -> list[tuple[FloatArray, FloatArray]]:
    """The four (R, t) of an essential matrix (|t| = 1)."""
    R_a, R_b, t_e = cv2.decomposeEssentialMat(E)
    t = np.asarray(t_e, dtype=np.float64).ravel()
    return [(np.asarray(Rc, dtype=np.float64), tc) for Rc in (R_a, R_b) for tc in (t, -t)]


def _cheirality(
    R: FloatArray, t: FloatArray, xy1: FloatArray, xy2: FloatArray, max_depth: float
) -> npt.NDArray[np.bool_]:
    """Correspondences triangulated (unit baseline) in front of both cameras and within `max_depth` baselines."""
    p = triangulate(np.eye(4), xy1, inverse(make_pose(R, t)), xy2)
    with np.errstate(invalid="ignore"):
        z2 = (p @ R.T + t)[:, 2]
        ok: npt.NDArray[np.bool_] = (
            np.all(np.isfinite(p), axis=1) & (p[:, 2] > 0) & (z2 > 0) & (np.linalg.norm(p, axis=1) <= max_depth)
        )
    return ok


def _sampson(R: FloatArray, t: FloatArray, h1: FloatArray, h2: FloatArray) -> FloatArray:
    """Signed Sampson distances (normalised units) of homogeneous correspondences under E = [t]x R."""
    E = hat(t) @ R
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    den = np.sqrt(Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2)
    out: FloatArray = np.sum(h2 * Ex1, axis=1) / np.maximum(den, 1e-300)
    return out


def direction_sigma_deg(
    R: FloatArray, t: FloatArray, xy1: FloatArray, xy2: FloatArray, rotation_sigma_rad: float = math.inf
) -> float:
    """How well the correspondences fix the translation direction: the largest 1-sigma axis [deg] of its marginal
    covariance under the epipolar (Sampson) residuals (a first-order estimate, the residuals' own RMS as the noise),
    the rotation free or, with `rotation_sigma_rad` finite, held by a prior of that 1 sigma per axis. Far scenes
    leave it large without the prior: a small rotation absorbs most of a sideways move."""
    h1, h2 = np.c_[xy1, np.ones(len(xy1))], np.c_[xy2, np.ones(len(xy2))]
    tu = t / float(np.linalg.norm(t))
    a = np.array([1.0, 0.0, 0.0]) if abs(tu[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(tu, a)
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(tu, b1)

    def resid(d: FloatArray) -> FloatArray:
        tt = tu + d[3] * b1 + d[4] * b2
        return _sampson(exp_so3(d[:3]) @ R, tt / np.linalg.norm(tt), h1, h2)

    r0 = resid(np.zeros(5))
    J = np.empty((len(r0), 5))
    eps = 1e-6
    for k in range(5):
        d = np.zeros(5)
        d[k] = eps
        J[:, k] = (resid(d) - resid(-d)) / (2 * eps)
    sigma2 = float(np.mean(r0**2))
    info = J.T @ J / sigma2
    if math.isfinite(rotation_sigma_rad) and rotation_sigma_rad > 0:
        info[:3, :3] += np.eye(3) / rotation_sigma_rad**2
    try:
        cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return math.inf
    ev = np.linalg.eigvalsh(cov[3:, 3:])
    return math.degrees(math.sqrt(max(float(ev.max()), 0.0)))


def _angle_between_deg(a: FloatArray, b: FloatArray) -> float:
    c = float(a @ b) / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-300)
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def _fmt_dir(d: FloatArray) -> str:
    """A keyframe-1 camera-frame direction in words (x right, y down, z forward)."""
    return f"({d[0]:+.2f} right, {-d[1]:+.2f} up, {d[2]:+.2f} forward)"


@dataclass
class InitResult:
    """Outcome of `Initialiser.finish`. On failure ok is False, `reason` says why and `map` is None."""

    ok: bool
    reason: str = ""
    map: Map | None = None
    T_cam2_cam1: FloatArray | None = None  # metric relative pose (x2 = R x1 + t)
    model: str = ""  # the model the relative pose came from: "essential" | "homography" ("" before the choice)
    homography_ratio: float = math.nan  # S_H / (S_H + S_E) (ORB-SLAM's R_H; above InitConfig.homography_ratio: H)
    prior_angle_deg: float = math.nan  # angle between the chosen solution's and the prior's direction (nan: no prior)
    n_ambiguous: int = 0  # tracks dropped as ambiguous (repeated texture, edges)
    direction_sigma_deg: float = math.nan  # 1-sigma uncertainty of the translation direction the tracks give
    # The images contradicted the motion prior and overruled it (InitConfig.prior_overrule_sigma_deg): the prior's
    # length cannot be the scale then; the caller must fix it from another sensor (the altimeter) or refuse.
    prior_overruled: bool = False
    n_tracked: int = 0
    n_inliers: int = 0
    n_points: int = 0
    median_parallax_deg: float = math.nan
    rotation_only_residual_deg: float = math.nan  # median residual angle of the best pure rotation
    essential_residual_px: float = math.nan  # median Sampson distance of the essential-matrix inliers
    rotation_change_deg: float = math.nan  # the images' rotation vs the rotation prior's (nan: no rotation prior)
    ba: BundleResult | None = None
    time_ms: float = 0.0
    stages_ms: dict[str, float] = field(default_factory=dict)


@dataclass
class _Start:
    image: Image
    camera: Camera
    R_world_cam1: FloatArray
    uv1: FloatArray  # (N, 2) level-0 corners of keyframe 1
    cur: FloatArray  # (N, 2) their current positions along the trails
    alive: npt.NDArray[np.bool_]
    prev: Image
    frame_number: int
    t_sample_ns: int


class Initialiser:
    """Two-keyframe map initialisation (see the module docstring). One `start`, any `add_frame`s, one `finish`."""

    def __init__(self, config: InitConfig | None = None, bundle_config: BundleConfig | None = None):
        self.config = config or InitConfig()
        self.bundle_config = bundle_config or BundleConfig(
            huber_iterations=40, tukey_iterations=10, relative_error_tol=1e-6
        )
        self._start: _Start | None = None
        self._tri: tuple[FloatArray, FloatArray, FloatArray] | None = None  # (uv1, uv2, p_cam1) of the last geometry
        self._R_prior: FloatArray | None = None  # the last finish's rotation prior (R_cam2_cam1), for the BA

    @property
    def started(self) -> bool:
        return self._start is not None

    @property
    def n_alive(self) -> int:
        """Trails still tracked."""
        return 0 if self._start is None else int(self._start.alive.sum())

    def start(
        self,
        kf1_image: Image,
        camera: Camera,
        R_world_cam1: npt.ArrayLike,
        *,
        frame_number: int = 0,
        t_sample_ns: int = 0,
    ) -> int:
        """Take keyframe 1; returns the number of corners whose trails start."""
        cfg = self.config
        if kf1_image.shape != (camera.height, camera.width):
            raise ValueError(f"image {kf1_image.shape} does not match the camera's {camera.height}x{camera.width}")
        R = _rotation(R_world_cam1)
        c = detect_fast(kf1_image, cfg.track_fast_threshold, border_px=10, max_corners=cfg.max_corners, grid_px=24)
        img = np.ascontiguousarray(kf1_image)
        self._start = _Start(
            img, camera, R, c.uv.copy(), c.uv.copy(), np.ones(len(c.uv), dtype=bool), img, frame_number, t_sample_ns
        )
        return len(c.uv)

    def add_frame(self, image: Image) -> int:
        """Track the trails into an intermediate frame; returns how many are still alive."""
        s = self._require()
        idx = np.flatnonzero(s.alive)
        new, ok = track_lk(s.prev, image, s.cur[idx], self.config)
        s.cur[idx[ok]] = new[ok]
        s.alive[idx[~ok]] = False
        s.prev = np.ascontiguousarray(image)
        return int(s.alive.sum())

    def reset(self) -> None:
        self._start = None

    def _require(self) -> _Start:
        if self._start is None:
            raise RuntimeError("Initialiser.start() first")
        return self._start

    def finish(
        self,
        kf2_image: Image,
        camera2: Camera | None = None,
        baseline_m: float = 0.1,
        *,
        motion_prior_cam1: npt.ArrayLike | None = None,
        rotation_prior_cam2_cam1: npt.ArrayLike | None = None,
        frame_number: int = 0,
        t_sample_ns: int = 0,
    ) -> InitResult:
        """Take keyframe 2 after a move of `baseline_m` [m] and build the map (or fail with a reason).

        `motion_prior_cam1`: the direction of keyframe 2's centre in keyframe 1's camera frame as another sensor
        (the filter) saw it, trusted to ~30 deg. Solutions farther than `InitConfig.max_prior_angle_deg` from it are
        not used (the other model's agreeing solution is tried; if none agrees, the init fails saying so), and a
        smaller median parallax (`min_median_parallax_prior_deg`) is accepted.

        `rotation_prior_cam2_cam1`: keyframe 2's rotation relative to keyframe 1 (x2 = R x1 + t) as the navdata
        attitude saw it, trusted to `InitConfig.rotation_prior_sigma_deg`: the essential matrix is then estimated
        with that rotation known (known_rotation.py: a 2-point RANSAC for the translation and a joint refinement)
        instead of by the five-point algorithm, and the rotation prior counts in the direction's uncertainty."""
        t0 = time.perf_counter()
        s = self._require()
        cam2 = camera2 or s.camera
        if kf2_image.shape != (cam2.height, cam2.width):
            raise ValueError(f"image {kf2_image.shape} does not match the camera's {cam2.height}x{cam2.width}")
        if not (math.isfinite(baseline_m) and baseline_m > 0):
            raise ValueError(f"baseline_m = {baseline_m} m must be > 0")
        prior: FloatArray | None = None
        if motion_prior_cam1 is not None:
            prior = np.asarray(motion_prior_cam1, dtype=np.float64).reshape(3)
            nrm = float(np.linalg.norm(prior))
            if not (np.all(np.isfinite(prior)) and nrm > 1e-9):
                raise ValueError(f"motion_prior_cam1 = {prior} must be a finite non-zero direction")
            prior = prior / nrm
        R_prior: FloatArray | None = None
        if rotation_prior_cam2_cam1 is not None and self.config.rotation_prior_sigma_deg > 0:
            try:
                R_prior = _rotation(rotation_prior_cam2_cam1)
            except ValueError as e:
                raise ValueError(f"rotation_prior_cam2_cam1: {e}".replace("R_world_cam1 ", "")) from None
        self._R_prior = R_prior
        stages: dict[str, float] = {}
        idx = np.flatnonzero(s.alive)
        uv2_all, ok = track_lk(s.prev, kf2_image, s.cur[idx], self.config)
        idx, uv2 = idx[ok], uv2_all[ok]
        uv1 = s.uv1[idx]
        stages["track"] = (time.perf_counter() - t0) * 1e3
        t1 = time.perf_counter()
        amb = ambiguous_tracks(s.image, kf2_image, uv1, uv2, self.config)
        uv1, uv2 = uv1[~amb], uv2[~amb]
        stages["ambiguity"] = (time.perf_counter() - t1) * 1e3
        res = self._geometry(uv1, uv2, s.camera, cam2, baseline_m, prior, R_prior)
        res.n_ambiguous = int(amb.sum())
        res.stages_ms = stages
        if res.ok:
            t1 = time.perf_counter()
            assert res.T_cam2_cam1 is not None
            self._build_map(res, s, kf2_image, cam2, baseline_m, frame_number, t_sample_ns)
            stages["map+ba"] = (time.perf_counter() - t1) * 1e3
        res.time_ms = (time.perf_counter() - t0) * 1e3
        if res.ok:
            self._start = None
        return res

    # --- geometry ---------------------------------------------------------------------------------------------------

    def _geometry(
        self,
        uv1: FloatArray,
        uv2: FloatArray,
        cam1: Camera,
        cam2: Camera,
        baseline: float,
        prior: FloatArray | None = None,
        R_prior: FloatArray | None = None,
    ) -> InitResult:
        cfg = self.config
        res = InitResult(ok=False, n_tracked=len(uv1))
        if len(uv1) < cfg.min_tracked:
            res.reason = f"too few correspondences tracked into keyframe 2: {len(uv1)} < {cfg.min_tracked}"
            return res
        xy1, s1 = unproject_with_scale(cam1, uv1)
        xy2, s2 = unproject_with_scale(cam2, uv2)
        good = np.all(np.isfinite(xy1), axis=1) & np.all(np.isfinite(xy2), axis=1)
        uv1, uv2, xy1, xy2 = uv1[good], uv2[good], xy1[good], xy2[good]
        if len(uv1) < cfg.min_tracked:
            res.reason = f"too few correspondences inside the lens model: {len(uv1)} < {cfg.min_tracked}"
            return res
        f_eff = 1.0 / float(np.median(np.r_[s1[good], s2[good]]))  # [px per normalised unit]
        thr = cfg.ransac_threshold_px / f_eff
        sigma_rot = math.radians(cfg.rotation_prior_sigma_deg) if R_prior is not None else math.inf
        known: KnownRotationPose | None = None
        if R_prior is not None:
            known = known_rotation.estimate(xy1, xy2, R_prior, thr, sigma_rot)
            if known is None:
                res.reason = "the translation with the navdata's rotation could not be estimated (too few tracks)"
                return res
            res.rotation_change_deg = known.rotation_change_deg
            if known.rotation_change_deg > cfg.max_rotation_change_deg:
                res.reason = (
                    f"the images' rotation between the keyframes is {known.rotation_change_deg:.2f} deg from the "
                    f"navdata attitude's (max {cfg.max_rotation_change_deg:g} deg): the attitude or the tracks are "
                    "wrong"
                )
                return res
            E, mask = hat(known.t) @ known.R, known.inliers.astype(np.uint8)
        else:
            E, mask = cv2.findEssentialMat(  # type: ignore[assignment]
                xy1, xy2, np.eye(3), method=cv2.RANSAC, prob=cfg.ransac_confidence, threshold=thr, maxIters=2000
            )
        H, mask_h = cv2.findHomography(
            xy1, xy2, cv2.RANSAC, math.sqrt(_CHI2_2DOF_95) * thr, maxIters=2000, confidence=cfg.ransac_confidence
        )
        e_ok = E is not None and E.shape == (3, 3) and mask is not None
        h_ok = H is not None and H.shape == (3, 3) and mask_h is not None and np.all(np.isfinite(H))
        if not e_ok and not h_ok:
            res.reason = "essential matrix and homography estimation failed (degenerate correspondences)"
            return res
        inl_e = mask.ravel().astype(bool) if e_ok else np.zeros(len(xy1), dtype=bool)
        inl_h = mask_h.ravel().astype(bool) if h_ok else np.zeros(len(xy1), dtype=bool)
        s_e = essential_score(np.asarray(E, dtype=np.float64), xy1, xy2, thr) if e_ok else 0.0
        s_h = homography_score(H, xy1, xy2, thr) if h_ok else 0.0
        res.homography_ratio = s_h / (s_h + s_e) if s_h + s_e > 0 else math.nan
        res.n_inliers = int(max(inl_e.sum(), inl_h.sum()))
        if res.n_inliers < cfg.min_inliers:
            res.reason = (
                f"too few inliers: essential matrix {int(inl_e.sum())}, homography {int(inl_h.sum())} "
                f"< {cfg.min_inliers}"
            )
            return res
        rays1 = np.c_[xy1, np.ones(len(xy1))]
        rays2 = np.c_[xy2, np.ones(len(xy2))]
        rays1 /= np.linalg.norm(rays1, axis=1, keepdims=True)
        rays2 /= np.linalg.norm(rays2, axis=1, keepdims=True)
        inl = inl_e if inl_e.sum() >= cfg.min_inliers else inl_h
        R_rot = _kabsch(rays1[inl], rays2[inl])
        res.rotation_only_residual_deg = float(np.median(_angles_deg((R_rot @ rays1[inl].T).T, rays2[inl])))
        rot_px = math.radians(res.rotation_only_residual_deg) * f_eff
        if e_ok and inl_e.sum() >= cfg.min_inliers:
            h1 = np.c_[xy1[inl_e], np.ones(int(inl_e.sum()))]
            h2 = np.c_[xy2[inl_e], np.ones(int(inl_e.sum()))]
            Ex1 = h1 @ E.T
            Etx2 = h2 @ E
            num = np.sum(h2 * Ex1, axis=1) ** 2
            den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
            res.essential_residual_px = float(np.median(np.sqrt(num / np.maximum(den, 1e-300)))) * f_eff  # Sampson
        ref_px = res.essential_residual_px if math.isfinite(res.essential_residual_px) else 0.0
        if rot_px < cfg.min_rotation_residual_px or rot_px < cfg.rotation_residual_ratio * ref_px:
            res.reason = (
                f"pure rotation: a rotation alone explains the motion to {rot_px:.2f} px (median), hardly worse than "
                f"the essential matrix ({res.essential_residual_px:.2f} px); the camera must translate (move "
                "sideways, and the farther the scene, the farther) between the keyframes"
            )
            return res
        # The candidate relative poses of both models, each with its cheirality count on that model's inliers.
        max_depth = float(cfg.max_depth_baselines)
        sols: dict[str, list[_Solution]] = {"essential": [], "homography": []}
        if known is not None and inl_e.sum() >= cfg.min_inliers:
            for tc in (known.t, -known.t):  # the rotation is known: no twisted pair
                ok_c = _cheirality(known.R, tc, xy1[inl_e], xy2[inl_e], max_depth)
                sols["essential"].append(_Solution("essential", known.R, tc, ok_c))
        elif e_ok and inl_e.sum() >= cfg.min_inliers:
            for Rc, tc in _essential_poses(np.asarray(E, dtype=np.float64)):
                ok_c = _cheirality(Rc, tc, xy1[inl_e], xy2[inl_e], max_depth)
                sols["essential"].append(_Solution("essential", Rc, tc, ok_c))
        if h_ok and inl_h.sum() >= cfg.min_inliers:
            n_h, Rs, ts, _ = cv2.decomposeHomographyMat(H, np.eye(3))
            for k in range(int(n_h)):
                tc = np.asarray(ts[k], dtype=np.float64).ravel()
                if float(np.linalg.norm(tc)) < 1e-9:
                    continue
                tc = tc / float(np.linalg.norm(tc))
                Rc = np.asarray(Rs[k], dtype=np.float64)
                ok_c = _cheirality(Rc, tc, xy1[inl_h], xy2[inl_h], max_depth)
                sols["homography"].append(_Solution("homography", Rc, tc, ok_c))
        if prior is not None:
            for lst in sols.values():
                for sol in lst:
                    sol.prior_angle_deg = _angle_between_deg(sol.centre_dir, prior)
        # A planar (or far) scene prefers the homography, but the essential matrix stays valid there, only worse
        # conditioned: it is the fallback. A scene the homography does not explain gets no homography solution.
        preferred = "homography" if res.homography_ratio > cfg.homography_ratio else "essential"
        order = ["homography", "essential"] if preferred == "homography" else ["essential"]
        chosen, why_not, overruled = self._choose(sols, order, prior, rays1, rays2, inl_e, inl_h)
        if chosen is None:
            res.model = preferred
            res.reason = why_not
            return res
        res.model = chosen.model
        res.prior_angle_deg = chosen.prior_angle_deg
        res.prior_overruled = overruled
        inl = (inl_h if chosen.model == "homography" else inl_e).copy()
        inl[np.flatnonzero(inl)[~chosen.good]] = False
        res.n_inliers = int(inl.sum())
        if res.n_inliers < cfg.min_inliers:
            res.reason = f"too few inliers in front of both cameras: {res.n_inliers} < {cfg.min_inliers}"
            return res
        R = chosen.R
        t = chosen.t * baseline
        T21 = make_pose(R, t)
        par_all = _angles_deg((R @ rays1[inl].T).T, rays2[inl])
        res.median_parallax_deg = float(np.median(par_all))
        res.direction_sigma_deg = direction_sigma_deg(
            R, chosen.t, xy1[inl], xy2[inl], sigma_rot if chosen.model == "essential" else math.inf
        )
        if overruled and not res.direction_sigma_deg <= cfg.prior_overrule_sigma_deg:
            res.reason = (
                f"{why_not}; the images' own solution fixes its direction only to +-{res.direction_sigma_deg:.2f} deg "
                f"(1 sigma) > {cfg.prior_overrule_sigma_deg:g} deg needed to overrule the prior"
            )
            return res
        if overruled and res.n_inliers < cfg.prior_overrule_inlier_ratio * res.n_tracked:
            res.reason = (
                f"{why_not}; the images' own solution explains only {res.n_inliers} of {res.n_tracked} tracks "
                f"(< {cfg.prior_overrule_inlier_ratio:g} needed to overrule the prior)"
            )
            return res
        if not res.direction_sigma_deg <= cfg.max_direction_sigma_deg:
            res.reason = (
                f"the images do not fix the direction of the move: +-{res.direction_sigma_deg:.1f} deg (1 sigma) > "
                f"{cfg.max_direction_sigma_deg:g} deg from {res.n_inliers} inliers, median parallax "
                f"{res.median_parallax_deg:.2f} deg (the scene is too far for this baseline, or its texture too "
                "sparse); move farther between the keyframes"
            )
            return res
        guarded = prior is not None and not overruled
        min_par = cfg.min_median_parallax_prior_deg if guarded else cfg.min_median_parallax_deg
        if res.median_parallax_deg < min_par:
            res.reason = (
                f"too little parallax: median {res.median_parallax_deg:.2f} deg < {min_par} deg (baseline too small "
                f"for the scene depth: move farther, about {baseline * min_par / res.median_parallax_deg:.2f} m, "
                "between the keyframes)"
            )
            return res
        # Triangulate in keyframe-1 coordinates.
        T_c1 = np.eye(4)
        T_c2 = inverse(T21)  # camera 2 in camera-1 coordinates
        sel = np.flatnonzero(inl)
        p = triangulate(T_c1, xy1[sel], T_c2, xy2[sel])
        with np.errstate(invalid="ignore"):
            z1 = p[:, 2]
            z2 = (p @ R.T + t)[:, 2]
            par = parallax_deg(p, T_c1[:3, 3], T_c2[:3, 3])
            e1 = reprojection_px(T_c1, cam1, p, uv1[sel])
            e2 = reprojection_px(T_c2, cam2, p, uv2[sel])
            keep = (
                np.all(np.isfinite(p), axis=1)
                & (z1 > 0)
                & (z2 > 0)
                & (par >= cfg.min_point_parallax_deg)
                & (e1 <= cfg.max_reprojection_px)
                & (e2 <= cfg.max_reprojection_px)
                & (np.linalg.norm(p, axis=1) <= cfg.max_depth_baselines * baseline)
            )
        res.n_points = int(keep.sum())
        if res.n_points < cfg.min_points:
            res.reason = f"too few triangulated points: {res.n_points} < {cfg.min_points}"
            return res
        res.ok = True
        res.T_cam2_cam1 = T21
        self._tri = (uv1[sel][keep], uv2[sel][keep], p[keep])
        return res

    def _choose(
        self,
        sols: dict[str, list[_Solution]],
        order: list[str],
        prior: FloatArray | None,
        rays1: FloatArray,
        rays2: FloatArray,
        inl_e: npt.NDArray[np.bool_],
        inl_h: npt.NDArray[np.bool_],
    ) -> tuple[_Solution | None, str, bool]:
        """The relative pose to build on (or None), why not, and whether it overrules the prior. Per model (the
        preferred one first), the solutions putting nearly as many points in front of both cameras as the best one
        are plausible; with a prior, the plausible one that agrees with it (within `max_prior_angle_deg`) wins, else
        the other model is tried; without one, the best wins unless a plane's homography leaves two distinct motions
        (then nothing decides between them). When no model agrees with the prior and the essential matrix has a
        single plausible solution (cheirality decides it: no rival more than 10 deg away), that solution is returned
        as overruling the prior (`prior_overrule_sigma_deg` > 0; the caller still checks that the images fix its
        direction to that precision): a wind the navdata-only filter does not see moves the drone farther than the
        manoeuvre, so the filter's direction is wrong while the images' is right."""
        cfg = self.config
        notes: list[str] = []
        for model in order:
            lst = sols[model]
            if not lst:
                continue
            best_n = max(sol.n_good for sol in lst)
            if best_n < cfg.min_inliers:
                notes.append(f"{model}: at most {best_n} points in front of both cameras")
                continue
            plausible = sorted(
                (sol for sol in lst if sol.n_good >= cfg.solution_ambiguity_ratio * best_n),
                key=lambda sol: -sol.n_good,
            )
            if prior is not None:
                agree = [sol for sol in plausible if sol.prior_angle_deg <= cfg.max_prior_angle_deg]
                if agree:
                    return agree[0], "", False
                near = min(plausible, key=lambda sol: sol.prior_angle_deg)
                m = (inl_h if model == "homography" else inl_e).copy()
                m[np.flatnonzero(m)[~near.good]] = False
                par = float(np.median(_angles_deg((near.R @ rays1[m].T).T, rays2[m])))
                notes.append(
                    f"the {model} moves keyframe 2 towards {_fmt_dir(near.centre_dir)}, {near.prior_angle_deg:.0f} "
                    f"deg from the motion prior {_fmt_dir(prior)} (max {cfg.max_prior_angle_deg:g} deg; median "
                    f"parallax {par:.2f} deg)"
                )
                continue
            best = plausible[0]
            rivals = [sol for sol in plausible[1:] if _angle_between_deg(sol.centre_dir, best.centre_dir) > 10.0]
            if model == "homography" and rivals:
                notes.append(
                    f"planar scene: the homography's motions towards {_fmt_dir(best.centre_dir)} and "
                    f"{_fmt_dir(rivals[0].centre_dir)} explain the images equally well ({best.n_good} and "
                    f"{rivals[0].n_good} points in front); a motion prior would decide"
                )
                return None, notes[-1], False
            return best, "", False
        if prior is not None:
            why = (
                "no solution agrees with the motion prior: "
                + "; ".join(notes)
                + ". Either the prior is wrong, or the parallax is too small to show the direction (a far scene): "
                "move farther between the keyframes"
            )
            lst = sols["essential"]
            if cfg.prior_overrule_sigma_deg > 0 and lst:
                best_n = max(sol.n_good for sol in lst)
                plausible = sorted(
                    (sol for sol in lst if sol.n_good >= cfg.solution_ambiguity_ratio * best_n),
                    key=lambda sol: -sol.n_good,
                )
                rivals = [s for s in plausible[1:] if _angle_between_deg(s.centre_dir, plausible[0].centre_dir) > 10.0]
                if best_n >= cfg.min_inliers and not rivals:
                    return plausible[0], why, True
            return None, why, False
        return None, "no usable relative pose: " + ("; ".join(notes) or "no solution"), False

    def _build_map(
        self,
        res: InitResult,
        s: _Start,
        kf2_image: Image,
        cam2: Camera,
        baseline: float,
        frame_number: int,
        t_sample_ns: int,
    ) -> None:
        cfg = self.config
        assert res.T_cam2_cam1 is not None and self._tri is not None
        uv1, uv2, p_c1 = self._tri
        T_w_c1 = make_pose(s.R_world_cam1, np.zeros(3))
        T_w_c2 = T_w_c1 @ inverse(res.T_cam2_cam1)
        m = Map()
        k1 = build_keyframe(
            m.new_keyframe_id(),
            s.image,
            T_w_c1,
            s.camera,
            n_levels=cfg.n_levels,
            fast_threshold=cfg.fast_threshold,
            corners_per_level=cfg.keyframe_corners_per_level,
            fixed=True,
            frame_number=s.frame_number,
            t_sample_ns=s.t_sample_ns,
        )
        m.add_keyframe(k1)
        k2 = build_keyframe(
            m.new_keyframe_id(),
            kf2_image,
            T_w_c2,
            cam2,
            n_levels=cfg.n_levels,
            fast_threshold=cfg.fast_threshold,
            corners_per_level=cfg.keyframe_corners_per_level,
            frame_number=frame_number,
            t_sample_ns=t_sample_ns,
        )
        if self._R_prior is not None:
            k2.rotation_prior = (s.R_world_cam1 @ self._R_prior.T, math.radians(cfg.rotation_prior_sigma_deg))
        m.add_keyframe(k2)
        p_w = p_c1 @ s.R_world_cam1.T
        for a, b, p in zip(uv1, uv2, p_w, strict=True):
            mp = m.add_point(p, k1.id, 0, a)
            mp.observations[k1.id] = a.copy()
            mp.observations[k2.id] = b.copy()
        m.scale_metric = True
        ba = global_bundle_adjust(m, config=self.bundle_config)
        res.ba = ba
        if cfg.strong_corner_radius_px > 0:
            # Every trail point shaped the geometry above; only those the tracker can find again stay in the map.
            pts = list(m.points.values())
            thr = scene_fast_threshold(k1.pyramid[0], cfg.fast_threshold, cfg.fast_threshold_poor,
                                       cfg.poor_scene_corners)  # fmt: skip
            findable = detect_fast(k1.pyramid[0], thr, border_px=8).uv
            strong = near_corners(np.array([p.source_uv for p in pts]).reshape(-1, 2), findable,
                                  cfg.strong_corner_radius_px)  # fmt: skip
            if int(strong.sum()) >= cfg.min_points:
                for p, ok in zip(pts, strong, strict=True):
                    if not ok:
                        m.remove_point(p.id)
        n = len(m.points)
        res.n_points = n
        if n < cfg.min_points:
            res.ok, res.reason = False, f"too few points after bundle adjustment and culling: {n} < {cfg.min_points}"
            return
        if not ba.final_inlier_rms_px <= cfg.max_final_rms_px:
            res.ok = False
            res.reason = f"bundle adjustment ended at {ba.final_inlier_rms_px:.2f} px RMS > {cfg.max_final_rms_px} px"
            return
        # The relative pose after BA (scale held at the baseline by the gauge).
        res.T_cam2_cam1 = inverse(k2.T_world_cam) @ k1.T_world_cam
        d = float(np.linalg.norm(k2.centre - k1.centre))
        if abs(d - baseline) > 1e-3 * baseline:
            res.ok, res.reason = False, f"scale gauge broke: keyframe distance {d:.4f} m != baseline {baseline} m"
            return
        res.map = m
