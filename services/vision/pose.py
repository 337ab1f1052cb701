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
- Jacobians analytic: d(uv)/d(p_cam) from `camera.project_jacobian` times d(p_cam)/d(xi) = [I, -hat(p_cam)]
  (for the FOV camera one fused column-wise evaluation of projection, lens Jacobian and chain rule, `_linearise`).
- Optionally (`relinearise_at`, the tracker's choice) only some iterations re-project and re-linearise, the others
  move the residuals linearly with the last step (PTAM's tracker: its ten iterations serve the M-estimator's
  weights, not the linearisation). The final residuals, weights and covariance are always exact.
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
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.vision.camera import FovCamera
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
    # NaN compares False -> 0; no operation here raises "invalid" on NaN or inf (so no np.errstate, whose context
    # manager costs more than the arithmetic on a few hundred points).
    w: FloatArray = np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)
    return w


def median(x: FloatArray) -> float:
    """`np.median` of a 1-D float64 array without NaN, the same number (the middle value, or the mean of the two
    middle ones as (a + b) / 2), by one partition: np.median's wrapper costs ~8x the partition on a few hundred
    values, and the pose solver takes up to six medians per call."""
    n = len(x)
    h = n // 2
    if n % 2:
        return float(np.partition(x, h)[h])
    part = np.partition(x, (h - 1, h))
    return (float(part[h - 1]) + float(part[h])) / 2.0


def robust_sigma(r: FloatArray, min_sigma: float = DEFAULT_MIN_SIGMA) -> float:
    """sigma_T from normalised residual norms r (N,): median(r) / sqrt(2 ln 2), floored at min_sigma."""
    finite = r[np.isfinite(r)]
    if len(finite) == 0:
        return math.inf
    return max(median(finite) / RAYLEIGH_MEDIAN, min_sigma)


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


def _linearise(
    T: FloatArray, p_world: FloatArray, uv: FloatArray, camera: Camera, inv_s: FloatArray, rotation_only: bool
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """(e [px] (N, 2), normalised e (N, 2), r = |normalised e| (N,), d(normalised e)/d(xi) (N, 2, 6 or 3)) at pose T.

    The FOV camera (the AR.Drone's) takes a fused path: projection, lens Jacobian and the chain rule as column
    arithmetic on (N,) arrays (about 4x fewer numpy calls than `_residuals` + `_jacobian`, the same numbers to
    rounding); other lens models go through `camera.project_jacobian`. Rows of points behind the camera are NaN."""
    if not isinstance(camera, FovCamera):
        pc, Jp, e, en, r = _residuals(T, p_world, uv, camera, inv_s)
        return e, en, r, _jacobian(Jp, pc, inv_s, rotation_only)
    pc = p_world @ T[:3, :3].T + T[:3, 3]
    X, Y, Z = pc[:, 0], pc[:, 1], pc[:, 2]
    in_front = Z > 0.0
    iz = 1.0 / np.where(in_front, Z, 1.0)
    x, y = X * iz, Y * iz
    r2 = x * x + y * y
    if camera.omega == 0.0:
        g = np.ones_like(r2)
        h = np.zeros_like(r2)
    else:
        k, om = 2.0 * math.tan(camera.omega / 2.0), camera.omega
        ru = np.sqrt(r2)
        small = ru < 1e-3
        safe = np.where(small, 1.0, ru)
        g = np.arctan(safe * k) / (om * safe)
        h = (k / (om * (1.0 + (k * safe) ** 2)) - g) / (safe * safe)
        if small.any():
            s2 = (k * ru[small]) ** 2
            g[small] = (k / om) * (1.0 - s2 / 3.0 + s2 * s2 / 5.0)
            h[small] = (k / om) * k * k * (-2.0 / 3.0 + 0.8 * s2 - (6.0 / 7.0) * s2 * s2)
    e = np.empty((len(pc), 2))
    e[:, 0] = uv[:, 0] - (camera.cx + camera.fx * g * x)
    e[:, 1] = uv[:, 1] - (camera.cy + camera.fy * g * y)
    e[~in_front] = np.nan
    en = e * inv_s[:, None]
    r = np.hypot(en[:, 0], en[:, 1])
    # d(u, v)/d(X, Y, Z) = diag(f) (g I + h x x^T) [[1, 0, -x], [0, 1, -y]] / Z, then / sigma.
    hxy = h * x * y
    fu = camera.fx * iz * inv_s
    fv = camera.fy * iz * inv_s
    u0, u1 = fu * (g + h * x * x), fu * hxy
    v0, v1 = fv * hxy, fv * (g + h * y * y)
    u2 = -(u0 * x + u1 * y)
    v2 = -(v0 * x + v1 * y)
    dof = 3 if rotation_only else 6
    J = np.empty((len(pc), 2, dof))
    o = 0 if rotation_only else 3
    if not rotation_only:
        J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = -u0, -u1, -u2
        J[:, 1, 0], J[:, 1, 1], J[:, 1, 2] = -v0, -v1, -v2
    # Rows a^T hat(p) = (a x p)^T.
    J[:, 0, o] = u1 * Z - u2 * Y
    J[:, 0, o + 1] = u2 * X - u0 * Z
    J[:, 0, o + 2] = u0 * Y - u1 * X
    J[:, 1, o] = v1 * Z - v2 * Y
    J[:, 1, o + 1] = v2 * X - v0 * Z
    J[:, 1, o + 2] = v0 * Y - v1 * X
    return e, en, r, J


def _normal_equations(
    J: FloatArray, en: FloatArray, w: FloatArray, ok: BoolArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """H = sum w J^T J, g = sum w J^T e by one BLAS product on the sqrt(w)-scaled stacked rows (ok: w > 0 if the
    caller has it)."""
    if ok is None:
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
    relinearise_at: Collection[int] | None = None,
) -> PoseResult:
    T = np.asarray(T_cam_world, dtype=np.float64).copy()
    n = len(p_world)
    inv_s = 1.0 / sigma_px
    converged = False
    it = 0
    sig = math.inf
    relinearise = True
    step: FloatArray = np.zeros(3 if rotation_only else 6)
    en = r = J = np.zeros(0)
    for it in range(1, iterations + 1):
        linear = not relinearise and relinearise_at is not None and it not in relinearise_at
        if linear:
            # PTAM: between re-linearisations the residuals follow the last step linearly (Jacobian held).
            en = en + np.einsum("nij,j->ni", J, step)
            r = np.hypot(en[:, 0], en[:, 1])
        else:
            _, en, r, J = _linearise(T, p_world, uv, camera, inv_s, rotation_only)
        relinearise = False
        if fixed_sigma is not None:
            sig = fixed_sigma
        elif it <= SIGMA_UPDATE_ITERATIONS or not math.isfinite(sig):
            sig = robust_sigma(r, min_sigma)
        if not math.isfinite(sig):
            break
        w = tukey_weights(r, sig, tukey_c)
        ok = w > 0
        if not ok.any():
            break
        H, g = _normal_equations(J, en, w, ok)
        try:
            step = np.asarray(-np.linalg.solve(H, g), dtype=np.float64)
        except np.linalg.LinAlgError:
            break
        xi = np.r_[np.zeros(3), step] if rotation_only else step
        T = exp_se3(xi) @ T
        if math.sqrt(float(step @ step)) < tol:  # |step| (np.linalg.norm's own arithmetic)
            if linear:  # confirm on an exact linearisation before stopping
                relinearise = True
                continue
            converged = True
            break
    # Final residuals, weights and Hessian at the returned pose.
    e, en, r, J = _linearise(T, p_world, uv, camera, inv_s, False)
    sig = fixed_sigma if fixed_sigma is not None else robust_sigma(r, min_sigma)
    w = tukey_weights(r, sig, tukey_c) if math.isfinite(sig) else np.zeros(n)
    ok = w > 0
    cov = np.zeros((6, 6))
    np.fill_diagonal(cov, np.inf)
    if np.count_nonzero(ok) >= 3:
        # Residual scale of the inliers alone (the median over all points is inflated by the outliers).
        sig_in = sig if fixed_sigma is not None else robust_sigma(r[ok], min_sigma)
        H, _ = _normal_equations(J, en, w, ok)
        sl = slice(3, 6) if rotation_only else slice(0, 6)
        Hb = H[sl, sl]
        sv = np.linalg.svd(Hb, compute_uv=False)  # np.linalg.cond's 2-norm condition number, without its wrapper
        if sv[-1] > 0.0 and float(sv[0]) / float(sv[-1]) < 1e12:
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
    relinearise_at: Collection[int] | None = None,
) -> PoseResult:
    """Robust 6-DoF pose from world points (N, 3) and their measured pixels (N, 2), starting at T_cam_world.

    sigma_px: per-measurement sigma [px] (e.g. `level_sigma_px(levels)`), default 1. fixed_sigma: use this robust
    scale instead of estimating it each iteration (in units of sigma_j). relinearise_at: 1-based iterations that
    re-project and re-linearise (None: every one); the others update the residuals linearly from the last step with
    the Jacobian held, as PTAM's tracker does (it re-linearises at its iterations 0, 4 and 9: the many iterations are
    for the M-estimator's weights, not for linearisation). A step below `tol` on a linear iteration is confirmed by
    a re-linearised one; the returned residuals, weights and covariance are always exact at the returned pose."""
    P, U, s = _prepare(p_world, uv, sigma_px)
    return _solve(
        np.asarray(T_cam_world, dtype=np.float64), P, U, camera, s, iterations, False, min_sigma, tol, tukey_c,
        fixed_sigma, relinearise_at,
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
