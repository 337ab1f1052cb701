"""Tracker tunables (`TrackerConfig`): one frozen dataclass, each field `tunable(default, unit, low, high)`, checked.

Defaults follow PTAM (Klein & Murray 2007) where it has a number (4 levels, ~50-60 coarse points at levels >= 2,
10 Tukey iterations, quality 0.3 / 0.13 found fraction, keyframes 0.1 x mean scene depth apart, ~20 frames between
keyframes, coarse stage skipped below 0.006 of predicted motion per frame, fine radius 10 px without it, pose
re-linearised at iterations 1, 5 and 10) and were checked on the simulator's scenes otherwise
(`dronestab bench vision`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from dronestab.tunables import check_tunables, choice, tunable


@dataclass(frozen=True)
class TrackerConfig:
    # --- image features ---------------------------------------------------------------------------------------------
    pyramid_levels: int = tunable(4, "levels", 1, 6)  # PTAM: 4
    fast_threshold: int = tunable(12, "grey levels", 1, 120)  # FAST-9 threshold, every level
    # [grey levels] a texture-poor view (fewer than `poor_scene_corners` level-0 corners at `fast_threshold`, e.g.
    # the bare wall: 46) is detected at this lower threshold instead, in frames and keyframes alike (features.py
    # `scene_fast_threshold`), so the map is made of corners the tracker finds again.
    fast_threshold_poor: int = tunable(6, "grey levels", 1, 120)
    poor_scene_corners: int = tunable(250, "corners", 0, 100_000)  # see fast_threshold_poor
    # [level] In a texture-poor view (as above) every map point is searched at this pyramid level or coarser, its
    # template taken from its source keyframe's pyramid at that level: a low-contrast surface (plaster) has its
    # texture at the scale of tens of pixels, which an 8x8 patch at level 0 does not see (bare wall: 10 of 363
    # level-0 matches within 1 px of the truth, 290 at level 2). pyramid_levels or more: off.
    poor_search_level: int = tunable(2, "level", 0, 6)
    # [level] ... and in the coarse stage at this level or coarser: its wide radius costs a quarter of the dense
    # candidates a level up (bare wall in flight: coarse search 30-40 ms per frame at level 2).
    poor_coarse_level: int = tunable(3, "level", 0, 6)
    # In a texture-poor view the candidates at levels >= poor_search_level are every pixel within the search radius
    # rather than only the FAST corners (which a low-contrast surface gives at random places), with the template
    # texture check below instead of the corner as the evidence; the ratio test against a distinct second minimum
    # (repeated texture) is kept.
    poor_dense_search: bool = choice(True, (True, False))
    # [grey level^2 per px^2] the smaller structure-tensor eigenvalue a template needs to be searched densely
    # (patch.py `template_texture`): flat patches are not searched. Plaster at level 2 is ~1-10; larger values drop
    # most of it (bare wall with a ground-truth map: 0.25 -> 263 found per frame, 2 -> 142, 10 -> lost).
    poor_min_template_texture: float = tunable(0.25, "grey level^2 per px^2", 0.0, 1e4)
    # [-] and the ratio of its smaller to its larger eigenvalue: parallel stripes (radiator fins) slide along
    # themselves (bare wall: matches on the radiator > 3 px wrong 1008 of 5548 without it, 46 of 3028 at 0.1; 0.2
    # drops the gymnasium's lines too).
    poor_min_template_isotropy: float = tunable(0.1, "-", 0.0, 1.0)
    # [level-0 px] In a texture-poor view the fine stage's inliers found at poor_search_level or coarser are searched
    # again at their source level (finer) within this radius of their projection in the fine pose (tracker.py
    # `_refine_levels`); a match found there replaces the coarse one and the pose is solved again
    # (`refine_iterations`). A far scene measured at level 2 only has 4 px of sigma per point (gymnasium, ~20 m
    # deep). 0: off.
    poor_refine_radius_px: float = tunable(2.0, "level-0 px", 0.0, 50.0)
    refine_iterations: int = tunable(5, "iterations", 1, 50)  # Tukey IRLS after the refinement
    # [grey level^2 per px^2] ... and only templates with at least this texture at the finer level (the smaller
    # structure-tensor eigenvalue, as poor_min_template_texture): plaster's level-0 patches match noise (bare wall,
    # ground-truth map: refined at 0 -> 3.6 mm RMS, at 5 -> 2.2 mm, unrefined 2.3 mm; gymnasium: 5 keeps the gain).
    poor_refine_min_texture: float = tunable(5.0, "grey level^2 per px^2", 0.0, 1e4)
    # corners nearer the edge are dropped (the 8x8 patch + sub-pixel room)
    fast_border_px: int = tunable(6, "level px", 5, 32)
    # --- projection / visibility ------------------------------------------------------------------------------------
    # projected points must be this far inside the image
    visibility_margin_px: float = tunable(8.0, "level-0 px", 0.0, 100.0)
    max_view_angle_deg: float = tunable(60.0, "deg", 1.0, 89.0)  # between the patch normal and the ray to the camera
    min_depth_m: float = tunable(0.05, "m", 1e-4, 10.0)  # points nearer the camera than this are not searched
    # --- coarse stage -----------------------------------------------------------------------------------------------
    coarse_points: int = tunable(60, "points", 0, 500)  # searched at the coarse levels (PTAM: 50-60)
    coarse_min_level: int = tunable(2, "level", 0, 5)  # coarse points are searched at levels >= this
    coarse_radius_px: float = tunable(30.0, "level-0 px", 1.0, 400.0)  # search radius around the prior's projection
    coarse_iterations: int = tunable(6, "iterations", 1, 50)  # Tukey IRLS on the coarse matches
    coarse_min_found: int = tunable(8, "points", 4, 500)  # fewer coarse matches: keep the prior for the fine stage
    # PTAM's Tracker.CoarseMinVelocity: the coarse stage is skipped while the motion model's predicted motion per
    # frame, sqrt((|translation| / scene depth)^2 + |rotation|^2), is below this and the model has a history (not
    # after a lost frame or a relocalisation, nor on the first frame). 0 disables the skip.
    # PTAM 0.006 (~3 px at f = 500 px)
    coarse_min_motion_per_frame: float = tunable(0.006, "rad-equivalent per frame", 0.0, 1.0)
    # --- fine stage -------------------------------------------------------------------------------------------------
    # at most this many searched (evenly thinned beyond; PTAM up to 1000)
    fine_points: int = tunable(350, "points", 10, 10000)
    fine_radius_px: float = tunable(6.0, "level-0 px", 1.0, 100.0)  # after a coarse update
    # when the coarse stage failed / found too little
    fine_radius_no_coarse_px: float = tunable(14.0, "level-0 px", 1.0, 200.0)
    # coarse stage skipped for small motion (PTAM: 10)
    fine_radius_small_motion_px: float = tunable(10.0, "level-0 px", 1.0, 200.0)
    fine_iterations: int = tunable(10, "iterations", 1, 50)  # Tukey IRLS (PTAM: 10)
    # IRLS stops when the twist step's norm is below this (10 um / 10 urad)
    pose_step_tol: float = tunable(1e-5, "m or rad", 0.0, 1e-2)
    # [iterations, 1-based] IRLS iterations that re-project and re-linearise; the others update the residuals
    # linearly (PTAM: 0, 4 and 9 of 10, 0-based). () or None-like: every iteration re-linearises.
    pose_relinearise_at: tuple[int, ...] = (1, 5, 10)
    max_patch_score: float = tunable(500.0, "grey level^2 per px", 1.0, 65025.0)  # largest accepted ZMSSD
    subpix_iterations: int = tunable(10, "iterations", 1, 50)  # cap of the sub-pixel refinement per match (PTAM: 10)
    # --- quality ----------------------------------------------------------------------------------------------------
    good_found_fraction: float = tunable(0.3, "-", 0.0, 1.0)  # found / attempted above this: good (PTAM 0.3)
    lost_found_fraction: float = tunable(0.13, "-", 0.0, 1.0)  # below this: lost (PTAM 0.13)
    min_inliers_tracking: int = tunable(10, "points", 3, 1000)  # fewer pose inliers: lost
    min_inliers_good: int = tunable(30, "points", 3, 10000)  # fewer pose inliers: at best poor
    # --- motion model -----------------------------------------------------------------------------------------------
    # constant-velocity prior decays by this per frame (PTAM 0.9)
    velocity_decay_per_frame: float = tunable(0.9, "-", 0.0, 1.0)
    max_prior_gap_s: float = tunable(0.5, "s", 0.0, 10.0)  # no velocity extrapolation across larger gaps
    # --- fusion prior -----------------------------------------------------------------------------------------------
    # The fusion state in the map (`FusionState.T_map_cam`) is extrapolated to the frame's sample time and tried
    # before the motion model, if its map is this map and it is no further than this from the frame in time.
    fusion_prior_max_age_s: float = tunable(0.3, "s", 0.0, 5.0)  # 0 disables the fusion prior
    # A keyframe candidate is sent only if the tracked camera centre agrees with the fusion prior within this
    # (when the filter is fusing vision; metres through the filter's map scale).
    keyframe_filter_agreement_m: float = tunable(0.10, "m", 0.0, 10.0)
    # --- keyframe candidates ----------------------------------------------------------------------------------------
    # x mean scene depth from every keyframe (PTAM 0.1)
    keyframe_distance_depth_fraction: float = tunable(0.1, "-", 0.0, 10.0)
    # since the newest keyframe (PTAM: 20 frames at 30 Hz)
    keyframe_min_interval_s: float = tunable(0.6, "s", 0.0, 60.0)
    keyframe_max_corners: tuple[int, ...] = (1000, 500, 250, 120, 60, 30)  # [corners] per level (make_keyframe)
    # --- map statistics -----------------------------------------------------------------------------------------------
    # [s] the per-point found/attempted counts since the last report go to the mapper (`vision/stats`) this often;
    # it culls the points the tracker keeps failing to find (MapperConfig.cull_min_attempts / cull_min_found_ratio)
    stats_period_s: float = tunable(1.0, "s", 0.1, 60.0)
    # --- frozen picture (freeze.py) ---------------------------------------------------------------------------------
    # A tracked frame is reported lost while its roll/pitch stays still although navdata says the drone turned
    # (a stalled camera repeating its picture). Measured on the simulator: no false detection in the college-room
    # hold with push (two recordings, ~950 frames, offline) nor in eval hold --mode vision college-room, gymnasium
    # and bare-wall (1 seed each, ~1570 tracked frames); 1-4 s freezes detected 0.18-0.44 s after the first frozen
    # exposure (offline); eval faults --fault video-freeze seeds 0-2: vision/pose lost 0.35-0.50 s after the
    # injection (the ~0.2 s of video latency included), tracking back 0.57-0.79 s after the picture returned.
    freeze_detection: bool = choice(True, (True, False))
    freeze_window_s: float = tunable(0.4, "s", 0.1, 3.0)  # the frames compared: those of the last window_s
    freeze_min_frames: int = tunable(7, "frames", 3, 100)  # fewer in the window: no decision (the verdict stays)
    # [ms] the navdata roll/pitch at a frame's exposure: the mean within +- this (0: interpolated). Vision - navdata
    # about the window's mean, per axis: 0.084 deg interpolated, 0.047 at +-25 ms, 0.040 at +-50 ms.
    freeze_attitude_half_window_ms: float = tunable(25.0, "ms", 0.0, 200.0)
    # [deg] the navdata attitude's noise as read above (sim, 200 Hz navdata: 0.036 deg; raise it for 15 Hz demo
    # navdata, where one sample carries the firmware's ~0.1 deg)
    freeze_nav_sigma_deg: float = tunable(0.05, "deg", 0.001, 5.0)
    # [-] navdata's spread in the window must be this many times what its noise alone gives (energy, chi-square with
    # 2 (n - 1) dof): below it nothing is decided, so a drone that does not turn is never declared frozen. Hold:
    # passed by 96 % of the 0.4 s windows at 4 (navdata spread 0.15-0.45 deg RMS, 1st-99th percentile).
    freeze_min_motion_ratio: float = tunable(4.0, "-", 1.0, 1000.0)
    # [-] frozen when the picture's attitude spread (energy) is below this fraction of navdata's (0.25: half the
    # amplitude). Tracking: >= 0.39 in 99.9 % of hold windows; frozen: 0.000-0.01.
    freeze_still_ratio: float = tunable(0.25, "-", 0.01, 0.9)
    # [deg] ... and the picture's own RMS attitude excursion in the window is below this (frozen: 0.005 deg; a track
    # that under-reports a large turn right after the init, a rotation passing partly as a translation: 0.58 deg)
    freeze_still_max_deg: float = tunable(0.1, "deg", 0.001, 5.0)
    # [-] frozen ends when the picture follows navdata again: (vision - navdata) energy below this fraction of
    # navdata's (tracking: <= 0.35 in 99.9 % of hold windows) ...
    freeze_follow_ratio: float = tunable(0.5, "-", 0.01, 0.99)
    # ... or when for freeze_release_s every decided window showed the picture turning by at least this fraction of
    # navdata's energy (moving, but not consistently with navdata: fusion's own checks then judge the poses)
    freeze_moving_ratio: float = tunable(0.5, "-", 0.02, 100.0)
    freeze_release_s: float = tunable(1.0, "s", 0.1, 30.0)  # [s] see freeze_moving_ratio
    # --- relocalisation ---------------------------------------------------------------------------------------------
    # lost this many frames in a row: try the relocaliser
    relocalise_after_lost_frames: int = tunable(1, "frames", 1, 1000)
    # coarse radius when tracking from a relocaliser prior
    relocalise_coarse_radius_px: float = tunable(60.0, "level-0 px", 1.0, 400.0)
    thumbnail_level: int = tunable(3, "level", 0, 5)  # the relocaliser's small blurry image is this pyramid level
    thumbnail_blur_sigma_px: float = tunable(2.5, "thumbnail px", 0.0, 20.0)  # Gaussian blur of it
    # --- the process ------------------------------------------------------------------------------------------------
    # [nice steps] vision (the tracker, and the mapper it starts) runs this far below the priority it was started
    # with, so that the control path (link, fusion, control) is scheduled first on a loaded machine
    # (dronestab/priority.py: starved, the link's navdata reached fusion up to 1 s late); 0: unchanged.
    process_nice: int = tunable(5, "nice steps", 0, 19)

    def __post_init__(self) -> None:
        check_tunables(self, ValueError)  # the static ranges beside each field; the rules between fields follow

        def check(name: str, lo: float, hi: float) -> None:
            v = getattr(self, name)
            if not (lo <= v <= hi):
                raise ValueError(f"TrackerConfig.{name} = {v} outside [{lo}, {hi}]")

        if self.fast_threshold_poor > self.fast_threshold:
            raise ValueError("TrackerConfig.fast_threshold_poor must not exceed fast_threshold")
        check("coarse_min_level", 0, self.pyramid_levels - 1)
        check("lost_found_fraction", 0.0, self.good_found_fraction)
        check("min_inliers_good", self.min_inliers_tracking, 10000)
        check("thumbnail_level", 0, self.pyramid_levels - 1)
        if self.freeze_moving_ratio <= self.freeze_still_ratio:
            raise ValueError("TrackerConfig.freeze_moving_ratio must exceed freeze_still_ratio")
        if len(self.keyframe_max_corners) < self.pyramid_levels or min(self.keyframe_max_corners) < 1:
            raise ValueError(f"keyframe_max_corners {self.keyframe_max_corners}: one count >= 1 per pyramid level")

    def as_dict(self) -> dict[str, object]:
        return {f.name: getattr(self, f.name) for f in fields(self)}
