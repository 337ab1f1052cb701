"""Front-camera renderer of the simulator: a `Scene` of textured rectangles seen through the real AR.Drone 2 lens.

Called by the simulator's camera loop (one thread): `Renderer(scene, FovCamera.ardrone2_front())` once, then
`render(T_world_cam, motion=..., noise_sigma=..., rng=...)` per frame -> 640 x 360 uint8 grey. Not thread-safe
(one renderer per thread).

How it draws (directly in distorted image space, no intermediate pinhole image; OpenCV does the per-pixel work):

- Every pixel's undistorted normalised ray (X, Y) comes from `FovCamera.unproject`, precomputed once.
- For a face (plane) in camera coordinates with origin o and axes u, v, B = [u v o] maps (s, t, 1) [m on the face]
  to a camera point, and B^-1 (X, Y, 1) = (s/z, t/z, 1/z): the inverse depth w = 1/z and (a w, b w), texel
  coordinates times w, are *linear* in (X, Y). Per pixel: three `cv2.addWeighted` of the precomputed ray arrays and
  two `cv2.divide` give exact, perspective-correct texel coordinates through the real lens (a dot at a known 3D
  point renders within 0.01 px of `FovCamera.project`). (A bilinearly interpolated coarse map was tried first: it
  is off by up to 1 px near the horizon of far planes and opened cracks between faces.)
- Textures: power-of-two tiles, tiled by masking the fixed-point texel coordinates (`cv2.convertMaps` -> int16
  pairs, one uint32 AND with (size - 1)), sampled bilinearly by `cv2.remap` from a tile padded with its own first
  row and column, so every lookup takes OpenCV's in-range fast path.
- Anti-aliasing: anisotropic mip levels ("rip-map": width and height halved separately with the [1 3 3 1]/8 filter,
  which keeps texel centres aligned) chosen from the texel footprint of one *distorted* pixel along each texture
  axis. The footprint is the exact Jacobian (homography x lens), Gauss-reduced to the shortest lattice basis (an
  oblique floor seen off-centre samples a sheared lattice), evaluated on a 32 px grid; each tile takes the largest
  level over its extent, tiles of equal level merge into rectangles, and a face whose footprint varies by less than
  half an octave gets a single level. Far and oblique surfaces and the compressed lens periphery are pre-filtered
  instead of aliasing into fake FAST corners; oblique floors stay sharp across their compressed direction.
- Occlusion: a float32 inverse-depth z-buffer. A pixel is written when its inverse depth beats the buffer's and its
  texel coordinates are inside the face (`cv2.inRange`). The depth test runs first and texture work is trimmed to
  the bounding rectangle of what passed; faces are drawn near-to-far only so hidden parts skip their texture lookup
  (the result does not depend on the order: tested).
- Near clipping: pixels whose ray meets the plane behind the camera have w <= 0 and fail the depth test; the
  face's polygon is clipped at `near_m` (vectorised Sutherland-Hodgman) only to bound it: its edges are sampled,
  projected through the lens (straight edges project to curves) and the outline clipped to the image.
- Lighting: each face's tile is multiplied by its shade factor (ambient + directional, `Scene`) before mip-mapping.
- Motion blur: the average of N sub-frame renders at poses interpolated (lerp + slerp) along the exposure. N comes
  from the largest image motion of scene points (depths from the z-buffer of the render at the frame pose) between
  the exposure's start and end poses: one sub-frame per `blur_step_px`, odd, capped at `max_subframes`, so a
  hovering frame costs one render. Sub-frames reuse the frame pose's mip levels, one rectangle per face.
- Optics and sensor: a Gaussian point-spread function (`optics_blur_sigma_px`), then Gaussian noise of sigma grey
  levels: a random crop (offset drawn from the caller's `rng`) of a bank of normal noise (2H x 2W, generated once
  from `noise_bank_seed`, scaled and rounded per sigma): deterministic for a seed, ~0.1 ms instead of ~3 ms for
  fresh samples; consecutive frames get different, not independent, noise fields.

Limits: faces thinner than about a pixel are point-sampled (no geometric anti-aliasing of polygon edges): paint
thin markings into textures. Mip levels change in steps (no trilinear blend), which can leave a faint seam where
a level changes across a strongly striped texture.

Pixel convention as in `services.vision.camera`: integer pixel coordinates are pixel centres.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from services.sim import textures
from services.sim.scene import Face, Scene
from services.vision.camera import FovCamera

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]

# Texel coordinates must stay inside int16 after cv2.convertMaps: faces spanning more texels are split.
_MAX_FACE_TEXELS = 30000
_SENTINEL = -1.0e9  # texel coordinate given to level-grid points whose ray does not meet the plane in front
_MIN_INV_DEPTH = 1.0e-6  # [1/m] level-grid points farther than 1000 km count as "at the horizon"
_EDGE_SAMPLES = 12  # points per polygon edge when bounding its (curved) image
# A face whose footprint varies by less than this [octaves] over its visible part gets one mip level (its largest).
_SINGLE_LEVEL_SPREAD = 0.5
# Textures whose grey levels vary less than this (std, after contrast/brightness/shade) are drawn at one mip level
# per face: their detail is too faint to matter, and each extra level rectangle costs time.
_SMOOTH_TEXTURE_STD = 8.0
_MAX_ROW_SEGMENTS = 3  # per level-grid row of a face, at most this many mip-level runs (each costs ~15 cv2 calls)


@dataclass(frozen=True)
class RenderConfig:
    """Renderer tunables (units in the names)."""

    level_grid_px: int = 32  # mip levels are chosen per tile of this size (footprints evaluated at tile centres)
    near_m: float = 0.05  # [m] near clipping distance (bounding boxes only)
    mip_bias: float = 0.0  # added to log2(texels per pixel) before rounding to a mip level (+: blurrier)
    optics_blur_sigma_px: float = 0.6  # [px] Gaussian PSF of lens + sensor (0: none)
    noise_sigma: float = 2.0  # [grey levels] default sensor noise
    blur_step_px: float = 2.0  # [px] motion blur: one sub-frame per this much image motion
    max_subframes: int = 5  # cap on sub-frames per exposure (odd; each costs about one render)
    noise_bank_seed: int = 0x5EED

    def __post_init__(self) -> None:
        if not 8 <= self.level_grid_px <= 128:
            raise ValueError(f"level_grid_px = {self.level_grid_px} px must be in [8, 128]")
        if not self.near_m > 0:
            raise ValueError(f"near_m = {self.near_m} m must be > 0")
        if self.optics_blur_sigma_px < 0 or self.noise_sigma < 0:
            raise ValueError("optics_blur_sigma_px and noise_sigma must be >= 0")
        if not self.blur_step_px > 0 or self.max_subframes < 1:
            raise ValueError("blur_step_px must be > 0 px and max_subframes >= 1")


@dataclass
class RenderStats:
    """What the last `render` did (for benchmarks and tests)."""

    subframes: int = 0
    faces_drawn: int = 0
    bands: int = 0
    motion_px: float = 0.0
    ms: float = 0.0


@dataclass(frozen=True)
class RenderLayers:
    image: Image  # HxW uint8, no optics blur, no noise
    inverse_depth: npt.NDArray[np.float32]  # HxW [1/m] along the optical axis (1/z); 0 where nothing is seen


@dataclass
class _Level:
    tile: Image  # (h + 1, w + 1): the periodic tile plus a copy of its first row and column (wrap-around texels)
    wrap32: np.uint32  # bit masks (width - 1) | (height - 1) << 16 for an (x, y) int16 pair read as uint32
    scale: tuple[float, float]  # level texels per level-0 texel, (x, y)
    scale2: npt.NDArray[np.float32]  # the same as an array, for broadcasting over (x, y) maps


@dataclass
class _FaceData:
    name: str
    origin: FloatArray  # world [m]
    u: FloatArray
    v: FloatArray
    size_m: tuple[float, float]
    two_sided: bool
    texel_per_m: tuple[float, float]
    texel_offset: tuple[float, float]  # level-0 texels at the face origin
    extent: tuple[float, float]  # level-0 texels across the face (u, v)
    ripmap: RipMap


def _mip_down(tile: npt.NDArray[np.float32], axis: int) -> npt.NDArray[np.float32]:
    """Halve one axis of a periodic tile with the [1 3 3 1]/8 filter (output texel i centred between 2i, 2i+1)."""
    a = np.moveaxis(tile, axis, 0)
    even, odd = a[0::2], a[1::2]
    out = (np.roll(odd, 1, axis=0) + 3.0 * even + 3.0 * odd + np.roll(even, -1, axis=0)) / 8.0
    return np.ascontiguousarray(np.moveaxis(out, 0, axis))


class RipMap:
    """Anisotropic mip levels ("rip-map") of a power-of-two periodic tile: level (lx, ly) has the width halved lx
    times and the height ly times with the [1 3 3 1]/8 filter. Built lazily, each from its neighbour."""

    def __init__(self, tile: Image):
        h, w = tile.shape
        self.shape0 = (h, w)
        self.n_x = int(math.log2(w)) + 1  # levels along x: widths w, w/2, ..., 1
        self.n_y = int(math.log2(h)) + 1
        self.smooth = float(tile.std()) < _SMOOTH_TEXTURE_STD
        self._float: dict[tuple[int, int], npt.NDArray[np.float32]] = {(0, 0): tile.astype(np.float32)}
        self._levels: dict[tuple[int, int], _Level] = {}

    def _tile_f(self, lx: int, ly: int) -> npt.NDArray[np.float32]:
        key = (lx, ly)
        if key not in self._float:
            if lx > 0:
                self._float[key] = _mip_down(self._tile_f(lx - 1, ly), 1)
            else:
                self._float[key] = _mip_down(self._tile_f(lx, ly - 1), 0)
        return self._float[key]

    def level(self, lx: int, ly: int) -> _Level:
        lx = min(max(lx, 0), self.n_x - 1)
        ly = min(max(ly, 0), self.n_y - 1)
        key = (lx, ly)
        lev = self._levels.get(key)
        if lev is None:
            cur = self._tile_f(lx, ly)
            h, w = cur.shape
            t8 = np.pad(np.clip(np.rint(cur), 0, 255).astype(np.uint8), ((0, 1), (0, 1)), mode="wrap")
            scale = (w / self.shape0[1], h / self.shape0[0])
            lev = _Level(t8, np.uint32((w - 1) | ((h - 1) << 16)), scale, np.array(scale, np.float32))
            self._levels[key] = lev
        return lev


def _adjusted_tile(tile: Image, contrast: float, brightness: float, shade: float) -> Image:
    t = tile.astype(np.float32)
    mean = float(t.mean())
    t = (mean + contrast * (t - mean) + brightness) * shade
    return np.clip(np.rint(t), 0, 255).astype(np.uint8)


def _rodrigues(rotvec: FloatArray) -> FloatArray:
    theta = float(np.linalg.norm(rotvec))
    if theta < 1e-12:
        return np.eye(3)
    k = rotvec / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    R: FloatArray = np.eye(3) + math.sin(theta) * kx + (1.0 - math.cos(theta)) * (kx @ kx)
    return R


def _log_rotation(R: FloatArray) -> FloatArray:
    c = max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))
    theta = math.acos(c)
    if theta < 1e-9:
        return np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    if math.pi - theta < 1e-6:
        # Near pi: axis from the symmetric part.
        axis = np.sqrt(np.maximum((np.diag(R) + 1.0) / 2.0, 0.0))
        i = int(np.argmax(axis))
        axis[(i + 1) % 3] *= 1.0 if R[i, (i + 1) % 3] + R[(i + 1) % 3, i] >= 0 else -1.0
        axis[(i + 2) % 3] *= 1.0 if R[i, (i + 2) % 3] + R[(i + 2) % 3, i] >= 0 else -1.0
        rotvec: FloatArray = axis / np.linalg.norm(axis) * theta
        return rotvec
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return w * theta / (2.0 * math.sin(theta))


def interpolate_pose(T_a: FloatArray, T_b: FloatArray, t: float) -> FloatArray:
    """Pose at fraction t from T_a to T_b: translation linear, rotation along the geodesic (slerp)."""
    R_a, R_b = T_a[:3, :3], T_b[:3, :3]
    R = R_a @ _rodrigues(t * _log_rotation(R_a.T @ R_b))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = (1.0 - t) * T_a[:3, 3] + t * T_b[:3, 3]
    return T


def _check_pose(T: npt.ArrayLike, what: str) -> FloatArray:
    arr = np.asarray(T, dtype=np.float64)
    if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be a finite 4x4 matrix, got shape {arr.shape}")
    R = arr[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise ValueError(f"{what}: the rotation part is not a rotation matrix")
    return arr


class Renderer:
    """Renders `scene` as seen by `camera` (a `FovCamera`; width/height must match the camera's)."""

    def __init__(
        self,
        scene: Scene,
        camera: FovCamera,
        width: int = 640,
        height: int = 360,
        config: RenderConfig | None = None,
    ):
        if (width, height) != (camera.width, camera.height):
            raise ValueError(f"renderer size {width}x{height} differs from the camera's {camera.width}x{camera.height}")
        self.scene = scene
        self.camera = camera
        self.width, self.height = width, height
        self.config = config or RenderConfig()
        self.stats = RenderStats()
        self._rng = np.random.default_rng(0)
        # Full-resolution normalised rays of every pixel centre.
        X, Y = camera.normalised_grid(np.arange(width), np.arange(height))
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
            raise ValueError("the camera model cannot unproject every pixel")
        self._X = X.astype(np.float32)
        self._Y = Y.astype(np.float32)
        self._faces = self._prepare_faces(scene.faces)
        self._origins = np.array([f.origin for f in self._faces]).reshape(-1, 3)
        self._us = np.array([f.u for f in self._faces]).reshape(-1, 3)
        self._vs = np.array([f.v for f in self._faces]).reshape(-1, 3)
        self._sizes = np.array([f.size_m for f in self._faces]).reshape(-1, 2)
        self._two_sided = np.array([f.two_sided for f in self._faces], dtype=bool)
        self._kx = np.array([f.texel_per_m[0] for f in self._faces])
        self._ky = np.array([f.texel_per_m[1] for f in self._faces])
        self._ax = np.array([f.texel_offset[0] for f in self._faces])
        self._by = np.array([f.texel_offset[1] for f in self._faces])
        self._A = np.array([f.extent[0] for f in self._faces])
        self._B = np.array([f.extent[1] for f in self._faces])
        self._n_levels_x = np.array([f.ripmap.n_x for f in self._faces], dtype=np.int64)
        self._n_levels_y = np.array([f.ripmap.n_y for f in self._faces], dtype=np.int64)
        self._smooth = np.array([f.ripmap.smooth for f in self._faces], dtype=bool)
        # Level grid: tile centres every L pixels from 0 (tile r covers [L r - L/2, L r + L/2)), rays and the lens
        # Jacobian d(X, Y)/d(u, v) there (central differences of half a pixel).
        L = self.config.level_grid_px
        lu = np.arange(0.0, width + L, L)
        lv = np.arange(0.0, height + L, L)
        lgx, lgy = camera.normalised_grid(lu, lv)
        if not (np.all(np.isfinite(lgx)) and np.all(np.isfinite(lgy))):
            raise ValueError("the camera model cannot unproject the level grid")
        self._level_shape = lgx.shape
        self._G3_level = np.stack([lgx.ravel(), lgy.ravel(), np.ones(lgx.size)])
        xr, yr = camera.normalised_grid(lu + 0.5, lv)
        xl, yl = camera.normalised_grid(lu - 0.5, lv)
        xd, yd = camera.normalised_grid(lu, lv + 0.5)
        xu_, yu_ = camera.normalised_grid(lu, lv - 0.5)
        self._lens_jac = np.stack([(xr - xl).ravel(), (xd - xu_).ravel(), (yr - yl).ravel(), (yd - yu_).ravel()])
        bank_rng = np.random.default_rng(self.config.noise_bank_seed)
        self._noise_bank = bank_rng.standard_normal((2 * height, 2 * width), dtype=np.float32)
        self._noise_cache: tuple[float, Image, Image] | None = None
        self._last_levels: dict[int, list[tuple[int, int, int, int, int, int]]] = {}

    # --- preparation ----------------------------------------------------------------------------------------------

    def _prepare_faces(self, faces: Sequence[Face]) -> list[_FaceData]:
        pyramids: dict[tuple[str, float, float, float], RipMap] = {}
        out: list[_FaceData] = []
        for face in faces:
            spec = face.texture
            if spec.name.startswith("file:"):
                tile, _ = textures.load_texture_file(spec.name[5:])
            else:
                tile = textures.get_texture(spec.name)
            key = (spec.name, spec.contrast, spec.brightness, round(face.shade, 4))
            if key not in pyramids:
                pyramids[key] = RipMap(_adjusted_tile(tile, spec.contrast, spec.brightness, face.shade))
            ripmap = pyramids[key]
            ph, pw = tile.shape
            w, h = face.size_m
            rw, rh = spec.repeat_m if spec.repeat_m is not None else (w, h)
            kx, ky = pw / rw, ph / rh
            ox = (spec.offset_m[0] * kx) % pw
            oy = (spec.offset_m[1] * ky) % ph
            # Split faces whose texel span would overflow int16 fixed-point coordinates.
            nu = max(1, math.ceil(w * kx / _MAX_FACE_TEXELS))
            nv = max(1, math.ceil(h * ky / _MAX_FACE_TEXELS))
            o, u, v = (np.asarray(a, dtype=np.float64) for a in (face.origin_m, face.u_axis, face.v_axis))
            for i in range(nu):
                for j in range(nv):
                    s0, t0 = w * i / nu, h * j / nv
                    out.append(
                        _FaceData(
                            name=face.name if nu * nv == 1 else f"{face.name}[{i},{j}]",
                            origin=o + s0 * u + t0 * v,
                            u=u,
                            v=v,
                            size_m=(w / nu, h / nv),
                            two_sided=face.two_sided,
                            texel_per_m=(kx, ky),
                            texel_offset=((ox + s0 * kx) % pw, (oy + t0 * ky) % ph),
                            extent=(w / nu * kx, h / nv * ky),
                            ripmap=ripmap,
                        )
                    )
        return out

    # --- public API -----------------------------------------------------------------------------------------------

    def render(
        self,
        T_world_cam: npt.ArrayLike,
        *,
        motion: tuple[npt.ArrayLike, npt.ArrayLike] | Sequence[npt.ArrayLike] | None = None,
        noise_sigma: float | None = None,
        rng: np.random.Generator | None = None,
    ) -> Image:
        """One camera frame, HxW uint8 grey.

        T_world_cam: the camera pose at mid-exposure (maps camera coordinates to world). motion: None (a still
        exposure), (T_world_cam_start, T_world_cam_end) of the exposure (sub-frames interpolated between them,
        their number adapted to the image motion), or a list of 3+ sub-frame poses to average exactly.
        noise_sigma [grey levels]: default `config.noise_sigma`. rng: draws the noise (default: the renderer's own
        generator, seeded 0 at construction).
        """
        t0 = time.perf_counter()
        T_mid = _check_pose(T_world_cam, "T_world_cam")
        rng = self._rng if rng is None else rng
        sigma = self.config.noise_sigma if noise_sigma is None else float(noise_sigma)
        if sigma < 0:
            raise ValueError(f"noise_sigma = {sigma} grey levels must be >= 0")
        stats = RenderStats(subframes=1)
        acc: npt.NDArray[np.float32] | None = None
        if motion is not None and len(motion) != 2:
            # Exact sub-frame poses.
            poses = [_check_pose(p, f"motion[{i}]") for i, p in enumerate(motion)]
            if not poses:
                raise ValueError("motion: an empty list of sub-frame poses")
            acc = np.zeros((self.height, self.width), np.float32)
            for p in poses:
                img = self._draw(p, stats).image
                acc += img
            acc *= 1.0 / len(poses)
            stats.subframes = len(poses)
        else:
            mid = self._draw(T_mid, stats)
            img = mid.image
            if motion is not None:
                T_start = _check_pose(motion[0], "motion start")
                T_end = _check_pose(motion[1], "motion end")
                stats.motion_px = self._motion_px(T_mid, mid.inverse_depth, T_start, T_end)
                n = self._subframe_count(stats.motion_px)
                if n > 1:
                    stats.subframes = n
                    acc = np.zeros((self.height, self.width), np.float32)
                    levels = dict(self._last_levels)
                    margin = math.ceil(stats.motion_px) + 2
                    for k in range(n):
                        # The middle sub-frame (n is odd) is the render at the frame pose; the others reuse its
                        # mip levels.
                        if 2 * k + 1 == n:
                            sub = img
                        else:
                            T_k = interpolate_pose(T_start, T_end, (k + 0.5) / n)
                            sub = self._draw(T_k, stats, (levels, margin)).image
                        acc += sub
                    acc *= 1.0 / n

        out = self._finish(img, acc, sigma, rng)
        stats.ms = (time.perf_counter() - t0) * 1e3
        self.stats = stats
        return out

    def render_layers(self, T_world_cam: npt.ArrayLike) -> RenderLayers:
        """The clean render at one pose (no motion blur, optics blur or noise) and its inverse-depth buffer."""
        stats = RenderStats(subframes=1)
        layers = self._draw(_check_pose(T_world_cam, "T_world_cam"), stats)
        self.stats = stats
        return layers

    # --- internals ------------------------------------------------------------------------------------------------

    def _finish(self, img: Image, acc: npt.NDArray[np.float32] | None, sigma: float, rng: np.random.Generator) -> Image:
        psf = self.config.optics_blur_sigma_px
        if acc is not None:
            f = cv2.GaussianBlur(acc, (0, 0), psf) if psf > 0 else acc
            out = cv2.convertScaleAbs(f)  # rounds and saturates; the average of renders is >= 0
        else:
            out = cv2.GaussianBlur(img, (0, 0), psf) if psf > 0 else img
        if sigma > 0:
            oy = int(rng.integers(0, self.height + 1))
            ox = int(rng.integers(0, self.width + 1))
            up, down = self._noise(sigma)
            crop = (slice(oy, oy + self.height), slice(ox, ox + self.width))
            # saturate(out + n) as two saturating uint8 passes (n >= 0: + n; n < 0: - |n|; |n| capped at 255, which
            # saturates alike): the same bytes as cv2.add(out, n_int16, dtype=CV_8U), several times faster.
            out = cv2.subtract(cv2.add(out, up[crop]), down[crop])
        return np.asarray(out, dtype=np.uint8)

    def _noise(self, sigma: float) -> tuple[Image, Image]:
        """The noise bank scaled to sigma grey levels and rounded to integers n, as (max(n, 0), max(-n, 0)) capped at
        255 (uint8; cached for the last sigma)."""
        if self._noise_cache is None or self._noise_cache[0] != sigma:
            n = np.rint(self._noise_bank * sigma).astype(np.int16)
            up = np.clip(n, 0, 255).astype(np.uint8)
            down = np.clip(-n.astype(np.int32), 0, 255).astype(np.uint8)
            self._noise_cache = (sigma, up, down)
        return self._noise_cache[1], self._noise_cache[2]

    def _subframe_count(self, motion_px: float) -> int:
        n = max(1, math.ceil(motion_px / self.config.blur_step_px))
        if n % 2 == 0:
            n += 1
        cap = self.config.max_subframes if self.config.max_subframes % 2 == 1 else self.config.max_subframes - 1
        return max(1, min(n, cap))

    def _motion_px(
        self, T_mid: FloatArray, inv_depth: npt.NDArray[np.float32], T_start: FloatArray, T_end: FloatArray
    ) -> float:
        """Largest image displacement of scene points (sampled on a grid) between the exposure's two poses."""
        step = 40
        us = np.arange(step // 2, self.width, step)
        vs = np.arange(step // 2, self.height, step)
        uu, vv = np.meshgrid(us, vs)
        iz = inv_depth[vv, uu].astype(np.float64).ravel()
        z = np.where(iz > 0, 1.0 / np.maximum(iz, 1e-12), 1.0e3)  # background: far away (rotation only)
        X = self._X[vv, uu].astype(np.float64).ravel()
        Y = self._Y[vv, uu].astype(np.float64).ravel()
        p_cam = np.stack([X * z, Y * z, z], axis=1)
        p_world = p_cam @ T_mid[:3, :3].T + T_mid[:3, 3]
        uv = []
        for T in (T_start, T_end):
            R_cw = T[:3, :3].T
            p = (p_world - T[:3, 3]) @ R_cw.T
            uv.append(self.camera.project(p))
        d = np.hypot(*(uv[1] - uv[0]).T)
        d = d[np.isfinite(d)]
        return float(d.max()) if d.size else 0.0

    def _draw(
        self,
        T_world_cam: FloatArray,
        stats: RenderStats,
        reuse: tuple[dict[int, list[tuple[int, int, int, int, int, int]]], int] | None = None,
    ) -> RenderLayers:
        """Render one pose. With `reuse` = (the level rectangles of a full render nearby, as kept in
        `self._last_levels`, and a margin [px] covering the image motion since), a sub-frame of a motion-blurred
        exposure skips choosing mip levels: each face reuses its rectangles, grown by the margin and clipped to its
        new bounding box (overlaps are drawn once: the depth test rejects a face's own equal depth)."""
        H, W = self.height, self.width
        img = np.full((H, W), round(self.scene.background), np.uint8)
        zbuf = np.zeros((H, W), np.float32)
        if not self._faces:
            return RenderLayers(img, zbuf)
        R_cw = T_world_cam[:3, :3].T
        t_wc = T_world_cam[:3, 3]
        o_c = (self._origins - t_wc) @ R_cw.T
        u_c = self._us @ R_cw.T
        v_c = self._vs @ R_cw.T
        delta = np.einsum("ij,ij->i", np.cross(v_c, u_c), o_c)  # plane n . X = delta; camera in front iff < 0
        w = self._sizes[:, 0:1]
        h = self._sizes[:, 1:2]
        corners = np.stack([o_c, o_c + w * u_c, o_c + w * u_c + h * v_c, o_c + h * v_c], axis=1)  # (F, 4, 3)
        facing = np.where(self._two_sided, np.abs(delta) > 1e-9, delta < -1e-9)
        ahead = corners[:, :, 2].max(axis=1) > self.config.near_m
        cand = np.nonzero(facing & ahead)[0]
        if cand.size == 0:
            return RenderLayers(img, zbuf)
        bbox, area_px, ok = self._bboxes(corners[cand])
        cand, bbox, area_px = cand[ok], bbox[ok], area_px[ok]
        if cand.size == 0:
            return RenderLayers(img, zbuf)
        # Texel homographies M (F, 3, 3): M (X, Y, 1) = (a/z, b/z, 1/z), level-0 texels (a, b).
        Binv = np.linalg.inv(np.stack([u_c[cand], v_c[cand], o_c[cand]], axis=2))
        M = np.empty_like(Binv)
        M[:, 0] = self._kx[cand, None] * Binv[:, 0] + self._ax[cand, None] * Binv[:, 2]
        M[:, 1] = self._ky[cand, None] * Binv[:, 1] + self._by[cand, None] * Binv[:, 2]
        M[:, 2] = Binv[:, 2]
        if reuse is not None:
            level_lines = self._reuse_levels(cand, bbox, area_px, *reuse)
        else:
            level_lines = self._choose_levels(cand, M, bbox, area_px)
            self._last_levels = {int(f): rects for f, rects in zip(cand, level_lines, strict=True)}
        # Near to far (by the inverse depth of each face's plane at its box centre): hidden parts then fail the
        # depth test before their texture lookup. Correctness does not depend on this order.
        cu = np.clip((bbox[:, 0] + bbox[:, 1]) // 2, 0, self.width - 1)
        cv = np.clip((bbox[:, 2] + bbox[:, 3]) // 2, 0, self.height - 1)
        inv_z_centre = M[:, 2, 0] * self._X[cv, cu] + M[:, 2, 1] * self._Y[cv, cu] + M[:, 2, 2]
        for k in np.argsort(-inv_z_centre):
            self._draw_face(self._faces[cand[k]], M[k], level_lines[k], img, zbuf, stats)
        return RenderLayers(img, zbuf)

    def _reuse_levels(
        self,
        cand: npt.NDArray[np.intp],
        bbox: npt.NDArray[np.int64],
        area_px: FloatArray,
        previous: dict[int, list[tuple[int, int, int, int, int, int]]],
        margin: int,
    ) -> list[list[tuple[int, int, int, int, int, int]]]:
        out: list[list[tuple[int, int, int, int, int, int]]] = []
        bias = 0.5 + self.config.mip_bias
        for k, f in enumerate(cand):
            x0, x1, y0, y1 = (int(v) for v in bbox[k])
            old = previous.get(int(f))
            if old is None:  # not visible at the reference pose: an isotropic level from its area
                rho = math.sqrt(self._A[f] * self._B[f] / max(float(area_px[k]), 1e-9))
                raw = math.floor(math.log2(max(rho, 1e-12)) + bias)
                lx = int(min(max(raw, 0), self._n_levels_x[f] - 1))
                ly = int(min(max(raw, 0), self._n_levels_y[f] - 1))
                out.append([(x0, x1, y0, y1, lx, ly)])
            elif len(old) == 1:
                out.append([(x0, x1, y0, y1, old[0][4], old[0][5])])
            else:
                grown = []
                for rx0, rx1, ry0, ry1, lx, ly in old:
                    gx0, gx1 = max(x0, rx0 - margin), min(x1, rx1 + margin)
                    gy0, gy1 = max(y0, ry0 - margin), min(y1, ry1 + margin)
                    if gx0 < gx1 and gy0 < gy1:
                        grown.append((gx0, gx1, gy0, gy1, lx, ly))
                out.append(grown)
        return out

    def _choose_levels(
        self, cand: npt.NDArray[np.intp], M: FloatArray, bbox: npt.NDArray[np.int64], area_px: FloatArray
    ) -> list[list[tuple[int, int, int, int, int, int]]]:
        # Texel coordinates on the level grid, all faces at once: mip levels.
        q = M @ self._G3_level  # (F, 3, N)
        qw = q[:, 2]
        valid = qw > _MIN_INV_DEPTH
        safe = np.where(valid, qw, 1.0)
        lshape = (cand.size, *self._level_shape)
        la = np.where(valid, q[:, 0] / safe, _SENTINEL).reshape(lshape)
        lb = np.where(valid, q[:, 1] / safe, _SENTINEL).reshape(lshape)
        # Exact footprint: d(a, b)/d(X, Y) of the homography times the lens Jacobian d(X, Y)/d(u, v).
        Xu, Xv, Yu, Yv = self._lens_jac
        inv_w = 1.0 / safe
        jac = []
        for row, coord in ((0, q[:, 0] * inv_w), (1, q[:, 1] * inv_w)):
            d_dX = (M[:, row, 0, None] - coord * M[:, 2, 0, None]) * inv_w
            d_dY = (M[:, row, 1, None] - coord * M[:, 2, 1, None]) * inv_w
            jac.append((d_dX * Xu + d_dY * Yu).reshape(lshape))  # d/du
            jac.append((d_dX * Xv + d_dY * Yv).reshape(lshape))  # d/dv
        return self._level_lines(cand, la, lb, valid.reshape(lshape), jac, bbox, area_px)

    def _bboxes(self, corners: FloatArray) -> tuple[npt.NDArray[np.int64], FloatArray, npt.NDArray[np.bool_]]:
        """Pixel bounding boxes [x0, x1, y0, y1) and image areas [px] of face polygons (F, 4, 3) clipped at the
        near plane (Sutherland-Hodgman, vectorised: each edge contributes its start if in front and its crossing
        if it crosses), edges sampled and projected through the lens. Returns (bbox, area, ok)."""
        near = self.config.near_m
        F = corners.shape[0]
        a = corners
        b = np.roll(corners, -1, axis=1)
        a_in = a[:, :, 2] >= near
        b_in = b[:, :, 2] >= near
        dz = b[:, :, 2] - a[:, :, 2]
        t = np.where(a_in != b_in, (near - a[:, :, 2]) / np.where(dz == 0, 1.0, dz), 0.0)
        cross = a + t[:, :, None] * (b - a)
        slots = np.stack([a, cross], axis=2).reshape(F, 8, 3)
        slot_ok = np.stack([a_in, a_in != b_in], axis=2).reshape(F, 8)
        order = np.argsort(~slot_ok, axis=1, kind="stable")
        verts = np.take_along_axis(slots, order[:, :, None], axis=1)
        n_verts = slot_ok.sum(axis=1)
        j = np.arange(8)
        nxt = np.where(j[None, :] + 1 < n_verts[:, None], j[None, :] + 1, 0)
        verts_next = np.take_along_axis(verts, nxt[:, :, None], axis=1)
        ts = np.arange(_EDGE_SAMPLES) / _EDGE_SAMPLES
        pts = verts[:, :, None, :] + ts[None, None, :, None] * (verts_next - verts)[:, :, None, :]  # (F, 8, K, 3)
        used = (j[None, :] < n_verts[:, None])[:, :, None] & np.ones(_EDGE_SAMPLES, bool)
        z = np.where(used, pts[..., 2], 1.0)
        xy = pts[..., :2] / z[..., None]
        uv = self.camera.project_normalised(xy.reshape(-1, 2)).reshape(F, 8 * _EDGE_SAMPLES, 2)
        used = used.reshape(F, -1)
        ok = n_verts >= 3
        # The used samples are a prefix of each row; the outline closes from the last used one to the first.
        n_used = used.sum(axis=1)
        i = np.arange(used.shape[1])
        nxt_s = np.where(i[None, :] + 1 < n_used[:, None], i[None, :] + 1, 0)
        uv0 = np.where(used[..., None], uv, 0.0)
        uv1 = np.take_along_axis(uv0, nxt_s[:, :, None], axis=1)
        area = 0.5 * np.abs(np.sum(uv0[..., 0] * uv1[..., 1] - uv1[..., 0] * uv0[..., 1], axis=1))
        # Bounding box of the outline clipped to the image: the samples inside it, the outline's crossings of the
        # image border and the image corners the outline encloses.
        lo_b = np.array([-0.5, -0.5])
        hi_b = np.array([self.width - 0.5, self.height - 0.5])
        xs: list[FloatArray] = []
        ys: list[FloatArray] = []
        oks: list[npt.NDArray[np.bool_]] = []
        inside = used & np.all((uv0 >= lo_b) & (uv0 <= hi_b), axis=2)
        xs.append(uv0[..., 0])
        ys.append(uv0[..., 1])
        oks.append(inside)
        with np.errstate(invalid="ignore", divide="ignore"):
            for axis in (0, 1):
                other = 1 - axis
                for c in (lo_b[axis], hi_b[axis]):
                    d0 = uv0[..., axis] - c
                    d1 = uv1[..., axis] - c
                    crosses = used & (d0 * d1 < 0)
                    t_c = np.where(crosses, d0 / np.where(crosses, d0 - d1, 1.0), 0.0)
                    along = uv0[..., other] + t_c * (uv1[..., other] - uv0[..., other])
                    hit = crosses & (along >= lo_b[other]) & (along <= hi_b[other])
                    xs.append(np.full_like(along, c) if axis == 0 else along)
                    ys.append(along if axis == 0 else np.full_like(along, c))
                    oks.append(hit)
            for cx, cy in ((lo_b[0], lo_b[1]), (hi_b[0], lo_b[1]), (lo_b[0], hi_b[1]), (hi_b[0], hi_b[1])):
                straddle = used & ((uv0[..., 1] > cy) != (uv1[..., 1] > cy))
                t_y = np.where(straddle, (cy - uv0[..., 1]) / np.where(straddle, uv1[..., 1] - uv0[..., 1], 1.0), 0.0)
                x_at = uv0[..., 0] + t_y * (uv1[..., 0] - uv0[..., 0])
                enclosed = (np.sum(straddle & (x_at > cx), axis=1) % 2 == 1)[:, None]
                xs.append(np.full((F, 1), cx))
                ys.append(np.full((F, 1), cy))
                oks.append(enclosed)
        X_all = np.concatenate(xs, axis=1)
        Y_all = np.concatenate(ys, axis=1)
        OK_all = np.concatenate(oks, axis=1) & ok[:, None]
        any_pt = OK_all.any(axis=1)
        lo_x = np.where(OK_all, X_all, np.inf).min(axis=1)
        hi_x = np.where(OK_all, X_all, -np.inf).max(axis=1)
        lo_y = np.where(OK_all, Y_all, np.inf).min(axis=1)
        hi_y = np.where(OK_all, Y_all, -np.inf).max(axis=1)
        ok &= any_pt
        lo_x, hi_x, lo_y, hi_y = (np.where(ok, v, 0.0) for v in (lo_x, hi_x, lo_y, hi_y))
        # Two pixels of margin for the chords of the sampled (curved) outline.
        x0 = np.clip(np.floor(lo_x) - 2, 0, self.width).astype(np.int64)
        x1 = np.clip(np.ceil(hi_x) + 3, 0, self.width).astype(np.int64)
        y0 = np.clip(np.floor(lo_y) - 2, 0, self.height).astype(np.int64)
        y1 = np.clip(np.ceil(hi_y) + 3, 0, self.height).astype(np.int64)
        ok &= (x0 < x1) & (y0 < y1)
        return np.stack([x0, x1, y0, y1], axis=1), area, ok

    def _level_lines(
        self,
        cand: npt.NDArray[np.intp],
        a: FloatArray,
        b: FloatArray,
        valid: npt.NDArray[np.bool_],
        jac: list[FloatArray],
        bbox: npt.NDArray[np.int64],
        area_px: FloatArray,
    ) -> list[list[tuple[int, int, int, int, int, int]]]:
        """Per face: rectangles (x0, x1, y0, y1, level x, level y) of the bounding box, each with its mip level.

        The footprint of one distorted pixel along each texture axis (texels of a, of b) comes from the exact
        Jacobian `jac` = (da/du, da/dv, db/du, db/dv) at the level grid's tile centres; each tile
        takes, per texture axis, the largest level over its extent, so nothing aliases and oblique surfaces stay
        sharp across their compressed direction.
        """
        L = self.config.level_grid_px
        # The face spans texel coordinates [offset, offset + extent) (offset: where the texture starts at its origin).
        a0 = self._ax[cand][:, None, None]
        b0 = self._by[cand][:, None, None]
        A = a0 + self._A[cand][:, None, None]
        B = b0 + self._B[cand][:, None, None]
        # The texel-space steps of one pixel right (ua, ub) and one pixel down (va, vb). The sampling lattice they
        # span is what aliases, not the basis: Gauss-reduce it to its shortest basis first (for an oblique floor
        # seen off-centre the raw steps are sheared; the reduced basis is nearly axis-aligned and much shorter
        # along the texture's width), then each texture axis needs the largest component of the reduced basis.
        ua, va, ub, vb = (np.where(valid, j, 0.0) for j in jac)
        for _ in range(2):
            uu = ua * ua + ub * ub
            swap = (va * va + vb * vb) < uu
            ua, va = np.where(swap, va, ua), np.where(swap, ua, va)
            ub, vb = np.where(swap, vb, ub), np.where(swap, ub, vb)
            uu = ua * ua + ub * ub
            m = np.rint(np.where(uu > 0, (ua * va + ub * vb) / np.where(uu > 0, uu, 1.0), 0.0))
            va = va - m * ua
            vb = vb - m * ub
        rho_a = np.maximum(np.abs(ua), np.abs(va))
        rho_b = np.maximum(np.abs(ub), np.abs(vb))
        # Pixel positions of the level grid points (coarse array index i <-> grid index i - 1).
        px = L * np.arange(a.shape[2], dtype=np.float64)
        py = L * np.arange(a.shape[1], dtype=np.float64)
        in_box = (
            (px[None, None, :] >= bbox[:, 0, None, None])
            & (px[None, None, :] < bbox[:, 1, None, None])
            & (py[None, :, None] >= bbox[:, 2, None, None])
            & (py[None, :, None] < bbox[:, 3, None, None])
        )
        with np.errstate(invalid="ignore"):
            inside = (a >= a0) & (a <= A) & (b >= b0) & (b <= B)
        relevant = valid & inside & in_box & ((rho_a > 0) | (rho_b > 0))
        bias = 0.5 + self.config.mip_bias
        nx = self._n_levels_x[cand][:, None, None]
        ny = self._n_levels_y[cand][:, None, None]
        # Continuous log2 footprints; a point's tile reaches half-way to its neighbours, where the footprint is
        # about the geometric mean of the two: the tile's level is the largest of those.
        with np.errstate(divide="ignore"):
            log_a = np.where(relevant, np.log2(np.maximum(rho_a, 1e-12)), -np.inf)
            log_b = np.where(relevant, np.log2(np.maximum(rho_b, 1e-12)), -np.inf)
        lx = np.clip(np.floor(_tile_max(log_a) + bias), 0, nx - 1)
        ly = np.clip(np.floor(_tile_max(log_b) + bias), 0, ny - 1)
        lx = np.where(relevant, lx, -1).astype(np.int64)
        ly = np.where(relevant, ly, -1).astype(np.int64)
        # Faces too small for the level grid: an isotropic footprint from texel area / pixel area.
        with np.errstate(divide="ignore", invalid="ignore"):
            rho_area = np.sqrt(self._A[cand] * self._B[cand] / np.maximum(area_px, 1e-9))
            raw_area = np.floor(np.log2(np.maximum(rho_area, 1e-12)) + bias)
        lx_area = np.clip(raw_area, 0, self._n_levels_x[cand] - 1).astype(np.int64)
        ly_area = np.clip(raw_area, 0, self._n_levels_y[cand] - 1).astype(np.int64)
        # Per face, over its relevant points (all faces at once): the spread of the log footprints (max - min) and
        # whether the level is the same everywhere (irrelevant points hold level -1, below every real one).
        any_rel = relevant.any(axis=(1, 2)).tolist()
        spread = np.maximum(
            np.where(relevant, log_a, -np.inf).max(axis=(1, 2)) - np.where(relevant, log_a, np.inf).min(axis=(1, 2)),
            np.where(relevant, log_b, -np.inf).max(axis=(1, 2)) - np.where(relevant, log_b, np.inf).min(axis=(1, 2)),
        ).tolist()
        top = np.iinfo(np.int64).max
        kx_max, ky_max = lx.max(axis=(1, 2)), ly.max(axis=(1, 2))
        uniform = (
            (np.where(relevant, lx, top).min(axis=(1, 2)) == kx_max)
            & (np.where(relevant, ly, top).min(axis=(1, 2)) == ky_max)
        ).tolist()
        smooth = self._smooth[cand].tolist()
        boxes = bbox.tolist()
        kx_top, ky_top = kx_max.tolist(), ky_max.tolist()
        lx_area_l, ly_area_l = lx_area.tolist(), ly_area.tolist()
        out: list[list[tuple[int, int, int, int, int, int]]] = []
        for k in range(cand.size):
            x0, x1, y0, y1 = boxes[k]
            if not any_rel[k]:
                out.append([(x0, x1, y0, y1, lx_area_l[k], ly_area_l[k])])
                continue
            # One level for the whole face unless its footprint varies by a level or more (floors, oblique walls):
            # every extra rectangle costs a round of calls and adds a mip seam.
            if uniform[k] or spread[k] < _SINGLE_LEVEL_SPREAD or smooth[k]:
                out.append([(x0, x1, y0, y1, kx_top[k], ky_top[k])])
                continue
            out.append(self._level_tiles(lx[k], ly[k], (x0, x1, y0, y1)))
        return out

    def _level_tiles(
        self, kx: npt.NDArray[np.int64], ky: npt.NDArray[np.int64], box: tuple[int, int, int, int]
    ) -> list[tuple[int, int, int, int, int, int]]:
        """Rectangles (x0, x1, y0, y1, level x, level y) covering `box`, one per run of equal levels.

        Level-grid point (r, c) owns the tile [L r - L/2, L r + L/2) of rows and likewise of columns. A tile without
        a relevant point (-1) takes the nearest value in its row, so runs merge. A row keeps at most
        `_MAX_ROW_SEGMENTS` runs: the narrowest merges into its neighbour at the larger of their levels."""
        L = self.config.level_grid_px
        x0, x1, y0, y1 = box
        dx, dy = kx, ky

        def edges(n: int, lo: int, hi: int) -> list[tuple[int, int, int]]:
            spans = []
            for i in range(n):
                p0 = lo if i == 0 else max(lo, L * i - L // 2)
                p1 = hi if i == n - 1 else min(hi, L * i + L // 2)
                if p0 < p1:
                    spans.append((i, p0, p1))
            return spans

        rows = edges(kx.shape[0], y0, y1)
        cols = edges(kx.shape[1], x0, x1)
        # The box's tiles; unknown ones (-1) take the nearest known level in their row (rows with none: the max).
        ri = np.array([r for r, _, _ in rows])
        ci = np.array([c for c, _, _ in cols])
        sub_x, sub_y = dx[np.ix_(ri, ci)], dy[np.ix_(ri, ci)]
        known = sub_x >= 0
        col = np.arange(ci.size)[None, :]
        last = np.maximum.accumulate(np.where(known, col, -1), axis=1)
        nxt = np.minimum.accumulate(np.where(known, col, ci.size)[:, ::-1], axis=1)[:, ::-1]
        src = np.where((last >= 0) & ((nxt >= ci.size) | (col - last <= nxt - col)), last, nxt)
        row_known = known.any(axis=1)[:, None]
        src = np.where(row_known, src, 0)
        fill_x = np.where(row_known, np.take_along_axis(sub_x, src, axis=1), int(dx.max())).tolist()
        fill_y = np.where(row_known, np.take_along_axis(sub_y, src, axis=1), int(dy.max())).tolist()
        rects: list[tuple[int, int, int, int, int, int]] = []
        open_rects: dict[tuple[int, int, int, int], int] = {}  # (x0, x1, lx, ly) -> index in rects
        for (_, py0, py1), row_x, row_y in zip(rows, fill_x, fill_y, strict=True):
            filled = list(zip(row_x, row_y, strict=True))
            segs: list[tuple[int, int, int, int]] = []
            for (_, px0, px1), lev in zip(cols, filled, strict=True):
                if segs and segs[-1][2:] == lev:
                    segs[-1] = (segs[-1][0], px1, *lev)
                else:
                    segs.append((px0, px1, *lev))
            while len(segs) > _MAX_ROW_SEGMENTS:
                # Merge the narrowest run into its narrower neighbour, at the larger of their levels.
                widths = [sg[1] - sg[0] for sg in segs]
                i = widths.index(min(widths))
                if i == 0:
                    j = 1
                elif i == len(segs) - 1:
                    j = i - 1
                else:
                    j = i - 1 if widths[i - 1] < widths[i + 1] else i + 1
                lo_i, hi_i = min(i, j), max(i, j)
                a_, b_ = segs[lo_i], segs[hi_i]
                merged = (a_[0], b_[1], max(a_[2], b_[2]), max(a_[3], b_[3]))
                segs[lo_i : hi_i + 1] = [merged]
                # Re-join equal neighbours created by the merge.
                k = 0
                while k < len(segs) - 1:
                    if segs[k][2:] == segs[k + 1][2:]:
                        segs[k : k + 2] = [(segs[k][0], segs[k + 1][1], segs[k][2], segs[k][3])]
                    else:
                        k += 1
            still_open: dict[tuple[int, int, int, int], int] = {}
            for seg in segs:
                idx = open_rects.get(seg)
                if idx is not None and rects[idx][3] == py0:
                    rx0, rx1, ry0, _, rlx, rly = rects[idx]
                    rects[idx] = (rx0, rx1, ry0, py1, rlx, rly)
                else:
                    idx = len(rects)
                    rects.append((seg[0], seg[1], py0, py1, seg[2], seg[3]))
                still_open[seg] = idx
            open_rects = still_open
        return rects

    def _draw_face(
        self,
        face: _FaceData,
        M: FloatArray,
        rects: list[tuple[int, int, int, int, int, int]],
        img: Image,
        zbuf: npt.NDArray[np.float32],
        stats: RenderStats,
    ) -> None:
        a0, b0 = face.texel_offset
        a1, b1 = a0 + face.extent[0], b0 + face.extent[1]
        m2 = (float(M[2, 0]), float(M[2, 1]), float(M[2, 2]))
        drawn = False
        for bx0, bx1, by0, by1, level_x, level_y in rects:
            lev = face.ripmap.level(level_x, level_y)
            sx, sy = lev.scale
            X = self._X[by0:by1, bx0:bx1]
            Y = self._Y[by0:by1, bx0:bx1]
            # Perspective-correct and exact: w = 1/z and (a w, b w) are linear in the ray (X, Y); texel
            # coordinates of this level (texel centres at integers) are a_L = sx a - 0.5 -> a_L w = (sx M0 - M2/2) p.
            inv_z = cv2.addWeighted(X, m2[0], Y, m2[1], m2[2])
            zroi = zbuf[by0:by1, bx0:bx1]
            mask = cv2.compare(inv_z, zroi, cv2.CMP_GT)
            stats.bands += 1
            # Depth test first: texture coordinates are computed only where nearer surfaces leave pixels open.
            rx, ry, rw, rh = cv2.boundingRect(mask)
            if rw == 0 or rh == 0:
                continue
            if rw * rh < mask.size:
                mask = mask[ry : ry + rh, rx : rx + rw]
                inv_z = inv_z[ry : ry + rh, rx : rx + rw]
                zroi = zroi[ry : ry + rh, rx : rx + rw]
                X = X[ry : ry + rh, rx : rx + rw]
                Y = Y[ry : ry + rh, rx : rx + rw]
                bx0, by0 = bx0 + rx, by0 + ry
                bx1, by1 = bx0 + rw, by0 + rh
            ra = sx * M[0] - 0.5 * M[2]
            rb = sy * M[1] - 0.5 * M[2]
            a_l = cv2.divide(cv2.addWeighted(X, float(ra[0]), Y, float(ra[1]), float(ra[2])), inv_z)
            b_l = cv2.divide(cv2.addWeighted(X, float(rb[0]), Y, float(rb[1]), float(rb[2])), inv_z)
            # Inside the face: pixel centres with level-0 texel coordinates in [offset, offset + extent].
            # (cv2's stubs lack the scalar-bounds overload of inRange.)
            mask = cv2.bitwise_and(mask, cv2.inRange(a_l, a0 * sx - 0.5, a1 * sx - 0.5))  # type: ignore[call-overload]
            mask = cv2.bitwise_and(mask, cv2.inRange(b_l, b0 * sy - 0.5, b1 * sy - 0.5))  # type: ignore[call-overload]
            rx, ry, rw, rh = cv2.boundingRect(mask)
            if rw == 0 or rh == 0:
                continue
            if rw * rh < mask.size:
                # Only the visible part needs texture: trim to the mask's bounding rectangle.
                a_l = a_l[ry : ry + rh, rx : rx + rw]
                b_l = b_l[ry : ry + rh, rx : rx + rw]
                mask = mask[ry : ry + rh, rx : rx + rw]
                inv_z = inv_z[ry : ry + rh, rx : rx + rw]
                zroi = zroi[ry : ry + rh, rx : rx + rw]
                bx0, by0 = bx0 + rx, by0 + ry
                bx1, by1 = bx0 + rw, by0 + rh
            map1, map2 = cv2.convertMaps(a_l, b_l, cv2.CV_16SC2)
            # Tile the texture: wrap the integer texel coordinates with the power-of-two bit masks (x, y int16
            # pairs seen as one uint32: a single fast AND).
            map1.view(np.uint32)[...] &= lev.wrap32
            # Wrapped coordinates are in [0, size - 1]; the padded tile holds their right/bottom neighbours, so
            # every lookup takes OpenCV's in-range fast path (the border mode is never used).
            sample = cv2.remap(lev.tile, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            cv2.copyTo(sample, mask, img[by0:by1, bx0:bx1])
            cv2.copyTo(inv_z, mask, zroi)
            drawn = True
        if drawn:
            stats.faces_drawn += 1


def _tile_max(log_rho: FloatArray) -> FloatArray:
    """(F, R, C) log footprints (-inf: none): the max of each point and the mid-points (means of the logs) to its 8
    neighbours, i.e. max(L, (L + max of the neighbours) / 2).

    The neighbours' max is taken over the whole 3 x 3 block (two separable passes): including the point itself
    changes nothing, as (L + max(N, L)) / 2 = max((L + N) / 2, L) exactly."""
    f, h, w = log_rho.shape
    p = np.full((f, h + 2, w + 2), -np.inf)
    p[:, 1:-1, 1:-1] = log_rho
    rows = np.maximum(np.maximum(p[:, :, :w], p[:, :, 1 : w + 1]), p[:, :, 2:])  # (F, R + 2, C)
    block = np.maximum(np.maximum(rows[:, :h], rows[:, 1 : h + 1]), rows[:, 2:])  # (F, R, C)
    with np.errstate(invalid="ignore"):
        return np.fmax(log_rho, 0.5 * (log_rho + block))
