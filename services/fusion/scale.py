"""The visual map's scale: tum_ardrone's closed-form maximum-likelihood estimator (Engel, Sturm, Cremers 2012).

Role: the core (core.py, one thread) feeds navdata (world-frame horizontal velocity and the altimeter's world z)
and good visual poses of the current map; every `scale_interval_min_s`–`scale_interval_max_s` a pair is formed:

    x_i = visual displacement of the camera over the interval    [map units, world axes]
    y_i = navdata displacement of the camera over the interval   [m]: ∫ v dt (x, y), altimeter difference (z),
                                                                     plus the mount lever's rotation
Model: x_i ~ N(λ·μ_i, σx²·I), y_i ~ N(μ_i, σy²·I) with λ the map units per metre. Eliminating μ_i, the likelihood is
maximal at (a quadratic in λ, its positive root)

    λ* = (s_xx − s_yy + sign(s_xy)·√((s_xx − s_yy)² + 4·s_xy²)) / (2·σx⁻¹·σy·s_xy)
    s_xx = σy²·Σ xᵢ·xᵢ,  s_yy = σx²·Σ yᵢ·yᵢ,  s_xy = σy·σx·Σ xᵢ·yᵢ

z components are weighted ×`scale_z_weight` (3: the altimeter is precise), pairs whose own ratio |xᵢ|/|yᵢ| lies
outside [0.2, 5] × the median are dropped, pairs with a navdata displacement under `scale_min_displacement_m`
carry no scale and are skipped. The published scale is 1/λ* [m per map unit].
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from services.fusion.config import FusionConfig
from services.fusion.model import Array


@dataclass(frozen=True, slots=True, eq=False)
class ScalePair:
    t0_ns: int
    t1_ns: int
    visual: Array  # (3,) map units, world axes
    metric: Array  # (3,) m


def ml_scale(visual: Array, metric: Array, sigma_x: float, sigma_y: float) -> float:
    """λ* (visual units per metre) of pairs (rows of `visual`, `metric`, already weighted). NaN if undefined."""
    sxx = sigma_y**2 * float(np.sum(visual * visual))
    syy = sigma_x**2 * float(np.sum(metric * metric))
    sxy = sigma_y * sigma_x * float(np.sum(visual * metric))
    if sxy == 0.0:
        return math.nan
    d = sxx - syy
    return (d + math.copysign(math.sqrt(d * d + 4.0 * sxy * sxy), sxy)) / (2.0 * sigma_y / sigma_x * sxy)


class ScaleEstimator:
    """Pairs of (visual, navdata) displacements → the map scale (see module docstring)."""

    def __init__(self, cfg: FusionConfig, t_body_cam: Array) -> None:
        self.cfg = cfg
        self.t_body_cam = t_body_cam
        self.scale = cfg.scale_initial_m_per_unit
        self.pairs: deque[ScalePair] = deque(maxlen=cfg.scale_max_pairs)
        self.used_pairs = 0
        self.updates = 0
        # navdata: (t_ns, cumulative x, cumulative y, altitude, floor epoch)
        self._nav: deque[tuple[int, float, float, float, int]] = deque()
        self._nav_keep_ns = round((cfg.scale_interval_max_s + 1.0) * 1e9)
        self._start: tuple[int, Array, Array] | None = None  # (t_ns, p_map_cam, R_world_body)
        self._v_prev = (0.0, 0.0)

    def reset(self) -> None:
        """A new map: its scale is unrelated to the old pairs (the estimate is kept as the starting value)."""
        self.pairs.clear()
        self._start = None

    def add_navdata(self, t_ns: int, vx_world: float, vy_world: float, altitude: float, epoch: int) -> None:
        """One navdata sample: world-frame horizontal velocity [m/s], the altimeter reading [m] and the count of
        floor steps so far (a pair across a floor step is dropped: the altitude jumped there)."""
        nav = self._nav
        if nav:
            t_prev, cx, cy, _, _ = nav[-1]
            if t_ns <= t_prev:
                return
            dt = (t_ns - t_prev) * 1e-9
            vx0, vy0 = self._v_prev
            cx += 0.5 * (vx0 + vx_world) * dt
            cy += 0.5 * (vy0 + vy_world) * dt
        else:
            cx = cy = 0.0
        self._v_prev = (vx_world, vy_world)
        nav.append((t_ns, cx, cy, altitude, epoch))
        while nav and nav[0][0] < t_ns - self._nav_keep_ns:
            nav.popleft()

    def _nav_at(self, t_ns: int) -> tuple[Array, int] | None:
        """(cumulative x, cumulative y, altitude) interpolated at t_ns, and the floor epoch there."""
        nav = self._nav
        if not nav or t_ns < nav[0][0] or t_ns > nav[-1][0]:
            return None
        lo, hi = 0, len(nav) - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if nav[mid][0] <= t_ns:
                lo = mid
            else:
                hi = mid
        a, b = nav[lo], nav[hi]
        f = 0.0 if b[0] == a[0] else (t_ns - a[0]) / (b[0] - a[0])
        return np.array([a[i] + f * (b[i] - a[i]) for i in (1, 2, 3)]), b[4]

    def add_vision(self, t_ns: int, p_map_cam: Array, R_world_body: Array, align_yaw: float) -> bool:
        """A good pose of the current map. Returns True when the scale estimate changed."""
        cfg = self.cfg
        nav_now = self._nav_at(t_ns)
        if nav_now is None:
            if self._nav and t_ns < self._nav[0][0]:
                self._start = None
            return False  # navdata does not reach this pose yet: try the next one
        if self._start is None:
            self._start = (t_ns, p_map_cam.copy(), R_world_body.copy())
            return False
        t0, p0, R0 = self._start
        span_s = (t_ns - t0) * 1e-9
        if span_s < cfg.scale_interval_min_s:
            return False
        self._start = (t_ns, p_map_cam.copy(), R_world_body.copy())
        nav0 = self._nav_at(t0)
        if span_s > cfg.scale_interval_max_s or nav0 is None or nav0[1] != nav_now[1]:
            return False
        c, s = math.cos(align_yaw), math.sin(align_yaw)
        d = p_map_cam - p0
        visual = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]])
        metric = nav_now[0] - nav0[0] + (R_world_body - R0) @ self.t_body_cam
        if float(np.linalg.norm(metric)) < cfg.scale_min_displacement_m:
            return False
        self.pairs.append(ScalePair(t0, t_ns, visual, metric))
        return self._estimate()

    def _estimate(self) -> bool:
        cfg = self.cfg
        if len(self.pairs) < cfg.scale_min_pairs:
            return False
        w = np.array([1.0, 1.0, cfg.scale_z_weight])
        X = np.array([p.visual for p in self.pairs]) * w
        Y = np.array([p.metric for p in self.pairs]) * w
        ratio = np.linalg.norm(X, axis=1) / np.maximum(np.linalg.norm(Y, axis=1), 1e-12)
        med = float(np.median(ratio))
        keep = (ratio >= cfg.scale_outlier_low * med) & (ratio <= cfg.scale_outlier_high * med)
        if int(keep.sum()) < cfg.scale_min_pairs:
            return False
        lam = ml_scale(X[keep], Y[keep], cfg.scale_sigma_visual, cfg.scale_sigma_navdata_m)
        if not (math.isfinite(lam) and lam > 0.0):
            return False
        new = 1.0 / lam
        lo, hi = 0.001, 1000.0
        if not lo <= new <= hi:
            return False
        self.used_pairs = int(keep.sum())
        self.updates += 1
        changed = new != self.scale
        self.scale = new
        return changed
