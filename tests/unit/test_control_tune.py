"""services/control/tune.py (`dronestab tune`): the default gains keep ≥ 45° of phase margin at the configured delays,
and the report (table, JSON, PNG with either backend) is produced."""

from __future__ import annotations

import dataclasses
import io
import json
import math
from pathlib import Path

import cv2
import pytest

from services.control.config import ControlConfig, ModelConfig, PidGains
from services.control.tune import (
    analyse,
    analyse_config,
    full_delay_s,
    plot,
    residual_delay_s,
    run_tune,
    xy_plant,
)


@pytest.fixture(scope="module")
def loops():
    return {ld.report.name: ld.report for ld in analyse_config(ControlConfig())}


def test_delays_from_the_config() -> None:
    cfg = ControlConfig()
    # the 70 ms command delay is fully predicted (0.08 s horizon); the measurement delays are fusion's to compensate
    assert residual_delay_s(cfg.model, cfg.rate_hz) == pytest.approx(0.5 / 50)
    assert full_delay_s(cfg.model, cfg.rate_hz) == pytest.approx(0.2 + 0.5 / 50)
    assert residual_delay_s(cfg.model, cfg.rate_hz, 0.3) == pytest.approx(0.22 + 0.5 / 50)


def test_default_gains_keep_45_degrees_of_phase_margin(loops) -> None:
    for name in ("x/y, with prediction", "x/y, without prediction", "z, with prediction", "z, without prediction",
                 "yaw, without prediction"):  # fmt: skip
        r = loops[name]
        assert r.stable, name
        assert r.phase_margin_deg >= 45.0, (name, r.phase_margin_deg)
        assert r.gain_margin_db >= 6.0, (name, r.gain_margin_db)


def test_xy_step_response_with_prediction(loops) -> None:
    r = loops["x/y, with prediction"]
    assert r.settling_10pct_s < 3.0  # back from a push within 10 % in < 3 s
    assert r.overshoot_pct < 5.0
    assert r.steady_offset_per_accel == pytest.approx(1.0 / (9.80665 * math.radians(12.0) * r.kp))


def test_predicted_gains_need_the_prediction(loops) -> None:
    """The fast gains without prediction are nearly unstable: why the controller switches gains."""
    assert loops["x/y predicted gains, no prediction"].phase_margin_deg < 20.0


def test_anchor_robust_pd_reproduced() -> None:
    """ANCHORS.md: Kp 1.41 / Kd 1.41 per 24° of tilt (phase margin 46° with prediction)."""
    model = ModelConfig(euler_angle_max_rad=math.radians(24.0))
    r = analyse("anchor", xy_plant(model), PidGains(kp=1.41, kd=1.41), 0.0167, 5).report
    assert r.phase_margin_deg == pytest.approx(46.0, abs=1.5)


def test_pade_order_barely_matters() -> None:
    cfg = ControlConfig()
    d = full_delay_s(cfg.model, cfg.rate_hz)
    pm3 = analyse("", xy_plant(cfg.model), cfg.xy_unpredicted, d, 3).report.phase_margin_deg
    pm5 = analyse("", xy_plant(cfg.model), cfg.xy_unpredicted, d, 5).report.phase_margin_deg
    assert pm3 == pytest.approx(pm5, abs=1.0)


def test_integral_gain_is_analysed() -> None:
    cfg = ControlConfig()
    r = analyse("", xy_plant(cfg.model), dataclasses.replace(cfg.xy, ki=0.5), 0.0167, 5).report
    assert r.stable and r.steady_offset_per_accel == 0.0 and r.overshoot_pct > 0.0


def test_run_tune_writes_json_and_png(tmp_path: Path) -> None:
    out = io.StringIO()
    rc = run_tune(ControlConfig(), out, png=tmp_path / "t.png", json_path=tmp_path / "t.json")
    assert rc == 0
    text = out.getvalue()
    assert "x/y, with prediction" in text and "WARNING" not in text
    doc = json.loads((tmp_path / "t.json").read_text())
    assert doc["ok"] is True and len(doc["loops"]) == 6
    assert doc["loops"][0]["phase_margin_deg"] >= 45.0
    img = cv2.imread(str(tmp_path / "t.png"))
    assert img is not None and img.shape[0] > 400


def test_opencv_plot_backend(tmp_path: Path) -> None:
    path = tmp_path / "cv.png"
    assert plot(analyse_config(ControlConfig()), path, "title", backend="opencv") == "opencv"
    img = cv2.imread(str(path))
    assert img is not None and img.shape == (900, 1400, 3)
    assert (img < 250).mean() > 0.02  # something was drawn


def test_long_delay_fails_the_check() -> None:
    out = io.StringIO()
    assert run_tune(ControlConfig(), out, delay_s=0.6) == 1
    assert "WARNING" in out.getvalue()


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="Pad"):
        run_tune(ControlConfig(), io.StringIO(), order=1)
    with pytest.raises(ValueError, match="delay"):
        run_tune(ControlConfig(), io.StringIO(), delay_s=-1.0)
