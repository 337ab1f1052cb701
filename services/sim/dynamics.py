"""Translational rigid-body dynamics of the AR.Drone 2 under its firmware's closed inner loops (simulation time).

Role: `SimDrone` (drone.py) calls `Dynamics.step` once per fixed physics step (single thread). The firmware
(firmware.py) decides *what* the drone should do as a `Setpoint` (tilt angles, yaw rate, vertical speed, motors
on/off); this module is the airframe plus the inner loops that the firmware runs at ~1 kHz on the real drone,
represented as the first-order closed-loop lags identified by tum_ardrone (ANCHORS.md): roll/pitch τ 0.143 s,
yaw rate τ 0.04 s, vertical speed τ 1.25 s.

Model (world frame z up; body x forward, y left, z up; attitude R = Rz(yaw)·Ry(pitch)·Rx(roll), so roll > 0 is
right side down and pitch > 0 nose down):

    thrust T = m·(g + (vz_ref − vz)/τ_vz) / (cos roll · cos pitch), clipped to [0, T_max]  (the vertical-speed
               loop with tilt compensation; motors off → T = 0)
    m·a = T·R·e_z − m·g·e_z − k_r·(T/mg)·m·(v − w)_xy − c_b·|v − w|·(v − w) + m·d + F_hand

with w the mean wind (air velocity), k_r the rotor drag per unit mass (tum c1 = 0.58 1/s: speed τ = 1.72 s),
c_b the quadratic body drag, d the gust/turbulence acceleration (wind.py) and F_hand a push. At small tilt and
hover thrust this is tum's model: horizontal steady speed ≈ g·tan(tilt)/k_r.

Integration: attitude lags are discretised exactly (exponential), translation by semi-implicit Euler (velocity
first, then position) at the fixed step — stable for every lag ≥ the step. Ground: the body reference point never
goes below floor + `landed_height_m`; an impact stops the vertical speed (inelastic); while resting (thrust does
not lift) Coulomb friction brakes sliding and the hull lies flat.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from dronestab.rotations import wrap_angle
from services.sim.config import GRAVITY_M_S2, AirframeConfig, InnerLoopConfig, PushConfig

MIN_TILT_COS: Final = 0.5
"""Tilt compensation of the thrust stops growing beyond 60° of combined tilt (cos = 0.5)."""


@dataclass(frozen=True, slots=True)
class Setpoint:
    """What the firmware asks of the inner loops, project frame (see module docstring)."""

    motors_on: bool
    roll_rad: float = 0.0  # [rad] > 0 right side down
    pitch_rad: float = 0.0  # [rad] > 0 nose down (accelerates forward)
    yaw_rate_rad_s: float = 0.0  # [rad/s] > 0 counter-clockwise seen from above
    vz_m_s: float = 0.0  # [m/s] world vertical speed, > 0 up


MOTORS_OFF: Final = Setpoint(motors_on=False)


def body_rates(
    roll: float, pitch: float, roll_rate: float, pitch_rate: float, yaw_rate: float
) -> tuple[float, float, float]:
    """[rad/s] Body angular velocity (x, y, z) from ZYX Euler angles and their rates."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    return (
        roll_rate - yaw_rate * sp,
        pitch_rate * cr + yaw_rate * cp * sr,
        -pitch_rate * sr + yaw_rate * cp * cr,
    )


class _HandPush:
    """A hand dragging the drone by `d` along a minimum-jerk path over `duration_s`, with a stiff PD grip."""

    __slots__ = ("d", "elapsed_s", "p0")

    def __init__(self, p0: tuple[float, float, float], d: tuple[float, float, float]) -> None:
        self.p0 = p0
        self.d = d
        self.elapsed_s = 0.0


class Dynamics:
    """State and integration of the drone's body. Units SI, world frame z up, project body frame."""

    def __init__(
        self,
        airframe: AirframeConfig,
        inner: InnerLoopConfig,
        push: PushConfig,
        *,
        position: tuple[float, float, float],
        yaw_rad: float = 0.0,
    ) -> None:
        self.airframe = airframe
        self.inner = inner
        self.push_config = push
        self.x, self.y, self.z = (float(c) for c in position)
        self.vx = self.vy = self.vz = 0.0
        self.roll = self.pitch = 0.0
        self.yaw = wrap_angle(yaw_rad)
        self.roll_rate = self.pitch_rate = self.yaw_rate = 0.0  # [rad/s] Euler-angle rates
        self.ax = self.ay = 0.0
        self.az = 0.0  # [m/s²] world acceleration of the last step (after contact)
        self.thrust_n = 0.0
        self.in_contact = True
        self.last_impact_speed_m_s = 0.0
        self.motors_on = False
        self._push: _HandPush | None = None
        self._h = -1.0
        self._alpha_tilt = self._alpha_yaw = self._alpha_settle = 0.0
        w = push.stiffness_hz * 2.0 * math.pi
        self._hand_kp = w * w
        self._hand_kd = 2.0 * push.damping_ratio * w

    # --- disturbances -----------------------------------------------------------------------------------------

    def push_velocity(self, dvx: float, dvy: float, dvz: float = 0.0) -> None:
        """An impulse: change the velocity by (dvx, dvy, dvz) m/s (world frame) at once."""
        self.vx += dvx
        self.vy += dvy
        self.vz += dvz

    def start_push(self, dx: float, dy: float, dz: float = 0.0) -> None:
        """A hand starts moving the drone by (dx, dy, dz) m (world frame) over `PushConfig.duration_s`; it replaces
        a push still in progress."""
        self._push = _HandPush((self.x, self.y, self.z), (dx, dy, dz))

    @property
    def pushing(self) -> bool:
        return self._push is not None

    def _hand_accel(self, h: float) -> tuple[float, float, float]:
        push = self._push
        if push is None:
            return (0.0, 0.0, 0.0)
        duration = self.push_config.duration_s
        tau = min(1.0, push.elapsed_s / duration)
        s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration
        dds = (60 * tau - 180 * tau**2 + 120 * tau**3) / (duration * duration)
        kp, kd = self._hand_kp, self._hand_kd
        acc = [
            dds * d + kp * (p0 + s * d - p) + kd * (ds * d - v)
            for d, p0, p, v in zip(push.d, push.p0, (self.x, self.y, self.z), (self.vx, self.vy, self.vz), strict=True)
        ]
        norm = math.sqrt(acc[0] ** 2 + acc[1] ** 2 + acc[2] ** 2)
        limit = self.push_config.max_accel_m_s2
        if norm > limit:
            acc = [a * limit / norm for a in acc]
        push.elapsed_s += h
        if push.elapsed_s >= duration - 1e-12:
            self._push = None
        return (acc[0], acc[1], acc[2])

    # --- integration ------------------------------------------------------------------------------------------

    def _coefficients(self, h: float) -> None:
        if h != self._h:
            self._h = h
            self._alpha_tilt = 1.0 - math.exp(-h / self.inner.tilt_time_constant_s)
            self._alpha_yaw = 1.0 - math.exp(-h / self.inner.yaw_rate_time_constant_s)
            self._alpha_settle = 1.0 - math.exp(-h / self.airframe.landed_settle_time_s)

    def step(
        self,
        h: float,
        sp: Setpoint,
        air_velocity: tuple[float, float, float],
        disturbance_accel: tuple[float, float, float],
        floor_z: float,
    ) -> None:
        """Advance by `h` seconds under setpoint `sp`, the mean wind `air_velocity` [m/s] and the gust/turbulence
        `disturbance_accel` [m/s²] (world frame), over a floor at height `floor_z` [m] below the drone."""
        af = self.airframe
        g = GRAVITY_M_S2
        m = af.mass_kg
        self._coefficients(h)
        self.motors_on = sp.motors_on

        # Attitude: the inner loops (first-order lags) in the air; flat on the floor; frozen when falling unpowered.
        roll0, pitch0 = self.roll, self.pitch
        if self.in_contact and (not sp.motors_on or self.thrust_n < m * g):
            a = self._alpha_settle
            self.roll -= self.roll * a
            self.pitch -= self.pitch * a
            self.yaw_rate -= self.yaw_rate * a
        elif sp.motors_on:
            a = self._alpha_tilt
            self.roll += (sp.roll_rad - self.roll) * a
            self.pitch += (sp.pitch_rad - self.pitch) * a
            self.yaw_rate += (sp.yaw_rate_rad_s - self.yaw_rate) * self._alpha_yaw
        self.roll_rate = (self.roll - roll0) / h
        self.pitch_rate = (self.pitch - pitch0) / h
        self.yaw = wrap_angle(self.yaw + self.yaw_rate * h)

        cr, sr = math.cos(self.roll), math.sin(self.roll)
        cp, sp_ = math.cos(self.pitch), math.sin(self.pitch)
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)

        # Thrust: the vertical-speed loop with tilt compensation.
        if sp.motors_on:
            vz_ref = sp.vz_m_s * (self.inner.descent_speed_gain if sp.vz_m_s < 0.0 else 1.0)
            a_cmd = (vz_ref - self.vz) / self.inner.vertical_speed_time_constant_s
            thrust = m * (g + a_cmd) / max(MIN_TILT_COS, cr * cp)
            thrust = min(max(thrust, 0.0), af.max_thrust_to_weight * m * g)
        else:
            thrust = 0.0
        self.thrust_n = thrust

        # Forces per unit mass.
        b3x = cy * sp_ * cr + sy * sr
        b3y = sy * sp_ * cr - cy * sr
        b3z = cp * cr
        t_m = thrust / m
        rx = self.vx - air_velocity[0]
        ry = self.vy - air_velocity[1]
        rz = self.vz - air_velocity[2]
        k_rotor = af.rotor_drag_per_mass_1_s * thrust / (m * g)
        k_body = af.body_drag_kg_m * math.sqrt(rx * rx + ry * ry + rz * rz) / m
        hx, hy, hz = self._hand_accel(h)
        ax = t_m * b3x - k_rotor * rx - k_body * rx + disturbance_accel[0] + hx
        ay = t_m * b3y - k_rotor * ry - k_body * ry + disturbance_accel[1] + hy
        az = t_m * b3z - g - k_body * rz + disturbance_accel[2] + hz

        # Semi-implicit Euler.
        vx0, vy0, vz0 = self.vx, self.vy, self.vz
        self.vx += ax * h
        self.vy += ay * h
        self.vz += az * h
        self.x += self.vx * h
        self.y += self.vy * h
        self.z += self.vz * h

        # Ground contact.
        rest_z = floor_z + af.landed_height_m
        if self.z <= rest_z:
            self.z = rest_z
            if self.vz < 0.0:
                if not self.in_contact:
                    self.last_impact_speed_m_s = -self.vz
                self.vz = 0.0
            self.in_contact = True
            normal_per_mass = -az  # what the floor must supply to stop the fall
            if normal_per_mass > 0.0:
                speed = math.hypot(self.vx, self.vy)
                brake = af.ground_friction * normal_per_mass * h
                if speed <= brake:
                    self.vx = self.vy = 0.0
                else:
                    f = 1.0 - brake / speed
                    self.vx *= f
                    self.vy *= f
        else:
            self.in_contact = False
        self.ax = (self.vx - vx0) / h
        self.ay = (self.vy - vy0) / h
        self.az = (self.vz - vz0) / h

    # --- views ------------------------------------------------------------------------------------------------

    def omega_body(self) -> tuple[float, float, float]:
        """[rad/s] Body angular velocity (x, y, z)."""
        return body_rates(self.roll, self.pitch, self.roll_rate, self.pitch_rate, self.yaw_rate)

    def specific_force_body(self) -> tuple[float, float, float]:
        """[m/s²] What an ideal accelerometer reads, body frame (x fwd, y left, z up): R^T·(a − g_world)."""
        fx, fy, fz = self.ax, self.ay, self.az + GRAVITY_M_S2
        cr, sr = math.cos(self.roll), math.sin(self.roll)
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)
        # R^T rows are R's columns.
        bx = (cy * cp) * fx + (sy * cp) * fy + (-sp) * fz
        by = (cy * sp * sr - sy * cr) * fx + (sy * sp * sr + cy * cr) * fy + (cp * sr) * fz
        bz = (cy * sp * cr + sy * sr) * fx + (sy * sp * cr - cy * sr) * fy + (cp * cr) * fz
        return (bx, by, bz)

    def height_above(self, floor_z: float) -> float:
        """[m] Height of the hull's bottom above a floor at `floor_z` (0 when landed)."""
        return self.z - floor_z - self.airframe.landed_height_m
