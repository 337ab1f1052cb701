"""The scripted fake drone's flight: a timed take-off / land state machine and settable telemetry, no physics.

Role: the `DroneModel` behind `services.link.fakedrone.FakeDrone` (tests, `dronestab demo`). Attitude, altitude
and velocity are plain attributes a test sets; the control state follows a timed script: REF START takes off
(TRANS_TAKEOFF for `takeoff_s`, then HOVERING, or FLYING while progressive PCMDs arrive), REF without START lands
(TRANS_LANDING for `land_s`, altitude ramping down), a SELECT 0 -> 1 edge toggles emergency, AT*CALIB in flight
is HOVERING / MAGNETO_CALIB for `magneto_calib_s`, AT*FTRIM on the ground zeroes pitch and roll, and without any
AT datagram for `lost_com_s` in flight it hovers (LOST_COM, state bit COM_LOST) and `lost_com_land_s` later
lands; >`com_watchdog_s` without a datagram sets COM_WATCHDOG. The simulator's physical model replaces it.

Threads: called only by `services.sim.wire.DroneWireServer`, with its lock held (see its threading contract);
times `t` are seconds since the server started. The settable telemetry attributes are plain numbers read once
per packet, so a test may set them from any thread.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Final

import numpy as np
import numpy.typing as npt

from services.link import at, navdata
from services.link.navdata import ArdroneState, CtrlStateMajor, OptionTag
from services.sim.pattern import MovingPattern, VideoSource
from services.sim.wire import ZERO_OPTIONS

logger = logging.getLogger(__name__)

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
MAX_TRANSITIONS_PER_ADVANCE: Final = 8  # timed transitions due at once that one advance() carries out

_AIRBORNE: Final = frozenset(
    {CtrlStateMajor.TRANS_TAKEOFF, CtrlStateMajor.HOVERING, CtrlStateMajor.FLYING, CtrlStateMajor.TRANS_LANDING}
)
_STEADY: Final = frozenset({CtrlStateMajor.HOVERING, CtrlStateMajor.FLYING})


class ScriptedModel:
    """The scripted flight and settable telemetry of the fake drone, as a `services.sim.wire.DroneModel`.

    The timing attributes (`takeoff_s`, `land_s`, `lost_com_s`, `lost_com_land_s`, `com_watchdog_s`,
    `magneto_calib_s`) and the telemetry in native units may be changed at any time.
    """

    def __init__(
        self,
        *,
        video_source: VideoSource | None = None,
        takeoff_s: float = TAKEOFF_S,
        land_s: float = LAND_S,
        lost_com_s: float = LOST_COM_S,
        lost_com_land_s: float = LOST_COM_LAND_S,
    ) -> None:
        self.video_source: VideoSource = video_source if video_source is not None else MovingPattern()
        # Timing of the flight script [s].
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
        self._frame_index = 0  # frames handed to the server: the video source's index
        self._last_at: float | None = None  # [s] last AT datagram
        self._reset_flight()

    def _reset_flight(self) -> None:
        """Power-on flight state: landed, no emergency (the AT watchdog time is kept)."""
        self._last_select = False
        self._emergency = False
        self._major = CtrlStateMajor.LANDED
        self._minor = 0
        self._phase_start = 0.0  # [s] start of TRANS_TAKEOFF / TRANS_LANDING
        self._landing_from_mm = 0.0
        self._calib_until: float | None = None
        self._lost_com_since: float | None = None
        self._com_lost = False
        self._air_progressive = False  # flag bit 0 of the last PCMD received in the air

    # --- views (call with the server's lock held, after advance) -------------------------------------------------

    @property
    def ctrl_state(self) -> tuple[CtrlStateMajor, int]:
        """(major, minor) control state as of the last advance()."""
        return self._major, self._minor

    # --- DroneModel ----------------------------------------------------------------------------------------------

    def advance(self, t: float) -> None:
        """Carry out the timed transitions due by `t` (each at its own due time, not at `t`)."""
        for _ in range(MAX_TRANSITIONS_PER_ADVANCE):  # each pass makes at most one transition
            major = self._major
            if major == CtrlStateMajor.TRANS_TAKEOFF and t >= self._phase_start + self.takeoff_s:
                self._steady_flight(self._phase_start + self.takeoff_s)
            elif major == CtrlStateMajor.TRANS_LANDING and t >= self._phase_start + self.land_s:
                self._set_ctrl(CtrlStateMajor.LANDED, 0, self._phase_start + self.land_s)
                self._air_progressive = False
            elif self._calib_until is not None and t >= self._calib_until:
                due = self._calib_until
                self._calib_until = None
                self._steady_flight(due)
            elif (
                major in _STEADY
                and self._lost_com_since is None
                and self._last_at is not None
                and t - self._last_at > self.lost_com_s
            ):
                self._lost_com_since = self._last_at + self.lost_com_s
                self._calib_until = None
                self._com_lost = True
                self._set_ctrl(CtrlStateMajor.HOVERING, HOVER_MINOR_LOST_COM, self._lost_com_since)
                logger.info("no AT command for %.1f s: hovering (LOST_COM)", self.lost_com_s)
            elif self._lost_com_since is not None and t >= self._lost_com_since + self.lost_com_land_s:
                logger.info("still no AT command after %.1f s more: landing", self.lost_com_land_s)
                self._start_landing(self._lost_com_since + self.lost_com_land_s)
            else:
                return

    def on_at_traffic(self, t: float) -> None:
        self._last_at = t
        if self._lost_com_since is not None:  # communication is back: hover normally again
            self._lost_com_since = None
            self._steady_flight(t)
        self._com_lost = False

    def on_ref(self, value: int, t: float) -> None:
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
        elif not takeoff and self._major in (CtrlStateMajor.TRANS_TAKEOFF, *_STEADY):
            self._start_landing(t)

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
        if self._airborne() and not self._emergency:
            self._air_progressive = bool(flag & at.PcmdFlag.PROGRESSIVE)
        if self._major in _STEADY and self._calib_until is None:
            self._steady_flight(t)

    def on_ftrim(self, t: float) -> None:
        if not self._airborne():
            self.theta_mdeg = 0.0
            self.phi_mdeg = 0.0

    def on_calib(self, t: float) -> None:
        if self._major in _STEADY and self._lost_com_since is None:
            self._calib_until = t + self.magneto_calib_s
            self._set_ctrl(CtrlStateMajor.HOVERING, HOVER_MINOR_MAGNETO_CALIB, t)

    def on_config(self, key: str, value: str, t: float) -> None:
        """Nothing in the script depends on the configuration (the server records it)."""

    def on_reboot(self, t: float) -> None:
        self._reset_flight()

    def state_bits(self, t: float) -> ArdroneState:
        word = ArdroneState(0)
        if self._airborne() and not self._emergency:
            word |= ArdroneState.FLY
        if self._last_at is None or t - self._last_at > self.com_watchdog_s:
            word |= ArdroneState.COM_WATCHDOG
        if self._com_lost:
            word |= ArdroneState.COM_LOST
        if self.battery_percent < VBAT_LOW_PERCENT:
            word |= ArdroneState.VBAT_LOW
        if self._emergency:
            word |= ArdroneState.EMERGENCY
        return word

    def option(self, tag: int, t: float) -> bytes | None:
        altitude = self._altitude(t)
        battery = max(0, min(100, int(self.battery_percent)))
        if tag == OptionTag.DEMO:
            return navdata.Demo(
                ctrl_state=(int(self._major) << 16) | self._minor,
                vbat_flying_percentage=battery,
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
        if tag == OptionTag.RAW_MEASURES:
            vbat_mv = VBAT_EMPTY_MV + VBAT_MV_PER_PERCENT * battery
            raw = navdata.RawMeasures.unpack(ZERO_OPTIONS[tag])
            return dataclasses.replace(raw, vbat_raw=vbat_mv, alt_temp_raw=altitude).pack()
        if tag == OptionTag.PHYS_MEASURES:
            phys = navdata.PhysMeasures.unpack(ZERO_OPTIONS[tag])
            return dataclasses.replace(phys, phys_accs=(0.0, 0.0, GRAVITY_MG)).pack()
        if tag == OptionTag.EULER_ANGLES:
            return navdata.EulerAngles(theta_a=float(self.theta_mdeg), phi_a=float(self.phi_mdeg)).pack()
        if tag == OptionTag.ALTITUDE:
            target = int(self.hover_altitude_mm) if self._airborne() and not self._emergency else 0
            return dataclasses.replace(
                navdata.Altitude.unpack(ZERO_OPTIONS[tag]),
                altitude_vision=altitude,
                altitude_raw=altitude,
                altitude_ref=target,
                altitude_vz=float(self.vz_mm_s),
            ).pack()
        if tag == OptionTag.PRESSURE_RAW:
            pressure = navdata.PressureRaw.unpack(ZERO_OPTIONS[tag])
            return dataclasses.replace(pressure, pressure=SEA_LEVEL_PRESSURE_PA).pack()
        if tag == OptionTag.WIFI:
            return navdata.Wifi(link_quality=int(self.wifi_link_quality)).pack()
        return None  # TIME: the server's drone clock; the rest: zero options

    def frame(self, t: float) -> npt.NDArray[np.uint8]:
        """The video source's next frame (index 0, 1, ... one per call: PaVE frame_number - 1)."""
        image = self.video_source(self._frame_index)
        self._frame_index += 1
        return image

    # --- the script ----------------------------------------------------------------------------------------------

    def _set_ctrl(self, major: CtrlStateMajor, minor: int = 0, t: float = 0.0) -> None:
        if (major, minor) != (self._major, self._minor):
            logger.debug("ctrl_state %s/%d -> %s/%d", self._major.name, self._minor, major.name, minor)
        self._major, self._minor = major, minor
        self._phase_start = t

    def _airborne(self) -> bool:
        return self._major in _AIRBORNE

    def _steady_flight(self, t: float) -> None:
        """HOVERING or FLYING as the last in-air PCMD asks."""
        if self._air_progressive:
            self._set_ctrl(CtrlStateMajor.FLYING, FLYING_MINOR_OK, t)
        else:
            self._set_ctrl(CtrlStateMajor.HOVERING, HOVER_MINOR_OK, t)

    def _start_landing(self, t: float) -> None:
        self._landing_from_mm = self._altitude(t)
        self._calib_until = None
        self._lost_com_since = None
        self._set_ctrl(CtrlStateMajor.TRANS_LANDING, LANDING_MINOR_CLOSED_LOOP, t)

    def _altitude(self, t: float) -> int:
        """[mm] reported altitude at t: 0 on the ground and in emergency, ramps during the transitions."""
        if self._emergency or self._major not in _AIRBORNE:
            return 0
        if self._major == CtrlStateMajor.TRANS_TAKEOFF:
            frac = min(1.0, (t - self._phase_start) / self.takeoff_s) if self.takeoff_s > 0 else 1.0
            return round(self.hover_altitude_mm * frac)
        if self._major == CtrlStateMajor.TRANS_LANDING:
            frac = min(1.0, (t - self._phase_start) / self.land_s) if self.land_s > 0 else 1.0
            return round(self._landing_from_mm * (1.0 - frac))
        return int(self.hover_altitude_mm)


__all__ = ["ScriptedModel"]
