"""`dronestab sim`: the simulated AR.Drone 2 as a process — wire server + SimDrone + renderer + ground truth.

Threads: the wire server's own (navdata, AT, video, tcp; see wire.py); one `sim-truth` thread that, every
`truth_period_s`, advances the model to now (under the server lock), publishes `sim/truth`, publishes the truth
captured at each camera exposure, and fires due scenario events; Zenoh's threads serve `ops/push`,
`ops/camera` and `ops/fault`.
Ground truth also goes, at every physics step, to a TUM trajectory file (`timestamp x y z qx qy qz qw`, the
timestamp in bus-clock seconds). Nothing but evaluation and viewers may read it.

Faults (`services/sim/faults.py`): the scenario's `fault = NAME` events and the sim-only `ops/fault` request put
wire faults in force (navdata loss/bursts, WiFi cut, corrupted video, garbage datagrams and stream bytes) or set the
battery charge; while the view is gone (lens covered or frozen, video corrupted, WiFi cut) the oracle pose reports
`lost`, as a tracker would. `--fault-log FILE` writes JSON lines: every fault's start and end (with the counters of
what it dropped) and every PCMD that reached the drone with its wall-clock arrival time — what an evaluation needs to
show that no stale motion command arrived after a cut.

`Simulator(opts, bus, wire=False)` builds the same drone behind a socket-free `DroneEndpoint` instead of the wire
server, for the mock link (`services/link/mock.py`), which then drives it in process; `truth_tick()` is one pass of
the truth thread, for a caller that steps time itself (lock-step).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
import tomllib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np
import numpy.typing as npt

from schemas.geometry import Pose, Quat, Vec3
from schemas.ops import OpsReply, OpsRequest
from schemas.sim_truth import SimTruth
from schemas.vision_pose import VisionPose
from services.sim.config import WindConfig
from services.sim.drone import SimDrone, Truth
from services.sim.faults import FAULTS, FaultError, FaultSpec
from services.sim.model import EXPOSURE_S, SimModel
from services.sim.options import SimOptions as SimOptions  # re-exported: its home before options.py
from services.sim.oracle import OracleVision
from services.sim.renderer import Renderer
from services.sim.scene import Scene, floor_functions, load_scene
from services.sim.wire import DroneEndpoint, DroneWireServer, NetworkConfig, Pcmd
from services.vision.camera import FovCamera

log = logging.getLogger(__name__)

SERVICE_NAME = "sim"
TRUTH_PERIOD_S = 0.01  # [s] sim/truth at 100 Hz (plus one message per camera exposure)
PUSH_LIMIT_M = 2.0  # [m] largest push a request may ask for
FRAME_PERIOD_S = 1.0 / 30.0  # [s] camera exposures when there is no video stream (oracle pose only)
TUM_FLUSH_PERIOD_S = 0.5  # [s] of sim time: a reader of the running TUM file is at most this far behind


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the event and the key."""


@dataclass(frozen=True)
class ScenarioEvent:
    """One timed disturbance: at `t_s` after the simulator started."""

    t_s: float
    push_m: tuple[float, float] | None = None  # [m] world-frame push (dx, dy)
    wind_mean_mps: float | None = None  # [m/s] new mean wind speed
    camera: str | None = None  # "normal", "covered" (black frames) or "frozen"
    fault: FaultSpec | None = None  # a wire fault or the battery charge (services/sim/faults.py)


def load_scenario(path: Path) -> list[ScenarioEvent]:
    """Parse a TOML scenario: `[[events]]` tables with `t` [s] and one of push=[dx,dy], wind_mean_mps, camera, or
    fault=NAME with duration_s [s] and, per fault, probability, rate_hz or battery_pct."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ScenarioError(f"scenario {path}: {exc}") from exc
    events = []
    for i, ev in enumerate(data.get("events", [])):
        where = f"scenario {path} events[{i}]"
        known = {"t", "push", "wind_mean_mps", "camera", *FAULT_KEYS}
        unknown = set(ev) - known
        if unknown:
            raise ScenarioError(f"{where}: unknown key(s) {sorted(unknown)} (known: {', '.join(sorted(known))})")
        t = ev.get("t")
        if not isinstance(t, int | float) or t < 0:
            raise ScenarioError(f"{where}: t = {t!r} must be a time >= 0 s")
        push = ev.get("push")
        if push is not None and (
            not isinstance(push, list) or len(push) != 2 or not all(isinstance(x, int | float) for x in push)
            or max(abs(x) for x in push) > PUSH_LIMIT_M
        ):  # fmt: skip
            raise ScenarioError(f"{where}: push = {push!r} must be [dx, dy] in metres, each within ±{PUSH_LIMIT_M} m")
        wind = ev.get("wind_mean_mps")
        if wind is not None and (not isinstance(wind, int | float) or not 0 <= wind <= 15):
            raise ScenarioError(f"{where}: wind_mean_mps = {wind!r} must be in [0, 15] m/s")
        camera = ev.get("camera")
        if camera is not None and camera not in ("normal", "covered", "frozen"):
            raise ScenarioError(f"{where}: camera = {camera!r} must be normal, covered or frozen")
        fault = _scenario_fault(ev, where)
        events.append(ScenarioEvent(float(t), tuple(push) if push else None, wind, camera, fault))
    return sorted(events, key=lambda e: e.t_s)


FAULT_KEYS = ("fault", "duration_s", "probability", "rate_hz", "battery_pct")


def _scenario_fault(ev: dict[str, object], where: str) -> FaultSpec | None:
    name = ev.get("fault")
    if name is None:
        if extra := [k for k in FAULT_KEYS if k in ev]:
            raise ScenarioError(f"{where}: {', '.join(extra)} without fault = NAME")
        return None
    if not isinstance(name, str) or name not in FAULTS:
        raise ScenarioError(f"{where}: fault = {name!r} must be one of {', '.join(FAULTS)}")
    numbers: dict[str, float] = {}
    for key in FAULT_KEYS[1:]:
        value = ev.get(key)
        if value is None:
            continue
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ScenarioError(f"{where}: {key} = {value!r} must be a number")
        numbers[key] = float(value)
    try:
        return FaultSpec(name, **numbers)
    except FaultError as exc:
        raise ScenarioError(f"{where}: {exc}") from exc


def wind_config(scene: Scene, mean_override_mps: float | None = None) -> WindConfig:
    """The scene's wind defaults as the physics' WindConfig (optionally a different mean speed)."""
    w = scene.wind
    return WindConfig(
        mean_speed_m_s=w.mean_speed_mps if mean_override_mps is None else mean_override_mps,
        mean_direction_rad=w.direction_rad,
        gust_accel_rms_m_s2=w.gust_rms_mps2,
        turbulence_accel_rms_m_s2=w.turbulence_rms_mps2,
        turbulence_correlation_s=w.correlation_time_s,
    )


def truth_message(truth: Truth, t0_wall_ns: int, exposure: bool = False) -> SimTruth:
    q = truth.q_world_body
    p, v, w = truth.position_world, truth.velocity_world, truth.omega_body
    return SimTruth(
        t_sample_ns=t0_wall_ns + round(truth.t_s * 1e9),
        T_world_body=Pose(position=Vec3(*map(float, p)), orientation=Quat(*map(float, q))),
        v_world=Vec3(*map(float, v)),
        omega_body=Vec3(*map(float, w)),
        sim_time_s=truth.t_s,
        camera_exposure=exposure,
    )


class TumWriter:
    """Ground truth at every physics step, TUM format (`t x y z qx qy qz qw`, t in bus-clock seconds)."""

    def __init__(self, path: Path, t0_wall_ns: int) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[str] = path.open("w", buffering=1 << 16)
        self._f.write("# dronestab sim ground truth: timestamp[s] x y z[m] qx qy qz qw (world z up, body pose)\n")
        self.t0_s = t0_wall_ns * 1e-9
        self._flushed_t_s = 0.0

    def __call__(self, truth: Truth) -> None:
        x, y, z = truth.position_world
        w, qx, qy, qz = truth.q_world_body
        self._f.write(f"{self.t0_s + truth.t_s:.6f} {x:.6f} {y:.6f} {z:.6f} {qx:.7f} {qy:.7f} {qz:.7f} {w:.7f}\n")
        if truth.t_s - self._flushed_t_s >= TUM_FLUSH_PERIOD_S:  # a 64 KiB buffer holds ~3.7 s of steps
            self._f.flush()
            self._flushed_t_s = truth.t_s

    def close(self) -> None:
        self._f.close()


class Simulator:
    """Builds and runs one simulated drone. `bus` is optional (None: wire protocol only, no sim/truth).

    `wire=False`: no sockets and no network effects beyond the SimDrone's own latencies; `endpoint` is then a
    plain `DroneEndpoint` on `clock` (default time.monotonic) that the caller feeds and polls (`server` is None).
    """

    def __init__(
        self,
        opts: SimOptions,
        bus: object | None = None,
        *,
        wire: bool = True,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.opts = opts
        self.scene = load_scene(opts.scene)
        self.events = deque(load_scenario(opts.scenario) if opts.scenario else [])
        cfg = opts.physics
        if opts.battery_pct is not None:
            cfg = dataclasses.replace(
                cfg, firmware=dataclasses.replace(cfg.firmware, initial_battery_percent=opts.battery_pct)
            )
        x0, y0, _ = self.scene.start_position_m
        floor, floor_texture = floor_functions(self.scene)
        self.drone = SimDrone(cfg, wind_config(self.scene, opts.wind_mean_mps), opts.seed, floor, floor_texture,
                              position_xy=(x0, y0), yaw_rad=self.scene.start_yaw_rad)  # fmt: skip
        renderer = Renderer(self.scene, FovCamera.ardrone2_front()) if opts.video else None
        self._exposures: deque[tuple[Truth, npt.NDArray[np.float64], float]] = deque(maxlen=64)
        self.model = SimModel(self.drone, renderer, noise_seed=opts.seed)
        self.model.on_exposure = lambda truth, T_cam, t_mid: self._exposures.append((truth, T_cam, t_mid))
        self.oracle = OracleVision(self.scene, seed=opts.seed) if opts.oracle_vision else None
        self._frames = 0
        self._next_exposure_s = 0.0
        self.network = NetworkConfig(
            video_latency_s=cfg.latency.video_latency_s,
            navdata_latency_s=opts.network_jitter_s,
            navdata_jitter_s=opts.network_jitter_s,
            navdata_loss=opts.navdata_loss,
            at_latency_s=opts.network_jitter_s,
            at_jitter_s=opts.network_jitter_s,
            at_loss=opts.at_loss,
        )
        self.server: DroneWireServer | None = None
        if wire:
            self.server = DroneWireServer(
                self.model,
                opts.address,
                video=opts.video,
                latency=self.network,
                seed=opts.seed,
                drone_clock_start_s=self.drone.drone_time_s(),
                default_config=self.drone.config_values(),
                thread_prefix="sim",
            )
            self.endpoint: DroneEndpoint = self.server
        else:
            self.endpoint = DroneEndpoint(
                self.model,
                video=opts.video,
                drone_clock_start_s=self.drone.drone_time_s(),
                default_config=self.drone.config_values(),
                clock=clock or time.monotonic,
            )
        self.bus = bus
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._tum: TumWriter | None = None
        self.t0_wall_ns = 0
        self._fault_log: IO[str] | None = None
        self._log_lines: deque[str] = deque()  # JSON lines waiting for the truth thread to write them
        self._next_lost_s = 0.0  # [s] sim time of the next "lost" oracle pose while the view is gone

    def start(self, truth_thread: bool = True) -> None:
        """Start the drone (the wire server, or the endpoint's clock) and, unless `truth_thread` is False (the
        caller then calls `truth_tick`), the truth thread."""
        if self.server is not None:
            self.server.start()
        else:
            self.endpoint.power_on()
        self.t0_wall_ns = time.time_ns()
        if self.opts.truth_file is not None:
            self._tum = TumWriter(self.opts.truth_file, self.t0_wall_ns)
            self.model.on_step = self._tum
        if self.opts.fault_log is not None:
            self.opts.fault_log.parent.mkdir(parents=True, exist_ok=True)
            self._fault_log = self.opts.fault_log.open("w", buffering=1 << 16)
            self.endpoint.on_pcmd = self._log_pcmd
        if self.bus is not None:
            from dronestab.bus import Bus

            assert isinstance(self.bus, Bus)
            self._truth_pub = self.bus.publisher("sim/truth", SimTruth)
            self._pose_pub = self.bus.publisher("vision/pose", VisionPose)
            self.bus.serve_ops("push", self._op_push)
            self.bus.serve_ops("camera", self._op_camera)
            self.bus.serve_ops("fault", self._op_fault)
        if truth_thread:
            self._thread = threading.Thread(target=self._truth_loop, name="sim-truth", daemon=True)
            self._thread.start()
        where = self.opts.address if self.server is not None else "an in-process endpoint"
        log.info("simulated AR.Drone 2 in %s on %s (seed %d)", self.scene.name, where, self.opts.seed)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self.server is not None:
            self.server.stop()
        if self._tum is not None:
            self._tum.close()
        if self._fault_log is not None:
            self._log("counters", **self.fault_counters())
            self._flush_log()
            self._fault_log.close()
            self._fault_log = None

    def push(self, dx: float, dy: float) -> None:
        with self.endpoint.locked() as t:
            self.model.advance(t)
            self.drone.push(dx, dy)

    def _op_push(self, req: OpsRequest) -> OpsReply:
        dx, dy = req.dx or 0.0, req.dy or 0.0
        if max(abs(dx), abs(dy)) > PUSH_LIMIT_M:
            return OpsReply(verb="push", ok=False, message=f"push ({dx}, {dy}) m exceeds ±{PUSH_LIMIT_M} m")
        self.push(dx, dy)
        return OpsReply(verb="push", ok=True, message=f"pushed the drone by ({dx:+.2f}, {dy:+.2f}) m")

    def set_camera(self, state: str) -> None:
        """ "normal", "covered" (black frames: a hand over the lens) or "frozen" (the same frame repeated)."""
        with self.endpoint.locked() as t:
            self.model.advance(t)
            self.model.camera_covered = state == "covered"
            self.model.camera_frozen = state == "frozen"

    def _op_camera(self, req: OpsRequest) -> OpsReply:
        if req.camera is None:
            return OpsReply(verb="camera", ok=False, message="camera: say normal, covered or frozen")
        self.set_camera(req.camera)
        return OpsReply(verb="camera", ok=True, message=f"camera {req.camera}")

    # --- faults ----------------------------------------------------------------------------------------------------
    def inject_fault(self, spec: FaultSpec) -> str:
        """Put a fault in force now (a wire fault for its duration; `battery` sets the charge). Returns what was done;
        raises FaultError when it cannot be done here (a wire fault without the wire server)."""
        if spec.name == "battery":
            assert spec.battery_pct is not None
            with self.endpoint.locked() as t:
                self.model.advance(t)
                self.drone.firmware.battery_percent = spec.battery_pct
        else:
            if self.server is None:
                raise FaultError(f"{spec.name} is a wire fault: it needs the simulator on sockets (not the mock link)")
            self.server.faults.start(spec)
        self._log("fault", name=spec.name, spec=dataclasses.asdict(spec))
        log.info("fault injected: %s", spec.describe())
        return spec.describe()

    def fault_counters(self) -> dict[str, int]:
        """What the faults and the simulated network dropped so far."""
        out: dict[str, int] = {}
        if self.server is not None:
            out.update(self.server.faults.counters.as_dict())
            s = self.server
            out.update(navdata_sent=s.navdata_sent, navdata_lost_network=s.navdata_lost, at_lost_network=s.at_lost,
                       video_frames_dropped=s.video_stats.frames_dropped)  # fmt: skip
        return out

    def _op_fault(self, req: OpsRequest) -> OpsReply:
        if req.fault is None:
            return OpsReply(verb="fault", ok=False, message=f"fault: name one of {', '.join(FAULTS)}")
        try:
            spec = FaultSpec(
                req.fault,
                duration_s=req.duration_s if req.duration_s is not None else 1.0,
                probability=req.probability,
                rate_hz=req.rate_hz,
                battery_pct=req.battery_pct,
            )
            return OpsReply(verb="fault", ok=True, message=self.inject_fault(spec))
        except FaultError as exc:
            return OpsReply(verb="fault", ok=False, message=str(exc))

    def view_blocked(self) -> bool:
        """The camera shows nothing a tracker could use: lens covered or frozen, video corrupted, WiFi cut."""
        if self.model.camera_covered or self.model.camera_frozen:
            return True
        faults = self.server.faults if self.server is not None else None
        return faults is not None and any(faults.active(n) is not None for n in ("video-corrupt", "wifi-cut"))

    def _log(self, event: str, **fields: object) -> None:
        if self._fault_log is not None:
            self._log_lines.append(json.dumps({"event": event, "t_ns": time.time_ns(), **fields}))

    def _log_pcmd(self, pcmd: Pcmd) -> None:
        """Every PCMD that reached the drone (called by the endpoint under its lock: only queues a line)."""
        self._log("pcmd", flag=pcmd.flag, roll=pcmd.roll, pitch=pcmd.pitch, gaz=pcmd.gaz, yaw=pcmd.yaw)

    def _flush_log(self) -> None:
        if self._fault_log is None:
            return
        if self.server is not None:
            for spec in self.server.faults.pop_ended():
                self._log("end", name=spec.name, counters=self.fault_counters())
        while self._log_lines:
            self._fault_log.write(self._log_lines.popleft() + "\n")
        self._fault_log.flush()

    def _fire_events(self, t: float) -> None:
        while self.events and self.events[0].t_s <= t:
            ev = self.events.popleft()
            if ev.push_m is not None:
                self.drone.push(*ev.push_m)
            if ev.wind_mean_mps is not None:
                self.drone.wind.set_mean_speed(ev.wind_mean_mps)
            if ev.camera is not None:
                self.model.camera_covered = ev.camera == "covered"
                self.model.camera_frozen = ev.camera == "frozen"
            if ev.fault is not None:
                if ev.fault.name == "battery":
                    assert ev.fault.battery_pct is not None  # FaultSpec checks it
                    self.drone.firmware.battery_percent = ev.fault.battery_pct  # the lock is held: set it here
                elif self.server is not None:
                    self.server.faults.start(ev.fault)
                else:
                    log.warning("scenario fault %s needs the wire server: ignored", ev.fault.name)
                self._log("fault", name=ev.fault.name, spec=dataclasses.asdict(ev.fault))
            log.info("scenario event at %.2f s: %s", ev.t_s, ev)

    def truth_tick(self) -> None:
        """Advance the model to now, fire due scenario events, publish sim/truth (now and at each camera exposure
        since the last tick) and the due oracle poses. The truth thread calls it every TRUTH_PERIOD_S."""
        with self.endpoint.locked() as t:
            self.model.advance(t)
            self._fire_events(t)
            truth = self.drone.truth()
            if not self.opts.video and t >= self._next_exposure_s:
                # No camera stream: still expose at 30 Hz for the oracle pose.
                self._next_exposure_s = max(self._next_exposure_s + FRAME_PERIOD_S, t)
                mid = EXPOSURE_S / 2
                self._exposures.append((truth, self.drone.camera_pose(-mid), self.drone.t - mid))
            exposures = list(self._exposures)
            self._exposures.clear()
            poses = []
            blocked = self.oracle is not None and self.view_blocked()
            if blocked and t >= self._next_lost_s:  # a tracker that sees nothing says so, at the frame rate
                self._next_lost_s = max(self._next_lost_s + FRAME_PERIOD_S, t)
                self._frames += 1
                ns = self.t0_wall_ns + round(t * 1e9)
                poses.append(VisionPose(t_sample_ns=ns, frame_number=self._frames, quality="lost", source="oracle"))
            if self.oracle is not None:
                for _, T_cam, t_mid in [] if blocked else exposures:
                    self._frames += 1
                    self.oracle.on_exposure(T_cam, t_mid, self.t0_wall_ns + round(t_mid * 1e9), self._frames)
                poses += self.oracle.due(t)
        if self.bus is not None:
            self._truth_pub.put(truth_message(truth, self.t0_wall_ns))
            for ex, _, _ in exposures:
                self._truth_pub.put(truth_message(ex, self.t0_wall_ns, exposure=True))
            for pose in poses:
                self._pose_pub.put(pose)

    def _truth_loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            self.truth_tick()
            self._flush_log()
            next_t += TRUTH_PERIOD_S
            self._stop.wait(max(0.0, next_t - time.monotonic()))


def run_sim(opts: SimOptions, bus: object | None, duration_s: float | None, stop: threading.Event) -> int:
    sim = Simulator(opts, bus)
    sim.start()
    deadline = None if duration_s is None else time.monotonic() + duration_s
    try:
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            stop.wait(0.2)
    finally:
        sim.stop()
    return 0
