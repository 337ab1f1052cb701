"""Texture registry of the simulator's front-camera renderer: grey uint8 tiles, looked up by name from scene files.

Every tile is a 2-D uint8 array whose width and height are powers of two (the renderer wraps texture coordinates
with a bit mask and builds mip levels by halving). Photographs are converted to grey (ITU-R 601 luma, OpenCV's
RGB2GRAY) and resized (INTER_AREA) to a power-of-two tile; `texture_aspect(name)` keeps the source's height/width so
a scene giving one repeat length gets the photograph's true proportions. Colour would be a third axis of the same
arrays (the renderer's OpenCV calls take it unchanged); the drone's vision uses grey, so nothing needs it yet.

Tiles are built on first use and cached (`get_texture`); all procedural ones are deterministic (fixed seeds).
`register_texture` adds a texture from code; scene files can also name an image file as `file:relative/path.png`
(relative to the scene file, loaded with OpenCV, converted to grey).

Sources and licences (photographs ship inside scikit-image 0.26's `skimage/data`, licences as stated in each
loader's docstring there):

| name        | content                      | source                                                   | licence |
|-------------|------------------------------|----------------------------------------------------------|---------|
| brick       | brick wall (turned 90 deg)   | skimage.data.brick: CC0Textures "Bricks25"               | CC0 |
| gravel      | gravel                       | skimage.data.gravel: CC0Textures "Gravel04"              | CC0 |
| grass       | grass                        | skimage.data.grass: DeviantArt linolafett "Grass-01"     | CC0 |
| coffee      | cup of coffee                | skimage.data.coffee: Rachel Michetti, Pikolo Espresso    | CC0 |
| astronaut   | portrait of Eileen Collins   | skimage.data.astronaut: NASA (flic.kr/p/r9qvLn)          | PD |
| chelsea     | cat                          | skimage.data.chelsea: Stefan van der Walt                | CC0 |
| rocket      | Falcon 9 launch (DSCOVR)     | skimage.data.rocket: SpaceX (flickr spacexphotos)        | PD |
| camera      | man with a camera            | skimage.data.camera: Lav Varshney                        | CC0 |
| coins       | Greek coins from Pompeii     | skimage.data.coins: Brooklyn Museum collection           | no known (c) |
| text        | printed text ("Corner.png")  | skimage.data.text: Wikipedia File:Corner.png             | PD |
| clock       | wall clock (motion blurred)  | skimage.data.clock: Stefan van der Walt                  | PD |
| hubble      | Hubble eXtreme Deep Field    | skimage.data.hubble_deep_field: NASA                     | PD |
| cell        | microscopy of a cell         | skimage.data.cell                                        | CC0 |
| plain       | uniform grey 128             | procedural                                               | (ours) |
| noise       | smooth blotchy noise         | procedural, seed 1                                       | (ours) |
| plaster     | faint fine-grained plaster   | procedural, seed 2                                       | (ours) |
| radiator    | one radiator fin per width   | procedural                                               | (ours) |
| checker     | 2 x 2 checkerboard           | procedural                                               | (ours) |
| dot         | dark Gaussian dot, light     | procedural (renderer tests: dot at the tile centre)      | (ours) |
| window      | four-pane window with frame  | procedural                                               | (ours) |
| door        | panelled door                | procedural                                               | (ours) |
| books       | shelf of book spines         | procedural, seed 3                                       | (ours) |
| tiles       | square floor tiles, grout    | procedural, seed 4                                       | (ours) |
| parquet     | sports-hall wooden planks    | procedural, seed 5                                       | (ours) |
| court-lines | plain floor, a painted line  | procedural                                               | (ours) |

PD: public domain. "no known (c)": "no known copyright restrictions" (the loader's words). "(ours)": generated here,
under dronestab's licence.

`moon` and `page` from skimage.data are not registered: their loaders state no licence.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

Tile = npt.NDArray[np.uint8]

# Tiles are at most this many texels on a side (512 texels over a 1 m repeat is finer than the camera resolves
# beyond 1 m).
MAX_TILE_PX = 512


class TextureError(ValueError):
    """An unknown texture name or an unreadable texture file."""


@dataclass(frozen=True)
class TextureInfo:
    """A registered texture: how to build its tile, its true aspect, and where it comes from."""

    name: str
    factory: Callable[[], Tile]
    aspect: float  # source height / width (a scalar repeat length keeps these proportions)
    source: str
    licence: str


_REGISTRY: dict[str, TextureInfo] = {}


def register_texture(
    name: str, factory: Callable[[], Tile], *, aspect: float = 1.0, source: str = "user", licence: str = "user"
) -> None:
    """Add (or replace) a texture. `factory()` returns a 2-D uint8 array; it is resized to power-of-two sides."""
    if not name or name.startswith("file:"):
        raise TextureError(f"invalid texture name {name!r}")
    _REGISTRY[name] = TextureInfo(name, factory, aspect, source, licence)
    get_texture.cache_clear()


def texture_names() -> list[str]:
    """All registered names, sorted."""
    return sorted(_REGISTRY)


def texture_info(name: str) -> TextureInfo:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise TextureError(f"unknown texture {name!r}; known: {', '.join(texture_names())}") from None


def texture_aspect(name: str) -> float:
    """Height / width of the texture's source image (of the file for `file:` textures)."""
    return texture_info(name).aspect


@functools.lru_cache(maxsize=64)
def get_texture(name: str) -> Tile:
    """The power-of-two grey tile of a registered texture (cached; do not modify the returned array)."""
    tile = to_power_of_two(texture_info(name).factory())
    tile.setflags(write=False)
    return tile


def load_texture_file(path: str | Path) -> tuple[Tile, float]:
    """An image file as a grey power-of-two tile, and its source aspect (height / width)."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise TextureError(f"cannot read texture image {path}")
    return to_power_of_two(img), img.shape[0] / img.shape[1]


def to_power_of_two(img: npt.NDArray[np.generic], max_px: int = MAX_TILE_PX) -> Tile:
    """Grey uint8 with each side resized to the nearest power of two (at most max_px, at least 4)."""
    arr = np.asarray(img)
    if arr.ndim == 3:
        arr = cv2.cvtColor(np.ascontiguousarray(arr[..., :3]), cv2.COLOR_RGB2GRAY)
    if arr.ndim != 2:
        raise TextureError(f"a texture must be a 2-D grey or RGB image, got shape {arr.shape}")
    if arr.dtype == np.bool_:
        arr = arr.astype(np.uint8) * 255
    elif arr.dtype != np.uint8:
        arr = np.clip(arr, 0, 255).astype(np.uint8)

    def side(n: int) -> int:
        return int(min(max_px, max(4, 2 ** round(math.log2(n)))))

    h, w = side(arr.shape[0]), side(arr.shape[1])
    if (h, w) != arr.shape:
        interp = cv2.INTER_AREA if h <= arr.shape[0] and w <= arr.shape[1] else cv2.INTER_CUBIC
        arr = cv2.resize(arr, (w, h), interpolation=interp)
    return np.ascontiguousarray(arr)


# --- procedural textures ------------------------------------------------------------------------------------------


def _periodic_noise(size: int, seed: int, feature_px: float) -> npt.NDArray[np.float64]:
    """Tileable smooth noise of unit standard deviation: white noise low-passed in the Fourier domain."""
    rng = np.random.default_rng(seed)
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size)
    r2 = f[:, None] ** 2 + f[None, :] ** 2
    sigma_f = 1.0 / (2.0 * math.pi * feature_px)
    smooth = np.fft.ifft2(np.fft.fft2(white) * np.exp(-r2 / (2.0 * sigma_f**2))).real
    unit: npt.NDArray[np.float64] = (smooth - smooth.mean()) / smooth.std()
    return unit


def _u8(a: npt.NDArray[np.floating]) -> Tile:
    out: Tile = np.clip(np.rint(a), 0, 255).astype(np.uint8)
    return out


def plain() -> Tile:
    return np.full((8, 8), 128, np.uint8)


def noise() -> Tile:
    n = _periodic_noise(256, 1, 6.0) + 0.5 * _periodic_noise(256, 11, 2.0)
    return _u8(128.0 + 36.0 * n / n.std())


def plaster() -> Tile:
    n = _periodic_noise(256, 2, 1.2) + 0.7 * _periodic_noise(256, 12, 8.0)
    return _u8(128.0 + 5.0 * n / n.std())


def radiator() -> Tile:
    """One fin across the tile width: a rounded, lit fin (bright) and the shadowed gap to the next (dark)."""
    w, h = 64, 16
    x = (np.arange(w) + 0.5) / w  # [0, 1) across one fin pitch
    fin = np.clip(np.sin(math.pi * np.clip((x - 0.12) / 0.76, 0.0, 1.0)), 0.0, 1.0) ** 0.6
    profile = 70.0 + 120.0 * fin
    return _u8(np.tile(profile, (h, 1)))


def checker() -> Tile:
    t = np.full((128, 128), 32, np.uint8)
    t[:64, :64] = 224
    t[64:, 64:] = 224
    return t


def dot() -> Tile:
    """Light grey with a dark Gaussian dot (sigma 1/16 of the tile) centred on the tile's centre."""
    n = 64
    c = (np.arange(n) + 0.5) - n / 2.0
    r2 = c[:, None] ** 2 + c[None, :] ** 2
    return _u8(220.0 - 200.0 * np.exp(-r2 / (2.0 * (n / 16.0) ** 2)))


def window() -> Tile:
    """A four-pane window: light frame and cross bars, dark glass with a faint vertical sky reflection."""
    n = 256
    v = (np.arange(n) + 0.5) / n
    glass = 45.0 + 40.0 * (1.0 - v)[:, None] * np.ones((1, n))
    t = glass.copy()
    frame, bar = 18, 8
    t[:frame, :] = t[-frame:, :] = 215.0
    t[:, :frame] = t[:, -frame:] = 215.0
    mid = n // 2
    t[mid - bar : mid + bar, :] = 205.0
    t[:, mid - bar : mid + bar] = 205.0
    return _u8(t)


def door() -> Tile:
    """A panelled door (128 x 256): mid-grey leaf, four recessed panels with a shadowed and a lit edge, a handle."""
    w, h = 128, 256
    t = np.full((h, w), 150.0)
    for y0, y1 in ((20, 118), (138, 236)):
        for x0, x1 in ((16, 58), (70, 112)):
            t[y0:y1, x0:x1] = 135.0
            t[y0 : y0 + 3, x0:x1] = 95.0
            t[y1 - 3 : y1, x0:x1] = 185.0
    t[124:132, 100:116] = 60.0
    return _u8(t)


def books() -> Tile:
    """Two shelves of book spines of random widths and shades, with dark shelf boards."""
    rng = np.random.default_rng(3)
    w, h = 512, 256
    t = np.zeros((h, w))
    for y0, y1 in ((8, 124), (132, 248)):
        x = 0
        while x < w:
            bw = int(rng.integers(10, 34))
            top = y0 + int(rng.integers(0, 30))
            t[top:y1, x : x + bw] = rng.uniform(40, 230)
            t[top : top + 3, x : x + bw] *= 0.7
            x += bw
        t[y1 : y1 + 8, :] = 35.0
    t[:8, :] = 35.0
    return _u8(t)


def tiles() -> Tile:
    """One 30 cm-style floor tile per 128 px with 4 px grout and a faint mottling."""
    n = 128
    t = 175.0 + 8.0 * _periodic_noise(n, 4, 3.0)
    t[:4, :] = 110.0
    t[:, :4] = 110.0
    return _u8(t)


def parquet() -> Tile:
    """Sports-hall floor: long planks (4 across the tile) with soft grain and faint joints."""
    rng = np.random.default_rng(5)
    w, h = 256, 256
    grain = _periodic_noise(256, 15, 1.5)
    t = np.empty((h, w))
    plank_h = h // 4
    for i in range(4):
        rows = slice(i * plank_h, (i + 1) * plank_h)
        t[rows, :] = rng.uniform(140, 175)
    t += 3.0 * grain
    for i in range(4):
        t[i * plank_h, :] -= 12.0
    return _u8(t)


def court_lines() -> Tile:
    """A plain sports floor with one painted line (across the tile, 1/16 of its height)."""
    t = np.full((64, 64), 150.0)
    t[30:34, :] = 225.0
    return _u8(t)


def _photo(loader_name: str, rotate_quarter: bool = False) -> Callable[[], Tile]:
    def load() -> Tile:
        import skimage.data  # imported lazily: only when a photograph is first used

        img = getattr(skimage.data, loader_name)()
        if rotate_quarter:
            img = np.rot90(img)
        return to_power_of_two(img)

    return load


_PHOTOS = {
    # name: (skimage.data loader, source height / width, source, licence)
    "brick": ("brick", 1.0, "skimage.data.brick: CC0Textures Bricks25", "CC0"),
    "gravel": ("gravel", 1.0, "skimage.data.gravel: CC0Textures Gravel04", "CC0"),
    "grass": ("grass", 1.0, "skimage.data.grass: DeviantArt linolafett Grass-01", "CC0"),
    "coffee": ("coffee", 400 / 600, "skimage.data.coffee: Rachel Michetti", "CC0"),
    "astronaut": ("astronaut", 1.0, "skimage.data.astronaut: NASA", "public domain"),
    "chelsea": ("chelsea", 300 / 451, "skimage.data.chelsea: Stefan van der Walt", "CC0"),
    "rocket": ("rocket", 427 / 640, "skimage.data.rocket: SpaceX", "public domain"),
    "camera": ("camera", 1.0, "skimage.data.camera: Lav Varshney", "CC0"),
    "coins": ("coins", 303 / 384, "skimage.data.coins: Brooklyn Museum", "no known copyright restrictions"),
    "text": ("text", 172 / 448, "skimage.data.text: Wikipedia File:Corner.png", "public domain"),
    "clock": ("clock", 300 / 400, "skimage.data.clock: Stefan van der Walt", "public domain"),
    "hubble": ("hubble_deep_field", 872 / 1000, "skimage.data.hubble_deep_field: NASA", "public domain"),
    "cell": ("cell", 660 / 550, "skimage.data.cell", "CC0"),
}

for _name, (_loader, _aspect, _source, _licence) in _PHOTOS.items():
    # skimage's brick photograph has its courses vertical: turn it so they run horizontally.
    _loader_fn = _photo(_loader, rotate_quarter=_name == "brick")
    register_texture(_name, _loader_fn, aspect=_aspect, source=_source, licence=_licence)

for _name, _factory, _aspect in (
    ("plain", plain, 1.0),
    ("noise", noise, 1.0),
    ("plaster", plaster, 1.0),
    ("radiator", radiator, 1.0),
    ("checker", checker, 1.0),
    ("dot", dot, 1.0),
    ("window", window, 1.0),
    ("door", door, 2.0),
    ("books", books, 0.5),
    ("tiles", tiles, 1.0),
    ("parquet", parquet, 1.0),
    ("court-lines", court_lines, 1.0),
):
    register_texture(_name, _factory, aspect=_aspect, source="procedural", licence="dronestab")
