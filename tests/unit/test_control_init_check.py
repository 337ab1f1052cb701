"""The init manoeuvre's baseline check (services/control/behaviours.py `baseline_disagreement`, `CheckBaseline`;
issue 6, house-frontage seed 0): before the second keyframe the filter's displacement since keyframe 1 must go the
commanded way — a climb measured downwards or too small, a move too short, too long or too far off the commanded
direction is flown again towards the commanded goal, and the initialisation fails with the reason when that does
not fix it; the mission retries such a failure with the same baseline."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import pytest

from schemas.geometry import StateVector
from schemas.ops import OpsReply
from services.control.behaviours import (
    BASELINE_CHECK_REASON,
    BaselineMove,
    CheckBaseline,
    RequestKeyframe,
    baseline_disagreement,
    init_program_steps,
)
from services.control.config import ControlConfig, GotoConfig, InitConfig
from services.ops import mission
from tests.unit.test_control_controller import DT_NS, FakePort, Rig, fstate, sv
from tests.unit.test_mission import FakeBus

INIT = InitConfig()
UP = (0.0, -0.10, 0.15)  # [m] the default move facing world +x: 10 cm right (world −y), 15 cm up


def test_a_move_that_went_the_commanded_way_agrees() -> None:
    assert baseline_disagreement((0.0, -0.10, 0.15), UP, INIT) == ""
    # the gusty moves the in-process house-frontage accepted: a climb overshooting, the sideways part short
    assert baseline_disagreement((-0.034, -0.057, 0.33), UP, INIT) == ""
    assert baseline_disagreement((-0.069, -0.043, 0.118), UP, INIT) == ""


def test_a_descent_where_a_climb_was_commanded_is_refused_with_the_numbers() -> None:
    why = baseline_disagreement((0.007, -0.066, -0.117), UP, INIT)  # house-frontage seed 0 (in-process)
    assert why.startswith(BASELINE_CHECK_REASON)
    assert "went 11.7 cm down where 15.0 cm up was commanded" in why
    assert "measured (+0.7, -6.6, -11.7) cm, commanded (+0.0, -10.0, +15.0) cm" in why


def test_a_climb_too_small_for_the_altimeter_scale_is_refused() -> None:
    why = baseline_disagreement((-0.021, -0.066, 0.007), UP, INIT)  # 0.7 cm of 15: no altimeter scale
    assert "went 0.7 cm up where 15.0 cm up was commanded (at least 6.0 cm" in why
    assert "went 5.3 cm up" in baseline_disagreement((0.02, -0.128, 0.053), UP, INIT)  # mapper_core needs >= 5 cm
    assert baseline_disagreement((0.0, -0.10, 0.061), UP, INIT) == ""  # just above 0.4 x the climb
    # a descent commanded (negative baseline_up_m) is checked the other way round
    assert "went 15.0 cm up where 15.0 cm down" in baseline_disagreement((0, -0.1, 0.15), (0, -0.1, -0.15), INIT)
    assert baseline_disagreement((0.0, -0.1, -0.15), (0.0, -0.1, -0.15), INIT) == ""


def test_length_and_direction_limits() -> None:
    flat = (0.0, -0.10, 0.0)  # no climb commanded: only the length and the direction count
    assert "measured 3.0 cm where 10.0 cm was commanded" in baseline_disagreement((0.0, -0.03, 0.0), flat, INIT)
    assert "allowed 0.50-2.50 x" in baseline_disagreement((0.0, -0.30, 0.0), flat, INIT)
    assert baseline_disagreement((0.0, -0.24, 0.0), flat, INIT) == ""
    why = baseline_disagreement((0.10, 0.0, 0.0), flat, INIT)  # forward instead of right: 90 deg off
    assert "direction is 90 deg off the commanded one (> 45 deg)" in why
    # climbing as told but sideways the wrong way: 67 deg off
    assert "67 deg off" in baseline_disagreement((0.0, 0.10, 0.15), UP, INIT)
    wide = dataclasses.replace(INIT, baseline_check_max_angle_rad=math.radians(80.0))
    assert baseline_disagreement((0.0, 0.10, 0.15), UP, wide) == ""


def _check_rig(reflights: int) -> tuple[Rig, FakePort]:
    init = InitConfig(settle_min_s=0.1, settle_max_s=0.5, baseline_max_extra_s=0.2, baseline_check_reflights=reflights)
    port = FakePort(answer=True, message="kf")
    return Rig(dataclasses.replace(ControlConfig(), init=init), port), port


def _fly_init(rig: Rig, where: Callable[[int], StateVector], ticks: int) -> list[StateVector]:
    """Tick the init with the state `where(tick)`; the status targets seen."""
    targets = []
    for i in range(ticks):
        out = rig.tick(fstate(rig.now + DT_NS, where(i), vision=False))
        if out.status.target is not None:
            targets.append(out.status.target)
    return targets


def test_a_wrong_move_is_flown_again_towards_the_commanded_goal_then_keyframe_2() -> None:
    rig, port = _check_rig(reflights=2)
    here = sv(z=1.0)  # facing world +x: right is world −y
    rig.tick(fstate(rig.now + DT_NS, here, vision=False))
    ticket = rig.request(verb="init")
    assert ticket.accepted and ticket.done is not None
    down = sv(y=-0.07, z=0.88)  # the gust: 12 cm down instead of 15 cm up
    targets = _fly_init(rig, lambda i: here if not port.calls else down, 150)
    assert port.calls == ["keyframe (restart)"]  # the second keyframe is not asked for from the wrong place
    current = rig.ctrl.queue.current
    assert isinstance(current, CheckBaseline) and current.reflights >= 1
    assert "went 12.0 cm down" in current.reasons[0]
    # the re-flight heads for keyframe 1's position + the commanded move, not for "15 cm above where it is"
    goal = targets[-1]
    assert (goal.x, goal.y, goal.z) == pytest.approx((0.0, -0.10, 1.15), abs=1e-9)
    there = sv(y=-0.10, z=1.15)
    _fly_init(rig, lambda i: there, 150)
    assert ticket.done.done()
    assert ticket.done.result(0) == (True, "second keyframe: kf")
    assert port.calls == ["keyframe (restart)", "keyframe"]


def test_a_move_still_wrong_after_the_reflights_fails_the_init_with_the_reason() -> None:
    rig, port = _check_rig(reflights=1)
    here = sv(z=1.0)
    rig.tick(fstate(rig.now + DT_NS, here, vision=False))
    ticket = rig.request(verb="init")
    down = sv(y=-0.07, z=0.88)
    _fly_init(rig, lambda i: here if not port.calls else down, 400)
    assert ticket.done is not None and ticket.done.done()
    ok, msg = ticket.done.result(0)
    assert not ok
    assert msg.startswith("map initialisation failed before the second keyframe: " + BASELINE_CHECK_REASON)
    assert "went 12.0 cm down" in msg and "1 re-flight(s) did not fix it" in msg
    assert port.calls == ["keyframe (restart)"]  # never the second keyframe: no map from that move
    assert rig.tick(fstate(rig.now + DT_NS, down, vision=False)).status.mode == "idle"


def test_the_check_follows_a_fusion_reset() -> None:
    """A world-frame jump (fusion's reset_counter) during the manoeuvre moves keyframe 1's position with it: the
    same physical move still agrees."""
    rig, port = _check_rig(reflights=0)
    here = sv(z=1.0)
    rig.tick(fstate(rig.now + DT_NS, here, vision=False))
    ticket = rig.request(verb="init")
    _fly_init(rig, lambda i: here, 5)
    assert port.calls == ["keyframe (restart)"]
    for _ in range(5):  # half way, in the old frame
        rig.tick(fstate(rig.now + DT_NS, sv(y=-0.05, z=1.07), vision=False))
    # the same place, then the goal, in a frame moved by (+1, +1, 0)
    rig.tick(fstate(rig.now + DT_NS, sv(x=1.0, y=1.0 - 0.05, z=1.07), vision=False, reset=1))
    for _ in range(150):
        rig.tick(fstate(rig.now + DT_NS, sv(x=1.0, y=1.0 - 0.10, z=1.15), vision=False, reset=1))
    assert ticket.done is not None and ticket.done.result(0) == (True, "second keyframe: kf")


def test_the_program_places_the_check_before_the_second_keyframe_unless_off() -> None:
    goto = GotoConfig()
    steps = init_program_steps(FakePort(), InitConfig(), goto)
    kinds = [type(s).__name__ for s in steps]
    assert kinds == ["Settle", "RequestKeyframe", "BaselineMove", "Settle", "CheckBaseline", "RequestKeyframe"]
    check = steps[4]
    assert isinstance(check, CheckBaseline) and check.move is steps[2]
    off = init_program_steps(FakePort(), InitConfig(baseline_check=False), goto)
    assert not any(isinstance(s, CheckBaseline) for s in off)
    assert isinstance(off[-1], RequestKeyframe) and isinstance(off[2], BaselineMove)


def test_the_mission_retries_a_disagreeing_move_with_the_same_baseline(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mission, "INIT_RETRY_PAUSE_S", 0.0)
    wrong = (f"map initialisation failed before the second keyframe: {BASELINE_CHECK_REASON}: it went 11.7 cm down "
             "where 15.0 cm up was commanded; 2 re-flight(s) did not fix it")  # fmt: skip
    bus = FakeBus([
        OpsReply(verb="init", ok=False, message=wrong),
        OpsReply(verb="init", ok=False, message="map initialisation failed: too few correspondences tracked"),
        OpsReply(verb="init", ok=False, message=wrong),
    ])  # fmt: skip
    last = mission.init_map(bus, lambda r: None, attempts=3)
    # the wrong move does not count as a failed manoeuvre (the baseline grows only after the other failure)
    assert [r.baseline_m for r in bus.requests] == [None, None, pytest.approx(0.3)]
    assert all(r.timeout_s == mission.INIT_TIMEOUT_S for r in bus.requests)
    assert last.message == wrong
