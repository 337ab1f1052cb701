"""The tracker's level refinement in a texture-poor, far view (`TrackerConfig.poor_refine_radius_px`, tracker.py
`_refine_levels`): the simulator's gymnasium (~20 m to the far walls, a texture-poor view, so every point is searched
at `poor_search_level` 2 with 4 px of sigma) tracked against a ground-truth map of its take-off frame along a small
move, every frame through the simulator's H.264 settings. With the refinement the matches it can find again at
their own level 0 replace the level-2 ones and the pose is markedly more accurate; without it every match stays at
level 2. On the bare wall's plaster (level-0 patches match noise) the texture guard keeps it from making the pose
worse. And the patch search with every dense template too weak (the refinement's texture guard) finds nothing
rather than failing."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from services.vision.config import TrackerConfig
from services.vision.features import build_pyramid, detect_fast
from services.vision.map import Map
from services.vision.patch import find_points_arrays, prepare_target
from services.vision.se3 import inverse
from services.vision.synthetic import truth_map
from services.vision.tracker import Tracker, detect_corners, make_keyframe
from tests.unit import test_vision_low_texture as bare_wall
from tests.unit.test_vision_patch import CAMERA, h264_frames, keyframe_pose, moved, renderer

SCENE = "gymnasium"
N_FRAMES = 16
FRAME_NS = 33_333_333
OFF: dict[str, object] = {"poor_refine_radius_px": 0.0}


def trajectory_pose(k: int) -> np.ndarray:
    """5 cm right, 2 cm up, 6 cm forward and 0.5 deg of yaw over the sequence, from the take-off pose."""
    s = k / N_FRAMES
    return moved(keyframe_pose(SCENE), [0.05 * s, -0.02 * s, 0.06 * s, 0.0, np.radians(0.5) * s, 0.0])


@functools.lru_cache(maxsize=1)
def frames() -> tuple[np.ndarray, ...]:
    """Frames 0..N_FRAMES through the simulator's H.264 encoder and the link's decoder (frame 0 is the map's)."""
    return h264_frames(trajectory_pose, N_FRAMES, SCENE, 700)


def gym_map() -> Map:
    """A ground-truth map of the take-off frame, level-0 points only (what the two-keyframe initialisation makes)."""
    T0 = trajectory_pose(0)
    kf = make_keyframe(frames()[0], T0, CAMERA, keyframe_id=0)
    kf.fixed = True
    m = truth_map(kf, renderer(SCENE).render_layers(T0).inverse_depth.astype(np.float64))
    for pid in [p.id for p in m.points.values() if p.source_level != 0]:
        m.remove_point(pid)
    return m


def track_sequence(config: dict[str, object] | None = None) -> dict[str, float]:
    tracker = Tracker(gym_map(), CAMERA, TrackerConfig(**(config or {})))  # type: ignore[arg-type]
    errs, level0, found, good = [], 0, 0, 0
    for k in range(1, N_FRAMES + 1):
        r = tracker.track(frames()[k], k * FRAME_NS, k)
        good += r.quality == "good"
        if r.quality != "lost":
            errs.append(float(np.linalg.norm(r.T_world_cam[:3, 3] - trajectory_pose(k)[:3, 3])))
            level0 += int(np.count_nonzero(r.found.level[r.found.inlier] == 0))
            found += int(np.count_nonzero(r.found.inlier))
    return {
        "good": good / N_FRAMES,
        "tracked": len(errs) / N_FRAMES,
        "rms_mm": 1e3 * float(np.sqrt(np.mean(np.square(errs)))) if errs else float("inf"),
        "median_mm": 1e3 * float(np.median(errs)) if errs else float("inf"),
        "level0_share": level0 / max(1, found),
        "inliers": found / max(1, len(errs)),
    }


@pytest.fixture(scope="module")
def refined() -> dict[str, float]:
    return track_sequence()


def test_gymnasium_is_a_far_texture_poor_view() -> None:
    cfg = TrackerConfig()
    n = len(detect_fast(frames()[1], cfg.fast_threshold, border_px=cfg.fast_border_px).uv)
    assert n < cfg.poor_scene_corners, n
    assert cfg.poor_refine_radius_px > 0.0  # on by default


def test_refinement_makes_the_far_pose_more_accurate(refined: dict[str, float]) -> None:
    coarse = track_sequence(OFF)
    print(f"\ngymnasium: level 2 only median {coarse['median_mm']:.1f} rms {coarse['rms_mm']:.1f} mm "
          f"({coarse['inliers']:.0f} inliers/frame); refined median {refined['median_mm']:.1f} rms "
          f"{refined['rms_mm']:.1f} mm, {refined['level0_share']:.0%} of "
          f"{refined['inliers']:.0f} inliers at level 0")  # fmt: skip
    assert coarse["level0_share"] == 0.0  # every match at poor_search_level without it
    assert refined["level0_share"] >= 0.1
    assert refined["tracked"] == 1.0 and refined["good"] >= 0.9
    assert refined["inliers"] >= 0.8 * coarse["inliers"]  # the refinement keeps the points it cannot refine
    assert refined["median_mm"] < 0.6 * coarse["median_mm"]
    assert refined["rms_mm"] < 0.85 * coarse["rms_mm"]


def test_bare_wall_plaster_is_not_made_worse() -> None:
    """The texture guard: plaster's level-0 templates are too weak to be refined, so the bare wall tracks as well as
    without the refinement (within 0.5 mm RMS; without the guard, 2.3 -> 3.6 mm)."""
    on, off = bare_wall.track_sequence(), bare_wall.track_sequence(OFF)
    unguarded = bare_wall.track_sequence({"poor_refine_min_texture": 0.0})
    print(f"\nbare wall: unrefined {off['rms_mm']:.2f} mm, refined {on['rms_mm']:.2f} mm, without the texture guard "
          f"{unguarded['rms_mm']:.2f} mm")  # fmt: skip
    assert on["good"] >= 0.9 and on["tracked"] == 1.0
    assert on["rms_mm"] <= off["rms_mm"] + 0.5
    assert unguarded["rms_mm"] > on["rms_mm"]


def test_dense_search_with_only_weak_templates_finds_nothing() -> None:
    """Every densely searched template below the texture threshold: no candidates are left, nothing is found (this
    raised a reshape error before)."""
    m = gym_map()
    pts = list(m.points.values())[:20]
    T_cw = inverse(trajectory_pose(1))
    P = np.array([p.p_world for p in pts])
    uv, _ = CAMERA.project_valid(P @ T_cw[:3, :3].T + T_cw[:3, 3])
    pyr = build_pyramid(frames()[1], 4)
    corners = detect_corners(pyr, 12, 6)
    res = find_points_arrays(P, np.array([p.normal_world for p in pts]), np.zeros(len(pts), np.int64),
                             np.array([p.source_uv for p in pts]), np.zeros(len(pts), np.int64), m.keyframes, pyr,
                             corners, T_cw, CAMERA, 2.0, uv, prepared=prepare_target(pyr, corners),
                             min_template_texture=1e4, dense_from_level=0)  # fmt: skip
    assert not res.found.any()
