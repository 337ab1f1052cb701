"""Tunables of the mapping side of the vision service: map initialisation, bundle adjustment and the mapper.

Three frozen dataclasses, one per module (`InitConfig` for init.py, `BundleConfig` for bundle.py, `MapperConfig` for
mapper.py and epipolar.py). Every field is `tunable(default, unit, low, high)` (dronestab/tunables.py), range-checked
first in `__post_init__`, so a bad value fails where it is set, not deep inside an optimisation. Pixel quantities are
level-0 pixels unless the name says `_level` (pixels of the pyramid level the measurement lives on). Defaults follow
PTAM (Klein & Murray 2007) where PTAM has a number, otherwise they were tuned on the synthetic college-room scene and
the EuRoC V1_01 head.
"""

from __future__ import annotations

from dataclasses import dataclass

from dronestab.tunables import check_tunables, choice, tunable


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


@dataclass(frozen=True)
class BundleConfig:
    """Bundle adjustment (bundle.py)."""

    # std of a corner measurement on its pyramid level (x 2^level at level 0)
    sigma_px: float = tunable(1.0, "level px", 0.05, 10.0)
    huber_k: float = tunable(1.345, "sigmas", 0.1, 20.0)  # Huber threshold of the first (convex) phase
    tukey_k: float = tunable(4.685, "sigmas", 0.5, 50.0)  # Tukey cut-off of the second phase (weight 0 beyond)
    huber_iterations: int = tunable(8, "-", 1, 200)  # max LM iterations with Huber
    tukey_iterations: int = tunable(6, "-", 0, 200)  # max LM iterations with Tukey (0: Huber only)
    # a phase stops when the cost drops by less than this fraction
    relative_error_tol: float = tunable(1e-3, "-", 0.0, 0.5)
    lambda_initial: float = tunable(1e-4, "-", 1e-12, 1e6)  # LM initial damping
    # soft range prior of the scale gauge, x the distance (made exact afterwards)
    scale_sigma_rel: float = tunable(1e-3, "-", 1e-9, 0.1)
    local_neighbours: int = tunable(4, "-", 0, 50)  # adjustable keyframes besides the new one in local BA (PTAM: 4)
    # observations reprojecting worse than this after BA are dropped
    cull_sigmas: float = tunable(3.0, "sigmas", 1.0, 100.0)
    min_observations: int = tunable(2, "-", 2, 100)  # points left with fewer observations are marked bad

    def __post_init__(self) -> None:
        check_tunables(self, ValueError)


@dataclass(frozen=True)
class InitConfig:
    """Two-keyframe map initialisation (init.py)."""

    n_levels: int = tunable(4, "-", 1, 6)  # pyramid levels of the keyframes (PTAM: 4)
    # FAST threshold of the keyframes' corners (for the mapper/tracker)
    fast_threshold: int = tunable(12, "grey levels", 1, 200)
    # Correspondences: many, because two views of a shallow scene (a room's front wall) leave a near-ambiguity
    # between a small camera pan and the depth (scale) that only many well-spread points resolve. Measured on
    # college-room, 10 cm: ~350 corners (FAST 12) gave scale errors of 3-29 %, ~1500 (FAST 6) 0.3-1.3 %.
    # FAST threshold of keyframe 1's corners that start the trails
    track_fast_threshold: int = tunable(6, "grey levels", 1, 200)
    # [px] map points are kept only where keyframe 1 has a `fast_threshold` corner this close: the tracker searches
    # FAST corners at that threshold, so a point made at a weak trail corner would never be found again (measured:
    # ~70 of 350 searched points found, quality "poor" although the pose was right to 2 mm); 0 keeps every point.
    strong_corner_radius_px: float = tunable(1.5, "px", 0.0, 10.0)
    # [grey levels], [corners]: the tracker's rule for texture-poor views (TrackerConfig.fast_threshold_poor):
    # below `poor_scene_corners` corners at `fast_threshold`, the findable corners are those at this threshold.
    fast_threshold_poor: int = tunable(6, "grey levels", 1, 200)
    poor_scene_corners: int = tunable(250, "corners", 0, 100_000)
    # corners of keyframe 1 tracked into keyframe 2 (grid-spread best Shi-Tomasi)
    max_corners: int = tunable(2000, "-", 10, 20000)
    # FAST corners kept per pyramid level of a keyframe (for the mapper)
    keyframe_corners_per_level: int = tunable(1500, "-", 10, 20000)
    lk_window_px: int = tunable(21, "px", 5, 101)  # Lucas-Kanade window side
    lk_levels: int = tunable(4, "-", 1, 8)  # LK pyramid levels (0-based max level + 1)
    lk_iterations: int = tunable(30, "-", 1, 200)  # LK iterations per level
    # forward-backward check: max distance of the back-tracked point from its start
    fb_max_px: float = tunable(0.7, "px", 0.01, 10.0)
    # [-] LK's minEigThreshold (min eigenvalue of the window's gradient matrix / window area, OpenCV's default 1e-4):
    # it drops flat windows, but not repeated texture: measured on bare-wall, the radiator's tracks that locked one
    # fin period (30 px) off had eigenvalues 0.004-0.017, above most good plaster tracks (~0.0015).
    lk_min_eig: float = tunable(1e-4, "-", 0.0, 1.0)
    # Ambiguous tracks (repeated texture, an edge's aperture problem): keyframe 1's patch is compared (zero-mean SSD)
    # with keyframe 2 around the tracked position on pyramid level `ambiguity_level`; a track whose best match
    # within `ambiguity_exclusion_px` is not clearly better than the best one farther out (up to
    # `ambiguity_radius_px`) — ratio above `ambiguity_ratio` — is dropped. Measured on bare-wall (10 cm right, 15 cm
    # up): all 93 tracks one radiator fin off are dropped at 0.5, 89 at 0.7; college-room keeps 89 % / 95 %.
    ambiguity_level: int = tunable(1, "-", 0, 3)  # pyramid level of the test (0: full resolution, slower)
    # half side of the compared patch (11 x 11 on level 1 = 22 px)
    ambiguity_half_px: int = tunable(5, "level px", 2, 20)
    # search radius around the tracked position (0: no ambiguity test)
    ambiguity_radius_px: float = tunable(40.0, "px", 0.0, 200.0)
    # matches this close to the tracked position are "the same"
    ambiguity_exclusion_px: float = tunable(8.0, "px", 1.0, 50.0)
    # drop tracks with best ZMSSD > ratio x the best ZMSSD outside the exclusion
    ambiguity_ratio: float = tunable(0.7, "-", 0.05, 1.0)
    # five-point RANSAC inlier threshold (converted with the mean focal length)
    ransac_threshold_px: float = tunable(1.0, "px", 0.05, 20.0)
    ransac_confidence: float = tunable(0.999, "-", 0.5, 0.999999)
    # Model selection (ORB-SLAM's): both a homography and an essential matrix are fitted, each scored with the
    # truncated chi-square score of its symmetric transfer / epipolar errors (sigma = ransac_threshold_px); the
    # homography is chosen when S_H / (S_H + S_E) exceeds this (a planar scene, e.g. a bare wall, is the essential
    # matrix's degenerate case).
    homography_ratio: float = tunable(0.45, "-", 0.0, 1.0)
    # [-] a solution (of the chosen model's decompositions) counts as ambiguous with the best when it puts at least
    # this fraction of the best's points in front of both cameras (a plane's two homography solutions: both ~all)
    solution_ambiguity_ratio: float = tunable(0.75, "-", 0.1, 1.0)
    # [deg] with a motion prior, solutions moving keyframe 2 farther than this from the prior direction are rejected.
    # The prior is the filter's navdata-only displacement: its climb is the altimeter's, its sideways part drifts with
    # the navdata velocity bias (a true 25 cm read as 17 cm), so on the bus it is 30-45 deg off now and then (35 deg
    # refused 2 runs in 3 of the vision integration test, 50 deg 1 in 3: the drone had drifted backwards); the wrong
    # solutions it must catch (a far scene's forward-for-sideways, a plane's mirror solution) sit 80-122 deg away.
    max_prior_angle_deg: float = tunable(70.0, "deg", 1.0, 90.0)
    # [deg] the direction of the move must be fixed by the images, not only by the prior: the largest 1-sigma axis
    # of its first-order covariance under the epipolar residuals (init.direction_sigma_deg) may be at most this.
    # Measured (10 cm right + 15 cm up, 5 seeds each): college-room 0.1-0.6 deg, bare-wall 0.2-0.3, house-frontage
    # at 2x the move 0.2-1.0; gymnasium 1.6-2.9 (the prior-guarded results 4.7-12.5 deg off), at 2x 0.9-6.5
    # (0.7-17.8 deg off: the 17.8 at 2.2). It underestimates the real error 2-4x (systematic track errors).
    max_direction_sigma_deg: float = tunable(1.5, "deg", 0.05, 90.0)
    # [deg] the images may overrule a contradicting motion prior (the essential matrix's solution, cheirality
    # unambiguous) when they fix its direction to this (1 sigma; 0: never). The prior's sideways part is the
    # navdata-only filter's, which a wind it does not model leaves wrong: house-frontage's 1 m/s drifted the drone
    # 1-2 m (truth) while the filter saw < 0.2 m (2026-12). An overruling init must take its scale from the
    # altimeter (mapper_core.altimeter_scale) or is refused; the images of a near scene fix the direction to
    # 0.3-1.1 deg (house-frontage, 0.6 m drift + 25 cm climb: 3 of 5 pass), a far scene's (gymnasium, 0.8-2.6 at
    # the same move) stay above this and the prior guards them.
    prior_overrule_sigma_deg: float = tunable(0.6, "deg", 0.0, 90.0)
    # [-] ... and when its inliers (in front of both cameras) are at least this fraction of the tracks, and its
    # median parallax reaches min_median_parallax_deg (the unguarded minimum). Measured (house-frontage, 60 cm left +
    # 25 cm up against a 10 cm right prior): right solutions 0.92-0.97 of the tracks; a wrong RANSAC solution
    # without intermediate frames 0.57 (181 of 320, parallax 0.40 deg, 90 deg off) with a small sigma (0.41 deg).
    prior_overrule_inlier_ratio: float = tunable(0.85, "-", 0.0, 1.0)
    # [deg] 1 sigma per axis of the rotation prior between the init keyframes (the navdata attitude's relative
    # rotation: roll/pitch white noise 0.1 deg and a bias correlated over 30 s, yaw drift 2 deg/min; sim
    # SensorConfig; taken at each image's exposure, core.py): with it the essential matrix is estimated with
    # the rotation known (known_rotation.py), which a far scene needs — gymnasium, 20 cm right + 15 cm up, ideal
    # motion: the five-point RANSAC initialised 2 of 10 seeds (many wrong solutions at 0.14-0.5 deg of parallax).
    # Measured (gymnasium, 1 deg random tilt, prior 0.15 deg off per axis, 8 seeds): 50 cm right + 15 cm up, 0.15:
    # 6 of 8 initialise, 1.5-3.1 deg off (five-point: 3 of 8, 2.7-9.4 deg off, point depths 15-48 % short); 0.3:
    # 5 of 8; 30 cm, 0.15: 3 of 8. The depths' scale error is ~ the prior's error / the parallax (3-14 % there).
    # Bundle adjustment keeps it (Keyframe.rotation_prior). 0: the five-point algorithm always. Measured on the bus
    # against truth at the exposures (gymnasium, 3 seeds, 7 inits each): with the newest navdata (sampled 90-170 ms
    # after the image, as before 2026-12) 0.15-0.59 deg off (RMS 0.38); with the attitude at the exposure (core.py,
    # +-50 ms mean) 0.14-0.39 deg (RMS 0.26: roll/pitch bias wander ~0.1-0.2 deg per axis, the yaw's drift up to
    # 0.3 deg over the 3-7 s between them). eval hold gymnasium vision, 5 seeds: 0.25 -> 5/5 initialised, median
    # error_after 0.037 m (0.011-0.093); 0 (five-point), the same session -> 1/5 (0.160 m); college-room 3 seeds
    # 3/3, 0.016 m (was 0.015). Refusals left (1.06, 1.33 deg) come at the 10 cm move: the images' own rotation.
    rotation_prior_sigma_deg: float = tunable(0.25, "deg", 0.0, 10.0)
    # [deg] the refined rotation may leave the prior by at most this (3 sigma at 0.25; else the attitude or the
    # tracks are wrong: fail). Measured: 0.04-0.46 deg with a right prior (above), 1.0 deg with one 3 deg off (then
    # refused); live (gymnasium, the attitude at the exposure) 0.09 deg.
    max_rotation_change_deg: float = tunable(0.75, "deg", 0.01, 30.0)
    # triangulated points must reproject this well in both keyframes
    max_reprojection_px: float = tunable(2.0, "px", 0.1, 20.0)
    # points with less parallax (ill-defined depth) are not kept
    min_point_parallax_deg: float = tunable(0.3, "deg", 0.0, 30.0)
    # below this the move is too small for the scene depth: fail
    min_median_parallax_deg: float = tunable(0.5, "deg", 0.0, 30.0)
    # [deg] the same when a motion prior is given and the solution agrees with it (the prior then guards the
    # translation direction that small parallax leaves ill-determined)
    min_median_parallax_prior_deg: float = tunable(0.35, "deg", 0.0, 30.0)
    # a pure rotation explaining the tracks this well (median): fail
    min_rotation_residual_px: float = tunable(0.5, "px", 0.0, 50.0)
    # ... or less than this factor x the essential matrix's own residual
    rotation_residual_ratio: float = tunable(2.0, "-", 1.0, 100.0)
    min_tracked: int = tunable(100, "-", 8, 100000)  # correspondences needed after tracking
    min_inliers: int = tunable(60, "-", 8, 100000)  # essential-matrix inliers needed
    # Triangulated points needed (after BA and culling). 50 let a 56-point, 0.9-deg-parallax house-frontage map through
    # on the bus, and the drone holding on it flew 8 m away before the geofence caught it.
    min_points: int = tunable(100, "-", 5, 100000)
    max_final_rms_px: float = tunable(1.5, "px", 0.1, 20.0)  # BA must end below this RMS reprojection error
    # points farther than this are dropped (parallax ~0.1 deg)
    max_depth_baselines: float = tunable(500.0, "baselines", 10.0, 1e5)

    def __post_init__(self) -> None:
        check_tunables(self, ValueError)
        _check(
            self.ambiguity_radius_px == 0 or self.ambiguity_radius_px > self.ambiguity_exclusion_px,
            f"ambiguity_radius_px = {self.ambiguity_radius_px} px must be 0 or > ambiguity_exclusion_px = "
            f"{self.ambiguity_exclusion_px} px",
        )


@dataclass(frozen=True)
class MapperConfig:
    """Keyframe insertion, epipolar search and map maintenance (mapper.py, epipolar.py)."""

    bundle: BundleConfig = BundleConfig()
    # Re-finding existing points in a new keyframe.
    # search radius around the projected position (pose is tracked)
    refind_radius_px: float = tunable(4.0, "search-level px", 0.5, 64.0)
    # max RMS zero-mean patch difference of a re-found point
    refind_max_rms_grey: float = tunable(18.0, "grey levels", 1.0, 128.0)
    # skip points seen this obliquely relative to their source view
    refind_max_view_angle_deg: float = tunable(60.0, "deg", 1.0, 90.0)
    # projections closer than this to the image edge are not searched
    refind_margin_px: float = tunable(6.0, "px", 0.0, 64.0)
    # new points are also searched in this many more keyframes (PTAM's ReFindNewlyMade)
    refind_neighbours: int = tunable(4, "-", 0, 50)
    # New points by epipolar search.
    new_point_levels: tuple[int, ...] = (0, 1, 2, 3)  # pyramid levels whose corners seed new points
    max_new_points_per_level: int = tunable(300, "-", 0, 20000)  # candidates tried per level, best Shi-Tomasi first
    # corners this close to an existing measurement seed no new point
    exclusion_px: float = tunable(4.0, "level px", 0.0, 64.0)
    # epipolar segment from median depth / f to median depth * f
    depth_range_factor: float = tunable(4.0, "-", 1.1, 100.0)
    min_depth_m: float = tunable(0.05, "m", 1e-3, 10.0)  # the segment never starts closer than this
    # no epipolar search when the baseline to the target keyframe is below this x the new keyframe's median scene
    # depth (ORB-SLAM's CreateNewMapPoints: 0.01; ~0.6 deg of parallax at that depth, barely above
    # `min_parallax_deg`): a keyframe forced while hovering makes no points worth its search time
    epipolar_min_baseline_ratio: float = tunable(0.01, "-", 0.0, 1.0)
    # candidate corners this close to the epipolar curve are compared
    epipolar_line_px: float = tunable(1.5, "level px", 0.1, 20.0)
    # max RMS zero-mean patch difference of an epipolar match
    epipolar_max_rms_grey: float = tunable(15.0, "grey levels", 1.0, 128.0)
    # accept only when best ZMSSD <= ratio x second best (elsewhere on the line)
    ambiguity_ratio: float = tunable(0.7, "-", 0.05, 1.0)
    # candidates this close to the best are not a "second best"
    ambiguity_exclusion_px: float = tunable(3.0, "level px", 0.0, 64.0)
    min_parallax_deg: float = tunable(0.5, "deg", 0.0, 30.0)  # new points need this much parallax
    # new points must reproject this well in both keyframes
    max_reprojection_px: float = tunable(2.0, "level px", 0.1, 20.0)
    subpixel_iterations: int = tunable(10, "-", 0, 100)  # Gauss-Newton iterations of the sub-pixel patch alignment
    # Outlier culling from the tracker's statistics.
    # statistics are trusted after this many tracker searches
    cull_min_attempts: int = tunable(20, "searches", 1, 100000)
    # points found in fewer of the tracker's searches are removed
    cull_min_found_ratio: float = tunable(0.3, "-", 0.0, 1.0)
    # Keyframe culling (mapper.py `cull_keyframes`, after every keyframe insertion), so the map stays bounded while
    # the drone hovers and keyframes keep coming (ORB-SLAM's KeyFrameCulling): a keyframe is redundant when at least
    # `keyframe_redundancy` of the points it observes are observed by at least `keyframe_redundant_observers` other
    # keyframes; the most redundant goes first, one at a time. Never culled: a fixed keyframe (the first: the map's
    # gauge) and the `keyframe_keep_newest` newest. A culled keyframe's observations go with it, its points' patches
    # move to the nearest observing keyframe, points left with fewer than `bundle.min_observations` observations go.
    keyframe_culling: bool = choice(True, (True, False))  # the redundancy rule (false: only the hard cap culls)
    # fraction of a keyframe's points seen by enough other keyframes that makes it redundant (ORB-SLAM: 0.9)
    keyframe_redundancy: float = tunable(0.9, "-", 0.5, 1.0)
    # other keyframes that must see a point for it to count as redundant (ORB-SLAM: 3)
    keyframe_redundant_observers: int = tunable(3, "keyframes", 1, 20)
    keyframe_keep_newest: int = tunable(3, "keyframes", 1, 100)  # the newest keyframes are never culled
    # Hard cap, the last resort (a drone that keeps moving to new places makes keyframes that are not redundant):
    # above it the most redundant cullable keyframe goes regardless. Local BA stays bounded anyway (5 keyframes); the
    # idle global BA grows with the map: measured on synthetic maps (every keyframe seeing every point in view),
    # 10 keyframes x 1500 points 0.8 s, 30 x 2000 3.2 s, 60 x 3000 17 s (4 LM iterations; aborted between iterations
    # when a keyframe waits). A hovering drone stays far below it (5 keyframes over a 2-minute hover with one forced
    # every second: tests/unit/test_vision_map_bounds.py).
    max_keyframes: int = tunable(30, "keyframes", 3, 10000)  # keyframes in the map at most

    def __post_init__(self) -> None:
        check_tunables(self, ValueError)
        _check(
            len(self.new_point_levels) > 0 and all(0 <= lv <= 5 for lv in self.new_point_levels),
            f"new_point_levels {self.new_point_levels} must be a non-empty tuple of levels in [0, 5]",
        )
        _check(
            self.max_keyframes > self.keyframe_keep_newest,
            f"max_keyframes = {self.max_keyframes} keyframes must exceed keyframe_keep_newest = "
            f"{self.keyframe_keep_newest} keyframes (the newest are never culled)",
        )
