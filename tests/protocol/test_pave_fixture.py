"""The real AR.Drone 2.0 capture pave68_front_camera.bin: 5 PaVE records with 68-byte headers.

Every header field, the byte-exact pack() round trip, decoding all 5 to 640x360 with no frame delay, and
the same records out of the stream parser whatever the chunking.
"""

from __future__ import annotations

import itertools
import json
import random
from pathlib import Path

import pytest

from services.link.pave import (
    PAVE_SIGNATURE,
    FrameType,
    PaveControl,
    PaveHeader,
    PaveRecord,
    PaveStreamParser,
    VideoCodec,
    build_record,
    describe,
    parse_record,
)
from services.link.video_decode import H264Decoder, iter_annexb_nal_types

RECORD_COUNT = 5
FIRST_FRAME_NUMBER = 245401  # from the capture
RECORD_OFFSETS = (0, 10248, 14122, 17528, 21486)  # where each record starts in the file


@pytest.fixture(scope="module")
def capture(fixtures_dir: Path) -> bytes:
    return (fixtures_dir / "pave68_front_camera.bin").read_bytes()


@pytest.fixture(scope="module")
def records(capture: bytes) -> list[PaveRecord]:
    out = []
    offset = 0
    while offset < len(capture):
        record, size = parse_record(capture[offset:])
        out.append(record)
        offset += size
    assert offset == len(capture)
    return out


def test_capture_holds_five_records_at_known_offsets(capture: bytes, records: list[PaveRecord]) -> None:
    assert len(records) == RECORD_COUNT
    offsets = []
    offset = 0
    for record in records:
        offsets.append(offset)
        assert capture[offset : offset + 4] == PAVE_SIGNATURE
        offset += record.header.header_size + record.header.payload_size
    assert tuple(offsets) == RECORD_OFFSETS


def test_every_header_field(records: list[PaveRecord]) -> None:
    for i, record in enumerate(records):
        h = record.header
        assert h.version == 2
        assert h.video_codec is VideoCodec.H264
        assert int(h.video_codec) == 4
        assert h.header_size == 68
        assert len(h.extra) == 4
        assert h.payload_size == len(record.payload) == h.advertised_size
        assert (h.encoded_width, h.encoded_height) == (640, 368)
        assert (h.display_width, h.display_height) == (640, 360)
        assert h.frame_number == FIRST_FRAME_NUMBER + i
        assert (h.total_chunks, h.chunk_index) == (1, 0)
        assert (h.total_slices, h.slice_index) == (1, 0)
        assert h.control == PaveControl.NONE
        assert not record.is_advertisement
        assert h.stream_id == 1
        assert h.stream_byte_position < 1 << 32  # high word 0 in this capture
        if i == 0:
            assert h.frame_type is FrameType.IDR
            assert (h.header1_size, h.header2_size) == (14, 10)  # SPS, PPS incl. 4-byte start codes
            assert iter_annexb_nal_types(record.payload) == [7, 8, 5]
        else:
            assert h.frame_type is FrameType.P
            assert (h.header1_size, h.header2_size) == (0, 0)
            assert iter_annexb_nal_types(record.payload) == [1]
    # Timestamps ~33 ms apart (30 fps) on the drone clock.
    gaps = [b.header.timestamp_ms - a.header.timestamp_ms for a, b in itertools.pairwise(records)]
    assert all(30 <= g <= 36 for g in gaps), gaps
    # The cumulative byte position advances by each payload, minus the SPS/PPS of the IDR record.
    steps = [b.header.stream_byte_position - a.header.stream_byte_position for a, b in itertools.pairwise(records)]
    first = records[0].header
    assert steps[0] == first.payload_size - first.header1_size - first.header2_size
    assert steps[1:] == [r.header.payload_size for r in records[1:-1]]


def test_pack_round_trips_header_bytes(capture: bytes, records: list[PaveRecord]) -> None:
    for offset, record in zip(RECORD_OFFSETS, records, strict=True):
        raw = capture[offset : offset + 68]
        assert record.header.pack() == raw
        assert PaveHeader.unpack(raw) == record.header
        end = offset + 68 + record.header.payload_size
        assert record.pack() == capture[offset:end]


def test_sdk_sized_header_round_trip(records: list[PaveRecord]) -> None:
    """The same record rewritten with a 64-byte header parses back to the same fields."""
    first = records[0]
    wire = build_record(
        first.payload,
        frame_type=FrameType.IDR,
        frame_number=first.header.frame_number,
        timestamp_ms=first.header.timestamp_ms,
        stream_byte_position=first.header.stream_byte_position,
        stream_id=1,
    )
    record, size = parse_record(wire)
    assert size == len(wire) == 64 + len(first.payload)
    assert record.header.header_size == 64
    assert record.header.extra == b""
    assert record.payload == first.payload
    # build_record measures the SPS/PPS sizes from the payload, as the firmware fills them in.
    assert (record.header.header1_size, record.header.header2_size) == (14, 10)
    assert record.header.pack() == wire[:64]


def test_build_record_68_matches_capture_layout(records: list[PaveRecord]) -> None:
    r = records[1]
    wire = build_record(
        r.payload,
        frame_type=FrameType.P,
        frame_number=r.header.frame_number,
        timestamp_ms=r.header.timestamp_ms,
        header_size=68,
    )
    parsed, _ = parse_record(wire)
    assert parsed.header.header_size == 68
    assert parsed.header.extra == bytes(4)
    assert parsed.payload == r.payload


def test_all_five_decode_to_640x360_without_delay(records: list[PaveRecord]) -> None:
    decoder = H264Decoder()
    for i, record in enumerate(records):
        frames = decoder.decode(record.payload, record.header.frame_type)
        assert len(frames) == 1, f"record {i} gave {len(frames)} frames: the decoder delays output"
        frame = frames[0]
        assert (frame.width, frame.height) == (640, 360)
        assert frame.image.shape == (360, 640)
        assert frame.image.dtype.name == "uint8"
        assert frame.key_frame == (i == 0)
    assert decoder.stats.frames == RECORD_COUNT
    assert decoder.stats.errors == 0


def test_bgr_output(records: list[PaveRecord]) -> None:
    decoder = H264Decoder(fmt="bgr24")
    (frame,) = decoder.decode(records[0].payload)
    assert frame.image.shape == (360, 640, 3)


def test_stream_parser_whole_buffer(capture: bytes, records: list[PaveRecord]) -> None:
    parser = PaveStreamParser()
    assert parser.feed(capture) == records
    assert parser.stats.records == RECORD_COUNT
    assert parser.stats.garbage_bytes == parser.stats.resyncs == 0
    assert parser.buffered == 0


def test_stream_parser_byte_by_byte(capture: bytes, records: list[PaveRecord]) -> None:
    parser = PaveStreamParser()
    out: list[PaveRecord] = []
    for i in range(len(capture)):
        out += parser.feed(capture[i : i + 1])
    assert out == records
    assert parser.stats.garbage_bytes == 0


@pytest.mark.parametrize("seed", range(20))
def test_stream_parser_random_chunks(capture: bytes, records: list[PaveRecord], seed: int) -> None:
    rng = random.Random(seed)
    parser = PaveStreamParser()
    out: list[PaveRecord] = []
    i = 0
    while i < len(capture):
        n = rng.choice((1, 2, 3, 7, 64, 67, 68, 69, 1000, 4096, 20000))
        out += parser.feed(capture[i : i + n])
        i += n
    assert out == records
    assert parser.buffered == 0


def test_describe_is_json_with_every_field(records: list[PaveRecord]) -> None:
    decoder = H264Decoder()
    (frame,) = decoder.decode(records[0].payload)
    summary = describe(records[0], decoded=True, frame_shape=frame.image.shape)
    text = json.dumps(summary)
    assert json.loads(text) == summary
    assert summary["frame_type"] == "IDR"
    assert summary["video_codec"] == "H264"
    assert summary["frame_number"] == FIRST_FRAME_NUMBER
    assert summary["header_size"] == 68
    assert summary["payload_bytes"] == 10180
    assert summary["decoded"] is True
    assert (summary["frame_width"], summary["frame_height"]) == (640, 360)
    for name in PaveHeader.__dataclass_fields__:
        assert name in summary
    p_summary = describe(records[1])
    assert p_summary["frame_type"] == "P"
    assert p_summary["decoded"] is None
    assert p_summary["frame_width"] is None
