"""`vision/stats`: the tracker's map-point search statistics since its previous report, for the mapper's culling.

The tracker searches map points in every frame (tracker.py, fine stage) and counts, per point, how often it searched
it and how often it found it (a sub-pixel converged match). Those counts live in the tracker process; about once a
second it sends the counts gathered since its last report (deltas, not totals), so a lost or repeated message never
makes a point look better than it is and the mapper simply adds them up (PTAM's MapPoint nMEstimatorOutlierCount /
nMEstimatorInlierCount, here "attempted" / "found"). The mapper removes points searched often but rarely found
(`MapperConfig.cull_min_attempts`, `cull_min_found_ratio`) and publishes the culled map as a normal `vision/map`
update. `reset_counter` names the map the counts belong to: counts for another map are ignored.
"""

from __future__ import annotations

from typing import Annotated

import msgspec

from schemas.base import Message, doc


class PointStats(Message, frozen=True, kw_only=True):
    """Per-point found/attempted counts of the tracker's searches since its previous report (parallel lists)."""

    reset_counter: Annotated[int, msgspec.Meta(ge=0, description="map reset counter the counts were gathered on")] = 0
    map_version: Annotated[int, msgspec.Meta(ge=0, description="newest map version the tracker had applied")] = 0
    period_s: Annotated[float, msgspec.Meta(ge=0.0, description="[s] time covered: since the previous report")] = 0.0
    frames: Annotated[int, msgspec.Meta(ge=0, description="[frames] frames tracked in the period")] = 0
    point_ids: Annotated[list[int], doc("map point ids, one per count")] = msgspec.field(default_factory=list)
    found: Annotated[list[int], doc("[searches] times the point was found (sub-pixel match) in the period")] = (
        msgspec.field(default_factory=list)
    )
    attempted: Annotated[list[int], doc("[searches] times the point was searched in the period")] = msgspec.field(
        default_factory=list
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        n = len(self.point_ids)
        if len(self.found) != n or len(self.attempted) != n:
            counts = f"found ({len(self.found)}) and attempted ({len(self.attempted)})"
            raise ValueError(f"{counts} must hold one count per point id ({n})")
        for pid, f, a in zip(self.point_ids, self.found, self.attempted, strict=True):
            if not 0 <= f <= a:
                raise ValueError(f"point {pid}: found {f} must be in [0, attempted {a}]")
