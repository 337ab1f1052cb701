"""The mapper (services/vision/mapper.py + epipolar.py) on rendered college-room frames with exact ground truth: a
third keyframe re-finds existing points and adds accurate new points by epipolar search; idle global BA, culling,
map updates."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from services.sim.renderer import Renderer
from services.sim.scene import load_scene
from services.vision.camera import FovCamera
from services.vision.epipolar import epipolar_search, epipolar_search_batch, parallax_deg, triangulate
from services.vision.init import Initialiser, build_keyframe
from services.vision.map import Map
from services.vision.mapper import Mapper
from services.vision.mapper_config import MapperConfig
from services.vision.se3 import inverse, make_pose, transform

CAMERA = FovCamera.ardrone2_front()


@pytest.fixture(scope="module")
def world():
    """Keyframes 1 and 2 (10 cm sideways) initialise the map; keyframe 3 is 20 cm right, 5 cm up and 10 cm forward
    of keyframe 1, given its true pose (in the map frame: the world translated to keyframe 1's centre)."""
    scene = load_scene("college-room")
    r = Renderer(scene, CAMERA)
    T1 = scene.takeoff_camera_pose()

    def moved(right: float, up: float = 0.0, fwd: float = 0.0) -> np.ndarray:
        T = T1.copy()
        T[:3, 3] += right * T1[:3, 0] - up * T1[:3, 1] + fwd * T1[:3, 2]
        return T

    def img(T: np.ndarray, seed: int) -> np.ndarray:
        return r.render(T, noise_sigma=2.0, rng=np.random.default_rng(seed))

    T2, T3 = moved(0.1), moved(0.2, 0.05, 0.1)
    ini = Initialiser()
    ini.start(img(T1, 1), CAMERA, T1[:3, :3])
    res = ini.finish(img(T2, 2), CAMERA, 0.1)
    assert res.ok, res.reason
    assert res.map is not None
    T3_map = T3.copy()
    T3_map[:3, 3] -= T1[:3, 3]
    return {
        "T1": T1,
        "T3": T3,
        "T3_map": T3_map,
        "map": res.map,
        "img3": img(T3, 3),
        "inv1": r.render_layers(T1).inverse_depth,
        "inv3": r.render_layers(T3).inverse_depth,
    }


def _truth_point(inv: np.ndarray, T_map_cam: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
    """Map-frame truth of the surface seen at level-0 pixel uv (None near depth edges)."""
    u, v = (round(float(x)) for x in uv)
    w = inv[v - 1 : v + 2, u - 1 : u + 2]
    if w.size < 9 or w.min() <= 0 or w.max() / w.min() > 1.02:
        return None
    xy = CAMERA.unproject(np.asarray(uv, dtype=float)[None])[0]
    return transform(T_map_cam, np.r_[xy, 1.0] / float(inv[v, u]))[0]


@pytest.fixture(scope="module")
def mapped(world):
    """The map after adding keyframe 3 (a copy: the init map stays untouched)."""
    m = copy.deepcopy(world["map"])
    mapper = Mapper(m)
    kf = build_keyframe(m.new_keyframe_id(), world["img3"], world["T3_map"], CAMERA)
    v0 = m.version
    rep = mapper.add_keyframe(kf)
    print(
        f"\nadd_keyframe: {rep.n_refound}/{rep.n_refind_attempted} re-found, {rep.n_new_points} new of "
        f"{rep.n_candidates} candidates (target keyframe {rep.target_kf}), {rep.n_new_refound} extra observations, "
        f"{rep.time_ms:.0f} ms { ({k: round(v) for k, v in rep.stages_ms.items()}) }"
    )
    return mapper, kf, rep, v0


def test_third_keyframe_refinds_existing_points_accurately(world, mapped):
    """Existing points are found in the new keyframe (hundreds), where the truth projects (median < 0.3 px)."""
    mapper, kf, rep, _ = mapped
    m: Map = mapper.map
    assert rep.n_refound >= 200
    T1_map = world["T1"].copy()
    T1_map[:3, 3] = 0.0
    err = []
    for p in m.points.values():
        if p.source_kf == 0 and kf.id in p.observations:
            q = _truth_point(world["inv1"], T1_map, p.source_uv)
            if q is not None:
                uv_true = CAMERA.project(transform(inverse(world["T3_map"]), q))[0]
                err.append(np.linalg.norm(uv_true - p.observations[kf.id]))
    err_a = np.array(err)
    print(f"re-found vs truth: median {np.median(err_a):.2f} px, p90 {np.percentile(err_a, 90):.2f} px")
    assert len(err_a) >= 150
    assert np.median(err_a) < 0.3 and np.percentile(err_a, 90) < 1.5


def test_third_keyframe_adds_accurate_new_points_by_epipolar_search(world, mapped):
    """New points (source keyframe 3, on several pyramid levels, each observed in keyframe 3 and the epipolar
    target) lie on the true surface: median error < 4 cm at ~3 m over a ~15 cm baseline."""
    mapper, kf, rep, _ = mapped
    m: Map = mapper.map
    new = [p for p in m.points.values() if p.source_kf == kf.id]
    assert rep.n_new_points >= 100 and len(new) >= 0.9 * rep.n_new_points
    assert len({p.source_level for p in new}) >= 3
    for p in new:
        assert kf.id in p.observations and rep.target_kf in p.observations
    err = []
    for p in new:
        q = _truth_point(world["inv3"], world["T3_map"], p.source_uv)
        if q is not None:
            err.append(np.linalg.norm(q - p.p_world))
    err_a = np.array(err)
    print(f"new points vs truth: {len(err_a)} with truth, median {np.median(err_a) * 100:.1f} cm, "
          f"p90 {np.percentile(err_a, 90) * 100:.1f} cm")  # fmt: skip
    assert len(err_a) >= 80
    assert np.median(err_a) < 0.04 and np.percentile(err_a, 90) < 0.15


def test_local_ba_after_insertion_keeps_the_map_consistent(world, mapped):
    """Local BA ran with keyframe 0 held (not moved), keyframe 3 stays within 1 cm of its true pose, the scale
    (keyframe 1's distance from keyframe 0) is unchanged, RMS below 0.5 px, and the version grew."""
    mapper, kf, rep, v0 = mapped
    m: Map = mapper.map
    assert rep.ba is not None and not rep.ba.aborted
    assert rep.ba.final_inlier_rms_px < 0.5
    np.testing.assert_array_equal(m.keyframes[0].T_world_cam, world["map"].keyframes[0].T_world_cam)
    assert abs(np.linalg.norm(m.keyframes[1].centre) - 0.1) < 1e-6
    assert np.linalg.norm(m.keyframes[kf.id].centre - world["T3_map"][:3, 3]) < 0.01
    assert m.version > v0
    assert mapper.needs_global_ba()


def test_idle_global_ba_then_nothing_to_do(mapped):
    mapper, _, _, _ = mapped
    m = copy.deepcopy(mapper.map)
    idle = Mapper(m, mapper.config)
    res = idle.run_idle(lambda: False)
    assert res is not None and not res.aborted and res.n_adjustable == len(m.keyframes) - 1
    assert res.final_inlier_rms_px <= res.initial_rms_px + 1e-9
    assert not idle.needs_global_ba()
    assert idle.run_idle(lambda: False) is None
    # An abort request before the first iteration: nothing done, still needed.
    m2 = copy.deepcopy(mapper.map)
    busy = Mapper(m2, mapper.config)
    r2 = busy.run_idle(lambda: True)
    assert r2 is not None and r2.aborted and r2.iterations == 0 and busy.needs_global_ba()


def test_tracker_statistics_cull_points(mapped):
    mapper, _, _, _ = mapped
    m = copy.deepcopy(mapper.map)
    mp = Mapper(m, MapperConfig(cull_min_attempts=20, cull_min_found_ratio=0.3))
    ids = sorted(m.points)[:10]
    mp.update_tracker_stats({i: (2, 30) for i in ids[:5]} | {i: (25, 30) for i in ids[5:]} | {-1: (0, 100)})
    assert mp.cull_tracker_outliers() == 5
    assert all(i not in m.points for i in ids[:5]) and all(i in m.points for i in ids[5:])


def test_map_update_message(mapped):
    """`map_update` carries the version, every good point with its patch source and normal, and keyframe poses."""
    mapper, kf, _, _ = mapped
    m: Map = mapper.map
    up = mapper.map_update(t_sample_ns=123, event="keyframe")
    assert up.version == m.version and up.reset_counter == m.reset_counter and up.event == "keyframe"
    assert len(up.point_ids) == len(m.points) and up.keyframe_ids == sorted(m.keyframes)
    i = up.point_ids.index(next(p.id for p in m.points.values() if p.source_kf == kf.id))
    p = m.points[up.point_ids[i]]
    np.testing.assert_allclose(up.points[3 * i : 3 * i + 3], p.p_world)
    assert up.point_source_kf[i] == kf.id and up.point_source_level[i] == p.source_level
    np.testing.assert_allclose(up.point_source_uv[2 * i : 2 * i + 2], p.source_uv)
    np.testing.assert_allclose(up.point_normals[3 * i : 3 * i + 3], p.normal_world)
    k = up.keyframe_ids.index(kf.id)
    np.testing.assert_allclose(up.keyframe_poses[7 * k : 7 * k + 3], m.keyframes[kf.id].centre)


def test_adding_a_keyframe_twice_or_to_an_empty_map_is_refused(world, mapped):
    mapper, kf, _, _ = mapped
    with pytest.raises(ValueError):
        mapper.add_keyframe(kf)
    with pytest.raises(ValueError):
        Mapper(Map()).add_keyframe(build_keyframe(0, world["img3"], world["T3_map"], CAMERA))


def test_triangulation_and_parallax():
    rng = np.random.default_rng(0)
    p = rng.uniform([-1, -1, 2], [1, 1, 5], (50, 3))
    Ta = np.eye(4)
    Tb = make_pose(np.eye(3), [0.2, 0.0, 0.0])
    xa = p[:, :2] / p[:, 2:]
    pb = transform(inverse(Tb), p)
    xb = pb[:, :2] / pb[:, 2:]
    np.testing.assert_allclose(triangulate(Ta, xa, Tb, xb), p, atol=1e-9)
    par = parallax_deg(p, Ta[:3, 3], Tb[:3, 3])
    assert np.all((par > 1.0) & (par < 6.0))


def test_epipolar_search_rejects_a_featureless_target(world, mapped):
    """A target keyframe whose image is blank: no candidate, no point (never a guess)."""
    mapper, kf, _, _ = mapped
    blank = build_keyframe(99, np.full_like(world["img3"], 100), mapper.map.keyframes[1].T_world_cam, CAMERA)
    c = kf.corners[0].uv[int(np.argmax(kf.corners[0].score))]
    assert epipolar_search(kf, 0, c, blank, 0.5, 10.0) is None


def test_batched_epipolar_search_matches_the_one_corner_search(world) -> None:
    """`epipolar_search_batch` (what the mapper runs) decides exactly as `epipolar_search` corner by corner, with the
    same matches (sub-pixel positions to 0.01 px, points to 1 mm), on every level of a real keyframe."""
    m = copy.deepcopy(world["map"])
    mapper = Mapper(m)
    kf = build_keyframe(m.new_keyframe_id(), world["img3"], world["T3_map"], CAMERA)
    m.add_keyframe(kf)
    target = mapper._epipolar_target(kf)
    assert target is not None
    d_min, d_max, _ = mapper._depth_range(kf)
    n_matches = 0
    for level in range(4):
        corners = kf.corners[level].uv[np.argsort(-kf.corners[level].score)[:120]]
        one = [epipolar_search(kf, level, c, target, d_min, d_max) for c in corners]
        batch = epipolar_search_batch(kf, level, corners, target, d_min, d_max)
        assert [a is None for a in one] == [b is None for b in batch], level
        for a, b in zip(one, batch, strict=True):
            if a is not None and b is not None:
                n_matches += 1
                np.testing.assert_allclose(b.uv_target, a.uv_target, atol=0.01)
                np.testing.assert_allclose(b.p_world, a.p_world, atol=1e-3)
                assert b.level == a.level and math.isclose(b.second_score, a.second_score, rel_tol=1e-3, abs_tol=1.0)
    assert n_matches >= 100
