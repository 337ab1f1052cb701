"""Tunables of the mapping side of the vision service: map initialisation, bundle adjustment and the mapper.

Three frozen dataclasses, one per module (`InitConfig` for init.py, `BundleConfig` for bundle.py, `MapperConfig` for
mapper.py and epipolar.py). Every field states its unit in a comment and is range-checked in `__post_init__`, so a
bad value fails where it is set, not deep inside an optimisation. Pixel quantities are level-0 pixels unless the name
says `_level` (pixels of the pyramid level the measurement lives on). Defaults follow PTAM (Klein & Murray 2007) where
PTAM has a number, otherwise they were tuned on the synthetic college-room scene and the EuRoC V1_01 head.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def _in(name: str, value: float, lo: float, hi: float, unit: str = "") -> None:
    u = f" {unit}" if unit else ""
    _check(math.isfinite(value) and lo <= value <= hi, f"{name} = {value}{u} must be in [{lo}, {hi}]{u}")


@dataclass(frozen=True)
class BundleConfig:
    """Bundle adjustment (bundle.py)."""

    sigma_px: float = 1.0  # [level px] std of a corner measurement on its pyramid level (x 2^level at level 0)
    huber_k: float = 1.345  # [sigmas] Huber threshold of the first (convex) phase
    tukey_k: float = 4.685  # [sigmas] Tukey cut-off of the second phase (weight 0 beyond)
    huber_iterations: int = 8  # max LM iterations with Huber
    tukey_iterations: int = 6  # max LM iterations with Tukey (0: Huber only)
    relative_error_tol: float = 1e-3  # [-] a phase stops when the cost drops by less than this fraction
    lambda_initial: float = 1e-4  # [-] LM initial damping
    scale_sigma_rel: float = 1e-3  # [-] soft range prior of the scale gauge, x the distance (made exact afterwards)
    local_neighbours: int = 4  # adjustable keyframes besides the new one in local BA (PTAM: 4)
    cull_sigmas: float = 3.0  # [sigmas] observations reprojecting worse than this after BA are dropped
    min_observations: int = 2  # points left with fewer observations are marked bad

    def __post_init__(self) -> None:
        _in("sigma_px", self.sigma_px, 0.05, 10.0, "px")
        _in("huber_k", self.huber_k, 0.1, 20.0, "sigmas")
        _in("tukey_k", self.tukey_k, 0.5, 50.0, "sigmas")
        _in("huber_iterations", self.huber_iterations, 1, 200)
        _in("tukey_iterations", self.tukey_iterations, 0, 200)
        _in("relative_error_tol", self.relative_error_tol, 0.0, 0.5)
        _in("lambda_initial", self.lambda_initial, 1e-12, 1e6)
        _in("scale_sigma_rel", self.scale_sigma_rel, 1e-9, 0.1)
        _in("local_neighbours", self.local_neighbours, 0, 50)
        _in("cull_sigmas", self.cull_sigmas, 1.0, 100.0, "sigmas")
        _in("min_observations", self.min_observations, 2, 100)


@dataclass(frozen=True)
class InitConfig:
    """Two-keyframe map initialisation (init.py)."""

    n_levels: int = 4  # pyramid levels of the keyframes (PTAM: 4)
    fast_threshold: int = 12  # [grey levels] FAST threshold of the keyframes' corners (for the mapper/tracker)
    # Correspondences: many, because two views of a shallow scene (a room's front wall) leave a near-ambiguity
    # between a small camera pan and the depth (scale) that only many well-spread points resolve. Measured on
    # college-room, 10 cm: ~350 corners (FAST 12) gave scale errors of 3-29 %, ~1500 (FAST 6) 0.3-1.3 %.
    track_fast_threshold: int = 6  # [grey levels] FAST threshold of keyframe 1's corners that start the trails
    # [px] map points are kept only where keyframe 1 has a `fast_threshold` corner this close: the tracker searches
    # FAST corners at that threshold, so a point made at a weak trail corner would never be found again (measured:
    # ~70 of 350 searched points found, quality "poor" although the pose was right to 2 mm); 0 keeps every point.
    strong_corner_radius_px: float = 1.5
    # [grey levels], [corners]: the tracker's rule for texture-poor views (TrackerConfig.fast_threshold_poor):
    # below `poor_scene_corners` corners at `fast_threshold`, the findable corners are those at this threshold.
    fast_threshold_poor: int = 6
    poor_scene_corners: int = 250
    max_corners: int = 2000  # corners of keyframe 1 tracked into keyframe 2 (grid-spread best Shi-Tomasi)
    keyframe_corners_per_level: int = 1500  # FAST corners kept per pyramid level of a keyframe (for the mapper)
    lk_window_px: int = 21  # [px] Lucas-Kanade window side
    lk_levels: int = 4  # LK pyramid levels (0-based max level + 1)
    lk_iterations: int = 30  # LK iterations per level
    fb_max_px: float = 0.7  # [px] forward-backward check: max distance of the back-tracked point from its start
    # [-] LK's minEigThreshold (min eigenvalue of the window's gradient matrix / window area, OpenCV's default 1e-4):
    # it drops flat windows, but not repeated texture: measured on bare-wall, the radiator's tracks that locked one
    # fin period (30 px) off had eigenvalues 0.004-0.017, above most good plaster tracks (~0.0015).
    lk_min_eig: float = 1e-4
    # Ambiguous tracks (repeated texture, an edge's aperture problem): keyframe 1's patch is compared (zero-mean SSD)
    # with keyframe 2 around the tracked position on pyramid level `ambiguity_level`; a track whose best match
    # within `ambiguity_exclusion_px` is not clearly better than the best one farther out (up to
    # `ambiguity_radius_px`) — ratio above `ambiguity_ratio` — is dropped. Measured on bare-wall (10 cm right, 15 cm
    # up): all 93 tracks one radiator fin off are dropped at 0.5, 89 at 0.7; college-room keeps 89 % / 95 %.
    ambiguity_level: int = 1  # pyramid level of the test (0: full resolution, slower)
    ambiguity_half_px: int = 5  # [level px] half side of the compared patch (11 x 11 on level 1 = 22 px)
    ambiguity_radius_px: float = 40.0  # [px] search radius around the tracked position (0: no ambiguity test)
    ambiguity_exclusion_px: float = 8.0  # [px] matches this close to the tracked position are "the same"
    ambiguity_ratio: float = 0.7  # [-] drop tracks with best ZMSSD > ratio x the best ZMSSD outside the exclusion
    ransac_threshold_px: float = 1.0  # [px] five-point RANSAC inlier threshold (converted with the mean focal length)
    ransac_confidence: float = 0.999  # [-]
    # Model selection (ORB-SLAM's): both a homography and an essential matrix are fitted, each scored with the
    # truncated chi-square score of its symmetric transfer / epipolar errors (sigma = ransac_threshold_px); the
    # homography is chosen when S_H / (S_H + S_E) exceeds this (a planar scene, e.g. a bare wall, is the essential
    # matrix's degenerate case).
    homography_ratio: float = 0.45
    # [-] a solution (of the chosen model's decompositions) counts as ambiguous with the best when it puts at least
    # this fraction of the best's points in front of both cameras (a plane's two homography solutions: both ~all)
    solution_ambiguity_ratio: float = 0.75
    # [deg] with a motion prior, solutions moving keyframe 2 farther than this from the prior direction are rejected.
    # The prior is the filter's navdata-only displacement: its climb is the altimeter's, its sideways part drifts with
    # the navdata velocity bias (a true 25 cm read as 17 cm), so on the bus it is 30-45 deg off now and then (35 deg
    # refused 2 runs in 3 of the vision integration test, 50 deg 1 in 3: the drone had drifted backwards); the wrong
    # solutions it must catch (a far scene's forward-for-sideways, a plane's mirror solution) sit 80-122 deg away.
    max_prior_angle_deg: float = 70.0
    # [deg] the direction of the move must be fixed by the images, not only by the prior: the largest 1-sigma axis
    # of its first-order covariance under the epipolar residuals (init.direction_sigma_deg) may be at most this.
    # Measured (10 cm right + 15 cm up, 5 seeds each): college-room 0.1-0.6 deg, bare-wall 0.2-0.3, house-frontage
    # at 2x the move 0.2-1.0; gymnasium 1.6-2.9 (the prior-guarded results 4.7-12.5 deg off), at 2x 0.9-6.5
    # (0.7-17.8 deg off: the 17.8 at 2.2). It underestimates the real error 2-4x (systematic track errors).
    max_direction_sigma_deg: float = 1.5
    max_reprojection_px: float = 2.0  # [px] triangulated points must reproject this well in both keyframes
    min_point_parallax_deg: float = 0.3  # [deg] points with less parallax (ill-defined depth) are not kept
    min_median_parallax_deg: float = 0.5  # [deg] below this the move is too small for the scene depth: fail
    # [deg] the same when a motion prior is given and the solution agrees with it (the prior then guards the
    # translation direction that small parallax leaves ill-determined)
    min_median_parallax_prior_deg: float = 0.35
    min_rotation_residual_px: float = 0.5  # [px] a pure rotation explaining the tracks this well (median): fail
    rotation_residual_ratio: float = 2.0  # [-] ... or less than this factor x the essential matrix's own residual
    min_tracked: int = 100  # correspondences needed after tracking
    min_inliers: int = 60  # essential-matrix inliers needed
    # Triangulated points needed (after BA and culling). 50 let a 56-point, 0.9-deg-parallax house-frontage map through
    # on the bus, and the drone holding on it flew 8 m away before the geofence caught it.
    min_points: int = 100
    max_final_rms_px: float = 1.5  # [px] BA must end below this RMS reprojection error
    max_depth_baselines: float = 500.0  # [baselines] points farther than this are dropped (parallax ~0.1 deg)

    def __post_init__(self) -> None:
        _in("n_levels", self.n_levels, 1, 6)
        _in("fast_threshold", self.fast_threshold, 1, 200, "grey levels")
        _in("track_fast_threshold", self.track_fast_threshold, 1, 200, "grey levels")
        _in("strong_corner_radius_px", self.strong_corner_radius_px, 0.0, 10.0, "px")
        _in("fast_threshold_poor", self.fast_threshold_poor, 1, 200, "grey levels")
        _in("poor_scene_corners", self.poor_scene_corners, 0, 100_000, "corners")
        _in("max_corners", self.max_corners, 10, 20000)
        _in("keyframe_corners_per_level", self.keyframe_corners_per_level, 10, 20000)
        _in("lk_window_px", self.lk_window_px, 5, 101, "px")
        _in("lk_levels", self.lk_levels, 1, 8)
        _in("lk_iterations", self.lk_iterations, 1, 200)
        _in("fb_max_px", self.fb_max_px, 0.01, 10.0, "px")
        _in("lk_min_eig", self.lk_min_eig, 0.0, 1.0)
        _in("ambiguity_level", self.ambiguity_level, 0, 3)
        _in("ambiguity_half_px", self.ambiguity_half_px, 2, 20, "px")
        _in("ambiguity_radius_px", self.ambiguity_radius_px, 0.0, 200.0, "px")
        _in("ambiguity_exclusion_px", self.ambiguity_exclusion_px, 1.0, 50.0, "px")
        _check(
            self.ambiguity_radius_px == 0 or self.ambiguity_radius_px > self.ambiguity_exclusion_px,
            f"ambiguity_radius_px = {self.ambiguity_radius_px} px must be 0 or > ambiguity_exclusion_px = "
            f"{self.ambiguity_exclusion_px} px",
        )
        _in("ambiguity_ratio", self.ambiguity_ratio, 0.05, 1.0)
        _in("ransac_threshold_px", self.ransac_threshold_px, 0.05, 20.0, "px")
        _in("ransac_confidence", self.ransac_confidence, 0.5, 0.999999)
        _in("homography_ratio", self.homography_ratio, 0.0, 1.0)
        _in("solution_ambiguity_ratio", self.solution_ambiguity_ratio, 0.1, 1.0)
        _in("max_prior_angle_deg", self.max_prior_angle_deg, 1.0, 90.0, "deg")
        _in("max_direction_sigma_deg", self.max_direction_sigma_deg, 0.05, 90.0, "deg")
        _in("max_reprojection_px", self.max_reprojection_px, 0.1, 20.0, "px")
        _in("min_point_parallax_deg", self.min_point_parallax_deg, 0.0, 30.0, "deg")
        _in("min_median_parallax_deg", self.min_median_parallax_deg, 0.0, 30.0, "deg")
        _in("min_median_parallax_prior_deg", self.min_median_parallax_prior_deg, 0.0, 30.0, "deg")
        _in("min_rotation_residual_px", self.min_rotation_residual_px, 0.0, 50.0, "px")
        _in("rotation_residual_ratio", self.rotation_residual_ratio, 1.0, 100.0)
        _in("min_tracked", self.min_tracked, 8, 100000)
        _in("min_inliers", self.min_inliers, 8, 100000)
        _in("min_points", self.min_points, 5, 100000)
        _in("max_final_rms_px", self.max_final_rms_px, 0.1, 20.0, "px")
        _in("max_depth_baselines", self.max_depth_baselines, 10.0, 1e5, "baselines")


@dataclass(frozen=True)
class MapperConfig:
    """Keyframe insertion, epipolar search and map maintenance (mapper.py, epipolar.py)."""

    bundle: BundleConfig = BundleConfig()
    # Re-finding existing points in a new keyframe.
    refind_radius_px: float = 4.0  # [search-level px] search radius around the projected position (pose is tracked)
    refind_max_rms_grey: float = 18.0  # [grey levels] max RMS zero-mean patch difference of a re-found point
    refind_max_view_angle_deg: float = 60.0  # [deg] skip points seen this obliquely relative to their source view
    refind_margin_px: float = 6.0  # [px] projections closer than this to the image edge are not searched
    refind_neighbours: int = 4  # new points are also searched in this many more keyframes (PTAM's ReFindNewlyMade)
    # New points by epipolar search.
    new_point_levels: tuple[int, ...] = (0, 1, 2, 3)  # pyramid levels whose corners seed new points
    max_new_points_per_level: int = 300  # candidates tried per level, best Shi-Tomasi first
    exclusion_px: float = 4.0  # [level px] corners this close to an existing measurement seed no new point
    depth_range_factor: float = 4.0  # [-] epipolar segment from median depth / f to median depth * f
    min_depth_m: float = 0.05  # [m] the segment never starts closer than this
    epipolar_line_px: float = 1.5  # [level px] candidate corners this close to the epipolar curve are compared
    epipolar_max_rms_grey: float = 15.0  # [grey levels] max RMS zero-mean patch difference of an epipolar match
    ambiguity_ratio: float = 0.7  # [-] accept only when best ZMSSD <= ratio x second best (elsewhere on the line)
    ambiguity_exclusion_px: float = 3.0  # [level px] candidates this close to the best are not a "second best"
    min_parallax_deg: float = 0.5  # [deg] new points need this much parallax
    max_reprojection_px: float = 2.0  # [level px] new points must reproject this well in both keyframes
    subpixel_iterations: int = 10  # Gauss-Newton iterations of the sub-pixel patch alignment
    # Outlier culling from the tracker's statistics.
    cull_min_attempts: int = 20  # [searches] statistics are trusted after this many tracker searches
    cull_min_found_ratio: float = 0.3  # [-] points found in fewer of the tracker's searches are removed

    def __post_init__(self) -> None:
        _in("refind_radius_px", self.refind_radius_px, 0.5, 64.0, "px")
        _in("refind_max_rms_grey", self.refind_max_rms_grey, 1.0, 128.0, "grey levels")
        _in("refind_max_view_angle_deg", self.refind_max_view_angle_deg, 1.0, 90.0, "deg")
        _in("refind_margin_px", self.refind_margin_px, 0.0, 64.0, "px")
        _in("refind_neighbours", self.refind_neighbours, 0, 50)
        _check(
            len(self.new_point_levels) > 0 and all(0 <= lv <= 5 for lv in self.new_point_levels),
            f"new_point_levels {self.new_point_levels} must be a non-empty tuple of levels in [0, 5]",
        )
        _in("max_new_points_per_level", self.max_new_points_per_level, 0, 20000)
        _in("exclusion_px", self.exclusion_px, 0.0, 64.0, "px")
        _in("depth_range_factor", self.depth_range_factor, 1.1, 100.0)
        _in("min_depth_m", self.min_depth_m, 1e-3, 10.0, "m")
        _in("epipolar_line_px", self.epipolar_line_px, 0.1, 20.0, "px")
        _in("epipolar_max_rms_grey", self.epipolar_max_rms_grey, 1.0, 128.0, "grey levels")
        _in("ambiguity_ratio", self.ambiguity_ratio, 0.05, 1.0)
        _in("ambiguity_exclusion_px", self.ambiguity_exclusion_px, 0.0, 64.0, "px")
        _in("min_parallax_deg", self.min_parallax_deg, 0.0, 30.0, "deg")
        _in("max_reprojection_px", self.max_reprojection_px, 0.1, 20.0, "px")
        _in("subpixel_iterations", self.subpixel_iterations, 0, 100)
        _in("cull_min_attempts", self.cull_min_attempts, 1, 100000)
        _in("cull_min_found_ratio", self.cull_min_found_ratio, 0.0, 1.0)
