"""`vision/pose`: the camera pose the visual tracker measured for one video frame.

`t_sample_ns` is the frame's capture time. `T_map_cam`: camera coordinates → map frame (z up after gravity
alignment). Covariance is 6x6 row-major over (x, y, z, rx, ry, rz) [m, rad] with the rotation error in the map frame.
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from schemas.base import Message, doc, require_len
from schemas.geometry import Pose


class VisionPose(Message, frozen=True, kw_only=True):
    """One visual pose measurement (or a `lost` report with the last pose)."""

    frame_number: Annotated[int, doc("PaVE frame number of the source frame")] = 0
    T_map_cam: Annotated[Pose, doc("camera pose in the map frame [m]")] = Pose()
    covariance: Annotated[list[float], doc("6x6 row-major over x,y,z [m], rx,ry,rz [rad]")] = msgspec.field(
        default_factory=lambda: [0.0] * 36
    )
    quality: Annotated[Literal["good", "poor", "lost"], doc("tracking quality")] = "lost"
    inliers: Annotated[int, msgspec.Meta(ge=0, description="points found and kept by the robust pose")] = 0
    attempted: Annotated[int, msgspec.Meta(ge=0, description="map points searched for")] = 0
    scale_status: Annotated[Literal["none", "initialising", "metric"], doc("map scale state")] = "none"
    relocalised: Annotated[bool, doc("this pose comes from relocalisation")] = False
    source: Annotated[Literal["vision", "oracle"], doc("real tracker or the simulator's stand-in")] = "vision"
    reset_counter: Annotated[int, doc("bumped when the map is reset (poses jump)")] = 0
    tracked: Annotated[
        list[float], doc("for viewers: N*4 of u, v [level-0 px], pyramid level, 1 inlier / 0 outlier")
    ] = msgspec.field(default_factory=list)
    map_version: Annotated[int, msgspec.Meta(ge=0, description="map version tracked against")] = 0
    timings_ms: Annotated[dict[str, float], doc("[ms] tracker stage times for this frame")] = msgspec.field(
        default_factory=dict
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        require_len("VisionPose.covariance", self.covariance, 36)
        if len(self.tracked) % 4:
            raise ValueError("VisionPose.tracked must hold 4 floats per tracked point")
