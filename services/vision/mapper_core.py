"""The mapper process's core, without the bus: keyframe candidates in, map snapshots (`vision/map`) out.

- `init1` candidate: the start of a (re)initialisation — the current map, if any, is thrown away (the reset counter
  goes up so the tracker and fusion know poses jump) and keyframe 1 is kept.
- `trail` candidates (every few frames between the two): the initialiser follows keyframe 1's corners into them.
- `init2` candidate: `Initialiser` builds the map from keyframes 1 and 2 with the baseline the candidate's pose
  carries (|t| of its `T_map_cam`: the filter's displacement in the map frame, or the configured 10 cm); when that
  move climbed (the control's maneuver goes 10 cm right and 15 cm up), the scale comes from the altitude change
  alone — the altimeter is precise, the navdata velocities behind the sideways part drift. The direction of that
  move (in keyframe 1's camera frame) is the initialiser's motion prior: an image solution far from it is rejected
  (a plane's second homography solution, a far scene's ill-determined direction). The candidates' rotations (the
  navdata attitude, the filter's yaw change) give the relative rotation between the keyframes, which the
  initialiser takes as known (to `InitConfig.rotation_prior_sigma_deg`). The snapshot's `event`
  is "init", or "init_failed" with the reason (nothing is
  kept, the next `init1` starts over). The map's keyframe ids are the tracker's candidate ids.
- other candidates: `Mapper.add_keyframe` (re-find points, new points by epipolar search, local bundle adjustment).
- `idle(should_abort)`: global bundle adjustment and culling while nothing waits.
- `on_stats(PointStats)`: the tracker's per-point found/attempted counts since its last report (`vision/stats`) are
  added to the map's points and the points the tracker keeps failing to find are removed at once (PTAM's bad
  points); a snapshot with event "cull" when any went, so the tracker's mirror drops them with the next frame.
  Counts for another map (reset counter) are ignored.
- `resume(checkpoint)`: a restarted mapper takes the map of its predecessor's checkpoint (checkpoint.py): same
  points, keyframes, version and reset counter (the next initialisation counts on from it); `map_uuid` names the
  map (a new one per initialisation) for the checkpoint's identity.
"""

from __future__ import annotations

import logging
import math
import time
import uuid
from dataclasses import dataclass

import numpy as np

from schemas.keyframe import KeyframeCandidate
from schemas.map_update import MapUpdate
from schemas.point_stats import PointStats
from services.vision.checkpoint import Checkpoint
from services.vision.init import Initialiser, build_keyframe
from services.vision.map import Camera, Map
from services.vision.mapper import Mapper
from services.vision.mapper_config import InitConfig, MapperConfig
from services.vision.mapsync import map_to_update, pose_matrix

log = logging.getLogger(__name__)


@dataclass
class MapperStats:
    candidates: int = 0
    inits: int = 0
    init_failures: int = 0
    keyframes_added: int = 0
    idle_runs: int = 0
    trail_frames: int = 0
    stats_reports: int = 0  # vision/stats reports applied
    stats_ignored: int = 0  # ... ignored (another map, or none yet)
    points_culled: int = 0  # removed for the tracker's statistics
    keyframes_culled: int = 0  # removed by keyframe culling
    last_ms: float = 0.0
    last_message: str = ""


ALTIMETER_MIN_CLIMB_M = 0.05  # [m] a climb between the init keyframes at least this large fixes the scale ...
ALTIMETER_MIN_DIRECTION_Z = 0.3  # [-] ... when the baseline direction the map sees climbs at least this steeply,
# or, for a flatter direction (a wind the navdata-only filter does not see carried the drone sideways during the
# climb: house-frontage, 1-2 m in 10 s), when the images fix the direction well enough that the scale's relative
# error, ALTIMETER_SIGMA_FACTOR x sin(direction sigma) / |u_z|, stays below ALTIMETER_MAX_SCALE_ERROR. The factor
# covers init.direction_sigma_deg underestimating the real error 2-4x (mapper_config.InitConfig).
ALTIMETER_MAX_SCALE_ERROR = 0.10  # [-]
ALTIMETER_SIGMA_FACTOR = 3.0  # [-]


def altimeter_scale(delta_map: np.ndarray, u_map: np.ndarray, direction_sigma_deg: float) -> float | None:
    """The factor that makes the map's climb between the init keyframes the altimeter's, or None when the altimeter
    cannot fix the scale. `delta_map`: the filter's move between the keyframes (map frame, z up, [m]; its z is the
    altimeter's, precise, its x/y the navdata velocities', which drift and are blind to what the filter mis-models);
    `u_map`: the unit direction of keyframe 2's centre in the map (the images' direction, scaled by the baseline
    length); `direction_sigma_deg`: the images' 1-sigma direction uncertainty (init.direction_sigma_deg).
    The map's climb per metre of baseline is u_z, so the factor is (delta_z / u_z) / |delta|."""
    dz, uz = float(delta_map[2]), float(u_map[2])
    baseline = float(np.linalg.norm(delta_map))
    if abs(dz) < ALTIMETER_MIN_CLIMB_M or dz * uz <= 0.0 or baseline <= 0.0:
        return None
    if abs(uz) < ALTIMETER_MIN_DIRECTION_Z:
        sig = math.radians(direction_sigma_deg) if math.isfinite(direction_sigma_deg) else math.inf
        if not ALTIMETER_SIGMA_FACTOR * math.sin(min(sig, math.pi / 2)) / abs(uz) <= ALTIMETER_MAX_SCALE_ERROR:
            return None
    return (dz / uz) / baseline


def scale_map(m: Map, factor: float) -> None:
    """Scale the map about its origin (keyframe 1's camera centre): keyframe positions and points."""
    for kf in m.keyframes.values():
        kf.T_world_cam = kf.T_world_cam.copy()
        kf.T_world_cam[:3, 3] *= factor
    for p in m.points.values():
        p.p_world = p.p_world * factor
    m.version += 1


def relabel_keyframes(m: Map, mapping: dict[int, int]) -> None:
    """Rename keyframe ids (old -> new) everywhere in the map."""
    kfs = {}
    for old, kf in m.keyframes.items():
        kf.id = mapping.get(old, old)
        kfs[kf.id] = kf
    m.keyframes = kfs
    for p in m.points.values():
        p.source_kf = mapping.get(p.source_kf, p.source_kf)
        p.observations = {mapping.get(k, k): uv for k, uv in p.observations.items()}
    m._next_kf = max([m._next_kf, *[k + 1 for k in kfs]])


class MapperCore:
    def __init__(
        self, camera: Camera, mapper_config: MapperConfig | None = None, init_config: InitConfig | None = None
    ):
        self.camera = camera
        self.mapper_config = mapper_config
        self.map = Map()
        self.mapper: Mapper | None = None
        self.initialiser = Initialiser(init_config)
        self._init1: KeyframeCandidate | None = None
        self.stats = MapperStats()
        self._reset_counter = 0
        self.map_uuid = ""  # names the current map (checkpoint.py); "" while there is none

    def resume(self, ckpt: Checkpoint) -> None:
        """Take a predecessor's checkpointed map (its reset counter too: the next initialisation counts on)."""
        self.map = ckpt.map
        self._reset_counter = max(self._reset_counter, ckpt.map.reset_counter)
        self.map_uuid = ckpt.map_uuid if ckpt.map.keyframes else ""
        self.mapper = Mapper(self.map, self.mapper_config) if self.map.keyframes else None
        if self.mapper is not None:
            self.mapper.mark_adjusted()  # the next change, not the restart, calls for a global solve
        self._init1 = None
        self.initialiser.reset()

    def snapshot(self, t_ns: int, message: str = "") -> MapUpdate | None:
        """The current map as a "snapshot" update (None without a map)."""
        return self._update(t_ns, "snapshot", message) if self.mapper is not None else None

    def _image(self, c: KeyframeCandidate) -> np.ndarray:
        if (c.width, c.height) != (self.camera.width, self.camera.height):
            raise ValueError(f"candidate {c.width}x{c.height} does not match the camera {self.camera.width}x"
                             f"{self.camera.height}")  # fmt: skip
        return np.frombuffer(c.image_gray, np.uint8).reshape(c.height, c.width).copy()

    def _update(self, t_ns: int, event: str, message: str = "") -> MapUpdate:
        up = map_to_update(self.map, t_ns)
        return MapUpdate(**{**{f: getattr(up, f) for f in up.__struct_fields__}, "event": event, "message": message})

    def on_candidate(self, c: KeyframeCandidate) -> MapUpdate | None:
        self.stats.candidates += 1
        t0 = time.perf_counter()
        try:
            return self._on_candidate(c)
        finally:
            self.stats.last_ms = (time.perf_counter() - t0) * 1e3

    def _on_candidate(self, c: KeyframeCandidate) -> MapUpdate | None:
        image = self._image(c)
        if c.reason == "trail":  # a frame between the init keyframes: follow keyframe 1's corners into it
            if self._init1 is not None and self.initialiser.started:
                self.stats.trail_frames += 1
                alive = self.initialiser.add_frame(image)
                if self.stats.trail_frames % 30 == 0:
                    log.info("initialisation: %d trails alive after %d frames", alive, self.stats.trail_frames)
            return None
        if c.reason == "init1":
            self.stats.trail_frames = 0
            had_map = bool(self.map.keyframes)
            self._reset_counter += 1
            self.map = Map(reset_counter=self._reset_counter)
            self.mapper = None
            self.map_uuid = ""
            self._init1 = c
            R = pose_matrix(c.T_map_cam)[:3, :3]
            n = self.initialiser.start(image, self.camera, R, frame_number=c.frame_number, t_sample_ns=c.t_sample_ns)
            log.info("initialisation: keyframe 1 (%d corners)%s", n, ", old map dropped" if had_map else "")
            return self._update(c.t_sample_ns, "reset") if had_map else None
        if c.reason == "init2":
            first = self._init1
            self._init1 = None
            if first is None or not self.initialiser.started:
                self.stats.init_failures += 1
                return self._update(c.t_sample_ns, "init_failed", "second keyframe without a first: start over")
            delta = pose_matrix(c.T_map_cam)[:3, 3]  # the move between the keyframes, map frame [m]
            baseline = float(np.linalg.norm(delta))
            # The filter's direction of that move, in keyframe 1's camera frame: the initialiser rejects (or
            # re-chooses) an image solution more than InitConfig.max_prior_angle_deg away from it.
            R_world_cam1 = pose_matrix(first.T_map_cam)[:3, :3]
            prior = R_world_cam1.T @ delta / baseline if baseline > 0 else None
            # The navdata attitude's rotation between the keyframes (x2 = R x1 + t): the initialiser estimates the
            # translation with it known (a far scene's five-point solutions are unreliable).
            R_cam2_cam1 = pose_matrix(c.T_map_cam)[:3, :3].T @ R_world_cam1
            res = self.initialiser.finish(image, self.camera, baseline, motion_prior_cam1=prior,
                                          rotation_prior_cam2_cam1=R_cam2_cam1,
                                          frame_number=c.frame_number, t_sample_ns=c.t_sample_ns)  # fmt: skip
            self.initialiser.reset()
            if not res.ok or res.map is None:
                self.stats.init_failures += 1
                self.stats.last_message = res.reason
                log.warning("initialisation failed: %s", res.reason)
                return self._update(c.t_sample_ns, "init_failed", res.reason)
            m = res.map
            ids = sorted(m.keyframes)
            how = "the baseline length"
            u = m.keyframes[ids[1]].centre / max(float(np.linalg.norm(m.keyframes[ids[1]].centre)), 1e-12)
            # The altimeter's climb over the climb the map sees per metre of baseline: the scale from the precise
            # sensor alone (tum_ardrone weighs z x3 for the same reason).
            factor = altimeter_scale(delta, u, res.direction_sigma_deg)
            if factor is None and res.prior_overruled:
                # The images overruled the filter's direction: its length is no scale either.
                why = (f"the images' direction overruled the filter's move ({res.reason or 'no agreeing solution'}) "
                       f"but the altimeter's climb {delta[2] * 100:+.1f} cm cannot fix the scale (map climb "
                       f"{u[2]:+.2f} per metre): climb more between the keyframes")  # fmt: skip
                self.stats.init_failures += 1
                self.stats.last_message = why
                log.warning("initialisation failed: %s", why)
                return self._update(c.t_sample_ns, "init_failed", why)
            if factor is not None:
                scale_map(m, factor)
                how = f"the altimeter's {delta[2] * 100:+.1f} cm ({(factor - 1) * 100:+.0f} % vs the baseline length)"
                baseline *= factor
            if res.prior_overruled:
                how += f"; the images overruled the filter's direction, {res.prior_angle_deg:.0f} deg off"
            relabel_keyframes(m, {ids[0]: first.keyframe_id, ids[1]: c.keyframe_id})
            m.reset_counter = self._reset_counter
            m.scale_metric = True
            m.version = max(m.version, 1)
            self.map = m
            self.mapper = Mapper(m, self.mapper_config)
            self.map_uuid = uuid.uuid4().hex
            self.stats.inits += 1
            msg = (f"{len(m.points)} points from {res.n_inliers} inliers, baseline {baseline * 100:.1f} cm (scale from "
                   f"{how}), parallax {res.median_parallax_deg:.1f} deg")  # fmt: skip
            if math.isfinite(res.rotation_change_deg):
                msg += f", rotation {res.rotation_change_deg:.2f} deg from the attitude's"
            self.stats.last_message = msg
            log.info("map initialised: %s", msg)
            return self._update(c.t_sample_ns, "init", msg)
        if self.mapper is None:
            log.info("keyframe candidate %d without a map: ignored", c.keyframe_id)
            return None
        kf = build_keyframe(c.keyframe_id, image, pose_matrix(c.T_map_cam), self.camera,
                            frame_number=c.frame_number, t_sample_ns=c.t_sample_ns)  # fmt: skip
        uv = np.asarray(c.measured_uv, dtype=np.float64).reshape(-1, 2)
        measured = {pid: uv[i] for i, pid in enumerate(c.measured_ids) if pid in self.map.points}
        rep = self.mapper.add_keyframe(kf, measured)
        self.stats.keyframes_added += 1
        self.stats.keyframes_culled += len(rep.culled_keyframes)
        msg = (f"keyframes {rep.culled_keyframes} culled (redundant), {rep.culled_points} points with them"
               if rep.culled_keyframes else "")  # fmt: skip
        return self._update(c.t_sample_ns, "keyframe", msg)

    def on_stats(self, s: PointStats) -> MapUpdate | None:
        """Add the tracker's counts to the map and cull bad points; a "cull" snapshot if any were removed."""
        if self.mapper is None or s.reset_counter != self.map.reset_counter:
            self.stats.stats_ignored += 1
            return None
        self.stats.stats_reports += 1
        self.mapper.add_tracker_stats(s.point_ids, s.found, s.attempted)
        n = self.mapper.cull_tracker_outliers()
        if not n:
            return None
        self.stats.points_culled += n
        log.info("culled %d points the tracker keeps failing to find (%d left)", n, len(self.map.points))
        return self._update(s.t_sample_ns, "cull", f"{n} points culled from the tracker's statistics")

    def idle(self, should_abort: object) -> MapUpdate | None:
        """Global bundle adjustment/culling while idle; a snapshot when the map changed."""
        if self.mapper is None:
            return None
        v = self.map.version
        self.mapper.run_idle(should_abort)  # type: ignore[arg-type]
        self.stats.idle_runs += 1
        if self.map.version == v:
            return None
        return self._update(time.time_ns(), "bundle")
