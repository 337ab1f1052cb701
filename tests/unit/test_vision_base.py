"""SE(3) maps, the image pyramid's coordinate convention, FAST selection and the map container."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.vision.camera import FovCamera
from services.vision.features import build_pyramid, detect_fast, level_to_zero, zero_to_level
from services.vision.map import Keyframe, Map
from services.vision.se3 import exp_se3, exp_so3, inverse, log_se3, log_so3


@pytest.mark.parametrize("scale", [0.0, 1e-7, 0.3, 2.0, np.pi - 1e-6])
def test_se3_exp_log_round_trip(scale):
    rng = np.random.default_rng(3)
    for _ in range(20):
        axis = rng.normal(size=3)
        xi = np.r_[rng.normal(size=3), scale * axis / np.linalg.norm(axis)]
        T = exp_se3(xi)
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.allclose(log_se3(T), xi, atol=1e-6)
        assert np.allclose(inverse(T) @ T, np.eye(4), atol=1e-12)


def test_so3_matches_opencv_rodrigues():
    phi = np.array([0.3, -1.1, 0.4])
    R_cv, _ = cv2.Rodrigues(phi)
    assert np.allclose(exp_so3(phi), R_cv, atol=1e-12)
    assert np.allclose(log_so3(R_cv), phi, atol=1e-9)


def test_pyramid_coordinates_follow_the_box_filter():
    """A bright pixel block at known level-0 coordinates is found at zero_to_level of them on each level."""
    img = np.zeros((64, 64), np.uint8)
    img[20:28, 36:44] = 255  # centre (39.5, 23.5) in level-0 pixel-centre coordinates
    pyr = build_pyramid(img, 4)
    assert [p.shape for p in pyr] == [(64, 64), (32, 32), (16, 16), (8, 8)]
    for level, im in enumerate(pyr):
        ys, xs = np.nonzero(im > 0)
        w = im[ys, xs].astype(float)
        centroid = np.array([np.sum(xs * w), np.sum(ys * w)]) / np.sum(w)
        assert np.allclose(centroid, zero_to_level([39.5, 23.5], level), atol=1e-6)
    assert np.allclose(level_to_zero(zero_to_level([[3.2, 7.9]], 3), 3), [[3.2, 7.9]])


def test_fast_selection_spreads_over_the_image():
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((360, 640)) * 255).astype(np.uint8), (5, 5), 1.2)
    all_c = detect_fast(img)
    some = detect_fast(img, max_corners=200)
    assert len(all_c.uv) > 1000 and len(some.uv) == 200
    # Every quarter of the image keeps corners.
    q = (some.uv[:, 0] > 320).astype(int) + 2 * (some.uv[:, 1] > 180).astype(int)
    assert set(np.bincount(q, minlength=4).nonzero()[0]) == {0, 1, 2, 3}
    assert np.all((some.uv >= 8) & (some.uv < [632, 352]))
    with pytest.raises(ValueError):
        detect_fast(img.astype(np.float32))  # type: ignore[arg-type]


def test_map_ids_versions_and_reset():
    m = Map()
    cam = FovCamera.ardrone2_front()
    kf = Keyframe(m.new_keyframe_id(), np.eye(4), cam, [np.zeros((360, 640), np.uint8)])
    m.add_keyframe(kf)
    p = m.add_point([0.0, 0.0, 2.0], kf.id, 0, [320.0, 180.0])
    assert np.allclose(p.normal_world, [0.0, 0.0, -1.0])
    v = m.version
    p.bad = True
    assert m.remove_bad_points() == 1 and m.version == v + 1
    with pytest.raises(KeyError):
        m.add_point([0, 0, 1], 99, 0, [0, 0])
    m.reset()
    assert m.reset_counter == 1 and not m.keyframes and not m.points
