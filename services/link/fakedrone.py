"""A scripted fake AR.Drone 2 on real sockets: the drone side of the wire protocol, for tests and demos.

Role: tests (and `python -m services.link.fakedrone`) point a client — the link service, pyardrone, a raw
socket test client — at it and assert on exactly what the client sent (`received`, `commands`, `config`, ...).
It is **not** the physics simulator (`services/sim`): attitude, altitude and velocity are settable attributes,
the flight states follow a timed script, and nothing moves. It does follow
`shared/reference/ARDRONE2_PROTOCOL.md`: navdata bootstrap / demo / full modes with the SDK 2.0.1 option sizes,
a valid checksum, monotonic sequence numbers, state bits (COMMAND ack 6, bootstrap 11, COM_WATCHDOG 30,
EMERGENCY 31 ...), AT sequence rules, the take-off / land / emergency / lost-communication state machine, and a
TCP PaVE stream of genuine H.264 Baseline (640x368 coded, cropped to 640x360 by the SPS) at 30 fps.

Threads (all started by `start()`, all joined by `stop()`; none blocks longer than `POLL_S`):
- `fakedrone-navdata` owns the navdata UDP socket (bound to the navdata port, and sending from it, since
  pyardrone accepts navdata only from source port 5554): records triggers, advances the timed flight script,
  sends one packet per period (bootstrap/demo ~15 Hz, full ~200 Hz) to the last trigger's address.
- `fakedrone-at` owns the AT UDP socket: records every datagram with its receipt time, parses it with
  `at.parse_at_datagram` and applies the commands whose sequence number is accepted.
- `fakedrone-video` owns the TCP listener and the one client connection: encodes one frame per period with
  PyAV's libx264 (continuously, as the drone's encoder does, so a client joining mid-GOP gets P frames first),
  queues PaVE records into a bounded per-client buffer and writes it without blocking.

Every piece of drone state is guarded by one lock; the settable telemetry attributes (`battery_percent`,
`theta_mdeg`, ...) are plain numbers read once per packet. The record lists (`received`, `commands`,
`applied`, `navdata_triggers`) are append-only; copy them (`list(fd.received)`) before iterating while running.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import math
import select
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum
from fractions import Fraction
from types import TracebackType
from typing import Final

import av
import numpy as np
import numpy.typing as npt

from services.link import at, navdata, pave
from services.link.errors import AtParseError, LinkProtocolError
from services.link.navdata import ArdroneState, CtrlStateMajor, OptionTag

logger = logging.getLogger(__name__)

# --- network ---------------------------------------------------------------------------------------------------
DEFAULT_ADDRESS: Final = "127.0.0.1"
NAVDATA_PORT: Final = 5554  # UDP, drone -> client (trigger datagrams client -> drone)
VIDEO_PORT: Final = 5555  # TCP, PaVE stream
AT_PORT: Final = 5556  # UDP, client -> drone
UDP_RECV_BYTES: Final = 65535  # [bytes] read whole datagrams, even those the drone rejects (> 1024)
POLL_S: Final = 0.02  # [s] longest any thread blocks before checking for stop(): bounds stop() latency
JOIN_TIMEOUT_S: Final = 2.0  # [s] per thread in stop()
HOOK_TIMEOUT_S: Final = 1.0  # [s] how long a video hook waits for the video thread to carry it out

# --- navdata ---------------------------------------------------------------------------------------------------
BOOTSTRAP_RATE_HZ: Final = 15.0  # [Hz] bootstrap packets until general:navdata_demo is configured
DEMO_RATE_HZ: Final = 15.0  # [Hz] demo mode
FULL_RATE_HZ: Final = 200.0  # [Hz] full mode (general:navdata_demo FALSE)
DEFAULT_NAVDATA_OPTIONS: Final = (1 << OptionTag.DEMO) | (1 << OptionTag.VISION_DETECT)
"""general:navdata_options of a fresh drone (0x10001): demo packets are 16 + 148 + 328 + 8 = 500 bytes."""
FULL_MODE_TAGS: Final = tuple(range(OptionTag.DEMO, OptionTag.ZIMMU_3000 + 1))  # every tag 0..27: 1916 bytes
VISION_DEFINED: Final = 1  # header vision_defined after bootstrap (the real full-mode capture has 1)
BASE_STATE: Final = (
    ArdroneState.ALTITUDE
    | ArdroneState.PIC_VERSION
    | ArdroneState.ATCODEC_THREAD_ON
    | ArdroneState.NAVDATA_THREAD_ON
    | ArdroneState.VIDEO_THREAD_ON
    | ArdroneState.ACQ_THREAD_ON
)
"""Bits always set. With NAVDATA_DEMO | NAVDATA_BOOTSTRAP | COM_WATCHDOG this is the real bootstrap word
0x4F800C10; full mode, landed, with COMMAND_ACK | CAMERA | COM_WATCHDOG it is the real 0x4F8000D0."""
DRONE_CLOCK_START_S: Final = 1000.0  # [s] drone clock at start(): arbitrary, so a client must map it
TIME_OPTION_WRAP_S: Final = 2048  # [s] the time option's 11-bit seconds field wraps here
PAVE_TIMESTAMP_WRAP: Final = 1 << 32  # [ms] u32 PaVE timestamp

# --- flight script ---------------------------------------------------------------------------------------------
TAKEOFF_S: Final = 0.5  # [s] TRANS_TAKEOFF duration
LAND_S: Final = 0.5  # [s] TRANS_LANDING duration
MAGNETO_CALIB_S: Final = 1.0  # [s] HOVERING / MAGNETO_CALIB after AT*CALIB while flying
COM_WATCHDOG_S: Final = 0.050  # [s] without any AT datagram: state bit 30 (COM_WATCHDOG)
LOST_COM_S: Final = 2.0  # [s] without any AT datagram while flying: HOVERING / LOST_COM (general:com_watchdog)
LOST_COM_LAND_S: Final = 3.0  # [s] further in LOST_COM before landing
HOVER_ALTITUDE_MM: Final = 800  # [mm] reported altitude while flying
DEFAULT_BATTERY_PERCENT: Final = 80  # [%]
VBAT_LOW_PERCENT: Final = 20  # [%] below this, state bit 15 (VBAT_LOW)
VBAT_EMPTY_MV: Final = 10_000  # [mV] raw_measures.vbat_raw at 0 % (11686 mV at 50 % in the real capture)
VBAT_MV_PER_PERCENT: Final = 25  # [mV/%]
GRAVITY_MG: Final = -1000.0  # [mg] phys_accs z at rest (native z down reads about -1 g; real capture -942)
SEA_LEVEL_PRESSURE_PA: Final = 101_325  # [Pa]
HOVER_MINOR_OK: Final = 0
FLYING_MINOR_OK: Final = 0
HOVER_MINOR_LOST_COM: Final = 8
HOVER_MINOR_MAGNETO_CALIB: Final = 12
LANDING_MINOR_CLOSED_LOOP: Final = 0
CTRL_ACK_MODES: Final = frozenset({0, at.CtrlMode.ACK})  # AT*CTRL modes that clear COMMAND_ACK (some send 0)
SEQ_NONE_ACCEPTED: Final = -1  # last accepted AT sequence of a fresh drone: seq 0 (node) is accepted

# --- video -----------------------------------------------------------------------------------------------------
VIDEO_FPS: Final = 30  # [frames/s]
VIDEO_GOP_FRAMES: Final = 30  # [frames] one IDR per second
VIDEO_BIT_RATE_BPS: Final = 1_500_000  # [bit/s] x264 ABR target (the drone's default video:bitrate is ~1 Mbps+)
VIDEO_VBV_BUFFER_S: Final = 1.0 / 3.0  # [s] x264 VBV buffer at the bit rate: keeps IDRs to ~20-40 kB
VIDEO_WIDTH: Final = 640  # [px] display width = coded width
VIDEO_HEIGHT: Final = 360  # [px] display height (what the SPS crops to)
VIDEO_ENCODED_HEIGHT: Final = 368  # [px] coded height: 23 macroblock rows; x264 signals the 8-row crop itself
MAX_VIDEO_BACKLOG_BYTES: Final = 512 * 1024  # [bytes] unsent data per client before frames are dropped
NAL_SEI: Final = 6  # x264's version SEI is removed: the drone sends SPS, PPS, slice only
PATTERN_TILE_PX: Final = (512, 1024)  # [px] (rows, cols) period of the default moving texture
PATTERN_CHECKER_PX: Final = 32  # [px] checkerboard square
PATTERN_NOISE_BLOCK_PX: Final = 16  # [px] noise block
PATTERN_NOISE_AMPLITUDE: Final = 48  # [grey levels]
PATTERN_VELOCITY_PX: Final = (1, 3)  # [px/frame] (down, right) shift of the texture
FRAME_CODE_BITS: Final = 24  # the frame index, drawn as a bar code along the top edge
FRAME_CODE_CELL_PX: Final = 16  # [px] one bar-code cell (survives H.264 at this bit rate)
FRAME_CODE_LEVELS: Final = (16, 235)  # [grey levels] bit 0, bit 1 (video range)

VideoSource = Callable[[int], npt.NDArray[np.uint8]]
"""frame index (0, 1, ...) -> image: gray (360, 640) uint8 or bgr24 (360, 640, 3) uint8."""


class NavdataMode(Enum):
    BOOTSTRAP = "bootstrap"  # 24-byte packets: header + checksum
    DEMO = "demo"  # Demo + general:navdata_options
    FULL = "full"  # every tag 0..27


@dataclass(frozen=True, slots=True)
class Pcmd:
    """The last AT*PCMD / AT*PCMD_MAG received (native signs, fractions of the configured maxima)."""

    flag: int
    roll: float
    pitch: float
    gaz: float
    yaw: float
    psi: float | None = None  # PCMD_MAG only
    psi_accuracy: float | None = None  # PCMD_MAG only
    t: float = 0.0  # [s] time.monotonic() of receipt


@dataclass(slots=True)
class VideoStats:
    """Counters of the video thread (monotonic)."""

    connections: int = 0  # clients accepted
    frames_encoded: int = 0
    frames_queued: int = 0  # records queued to a client
    frames_dropped: int = 0  # records not queued: client too slow (or waiting for the next IDR after that)
    bytes_sent: int = 0
    garbage_bytes: int = 0  # injected with inject_video_garbage
    encode_s_total: float = 0.0  # [s] encode + image generation time
    encode_s_max: float = 0.0  # [s]

    @property
    def mean_encode_ms(self) -> float:
        return 1000.0 * self.encode_s_total / self.frames_encoded if self.frames_encoded else 0.0


# --- default video content -------------------------------------------------------------------------------------


class MovingPattern:
    """Default `video_source`: a checkerboard plus blocky noise (deterministic, from `seed`), shifted by
    `velocity_px` per frame, with the frame index drawn as a bar code in the top-left corner
    (`read_frame_code`), so a test can tell which frame it decoded."""

    def __init__(self, seed: int = 0, velocity_px: tuple[int, int] = PATTERN_VELOCITY_PX) -> None:
        rows, cols = PATTERN_TILE_PX
        rng = np.random.default_rng(seed)
        yy, xx = np.mgrid[0:rows, 0:cols]
        checker = ((yy // PATTERN_CHECKER_PX + xx // PATTERN_CHECKER_PX) % 2) * 128 + 64
        block = PATTERN_NOISE_BLOCK_PX
        noise = rng.integers(-PATTERN_NOISE_AMPLITUDE, PATTERN_NOISE_AMPLITUDE + 1, (rows // block, cols // block))
        noise = np.kron(noise, np.ones((block, block), dtype=np.int64))
        tile = np.clip(checker + noise, 0, 255).astype(np.uint8)
        self._tiled = np.tile(tile, (2, 2))  # a window at any offset modulo the tile is a plain slice
        self._velocity = velocity_px
        self._out = np.empty((VIDEO_HEIGHT, VIDEO_WIDTH), dtype=np.uint8)

    def __call__(self, index: int) -> npt.NDArray[np.uint8]:
        rows, cols = PATTERN_TILE_PX
        dy = (index * self._velocity[0]) % rows
        dx = (index * self._velocity[1]) % cols
        out = self._out
        out[:] = self._tiled[dy : dy + VIDEO_HEIGHT, dx : dx + VIDEO_WIDTH]
        draw_frame_code(out, index)
        return out


def draw_frame_code(image: npt.NDArray[np.uint8], index: int) -> None:
    """Draw `index` (low FRAME_CODE_BITS bits, MSB first) as black/white cells along the top-left edge."""
    cell = FRAME_CODE_CELL_PX
    for bit in range(FRAME_CODE_BITS):
        value = (index >> (FRAME_CODE_BITS - 1 - bit)) & 1
        image[0:cell, bit * cell : (bit + 1) * cell] = FRAME_CODE_LEVELS[value]


def read_frame_code(image: npt.NDArray[np.uint8]) -> int:
    """The frame index drawn by `draw_frame_code`, read back from a decoded gray (or bgr24) image."""
    gray = image if image.ndim == 2 else image.mean(axis=2)
    cell = FRAME_CODE_CELL_PX
    threshold = sum(FRAME_CODE_LEVELS) / 2
    index = 0
    for bit in range(FRAME_CODE_BITS):
        centre = gray[cell // 4 : 3 * cell // 4, bit * cell + cell // 4 : bit * cell + 3 * cell // 4]
        index = (index << 1) | int(float(centre.mean()) > threshold)
    return index


def _drop_nal_types(access_unit: bytes, drop: frozenset[int]) -> bytes:
    """The Annex-B `access_unit` without its NAL units of the types in `drop` (start codes kept as they are)."""
    starts: list[int] = []  # offsets of start codes (3- or 4-byte)
    i = access_unit.find(b"\x00\x00\x01")
    while i >= 0:
        starts.append(i - 1 if i > 0 and access_unit[i - 1] == 0 else i)
        i = access_unit.find(b"\x00\x00\x01", i + 3)
    if not starts:
        return access_unit
    out = bytearray(access_unit[: starts[0]])
    for k, start in enumerate(starts):
        end = starts[k + 1] if k + 1 < len(starts) else len(access_unit)
        header = access_unit.find(b"\x00\x00\x01", start) + 3
        if header < len(access_unit) and access_unit[header] & 0x1F in drop:
            continue
        out += access_unit[start:end]
    return bytes(out)


class _H264Encoder:
    """libx264 through PyAV, configured like the drone's stream: Baseline, level 3.0, no B frames, an IDR every
    VIDEO_GOP_FRAMES with SPS + PPS in front, one slice per frame, zero latency (one packet out per frame in),
    VBV-capped rate (the drone's encoder is rate-controlled; the real capture has ~10 kB IDR, ~3.5 kB P frames).
    It is fed 640x360 pictures; x264 codes 640x368 (whole macroblocks) and writes the 8-row crop into the SPS,
    which is exactly the real stream's 368 -> 360 arrangement."""

    def __init__(self, fps: int, bit_rate: int) -> None:
        ctx = av.CodecContext.create("libx264", "w")
        ctx.width = VIDEO_WIDTH
        ctx.height = VIDEO_HEIGHT
        ctx.pix_fmt = "yuv420p"
        ctx.time_base = Fraction(1, fps)
        ctx.framerate = Fraction(fps, 1)
        ctx.gop_size = VIDEO_GOP_FRAMES
        ctx.max_b_frames = 0
        ctx.bit_rate = bit_rate
        ctx.thread_count = 1  # one slice per frame (zerolatency would otherwise slice per thread), deterministic
        ctx.options = {
            "preset": "ultrafast",
            "tune": "zerolatency",
            "profile": "baseline",
            "level": "3.0",
            "x264-params": (
                f"keyint={VIDEO_GOP_FRAMES}:min-keyint={VIDEO_GOP_FRAMES}:scenecut=0"
                f":vbv-maxrate={bit_rate // 1000}:vbv-bufsize={round(bit_rate * VIDEO_VBV_BUFFER_S) // 1000}"
            ),
        }
        self._ctx = ctx
        self._yuv = np.full((VIDEO_HEIGHT * 3 // 2, VIDEO_WIDTH), 128, dtype=np.uint8)  # neutral chroma
        self._pts = 0

    def encode(self, image: npt.NDArray[np.uint8]) -> list[tuple[bytes, bool]]:
        """One picture in; (Annex-B access unit, is IDR) out (one with these settings)."""
        if image.shape == (VIDEO_HEIGHT, VIDEO_WIDTH):
            self._yuv[:VIDEO_HEIGHT] = image
            frame = av.VideoFrame.from_ndarray(self._yuv, format="yuv420p")
        elif image.shape == (VIDEO_HEIGHT, VIDEO_WIDTH, 3):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="bgr24").reformat(format="yuv420p")
        else:
            raise ValueError(f"video_source must return (360, 640) or (360, 640, 3) uint8, got {image.shape}")
        frame.pts = self._pts
        self._pts += 1
        return [
            (_drop_nal_types(bytes(packet), frozenset({NAL_SEI})), bool(packet.is_keyframe))
            for packet in self._ctx.encode(frame)
        ]


# --- the fake drone --------------------------------------------------------------------------------------------


class FakeDrone:
    """A deterministic, protocol-faithful AR.Drone 2 endpoint on real sockets. See the module docstring.

    Ports given as 0 are picked by the OS at `start()`; the attributes `navdata_port`, `at_port`, `video_port`
    then hold the bound ports. Use as a context manager or call `start()` / `stop()`.
    """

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
    ) -> None:
        if video_header_size not in (pave.PAVE_HEADER_SIZE_SDK, pave.PAVE_HEADER_SIZE_FIRMWARE):
            raise ValueError(f"video_header_size must be 64 or 68, got {video_header_size}")
        for name, rate in (("demo_rate_hz", demo_rate_hz), ("full_rate_hz", full_rate_hz),
                           ("bootstrap_rate_hz", bootstrap_rate_hz), ("video_fps", video_fps)):  # fmt: skip
            if not rate > 0:
                raise ValueError(f"{name} must be > 0, got {rate}")
        self.address = address
        self.navdata_port = navdata_port
        self.at_port = at_port
        self.video_port = video_port
        self.demo_rate_hz = demo_rate_hz
        self.full_rate_hz = full_rate_hz
        self.bootstrap_rate_hz = bootstrap_rate_hz
        self.video_enabled = video
        self.video_source: VideoSource = video_source if video_source is not None else MovingPattern()
        self.video_fps = video_fps
        self.video_bit_rate = video_bit_rate
        self.video_header_size = video_header_size
        self.drone_clock_start_s = drone_clock_start_s
        # Timing of the flight script [s]; may be changed while running.
        self.takeoff_s = takeoff_s
        self.land_s = land_s
        self.lost_com_s = lost_com_s
        self.lost_com_land_s = lost_com_land_s
        self.com_watchdog_s = COM_WATCHDOG_S
        self.magneto_calib_s = MAGNETO_CALIB_S
        # Telemetry in native units, settable at any time.
        self.battery_percent: int = DEFAULT_BATTERY_PERCENT  # [%]
        self.theta_mdeg: float = 0.0  # [milli-degrees] pitch, > 0 nose up
        self.phi_mdeg: float = 0.0  # [milli-degrees] roll, > 0 right side down
        self.psi_mdeg: float = 0.0  # [milli-degrees] yaw, > 0 clockwise from above
        self.hover_altitude_mm: int = HOVER_ALTITUDE_MM  # [mm] reported while flying (ramps in transitions)
        self.vx_mm_s: float = 0.0  # [mm/s] body x forward
        self.vy_mm_s: float = 0.0  # [mm/s] body y right
        self.vz_mm_s: float = 0.0  # [mm/s] body z down
        self.wifi_link_quality: int = 0  # wifi option (the real capture reads 0)
        # Records for tests (append-only while running).
        self.received: list[tuple[float, bytes]] = []  # (time.monotonic() of receipt, raw AT datagram)
        self.commands: list[at.AtCommand] = []  # every parsed AT command, accepted or not
        self.applied: list[at.AtCommand] = []  # the commands whose sequence number was accepted
        self.malformed_commands = 0  # segments parse_at_datagram skipped, or commands with bad arguments
        self.rejected_datagrams = 0  # datagrams over 1024 bytes (rejected whole)
        self.config: dict[str, str] = {}  # every applied AT*CONFIG key -> value (last wins)
        self.config_ids: tuple[str | int, ...] | None = None  # last AT*CONFIG_IDS arguments
        self.last_pcmd: Pcmd | None = None
        self.ftrim_count = 0
        self.calib_count = 0
        self.comwdg_count = 0
        self.navdata_triggers: list[tuple[float, tuple[str, int], bytes]] = []  # (t, client address, datagram)
        self.navdata_client: tuple[str, int] | None = None  # where navdata goes (last trigger's source)
        self.navdata_sent = 0  # packets sent (raw injections excluded)
        self.video_stats = VideoStats()

        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._nav_sock: socket.socket | None = None
        self._at_sock: socket.socket | None = None
        self._video_listener: socket.socket | None = None
        self._video_requests: deque[tuple[str, bytes, threading.Event]] = deque()
        self._video_connected = False
        self._t_start = time.monotonic()
        self._reset_drone_locked()

    # --- state owned by the lock ---------------------------------------------------------------------------------

    def _reset_drone_locked(self) -> None:
        """Power-on state: bootstrap navdata, landed, fresh AT sequence counter."""
        self._sequence = 1
        self._mode = NavdataMode.BOOTSTRAP
        self._navdata_options = DEFAULT_NAVDATA_OPTIONS
        self._ack = False
        self._last_seq = SEQ_NONE_ACCEPTED
        self._last_select = False
        self._emergency = False
        self._major = CtrlStateMajor.LANDED
        self._minor = 0
        self._phase_start = 0.0  # [s] monotonic start of TRANS_TAKEOFF / TRANS_LANDING
        self._landing_from_mm = 0.0
        self._calib_until: float | None = None
        self._lost_com_since: float | None = None
        self._com_lost = False
        self._air_progressive = False  # flag bit 0 of the last PCMD received in the air
        self._last_at: float | None = None
        self._pause_until = 0.0

    # --- lifecycle -----------------------------------------------------------------------------------------------

    def start(self) -> FakeDrone:
        """Bind the sockets, start the threads. Raises OSError if a port is taken (nothing is left open)."""
        if self._threads:
            raise RuntimeError("FakeDrone already started")
        self._stop.clear()
        try:
            self._nav_sock = self._udp(self.navdata_port)
            self.navdata_port = self._nav_sock.getsockname()[1]
            self._at_sock = self._udp(self.at_port)
            self.at_port = self._at_sock.getsockname()[1]
            if self.video_enabled:
                listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                self._video_listener = listener
                listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                listener.bind((self.address, self.video_port))
                listener.listen(4)
                listener.setblocking(False)
                self.video_port = listener.getsockname()[1]
        except OSError:
            self._close_sockets()
            raise
        with self._lock:
            self._t_start = time.monotonic()
            self._reset_drone_locked()
        targets: list[tuple[str, Callable[[], None]]] = [
            ("fakedrone-navdata", self._navdata_loop),
            ("fakedrone-at", self._at_loop),
        ]
        if self.video_enabled:
            targets.append(("fakedrone-video", self._video_loop))
        for name, target in targets:
            thread = threading.Thread(target=self._guard(target), name=name, daemon=True)
            self._threads.append(thread)
            thread.start()
        logger.info(
            "fake AR.Drone 2 on %s: navdata udp %d, at udp %d, video tcp %s",
            self.address, self.navdata_port, self.at_port, self.video_port if self.video_enabled else "off",
        )  # fmt: skip
        return self

    def stop(self) -> None:
        """Stop and join every thread, close every socket. Idempotent."""
        self._stop.set()
        for thread in self._threads:
            thread.join(JOIN_TIMEOUT_S)
            if thread.is_alive():
                logger.error("thread %s did not stop within %.1f s", thread.name, JOIN_TIMEOUT_S)
        self._threads.clear()
        self._close_sockets()
        while self._video_requests:  # wake anyone waiting on a hook
            self._video_requests.popleft()[2].set()

    def __enter__(self) -> FakeDrone:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return any(thread.is_alive() for thread in self._threads)

    def _udp(self, port: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.address, port))
        except OSError:
            sock.close()
            raise
        return sock

    def _close_sockets(self) -> None:
        for sock in (self._nav_sock, self._at_sock, self._video_listener):
            if sock is not None:
                sock.close()
        self._nav_sock = self._at_sock = self._video_listener = None

    def _guard(self, target: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            try:
                target()
            except Exception:
                logger.exception("%s crashed", threading.current_thread().name)

        return run

    # --- clocks --------------------------------------------------------------------------------------------------

    def drone_time_s(self, now: float | None = None) -> float:
        """[s] the drone clock (navdata time option and PaVE timestamps) at monotonic time `now`."""
        return self.drone_clock_start_s + ((time.monotonic() if now is None else now) - self._t_start)

    # --- read-only views -----------------------------------------------------------------------------------------

    @property
    def state(self) -> ArdroneState:
        """The ardrone_state word a packet sent now would carry."""
        with self._lock:
            now = time.monotonic()
            self._update_locked(now)
            return self._state_locked(now)

    @property
    def ctrl_state(self) -> tuple[CtrlStateMajor, int]:
        """(major, minor) control state now."""
        with self._lock:
            self._update_locked(time.monotonic())
            return self._major, self._minor

    @property
    def navdata_mode(self) -> NavdataMode:
        with self._lock:
            return self._mode

    @property
    def navdata_options(self) -> int:
        """The general:navdata_options mask in use (demo mode)."""
        with self._lock:
            return self._navdata_options

    @property
    def next_sequence(self) -> int:
        """Sequence number of the next navdata packet."""
        with self._lock:
            return self._sequence

    @property
    def video_client_connected(self) -> bool:
        return self._video_connected

    # --- fault hooks ---------------------------------------------------------------------------------------------

    def pause_navdata(self, seconds: float) -> None:
        """Send no navdata for `seconds` (triggers are still recorded), e.g. to make a client re-trigger."""
        with self._lock:
            self._pause_until = time.monotonic() + seconds

    def send_raw_navdata(self, data: bytes) -> bool:
        """Send `data` as one datagram from the navdata port to the current client (corrupt-packet tests).
        Returns False when no client has triggered yet or the send failed."""
        with self._lock:
            client = self.navdata_client
        sock = self._nav_sock
        if client is None or sock is None:
            return False
        try:
            sock.sendto(bytes(data), client)
        except OSError as exc:
            logger.debug("raw navdata to %s failed: %s", client, exc)
            return False
        return True

    def reset_sequence(self) -> None:
        """Simulate a reboot: navdata sequence back to 1, bootstrap mode, default navdata options, ack clear,
        landed without emergency, AT sequence counter fresh. The navdata client is kept (packets keep flowing
        to it, so a client sees the sequence jump back) and the test records (`config`, ...) are kept."""
        with self._lock:
            last_at, pause = self._last_at, self._pause_until
            self._reset_drone_locked()
            self._last_at, self._pause_until = last_at, pause

    def inject_video_garbage(self, data: bytes) -> bool:
        """Write `data` into the video stream between two records. Returns False if no client is connected."""
        return self._video_request("garbage", bytes(data))

    def drop_video_client(self) -> bool:
        """Close the video connection (the client sees EOF). Returns False if none was connected."""
        return self._video_request("drop", b"")

    def _video_request(self, kind: str, data: bytes) -> bool:
        if not self.video_enabled or not self.running or not self._video_connected:
            return False
        done = threading.Event()
        self._video_requests.append((kind, data, done))
        return done.wait(HOOK_TIMEOUT_S)

    # --- the flight script (called with the lock held) ------------------------------------------------------------

    def _set_ctrl(self, major: CtrlStateMajor, minor: int = 0, t: float = 0.0) -> None:
        if (major, minor) != (self._major, self._minor):
            logger.debug("ctrl_state %s/%d -> %s/%d", self._major.name, self._minor, major.name, minor)
        self._major, self._minor = major, minor
        self._phase_start = t

    def _airborne(self) -> bool:
        return self._major in (
            CtrlStateMajor.TRANS_TAKEOFF,
            CtrlStateMajor.HOVERING,
            CtrlStateMajor.FLYING,
            CtrlStateMajor.TRANS_LANDING,
        )

    def _steady_flight(self, t: float) -> None:
        """HOVERING or FLYING as the last in-air PCMD asks."""
        if self._air_progressive:
            self._set_ctrl(CtrlStateMajor.FLYING, FLYING_MINOR_OK, t)
        else:
            self._set_ctrl(CtrlStateMajor.HOVERING, HOVER_MINOR_OK, t)

    def _start_landing(self, t: float) -> None:
        self._landing_from_mm = self._altitude_locked(t)
        self._calib_until = None
        self._lost_com_since = None
        self._set_ctrl(CtrlStateMajor.TRANS_LANDING, LANDING_MINOR_CLOSED_LOOP, t)

    def _update_locked(self, now: float) -> None:
        """Advance the timed transitions to `now` (each at its own due time, not at `now`)."""
        for _ in range(8):  # a few transitions can fall due at once; each pass makes at most one
            major = self._major
            if major == CtrlStateMajor.TRANS_TAKEOFF and now >= self._phase_start + self.takeoff_s:
                self._steady_flight(self._phase_start + self.takeoff_s)
            elif major == CtrlStateMajor.TRANS_LANDING and now >= self._phase_start + self.land_s:
                self._set_ctrl(CtrlStateMajor.LANDED, 0, self._phase_start + self.land_s)
                self._air_progressive = False
            elif self._calib_until is not None and now >= self._calib_until:
                due = self._calib_until
                self._calib_until = None
                self._steady_flight(due)
            elif (
                major in (CtrlStateMajor.HOVERING, CtrlStateMajor.FLYING)
                and self._lost_com_since is None
                and self._last_at is not None
                and now - self._last_at > self.lost_com_s
            ):
                self._lost_com_since = self._last_at + self.lost_com_s
                self._calib_until = None
                self._com_lost = True
                self._set_ctrl(CtrlStateMajor.HOVERING, HOVER_MINOR_LOST_COM, self._lost_com_since)
                logger.info("no AT command for %.1f s: hovering (LOST_COM)", self.lost_com_s)
            elif self._lost_com_since is not None and now >= self._lost_com_since + self.lost_com_land_s:
                logger.info("still no AT command after %.1f s more: landing", self.lost_com_land_s)
                self._start_landing(self._lost_com_since + self.lost_com_land_s)
            else:
                return

    def _altitude_locked(self, now: float) -> int:
        if self._emergency or self._major not in (
            CtrlStateMajor.TRANS_TAKEOFF,
            CtrlStateMajor.HOVERING,
            CtrlStateMajor.FLYING,
            CtrlStateMajor.TRANS_LANDING,
        ):
            return 0
        if self._major == CtrlStateMajor.TRANS_TAKEOFF:
            frac = min(1.0, (now - self._phase_start) / self.takeoff_s) if self.takeoff_s > 0 else 1.0
            return round(self.hover_altitude_mm * frac)
        if self._major == CtrlStateMajor.TRANS_LANDING:
            frac = min(1.0, (now - self._phase_start) / self.land_s) if self.land_s > 0 else 1.0
            return round(self._landing_from_mm * (1.0 - frac))
        return int(self.hover_altitude_mm)

    def _state_locked(self, now: float) -> ArdroneState:
        word = BASE_STATE
        if self._mode == NavdataMode.BOOTSTRAP:
            word |= ArdroneState.NAVDATA_BOOTSTRAP | ArdroneState.NAVDATA_DEMO  # as the real 0x4F800C10
        else:
            if self._mode == NavdataMode.DEMO:
                word |= ArdroneState.NAVDATA_DEMO
            if self.video_enabled:
                word |= ArdroneState.CAMERA
        if self._ack:
            word |= ArdroneState.COMMAND_ACK
        if self._airborne() and not self._emergency:
            word |= ArdroneState.FLY
        if self._last_at is None or now - self._last_at > self.com_watchdog_s:
            word |= ArdroneState.COM_WATCHDOG
        if self._com_lost:
            word |= ArdroneState.COM_LOST
        if self.battery_percent < VBAT_LOW_PERCENT:
            word |= ArdroneState.VBAT_LOW
        if self._emergency:
            word |= ArdroneState.EMERGENCY
        return word

    # --- AT commands ---------------------------------------------------------------------------------------------

    def _at_loop(self) -> None:
        sock = self._at_sock
        assert sock is not None
        while not self._stop.is_set():
            readable, _, _ = select.select([sock], [], [], POLL_S)
            if not readable:
                continue
            try:
                data, _addr = sock.recvfrom(UDP_RECV_BYTES)
            except OSError as exc:
                logger.debug("AT recv: %s", exc)
                continue
            self._on_at_datagram(time.monotonic(), data)

    def _on_at_datagram(self, t: float, data: bytes) -> None:
        with self._lock:
            self._update_locked(t)
            self.received.append((t, data))
            self._last_at = t
            if self._lost_com_since is not None:  # communication is back: hover normally again
                self._lost_com_since = None
                self._steady_flight(t)
            self._com_lost = False
            try:
                result = at.parse_at_datagram(data)
            except LinkProtocolError as exc:
                self.rejected_datagrams += 1
                logger.debug("AT datagram rejected: %s", exc)
                return
            self.malformed_commands += result.malformed
            for command in result.commands:
                self.commands.append(command)
                if not (command.seq == at.SEQ_FIRST or command.seq > self._last_seq):
                    continue
                self._last_seq = command.seq
                self.applied.append(command)
                try:
                    self._apply_locked(command, t)
                except LinkProtocolError as exc:
                    self.malformed_commands += 1
                    logger.debug("AT*%s with bad arguments %r: %s", command.name, command.args, exc)

    def _apply_locked(self, command: at.AtCommand, t: float) -> None:
        name = command.name
        if name == "REF":
            self._on_ref(command.int_arg(0), t)
        elif name in ("PCMD", "PCMD_MAG"):
            self._on_pcmd(command, t)
        elif name == "FTRIM":
            self.ftrim_count += 1
            if not self._airborne():
                self.theta_mdeg = 0.0
                self.phi_mdeg = 0.0
        elif name == "CALIB":
            self.calib_count += 1
            if self._major in (CtrlStateMajor.HOVERING, CtrlStateMajor.FLYING) and self._lost_com_since is None:
                self._calib_until = t + self.magneto_calib_s
                self._set_ctrl(CtrlStateMajor.HOVERING, HOVER_MINOR_MAGNETO_CALIB, t)
        elif name == "CONFIG":
            self._on_config(command)
        elif name == "CONFIG_IDS":
            self.config_ids = command.args
        elif name == "COMWDG":
            self.comwdg_count += 1
        elif name == "CTRL":
            mode = command.int_arg(0)
            if mode in CTRL_ACK_MODES:
                self._ack = False
            else:
                logger.debug("AT*CTRL mode %d not implemented (no control port here)", mode)
        else:
            logger.debug("AT*%s ignored", name)

    def _on_ref(self, value: int, t: float) -> None:
        takeoff = bool(value & at.REF_START_TAKEOFF)
        select_bit = bool(value & at.REF_SELECT_EMERGENCY)
        edge = select_bit and not self._last_select
        self._last_select = select_bit
        if edge:
            if not self._emergency:
                logger.info("emergency")
                self._emergency = True
                self._calib_until = None
                self._lost_com_since = None
                self._air_progressive = False
                self._set_ctrl(CtrlStateMajor.DEFAULT, 0, t)
            else:  # in emergency the motors are cut: the drone is on the ground
                logger.info("emergency reset")
                self._emergency = False
                self._set_ctrl(CtrlStateMajor.LANDED, 0, t)
            return
        if self._emergency:
            return
        if takeoff and self._major == CtrlStateMajor.LANDED:
            self._air_progressive = False
            self._set_ctrl(CtrlStateMajor.TRANS_TAKEOFF, 0, t)
        elif not takeoff and self._major in (
            CtrlStateMajor.TRANS_TAKEOFF,
            CtrlStateMajor.HOVERING,
            CtrlStateMajor.FLYING,
        ):
            self._start_landing(t)

    def _on_pcmd(self, command: at.AtCommand, t: float) -> None:
        mag = command.name == "PCMD_MAG"
        pcmd = Pcmd(
            flag=command.int_arg(0),
            roll=command.float_arg(1),
            pitch=command.float_arg(2),
            gaz=command.float_arg(3),
            yaw=command.float_arg(4),
            psi=command.float_arg(5) if mag else None,
            psi_accuracy=command.float_arg(6) if mag else None,
            t=t,
        )
        self.last_pcmd = pcmd
        if self._airborne() and not self._emergency:
            self._air_progressive = bool(pcmd.flag & at.PcmdFlag.PROGRESSIVE)
        if self._major in (CtrlStateMajor.HOVERING, CtrlStateMajor.FLYING) and self._calib_until is None:
            self._steady_flight(t)

    def _on_config(self, command: at.AtCommand) -> None:
        if len(command.args) < 2 or not all(isinstance(arg, str) for arg in command.args[:2]):
            raise AtParseError(f"AT*CONFIG needs two quoted arguments, got {command.args!r}")
        key, value = str(command.args[0]), str(command.args[1])
        self.config[key] = value
        self._ack = True  # every CONFIG sets COMMAND_ACK, even one this fake does not act on
        if key == "general:navdata_demo":
            if value.upper() == "TRUE":
                self._mode = NavdataMode.DEMO
            elif value.upper() == "FALSE":
                self._mode = NavdataMode.FULL
            else:
                logger.warning("general:navdata_demo %r is neither TRUE nor FALSE: ignored", value)
        elif key == "general:navdata_options":
            try:
                mask = int(value, 0) if value.lower().startswith("0x") else int(value)
            except ValueError:
                logger.warning("general:navdata_options %r is not an integer: ignored", value)
            else:
                self._navdata_options = mask & 0xFFFFFFFF

    # --- navdata -------------------------------------------------------------------------------------------------

    def _navdata_loop(self) -> None:
        sock = self._nav_sock
        assert sock is not None
        next_send = time.monotonic()
        while not self._stop.is_set():
            timeout = min(max(next_send - time.monotonic(), 0.0), POLL_S)
            readable, _, _ = select.select([sock], [], [], timeout)
            if readable:
                try:
                    data, addr = sock.recvfrom(UDP_RECV_BYTES)
                except OSError as exc:  # e.g. ICMP port unreachable from an earlier send
                    logger.debug("navdata recv: %s", exc)
                else:
                    source = (str(addr[0]), int(addr[1]))
                    with self._lock:
                        self.navdata_triggers.append((time.monotonic(), source, data))
                        if source != self.navdata_client:
                            logger.info("navdata client %s:%d", *source)
                        self.navdata_client = source
            now = time.monotonic()
            if now < next_send:
                continue
            packet: bytes | None = None
            client: tuple[str, int] | None
            with self._lock:
                self._update_locked(now)
                rate = {
                    NavdataMode.BOOTSTRAP: self.bootstrap_rate_hz,
                    NavdataMode.DEMO: self.demo_rate_hz,
                    NavdataMode.FULL: self.full_rate_hz,
                }[self._mode]
                client = self.navdata_client
                if client is not None and now >= self._pause_until:
                    packet = self._build_packet_locked(now)
            if packet is not None and client is not None:
                try:
                    sock.sendto(packet, client)
                    self.navdata_sent += 1
                except OSError as exc:
                    logger.debug("navdata send to %s: %s", client, exc)
            next_send += 1.0 / rate
            if next_send < now:  # late (or the mode changed): no burst to catch up
                next_send = now + 1.0 / rate

    def _build_packet_locked(self, now: float) -> bytes:
        word = int(self._state_locked(now))
        sequence = self._sequence
        self._sequence = (self._sequence + 1) & 0xFFFFFFFF
        if self._mode == NavdataMode.BOOTSTRAP:
            return navdata.build_bootstrap_packet(word, sequence)
        if self._mode == NavdataMode.FULL:
            tags: Sequence[int] = FULL_MODE_TAGS
        else:
            mask = self._navdata_options | (1 << OptionTag.DEMO)
            tags = [tag for tag in FULL_MODE_TAGS if mask & (1 << tag)]
        options = [self._option_locked(tag, now) for tag in tags]
        return navdata.build_packet(word, sequence, VISION_DEFINED, options)

    def _option_locked(self, tag: int, now: float) -> bytes:
        altitude = self._altitude_locked(now)
        if tag == OptionTag.DEMO:
            return navdata.Demo(
                ctrl_state=(int(self._major) << 16) | self._minor,
                vbat_flying_percentage=max(0, min(100, int(self.battery_percent))),
                theta=float(self.theta_mdeg),
                phi=float(self.phi_mdeg),
                psi=float(self.psi_mdeg),
                altitude=altitude,
                vx=float(self.vx_mm_s),
                vy=float(self.vy_mm_s),
                vz=float(self.vz_mm_s),
                num_frames=0,
                detection_raw=bytes(navdata.Demo.SIZE - 44),
            ).pack()
        if tag == OptionTag.TIME:
            t = self.drone_time_s(now)
            seconds = int(t)
            micros = min(999_999, int((t - seconds) * 1e6))
            return navdata.Time.from_parts(seconds % TIME_OPTION_WRAP_S, micros).pack()
        zero = _ZERO_OPTIONS[tag]
        if tag == OptionTag.RAW_MEASURES:
            vbat_mv = VBAT_EMPTY_MV + VBAT_MV_PER_PERCENT * max(0, min(100, int(self.battery_percent)))
            return dataclasses.replace(navdata.RawMeasures.unpack(zero), vbat_raw=vbat_mv, alt_temp_raw=altitude).pack()
        if tag == OptionTag.PHYS_MEASURES:
            return dataclasses.replace(navdata.PhysMeasures.unpack(zero), phys_accs=(0.0, 0.0, GRAVITY_MG)).pack()
        if tag == OptionTag.EULER_ANGLES:
            return navdata.EulerAngles(theta_a=float(self.theta_mdeg), phi_a=float(self.phi_mdeg)).pack()
        if tag == OptionTag.ALTITUDE:
            target = int(self.hover_altitude_mm) if self._airborne() and not self._emergency else 0
            return dataclasses.replace(
                navdata.Altitude.unpack(zero),
                altitude_vision=altitude,
                altitude_raw=altitude,
                altitude_ref=target,
                altitude_vz=float(self.vz_mm_s),
            ).pack()
        if tag == OptionTag.PRESSURE_RAW:
            return dataclasses.replace(navdata.PressureRaw.unpack(zero), pressure=SEA_LEVEL_PRESSURE_PA).pack()
        if tag == OptionTag.WIFI:
            return navdata.Wifi(link_quality=int(self.wifi_link_quality)).pack()
        return zero

    # --- video ---------------------------------------------------------------------------------------------------

    def _video_loop(self) -> None:
        listener = self._video_listener
        assert listener is not None
        encoder = _H264Encoder(self.video_fps, self.video_bit_rate)
        period = 1.0 / self.video_fps
        client: socket.socket | None = None
        pending = bytearray()
        await_idr = False  # after a dropped record, P frames would not decode: wait for the next IDR
        frame_index = 0
        stream_position = 0
        next_frame = time.monotonic()

        def close_client() -> None:
            nonlocal client
            if client is not None:
                with contextlib.suppress(OSError):
                    client.shutdown(socket.SHUT_RDWR)
                client.close()
                client = None
            pending.clear()
            self._video_connected = False

        try:
            while not self._stop.is_set():
                while self._video_requests:
                    kind, data, done = self._video_requests.popleft()
                    if kind == "drop":
                        logger.info("video client dropped on request")
                        close_client()
                    elif client is not None:
                        pending += data
                        self.video_stats.garbage_bytes += len(data)
                    done.set()
                timeout = min(max(next_frame - time.monotonic(), 0.0), POLL_S)
                rlist: list[socket.socket] = [listener] + ([client] if client is not None else [])
                wlist: list[socket.socket] = [client] if client is not None and pending else []
                readable, writable, _ = select.select(rlist, wlist, [], timeout)
                if listener in readable:
                    try:
                        new, addr = listener.accept()
                    except OSError as exc:
                        logger.debug("video accept: %s", exc)
                    else:
                        if client is not None:
                            logger.info("video client replaced by %s:%d", *addr)
                        close_client()
                        new.setblocking(False)
                        new.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                        client = new
                        await_idr = False
                        self._video_connected = True
                        self.video_stats.connections += 1
                        logger.info("video client %s:%d", *addr)
                if client is not None and client in readable:
                    try:
                        data = client.recv(4096)  # the SDK may send "Init"; nothing else is expected
                    except BlockingIOError:
                        data = b"-"
                    except OSError:
                        data = b""
                    if not data:
                        logger.info("video client closed the connection")
                        close_client()
                if client is not None and pending and client in writable:
                    try:
                        sent = client.send(pending)
                    except BlockingIOError:
                        sent = 0
                    except OSError as exc:
                        logger.info("video client lost: %s", exc)
                        close_client()
                        sent = 0
                    del pending[:sent]
                    self.video_stats.bytes_sent += sent
                now = time.monotonic()
                if now < next_frame:
                    continue
                next_frame += period
                if next_frame < now:  # fell behind: skip frame slots rather than burst
                    next_frame = now + period
                t0 = time.perf_counter()
                units = encoder.encode(self.video_source(frame_index))
                elapsed = time.perf_counter() - t0
                self.video_stats.frames_encoded += 1
                self.video_stats.encode_s_total += elapsed
                self.video_stats.encode_s_max = max(self.video_stats.encode_s_max, elapsed)
                timestamp_ms = int(self.drone_time_s(now) * 1000.0) % PAVE_TIMESTAMP_WRAP
                for unit, is_idr in units:
                    record = pave.build_record(
                        unit,
                        frame_type=pave.FrameType.IDR if is_idr else pave.FrameType.P,
                        frame_number=(frame_index + 1) & 0xFFFFFFFF,
                        timestamp_ms=timestamp_ms,
                        stream_byte_position=stream_position,
                        header_size=self.video_header_size,
                        encoded_height=VIDEO_ENCODED_HEIGHT,
                    )
                    header = pave.PaveHeader.unpack(record)
                    # Real firmware leaves the SPS/PPS bytes of IDR records out of the position.
                    stream_position += len(unit) - header.header1_size - header.header2_size
                    if client is None:
                        continue
                    if is_idr:
                        await_idr = False
                    if await_idr or len(pending) > MAX_VIDEO_BACKLOG_BYTES:
                        await_idr = True
                        self.video_stats.frames_dropped += 1
                        continue
                    pending += record
                    self.video_stats.frames_queued += 1
                frame_index += 1
        finally:
            close_client()


def _zero_option(tag: int) -> bytes:
    size = navdata.SDK201_OPTION_SIZES[tag]
    return tag.to_bytes(2, "little") + size.to_bytes(2, "little") + bytes(size - navdata.OPTION_HEADER_SIZE)


_ZERO_OPTIONS: Final[dict[int, bytes]] = {tag: _zero_option(tag) for tag in FULL_MODE_TAGS}
"""Every option 0..27 at its SDK 2.0.1 size, payload zero: what the fake sends for values it does not model."""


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
