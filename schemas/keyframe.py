"""`vision/keyframe`: a keyframe candidate the tracker hands to the mapper (grey image + pose prior)."""

from __future__ import annotations

from typing import Annotated

import msgspec

from schemas.base import Message, doc
from schemas.geometry import Pose


class KeyframeCandidate(Message, frozen=True, kw_only=True):
    """The full-resolution grey image travels with the candidate so the mapper can build its own pyramid."""

    keyframe_id: Annotated[int, msgspec.Meta(ge=0, description="tracker-assigned id, unique per map")] = 0
    frame_number: Annotated[int, doc("PaVE frame number of the source frame")] = 0
    T_map_cam: Annotated[Pose, doc("tracker's pose of this frame in the map frame [m]")] = Pose()
    width: Annotated[int, msgspec.Meta(ge=0, description="[px]")] = 0
    height: Annotated[int, msgspec.Meta(ge=0, description="[px]")] = 0
    image_gray: Annotated[bytes, doc("uint8 grey image, row-major, width*height bytes")] = b""
    map_version: Annotated[int, doc("map version the pose was tracked against")] = 0
    reason: Annotated[
        str, doc("why: 'init1', 'trail' (a frame between the init keyframes), 'init2', 'auto', 'request'")
    ] = "auto"
    measured_ids: Annotated[list[int], doc("map points the tracker found in this frame (inliers)")] = msgspec.field(
        default_factory=list
    )
    measured_uv: Annotated[list[float], doc("[px] N*2 level-0 positions of measured_ids in this frame")] = (
        msgspec.field(default_factory=list)
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.image_gray) != self.width * self.height:
            raise ValueError("image_gray must hold width*height bytes")
        if len(self.measured_uv) != 2 * len(self.measured_ids):
            raise ValueError("measured_uv must hold 2 floats per measured id")
