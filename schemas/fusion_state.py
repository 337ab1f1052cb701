"""`fusion/state`: the EKF's filtered state at its time plus the state predicted to now + horizon.

`t_sample_ns` is the filtered state's time; `t_predicted_ns` that of `predicted` (now + the prediction horizon,
0.2 s by default, the paper's value). Covariance is 10x10 row-major in StateVector order.
"""

from __future__ import annotations

from typing import Annotated

import msgspec

from schemas.base import Message, doc, require_len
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

    def __post_init__(self) -> None:
        super().__post_init__()
        require_len("FusionState.covariance", self.covariance, STATE_DIM * STATE_DIM)
