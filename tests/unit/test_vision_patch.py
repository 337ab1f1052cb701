"""PatchFinder (services/vision/patch.py): ZMSSD, warp matrix, search level, rendered-truth accuracy after sideways,
forward and yaw moves, batched == single path, and rejection of repeated texture.

`synthetic_map` (also used by the tracker and relocaliser tests) builds a one-keyframe map of the renderer's scene
with exact 3-D points: FAST corners per level, depth from the renderer's inverse-depth buffer through a local plane fit
(which also gives the true surface normal), corners on depth edges dropped (`services.vision.synthetic.truth_map`)."""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np
import pytest

from services.sim.renderer import Renderer
from services.sim.scene import load_scene
from services.vision.camera import FovCamera, PinholeRadTanCamera
from services.vision.features import Corners, build_pyramid, detect_fast
from services.vision.map import Keyframe, Map
from services.vision.patch import (
    find_point,
    find_points,
    search_level,
    warp_matrix,
    zmssd,
)
from services.vision.se3 import exp_se3, inverse
from services.vision.synthetic import truth_map

CAMERA = FovCamera.ardrone2_front()
MAX_CORNERS_PER_LEVEL = (300, 150, 80, 40)
BASELINE_M = 0.012  # the periodic-texture case: 3 px of image motion at 2 m


@functools.lru_cache(maxsize=4)
def renderer(scene: str = "college-room") -> Renderer:
    return Renderer(load_scene(scene), CAMERA)


@functools.lru_cache(maxsize=64)
def _render_cached(scene: str, pose_key: bytes, seed: int) -> np.ndarray:
    T = np.frombuffer(pose_key, dtype=np.float64).reshape(4, 4)
    return renderer(scene).render(T, noise_sigma=2.0, rng=np.random.default_rng(seed))


def render(T_world_cam: np.ndarray, seed: int = 0, scene: str = "college-room") -> np.ndarray:
    """A noisy frame (sigma 2 grey levels), cached by pose and seed."""
    return _render_cached(scene, np.ascontiguousarray(T_world_cam, dtype=np.float64).tobytes(), seed)


def keyframe_pose(scene: str = "college-room") -> np.ndarray:
    return renderer(scene).scene.takeoff_camera_pose()


def h264_frames(pose_of, n_frames: int, scene: str, seed0: int) -> tuple[np.ndarray, ...]:
    """Frames 0..n_frames rendered at pose_of(k) (render seed seed0 + k) through the simulator's H.264 encoder and
    the link's decoder: the pictures the tracker sees in flight."""
    from services.link.video_decode import H264Decoder
    from services.sim.wire import VIDEO_BIT_RATE_BPS, H264Encoder

    enc, dec = H264Encoder(30, VIDEO_BIT_RATE_BPS), H264Decoder("gray")
    out = []
    for k in range(n_frames + 1):
        decoded = [f for au, _ in enc.encode(render(pose_of(k), seed=seed0 + k, scene=scene)) for f in dec.decode(au)]
        assert len(decoded) == 1
        out.append(np.ascontiguousarray(decoded[0].image[: CAMERA.height]))
    return tuple(out)


def moved(T_world_cam: np.ndarray, xi_cam) -> np.ndarray:
    """The pose moved by a camera-frame twist (rho [m], phi [rad]): T_world_cam @ exp(xi)."""
    return T_world_cam @ exp_se3(np.asarray(xi_cam, dtype=float))


def synthetic_map(
    scene: str = "college-room", T_world_cam: np.ndarray | None = None, seed: int = 0, half_window_px: int = 3
) -> Map:
    """One keyframe at T_world_cam (default: take-off pose) and exact map points at its FAST corners (all levels)."""
    r = renderer(scene)
    T = keyframe_pose(scene) if T_world_cam is None else np.asarray(T_world_cam, dtype=float)
    img = render(T, seed, scene)
    inv_depth = r.render_layers(T).inverse_depth.astype(np.float64)
    pyr = build_pyramid(img, 4)
    corners = [detect_fast(im, max_corners=m) for im, m in zip(pyr, MAX_CORNERS_PER_LEVEL, strict=True)]
    return truth_map(Keyframe(0, T.copy(), CAMERA, pyr, corners, fixed=True), inv_depth, half_window_px)


@functools.lru_cache(maxsize=2)
def cached_map(scene: str = "college-room") -> Map:
    return synthetic_map(scene)


def frame_features(img: np.ndarray) -> tuple[list[np.ndarray], list[Corners]]:
    pyr = build_pyramid(img, 4)
    return pyr, [detect_fast(im) for im in pyr]


def true_uv(T_world_cam: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    T = inverse(T_world_cam)
    return CAMERA.project((T[:3, :3] @ p_world + T[:3, 3])[None])[0]


# --- ZMSSD, warps, levels ---------------------------------------------------------------------------------------------


def test_zmssd_ignores_a_brightness_offset_and_sees_structure():
    rng = np.random.default_rng(1)
    a = rng.uniform(0, 255, (8, 8))
    assert zmssd(a, a + 37.0) == pytest.approx(0.0, abs=1e-9)
    b = a.copy()
    b[3, 3] += 10.0
    # One pixel off by 10: (10 - 10/64)^2 + 63 (10/64)^2 = 100 (1 - 1/64).
    assert zmssd(a, b) == pytest.approx(100.0 * (1 - 1 / 64), rel=1e-9)
    with pytest.raises(ValueError):
        zmssd(a, a[:4])


def test_search_level_follows_ptam():
    assert search_level(np.eye(2), 4) == 0
    assert search_level(2.0 * np.eye(2), 4) == 1  # det 4 -> level 1 exactly
    assert search_level(np.eye(2), 4, source_level=2) == 2  # the patch comes from level 2
    assert search_level(1.3 * np.eye(2), 4) == 0  # det 1.69: nearer 1 than 0.42
    assert search_level(1.5 * np.eye(2), 4) == 1  # det 2.25: 0.56 at level 1 is nearer in ratio
    assert search_level(16.0 * np.eye(2), 4) == -1  # det 256: 4 at level 3 is beyond PTAM's bound of 3
    assert search_level(0.4 * np.eye(2), 4) == -1  # det 0.16: the target sees it finer than the patch
    assert search_level(np.diag([1.0, -1.0]), 4) == -1  # mirrored
    assert search_level(np.full((2, 2), np.nan), 4) == -1


def test_warp_matrix_matches_finite_differences_of_the_true_projection():
    """A (through the fitted patch plane) vs central differences of source pixel -> rendered depth -> target pixel,
    for points on the room's planes after a move with yaw; agrees to a few per cent."""
    m = cached_map()
    kf = m.keyframes[0]
    T_t = moved(kf.T_world_cam, [0.12, -0.03, 0.2, 0.02, 0.08, 0.01])
    T_cw = inverse(T_t)
    inv_depth = renderer().render_layers(kf.T_world_cam).inverse_depth.astype(np.float64)

    def through_surface(uv):
        x, y = uv
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        win = inv_depth[y0 : y0 + 2, x0 : x0 + 2]
        d = (1 - fy) * ((1 - fx) * win[0, 0] + fx * win[0, 1]) + fy * ((1 - fx) * win[1, 0] + fx * win[1, 1])
        p_cam = np.r_[CAMERA.unproject(np.array([[x, y]]))[0], 1.0] / d
        p_w = kf.T_world_cam[:3, :3] @ p_cam + kf.T_world_cam[:3, 3]
        return CAMERA.project((T_cw[:3, :3] @ p_w + T_cw[:3, 3])[None])[0]

    pts = [p for p in m.points.values() if p.source_level == 0][::4]
    assert len(pts) > 30
    errs = []
    for p in pts:
        A = warp_matrix(p, kf, T_cw, CAMERA)
        ex, ey = np.array([1.0, 0.0]), np.array([0.0, 1.0])
        A_fd = np.stack(
            [
                (through_surface(p.source_uv + ex) - through_surface(p.source_uv - ex)) / 2.0,
                (through_surface(p.source_uv + ey) - through_surface(p.source_uv - ey)) / 2.0,
            ],
            axis=1,
        )
        errs.append(np.abs(A - A_fd).max() / np.abs(A_fd).max())
    errs_arr = np.array(errs)
    assert np.median(errs_arr) < 0.01
    assert np.percentile(errs_arr, 90) < 0.03
    # And it is not the identity: the move changes the warp noticeably.
    assert max(np.abs(warp_matrix(p, kf, T_cw, CAMERA) - np.eye(2)).max() for p in pts) > 0.05


# --- accuracy on rendered frames --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, xi",
    [
        ("sideways 10 cm", [0.10, 0.0, 0.0, 0.0, 0.0, 0.0]),
        ("forward 15 cm", [0.0, 0.0, 0.15, 0.0, 0.0, 0.0]),
        ("yaw 4 deg", [0.0, 0.0, 0.0, 0.0, math.radians(4.0), 0.0]),
    ],
)
def test_patch_search_finds_the_true_pixel(name, xi):
    """Search around a prediction 3 px off the truth with a 10 px radius: most visible points are found, sub-pixel
    positions are within ~0.1 px of the rendered truth (level px) and wrong matches are rare."""
    m = cached_map()
    kf = m.keyframes[0]
    T_t = moved(kf.T_world_cam, xi)
    pyr, corners = frame_features(render(T_t, seed=7))
    T_cw = inverse(T_t)
    pts = list(m.points.values())
    truth = np.array([true_uv(T_t, p.p_world) for p in pts])
    offset = np.array([2.0, -2.2])
    res = find_points(pts, m.keyframes, pyr, corners, T_cw, CAMERA, 10.0, uv_pred=truth + offset)
    visible = CAMERA.in_image(truth, margin_px=12.0)
    found = [(i, r) for i, r in enumerate(res) if r is not None and r.subpixel]
    assert len(found) >= 0.6 * visible.sum(), (len(found), visible.sum())
    err_level = np.array([np.linalg.norm(r.uv - truth[i]) / 2**r.level for i, r in found])
    print(f"{name}: {len(found)} found of {visible.sum()} visible, error median {np.median(err_level):.3f} level px")
    assert np.median(err_level) < 0.12
    assert np.mean(err_level < 0.25) > 0.85
    assert np.mean(err_level > 1.0) < 0.04  # wrong matches (near occlusions) are rare


def test_batched_and_single_paths_agree():
    m = cached_map()
    kf = m.keyframes[0]
    T_t = moved(kf.T_world_cam, [0.06, 0.02, 0.05, 0.0, 0.03, 0.0])
    pyr, corners = frame_features(render(T_t, seed=9))
    T_cw = inverse(T_t)
    pts = list(m.points.values())[::3]
    batched = find_points(pts, m.keyframes, pyr, corners, T_cw, CAMERA, 12.0)
    n_found = 0
    for p, b in zip(pts, batched, strict=True):
        s = find_point(p, kf, pyr, corners, T_cw, CAMERA, 12.0)
        assert (s is None) == (b is None), p.id
        if s is None or b is None:
            continue
        n_found += 1
        assert s.level == b.level and s.subpixel == b.subpixel
        np.testing.assert_allclose(b.uv, s.uv, atol=1e-3, rtol=0)
        assert b.score == pytest.approx(s.score, rel=1e-9)
        assert b.second_score == pytest.approx(s.second_score, rel=1e-9)
    assert n_found > 0.5 * len(pts)


def test_no_corner_near_means_not_found():
    m = cached_map()
    kf = m.keyframes[0]
    pyr, corners = frame_features(render(kf.T_world_cam, seed=3))
    p = next(iter(m.points.values()))
    empty = [Corners(uv=np.zeros((0, 2)), score=np.zeros(0)) for _ in corners]
    assert find_point(p, kf, pyr, empty, kf.T_cam_world, CAMERA, 20.0) is None
    assert find_points([p], m.keyframes, pyr, empty, kf.T_cam_world, CAMERA, 20.0) == [None]


# --- repeated texture -------------------------------------------------------------------------------------------------


def _periodic_scene(period_px: int, isolated: bool) -> tuple[Map, np.ndarray, np.ndarray, PinholeRadTanCamera]:
    """A fronto-parallel plane 2 m away covered by wallpaper (one random tile repeated every `period_px`, or a single
    tile on a plain background) seen by a pinhole camera; the target view is the keyframe moved 1.2 cm to the right
    (3 px of image motion)."""
    cam = PinholeRadTanCamera(640, 360, 500.0, 500.0, 319.5, 179.5)
    depth = 2.0
    shift_px = 500.0 * BASELINE_M / depth
    tile = np.random.default_rng(11).uniform(40.0, 220.0, (period_px, period_px))

    def image(dx: float, seed: int) -> np.ndarray:
        u, v = np.meshgrid(np.arange(640) + round(dx), np.arange(360))
        img = tile[v % period_px, u % period_px]
        if isolated:
            inside = (np.abs(u - 320) < period_px) & (np.abs(v - 180) < period_px)
            img = np.where(inside, img, 130.0)
        img = cv2.GaussianBlur(img, (0, 0), 0.8)
        img += np.random.default_rng(seed).normal(0.0, 2.0, img.shape)
        return np.clip(img, 0, 255).astype(np.uint8)

    T_kf = np.eye(4)
    pyr = build_pyramid(image(0.0, 4), 4)
    corners = [detect_fast(im) for im in pyr]
    m = Map()
    m.add_keyframe(Keyframe(0, T_kf, cam, pyr, corners))
    # The point: the FAST corner nearest the image centre.
    c0 = corners[0].uv[np.argmin(np.hypot(*(corners[0].uv - [320.0, 180.0]).T))]
    p_cam = np.r_[cam.unproject(c0[None])[0], 1.0] * depth
    m.add_point(p_cam, 0, 0, c0, [0.0, 0.0, -1.0])
    truth = c0 - [shift_px, 0.0]
    return m, image(shift_px, 5), truth, cam


def test_repeated_texture_is_rejected_as_ambiguous():
    """Wallpaper repeating every 9 px: several copies of the patch lie inside a 12 px radius; the ratio test refuses
    the point, while without it the search returns one of the copies. The same tile alone is found."""
    m, target, truth, cam = _periodic_scene(9, isolated=False)
    pyr, corners = frame_features(target)
    p = next(iter(m.points.values()))
    T_cw = np.eye(4)
    T_cw[0, 3] = -BASELINE_M
    kf = m.keyframes[0]
    pred = truth + np.array([1.5, 1.0])  # a prediction error of a couple of pixels, as the tracker sees
    assert find_point(p, kf, pyr, corners, T_cw, cam, 12.0, uv_pred=pred) is None
    assert find_points([p], m.keyframes, pyr, corners, T_cw, cam, 12.0, uv_pred=pred[None]) == [None]
    blind = find_point(p, kf, pyr, corners, T_cw, cam, 12.0, uv_pred=pred, ambiguity_ratio=math.inf)
    assert blind is not None  # the ratio test is what rejects it
    assert blind.second_score < 1.5 * blind.score  # near-equal minima: copies of the same patch

    m1, target1, truth1, cam1 = _periodic_scene(9, isolated=True)
    pyr1, corners1 = frame_features(target1)
    p1 = next(iter(m1.points.values()))
    match = find_point(p1, m1.keyframes[0], pyr1, corners1, T_cw, cam1, 12.0, uv_pred=truth1 + np.array([1.5, 1.0]))
    assert match is not None and match.subpixel
    assert np.linalg.norm(match.uv - truth1) < 0.2


def test_point_cache_reuses_templates_and_keeps_the_results():
    """`find_points_arrays` with a `PointCache` (the tracker's path): cached plane hits and reused templates give the
    same matches as the uncached search, and a second search of the same view reuses every template."""
    from services.vision.patch import find_points_arrays, make_point_cache, point_arrays, prepare_target

    m = cached_map()
    kf = m.keyframes[0]
    T_t = moved(kf.T_world_cam, [0.04, 0.01, 0.03, 0.0, 0.02, 0.0])
    pyr, corners = frame_features(render(T_t, seed=11))
    T_cw = inverse(T_t)
    pw, nw, sl, su, sk = point_arrays(list(m.points.values()))
    rows = np.arange(len(pw))
    cache = make_point_cache(pw, nw, su, sk, m.keyframes)
    ref = find_points_arrays(pw, nw, sl, su, sk, m.keyframes, pyr, corners, T_cw, CAMERA, 10.0)
    for attempt in range(2):
        prep = prepare_target(pyr, corners)
        got = find_points_arrays(pw, nw, sl, su, sk, m.keyframes, pyr, corners, T_cw, CAMERA, 10.0, prepared=prep,
                                 point_cache=cache, cache_rows=rows)  # fmt: skip
        assert np.array_equal(got.found, ref.found) and np.array_equal(got.subpixel, ref.subpixel)
        np.testing.assert_allclose(got.uv[got.found], ref.uv[ref.found], atol=1e-4)
        np.testing.assert_allclose(got.score[got.found], ref.score[ref.found], rtol=1e-9)
        if attempt == 0:
            sampled = cache.sampled
            assert cache.reused == 0 and sampled >= ref.found.sum()
    assert cache.sampled == sampled and cache.reused >= ref.found.sum()  # the second search sampled nothing new
    # A slightly different view (well within the refresh limit) still finds the same points.
    T_t2 = moved(T_t, [0.002, 0.0, 0.0, 0.0, 0.0, 0.0])
    pyr2, corners2 = frame_features(render(T_t2, seed=12))
    near = find_points_arrays(pw, nw, sl, su, sk, m.keyframes, pyr2, corners2, inverse(T_t2), CAMERA, 10.0,
                              point_cache=cache, cache_rows=rows)  # fmt: skip
    fresh = find_points_arrays(pw, nw, sl, su, sk, m.keyframes, pyr2, corners2, inverse(T_t2), CAMERA, 10.0)
    both = near.found & fresh.found & near.subpixel & fresh.subpixel
    assert both.sum() > 0.9 * fresh.found.sum()
    assert np.median(np.linalg.norm(near.uv[both] - fresh.uv[both], axis=1)) < 0.02
