"""Key expressions of the bus (DESIGN.md table) and the message type carried on each.

Every key lives under `dronestab/<drone_id>/`. `TOPICS` maps the relative key to its type, so subscribers decode
strictly and `bus list`/`schemas export` know every message.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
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
LINK_GOP: Final = "link/gop"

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

# Data queries (`Bus.serve_query` / `Bus.query`): a state a late joiner asks for once, answered with one message per
# reply, in order. `link/gop`: the video's access units since the last IDR (services/link/gop.py).
QUERIES: Final[dict[str, type[Message]]] = {LINK_GOP: VideoFrame}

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


def alive_since_key(drone_id: str, service: str, started_ns: int, host: str, pid: int) -> str:
    """Key of a service's second liveliness token, `alive/<service>/<started_ns>/<host>/<pid>`: when and where it
    started (a token has no payload; `alive` reads them, `alive/*` queries do not match them)."""
    return key(drone_id, f"alive/{service}/{started_ns}/{_CHUNK_BAD.sub('_', host) or '_'}/{pid}")


@dataclass(frozen=True)
class ServiceStart:
    """A service's start, read back from its alive-since key."""

    service: str
    started_ns: int  # [ns] bus clock (wall time)
    host: str
    pid: int


def parse_alive_since_key(drone_id: str, full_key: str) -> ServiceStart | None:
    """The start an alive-since key describes, or None if the key is not one."""
    head = key(drone_id, "alive/")
    parts = full_key[len(head) :].split("/") if full_key.startswith(head) else []
    if len(parts) != 4 or not parts[1].isdigit() or not parts[3].isdigit():
        return None
    return ServiceStart(parts[0], int(parts[1]), parts[2], int(parts[3]))


# The publisher graph (what rmw_zenoh does for ROS 2, simplified): every typed publisher holds a liveliness token
# `dronestab/<id>/graph/<service>/<host>/<pid>/<Type>/<topic>`, so `bus list` names who publishes a key, on which
# host and with which type, from the bus itself; the token vanishes with the publisher's session (lease).
GRAPH: Final = "graph"
_CHUNK_BAD = re.compile(r"[^A-Za-z0-9_.-]")


@dataclass(frozen=True)
class PublisherToken:
    """One declared publisher, read back from its graph key."""

    service: str
    host: str
    pid: int
    type_name: str
    topic: str  # relative key, e.g. link/navdata


def graph_key(drone_id: str, service: str, host: str, pid: int, type_name: str, topic: str) -> str:
    """Key of the liveliness token of one publisher (the host name made a valid key chunk)."""
    return key(drone_id, f"{GRAPH}/{service}/{_CHUNK_BAD.sub('_', host) or '_'}/{pid}/{type_name}/{topic}")


def graph_query(drone_id: str) -> str:
    """Key expression matching every publisher token of one drone."""
    return key(drone_id, f"{GRAPH}/**")


def parse_graph_key(drone_id: str, full_key: str) -> PublisherToken | None:
    """The publisher a graph key describes, or None if the key is not one (wrong drone, too few chunks)."""
    head = key(drone_id, f"{GRAPH}/")
    if not full_key.startswith(head):
        return None
    parts = full_key[len(head) :].split("/")
    if len(parts) < 5 or not parts[2].isdigit():
        return None
    service, host, pid, type_name = parts[:4]
    return PublisherToken(service, host, int(pid), type_name, "/".join(parts[4:]))
