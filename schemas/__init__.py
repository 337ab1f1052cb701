"""Typed bus messages of dronestab: one module per message type, the topic table and the codec.

SI units inside (m, s, rad, m/s); every message carries `schema_version`, `t_sample_ns` and `t_pub_ns`.
"""

from schemas.base import Message, now_ns
from schemas.codec import SchemaError, decode, encode
from schemas.control_command import ControlCommand
from schemas.control_status import ControlStatus
from schemas.fusion_state import FusionState
from schemas.geometry import Pose, Quat, StateVector, Vec3
from schemas.keyframe import KeyframeCandidate
from schemas.link_status import LinkStatus
from schemas.map_update import MapUpdate
from schemas.navdata import Navdata
from schemas.ops import OpsReply, OpsRequest
from schemas.point_stats import PointStats
from schemas.sim_truth import SimTruth
from schemas.video import VideoFrame
from schemas.vision_pose import VisionPose

__all__ = [
    "ControlCommand",
    "ControlStatus",
    "FusionState",
    "KeyframeCandidate",
    "LinkStatus",
    "MapUpdate",
    "Message",
    "Navdata",
    "OpsReply",
    "OpsRequest",
    "PointStats",
    "Pose",
    "Quat",
    "SchemaError",
    "SimTruth",
    "StateVector",
    "Vec3",
    "VideoFrame",
    "VisionPose",
    "decode",
    "encode",
    "now_ns",
]
