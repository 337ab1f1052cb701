"""Common base of every bus message: schema version and the two timestamps (DESIGN.md, "Messages").

Every message is a frozen msgspec Struct encoded as MessagePack. `t_sample_ns` is when the sensor measured (drone
clock mapped to the bus clock by the link), `t_pub_ns` when the message was published; both are bus-clock
nanoseconds (`time.time_ns()`, wall clock). Receipt time is never a sample time.

Subclasses set the class attribute `SCHEMA_VERSION`; a decoded message whose `schema_version` differs is rejected
(strict decoding), so a publisher on an older or newer schema is noticed instead of misread.
"""

from __future__ import annotations

import math
import time
from typing import Annotated, ClassVar

import msgspec


def doc(description: str) -> msgspec.Meta:
    """Field documentation (unit and frame) that also lands in the exported JSON Schema."""
    return msgspec.Meta(description=description)


TimeNs = Annotated[int, msgspec.Meta(ge=0, description="[ns] bus clock (time.time_ns(), wall clock)")]
Fraction = Annotated[float, msgspec.Meta(ge=-1.0, le=1.0)]


def now_ns() -> int:
    """The bus clock: wall-clock nanoseconds, so machines synced by NTP/PTP agree."""
    return time.time_ns()


class Message(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Base of every bus message. Not published itself."""

    SCHEMA_VERSION: ClassVar[int] = 1

    schema_version: Annotated[int, doc("message schema version; must equal the type's SCHEMA_VERSION")] = 1
    t_sample_ns: Annotated[int, doc("[ns] bus clock: when the data was measured (sensor/sample time)")] = 0
    t_pub_ns: Annotated[int, doc("[ns] bus clock: when the message was published")] = 0

    def __post_init__(self) -> None:
        # A type that bumps SCHEMA_VERSION also overrides the field's default to match.
        if self.schema_version != type(self).SCHEMA_VERSION:
            raise ValueError(
                f"{type(self).__name__} schema_version {self.schema_version} != supported {type(self).SCHEMA_VERSION}"
            )
        if self.t_sample_ns < 0 or self.t_pub_ns < 0:
            raise ValueError("timestamps must be >= 0 ns")


def require_finite(name: str, *values: float) -> None:
    """Raise ValueError unless every value is a finite float (used by message validators)."""
    for v in values:
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v!r}")


def require_len(name: str, values: list[float], n: int) -> None:
    """Raise ValueError unless `values` has exactly n finite entries."""
    if len(values) != n:
        raise ValueError(f"{name} must have {n} entries, got {len(values)}")
    require_finite(name, *values)
