"""The control modes as small behaviour classes run from a queue (tum_ardrone's KIProcedure, STYLE.md 8).

Role: pure logic on the control thread (the controller calls `BehaviourQueue.step` once per tick); nothing here reads
a clock, a socket or the bus. A behaviour looks at the fused state and the time and says what to do:
`update(state, now_ns) -> Fly | Hover | Done`:

- `Fly(target)`: fly the hold law (controller.py) towards this — possibly moving — world-frame target;
- `Hover(reason)`: give the drone to its firmware hover (PCMD flag 0) and say why;
- `Done(ok, message)`: finished (the queue moves on) or failed (the rest of the program is dropped).

Behaviours: `Hold` (here or a target; never ends), `Settle` (hold until still), `Goto` (straight line, trapezoidal
speed profile, arrival tolerance), `BaselineMove` (a goto to the right of where it starts), `HoverFor`, `Land`
(asks the link's ops/land and hovers until it confirms), `RequestKeyframe` (holds while asking the vision
service's ops/keyframe; fails with a clear message when nobody answers), `CheckBaseline` (the init move the filter
measured against the commanded one: flies it again, or fails with the reason). `init_program` chains the paper's map
initialisation: hold, keyframe, 10 cm to the right (and 15 cm up) on navdata-only state, hold, check, keyframe.

Requests to other services go through an `OpsPort` (the service submits them to a worker thread, tests hand in
ready futures): a behaviour never blocks the control loop.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Protocol

from schemas.fusion_state import FusionState
from schemas.geometry import StateVector
from schemas.ops import OpsReply
from services.control.config import GotoConfig, InitConfig, LandConfig

log = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000
REPLY_GRACE_S = 1.0  # [s] a request's reply may come this much after its own timeout before we give up on it


def wrap_angle(a: float) -> float:
    """`a` wrapped to [-π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# --- what a behaviour returns -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Target:
    """A world-frame reference for the hold law: pose, and (for a moving reference) its velocity and acceleration."""

    x: float  # [m] world
    y: float  # [m] world
    z: float  # [m] world, up
    yaw: float  # [rad] counter-clockwise
    vx: float = 0.0  # [m/s] reference velocity, world
    vy: float = 0.0
    vz: float = 0.0
    ax: float = 0.0  # [m/s²] reference acceleration, world (feed-forward)
    ay: float = 0.0
    yaw_rate: float = 0.0  # [rad/s]

    @staticmethod
    def here(s: StateVector) -> Target:
        """Hold the pose of state `s`."""
        return Target(x=s.x, y=s.y, z=s.z, yaw=wrap_angle(s.yaw))

    def at_rest(self) -> Target:
        """The same pose with zero velocity and acceleration."""
        return Target(x=self.x, y=self.y, z=self.z, yaw=self.yaw)

    def as_state(self) -> StateVector:
        """For ControlStatus.target."""
        return StateVector(x=self.x, y=self.y, z=self.z, vx=self.vx, vy=self.vy, vz=self.vz, yaw=self.yaw)

    def moved(self, jump: FrameJump) -> Target:
        """This target re-expressed after the world frame jumped (fusion reset)."""
        c, s = math.cos(jump.dyaw), math.sin(jump.dyaw)
        dx, dy = self.x - jump.old_x, self.y - jump.old_y
        return Target(
            x=jump.new_x + c * dx - s * dy,
            y=jump.new_y + s * dx + c * dy,
            z=self.z + jump.new_z - jump.old_z,
            yaw=wrap_angle(self.yaw + jump.dyaw),
            vx=c * self.vx - s * self.vy,
            vy=s * self.vx + c * self.vy,
            vz=self.vz,
            ax=c * self.ax - s * self.ay,
            ay=s * self.ax + c * self.ay,
            yaw_rate=self.yaw_rate,
        )


@dataclass(frozen=True, slots=True)
class FrameJump:
    """The drone's pose just before and just after a fusion reset (reset_counter changed): the same physical pose
    in the old and in the new world frame, so targets can be carried over."""

    old_x: float
    old_y: float
    old_z: float
    new_x: float
    new_y: float
    new_z: float
    dyaw: float  # [rad] new yaw − old yaw

    @staticmethod
    def between(old: StateVector, new: StateVector) -> FrameJump:
        return FrameJump(old.x, old.y, old.z, new.x, new.y, new.z, wrap_angle(new.yaw - old.yaw))


@dataclass(frozen=True, slots=True)
class Fly:
    """Fly the hold law towards `target`."""

    target: Target


@dataclass(frozen=True, slots=True)
class Hover:
    """Firmware hover (PCMD flag 0), with the reason for ControlStatus.hovering_reason."""

    reason: str


@dataclass(frozen=True, slots=True)
class Done:
    """The behaviour finished (ok) or failed (not ok: the rest of its program is dropped)."""

    ok: bool = True
    message: str = ""


Command = Fly | Hover
Step = Fly | Hover | Done


class OpsPort(Protocol):
    """Asks another service (ops/<verb>) without blocking: the reply arrives in the future."""

    def submit(self, verb: str, timeout_s: float, restart: bool = False) -> Future[OpsReply]: ...


def _reply_of(fut: Future[OpsReply], verb: str) -> OpsReply:
    try:
        return fut.result(timeout=0)
    except Exception as exc:  # the port's worker failed: still a clear reply
        return OpsReply(verb=verb, ok=False, message=f"request failed: {exc}")  # type: ignore[arg-type]


# --- behaviours -------------------------------------------------------------------------------------------------


class Behaviour:
    """Base class. `mode` names it in ControlStatus; `uses_vision`: the vision-lost and covariance rules apply;
    `needs_state`: it needs a fresh fusion state (else the controller hovers instead of running it)."""

    mode: str = "hold"
    uses_vision: bool = True
    needs_state: bool = True

    def start(self, state: FusionState | None, now_ns: int) -> None:
        """Called once, on the first tick it is active."""

    def update(self, state: FusionState, now_ns: int) -> Step:
        raise NotImplementedError

    def target(self) -> Target | None:
        """The pose it is heading for (for the status), if any."""
        return None

    def on_reset(self, jump: FrameJump) -> None:
        """The world frame jumped (fusion reset): re-express targets."""

    def on_resume(self, state: FusionState, now_ns: int) -> None:
        """It runs again after a safety hover."""


class Hold(Behaviour):
    """Hold a pose: `target`, or where the drone is (predicted) when it starts. Never ends."""

    def __init__(self, target: Target | None = None, *, uses_vision: bool = True, mode: str = "hold") -> None:
        self._target = target.at_rest() if target is not None else None
        self.uses_vision = uses_vision
        self.mode = mode

    def start(self, state: FusionState | None, now_ns: int) -> None:
        if self._target is None and state is not None:
            self._target = Target.here(state.predicted)

    def update(self, state: FusionState, now_ns: int) -> Step:
        if self._target is None:
            self._target = Target.here(state.predicted)
        return Fly(self._target)

    def target(self) -> Target | None:
        return self._target

    def on_reset(self, jump: FrameJump) -> None:
        if self._target is not None:
            self._target = self._target.moved(jump)


class Settle(Hold):
    """Hold where it starts until the drone is still: at least `min_s`, until slower than `speed_m_s`, at most
    `max_s` (then done anyway)."""

    def __init__(self, min_s: float, max_s: float, speed_m_s: float, *, uses_vision: bool, mode: str) -> None:
        super().__init__(None, uses_vision=uses_vision, mode=mode)
        self.min_ns = int(min_s * NS_PER_S)
        self.max_ns = int(max_s * NS_PER_S)
        self.speed_m_s = speed_m_s
        self._t0: int | None = None

    def start(self, state: FusionState | None, now_ns: int) -> None:
        super().start(state, now_ns)
        self._t0 = now_ns

    def update(self, state: FusionState, now_ns: int) -> Step:
        t0 = self._t0 if self._t0 is not None else now_ns
        elapsed = now_ns - t0
        p = state.predicted
        speed = math.hypot(p.vx, p.vy)
        if elapsed >= self.max_ns:
            return Done(True, f"settled for {elapsed / NS_PER_S:.1f} s (still {speed:.2f} m/s)")
        if elapsed >= self.min_ns and speed < self.speed_m_s:
            return Done(True, f"still ({speed:.2f} m/s) after {elapsed / NS_PER_S:.1f} s")
        return super().update(state, now_ns)


@dataclass(frozen=True, slots=True)
class Trapezoid:
    """A rest-to-rest speed profile over `distance` [m]: accelerate at `accel`, cruise at ≤ `speed`, decelerate."""

    distance: float
    speed: float
    accel: float
    t_accel: float = field(init=False)
    t_cruise: float = field(init=False)
    v_peak: float = field(init=False)

    def __post_init__(self) -> None:
        d, v, a = max(self.distance, 0.0), self.speed, self.accel
        if d * a <= v * v:  # never reaches cruise speed: a triangle
            t_a = math.sqrt(d / a)
            object.__setattr__(self, "t_accel", t_a)
            object.__setattr__(self, "t_cruise", 0.0)
            object.__setattr__(self, "v_peak", a * t_a)
        else:
            object.__setattr__(self, "t_accel", v / a)
            object.__setattr__(self, "t_cruise", (d - v * v / a) / v)
            object.__setattr__(self, "v_peak", v)

    @property
    def duration(self) -> float:
        return 2.0 * self.t_accel + self.t_cruise

    def at(self, t: float) -> tuple[float, float, float]:
        """(position along the path [m], speed [m/s], acceleration [m/s²]) at time t [s] after the start."""
        a, ta, tc, vp = self.accel, self.t_accel, self.t_cruise, self.v_peak
        if t <= 0.0:
            return 0.0, 0.0, 0.0
        if t < ta:
            return 0.5 * a * t * t, a * t, a
        d_a = 0.5 * a * ta * ta
        if t < ta + tc:
            return d_a + vp * (t - ta), vp, 0.0
        td = t - ta - tc
        if td < ta:
            return d_a + vp * tc + vp * td - 0.5 * a * td * td, vp - a * td, -a
        return max(self.distance, 0.0), 0.0, 0.0


class Goto(Behaviour):
    """Fly a straight line to `goal` (x, y, z, yaw) with a trapezoidal speed profile (speed and acceleration from
    GotoConfig, or `speed_m_s`), yaw turning at a limited rate; done once within the arrival tolerances for the
    dwell time. The reference carries its velocity and acceleration (D term and feed-forward)."""

    mode = "goto"

    def __init__(
        self,
        goal: Target | None,
        cfg: GotoConfig,
        *,
        speed_m_s: float | None = None,
        uses_vision: bool = True,
        mode: str = "goto",
    ) -> None:
        self.goal = goal.at_rest() if goal is not None else None
        self.cfg = cfg
        self.speed_m_s = speed_m_s if speed_m_s is not None else cfg.speed_m_s
        self.uses_vision = uses_vision
        self.mode = mode
        self._start: Target | None = None
        self._t0 = 0
        self._profile = Trapezoid(0.0, 1.0, 1.0)
        self._dir = (0.0, 0.0, 0.0)
        self._yaw_span = 0.0
        self._arrived_since: int | None = None
        self._ref: Target | None = None

    def _goal_for(self, here: StateVector) -> Target:
        assert self.goal is not None
        return self.goal

    def _plan(self, here: StateVector, now_ns: int) -> None:
        self.goal = self._goal_for(here)
        start = Target.here(here)
        dx, dy, dz = self.goal.x - start.x, self.goal.y - start.y, self.goal.z - start.z
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        self._dir = (dx / dist, dy / dist, dz / dist) if dist > 1e-9 else (0.0, 0.0, 0.0)
        self._profile = Trapezoid(dist, self.speed_m_s, self.cfg.accel_m_s2)
        self._yaw_span = wrap_angle(self.goal.yaw - start.yaw)
        self._start = start
        self._t0 = now_ns
        self._arrived_since = None

    def start(self, state: FusionState | None, now_ns: int) -> None:
        if state is not None:
            self._plan(state.predicted, now_ns)

    def reference(self, now_ns: int) -> Target:
        """The moving reference at time now_ns."""
        assert self._start is not None and self.goal is not None
        t = (now_ns - self._t0) / NS_PER_S
        s, v, a = self._profile.at(t)
        ux, uy, uz = self._dir
        st = self._start
        yaw_turn = self.cfg.yaw_rate_rad_s * t
        if yaw_turn >= abs(self._yaw_span):
            yaw, yaw_rate = self.goal.yaw, 0.0
        else:
            sign = 1.0 if self._yaw_span >= 0.0 else -1.0
            yaw, yaw_rate = wrap_angle(st.yaw + sign * yaw_turn), sign * self.cfg.yaw_rate_rad_s
        return Target(
            x=st.x + ux * s,
            y=st.y + uy * s,
            z=st.z + uz * s,
            yaw=yaw,
            vx=ux * v,
            vy=uy * v,
            vz=uz * v,
            ax=ux * a,
            ay=uy * a,
            yaw_rate=yaw_rate,
        )

    def update(self, state: FusionState, now_ns: int) -> Step:
        if self._start is None:
            self._plan(state.predicted, now_ns)
        assert self.goal is not None
        ref = self.reference(now_ns)
        self._ref = ref
        p, g, c = state.predicted, self.goal, self.cfg
        dist = math.sqrt((g.x - p.x) ** 2 + (g.y - p.y) ** 2 + (g.z - p.z) ** 2)
        speed = math.sqrt(p.vx**2 + p.vy**2 + p.vz**2)
        yaw_err = abs(wrap_angle(g.yaw - p.yaw))
        there = dist < c.arrive_position_m and speed < c.arrive_speed_m_s and yaw_err < c.arrive_yaw_rad
        if there:
            if self._arrived_since is None:
                self._arrived_since = now_ns
            if now_ns - self._arrived_since >= int(c.arrive_dwell_s * NS_PER_S):
                took = (now_ns - self._t0) / NS_PER_S
                return Done(True, f"arrived at ({g.x:.2f}, {g.y:.2f}, {g.z:.2f}) m within {dist:.3f} m in {took:.1f} s")
        else:
            self._arrived_since = None
        return Fly(ref)

    def target(self) -> Target | None:
        return self.goal

    def on_reset(self, jump: FrameJump) -> None:
        if self.goal is not None:
            self.goal = self.goal.moved(jump)
        self._start = None  # re-planned from where the drone is on the next update

    def on_resume(self, state: FusionState, now_ns: int) -> None:
        self._plan(state.predicted, now_ns)  # from where the safety hover left it


class BaselineMove(Goto):
    """Move `right_m` to the right of where it starts (body −y at the starting yaw) and `up_m` up, same yaw (or to
    `goal`, a re-flight's). With `max_extra_s` it is done (ok) at the latest that long after its reference reached the
    goal, arrived or not: the map initialisation measures the move the filter saw, it needs no exact goal, and a long
    wait lets the navdata-only displacement drift. `origin` (the filtered position at its start, where keyframe 1 was
    taken) and `commanded` (the move, world frame) are for `CheckBaseline`, which also carries `origin` through a
    fusion reset."""

    def __init__(
        self,
        right_m: float,
        cfg: GotoConfig,
        *,
        speed_m_s: float,
        uses_vision: bool,
        mode: str,
        up_m: float = 0.0,
        max_extra_s: float | None = None,
        goal: Target | None = None,
    ) -> None:
        super().__init__(goal, cfg, speed_m_s=speed_m_s, uses_vision=uses_vision, mode=mode)
        self.right_m = right_m
        self.up_m = up_m
        self.max_extra_s = max_extra_s
        self.origin: Target | None = None  # the filtered position at its start (keyframe 1's), for CheckBaseline
        self.commanded: tuple[float, float, float] = (0.0, 0.0, 0.0)  # [m] world frame: the move it was told to fly

    def start(self, state: FusionState | None, now_ns: int) -> None:
        super().start(state, now_ns)
        if state is not None:
            self._mark(state)

    def _mark(self, state: FusionState) -> None:
        s = state.state
        self.origin = Target(x=s.x, y=s.y, z=s.z, yaw=s.yaw)
        yaw = wrap_angle(state.predicted.yaw)
        self.commanded = (self.right_m * math.sin(yaw), -self.right_m * math.cos(yaw), self.up_m)

    def update(self, state: FusionState, now_ns: int) -> Step:
        if self.origin is None:
            self._mark(state)
        step = super().update(state, now_ns)
        if self.max_extra_s is None or isinstance(step, Done) or self._start is None:
            return step
        took = (now_ns - self._t0) / NS_PER_S
        if took >= self._profile.duration + self.max_extra_s:
            p, g = state.predicted, self.goal
            assert g is not None
            off = math.sqrt((g.x - p.x) ** 2 + (g.y - p.y) ** 2 + (g.z - p.z) ** 2)
            return Done(True, f"moved for {took:.1f} s, {off:.3f} m from the goal (not waited for)")
        return step

    def _goal_for(self, here: StateVector) -> Target:
        if self.goal is not None:
            return self.goal
        # Body y (left) in the world is (−sin ψ, cos ψ): to the right is (sin ψ, −cos ψ).
        yaw = wrap_angle(here.yaw)
        return Target(
            x=here.x + self.right_m * math.sin(yaw),
            y=here.y - self.right_m * math.cos(yaw),
            z=here.z + self.up_m,
            yaw=yaw,
        )


class HoverFor(Behaviour):
    """Firmware hover for `duration_s`, then done."""

    needs_state = False
    uses_vision = False

    def __init__(self, duration_s: float, reason: str, *, mode: str = "hover") -> None:
        self.duration_ns = int(duration_s * NS_PER_S)
        self.reason = reason
        self.mode = mode
        self._t0: int | None = None

    def start(self, state: FusionState | None, now_ns: int) -> None:
        self._t0 = now_ns

    def update(self, state: FusionState, now_ns: int) -> Step:
        t0 = self._t0 if self._t0 is not None else now_ns
        if now_ns - t0 >= self.duration_ns:
            return Done(True, f"hovered {self.duration_ns / NS_PER_S:.1f} s")
        return Hover(self.reason)


class Land(Behaviour):
    """Ask the link to land (ops/land, which replies once LANDED) and hover meanwhile; retry a failed request
    `attempts` times, `retry_s` apart. Take-off and landing are the link's: this only asks."""

    mode = "land"
    needs_state = False
    uses_vision = False

    def __init__(self, port: OpsPort, cfg: LandConfig, reason: str) -> None:
        self.port = port
        self.cfg = cfg
        self.reason = reason
        self._pending: Future[OpsReply] | None = None
        self._failures = 0
        self._retry_at: int | None = None
        self._deadline_ns = 0
        self._last_error = ""

    def _ask(self, now_ns: int) -> None:
        self._pending = self.port.submit("land", self.cfg.timeout_s)
        self._deadline_ns = now_ns + int((self.cfg.timeout_s + REPLY_GRACE_S) * NS_PER_S)
        self._retry_at = None

    def start(self, state: FusionState | None, now_ns: int) -> None:
        self._ask(now_ns)

    def update(self, state: FusionState, now_ns: int) -> Step:
        if self._pending is None:
            if self._retry_at is not None and now_ns >= self._retry_at:
                self._ask(now_ns)
        elif self._pending.done() or now_ns > self._deadline_ns:
            if self._pending.done():
                reply = _reply_of(self._pending, "land")
            else:
                reply = OpsReply(verb="land", ok=False, message=f"no reply within {self.cfg.timeout_s:.1f} s")
            self._pending = None
            if reply.ok:
                return Done(True, f"landed ({self.reason}): {reply.message}")
            self._failures += 1
            self._last_error = reply.message
            if self._failures >= self.cfg.attempts:
                return Done(False, f"ops/land failed {self._failures} times ({self.reason}): {reply.message}")
            self._retry_at = now_ns + int(self.cfg.retry_s * NS_PER_S)
        why = f"landing ({self.reason}): waiting for the link's ops/land"
        if self._last_error:
            why += f"; last attempt failed: {self._last_error}"
        return Hover(why)


class RequestKeyframe(Hold):
    """Hold where it starts while asking the vision service for a keyframe (ops/keyframe); fails clearly when the
    request is refused or unanswered within `timeout_s` (the port's reply, or our own deadline a little later).
    The first keyframe of an initialisation is asked with `restart`: an earlier manoeuvre that failed after its first
    keyframe (e.g. CheckBaseline's final refusal) left the vision service waiting for a second one, and this new first
    keyframe must not be taken as that second."""

    def __init__(self, port: OpsPort, timeout_s: float, label: str, *, uses_vision: bool, mode: str) -> None:
        super().__init__(None, uses_vision=uses_vision, mode=mode)
        self.port = port
        self.timeout_s = timeout_s
        self.label = label
        self.restart = label == "first"
        self._pending: Future[OpsReply] | None = None
        self._deadline_ns = 0

    def start(self, state: FusionState | None, now_ns: int) -> None:
        super().start(state, now_ns)
        self._pending = self.port.submit("keyframe", self.timeout_s, restart=self.restart)
        self._deadline_ns = now_ns + int((self.timeout_s + REPLY_GRACE_S) * NS_PER_S)

    def _failed(self, why: str) -> Done:
        return Done(
            False,
            f"map initialisation failed at the {self.label} keyframe: ops/keyframe {why}; "
            "is the vision service running?",
        )

    def update(self, state: FusionState, now_ns: int) -> Step:
        if self._pending is None:
            self.start(state, now_ns)
        assert self._pending is not None
        if self._pending.done():
            reply = _reply_of(self._pending, "keyframe")
            if reply.ok:
                return Done(True, f"{self.label} keyframe: {reply.message or 'taken'}")
            return self._failed(f"unanswered or refused ({reply.message})")
        if now_ns > self._deadline_ns:
            return self._failed(f"unanswered: no reply within {self.timeout_s + REPLY_GRACE_S:.1f} s")
        return super().update(state, now_ns)


MIN_CHECKED_CLIMB_M = 0.02  # [m] a commanded climb at least this large must be measured going the commanded way
BASELINE_CHECK_REASON = "the baseline move disagrees with the command"  # services/ops/mission.py retries on it


def _cm(v: tuple[float, float, float]) -> str:
    return f"({v[0] * 100:+.1f}, {v[1] * 100:+.1f}, {v[2] * 100:+.1f}) cm"


def baseline_disagreement(
    measured: tuple[float, float, float], commanded: tuple[float, float, float], init: InitConfig
) -> str:
    """Why the init move the filter measured (its displacement since keyframe 1, world frame [m]) disagrees with the
    `commanded` one — a climb measured the wrong way or too small, a displacement too short, too long or too far off
    the commanded direction (InitConfig.baseline_check_*) — or '' when it agrees."""
    what = f"measured {_cm(measured)}, commanded {_cm(commanded)}"
    cz, mz = commanded[2], measured[2]
    if abs(cz) >= MIN_CHECKED_CLIMB_M:
        need = init.baseline_check_min_climb_fraction * abs(cz)
        if mz * math.copysign(1.0, cz) < need:
            went = f"{abs(mz) * 100:.1f} cm {'down' if mz < 0.0 else 'up'}"
            told = f"{abs(cz) * 100:.1f} cm {'up' if cz > 0.0 else 'down'}"
            return (
                f"{BASELINE_CHECK_REASON}: it went {went} where {told} was commanded (at least {need * 100:.1f} cm "
                f"that way needed: the altimeter fixes the map's scale from this climb) ({what})"
            )
    c_len = math.sqrt(sum(c * c for c in commanded))
    m_len = math.sqrt(sum(m * m for m in measured))
    if c_len <= 0.0:
        return ""
    lo, hi = init.baseline_check_length_ratio_min, init.baseline_check_length_ratio_max
    if not lo * c_len <= m_len <= hi * c_len:
        return (
            f"{BASELINE_CHECK_REASON}: it measured {m_len * 100:.1f} cm where {c_len * 100:.1f} cm was commanded "
            f"(allowed {lo:.2f}-{hi:.2f} x) ({what})"
        )
    cos = sum(m * c for m, c in zip(measured, commanded, strict=True)) / (m_len * c_len)
    angle = math.acos(max(-1.0, min(1.0, cos)))
    if angle > init.baseline_check_max_angle_rad:
        return (
            f"{BASELINE_CHECK_REASON}: its direction is {math.degrees(angle):.0f} deg off the commanded one "
            f"(> {math.degrees(init.baseline_check_max_angle_rad):.0f} deg) ({what})"
        )
    return ""


class CheckBaseline(Behaviour):
    """Before the second keyframe: the filter's displacement since `move` started (keyframe 1) must agree with the
    commanded move (`baseline_disagreement`). It does: done. It does not: fly again towards the commanded goal from
    `move.origin` (a `BaselineMove` to that goal, waiting up to `settle_max_s` for the arrival, then a `Settle`) and
    check again, at most `InitConfig.baseline_check_reflights` times; then fail with the reason (the rest of the
    program, the second keyframe, is dropped). Keyframe 1 stays taken throughout: the vision service waits for the
    second."""

    mode = "init"
    uses_vision = False

    def __init__(self, move: BaselineMove, init: InitConfig, goto: GotoConfig) -> None:
        self.move = move
        self.init = init
        self.goto = goto
        self.reflights = 0
        self.reasons: list[str] = []  # every disagreement seen, in order
        self._sub: deque[Behaviour] = deque()  # the running re-flight: BaselineMove, then Settle
        self._sub_started = False

    def target(self) -> Target | None:
        if self._sub:
            return self._sub[0].target()
        return self.move.goal

    def on_reset(self, jump: FrameJump) -> None:
        # The move has left the queue by now (it runs before this): its origin is carried here, once.
        if self.move.origin is not None:
            self.move.origin = self.move.origin.moved(jump)
        for b in self._sub:
            b.on_reset(jump)

    def on_resume(self, state: FusionState, now_ns: int) -> None:
        if self._sub and self._sub_started:
            self._sub[0].on_resume(state, now_ns)

    def _goal(self) -> Target:
        o = self.move.origin
        assert o is not None
        c = self.move.commanded
        return Target(x=o.x + c[0], y=o.y + c[1], z=o.z + c[2], yaw=o.yaw)

    def update(self, state: FusionState, now_ns: int) -> Step:
        while self._sub:
            b = self._sub[0]
            if not self._sub_started:
                b.start(state, now_ns)
                self._sub_started = True
            out = b.update(state, now_ns)
            if not isinstance(out, Done):
                return out
            self._sub.popleft()
            self._sub_started = False
        o = self.move.origin
        if o is None:  # the move never saw a state: nothing to compare (cannot happen in a program)
            return Done(True, "baseline move not measured")
        s = state.state
        measured = (s.x - o.x, s.y - o.y, s.z - o.z)
        why = baseline_disagreement(measured, self.move.commanded, self.init)
        if not why:
            again = f" after {self.reflights} re-flight(s)" if self.reflights else ""
            return Done(
                True, f"baseline move {_cm(measured)} agrees with the command {_cm(self.move.commanded)}{again}"
            )
        self.reasons.append(why)
        if self.reflights >= self.init.baseline_check_reflights:
            return Done(
                False,
                f"map initialisation failed before the second keyframe: {why}; "
                f"{self.reflights} re-flight(s) did not fix it",
            )
        self.reflights += 1
        log.warning("map initialisation: %s; flying it again (%d of %d)", why, self.reflights,
                    self.init.baseline_check_reflights)  # fmt: skip
        i, flags = self.init, {"uses_vision": False, "mode": "init"}
        # The re-flight waits for the arrival (3-D, GotoConfig's tolerances) up to `settle_max_s` past its reference:
        # a move that went wrong is mostly the slow vertical loop in a gust, which the first move's short
        # `baseline_max_extra_s` cut short.
        self._sub = deque([
            BaselineMove(0.0, self.goto, speed_m_s=i.baseline_speed_m_s, max_extra_s=i.settle_max_s,
                         goal=self._goal(), **flags),  # type: ignore[arg-type]
            Settle(i.settle_min_s, i.settle_max_s, i.settle_speed_m_s, **flags),  # type: ignore[arg-type]
        ])  # fmt: skip
        return self.update(state, now_ns)


def init_program_steps(port: OpsPort, init: InitConfig, goto: GotoConfig) -> list[Behaviour]:
    """The automatic map initialisation (the paper's manual procedure, automated as tum's autoInit): hold still,
    keyframe 1, move the known baseline to the right and up on navdata-only state, hold still, check the move the
    filter saw against the command (`CheckBaseline`, unless InitConfig.baseline_check is off), keyframe 2."""
    settle = {"uses_vision": False, "mode": "init"}
    move = BaselineMove(
        init.baseline_right_m,
        goto,
        speed_m_s=init.baseline_speed_m_s,
        up_m=init.baseline_up_m,
        max_extra_s=init.baseline_max_extra_s,
        **settle,  # type: ignore[arg-type]
    )
    check: list[Behaviour] = [CheckBaseline(move, init, goto)] if init.baseline_check else []
    return [
        Settle(init.settle_min_s, init.settle_max_s, init.settle_speed_m_s, **settle),  # type: ignore[arg-type]
        RequestKeyframe(port, init.keyframe_timeout_s, "first", **settle),  # type: ignore[arg-type]
        move,
        Settle(init.settle_min_s, init.settle_max_s, init.settle_speed_m_s, **settle),  # type: ignore[arg-type]
        *check,
        RequestKeyframe(port, init.keyframe_timeout_s, "second", **settle),  # type: ignore[arg-type]
    ]


# --- the queue --------------------------------------------------------------------------------------------------


@dataclass
class Program:
    """A named sequence of behaviours: `then` runs after the last step succeeded (e.g. hold at the goal), `on_fail`
    after a step failed (None: idle — the firmware hover). `result` is set to (ok, message) when the steps end."""

    name: str
    steps: list[Behaviour]
    then: Behaviour | None = None
    on_fail: Behaviour | None = None
    result: Future[tuple[bool, str]] = field(default_factory=Future)

    def finish(self, ok: bool, message: str) -> None:
        if not self.result.done():
            self.result.set_result((ok, message))


MAX_CHAINED_STEPS = 16  # Done → next behaviour within one tick, at most this many times


class BehaviourQueue:
    """Runs one program at a time, one behaviour at a time (control thread only)."""

    def __init__(self) -> None:
        self.program: Program | None = None
        self.current: Behaviour | None = None
        self._pending: deque[Behaviour] = deque()
        self._started = False
        self._tail: Behaviour | None = None  # the program's `then`, once its steps are done
        self.last_message = ""

    @property
    def active(self) -> bool:
        return self.peek() is not None

    @property
    def name(self) -> str:
        return self.program.name if self.program is not None else ""

    def replace(self, program: Program, reason: str = "") -> None:
        """Run `program` from now on; the running one ends with (False, 'superseded ...')."""
        self.clear(reason or f"superseded by {program.name}")
        self.program = program
        self._pending = deque(program.steps)
        self._tail = program.then
        if not program.steps:
            program.finish(True, "nothing to do")
            self._pending = deque([program.then] if program.then is not None else [])
            self._tail = None

    def clear(self, reason: str) -> None:
        """Stop everything (idle); a running program ends with (False, reason)."""
        if self.program is not None:
            self.program.finish(False, reason)
        self.program = None
        self.current = None
        self._pending.clear()
        self._tail = None
        self._started = False

    def peek(self) -> Behaviour | None:
        """The behaviour that runs now (made current if it was waiting), or None when idle."""
        if self.current is None and self._pending:
            self.current = self._pending.popleft()
            self._started = False
        return self.current

    def behaviours(self) -> list[Behaviour]:
        out = [self.current] if self.current is not None else []
        out.extend(self._pending)
        if self._tail is not None:
            out.append(self._tail)
        return out

    def on_reset(self, jump: FrameJump) -> None:
        for b in self.behaviours():
            b.on_reset(jump)

    def on_resume(self, state: FusionState, now_ns: int) -> None:
        if self.current is not None and self._started:
            self.current.on_resume(state, now_ns)

    def step(self, state: FusionState, now_ns: int) -> Command | None:
        """One tick of the running behaviour: its command, or None when idle."""
        for _ in range(MAX_CHAINED_STEPS):
            b = self.peek()
            if b is None:
                self.program = None
                return None
            if not self._started:
                b.start(state, now_ns)
                self._started = True
            out = b.update(state, now_ns)
            if not isinstance(out, Done):
                return out
            self.last_message = out.message
            self.current = None
            prog = self.program
            if not out.ok:
                self._pending.clear()
                self._tail = None
                if prog is not None:
                    prog.finish(False, out.message)
                    if prog.on_fail is not None:
                        self._pending.append(prog.on_fail)
                continue
            if not self._pending and self._tail is not None:
                if prog is not None:
                    prog.finish(True, out.message)
                self._pending.append(self._tail)
                self._tail = None
            elif not self._pending and prog is not None:
                prog.finish(True, out.message)
        return Hover("behaviour queue: too many steps finished in one tick")
