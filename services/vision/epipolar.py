"""Two-view geometry and patch matching for the mapper: triangulation, epipolar search, warped patch search.

- `triangulate`: linear (DLT) triangulation of rays given as undistorted normalised coordinates in two posed cameras,
  with `parallax_deg` (the angle between the two viewing rays at the point).
- `epipolar_search`: PTAM's AddPointEpipolar, one corner (the reference of the batched version). A FAST corner of a
  new keyframe at pyramid level L defines a ray; its points between a minimum and maximum depth project into another
  keyframe along the epipolar curve (a curve, not a line, through a distorting lens: it is sampled densely, uniformly
  in inverse depth). The target's level-L FAST corners within `epipolar_line_px` of that curve are compared by
  zero-mean SSD of 8x8 patches; the best is accepted below an absolute bound and only if clearly better than the best
  candidate elsewhere on the curve (ambiguity test, e.g. repeated texture), refined to sub-pixel accuracy
  (Lucas-Kanade on the zero-mean patch), triangulated and checked (cheirality, parallax, reprojection in both views).
- `epipolar_search_batch`: the same search for all the corners of one level at once, each stage vectorised (what the
  mapper runs: ~10x faster on college-room keyframes, the same matches to < 0.01 px; tests/unit/test_vision_mapper.py
  checks the two agree, `dronestab bench vision` times both on its frames).
- Re-finding existing map points (warped patches) is `services.vision.patch.find_points`, shared with the tracker.

Conventions: pixel-centre coordinates (camera.py); level-0 pixels unless a name says `_level`; patches are 8x8 samples
centred on the (sub-pixel) feature position, bilinearly interpolated (`cv2.getRectSubPix`), so integer and sub-pixel
positions use the same convention (the epipolar search compares corner with corner, so only consistency matters;
patch.py's tracker templates use integer offsets -4..3, equally centred on the point).
ZMSSD = sum over the 64 pixels of ((a - mean a) - (b - mean b))^2 [grey^2] (patch.zmssd).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from services.vision.features import level_to_zero, zero_to_level
from services.vision.map import Camera, Keyframe
from services.vision.patch import zmssd
from services.vision.se3 import inverse, transform

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]

PATCH = 8  # patch side [level px]


# --- geometry -------------------------------------------------------------------------------------------------------


def triangulate(
    T_world_a: npt.ArrayLike, xy_a: npt.ArrayLike, T_world_b: npt.ArrayLike, xy_b: npt.ArrayLike
) -> FloatArray:
    """DLT triangulation: (N, 2) normalised coordinates in cameras a and b (poses T_world_cam) -> (N, 3) world points
    (NaN rows where degenerate)."""
    a = np.asarray(xy_a, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(xy_b, dtype=np.float64).reshape(-1, 2)
    Pa = inverse(T_world_a)[:3, :]
    Pb = inverse(T_world_b)[:3, :]
    A = np.empty((len(a), 4, 4))
    A[:, 0] = a[:, 0:1] * Pa[2] - Pa[0]
    A[:, 1] = a[:, 1:2] * Pa[2] - Pa[1]
    A[:, 2] = b[:, 0:1] * Pb[2] - Pb[0]
    A[:, 3] = b[:, 1:2] * Pb[2] - Pb[1]
    out = np.full((len(a), 3), np.nan)
    ok = np.all(np.isfinite(A.reshape(len(a), -1)), axis=1)
    if ok.any():
        _, _, vt = np.linalg.svd(A[ok])
        h = vt[:, -1, :]
        w = h[:, 3]
        good = np.abs(w) > 1e-12
        p = np.full((len(h), 3), np.nan)
        p[good] = h[good, :3] / w[good, None]
        out[ok] = p
    return out


def parallax_deg(p_world: npt.ArrayLike, centre_a: npt.ArrayLike, centre_b: npt.ArrayLike) -> FloatArray:
    """Angle [deg] between the rays from two camera centres to each point."""
    p = np.asarray(p_world, dtype=np.float64).reshape(-1, 3)
    ra = p - np.asarray(centre_a, dtype=np.float64)
    rb = p - np.asarray(centre_b, dtype=np.float64)
    c = np.sum(ra * rb, axis=1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1) + 1e-300)
    out: FloatArray = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    return out


def reprojection_px(
    kf_T_world_cam: npt.ArrayLike, camera: Camera, p_world: npt.ArrayLike, uv: npt.ArrayLike
) -> FloatArray:
    """Pixel distance between the projections of world points and measured level-0 pixels (inf behind the camera)."""
    p_cam = transform(inverse(kf_T_world_cam), p_world)
    proj = camera.project(p_cam)
    e = np.linalg.norm(proj - np.asarray(uv, dtype=np.float64).reshape(-1, 2), axis=1)
    out: FloatArray = np.where((p_cam[:, 2] > 0) & np.isfinite(e), e, np.inf)
    return out


# --- patches --------------------------------------------------------------------------------------------------------


def get_patch(image: Image, uv_level: npt.ArrayLike, size: int = PATCH) -> npt.NDArray[np.float32]:
    """size x size float32 patch centred on a level pixel position (bilinear)."""
    u, v = (float(x) for x in np.asarray(uv_level, dtype=np.float64).reshape(2))
    out = cv2.getRectSubPix(image, (size, size), (u, v), patchType=cv2.CV_32F)
    return np.asarray(out, dtype=np.float32)


def patch_inside(image: Image, uv_level: npt.ArrayLike, margin: float = PATCH / 2 + 2) -> bool:
    u, v = np.asarray(uv_level, dtype=np.float64).reshape(2)
    h, w = image.shape
    return bool(margin <= u < w - 1 - margin and margin <= v < h - 1 - margin)


def refine_subpixel(
    template: npt.ArrayLike, image: Image, uv_level: npt.ArrayLike, iterations: int = 10, max_shift: float = 2.0
) -> tuple[FloatArray, float] | None:
    """Translation-only Lucas-Kanade of a zero-mean 8x8 template on `image` from `uv_level`. Returns (refined level
    position, ZMSSD there) or None if it diverged (moved more than `max_shift` level px or left the image)."""
    t = np.asarray(template, dtype=np.float64)
    t = t - t.mean()
    start = np.asarray(uv_level, dtype=np.float64).reshape(2)
    uv = start.copy()
    n = t.shape[0]
    for _ in range(iterations):
        if not patch_inside(image, uv):
            return None
        big = get_patch(image, uv, n + 2).astype(np.float64)
        patch = big[1:-1, 1:-1]
        gx = 0.5 * (big[1:-1, 2:] - big[1:-1, :-2])
        gy = 0.5 * (big[2:, 1:-1] - big[:-2, 1:-1])
        r = t - (patch - patch.mean())
        H = np.array([[np.sum(gx * gx), np.sum(gx * gy)], [np.sum(gx * gy), np.sum(gy * gy)]])
        if np.linalg.det(H) < 1e-6:
            return None
        d = np.linalg.solve(H, np.array([np.sum(gx * r), np.sum(gy * r)]))
        uv = uv + d
        if np.linalg.norm(uv - start) > max_shift:
            return None
        if np.linalg.norm(d) < 0.01:
            break
    if not patch_inside(image, uv):
        return None
    return uv, zmssd(get_patch(image, uv, n), t)


# --- epipolar search ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpipolarMatch:
    """A new point: its corner in the source keyframe, its match in the target and the triangulated position."""

    uv_source: FloatArray  # (2,) level-0 px
    uv_target: FloatArray  # (2,) level-0 px
    level: int
    score: float  # ZMSSD of the best candidate [grey^2]
    second_score: float  # best ZMSSD elsewhere on the curve (inf if none)
    p_world: FloatArray  # (3,) [m]
    parallax_deg: float


def _segment_distance(pts: FloatArray, poly: FloatArray) -> FloatArray:
    """Distance of each point (C, 2) to a polyline (S, 2)."""
    a = poly[:-1][None, :, :]
    ab = (poly[1:] - poly[:-1])[None, :, :]
    ap = pts[:, None, :] - a
    den = np.maximum(np.sum(ab * ab, axis=2), 1e-12)
    t = np.clip(np.sum(ap * ab, axis=2) / den, 0.0, 1.0)
    d = np.linalg.norm(ap - t[:, :, None] * ab, axis=2)
    out: FloatArray = d.min(axis=1)
    return out


def epipolar_curve(
    source: Keyframe, uv0: npt.ArrayLike, target: Keyframe, depth_min: float, depth_max: float, level: int
) -> FloatArray:
    """The target keyframe's level-`level` pixels of the source ray through level-0 pixel uv0 between two depths
    [m along the optical axis], sampled at most ~1 level px apart; rows outside the lens model are dropped."""
    xy = source.camera.unproject(np.asarray(uv0, dtype=np.float64).reshape(1, 2))[0]
    if not np.all(np.isfinite(xy)):
        return np.zeros((0, 2))
    ray = np.array([xy[0], xy[1], 1.0])
    T_t_s = target.T_cam_world @ source.T_world_cam

    def project(inv_depths: FloatArray) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        p_src = ray[None, :] / inv_depths[:, None]
        uv_t, valid = target.camera.project_valid(transform(T_t_s, p_src))
        return zero_to_level(uv_t, level), valid

    ends, _ = project(np.array([1.0 / depth_min, 1.0 / depth_max]))
    length = float(np.linalg.norm(ends[0] - ends[1])) if np.all(np.isfinite(ends)) else 200.0
    n = int(np.clip(math.ceil(length) + 1, 8, 600))
    w = np.linspace(1.0 / depth_min, 1.0 / depth_max, n)
    uv, valid = project(w)
    out: FloatArray = uv[valid & np.all(np.isfinite(uv), axis=1)]
    return out


def epipolar_search(
    source: Keyframe,
    level: int,
    uv_level: npt.ArrayLike,
    target: Keyframe,
    depth_min: float,
    depth_max: float,
    *,
    line_px: float = 1.5,
    max_zmssd: float = 64 * 15.0**2,
    ambiguity_ratio: float = 0.7,
    ambiguity_exclusion_px: float = 3.0,
    min_parallax_deg: float = 0.5,
    max_reprojection_px: float = 2.0,
    subpixel_iterations: int = 10,
) -> EpipolarMatch | None:
    """Find the match of a source-keyframe corner (level px at `level`) along its epipolar curve in the target
    keyframe and triangulate it; None if no unambiguous, geometrically consistent match. See the module docstring."""
    src_img = source.pyramid[level]
    tgt_img = target.pyramid[level]
    c = np.asarray(uv_level, dtype=np.float64).reshape(2)
    if not patch_inside(src_img, c):
        return None
    uv0 = level_to_zero(c, level)
    curve = epipolar_curve(source, uv0, target, depth_min, depth_max, level)
    if len(curve) < 2:
        return None
    corners = target.corners[level].uv if level < len(target.corners) else np.zeros((0, 2))
    if len(corners) == 0:
        return None
    lo = curve.min(axis=0) - line_px
    hi = curve.max(axis=0) + line_px
    box = np.all((corners >= lo) & (corners <= hi), axis=1)
    cand = corners[box]
    if len(cand) == 0:
        return None
    cand = cand[_segment_distance(cand, curve) <= line_px]
    if len(cand) == 0:
        return None
    template = get_patch(src_img, c)
    scores = np.full(len(cand), np.inf)
    for i, q in enumerate(cand):
        if patch_inside(tgt_img, q):
            scores[i] = zmssd(template, get_patch(tgt_img, q))
    best = int(np.argmin(scores))
    best_score = float(scores[best])
    if not best_score <= max_zmssd:
        return None
    far = np.linalg.norm(cand - cand[best], axis=1) > ambiguity_exclusion_px
    second = float(scores[far].min()) if far.any() else math.inf
    if second < math.inf and best_score > ambiguity_ratio * second:
        return None
    refined = refine_subpixel(template, tgt_img, cand[best], iterations=subpixel_iterations)
    if refined is None:
        return None
    uv_t_level, score = refined
    if score > max_zmssd:
        return None
    uv_t = level_to_zero(uv_t_level, level)
    xy_s = source.camera.unproject(uv0.reshape(1, 2))
    xy_t = target.camera.unproject(uv_t.reshape(1, 2))
    p = triangulate(source.T_world_cam, xy_s, target.T_world_cam, xy_t)
    if not np.all(np.isfinite(p)):
        return None
    par = float(parallax_deg(p, source.centre, target.centre)[0])
    if par < min_parallax_deg:
        return None
    scale = float(1 << level)
    e_s = reprojection_px(source.T_world_cam, source.camera, p, uv0)[0] / scale
    e_t = reprojection_px(target.T_world_cam, target.camera, p, uv_t)[0] / scale
    if not (e_s <= max_reprojection_px and e_t <= max_reprojection_px):
        return None
    depth_s = transform(source.T_cam_world, p)[0, 2]
    if not depth_min * 0.5 <= depth_s <= depth_max * 2.0:
        return None
    return EpipolarMatch(uv0, uv_t, level, score, second, p[0], par)


# --- batched epipolar search ----------------------------------------------------------------------------------------

COARSE_STEP = 16  # [samples] the curve subsampling of the first, coarse corner-to-curve distance test
COARSE_MARGIN_PX = 3.0  # [level px] its extra tolerance: > the sagitta of 16 samples of any curve the lens makes
PAIR_CHUNK = 4096  # corner-curve pairs per exact distance block (bounds the (pairs, samples, 2) temporaries)


def sample_patches(image: Image | FloatArray, centres: npt.ArrayLike, size: int = PATCH) -> FloatArray:
    """(N, size, size) patches centred on N level positions, bilinear with replicated borders: what `get_patch`
    (cv2.getRectSubPix) returns for each centre, for all of them at once (float64; pass a float64 image to sample
    one image many times without converting it each time)."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    h, w = image.shape
    off = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
    x = np.broadcast_to(c[:, 0, None, None] + off[None, None, :], (len(c), size, size))
    y = np.broadcast_to(c[:, 1, None, None] + off[None, :, None], (len(c), size, size))
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    xa = np.clip(x0, 0, w - 1).astype(np.intp)
    xb = np.clip(x0 + 1, 0, w - 1).astype(np.intp)
    ya = np.clip(y0, 0, h - 1).astype(np.intp)
    yb = np.clip(y0 + 1, 0, h - 1).astype(np.intp)
    img = image if image.dtype == np.float64 else image.astype(np.float64)
    top = (1.0 - fx) * img[ya, xa] + fx * img[ya, xb]
    bottom = (1.0 - fx) * img[yb, xa] + fx * img[yb, xb]
    out: FloatArray = (1.0 - fy) * top + fy * bottom
    return out


def patches_inside(
    image: Image | FloatArray, uv_level: npt.ArrayLike, margin: float = PATCH / 2 + 2
) -> npt.NDArray[np.bool_]:
    """`patch_inside` for (N, 2) level positions."""
    uv = np.asarray(uv_level, dtype=np.float64).reshape(-1, 2)
    h, w = image.shape
    out: npt.NDArray[np.bool_] = (
        (margin <= uv[:, 0]) & (uv[:, 0] < w - 1 - margin) & (margin <= uv[:, 1]) & (uv[:, 1] < h - 1 - margin)
    )
    return out


def _zero_mean(p: FloatArray) -> FloatArray:
    out: FloatArray = p - p.mean(axis=(1, 2), keepdims=True)
    return out


def refine_subpixel_batch(
    templates: npt.ArrayLike,
    image: Image | FloatArray,
    uv_level: npt.ArrayLike,
    iterations: int = 10,
    max_shift: float = 2.0,
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
    """`refine_subpixel` for N templates (N, n, n) from N start positions at once: (refined positions (N, 2),
    ZMSSD there (N,), converged (N,)); each row iterates exactly as the single version does."""
    t = _zero_mean(np.asarray(templates, dtype=np.float64))
    start = np.asarray(uv_level, dtype=np.float64).reshape(-1, 2)
    n_rows, n = len(start), t.shape[1]
    uv = start.copy()
    ok = np.ones(n_rows, dtype=bool)
    active = np.ones(n_rows, dtype=bool)
    for _ in range(iterations):
        idx = np.flatnonzero(active)
        if len(idx) == 0:
            break
        inside = patches_inside(image, uv[idx])
        ok[idx[~inside]] = False
        active[idx[~inside]] = False
        idx = idx[inside]
        if len(idx) == 0:
            break
        big = sample_patches(image, uv[idx], n + 2)
        patch = big[:, 1:-1, 1:-1]
        gx = 0.5 * (big[:, 1:-1, 2:] - big[:, 1:-1, :-2])
        gy = 0.5 * (big[:, 2:, 1:-1] - big[:, :-2, 1:-1])
        r = t[idx] - _zero_mean(patch)
        a = np.sum(gx * gx, axis=(1, 2))
        b = np.sum(gx * gy, axis=(1, 2))
        c = np.sum(gy * gy, axis=(1, 2))
        bx = np.sum(gx * r, axis=(1, 2))
        by = np.sum(gy * r, axis=(1, 2))
        det = a * c - b * b
        flat = det < 1e-6
        ok[idx[flat]] = False
        active[idx[flat]] = False
        keep = ~flat
        idx, a, b, c, bx, by, det = idx[keep], a[keep], b[keep], c[keep], bx[keep], by[keep], det[keep]
        d = np.stack([(c * bx - b * by) / det, (a * by - b * bx) / det], axis=1)
        uv[idx] += d
        far = np.linalg.norm(uv[idx] - start[idx], axis=1) > max_shift
        ok[idx[far]] = False
        active[idx[far]] = False
        active[idx[np.linalg.norm(d, axis=1) < 0.01]] = False
    ok &= patches_inside(image, uv)
    score = np.full(n_rows, np.inf)
    if ok.any():
        diff = _zero_mean(sample_patches(image, uv[ok], n)) - t[ok]
        score[ok] = np.sum(diff * diff, axis=(1, 2))
    return uv, score, ok


def epipolar_curves(
    source: Keyframe, uv0: npt.ArrayLike, target: Keyframe, depth_min: float, depth_max: float, level: int
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """`epipolar_curve` for C level-0 pixels at once: (C, S, 2) curves padded to a common S samples and whether each
    has >= 2 valid samples. Rows outside the lens model are replaced by the previous valid one (the first valid for
    leading ones), and short curves repeat their last sample, so each padded row is the same polyline as the single
    version's."""
    uv = np.asarray(uv0, dtype=np.float64).reshape(-1, 2)
    n_c = len(uv)
    xy = source.camera.unproject(uv)
    rays = np.c_[xy, np.ones(n_c)]
    T_t_s = target.T_cam_world @ source.T_world_cam

    def project(w: FloatArray) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        p_src = rays[:, None, :] / w[:, :, None]
        uv_t, valid = target.camera.project_valid(transform(T_t_s, p_src.reshape(-1, 3)))
        k = w.shape[1]
        return zero_to_level(uv_t, level).reshape(n_c, k, 2), valid.reshape(n_c, k)

    w_ends = np.tile([1.0 / depth_min, 1.0 / depth_max], (n_c, 1))
    ends, _ = project(w_ends)
    length = np.linalg.norm(ends[:, 0] - ends[:, 1], axis=1)
    length = np.where(np.all(np.isfinite(ends), axis=(1, 2)), length, 200.0)
    n = np.clip(np.ceil(length) + 1, 8, 600).astype(np.int64)
    s = int(n.max()) if n_c else 8
    j = np.arange(s)
    frac = np.minimum(j[None, :], (n - 1)[:, None]) / (n - 1)[:, None]
    w = 1.0 / depth_min + (1.0 / depth_max - 1.0 / depth_min) * frac
    curves, valid = project(w)
    valid &= np.all(np.isfinite(curves), axis=2)
    valid &= np.all(np.isfinite(xy), axis=1)[:, None]
    last = np.where(valid, j[None, :], -1)
    last = np.maximum.accumulate(last, axis=1)
    first = np.argmax(valid, axis=1)
    fill = np.where(last < 0, first[:, None], last)
    out: FloatArray = np.take_along_axis(curves, fill[:, :, None], axis=1)
    has = valid.sum(axis=1) >= 2
    out[~has] = 0.0
    return out, has


def _pair_distances(pts: FloatArray, curves: FloatArray, rows: npt.NDArray[np.intp]) -> FloatArray:
    """Distance of each point (P, 2) to the polyline curves[rows[p]] (exact, as `_segment_distance`)."""
    out = np.empty(len(pts))
    for a in range(0, len(pts), PAIR_CHUNK):
        poly = curves[rows[a : a + PAIR_CHUNK]]  # (P, S, 2)
        p = pts[a : a + PAIR_CHUNK, None, :]
        seg = poly[:, 1:] - poly[:, :-1]
        ap = p - poly[:, :-1]
        den = np.maximum(np.sum(seg * seg, axis=2), 1e-12)
        t = np.clip(np.sum(ap * seg, axis=2) / den, 0.0, 1.0)
        d = ap - t[:, :, None] * seg
        out[a : a + PAIR_CHUNK] = np.sqrt(np.min(np.sum(d * d, axis=2), axis=1))
    return out


def epipolar_search_batch(
    source: Keyframe,
    level: int,
    uv_levels: npt.ArrayLike,
    target: Keyframe,
    depth_min: float,
    depth_max: float,
    *,
    line_px: float = 1.5,
    max_zmssd: float = 64 * 15.0**2,
    ambiguity_ratio: float = 0.7,
    ambiguity_exclusion_px: float = 3.0,
    min_parallax_deg: float = 0.5,
    max_reprojection_px: float = 2.0,
    subpixel_iterations: int = 10,
) -> list[EpipolarMatch | None]:
    """`epipolar_search` for C corners of one source level at once (the mapper's new points): the same tests in the
    same order, each stage vectorised over the corners still in the running (curves, corner-to-curve distances — a
    coarse test on every `COARSE_STEP`-th sample first, then the exact one —, ZMSSD of every corner pair, the
    ambiguity test, sub-pixel refinement, triangulation and checks). One result per corner, in order."""
    src_img = source.pyramid[level].astype(np.float64)
    tgt_img = target.pyramid[level].astype(np.float64)
    c = np.asarray(uv_levels, dtype=np.float64).reshape(-1, 2)
    results: list[EpipolarMatch | None] = [None] * len(c)
    corners = target.corners[level].uv if level < len(target.corners) else np.zeros((0, 2))
    live = np.flatnonzero(patches_inside(src_img, c))
    if len(live) == 0 or len(corners) == 0:
        return results
    uv0 = level_to_zero(c[live], level)
    curves, has = epipolar_curves(source, uv0, target, depth_min, depth_max, level)
    live, uv0, curves = live[has], uv0[has], curves[has]
    if len(live) == 0:
        return results
    # Corner-curve pairs: inside the curve's box, then near its coarse polyline, then near the exact one.
    lo = curves.min(axis=1) - line_px
    hi = curves.max(axis=1) + line_px
    in_x = (corners[None, :, 0] >= lo[:, 0, None]) & (corners[None, :, 0] <= hi[:, 0, None])
    in_y = (corners[None, :, 1] >= lo[:, 1, None]) & (corners[None, :, 1] <= hi[:, 1, None])
    ci, tj = np.nonzero(in_x & in_y)
    if len(ci) == 0:
        return results
    coarse_idx = np.unique(np.r_[np.arange(0, curves.shape[1], COARSE_STEP), curves.shape[1] - 1])
    near = _pair_distances(corners[tj], curves[:, coarse_idx], ci) <= line_px + COARSE_MARGIN_PX
    ci, tj = ci[near], tj[near]
    near = _pair_distances(corners[tj], curves, ci) <= line_px
    ci, tj = ci[near], tj[near]
    if len(ci) == 0:
        return results
    # ZMSSD of every pair; the best per corner, and the best elsewhere on its curve.
    used = np.unique(tj)
    t_inside = np.zeros(len(corners), dtype=bool)
    t_inside[used] = patches_inside(tgt_img, corners[used])
    t_patch = np.zeros((len(corners), PATCH * PATCH))
    t_patch[used] = _zero_mean(sample_patches(tgt_img, corners[used])).reshape(len(used), -1)
    templates = sample_patches(src_img, c[live])
    s_patch = _zero_mean(templates).reshape(len(live), -1)
    diff = s_patch[ci] - t_patch[tj]
    scores = np.where(t_inside[tj], np.sum(diff * diff, axis=1), np.inf)
    order = np.lexsort((tj, scores, ci))
    ci, tj, scores = ci[order], tj[order], scores[order]
    heads = np.r_[0, np.flatnonzero(np.diff(ci)) + 1]
    best_rows = ci[heads]  # rows of `live` with any candidate
    best_tj = np.full(len(live), -1)
    best_tj[best_rows] = tj[heads]
    best_score = np.full(len(live), np.inf)
    best_score[best_rows] = scores[heads]
    far = np.linalg.norm(corners[tj] - corners[best_tj[ci]], axis=1) > ambiguity_exclusion_px
    second = np.full(len(live), np.inf)
    np.minimum.at(second, ci[far], scores[far])
    accept = (best_tj >= 0) & (best_score <= max_zmssd)
    accept &= ~((second < np.inf) & (best_score > ambiguity_ratio * second))
    rows = np.flatnonzero(accept)
    if len(rows) == 0:
        return results
    # Sub-pixel refinement, triangulation and the geometric checks.
    uv_t_level, score, ok = refine_subpixel_batch(
        templates[rows], tgt_img, corners[best_tj[rows]], iterations=subpixel_iterations
    )
    ok &= score <= max_zmssd
    rows, uv_t_level, score = rows[ok], uv_t_level[ok], score[ok]
    if len(rows) == 0:
        return results
    uv_t = level_to_zero(uv_t_level, level)
    xy_s = source.camera.unproject(uv0[rows])
    xy_t = target.camera.unproject(uv_t)
    p = triangulate(source.T_world_cam, xy_s, target.T_world_cam, xy_t)
    good = np.all(np.isfinite(p), axis=1)
    par = np.full(len(rows), -np.inf)
    par[good] = parallax_deg(p[good], source.centre, target.centre)
    good &= par >= min_parallax_deg
    scale = float(1 << level)
    e_s = np.full(len(rows), np.inf)
    e_t = np.full(len(rows), np.inf)
    e_s[good] = reprojection_px(source.T_world_cam, source.camera, p[good], uv0[rows][good]) / scale
    e_t[good] = reprojection_px(target.T_world_cam, target.camera, p[good], uv_t[good]) / scale
    good &= (e_s <= max_reprojection_px) & (e_t <= max_reprojection_px)
    depth = np.full(len(rows), np.nan)
    depth[good] = transform(source.T_cam_world, p[good])[:, 2]
    good &= (depth >= depth_min * 0.5) & (depth <= depth_max * 2.0)
    for k in np.flatnonzero(good).tolist():
        r = int(rows[k])
        results[int(live[r])] = EpipolarMatch(
            uv0[r].copy(), uv_t[k].copy(), level, float(score[k]), float(second[r]), p[k].copy(), float(par[k])
        )
    return results
