"""The real AR.Drone 2.0 capture (../shared/fixtures/navdata_full_landed.bin) through services/link/navdata.py:
every value the fixture README states, byte-exact re-packing, capture-file reading, the spec's bootstrap bytes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from services.link.navdata import (
    NAVDATA_MAGIC,
    SDK201_OPTION_SIZES,
    Altitude,
    ArdroneState,
    Checksum,
    CtrlStateMajor,
    Demo,
    Magneto,
    OptionTag,
    PressureRaw,
    RawMeasures,
    RawOption,
    Time,
    build_bootstrap_packet,
    build_packet,
    describe,
    parse_packet,
    parse_packet_prefix,
)

# Option sizes in the capture, tag 0..27 in order, from the spec's SDK 2.0.1 list (independent of the module).
SPEC_SIZES = [148, 8, 52, 46, 16, 12, 88, 16, 24, 76, 56, 16, 44, 92, 108, 364, 328, 8, 40, 65, 12, 18, 75]
SPEC_SIZES += [56, 72, 32, 8, 12]
SPEC_BOOTSTRAP = bytes.fromhex("88776655 100c804f 01000000 00000000 ffff0800 a6020000")


@pytest.fixture(scope="module")
def capture(fixtures_dir: Path) -> bytes:
    return (fixtures_dir / "navdata_full_landed.bin").read_bytes()


def test_header_and_checksum(capture: bytes) -> None:
    assert len(capture) == 1916 == 16 + sum(SPEC_SIZES) + 8
    packet = parse_packet(capture)
    assert int.from_bytes(capture[:4], "little") == NAVDATA_MAGIC
    assert packet.state == 0x4F8000D0
    assert packet.state == (
        ArdroneState.ALTITUDE
        | ArdroneState.COMMAND_ACK
        | ArdroneState.CAMERA
        | ArdroneState.PIC_VERSION
        | ArdroneState.ATCODEC_THREAD_ON
        | ArdroneState.NAVDATA_THREAD_ON
        | ArdroneState.VIDEO_THREAD_ON
        | ArdroneState.ACQ_THREAD_ON
        | ArdroneState.COM_WATCHDOG
    )
    assert packet.checksum_ok is True
    assert packet.size == len(capture)
    assert packet.skipped == 0
    assert packet.unknown == ()
    checksum = packet.options[OptionTag.CHECKSUM]
    assert isinstance(checksum, Checksum)
    assert checksum.value == sum(capture[:-8])


def test_all_28_options_present_in_order(capture: bytes) -> None:
    packet = parse_packet(capture)
    assert list(packet.options) == [*range(28), 0xFFFF]
    assert [o.tag if isinstance(o, RawOption) else o.TAG for o in packet.ordered_options] == list(range(28))
    sizes = [o.size if isinstance(o, RawOption) else o.SIZE for o in packet.ordered_options]
    assert sizes == SPEC_SIZES == [SDK201_OPTION_SIZES[t] for t in range(28)]
    assert SDK201_OPTION_SIZES[27] == 12


def test_demo_values(capture: bytes) -> None:
    demo = parse_packet(capture).demo
    assert demo is not None
    assert demo.ctrl_state == 0x00020000
    assert demo.ctrl_state_major == CtrlStateMajor.LANDED
    assert demo.ctrl_state_minor == 0
    assert demo.vbat_flying_percentage == 50
    assert demo.theta == pytest.approx(2974, abs=1e-3)
    assert demo.phi == pytest.approx(550, abs=1e-3)
    assert demo.psi == pytest.approx(1933, abs=1e-3)
    assert demo.altitude == 0
    assert demo.vx == pytest.approx(0.0585, abs=1e-4)
    assert demo.vy == pytest.approx(-0.8818, abs=1e-4)
    assert demo.vz == pytest.approx(0.0, abs=1e-6)
    assert len(demo.detection_raw) == 104


def test_time_option(capture: bytes) -> None:
    time = parse_packet(capture).option(Time)
    assert time is not None
    assert (time.seconds, time.microseconds) == (362, 979125)
    assert time.total_s == pytest.approx(362.979125, abs=1e-9)
    assert Time.from_parts(362, 979125) == time


def test_other_decoded_options_look_physical(capture: bytes) -> None:
    packet = parse_packet(capture)
    raw = packet.option(RawMeasures)
    assert raw is not None and raw.vbat_raw == 11686  # [mV] a 3S pack at 50 %
    assert raw.alt_temp_raw == 243  # [mm] ultrasound raw, the drone sits on its hull
    altitude = packet.option(Altitude)
    assert altitude is not None and altitude.altitude_vision == 243
    pressure = packet.option(PressureRaw)
    assert pressure is not None and 90_000 < pressure.pressure < 110_000  # [Pa]
    magneto = packet.option(Magneto)
    assert magneto is not None and magneto.magneto_calibration_ok == 1
    # The fused heading [deg] is the demo psi [milli-degrees].
    demo = packet.demo
    assert demo is not None
    assert magneto.heading_fusion_unwrapped == pytest.approx(demo.psi / 1000, abs=1e-3)


def test_describe_si_values(capture: bytes) -> None:
    info = describe(parse_packet(capture))
    json.dumps(info, allow_nan=False)
    assert info["state"] == "0x4F8000D0"
    assert info["state_flags"] == [
        "ALTITUDE",
        "COMMAND_ACK",
        "CAMERA",
        "PIC_VERSION",
        "ATCODEC_THREAD_ON",
        "NAVDATA_THREAD_ON",
        "VIDEO_THREAD_ON",
        "ACQ_THREAD_ON",
        "COM_WATCHDOG",
    ]
    assert info["sequence"] == parse_packet(capture).sequence
    assert info["checksum_ok"] is True
    assert info["ctrl_state"] == {"raw": "0x00020000", "major": "LANDED", "minor": "MINOR_0"}
    assert info["battery_percent"] == 50
    si = info["demo_si"]
    assert isinstance(si, dict)
    assert si["pitch_nose_up_rad"] == pytest.approx(math.radians(2.974), rel=1e-6)
    assert si["roll_right_down_rad"] == pytest.approx(math.radians(0.550), rel=1e-6)
    assert si["yaw_clockwise_rad"] == pytest.approx(math.radians(1.933), rel=1e-6)
    assert si["altitude_m"] == 0.0
    assert si["vx_body_fwd_mps"] == pytest.approx(0.0585e-3, abs=1e-7)
    assert si["vy_body_right_mps"] == pytest.approx(-0.8818e-3, abs=1e-7)
    assert si["vz_body_down_mps"] == pytest.approx(0.0, abs=1e-9)
    options = info["options"]
    assert isinstance(options, dict)
    assert list(options) == [t.name for t in OptionTag]
    assert options["TIME"]["total_s"] == pytest.approx(362.979125)
    assert options["DEMO"]["vbat_flying_percentage"] == 50
    assert options["REFERENCES"] == {"size": 88}
    assert options["ZIMMU_3000"] == {"size": 12}
    assert options["CHECKSUM"] == {"value": sum(capture[:-8])}


def test_every_option_repacks_to_its_original_bytes(capture: bytes) -> None:
    packet = parse_packet(capture)
    offset = 16
    for option in packet.ordered_options:
        packed = option.pack()
        assert packed == capture[offset : offset + len(packed)], option
        if not isinstance(option, RawOption):
            assert type(option).unpack(packed) == option
        offset += len(packed)
    assert offset == len(capture) - 8


def test_whole_packet_round_trips_through_build_packet(capture: bytes) -> None:
    packet = parse_packet(capture)
    rebuilt = build_packet(
        packet.state, packet.sequence, packet.vision_defined, [o.pack() for o in packet.ordered_options]
    )
    assert rebuilt == capture


def test_capture_file_of_concatenated_packets(capture: bytes) -> None:
    bootstrap = build_bootstrap_packet(0x4F800C10, 1)
    stream = capture + bootstrap + capture
    sizes = []
    offset = 0
    while offset < len(stream):
        packet, used = parse_packet_prefix(stream[offset:])
        assert packet.checksum_ok is True
        sizes.append(used)
        offset += used
    assert sizes == [1916, 24, 1916]


def test_bootstrap_packet_reproduces_the_spec_bytes() -> None:
    assert build_bootstrap_packet(0x4F800C10, 1) == SPEC_BOOTSTRAP
    packet = parse_packet(SPEC_BOOTSTRAP)
    assert packet.checksum_ok is True
    assert ArdroneState.NAVDATA_BOOTSTRAP in packet.state
    assert packet.sequence == 1
    assert packet.vision_defined == 0
    assert packet.ordered_options == ()
    assert packet.demo is None
    assert describe(packet)["demo_si"] is None


def test_default_demo_mode_packet_is_500_bytes(capture: bytes) -> None:
    full = parse_packet(capture)
    demo = full.options[OptionTag.DEMO]
    detect = full.options[OptionTag.VISION_DETECT]
    assert isinstance(demo, Demo)
    packet = build_packet(0x4F800400, 2, 1, [demo.pack(), detect.pack()])
    assert len(packet) == 500
    parsed = parse_packet(packet)
    assert parsed.checksum_ok is True
    assert parsed.demo == demo
