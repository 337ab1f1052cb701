"""Image pyramid and FAST corners for the vision service (PTAM's four-level pyramid).

Levels halve the resolution by exact 2x2 box averaging (PTAM's `halfSample`), so with the pixel-centre convention
(integer coordinates are pixel centres, see camera.py) a level-L pixel (u_L, v_L) sits at level-0
u_0 = 2^L (u_L + 0.5) - 0.5. Corners come from OpenCV's FAST-9 (PTAM uses FAST-10; FAST-9 is OpenCV's best-tested
variant), with non-maximum suppression, optionally thinned to the best Shi-Tomasi scores on a grid so they cover the
image instead of clustering on the strongest texture.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]

DEFAULT_LEVELS = 4
# PTAM's per-level FAST thresholds ([grey levels]): 10 at every level with the bar for keyframe candidates set by
# the Shi-Tomasi score; OpenCV's FAST-9 responds more, so start a little higher.
DEFAULT_FAST_THRESHOLD = 12


def half_sample(image: Image) -> Image:
    """2x2 box average (odd trailing row/column dropped)."""
    h, w = image.shape[0] // 2 * 2, image.shape[1] // 2 * 2
    out = cv2.resize(image[:h, :w], (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    return np.asarray(out, dtype=np.uint8)


def build_pyramid(image: Image, levels: int = DEFAULT_LEVELS) -> list[Image]:
    """[level 0 (the image), level 1 (half size), ...]; `image` must be 2-D uint8."""
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"expected a 2-D uint8 grey image, got {image.dtype} {image.shape}")
    if not 1 <= levels <= 6:
        raise ValueError(f"pyramid levels {levels} must be in [1, 6]")
    pyr = [np.ascontiguousarray(image)]
    for _ in range(levels - 1):
        pyr.append(half_sample(pyr[-1]))
    return pyr


def level_to_zero(uv: npt.ArrayLike, level: int) -> FloatArray:
    """Level-L pixel coordinates -> level-0 pixel coordinates (pixel-centre convention)."""
    s = float(1 << level)
    out: FloatArray = (np.asarray(uv, dtype=np.float64) + 0.5) * s - 0.5
    return out


def zero_to_level(uv: npt.ArrayLike, level: int) -> FloatArray:
    """Level-0 pixel coordinates -> level-L pixel coordinates."""
    s = float(1 << level)
    out: FloatArray = (np.asarray(uv, dtype=np.float64) + 0.5) / s - 0.5
    return out


@dataclass(frozen=True)
class Corners:
    """FAST corners of one pyramid level: positions in that level's pixels and their Shi-Tomasi scores."""

    uv: FloatArray  # (N, 2) [level px]
    score: FloatArray  # (N,) Shi-Tomasi minimum eigenvalue


def shi_tomasi(image: Image, uv: npt.ArrayLike, half: int = 3) -> FloatArray:
    """Shi-Tomasi score (smaller eigenvalue of the structure tensor over a (2 half + 1)^2 window) at integer pixels."""
    pts = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return np.zeros(0)
    eig = cv2.cornerMinEigenVal(image, 2 * half + 1, ksize=3)
    x = np.clip(np.rint(pts[:, 0]).astype(np.int64), 0, image.shape[1] - 1)
    y = np.clip(np.rint(pts[:, 1]).astype(np.int64), 0, image.shape[0] - 1)
    out: FloatArray = eig[y, x].astype(np.float64)
    return out


def detect_fast(
    image: Image,
    threshold: int = DEFAULT_FAST_THRESHOLD,
    *,
    nonmax: bool = True,
    border_px: int = 8,
    max_corners: int | None = None,
    grid_px: int = 32,
) -> Corners:
    """FAST-9 corners at least `border_px` from the edge. With `max_corners`, keep the best Shi-Tomasi scores, spread
    over a grid of `grid_px` cells (an equal share per cell first, the rest by score)."""
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"expected a 2-D uint8 grey image, got {image.dtype} {image.shape}")
    det = cv2.FastFeatureDetector_create(  # type: ignore[attr-defined]
        int(threshold), bool(nonmax), cv2.FAST_FEATURE_DETECTOR_TYPE_9_16
    )
    kps = det.detect(image, None)
    h, w = image.shape
    uv = np.array([kp.pt for kp in kps], dtype=np.float64).reshape(-1, 2)
    keep = (uv[:, 0] >= border_px) & (uv[:, 0] < w - border_px) & (uv[:, 1] >= border_px) & (uv[:, 1] < h - border_px)
    uv = uv[keep]
    score = shi_tomasi(image, uv)
    if max_corners is not None and len(uv) > max_corners:
        idx = _grid_select(uv, score, max_corners, grid_px, w, h)
        uv, score = uv[idx], score[idx]
    return Corners(uv=uv, score=score)


def _grid_select(uv: FloatArray, score: FloatArray, n: int, grid_px: int, w: int, h: int) -> npt.NDArray[np.int64]:
    cols = max(1, (w + grid_px - 1) // grid_px)
    cell = (uv[:, 1] // grid_px).astype(np.int64) * cols + (uv[:, 0] // grid_px).astype(np.int64)
    order = np.lexsort((-score, cell))  # by cell, best first within a cell
    cell_sorted = cell[order]
    starts = np.r_[0, np.flatnonzero(np.diff(cell_sorted)) + 1]
    rank = np.arange(len(order)) - np.repeat(starts, np.diff(np.r_[starts, len(order)]))
    n_cells = len(starts)
    per_cell = max(1, n // max(1, n_cells))
    first = order[rank < per_cell]
    if len(first) >= n:
        return np.asarray(first[np.argsort(-score[first])[:n]], dtype=np.int64)
    rest = order[rank >= per_cell]
    rest = rest[np.argsort(-score[rest])[: n - len(first)]]
    return np.asarray(np.concatenate([first, rest]), dtype=np.int64)


def scene_fast_threshold(
    level0: Image, threshold: int, poor_threshold: int, poor_below: int, border_px: int = 8
) -> int:
    """The FAST threshold for a view: `threshold`, or `poor_threshold` when fewer than `poor_below` corners pass it
    on level 0 (a texture-poor scene). Tracker frames and keyframes use the same rule, so a map made in a poor scene
    consists of corners the tracker detects again."""
    if poor_threshold >= threshold or poor_below <= 0:
        return threshold
    det = cv2.FastFeatureDetector_create(  # type: ignore[attr-defined]
        int(threshold), True, cv2.FAST_FEATURE_DETECTOR_TYPE_9_16
    )
    h, w = level0.shape
    n = sum(
        1
        for kp in det.detect(level0, None)
        if border_px <= kp.pt[0] < w - border_px and border_px <= kp.pt[1] < h - border_px
    )
    return threshold if n >= poor_below else poor_threshold
