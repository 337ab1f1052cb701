"""Relocalisation after tracking failure: PTAM's small blurry image (SBI) method (Klein & Murray 2008, "Improving the
agility of keyframe-based SLAM").

Every keyframe carries a thumbnail (`make_thumbnail`): pyramid level 3 (80 x 45 for the AR.Drone's 640 x 360),
Gaussian-blurred (sigma 2.5 thumbnail px), made zero-mean, float32. When the tracker is lost:

1. the frame's thumbnail is compared with every keyframe's by SSD (both zero-mean, so a global brightness change does
   not matter); the best keyframe wins;
2. a 2-D in-plane rotation + translation (SE(2), about the thumbnail's principal point) plus a brightness offset is
   estimated by inverse-compositional Gauss-Newton on the two thumbnails (the keyframe's gradients, fixed Hessian;
   PTAM uses ESM, the symmetric variant, for the same model), started from the best integer shift of an exhaustive
   SSD search (the Gauss-Newton basin is only a few thumbnail pixels wide);
3. SE(2) -> SE(3) as PTAM's CalcSE3: a grid of keyframe-thumbnail pixels and their SE(2)-mapped positions in the frame
   are turned into rays (through the camera model, so the lens distortion is respected) and the rotation aligning the
   two ray sets is solved in closed form (Kabsch / Wahba's problem);
4. the keyframe's pose rotated about its centre by that rotation is the prior for a normal track (the tracker widens
   its coarse search radius for it). Relocalisation succeeds when that track is good.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from services.vision.features import level_to_zero, zero_to_level
from services.vision.map import Camera, Keyframe, Map
from services.vision.se3 import inverse

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]
Thumbnail = npt.NDArray[np.float32]

DEFAULT_THUMBNAIL_LEVEL = 3
DEFAULT_BLUR_SIGMA_PX = 2.5  # [thumbnail px]
SE2_ITERATIONS = 20
SE2_STEP_TOL = 1e-4  # [thumbnail px] / [rad]: converged


def make_thumbnail(
    pyramid: list[Image], level: int = DEFAULT_THUMBNAIL_LEVEL, blur_sigma_px: float = DEFAULT_BLUR_SIGMA_PX
) -> Thumbnail:
    """PTAM's small blurry image: pyramid level `level` (the coarsest if there are fewer), blurred, zero-mean."""
    img: Thumbnail = pyramid[min(level, len(pyramid) - 1)].astype(np.float32)
    if blur_sigma_px > 0:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), blur_sigma_px), dtype=np.float32)
    img -= np.float32(img.mean())
    out: Thumbnail = np.ascontiguousarray(img, dtype=np.float32)
    return out


@dataclass
class RelocaliserResult:
    """The best keyframe and the prior pose for a tracking attempt."""

    keyframe_id: int
    T_world_cam_prior: FloatArray  # 4x4: the keyframe's pose rotated about its centre
    ssd_per_pixel: float  # [grey level^2] thumbnail SSD after alignment
    ssd_per_pixel_unaligned: float  # [grey level^2] before alignment (what chose the keyframe)
    se2: tuple[float, float, float]  # (rotation [rad], tx, ty [thumbnail px]): keyframe thumbnail -> frame thumbnail
    rotation: FloatArray  # 3x3: p_frame_cam = rotation @ p_keyframe_cam (directions)


def _se2_matrix(theta: float, tx: float, ty: float, centre: FloatArray) -> FloatArray:
    """2x3 affine x -> R (x - c) + c + t."""
    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, -s], [s, c]])
    t = centre - R @ centre + np.array([tx, ty])
    out: FloatArray = np.c_[R, t]
    return out


def align_se2(
    keyframe_thumb: Thumbnail, frame_thumb: Thumbnail, centre: FloatArray, iterations: int = SE2_ITERATIONS
) -> tuple[tuple[float, float, float], float]:
    """SE(2) + brightness offset with frame(W(x)) ~ keyframe(x) + b, W the rotation about `centre` (thumbnail px)
    then translation. Inverse compositional Gauss-Newton; returns ((theta, tx, ty), SSD per pixel at the end)."""
    K = keyframe_thumb.astype(np.float64)
    F = frame_thumb.astype(np.float32)
    h, w = K.shape
    gy, gx = np.gradient(K)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    xr, yr = xs - centre[0], ys - centre[1]
    # Jacobian of K(W(x; dp)) at dp = 0 w.r.t. (theta, tx, ty, b).
    J = np.stack([gx * -yr + gy * xr, gx, gy, np.ones_like(K)], axis=-1)
    # Ignore a border where the warped frame runs out of the image.
    border = 2
    mask = np.zeros((h, w), bool)
    mask[border:-border, border:-border] = True
    Jm = J[mask]
    H = Jm.T @ Jm
    Hinv = np.linalg.inv(H + 1e-9 * np.eye(4))
    theta, b = 0.0, 0.0
    tx, ty = initial_shift(K.astype(np.float32), F)
    ssd = math.inf
    for _ in range(iterations):
        M = _se2_matrix(theta, tx, ty, centre)
        # frame(W(x)) sampled on the keyframe grid.
        warped = cv2.warpAffine(
            F, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
        )
        r = (warped.astype(np.float64) - K - b)[mask]
        ssd = float(np.mean(r * r))
        d = Hinv @ (Jm.T @ r)
        # Inverse composition: W(x; p) <- W(x; p) o W(x; d)^-1; b additive.
        A_cur = np.r_[M, [[0.0, 0.0, 1.0]]]
        A_inc = np.r_[_se2_matrix(d[0], d[1], d[2], centre), [[0.0, 0.0, 1.0]]]
        A_new = A_cur @ np.linalg.inv(A_inc)
        theta = math.atan2(A_new[1, 0], A_new[0, 0])
        R = A_new[:2, :2]
        t_new = A_new[:2, 2] - (centre - R @ centre)
        tx, ty = float(t_new[0]), float(t_new[1])
        b += float(d[3])
        if abs(d[0]) * max(w, h) < SE2_STEP_TOL and math.hypot(d[1], d[2]) < SE2_STEP_TOL:
            break
    M = _se2_matrix(theta, tx, ty, centre)
    warped = cv2.warpAffine(
        F, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
    )
    r = (warped.astype(np.float64) - K - b)[mask]
    ssd = float(np.mean(r * r))
    return (theta, tx, ty), ssd


def initial_shift(keyframe_thumb: Thumbnail, frame_thumb: Thumbnail, max_fraction: float = 0.3) -> tuple[float, float]:
    """The integer translation (frame = keyframe shifted by (tx, ty)) with the smallest SSD of the keyframe's centre
    crop over the frame, up to `max_fraction` of the thumbnail size: the Gauss-Newton start (its basin is only a few
    blurred pixels wide, a yaw of a few degrees moves the thumbnail farther)."""
    h, w = keyframe_thumb.shape
    mx, my = max(1, int(max_fraction * w)), max(1, int(max_fraction * h))
    crop = np.ascontiguousarray(keyframe_thumb[my : h - my, mx : w - mx])
    res = cv2.matchTemplate(np.ascontiguousarray(frame_thumb), crop, cv2.TM_SQDIFF)
    _, _, loc, _ = cv2.minMaxLoc(res)
    return float(loc[0] - mx), float(loc[1] - my)


def rotation_from_se2(
    se2: tuple[float, float, float], centre: FloatArray, level: int, camera_kf: Camera, camera_frame: Camera
) -> FloatArray:
    """3-D rotation (p_frame = R p_keyframe, directions) best explaining the thumbnail SE(2) motion (PTAM's
    CalcSE3FromSE2): a grid of keyframe-thumbnail pixels -> rays, their SE(2) images -> rays, Kabsch."""
    w, h = camera_kf.width >> level, camera_kf.height >> level
    gx, gy = np.meshgrid(np.linspace(0.15 * w, 0.85 * w, 5), np.linspace(0.15 * h, 0.85 * h, 5))
    x_kf = np.stack([gx.ravel(), gy.ravel()], axis=1)
    M = _se2_matrix(*se2, centre)
    x_fr = x_kf @ M[:, :2].T + M[:, 2]
    a = camera_kf.unproject_rays(level_to_zero(x_kf, level))
    b = camera_frame.unproject_rays(level_to_zero(x_fr, level))
    ok = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
    a, b = a[ok], b[ok]
    if len(a) < 3:
        return np.eye(3)
    U, _, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R: FloatArray = U @ D @ Vt
    return R


class Relocaliser:
    """Finds the most similar keyframe for a lost frame and a rotated prior pose from it."""

    def __init__(self, level: int = DEFAULT_THUMBNAIL_LEVEL, blur_sigma_px: float = DEFAULT_BLUR_SIGMA_PX):
        self.level = level
        self.blur_sigma_px = blur_sigma_px

    def thumbnail(self, pyramid: list[Image]) -> Thumbnail:
        return make_thumbnail(pyramid, self.level, self.blur_sigma_px)

    def keyframe_thumbnail(self, kf: Keyframe) -> Thumbnail:
        """The keyframe's thumbnail, made (and stored on it) if missing or of another size."""
        if kf.thumbnail is None:
            kf.thumbnail = self.thumbnail(kf.pyramid)
        return kf.thumbnail

    def find(self, map_: Map, pyramid: list[Image], camera: Camera) -> RelocaliserResult | None:
        """Best keyframe by thumbnail SSD, SE(2) alignment, and the rotated keyframe pose as the prior."""
        if not map_.keyframes:
            return None
        thumb = self.thumbnail(pyramid)
        best: tuple[float, Keyframe] | None = None
        for kf in map_.keyframes.values():
            if kf.thumbnail is None and not kf.pyramid:
                continue  # a keyframe known only by its pose (no image here)
            kt = self.keyframe_thumbnail(kf)
            if kt.shape != thumb.shape:
                continue
            d = kt - thumb
            ssd = float(np.mean(d * d))
            if best is None or ssd < best[0]:
                best = (ssd, kf)
        if best is None:
            return None
        ssd0, kf = best
        level = min(self.level, len(pyramid) - 1)
        # The principal point in thumbnail pixels.
        centre = zero_to_level(np.array([kf.camera.cx, kf.camera.cy]), level)
        se2, ssd = align_se2(self.keyframe_thumbnail(kf), thumb, centre)
        R = rotation_from_se2(se2, centre, level, kf.camera, camera)
        T_cw = kf.T_cam_world
        T_cw_prior = np.eye(4)
        T_cw_prior[:3, :3] = R @ T_cw[:3, :3]
        T_cw_prior[:3, 3] = R @ T_cw[:3, 3]
        return RelocaliserResult(
            keyframe_id=kf.id,
            T_world_cam_prior=inverse(T_cw_prior),
            ssd_per_pixel=ssd,
            ssd_per_pixel_unaligned=ssd0,
            se2=se2,
            rotation=R,
        )
