"""Bundle adjustment of the visual map in GTSAM (PTAM's Bundle), run by the mapper process and the initialiser.

Model. One `GenericProjectionFactorCal3_S2` per observation (keyframe k sees point j at level-0 pixel uv), measured
in *undistorted normalised coordinates* `camera.unproject(uv)` with the identity calibration `Cal3_S2(1, 1, 0, 0, 0)`,
so any lens model (the AR.Drone's FOV lens, EuRoC's radtan) goes through the same factor: the lens is applied once,
to the measurement, not inside the optimiser. The noise sigma is the level-pixel sigma mapped to normalised units:
    sigma_norm = sigma_px * 2^level * s(uv),   s(uv) = sqrt|det d(unproject)/d(uv)|  (~1/f at the image centre)
so a whitened residual of 1 is one level pixel everywhere in the (distorted) image. The level of an observation is
its point's `source_level` (the map stores no per-observation level; see the mapper's report). Pose variables are
`T_world_cam` (GTSAM's camera pose convention, camera z forward, x right, y down, as OpenCV and camera.py).

Robust cost. Two phases of Levenberg-Marquardt: Huber (convex, pulls a poor start in without letting outliers
dominate), then Tukey's biweight (redescending: gross outliers get weight 0, as in PTAM). Tukey alone stalls from a
poor start because every residual beyond its cut-off has zero gradient. LM is stepped one `iterate()` at a time and
`should_abort()` is polled between iterations (the mapper aborts a global BA when a keyframe waits); an aborted run
still writes back its last iterate (LM never accepts a step that raises the cost, so it is no worse than the start).

Gauge. A monocular map has 7 gauge freedoms (pose 6 + scale 1):
- Pose: keyframes that are not adjustable in this run (keyframes marked `fixed`, e.g. the first one, and in local
  BA the keyframes that only *see* the adjusted points) are not variables at all: their observations become
  `TriangulationFactorCal3_S2` factors on a fixed camera, so they are held exactly and never written back. (Holding
  them as variables with a strong prior was tried first: the prior's 1e12 information next to the measurements'
  ~1e5 ruined the conditioning, and on the shallow college-room scene LM stopped after one iteration 0.5 deg from the
  optimum in the pan/depth valley of a two-view problem.) If no keyframe in the problem is fixed, the lowest-id
  adjustable one is held.
- Scale: if the held keyframes do not already fix it (fewer than two distinct held camera centres), the distance d
  between the held centre c_a and the lowest-id adjustable keyframe b is kept: a soft `RangeFactor3D` between b and
  a Point3 anchor variable at c_a (both with sigma `scale_sigma_rel` x d, soft for the same conditioning reason), and
  after the solve the adjusted keyframe centres and points are scaled about c_a so that |c_b - c_a| = d exactly (the
  problem is invariant to that similarity, so the reprojection errors do not change). In the usual map that is
  keyframe 1's distance from keyframe 0: the known initialisation baseline, so the map stays metric. A range (not a
  prior on one coordinate of the translation) because it does not care in which direction the drone moved and
  leaves the direction free for the optimiser.
- With keyframe culling (mapper.py `cull_keyframes`) the first keyframe is never removed (it is `fixed`: the pose
  gauge stays where the map's origin is), but keyframe 1 may be. The scale gauge then moves to the lowest-id
  adjustable keyframe left, at the distance from keyframe 0 the map gives it at that moment: the map keeps the scale
  it had (every solve holds the current distance), it is not re-derived from the images.

Rotation priors. An adjustable keyframe with a `rotation_prior` (R_world_cam, sigma: the navdata attitude at the
second init keyframe) gets a `PoseRotationPrior3D` on its rotation: two views of a far scene leave a valley between
a small rotation and the translation's direction, and the images alone settle in it where their small systematic
track errors put them (gymnasium, 20 cm: 2-7 deg off the true direction from a start 0.4-1.7 deg off).

After the solve, `cull_outliers` drops observations reprojecting worse than `cull_sigmas` level sigmas and marks
points bad that lie behind a camera observing them, lost their source observation, or kept fewer than
`min_observations` observations; bad points are removed from the map.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import gtsam  # no type stubs: mypy's ignore_missing_imports (pyproject) covers it
import numpy as np
import numpy.typing as npt
from gtsam.symbol_shorthand import X

from services.vision.map import Camera, Map
from services.vision.mapper_config import BundleConfig
from services.vision.se3 import transform

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

_CAL = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)
_SCALE_BIN = 0.01  # noise models are shared between measurements whose s(uv) agree within 1 %


@dataclass
class BundleResult:
    """What one bundle adjustment did. RMS errors are over every measurement in the problem, level-0 px."""

    initial_rms_px: float = math.nan
    final_rms_px: float = math.nan
    final_inlier_rms_px: float = math.nan  # RMS over the measurements that survived culling
    iterations: int = 0  # LM iterations, both phases
    huber_iterations: int = 0
    tukey_iterations: int = 0
    aborted: bool = False
    time_ms: float = 0.0
    n_keyframes: int = 0  # in the problem (adjustable + held)
    n_adjustable: int = 0
    n_points: int = 0
    n_measurements: int = 0
    initial_cost: float = math.nan  # GTSAM's robust cost (0.5 sum rho)
    final_cost: float = math.nan
    culled_observations: int = 0
    culled_points: int = 0
    scale_gauge: str = ""  # how the scale was held: "range k0-k1", "held keyframes", "none"


@dataclass
class _Problem:
    kf_ids: list[int]  # keyframes in the problem
    adjustable: set[int]
    point_ids: list[int]
    m_kf: IntArray  # per measurement: keyframe id
    m_pid: IntArray  # per measurement: point id
    m_uv: FloatArray  # (M, 2) level-0 px
    m_xy: FloatArray  # (M, 2) undistorted normalised
    m_scale: FloatArray  # (M,) normalised units per pixel
    m_level: IntArray


def unproject_with_scale(camera: Camera, uv: npt.ArrayLike, h_px: float = 0.5) -> tuple[FloatArray, FloatArray]:
    """Undistorted normalised coordinates of pixels and the local scale sqrt|det J| of the unprojection
    [normalised units per px] (central differences of `h_px`)."""
    px = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    xy = camera.unproject(px)
    du = np.array([h_px, 0.0])
    dv = np.array([0.0, h_px])
    jx = (camera.unproject(px + du) - camera.unproject(px - du)) / (2 * h_px)
    jy = (camera.unproject(px + dv) - camera.unproject(px - dv)) / (2 * h_px)
    det = jx[:, 0] * jy[:, 1] - jx[:, 1] * jy[:, 0]
    scale: FloatArray = np.sqrt(np.abs(det))
    return xy, scale


def pose3(T: npt.ArrayLike) -> gtsam.Pose3:
    M = np.asarray(T, dtype=np.float64)
    return gtsam.Pose3(gtsam.Rot3(M[:3, :3]), M[:3, 3].copy())


def _collect(m: Map, adjustable: set[int], point_ids: Iterable[int] | None) -> _Problem:
    candidates = m.points.keys() if point_ids is None else point_ids
    pids: list[int] = []
    for pid in candidates:
        p = m.points.get(pid)
        if p is None or p.bad:
            continue
        obs = [k for k in p.observations if k in m.keyframes]
        if len(obs) < 2 or not any(k in adjustable for k in obs):
            continue
        pids.append(pid)
    kf_set: set[int] = set(adjustable)
    rows_kf: list[int] = []
    rows_pid: list[int] = []
    rows_uv: list[FloatArray] = []
    rows_level: list[int] = []
    for pid in pids:
        p = m.points[pid]
        for k, uv in p.observations.items():
            if k not in m.keyframes:
                continue
            kf_set.add(k)
            rows_kf.append(k)
            rows_pid.append(pid)
            rows_uv.append(uv)
            rows_level.append(p.source_level)
    m_kf = np.array(rows_kf, dtype=np.int64)
    m_uv = np.array(rows_uv, dtype=np.float64).reshape(-1, 2)
    m_xy = np.full_like(m_uv, np.nan)
    m_scale = np.full(len(m_kf), np.nan)
    for k in sorted(set(rows_kf)):
        sel = m_kf == k
        m_xy[sel], m_scale[sel] = unproject_with_scale(m.keyframes[k].camera, m_uv[sel])
    good = np.all(np.isfinite(m_xy), axis=1) & np.isfinite(m_scale) & (m_scale > 0)
    return _Problem(
        kf_ids=sorted(kf_set),
        adjustable=set(adjustable),
        point_ids=pids,
        m_kf=m_kf[good],
        m_pid=np.array(rows_pid, dtype=np.int64)[good],
        m_uv=m_uv[good],
        m_xy=m_xy[good],
        m_scale=m_scale[good],
        m_level=np.array(rows_level, dtype=np.int64)[good],
    )


def pixel_errors(m: Map, m_kf: IntArray, m_pid: IntArray, m_uv: FloatArray) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """Reprojection error [level-0 px] of each measurement with the map's current poses and points, and whether the
    point is in front of the camera. Points behind the camera get an infinite error."""
    err = np.full(len(m_kf), np.inf)
    front = np.zeros(len(m_kf), dtype=bool)
    if len(m_kf) == 0:
        return err, front
    pts = np.array([m.points[int(i)].p_world for i in m_pid])
    for k in np.unique(m_kf):
        sel = m_kf == k
        kf = m.keyframes[int(k)]
        p_cam = transform(kf.T_cam_world, pts[sel])
        uv = kf.camera.project(p_cam)
        e = np.linalg.norm(uv - m_uv[sel], axis=1)
        ok = p_cam[:, 2] > 0
        front[sel] = ok
        err[sel] = np.where(ok & np.isfinite(e), e, np.inf)
    return err, front


def _rms(err: FloatArray) -> float:
    if len(err) == 0:
        return math.nan
    finite = np.where(np.isfinite(err), err, 1e3)  # behind-camera measurements count as 1000 px
    return float(np.sqrt(np.mean(finite**2)))


_P0 = 1 << 40  # point j's key: _P0 + j (plain integers below 2^53, far from the X(i) pose symbols)
_ANCHOR = _P0 - 1  # the scale gauge's anchor point


def _noise_keys(prob: _Problem) -> tuple[IntArray, dict[int, tuple[int, float]]]:
    """Per measurement an index into shared noise models; index -> (level, normalised sigma per level-0 px)."""
    b = np.round(np.log(prob.m_scale) / _SCALE_BIN).astype(np.int64)
    code = prob.m_level * 100_000 + (b + 50_000)
    uniq, inv = np.unique(code, return_inverse=True)
    table = {i: (int(c // 100_000), math.exp((int(c % 100_000) - 50_000) * _SCALE_BIN)) for i, c in enumerate(uniq)}
    return inv.astype(np.int64), table


def _build_graph(
    prob: _Problem,
    m: Map,
    config: BundleConfig,
    robust: Callable[[gtsam.noiseModel.Base], gtsam.noiseModel.Base],
    held: list[int],
    scale_pair: tuple[int, int, float] | None,
) -> gtsam.NonlinearFactorGraph:
    graph = gtsam.NonlinearFactorGraph()
    idx, table = _noise_keys(prob)
    models = [robust(gtsam.noiseModel.Isotropic.Sigma(2, config.sigma_px * (1 << lv) * s)) for lv, s in table.values()]
    # Adjustable keyframes: one C++ call per (keyframe, noise model) group, gtsam.utilities.insertProjectionFactors
    # (one pose key, many point keys passed as float64: point keys stay below 2^53, exact).
    pkeys = (prob.m_pid + _P0).astype(np.float64)
    is_adj = np.isin(prob.m_kf, list(prob.adjustable))
    group = prob.m_kf * (len(models) + 1) + idx
    sel = np.flatnonzero(is_adj)
    order = sel[np.argsort(group[sel], kind="stable")]
    g_sorted = group[order]
    starts = np.r_[0, np.flatnonzero(np.diff(g_sorted)) + 1] if len(order) else np.zeros(0, np.int64)
    ends = np.r_[starts[1:], len(order)] if len(order) else np.zeros(0, np.int64)
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        rows = order[a:b]
        r0 = int(rows[0])
        gtsam.utilities.insertProjectionFactors(
            graph,
            X(int(prob.m_kf[r0])),
            pkeys[rows],
            np.ascontiguousarray(prob.m_xy[rows].T),
            models[int(idx[r0])],
            _CAL,
        )
    # Held keyframes: fixed cameras, the point is the only variable.
    held_sel = np.flatnonzero(~is_adj)
    rows_by_kf = {int(k): held_sel[prob.m_kf[held_sel] == k] for k in np.unique(prob.m_kf[held_sel])}
    for k in held:
        held_rows = rows_by_kf.get(k)
        if held_rows is None:
            continue
        cam = gtsam.PinholeCameraCal3_S2(pose3(m.keyframes[k].T_world_cam), _CAL)
        for r in held_rows.tolist():
            graph.add(gtsam.TriangulationFactorCal3_S2(cam, prob.m_xy[r], models[int(idx[r])], int(pkeys[r])))
    for k in sorted(prob.adjustable):
        rp = m.keyframes[k].rotation_prior
        if rp is not None:
            graph.add(gtsam.PoseRotationPrior3D(X(k), gtsam.Rot3(rp[0]), gtsam.noiseModel.Isotropic.Sigma(3, rp[1])))
    if scale_pair is not None:
        a, b, d = scale_pair
        nm = gtsam.noiseModel.Isotropic.Sigma(1, config.scale_sigma_rel * d)
        graph.add(gtsam.RangeFactor3D(X(b), _ANCHOR, d, nm))
        graph.add(
            gtsam.PriorFactorPoint3(
                _ANCHOR, m.keyframes[a].centre, gtsam.noiseModel.Isotropic.Sigma(3, config.scale_sigma_rel * d)
            )
        )
    return graph


def _schur_ordering(values: gtsam.Values) -> gtsam.Ordering:
    """Every point key (the scale anchor's and _P0 + j), then every pose key (the X(i) symbols, far above)."""
    keys = list(values.keys())
    x0 = X(0)
    order = gtsam.Ordering()
    for k in [k for k in keys if k < x0] + [k for k in keys if k >= x0]:
        order.push_back(k)
    return order


def _run_phase(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    max_iterations: int,
    config: BundleConfig,
    should_abort: Callable[[], bool] | None,
) -> tuple[gtsam.Values, int, bool, float, float]:
    params = gtsam.LevenbergMarquardtParams()
    params.setlambdaInitial(config.lambda_initial)
    params.setMaxIterations(max_iterations)
    # Points first, then the poses: the Schur-complement order of bundle adjustment (every point is a leaf joined
    # only to the poses that see it), given instead of COLAMD's, with sequential Cholesky. [measured] 5 keyframes x
    # 1000 points, local BA, CPU time, medians of 11 interleaved pairs, three runs on the loaded machine: 100, 114,
    # 141 ms against 119, 127, 166 ms with GTSAM's default (multifrontal Cholesky, COLAMD ordering); the same
    # iterations and final error (0.580 px).
    params.setLinearSolverType("SEQUENTIAL_CHOLESKY")
    params.setOrdering(_schur_ordering(values))
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    start = prev = opt.error()
    n = 0
    aborted = False
    while n < max_iterations:
        if should_abort is not None and should_abort():
            aborted = True
            break
        opt.iterate()
        n += 1
        err = opt.error()
        if prev - err <= config.relative_error_tol * max(prev, 1e-300) or err <= 1e-12:
            break
        if opt.lambda_() >= params.getlambdaUpperBound():
            break
        prev = err
    return opt.values(), n, aborted, start, opt.error()


def bundle_adjust(
    m: Map,
    adjustable: Iterable[int] | None = None,
    *,
    config: BundleConfig | None = None,
    should_abort: Callable[[], bool] | None = None,
    point_ids: Iterable[int] | None = None,
    cull: bool = True,
) -> BundleResult:
    """Adjust the poses of `adjustable` keyframes (default: every keyframe not marked fixed: global BA) and every
    good point observed by one of them (optionally only `point_ids`), holding the other keyframes that observe those
    points. Writes the result into the map (version + 1) and, with `cull`, removes outliers (see module docstring)."""
    cfg = config or BundleConfig()
    t0 = time.perf_counter()
    ids = m.keyframes.keys() if adjustable is None else adjustable
    adj = {int(k) for k in ids if k in m.keyframes and not m.keyframes[k].fixed}
    res = BundleResult()
    if not adj:
        res.time_ms = (time.perf_counter() - t0) * 1e3
        return res
    prob = _collect(m, adj, point_ids)
    held = [k for k in prob.kf_ids if k not in adj]
    if not held:
        anchor = min(adj)
        adj.discard(anchor)
        prob.adjustable = set(adj)
        held = [anchor]
    # Scale gauge: do the held keyframes fix it?
    centres = np.array([m.keyframes[k].centre for k in held])
    spread = float(np.max(np.linalg.norm(centres - centres[0], axis=1))) if len(held) > 1 else 0.0
    scale_pair: tuple[int, int, float] | None = None
    if adj and spread < 1e-6:
        a, b = min(held), min(adj)
        d = float(np.linalg.norm(m.keyframes[b].centre - m.keyframes[a].centre))
        if d > 1e-9:
            scale_pair = (a, b, d)
            res.scale_gauge = f"range {a}-{b}"
        else:
            res.scale_gauge = "none"
    else:
        res.scale_gauge = "held keyframes"
    res.n_keyframes = len(prob.kf_ids)
    res.n_adjustable = len(adj)
    res.n_points = len(prob.point_ids)
    res.n_measurements = len(prob.m_kf)
    err0, _ = pixel_errors(m, prob.m_kf, prob.m_pid, prob.m_uv)
    res.initial_rms_px = _rms(err0)
    if res.n_points == 0 or not adj:
        res.final_rms_px = res.initial_rms_px
        res.final_inlier_rms_px = res.initial_rms_px
        res.time_ms = (time.perf_counter() - t0) * 1e3
        return res

    values = gtsam.Values()
    for k in sorted(adj):
        values.insert(X(k), pose3(m.keyframes[k].T_world_cam))
    if scale_pair is not None:
        values.insert(_ANCHOR, m.keyframes[scale_pair[0]].centre.copy())
    for pid in prob.point_ids:
        values.insert(_P0 + pid, m.points[pid].p_world.copy())

    def huber(base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_k), base)

    def tukey(base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Tukey.Create(cfg.tukey_k), base)

    graph = _build_graph(prob, m, cfg, huber, held, scale_pair)
    values, n1, aborted, c0, c1 = _run_phase(graph, values, cfg.huber_iterations, cfg, should_abort)
    res.initial_cost, res.final_cost = c0, c1
    res.huber_iterations = n1
    if not aborted and cfg.tukey_iterations > 0:
        graph_t = _build_graph(prob, m, cfg, tukey, held, scale_pair)
        values, n2, aborted, _, c2 = _run_phase(graph_t, values, cfg.tukey_iterations, cfg, should_abort)
        res.tukey_iterations = n2
        res.final_cost = c2
    res.iterations = res.huber_iterations + res.tukey_iterations
    res.aborted = aborted

    # Write back.
    for k in adj:
        m.keyframes[k].T_world_cam = values.atPose3(X(k)).matrix()
    for pid in prob.point_ids:
        m.points[pid].p_world = np.asarray(values.atPoint3(_P0 + pid), dtype=np.float64).reshape(3).copy()
    if scale_pair is not None:
        # Make the scale gauge exact: scale the adjusted geometry about the held centre (a gauge transformation).
        a, b, d = scale_pair
        ca = m.keyframes[a].centre
        s_fix = d / max(float(np.linalg.norm(m.keyframes[b].centre - ca)), 1e-300)
        for k in adj:
            T = m.keyframes[k].T_world_cam
            T[:3, 3] = ca + s_fix * (T[:3, 3] - ca)
        for pid in prob.point_ids:
            m.points[pid].p_world = ca + s_fix * (m.points[pid].p_world - ca)
    m.version += 1

    err1, front1 = pixel_errors(m, prob.m_kf, prob.m_pid, prob.m_uv)
    res.final_rms_px = _rms(err1)
    if cull:
        n_obs, n_pts, _, kept_rows = _cull(m, cfg, prob.point_ids, prob.m_kf, prob.m_pid, err1, front1)
        res.culled_observations, res.culled_points = n_obs, n_pts
        res.final_inlier_rms_px = _rms(err1[kept_rows]) if kept_rows.any() else math.nan
    else:
        res.final_inlier_rms_px = res.final_rms_px
    res.time_ms = (time.perf_counter() - t0) * 1e3
    return res


def cull_outliers(
    m: Map, config: BundleConfig | None = None, point_ids: Iterable[int] | None = None
) -> tuple[int, int, int]:
    """Drop observations reprojecting worse than `cull_sigmas` level sigmas; mark points bad that are behind a camera
    that observes them, lost their source observation or kept fewer than `min_observations`; remove bad points.
    Returns (observations dropped, points removed, points kept)."""
    cfg = config or BundleConfig()
    pids = [p for p in (m.points.keys() if point_ids is None else point_ids) if p in m.points]
    rows_kf: list[int] = []
    rows_pid: list[int] = []
    rows_uv: list[FloatArray] = []
    for pid in pids:
        for k, uv in m.points[pid].observations.items():
            if k in m.keyframes:
                rows_kf.append(k)
                rows_pid.append(pid)
                rows_uv.append(uv)
    m_kf = np.array(rows_kf, dtype=np.int64)
    m_pid = np.array(rows_pid, dtype=np.int64)
    err, front = pixel_errors(m, m_kf, m_pid, np.array(rows_uv, dtype=np.float64).reshape(-1, 2))
    dropped, removed, kept, _ = _cull(m, cfg, pids, m_kf, m_pid, err, front)
    return dropped, removed, kept


def _cull(
    m: Map,
    cfg: BundleConfig,
    pids: list[int],
    m_kf: IntArray,
    m_pid: IntArray,
    err: FloatArray,
    front: npt.NDArray[np.bool_],
) -> tuple[int, int, int, npt.NDArray[np.bool_]]:
    """`cull_outliers` on precomputed errors; also returns which measurement rows survived."""
    levels = np.array([m.points[int(p)].source_level for p in m_pid], dtype=np.int64)
    limit = cfg.cull_sigmas * cfg.sigma_px * np.left_shift(1, levels).astype(np.float64)
    drop = front & ~(err <= limit)
    for p in set(m_pid[~front].tolist()):
        m.points[p].bad = True
    for k, p in zip(m_kf[drop].tolist(), m_pid[drop].tolist(), strict=True):
        pt = m.points[p]
        pt.observations.pop(k, None)
        if k == pt.source_kf:
            pt.bad = True
    dropped = int(drop.sum())
    for pid in pids:
        pt = m.points[pid]
        live = sum(1 for k in pt.observations if k in m.keyframes)
        if live < cfg.min_observations or pt.source_kf not in pt.observations:
            pt.bad = True
    bad = np.array([m.points[int(p)].bad for p in m_pid], dtype=bool)
    kept_rows = ~drop & ~bad
    removed = m.remove_bad_points()
    if dropped:
        m.version += 1
    kept = sum(1 for p in pids if p in m.points)
    return dropped, removed, kept, kept_rows


def local_keyframes(m: Map, kf_id: int, n_neighbours: int) -> list[int]:
    """The keyframe and its `n_neighbours` nearest adjustable (not fixed) keyframes by camera-centre distance."""
    kf = m.keyframes[kf_id]
    ranked = sorted(
        (float(np.linalg.norm(o.centre - kf.centre)), k) for k, o in m.keyframes.items() if k != kf_id and not o.fixed
    )
    return [kf_id] + [k for _, k in ranked[:n_neighbours]]


def local_bundle_adjust(
    m: Map,
    kf_id: int,
    *,
    config: BundleConfig | None = None,
    should_abort: Callable[[], bool] | None = None,
) -> BundleResult:
    """PTAM's local BA: the keyframe and its nearest `local_neighbours` adjustable keyframes move, with every point
    they see; the other keyframes that see those points are held."""
    cfg = config or BundleConfig()
    return bundle_adjust(m, local_keyframes(m, kf_id, cfg.local_neighbours), config=cfg, should_abort=should_abort)


def global_bundle_adjust(
    m: Map, *, config: BundleConfig | None = None, should_abort: Callable[[], bool] | None = None
) -> BundleResult:
    """Every keyframe not marked fixed and every point."""
    return bundle_adjust(m, None, config=config, should_abort=should_abort)
