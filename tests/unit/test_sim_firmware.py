"""Simulated AR.Drone 2 firmware: take-off / hover / land state machine, emergency, watchdog, onboard hover drift,
battery, FTRIM, CALIB and AT*CONFIG. Scripted inputs in simulation time, no sockets (services/sim/firmware.py via
SimDrone, with the default 60 ms command / navdata latency unless stated).

Measured onboard-hover drift (default config, indoor turbulence, 20 s after take-off): median 0.40 m, range
0.22–0.74 m over seeds 0–9 (house frontage: 0.41 m, 0.16–0.75 m) — the band asserted below is 0.1–0.6 m for the
median of seeds 0–4 and < 1 m for each.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from services.link.at import REF_BASE
from services.link.navdata import ArdroneState, CtrlStateMajor
from services.sim.config import (
    CALM_AIR,
    INDOOR_WIND,
    FirmwareConfig,
    SensorConfig,
    SimConfig,
    WindConfig,
)
from services.sim.drone import SimDrone
from services.sim.firmware import (
    FLYING_MINOR_NO_VISION,
    HOVERING_MINOR_LOST_COM,
    HOVERING_MINOR_MAGNETO_CALIB,
)

TAKEOFF = 1 << 9
LAND = 0
EMERGENCY = 1 << 8
HOVER = (0, 0.0, 0.0, 0.0, 0.0)
COMMAND_PERIOD_STEPS = 6  # 30 ms at the 5 ms physics step

HOVER_DRIFT_MEDIAN_BAND_M = (0.1, 0.6)  # documented band of the onboard hover's 20 s drift (median over seeds)
HOVER_DRIFT_MAX_M = 1.0


def pilot(ref: int, pcmd: tuple[int, float, float, float, float] = HOVER) -> Callable[[SimDrone], None]:
    """A client sending REF + PCMD every 30 ms."""
    count = [0]

    def send(d: SimDrone) -> None:
        if count[0] % COMMAND_PERIOD_STEPS == 0:
            d.on_at_traffic()
            d.on_ref(ref)
            d.on_pcmd(*pcmd)
        count[0] += 1

    return send


def record_states(d: SimDrone, duration_s: float, send: Callable[[SimDrone], None] | None) -> list[int]:
    """Fly for `duration_s`; the distinct successive navdata ctrl_state majors seen."""
    seen: list[int] = []

    def step(dr: SimDrone) -> None:
        if send is not None:
            send(dr)
        major = dr.navdata_values().ctrl_state_major
        if not seen or seen[-1] != major:
            seen.append(major)

    d.run(duration_s, step)
    return seen


def hovering(seed: int = 0, config: SimConfig | None = None, wind: WindConfig = CALM_AIR) -> SimDrone:
    d = SimDrone(config, wind, seed=seed)
    d.run(9.0, pilot(TAKEOFF))
    assert d.firmware.major == CtrlStateMajor.HOVERING
    return d


def test_takeoff_climbs_to_hover_height_and_hovers() -> None:
    d = SimDrone(seed=1)
    nav = d.navdata_values()
    assert nav.ctrl_state_major == CtrlStateMajor.LANDED and nav.altitude_mm == 0
    assert not nav.state & ArdroneState.FLY
    states = record_states(d, 9.0, pilot(TAKEOFF))
    assert states == [CtrlStateMajor.LANDED, CtrlStateMajor.TRANS_TAKEOFF, CtrlStateMajor.HOVERING]
    heights: list[float] = []
    send = pilot(TAKEOFF)

    def step(dr: SimDrone) -> None:
        send(dr)
        heights.append(dr.truth().height_above_floor_m)

    d.run(5.0, step)
    assert min(heights) >= 0.8 and max(heights) <= 1.0
    nav = d.navdata_values()
    assert nav.state & ArdroneState.FLY
    assert 800 <= nav.altitude_mm <= 1000
    assert nav.ctrl_state == CtrlStateMajor.HOVERING << 16


def test_progressive_flag_flies_flag_zero_hovers() -> None:
    d = hovering()
    states = record_states(d, 1.0, pilot(TAKEOFF, (1, 0.0, -0.2, 0.0, 0.0)))
    assert states[-1] == CtrlStateMajor.FLYING
    states = record_states(d, 1.0, pilot(TAKEOFF, (0, 0.5, -0.5, 0.5, 0.5)))  # flag 0: arguments ignored
    assert states[-1] == CtrlStateMajor.HOVERING
    d.run(3.0, pilot(TAKEOFF, (0, 0.5, -0.5, 0.5, 0.5)))
    assert np.linalg.norm(d.truth().velocity_world) < 0.15  # braked and holding


def test_land_descends_and_stops_the_motors() -> None:
    d = hovering()
    states = record_states(d, 5.0, pilot(LAND))
    assert states == [CtrlStateMajor.HOVERING, CtrlStateMajor.TRANS_LANDING, CtrlStateMajor.LANDED]
    tr = d.truth()
    assert tr.in_contact and not tr.motors_on and tr.height_above_floor_m == pytest.approx(0.0, abs=1e-9)
    nav = d.navdata_values()
    assert nav.altitude_mm == 0 and not nav.state & ArdroneState.FLY


def test_ref_acts_on_bits_8_and_9_only() -> None:
    d = SimDrone(seed=2)
    d.run(1.0, pilot(REF_BASE | TAKEOFF))  # the SDK's take-off word 290718208
    assert d.firmware.major == CtrlStateMajor.TRANS_TAKEOFF
    d2 = SimDrone(seed=2)
    d2.run(1.0, pilot(REF_BASE))  # the SDK's land word: stays landed
    assert d2.firmware.major == CtrlStateMajor.LANDED
    d3 = SimDrone(seed=2)
    d3.run(1.0, pilot(0x7FFFFCFF))  # every other bit set: nothing happens
    assert d3.firmware.major == CtrlStateMajor.LANDED and not d3.firmware.emergency


@pytest.mark.parametrize("seed", range(5))
def test_onboard_hover_drift_over_20_s_is_within_its_band(seed: int, drift_results: dict[int, float]) -> None:
    d = hovering(seed, wind=INDOOR_WIND)
    p0 = d.truth().position_world[:2].copy()
    d.run(20.0, pilot(TAKEOFF))
    drift = float(np.linalg.norm(d.truth().position_world[:2] - p0))
    drift_results[seed] = drift
    assert 0.01 < drift < HOVER_DRIFT_MAX_M  # it does drift (the baseline to beat), but slowly
    assert abs(d.truth().height_above_floor_m - 0.9) < 0.1
    if len(drift_results) == 5:
        median = float(np.median(list(drift_results.values())))
        assert HOVER_DRIFT_MEDIAN_BAND_M[0] <= median <= HOVER_DRIFT_MEDIAN_BAND_M[1], drift_results


@pytest.fixture(scope="module")
def drift_results() -> dict[int, float]:
    return {}


def test_com_watchdog_bit_after_50_ms_without_traffic() -> None:
    d = hovering()  # the client sent its last datagram 0–25 ms ago
    assert not d.navdata_values().state & ArdroneState.COM_WATCHDOG
    # Silence: the firmware sees the last datagram 60 ms late and navdata shows its state 60 ms late, so the bit
    # appears 0.06 + 0.05 + 0.06 = 0.17 s after the last datagram.
    d.run(0.1)
    assert not d.navdata_values().state & ArdroneState.COM_WATCHDOG
    d.run(0.1)
    assert d.navdata_values().state & ArdroneState.COM_WATCHDOG


def test_lost_communication_hovers_then_lands() -> None:
    d = hovering()
    d.run(2.0, pilot(TAKEOFF, (1, 0.0, -0.3, 0.0, 0.0)))  # flying forward when the link dies
    assert d.firmware.major == CtrlStateMajor.FLYING
    d.run(1.9)
    assert d.firmware.major == CtrlStateMajor.FLYING  # < 2 s: the last PCMD is still in force
    d.run(0.3)
    assert (d.firmware.major, d.firmware.minor) == (CtrlStateMajor.HOVERING, HOVERING_MINOR_LOST_COM)
    assert d.firmware.state_bits(d.t) & ArdroneState.COM_LOST
    d.run(2.5)
    assert np.linalg.norm(d.truth().velocity_world[:2]) < 0.2  # braked, holding
    states = record_states(d, 4.0, None)
    assert CtrlStateMajor.TRANS_LANDING in states and states[-1] == CtrlStateMajor.LANDED
    assert d.truth().in_contact and not d.truth().motors_on


def test_traffic_coming_back_ends_lost_com() -> None:
    d = hovering()
    d.run(2.5)
    assert d.firmware.minor == HOVERING_MINOR_LOST_COM
    d.run(0.5, pilot(TAKEOFF))
    assert (d.firmware.major, d.firmware.minor) == (CtrlStateMajor.HOVERING, 0)
    assert not d.firmware.state_bits(d.t) & ArdroneState.COM_LOST


def test_emergency_cuts_the_motors_and_resets_on_the_ground() -> None:
    d = hovering()
    d.run(0.1, pilot(TAKEOFF | EMERGENCY))  # 0→1 edge of bit 8
    assert d.firmware.emergency
    tr = d.truth()
    assert not tr.motors_on and tr.thrust_n == 0.0
    d.run(0.6, pilot(TAKEOFF | EMERGENCY))  # bit held: no further edge; falls ~0.9 m in ~0.45 s
    tr = d.truth()
    assert tr.in_contact and tr.height_above_floor_m == pytest.approx(0.0, abs=1e-9)
    assert d.dynamics.last_impact_speed_m_s > 3.0
    nav = d.navdata_values()
    assert nav.ctrl_state_major == CtrlStateMajor.DEFAULT
    assert nav.state & ArdroneState.EMERGENCY and not nav.state & ArdroneState.FLY
    d.run(0.2, pilot(TAKEOFF))  # bit 8 back to 0; take-off refused in emergency
    assert d.firmware.emergency
    d.run(0.2, pilot(EMERGENCY))  # new edge, on the ground: reset
    assert not d.firmware.emergency and d.firmware.major == CtrlStateMajor.LANDED
    d.run(0.2)
    assert not d.navdata_values().state & ArdroneState.EMERGENCY


def test_emergency_edge_while_falling_does_not_reset() -> None:
    d = hovering()
    d.run(0.08, pilot(EMERGENCY))
    assert d.firmware.emergency and not d.truth().in_contact
    d.run(0.05, pilot(0))
    d.run(0.05, pilot(EMERGENCY))  # second edge in the air: ignored
    assert d.firmware.emergency


def test_low_battery_bit_and_takeoff_refused() -> None:
    config = SimConfig(firmware=FirmwareConfig(initial_battery_percent=19.0))
    d = SimDrone(config, seed=0)
    d.run(2.0, pilot(TAKEOFF))
    nav = d.navdata_values()
    assert nav.state & ArdroneState.VBAT_LOW
    assert nav.battery_percent == 18 or nav.battery_percent == 19
    assert nav.ctrl_state_major == CtrlStateMajor.LANDED and not d.truth().motors_on


def test_battery_drains_in_flight_at_about_12_min_per_charge() -> None:
    d = hovering(config=SimConfig(firmware=FirmwareConfig(initial_battery_percent=22.0)))
    b0 = d.firmware.battery_percent
    assert not d.navdata_values().state & ArdroneState.VBAT_LOW
    d.run(20.0, pilot(TAKEOFF))
    drained = b0 - d.firmware.battery_percent
    assert drained == pytest.approx(100.0 * 20.0 / 720.0, rel=0.1)  # hover thrust ≈ weight
    assert d.navdata_values().state & ArdroneState.VBAT_LOW  # crossed 20 %
    assert d.navdata_values().vbat_mv < 11686  # below the capture's 50 % voltage


def test_ftrim_levels_on_the_ground_only() -> None:
    config = SimConfig(sensors=SensorConfig(trim_error_deg=3.0))
    d = SimDrone(config, seed=4)
    d.run(0.2)
    before = abs(d.navdata_values().theta_mdeg) + abs(d.navdata_values().phi_mdeg)
    assert before > 1000.0  # ~3° of trim error per axis
    d.on_ftrim()
    d.run(0.2)
    after = abs(d.navdata_values().theta_mdeg) + abs(d.navdata_values().phi_mdeg)
    assert after < 500.0
    d2 = hovering(seed=4, config=config)
    trim = (d2.sensors.trim_roll, d2.sensors.trim_pitch)
    d2.on_ftrim()
    d2.run(0.2, pilot(TAKEOFF))
    assert (d2.sensors.trim_roll, d2.sensors.trim_pitch) == trim  # ignored in flight


def test_calib_turns_once_while_hovering() -> None:
    d = hovering()
    d.on_calib(0)
    d.run(0.5, pilot(TAKEOFF))
    assert (d.firmware.major, d.firmware.minor) == (CtrlStateMajor.HOVERING, HOVERING_MINOR_MAGNETO_CALIB)
    assert d.firmware.state_bits(d.t) & ArdroneState.MAGNETO_NEEDS_CALIB
    turned = 0.0
    prev = d.truth().yaw_rad

    def track(dr: SimDrone) -> None:
        nonlocal turned, prev
        pilot(TAKEOFF)(dr)
        y = dr.dynamics.yaw
        turned += math.remainder(y - prev, 2 * math.pi)
        prev = y

    d.run(FirmwareConfig().calib_duration_s, track)
    assert (d.firmware.major, d.firmware.minor) == (CtrlStateMajor.HOVERING, 0)
    assert not d.firmware.state_bits(d.t) & ArdroneState.MAGNETO_NEEDS_CALIB
    # One clockwise turn in 6 s, of which the first 0.5 s (30°) happened before tracking started.
    assert -2 * math.pi * 0.95 < turned < -2 * math.pi * 0.88


def test_calib_on_the_ground_is_ignored() -> None:
    d = SimDrone(seed=0)
    d.on_calib(0)
    d.run(0.5)
    assert d.firmware.major == CtrlStateMajor.LANDED


def test_config_applies_known_keys_clamps_and_records_others() -> None:
    d = SimDrone(seed=0)
    d.on_config("control:euler_angle_max", "0.9")  # beyond the documented 0.52 rad
    d.on_config("control:control_vz_max", "1000")
    d.on_config("control:altitude_max", "abc")  # unparsable: ignored
    d.on_config("general:navdata_demo", "FALSE")
    d.on_config("video:video_channel", "1")
    d.run(0.1)
    fw = d.firmware
    assert fw.euler_angle_max_rad == 0.52
    assert fw.control_vz_max_m_s == 1.0
    assert fw.altitude_max_m == 3.0
    values = d.config_values()
    assert values["general:navdata_demo"] == "FALSE" and values["video:video_channel"] == "1"
    assert float(values["control:euler_angle_max"]) == 0.52
    assert values["control:altitude_max"] == "3000"


def test_commands_take_effect_after_the_command_latency() -> None:
    d = hovering()
    fw = d.firmware
    d.on_pcmd(1, 0.0, -0.5, 0.0, 0.0)
    d.run(0.055)
    assert not fw.pcmd.progressive
    d.run(0.01)
    assert fw.pcmd.progressive


def test_flying_over_an_untextured_floor_reports_no_vision() -> None:
    d = SimDrone(seed=0, floor_texture=lambda x, y: 0.0 if x > 0.5 else 1.0)
    d.run(9.0, pilot(TAKEOFF))
    d.run(2.5, pilot(TAKEOFF, (1, 0.0, -0.3, 0.0, 0.0)))
    assert d.truth().position_world[0] > 0.6
    nav = d.navdata_values()
    assert (nav.ctrl_state_major, nav.ctrl_state_minor) == (CtrlStateMajor.FLYING, FLYING_MINOR_NO_VISION)
    assert not nav.vision_ok
