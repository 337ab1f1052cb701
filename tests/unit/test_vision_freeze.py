"""The frozen-picture detector (services/vision/freeze.py) on synthetic attitude sequences, and TrackerCore reporting
a frozen picture's poses lost (issue 7, "video frozen 1 s").

The synthetic hover: roll and pitch as a few sines (0.4-2.3 Hz, 0.1-0.25 deg) — the simulator's hold measured a
navdata spread of 0.15-0.45 deg RMS in 0.4 s windows — seen by navdata with 0.036 deg of noise (the measured noise of
the +-25 ms navdata mean) and by the tracker with 0.03 deg, at 30 frames per second.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dronestab.rotations import rotation_world_body
from schemas.navdata import Navdata
from services.vision.camera import R_BODY_CAM_ARDRONE2, FovCamera
from services.vision.config import TrackerConfig
from services.vision.core import TrackerCore
from services.vision.freeze import FreezeDetector, roll_pitch_of
from services.vision.map import Keyframe
from services.vision.se3 import make_pose

FRAME_NS = 33_333_333  # 30 Hz
NAV_SIGMA = math.radians(0.036)
VIS_SIGMA = math.radians(0.03)
CAM = FovCamera.ardrone2_front()


def hover_attitude(t_s: np.ndarray, seed: int = 0) -> np.ndarray:
    """(n, 2) roll, pitch [rad] of a hovering drone's attitude loop."""
    rng = np.random.default_rng(seed)
    out = np.zeros((len(t_s), 2))
    for axis in range(2):
        for f_hz, amp_deg in ((0.4, 0.25), (0.9, 0.2), (1.5, 0.15), (2.3, 0.1)):
            out[:, axis] += math.radians(amp_deg) * np.sin(2 * math.pi * f_hz * t_s + rng.uniform(0, 2 * math.pi))
    return out


def run(det: FreezeDetector, truth: np.ndarray, vis: np.ndarray, nav: np.ndarray | None, t0_ns: int = 0) -> list[bool]:
    """The verdict for each frame."""
    out = []
    for i in range(len(truth)):
        n = None if nav is None else (float(nav[i, 0]), float(nav[i, 1]))
        out.append(det.update(t0_ns + i * FRAME_NS, (float(vis[i, 0]), float(vis[i, 1])), n).frozen)
    return out


def noisy(a: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    return a + np.random.default_rng(seed).normal(0.0, sigma, a.shape)


def test_a_tracked_hover_is_never_frozen() -> None:
    """10 minutes of hover, the picture following the drone: not one frame declared frozen."""
    t = np.arange(18_000) / 30.0
    truth = hover_attitude(t, seed=1)
    det = FreezeDetector()
    assert not any(run(det, truth, noisy(truth, VIS_SIGMA, 2), noisy(truth, NAV_SIGMA, 3)))
    assert det.detections == 0


def test_a_frozen_picture_is_detected_within_half_a_second_and_released_within_one() -> None:
    """1 s frozen from t = 10 s: the tracked attitude stands at its last value (+ 0.005 deg of codec jitter) while
    navdata moves on; afterwards the picture follows again."""
    t = np.arange(600) / 30.0
    truth = hover_attitude(t, seed=4)
    vis = noisy(truth, VIS_SIGMA, 5)
    i0, i1 = 300, 330
    vis[i0:i1] = noisy(np.repeat(vis[i0 - 1 : i0], i1 - i0, axis=0), math.radians(0.005), 6)
    det = FreezeDetector()
    frozen = run(det, truth, vis, noisy(truth, NAV_SIGMA, 7))
    assert not any(frozen[:i0]) and det.detections == 1
    first = frozen.index(True)
    assert i0 <= first <= i0 + 14  # <= 0.45 s (the window is 0.4 s)
    back = next(i for i in range(i1, len(frozen)) if not frozen[i])
    assert back - i1 <= 30  # tracking back <= 1 s after the picture moves again
    assert all(frozen[first:i1]) and not any(frozen[back:])


def test_a_motionless_drone_is_never_frozen_even_with_an_exactly_repeated_picture() -> None:
    """Navdata says nothing turned (noise only, at the configured sigma: a worse case than the measured one) and the
    picture repeats exactly, or jitters: the detector cannot tell, so it never fires (10 minutes, 3 seeds)."""
    still = np.zeros((18_000, 2))
    sigma = math.radians(0.05)
    for seed in range(3):
        nav = noisy(still, sigma, 10 + seed)
        assert not any(run(FreezeDetector(nav_sigma_rad=sigma), still, still, nav))
        assert not any(run(FreezeDetector(nav_sigma_rad=sigma), still, noisy(still, VIS_SIGMA, 20 + seed), nav))


def test_a_track_that_under_reports_a_large_turn_is_not_frozen() -> None:
    """Right after the initialisation the two-keyframe map lets a rotation pass partly as a translation: measured on
    the bus, the picture turned 0.58 deg RMS while navdata turned 1.30 deg (energy ratio 0.20, below the still ratio).
    The picture still moves far more than a frozen one (0.005 deg): not frozen."""
    t = np.arange(60) / 30.0
    turn = np.stack([np.radians(3.0) * np.sin(2 * math.pi * 1.0 * t), np.radians(1.0) * np.sin(2 * math.pi * t)], 1)
    vis = noisy(0.4 * turn, VIS_SIGMA, 30)
    det = FreezeDetector()
    checks = [det.update(i * FRAME_NS, (float(vis[i, 0]), float(vis[i, 1])), (float(turn[i, 0]), float(turn[i, 1])))
              for i in range(len(t))]  # fmt: skip
    decided = [c for c in checks if not math.isnan(c.still_ratio)]
    assert decided and max(c.still_ratio for c in decided) < FreezeDetector().still_ratio_on  # the ratio alone fires
    assert not any(c.frozen for c in checks) and det.detections == 0
    # Without the picture's own bound it would have been declared frozen.
    loose = FreezeDetector(still_max_rad=math.radians(5.0))
    assert any(loose.update(i * FRAME_NS, (float(vis[i, 0]), float(vis[i, 1])),
                            (float(turn[i, 0]), float(turn[i, 1]))).frozen for i in range(len(t)))  # fmt: skip


def test_no_navdata_no_verdict() -> None:
    t = np.arange(300) / 30.0
    truth = hover_attitude(t)
    det = FreezeDetector()
    assert not any(run(det, truth, np.zeros_like(truth), None))
    check = det.update(300 * FRAME_NS, (0.0, 0.0), None)
    assert not check.frozen and check.frames == 0 and math.isnan(check.still_ratio)


def test_the_verdict_holds_while_the_drone_pauses_and_through_a_wrong_lock() -> None:
    """Frozen for 3 s: in the middle navdata stops turning for 0.5 s (no evidence either way: still frozen), and the
    tracker locks a wrong pose (5 deg off) for two frames on the stale picture: the picture moved, but not with the
    drone, so it stays frozen."""
    t = np.arange(450) / 30.0
    truth = hover_attitude(t, seed=8)
    truth[180:195] = truth[180]  # the drone's attitude pauses 0.5 s
    vis = noisy(truth, VIS_SIGMA, 9)
    vis[150:240] = vis[149]
    vis[210:212] += math.radians(5.0)  # a false lock on the frozen picture
    frozen = run(FreezeDetector(), truth, vis, noisy(truth, NAV_SIGMA, 10))
    first = frozen.index(True)
    assert first <= 150 + 14 and all(frozen[first:240])


def test_a_moving_picture_that_disagrees_with_navdata_is_released() -> None:
    """After a freeze the picture moves again but not as navdata says (its own motion, e.g. a bad map): released
    after release_s of moving windows, not held lost for ever."""
    t = np.arange(600) / 30.0
    truth = hover_attitude(t, seed=11)
    vis = noisy(truth, VIS_SIGMA, 12)
    vis[150:180] = vis[149]
    vis[180:] = hover_attitude(t[180:], seed=99)  # moving, uncorrelated with navdata
    frozen = run(FreezeDetector(release_s=1.0), truth, vis, noisy(truth, NAV_SIGMA, 13))
    assert any(frozen[150:180])
    back = next(i for i in range(180, len(frozen)) if not frozen[i])
    assert 180 + 30 <= back <= 180 + 60  # released after ~1 s of moving windows (+ the window), not at once


def test_reset_forgets_the_verdict_and_bad_parameters_are_refused() -> None:
    det = FreezeDetector()
    t = np.arange(60) / 30.0
    truth = hover_attitude(t, seed=3)
    assert any(run(det, truth, np.zeros_like(truth), truth))
    det.reset()
    assert not det.frozen
    for kw, msg in (
        ({"window_s": 0.0}, "window_s"),
        ({"min_frames": 2}, "min_frames"),
        ({"nav_sigma_rad": 0.0}, "nav_sigma_rad"),
        ({"min_motion_ratio": 0.5}, "min_motion_ratio"),
        ({"still_ratio_on": 1.5}, "still_ratio_on"),
        ({"still_ratio_on": 0.3, "moving_ratio": 0.2}, "moving_ratio"),
        ({"follow_ratio_off": 0.0}, "follow_ratio_off"),
        ({"release_s": -1.0}, "release_s"),
    ):
        with pytest.raises(ValueError, match=msg):
            FreezeDetector(**kw)
    with pytest.raises(ValueError, match="freeze_moving_ratio"):
        TrackerConfig(freeze_still_ratio=0.5, freeze_moving_ratio=0.4)


def test_roll_pitch_of_inverts_the_project_rotation() -> None:
    for roll, pitch, yaw in ((0.01, -0.02, 2.5), (-0.3, 0.2, -1.0)):
        r, p = roll_pitch_of(rotation_world_body(roll, pitch, yaw))
        assert r == pytest.approx(roll, abs=1e-12) and p == pytest.approx(pitch, abs=1e-12)


# --- TrackerCore --------------------------------------------------------------------------------------------------


def _core(config: TrackerConfig | None = None) -> TrackerCore:
    core = TrackerCore(CAM, config)
    core.state = "tracking"
    core.map.keyframes[0] = Keyframe(0, np.eye(4), CAM, [np.zeros((CAM.height, CAM.width), np.uint8)])
    core.map.add_point([0.0, 0.0, 3.0], 0, 0, [320.0, 180.0])
    return core


def _fly(core: TrackerCore, truth: np.ndarray, vis: np.ndarray, nav: np.ndarray) -> list[str]:
    """Navdata at 200 Hz (interpolated from the per-frame series) and frames whose tracked pose has `vis`'s
    roll/pitch; the published qualities."""
    template = core.tracker._lost_result(np.eye(4), 0, 0)
    image = np.zeros((CAM.height, CAM.width), np.uint8)
    t_frames = np.arange(len(truth)) * FRAME_NS
    t_nav = np.arange(0, t_frames[-1] + 100_000_000, 5_000_000)
    nav_i = np.column_stack([np.interp(t_nav, t_frames, nav[:, k]) for k in range(2)])
    qualities: list[str] = []
    j = 0
    for i, t_ns in enumerate(t_frames):
        while j < len(t_nav) and t_nav[j] <= t_ns + 60_000_000:  # navdata arrives ahead of the (later) video
            core.on_navdata(Navdata(t_sample_ns=int(t_nav[j]), roll=float(nav_i[j, 0]), pitch=float(nav_i[j, 1])))
            j += 1
        R = rotation_world_body(float(vis[i, 0]), float(vis[i, 1]), 0.3) @ R_BODY_CAM_ARDRONE2
        res = dataclasses.replace(template, quality="good", T_world_cam=make_pose(R, np.zeros(3)), keyframe_wanted=True,
                                  inliers=100, t_sample_ns=int(t_ns))  # fmt: skip
        core.tracker.track = lambda *a, _r=res, **k: _r  # type: ignore[method-assign]
        pose, _ = core.on_frame(image, int(t_ns), i)
        qualities.append(pose.quality)
    return qualities


def test_the_tracker_core_reports_a_frozen_picture_lost_and_takes_no_keyframe() -> None:
    t = np.arange(300) / 30.0
    truth = hover_attitude(t, seed=21)
    vis = noisy(truth, VIS_SIGMA, 22)
    vis[150:180] = vis[149]
    core = _core()
    q = _fly(core, truth, vis, noisy(truth, NAV_SIGMA, 23))
    assert "lost" not in q[:150]
    first = q.index("lost")
    # 0.5 s here: this seed's hover turns little in that second (navdata's spread 4.5x its noise at detection)
    assert 150 <= first <= 150 + 18 and q[179] == "lost" and q[-1] == "good"
    assert core.stats.freezes == 1 and core.stats.frozen >= 180 - first
    assert "frozen picture" in core.stats.last_error
    assert core.stats.lost == 0  # the tracker itself never lost the (frozen) picture


def test_the_frozen_core_refuses_a_keyframe_and_the_detector_can_be_switched_off() -> None:
    t = np.arange(200) / 30.0
    truth = hover_attitude(t, seed=31)
    vis = noisy(truth, VIS_SIGMA, 32)
    vis[150:] = vis[149]
    core = _core()
    core._in_flight = None
    assert _fly(core, truth, vis, noisy(truth, NAV_SIGMA, 33))[-1] == "lost"
    out = core.request_keyframe()
    assert not out.ok and "frozen" in out.message
    off = _core(TrackerConfig(freeze_detection=False))
    assert "lost" not in _fly(off, truth, vis, noisy(truth, NAV_SIGMA, 33))


def test_the_history_interpolates_across_a_navdata_gap_wider_than_its_window() -> None:
    """The navdata the detector reads: a gap in the samples wider than the +-window gave NaN (an empty mean)."""
    from services.vision.sample_history import SampleHistory

    h = SampleHistory(2, span_s=2.0)
    for t_ms in (0, 5, 10, 200, 205):
        h.add(t_ms * 1_000_000, (t_ms * 1e-3, 0.0))
    v = h.at(100_000_000, 25_000_000)
    assert v is not None and v[0] == pytest.approx(0.1) and np.all(np.isfinite(v))
