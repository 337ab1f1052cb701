"""Coasting: the controller's own dead reckoning on navdata while the fusion state is stale.

Role: pure, no bus, no clock; the controller (controller.py) owns one `Coaster` on the control thread and calls
`observe` on every tick (fresh fusion state or not) and `estimate` when it wants to fly on its own estimate. When
fusion dies or hangs (SIGKILL and the supervisor's ~1–2 s restart, SIGSTOP) the drone would otherwise fall back to
the firmware's hover, which drifts ~5–10 cm/s after its first second; with navdata still fresh the hold law can
keep flying on this estimate for up to `CoastConfig.max_s`.

The estimate starts from the last fresh fusion state (its filtered state at its sample time, the *anchor*) and
advances with navdata alone, in the fusion's own measurement model (services/fusion/ekf.py, model.py):

- velocity: a complementary filter from the anchor's velocity: the model's acceleration (below) on navdata's
  attitude, pulled towards navdata's velocity with the time constant `velocity_filter_s` (raw navdata velocity,
  σ 0.1 m/s, in the D term would jitter the tilt by ~0.2 u); navdata's velocity in the world is
  Rz(ψ_nav − yaw_offset)·(v_heading − b): the AR.Drone's vx, vy are in the heading frame (rotated by yaw only),
  `yaw_offset` is the anchor's (navdata yaw − world yaw);
- position x, y: the integral of that velocity per navdata sample;
  b, the navdata velocity bias (heading frame), is the anchor's: fusion's bias states (`nav_velocity_bias_*`,
  `fusion_velocity_bias`); without them, with `velocity_bias`, it is estimated here, an exponential mean
  (`bias_time_constant_s`) of v_heading − Rz(−ψ)·v_fusion over the ticks whose fusion state used vision (measured
  worse in the simulator, see config.py), else 0;
- z = floor + navdata altitude, the floor an exponential mean of (fusion z − altitude) over the same ticks; vz 0
  (the AR.Drone 2 reports none; the firmware holds the climb rate);
- yaw = ψ_nav − yaw_offset, roll/pitch the navdata attitude, yaw rate the gyro's if present;
- prediction: as fusion's `predicted`, the estimate is carried from the navdata sample time to now + the
  prediction horizon through the model (tilt following the command in force, `command_delay_s` after it was sent,
  with the tilt lag; v̇ = g·h(φ, θ, ψ) − drag·v + d with the anchor's disturbance d), so the hold law keeps its tuned
  predicted gains (without it the ~0.14 s from the navdata sample to the command's action would cost ~30° of phase);
- uncertainty: the anchor's covariance, each horizontal variance grown by (`drift_sigma_m_s`·t)², t the time since
  the anchor (what a residual velocity bias does); the controller's safety rules then apply their covariance bound
  to it as to any fusion state.

The result is a FusionState (the anchor's, with the advanced state, times and covariance), so the behaviours, the
hold law and the safety rules (geofence included) run on it unchanged.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import msgspec

from schemas.fusion_state import FusionState
from schemas.geometry import STATE_DIM, StateVector
from schemas.navdata import Navdata
from services.control.behaviours import wrap_angle
from services.control.config import CoastConfig, ModelConfig

GRAVITY_M_S2 = 9.80665
NS_PER_S = 1_000_000_000
PREDICT_STEP_S = 0.01  # [s] sub-step of the prediction to now + horizon (as fusion's ≤ 10 ms)
MAX_SAMPLE_GAP_S = 0.2  # [s] a longer gap between navdata samples integrates as this (a stalled thread)
MAX_PAIR_SKEW_S = 0.05  # [s] a fusion state and a navdata sample this far apart in time do not measure the bias
COMMAND_HISTORY = 64  # commands kept to find the one in force at a time (≥ command_delay_s at 50 Hz)


@dataclass(frozen=True, slots=True)
class SentCommand:
    """A command the controller sent: its time and tilt fractions (hover: the firmware's, tilt ~0)."""

    t_ns: int
    roll: float
    pitch: float


def heading_velocity(nav: Navdata) -> tuple[float, float]:
    """[m/s] Navdata's horizontal velocity (heading frame: x forward, y left, rotated by yaw only)."""
    return nav.v_body.x, nav.v_body.y


def rotate(x: float, y: float, angle: float) -> tuple[float, float]:
    """Rz(angle)·(x, y)."""
    c, s = math.cos(angle), math.sin(angle)
    return c * x - s * y, s * x + c * y


class Coaster:
    """The dead reckoning (see the module docstring). Control thread only."""

    def __init__(self, cfg: CoastConfig, model: ModelConfig, horizon_s: float) -> None:
        self.cfg = cfg
        self.model = model
        self._horizon_ns = round(horizon_s * NS_PER_S)
        self.bias_x = 0.0  # [m/s] navdata velocity bias, heading frame
        self.bias_y = 0.0
        self._bias_t_ns: int | None = None
        self.floor_z: float | None = None  # [m] world z of the altimeter's zero
        self.anchor: FusionState | None = None
        self._x = self._y = 0.0  # [m] dead-reckoned world position at `_t_ns`
        self._vx = self._vy = 0.0  # [m/s] filtered world velocity at `_t_ns`
        self._t_ns = 0
        self._last_nav_ns: int | None = None
        self._commands: deque[SentCommand] = deque(maxlen=COMMAND_HISTORY)

    # --- inputs ---------------------------------------------------------------------------------------------------

    def sent(self, t_ns: int, roll: float, pitch: float) -> None:
        """A command sent at t_ns (fractions, project signs); a hover is (0, 0)."""
        self._commands.append(SentCommand(t_ns, roll, pitch))

    def anchor_on(self, state: FusionState, nav: Navdata | None) -> None:
        """A fresh fusion state to coast from; with a navdata sample near it (and vision used), it also teaches the
        velocity bias and the floor."""
        s = state.state
        if self.anchor is None or state.t_sample_ns != self.anchor.t_sample_ns:
            self.anchor = state
            self._x, self._y, self._t_ns = s.x, s.y, state.t_sample_ns
            self._vx, self._vy = s.vx, s.vy
            if self.cfg.fusion_velocity_bias:
                self.bias_x, self.bias_y = state.nav_velocity_bias_x, state.nav_velocity_bias_y
        if nav is None or not state.vision_used or abs(nav.t_sample_ns - state.t_sample_ns) > MAX_PAIR_SKEW_S * 1e9:
            return
        if self._bias_t_ns is not None and nav.t_sample_ns <= self._bias_t_ns:
            return
        dt = 0.0 if self._bias_t_ns is None else min((nav.t_sample_ns - self._bias_t_ns) / NS_PER_S, 1.0)
        self._bias_t_ns = nav.t_sample_ns
        a = 1.0 - math.exp(-dt / self.cfg.bias_time_constant_s) if dt > 0.0 else 0.0
        vhx, vhy = heading_velocity(nav)
        fx, fy = rotate(s.vx, s.vy, -s.yaw)  # fusion's velocity in the heading frame
        if self.cfg.velocity_bias and not self.cfg.fusion_velocity_bias:
            self.bias_x += a * (vhx - fx - self.bias_x)
            self.bias_y += a * (vhy - fy - self.bias_y)
        if nav.flying and nav.altitude > 0.0:
            floor = s.z - nav.altitude
            self.floor_z = floor if self.floor_z is None else self.floor_z + a * (floor - self.floor_z)

    def advance(self, nav: Navdata) -> None:
        """Integrate up to this navdata sample (called every tick; samples older than the anchor or the previous
        sample are skipped): the velocity is a complementary filter — the model's acceleration on navdata's attitude
        at high frequencies, navdata's (bias-corrected) velocity below 1/`velocity_filter_s` — and the position its
        integral."""
        a = self.anchor
        if a is None or nav.t_sample_ns <= self._t_ns:
            return
        dt = min((nav.t_sample_ns - self._t_ns) / NS_PER_S, MAX_SAMPLE_GAP_S)
        ax, ay = self._acceleration(nav.roll, nav.pitch, wrap_angle(nav.yaw - a.yaw_offset), self._vx, self._vy)
        vx, vy = self._vx + ax * dt, self._vy + ay * dt
        mx, my = self._world_velocity(nav)
        k = 1.0 - math.exp(-dt / self.cfg.velocity_filter_s)
        vx, vy = vx + k * (mx - vx), vy + k * (my - vy)
        self._x += 0.5 * (self._vx + vx) * dt
        self._y += 0.5 * (self._vy + vy) * dt
        self._vx, self._vy = vx, vy
        self._t_ns = nav.t_sample_ns

    def _acceleration(self, roll: float, pitch: float, yaw: float, vx: float, vy: float) -> tuple[float, float]:
        """[m/s²] The model's horizontal acceleration (world): g·h(φ, θ, ψ) − drag·v + the anchor's disturbance."""
        a = self.anchor
        dx, dy = (a.disturbance_x, a.disturbance_y) if a is not None else (0.0, 0.0)
        m = self.model
        c, sn = math.cos(yaw), math.sin(yaw)
        tp, tr = math.tan(pitch), math.tan(roll) / math.cos(pitch)
        return (
            GRAVITY_M_S2 * (c * tp + sn * tr) - m.speed_drag_1_s * vx + dx,
            GRAVITY_M_S2 * (sn * tp - c * tr) - m.speed_drag_1_s * vy + dy,
        )

    def _world_velocity(self, nav: Navdata) -> tuple[float, float]:
        assert self.anchor is not None
        vhx, vhy = heading_velocity(nav)
        return rotate(vhx - self.bias_x, vhy - self.bias_y, nav.yaw - self.anchor.yaw_offset)

    # --- output ---------------------------------------------------------------------------------------------------

    def since_anchor_s(self, now_ns: int) -> float:
        """[s] How old the anchor is (inf without one)."""
        return math.inf if self.anchor is None else (now_ns - self.anchor.t_sample_ns) / NS_PER_S

    def estimate(self, nav: Navdata, now_ns: int) -> FusionState | None:
        """The dead-reckoned state as a FusionState (at the navdata sample's time, predicted to now + horizon), or
        None without an anchor."""
        a = self.anchor
        if a is None:
            return None
        self.advance(nav)
        yaw = wrap_angle(nav.yaw - a.yaw_offset)
        vx, vy = self._vx, self._vy
        z = a.state.z if self.floor_z is None or not nav.altitude > 0.0 else self.floor_z + nav.altitude
        yaw_rate = nav.gyro_body.z if nav.gyro_body is not None else 0.0
        now_state = StateVector(
            x=self._x, y=self._y, z=z, vx=vx, vy=vy, vz=0.0, roll=nav.roll, pitch=nav.pitch, yaw=yaw, yaw_rate=yaw_rate
        )
        t_pred = now_ns + self._horizon_ns
        predicted = self._predict(now_state, nav.t_sample_ns, t_pred)
        t = max(nav.t_sample_ns - a.t_sample_ns, 0) / NS_PER_S
        grow = (self.cfg.drift_sigma_m_s * t) ** 2
        cov = list(a.covariance)
        cov[0] += grow
        cov[STATE_DIM + 1] += grow
        return msgspec.structs.replace(
            a,
            t_sample_ns=nav.t_sample_ns,
            state=now_state,
            predicted=predicted,
            t_predicted_ns=t_pred,
            covariance=cov,
        )

    def _command_at(self, t_ns: int) -> SentCommand | None:
        """The command in force at t_ns: the newest sent at least `command_delay_s` before it."""
        due = t_ns - round(self.model.command_delay_s * NS_PER_S)
        for c in reversed(self._commands):
            if c.t_ns <= due:
                return c
        return None

    def _predict(self, s: StateVector, t0_ns: int, t1_ns: int) -> StateVector:
        """Carry `s` from t0 to t1 through the model (module docstring): tilt lag to the command in force, thrust
        tilt, drag, the disturbance; yaw at its rate; z held."""
        m = self.model
        x, y, vx, vy, roll, pitch = s.x, s.y, s.vx, s.vy, s.roll, s.pitch
        yaw = s.yaw
        t = t0_ns
        while t < t1_ns:
            h_ns = min(round(PREDICT_STEP_S * NS_PER_S), t1_ns - t)
            h = h_ns / NS_PER_S
            cmd = self._command_at(t)
            if cmd is not None:
                k = 1.0 - math.exp(-h / m.tilt_time_constant_s)
                roll += k * (m.euler_angle_max_rad * cmd.roll - roll)
                pitch += k * (m.euler_angle_max_rad * cmd.pitch - pitch)
            ax, ay = self._acceleration(roll, pitch, yaw, vx, vy)
            x += vx * h + 0.5 * ax * h * h
            y += vy * h + 0.5 * ay * h * h
            vx += ax * h
            vy += ay * h
            yaw = wrap_angle(yaw + s.yaw_rate * h)
            t += h_ns
        return StateVector(x=x, y=y, z=s.z, vx=vx, vy=vy, vz=0.0, roll=roll, pitch=pitch, yaw=yaw, yaw_rate=s.yaw_rate)
