"""Map initialisation (services/vision/init.py) on rendered college-room frames with exact ground truth: the
paper's 10 cm sideways move gives a metric, accurate map; a pure rotation or a too-small move fails with a reason."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.renderer import Renderer
from services.sim.scene import load_scene
from services.vision.camera import FovCamera
from services.vision.init import Initialiser, InitResult
from services.vision.map import Map
from services.vision.mapper_config import InitConfig
from services.vision.se3 import exp_so3

CAMERA = FovCamera.ardrone2_front()
BASELINE_M = 0.10


def _render(renderer: Renderer, T: np.ndarray, seed: int) -> np.ndarray:
    return renderer.render(T, noise_sigma=2.0, rng=np.random.default_rng(seed))


@pytest.fixture(scope="module")
def world():
    """Renders (cached for the module): keyframe 1 at the take-off pose, keyframe 2 10 cm to the camera's right,
    two intermediate frames, a pure 3 deg pan and a 1 cm move; plus keyframe 1's exact inverse depth."""
    scene = load_scene("college-room")
    r = Renderer(scene, CAMERA)
    T1 = scene.takeoff_camera_pose()

    def moved(d: float) -> np.ndarray:
        T = T1.copy()
        T[:3, 3] += d * T1[:3, 0]
        return T

    T_rot = T1.copy()
    T_rot[:3, :3] = T1[:3, :3] @ exp_so3([0.0, math.radians(3.0), 0.0])
    return {
        "T1": T1,
        "T2": moved(BASELINE_M),
        "img1": _render(r, T1, 1),
        "img2": _render(r, moved(BASELINE_M), 2),
        "mid": [_render(r, moved(BASELINE_M * f), 10 + i) for i, f in enumerate((1 / 3, 2 / 3))],
        "img_rot": _render(r, T_rot, 3),
        "img_1cm": _render(r, moved(0.01), 4),
        "inv_depth1": r.render_layers(T1).inverse_depth,
    }


def _truth_errors(m: Map, world) -> tuple[np.ndarray, np.ndarray]:
    """Per point with a trustworthy truth (its 3x3 inverse-depth neighbourhood varies < 2 %, so no depth edge):
    position error [m] and distance ratio map / truth from keyframe 1's centre (the map origin)."""
    inv = world["inv_depth1"]
    R1 = world["T1"][:3, :3]
    errs, ratios = [], []
    for p in m.points.values():
        u, v = (round(float(x)) for x in p.source_uv)
        w = inv[v - 1 : v + 2, u - 1 : u + 2]
        if w.size < 9 or w.min() <= 0 or w.max() / w.min() > 1.02:
            continue
        xy = CAMERA.unproject(p.source_uv[None])[0]
        p_true = R1 @ (np.r_[xy, 1.0] / float(inv[v, u]))  # map frame: world rotation, origin at keyframe 1
        errs.append(np.linalg.norm(p.p_world - p_true))
        ratios.append(np.linalg.norm(p.p_world) / np.linalg.norm(p_true))
    return np.array(errs), np.array(ratios)


def _check_map(res: InitResult, world) -> None:
    assert res.ok, res.reason
    m = res.map
    assert m is not None and len(m.keyframes) == 2 and m.scale_metric
    k1, k2 = m.keyframes[0], m.keyframes[1]
    assert k1.fixed and not k2.fixed
    # Gravity-aligned map frame: keyframe 1 has exactly the given rotation, at the origin.
    np.testing.assert_allclose(k1.T_world_cam[:3, :3], world["T1"][:3, :3], atol=1e-9)
    np.testing.assert_allclose(k1.centre, 0.0, atol=1e-12)
    # Metric: the baseline is held, and keyframe 2 sits where it truly is (scale and direction within 2 %).
    assert abs(np.linalg.norm(k2.centre) - BASELINE_M) < 1e-4
    c2_true = world["T2"][:3, 3] - world["T1"][:3, 3]
    assert np.linalg.norm(k2.centre - c2_true) <= 0.02 * BASELINE_M
    # Keyframes carry pyramids and corners; points carry their patch source and both observations.
    assert len(k1.pyramid) == 4 and len(k1.corners) == 4 and all(len(c.uv) > 20 for c in k2.corners)
    for p in m.points.values():
        assert p.source_kf == 0 and p.source_level == 0 and set(p.observations) == {0, 1}
        np.testing.assert_array_equal(p.source_uv, p.observations[0])
    assert res.ba is not None and res.ba.final_inlier_rms_px < 0.5


def test_initialisation_from_a_10cm_sideways_move_is_metric_and_accurate(world):
    """Scale error <= 2 % (median distance ratio of the points vs truth), median point error a few cm, > 300
    points, BA RMS < 0.5 px."""
    ini = Initialiser()
    n = ini.start(world["img1"], CAMERA, world["T1"][:3, :3])
    assert n > 500
    res = ini.finish(world["img2"], CAMERA, BASELINE_M)
    _check_map(res, world)
    assert res.map is not None
    errs, ratios = _truth_errors(res.map, world)
    scale_err = abs(float(np.median(ratios)) - 1.0)
    assert res.ba is not None
    print(
        f"\ninit: {res.n_tracked} tracked, {res.n_inliers} inliers, {res.n_points} points, parallax "
        f"{res.median_parallax_deg:.2f} deg, scale error {scale_err * 100:.2f} %, point error median "
        f"{np.median(errs) * 100:.1f} cm / p90 {np.percentile(errs, 90) * 100:.1f} cm ({len(errs)} with truth), "
        f"BA RMS {res.ba.initial_rms_px:.3f} -> {res.ba.final_inlier_rms_px:.3f} px, {res.time_ms:.0f} ms"
    )
    assert res.n_points > 300 and len(errs) > 200
    assert scale_err <= 0.02
    assert np.median(errs) < 0.04 and np.percentile(errs, 90) < 0.12


def test_initialisation_through_intermediate_frames(world):
    """PTAM-style trails: the corners are tracked through two intermediate frames into keyframe 2."""
    ini = Initialiser()
    ini.start(world["img1"], CAMERA, world["T1"][:3, :3])
    for img in world["mid"]:
        assert ini.add_frame(img) > 500
    res = ini.finish(world["img2"], CAMERA, BASELINE_M)
    _check_map(res, world)
    assert res.map is not None
    _, ratios = _truth_errors(res.map, world)
    assert abs(float(np.median(ratios)) - 1.0) <= 0.02


def test_pure_rotation_fails_with_a_reason(world):
    ini = Initialiser()
    ini.start(world["img1"], CAMERA, world["T1"][:3, :3])
    res = ini.finish(world["img_rot"], CAMERA, BASELINE_M)
    assert not res.ok and res.map is None
    assert "rotation" in res.reason, res.reason
    assert ini.started  # a failed finish keeps keyframe 1: the operator can move on and try again


def test_too_small_a_baseline_fails_with_a_reason(world):
    """1 cm at ~3 m: ~0.15 deg of parallax, not enough for a trustworthy map."""
    ini = Initialiser()
    ini.start(world["img1"], CAMERA, world["T1"][:3, :3])
    res = ini.finish(world["img_1cm"], CAMERA, 0.01)
    assert not res.ok and res.map is None
    assert "parallax" in res.reason or "rotation" in res.reason, res.reason


def test_too_few_correspondences_fails_with_a_reason(world):
    """A blank second image: nothing tracks."""
    ini = Initialiser()
    ini.start(world["img1"], CAMERA, world["T1"][:3, :3])
    res = ini.finish(np.full_like(world["img2"], 128), CAMERA, BASELINE_M)
    assert not res.ok and "too few" in res.reason


def test_input_checks(world):
    ini = Initialiser()
    with pytest.raises(RuntimeError):
        ini.finish(world["img2"], CAMERA, BASELINE_M)
    with pytest.raises(ValueError):
        ini.start(world["img1"], CAMERA, 2.0 * np.eye(3))
    ini.start(world["img1"], CAMERA, world["T1"][:3, :3])
    with pytest.raises(ValueError):
        ini.finish(world["img2"], CAMERA, -0.1)
    with pytest.raises(ValueError):
        InitConfig(min_points=0)
