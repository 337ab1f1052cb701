"""`vision/map`: a versioned snapshot of the map from the mapper (points and keyframe poses), for the tracker/viewers.

Flattened arrays keep the message compact: `points` is N*3 [m] in the map frame, `keyframe_poses` K*7 (x, y, z,
qw, qx, qy, qz) of T_map_cam. `reset_counter` increases when the map is thrown away and rebuilt.
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from schemas.base import Message, doc


class MapUpdate(Message, frozen=True, kw_only=True):
    """Map snapshot; version increases with every change, reset_counter on every reset."""

    version: Annotated[int, msgspec.Meta(ge=0, description="map version, +1 per change")] = 0
    reset_counter: Annotated[int, msgspec.Meta(ge=0, description="+1 per map reset")] = 0
    point_ids: Annotated[list[int], doc("one id per point")] = msgspec.field(default_factory=list)
    points: Annotated[list[float], doc("[m] N*3 map-frame coordinates")] = msgspec.field(default_factory=list)
    keyframe_ids: Annotated[list[int], doc("one id per keyframe")] = msgspec.field(default_factory=list)
    keyframe_poses: Annotated[list[float], doc("K*7 T_map_cam: x,y,z [m], qw,qx,qy,qz")] = msgspec.field(
        default_factory=list
    )
    scale: Annotated[float, doc("[m per map unit] metric scale estimate (1 when metric)")] = 1.0
    event: Annotated[
        Literal["snapshot", "init", "init_failed", "keyframe", "bundle", "reset", "cull"],
        doc("what changed (cull: points removed after the tracker's vision/stats)"),
    ] = "snapshot"
    message: Annotated[str, doc("human-readable detail (why an initialisation failed)")] = ""
    # Per point, for the tracker's patch warps (empty in a viewer-only snapshot):
    point_source_kf: Annotated[list[int], doc("keyframe id the point's patch comes from")] = msgspec.field(
        default_factory=list
    )
    point_source_level: Annotated[list[int], doc("pyramid level of the patch in the source keyframe")] = msgspec.field(
        default_factory=list
    )
    point_source_uv: Annotated[list[float], doc("[px] N*2 level-0 patch centre in the source keyframe")] = (
        msgspec.field(default_factory=list)
    )
    point_normals: Annotated[list[float], doc("N*3 unit patch normals, map frame")] = msgspec.field(
        default_factory=list
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.points) != 3 * len(self.point_ids):
            raise ValueError("points must hold 3 floats per point id")
        if len(self.keyframe_poses) != 7 * len(self.keyframe_ids):
            raise ValueError("keyframe_poses must hold 7 floats per keyframe id")
        n = len(self.point_ids)
        if self.point_source_kf or self.point_source_level or self.point_source_uv or self.point_normals:
            if not (len(self.point_source_kf) == len(self.point_source_level) == n):
                raise ValueError("point_source_kf and point_source_level must hold one value per point id")
            if len(self.point_source_uv) != 2 * n or len(self.point_normals) != 3 * n:
                raise ValueError("point_source_uv must hold 2 and point_normals 3 floats per point id")
