"""`SimModel`: the simulator's `DroneModel` — firmware + physics + sensors (`SimDrone`) and the front camera
(`Renderer`) behind the drone side of the wire protocol (`DroneWireServer`).

Called by the wire server's threads — or, in the mock link, by whoever drives the socket-free `DroneEndpoint` —
with the endpoint's lock held (see `services/sim/wire.py`): `advance(t)` steps the physics in fixed steps up to
server time t (sim time == server time), writing every step to the optional ground truth sink (TUM trajectory
file); the `on_*` methods hand parsed AT commands to the firmware (which applies them
after the command latency); `state_bits`/`option` build navdata from the latest `NavdataValues` (measured the
navdata latency ago, as the real WiFi link delivers them); `prepare_frame(t)` captures the exposure's camera poses
under the lock and returns a closure that renders outside it. The video latency is the wire server's
(`NetworkConfig.video_latency_s`): a frame exposed at t carries PaVE timestamp t and leaves at t + latency.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Final

import numpy as np
import numpy.typing as npt

from services.link import navdata as nd
from services.link.navdata import ArdroneState, OptionTag
from services.sim.drone import NavdataValues, SimDrone, Truth
from services.sim.option_writer import OptionWriter
from services.sim.renderer import Renderer

EXPOSURE_S: Final = 1.0 / 60.0  # [s] front-camera exposure used for motion blur (indoor light, 30 fps sensor)
TIME_WRAP_S: Final = 2048  # the navdata time option's 11-bit seconds
Image = npt.NDArray[np.uint8]


class SimModel:
    """Adapts one SimDrone (+ its renderer) to the wire server's DroneModel protocol."""

    def __init__(
        self,
        drone: SimDrone,
        renderer: Renderer | None,
        *,
        on_step: Callable[[Truth], None] | None = None,
        noise_seed: int = 0,
    ) -> None:
        self.drone = drone
        self.renderer = renderer
        self.on_step = on_step
        self._nav: NavdataValues | None = None
        self._nav_t = -1.0
        self._rng = np.random.default_rng(noise_seed)
        self._blank: Image = np.zeros((360, 640), np.uint8)
        self.camera_covered = False  # scenario hook: black frames (lens covered)
        self.camera_frozen = False  # scenario hook: the last image again (frozen video)
        self._last_image: Image = self._blank
        # Called at each camera exposure with (truth at its end, T_world_cam at mid-exposure, mid-exposure time [s]).
        self.on_exposure: Callable[[Truth, npt.NDArray[np.float64], float], None] | None = None

    # --- time --------------------------------------------------------------------------------------------------
    def advance(self, t: float) -> None:
        drone = self.drone
        h = drone.config.physics_dt_s
        if self.on_step is None:
            if t > drone.t:
                drone.step(t - drone.t)
            return
        while drone.t + h / 2 <= t:
            drone.step(h)
            self.on_step(drone.truth())

    # --- inputs ------------------------------------------------------------------------------------------------
    def on_ref(self, value: int, t: float) -> None:
        self.drone.on_ref(value)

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
        self.drone.on_pcmd(flag, roll, pitch, gaz, yaw)

    def on_ftrim(self, t: float) -> None:
        self.drone.on_ftrim()

    def on_calib(self, t: float) -> None:
        self.drone.on_calib(0)

    def on_config(self, key: str, value: str, t: float) -> None:
        self.drone.on_config(key, value)

    def on_at_traffic(self, t: float) -> None:
        self.drone.on_at_traffic()

    def on_reboot(self, t: float) -> None:
        # A reboot of the simulated drone keeps the physics (it is where it is) but not the protocol state,
        # which the wire server resets; the firmware's flight state is left to the physics (it lands).
        self.drone.on_ref(0)

    # --- navdata -----------------------------------------------------------------------------------------------
    def _values(self, t: float) -> NavdataValues:
        if self._nav is None or t != self._nav_t:
            self._nav = self.drone.navdata_values()
            self._nav_t = t
        return self._nav

    def state_bits(self, t: float) -> ArdroneState:
        return self._values(t).state

    def option(self, tag: int, t: float) -> bytes | None:
        build = _OPTION_BUILDERS.get(tag)
        return None if build is None else build(self._values(t))

    # --- camera ------------------------------------------------------------------------------------------------
    def prepare_frame(self, t: float) -> Callable[[], Image]:
        """Capture the exposure (camera poses at its start, middle and end) now; render later, outside the lock."""
        if self.renderer is None or self.camera_covered:
            return lambda: self._blank
        if self.camera_frozen:
            frozen = self._last_image
            return lambda: frozen
        drone = self.drone
        mid = drone.camera_pose(-EXPOSURE_S / 2)
        if self.on_exposure is not None:
            self.on_exposure(drone.truth(), mid, drone.t - EXPOSURE_S / 2)
        start = drone.camera_pose(-EXPOSURE_S)
        end = drone.camera_pose(0.0)
        renderer = self.renderer
        rng = self._rng

        def render() -> Image:
            image = renderer.render(mid, motion=(start, end), rng=rng)
            self._last_image = image
            return image

        return render

    def frame(self, t: float) -> Image:
        return self.prepare_frame(t)()


# --- navdata options ---------------------------------------------------------------------------------------------
# Each option the model fills: a writer of its fields (services/sim/option_writer.py: the same bytes as setting
# them on the all-zero option and packing it, without the per-packet decode/copy) and the values that go in.

_DEMO = OptionWriter(nd.Demo, ("ctrl_state", "vbat_flying_percentage", "theta", "phi", "psi", "altitude", "vx", "vy",
                               "vz"))  # fmt: skip
_RAW = OptionWriter(nd.RawMeasures, ("vbat_raw", "alt_temp_raw"))
_PHYS = OptionWriter(nd.PhysMeasures, ("phys_accs", "phys_gyros"))
_EULER = OptionWriter(nd.EulerAngles, ("theta_a", "phi_a"))
_ALTITUDE = OptionWriter(nd.Altitude, ("altitude_vision", "altitude_vz", "altitude_ref", "altitude_raw"))
_PRESSURE = OptionWriter(nd.PressureRaw, ("pressure", "temperature"))
_MAGNETO = OptionWriter(
    nd.Magneto,
    ("mx", "my", "mz", "magneto_raw", "magneto_rectified", "magneto_offset", "heading_unwrapped",
     "heading_gyro_unwrapped", "heading_fusion_unwrapped", "magneto_calibration_ok"),
)  # fmt: skip
_WIND = OptionWriter(nd.WindSpeed, ("wind_speed", "wind_angle"))


def _time_option(v: NavdataValues) -> bytes:
    whole = math.floor(v.drone_time_s)
    micros = min(999_999, int((v.drone_time_s - whole) * 1e6))
    return nd.Time.from_parts(whole % TIME_WRAP_S, micros).pack()


_OPTION_BUILDERS: Final[dict[int, Callable[[NavdataValues], bytes]]] = {
    OptionTag.DEMO: lambda v: _DEMO.pack(
        v.ctrl_state,
        v.battery_percent,
        v.theta_mdeg,
        v.phi_mdeg,
        v.psi_mdeg,
        v.altitude_mm,
        v.vx_mm_s,
        v.vy_mm_s,
        v.vz_mm_s,
    ),
    OptionTag.TIME: _time_option,
    OptionTag.RAW_MEASURES: lambda v: _RAW.pack(v.vbat_mv, v.altitude_raw_mm),
    OptionTag.PHYS_MEASURES: lambda v: _PHYS.pack(v.phys_accs_mg, v.phys_gyros_deg_s),
    OptionTag.EULER_ANGLES: lambda v: _EULER.pack(v.theta_a_mdeg, v.phi_a_mdeg),
    OptionTag.ALTITUDE: lambda v: _ALTITUDE.pack(
        v.altitude_mm, v.altitude_vz_mm_s, v.altitude_ref_mm, v.altitude_raw_mm
    ),
    OptionTag.PRESSURE_RAW: lambda v: _PRESSURE.pack(v.pressure_pa, v.pressure_temperature_raw),
    OptionTag.MAGNETO: lambda v: _MAGNETO.pack(
        *v.magneto_counts,
        v.magneto_mg,
        v.magneto_rectified_mg,
        v.magneto_offset_mg,
        v.heading_magneto_unwrapped_deg,
        v.heading_gyro_unwrapped_deg,
        v.heading_fusion_unwrapped_deg,
        v.magneto_calibration_ok,
    ),
    OptionTag.WIND_SPEED: lambda v: _WIND.pack(v.wind_speed_m_s, v.wind_angle_deg),
}
