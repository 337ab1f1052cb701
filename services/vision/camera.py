"""Camera (lens) models shared by the vision service and the simulator's renderer: pure numpy, no OpenCV.

Two models, one interface (`project`, `project_valid`, `project_jacobian`, `unproject`, `unproject_rays`,
`undistort_map`):

- `FovCamera`: the "FOV"/ATAN model of Devernay & Faugeras ("Straight lines have to be straight", 2001) that PTAM's
  `ATANCamera` implements and tum_ardrone uses for the AR.Drone 2 front camera. `FovCamera.ardrone2_front()` is
  tum_ardrone's calibration (fx 0.771557, fy 1.368560, cx 0.552779, cy 0.444056, omega 1.156010, normalised by
  640 x 360).
- `PinholeRadTanCamera`: pinhole + radial-tangential (OpenCV/Kalibr "radtan", k1 k2 p1 p2), e.g. the EuRoC cam0
  (`from_euroc_yaml`).

Conventions (both models):
- Camera frame OpenCV-style: x right, y down, z forward along the optical axis. `p_cam` are (N, 3) points in it.
- Pixel coordinates (u, v): u to the right, v down, and **integer values are pixel centres**: the top-left pixel
  covers [-0.5, 0.5] x [-0.5, 0.5]. This is PTAM's convention ("round pixel values refer to pixel centers", comment
  in ATANCamera.h) and OpenCV's (`cv2.remap`, `cv2.projectPoints`).
- Normalised (x, y) = (X/Z, Y/Z) on the z = 1 plane, undistorted.

FOV model, exactly as PTAM's ATANCamera (RefreshParams / Project / UnProject) with the normalised parameters
(fx_n, fy_n, cx_n, cy_n, omega) of a W x H image:
    pixel focal    fx = W * fx_n,        fy = H * fy_n
    pixel centre   cx = W * cx_n - 0.5,  cy = H * cy_n - 0.5   (the -0.5 moves PTAM's "corner" origin to the
                                                               centre-of-top-left-pixel origin above)
    r_u = |(x, y)|,  r_d = atan(2 r_u tan(omega / 2)) / omega,   (x_d, y_d) = (x, y) * r_d / r_u
    u = cx + fx * x_d,  v = cy + fy * y_d
    inverse: r_u = tan(r_d * omega) / (2 tan(omega / 2))
One deliberate difference: PTAM replaces the ratio r_d / r_u by 1 for r_u < 0.001 and r_u / r_d by 1 for
r_d < 0.01, although its limit at r -> 0 is 2 tan(omega/2) / omega (1.128 for the AR.Drone 2). That makes PTAM's
UnProject jump by up to ~0.6 px within 5 px of the centre. Here the ratio is evaluated exactly (a Taylor series near
0), so project and unproject are smooth exact inverses (round trip < 1e-9 px).

Validity: `project_valid` flags points with z <= 0 (behind the camera) and points farther off-axis than the model is
meant for (PTAM's mdMaxR: 1.5 x the largest undistorted radius in the image, computed PTAM's way). `project` returns
NaN rows for points behind the camera. `unproject` returns NaN where the FOV model has no inverse
(r_d * omega >= pi/2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# Below these radii the distortion ratios are evaluated by their Taylor series (the exact forms are 0/0 at r = 0).
_SERIES_RADIUS = 1e-4
# PTAM: "At what stage does the model become invalid?  mdMaxR = 1.5 * mdLargestRadius (pretty arbitrary)".
_MAX_RADIUS_FACTOR = 1.5

# The AR.Drone 2 front camera mounted on the body (x forward, y left, z up): optical axis along body x, image right
# along body -y, image down along body -z. Columns are the camera axes expressed in body coordinates, so
# p_body = R_BODY_CAM_ARDRONE2 @ p_cam. The lens sits near the nose; its offset from the body origin is left to the
# caller (the simulator's dynamics own the body frame).
R_BODY_CAM_ARDRONE2: FloatArray = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

ARDRONE2_FRONT_SIZE_PX = (640, 360)
# tum_ardrone's AR.Drone 2 front-camera calibration (PTAM ATAN model, normalised by 640 x 360).
ARDRONE2_FRONT_NORMALISED = (0.771557, 1.368560, 0.552779, 0.444056, 1.156010)  # fx, fy, cx, cy, omega [rad]


def _as_points(p: npt.ArrayLike, dim: int) -> FloatArray:
    arr = np.asarray(p, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"expected an (N, {dim}) array, got shape {np.shape(p)}")
    return arr


class _LensModel:
    """Shared projection plumbing; subclasses define the distortion on normalised coordinates."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    # --- to be provided by the model -------------------------------------------------------------------------------
    def distort_normalised(self, xy: FloatArray) -> FloatArray:
        """Undistorted normalised (x, y) -> distorted normalised (x_d, y_d), (N, 2) -> (N, 2)."""
        raise NotImplementedError

    def undistort_normalised(self, xy_d: FloatArray) -> FloatArray:
        """Distorted normalised -> undistorted normalised; NaN rows where the model has no inverse."""
        raise NotImplementedError

    @property
    def max_radius(self) -> float:
        """Largest undistorted radius |(x/z, y/z)| for which a projection is considered valid."""
        raise NotImplementedError

    # --- shared ----------------------------------------------------------------------------------------------------
    @property
    def K(self) -> FloatArray:
        """3x3 intrinsic matrix (pixel-centre convention) of the distorted image."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) [px]."""
        return (self.width, self.height)

    def project_normalised(self, xy: npt.ArrayLike) -> FloatArray:
        """Points on the z = 1 plane (N, 2) -> pixels (N, 2) (PTAM's Project)."""
        d = self.distort_normalised(_as_points(xy, 2))
        return np.stack([self.cx + self.fx * d[:, 0], self.cy + self.fy * d[:, 1]], axis=1)

    def project_valid(self, p_cam: npt.ArrayLike) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """(N, 3) camera-frame points -> ((N, 2) pixels, (N,) valid). Invalid: behind the camera (z <= 0, pixels are
        NaN) or beyond the model's valid radius (pixels computed but not to be trusted)."""
        p = _as_points(p_cam, 3)
        z = p[:, 2]
        in_front = z > 0.0
        safe_z = np.where(in_front, z, 1.0)
        xy = p[:, :2] / safe_z[:, None]
        uv = self.project_normalised(xy)
        uv[~in_front] = np.nan
        r = np.hypot(xy[:, 0], xy[:, 1])
        valid = in_front & (r <= self.max_radius)
        return uv, valid

    def project(self, p_cam: npt.ArrayLike) -> FloatArray:
        """(N, 3) camera-frame points -> (N, 2) pixels; NaN rows for points behind the camera (z <= 0)."""
        return self.project_valid(p_cam)[0]

    def distort_jacobian(self, xy: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Undistorted normalised (N, 2) -> (distorted normalised (N, 2), d(x_d, y_d)/d(x, y) (N, 2, 2))."""
        raise NotImplementedError

    def project_jacobian(self, p_cam: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(N, 3) camera-frame points -> (pixels (N, 2), d(u, v)/d(X, Y, Z) (N, 2, 3)), analytic. Rows of points
        behind the camera (z <= 0) are NaN, as in `project`."""
        p = _as_points(p_cam, 3)
        z = p[:, 2]
        in_front = z > 0.0
        inv_z = 1.0 / np.where(in_front, z, 1.0)
        xy = p[:, :2] * inv_z[:, None]
        d, Jd = self.distort_jacobian(xy)
        uv = np.stack([self.cx + self.fx * d[:, 0], self.cy + self.fy * d[:, 1]], axis=1)
        # d(x, y)/d(X, Y, Z) = [[1/z, 0, -x/z], [0, 1/z, -y/z]]
        Jn = np.zeros((len(p), 2, 3))
        Jn[:, 0, 0] = inv_z
        Jn[:, 1, 1] = inv_z
        Jn[:, 0, 2] = -xy[:, 0] * inv_z
        Jn[:, 1, 2] = -xy[:, 1] * inv_z
        J = Jd @ Jn
        J[:, 0, :] *= self.fx
        J[:, 1, :] *= self.fy
        uv[~in_front] = np.nan
        J[~in_front] = np.nan
        return uv, J

    def unproject(self, uv: npt.ArrayLike) -> FloatArray:
        """(N, 2) pixels -> (N, 2) undistorted normalised coordinates (x/z, y/z); NaN where not invertible."""
        px = _as_points(uv, 2)
        xy_d = np.stack([(px[:, 0] - self.cx) / self.fx, (px[:, 1] - self.cy) / self.fy], axis=1)
        return self.undistort_normalised(xy_d)

    def unproject_rays(self, uv: npt.ArrayLike) -> FloatArray:
        """(N, 2) pixels -> (N, 3) unit rays in the camera frame (z > 0); NaN where not invertible."""
        xy = self.unproject(uv)
        rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        unit: FloatArray = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        return unit

    def in_image(self, uv: npt.ArrayLike, margin_px: float = 0.0) -> npt.NDArray[np.bool_]:
        """Pixels inside the image, pixel-centre convention: [-0.5, W - 0.5) x [-0.5, H - 0.5), shrunk by margin."""
        px = _as_points(uv, 2)
        lo = -0.5 + margin_px
        with np.errstate(invalid="ignore"):
            return (
                (px[:, 0] >= lo)
                & (px[:, 0] < self.width - 0.5 - margin_px)
                & (px[:, 1] >= lo)
                & (px[:, 1] < self.height - 0.5 - margin_px)
            )

    def border_pixels(self, samples_per_side: int = 64) -> FloatArray:
        """Points along the outer edge of the image area (pixel-centre convention), (4 * samples, 2)."""
        t = np.linspace(0.0, 1.0, samples_per_side, endpoint=False)
        x0, x1, y0, y1 = -0.5, self.width - 0.5, -0.5, self.height - 0.5
        top = np.stack([x0 + t * (x1 - x0), np.full_like(t, y0)], axis=1)
        right = np.stack([np.full_like(t, x1), y0 + t * (y1 - y0)], axis=1)
        bottom = np.stack([x1 - t * (x1 - x0), np.full_like(t, y1)], axis=1)
        left = np.stack([np.full_like(t, x0), y1 - t * (y1 - y0)], axis=1)
        return np.concatenate([top, right, bottom, left])

    def pinhole_covering(self, scale: float = 1.0, margin_px: float = 2.0) -> tuple[FloatArray, tuple[int, int]]:
        """A pinhole (K, (width, height)) whose image covers every ray this camera sees; its focal length is `scale`
        times this camera's. Use with `undistort_map` to undistort without cropping."""
        xy = self.unproject(self.border_pixels(256))
        if not np.all(np.isfinite(xy)):
            raise ValueError("the image border reaches beyond the model's invertible range")
        fx, fy = self.fx * scale, self.fy * scale
        x_min, y_min = xy.min(axis=0)
        x_max, y_max = xy.max(axis=0)
        width = math.ceil((x_max - x_min) * fx + 2 * margin_px)
        height = math.ceil((y_max - y_min) * fy + 2 * margin_px)
        # Pixel-centre convention: the ray (x_min, y_min) lands at (margin - 0.5, margin - 0.5).
        cx = margin_px - 0.5 - x_min * fx
        cy = margin_px - 0.5 - y_min * fy
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return K, (width, height)

    def undistort_map(
        self, K_new: npt.ArrayLike | None = None, size: tuple[int, int] | None = None
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Maps for `cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR)` turning an image of this camera into a pinhole
        image with intrinsics K_new (default: `pinhole_covering()`) of `size` (width, height). Pixels of the pinhole
        image whose ray this camera does not see get coordinates outside the source image (or NaN)."""
        if K_new is None:
            K_arr, default_size = self.pinhole_covering()
            size = size or default_size
        else:
            K_arr = np.asarray(K_new, dtype=np.float64)
            if size is None:
                raise ValueError("size (width, height) is required with an explicit K_new")
        w, h = size
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        x = (u.ravel() - K_arr[0, 2]) / K_arr[0, 0]
        y = (v.ravel() - K_arr[1, 2]) / K_arr[1, 1]
        uv = self.project_normalised(np.stack([x, y], axis=1))
        return uv[:, 0].reshape(h, w).astype(np.float32), uv[:, 1].reshape(h, w).astype(np.float32)

    def normalised_grid(
        self, u: npt.ArrayLike, v: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Undistorted normalised (X, Y) of the pixel grid u (columns) x v (rows): two (len(v), len(u)) arrays."""
        uu, vv = np.meshgrid(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64))
        xy = self.unproject(np.stack([uu.ravel(), vv.ravel()], axis=1))
        return xy[:, 0].reshape(uu.shape), xy[:, 1].reshape(uu.shape)


@dataclass(frozen=True)
class FovCamera(_LensModel):
    """PTAM's ATAN ("FOV", Devernay & Faugeras) camera. Pixel-unit parameters, pixel-centre convention (see the module
    docstring); build from PTAM/tum_ardrone's normalised parameters with `from_normalised`."""

    width: int  # [px]
    height: int  # [px]
    fx: float  # [px] focal length, u direction
    fy: float  # [px] focal length, v direction
    cx: float  # [px] principal point, pixel-centre convention
    cy: float  # [px]
    omega: float  # [rad] FOV distortion parameter (0: no distortion)

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width} x {self.height} px")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be > 0 px, got fx={self.fx}, fy={self.fy}")
        if not (0.0 <= self.omega < math.pi):
            raise ValueError(f"omega = {self.omega} rad must be in [0, pi)")

    @classmethod
    def from_normalised(
        cls, width: int, height: int, fx: float, fy: float, cx: float, cy: float, omega: float
    ) -> FovCamera:
        """From PTAM's parameters normalised by the image size (PTAM's RefreshParams)."""
        return cls(width, height, width * fx, height * fy, width * cx - 0.5, height * cy - 0.5, omega)

    @classmethod
    def ardrone2_front(cls) -> FovCamera:
        """The AR.Drone 2 front camera, 640 x 360, tum_ardrone's calibration."""
        w, h = ARDRONE2_FRONT_SIZE_PX
        return cls.from_normalised(w, h, *ARDRONE2_FRONT_NORMALISED)

    @property
    def _two_tan(self) -> float:
        return 2.0 * math.tan(self.omega / 2.0)

    def distortion_ratio(self, r_u: npt.ArrayLike) -> FloatArray:
        """r_d / r_u as a function of the undistorted radius (exact; its limit at 0 is 2 tan(omega/2) / omega)."""
        r = np.abs(np.asarray(r_u, dtype=np.float64))
        if self.omega == 0.0:
            return np.ones_like(r)
        k = self._two_tan
        small = r < _SERIES_RADIUS
        safe = np.where(small, 1.0, r)
        exact = np.arctan(safe * k) / (self.omega * safe)
        if not small.any():  # (the common case: no point on the optical axis)
            return exact
        kr2 = (k * r) ** 2
        series = (k / self.omega) * (1.0 - kr2 / 3.0 + kr2 * kr2 / 5.0)
        return np.where(small, series, exact)

    def undistortion_ratio(self, r_d: npt.ArrayLike) -> FloatArray:
        """r_u / r_d as a function of the distorted radius; NaN where r_d * omega >= pi/2 (no inverse)."""
        r = np.abs(np.asarray(r_d, dtype=np.float64))
        if self.omega == 0.0:
            return np.ones_like(r)
        k = self._two_tan
        small = r < _SERIES_RADIUS
        safe = np.where(small, 1.0, r)
        with np.errstate(invalid="ignore", divide="ignore"):
            exact = np.tan(safe * self.omega) / (k * safe)
        wr2 = (self.omega * r) ** 2
        series = (self.omega / k) * (1.0 + wr2 / 3.0 + 2.0 * wr2 * wr2 / 15.0)
        ratio = np.where(small, series, exact)
        return np.where(r * self.omega < math.pi / 2.0, ratio, np.nan)

    def distort_normalised(self, xy: FloatArray) -> FloatArray:
        r = np.hypot(xy[:, 0], xy[:, 1])
        return xy * self.distortion_ratio(r)[:, None]

    def undistort_normalised(self, xy_d: FloatArray) -> FloatArray:
        r = np.hypot(xy_d[:, 0], xy_d[:, 1])
        return xy_d * self.undistortion_ratio(r)[:, None]

    def distort_jacobian(self, xy: FloatArray) -> tuple[FloatArray, FloatArray]:
        """x_d = g(r) x with g = distortion_ratio: d x_d / d x = g I + (g'(r) / r) x x^T, where
        g'(r) / r = (k / (omega (1 + k^2 r^2)) - g) / r^2, k = 2 tan(omega / 2) (a Taylor series below r = 1e-3)."""
        r = np.hypot(xy[:, 0], xy[:, 1])
        if self.omega == 0.0:
            g = np.ones_like(r)
            h = np.zeros_like(r)
        else:
            k, om = self._two_tan, self.omega
            small = r < 1e-3
            safe = np.where(small, 1.0, r)
            g = np.arctan(safe * k) / (om * safe)
            h = (k / (om * (1.0 + (k * safe) ** 2)) - g) / (safe * safe)
            if np.any(small):
                s2 = (k * r[small]) ** 2
                g[small] = (k / om) * (1.0 - s2 / 3.0 + s2 * s2 / 5.0)
                h[small] = (k / om) * k * k * (-2.0 / 3.0 + 0.8 * s2 - (6.0 / 7.0) * s2 * s2)
        J = h[:, None, None] * xy[:, :, None] * xy[:, None, :]
        J[:, 0, 0] += g
        J[:, 1, 1] += g
        return xy * g[:, None], J

    @cached_property
    def max_radius(self) -> float:  # (cached: `project_valid` asks on every call; the camera is frozen)
        # PTAM: the largest distorted radius from the normalised centre to the farther image edge on each axis,
        # undistorted, times 1.5.
        fx_n, fy_n = self.fx / self.width, self.fy / self.height
        cx_n, cy_n = (self.cx + 0.5) / self.width, (self.cy + 0.5) / self.height
        rx = max(cx_n, 1.0 - cx_n) / fx_n
        ry = max(cy_n, 1.0 - cy_n) / fy_n
        r_d = math.hypot(rx, ry)
        ratio = float(self.undistortion_ratio(np.array([r_d]))[0])
        if not math.isfinite(ratio):
            return math.inf
        return _MAX_RADIUS_FACTOR * r_d * ratio


@dataclass(frozen=True)
class PinholeRadTanCamera(_LensModel):
    """Pinhole with radial-tangential distortion (OpenCV's k1, k2, p1, p2; Kalibr "radtan"), pixel-centre convention:
        r^2 = x^2 + y^2,  x_d = x (1 + k1 r^2 + k2 r^4) + 2 p1 x y + p2 (r^2 + 2 x^2),
                          y_d = y (1 + k1 r^2 + k2 r^4) + p1 (r^2 + 2 y^2) + 2 p2 x y,   u = fx x_d + cx ...
    The inverse is solved by Newton iterations (converged to 1e-12 in normalised units)."""

    width: int  # [px]
    height: int  # [px]
    fx: float  # [px]
    fy: float  # [px]
    cx: float  # [px]
    cy: float  # [px]
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width} x {self.height} px")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be > 0 px, got fx={self.fx}, fy={self.fy}")

    @classmethod
    def from_euroc_yaml(cls, path: str | Path) -> PinholeRadTanCamera:
        """From a EuRoC/ASL `sensor.yaml` (camera_model pinhole, distortion_model radial-tangential)."""
        fields = parse_simple_yaml(Path(path).read_text())
        model = fields.get("camera_model")
        dist = fields.get("distortion_model")
        if model != "pinhole" or dist not in ("radial-tangential", "radtan"):
            raise ValueError(f"{path}: expected camera_model pinhole + radial-tangential, got {model!r} / {dist!r}")
        intr = fields.get("intrinsics")
        coeffs = fields.get("distortion_coefficients")
        res = fields.get("resolution")
        if not (isinstance(intr, list) and len(intr) == 4):
            raise ValueError(f"{path}: intrinsics must be [fu, fv, cu, cv], got {intr!r}")
        if not (isinstance(coeffs, list) and len(coeffs) == 4):
            raise ValueError(f"{path}: distortion_coefficients must be [k1, k2, p1, p2], got {coeffs!r}")
        if not (isinstance(res, list) and len(res) == 2):
            raise ValueError(f"{path}: resolution must be [width, height], got {res!r}")
        fu, fv, cu, cv = (float(x) for x in intr)
        k1, k2, p1, p2 = (float(x) for x in coeffs)
        return cls(int(res[0]), int(res[1]), fu, fv, cu, cv, k1, k2, p1, p2)

    def distort_normalised(self, xy: FloatArray) -> FloatArray:
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2
        xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        return np.stack([xd, yd], axis=1)

    def distort_jacobian(self, xy: FloatArray) -> tuple[FloatArray, FloatArray]:
        x, y = xy[:, 0], xy[:, 1]
        k1, k2, p1, p2 = self.k1, self.k2, self.p1, self.p2
        r2 = x * x + y * y
        radial = 1.0 + k1 * r2 + k2 * r2 * r2
        d_radial = 2.0 * k1 + 4.0 * k2 * r2
        J = np.empty((len(xy), 2, 2))
        J[:, 0, 0] = radial + x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
        J[:, 0, 1] = x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
        J[:, 1, 0] = x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
        J[:, 1, 1] = radial + y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
        return self.distort_normalised(xy), J

    def undistort_normalised(self, xy_d: FloatArray, iterations: int = 30) -> FloatArray:
        k1, k2, p1, p2 = self.k1, self.k2, self.p1, self.p2
        xy = xy_d.copy()
        for _ in range(iterations):
            x, y = xy[:, 0], xy[:, 1]
            r2 = x * x + y * y
            radial = 1.0 + k1 * r2 + k2 * r2 * r2
            d_radial = 2.0 * k1 + 4.0 * k2 * r2  # d(radial)/d(r2) * 2
            fx_ = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xy_d[:, 0]
            fy_ = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - xy_d[:, 1]
            j00 = radial + x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
            j01 = x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
            j10 = x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
            j11 = radial + y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
            det = j00 * j11 - j01 * j10
            with np.errstate(divide="ignore", invalid="ignore"):
                dx = (j11 * fx_ - j01 * fy_) / det
                dy = (-j10 * fx_ + j00 * fy_) / det
            xy[:, 0] -= dx
            xy[:, 1] -= dy
            if np.all(np.abs(dx) < 1e-14) and np.all(np.abs(dy) < 1e-14):
                break
        residual = np.abs(self.distort_normalised(xy) - xy_d).max(axis=1)
        r = np.hypot(xy[:, 0], xy[:, 1])
        ok = (residual < 1e-10) & (r <= self._fold_radius())
        xy[~ok] = np.nan
        return xy

    def _fold_radius(self) -> float:
        """Smallest r > 0 where d/dr [r (1 + k1 r^2 + k2 r^4)] = 0: beyond it the radial model folds back."""
        # d/dr = 1 + 3 k1 s + 5 k2 s^2 with s = r^2.
        if self.k2 != 0.0:
            roots = np.roots([5.0 * self.k2, 3.0 * self.k1, 1.0])
        elif self.k1 != 0.0:
            roots = np.array([-1.0 / (3.0 * self.k1)])
        else:
            return math.inf
        positive = [float(z.real) for z in roots if abs(z.imag) < 1e-12 and z.real > 0.0]
        return math.sqrt(min(positive)) if positive else math.inf

    @property
    def max_radius(self) -> float:
        xy = self.unproject(self.border_pixels(64))
        corner = float(np.nanmax(np.hypot(xy[:, 0], xy[:, 1]))) if np.any(np.isfinite(xy)) else math.inf
        return min(_MAX_RADIUS_FACTOR * corner, self._fold_radius())


def parse_simple_yaml(text: str) -> dict[str, object]:
    """A tiny parser for flat `key: value` YAML as in EuRoC's sensor.yaml: scalars (numbers, strings), flow lists
    `[a, b, ...]` (possibly spanning lines), nested blocks of `key: value` one level deep (as dicts), `#` comments
    and `%YAML` directives. Not a general YAML parser."""
    out: dict[str, object] = {}
    lines = text.splitlines()
    i = 0
    current_block: dict[str, object] | None = None
    while i < len(lines):
        raw = lines[i]
        i += 1
        line = raw.split("#", 1)[0].rstrip()
        if not line.strip() or line.lstrip().startswith("%") or line.strip() == "---":
            continue
        indented = line[0] in " \t"
        if ":" not in line:
            raise ValueError(f"unsupported YAML line {i}: {raw!r}")
        key, _, rest = line.strip().partition(":")
        rest = rest.strip()
        if rest.startswith("[") and "]" not in rest:
            while i < len(lines) and "]" not in rest:
                rest += " " + lines[i].split("#", 1)[0].strip()
                i += 1
        value: object
        if rest == "":
            block: dict[str, object] = {}
            out[key] = block
            current_block = block
            continue
        value = _yaml_scalar_or_list(rest)
        if indented and current_block is not None:
            current_block[key] = value
        else:
            current_block = None
            out[key] = value
    return out


def _yaml_scalar(token: str) -> object:
    token = token.strip()
    if len(token) >= 2 and token[0] == token[-1] and token[0] in "'\"":
        return token[1:-1]
    try:
        return int(token)
    except ValueError:
        pass
    try:
        return float(token)
    except ValueError:
        return token


def _yaml_scalar_or_list(rest: str) -> object:
    if rest.startswith("["):
        if not rest.endswith("]"):
            raise ValueError(f"unterminated flow list: {rest!r}")
        inner = rest[1:-1].strip()
        return [_yaml_scalar(t) for t in inner.split(",")] if inner else []
    return _yaml_scalar(rest)
