"""The mapper (PTAM's MapMaker): grows and refines the map from keyframes; the core of the mapper process.

`Mapper(map, config)` owns the authoritative map (initialised by init.py). Per keyframe, `add_keyframe(kf)` with its
tracked pose (and optionally the tracker's measurements of existing points in it):
1. re-find existing map points in the new keyframe: every good point it does not measure yet, projected with the
   keyframe's pose, visible (in front, inside the image, seen within `refind_max_view_angle_deg` of its source
   view), searched with its warped source patch (`patch.find_points`, shared with the tracker) around the
   projection; found (sub-pixel converged) points gain an observation;
2. new points: the FAST corners of each pyramid level of the new keyframe that are not near an existing measurement,
   best Shi-Tomasi score first (`max_new_points_per_level` of them), are searched along their epipolar curve in the
   nearest keyframe (unless it is nearer than `epipolar_min_baseline_ratio` x the median depth: ORB-SLAM's rule)
   between median depth / `depth_range_factor` and median depth x `depth_range_factor` (the median
   depth of the points the new keyframe sees), all of a level together (epipolar.py `epipolar_search_batch`),
   triangulated and checked, then accepted best corner first, each new point excluding the corners near it from
   the rest (as a one-at-a-time search would); each new point's patch is the new keyframe's
   (source_kf = the new keyframe, source_level = the corner's level);
3. the new points are re-found in up to `refind_neighbours` further nearby keyframes (PTAM's ReFindNewlyMade);
4. local bundle adjustment (bundle.py): the new keyframe and its 4 nearest adjustable keyframes move, the other
   keyframes that see their points are held; outliers culled;
5. keyframe culling (`cull_keyframes`, ORB-SLAM's KeyFrameCulling), so a hovering drone that keeps adding keyframes
   keeps a bounded map: while some keyframe other than a fixed one and the `keyframe_keep_newest` newest has at
   least `keyframe_redundancy` of its points observed by `keyframe_redundant_observers` other keyframes, the most
   redundant is removed (`Map.remove_keyframe`: its observations go, its points' patches move to the nearest
   observing keyframe, points left with too few observations go); above `max_keyframes` the most redundant goes
   regardless. (ORB-SLAM also asks the other observations to be at the same or a finer scale; the map keeps no
   per-observation level, so it is not checked.)
`run_idle(should_abort)` runs a global bundle adjustment when the map changed since the last one (aborted between LM
iterations when `should_abort()` says a keyframe waits) and culls points the tracker often fails to find (PTAM's bad
points): the tracker's counts since its last report (`vision/stats`) are added up by `add_tracker_stats`, and
`cull_tracker_outliers` removes points with n_found / n_attempted below `cull_min_found_ratio` after
`cull_min_attempts` searches (mapper_core.py runs it as each report arrives).

Versions: `map.version` grows with every change (keyframes, points, BA write-backs, culling); `map_update()` turns the
map into the `vision/map` message (mapsync.map_to_update: positions, patch sources and normals per point, keyframe
poses) with the version and reset counter, so the tracker's mirror knows what it has.

Conventions as in map.py: world frame z up, `T_world_cam`, level-0 pixels unless `_level`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import cv2
import msgspec
import numpy as np
import numpy.typing as npt

from schemas.map_update import MapUpdate
from services.vision.bundle import BundleResult, global_bundle_adjust, local_bundle_adjust
from services.vision.epipolar import epipolar_search_batch
from services.vision.features import Corners, detect_fast, zero_to_level
from services.vision.map import Keyframe, Map, MapPoint
from services.vision.mapper_config import MapperConfig
from services.vision.mapsync import map_to_update
from services.vision.patch import find_points
from services.vision.se3 import transform

FloatArray = npt.NDArray[np.float64]
MapEvent = Literal["snapshot", "init", "init_failed", "keyframe", "bundle", "reset", "cull"]


@dataclass
class KeyframeReport:
    """What `add_keyframe` did."""

    kf_id: int
    n_tracker_measurements: int = 0  # observations handed in by the tracker
    n_refind_attempted: int = 0
    n_refound: int = 0  # existing points found in the new keyframe
    n_candidates: int = 0  # corners tried by epipolar search
    n_new_points: int = 0
    n_new_refound: int = 0  # extra observations of the new points in other keyframes
    target_kf: int | None = None  # keyframe the epipolar search used
    ba: BundleResult | None = None
    culled_keyframes: list[int] = field(default_factory=list)  # removed by keyframe culling after the insertion
    culled_points: int = 0  # points removed with them (too few observations left)
    time_ms: float = 0.0
    stages_ms: dict[str, float] = field(default_factory=dict)


def _ensure_corners(kf: Keyframe, fast_threshold: int = 12, per_level: int = 1500) -> None:
    if len(kf.corners) >= len(kf.pyramid):
        return
    kf.corners = [
        detect_fast(im, fast_threshold, border_px=8, max_corners=max(10, per_level >> lv), grid_px=max(8, 32 >> lv))
        for lv, im in enumerate(kf.pyramid)
    ]


class Mapper:
    """Keyframe insertion, epipolar search, local/global BA and culling on one map (see the module docstring)."""

    def __init__(self, map: Map, config: MapperConfig | None = None):
        self.map = map
        self.config = config or MapperConfig()
        self._global_ba_version = -1  # map version right after the last complete global BA
        self.last_global_ba: BundleResult | None = None
        self.history: list[tuple[int, str]] = []  # (map version, event) after every change, newest last

    @property
    def version(self) -> int:
        return self.map.version

    def _log(self, event: str) -> None:
        self.history.append((self.map.version, event))
        del self.history[:-100]

    # --- keyframes --------------------------------------------------------------------------------------------------

    def add_keyframe(
        self,
        kf: Keyframe,
        measurements: Mapping[int, npt.ArrayLike] | None = None,
        *,
        should_abort: Callable[[], bool] | None = None,
        local_ba: bool = True,
    ) -> KeyframeReport:
        """Insert a keyframe with its tracked pose; `measurements`: point id -> level-0 px the tracker found it at."""
        t0 = time.perf_counter()
        cfg = self.config
        m = self.map
        if kf.id in m.keyframes:
            raise ValueError(f"keyframe {kf.id} already in the map")
        if not m.keyframes:
            raise ValueError("the map is empty: initialise it first (init.py)")
        _ensure_corners(kf)
        rep = KeyframeReport(kf.id)
        m.add_keyframe(kf)
        for pid, uv in (measurements or {}).items():
            p = m.points.get(pid)
            if p is not None and not p.bad:
                p.observations[kf.id] = np.asarray(uv, dtype=np.float64).reshape(2).copy()
                rep.n_tracker_measurements += 1

        t1 = time.perf_counter()
        pts = [p for p in m.points.values() if not p.bad and kf.id not in p.observations]
        rep.n_refind_attempted, rep.n_refound = self._refind(kf, pts)
        rep.stages_ms["refind"] = (time.perf_counter() - t1) * 1e3

        t2 = time.perf_counter()
        target = self._epipolar_target(kf)
        new_points: list[MapPoint] = []
        if target is not None:
            rep.target_kf = target.id
            baseline = float(np.linalg.norm(kf.centre - target.centre))
            if baseline >= cfg.epipolar_min_baseline_ratio * self._depth_range(kf)[2]:
                new_points, rep.n_candidates = self._add_new_points(kf, target)
        rep.n_new_points = len(new_points)
        rep.stages_ms["epipolar"] = (time.perf_counter() - t2) * 1e3

        t3 = time.perf_counter()
        others = [k for k in m.nearest_keyframes(kf.T_world_cam, cfg.refind_neighbours + 2, exclude=kf.id)]
        others = [k for k in others if target is None or k != target.id][: cfg.refind_neighbours]
        for k in others:
            rep.n_new_refound += self._refind(m.keyframes[k], [p for p in new_points if p.id in m.points])[1]
        rep.stages_ms["refind_new"] = (time.perf_counter() - t3) * 1e3
        self._log(f"keyframe {kf.id}")

        if local_ba:
            t4 = time.perf_counter()
            rep.ba = local_bundle_adjust(m, kf.id, config=cfg.bundle, should_abort=should_abort)
            rep.stages_ms["local_ba"] = (time.perf_counter() - t4) * 1e3
            self._log(f"local BA {kf.id}")
        t5 = time.perf_counter()
        rep.culled_keyframes, rep.culled_points = self.cull_keyframes()
        rep.stages_ms["cull_keyframes"] = (time.perf_counter() - t5) * 1e3
        rep.time_ms = (time.perf_counter() - t0) * 1e3
        return rep

    def keyframe_redundancy(self) -> dict[int, float]:
        """Per keyframe, the fraction of the good points it observes that at least `keyframe_redundant_observers`
        other keyframes observe too (1.0 for a keyframe that observes none: it holds nothing up)."""
        m = self.map
        need = self.config.keyframe_redundant_observers + 1  # observers including the keyframe itself
        seen: dict[int, int] = dict.fromkeys(m.keyframes, 0)
        redundant: dict[int, int] = dict.fromkeys(m.keyframes, 0)
        for p in m.points.values():
            if p.bad:
                continue
            obs = [k for k in p.observations if k in seen]
            many = len(obs) >= need
            for k in obs:
                seen[k] += 1
                redundant[k] += many
        return {k: (redundant[k] / seen[k] if seen[k] else 1.0) for k in m.keyframes}

    def cullable_keyframes(self) -> list[int]:
        """Keyframes keyframe culling may remove: not fixed, not the first (lowest id), not among the newest."""
        ids = sorted(self.map.keyframes)
        keep = set(ids[:1]) | set(ids[-self.config.keyframe_keep_newest :])
        return [k for k in ids if k not in keep and not self.map.keyframes[k].fixed]

    def cull_keyframes(self) -> tuple[list[int], int]:
        """Remove redundant keyframes, most redundant first, then the most redundant beyond `max_keyframes` (see the
        module docstring). Returns (removed keyframe ids, points removed with them)."""
        cfg = self.config
        removed: list[int] = []
        n_points = 0
        while True:
            candidates = self.cullable_keyframes()
            if not candidates:
                break
            over_cap = len(self.map.keyframes) > cfg.max_keyframes
            if not cfg.keyframe_culling and not over_cap:
                break
            red = self.keyframe_redundancy()
            # Most redundant first; ties: the oldest (its view is the most likely to have been superseded).
            k = max(candidates, key=lambda k: (red[k], -k))
            if not over_cap and red[k] < cfg.keyframe_redundancy:
                break
            n, _ = self.map.remove_keyframe(k, cfg.bundle.min_observations)
            n_points += n
            removed.append(k)
        if removed:
            self._log(f"culled keyframes {removed}")
        return removed, n_points

    def _refind(self, kf: Keyframe, pts: list[MapPoint]) -> tuple[int, int]:
        """Search points in a keyframe; found ones gain an observation. Returns (searched, found)."""
        cfg = self.config
        m = self.map
        pts = [p for p in pts if kf.id not in p.observations and p.source_kf in m.keyframes and p.source_kf != kf.id]
        if not pts:
            return 0, 0
        pw = np.array([p.p_world for p in pts])
        p_cam = transform(kf.T_cam_world, pw)
        uv, valid = kf.camera.project_valid(p_cam)
        valid &= kf.camera.in_image(uv, cfg.refind_margin_px)
        # Viewing-angle test against the source view.
        src_c = np.array([m.keyframes[p.source_kf].centre for p in pts])
        a = src_c - pw
        b = kf.centre - pw
        cosang = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-300)
        valid &= cosang >= math.cos(math.radians(cfg.refind_max_view_angle_deg))
        idx = np.flatnonzero(valid)
        if len(idx) == 0:
            return 0, 0
        sel = [pts[i] for i in idx]
        matches = find_points(
            sel,
            m.keyframes,
            kf.pyramid,
            kf.corners,
            kf.T_cam_world,
            kf.camera,
            cfg.refind_radius_px,
            uv_pred=uv[idx],
            max_score=cfg.refind_max_rms_grey**2,
        )
        found = 0
        for p, mt in zip(sel, matches, strict=True):
            if mt is not None and mt.subpixel:
                p.observations[kf.id] = np.asarray(mt.uv, dtype=np.float64).reshape(2).copy()
                found += 1
        if found:
            m.version += 1
        return len(sel), found

    def _epipolar_target(self, kf: Keyframe) -> Keyframe | None:
        near = self.map.nearest_keyframes(kf.T_world_cam, 1, exclude=kf.id)
        return self.map.keyframes[near[0]] if near else None

    def _depth_range(self, kf: Keyframe) -> tuple[float, float, float]:
        """(segment start, segment end, median depth) [m] of the epipolar search from this keyframe."""
        cfg = self.config
        pw = np.array([p.p_world for p in self.map.points.values() if not p.bad and kf.id in p.observations])
        if len(pw) == 0:
            pw = np.array([p.p_world for p in self.map.points.values() if not p.bad]).reshape(-1, 3)
        z = transform(kf.T_cam_world, pw)[:, 2] if len(pw) else np.zeros(0)
        z = z[z > 0]
        med = float(np.median(z)) if len(z) else 2.0
        return max(cfg.min_depth_m, med / cfg.depth_range_factor), med * cfg.depth_range_factor, med

    def _add_new_points(self, kf: Keyframe, target: Keyframe) -> tuple[list[MapPoint], int]:
        cfg = self.config
        m = self.map
        d_min, d_max, _ = self._depth_range(kf)
        existing = np.array([p.observations[kf.id] for p in m.points.values() if kf.id in p.observations]).reshape(
            -1, 2
        )
        new: list[MapPoint] = []
        tried = 0
        n_levels = min(len(kf.pyramid), len(target.pyramid), len(kf.corners), len(target.corners))
        for level in cfg.new_point_levels:
            if level >= n_levels:
                continue
            corners: Corners = kf.corners[level]
            if len(corners.uv) == 0:
                continue
            h, w = kf.pyramid[level].shape
            mask = np.zeros((h, w), np.uint8)
            r = max(1, round(cfg.exclusion_px))
            for q in zero_to_level(existing, level):
                if np.all(np.isfinite(q)):
                    cv2.circle(mask, (round(q[0]), round(q[1])), r, 255, -1)
            # The best corners not near an existing measurement, searched together (epipolar_search_batch), then
            # accepted best first, each excluding the corners near it from the rest (as one at a time would).
            order = np.argsort(-corners.score)
            xs = np.round(corners.uv[order, 0]).astype(np.int64)
            ys = np.round(corners.uv[order, 1]).astype(np.int64)
            inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
            free = np.zeros(len(order), dtype=bool)
            free[inside] = mask[ys[inside], xs[inside]] == 0
            pick = order[free][: cfg.max_new_points_per_level]
            tried += len(pick)
            if len(pick) == 0:
                continue
            matches = epipolar_search_batch(
                kf,
                level,
                corners.uv[pick],
                target,
                d_min,
                d_max,
                line_px=cfg.epipolar_line_px,
                max_zmssd=64 * cfg.epipolar_max_rms_grey**2,
                ambiguity_ratio=cfg.ambiguity_ratio,
                ambiguity_exclusion_px=cfg.ambiguity_exclusion_px,
                min_parallax_deg=cfg.min_parallax_deg,
                max_reprojection_px=cfg.max_reprojection_px,
                subpixel_iterations=cfg.subpixel_iterations,
            )
            for i, match in zip(pick.tolist(), matches, strict=True):
                if match is None:
                    continue
                x, y = round(corners.uv[i, 0]), round(corners.uv[i, 1])
                if mask[y, x]:  # near a point made from a better corner of this batch
                    continue
                mp = m.add_point(match.p_world, kf.id, level, match.uv_source)
                mp.observations[kf.id] = match.uv_source.copy()
                mp.observations[target.id] = match.uv_target.copy()
                new.append(mp)
                cv2.circle(mask, (x, y), r, 255, -1)
        return new, tried

    # --- idle work --------------------------------------------------------------------------------------------------

    def mark_adjusted(self) -> None:
        """Count the map as globally adjusted at its current version (a resumed checkpoint: its mapper was keeping
        it adjusted, so a restarted one does not load a loaded machine with a full solve at once)."""
        self._global_ba_version = self.map.version

    def needs_global_ba(self) -> bool:
        return self.map.version != self._global_ba_version and len(self.map.keyframes) >= 2

    def run_idle(self, should_abort: Callable[[], bool] | None = None) -> BundleResult | None:
        """Global BA if the map changed since the last complete one, then tracker-statistics culling. Returns the BA
        result (None if none was needed)."""
        res: BundleResult | None = None
        if self.needs_global_ba():
            res = global_bundle_adjust(self.map, config=self.config.bundle, should_abort=should_abort)
            self.last_global_ba = res
            self._log("global BA" + (" (aborted)" if res.aborted else ""))
            if not res.aborted:
                self._global_ba_version = self.map.version
        self.cull_tracker_outliers()
        return res

    def add_tracker_stats(
        self, point_ids: Sequence[int], found: Sequence[int], attempted: Sequence[int]
    ) -> tuple[int, int]:
        """Add the tracker's counts since its last report (`vision/stats`) to the points' totals. Returns (points
        updated, ids not in the map: removed since, or never published yet)."""
        n = unknown = 0
        for pid, f, a in zip(point_ids, found, attempted, strict=True):
            p = self.map.points.get(int(pid))
            if p is None:
                unknown += 1
                continue
            p.n_found += int(f)
            p.n_attempted += int(a)
            n += 1
        return n, unknown

    def update_tracker_stats(self, stats: Mapping[int, tuple[int, int]]) -> None:
        """Tracker statistics per point id: (n_found, n_attempted), cumulative."""
        for pid, (found, attempted) in stats.items():
            p = self.map.points.get(pid)
            if p is not None:
                p.n_found, p.n_attempted = int(found), int(attempted)

    def cull_tracker_outliers(self) -> int:
        """Remove points the tracker searched often but rarely found; returns how many."""
        cfg = self.config
        n = 0
        for p in self.map.points.values():
            if p.n_attempted >= cfg.cull_min_attempts and p.n_found < cfg.cull_min_found_ratio * p.n_attempted:
                p.bad = True
                n += 1
        if n:
            solved = self._global_ba_version == self.map.version
            self.map.remove_bad_points()
            if solved:
                self._global_ba_version = self.map.version  # removing points does not call for another solve
            self._log(f"culled {n}")
        return n

    # --- publishing -------------------------------------------------------------------------------------------------

    def map_update(
        self,
        t_sample_ns: int = 0,
        event: MapEvent = "snapshot",
        message: str = "",
    ) -> MapUpdate:
        """The `vision/map` message for the current map (version, reset counter, points with their patch sources and
        normals, keyframe poses). `event` is one of MapUpdate's events."""
        up = map_to_update(self.map, t_sample_ns, scale=1.0)
        return msgspec.structs.replace(up, event=event, message=message)
