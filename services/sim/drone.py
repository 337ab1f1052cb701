"""`SimDrone`: the simulated AR.Drone 2 core — firmware + physics + sensors, stepped in simulation time.

Role: the sim wire server (which owns the sockets and the wall clock) and tests own one `SimDrone` each and call it
from one thread: they hand over parsed AT commands with the `on_*` methods, advance time with `step(dt)`, and read
`navdata_values()` (native units, straight into navdata packets), `truth()` (ground truth for `sim/truth` and
evaluation only) and `camera_pose()` (for the front-camera renderer). Nothing here reads a clock or a socket; a run
is bit-identical for a seed and a command script.

Per physics step h (`SimConfig.physics_dt_s`, 5 ms):
  1. commands whose latency has elapsed are applied to the firmware (in arrival order);
  2. the firmware computes a setpoint from its estimates (sensors of the previous step);
  3. the inner loops level on the *estimated* attitude, so the true reference is the setpoint minus the attitude
     estimate error (trim + bias): an untrimmed drone drifts, as a real one does;
  4. wind, then the dynamics advance by h; the sensors measure the new state; the navdata sample and the pose
     are recorded (the sample is handed out `navdata_latency_s` later).

Latency (config.LatencyConfig): AT commands take effect `command_latency_s` after they are handed over and
`navdata_values()` returns the sample measured `navdata_latency_s` ago (60 ms each: the WiFi link of the real
drone, applied here in simulation time — the wire server must add no latency of its own). For video, render
`camera_pose(-latency.video_latency_s)` and stamp the frame with `drone_time_s(-latency.video_latency_s)`.

State word: `NavdataValues.state` holds the firmware's and the sensors' bits (FLY, USER_FEEDBACK_START, COM_LOST,
VBAT_LOW, MAGNETO_NEEDS_CALIB, ANGLES_OUT_OF_RANGE, ULTRASOUND, COM_WATCHDOG, EMERGENCY, the always-on thread
bits); the wire server ORs in the protocol bits it owns (`WIRE_SERVER_BITS`: COMMAND_ACK, NAVDATA_DEMO,
NAVDATA_BOOTSTRAP, VIDEO, CAMERA).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from dronestab.rotations import quaternion_world_body, rotation_world_body, wrap_angle
from services.link.navdata import ArdroneState, CtrlStateMajor
from services.sim.config import GRAVITY_M_S2, SimConfig, WindConfig
from services.sim.dynamics import Dynamics, Setpoint
from services.sim.firmware import Firmware
from services.sim.sensors import FloorHeight, FloorTexture, SensorReadings, Sensors, flat_floor, textured_floor
from services.sim.wind import Wind

WIRE_SERVER_BITS: Final = (
    ArdroneState.COMMAND_ACK
    | ArdroneState.NAVDATA_DEMO
    | ArdroneState.NAVDATA_BOOTSTRAP
    | ArdroneState.VIDEO
    | ArdroneState.CAMERA
)
"""State bits the wire server sets (protocol state, not the drone's): `NavdataValues.state` never has them."""

_ULTRASOUND: Final = int(ArdroneState.ULTRASOUND)

Vec3 = tuple[float, float, float]
Array = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class NavdataValues:
    """One navdata sample in the drone's **native** units and frame (body x forward, y right, z down; angles in
    milli-degrees, pitch > 0 nose up, roll > 0 right side down, yaw > 0 clockwise with an arbitrary zero)."""

    t_sample_s: float  # [s] simulation time of the measurement (for evaluation; the packet carries drone_time_s)
    drone_time_s: float  # [s] drone clock at the measurement (seconds since boot, arbitrary start): time option
    state: ArdroneState  # firmware + sensor bits (the wire server adds WIRE_SERVER_BITS)
    ctrl_state_major: int  # CtrlStateMajor
    ctrl_state_minor: int
    battery_percent: int  # [%] 0-100 (demo vbat_flying_percentage)
    vbat_mv: int  # [mV] raw_measures.vbat_raw
    theta_mdeg: float  # [mdeg] pitch, > 0 nose up
    phi_mdeg: float  # [mdeg] roll, > 0 right side down
    psi_mdeg: float  # [mdeg] yaw in [-180000, 180000), > 0 clockwise, arbitrary zero
    altitude_mm: int  # [mm] above the floor; 0 while landed (demo altitude)
    vx_mm_s: float  # [mm/s] heading-frame speed, forward (bottom camera)
    vy_mm_s: float  # [mm/s] heading-frame speed, right
    vz_mm_s: float  # [mm/s] 0.0, as the AR.Drone 2's demo vz
    altitude_raw_mm: int  # [mm] ultrasound reading (243 on the ground: its minimum range); altitude option
    altitude_ref_mm: int  # [mm] the altitude hold's target (0 while landed); altitude option
    altitude_vz_mm_s: float  # [mm/s] vertical speed estimate, > 0 up; altitude option
    vision_ok: bool  # the bottom camera measures the speed (False over untextured floor)
    phys_accs_mg: Vec3  # [mg] accelerometer (zeros before the first take-off, unless configured); phys_measures
    phys_gyros_deg_s: Vec3  # [deg/s] gyro; phys_measures
    theta_a_mdeg: float  # [mdeg] pitch from the accelerometer alone; euler_angles option
    phi_a_mdeg: float  # [mdeg] roll from the accelerometer alone
    magneto_mg: Vec3  # [mG] magnetometer raw; magneto option magneto_raw
    magneto_rectified_mg: Vec3  # [mG] magneto_rectified
    magneto_offset_mg: Vec3  # [mG] magneto_offset
    magneto_counts: tuple[int, int, int]  # magneto mx, my, mz (int16, 1 count = 1 mG here)
    heading_magneto_unwrapped_deg: float  # [deg] clockwise
    heading_gyro_unwrapped_deg: float  # [deg] clockwise
    heading_fusion_unwrapped_deg: float  # [deg] clockwise (= psi, unwrapped)
    magneto_calibration_ok: int  # 0/1
    pressure_pa: int  # [Pa] pressure_raw.pressure
    pressure_temperature_raw: int  # [0.1 °C] pressure_raw.temperature
    wind_speed_m_s: float  # [m/s] wind_speed option
    wind_angle_deg: float  # [deg] direction the wind comes from, clockwise from the nose

    @property
    def ctrl_state(self) -> int:
        """The demo `ctrl_state` word: major << 16 | minor."""
        return (self.ctrl_state_major << 16) | self.ctrl_state_minor


@dataclass(frozen=True, slots=True, eq=False)
class Truth:
    """Ground truth at simulation time `t_s` (evaluation and `sim/truth` only; no service may fly on it).
    World frame z up; body frame x forward, y left, z up."""

    t_s: float  # [s] simulation time
    position_world: Array  # [m] (3,) body reference point (IMU, centre of the hull)
    velocity_world: Array  # [m/s] (3,)
    acceleration_world: Array  # [m/s²] (3,)
    R_world_body: Array  # (3, 3) maps body vectors to world
    q_world_body: Array  # (4,) unit quaternion (w, x, y, z) of R_world_body, w >= 0
    T_world_body: Array  # (4, 4) homogeneous pose
    omega_body: Array  # [rad/s] (3,) angular velocity in the body frame
    roll_rad: float  # ZYX Euler angles of R_world_body: > 0 right side down
    pitch_rad: float  # > 0 nose down
    yaw_rad: float  # > 0 counter-clockwise, in [-π, π)
    height_above_floor_m: float  # [m] hull bottom above the floor below (0 when landed)
    in_contact: bool  # resting on / touching the floor
    motors_on: bool
    thrust_n: float  # [N]
    wind_velocity_world: Array  # [m/s] (3,) mean wind (air velocity)
    disturbance_accel_world: Array  # [m/s²] (3,) gusts + turbulence acting now


class _FirmwareSnapshot:
    """The firmware's navdata fields at one step (cheap to record every step)."""

    __slots__ = ("altitude_ref_mm", "battery", "magneto_ok", "major", "minor", "state", "vbat_mv")

    def __init__(self, fw: Firmware, t: float, ultrasound_deaf: bool) -> None:
        state = fw.state_bits(t)
        if ultrasound_deaf and fw.airborne:
            state |= _ULTRASOUND
        self.state = state
        self.major = int(fw.major)
        self.minor = fw.minor
        self.battery = max(0, min(100, int(fw.battery_percent)))
        self.vbat_mv = fw.battery_mv
        self.altitude_ref_mm = round(fw.altitude_target_m * 1000.0) if fw.airborne else 0
        self.magneto_ok = 1 if fw.magneto_calibrated else 0


class SimDrone:
    """One simulated AR.Drone 2 (see module docstring). Not thread-safe: call it from one thread."""

    def __init__(
        self,
        config: SimConfig | None = None,
        wind_config: WindConfig | None = None,
        seed: int = 0,
        floor: FloorHeight | None = None,
        floor_texture: FloorTexture | None = None,
        *,
        position_xy: tuple[float, float] = (0.0, 0.0),
        yaw_rad: float = 0.0,
    ) -> None:
        """A landed drone at `position_xy` [m, world] facing `yaw_rad` [rad, counter-clockwise from +x], on the
        floor `floor` ((x, y) -> height, default flat at 0) with texture `floor_texture` ((x, y) -> quality 0–1,
        default 1). `seed` fixes every random process."""
        self.config = config if config is not None else SimConfig()
        self.wind_config = wind_config if wind_config is not None else WindConfig()
        self.seed = seed
        self.floor: FloorHeight = floor if floor is not None else flat_floor
        self.floor_texture: FloorTexture = floor_texture if floor_texture is not None else textured_floor
        c = self.config
        self._h = c.physics_dt_s
        x0, y0 = position_xy
        z0 = float(self.floor(x0, y0)) + c.airframe.landed_height_m
        self.dynamics = Dynamics(c.airframe, c.inner_loops, c.push, position=(x0, y0, z0), yaw_rad=yaw_rad)
        self.sensors = Sensors(c.sensors, c.airframe, seed, self._h, yaw_rad)
        self.firmware = Firmware(
            c.firmware,
            on_takeoff=self.sensors.on_takeoff,
            on_flat_trim=self.sensors.flat_trim,
            on_magneto_calibrated=self.sensors.magneto_calibration_done,
        )
        self.wind = Wind(self.wind_config, seed)
        self._tick = 0
        self._target_t = 0.0
        self._cmd_delay_ticks = round(c.latency.command_latency_s / self._h)
        self._nav_delay_ticks = round(c.latency.navdata_latency_s / self._h)
        self._commands: deque[tuple[int, Callable[[float], object]]] = deque()
        history = round(c.latency.pose_history_s / self._h) + 2
        self._poses: deque[tuple[float, float, float, float, float, float, float]] = deque(maxlen=history)
        self._samples: deque[tuple[float, _FirmwareSnapshot, SensorReadings]] = deque(maxlen=self._nav_delay_ticks + 1)
        self._weight_n = c.airframe.mass_kg * GRAVITY_M_S2
        self._record(0.0)

    # --- time -------------------------------------------------------------------------------------------------

    @property
    def t(self) -> float:
        """[s] Simulation time (0 at construction)."""
        return self._tick * self._h

    def step(self, dt: float) -> None:
        """Advance simulation time by `dt` seconds, in fixed physics steps (the remainder carries over)."""
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"step dt must be finite and >= 0, got {dt!r}")
        self._target_t += dt
        n = round(self._target_t / self._h) - self._tick
        for _ in range(n):
            self._substep()

    def run(self, duration_s: float, each_step: Callable[[SimDrone], None] | None = None) -> None:
        """Advance by `duration_s`; if given, call `each_step(self)` before every physics step (a scripted pilot)."""
        if each_step is None:
            self.step(duration_s)
            return
        self._target_t += duration_s
        n = round(self._target_t / self._h) - self._tick
        for _ in range(n):
            each_step(self)
            self._substep()

    def drone_time_s(self, t_offset: float = 0.0) -> float:
        """[s] The drone clock (seconds since boot, arbitrary start) at simulation time now + `t_offset`."""
        return self.sensors.clock_start_s + self.t + t_offset

    def _substep(self) -> None:
        h = self._h
        t = self._tick * h
        commands = self._commands
        while commands and commands[0][0] <= self._tick:
            commands.popleft()[1](t)
        dyn, sen, fw = self.dynamics, self.sensors, self.firmware
        sp = fw.update(t, h, sen, dyn.in_contact, dyn.thrust_n / self._weight_n)
        if sp.motors_on:  # the inner loops level on the estimated attitude
            sp = Setpoint(
                motors_on=True,
                roll_rad=sp.roll_rad - sen.attitude_error_roll,
                pitch_rad=sp.pitch_rad - sen.attitude_error_pitch,
                yaw_rate_rad_s=sp.yaw_rate_rad_s,
                vz_m_s=sp.vz_m_s,
            )
        wind = self.wind
        wind.step(h)
        dyn.step(h, sp, wind.air_velocity_world(), wind.disturbance_accel_world(), float(self.floor(dyn.x, dyn.y)))
        self._tick += 1
        t_new = self._tick * h
        sen.update(
            t_new,
            dyn,
            self.floor,
            self.floor_texture,
            fw.airborne,
            wind.equivalent_wind_world(self.config.airframe.rotor_drag_per_mass_1_s),
        )
        self._record(t_new)

    def _record(self, t: float) -> None:
        dyn = self.dynamics
        self._poses.append((t, dyn.x, dyn.y, dyn.z, dyn.roll, dyn.pitch, dyn.yaw))
        if self.sensors.readings is None:
            self.sensors.update(t, dyn, self.floor, self.floor_texture, False, (0.0, 0.0, 0.0))
        readings = self.sensors.readings
        assert readings is not None
        self._samples.append((t, _FirmwareSnapshot(self.firmware, t, readings.ultrasound_deaf), readings))

    # --- inputs (the parsed AT commands; they take effect after command_latency_s) -----------------------------

    def _enqueue(self, action: Callable[[float], object]) -> None:
        self._commands.append((self._tick + self._cmd_delay_ticks, action))

    def on_at_traffic(self) -> None:
        """An AT datagram arrived (any content): feeds the communication watchdog. Call once per datagram."""
        fw = self.firmware
        self._enqueue(fw.on_at_traffic)

    def on_ref(self, value: int) -> None:
        """AT*REF=seq,value (bit 9 take off / land, bit 8 emergency toggle on its 0→1 edge)."""
        fw = self.firmware
        self._enqueue(lambda t: fw.on_ref(int(value), t))

    def on_pcmd(self, flag: int, roll: float, pitch: float, gaz: float, yaw: float) -> None:
        """AT*PCMD (or the first five arguments of PCMD_MAG): flag, then native fractions in [-1, 1]
        (roll > 0 bends right, pitch < 0 nose down / forward, gaz > 0 climbs, yaw > 0 clockwise)."""
        fw = self.firmware
        args = (int(flag), float(roll), float(pitch), float(gaz), float(yaw))
        self._enqueue(lambda t: fw.on_pcmd(*args, t))

    def on_config(self, key: str, value: str) -> None:
        """AT*CONFIG=seq,"key","value" (the wire server handles the COMMAND_ACK bit)."""
        fw = self.firmware
        self._enqueue(lambda t: fw.on_config(str(key), str(value)))

    def on_ftrim(self) -> None:
        """AT*FTRIM (flat trim; acts on the ground only)."""
        fw = self.firmware
        self._enqueue(fw.on_ftrim)

    def on_calib(self, device: int = 0) -> None:
        """AT*CALIB=seq,device (0 = magnetometer; acts while flying only)."""
        fw = self.firmware
        self._enqueue(lambda t: fw.on_calib(int(device), t))

    def config_values(self) -> dict[str, str]:
        """The configuration in force, as `section:key` → value strings (for the control-port dump)."""
        return self.firmware.config_values()

    # --- disturbances (physical: no latency) ---------------------------------------------------------------------

    def push(self, dx: float, dy: float, dz: float = 0.0) -> None:
        """Push the drone aside by (dx, dy, dz) m, world frame: a hand drags it along a smooth path for
        `PushConfig.duration_s` and lets go (it ends within ~10 % of the request; the firmware then reacts)."""
        self.dynamics.start_push(dx, dy, dz)

    def push_velocity(self, dvx: float, dvy: float, dvz: float = 0.0) -> None:
        """An impulse: change the velocity by (dvx, dvy, dvz) m/s, world frame, at once."""
        self.dynamics.push_velocity(dvx, dvy, dvz)

    # --- outputs ------------------------------------------------------------------------------------------------

    def navdata_values(self) -> NavdataValues:
        """The navdata sample the client would receive now: measured `navdata_latency_s` ago (or the oldest kept
        sample right after construction)."""
        t, fw, r = self._samples[0]
        landed = fw.major not in (
            CtrlStateMajor.TRANS_TAKEOFF,
            CtrlStateMajor.HOVERING,
            CtrlStateMajor.FLYING,
            CtrlStateMajor.TRANS_LANDING,
        )
        return NavdataValues(
            t_sample_s=t,
            drone_time_s=r.drone_time_s,
            state=ArdroneState(fw.state),
            ctrl_state_major=fw.major,
            ctrl_state_minor=fw.minor,
            battery_percent=fw.battery,
            vbat_mv=fw.vbat_mv,
            theta_mdeg=r.theta_mdeg,
            phi_mdeg=r.phi_mdeg,
            psi_mdeg=r.psi_mdeg,
            altitude_mm=0 if landed else r.altitude_mm,
            vx_mm_s=r.vx_mm_s,
            vy_mm_s=r.vy_mm_s,
            vz_mm_s=r.vz_mm_s,
            altitude_raw_mm=r.altitude_raw_mm,
            altitude_ref_mm=fw.altitude_ref_mm,
            altitude_vz_mm_s=r.altitude_vz_mm_s,
            vision_ok=r.vision_ok,
            phys_accs_mg=r.phys_accs_mg,
            phys_gyros_deg_s=r.phys_gyros_deg_s,
            theta_a_mdeg=r.theta_a_mdeg,
            phi_a_mdeg=r.phi_a_mdeg,
            magneto_mg=r.magneto_mg,
            magneto_rectified_mg=r.magneto_rectified_mg,
            magneto_offset_mg=r.magneto_offset_mg,
            magneto_counts=r.magneto_counts,
            heading_magneto_unwrapped_deg=r.heading_magneto_unwrapped_deg,
            heading_gyro_unwrapped_deg=r.heading_gyro_unwrapped_deg,
            heading_fusion_unwrapped_deg=r.heading_fusion_unwrapped_deg,
            magneto_calibration_ok=fw.magneto_ok,
            pressure_pa=r.pressure_pa,
            pressure_temperature_raw=r.pressure_temperature_raw,
            wind_speed_m_s=r.wind_speed_m_s,
            wind_angle_deg=r.wind_angle_deg,
        )

    def truth(self) -> Truth:
        """Ground truth now."""
        d = self.dynamics
        R = rotation_world_body(d.roll, d.pitch, d.yaw)
        p = np.array((d.x, d.y, d.z), dtype=np.float64)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = p
        return Truth(
            t_s=self.t,
            position_world=p,
            velocity_world=np.array((d.vx, d.vy, d.vz), dtype=np.float64),
            acceleration_world=np.array((d.ax, d.ay, d.az), dtype=np.float64),
            R_world_body=R,
            q_world_body=quaternion_world_body(d.roll, d.pitch, d.yaw),
            T_world_body=T,
            omega_body=np.array(d.omega_body(), dtype=np.float64),
            roll_rad=d.roll,
            pitch_rad=d.pitch,
            yaw_rad=d.yaw,
            height_above_floor_m=d.height_above(float(self.floor(d.x, d.y))),
            in_contact=d.in_contact,
            motors_on=d.motors_on,
            thrust_n=d.thrust_n,
            wind_velocity_world=np.array(self.wind.air_velocity_world(), dtype=np.float64),
            disturbance_accel_world=np.array(self.wind.disturbance_accel_world(), dtype=np.float64),
        )

    def body_pose(self, t_offset: float = 0.0) -> Array:
        """(4, 4) T_world_body at simulation time now + `t_offset`: interpolated from the recorded poses for
        -pose_history_s <= t_offset < 0, extrapolated at constant velocity and Euler rates for t_offset > 0."""
        limit = self.config.latency.pose_history_s
        if not (math.isfinite(t_offset) and -limit <= t_offset <= limit):
            raise ValueError(f"t_offset {t_offset!r} outside ±{limit} s")
        d = self.dynamics
        if t_offset > 0.0:
            x, y, z = d.x + d.vx * t_offset, d.y + d.vy * t_offset, d.z + d.vz * t_offset
            roll = d.roll + d.roll_rate * t_offset
            pitch = d.pitch + d.pitch_rate * t_offset
            yaw = d.yaw + d.yaw_rate * t_offset
        elif t_offset == 0.0:
            x, y, z, roll, pitch, yaw = d.x, d.y, d.z, d.roll, d.pitch, d.yaw
        else:
            x, y, z, roll, pitch, yaw = self._interpolate(self.t + t_offset)
        T = np.eye(4)
        T[:3, :3] = rotation_world_body(roll, pitch, wrap_angle(yaw))
        T[:3, 3] = (x, y, z)
        return T

    def _interpolate(self, t: float) -> tuple[float, float, float, float, float, float]:
        poses = self._poses
        h = self._h
        t0 = poses[0][0]
        if t <= t0:
            return poses[0][1:]
        k = min(len(poses) - 2, int((t - t0) / h))
        a, b = poses[k], poses[k + 1]
        f = min(1.0, max(0.0, (t - a[0]) / h))
        yaw = a[6] + f * wrap_angle(b[6] - a[6])
        return (
            a[1] + f * (b[1] - a[1]),
            a[2] + f * (b[2] - a[2]),
            a[3] + f * (b[3] - a[3]),
            a[4] + f * (b[4] - a[4]),
            a[5] + f * (b[5] - a[5]),
            yaw,
        )

    def T_body_cam(self) -> Array:
        """(4, 4) The front camera's mount: camera frame x right, y down, z forward (optical axis = body x, pitched
        down by `CameraMountConfig.pitch_down_rad`), centre `forward_m` ahead and `up_m` above the body point."""
        m = self.config.camera
        r0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: cam x, y, z in body
        T = np.eye(4)
        T[:3, :3] = rotation_world_body(0.0, m.pitch_down_rad, 0.0) @ r0
        T[:3, 3] = (m.forward_m, 0.0, m.up_m)
        return T

    def camera_pose(self, t_offset: float = 0.0) -> Array:
        """(4, 4) T_world_cam of the front camera at simulation time now + `t_offset` (see `body_pose`)."""
        return self.body_pose(t_offset) @ self.T_body_cam()
