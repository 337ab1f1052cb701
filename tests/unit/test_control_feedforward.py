"""The hold law's disturbance feed-forward: fusion's estimated disturbance acceleration (FusionState.disturbance_x/y,
world frame) is cancelled by a tilt, rotated into the body by yaw, clamped, and dropped when the estimate is too
uncertain or absent (services/control/controller.py, ControlConfig.disturbance_*)."""

from __future__ import annotations

import dataclasses
import math

import msgspec
import pytest

from schemas import codec
from schemas.fusion_state import FusionState
from schemas.geometry import StateVector
from schemas.navdata import Navdata
from schemas.ops import OpsRequest
from services.control.config import ControlConfig
from services.control.controller import Controller
from tests.unit.test_control_controller import HOVERING, NS, T0, FakePort

G = 9.80665
TILT_MAX = math.radians(12.0)
DT_NS = NS // 50


def _state(now: int, yaw: float, d: tuple[float, float], var: tuple[float, float]) -> FusionState:
    s = StateVector(z=1.0, yaw=yaw)
    c = [0.0] * 100
    for i in range(3):
        c[i * 11] = 1e-4
    return FusionState(
        t_sample_ns=now - NS // 20,
        t_pub_ns=now,
        state=s,
        predicted=s,
        t_predicted_ns=now + int(0.08 * NS),
        covariance=c,
        vision_used=True,
        vision_lost=False,
        disturbance_x=d[0],
        disturbance_y=d[1],
        disturbance_var_x=var[0],
        disturbance_var_y=var[1],
    )


def _nav(now: int) -> Navdata:
    return Navdata(t_sample_ns=now - NS // 50, flying=True, ctrl_state=HOVERING, ctrl_state_name="HOVERING",
                   battery_pct=80.0, altitude=1.0)  # fmt: skip


def fly(d: tuple[float, float], *, yaw: float = 0.0, var: tuple[float, float] = (1e-4**2, 1e-4**2),
        cfg: ControlConfig | None = None) -> tuple[float, float]:  # fmt: skip
    """(roll, pitch) a controller holding exactly where the drone is commands under disturbance d [m/s²] (by default
    known to 0.1 mm/s², so the shrink of ControlConfig.disturbance_ff_shrink_sigmas leaves it whole)."""
    ctrl = Controller(cfg or ControlConfig(), FakePort())
    now = T0
    st = _state(now, yaw, d, var)
    ctrl.tick(st, _nav(now), now)
    assert ctrl.request(OpsRequest(verb="hold"), now).accepted
    now += DT_NS
    out = ctrl.tick(_state(now, yaw, d, var), _nav(now), now)
    assert out.command is not None and not out.command.hover
    return out.command.roll, out.command.pitch


def cancel_u(a: float) -> float:
    return math.atan(a / G) / TILT_MAX


def test_a_push_towards_world_x_facing_x_is_cancelled_by_pitching_up() -> None:
    roll, pitch = fly((0.2, 0.0))
    assert pitch == pytest.approx(-cancel_u(0.2), rel=1e-6)  # nose up: accelerates −x against the +x push
    assert roll == pytest.approx(0.0, abs=1e-12)


def test_a_push_towards_world_y_facing_x_is_cancelled_by_rolling_right() -> None:
    roll, pitch = fly((0.0, 0.2))
    assert roll == pytest.approx(cancel_u(0.2), rel=1e-6)  # right side down: accelerates −y (right)
    assert pitch == pytest.approx(0.0, abs=1e-12)


def test_facing_world_y_the_same_push_becomes_a_roll() -> None:
    """Facing +y (yaw 90°) world +x is the drone's right: cancelling a +x push means accelerating left → roll < 0."""
    roll, pitch = fly((0.2, 0.0), yaw=math.pi / 2)
    assert roll == pytest.approx(-cancel_u(0.2), rel=1e-6)
    assert pitch == pytest.approx(0.0, abs=1e-9)
    # and a +y push (straight ahead) → nose up
    roll, pitch = fly((0.0, 0.2), yaw=math.pi / 2)
    assert pitch == pytest.approx(-cancel_u(0.2), rel=1e-6)
    assert roll == pytest.approx(0.0, abs=1e-9)


def test_facing_backwards_the_signs_flip() -> None:
    roll, pitch = fly((0.2, -0.1), yaw=math.pi)
    assert pitch == pytest.approx(cancel_u(0.2), rel=1e-6)  # world −x is forward: nose down
    assert roll == pytest.approx(cancel_u(0.1), rel=1e-6)  # world +y is the drone's right: roll right


def test_the_feed_forward_is_clamped_as_a_vector() -> None:
    cfg = ControlConfig()
    roll, pitch = fly((3.0, -4.0), yaw=0.7)
    assert math.hypot(roll, pitch) == pytest.approx(cfg.disturbance_ff_max_u, rel=1e-9)
    small = dataclasses.replace(cfg, disturbance_ff_max_u=0.05)
    roll, pitch = fly((0.0, 0.5), cfg=small)
    assert roll == pytest.approx(0.05, rel=1e-9) and pitch == pytest.approx(0.0, abs=1e-12)


def test_off_when_the_disturbance_is_uncertain_or_absent_or_disabled() -> None:
    cfg = ControlConfig()
    sigma = cfg.disturbance_ff_max_sigma_m_s2
    assert fly((0.2, 0.2), var=((1.5 * sigma) ** 2, 0.01**2)) == (0.0, 0.0)  # one axis too uncertain: both off
    assert fly((0.2, 0.2), var=(0.0, 0.0)) == (0.0, 0.0)  # no estimate (an older fusion)
    assert fly((0.2, 0.2), cfg=dataclasses.replace(cfg, disturbance_feedforward=False)) == (0.0, 0.0)
    roll, pitch = fly((0.2, 0.2), var=((0.9 * sigma) ** 2, (0.9 * sigma) ** 2))
    assert pitch < 0.0 and roll > 0.0


def test_gain_scales_the_cancelled_fraction() -> None:
    half = dataclasses.replace(ControlConfig(), disturbance_ff_gain=0.5)
    _, pitch = fly((0.2, 0.0), cfg=half)
    assert pitch == pytest.approx(-cancel_u(0.1), rel=1e-6)


def test_feed_forward_adds_to_the_position_feedback() -> None:
    """Off the target the PD's tilt and the feed-forward add up (world frame, before the rotation)."""
    cfg = ControlConfig()
    ctrl = Controller(cfg, FakePort())
    now = T0
    ctrl.tick(_state(now, 0.0, (0.0, 0.0), (0.0, 0.0)), _nav(now), now)
    assert ctrl.request(OpsRequest(verb="hold"), now).accepted
    now += DT_NS
    st = _state(now, 0.0, (0.1, 0.0), (1e-4**2, 1e-4**2))
    st = msgspec.structs.replace(st, predicted=StateVector(x=-0.02, z=1.0))  # 2 cm behind the target
    out = ctrl.tick(st, _nav(now), now)
    assert out.command is not None
    assert out.command.pitch == pytest.approx(cfg.xy.kp * 0.02 - cancel_u(0.1), abs=1e-6)


def test_fusion_state_without_the_disturbance_fields_still_decodes() -> None:
    new = FusionState(disturbance_x=0.1, disturbance_y=-0.2, disturbance_var_x=1e-3, disturbance_var_y=2e-3)
    back = codec.decode(codec.encode(new), FusionState)
    assert (back.disturbance_x, back.disturbance_y, back.disturbance_var_y) == (0.1, -0.2, 2e-3)
    raw = msgspec.msgpack.decode(codec.encode(FusionState()))
    for key in ("disturbance_x", "disturbance_y", "disturbance_var_x", "disturbance_var_y"):
        raw.pop(key)
    old = codec.decode(msgspec.msgpack.encode(raw), FusionState)
    assert (old.disturbance_x, old.disturbance_var_x) == (0.0, 0.0)
    with pytest.raises(codec.SchemaError):  # a variance is never negative
        codec.decode(msgspec.msgpack.encode({**raw, "disturbance_var_x": -1.0}), FusionState)
    with pytest.raises(ValueError):
        FusionState(disturbance_x=math.nan)
