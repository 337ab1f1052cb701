"""The hold law and the controller: behaviours from a queue, safety overrides, ControlCommand out.

Role: the pure core of the control service (no bus, no clock, no threads of its own). The service's control thread
calls `Controller.tick(state, navdata, now_ns)` on every new fusion state (and at least every 1.5 periods) and
`Controller.request(ops_request, now_ns)` for the operator's hold / goto / init; tests call the same with scripted
or simulated inputs.

The hold law follows the paper's "Drone Control": four independent PID controllers for x, y, z and yaw on the
**predicted** state (FusionState.predicted, the state at the time the command will act), D on the estimated
velocity; the x/y outputs (world frame) are rotated into the drone frame by its yaw and used as the two tilt
angles, z as the vertical speed, yaw as the rotation rate. With the project's signs (schemas/control_command.py) a
desired acceleration along body +x (forward) is pitch > 0 (nose down) and along body +y (left) is roll < 0.
Every output is clamped (the x/y pair as a vector to the tilt limit) and lies in [-1, 1].

Disturbance feed-forward (ControlConfig.disturbance_feedforward): fusion estimates the horizontal acceleration its
model of the commands does not explain (turbulence, wind, the trim error; FusionState.disturbance_x/y, world frame,
at the predicted time, with variances; with fusion's wind states it includes the wind's drag c_drag·w, so the
drone leans into a steady wind). The law adds the tilt that cancels it, −atan(gain·d/g)/euler_angle_max per
world axis (clamped as a vector to `disturbance_ff_max_u`), to the x/y outputs before the rotation into the body, so a
steady push leaves no PD offset and a gust is answered before it has moved the drone. It is off while either
variance is above `disturbance_ff_max_sigma_m_s2`² or absent (0: an older fusion); below, each axis is shrunk by
d²/(d² + (k·σ)²) (`disturbance_ff_shrink_sigmas`, `shrunk`): a wind's drag passes whole, indoor noise mostly not.

When the fusion state carries no real prediction (predicted not ahead of now by `min_prediction_lead_s`), the
slower `xy_unpredicted` gains fly: the loop then carries the whole measurement delay (tune.py).

Coasting (coast.py, ControlConfig.coast): when the fusion state goes stale (older than `max_state_age_s`: fusion
killed, hung, its messages lost) while navdata is fresh, a plain hold or goto (never take-off, init, land, the
geofence's landing, an emergency) keeps flying for up to `coast.max_s` on the controller's own dead reckoning from
the last fresh state, through the same behaviours, hold law and safety rules (geofence and covariance bound on the
coasted estimate). The status says so: hovering_reason "coasting on navdata: ..." while the commands are the hold
law's (ControlCommand.hover false). A fresh state ends it at once — except one that fails only the covariance
bound with the same reset_counter (a restarted fusion resumed from its note, position uncertain until vision
re-takes it), which the coast bridges while its own estimate stays within the bound; a state with another
reset_counter is used at once with the usual frame jump, measured from the coasted estimate. After `coast.max_s`,
with navdata stale, or when a safety rule trips on the coasted estimate: the firmware hover as without coasting,
until a fresh state comes.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from concurrent.futures import Future
from dataclasses import dataclass

from schemas.control_command import ControlCommand
from schemas.control_status import ControlStatus
from schemas.fusion_state import FusionState
from schemas.geometry import StateVector
from schemas.navdata import Navdata
from schemas.ops import OpsRequest
from services.control.behaviours import (
    Behaviour,
    BehaviourQueue,
    Fly,
    FrameJump,
    Goto,
    Hold,
    Hover,
    HoverFor,
    Land,
    OpsPort,
    Program,
    Target,
    init_program_steps,
    wrap_angle,
)
from services.control.coast import Coaster
from services.control.config import ControlConfig
from services.control.pid import Pid, clamp
from services.control.safety import Assessment, Safety, is_airborne, position_cov_trace

log = logging.getLogger(__name__)

GRAVITY_M_S2 = 9.80665
NS_PER_S = 1_000_000_000
MAX_DT_S = 0.2  # [s] a longer gap between ticks integrates as this (a stalled thread must not wind up)
NO_STATE = FusionState()  # handed to behaviours that need no state (needs_state False) when there is none


def world_to_body(x_world: float, y_world: float, yaw: float) -> tuple[float, float]:
    """A horizontal world vector in the body frame (x forward, y left) of a drone at `yaw` [rad, CCW]."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * x_world + s * y_world, -s * x_world + c * y_world


@dataclass(frozen=True, slots=True)
class LawOutput:
    """Command fractions in the project's signs, and the errors for the status."""

    roll: float
    pitch: float
    yaw_rate: float
    vz: float
    error_xy: float  # [m]
    error_z: float  # [m]
    error_yaw: float  # [rad]


class HoldLaw:
    """PID x, y (world axes), z and yaw → roll, pitch, vz, yaw-rate fractions."""

    def __init__(self, cfg: ControlConfig) -> None:
        self.cfg = cfg
        self.pid_x = Pid(cfg.xy)
        self.pid_y = Pid(cfg.xy)
        self.pid_z = Pid(cfg.z)
        self.pid_yaw = Pid(cfg.yaw)
        m = cfg.model
        self._tilt_max = m.euler_angle_max_rad
        self.predicted_gains = True

    def reset(self) -> None:
        for p in (self.pid_x, self.pid_y, self.pid_z, self.pid_yaw):
            p.reset()

    def use_prediction_gains(self, predicted: bool) -> None:
        gains = self.cfg.xy if predicted else self.cfg.xy_unpredicted
        if predicted != self.predicted_gains:
            log.info(
                "x/y gains: %s (Kp %.2f, Kd %.2f)", "predicted" if predicted else "unpredicted", gains.kp, gains.kd
            )
        self.predicted_gains = predicted
        self.pid_x.gains = gains
        self.pid_y.gains = gains

    def _tilt_ff(self, accel: float, vel: float) -> float:
        """[u] Tilt fraction for a reference acceleration and the drag at a reference speed (model)."""
        a = accel + self.cfg.model.speed_drag_1_s * vel
        return math.atan(a / GRAVITY_M_S2) / self._tilt_max

    def disturbance_ff(self, dx: float, dy: float) -> tuple[float, float]:
        """[u] World-frame x/y tilt fractions that cancel a disturbance acceleration (dx, dy) [m/s²]:
        −atan(gain·d/g)/euler_angle_max per axis, the pair clamped as a vector to `disturbance_ff_max_u`."""
        cfg = self.cfg
        k = cfg.disturbance_ff_gain
        fx = -math.atan(k * dx / GRAVITY_M_S2) / self._tilt_max
        fy = -math.atan(k * dy / GRAVITY_M_S2) / self._tilt_max
        norm = math.hypot(fx, fy)
        limit = cfg.disturbance_ff_max_u
        if not math.isfinite(norm):
            return 0.0, 0.0
        if norm > limit:
            fx, fy = fx * limit / norm, fy * limit / norm
        return fx, fy

    def compute(
        self, s: StateVector, t: Target, dt: float, disturbance: tuple[float, float] | None = None
    ) -> LawOutput:
        """The outputs for state `s` (the predicted state) towards `t`; `disturbance` [m/s²] (world x, y), if
        given, is cancelled by a tilt (`disturbance_ff`)."""
        cfg = self.cfg
        ff = cfg.feedforward
        ex, ey, ez = t.x - s.x, t.y - s.y, t.z - s.z
        eyaw = wrap_angle(t.yaw - s.yaw)
        dfx, dfy = self.disturbance_ff(*disturbance) if disturbance is not None else (0.0, 0.0)
        ux = self.pid_x.update(ex, t.vx - s.vx, dt, (self._tilt_ff(t.ax, t.vx) if ff else 0.0) + dfx)
        uy = self.pid_y.update(ey, t.vy - s.vy, dt, (self._tilt_ff(t.ay, t.vy) if ff else 0.0) + dfy)
        # The pair as a vector: never more tilt than the limit in any direction.
        limit = min(self.pid_x.gains.out_max, -self.pid_x.gains.out_min)
        norm = math.hypot(ux, uy)
        if norm > limit:
            ux, uy = ux * limit / norm, uy * limit / norm
        bx, by = world_to_body(ux, uy, s.yaw)
        vz_ff = t.vz / cfg.model.control_vz_max_m_s if ff else 0.0
        uz = self.pid_z.update(ez, t.vz - s.vz, dt, vz_ff)
        yaw_ff = t.yaw_rate / cfg.model.control_yaw_rad_s if ff else 0.0
        uyaw = self.pid_yaw.update(eyaw, t.yaw_rate - s.yaw_rate, dt, yaw_ff)
        return LawOutput(
            roll=clamp(-by, -1.0, 1.0) + 0.0,
            pitch=clamp(bx, -1.0, 1.0) + 0.0,
            yaw_rate=clamp(uyaw, -1.0, 1.0) + 0.0,
            vz=clamp(uz, -1.0, 1.0) + 0.0,
            error_xy=math.hypot(ex, ey),
            error_z=ez,
            error_yaw=eyaw,
        )


def shrunk(d: float, var: float, k_sigmas: float) -> float:
    """[m/s²] An estimate `d` with variance `var` shrunk towards 0 by d²/(d² + k²·var) (Wiener-like; `k_sigmas` 0:
    unchanged): one well above its σ (a steady wind's drag, ~0.6 m/s² against σ ~0.1) passes whole, one within its
    σ (indoor turbulence, ~0.02) is mostly left to the feedback, so its noise is not flown."""
    s2 = k_sigmas * k_sigmas * max(var, 0.0)
    if s2 <= 0.0:
        return d
    return d * d * d / (d * d + s2)


@dataclass(frozen=True, slots=True)
class TickOutput:
    """What one tick publishes: a command (None: publish nothing) and the status."""

    command: ControlCommand | None
    status: ControlStatus


@dataclass
class Ticket:
    """The controller's answer to an operator request: accepted or not (with why), and for goto / init a future
    set to (ok, message) when the manoeuvre ends."""

    accepted: bool
    message: str
    done: Future[tuple[bool, str]] | None = None


LANDING_PROGRAMS = frozenset({"land", "geofence"})
COASTING_BEHAVIOURS = (Hold, Goto)  # exactly these types (not the init manoeuvre's Settle, BaselineMove, ...)
COAST_PREFIX = "coasting on navdata"
INIT_BASELINE_RANGE_M = (0.02, 1.0)  # [m] an ops/init baseline_m must lie in ± this (room to fly, parallax)
# [-] an ops/init baseline_m longer than the configured move climbs at least this x its length (InitConfig's
# baseline_up_m sign, at most its 0.5 m bound): the vision service takes the map's scale from the altimeter only when
# the move climbs steeply enough (mapper_core.ALTIMETER_MIN_DIRECTION_Z 0.3), else from the navdata-only length,
# which drifts (gymnasium, 10-50 cm right + 15 cm up: -35..+67 % vs truth). 0.4: 1 m climbs 40 cm (direction 22 deg
# up), so three long retries stay below the 2.5 m geofence.
INIT_MIN_CLIMB_RATIO = 0.4


class Controller:
    """Behaviour queue + hold law + safety (see the module docstring). Control thread only."""

    def __init__(self, cfg: ControlConfig, ops: OpsPort) -> None:
        self.cfg = cfg
        self.ops = ops
        self.law = HoldLaw(cfg)
        self.safety = Safety(cfg.safety)
        self.queue = BehaviourQueue()
        self.state: FusionState | None = None
        self.nav: Navdata | None = None
        self._last_tick_ns: int | None = None
        self._reset_counter: int | None = None
        self._last_predicted: StateVector | None = None
        self._commanding = False  # the last tick sent a motion or hover command
        self._paused = False  # the running behaviour waits out a safety hover
        self._vision_mode_since_ns: int | None = None  # since when vision-based modes fly without a break
        self._vision_used_ns: int | None = None  # the last tick whose state had vision_used
        self._sequence = 0
        self.emergency = False
        self.coaster = Coaster(cfg.coast, cfg.model, cfg.model.prediction_horizon_s)
        self._coast_since_ns: int | None = None  # the first tick of the running coast
        self._coast_spent = ""  # why the last coast ended (no new coast until a fresh state), or ''
        self._flew_coasting = False  # this tick's command came from the hold law on the dead reckoning

    @property
    def coasting(self) -> bool:
        """The last tick flew on the dead reckoning (coast.py)."""
        return self._coast_since_ns is not None

    # --- per tick ------------------------------------------------------------------------------------------------

    def tick(self, state: FusionState | None, nav: Navdata | None, now_ns: int) -> TickOutput:
        """One control step with the latest inputs."""
        self._flew_coasting = False
        out = self._step(state, nav, now_ns)
        if self._coast_since_ns is not None and not self._flew_coasting:  # a landing, the geofence, idle, ...
            self._end_coast(out.status.hovering_reason or out.status.mode, now_ns)
        return out

    def _step(self, state: FusionState | None, nav: Navdata | None, now_ns: int) -> TickOutput:
        dt = self.cfg.period_s if self._last_tick_ns is None else (now_ns - self._last_tick_ns) / NS_PER_S
        dt = min(max(dt, 0.0), MAX_DT_S)
        self._last_tick_ns = now_ns
        if state is not None and state.vision_used:
            self._vision_used_ns = now_ns
        self.state, self.nav = state, nav  # requests are judged on the real state, never on a coasted one
        state, coast_reason = self._coast(state, nav, now_ns)
        if state is not None:
            self._detect_reset(state)
        current = self.queue.peek()
        # Vision lost before a vision-based mode took over (e.g. right after the map initialisation) does not count.
        flies_on_vision = current is not None and current.uses_vision
        if flies_on_vision and self._vision_mode_since_ns is None:
            self._vision_mode_since_ns = now_ns
        elif not flies_on_vision:
            self._vision_mode_since_ns = None
        a = self.safety.assess(state, nav, now_ns, self._vision_mode_since_ns)
        self.emergency = a.emergency
        if a.stop:
            return self._stop(a.stop, now_ns)
        self._apply_latched(a)
        current = self.queue.peek()
        if current is None:
            return self._idle(a, now_ns)
        override = ""
        if current.needs_state:
            override = a.hover or (a.hover_vision if current.uses_vision else "")
            if not override and state is None:
                override = "no fusion state yet"
        if override:
            if coast_reason:
                self._end_coast(override, now_ns)
            if self._coast_spent:
                override = f"{override} ({self._coast_spent})"
            self._paused = True
            return self._hover(override, now_ns)
        if state is None:  # a behaviour that needs no state (land, hover) gets a placeholder
            state = NO_STATE
        elif self._paused:
            self._paused = False
            self.law.reset()
            self.queue.on_resume(state, now_ns)
        out = self.queue.step(state, now_ns)
        if out is None:
            return self._idle(a, now_ns)
        if isinstance(out, Hover):
            return self._hover(out.reason, now_ns)
        return self._fly(state, out, dt, now_ns, coast_reason)

    # --- coasting (coast.py) ---------------------------------------------------------------------------------------

    def _coast(self, state: FusionState | None, nav: Navdata | None, now_ns: int) -> tuple[FusionState | None, str]:
        """The state to fly on this tick and, when it is the dead reckoning, the status text (else '')."""
        c, sc = self.cfg.coast, self.cfg.safety
        coaster = self.coaster
        if state is None:
            return state, ""
        age = (now_ns - state.t_sample_ns) / NS_PER_S
        fresh = age <= sc.max_state_age_s
        anchor = coaster.anchor
        same_frame = anchor is not None and anchor.reset_counter == state.reset_counter
        trace = position_cov_trace(state)
        uncertain = trace > sc.max_position_cov_trace_m2
        if fresh and not (self.coasting and same_frame and uncertain):
            if self._coast_since_ns is not None:
                log.info(
                    "coasting ends after %.2f s: the fusion state is back", (now_ns - self._coast_since_ns) / NS_PER_S
                )
            self._coast_since_ns = None
            self._coast_spent = ""
            coaster.anchor_on(state, nav)
            if nav is not None:
                coaster.advance(nav)
            return state, ""
        if nav is not None:
            coaster.advance(nav)
        why = self._coast_refusal(state, nav, now_ns, same_frame)
        if why:
            if self.coasting:
                self._end_coast(why, now_ns)
            return state, ""
        assert nav is not None
        since = self._coast_since_ns if self._coast_since_ns is not None else now_ns
        est = coaster.estimate(nav, now_ns)
        if est is None:
            return state, ""
        if self._coast_since_ns is None:
            log.warning("coasting on navdata dead reckoning: the fusion state is %.2f s old", age)
        self._coast_since_ns = since
        spent = (now_ns - since) / NS_PER_S
        what = (
            f"the fusion state's position covariance trace {trace:.3f} m² > {sc.max_position_cov_trace_m2:.3f} m²"
            if fresh
            else f"fusion state {age:.2f} s old (> {sc.max_state_age_s:.2f} s)"
        )
        return est, f"{COAST_PREFIX} ({what}), {spent:.2f} of {c.max_s:.1f} s"

    def _coast_refusal(self, state: FusionState, nav: Navdata | None, now_ns: int, same_frame: bool) -> str:
        """Why this tick may not coast ('' if it may)."""
        c, sc = self.cfg.coast, self.cfg.safety
        if c.max_s <= 0.0:
            return "coasting off"
        if self._coast_spent:
            return self._coast_spent
        if nav is None or (now_ns - nav.t_sample_ns) / NS_PER_S > sc.max_navdata_age_s:
            return "navdata stale too"
        if self.emergency or nav.emergency or not is_airborne(nav):
            return "not flying"
        cur = self.queue.peek()
        if cur is None or type(cur) not in COASTING_BEHAVIOURS or self.queue.name in LANDING_PROGRAMS:
            return "no hold or goto running"
        if self.coaster.anchor is None or not same_frame:
            return "no fusion state to coast from"
        if self._coast_since_ns is None and self._paused:
            return "already hovering"
        if self._coast_since_ns is not None and (now_ns - self._coast_since_ns) / NS_PER_S > c.max_s:
            return f"coast limit {c.max_s:.1f} s"
        return ""

    def _end_coast(self, why: str, now_ns: int) -> None:
        """End the running coast: none again until a fresh fusion state; the hover reasons until then say why."""
        if self._coast_since_ns is None:
            return
        spent = (now_ns - self._coast_since_ns) / NS_PER_S
        log.warning("coasting ends after %.2f s: %s; firmware hover", spent, why)
        self._coast_since_ns = None
        self._coast_spent = f"after coasting {spent:.2f} s: {why}"

    def _detect_reset(self, state: FusionState) -> None:
        if (
            self._reset_counter is not None
            and state.reset_counter != self._reset_counter
            and self._last_predicted is not None
        ):
            jump = FrameJump.between(self._last_predicted, state.predicted)
            log.info("fusion reset (%d → %d): targets carried over", self._reset_counter, state.reset_counter)
            self.queue.on_reset(jump)
            self.law.reset()
        self._reset_counter = state.reset_counter
        self._last_predicted = state.predicted

    def _apply_latched(self, a: Assessment) -> None:
        name = self.queue.name if self.queue.active else ""
        if a.land and name != "land":
            log.warning("landing: %s", a.land)
            self.queue.replace(Program("land", [Land(self.ops, self.cfg.land, a.land)]), a.land)
        elif a.fence and self.queue.active and name not in LANDING_PROGRAMS:
            log.warning("%s: hover, then land", a.fence)
            steps: list[Behaviour] = [
                HoverFor(self.cfg.safety.geofence_hover_s, f"{a.fence}: hovering, then landing", mode="geofence"),
                Land(self.ops, self.cfg.land, a.fence),
            ]
            self.queue.replace(Program("geofence", steps), a.fence)

    def _status(self, mode: str, reason: str, now_ns: int, law: LawOutput | None = None) -> ControlStatus:
        cur = self.queue.current
        target = cur.target() if cur is not None else None
        return ControlStatus(
            t_sample_ns=now_ns,
            mode=mode,
            target=target.as_state() if target is not None else None,
            error_xy=law.error_xy if law is not None else 0.0,
            error_z=law.error_z if law is not None else 0.0,
            error_yaw=law.error_yaw if law is not None else 0.0,
            hovering_reason=reason,
        )

    def _command(
        self, now_ns: int, *, hover: bool, roll: float = 0.0, pitch: float = 0.0, yaw_rate: float = 0.0, vz: float = 0.0
    ) -> ControlCommand:
        self._sequence += 1
        return ControlCommand(
            t_sample_ns=now_ns,
            ttl_ms=self.cfg.command_ttl_ms,
            source="control",
            sequence=self._sequence,
            hover=hover,
            roll=roll,
            pitch=pitch,
            yaw_rate=yaw_rate,
            vz=vz,
        )

    def _stop(self, reason: str, now_ns: int) -> TickOutput:
        if self.queue.active:
            log.warning("control stops: %s", reason)
            self.queue.clear(reason)
        self._commanding = False
        self._paused = False
        self.law.reset()
        mode = "emergency" if self.emergency else "idle"
        return TickOutput(None, self._status(mode, reason, now_ns))

    def _idle(self, a: Assessment, now_ns: int) -> TickOutput:
        # Idle publishes nothing (the link hovers on stale commands; teleop may command), except one explicit hover
        # right after a flying mode ends, so the firmware hover starts now and not when the last command expires.
        cmd = self._command(now_ns, hover=True) if self._commanding else None
        self._commanding = False
        self._paused = False
        self.law.reset()
        notes = [n for n in (a.hover, self.queue.last_message) if n]
        reason = "idle: firmware hover" + (f" ({'; '.join(notes)})" if notes else "")
        return TickOutput(cmd, self._status("idle", reason, now_ns))

    def _hover(self, reason: str, now_ns: int) -> TickOutput:
        self._commanding = True
        self.law.reset()
        self.coaster.sent(now_ns, 0.0, 0.0)
        cur = self.queue.current
        mode = cur.mode if cur is not None else "idle"
        return TickOutput(self._command(now_ns, hover=True), self._status(mode, reason, now_ns))

    def disturbance(self, state: FusionState) -> tuple[float, float] | None:
        """[m/s²] The disturbance (world x, y) the hold law should cancel, or None: feed-forward off, no estimate
        (both variances 0, e.g. an older fusion) or an estimate too uncertain to lean into."""
        cfg = self.cfg
        if not cfg.disturbance_feedforward:
            return None
        vx, vy = state.disturbance_var_x, state.disturbance_var_y
        if vx <= 0.0 and vy <= 0.0:
            return None
        limit = cfg.disturbance_ff_max_sigma_m_s2**2
        if not (vx <= limit and vy <= limit):
            return None
        return shrunk(state.disturbance_x, vx, cfg.disturbance_ff_shrink_sigmas), shrunk(
            state.disturbance_y, vy, cfg.disturbance_ff_shrink_sigmas
        )

    def _fly(self, state: FusionState, out: Fly, dt: float, now_ns: int, note: str = "") -> TickOutput:
        lead_s = (state.t_predicted_ns - now_ns) / NS_PER_S
        self.law.use_prediction_gains(lead_s >= self.cfg.min_prediction_lead_s)
        law = self.law.compute(state.predicted, out.target, dt, self.disturbance(state))
        self._commanding = True
        cmd = self._command(now_ns, hover=False, roll=law.roll, pitch=law.pitch, yaw_rate=law.yaw_rate, vz=law.vz)
        self.coaster.sent(now_ns, law.roll, law.pitch)
        self._flew_coasting = bool(note)
        cur = self.queue.current
        return TickOutput(cmd, self._status(cur.mode if cur is not None else "hold", note, now_ns, law))

    # --- operator requests -----------------------------------------------------------------------------------------

    def _refusal(self, now_ns: int, needs_map: bool) -> str:
        nav, state, c = self.nav, self.state, self.cfg.safety
        if nav is None:
            return "no navdata from the link (is `dronestab link` running?)"
        if nav.emergency:
            return "the drone is in emergency"
        if not is_airborne(nav):
            return f"the drone is not flying ({nav.ctrl_state_name or 'unknown state'}): take off first (ops/takeoff)"
        if self.queue.active and self.queue.name in LANDING_PROGRAMS:
            return f"landing ({self.queue.name}): requests refused until landed"
        if state is None:
            return "no fusion state (is the fusion service running?)"
        age = (now_ns - state.t_sample_ns) / NS_PER_S
        if age > c.max_state_age_s:
            return f"the fusion state is {age:.2f} s old (> {c.max_state_age_s:.2f} s)"
        if needs_map and c.require_map and state.vision_refused:
            return "the visual map disagrees with navdata (fusion refused it): run ops/init again"
        if needs_map and c.require_map and not state.vision_used:
            # A moment without vision (fusion re-taking the pose after a new map, a dropped frame) is not "no map":
            # the same bound as the safety rule that would hover a vision-based mode.
            since = None if self._vision_used_ns is None else (now_ns - self._vision_used_ns) / NS_PER_S
            if since is None:
                return (
                    "the visual map does not exist yet (fusion reports vision not used): run ops/init first "
                    "(or configure require_map = false to fly on navdata alone)"
                )
            if since > c.max_vision_lost_s:
                return f"vision lost for {since:.1f} s (> {c.max_vision_lost_s:.1f} s): fusion runs on navdata alone"
        return ""

    def request(self, req: OpsRequest, now_ns: int) -> Ticket:
        """Accept or refuse an operator request (hold, goto, init), with the inputs of the last tick."""
        for name in ("x", "y", "z", "yaw"):  # NaN passes every range comparison: refuse it before the fence
            v = getattr(req, name)
            if v is not None and not math.isfinite(v):
                return Ticket(False, f"{req.verb}: {name} = {v} is not a finite number")
        if req.verb == "hold":
            return self._request_hold(req, now_ns)
        if req.verb == "goto":
            return self._request_goto(req, now_ns)
        if req.verb == "init":
            return self._request_init(req, now_ns)
        return Ticket(False, f"control does not serve ops/{req.verb}")

    def _target_from(self, req: OpsRequest) -> Target:
        assert self.state is not None
        here = Target.here(self.state.predicted)
        return Target(
            x=here.x if req.x is None else req.x,
            y=here.y if req.y is None else req.y,
            z=here.z if req.z is None else req.z,
            yaw=here.yaw if req.yaw is None else wrap_angle(req.yaw),
        )

    def _fence(self, t: Target) -> str:
        assert self.state is not None
        return self.safety.geofence_refusal(t.x, t.y, t.z, self.state, self.nav)

    def _request_hold(self, req: OpsRequest, now_ns: int) -> Ticket:
        if why := self._refusal(now_ns, needs_map=True):
            return Ticket(False, why)
        assert self.state is not None
        target = self._target_from(req)
        if any(v is not None for v in (req.x, req.y, req.z)) and (why := self._fence(target)):
            return Ticket(False, why)
        p = self.state.predicted
        far = math.dist((p.x, p.y, p.z), (target.x, target.y, target.z)) > self.cfg.goto.arrive_position_m
        turn = abs(wrap_angle(target.yaw - p.yaw)) > self.cfg.goto.arrive_yaw_rad
        steps: list[Behaviour] = [Goto(target, self.cfg.goto)] if far or turn else []
        program = Program("hold", steps, then=Hold(target))
        self.queue.replace(program, "new hold request")
        return Ticket(
            True,
            f"holding at ({target.x:.2f}, {target.y:.2f}, {target.z:.2f}) m, yaw {math.degrees(target.yaw):.0f}°",
            program.result,
        )

    def _request_goto(self, req: OpsRequest, now_ns: int) -> Ticket:
        if req.x is None or req.y is None or req.z is None:
            return Ticket(False, "goto needs x, y and z (world frame, m) and optionally yaw (rad)")
        if why := self._refusal(now_ns, needs_map=True):
            return Ticket(False, why)
        target = self._target_from(req)
        if why := self._fence(target):
            return Ticket(False, why)
        program = Program("goto", [Goto(target, self.cfg.goto)], then=Hold(target))
        self.queue.replace(program, "new goto request")
        return Ticket(
            True,
            f"going to ({target.x:.2f}, {target.y:.2f}, {target.z:.2f}) m, yaw {math.degrees(target.yaw):.0f}°",
            program.result,
        )

    def _request_init(self, req: OpsRequest, now_ns: int) -> Ticket:
        if why := self._refusal(now_ns, needs_map=False):
            return Ticket(False, why)
        init = self.cfg.init
        if req.baseline_m is not None:
            lo, hi = INIT_BASELINE_RANGE_M
            if not lo <= abs(req.baseline_m) <= hi:
                return Ticket(False, f"init: baseline {req.baseline_m:.3f} m outside ±[{lo:.2f}, {hi:.2f}] m")
            up = init.baseline_up_m
            if abs(req.baseline_m) > abs(init.baseline_right_m):
                up = math.copysign(min(max(abs(up), INIT_MIN_CLIMB_RATIO * abs(req.baseline_m)), 0.5), up)
            init = dataclasses.replace(init, baseline_right_m=req.baseline_m, baseline_up_m=up)
        steps = init_program_steps(self.ops, init, self.cfg.goto)
        program = Program("init", steps, then=Hold())
        self.queue.replace(program, "map initialisation requested")
        return Ticket(True, "map initialisation started", program.result)
