"""The joint EKF over the 20-state model (model.py) and the per-measurement fusion logic.

Role: `FusionFilter` owns the mean, the full 20x20 covariance (no decoupled sub-filters: every cross-covariance is
kept, unlike tum_ardrone) and the small discrete state of the fusion logic (vision tracking/lost, re-acquisition,
map alignment, counters). It processes one sample at a time, in sample-time order; buffer.py calls it, rewinds it
to snapshots and replays it. No clock, no bus, one thread.

Measurements (all at their sample time):
- navdata (`process_navdata`), stacked in one update:
  - velocity: the AR.Drone's vx, vy are in the heading frame (rotated by yaw only, not by roll/pitch):
    z = Rz(−ψ)·v_xy + b (b the bias state). σ per sample = σ_v·√((1+ρ)/(1−ρ)), ρ = exp(−Δt/τ_corr): the noise is
    correlated over ~20 ms, so at 200 Hz consecutive samples are not independent. While vision tracks, σ is
    `navdata_velocity_sigma_vision_good_m_s` (honest 0.1 m/s by default; tum_ardrone's √200 ignores it).
  - accelerometer x, y (full-mode navdata only, `navdata_accel`): z = Rz(−ψ)·(d − drag·(v − w)) + b_a, b_a a
    random walk.
    The thrust is along body z, so the horizontal specific force is the drag and the external forces — it measures
    the disturbance (turbulence, a hand) at once, which the position and speed show only after they moved.
  - roll, pitch: z = (φ, θ). In wind (model.py: drag on v − w) a steady tilt without acceleration is the wind w.
  - on the ground (`flying` false) the wind state is reset to 0 with its prior σ: the ground holds the drone, so
    nothing there says what the air does (and the level attitude would otherwise "learn" w = 0 with certainty).
  - yaw: z = ψ + offset (wrapped). An innovation beyond `yaw_jump_threshold_rad` is a jump of the navdata yaw's
    zero (seen ~160° at take-off on real drones): the offset is reset to z − ψ (uncertain again) and the sample
    is not fused.
  - altitude: z = z − floor, only while flying, only when the reading changed or `altitude_hold_max_s` passed
    (the ultrasound is sample-and-hold at 25 Hz). An innovation beyond `altitude_step_reject_m` is a floor step:
    the floor state is re-based so the altitude agrees and the position does not move.
- vision (`process_vision`): the camera pose in the map → the body pose in the world through the map alignment
  (scale s, yaw α, offset o: p_world = s·Rz(α)·p_map + o) and the camera mount. z = (x, y, z, φ, θ, ψ), the 6x6
  covariance carried through the same Jacobian, its position block × α ≥ 1 (`vision_noise_adapt`: α matches the
  recent innovations, vision_noise.py; the tracker's own σ is 2–4× too small in far scenes). Mahalanobis-gated
  (χ² 99 %, 6 dof).
  - the first map ever: the world *is* the map: the pose is re-based on the first pose (reset_counter + 1).
  - a later map (the vision's reset_counter changed): the new map is aligned onto the current estimate (no jump),
    then re-acquired like a lost track.
  - tracking: inside the gate → fused; outside → rejected (counted), except that `vision_inflate_frames`
    consecutive rejected poses that agree with each other inflate the position/velocity covariance (the model
    missed a force, e.g. a push) and are fused. No pose fused for `vision_lost_timeout_s`
    (sample time), or a `lost` report → navdata only (vision_lost), the covariance grows.
  - lost: `reacquire_frames` consecutive poses inside the (grown) gate → fused again; `vision_reset_frames`
    consecutive poses all outside it → the pose is re-based on vision (reset_counter + 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Final, cast

import numpy as np

from dronestab.rotations import rot_z, rotation_world_body, wrap_angle
from services.fusion import model as m
from services.fusion import vision_noise
from services.fusion.config import FusionConfig
from services.fusion.model import Array, Command, ModelParams, ProcessNoise
from services.fusion.resume import FusionNote

N: Final = m.N_STATES
_DIAG: Final = slice(None, None, N + 1)


@dataclass(frozen=True, slots=True)
class NavSample:
    """One navdata packet, project frame, SI (from schemas.navdata.Navdata)."""

    t_ns: int
    flying: bool
    roll: float
    pitch: float
    yaw: float  # arbitrary zero
    altitude: float  # [m] above the floor (0 while landed)
    vx: float  # [m/s] heading frame forward
    vy: float  # [m/s] heading frame left
    vz: float  # [m/s] up (0 on the AR.Drone 2)
    ax: float = math.nan  # [m/s²] accelerometer, body x forward (full mode only; NaN: none)
    ay: float = math.nan  # [m/s²] accelerometer, body y left


@dataclass(frozen=True, slots=True, eq=False)
class VisionSample:
    """One visual pose: the camera in the map frame (map units), from schemas.vision_pose.VisionPose."""

    t_ns: int
    p_map_cam: Array  # (3,) map units
    R_map_cam: Array  # (3, 3) camera → map
    cov: Array  # (6, 6) over x, y, z [map units], rx, ry, rz [rad], rotation error in the map frame
    quality: str  # good | poor | lost
    reset_counter: int


@dataclass
class Counters:
    """What the logic did (replayed with the state, so a rewind never counts twice)."""

    navdata: int = 0
    vision: int = 0
    vision_fused: int = 0
    vision_gated: int = 0
    vision_reacquired: int = 0
    vision_resets: int = 0
    vision_inflations: int = 0
    map_alignments: int = 0
    vision_refused: int = 0  # poses of a map the consistency check refused (consistency.py)
    yaw_jumps: int = 0
    floor_steps: int = 0
    vision_new_map_waits: int = 0  # poses of a new map before its first good one (not taken as the map yet)


@dataclass
class Logic:
    """The fusion logic's discrete state (copied into every snapshot)."""

    t_ns: int = 0  # the filter's time (the last processed sample)
    initialised: bool = False
    ever_vision: bool = False
    tracking: bool = False  # vision is being fused
    last_vision_fused_ns: int = 0
    consistent: int = 0  # consecutive in-gate poses while lost
    rejected: int = 0  # consecutive out-of-gate poses
    rejected_innovation: tuple[float, float, float] | None = None  # position innovation of the last rejected pose
    map_reset_counter: int | None = None
    last_nav_ns: int | None = None
    alt_seen: bool = False  # an altitude reading was used since start
    alt_last: float = -1.0
    alt_last_fused_ns: int = 0
    flying: bool = False
    reset_counter: int = 0  # FusionState.reset_counter: +1 when the state jumps
    resumed: bool = False  # started from a predecessor's note (resume.py), not from nothing
    scale: float = 1.0  # [m per map unit]
    align_yaw: float = 0.0  # [rad] α: map → world yaw
    align_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # [m] o
    counters: Counters = field(default_factory=Counters)
    vision_noise_scale: float = 1.0  # α: the visual position variance × this (vision_noise.py)
    vision_noise_terms: tuple[vision_noise.NisTerm, ...] = ()  # the recent poses' NIS terms it is matched to
    vision_noise_prev: vision_noise.Innovation | None = None  # the last pose's, for the difference statistic

    def copy(self) -> Logic:
        # __dict__ copies (no slots): ~1 µs, against ~13 µs for copy.copy; a snapshot is taken after every sample.
        new = Logic.__new__(Logic)
        new.__dict__ = self.__dict__.copy()
        counters = Counters.__new__(Counters)
        counters.__dict__ = self.counters.__dict__.copy()
        new.counters = counters
        return new


@dataclass(frozen=True, slots=True, eq=False)
class Snapshot:
    """The whole filter at one sample time: restore() returns it exactly there."""

    x: Array
    P: Array
    logic: Logic


_VISION_IDX: Final = [m.PX, m.PY, m.PZ, m.ROLL, m.PITCH, m.YAW]
_VISION_H: Final = np.zeros((6, N))
_VISION_H[range(6), _VISION_IDX] = 1.0


def euler_zyx(R: Array) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of R = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    roll = math.atan2(R[2, 1], R[2, 2])
    pitch = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def camera_mount(cfg: FusionConfig) -> tuple[Array, Array]:
    """(R_body_cam, t_body_cam): camera x right, y down, z forward; as services/sim/drone.py `T_body_cam`."""
    r0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: cam x, y, z in body
    R = rotation_world_body(0.0, cfg.camera_pitch_down_rad, 0.0) @ r0
    return R, np.array([cfg.camera_forward_m, 0.0, cfg.camera_up_m])


def _skew(v: Array) -> Array:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


class FusionFilter:
    """The EKF plus its fusion logic (see module docstring). `commands(t0_ns, t1_ns)` yields the command segments
    [(ta_ns, tb_ns, Command)] covering the interval (buffer.CommandBuffer.segments)."""

    def __init__(self, cfg: FusionConfig, commands: object) -> None:
        self.cfg = cfg
        self.params = ModelParams.from_config(cfg)
        self.noise = ProcessNoise.from_config(cfg)
        self.commands = commands
        self.x: Array = np.zeros(N)
        self.P: Array = np.eye(N)
        self.logic = Logic(scale=cfg.scale_initial_m_per_unit)
        self._F: Array = np.eye(N)
        self._q_cache: dict[int, Array] = {}
        self._R_bc, self._t_bc = camera_mount(cfg)
        self._step_max_ns = round(cfg.predict_step_max_s * 1e9)
        self._timeout_ns = round(cfg.vision_lost_timeout_s * 1e9)
        self._alt_hold_ns = round(cfg.altitude_hold_max_s * 1e9)
        self.last_innovation: dict[str, float] = {}
        # a predecessor's note: an uninitialised filter's first navdata resumes from it (not part of a snapshot)
        self.pending_resume: FusionNote | None = None
        # reset_counters of visual maps refused by the consistency check (core.py owns it; not part of a
        # snapshot, so a replay after a rewind refuses them too)
        self.refused_maps: set[int] = set()

    # --- snapshots ------------------------------------------------------------------------------------------
    def snapshot(self) -> Snapshot:
        return Snapshot(self.x.copy(), self.P.copy(), self.logic.copy())

    def restore(self, snap: Snapshot) -> None:
        self.x = snap.x.copy()
        self.P = snap.P.copy()
        self.logic = snap.logic.copy()

    # --- prediction -----------------------------------------------------------------------------------------
    def _q(self, dt_ns: int) -> Array:
        q = self._q_cache.get(dt_ns)
        if q is None:
            if len(self._q_cache) > 256:
                self._q_cache.clear()
            q = self._q_cache[dt_ns] = self.noise.diagonal(dt_ns * 1e-9)
        return q

    def predict_to(self, t_ns: int) -> None:
        """Propagate mean and covariance from the filter's time to t_ns (sub-steps ≤ predict_step_max_s, split
        where the command in force changes)."""
        t0 = self.logic.t_ns
        if t_ns <= t0:
            return
        F = self._F
        for ta, tb, cmd in self.commands.segments(t0, t_ns):  # type: ignore[attr-defined]
            span = tb - ta
            n = -(-span // self._step_max_ns)
            for i in range(n):
                dt_ns = (span * (i + 1)) // n - (span * i) // n
                self.x = m.step(self.x, cmd, dt_ns * 1e-9, self.params, F)
                P = F @ self.P @ F.T
                P.flat[_DIAG] += self._q(dt_ns)
                self.P = P
        self.logic.t_ns = t_ns

    # --- the generic update -----------------------------------------------------------------------------------
    def _innovation(
        self, z: Array, h: Array, H: Array, R: Array, wrap_rows: tuple[int, ...]
    ) -> tuple[Array, Array, Array]:
        """(y, S, PHt) of a measurement; R is a vector (diagonal) or a matrix."""
        y = z - h
        for i in wrap_rows:
            y[i] = wrap_angle(y[i])
        PHt = self.P @ H.T
        S = H @ PHt
        if R.ndim == 1:
            S.flat[:: S.shape[0] + 1] += R
        else:
            S += R
        return y, S, PHt

    def _apply(self, y: Array, S_inv: Array, PHt: Array) -> None:
        K = PHt @ S_inv
        self.x = self.x + K @ y
        P = self.P - K @ PHt.T
        self.P = 0.5 * (P + P.T)
        self.x[m.YAW] = wrap_angle(self.x[m.YAW])
        self.x[m.YAW_OFFSET] = wrap_angle(self.x[m.YAW_OFFSET])

    # --- navdata ----------------------------------------------------------------------------------------------
    def _initialise(self, s: NavSample) -> None:
        cfg = self.cfg
        x = np.zeros(N)
        x[m.PZ] = s.altitude if s.flying else 0.0
        x[m.VX], x[m.VY] = s.vx, s.vy  # world yaw 0 at start: heading frame = world
        x[m.ROLL], x[m.PITCH] = s.roll, s.pitch
        x[m.YAW_OFFSET] = wrap_angle(s.yaw)
        var = np.zeros(N)
        var[[m.PX, m.PY, m.PZ]] = cfg.initial_position_sigma_m**2
        var[[m.VX, m.VY, m.VZ]] = cfg.initial_velocity_sigma_m_s**2
        var[[m.ROLL, m.PITCH]] = cfg.initial_attitude_sigma_rad**2
        var[m.YAW] = (0.1 * math.pi / 180.0) ** 2  # the world's yaw zero is the start heading
        var[m.YAW_RATE] = 0.1**2
        var[m.YAW_OFFSET] = cfg.navdata_yaw_sigma_rad**2
        var[m.FLOOR] = cfg.altitude_sigma_m**2
        var[[m.DX, m.DY]] = self.noise.gm_sigma2[[m.DX, m.DY]]
        var[[m.BX, m.BY]] = self.noise.gm_sigma2[[m.BX, m.BY]]
        var[[m.BAX, m.BAY]] = cfg.accel_bias_sigma_m_s2**2
        var[[m.WX, m.WY]] = self._wind_prior_var()
        self.x = x
        self.P = np.diag(var)
        L = self.logic
        L.initialised = True
        L.t_ns = s.t_ns
        L.last_nav_ns = s.t_ns
        L.flying = s.flying

    def _wind_prior_var(self) -> float:
        return self.cfg.wind_sigma_m_s**2 if self.cfg.wind_states else 0.0

    def _reset_wind(self) -> None:
        """Forget the wind: 0 with its prior variance, uncorrelated (on the ground: see module docstring)."""
        for i in (m.WX, m.WY):
            self.x[i] = 0.0
            self.P[i, :] = 0.0
            self.P[:, i] = 0.0
            self.P[i, i] = self._wind_prior_var()

    def resume(self, s: NavSample, note: FusionNote) -> None:
        """Start from a predecessor's note (resume.py) at navdata sample `s` instead of from nothing: its frame
        (reset_counter, map alignment, scale), its slow states carried over the gap by their models, attitude, yaw
        (navdata yaw − the note's yaw offset) and velocity from `s`, the position the note's with σ grown by the
        drift the gap allows (≥ resume_position_sigma_m). Vision is re-acquired through the gate like a lost track."""
        cfg = self.cfg
        gap_s = max(note.age_s(s.t_ns), 0.0)
        x = np.array(note.x, dtype=np.float64)
        var = np.array(note.var, dtype=np.float64)
        nz = self.noise
        for i in (m.DX, m.DY, m.BX, m.BY):  # Gauss-Markov states relax towards 0 and their stationary variance
            a = math.exp(-gap_s / nz.gm_tau_s[i]) if nz.gm_sigma2[i] > 0.0 else 0.0
            x[i] *= a
            var[i] = a * a * var[i] + (1.0 - a * a) * nz.gm_sigma2[i]
        for i in (m.YAW_OFFSET, m.FLOOR, m.BAX, m.BAY, m.WX, m.WY):  # random walks
            var[i] += nz.rate[i] * gap_s
        yaw = wrap_angle(s.yaw - x[m.YAW_OFFSET])
        c, sn = math.cos(yaw), math.sin(yaw)
        bvx, bvy = s.vx - x[m.BX], s.vy - x[m.BY]  # heading frame, bias removed
        x[m.VX], x[m.VY] = c * bvx - sn * bvy, sn * bvx + c * bvy
        x[m.VZ] = 0.0
        x[m.ROLL], x[m.PITCH], x[m.YAW], x[m.YAW_RATE] = s.roll, s.pitch, yaw, 0.0
        drift = cfg.resume_drift_speed_m_s * gap_s
        sig_xy = max(cfg.resume_position_sigma_m, math.sqrt(max(var[m.PX], var[m.PY])) + drift)
        var[m.PX] = var[m.PY] = sig_xy * sig_xy
        if s.flying and s.altitude > 0.0 and note.altitude_seen:
            x[m.PZ] = s.altitude + x[m.FLOOR]
            var[m.PZ] = cfg.altitude_sigma_m**2 + var[m.FLOOR]
        else:
            var[m.PZ] += drift * drift
        var[[m.VX, m.VY, m.VZ]] = cfg.initial_velocity_sigma_m_s**2
        var[[m.ROLL, m.PITCH]] = cfg.initial_attitude_sigma_rad**2
        var[m.YAW] = cfg.navdata_yaw_sigma_rad**2 + var[m.YAW_OFFSET]
        var[m.YAW_RATE] = 0.1**2
        self.x = x
        self.P = np.diag(var)
        self.P[m.YAW, m.YAW_OFFSET] = self.P[m.YAW_OFFSET, m.YAW] = -var[m.YAW_OFFSET]  # yaw = nav yaw − offset
        L = self.logic
        L.initialised = True
        L.ever_vision = note.map_reset_counter is not None
        L.tracking = False
        L.consistent = 0
        L.rejected = 0
        L.map_reset_counter = note.map_reset_counter
        L.reset_counter = note.reset_counter
        L.scale = note.scale
        L.align_yaw = note.align_yaw
        L.align_offset = note.align_offset
        L.alt_seen = note.altitude_seen
        L.t_ns = s.t_ns
        L.last_nav_ns = s.t_ns
        L.flying = s.flying
        L.resumed = True

    def process_navdata(self, s: NavSample) -> None:
        cfg = self.cfg
        L = self.logic
        L.counters.navdata += 1
        if not L.initialised:
            # The note stays: a late pose may rewind to a snapshot from before this first sample and replay it.
            note = self.pending_resume
            if note is not None and 0.0 <= note.age_s(s.t_ns) <= cfg.resume_within_s:
                self.resume(s, note)
            else:
                self._initialise(s)
            return
        self.predict_to(s.t_ns)
        L.flying = s.flying
        if L.tracking and s.t_ns - L.last_vision_fused_ns > self._timeout_ns:
            L.tracking = False
            L.consistent = 0
        x = self.x
        rows_z: list[float] = []
        rows_h: list[float] = []
        rows_r: list[float] = []
        H_rows: list[tuple[tuple[int, float], ...]] = []
        wrap: list[int] = []

        # Velocity (heading frame).
        dt_s = (s.t_ns - L.last_nav_ns) * 1e-9 if L.last_nav_ns is not None else 1.0
        L.last_nav_ns = s.t_ns
        sigma = cfg.navdata_velocity_sigma_vision_good_m_s if L.tracking else cfg.navdata_velocity_sigma_m_s
        tau = cfg.navdata_velocity_correlation_s
        rho = math.exp(-dt_s / tau) if tau > 0.0 and dt_s > 0.0 else 0.0
        var_v = sigma * sigma * (1.0 + rho) / (1.0 - rho)
        vx, vy, psi = x[m.VX], x[m.VY], x[m.YAW]
        c, sn = math.cos(psi), math.sin(psi)
        rows_z += [s.vx, s.vy]
        rows_h += [c * vx + sn * vy + x[m.BX], -sn * vx + c * vy + x[m.BY]]
        rows_r += [var_v, var_v]
        H_rows.append(((m.VX, c), (m.VY, sn), (m.YAW, -sn * vx + c * vy), (m.BX, 1.0)))
        H_rows.append(((m.VX, -sn), (m.VY, c), (m.YAW, -c * vx - sn * vy), (m.BY, 1.0)))
        if cfg.navdata_vz:
            rows_z.append(s.vz)
            rows_h.append(x[m.VZ])
            rows_r.append(var_v)
            H_rows.append(((m.VZ, 1.0),))

        # Accelerometer (body x/y ≈ heading frame at hover tilts): the thrust is along body z, so it reads the
        # other forces: z = Rz(−ψ)·(d − drag·(v − w)) + b_a, the drag on the air-relative velocity (the part of d
        # it cannot see, e.g. an attitude-estimate bias, goes slowly into b_a).
        if cfg.navdata_accel and s.flying and math.isfinite(s.ax) and math.isfinite(s.ay):
            C = self.params.drag_1_s
            wx, wy = (x[m.WX], x[m.WY]) if cfg.wind_states else (0.0, 0.0)
            ux, uy = x[m.DX] - C * (x[m.VX] - wx), x[m.DY] - C * (x[m.VY] - wy)
            var_acc = cfg.navdata_accel_sigma_m_s2**2
            rows_z += [s.ax, s.ay]
            rows_h += [c * ux + sn * uy + x[m.BAX], -sn * ux + c * uy + x[m.BAY]]
            rows_r += [var_acc, var_acc]
            wind_x = ((m.WX, C * c), (m.WY, C * sn)) if cfg.wind_states else ()
            wind_y = ((m.WX, -C * sn), (m.WY, C * c)) if cfg.wind_states else ()
            row_x = ((m.VX, -C * c), (m.VY, -C * sn), (m.DX, c), (m.DY, sn), (m.YAW, -sn * ux + c * uy), (m.BAX, 1.0))
            row_y = ((m.VX, C * sn), (m.VY, -C * c), (m.DX, -sn), (m.DY, c), (m.YAW, -c * ux - sn * uy), (m.BAY, 1.0))
            H_rows += [(*row_x, *wind_x), (*row_y, *wind_y)]

        # Attitude.
        var_a = cfg.navdata_attitude_sigma_rad**2
        rows_z += [s.roll, s.pitch]
        rows_h += [x[m.ROLL], x[m.PITCH]]
        rows_r += [var_a, var_a]
        H_rows += [((m.ROLL, 1.0),), ((m.PITCH, 1.0),)]

        # Yaw through the offset; a jump of the navdata yaw's zero resets the offset.
        y_yaw = wrap_angle(s.yaw - x[m.YAW] - x[m.YAW_OFFSET])
        if abs(y_yaw) > cfg.yaw_jump_threshold_rad:
            self._reset_yaw_offset(s.yaw)
            L.counters.yaw_jumps += 1
        else:
            wrap.append(len(rows_z))
            rows_z.append(s.yaw)
            rows_h.append(x[m.YAW] + x[m.YAW_OFFSET])
            rows_r.append(cfg.navdata_yaw_sigma_rad**2)
            H_rows.append(((m.YAW, 1.0), (m.YAW_OFFSET, 1.0)))

        # Altitude (sample and hold; floor steps re-base the floor).
        if (
            s.flying
            and s.altitude > 0.0
            and (s.altitude != L.alt_last or s.t_ns - L.alt_last_fused_ns > self._alt_hold_ns)
        ):
            L.alt_last = s.altitude
            L.alt_last_fused_ns = s.t_ns
            y_alt = s.altitude - (x[m.PZ] - x[m.FLOOR])
            self.last_innovation["altitude"] = y_alt
            if not L.alt_seen:  # the first reading in the air (landed, navdata reports 0): take it as it is
                L.alt_seen = True
                self._first_altitude(s.altitude)
            elif abs(y_alt) > cfg.altitude_step_reject_m:
                self.x[m.FLOOR] = x[m.PZ] - s.altitude
                L.counters.floor_steps += 1
            else:
                rows_z.append(s.altitude)
                rows_h.append(x[m.PZ] - x[m.FLOOR])
                rows_r.append(cfg.altitude_sigma_m**2)
                H_rows.append(((m.PZ, 1.0), (m.FLOOR, -1.0)))

        H = np.zeros((len(rows_z), N))
        for i, row in enumerate(H_rows):
            for j, v in row:
                H[i, j] = v
        y, S, PHt = self._innovation(np.array(rows_z), np.array(rows_h), H, np.array(rows_r), tuple(wrap))
        S_inv = cast(Array, np.linalg.inv(S))
        self._apply(y, S_inv, PHt)
        if not s.flying:
            self._reset_wind()

    def _first_altitude(self, altitude: float) -> None:
        """Before vision the altimeter defines z (floor 0); after it, the floor is re-based on the visual z."""
        P, x = self.P, self.x
        i = m.FLOOR if self.logic.ever_vision else m.PZ
        if i == m.FLOOR:
            x[m.FLOOR] = x[m.PZ] - altitude
        else:
            x[m.PZ] = altitude + x[m.FLOOR]
        P[i, :] = 0.0
        P[:, i] = 0.0
        P[i, i] = self.cfg.altitude_sigma_m**2 + (P[m.PZ, m.PZ] if i == m.FLOOR else P[m.FLOOR, m.FLOOR])

    def _reset_yaw_offset(self, nav_yaw: float) -> None:
        i = m.YAW_OFFSET
        self.x[i] = wrap_angle(nav_yaw - self.x[m.YAW])
        self.P[i, :] = 0.0
        self.P[:, i] = 0.0
        self.P[i, i] = self.cfg.navdata_yaw_sigma_rad**2 + self.P[m.YAW, m.YAW]
        self.P[i, m.YAW] = self.P[m.YAW, i] = -self.P[m.YAW, m.YAW]

    # --- vision -----------------------------------------------------------------------------------------------
    def vision_measurement(
        self, s: VisionSample, align: tuple[float, float, tuple[float, float, float]] | None = None
    ) -> tuple[Array, Array]:
        """(z, R): the body pose (x, y, z, roll, pitch, yaw) in the world and its 6x6 covariance, through the map
        alignment (default: the filter's) and the camera mount."""
        cfg = self.cfg
        scale, alpha, offset = (
            align if align is not None else (self.logic.scale, self.logic.align_yaw, self.logic.align_offset)
        )
        Ra = rot_z(alpha)
        R_wc = Ra @ s.R_map_cam
        R_wb = R_wc @ self._R_bc.T
        lever = R_wb @ self._t_bc  # body → camera, world frame [m]
        p_wb = scale * (Ra @ s.p_map_cam) + np.asarray(offset) - lever
        roll, pitch, yaw = euler_zyx(R_wb)
        z = np.array([p_wb[0], p_wb[1], p_wb[2], roll, pitch, yaw])

        cov = s.cov
        if not (np.all(np.isfinite(cov)) and np.all(np.diag(cov) > 0.0)):
            cov = np.diag(
                [cfg.vision_default_xy_sigma_m**2 / scale**2] * 2
                + [cfg.vision_default_z_sigma_m**2 / scale**2]
                + [cfg.vision_default_angle_sigma_rad**2] * 3
            )
        # δp_body = s·Rα·δp_map + [lever]×·δw;  δ(φ, θ, ψ) = M⁻¹·δw;  δw = Rα·δrot_map (world-frame rotation error)
        cp_, sp_ = math.cos(pitch), math.sin(pitch)
        cy, sy = math.cos(yaw), math.sin(yaw)
        M = np.array([[cy * cp_, -sy, 0.0], [sy * cp_, cy, 0.0], [-sp_, 0.0, 1.0]])
        J = np.zeros((6, 6))
        J[:3, :3] = scale * Ra
        J[:3, 3:] = _skew(lever) @ Ra
        J[3:, 3:] = np.linalg.solve(M, Ra)
        R = J @ cov @ J.T
        if s.quality == "poor":
            R *= cfg.vision_poor_variance_factor
        floors = (
            [cfg.vision_position_sigma_min_m**2] * 3
            + [cfg.vision_roll_pitch_sigma_min_rad**2] * 2
            + [cfg.vision_yaw_sigma_min_rad**2]
        )
        for i, f in enumerate(floors):
            if R[i, i] < f:
                R[i, i] = f
        return z, vision_noise.scale_position(R, self.logic.vision_noise_scale)

    def camera_in_map(self) -> tuple[Array, Array] | None:
        """(T_map_cam 4x4, v_map_cam 3): the filtered state seen from the visual map it is aligned to — the inverse
        of `vision_measurement` (p_map = Rαᵀ·(p_body + lever − o)/s, R_map_cam = Rαᵀ·R_wb·R_bc), velocity in map
        units/s (the lever arm's rotation speed neglected: < 1 cm/s at hover yaw rates). None before any map."""
        L = self.logic
        if L.map_reset_counter is None or not L.ever_vision or L.scale <= 0.0:
            return None
        x = self.x
        R_wb = rotation_world_body(float(x[m.ROLL]), float(x[m.PITCH]), float(x[m.YAW]))
        Ra_T = rot_z(L.align_yaw).T
        p_wc = x[[m.PX, m.PY, m.PZ]] + R_wb @ self._t_bc
        T = np.eye(4)
        T[:3, :3] = Ra_T @ R_wb @ self._R_bc
        T[:3, 3] = Ra_T @ (p_wc - np.asarray(L.align_offset)) / L.scale
        v = Ra_T @ x[[m.VX, m.VY, m.VZ]] / L.scale
        return T, v

    def process_vision(self, s: VisionSample) -> None:
        cfg = self.cfg
        L = self.logic
        if not L.initialised:
            return  # no navdata yet: nothing to fuse into
        L.counters.vision += 1
        self.predict_to(s.t_ns)
        if s.quality == "lost":
            L.tracking = False
            L.consistent = 0
            return
        if s.reset_counter in self.refused_maps:
            L.tracking = False
            L.consistent = 0
            L.counters.vision_refused += 1
            return
        if s.reset_counter != L.map_reset_counter:
            if s.quality != "good":
                # A new map is taken (as the world, or aligned to the estimate) on its first good pose: the poor ones
                # right after an initialisation can be far off (house frontage, session 7: the first pose of a new
                # map, "poor", put the drone 1162 m from its take-off and the geofence landed it).
                L.counters.vision_new_map_waits += 1
                return
            L.map_reset_counter = s.reset_counter
            if not L.ever_vision:  # the first map defines the world
                z, R = self.vision_measurement(s)
                self._rebase_on_vision(z, R)
                L.ever_vision = True
                return
            self._align_map(s)
            L.tracking = False
            L.consistent = 1
            L.rejected = 0
            return
        z, R = self.vision_measurement(s)
        H = _VISION_H
        h = self.x[_VISION_IDX]
        y, S, PHt = self._innovation(z, h, H, R, (5,))
        S_inv = cast(Array, np.linalg.inv(S))
        d2 = float(y @ S_inv @ y)
        self.last_innovation["vision_d2"] = d2
        if cfg.vision_noise_adapt and L.tracking and s.quality == "good":
            self._adapt_vision_noise(s.t_ns, y, S, R)
        else:
            L.vision_noise_prev = None  # a pair spans only consecutive good, tracked poses
        inside = d2 <= cfg.gate_chi2
        if inside:
            L.rejected = 0
            L.rejected_innovation = None
        else:
            L.rejected += 1
            L.counters.vision_gated += 1
        if L.tracking:
            if not inside:
                inflated = self._inflate_on_consistent_rejections(s, z, R, y)
                if inflated is None:
                    return
                y, S_inv, PHt = inflated
            self._apply(y, S_inv, PHt)
            L.last_vision_fused_ns = s.t_ns
            L.counters.vision_fused += 1
            return
        if inside:
            L.consistent += 1
            if L.consistent >= cfg.reacquire_frames:
                self._apply(y, S_inv, PHt)
                L.tracking = True
                L.last_vision_fused_ns = s.t_ns
                L.counters.vision_fused += 1
                L.counters.vision_reacquired += 1
            return
        L.consistent = 0
        # Lost, and the poses now agree with each other but not with the estimate (it drifted on navdata through
        # a gap in the poses, e.g. a burst of lost frames during a push): take vision back through the same
        # inflated update as while tracking, instead of flying on the drifted estimate until the re-base.
        if cfg.reacquire_inflated and L.rejected >= cfg.reacquire_frames:
            inflated = self._inflate_on_consistent_rejections(s, z, R, y)
            if inflated is not None:
                self._apply(*inflated)
                L.tracking = True
                L.last_vision_fused_ns = s.t_ns
                L.counters.vision_fused += 1
                L.counters.vision_reacquired += 1
                return
        if L.rejected >= cfg.vision_reset_frames:
            self._rebase_on_vision(z, R, frame_change=False)

    def _adapt_vision_noise(self, t_ns: int, y: Array, S: Array, R: Array) -> None:
        """Feed this pose's horizontal innovation to the noise scale α (vision_noise.py) for the next poses: A = the
        prediction's part of S, B = R at α = 1; with `vision_noise_statistic` "difference", the term is that of
        this innovation minus the previous pose's (within `vision_noise_pair_max_gap_s`)."""
        cfg = self.cfg
        L = self.logic
        now = vision_noise.Innovation(t_ns, y[:2].copy(), S[:2, :2] - R[:2, :2], R[:2, :2] / L.vision_noise_scale)
        if cfg.vision_noise_statistic == "difference":
            prev, L.vision_noise_prev = L.vision_noise_prev, now
            if prev is None or not 0 < t_ns - prev.t_ns <= cfg.vision_noise_pair_max_gap_s * 1e9:
                return
            term = vision_noise.difference_term(prev, now)
        else:
            term = vision_noise.nis_term(now.y, now.A, now.B)
        L.vision_noise_terms, L.vision_noise_scale = vision_noise.update(
            L.vision_noise_terms,
            term,
            L.vision_noise_scale,
            cfg.vision_noise_window,
            cfg.vision_noise_min_poses,
            cfg.vision_noise_scale_max,
            cfg.vision_noise_quantile,
        )

    def _inflate_on_consistent_rejections(
        self, s: VisionSample, z: Array, R: Array, y: Array
    ) -> tuple[Array, Array, Array] | None:
        """While tracking, `vision_inflate_frames` consecutive poses outside the gate whose position innovations
        agree with each other are not outliers: the model missed a force (a hand push, a collision) that navdata's
        noisy speed cannot show at once. Instead of dropping them until vision is declared lost and the pose is
        re-based ~0.6 s later, the position covariance grows by the innovation's excess and the velocity covariance
        by the speed that would have built it up since the last fused pose (2·e/T: constant acceleration from rest;
        a σ of at most `vision_inflate_max_speed_m_s`), and the pose is fused through the normal update. An innovation
        longer than `vision_inflate_max_m` is never inflated into (a broken map: it waits for the re-base).
        (y, S⁻¹, PHt) of the inflated update, or None: keep rejecting (a lone outlier, or innovations that
        disagree)."""
        cfg = self.cfg
        L = self.logic
        e = (float(y[0]), float(y[1]), float(y[2]))
        prev = L.rejected_innovation
        L.rejected_innovation = e
        if L.rejected < cfg.vision_inflate_frames or prev is None:
            return None
        if math.hypot(*e) > cfg.vision_inflate_max_m:  # a broken map or a wrong scale, not a push: keep rejecting
            return None
        sigma = math.sqrt(float(R[0, 0] + R[1, 1] + R[2, 2]))
        if math.dist(e, prev) > max(0.5 * math.hypot(*e), 3.0 * sigma):
            return None
        P = self.P
        T = max((s.t_ns - L.last_vision_fused_ns) * 1e-9, 1.0 / 30.0)
        v_max2 = cfg.vision_inflate_max_speed_m_s**2
        for i, (ip, iv) in enumerate(((m.PX, m.VX), (m.PY, m.VY), (m.PZ, m.VZ))):
            excess = e[i] * e[i] - (P[ip, ip] + R[i, i])
            if excess > 0.0:
                P[ip, ip] += excess
                P[iv, iv] = max(P[iv, iv], min(P[iv, iv] + excess * (2.0 / T) ** 2, v_max2))
        y2, S, PHt = self._innovation(z, self.x[_VISION_IDX], _VISION_H, R, (5,))
        S_inv = cast(Array, np.linalg.inv(S))
        if float(y2 @ S_inv @ y2) > cfg.gate_chi2:  # not the position (e.g. the attitude disagrees): keep rejecting
            return None
        L.counters.vision_inflations += 1
        L.rejected = 0
        L.rejected_innovation = None
        return y2, S_inv, PHt

    def _rebase_on_vision(self, z: Array, R: Array, frame_change: bool = True) -> None:
        """Jump the pose onto a visual pose: position and yaw from it, velocity, disturbance and wind rotated with
        the yaw change, the navdata yaw offset and the floor kept consistent with navdata.

        `frame_change`: the world frame itself moved (the first map defines it): reset_counter + 1, so consumers
        carry their targets over. A re-base inside the same map (vision kept disagreeing with a drifted estimate)
        is a correction of the estimate, not of the frame: targets stay where they are in the world."""
        L = self.logic
        x = self.x
        P = self.P
        dpsi = wrap_angle(z[5] - x[m.YAW])
        T = np.eye(N)
        Rz2 = rot_z(dpsi)[:2, :2]
        T[m.VX : m.VY + 1, m.VX : m.VY + 1] = Rz2
        T[m.DX : m.DY + 1, m.DX : m.DY + 1] = Rz2
        T[m.WX : m.WY + 1, m.WX : m.WY + 1] = Rz2
        x = T @ x
        x[m.FLOOR] += z[2] - x[m.PZ]
        x[m.YAW_OFFSET] = wrap_angle(x[m.YAW_OFFSET] - dpsi)
        x[m.PX], x[m.PY], x[m.PZ] = z[0], z[1], z[2]
        x[m.YAW] = z[5]
        P = T @ P @ T.T
        idx = [m.PX, m.PY, m.PZ, m.YAW, m.YAW_OFFSET, m.FLOOR]
        P[idx, :] = 0.0
        P[:, idx] = 0.0
        sel = [0, 1, 2, 5]
        for a, ia in enumerate((m.PX, m.PY, m.PZ, m.YAW)):
            for b, ib in enumerate((m.PX, m.PY, m.PZ, m.YAW)):
                P[ia, ib] = R[sel[a], sel[b]]
        var_yaw = R[5, 5]
        P[m.YAW_OFFSET, m.YAW_OFFSET] = var_yaw + self.cfg.navdata_yaw_sigma_rad**2
        P[m.YAW_OFFSET, m.YAW] = P[m.YAW, m.YAW_OFFSET] = -var_yaw
        P[m.FLOOR, m.FLOOR] = R[2, 2] + self.cfg.altitude_sigma_m**2
        P[m.FLOOR, m.PZ] = P[m.PZ, m.FLOOR] = R[2, 2]
        self.x = x
        self.P = 0.5 * (P + P.T)
        L.tracking = True
        L.consistent = 0
        L.rejected = 0
        L.last_vision_fused_ns = L.t_ns
        if frame_change:
            L.reset_counter += 1
        L.counters.vision_resets += 1
        L.counters.vision_fused += 1

    def _align_map(self, s: VisionSample) -> None:
        """Choose the alignment of a new map so that this pose equals the current estimate (scale kept)."""
        L = self.logic
        z0, _ = self.vision_measurement(s, (L.scale, 0.0, (0.0, 0.0, 0.0)))
        alpha = wrap_angle(float(self.x[m.YAW]) - z0[5])
        z1, _ = self.vision_measurement(s, (L.scale, alpha, (0.0, 0.0, 0.0)))
        o = self.x[[m.PX, m.PY, m.PZ]] - z1[:3]
        L.align_yaw = alpha
        L.align_offset = (float(o[0]), float(o[1]), float(o[2]))
        L.counters.map_alignments += 1

    # --- map scale ----------------------------------------------------------------------------------------------
    @staticmethod
    def rescale(logic: Logic, new_scale: float, p_map_ref: Array) -> None:
        """Change the map scale of `logic` so that the map point `p_map_ref` keeps its world position (the
        estimate does not jump when the scale estimate moves; tum_ardrone re-bases its offsets the same way)."""
        Ra = rot_z(logic.align_yaw)
        shift = (logic.scale - new_scale) * (Ra @ p_map_ref)
        o = logic.align_offset
        logic.align_offset = (o[0] + float(shift[0]), o[1] + float(shift[1]), o[2] + float(shift[2]))
        logic.scale = new_scale


def command_of(hover: bool, roll: float, pitch: float, yaw_rate: float, vz: float) -> Command:
    """A model Command (fractions clamped to [-1, 1])."""

    def c(v: float) -> float:
        return min(1.0, max(-1.0, v))

    return Command(c(roll), c(pitch), c(yaw_rate), c(vz), hover)
