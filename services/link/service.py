"""`dronestab link`: the thin service that wires LinkCore to the drone (through a `DroneTransport`) and to the bus.

The drone-facing I/O is a small transport interface: `send_at`, `send_navdata_trigger`, `recv_navdata`,
`open_video` (a byte stream of PaVE records). `UdpTcpTransport` is the real one (UDP 5556 / 5554, TCP 5555);
the mock link (`services/link/mock.py`) passes an in-process one, so everything above the transport — LinkCore,
the PaVE parser, clock mapping, publishing, ops — is the same code for the drone, the simulator and the mock.

Threads (all daemon, all stopped by `stop()`):
- navdata: receives navdata from the drone, feeds LinkCore, publishes `link/navdata` (`handle_navdata`);
- sender: sends the AT datagrams of one LinkCore tick to UDP 5556, and the navdata trigger when navdata is silent
  (`send_tick`), at once when a new `control/command` arrives (the bus callback wakes it: a command leaves within
  a fraction of a millisecond instead of waiting up to a sender period) and otherwise every 1/send_rate_hz (REF,
  keep-alive, hover when the command is stale, the config handshake), 1.5 periods after the last command;
- video: TCP 5555 client with reconnect; PaVE records → `link/video` (one access unit per message,
  `handle_video_bytes`), and into the GOP buffer (services/link/gop.py) that answers `link/gop` queries: a decoder
  joining mid-stream (a restarted vision) starts from the current GOP instead of waiting for the next IDR;
- status: publishes `link/status` every status_period_s.
`start(io_threads=False)` starts only the status thread: a caller that steps time itself (the mock link in
lock-step) then calls `handle_navdata`, `send_tick` and `handle_video_bytes`.
Bus callbacks only hand `control/command` to LinkCore (non-blocking). Operator requests (`ops/takeoff`, `land`,
`emergency`, `trim`, `calibrate_magneto`) run on the bus's worker threads and reply once navdata shows the change.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections.abc import Callable
from typing import Protocol

from dronestab.runner import run_until_stopped
from schemas.control_command import ControlCommand
from schemas.link_status import LinkStatus
from schemas.navdata import Navdata
from schemas.ops import OpsReply, OpsRequest
from schemas.video import VideoFrame
from services.link import navdata as nd
from services.link.config import LinkConfig
from services.link.convert import pave_to_message
from services.link.core import NAVDATA_TRIGGER, DroneSnapshot, LinkCore
from services.link.gop import GopBuffer
from services.link.pave import PaveStreamParser

log = logging.getLogger(__name__)

SERVICE_NAME = "link"
MAX_NAVDATA_BYTES = 4096  # the protocol's maximum navdata packet
SOCKET_POLL_S = 0.1  # [s] blocking-read timeout so threads notice stop()
LEVEL_AFTER_TRIM_RAD = math.radians(0.5)  # FTRIM makes the reported attitude level within this
Major = nd.CtrlStateMajor
MINOR_MAGNETO_CALIB = 12  # HOVERING minor while the magnetometer calibration runs


class VideoStream(Protocol):
    """One connection to the drone's video stream (TCP 5555 on the real drone)."""

    def recv(self, timeout_s: float) -> bytes | None:
        """The next bytes of the PaVE stream: None if none came within `timeout_s`, b"" once the drone closed the
        stream. Raises OSError if the stream broke."""
        ...

    def close(self) -> None: ...


class DroneTransport(Protocol):
    """The link's drone-facing I/O. Sends may raise OSError (the sender counts it and keeps going)."""

    description: str  # where the drone is, for link/status and messages (its IPv4 address on the real link)
    video_endpoint: str  # where the video stream is, for messages ("address:port")

    def send_at(self, datagram: bytes) -> None:
        """One AT datagram to the drone (UDP 5556)."""
        ...

    def send_navdata_trigger(self, datagram: bytes) -> None:
        """The navdata trigger (UDP to 5554): navdata flows to its source from then on."""
        ...

    def recv_navdata(self, timeout_s: float) -> bytes | None:
        """The next navdata datagram, or None if none came within `timeout_s`. Raises OSError when broken."""
        ...

    def open_video(self) -> VideoStream:
        """Connect to the video stream. Raises OSError if the drone does not accept."""
        ...

    def close(self) -> None: ...


class _TcpVideoStream:
    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock
        self._timeout_s = SOCKET_POLL_S
        sock.settimeout(SOCKET_POLL_S)

    def recv(self, timeout_s: float) -> bytes | None:
        if timeout_s != self._timeout_s:
            self._sock.settimeout(timeout_s)
            self._timeout_s = timeout_s
        try:
            return self._sock.recv(65536)
        except TimeoutError:
            return None

    def close(self) -> None:
        self._sock.close()


class UdpTcpTransport:
    """The real drone's sockets: AT to UDP 5556, the trigger from and navdata to one UDP socket (5554), PaVE
    over TCP 5555. Bound to 127.0.0.1 for a drone on a loopback address (the simulator), else to every
    interface."""

    def __init__(self, cfg: LinkConfig) -> None:
        self.cfg = cfg
        self.description = cfg.drone_address
        self.video_endpoint = f"{cfg.drone_address}:{cfg.video_port}"
        self._local_ip = "127.0.0.1" if cfg.is_loopback else "0.0.0.0"
        self._nav_timeout_s = SOCKET_POLL_S
        self._nav_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._nav_sock.bind((self._local_ip, 0))
        self._nav_sock.settimeout(SOCKET_POLL_S)
        self._at_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._at_sock.bind((self._local_ip, 0))

    def send_at(self, datagram: bytes) -> None:
        self._at_sock.sendto(datagram, (self.cfg.drone_address, self.cfg.at_port))

    def send_navdata_trigger(self, datagram: bytes) -> None:
        self._nav_sock.sendto(datagram, (self.cfg.drone_address, self.cfg.navdata_port))

    def recv_navdata(self, timeout_s: float) -> bytes | None:
        if timeout_s != self._nav_timeout_s:
            self._nav_sock.settimeout(timeout_s)
            self._nav_timeout_s = timeout_s
        try:
            data, _addr = self._nav_sock.recvfrom(MAX_NAVDATA_BYTES + 1)
        except TimeoutError:
            return None
        return data

    def open_video(self) -> VideoStream:
        return _TcpVideoStream(socket.create_connection((self.cfg.drone_address, self.cfg.video_port), timeout=1.0))

    def close(self) -> None:
        self._nav_sock.close()
        self._at_sock.close()


KEEPALIVE_AFTER_COMMAND = 1.5  # [sender periods] after a command-triggered send, the next periodic tick


class LinkService:
    """Runs one drone connection on the bus. `clock_ns` is the bus clock (time.time_ns); `transport` is the drone
    (default: the real sockets, `UdpTcpTransport(cfg)`)."""

    def __init__(
        self,
        cfg: LinkConfig,
        bus: object,
        clock_ns: Callable[[], int] = time.time_ns,
        transport: DroneTransport | None = None,
    ) -> None:
        from dronestab.bus import Bus  # local: keeps the core importable without zenoh

        assert isinstance(bus, Bus)
        self.cfg = cfg
        self.bus = bus
        self.now_ns = clock_ns
        self.core = LinkCore(cfg)
        self._stop = threading.Event()
        self._wake = threading.Event()  # a new command for the sender thread
        self._threads: list[threading.Thread] = []
        self._pub_navdata = bus.publisher("link/navdata", Navdata)
        self._pub_video = bus.publisher("link/video", VideoFrame)
        self._pub_status = bus.publisher("link/status", LinkStatus)
        self._video_lock = threading.Lock()
        self._video = {"records": 0, "garbage": 0, "reconnects": 0, "connected": False}
        self._video_parser = PaveStreamParser()
        self.gop = GopBuffer()
        self.transport: DroneTransport = transport if transport is not None else UdpTcpTransport(cfg)
        bus.subscribe("control/command", ControlCommand, self._on_command)
        bus.serve_query("link/gop", VideoFrame, self.gop.units)
        for verb, handler in (
            ("takeoff", self._op_takeoff),
            ("land", self._op_land),
            ("emergency", self._op_emergency),
            ("trim", self._op_trim),
            ("calibrate_magneto", self._op_calibrate),
        ):
            bus.serve_ops(verb, handler)

    # --- lifecycle -----------------------------------------------------------------------------------------
    def start(self, io_threads: bool = True) -> None:
        """Start the threads; `io_threads=False`: the status thread only (the caller drives the drone I/O)."""
        targets: list[tuple[str, Callable[[], None]]] = [("status", self._status_loop)]
        if io_threads:
            targets = [("navdata", self._navdata_loop), ("sender", self._sender_loop), *targets]
            if self.cfg.video_enabled:
                targets.append(("video", self._video_loop))
        for name, target in targets:
            t = threading.Thread(target=self._guard(name, target), name=f"link-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        log.info("link to %s started (navdata %s mode)", self.transport.description, self.cfg.navdata_mode)

    def _guard(self, name: str, target: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            try:
                target()
            except Exception:
                log.exception("link %s thread died; stopping the link so the supervisor restarts it", name)
                self.core.counters.last_error = f"{name} thread died"
                self._stop.set()

        return run

    @property
    def stopped(self) -> threading.Event:
        return self._stop

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        for t in self._threads:
            t.join(timeout=2.0)
        # Last words to the drone: hover (never leave a motion command as the last one sent).
        try:
            self.core.set_command(ControlCommand(hover=True, t_sample_ns=self.now_ns()), self.now_ns())
            for dgram in self.core.tick(self.now_ns()):
                self.transport.send_at(dgram)
        except OSError:
            pass
        self.transport.close()

    # --- drone I/O, one event at a time (the threads below, or a caller stepping time itself) ----------------
    def handle_navdata(self, data: bytes, receipt_ns: int) -> None:
        """One navdata datagram received at `receipt_ns` (bus clock): LinkCore, then `link/navdata`."""
        msg = self.core.on_navdata(data, receipt_ns)
        if msg is not None:
            self._pub_navdata.put(msg)

    def send_tick(self, now_ns: int) -> None:
        """One sender tick: the navdata trigger when due, then the AT datagrams of LinkCore's tick."""
        try:
            if self.core.needs_trigger(now_ns):
                self.transport.send_navdata_trigger(NAVDATA_TRIGGER)
                self.core.mark_triggered(now_ns)
            for dgram in self.core.tick(now_ns):
                self.transport.send_at(dgram)
        except OSError as exc:  # e.g. network unreachable while the WiFi is down: keep trying
            self.core.counters.last_error = f"send: {exc}"

    def handle_video_bytes(self, data: bytes, receipt_ns: int) -> None:
        """Bytes of the PaVE stream received at `receipt_ns`: every complete record → `link/video`, its sample
        time the drone timestamp mapped to the bus clock (never after receipt) minus the capture latency."""
        latency_ns = int(self.cfg.video_capture_latency_ms * 1e6)
        parser = self._video_parser
        garbage_before = parser.stats.garbage_bytes
        for record in parser.feed(data):
            if record.is_advertisement or not record.payload:
                continue
            t = self.core.clock.drone_ms_to_bus_ns(record.header.timestamp_ms)
            t_sample = (t if t is not None and t <= receipt_ns else receipt_ns) - latency_ns
            unit = pave_to_message(record, max(t_sample, 0))
            self._pub_video.put(unit)
            self.gop.add(unit)
            with self._video_lock:
                self._video["records"] += 1
        with self._video_lock:
            self._video["garbage"] += parser.stats.garbage_bytes - garbage_before

    def set_video_connected(self, connected: bool) -> None:
        """For link/status; a new connection starts the PaVE parser afresh."""
        if connected:
            self._video_parser.reset()
            self.gop.clear()
        with self._video_lock:
            self._video["connected"] = connected

    # --- threads -------------------------------------------------------------------------------------------
    def _navdata_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.transport.recv_navdata(SOCKET_POLL_S)
            except OSError as exc:
                if self._stop.is_set():
                    return
                self.core.counters.last_error = f"navdata socket: {exc}"
                self._stop.wait(SOCKET_POLL_S)
                continue
            if data is not None:
                self.handle_navdata(data, self.now_ns())

    def _sender_loop(self) -> None:
        period = 1.0 / self.cfg.send_rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            self.send_tick(self.now_ns())
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind (suspended?): do not burst to catch up
                next_t = time.monotonic()
                delay = 0.0
            if self._wake.wait(max(delay, 0.0)):  # a new command: send it now ...
                self._wake.clear()
                # ... and the next periodic tick only 1.5 periods later: while commands flow (at any rate) they
                # pace the sender, and a command a little late does not get a keep-alive tick just before it
                next_t = time.monotonic() + KEEPALIVE_AFTER_COMMAND * period - period

    def _video_loop(self) -> None:
        first = True
        while not self._stop.is_set():
            if not first:
                with self._video_lock:
                    self._video["reconnects"] += 1
                self._stop.wait(self.cfg.video_reconnect_s)
                if self._stop.is_set():
                    return
            first = False
            try:
                stream = self.transport.open_video()
            except OSError as exc:
                self.core.counters.last_error = f"video connect {self.transport.video_endpoint}: {exc}"
                continue
            self.set_video_connected(True)
            try:
                self._read_video(stream)
            finally:
                stream.close()
                self.set_video_connected(False)

    def _read_video(self, stream: VideoStream) -> None:
        silence_s = 0.0
        while not self._stop.is_set():
            try:
                data = stream.recv(SOCKET_POLL_S)
            except OSError as exc:
                self.core.counters.last_error = f"video: {exc}"
                return
            if data is None:
                silence_s += SOCKET_POLL_S
                if silence_s > 2.0:  # a stream silent for 2 s is dead: reconnect
                    self.core.counters.last_error = "video stream silent for 2 s"
                    return
                continue
            if not data:
                self.core.counters.last_error = "video stream closed by the drone"
                return
            silence_s = 0.0
            self.handle_video_bytes(data, self.now_ns())

    def _status_loop(self) -> None:
        last_t = time.monotonic()
        last_nav = 0
        last_vid = 0
        while not self._stop.wait(self.cfg.status_period_s):
            now_m = time.monotonic()
            dt = max(now_m - last_t, 1e-6)
            c = self.core.counters
            with self._video_lock:
                video = dict(self._video)
            status = LinkStatus(
                t_sample_ns=self.now_ns(),
                drone_address=self.transport.description,
                connected=self.core.connected(self.now_ns()),
                navdata_mode=self.core.navdata_mode,  # type: ignore[arg-type]
                navdata_rate_hz=(c.navdata_packets - last_nav) / dt,
                video_fps=(int(video["records"]) - last_vid) / dt,
                video_connected=bool(video["connected"]),
                navdata_packets=c.navdata_packets,
                navdata_bad=c.navdata_bad,
                navdata_stale=c.navdata_stale,
                navdata_resets=c.navdata_resets,
                navdata_retriggers=c.navdata_retriggers,
                video_records=int(video["records"]),
                video_garbage_bytes=int(video["garbage"]),
                video_reconnects=int(video["reconnects"]),
                commands_sent=c.datagrams_sent,
                hover_fallbacks=c.hover_fallbacks,
                commands_rejected=c.commands_rejected + self.bus.stats.bad["control/command"],
                clock_offset_ns=self.core.clock.offset_ns,
                command_send_latency_ms=self.core.send_latency_ms(),
                last_error=c.last_error,
            )
            self._pub_status.put(status)
            last_t, last_nav, last_vid = now_m, c.navdata_packets, int(video["records"])

    # --- bus callbacks -------------------------------------------------------------------------------------
    def _on_command(self, cmd: ControlCommand) -> None:
        self.core.set_command(cmd, self.now_ns())
        self._wake.set()  # the sender thread (if this process runs one) sends it at once

    # --- operator requests ---------------------------------------------------------------------------------
    def _precheck(self, verb: str) -> OpsReply | None:
        if not self.core.connected(self.now_ns()):
            return OpsReply(verb=verb, ok=False, message=f"no navdata from the drone at {self.transport.description}")  # type: ignore[arg-type]
        return None

    def _wait(self, verb: str, pred: Callable[[DroneSnapshot], bool], timeout_s: float, what: str) -> OpsReply:
        if self.core.wait_for(pred, timeout_s):
            return OpsReply(verb=verb, ok=True, message=what)  # type: ignore[arg-type]
        snap = self.core.snapshot
        major, minor = nd.ctrl_state_names((max(snap.major, 0) << 16) | snap.minor)
        return OpsReply(
            verb=verb,  # type: ignore[arg-type]
            ok=False,
            message=f"timed out after {timeout_s:.1f} s waiting for {what}; drone reports {major}/{minor}",
        )

    def _op_takeoff(self, req: OpsRequest) -> OpsReply:
        if (err := self._precheck("takeoff")) is not None:
            return err
        snap = self.core.snapshot
        if snap.emergency:
            return OpsReply(
                verb="takeoff", ok=False, message="drone is in emergency: send ops/emergency while landed to reset it"
            )
        if snap.battery_pct < self.cfg.takeoff_min_battery_pct:
            return OpsReply(
                verb="takeoff",
                ok=False,
                message=f"battery {snap.battery_pct:.0f} % is below the take-off minimum "
                f"{self.cfg.takeoff_min_battery_pct:.0f} %",
            )
        if snap.flying_state:
            return OpsReply(verb="takeoff", ok=True, message="already flying")
        self.core.set_takeoff(True)
        reply = self._wait(
            "takeoff", lambda s: s.flying_state, min(req.timeout_s, self.cfg.takeoff_timeout_s), "HOVERING/FLYING"
        )
        if not reply.ok:
            self.core.set_takeoff(False)  # never leave a pending take-off behind a failed request
        return reply

    def _op_land(self, req: OpsRequest) -> OpsReply:
        if (err := self._precheck("land")) is not None:
            return err
        self.core.set_takeoff(False)
        return self._wait(
            "land", lambda s: s.major == Major.LANDED, min(req.timeout_s, self.cfg.land_timeout_s), "LANDED"
        )

    def _op_emergency(self, req: OpsRequest) -> OpsReply:
        # No precheck: emergency is sent even when navdata is silent (it may still reach the drone).
        was = self.core.snapshot.emergency
        self.core.trigger_emergency()
        if was:
            return self._wait("emergency", lambda s: not s.emergency, req.timeout_s, "emergency state cleared")
        if not self.core.connected(self.now_ns()):
            return OpsReply(verb="emergency", ok=False, message="emergency sent, but no navdata confirms it")
        return self._wait("emergency", lambda s: s.emergency, req.timeout_s, "EMERGENCY (motors cut)")

    def _op_trim(self, req: OpsRequest) -> OpsReply:
        if (err := self._precheck("trim")) is not None:
            return err
        if self.core.snapshot.major != Major.LANDED:
            return OpsReply(verb="trim", ok=False, message="flat trim only works on the ground (LANDED)")
        self.core.send_ftrim()
        return self._wait(
            "trim",
            lambda s: (
                self.core.answered_since_oneshot(s)
                and abs(s.roll_rad) < LEVEL_AFTER_TRIM_RAD
                and abs(s.pitch_rad) < LEVEL_AFTER_TRIM_RAD
            ),
            min(req.timeout_s, 3.0),
            "level attitude after FTRIM",
        )

    def _op_calibrate(self, req: OpsRequest) -> OpsReply:
        if (err := self._precheck("calibrate_magneto")) is not None:
            return err
        if not self.core.snapshot.flying_state:
            return OpsReply(verb="calibrate_magneto", ok=False, message="magnetometer calibration needs a flying drone")
        self.core.send_calib()
        started = self._wait(
            "calibrate_magneto", lambda s: s.minor == MINOR_MAGNETO_CALIB, min(req.timeout_s, 3.0), "calibration start"
        )
        if not started.ok:
            return started
        return self._wait(
            "calibrate_magneto", lambda s: s.minor != MINOR_MAGNETO_CALIB, req.timeout_s, "calibration done"
        )


def run_link(cfg: LinkConfig, bus: object, duration_s: float | None = None, stop: threading.Event | None = None) -> int:
    """Run the link until `stop` is set, the duration ends, or a thread dies; 0 on a clean stop."""
    svc = LinkService(cfg, bus)
    return run_until_stopped(svc, duration_s, stop)
