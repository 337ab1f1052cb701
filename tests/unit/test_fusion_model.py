"""The fusion process model: analytic Jacobian against finite differences, signs, steady states, noise; the config."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from services.fusion import model as m
from services.fusion.config import GRAVITY_M_S2, FusionConfig, FusionConfigError
from services.fusion.model import Command, ModelParams, ProcessNoise

CFG = FusionConfig()
P = ModelParams.from_config(CFG)


def _random_state(rng: np.random.Generator) -> np.ndarray:
    x = np.zeros(m.N_STATES)
    x[:3] = rng.uniform(-2, 2, 3)
    x[3:6] = rng.uniform(-1, 1, 3)
    x[m.ROLL], x[m.PITCH] = rng.uniform(-0.25, 0.25, 2)
    x[m.YAW] = rng.uniform(-2.5, 2.5)  # away from ±π, where the wrap makes finite differences meaningless
    x[m.YAW_RATE] = rng.uniform(-1, 1)
    x[m.DX], x[m.DY] = rng.uniform(-0.2, 0.2, 2)
    x[m.YAW_OFFSET] = rng.uniform(-2, 2)
    x[m.FLOOR] = rng.uniform(-0.3, 0.3)
    x[m.BX], x[m.BY] = rng.uniform(-0.05, 0.05, 2)
    x[m.WX], x[m.WY] = rng.uniform(-1.5, 1.5, 2)
    return x


@pytest.mark.parametrize(
    "cmd",
    [
        Command(0.3, -0.5, 0.2, -0.4, False),
        Command(-0.8, 0.9, -1.0, 0.7, False),
        m.HOVER,  # the firmware's hover: the tilt references depend on velocity and yaw
    ],
    ids=["flying", "flying-large", "hover"],
)
@pytest.mark.parametrize("dt", [0.005, 0.01])
def test_jacobian_matches_central_finite_differences(cmd: Command, dt: float) -> None:
    rng = np.random.default_rng(7)
    for _ in range(5):
        x = _random_state(rng)
        F = np.zeros((m.N_STATES, m.N_STATES))
        m.step(x, cmd, dt, P, F)
        eps = 1e-6
        F_num = np.zeros_like(F)
        for j in range(m.N_STATES):
            e = np.zeros(m.N_STATES)
            e[j] = eps
            d = m.step(x + e, cmd, dt, P) - m.step(x - e, cmd, dt, P)
            d[m.YAW] = m.wrap_angle(d[m.YAW])
            F_num[:, j] = d / (2 * eps)
        np.testing.assert_allclose(F, F_num, atol=1e-8, rtol=1e-6)


def _settle(cmd: Command, seconds: float = 20.0, dt: float = 0.01) -> np.ndarray:
    x = np.zeros(m.N_STATES)
    x[m.PZ] = 1.0
    for _ in range(round(seconds / dt)):
        x = m.step(x, cmd, dt, P)
    return x


def test_signs_follow_the_project_conventions() -> None:
    fwd = _settle(Command(pitch=0.5, hover=False), 2.0)  # pitch > 0 nose down → +x
    assert fwd[m.VX] > 0.2 and fwd[m.PITCH] > 0.0
    right = _settle(Command(roll=0.5, hover=False), 2.0)  # roll > 0 right side down → −y
    assert right[m.VY] < -0.2 and right[m.ROLL] > 0.0
    ccw = _settle(Command(yaw_rate=0.5, hover=False), 0.5)
    assert ccw[m.YAW_RATE] > 0.0 and ccw[m.YAW] > 0.0
    up = _settle(Command(vz=0.5, hover=False), 2.0)
    assert up[m.VZ] > 0.0 and up[m.PZ] > 1.0


def test_steady_states_are_the_documented_constants() -> None:
    x = _settle(Command(pitch=0.5, yaw_rate=0.0, vz=0.4, hover=False))
    tilt = 0.5 * CFG.euler_angle_max_rad
    assert x[m.PITCH] == pytest.approx(tilt, rel=1e-6)
    # v = k_a·g·tan(tilt)/c_drag: tum's c2·sin(tilt) with c2 = k_a·g/c1 ≈ 16.9 (tum identified 17.5)
    assert x[m.VX] == pytest.approx(GRAVITY_M_S2 * math.tan(tilt) / CFG.drag_1_s, rel=1e-3)
    assert x[m.VZ] == pytest.approx(0.4 * CFG.control_vz_max_m_s, rel=1e-4)
    r = _settle(Command(yaw_rate=-0.3, hover=False), 1.0)
    assert r[m.YAW_RATE] == pytest.approx(-0.3 * CFG.control_yaw_rad_s, rel=1e-6)


def test_hover_brakes_the_speed_and_yaw_stays() -> None:
    x = np.zeros(m.N_STATES)
    x[m.VX], x[m.VY], x[m.YAW] = 0.5, -0.3, 1.0
    for _ in range(400):
        x = m.step(x, m.HOVER, 0.01, P)
    assert abs(x[m.VX]) < 0.02 and abs(x[m.VY]) < 0.02
    assert x[m.YAW] == pytest.approx(1.0, abs=1e-9)


def test_gauss_markov_states_keep_their_stationary_variance() -> None:
    noise = ProcessNoise.from_config(CFG)
    F = np.zeros((m.N_STATES, m.N_STATES))
    Pm = np.zeros((m.N_STATES, m.N_STATES))
    for _ in range(3000):
        m.step(np.zeros(m.N_STATES), Command(hover=False), 0.01, P, F)
        Pm = F @ Pm @ F.T + np.diag(noise.diagonal(0.01))
    assert Pm[m.DX, m.DX] == pytest.approx(CFG.disturbance_sigma_m_s2**2, rel=0.02)
    assert Pm[m.BX, m.BX] == pytest.approx(CFG.velocity_bias_sigma_m_s**2, rel=0.02)


def test_disabled_extra_states_stay_zero() -> None:
    cfg = FusionConfig(disturbance_states=False, velocity_bias_states=False, wind_states=False)
    p = ModelParams.from_config(cfg)
    x = np.zeros(m.N_STATES)
    x[m.DX] = x[m.BX] = x[m.WY] = 0.3
    y = m.step(x, Command(hover=False), 0.01, p)
    assert y[m.DX] == 0.0 and y[m.BX] == 0.0 and y[m.WY] == 0.0 and y[m.VY] == 0.0  # the wind pushes nothing
    assert np.all(ProcessNoise.from_config(cfg).diagonal(0.01)[[m.DX, m.DY, m.BX, m.BY, m.WX, m.WY]] == 0.0)


# --- the config ----------------------------------------------------------------------------------------------


def test_every_tunable_has_unit_range_and_source() -> None:
    rows = FusionConfig.describe()
    assert len(rows) == len(FusionConfig.__dataclass_fields__)
    for name, _default, _unit, rng, source, meaning in rows:
        assert source and meaning and rng, name
    assert FusionConfig().prediction_horizon_s == 0.08  # the command delay, not the paper's 0.2 s
    assert FusionConfig().gate_chi2 == pytest.approx(16.81, abs=0.01)  # χ² 99 %, 6 dof


@pytest.mark.parametrize(
    "bad",
    [
        {"prediction_horizon_s": 1.5},
        {"publish_rate_hz": 10.0},
        {"drag_1_s": float("nan")},
        {"reacquire_frames": 2.5},
        {"disturbance_states": 1},
        {"scale_interval_min_s": 4.0},
    ],
)
def test_out_of_range_values_are_refused(bad: dict[str, object]) -> None:
    with pytest.raises(FusionConfigError):
        FusionConfig.from_mapping(bad)


def test_toml_round_trip(tmp_path: Path) -> None:
    snippet = FusionConfig.toml_snippet({"tilt_time_constant_s": 0.15, "drag_1_s": 0.6, "reacquire_frames": 4})
    path = tmp_path / "fusion.toml"
    path.write_text(snippet)
    cfg = FusionConfig.from_toml(path)
    assert (cfg.tilt_time_constant_s, cfg.drag_1_s, cfg.reacquire_frames) == (0.15, 0.6, 4)
    path.write_text("[fusion]\nno_such_tunable = 1\n")
    with pytest.raises(FusionConfigError, match="no_such_tunable"):
        FusionConfig.from_toml(path)
