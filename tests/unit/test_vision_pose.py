"""Robust pose (services/vision/pose.py) and the analytic projection Jacobians it uses (camera.project_jacobian)."""

from __future__ import annotations

import numpy as np
import pytest

from services.vision.camera import FovCamera, PinholeRadTanCamera
from services.vision.pose import estimate_pose, estimate_rotation, level_sigma_px, robust_sigma, tukey_weights
from services.vision.se3 import exp_se3, inverse, log_se3

FOV = FovCamera.ardrone2_front()
EUROC = PinholeRadTanCamera(
    752, 480, 458.654, 457.296, 367.215, 248.375, -0.28340811, 0.07395907, 0.00019359, 1.76187114e-05
)


@pytest.mark.parametrize("camera", [FOV, EUROC, FovCamera(640, 360, 500.0, 500.0, 319.5, 179.5, 0.0)])
def test_project_jacobian_matches_finite_differences(camera):
    rng = np.random.default_rng(0)
    p = np.c_[rng.uniform(-0.8, 0.8, (200, 2)), rng.uniform(1.0, 4.0, 200)]
    # Near and on the optical axis (the FOV model's series branch).
    p = np.r_[p, [[0.0, 0.0, 2.0], [1e-5, -2e-5, 1.0], [4e-4, 1e-4, 1.0], [1.5e-3, 0.0, 1.0]]]
    uv, J = camera.project_jacobian(p)
    np.testing.assert_allclose(uv, camera.project(p), atol=1e-9)
    e = 1e-6
    J_fd = np.stack([(camera.project(p + e * d) - camera.project(p - e * d)) / (2 * e) for d in np.eye(3)], axis=2)
    np.testing.assert_allclose(J, J_fd, atol=2e-6 * np.abs(J_fd).max())
    uv_b, J_b = camera.project_jacobian([[0.0, 0.0, -1.0]])
    assert np.isnan(uv_b).all() and np.isnan(J_b).all()


def _scene(n: int, rng: np.random.Generator, T_cam_world: np.ndarray, camera=FOV):
    """World points that project inside the image at depths 1.5-5 m, and their exact projections."""
    uv0 = np.c_[rng.uniform(20, camera.width - 20, n), rng.uniform(20, camera.height - 20, n)]
    z = rng.uniform(1.5, 5.0, n)
    p_cam = np.c_[camera.unproject(uv0), np.ones(n)] * z[:, None]
    T_wc = inverse(T_cam_world)
    p_world = p_cam @ T_wc[:3, :3].T + T_wc[:3, 3]
    return p_world, camera.project(p_cam)


T_TRUE = exp_se3([0.1, -0.05, 0.2, 0.03, -0.05, 0.02])


@pytest.mark.parametrize("camera", [FOV, EUROC])
def test_recovers_the_pose_with_30_percent_gross_outliers(camera):
    rng = np.random.default_rng(1)
    p_world, uv = _scene(300, rng, T_TRUE, camera)
    bad = rng.random(300) < 0.3
    uv[bad] += rng.uniform(15.0, 60.0, (bad.sum(), 2)) * rng.choice([-1.0, 1.0], (bad.sum(), 2))
    # Start 8 cm / 3 degrees away.
    T0 = exp_se3([0.05, 0.04, -0.05, 0.03, -0.03, 0.02]) @ T_TRUE
    res = estimate_pose(T0, p_world, uv, camera, iterations=30)
    err = log_se3(res.T_cam_world @ inverse(T_TRUE))
    assert np.abs(err).max() < 1e-6
    assert np.array_equal(res.inliers, ~bad)
    assert res.converged


def test_plain_least_squares_would_fail_on_those_outliers():
    """The same data with a huge Tukey constant (no rejection) ends centimetres off: the robust part matters."""
    rng = np.random.default_rng(1)
    p_world, uv = _scene(300, rng, T_TRUE)
    bad = rng.random(300) < 0.3
    uv[bad] += rng.uniform(15.0, 60.0, (bad.sum(), 2)) * rng.choice([-1.0, 1.0], (bad.sum(), 2))
    res = estimate_pose(T_TRUE, p_world, uv, FOV, iterations=30, tukey_c=1e6)
    assert np.abs(log_se3(res.T_cam_world @ inverse(T_TRUE)))[:3].max() > 1e-3


def test_covariance_matches_monte_carlo():
    """Gaussian pixel noise sigma_j = 0.5 * 2^level plus 30 % gross outliers: the reported covariance (camera-frame
    twist) matches the Monte-Carlo scatter of the estimates within a factor 1.5 per axis (variances)."""
    rng = np.random.default_rng(2)
    n = 250
    p_world, uv_true = _scene(n, rng, T_TRUE)
    levels = rng.integers(0, 3, n)
    s = level_sigma_px(levels)
    bad = rng.random(n) < 0.3
    errs, covs = [], []
    for _ in range(300):
        uv = uv_true + rng.normal(0.0, 0.5, (n, 2)) * s[:, None]
        uv[bad] += rng.uniform(20.0, 60.0, (bad.sum(), 2)) * rng.choice([-1.0, 1.0], (bad.sum(), 2))
        r = estimate_pose(T_TRUE, p_world, uv, FOV, s, iterations=10)
        errs.append(log_se3(r.T_cam_world @ inverse(T_TRUE)))
        covs.append(r.covariance)
    C_mc = np.cov(np.array(errs).T)
    C = np.mean(covs, axis=0)
    ratio = np.diag(C) / np.diag(C_mc)
    assert np.all((ratio > 1 / 1.5) & (ratio < 1.5)), ratio
    # The correlation structure too (the largest off-diagonal correlations agree roughly).
    corr = lambda M: M / np.sqrt(np.outer(np.diag(M), np.diag(M)))  # noqa: E731
    assert np.abs(corr(C) - corr(C_mc)).max() < 0.2


def test_rotation_only_keeps_the_centre():
    rng = np.random.default_rng(3)
    p_world, uv = _scene(150, rng, T_TRUE)
    R_err = exp_se3([0.0, 0.0, 0.0, 0.02, -0.03, 0.01])
    T0 = R_err @ T_TRUE
    res = estimate_rotation(T0, p_world, uv, FOV)
    assert np.abs(log_se3(res.T_cam_world @ inverse(T_TRUE))).max() < 1e-8
    # The camera centre never moved.
    c = lambda T: -T[:3, :3].T @ T[:3, 3]  # noqa: E731
    np.testing.assert_allclose(c(res.T_cam_world), c(T0), atol=1e-12)
    assert np.all(res.covariance[:3, :] == 0.0) and np.all(np.diag(res.covariance)[3:] > 0)


def test_helpers():
    assert level_sigma_px([0, 1, 3]).tolist() == [1.0, 2.0, 8.0]
    w = tukey_weights(np.array([0.0, 1.0, 4.0, 5.0, np.nan]), 1.0)
    assert w[0] == 1.0 and 0 < w[2] < w[1] < 1 and w[3] == 0.0 and w[4] == 0.0
    rng = np.random.default_rng(4)
    e = rng.normal(0.0, 0.7, (20000, 2))
    assert robust_sigma(np.hypot(e[:, 0], e[:, 1])) == pytest.approx(0.7, rel=0.03)
    assert robust_sigma(np.zeros(10), min_sigma=0.05) == 0.05
    with pytest.raises(ValueError):
        estimate_pose(np.eye(4), np.zeros((3, 3)), np.zeros((2, 2)), FOV)


@pytest.mark.parametrize("rotation_only", [False, True])
def test_fused_fov_linearisation_matches_the_generic_path(rotation_only):
    """`_linearise`'s fused FOV path == camera.project_jacobian + the chain rule (incl. the axis and behind rows)."""
    from services.vision import pose as pose_mod

    rng = np.random.default_rng(3)
    p = np.c_[rng.uniform(-2, 2, (300, 2)), rng.uniform(1.0, 5.0, 300)]
    p[:3, 2] = -1.0  # behind the camera
    p[3] = [1e-5, 0.0, 2.0]  # the lens series branch
    T = exp_se3([0.01, 0.02, -0.03, 0.01, 0.02, 0.0])
    uv = rng.normal(300.0, 50.0, (300, 2))
    inv_s = 1.0 / np.power(2.0, rng.integers(0, 4, 300))
    e, _, r, J = pose_mod._linearise(T, p, uv, FOV, inv_s, rotation_only)
    pc, Jp, e2, _, r2 = pose_mod._residuals(T, p, uv, FOV, inv_s)
    J2 = pose_mod._jacobian(Jp, pc, inv_s, rotation_only)
    ok = np.isfinite(r2)
    assert np.array_equal(np.isfinite(r), ok) and not ok[:3].any()
    np.testing.assert_allclose(e[ok], e2[ok], atol=1e-9)
    np.testing.assert_allclose(J[ok], J2[ok], atol=1e-12 * np.abs(J2[ok]).max())


def test_ptam_relinearisation_reaches_the_same_pose():
    """Re-linearising at iterations 1, 5, 10 only (the tracker's setting) ends within micrometres of re-linearising
    every iteration, with exact final residuals, the same inliers and the same covariance."""
    rng = np.random.default_rng(4)
    T_true = exp_se3([0.05, -0.02, 0.1, 0.01, -0.02, 0.03])
    p_world, uv = _scene(250, rng, T_true)
    uv = uv + rng.normal(0.0, 0.5, uv.shape)
    uv[:40] += rng.uniform(-30, 30, (40, 2))  # gross outliers
    T0 = exp_se3([0.01, 0.01, -0.01, 0.005, 0.0, -0.005]) @ T_true
    full = estimate_pose(T0, p_world, uv, FOV, iterations=10, tol=1e-6)
    ptam = estimate_pose(T0, p_world, uv, FOV, iterations=10, tol=1e-6, relinearise_at=(1, 5, 10))
    assert np.linalg.norm(log_se3(ptam.T_cam_world @ inverse(full.T_cam_world))) < 1e-5
    assert np.array_equal(ptam.inliers, full.inliers)
    np.testing.assert_allclose(ptam.covariance, full.covariance, rtol=1e-3)
    uv_hat = FOV.project(p_world @ ptam.T_cam_world[:3, :3].T + ptam.T_cam_world[:3, 3])
    np.testing.assert_allclose(ptam.residuals_px, uv - uv_hat, atol=1e-9)


def test_fast_median_and_exp_se3_are_bit_identical_to_their_references():
    """The solver's shortcuts keep its numbers exactly: `pose.median` is np.median (odd and even sizes, ties), and
    `exp_se3` is `exp_so3(phi)` with `_left_jacobian(phi) @ rho` (both branches: |phi|^2 below and above 1e-12)."""
    from services.vision import se3
    from services.vision.pose import median

    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 250, 251):
        x = rng.normal(size=n)
        assert median(x) == float(np.median(x))
        xr = np.round(x, 1)  # repeated values
        assert median(xr) == float(np.median(xr))
    for scale in (1e-9, 1e-7, 1e-3, 1.0, 3.0):
        for xi in rng.normal(size=(200, 6)) * scale:
            T = np.eye(4)
            T[:3, :3] = se3.exp_so3(xi[3:])
            T[:3, 3] = se3._left_jacobian(xi[3:]) @ xi[:3]
            assert np.array_equal(exp_se3(xi), T)
