"""The simulated AR.Drone 2 firmware: flight state machine, watchdog, scaling, onboard hover, battery.

Role: `SimDrone` (drone.py) forwards the parsed AT commands to the `on_*` methods (at their simulation time, after
the command latency) and calls `update` once per physics step; `update` returns the `Setpoint` the inner loops
(dynamics.py) track. Single thread, simulation time, no sockets, no wall clock. Behaviour follows
`shared/reference/ARDRONE2_PROTOCOL.md`:

- ctrl_state: LANDED → TRANS_TAKEOFF (climbs to `takeoff_altitude_m`, 0.9 m) → HOVERING (PCMD flag bit 0 clear)
  or FLYING (bit 0 set; minor 6 NO_VISION while the bottom camera sees no texture) → TRANS_LANDING → LANDED.
  Take-off is level-triggered (REF bit 9 set while LANDED), and refused below `takeoff_min_battery_percent`.
- REF acts on bits 8 and 9 only. The 0→1 edge of bit 8 toggles emergency: the motors are cut (the drone falls),
  ctrl_state DEFAULT with state bit 31; another edge resets it to LANDED once the drone is on the ground.
- PCMD fractions (native signs: roll > 0 bends right, pitch < 0 nose down, gaz > 0 climbs, yaw > 0 clockwise) scale
  by `control:euler_angle_max`, `control:control_vz_max`, `control:control_yaw`; the last PCMD stays in force
  until replaced. Flag 0 = **onboard hover**: a cascade holding the dead-reckoned position (integrated bottom-camera
  velocity, rotated by the drifting yaw estimate), so it drifts with the velocity bias exactly as navdata dead
  reckoning does (median 0.4 m in 20 s, 0.2–0.75 m over 10 seeds; tests/unit/test_sim_firmware.py). With gaz 0
  the altitude is held on the ultrasound (so it follows floor steps); `control:altitude_max` is a ceiling.
- Watchdog: state bit 30 COM_WATCHDOG 50 ms after the last AT datagram; after `general:com_watchdog` (2 s) while
  flying: HOVERING / LOST_COM (8) + bit 13 COM_LOST, the last PCMD is dropped, and after `com_lost_land_s` more it
  lands. Traffic coming back ends LOST_COM (a landing already started goes on).
- AT*FTRIM on the ground re-levels the attitude reference; AT*CALIB while flying: HOVERING / MAGNETO_CALIB (12)
  for `calib_duration_s`, one turn clockwise.
- Battery: drains with (thrust/weight)^1.5 while the motors run (~12 min of hover from 100 %), slowly otherwise;
  bit 15 VBAT_LOW below 20 %; lands on its own below `auto_land_battery_percent`.
- Tilt beyond `angles_out_of_range_rad`: motors cut (emergency, bit 19).

Frames: the setpoint is in the project frame (x forward, y left, z up; roll > 0 right side down, pitch > 0 nose
down, yaw > 0 counter-clockwise); the firmware's own "world" is its estimated heading frame.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final, Protocol

from services.link.navdata import RUNNING_STATE, ArdroneState, CtrlStateMajor
from services.sim.config import GRAVITY_M_S2, FirmwareConfig
from services.sim.dynamics import MOTORS_OFF, Setpoint

logger = logging.getLogger(__name__)

# ctrl_state minors used here (ARDRONE2_PROTOCOL.md).
MINOR_DEFAULT: Final = 0
FLYING_MINOR_NO_VISION: Final = 6
HOVERING_MINOR_LOST_COM: Final = 8
HOVERING_MINOR_MAGNETO_CALIB: Final = 12
LANDING_MINOR_CLOSED_LOOP: Final = 0

REF_EMERGENCY_BIT: Final = 1 << 8  # same as services.link.at.REF_SELECT_EMERGENCY
REF_START_BIT: Final = 1 << 9  # same as services.link.at.REF_START_TAKEOFF
PCMD_PROGRESSIVE: Final = 1  # flag bit 0 (services.link.at.PcmdFlag.PROGRESSIVE)

BASE_STATE: Final = RUNNING_STATE  # the always-on bits (services.link.navdata)

# Plain ints of the bits (IntFlag arithmetic is slow in the per-step loop).
_BASE: Final = int(BASE_STATE)
_FLY: Final = int(ArdroneState.FLY)
_USER_FEEDBACK_START: Final = int(ArdroneState.USER_FEEDBACK_START)
_COM_WATCHDOG: Final = int(ArdroneState.COM_WATCHDOG)
_COM_LOST: Final = int(ArdroneState.COM_LOST)
_VBAT_LOW: Final = int(ArdroneState.VBAT_LOW)
_MAGNETO_NEEDS_CALIB: Final = int(ArdroneState.MAGNETO_NEEDS_CALIB)
_ANGLES_OUT_OF_RANGE: Final = int(ArdroneState.ANGLES_OUT_OF_RANGE)
_EMERGENCY: Final = int(ArdroneState.EMERGENCY)

TAKEOFF_DONE_SPEED_M_S: Final = 0.1  # [m/s] take-off ends only once the climb has (almost) stopped
MIN_ALTITUDE_TARGET_M: Final = 0.3  # [m] the altitude hold never aims lower than this

# AT*CONFIG keys the firmware applies, with the Developer Guide's ranges; all other keys are recorded only.
KEY_EULER_ANGLE_MAX: Final = "control:euler_angle_max"  # [rad] 0–0.52
KEY_CONTROL_VZ_MAX: Final = "control:control_vz_max"  # [mm/s] 200–2000
KEY_CONTROL_YAW: Final = "control:control_yaw"  # [rad/s] 0.7–6.11
KEY_ALTITUDE_MAX: Final = "control:altitude_max"  # [mm] 500–100000
KEY_COM_WATCHDOG: Final = "general:com_watchdog"  # [s] 1–60
_RANGES: Final[dict[str, tuple[float, float]]] = {
    KEY_EULER_ANGLE_MAX: (0.0, 0.52),
    KEY_CONTROL_VZ_MAX: (200.0, 2000.0),
    KEY_CONTROL_YAW: (0.7, 6.11),
    KEY_ALTITUDE_MAX: (500.0, 100_000.0),
    KEY_COM_WATCHDOG: (1.0, 60.0),
}

_AIRBORNE: Final = frozenset(
    {CtrlStateMajor.TRANS_TAKEOFF, CtrlStateMajor.HOVERING, CtrlStateMajor.FLYING, CtrlStateMajor.TRANS_LANDING}
)


class Estimates(Protocol):
    """What the firmware measures (sensors.Sensors provides it): project frame, SI."""

    est_roll: float  # [rad]
    est_pitch: float  # [rad]
    est_yaw: float  # [rad] arbitrary zero, drifting
    est_vz: float  # [m/s] vertical speed, > 0 up
    altitude_m: float  # [m] above the floor (ultrasound)
    v_est_x: float  # [m/s] heading frame, forward
    v_est_y: float  # [m/s] heading frame, left
    vision_ok: bool  # the bottom camera measures the speed


@dataclass(frozen=True, slots=True)
class Pcmd:
    """The last AT*PCMD in force (native fractions and signs)."""

    flag: int = 0
    roll: float = 0.0
    pitch: float = 0.0
    gaz: float = 0.0
    yaw: float = 0.0
    t: float = 0.0  # [s] simulation time it took effect

    @property
    def progressive(self) -> bool:
        return bool(self.flag & PCMD_PROGRESSIVE)


HOVER_PCMD: Final = Pcmd()


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


class Firmware:
    """State machine and loops of the onboard firmware (see module docstring)."""

    def __init__(
        self,
        config: FirmwareConfig,
        *,
        on_takeoff: Callable[[], None] | None = None,
        on_flat_trim: Callable[[], None] | None = None,
        on_magneto_calibrated: Callable[[], None] | None = None,
    ) -> None:
        self.config = config
        self._on_takeoff = on_takeoff
        self._on_flat_trim = on_flat_trim
        self._on_magneto_calibrated = on_magneto_calibrated
        # Scaling in force (AT*CONFIG).
        self.euler_angle_max_rad = config.euler_angle_max_rad
        self.control_vz_max_m_s = config.control_vz_max_mm_s / 1000.0
        self.control_yaw_rad_s = config.control_yaw_rad_s
        self.altitude_max_m = config.altitude_max_mm / 1000.0
        self.com_lost_s = config.com_lost_s
        self.config_strings: dict[str, str] = {}
        """Every AT*CONFIG key received → its last value string (applied ones as the firmware stores them)."""
        # State machine.
        self.major = CtrlStateMajor.LANDED
        self.minor = MINOR_DEFAULT
        self.emergency = False
        self.angles_out_of_range = False
        self.pcmd = HOVER_PCMD
        self.start_bit = False
        self._select_bit = False
        self.last_at_t: float | None = None
        self.com_lost = False
        self._lost_com_since: float | None = None
        self._calib_until: float | None = None
        self._phase_start = 0.0
        self.battery_percent = config.initial_battery_percent
        self.magneto_calibrated = True
        self.on_ground = True
        self.takeoffs = 0
        # Loops.
        self.altitude_target_m = config.takeoff_altitude_m
        self.p_est_x = self.p_est_y = 0.0  # [m] dead-reckoned position, firmware world (estimated heading frame)
        self.hold_x = self.hold_y = 0.0  # [m] onboard hover hold point, same frame
        self._vf_x = self._vf_y = 0.0  # [m/s] filtered velocity estimate, same frame
        self._setpoint = MOTORS_OFF

    # --- views ------------------------------------------------------------------------------------------------

    @property
    def airborne(self) -> bool:
        """The firmware believes it flies (motors on, not landed, not in emergency)."""
        return not self.emergency and self.major in _AIRBORNE

    @property
    def ctrl_state(self) -> int:
        """The navdata `ctrl_state` word: major << 16 | minor."""
        return (int(self.major) << 16) | self.minor

    def state_bits(self, t: float) -> int:
        """The firmware's part of `ardrone_state` at `t`, as an int of `ArdroneState` bits (the wire server adds
        COMMAND_ACK, NAVDATA_DEMO, NAVDATA_BOOTSTRAP, VIDEO and CAMERA; drone.py adds ULTRASOUND)."""
        word = _BASE
        if self.airborne:
            word |= _FLY
        if self.start_bit:
            word |= _USER_FEEDBACK_START
        if self.last_at_t is None or t - self.last_at_t > self.config.com_watchdog_bit_s:
            word |= _COM_WATCHDOG
        if self.com_lost:
            word |= _COM_LOST
        if self.battery_percent < self.config.vbat_low_percent:
            word |= _VBAT_LOW
        if not self.magneto_calibrated:
            word |= _MAGNETO_NEEDS_CALIB
        if self.angles_out_of_range:
            word |= _ANGLES_OUT_OF_RANGE
        if self.emergency:
            word |= _EMERGENCY
        return word

    @property
    def battery_mv(self) -> int:
        """[mV] Battery voltage (linear in charge; raw_measures.vbat_raw)."""
        c = self.config
        return round(c.vbat_empty_mv + (c.vbat_full_mv - c.vbat_empty_mv) * self.battery_percent / 100.0)

    def config_values(self) -> dict[str, str]:
        """The configuration as the control port (TCP 5559) would dump it: applied keys with the values in force,
        then every other key received."""
        out = {
            KEY_EULER_ANGLE_MAX: f"{self.euler_angle_max_rad:.6f}",
            KEY_CONTROL_VZ_MAX: f"{self.control_vz_max_m_s * 1000.0:.6f}",
            KEY_CONTROL_YAW: f"{self.control_yaw_rad_s:.6f}",
            KEY_ALTITUDE_MAX: str(round(self.altitude_max_m * 1000.0)),
            KEY_COM_WATCHDOG: str(round(self.com_lost_s)),
        }
        for key, value in self.config_strings.items():
            out.setdefault(key, value)
        return out

    # --- inputs (AT commands, at their simulation time) ---------------------------------------------------------

    def on_at_traffic(self, t: float) -> None:
        """Any AT datagram arrived (feeds the communication watchdog)."""
        self.last_at_t = t
        if self.com_lost:
            self.com_lost = False
            if self._lost_com_since is not None:
                self._lost_com_since = None
                if self.major == CtrlStateMajor.HOVERING and self.minor == HOVERING_MINOR_LOST_COM:
                    self._set(CtrlStateMajor.HOVERING, MINOR_DEFAULT, t)

    def on_ref(self, value: int, t: float) -> None:
        """AT*REF: bit 9 take off (1) / land (0), bit 8 emergency toggle on its 0→1 edge. Other bits ignored."""
        start = bool(value & REF_START_BIT)
        select = bool(value & REF_EMERGENCY_BIT)
        edge = select and not self._select_bit
        self._select_bit = select
        self.start_bit = start
        if edge:
            if not self.emergency:
                logger.info("emergency: motors cut")
                self._enter_emergency(t)
            elif self.on_ground:
                logger.info("emergency reset")
                self.emergency = False
                self.angles_out_of_range = False
                self._set(CtrlStateMajor.LANDED, MINOR_DEFAULT, t)
            return
        if self.emergency:
            return
        if start and self.major == CtrlStateMajor.LANDED:
            if self.battery_percent < self.config.takeoff_min_battery_percent:
                return  # the real firmware just doesn't take off
            self._start_takeoff(t)
        elif not start and self.major in (CtrlStateMajor.TRANS_TAKEOFF, CtrlStateMajor.HOVERING, CtrlStateMajor.FLYING):
            self._start_landing(t)

    def on_pcmd(self, flag: int, roll: float, pitch: float, gaz: float, yaw: float, t: float) -> None:
        """AT*PCMD (and the first five arguments of PCMD_MAG): native fractions, clipped to [-1, 1]."""
        vals = [_clip(v, -1.0, 1.0) if math.isfinite(v) else 0.0 for v in (roll, pitch, gaz, yaw)]
        self.pcmd = Pcmd(flag=int(flag), roll=vals[0], pitch=vals[1], gaz=vals[2], yaw=vals[3], t=t)

    def on_config(self, key: str, value: str) -> bool:
        """AT*CONFIG: apply the keys the firmware knows (clamped to their documented ranges), record every key.
        Returns whether the value was applied (False for recorded-only keys and unparsable values)."""
        rng = _RANGES.get(key)
        if rng is None:
            self.config_strings[key] = value
            return False
        try:
            number = float(value)
        except ValueError:
            logger.debug("AT*CONFIG %s=%r: not a number, ignored", key, value)
            return False
        if not math.isfinite(number):
            return False
        number = _clip(number, *rng)
        if key == KEY_EULER_ANGLE_MAX:
            self.euler_angle_max_rad = number
        elif key == KEY_CONTROL_VZ_MAX:
            self.control_vz_max_m_s = number / 1000.0
        elif key == KEY_CONTROL_YAW:
            self.control_yaw_rad_s = number
        elif key == KEY_ALTITUDE_MAX:
            self.altitude_max_m = round(number) / 1000.0
        elif key == KEY_COM_WATCHDOG:
            self.com_lost_s = number
        self.config_strings[key] = self.config_values()[key]
        return True

    def on_ftrim(self, t: float) -> bool:
        """AT*FTRIM: re-level on the ground only. Returns whether it was done."""
        if self.major != CtrlStateMajor.LANDED or self.emergency:
            return False
        if self._on_flat_trim is not None:
            self._on_flat_trim()
        return True

    def on_calib(self, device: int, t: float) -> bool:
        """AT*CALIB (device 0, magnetometer) while flying: one slow clockwise turn. Returns whether it started."""
        if device != 0 or self.major not in (CtrlStateMajor.HOVERING, CtrlStateMajor.FLYING) or self.com_lost:
            return False
        self._calib_until = t + self.config.calib_duration_s
        self.magneto_calibrated = False
        self._set(CtrlStateMajor.HOVERING, HOVERING_MINOR_MAGNETO_CALIB, t)
        return True

    # --- transitions --------------------------------------------------------------------------------------------

    def _set(self, major: CtrlStateMajor, minor: int, t: float) -> None:
        if major != self.major:
            self._phase_start = t
        self.major = major
        self.minor = minor

    def _enter_emergency(self, t: float) -> None:
        self.emergency = True
        self._calib_until = None
        self._lost_com_since = None
        self.pcmd = HOVER_PCMD
        self._set(CtrlStateMajor.DEFAULT, MINOR_DEFAULT, t)

    def _start_takeoff(self, t: float) -> None:
        self.takeoffs += 1
        self.pcmd = HOVER_PCMD
        self.p_est_x = self.p_est_y = self.hold_x = self.hold_y = 0.0
        self._vf_x = self._vf_y = 0.0
        self.altitude_target_m = min(self.config.takeoff_altitude_m, self.altitude_max_m)
        self._set(CtrlStateMajor.TRANS_TAKEOFF, MINOR_DEFAULT, t)
        if self._on_takeoff is not None:
            self._on_takeoff()

    def _start_landing(self, t: float) -> None:
        self._calib_until = None
        self._lost_com_since = None
        self._set(CtrlStateMajor.TRANS_LANDING, LANDING_MINOR_CLOSED_LOOP, t)

    def _enter_hover(self, minor: int, t: float) -> None:
        """Hold the current dead-reckoned position (the altitude target is kept: it follows the altitude only while
        gaz is non-zero)."""
        if self.major != CtrlStateMajor.HOVERING:
            self.hold_x, self.hold_y = self.p_est_x, self.p_est_y
        self._set(CtrlStateMajor.HOVERING, minor, t)

    def _altitude_limit(self, altitude_m: float) -> float:
        return _clip(altitude_m, MIN_ALTITUDE_TARGET_M, self.altitude_max_m)

    def _steady_flight(self, t: float, est: Estimates) -> None:
        """HOVERING or FLYING as the PCMD in force asks (outside take-off, landing, LOST_COM and calibration)."""
        if self.pcmd.progressive:
            minor = MINOR_DEFAULT if est.vision_ok else FLYING_MINOR_NO_VISION
            self._set(CtrlStateMajor.FLYING, minor, t)
        else:
            self._enter_hover(MINOR_DEFAULT, t)

    def _advance(self, t: float, est: Estimates) -> None:
        """Timed transitions: watchdog, calibration end, battery auto-land, take-off end."""
        c = self.config
        major = self.major
        if major == CtrlStateMajor.TRANS_TAKEOFF:
            near = abs(est.altitude_m - self.altitude_target_m) <= c.takeoff_done_band_m
            if (near and abs(est.est_vz) < TAKEOFF_DONE_SPEED_M_S) or t - self._phase_start >= c.takeoff_timeout_s:
                self._enter_hover(MINOR_DEFAULT, t)
                self._steady_flight(t, est)
        if self._calib_until is not None and t >= self._calib_until:
            self._calib_until = None
            self.magneto_calibrated = True
            if self._on_magneto_calibrated is not None:
                self._on_magneto_calibrated()
            self._steady_flight(t, est)
        if (
            self.major in (CtrlStateMajor.HOVERING, CtrlStateMajor.FLYING)
            and self._lost_com_since is None
            and self.last_at_t is not None
            and t - self.last_at_t > self.com_lost_s
        ):
            logger.info("no AT traffic for %.1f s: hovering (LOST_COM)", self.com_lost_s)
            self._lost_com_since = t
            self._calib_until = None
            self.com_lost = True
            self.pcmd = HOVER_PCMD
            self._enter_hover(HOVERING_MINOR_LOST_COM, t)
        if self._lost_com_since is not None and t - self._lost_com_since >= c.com_lost_land_s:
            logger.info("still no AT traffic: landing")
            self._start_landing(t)
        low = self.battery_percent < c.auto_land_battery_percent
        if low and self.airborne and self.major != CtrlStateMajor.TRANS_LANDING:
            logger.info("battery empty: landing")
            self._start_landing(t)
        if self.major in (CtrlStateMajor.HOVERING, CtrlStateMajor.FLYING) and self.minor in (
            MINOR_DEFAULT,
            FLYING_MINOR_NO_VISION,
        ):
            self._steady_flight(t, est)

    # --- the loop -----------------------------------------------------------------------------------------------

    def update(self, t: float, h: float, est: Estimates, in_contact: bool, thrust_ratio: float) -> Setpoint:
        """One control step at simulation time `t` (step `h`), from the firmware's estimates `est`, whether the
        accelerometer feels the ground (`in_contact`) and the thrust/weight of the last step (battery drain)."""
        c = self.config
        self.on_ground = in_contact
        # Battery.
        if self.airborne:
            rate = 100.0 / c.flight_endurance_s * max(thrust_ratio, 0.0) ** 1.5
        else:
            rate = 100.0 / c.idle_endurance_s
        self.battery_percent = max(0.0, self.battery_percent - rate * h)
        # Cut the motors when tipped over.
        if self.airborne and max(abs(est.est_roll), abs(est.est_pitch)) > c.angles_out_of_range_rad:
            logger.info("angles out of range: motors cut")
            self.angles_out_of_range = True
            self._enter_emergency(t)
        self._advance(t, est)
        if not self.airborne:
            self._setpoint = MOTORS_OFF
            return MOTORS_OFF
        if self.major == CtrlStateMajor.TRANS_LANDING and in_contact:
            self._set(CtrlStateMajor.LANDED, MINOR_DEFAULT, t)
            self._setpoint = MOTORS_OFF
            return MOTORS_OFF

        # Dead reckoning in the firmware's world (its estimated heading frame).
        cy, sy = math.cos(est.est_yaw), math.sin(est.est_yaw)
        vwx = cy * est.v_est_x - sy * est.v_est_y
        vwy = sy * est.v_est_x + cy * est.v_est_y
        self.p_est_x += vwx * h
        self.p_est_y += vwy * h
        tf = c.hover_velocity_filter_s
        a = 1.0 if tf <= 0.0 else 1.0 - math.exp(-h / tf)
        self._vf_x += (vwx - self._vf_x) * a
        self._vf_y += (vwy - self._vf_y) * a

        major = self.major
        emax = self.euler_angle_max_rad
        if major == CtrlStateMajor.FLYING:
            p = self.pcmd
            roll_ref = p.roll * emax
            pitch_ref = -p.pitch * emax
            yaw_rate_ref = -p.yaw * self.control_yaw_rad_s
            if p.gaz != 0.0:
                vz_ref = p.gaz * self.control_vz_max_m_s
                self.altitude_target_m = self._altitude_limit(est.altitude_m)
            else:
                vz_ref = self._altitude_hold(est)
        else:
            roll_ref, pitch_ref = self._hover_tilt(cy, sy, emax)
            yaw_rate_ref = 0.0
            if major == CtrlStateMajor.TRANS_LANDING:
                vz_ref = -c.land_speed_m_s
            elif major == CtrlStateMajor.TRANS_TAKEOFF:
                vz_ref = min(self._altitude_hold(est), c.takeoff_climb_speed_m_s)
            else:
                vz_ref = self._altitude_hold(est)
                if self.minor == HOVERING_MINOR_MAGNETO_CALIB:
                    yaw_rate_ref = -2.0 * math.pi / c.calib_duration_s
        # Ceiling.
        vz_ref = min(vz_ref, c.ceiling_gain_1_s * (self.altitude_max_m - est.altitude_m))
        self._setpoint = Setpoint(
            motors_on=True, roll_rad=roll_ref, pitch_rad=pitch_ref, yaw_rate_rad_s=yaw_rate_ref, vz_m_s=vz_ref
        )
        return self._setpoint

    def _altitude_hold(self, est: Estimates) -> float:
        """[m/s] Vertical-speed reference towards the altitude target (PD on the ultrasound altitude)."""
        c = self.config
        vmax = self.control_vz_max_m_s
        vz = c.altitude_hold_gain_1_s * (self.altitude_target_m - est.altitude_m) - c.altitude_hold_damping * est.est_vz
        return _clip(vz, -vmax, vmax)

    def _hover_tilt(self, cy: float, sy: float, emax: float) -> tuple[float, float]:
        """[rad] (roll, pitch) references of the onboard hover: position → velocity → acceleration → tilt."""
        c = self.config
        kp = c.hover_position_gain_1_s
        vrx = -kp * (self.p_est_x - self.hold_x)
        vry = -kp * (self.p_est_y - self.hold_y)
        speed = math.hypot(vrx, vry)
        if speed > c.hover_speed_max_m_s:
            vrx *= c.hover_speed_max_m_s / speed
            vry *= c.hover_speed_max_m_s / speed
        kv = c.hover_velocity_gain_1_s
        awx = kv * (vrx - self._vf_x)
        awy = kv * (vry - self._vf_y)
        ahx = cy * awx + sy * awy  # into the heading frame
        ahy = -sy * awx + cy * awy
        pitch = _clip(math.atan(ahx / GRAVITY_M_S2), -emax, emax)
        roll = _clip(-math.atan(ahy / GRAVITY_M_S2), -emax, emax)
        return roll, pitch
