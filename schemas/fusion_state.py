"""`fusion/state`: the EKF's filtered state at its time plus the state predicted to now + horizon.

`t_sample_ns` is the filtered state's time; `t_predicted_ns` that of `predicted` (now + the prediction horizon,
0.2 s by default, the paper's value). Covariance is 10x10 row-major in StateVector order.

`disturbance_x/y` are the filter's estimated horizontal disturbance acceleration (turbulence, wind, trim error: the
part of the acceleration its model of the commands does not explain), world frame, predicted to `t_predicted_ns`,
with their variances: the controller may cancel it with a tilt (feed-forward). With the fusion's wind states it is
the external force per mass on a drone at zero ground speed: the fast disturbance d plus the wind's drag c_drag·w
(services/fusion/core.py `_disturbance`), the variance that of the sum. Optional (0 when absent: messages
without them still decode; variance 0 with mean 0 means "no estimate").

`nav_velocity_bias_x/y` are the filter's navdata velocity bias states (bx, by: what navdata's vx, vy read above the
true velocity, heading frame) at `t_sample_ns`: the controller's dead reckoning through a fusion outage subtracts
them (services/control/coast.py). Optional in the same way (0: no estimate).

`T_map_cam`/`v_map_cam` are the filtered state expressed in the visual map the filter is aligned to (map
`map_reset_counter`): the camera's pose in map units at `t_sample_ns` and its velocity — the tracker's pose prior
(issue: "pose prior at the frame's sample time from the fusion prediction"). Empty before a map is aligned.
"""

from __future__ import annotations

from typing import Annotated

import msgspec

from schemas.base import Message, doc, require_finite, require_len
from schemas.geometry import STATE_DIM, StateVector


class FusionState(Message, frozen=True, kw_only=True):
    """Fused drone state in the world frame (z up)."""

    state: Annotated[StateVector, doc("filtered state at t_sample_ns")] = StateVector()
    predicted: Annotated[StateVector, doc("state predicted to t_predicted_ns")] = StateVector()
    t_predicted_ns: Annotated[int, msgspec.Meta(ge=0, description="[ns] bus clock time of `predicted`")] = 0
    covariance: Annotated[list[float], doc("10x10 row-major, StateVector order, SI units")] = msgspec.field(
        default_factory=lambda: [0.0] * (STATE_DIM * STATE_DIM)
    )
    vision_used: Annotated[bool, doc("a visual pose was fused within the vision timeout")] = False
    vision_lost: Annotated[bool, doc("running on navdata alone")] = True
    map_scale: Annotated[float, doc("[m per map unit] estimated visual map scale")] = 1.0
    yaw_offset: Annotated[float, doc("[rad] estimated navdata yaw - world yaw")] = 0.0
    reset_counter: Annotated[int, msgspec.Meta(ge=0, description="+1 whenever the state jumps (reset)")] = 0
    disturbance_x: Annotated[
        float, doc("[m/s²] estimated horizontal disturbance acceleration, world x, at t_predicted_ns (0: none)")
    ] = 0.0
    disturbance_y: Annotated[
        float, doc("[m/s²] estimated horizontal disturbance acceleration, world y, at t_predicted_ns (0: none)")
    ] = 0.0
    disturbance_var_x: Annotated[
        float, msgspec.Meta(ge=0, description="[m²/s⁴] variance of disturbance_x (0 with no estimate)")
    ] = 0.0
    disturbance_var_y: Annotated[
        float, msgspec.Meta(ge=0, description="[m²/s⁴] variance of disturbance_y (0 with no estimate)")
    ] = 0.0

    nav_velocity_bias_x: Annotated[
        float, doc("[m/s] estimated navdata velocity bias, heading frame x, at t_sample_ns (0: none)")
    ] = 0.0
    nav_velocity_bias_y: Annotated[
        float, doc("[m/s] estimated navdata velocity bias, heading frame y, at t_sample_ns (0: none)")
    ] = 0.0

    vision_refused: Annotated[
        bool, doc("the filter refuses the current visual map: its motion disagrees with navdata's")
    ] = False
    map_reset_counter: Annotated[
        int, msgspec.Meta(ge=-1, description="the vision/pose reset_counter T_map_cam refers to (-1: no map)")
    ] = -1
    T_map_cam: Annotated[
        list[float], doc("camera pose in the visual map at t_sample_ns, 4x4 row-major, map units (empty: no map)")
    ] = msgspec.field(default_factory=list)
    v_map_cam: Annotated[
        list[float], doc("[map units/s] camera velocity in the visual map at t_sample_ns (empty: no map)")
    ] = msgspec.field(default_factory=list)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.T_map_cam:
            require_len("FusionState.T_map_cam", self.T_map_cam, 16)
        if self.v_map_cam:
            require_len("FusionState.v_map_cam", self.v_map_cam, 3)
        require_len("FusionState.covariance", self.covariance, STATE_DIM * STATE_DIM)
        require_finite(
            "FusionState.disturbance",
            self.disturbance_x,
            self.disturbance_y,
            self.disturbance_var_x,
            self.disturbance_var_y,
            self.nav_velocity_bias_x,
            self.nav_velocity_bias_y,
        )
