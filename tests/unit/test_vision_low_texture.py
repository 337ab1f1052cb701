"""The tracker in a texture-poor view (the simulator's bare-wall scene: plaster wall, radiator fins): coarse-level
dense search (`TrackerConfig.poor_search_level`, `poor_dense_search`) against PTAM's level-0 FAST-corner search, the
template texture guards against the radiator's stripes, and the patch-level pieces (`template_texture`, dense
candidates) on their own.

The sequence: a ground-truth map of the bare wall's take-off frame (a keyframe as the tracker makes one, exact
points at its FAST corners from the renderer's depth, `services.vision.synthetic.truth_map`), then frames along a
small move (4 cm right, 1.5 cm down, 1 deg of yaw), each frame encoded and decoded with the simulator's H.264
settings (the tracker sees these pictures in flight: the codec smooths the low-contrast plaster and adds block
edges)."""

from __future__ import annotations

import copy
import functools

import numpy as np
import pytest

from services.vision.config import TrackerConfig
from services.vision.features import Corners, build_pyramid, detect_fast
from services.vision.map import Keyframe, Map
from services.vision.patch import find_points_arrays, template_texture
from services.vision.se3 import inverse
from services.vision.synthetic import truth_map
from services.vision.tracker import Tracker, make_keyframe
from tests.unit.test_vision_patch import CAMERA, h264_frames, keyframe_pose, moved, render, renderer

SCENE = "bare-wall"
N_FRAMES = 24
FRAME_NS = 33_333_333
OLD: dict[str, object] = {"poor_search_level": 6}  # the search before: every point at its own level, FAST corners only


def trajectory_pose(k: int) -> np.ndarray:
    s = k / N_FRAMES
    return moved(keyframe_pose(SCENE), [0.04 * s, 0.015 * s, 0.0, 0.0, np.radians(1.0) * s, 0.0])


@functools.lru_cache(maxsize=1)
def frames() -> tuple[np.ndarray, ...]:
    """Frames 0..N_FRAMES through the simulator's H.264 encoder and the link's decoder (frame 0 is the map's)."""
    return h264_frames(trajectory_pose, N_FRAMES, SCENE, 500)


@functools.lru_cache(maxsize=1)
def _wall_map() -> Map:
    T0 = trajectory_pose(0)
    kf = make_keyframe(frames()[0], T0, CAMERA, keyframe_id=0)
    kf.fixed = True
    return truth_map(kf, renderer(SCENE).render_layers(T0).inverse_depth.astype(np.float64))


def wall_map(level0_only: bool = False) -> Map:
    """A fresh copy of the ground-truth map (the tracker counts its searches in the points); `level0_only`: only
    its level-0 points, as the two-keyframe initialisation makes them (services/vision/init.py), the map the
    tracker holds with right after the initialisation."""
    m = copy.deepcopy(_wall_map())
    if level0_only:
        for pid in [p.id for p in m.points.values() if p.source_level != 0]:
            m.remove_point(pid)
    return m


def radiator_ids(m: Map) -> set[int]:
    """Map points on the radiator's front face (scenes/bare-wall.toml: a box at x 1.74 +- 0.05, y 0.1 +- 0.7,
    z 0.55 +- 0.3)."""
    return {
        p.id
        for p in m.points.values()
        if abs(p.p_world[0] - 1.69) < 0.02 and abs(p.p_world[1] - 0.1) < 0.7 and 0.25 < p.p_world[2] < 0.85
    }


def track_sequence(config: dict[str, object] | None = None, level0_only: bool = False) -> dict[str, float]:
    m = wall_map(level0_only)
    cfg = TrackerConfig(**(config or {}))  # type: ignore[arg-type]
    tracker = Tracker(m, CAMERA, cfg)
    rad = radiator_ids(m)
    good, errs, rad_found, rad_wrong = 0, [], 0, 0
    for k in range(1, N_FRAMES + 1):
        r = tracker.track(frames()[k], k * FRAME_NS, k)
        T_true = trajectory_pose(k)
        good += r.quality == "good"
        if r.quality != "lost":
            errs.append(float(np.linalg.norm(r.T_world_cam[:3, 3] - T_true[:3, 3])))
        on_rad = np.array([i in rad for i in r.found.ids.tolist()], bool)
        if on_rad.any():
            T_cw = inverse(T_true)
            P = np.array([m.points[i].p_world for i in r.found.ids[on_rad].tolist()])
            uv, _ = CAMERA.project_valid(P @ T_cw[:3, :3].T + T_cw[:3, 3])
            rad_found += int(on_rad.sum())
            rad_wrong += int(np.count_nonzero(np.linalg.norm(r.found.uv[on_rad] - uv, axis=1) > 3.0))
    return {
        "good": good / N_FRAMES,
        "tracked": len(errs) / N_FRAMES,
        "rms_mm": 1e3 * float(np.sqrt(np.mean(np.square(errs)))) if errs else float("inf"),
        "radiator_found": rad_found,
        "radiator_wrong": rad_wrong / max(1, rad_found),
        "map_points": len(m.points),
    }


@pytest.fixture(scope="module")
def new() -> dict[str, float]:
    return track_sequence()


def test_bare_wall_is_a_texture_poor_view() -> None:
    """The mode switch is the existing rule (fewer than `poor_scene_corners` level-0 corners at `fast_threshold`):
    the bare wall is poor, the college room is not (its tracking is unchanged)."""
    cfg = TrackerConfig()
    n_wall = len(detect_fast(frames()[1], cfg.fast_threshold, border_px=cfg.fast_border_px).uv)
    college = render(keyframe_pose("college-room"), seed=1)
    n_college = len(detect_fast(college, cfg.fast_threshold, border_px=cfg.fast_border_px).uv)
    assert n_wall < cfg.poor_scene_corners <= n_college, (n_wall, n_college)


def test_bare_wall_tracks_good_with_the_coarse_dense_search(new: dict[str, float]) -> None:
    """The map of every level: good before and after, more accurate after. The map right after the
    initialisation (level-0 points only): never good before (the 8x8 level-0 patches do not see the plaster's
    texture), good on every frame after."""
    old = track_sequence(OLD)
    new0, old0 = track_sequence(level0_only=True), track_sequence(OLD, level0_only=True)
    for name, o, n in (("all levels", old, new), ("level 0 only", old0, new0)):
        print(f"\nbare wall, {name}, {n['map_points']} map points: before good {o['good']:.2f} tracked "
              f"{o['tracked']:.2f} rms {o['rms_mm']:.1f} mm; after good {n['good']:.2f} tracked {n['tracked']:.2f} "
              f"rms {n['rms_mm']:.1f} mm")  # fmt: skip
    assert new["good"] >= 0.9 and new["tracked"] == 1.0
    assert new["rms_mm"] <= 10.0 and new["rms_mm"] < old["rms_mm"]
    assert old0["good"] <= 0.5  # mostly "poor": found fractions under good_found_fraction
    assert new0["good"] >= 0.9 and new0["tracked"] == 1.0 and new0["rms_mm"] <= 10.0


def test_radiator_stripes_do_not_give_wrong_matches(new: dict[str, float]) -> None:
    """Dense candidates on the radiator's fins: the isotropy guard keeps the share of matches more than 3 px from
    the truth small; without it the stripes slide along themselves."""
    unguarded = track_sequence({"poor_min_template_isotropy": 0.0})
    print(f"\nradiator: wrong {new['radiator_wrong']:.3f} of {new['radiator_found']} guarded, "
          f"{unguarded['radiator_wrong']:.3f} of {unguarded['radiator_found']} unguarded")  # fmt: skip
    assert new["radiator_wrong"] <= 0.08
    assert unguarded["radiator_wrong"] >= 2 * new["radiator_wrong"] + 0.02


# --- patch-level pieces ---------------------------------------------------------------------------------------------


def _gradients(patch10: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gx = 0.5 * (patch10[1:9, 2:10] - patch10[1:9, 0:8])
    gy = 0.5 * (patch10[2:10, 1:9] - patch10[0:8, 1:9])
    return gx.reshape(64), gy.reshape(64)


def test_template_texture_tells_blobs_from_stripes_and_flat() -> None:
    yy, xx = np.mgrid[-5:5, -5:5].astype(float)
    blob = 40.0 * np.exp(-(xx**2 + yy**2) / 8.0)
    stripes = 40.0 * np.sin(xx * 2.0 * np.pi / 4.0)
    flat = np.full((10, 10), 120.0)
    for name, p, lo_min, iso in (("blob", blob, 1.0, 0.5), ("stripes", stripes, None, 0.0), ("flat", flat, None, 0.0)):
        lam_min, lam_max = template_texture(*_gradients(p))
        assert lam_min <= lam_max + 1e-12, name
        if lo_min is not None:
            assert lam_min >= lo_min and lam_min >= iso * lam_max, name
        else:
            assert lam_min < 1e-9, name


def test_dense_candidates_find_a_point_where_no_corner_is() -> None:
    """A map point searched at level 2 without any FAST corner in the target: not found from corners (PTAM's
    rule), found at its true place (median within 1 level-0 px) with dense candidates."""
    m = wall_map()
    T_true = trajectory_pose(4)
    img = frames()[4]
    pyr = build_pyramid(img, 4)
    none = [Corners(np.zeros((0, 2)), np.zeros(0)) for _ in pyr]
    pts = [p for p in m.points.values() if p.source_level == 2][:40]
    assert len(pts) >= 10
    T_cw = inverse(T_true)
    P = np.array([p.p_world for p in pts])
    uv_true, _ = CAMERA.project_valid(P @ T_cw[:3, :3].T + T_cw[:3, 3])
    kf: Keyframe = m.keyframes[0]
    args = (P, np.array([p.normal_world for p in pts]), np.full(len(pts), 2), np.array([p.source_uv for p in pts]),
            np.zeros(len(pts), np.int64), {0: kf}, pyr, none, T_cw, CAMERA, 6.0, uv_true + 2.0)  # fmt: skip
    assert not find_points_arrays(*args).found.any()
    d = find_points_arrays(*args, dense_from_level=2)
    ok = d.found & d.subpixel
    assert np.count_nonzero(ok) >= 0.7 * len(pts)
    assert np.median(np.linalg.norm(d.uv[ok] - uv_true[ok], axis=1)) <= 1.0  # a quarter of a level-2 pixel


def test_low_texture_tunables_are_range_checked() -> None:
    with pytest.raises(ValueError, match="poor_search_level"):
        TrackerConfig(poor_search_level=-1)
    with pytest.raises(ValueError, match="poor_min_template_isotropy"):
        TrackerConfig(poor_min_template_isotropy=1.5)
