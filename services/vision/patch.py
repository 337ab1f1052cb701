"""PTAM's PatchFinder: find a map point's keyframe patch in a new image (used by the tracker and the mapper).

A map point carries an 8x8 patch from its source keyframe (level `source_level`, centred on `source_uv`). To find it
in a target view:

1. `warp_matrix`: the affine map A = d(target level-0 px) / d(source level-0 px) at the point, through the patch
   plane (point + `normal_world`): pixels half a pixel left/right/up/down of `source_uv` are back-projected onto the
   plane in the source keyframe and projected into the target (a central difference over one pixel; PTAM uses the
   one-sided version through its pre-computed `v3PixelRight_W` / `v3PixelDown_W`).
2. `search_level`: PTAM's choice of the target pyramid level L, where the template is about as sharp as the image:
   with A_S = A * 2^source_level (target level-0 px per source-level px), the L whose det(A_S) / 4^L is closest to
   1 in ratio (|log|; PTAM steps up while det > 3). Warps left with a ratio outside [0.25, 3] at the chosen level are
   rejected, as PTAM does (too near, too far, reflected or degenerate).
3. The template: an 8x8 patch (plus a one-pixel border for its gradient) sampled bilinearly from the source level
   through A_S^-1 * 2^L (target level-L px -> source level px), centred so that template offset (0, 0) is the
   point. Template pixel (i, j) sits at offset (j - 4, i - 4), so a candidate at integer position c compares with the
   target pixels c + {-4..3}^2 and a match at c means the point is at c, exactly (no half-pixel shift).
4. Search: every FAST corner of the target level within the radius of the predicted position is scored by the
   zero-mean SSD (`zmssd`). The best must score below `max_score` (per pixel).
5. Ambiguity (ratio) test: the best must also be clearly better than the best candidate at least
   `MIN_SEPARATION_LEVEL_PX` away from it: best < AMBIGUITY_RATIO * second (squared scores). Repeated texture (a
   radiator, book spines, tiles) produces several near-equal minima inside the search disc; such points are reported
   as not found rather than matched to whichever copy happens to score lowest, which would corrupt the map through
   the mapper's epipolar search and bias the pose. This only guards against copies inside the search radius; a
   repeat farther than the prediction error is not ambiguous at all (and if the prior is off by a whole period the
   Tukey estimator must reject the resulting outliers).
6. Sub-pixel refinement: PTAM's IterateSubPix, inverse-compositional Gauss-Newton on a 2-D translation plus a
   brightness offset (mean difference): the Jacobian [dT/dx, dT/dy, 1] of the *template* is fixed, so the 3x3
   Hessian is inverted once per point, and each iteration is one bilinear resample of the target. Converged when
   the step is below `SUBPIX_STEP_TOL_LEVEL_PX`; a point that does not converge within `SUBPIX_ITERATIONS` or drifts
   more than `SUBPIX_MAX_SHIFT_LEVEL_PX` from its corner is returned with `subpixel=False` (the tracker drops it in
   the fine stage, as PTAM does). Chosen over forward-additive GN (image gradients re-sampled each iteration) because
   it costs half as much per iteration for the same accuracy on these 8x8 patches (both < 0.05 px on noisy renders).
   If no FAST corner lies within the radius the point is not found (PTAM's behaviour: the corner is the evidence).
   With `dense_from_level` (the tracker in a texture-poor view) the candidates at those levels are every pixel in
   the radius instead, and the template must carry 2-D texture (`template_texture`: flat patches and parallel
   stripes are not searched); the ratio test is the same.

Two paths with identical results: `find_point` (one point, plain loops, the reference) and `find_points` (batched
numpy: candidates of every level by one pair of binary searches, templates only for points with a candidate by
vectorised bilinear gathers, all (point, candidate) ZMSSDs against per-frame zero-mean corner patches as array
operations, the sub-pixel iterations vectorised over the points still iterating). `find_points_arrays` is the
array-valued form the tracker uses (no per-point Python objects); with a `PointCache` (the tracker's, one per map
version) the warps start from cached plane hits and a point's template is reused while its search level is the same
and its inverse warp moved by less than `TEMPLATE_REFRESH_LIMIT` per column (PTAM's rule with a tenth of its 0.07:
at 0.07 the tracked pose lost ~15 % in median accuracy on the benchmark's hover, at 0.01 none), which changes
results only within that tolerance. Numpy's cost here is mostly per call, not per element: the code is arranged to
make few calls on whole arrays (all levels at once where the arithmetic allows).

Conventions: level-0 pixels, pixel-centre convention (camera.py); level-L coordinates per features.py.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.vision.features import Corners, level_to_zero, zero_to_level
from services.vision.map import Camera, Keyframe, MapPoint

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
Image = npt.NDArray[np.uint8]

PATCH_SIZE = 8  # [px] template side (PTAM: 8x8)
PATCH_HALF = 4  # template pixel (4, 4) is offset (0, 0)
PATCH_PIXELS = PATCH_SIZE * PATCH_SIZE
DEFAULT_MAX_SCORE = 500.0  # [grey level^2 per pixel] accept a ZMSSD up to this (RMS residual ~22 grey levels)
AMBIGUITY_RATIO = 0.75  # best ZMSSD must be < this x the best ZMSSD of a distinct candidate
MIN_SEPARATION_LEVEL_PX = 2.0  # [level px] candidates nearer than this to the best count as the same feature
SUBPIX_ITERATIONS = 10
SUBPIX_STEP_TOL_LEVEL_PX = 0.03  # [level px] converged when a Gauss-Newton step is smaller
SUBPIX_MAX_SHIFT_LEVEL_PX = 2.0  # [level px] a refinement moving farther from its corner has failed
MIN_WARP_RATIO = 0.25  # PTAM: reject warps whose det / 4^L at the search level is outside [0.25, 3]
MAX_WARP_RATIO = 3.0
DENSE_BORDER_PX = 6  # [level px] dense candidates stay this far from the edge (the FAST border of the tracker)

# Template offsets (target level px) with a one-pixel border: -5..4; the 8x8 core is -4..3.
_OFFS10 = np.arange(-PATCH_HALF - 1, PATCH_HALF + 1, dtype=np.float64)
_DX10, _DY10 = np.meshgrid(_OFFS10, _OFFS10)  # (10, 10): [i, j] -> (dx = j - 5, dy = i - 5)
_OFFS8 = np.arange(-PATCH_HALF, PATCH_HALF, dtype=np.int64)
_DX8, _DY8 = np.meshgrid(_OFFS8, _OFFS8)
_DX8F, _DY8F = _DX8.ravel().astype(np.float64), _DY8.ravel().astype(np.float64)
_W9 = PATCH_SIZE * (PATCH_SIZE + 1)  # 8 rows of 9 in the sub-pixel refinement's flat windows


@dataclass
class Match:
    """A found patch: position in the target (level-0 px), the level it was found at, and its scores."""

    uv: FloatArray  # (2,) level-0 px
    level: int
    score: float  # ZMSSD per pixel of the best candidate [grey level^2]
    second_score: float  # per pixel, best distinct other candidate (inf if none)
    subpixel: bool  # the sub-pixel refinement converged


@dataclass
class MatchArrays:
    """`find_points_arrays` output, one row per query point (rows with found=False hold NaN / -1)."""

    found: BoolArray  # (N,) a corner passed the score and ambiguity tests
    uv: FloatArray  # (N, 2) level-0 px (refined where subpixel)
    level: IntArray  # (N,) search level, -1 where the warp was rejected / not visible
    score: FloatArray  # (N,) per pixel
    second_score: FloatArray  # (N,) per pixel
    subpixel: BoolArray  # (N,)


# --- scores and warps -----------------------------------------------------------------------------------------------


def zmssd(a: npt.ArrayLike, b: npt.ArrayLike) -> float:
    """Zero-mean sum of squared differences of two equal-shaped patches (sum, not per pixel)."""
    x = np.asarray(a, dtype=np.float64)
    y = np.asarray(b, dtype=np.float64)
    if x.shape != y.shape:
        raise ValueError(f"patch shapes differ: {x.shape} vs {y.shape}")
    d = (x - x.mean()) - (y - y.mean())
    return float(np.sum(d * d))


def _plane_hits(
    kf_T_world_cam: FloatArray, camera: Camera, uv: FloatArray, p_world: FloatArray, n_world: FloatArray
) -> FloatArray:
    """Back-project level-0 pixels uv (N, 2) of a keyframe onto the planes (p_world, n_world) (N, 3) -> (N, 3)."""
    rays_cam = camera.unproject_rays(uv)
    R, c = kf_T_world_cam[:3, :3], kf_T_world_cam[:3, 3]
    rays = rays_cam @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.einsum("ij,ij->i", n_world, p_world - c) / np.einsum("ij,ij->i", n_world, rays)
    out: FloatArray = c + s[:, None] * rays
    return out


def warp_matrices(
    p_world: FloatArray,
    normal_world: FloatArray,
    source_uv: FloatArray,
    source_T_world_cam: FloatArray,
    source_camera: Camera,
    T_cam_world: FloatArray,
    camera: Camera,
) -> FloatArray:
    """Vectorised `warp_matrix` for points from one source keyframe: (N, 2, 2), NaN where undefined."""
    uv4 = (source_uv[:, None, :] + _HALF_PIXEL_STEPS[None, :, :]).reshape(-1, 2)
    X = _plane_hits(source_T_world_cam, source_camera, uv4, np.repeat(p_world, 4, 0), np.repeat(normal_world, 4, 0))
    return _warps_from_hits(X.reshape(-1, 4, 3), T_cam_world, camera)


def warp_matrix(point: MapPoint, source: Keyframe, T_cam_world: FloatArray, camera: Camera) -> FloatArray:
    """d(level-0 px in the target view) / d(level-0 px in the source keyframe) at the point, (2, 2), through the
    patch plane (see the module docstring). NaN if a corner pixel misses the plane or falls behind the target."""
    A = warp_matrices(
        point.p_world[None, :],
        point.normal_world[None, :],
        point.source_uv[None, :],
        source.T_world_cam,
        source.camera,
        np.asarray(T_cam_world, dtype=np.float64),
        camera,
    )
    out: FloatArray = A[0]
    return out


def _levels_from_det(det: FloatArray, n_levels: int) -> tuple[IntArray, BoolArray]:
    """Search levels and validity from det(A_S) (N,). (NaN -> level 0, +inf -> the last level, as np.nan_to_num
    and np.clip would give, by ufuncs only: log2 sees only positive numbers or NaN, so nothing warns.)"""
    lg = np.log2(np.where(det > 0, det, np.nan)) / 2.0
    lg = np.where(np.isnan(lg), 0.0, lg)
    lvl = np.minimum(np.maximum(np.rint(lg), 0.0), float(n_levels - 1)).astype(np.int64)
    ratio = det / np.power(4.0, lvl)
    ok = np.isfinite(det) & (det > 0) & (ratio >= MIN_WARP_RATIO) & (ratio <= MAX_WARP_RATIO)
    return lvl, ok


def search_level(A: npt.ArrayLike, n_levels: int, source_level: int = 0) -> int:
    """PTAM's search level for warp A = d(target level-0 px)/d(source level-0 px): with A_S = A * 2^source_level,
    the level L in [0, n_levels) where det(A_S) / 4^L is closest to 1 (in ratio). Returns -1 for a warp PTAM rejects
    (det <= 0, NaN, or det / 4^L outside [0.25, 3] at the chosen level)."""
    M = np.asarray(A, dtype=np.float64).reshape(2, 2) * float(1 << source_level)
    det = np.array([M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]])
    lvl, ok = _levels_from_det(det, n_levels)
    return int(lvl[0]) if bool(ok[0]) else -1


# --- sampling --------------------------------------------------------------------------------------------------------


def _bilinear(img: Image, x: FloatArray, y: FloatArray) -> FloatArray:
    """Bilinear samples of `img` at (x, y) (any equal shapes); the caller keeps them within [0, w-1] x [0, h-1]."""
    h, w = img.shape
    xf = np.floor(x)
    yf = np.floor(y)
    fx = x - xf
    fy = y - yf
    x0 = np.minimum(xf.astype(np.int64), w - 2)
    y0 = np.minimum(yf.astype(np.int64), h - 2)
    fx += xf - x0  # 1.0 where x == w - 1 exactly
    fy += yf - y0
    flat = img.reshape(-1)
    i = y0 * w + x0
    a = flat[i].astype(np.float64)
    b = flat[i + 1]
    top = a + fx * (b - a)
    i += w
    c = flat[i].astype(np.float64)
    d = flat[i + 1]
    bot = c + fx * (d - c)
    out: FloatArray = top + fy * (bot - top)
    return out


def _inside(x: FloatArray, y: FloatArray, shape: tuple[int, ...], margin: float = 0.0) -> BoolArray:
    h, w = shape[0], shape[1]
    out: BoolArray = (x >= margin) & (x <= w - 1 - margin) & (y >= margin) & (y <= h - 1 - margin)
    return out


def _template_gradients(t10: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(..., 10, 10) bordered templates -> 8x8 core, d/dx, d/dy (each (..., 64))."""
    core = t10[..., 1:9, 1:9]
    gx = 0.5 * (t10[..., 1:9, 2:10] - t10[..., 1:9, 0:8])
    gy = 0.5 * (t10[..., 2:10, 1:9] - t10[..., 0:8, 1:9])
    sh = (*t10.shape[:-2], PATCH_PIXELS)
    return core.reshape(sh), gx.reshape(sh), gy.reshape(sh)


# --- the reference, one point at a time ---------------------------------------------------------------------------


def _subpix_single(img: Image, t10: FloatArray, p0: FloatArray) -> tuple[FloatArray, bool]:
    core, gx, gy = _template_gradients(t10)
    J = np.stack([gx, gy, np.ones(PATCH_PIXELS)], axis=1)  # (64, 3)
    H = J.T @ J
    if abs(np.linalg.det(H)) < 1e-9:
        return p0.copy(), False
    Hinv = np.linalg.inv(H)
    p = p0.astype(np.float64).copy()
    h, w = img.shape
    c = 0.0
    for it in range(SUBPIX_ITERATIONS):
        if not (PATCH_HALF <= p[0] < w - PATCH_HALF - 1 and PATCH_HALF <= p[1] < h - PATCH_HALF - 1):
            return p0.copy(), False
        r = _bilinear(img, p[0] + _DX8F, p[1] + _DY8F) - core
        if it == 0:
            c = float(r.mean())
        r -= c
        step = Hinv @ (J.T @ r)
        p -= step[:2]
        c += float(step[2])
        if float(np.hypot(p[0] - p0[0], p[1] - p0[1])) > SUBPIX_MAX_SHIFT_LEVEL_PX:
            return p0.copy(), False
        if float(np.hypot(step[0], step[1])) < SUBPIX_STEP_TOL_LEVEL_PX:
            return p, True
    return p0.copy(), False


def find_point(
    point: MapPoint,
    source: Keyframe,
    target_pyramid: Sequence[Image],
    target_corners: Sequence[Corners],
    T_cam_world_target: FloatArray,
    camera_target: Camera,
    radius_px: float,
    uv_pred: FloatArray | None = None,
    max_score: float = DEFAULT_MAX_SCORE,
    *,
    subpixel: bool = True,
    ambiguity_ratio: float = AMBIGUITY_RATIO,
) -> Match | None:
    """Find one map point in the target image (see the module docstring for the steps).

    radius_px: search radius in level-0 px around `uv_pred` (default: the point projected with T_cam_world_target).
    max_score: largest accepted ZMSSD per pixel [grey level^2]. ambiguity_ratio: the ratio test's bound (inf turns
    it off). subpixel: refine the position (else the corner is returned, subpixel=False). Returns None when the point
    is not visible, its warp is rejected, no FAST corner lies in the radius, the best score is too high, or the best
    is ambiguous."""
    T = np.asarray(T_cam_world_target, dtype=np.float64)
    n_levels = min(len(target_pyramid), len(target_corners))
    if uv_pred is None:
        pc = T[:3, :3] @ point.p_world + T[:3, 3]
        uvp, valid = camera_target.project_valid(pc[None, :])
        if not valid[0]:
            return None
        uv_pred = uvp[0]
    A = warp_matrix(point, source, T, camera_target)
    if not np.all(np.isfinite(A)):
        return None
    L = search_level(A, n_levels, point.source_level)
    if L < 0:
        return None
    S = point.source_level
    M = np.linalg.inv(A * float(1 << S)) * float(1 << L)  # target level-L px -> source level-S px
    src_img = source.pyramid[S]
    c_src = zero_to_level(point.source_uv, S)
    sx = c_src[0] + M[0, 0] * _DX10 + M[0, 1] * _DY10
    sy = c_src[1] + M[1, 0] * _DX10 + M[1, 1] * _DY10
    if not np.all(_inside(sx, sy, src_img.shape)):
        return None
    t10 = _bilinear(src_img, sx, sy)
    tmpl = t10[1:9, 1:9]

    img = target_pyramid[L]
    h, w = img.shape
    centre = zero_to_level(np.asarray(uv_pred, dtype=np.float64), L)
    r_l = radius_px / float(1 << L)
    cands: list[tuple[float, np.ndarray]] = []
    for c in target_corners[L].uv:
        if (c[0] - centre[0]) ** 2 + (c[1] - centre[1]) ** 2 > r_l * r_l:
            continue
        cx, cy = round(float(c[0])), round(float(c[1]))
        if cx - PATCH_HALF < 0 or cy - PATCH_HALF < 0 or cx + PATCH_HALF > w or cy + PATCH_HALF > h:
            continue
        patch = img[cy - PATCH_HALF : cy + PATCH_HALF, cx - PATCH_HALF : cx + PATCH_HALF]
        cands.append((zmssd(tmpl, patch), np.array([float(cx), float(cy)])))
    if not cands:
        return None
    best_i = min(range(len(cands)), key=lambda i: cands[i][0])
    best, best_pos = cands[best_i]
    second = math.inf
    for s, pos in cands:
        if float(np.hypot(*(pos - best_pos))) >= MIN_SEPARATION_LEVEL_PX:
            second = min(second, s)
    if best > max_score * PATCH_PIXELS or not best < ambiguity_ratio * second:
        return None
    pos, ok = _subpix_single(img, t10, best_pos) if subpixel else (best_pos, False)
    return Match(
        uv=level_to_zero(pos, L),
        level=L,
        score=best / PATCH_PIXELS,
        second_score=second / PATCH_PIXELS,
        subpixel=ok,
    )


# --- the batched path -------------------------------------------------------------------------------------------------

# PTAM's template refresh rule (PatchFinder::MakeTemplateCoarseCont): a cached template is reused while its search
# level is unchanged and each column of the inverse warp (source px per target px) moved by less than this.
TEMPLATE_REFRESH_LIMIT = 0.01
_LEVEL_KEY = 1.0e5  # level stride of PreparedTarget.corner_key (above any row coordinate)
_HALF_PIXEL_STEPS = np.array([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.5], [0.0, -0.5]])


def _sorted_corners(corners: Corners) -> tuple[FloatArray, FloatArray]:
    """Integer corner positions sorted by row: (x (M,), y (M,))."""
    uv = np.rint(np.asarray(corners.uv, dtype=np.float64).reshape(-1, 2))
    order = np.argsort(uv[:, 1], kind="stable")
    return uv[order, 0], uv[order, 1]


def source_plane_hits(
    p_world: FloatArray,
    normal_world: FloatArray,
    source_uv: FloatArray,
    source_kf: IntArray,
    sources: dict[int, Keyframe],
) -> FloatArray:
    """(N, 4, 3) world points where the pixels half a pixel right/left/down/up of each point's `source_uv` meet its
    patch plane in its source keyframe: the pose-independent half of `warp_matrices` (NaN where a ray misses)."""
    n = len(p_world)
    out = np.full((n, 4, 3), np.nan)
    for kid in np.unique(source_kf):
        sel = np.flatnonzero(source_kf == kid)
        kf = sources[int(kid)]
        uv4 = (source_uv[sel, None, :] + _HALF_PIXEL_STEPS[None, :, :]).reshape(-1, 2)
        X = _plane_hits(
            kf.T_world_cam, kf.camera, uv4, np.repeat(p_world[sel], 4, 0), np.repeat(normal_world[sel], 4, 0)
        )
        out[sel] = X.reshape(-1, 4, 3)
    return out


def _warps_from_hits(hits: FloatArray, T_cam_world: FloatArray, camera: Camera) -> FloatArray:
    """`warp_matrices` from `source_plane_hits` (N, 4, 3) -> (N, 2, 2), NaN where undefined."""
    n = len(hits)
    Xc = hits.reshape(-1, 3) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    uv_t, valid = camera.project_valid(Xc)
    uv_t[~valid] = np.nan
    q = uv_t.reshape(n, 4, 2)
    A = np.empty((n, 2, 2))
    A[:, :, 0] = q[:, 0] - q[:, 1]
    A[:, :, 1] = q[:, 2] - q[:, 3]
    return A


@dataclass
class PointCache:
    """What a caller searching the same points frame after frame (the tracker) keeps between calls, one row per
    point (the caller's `cache_rows` index it): the pose-independent plane hits of the warp, and the last template
    sampled per point with the search level and inverse warp it was made for. A template is reused while
    `TEMPLATE_REFRESH_LIMIT` allows (PTAM's rule), so in a hover almost no template is resampled, and the coarse
    and fine stage share theirs. Valid for one set of points / keyframe images: rebuild it when the map changes."""

    hits: FloatArray  # (P, 4, 3) `source_plane_hits`
    level: IntArray  # (P,) search level of the cached template, -1: none
    minv: FloatArray  # (P, 4) inverse warp (m00, m01, m10, m11) the template was sampled with
    t10: FloatArray  # (P, 10, 10) bordered template
    # Made from the cached template, so that a reused template costs a gather: its zero-mean 8x8 core (made with the
    # template) and its `template_texture` (smaller, larger eigenvalue; NaN until first needed).
    core_zm: FloatArray  # (P, 64)
    texture: FloatArray  # (P, 2)
    sampled: int = 0  # templates sampled / reused so far (statistics)
    reused: int = 0


def make_point_cache(
    p_world: FloatArray,
    normal_world: FloatArray,
    source_uv: FloatArray,
    source_kf: IntArray,
    sources: dict[int, Keyframe],
) -> PointCache:
    n = len(p_world)
    return PointCache(
        hits=source_plane_hits(p_world, normal_world, source_uv, source_kf, sources),
        level=np.full(n, -1, np.int64),
        minv=np.zeros((n, 4)),
        t10=np.zeros((n, PATCH_SIZE + 2, PATCH_SIZE + 2)),
        core_zm=np.zeros((n, PATCH_PIXELS)),
        texture=np.full((n, 2), np.nan),
    )


def _cached_texture(cache: PointCache, rows: IntArray) -> tuple[FloatArray, FloatArray]:
    """`template_texture` of the cached templates at `rows`, made on first use per template."""
    need = rows[np.isnan(cache.texture[rows, 0])]
    if len(need):
        _, gx, gy = _template_gradients(cache.t10[need])
        lam_min, lam_max = template_texture(gx, gy)
        cache.texture[need, 0] = lam_min
        cache.texture[need, 1] = lam_max
    tex = cache.texture[rows]
    return tex[:, 0], tex[:, 1]


def find_points_arrays(
    p_world: FloatArray,
    normal_world: FloatArray,
    source_level: IntArray,
    source_uv: FloatArray,
    source_kf: IntArray,
    sources: dict[int, Keyframe],
    target_pyramid: Sequence[Image],
    target_corners: Sequence[Corners],
    T_cam_world_target: FloatArray,
    camera_target: Camera,
    radius_px: float | FloatArray,
    uv_pred: FloatArray | None = None,
    max_score: float = DEFAULT_MAX_SCORE,
    *,
    subpixel: bool = True,
    ambiguity_ratio: float = AMBIGUITY_RATIO,
    allowed_levels: tuple[int, int] | None = None,
    prepared: PreparedTarget | None = None,
    point_cache: PointCache | None = None,
    cache_rows: IntArray | None = None,
    subpix_iterations: int = SUBPIX_ITERATIONS,
    min_template_texture: float = 0.0,
    min_template_isotropy: float = 0.0,
    dense_from_level: int | None = None,
    dense_border_px: int = DENSE_BORDER_PX,
) -> MatchArrays:
    """Batched patch search on point arrays (N rows): the tracker's entry point; same results as `find_point`
    (without `point_cache`; with it, templates within PTAM's refresh limit are reused, see `PointCache`).

    radius_px: level-0 radius, scalar or (N,). allowed_levels (lo, hi): only search points whose search level is in
    [lo, hi] (the tracker's coarse stage); others are returned not found with their level. prepared:
    `prepare_target(target_pyramid, target_corners)` if the caller searches the same frame more than once.
    point_cache + cache_rows (N,): the caller's `make_point_cache` over its points and each query's row in it.
    subpix_iterations: the sub-pixel refinement's iteration cap (`SUBPIX_ITERATIONS` as `find_point`).
    min_template_texture [grey level^2 per px^2], min_template_isotropy [-]: a point whose warped template's
    `template_texture` (smaller eigenvalue) is below the first, or whose eigenvalue ratio (smaller / larger) is below
    the second, is not searched (not found); 0 (the defaults, `find_point`'s behaviour) searches every template.
    The tracker sets them when it searches densely (below): without a corner as the evidence, a flat patch would
    match the noise anywhere and a patch of parallel stripes (a radiator's fins) would slide along them.
    dense_from_level: points whose search level is >= this take every pixel within their radius (at least
    `dense_border_px` from the level's edge) as a candidate instead of the FAST corners (None: corners only, as
    `find_point`); the ratio test then compares the best with the best candidate `MIN_SEPARATION_LEVEL_PX` away,
    as for corners.

    Order of work: warps and search levels for all points, then the candidate corners, then templates only for
    points with at least one candidate, their ZMSSDs against per-frame zero-mean corner patches, the ratio test and
    the sub-pixel refinement."""
    T = np.asarray(T_cam_world_target, dtype=np.float64)
    n = len(p_world)
    prep = prepare_target(target_pyramid, target_corners) if prepared is None else prepared
    n_levels = len(prep.pyramid)
    out = MatchArrays(
        found=np.zeros(n, bool),
        uv=np.full((n, 2), np.nan),
        level=np.full(n, -1, np.int64),
        score=np.full(n, np.nan),
        second_score=np.full(n, np.nan),
        subpixel=np.zeros(n, bool),
    )
    if n == 0:
        return out
    if point_cache is not None and (cache_rows is None or len(cache_rows) != n):
        raise ValueError("point_cache needs cache_rows, one per query point")
    if uv_pred is None:
        pc = p_world @ T[:3, :3].T + T[:3, 3]
        uvp, vis = camera_target.project_valid(pc)
    else:
        uvp = np.asarray(uv_pred, dtype=np.float64).reshape(n, 2)
        vis = np.asarray(np.isfinite(uvp).all(axis=1), dtype=bool)
    radius = np.broadcast_to(np.asarray(radius_px, dtype=np.float64), (n,))

    # Warps (from the cached plane hits, or grouped by source keyframe) and search levels.
    if point_cache is not None and cache_rows is not None:
        A = _warps_from_hits(point_cache.hits[cache_rows], T, camera_target)
    else:
        A = np.full((n, 2, 2), np.nan)
        for kid in np.unique(source_kf):
            sel = np.flatnonzero(source_kf == kid)
            kf = sources[int(kid)]
            A[sel] = warp_matrices(
                p_world[sel], normal_world[sel], source_uv[sel], kf.T_world_cam, kf.camera, T, camera_target
            )
    scale_s = np.power(2.0, source_level)
    AS = A * scale_s[:, None, None]
    det = AS[:, 0, 0] * AS[:, 1, 1] - AS[:, 0, 1] * AS[:, 1, 0]
    lvl, ok = _levels_from_det(det, n_levels)
    ok &= vis
    out.level[ok] = lvl[ok]
    if allowed_levels is not None:
        ok &= (lvl >= allowed_levels[0]) & (lvl <= allowed_levels[1])
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return out

    # Candidate corners of every level at once (rows below index idx): the corners of all levels are sorted by
    # (level, row) in one key, so one pair of binary searches bounds each point's row band.
    levels_here = lvl[idx]
    lscale = np.ldexp(1.0, levels_here)
    centres = (uvp[idx] + 0.5) / lscale[:, None] - 0.5
    r_l = radius[idx] / lscale
    cx, cy = centres[:, 0], centres[:, 1]
    key0 = levels_here * _LEVEL_KEY
    lo = np.searchsorted(prep.corner_key, key0 + (cy - r_l), side="left")
    hi = np.searchsorted(prep.corner_key, key0 + (cy + r_l), side="right")
    cnt = hi - lo
    dense_rows = np.flatnonzero(levels_here >= dense_from_level) if dense_from_level is not None else idx[:0]
    cnt[dense_rows] = 0
    total = int(cnt.sum())
    if total == 0 and len(dense_rows) == 0:
        return out
    pr = np.repeat(np.arange(len(idx)), cnt)  # candidate -> row below idx
    ci = np.repeat(lo - (np.cumsum(cnt) - cnt), cnt) + np.arange(total)  # candidate -> corner (all levels)
    dx = prep.corner_x[ci] - cx[pr]
    dy = prep.corner_y[ci] - cy[pr]
    keep = (dx * dx + dy * dy <= r_l[pr] ** 2) & prep.corner_ok[ci]
    pr, ci = pr[keep], ci[keep]
    pr_d, qx_d, qy_d = _dense_candidates(prep, dense_rows, levels_here, cx, cy, r_l, dense_border_px)
    has_cand = np.zeros(len(idx), bool)
    has_cand[pr] = True
    has_cand[pr_d] = True

    # Templates (only for points with a candidate): M = inv(A_S) * 2^L maps target level-L offsets to source
    # level-S offsets.
    tr = np.flatnonzero(has_cand)  # rows below idx needing a template
    if len(tr) == 0:
        return out
    gi_t = idx[tr]
    a, b, c, d = AS[gi_t, 0, 0], AS[gi_t, 0, 1], AS[gi_t, 1, 0], AS[gi_t, 1, 1]
    sc = np.power(2.0, lvl[gi_t]) / det[gi_t]
    minv = np.stack([d * sc, -b * sc, -c * sc, a * sc], axis=1)
    t10 = np.empty((len(tr), PATCH_SIZE + 2, PATCH_SIZE + 2))
    tm_ok = np.zeros(len(tr), bool)
    fresh = np.ones(len(tr), bool)
    if point_cache is not None and cache_rows is not None:
        crow = cache_rows[gi_t]
        dm = minv - point_cache.minv[crow]
        lim2 = TEMPLATE_REFRESH_LIMIT * TEMPLATE_REFRESH_LIMIT
        reuse = (point_cache.level[crow] == lvl[gi_t]) & (dm[:, 0] ** 2 + dm[:, 2] ** 2 < lim2)
        reuse &= dm[:, 1] ** 2 + dm[:, 3] ** 2 < lim2
        t10[reuse] = point_cache.t10[crow[reuse]]
        tm_ok[reuse] = True
        fresh = ~reuse
        point_cache.reused += int(np.count_nonzero(reuse))
    fi = np.flatnonzero(fresh)
    if len(fi):
        g_all = gi_t[fi]
        csrc = (source_uv[g_all] + 0.5) / scale_s[g_all, None] - 0.5
        mf = minv[fi]
        sx = csrc[:, 0, None, None] + mf[:, 0, None, None] * _DX10 + mf[:, 1, None, None] * _DY10
        sy = csrc[:, 1, None, None] + mf[:, 2, None, None] * _DX10 + mf[:, 3, None, None] * _DY10
        key = source_kf[g_all] * 16 + source_level[g_all]
        for k in np.unique(key).tolist():
            g = np.flatnonzero(key == k)
            img_s = sources[k // 16].pyramid[k % 16]
            inside = _inside(sx[g], sy[g], img_s.shape).all(axis=(1, 2))
            gg = g[inside]
            tm_ok[fi[gg]] = True
            t10[fi[gg]] = _bilinear(img_s, sx[gg], sy[gg])
        if point_cache is not None and cache_rows is not None:
            crow_f = cache_rows[gi_t[fi]]
            okf = tm_ok[fi]
            point_cache.level[crow_f] = np.where(okf, lvl[gi_t[fi]], -1)
            point_cache.minv[crow_f] = minv[fi]
            new_rows = crow_f[okf]
            t_new = t10[fi[okf]]
            point_cache.t10[new_rows] = t_new
            core_new = t_new[:, 1:9, 1:9].reshape(len(new_rows), PATCH_PIXELS)
            point_cache.core_zm[new_rows] = core_new - core_new.mean(axis=1, keepdims=True)
            point_cache.texture[new_rows] = np.nan
            point_cache.sampled += int(np.count_nonzero(okf))
    tpos = np.full(len(idx), -1, np.int64)  # row below idx -> template row
    rows_t = tr[tm_ok]
    tpos[rows_t] = np.arange(len(rows_t))
    crow_t: IntArray | None = None
    if point_cache is not None and cache_rows is not None:  # the templates' data as made with them
        crow_t = cache_rows[idx[rows_t]]
        core_zm = point_cache.core_zm[crow_t]
    else:
        core, gx, gy = _template_gradients(t10[tm_ok])
        core_zm = core - core.mean(axis=1, keepdims=True)
    if min_template_texture > 0.0 or min_template_isotropy > 0.0:
        if point_cache is not None and crow_t is not None:
            lam_min, lam_max = _cached_texture(point_cache, crow_t)
        else:
            lam_min, lam_max = template_texture(gx, gy)
        weak = (lam_min < min_template_texture) | (lam_min < min_template_isotropy * lam_max)  # per template row
        if len(weak):
            tpos[(tpos >= 0) & weak[np.maximum(tpos, 0)]] = -1

    # ZMSSD of every candidate, best and best distinct second per point.
    tp = tpos[pr]
    v = tp >= 0
    if not v.all():
        pr, ci, tp = pr[v], ci[v], tp[v]
    qx, qy = prep.corner_x[ci], prep.corner_y[ci]
    if len(pr_d):
        tp_d = tpos[pr_d]
        v = tp_d >= 0
        pr_d, qx_d, qy_d, tp_d = pr_d[v], qx_d[v], qy_d[v], tp_d[v]
    # The candidates' zero-mean patches, corners then dense pixels, made in place in one array (a dense search has
    # tens of thousands: no temporaries of that size beyond the templates' gather).
    n_c = len(ci)
    patches = np.empty((n_c + len(pr_d), PATCH_PIXELS))
    prep.corner_patches(ci, out=patches[:n_c])
    if len(pr_d):  # (none left when every densely searched template was too weak)
        _window_patches(prep, levels_here[pr_d], qx_d, qy_d, out=patches[n_c:])
        pr, tp = np.concatenate([pr, pr_d]), np.concatenate([tp, tp_d])
        qx, qy = np.concatenate([qx, qx_d]), np.concatenate([qy, qy_d])
    best = np.full(len(idx), np.inf)
    second = np.full(len(idx), np.inf)
    best_pos = np.zeros((len(idx), 2))
    if len(pr):
        diff = np.subtract(patches, core_zm[tp], out=patches)
        scores = np.einsum("ij,ij->i", diff, diff)
        # Best per point: sort by (point, score).
        order = np.lexsort((scores, pr))
        pr_s = pr[order]
        first = np.empty(len(pr_s), bool)
        first[0] = True
        np.not_equal(pr_s[1:], pr_s[:-1], out=first[1:])
        bi = order[first]
        bp = pr[bi]
        best[bp] = scores[bi]
        best_pos[bp, 0] = qx[bi]
        best_pos[bp, 1] = qy[bi]
        # Second: best among candidates at least MIN_SEPARATION from the best one.
        far = (qx - best_pos[pr, 0]) ** 2 + (qy - best_pos[pr, 1]) ** 2 >= MIN_SEPARATION_LEVEL_PX**2
        np.minimum.at(second, pr[far], scores[far])

    accept = (best <= max_score * PATCH_PIXELS) & (best < ambiguity_ratio * second)
    rows_found = np.flatnonzero(accept)
    gi = idx[rows_found]
    out.found[gi] = True
    out.score[gi] = best[rows_found] / PATCH_PIXELS
    out.second_score[gi] = second[rows_found] / PATCH_PIXELS
    pos = best_pos[rows_found].copy()
    conv = np.zeros(len(rows_found), bool)
    if subpixel and len(rows_found):
        if point_cache is not None and cache_rows is not None:
            core_f, gx_f, gy_f = _template_gradients(point_cache.t10[cache_rows[gi]])
        else:
            t = tpos[rows_found]
            core_f, gx_f, gy_f = core[t], gx[t], gy[t]
        G9, core9, good = _subpix_setup(core_f, gx_f, gy_f)
        pos, conv = _subpix_batch(
            prep, levels_here[rows_found], G9, core9, good, best_pos[rows_found], subpix_iterations
        )
    lv = levels_here[rows_found]
    out.uv[gi] = (pos + 0.5) * np.power(2.0, lv)[:, None] - 0.5
    out.subpixel[gi] = conv
    return out


def template_texture(gx: FloatArray, gy: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Texture of templates from their gradients (..., 64): the smaller and the larger eigenvalue of the structure
    tensor mean(g g^T) [grey level^2 per px^2] (the smaller is Shi-Tomasi's score). Both near 0 for a flat patch;
    for parallel stripes the smaller is small against the larger (no gradient along them: the aperture problem);
    only a patch with both large pins a 2-D position."""
    a = np.mean(gx * gx, axis=-1)
    b = np.mean(gx * gy, axis=-1)
    d = np.mean(gy * gy, axis=-1)
    half = np.sqrt(0.25 * (a - d) ** 2 + b * b)
    mid = 0.5 * (a + d)
    lam_min: FloatArray = mid - half
    lam_max: FloatArray = mid + half
    return lam_min, lam_max


@functools.lru_cache(maxsize=64)
def _offset_grid(rad: int) -> tuple[FloatArray, FloatArray]:
    """Integer offsets (x, y) of the (2 rad + 1)^2 square, x fastest (flat, read-only; cached per radius)."""
    off = np.arange(-rad, rad + 1, dtype=np.float64)
    ox, oy = (a.ravel() for a in np.meshgrid(off, off))
    ox.flags.writeable = False
    oy.flags.writeable = False
    return ox, oy


def _dense_candidates(
    prep: PreparedTarget,
    rows: IntArray,
    levels: IntArray,
    cx: FloatArray,
    cy: FloatArray,
    r_l: FloatArray,
    border_px: int,
) -> tuple[IntArray, FloatArray, FloatArray]:
    """Every integer pixel within radius `r_l` (level px) of the centres (cx, cy) of `rows`, at least `border_px`
    from the edge of the row's level: (row, x, y) per candidate."""
    if len(rows) == 0:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    rad = math.ceil(float(r_l[rows].max()))
    ox, oy = _offset_grid(rad)
    qx = np.rint(cx[rows])[:, None] + ox[None, :]
    qy = np.rint(cy[rows])[:, None] + oy[None, :]
    lv = levels[rows]
    b = float(max(border_px, PATCH_HALF))
    keep = (qx - cx[rows, None]) ** 2 + (qy - cy[rows, None]) ** 2 <= r_l[rows, None] ** 2
    keep &= (qx >= b) & (qy >= b)
    keep &= (qx <= prep.width[lv][:, None] - 1 - b) & (qy <= prep.height[lv][:, None] - 1 - b)
    r_i, k_i = np.nonzero(keep)
    return rows[r_i], qx[r_i, k_i], qy[r_i, k_i]


def _window_patches(
    prep: PreparedTarget, level: IntArray, x: FloatArray, y: FloatArray, out: FloatArray | None = None
) -> FloatArray:
    """(K, 64) zero-mean 8x8 target patches centred (template convention) on integer pixels (x, y) of `level`
    (into `out`, a C-contiguous (K, 64) float64 array, if given)."""
    r = prep.row0[level] + y.astype(np.int64) - PATCH_HALF
    pn = np.empty((len(x), PATCH_PIXELS)) if out is None else out
    pn[...] = prep.windows8[r, x.astype(np.int64) - PATCH_HALF].reshape(len(x), -1)
    pn -= pn.mean(axis=1, keepdims=True)
    return pn


@dataclass(frozen=True)
class PreparedTarget:
    """Per-frame data the batched search reuses across calls (coarse and fine stage): corners sorted by row per level;
    all pyramid levels on one float32 canvas with a common row stride (level L's pixel (x, y) is canvas row
    `row0[L] + y`, column x; `flat[offset[L] + y * stride + x]`) and sliding-window views of it (a window gather is
    one block copy per point); the corners of every level in one array sorted by (level, row) (`corner_key` =
    level * `_LEVEL_KEY` + y, with x, y, level and a patch-inside flag); and, made on first use, the zero-mean 8x8
    patch at each corner searched (float64, so scores equal `find_point`'s)."""

    pyramid: Sequence[Image]
    corners: Sequence[Corners]
    sorted_corners: list[tuple[FloatArray, FloatArray]]
    flat: npt.NDArray[np.float32]
    offset: IntArray
    row0: IntArray  # first canvas row of each level
    width: IntArray
    height: IntArray
    stride: int
    corner_key: FloatArray
    corner_x: FloatArray
    corner_y: FloatArray
    corner_level: IntArray
    corner_ok: BoolArray
    _patches: FloatArray
    _done: BoolArray
    windows8: npt.NDArray[np.float32]  # sliding 8x8 windows of the canvas: [r, c] is the window at row r, column c
    windows10x9: npt.NDArray[np.float32]  # sliding 10-row x 9-column windows (the sub-pixel refinement's)

    def corner_patches(self, ci: IntArray, out: FloatArray | None = None) -> FloatArray:
        """(len(ci), 64) zero-mean 8x8 patches at corners `ci` (indices into the combined corner arrays; each patch is
        made once per frame, on first use, and shared by every later search of the frame); into `out` if given."""
        todo = ci[~self._done[ci]]
        if len(todo):  # the distinct corners not made yet, ascending (np.unique's result, by a mask)
            mark = np.zeros(len(self._done), bool)
            mark[todo] = True
            need = mark.nonzero()[0]
            r = self.row0[self.corner_level[need]] + self.corner_y[need].astype(np.int64) - PATCH_HALF
            pn = self.windows8[r, self.corner_x[need].astype(np.int64) - PATCH_HALF].reshape(len(need), -1)
            pn = pn.astype(np.float64)
            pn -= pn.mean(axis=1, keepdims=True)
            self._patches[need] = pn
            self._done[need] = True
        if out is None:
            return self._patches[ci]
        np.take(self._patches, ci, axis=0, out=out)
        return out


def _windows(canvas: npt.NDArray[np.float32], rows: int, cols: int) -> npt.NDArray[np.float32]:
    """Read-only sliding rows x cols windows of a 2-D array: [r, c] is the window with top-left (r, c) (the view
    `np.lib.stride_tricks.sliding_window_view` makes, built directly: that function's checks cost more than the
    view, once per frame and window shape)."""
    h, w = canvas.shape
    s0, s1 = canvas.strides
    out: npt.NDArray[np.float32] = np.lib.stride_tricks.as_strided(
        canvas, (h - rows + 1, w - cols + 1, rows, cols), (s0, s1, s0, s1), writeable=False
    )
    return out


def prepare_target(pyramid: Sequence[Image], corners: Sequence[Corners]) -> PreparedTarget:
    n = min(len(pyramid), len(corners))
    stride = int(pyramid[0].shape[1]) if n else 0
    heights = [int(pyramid[i].shape[0]) for i in range(n)]
    rows0 = np.r_[0, np.cumsum(heights)[:-1]].astype(np.int64)
    canvas = np.zeros((int(sum(heights)) + 2, stride), np.float32)  # +2 rows: windows may reach below the last
    for i in range(n):
        h, w = pyramid[i].shape
        canvas[rows0[i] : rows0[i] + h, :w] = pyramid[i]
    sc = [_sorted_corners(corners[i]) for i in range(n)]
    cx = np.concatenate([x for x, _ in sc]) if n else np.zeros(0)
    cy = np.concatenate([y for _, y in sc]) if n else np.zeros(0)
    cl = np.concatenate([np.full(len(x), i, np.int64) for i, (x, _) in enumerate(sc)]) if n else np.zeros(0, np.int64)
    widths = np.array([pyramid[i].shape[1] for i in range(n)], np.int64)
    hs = np.array(heights, np.int64)
    ok = (cx >= PATCH_HALF) & (cy >= PATCH_HALF) & (cx <= widths[cl] - PATCH_HALF) & (cy <= hs[cl] - PATCH_HALF)
    return PreparedTarget(
        pyramid=pyramid[:n],
        corners=corners[:n],
        sorted_corners=sc,
        flat=canvas.reshape(-1),
        offset=rows0 * stride,
        row0=rows0,
        width=widths,
        height=hs,
        stride=stride,
        corner_key=cl * _LEVEL_KEY + cy,
        corner_x=cx,
        corner_y=cy,
        corner_level=cl,
        corner_ok=ok,
        _patches=np.empty((len(cx), PATCH_PIXELS)),
        _done=np.zeros(len(cx), bool),
        windows8=_windows(canvas, PATCH_SIZE, PATCH_SIZE),
        windows10x9=_windows(canvas, PATCH_SIZE + 2, PATCH_SIZE + 1),
    )


def _subpix_setup(
    core: FloatArray, gx: FloatArray, gy: FloatArray
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], BoolArray]:
    """The sub-pixel refinement's fixed part for K templates (core and gradients (K, 64)): the step matrix
    G = H^-1 J^T (K, 3, 72), the template (K, 72), both laid out 8 rows x 9 (zero 9th column, `_subpix_batch`), and
    whether H is invertible (K,). Row by row (the tracker's `PointCache` keeps it per template)."""
    k = len(core)
    # H = J^T J for J = [dT/dx, dT/dy, 1] = [[ha, hb, hc], [hb, hd, he], [hc, he, hf]], inverted in closed form
    # (adjugate / det: ~20 operations on (K,) arrays instead of a batched LAPACK call).
    ha = np.einsum("ij,ij->i", gx, gx)
    hb = np.einsum("ij,ij->i", gx, gy)
    hd = np.einsum("ij,ij->i", gy, gy)
    hc = gx.sum(axis=1)
    he = gy.sum(axis=1)
    hf = float(PATCH_PIXELS)
    a00, a01, a02 = hd * hf - he * he, hc * he - hb * hf, hb * he - hc * hd
    a11, a12, a22 = ha * hf - hc * hc, hb * hc - ha * he, ha * hd - hb * hb
    det = ha * a00 + hb * a01 + hc * a02
    good = np.abs(det) >= 1e-9
    inv_det = np.where(good, 1.0 / np.where(good, det, 1.0), 0.0)
    # Step = H^-1 J^T r; G = H^-1 J^T (K, 3, 64) is fixed (inverse compositional); row i of G is
    # Hinv[i, 0] gx + Hinv[i, 1] gy + Hinv[i, 2]. Laid out 8 x 9 (zero 9th column).
    # Hinv's columns 0, 1, 2 as (3 rows, K): all three rows of G in three broadcast operations.
    h0 = np.stack([a00, a01, a02]) * inv_det
    h1 = np.stack([a01, a11, a12]) * inv_det
    h2 = np.stack([a02, a12, a22]) * inv_det
    g = h0[:, :, None] * gx[None] + h1[:, :, None] * gy[None] + h2[:, :, None]  # (3, K, 64)
    g4 = np.zeros((k, 3, PATCH_SIZE, PATCH_SIZE + 1), np.float32)
    g4[:, :, :, :PATCH_SIZE] = g.transpose(1, 0, 2).reshape(k, 3, PATCH_SIZE, PATCH_SIZE)
    c3 = np.zeros((k, PATCH_SIZE, PATCH_SIZE + 1), np.float32)
    c3[:, :, :PATCH_SIZE] = core.reshape(k, PATCH_SIZE, PATCH_SIZE)
    return g4.reshape(k, 3, _W9), c3.reshape(k, _W9), good


def _subpix_batch(
    prep: PreparedTarget,
    level: IntArray,
    G9: npt.NDArray[np.float32],
    core9: npt.NDArray[np.float32],
    good: BoolArray,
    p0: FloatArray,
    iterations: int = SUBPIX_ITERATIONS,
) -> tuple[FloatArray, BoolArray]:
    """Vectorised `_subpix_single` over K points of any levels: their `_subpix_setup` (G9, core9, good) and start
    positions (K, 2) in level px. All 64 samples of a patch share one set of bilinear weights, so only the K positions
    are floored. Each iteration takes a window per point from the canvas' sliding-window view (one block copy per
    point, every level alike), interpolates the windows end to end as one flat array (horizontal, then vertical lerp)
    and works on 8 rows x 9 columns per patch whose 9th column is ignored (the template and the step matrix are zero
    there).

    Most points converge in 3-4 iterations and the last few iterate alone, so an iteration's cost is mostly its
    number of numpy calls (a few microseconds each), not its size: the points still iterating are kept compacted in
    two arrays (their numbers, their matrices), and the bounds check is skipped when every start lies more than the
    largest allowed shift inside the bounds (a point that moves farther stops)."""
    k = len(p0)
    windows = prep.windows10x9
    n_win = (PATCH_SIZE + 2) * (PATCH_SIZE + 1)
    p = p0.astype(np.float64).copy()
    conv = np.zeros(k, bool)
    a = np.flatnonzero(good)
    # Per active point (columns of st): x, y, brightness offset c, start x, start y, x bound, y bound, the canvas row
    # and column of a window's top-left corner less (y0, x0) (row0 - 4, -4), the point's index, and 1 if its start
    # is near enough to the bounds to need the bounds check. A position's 8x8 bilinear footprint stays inside when
    # x - 4 >= 0 and x + 3 < w - 1 (so x0 + 1 exists).
    lv = level[a]
    st = np.empty((len(a), 11))
    st[:, 0:2] = p[a]
    st[:, 2] = 0.0
    st[:, 3:5] = st[:, 0:2]
    st[:, 5] = prep.width[lv] - PATCH_HALF - 1
    st[:, 6] = prep.height[lv] - PATCH_HALF - 1
    st[:, 7] = prep.row0[lv] - PATCH_HALF
    st[:, 8] = -PATCH_HALF
    st[:, 9] = a
    # Per active point: the step matrix (3 x 72) and the template in the windows' flat 10 x 9 layout (90).
    n_g = 3 * _W9
    gc = np.zeros((len(a), n_g + n_win), np.float32)
    gc[:, :n_g] = G9[a].reshape(len(a), n_g)
    gc[:, n_g : n_g + _W9] = core9[a]
    margin = SUBPIX_MAX_SHIFT_LEVEL_PX + 0.01
    xy_start = st[:, 3:5]
    st[:, 10] = ~((xy_start >= PATCH_HALF + margin) & (xy_start + margin < st[:, 5:7])).all(axis=1)
    check = bool(st[:, 10].any())
    tol2 = SUBPIX_STEP_TOL_LEVEL_PX * SUBPIX_STEP_TOL_LEVEL_PX
    shift2 = SUBPIX_MAX_SHIFT_LEVEL_PX * SUBPIX_MAX_SHIFT_LEVEL_PX
    for it in range(iterations):
        if len(st) == 0:
            break
        if check:
            xy = st[:, 0:2]
            ins = (xy >= PATCH_HALF).all(axis=1) & (xy < st[:, 5:7]).all(axis=1)
            if not ins.all():
                st, gc = st[ins], gc[ins]
                if len(st) == 0:
                    break
                check = bool(st[:, 10].any())
        n = len(st)
        xy0 = np.floor(st[:, 0:2])
        # Per window entry: the x and y lerp weights and (from the second iteration) the brightness offset.
        wts = np.empty((3, n), np.float32)
        wts[0:2] = (st[:, 0:2] - xy0).T
        wts[2] = st[:, 2]
        wts_rep = wts.repeat(n_win, axis=1)
        # The 9x9 window around (x0, y0) as 81 flat entries (9 per row) plus 9 unused, from a 10x9 sliding window;
        # the windows end to end in one flat array w. Entry 90 k + 9 i + j (i, j < 9) of `hor` lerps columns j, j + 1
        # of window row i; entry 90 k + 9 i + j (i < 8) of `res` lerps rows i, i + 1 of that and subtracts the
        # template. The other entries mix neighbouring rows or windows and are never read: the arithmetic on the flat
        # arrays is one numpy loop per operation, several times faster than the same on (K, 81) row slices.
        rc = (xy0[:, ::-1] + st[:, 7:9]).astype(np.int64)
        w = windows[rc[:, 0], rc[:, 1]].reshape(-1)
        m = len(w) - 10  # entries of `res` computed (the last window's used ones end before)
        hor = np.subtract(w[1:], w[:-1])
        np.multiply(hor, wts_rep[0, :-1], out=hor)
        np.add(w[:-1], hor, out=hor)
        res = np.zeros((n, n_win), np.float32)
        e = res.reshape(-1)[:m]
        np.subtract(hor[PATCH_SIZE + 1 :], hor[:m], out=e)
        np.multiply(e, wts_rep[1, :m], out=e)
        np.add(hor[:m], e, out=e)
        np.subtract(res, gc[:, n_g:], out=res)
        r = res[:, :_W9]  # (K, 72): rows i, i + 1; column 8 unused
        if it == 0:
            st[:, 2] = (r.sum(axis=1) - r[:, PATCH_SIZE :: PATCH_SIZE + 1].sum(axis=1)) / PATCH_PIXELS
            np.subtract(e, st[:, 2].astype(np.float32).repeat(n_win)[:m], out=e)
        else:
            np.subtract(e, wts_rep[2, :m], out=e)
        step = np.einsum("kip,kp->ki", gc[:, :n_g].reshape(n, 3, _W9), r)
        st[:, 0:2] -= step[:, :2]
        st[:, 2] += step[:, 2]
        d = st[:, 0:2] - st[:, 3:5]
        dx, dy = d[:, 0], d[:, 1]
        moved = dx * dx + dy * dy > shift2
        sx, sy = step[:, 0], step[:, 1]
        stop = moved | (sx * sx + sy * sy < tol2)
        ki = (~stop).nonzero()[0]
        if len(ki) < n:
            dn = (stop & ~moved).nonzero()[0]
            if len(dn):
                fin = st.take(dn, axis=0)
                ad = fin[:, 9].astype(np.int64)
                conv[ad] = True
                p[ad] = fin[:, 0:2]
            st, gc = st.take(ki, axis=0), gc.take(ki, axis=0)
            if check:
                check = bool(st[:, 10].any())
    p[~conv] = p0[~conv]
    return p, conv


def point_arrays(
    points: Sequence[MapPoint],
) -> tuple[FloatArray, FloatArray, IntArray, FloatArray, IntArray]:
    """(p_world (N,3), normal_world (N,3), source_level (N,), source_uv (N,2), source_kf (N,)) of map points."""
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0, np.int64)
    return (
        np.array([p.p_world for p in points], dtype=np.float64),
        np.array([p.normal_world for p in points], dtype=np.float64),
        np.array([p.source_level for p in points], dtype=np.int64),
        np.array([p.source_uv for p in points], dtype=np.float64),
        np.array([p.source_kf for p in points], dtype=np.int64),
    )


def find_points(
    points: Sequence[MapPoint],
    sources: dict[int, Keyframe],
    target_pyramid: Sequence[Image],
    target_corners: Sequence[Corners],
    T_cam_world_target: FloatArray,
    camera_target: Camera,
    radius_px: float,
    uv_pred: FloatArray | None = None,
    max_score: float = DEFAULT_MAX_SCORE,
    *,
    subpixel: bool = True,
    ambiguity_ratio: float = AMBIGUITY_RATIO,
) -> list[Match | None]:
    """Batched `find_point` over many points (sources: keyframe id -> Keyframe for every point's source_kf);
    uv_pred: (N, 2) level-0 predictions or None (project). Same results as calling `find_point` per point."""
    pw, nw, sl, su, sk = point_arrays(points)
    res = find_points_arrays(
        pw,
        nw,
        sl,
        su,
        sk,
        sources,
        target_pyramid,
        target_corners,
        T_cam_world_target,
        camera_target,
        radius_px,
        uv_pred,
        max_score,
        subpixel=subpixel,
        ambiguity_ratio=ambiguity_ratio,
    )
    out: list[Match | None] = []
    for i in range(len(points)):
        if not res.found[i]:
            out.append(None)
            continue
        out.append(
            Match(
                uv=res.uv[i].copy(),
                level=int(res.level[i]),
                score=float(res.score[i]),
                second_score=float(res.second_score[i]),
                subpixel=bool(res.subpixel[i]),
            )
        )
    return out
