"""The simulated drone's sensors and onboard estimates: what the firmware believes and what navdata carries.

Role: `SimDrone` (drone.py) calls `Sensors.update` once per physics step, after the dynamics (single thread,
simulation time). Two kinds of output:

- the **firmware's estimates** (project frame, SI), read by firmware.py to fly: `est_roll`/`est_pitch` (the fused
  attitude, with its trim error and slow bias: the firmware levels on it, so the true attitude is off by
  `attitude_error_*`), `est_yaw` (arbitrary zero, drifting), `altitude_m` (ultrasound), `v_est_x`/`v_est_y` (the
  bottom-camera optical-flow speed in the heading frame, or the aerodynamic-model fallback without texture),
  `vision_ok`;
- `readings`, a `SensorReadings` in the drone's **native units and frame** (milli-degrees, mm, mm/s, mg, deg/s;
  body x forward, y right, z down; yaw > 0 clockwise), which go into navdata packets as they are.

Noise models (values and sources in config.SensorConfig): roll/pitch = truth + trim error (until AT*FTRIM) +
Ornstein-Uhlenbeck bias + white noise; yaw = truth + random zero + constant drift rate + random walk + white noise;
ultrasound at 25 Hz (sample and hold) with a minimum range (243 mm on the ground, as the real capture) and white
noise, deaf beyond its range (barometric altitude then); velocity = (1 + scale error)·truth (delayed by the flow
pipeline) + OU bias (σ 0.03 m/s) + correlated noise (σ 0.1 m/s, growing as 1/√quality), replaced by the firmware's
drag model (which cannot see wind) where the floor texture quality is below `texture_min_quality` or the drone is
too high; accelerometer/gyro with constant bias, white noise and rotor vibration while the motors run, and no
accelerations at all before the first take-off unless configured; magnetometer (Earth field + hard iron + noise);
barometer (barometric formula + noise). The velocity bias makes navdata dead reckoning drift tens of cm in 20 s
(median 0.39 m over 10 seeds, hovering indoors; tests/unit/test_sim_sensors.py), as the real one does.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import Final, NamedTuple

import numpy as np
import numpy.typing as npt

from dronestab.rotations import wrap_angle
from services.sim.config import DEG, GRAVITY_M_S2, AirframeConfig, SensorConfig
from services.sim.dynamics import Dynamics
from services.sim.wind import NormalStream, OrnsteinUhlenbeck, Stream, rng_for

FloorHeight = Callable[[float, float], float]
"""(x, y) [m, world] -> floor height [m, world z] below that point."""
FloorTexture = Callable[[float, float], float]
"""(x, y) [m, world] -> floor texture quality for optical flow in [0, 1] (0 bare, 1 richly textured)."""

MG_PER_M_S2: Final = 1000.0 / GRAVITY_M_S2
BARO_EXPONENT: Final = 5.25588  # barometric formula (ISA troposphere)
BARO_SCALE_1_M: Final = 2.25577e-5
SCALE_ERROR_CLIP_SIGMAS: Final = 2.5


def flat_floor(x: float, y: float) -> float:
    """The default floor: flat at world z = 0."""
    return 0.0


def textured_floor(x: float, y: float) -> float:
    """The default floor texture: good everywhere."""
    return 1.0


class SensorReadings(NamedTuple):
    """One navdata sample in the drone's native units and frame (x forward, y right, z down; yaw > 0 clockwise)."""

    theta_mdeg: float  # pitch, > 0 nose up
    phi_mdeg: float  # roll, > 0 right side down
    psi_mdeg: float  # yaw in [-180000, 180000), > 0 clockwise, arbitrary zero
    altitude_mm: int  # the firmware's altitude above the floor (the drone reports 0 while landed: see drone.py)
    altitude_raw_mm: int  # ultrasound reading (243 mm on the ground: its minimum range)
    altitude_vz_mm_s: float  # vertical speed estimate, > 0 up (the altitude option's altitude_vz)
    ultrasound_deaf: bool  # beyond the ultrasound's range (state bit 21)
    vx_mm_s: float  # heading-frame horizontal speed, forward
    vy_mm_s: float  # heading-frame horizontal speed, right
    vz_mm_s: float  # always 0.0, as the AR.Drone 2's demo vz
    vision_ok: bool  # the bottom camera measures the speed (else the drag model does)
    phys_accs_mg: tuple[float, float, float]  # accelerometer, native body frame; zeros before the first take-off
    phys_gyros_deg_s: tuple[float, float, float]  # gyro, native body frame
    theta_a_mdeg: float  # pitch from the accelerometer alone (euler_angles option)
    phi_a_mdeg: float  # roll from the accelerometer alone
    magneto_mg: tuple[float, float, float]  # magnetometer raw, native body frame
    magneto_rectified_mg: tuple[float, float, float]  # raw minus the calibrated offset
    magneto_offset_mg: tuple[float, float, float]  # the calibrated hard-iron offset (0 before calibration)
    magneto_counts: tuple[int, int, int]  # raw as int16 (1 count = 1 mG here)
    heading_magneto_unwrapped_deg: float  # magnetic heading, clockwise from magnetic north, unwrapped
    heading_gyro_unwrapped_deg: float  # gyro-integrated heading since boot, clockwise, unwrapped
    heading_fusion_unwrapped_deg: float  # the fused heading = psi, unwrapped
    pressure_pa: int  # barometer
    pressure_temperature_raw: int  # [0.1 °C as sent]
    wind_speed_m_s: float  # the firmware's wind estimate (0 on the ground)
    wind_angle_deg: float  # direction the wind comes from, clockwise from the nose (0 on the ground)
    drone_time_s: float  # seconds since boot (arbitrary start)


class Sensors:
    """All sensors and the firmware's estimates of one simulated drone (see module docstring)."""

    def __init__(self, config: SensorConfig, airframe: AirframeConfig, seed: int, h: float, yaw0_rad: float) -> None:
        self.config = config
        self.airframe = airframe
        self.h = h
        c = config
        setup = rng_for(seed, Stream.SENSOR_SETUP)
        self._events = NormalStream(rng_for(seed, Stream.EVENTS))
        self._events_uniform = rng_for(seed, Stream.EVENTS_UNIFORM)
        # Per-run constants (always drawn in this order, whatever the config).
        trim = setup.standard_normal(2) * c.trim_error_deg * DEG
        self.trim_roll, self.trim_pitch = float(trim[0]), float(trim[1])
        self.yaw_zero = float(setup.uniform(-math.pi, math.pi)) if c.yaw_zero_random else 0.0
        _ = setup.uniform()  # reserved
        self.yaw_drift_rate = float(setup.standard_normal()) * c.yaw_drift_deg_per_min * DEG / 60.0  # [rad/s]
        scale = float(setup.standard_normal()) * c.velocity_scale_error
        clip = SCALE_ERROR_CLIP_SIGMAS * c.velocity_scale_error
        self.velocity_scale = 1.0 + min(max(scale, -clip), clip)
        self.accel_bias_mg = _vec3(setup.standard_normal(3) * c.accel_bias_mg)
        self.gyro_bias_deg_s = _vec3(setup.standard_normal(3) * c.gyro_bias_deg_s)
        self.hard_iron_mg = _vec3(setup.standard_normal(3) * c.magneto_hard_iron_mg)
        north = float(setup.uniform(-math.pi, math.pi))
        self.magnetic_north = c.magnetic_north_world_rad if c.magnetic_north_world_rad is not None else north
        self.clock_start_s = float(setup.uniform(c.drone_clock_start_min_s, c.drone_clock_start_max_s))

        # Random processes, each on its own stream.
        self._att_n = NormalStream(rng_for(seed, Stream.ATTITUDE))
        self._yaw_n = NormalStream(rng_for(seed, Stream.YAW))
        self._us_n = NormalStream(rng_for(seed, Stream.ULTRASOUND))
        self._vel_n = NormalStream(rng_for(seed, Stream.VELOCITY))
        self._imu_n = NormalStream(rng_for(seed, Stream.IMU))
        self._mag_n = NormalStream(rng_for(seed, Stream.MAGNETO))
        self._baro_n = NormalStream(rng_for(seed, Stream.PRESSURE))
        bias_sigma = c.attitude_bias_deg * DEG
        self._att_bias = [
            OrnsteinUhlenbeck(bias_sigma, c.attitude_bias_correlation_s, self._att_n.next()) for _ in range(2)
        ]
        self._vel_bias = [
            OrnsteinUhlenbeck(c.velocity_bias_m_s, c.velocity_bias_correlation_s, self._vel_n.next()) for _ in range(2)
        ]
        tau_n = c.velocity_noise_correlation_s
        self._vel_noise: list[OrnsteinUhlenbeck] | None = (
            [OrnsteinUhlenbeck(c.velocity_noise_m_s, tau_n, self._vel_n.next()) for _ in range(2)]
            if tau_n > 0.0
            else None
        )
        self._yaw_walk = 0.0
        self._vel_delay: deque[tuple[float, float]] = deque(maxlen=max(1, round(c.velocity_latency_s / h) + 1))
        self._us_period_s = 1.0 / c.ultrasound_rate_hz
        self._us_timer_s = self._us_period_s  # sample at the first update
        self._yaw0 = yaw0_rad

        # State visible to the firmware (project frame, SI).
        self.t_s = 0.0
        self.est_roll = self.est_pitch = 0.0
        self.attitude_error_roll = self.attitude_error_pitch = 0.0
        self.est_yaw = wrap_angle(yaw0_rad + self.yaw_zero)
        self.altitude_m = 0.0
        self.est_vz = 0.0
        self.altitude_raw_m = c.ultrasound_min_range_m
        self.ultrasound_deaf = False
        self.v_est_x = self.v_est_y = 0.0
        self.vision_ok = True
        self.has_flown = False
        self.magneto_calibrated = True
        # Unwrapping of the heading outputs.
        self._psi_prev = 0.0
        self._psi_turns = 0
        self._mag_prev = 0.0
        self._mag_turns = 0
        self._true_yaw_prev = yaw0_rad
        self._gyro_heading = 0.0
        self.readings: SensorReadings | None = None

    # --- events from the firmware -----------------------------------------------------------------------------

    def flat_trim(self) -> None:
        """AT*FTRIM on the ground: the level reference is re-measured, leaving only a small residual."""
        sigma = self.config.trim_residual_deg * DEG
        self.trim_roll = self._events.next() * sigma
        self.trim_pitch = self._events.next() * sigma

    def on_takeoff(self) -> None:
        """The firmware starts a take-off: accelerations are reported from now on; the yaw zero may jump."""
        self.has_flown = True
        jump = self.config.takeoff_yaw_jump_max_deg * DEG
        if jump > 0.0:
            self.yaw_zero = wrap_angle(self.yaw_zero + float(self._events_uniform.uniform(-jump, jump)))

    def magneto_calibration_done(self) -> None:
        self.magneto_calibrated = True

    # --- per step ---------------------------------------------------------------------------------------------

    def update(
        self,
        t_s: float,
        dyn: Dynamics,
        floor: FloorHeight,
        texture: FloorTexture,
        airborne: bool,
        equivalent_wind: tuple[float, float, float],
    ) -> None:
        """Measure the state `dyn` at simulation time `t_s` (after the step). `airborne` is the firmware's belief
        (it reports zero speed and altitude while landed); `equivalent_wind` [m/s, world] feeds the wind option."""
        c = self.config
        h = self.h
        self.t_s = t_s
        floor_z = floor(dyn.x, dyn.y)
        height = dyn.height_above(floor_z)

        # Attitude.
        self._att_bias[0].step(h, self._att_n.next())
        self._att_bias[1].step(h, self._att_n.next())
        self.attitude_error_roll = self.trim_roll + self._att_bias[0].value
        self.attitude_error_pitch = self.trim_pitch + self._att_bias[1].value
        self.est_roll = dyn.roll + self.attitude_error_roll
        self.est_pitch = dyn.pitch + self.attitude_error_pitch
        att_noise = c.attitude_noise_deg * DEG
        rep_roll = self.est_roll + att_noise * self._att_n.next()
        rep_pitch = self.est_pitch + att_noise * self._att_n.next()

        # Yaw.
        self._yaw_walk += c.yaw_random_walk_deg_sqrt_s * DEG * math.sqrt(h) * self._yaw_n.next()
        yaw_error = self.yaw_zero + self.yaw_drift_rate * t_s + self._yaw_walk
        self.est_yaw = wrap_angle(dyn.yaw + yaw_error)
        rep_yaw = wrap_angle(self.est_yaw + c.yaw_noise_deg * DEG * self._yaw_n.next())

        # Ultrasound (sample and hold), barometric fallback beyond range.
        self._us_timer_s += h
        if self._us_timer_s >= self._us_period_s - 1e-9:
            self._us_timer_s -= self._us_period_s
            n = self._us_n.next()
            self.ultrasound_deaf = height > c.ultrasound_max_range_m
            self.altitude_raw_m = max(height, c.ultrasound_min_range_m) + c.ultrasound_noise_m * n
        baro_n = self._baro_n.next()
        if self.ultrasound_deaf:
            self.altitude_m = height + c.barometer_altitude_noise_m * baro_n
        else:
            self.altitude_m = self.altitude_raw_m
        self.est_vz = dyn.vz + c.vertical_speed_noise_m_s * self._us_n.next()
        vz_est = self.est_vz

        # Velocity: optical flow (delayed truth, scale, bias, noise) or the drag-model fallback.
        cy, sy = math.cos(dyn.yaw), math.sin(dyn.yaw)
        self._vel_delay.append((cy * dyn.vx + sy * dyn.vy, -sy * dyn.vx + cy * dyn.vy))
        true_vx, true_vy = self._vel_delay[0]
        bx = self._vel_bias[0].step(h, self._vel_n.next())
        by = self._vel_bias[1].step(h, self._vel_n.next())
        if self._vel_noise is not None:
            nx = self._vel_noise[0].step(h, self._vel_n.next())
            ny = self._vel_noise[1].step(h, self._vel_n.next())
        else:
            nx = c.velocity_noise_m_s * self._vel_n.next()
            ny = c.velocity_noise_m_s * self._vel_n.next()
        quality = min(1.0, max(0.0, float(texture(dyn.x, dyn.y))))
        self.vision_ok = quality >= c.texture_min_quality and height <= c.flow_max_height_m and quality > 0.0
        if not airborne:
            self.v_est_x = c.landed_velocity_noise_m_s * nx / max(c.velocity_noise_m_s, 1e-9)
            self.v_est_y = c.landed_velocity_noise_m_s * ny / max(c.velocity_noise_m_s, 1e-9)
        elif self.vision_ok:
            gain = 1.0 / math.sqrt(quality)
            self.v_est_x = self.velocity_scale * true_vx + bx + gain * nx
            self.v_est_y = self.velocity_scale * true_vy + by + gain * ny
        else:
            # The firmware's aerodynamic model: a = g·tan(tilt) − k·v, on its own (biased) attitude; blind to wind.
            k = self.airframe.rotor_drag_per_mass_1_s
            ax = GRAVITY_M_S2 * math.tan(self.est_pitch) - k * self.v_est_x
            ay = -GRAVITY_M_S2 * math.tan(self.est_roll) - k * self.v_est_y
            self.v_est_x += ax * h
            self.v_est_y += ay * h

        # IMU, native frame (x fwd, y right, z down).
        fx, fy, fz = dyn.specific_force_body()
        vib = dyn.motors_on
        a_sigma = math.hypot(c.accel_noise_mg, c.accel_vibration_mg) if vib else c.accel_noise_mg
        g_sigma = math.hypot(c.gyro_noise_deg_s, c.gyro_vibration_deg_s) if vib else c.gyro_noise_deg_s
        ab, gb = self.accel_bias_mg, self.gyro_bias_deg_s
        imu = self._imu_n
        acc = (
            fx * MG_PER_M_S2 + ab[0] + a_sigma * imu.next(),
            -fy * MG_PER_M_S2 + ab[1] + a_sigma * imu.next(),
            -fz * MG_PER_M_S2 + ab[2] + a_sigma * imu.next(),
        )
        wx, wy, wz = dyn.omega_body()
        gyro = (
            math.degrees(wx) + gb[0] + g_sigma * imu.next(),
            -math.degrees(wy) + gb[1] + g_sigma * imu.next(),
            -math.degrees(wz) + gb[2] + g_sigma * imu.next(),
        )
        theta_a = math.atan2(acc[0], math.hypot(acc[1], acc[2]))
        phi_a = math.atan2(-acc[1], -acc[2])
        reported_acc = acc if (self.has_flown or c.accelerations_before_takeoff) else (0.0, 0.0, 0.0)

        # Magnetometer: Earth field (world z up) into the native body frame, plus hard iron and noise.
        mag_h, mag_d = c.magnetic_field_horizontal_mg, c.magnetic_field_down_mg
        bwx = mag_h * math.cos(self.magnetic_north)
        bwy = mag_h * math.sin(self.magnetic_north)
        bwz = -mag_d
        cr, sr = math.cos(dyn.roll), math.sin(dyn.roll)
        cp, sp = math.cos(dyn.pitch), math.sin(dyn.pitch)
        mbx = (cy * cp) * bwx + (sy * cp) * bwy + (-sp) * bwz
        mby = (cy * sp * sr - sy * cr) * bwx + (sy * sp * sr + cy * cr) * bwy + (cp * sr) * bwz
        mbz = (cy * sp * cr + sy * sr) * bwx + (sy * sp * cr - cy * sr) * bwy + (cp * cr) * bwz
        hi = self.hard_iron_mg
        mn = c.magneto_noise_mg
        mag = (
            mbx + hi[0] + mn * self._mag_n.next(),
            -mby + hi[1] + mn * self._mag_n.next(),
            -mbz + hi[2] + mn * self._mag_n.next(),
        )
        offset = hi if self.magneto_calibrated else (0.0, 0.0, 0.0)
        rectified = (mag[0] - offset[0], mag[1] - offset[1], mag[2] - offset[2])
        counts = (_int16(mag[0]), _int16(mag[1]), _int16(mag[2]))

        # Headings (clockwise, degrees, unwrapped).
        psi_deg = -math.degrees(rep_yaw)
        self._psi_turns += _turns(self._psi_prev, psi_deg)
        self._psi_prev = psi_deg
        mag_heading = math.degrees(wrap_angle(self.magnetic_north - dyn.yaw))
        self._mag_turns += _turns(self._mag_prev, mag_heading)
        self._mag_prev = mag_heading
        d_yaw = wrap_angle(dyn.yaw - self._true_yaw_prev)
        self._true_yaw_prev = dyn.yaw
        self._gyro_heading += -math.degrees(d_yaw) + gb[2] * h

        # Barometer (at the drone's world height).
        pressure = c.sea_level_pressure_pa * (1.0 - BARO_SCALE_1_M * dyn.z) ** BARO_EXPONENT
        pressure += c.pressure_noise_pa * baro_n

        # Wind estimate (heading frame), only in the air.
        if airborne:
            wx_h = cy * equivalent_wind[0] + sy * equivalent_wind[1]
            wy_h = -sy * equivalent_wind[0] + cy * equivalent_wind[1]
            wind_speed = math.hypot(wx_h, wy_h)
            wind_angle = math.degrees(math.atan2(wy_h, -wx_h)) if wind_speed > 0.0 else 0.0
        else:
            wind_speed = wind_angle = 0.0

        self.readings = SensorReadings(
            theta_mdeg=-rep_pitch * 180_000.0 / math.pi,
            phi_mdeg=rep_roll * 180_000.0 / math.pi,
            psi_mdeg=psi_deg * 1000.0 if psi_deg < 180.0 else -180_000.0,
            altitude_mm=round(self.altitude_m * 1000.0),
            altitude_raw_mm=round(self.altitude_raw_m * 1000.0),
            altitude_vz_mm_s=vz_est * 1000.0 if airborne else 0.0,
            ultrasound_deaf=self.ultrasound_deaf,
            vx_mm_s=self.v_est_x * 1000.0,
            vy_mm_s=-self.v_est_y * 1000.0,
            vz_mm_s=0.0,
            vision_ok=self.vision_ok,
            phys_accs_mg=reported_acc,
            phys_gyros_deg_s=gyro,
            theta_a_mdeg=math.degrees(theta_a) * 1000.0,
            phi_a_mdeg=math.degrees(phi_a) * 1000.0,
            magneto_mg=mag,
            magneto_rectified_mg=rectified,
            magneto_offset_mg=offset,
            magneto_counts=counts,
            heading_magneto_unwrapped_deg=mag_heading + 360.0 * self._mag_turns,
            heading_gyro_unwrapped_deg=self._gyro_heading,
            heading_fusion_unwrapped_deg=psi_deg + 360.0 * self._psi_turns,
            pressure_pa=round(pressure),
            pressure_temperature_raw=c.pressure_temperature_raw,
            wind_speed_m_s=wind_speed,
            wind_angle_deg=wind_angle,
            drone_time_s=self.clock_start_s + t_s,
        )


def _turns(prev_deg: float, now_deg: float) -> int:
    """-1, 0 or +1: how an angle in [-180, 180) wrapped between two samples (for unwrapping)."""
    d = now_deg - prev_deg
    if d > 180.0:
        return -1
    if d < -180.0:
        return 1
    return 0


def _vec3(a: npt.NDArray[np.float64]) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def _int16(v: float) -> int:
    return max(-32768, min(32767, round(v)))
