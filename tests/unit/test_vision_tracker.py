"""The tracker (services/vision/tracker.py) against a known map of rendered frames: millimetre pose along a small
motion, keyframe requests, fusion priors, loss on a covered camera and relocalisation, and the world covariance."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from services.vision.config import TrackerConfig
from services.vision.se3 import exp_se3, inverse, log_so3
from services.vision.tracker import Tracker, make_keyframe, world_covariance
from tests.unit.test_vision_patch import CAMERA, keyframe_pose, moved, render, synthetic_map

N_FRAMES = 20
FRAME_NS = 33_333_333
BLACK = np.zeros((360, 640), np.uint8)


def trajectory_pose(k: int, n: int = N_FRAMES) -> np.ndarray:
    """12 cm right, 3 cm up, 10 cm forward and 4 degrees of yaw over n frames, from the keyframe."""
    s = k / n
    return moved(keyframe_pose(), [0.12 * s, -0.03 * s, 0.10 * s, 0.0, math.radians(4.0) * s, 0.0])


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(position error [mm], rotation error [deg])."""
    e_t = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])) * 1e3
    e_r = float(np.degrees(np.linalg.norm(log_so3(T_est[:3, :3].T @ T_true[:3, :3]))))
    return e_t, e_r


@pytest.fixture(scope="module")
def tracked():
    """Track the trajectory frame by frame (keyframe distance threshold lowered to 3 % of the depth, ~9 cm, so the
    run also exercises the keyframe request)."""
    m = synthetic_map()
    assert len(m.points) >= 300
    tracker = Tracker(m, CAMERA, TrackerConfig(keyframe_distance_depth_fraction=0.03))
    frames = [render(trajectory_pose(k), seed=100 + k) for k in range(N_FRAMES + 1)]
    results, cpu_ms = [], []
    for k, img in enumerate(frames):
        c0 = time.thread_time()
        results.append(tracker.track(img, k * FRAME_NS, k))
        cpu_ms.append((time.thread_time() - c0) * 1e3)
    return m, tracker, results, cpu_ms


def test_tracking_a_known_map_is_millimetre_accurate(tracked):
    m, _, results, cpu_ms = tracked
    errs = np.array([pose_error(r.T_world_cam, trajectory_pose(k)) for k, r in enumerate(results)])
    stages = {k: float(np.median([r.timings[k] for r in results[1:]])) for k in results[1].timings}
    print(
        f"\ntracking: max error {errs[:, 0].max():.2f} mm / {errs[:, 1].max():.3f} deg over {len(results)} frames, "
        f"median {np.median([r.inliers for r in results]):.0f} inliers of "
        f"{np.median([r.attempted for r in results]):.0f} attempted ({len(m.points)} map points)\n"
        f"track() median {np.median([r.timings['total'] for r in results[1:]]):.1f} ms/frame wall, "
        f"{np.median(cpu_ms[1:]):.1f} ms CPU; stages (wall ms): " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items())
    )
    assert all(r.quality == "good" for r in results)
    assert errs[:, 0].max() < 5.0
    assert errs[:, 1].max() < 0.2
    assert not any(r.relocalised for r in results)
    # Statistics went into the map points.
    assert sum(p.n_attempted for p in m.points.values()) >= sum(r.attempted for r in results)
    assert sum(p.n_found for p in m.points.values()) > 0.5 * sum(p.n_attempted for p in m.points.values())
    # Found points for the viewer: level-0 pixels near the truth.
    r = results[-1]
    T_cw = inverse(trajectory_pose(N_FRAMES))
    p = np.array([m.points[int(i)].p_world for i in r.found.ids])
    uv_true = CAMERA.project(p @ T_cw[:3, :3].T + T_cw[:3, 3])
    err = np.linalg.norm(r.found.uv - uv_true, axis=1)[r.found.inlier]
    assert np.median(err) < 0.3 and r.found.inlier.sum() == r.inliers


def test_covariance_is_world_frame_and_consistent(tracked):
    _, _, results, _ = tracked
    errs = np.array([np.r_[r.T_world_cam[:3, 3] - trajectory_pose(k)[:3, 3]] for k, r in enumerate(results)])
    for r in results:
        C = r.covariance
        assert C.shape == (6, 6) and np.allclose(C, C.T)
        assert np.all(np.linalg.eigvalsh(C) > 0)
        # Millimetre-level uncertainty in position, millidegrees in angle.
        assert np.sqrt(np.diag(C)[:3]).max() < 5e-3
        assert np.sqrt(np.diag(C)[3:]).max() < math.radians(0.1)
    # The reported sigma is not wildly off the actual errors (position, all frames pooled; factor 4 either way).
    sig = np.sqrt(np.mean([np.diag(r.covariance)[:3] for r in results], axis=0))
    rms = np.sqrt(np.mean(errs**2, axis=0))
    assert np.all(rms < 4.0 * sig + 2e-4) and np.all(sig < 4.0 * rms + 2e-4)


def test_world_covariance_matches_sampled_perturbations():
    """Sample camera-frame twists, perturb T_cam_world on the left, measure the camera centre and world-frame
    rotation changes: their covariance is world_covariance(...)."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6)) * np.r_[1e-3, 2e-3, 3e-3, 1e-3, 5e-4, 2e-3][:, None]
    cov = A @ A.T
    T_wc = exp_se3([1.0, -2.0, 0.5, 0.3, -1.0, 0.4])
    T_cw = inverse(T_wc)
    samples = []
    for xi in rng.multivariate_normal(np.zeros(6), cov, 20000):
        T2 = inverse(exp_se3(xi) @ T_cw)
        samples.append(np.r_[T2[:3, 3] - T_wc[:3, 3], log_so3(T2[:3, :3] @ T_wc[:3, :3].T)])
    C_mc = np.cov(np.array(samples).T)
    C = world_covariance(cov, T_wc)
    assert np.abs(C - C_mc).max() < 0.05 * np.abs(C).max()


def test_keyframe_wanted_only_when_far_from_every_keyframe(tracked):
    _, _, results, _ = tracked
    wanted = [r.keyframe_wanted for r in results]
    dist_cm = [100 * np.linalg.norm(trajectory_pose(k)[:3, 3] - keyframe_pose()[:3, 3]) for k in range(len(results))]
    # Scene depth ~3 m: 3 % is ~9 cm; the minimum interval 0.6 s is 18 frames.
    assert not any(w for w, d in zip(wanted, dist_cm, strict=True) if d < 7.0)
    assert wanted[-1] and dist_cm[-1] > 12.0


def test_prior_from_fusion_is_used():
    """A 6 cm jump with no motion history: from the keyframe pose the fine stage alone would be stretched; with the
    fusion's prior the result is exact."""
    m = synthetic_map()
    tracker = Tracker(m, CAMERA)
    T_true = moved(keyframe_pose(), [0.06, 0.0, 0.03, 0.0, math.radians(2.0), 0.0])
    prior = T_true @ exp_se3([0.004, -0.003, 0.002, 0.002, -0.002, 0.001])  # a few mm / 0.1 degree off
    r = tracker.track(render(T_true, seed=55), 0, 0, prior_T_world_cam=prior)
    e_t, e_r = pose_error(r.T_world_cam, T_true)
    assert r.quality == "good" and e_t < 3.0 and e_r < 0.1


def test_a_wrong_fusion_prior_falls_back_to_the_motion_model():
    """A filter 25 cm and 5 degrees off (a bad estimate): the tracker does not follow it into a lost frame, the
    motion model it kept from the previous frames finds the pose."""
    m = synthetic_map()
    tracker = Tracker(m, CAMERA)
    for k in range(4):
        assert tracker.track(render(trajectory_pose(k), seed=300 + k), k * FRAME_NS, k).quality == "good"
    T_true = trajectory_pose(4)
    wrong = T_true @ exp_se3([0.25, -0.1, 0.1, 0.0, math.radians(5.0), 0.0])
    r = tracker.track(render(T_true, seed=304), 4 * FRAME_NS, 4, prior_T_world_cam=wrong)
    e_t, e_r = pose_error(r.T_world_cam, T_true)
    assert r.quality == "good" and e_t < 3.0 and e_r < 0.1, (r.quality, e_t, e_r)


def test_covered_camera_is_lost_and_the_relocaliser_recovers(tracked):
    _, tracker, _, _ = tracked
    t = (N_FRAMES + 1) * FRAME_NS
    for k in range(3):
        r = tracker.track(BLACK, t + k * FRAME_NS, 100 + k)
        assert r.quality == "lost" and not r.relocalised and not r.keyframe_wanted
        assert np.all(np.isinf(np.diag(r.covariance)))
    T_true = trajectory_pose(N_FRAMES)
    r = tracker.track(render(T_true, seed=777), t + 3 * FRAME_NS, 103)
    e_t, e_r = pose_error(r.T_world_cam, T_true)
    print(f"\nrelocalised: {e_t:.2f} mm, {e_r:.3f} deg, relocaliser {r.timings['relocalise']:.1f} ms")
    assert r.quality == "good" and r.relocalised
    assert e_t < 10.0 and e_r < 0.2
    # And the next frame tracks normally again.
    r2 = tracker.track(render(T_true, seed=778), t + 4 * FRAME_NS, 104)
    assert r2.quality == "good" and not r2.relocalised


def test_relocalises_after_a_jump_while_covered():
    """Covered, then uncovered 20 cm and 8 degrees of yaw away from the keyframe: the relocaliser's rotated prior
    brings the tracker back (the motion model alone could not)."""
    m = synthetic_map()
    tracker = Tracker(m, CAMERA)
    assert tracker.track(render(keyframe_pose(), seed=1), 0, 0).quality == "good"
    assert tracker.track(BLACK, FRAME_NS, 1).quality == "lost"
    T_true = moved(keyframe_pose(), [-0.2, 0.05, 0.1, 0.02, math.radians(-8.0), 0.0])
    r = tracker.track(render(T_true, seed=2), 2 * FRAME_NS, 2)
    e_t, e_r = pose_error(r.T_world_cam, T_true)
    assert r.quality == "good" and r.relocalised and e_t < 10.0 and e_r < 0.2


def test_make_keyframe_has_corners_and_thumbnail():
    img = render(keyframe_pose(), seed=3)
    kf = make_keyframe(img, keyframe_pose(), CAMERA, frame_number=7, t_sample_ns=123)
    cfg = TrackerConfig()
    assert len(kf.pyramid) == cfg.pyramid_levels and len(kf.corners) == cfg.pyramid_levels
    assert all(0 < len(c.uv) <= cfg.keyframe_max_corners[i] for i, c in enumerate(kf.corners))
    assert kf.thumbnail is not None and kf.thumbnail.shape == (45, 80) and kf.thumbnail.dtype == np.float32
    assert abs(float(kf.thumbnail.mean())) < 1e-3
    assert kf.frame_number == 7 and kf.t_sample_ns == 123 and np.allclose(kf.T_world_cam, keyframe_pose())


def test_config_ranges_are_checked():
    with pytest.raises(ValueError, match="coarse_radius_px"):
        TrackerConfig(coarse_radius_px=0.0)
    with pytest.raises(ValueError, match="lost_found_fraction"):
        TrackerConfig(good_found_fraction=0.2, lost_found_fraction=0.3)
    with pytest.raises(ValueError, match="keyframe_max_corners"):
        TrackerConfig(keyframe_max_corners=(10, 10))
    assert TrackerConfig().as_dict()["pyramid_levels"] == 4
