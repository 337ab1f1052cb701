"""`fusion/state`: the EKF's filtered state at its time plus the state predicted to now + horizon.

`t_sample_ns` is the filtered state's time; `t_predicted_ns` that of `predicted` (now + the prediction horizon,
0.2 s by default, the paper's value). Covariance is 10x10 row-major in StateVector order.

`disturbance_x/y` are the filter's estimated horizontal disturbance acceleration (turbulence, wind, trim error: the
part of the acceleration its model of the commands does not explain), world frame, predicted to `t_predicted_ns`,
with their variances: the controller may cancel it with a tilt (feed-forward). Optional (0 when absent: messages
without them still decode; variance 0 with mean 0 means "no estimate").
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

    def __post_init__(self) -> None:
        super().__post_init__()
        require_len("FusionState.covariance", self.covariance, STATE_DIM * STATE_DIM)
        require_finite(
            "FusionState.disturbance",
            self.disturbance_x,
            self.disturbance_y,
            self.disturbance_var_x,
            self.disturbance_var_y,
        )
