"""The tracker: one camera frame + the map -> camera pose, covariance and tracking quality (PTAM's Tracker).

Per frame (`Tracker.track`):

1. Pyramid (2x2 box levels) and FAST corners per level (OpenCV FAST-9, non-maximum suppressed, no Shi-Tomasi
   scoring: the tracker only needs corner positions). A view with fewer than `poor_scene_corners` level-0 corners
   at `fast_threshold` is texture-poor (the bare wall, the gymnasium): its corners are detected at
   `fast_threshold_poor`, and every point is searched at level `poor_search_level` or coarser (its template from
   its source keyframe's pyramid at that level) with every pixel in the radius as a candidate
   (`poor_dense_search`), not only the FAST corners — a low-contrast plaster has its texture at tens of pixels,
   which an 8x8 level-0 patch does not see and where FAST fires at noise and codec block edges (bare wall with a
   ground-truth map, H.264 frames: lost on every frame before, 100 % good and 2-3 mm RMS after). Without a corner
   as the evidence, templates too flat (`poor_min_template_texture`) or striped (`poor_min_template_isotropy`,
   the radiator's fins) are not searched; the ratio test against repeated texture stays.
2. Prior pose: `prior_T_world_cam` if given (the fusion state in this map, core.py `fusion_prior`), then, as the
   fallback when that prior does not track (a filter gone wrong), a decaying constant-velocity model from
   the last two tracked poses (the velocity twist is scaled by `velocity_decay_per_frame` per frame; no
   extrapolation across gaps above `max_prior_gap_s` or after a lost frame).
3. Projection of every good map point (vectorised; arrays cached per map version): in front, inside the image with a
   margin, viewing angle between the patch normal and the ray to the camera below `max_view_angle_deg`.
4. Coarse stage: up to `coarse_points` points whose search level is >= `coarse_min_level`, wide radius, then a
   Tukey pose update (`coarse_iterations`). Skipped (prior kept) with fewer than `coarse_min_found` matches. Not run
   at all while the motion model predicts less than `coarse_min_motion_per_frame` of motion (PTAM's
   CoarseMinVelocity: sqrt((|translation| / scene depth)^2 + |rotation|^2) per frame, the scene depth being the
   last frame's median inlier depth); it always runs without a motion history (first frame, after a lost frame, from
   a relocaliser prior) and with a fusion prior that disagrees with the motion model by more than that.
5. Fine stage: up to `fine_points` points re-projected with the coarse pose, small radius (`fine_radius_px` after a
   coarse update, `fine_radius_small_motion_px` when it was skipped for small motion, `fine_radius_no_coarse_px`
   when it failed), then the final Tukey update (`fine_iterations`, re-linearised at `pose_relinearise_at` as PTAM
   does) with per-point sigma 2^level px. Only sub-pixel-converged matches are used (PTAM).
   In a texture-poor view the fine stage's level-2 inliers are then searched again at their own finer level in a
   small radius around the fine pose's projection (`poor_refine_radius_px`; only well-textured templates,
   `poor_refine_min_texture`), the found ones replace their level-2 match and the pose is solved again
   (`refine_iterations`): the gymnasium's far (~20 m) pose against truth 15.0 -> 8.6 mm RMS (offline replay of
   a flight's frames and map).
   Both stages search through one `patch.PointCache` per map version: the warps' pose-independent plane hits are
   computed once per map change, and each point's template is reused across stages and frames while its warp stays
   within `patch.TEMPLATE_REFRESH_LIMIT` (PTAM keeps templates the same way).
6. Quality from the fine stage's found fraction (found / attempted): good above `good_found_fraction` with at least
   `min_inliers_good` pose inliers; lost below `lost_found_fraction` or under `min_inliers_tracking` inliers; poor
   between. Map points' n_found / n_attempted are updated (fine stage).
7. Keyframe wanted: tracking good, `keyframe_min_interval_s` since the newest keyframe, and the camera farther than
   `keyframe_distance_depth_fraction` x the median scene depth (of this frame's inliers) from every keyframe centre.
8. After `relocalise_after_lost_frames` lost frames the relocaliser (relocaliser.py) proposes a prior from the most
   similar keyframe; a good track from it sets `relocalised`.

Covariance in `TrackResult`: the pose solver's 6x6 is over the left twist xi = (rho, phi) of T_cam_world in the
*camera* frame. Perturbing T_cam_world by exp(xi) moves the camera centre by -R_world_cam rho and rotates the camera
by -R_world_cam phi in the world frame (the adjoint Ad(T_world_cam) = [[R, hat(c) R], [0, R]] maps the twist to the
world frame; re-expressing its translation part for the camera centre c cancels the hat(c) R block). So the world
covariance over (x, y, z [m] of the camera centre, rx, ry, rz [rad] world-frame rotation vector) is
G cov G^T with G = -blockdiag(R_world_cam, R_world_cam).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt

from services.vision.config import TrackerConfig
from services.vision.features import Corners, build_pyramid, detect_fast, scene_fast_threshold
from services.vision.map import Camera, Keyframe, Map, new_keyframe
from services.vision.patch import (
    MatchArrays,
    PointCache,
    find_points_arrays,
    make_point_cache,
    prepare_target,
)
from services.vision.pose import PoseResult, estimate_pose, level_sigma_px
from services.vision.relocaliser import Relocaliser, make_thumbnail
from services.vision.se3 import exp_se3, inverse, log_se3

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
Image = npt.NDArray[np.uint8]

Quality = Literal["good", "poor", "lost"]


@dataclass
class FoundPoints:
    """The fine stage's matches, for the viewer and the mapper's statistics."""

    ids: IntArray  # (K,) map point ids
    uv: FloatArray  # (K, 2) level-0 px
    level: IntArray  # (K,)
    inlier: BoolArray  # (K,) Tukey weight > 0 in the final pose


@dataclass
class TrackResult:
    T_world_cam: FloatArray  # 4x4
    covariance: FloatArray  # 6x6 over (x, y, z [m], rx, ry, rz [rad]) in the world frame (module docstring)
    quality: Quality
    inliers: int
    attempted: int  # fine-stage points searched
    found: FoundPoints
    keyframe_wanted: bool
    relocalised: bool
    t_sample_ns: int
    frame_number: int
    timings: dict[str, float] = field(default_factory=dict)  # [ms] per stage
    attempted_ids: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))  # fine-stage points searched
    pyramid: list[Image] = field(default_factory=list)  # this frame's pyramid (for make_keyframe)
    corners: list[Corners] = field(default_factory=list)  # this frame's FAST corners per level
    scene_depth_m: float = 0.0  # median depth of the pose inliers (0: lost / none)


@dataclass
class _MapArrays:
    version: int
    reset_counter: int
    ids: IntArray
    p_world: FloatArray
    normal_world: FloatArray
    source_level: IntArray
    source_uv: FloatArray
    source_kf: IntArray
    source_max_level: IntArray  # coarsest pyramid level of each point's source keyframe
    cache: PointCache  # plane hits and templates per row, reused across frames (patch.py)


def world_covariance(cov_cam_twist: FloatArray, T_world_cam: FloatArray) -> FloatArray:
    """Camera-frame left-twist covariance of T_cam_world -> world covariance of (centre, rotation vector)."""
    R = T_world_cam[:3, :3]
    G = np.zeros((6, 6))
    G[:3, :3] = -R
    G[3:, 3:] = -R
    if not np.all(np.isfinite(cov_cam_twist)):
        out = np.zeros((6, 6))
        np.fill_diagonal(out, np.inf)
        return out
    out2: FloatArray = G @ cov_cam_twist @ G.T
    return out2


def detect_corners(pyramid: list[Image], threshold: int, border_px: int) -> list[Corners]:
    """FAST-9 with non-maximum suppression per level, positions only (score 0)."""
    det = cv2.FastFeatureDetector_create(  # type: ignore[attr-defined]
        int(threshold), True, cv2.FAST_FEATURE_DETECTOR_TYPE_9_16
    )
    out = []
    for img in pyramid:
        kps = det.detect(img, None)
        uv = cv2.KeyPoint_convert(kps).astype(np.float64).reshape(-1, 2) if kps else np.zeros((0, 2))  # type: ignore[attr-defined]
        h, w = img.shape
        keep = (
            (uv[:, 0] >= border_px) & (uv[:, 0] < w - border_px) & (uv[:, 1] >= border_px) & (uv[:, 1] < h - border_px)
        )
        uv = uv[keep]
        out.append(Corners(uv=uv, score=np.zeros(len(uv))))
    return out


def make_keyframe(
    image_or_pyramid: Image | list[Image],
    T_world_cam: FloatArray,
    camera: Camera,
    *,
    keyframe_id: int = -1,
    frame_number: int = 0,
    t_sample_ns: int = 0,
    config: TrackerConfig | None = None,
) -> Keyframe:
    """A Keyframe for the mapper: pyramid, FAST corners per level (best Shi-Tomasi scores spread over a grid, at most
    `config.keyframe_max_corners[level]`) and the relocaliser's thumbnail. keyframe_id -1: the mapper assigns it."""
    cfg = config or TrackerConfig()
    pyr = (
        build_pyramid(image_or_pyramid, cfg.pyramid_levels)
        if isinstance(image_or_pyramid, np.ndarray)
        else list(image_or_pyramid)
    )
    thr = scene_fast_threshold(pyr[0], cfg.fast_threshold, cfg.fast_threshold_poor, cfg.poor_scene_corners)
    corners = [detect_fast(im, thr, max_corners=cfg.keyframe_max_corners[i]) for i, im in enumerate(pyr)]
    thumbnail = make_thumbnail(pyr, cfg.thumbnail_level, cfg.thumbnail_blur_sigma_px)
    return new_keyframe(keyframe_id, T_world_cam, camera, pyr, corners, frame_number=frame_number,
                        t_sample_ns=t_sample_ns, thumbnail=thumbnail)  # fmt: skip


def _evenly(idx: IntArray, n: int) -> IntArray:
    """At most n of the indices, evenly spaced (deterministic thinning)."""
    if len(idx) <= n:
        return idx
    pick = np.linspace(0, len(idx) - 1, n).round().astype(np.int64)
    out: IntArray = idx[pick]
    return out


class Tracker:
    """Tracks frames against `map` (the tracker's mirror of the mapper's map)."""

    def __init__(self, map: Map, camera: Camera, config: TrackerConfig | None = None):
        self.map = map
        self.camera = camera
        self.config = config or TrackerConfig()
        self.relocaliser = Relocaliser(self.config.thumbnail_level, self.config.thumbnail_blur_sigma_px)
        self._arrays: _MapArrays | None = None
        # Motion model: the last two tracked poses (T_cam_world) and their times.
        self._last: tuple[FloatArray, int] | None = None
        self._velocity: FloatArray | None = None  # twist per second, camera frame (left)
        self.lost_frames = 0
        self.last_result: TrackResult | None = None
        self._scene_depth: float | None = None  # [m] median inlier depth of the last tracked frame
        self._poor_view = False  # this frame is texture-poor (module docstring, step 1)

    # --- state ------------------------------------------------------------------------------------------------------
    def reset(self, T_world_cam: FloatArray | None = None, t_sample_ns: int = 0) -> None:
        """Forget the motion model (e.g. after a map reset); optionally seed the last pose."""
        self._velocity = None
        self._last = None if T_world_cam is None else (inverse(T_world_cam), t_sample_ns)
        self.lost_frames = 0

    def _map_arrays(self) -> _MapArrays:
        m = self.map
        a = self._arrays
        if a is not None and a.version == m.version and a.reset_counter == m.reset_counter:
            return a
        # Points whose patch can be read: good, and their source keyframe is here with the pyramid level.
        pts = [
            p
            for p in m.points.values()
            if not p.bad and p.source_kf in m.keyframes and len(m.keyframes[p.source_kf].pyramid) > p.source_level
        ]
        n = len(pts)
        p_world = np.array([p.p_world for p in pts], dtype=np.float64).reshape(n, 3)
        normal_world = np.array([p.normal_world for p in pts], dtype=np.float64).reshape(n, 3)
        source_uv = np.array([p.source_uv for p in pts], dtype=np.float64).reshape(n, 2)
        source_kf = np.array([p.source_kf for p in pts], dtype=np.int64)
        self._arrays = _MapArrays(
            version=m.version,
            reset_counter=m.reset_counter,
            ids=np.array([p.id for p in pts], dtype=np.int64),
            p_world=p_world,
            normal_world=normal_world,
            source_level=np.array([p.source_level for p in pts], dtype=np.int64),
            source_uv=source_uv,
            source_kf=source_kf,
            source_max_level=np.array([len(m.keyframes[p.source_kf].pyramid) - 1 for p in pts], dtype=np.int64),
            cache=make_point_cache(p_world, normal_world, source_uv, source_kf, m.keyframes),
        )
        return self._arrays

    def _motion_prior(self, t_sample_ns: int) -> FloatArray | None:
        """T_cam_world predicted by the decaying constant-velocity model (None without a previous pose)."""
        if self._last is None:
            return None
        T_last, t_last = self._last
        if self._velocity is None:
            return T_last.copy()
        dt = (t_sample_ns - t_last) * 1e-9
        if not (0.0 < dt <= self.config.max_prior_gap_s):
            return T_last.copy()
        pred: FloatArray = exp_se3(self._velocity * dt * self.config.velocity_decay_per_frame) @ T_last
        return pred

    def _small_motion(self, t_sample_ns: int) -> FloatArray | None:
        """The motion model's prediction if its predicted motion since the last frame is below
        `coarse_min_motion_per_frame` (PTAM: no coarse stage then), else None (no history: always coarse)."""
        cfg = self.config
        if cfg.coarse_min_motion_per_frame <= 0.0 or self._velocity is None or self._last is None:
            return None
        if self.lost_frames or not self._scene_depth:
            return None
        dt = (t_sample_ns - self._last[1]) * 1e-9
        if not (0.0 < dt <= cfg.max_prior_gap_s):
            return None
        xi = self._velocity * dt * cfg.velocity_decay_per_frame
        if _motion_magnitude(xi, self._scene_depth) >= cfg.coarse_min_motion_per_frame:
            return None
        return self._motion_prior(t_sample_ns)

    def _update_motion(self, T_cw: FloatArray, t_sample_ns: int, good: bool) -> None:
        if not good:
            self._velocity = None
            return
        if self._last is not None:
            T_prev, t_prev = self._last
            dt = (t_sample_ns - t_prev) * 1e-9
            if 0.0 < dt <= self.config.max_prior_gap_s:
                self._velocity = log_se3(T_cw @ inverse(T_prev)) / dt
            else:
                self._velocity = None
        self._last = (T_cw.copy(), t_sample_ns)

    def make_keyframe(
        self,
        keyframe_id: int,
        image: Image,
        T_world_cam: FloatArray,
        *,
        t_sample_ns: int = 0,
        frame_number: int = 0,
    ) -> Keyframe:
        """`make_keyframe` with this tracker's config; reuses the last tracked frame's pyramid if `image` is it."""
        last = self.last_result
        src: Image | list[Image] = image
        if last is not None and last.pyramid and last.pyramid[0] is image:
            src = last.pyramid
        return make_keyframe(
            src,
            T_world_cam,
            self.camera,
            keyframe_id=keyframe_id,
            frame_number=frame_number,
            t_sample_ns=t_sample_ns,
            config=self.config,
        )

    # --- one frame --------------------------------------------------------------------------------------------------
    def track(
        self,
        image: Image,
        t_sample_ns: int,
        frame_number: int = 0,
        prior_T_world_cam: FloatArray | None = None,
    ) -> TrackResult:
        """Track one grey frame (HxW uint8); see the module docstring for the stages."""
        cfg = self.config
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        pyr = build_pyramid(image, cfg.pyramid_levels)
        corners = detect_corners(pyr, cfg.fast_threshold, cfg.fast_border_px)
        self._poor_view = len(corners[0].uv) < cfg.poor_scene_corners
        if self._poor_view and cfg.fast_threshold_poor < cfg.fast_threshold:
            corners = detect_corners(pyr, cfg.fast_threshold_poor, cfg.fast_border_px)  # a texture-poor view
        t1 = time.perf_counter()
        timings["pyramid_fast"] = (t1 - t0) * 1e3

        # (T_cam_world prior, from relocaliser, coarse radius, run the coarse stage)
        candidates: list[tuple[FloatArray, bool, float, bool]] = []
        small = self._small_motion(t_sample_ns)
        if prior_T_world_cam is not None:
            T_p = inverse(np.asarray(prior_T_world_cam, dtype=np.float64))
            # A fusion prior skips the coarse stage only if it agrees with a small motion-model prediction.
            agree = small is not None and (
                _motion_magnitude(log_se3(T_p @ inverse(small)), self._scene_depth or 1.0)
                < cfg.coarse_min_motion_per_frame
            )
            candidates.append((T_p, False, cfg.coarse_radius_px, not agree))
        if self.lost_frames == 0 or self.lost_frames < cfg.relocalise_after_lost_frames:
            # The motion model: the prior without a fusion prior, the fallback when the fusion prior fails.
            mp = small if small is not None else self._motion_prior(t_sample_ns)
            if mp is not None and not (
                prior_T_world_cam is not None
                and _motion_magnitude(log_se3(candidates[0][0] @ inverse(mp)), self._scene_depth or 1.0)
                < cfg.coarse_min_motion_per_frame
            ):
                candidates.append((mp, False, cfg.coarse_radius_px, small is None))
        reloc_ms = 0.0
        if self.lost_frames >= cfg.relocalise_after_lost_frames and self.map.keyframes:
            tr = time.perf_counter()
            rel = self.relocaliser.find(self.map, pyr, self.camera)
            reloc_ms = (time.perf_counter() - tr) * 1e3
            if rel is not None:
                candidates.append((inverse(rel.T_world_cam_prior), True, cfg.relocalise_coarse_radius_px, True))
        if not candidates and self.map.keyframes:
            # Nothing to go on (first frame): start from the newest keyframe.
            kf = self.map.keyframes[max(self.map.keyframes)]
            candidates.append((kf.T_cam_world, False, cfg.relocalise_coarse_radius_px, True))
        timings["relocalise"] = reloc_ms

        prep = prepare_target(pyr, corners)
        result: TrackResult | None = None
        for T_prior, from_reloc, coarse_radius, coarse in candidates:
            attempt = self._track_from(prep, T_prior, coarse_radius, timings, t_sample_ns, frame_number, coarse)
            attempt.relocalised = from_reloc and attempt.quality == "good"
            if result is None or _rank(attempt) > _rank(result):
                result = attempt
            if attempt.quality == "good":
                break
        if result is None:
            T_prior = candidates[0][0] if candidates else (self._last[0] if self._last else np.eye(4))
            result = self._lost_result(T_prior, t_sample_ns, frame_number)
        # Map statistics for the frame's result only (not for every prior tried).
        get = self.map.points.get
        for p in map(get, result.attempted_ids.tolist()):
            if p is not None:
                p.n_attempted += 1
        for p in map(get, result.found.ids.tolist()):
            if p is not None:
                p.n_found += 1

        lost = result.quality == "lost"
        self.lost_frames = self.lost_frames + 1 if lost else 0
        self._scene_depth = result.scene_depth_m if not lost and result.scene_depth_m > 0 else None
        self._update_motion(inverse(result.T_world_cam), t_sample_ns, not lost)
        result.pyramid = pyr
        result.corners = corners
        timings["total"] = (time.perf_counter() - t0) * 1e3
        result.timings = timings
        self.last_result = result
        return result

    def _lost_result(self, T_cw: FloatArray, t_sample_ns: int, frame_number: int) -> TrackResult:
        cov = np.zeros((6, 6))
        np.fill_diagonal(cov, np.inf)
        return TrackResult(
            T_world_cam=inverse(T_cw),
            covariance=cov,
            quality="lost",
            inliers=0,
            attempted=0,
            found=FoundPoints(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0, bool)),
            keyframe_wanted=False,
            relocalised=False,
            t_sample_ns=t_sample_ns,
            frame_number=frame_number,
        )

    def _visible(self, arr: _MapArrays, T_cw: FloatArray) -> tuple[IntArray, FloatArray]:
        """Indices of the points worth searching at pose T_cw and their projections (level-0 px)."""
        cfg = self.config
        pc = arr.p_world @ T_cw[:3, :3].T + T_cw[:3, 3]
        front = pc[:, 2] > cfg.min_depth_m
        uv, valid = self.camera.project_valid(pc)
        ok = front & valid & self.camera.in_image(uv, cfg.visibility_margin_px)
        # Viewing angle: normal . (centre - p) / |centre - p| > cos(max angle).
        c = -T_cw[:3, :3].T @ T_cw[:3, 3]
        to_cam = c - arr.p_world
        dist = np.linalg.norm(to_cam, axis=1)
        cosang = np.einsum("ij,ij->i", arr.normal_world, to_cam) / np.maximum(dist, 1e-12)
        ok &= cosang > math.cos(math.radians(cfg.max_view_angle_deg))
        idx = np.flatnonzero(ok)
        return idx, uv[idx]

    def _low_texture_search(self) -> bool:
        """This frame is searched the texture-poor way (module docstring, step 1); `poor_search_level` at or past
        the pyramid's last level turns it off."""
        return self._poor_view and self.config.poor_search_level < self.config.pyramid_levels

    def _source_levels(self, arr: _MapArrays, coarse: bool = False) -> IntArray:
        """The level each point's template is taken from: its source level, or in a texture-poor view at least
        `poor_search_level` (`poor_coarse_level` in the coarse stage; as far as its source keyframe's pyramid
        goes)."""
        lv = max(self.config.poor_search_level, self.config.poor_coarse_level if coarse else 0)
        if not self._low_texture_search() or lv <= 0:
            return arr.source_level
        out: IntArray = np.maximum(arr.source_level, np.minimum(lv, arr.source_max_level))
        return out

    def _search(
        self,
        arr: _MapArrays,
        idx: IntArray,
        uv_pred: FloatArray,
        prep: object,
        T_cw: FloatArray,
        radius: float,
        allowed_levels: tuple[int, int] | None = None,
    ) -> MatchArrays:
        dense = self._low_texture_search() and self.config.poor_dense_search
        return find_points_arrays(
            arr.p_world[idx],
            arr.normal_world[idx],
            self._source_levels(arr, coarse=allowed_levels is not None)[idx],
            arr.source_uv[idx],
            arr.source_kf[idx],
            self.map.keyframes,
            prep.pyramid,  # type: ignore[attr-defined]
            prep.corners,  # type: ignore[attr-defined]
            T_cw,
            self.camera,
            radius,
            uv_pred,
            self.config.max_patch_score,
            allowed_levels=allowed_levels,
            prepared=prep,  # type: ignore[arg-type]
            point_cache=arr.cache,
            cache_rows=idx,
            subpix_iterations=self.config.subpix_iterations,
            min_template_texture=self.config.poor_min_template_texture if dense else 0.0,
            min_template_isotropy=self.config.poor_min_template_isotropy if dense else 0.0,
            dense_from_level=self.config.poor_search_level if dense else None,
            dense_border_px=self.config.fast_border_px,
        )

    def _pose(
        self, arr: _MapArrays, idx: IntArray, m: MatchArrays, sel: BoolArray, T_cw: FloatArray, iters: int
    ) -> PoseResult:
        return estimate_pose(
            T_cw,
            arr.p_world[idx[sel]],
            m.uv[sel],
            self.camera,
            level_sigma_px(m.level[sel]),
            iterations=iters,
            tol=self.config.pose_step_tol,
            relinearise_at=self.config.pose_relinearise_at or None,
        )

    def _refine_levels(
        self,
        arr: _MapArrays,
        fidx: IntArray,
        mf: MatchArrays,
        sel: BoolArray,
        pr: PoseResult,
        prep: object,
        timings: dict[str, float],
    ) -> bool:
        """Texture-poor view: the fine stage's inlier matches found at `poor_search_level` or coarser are searched
        again at their own (finer) source level around their projection in the fine pose, within
        `poor_refine_radius_px`, densely, with the template checks and a template texture of at least
        `poor_refine_min_texture`; where one is found there (sub-pixel converged, distinct, within the coarse
        match's own pixel), it replaces the coarse match in `mf` (its uv and level: a level-0 match weighs 16x a
        level-2 one in the pose). A far scene (the gymnasium, ~20 m) searched at level 2 only measures
        every point with 4 px of sigma, and its pose is that much noisier. True if any match was refined."""
        cfg = self.config
        if cfg.poor_refine_radius_px <= 0.0 or not self._low_texture_search() or cfg.poor_search_level <= 0:
            return False
        t0 = time.perf_counter()
        rows = np.flatnonzero(sel)[pr.inliers]  # positions in fidx / mf
        rows = rows[(mf.level[rows] >= cfg.poor_search_level) & (arr.source_level[fidx[rows]] < mf.level[rows])]
        if len(rows) == 0:
            return False
        g = fidx[rows]
        T_cw = pr.T_cam_world
        uv_pred, valid = self.camera.project_valid(arr.p_world[g] @ T_cw[:3, :3].T + T_cw[:3, 3])
        uv_pred = np.where(valid[:, None], uv_pred, np.nan)
        mr = find_points_arrays(
            arr.p_world[g],
            arr.normal_world[g],
            arr.source_level[g],
            arr.source_uv[g],
            arr.source_kf[g],
            self.map.keyframes,
            prep.pyramid,  # type: ignore[attr-defined]
            prep.corners,  # type: ignore[attr-defined]
            T_cw,
            self.camera,
            cfg.poor_refine_radius_px,
            uv_pred,
            self.config.max_patch_score,
            allowed_levels=(0, cfg.poor_search_level - 1),
            prepared=prep,  # type: ignore[arg-type]
            subpix_iterations=cfg.subpix_iterations,
            min_template_texture=max(cfg.poor_min_template_texture, cfg.poor_refine_min_texture),
            min_template_isotropy=cfg.poor_min_template_isotropy,
            dense_from_level=0,
            dense_border_px=cfg.fast_border_px,
        )
        ok = mr.found & mr.subpixel & (mr.level >= 0)
        # A refined match must stay within the coarse match's own precision (its level's pixel).
        shift = np.linalg.norm(mr.uv - mf.uv[rows], axis=1)
        ok &= shift <= np.ldexp(1.0, mf.level[rows])
        hit = rows[ok]
        mf.uv[hit] = mr.uv[ok]
        mf.level[hit] = mr.level[ok]
        timings["refine"] = timings.get("refine", 0.0) + (time.perf_counter() - t0) * 1e3
        return bool(len(hit))

    def _track_from(
        self,
        prep: object,
        T_prior: FloatArray,
        coarse_radius: float,
        timings: dict[str, float],
        t_sample_ns: int,
        frame_number: int,
        coarse: bool = True,
    ) -> TrackResult:
        cfg = self.config
        arr = self._map_arrays()
        if len(arr.ids) == 0:
            return self._lost_result(T_prior, t_sample_ns, frame_number)
        tp = time.perf_counter()
        idx, uv = self._visible(arr, T_prior)
        t_proj = time.perf_counter()
        timings["projection"] = timings.get("projection", 0.0) + (t_proj - tp) * 1e3

        # --- coarse stage
        T_cw = T_prior
        did_coarse = False
        n_levels = cfg.pyramid_levels
        timings.setdefault("coarse_search", 0.0)
        timings.setdefault("coarse_pose", 0.0)
        if coarse and cfg.coarse_points > 0 and len(idx):
            cand = np.flatnonzero(self._source_levels(arr, coarse=True)[idx] >= cfg.coarse_min_level - 1)
            # Twice as many searched as used, as most corner searches fail; a dense search finds most of them.
            dense = self._low_texture_search() and cfg.poor_dense_search
            cand = _evenly(cand, cfg.coarse_points if dense else 2 * cfg.coarse_points)
            mc = self._search(arr, idx[cand], uv[cand], prep, T_cw, coarse_radius, (cfg.coarse_min_level, n_levels))
            sel = mc.found & mc.subpixel
            if np.count_nonzero(sel) > cfg.coarse_points:
                keep = _evenly(np.flatnonzero(sel), cfg.coarse_points)
                sel = np.zeros_like(sel)
                sel[keep] = True
            t_cs = time.perf_counter()
            timings["coarse_search"] = timings.get("coarse_search", 0.0) + (t_cs - t_proj) * 1e3
            if np.count_nonzero(sel) >= cfg.coarse_min_found:
                pc = self._pose(arr, idx[cand], mc, sel, T_cw, cfg.coarse_iterations)
                if np.count_nonzero(pc.inliers) >= cfg.coarse_min_found:
                    T_cw = pc.T_cam_world
                    did_coarse = True
            timings["coarse_pose"] = timings.get("coarse_pose", 0.0) + (time.perf_counter() - t_cs) * 1e3
            if did_coarse:
                tp2 = time.perf_counter()
                idx, uv = self._visible(arr, T_cw)
                timings["projection"] += (time.perf_counter() - tp2) * 1e3

        # --- fine stage
        tf = time.perf_counter()
        fine = _evenly(np.arange(len(idx)), cfg.fine_points)
        if did_coarse:
            radius = cfg.fine_radius_px
        elif not coarse:  # skipped: the motion model predicts a small motion
            radius = cfg.fine_radius_small_motion_px
        else:
            radius = cfg.fine_radius_no_coarse_px
        if not did_coarse and coarse_radius > cfg.coarse_radius_px:
            radius = max(radius, coarse_radius / 2.0)
        fidx = idx[fine]
        mf = self._search(arr, fidx, uv[fine], prep, T_cw, radius)
        attempted_mask = mf.level >= 0
        sel = mf.found & mf.subpixel
        t_fs = time.perf_counter()
        timings["fine_search"] = timings.get("fine_search", 0.0) + (t_fs - tf) * 1e3
        n_att = int(np.count_nonzero(attempted_mask))
        n_found = int(np.count_nonzero(sel))
        pr: PoseResult | None = None
        if n_found >= cfg.min_inliers_tracking:
            pr = self._pose(arr, fidx, mf, sel, T_cw, cfg.fine_iterations)
            T_cw = pr.T_cam_world
        timings["fine_pose"] = timings.get("fine_pose", 0.0) + (time.perf_counter() - t_fs) * 1e3
        timings.setdefault("refine", 0.0)
        if pr is not None and self._refine_levels(arr, fidx, mf, sel, pr, prep, timings):
            pr = self._pose(arr, fidx, mf, sel, T_cw, cfg.refine_iterations)
            T_cw = pr.T_cam_world

        # --- quality, statistics, keyframe decision
        tb = time.perf_counter()
        n_in = int(np.count_nonzero(pr.inliers)) if pr is not None else 0
        frac = n_found / n_att if n_att else 0.0
        quality: Quality
        if pr is None or n_in < cfg.min_inliers_tracking or frac < cfg.lost_found_fraction:
            quality = "lost"
        elif frac >= cfg.good_found_fraction and n_in >= cfg.min_inliers_good:
            quality = "good"
        else:
            quality = "poor"
        ids_att = arr.ids[fidx[attempted_mask]]
        ids_found = arr.ids[fidx[sel]]
        inlier_flags = pr.inliers if pr is not None else np.zeros(n_found, bool)
        found = FoundPoints(ids_found, mf.uv[sel].copy(), mf.level[sel].copy(), inlier_flags.copy())
        T_wc = inverse(T_cw)
        cov = world_covariance(pr.covariance, T_wc) if pr is not None else self._lost_result(T_cw, 0, 0).covariance
        kf_wanted = False
        scene_depth = 0.0
        if quality != "lost" and pr is not None:
            pin = arr.p_world[fidx[sel]][pr.inliers]
            depth = (pin @ T_cw[2, :3] + T_cw[2, 3]) if len(pin) else np.zeros(0)
            scene_depth = float(np.median(depth)) if len(depth) else 0.0
        if quality == "good" and pr is not None and self.map.keyframes:
            newest_ns = max(kf.t_sample_ns for kf in self.map.keyframes.values())
            interval_ok = (t_sample_ns - newest_ns) * 1e-9 >= cfg.keyframe_min_interval_s
            centres = np.array([kf.centre for kf in self.map.keyframes.values()])
            dmin = float(np.min(np.linalg.norm(centres - T_wc[:3, 3], axis=1)))
            kf_wanted = interval_ok and dmin > cfg.keyframe_distance_depth_fraction * scene_depth
        timings["bookkeeping"] = timings.get("bookkeeping", 0.0) + (time.perf_counter() - tb) * 1e3
        return TrackResult(
            T_world_cam=T_wc,
            covariance=cov,
            quality=quality,
            inliers=n_in,
            attempted=n_att,
            found=found,
            keyframe_wanted=kf_wanted,
            relocalised=False,
            t_sample_ns=t_sample_ns,
            frame_number=frame_number,
            attempted_ids=ids_att,
            scene_depth_m=scene_depth,
        )


def _motion_magnitude(xi: FloatArray, scene_depth_m: float) -> float:
    """PTAM's scaled velocity magnitude of a twist (rho [m], phi [rad]): sqrt((|rho| / depth)^2 + |phi|^2)."""
    t = float(np.dot(xi[:3], xi[:3])) / (scene_depth_m * scene_depth_m)
    return math.sqrt(t + float(np.dot(xi[3:], xi[3:])))


def _rank(r: TrackResult) -> tuple[int, int]:
    return ({"lost": 0, "poor": 1, "good": 2}[r.quality], r.inliers)
