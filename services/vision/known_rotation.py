"""Relative pose of two views whose relative rotation is nearly known (the navdata attitude between the init keyframes).

With the rotation R fixed, the epipolar constraint x2 . (t x R x1) = 0 is linear in the translation t: every
correspondence gives t . n = 0 with n = (R x1) x x2, and two correspondences fix t's direction (t = n_a x n_b). A
RANSAC over such 2-point hypotheses is far more stable at small parallax than the five-point essential matrix: a far
scene (gymnasium, ~10 m, a 20 cm move: ~1 deg of parallax) lets the five-point RANSAC lock on wrong solutions that
trade the translation for a small rotation (0.14-0.5 deg of parallax where the truth has ~1.5, 60-130 inliers of
~180). The rotation is then refined jointly with the translation by Gauss-Newton on the Sampson residuals plus the
rotation prior (`sigma_rad`, 1 sigma per axis): the images decide what they determine, the prior the rest.

Conventions as in init.py: normalised (undistorted) coordinates, x2 = R x1 + t, |t| = 1; t's sign is not decided here
(the caller's cheirality test picks it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.vision.se3 import exp_so3, log_so3

FloatArray = npt.NDArray[np.float64]


@dataclass
class KnownRotationPose:
    """The refined relative pose (|t| = 1, sign arbitrary), its inliers and the rotation's distance from the prior."""

    R: FloatArray
    t: FloatArray
    inliers: npt.NDArray[np.bool_]
    rotation_change_deg: float  # angle between R and the prior rotation


def sampson_batch(R: FloatArray, T: FloatArray, h1: FloatArray, h2: FloatArray) -> FloatArray:
    """Absolute Sampson distances (K, N) of homogeneous correspondences (N, 3) under E_k = [t_k]x R, t_k = T[k]."""
    r1 = h1 @ R.T  # R x1
    Ex1 = np.cross(T[:, None, :], r1[None, :, :])  # t x R x1
    tx2 = np.cross(T[:, None, :], h2[None, :, :])  # E^T x2 = -R^T (t x x2)
    Etx2 = -tx2 @ R  # (K, N, 3): rows R^T applied
    num = np.abs(np.sum(h2[None] * Ex1, axis=2))
    den = np.sqrt(Ex1[..., 0] ** 2 + Ex1[..., 1] ** 2 + Etx2[..., 0] ** 2 + Etx2[..., 1] ** 2)
    out: FloatArray = num / np.maximum(den, 1e-300)
    return out


def _signed_sampson(R: FloatArray, t: FloatArray, h1: FloatArray, h2: FloatArray) -> FloatArray:
    r1 = h1 @ R.T
    Ex1 = np.cross(t, r1)
    Etx2 = -np.cross(t, h2) @ R
    den = np.sqrt(Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2)
    out: FloatArray = np.sum(h2 * Ex1, axis=1) / np.maximum(den, 1e-300)
    return out


def _basis(t: FloatArray) -> tuple[FloatArray, FloatArray]:
    a = np.array([1.0, 0.0, 0.0]) if abs(t[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(t, a)
    b1 /= np.linalg.norm(b1)
    return b1, np.cross(t, b1)


def refine(
    R0: FloatArray,
    t0: FloatArray,
    R_prior: FloatArray,
    h1: FloatArray,
    h2: FloatArray,
    noise: float,
    sigma_rad: float,
    iterations: int = 8,
) -> tuple[FloatArray, FloatArray]:
    """Gauss-Newton on (rotation, translation direction): Sampson residuals / `noise` (normalised units) plus the
    rotation prior's log(R R_prior^T) / `sigma_rad`."""
    R, t = R0.copy(), t0 / float(np.linalg.norm(t0))
    eps = 1e-7
    for _ in range(iterations):
        b1, b2 = _basis(t)

        def resid(
            d: FloatArray, R: FloatArray = R, t: FloatArray = t, b1: FloatArray = b1, b2: FloatArray = b2
        ) -> FloatArray:
            Rd = exp_so3(d[:3]) @ R
            td = t + d[3] * b1 + d[4] * b2
            td = td / np.linalg.norm(td)
            rp = log_so3(Rd @ R_prior.T) / sigma_rad
            out: FloatArray = np.r_[_signed_sampson(Rd, td, h1, h2) / noise, rp]
            return out

        r0 = resid(np.zeros(5))
        J = np.empty((len(r0), 5))
        for k in range(5):
            d = np.zeros(5)
            d[k] = eps
            J[:, k] = (resid(d) - resid(-d)) / (2 * eps)
        try:
            step = -np.linalg.solve(J.T @ J + 1e-9 * np.eye(5), J.T @ r0)
        except np.linalg.LinAlgError:
            break
        R = exp_so3(step[:3]) @ R
        t = t + step[3] * b1 + step[4] * b2
        t = t / float(np.linalg.norm(t))
        if float(np.linalg.norm(step)) < 1e-9:
            break
    return R, t


def estimate(
    xy1: FloatArray,
    xy2: FloatArray,
    R_prior: FloatArray,
    threshold: float,
    sigma_rad: float,
    *,
    iterations: int = 500,
    seed: int = 0,
) -> KnownRotationPose | None:
    """2-point RANSAC for t with R = `R_prior` (inlier threshold widened by the flow a 2-sigma rotation error
    makes), then joint refinement and re-selection of the inliers at `threshold` (normalised units). None when
    fewer than 8 correspondences or no hypothesis."""
    n = len(xy1)
    if n < 8:
        return None
    h1, h2 = np.c_[xy1, np.ones(n)], np.c_[xy2, np.ones(n)]
    nrm = np.cross(h1 @ R_prior.T, h2)
    rng = np.random.default_rng(seed)
    a = rng.integers(0, n, iterations)
    b = rng.integers(0, n, iterations)
    T = np.cross(nrm[a], nrm[b])
    tn = np.linalg.norm(T, axis=1)
    keep = tn > 1e-12
    if not keep.any():
        return None
    T = T[keep] / tn[keep, None]
    wide = threshold + 2.0 * sigma_rad
    d = sampson_batch(R_prior, T, h1, h2)
    score = np.sum(np.where(d < wide, 1.0 - (d / wide) ** 2, 0.0), axis=1)  # MSAC-like
    t = T[int(np.argmax(score))]
    R = R_prior.copy()
    inl = sampson_batch(R, t[None], h1, h2)[0] < wide
    for k in range(3):
        if int(inl.sum()) < 8:
            return None
        R, t = refine(R, t, R_prior, h1[inl], h2[inl], threshold / 2.0, sigma_rad)
        inl = sampson_batch(R, t[None], h1, h2)[0] < (threshold if k else 0.5 * (threshold + wide))
    if int(inl.sum()) < 8:
        return None
    ang = math.degrees(float(np.linalg.norm(log_so3(R @ R_prior.T))))
    return KnownRotationPose(R, t, inl, ang)
