"""Every tunable of the control service in one place, with its unit, valid range (checked) and where it comes from.

Role: plain frozen data, no behaviour. `ControlConfig` is built once (defaults or the CLI) and handed to the
controller, the safety rules, the service and `dronestab tune`. Sources, as in services/sim/config.py:

- [paper]   Škoda & Barták 2015, "Drone Control": four independent PID controllers (x, y, z, yaw), the I term set
            to zero "to prevent the wind-up effect and overshooting", x/y outputs rotated into the drone frame and
            used as the two tilt angles, z as vertical speed, yaw as rotational speed; the state predicted by the
            expected latency is the input.
- [tum]     tum_ardrone (ANCHORS.md): identified model (tilt τ 0.14 s, speed τ 1.7 s i.e. drag 0.58 1/s, yaw-rate
            τ 0.04 s, vertical-speed τ 1.25 s), autopilot gains (roll/pitch Kp 0.5, Kd 0.35; gaz Kp 0.6, Kd 0.1,
            Ki 0.001, clamp [-0.25, 0.8]; yaw Kp 0.05 per degree), commands re-sent at least every 110 ms.
- [anchor]  the hold-limit model study (ANCHORS.md): robust PD with prediction Kp 1.41 / Kd 1.41 (PM 46°), without
            prediction Kp 0.35 / Kd 0.50 (PM 45°), in u per m with 1 u = 24° of tilt; doubled here because our
            1 u = `euler_angle_max` = 12°.
- [proto]   the link's AT*CONFIG values (services/link/config.py): euler_angle_max 12°, control_vz_max 700 mm/s,
            control_yaw 100°/s; its command timeout 150 ms.
- [tuned]   chosen with `dronestab tune` (python-control, services/control/tune.py); each says the numbers.
- [design]  DESIGN.md / the brief (safety rules).

Units of the gains: a command fraction "u" in [-1, 1] is a fraction of the configured maximum (tilt
`euler_angle_max`, vertical speed `control_vz_max`, yaw rate `control_yaw`), so x/y gains are in u per m, u per m/s,
u per m·s; z gains in u (of control_vz_max) per m, per m/s, per m·s; yaw in u (of control_yaw) per rad.

Each numeric field is declared with `tunable(default, unit, low, high)` (dronestab/tunables.py), checked by
`check_tunables` first in `__post_init__`; the cross-field rules follow it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Final

from dronestab.tunables import check_tunables, tunable

DEG: Final = math.pi / 180.0


class ControlConfigError(ValueError):
    """A control tunable is out of its documented range."""


@dataclass(frozen=True, slots=True)
class PidGains:
    """Gains and limits of one PID axis (units per axis: see the module docstring)."""

    kp: float = tunable(unit="u per unit of error", low=0.0, high=20.0)
    """[u per unit of error] 0–20. Proportional gain."""
    kd: float = tunable(0.0, "u per unit/s", 0.0, 20.0)
    """[u per unit/s] 0–20. Derivative gain, applied to (reference rate − **estimated** rate), never to a
    differenced error."""
    ki: float = tunable(0.0, "u per unit·s", 0.0, 10.0)
    """[u per unit·s] 0–10. Integral gain; 0 disables the integrator (the paper's choice)."""
    i_limit: float = tunable(0.2, "u", 0.0, 1.0)
    """[u] 0–1. Anti-windup: the integral term |ki·∫e| never exceeds this; it also stops integrating while the
    output is saturated in the error's direction (conditional integration)."""
    out_min: float = tunable(-1.0, "u", -1.0, 0.0)
    """[u] -1–0. Lower output clamp."""
    out_max: float = tunable(1.0, "u", 0.0, 1.0)
    """[u] 0–1. Upper output clamp."""

    def __post_init__(self) -> None:
        check_tunables(self, ControlConfigError)
        if self.out_max - self.out_min <= 0.0:
            raise ControlConfigError(f"PidGains output range [{self.out_min}, {self.out_max}] is empty")


@dataclass(frozen=True, slots=True)
class ModelConfig:
    """The identified closed-loop model of the AR.Drone 2 (per horizontal axis) and the loop's delays: used by
    `dronestab tune` and by the goto feed-forward. Must match what the link configures on the drone."""

    euler_angle_max_rad: float = tunable(12.0 * DEG, "rad", 0.05, 0.52)
    """[rad] 0.05–0.52. Tilt of a ±1 roll/pitch fraction. [proto] the link's control:euler_angle_max (12°)."""
    control_vz_max_m_s: float = tunable(0.7, "m/s", 0.2, 2.0)
    """[m/s] 0.2–2. Vertical speed of a ±1 vz fraction. [proto] control_vz_max 700 mm/s."""
    control_yaw_rad_s: float = tunable(100.0 * DEG, "rad/s", 0.7, 6.11)
    """[rad/s] 0.7–6.11. Yaw rate of a ±1 yaw fraction. [proto] control_yaw 100°/s."""
    tilt_time_constant_s: float = tunable(1.0 / 7.0, "s", 0.02, 1.0)
    """[s] 0.02–1. Roll/pitch follow their reference with this first-order lag. [tum] 1/c3 = 0.143 s."""
    speed_drag_1_s: float = tunable(0.58, "1/s", 0.0, 5.0)
    """[1/s] 0–5. Horizontal speed decays at this rate (v̇ = g·tilt − drag·v). [tum] c1 = 0.58 (τ 1.72 s)."""
    vz_time_constant_s: float = tunable(1.25, "s", 0.05, 5.0)
    """[s] 0.05–5. Vertical speed follows its reference with this lag. [tum] 1/c7 = 1.25 s."""
    yaw_rate_time_constant_s: float = tunable(0.04, "s", 0.005, 1.0)
    """[s] 0.005–1. Yaw rate follows its reference with this lag. [tum] 1/c5 = 0.04 s."""
    loop_delay_s: float = tunable(0.2, "s", 0.0, 1.0)
    """[s] 0–1. Measurement → actuation delay without prediction: video ~0.135 s + commands ~0.06 s. [anchor]
    [paper]."""
    command_delay_s: float = tunable(0.07, "s", 0.0, 1.0)
    """[s] 0–1. What fusion's prediction must still cover: fusion compensates the measurement delays itself (each
    sample is fused at its sample time, the state propagated to now through the commands in force), so a command
    computed now acts after its own way to the motors: 60 ms [anchor] (the simulator's command latency) + state →
    command → PCMD datagram ~5 ms (`dronestab eval hold` measures 2–3 ms) + the physics' 5 ms sampling. [tuned]"""
    prediction_horizon_s: float = tunable(0.08, "s", 0.0, 1.0)
    """[s] 0–1. How far ahead fusion predicts (FusionState.predicted; must match FusionConfig.prediction_horizon_s).
    [tuned] the command delay plus ~10 ms: the paper's 0.2 s covered the measurement delay too, which fusion already
    compensates, and predicting 0.13 s past the command's action only added the prediction's error (the velocity,
    ~20 mm/s, enters through Kd): in the simulator 0.08 s held 8 % closer than 0.2 s (same seeds, same gains)."""

    def __post_init__(self) -> None:
        check_tunables(self, ControlConfigError)


@dataclass(frozen=True, slots=True)
class SafetyConfig:
    """When the controller gives the drone back to its firmware hover, or lands it (safety.py)."""

    max_state_age_s: float = tunable(0.3, "s", 0.05, 2.0)
    """[s] 0.05–2. A fusion state whose sample is older than this → hover. [design] 0.3 s."""
    max_navdata_age_s: float = tunable(0.5, "s", 0.05, 5.0)
    """[s] 0.05–5. Navdata older than this (battery, emergency and flying state unknown) → hover. [estimate] the
    link publishes navdata at 15–200 Hz; 0.5 s is many lost packets."""
    max_position_cov_trace_m2: float = tunable(0.25, "m²", 0.001, 100.0)
    """[m²] 0.001–100. Trace of the position covariance (x, y, z) above this → hover (σ ≈ 0.29 m per axis).
    [estimate] tum fuses vision with 0.2² m² per axis; a trace beyond 6× that means the estimate is lost."""
    max_vision_lost_s: float = tunable(1.5, "s", 0.0, 60.0)
    """[s] 0–60. Vision lost (fusion on navdata alone) longer than this while a vision-based mode flies → hover.
    [estimate] navdata dead reckoning drifts ~1 cm/s (ANCHORS.md): 1.5 s is ~2 cm."""
    require_map: bool = True
    """Hold and goto need the visual map (FusionState.vision_used); they are refused before it exists and the
    vision-lost rule applies to them. False: they may fly on navdata alone (drifts ~20 cm in 20 s)."""
    land_battery_pct: float = tunable(15.0, "%", 0.0, 100.0)
    """[%] 0–100. Battery below this → land. [estimate] the firmware's own VBAT_LOW comes at 20 %."""
    land_on_low_battery_flag: bool = True
    """The firmware's VBAT_LOW state bit also lands the drone."""
    geofence_radius_m: float = tunable(3.0, "m", 0.2, 1000.0)
    """[m] 0.2–1000. Horizontal distance from the world origin (the first keyframe) beyond which → hover, then
    land. [estimate] a room."""
    geofence_altitude_m: float = tunable(2.5, "m", 0.3, 100.0)
    """[m] 0.3–100. Height above the floor (navdata ultrasound altitude) beyond which → hover, then land.
    [estimate] below a 3 m ceiling, inside the firmware's altitude_max 3 m."""
    geofence_min_altitude_m: float = tunable(0.3, "m", 0.0, 5.0)
    """[m] 0–5. Goto targets lower than this above the floor are refused. [estimate] the firmware hovers ≥ 0.3 m."""
    geofence_hover_s: float = tunable(1.0, "s", 0.0, 30.0)
    """[s] 0–30. After a geofence breach, firmware hover this long before landing. [estimate]"""

    def __post_init__(self) -> None:
        check_tunables(self, ControlConfigError)
        if self.geofence_min_altitude_m >= self.geofence_altitude_m:
            raise ControlConfigError("SafetyConfig.geofence_min_altitude_m must be below geofence_altitude_m")


@dataclass(frozen=True, slots=True)
class CoastConfig:
    """Coasting (coast.py): hold and goto keep flying on the controller's own navdata dead reckoning, started from
    the last fresh fusion state, while the fusion state is stale (older than `SafetyConfig.max_state_age_s`) and
    navdata is fresh — instead of the firmware hover, which drifts ~5–10 cm/s after its first second."""

    max_s: float = tunable(3.0, "s", 0.0, 10.0)
    """[s] 0–10. Coast at most this long, counted from its first tick; then (or with navdata stale too, or the
    grown covariance above `SafetyConfig.max_position_cov_trace_m2`) the firmware hover as without coasting;
    0 = never coast. [estimate] the supervisor restarts a killed fusion in 1.1–2.0 s (loaded machine), a SIGSTOP
    row lasts 3 s; navdata dead reckoning drifts ~1–3 cm/s (the bias below)."""
    drift_sigma_m_s: float = tunable(0.03, "m/s", 0.0, 1.0)
    """[m/s] 0–1. The dead reckoning's horizontal variance grows by (this · time since the last fusion state)² per
    axis: the navdata velocity bias left after the estimate below. [anchor] the bias's 0.03 m/s RMS."""
    velocity_filter_s: float = tunable(0.3, "s", 0.01, 5.0)
    """[s] 0.01–5. The dead reckoning's velocity follows navdata's with this time constant, the model's acceleration
    on navdata's attitude in between (a complementary filter): navdata's 0.1 m/s of noise → ~0.03 m/s. [estimate]"""
    fusion_velocity_bias: bool = True
    """Remove the anchor's navdata velocity bias (fusion's bx, by states, `FusionState.nav_velocity_bias_*`) from the
    dead reckoning; `velocity_bias` below is then not used. [measured] in the in-process model (college-room, 6 seeds,
    a fusion outage 5 s after the push) the median worst error 61 → 50 mm (1.2 s outage), 98 → 70 mm (2 s),
    154 → 107 mm (3 s)."""
    velocity_bias: bool = False
    """Without `fusion_velocity_bias`: remove an estimated navdata velocity bias (the exponential mean below of
    navdata − fusion velocity, heading frame) from the dead reckoning. [measured] off: in the in-process model
    (1.2 s outage, seeds 2 and 4) it made the worst error 64/72 mm against 45/49 mm without it — the mean disagreed
    with the simulator's own bias by ~0.04 m/s."""
    bias_time_constant_s: float = tunable(1.0, "s", 0.05, 60.0)
    """[s] 0.05–60. Time constant of the exponential means of the navdata velocity bias (navdata − fusion velocity,
    heading frame) and of the floor height (fusion z − altitude), over the ticks whose state used vision. [tuned]
    the simulator's bias is correlated over 2 s; the navdata noise (0.1 m/s, 20 ms) averages to ~0.01 m/s in 1 s."""

    def __post_init__(self) -> None:
        check_tunables(self, ControlConfigError)


@dataclass(frozen=True, slots=True)
class GotoConfig:
    """The goto mode: a straight-line reference with a trapezoidal speed profile, then arrival (behaviours.py)."""

    speed_m_s: float = tunable(0.5, "m/s", 0.02, 3.0)
    """[m/s] 0.02–3. Cruise speed of the reference. [estimate] slow enough for PTAM to keep tracking indoors."""
    accel_m_s2: float = tunable(0.5, "m/s²", 0.05, 5.0)
    """[m/s²] 0.05–5. Acceleration of the reference (≈ 2.9° of tilt). [estimate]"""
    yaw_rate_rad_s: float = tunable(30.0 * DEG, "rad/s", 0.05, 3.0)
    """[rad/s] 0.05–3. Turn rate of the yaw reference. [tum] fast yaw makes PTAM lose tracking: 30°/s."""
    arrive_position_m: float = tunable(0.08, "m", 0.01, 2.0)
    """[m] 0.01–2. Arrived when within this distance (3-D) of the goal ... [estimate]"""
    arrive_speed_m_s: float = tunable(0.1, "m/s", 0.01, 2.0)
    """[m/s] 0.01–2. ... moving slower than this ... [estimate]"""
    arrive_yaw_rad: float = tunable(5.0 * DEG, "rad", 0.005, 1.0)
    """[rad] 0.005–1. ... within this yaw ... [estimate]"""
    arrive_dwell_s: float = tunable(0.3, "s", 0.0, 10.0)
    """[s] 0–10. ... for this long. [estimate]"""

    def __post_init__(self) -> None:
        check_tunables(self, ControlConfigError)


@dataclass(frozen=True, slots=True)
class InitConfig:
    """The automatic map-initialisation manoeuvre (behaviours.py): hold, keyframe, baseline move, hold, keyframe."""

    settle_min_s: float = tunable(1.0, "s", 0.0, 30.0)
    """[s] 0–30. Hold at least this long before each keyframe ... [tum] autoInit hovers 0.8 s before keyframe 2."""
    settle_max_s: float = tunable(5.0, "s", 0.1, 60.0)
    """[s] 0.1–60. ... and at most this long (then the keyframe is taken anyway). [estimate]"""
    settle_speed_m_s: float = tunable(0.05, "m/s", 0.005, 1.0)
    """[m/s] 0.005–1. ... until slower than this. [estimate]"""
    baseline_right_m: float = tunable(0.10, "m", -2.0, 2.0)
    """[m] -2–2. The known baseline: move this far to the right (body −y) between the keyframes; negative = left.
    [paper] "move the drone 10 cm to the right"."""
    baseline_up_m: float = tunable(0.15, "m", -0.5, 0.5)
    """[m] -0.5–0.5. ... and this far up at the same time. The vision service fixes the map's scale from the
    altitude change (the ultrasound altimeter is precise; the navdata velocities that give the sideways part drift,
    measured: a 25 cm true move read as 17 cm), as tum_ardrone's autoInit climbs for the same reason. [tum]"""
    baseline_speed_m_s: float = tunable(0.1, "m/s", 0.02, 1.0)
    """[m/s] 0.02–1. Speed of the baseline move. [estimate] slow: navdata-only dead reckoning is good over ~1 s."""
    baseline_max_extra_s: float = tunable(1.0, "s", 0.0, 60.0)
    """[s] 0–60. The baseline move ends at the latest this long after its reference reached the goal, arrived or not
    (keyframe 2 takes the move the filter saw, so a goal missed by a few cm costs nothing). [measured] in-process,
    house-frontage (1 m/s wind, gusts), 5 seeds: waiting for the arrival (within 8 cm and 0.1 m/s, 3-D, the filter's
    vertical speed lagging the gusts) made the move last 3-10 s (6-40 s without the wind feed-forward; on the bus 22
    s), and the navdata-only displacement that is the prior of the init drifts ~0.06 m per √s (the velocity bias)."""
    keyframe_timeout_s: float = tunable(15.0, "s", 0.2, 30.0)
    """[s] 0.2–30. An ops/keyframe without a reply after this fails the manoeuvre; the second one's reply waits for
    the mapper's initialisation (LK, E and H, bundle adjustment): measured 1–4 s with the whole stack on 2 cores, so
    3 s failed `make run` now and then. [measured]"""
    baseline_check: bool = True
    """Before the second keyframe, compare the filter's displacement since the baseline move started (what the vision
    service takes as the baseline, and from its climb the map's scale) with the commanded move (behaviours.py
    `CheckBaseline`, the limits below); a move that disagrees is flown again towards the commanded goal, and the
    initialisation fails with the reason when it still disagrees after `baseline_check_reflights`. [measured]
    in-process, house-frontage (1 m/s wind, gusts), 12 seeds of the 10 cm right + 15 cm up move: the climb the filter
    saw was +0.7..+35 cm (seed 0: −11.7 cm, as the bus run's seed 0 that went 19 cm down and built a map that fusion
    then gated and re-based until its covariance ran away); college-room 8 seeds: +14..+26 cm. With the check: seed
    0 flown again and accepted at +11.8 cm, seed 9 (+0.7, +5.3, +3.6 cm: a long down-gust against the P-only vertical
    loop) failed after two re-flights, the other ten as before; on the bus (vision, seed 0) the 9.3 cm descent was
    flown again and the hold ended 0.056 m from its point (1.94 m before)."""
    baseline_check_min_climb_fraction: float = tunable(0.4, "-", 0.0, 1.0)
    """[-] 0–1. When the move climbs (|baseline_up_m| ≥ 2 cm), the measured climb must go the commanded way by at least
    this fraction of it (0.4: 6 cm of 15): less gives the vision service no altimeter scale (mapper_core needs ≥ 5 cm
    and a direction climbing ≥ 0.3; 6 cm up with 10 cm sideways climbs 0.51), so the map's scale would come from the
    drifting navdata length; a descent, a map grown from a move other than the one commanded. [estimate]"""
    baseline_check_max_angle_rad: float = tunable(math.radians(45.0), "rad", 0.05, math.pi / 2)
    """[rad] 0.05–π/2. The measured displacement's direction within this of the commanded one (the initialiser's motion
    prior; its own limit for an image solution is InitConfig.max_prior_angle_deg in vision). [measured] the accepted
    in-process moves above: ≤ 30° (a climb overshooting in the gusts). [estimate]"""
    baseline_check_length_ratio_min: float = tunable(0.5, "-", 0.05, 1.0)
    """[-] 0.05–1. The measured displacement at least this times the commanded length ... [estimate]"""
    baseline_check_length_ratio_max: float = tunable(2.5, "-", 1.0, 10.0)
    """[-] 1–10. ... and at most this times it (in-process accepted moves: 0.7–2.0 ×; a longer baseline only adds
    parallax, but one far beyond the command is a gust or a filter jump, not a move). [estimate]"""
    baseline_check_reflights: int = tunable(2, "-", 0, 5)
    """[-] 0–5. A disagreeing move is flown again (towards the commanded goal from where keyframe 1 was taken, then
    the settle) up to this many times before the initialisation fails. Keyframe 1 stays: the vision service's
    initialisation waits for the second keyframe, so this manoeuvre cannot start over by itself. [estimate]"""

    def __post_init__(self) -> None:
        check_tunables(self, ControlConfigError)
        if self.settle_min_s > self.settle_max_s:
            raise ControlConfigError("InitConfig.settle_min_s must not exceed settle_max_s")
        if math.hypot(self.baseline_right_m, self.baseline_up_m) < 0.02:
            raise ControlConfigError("InitConfig.baseline_right_m must be at least 2 cm (a baseline to triangulate)")


@dataclass(frozen=True, slots=True)
class LandConfig:
    """The land mode: ask the link (ops/land) and hover until it confirms."""

    timeout_s: float = tunable(10.0, "s", 1.0, 60.0)
    """[s] 1–60. How long one ops/land request may take (the link replies once LANDED). [estimate] ~3 s from 1 m."""
    retry_s: float = tunable(1.0, "s", 0.1, 30.0)
    """[s] 0.1–30. Wait before asking again after a failed ops/land. [estimate]"""
    attempts: int = tunable(5, "-", 1, 100)
    """[-] 1–100. Failed ops/land requests before the land mode gives up (the firmware's own watchdog and
    low-battery landing remain). [estimate]"""

    def __post_init__(self) -> None:
        check_tunables(self, ControlConfigError)


def _xy_gains() -> PidGains:
    # [tuned] with `dronestab tune` at the configured delays: the 0.08 s prediction covers the 70 ms command delay,
    # leaving half a 50 Hz control period (10 ms): phase margin 46.4°, gain margin 26.6 dB, crossover 3.8 rad/s,
    # back from a step within 10 % in 1.3 s, no overshoot; 41.3° if the prediction left 33 ms. Chosen as the
    # smallest integral of the squared step error (the return from a push) among the PD gains with ≥ 46° and
    # ≥ 6 dB: 0.52 s against 0.62 s for the former Kp 2.5 / Kd 2.2 (48.7°). In the simulator (fusion in the loop,
    # oracle vision, six seeds) 3 % closer than 2.5 / 2.2. The steady push is the disturbance feed-forward's
    # (ControlConfig.disturbance_feedforward), not an integrator's: Ki 1–3 gained < 5 mm with a perfect state and
    # nothing measurable with fusion in the loop (2026-12). The anchor's robust PD (Kp 1.41, Kd 1.41 per 24° =
    # 2.82 / 2.82 per 12°) is slower (its Kd carries more of the ~20 mm/s velocity error of the prediction).
    return PidGains(kp=3.0, kd=2.0, ki=0.0, i_limit=0.2, out_min=-0.6, out_max=0.6)


def _xy_unpredicted_gains() -> PidGains:
    # [anchor] the robust PD without prediction (0.35 / 0.50 per 24° → 0.70 / 1.00 per 12°): phase margin 45.9° at
    # the full 0.2 s loop delay + 16.7 ms sampling (`dronestab tune`); 46.7° at 50 Hz (10 ms).
    return PidGains(kp=0.7, kd=1.0, ki=0.0, i_limit=0.2, out_min=-0.6, out_max=0.6)


def _z_gains() -> PidGains:
    # [tuned] tum's gaz Kp 0.6, Kd 0.1 (at its 0.6 m/s per u: 0.5 / 0.1 here) is a 0.32 rad/s loop: in the simulator
    # (vertical turbulence 0.025 m/s² RMS) a hold's height error was 30–48 mm RMS. Kp 1.5, Kd 0.8: 0.81 rad/s,
    # phase margin 67° with prediction and 58° without, 10 % settling 2.8 s, 6–9 % overshoot (`dronestab tune`);
    # 15–22 mm RMS in the simulator (Kp 1.0 / Kd 0.5: 19–30 mm). tum's Ki 0.001 is negligible (the firmware's
    # vertical-speed loop already removes a steady error): 0. Clamp: tum's [-0.25, 0.8] with its descent twice as
    # fast per u (k = 2) → −0.43 here for the same 0.3 m/s down; −0.4.
    return PidGains(kp=1.5, kd=0.8, ki=0.0, i_limit=0.1, out_min=-0.4, out_max=0.8)


def _yaw_gains() -> PidGains:
    # [tum] 0.05 u per degree (2.9 u per rad at 90°/s per u) is a 4.5 rad/s loop; fast yaw loses PTAM's tracking
    # and leaves only ~25° of phase margin without prediction. 1.0 u per rad (1.75 rad/s bandwidth, PM > 60° at
    # 0.2 s delay) and ±0.3 u (30°/s).
    return PidGains(kp=1.0, kd=0.0, ki=0.0, i_limit=0.1, out_min=-0.3, out_max=0.3)


@dataclass(frozen=True, slots=True)
class ControlConfig:
    """Everything the control service needs. Frozen and validated on construction."""

    rate_hz: float = tunable(50.0, "Hz", 5.0, 100.0)
    """[Hz] 5–100. Control rate: a command on every new fusion state, at most this often, and at least at
    rate/1.5 without one (stale checks, status). [tuned] fusion publishes at 50 Hz (FusionConfig.publish_rate_hz):
    at 30 Hz (tum's, the paper's video rate) a state arriving 20 ms after the last tick waited 13 ms for the rate cap
    (the state → command latency was ~11 ms median); at 50 Hz every state is answered at once."""
    command_ttl_ms: int = tunable(150, "ms", 20, 1000)
    """[ms] 20–1000. Validity of each command after its computation (the link hovers when it runs out; it also
    applies its own 150 ms timeout). [tum] commands re-sent at least every 110 ms; 4.5 control periods."""
    min_prediction_lead_s: float = tunable(0.05, "s", 0, 1)
    """[s] 0–1. FusionState.predicted must lie at least this far past now to count as a prediction; otherwise
    the slower `xy_unpredicted` gains fly (the loop then carries the whole measurement delay). [tuned]"""
    xy: PidGains = field(default_factory=_xy_gains)
    """x/y in the world frame, output rotated into the body by yaw: u of euler_angle_max per m, per m/s, per m·s."""
    xy_unpredicted: PidGains = field(default_factory=_xy_unpredicted_gains)
    """x/y gains used while the fusion state carries no prediction (see min_prediction_lead_s)."""
    z: PidGains = field(default_factory=_z_gains)
    """Altitude: u of control_vz_max per m, per m/s, per m·s."""
    yaw: PidGains = field(default_factory=_yaw_gains)
    """Yaw: u of control_yaw per rad (D on the estimated yaw rate, per rad/s)."""
    feedforward: bool = True
    """Goto adds the model's tilt for the reference's acceleration and drag, (a_ref + drag·v_ref)/(g·tilt_max),
    and v_ref/control_vz_max to the vertical output."""
    disturbance_feedforward: bool = True
    """Cancel fusion's estimated horizontal disturbance acceleration d (FusionState.disturbance_x/y: turbulence,
    wind, trim error) with a tilt: u_ff = −atan(gain·d/g)/euler_angle_max per world axis, added to the x/y outputs
    before they are rotated into the body by yaw. It removes the PD's steady offset (0.195 m per m/s² of constant
    push) and answers a disturbance before it has moved the drone (the anchor's "only if the predictor also carries
    a disturbance estimate"). Off while the estimate is too uncertain (`disturbance_ff_max_sigma_m_s2`)."""
    disturbance_ff_gain: float = tunable(1.0, "-", 0.0, 1.5)
    """[-] 0–1.5. Fraction of the estimated disturbance cancelled. [physics] 1: the Kalman mean is the best guess;
    less only if the estimate were noisier than the disturbance."""
    disturbance_ff_max_u: float = tunable(0.4, "u", 0.0, 1.0)
    """[u] 0–1. The feed-forward's length (the x/y pair as a vector) never exceeds this (4.8° of tilt at 12° per u,
    0.82 m/s²: a 1 m/s wind's drag is ~0.6 m/s², which the former 0.25 (0.51 m/s²) cut short; a push by hand is not
    a disturbance to lean into). [estimate]"""
    disturbance_ff_max_sigma_m_s2: float = tunable(0.25, "m/s²", 0.001, 5.0)
    """[m/s²] 0.001–5. Feed-forward only while both disturbance standard deviations (FusionState.disturbance_var_x/y)
    are below this: the estimate must have learnt something — the wind's prior (FusionConfig.wind_sigma_m_s 1 m/s)
    alone is 0.58 m/s² of drag σ. Holding, the σ of d + c_drag·w is ~0.10 m/s² (FusionConfig
    wind_process_noise_m_s_sqrt_s 0.3; ~0.063 at 0.1); what is within it is shrunk away
    (`disturbance_ff_shrink_sigmas`), so the gate only has to sit well between the two: at the former 0.1 a holding
    σ of 0.101 switched the feed-forward off for good and left the wind's drag to the PD (9 cm downwind). [measured]
    2026-12, in-process hold (oracle, seeds 0-4, shrink 1, max 0.4 u): house-frontage error after 0.076 -> 0.060 m
    (gate 0.1, wind walk 0.1) -> 0.034 (gate 0.25, wind walk 0.3)."""
    disturbance_ff_shrink_sigmas: float = tunable(1.0, "sigmas", 0.0, 10.0)
    """[sigmas] 0–10. Each axis's estimate d is flown as d·d²/(d² + (k·σ)²), σ its standard deviation (0: as it
    is): an estimate well above its σ (a steady wind's ~0.6 m/s²) is cancelled whole, one within it (indoor
    turbulence, ~0.02) mostly left to the feedback, so the estimate's noise is not flown. [measured] house-frontage
    in-process (as above): k 1 -> 0.060 m, k 2 -> 0.064."""
    model: ModelConfig = field(default_factory=ModelConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    coast: CoastConfig = field(default_factory=CoastConfig)
    goto: GotoConfig = field(default_factory=GotoConfig)
    init: InitConfig = field(default_factory=InitConfig)
    land: LandConfig = field(default_factory=LandConfig)

    def __post_init__(self) -> None:
        check_tunables(self, ControlConfigError)
        if self.command_ttl_ms < 1000.0 / self.rate_hz:
            raise ControlConfigError(
                f"ControlConfig.command_ttl_ms {self.command_ttl_ms} is shorter than one control period "
                f"({1000.0 / self.rate_hz:.0f} ms): every command would expire before the next"
            )

    @property
    def period_s(self) -> float:
        """[s] One control period."""
        return 1.0 / self.rate_hz

    def describe(self) -> dict[str, object]:
        """The tunables as a nested dict (for `dronestab tune --json` and logs)."""

        def conv(obj: object) -> object:
            if hasattr(obj, "__dataclass_fields__"):
                return {f.name: conv(getattr(obj, f.name)) for f in fields(obj)}  # type: ignore[arg-type]
            return obj

        result = conv(self)
        assert isinstance(result, dict)
        return result
