"""`link/video`: one H.264 access unit (Annex-B) from the drone's front (or bottom) camera plus its PaVE fields.

Published by the link, read by vision and viewers. `t_sample_ns` is the capture time: the PaVE drone timestamp
mapped to the bus clock minus nothing more (the link documents its capture-latency model). Decode with
`services.link.video_decode.H264Decoder`.
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from schemas.base import Message, doc


class VideoFrame(Message, frozen=True, kw_only=True):
    """One access unit: SPS+PPS+IDR slice for IDR frames, a P slice otherwise."""

    frame_number: Annotated[int, doc("PaVE frame_number (+1 per frame; jumps happen)")] = 0
    drone_timestamp_ms: Annotated[int, doc("[ms] PaVE timestamp on the drone clock")] = 0
    frame_type: Annotated[int, doc("PaVE frame_type: 1 IDR, 2 I, 3 P, 4 headers only")] = 0
    camera: Annotated[Literal["front", "bottom"], doc("which camera the stream carries")] = "front"
    width: Annotated[int, msgspec.Meta(ge=0, description="[px] display width (640)")] = 0
    height: Annotated[int, msgspec.Meta(ge=0, description="[px] display height (360)")] = 0
    encoded_width: Annotated[int, msgspec.Meta(ge=0, description="[px] encoded width (640)")] = 0
    encoded_height: Annotated[int, msgspec.Meta(ge=0, description="[px] encoded height (368)")] = 0
    codec: Annotated[Literal["h264"], doc("payload codec")] = "h264"
    data: Annotated[bytes, doc("H.264 Annex-B access unit with 4-byte start codes")] = b""
