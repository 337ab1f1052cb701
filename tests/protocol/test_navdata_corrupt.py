"""Corrupted navdata through services/link/navdata.py: truncation at every offset, every byte flipped, broken
headers and option sizes, and property tests asserting that nothing but NavdataError subclasses escapes."""

from __future__ import annotations

import json
import random
import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.link.errors import (
    NavdataChecksumError,
    NavdataError,
    NavdataMagicError,
    NavdataTruncatedError,
)
from services.link.navdata import (
    NAVDATA_MAGIC,
    Demo,
    NavdataPacket,
    OptionTag,
    RawOption,
    Time,
    build_packet,
    describe,
    parse_packet,
    parse_packet_prefix,
)

SPEC_SIZES = [148, 8, 52, 46, 16, 12, 88, 16, 24, 76, 56, 16, 44, 92, 108, 364, 328, 8, 40, 65, 12, 18, 75]
SPEC_SIZES += [56, 72, 32, 8, 12]
# Offsets where each option of the capture starts; the last one is the checksum option.
OPTION_STARTS = [16 + sum(SPEC_SIZES[:i]) for i in range(len(SPEC_SIZES) + 1)]
CHECKSUM_AT = OPTION_STARTS[-1]
SIZE_BYTES = {start + k for start in OPTION_STARTS[:-1] for k in (2, 3)}  # size fields of options 0..27


@pytest.fixture(scope="module")
def capture(fixtures_dir: Path) -> bytes:
    data = (fixtures_dir / "navdata_full_landed.bin").read_bytes()
    assert len(data) - 8 == CHECKSUM_AT
    return data


def _header(state: int = 0x4F8000D0, sequence: int = 7, vision: int = 1) -> bytes:
    return struct.pack("<IIIi", NAVDATA_MAGIC, state, sequence, vision)


def _with_checksum(body: bytes) -> bytes:
    return body + struct.pack("<HHI", 0xFFFF, 8, sum(body) & 0xFFFFFFFF)


def _parse_or_error(data: bytes, verify: bool) -> NavdataPacket | NavdataError:
    try:
        return parse_packet(data, verify_checksum=verify)
    except NavdataError as exc:  # anything else propagates and fails the test
        return exc


# --- truncation -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("verify", [True, False])
def test_truncated_at_every_offset(capture: bytes, verify: bool) -> None:
    """Cut inside the header or inside an option: NavdataTruncatedError. Cut exactly at an option boundary:
    a valid packet without its checksum option, accepted with checksum_ok None (the spec allows packets
    without a checksum), holding exactly the options before the cut."""
    for cut in range(len(capture)):
        result = _parse_or_error(capture[:cut], verify)
        if cut in OPTION_STARTS:
            assert isinstance(result, NavdataPacket), cut
            assert result.checksum_ok is None
            assert len(result.ordered_options) == OPTION_STARTS.index(cut)
            assert result.size == cut
        else:
            assert type(result) is NavdataTruncatedError, (cut, result)


# --- single byte flips ------------------------------------------------------------------------------------------


def test_every_byte_flipped_with_checksum_verification(capture: bytes) -> None:
    for offset in range(len(capture)):
        data = bytearray(capture)
        data[offset] ^= 0xFF
        result = _parse_or_error(bytes(data), verify=True)
        if offset < 4:
            assert type(result) is NavdataMagicError, offset
        elif offset in (CHECKSUM_AT, CHECKSUM_AT + 1):
            # The checksum tag becomes 0xFF00 / 0x00FF: an unknown 8-byte option, and no checksum is left to
            # check. The packet parses with checksum_ok None: callers needing integrity must require True.
            assert isinstance(result, NavdataPacket), offset
            assert result.checksum_ok is None
            assert [o.tag for o in result.unknown] == [0xFFFF ^ (0xFF << (8 * (offset - CHECKSUM_AT)))]
        elif offset in (CHECKSUM_AT + 2, CHECKSUM_AT + 3):
            assert type(result) is NavdataTruncatedError, offset  # checksum size 0xF7 / 0xFF08
        elif offset not in SIZE_BYTES:
            # Header fields, tags (0..27 -> unknown tags), payloads, the checksum value: walk intact, sum wrong.
            assert type(result) is NavdataChecksumError, offset
        else:
            # A flipped size byte misaligns the walk: some NavdataError, or (if the walk meets a size-0
            # option first) a packet that stopped before any checksum. Never a packet that claims to be valid.
            assert isinstance(result, NavdataError) or result.checksum_ok is None, offset


def test_every_byte_flipped_without_checksum_verification(capture: bytes) -> None:
    for offset in range(len(capture)):
        data = bytearray(capture)
        data[offset] ^= 0xFF
        result = _parse_or_error(bytes(data), verify=False)
        if isinstance(result, NavdataPacket):
            assert result.checksum_ok is not True, offset
            if 4 <= offset < CHECKSUM_AT and offset not in SIZE_BYTES:
                assert result.checksum_ok is False
                assert len(result.ordered_options) == 28


# --- targeted corruptions ---------------------------------------------------------------------------------------


def test_bad_checksum(capture: bytes) -> None:
    data = capture[:-4] + struct.pack("<I", (sum(capture[:-8]) + 1) & 0xFFFFFFFF)
    with pytest.raises(NavdataChecksumError):
        parse_packet(data)
    packet = parse_packet(data, verify_checksum=False)
    assert packet.checksum_ok is False
    assert len(packet.ordered_options) == 28


def test_wrong_magic(capture: bytes) -> None:
    with pytest.raises(NavdataMagicError):
        parse_packet(b"\x89" + capture[1:])
    with pytest.raises(NavdataMagicError):
        parse_packet(bytes(16))


@pytest.mark.parametrize("length", range(16))
def test_shorter_than_the_header(capture: bytes, length: int) -> None:
    with pytest.raises(NavdataTruncatedError):
        parse_packet(capture[:length])


def test_header_only_packet_is_accepted_without_checksum() -> None:
    packet = parse_packet(_header())
    assert packet.checksum_ok is None
    assert packet.options == {}
    assert packet.size == 16


def test_option_size_zero_mid_packet_stops_parsing(capture: bytes) -> None:
    # Zero the size of the 4th option (PHYS_MEASURES): parsing stops there, before the checksum.
    data = bytearray(capture)
    start = OPTION_STARTS[3]
    data[start + 2 : start + 4] = b"\x00\x00"
    packet = parse_packet(bytes(data))
    assert list(packet.options) == [0, 1, 2]
    assert packet.checksum_ok is None
    assert packet.size == start + 4
    packet, used = parse_packet_prefix(bytes(data))
    assert used == start + 4


def test_size_zero_terminator_after_options() -> None:
    time = Time(raw=123).pack()
    packet = parse_packet(_header() + time + b"\x00\x00\x00\x00" + b"garbage after the terminator")
    assert list(packet.options) == [OptionTag.TIME]
    assert packet.size == 16 + 8 + 4


def test_option_running_past_the_end(capture: bytes) -> None:
    data = bytearray(capture)
    start = OPTION_STARTS[5]
    data[start + 2 : start + 4] = struct.pack("<H", len(capture) - start + 1)
    with pytest.raises(NavdataTruncatedError):
        parse_packet(bytes(data), verify_checksum=False)


@pytest.mark.parametrize("size", [1, 2, 3])
def test_option_size_below_its_header_is_an_error(size: int) -> None:
    with pytest.raises(NavdataError) as info:
        parse_packet(_header() + struct.pack("<HH", 1, size) + bytes(8))
    assert type(info.value) is NavdataError


def test_option_header_cut_short() -> None:
    with pytest.raises(NavdataTruncatedError):
        parse_packet(_header() + b"\x01\x00")


def test_unexpected_option_size_is_skipped_and_counted(capture: bytes) -> None:
    demo_152 = RawOption(OptionTag.DEMO, bytes(148))  # 152 bytes where the SDK struct has 148
    time_12 = RawOption(OptionTag.TIME, bytes(8))
    wifi = RawOption(OptionTag.WIFI, bytes(4))
    packet = parse_packet(build_packet(0, 1, 0, [demo_152.pack(), time_12.pack(), wifi.pack()]))
    assert packet.checksum_ok is True
    assert packet.skipped == 2
    assert packet.options[OptionTag.DEMO] == demo_152
    assert packet.demo is None
    assert packet.option(Time) is None
    assert packet.unknown == ()
    info = describe(packet)
    assert info["options"] == {
        "DEMO": {"size": 152, "expected_size": 148},
        "TIME": {"size": 12, "expected_size": 8},
        "WIFI": {"link_quality": 0},
        "CHECKSUM": {"value": sum(build_packet(0, 1, 0, [demo_152.pack(), time_12.pack(), wifi.pack()])[:-8])},
    }


def test_firmware_2_4_8_gps_block_in_tag_27_is_kept_raw() -> None:
    gps = RawOption(OptionTag.ZIMMU_3000, bytes(212))  # 216 bytes on firmware 2.4.8
    packet = parse_packet(build_packet(0, 1, 0, [gps.pack()]))
    assert packet.options[27] == gps
    assert packet.skipped == 0  # tag 27 has no decoder here, so its size is never "unexpected"
    assert packet.unknown == ()


def test_unknown_tags_are_kept_in_order() -> None:
    weird = RawOption(0x1234, b"\x01\x02\x03")  # odd size
    time = Time(raw=5)
    packet = parse_packet(build_packet(0, 1, 0, [weird.pack(), time.pack()]))
    assert packet.unknown == (weird,)
    assert packet.ordered_options == (weird, time)
    assert describe(packet)["options"]["TAG_4660"] == {"size": 7}  # type: ignore[index]


def test_checksum_option_with_wrong_size_is_skipped() -> None:
    body = _header() + Time(raw=5).pack()
    data = body + struct.pack("<HHII", 0xFFFF, 12, sum(body), 0)
    packet = parse_packet(data)
    assert packet.checksum_ok is None
    assert packet.skipped == 1
    assert packet.size == len(data)


def test_repeated_tag_keeps_the_last_like_the_sdk() -> None:
    first, second = Time(raw=1), Time(raw=2)
    packet = parse_packet(build_packet(0, 1, 0, [first.pack(), second.pack()]))
    assert packet.options[OptionTag.TIME] == second
    assert packet.ordered_options == (first, second)


def test_bytes_after_the_checksum_are_ignored(capture: bytes) -> None:
    packet = parse_packet(capture + b"\xde\xad")
    assert packet.checksum_ok is True
    assert packet.size == len(capture)


# --- property tests ---------------------------------------------------------------------------------------------


def _check_only_declared_errors(data: bytes) -> None:
    for verify in (True, False):
        result = _parse_or_error(data, verify)
        if isinstance(result, NavdataPacket):
            assert 16 <= result.size <= len(data)
            json.dumps(describe(result), allow_nan=False)
            _prefix, used = parse_packet_prefix(data, verify_checksum=verify)
            assert used == result.size


@settings(max_examples=2000, deadline=None)
@given(st.binary(max_size=2100))
def test_random_bytes_raise_only_navdata_errors(data: bytes) -> None:
    _check_only_declared_errors(data)


@settings(max_examples=2000, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_after_a_valid_header_raise_only_navdata_errors(body: bytes) -> None:
    _check_only_declared_errors(_header() + body)
    _check_only_declared_errors(_with_checksum(_header() + body))


@settings(max_examples=2000, deadline=None)
@given(blob=st.binary(min_size=1, max_size=40))
def test_mutated_real_packets_raise_only_navdata_errors(capture: bytes, blob: bytes) -> None:
    # blob[0] picks a cut; the following byte triples (offset hi, offset lo, value) overwrite bytes.
    data = bytearray(capture)
    for i in range(1, len(blob) - 2, 3):
        data[((blob[i] << 8) | blob[i + 1]) % len(data)] = blob[i + 2]
    cut = len(data) - blob[0] * 8 if blob[0] % 2 else len(data)
    _check_only_declared_errors(bytes(data[: max(cut, 0)]))


def test_many_seeded_mutations_raise_only_navdata_errors(capture: bytes) -> None:
    """Cheap volume on top of hypothesis: 20 000 random mutations of the real packet, including rewritten
    option sizes (the fields that steer the walk)."""
    rng = random.Random(20150601)
    for _ in range(20_000):
        data = bytearray(capture)
        for _ in range(rng.randint(1, 4)):
            if rng.random() < 0.5:
                start = rng.choice(OPTION_STARTS)
                data[start + 2 : start + 4] = struct.pack("<H", rng.choice([0, 1, 3, 4, 5, rng.randrange(65536)]))
            else:
                data[rng.randrange(len(data))] = rng.randrange(256)
        result = _parse_or_error(bytes(data[: rng.randint(0, len(data))]), verify=rng.random() < 0.5)
        assert isinstance(result, NavdataPacket | NavdataError)


def test_demo_dataclass_is_not_fooled_by_a_short_demo() -> None:
    with pytest.raises(NavdataError):
        Demo.unpack(RawOption(OptionTag.DEMO, bytes(100)).pack())
