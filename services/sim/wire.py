"""The drone side of the AR.Drone 2 wire protocol on real sockets, driving a pluggable flight model.

Role: `DroneWireServer` is everything a client can see of a drone on the network, and nothing about flight. It
follows `shared/reference/ARDRONE2_PROTOCOL.md`: navdata on UDP 5554 (any datagram is a trigger; bootstrap /
demo / full modes with the SDK 2.0.1 option sizes, a valid checksum, monotonic sequence numbers, the COMMAND_ACK
bit set by every CONFIG and cleared by `AT*CTRL=n,5,0` or `AT*CTRL=n,0`), AT commands on UDP 5556 (the 1024-byte
limit, `\\r` / `\\n` / NUL separators, sequence rules with seq 0 or 1 starts and the seq-1 reset), a TCP PaVE
stream of genuine H.264 Baseline on 5555, the configuration dump on TCP 5559 after `AT*CTRL=n,4,0`, and a
minimal FTP server on TCP 5551 serving `version.txt`. What the drone *does* — take-off, attitude, altitude,
watchdogs, emergency, the sensors, the camera image — is the `DroneModel`'s: the scripted fake drone
(`services/sim/scripted.py`) or the simulator's firmware + physics. The protocol logic itself — parsing and
applying AT datagrams, the CONFIG / ack / navdata-mode rules, building navdata packets from the model's options,
camera frames to PaVE records — is the socket-free `DroneEndpoint`, which `DroneWireServer` extends with
sockets and threads and the mock link (`services/link/mock.py`) calls in process.

Network (`NetworkConfig`): each direction has a one-way latency, uniform jitter and a loss fraction, drawn from a
seeded RNG and implemented with delay queues, so no thread ever sleeps on a packet: a navdata packet is built at
t (the model's values and the drone clock at t) and sent at t + latency; an AT datagram (or navdata trigger) read
from the socket at r is applied at r + at latency; a video frame is rendered and encoded at its exposure time t,
carries PaVE timestamp t on the drone clock and is written to the socket at t + video_latency_s. A datagram never
overtakes the one before it (delays are clipped so each queue stays in order). On top, `faults` (a
`services.sim.faults.WireFaults`) injects scripted faults packet by packet: navdata loss and bursts, a WiFi cut
(nothing in either direction, the video stalled), corrupted video records, garbage datagrams and stream bytes.

Threads (all started by `start()`, all joined by `stop()`; none blocks longer than `POLL_S`; names start with
the `thread_prefix`):
- `<prefix>-navdata` owns the navdata UDP socket (bound to the navdata port and sending from it, since
  pyardrone accepts navdata only from source port 5554): receives triggers, builds one packet per period
  (bootstrap / demo ~15 Hz, full ~200 Hz) for the last trigger's address, sends the due ones.
- `<prefix>-at` owns the AT UDP socket: queues every datagram, then records and applies each when it is due.
- `<prefix>-video` owns the TCP 5555 listener and its one client: asks the model for a frame per period,
  encodes it with PyAV's libx264 (continuously, as the drone's encoder does, so a client joining mid-GOP gets P
  frames first), and writes due PaVE records through a bounded per-client buffer without blocking.
- `<prefix>-tcp` owns the TCP 5559 and 5551 listeners, their connections and the FTP data connections.

Threading contract of the model: every `DroneModel` call is made with the server's lock held (one lock for all
threads), so the model needs no lock of its own, must not block, and must not call back into the server (the
lock is not re-entrant). `t` is seconds since `start()` on the endpoint's clock (monotonic for the server), never
decreasing from one call to the next whatever thread makes it, and every batch of calls begins with `advance(t)`
at that same t. The
navdata thread calls `state_bits` and `option`, the AT thread the `on_*` methods, the video thread `frame`,
and any thread may call `advance` through `DroneWireServer.locked()` / `state`. `frame` holds the lock too:
a renderer that takes r seconds delays the navdata and AT threads by up to r (encoding is outside the lock).
The records (`received`, `commands`, `applied`, `navdata_triggers`) are bounded deques of the newest
`RECORD_MAX` entries (a long flight must not grow the simulator: the 30-minute soak measured +37 % with lists);
copy them (`list(server.received)`) before iterating while running.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import math
import random
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from fractions import Fraction
from types import TracebackType
from typing import Final, NamedTuple, Protocol

import av
import numpy as np
import numpy.typing as npt

from services.link import at, navdata, pave
from services.link.errors import AtParseError, LinkProtocolError
from services.link.navdata import ArdroneState, OptionTag
from services.sim.faults import WireFaults

logger = logging.getLogger(__name__)
RECORD_MAX = 20_000  # entries kept per record (~10 min of AT traffic; a few MB)

# --- network ---------------------------------------------------------------------------------------------------
DEFAULT_ADDRESS: Final = "127.0.0.1"
NAVDATA_PORT: Final = 5554  # UDP, drone -> client (trigger datagrams client -> drone)
VIDEO_PORT: Final = 5555  # TCP, PaVE stream
AT_PORT: Final = 5556  # UDP, client -> drone
CONTROL_PORT: Final = 5559  # TCP, configuration dump after AT*CTRL=n,4,0
FTP_PORT: Final = 5551  # TCP, FTP (version.txt)
UDP_RECV_BYTES: Final = 65535  # [bytes] read whole datagrams, even those the drone rejects (> 1024)
POLL_S: Final = 0.02  # [s] longest any thread blocks before checking for stop(): bounds stop() latency
JOIN_TIMEOUT_S: Final = 2.0  # [s] per thread in stop()
HOOK_TIMEOUT_S: Final = 1.0  # [s] how long a video hook waits for the video thread to carry it out
AT_DRAIN_DATAGRAMS: Final = 64  # most AT datagrams read per wake-up of the AT thread
TCP_BACKLOG: Final = 4  # pending connections per listener
TCP_RECV_BYTES: Final = 4096  # [bytes] one read from a control / FTP connection
FTP_MAX_LINE_BYTES: Final = 4096  # [bytes] a longer FTP command line closes the session
FTP_DATA_TIMEOUT_S: Final = 1.0  # [s] longest write of a file to an FTP data connection (a few bytes)
MAX_LATENCY_S: Final = 10.0  # [s] largest latency or jitter a NetworkConfig accepts

# --- navdata ---------------------------------------------------------------------------------------------------
BOOTSTRAP_RATE_HZ: Final = 15.0  # [Hz] bootstrap packets until general:navdata_demo is configured
DEMO_RATE_HZ: Final = 15.0  # [Hz] demo mode
FULL_RATE_HZ: Final = 200.0  # [Hz] full mode (general:navdata_demo FALSE)
DEFAULT_NAVDATA_OPTIONS: Final = (1 << OptionTag.DEMO) | (1 << OptionTag.VISION_DETECT)
"""general:navdata_options of a fresh drone (0x10001): demo packets are 16 + 148 + 328 + 8 = 500 bytes."""
FULL_MODE_TAGS: Final = tuple(range(OptionTag.DEMO, OptionTag.ZIMMU_3000 + 1))  # every tag 0..27: 1916 bytes
VISION_DEFINED: Final = 1  # header vision_defined after bootstrap (the real full-mode capture has 1)
BASE_STATE: Final = navdata.RUNNING_STATE  # the bits the server always sets
SERVER_STATE_BITS: Final = (
    ArdroneState.NAVDATA_BOOTSTRAP
    | ArdroneState.NAVDATA_DEMO
    | ArdroneState.COMMAND_ACK
    | ArdroneState.CAMERA
    | ArdroneState.VIDEO
)
"""Bits the server owns: masked out of `DroneModel.state_bits`, set from the navdata mode, ack and video
(VIDEO, bit 1, is left clear: the real words 0x4F8000D0 / 0x4F800C10 have it clear while streaming)."""
DRONE_CLOCK_START_S: Final = 1000.0  # [s] drone clock at start(): arbitrary, so a client must map it
TIME_OPTION_WRAP_S: Final = 2048  # [s] the time option's 11-bit seconds field wraps here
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
PAVE_TIMESTAMP_WRAP: Final = 1 << 32  # [ms] u32 PaVE timestamp

# --- configuration ---------------------------------------------------------------------------------------------
FIRMWARE_VERSION: Final = "2.4.8"  # general:num_version_soft and version.txt
DEFAULT_CONFIG: Final[Mapping[str, str]] = {
    "general:num_version_config": "1",
    "general:num_version_mb": "34",
    "general:num_version_soft": FIRMWARE_VERSION,
    "general:drone_serial": "PS7000000000000",
    "general:soft_build_date": "2013-11-19 11:58",
    "general:motor1_soft": "1.41",
    "general:motor1_hard": "5.0",
    "general:motor1_supplier": "1.1",
    "general:motor2_soft": "1.41",
    "general:motor2_hard": "5.0",
    "general:motor2_supplier": "1.1",
    "general:motor3_soft": "1.41",
    "general:motor3_hard": "5.0",
    "general:motor3_supplier": "1.1",
    "general:motor4_soft": "1.41",
    "general:motor4_hard": "5.0",
    "general:motor4_supplier": "1.1",
    "general:ardrone_name": "My ARDrone",
    "general:flying_time": "0",
    "general:navdata_demo": "TRUE",
    "general:navdata_options": str(DEFAULT_NAVDATA_OPTIONS),
    "general:com_watchdog": "2",
    "general:video_enable": "TRUE",
    "general:vision_enable": "TRUE",
    "general:vbat_min": "9000",
    "control:altitude_max": "3000",
    "control:altitude_min": "50",
    "control:control_level": "0",
    "control:euler_angle_max": "0.20943951",
    "control:control_iphone_tilt": "0.34906584",
    "control:control_vz_max": "700.000000",
    "control:control_yaw": "1.74532926",
    "control:outdoor": "FALSE",
    "control:flight_without_shell": "FALSE",
    "control:autonomous_flight": "FALSE",
    "control:manual_trim": "FALSE",
    "control:indoor_euler_angle_max": "0.20943951",
    "control:indoor_control_vz_max": "700.000000",
    "control:indoor_control_yaw": "1.74532926",
    "control:outdoor_euler_angle_max": "0.34906584",
    "control:outdoor_control_vz_max": "1000.000000",
    "control:outdoor_control_yaw": "3.49065852",
    "control:flying_mode": "0",
    "control:hovering_range": "1000",
    "control:flight_anim": "0,0",
    "network:ssid_single_player": "ardrone2_000000",
    "network:ssid_multi_player": "ardrone2_000000",
    "network:wifi_mode": "0",
    "network:wifi_rate": "0",
    "network:owner_mac": "00:00:00:00:00:00",
    "pic:ultrasound_freq": "8",
    "pic:ultrasound_watchdog": "3",
    "pic:pic_version": "184877090",
    "video:camif_fps": "30",
    "video:codec_fps": str(VIDEO_FPS),
    "video:camif_buffers": "2",
    "video:num_trackers": "12",
    "video:video_codec": "129",
    "video:video_slices": "0",
    "video:video_live_socket": "0",
    "video:video_storage_space": "15360",
    "video:bitrate": str(VIDEO_BIT_RATE_BPS // 1000),
    "video:max_bitrate": "4000",
    "video:bitrate_control_mode": "0",
    "video:bitrate_storage": "4000",
    "video:video_channel": "0",
    "video:video_on_usb": "TRUE",
    "video:video_file_index": "1",
    "leds:leds_anim": "0,0,0",
    "detect:enemy_colors": "1",
    "detect:groundstripe_colors": "16",
    "detect:enemy_without_shell": "0",
    "detect:detect_type": "3",
    "detect:detections_select_h": "0",
    "detect:detections_select_v_hsync": "0",
    "detect:detections_select_v": "0",
    "syslog:output": "7",
    "syslog:max_size": "102400",
    "syslog:nb_files": "5",
    "userbox:userbox_cmd": "0",
    "gps:latitude": "5.0000000000000000e+02",
    "gps:longitude": "5.0000000000000000e+02",
    "gps:altitude": "0.0000000000000000e+00",
    "custom:application_id": "00000000",
    "custom:application_desc": "Default application configuration",
    "custom:profile_id": "00000000",
    "custom:profile_desc": "Default profile configuration",
    "custom:session_id": "00000000",
    "custom:session_desc": "Default session configuration",
}
"""The configuration of a factory-reset AR.Drone 2 on firmware 2.4.x, as its 5559 dump lists it (serial, SSID
and MAC made up). The server's current configuration starts here and takes every CONFIG received."""


# --- records and settings --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class NetworkConfig:
    """The simulated WiFi between drone and client, per direction. Delays are one-way, in seconds; a delay
    is `latency + U(-jitter, +jitter)`, clipped at 0 and so that no datagram overtakes the previous one.
    Defaults are a perfect network (what tests of the protocol want); the paper measures ~60 ms each way for
    commands and navdata and ~120 ms from capture to arrival for video."""

    navdata_latency_s: float = 0.0  # [s] drone -> client, navdata packets (built at t, sent at t + this)
    navdata_jitter_s: float = 0.0  # [s] half-width of the uniform jitter on the navdata delay
    navdata_loss: float = 0.0  # [0, 1) fraction of navdata packets lost (their sequence numbers are used)
    at_latency_s: float = 0.0  # [s] client -> drone, AT datagrams and navdata triggers
    at_jitter_s: float = 0.0  # [s] half-width of the uniform jitter on the AT delay
    at_loss: float = 0.0  # [0, 1) fraction of AT datagrams and triggers lost
    video_latency_s: float = 0.0  # [s] exposure (PaVE timestamp) to the record's write on TCP 5555

    def __post_init__(self) -> None:
        for name in ("navdata_latency_s", "navdata_jitter_s", "at_latency_s", "at_jitter_s", "video_latency_s"):
            value = getattr(self, name)
            if not 0.0 <= value <= MAX_LATENCY_S:
                raise ValueError(f"NetworkConfig.{name} must be in [0, {MAX_LATENCY_S}] s, got {value}")
        for name in ("navdata_loss", "at_loss"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"NetworkConfig.{name} must be in [0, 1), got {value}")


class DroneModel(Protocol):
    """What the wire server drives: the drone's behaviour. See the module docstring for the threading contract
    (all calls under the server's lock, `t` [s] since start, non-decreasing, `advance(t)` first)."""

    def advance(self, t: float) -> None:
        """Bring the model to time t (called before every other call, with the same t)."""

    def on_ref(self, value: int, t: float) -> None:
        """An accepted AT*REF with its raw input word (SDK base bits or not: bit 9 START, bit 8 SELECT)."""

    def on_pcmd(
        self,
        flag: int,
        roll: float,
        pitch: float,
        gaz: float,
        yaw: float,
        t: float,
        *,
        psi: float | None = None,
        psi_accuracy: float | None = None,
    ) -> None:
        """An accepted AT*PCMD (psi, psi_accuracy None) or AT*PCMD_MAG: flag bits, native fractions."""

    def on_ftrim(self, t: float) -> None:
        """An accepted AT*FTRIM (flat trim; the real drone acts on it only on the ground)."""

    def on_calib(self, t: float) -> None:
        """An accepted AT*CALIB (magnetometer calibration; the real drone acts on it only in flight)."""

    def on_config(self, key: str, value: str, t: float) -> None:
        """An accepted AT*CONFIG, after the server recorded it, set COMMAND_ACK and applied the navdata keys."""

    def on_at_traffic(self, t: float) -> None:
        """A datagram reached the AT port (any datagram the network did not lose): the watchdogs' input."""

    def on_reboot(self, t: float) -> None:
        """`DroneWireServer.reset_sequence()`: the drone rebooted (power-on flight state)."""

    def state_bits(self, t: float) -> ArdroneState:
        """The flight bits of ardrone_state at t: FLY, EMERGENCY, VBAT_LOW, COM_LOST, COM_WATCHDOG, ... The server
        ORs in BASE_STATE and the SERVER_STATE_BITS (its own, masked out of this value)."""

    def option(self, tag: int, t: float) -> bytes | None:
        """The packed navdata option `tag` at t (header included, SDK 2.0.1 size), or None: the zero option of
        that size (for TIME: the server's drone clock). Asked for every tag a packet carries, DEMO first."""

    def frame(self, t: float) -> npt.NDArray[np.uint8]:
        """The front camera image exposed at t: gray (360, 640) uint8 (bgr24 (360, 640, 3) is accepted too).
        The server encodes it before the next call, so the array may be reused by the model afterwards.

        A model whose image takes long to make may instead provide `prepare_frame(t) -> Callable[[], image]`:
        the server calls it under the lock (it should only capture what the exposure needs, e.g. camera poses)
        and calls the returned function outside the lock, so rendering never delays navdata or AT handling."""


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
    t: float = 0.0  # [s] time.monotonic() when it was applied (receipt + AT latency)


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


def zero_option(tag: int) -> bytes:
    """Option `tag` (0..27) at its SDK 2.0.1 size with an all-zero payload."""
    size = navdata.SDK201_OPTION_SIZES[tag]
    return tag.to_bytes(2, "little") + size.to_bytes(2, "little") + bytes(size - navdata.OPTION_HEADER_SIZE)


ZERO_OPTIONS: Final[Mapping[int, bytes]] = {tag: zero_option(tag) for tag in FULL_MODE_TAGS}
"""Every option 0..27 at its SDK 2.0.1 size, payload zero: what the server sends for values the model leaves."""


def time_option(drone_time_s: float) -> bytes:
    """The navdata time option for a drone clock reading [s] (11-bit seconds, wrapping; 21-bit microseconds)."""
    seconds = int(drone_time_s)
    micros = min(999_999, int((drone_time_s - seconds) * 1e6))
    return navdata.Time.from_parts(seconds % TIME_OPTION_WRAP_S, micros).pack()


# --- H.264 -----------------------------------------------------------------------------------------------------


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


class H264Encoder:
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
            raise ValueError(f"DroneModel.frame must return (360, 640) or (360, 640, 3) uint8, got {image.shape}")
        frame.pts = self._pts
        self._pts += 1
        return [
            (_drop_nal_types(bytes(packet), frozenset({NAL_SEI})), bool(packet.is_keyframe))
            for packet in self._ctx.encode(frame)
        ]


# --- the simulated network -------------------------------------------------------------------------------------


class _Channel:
    """One direction of the simulated WiFi for one thread: loss, then delay = latency + U(-jitter, jitter)
    clipped at 0, and never earlier than the previous datagram's (order is kept)."""

    def __init__(self, latency_s: float, jitter_s: float, loss: float, rng: random.Random) -> None:
        self._latency = latency_s
        self._jitter = jitter_s
        self._loss = loss
        self._rng = rng
        self._last_due = -math.inf

    def admit(self, t: float) -> float | None:
        """The monotonic time a datagram entering at `t` comes out, or None if the network loses it."""
        if self._loss > 0.0 and self._rng.random() < self._loss:
            return None
        delay = self._latency
        if self._jitter > 0.0:
            delay = max(0.0, delay + self._rng.uniform(-self._jitter, self._jitter))
        due = max(t + delay, self._last_due)
        self._last_due = due
        return due


# --- TCP 5559 and 5551 -----------------------------------------------------------------------------------------


def _close_quietly(sock: socket.socket | None) -> None:
    if sock is None:
        return
    with contextlib.suppress(OSError):
        sock.shutdown(socket.SHUT_RDWR)
    sock.close()


class _TcpConn:
    """A non-blocking TCP connection with an output buffer (control port client, FTP control connection)."""

    def __init__(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        self.sock = sock
        self.out = bytearray()
        self.inbuf = bytearray()
        self.closed = False
        self.close_when_flushed = False

    def flush(self) -> None:
        try:
            sent = self.sock.send(self.out)
        except BlockingIOError:
            return
        except OSError:
            self.close()
            return
        del self.out[:sent]
        if not self.out and self.close_when_flushed:
            self.close()

    def read(self) -> bytes:
        """What the peer sent (b"" and closed on EOF or error)."""
        try:
            data = self.sock.recv(TCP_RECV_BYTES)
        except BlockingIOError:
            return b""
        except OSError:
            data = b""
        if not data:
            self.close()
        return data

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            _close_quietly(self.sock)


class _FtpSession:
    """One FTP control connection: enough of RFC 959 for a client (ftplib, CV Drone) to fetch a small file in
    passive mode — USER, PASS, TYPE, PASV, RETR, SIZE, SYST, PWD, CWD, NOOP, QUIT; anything else gets 502."""

    def __init__(self, sock: socket.socket, address: str, files: Mapping[str, bytes]) -> None:
        self.conn = _TcpConn(sock)
        self.address = address
        self.files = files
        self.pasv: socket.socket | None = None  # listener of the data connection
        self.retr: bytes | None = None  # file to send when the data connection is accepted
        self.reply(220, "dronestab simulated AR.Drone 2 FTP")

    def reply(self, code: int, text: str) -> None:
        self.conn.out += f"{code} {text}\r\n".encode()

    def on_input(self, data: bytes) -> None:
        self.conn.inbuf += data
        while (end := self.conn.inbuf.find(b"\n")) >= 0 and not self.conn.close_when_flushed:
            line = bytes(self.conn.inbuf[:end]).decode("latin-1").strip("\r\n\x00 ")
            del self.conn.inbuf[: end + 1]
            self._command(line)
        if len(self.conn.inbuf) > FTP_MAX_LINE_BYTES:
            logger.info("FTP command line over %d bytes: session closed", FTP_MAX_LINE_BYTES)
            self.close()

    def _command(self, line: str) -> None:
        verb, _, arg = line.partition(" ")
        verb = verb.upper()
        name = arg.strip().lstrip("/")
        if verb == "USER":
            self.reply(331, "Please specify the password.")
        elif verb == "PASS":
            self.reply(230, "Login successful.")
        elif verb == "TYPE":
            self.reply(200, "Switching to Binary mode." if arg.strip().upper() == "I" else "Type set.")
        elif verb == "SYST":
            self.reply(215, "UNIX Type: L8")
        elif verb == "PWD":
            self.reply(257, '"/" is the current directory')
        elif verb == "CWD":
            self.reply(250, "Directory successfully changed.")
        elif verb == "NOOP":
            self.reply(200, "NOOP ok.")
        elif verb == "SIZE":
            if name in self.files:
                self.reply(213, str(len(self.files[name])))
            else:
                self.reply(550, "Could not get file size.")
        elif verb == "PASV":
            self._open_pasv()
        elif verb == "RETR":
            if name not in self.files:
                self.reply(550, "Failed to open file.")
            elif self.pasv is None:
                self.reply(425, "Use PASV first.")
            else:
                content = self.files[name]
                self.reply(150, f"Opening BINARY mode data connection for {name} ({len(content)} bytes).")
                self.retr = content
                self.on_pasv_readable()  # the client connects before it sends RETR: usually there already
        elif verb == "QUIT":
            self.reply(221, "Goodbye.")
            self.conn.close_when_flushed = True
        else:
            self.reply(502, "Command not implemented.")

    def _open_pasv(self) -> None:
        _close_quietly(self.pasv)
        self.pasv = None
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            listener.bind((self.address, 0))
            listener.listen(1)
            listener.setblocking(False)
        except OSError as exc:
            listener.close()
            self.reply(425, f"Cannot open data connection: {exc}")
            return
        self.pasv = listener
        host, port = listener.getsockname()[:2]
        numbers = ",".join([*str(host).split("."), str(port >> 8), str(port & 0xFF)])
        self.reply(227, f"Entering Passive Mode ({numbers}).")

    def on_pasv_readable(self) -> None:
        """Accept the data connection if it is there and a RETR waits for it: send the file, close."""
        if self.pasv is None or self.retr is None:
            return
        try:
            data_sock, _ = self.pasv.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self.reply(425, f"Cannot open data connection: {exc}")
            self._close_pasv()
            return
        try:
            data_sock.settimeout(FTP_DATA_TIMEOUT_S)
            data_sock.sendall(self.retr)
        except OSError as exc:
            self.reply(426, f"Connection closed; transfer aborted: {exc}")
        else:
            self.reply(226, "Transfer complete.")
        finally:
            _close_quietly(data_sock)
            self._close_pasv()

    def _close_pasv(self) -> None:
        _close_quietly(self.pasv)
        self.pasv = None
        self.retr = None

    def close(self) -> None:
        self._close_pasv()
        self.conn.close()


def _is_loopback(address: str) -> bool:
    try:
        return ipaddress.ip_address(address).is_loopback
    except ValueError:  # a host name
        try:
            return ipaddress.ip_address(socket.gethostbyname(address)).is_loopback
        except (OSError, ValueError):
            return False


# --- the drone side without sockets ----------------------------------------------------------------------------


class NavdataTick(NamedTuple):
    """What one navdata period of `DroneEndpoint.build_navdata` produced."""

    mono: float  # [s] endpoint clock when built
    packet: bytes | None  # None: no client has triggered yet, or navdata is paused
    client: tuple[str, int] | None  # where it goes (the last trigger's source)
    rate_hz: float  # [Hz] the packet rate of the current navdata mode


class PaveVideoEncoder:
    """Camera images -> PaVE records as the drone's video thread makes them: H.264 (`H264Encoder`), one record
    per access unit, numbered from 1, stamped with the drone clock at exposure, with the firmware's running
    stream byte position (which leaves the SPS/PPS bytes of IDR records out)."""

    def __init__(self, fps: int, bit_rate: int, header_size: int = pave.PAVE_HEADER_SIZE_FIRMWARE) -> None:
        self._h264 = H264Encoder(fps, bit_rate)
        self.header_size = header_size
        self.frame_index = 0
        self.stream_position = 0

    def encode(self, image: npt.NDArray[np.uint8], drone_time_s: float) -> list[tuple[bytes, bool]]:
        """One image exposed at drone clock `drone_time_s` [s] -> [(PaVE record, is IDR)] (one with our x264)."""
        timestamp_ms = int(drone_time_s * 1000.0) % PAVE_TIMESTAMP_WRAP
        records = []
        for unit, is_idr in self._h264.encode(image):
            record = pave.build_record(
                unit,
                frame_type=pave.FrameType.IDR if is_idr else pave.FrameType.P,
                frame_number=(self.frame_index + 1) & 0xFFFFFFFF,
                timestamp_ms=timestamp_ms,
                stream_byte_position=self.stream_position,
                header_size=self.header_size,
                encoded_height=VIDEO_ENCODED_HEIGHT,
            )
            header = pave.PaveHeader.unpack(record)
            # Real firmware leaves the SPS/PPS bytes of IDR records out of the position.
            self.stream_position += len(unit) - header.header1_size - header.header2_size
            records.append((record, is_idr))
        self.frame_index += 1
        return records


class DroneEndpoint:
    """The drone's side of the protocol with no sockets: AT datagrams in (`receive_at`: parsing, the sequence
    rule, CONFIG with navdata_demo / navdata_options and the ack bit, CTRL, the model's `on_*` calls), navdata
    triggers in (`receive_trigger`), navdata packets out (`build_navdata`: bootstrap / demo / full, from the
    model's options), camera frames out (`video_frame`: PaVE records). `DroneWireServer` puts it on sockets
    and threads; the mock link (`services/link/mock.py`) calls it in process.

    Time: `clock()` [s] is the endpoint's monotonic clock (time.monotonic by default; a stepped clock for
    lock-step runs); model time t is `clock() - t_start`, never decreasing. All model calls are made with
    the endpoint's lock held (see the module docstring's threading contract); `receive_*`, `build_navdata`,
    `video_frame`, `locked`, `state` and the hooks may be called from any thread.
    """

    def __init__(
        self,
        model: DroneModel,
        *,
        video: bool = True,
        control: bool = False,
        bootstrap_rate_hz: float = BOOTSTRAP_RATE_HZ,
        demo_rate_hz: float = DEMO_RATE_HZ,
        full_rate_hz: float = FULL_RATE_HZ,
        video_fps: int = VIDEO_FPS,
        video_bit_rate: int = VIDEO_BIT_RATE_BPS,
        video_header_size: int = pave.PAVE_HEADER_SIZE_FIRMWARE,
        drone_clock_start_s: float = DRONE_CLOCK_START_S,
        default_config: Mapping[str, str] | None = None,
        firmware_version: str = FIRMWARE_VERSION,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if video_header_size not in (pave.PAVE_HEADER_SIZE_SDK, pave.PAVE_HEADER_SIZE_FIRMWARE):
            raise ValueError(f"video_header_size must be 64 or 68, got {video_header_size}")
        for name, rate in (("demo_rate_hz", demo_rate_hz), ("full_rate_hz", full_rate_hz),
                           ("bootstrap_rate_hz", bootstrap_rate_hz), ("video_fps", video_fps)):  # fmt: skip
            if not rate > 0:
                raise ValueError(f"{name} must be > 0, got {rate}")
        self.model = model
        self.video_enabled = video  # sets the CAMERA state bit
        self.control_enabled = control  # queue config dumps (AT*CTRL=4) for a control-port client
        # Rates may be changed while running (read once per period).
        self.bootstrap_rate_hz = bootstrap_rate_hz
        self.demo_rate_hz = demo_rate_hz
        self.full_rate_hz = full_rate_hz
        self.video_fps = video_fps
        self.video_bit_rate = video_bit_rate
        self.video_header_size = video_header_size
        self.drone_clock_start_s = drone_clock_start_s
        self.firmware_version = firmware_version
        self.clock = clock
        self._default_config: dict[str, str] = {
            **DEFAULT_CONFIG,
            "general:num_version_soft": firmware_version,
            "video:codec_fps": str(video_fps),
            "video:bitrate": str(video_bit_rate // 1000),
            **(default_config or {}),
        }
        # Records for tests and the fault log (the newest RECORD_MAX of each).
        self.received: deque[tuple[float, bytes]] = deque(maxlen=RECORD_MAX)  # (clock() when applied, AT datagram)
        self.commands: deque[at.AtCommand] = deque(maxlen=RECORD_MAX)  # every parsed AT command, accepted or not
        self.applied: deque[at.AtCommand] = deque(maxlen=RECORD_MAX)  # the commands whose sequence was accepted
        self.malformed_commands = 0  # segments parse_at_datagram skipped, or commands with bad arguments
        self.rejected_datagrams = 0  # datagrams over 1024 bytes (rejected whole)
        self.config: dict[str, str] = {}  # every applied AT*CONFIG key -> value (last wins)
        self.config_ids: tuple[str | int, ...] | None = None  # last AT*CONFIG_IDS arguments
        self.last_pcmd: Pcmd | None = None
        self.ftrim_count = 0
        self.calib_count = 0
        self.comwdg_count = 0
        self.navdata_triggers: deque[tuple[float, tuple[str, int], bytes]] = deque(maxlen=RECORD_MAX)  # (t, from, data)
        self.navdata_client: tuple[str, int] | None = None  # where navdata goes (last trigger's source)
        self.config_dump_requests = 0  # AT*CTRL=n,4,0 applied
        self.video_stats = VideoStats()
        # Called (under the lock: must not block) with every applied PCMD, e.g. to log what reached the drone.
        self.on_pcmd: Callable[[Pcmd], None] | None = None

        self._lock = threading.Lock()
        self._control_requests: deque[bytes] = deque()  # config dumps for the tcp thread (under the lock)
        self._t_start = clock()
        self._last_t = 0.0
        self._pause_until = 0.0
        self._current_config: dict[str, str] = dict(self._default_config)
        self._reset_protocol_locked()

    # --- state owned by the lock ---------------------------------------------------------------------------------

    def _reset_protocol_locked(self) -> None:
        """Power-on protocol state: bootstrap navdata, default options, ack clear, fresh AT sequence counter."""
        self._sequence = 1
        self._mode = NavdataMode.BOOTSTRAP
        self._navdata_options = DEFAULT_NAVDATA_OPTIONS
        self._ack = False
        self._last_seq = SEQ_NONE_ACCEPTED

    def _power_on_locked(self) -> None:
        """Model time 0 is now; power-on protocol state."""
        self._t_start = self.clock()
        self._last_t = 0.0
        self._pause_until = 0.0
        self._reset_protocol_locked()

    def _now_locked(self) -> tuple[float, float]:
        """(clock(), model time t [s] since start, never decreasing)."""
        mono = self.clock()
        t = max(self._last_t, mono - self._t_start)
        self._last_t = t
        return mono, t

    def power_on(self) -> DroneEndpoint:
        """Start the endpoint's time (t = 0 now) in the power-on protocol state (the wire server does this in
        `start()`)."""
        with self._lock:
            self._power_on_locked()
        return self

    # --- clocks and the model ------------------------------------------------------------------------------------

    @property
    def t_start(self) -> float:
        """[s] clock() at start: model time t is clock() - t_start."""
        return self._t_start

    def drone_time_s(self, now: float | None = None) -> float:
        """[s] the drone clock (navdata time option and PaVE timestamps) at clock() time `now`."""
        return self.drone_clock_start_s + ((self.clock() if now is None else now) - self._t_start)

    @contextlib.contextmanager
    def locked(self) -> Iterator[float]:
        """Hold the lock with the model advanced to now; yields t. For reading or changing the model from
        another thread consistently with the protocol threads (keep it short: they wait)."""
        with self._lock:
            _, t = self._now_locked()
            self.model.advance(t)
            yield t

    # --- read-only views -----------------------------------------------------------------------------------------

    @property
    def state(self) -> ArdroneState:
        """The ardrone_state word a packet built now would carry."""
        with self._lock:
            _, t = self._now_locked()
            self.model.advance(t)
            return self._state_locked(t)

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
    def configuration(self) -> dict[str, str]:
        """The drone's current configuration (defaults + every CONFIG received), as the 5559 dump lists it."""
        with self._lock:
            return dict(self._current_config)

    # --- fault hooks ---------------------------------------------------------------------------------------------

    def pause_navdata(self, seconds: float) -> None:
        """Build no navdata for `seconds` (triggers are still recorded), e.g. to make a client re-trigger.
        Packets already in the simulated network still arrive."""
        with self._lock:
            self._pause_until = self.clock() + seconds

    def reset_sequence(self) -> None:
        """Simulate a reboot: navdata sequence back to 1, bootstrap mode, default navdata options, ack clear, AT
        sequence counter fresh, and `DroneModel.on_reboot`. The navdata client is kept (packets keep flowing to
        it, so a client sees the sequence jump back), and so are the test records and the configuration."""
        with self._lock:
            _, t = self._now_locked()
            self.model.advance(t)
            self._reset_protocol_locked()
            self.model.on_reboot(t)

    # --- state word ----------------------------------------------------------------------------------------------

    def _state_locked(self, t: float) -> ArdroneState:
        word = BASE_STATE | (self.model.state_bits(t) & ~SERVER_STATE_BITS)
        if self._mode == NavdataMode.BOOTSTRAP:
            word |= ArdroneState.NAVDATA_BOOTSTRAP | ArdroneState.NAVDATA_DEMO  # as the real 0x4F800C10
        else:
            if self._mode == NavdataMode.DEMO:
                word |= ArdroneState.NAVDATA_DEMO
            if self.video_enabled:
                word |= ArdroneState.CAMERA
        if self._ack:
            word |= ArdroneState.COMMAND_ACK
        return ArdroneState(word)

    # --- AT commands ---------------------------------------------------------------------------------------------

    def receive_at(self, data: bytes) -> None:
        """One AT datagram reaches the drone now: record it, feed the watchdog, parse, apply what the sequence
        rule accepts."""
        with self._lock:
            mono, t = self._now_locked()
            model = self.model
            model.advance(t)
            self.received.append((mono, data))
            model.on_at_traffic(t)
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
                    self._apply_locked(command, mono, t)
                except LinkProtocolError as exc:
                    self.malformed_commands += 1
                    logger.debug("AT*%s with bad arguments %r: %s", command.name, command.args, exc)

    def _apply_locked(self, command: at.AtCommand, mono: float, t: float) -> None:
        name = command.name
        model = self.model
        if name == "REF":
            model.on_ref(command.int_arg(0), t)
        elif name in ("PCMD", "PCMD_MAG"):
            mag = name == "PCMD_MAG"
            pcmd = Pcmd(
                flag=command.int_arg(0),
                roll=command.float_arg(1),
                pitch=command.float_arg(2),
                gaz=command.float_arg(3),
                yaw=command.float_arg(4),
                psi=command.float_arg(5) if mag else None,
                psi_accuracy=command.float_arg(6) if mag else None,
                t=mono,
            )
            self.last_pcmd = pcmd
            if self.on_pcmd is not None:
                self.on_pcmd(pcmd)
            model.on_pcmd(
                pcmd.flag, pcmd.roll, pcmd.pitch, pcmd.gaz, pcmd.yaw, t, psi=pcmd.psi, psi_accuracy=pcmd.psi_accuracy
            )
        elif name == "FTRIM":
            self.ftrim_count += 1
            model.on_ftrim(t)
        elif name == "CALIB":
            self.calib_count += 1
            model.on_calib(t)
        elif name == "CONFIG":
            self._on_config_locked(command, t)
        elif name == "CONFIG_IDS":
            self.config_ids = command.args
        elif name == "COMWDG":
            self.comwdg_count += 1
        elif name == "CTRL":
            mode = command.int_arg(0)
            if mode in CTRL_ACK_MODES:
                self._ack = False
            elif mode == at.CtrlMode.CFG_GET:
                self.config_dump_requests += 1
                if self.control_enabled:
                    self._control_requests.append(self._config_dump_locked())
            else:
                logger.debug("AT*CTRL mode %d not implemented", mode)
        else:
            logger.debug("AT*%s ignored", name)

    def _on_config_locked(self, command: at.AtCommand, t: float) -> None:
        if len(command.args) < 2 or not all(isinstance(arg, str) for arg in command.args[:2]):
            raise AtParseError(f"AT*CONFIG needs two quoted arguments, got {command.args!r}")
        key, value = str(command.args[0]), str(command.args[1])
        self.config[key] = value
        self._current_config[key] = value
        self._ack = True  # every CONFIG sets COMMAND_ACK, even one nothing acts on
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
        self.model.on_config(key, value, t)

    def _config_dump_locked(self) -> bytes:
        text = "".join(f"{key} = {value}\n" for key, value in self._current_config.items())
        return text.encode("utf-8", errors="replace") + b"\0"

    # --- navdata -------------------------------------------------------------------------------------------------

    def receive_trigger(self, source: tuple[str, int], data: bytes) -> None:
        """A datagram reached the navdata port from `source` now: navdata goes there from the next packet."""
        with self._lock:
            self.navdata_triggers.append((self.clock(), source, data))
            if source != self.navdata_client:
                logger.info("navdata client %s:%d", *source)
            self.navdata_client = source

    def build_navdata(self) -> NavdataTick:
        """Advance the model to now and build the packet of this navdata period (if there is a client and navdata
        is not paused); the caller schedules the next period at `rate_hz`."""
        with self._lock:
            mono, t = self._now_locked()
            self.model.advance(t)
            rate = {
                NavdataMode.BOOTSTRAP: self.bootstrap_rate_hz,
                NavdataMode.DEMO: self.demo_rate_hz,
                NavdataMode.FULL: self.full_rate_hz,
            }[self._mode]
            client = self.navdata_client
            packet = self._build_packet_locked(t) if client is not None and mono >= self._pause_until else None
        return NavdataTick(mono, packet, client, rate)

    def _build_packet_locked(self, t: float) -> bytes:
        word = int(self._state_locked(t))
        sequence = self._sequence
        self._sequence = (self._sequence + 1) & 0xFFFFFFFF
        if self._mode == NavdataMode.BOOTSTRAP:
            return navdata.build_bootstrap_packet(word, sequence)
        if self._mode == NavdataMode.FULL:
            tags: Sequence[int] = FULL_MODE_TAGS
        else:
            mask = self._navdata_options | (1 << OptionTag.DEMO)
            tags = [tag for tag in FULL_MODE_TAGS if mask & (1 << tag)]
        options = [self._option_locked(tag, t) for tag in tags]
        return navdata.build_packet(word, sequence, VISION_DEFINED, options)

    def _option_locked(self, tag: int, t: float) -> bytes:
        data = self.model.option(tag, t)
        if data is not None:
            return data
        if tag == OptionTag.TIME:
            return time_option(self.drone_clock_start_s + t)
        return ZERO_OPTIONS[tag]

    # --- video ---------------------------------------------------------------------------------------------------

    def video_encoder(self) -> PaveVideoEncoder:
        """A fresh encoder with this drone's video settings (one per stream, kept across clients)."""
        return PaveVideoEncoder(self.video_fps, self.video_bit_rate, self.video_header_size)

    def video_frame(self, encoder: PaveVideoEncoder) -> tuple[float, list[tuple[bytes, bool]]]:
        """Expose one camera frame now: advance the model, capture under the lock, render outside it (models with
        `prepare_frame`), encode. Returns (exposure on clock() [s], [(PaVE record, is IDR)]), stamped with the
        drone clock at exposure; the caller delivers the records `video_latency_s` later."""
        t0 = time.perf_counter()
        prepare = getattr(self.model, "prepare_frame", None)
        with self._lock:
            exposure, t = self._now_locked()
            self.model.advance(t)
            if prepare is None:
                image = self.model.frame(t)
            else:
                render = prepare(t)  # under the lock: capture the camera pose(s) only
        if prepare is not None:
            image = render()  # outside the lock: rendering never delays navdata or AT commands
        records = encoder.encode(image, self.drone_clock_start_s + t)
        elapsed = time.perf_counter() - t0
        self.video_stats.frames_encoded += 1
        self.video_stats.encode_s_total += elapsed
        self.video_stats.encode_s_max = max(self.video_stats.encode_s_max, elapsed)
        return exposure, records


# --- the server ------------------------------------------------------------------------------------------------


class DroneWireServer(DroneEndpoint):
    """The drone side of the AR.Drone 2 wire protocol for one `DroneModel`: a `DroneEndpoint` on sockets and
    threads (see the module docstring).

    Ports given as 0 are picked by the OS at `start()`; the attributes `navdata_port`, `at_port`, `video_port`,
    `control_port`, `ftp_port` then hold the bound ports. `video`, `control`, `ftp` turn the TCP services on
    5555, 5559, 5551 off; FTP is only ever served on a loopback address. Bind each drone to its own address
    (127.0.0.N) to run several at the standard ports. Use as a context manager or call `start()` / `stop()`.
    The endpoint clock is time.monotonic (the threads schedule on it).
    """

    def __init__(
        self,
        model: DroneModel,
        address: str = DEFAULT_ADDRESS,
        *,
        navdata_port: int = NAVDATA_PORT,
        at_port: int = AT_PORT,
        video_port: int = VIDEO_PORT,
        control_port: int = CONTROL_PORT,
        ftp_port: int = FTP_PORT,
        video: bool = True,
        control: bool = True,
        ftp: bool = True,
        bootstrap_rate_hz: float = BOOTSTRAP_RATE_HZ,
        demo_rate_hz: float = DEMO_RATE_HZ,
        full_rate_hz: float = FULL_RATE_HZ,
        video_fps: int = VIDEO_FPS,
        video_bit_rate: int = VIDEO_BIT_RATE_BPS,
        video_header_size: int = pave.PAVE_HEADER_SIZE_FIRMWARE,
        latency: NetworkConfig | None = None,
        seed: int = 0,
        drone_clock_start_s: float = DRONE_CLOCK_START_S,
        default_config: Mapping[str, str] | None = None,
        firmware_version: str = FIRMWARE_VERSION,
        thread_prefix: str = "wire",
    ) -> None:
        super().__init__(
            model,
            video=video,
            control=control,
            bootstrap_rate_hz=bootstrap_rate_hz,
            demo_rate_hz=demo_rate_hz,
            full_rate_hz=full_rate_hz,
            video_fps=video_fps,
            video_bit_rate=video_bit_rate,
            video_header_size=video_header_size,
            drone_clock_start_s=drone_clock_start_s,
            default_config=default_config,
            firmware_version=firmware_version,
            clock=time.monotonic,
        )
        self.address = address
        self.navdata_port = navdata_port
        self.at_port = at_port
        self.video_port = video_port
        self.control_port = control_port
        self.ftp_port = ftp_port
        self.ftp_enabled = ftp and _is_loopback(address)
        if ftp and not self.ftp_enabled:
            logger.warning("FTP is served on loopback addresses only: none on %s", address)
        self.latency = latency if latency is not None else NetworkConfig()
        self.seed = seed
        self.thread_prefix = thread_prefix
        self.files: dict[str, bytes] = {"version.txt": f"{firmware_version}\n".encode("ascii")}  # FTP root
        self.navdata_sent = 0  # packets sent (raw injections excluded)
        self.navdata_lost = 0  # packets built but lost by the simulated network
        self.at_lost = 0  # AT datagrams and triggers lost by the simulated network
        self.config_dumps_sent = 0  # dumps queued to a connected control-port client
        self.control_connections = 0  # TCP 5559 connections accepted
        self.ftp_sessions = 0  # TCP 5551 connections accepted
        self.faults = WireFaults(seed)  # scripted faults (services/sim/faults.py), consulted packet by packet

        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._nav_sock: socket.socket | None = None
        self._at_sock: socket.socket | None = None
        self._video_listener: socket.socket | None = None
        self._control_listener: socket.socket | None = None
        self._ftp_listener: socket.socket | None = None
        self._video_requests: deque[tuple[str, bytes, threading.Event]] = deque()
        self._video_connected = False

    # --- lifecycle -----------------------------------------------------------------------------------------------

    def start(self) -> DroneWireServer:
        """Bind the sockets, start the threads. Raises OSError if a port is taken (nothing is left open)."""
        if self._threads:
            raise RuntimeError("DroneWireServer already started")
        self._stop.clear()
        try:
            self._nav_sock = self._udp(self.navdata_port)
            self.navdata_port = self._nav_sock.getsockname()[1]
            self._at_sock = self._udp(self.at_port)
            self._at_sock.setblocking(False)  # drained in bursts by the AT thread
            self.at_port = self._at_sock.getsockname()[1]
            if self.video_enabled:
                self._video_listener = self._tcp_listener(self.video_port)
                self.video_port = self._video_listener.getsockname()[1]
            if self.control_enabled:
                self._control_listener = self._tcp_listener(self.control_port)
                self.control_port = self._control_listener.getsockname()[1]
            if self.ftp_enabled:
                self._ftp_listener = self._tcp_listener(self.ftp_port)
                self.ftp_port = self._ftp_listener.getsockname()[1]
        except OSError:
            self._close_sockets()
            raise
        self.power_on()
        targets: list[tuple[str, Callable[[], None]]] = [("navdata", self._navdata_loop), ("at", self._at_loop)]
        if self.video_enabled:
            targets.append(("video", self._video_loop))
        if self.control_enabled or self.ftp_enabled:
            targets.append(("tcp", self._tcp_loop))
        for name, target in targets:
            thread = threading.Thread(target=self._guard(target), name=f"{self.thread_prefix}-{name}", daemon=True)
            self._threads.append(thread)
            thread.start()
        logger.info(
            "AR.Drone 2 wire server on %s: navdata udp %d, at udp %d, video tcp %s, control tcp %s, ftp tcp %s",
            self.address, self.navdata_port, self.at_port, self.video_port if self.video_enabled else "off",
            self.control_port if self.control_enabled else "off", self.ftp_port if self.ftp_enabled else "off",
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

    def __enter__(self) -> DroneWireServer:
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

    def _tcp_listener(self, port: int) -> socket.socket:
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind((self.address, port))
            listener.listen(TCP_BACKLOG)
            listener.setblocking(False)
        except OSError:
            listener.close()
            raise
        return listener

    def _close_sockets(self) -> None:
        for sock in (self._nav_sock, self._at_sock, self._video_listener, self._control_listener, self._ftp_listener):
            if sock is not None:
                sock.close()
        self._nav_sock = self._at_sock = self._video_listener = self._control_listener = self._ftp_listener = None

    def _guard(self, target: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            try:
                target()
            except Exception:
                logger.exception("%s crashed", threading.current_thread().name)

        return run

    # --- read-only views -----------------------------------------------------------------------------------------

    @property
    def video_client_connected(self) -> bool:
        return self._video_connected

    # --- fault hooks ---------------------------------------------------------------------------------------------

    def send_raw_navdata(self, data: bytes) -> bool:
        """Send `data` now (no simulated latency or loss) as one datagram from the navdata port to the current
        client (corrupt-packet tests). Returns False when no client has triggered yet or the send failed."""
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

    # --- AT commands ---------------------------------------------------------------------------------------------

    def _at_loop(self) -> None:
        sock = self._at_sock
        assert sock is not None
        latency = self.latency
        channel = _Channel(latency.at_latency_s, latency.at_jitter_s, latency.at_loss, random.Random(f"{self.seed}:at"))
        inbox: deque[tuple[float, bytes]] = deque()  # (due monotonic, datagram), in order
        while not self._stop.is_set():
            now = time.monotonic()
            timeout = min(max(inbox[0][0] - now, 0.0), POLL_S) if inbox else POLL_S
            readable, _, _ = select.select([sock], [], [], timeout)
            for _ in range(AT_DRAIN_DATAGRAMS if readable else 0):  # drain bursts before the buffer overflows
                try:
                    data, _addr = sock.recvfrom(UDP_RECV_BYTES)
                except BlockingIOError:
                    break
                except OSError as exc:
                    logger.debug("AT recv: %s", exc)
                    break
                if self.faults.drop_uplink(time.monotonic()):
                    continue
                due = channel.admit(time.monotonic())
                if due is None:
                    self.at_lost += 1
                else:
                    inbox.append((due, data))
            while inbox and inbox[0][0] <= time.monotonic():
                self.receive_at(inbox.popleft()[1])

    # --- navdata -------------------------------------------------------------------------------------------------

    def _navdata_loop(self) -> None:
        sock = self._nav_sock
        assert sock is not None
        latency = self.latency
        downlink = _Channel(
            latency.navdata_latency_s,
            latency.navdata_jitter_s,
            latency.navdata_loss,
            random.Random(f"{self.seed}:navdata"),
        )
        uplink = _Channel(  # triggers travel the client -> drone direction, as AT datagrams do
            latency.at_latency_s, latency.at_jitter_s, latency.at_loss, random.Random(f"{self.seed}:trigger")
        )
        outbox: deque[tuple[float, bytes, tuple[str, int]]] = deque()  # (due monotonic, packet, client)
        triggers: deque[tuple[float, tuple[str, int], bytes]] = deque()  # (due monotonic, source, datagram)
        next_build = time.monotonic()
        while not self._stop.is_set():
            wake = min(next_build, outbox[0][0] if outbox else math.inf, triggers[0][0] if triggers else math.inf)
            timeout = min(max(wake - time.monotonic(), 0.0), POLL_S)
            readable, _, _ = select.select([sock], [], [], timeout)
            if readable:
                try:
                    data, addr = sock.recvfrom(UDP_RECV_BYTES)
                except OSError as exc:  # e.g. ICMP port unreachable from an earlier send
                    logger.debug("navdata recv: %s", exc)
                else:
                    due = None if self.faults.drop_uplink(time.monotonic()) else uplink.admit(time.monotonic())
                    if due is None:
                        self.at_lost += 1
                    else:
                        triggers.append((due, (str(addr[0]), int(addr[1])), data))
            while triggers and triggers[0][0] <= time.monotonic():
                _, source, data = triggers.popleft()
                self.receive_trigger(source, data)
            now = time.monotonic()
            if now >= next_build:
                tick = self.build_navdata()
                if tick.packet is not None and tick.client is not None:
                    due = downlink.admit(tick.mono)
                    if due is None:
                        self.navdata_lost += 1
                    else:
                        outbox.append((due, tick.packet, tick.client))
                next_build += 1.0 / tick.rate_hz
                if next_build < now:  # late (or the mode changed): no burst to catch up
                    next_build = now + 1.0 / tick.rate_hz
            while outbox and outbox[0][0] <= time.monotonic():
                _, packet_out, to = outbox.popleft()
                if self.faults.drop_navdata(time.monotonic()):
                    continue
                try:
                    sock.sendto(packet_out, to)
                    self.navdata_sent += 1
                except OSError as exc:
                    logger.debug("navdata send to %s: %s", to, exc)
            garbage = self.faults.garbage_datagrams(time.monotonic())
            if garbage and (client := self.navdata_client) is not None:
                for data in garbage:
                    try:
                        sock.sendto(data, client)
                    except OSError as exc:
                        logger.debug("garbage datagram to %s: %s", client, exc)

    # --- video ---------------------------------------------------------------------------------------------------

    def _video_loop(self) -> None:
        listener = self._video_listener
        assert listener is not None
        encoder = self.video_encoder()
        period = 1.0 / self.video_fps
        delay = self.latency.video_latency_s
        client: socket.socket | None = None
        pending = bytearray()
        outbox: deque[tuple[float, bytes, bool]] = deque()  # (due monotonic, PaVE record, is IDR): encoded
        await_idr = False  # after a dropped record, P frames would not decode: wait for the next IDR
        faults = self.faults
        next_frame = time.monotonic()

        def close_client() -> None:
            nonlocal client
            _close_quietly(client)
            client = None
            pending.clear()
            self._video_connected = False

        def release_due() -> None:
            """Move the records whose write time has come to the client's buffer (or drop them)."""
            nonlocal await_idr
            while outbox and outbox[0][0] <= time.monotonic():
                _, record, is_idr = outbox.popleft()
                if client is None:
                    continue
                now = time.monotonic()
                if faults.video_blocked(now):  # a WiFi cut: the record never leaves the drone
                    faults.count_video_dropped()
                    await_idr = True
                    continue
                if is_idr:
                    await_idr = False
                if await_idr or len(pending) > MAX_VIDEO_BACKLOG_BYTES:
                    await_idr = True
                    self.video_stats.frames_dropped += 1
                    continue
                pending.extend(faults.garbage_video(now))
                pending.extend(faults.corrupt_record(record, now))
                self.video_stats.frames_queued += 1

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
                wake = min(next_frame, outbox[0][0] if outbox else math.inf)
                timeout = min(max(wake - time.monotonic(), 0.0), POLL_S)
                rlist: list[socket.socket] = [listener] + ([client] if client is not None else [])
                stalled = faults.video_blocked(time.monotonic())
                wlist: list[socket.socket] = [client] if client is not None and pending and not stalled else []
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
                release_due()
                now = time.monotonic()
                if now < next_frame:
                    continue
                next_frame += period
                if next_frame < now:  # fell behind: skip frame slots rather than burst
                    next_frame = now + period
                exposure, records = self.video_frame(encoder)
                for record, is_idr in records:
                    outbox.append((exposure + delay, record, is_idr))
                release_due()
        finally:
            close_client()

    # --- TCP 5559 (control) and 5551 (FTP) -----------------------------------------------------------------------

    def _tcp_loop(self) -> None:
        control_listener = self._control_listener
        ftp_listener = self._ftp_listener
        control_clients: list[_TcpConn] = []
        sessions: list[_FtpSession] = []
        try:
            while not self._stop.is_set():
                with self._lock:
                    dumps = list(self._control_requests)
                    self._control_requests.clear()
                for dump in dumps:
                    if not control_clients:
                        logger.info("AT*CTRL=4 with no client on the control port: config dump not sent")
                    for conn in control_clients:
                        conn.out += dump
                        self.config_dumps_sent += 1
                rlist: list[socket.socket] = [s for s in (control_listener, ftp_listener) if s is not None]
                rlist += [conn.sock for conn in control_clients]
                rlist += [s.conn.sock for s in sessions]
                rlist += [s.pasv for s in sessions if s.pasv is not None and s.retr is not None]
                wlist = [c.sock for c in control_clients if c.out] + [s.conn.sock for s in sessions if s.conn.out]
                readable, writable, _ = select.select(rlist, wlist, [], POLL_S)
                ready = set(readable)
                if control_listener is not None and control_listener in ready:
                    with contextlib.suppress(BlockingIOError, InterruptedError):
                        sock, addr = control_listener.accept()
                        control_clients.append(_TcpConn(sock))
                        self.control_connections += 1
                        logger.info("control client %s:%d", *addr)
                if ftp_listener is not None and ftp_listener in ready:
                    with contextlib.suppress(BlockingIOError, InterruptedError):
                        sock, addr = ftp_listener.accept()
                        sessions.append(_FtpSession(sock, self.address, self.files))
                        self.ftp_sessions += 1
                        logger.info("ftp client %s:%d", *addr)
                for conn in control_clients:
                    if conn.sock in ready:
                        conn.read()  # nothing is expected from the client; EOF closes
                for session in sessions:
                    if session.conn.sock in ready and (data := session.conn.read()):
                        session.on_input(data)
                    if session.pasv is not None and session.pasv in ready:
                        session.on_pasv_readable()
                flush = set(writable)
                for conn in [*control_clients, *(s.conn for s in sessions)]:
                    if conn.sock in flush and not conn.closed:
                        conn.flush()
                for session in sessions:
                    if session.conn.closed:
                        session.close()
                control_clients = [c for c in control_clients if not c.closed]
                sessions = [s for s in sessions if not s.conn.closed]
        finally:
            for conn in control_clients:
                conn.close()
            for session in sessions:
                session.close()


__all__ = [
    "AT_PORT",
    "CONTROL_PORT",
    "DEFAULT_ADDRESS",
    "DEFAULT_CONFIG",
    "DEFAULT_NAVDATA_OPTIONS",
    "FIRMWARE_VERSION",
    "FTP_PORT",
    "FULL_MODE_TAGS",
    "NAVDATA_PORT",
    "SERVER_STATE_BITS",
    "VIDEO_PORT",
    "ZERO_OPTIONS",
    "DroneEndpoint",
    "DroneModel",
    "DroneWireServer",
    "H264Encoder",
    "NavdataMode",
    "NavdataTick",
    "NetworkConfig",
    "PaveVideoEncoder",
    "Pcmd",
    "VideoStats",
    "time_option",
    "zero_option",
]
