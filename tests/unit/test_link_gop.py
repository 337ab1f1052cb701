"""The link's GOP buffer (services/link/gop.py): bounded, restarts at an IDR, serves in order; the live join."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.video import VideoFrame
from services.link.gop import GopBuffer, LiveJoin, starts_gop
from services.link.pave import FrameType
from services.link.video_decode import H264Decoder
from services.sim.wire import VIDEO_BIT_RATE_BPS, VIDEO_GOP_FRAMES, H264Encoder


def _unit(n: int, frame_type: int, size: int = 10, camera: str = "front") -> VideoFrame:
    return VideoFrame(frame_number=n, frame_type=frame_type, data=bytes(size), camera=camera)  # type: ignore[arg-type]


def _numbers(buf: GopBuffer) -> list[int]:
    return [u.frame_number for u in buf.units()]


def test_restarts_at_each_idr_and_serves_in_order() -> None:
    buf = GopBuffer()
    for n in range(3):  # P units before any IDR: nothing a decoder could start from
        buf.add(_unit(n, FrameType.P))
    assert buf.units() == []
    buf.add(_unit(3, FrameType.IDR))
    for n in range(4, 8):
        buf.add(_unit(n, FrameType.P))
    assert _numbers(buf) == [3, 4, 5, 6, 7]
    buf.add(_unit(8, FrameType.IDR))
    buf.add(_unit(9, FrameType.P))
    assert _numbers(buf) == [8, 9]
    assert buf.units()[0].frame_type == FrameType.IDR
    buf.clear()  # a new video connection
    buf.add(_unit(10, FrameType.P))
    assert buf.units() == []


def test_an_i_picture_does_not_start_a_gop_but_an_untyped_idr_slice_does() -> None:
    buf = GopBuffer()
    buf.add(_unit(0, FrameType.I))
    assert buf.units() == []
    idr_nal = VideoFrame(frame_number=1, frame_type=0, data=b"\x00\x00\x00\x01\x67\x00\x00\x00\x01\x65\x88")
    assert starts_gop(idr_nal)
    buf.add(idr_nal)
    buf.add(_unit(2, FrameType.I))  # inside a GOP an I picture is just the next unit
    assert _numbers(buf) == [1, 2]


def test_bounded_by_units_and_bytes_and_waits_for_the_next_idr_after_an_overflow() -> None:
    buf = GopBuffer(max_units=4, max_bytes=1000)
    buf.add(_unit(0, FrameType.IDR))
    for n in range(1, 4):
        buf.add(_unit(n, FrameType.P))
    assert len(buf) == 4
    buf.add(_unit(4, FrameType.P))  # a fifth unit: the GOP no longer fits, so none of it is served
    assert buf.units() == [] and buf.overflows == 1
    buf.add(_unit(5, FrameType.P))  # its later units do not decode without its start either
    assert buf.units() == []
    buf.add(_unit(6, FrameType.IDR, size=600))
    assert _numbers(buf) == [6]
    buf.add(_unit(7, FrameType.P, size=500))  # 1100 bytes > 1000
    assert buf.units() == [] and buf.overflows == 2 and buf.nbytes == 0
    with pytest.raises(ValueError, match="positive"):
        GopBuffer(max_units=0)


def test_a_camera_switch_starts_over() -> None:
    buf = GopBuffer()
    buf.add(_unit(0, FrameType.IDR))
    buf.add(_unit(1, FrameType.P, camera="bottom"))
    assert buf.units() == []


def test_live_join_skips_what_the_gop_held_then_keeps_everything() -> None:
    join = LiveJoin(window=100)
    join.given([_unit(n, FrameType.P) for n in (10, 11, 12)])
    assert [join.keep(_unit(n, FrameType.P)) for n in (11, 12, 13, 12, 14)] == [False, False, True, True, True]
    assert join.duplicates == 2
    restarted = LiveJoin(window=100)  # a new stream numbered from 0 (far below): kept at once
    restarted.given([_unit(n, FrameType.P) for n in (500, 501)])
    assert restarted.keep(_unit(0, FrameType.IDR))
    nothing = LiveJoin()
    nothing.given([])
    assert nothing.keep(_unit(3, FrameType.P))


def test_a_late_decoder_gets_the_newest_picture_from_the_buffered_gop() -> None:
    """Real H.264: a decoder joining mid-GOP decodes the buffer's units and its last picture is the newest one,
    where the live stream alone would give it nothing before the next IDR."""
    enc = H264Encoder(30, VIDEO_BIT_RATE_BPS)
    x = np.arange(640)[None, :] + 0 * np.arange(360)[:, None]
    base = (128 + 100 * np.sin(x / 9.0) * np.cos(np.arange(360)[:, None] / 13.0)).astype(np.uint8)
    buf = GopBuffer()
    pictures = [np.roll(base, 3 * n, axis=1) for n in range(VIDEO_GOP_FRAMES + 12)]
    for n, picture in enumerate(pictures):  # one whole GOP, then 12 frames into the next
        for data, is_idr in enc.encode(picture):
            buf.add(VideoFrame(frame_number=n, frame_type=FrameType.IDR if is_idr else FrameType.P, data=data))
    units = buf.units()
    assert [u.frame_number for u in units] == list(range(VIDEO_GOP_FRAMES, VIDEO_GOP_FRAMES + 12))
    live_only = H264Decoder("gray")
    assert live_only.decode(units[-1].data, units[-1].frame_type) == []  # mid-GOP: nothing without the IDR
    dec = H264Decoder("gray")
    frames = [f for u in units for f in dec.decode(u.data, u.frame_type)]
    assert len(frames) == len(units)
    error = np.abs(frames[-1].image.astype(int) - pictures[-1].astype(int)).mean()
    before = np.abs(frames[-1].image.astype(int) - pictures[-2].astype(int)).mean()
    assert error < before / 2, f"the last decoded picture is not the newest one ({error:.1f} vs {before:.1f})"
