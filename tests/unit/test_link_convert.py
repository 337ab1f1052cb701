"""Drone units and frames → the project's (services/link/convert.py): navdata_to_message, command_to_pcmd; and the
link tunables' validation (services/link/config.py)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import msgspec
import pytest

from schemas.control_command import ControlCommand
from services.link import navdata as nd
from services.link.at import AtEncoder, float_to_int32
from services.link.config import DEFAULT_DEMO_OPTIONS, LinkConfig, LinkConfigError
from services.link.convert import MG_TO_MPS2, command_to_pcmd, native_vec_to_body, navdata_to_message

MDEG = math.pi / 180_000.0
DEG = math.pi / 180.0
T_SAMPLE = 1_700_000_000_000_000_000
S_ = nd.ArdroneState


def demo(**overrides: Any) -> nd.Demo:
    values: dict[str, Any] = dict(
        ctrl_state=(nd.CtrlStateMajor.HOVERING << 16) | 0,
        vbat_flying_percentage=50,
        theta=2974.0,
        phi=550.0,
        psi=1933.0,
        altitude=1234,
        vx=100.0,
        vy=200.0,
        vz=-300.0,
        num_frames=0,
        detection_raw=bytes(104),
    )
    values.update(overrides)
    return nd.Demo(**values)


def parsed(state: int, *options: bytes) -> nd.NavdataPacket:
    return nd.parse_packet(nd.build_packet(state, 42, 0, list(options)))


# --- navdata ----------------------------------------------------------------------------------------------------


def test_demo_values_to_si_in_the_project_frame() -> None:
    state = S_.FLY | S_.NAVDATA_DEMO | S_.VBAT_LOW | S_.COM_WATCHDOG
    packet = parsed(state, demo().pack(), nd.Time.from_parts(1500, 250_000).pack())
    msg = navdata_to_message(packet, T_SAMPLE)
    assert msg is not None
    assert msg.t_sample_ns == T_SAMPLE
    assert msg.sequence == 42
    assert msg.drone_time_s == pytest.approx(1500.25)
    # Angles: roll kept (right side down in both), pitch and yaw negated (nose up / clockwise natively).
    assert msg.roll == pytest.approx(550.0 * MDEG)
    assert msg.pitch == pytest.approx(-0.05190, abs=1e-4)
    assert msg.pitch == pytest.approx(-2974.0 * MDEG)
    assert msg.yaw == pytest.approx(-1933.0 * MDEG)
    # mm -> m; body velocity x fwd kept, y right -> y left, z down -> z up.
    assert msg.altitude == pytest.approx(1.234)
    assert (msg.v_body.x, msg.v_body.y, msg.v_body.z) == pytest.approx((0.1, -0.2, 0.3))
    assert msg.battery_pct == 50.0
    assert msg.ctrl_state == 4 << 16 and msg.ctrl_state_name == "HOVERING"
    assert msg.state_flags == int(state)
    assert (msg.flying, msg.emergency, msg.low_battery, msg.com_watchdog) == (True, False, True, True)
    # Demo mode carries no raw sensors.
    assert msg.acc_body is None and msg.gyro_body is None and msg.magneto_body is None
    assert msg.pressure_pa is None and msg.wind_speed is None and msg.wifi_link_quality is None


def test_emergency_flag_and_no_time_option() -> None:
    msg = navdata_to_message(parsed(S_.EMERGENCY, demo(ctrl_state=0).pack()), T_SAMPLE)
    assert msg is not None
    assert msg.emergency and not msg.flying
    assert msg.drone_time_s is None
    assert msg.ctrl_state_name == "DEFAULT"


def test_bootstrap_packet_gives_no_message() -> None:
    packet = nd.parse_packet(nd.build_bootstrap_packet(0x4F800C10, 1))
    assert navdata_to_message(packet, T_SAMPLE) is None


def test_out_of_range_and_non_finite_native_values_are_made_safe() -> None:
    bad = demo(theta=math.nan, phi=math.inf, psi=-math.inf, vx=math.nan, altitude=-50, vbat_flying_percentage=250)
    msg = navdata_to_message(parsed(0, bad.pack()), T_SAMPLE)
    assert msg is not None
    assert (msg.roll, msg.pitch, msg.yaw) == (0.0, 0.0, 0.0)
    assert msg.v_body.x == 0.0 and msg.v_body.y == pytest.approx(-0.2)
    assert msg.altitude == 0.0
    assert msg.battery_pct == 100.0


def full_mode_options(accs: tuple[float, float, float], gyros: tuple[float, float, float]) -> list[bytes]:
    phys = nd.PhysMeasures(
        accs_temp=45.3, gyro_temp=55738, phys_accs=accs, phys_gyros=gyros, alim3v3=0, vref_epson=0, vref_idg=0
    )
    magneto = nd.Magneto(
        mx=100,
        my=-50,
        mz=25,
        magneto_raw=(0.0, 0.0, 0.0),
        magneto_rectified=(0.0, 0.0, 0.0),
        magneto_offset=(0.0, 0.0, 0.0),
        heading_unwrapped=0.0,
        heading_gyro_unwrapped=0.0,
        heading_fusion_unwrapped=0.0,
        magneto_calibration_ok=1,
        magneto_state=0,
        magneto_radius=0.0,
        error_mean=0.0,
        error_var=0.0,
    )
    pressure = nd.PressureRaw(up=0, ut=0, temperature=215, pressure=101325)
    wind = nd.WindSpeed(wind_speed=1.5, wind_angle=0.25, rest_raw=bytes(44))
    wifi = nd.Wifi(link_quality=7)
    return [demo().pack(), phys.pack(), magneto.pack(), pressure.pack(), wind.pack(), wifi.pack()]


def test_full_mode_phys_measures_to_si() -> None:
    accs = (80.25, -33.5, -942.5)  # [mg] landed, ~3 deg nose up (real capture values, float32-exact)
    gyros = (10.0, -20.0, 30.0)  # [deg/s]
    msg = navdata_to_message(parsed(0, *full_mode_options(accs, gyros)), T_SAMPLE)
    assert msg is not None
    assert msg.acc_body is not None and msg.gyro_body is not None and msg.magneto_body is not None
    g = 9.80665e-3
    assert (msg.acc_body.x, msg.acc_body.y, msg.acc_body.z) == pytest.approx((80.25 * g, 33.5 * g, 942.5 * g))
    assert msg.acc_body.z == pytest.approx(9.2428, abs=1e-3)  # at rest the specific force points up (+z)
    assert (msg.gyro_body.x, msg.gyro_body.y, msg.gyro_body.z) == pytest.approx((10 * DEG, 20 * DEG, -30 * DEG))
    assert (msg.magneto_body.x, msg.magneto_body.y, msg.magneto_body.z) == (100.0, 50.0, -25.0)
    assert msg.pressure_pa == 101325.0
    assert msg.wind_speed == 1.5 and msg.wind_angle == 0.25
    assert msg.wifi_link_quality == 7
    assert pytest.approx(g) == MG_TO_MPS2


def test_non_finite_imu_values_drop_the_imu_fields() -> None:
    msg = navdata_to_message(parsed(0, *full_mode_options((0.0, math.nan, 0.0), (0.0, 0.0, 0.0))), T_SAMPLE)
    assert msg is not None
    assert msg.acc_body is None and msg.gyro_body is None
    assert msg.magneto_body is not None


def test_native_vec_to_body() -> None:
    v = native_vec_to_body(1.0, 2.0, 3.0, 0.5)
    assert (v.x, v.y, v.z) == (0.5, -1.0, -1.5)


def test_real_full_mode_capture(fixtures_dir: Path) -> None:
    packet = nd.parse_packet((fixtures_dir / "navdata_full_landed.bin").read_bytes())
    msg = navdata_to_message(packet, T_SAMPLE)
    assert msg is not None
    assert msg.pitch == pytest.approx(-0.05190, abs=1e-4)  # theta 2974 mdeg, nose up
    assert msg.ctrl_state_name == "LANDED" and msg.altitude == 0.0
    assert msg.acc_body is not None
    assert 9.0 < msg.acc_body.z < 10.0  # landed: the accelerometer reads +g upward
    # Nose up 3 deg: the upward specific force has a forward component (+x), consistent with pitch < 0.
    assert msg.acc_body.x > 0 and msg.acc_body.x == pytest.approx(-math.sin(msg.pitch) * 9.81, abs=0.4)


# --- commands ---------------------------------------------------------------------------------------------------


def test_hover_command_is_none() -> None:
    assert command_to_pcmd(ControlCommand(hover=True, roll=0.5, pitch=0.5)) is None
    assert command_to_pcmd(ControlCommand()) is None  # hover is the default


def test_command_signs() -> None:
    cmd = ControlCommand(hover=False, roll=0.25, pitch=0.5, yaw_rate=-0.75, vz=0.125)
    assert command_to_pcmd(cmd) == (1, 0.25, -0.5, 0.125, 0.75)


def test_zero_is_never_negative_zero() -> None:
    flag, *values = command_to_pcmd(ControlCommand(hover=False)) or (None,)
    assert flag == 1
    assert [float_to_int32(v) for v in values] == [0, 0, 0, 0]
    assert all(math.copysign(1.0, v) == 1.0 for v in values)


def forced(**values: float) -> ControlCommand:
    """A command holding values the schema would reject (as a buggy or hostile producer could)."""
    cmd = ControlCommand(hover=False)
    for name, value in values.items():
        msgspec.structs.force_setattr(cmd, name, value)
    return cmd


def test_command_values_are_clamped_and_non_finite_zeroed() -> None:
    out = command_to_pcmd(forced(roll=3.0, pitch=-7.0, yaw_rate=1.5, vz=-2.0))
    assert out == (1, 1.0, 1.0, -1.0, -1.0)
    out = command_to_pcmd(forced(roll=math.nan, pitch=math.inf, yaw_rate=-math.inf, vz=0.5))
    assert out == (1, 0.0, 0.0, 0.5, 0.0)
    # Whatever comes out is encodable by the strict encoder.
    assert out is not None
    AtEncoder().pcmd(*out)


# --- LinkConfig -------------------------------------------------------------------------------------------------


def test_defaults_are_valid() -> None:
    cfg = LinkConfig()
    assert cfg.drone_address == "192.168.1.1" and not cfg.is_loopback
    assert cfg.navdata_options == DEFAULT_DEMO_OPTIONS
    assert DEFAULT_DEMO_OPTIONS & (1 << nd.OptionTag.TIME)  # every demo packet carries the drone clock
    assert LinkConfig(drone_address="127.0.0.2").is_loopback


def test_drone_config_default_is_not_shared() -> None:
    a, b = LinkConfig(), LinkConfig()
    assert a.drone_config == b.drone_config and a.drone_config is not b.drone_config


@pytest.mark.parametrize(
    ("key", "value", "unit"),
    [
        ("send_rate_hz", 5, "Hz"),
        ("send_rate_hz", 101.0, "Hz"),
        ("send_rate_hz", math.nan, "Hz"),
        ("command_timeout_ms", 10, "ms"),
        ("command_timeout_ms", 1001, "ms"),
        ("navdata_retrigger_s", 0.05, "s"),
        ("config_ack_timeout_s", 11, "s"),
        ("video_reconnect_s", 0.0, "s"),
        ("status_period_s", math.inf, "s"),
        ("navdata_min_latency_ms", -1, "ms"),
        ("video_capture_latency_ms", 501, "ms"),
        ("clock_window_s", 0.5, "s"),
        ("takeoff_timeout_s", 61, "s"),
        ("land_timeout_s", 0, "s"),
        ("emergency_ticks", 0, "ticks"),
        ("takeoff_min_battery_pct", 101, "%"),
        ("stale_sequence_window", 0, "packets"),
        ("navdata_port", 0, ""),
        ("at_port", 65536, ""),
        ("video_port", -1, ""),
        ("navdata_options", -1, ""),
        ("navdata_options", 1 << 32, ""),
        ("send_rate_hz", "30", "Hz"),
    ],
)
def test_out_of_range_values_are_rejected_naming_key_and_unit(key: str, value: Any, unit: str) -> None:
    with pytest.raises(LinkConfigError) as info:
        LinkConfig(**{key: value})
    text = str(info.value)
    assert f"link.{key}" in text
    assert unit in text


@pytest.mark.parametrize(("key", "value"), [("navdata_port", True), ("at_port", 5556.0), ("emergency_ticks", 2.5)])
def test_integer_tunables_reject_bools_and_floats(key: str, value: Any) -> None:
    with pytest.raises(LinkConfigError, match=rf"link\.{key}"):
        LinkConfig(**{key: value})


@pytest.mark.parametrize(
    ("key", "value"),
    [("send_rate_hz", 10), ("send_rate_hz", 100.0), ("command_timeout_ms", 20), ("navdata_min_latency_ms", 0)],
)
def test_range_bounds_are_inclusive(key: str, value: Any) -> None:
    kwargs: dict[str, Any] = {key: value}
    assert getattr(LinkConfig(**kwargs), key) == value


def test_range_message_names_the_range() -> None:
    with pytest.raises(LinkConfigError, match=r"link\.send_rate_hz = 5 Hz is outside \[10, 100\] Hz"):
        LinkConfig(send_rate_hz=5)


@pytest.mark.parametrize("address", ["not-an-ip", "192.168.1", "256.1.1.1", "::1", ""])
def test_bad_drone_address(address: str) -> None:
    with pytest.raises(LinkConfigError, match=r"link\.drone_address"):
        LinkConfig(drone_address=address)


def test_bad_navdata_mode() -> None:
    with pytest.raises(LinkConfigError, match=r"link\.navdata_mode"):
        LinkConfig(navdata_mode="raw")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "entry",
    [
        {"control:altitude_max": '3000"'},  # a quote would break the AT string
        {'control:alt"itude': "1"},
        {"control:altitude_max": "3000\r"},
        {"control:altitude_max": "30\x0000"},
        {"nocolon": "1"},
        {":altitude_max": "1"},
        {"control:": "1"},
        {"control:altitude_max": "3000\t"},  # not printable ASCII: the encoder would refuse it at every tick
        {"control:altitude_max": "3000é"},
        {"control:altitude_max": 3000},  # not a string (e.g. from a TOML file)
        {"control:altitude_max": "9" * 1100},  # longer than one datagram
    ],
)
def test_bad_drone_config_entries(entry: dict[str, Any]) -> None:
    with pytest.raises(LinkConfigError, match=r"link\.drone_config"):
        LinkConfig(drone_config=entry)


def test_every_accepted_drone_config_entry_is_encodable() -> None:
    cfg = LinkConfig(drone_config={"video:video_channel": "1", "general:ardrone_name": "my drone 2!"})
    enc = AtEncoder()
    for key, value in cfg.drone_config.items():
        assert enc.config(key, value).startswith("AT*CONFIG=")


def test_config_error_is_a_value_error() -> None:
    assert issubclass(LinkConfigError, ValueError)
