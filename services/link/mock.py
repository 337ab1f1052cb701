"""The mock link (`dronestab link --mock SCENE`): the real link service flying the simulator in process — no UDP,
no TCP — for integration tests of everything above the link.

For the rest of the stack it *is* the link: liveliness `alive/link`, `link/navdata`, `link/video`, `link/status`,
`control/command` in, the `ops/takeoff`, `land`, `emergency`, `trim`, `calibrate_magneto` handlers — all
`LinkService`'s own code — plus the simulator's `sim/truth` and `ops/push` (`Simulator`'s code). What is
replaced is only what lies below `LinkService`'s transport interface:

    LinkService ──send_at / send_navdata_trigger──▶ SimTransport ──receive_at / receive_trigger──▶ DroneEndpoint
        ▲ recv_navdata / open_video().recv                 ▲ deliver_navdata / deliver_video          │ SimModel
        └───────────────────────────── navdata packets, PaVE records ◀── DroneSide ◀──────────────────┘

`DroneEndpoint` (services/sim/wire.py) is the wire server's protocol logic without its sockets (AT parsing, the
sequence rule, CONFIG / ack / navdata modes, navdata packets from the model's options, camera frames to PaVE
records with the same H.264 encoder); `DroneSide` schedules it as the wire server's threads do (navdata at the
mode's rate, frames at 30 fps delivered `NetworkConfig.video_latency_s` after exposure). The WiFi latencies of
commands and navdata are the SimDrone's own (60 ms each way, in simulation time), as with `dronestab sim`; the
wire server's optional jitter and loss are not simulated here.

Time. Real time (default): the endpoint runs on time.monotonic and the bus clock is time.time_ns; threads:
`mocklink-navdata` and `mocklink-video` (the drone side), LinkService's navdata / sender / video / status
threads, Simulator's `sim-truth` thread. Lock-step (`lockstep=True`): one `mocklink-step` thread advances
simulation time in fixed ticks (`tick_s`) and, at each tick, builds the due navdata packet and hands it to the
link, exposes / delivers the due video frames, runs the link's sender tick and the truth tick; the bus clock is
then t0 + simulation time, so sample times stay consistent with sim/truth at any speed. `speed` paces it against
the wall clock (1 = real time, 2 = twice as fast, 0 = as fast as the CPU goes). Consumers that compare sample
times with their own wall clock (command staleness in the link!) only agree with it at speed 1: a controller
must stamp `control/command` with the sample time of the state it answered for the mock to accept it at other
speeds. There is no back-pressure from subscribers (Zenoh pub/sub gives none): "as fast as possible" is as fast
as the mock itself runs.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from services.link.config import LinkConfig
from services.link.service import LinkService, VideoStream
from services.sim.service import TRUTH_PERIOD_S, SimOptions, Simulator
from services.sim.wire import MAX_VIDEO_BACKLOG_BYTES, DroneEndpoint, PaveVideoEncoder

log = logging.getLogger(__name__)

SERVICE_NAME: Final = "link"  # the mock is the link for the rest of the stack (alive/link)
IN_PROCESS_CLIENT: Final = ("in-process", 0)  # the navdata "address" the endpoint sends to
NAVDATA_INBOX_PACKETS: Final = 64  # packets the link has not read yet; older ones are lost (as a full UDP buffer)
LOCKSTEP_TICK_S: Final = 0.005  # [s] default lock-step tick: the simulator's physics step
JOIN_TIMEOUT_S: Final = 2.0  # [s] per thread in stop()


@dataclass(frozen=True)
class MockOptions:
    """The simulated drone of the mock link and how its time runs. Ranges enforced in __post_init__."""

    scene: str = "college-room"  # built-in scene name or a scene file (.toml)
    seed: int = 0  # seed of every random process
    wind_mean_mps: float | None = None  # [m/s] mean wind speed instead of the scene's
    scenario: Path | None = None  # timed pushes, wind changes, camera faults (TOML)
    truth_file: Path | None = None  # ground truth at every physics step (TUM)
    oracle_vision: bool = False  # also publish the simulator's stand-in vision/pose
    lockstep: bool = False  # simulation time in fixed ticks (see the module docstring) instead of the wall clock
    speed: float = 1.0  # [-] 0-100, lock-step only: simulation seconds per wall second; 0: unpaced
    tick_s: float = LOCKSTEP_TICK_S  # [s] 0.001-0.05, lock-step only

    def __post_init__(self) -> None:
        if not 0.0 <= self.speed <= 100.0:
            raise ValueError(f"mock.speed = {self.speed} must be in [0, 100] (0: as fast as possible)")
        if not 0.001 <= self.tick_s <= 0.05:
            raise ValueError(f"mock.tick_s = {self.tick_s} s must be in [0.001, 0.05] s")


class SteppedClock:
    """A monotonic clock [s] that moves only when told to (lock-step). Read from any thread."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = start_s

    def __call__(self) -> float:
        return self._t

    def advance(self, dt_s: float) -> None:
        self._t += dt_s


class _SimVideoStream:
    """The link's end of the in-process video "connection": PaVE bytes in delivery order."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._chunks: deque[bytes] = deque()
        self.backlog_bytes = 0
        self.await_idr = False  # after a dropped record P frames would not decode: wait for the next IDR
        self.closed = False

    def push(self, data: bytes) -> None:
        with self._cond:
            self._chunks.append(data)
            self.backlog_bytes += len(data)
            self._cond.notify()

    def recv(self, timeout_s: float) -> bytes | None:
        with self._cond:
            if not self._chunks and not self.closed:
                self._cond.wait(timeout_s)
            if self._chunks:
                data = b"".join(self._chunks)
                self._chunks.clear()
                self.backlog_bytes = 0
                return data
            return b"" if self.closed else None

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


class SimTransport:
    """`DroneTransport` to a `DroneEndpoint` in this process. AT datagrams and navdata triggers reach the endpoint
    the moment they are sent (the SimDrone applies its own command latency); the drone side delivers navdata
    packets and PaVE records into the transport with `deliver_navdata` / `deliver_video`."""

    def __init__(self, endpoint: DroneEndpoint, description: str, video: bool) -> None:
        self.endpoint = endpoint
        self.description = description
        self.video_endpoint = f"{description} camera"
        self.video = video
        self._cond = threading.Condition()
        self._navdata: deque[bytes] = deque(maxlen=NAVDATA_INBOX_PACKETS)
        self._stream: _SimVideoStream | None = None
        self._closed = False
        self.navdata_delivered = 0
        self.video_records_delivered = 0
        self.video_records_dropped = 0  # no client connected, or a backlog over MAX_VIDEO_BACKLOG_BYTES

    # --- link side (DroneTransport) --------------------------------------------------------------------------
    def send_at(self, datagram: bytes) -> None:
        if self._closed:
            raise OSError("in-process transport closed")
        self.endpoint.receive_at(datagram)

    def send_navdata_trigger(self, datagram: bytes) -> None:
        if self._closed:
            raise OSError("in-process transport closed")
        self.endpoint.receive_trigger(IN_PROCESS_CLIENT, datagram)

    def recv_navdata(self, timeout_s: float) -> bytes | None:
        with self._cond:
            if not self._navdata:
                self._cond.wait(timeout_s)
            return self._navdata.popleft() if self._navdata else None

    def open_video(self) -> VideoStream:
        if not self.video or self._closed:
            raise ConnectionRefusedError("the simulated drone has no video stream")
        stream = _SimVideoStream()
        with self._cond:
            old, self._stream = self._stream, stream
        if old is not None:
            old.close()  # one client at a time, as the drone
        return stream

    def close(self) -> None:
        self._closed = True
        with self._cond:
            stream, self._stream = self._stream, None
            self._cond.notify_all()
        if stream is not None:
            stream.close()

    # --- drone side --------------------------------------------------------------------------------------------
    def deliver_navdata(self, packet: bytes) -> None:
        with self._cond:
            self._navdata.append(packet)
            self.navdata_delivered += 1
            self._cond.notify()

    def deliver_video(self, record: bytes, is_idr: bool) -> None:
        """One PaVE record to the connected client, or dropped (none connected, or it fell behind: then P
        frames are dropped until the next IDR, as the wire server does)."""
        with self._cond:
            stream = self._stream
        if stream is None or stream.closed:
            self.video_records_dropped += 1
            return
        if is_idr:
            stream.await_idr = False
        if stream.await_idr or stream.backlog_bytes > MAX_VIDEO_BACKLOG_BYTES:
            stream.await_idr = True
            self.video_records_dropped += 1
            return
        stream.push(record)
        self.video_records_delivered += 1

    @property
    def video_client_connected(self) -> bool:
        stream = self._stream
        return stream is not None and not stream.closed


class DroneSide:
    """The wire server's navdata and video schedules over a `DroneEndpoint`, without sockets: one navdata packet
    per period of the current mode (once a trigger came), one camera frame per 1/video_fps, each frame's records
    due `video_latency_s` after its exposure. Times are the endpoint's clock [s]; the caller polls."""

    def __init__(self, endpoint: DroneEndpoint, video: bool, video_latency_s: float) -> None:
        self.endpoint = endpoint
        self.video = video
        self.video_latency_s = video_latency_s
        self.frame_period_s = 1.0 / endpoint.video_fps
        self._encoder: PaveVideoEncoder | None = endpoint.video_encoder() if video else None
        self.next_navdata_s: float | None = None
        self.next_frame_s: float | None = None
        self._outbox: deque[tuple[float, bytes, bool]] = deque()  # (due, PaVE record, is IDR)
        self.navdata_built = 0

    def poll_navdata(self, now: float) -> bytes | None:
        """The navdata packet of the period due at `now`; None if not due yet (or no client / paused)."""
        if self.next_navdata_s is None:
            self.next_navdata_s = now
        if now < self.next_navdata_s:
            return None
        tick = self.endpoint.build_navdata()
        period = 1.0 / tick.rate_hz
        self.next_navdata_s += period
        if self.next_navdata_s < now:  # late (or the mode changed): no burst to catch up
            self.next_navdata_s = now + period
        if tick.packet is not None:
            self.navdata_built += 1
        return tick.packet

    def poll_video(self, now: float) -> list[tuple[bytes, bool]]:
        """Expose (render + encode: the slow part) the frame due at `now` if any; return the records due."""
        if self._encoder is None:
            return []
        if self.next_frame_s is None:
            self.next_frame_s = now
        if now >= self.next_frame_s:
            self.next_frame_s += self.frame_period_s
            if self.next_frame_s < now:  # fell behind: skip frame slots rather than burst
                self.next_frame_s = now + self.frame_period_s
            exposure, records = self.endpoint.video_frame(self._encoder)
            self._outbox.extend((exposure + self.video_latency_s, rec, idr) for rec, idr in records)
        due = []
        while self._outbox and self._outbox[0][0] <= now:
            _, record, is_idr = self._outbox.popleft()
            due.append((record, is_idr))
        return due

    @property
    def next_video_event_s(self) -> float:
        """[s] when poll_video has something to do next."""
        nxt = self.next_frame_s if self.next_frame_s is not None else 0.0
        return min(nxt, self._outbox[0][0]) if self._outbox else nxt


class MockLink:
    """The link service, the simulator and the in-process drone side, in one process on one bus session."""

    def __init__(self, opts: MockOptions, cfg: LinkConfig, bus: object) -> None:
        self.opts = opts
        self.cfg = cfg
        self.clock: Callable[[], float] = SteppedClock() if opts.lockstep else time.monotonic
        sim_opts = SimOptions(
            scene=opts.scene,
            seed=opts.seed,
            wind_mean_mps=opts.wind_mean_mps,
            scenario=opts.scenario,
            truth_file=opts.truth_file,
            video=cfg.video_enabled,
            oracle_vision=opts.oracle_vision,
        )
        self.sim = Simulator(sim_opts, bus, wire=False, clock=self.clock)
        self.endpoint = self.sim.endpoint
        self.transport = SimTransport(
            self.endpoint, f"in-process simulator ({self.sim.scene.name})", video=cfg.video_enabled
        )
        self.drone = DroneSide(self.endpoint, cfg.video_enabled, self.sim.network.video_latency_s)
        self.link = LinkService(
            cfg, bus, clock_ns=self.bus_clock_ns if opts.lockstep else time.time_ns, transport=self.transport
        )
        self._stop = threading.Event()
        self._died = threading.Event()
        self._threads: list[threading.Thread] = []

    def bus_clock_ns(self) -> int:
        """Lock-step bus clock: the wall time at start plus the simulation time (what sim/truth is stamped with)."""
        return self.sim.t0_wall_ns + round((self.clock() - self.endpoint.t_start) * 1e9)

    # --- lifecycle -----------------------------------------------------------------------------------------------
    def start(self) -> None:
        lockstep = self.opts.lockstep
        self.sim.start(truth_thread=not lockstep)
        self.link.start(io_threads=not lockstep)
        targets: list[tuple[str, Callable[[], None]]]
        if lockstep:
            targets = [("step", self._lockstep_loop)]
        else:
            targets = [("navdata", self._navdata_loop)]
            if self.cfg.video_enabled:
                targets.append(("video", self._video_loop))
        for name, target in targets:
            thread = threading.Thread(target=self._guard(name, target), name=f"mocklink-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)
        log.info(
            "mock link: %s, %s, video %s",
            self.transport.description,
            f"lock-step x{self.opts.speed:g}" if lockstep else "real time",
            "on" if self.cfg.video_enabled else "off",
        )

    def _guard(self, name: str, target: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            try:
                target()
            except Exception:
                log.exception("mock link %s thread died; stopping", name)
                self._died.set()

        return run

    @property
    def died(self) -> bool:
        """A thread of the mock or of the link service died (the process should exit non-zero)."""
        return self._died.is_set() or self.link.stopped.is_set()

    def stop(self) -> None:
        # The link first: its last words (hover) still reach the endpoint.
        self.link.stop()
        self._stop.set()
        for thread in self._threads:
            thread.join(JOIN_TIMEOUT_S)
        self.sim.stop()

    # --- the drone side in real time -----------------------------------------------------------------------------
    def _navdata_loop(self) -> None:
        while not self._stop.is_set():
            packet = self.drone.poll_navdata(self.clock())
            if packet is not None:
                self.transport.deliver_navdata(packet)
            assert self.drone.next_navdata_s is not None
            self._stop.wait(max(0.0, self.drone.next_navdata_s - self.clock()))

    def _video_loop(self) -> None:
        while not self._stop.is_set():
            for record, is_idr in self.drone.poll_video(self.clock()):
                self.transport.deliver_video(record, is_idr)
            self._stop.wait(max(0.0, self.drone.next_video_event_s - self.clock()))

    # --- everything in lock-step ---------------------------------------------------------------------------------
    def _lockstep_loop(self) -> None:
        clock = self.clock
        assert isinstance(clock, SteppedClock)
        link, drone = self.link, self.drone
        tick, speed = self.opts.tick_s, self.opts.speed
        send_period = 1.0 / self.cfg.send_rate_hz
        next_send = next_truth = clock()
        sim0, wall0 = clock(), time.monotonic()
        if self.cfg.video_enabled:
            link.set_video_connected(True)
        while not self._stop.is_set():
            clock.advance(tick)
            now = clock()
            now_ns = self.bus_clock_ns()
            packet = drone.poll_navdata(now)
            if packet is not None:
                self.transport.navdata_delivered += 1
                link.handle_navdata(packet, now_ns)
            for record, _ in drone.poll_video(now):
                self.transport.video_records_delivered += 1
                link.handle_video_bytes(record, now_ns)
            if now >= next_send:
                link.send_tick(now_ns)
                next_send += send_period
            if now >= next_truth:
                self.sim.truth_tick()
                next_truth += TRUTH_PERIOD_S
            if speed > 0:
                ahead = (now - sim0) / speed - (time.monotonic() - wall0)
                if ahead > 0:
                    self._stop.wait(ahead)


def run_mock_link(
    opts: MockOptions,
    cfg: LinkConfig,
    bus: object,
    duration_s: float | None = None,
    stop: threading.Event | None = None,
) -> int:
    """Run the mock link until `stop` is set, the duration ends, or a thread dies; 0 on a clean stop."""
    mock = MockLink(opts, cfg, bus)
    mock.start()
    deadline = None if duration_s is None else time.monotonic() + duration_s
    stop = stop or threading.Event()
    try:
        while not stop.is_set() and not mock.died:
            if deadline is not None and time.monotonic() >= deadline:
                break
            stop.wait(0.2)
    finally:
        died = mock.died
        mock.stop()
    return 1 if died else 0
