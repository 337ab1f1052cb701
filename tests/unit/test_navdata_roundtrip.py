"""Navdata option dataclasses and packet builder (services/link/navdata.py): layouts against the spec, byte-exact
pack/unpack round trips (NaN payloads included), enum names, builder validation."""

from __future__ import annotations

import dataclasses
import math
import struct
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.link.errors import NavdataError
from services.link.navdata import (
    DECODED_OPTIONS,
    NAVDATA_MAGIC,
    SDK201_OPTION_SIZES,
    Altitude,
    ArdroneState,
    Checksum,
    CtrlStateMajor,
    Demo,
    EulerAngles,
    Magneto,
    OptionTag,
    PhysMeasures,
    PressureRaw,
    RawMeasures,
    RawOption,
    Time,
    Wifi,
    WindSpeed,
    build_bootstrap_packet,
    build_packet,
    ctrl_state_names,
    parse_packet,
)

SPEC_STATE_BITS = [
    "FLY", "VIDEO", "VISION", "CONTROL", "ALTITUDE", "USER_FEEDBACK_START", "COMMAND_ACK", "CAMERA", "TRAVELLING",
    "USB", "NAVDATA_DEMO", "NAVDATA_BOOTSTRAP", "MOTORS", "COM_LOST", "SOFTWARE_FAULT", "VBAT_LOW", "USER_EL",
    "TIMER_ELAPSED", "MAGNETO_NEEDS_CALIB", "ANGLES_OUT_OF_RANGE", "WIND", "ULTRASOUND", "CUTOUT", "PIC_VERSION",
    "ATCODEC_THREAD_ON", "NAVDATA_THREAD_ON", "VIDEO_THREAD_ON", "ACQ_THREAD_ON", "CTRL_WATCHDOG", "ADC_WATCHDOG",
    "COM_WATCHDOG", "EMERGENCY",
]  # fmt: skip
SPEC_TAGS = [
    "DEMO", "TIME", "RAW_MEASURES", "PHYS_MEASURES", "GYROS_OFFSETS", "EULER_ANGLES", "REFERENCES", "TRIMS",
    "RC_REFERENCES", "PWM", "ALTITUDE", "VISION_RAW", "VISION_OF", "VISION", "VISION_PERF", "TRACKERS_SEND",
    "VISION_DETECT", "WATCHDOG", "ADC_DATA_FRAME", "VIDEO_STREAM", "GAMES", "PRESSURE_RAW", "MAGNETO",
    "WIND_SPEED", "KALMAN_PRESSURE", "HDVIDEO_STREAM", "WIFI", "ZIMMU_3000",
]  # fmt: skip
DECODED = list(DECODED_OPTIONS.values())


def test_state_bits_named_as_in_the_spec() -> None:
    assert [ArdroneState(1 << bit).name for bit in range(32)] == SPEC_STATE_BITS


def test_option_tags_named_as_in_the_spec() -> None:
    assert [OptionTag(t).name for t in range(28)] == SPEC_TAGS
    assert int(OptionTag.CHECKSUM) == 0xFFFF


def test_sdk_sizes_sum_to_the_full_packet() -> None:
    assert 16 + sum(SDK201_OPTION_SIZES.values()) == 1916
    assert 16 + SDK201_OPTION_SIZES[OptionTag.DEMO] + SDK201_OPTION_SIZES[OptionTag.VISION_DETECT] + 8 == 500


@pytest.mark.parametrize("cls", DECODED, ids=lambda c: c.__name__)
def test_layout_matches_the_sdk_size_and_the_dataclass(cls: type[Any]) -> None:
    assert SDK201_OPTION_SIZES[cls.TAG] == cls.SIZE
    assert [name for name, _ in cls._LAYOUT] == [f.name for f in dataclasses.fields(cls)]


@pytest.mark.parametrize(
    ("cls", "offsets"),
    [
        (Demo, {"ctrl_state": 4, "vbat_flying_percentage": 8, "theta": 12, "phi": 16, "psi": 20, "altitude": 24}),
        (Demo, {"vx": 28, "vy": 32, "vz": 36, "num_frames": 40, "detection_raw": 44}),
        (RawMeasures, {"raw_accs": 4, "raw_gyros": 10, "raw_gyros_110": 16, "vbat_raw": 20, "us_debut_echo": 24}),
        (RawMeasures, {"alt_temp_raw": 46, "gradient": 50}),
        (PhysMeasures, {"accs_temp": 4, "gyro_temp": 8, "phys_accs": 10, "phys_gyros": 22, "alim3v3": 34}),
        (PhysMeasures, {"vref_epson": 38, "vref_idg": 42}),
        (EulerAngles, {"theta_a": 4, "phi_a": 8}),
        (Altitude, {"altitude_vision": 4, "altitude_vz": 8, "altitude_ref": 12, "altitude_raw": 16}),
        (PressureRaw, {"up": 4, "ut": 8, "temperature": 10, "pressure": 14}),
        (Magneto, {"mx": 4, "my": 6, "mz": 8, "magneto_raw": 10, "magneto_rectified": 22, "magneto_offset": 34}),
        (Magneto, {"heading_unwrapped": 46, "heading_gyro_unwrapped": 50, "heading_fusion_unwrapped": 54}),
        (Magneto, {"magneto_calibration_ok": 58, "magneto_state": 59, "magneto_radius": 63, "error_mean": 67}),
        (Magneto, {"error_var": 71}),
        (WindSpeed, {"wind_speed": 4, "wind_angle": 8}),
        (Wifi, {"link_quality": 4}),
        (Time, {"raw": 4}),
        (Checksum, {"value": 4}),
    ],
)
def test_field_offsets_match_the_spec_tables(cls: type[Any], offsets: dict[str, int]) -> None:
    offset = 4
    found = {}
    for name, code in cls._LAYOUT:
        found[name] = offset
        offset += struct.calcsize("<" + code)
    assert {name: found[name] for name in offsets} == offsets


@settings(max_examples=2000, deadline=None)
@given(st.sampled_from(DECODED), st.binary(min_size=144, max_size=144))
def test_pack_of_unpack_is_byte_exact(cls: type[Any], noise: bytes) -> None:
    """Any payload, NaN bit patterns included, re-packs to the same bytes."""
    data = struct.pack("<HH", cls.TAG, cls.SIZE) + noise[: cls.SIZE - 4]
    assert cls.unpack(data).pack() == data
    assert RawOption.unpack(data).pack() == data


@pytest.mark.parametrize("bits", [0x7F800001, 0xFF800001, 0x7FC00000, 0x7FFFFFFF, 0xFFBFFFFF, 0x7F800000, 0x80000000])
def test_float32_special_bit_patterns_survive(bits: int) -> None:
    data = struct.pack("<HHI", OptionTag.EULER_ANGLES, 12, bits) + struct.pack("<f", 1.5)
    angles = EulerAngles.unpack(data)
    assert math.isnan(angles.theta_a) == (bits & 0x7FFFFF != 0 and bits & 0x7F800000 == 0x7F800000)
    assert angles.pack() == data


def test_pack_of_a_python_nan_gives_a_float32_nan() -> None:
    packed = EulerAngles(theta_a=math.nan, phi_a=-math.nan).pack()
    theta_bits, phi_bits = struct.unpack_from("<II", packed, 4)
    for bits in (theta_bits, phi_bits):
        assert bits & 0x7F800000 == 0x7F800000 and bits & 0x7FFFFF
    assert math.isnan(EulerAngles.unpack(packed).theta_a)


_f32 = st.floats(width=32, allow_nan=False)
_u32 = st.integers(min_value=0, max_value=2**32 - 1)
_i32 = st.integers(min_value=-(2**31), max_value=2**31 - 1)


@settings(max_examples=300, deadline=None)
@given(
    st.builds(
        Demo,
        ctrl_state=_u32,
        vbat_flying_percentage=st.integers(min_value=0, max_value=100),
        theta=_f32,
        phi=_f32,
        psi=_f32,
        altitude=_i32,
        vx=_f32,
        vy=_f32,
        vz=_f32,
        num_frames=_u32,
        detection_raw=st.binary(min_size=104, max_size=104),
    )
)
def test_demo_unpack_of_pack_is_identity(demo: Demo) -> None:
    packed = demo.pack()
    assert len(packed) == 148
    assert Demo.unpack(packed) == demo


@settings(max_examples=300, deadline=None)
@given(
    st.builds(
        Magneto,
        mx=st.integers(min_value=-(2**15), max_value=2**15 - 1),
        my=st.integers(min_value=-(2**15), max_value=2**15 - 1),
        mz=st.integers(min_value=-(2**15), max_value=2**15 - 1),
        magneto_raw=st.tuples(_f32, _f32, _f32),
        magneto_rectified=st.tuples(_f32, _f32, _f32),
        magneto_offset=st.tuples(_f32, _f32, _f32),
        heading_unwrapped=_f32,
        heading_gyro_unwrapped=_f32,
        heading_fusion_unwrapped=_f32,
        magneto_calibration_ok=st.integers(min_value=0, max_value=255),
        magneto_state=_u32,
        magneto_radius=_f32,
        error_mean=_f32,
        error_var=_f32,
    )
)
def test_magneto_unpack_of_pack_is_identity(magneto: Magneto) -> None:
    assert Magneto.unpack(magneto.pack()) == magneto


def test_unpack_rejects_wrong_tag_or_size() -> None:
    good = Wifi(link_quality=3).pack()
    with pytest.raises(NavdataError):
        Wifi.unpack(good[:-1])
    with pytest.raises(NavdataError):
        Wifi.unpack(good + b"\x00")
    with pytest.raises(NavdataError):
        Wifi.unpack(struct.pack("<HHI", OptionTag.WATCHDOG, 8, 3))
    with pytest.raises(NavdataError):
        Wifi.unpack(struct.pack("<HHI", OptionTag.WIFI, 9, 3))
    with pytest.raises(NavdataError):
        RawOption.unpack(b"\x01\x00")
    with pytest.raises(NavdataError):
        RawOption.unpack(struct.pack("<HH", 1, 9) + bytes(4))


@pytest.mark.parametrize(
    "option",
    [
        Wifi(link_quality=-1),
        Wifi(link_quality=2**32),
        Time(raw=1.5),  # type: ignore[arg-type]
        EulerAngles(theta_a=1e39, phi_a=0.0),
        EulerAngles(theta_a="x", phi_a=0.0),  # type: ignore[arg-type]
        PhysMeasures(0.0, 0, (0.0, 0.0), (0.0, 0.0, 0.0), 0, 0, 0),  # type: ignore[arg-type]
        WindSpeed(wind_speed=0.0, wind_angle=0.0, rest_raw=b"short"),
        RawOption(tag=1, data=bytes(70_000)),
        RawOption(tag=70_000, data=b""),
    ],
)
def test_pack_rejects_unpackable_values(option: Wifi | Time | EulerAngles | PhysMeasures | RawOption) -> None:
    with pytest.raises(NavdataError):
        option.pack()


def test_time_fields() -> None:
    time = Time.from_parts(seconds=2047, microseconds=999_999)
    assert time.raw == 0xFFFFFFFF - (0x1FFFFF - 999_999)
    assert (time.seconds, time.microseconds) == (2047, 999_999)
    assert time.total_s == pytest.approx(2047.999999)
    for bad in ((2048, 0), (0, 1_000_000), (-1, 0)):
        with pytest.raises(NavdataError):
            Time.from_parts(*bad)


@pytest.mark.parametrize(
    ("word", "names"),
    [
        (0x00020000, ("LANDED", "MINOR_0")),
        (0x00040008, ("HOVERING", "LOST_COM")),
        (0x0004000C, ("HOVERING", "MAGNETO_CALIB")),
        (0x00030006, ("FLYING", "NO_VISION")),
        (0x00030001, ("FLYING", "MINOR_1")),
        (0x00080002, ("TRANS_LANDING", "OPEN_LOOP_FAST")),
        (0x00000000, ("DEFAULT", "MINOR_0")),
        (0x00090000, ("TRANS_LOOPING", "MINOR_0")),
        (0x002A0007, ("MAJOR_42", "MINOR_7")),
    ],
)
def test_ctrl_state_names(word: int, names: tuple[str, str]) -> None:
    assert ctrl_state_names(word) == names


def test_ctrl_state_major_values() -> None:
    assert [m.name for m in CtrlStateMajor] == [
        "DEFAULT", "INIT", "LANDED", "FLYING", "HOVERING", "TEST", "TRANS_TAKEOFF", "TRANS_GOTOFIX",
        "TRANS_LANDING", "TRANS_LOOPING",
    ]  # fmt: skip
    assert list(CtrlStateMajor) == list(range(10))


def test_build_packet_appends_the_checksum() -> None:
    options = [Time(raw=99).pack(), RawOption(0x4242, b"\x07").pack()]
    data = build_packet(0x4F800400, 12, -1, options)
    assert data[:16] == struct.pack("<IIIi", NAVDATA_MAGIC, 0x4F800400, 12, -1)
    assert data[16:-8] == b"".join(options)
    assert struct.unpack("<HHI", data[-8:]) == (0xFFFF, 8, sum(data[:-8]))
    packet = parse_packet(data)
    assert packet.checksum_ok is True
    assert (packet.sequence, packet.vision_defined) == (12, -1)


def test_checksum_wraps_at_32_bits() -> None:
    blob = RawOption(0x4242, b"\xff" * 60_000).pack()
    data = build_packet(0xFFFFFFFF, 2**32 - 1, 0, [blob] * 300)
    assert struct.unpack("<I", data[-4:])[0] == sum(data[:-8]) % 2**32
    assert sum(data[:-8]) > 2**32
    assert parse_packet(data).checksum_ok is True


@pytest.mark.parametrize(
    ("state", "sequence", "vision", "options"),
    [
        (-1, 0, 0, []),
        (2**32, 0, 0, []),
        (0, -1, 0, []),
        (0, 0, 2**31, []),
        (0, 0, 0, [b"\x01\x00"]),
        (0, 0, 0, [struct.pack("<HH", 1, 9) + bytes(4)]),
    ],
)
def test_build_packet_validates(state: int, sequence: int, vision: int, options: list[bytes]) -> None:
    with pytest.raises(NavdataError):
        build_packet(state, sequence, vision, options)


def test_bootstrap_packet_shape() -> None:
    data = build_bootstrap_packet(0x4F800C10, 9)
    assert len(data) == 24
    assert parse_packet(data).sequence == 9


_raw_options = st.lists(st.tuples(st.integers(min_value=0, max_value=0xFFFE), st.binary(max_size=80)), max_size=8)


@settings(max_examples=500, deadline=None)
@given(_raw_options, _u32, _u32, _i32)
def test_build_then_parse_round_trips(options: list[tuple[int, bytes]], state: int, seq: int, vision: int) -> None:
    packed = [RawOption(tag, data).pack() for tag, data in options]
    data = build_packet(state, seq, vision, packed)
    packet = parse_packet(data)
    assert packet.checksum_ok is True
    assert (int(packet.state), packet.sequence, packet.vision_defined) == (state, seq, vision)
    assert [o.pack() for o in packet.ordered_options] == packed
    assert build_packet(state, seq, vision, [o.pack() for o in packet.ordered_options]) == data
    expected_skipped = sum(
        1 for tag, d in options if tag in DECODED_OPTIONS and len(d) + 4 != DECODED_OPTIONS[tag].SIZE
    )
    assert packet.skipped == expected_skipped
