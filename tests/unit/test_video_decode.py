"""H264Decoder and Mp4Writer on the real AR.Drone 2.0 capture: joining mid-stream, corrupt units, recovery
at the next IDR, the empty-packet trap, and a lossless MP4 remux."""

from __future__ import annotations

import random
from pathlib import Path

import av
import numpy as np
import pytest

from services.link.errors import VideoDecodeError
from services.link.pave import FrameType, PaveRecord, PaveStreamParser
from services.link.video_decode import H264Decoder, Mp4Writer, iter_annexb_nal_types


@pytest.fixture(scope="module")
def records(fixtures_dir: Path) -> list[PaveRecord]:
    out = PaveStreamParser().feed((fixtures_dir / "pave68_front_camera.bin").read_bytes())
    assert len(out) == 5
    return out


@pytest.fixture(scope="module")
def clean_frames(records: list[PaveRecord]) -> list[np.ndarray]:
    decoder = H264Decoder()
    return [decoder.decode(r.payload, r.header.frame_type)[0].image for r in records]


def test_nal_types() -> None:
    assert iter_annexb_nal_types(b"") == []
    assert iter_annexb_nal_types(b"\x12\x34") == []
    assert iter_annexb_nal_types(b"\x00\x00\x00\x01\x67\xaa\x00\x00\x01\x68\xbb\x00\x00\x00\x01\x65") == [7, 8, 5]
    assert iter_annexb_nal_types(b"junk\x00\x00\x01\x41\x00") == [1]
    assert iter_annexb_nal_types(b"\x00\x00\x01") == []  # start code with no NAL header byte


@pytest.mark.parametrize("with_frame_type", [True, False])
def test_p_frames_before_idr_are_skipped(
    records: list[PaveRecord], clean_frames: list[np.ndarray], with_frame_type: bool
) -> None:
    decoder = H264Decoder(strict=True)  # strict: skipping must not count as an error either
    for r in records[1:]:
        assert decoder.decode(r.payload, r.header.frame_type if with_frame_type else None) == []
    assert decoder.stats.skipped_before_idr == 4
    assert decoder.stats.errors == 0
    assert not decoder.synced
    out = [decoder.decode(r.payload, r.header.frame_type if with_frame_type else None) for r in records]
    assert [len(frames) for frames in out] == [1] * 5
    assert decoder.synced
    for frames, expected in zip(out, clean_frames, strict=True):
        assert np.array_equal(frames[0].image, expected)


def test_corrupt_unit_does_not_crash_and_recovers_at_next_idr(
    records: list[PaveRecord], clean_frames: list[np.ndarray]
) -> None:
    rng = random.Random(7)
    decoder = H264Decoder()
    assert len(decoder.decode(records[0].payload, FrameType.IDR)) == 1
    corrupt = b"\x00\x00\x00\x01\x41" + rng.randbytes(3000)  # a "P slice" of noise
    assert decoder.decode(corrupt, FrameType.P) == []
    assert decoder.stats.errors == 1
    assert not decoder.synced
    # P frames after the error reference a broken picture: dropped until the next IDR.
    for r in records[1:]:
        assert decoder.decode(r.payload, r.header.frame_type) == []
    assert decoder.stats.skipped_before_idr == 4
    (frame,) = decoder.decode(records[0].payload, FrameType.IDR)
    assert np.array_equal(frame.image, clean_frames[0])  # an IDR decodes independently of the past
    (frame,) = decoder.decode(records[1].payload, FrameType.P)
    assert np.array_equal(frame.image, clean_frames[1])


def test_damaged_units_never_raise(records: list[PaveRecord]) -> None:
    """Truncated, bit-flipped and random units, interleaved with good ones: no exception, and the decoder
    still produces 640x360 frames from the IDR that follows."""
    rng = random.Random(11)
    decoder = H264Decoder()
    for trial in range(60):
        good = records[trial % 5].payload
        kind = trial % 3
        if kind == 0:
            bad = good[: rng.randrange(1, len(good))]
        elif kind == 1:
            damaged = bytearray(good)
            for _ in range(20):
                damaged[rng.randrange(5, len(damaged))] ^= 1 << rng.randrange(8)
            bad = bytes(damaged)
        else:
            bad = rng.randbytes(rng.randint(1, 2000))
        for frame in decoder.decode(bad):
            assert frame.image.ndim == 2
        decoder.decode(good, records[trial % 5].header.frame_type)
    (frame,) = decoder.decode(records[0].payload, FrameType.IDR)
    assert (frame.width, frame.height) == (640, 360)


def test_strict_mode_raises_video_decode_error(records: list[PaveRecord]) -> None:
    decoder = H264Decoder(strict=True)
    decoder.decode(records[0].payload, FrameType.IDR)
    with pytest.raises(VideoDecodeError):
        decoder.decode(b"\x00\x00\x00\x01\x41" + bytes(range(256)) * 8, FrameType.P)
    assert decoder.stats.errors == 1
    assert len(decoder.decode(records[0].payload, FrameType.IDR)) == 1


def test_empty_unit_is_ignored_not_a_flush(records: list[PaveRecord]) -> None:
    """An empty packet would put FFmpeg in end-of-stream state for good; the decoder must not send it."""
    decoder = H264Decoder()
    decoder.decode(records[0].payload)
    assert decoder.decode(b"") == []
    assert decoder.stats.empty_units == 1
    assert len(decoder.decode(records[1].payload)) == 1


def test_bad_format_rejected() -> None:
    with pytest.raises(ValueError):
        H264Decoder(fmt="rgb48")  # type: ignore[arg-type]


def test_mp4_remux_decodes_to_the_same_five_frames(
    tmp_path: Path, records: list[PaveRecord], clean_frames: list[np.ndarray]
) -> None:
    path = tmp_path / "flight.mp4"
    with Mp4Writer(path) as writer:
        # Joining mid-stream: the P frames before the IDR are dropped.
        for r in records[1:3]:
            assert not writer.write(r.payload, r.header.timestamp_ms, r.header.frame_type)
        for r in records:
            assert writer.write(r.payload, r.header.timestamp_ms, r.header.frame_type)
    assert writer.frames_written == 5
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264"
        frames = list(container.decode(stream))
        pts_ms = [round(float(f.time) * 1000) for f in frames if f.time is not None]
    assert len(frames) == 5
    assert all((f.width, f.height) == (640, 360) for f in frames)
    t0 = records[0].header.timestamp_ms
    assert pts_ms == [r.header.timestamp_ms - t0 for r in records]
    for frame, expected in zip(frames, clean_frames, strict=True):
        assert np.array_equal(frame.to_ndarray(format="gray"), expected)  # remux, not re-encode


def test_mp4_writer_without_idr_writes_nothing(tmp_path: Path, records: list[PaveRecord]) -> None:
    path = tmp_path / "none.mp4"
    writer = Mp4Writer(path)
    assert not writer.write(records[1].payload, 0)  # no frame type: NAL scan finds no IDR slice
    assert not writer.write(b"", 1)
    assert not writer.write(b"no start code here", 2)
    writer.close()
    writer.close()
    assert not path.exists()
    with pytest.raises(ValueError):
        writer.write(records[0].payload, 2)


def test_drop_corrupt_drops_a_damaged_picture_and_waits_for_the_next_idr() -> None:
    """The simulator's H.264 (GOP 30) with 4 P-frame records damaged: FFmpeg conceals them and flags only those 4
    corrupt; with `drop_corrupt` (the vision service) nothing from the first damaged one to the next IDR comes out,
    then the stream decodes again; without it every frame comes out. The real capture is never flagged."""
    from services.sim.wire import VIDEO_BIT_RATE_BPS, H264Encoder

    rng = np.random.default_rng(1)
    enc = H264Encoder(30, VIDEO_BIT_RATE_BPS)
    base = np.random.default_rng(0).integers(0, 256, (360, 640), dtype=np.uint8)
    units = []
    for k in range(40):
        image = np.roll(base, k, axis=1)  # a scene that moves: P-frames that carry real data
        for au, ftype in enc.encode(image):
            data = bytearray(au)
            if 10 <= k < 14:  # damage ~2 % of the payload bytes (the SPS/PPS and slice headers mostly survive)
                for i in rng.integers(40, len(data), size=max(1, len(data) // 50)).tolist():
                    data[i] = int(rng.integers(0, 256))
            units.append((k, bytes(data), ftype))
    keep, drop = H264Decoder("gray"), H264Decoder("gray", drop_corrupt=True)
    kept = {k for k, data, ftype in units if keep.decode(data, FrameType.IDR if ftype else FrameType.P)}
    out = {k for k, data, ftype in units if drop.decode(data, FrameType.IDR if ftype else FrameType.P)}
    assert kept == set(range(40))  # concealed, not rejected: every picture comes out without the option
    assert keep.stats.corrupt == 0 and drop.stats.corrupt >= 1
    first_bad = min(set(range(40)) - out)
    assert 10 <= first_bad <= 13
    assert out == set(range(first_bad)) | set(range(30, 40))  # nothing until the IDR at frame 30
    assert drop.stats.errors == 0


def test_the_real_capture_is_never_flagged_corrupt(records: list[PaveRecord]) -> None:
    decoder = H264Decoder(drop_corrupt=True)
    frames = [decoder.decode(r.payload, r.header.frame_type) for r in records]
    assert all(len(f) == 1 for f in frames) and decoder.stats.corrupt == 0
