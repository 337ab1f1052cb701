"""Every tunable of the fusion service in one place: unit, valid range, default and **where the value comes from**.

Role: plain data. `FusionCore` (core.py) and everything below it take one `FusionConfig`; `dronestab fusion
--config FILE.toml` and `dronestab fusion identify` (identify.py writes a `[fusion]` snippet) load and write it.
Each field is declared with `_p(default, unit, low, high, source, doc)` (dronestab/tunables.py `tunable`);
`__post_init__` checks every range (`check_tunables`), so a bad value fails at construction with its unit in the
message. `FusionConfig.describe()` lists them all.

Sources:
- [tum]     tum_ardrone's identified model and filter settings (`shared/reference/ANCHORS.md`): c1..c8 = 0.58, 17.5,
            7, 24, 25, 90, 0.8, 0.6 (angles in degrees there), its variances (speed 2² (m/s)² when vision is lost,
            200 when good; altitude 0.25² m²; attitude 1 deg²; vision x,y 0.2² m², z 0.08² m², angles 3² deg²),
            its delays and its scale estimator ([2, 3] s intervals, z ×3, [0.2, 5] × median).
- [proto]   the AR.Drone 2 firmware defaults (`control:euler_angle_max` 0.2094 rad indoors, `control:control_yaw`
            1.745 rad/s, `control:control_vz_max` 700 mm/s), as the link writes them (services/link/config.py).
- [anchor]  the hold-limit model study in ANCHORS.md: turbulence σ_d 0.05 m/s² with ~1 s correlation indoors,
            navdata velocity σ 0.1 m/s with a drifting 0.03 m/s bias, navdata/commands 60 ms late, vision 135 ms.
- [paper]   Škoda & Barták 2015: 0.2 s prediction horizon, ~60 ms network and ~120 ms video latency.
- [px4]     PX4 EKF2 (delayed horizon, ring buffers keyed by sample time, output predictor).
- [stats]   statistics (chi-square quantiles).
- [sim]     the simulator's own constants (services/sim/config.py), where the real drone gives no number.
- [tuned]   chosen so a measured behaviour holds; each says which (tests/unit/test_fusion_sim.py measures them).
            "NEES": on 25 s simulated flights (seeds 1, 4, 5; 200 Hz navdata, oracle poses σ 5 mm 135 ms late),
            starting from tum's values in SI the position/velocity NEES was too small (velocity noise 0.12
            m/s/√s: 83 % in the 95 % band, 17 % below it) and vz far too uncertain; the process noises were
            lowered until both lay in the band for ≥ 94 % of samples with per-axis e²/σ² of 0.7–1.3: horizontal
            velocity 0.02 m/s/√s, vertical 0.015, disturbance σ 0.04 m/s² (τ 2 s), altimeter σ 2 cm.
- [estimate] an engineering estimate; each says what it is based on.

Units are in the names (SI: m, s, rad). "σ" are standard deviations; process noises are given as the standard
deviation reached after one second of a random walk ("per √s"), i.e. the square root of the spectral density.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from dronestab.tables import apply_table
from dronestab.tunables import check_tunables, choice, tunable

DEG = math.pi / 180.0  # [rad per degree]
GRAVITY_M_S2 = 9.80665  # [m/s²] standard gravity [physics]
CHI2_99_6DOF = 16.811894  # chi-square 99 % quantile, 6 degrees of freedom [stats]


class FusionConfigError(ValueError):
    """A fusion tunable is outside its documented range, or a config file is malformed."""


def _p(default: float, unit: str, low: float, high: float, source: str, doc: str) -> Any:
    """A numeric tunable: default, unit, closed range [low, high], source tag and one line of meaning."""
    return tunable(default, unit, low, high, source=source, doc=doc)


def _flag(default: object, choices: tuple[object, ...], source: str, doc: str) -> Any:
    """A discrete tunable (bool or a string choice)."""
    return choice(default, choices, source, doc)


@dataclass(frozen=True)
class FusionConfig:
    """Tunables of the fusion EKF, its buffers, the scale estimator and the service (see module docstring)."""

    # --- command scaling (what a command fraction means on the drone) ------------------------------------------
    euler_angle_max_rad: float = _p(
        12.0 * DEG, "rad", 0.01, 0.52, "[proto]", "control:euler_angle_max: roll/pitch fraction 1 = this tilt"
    )
    control_yaw_rad_s: float = _p(
        100.0 * DEG, "rad/s", 0.7, 6.11, "[proto]", "control:control_yaw: yaw_rate fraction 1 = this yaw rate"
    )
    control_vz_max_m_s: float = _p(
        0.7, "m/s", 0.2, 2.0, "[proto]", "control:control_vz_max: vz fraction 1 = this climb speed"
    )

    # --- closed-loop process model (model.py) ------------------------------------------------------------------
    tilt_time_constant_s: float = _p(
        1.0 / 7.0, "s", 0.02, 1.0, "[tum] 1/c3", "roll/pitch follow their reference with this first-order lag"
    )
    tilt_gain: float = _p(
        1.0,
        "-",
        0.3,
        3.0,
        "[tum] c4·0.5 = 12° = euler_angle_max",
        "steady tilt / (fraction × euler_angle_max)",
    )
    drag_1_s: float = _p(
        0.58, "1/s", 0.05, 5.0, "[tum] c1 (speed τ 1.72 s)", "horizontal speed decays with this rate (linear drag)"
    )
    tilt_accel_gain: float = _p(
        1.0,
        "-",
        0.3,
        3.0,
        "[physics] 1; [tum] c1·c2/g = 1.035",
        "horizontal acceleration / (g·tan tilt): tum's c2 = gain·g/c1",
    )
    yaw_rate_time_constant_s: float = _p(
        1.0 / 25.0, "s", 0.005, 1.0, "[tum] 1/c5", "yaw rate follows its reference with this lag"
    )
    yaw_rate_gain: float = _p(
        1.0,
        "-",
        0.3,
        3.0,
        "[proto]; [tum] c6 90°/s ↔ 100°/s = 0.9",
        "steady yaw rate / (fraction × control_yaw)",
    )
    vz_time_constant_s: float = _p(
        1.25, "s", 0.05, 5.0, "[tum] 1/c7", "vertical speed follows its reference with this lag"
    )
    vz_gain: float = _p(
        1.0, "-", 0.3, 3.0, "[proto]; [tum] c8 0.6 ↔ 0.7 m/s = 0.86", "steady climb / (fraction × control_vz_max)"
    )
    vz_descent_gain: float = _p(
        1.0,
        "-",
        0.5,
        3.0,
        "[sim]; [tum] k = 2",
        "multiplies a commanded descent (tum identified 2; the firmware documents 1)",
    )
    hover_velocity_gain_1_s: float = _p(
        2.0,
        "1/s",
        0.0,
        20.0,
        "[sim] firmware hover_velocity_gain",
        "firmware hover (PCMD flag 0): commanded acceleration per m/s of speed (0: hover = zero tilt)",
    )

    # --- extra states -------------------------------------------------------------------------------------------
    disturbance_states: bool = _flag(
        True,
        (True, False),
        "[anchor] + [tuned]",
        "carry a horizontal disturbance acceleration (Gauss-Markov) in the state: improves the prediction",
    )
    disturbance_sigma_m_s2: float = _p(
        0.08,
        "m/s²",
        0.001,
        5.0,
        "[anchor] σ_d 0.05; [tuned] NEES at 0.04 (still ≥ 94 % in the band at 0.08-0.16, test_fusion_sim); [tuned] "
        "2026-12 in-process hold (oracle, 10 seeds, wind walk 0.3): house-frontage (gusts 0.15 + turbulence 0.1 m/s² "
        "RMS, which 0.04 under-states) rms over the last 12 s 0.049 m at 0.04, 0.048 at 0.08, 0.046 at 0.16 (error "
        "after, median 0.034 / 0.033 / 0.033, mean 0.039 / 0.037 / 0.035); college-room 0.027 at all three (error "
        "after at 0.08: -1..+2 mm per seed); above 0.08 the wind's drag is shrunk short of its cancelling tilt "
        "(control's disturbance_ff_shrink_sigmas) and d takes over the wind states' part (test_fusion_wind)",
        "RMS of the disturbance acceleration (turbulence, gusts; the steady wind and trim: the wind states) per axis",
    )
    disturbance_correlation_s: float = _p(
        2.0, "s", 0.05, 1000.0, "[anchor] ~1 s; [tuned]", "correlation time of the disturbance"
    )
    wind_states: bool = _flag(
        True,
        (True, False),
        "[physics] rotor drag acts on the air-relative velocity; [tuned] house-frontage vision-cut probe",
        "carry the wind (air velocity, world x/y, random walk): drag on v − w, the hover leans into it",
    )
    wind_sigma_m_s: float = _p(
        1.0,
        "m/s",
        0.0,
        10.0,
        "[estimate] indoors 0, the house frontage's light wind 1 m/s; the AR.Drone flies in ≲ 5 m/s",
        "initial σ of the wind per axis (at every navdata sample on the ground: the wind is learnt in the air)",
    )
    wind_process_noise_m_s_sqrt_s: float = _p(
        0.3,
        "m/s/√s",
        0.0,
        5.0,
        "[sim] house-frontage gusts 0.15 m/s² RMS, τ 2 s ≈ 0.26 m/s of wind: 0.26/√s; [tuned] 2026-12, feed-forward "
        "on (gate 0.25 m/s²), in-process hold seeds 0-4: house-frontage error after 0.060 m at 0.1 (the estimate "
        "of d + c·w lagged the gusts by ~0.5 s), 0.038 at 0.2, 0.034 at 0.3 (seeds 5-9: 0.057, 0.054, 0.050); "
        "college-room 8 seeds rms over the last 12 s 0.025 m at 0.1 and 0.3 (error after 0.022, 0.027); the cost: "
        "indoor prediction (test_fusion_sim) 0.026 m/s at 0.1, 0.031 at 0.3 (σ_d 0.15 at 0.1 instead: 0.029, "
        "house-frontage 0.044 m)",
        "random walk of the wind (the slow part of the gusts; the fast part is the disturbance)",
    )
    velocity_bias_states: bool = _flag(
        True, (True, False), "[anchor] + [tuned]", "carry the navdata velocity bias (heading frame) in the state"
    )
    velocity_bias_sigma_m_s: float = _p(
        0.03, "m/s", 0.001, 1.0, "[anchor] 0.03 m/s", "RMS of the navdata velocity bias per axis"
    )
    velocity_bias_correlation_s: float = _p(
        5.0, "s", 0.1, 3600.0, "[sim] 2 s; [tuned]", "correlation time of that bias (Gauss-Markov)"
    )

    # --- process noise (random-walk σ after 1 s) -----------------------------------------------------------------
    position_process_noise_m_sqrt_s: float = _p(
        0.002, "m/√s", 0.0, 1.0, "[estimate]", "unmodelled position motion (integration error)"
    )
    velocity_process_noise_m_s_sqrt_s: float = _p(
        0.02,
        "m/s/√s",
        0.0,
        10.0,
        "[tuned] NEES; drag/hover-model error",
        "horizontal acceleration the model misses (white)",
    )
    vertical_velocity_process_noise_m_s_sqrt_s: float = _p(
        0.015, "m/s/√s", 0.0, 10.0, "[tuned] NEES; altitude hold", "vertical acceleration the model misses"
    )
    attitude_process_noise_rad_sqrt_s: float = _p(
        2.0 * DEG, "rad/√s", 0.0, 1.0, "[tuned]", "roll/pitch motion the lag model misses"
    )
    yaw_process_noise_rad_sqrt_s: float = _p(0.2 * DEG, "rad/√s", 0.0, 1.0, "[estimate]", "yaw integration error")
    yaw_rate_process_noise_rad_s_sqrt_s: float = _p(
        10.0 * DEG, "rad/s/√s", 0.0, 10.0, "[estimate]", "yaw rate the lag model misses"
    )
    yaw_offset_process_noise_rad_sqrt_s: float = _p(
        0.05 * DEG,
        "rad/√s",
        0.0,
        0.1,
        "[sim] yaw walk 0.02°/√s + drift 2°/min",
        "random walk of navdata yaw − world yaw",
    )
    floor_process_noise_m_sqrt_s: float = _p(
        0.003, "m/√s", 0.0, 1.0, "[estimate]", "random walk of the floor height under the altimeter"
    )

    # --- navdata measurements -----------------------------------------------------------------------------------
    navdata_velocity_sigma_m_s: float = _p(
        0.1, "m/s", 0.005, 10.0, "[anchor] σ 0.1 m/s; [tum] 2 m/s while lost", "navdata speed noise per axis"
    )
    navdata_velocity_correlation_s: float = _p(
        0.02,
        "s",
        0.0,
        1.0,
        "[sim] bottom-camera filter",
        "correlation time of that noise: per-sample variance × (1+ρ)/(1−ρ), ρ = exp(−Δt/τ)",
    )
    navdata_velocity_sigma_vision_good_m_s: float = _p(
        0.1,
        "m/s",
        0.005,
        100.0,
        "[tuned] honest σ + bias state; [tum] √200 = 14.1 (ignored)",
        "navdata speed noise while vision is tracking",
    )
    navdata_attitude_sigma_rad: float = _p(
        0.5 * DEG, "rad", 0.0001, 0.5, "[tum] 1 deg²; [tuned] 0.5°", "navdata roll/pitch noise"
    )
    navdata_yaw_sigma_rad: float = _p(1.0 * DEG, "rad", 0.0001, 0.5, "[tum] 1 deg²", "navdata yaw noise")
    yaw_jump_threshold_rad: float = _p(
        30.0 * DEG, "rad", 5.0 * DEG, math.pi, "[estimate]", "a navdata yaw innovation beyond this is a yaw-zero jump"
    )
    altitude_sigma_m: float = _p(
        0.02, "m", 0.001, 1.0, "[tum] 0.25 m; [tuned] NEES (ultrasound ~1 cm)", "altimeter noise"
    )
    altitude_step_reject_m: float = _p(
        0.15, "m", 0.02, 2.0, "[tum] 150 mm", "an altitude innovation beyond this is a floor step: re-base"
    )
    altitude_hold_max_s: float = _p(
        0.1,
        "s",
        0.0,
        1.0,
        "[proto] ultrasound 25 Hz",
        "an unchanged altitude reading is fused again after this long (sample and hold)",
    )
    navdata_vz: bool = _flag(
        False, (True, False), "[proto] the AR.Drone 2's demo vz is 0", "fuse navdata v_body.z (off: it is always 0)"
    )
    navdata_accel: bool = _flag(
        True,
        (True, False),
        "[physics] a quadrotor's accelerometer reads rotor drag + external forces, not its tilt",
        "fuse the horizontal accelerometer (full-mode navdata acc_body): measures disturbance − drag·v + bias",
    )
    navdata_accel_sigma_m_s2: float = _p(
        0.4,
        "m/s²",
        0.01,
        20.0,
        "[sim] SensorConfig accel noise 5 mg + rotor vibration 40 mg",
        "accelerometer x/y noise per sample (white)",
    )
    accel_bias_sigma_m_s2: float = _p(
        0.3, "m/s²", 0.0, 5.0, "[sim] accel_bias_mg 30 mg", "initial σ of the accelerometer x/y bias"
    )
    accel_bias_process_noise_m_s2_sqrt_s: float = _p(
        0.01,
        "m/s²/√s",
        0.0,
        1.0,
        "[sim] the attitude bias (0.2°, 30 s) the accelerometer cannot see: 0.034 m/s² per ~√(30/2) s",
        "random walk of that bias (it also absorbs the slow part of the disturbance the accelerometer misses)",
    )

    # --- vision measurements ------------------------------------------------------------------------------------
    vision_position_sigma_min_m: float = _p(
        0.002, "m", 0.0, 1.0, "[estimate]", "floor on the reported position σ (after scaling)"
    )
    vision_roll_pitch_sigma_min_rad: float = _p(
        3.0 * DEG, "rad", 0.0, 1.0, "[tum] 3 deg²", "floor on the vision roll/pitch σ (navdata attitude dominates)"
    )
    vision_yaw_sigma_min_rad: float = _p(0.3 * DEG, "rad", 0.0, 1.0, "[estimate]", "floor on the vision yaw σ")
    vision_default_xy_sigma_m: float = _p(
        0.2, "m", 0.001, 10.0, "[tum] 0.2² m²", "position σ (x, y) when the message carries no covariance"
    )
    vision_default_z_sigma_m: float = _p(
        0.08, "m", 0.001, 10.0, "[tum] 0.08² m²", "position σ (z) when the message carries no covariance"
    )
    vision_default_angle_sigma_rad: float = _p(
        3.0 * DEG, "rad", 0.0001, 1.0, "[tum] 3 deg²", "angle σ when the message carries no covariance"
    )
    vision_poor_variance_factor: float = _p(
        4.0, "-", 1.0, 1e6, "[estimate]", "quality 'poor' poses are fused with their covariance × this"
    )
    vision_noise_adapt: bool = _flag(
        True,
        (True, False),
        "[measured] gymnasium holds: position NEES 11–48 against 3 (vision_noise.py)",
        "scale the visual position noise by α ≥ 1 so the recent horizontal innovations' NIS match χ²(2)",
    )
    vision_noise_statistic: str = _flag(
        "difference",
        ("difference", "innovation"),
        "[measured] house-frontage holds: α at its cap of 100 from the push on with 'innovation' (vision_noise.py)",
        "vision noise scale: match the NIS of consecutive poses' innovation differences (blind to slow model error "
        "such as a gust) or of the innovations themselves",
    )
    vision_noise_pair_max_gap_s: float = _p(
        0.1, "s", 0.02, 1.0, "[estimate] 3 frames at 30 Hz", "vision noise scale: longest gap between paired poses"
    )
    vision_noise_window: int = _p(
        90, "poses", 10, 10000, "[estimate] 3 s at 30 Hz", "vision noise scale: recent poses whose NIS it matches"
    )
    vision_noise_min_poses: int = _p(
        30, "poses", 5, 10000, "[estimate] 1 s at 30 Hz", "vision noise scale: poses needed before it moves from 1"
    )
    vision_noise_quantile: float = _p(
        0.9,
        "-",
        0.05,
        0.99,
        "[measured] replayed gymnasium holds, estimate RMS at 0.5 / 0.75 / 0.9: 18.5 / 17.9 / 16.1 mm (seed 0)",
        "vision noise scale: this quantile of the recent NIS is matched to χ²(2)'s (heavy-tailed tracker errors)",
    )
    vision_noise_scale_max: float = _p(
        100.0, "-", 1.0, 1e6, "[estimate] σ × 10", "vision noise scale: largest α (variance factor)"
    )
    gate_chi2: float = _p(
        CHI2_99_6DOF, "-", 1.0, 1000.0, "[stats] χ² 99 %, 6 dof", "Mahalanobis gate on the 6-dof pose innovation"
    )
    vision_lost_timeout_s: float = _p(
        0.3, "s", 0.05, 10.0, "[estimate]", "no fused pose for this long (sample time) → navdata only"
    )
    reacquire_frames: int = _p(
        3, "frames", 1, 100, "[tum] 3 consecutive good frames", "consecutive in-gate poses to take vision back"
    )
    vision_inflate_frames: int = _p(
        2,
        "frames",
        2,
        1000,
        "[estimate] two 1 % outliers in a row: 1e-4",
        "while tracking, this many consecutive out-of-gate poses that agree inflate the covariance and are fused",
    )
    vision_inflate_max_m: float = _p(
        1.0,
        "m",
        0.05,
        100.0,
        "[measured] in-process hold after the 20 cm push: innovations 0.003-0.083 m when inflating (house-frontage "
        "and college-room, 5 seeds); a hand push moves ≲ 0.5 m before vision sees it",
        "a position innovation longer than this is never inflated into (a broken map, not a push): it stays rejected "
        "until the re-base (vision_reset_frames)",
    )
    vision_inflate_max_speed_m_s: float = _p(
        3.0,
        "m/s",
        0.1,
        100.0,
        "[measured] as above: velocity σ after an inflation 0.02-2.3 m/s; [estimate] the AR.Drone flies ≲ 5 m/s",
        "an inflation raises a velocity σ to at most this (2·e/T over two frames of a metre-long innovation would "
        "be 30 m/s, whose variance the prediction turns into metres of position σ)",
    )
    reacquire_inflated: bool = _flag(
        True,
        (True, False),
        "[tuned] in-process hold, see services/eval/hold_inprocess.py",
        "while lost, reacquire_frames consecutive out-of-gate poses that agree are fused inflated (not re-based later)",
    )
    vision_reset_frames: int = _p(
        15,
        "frames",
        2,
        1000,
        "[estimate] 0.5 s at 30 Hz",
        "while lost, this many consecutive good poses all outside the gate re-base the pose on vision",
    )
    map_check: bool = _flag(
        True, (True, False), "[estimate]", "refuse a visual map whose motion disagrees with navdata (consistency.py)"
    )
    map_check_window_s: float = _p(
        1.5, "s", 0.3, 10.0, "[estimate]", "map check: vision and navdata displacements compared over this long"
    )
    map_check_step_s: float = _p(0.5, "s", 0.05, 5.0, "[estimate]", "map check: one comparison per this much time")
    map_check_abs_tolerance_m: float = _p(
        0.20, "m", 0.02, 5.0, "[estimate] navdata bias 0.03 m/s + noise", "map check: disagreement always allowed"
    )
    map_check_rel_tolerance: float = _p(
        0.5, "-", 0.0, 2.0, "[estimate] optical-flow scale error", "map check: plus this fraction of the displacement"
    )
    map_check_windows: int = _p(
        3, "windows", 1, 100, "[estimate] ≈ 2.5 s", "map check: consecutive failing comparisons that refuse the map"
    )
    camera_forward_m: float = _p(0.10, "m", -0.5, 0.5, "[sim] CameraMountConfig", "front camera ahead of the body")
    camera_up_m: float = _p(0.0, "m", -0.5, 0.5, "[sim]", "front camera above the body reference point")
    camera_pitch_down_rad: float = _p(0.0, "rad", -0.5, 0.5, "[sim]", "optical axis pitched down from body x")

    # --- delays, buffers, prediction -----------------------------------------------------------------------------
    control_delay_s: float = _p(
        0.06, "s", 0.0, 0.5, "[anchor] 60 ms; [tum] 100 ms", "a command takes effect this long after t_sample_ns"
    )
    navdata_delay_nominal_s: float = _p(
        0.06, "s", 0.0, 1.0, "[anchor]", "expected navdata age (sizing and reports only: ages are measured)"
    )
    vision_delay_nominal_s: float = _p(
        0.135,
        "s",
        0.0,
        1.0,
        "[paper] 120 ms + processing",
        "expected pose age (sizing and reports only: measured per message from t_sample_ns)",
    )
    buffer_length_s: float = _p(
        1.0,
        "s",
        0.2,
        10.0,
        "[px4] delayed horizon",
        "measurements and snapshots kept this long (the latest a pose may be)",
    )
    prediction_horizon_s: float = _p(
        0.08,
        "s",
        0.0,
        1.0,
        "[tuned] the command's delay (60 ms) + state → link ~5 ms + half a 50 Hz period; [paper] 0.2 s",
        "`predicted` = state at now + this: when a command computed now acts (measurement delays are already "
        "compensated: every sample is fused at its sample time and the state is propagated to now)",
    )
    predict_step_max_s: float = _p(0.01, "s", 0.001, 0.05, "[tum] ≤ 10 ms", "longest EKF prediction sub-step")
    output_step_s: float = _p(0.01, "s", 0.001, 0.05, "[estimate]", "step of the output predictor (mean only)")
    publish_rate_hz: float = _p(50.0, "Hz", 30.0, 500.0, "[tum] 30 Hz", "fusion/state publish rate")

    # --- initial uncertainty ------------------------------------------------------------------------------------
    initial_velocity_sigma_m_s: float = _p(0.2, "m/s", 0.001, 10.0, "[estimate]", "velocity σ at start")
    initial_attitude_sigma_rad: float = _p(2.0 * DEG, "rad", 0.0001, 1.0, "[estimate]", "roll/pitch σ at start")
    initial_position_sigma_m: float = _p(
        0.01, "m", 0.0001, 100.0, "[estimate]", "position σ at start (the world origin is the start)"
    )

    # --- a restarted process (resume.py) --------------------------------------------------------------------------
    resume_within_s: float = _p(
        5.0,
        "s",
        0.0,
        60.0,
        "[estimate] the supervisor restarts in ~1 s",
        "a restarted fusion resumes from its predecessor's note if the note's state is at most this old (0: never)",
    )
    resume_drift_speed_m_s: float = _p(
        0.3,
        "m/s",
        0.0,
        5.0,
        "[estimate] the firmware hover's drift after a push",
        "on resuming, the position σ grows by this speed × the gap (no navdata was fused through it)",
    )
    resume_position_sigma_m: float = _p(
        0.4,
        "m",
        0.0,
        10.0,
        "[design] above control's safety.max_position_cov_trace_m2 (0.25 m²: σ 0.29 m per axis)",
        "on resuming, the horizontal position σ is at least this: control hovers until vision re-takes the pose",
    )

    # --- map scale (scale.py) ------------------------------------------------------------------------------------
    scale_estimation: bool = _flag(True, (True, False), "[tum]", "estimate the map scale from navdata")
    scale_trust_metric: bool = _flag(
        True, (True, False), "[estimate]", "poses whose scale_status is 'metric' are not re-scaled"
    )
    scale_initial_m_per_unit: float = _p(
        1.0, "m/unit", 0.001, 1000.0, "[estimate]", "map scale before any estimate (1: the map claims metres)"
    )
    scale_interval_min_s: float = _p(2.0, "s", 0.2, 60.0, "[tum] 2–3 s", "shortest interval of one pair")
    scale_interval_max_s: float = _p(3.0, "s", 0.2, 60.0, "[tum] 2–3 s", "longest interval of one pair")
    scale_z_weight: float = _p(3.0, "-", 0.0, 100.0, "[tum] ×3", "weight of z (the altimeter is precise)")
    scale_outlier_low: float = _p(0.2, "-", 0.01, 1.0, "[tum]", "pairs whose ratio < this × median are dropped")
    scale_outlier_high: float = _p(5.0, "-", 1.0, 100.0, "[tum]", "pairs whose ratio > this × median are dropped")
    scale_sigma_visual: float = _p(
        0.01, "unit", 1e-5, 10.0, "[estimate]", "noise of one visual displacement (map units)"
    )
    scale_sigma_navdata_m: float = _p(
        0.08, "m", 1e-4, 10.0, "[anchor] 0.03 m/s bias × 2.5 s", "noise of one navdata displacement"
    )
    scale_min_displacement_m: float = _p(
        0.15, "m", 0.0, 10.0, "[estimate]", "pairs whose navdata displacement is shorter carry no scale: skipped"
    )
    scale_min_pairs: int = _p(3, "pairs", 1, 1000, "[estimate]", "pairs needed before the scale is updated")
    scale_max_pairs: int = _p(200, "pairs", 2, 100000, "[estimate]", "oldest pairs beyond this are forgotten")

    def __post_init__(self) -> None:
        check_tunables(self, FusionConfigError, "fusion")
        if self.scale_interval_max_s < self.scale_interval_min_s:
            raise FusionConfigError("fusion.scale_interval_max_s < scale_interval_min_s")
        if self.buffer_length_s < 2.0 * self.vision_delay_nominal_s:
            raise FusionConfigError("fusion.buffer_length_s must be at least twice vision_delay_nominal_s")
        if self.vision_noise_min_poses > self.vision_noise_window:
            raise FusionConfigError("fusion.vision_noise_min_poses > vision_noise_window: the scale would never move")

    # --- files ------------------------------------------------------------------------------------------------
    @classmethod
    def from_mapping(cls, values: dict[str, Any], base: FusionConfig | None = None, where: str = "") -> FusionConfig:
        """A config with `values` (field name → value) over `base` (default: the defaults). Every unknown key,
        wrong type and out-of-range value is reported in one FusionConfigError (dronestab/tables.py)."""
        problems: list[str] = []
        cfg = apply_table(base or cls(), values, "fusion", where=where, problems=problems)
        if problems:
            raise FusionConfigError("\n".join(problems))
        return cfg

    @classmethod
    def from_toml(cls, path: Path | str, base: FusionConfig | None = None) -> FusionConfig:
        """Load the `[fusion]` table of a TOML file (or the whole file if it has no such table)."""
        try:
            data = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise FusionConfigError(f"cannot read fusion config {path}: {exc}") from exc
        table = data.get("fusion", data)
        if not isinstance(table, dict):
            raise FusionConfigError(f"{path}: [fusion] must be a table")
        return cls.from_mapping(table, base, where=str(path))

    @staticmethod
    def toml_snippet(values: dict[str, float], comments: dict[str, str] | None = None) -> str:
        """A `[fusion]` TOML table of the given tunables (validated against the ranges)."""
        FusionConfig.from_mapping(dict(values))  # raises if a value is out of range
        lines = ["[fusion]"]
        for name, value in values.items():
            note = f"  # {comments[name]}" if comments and name in comments else ""
            lines.append(f"{name} = {value!r}{note}")
        return "\n".join(lines) + "\n"

    @classmethod
    def describe(cls) -> list[tuple[str, object, str, str, str, str]]:
        """(name, default, unit, range, source, meaning) of every tunable, for docs and `--help` tables."""
        rows = []
        for f in fields(cls):
            m = f.metadata
            if "choices" in m:
                rows.append((f.name, f.default, "", "|".join(map(str, m["choices"])), m["source"], m["doc"]))
            else:
                rows.append((f.name, f.default, m["unit"], f"[{m['low']}, {m['high']}]", m["source"], m["doc"]))
        return rows
