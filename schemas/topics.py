"""Key expressions of the bus (DESIGN.md table) and the message type carried on each.

Every key lives under `dronestab/<drone_id>/`. `TOPICS` maps the relative key to its type, so subscribers decode
strictly and `bus list`/`schemas export` know every message.
"""

from __future__ import annotations

import re
from typing import Final, get_args

from schemas.base import Message
from schemas.control_command import ControlCommand
from schemas.control_status import ControlStatus
from schemas.fusion_state import FusionState
from schemas.keyframe import KeyframeCandidate
from schemas.link_status import LinkStatus
from schemas.map_update import MapUpdate
from schemas.navdata import Navdata
from schemas.ops import OpsReply, OpsRequest, OpsVerb
from schemas.point_stats import PointStats
from schemas.sim_truth import SimTruth
from schemas.video import VideoFrame
from schemas.vision_pose import VisionPose

PREFIX: Final = "dronestab"
DEFAULT_DRONE_ID: Final = "ardrone"

LINK_NAVDATA: Final = "link/navdata"
LINK_VIDEO: Final = "link/video"
LINK_STATUS: Final = "link/status"
VISION_POSE: Final = "vision/pose"
VISION_KEYFRAME: Final = "vision/keyframe"
VISION_MAP: Final = "vision/map"
VISION_STATS: Final = "vision/stats"
FUSION_STATE: Final = "fusion/state"
CONTROL_COMMAND: Final = "control/command"
CONTROL_STATUS: Final = "control/status"
SIM_TRUTH: Final = "sim/truth"

TOPICS: Final[dict[str, type[Message]]] = {
    LINK_NAVDATA: Navdata,
    LINK_VIDEO: VideoFrame,
    LINK_STATUS: LinkStatus,
    VISION_POSE: VisionPose,
    VISION_KEYFRAME: KeyframeCandidate,
    VISION_MAP: MapUpdate,
    VISION_STATS: PointStats,
    FUSION_STATE: FusionState,
    CONTROL_COMMAND: ControlCommand,
    CONTROL_STATUS: ControlStatus,
    SIM_TRUTH: SimTruth,
}

OPS_VERBS: Final[tuple[OpsVerb, ...]] = get_args(OpsVerb)  # the verbs of `ops/<verb>`, in order

ALL_MESSAGE_TYPES: Final[tuple[type[Message], ...]] = (*TOPICS.values(), OpsRequest, OpsReply)

_DRONE_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def validate_drone_id(drone_id: str) -> str:
    """Return drone_id if it is a valid key chunk (letters, digits, '_' and '-'), else raise ValueError."""
    if not _DRONE_ID.match(drone_id):
        raise ValueError(f"drone id {drone_id!r} must be 1-64 of [A-Za-z0-9_-]")
    return drone_id


def key(drone_id: str, topic: str) -> str:
    """Full key expression for a topic of one drone, e.g. key('ardrone', 'link/navdata')."""
    return f"{PREFIX}/{validate_drone_id(drone_id)}/{topic}"


def ops_key(drone_id: str, verb: str) -> str:
    """Key of an operator request queryable."""
    if verb not in OPS_VERBS:
        raise ValueError(f"unknown ops verb {verb!r}; known: {', '.join(OPS_VERBS)}")
    return key(drone_id, f"ops/{verb}")


def alive_key(drone_id: str, service: str) -> str:
    """Key of a service's liveliness token."""
    return key(drone_id, f"alive/{service}")
