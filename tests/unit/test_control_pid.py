"""services/control/pid.py and config.py: P, D on the estimated rate (never a differenced error), I with anti-windup,
output clamp; the tunables' validation."""

from __future__ import annotations

import dataclasses
import math

import pytest

from services.control.config import (
    ControlConfig,
    ControlConfigError,
    GotoConfig,
    InitConfig,
    LandConfig,
    ModelConfig,
    PidGains,
    SafetyConfig,
)
from services.control.pid import Pid, clamp

DT = 1.0 / 30.0


def test_proportional_and_derivative_on_the_given_rate() -> None:
    pid = Pid(PidGains(kp=2.0, kd=0.5))
    assert pid.update(0.1, 0.0, DT) == pytest.approx(0.2)
    # D acts on the rate the caller gives (v_ref − v from the filter), here moving towards the target at 0.2 m/s.
    assert pid.update(0.1, -0.2, DT) == pytest.approx(0.2 - 0.1)


def test_no_derivative_kick_when_the_error_jumps() -> None:
    """A target change jumps the error; with D on the estimated velocity the output jumps only by Kp·Δe."""
    pid = Pid(PidGains(kp=1.0, kd=5.0, out_min=-1.0, out_max=1.0))
    pid.update(0.0, 0.0, DT)
    out = pid.update(0.5, 0.0, DT)  # a differenced error would add kd·0.5/DT = 75
    assert out == pytest.approx(0.5)


def test_integral_accumulates_error_times_time() -> None:
    pid = Pid(PidGains(kp=0.0, ki=0.5, i_limit=1.0))
    for _ in range(30):
        pid.update(0.2, 0.0, DT)
    assert pid.integral == pytest.approx(0.2 * 30 * DT)
    assert pid.last_output == pytest.approx(0.5 * 0.2 * 30 * DT)


def test_no_integral_when_ki_is_zero() -> None:
    pid = Pid(PidGains(kp=1.0, ki=0.0))
    for _ in range(100):
        pid.update(0.3, 0.0, DT)
    assert pid.integral == 0.0


def test_anti_windup_stops_integrating_into_saturation_and_recovers_fast() -> None:
    gains = PidGains(kp=1.0, ki=1.0, i_limit=0.5, out_min=-0.6, out_max=0.6)
    pid = Pid(gains)
    # A large error saturates the output at once: the integrator must not grow while saturated.
    for _ in range(300):
        out = pid.update(2.0, 0.0, DT)
        assert out == pytest.approx(0.6)
    assert pid.integral == 0.0
    assert pid.saturated
    # Error reverses: the output follows at once (a wound-up integrator of 300·DT·2 = 20 would hold it at +0.6).
    out = pid.update(-0.1, 0.0, DT)
    assert out < 0.0


def test_integral_term_bounded_by_i_limit() -> None:
    pid = Pid(PidGains(kp=0.0, ki=2.0, i_limit=0.1, out_min=-1.0, out_max=1.0))
    for _ in range(1000):
        out = pid.update(0.05, 0.0, DT)  # small error: never saturates the output
    assert out == pytest.approx(0.1)
    assert abs(pid.integral) == pytest.approx(0.1 / 2.0)


def test_integrates_while_saturated_if_the_error_unwinds() -> None:
    pid = Pid(PidGains(kp=0.0, ki=1.0, i_limit=1.0, out_min=-0.2, out_max=0.2))
    pid.integral = 0.5  # output saturated high by the integral alone
    pid.update(-0.3, 0.0, DT)  # error pulls back: integrating is allowed
    assert pid.integral == pytest.approx(0.5 - 0.3 * DT)


def test_output_clamp_and_feedforward() -> None:
    pid = Pid(PidGains(kp=10.0, out_min=-0.4, out_max=0.8))
    assert pid.update(1.0, 0.0, DT) == 0.8
    assert pid.update(-1.0, 0.0, DT) == -0.4
    assert pid.update(0.0, 0.0, DT, feedforward=0.3) == pytest.approx(0.3)
    assert pid.update(0.0, 0.0, DT, feedforward=5.0) == 0.8


def test_non_finite_inputs_give_zero() -> None:
    pid = Pid(PidGains(kp=1.0, kd=1.0, ki=1.0))
    assert pid.update(math.nan, 0.0, DT) == 0.0
    assert pid.update(0.1, math.inf, DT) == 0.0
    assert pid.integral == 0.0
    assert clamp(math.nan, -1.0, 1.0) == 0.0


def test_reset_forgets_the_integral() -> None:
    pid = Pid(PidGains(kp=0.0, ki=1.0))
    pid.update(0.5, 0.0, 1.0)
    pid.reset()
    assert pid.integral == 0.0 and pid.last_output == 0.0


# --- config -------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: PidGains(kp=-1.0), "kp"),
        (lambda: PidGains(kp=1.0, out_max=1.5), "out_max"),
        (lambda: PidGains(kp=1.0, out_min=0.0, out_max=0.0), "empty"),
        (lambda: PidGains(kp=1.0, ki=math.nan), "ki"),
        (lambda: ModelConfig(euler_angle_max_rad=1.0), "euler_angle_max"),
        (lambda: SafetyConfig(max_state_age_s=0.0), "max_state_age"),
        (lambda: SafetyConfig(geofence_min_altitude_m=3.0), "min_altitude"),
        (lambda: GotoConfig(speed_m_s=0.0), "speed"),
        (lambda: InitConfig(baseline_right_m=0.0, baseline_up_m=0.01), "baseline"),
        (lambda: InitConfig(settle_min_s=10.0, settle_max_s=5.0), "settle"),
        (lambda: LandConfig(attempts=0), "attempts"),
        (lambda: ControlConfig(rate_hz=1000.0), "rate_hz"),
        (lambda: ControlConfig(rate_hz=10.0, command_ttl_ms=50), "shorter than one control period"),
    ],
)
def test_config_rejects_out_of_range(make, match) -> None:
    with pytest.raises(ControlConfigError, match=match):
        make()


def test_default_config_values_and_describe() -> None:
    cfg = ControlConfig()
    assert cfg.xy.ki == 0.0  # the paper: I = 0
    assert max(abs(cfg.xy.out_min), cfg.xy.out_max, abs(cfg.z.out_min), cfg.z.out_max) <= 1.0
    assert cfg.z.out_min < 0 < cfg.z.out_max
    assert cfg.rate_hz == 50.0  # every 50 Hz fusion state answered at once
    assert cfg.safety.max_state_age_s == 0.3
    assert cfg.model.euler_angle_max_rad == pytest.approx(math.radians(12.0))
    d = cfg.describe()
    assert d["xy"]["kp"] == cfg.xy.kp  # type: ignore[index]
    assert d["safety"]["geofence_radius_m"] == 3.0  # type: ignore[index]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.rate_hz = 10.0  # type: ignore[misc]
