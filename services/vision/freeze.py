"""Frozen-picture detector: the camera's attitude in the visual pose stays still while navdata says the drone turned.

Role: a small core (no bus, no images) the tracker core (core.py) feeds once per tracked frame with the tracked
camera's roll/pitch (from `T_map_cam`, the map being gravity-aligned) and the navdata roll/pitch at that frame's
exposure (the mean over +-`TrackerConfig.freeze_attitude_half_window_ms` in the core's navdata history,
sample_history.py). While it says frozen, the core reports the frame's pose `lost` (the tracker status line and
the log give the reason), so fusion holds on navdata and no keyframe is taken from a stale picture.

Why this test. A stalled camera (a real drone's, or the simulator's `camera frozen`) delivers the same picture
again — exactly, or, through the simulator's x264 refining the repeated image, within a few grey levels — and the
tracker tracks it as "good": its pose stands still. Comparing images cannot tell a stalled camera from a drone that
does not move, and an encoder smooths exact repeats away (a test of identical frames caught 1 frame in 40). The
physics can: the camera is bolted to the airframe, and a flying drone's attitude loop never holds roll and pitch
still — so whatever rotation navdata reports must appear in the picture. Measured on the simulator (college-room,
the main job's hold and push, 0.4 s windows of ~12 frames): the navdata attitude's spread within a window (RMS
about the window's mean, both axes together) 0.15-0.45 deg (1st-99th percentile, median 0.27), the tracked
camera's the same within its noise (vision - navdata after the window's mean: 0.047 deg per axis with the
+-25 ms navdata mean, 0.084 deg with the interpolated sample; no time offset between the two: the residual is
smallest at lag 0 +- 15 ms); with the picture frozen the tracked attitude moves 0.005 deg while navdata's moves
0.1-0.7 deg. Only roll and pitch are compared: navdata's yaw has an arbitrary zero and may jump (the
magnetometer's correction), and the position is a much weaker witness (in the same hold the camera moved 2-14 mm
RMS within 0.4 s windows, median 4 mm, while the bottom camera's velocity, with its 0.03 m/s bias alone, is
uncertain by 12 mm over 0.4 s).

The test, over the frames of the last `window_s` (at least `min_frames` of them; angles minus the window's mean):

- `E_nav` = sum of navdata's squared excursions, `E_vis` = the tracked camera's, over both axes;
- motion gate: `E_nav >= min_motion_ratio * dof * nav_sigma_rad^2` (dof = 2 (n - 1)): navdata's spread is well
  above what its own noise gives (a chi-square with dof degrees of freedom: at ratio 4 and 12 dof — 7 frames — a
  motionless drone passes it with probability 3e-6 per window if nav_sigma_rad is its noise; 2e-14 with the
  measured 0.036 deg against the default 0.05). Below it nothing is decided: a drone that does not turn cannot show
  whether its picture moves, so a motionless drone (or one on the floor) can never be declared frozen;
- stillness: `E_vis / E_nav <= still_ratio_on`: the picture turned less than sqrt(still_ratio_on) of what navdata
  says the drone turned (0.25: half the amplitude). A tracker following the drone gives ~1 (noise adds to both;
  the gate keeps navdata's noise below a quarter of E_nav), a frozen picture ~0 (measured 1e-3 - 1e-2). No noise
  level of the tracker enters: a noisier track only raises E_vis, away from the threshold;
- and the picture itself barely turned: its RMS excursion sqrt(E_vis / n) <= `still_max_rad`. A frozen picture
  moves 0.005 deg; a tracked one that under-reports a large turn — right after the initialisation, when the
  two-keyframe map's depths let a rotation pass partly as a translation — still moves: measured on the bus, 0.58 deg
  against navdata's 1.30 deg (E_vis / E_nav 0.20) during the move back after the init, a false freeze without it.

Once frozen, it stays frozen until the picture is seen to follow the drone again: gate passed and
`E_res / E_nav <= follow_ratio_off`, E_res the energy of (vision - navdata) about its window mean (tracking: below
0.35 in 99.9 % of the hold's windows). A window without evidence either way keeps the verdict (fusing a stale pose
is the unsafe error, holding on navdata a moment longer the safe one); so does a jump of the pose alone — on a
frozen picture the tracker, searching from a fusion prior that moves on, sometimes locks a wrong pose for a frame or
two (measured: 5 deg, 30 cm off, quality "good"), which lifts E_vis but not the agreement. After the picture returns
the stale frames leave the window within `window_s`. Should the picture move without agreeing with navdata (a bad
map), the verdict is released after `release_s` of windows all showing `E_vis / E_nav >= moving_ratio`: the
picture is not frozen, and fusion's own checks judge those poses. Frames without navdata at their exposure, or with
tracking lost, add nothing; `reset()` (a new map: poses jump) forgets everything.

Thread-safety: none; its owner (TrackerCore) calls it from one thread.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.vision.config import TrackerConfig

FloatArray = npt.NDArray[np.float64]


def roll_pitch_of(R_world_body: FloatArray) -> tuple[float, float]:
    """(roll, pitch) [rad] of R_world_body = Rz(yaw)·Ry(pitch)·Rx(roll) (dronestab/rotations.py); yaw-free."""
    R = np.asarray(R_world_body, dtype=np.float64)
    return math.atan2(float(R[2, 1]), float(R[2, 2])), -math.asin(max(-1.0, min(1.0, float(R[2, 0]))))


@dataclass(frozen=True)
class FreezeCheck:
    """One frame's verdict and the numbers behind it (NaN when the window did not allow a decision)."""

    frozen: bool
    frames: int  # frames in the window
    motion_ratio: float  # E_nav / (dof nav_sigma^2): how far navdata's spread is above its noise
    still_ratio: float  # E_vis / E_nav
    follow_ratio: float  # E_res / E_nav, E_res the squared vision - navdata differences about their window mean
    nav_spread_deg: float  # [deg] RMS of navdata's excursions in the window (both axes)
    vis_spread_deg: float  # [deg] the tracked camera's
    changed: bool = False  # the verdict flipped on this frame

    def describe(self) -> str:
        return (
            f"picture turned {self.vis_spread_deg:.3f} deg RMS while navdata turned {self.nav_spread_deg:.3f} deg "
            f"over {self.frames} frames (ratio {self.still_ratio:.3f}, disagreement {self.follow_ratio:.3f}, navdata "
            f"motion {self.motion_ratio:.1f}x its noise)"
        )


class FreezeDetector:
    """See the module docstring. Angles in rad, times in ns."""

    def __init__(
        self,
        *,
        window_s: float = 0.4,
        min_frames: int = 7,
        nav_sigma_rad: float = math.radians(0.05),
        min_motion_ratio: float = 4.0,
        still_ratio_on: float = 0.25,
        still_max_rad: float = math.radians(0.1),
        follow_ratio_off: float = 0.5,
        moving_ratio: float = 0.5,
        release_s: float = 1.0,
    ) -> None:
        if not (math.isfinite(window_s) and window_s > 0.0):
            raise ValueError(f"window_s {window_s} must be > 0 s")
        if min_frames < 3:
            raise ValueError(f"min_frames {min_frames} must be >= 3")
        if not (math.isfinite(nav_sigma_rad) and nav_sigma_rad > 0.0):
            raise ValueError(f"nav_sigma_rad {nav_sigma_rad} must be > 0 rad")
        if not min_motion_ratio >= 1.0:
            raise ValueError(f"min_motion_ratio {min_motion_ratio} must be >= 1 (the navdata noise's own level)")
        if not 0.0 < still_ratio_on < 1.0:
            raise ValueError(f"still_ratio_on {still_ratio_on} must be in (0, 1)")
        if not 0.0 < follow_ratio_off < 1.0:
            raise ValueError(f"follow_ratio_off {follow_ratio_off} must be in (0, 1)")
        if not (math.isfinite(still_max_rad) and still_max_rad > 0.0):
            raise ValueError(f"still_max_rad {still_max_rad} must be > 0 rad")
        if not still_ratio_on < moving_ratio:
            raise ValueError(f"moving_ratio {moving_ratio} must exceed still_ratio_on {still_ratio_on}")
        if not (math.isfinite(release_s) and release_s > 0.0):
            raise ValueError(f"release_s {release_s} must be > 0 s")
        self.window_ns = int(window_s * 1e9)
        self.min_frames = min_frames
        self.nav_var = nav_sigma_rad**2
        self.min_motion_ratio = min_motion_ratio
        self.still_ratio_on = still_ratio_on
        self.still_max_var = still_max_rad**2
        self.follow_ratio_off = follow_ratio_off
        self.moving_ratio = moving_ratio
        self.release_ns = int(release_s * 1e9)
        self._moving_since: int | None = None  # while frozen: since when every decided frame was not still
        self.frozen = False
        self.detections = 0  # times the verdict went to frozen
        self._t: deque[int] = deque()
        self._vis: deque[tuple[float, float]] = deque()
        self._nav: deque[tuple[float, float]] = deque()

    @classmethod
    def from_config(cls, cfg: TrackerConfig) -> FreezeDetector:
        """The detector with `TrackerConfig`'s `freeze_*` tunables."""
        return cls(
            window_s=cfg.freeze_window_s,
            min_frames=cfg.freeze_min_frames,
            nav_sigma_rad=math.radians(cfg.freeze_nav_sigma_deg),
            min_motion_ratio=cfg.freeze_min_motion_ratio,
            still_ratio_on=cfg.freeze_still_ratio,
            still_max_rad=math.radians(cfg.freeze_still_max_deg),
            follow_ratio_off=cfg.freeze_follow_ratio,
            moving_ratio=cfg.freeze_moving_ratio,
            release_s=cfg.freeze_release_s,
        )

    def reset(self) -> None:
        """Forget the window and the verdict (a new map)."""
        self.frozen = False
        self._moving_since = None
        self._t.clear()
        self._vis.clear()
        self._nav.clear()

    def update(
        self, t_ns: int, vis_roll_pitch: tuple[float, float], nav_roll_pitch: tuple[float, float] | None
    ) -> FreezeCheck:
        """Add one tracked frame (exposure time, the tracked camera's body roll/pitch, navdata's at that time or
        None) and return the verdict for it."""
        if nav_roll_pitch is not None and all(map(math.isfinite, (*vis_roll_pitch, *nav_roll_pitch))):
            if self._t and t_ns < self._t[-1] - self.window_ns:
                self.reset()  # time went back by more than a window (a restarted clock): start over
            if not self._t or t_ns > self._t[-1]:  # a frame not newer than the newest adds nothing
                self._t.append(int(t_ns))
                self._vis.append((float(vis_roll_pitch[0]), float(vis_roll_pitch[1])))
                self._nav.append((float(nav_roll_pitch[0]), float(nav_roll_pitch[1])))
        while self._t and self._t[0] < t_ns - self.window_ns:
            self._t.popleft()
            self._vis.popleft()
            self._nav.popleft()
        n = len(self._t)
        if n < self.min_frames:
            return FreezeCheck(self.frozen, n, math.nan, math.nan, math.nan, math.nan, math.nan)
        vis = np.asarray(self._vis)
        nav = np.asarray(self._nav)
        e_vis = float(np.sum((vis - vis.mean(axis=0)) ** 2))
        e_nav = float(np.sum((nav - nav.mean(axis=0)) ** 2))
        res = vis - nav
        e_res = float(np.sum((res - res.mean(axis=0)) ** 2))
        dof = 2 * (n - 1)
        motion = e_nav / (dof * self.nav_var)
        still = e_vis / e_nav if e_nav > 0.0 else math.inf
        follow = e_res / e_nav if e_nav > 0.0 else math.inf
        was = self.frozen
        if motion >= self.min_motion_ratio:
            if not was and still <= self.still_ratio_on and e_vis / n <= self.still_max_var:
                self.frozen = True
                self.detections += 1
            elif was:
                if still < self.moving_ratio:
                    self._moving_since = None
                elif self._moving_since is None:
                    self._moving_since = int(t_ns)
                moved_long = self._moving_since is not None and t_ns - self._moving_since >= self.release_ns
                if follow <= self.follow_ratio_off or moved_long:
                    self.frozen = False
                    self._moving_since = None
        return FreezeCheck(
            self.frozen,
            n,
            motion,
            still,
            follow,
            math.degrees(math.sqrt(e_nav / n)),
            math.degrees(math.sqrt(e_vis / n)),
            changed=self.frozen != was,
        )
