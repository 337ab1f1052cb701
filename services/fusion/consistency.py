"""A guard against a visual map that disagrees with navdata: the displacement the visual poses show against the one
the navdata velocities integrate to, over sliding windows.

Role: the fusion core (core.py) feeds it every navdata velocity (world frame, through the filter's yaw offset) and
every good visual position (world frame, through the map alignment); it answers whether the current map is to be
refused. Why: a wrong map (a mis-initialised one — mirrored or rotated motion from an ambiguous two-view geometry)
is tracked with millimetre confidence, the filter follows it, and the controller, correcting a drift it sees
backwards, flies the drone away (seen in session 2: 1–8 m until the geofence). The EKF's gate cannot see this: the
tight visual poses dominate the position, and the inflation rule (ekf.py) even takes consistent disagreements as a
push. Navdata's own velocity — noisy, biased (σ 0.1 m/s, bias ≈ 0.03 m/s) but from an independent sensor — can:
integrated over the window it is good to a few centimetres, while a wrong map's displacement points elsewhere.

The test, every `map_check_step_s`, over the last `map_check_window_s` (horizontal only: the AR.Drone 2 reports
no vertical speed): e = |d_vision − d_navdata| > `map_check_abs_tolerance_m` + `map_check_rel_tolerance` ·
max(|d_vision|, |d_navdata|). A map is refused after `map_check_windows` consecutive failing windows (≈ window +
(n − 1)·step of disagreement: 2.5 s by default), and stays refused: a new map (another `reset_counter`) starts
afresh. No verdict is given on a window with a hole in navdata (a WiFi cut: the drone drifts on its own while
navdata says nothing). A hold barely moves, so it never triggers; the runaway the guard exists for does at
~0.2 m/s. The tunables (FusionConfig `map_check_*`) are engineering estimates from the simulator's sensor model
(services/sim/config.py) and ANCHORS.md's optical-flow figures, left generous so that a navdata dropout over
untextured floor (velocity 0 while a 20 cm push moves the drone) does not refuse a good map.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, field

from services.fusion.config import FusionConfig

NAVDATA_GAP_S = 0.3  # [s] navdata further apart than this is a hole (15 Hz demo mode: 67 ms): no verdict across it


@dataclass
class Verdict:
    """The last comparison (for status and logs)."""

    t_ns: int = 0
    d_vision_m: tuple[float, float] = (0.0, 0.0)
    d_navdata_m: tuple[float, float] = (0.0, 0.0)
    error_m: float = 0.0
    limit_m: float = 0.0


@dataclass
class MapConsistency:
    """See the module docstring. Not thread-safe (the fusion worker calls it)."""

    config: FusionConfig = field(default_factory=FusionConfig)
    refused: set[int] = field(default_factory=set)  # reset_counters of refused maps
    failing: int = 0  # consecutive failing windows of the current map
    comparisons: int = 0
    last: Verdict | None = None
    reason: str = ""  # why the newest refused map was refused
    _nav_t: list[int] = field(default_factory=list)  # navdata times [ns] (ascending)
    _nav_d: list[tuple[float, float]] = field(default_factory=list)  # integrated world displacement [m]
    _vis: deque[tuple[int, float, float]] = field(default_factory=deque)  # (t_ns, x, y) of the current map
    _gaps: deque[tuple[int, int]] = field(default_factory=deque)  # navdata holes (last before, first after) [ns]
    _map: int | None = None
    _next_ns: int = 0

    def add_navdata(self, t_ns: int, vx_world: float, vy_world: float, flying: bool) -> None:
        """A navdata velocity [m/s] in the world frame at its sample time (out-of-order samples are ignored)."""
        if self._nav_t and t_ns <= self._nav_t[-1]:
            return
        if not self._nav_t:
            d = (0.0, 0.0)
        else:
            dt = (t_ns - self._nav_t[-1]) * 1e-9
            x0, y0 = self._nav_d[-1]
            d = (x0 + vx_world * dt, y0 + vy_world * dt) if flying and dt < NAVDATA_GAP_S else (x0, y0)
            if dt >= NAVDATA_GAP_S:
                self._gaps.append((self._nav_t[-1], t_ns))
        self._nav_t.append(t_ns)
        self._nav_d.append(d)
        horizon = t_ns - round(3.0 * self.config.map_check_window_s * 1e9)
        if len(self._nav_t) > 64 and self._nav_t[32] < horizon:
            k = bisect.bisect_left(self._nav_t, horizon)
            del self._nav_t[:k], self._nav_d[:k]

    def _nav_at(self, t_ns: int) -> tuple[float, float] | None:
        ts = self._nav_t
        if not ts or t_ns < ts[0] or t_ns > ts[-1]:
            return None
        k = bisect.bisect_left(ts, t_ns)
        if ts[k] == t_ns:
            return self._nav_d[k]
        a = (t_ns - ts[k - 1]) / (ts[k] - ts[k - 1])
        (x0, y0), (x1, y1) = self._nav_d[k - 1], self._nav_d[k]
        return (x0 + a * (x1 - x0), y0 + a * (y1 - y0))

    def add_vision(self, t_ns: int, x_world: float, y_world: float, reset_counter: int) -> bool:
        """A good visual position [m] in the world frame (through the alignment) at its sample time. True when this
        comparison refused the map (the first time only)."""
        cfg = self.config
        if reset_counter in self.refused:
            return False
        if reset_counter != self._map:
            self._map = reset_counter
            self._vis.clear()
            self.failing = 0
            self._next_ns = 0
        if self._vis and t_ns <= self._vis[-1][0]:
            return False
        self._vis.append((t_ns, x_world, y_world))
        w_ns = round(cfg.map_check_window_s * 1e9)
        while len(self._vis) > 2 and self._vis[1][0] <= t_ns - w_ns:
            self._vis.popleft()
        while self._gaps and self._gaps[0][1] < t_ns - 2 * w_ns:
            self._gaps.popleft()
        if any(a < t_ns and b > self._vis[0][0] for a, b in self._gaps):
            # navdata has a hole in this window (a WiFi cut, a stalled link): its integral says nothing about the
            # motion there. Start the comparison afresh after the hole.
            end = max(b for a, b in self._gaps if a < t_ns)
            while self._vis and self._vis[0][0] <= end:
                self._vis.popleft()
            self.failing = 0
            return False
        t0, x0, y0 = self._vis[0]
        if t_ns - t0 < 0.9 * w_ns or t_ns < self._next_ns:
            return False
        n0, n1 = self._nav_at(t0), self._nav_at(t_ns)
        if n0 is None or n1 is None:
            return False  # navdata does not cover the window (yet): no verdict
        self._next_ns = t_ns + round(cfg.map_check_step_s * 1e9)
        dv = (x_world - x0, y_world - y0)
        dn = (n1[0] - n0[0], n1[1] - n0[1])
        err = math.hypot(dv[0] - dn[0], dv[1] - dn[1])
        limit = cfg.map_check_abs_tolerance_m + cfg.map_check_rel_tolerance * max(math.hypot(*dv), math.hypot(*dn))
        self.comparisons += 1
        self.last = Verdict(t_ns, dv, dn, err, limit)
        self.failing = self.failing + 1 if err > limit else 0
        if self.failing < cfg.map_check_windows:
            return False
        self.refused.add(reset_counter)
        self.reason = (
            f"visual map {reset_counter} disagrees with navdata: over {cfg.map_check_window_s:.1f} s vision moved "
            f"({dv[0]:+.2f}, {dv[1]:+.2f}) m, navdata ({dn[0]:+.2f}, {dn[1]:+.2f}) m, {err:.2f} m apart "
            f"(> {limit:.2f} m) in {self.failing} windows in a row"
        )
        return True
