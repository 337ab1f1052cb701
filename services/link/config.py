"""Every tunable of the link service in one place, with unit, range and default (validated on construction)."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass, field
from typing import Literal

from dronestab.tunables import check_tunables, tunable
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


@dataclass(frozen=True)
class LinkConfig:
    """Tunables of `dronestab link`. Units in the names; `tunable(default, unit, low, high)` ranges checked first in
    __post_init__ (dronestab/tunables.py), then the rules of the address, modes and drone settings."""

    drone_address: str = "192.168.1.1"  # IPv4 of the drone (its own WiFi AP) or of a simulator on 127.0.0.N
    navdata_port: int = tunable(5554, "-", 1, 65535)  # UDP, drone -> client
    at_port: int = tunable(5556, "-", 1, 65535)  # UDP, client -> drone
    video_port: int = tunable(5555, "-", 1, 65535)  # TCP, PaVE/H.264
    video_enabled: bool = True
    navdata_mode: Literal["demo", "full"] = "demo"  # demo ~15 Hz, full ~200 Hz with raw sensors
    # bit mask of the option tags requested in demo mode
    navdata_options: int = tunable(DEFAULT_DEMO_OPTIONS, "-", 0, 0xFFFFFFFF)
    drone_config: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_DRONE_CONFIG))
    # Multi-configuration mode (SDK 2): (session, profile, application) ids, 8 hex digits each, sent as
    # AT*CONFIG_IDS before every CONFIG. None: single-configuration mode, as node-ar-drone and pyardrone use.
    config_ids: tuple[str, str, str] | None = None
    send_rate_hz: float = tunable(30.0, "Hz", 10, 100)  # AT sender loop (the SDK: 50 Hz, tum_ardrone: >= 9 Hz)
    command_timeout_ms: float = tunable(150.0, "ms", 20, 1000)  # an older control/command becomes hover (PCMD flag 0)
    navdata_retrigger_s: float = tunable(1.0, "s", 0.1, 10)  # resend the navdata trigger after this much silence
    config_ack_timeout_s: float = tunable(1.0, "s", 0.1, 10)  # resend a CONFIG whose ack (state bit 6) did not come
    video_reconnect_s: float = tunable(0.5, "s", 0.05, 10)  # wait between video reconnect attempts
    status_period_s: float = tunable(1.0, "s", 0.1, 10)  # link/status period
    # the least drone->host navdata latency of the clock-offset model (the one-way delay cannot be
    # observed, only bounded): the paper's ~60 ms WiFi latency, which the simulator reproduces.
    navdata_min_latency_ms: float = tunable(60.0, "ms", 0, 200)
    video_capture_latency_ms: float = tunable(0.0, "ms", 0, 500)  # PaVE timestamp to exposure (0: stamp = exposure)
    clock_window_s: float = tunable(10.0, "s", 1, 600)  # window of the running min-offset clock estimate
    takeoff_timeout_s: float = tunable(10.0, "s", 1, 60)  # ops/takeoff fails if not HOVERING/FLYING by then
    land_timeout_s: float = tunable(15.0, "s", 1, 60)  # ops/land fails if not LANDED by then
    # sender ticks with the REF emergency bit (the firmware acts on the 0->1 edge)
    emergency_ticks: int = tunable(5, "ticks", 1, 100)
    takeoff_min_battery_pct: float = tunable(20.0, "%", 0, 100)  # ops/takeoff refused below this
    # a navdata sequence this far below the last one is a drone reset
    stale_sequence_window: int = tunable(1000, "packets", 1, 1 << 30)

    def __post_init__(self) -> None:
        check_tunables(self, LinkConfigError, "link")
        try:
            ipaddress.IPv4Address(self.drone_address)
        except ValueError as exc:
            raise LinkConfigError(f"link.drone_address {self.drone_address!r} is not an IPv4 address") from exc
        if self.navdata_mode not in ("demo", "full"):
            raise LinkConfigError(f"link.navdata_mode must be demo or full, got {self.navdata_mode!r}")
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
