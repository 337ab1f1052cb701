"""`FusionCore`: the bus-free estimator facade — typed messages in, `FusionState` out.

Role: the fusion service (service.py) owns one `FusionCore` and calls it from its single worker thread; tests,
benchmarks and the identification tool call it directly. Nothing here touches Zenoh or reads a clock: receipt
times are passed in (only to measure ages), every decision uses the messages' sample times.

    core = FusionCore(FusionConfig())
    core.on_command(cmd)        # control/command: in force from t_sample + control delay, for ttl_ms
    core.on_navdata(nav)        # link/navdata, in order (every packet)
    core.on_vision(pose)        # vision/pose, ~135 ms late: fused at its sample time (rewind + replay)
    state = core.state_at(now)  # filtered state at the newest sample + the state predicted to now + horizon

Pieces: buffer.py (delay compensation, output predictor), ekf.py (the joint EKF and its logic), model.py (the
closed-loop model), scale.py (the map scale). The 10-D public state is the first 10 of the filter's 20 states.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from dronestab.rotations import rot_z
from schemas.control_command import ControlCommand
from schemas.fusion_state import FusionState
from schemas.geometry import STATE_DIM, Quat, StateVector
from schemas.navdata import Navdata
from schemas.vision_pose import VisionPose
from services.fusion import model as m
from services.fusion.buffer import CommandBuffer, DelayedFusion, predict_mean
from services.fusion.config import FusionConfig
from services.fusion.consistency import MapConsistency
from services.fusion.ekf import FusionFilter, NavSample, VisionSample, camera_mount
from services.fusion.model import Array, Command
from services.fusion.resume import FusionNote
from services.fusion.scale import ScaleEstimator

log = logging.getLogger(__name__)

AGE_WINDOW = 256  # samples kept per sensor for the age statistics


def quat_to_matrix(q: Quat) -> Array:
    """Rotation matrix of a unit quaternion (w, x, y, z), Hamilton convention."""
    w, x, y, z = q.w, q.x, q.y, q.z
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def nav_sample(msg: Navdata) -> NavSample:
    v = msg.v_body
    a = msg.acc_body
    return NavSample(
        t_ns=msg.t_sample_ns,
        flying=msg.flying,
        roll=msg.roll,
        pitch=msg.pitch,
        yaw=msg.yaw,
        altitude=msg.altitude,
        vx=v.x,
        vy=v.y,
        vz=v.z,
        ax=a.x if a is not None else math.nan,
        ay=a.y if a is not None else math.nan,
    )


def vision_sample(msg: VisionPose) -> VisionSample:
    p = msg.T_map_cam.position
    return VisionSample(
        t_ns=msg.t_sample_ns,
        p_map_cam=np.array([p.x, p.y, p.z]),
        R_map_cam=quat_to_matrix(msg.T_map_cam.orientation),
        cov=np.asarray(msg.covariance, dtype=np.float64).reshape(6, 6),
        quality=msg.quality,
        reset_counter=msg.reset_counter,
    )


def command_sample(msg: ControlCommand) -> Command:
    if msg.hover:
        return m.HOVER
    return Command(msg.roll, msg.pitch, msg.yaw_rate, msg.vz, False)


def _state_vector(x: Array) -> StateVector:
    v = x[:STATE_DIM].tolist()
    return StateVector(
        x=v[0], y=v[1], z=v[2], vx=v[3], vy=v[4], vz=v[5], roll=v[6], pitch=v[7], yaw=v[8], yaw_rate=v[9]
    )


@dataclass
class Ages:
    """Measured sample ages (receipt − t_sample) per sensor, [ms]."""

    navdata_ms: deque[float] = field(default_factory=lambda: deque(maxlen=AGE_WINDOW))
    vision_ms: deque[float] = field(default_factory=lambda: deque(maxlen=AGE_WINDOW))

    @staticmethod
    def median(values: deque[float]) -> float | None:
        return float(np.median(np.fromiter(values, float))) if values else None


class FusionCore:
    """The estimator (see module docstring). Not thread-safe: one thread calls it."""

    def __init__(self, config: FusionConfig | None = None, resume: FusionNote | None = None) -> None:
        """`resume`: a predecessor process's note (resume.py): the first navdata starts the filter from it if it is
        at most `resume_within_s` old then, else from nothing."""
        self.config = cfg = config if config is not None else FusionConfig()
        self.commands = CommandBuffer(round(cfg.control_delay_s * 1e9))
        self.filter = FusionFilter(cfg, self.commands)
        self.delayed = DelayedFusion(cfg, self.filter, self.commands)
        self.scale = ScaleEstimator(cfg, camera_mount(cfg)[1])
        self.consistency = MapConsistency(cfg)
        self.filter.refused_maps = self.consistency.refused
        self.ages = Ages()
        self._R_bc = camera_mount(cfg)[0]
        self._scale_map: int | None = None
        self._horizon_ns = round(cfg.prediction_horizon_s * 1e9)
        self._out_step_ns = round(cfg.output_step_s * 1e9)
        self._timeout_ns = round(cfg.vision_lost_timeout_s * 1e9)
        self.restarts = 0  # filter restarts after a numerical failure
        self.filter.pending_resume = resume

    # --- inputs -----------------------------------------------------------------------------------------------
    def on_message(self, msg: Navdata | VisionPose | ControlCommand, receipt_ns: int | None = None) -> None:
        """Hand any input message to its handler (the service's worker and the replay tools use this)."""
        if isinstance(msg, Navdata):
            self.on_navdata(msg, receipt_ns)
        elif isinstance(msg, VisionPose):
            self.on_vision(msg, receipt_ns)
        elif isinstance(msg, ControlCommand):
            self.on_command(msg)
        else:
            raise TypeError(f"fusion takes Navdata, VisionPose or ControlCommand, not {type(msg).__name__}")

    def on_command(self, msg: ControlCommand) -> None:
        """A command sent to the drone (control/command): in force from t_sample + control delay for ttl_ms."""
        self.commands.add(msg.t_sample_ns, msg.ttl_ms * 1_000_000, command_sample(msg))

    def on_navdata(self, msg: Navdata, receipt_ns: int | None = None) -> None:
        """One navdata packet (link/navdata), fused at its sample time."""
        self._age(self.ages.navdata_ms, msg.t_sample_ns, receipt_ns if receipt_ns is not None else msg.t_pub_ns)
        s = nav_sample(msg)
        added = self.delayed.add_navdata(s)
        if not self._finite() or not added:
            return
        x = self.filter.x
        psi = s.yaw - float(x[m.YAW_OFFSET])
        c, sn = math.cos(psi), math.sin(psi)
        if self.config.map_check:
            self.consistency.add_navdata(s.t_ns, c * s.vx - sn * s.vy, sn * s.vx + c * s.vy, s.flying)
        if self.config.scale_estimation and s.flying and s.altitude > 0.0:
            epoch = self.filter.logic.counters.floor_steps
            self.scale.add_navdata(s.t_ns, c * s.vx - sn * s.vy, sn * s.vx + c * s.vy, s.altitude, epoch)

    def on_vision(self, msg: VisionPose, receipt_ns: int | None = None) -> None:
        """One visual pose (vision/pose), fused at its sample time (a rewind if navdata is newer)."""
        self._age(self.ages.vision_ms, msg.t_sample_ns, receipt_ns if receipt_ns is not None else msg.t_pub_ns)
        s = vision_sample(msg)
        self.delayed.add_vision(s)
        if not self._finite():
            return
        L = self.filter.logic
        cfg = self.config
        if cfg.map_check and s.quality == "good" and L.tracking and s.reset_counter == L.map_reset_counter:
            z, _ = self.filter.vision_measurement(s)
            if self.consistency.add_vision(s.t_ns, float(z[0]), float(z[1]), s.reset_counter):
                log.error("fusion: %s: refusing it, running on navdata alone", self.consistency.reason)
                L.tracking = False
        if not cfg.scale_estimation or s.quality != "good" or not L.tracking:
            return
        if cfg.scale_trust_metric and msg.scale_status == "metric":
            return
        if s.reset_counter != self._scale_map:
            self.scale.reset()
            self._scale_map = s.reset_counter
        R_wb = rot_z(L.align_yaw) @ s.R_map_cam @ self._R_bc.T
        if self.scale.add_vision(s.t_ns, s.p_map_cam, R_wb, L.align_yaw):
            self._rescale(self.scale.scale, s.p_map_cam)

    def _finite(self) -> bool:
        """Guard: a non-finite mean or covariance (a numerical failure) restarts the filter from the next navdata
        (reset_counter + 1, the map scale kept) instead of publishing garbage. True if all is well."""
        f = self.filter
        if np.isfinite(f.x).all() and np.isfinite(f.P).all():
            return True
        log.error("fusion: non-finite state, restarting the filter (%s)", self.status()["counters"])
        old = f.logic
        self.commands = commands = CommandBuffer(self.commands.delay_ns)
        self.filter = FusionFilter(self.config, commands)
        self.filter.logic.reset_counter = old.reset_counter + 1
        self.filter.logic.scale = old.scale
        self.delayed = DelayedFusion(self.config, self.filter, commands)
        self.filter.refused_maps = self.consistency.refused
        self.restarts += 1
        return False

    def _rescale(self, new_scale: float, p_map_ref: Array) -> None:
        FusionFilter.rescale(self.filter.logic, new_scale, p_map_ref)
        for snap in self.delayed.snapshots():
            FusionFilter.rescale(snap.logic, new_scale, p_map_ref)

    @staticmethod
    def _age(window: deque[float], t_sample_ns: int, receipt_ns: int) -> None:
        if receipt_ns > 0 and t_sample_ns > 0:
            window.append((receipt_ns - t_sample_ns) * 1e-6)

    # --- output -----------------------------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self.filter.logic.initialised

    def note(self, now_ns: int) -> FusionNote | None:
        """The hand-off note for a next process (resume.py), or None while there is nothing worth resuming (no
        visual map used yet: a new process starting from nothing loses nothing)."""
        f = self.filter
        L = f.logic
        if not L.initialised or not L.ever_vision or not (np.isfinite(f.x).all() and np.isfinite(f.P).all()):
            return None
        return FusionNote(
            t_ns=now_ns,
            t_filter_ns=L.t_ns,
            x=tuple(float(v) for v in f.x),
            var=tuple(float(v) for v in np.diag(f.P)),
            reset_counter=L.reset_counter,
            map_reset_counter=L.map_reset_counter,
            scale=L.scale,
            align_yaw=L.align_yaw,
            align_offset=L.align_offset,
            altitude_seen=L.alt_seen,
        )

    def filter_time_ns(self) -> int:
        """Sample time of the filtered state (the newest fused sample)."""
        return self.filter.logic.t_ns

    def predict(self, t_ns: int) -> Array:
        """The 20-state mean predicted to t_ns (≥ the filter time) with the commands in force."""
        f = self.filter
        return predict_mean(f.x, f.logic.t_ns, t_ns, self.commands, f.params, self._out_step_ns)

    def state_at(self, now_ns: int) -> FusionState:
        """The filtered state and the state predicted to now + prediction_horizon_s."""
        f = self.filter
        L = f.logic
        t_pred = max(now_ns + self._horizon_ns, 0)
        if not L.initialised:
            return FusionState(t_predicted_ns=t_pred)
        x = f.x
        xp = predict_mean(x, L.t_ns, t_pred, self.commands, f.params, self._out_step_ns)
        used = L.tracking and L.t_ns - L.last_vision_fused_ns <= self._timeout_ns
        (dist_x, dist_y), (var_dx, var_dy) = self._disturbance(xp, t_pred)
        # A resumed filter's position is the predecessor's, drifted by the outage, until a pose is fused: no prior
        # for the tracker from it.
        cam = None if L.resumed and L.last_vision_fused_ns == 0 else f.camera_in_map()
        T_map_cam: list[float] = [] if cam is None else cam[0].ravel().tolist()
        v_map_cam: list[float] = [] if cam is None else cam[1].tolist()
        map_rc = L.map_reset_counter if cam is not None and L.map_reset_counter is not None else -1
        return FusionState(
            t_sample_ns=L.t_ns,
            state=_state_vector(x),
            predicted=_state_vector(xp),
            t_predicted_ns=t_pred,
            covariance=f.P[:STATE_DIM, :STATE_DIM].ravel().tolist(),
            vision_used=used,
            vision_lost=not used,
            map_scale=L.scale,
            yaw_offset=float(x[m.YAW_OFFSET]),
            reset_counter=L.reset_counter,
            disturbance_x=dist_x,
            disturbance_y=dist_y,
            disturbance_var_x=var_dx,
            disturbance_var_y=var_dy,
            nav_velocity_bias_x=float(x[m.BX]),
            nav_velocity_bias_y=float(x[m.BY]),
            map_reset_counter=map_rc,
            vision_refused=L.map_reset_counter is not None and L.map_reset_counter in f.refused_maps,
            T_map_cam=T_map_cam,
            v_map_cam=v_map_cam,
        )

    def _disturbance(self, xp: Array, t_pred_ns: int) -> tuple[tuple[float, float], tuple[float, float]]:
        """((ax, ay) [m/s²], their variances [m²/s⁴]): the external horizontal acceleration on a drone at zero
        ground speed, world frame, at t_pred_ns — the disturbance d plus the wind's drag c_drag·w (model.py:
        v̇ = k_a·g·h − c_drag·v + d + c_drag·w), what the controller's feed-forward leans against. `xp` is the mean
        there; the variances are carried from the filter time: d relaxes as a Gauss-Markov process (a = exp(−Δt/τ):
        a²·P + σ²·(1 − a²)), w walks (+ rate·Δt), their covariance decays by a. Variance (0, 0) with no such states."""
        f = self.filter
        p = f.params
        P = f.P
        dt = max(t_pred_ns - f.logic.t_ns, 0) * 1e-9
        tau = p.tau_disturbance_s
        a = math.exp(-dt / tau) if tau > 0.0 else 0.0
        sig2 = f.noise.gm_sigma2
        c = p.drag_1_s if p.wind_states else 0.0
        wind_walk = f.noise.rate[m.WX] * dt if p.wind_states else 0.0
        mean: list[float] = []
        var: list[float] = []
        for i, j in ((m.DX, m.WX), (m.DY, m.WY)):
            var_d = a * a * P[i, i] + (1.0 - a * a) * sig2[i] if tau > 0.0 else 0.0
            var_w = P[j, j] + wind_walk if c > 0.0 else 0.0
            mean.append(float(xp[i] + c * xp[j]))
            var.append(float(var_d + c * c * var_w + 2.0 * c * a * P[i, j]))
        return (mean[0], mean[1]), (var[0], var[1])

    def status(self) -> dict[str, object]:
        """Counters and measured ages, for logs and the service's status line."""
        L = self.filter.logic
        st = self.delayed.stats
        return {
            "initialised": L.initialised,
            "tracking": L.tracking,
            "counters": {k: getattr(L.counters, k) for k in L.counters.__dataclass_fields__},
            "late": st.late,
            "too_old": st.too_old,
            "max_rewind_ms": round(st.max_rewind_ms, 3),
            "navdata_age_ms": Ages.median(self.ages.navdata_ms),
            "vision_age_ms": Ages.median(self.ages.vision_ms),
            "map_scale": L.scale,
            "scale_pairs": len(self.scale.pairs),
            "vision_noise_scale": round(L.vision_noise_scale, 2),
            "map_refused": self.consistency.reason,
            "resumed": L.resumed,
        }
