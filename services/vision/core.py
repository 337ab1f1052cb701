"""The tracker process's core, without the bus: frames in, `vision/pose` and keyframe candidates out.

`TrackerCore` owns the tracker, its mirror of the mapper's map and the images of the keyframes it sent, and the
paper's map initialisation as a small state machine driven by `ops/keyframe`:

- no map: the first request takes keyframe 1 (`reason="init1"`) and remembers the gravity direction (navdata roll
  and pitch through the camera mount; the map's yaw is 0 at keyframe 1) and the filter's position — each at the
  image's exposure, from short histories of the navdata and the fusion states (sample_history.py), not the newest;
- the drone moves a known baseline (the operator, or the control's init maneuver: 10 cm to the right);
- the second request takes keyframe 2 (`reason="init2"`): its `T_map_cam` carries the baseline — the filter's
  displacement between the two keyframes when the fusion state is there and moved more than `min_baseline_m`,
  else the configured `default_baseline_m` — and the mapper initialises the map from the two images (five-point
  essential matrix, triangulation, the baseline fixes the scale). The request's reply waits for the mapper's
  answer (`MapUpdate.event` "init" or "init_failed" with the reason); a failed initialisation starts over;
- with a map, every frame is tracked; a keyframe candidate goes to the mapper when the tracker wants one and the
  previous candidate has arrived in the map (one in flight), and on request.
- every tracked frame's roll/pitch goes, with navdata's at its exposure, to the frozen-picture detector (freeze.py):
  while the picture stands still although navdata says the drone turned (a stalled camera), the frame's pose is
  reported `lost` (with the stale pose; the reason in the log and `stats.last_error`) and no keyframe is taken;
- the points each tracked frame (not a lost one: it searched from a wrong pose) searched and found are counted;
  `point_stats()` hands the counts gathered since its previous call to the mapper (`vision/stats`; the service calls
  it every `TrackerConfig.stats_period_s`), which culls the points the tracker keeps failing to find. A map update
  drops the stored images of keyframes the mapper no longer has (culled, or never added), so the tracker's memory
  stays bounded with the map's.
- `resume(map)`: a restarted tracker process takes its predecessor's map from the checkpoint (checkpoint.py; its
  keyframes built here, with their images): the mirror, the store and the reset counter, and tracks from the next
  frame (state `tracking`; the first prior is the fusion state in this map, which fusion kept across the restart).

Thread-safety: none here; the service calls it from one worker thread (and the ops handler under its lock).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Literal

import msgspec
import numpy as np
import numpy.typing as npt

from dronestab.rotations import rot_z, rotation_world_body
from dronestab.tunables import check_tunables, tunable
from schemas.fusion_state import FusionState
from schemas.keyframe import KeyframeCandidate
from schemas.map_update import MapUpdate
from schemas.navdata import Navdata
from schemas.point_stats import PointStats
from schemas.vision_pose import VisionPose
from services.vision.camera import R_BODY_CAM_ARDRONE2
from services.vision.config import TrackerConfig
from services.vision.freeze import FreezeDetector, roll_pitch_of
from services.vision.map import Camera, Keyframe, Map
from services.vision.mapsync import apply_update, map_to_update, pose_msg
from services.vision.sample_history import SampleHistory
from services.vision.se3 import make_pose
from services.vision.tracker import Tracker, TrackResult

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class InitProcedure:
    """Tunables of the two-keyframe initialisation (units in the names; ranges checked as every config's)."""

    default_baseline_m: float = tunable(0.10, "m", 0.02, 1.0)
    """[m] 0.02–1. The paper's sideways move, used when the filter cannot measure it."""
    min_baseline_m: float = tunable(0.03, "m", 0.005, 0.5)
    """[m] 0.005–0.5. A filter displacement below this is not trusted as the baseline."""
    max_candidate_wait_s: float = tunable(3.0, "s", 0.5, 30.0)
    """[s] 0.5–30. A keyframe candidate not in the map after this is given up."""
    trail_every_frames: int = tunable(3, "frames", 1, 30)
    """[frames] 1–30. Between the init keyframes, every n-th frame goes to the mapper."""
    attitude_half_window_ms: float = tunable(50.0, "ms", 0.0, 200.0)
    """[ms] 0–200. An init keyframe's attitude is the mean navdata roll/pitch within ± this of the image's exposure
    (0: interpolated between the two samples around it). Measured on the bus (gymnasium, 7 inits, the relative
    rotation against truth, mean): interpolated 0.27 deg, ±10 ms 0.24, ±25 ms 0.26, ±50 ms 0.23; the newest
    navdata (before 2026-12) 0.35. With this in the service: 0.14–0.39 deg (7 other inits, RMS 0.26)."""
    history_span_s: float = tunable(3.0, "s", 0.5, 30.0)
    """[s] 0.5–30. Navdata and filter states kept to look up an exposure's attitude."""

    def __post_init__(self) -> None:
        check_tunables(self, ValueError)


@dataclass
class KeyframeOutcome:
    """What an `ops/keyframe` request did: ok, a message, the candidate to send, and whether the reply must wait
    for the mapper's initialisation answer."""

    ok: bool
    message: str
    candidate: KeyframeCandidate | None = None
    wait_for_init: bool = False


@dataclass
class _Frame:
    image: Image
    t_sample_ns: int
    frame_number: int


@dataclass
class CoreStats:
    frames: int = 0
    tracked: int = 0
    lost: int = 0
    relocalised: int = 0
    candidates: int = 0
    map_updates: int = 0
    init_failures: int = 0
    dropped_points: int = 0
    fusion_priors: int = 0  # frames tracked from a fusion prior
    keyframes_disagreeing: int = 0  # keyframe candidates withheld: the tracked pose disagreed with the filter
    frozen: int = 0  # tracked frames reported lost: the picture stood still while navdata turned (freeze.py)
    freezes: int = 0  # times a frozen picture was detected
    last_error: str = ""
    stage_ms: dict[str, list[float]] = field(default_factory=dict)


class TrackerCore:
    """See the module docstring. `tracker_config` is a `TrackerConfig` (None: its defaults)."""

    def __init__(
        self, camera: Camera, tracker_config: TrackerConfig | None = None, init: InitProcedure | None = None
    ) -> None:
        self.camera = camera
        self.init_cfg = init or InitProcedure()
        self.map = Map()
        self.tracker = Tracker(self.map, camera, tracker_config)
        self.store: dict[int, Keyframe] = {}  # keyframes this tracker made, with their pyramids
        self.stats = CoreStats()
        self.state: Literal["no_map", "init1", "waiting_init", "tracking"] = "no_map"
        self.init_result: tuple[bool, str] | None = None  # the mapper's answer to the last init2
        self._nav: Navdata | None = None
        self._fusion: FusionState | None = None
        # Navdata (roll, pitch) and filter (x, y, z, yaw) by sample time: the init keyframes take them at the image's
        # exposure, not the newest (sample_history.py says why).
        self._nav_history = SampleHistory(2, self.init_cfg.history_span_s)
        self._fusion_history = SampleHistory(4, self.init_cfg.history_span_s, angle_columns=(3,))
        self._frame: _Frame | None = None
        self._p1: FloatArray | None = None  # filter position at keyframe 1 [m]
        self._yaw1 = 0.0  # filter yaw at keyframe 1 [rad]: the map's yaw 0
        self._R1: FloatArray | None = None  # R_world_cam of keyframe 1
        self._init1_id = 0
        self._since_trail = 0
        self._next_kf_id = 0
        self._in_flight: tuple[int, float] | None = None  # (candidate id, monotonic time sent)
        self._last_pose: TrackResult | None = None
        cfg = self.tracker.config
        self.freeze = FreezeDetector.from_config(cfg) if cfg.freeze_detection else None
        self._freeze_map = self.map.reset_counter  # the map the freeze window's poses are in
        # Point statistics since the last report: searched / found ids per tracked frame, and on which map.
        self._stat_attempted: list[npt.NDArray[np.int64]] = []
        self._stat_found: list[npt.NDArray[np.int64]] = []
        self._stat_reset = 0
        self._stat_since_ns: int | None = None

    # --- inputs ---------------------------------------------------------------------------------------------------
    def on_navdata(self, nav: Navdata) -> None:
        """Every navdata message, in arrival order (the newest is also kept whole)."""
        self._nav = nav
        self._nav_history.add(nav.t_sample_ns, (nav.roll, nav.pitch))

    def on_fusion(self, st: FusionState) -> None:
        """Every fusion state, in arrival order (the newest drives the tracker's prior)."""
        self._fusion = st
        s = st.state
        self._fusion_history.add(st.t_sample_ns, (s.x, s.y, s.z, s.yaw))

    def on_map(self, update: MapUpdate) -> None:
        """Apply a mapper snapshot (any event); init answers end the `waiting_init` state."""
        self.stats.map_updates += 1
        if update.event == "init_failed":
            self.stats.init_failures += 1
            self.init_result = (False, update.message or "initialisation failed")
            self.stats.last_error = self.init_result[1]
            self.state = "no_map"
            self._drop_init_keyframes()
            return
        self.stats.dropped_points += apply_update(self.map, update, self.store)
        if update.keyframe_ids:
            # Candidates reach the mapper in id order: one older than its newest keyframe that is not in the map
            # never will be (culled, or rejected). Newer ones may still be in flight.
            newest = max(update.keyframe_ids)
            for kid in [k for k in self.store if k < newest and k not in self.map.keyframes]:
                del self.store[kid]
        if self._in_flight is not None and self._in_flight[0] in self.map.keyframes:
            self._in_flight = None
        if update.event == "init" and self.state == "waiting_init":
            self.init_result = (True, f"map initialised: {len(self.map.points)} points, {len(self.map.keyframes)} "
                                      f"keyframes")  # fmt: skip
            self.state = "tracking"
            self._in_flight = None
        elif update.event == "reset":
            self.state = "no_map"

    def resume(self, m: Map, t_ns: int) -> None:
        """Start from a checkpointed map whose keyframes this tracker built (`tracker.make_keyframe`): the store
        holds them, the mirror is rebuilt from the map's snapshot; tracking from the next frame if it has points."""
        self.store = dict(m.keyframes)
        self.map.reset_counter = m.reset_counter
        self.stats.dropped_points += apply_update(self.map, map_to_update(m, t_ns), self.store)
        self._next_kf_id = max([self._next_kf_id, m._next_kf, *[k + 1 for k in self.store]])
        self.tracker.reset()
        self._in_flight = None
        self.state = "tracking" if self.map.keyframes and self.map.points else "no_map"

    def _drop_init_keyframes(self) -> None:
        for kid in list(self.store):
            if kid not in self.map.keyframes:
                del self.store[kid]

    # --- frames ---------------------------------------------------------------------------------------------------
    def on_frame(
        self, image: Image, t_sample_ns: int, frame_number: int = 0
    ) -> tuple[VisionPose, KeyframeCandidate | None]:
        """Track one frame (when a map exists) and return its `vision/pose` and maybe a keyframe candidate."""
        self.stats.frames += 1
        self._frame = _Frame(image, t_sample_ns, frame_number)
        if self.state == "init1":
            # Between the two initialisation keyframes the mapper follows the corners of keyframe 1 through the
            # frames (PTAM's trails): the move can take many seconds (wind, a slow goto), too far for one LK step.
            self._since_trail += 1
            if self._since_trail >= self.init_cfg.trail_every_frames:
                self._since_trail = 0
                h, w = image.shape
                trail = KeyframeCandidate(
                    t_sample_ns=t_sample_ns,
                    keyframe_id=self._init1_id,
                    frame_number=frame_number,
                    width=w,
                    height=h,
                    image_gray=np.ascontiguousarray(image).tobytes(),
                    reason="trail",
                )
                return self._lost_pose(t_sample_ns, frame_number), trail
        if self.state != "tracking" or not self.map.points:
            return self._lost_pose(t_sample_ns, frame_number), None
        prior = self.fusion_prior(t_sample_ns)
        res = self.tracker.track(image, t_sample_ns, frame_number, prior_T_world_cam=prior)
        if prior is not None:
            self.stats.fusion_priors += 1
        if res.quality != "lost":  # a lost frame searched from a wrong pose: its misses say nothing of the points
            self._count(res, t_sample_ns)
        for k, v in res.timings.items():
            self.stats.stage_ms.setdefault(k, []).append(v)
        if res.quality == "lost":
            self.stats.lost += 1
        else:
            self.stats.tracked += 1
        if res.relocalised:
            self.stats.relocalised += 1
        frozen = self._frozen(res, t_sample_ns)
        candidate = None
        if self._in_flight is not None and time.monotonic() - self._in_flight[1] > self.init_cfg.max_candidate_wait_s:
            log.warning("keyframe candidate %d never reached the map: giving up on it", self._in_flight[0])
            self.store.pop(self._in_flight[0], None)
            self._in_flight = None
        if res.keyframe_wanted and self._in_flight is None and not frozen:
            if self._agrees_with_filter(res.T_world_cam, prior):
                candidate = self._candidate(res.T_world_cam, "auto", res)
            else:
                self.stats.keyframes_disagreeing += 1
        self._last_pose = res
        pose = self._pose(res, t_sample_ns, frame_number)
        if frozen:  # a lost report with the (stale) pose: fusion holds on navdata (the reason is in the log)
            pose = msgspec.structs.replace(pose, quality="lost")
        return pose, candidate

    def _frozen(self, res: TrackResult, t_ns: int) -> bool:
        """Feed the frozen-picture detector (freeze.py) this frame's roll/pitch and navdata's at its exposure; True
        while it says the picture is frozen."""
        det = self.freeze
        if det is None:
            return False
        if self._freeze_map != self.map.reset_counter:
            det.reset()
            self._freeze_map = self.map.reset_counter
        if res.quality == "lost":
            return det.frozen
        half_ns = int(self.tracker.config.freeze_attitude_half_window_ms * 1e6)
        nav = self._nav_history.at(t_ns, half_ns)
        vis = roll_pitch_of(res.T_world_cam[:3, :3] @ R_BODY_CAM_ARDRONE2.T)
        check = det.update(t_ns, vis, None if nav is None else (float(nav[0]), float(nav[1])))
        if check.changed and check.frozen:
            self.stats.freezes += 1
            self.stats.last_error = "frozen picture: " + check.describe()
            log.warning("vision: the picture is frozen, reporting lost: %s", check.describe())
        elif check.changed:
            log.warning("vision: the picture moves again (%s): tracking resumes", check.describe())
        if check.frozen:
            self.stats.frozen += 1
        return check.frozen

    def _count(self, res: TrackResult, t_sample_ns: int) -> None:
        if self._stat_reset != self.map.reset_counter:  # counts of an older map are worthless
            self._stat_attempted.clear()
            self._stat_found.clear()
            self._stat_reset = self.map.reset_counter
        if self._stat_since_ns is None:
            self._stat_since_ns = t_sample_ns
        self._stat_attempted.append(res.attempted_ids)
        self._stat_found.append(res.found.ids)

    def point_stats(self, t_ns: int) -> PointStats | None:
        """The per-point found/attempted counts of the frames tracked since the previous call (None: none tracked
        on this map); the counts start again from zero."""
        att, fnd = self._stat_attempted, self._stat_found
        since = self._stat_since_ns
        self._stat_attempted, self._stat_found, self._stat_since_ns = [], [], None
        if not att or self._stat_reset != self.map.reset_counter:
            return None
        ids, n_att = np.unique(np.concatenate(att), return_counts=True)
        f_ids, n_f = np.unique(np.concatenate(fnd), return_counts=True)
        n_found = np.zeros(len(ids), np.int64)
        pos = np.searchsorted(ids, f_ids)
        ok = (pos < len(ids)) & (ids[np.minimum(pos, len(ids) - 1)] == f_ids)  # found implies attempted
        n_found[pos[ok]] = n_f[ok]
        period = max(0.0, (t_ns - since) * 1e-9) if since is not None else 0.0
        return PointStats(t_sample_ns=t_ns, reset_counter=self.map.reset_counter, map_version=self.map.version,
                          period_s=period, frames=len(att), point_ids=ids.tolist(),
                          found=np.minimum(n_found, n_att).tolist(), attempted=n_att.tolist())  # fmt: skip

    def fusion_prior(self, t_sample_ns: int) -> FloatArray | None:
        """T_world_cam (the map's "world") at the frame's sample time from the fusion state in this map
        (`FusionState.T_map_cam`, extrapolated with its velocity and yaw rate — the map is gravity-aligned, so
        yaw is a turn about the map's z), or None: no fusion state in this map, or one too far away in time."""
        st = self._fusion
        max_age = self.tracker.config.fusion_prior_max_age_s
        if st is None or max_age <= 0.0 or not st.T_map_cam or st.map_reset_counter != self.map.reset_counter:
            return None
        dt = (t_sample_ns - st.t_sample_ns) * 1e-9
        if abs(dt) > max_age:
            return None
        T = np.array(st.T_map_cam, dtype=np.float64).reshape(4, 4)
        T[:3, 3] += np.asarray(st.v_map_cam, dtype=np.float64) * dt
        T[:3, :3] = rot_z(st.state.yaw_rate * dt) @ T[:3, :3]
        return T

    def _agrees_with_filter(self, T_world_cam: FloatArray, prior: FloatArray | None) -> bool:
        """A keyframe candidate needs the filter's agreement (issue 6): while the filter fuses vision, the tracked
        camera centre must lie within `keyframe_filter_agreement_m` of the fusion prior (through the map scale).
        Without a prior or while the filter runs on navdata alone there is nothing to agree with: True."""
        st = self._fusion
        if prior is None or st is None or not st.vision_used:
            return True
        d_m = float(np.linalg.norm(T_world_cam[:3, 3] - prior[:3, 3])) * st.map_scale
        return d_m <= self.tracker.config.keyframe_filter_agreement_m

    def _lost_pose(self, t_ns: int, frame_number: int) -> VisionPose:
        scale: Literal["none", "initialising"] = "initialising" if self.state in ("init1", "waiting_init") else "none"
        return VisionPose(t_sample_ns=t_ns, frame_number=frame_number, quality="lost", scale_status=scale,
                          reset_counter=self.map.reset_counter, map_version=self.map.version)  # fmt: skip

    def _pose(self, res: TrackResult, t_ns: int, frame_number: int) -> VisionPose:
        tracked: list[float] = []
        found = res.found
        if found is not None and len(found.uv):
            arr = np.column_stack([found.uv, found.level.astype(np.float64), found.inlier.astype(np.float64)])
            tracked = [float(v) for v in arr.ravel()]
        cov = np.asarray(res.covariance, dtype=np.float64).reshape(36)
        if not np.all(np.isfinite(cov)):
            cov = np.diag([1.0, 1.0, 1.0, 0.1, 0.1, 0.1]).reshape(36)
        return VisionPose(
            t_sample_ns=t_ns,
            frame_number=frame_number,
            T_map_cam=pose_msg(res.T_world_cam),
            covariance=[float(v) for v in cov],
            quality=res.quality,
            inliers=int(res.inliers),
            attempted=int(res.attempted),
            scale_status="metric" if self.state == "tracking" else "none",
            relocalised=bool(res.relocalised),
            reset_counter=self.map.reset_counter,
            tracked=tracked,
            map_version=self.map.version,
            timings_ms={k: float(v) for k, v in res.timings.items()},
        )

    # --- keyframes ------------------------------------------------------------------------------------------------
    def _candidate(
        self, T_world_cam: FloatArray, reason: str, res: TrackResult | None = None
    ) -> KeyframeCandidate | None:
        f = self._frame
        if f is None:
            return None
        kid = max([self._next_kf_id, self.map._next_kf, *[k + 1 for k in self.store]])
        self._next_kf_id = kid + 1
        kf = self.tracker.make_keyframe(kid, f.image, T_world_cam, t_sample_ns=f.t_sample_ns,
                                        frame_number=f.frame_number)  # fmt: skip
        self.store[kid] = kf
        self._in_flight = (kid, time.monotonic())
        self.stats.candidates += 1
        h, w = f.image.shape
        ids: list[int] = []
        uv: list[float] = []
        if res is not None and len(res.found.ids):
            ok = res.found.inlier
            ids = [int(i) for i in res.found.ids[ok]]
            uv = [float(v) for v in res.found.uv[ok].ravel()]
        return KeyframeCandidate(
            t_sample_ns=f.t_sample_ns,
            keyframe_id=kid,
            frame_number=f.frame_number,
            T_map_cam=pose_msg(T_world_cam),
            width=w,
            height=h,
            image_gray=np.ascontiguousarray(f.image).tobytes(),
            map_version=self.map.version,
            reason=reason,
            measured_ids=ids,
            measured_uv=uv,
        )

    def gravity_rotation(self, t_ns: int | None = None) -> FloatArray:
        """R_world_cam with yaw 0: the navdata roll/pitch at `t_ns` (an image's exposure; None: the newest) through
        the camera mount (identity mount if no navdata has arrived)."""
        roll, pitch = self.attitude_at(t_ns)
        R: FloatArray = rotation_world_body(roll, pitch, 0.0) @ R_BODY_CAM_ARDRONE2
        return R

    def attitude_at(self, t_ns: int | None) -> tuple[float, float]:
        """Navdata (roll, pitch) [rad] at `t_ns`: the mean within +-`InitProcedure.attitude_half_window_ms`, from
        the history; the newest navdata when `t_ns` is None or outside the history; 0 without navdata."""
        if t_ns is not None:
            v = self._nav_history.at(t_ns, int(self.init_cfg.attitude_half_window_ms * 1e6))
            if v is not None:
                return float(v[0]), float(v[1])
            if self._nav is not None:
                log.warning("no navdata around the frame's exposure (%.0f ms from the newest): the newest is used",
                            (t_ns - self._nav.t_sample_ns) * 1e-6)  # fmt: skip
        if self._nav is None:
            return 0.0, 0.0
        return self._nav.roll, self._nav.pitch

    def filter_at(self, t_ns: int | None) -> tuple[FloatArray, float] | None:
        """The filter's position [m] and yaw [rad] at `t_ns` (interpolated in its history; the newest state when
        `t_ns` is None or outside it), or None without a fusion state."""
        if t_ns is not None:
            v = self._fusion_history.at(t_ns)
            if v is not None:
                return v[:3].copy(), float(v[3])
        st = self._fusion
        if st is None:
            return None
        return np.array([st.state.x, st.state.y, st.state.z]), st.state.yaw

    def request_keyframe(self, restart: bool = False) -> KeyframeOutcome:
        """`ops/keyframe`: step the initialisation, or add a keyframe to an existing map. `restart` (the first
        keyframe of the control's init manoeuvre): an unfinished initialisation (its first keyframe taken, no second)
        is dropped and this frame is its first keyframe again."""
        if self._frame is None:
            return KeyframeOutcome(False, "no video frame has arrived yet")
        if self.state == "waiting_init":
            return KeyframeOutcome(False, "the map is being initialised: wait for it")
        if restart and self.state == "init1":
            log.info("an unfinished initialisation dropped: its first keyframe is taken again")
            self.state = "no_map"
        # The keyframe's attitude and filter state at the image's exposure (sample_history.py: not the newest).
        t_exposure = self._frame.t_sample_ns
        filt = self.filter_at(t_exposure)
        if self.state in ("no_map",):
            self.store.clear()
            R = self.gravity_rotation(t_exposure)
            c = self._candidate(make_pose(R, np.zeros(3)), "init1")
            assert c is not None
            self._in_flight = None
            self._R1 = R
            self._init1_id = c.keyframe_id
            self._since_trail = 0
            self._p1 = filt[0] if filt is not None else None
            self._yaw1 = filt[1] if filt is not None else 0.0
            self.state = "init1"
            self.init_result = None
            return KeyframeOutcome(True, "first keyframe taken: move the drone ~10 cm to the right, then request the "
                                         "second keyframe", c)  # fmt: skip
        if self.state == "init1":
            R1 = self._R1 if self._R1 is not None else self.gravity_rotation()
            p2 = filt[0] if filt is not None else None
            baseline = self.init_cfg.default_baseline_m
            how = "the configured baseline"
            t = R1 @ np.array([baseline, 0.0, 0.0])  # camera x = right: the paper's sideways move
            if self._p1 is not None and p2 is not None:
                d = p2 - self._p1
                if float(np.linalg.norm(d)) >= self.init_cfg.min_baseline_m:
                    # The filter's displacement, turned from its world frame into the map's (yaw 0 at keyframe 1);
                    # its z is the altimeter's, which the mapper uses to fix the scale when the move climbed.
                    t = rot_z(-self._yaw1) @ d
                    baseline, how = float(np.linalg.norm(d)), f"the filter's displacement, {d[2] * 100:+.1f} cm up"
            # Its rotation: the navdata attitude at its exposure, with the filter's yaw change since keyframe 1's (the
            # map's yaw is 0 there): the mapper's rotation prior between the keyframes
            # (InitConfig.rotation_prior_sigma_deg).
            dyaw = filt[1] - self._yaw1 if filt is not None else 0.0
            c = self._candidate(make_pose(rot_z(dyaw) @ self.gravity_rotation(t_exposure), t), "init2")
            assert c is not None
            self._in_flight = None
            self.state = "waiting_init"
            return KeyframeOutcome(True, f"second keyframe taken, baseline {baseline * 100:.1f} cm ({how}); "
                                         "initialising", c, wait_for_init=True)  # fmt: skip
        last = self._last_pose
        if last is None or last.quality == "lost":
            return KeyframeOutcome(False, "tracking is lost: no keyframe from this frame")
        if self.freeze is not None and self.freeze.frozen:
            return KeyframeOutcome(False, "the picture is frozen (it stands still while navdata turns): no keyframe")
        c = self._candidate(last.T_world_cam, "request", last)
        return KeyframeOutcome(True, f"keyframe {c.keyframe_id if c else '?'} sent to the mapper", c)

    def median_stage_ms(self) -> dict[str, float]:
        return {k: float(np.median(v[-300:])) for k, v in self.stats.stage_ms.items() if v}


def yaw_of(R: FloatArray) -> float:
    """Heading of a camera's optical axis in the world frame [rad] (for logs)."""
    z = R[:, 2]
    return math.atan2(z[1], z[0])
