"""The visual position noise matched to the innovations: an adaptive scale α ≥ 1 on the tracker's covariance.

Role: pure functions over immutable data, called by the filter (ekf.py `process_vision`) once per pose while vision
tracks; the scale and the recent terms live in the filter's `Logic` (so a rewind restores them and a replay gives the
same numbers). No clock, no bus.

Why: the tracker's covariance σ²H⁻¹ (services/vision/pose.py) counts only the pixel noise of the frame's own
matches. In a far, texture-poor scene that is not the whole error: on recorded gymnasium holds (~20 m, matches at
pyramid levels 2 and 0) the pose against truth had a position NEES of 11 and 48 (3 if honest: σ 2–4× too small),
and fusion gated 26–37 % of the poses — mostly real ones: the gated poses were 43 mm off truth against the filter's
20 mm. In the college room the raw NEES is 7.5–10, but there the 2 mm floor (`vision_position_sigma_min_m`) covers
it, and α stays 1.

How (innovation-based adaptive estimation, covariance matching: Mehra 1970; Mohamed & Schwarz 1999): the position
block of the visual R is multiplied by α, the value at which the recent poses' horizontal NIS

    r_i(α) = y_iᵀ (A_i + α·B_i)⁻¹ y_i,   A_i = (H P Hᵀ)_xy (the prediction),  B_i = R_xy (reported, floored)

has its q-quantile (`vision_noise_quantile`) at χ²(2)'s, −2·ln(1 − q). Horizontal only: that is what the hold
needs, and the vertical innovations of a landing (a model transient, not vision noise) drove a 3-D version to α 100
within 2 s of touching down. A quantile, not the mean: a few gross outliers (those the gate is there for) do not
move it. q = 0.9 rather than the median because the tracker's errors are heavy-tailed
(gymnasium seed 0: |e| 50 % 21 mm, 99 % 72–209 mm): replayed through this filter the 0.5 / 0.75 / 0.9 quantiles gave
18.5 / 17.9 / 16.1 mm RMS estimate error there (7.4 / 7.2 / 7.3 on seed 3, college room 3.4 for all) with the 3-D
statistic, 15.7 (seed 0), 7.1 (seed 3), 2.6 (college room seed 1, α 1 throughout) with this one. Each pose keeps four
numbers — with B = L·Lᵀ and L⁻¹·A·L⁻ᵀ = Q·Λ·Qᵀ, u = Qᵀ·L⁻¹·y gives r(α) = Σ_j u_j² / (λ_j + α) — so α is found by
bisection on log α over the whole window at once. r_i is decreasing in α, hence so is the quantile.
"""

from __future__ import annotations

import math
from typing import Final, NamedTuple

import numpy as np

from services.fusion.model import Array

BISECTION_STEPS: Final = 16  # log α to 2⁻¹⁶ of its range (α within 0.01 % for α_max 100): far below the scatter

NisTerm = tuple[float, float, float, float]  # u0², u1², λ0, λ1 (see module docstring)


class Innovation(NamedTuple):
    """One pose's horizontal innovation: sample time [ns], y (2,) [m], A = its prediction covariance and B = its
    reported noise at α = 1 (2x2, m²)."""

    t_ns: int
    y: Array
    A: Array
    B: Array


def nis_term(y_xy: Array, A: Array, B: Array) -> NisTerm | None:
    """The four numbers of one pose: horizontal innovation y_xy (2,), prediction covariance A and noise B (2x2, B at
    α = 1). None if B is not positive definite or a value is not finite (nothing to learn from this pose)."""
    try:
        L = np.linalg.cholesky(B)
    except np.linalg.LinAlgError:
        return None
    Li = np.linalg.inv(L)
    M = Li @ A @ Li.T
    lam, Q = np.linalg.eigh(0.5 * (M + M.T))
    u = Q.T @ (Li @ y_xy)
    lam = np.maximum(lam, 0.0)  # A is a covariance: rounding only
    out = (*(float(v) for v in u * u), *(float(v) for v in lam))
    return out if all(math.isfinite(v) for v in out) else None  # type: ignore[return-value]


def difference_term(prev: Innovation, now: Innovation) -> NisTerm | None:
    """The term of the difference of two consecutive innovations, d = y_k − y_(k−1): a consistent filter's
    innovations are white, so cov d = S_k + S_(k−1), i.e. A = A_k + A_(k−1) and B = B_k + B_(k−1). A model error
    that changes slowly against the frame interval (a gust, a wind the model has not learnt yet) is nearly the same
    in both and cancels, so it is not read as visual noise; the visual noise (lag-1 autocorrelation 0.1–0.2 on
    recorded holds) mostly does not."""
    return nis_term(now.y - prev.y, now.A + prev.A, now.B + prev.B)


def chi2_2_quantile(q: float) -> float:
    """The q-quantile of χ²(2), 0 < q < 1: F(x) = 1 − e^(−x/2), so −2·ln(1 − q)."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"quantile {q} must lie strictly between 0 and 1")
    return -2.0 * math.log1p(-q)


def nis(terms: Array, alpha: float) -> Array:
    """(n,) horizontal NIS of each term at noise scale α: Σ_j u_j² / (λ_j + α)."""
    out: Array = np.sum(terms[:, :2] / (terms[:, 2:] + alpha), axis=1)
    return out


def matched_scale(terms: Array, scale_max: float, q: float = 0.5) -> float:
    """The α in [1, scale_max] at which the q-quantile of the NIS of `terms` (n, 4) is χ²(2)'s: 1 when the reported
    noise already explains the innovations, scale_max when even that does not."""
    target = chi2_2_quantile(q)
    k = min(len(terms) - 1, int(q * len(terms)))  # the order statistic taken as the q-quantile

    def at(alpha: float) -> float:
        return float(np.partition(nis(terms, alpha), k)[k])

    if at(1.0) <= target:
        return 1.0
    if at(scale_max) >= target:
        return scale_max
    lo, hi = 0.0, math.log(scale_max)
    for _ in range(BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        if at(math.exp(mid)) > target:
            lo = mid
        else:
            hi = mid
    return math.exp(0.5 * (lo + hi))


def update(
    window: tuple[NisTerm, ...],
    term: NisTerm | None,
    alpha: float,
    length: int,
    min_terms: int,
    scale_max: float,
    q: float = 0.5,
) -> tuple[tuple[NisTerm, ...], float]:
    """One pose: the window with `term` appended (at most `length`, oldest dropped) and the scale α for the next
    poses (kept as it is until the window holds `min_terms`)."""
    if term is None:
        return window, alpha
    window = (*window[-(length - 1) :], term) if length > 1 else (term,)
    if len(window) < min_terms:
        return window, alpha
    return window, matched_scale(np.array(window), scale_max, q)


def scale_position(R: Array, alpha: float) -> Array:
    """R (6x6 over x, y, z, roll, pitch, yaw) with its position block × α, the position–attitude blocks × √α (the
    correlations kept; positive definite as R is)."""
    if alpha == 1.0:
        return R
    d = np.array([math.sqrt(alpha)] * 3 + [1.0] * 3)
    out: Array = R * np.outer(d, d)
    return out
