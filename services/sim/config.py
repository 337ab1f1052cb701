"""Every constant and tunable of the simulated AR.Drone 2 core, in one place (units in the names, ranges checked).

Role: plain data, no behaviour. `SimDrone` (drone.py) takes a `SimConfig` and a `WindConfig`; the scene files build
their own `WindConfig` (e.g. `HOUSE_FRONTAGE_WIND`). Each field says its unit, its valid range (checked in
`__post_init__`) and **where its value comes from**:

- [spec]     Parrot's AR.Drone 2.0 specifications (mass 420 g with the indoor hull, 380 g with the outdoor hull,
             ~12 min flight, 1000 mAh 3-cell LiPo).
- [proto]    `shared/reference/ARDRONE2_PROTOCOL.md`: firmware defaults (indoor euler_angle_max 12°, control_vz_max
             700 mm/s, control_yaw 100°/s, altitude_max 3000 mm, 50 ms COM_WATCHDOG, 2 s com_watchdog), and the
             ranges of the AR.Drone Developer Guide (euler_angle_max 0–0.52 rad, control_vz_max 200–2000 mm/s,
             control_yaw 0.7–6.11 rad/s, altitude_max ≤ 100 m, ultrasound 22/25 Hz).
- [tum]      tum_ardrone's identified closed-loop model (`shared/reference/ANCHORS.md`): c1..c8 = 0.58, 17.5, 7, 24,
             25, 90, 0.8, 0.6 → tilt τ = 1/c3 = 0.143 s, speed τ = 1/c1 = 1.72 s, yaw-rate τ = 1/c5 = 0.04 s,
             vertical-speed τ = 1/c7 = 1.25 s.
- [anchor]   the hold-limit model in ANCHORS.md: turbulence σ_d 0.05 m/s² with ~1 s correlation indoors, navdata
             velocity noise σ 0.1 m/s and a drifting bias of 0.03 m/s, navdata/commands ≈ 60 ms late, and the
             observed navdata-only drift (≈ 20 cm after 20 s, 0.5–0.9 m after 60 s).
- [paper]    Škoda & Barták 2015 (`shared/reference/000_c416109c5ca67028.txt`): ~60 ms network latency, ~120 ms video
             latency, "the AR Drone 2 does not provide the acceleration measurements before takeoff".
- [capture]  the real landed full-mode navdata packet in `shared/fixtures/navdata_full_landed.bin` (battery 50 % at
             11686 mV, ultrasound raw 243 mm on the ground, accelerometer (80, -33, -942) mg, gyro offsets
             ~0.1 °/s, pressure 101586 Pa, temperature 435, magnetometer radius ~390 mG, drone clock 362 s).
- [physics]  textbook physics (gravity, momentum-theory power ∝ thrust^1.5, the barometric formula, Dryden's
             low-altitude turbulence scale ratios).
- [estimate] our engineering estimate where no source gives a number; each says what it is based on.
- [tuned]    chosen so a measured behaviour of the simulator matches an anchor; each says which.

Each numeric field is `tunable(default, unit, low, high)` (dronestab/tunables.py), checked by `check_tunables` first
in `__post_init__`; the docstring under it repeats the unit and range for the reader.

Frames: world z up; body x forward, y left, z up (the project frame). The navdata outputs are converted to the
drone's native frame (x forward, y right, z down) only in sensors.py / drone.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Final

from dronestab.tunables import check_tunables, tunable

GRAVITY_M_S2: Final = 9.80665  # [m/s²] standard gravity [physics]
DEG: Final = math.pi / 180.0  # [rad per degree]


# --- the airframe -------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class AirframeConfig:
    """Rigid-body and aerodynamic constants of the AR.Drone 2 (translational dynamics, dynamics.py)."""

    mass_kg: float = tunable(0.42, "kg", 0.2, 2.0)
    """[kg] 0.2–2. [spec] 420 g with the indoor hull (the default: the paper flew indoors); 0.38 with the outdoor
    hull."""
    rotor_drag_per_mass_1_s: float = tunable(0.58, "1/s", 0.0, 5.0)
    """[1/s] 0–5. Linear (rotor / blade-flapping) drag per unit mass at hover thrust, scaled by thrust/weight, acting
    on the horizontal air-relative velocity. [tum] c1 = 0.58 → speed τ = 1.72 s, steady speed ≈ g·tan(tilt)·1.72 s
    (tum's 17.5·sin(tilt) m/s)."""
    body_drag_kg_m: float = tunable(0.01, "kg/m", 0.0, 1.0)
    """[kg/m] 0–1. Quadratic body drag ½·ρ·C_d·A on the air-relative velocity, all axes. [estimate] ρ 1.2 kg/m³,
    C_d·A ≈ 0.017 m² for the hull seen edge-on; small enough that the speed τ stays within 10 % of tum's at ≤ 2 m/s."""
    max_thrust_to_weight: float = tunable(1.8, "-", 1.1, 5.0)
    """[-] 1.1–5. Total thrust limit over weight (at `mass_kg`). [estimate] typical of 4 × 15 W brushless motors on a
    420 g frame; only reached in take-off transients and steep climbs."""
    landed_height_m: float = tunable(0.05, "m", 0.0, 0.5)
    """[m] 0–0.5. Height of the body reference point (the IMU, centre of the hull) above the floor when landed.
    [estimate] the AR.Drone 2 body sits ~5 cm above the ground on its hull/feet."""
    ground_friction: float = tunable(0.6, "-", 0.0, 2.0)
    """[-] 0–2. Coulomb friction coefficient of the hull on the floor (sliding when landed). [estimate] plastic/foam
    on a floor."""
    landed_settle_time_s: float = tunable(0.05, "s", 0.001, 1.0)
    """[s] 0.001–1. Time constant with which roll/pitch go flat and yaw rate stops once the drone rests on the floor.
    [estimate]"""

    def __post_init__(self) -> None:
        check_tunables(self, ValueError)


@dataclass(frozen=True, slots=True)
class InnerLoopConfig:
    """The firmware's closed inner loops, as first-order lags (dynamics.py). [tum] identified on the real drone."""

    tilt_time_constant_s: float = tunable(1.0 / 7.0, "s", 0.02, 1.0)
    """[s] 0.02–1. Roll/pitch track their references with this lag. [tum] 1/c3 = 0.143 s."""
    yaw_rate_time_constant_s: float = tunable(1.0 / 25.0, "s", 0.005, 1.0)
    """[s] 0.005–1. Yaw rate tracks its reference with this lag. [tum] 1/c5 = 0.04 s."""
    vertical_speed_time_constant_s: float = tunable(1.0 / 0.8, "s", 0.05, 5.0)
    """[s] 0.05–5. Vertical speed tracks its reference with this lag. [tum] 1/c7 = 1.25 s."""
    descent_speed_gain: float = tunable(1.0, "-", 0.5, 3.0)
    """[-] 0.5–3. Multiplies the commanded descent speed (tum identified k = 2 when descending: its u_z·0.6 m/s up
    but 1.2 m/s down). [estimate] 1.0 keeps the firmware's documented meaning (fraction × control_vz_max both
    ways); set 2.0 to reproduce tum's asymmetry."""

    def __post_init__(self) -> None:
        check_tunables(self, ValueError)


@dataclass(frozen=True, slots=True)
class PushConfig:
    """A hand pushing the drone aside (`SimDrone.push(dx, dy)`): a stiff spring-damper dragging the drone along a
    minimum-jerk path of the requested displacement, then letting go (dynamics.py)."""

    duration_s: float = tunable(0.5, "s", 0.05, 5.0)
    """[s] 0.05–5. Duration of the hand's motion. [estimate] a quick shove by hand (the paper pushes ~20 cm)."""
    stiffness_hz: float = tunable(4.0, "Hz", 0.5, 20.0)
    """[Hz] 0.5–20. Natural frequency of the hand's grip (how well it overpowers the drone's own control).
    [estimate] a firm hand; the drone ends within ~10 % of the requested displacement."""
    damping_ratio: float = tunable(0.7, "-", 0.1, 2.0)
    """[-] 0.1–2. Damping ratio of the grip. [estimate]"""
    max_accel_m_s2: float = tunable(20.0, "m/s²", 1.0, 100.0)
    """[m/s²] 1–100. The hand's force limit per unit mass. [estimate] ~2 g."""

    def __post_init__(self) -> None:
        check_tunables(self, ValueError)


# --- the firmware -------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FirmwareConfig:
    """The onboard firmware: scaling defaults, state machine timings, onboard hover, battery (firmware.py)."""

    # Scaling defaults (AT*CONFIG can change them; ranges are the Developer Guide's).
    euler_angle_max_rad: float = tunable(12.0 * DEG, "rad", 0.0, 0.52)
    """[rad] 0–0.52. `control:euler_angle_max`: PCMD roll/pitch ±1 = ± this tilt. [proto] indoor 12° (0.2094),
    outdoor 20°."""
    control_vz_max_mm_s: float = tunable(700.0, "mm/s", 200.0, 2000.0)
    """[mm/s] 200–2000. `control:control_vz_max`: PCMD gaz ±1 = ± this vertical speed. [proto] indoor 700, outdoor
    1000."""
    control_yaw_rad_s: float = tunable(100.0 * DEG, "rad/s", 0.7, 6.11)
    """[rad/s] 0.7–6.11. `control:control_yaw`: PCMD yaw ±1 = ± this yaw rate. [proto] indoor 100°/s (1.745),
    outdoor 200°/s."""
    altitude_max_mm: float = tunable(3000.0, "mm", 500.0, 100_000.0)
    """[mm] 500–100000. `control:altitude_max`. [proto] 3000 mm; the Developer Guide allows up to 100 m."""

    # Communication watchdog.
    com_watchdog_bit_s: float = tunable(0.050, "s", 0.001, 1.0)
    """[s] 0.001–1. Without any AT datagram for longer than this, state bit 30 COM_WATCHDOG. [proto] 50 ms."""
    com_lost_s: float = tunable(2.0, "s", 0.1, 60.0)
    """[s] 0.1–60. `general:com_watchdog`: without AT traffic this long while flying → HOVERING / LOST_COM (8) and
    state bit 13 COM_LOST. [proto] 2 s."""
    com_lost_land_s: float = tunable(3.0, "s", 0.0, 600.0)
    """[s] 0–600. Further time in LOST_COM before the firmware lands. [estimate] the protocol says only "then lands";
    3 s, as services/link/fakedrone.py."""

    # Take-off and landing.
    takeoff_altitude_m: float = tunable(0.9, "m", 0.3, 3.0)
    """[m] 0.3–3. Altitude the automatic take-off climbs to. [proto]/[spec] the AR.Drone 2 takes off to ~0.8–1 m."""
    takeoff_climb_speed_m_s: float = tunable(0.7, "m/s", 0.1, 2.0)
    """[m/s] 0.1–2. Climb-speed reference during take-off. [estimate] = the indoor control_vz_max; gives a ~3–4 s
    take-off as the real drone's."""
    takeoff_done_band_m: float = tunable(0.1, "m", 0.01, 0.5)
    """[m] 0.01–0.5. Take-off ends (→ HOVERING/FLYING) once within this band of the target, climbing < 0.1 m/s.
    [estimate]"""
    takeoff_timeout_s: float = tunable(8.0, "s", 1.0, 30.0)
    """[s] 1–30. Take-off ends after this long anyway. [estimate]"""
    land_speed_m_s: float = tunable(0.5, "m/s", 0.1, 2.0)
    """[m/s] 0.1–2. Descent-speed reference while landing. [estimate] the real drone lands in ~2–3 s from 1 m."""
    takeoff_min_battery_percent: float = tunable(20.0, "%", 0.0, 100.0)
    """[%] 0–100. Below this the firmware ignores take-off requests (it just doesn't take off). [estimate] the real
    firmware's threshold is not published; we tie it to VBAT_LOW (the firmware's own "battery too low" flag)."""
    auto_land_battery_percent: float = tunable(3.0, "%", 0.0, 50.0)
    """[%] 0–50. In flight, below this the firmware lands on its own. [estimate]"""
    vbat_low_percent: float = tunable(20.0, "%", 0.0, 100.0)
    """[%] 0–100. Below this, state bit 15 VBAT_LOW. [proto] (also services/link/fakedrone.py)."""
    angles_out_of_range_rad: float = tunable(60.0 * DEG, "rad", 0.3, 3.0)
    """[rad] 0.3–3. Beyond this roll/pitch the firmware cuts the motors (emergency, bit 19 ANGLES_OUT_OF_RANGE).
    [estimate] a flipped or crashed drone."""

    # Altitude hold.
    altitude_hold_gain_1_s: float = tunable(0.8, "1/s", 0.05, 5.0)
    """[1/s] 0.05–5. Vertical-speed reference per metre of altitude error while holding altitude (gaz 0, hover,
    take-off). [tuned] with `altitude_hold_damping` and the 1.25 s vertical-speed lag: damping ratio 0.9, settles in
    ~5 s, take-off to 0.9 m in ~4 s."""
    altitude_hold_damping: float = tunable(0.8, "-", 0.0, 5.0)
    """[-] 0–5. Vertical-speed reference reduced by this × the estimated vertical speed (the hold's D term).
    [tuned] see `altitude_hold_gain_1_s`."""
    ceiling_gain_1_s: float = tunable(1.0, "1/s", 0.05, 10.0)
    """[1/s] 0.05–10. Near altitude_max the climb speed is limited to gain × remaining height. [estimate]"""

    # Onboard hover (PCMD flag 0): a cascade on the firmware's own estimate (bottom-camera velocity, dead reckoned).
    hover_position_gain_1_s: float = tunable(0.6, "1/s", 0.0, 5.0)
    """[1/s] 0–5. Velocity reference per metre of dead-reckoned position error (0 = pure velocity nulling).
    [tuned] ~3× slower than the velocity loop: back from a 20 cm push in ~1.5 s, no overshoot (measured)."""
    hover_velocity_gain_1_s: float = tunable(2.0, "1/s", 0.1, 20.0)
    """[1/s] 0.1–20. Commanded horizontal acceleration per m/s of velocity error (tilt = atan(a/g)). [tuned] phase
    margin ≈ 70° with the 0.143 s tilt lag and the velocity filter; tilt jitter from the 0.1 m/s velocity noise
    ≈ 0.5° RMS."""
    hover_velocity_filter_s: float = tunable(0.2, "s", 0.0, 1.0)
    """[s] 0–1. Low-pass on the velocity estimate inside the hover loop (the firmware's IMU fusion). [estimate]"""
    hover_speed_max_m_s: float = tunable(0.5, "m/s", 0.05, 5.0)
    """[m/s] 0.05–5. Speed limit of the hover's return to its hold point. [estimate]"""

    # Magnetometer calibration (AT*CALIB while flying).
    calib_duration_s: float = tunable(6.0, "s", 0.5, 60.0)
    """[s] 0.5–60. HOVERING / MAGNETO_CALIB (12) lasts this long; the drone turns one full turn clockwise.
    [estimate] the real calibration is one slow turn of several seconds."""

    # Battery.
    initial_battery_percent: float = tunable(100.0, "%", 0.0, 100.0)
    """[%] 0–100. Charge at boot. [estimate] a fresh battery."""
    flight_endurance_s: float = tunable(12.0 * 60.0, "s", 60.0, 7200.0)
    """[s] 60–7200. Hover time from 100 % to 0 %; drain scales with (thrust/weight)^1.5. [spec] ~12 min;
    [physics] ideal rotor power ∝ thrust^1.5."""
    idle_endurance_s: float = tunable(3.0 * 3600.0, "s", 600.0, 1e6)
    """[s] 600–1e6. Time from 100 % to 0 % with the motors off (electronics, WiFi, cameras). [estimate] ~3–4 W from
    the 11 Wh battery."""
    vbat_empty_mv: float = tunable(10772.0, "mV", 5000.0, 15000.0)
    """[mV] 5000–15000. Battery voltage at 0 % (linear model). [capture] 11686 mV at 50 % and [spec] 12.6 V full
    (4.2 V/cell) → 10.77 V at 0 % (3.59 V/cell)."""
    vbat_full_mv: float = tunable(12600.0, "mV", 5000.0, 15000.0)
    """[mV] 5000–15000. Battery voltage at 100 %. [spec] 3-cell LiPo, 4.2 V/cell."""

    def __post_init__(self) -> None:
        check_tunables(self, ValueError)
        if self.vbat_full_mv <= self.vbat_empty_mv:
            raise ValueError("FirmwareConfig.vbat_full_mv must exceed vbat_empty_mv")


# --- the sensors --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SensorConfig:
    """Noise, bias, rates and ranges of what the firmware measures and the link receives (sensors.py)."""

    # Attitude (the firmware's fused roll/pitch).
    attitude_noise_deg: float = tunable(0.1, "deg", 0.0, 5.0)
    """[deg] 0–5. White noise on reported roll/pitch. [estimate] real navdata angles are smooth to ~0.1°
    (tum's 1 deg² measurement variance is a conservative filter setting, not the sensor)."""
    attitude_bias_deg: float = tunable(0.2, "deg", 0.0, 5.0)
    """[deg] 0–5. RMS of the slowly varying roll/pitch estimate bias (Ornstein-Uhlenbeck). The firmware levels on its
    estimate, so the true attitude is off by this much. [estimate] gyro/accelerometer drift."""
    attitude_bias_correlation_s: float = tunable(30.0, "s", 0.1, 3600.0)
    """[s] 0.1–3600. Correlation time of that bias. [estimate] "slowly varying"."""
    trim_error_deg: float = tunable(0.5, "deg", 0.0, 10.0)
    """[deg] 0–10. RMS per axis of the level error (IMU mounting offset) at boot, before AT*FTRIM. [estimate]; the
    real capture reads theta 3.0°, phi 0.55° on the ground (not necessarily level ground)."""
    trim_residual_deg: float = tunable(0.05, "deg", 0.0, 5.0)
    """[deg] 0–5. RMS per axis of the level error left after AT*FTRIM on the ground. [estimate]"""

    # Yaw.
    yaw_noise_deg: float = tunable(0.1, "deg", 0.0, 5.0)
    """[deg] 0–5. White noise on reported yaw. [estimate]"""
    yaw_drift_deg_per_min: float = tunable(2.0, "deg/min", 0.0, 60.0)
    """[deg/min] 0–60. RMS of the per-run constant drift rate of the yaw estimate. [estimate] gyro-integrated
    heading with weak magnetometer fusion indoors drifts a few degrees per minute."""
    yaw_random_walk_deg_sqrt_s: float = tunable(0.02, "deg/√s", 0.0, 5.0)
    """[deg/√s] 0–5. Random walk of the yaw estimate. [estimate]"""
    yaw_zero_random: bool = True
    """The reported yaw's zero is a random angle per run (uniform in [-180°, 180°)). [proto] "no fixed zero"."""
    takeoff_yaw_jump_max_deg: float = tunable(0.0, "deg", 0.0, 180.0)
    """[deg] 0–180. If > 0, the yaw zero jumps by a uniform random angle in ±this at each take-off. [proto] jumps of
    ~160° at take-off are reported on real drones; off by default (opt in to test a fusion's robustness)."""

    # Ultrasound altimeter.
    ultrasound_noise_m: float = tunable(0.01, "m", 0.0, 0.5)
    """[m] 0–0.5. White noise on the ultrasound altitude. [estimate] cm-level echo timing."""
    ultrasound_rate_hz: float = tunable(25.0, "Hz", 1.0, 200.0)
    """[Hz] 1–200. Ultrasound measurement rate (sample and hold in between). [proto] `pic:ultrasound_freq` 22 or
    25 Hz."""
    ultrasound_min_range_m: float = tunable(0.243, "m", 0.0, 1.0)
    """[m] 0–1. Below this range the ultrasound reads this value. [capture] altitude_raw 243 mm on the ground."""
    vertical_speed_noise_m_s: float = tunable(0.02, "m/s", 0.0, 1.0)
    """[m/s] 0–1. White noise on the firmware's vertical-speed estimate (altitude option's altitude_vz).
    [estimate] ultrasound differentiated and fused with the accelerometer."""
    ultrasound_max_range_m: float = tunable(6.0, "m", 1.0, 20.0)
    """[m] 1–20. Beyond this the ultrasound is deaf (state bit 21) and altitude comes from the barometer. [paper]
    ~6 m range."""

    # Bottom-camera velocity (the firmware's horizontal speed estimate, navdata vx/vy).
    velocity_noise_m_s: float = tunable(0.1, "m/s", 0.0, 2.0)
    """[m/s] 0–2. RMS of the velocity noise per axis (first-order correlated, `velocity_noise_correlation_s`).
    [anchor] σ 0.1 m/s."""
    velocity_noise_correlation_s: float = tunable(0.02, "s", 0.0, 1.0)
    """[s] 0–1. Correlation time of that noise (bottom-camera frames at 60 fps through the firmware's filter).
    [estimate]"""
    velocity_bias_m_s: float = tunable(0.03, "m/s", 0.0, 1.0)
    """[m/s] 0–1. RMS per axis of the drifting velocity bias (Ornstein-Uhlenbeck). [anchor] 0.03 m/s."""
    velocity_bias_correlation_s: float = tunable(2.0, "s", 0.1, 3600.0)
    """[s] 0.1–3600. Correlation time of that bias. [tuned] with σ 0.03 m/s and the noise above, navdata dead
    reckoning drifts 0.32 m (2-D median, analytic) in 20 s and 0.57 m in 60 s — measured 0.39 m (0.24–0.66) and
    0.45 m (0.06–1.04) over 10 seeds — against the [anchor]'s observed ≈ 0.2 m / 20 s and 0.5–0.9 m / 60 s. With
    σ 0.1 m/s of noise and a 0.03 m/s bias no correlation time gives both anchors; a longer one with the same σ
    drifts > 0.5 m in 20 s."""
    velocity_scale_error: float = tunable(0.03, "-", 0.0, 0.3)
    """[-] 0–0.3. RMS of the per-run scale error of the optical-flow speed (flow × measured height), clipped to
    ±2.5 σ. [estimate] "a few %"."""
    velocity_latency_s: float = tunable(0.02, "s", 0.0, 0.5)
    """[s] 0–0.5. Age of the velocity estimate inside the drone (one bottom-camera frame + processing). [estimate]"""
    texture_min_quality: float = tunable(0.3, "-", 0.0, 1.0)
    """[-] 0–1. Floor texture quality (0–1, from the scene's callable) below which optical flow fails: the firmware
    falls back to its aerodynamic model (which cannot see wind). Above it the noise grows as 1/√quality.
    [estimate] [paper] the bottom camera "works only above well-textured surfaces"."""
    flow_max_height_m: float = tunable(5.0, "m", 0.5, 20.0)
    """[m] 0.5–20. Above this height optical flow fails too. [estimate]"""
    landed_velocity_noise_m_s: float = tunable(0.001, "m/s", 0.0, 0.1)
    """[m/s] 0–0.1. Velocity noise reported while landed. [capture] vx 0.06, vy -0.88 mm/s on the ground."""

    # Raw IMU (native frame in the outputs).
    accel_noise_mg: float = tunable(5.0, "mg", 0.0, 500.0)
    """[mg] 0–500. Accelerometer white noise, motors off. [estimate]"""
    accel_vibration_mg: float = tunable(40.0, "mg", 0.0, 1000.0)
    """[mg] 0–1000. Extra accelerometer noise with the motors on (rotor vibration). [estimate]"""
    accel_bias_mg: float = tunable(30.0, "mg", 0.0, 500.0)
    """[mg] 0–500. RMS per axis of the constant accelerometer bias. [capture] (80, -33, -942) mg at rest."""
    gyro_noise_deg_s: float = tunable(0.05, "deg/s", 0.0, 10.0)
    """[deg/s] 0–10. Gyro white noise, motors off. [estimate]"""
    gyro_vibration_deg_s: float = tunable(0.5, "deg/s", 0.0, 50.0)
    """[deg/s] 0–50. Extra gyro noise with the motors on. [estimate]"""
    gyro_bias_deg_s: float = tunable(0.1, "deg/s", 0.0, 10.0)
    """[deg/s] 0–10. RMS per axis of the constant gyro bias. [capture] (-0.11, 0.07, 0.06) °/s at rest."""
    accelerations_before_takeoff: bool = False
    """Report accelerometer readings before the first take-off. [paper] "the AR Drone 2 does not provide the
    acceleration measurements before takeoff" (the brief's choice); note the real landed [capture] does carry
    (80, -33, -942) mg, so firmware versions differ: set True to mimic that one."""

    # Magnetometer.
    magnetic_field_horizontal_mg: float = tunable(200.0, "mG", 0.0, 1000.0)
    """[mG] 0–1000. Horizontal Earth field. [physics] central Europe ≈ 0.20 G."""
    magnetic_field_down_mg: float = tunable(440.0, "mG", -1000.0, 1000.0)
    """[mG] -1000–1000. Downward Earth field. [physics] central Europe ≈ 0.44 G (inclination ~65°)."""
    magnetic_north_world_rad: float | None = tunable(None, "rad", -2 * math.pi, 2 * math.pi)
    """[rad] Direction of magnetic north in the world frame (from +x, counter-clockwise); None = random per run."""
    magneto_noise_mg: float = tunable(2.0, "mG", 0.0, 100.0)
    """[mG] 0–100. White noise per axis. [estimate]"""
    magneto_hard_iron_mg: float = tunable(30.0, "mG", 0.0, 500.0)
    """[mG] 0–500. RMS per axis of the hard-iron offset (what the calibration estimates). [capture] offset
    (29, -13, 0) mG."""

    # Barometer.
    sea_level_pressure_pa: float = tunable(101_586.0, "Pa", 80_000.0, 110_000.0)
    """[Pa] 80000–110000. Pressure at world z = 0. [capture] 101586 Pa."""
    pressure_noise_pa: float = tunable(6.0, "Pa", 0.0, 200.0)
    """[Pa] 0–200. White noise (≈ 0.5 m of altitude). [estimate] MEMS barometer."""
    pressure_temperature_raw: int = tunable(435, "0.1 °C, as sent", 0, 1000)
    """[0.1 °C, as sent] 0–1000. Board temperature reported beside the pressure. [capture] 435."""
    barometer_altitude_noise_m: float = tunable(0.3, "m", 0.0, 5.0)
    """[m] 0–5. Noise of the barometric altitude the firmware uses beyond ultrasound range. [estimate]"""

    # Clock.
    drone_clock_start_min_s: float = tunable(20.0, "s", 0.0, 1e5)
    """[s] 0–1e5. The drone clock (seconds since boot) starts at a random value in [min, max] per run. [capture]
    362 s; arbitrary so that a client must map it."""
    drone_clock_start_max_s: float = tunable(1000.0, "s", 0.0, 1e5)
    """[s] 0–1e5."""

    def __post_init__(self) -> None:
        check_tunables(self, ValueError)
        if self.drone_clock_start_max_s < self.drone_clock_start_min_s:
            raise ValueError("SensorConfig.drone_clock_start_max_s < drone_clock_start_min_s")


@dataclass(frozen=True, slots=True)
class LatencyConfig:
    """Delays between the drone and the client that the core applies in simulation time (drone.py), so that a run
    is deterministic. The wire server must add none of its own on top."""

    command_latency_s: float = tunable(0.06, "s", 0.0, 1.0)
    """[s] 0–1. AT commands (and the traffic the watchdog sees) take effect this long after the wire server hands
    them over. [anchor] "commands 60 ms late"; [paper] ~60 ms network latency."""
    navdata_latency_s: float = tunable(0.06, "s", 0.0, 1.0)
    """[s] 0–1. `navdata_values()` returns the sample measured this long ago (it carries that sample's drone time).
    [anchor] navdata 60 ms latency; [paper]."""
    video_latency_s: float = tunable(0.12, "s", 0.0, 1.0)
    """[s] 0–1. Capture-to-arrival latency of the front camera, for the renderer / wire server: render
    `camera_pose(-video_latency_s)` and stamp the frame with `drone_time_s(-video_latency_s)`. [paper] ~120 ms."""
    pose_history_s: float = tunable(1.0, "s", 0.1, 10.0)
    """[s] 0.1–10. How far back `camera_pose(t_offset < 0)` can look. [estimate] covers video latency + exposure."""

    def __post_init__(self) -> None:
        check_tunables(self, ValueError)
        if self.video_latency_s > self.pose_history_s:
            raise ValueError("LatencyConfig.video_latency_s exceeds pose_history_s")


@dataclass(frozen=True, slots=True)
class CameraMountConfig:
    """Where the front camera sits on the body (drone.py `camera_pose`). Camera frame: x right, y down, z forward
    (optical axis = body x)."""

    forward_m: float = tunable(0.10, "m", -0.5, 0.5)
    """[m] -0.5–0.5. Camera centre ahead of the body reference point. [estimate] the AR.Drone 2 front camera is at
    the nose of the central hull, ~10 cm ahead of its centre."""
    up_m: float = tunable(0.0, "m", -0.5, 0.5)
    """[m] -0.5–0.5. Camera centre above the body reference point. [estimate] level with the IMU."""
    pitch_down_rad: float = tunable(0.0, "rad", -0.5, 0.5)
    """[rad] -0.5–0.5. Optical axis pitched down from body x. [estimate] the real lens looks straight ahead."""

    def __post_init__(self) -> None:
        check_tunables(self, ValueError)


@dataclass(frozen=True, slots=True)
class SimConfig:
    """Everything the simulated drone core needs except the wind (a scene property, `WindConfig`)."""

    airframe: AirframeConfig = field(default_factory=AirframeConfig)
    inner_loops: InnerLoopConfig = field(default_factory=InnerLoopConfig)
    firmware: FirmwareConfig = field(default_factory=FirmwareConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    latency: LatencyConfig = field(default_factory=LatencyConfig)
    push: PushConfig = field(default_factory=PushConfig)
    camera: CameraMountConfig = field(default_factory=CameraMountConfig)
    physics_dt_s: float = tunable(0.005, "s", 0.0005, 0.02)
    """[s] 0.0005–0.02. Fixed integration step; also the navdata sample period (200 Hz, the full-mode rate).
    [proto] full mode ≈ 200 Hz; [tum] prediction steps ≤ 10 ms."""

    def __post_init__(self) -> None:
        check_tunables(self, ValueError)
        if self.inner_loops.yaw_rate_time_constant_s < self.physics_dt_s:
            raise ValueError("SimConfig: physics_dt_s must not exceed the shortest lag (yaw_rate_time_constant_s)")


# --- wind ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class WindConfig:
    """Air motion of a scene (wind.py). The mean wind acts through drag (it pushes the drone relative to the air);
    gusts and turbulence are random accelerations, each a first-order Gauss-Markov (Ornstein-Uhlenbeck) process per
    world axis — the first-order form of Dryden's shaping filters — with the stated RMS and correlation time."""

    mean_speed_m_s: float = tunable(0.0, "m/s", 0.0, 15.0)
    """[m/s] 0–15. Mean horizontal wind speed. Indoors 0; [anchor] house frontage "light wind" ≈ 1 m/s."""
    mean_direction_rad: float = tunable(0.0, "rad", -2 * math.pi, 2 * math.pi)
    """[rad] -2π–2π. Direction the mean wind blows **towards**, world frame, counter-clockwise from +x."""
    gust_accel_rms_m_s2: float = tunable(0.0, "m/s²", 0.0, 5.0)
    """[m/s²] 0–5. RMS of the gust acceleration per horizontal axis. Indoors 0; house frontage ≈ 0.15."""
    gust_correlation_s: float = tunable(2.0, "s", 0.05, 60.0)
    """[s] 0.05–60. Correlation time of gusts. [estimate] gusts of a few seconds in a building's wake (Dryden's
    L_u/V at 1 m height over open terrain would give ~8 s at 1 m/s)."""
    turbulence_accel_rms_m_s2: float = tunable(0.05, "m/s²", 0.0, 5.0)
    """[m/s²] 0–5. RMS of the air-turbulence acceleration per horizontal axis, always present. [anchor] σ_d 0.05
    indoors."""
    turbulence_correlation_s: float = tunable(1.0, "s", 0.05, 60.0)
    """[s] 0.05–60. Correlation time of that turbulence. [anchor] ~1 s."""
    vertical_ratio: float = tunable(0.5, "-", 0.0, 2.0)
    """[-] 0–2. Vertical RMS over horizontal RMS for gusts and turbulence. [physics] Dryden low altitude:
    σ_w/σ_u = (0.177 + 0.000823·h[ft])^0.4 ≈ 0.5 at 1 m."""

    def __post_init__(self) -> None:
        check_tunables(self, ValueError)


INDOOR_WIND: Final = WindConfig()
"""A room (the paper's college room and gymnasium): no wind, turbulence 0.05 m/s² RMS, 1 s correlation. [anchor]"""
HOUSE_FRONTAGE_WIND: Final = WindConfig(mean_speed_m_s=1.0, gust_accel_rms_m_s2=0.15)
"""The paper's house frontage ("light wind"): 1 m/s mean, gusts 0.15 m/s² RMS, plus the turbulence. [anchor]"""
CALM_AIR: Final = WindConfig(turbulence_accel_rms_m_s2=0.0)
"""No air motion at all (for tests of the deterministic response)."""
