"""A scripted fake AR.Drone 2 on real sockets: the drone side of the wire protocol, for tests and demos.

Role: tests (and `python -m services.link.fakedrone`) point a client — the link service, pyardrone, a raw
socket test client — at it and assert on exactly what the client sent (`received`, `commands`, `config`, ...).
It is **not** the physics simulator: attitude, altitude and velocity are settable attributes, the flight states
follow a timed script, and nothing moves. `FakeDrone` is a thin composition of the two halves the simulator
shares: `services.sim.wire.DroneWireServer` (every protocol detail — navdata bootstrap / demo / full with the
SDK 2.0.1 option sizes, checksum, monotonic sequence, the COMMAND ack bit, AT sequence rules, the PaVE/H.264
stream, the 5559 config dump, FTP, the fault hooks and the test records) and `services.sim.scripted.ScriptedModel`
(the take-off / land / emergency / lost-communication script and the settable telemetry). Every attribute and
method of either that a test uses is forwarded, so `drone.battery_percent = 15` sets the model's and
`drone.received` is the server's list. The network is perfect here (no simulated latency or loss).

Threads: those of `DroneWireServer` (named `fakedrone-navdata`, `-at`, `-video`, `-tcp`), started by `start()`
and joined by `stop()`; see its module docstring for the lock and the record lists.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from collections.abc import Sequence
from types import TracebackType
from typing import Any, Final, Generic, TypeVar, overload

from services.link import at, pave
from services.link.navdata import ArdroneState, CtrlStateMajor
from services.sim.pattern import MovingPattern, VideoSource, draw_frame_code, read_frame_code
from services.sim.scripted import LAND_S, LOST_COM_LAND_S, LOST_COM_S, TAKEOFF_S, ScriptedModel
from services.sim.wire import (
    AT_PORT,
    BOOTSTRAP_RATE_HZ,
    CONTROL_PORT,
    DEFAULT_ADDRESS,
    DEFAULT_NAVDATA_OPTIONS,
    DEMO_RATE_HZ,
    DRONE_CLOCK_START_S,
    FTP_PORT,
    FULL_RATE_HZ,
    NAVDATA_PORT,
    VIDEO_BIT_RATE_BPS,
    VIDEO_FPS,
    VIDEO_PORT,
    DroneWireServer,
    NavdataMode,
    Pcmd,
    VideoStats,
)

logger = logging.getLogger(__name__)

THREAD_PREFIX: Final = "fakedrone"

T = TypeVar("T")


class _Forward(Generic[T]):
    """An attribute of FakeDrone that is the same-named attribute of its `server` or `model` (read and write)."""

    def __init__(self, target: str) -> None:
        self._target = target
        self._name = ""

    def __set_name__(self, owner: type, name: str) -> None:
        self._name = name

    @overload
    def __get__(self, obj: None, objtype: type | None = None) -> _Forward[T]: ...
    @overload
    def __get__(self, obj: object, objtype: type | None = None) -> T: ...
    def __get__(self, obj: object | None, objtype: type | None = None) -> Any:
        if obj is None:
            return self
        return getattr(getattr(obj, self._target), self._name)

    def __set__(self, obj: object, value: T) -> None:
        setattr(getattr(obj, self._target), self._name, value)


class FakeDrone:
    """A deterministic, protocol-faithful AR.Drone 2 endpoint on real sockets. See the module docstring.

    Ports given as 0 are picked by the OS at `start()`; the attributes `navdata_port`, `at_port`, `video_port`,
    `control_port`, `ftp_port` then hold the bound ports. `control_port` / `ftp_port` None (the default): the
    standard 5559 / 5551 when `navdata_port` is the standard 5554, else free ports, so a fake drone on free
    ports never takes a standard one. Use as a context manager or call `start()` / `stop()`.
    """

    # --- the server's: addresses, settings, records, counters ---
    address = _Forward[str]("server")
    navdata_port = _Forward[int]("server")
    at_port = _Forward[int]("server")
    video_port = _Forward[int]("server")
    control_port = _Forward[int]("server")
    ftp_port = _Forward[int]("server")
    demo_rate_hz = _Forward[float]("server")
    full_rate_hz = _Forward[float]("server")
    bootstrap_rate_hz = _Forward[float]("server")
    video_enabled = _Forward[bool]("server")
    video_fps = _Forward[int]("server")
    video_bit_rate = _Forward[int]("server")
    video_header_size = _Forward[int]("server")
    drone_clock_start_s = _Forward[float]("server")
    received = _Forward[list[tuple[float, bytes]]]("server")
    commands = _Forward[list[at.AtCommand]]("server")
    applied = _Forward[list[at.AtCommand]]("server")
    malformed_commands = _Forward[int]("server")
    rejected_datagrams = _Forward[int]("server")
    config = _Forward[dict[str, str]]("server")
    config_ids = _Forward[tuple[str | int, ...] | None]("server")
    last_pcmd = _Forward[Pcmd | None]("server")
    ftrim_count = _Forward[int]("server")
    calib_count = _Forward[int]("server")
    comwdg_count = _Forward[int]("server")
    navdata_triggers = _Forward[list[tuple[float, tuple[str, int], bytes]]]("server")
    navdata_client = _Forward[tuple[str, int] | None]("server")
    navdata_sent = _Forward[int]("server")
    video_stats = _Forward[VideoStats]("server")
    # --- the model's: script timing, telemetry, video content ---
    video_source = _Forward[VideoSource]("model")
    takeoff_s = _Forward[float]("model")
    land_s = _Forward[float]("model")
    lost_com_s = _Forward[float]("model")
    lost_com_land_s = _Forward[float]("model")
    com_watchdog_s = _Forward[float]("model")
    magneto_calib_s = _Forward[float]("model")
    battery_percent = _Forward[int]("model")
    theta_mdeg = _Forward[float]("model")
    phi_mdeg = _Forward[float]("model")
    psi_mdeg = _Forward[float]("model")
    hover_altitude_mm = _Forward[int]("model")
    vx_mm_s = _Forward[float]("model")
    vy_mm_s = _Forward[float]("model")
    vz_mm_s = _Forward[float]("model")
    wifi_link_quality = _Forward[int]("model")

    def __init__(
        self,
        address: str = DEFAULT_ADDRESS,
        *,
        navdata_port: int = NAVDATA_PORT,
        at_port: int = AT_PORT,
        video_port: int = VIDEO_PORT,
        demo_rate_hz: float = DEMO_RATE_HZ,
        full_rate_hz: float = FULL_RATE_HZ,
        bootstrap_rate_hz: float = BOOTSTRAP_RATE_HZ,
        video: bool = True,
        video_source: VideoSource | None = None,
        video_fps: int = VIDEO_FPS,
        video_bit_rate: int = VIDEO_BIT_RATE_BPS,
        video_header_size: int = pave.PAVE_HEADER_SIZE_FIRMWARE,
        drone_clock_start_s: float = DRONE_CLOCK_START_S,
        takeoff_s: float = TAKEOFF_S,
        land_s: float = LAND_S,
        lost_com_s: float = LOST_COM_S,
        lost_com_land_s: float = LOST_COM_LAND_S,
        control_port: int | None = None,
        ftp_port: int | None = None,
    ) -> None:
        standard = navdata_port == NAVDATA_PORT
        self.model = ScriptedModel(
            video_source=video_source,
            takeoff_s=takeoff_s,
            land_s=land_s,
            lost_com_s=lost_com_s,
            lost_com_land_s=lost_com_land_s,
        )
        self.server = DroneWireServer(
            self.model,
            address,
            navdata_port=navdata_port,
            at_port=at_port,
            video_port=video_port,
            control_port=control_port if control_port is not None else (CONTROL_PORT if standard else 0),
            ftp_port=ftp_port if ftp_port is not None else (FTP_PORT if standard else 0),
            video=video,
            bootstrap_rate_hz=bootstrap_rate_hz,
            demo_rate_hz=demo_rate_hz,
            full_rate_hz=full_rate_hz,
            video_fps=video_fps,
            video_bit_rate=video_bit_rate,
            video_header_size=video_header_size,
            drone_clock_start_s=drone_clock_start_s,
            thread_prefix=THREAD_PREFIX,
        )

    # --- lifecycle -----------------------------------------------------------------------------------------------

    def start(self) -> FakeDrone:
        """Bind the sockets, start the threads. Raises OSError if a port is taken (nothing is left open)."""
        self.server.start()
        return self

    def stop(self) -> None:
        """Stop and join every thread, close every socket. Idempotent."""
        self.server.stop()

    def __enter__(self) -> FakeDrone:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self.server.running

    # --- clocks and read-only views ------------------------------------------------------------------------------

    def drone_time_s(self, now: float | None = None) -> float:
        """[s] the drone clock (navdata time option and PaVE timestamps) at monotonic time `now`."""
        return self.server.drone_time_s(now)

    @property
    def state(self) -> ArdroneState:
        """The ardrone_state word a packet sent now would carry."""
        return self.server.state

    @property
    def ctrl_state(self) -> tuple[CtrlStateMajor, int]:
        """(major, minor) control state now."""
        with self.server.locked():
            return self.model.ctrl_state

    @property
    def navdata_mode(self) -> NavdataMode:
        return self.server.navdata_mode

    @property
    def navdata_options(self) -> int:
        """The general:navdata_options mask in use (demo mode)."""
        return self.server.navdata_options

    @property
    def next_sequence(self) -> int:
        """Sequence number of the next navdata packet."""
        return self.server.next_sequence

    @property
    def video_client_connected(self) -> bool:
        return self.server.video_client_connected

    # --- fault hooks (the server's) ------------------------------------------------------------------------------

    def pause_navdata(self, seconds: float) -> None:
        """Send no navdata for `seconds` (triggers are still recorded), e.g. to make a client re-trigger."""
        self.server.pause_navdata(seconds)

    def send_raw_navdata(self, data: bytes) -> bool:
        """Send `data` as one datagram from the navdata port to the current client (corrupt-packet tests).
        Returns False when no client has triggered yet or the send failed."""
        return self.server.send_raw_navdata(data)

    def reset_sequence(self) -> None:
        """Simulate a reboot: navdata sequence back to 1, bootstrap mode, default navdata options, ack clear,
        landed without emergency, AT sequence counter fresh. The navdata client is kept (packets keep flowing
        to it, so a client sees the sequence jump back) and the test records (`config`, ...) are kept."""
        self.server.reset_sequence()

    def inject_video_garbage(self, data: bytes) -> bool:
        """Write `data` into the video stream between two records. Returns False if no client is connected."""
        return self.server.inject_video_garbage(data)

    def drop_video_client(self) -> bool:
        """Close the video connection (the client sees EOF). Returns False if none was connected."""
        return self.server.drop_video_client()


# --- CLI -------------------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m services.link.fakedrone`: run a fake drone until Ctrl-C or `--duration` seconds."""
    parser = argparse.ArgumentParser(
        prog="python -m services.link.fakedrone", description="Run a scripted fake AR.Drone 2 on loopback sockets."
    )
    parser.add_argument("--address", default=DEFAULT_ADDRESS, help="address to bind (default %(default)s)")
    parser.add_argument("--navdata-port", type=int, default=NAVDATA_PORT)
    parser.add_argument("--at-port", type=int, default=AT_PORT)
    parser.add_argument("--video-port", type=int, default=VIDEO_PORT)
    parser.add_argument("--control-port", type=int, default=None, help="default: 5559 with the standard ports")
    parser.add_argument("--ftp-port", type=int, default=None, help="default: 5551 with the standard ports")
    parser.add_argument("--no-video", action="store_true", help="no TCP video stream")
    parser.add_argument("--duration", type=float, default=None, help="[s] stop after this long (default: Ctrl-C)")
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(threadName)s %(levelname)s %(message)s")
    drone = FakeDrone(
        args.address,
        navdata_port=args.navdata_port,
        at_port=args.at_port,
        video_port=args.video_port,
        video=not args.no_video,
        control_port=args.control_port,
        ftp_port=args.ftp_port,
    )
    try:
        drone.start()
    except OSError as exc:
        logger.error("cannot bind: %s", exc)
        return 1
    deadline = math.inf if args.duration is None else time.monotonic() + args.duration
    try:
        while time.monotonic() < deadline and drone.running:
            time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))
    except KeyboardInterrupt:
        logger.info("interrupted")
    finally:
        drone.stop()
        stats = drone.video_stats
        logger.info(
            "stopped: %d AT datagrams, %d navdata packets, %d video frames encoded (%.2f ms mean), %d sent",
            len(drone.received), drone.navdata_sent, stats.frames_encoded, stats.mean_encode_ms, stats.frames_queued,
        )  # fmt: skip
    return 0


__all__ = [
    "AT_PORT",
    "DEFAULT_NAVDATA_OPTIONS",
    "NAVDATA_PORT",
    "VIDEO_PORT",
    "FakeDrone",
    "MovingPattern",
    "NavdataMode",
    "Pcmd",
    "VideoSource",
    "VideoStats",
    "draw_frame_code",
    "main",
    "read_frame_code",
]

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
