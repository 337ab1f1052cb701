"""Flying in wind (issue 6): the init manoeuvre's baseline move ends at the latest `InitConfig.baseline_max_extra_s`
after its reference reached the goal (services/control/behaviours.py `BaselineMove`), and the disturbance
feed-forward shrinks an estimate by d²/(d² + (k·σ)²) (services/control/controller.py `shrunk`, ControlConfig
`disturbance_ff_shrink_sigmas`): a wind's drag is cancelled, noise within its σ mostly is not."""

from __future__ import annotations

import dataclasses
import math

import pytest

from services.control.behaviours import BaselineMove, Done, Fly, init_program_steps
from services.control.config import ControlConfig, InitConfig
from services.control.controller import shrunk
from services.fusion import model as m
from services.fusion.config import GRAVITY_M_S2, FusionConfig
from services.fusion.ekf import FusionFilter, NavSample
from tests.unit.test_control_controller import NS, T0, FakePort, fstate, sv
from tests.unit.test_control_feedforward import cancel_u, fly

GOTO = ControlConfig().goto


def _move(max_extra_s: float | None) -> BaselineMove:
    b = BaselineMove(0.10, GOTO, speed_m_s=0.1, uses_vision=False, mode="init", up_m=0.15, max_extra_s=max_extra_s)
    b.start(fstate(T0, sv(z=1.0)), T0)
    return b


def test_a_baseline_move_that_cannot_arrive_ends_after_its_extra_time() -> None:
    """Held 9 cm off its goal (a PD's offset in wind) the move is done once the profile plus the extra time is over."""
    b = _move(1.0)
    duration = b._profile.duration
    off_goal = fstate(T0, sv(y=-0.01, z=1.15))  # 9 cm left of the goal (0, -0.10, 1.15): never "arrived"
    assert isinstance(b.update(off_goal, T0 + int((duration + 0.9) * NS)), Fly)
    out = b.update(off_goal, T0 + int((duration + 1.0) * NS) + 1)
    assert isinstance(out, Done) and out.ok
    assert "not waited for" in out.message and "0.090 m from the goal" in out.message


def test_without_an_extra_time_the_move_waits_for_the_arrival() -> None:
    b = _move(None)
    off_goal = fstate(T0, sv(y=-0.01, z=1.15))
    assert isinstance(b.update(off_goal, T0 + 60 * NS), Fly)


def test_an_arrival_before_the_extra_time_still_ends_the_move_as_arrived() -> None:
    b = _move(5.0)
    at_goal = fstate(T0, sv(y=-0.10, z=1.15))
    t = T0 + int(b._profile.duration * NS)
    assert isinstance(b.update(at_goal, t), Fly)
    out = b.update(at_goal, t + int(GOTO.arrive_dwell_s * NS) + 1)
    assert isinstance(out, Done) and out.ok and "arrived" in out.message


def test_the_init_program_hands_its_move_the_configured_extra_time() -> None:
    steps = init_program_steps(FakePort(), InitConfig(baseline_max_extra_s=2.5), GOTO)
    moves = [s for s in steps if isinstance(s, BaselineMove)]
    assert len(moves) == 1 and moves[0].max_extra_s == 2.5


def test_shrink_passes_a_large_estimate_and_damps_one_within_its_sigma() -> None:
    sigma = 0.063
    assert shrunk(0.6, sigma**2, 1.0) == pytest.approx(0.6 * 0.6**2 / (0.6**2 + sigma**2))
    assert shrunk(0.6, sigma**2, 1.0) > 0.98 * 0.6
    assert abs(shrunk(0.02, sigma**2, 1.0)) < 0.1 * 0.02
    assert shrunk(-0.3, sigma**2, 2.0) == pytest.approx(-0.3 * 0.09 / (0.09 + 4 * sigma**2))  # odd in d
    assert shrunk(0.02, sigma**2, 0.0) == 0.02  # k 0: unchanged
    assert shrunk(0.0, sigma**2, 1.0) == 0.0


def test_the_hold_law_leans_into_a_learnt_wind_but_hardly_into_noise() -> None:
    """A 1 m/s wind's drag (0.58 m/s², σ 0.063 as fusion reports it holding) is cancelled almost whole; a 0.02 m/s²
    estimate with the same σ gets a tenth of its tilt; with shrink 0 it gets all of it."""
    sigma = 0.063
    var = (sigma**2, sigma**2)
    roll, pitch = fly((0.0, 0.58), var=var)
    assert roll == pytest.approx(cancel_u(shrunk(0.58, sigma**2, 1.0)), rel=1e-6)
    assert roll > 0.98 * cancel_u(0.58) and pitch == pytest.approx(0.0, abs=1e-12)
    roll, _ = fly((0.0, 0.02), var=var)
    assert 0.0 < roll < 0.1 * cancel_u(0.02)
    plain = dataclasses.replace(ControlConfig(), disturbance_ff_shrink_sigmas=0.0)
    roll, _ = fly((0.0, 0.02), var=var, cfg=plain)
    assert roll == pytest.approx(cancel_u(0.02), rel=1e-6)


def test_the_wind_prior_alone_is_not_leaned_into() -> None:
    """Before the wind is learnt its drag σ is ~0.58 m/s² (1 m/s prior): above the gate, no feed-forward."""
    drag_sigma = 0.58 * 1.0
    assert drag_sigma > ControlConfig().disturbance_ff_max_sigma_m_s2
    assert fly((0.0, 0.58), var=(drag_sigma**2, drag_sigma**2)) == (0.0, 0.0)
    assert math.isfinite(cancel_u(0.58))


class _Fixed:
    def __init__(self, cmd: m.Command) -> None:
        self.cmd = cmd

    def segments(self, t0_ns: int, t1_ns: int) -> list[tuple[int, int, m.Command]]:
        return [(t0_ns, t1_ns, self.cmd)]


def test_the_gate_lets_a_holding_estimate_through_with_room_to_spare() -> None:
    """Fusion's σ of d + c·w while holding in a learnt 1 m/s wind on navdata alone (~0.13 m/s²; ~0.10 with vision)
    lies well below the gate, the wind's prior well above it: the former gate 0.1 m/s² sat at the holding σ, and a
    σ of 0.101 switched the feed-forward off for a whole in-process hold (the wind's drag left to the PD, 9 cm)."""
    fcfg = FusionConfig()
    c = fcfg.drag_1_s
    roll = math.atan(c * 1.0 / (fcfg.tilt_accel_gain * GRAVITY_M_S2))
    u = roll / (fcfg.tilt_gain * fcfg.euler_angle_max_rad)
    f = FusionFilter(fcfg, _Fixed(m.Command(roll=u, hover=False)))
    for i in range(200 * 20):
        f.process_navdata(NavSample(i * NS // 200, True, roll, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0))
    P = f.P
    holding_sigma = math.sqrt(P[m.DY, m.DY] + c * c * P[m.WY, m.WY] + 2.0 * c * P[m.DY, m.WY])
    gate = ControlConfig().disturbance_ff_max_sigma_m_s2
    assert holding_sigma < 0.7 * gate, (holding_sigma, gate)
    assert c * fcfg.wind_sigma_m_s > 2.0 * gate  # the prior alone stays out
    roll_ff, _ = fly((0.0, 0.58), var=(holding_sigma**2, holding_sigma**2))
    assert roll_ff > 0.95 * cancel_u(0.58)
