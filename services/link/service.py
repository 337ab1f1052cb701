"""`dronestab link`: the thin service that wires LinkCore to the drone's sockets and to the bus.

Threads (all daemon, all stopped by `stop()`):
- navdata: receives UDP navdata from the drone, feeds LinkCore, publishes `link/navdata`;
- sender: every 1/send_rate_hz sends the AT datagrams of one LinkCore tick to UDP 5556, and the navdata trigger
  when navdata is silent;
- video: TCP 5555 client with reconnect; PaVE records → `link/video` (one access unit per message);
- status: publishes `link/status` every status_period_s.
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

from schemas.control_command import ControlCommand
from schemas.link_status import LinkStatus
from schemas.navdata import Navdata
from schemas.ops import OpsReply, OpsRequest
from schemas.video import VideoFrame
from services.link import navdata as nd
from services.link.config import LinkConfig
from services.link.convert import pave_to_message
from services.link.core import NAVDATA_TRIGGER, DroneSnapshot, LinkCore
from services.link.pave import PaveStreamParser

log = logging.getLogger(__name__)

SERVICE_NAME = "link"
MAX_NAVDATA_BYTES = 4096  # the protocol's maximum navdata packet
SOCKET_POLL_S = 0.1  # [s] blocking-read timeout so threads notice stop()
LEVEL_AFTER_TRIM_RAD = math.radians(0.5)  # FTRIM makes the reported attitude level within this
Major = nd.CtrlStateMajor
MINOR_MAGNETO_CALIB = 12  # HOVERING minor while the magnetometer calibration runs


class LinkService:
    """Runs one drone connection on the bus. `clock_ns` is the bus clock (time.time_ns)."""

    def __init__(self, cfg: LinkConfig, bus: object, clock_ns: Callable[[], int] = time.time_ns) -> None:
        from dronestab.bus import Bus  # local: keeps the core importable without zenoh

        assert isinstance(bus, Bus)
        self.cfg = cfg
        self.bus = bus
        self.now_ns = clock_ns
        self.core = LinkCore(cfg)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._pub_navdata = bus.publisher("link/navdata", Navdata)
        self._pub_video = bus.publisher("link/video", VideoFrame)
        self._pub_status = bus.publisher("link/status", LinkStatus)
        self._video_lock = threading.Lock()
        self._video = {"records": 0, "garbage": 0, "reconnects": 0, "connected": False}
        self._local_ip = "127.0.0.1" if cfg.is_loopback else "0.0.0.0"
        self._nav_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._nav_sock.bind((self._local_ip, 0))
        self._nav_sock.settimeout(SOCKET_POLL_S)
        self._at_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._at_sock.bind((self._local_ip, 0))
        bus.subscribe("control/command", ControlCommand, self._on_command)
        for verb, handler in (
            ("takeoff", self._op_takeoff),
            ("land", self._op_land),
            ("emergency", self._op_emergency),
            ("trim", self._op_trim),
            ("calibrate_magneto", self._op_calibrate),
        ):
            bus.serve_ops(verb, handler)

    # --- lifecycle -----------------------------------------------------------------------------------------
    def start(self) -> None:
        targets: list[tuple[str, Callable[[], None]]] = [
            ("navdata", self._navdata_loop),
            ("sender", self._sender_loop),
            ("status", self._status_loop),
        ]
        if self.cfg.video_enabled:
            targets.append(("video", self._video_loop))
        for name, target in targets:
            t = threading.Thread(target=self._guard(name, target), name=f"link-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        log.info("link to %s started (navdata %s mode)", self.cfg.drone_address, self.cfg.navdata_mode)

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
        for t in self._threads:
            t.join(timeout=2.0)
        # Last words to the drone: hover (never leave a motion command as the last one sent).
        try:
            self.core.set_command(ControlCommand(hover=True, t_sample_ns=self.now_ns()), self.now_ns())
            for dgram in self.core.tick(self.now_ns()):
                self._at_sock.sendto(dgram, (self.cfg.drone_address, self.cfg.at_port))
        except OSError:
            pass
        self._nav_sock.close()
        self._at_sock.close()

    # --- threads -------------------------------------------------------------------------------------------
    def _navdata_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, _addr = self._nav_sock.recvfrom(MAX_NAVDATA_BYTES + 1)
            except TimeoutError:
                continue
            except OSError as exc:
                if self._stop.is_set():
                    return
                self.core.counters.last_error = f"navdata socket: {exc}"
                self._stop.wait(SOCKET_POLL_S)
                continue
            msg = self.core.on_navdata(data, self.now_ns())
            if msg is not None:
                self._pub_navdata.put(msg)

    def _sender_loop(self) -> None:
        period = 1.0 / self.cfg.send_rate_hz
        next_t = time.monotonic()
        drone_at = (self.cfg.drone_address, self.cfg.at_port)
        drone_nav = (self.cfg.drone_address, self.cfg.navdata_port)
        while not self._stop.is_set():
            now = self.now_ns()
            try:
                if self.core.needs_trigger(now):
                    self._nav_sock.sendto(NAVDATA_TRIGGER, drone_nav)
                    self.core.mark_triggered(now)
                for dgram in self.core.tick(now):
                    self._at_sock.sendto(dgram, drone_at)
            except OSError as exc:  # e.g. network unreachable while the WiFi is down: keep trying
                self.core.counters.last_error = f"send: {exc}"
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind (suspended?): do not burst to catch up
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(max(delay, 0.0))

    def _video_loop(self) -> None:
        addr = (self.cfg.drone_address, self.cfg.video_port)
        parser = PaveStreamParser()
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
                sock = socket.create_connection(addr, timeout=1.0)
            except OSError as exc:
                self.core.counters.last_error = f"video connect {addr[0]}:{addr[1]}: {exc}"
                continue
            parser.reset()
            sock.settimeout(SOCKET_POLL_S)
            with self._video_lock:
                self._video["connected"] = True
            try:
                self._read_video(sock, parser)
            finally:
                sock.close()
                with self._video_lock:
                    self._video["connected"] = False

    def _read_video(self, sock: socket.socket, parser: PaveStreamParser) -> None:
        latency_ns = int(self.cfg.video_capture_latency_ms * 1e6)
        silence_s = 0.0
        while not self._stop.is_set():
            try:
                data = sock.recv(65536)
            except TimeoutError:
                silence_s += SOCKET_POLL_S
                if silence_s > 2.0:  # a stream silent for 2 s is dead: reconnect
                    self.core.counters.last_error = "video stream silent for 2 s"
                    return
                continue
            except OSError as exc:
                self.core.counters.last_error = f"video: {exc}"
                return
            if not data:
                self.core.counters.last_error = "video stream closed by the drone"
                return
            silence_s = 0.0
            receipt = self.now_ns()
            garbage_before = parser.stats.garbage_bytes
            for record in parser.feed(data):
                if record.is_advertisement or not record.payload:
                    continue
                t = self.core.clock.drone_ms_to_bus_ns(record.header.timestamp_ms)
                t_sample = (t if t is not None and t <= receipt else receipt) - latency_ns
                self._pub_video.put(pave_to_message(record, max(t_sample, 0)))
                with self._video_lock:
                    self._video["records"] += 1
            with self._video_lock:
                self._video["garbage"] += parser.stats.garbage_bytes - garbage_before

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
                drone_address=self.cfg.drone_address,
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
                last_error=c.last_error,
            )
            self._pub_status.put(status)
            last_t, last_nav, last_vid = now_m, c.navdata_packets, int(video["records"])

    # --- bus callbacks -------------------------------------------------------------------------------------
    def _on_command(self, cmd: ControlCommand) -> None:
        self.core.set_command(cmd, self.now_ns())

    # --- operator requests ---------------------------------------------------------------------------------
    def _precheck(self, verb: str) -> OpsReply | None:
        if not self.core.connected(self.now_ns()):
            return OpsReply(verb=verb, ok=False, message=f"no navdata from the drone at {self.cfg.drone_address}")  # type: ignore[arg-type]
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
    svc.start()
    deadline = None if duration_s is None else time.monotonic() + duration_s
    stop = stop or threading.Event()
    try:
        while not stop.is_set() and not svc.stopped.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            stop.wait(0.2)
    finally:
        died = svc.stopped.is_set()
        svc.stop()
    return 1 if died else 0
