"""`ops/<verb>`: operator requests (Zenoh queries) and their replies.

Each verb has its own key (`ops/takeoff`, `ops/land`, ...) served by a queryable of the service that owns it (the
link for takeoff/land/emergency/trim/calibrate_magneto). Replies say success only once the drone shows the change.
"""

from __future__ import annotations

from typing import Annotated, Literal

from schemas.base import Message, doc

OpsVerb = Literal[
    "takeoff",
    "land",
    "emergency",
    "trim",
    "calibrate_magneto",
    "init",
    "keyframe",
    "hold",
    "goto",
    "push",
    "camera",
    "status",
    "fault",
]


class OpsRequest(Message, frozen=True, kw_only=True):
    """A request; the verb must match the key it is sent on."""

    verb: Annotated[OpsVerb, doc("what to do")] = "status"
    x: Annotated[float | None, doc("[m] goto target, world frame")] = None
    y: Annotated[float | None, doc("[m] goto target, world frame")] = None
    z: Annotated[float | None, doc("[m] goto target, world frame")] = None
    yaw: Annotated[float | None, doc("[rad] goto target")] = None
    dx: Annotated[float | None, doc("[m] push displacement (simulator)")] = None
    dy: Annotated[float | None, doc("[m] push displacement (simulator)")] = None
    baseline_m: Annotated[
        float | None, doc("[m] init: the sideways baseline to fly (default: the control's InitConfig)")
    ] = None
    camera: Annotated[
        Literal["normal", "covered", "frozen"] | None, doc("camera fault to simulate (simulator only)")
    ] = None
    fault: Annotated[str | None, doc("fault to inject (simulator only): navdata-loss, wifi-cut, ...")] = None
    duration_s: Annotated[float | None, doc("[s] how long the injected fault lasts (simulator)")] = None
    probability: Annotated[float | None, doc("[0, 1] per packet or record, for the faults that draw (simulator)")] = (
        None
    )
    rate_hz: Annotated[float | None, doc("[1/s] garbage datagrams or chunks per second (simulator)")] = None
    battery_pct: Annotated[float | None, doc("[%] battery charge to set (simulator fault 'battery')")] = None
    restart: Annotated[
        bool, doc("keyframe: drop an unfinished map initialisation and take its first keyframe again")
    ] = False
    timeout_s: Annotated[float, doc("[s] how long the service may take before replying with an error")] = 10.0
    requester: Annotated[str, doc("who asks (cli, teleop, supervisor)")] = ""


class OpsReply(Message, frozen=True, kw_only=True):
    """Success, or a clear reason why not."""

    verb: Annotated[OpsVerb, doc("the request's verb")] = "status"
    ok: Annotated[bool, doc("the change happened (e.g. ctrl_state HOVERING after takeoff)")] = False
    message: Annotated[str, doc("human-readable outcome or reason for failure")] = ""
    elapsed_s: Annotated[float, doc("[s] time from request to reply")] = 0.0
