"""Coasting (services/control/coast.py and the controller's use of it) with scripted inputs: a stale fusion state
with fresh navdata keeps the hold flying on the navdata dead reckoning (heading frame, yaw offset, velocity bias,
altimeter floor), and the ends: navdata stale, `coast.max_s`, the covariance bound, the geofence, a behaviour that
may not coast, the state back (same frame or a reset)."""

from __future__ import annotations

import math

import msgspec
import pytest

from schemas.fusion_state import FusionState
from schemas.geometry import StateVector, Vec3
from schemas.navdata import Navdata
from services.control.coast import Coaster
from services.control.config import CoastConfig, ControlConfig, SafetyConfig
from services.control.controller import TickOutput
from tests.unit.test_control_controller import DT_NS, NS, FakePort, Rig, fstate, nav, sv

STALE_S = 0.5  # [s] older than SafetyConfig.max_state_age_s (0.3 s)


def moving_nav(now: int, vx: float = 0.0, vy: float = 0.0, *, yaw: float = 0.0, altitude: float = 1.0,
               age_s: float = 0.02) -> Navdata:  # fmt: skip
    """Fresh navdata, hovering, with a heading-frame velocity and a navdata yaw."""
    return msgspec.structs.replace(nav(now, altitude=altitude, age_s=age_s), v_body=Vec3(x=vx, y=vy), yaw=yaw)


class Outage:
    """A Rig whose fusion state froze at `frozen` (the service's latest-value slot) while navdata goes on."""

    def __init__(self, rig: Rig, frozen: FusionState) -> None:
        self.rig = rig
        self.frozen = frozen

    def tick(self, vx: float = 0.0, vy: float = 0.0, **kw: float) -> TickOutput:
        r = self.rig
        r.now += DT_NS
        return r.ctrl.tick(self.frozen, moving_nav(r.now, vx, vy, **kw), r.now)

    def run(self, seconds: float, vx: float = 0.0, vy: float = 0.0, **kw: float) -> TickOutput:
        out = None
        for _ in range(round(seconds * NS / DT_NS)):
            out = self.tick(vx, vy, **kw)
        assert out is not None
        return out


def holding_rig(cfg: ControlConfig | None = None, port: FakePort | None = None) -> tuple[Rig, FusionState]:
    """A rig holding at the origin (z 1 m) on fresh states; the last of them, which then goes stale."""
    rig = Rig(cfg, port)
    rig.hold()
    last = None
    for _ in range(10):
        rig.now += DT_NS
        last = fstate(rig.now)
        rig.ctrl.tick(last, moving_nav(rig.now), rig.now)
    assert last is not None
    return rig, last


def test_stale_state_with_fresh_navdata_keeps_flying_toward_the_target_on_the_dead_reckoning() -> None:
    rig, last = holding_rig()
    o = Outage(rig, last)
    out = o.run(1.0, vx=0.2)  # navdata: drifting forward (yaw 0: world +x) at 0.2 m/s
    assert out.command is not None and not out.command.hover  # our own loop, not the firmware hover
    assert out.status.mode == "hold" and out.status.hovering_reason.startswith("coasting on navdata")
    assert "fusion state" in out.status.hovering_reason
    # ~1 s at 0.2 m/s since the last state (the velocity filter's lag, and the drag the level attitude implies, take
    # some off): the estimate is well ahead of the target ...
    assert 0.10 <= out.status.error_xy <= 0.30, out.status.error_xy
    assert out.command.pitch < -0.1 and abs(out.command.roll) < 0.02  # ... so it pitches back, nose up
    # The same without coasting: the firmware hover.
    rig0, last0 = holding_rig(ControlConfig(coast=CoastConfig(max_s=0.0)))
    out0 = Outage(rig0, last0).run(1.0, vx=0.2)
    assert out0.command is not None and out0.command.hover and "fusion state" in out0.status.hovering_reason


def test_the_heading_frame_is_rotated_into_the_world_by_the_navdata_yaw_minus_the_offset() -> None:
    # World yaw 90°, navdata yaw = world + 0.5 rad: the navdata's forward velocity is world +y.
    world_yaw, offset = math.pi / 2, 0.5
    c = Coaster(CoastConfig(velocity_filter_s=0.01), ControlConfig().model, 0.0)  # ~navdata's velocity as it is
    now = 10 * NS
    anchor = msgspec.structs.replace(fstate(now, sv(yaw=world_yaw), age_s=0.0, vision=False), yaw_offset=offset)
    c.anchor_on(anchor, None)
    for k in range(1, 31):  # 1 s of navdata at 30 Hz
        c.advance(moving_nav(now + k * DT_NS, vx=0.3, yaw=world_yaw + offset, age_s=0.0))
    est = c.estimate(moving_nav(now + 30 * DT_NS, vx=0.3, yaw=world_yaw + offset, age_s=0.0), now + 30 * DT_NS)
    assert est is not None
    s = est.state
    assert (s.x, s.y) == pytest.approx((0.0, 0.3), abs=0.01)
    assert (s.vx, s.vy) == pytest.approx((0.0, 0.3), abs=0.01) and s.yaw == pytest.approx(world_yaw)
    assert est.t_sample_ns == now + 30 * DT_NS and est.reset_counter == anchor.reset_counter


def test_the_velocity_bias_and_the_floor_are_learnt_while_fusion_runs_and_removed_while_coasting() -> None:
    rig = Rig(ControlConfig(coast=CoastConfig(velocity_bias=True, fusion_velocity_bias=False)))
    rig.hold()
    last = None
    for _ in range(150):  # 5 s: fusion says still at z 1 m, navdata reads 0.05 m/s forward and 0.8 m altitude
        rig.now += DT_NS
        last = fstate(rig.now, age_s=0.02)
        rig.ctrl.tick(last, moving_nav(rig.now, vx=0.05, altitude=0.8), rig.now)
    assert last is not None
    coaster = rig.ctrl.coaster
    assert coaster.bias_x == pytest.approx(0.05, abs=0.003) and coaster.bias_y == pytest.approx(0.0, abs=1e-9)
    assert coaster.floor_z == pytest.approx(0.2, abs=0.01)
    out = Outage(rig, last).run(1.5, vx=0.05, altitude=0.8)
    assert out.status.hovering_reason.startswith("coasting")
    assert out.status.error_xy < 0.01 and out.status.error_z == pytest.approx(0.0, abs=0.01)  # bias removed


def test_the_anchors_fusion_velocity_bias_is_removed_while_coasting() -> None:
    # Fusion's bias states say navdata reads 0.05 m/s forward and -0.02 m/s left above the truth; the drone is still.
    rig = Rig()
    rig.hold()
    last = None
    for _ in range(10):
        rig.now += DT_NS
        last = msgspec.structs.replace(fstate(rig.now), nav_velocity_bias_x=0.05, nav_velocity_bias_y=-0.02)
        rig.ctrl.tick(last, moving_nav(rig.now, vx=0.05, vy=-0.02), rig.now)
    assert last is not None
    assert (rig.ctrl.coaster.bias_x, rig.ctrl.coaster.bias_y) == (0.05, -0.02)
    out = Outage(rig, last).run(1.5, vx=0.05, vy=-0.02)
    assert out.status.hovering_reason.startswith("coasting")
    assert out.status.error_xy < 0.01, out.status.error_xy  # the bias removed: still at the target
    # Without it the same navdata is a 0.054 m/s drift: ~8 cm in 1.5 s (less the velocity filter's lag).
    rig0 = Rig(ControlConfig(coast=CoastConfig(fusion_velocity_bias=False)))
    rig0.hold()
    for _ in range(10):
        rig0.now += DT_NS
        last = msgspec.structs.replace(fstate(rig0.now), nav_velocity_bias_x=0.05, nav_velocity_bias_y=-0.02)
        rig0.ctrl.tick(last, moving_nav(rig0.now, vx=0.05, vy=-0.02), rig0.now)
    out0 = Outage(rig0, last).run(1.5, vx=0.05, vy=-0.02)
    assert out0.status.error_xy > 0.04, out0.status.error_xy


def test_stale_navdata_too_hovers_as_before() -> None:
    rig, last = holding_rig()
    o = Outage(rig, last)
    o.run(0.5)
    out = o.tick(age_s=0.8)  # navdata older than max_navdata_age_s (0.5 s)
    assert out.command is not None and out.command.hover and "navdata" in out.status.hovering_reason
    out = o.tick()  # navdata back, state still stale: the coast that ended does not start again
    assert out.command is not None and out.command.hover and "fusion state" in out.status.hovering_reason


def test_after_coast_max_s_the_firmware_hover_then_the_state_back_flies_normally() -> None:
    rig, last = holding_rig(ControlConfig(coast=CoastConfig(max_s=1.0)))
    o = Outage(rig, last)
    out = o.run(1.0 + SafetyConfig().max_state_age_s - 0.1)
    assert out.command is not None and not out.command.hover and out.status.hovering_reason.startswith("coasting")
    out = o.run(0.3)
    assert out.command is not None and out.command.hover
    assert out.status.hovering_reason.startswith("fusion state") and "after coasting" in out.status.hovering_reason
    assert "limit" in out.status.hovering_reason
    assert not rig.ctrl.coasting
    out = rig.tick(navdata=moving_nav(rig.now + DT_NS))  # a fresh state
    assert out.command is not None and not out.command.hover and out.status.hovering_reason == ""


def test_a_fresh_state_ends_the_coast_at_once() -> None:
    rig, last = holding_rig()
    o = Outage(rig, last)
    assert o.run(0.8).status.hovering_reason.startswith("coasting")
    out = rig.tick(navdata=moving_nav(rig.now + DT_NS))
    assert out.command is not None and not out.command.hover and out.status.hovering_reason == ""
    assert not rig.ctrl.coasting


def test_a_resumed_fusions_uncertain_state_is_bridged_until_it_is_certain_again() -> None:
    rig, last = holding_rig()
    o = Outage(rig, last)
    o.run(1.0)
    out = rig.tick(cov=0.2, navdata=moving_nav(rig.now + DT_NS))  # fresh, same reset_counter, trace 0.6 m² > 0.25
    assert out.command is not None and not out.command.hover
    assert out.status.hovering_reason.startswith("coasting") and "covariance" in out.status.hovering_reason
    out = rig.tick(navdata=moving_nav(rig.now + DT_NS))  # vision re-took it
    assert out.command is not None and not out.command.hover and out.status.hovering_reason == ""
    # Not coasting: an uncertain state hovers as before.
    out = rig.tick(cov=0.2, navdata=moving_nav(rig.now + DT_NS))
    assert out.command is not None and out.command.hover and "covariance" in out.status.hovering_reason


def test_a_new_reset_counter_is_a_frame_jump_measured_from_the_coasted_estimate() -> None:
    rig, last = holding_rig()
    o = Outage(rig, last)
    assert o.run(1.0, vx=0.2).status.error_xy >= 0.10  # well ahead of the target on the dead reckoning
    # The new frame is the old one shifted by 1 m in x; the drone stands where the coasting put it (~x 0.2).
    x_coasted = rig.ctrl.coaster.estimate(moving_nav(rig.now), rig.now).state.x  # type: ignore[union-attr]
    out = rig.tick(fstate(rig.now + DT_NS, sv(x=1.0 + x_coasted), reset=1), moving_nav(rig.now + DT_NS))
    assert out.command is not None and not out.command.hover and out.status.hovering_reason == ""
    assert out.status.target is not None and out.status.target.x == pytest.approx(1.0, abs=0.03)
    assert out.status.error_xy == pytest.approx(x_coasted, abs=0.03)  # the target did not move with the coasted drift


def test_the_grown_uncertainty_ends_the_coast_at_the_covariance_bound() -> None:
    rig, last = holding_rig(ControlConfig(coast=CoastConfig(drift_sigma_m_s=0.5)))
    o = Outage(rig, last)
    assert o.run(0.4).status.hovering_reason.startswith("coasting")  # 2·(0.5·0.4)² = 0.08 m² < 0.25
    out = o.run(0.4)  # 2·(0.5·0.8)² = 0.32 m²
    assert out.command is not None and out.command.hover and "covariance" in out.status.hovering_reason


def test_the_geofence_applies_to_the_coasted_estimate() -> None:
    rig, last = holding_rig(ControlConfig(safety=SafetyConfig(geofence_radius_m=0.5)))
    o = Outage(rig, last)
    out = o.run(0.5, vx=0.5)
    assert out.status.hovering_reason.startswith("coasting")
    out = o.run(1.0, vx=0.5)  # the dead reckoning crosses 0.5 m
    assert out.status.mode == "geofence" and out.command is not None and out.command.hover


def test_the_init_manoeuvre_never_coasts() -> None:
    rig = Rig()
    rig.tick(vision=False)
    assert rig.request(verb="init").accepted
    last = None
    for _ in range(5):
        rig.now += DT_NS
        last = fstate(rig.now, vision=False)
        rig.ctrl.tick(last, moving_nav(rig.now), rig.now)
    assert last is not None
    out = Outage(rig, last).run(STALE_S)
    assert out.command is not None and out.command.hover and "fusion state" in out.status.hovering_reason
    assert not out.status.hovering_reason.startswith("coasting")


def test_landing_never_coasts() -> None:
    rig, last = holding_rig(port=FakePort(answer=None))  # the link never confirms the landing
    o = Outage(rig, last)
    o.run(0.5)
    rig.now += DT_NS
    out = rig.ctrl.tick(last, msgspec.structs.replace(moving_nav(rig.now), battery_pct=5.0), rig.now)
    assert out.status.mode == "land" and rig.port.calls == ["land"]
    assert not out.status.hovering_reason.startswith("coasting") and not rig.ctrl.coasting


def test_the_prediction_follows_the_command_in_force() -> None:
    """Hovering still, pitch commanded forward for a while: the prediction to now + horizon leans forward and
    gains speed, as fusion's would (the tilt lag towards the command, then g·tan(tilt) − drag·v)."""
    model = ControlConfig().model
    c = Coaster(CoastConfig(), model, 0.08)
    now = 10 * NS
    c.anchor_on(fstate(now, age_s=0.0), None)
    for k in range(-20, 1):
        c.sent(now + k * DT_NS, 0.0, 0.5)  # pitch 0.5 u (6°) forward for 0.7 s
    est = c.estimate(moving_nav(now, age_s=0.06), now)
    assert est is not None
    p = est.predicted
    assert est.t_predicted_ns == now + round(0.08 * NS)
    assert 0.0 < p.pitch < 0.5 * model.euler_angle_max_rad  # on its way to the command's tilt
    assert p.vx > 0.05 and abs(p.vy) < 1e-9 and p.x > 0.0
    # Without a command in force the state is carried at its velocity.
    c2 = Coaster(CoastConfig(), model, 0.08)
    c2.anchor_on(fstate(now, StateVector(z=1.0, vx=0.1), age_s=0.0), None)
    est2 = c2.estimate(moving_nav(now, vx=0.1, age_s=0.06), now)
    assert est2 is not None and est2.predicted.x == pytest.approx(0.1 * 0.14 - 0.5 * 0.58 * 0.1 * 0.14**2, abs=2e-3)
