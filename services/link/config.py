"""Every tunable of the link service in one place, with unit, range and default (validated on construction)."""

from __future__ import annotations

import ipaddress
import math
from dataclasses import dataclass, field
from typing import Literal

from services.link.at import AtEncoder
from services.link.errors import AtEncodeError
from services.link.navdata import OptionTag

# Navdata options the link asks for in demo mode: the demo block plus the drone clock, so every packet carries a
# sample time (the firmware default, DEMO | VISION_DETECT, carries no clock).
DEFAULT_DEMO_OPTIONS = (1 << OptionTag.DEMO) | (1 << OptionTag.TIME) | (1 << OptionTag.VISION_DETECT)

# Drone configuration written at connection (AR.Drone 2 indoor defaults, see the protocol reference). The control
# service's command fractions are scaled by these on the drone; the fusion model reads the same values.
DEFAULT_DRONE_CONFIG: dict[str, str] = {
    "control:euler_angle_max": "0.20943951",  # [rad] 12 deg
    "control:control_vz_max": "700",  # [mm/s]
    "control:control_yaw": "1.74532925",  # [rad/s] 100 deg/s
    "control:altitude_max": "3000",  # [mm]
    "video:video_codec": "129",  # H264_360P_CODEC (0x81), 30 fps
    "video:video_channel": "0",  # front camera
}


class LinkConfigError(ValueError):
    """A link tunable is outside its documented range."""


def _check(name: str, value: float, low: float, high: float, unit: str, integer: bool = False) -> None:
    kind = int if integer else int | float
    if isinstance(value, bool) or not isinstance(value, kind):
        raise LinkConfigError(f"link.{name} = {value!r} must be {'an integer' if integer else 'a number'} {unit}")
    if not (math.isfinite(value) and low <= value <= high):
        raise LinkConfigError(f"link.{name} = {value!r} {unit} is outside [{low}, {high}] {unit}")


@dataclass(frozen=True)
class LinkConfig:
    """Tunables of `dronestab link`. Units in the names; ranges enforced in __post_init__."""

    drone_address: str = "192.168.1.1"  # IPv4 of the drone (its own WiFi AP) or of a simulator on 127.0.0.N
    navdata_port: int = 5554  # UDP, drone -> client
    at_port: int = 5556  # UDP, client -> drone
    video_port: int = 5555  # TCP, PaVE/H.264
    video_enabled: bool = True
    navdata_mode: Literal["demo", "full"] = "demo"  # demo ~15 Hz, full ~200 Hz with raw sensors
    navdata_options: int = DEFAULT_DEMO_OPTIONS  # bit mask of option tags requested in demo mode
    drone_config: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_DRONE_CONFIG))
    # Multi-configuration mode (SDK 2): (session, profile, application) ids, 8 hex digits each, sent as
    # AT*CONFIG_IDS before every CONFIG. None: single-configuration mode, as node-ar-drone and pyardrone use.
    config_ids: tuple[str, str, str] | None = None
    send_rate_hz: float = 30.0  # [Hz] 10-100: AT sender loop (the SDK: 50 Hz, tum_ardrone: >= 9 Hz)
    command_timeout_ms: float = 150.0  # [ms] 20-1000: an older control/command becomes hover (PCMD flag 0)
    navdata_retrigger_s: float = 1.0  # [s] 0.1-10: resend the navdata trigger after this much silence
    config_ack_timeout_s: float = 1.0  # [s] 0.1-10: resend a CONFIG whose ack (state bit 6) did not come
    video_reconnect_s: float = 0.5  # [s] 0.05-10: wait between video reconnect attempts
    status_period_s: float = 1.0  # [s] 0.1-10: link/status period
    # [ms] 0-200: the least drone->host navdata latency of the clock-offset model (the one-way delay cannot be
    # observed, only bounded): the paper's ~60 ms WiFi latency, which the simulator reproduces.
    navdata_min_latency_ms: float = 60.0
    video_capture_latency_ms: float = 0.0  # [ms] 0-500: PaVE timestamp to exposure (0: stamp = exposure)
    clock_window_s: float = 10.0  # [s] 1-600: window of the running min-offset clock estimate
    takeoff_timeout_s: float = 10.0  # [s] 1-60: ops/takeoff fails if not HOVERING/FLYING by then
    land_timeout_s: float = 15.0  # [s] 1-60: ops/land fails if not LANDED by then
    emergency_ticks: int = 5  # sender ticks with the REF emergency bit (the firmware acts on the 0->1 edge)
    takeoff_min_battery_pct: float = 20.0  # [%] 0-100: ops/takeoff refused below this
    stale_sequence_window: int = 1000  # packets: a sequence this far below the last one is a drone reset

    def __post_init__(self) -> None:
        try:
            ipaddress.IPv4Address(self.drone_address)
        except ValueError as exc:
            raise LinkConfigError(f"link.drone_address {self.drone_address!r} is not an IPv4 address") from exc
        for name in ("navdata_port", "at_port", "video_port"):
            _check(name, getattr(self, name), 1, 65535, "", integer=True)
        if self.navdata_mode not in ("demo", "full"):
            raise LinkConfigError(f"link.navdata_mode must be demo or full, got {self.navdata_mode!r}")
        _check("navdata_options", self.navdata_options, 0, 0xFFFFFFFF, "", integer=True)
        _check("send_rate_hz", self.send_rate_hz, 10, 100, "Hz")
        _check("command_timeout_ms", self.command_timeout_ms, 20, 1000, "ms")
        _check("navdata_retrigger_s", self.navdata_retrigger_s, 0.1, 10, "s")
        _check("config_ack_timeout_s", self.config_ack_timeout_s, 0.1, 10, "s")
        _check("video_reconnect_s", self.video_reconnect_s, 0.05, 10, "s")
        _check("status_period_s", self.status_period_s, 0.1, 10, "s")
        _check("navdata_min_latency_ms", self.navdata_min_latency_ms, 0, 200, "ms")
        _check("video_capture_latency_ms", self.video_capture_latency_ms, 0, 500, "ms")
        _check("clock_window_s", self.clock_window_s, 1, 600, "s")
        _check("takeoff_timeout_s", self.takeoff_timeout_s, 1, 60, "s")
        _check("land_timeout_s", self.land_timeout_s, 1, 60, "s")
        _check("emergency_ticks", self.emergency_ticks, 1, 100, "ticks", integer=True)
        _check("takeoff_min_battery_pct", self.takeoff_min_battery_pct, 0, 100, "%")
        _check("stale_sequence_window", self.stale_sequence_window, 1, 1 << 30, "packets", integer=True)
        if self.config_ids is not None and (
            len(self.config_ids) != 3
            or not all(len(i) == 8 and all(c in "0123456789abcdefABCDEF" for c in i) for i in self.config_ids)
        ):
            raise LinkConfigError(f"link.config_ids {self.config_ids!r} must be three 8-hex-digit ids")
        for key in ("general:navdata_demo", "general:navdata_options"):
            if key in self.drone_config:
                raise LinkConfigError(f"link.drone_config must not set {key}: use navdata_mode / navdata_options")
        for key, value in self.drone_config.items():
            # Exactly the encoder's rules (str, printable ASCII without '"', "section:key"): an entry it refuses
            # would make every sender tick raise and the link crash-loop.
            try:
                AtEncoder().config(key, value)
            except AtEncodeError as exc:
                raise LinkConfigError(
                    f"link.drone_config entry {key!r}={value!r} is not a valid drone setting: {exc}"
                ) from exc

    @property
    def is_loopback(self) -> bool:
        return ipaddress.IPv4Address(self.drone_address).is_loopback
