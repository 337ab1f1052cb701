"""`link/navdata`: one decoded AR.Drone navdata packet, in SI units and the project's frames.

Published by the link (and the mock link), read by fusion and viewers. The body frame is x forward, y left, z up
(the drone's native x forward, y right, z down is converted by the link). Angles in radians; yaw has no fixed zero
(the firmware's fused heading). `t_sample_ns` is the drone's navdata time mapped onto the bus clock.
"""

from __future__ import annotations

from typing import Annotated

from schemas.base import Message, doc, require_finite
from schemas.geometry import Vec3


class Navdata(Message, frozen=True, kw_only=True):
    """Decoded navdata (demo option always; raw sensors when the drone is in full mode)."""

    sequence: Annotated[int, doc("navdata packet sequence number (drone side, monotonic)")] = 0
    drone_time_s: Annotated[float | None, doc("[s] drone clock from the navdata time option, if present")] = None
    state_flags: Annotated[int, doc("raw ardrone_state word (bit names in services.link.navdata.ArdroneState)")] = 0
    ctrl_state: Annotated[int, doc("raw ctrl_state: major << 16 | minor")] = 0
    ctrl_state_name: Annotated[str, doc("ctrl_state major name, e.g. LANDED, HOVERING")] = ""
    flying: Annotated[bool, doc("state bit 0 FLY")] = False
    emergency: Annotated[bool, doc("state bit 31 EMERGENCY")] = False
    low_battery: Annotated[bool, doc("state bit 15 VBAT_LOW")] = False
    com_watchdog: Annotated[bool, doc("state bit 30: the drone wants AT*COMWDG")] = False
    battery_pct: Annotated[float, doc("[%] 0-100")] = 0.0
    roll: Annotated[float, doc("[rad] about body x forward; > 0 right side down")] = 0.0
    pitch: Annotated[float, doc("[rad] about body y left; > 0 nose down")] = 0.0
    yaw: Annotated[float, doc("[rad] about z up; > 0 counter-clockwise from above; arbitrary zero, may jump")] = 0.0
    altitude: Annotated[float, doc("[m] above the ground under the drone (ultrasound); 0 while landed")] = 0.0
    v_body: Annotated[Vec3, doc("[m/s] velocity in the body frame (x fwd, y left, z up), bottom-camera flow")] = Vec3()
    acc_body: Annotated[Vec3 | None, doc("[m/s^2] accelerometer, body frame (full mode only)")] = None
    gyro_body: Annotated[Vec3 | None, doc("[rad/s] gyroscope, body frame (full mode only)")] = None
    magneto_body: Annotated[Vec3 | None, doc("[raw counts] magnetometer, body frame (full mode only)")] = None
    pressure_pa: Annotated[float | None, doc("[Pa] barometer (full mode only)")] = None
    wind_speed: Annotated[float | None, doc("[m/s] firmware wind estimate (full mode only)")] = None
    wind_angle: Annotated[float | None, doc("[rad] firmware wind direction (full mode only)")] = None
    wifi_link_quality: Annotated[int | None, doc("firmware wifi link quality (full mode only)")] = None

    def __post_init__(self) -> None:
        super().__post_init__()
        require_finite("Navdata", self.battery_pct, self.roll, self.pitch, self.yaw, self.altitude)
