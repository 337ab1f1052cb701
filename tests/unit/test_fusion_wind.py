"""The wind states (services/fusion/model.py: rotor drag on v − w, the firmware's hover leans into the wind): a drone
holding still, tilted into a steady wind, is explained by the wind — the navdata-only position does not run away, as
it did when the model could only call the steady tilt a fast disturbance (house-frontage: 1.6–3.3 m in 14 s)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from services.fusion import model as m
from services.fusion.config import GRAVITY_M_S2, FusionConfig
from services.fusion.ekf import FusionFilter, NavSample
from services.fusion.model import Command, ModelParams

NS = 1_000_000_000
WIND_Y_M_S = 1.0  # towards +y, house-frontage's mean wind


class _Fixed:
    """A command buffer with one command in force for ever."""

    def __init__(self, cmd: Command) -> None:
        self.cmd = cmd

    def segments(self, t0_ns: int, t1_ns: int) -> list[tuple[int, int, Command]]:
        return [(t0_ns, t1_ns, self.cmd)]


def _hold_in_wind(cfg: FusionConfig, hover: bool, seconds: float = 20.0) -> list[tuple[float, float, float]]:
    """(t, x, y) of the filter fed 200 Hz navdata of a drone standing still in the air, rolled into the wind by
    exactly the tilt that cancels its drag (roll > 0: right side down, pushes −y), either by our command (flying)
    or by the firmware's hover."""
    c = cfg.drag_1_s
    roll = math.atan(c * WIND_Y_M_S / (cfg.tilt_accel_gain * GRAVITY_M_S2))
    u = roll / (cfg.tilt_gain * cfg.euler_angle_max_rad)
    f = FusionFilter(cfg, _Fixed(m.HOVER if hover else Command(roll=u, hover=False)))
    track = []
    for i in range(round(seconds * 200)):
        t_ns = i * NS // 200
        f.process_navdata(NavSample(t_ns, True, roll, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0))
        if i % 200 == 0:
            track.append((t_ns / NS, float(f.x[m.PX]), float(f.x[m.PY])))
    return track


def _moved(track: list[tuple[float, float, float]], t0: float, t1: float) -> float:
    a = next(p for p in track if p[0] >= t0)
    b = next(p for p in track if p[0] >= t1)
    return math.hypot(b[1] - a[1], b[2] - a[2])


@pytest.mark.parametrize("hover", [False, True], ids=["flying", "firmware-hover"])
def test_a_steady_tilt_into_the_wind_does_not_move_the_position(hover: bool) -> None:
    cfg = FusionConfig()
    track = _hold_in_wind(cfg, hover)
    assert _moved(track, 5.0, 15.0) < 0.03  # [m] per 10 s once the wind is learnt
    assert _moved(track, 0.0, 19.0) < 0.05  # learning it costs millimetres
    f = FusionFilter(cfg, _Fixed(m.HOVER))
    assert f.cfg.wind_states  # on by default


@pytest.mark.parametrize("hover", [False, True], ids=["flying", "firmware-hover"])
def test_without_the_wind_states_the_same_hold_runs_away(hover: bool) -> None:
    """The old model (drag on the ground speed, the tilt only a Gauss-Markov disturbance): the test above fails."""
    track = _hold_in_wind(FusionConfig(wind_states=False), hover)
    assert _moved(track, 5.0, 15.0) > 0.3


def test_the_wind_is_estimated_and_reported_as_a_force_to_lean_against() -> None:
    cfg = FusionConfig()
    f = FusionFilter(cfg, _Fixed(m.HOVER))
    c = cfg.drag_1_s
    roll = math.atan(c * WIND_Y_M_S / GRAVITY_M_S2)
    for i in range(200 * 10):
        f.process_navdata(NavSample(i * NS // 200, True, roll, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0))
    assert f.x[m.WY] == pytest.approx(WIND_Y_M_S, abs=0.05)
    assert abs(f.x[m.WX]) < 0.05
    assert abs(f.x[m.DY]) < 0.02  # the fast disturbance is left free


def test_on_the_ground_the_wind_is_unknown() -> None:
    cfg = FusionConfig()
    f = FusionFilter(cfg, _Fixed(m.HOVER))
    for i in range(400):
        f.process_navdata(NavSample(i * NS // 200, False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert f.x[m.WX] == 0.0 and f.x[m.WY] == 0.0
    assert f.P[m.WY, m.WY] == pytest.approx(cfg.wind_sigma_m_s**2)
    assert np.count_nonzero(f.P[m.WY]) == 1


def test_the_hover_leans_into_the_wind_and_the_ground_speed_stays_zero() -> None:
    p = ModelParams.from_config(FusionConfig())
    x = np.zeros(m.N_STATES)
    x[m.WY] = WIND_Y_M_S
    for _ in range(1000):
        x = m.step(x, m.HOVER, 0.01, p)
    assert abs(x[m.VX]) < 1e-9 and abs(x[m.VY]) < 1e-9
    assert x[m.ROLL] == pytest.approx(math.atan(p.drag_1_s * WIND_Y_M_S / GRAVITY_M_S2), rel=1e-6)
    assert abs(x[m.PY]) < 0.05  # only while the roll lags to its reference (τ 0.14 s)
    # without the hover's wind term the wind would carry the drone off at c·w/(c + k_hover)
    x = np.zeros(m.N_STATES)
    x[m.WY] = WIND_Y_M_S
    for _ in range(500):
        x = m.step(x, Command(hover=False), 0.01, p)
    assert x[m.VY] == pytest.approx(WIND_Y_M_S, abs=0.1)  # untilted: drifts with the air


class _Switch:
    """A command buffer: `before` until `t_ns`, `after` from then on."""

    def __init__(self, before: Command, after: Command, t_ns: int) -> None:
        self.before, self.after, self.t_ns = before, after, t_ns

    def segments(self, t0_ns: int, t1_ns: int) -> list[tuple[int, int, Command]]:
        if t1_ns <= self.t_ns:
            return [(t0_ns, t1_ns, self.before)]
        if t0_ns >= self.t_ns:
            return [(t0_ns, t1_ns, self.after)]
        return [(t0_ns, self.t_ns, self.before), (self.t_ns, t1_ns, self.after)]


def _gust_rise_s(cfg: FusionConfig, gust_m_s2: float = 0.3) -> float:
    """[s] How long after a gust starts the filter's external force d + c·w (what control leans against) has taken
    63 % of it: a drone holding still in a learnt 1 m/s wind (10 s) whose hold law then rolls further into a
    +y gust by exactly the tilt that cancels it (navdata: the new roll, still no ground speed)."""
    c = cfg.drag_1_s
    accel_per_tilt = cfg.tilt_accel_gain * GRAVITY_M_S2
    per_u = cfg.tilt_gain * cfg.euler_angle_max_rad
    r0 = math.atan(c * WIND_Y_M_S / accel_per_tilt)
    r1 = math.atan((c * WIND_Y_M_S + gust_m_s2) / accel_per_tilt)
    t_gust = 10 * NS
    f = FusionFilter(cfg, _Switch(Command(roll=r0 / per_u, hover=False), Command(roll=r1 / per_u, hover=False), t_gust))
    before = 0.0
    for i in range(200 * 14):
        t_ns = i * NS // 200
        f.process_navdata(NavSample(t_ns, True, r0 if t_ns < t_gust else r1, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0))
        external = float(f.x[m.DY] + c * f.x[m.WY])
        if t_ns < t_gust:
            before = external
        elif external - before >= 0.63 * gust_m_s2:
            return (t_ns - t_gust) / NS
    return math.inf


def test_the_external_force_follows_a_gust_within_a_second() -> None:
    """House-frontage's gusts (0.15 m/s² RMS, τ 2 s) are cancelled by control's feed-forward only as fast as fusion
    sees them: the wind's random walk (wind_process_noise_m_s_sqrt_s) sets that. At the former 0.1 m/s/√s the
    estimate took over a second (in the in-process hold it lagged the sim's gusts by ~0.5 s and the hold sat 6 cm
    from its point, against 3.4 cm at 0.3). The comparison keeps the disturbance's σ at its former 0.04 m/s²: the
    default's larger σ_d (0.08) follows part of a gust through the disturbance state too."""
    cfg = FusionConfig()
    rise = _gust_rise_s(cfg)
    assert rise < 0.7, rise
    slow = _gust_rise_s(dataclasses.replace(cfg, wind_process_noise_m_s_sqrt_s=0.1, disturbance_sigma_m_s2=0.04))
    assert slow > 1.0 and rise < 0.65 * slow, (rise, slow)
