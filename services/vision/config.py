"""Tracker tunables (`TrackerConfig`): one frozen dataclass, a unit in every name or comment, ranges checked.

Defaults follow PTAM (Klein & Murray 2007) where it has a number (4 levels, ~50-60 coarse points at levels >= 2,
10 Tukey iterations, quality 0.3 / 0.13 found fraction, keyframes 0.1 x mean scene depth apart, ~20 frames between
keyframes, coarse stage skipped below 0.006 of predicted motion per frame, fine radius 10 px without it, pose
re-linearised at iterations 1, 5 and 10) and were checked on the simulator's scenes otherwise
(`dronestab bench vision`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass(frozen=True)
class TrackerConfig:
    # --- image features ---------------------------------------------------------------------------------------------
    pyramid_levels: int = 4  # [levels] PTAM: 4
    fast_threshold: int = 12  # [grey levels] FAST-9 threshold, every level
    # [grey levels] a texture-poor view (fewer than `poor_scene_corners` level-0 corners at `fast_threshold`, e.g.
    # the bare wall: 46) is detected at this lower threshold instead, in frames and keyframes alike (features.py
    # `scene_fast_threshold`), so the map is made of corners the tracker finds again.
    fast_threshold_poor: int = 6
    poor_scene_corners: int = 250  # [corners] see fast_threshold_poor
    fast_border_px: int = 6  # [level px] corners nearer the edge are dropped (the 8x8 patch + sub-pixel room)
    # --- projection / visibility ------------------------------------------------------------------------------------
    visibility_margin_px: float = 8.0  # [level-0 px] projected points must be this far inside the image
    max_view_angle_deg: float = 60.0  # [deg] between the patch normal and the ray to the camera
    min_depth_m: float = 0.05  # [m] points nearer the camera than this are not searched
    # --- coarse stage -----------------------------------------------------------------------------------------------
    coarse_points: int = 60  # [points] searched at the coarse levels (PTAM: 50-60)
    coarse_min_level: int = 2  # [level] coarse points are searched at levels >= this
    coarse_radius_px: float = 30.0  # [level-0 px] search radius around the prior's projection
    coarse_iterations: int = 6  # [iterations] Tukey IRLS on the coarse matches
    coarse_min_found: int = 8  # [points] fewer coarse matches: keep the prior for the fine stage
    # PTAM's Tracker.CoarseMinVelocity: the coarse stage is skipped while the motion model's predicted motion per
    # frame, sqrt((|translation| / scene depth)^2 + |rotation|^2), is below this and the model has a history (not
    # after a lost frame or a relocalisation, nor on the first frame). 0 disables the skip.
    coarse_min_motion_per_frame: float = 0.006  # [rad-equivalent per frame] PTAM 0.006 (~3 px at f = 500 px)
    # --- fine stage -------------------------------------------------------------------------------------------------
    fine_points: int = 350  # [points] at most this many searched (evenly thinned beyond; PTAM up to 1000)
    fine_radius_px: float = 6.0  # [level-0 px] after a coarse update
    fine_radius_no_coarse_px: float = 14.0  # [level-0 px] when the coarse stage failed / found too little
    fine_radius_small_motion_px: float = 10.0  # [level-0 px] coarse stage skipped for small motion (PTAM: 10)
    fine_iterations: int = 10  # [iterations] Tukey IRLS (PTAM: 10)
    pose_step_tol: float = 1e-5  # [m or rad] IRLS stops when the twist step's norm is below this (10 um / 10 urad)
    # [iterations, 1-based] IRLS iterations that re-project and re-linearise; the others update the residuals
    # linearly (PTAM: 0, 4 and 9 of 10, 0-based). () or None-like: every iteration re-linearises.
    pose_relinearise_at: tuple[int, ...] = (1, 5, 10)
    max_patch_score: float = 500.0  # [grey level^2 per px] largest accepted ZMSSD
    subpix_iterations: int = 10  # [iterations] cap of the sub-pixel refinement per match (PTAM: 10)
    # --- quality ----------------------------------------------------------------------------------------------------
    good_found_fraction: float = 0.3  # [-] found / attempted above this: good (PTAM 0.3)
    lost_found_fraction: float = 0.13  # [-] below this: lost (PTAM 0.13)
    min_inliers_tracking: int = 10  # [points] fewer pose inliers: lost
    min_inliers_good: int = 30  # [points] fewer pose inliers: at best poor
    # --- motion model -----------------------------------------------------------------------------------------------
    velocity_decay_per_frame: float = 0.9  # [-] constant-velocity prior decays by this per frame (PTAM 0.9)
    max_prior_gap_s: float = 0.5  # [s] no velocity extrapolation across larger gaps
    # --- fusion prior -----------------------------------------------------------------------------------------------
    # The fusion state in the map (`FusionState.T_map_cam`) is extrapolated to the frame's sample time and tried
    # before the motion model, if its map is this map and it is no further than this from the frame in time.
    fusion_prior_max_age_s: float = 0.3  # [s] 0 disables the fusion prior
    # A keyframe candidate is sent only if the tracked camera centre agrees with the fusion prior within this
    # (when the filter is fusing vision; metres through the filter's map scale).
    keyframe_filter_agreement_m: float = 0.10  # [m]
    # --- keyframe candidates ----------------------------------------------------------------------------------------
    keyframe_distance_depth_fraction: float = 0.1  # [-] x mean scene depth from every keyframe (PTAM 0.1)
    keyframe_min_interval_s: float = 0.6  # [s] since the newest keyframe (PTAM: 20 frames at 30 Hz)
    keyframe_max_corners: tuple[int, ...] = (1000, 500, 250, 120, 60, 30)  # [corners] per level (make_keyframe)
    # --- relocalisation ---------------------------------------------------------------------------------------------
    relocalise_after_lost_frames: int = 1  # [frames] lost this many frames in a row: try the relocaliser
    relocalise_coarse_radius_px: float = 60.0  # [level-0 px] coarse radius when tracking from a relocaliser prior
    thumbnail_level: int = 3  # [level] the relocaliser's small blurry image is this pyramid level
    thumbnail_blur_sigma_px: float = 2.5  # [thumbnail px] Gaussian blur of it

    def __post_init__(self) -> None:
        def check(name: str, lo: float, hi: float) -> None:
            v = getattr(self, name)
            if not (lo <= v <= hi):
                raise ValueError(f"TrackerConfig.{name} = {v} outside [{lo}, {hi}]")

        check("pyramid_levels", 1, 6)
        check("fast_threshold", 1, 120)
        check("fast_threshold_poor", 1, 120)
        check("poor_scene_corners", 0, 100_000)
        if self.fast_threshold_poor > self.fast_threshold:
            raise ValueError("TrackerConfig.fast_threshold_poor must not exceed fast_threshold")
        check("fast_border_px", 5, 32)
        check("visibility_margin_px", 0.0, 100.0)
        check("max_view_angle_deg", 1.0, 89.0)
        check("min_depth_m", 1e-4, 10.0)
        check("coarse_points", 0, 500)
        check("coarse_min_level", 0, self.pyramid_levels - 1)
        check("coarse_radius_px", 1.0, 400.0)
        check("coarse_iterations", 1, 50)
        check("coarse_min_found", 4, 500)
        check("coarse_min_motion_per_frame", 0.0, 1.0)
        check("fine_points", 10, 10000)
        check("fine_radius_px", 1.0, 100.0)
        check("fine_radius_no_coarse_px", 1.0, 200.0)
        check("fine_radius_small_motion_px", 1.0, 200.0)
        check("fine_iterations", 1, 50)
        check("pose_step_tol", 0.0, 1e-2)
        check("max_patch_score", 1.0, 65025.0)
        check("subpix_iterations", 1, 50)
        check("good_found_fraction", 0.0, 1.0)
        check("lost_found_fraction", 0.0, self.good_found_fraction)
        check("min_inliers_tracking", 3, 1000)
        check("min_inliers_good", self.min_inliers_tracking, 10000)
        check("velocity_decay_per_frame", 0.0, 1.0)
        check("max_prior_gap_s", 0.0, 10.0)
        check("fusion_prior_max_age_s", 0.0, 5.0)
        check("keyframe_filter_agreement_m", 0.0, 10.0)
        check("keyframe_distance_depth_fraction", 0.0, 10.0)
        check("keyframe_min_interval_s", 0.0, 60.0)
        check("relocalise_after_lost_frames", 1, 1000)
        check("relocalise_coarse_radius_px", 1.0, 400.0)
        check("thumbnail_level", 0, self.pyramid_levels - 1)
        check("thumbnail_blur_sigma_px", 0.0, 20.0)
        if len(self.keyframe_max_corners) < self.pyramid_levels or min(self.keyframe_max_corners) < 1:
            raise ValueError(f"keyframe_max_corners {self.keyframe_max_corners}: one count >= 1 per pyramid level")

    def as_dict(self) -> dict[str, object]:
        return {f.name: getattr(self, f.name) for f in fields(self)}
