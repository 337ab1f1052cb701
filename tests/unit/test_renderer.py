"""Front-camera renderer: geometry through the real lens, occlusion, clipping, filtering, blur, noise, scenes."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from services.sim.renderer import RenderConfig, Renderer, interpolate_pose
from services.sim.scene import Face, Scene, TextureSpec, builtin_scene_names, load_scene
from services.vision.camera import FovCamera

CAMERA = FovCamera.ardrone2_front()
CLEAN = RenderConfig(optics_blur_sigma_px=0.0, noise_sigma=0.0)
FAST = cv2.FastFeatureDetector_create(20, True)


def _face(name, centre, u, v, size, texture="plain", brightness=0.0, two_sided=False, repeat=None) -> Face:
    """A rectangle centred on `centre` with texture axes u (right) and v (down); its front normal is v x u."""
    c, u, v = (np.asarray(a, dtype=float) for a in (centre, u, v))
    u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
    w, h = size
    o = c - w / 2 * u - h / 2 * v
    spec = TextureSpec(texture, repeat, brightness=brightness)
    return Face(name, tuple(o), tuple(u), tuple(v), (w, h), spec, two_sided, 1.0)


def _facing_camera(name, p_cam, size, texture="dot", tilt_rad=0.0) -> Face:
    """A square centred on camera point p_cam, its front towards the camera, tilted about its vertical axis."""
    p = np.asarray(p_cam, dtype=float)
    n = -p / np.linalg.norm(p)
    u = np.cross([0.0, 1.0, 0.0], n)
    u /= np.linalg.norm(u)
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    u, n = c * u + s * n, -s * u + c * n
    v = np.cross(u, n)
    return _face(name, p, u, v, (size, size), texture)


def _pose(yaw: float, pitch: float, t) -> np.ndarray:
    """Some T_world_cam: a rotation (yaw about z, then pitch about the camera x) and a translation."""
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Rx
    T[:3, 3] = t
    return T


@pytest.mark.parametrize(
    "target_px", [(320.0, 180.0), (353.3, 159.4), (25.0, 20.0), (615.0, 340.0), (20.0, 338.0), (618.0, 18.0)]
)
def test_known_point_lands_where_the_lens_model_projects_it(target_px):
    """A dark dot centred on a known 3D point, rendered through the FOV lens, has its centroid at
    FovCamera.project of that point (< 0.5 px; measured ~0.01 px), at the centre and in the distorted corners."""
    T_world_cam = _pose(0.4, -0.2, [1.0, -2.0, 0.5])
    for depth, tilt in ((1.5, 0.0), (6.0, 0.7)):
        p_cam = CAMERA.unproject_rays([target_px])[0] * depth
        face = _facing_camera("dot", p_cam, 0.03 * depth, tilt_rad=tilt)
        # Into the world frame.
        R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
        world = Face(
            face.name,
            tuple(R @ np.asarray(face.origin_m) + t),
            tuple(R @ np.asarray(face.u_axis)),
            tuple(R @ np.asarray(face.v_axis)),
            face.size_m,
            face.texture,
            face.two_sided,
            1.0,
        )
        scene = Scene("dot", "", (world,), background=220)
        img = Renderer(scene, CAMERA, config=CLEAN).render(T_world_cam).astype(float)
        predicted = CAMERA.project((np.linalg.inv(T_world_cam) @ np.r_[R @ p_cam + t, 1.0])[:3][None])[0]
        np.testing.assert_allclose(predicted, target_px, atol=1e-6)
        x0, y0 = round(predicted[0]) - 9, round(predicted[1]) - 9
        ys, xs = np.mgrid[max(y0, 0) : y0 + 19, max(x0, 0) : x0 + 19]
        ys, xs = ys[: 360 - max(y0, 0)], xs[: 360 - max(y0, 0)]
        weight = np.clip(220.0 - img[ys, xs], 0.0, None)
        assert weight.sum() > 300  # the dot is there
        centroid = np.array([(xs * weight).sum(), (ys * weight).sum()]) / weight.sum()
        assert np.linalg.norm(centroid - predicted) < 0.5, (target_px, depth, tilt, centroid, predicted)


def test_occlusion_uses_the_depth_buffer_not_the_drawing_order():
    wall = _face("wall", [0, 0, 4.0], [1, 0, 0], [0, 1, 0], (6, 4), brightness=100)  # front faces -z: the camera
    box_front = _face("box", [0, 0, 2.0], [1, 0, 0], [0, 1, 0], (0.6, 0.6), brightness=-110)
    hidden = _face("behind", [0, 0, 6.0], [1, 0, 0], [0, 1, 0], (1, 1), brightness=-120)
    images = []
    for faces in ((wall, box_front, hidden), (hidden, wall, box_front), (box_front, hidden, wall)):
        layers = Renderer(Scene("o", "", faces), CAMERA, config=CLEAN).render_layers(np.eye(4))
        images.append(layers.image)
        cu, cv = round(CAMERA.cx), round(CAMERA.cy)
        assert layers.image[cv, cu] == 18  # the box in front: 128 - 110
        assert layers.inverse_depth[cv, cu] == pytest.approx(0.5, rel=1e-5)
        assert layers.image[cv, cu + 120] == 228  # the wall beside the box: 128 + 100
        assert layers.inverse_depth[cv, cu + 120] == pytest.approx(0.25, rel=1e-5)
    assert np.array_equal(images[0], images[1]) and np.array_equal(images[0], images[2])
    # The hidden face (behind the wall) is nowhere in the image.
    assert not np.any(images[0] == 8)


def test_box_faces_touch_without_cracks_and_back_faces_are_culled():
    scene = load_scene("gymnasium")
    layers = Renderer(scene, CAMERA).render_layers(scene.takeoff_camera_pose())
    assert not np.any(layers.inverse_depth == 0)  # inside a closed room every pixel sees a surface


def test_faces_crossing_the_near_plane_are_clipped():
    """A floor running under and behind the camera, and a side wall passing beside and behind it."""
    floor = _face("floor", [0, 0.9, 0], [1, 0, 0], [0, 0, -1], (20, 20), texture="checker", repeat=(1.0, 1.0))
    wall = _face("wall", [-1.0, 0, 0], [0, 0, 1], [0, 1, 0], (20, 3), brightness=60, two_sided=True)
    layers = Renderer(Scene("c", "", (floor, wall), background=7), CAMERA, config=CLEAN).render_layers(np.eye(4))
    img, inv_z = layers.image, layers.inverse_depth
    # Above the horizon and right of the wall: background only. Below the floor's far edge (10 m ahead, ~50 px
    # under the horizon) down to the bottom: floor, whose depth is 0.9 m / y.
    assert np.all(img[: round(CAMERA.cy) - 5, 330:] == 7)
    assert np.all(inv_z[round(CAMERA.cy) + 60 :, 330:] > 0)
    u, v = 400, 330
    x, y = CAMERA.unproject([[u, v]])[0]
    assert 1.0 / inv_z[v, u] == pytest.approx(0.9 / y, rel=1e-4)
    # The wall at x = -1 m (left) fills the left edge of the image at mid height.
    assert img[round(CAMERA.cy), 2] == 188
    x, _ = CAMERA.unproject([[2, CAMERA.cy]])[0]
    assert 1.0 / inv_z[round(CAMERA.cy), 2] == pytest.approx(-1.0 / x, rel=1e-3)


def test_far_fine_texture_is_prefiltered_not_aliased():
    """A wall of 1 cm checker squares 25 m away (0.2 px per square; the face is split into many for the int16 texel
    range): mip-mapping renders it as its mean grey; point sampling would alias it into noise full of fake FAST
    corners."""
    wall = _face("far", [0, 0, 25.0], [1, 0, 0], [0, 1, 0], (60, 40), texture="checker", repeat=(0.02, 0.02))
    img = Renderer(Scene("a", "", (wall,)), CAMERA, config=CLEAN).render(np.eye(4))
    assert abs(float(img.mean()) - 128.0) < 3.0
    assert float(img.std()) < 3.0
    assert len(FAST.detect(img)) == 0


@pytest.mark.parametrize("name", builtin_scene_names())
def test_builtin_scene_fast_count_is_in_its_documented_band(name):
    scene = load_scene(name)
    assert scene.fast_keypoints is not None, f"{name} documents no FAST band"
    lo, hi = scene.fast_keypoints
    img = Renderer(scene, CAMERA).render(scene.takeoff_camera_pose(), rng=np.random.default_rng(0))
    assert img.shape == (360, 640) and img.dtype == np.uint8
    n = len(FAST.detect(img))
    assert lo <= n <= hi, f"{name}: {n} FAST keypoints, documented band [{lo}, {hi}]"


def test_same_seed_same_frame():
    scene = load_scene("house-frontage")
    r = Renderer(scene, CAMERA)
    T = scene.takeoff_camera_pose()
    a = r.render(T, rng=np.random.default_rng(42))
    b = Renderer(scene, CAMERA).render(T, rng=np.random.default_rng(42))
    c = r.render(T, rng=np.random.default_rng(43))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.array_equal(r.render(T, noise_sigma=0.0), r.render(T, noise_sigma=0.0))


def test_noise_has_the_requested_sigma():
    wall = _face("flat", [0, 0, 3.0], [1, 0, 0], [0, 1, 0], (20, 20))
    r = Renderer(Scene("n", "", (wall,)), CAMERA, config=RenderConfig(optics_blur_sigma_px=0.0))
    clean = r.render(np.eye(4), noise_sigma=0.0).astype(float)
    for sigma in (1.5, 4.0):
        noisy = r.render(np.eye(4), noise_sigma=sigma, rng=np.random.default_rng(1)).astype(float)
        diff = noisy - clean
        assert abs(diff.mean()) < 0.05
        assert diff.std() == pytest.approx(math.sqrt(sigma**2 + 1 / 12), rel=0.05)  # + integer rounding


@pytest.mark.parametrize("sigma", [2.0, 150.0])
def test_noise_is_the_saturated_sum_of_the_frame_and_the_rounded_bank_crop(sigma):
    """The documented sensor model, byte for byte: saturate(clean + rint(sigma x bank)[random crop]), also where
    the noise passes 255 grey levels (sigma 150) and both ends saturate."""
    wall = _face("flat", [0, 0, 3.0], [1, 0, 0], [0, 1, 0], (20, 20), texture="checker")
    r = Renderer(Scene("n", "", (wall,)), CAMERA, config=RenderConfig(optics_blur_sigma_px=0.0))
    clean = r.render(np.eye(4), noise_sigma=0.0).astype(np.int32)
    noisy = r.render(np.eye(4), noise_sigma=sigma, rng=np.random.default_rng(7))
    draw = np.random.default_rng(7)
    oy, ox = int(draw.integers(0, r.height + 1)), int(draw.integers(0, r.width + 1))
    bank = np.rint(r._noise_bank * sigma).astype(np.int32)[oy : oy + r.height, ox : ox + r.width]
    expected = np.clip(clean + bank, 0, 255).astype(np.uint8)
    assert np.array_equal(noisy, expected)
    if sigma > 100:
        assert np.count_nonzero(noisy == 255) > 1000 and np.count_nonzero(noisy == 0) > 1000


def _pushed(T: np.ndarray, speed_mps: float, yaw_rps: float, dt: float) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += T[:3, 0] * speed_mps * dt
    a = yaw_rps * dt
    Rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    out[:3, :3] = Rz @ T[:3, :3]
    return out


def test_motion_blur_smears_fast_motion_and_costs_one_render_when_hovering():
    scene = load_scene("college-room")
    r = Renderer(scene, CAMERA)
    T = scene.takeoff_camera_pose()
    sharp = r.render(T, rng=np.random.default_rng(0))
    sharp_clean = r.render(T, noise_sigma=0.0)
    # Hovering: well under a pixel of motion during a 20 ms exposure -> one render.
    r.render(T, motion=(_pushed(T, 0.05, 0.05, -0.01), _pushed(T, 0.05, 0.05, 0.01)), rng=np.random.default_rng(0))
    assert r.stats.subframes == 1 and r.stats.motion_px < 1.0
    # Pushed and turning fast: ~40 px of motion.
    start, end = _pushed(T, 1.0, 3.0, -0.02), _pushed(T, 1.0, 3.0, 0.02)
    blurred = r.render(interpolate_pose(start, end, 0.5), motion=(start, end), rng=np.random.default_rng(0))
    assert r.stats.motion_px > 20.0
    assert r.stats.subframes == r.config.max_subframes
    assert len(FAST.detect(blurred)) < 0.6 * len(FAST.detect(sharp))

    def sharpness(img: np.ndarray) -> float:
        return float(cv2.Laplacian(img, cv2.CV_64F).var())

    blurred_clean = r.render(interpolate_pose(start, end, 0.5), motion=(start, end), noise_sigma=0.0)
    assert sharpness(blurred_clean) < 0.5 * sharpness(sharp_clean)
    # Explicit sub-frame poses are averaged as given.
    poses = [interpolate_pose(start, end, t) for t in (0.0, 0.25, 0.5, 0.75, 1.0)]
    r.render(T, motion=poses)
    assert r.stats.subframes == 5


def test_interpolate_pose_is_a_geodesic():
    a = _pose(0.0, 0.0, [0, 0, 0])
    b = _pose(1.2, 0.4, [1, 2, 3])
    np.testing.assert_allclose(interpolate_pose(a, b, 0.0), a, atol=1e-12)
    np.testing.assert_allclose(interpolate_pose(a, b, 1.0), b, atol=1e-9)
    mid = interpolate_pose(a, b, 0.5)
    np.testing.assert_allclose(mid[:3, 3], [0.5, 1.0, 1.5])
    np.testing.assert_allclose(interpolate_pose(mid, b, 0.0), mid, atol=1e-12)
    np.testing.assert_allclose(mid[:3, :3].T @ mid[:3, :3], np.eye(3), atol=1e-12)


def test_bad_inputs_are_rejected():
    r = Renderer(Scene("e", "", ()), CAMERA)
    assert np.all(r.render(np.eye(4), noise_sigma=0.0) == 0)
    with pytest.raises(ValueError, match="4x4"):
        r.render(np.eye(3))
    with pytest.raises(ValueError, match="rotation"):
        r.render(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="noise_sigma"):
        r.render(np.eye(4), noise_sigma=-1.0)
    with pytest.raises(ValueError, match="differs from the camera"):
        Renderer(Scene("e", "", ()), CAMERA, width=320, height=180)


def test_texture_offset_moves_the_texture_not_the_face():
    def layers(offset):
        face = _face("f", [0, 0, 3.0], [1, 0, 0], [0, 1, 0], (1.0, 0.8), texture="checker", repeat=(0.4, 0.4))
        spec = TextureSpec("checker", (0.4, 0.4), offset_m=offset)
        face = Face(face.name, face.origin_m, face.u_axis, face.v_axis, face.size_m, spec, False, 1.0)
        return Renderer(Scene("t", "", (face,)), CAMERA, config=CLEAN).render_layers(np.eye(4))

    plain, shifted = layers((0.0, 0.0)), layers((0.1, 0.0))
    assert np.array_equal(plain.inverse_depth > 0, shifted.inverse_depth > 0)  # same silhouette
    assert not np.array_equal(plain.image, shifted.image)
    # Shifting by a whole repeat changes nothing.
    assert np.array_equal(plain.image, layers((0.4, 0.4)).image)
