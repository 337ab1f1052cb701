"""Operator requests to control are range-checked: a goto or hold target outside the geofence, or not a finite
number (NaN passes every comparison, so it would slip through a bounds check), is refused with the reason."""

from __future__ import annotations

import math

import pytest

from tests.unit.test_control_controller import Rig


@pytest.mark.parametrize(
    ("request_kw", "reason"),
    [
        ({"x": 3.5, "y": 0.0, "z": 1.0}, "outside the geofence radius 3.00 m"),
        ({"x": 0.0, "y": -2.9, "z": 1.0, "yaw": 0.0}, ""),  # inside: accepted
        ({"x": 0.0, "y": 0.0, "z": 3.0}, "above the geofence altitude"),
        ({"x": 0.0, "y": 0.0, "z": 0.1}, "below the minimum"),
        ({"x": math.nan, "y": 0.0, "z": 1.0}, "x = nan is not a finite number"),
        ({"x": 0.0, "y": 0.0, "z": math.nan}, "z = nan is not a finite number"),
        ({"x": 0.0, "y": math.inf, "z": 1.0}, "y = inf is not a finite number"),
        ({"x": 0.0, "y": 0.0, "z": 1.0, "yaw": math.nan}, "yaw = nan is not a finite number"),
    ],
)
def test_goto_target_range_checked(request_kw: dict[str, float], reason: str) -> None:
    rig = Rig()
    rig.tick()
    t = rig.request(verb="goto", **request_kw)
    if reason:
        assert not t.accepted, t.message
        assert reason in t.message
    else:
        assert t.accepted, t.message
        out = rig.tick()
        assert out.status.mode == "goto"


def test_hold_with_a_non_finite_target_refused_and_the_running_hold_kept() -> None:
    rig = Rig()
    rig.tick()
    assert rig.request(verb="hold").accepted
    before = rig.tick().status.target
    t = rig.request(verb="hold", x=math.nan)
    assert not t.accepted and "hold: x = nan is not a finite number" in t.message
    after = rig.tick().status
    assert after.mode == "hold" and after.target == before
