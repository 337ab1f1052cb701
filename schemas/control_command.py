"""`control/command`: what the control service asks the link to send (as AT*PCMD), in the project's conventions.

Fractions of the configured maxima (`control:euler_angle_max`, `control:control_yaw`, `control:control_vz_max`) in
[-1, 1], with the project's signs: roll > 0 right side down (moves right, -y), pitch > 0 nose down (moves forward),
yaw_rate > 0 counter-clockwise from above, vz > 0 climbs. The link alone converts to the drone's PCMD signs.
`hover=True` asks for the firmware's own hover (PCMD flag 0); the fractions are then ignored.
A command is only valid for `ttl_ms` after `t_sample_ns`; the link hovers when it runs out.
"""

from __future__ import annotations

from typing import Annotated

import msgspec

from schemas.base import Fraction, Message, doc, require_finite


class ControlCommand(Message, frozen=True, kw_only=True):
    """One flight command. Values outside [-1, 1] or non-finite are rejected at decode time."""

    hover: Annotated[bool, doc("True: firmware hover (PCMD flag 0); fractions ignored")] = True
    roll: Annotated[Fraction, doc("[-1,1] of euler_angle_max; > 0 right side down (moves right)")] = 0.0
    pitch: Annotated[Fraction, doc("[-1,1] of euler_angle_max; > 0 nose down (moves forward)")] = 0.0
    yaw_rate: Annotated[Fraction, doc("[-1,1] of control_yaw; > 0 counter-clockwise from above")] = 0.0
    vz: Annotated[Fraction, doc("[-1,1] of control_vz_max; > 0 climbs")] = 0.0
    ttl_ms: Annotated[int, msgspec.Meta(ge=0, le=1000, description="[ms] validity after t_sample_ns")] = 150
    source: Annotated[str, doc("who sent it: 'control', 'teleop', ...")] = "control"
    sequence: Annotated[int, msgspec.Meta(ge=0, description="sender's counter, +1 per command")] = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        require_finite("ControlCommand", self.roll, self.pitch, self.yaw_rate, self.vz)
        for name in ("roll", "pitch", "yaw_rate", "vz"):
            if not -1.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"ControlCommand.{name} must lie in [-1, 1], got {getattr(self, name)}")
