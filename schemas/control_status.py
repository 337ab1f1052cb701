"""`control/status`: the controller's mode, target and errors, and why it is hovering if it is."""

from __future__ import annotations

from typing import Annotated

from schemas.base import Message, doc
from schemas.geometry import StateVector


class ControlStatus(Message, frozen=True, kw_only=True):
    """Published with every control tick (or at least 10 Hz)."""

    mode: Annotated[str, doc("idle, hold, goto, land, init, ...")] = "idle"
    target: Annotated[StateVector | None, doc("target pose (x, y, z [m], yaw [rad]) in the world frame")] = None
    error_xy: Annotated[float, doc("[m] horizontal distance to the target")] = 0.0
    error_z: Annotated[float, doc("[m] target z - z")] = 0.0
    error_yaw: Annotated[float, doc("[rad] wrapped target yaw - yaw")] = 0.0
    hovering_reason: Annotated[
        str,
        doc(
            "why the firmware hover is commanded, or 'coasting on navdata (...)' while the hold law flies on "
            "control's own dead reckoning (fusion state stale; commands not hover); empty when flying on fusion"
        ),
    ] = ""
