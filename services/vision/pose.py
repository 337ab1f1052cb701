"""Robust camera pose from 2-D/3-D correspondences: the tracker's pose update (the paper's equation 3, PTAM's
CalcPoseUpdate).

    mu' = argmin_mu  sum_j  Obj(|e_j| / sigma_j, sigma_T),   e_j = uv_j - CamProj(T_cam_world(mu) p_j)

solved by iteratively re-weighted Gauss-Newton (IRLS) on the left-multiplied twist xi = (rho [m], phi [rad]) of
`T_cam_world <- exp_se3(xi) @ T_cam_world` (se3.py), fully vectorised over the points:

- sigma_j = 2^level [px]: a patch found at pyramid level L measures its position with a level-L pixel's precision.
- Robust scale sigma_T: from the median of the normalised residual norms r_j = |e_j| / sigma_j. For an isotropic
  2-D Gaussian with per-axis sigma, |e| is Rayleigh with median sigma sqrt(2 ln 2) = 1.1774 sigma, so
  sigma_T = median(r) / 1.1774, floored at `min_sigma` (noise-free data would otherwise drive it to 0). It is
  re-estimated in the first `SIGMA_UPDATE_ITERATIONS` iterations, then held so that IRLS converges.
- Tukey biweight (Hampel et al.): w_j = (1 - (r_j / (c sigma_T))^2)^2 for r_j < c sigma_T, else 0, c = 4.685
  (95 % efficiency at the Gaussian). Outliers beyond c sigma_T get zero weight; `inliers` is w > 0 at the end.
- Jacobians analytic: d(uv)/d(p_cam) from `camera.project_jacobian` times d(p_cam)/d(xi) = [I, -hat(p_cam)].
- Covariance of xi: sigma^2 H^-1 with the final Hessian H = sum_j w_j J_j^T J_j / sigma_j^2 and sigma the robust
  scale of the final inliers alone. With sigma_T of all points (inflated by the outliers: ~1.25x at 30 % outliers)
  the covariance overstates the Monte-Carlo one by ~1.6x; the fixed-weight sandwich H^-1 (sum w^2 J^T J) H^-1
  understates it by ~0.8x (the Tukey weights depend on the data); sigma_inliers^2 H^-1 matches within ~10 %.
  A 6x6 over (rho, phi) in the *camera* frame; the tracker converts it to the world frame.

`estimate_pose` solves all six degrees of freedom; `estimate_rotation` only the rotation about the camera centre
(translation held), for the relocaliser and for a coarse stage with few points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.vision.map import Camera
from services.vision.se3 import exp_se3

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

TUKEY_C = 4.685  # Tukey biweight constant in units of the robust sigma (95 % Gaussian efficiency)
RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0))  # median of |e| / sigma for a 2-D isotropic Gaussian
DEFAULT_MIN_SIGMA = 0.02  # floor of the robust sigma, in units of sigma_j (level pixels)
# sigma_T is re-estimated in the first iterations only, then held: with a moving scale the weights keep changing and
# IRLS creeps (steps ~1e-5 for many iterations); with it held, the iteration converges in 1-2 more steps.
SIGMA_UPDATE_ITERATIONS = 4


@dataclass
class PoseResult:
    """Outcome of a robust pose estimate."""

    T_cam_world: FloatArray  # 4x4
    covariance: FloatArray  # 6x6 over the camera-frame twist (rho [m], phi [rad]); inf on the diagonal if singular
    inliers: BoolArray  # (N,) Tukey weight > 0 at the final pose
    sigma: float  # robust scale sigma_T of the normalised residuals (1.0: residuals as large as sigma_j)
    iterations: int
    converged: bool  # the last step was below the tolerance
    residuals_px: FloatArray  # (N, 2) uv - projection at the final pose [px] (NaN behind the camera)
    weights: FloatArray  # (N,) final Tukey weights


def level_sigma_px(levels: npt.ArrayLike) -> FloatArray:
    """Measurement sigma [level-0 px] of a patch found at pyramid level L: 2^L."""
    out: FloatArray = np.power(2.0, np.asarray(levels, dtype=np.float64))
    return out


def tukey_weights(r: FloatArray, sigma: float, c: float = TUKEY_C) -> FloatArray:
    """Tukey biweight w(r) = (1 - (r / (c sigma))^2)^2 inside c sigma, 0 outside (NaN -> 0)."""
    u = r * (1.0 / (c * sigma))
    with np.errstate(invalid="ignore"):
        w: FloatArray = np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)  # NaN compares False -> 0
    return w


def robust_sigma(r: FloatArray, min_sigma: float = DEFAULT_MIN_SIGMA) -> float:
    """sigma_T from normalised residual norms r (N,): median(r) / sqrt(2 ln 2), floored at min_sigma."""
    finite = r[np.isfinite(r)]
    if len(finite) == 0:
        return math.inf
    return max(float(np.median(finite)) / RAYLEIGH_MEDIAN, min_sigma)


def _jacobian(Jp: FloatArray, pc: FloatArray, inv_s: FloatArray, rotation_only: bool) -> FloatArray:
    """d(normalised residual)/d(xi) (N, 2, 6) or (N, 2, 3): de/dxi = -Jp [I, -hat(p)] / sigma = [-Jp, Jp hat(p)]
    / sigma, and a row a^T hat(p) is (a x p)^T."""
    Jp_s = Jp * inv_s[:, None, None]
    a0, a1, a2 = Jp_s[:, :, 0], Jp_s[:, :, 1], Jp_s[:, :, 2]
    p0, p1, p2 = pc[:, 0, None], pc[:, 1, None], pc[:, 2, None]
    J_rot = np.stack([a1 * p2 - a2 * p1, a2 * p0 - a0 * p2, a0 * p1 - a1 * p0], axis=2)
    if rotation_only:
        return J_rot
    J = np.empty((len(pc), 2, 6))
    J[:, :, :3] = -Jp_s
    J[:, :, 3:] = J_rot
    return J


def _residuals(
    T: FloatArray, p_world: FloatArray, uv: FloatArray, camera: Camera, inv_s: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """(pc, Jp, e [px], normalised e, r = |normalised e|) at pose T; NaN rows for points behind the camera."""
    pc = p_world @ T[:3, :3].T + T[:3, 3]
    uv_hat, Jp = camera.project_jacobian(pc)
    e = uv - uv_hat
    en = e * inv_s[:, None]
    r = np.hypot(en[:, 0], en[:, 1])
    return pc, Jp, e, en, r


def _normal_equations(J: FloatArray, en: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
    """H = sum w J^T J, g = sum w J^T e by one BLAS product on the sqrt(w)-scaled stacked rows."""
    ok = w > 0
    sw = np.sqrt(w[ok])
    dof = J.shape[2]
    Jw = (J[ok] * sw[:, None, None]).reshape(-1, dof)
    ew = (en[ok] * sw[:, None]).reshape(-1)
    H: FloatArray = Jw.T @ Jw
    g: FloatArray = Jw.T @ ew
    return H, g


def _solve(
    T_cam_world: FloatArray,
    p_world: FloatArray,
    uv: FloatArray,
    camera: Camera,
    sigma_px: FloatArray,
    iterations: int,
    rotation_only: bool,
    min_sigma: float,
    tol: float,
    tukey_c: float,
    fixed_sigma: float | None,
) -> PoseResult:
    T = np.asarray(T_cam_world, dtype=np.float64).copy()
    n = len(p_world)
    inv_s = 1.0 / sigma_px
    converged = False
    it = 0
    sig = math.inf
    for it in range(1, iterations + 1):
        pc, Jp, _, en, r = _residuals(T, p_world, uv, camera, inv_s)
        if fixed_sigma is not None:
            sig = fixed_sigma
        elif it <= SIGMA_UPDATE_ITERATIONS or not math.isfinite(sig):
            sig = robust_sigma(r, min_sigma)
        if not math.isfinite(sig):
            break
        w = tukey_weights(r, sig, tukey_c)
        if not np.any(w > 0):
            break
        H, g = _normal_equations(_jacobian(Jp, pc, inv_s, rotation_only), en, w)
        try:
            step = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            break
        xi = np.r_[np.zeros(3), step] if rotation_only else step
        T = exp_se3(xi) @ T
        if float(np.linalg.norm(step)) < tol:
            converged = True
            break
    # Final residuals, weights and Hessian at the returned pose.
    pc, Jp, e, en, r = _residuals(T, p_world, uv, camera, inv_s)
    sig = fixed_sigma if fixed_sigma is not None else robust_sigma(r, min_sigma)
    w = tukey_weights(r, sig, tukey_c) if math.isfinite(sig) else np.zeros(n)
    ok = w > 0
    cov = np.zeros((6, 6))
    np.fill_diagonal(cov, np.inf)
    if np.count_nonzero(ok) >= 3:
        # Residual scale of the inliers alone (the median over all points is inflated by the outliers).
        sig_in = sig if fixed_sigma is not None else robust_sigma(r[ok], min_sigma)
        H, _ = _normal_equations(_jacobian(Jp, pc, inv_s, False), en, w)
        sl = slice(3, 6) if rotation_only else slice(0, 6)
        Hb = H[sl, sl]
        if np.linalg.cond(Hb) < 1e12:
            block = sig_in * sig_in * np.linalg.inv(Hb)
            cov = np.zeros((6, 6))
            cov[sl, sl] = 0.5 * (block + block.T)
    return PoseResult(
        T_cam_world=T,
        covariance=cov,
        inliers=ok,
        sigma=float(sig),
        iterations=it,
        converged=converged,
        residuals_px=e,
        weights=w,
    )


def _prepare(
    p_world: npt.ArrayLike, uv: npt.ArrayLike, sigma_px: npt.ArrayLike | None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    P = np.asarray(p_world, dtype=np.float64).reshape(-1, 3)
    U = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if len(P) != len(U):
        raise ValueError(f"{len(P)} points but {len(U)} measurements")
    s = np.ones(len(P)) if sigma_px is None else np.broadcast_to(np.asarray(sigma_px, dtype=np.float64), (len(P),))
    if np.any(~(s > 0)):
        raise ValueError("measurement sigmas must be > 0 px")
    return P, U, np.asarray(s, dtype=np.float64)


def estimate_pose(
    T_cam_world: npt.ArrayLike,
    p_world: npt.ArrayLike,
    uv: npt.ArrayLike,
    camera: Camera,
    sigma_px: npt.ArrayLike | None = None,
    *,
    iterations: int = 10,
    min_sigma: float = DEFAULT_MIN_SIGMA,
    tol: float = 1e-10,
    tukey_c: float = TUKEY_C,
    fixed_sigma: float | None = None,
) -> PoseResult:
    """Robust 6-DoF pose from world points (N, 3) and their measured pixels (N, 2), starting at T_cam_world.

    sigma_px: per-measurement sigma [px] (e.g. `level_sigma_px(levels)`), default 1. fixed_sigma: use this robust
    scale instead of estimating it each iteration (in units of sigma_j)."""
    P, U, s = _prepare(p_world, uv, sigma_px)
    return _solve(
        np.asarray(T_cam_world, dtype=np.float64), P, U, camera, s, iterations, False, min_sigma, tol, tukey_c,
        fixed_sigma,
    )  # fmt: skip


def estimate_rotation(
    T_cam_world: npt.ArrayLike,
    p_world: npt.ArrayLike,
    uv: npt.ArrayLike,
    camera: Camera,
    sigma_px: npt.ArrayLike | None = None,
    *,
    iterations: int = 10,
    min_sigma: float = DEFAULT_MIN_SIGMA,
    tol: float = 1e-10,
    tukey_c: float = TUKEY_C,
    fixed_sigma: float | None = None,
) -> PoseResult:
    """As `estimate_pose`, but only the rotation about the camera centre is estimated (the centre stays); the
    covariance has the rotation block only (translation rows/columns 0)."""
    P, U, s = _prepare(p_world, uv, sigma_px)
    return _solve(
        np.asarray(T_cam_world, dtype=np.float64), P, U, camera, s, iterations, True, min_sigma, tol, tukey_c,
        fixed_sigma,
    )  # fmt: skip
