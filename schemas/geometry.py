"""Small typed geometry blocks shared by several messages (SI units; frames named in each field's doc)."""

from __future__ import annotations

from typing import Annotated

import msgspec

from schemas.base import doc, require_finite


class Vec3(msgspec.Struct, frozen=True, forbid_unknown_fields=True, array_like=True):
    """A 3-vector; the unit and frame are given by the field that holds it."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0

    def __post_init__(self) -> None:
        require_finite("Vec3", self.x, self.y, self.z)


class Quat(msgspec.Struct, frozen=True, forbid_unknown_fields=True, array_like=True):
    """A unit quaternion (w, x, y, z), Hamilton convention; `T_a_b` rotations map b coordinates into a."""

    w: float = 1.0
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0

    def __post_init__(self) -> None:
        require_finite("Quat", self.w, self.x, self.y, self.z)
        n2 = self.w * self.w + self.x * self.x + self.y * self.y + self.z * self.z
        if abs(n2 - 1.0) > 1e-3:
            raise ValueError(f"Quat must be unit length, |q|^2 = {n2}")


class Pose(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """A rigid transform T_parent_child: `position` [m] of child origin in parent, `orientation` child→parent."""

    position: Annotated[Vec3, doc("[m] child origin in the parent frame")] = Vec3()
    orientation: Annotated[Quat, doc("rotation child → parent")] = Quat()


class StateVector(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The paper's 10-D drone state in the world frame (z up): position, velocity, attitude and yaw rate."""

    x: Annotated[float, doc("[m] world frame")] = 0.0
    y: Annotated[float, doc("[m] world frame")] = 0.0
    z: Annotated[float, doc("[m] world frame, up")] = 0.0
    vx: Annotated[float, doc("[m/s] world frame")] = 0.0
    vy: Annotated[float, doc("[m/s] world frame")] = 0.0
    vz: Annotated[float, doc("[m/s] world frame, up")] = 0.0
    roll: Annotated[float, doc("[rad] about body x (forward); > 0 right side down")] = 0.0
    pitch: Annotated[float, doc("[rad] about body y (left); > 0 nose down")] = 0.0
    yaw: Annotated[float, doc("[rad] about world z (up); > 0 counter-clockwise from above")] = 0.0
    yaw_rate: Annotated[float, doc("[rad/s] about world z; > 0 counter-clockwise from above")] = 0.0

    def __post_init__(self) -> None:
        require_finite(
            "StateVector",
            self.x,
            self.y,
            self.z,
            self.vx,
            self.vy,
            self.vz,
            self.roll,
            self.pitch,
            self.yaw,
            self.yaw_rate,
        )

    def as_list(self) -> list[float]:
        """The state in the fixed order x, y, z, vx, vy, vz, roll, pitch, yaw, yaw_rate."""
        return [self.x, self.y, self.z, self.vx, self.vy, self.vz, self.roll, self.pitch, self.yaw, self.yaw_rate]


STATE_DIM = 10
