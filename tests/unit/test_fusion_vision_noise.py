"""The adaptive visual noise scale (services/fusion/vision_noise.py, used by ekf.py `process_vision`; issue 6, the
gymnasium): the tracker's covariance is matched to the innovations — α ≈ the true / reported variance ratio when the
reported σ is too small, 1 when it is honest, bounded, robust to gross outliers, restored by a rewind; and in the
filter it stops the gate from rejecting real poses and lowers the estimate's error."""

from __future__ import annotations

import itertools
import math

import msgspec
import numpy as np
import pytest

from schemas.vision_pose import VisionPose
from services.fusion import vision_noise as vn
from services.fusion.config import FusionConfig, FusionConfigError
from services.fusion.core import FusionCore
from tests.unit.test_fusion_ekf import Script, run_core, scripted


def _window(
    rng: np.random.Generator, n: int, true_sigma: float, reported_sigma: float, prior_sigma: float
) -> np.ndarray:
    """n terms of innovations y ~ N(0, prior² + true²) against A = prior², B = reported² (per axis)."""
    A = np.eye(2) * prior_sigma**2
    B = np.eye(2) * reported_sigma**2
    terms = []
    for _ in range(n):
        y = rng.standard_normal(2) * math.hypot(prior_sigma, true_sigma)
        t = vn.nis_term(y, A, B)
        assert t is not None
        terms.append(t)
    return np.array(terms)


def test_chi2_2_quantiles() -> None:
    assert vn.chi2_2_quantile(0.5) == pytest.approx(1.386294, abs=1e-6)
    assert vn.chi2_2_quantile(0.9) == pytest.approx(4.605170, abs=1e-6)
    with pytest.raises(ValueError, match="strictly between"):
        vn.chi2_2_quantile(1.0)


def test_nis_term_reproduces_the_nis_at_any_scale() -> None:
    rng = np.random.default_rng(1)
    M = rng.standard_normal((2, 2))
    A = M @ M.T * 1e-4
    N = rng.standard_normal((2, 2))
    B = N @ N.T * 1e-4 + np.eye(2) * 1e-6
    y = rng.standard_normal(2) * 0.01
    t = vn.nis_term(y, A, B)
    assert t is not None
    for alpha in (1.0, 3.7, 50.0):
        direct = float(y @ np.linalg.solve(A + alpha * B, y))
        assert vn.nis(np.array([t]), alpha)[0] == pytest.approx(direct, rel=1e-9)
    assert vn.nis_term(y, A, -B) is None  # not positive definite: nothing to learn


@pytest.mark.parametrize("q", [0.5, 0.9])
def test_a_too_small_reported_sigma_is_scaled_up_to_the_true_variance_ratio(q: float) -> None:
    rng = np.random.default_rng(2)
    terms = _window(rng, 2000, true_sigma=0.012, reported_sigma=0.003, prior_sigma=0.002)
    alpha = vn.matched_scale(terms, 100.0, q)
    # the innovation variance prior² + α·reported² must equal prior² + true²: α = (0.012² ) / 0.003² = 16
    assert alpha == pytest.approx(16.0, rel=0.12)


def test_an_honest_covariance_keeps_the_scale_at_one() -> None:
    rng = np.random.default_rng(3)
    terms = _window(rng, 500, true_sigma=0.002, reported_sigma=0.003, prior_sigma=0.002)  # reported ≥ true
    assert vn.matched_scale(terms, 100.0, 0.9) == 1.0


def test_the_scale_is_bounded() -> None:
    rng = np.random.default_rng(4)
    terms = _window(rng, 200, true_sigma=0.5, reported_sigma=0.003, prior_sigma=0.002)  # 28000x
    assert vn.matched_scale(terms, 100.0, 0.9) == 100.0


def test_a_tenth_of_gross_outliers_barely_moves_the_median_match() -> None:
    rng = np.random.default_rng(5)
    clean = _window(rng, 900, true_sigma=0.012, reported_sigma=0.003, prior_sigma=0.002)
    gross = _window(rng, 100, true_sigma=0.5, reported_sigma=0.003, prior_sigma=0.002)
    a_clean = vn.matched_scale(clean, 100.0, 0.5)
    a_mixed = vn.matched_scale(np.vstack([clean, gross]), 100.0, 0.5)
    assert a_mixed == pytest.approx(a_clean, rel=0.25)  # the mean-matched α would be ~170x


def test_update_keeps_the_window_length_and_waits_for_min_terms() -> None:
    rng = np.random.default_rng(6)
    terms = [tuple(float(v) for v in row) for row in _window(rng, 50, 0.012, 0.003, 0.002)]
    window: tuple[vn.NisTerm, ...] = ()
    alpha = 1.0
    for i, t in enumerate(terms):
        window, alpha = vn.update(window, t, alpha, 20, 10, 100.0, 0.9)  # type: ignore[arg-type]
        assert len(window) == min(i + 1, 20)
        if i + 1 < 10:
            assert alpha == 1.0
    assert window[-1] == terms[-1] and alpha > 4.0
    assert vn.update(window, None, alpha, 20, 10, 100.0, 0.9) == (window, alpha)


def test_scale_position_scales_the_position_block_and_keeps_correlations() -> None:
    rng = np.random.default_rng(7)
    M = rng.standard_normal((6, 6))
    R = M @ M.T + np.eye(6)
    out = vn.scale_position(R, 9.0)
    np.testing.assert_allclose(out[:3, :3], 9.0 * R[:3, :3])
    np.testing.assert_allclose(out[3:, 3:], R[3:, 3:])
    np.testing.assert_allclose(out[:3, 3:], 3.0 * R[:3, 3:])
    np.testing.assert_allclose(out, out.T)
    assert np.all(np.linalg.eigvalsh(out) > 0.0)
    assert vn.scale_position(R, 1.0) is R


def test_difference_term_is_the_nis_of_the_difference_under_summed_covariances() -> None:
    rng = np.random.default_rng(8)
    A0, A1 = np.diag([2e-5, 1e-5]), np.array([[3e-5, 1e-6], [1e-6, 2e-5]])
    B0, B1 = np.eye(2) * 9e-6, np.diag([1e-5, 8e-6])
    y0, y1 = rng.standard_normal(2) * 0.01, rng.standard_normal(2) * 0.01
    t = vn.difference_term(vn.Innovation(0, y0, A0, B0), vn.Innovation(33_000_000, y1, A1, B1))
    assert t is not None
    for alpha in (1.0, 6.0):
        d = y1 - y0
        direct = float(d @ np.linalg.solve(A0 + A1 + alpha * (B0 + B1), d))
        assert vn.nis(np.array([t]), alpha)[0] == pytest.approx(direct, rel=1e-9)


def _biased_innovations(rng: np.random.Generator, n: int, sigma_m: float, bias_m: float) -> list[vn.Innovation]:
    """n innovations at 30 Hz: white noise whose covariance is reported honestly (σ per axis: half prediction,
    half visual) plus a slow model error (a 0.3 Hz swing of `bias_m`, a gust the model does not know)."""
    A = np.eye(2) * sigma_m**2 / 2.0
    B = np.eye(2) * sigma_m**2 / 2.0
    out = []
    for i in range(n):
        t = i / 30.0
        bias = bias_m * np.array([math.sin(2 * math.pi * 0.3 * t), math.cos(2 * math.pi * 0.3 * t)])
        out.append(vn.Innovation(int(t * 1e9), rng.standard_normal(2) * sigma_m + bias, A, B))
    return out


def test_a_slow_model_error_raises_the_innovation_match_but_not_the_difference_match() -> None:
    rng = np.random.default_rng(9)
    inn = _biased_innovations(rng, 300, sigma_m=0.004, bias_m=0.012)  # the gust 3x the noise
    plain = np.array([vn.nis_term(i.y, i.A, i.B) for i in inn])
    diffs = np.array([vn.difference_term(a, b) for a, b in itertools.pairwise(inn)])
    assert vn.matched_scale(plain, 100.0, 0.9) > 4.0  # the gust read as visual noise (7.2 here)
    assert vn.matched_scale(diffs, 100.0, 0.9) < 1.5  # honest noise: (nearly) 1


def test_the_difference_match_still_sees_a_too_small_reported_sigma() -> None:
    rng = np.random.default_rng(10)
    inn = _biased_innovations(rng, 600, sigma_m=0.004, bias_m=0.0)
    A, B = inn[0].A, inn[0].B / 16.0  # the visual half reported 4x too small in σ
    inn = [i._replace(A=A, B=B) for i in inn]
    diffs = np.array([vn.difference_term(a, b) for a, b in itertools.pairwise(inn)])
    assert vn.matched_scale(diffs, 100.0, 0.9) == pytest.approx(16.0, rel=0.25)


def test_config_refuses_a_minimum_longer_than_the_window() -> None:
    with pytest.raises(FusionConfigError, match="vision_noise_min_poses"):
        FusionConfig(vision_noise_window=20, vision_noise_min_poses=30)


# --- in the filter ------------------------------------------------------------------------------------------------

EXTRA_SIGMA_M = 0.012  # [m] noise added to the scripted poses on top of the 3 mm they report


def _noisier_poses(duration_s: float, seed: int = 4) -> list[tuple[int, str, object]]:
    """A hovering scripted flight (poses reporting σ 3 mm) whose poses carry EXTRA_SIGMA_M more horizontal noise: the
    gymnasium's case of a tracker covariance 4x too small in σ."""
    rng = np.random.default_rng(seed)
    out: list[tuple[int, str, object]] = []
    for arrival, kind, msg in scripted(duration_s, seed=seed, moving=False).events:
        if kind == "vision" and isinstance(msg, VisionPose):
            p = msg.T_map_cam.position
            dx, dy = EXTRA_SIGMA_M * rng.standard_normal(2)
            pos = msgspec.structs.replace(p, x=p.x + float(dx), y=p.y + float(dy))
            msg = msgspec.structs.replace(msg, T_map_cam=msgspec.structs.replace(msg.T_map_cam, position=pos))
        out.append((arrival, kind, msg))
    return out


def _horizontal_rms_m(events: list[tuple[int, str, object]], cfg: FusionConfig) -> tuple[FusionCore, float]:
    """The core after the flight and its horizontal estimate error against the script's truth over the last 6 s."""
    sc = scripted(12.0, seed=4, moving=False)  # the same truth as _noisier_poses (same seed, same script)
    errs: list[float] = []

    def probe(core: FusionCore, arrival: int, kind: str) -> None:
        t = core.filter_time_ns()
        if kind == "navdata" and t in sc.truth and t - sc.events[0][0] > 6e9 and core.filter.logic.tracking:
            x, tr = core.filter.x, sc.truth[t]
            errs.append(math.hypot(x[0] - tr[0], x[1] - tr[1]))

    core = run_core(events, cfg, probe)  # type: ignore[arg-type]
    assert len(errs) > 500
    return core, math.sqrt(float(np.mean(np.square(errs))))


@pytest.mark.parametrize("statistic", ["difference", "innovation"])
def test_the_filter_learns_the_true_noise_gates_less_and_estimates_better(statistic: str) -> None:
    events = _noisier_poses(12.0)
    adapt, rms_adapt = _horizontal_rms_m(events, FusionConfig(scale_estimation=False, vision_noise_statistic=statistic))
    fixed, rms_fixed = _horizontal_rms_m(events, FusionConfig(scale_estimation=False, vision_noise_adapt=False))
    alpha = adapt.filter.logic.vision_noise_scale
    truth_ratio = (EXTRA_SIGMA_M**2 + 0.003**2) / 0.003**2  # 17
    assert truth_ratio / 2.0 < alpha < truth_ratio * 2.0
    assert adapt.status()["vision_noise_scale"] == round(alpha, 2)  # in the service's status line
    assert fixed.filter.logic.vision_noise_scale == 1.0
    gated_adapt = adapt.filter.logic.counters.vision_gated
    gated_fixed = fixed.filter.logic.counters.vision_gated
    assert gated_fixed > 3 * gated_adapt  # real poses were gated as outliers with the reported σ
    assert rms_adapt < 0.8 * rms_fixed


def test_honest_poses_keep_the_scale_at_one() -> None:
    core = run_core(scripted(8.0, seed=1, moving=True).events)
    assert core.filter.logic.counters.vision_fused > 150
    assert core.filter.logic.vision_noise_scale == pytest.approx(1.0, abs=0.3)


def test_a_rewind_restores_the_scale_and_its_window() -> None:
    noisy = _noisier_poses(6.0)
    late = run_core(noisy)  # type: ignore[arg-type]
    on_time = run_core(Script(events=noisy).on_time())  # type: ignore[arg-type]
    assert late.delayed.stats.late > 80 and on_time.delayed.stats.late == 0
    assert late.filter.logic.vision_noise_scale > 2.0
    assert late.filter.logic.vision_noise_scale == on_time.filter.logic.vision_noise_scale
    assert late.filter.logic.vision_noise_terms == on_time.filter.logic.vision_noise_terms
