"""Relocaliser (services/vision/relocaliser.py): thumbnails, SE(2) alignment, SE(2) -> SE(3), keyframe choice."""

from __future__ import annotations

import math

import cv2
import numpy as np

from services.vision.features import build_pyramid
from services.vision.relocaliser import Relocaliser, align_se2, make_thumbnail, rotation_from_se2
from services.vision.se3 import exp_so3, log_so3
from services.vision.tracker import make_keyframe
from tests.unit.test_vision_patch import CAMERA, keyframe_pose, moved, render


def test_thumbnail_is_small_blurred_and_zero_mean():
    img = render(keyframe_pose(), seed=1)
    th = make_thumbnail(build_pyramid(img, 4))
    assert th.shape == (45, 80) and th.dtype == np.float32
    assert abs(float(th.mean())) < 1e-3
    # Blurred: neighbouring thumbnail pixels are strongly correlated.
    assert np.corrcoef(th[:, 1:].ravel(), th[:, :-1].ravel())[0, 1] > 0.95
    # A brightness change does not change it.
    brighter = np.clip(img.astype(int) + 20, 0, 255).astype(np.uint8)
    th2 = make_thumbnail(build_pyramid(brighter, 4))
    assert np.abs(th2 - th).max() < 3.0


def test_se2_alignment_recovers_a_known_in_plane_motion():
    th = make_thumbnail(build_pyramid(render(keyframe_pose(), seed=2), 4))
    h, w = th.shape
    centre = np.array([w / 2 - 0.3, h / 2 + 0.4])
    theta, tx, ty = math.radians(6.0), 3.2, -1.7
    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, -s], [s, c]])
    M = np.c_[R, centre - R @ centre + [tx, ty]]
    # frame(M x) = keyframe(x): the frame is the keyframe warped forward by M.
    frame = cv2.warpAffine(th, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) + 5.0
    (t_est, tx_est, ty_est), ssd = align_se2(th, frame.astype(np.float32), centre)
    assert abs(t_est - theta) < math.radians(0.3)
    assert abs(tx_est - tx) < 0.15 and abs(ty_est - ty) < 0.15
    assert ssd < 1.0


def test_se2_to_se3_turns_an_image_shift_into_the_matching_rotation():
    """A pure yaw of the camera shifts the thumbnail sideways; the 3-D rotation from the shift is that yaw, to within
    the SE(2) model's error (through the FOV lens a rotation is not a uniform image shift: ~0.4 deg of 5)."""
    yaw = math.radians(5.0)
    R_true = exp_so3([0.0, yaw, 0.0])  # camera-frame rotation about y (down): p_frame = R p_kf
    # Where the principal ray moves: a small yaw shifts it by about fx * tan(yaw) level-0 px.
    level = 3
    centre = (np.array([CAMERA.cx, CAMERA.cy]) + 0.5) / 2**level - 0.5
    p = R_true @ np.array([0.0, 0.0, 1.0])
    u = CAMERA.project(p[None])[0]
    shift = (u + 0.5) / 2**level - 0.5 - centre
    R = rotation_from_se2((0.0, float(shift[0]), float(shift[1])), centre, level, CAMERA, CAMERA)
    assert np.degrees(np.linalg.norm(log_so3(R.T @ R_true))) < 0.5


def test_finds_the_right_keyframe_and_a_rotated_prior():
    """Three keyframes at different poses; a frame near the second (plus a yaw) is matched to it, and the prior's
    rotation is nearer the frame's than the keyframe's own."""
    poses = [
        keyframe_pose(),
        moved(keyframe_pose(), [0.0, 0.0, 0.0, 0.0, math.radians(35.0), 0.0]),
        moved(keyframe_pose(), [0.0, 0.0, 0.0, 0.0, math.radians(-35.0), 0.0]),
    ]
    from services.vision.map import Map

    m = Map()
    for i, T in enumerate(poses):
        kf = make_keyframe(render(T, seed=10 + i), T, CAMERA, keyframe_id=i)
        m.add_keyframe(kf)
    T_frame = moved(poses[1], [0.05, 0.0, 0.03, 0.0, math.radians(4.0), 0.0])
    pyr = build_pyramid(render(T_frame, seed=20), 4)
    res = Relocaliser().find(m, pyr, CAMERA)
    assert res is not None and res.keyframe_id == 1
    assert res.ssd_per_pixel < res.ssd_per_pixel_unaligned

    def rot_err(T):
        return np.degrees(np.linalg.norm(log_so3(T[:3, :3].T @ T_frame[:3, :3])))

    assert rot_err(res.T_world_cam_prior) < 0.6 * rot_err(poses[1])
    # Rotated about the keyframe's centre: the centre is the keyframe's.
    np.testing.assert_allclose(res.T_world_cam_prior[:3, 3], poses[1][:3, 3], atol=1e-9)
    assert Relocaliser().find(Map(), pyr, CAMERA) is None
