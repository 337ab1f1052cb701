"""`dronestab ctl VERB`: one operator request over the bus, a clear reply, an exit code to match.

Verbs: takeoff, land, emergency, trim, calibrate_magneto (served by the link), init, keyframe (vision), hold,
goto X Y Z YAW (control), push DX DY, camera STATE and fault NAME ... (simulator only), status (a one-screen
summary read from the bus).
Exit codes: 0 the request succeeded, 1 it was refused or failed (the reply says why), 2 bad usage.
"""

from __future__ import annotations

import math
import time
from typing import TextIO

from schemas import ControlStatus, FusionState, LinkStatus, Navdata, OpsReply, OpsRequest, VisionPose

REQUEST_VERBS = ("takeoff", "land", "emergency", "trim", "calibrate_magneto", "init", "keyframe", "hold", "goto",
                 "push", "camera", "fault")  # fmt: skip
STATUS_WAIT_S = 1.5  # [s] how long `status` listens for the latest of each topic


def build_request(verb: str, words: list[str], timeout_s: float) -> OpsRequest:
    """The typed request for a verb and its arguments (numbers; `camera` takes a word); ValueError with a usage line
    if they do not fit."""
    if verb == "camera":
        if len(words) != 1 or words[0] not in ("normal", "covered", "frozen"):
            raise ValueError("usage: dronestab ctl camera normal|covered|frozen   (simulator only)")
        return OpsRequest(verb="camera", camera=words[0], timeout_s=timeout_s, requester="cli")  # type: ignore[arg-type]
    if verb == "fault":
        return fault_request(words, timeout_s)
    try:
        values = [float(v) for v in words]
    except ValueError:
        raise ValueError(f"arguments must be numbers, got {' '.join(words)}") from None
    if verb == "goto":
        if len(values) != 4:
            raise ValueError("usage: dronestab ctl goto X Y Z YAW   (metres in the world frame, yaw in degrees)")
        x, y, z, yaw_deg = values
        return OpsRequest(verb="goto", x=x, y=y, z=z, yaw=math.radians(yaw_deg), timeout_s=timeout_s,
                          requester="cli")  # fmt: skip
    if verb == "push":
        if len(values) != 2:
            raise ValueError("usage: dronestab ctl push DX DY   (metres, world frame; simulator only)")
        return OpsRequest(verb="push", dx=values[0], dy=values[1], timeout_s=timeout_s, requester="cli")
    if verb == "init" and len(values) == 1:
        return OpsRequest(verb="init", baseline_m=values[0], timeout_s=timeout_s, requester="cli")
    if values:
        raise ValueError(
            f"dronestab ctl {verb} takes no arguments" + (" (init: [BASELINE_M])" if verb == "init" else "")
        )
    return OpsRequest(verb=verb, timeout_s=timeout_s, requester="cli")  # type: ignore[arg-type]


FAULT_USAGE = (
    "usage: dronestab ctl fault NAME DURATION_S [VALUE]   (simulator only; VALUE: the probability of navdata-loss "
    "and video-corrupt, the rate in Hz of garbage-navdata and garbage-video) | dronestab ctl fault battery PCT"
)


def fault_request(words: list[str], timeout_s: float) -> OpsRequest:
    """`ctl fault NAME DURATION_S [VALUE]` / `ctl fault battery PCT` as an ops/fault request (ValueError: usage)."""
    from services.sim.faults import FAULTS, WIRE_FAULTS

    if not words or words[0] not in FAULTS:
        raise ValueError(f"{FAULT_USAGE}; faults: {', '.join(FAULTS)}")
    name, rest = words[0], words[1:]
    try:
        numbers = [float(v) for v in rest]
    except ValueError:
        raise ValueError(f"fault {name}: arguments must be numbers, got {' '.join(rest)}") from None
    if name == "battery":
        if len(numbers) != 1:
            raise ValueError(FAULT_USAGE)
        return OpsRequest(verb="fault", fault=name, battery_pct=numbers[0], timeout_s=timeout_s, requester="cli")
    if name in WIRE_FAULTS and not 1 <= len(numbers) <= 2:
        raise ValueError(FAULT_USAGE)
    value = numbers[1] if len(numbers) == 2 else None
    draws = name in ("navdata-loss", "video-corrupt")
    return OpsRequest(
        verb="fault",
        fault=name,
        duration_s=numbers[0],
        probability=value if draws else None,
        rate_hz=value if name.startswith("garbage-") else None,
        timeout_s=timeout_s,
        requester="cli",
    )


def send(bus: object, verb: str, values: list[str], timeout_s: float, out: TextIO) -> int:
    from dronestab.bus import Bus

    assert isinstance(bus, Bus)
    req = build_request(verb, values, timeout_s)
    if not bus.alive_services(timeout_s=1.0) - {bus.service}:
        out.write(f"{verb}: FAILED: no dronestab service is alive for drone {bus.drone_id!r} on the bus\n")
        return 1
    reply: OpsReply = bus.request(verb, req, timeout_s=timeout_s + 1.0)
    out.write(f"{verb}: {'ok' if reply.ok else 'FAILED'}: {reply.message} ({reply.elapsed_s:.2f} s)\n")
    return 0 if reply.ok else 1


def status(bus: object, out: TextIO, wait_s: float = STATUS_WAIT_S) -> int:
    """Print link state, battery, ctrl_state, tracking quality, filter state and control mode."""
    from dronestab.bus import Bus

    assert isinstance(bus, Bus)
    link = bus.subscribe_latest("link/status", LinkStatus)
    nav = bus.subscribe_latest("link/navdata", Navdata)
    pose = bus.subscribe_latest("vision/pose", VisionPose)
    fusion = bus.subscribe_latest("fusion/state", FusionState)
    ctrl = bus.subscribe_latest("control/status", ControlStatus)
    alive = sorted(bus.alive_services(timeout_s=1.0) - {bus.service})
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline and (link.get() is None or nav.get() is None):
        link.wait_newer(link.count, timeout=0.1)
    lines = [f"drone {bus.drone_id}   services alive: {', '.join(alive) or 'none'}"]
    ls = link.get()
    if ls is None:
        lines.append("link      : no link/status on the bus")
    else:
        state = "connected" if ls.connected else "NOT connected"
        lines.append(
            f"link      : {state} to {ls.drone_address}, navdata {ls.navdata_mode} {ls.navdata_rate_hz:.0f} Hz, "
            f"video {ls.video_fps:.0f} fps, bad {ls.navdata_bad}, hover fallbacks {ls.hover_fallbacks}"
            + (f", last error: {ls.last_error}" if ls.last_error else "")
        )
    nd = nav.get()
    if nd is None:
        lines.append("drone     : no navdata")
    else:
        flags = [n for n, on in (("EMERGENCY", nd.emergency), ("LOW BATTERY", nd.low_battery)) if on]
        lines.append(
            f"drone     : {nd.ctrl_state_name}, battery {nd.battery_pct:.0f} %, altitude {nd.altitude:.2f} m, "
            f"roll {math.degrees(nd.roll):+.1f}° pitch {math.degrees(nd.pitch):+.1f}° yaw {math.degrees(nd.yaw):+.1f}°"
            + (f"  [{' '.join(flags)}]" if flags else "")
        )
    vp = pose.get()
    if vp is None:
        lines.append("tracking  : no vision/pose")
    else:
        lines.append(f"tracking  : {vp.quality} ({vp.inliers}/{vp.attempted} points), map scale {vp.scale_status}")
    fs = fusion.get()
    if fs is None:
        lines.append("filter    : no fusion/state")
    else:
        s = fs.state
        lines.append(
            f"filter    : x {s.x:+.3f} y {s.y:+.3f} z {s.z:+.3f} m, yaw {math.degrees(s.yaw):+.1f}°, "
            f"vision {'lost' if fs.vision_lost else 'used'}"
        )
    cs = ctrl.get()
    if cs is None:
        lines.append("control   : no control/status")
    else:
        reason = f", hovering: {cs.hovering_reason}" if cs.hovering_reason else ""
        lines.append(f"control   : mode {cs.mode}, error {cs.error_xy:.3f} m{reason}")
    out.write("\n".join(lines) + "\n")
    return 0 if ls is not None and ls.connected else 1
