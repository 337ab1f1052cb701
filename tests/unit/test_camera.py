"""Camera models: PTAM's FOV/ATAN model (AR.Drone 2 front camera) and pinhole radial-tangential (EuRoC cam0)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.vision.camera import FovCamera, PinholeRadTanCamera, parse_simple_yaml

EUROC_CAM0 = Path(__file__).resolve().parents[2].parent / "shared" / "datasets" / "euroc_v101_head" / "cam0"


def _pixel_grid(width: int, height: int, n: int = 60) -> np.ndarray:
    """Pixels across the whole image, including the outer edge (pixel-centre convention: -0.5 .. W - 0.5)."""
    u, v = np.meshgrid(np.linspace(-0.5, width - 0.5, n), np.linspace(-0.5, height - 0.5, n))
    return np.stack([u.ravel(), v.ravel()], axis=1)


def _euroc_camera() -> PinholeRadTanCamera:
    path = EUROC_CAM0 / "sensor.yaml"
    if not path.exists():
        pytest.skip(f"{path} not present (../shared exists only in the workplace)")
    return PinholeRadTanCamera.from_euroc_yaml(path)


def test_ardrone2_parameters_follow_ptam_normalisation():
    cam = FovCamera.ardrone2_front()
    assert (cam.width, cam.height) == (640, 360)
    assert cam.fx == pytest.approx(0.771557 * 640)
    assert cam.fy == pytest.approx(1.368560 * 360)
    # PTAM: mvCenter = size * c - 0.5 (centre of the top-left pixel is (0, 0)).
    assert cam.cx == pytest.approx(0.552779 * 640 - 0.5)
    assert cam.cy == pytest.approx(0.444056 * 360 - 0.5)
    assert cam.omega == pytest.approx(1.156010)


def test_fov_known_values():
    cam = FovCamera.ardrone2_front()
    # The optical axis lands on the principal point.
    np.testing.assert_allclose(cam.project([[0.0, 0.0, 2.0]]), [[cam.cx, cam.cy]], atol=1e-12)
    # A ray at 45 deg to the right: r_u = 1, r_d = atan(2 tan(w/2)) / w.
    w = 1.156010
    r_d = math.atan(2.0 * math.tan(w / 2.0)) / w
    np.testing.assert_allclose(cam.project([[3.0, 0.0, 3.0]]), [[cam.cx + cam.fx * r_d, cam.cy]], atol=1e-9)
    # Same ray straight down, with PTAM's formula written out on the normalised parameters.
    v = 360 * 0.444056 - 0.5 + 360 * 1.368560 * r_d
    np.testing.assert_allclose(cam.project([[0.0, 0.5, 0.5]]), [[cam.cx, v]], atol=1e-9)
    # Near the axis the distortion is a pure scale 2 tan(w/2) / w (no PTAM-style jump to 1 below r = 0.01).
    small = cam.project([[1e-6, 0.0, 1.0]])[0, 0] - cam.cx
    assert small == pytest.approx(cam.fx * 1e-6 * 2.0 * math.tan(w / 2.0) / w, rel=1e-9)
    # Barrel distortion: a far-off-axis point is pulled towards the centre compared with a pinhole.
    p = np.array([[0.9, 0.5, 1.0]])
    pin = cam.K @ p[0]
    assert abs(cam.project(p)[0, 0] - cam.cx) < abs(pin[0] / pin[2] - cam.cx)


@pytest.mark.parametrize("depth", [0.3, 2.0, 50.0])
def test_fov_round_trip_over_the_image(depth):
    cam = FovCamera.ardrone2_front()
    uv = _pixel_grid(cam.width, cam.height)
    rays = cam.unproject_rays(uv)
    assert np.all(np.isfinite(rays))
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    back = cam.project(rays * depth)
    assert np.abs(back - uv).max() < 1e-6
    # And the other way: normalised -> pixels -> normalised.
    xy = cam.unproject(uv)
    np.testing.assert_allclose(cam.unproject(cam.project_normalised(xy)), xy, atol=1e-12)


def test_fov_points_behind_and_out_of_model_are_flagged():
    cam = FovCamera.ardrone2_front()
    pts = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, -1.0], [0.0, 0.0, 0.0], [50.0, 0.0, 1.0]])
    uv, valid = cam.project_valid(pts)
    assert valid.tolist() == [True, False, False, False]
    assert np.all(np.isnan(uv[1])) and np.all(np.isnan(uv[2]))
    assert np.all(np.isfinite(uv[3]))  # computed, but beyond PTAM's 1.5 x largest image radius
    assert np.all(np.isnan(cam.project(pts)[1]))
    # Distorted radii with r_d * omega >= pi/2 have no inverse.
    far = [[cam.cx + cam.fx * 1.5, cam.cy]]
    assert np.all(np.isnan(cam.unproject(far)))
    assert cam.in_image([[0.0, 0.0], [-0.6, 0.0], [639.4, 359.4], [639.5, 10.0]]).tolist() == [
        True,
        False,
        True,
        False,
    ]


def test_fov_without_distortion_is_a_pinhole():
    cam = FovCamera(100, 80, 50.0, 60.0, 49.5, 39.5, 0.0)
    np.testing.assert_allclose(cam.project([[1.0, -2.0, 4.0]]), [[49.5 + 12.5, 39.5 - 30.0]])
    np.testing.assert_allclose(cam.unproject([[62.0, 9.5]]), [[0.25, -0.5]])


def test_fov_undistort_map_straightens_lines():
    cam = FovCamera.ardrone2_front()
    K, (w, h) = cam.pinhole_covering()
    map_x, map_y = cam.undistort_map(K, (w, h))
    assert map_x.shape == (h, w)
    # Every source pixel of the distorted image is reached by some pinhole pixel (the map covers the whole FOV).
    inside = (map_x >= -0.5) & (map_x <= cam.width - 0.5) & (map_y >= -0.5) & (map_y <= cam.height - 0.5)
    assert inside.mean() > 0.4
    corners = cam.border_pixels(4)
    pin = (K @ np.c_[cam.unproject(corners), np.ones(len(corners))].T).T
    assert pin[:, 0].min() >= -0.5 and pin[:, 0].max() <= w - 0.5
    assert pin[:, 1].min() >= -0.5 and pin[:, 1].max() <= h - 0.5
    # A 3D straight line, projected by the FOV camera and undistorted through the map, is straight again.
    pts = np.stack([np.linspace(-1.2, 1.0, 30), np.full(30, 0.6), np.full(30, 1.5)], axis=1)
    uv = cam.project(pts)
    # Find, for each distorted point, the pinhole pixel that maps to it (invert the map by its formula).
    xy = cam.unproject(uv)
    upin = K[0, 0] * xy[:, 0] + K[0, 2]
    vpin = K[1, 1] * xy[:, 1] + K[1, 2]
    np.testing.assert_allclose(vpin, vpin[0], atol=1e-9)  # y = 0.6 / 1.5 for all: a horizontal line
    # And the map evaluated at those pinhole pixels returns the distorted pixels.
    sample_x = cv2.remap(map_x, upin.astype(np.float32)[None], vpin.astype(np.float32)[None], cv2.INTER_LINEAR)
    np.testing.assert_allclose(sample_x[0], uv[:, 0], atol=0.02)


def test_euroc_yaml_parser():
    text = """%YAML:1.0
# comment
sensor_type: camera
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.1,
         0.0, 1.0, 0.0, 0.2,
         0.0, 0.0, 1.0, 0.3, 0, 0, 0, 1]
rate_hz: 20
resolution: [752, 480]
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
"""
    fields = parse_simple_yaml(text)
    assert fields["sensor_type"] == "camera"
    assert fields["rate_hz"] == 20
    assert fields["resolution"] == [752, 480]
    assert fields["intrinsics"] == [458.654, 457.296, 367.215, 248.375]
    t_bs = fields["T_BS"]
    assert isinstance(t_bs, dict) and t_bs["rows"] == 4 and len(t_bs["data"]) == 16


def test_euroc_camera_matches_opencv():
    cam = _euroc_camera()
    assert (cam.width, cam.height) == (752, 480)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (458.654, 457.296, 367.215, 248.375)
    assert (cam.k1, cam.k2, cam.p1, cam.p2) == (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)
    rng = np.random.default_rng(3)
    pts = np.c_[rng.uniform(-0.7, 0.7, (200, 2)), np.ones(200)] * rng.uniform(0.5, 5.0, (200, 1))
    dist = np.array([cam.k1, cam.k2, cam.p1, cam.p2])
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, dist)
    np.testing.assert_allclose(cam.project(pts), ref[:, 0, :], atol=1e-9)


def test_euroc_round_trip_over_the_image():
    cam = _euroc_camera()
    uv = _pixel_grid(cam.width, cam.height)
    rays = cam.unproject_rays(uv)
    assert np.all(np.isfinite(rays))
    assert np.abs(cam.project(rays * 2.5) - uv).max() < 1e-6
    _, valid = cam.project_valid(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [10.0, 0.0, 1.0]]))
    assert valid.tolist() == [True, False, False]


def test_radtan_undistort_map_matches_opencv():
    cam = _euroc_camera()
    dist = np.array([cam.k1, cam.k2, cam.p1, cam.p2])
    ref_x, ref_y = cv2.initUndistortRectifyMap(cam.K, dist, None, cam.K, cam.size, cv2.CV_32FC1)
    map_x, map_y = cam.undistort_map(cam.K, cam.size)
    assert np.abs(map_x - ref_x).max() < 1e-3 and np.abs(map_y - ref_y).max() < 1e-3
