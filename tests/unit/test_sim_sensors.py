"""Simulated AR.Drone 2 sensors and outputs: navdata dead-reckoning drift, native frames and units, noise, the yaw
zero, ultrasound over a floor step, optical-flow dropouts, raw IMU before/after take-off, magnetometer, barometer,
drone clock, navdata latency, camera pose, determinism. Scripted inputs in simulation time, no sockets.

Measured navdata dead-reckoning drift (reported vx/vy integrated with the reported yaw, default config, indoor
turbulence, hovering, 20 s): median 0.39 m over seeds 0–9 (0.24–0.66 m); 60 s: 0.45 m (0.06–1.04 m) — "tens of
cm", as the real drone.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from services.link.navdata import ArdroneState, CtrlStateMajor
from services.sim.config import (
    CALM_AIR,
    HOUSE_FRONTAGE_WIND,
    INDOOR_WIND,
    LatencyConfig,
    SensorConfig,
    SimConfig,
    WindConfig,
)
from services.sim.drone import SimDrone
from services.sim.sensors import FloorHeight, FloorTexture

TAKEOFF = 1 << 9
HOVER = (0, 0.0, 0.0, 0.0, 0.0)
COMMAND_PERIOD_STEPS = 6  # 30 ms at the 5 ms physics step
DEAD_RECKONING_MEDIAN_BAND_M = (0.1, 0.7)  # documented band: tens of cm in 20 s
NO_LATENCY = LatencyConfig(command_latency_s=0.0, navdata_latency_s=0.0)


def pilot(ref: int, pcmd: tuple[int, float, float, float, float] = HOVER) -> Callable[[SimDrone], None]:
    count = [0]

    def send(d: SimDrone) -> None:
        if count[0] % COMMAND_PERIOD_STEPS == 0:
            d.on_at_traffic()
            d.on_ref(ref)
            d.on_pcmd(*pcmd)
        count[0] += 1

    return send


def hovering(
    seed: int = 0,
    config: SimConfig | None = None,
    wind: WindConfig = CALM_AIR,
    floor: FloorHeight | None = None,
    floor_texture: FloorTexture | None = None,
) -> SimDrone:
    d = SimDrone(config, wind, seed=seed, floor=floor, floor_texture=floor_texture)
    d.run(9.0, pilot(TAKEOFF))
    assert d.firmware.major == CtrlStateMajor.HOVERING
    return d


@pytest.fixture(scope="module")
def dead_reckoning() -> dict[int, float]:
    return {}


@pytest.mark.parametrize("seed", range(5))
def test_navdata_dead_reckoning_drifts_tens_of_cm_in_20_s(seed: int, dead_reckoning: dict[int, float]) -> None:
    """Integrate the reported body speed with the reported yaw (the link's view) and compare with the truth."""
    d = hovering(seed, wind=INDOOR_WIND)
    h = d.config.physics_dt_s
    nav0 = d.navdata_values()
    # The reported yaw has an arbitrary zero: align it with the world once, at the start (as a user would).
    yaw_offset = d.truth().yaw_rad - (-math.radians(nav0.psi_mdeg / 1000.0))
    p0 = d.truth().position_world[:2].copy()
    est = np.zeros(2)
    send = pilot(TAKEOFF)

    def step(dr: SimDrone) -> None:
        send(dr)
        nav = dr.navdata_values()
        yaw = -math.radians(nav.psi_mdeg / 1000.0) + yaw_offset  # clockwise native → counter-clockwise world
        vx, vy = nav.vx_mm_s / 1000.0, -nav.vy_mm_s / 1000.0  # native y right → project y left
        est[0] += (math.cos(yaw) * vx - math.sin(yaw) * vy) * h
        est[1] += (math.sin(yaw) * vx + math.cos(yaw) * vy) * h

    d.run(20.0, step)
    moved = d.truth().position_world[:2] - p0
    error = float(np.linalg.norm(moved - est))
    dead_reckoning[seed] = error
    assert 0.01 < error < 1.0
    if len(dead_reckoning) == 5:
        median = float(np.median(list(dead_reckoning.values())))
        assert DEAD_RECKONING_MEDIAN_BAND_M[0] <= median <= DEAD_RECKONING_MEDIAN_BAND_M[1], dead_reckoning


def _script(d: SimDrone) -> list[np.ndarray]:
    out = []
    d.run(6.0, pilot(TAKEOFF))
    d.push(0.1, -0.1)
    d.run(2.0, pilot(TAKEOFF, (1, 0.2, -0.1, 0.1, 0.3)))
    out.append(d.truth().T_world_body)
    out.append(np.array([getattr(d.navdata_values(), f) for f in ("theta_mdeg", "psi_mdeg", "vx_mm_s", "vy_mm_s")]))
    return out


def test_determinism_same_seed_bit_identical_different_seed_differs() -> None:
    a = _script(SimDrone(seed=7, wind_config=HOUSE_FRONTAGE_WIND))
    b = _script(SimDrone(seed=7, wind_config=HOUSE_FRONTAGE_WIND))
    c = _script(SimDrone(seed=8, wind_config=HOUSE_FRONTAGE_WIND))
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0]) and not np.array_equal(a[1], c[1])


def test_step_size_does_not_change_the_run() -> None:
    d1, d2 = SimDrone(seed=3), SimDrone(seed=3)
    for d in (d1, d2):
        d.on_at_traffic()
        d.on_ref(TAKEOFF)
    d1.step(3.0)
    for _ in range(300):
        d2.step(0.01)
    assert d1.t == pytest.approx(d2.t) and np.array_equal(d1.truth().T_world_body, d2.truth().T_world_body)


def test_native_frames_and_signs_of_attitude_and_speed() -> None:
    config = SimConfig(sensors=SensorConfig(trim_error_deg=0.0, attitude_bias_deg=0.0))
    d = hovering(config=config)
    d.run(2.0, pilot(TAKEOFF, (1, 0.0, -0.5, 0.0, 0.0)))  # forward, nose down
    nav = d.navdata_values()
    assert nav.theta_mdeg == pytest.approx(-6000.0, abs=300.0)  # native pitch > 0 is nose up
    assert nav.vx_mm_s > 300.0
    assert nav.phys_accs_mg[2] < -900.0  # native z down: about -1 g in flight
    d = hovering(config=config)
    d.run(2.0, pilot(TAKEOFF, (1, 0.5, 0.0, 0.0, 0.0)))  # to the right
    nav = d.navdata_values()
    assert nav.phi_mdeg == pytest.approx(6000.0, abs=300.0)  # right side down
    assert nav.vy_mm_s > 300.0  # native y right
    d = hovering(config=config)
    psi0 = d.navdata_values().psi_mdeg
    d.run(1.0, pilot(TAKEOFF, (1, 0.0, 0.0, 0.0, 0.5)))  # clockwise
    nav = d.navdata_values()
    turned = math.remainder((nav.psi_mdeg - psi0) / 1000.0, 360.0)
    assert 40.0 < turned < 52.0  # native yaw > 0 clockwise
    assert nav.phys_gyros_deg_s[2] > 40.0  # native z down: clockwise is positive


def test_velocity_noise_and_bias_levels() -> None:
    d = hovering(seed=5, wind=INDOOR_WIND, config=SimConfig(latency=NO_LATENCY))
    errors = []
    send = pilot(TAKEOFF)

    def step(dr: SimDrone) -> None:
        send(dr)
        tr, nav = dr.dynamics, dr.navdata_values()
        c, s = math.cos(tr.yaw), math.sin(tr.yaw)
        errors.append(
            (nav.vx_mm_s / 1000.0 - (c * tr.vx + s * tr.vy), -nav.vy_mm_s / 1000.0 - (-s * tr.vx + c * tr.vy))
        )

    d.run(20.0, step)
    e = np.array(errors)
    rms = float(np.sqrt(np.mean(e**2)))
    assert 0.08 < rms < 0.15  # σ 0.1 m/s noise + 0.03 m/s bias
    smoothed = np.array([np.convolve(e[:, k], np.ones(200) / 200, mode="valid") for k in range(2)])
    assert 0.01 < float(np.std(smoothed)) < 0.06  # the 1 s average is the drifting bias (σ ≈ 0.03 m/s)


def test_landed_outputs() -> None:
    d = SimDrone(seed=0)
    d.run(1.0)
    nav = d.navdata_values()
    assert nav.altitude_mm == 0 and nav.altitude_raw_mm == pytest.approx(243, abs=40)  # ultrasound minimum range
    assert abs(nav.vx_mm_s) < 5.0 and abs(nav.vy_mm_s) < 5.0 and nav.vz_mm_s == 0.0
    assert nav.phys_accs_mg == (0.0, 0.0, 0.0)  # no accelerations before take-off
    assert nav.battery_percent == 99 or nav.battery_percent == 100
    assert nav.state & ArdroneState.COM_WATCHDOG  # nobody has talked to it
    assert nav.wind_speed_m_s == 0.0
    d = SimDrone(SimConfig(sensors=SensorConfig(accelerations_before_takeoff=True)), seed=0)
    d.run(1.0)
    acc = d.navdata_values().phys_accs_mg
    assert acc[2] == pytest.approx(-1000.0, abs=150.0) and abs(acc[0]) < 150.0  # at rest, like the real capture
    nav = d.navdata_values()
    theta_a = math.degrees(math.atan2(acc[0], math.hypot(acc[1], acc[2])))
    assert nav.theta_a_mdeg == pytest.approx(theta_a * 1000.0, abs=1.0)


def test_accelerations_reported_after_takeoff() -> None:
    d = SimDrone(seed=0)
    d.run(1.0, pilot(TAKEOFF))
    assert d.navdata_values().phys_accs_mg[2] < -500.0


def test_yaw_zero_is_arbitrary_per_run() -> None:
    psis = {SimDrone(seed=s).navdata_values().psi_mdeg for s in range(4)}
    assert len(psis) == 4 and max(psis) - min(psis) > 10_000.0  # same true yaw (0), different zeros
    assert all(-180_000.0 <= p < 180_000.0 for p in psis)


def test_ultrasound_altitude_steps_over_a_floor_step() -> None:
    def floor(x: float, y: float) -> float:
        return 0.3 if x > 1.0 else 0.0

    d = hovering(config=SimConfig(latency=NO_LATENCY), floor=floor)
    alt_before = d.navdata_values().altitude_mm
    z_before = d.truth().position_world[2]
    alts: list[int] = []
    send = pilot(TAKEOFF, (1, 0.0, -0.6, 0.0, 0.0))

    def step(dr: SimDrone) -> None:
        send(dr)
        alts.append(dr.navdata_values().altitude_mm)

    d.run(3.0, step)
    assert d.truth().position_world[0] > 1.2
    assert min(alts) < alt_before - 200  # the reported altitude drops by ~0.3 m at the step
    d.run(8.0, pilot(TAKEOFF))
    assert d.navdata_values().altitude_mm == pytest.approx(900, abs=80)  # the firmware holds height above floor
    assert d.truth().position_world[2] - z_before == pytest.approx(0.3, abs=0.08)  # so it climbed the step


def test_no_texture_no_optical_flow_the_drag_model_cannot_see_wind() -> None:
    wind = WindConfig(mean_speed_m_s=1.0, turbulence_accel_rms_m_s2=0.0)  # blowing towards +x
    d = hovering(config=SimConfig(latency=NO_LATENCY), wind=wind, floor_texture=lambda x, y: 0.0)
    assert not d.navdata_values().vision_ok
    x0 = d.truth().position_world[0]
    d.run(6.0, pilot(TAKEOFF))
    assert d.truth().position_world[0] - x0 > 3.0
    tr = d.truth()
    assert tr.velocity_world[0] > 0.5  # the onboard hover, blind, is blown away
    assert abs(d.navdata_values().vx_mm_s) < 200.0  # while its speed estimate says it barely moves


def test_magnetometer_and_barometer() -> None:
    d = hovering()
    nav = d.navdata_values()
    assert np.linalg.norm(nav.magneto_rectified_mg) == pytest.approx(math.hypot(200.0, 440.0), rel=0.03)
    assert nav.magneto_calibration_ok == 1
    p_air = nav.pressure_pa
    d.run(5.0, pilot(0))
    assert d.truth().in_contact
    p_ground = d.navdata_values().pressure_pa
    assert p_ground - p_air == pytest.approx(0.9 * 12.0, abs=40.0)  # ~12 Pa per metre near sea level
    assert nav.pressure_temperature_raw == 435


def test_drone_clock_arbitrary_start_advances_with_sim_time() -> None:
    d = SimDrone(seed=0)
    t0 = d.navdata_values().drone_time_s
    assert 20.0 <= t0 <= 1000.0
    assert SimDrone(seed=1).navdata_values().drone_time_s != t0
    d.run(2.0)
    assert d.navdata_values().drone_time_s - t0 == pytest.approx(2.0 - 0.06, abs=1e-9)  # the sample is 60 ms old
    assert d.drone_time_s() - t0 == pytest.approx(2.0, abs=1e-9)


def test_navdata_is_60_ms_old() -> None:
    d = SimDrone(seed=0)
    d.run(1.0)
    assert d.navdata_values().t_sample_s == pytest.approx(d.t - 0.06, abs=1e-9)


def test_camera_pose_mount_and_history() -> None:
    d = hovering()
    d.run(1.0, pilot(TAKEOFF, (1, 0.3, -0.3, 0.0, 0.5)))
    tr = d.truth()
    T = d.camera_pose()
    R_wb = tr.R_world_body
    assert np.allclose(T[:3, 3], tr.position_world + R_wb @ np.array([0.10, 0.0, 0.0]))
    assert np.allclose(T[:3, 2], R_wb[:, 0])  # optical axis (cam z) = body x
    assert np.allclose(T[:3, 0], -R_wb[:, 1])  # cam x right = -body y (left)
    assert np.allclose(T[:3, 1], -R_wb[:, 2])  # cam y down = -body z
    past_truth = tr.T_world_body
    d.run(0.12, pilot(TAKEOFF, (1, 0.3, -0.3, 0.0, 0.5)))
    assert np.allclose(d.body_pose(-0.12), past_truth, atol=1e-9)
    half = d.body_pose(-0.0625)[:3, 3]  # between two recorded steps
    assert np.all(np.isfinite(half))
    with pytest.raises(ValueError):
        d.camera_pose(-5.0)
