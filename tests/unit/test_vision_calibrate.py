"""`dronestab vision calibrate`: chessboard calibration recovers a known camera from synthetic images.

The images are rendered by ray casting through the true camera: every pixel centre (pixel-centre convention, as in
services.vision.camera) is unprojected with the truth's `unproject`, intersected with the board plane and shaded with
an analytically anti-aliased checker (each edge ramps linearly across the pixel's footprint on the board, i.e. a box
filter), blurred by a 1 px Gaussian (the optics) plus 1 grey level of noise. So the detected corners can be compared
with the truth's projections of the board corners directly, which pins the pixel convention down to a few hundredths
of a pixel.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from dronestab import cli
from services.vision import calibrate as cal
from services.vision.camera import (
    ARDRONE2_FRONT_NORMALISED,
    FovCamera,
    PinholeRadTanCamera,
    _LensModel,
    parse_simple_yaml,
)

COLS, ROWS, SQUARE_M = 9, 6, 0.025
BLACK, WHITE, BACKGROUND = 0.08, 0.92, 0.45
BLUR_PX = 1.0  # [px] Gaussian blur, std (the optics): cornerSubPix needs edges wider than one pixel
NOISE_GREY = 1.0  # [grey levels] image noise, std
TILT = 0.9  # [rad] max board tilt about the camera x and y axes
MIN_FACING = 0.5  # cos of the largest angle between the board normal and the line of sight

RADTAN_TRUTH = PinholeRadTanCamera(640, 480, 520.0, 515.0, 322.3, 236.8, -0.28, 0.08, 0.0006, -0.0004)


# --- renderer --------------------------------------------------------------------------------------------------------
def _checker_factor(X: np.ndarray, n: int, width: np.ndarray) -> np.ndarray:
    """Along one board axis: +1 in even squares, -1 in odd ones (squares -1 .. n - 1), ramping linearly over `width`
    across the inner lines 0, sq, ..., (n - 1) sq (the outer edge of the squares is `_inside`'s job)."""
    sq = SQUARE_M
    k = np.clip(np.round(X / sq), 0, n - 1)
    d = np.abs(X - k * sq)
    sign = np.where(np.mod(np.clip(np.floor(X / sq), -1, n - 1), 2) == 0, 1.0, -1.0)
    return sign * np.clip(d / (0.5 * width), 0.0, 1.0)


def _inside(X: np.ndarray, lo: float, hi: float, width: np.ndarray) -> np.ndarray:
    """Coverage of [lo, hi] by a pixel footprint of `width` centred at X (linear ramp)."""
    coverage: np.ndarray = np.clip(0.5 + np.minimum(X - lo, hi - X) / width, 0.0, 1.0)
    return coverage


def _outline(margin: float) -> np.ndarray:
    """Points along the edge of the squares plus `margin` squares of white paper (board frame)."""
    sq = SQUARE_M
    x0, x1, y0, y1 = -(1 + margin) * sq, (COLS + margin) * sq, -(1 + margin) * sq, (ROWS + margin) * sq
    s = np.linspace(0.0, 1.0, 25)
    xs, ys = x0 + s * (x1 - x0), y0 + s * (y1 - y0)
    pts = np.concatenate(
        [
            np.stack([xs, np.full_like(s, y0)], 1),
            np.stack([xs, np.full_like(s, y1)], 1),
            np.stack([np.full_like(s, x0), ys], 1),
            np.stack([np.full_like(s, x1), ys], 1),
        ]
    )
    return np.concatenate([pts, np.zeros((len(pts), 1))], axis=1)


def _pixel_rays(cam: _LensModel) -> np.ndarray:
    """Undistorted normalised (x, y) of every pixel centre, (H, W, 2)."""
    w, h = cam.size
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return cam.unproject(np.stack([uu.ravel(), vv.ravel()], axis=1)).reshape(h, w, 2)


def _render(cam: _LensModel, rays: np.ndarray, R: np.ndarray, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The board at pose (R, t) (p_cam = R p_board + t) as seen by `cam`, uint8 greyscale."""
    w, h = cam.size
    img = np.full((h, w), BACKGROUND)
    px = cam.project(_outline(1.0) @ R.T + t)
    u0, u1 = max(int(px[:, 0].min()) - 3, 0), min(int(px[:, 0].max()) + 4, w)
    v0, v1 = max(int(px[:, 1].min()) - 3, 0), min(int(px[:, 1].max()) + 4, h)
    xy = rays[v0:v1, u0:u1]
    # Ray (x, y, 1) hits the plane z_board = 0 at [X, Y, 1] ~ [r1 r2 t]^-1 [x, y, 1].
    Hinv = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], t]))
    a, b = xy[..., 0], xy[..., 1]
    den = Hinv[2, 0] * a + Hinv[2, 1] * b + Hinv[2, 2]
    X = (Hinv[0, 0] * a + Hinv[0, 1] * b + Hinv[0, 2]) / den
    Y = (Hinv[1, 0] * a + Hinv[1, 1] * b + Hinv[1, 2]) / den
    # The pixel's footprint on the board along X and Y (a box filter's extent).
    gXv, gXu = np.gradient(X)
    gYv, gYu = np.gradient(Y)
    wX, wY = np.abs(gXu) + np.abs(gXv), np.abs(gYu) + np.abs(gYv)
    sq = SQUARE_M
    black = 0.5 * (1.0 + _checker_factor(X, COLS, wX) * _checker_factor(Y, ROWS, wY))
    squares = _inside(X, -sq, COLS * sq, wX) * _inside(Y, -sq, ROWS * sq, wY)
    paper = _inside(X, -2 * sq, (COLS + 1) * sq, wX) * _inside(Y, -2 * sq, (ROWS + 1) * sq, wY)
    img[v0:v1, u0:u1] = BACKGROUND + paper * (WHITE - BACKGROUND) + squares * black * (BLACK - WHITE)
    noisy = cv2.GaussianBlur(img * 255.0, (0, 0), BLUR_PX) + rng.normal(0.0, NOISE_GREY, img.shape)
    return np.clip(np.round(noisy), 0, 255).astype(np.uint8)


def _board_poses(
    cam: _LensModel, n: int, rng: np.random.Generator, z_range: tuple[float, float]
) -> list[tuple[np.ndarray, np.ndarray]]:
    """n varied poses (tilted up to TILT about x and y, the board centre in turn in each cell of a 4 x 3 grid over the
    image, so that the corners cover the image) with all squares and half a square of white border inside the image,
    not seen too obliquely. Candidates are drawn and checked in batches."""
    centre = np.array([(COLS - 1) * SQUARE_M / 2, (ROWS - 1) * SQUARE_M / 2, 0.0])
    outline = _outline(0.5)
    batch = 256
    out: list[tuple[np.ndarray, np.ndarray]] = []
    for _ in range(50 * n):
        cell_u, cell_v = divmod(len(out) % 12, 3)
        rvec = rng.uniform([-TILT, -TILT, -0.5], [TILT, TILT, 0.5], (batch, 3))
        R = cal.rodrigues(rvec)
        z = rng.uniform(*z_range, batch)
        target = (np.array([cell_u, cell_v]) + rng.uniform(size=(batch, 2))) / [4, 3] * [cam.width, cam.height]
        xy = cam.unproject(target)
        t = np.stack([xy[:, 0] * z, xy[:, 1] * z, z], axis=1) - R @ centre
        p = np.einsum("kij,mj->kmi", R, outline) + t[:, None, :]
        with np.errstate(invalid="ignore"):
            inside = cam.in_image(cam.project(p.reshape(-1, 3)), margin_px=3.0).reshape(batch, -1).all(axis=1)
        facing = np.einsum("ki,ki->k", R[:, :, 2], t) / np.linalg.norm(t, axis=1) >= MIN_FACING
        ok = np.flatnonzero(inside & (p[..., 2] > 0.05).all(axis=1) & facing & np.isfinite(xy).all(axis=1))
        if len(ok):
            out.append((R[ok[0]], t[ok[0]]))
            if len(out) == n:
                return out
    raise AssertionError("could not place the boards")


@dataclass
class Scene:
    truth: _LensModel
    paths: list[Path]
    poses: list[tuple[np.ndarray, np.ndarray]]
    images: list[np.ndarray]


def _scene(cam: _LensModel, folder: Path, n: int, seed: int, z_range: tuple[float, float]) -> Scene:
    rng = np.random.default_rng(seed)
    poses = _board_poses(cam, n, rng, z_range)
    rays = _pixel_rays(cam)
    folder.mkdir(parents=True, exist_ok=True)
    paths, images = [], []
    for i, (R, t) in enumerate(poses):
        img = _render(cam, rays, R, t, rng)
        path = folder / f"board_{i:02d}.png"
        assert cv2.imwrite(str(path), img)
        paths.append(path)
        images.append(img)
    return Scene(cam, paths, poses, images)


@pytest.fixture(scope="module")
def radtan_scene(tmp_path_factory: pytest.TempPathFactory) -> Scene:
    return _scene(RADTAN_TRUTH, tmp_path_factory.mktemp("radtan"), 16, seed=1, z_range=(0.25, 0.45))


@pytest.fixture(scope="module")
def fov_scene(tmp_path_factory: pytest.TempPathFactory) -> Scene:
    return _scene(FovCamera.ardrone2_front(), tmp_path_factory.mktemp("fov"), 16, seed=2, z_range=(0.3, 0.55))


def _run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = cli.main(["vision", "calibrate", *argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _max_projection_difference(truth: _LensModel, cam: _LensModel, n: int = 40) -> float:
    """Max |cam.project - truth.project| over rays through a grid of pixels covering the whole image."""
    w, h = truth.size
    u, v = np.meshgrid(np.linspace(-0.5, w - 0.5, n), np.linspace(-0.5, h - 0.5, n))
    xy = truth.unproject(np.stack([u.ravel(), v.ravel()], axis=1))
    rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    return float(np.max(np.linalg.norm(cam.project(rays) - truth.project(rays), axis=1)))


# --- tests -----------------------------------------------------------------------------------------------------------
def test_detected_corners_follow_the_pixel_centre_convention(radtan_scene: Scene) -> None:
    board = cal.Board(COLS, ROWS, SQUARE_M)
    errors = []
    for img, (R, t) in zip(radtan_scene.images, radtan_scene.poses, strict=True):
        found = cal.detect_corners(img, board)
        assert found is not None
        truth = RADTAN_TRUTH.project(board.object_points() @ R.T + t)
        if np.linalg.norm(found - truth, axis=1).mean() > 1.0:  # detected in the opposite order (board turned)
            found = found[::-1]
        errors.append(found - truth)
    err = np.concatenate(errors)
    # A half-pixel slip between renderer and detector would show up as a 0.5 px bias in u and v.
    np.testing.assert_allclose(err.mean(axis=0), [0.0, 0.0], atol=0.02)
    assert float(np.linalg.norm(err, axis=1).max()) < 0.25


def test_radtan_calibration_recovers_the_camera(
    radtan_scene: Scene, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "calib.yaml"
    argv = [*map(str, radtan_scene.paths), "--board", f"{COLS}x{ROWS}", "--square-m", str(SQUARE_M)]
    code, stdout, stderr = _run_cli([*argv, "--out", str(out)], capsys)
    assert code == 0, stderr
    assert stdout.count(": found (54 corners)") == len(radtan_scene.paths)
    assert "RMS reprojection error" in stdout
    for p in radtan_scene.paths:  # per-image errors
        assert any(line.strip().endswith(str(p)) and line.startswith("  ") for line in stdout.splitlines())

    cam = PinholeRadTanCamera.from_euroc_yaml(out)
    truth = RADTAN_TRUTH
    assert cam.size == truth.size
    assert cam.fx == pytest.approx(truth.fx, rel=0.005)
    assert cam.fy == pytest.approx(truth.fy, rel=0.005)
    assert abs(cam.cx - truth.cx) < 1.0
    assert abs(cam.cy - truth.cy) < 1.0
    assert cam.k1 == pytest.approx(truth.k1, abs=0.01)
    assert cam.k2 == pytest.approx(truth.k2, abs=0.02)
    assert cam.p1 == pytest.approx(truth.p1, abs=5e-4)
    assert cam.p2 == pytest.approx(truth.p2, abs=5e-4)
    fields = parse_simple_yaml(out.read_text())
    rms = fields["rms_reprojection_error_px"]
    assert isinstance(rms, float) and rms < 0.3
    assert _max_projection_difference(truth, cam) < 0.5
    assert isinstance(cal.load_calibration(out), PinholeRadTanCamera)
    with pytest.raises(ValueError, match="fov_parameters"):
        cal.load_calibration(out, fov=True)


def test_written_file_has_the_euroc_layout(radtan_scene: Scene) -> None:
    board = cal.Board(COLS, ROWS, SQUARE_M)
    corners = [c for c in (cal.detect_corners(img, board) for img in radtan_scene.images[:6]) if c is not None]
    result = cal.calibrate_radtan(corners, board, RADTAN_TRUTH.size)
    text = cal.format_calibration(result, n_images=6, board=board)
    assert text.startswith("%YAML:1.0\n")
    f = parse_simple_yaml(text)
    assert f["sensor_type"] == "camera"
    assert f["camera_model"] == "pinhole"
    assert f["distortion_model"] == "radial-tangential"
    assert f["resolution"] == [640, 480]
    assert isinstance(f["intrinsics"], list) and len(f["intrinsics"]) == 4
    assert isinstance(f["distortion_coefficients"], list) and len(f["distortion_coefficients"]) == 4
    T_BS = f["T_BS"]
    assert isinstance(T_BS, dict) and T_BS["rows"] == 4 and T_BS["cols"] == 4
    assert isinstance(T_BS["data"], list)
    np.testing.assert_array_equal(np.array(T_BS["data"], dtype=float).reshape(4, 4), np.eye(4))
    comment = f["comment"]
    assert isinstance(comment, str) and "RMS" in comment and "20" in comment  # the date (ISO, UTC)
    assert f"RMS reprojection error: {result.rms_px:.4f} px" in text


def test_fov_calibration_recovers_the_ardrone2_front_camera(
    fov_scene: Scene, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "calib.yaml"
    argv = [*map(str, fov_scene.paths), "--board", f"{COLS}x{ROWS}", "--square-m", str(SQUARE_M), "--out", str(out)]
    code, stdout, stderr = _run_cli([*argv, "--model", "fov", "--show-residuals"], capsys)
    assert code == 0, stderr
    assert "FOV (PTAM ATAN): RMS reprojection error" in stdout
    assert "mean residual (du, dv)" in stdout  # --show-residuals

    truth = FovCamera.ardrone2_front()
    cam = cal.load_calibration(out, fov=True)
    assert isinstance(cam, FovCamera)
    assert cam.size == truth.size
    block = parse_simple_yaml(out.read_text())["fov_parameters"]
    assert isinstance(block, dict)
    rms = block["rms_reprojection_error_px"]
    assert isinstance(rms, float) and rms < 0.3
    norm = np.array(block["normalised"], dtype=float)
    np.testing.assert_allclose(norm[:4], ARDRONE2_FRONT_NORMALISED[:4], atol=0.004)
    assert norm[4] == pytest.approx(ARDRONE2_FRONT_NORMALISED[4], abs=0.01)
    assert _max_projection_difference(truth, cam) < 1.0
    # The pinhole radtan entries are still there, for tools that read EuRoC files.
    assert isinstance(cal.load_calibration(out), PinholeRadTanCamera)


def test_fov_normalised_parameters_invert_from_normalised() -> None:
    cam = FovCamera.ardrone2_front()
    np.testing.assert_allclose(cal.fov_normalised(cam), ARDRONE2_FRONT_NORMALISED, atol=1e-12)


def test_no_boards_found_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    paths = []
    for i in range(3):
        p = tmp_path / f"blank_{i}.png"
        cv2.imwrite(str(p), np.full((120, 160), 128 + 20 * i, np.uint8))
        paths.append(str(p))
    code, stdout, stderr = _run_cli([*paths, "--board", "9x6", "--square-m", "0.025", "--out", "x.yaml"], capsys)
    assert code != 0
    assert stdout.count(": not found") == 3
    assert "only 0 boards found" in stderr and "inner corners" in stderr
    assert not (tmp_path / "x.yaml").exists()


def test_wrong_board_size_finds_nothing(
    radtan_scene: Scene, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    paths = [str(radtan_scene.paths[0])]  # findChessboardCorners is slow when the pattern does not match
    out = tmp_path / "x.yaml"
    code, _, stderr = _run_cli([*paths, "--board", "10x7", "--square-m", "0.025", "--out", str(out)], capsys)
    assert code != 0 and "only 0 boards found" in stderr and "--board 10x7" in stderr
    assert not out.exists()


@pytest.mark.parametrize("board", ["9", "9x", "axb", "1x6", "9x6x2"])
def test_bad_board_argument(board: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((10, 10), np.uint8))
    code, _, stderr = _run_cli([str(img), "--board", board, "--square-m", "0.025", "--out", "x.yaml"], capsys)
    assert code != 0 and "--board" in stderr


def test_too_few_boards_images_of_different_sizes_and_no_images(radtan_scene: Scene, tmp_path: Path) -> None:
    err = io.StringIO()
    paths = [str(p) for p in radtan_scene.paths[:2]]
    out = tmp_path / "x.yaml"
    assert cal.run(paths, "9x6", 0.025, out, stdout=io.StringIO(), stderr=err) != 0
    assert "only 2 boards found, need at least 4" in err.getvalue()

    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((240, 320), np.uint8))
    err = io.StringIO()
    assert cal.run([*paths, str(small)], "9x6", 0.025, out, stdout=io.StringIO(), stderr=err) != 0
    assert "320x240" in err.getvalue() and "640x480" in err.getvalue()

    err = io.StringIO()
    assert cal.run([], "9x6", 0.025, out, stdout=io.StringIO(), stderr=err) != 0
    assert "no images" in err.getvalue()

    err = io.StringIO()
    assert cal.run([str(tmp_path / "missing.png")], "9x6", 0.025, out, stdout=io.StringIO(), stderr=err) != 0
    assert "no such file" in err.getvalue()
    assert not out.exists()
