"""The safety rules of the control loop (DESIGN.md "Safety is part of every service"), as one pure assessment.

Role: the controller (controller.py) calls `Safety.assess` once per tick on the control thread with the latest
fusion state and navdata; the result says what overrides the running behaviour, most severe first:

- `stop`:  emergency seen in navdata, or the drone is not flying → command nothing at all (the link serves
           ops/emergency and take-off/landing; control only steps aside);
- `land`:  battery low (below `land_battery_pct`, or the firmware's VBAT_LOW flag) → land (via the link);
- `fence`: outside the geofence (radius about the world origin, height above the floor) while a flying mode is
           active → hover, then land (the controller does not police flights it is not making);
- `hover`: no / stale navdata, no / stale fusion state → firmware hover (PCMD flag 0) whatever the mode;
- `hover_vision`: position covariance above its bound, the visual map refused by fusion (its motion disagrees
           with navdata), or vision lost longer than its bound → firmware hover for
           the modes that fly on vision (the map-initialisation manoeuvre flies on navdata and is exempt).

Every reason is a sentence with the numbers, published as ControlStatus.hovering_reason. `geofence_refusal` checks
a goto target against the same fence. Nothing here reads a clock: `now_ns` is passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from schemas.fusion_state import FusionState
from schemas.geometry import STATE_DIM
from schemas.navdata import Navdata
from services.control.config import SafetyConfig
from services.link.navdata import CtrlStateMajor

NS_PER_S: Final = 1_000_000_000
AIRBORNE_STEADY: Final = frozenset({CtrlStateMajor.FLYING, CtrlStateMajor.HOVERING, CtrlStateMajor.TRANS_GOTOFIX})
"""ctrl_state majors in which PCMD motion commands act (as the link's `flying_state`)."""


def ctrl_major(nav: Navdata) -> int:
    return (nav.ctrl_state >> 16) & 0xFFFF


def is_airborne(nav: Navdata) -> bool:
    """The drone flies steadily (HOVERING / FLYING / TRANS_GOTOFIX), so PCMD motion commands act."""
    return nav.flying and ctrl_major(nav) in AIRBORNE_STEADY


def position_cov_trace(state: FusionState) -> float:
    """[m²] Trace of the x, y, z block of the 10x10 covariance."""
    c = state.covariance
    return c[0] + c[STATE_DIM + 1] + c[2 * STATE_DIM + 2]


@dataclass(frozen=True, slots=True)
class Assessment:
    """What overrides the behaviour this tick; empty strings mean "no"."""

    stop: str = ""
    emergency: bool = False
    land: str = ""
    fence: str = ""
    hover: str = ""
    hover_vision: str = ""


class Safety:
    """The rules, with the one piece of memory they need: since when vision has been lost."""

    def __init__(self, cfg: SafetyConfig) -> None:
        self.cfg = cfg
        self._vision_lost_since_ns: int | None = None

    def _track_vision(self, state: FusionState | None, now_ns: int) -> None:
        if state is None:
            return
        if state.vision_lost:
            if self._vision_lost_since_ns is None:
                self._vision_lost_since_ns = now_ns
        else:
            self._vision_lost_since_ns = None

    def vision_lost_for_s(self, now_ns: int, since_ns: int | None = None) -> float:
        """[s] How long vision has been lost, counted from `since_ns` at the earliest (a mode's start)."""
        if self._vision_lost_since_ns is None:
            return 0.0
        t0 = self._vision_lost_since_ns if since_ns is None else max(self._vision_lost_since_ns, since_ns)
        return max(now_ns - t0, 0) / NS_PER_S

    def assess(
        self, state: FusionState | None, nav: Navdata | None, now_ns: int, vision_grace_from_ns: int | None = None
    ) -> Assessment:
        """The overrides for this tick. `vision_grace_from_ns`: when the running vision-based mode started (vision
        lost before then does not count against it)."""
        c = self.cfg
        self._track_vision(state, now_ns)
        # Navdata: emergency, flying, battery.
        if nav is None:
            return Assessment(hover="no navdata from the link yet")
        if nav.emergency:
            return Assessment(stop="emergency reported by the drone: not commanding", emergency=True)
        nav_age = (now_ns - nav.t_sample_ns) / NS_PER_S
        if nav_age > c.max_navdata_age_s:
            return Assessment(hover=f"navdata {nav_age:.2f} s old (> {c.max_navdata_age_s:.2f} s)")
        if not is_airborne(nav):
            return Assessment(stop=f"drone not flying ({nav.ctrl_state_name or 'unknown state'})")
        land = ""
        if nav.battery_pct < c.land_battery_pct:
            land = f"battery {nav.battery_pct:.0f} % < {c.land_battery_pct:.0f} %"
        elif c.land_on_low_battery_flag and nav.low_battery:
            land = f"battery low (VBAT_LOW at {nav.battery_pct:.0f} %)"
        # Fusion state.
        if state is None:
            return Assessment(land=land, hover="no fusion state yet")
        age = (now_ns - state.t_sample_ns) / NS_PER_S
        if age > c.max_state_age_s:
            return Assessment(land=land, hover=f"fusion state {age:.2f} s old (> {c.max_state_age_s:.2f} s)")
        fence = self.fence_breach(state, nav)
        hover_vision = ""
        trace = position_cov_trace(state)
        if trace > c.max_position_cov_trace_m2:
            hover_vision = f"position covariance trace {trace:.3f} m² > {c.max_position_cov_trace_m2:.3f} m²"
        elif c.require_map and state.vision_refused:
            hover_vision = "the visual map disagrees with navdata (fusion refused it): re-initialise the map"
        elif c.require_map:
            lost = self.vision_lost_for_s(now_ns, vision_grace_from_ns)
            if lost > c.max_vision_lost_s:
                hover_vision = f"vision lost for {lost:.1f} s (> {c.max_vision_lost_s:.1f} s)"
        return Assessment(land=land, fence=fence, hover_vision=hover_vision)

    def fence_breach(self, state: FusionState, nav: Navdata | None) -> str:
        """Why the drone (filtered or predicted position, ultrasound height) is outside the geofence, or ''."""
        c = self.cfg
        for s in (state.state, state.predicted):
            r = math.hypot(s.x, s.y)
            if r > c.geofence_radius_m:
                return f"geofence: {r:.2f} m from the origin (> {c.geofence_radius_m:.2f} m)"
        if nav is not None and nav.altitude > c.geofence_altitude_m:
            return f"geofence: {nav.altitude:.2f} m above the floor (> {c.geofence_altitude_m:.2f} m)"
        return ""

    def geofence_refusal(self, x: float, y: float, z: float, state: FusionState, nav: Navdata | None) -> str:
        """Why a target (world x, y, z) lies outside the geofence, or ''. The floor's world z is estimated from the
        drone's own z minus its ultrasound height."""
        c = self.cfg
        r = math.hypot(x, y)
        if r > c.geofence_radius_m:
            return (
                f"target ({x:.2f}, {y:.2f}) m is {r:.2f} m from the origin, outside the geofence radius "
                f"{c.geofence_radius_m:.2f} m"
            )
        if nav is not None:
            height = z - (state.predicted.z - nav.altitude)
            if height > c.geofence_altitude_m:
                return (
                    f"target z {z:.2f} m is {height:.2f} m above the floor, above the geofence altitude "
                    f"{c.geofence_altitude_m:.2f} m"
                )
            if height < c.geofence_min_altitude_m:
                return (
                    f"target z {z:.2f} m is {height:.2f} m above the floor, below the minimum "
                    f"{c.geofence_min_altitude_m:.2f} m"
                )
        return ""
