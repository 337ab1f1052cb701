"""A decoder joining the video mid-GOP gets a decodable picture from the link's `link/gop` query at once, without
waiting for the next IDR: the link as a real process against the fake drone's H.264 stream (an IDR every 30
frames), a late joiner on the bus. Waits are on bus events."""

from __future__ import annotations

import pytest

from schemas import VideoFrame
from services.link.gop import LiveJoin
from services.link.pave import FrameType
from services.link.video_decode import H264Decoder
from tests.integration.conftest import wait_until

pytestmark = pytest.mark.integration


def test_a_late_joiner_decodes_the_current_gop_without_waiting_for_an_idr(drone, link) -> None:
    _, bus = link
    live = bus.subscribe_fifo("link/video", VideoFrame, maxlen=1000)
    seen: list[VideoFrame] = []

    def mid_gop() -> bool:  # the live stream is at least 5 P frames past an IDR seen on the bus
        while (u := live.get()) is not None:
            seen.append(u)
        idrs = [u.frame_number for u in seen if u.frame_type == FrameType.IDR]
        return bool(idrs) and seen[-1].frame_type == FrameType.P and seen[-1].frame_number >= idrs[-1] + 5

    wait_until(mid_gop, 20, "the live video mid-GOP")
    newest_live = seen[-1].frame_number
    units = bus.query("link/gop", VideoFrame, timeout_s=5.0)
    assert units, "the link did not answer link/gop"
    numbers = [u.frame_number for u in units]
    assert units[0].frame_type == FrameType.IDR and all(u.frame_type == FrameType.P for u in units[1:])
    assert numbers == list(range(numbers[0], numbers[0] + len(units))), f"not in stream order: {numbers}"
    assert numbers[0] < newest_live <= numbers[-1], "the GOP is not the current one"

    dec = H264Decoder("gray")
    frames = [f for u in units for f in dec.decode(u.data, u.frame_type)]
    assert len(frames) == len(units) and dec.stats.errors == 0
    assert frames[-1].image.shape == (360, 640)

    # The live units after the query continue the decoded chain: the duplicates are skipped, the next ones decode.
    join = LiveJoin()
    join.given(units)
    decoded_live = 0

    def continues() -> bool:
        nonlocal decoded_live
        while (u := live.get()) is not None:
            if join.keep(u):
                assert u.frame_number > numbers[-1]
                decoded_live += len(dec.decode(u.data, u.frame_type))
        return decoded_live >= 3

    wait_until(continues, 10, "three live pictures decoded after the GOP")
    assert dec.stats.errors == 0 and dec.stats.skipped_before_idr == 0
