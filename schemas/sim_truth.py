"""`sim/truth`: the simulator's ground truth (evaluation and viewers only: no service may fly on it)."""

from __future__ import annotations

from typing import Annotated

from schemas.base import Message, doc
from schemas.geometry import Pose, Vec3


class SimTruth(Message, frozen=True, kw_only=True):
    """True body pose and velocity at `t_sample_ns` (body frame x fwd, y left, z up; world z up)."""

    T_world_body: Annotated[Pose, doc("[m] body pose in the world frame")] = Pose()
    v_world: Annotated[Vec3, doc("[m/s] velocity in the world frame")] = Vec3()
    omega_body: Annotated[Vec3, doc("[rad/s] angular velocity in the body frame")] = Vec3()
    sim_time_s: Annotated[float, doc("[s] simulation time")] = 0.0
    camera_exposure: Annotated[bool, doc("sampled at a front-camera exposure")] = False
