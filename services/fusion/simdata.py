"""Fusion inputs and ground truth from the simulated drone, generated in process (tests, bench, identification).

Role: `simulate(...)` flies one `SimDrone` (services/sim/drone.py) with a scripted pilot and records what the
fusion service would receive, in arrival order, with bus-clock timestamps:

- `link/navdata` at every physics step (200 Hz, full mode) or decimated to ~15 Hz (demo mode): built exactly as the
  link builds them — SimModel navdata options → `build_packet` → `parse_packet` → `navdata_to_message` — with
  `t_sample_ns` the sample's time (the sim hands samples out 60 ms late, as the WiFi link does);
- `vision/pose`: an *oracle* tracker — the true camera pose at t − latency (135 ms: 120 ms video + 15 ms tracking)
  with Gaussian noise (σ 5 mm, 0.17° by default) and that covariance in the message; optional blackouts (quality
  `lost`), outliers and a map scale (map units = metres / scale). Or (`tracker=`) the simulator's own stand-in,
  services/sim/oracle.py `OracleVision` as `dronestab sim --oracle-vision` runs it: noise growing with the scene
  depth, 120 ms + 15 ± 5 ms late, stamped at mid-exposure, random dropouts and bursts of lost frames;
- `control/command`: what the pilot sends, in the project's conventions; the drone gets the same command through
  the link's conversion (`command_to_pcmd`) and applies it 60 ms later.

Ground truth is kept at every physics step (arrays) for evaluation only; the fusion never sees it.

The sim is deterministic for a seed. Pilots are small callables `(t_s, truth) -> (roll, pitch, yaw_rate, vz) | None`
(None: hover) called at 30 Hz once the drone has taken off; they fly on ground truth (a test harness, not a
controller).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import msgspec
import numpy as np

from dronestab.rotations import wrap_angle
from schemas.base import Message
from schemas.control_command import ControlCommand
from schemas.geometry import Pose, Quat, Vec3
from schemas.navdata import Navdata
from schemas.sim_truth import SimTruth
from schemas.vision_pose import VisionPose
from services.fusion.model import Array
from services.link import navdata as nd
from services.link.convert import command_to_pcmd, navdata_to_message
from services.link.navdata import CtrlStateMajor, OptionTag
from services.sim.config import CALM_AIR, INDOOR_WIND, SimConfig, WindConfig
from services.sim.drone import SimDrone, Truth
from services.sim.model import EXPOSURE_S, SimModel
from services.sim.oracle import OracleVision

T0_NS = 1_700_000_000_000_000_000  # bus clock at simulation time 0 (an arbitrary wall-clock instant)
COMMAND_RATE_HZ = 30.0  # the pilots' command rate
FRAME_PERIOD_S = 1.0 / 30.0  # camera exposures for `tracker`
Pilot = Callable[[float, Truth], "tuple[float, float, float, float] | None"]
Kind = Literal["navdata", "vision", "command"]


def sim_ns(t_s: float) -> int:
    """Bus-clock nanoseconds of simulation time t_s."""
    return T0_NS + round(t_s * 1e9)


def _clip(v: float, lim: float = 1.0) -> float:
    return max(-lim, min(lim, v))


@dataclass
class WaypointPilot:
    """PD on the true pose towards random waypoints (new one every `hold_s`), plus command noise."""

    seed: int = 0
    span_m: float = 0.6
    hold_s: float = 3.0
    noise: float = 0.05
    z_range_m: tuple[float, float] = (0.8, 1.4)
    yaw_span_rad: float = 0.6
    euler_angle_max_rad: float = 12.0 * math.pi / 180.0
    _rng: np.random.Generator = field(init=False)
    _target: tuple[float, float, float, float] | None = field(default=None, init=False)
    _next_s: float = field(default=-1.0, init=False)
    _yaw0: float | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def __call__(self, t: float, tr: Truth) -> tuple[float, float, float, float] | None:
        rng = self._rng
        if self._yaw0 is None:
            self._yaw0 = tr.yaw_rad
        if t >= self._next_s or self._target is None:
            self._next_s = t + self.hold_s
            self._target = (
                float(rng.uniform(-self.span_m, self.span_m)),
                float(rng.uniform(-self.span_m, self.span_m)),
                float(rng.uniform(*self.z_range_m)),
                self._yaw0 + float(rng.uniform(-self.yaw_span_rad, self.yaw_span_rad)),
            )
        xt, yt, zt, yawt = self._target
        p, v = tr.position_world, tr.velocity_world
        ax = _clip(1.5 * (xt - p[0]) - 1.6 * v[0], 2.0)
        ay = _clip(1.5 * (yt - p[1]) - 1.6 * v[1], 2.0)
        c, s = math.cos(tr.yaw_rad), math.sin(tr.yaw_rad)
        ahx, ahy = c * ax + s * ay, -s * ax + c * ay
        g = 9.80665
        emax = self.euler_angle_max_rad
        pitch = math.atan(ahx / g) / emax + self.noise * rng.standard_normal()
        roll = -math.atan(ahy / g) / emax + self.noise * rng.standard_normal()
        yaw = 1.5 * wrap_angle(yawt - tr.yaw_rad) / math.radians(100.0) + self.noise * rng.standard_normal()
        vz = 1.0 * (zt - p[2]) / 0.7 + self.noise * rng.standard_normal()
        return _clip(roll, 0.8), _clip(pitch, 0.8), _clip(yaw, 0.6), _clip(vz, 0.8)


@dataclass
class ExcitationPilot:
    """Random steps on every channel (for identification), with a weak pull home so the drone stays in the room.
    The climb command never is exactly 0 (with gaz 0 the firmware holds altitude instead of following it)."""

    seed: int = 0
    level: float = 0.4
    _rng: np.random.Generator = field(init=False)
    _u: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.2], init=False)
    _until: list[float] = field(default_factory=lambda: [0.0] * 4, init=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def __call__(self, t: float, tr: Truth) -> tuple[float, float, float, float] | None:
        rng = self._rng
        lv = self.level
        holds = ((0.3, 1.2), (0.3, 1.2), (0.2, 1.0), (1.0, 2.5))
        for i in range(4):
            if t >= self._until[i]:
                self._until[i] = t + float(rng.uniform(*holds[i]))
                if i == 3:
                    self._u[i] = float(rng.choice([-lv, -lv / 2, lv / 2, lv]))
                else:
                    self._u[i] = float(rng.choice([-lv, 0.0, lv]))
        p, v = tr.position_world, tr.velocity_world
        c, s = math.cos(tr.yaw_rad), math.sin(tr.yaw_rad)
        # weak position/velocity pull, heading frame (the commanded value is what identification sees)
        ax, ay = -0.6 * p[0] - 0.8 * v[0], -0.6 * p[1] - 0.8 * v[1]
        ahx, ahy = c * ax + s * ay, -s * ax + c * ay
        pitch = self._u[1] + ahx / 9.80665 / 0.2094
        roll = self._u[0] - ahy / 9.80665 / 0.2094
        vz = self._u[3] + 0.8 * (1.2 - p[2])
        if abs(vz) < 0.05:
            vz = math.copysign(0.05, vz)
        return _clip(roll, 0.8), _clip(pitch, 0.8), _clip(self._u[2], 0.8), _clip(vz, 0.8)


@dataclass(frozen=True)
class VisionOracle:
    """The stand-in tracker: truth + noise, late, at a frame rate."""

    rate_hz: float = 30.0
    latency_s: float = 0.135
    sigma_position_m: float = 0.005
    sigma_rotation_rad: float = 0.003
    start_after_takeoff_s: float = 1.0
    map_scale: float = 1.0  # [m per map unit]: map coordinates = world / map_scale
    blackouts: tuple[tuple[float, float], ...] = ()  # [s] sim-time intervals reported as quality "lost"
    outliers: tuple[float, ...] = ()  # [s] sim times of frames with a 0.5 m error
    scale_status: Literal["none", "initialising", "metric"] = "metric"
    seed: int = 0


@dataclass
class SimRun:
    """What `simulate` produced: inputs in arrival order and ground truth at every physics step."""

    events: list[tuple[int, Kind, Message]]  # (arrival bus ns, kind, message), in arrival order
    truth_t_ns: Array  # (K,) bus ns of every physics step
    truth_position: Array  # (K, 3) [m] world
    truth_velocity: Array  # (K, 3) [m/s] world
    truth_rpy: Array  # (K, 3) [rad] roll, pitch, yaw
    truth_quat: Array  # (K, 4) w, x, y, z
    takeoff_done_ns: int  # when the pilot took over
    vision_start_ns: int
    config: SimConfig
    navdata_velocity_scale: float  # the simulated bottom camera's per-run speed scale error (1 + e)

    def index(self, t_ns: int) -> int:
        """Index of the physics step at or just before t_ns."""
        return int(np.searchsorted(self.truth_t_ns, t_ns, side="right")) - 1

    def truth_messages(self, every: int = 1) -> list[SimTruth]:
        """`sim/truth` messages at every `every`-th physics step."""
        out = []
        for k in range(0, len(self.truth_t_ns), every):
            p, v, q = self.truth_position[k], self.truth_velocity[k], self.truth_quat[k]
            out.append(
                SimTruth(
                    t_sample_ns=int(self.truth_t_ns[k]),
                    t_pub_ns=int(self.truth_t_ns[k]),
                    T_world_body=Pose(
                        position=Vec3(*map(float, p)), orientation=Quat(*map(float, q / np.linalg.norm(q)))
                    ),
                    v_world=Vec3(*map(float, v)),
                    sim_time_s=float(self.truth_t_ns[k] - T0_NS) * 1e-9,
                )
            )
        return out


def _quat_of(R: Array) -> tuple[float, float, float, float]:
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    if w > 1e-6:
        x = (R[2, 1] - R[1, 2]) / (4 * w)
        y = (R[0, 2] - R[2, 0]) / (4 * w)
        z = (R[1, 0] - R[0, 1]) / (4 * w)
    else:  # 180° rotations (not met here: the camera never turns upside down)
        x = math.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2
        y = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 1])
        z = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[0, 2])
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return float(w / n), float(x / n), float(y / n), float(z / n)


def _rodrigues(w: Array) -> Array:
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    R: Array = np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * (K @ K)
    return R


def simulate(
    duration_s: float,
    *,
    seed: int = 0,
    pilot: Pilot | None = None,
    oracle: VisionOracle | None = VisionOracle(),
    wind: WindConfig | None = None,
    calm: bool = False,
    navdata_rate: Literal["full", "demo"] = "full",
    config: SimConfig | None = None,
    yaw0_rad: float = 0.3,
    pilot_during_takeoff: bool = False,
    tracker: OracleVision | None = None,
) -> SimRun:
    """Take off, fly `duration_s` after the take-off with `pilot` (default: waypoints), record the fusion inputs.
    `tracker`: the simulator's OracleVision produces the poses instead of `oracle` (which then only sets when
    vision starts)."""
    cfg = config if config is not None else SimConfig()
    drone = SimDrone(cfg, CALM_AIR if calm else (wind or INDOOR_WIND), seed=seed, yaw_rad=yaw0_rad)
    model = SimModel(drone, renderer=None)
    pilot = pilot if pilot is not None else WaypointPilot(seed=seed)
    rng = np.random.default_rng(None if oracle is None else oracle.seed + 1000 * seed)
    h = cfg.physics_dt_s
    events: list[tuple[int, Kind, Message]] = []
    tt, tp, tv, trpy, tq = [], [], [], [], []
    cmd_period = 1.0 / COMMAND_RATE_HZ
    next_cmd = 0.0
    next_frame: float | None = None
    demo_every = max(1, round(1.0 / (15.0 * h))) if navdata_rate == "demo" else 1
    seq = 0
    takeoff_done: float | None = None
    vision_start: float | None = None
    cmd_seq = 0
    drone.on_ftrim()
    t_end: float | None = None
    step_i = 0
    while t_end is None or drone.t < t_end - 1e-9:
        t = drone.t
        # The client side at 30 Hz: keep-alive, take-off request, the pilot's command.
        if t >= next_cmd - 1e-9:
            next_cmd += cmd_period
            drone.on_at_traffic()
            drone.on_ref(1 << 9)
            major = drone.firmware.major
            if takeoff_done is None and major in (CtrlStateMajor.HOVERING, CtrlStateMajor.FLYING):
                takeoff_done = t
                t_end = t + duration_s
                vision_start = t + (oracle.start_after_takeoff_s if oracle else 0.0)
            if takeoff_done is not None or pilot_during_takeoff:
                u = pilot(t, drone.truth()) if takeoff_done is not None else None
                if u is None:
                    cmd = ControlCommand(t_sample_ns=sim_ns(t), t_pub_ns=sim_ns(t), hover=True, sequence=cmd_seq)
                else:
                    cmd = ControlCommand(
                        t_sample_ns=sim_ns(t),
                        t_pub_ns=sim_ns(t),
                        hover=False,
                        roll=float(u[0]),
                        pitch=float(u[1]),
                        yaw_rate=float(u[2]),
                        vz=float(u[3]),
                        sequence=cmd_seq,
                    )
                cmd_seq += 1
                pcmd = command_to_pcmd(cmd)
                if pcmd is None:
                    drone.on_pcmd(0, 0.0, 0.0, 0.0, 0.0)
                else:
                    drone.on_pcmd(*pcmd)
                events.append((sim_ns(t), "command", cmd))
        # Vision: the oracle's pose of the frame exposed `latency` ago arrives now.
        if tracker is not None and vision_start is not None and t >= vision_start - 1e-9:
            if next_frame is None:
                next_frame = t
            if t >= next_frame - 1e-9:
                next_frame += FRAME_PERIOD_S
                mid = EXPOSURE_S / 2
                tracker.on_exposure(drone.camera_pose(-mid), t - mid, sim_ns(t - mid), seq)
                seq += 1
            events.extend((sim_ns(t), "vision", pose) for pose in tracker.due(t))
        elif oracle is not None and vision_start is not None and t >= vision_start - 1e-9:
            if next_frame is None:
                next_frame = t
            if t >= next_frame - 1e-9:
                next_frame += 1.0 / oracle.rate_hz
                events.append((sim_ns(t), "vision", _oracle_pose(drone, oracle, t, rng, seq)))
                seq += 1
        drone.step(h)
        step_i += 1
        t = drone.t
        tr = drone.truth()
        tt.append(sim_ns(t))
        tp.append(tr.position_world)
        tv.append(tr.velocity_world)
        trpy.append((tr.roll_rad, tr.pitch_rad, tr.yaw_rad))
        tq.append(tr.q_world_body)
        if step_i % demo_every == 0:
            nav = _navdata(model, t, step_i, full=navdata_rate == "full")
            if nav is not None:
                events.append((sim_ns(t), "navdata", nav))
        if takeoff_done is None and t > 30.0:
            raise RuntimeError("the simulated drone did not take off within 30 s")
    assert takeoff_done is not None and vision_start is not None
    return SimRun(
        events=events,
        truth_t_ns=np.array(tt, dtype=np.int64),
        truth_position=np.array(tp),
        truth_velocity=np.array(tv),
        truth_rpy=np.array(trpy),
        truth_quat=np.array(tq),
        takeoff_done_ns=sim_ns(takeoff_done),
        vision_start_ns=sim_ns(vision_start),
        config=cfg,
        navdata_velocity_scale=float(drone.sensors.velocity_scale),
    )


_NAV_TAGS = (OptionTag.DEMO, OptionTag.TIME)
_FULL_TAGS = (*_NAV_TAGS, OptionTag.PHYS_MEASURES)  # full mode also carries the raw sensors (the accelerometer)


def _navdata(model: SimModel, t: float, seq: int, full: bool = True) -> Navdata | None:
    options = [o for tag in (_FULL_TAGS if full else _NAV_TAGS) if (o := model.option(tag, t)) is not None]
    packet = nd.parse_packet(nd.build_packet(int(model.state_bits(t)), seq, 0, options))
    values = model.drone.navdata_values()
    t_sample = sim_ns(values.t_sample_s)
    msg = navdata_to_message(packet, t_sample)
    if msg is None:
        return None
    return msg


def _oracle_pose(drone: SimDrone, o: VisionOracle, t: float, rng: np.random.Generator, seq: int) -> VisionPose:
    t_sample = t - o.latency_s
    T = drone.camera_pose(-o.latency_s)
    R = _rodrigues(o.sigma_rotation_rad * rng.standard_normal(3)) @ T[:3, :3]
    p = T[:3, 3] + o.sigma_position_m * rng.standard_normal(3)
    if any(abs(t_sample - to) < 0.5 / o.rate_hz for to in o.outliers):
        p = p + np.array([0.5, -0.3, 0.2])
    p = p / o.map_scale
    lost = any(a <= t_sample < b for a, b in o.blackouts)
    sp2 = (o.sigma_position_m / o.map_scale) ** 2
    sr2 = o.sigma_rotation_rad**2
    cov = np.diag([sp2, sp2, sp2, sr2, sr2, sr2])
    return VisionPose(
        t_sample_ns=sim_ns(t_sample),
        t_pub_ns=sim_ns(t),
        frame_number=seq,
        T_map_cam=Pose(position=Vec3(*map(float, p)), orientation=Quat(*_quat_of(R))),
        covariance=cov.ravel().tolist(),
        quality="lost" if lost else "good",
        inliers=0 if lost else 200,
        attempted=250,
        scale_status=o.scale_status,
        source="oracle",
    )


def feed(core: object, events: list[tuple[int, Kind, Message]], until_ns: int | None = None) -> None:
    """Hand every event (arrival ≤ until_ns) to a FusionCore, in arrival order, with its arrival as receipt."""
    from services.fusion.core import FusionCore

    assert isinstance(core, FusionCore)
    for arrival, kind, msg in events:
        if until_ns is not None and arrival > until_ns:
            break
        assert isinstance(msg, Navdata | VisionPose | ControlCommand), kind
        core.on_message(msg, arrival)


def rescale_map(
    events: list[tuple[int, Kind, Message]],
    map_scale: float,
    scale_status: Literal["none", "initialising", "metric"] = "none",
) -> list[tuple[int, Kind, Message]]:
    """The same run seen through a map of another scale: pose positions (and their covariance) divided by
    `map_scale` [m per map unit], as a monocular map initialised with a wrong baseline would report them."""
    out: list[tuple[int, Kind, Message]] = []
    for arrival, kind, msg in events:
        if kind == "vision":
            assert isinstance(msg, VisionPose)
            p = msg.T_map_cam.position
            cov = np.array(msg.covariance).reshape(6, 6)
            S = np.diag([1.0 / map_scale] * 3 + [1.0] * 3)
            msg = msgspec.structs.replace(
                msg,
                T_map_cam=Pose(
                    position=Vec3(p.x / map_scale, p.y / map_scale, p.z / map_scale),
                    orientation=msg.T_map_cam.orientation,
                ),
                covariance=(S @ cov @ S).ravel().tolist(),
                scale_status=scale_status,
            )
        out.append((arrival, kind, msg))
    return out
