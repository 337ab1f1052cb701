"""Chessboard camera calibration: `dronestab vision calibrate IMAGES... --board 9x6 --square-m 0.025 --out calib.yaml`.

Pipeline:
1. Every image is read as greyscale (all must have the same size) and searched for the board's inner-corner grid with
   `cv2.findChessboardCorners` (adaptive threshold + image normalisation), refined by `cv2.cornerSubPix` with a
   window scaled to the detected square size. `--board COLSxROWS` counts **inner corners** (OpenCV's patternSize):
   a board of 10 x 7 squares is `--board 9x6`.
2. `cv2.calibrateCamera` fits a pinhole + radial-tangential model (k1, k2, p1, p2; k3 fixed at 0) and the per-view
   board poses. RMS and per-image reprojection errors are reported.
3. `--model fov` additionally fits PTAM's ATAN/FOV model (fx, fy, cx, cy, omega; `FovCamera`) to the same corners by
   Levenberg-Marquardt over the intrinsics and all board poses (numpy, numerical Jacobians), initialised from the
   OpenCV solution (omega and the focal scale from matching the radial profiles).

Pixel convention: OpenCV's corner detector, `calibrateCamera` and `projectPoints` treat integer pixel coordinates as
pixel centres, the same convention as `services.vision.camera` (tests/unit/test_vision_calibrate.py renders boards
with a known camera and checks the principal point to well under 0.5 px, which would catch a half-pixel slip).

Output: a EuRoC/ASL `sensor.yaml`-style file (camera_model pinhole, intrinsics [fu, fv, cu, cv], distortion_model
radial-tangential, distortion_coefficients [k1, k2, p1, p2], resolution, T_BS identity) that
`PinholeRadTanCamera.from_euroc_yaml` reads, with the RMS and date in comments; with `--model fov` also a
`fov_parameters` block holding PTAM's normalised parameters (fx/W, fy/H, (cx + 0.5)/W, (cy + 0.5)/H, omega), the
convention of `FovCamera.from_normalised` and tum_ardrone's camera.cfg. `load_calibration` reads either model back.
"""

from __future__ import annotations

import datetime as _dt
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import cv2
import numpy as np
import numpy.typing as npt

from services.vision.camera import FovCamera, PinholeRadTanCamera, parse_simple_yaml

FloatArray = npt.NDArray[np.float64]

DEFAULT_MIN_BOARDS = 4
_FIND_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
# calibrateCamera: k1, k2, p1, p2 only (EuRoC/Kalibr "radtan" has no k3).
_CALIB_FLAGS = cv2.CALIB_FIX_K3
_CALIB_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 200, 1e-12)


class CalibrationError(ValueError):
    """The calibration cannot be done with these inputs (a message for the user, no traceback)."""


# --- board -----------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Board:
    """A planar chessboard: `cols` x `rows` inner corners, `square_m` [m] square side."""

    cols: int
    rows: int
    square_m: float

    def __post_init__(self) -> None:
        if self.cols < 2 or self.rows < 2:
            raise CalibrationError(f"the board needs at least 2 x 2 inner corners, got {self.cols} x {self.rows}")
        if not (self.square_m > 0.0 and math.isfinite(self.square_m)):
            raise CalibrationError(f"the square size must be > 0 m, got {self.square_m}")

    @property
    def pattern_size(self) -> tuple[int, int]:
        """OpenCV's patternSize (inner corners per row, per column)."""
        return (self.cols, self.rows)

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    def object_points(self) -> FloatArray:
        """(cols * rows, 3) corner positions on the board plane z = 0 [m], in OpenCV's detection order (row by row)."""
        i, j = np.meshgrid(np.arange(self.cols, dtype=np.float64), np.arange(self.rows, dtype=np.float64))
        return np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1) * self.square_m


def parse_board(text: str) -> tuple[int, int]:
    """'9x6' -> (9, 6): inner corners per row x per column. Raises CalibrationError on anything else."""
    parts = text.lower().replace("×", "x").split("x")
    try:
        if len(parts) != 2:
            raise ValueError
        cols, rows = int(parts[0]), int(parts[1])
    except ValueError:
        raise CalibrationError(
            f"--board must be COLSxROWS inner corners, e.g. 9x6 for a board of 10 x 7 squares; got {text!r}"
        ) from None
    if cols < 2 or rows < 2:
        raise CalibrationError(f"--board {text}: at least 2 x 2 inner corners (a board of 3 x 3 squares)")
    return cols, rows


# --- detection -------------------------------------------------------------------------------------------------------
# Smallest image distance between neighbouring corners for a usable view [px]: below it the refinement window
# (at least 2 * 2 + 1 px) would reach the neighbouring corners (a board far away or seen very obliquely).
MIN_CORNER_SPACING_PX = 6.0


def _min_spacing(corners: FloatArray, board: Board) -> float:
    grid = corners.reshape(board.rows, board.cols, 2)
    d_row = np.linalg.norm(np.diff(grid, axis=1), axis=2)
    d_col = np.linalg.norm(np.diff(grid, axis=0), axis=2)
    return float(min(d_row.min(), d_col.min()))


def _subpix_half_window(spacing: float) -> int:
    """Half-size of the cornerSubPix window: 40 % of the smallest corner spacing, so the window (2 half + 1 px) stays
    inside the squares around the corner, clamped to [2, 11] px (OpenCV's usual 11 x 11 window is half-size 5)."""
    return int(np.clip(math.floor(0.4 * spacing), 2, 11))


def find_corners(gray: npt.NDArray[np.uint8], board: Board) -> tuple[FloatArray | None, str]:
    """(corners, status): the board's inner corners in a greyscale image, (cols * rows, 2) pixels (pixel-centre
    convention) in OpenCV's order, or None with the reason (not found, squares too small, refinement diverged)."""
    found, corners = cv2.findChessboardCorners(gray, board.pattern_size, flags=_FIND_FLAGS)
    if not found or corners is None or len(corners) != board.n_corners:
        return None, "not found"
    coarse = corners.reshape(-1, 2).astype(np.float64)
    spacing = _min_spacing(coarse, board)
    if spacing < MIN_CORNER_SPACING_PX:
        return None, f"rejected: corners only {spacing:.1f} px apart (board too far or too oblique)"
    half = _subpix_half_window(spacing)
    refined = cv2.cornerSubPix(gray, corners.astype(np.float32), (half, half), (-1, -1), _SUBPIX_CRITERIA)
    out: FloatArray = refined.reshape(-1, 2).astype(np.float64)
    moved = float(np.linalg.norm(out - coarse, axis=1).max())
    if not np.all(np.isfinite(out)) or moved > max(2.0, 0.5 * half):
        return None, f"rejected: a corner moved {moved:.1f} px in the sub-pixel refinement"
    return out, f"found ({board.n_corners} corners)"


def detect_corners(gray: npt.NDArray[np.uint8], board: Board) -> FloatArray | None:
    """The board's inner corners, (cols * rows, 2) pixels (pixel-centre convention), or None (see `find_corners`)."""
    return find_corners(gray, board)[0]


@dataclass
class Detections:
    """Corners of the boards found in a set of images of one size."""

    size: tuple[int, int]  # (width, height) [px]
    paths: list[str]  # images with a board, in input order
    corners: list[FloatArray]  # (cols * rows, 2) per image
    missed: list[str]  # images without a (complete) board


def detect_images(paths: Sequence[str | Path], board: Board, out: TextIO | None = None) -> Detections:
    """Read and search every image, reporting progress on `out`. Raises CalibrationError for no images, unreadable
    images and images of different sizes."""
    if not paths:
        raise CalibrationError("no images given")
    size: tuple[int, int] | None = None
    first = ""
    det = Detections((0, 0), [], [], [])
    width = len(str(len(paths)))
    for k, p in enumerate(paths, start=1):
        name = str(p)
        if not Path(name).is_file():
            raise CalibrationError(f"{name}: no such file")
        gray = cv2.imread(name, cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise CalibrationError(f"{name}: cannot read the image (not an image format OpenCV knows?)")
        this = (int(gray.shape[1]), int(gray.shape[0]))
        if size is None:
            size, first = this, name
        elif this != size:
            raise CalibrationError(
                f"{name} is {this[0]}x{this[1]} px but {first} is {size[0]}x{size[1]} px: all images must come from "
                "the same camera at the same resolution"
            )
        corners, status = find_corners(np.asarray(gray, dtype=np.uint8), board)
        if corners is None:
            det.missed.append(name)
        else:
            det.paths.append(name)
            det.corners.append(corners)
        if out is not None:
            print(f"[{k:>{width}}/{len(paths)}] {name}: {status}", file=out, flush=True)
    assert size is not None
    det.size = size
    return det


# --- pinhole + radial-tangential (OpenCV) ----------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibrationResult:
    """A fitted camera, its board poses (p_cam = R(rvec) p_board + tvec) and its reprojection errors."""

    camera: PinholeRadTanCamera | FovCamera
    rms_px: float  # sqrt(mean over all corners of |residual|^2)
    per_view_rms_px: FloatArray  # (n_views,)
    residuals: FloatArray  # (n_views, n_corners, 2) detected - projected [px]
    rvecs: FloatArray  # (n_views, 3)
    tvecs: FloatArray  # (n_views, 3)


def _rms(residuals: FloatArray) -> tuple[float, FloatArray]:
    sq = np.sum(residuals * residuals, axis=2)
    return float(math.sqrt(float(sq.mean()))), np.sqrt(sq.mean(axis=1))


def calibrate_radtan(corners: Sequence[FloatArray], board: Board, size: tuple[int, int]) -> CalibrationResult:
    """OpenCV calibrateCamera, pinhole + k1 k2 p1 p2, from the corners of several views."""
    obj = board.object_points().astype(np.float32)
    object_points = [obj] * len(corners)
    image_points = [c.astype(np.float32).reshape(-1, 1, 2) for c in corners]
    _, K, dist, rvecs_l, tvecs_l = cv2.calibrateCamera(
        object_points, image_points, size, np.eye(3), np.zeros(5), flags=_CALIB_FLAGS, criteria=_CALIB_CRITERIA
    )
    d = np.asarray(dist, dtype=np.float64).ravel()
    cam = PinholeRadTanCamera(
        size[0], size[1], float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
        float(d[0]), float(d[1]), float(d[2]), float(d[3]),
    )  # fmt: skip
    rvecs = np.array([np.asarray(r, dtype=np.float64).ravel() for r in rvecs_l])
    tvecs = np.array([np.asarray(t, dtype=np.float64).ravel() for t in tvecs_l])
    residuals = np.stack(corners) - _project_views(cam, board.object_points(), rvecs, tvecs)
    rms, per_view = _rms(residuals)
    return CalibrationResult(cam, rms, per_view, residuals, rvecs, tvecs)


# --- FOV / ATAN (PTAM) -----------------------------------------------------------------------------------------------
def rodrigues(rvecs: FloatArray) -> FloatArray:
    """(N, 3) rotation vectors -> (N, 3, 3) rotation matrices (vectorised Rodrigues)."""
    theta = np.linalg.norm(rvecs, axis=1)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    x, y, z = rvecs[:, 0], rvecs[:, 1], rvecs[:, 2]
    zero = np.zeros_like(x)
    W = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=1).reshape(-1, 3, 3)
    R: FloatArray = np.eye(3)[None] + a[:, None, None] * W + b[:, None, None] * (W @ W)
    return R


def _project_views(
    cam: PinholeRadTanCamera | FovCamera, obj: FloatArray, rvecs: FloatArray, tvecs: FloatArray
) -> FloatArray:
    """Board points (M, 3) seen from N poses -> (N, M, 2) pixels."""
    p_cam = np.einsum("nij,mj->nmi", rodrigues(rvecs), obj) + tvecs[:, None, :]
    return cam.project(p_cam.reshape(-1, 3)).reshape(len(rvecs), len(obj), 2)


def _fov_camera(size: tuple[int, int], intr: FloatArray) -> FovCamera | None:
    """FovCamera from (fx, fy, cx, cy, omega), or None if the parameters are out of the model's range. The FOV
    distortion is even in omega, so |omega| is used."""
    try:
        fx, fy, cx, cy, omega = (float(v) for v in intr)
        return FovCamera(size[0], size[1], fx, fy, cx, cy, abs(omega))
    except ValueError:
        return None


def _fov_initial_guess(radtan: PinholeRadTanCamera, corners: Sequence[FloatArray]) -> tuple[float, float]:
    """(omega, focal scale s) such that s * fx * FOV-distortion(r) best matches fx * radtan-distortion(r) over the
    undistorted radii the corners cover; the FOV focal lengths are s * (fx, fy) of the pinhole."""
    xy = radtan.unproject(np.concatenate(list(corners)))
    r_obs = np.hypot(xy[:, 0], xy[:, 1])
    r_max = float(np.nanmax(r_obs)) if np.any(np.isfinite(r_obs)) else 1.0
    r = np.linspace(0.0, r_max, 200)[1:]
    r2 = r * r
    target = r * (1.0 + radtan.k1 * r2 + radtan.k2 * r2 * r2)
    best = (math.inf, 1e-3, 1.0)
    for omega in np.linspace(1e-3, 2.5, 500):
        g = np.arctan(2.0 * r * math.tan(omega / 2.0)) / omega  # FOV distorted radius
        s = float(g @ target / (g @ g))
        cost = float(np.sum((s * g - target) ** 2))
        if cost < best[0]:
            best = (cost, float(omega), s)
    return best[1], best[2]


def fit_fov(
    corners: Sequence[FloatArray],
    board: Board,
    initial: CalibrationResult,
    max_iterations: int = 100,
) -> CalibrationResult:
    """Fit PTAM's FOV model (fx, fy, cx, cy, omega) and all board poses to the detected corners by Levenberg-Marquardt,
    starting from the OpenCV pinhole/radtan solution. Numerical (central-difference) Jacobians; the pose columns of
    all views are differenced together (a view's residuals depend on its own pose only)."""
    radtan = initial.camera
    if not isinstance(radtan, PinholeRadTanCamera):
        raise TypeError("fit_fov starts from a pinhole radial-tangential calibration")
    size = radtan.size
    obj = board.object_points()
    observed = np.stack(corners)  # (N, M, 2)
    n_views, n_pts = observed.shape[:2]
    omega0, s0 = _fov_initial_guess(radtan, corners)
    intr = np.array([s0 * radtan.fx, s0 * radtan.fy, radtan.cx, radtan.cy, omega0])
    poses = np.concatenate([initial.rvecs, initial.tvecs], axis=1)  # (N, 6)

    def residuals(intr_: FloatArray, poses_: FloatArray) -> FloatArray | None:
        cam = _fov_camera(size, intr_)
        if cam is None:
            return None
        res = observed - _project_views(cam, obj, poses_[:, :3], poses_[:, 3:])
        return res if np.all(np.isfinite(res)) else None

    def cost_of(res: FloatArray | None) -> float:
        return math.inf if res is None else float(np.sum(res * res))

    res = residuals(intr, poses)
    if res is None:
        raise CalibrationError("FOV fit: the initial guess from the pinhole calibration is not a valid FOV camera")
    cost = cost_of(res)
    n_par = 5 + 6 * n_views
    lam = 1e-3
    for _ in range(max_iterations):
        J = np.zeros((n_views, n_pts, 2, n_par))
        for k in range(5):
            h = 1e-6 * max(1.0, abs(intr[k]))
            dp = np.zeros(5)
            dp[k] = h
            rp, rm = residuals(intr + dp, poses), residuals(intr - dp, poses)
            if rp is None or rm is None:
                raise CalibrationError("FOV fit: the model left its valid range while differencing")
            J[..., k] = -(rp - rm) / (2.0 * h)  # d(projection)/d(param) = -d(residual)/d(param)
        for k in range(6):
            h = 1e-7 if k < 3 else 1e-7 * max(1.0, float(np.abs(poses[:, k]).max()))
            dp6 = np.zeros(6)
            dp6[k] = h
            rp, rm = residuals(intr, poses + dp6), residuals(intr, poses - dp6)
            if rp is None or rm is None:
                raise CalibrationError("FOV fit: a board pose left the camera's field while differencing")
            d = -(rp - rm) / (2.0 * h)  # (N, M, 2): view i's column only
            for i in range(n_views):
                J[i, :, :, 5 + 6 * i + k] = d[i]
        Jm = J.reshape(-1, n_par)
        r = res.reshape(-1)
        # Minimise |observed - projection|^2: residual r = obs - f, dr/dp = -J, normal equations J^T J dp = J^T r.
        A = Jm.T @ Jm
        g = Jm.T @ r
        improved = False
        for _ in range(8):
            step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            new_intr, new_poses = intr + step[:5], poses + step[5:].reshape(n_views, 6)
            new_res = residuals(new_intr, new_poses)
            new_cost = cost_of(new_res)
            if new_cost < cost:
                improved = True
                break
            lam *= 10.0
        if not improved or new_res is None:
            break
        rel = (cost - new_cost) / max(cost, 1e-300)
        intr, poses, res, cost = new_intr, new_poses, new_res, new_cost
        lam = max(lam / 10.0, 1e-9)
        if rel < 1e-9:
            break
    cam = _fov_camera(size, intr)
    assert cam is not None
    rms, per_view = _rms(res)
    return CalibrationResult(cam, rms, per_view, res, poses[:, :3].copy(), poses[:, 3:].copy())


def fov_normalised(cam: FovCamera) -> tuple[float, float, float, float, float]:
    """PTAM/tum_ardrone normalised parameters (fx/W, fy/H, (cx + 0.5)/W, (cy + 0.5)/H, omega): the inverse of
    `FovCamera.from_normalised`."""
    w, h = cam.width, cam.height
    return (cam.fx / w, cam.fy / h, (cam.cx + 0.5) / w, (cam.cy + 0.5) / h, cam.omega)


# --- file I/O --------------------------------------------------------------------------------------------------------
def _num(x: float) -> str:
    return repr(float(x))


def _list(values: Sequence[float]) -> str:
    return "[" + ", ".join(_num(v) for v in values) + "]"


def format_calibration(
    radtan: CalibrationResult,
    fov: CalibrationResult | None = None,
    *,
    n_images: int | None = None,
    board: Board | None = None,
    when: _dt.datetime | None = None,
) -> str:
    """The calibration as EuRoC sensor.yaml text (see the module docstring)."""
    cam = radtan.camera
    assert isinstance(cam, PinholeRadTanCamera)
    stamp = (when or _dt.datetime.now(_dt.UTC)).replace(microsecond=0).isoformat()
    n_views = len(radtan.per_view_rms_px)
    used = f"{n_views} of {n_images} images" if n_images is not None else f"{n_views} images"
    board_txt = f", board {board.cols}x{board.rows} inner corners of {board.square_m:g} m" if board else ""
    lines = [
        "%YAML:1.0",
        f"# Written by `dronestab vision calibrate` on {stamp} from {used}{board_txt}.",
        f"# RMS reprojection error: {radtan.rms_px:.4f} px (pinhole radial-tangential)"
        + (f", {fov.rms_px:.4f} px (FOV)" if fov is not None else "")
        + ". Pixel-centre convention.",
        "# General sensor definitions.",
        "sensor_type: camera",
        f"comment: dronestab vision calibrate {stamp} RMS {radtan.rms_px:.4f} px",
        "",
        "# Sensor extrinsics wrt. the body-frame (not calibrated here: identity).",
        "T_BS:",
        "  cols: 4",
        "  rows: 4",
        "  data: [1.0, 0.0, 0.0, 0.0,",
        "         0.0, 1.0, 0.0, 0.0,",
        "         0.0, 0.0, 1.0, 0.0,",
        "         0.0, 0.0, 0.0, 1.0]",
        "",
        "# Camera specific definitions.",
        f"resolution: [{cam.width}, {cam.height}]",
        "camera_model: pinhole",
        f"intrinsics: {_list([cam.fx, cam.fy, cam.cx, cam.cy])} #fu, fv, cu, cv",
        "distortion_model: radial-tangential",
        f"distortion_coefficients: {_list([cam.k1, cam.k2, cam.p1, cam.p2])} #k1, k2, p1, p2",
        f"rms_reprojection_error_px: {radtan.rms_px:.6f}",
    ]
    if fov is not None:
        fcam = fov.camera
        assert isinstance(fcam, FovCamera)
        lines += [
            "",
            "# PTAM ATAN/FOV model (FovCamera.from_normalised; tum_ardrone camera.cfg order):",
            "# fx/W, fy/H, (cx + 0.5)/W, (cy + 0.5)/H, omega [rad]. Pixel units: "
            f"fx {fcam.fx:.3f}, fy {fcam.fy:.3f}, cx {fcam.cx:.3f}, cy {fcam.cy:.3f} (pixel-centre convention).",
            "fov_parameters:",
            f"  normalised: {_list(fov_normalised(fcam))}",
            f"  rms_reprojection_error_px: {fov.rms_px:.6f}",
        ]
    return "\n".join(lines) + "\n"


def load_calibration(path: str | Path, fov: bool = False) -> FovCamera | PinholeRadTanCamera:
    """Read a calibration written by `dronestab vision calibrate` (or any EuRoC pinhole radtan sensor.yaml).
    With `fov=True` return the FOV model from its `fov_parameters` block (ValueError if the file has none, i.e. was
    not calibrated with `--model fov`); otherwise the pinhole radial-tangential camera."""
    p = Path(path)
    if not fov:
        return PinholeRadTanCamera.from_euroc_yaml(p)
    fields = parse_simple_yaml(p.read_text())
    block = fields.get("fov_parameters")
    res = fields.get("resolution")
    if not isinstance(block, dict) or "normalised" not in block:
        raise ValueError(f"{p}: no fov_parameters (calibrate with --model fov to get the FOV model)")
    norm = block["normalised"]
    if not (isinstance(norm, list) and len(norm) == 5):
        raise ValueError(f"{p}: fov_parameters.normalised must be [fx, fy, cx, cy, omega], got {norm!r}")
    if not (isinstance(res, list) and len(res) == 2):
        raise ValueError(f"{p}: resolution must be [width, height], got {res!r}")
    fx, fy, cx, cy, omega = (float(v) for v in norm)
    return FovCamera.from_normalised(int(res[0]), int(res[1]), fx, fy, cx, cy, omega)


# --- reporting -------------------------------------------------------------------------------------------------------
def coverage(corners: Sequence[FloatArray], size: tuple[int, int], cells: tuple[int, int] = (8, 6)) -> float:
    """Fraction of a cells[0] x cells[1] grid over the image that contains at least one detected corner."""
    pts = np.concatenate(list(corners))
    cu = np.clip(((pts[:, 0] + 0.5) / size[0] * cells[0]).astype(int), 0, cells[0] - 1)
    cv_ = np.clip(((pts[:, 1] + 0.5) / size[1] * cells[1]).astype(int), 0, cells[1] - 1)
    return len(set(zip(cu.tolist(), cv_.tolist(), strict=True))) / (cells[0] * cells[1])


def _print_per_view(title: str, result: CalibrationResult, paths: Sequence[str], out: TextIO) -> None:
    print(f"{title}: RMS reprojection error {result.rms_px:.4f} px; per image (RMS / max px):", file=out)
    for name, rms, res in zip(paths, result.per_view_rms_px, result.residuals, strict=True):
        worst = float(np.linalg.norm(res, axis=1).max())
        print(f"  {rms:8.4f} {worst:8.4f}  {name}", file=out)


def _print_residual_map(
    title: str, result: CalibrationResult, corners: Sequence[FloatArray], size: tuple[int, int], out: TextIO
) -> None:
    """Mean residual vector (detected - projected) per image region: a systematic pattern means the lens model does
    not fit (or the board is not flat); random small vectors are detector noise."""
    cells = (4, 3)
    pts = np.concatenate(list(corners))
    res = result.residuals.reshape(-1, 2)
    cu = np.clip(((pts[:, 0] + 0.5) / size[0] * cells[0]).astype(int), 0, cells[0] - 1)
    cv_ = np.clip(((pts[:, 1] + 0.5) / size[1] * cells[1]).astype(int), 0, cells[1] - 1)
    print(f"{title}: mean residual (du, dv) [px] / corners per image region ({cells[0]} x {cells[1]}):", file=out)
    for j in range(cells[1]):
        row = []
        for i in range(cells[0]):
            sel = (cu == i) & (cv_ == j)
            if not np.any(sel):
                row.append(f"{'-':>22}")
            else:
                m = res[sel].mean(axis=0)
                row.append(f"({m[0]:+.3f}, {m[1]:+.3f})/{int(sel.sum()):<4d}")
        print("  " + " ".join(row), file=out)
    mags = np.linalg.norm(res, axis=1)
    n_per_view = result.residuals.shape[1]
    print("  worst corners:", file=out)
    for idx in np.argsort(mags)[::-1][:5]:
        view, corner = divmod(int(idx), n_per_view)
        print(
            f"    {mags[idx]:.3f} px  view {view} corner {corner} at ({pts[idx, 0]:.1f}, {pts[idx, 1]:.1f})", file=out
        )


def _print_model(
    title: str, result: CalibrationResult, det: Detections, show_residuals: bool, out: TextIO, parameters: str
) -> None:
    """One fitted model's report: per-view errors, its parameters (one line) and, if asked, the residual map."""
    _print_per_view(title, result, det.paths, out)
    print(f"  {parameters}", file=out)
    if show_residuals:
        _print_residual_map(title, result, det.corners, det.size, out)


def run(
    images: Sequence[str | Path],
    board_text: str,
    square_m: float,
    out_path: str | Path,
    model: str = "radtan",
    show_residuals: bool = False,
    min_boards: int = DEFAULT_MIN_BOARDS,
    stdout: TextIO | None = None,
    stderr: TextIO | None = None,
) -> int:
    """The `dronestab vision calibrate` command. Returns the exit code: 0 written, 1 calibration impossible (the
    reason on stderr)."""
    out = stdout or sys.stdout
    err = stderr or sys.stderr
    try:
        if model not in ("radtan", "fov"):
            raise CalibrationError(f"--model must be radtan or fov, got {model!r}")
        if min_boards < 1:
            raise CalibrationError(f"--min-boards must be >= 1, got {min_boards}")
        cols, rows = parse_board(board_text)
        board = Board(cols, rows, square_m)
        if cols == rows:
            print("warning: a square board (cols == rows) has an ambiguous orientation; prefer e.g. 9x6", file=err)
        det = detect_images(images, board, out)
        n_found = len(det.corners)
        print(f"boards found in {n_found} of {len(images)} images ({det.size[0]}x{det.size[1]} px)", file=out)
        if n_found < min_boards:
            hint = (
                f" Check --board: it counts inner corners (a board of {cols + 1} x {rows + 1} squares is "
                f"--board {cols}x{rows}), the whole board must be in view, and it needs a white border."
                if n_found == 0
                else " Take more views of the whole board (10-20, tilted, covering the image corners)."
            )
            raise CalibrationError(f"only {n_found} boards found, need at least {min_boards}.{hint}")
        cov = coverage(det.corners, det.size)
        print(f"image coverage by corners: {100 * cov:.0f} % of an 8 x 6 grid", file=out)
        if cov < 0.5:
            print("warning: the corners cover little of the image; the distortion is poorly constrained", file=err)
        radtan = calibrate_radtan(det.corners, board, det.size)
        cam = radtan.camera
        assert isinstance(cam, PinholeRadTanCamera)
        _print_model("pinhole radial-tangential", radtan, det, show_residuals, out,
                     f"fx {cam.fx:.3f} fy {cam.fy:.3f} cx {cam.cx:.3f} cy {cam.cy:.3f} px (pixel-centre convention); "
                     f"k1 {cam.k1:.6f} k2 {cam.k2:.6f} p1 {cam.p1:.6f} p2 {cam.p2:.6f}")  # fmt: skip
        fov: CalibrationResult | None = None
        if model == "fov":
            fov = fit_fov(det.corners, board, radtan)
            fcam = fov.camera
            assert isinstance(fcam, FovCamera)
            n = fov_normalised(fcam)
            _print_model("FOV (PTAM ATAN)", fov, det, show_residuals, out,
                         f"fx {fcam.fx:.3f} fy {fcam.fy:.3f} cx {fcam.cx:.3f} cy {fcam.cy:.3f} px, omega "
                         f"{fcam.omega:.6f} rad; PTAM normalised {' '.join(f'{v:.6f}' for v in n)}")  # fmt: skip
        if radtan.rms_px > 1.0:
            print(f"warning: RMS {radtan.rms_px:.3f} px is high; check for blurred or mis-detected boards", file=err)
        limit = max(3.0 * float(np.median(radtan.per_view_rms_px)), 0.5)
        for name, view_rms in zip(det.paths, radtan.per_view_rms_px, strict=True):
            if view_rms > limit:
                print(f"warning: {name}: RMS {view_rms:.3f} px, an outlier (blur, a bent board, a bad corner?); "
                      "consider removing it", file=err)  # fmt: skip
        text = format_calibration(radtan, fov, n_images=len(images), board=board)
        Path(out_path).write_text(text)
        print(f"wrote {out_path}", file=out)
        return 0
    except CalibrationError as exc:
        print(f"dronestab vision calibrate: error: {exc}", file=err)
        return 1
