"""The one place where the drone's units and frames become the project's (and back, for commands).

Drone native: body x forward, y right, z down; angles in milli-degrees with pitch > 0 nose up, roll > 0 right side
down, yaw > 0 clockwise from above; mm and mm/s; PCMD roll > 0 bends right, pitch < 0 bends nose down (forward),
yaw > 0 clockwise. Project: body x forward, y left, z up (REP-103), SI units, roll > 0 right side down (a
right-handed rotation about x forward), pitch > 0 nose down (right-handed about y left), yaw > 0 counter-clockwise.
So: roll keeps its sign, pitch, yaw, y and z flip.
"""

from __future__ import annotations

import math

from schemas.control_command import ControlCommand
from schemas.geometry import Vec3
from schemas.navdata import Navdata
from schemas.video import VideoFrame
from services.link import navdata as nd
from services.link.pave import PaveRecord

MDEG_TO_RAD = math.pi / 180_000.0
MM_TO_M = 1e-3
MG_TO_MPS2 = 9.80665e-3  # [m/s^2 per milli-g]
DEG_TO_RAD = math.pi / 180.0


def native_vec_to_body(x: float, y: float, z: float, scale: float) -> Vec3:
    """Native body vector (x fwd, y right, z down) → project body vector (x fwd, y left, z up), scaled."""
    return Vec3(x * scale + 0.0, -y * scale + 0.0, -z * scale + 0.0)  # + 0.0: no negative zeros


def _finite(value: float) -> float:
    return value if math.isfinite(value) else 0.0


def navdata_to_message(packet: nd.NavdataPacket, t_sample_ns: int) -> Navdata | None:
    """SI message from a parsed packet; None if it carries no demo option (bootstrap packets)."""
    demo = packet.demo
    if demo is None:
        return None
    state = packet.state
    major, _ = nd.ctrl_state_names(demo.ctrl_state)
    time_opt = packet.option(nd.Time)
    phys = packet.option(nd.PhysMeasures)
    magneto = packet.option(nd.Magneto)
    pressure = packet.option(nd.PressureRaw)
    wind = packet.option(nd.WindSpeed)
    wifi = packet.option(nd.Wifi)
    acc = gyro = mag = None
    if phys is not None and all(math.isfinite(v) for v in (*phys.phys_accs, *phys.phys_gyros)):
        acc = native_vec_to_body(*phys.phys_accs, MG_TO_MPS2)
        gyro = native_vec_to_body(*phys.phys_gyros, DEG_TO_RAD)
    if magneto is not None:
        mag = native_vec_to_body(float(magneto.mx), float(magneto.my), float(magneto.mz), 1.0)
    return Navdata(
        t_sample_ns=t_sample_ns,
        sequence=packet.sequence,
        drone_time_s=time_opt.total_s if time_opt is not None else None,
        state_flags=int(state),
        ctrl_state=demo.ctrl_state,
        ctrl_state_name=major,
        flying=bool(state & nd.ArdroneState.FLY),
        emergency=bool(state & nd.ArdroneState.EMERGENCY),
        low_battery=bool(state & nd.ArdroneState.VBAT_LOW),
        com_watchdog=bool(state & nd.ArdroneState.COM_WATCHDOG),
        battery_pct=float(min(max(demo.vbat_flying_percentage, 0), 100)),
        roll=_finite(demo.phi) * MDEG_TO_RAD,
        pitch=-_finite(demo.theta) * MDEG_TO_RAD + 0.0,
        yaw=-_finite(demo.psi) * MDEG_TO_RAD + 0.0,
        altitude=max(demo.altitude, 0) * MM_TO_M,
        v_body=native_vec_to_body(_finite(demo.vx), _finite(demo.vy), _finite(demo.vz), MM_TO_M),
        acc_body=acc,
        gyro_body=gyro,
        magneto_body=mag,
        pressure_pa=float(pressure.pressure) if pressure is not None else None,
        wind_speed=wind.wind_speed if wind is not None and math.isfinite(wind.wind_speed) else None,
        wind_angle=wind.wind_angle if wind is not None and math.isfinite(wind.wind_angle) else None,
        wifi_link_quality=wifi.link_quality if wifi is not None else None,
    )


def pave_to_message(record: PaveRecord, t_sample_ns: int, camera: str = "front") -> VideoFrame:
    """VideoFrame message from one PaVE record (one access unit)."""
    h = record.header
    return VideoFrame(
        t_sample_ns=t_sample_ns,
        frame_number=h.frame_number,
        drone_timestamp_ms=h.timestamp_ms,
        frame_type=int(h.frame_type),
        camera="bottom" if camera == "bottom" else "front",
        width=h.display_width,
        height=h.display_height,
        encoded_width=h.encoded_width,
        encoded_height=h.encoded_height,
        data=record.payload,
    )


def _clamp(x: float) -> float:
    if not math.isfinite(x):
        return 0.0
    # + 0.0 turns -0.0 (from negating a zero) into 0.0, so the wire carries 0, not the bit pattern -2147483648.
    return min(1.0, max(-1.0, x)) + 0.0


def command_to_pcmd(cmd: ControlCommand) -> tuple[int, float, float, float, float] | None:
    """(flag, roll, pitch, gaz, yaw) in the drone's PCMD conventions, or None for hover (PCMD flag 0).

    Values are clamped to [-1, 1] once more here (the schema already rejects others): nothing outside ever leaves.
    """
    if cmd.hover:
        return None
    return (1, _clamp(cmd.roll), _clamp(-cmd.pitch), _clamp(cmd.vz), _clamp(-cmd.yaw_rate))
