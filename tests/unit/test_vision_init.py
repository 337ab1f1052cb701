"""Map initialisation (services/vision/init.py) on rendered frames with exact ground truth: the paper's 10 cm
sideways move gives a metric, accurate map in college-room; a pure rotation or a too-small move fails with a reason;
a plane (bare-wall, a textured wall) is initialised from the homography, the motion prior picks its solution and
rejects a contradicting one; the gymnasium at the standard move fails, telling the operator to move farther."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.renderer import Renderer
from services.sim.scene import load_scene, parse_scene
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


def truth_pairs(m: Map, inv: np.ndarray, R1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(map position, true position) [m] of every point with a trustworthy truth (its 3x3 inverse-depth
    neighbourhood in keyframe 1 varies < 2 %, so no depth edge), both in the map frame: world rotation, origin at
    keyframe 1 (R1 its rotation)."""
    est, true = [], []
    for p in m.points.values():
        u, v = (round(float(x)) for x in p.source_uv)
        w = inv[v - 1 : v + 2, u - 1 : u + 2]
        if w.size < 9 or w.min() <= 0 or w.max() / w.min() > 1.02:
            continue
        xy = CAMERA.unproject(p.source_uv[None])[0]
        est.append(p.p_world)
        true.append(R1 @ (np.r_[xy, 1.0] / float(inv[v, u])))
    return np.reshape(est, (-1, 3)), np.reshape(true, (-1, 3))


def _truth_errors(m: Map, world) -> tuple[np.ndarray, np.ndarray]:
    """Per point with a trustworthy truth: position error [m] and distance ratio map / truth from keyframe 1's
    centre (the map origin)."""
    est, true = truth_pairs(m, world["inv_depth1"], world["T1"][:3, :3])
    return np.linalg.norm(est - true, axis=1), np.linalg.norm(est, axis=1) / np.linalg.norm(true, axis=1)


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


# --- planes, far scenes and the motion prior ---------------------------------------------------------------------


def _right_up_pair(scene, seed: int, right_m: float = 0.10, up_m: float = 0.15):
    """Keyframe 1 at the take-off pose, keyframe 2 `right_m` to the camera's right and `up_m` up (the control's init
    maneuver); returns the images, keyframe 1's pose, the true move (map frame = world frame here: start yaw 0,
    origin at keyframe 1) and the prior (its direction in keyframe 1's camera frame)."""
    r = Renderer(scene, CAMERA)
    T1 = scene.takeoff_camera_pose()
    T2 = T1.copy()
    T2[:3, 3] += right_m * T1[:3, 0] + np.array([0.0, 0.0, up_m])
    delta = T2[:3, 3] - T1[:3, 3]
    prior = T1[:3, :3].T @ delta / np.linalg.norm(delta)
    return _render(r, T1, seed), _render(r, T2, seed + 1), T1, delta, prior


def _init(img1, img2, T1, delta, prior, config: InitConfig | None = None) -> InitResult:
    ini = Initialiser(config)
    ini.start(img1, CAMERA, T1[:3, :3])
    return ini.finish(img2, CAMERA, float(np.linalg.norm(delta)), motion_prior_cam1=prior)


def _kf2_error(res: InitResult, delta: np.ndarray) -> tuple[float, float]:
    """Keyframe 2's position error [m] and direction error [deg] in the map frame."""
    assert res.map is not None
    c2 = res.map.keyframes[1].centre
    ang = math.degrees(math.acos(np.clip(c2 @ delta / (np.linalg.norm(c2) * np.linalg.norm(delta)), -1.0, 1.0)))
    return float(np.linalg.norm(c2 - delta)), ang


@pytest.mark.parametrize("seed", [1, 21])
def test_bare_wall_initialises_from_the_homography(seed):
    """The plain wall with the radiator: a plane (the essential matrix's degenerate case) with repeated fins (LK
    locks one fin off). Before: 'ok' with 196 points and keyframe 2 18 cm off. Now: the fin tracks are dropped as
    ambiguous, the homography is chosen and keyframe 2 sits within 2 cm of the truth."""
    img1, img2, T1, delta, prior = _right_up_pair(load_scene("bare-wall"), seed)
    res = _init(img1, img2, T1, delta, prior)
    assert res.ok, res.reason
    err, ang = _kf2_error(res, delta)
    print(f"\nbare-wall: {res.model} (R_H {res.homography_ratio:.2f}), {res.n_points} points, {res.n_ambiguous} "
          f"ambiguous tracks dropped, keyframe 2 off by {err * 100:.1f} cm / {ang:.1f} deg")  # fmt: skip
    assert res.model == "homography"
    assert res.n_ambiguous > 30  # the radiator's fins
    assert err < 0.02 and res.n_points >= 100


def _textured_wall():
    """One textured wall 2 m ahead filling the view: a pure plane with plenty of texture."""
    return parse_scene(
        {
            "scene": {"name": "textured-wall"},
            "plane": [
                {"name": "wall", "center_m": [2.0, 0.0, 1.0], "size_m": [8.0, 4.0], "yaw_rad": math.pi,
                 "texture": {"name": "astronaut", "repeat_m": 2.0}},
            ],
        }
    )  # fmt: skip


def test_a_textured_plane_picks_the_homography_and_the_prior_picks_its_solution():
    """A plane leaves two motions that explain the images equally (the homography's twofold ambiguity; the
    essential matrix fits both): the homography is chosen by ORB-SLAM's score ratio, and the prior decides between
    its solutions; without a prior the init either refuses (naming the ambiguity) or must be right."""
    img1, img2, T1, delta, prior = _right_up_pair(_textured_wall(), 5)
    res = _init(img1, img2, T1, delta, prior)
    assert res.ok, res.reason
    err, ang = _kf2_error(res, delta)
    print(f"\ntextured wall: {res.model} (R_H {res.homography_ratio:.2f}), {res.n_points} points, keyframe 2 off by "
          f"{err * 100:.1f} cm / {ang:.1f} deg")  # fmt: skip
    assert res.model == "homography" and res.homography_ratio > InitConfig().homography_ratio
    assert err < 0.02
    no_prior = _init(img1, img2, T1, delta, None)
    if no_prior.ok:
        assert _kf2_error(no_prior, delta)[0] < 0.02
    else:
        assert "planar" in no_prior.reason and "prior" in no_prior.reason, no_prior.reason


def test_a_contradicting_prior_fails_an_otherwise_fine_init(world):
    """College-room, 10 cm to the right: with the right prior it initialises; with a prior pointing left it fails,
    and the reason names the prior."""
    right = world["T1"][:3, :3].T @ world["T1"][:3, 0]  # the camera's +x: (1, 0, 0)
    ini = Initialiser()
    ini.start(world["img1"], CAMERA, world["T1"][:3, :3])
    ok = ini.finish(world["img2"], CAMERA, BASELINE_M, motion_prior_cam1=right)
    assert ok.ok and ok.model == "essential" and ok.prior_angle_deg < 10.0, ok.reason
    # The near room fixes the direction well: by default the images overrule a contradicting prior, flagged so
    # the mapper takes the scale from the altimeter or refuses (this sideways move has no climb: refused there).
    ini.start(world["img1"], CAMERA, world["T1"][:3, :3])
    over = ini.finish(world["img2"], CAMERA, BASELINE_M, motion_prior_cam1=-right)
    assert over.ok and over.prior_overruled and over.prior_angle_deg > 150.0, over.reason
    ini = Initialiser(InitConfig(prior_overrule_sigma_deg=0.0))
    ini.start(world["img1"], CAMERA, world["T1"][:3, :3])
    res = ini.finish(world["img2"], CAMERA, BASELINE_M, motion_prior_cam1=-right)
    assert not res.ok and res.map is None
    assert "prior" in res.reason, res.reason
    with pytest.raises(ValueError):
        ini.finish(world["img2"], CAMERA, BASELINE_M, motion_prior_cam1=[0.0, 0.0, 0.0])


@pytest.mark.parametrize("seed", [1, 11, 31])
def test_gymnasium_at_the_standard_move_is_right_or_says_move_farther(seed):
    """The 36 x 20 x 8 m hall at 10 cm right + 15 cm up (18 cm): without the prior it gave 'forward'. Measured
    over 20 noise seeds: none initialises — 12 contradict the prior, 5 agree with it (then 4.7-12.5 deg off) but the
    tracks fix the direction only to +-1.6-2.9 deg (1 sigma), 3 look like a pure rotation; every reason tells the
    operator to move farther. Should one ever succeed, its direction must be within 10 deg."""
    img1, img2, T1, delta, prior = _right_up_pair(load_scene("gymnasium"), seed)
    res = _init(img1, img2, T1, delta, prior)
    print(f"\ngymnasium seed {seed}: ok {res.ok} model {res.model} R_H {res.homography_ratio:.2f} "
          f"{res.n_tracked} tracks ({res.n_ambiguous} ambiguous): {res.reason}")  # fmt: skip
    if res.ok:
        assert _kf2_error(res, delta)[1] < 10.0
    else:
        assert res.map is None and "farther" in res.reason, res.reason


def test_prior_and_model_config_checks():
    with pytest.raises(ValueError):
        InitConfig(max_prior_angle_deg=0.0)
    with pytest.raises(ValueError):
        InitConfig(max_prior_angle_deg=120.0)
    with pytest.raises(ValueError):
        InitConfig(homography_ratio=1.5)
    with pytest.raises(ValueError):
        InitConfig(ambiguity_radius_px=4.0, ambiguity_exclusion_px=8.0)


# --- a wind the navdata-only filter does not see: the images overrule its direction ---------------------------


def test_a_wind_drift_the_filter_missed_is_overruled_by_a_near_scene_and_refused_in_a_far_one():
    """House-frontage on the bus: 1 m/s of wind carried the drone 1-2 m sideways during the manoeuvre while the
    navdata-only filter saw it hold still, so its motion prior (10 cm right + 25 cm up) was ~90 deg from the true
    move (here 60 cm left + 25 cm up). The near house fixes the direction to < 0.6 deg: the essential matrix's
    solution overrules the prior and is right. With overruling off the same pair is refused; the far gymnasium
    (direction fixed only to ~1 deg) is refused at the same move and the same wrong prior; and a wrong RANSAC
    solution with a small sigma (seed 1 without intermediate frames: 181 of 320 tracks, 90 deg off) is refused for
    explaining too few of the tracks."""
    wrong_prior_world = np.array([0.0, -0.10, 0.25])  # the filter's move: right (world -y at yaw 0) and up
    img1, img2, T1, delta, _ = _right_up_pair(load_scene("house-frontage"), 7, right_m=-0.6, up_m=0.25)
    prior = T1[:3, :3].T @ wrong_prior_world / np.linalg.norm(wrong_prior_world)
    res = _init(img1, img2, T1, delta, prior)
    assert res.ok, res.reason
    assert res.prior_overruled and res.prior_angle_deg > 70.0
    assert res.direction_sigma_deg <= InitConfig().prior_overrule_sigma_deg
    assert _kf2_error(res, delta)[1] < 2.0
    off = _init(img1, img2, T1, delta, prior, InitConfig(prior_overrule_sigma_deg=0.0))
    assert not off.ok and off.map is None and "prior" in off.reason, off.reason
    agreeing = _init(img1, img2, T1, delta, T1[:3, :3].T @ delta / np.linalg.norm(delta))
    assert agreeing.ok and not agreeing.prior_overruled
    g1, g2, gT1, gdelta, _ = _right_up_pair(load_scene("gymnasium"), 3, right_m=-0.6, up_m=0.25)
    far = _init(g1, g2, gT1, gdelta, gT1[:3, :3].T @ wrong_prior_world / np.linalg.norm(wrong_prior_world))
    assert not far.ok and far.map is None and "overrule" in far.reason, far.reason
    w1, w2, wT1, wdelta, _ = _right_up_pair(load_scene("house-frontage"), 1, right_m=-0.6, up_m=0.25)
    wrong = _init(w1, w2, wT1, wdelta, wT1[:3, :3].T @ wrong_prior_world / np.linalg.norm(wrong_prior_world))
    assert not wrong.ok and wrong.map is None and "tracks" in wrong.reason, wrong.reason
