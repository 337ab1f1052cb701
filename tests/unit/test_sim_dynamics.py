"""Simulated AR.Drone 2 dynamics: signs of the PCMD axes, identified time constants, steady speed, ground contact,
wind and pushes. Scripted inputs in simulation time, no sockets (services/sim/dynamics.py via SimDrone).

Measured bands (seeded, calm air, trimmed, no latency): tilt τ ≈ 0.16 s (0.143 s lag + one step), speed τ ≈ 1.8 s
from the command (1.72 s drag τ + tilt lag), steady speed at 6° ≈ 1.65 m/s (tum's 17.5·sin 6° = 1.83; g·tan/c1 =
1.78, less ~7 % quadratic body drag), yaw-rate τ ≈ 0.045 s, vertical-speed τ ≈ 1.25 s.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from dronestab.rotations import rotation_world_body
from services.link.navdata import CtrlStateMajor
from services.sim.config import (
    CALM_AIR,
    GRAVITY_M_S2,
    AirframeConfig,
    InnerLoopConfig,
    LatencyConfig,
    PushConfig,
    SensorConfig,
    SimConfig,
    WindConfig,
)
from services.sim.drone import SimDrone
from services.sim.dynamics import MOTORS_OFF, Dynamics, Setpoint

TAKEOFF = 1 << 9
COMMAND_PERIOD_S = 0.03  # the SDK's 30 ms command period
EMAX_RAD = math.radians(12.0)  # indoor euler_angle_max default
# Exact first-order responses need an ideal drone: no attitude errors, no latency.
IDEAL = SimConfig(
    sensors=SensorConfig(trim_error_deg=0.0, attitude_bias_deg=0.0),
    latency=LatencyConfig(command_latency_s=0.0, navdata_latency_s=0.0),
)


def pilot(ref: int, pcmd: tuple[int, float, float, float, float]) -> Callable[[SimDrone], None]:
    """A client sending REF + PCMD every 30 ms."""
    period = round(COMMAND_PERIOD_S / IDEAL.physics_dt_s)
    count = [0]

    def send(d: SimDrone) -> None:
        if count[0] % period == 0:
            d.on_at_traffic()
            d.on_ref(ref)
            d.on_pcmd(*pcmd)
        count[0] += 1

    return send


def hovering(config: SimConfig = IDEAL, wind: WindConfig = CALM_AIR, seed: int = 0) -> SimDrone:
    d = SimDrone(config, wind, seed=seed)
    d.run(9.0, pilot(TAKEOFF, (0, 0.0, 0.0, 0.0, 0.0)))
    assert d.firmware.major == CtrlStateMajor.HOVERING
    return d


def fly(d: SimDrone, pcmd: tuple[int, float, float, float, float], duration_s: float) -> list[tuple[float, ...]]:
    """Fly `pcmd` for `duration_s`; per step: (t since start, roll, pitch, yaw, yaw_rate, x, y, z, vx, vy, vz)."""
    log: list[tuple[float, ...]] = []
    t0 = d.t
    send = pilot(TAKEOFF, pcmd)

    def step(dr: SimDrone) -> None:
        send(dr)
        y = dr.dynamics
        log.append((dr.t - t0, y.roll, y.pitch, y.yaw, y.yaw_rate, y.x, y.y, y.z, y.vx, y.vy, y.vz))

    d.run(duration_s, step)
    return log


def time_to_fraction(t: np.ndarray, v: np.ndarray, v0: float, v1: float, fraction: float = 1 - math.exp(-1)) -> float:
    """First time `v` covers `fraction` of the way from v0 to v1 (the 63 % time constant by default)."""
    progress = (v - v0) / (v1 - v0)
    return float(t[np.argmax(progress >= fraction)])


def test_pitch_negative_accelerates_forward() -> None:
    d = hovering()
    p0 = d.truth().position_world
    fly(d, (1, 0.0, -0.5, 0.0, 0.0), 2.0)
    tr = d.truth()
    assert tr.velocity_world[0] > 0.4  # +x world: forward at yaw 0
    assert abs(tr.velocity_world[1]) < 0.05
    assert tr.pitch_rad > 0.0  # project frame: nose down
    assert tr.position_world[0] - p0[0] > 0.3


def test_roll_positive_moves_right() -> None:
    d = hovering()
    fly(d, (1, 0.5, 0.0, 0.0, 0.0), 2.0)
    tr = d.truth()
    assert tr.velocity_world[1] < -0.4  # right = -y world at yaw 0
    assert abs(tr.velocity_world[0]) < 0.05
    assert tr.roll_rad > 0.0  # right side down


def test_gaz_positive_climbs_negative_descends() -> None:
    d = hovering()
    z0 = d.truth().position_world[2]
    fly(d, (1, 0.0, 0.0, 0.5, 0.0), 2.0)
    z1 = d.truth().position_world[2]
    assert z1 - z0 > 0.25
    assert d.truth().velocity_world[2] > 0.2
    fly(d, (1, 0.0, 0.0, -0.5, 0.0), 3.0)
    assert d.truth().position_world[2] < z1 - 0.15
    assert d.truth().velocity_world[2] < -0.25


def test_yaw_positive_turns_clockwise() -> None:
    d = hovering()
    yaw0 = d.truth().yaw_rad
    fly(d, (1, 0.0, 0.0, 0.0, 0.5), 1.0)
    turned = math.degrees(d.truth().yaw_rad - yaw0)
    # 0.5 × 100 °/s for 1 s, clockwise = world yaw decreasing; the 0.04 s lag costs ~2°.
    assert -51.0 < turned < -45.0


def test_tilt_time_constant_and_steady_tilt() -> None:
    d = hovering()
    log = np.array(fly(d, (1, 0.0, -0.5, 0.0, 0.0), 1.5))
    target = 0.5 * EMAX_RAD
    assert log[-1, 2] == pytest.approx(target, rel=1e-3)
    tau = time_to_fraction(log[:, 0], log[:, 2], log[0, 2], target)
    assert 0.13 <= tau <= 0.19  # [tum] 0.143 s lag + the one-step command arrival


def test_speed_time_constant_and_steady_speed() -> None:
    d = hovering()
    log = np.array(fly(d, (1, 0.0, -0.5, 0.0, 0.0), 12.0))
    v_ss = log[-1, 8]
    tilt = 0.5 * EMAX_RAD
    model = GRAVITY_M_S2 * math.tan(tilt) / 0.58  # tum's identified linear-drag model: 1.78 m/s
    assert 0.88 * model <= v_ss <= 1.0 * model  # less a few % of quadratic body drag
    assert abs(log[-1, 8] - log[-200, 8]) < 0.01  # steady
    tau = time_to_fraction(log[:, 0], log[:, 8], 0.0, v_ss)
    assert 1.5 <= tau <= 2.0  # [tum] 1.72 s (+ tilt lag, − body drag)


def test_yaw_rate_time_constant() -> None:
    d = hovering()
    log = np.array(fly(d, (1, 0.0, 0.0, 0.0, 1.0), 0.5))
    target = -math.radians(100.0)
    assert log[-1, 4] == pytest.approx(target, rel=1e-3)
    tau = time_to_fraction(log[:, 0], log[:, 4], 0.0, target)
    assert 0.03 <= tau <= 0.06  # [tum] 0.04 s + one step


def test_vertical_speed_time_constant() -> None:
    d = hovering()
    d.on_config("control:altitude_max", "10000")
    log = np.array(fly(d, (1, 0.0, 0.0, 0.5, 0.0), 6.0))
    target = 0.5 * 0.7  # gaz × control_vz_max
    assert log[-1, 10] == pytest.approx(target, rel=0.02)
    tau = time_to_fraction(log[:, 0], log[:, 10], log[0, 10], target)
    assert 1.0 <= tau <= 1.5  # [tum] 1.25 s


def test_euler_angle_max_halved_halves_the_tilt() -> None:
    d = hovering()
    d.on_config("control:euler_angle_max", f"{EMAX_RAD / 2:.6f}")
    log = np.array(fly(d, (1, 0.0, -1.0, 0.0, 0.0), 1.5))
    assert log[-1, 2] == pytest.approx(EMAX_RAD / 2, rel=1e-3)


def test_control_vz_max_and_control_yaw_scale() -> None:
    d = hovering()
    d.on_config("control:altitude_max", "10000")
    d.on_config("control:control_vz_max", "1400")
    d.on_config("control:control_yaw", f"{math.radians(200):.6f}")
    log = np.array(fly(d, (1, 0.0, 0.0, 0.5, 0.5), 6.0))
    assert log[-1, 10] == pytest.approx(0.7, rel=0.04)  # less ~2 % of vertical body drag
    assert log[-1, 4] == pytest.approx(-math.radians(100.0), rel=1e-3)


def test_altitude_max_is_a_ceiling() -> None:
    d = hovering()
    d.on_config("control:altitude_max", "1500")
    fly(d, (1, 0.0, 0.0, 1.0, 0.0), 8.0)
    assert 1.3 < d.truth().height_above_floor_m <= 1.55


def test_mean_wind_pushes_a_drone_flying_level() -> None:
    wind = WindConfig(mean_speed_m_s=1.0, mean_direction_rad=math.pi / 2, turbulence_accel_rms_m_s2=0.0)
    d = hovering(wind=wind)
    fly(d, (1, 0.0, 0.0, 0.0, 0.0), 8.0)  # level, no onboard hover: drifts downwind (+y) towards the wind speed
    v = d.truth().velocity_world
    assert 0.8 < v[1] < 1.0
    assert abs(v[0]) < 0.05


def test_push_moves_the_drone_aside_then_the_onboard_hover_brings_it_back() -> None:
    # Without velocity bias and noise the onboard hover's dead reckoning returns the drone to where it was pushed from
    # (with the bias it then drifts on: tests/unit/test_sim_firmware.py measures that band).
    config = SimConfig(
        sensors=SensorConfig(trim_error_deg=0.0, attitude_bias_deg=0.0, velocity_bias_m_s=0.0, velocity_noise_m_s=0.0),
        latency=IDEAL.latency,
    )
    d = hovering(config)
    p0 = d.truth().position_world.copy()
    d.push(0.0, 0.2)
    send = pilot(TAKEOFF, (0, 0.0, 0.0, 0.0, 0.0))
    d.run(PushConfig().duration_s, send)
    moved = d.truth().position_world - p0
    assert 0.17 <= moved[1] <= 0.23
    assert abs(moved[0]) < 0.02
    assert abs(d.truth().velocity_world[1]) < 0.15  # the hand let go at rest (nearly)
    d.run(4.0, send)
    assert np.linalg.norm(d.truth().position_world - p0) < 0.05


def test_velocity_impulse() -> None:
    d = hovering()
    v0 = d.truth().velocity_world.copy()
    d.push_velocity(0.5, -0.2, 0.1)
    assert np.allclose(d.truth().velocity_world - v0, (0.5, -0.2, 0.1))


def test_ground_contact_no_falling_through_and_friction() -> None:
    af = AirframeConfig()
    dyn = Dynamics(af, InnerLoopConfig(), PushConfig(), position=(0.0, 0.0, 1.0))
    dyn.in_contact = False
    dyn.vx = 2.0
    h = 0.005
    zs = []
    for _ in range(int(3.0 / h)):
        dyn.step(h, MOTORS_OFF, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)
        zs.append(dyn.z)
    assert min(zs) >= af.landed_height_m
    assert dyn.in_contact
    assert dyn.last_impact_speed_m_s == pytest.approx(math.sqrt(2 * GRAVITY_M_S2 * 0.95), rel=0.05)
    assert dyn.vx == 0.0 and dyn.vz == 0.0  # friction stopped the slide
    # A floor step under a drone standing on it lifts it (never below the floor).
    dyn.step(h, MOTORS_OFF, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.3)
    assert dyn.z == pytest.approx(0.3 + af.landed_height_m)


def test_hover_thrust_balances_weight_and_tilt_gives_g_tan() -> None:
    dyn = Dynamics(AirframeConfig(), InnerLoopConfig(), PushConfig(), position=(0.0, 0.0, 1.0))
    dyn.in_contact = False
    sp = Setpoint(motors_on=True, roll_rad=0.0, pitch_rad=0.1)
    h = 0.005
    for _ in range(int(1.5 / h)):  # tilt settled, speed still small
        dyn.step(h, sp, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)
        dyn.vx = dyn.vy = 0.0  # hold the speed at 0: no drag
    assert dyn.ax == pytest.approx(GRAVITY_M_S2 * math.tan(0.1), rel=0.01)
    assert abs(dyn.az) < 0.01


def test_truth_frames_are_consistent() -> None:
    d = hovering()
    fly(d, (1, 0.3, -0.2, 0.0, 0.4), 1.0)
    tr = d.truth()
    assert np.allclose(tr.R_world_body, rotation_world_body(tr.roll_rad, tr.pitch_rad, tr.yaw_rad))
    assert np.allclose(tr.R_world_body @ tr.R_world_body.T, np.eye(3))
    w, x, y, z = tr.q_world_body
    r_from_q = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    assert np.allclose(r_from_q, tr.R_world_body)
    assert np.allclose(tr.T_world_body[:3, 3], tr.position_world)
    assert tr.omega_body[2] < 0.0  # clockwise yaw rate
