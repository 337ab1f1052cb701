"""Map initialisation with the navdata attitude's relative rotation known (services/vision/known_rotation.py, the
`rotation_prior_cam2_cam1` of `Initialiser.finish`): exact synthetic geometry first, then a rendered gymnasium pair
(the far hall, ~10 m) where the five-point algorithm's map is wrong and the known-rotation one right."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.renderer import Renderer
from services.sim.scene import load_scene
from services.vision import known_rotation
from services.vision.camera import FovCamera
from services.vision.init import Initialiser, InitResult
from services.vision.map import Map
from services.vision.mapper_config import InitConfig
from services.vision.se3 import exp_so3
from tests.unit.test_vision_init import truth_pairs

CAMERA = FovCamera.ardrone2_front()


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b) / float(np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def test_known_rotation_recovers_a_small_parallax_translation_with_outliers():
    """Points 8-12 m away, a 20 cm move (~1 deg of parallax), 0.3 px noise, 20 % outliers: the 2-point RANSAC with
    the true rotation finds the direction to a degree and flags the outliers."""
    rng = np.random.default_rng(3)
    n = 300
    p1 = np.c_[rng.uniform(-6, 6, n), rng.uniform(-3, 3, n), rng.uniform(8, 12, n)]
    R = exp_so3([0.004, -0.01, 0.002])
    c2 = np.array([0.2, -0.15, 0.0])  # keyframe 2's centre, keyframe-1 frame
    t = -R @ c2
    p2 = p1 @ R.T + t
    f = 300.0
    xy1 = p1[:, :2] / p1[:, 2:] + rng.normal(0, 0.3 / f, (n, 2))
    xy2 = p2[:, :2] / p2[:, 2:] + rng.normal(0, 0.3 / f, (n, 2))
    bad = rng.random(n) < 0.2
    xy2[bad] += rng.uniform(-0.05, 0.05, (int(bad.sum()), 2))
    est = known_rotation.estimate(xy1, xy2, R, 1.0 / f, math.radians(0.01))
    assert est is not None
    direction = -est.R.T @ est.t
    assert min(_angle_deg(direction, c2), _angle_deg(-direction, c2)) < 1.0
    assert est.rotation_change_deg < 0.05
    gross = bad & (np.abs(xy2 - (p2[:, :2] / p2[:, 2:])).max(axis=1) > 5 / f)
    assert est.inliers[gross].mean() < 0.1  # (an outlier moved along its epipolar line stays consistent)
    assert est.inliers[~bad].mean() > 0.95


def _depth_ratio(m: Map, inv: np.ndarray, R1: np.ndarray) -> float:
    """Median distance ratio map / truth from keyframe 1's centre of the points with a trustworthy truth."""
    est, true = truth_pairs(m, inv, R1)
    return float(np.median(np.linalg.norm(est, axis=1) / np.linalg.norm(true, axis=1)))


@pytest.fixture(scope="module")
def gym_pair():
    """Gymnasium, keyframe 2 50 cm right and 15 cm up (the mission's third manoeuvre) and tilted by a random ~1 deg
    (seed 4); the rotation prior is the true relative rotation 0.15 deg off per axis (the navdata's accuracy)."""
    scene = load_scene("gymnasium")
    r = Renderer(scene, CAMERA)
    T1 = scene.takeoff_camera_pose()
    rng = np.random.default_rng(504)
    T2 = T1.copy()
    T2[:3, 3] += 0.5 * T1[:3, 0] + np.array([0.0, 0.0, 0.15])
    T2[:3, :3] = exp_so3(rng.normal(0, math.radians(1.0), 3)) @ T1[:3, :3]
    R21 = T2[:3, :3].T @ T1[:3, :3]
    R_prior = exp_so3(rng.normal(0, math.radians(0.15), 3)) @ R21
    delta = T2[:3, 3] - T1[:3, 3]
    img1 = r.render(T1, noise_sigma=2.0, rng=np.random.default_rng(4))
    img2 = r.render(T2, noise_sigma=2.0, rng=np.random.default_rng(5))
    return {"T1": T1, "delta": delta, "img1": img1, "img2": img2, "R_prior": R_prior, "R21": R21,
            "inv": r.render_layers(T1).inverse_depth}  # fmt: skip


ROTATION_ON = InitConfig(rotation_prior_sigma_deg=0.15)  # the offline setting (the default is 0.25, measured live)


def _init(g, R_prior: np.ndarray | None, config: InitConfig | None = None) -> InitResult:
    ini = Initialiser(config or ROTATION_ON)
    ini.start(g["img1"], CAMERA, g["T1"][:3, :3])
    prior = g["T1"][:3, :3].T @ g["delta"] / np.linalg.norm(g["delta"])
    return ini.finish(g["img2"], CAMERA, float(np.linalg.norm(g["delta"])), motion_prior_cam1=prior,
                      rotation_prior_cam2_cam1=R_prior)  # fmt: skip


def test_gymnasium_far_scene_initialises_right_with_the_rotation_known(gym_pair):
    """The five-point algorithm accepts this pair with a map 7 deg off the true direction whose points sit ~35 %
    too close; with the navdata's rotation (0.15 deg off) the direction is within 3.5 deg and the depths within
    10 %, and the bundle adjustment kept the rotation near the prior."""
    g = gym_pair
    old = _init(g, None)
    new = _init(g, g["R_prior"])
    assert new.ok, new.reason
    assert new.map is not None
    assert _angle_deg(new.map.keyframes[1].centre, g["delta"]) < 3.5
    assert abs(_depth_ratio(new.map, g["inv"], g["T1"][:3, :3]) - 1.0) < 0.10
    assert new.rotation_change_deg < 0.5
    assert new.map.keyframes[1].rotation_prior is not None
    R_w2 = new.map.keyframes[1].T_world_cam[:3, :3]
    R_w2_prior = g["T1"][:3, :3] @ g["R_prior"].T
    assert math.degrees(np.linalg.norm(np.linalg.svd(R_w2 - R_w2_prior)[1])) < 0.6  # the BA did not leave it
    # The five-point map on the same pair: accepted but wrong (the motivating failure), or refused.
    if old.ok:
        assert old.map is not None
        off = _angle_deg(old.map.keyframes[1].centre, g["delta"])
        assert off > 5.0 or abs(_depth_ratio(old.map, g["inv"], g["T1"][:3, :3]) - 1.0) > 0.2, off


def test_a_wrong_rotation_prior_is_refused(gym_pair):
    """A rotation prior 3 deg off the truth: the images pull the rotation away from it and the init fails naming
    the attitude (or, if it is held, the result's rotation change says so) — never a silent wrong map."""
    g = gym_pair
    wrong = exp_so3([0.0, math.radians(3.0), 0.0]) @ g["R21"]
    res = _init(g, wrong)
    print(f"\nwrong rotation prior: ok {res.ok} change {res.rotation_change_deg:.2f} deg: {res.reason}")
    assert not res.ok and res.map is None, res.rotation_change_deg
    with pytest.raises(ValueError, match="rotation"):
        _init(g, np.diag([1.0, 1.0, -1.0]))
