"""services/control/controller.py, behaviours.py, safety.py with scripted inputs (no bus, no simulator):
the frame rotation and signs, the hold law, the behaviour queue, every safety rule, operator requests, and a
property test that no command ever leaves [-1, 1]."""

from __future__ import annotations

import dataclasses
import math
from concurrent.futures import Future

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.control_command import ControlCommand
from schemas.fusion_state import FusionState
from schemas.geometry import StateVector, Vec3
from schemas.navdata import Navdata
from schemas.ops import OpsReply, OpsRequest
from services.control.behaviours import (
    BehaviourQueue,
    Done,
    Fly,
    FrameJump,
    Goto,
    Hold,
    Hover,
    HoverFor,
    Program,
    RequestKeyframe,
    Target,
    Trapezoid,
)
from services.control.config import CoastConfig, ControlConfig, InitConfig, SafetyConfig
from services.control.controller import Controller, HoldLaw, world_to_body
from services.link.navdata import CtrlStateMajor

NS = 1_000_000_000
T0 = 1_700_000_000 * NS
DT_NS = NS // 30
HOVERING = (int(CtrlStateMajor.HOVERING) << 16) | 0
LANDED = int(CtrlStateMajor.LANDED) << 16


# --- helpers ------------------------------------------------------------------------------------------------------


class FakePort:
    """OpsPort: answers at once (ok / refused) or never (None)."""

    def __init__(self, answer: bool | None = True, message: str = "done") -> None:
        self.answer = answer
        self.message = message
        self.calls: list[str] = []

    def submit(self, verb: str, timeout_s: float, restart: bool = False) -> Future[OpsReply]:
        self.calls.append(verb + (" (restart)" if restart else ""))
        fut: Future[OpsReply] = Future()
        if self.answer is not None:
            fut.set_result(OpsReply(verb=verb, ok=self.answer, message=self.message))  # type: ignore[arg-type]
        return fut


def sv(**kw: float) -> StateVector:
    base = {"x": 0.0, "y": 0.0, "z": 1.0}
    base.update(kw)
    return StateVector(**base)


def fstate(now: int, s: StateVector | None = None, *, age_s: float = 0.05, lead_s: float = 0.2, cov: float = 1e-4,
           vision: bool = True, reset: int = 0) -> FusionState:  # fmt: skip
    s = s or sv()
    c = [0.0] * 100
    for i in range(3):
        c[i * 11] = cov
    return FusionState(
        t_sample_ns=now - int(age_s * NS),
        t_pub_ns=now,
        state=s,
        predicted=s,
        t_predicted_ns=now + int(lead_s * NS),
        covariance=c,
        vision_used=vision,
        vision_lost=not vision,
        reset_counter=reset,
    )


def nav(now: int, *, flying: bool = True, battery: float = 80.0, emergency: bool = False, low: bool = False,
        altitude: float = 1.0, age_s: float = 0.02) -> Navdata:  # fmt: skip
    return Navdata(
        t_sample_ns=now - int(age_s * NS),
        flying=flying,
        ctrl_state=HOVERING if flying else LANDED,
        ctrl_state_name="HOVERING" if flying else "LANDED",
        battery_pct=battery,
        emergency=emergency,
        low_battery=low,
        altitude=altitude,
    )


class Rig:
    """A controller ticked at 30 Hz with scripted inputs."""

    def __init__(self, cfg: ControlConfig | None = None, port: FakePort | None = None) -> None:
        self.cfg = cfg or ControlConfig()
        self.port = port or FakePort()
        self.ctrl = Controller(self.cfg, self.port)
        self.now = T0

    def tick(self, state: FusionState | None = None, navdata: Navdata | None = None, **kw: object):
        self.now += DT_NS
        st_ = state if state is not None else fstate(self.now, **kw)  # type: ignore[arg-type]
        nd = navdata if navdata is not None else nav(self.now)
        return self.ctrl.tick(st_, nd, self.now)

    def request(self, **kw: object):
        return self.ctrl.request(OpsRequest(**kw), self.now)  # type: ignore[arg-type]

    def hold(self, s: StateVector | None = None):
        self.tick(fstate(self.now + DT_NS, s))
        ticket = self.request(verb="hold")
        assert ticket.accepted, ticket.message
        return ticket


# --- frame rotation and signs ----------------------------------------------------------------------------------------


def test_world_to_body_rotation() -> None:
    assert world_to_body(1.0, 0.0, 0.0) == pytest.approx((1.0, 0.0))
    # Facing world +y (yaw 90°): world +x is to the drone's right (body −y).
    assert world_to_body(1.0, 0.0, math.pi / 2) == pytest.approx((0.0, -1.0), abs=1e-12)
    assert world_to_body(0.0, 1.0, math.pi / 2) == pytest.approx((1.0, 0.0), abs=1e-12)


def test_target_ahead_with_yaw_0_is_pitch_forward() -> None:
    law = HoldLaw(ControlConfig())
    out = law.compute(sv(yaw=0.0), Target(x=0.1, y=0.0, z=1.0, yaw=0.0), 1 / 30)
    assert out.pitch > 0.0  # nose down → forward
    assert out.roll == pytest.approx(0.0, abs=1e-12)


def test_target_ahead_in_world_with_yaw_90_gives_roll_right_not_pitch() -> None:
    """World +x while facing +y: the target is to the right → roll > 0 (right side down moves right), no pitch."""
    law = HoldLaw(ControlConfig())
    out = law.compute(sv(yaw=math.pi / 2), Target(x=0.1, y=0.0, z=1.0, yaw=math.pi / 2), 1 / 30)
    assert out.roll > 0.0
    assert out.pitch == pytest.approx(0.0, abs=1e-9)
    assert out.roll == pytest.approx(ControlConfig().xy.kp * 0.1)


def test_target_left_gives_negative_roll_and_yaw_and_z_signs() -> None:
    law = HoldLaw(ControlConfig())
    out = law.compute(sv(), Target(x=0.0, y=0.1, z=1.2, yaw=0.3), 1 / 30)
    assert out.roll < 0.0  # left: roll < 0
    assert out.vz > 0.0  # target above: climb
    assert out.yaw_rate > 0.0  # target yaw counter-clockwise: yaw rate > 0
    out = law.compute(sv(yaw=3.0), Target(x=0.0, y=0.0, z=1.0, yaw=-3.0), 1 / 30)
    assert out.yaw_rate > 0.0  # the short way round, through ±π
    assert out.error_yaw == pytest.approx(2 * math.pi - 6.0)


def test_derivative_uses_the_estimated_velocity() -> None:
    cfg = ControlConfig()
    law = HoldLaw(cfg)
    still = law.compute(sv(), Target(x=0.1, y=0.0, z=1.0, yaw=0.0), 1 / 30).pitch
    moving = law.compute(sv(vx=0.1), Target(x=0.1, y=0.0, z=1.0, yaw=0.0), 1 / 30).pitch
    assert still - moving == pytest.approx(cfg.xy.kd * 0.1)


def test_tilt_pair_is_clamped_as_a_vector() -> None:
    cfg = ControlConfig()
    out = HoldLaw(cfg).compute(sv(yaw=0.4), Target(x=5.0, y=5.0, z=1.0, yaw=0.4), 1 / 30)
    assert math.hypot(out.roll, out.pitch) == pytest.approx(cfg.xy.out_max)


# --- behaviours and the queue -------------------------------------------------------------------------------------


def test_trapezoid_profile() -> None:
    p = Trapezoid(1.0, 0.5, 0.5)
    assert p.t_accel == pytest.approx(1.0) and p.t_cruise == pytest.approx(1.0)
    assert p.duration == pytest.approx(3.0)
    assert p.at(p.duration)[0] == pytest.approx(1.0)
    assert p.at(1.5) == pytest.approx((0.5, 0.5, 0.0))
    tri = Trapezoid(0.1, 0.5, 0.5)  # never reaches cruise
    assert tri.v_peak < 0.5 and tri.at(tri.duration + 1)[0] == pytest.approx(0.1)


def test_queue_runs_steps_in_order_then_the_tail() -> None:
    q = BehaviourQueue()
    s = fstate(T0)
    prog = Program("p", [HoverFor(0.1, "a"), HoverFor(0.1, "b")], then=Hold(Target(1.0, 2.0, 1.0, 0.0)))
    q.replace(prog)
    t = T0
    seen = []
    for _ in range(20):
        out = q.step(s, t)
        seen.append(out.reason if isinstance(out, Hover) else "fly")
        t += DT_NS
    assert seen[0] == "a" and "b" in seen and seen[-1] == "fly"
    assert prog.result.result(0) == (True, "hovered 0.1 s")
    assert isinstance(q.step(s, t), Fly)


def test_queue_failed_step_drops_the_rest_and_runs_on_fail() -> None:
    q = BehaviourQueue()
    port = FakePort(answer=False, message="nobody home")
    prog = Program("init", [RequestKeyframe(port, 1.0, "first", uses_vision=False, mode="init"),
                            HoverFor(1.0, "never")], on_fail=HoverFor(0.5, "after failure"))  # fmt: skip
    q.replace(prog)
    out = q.step(fstate(T0), T0)
    ok, msg = prog.result.result(0)
    assert not ok and "first keyframe" in msg and "nobody home" in msg and "vision service" in msg
    assert isinstance(out, Hover) and out.reason == "after failure"


def test_new_program_supersedes_the_running_one() -> None:
    q = BehaviourQueue()
    first = Program("a", [HoverFor(5.0, "a")])
    q.replace(first)
    q.step(fstate(T0), T0)
    q.replace(Program("b", [HoverFor(5.0, "b")]))
    ok, msg = first.result.result(0)
    assert not ok and "superseded" in msg
    assert q.name == "b"


def test_hold_target_carried_over_a_frame_jump() -> None:
    h = Hold(Target(1.0, 0.0, 1.0, 0.0))
    # The same physical pose was (0, 0, 1, yaw 0) and is now (5, 5, 1, yaw 90°): the target 1 m ahead stays ahead.
    h.on_reset(FrameJump.between(sv(), sv(x=5.0, y=5.0, yaw=math.pi / 2)))
    t = h.target()
    assert t is not None
    assert (t.x, t.y, t.z) == pytest.approx((5.0, 6.0, 1.0))
    assert t.yaw == pytest.approx(math.pi / 2)


def test_goto_reference_moves_and_arrives() -> None:
    cfg = ControlConfig().goto
    g = Goto(Target(1.0, 0.0, 1.0, 0.0), cfg)
    g.start(fstate(T0), T0)
    mid = g.reference(T0 + int(1.0 * NS))
    assert 0.0 < mid.x < 1.0 and mid.vx > 0.0
    end = g.reference(T0 + 10 * NS)
    assert end.x == pytest.approx(1.0) and end.vx == 0.0
    at_goal = fstate(T0, sv(x=1.0))
    t = T0 + 10 * NS
    out = g.update(at_goal, t)
    assert isinstance(out, Fly)
    out = g.update(at_goal, t + int(cfg.arrive_dwell_s * NS) + 1)
    assert isinstance(out, Done) and out.ok and "arrived" in out.message


def test_keyframe_request_never_answered_fails_after_its_deadline() -> None:
    b = RequestKeyframe(FakePort(answer=None), 0.5, "first", uses_vision=False, mode="init")
    b.start(fstate(T0), T0)
    assert isinstance(b.update(fstate(T0), T0 + NS), Fly)  # still within 0.5 + 1 s
    out = b.update(fstate(T0), T0 + 2 * NS)
    assert isinstance(out, Done) and not out.ok
    assert "unanswered" in out.message and "vision service" in out.message


# --- the controller: modes, publishing, safety rules ------------------------------------------------------------------


def test_idle_publishes_nothing() -> None:
    rig = Rig()
    for _ in range(5):
        out = rig.tick()
        assert out.command is None
        assert out.status.mode == "idle"


def test_hold_flies_then_idle_sends_one_hover() -> None:
    rig = Rig()
    rig.hold()
    out = rig.tick(s=sv(x=-0.1))
    assert out.command is not None and not out.command.hover
    assert out.command.pitch > 0.0 and out.status.mode == "hold" and out.status.hovering_reason == ""
    assert out.command.ttl_ms == rig.cfg.command_ttl_ms and out.command.t_sample_ns == rig.now
    rig.ctrl.queue.clear("test")
    out = rig.tick()
    assert out.command is not None and out.command.hover
    assert rig.tick().command is None


def test_stale_state_hovers_and_resumes() -> None:
    rig = Rig(ControlConfig(coast=CoastConfig(max_s=0.0)))  # coasting off (tests/unit/test_control_coast.py: on)
    rig.hold()
    out = rig.tick(age_s=0.5)
    assert out.command is not None and out.command.hover
    assert "0.50 s old" in out.status.hovering_reason
    out = rig.tick()
    assert out.command is not None and not out.command.hover and out.status.hovering_reason == ""


def test_no_state_hovers() -> None:
    rig = Rig()
    rig.hold()
    rig.now += DT_NS
    out = rig.ctrl.tick(None, nav(rig.now), rig.now)
    assert out.command is not None and out.command.hover and "no fusion state" in out.status.hovering_reason


def test_covariance_above_bound_hovers() -> None:
    rig = Rig()
    rig.hold()
    out = rig.tick(cov=0.2)  # trace 0.6 m² > 0.25
    assert out.command is not None and out.command.hover
    assert "covariance" in out.status.hovering_reason


def test_vision_lost_longer_than_bound_hovers() -> None:
    rig = Rig()
    rig.hold()
    limit = rig.cfg.safety.max_vision_lost_s
    n_ok = int(limit * 30) - 2
    for _ in range(n_ok):
        out = rig.tick(vision=False)
        assert out.command is not None and not out.command.hover  # navdata fallback, briefly
    for _ in range(5):
        out = rig.tick(vision=False)
    assert out.command is not None and out.command.hover and "vision lost" in out.status.hovering_reason
    out = rig.tick(vision=True)
    assert not out.command.hover  # type: ignore[union-attr]


def test_navdata_stale_hovers() -> None:
    rig = Rig()
    rig.hold()
    rig.now += DT_NS
    out = rig.ctrl.tick(fstate(rig.now), nav(rig.now, age_s=1.0), rig.now)
    assert out.command is not None and out.command.hover and "navdata" in out.status.hovering_reason


def test_battery_low_lands_through_the_link() -> None:
    rig = Rig(port=FakePort(answer=None))  # the link's ops/land replies once LANDED
    rig.hold()
    for _ in range(3):
        out = rig.tick(navdata=nav(rig.now + DT_NS, battery=10.0))
        assert out.status.mode == "land" and out.command is not None and out.command.hover
        assert "battery 10 % < 15 %" in out.status.hovering_reason
    assert rig.port.calls == ["land"]  # asked once, not per tick
    out = rig.tick(navdata=nav(rig.now + DT_NS, battery=10.0, flying=False))
    assert out.command is None and not rig.ctrl.queue.active


def test_low_battery_flag_lands_even_when_idle() -> None:
    port = FakePort(answer=None)  # the link takes its time
    rig = Rig(port=port)
    out = rig.tick(navdata=nav(rig.now + DT_NS, battery=19.0, low=True))
    assert port.calls == ["land"]
    assert out.status.mode == "land" and "VBAT_LOW" in out.status.hovering_reason
    assert rig.request(verb="hold").message.startswith("landing")


def test_land_retries_a_failed_request_then_gives_up() -> None:
    cfg = dataclasses.replace(ControlConfig(), land=dataclasses.replace(ControlConfig().land, retry_s=0.1, attempts=2))
    port = FakePort(answer=False, message="link down")
    rig = Rig(cfg, port)
    statuses = [rig.tick(navdata=nav(rig.now + DT_NS, battery=5.0)).status for _ in range(20)]
    assert port.calls.count("land") >= 2
    assert any("last attempt failed: link down" in s.hovering_reason for s in statuses)


def test_geofence_hovers_then_lands() -> None:
    rig = Rig()
    rig.hold()
    far = sv(x=3.5)
    out = rig.tick(fstate(rig.now + DT_NS, far))
    assert out.command is not None and out.command.hover and "geofence" in out.status.hovering_reason
    assert rig.port.calls == []
    for _ in range(int(rig.cfg.safety.geofence_hover_s * 30) + 3):
        out = rig.tick(fstate(rig.now + DT_NS, far))
    assert rig.port.calls == ["land"]


def test_geofence_altitude() -> None:
    rig = Rig()
    rig.hold()
    out = rig.tick(navdata=nav(rig.now + DT_NS, altitude=2.8))
    assert "above the floor" in out.status.hovering_reason


def test_emergency_stops_commanding_and_refuses_requests() -> None:
    rig = Rig()
    rig.hold()
    assert rig.tick().command is not None
    for _ in range(3):
        out = rig.tick(navdata=nav(rig.now + DT_NS, emergency=True))
        assert out.command is None
        assert out.status.mode == "emergency"
    assert not rig.ctrl.queue.active
    ticket = rig.request(verb="hold")
    assert not ticket.accepted and "emergency" in ticket.message


def test_not_flying_stops_and_refuses() -> None:
    rig = Rig()
    out = rig.tick(navdata=nav(rig.now + DT_NS, flying=False))
    assert out.command is None
    ticket = rig.request(verb="hold")
    assert not ticket.accepted and "take off first" in ticket.message


def test_goto_refused_outside_the_geofence_and_before_the_map() -> None:
    rig = Rig()
    rig.tick()
    t = rig.request(verb="goto", x=5.0, y=0.0, z=1.0)
    assert not t.accepted and "geofence radius 3.00 m" in t.message
    t = rig.request(verb="goto", x=0.0, y=0.0, z=3.0)
    assert not t.accepted and "above the geofence altitude" in t.message
    t = rig.request(verb="goto", x=1.0, y=0.0)
    assert not t.accepted and "x, y and z" in t.message
    fresh = Rig()
    fresh.tick(vision=False)
    t = fresh.request(verb="goto", x=1.0, y=0.0, z=1.0)
    assert not t.accepted and "map does not exist" in t.message
    rig.tick(vision=True)
    t = rig.request(verb="goto", x=1.0, y=0.0, z=1.0, yaw=0.5)
    assert t.accepted and t.done is not None and not t.done.done()
    out = rig.tick()
    assert out.status.mode == "goto" and out.status.target is not None and out.status.target.x == 1.0


def test_a_moment_without_vision_is_not_no_map_but_a_long_loss_or_a_refused_map_is() -> None:
    """Right after a new map fusion may drop the visual pose for a few frames: hold is still granted. Vision lost
    longer than the safety bound, or a map fusion refused, is refused with the reason."""
    rig = Rig()
    rig.tick(vision=True)
    for _ in range(5):  # 0.17 s without vision
        rig.tick(vision=False)
    assert rig.request(verb="hold").accepted
    rig2 = Rig()
    rig2.tick(vision=True)
    for _ in range(60):  # 2 s > max_vision_lost_s 1.5 s
        rig2.tick(vision=False)
    t = rig2.request(verb="hold")
    assert not t.accepted and "vision lost for 2.0 s" in t.message, t.message
    refused = msgspec.structs.replace(fstate(rig2.now + DT_NS), vision_used=False, vision_refused=True)
    rig2.tick(refused)
    t = rig2.request(verb="hold")
    assert not t.accepted and "disagrees with navdata" in t.message


def test_hold_before_the_map_allowed_when_configured() -> None:
    cfg = dataclasses.replace(ControlConfig(), safety=SafetyConfig(require_map=False))
    rig = Rig(cfg)
    rig.tick(vision=False)
    assert rig.request(verb="hold").accepted
    for _ in range(100):  # no vision-lost hover either
        out = rig.tick(vision=False)
    assert out.command is not None and not out.command.hover


def test_init_manoeuvre_runs_on_navdata_and_reports_an_unanswered_keyframe() -> None:
    cfg = dataclasses.replace(ControlConfig(), init=InitConfig(settle_min_s=0.1, keyframe_timeout_s=0.5))
    port = FakePort(answer=None)
    rig = Rig(cfg, port)
    rig.tick(vision=False)
    ticket = rig.request(verb="init")
    assert ticket.accepted and ticket.done is not None
    for _ in range(80):  # vision lost all along: the manoeuvre is exempt from that rule
        out = rig.tick(vision=False)
        if ticket.done.done():
            break
    ok, msg = ticket.done.result(0)
    assert not ok and "first keyframe" in msg and "unanswered" in msg
    assert port.calls == ["keyframe (restart)"]  # a first keyframe drops an unfinished initialisation
    out = rig.tick(vision=False)
    assert out.status.mode == "idle" and "keyframe" in out.status.hovering_reason


def test_init_manoeuvre_moves_the_baseline_to_the_right_and_up() -> None:
    cfg = dataclasses.replace(ControlConfig(), init=InitConfig(settle_min_s=0.1))
    rig = Rig(cfg, FakePort(answer=True, message="kf"))
    yaw = math.pi / 2  # facing world +y: right is world +x
    here = sv(yaw=yaw)
    rig.tick(fstate(rig.now + DT_NS, here, vision=False))
    ticket = rig.request(verb="init")
    targets = []
    for _ in range(30):
        out = rig.tick(fstate(rig.now + DT_NS, here, vision=False))
        if out.status.target is not None:
            targets.append(out.status.target)
    assert rig.ctrl.queue.current is not None and rig.ctrl.queue.current.mode == "init"
    goal = targets[-1]
    assert (goal.x, goal.y, goal.z) == pytest.approx((0.10, 0.0, here.z + 0.15), abs=1e-9)
    # Pretend the drone got there: the second keyframe ends the manoeuvre.
    there = sv(x=0.10, z=here.z + 0.15, yaw=yaw)
    for _ in range(200):
        rig.tick(fstate(rig.now + DT_NS, there, vision=False))
        if ticket.done.done():  # type: ignore[union-attr]
            break
    assert ticket.done.result(0) == (True, "second keyframe: kf")  # type: ignore[union-attr]
    assert rig.ctrl.queue.current is not None and rig.ctrl.queue.current.mode == "hold"
    # The hold after the manoeuvre flies on vision: it gets the full vision-lost bound from its start, no more.
    outs = [rig.tick(fstate(rig.now + DT_NS, there, vision=False)) for _ in range(60)]
    assert not outs[30].command.hover  # type: ignore[union-attr]
    assert outs[-1].command.hover and "vision lost" in outs[-1].status.hovering_reason  # type: ignore[union-attr]


def test_reset_counter_carries_the_hold_target() -> None:
    rig = Rig()
    rig.hold(sv(x=1.0, y=1.0))
    rig.tick(fstate(rig.now + DT_NS, sv(x=1.0, y=1.0)))
    out = rig.tick(fstate(rig.now + DT_NS, sv(x=0.0, y=0.0), reset=1))  # the world frame jumped by (−1, −1)
    assert out.status.target is not None and (out.status.target.x, out.status.target.y) == pytest.approx((0.0, 0.0))
    assert out.status.error_xy == pytest.approx(0.0)


def test_unpredicted_state_switches_to_the_slower_gains() -> None:
    rig = Rig()
    rig.hold()
    rig.tick(s=sv(x=-0.1), lead_s=0.2)
    assert rig.ctrl.law.pid_x.gains == rig.cfg.xy
    out = rig.tick(s=sv(x=-0.1), lead_s=-0.1)
    assert rig.ctrl.law.pid_x.gains == rig.cfg.xy_unpredicted
    assert out.command is not None and out.command.pitch == pytest.approx(rig.cfg.xy_unpredicted.kp * 0.1)


def test_unknown_verb_refused() -> None:
    assert not Rig().request(verb="takeoff").accepted


# --- the property: nothing outside [-1, 1], ever ---------------------------------------------------------------------

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
angles = st.floats(min_value=-100.0, max_value=100.0, allow_nan=False, allow_infinity=False)


@st.composite
def states(draw: st.DrawFn) -> StateVector:
    return StateVector(x=draw(finite), y=draw(finite), z=draw(finite), vx=draw(finite), vy=draw(finite),
                       vz=draw(finite), roll=draw(angles), pitch=draw(angles), yaw=draw(angles),
                       yaw_rate=draw(finite))  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(s=states(), t=states(), dt=st.floats(min_value=0.0, max_value=5.0))
def test_hold_law_outputs_stay_in_range(s: StateVector, t: StateVector, dt: float) -> None:
    law = HoldLaw(ControlConfig())
    for _ in range(3):
        target = Target(x=t.x, y=t.y, z=t.z, yaw=t.yaw, vx=t.vx, vy=t.vy, vz=t.vz, ax=t.roll, ay=t.pitch,
                        yaw_rate=t.yaw_rate)  # fmt: skip
        out = law.compute(s, target, dt)
        for v in (out.roll, out.pitch, out.yaw_rate, out.vz):
            assert -1.0 <= v <= 1.0 and math.isfinite(v)
        ControlCommand(hover=False, roll=out.roll, pitch=out.pitch, yaw_rate=out.yaw_rate, vz=out.vz)


@settings(max_examples=150, deadline=None)
@given(
    seq=st.lists(st.tuples(states(), st.booleans(), st.floats(min_value=0.0, max_value=1.0),
                           st.floats(min_value=0.0, max_value=100.0)), min_size=1, max_size=12),
    goto=st.tuples(finite, finite, finite, angles),
)  # fmt: skip
def test_controller_commands_stay_in_range(seq, goto) -> None:
    cfg = dataclasses.replace(ControlConfig(), safety=SafetyConfig(geofence_radius_m=1000.0,
                                                                   geofence_altitude_m=100.0))  # fmt: skip
    rig = Rig(cfg)
    rig.tick()
    rig.request(verb="goto", x=goto[0], y=goto[1], z=goto[2], yaw=goto[3])
    for s, vision, age, battery in seq:
        out = rig.tick(fstate(rig.now + DT_NS, s, vision=vision, age_s=age), nav(rig.now + DT_NS, battery=battery))
        if out.command is not None:
            c = out.command
            for v in (c.roll, c.pitch, c.yaw_rate, c.vz):
                assert -1.0 <= v <= 1.0 and math.isfinite(v)


def _init_rig() -> tuple[Rig, StateVector]:
    """A rig whose init keyframes are answered at once, facing world +y (right is world +x), and its state."""
    cfg = dataclasses.replace(ControlConfig(), init=InitConfig(settle_min_s=0.1))
    rig = Rig(cfg, FakePort(answer=True, message="kf"))
    here = sv(yaw=math.pi / 2)
    rig.tick(fstate(rig.now + DT_NS, here, vision=False))
    return rig, here


def _init_goal(rig: Rig, here: StateVector) -> Vec3:
    """The last target of the init manoeuvre over 30 ticks at `here`."""
    targets = []
    for _ in range(30):
        out = rig.tick(fstate(rig.now + DT_NS, here, vision=False))
        if out.status.target is not None:
            targets.append(out.status.target)
    return targets[-1]


def test_init_takes_a_requested_baseline_within_its_range() -> None:
    """ops/init with `baseline_m` (the mission's retry after a failed manoeuvre in a far scene) flies that
    sideways baseline; one outside ±[0.02, 1] m is refused with the range."""
    rig, here = _init_rig()
    t = rig.request(verb="init", baseline_m=1.5)
    assert not t.accepted and "outside ±[0.02, 1.00] m" in t.message
    assert rig.request(verb="init", baseline_m=0.3).accepted
    goal = _init_goal(rig, here)
    assert (goal.x, goal.y) == pytest.approx((0.30, 0.0), abs=1e-9)


@pytest.mark.parametrize(("baseline_m", "climb_m"), [(0.3, 0.15), (0.5, 0.20), (0.8, 0.32), (-1.0, 0.40)])
def test_a_long_requested_baseline_climbs_in_proportion(baseline_m: float, climb_m: float) -> None:
    """A baseline longer than the configured one climbs at least INIT_MIN_CLIMB_RATIO (0.4) x its length, either
    side, so that the vision service can take the map's scale from the altimeter: 30 cm keeps the configured 15."""
    rig, here = _init_rig()
    assert rig.request(verb="init", baseline_m=baseline_m).accepted
    goal = _init_goal(rig, here)
    assert (goal.x, goal.y, goal.z) == pytest.approx((baseline_m, 0.0, here.z + climb_m), abs=1e-9)
