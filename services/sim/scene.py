"""Declarative simulator scenes: TOML files of textured planes and boxes, a floor, lighting, wind, a start pose.

`load_scene(name_or_path)` reads a built-in scene (`services/sim/scenes/<name>.toml`) or any TOML file, validates
every key (unknown keys, types, units and ranges are errors naming the key, the value and the unit) and returns a
`Scene` of world-frame rectangles (`Face`) that the renderer draws. Called once at simulator start-up.

World frame: z up, metres. The drone takes off from `start.position_m` (default the origin) facing `start.yaw_rad`
(0 = along +x); `Scene.takeoff_camera_pose()` is the front camera's pose after take-off.

Scene file keys (all optional except noted; units in the key names: _m metres, _rad radians, _mps m/s,
_mps2 m/s^2, _s seconds; grey levels 0-255):

    [scene]     name, description, background (grey seen where no surface is), fast_keypoints = [lo, hi]
                (documented FAST-20 count band from the take-off pose; informational, checked by the tests)
    [start]     position_m = [x, y, z] (take-off spot on the ground), yaw_rad, takeoff_height_m
    [lighting]  ambient (0-2), directional (0-2), direction = [x, y, z] (towards the light; normalised)
                Each face is shaded by ambient + directional * max(0, n . direction), n its visible normal.
    [wind]      mean_speed_mps, direction_rad (the direction the wind blows towards, 0 = +x), gust_rms_mps2,
                turbulence_rms_mps2, correlation_time_s
    [floor]     size_m = [along x, along y], center_m = [x, y], height_m, texture
    [[plane]]   name, center_m = [x, y, z], size_m = [width, height], yaw_rad (the front faces this heading,
                0 = +x), pitch_rad (tilt of the front normal above horizontal: pi/2 faces up), two_sided (true),
                texture. Texture "right" is horizontal, "down" is the plane's downward direction.
    [[box]]     name, center_m, size_m = [x, y, z], yaw_rad, inward (false; true: a room seen from inside),
                texture, faces = { "+x" = texture, ... } (per-face overrides), omit = ["-z", ...]
    texture     { name, repeat_m (m per texture repeat: a number = width, height from the image's aspect,
                or [width, height]; default: once over the face), offset_m = [u, v], contrast (1 = as is),
                brightness (grey levels added) } or just the name as a string. Names: see
                `services.sim.textures` or "file:path/relative/to/the/scene.png".
"""

from __future__ import annotations

import difflib
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from services.sim import textures
from services.vision.camera import R_BODY_CAM_ARDRONE2

SCENES_DIR = Path(__file__).resolve().parent / "scenes"
DEFAULT_TAKEOFF_HEIGHT_M = 0.9  # [m] where the AR.Drone 2 firmware settles after take-off (~0.8-1 m)

FloatArray = npt.NDArray[np.float64]


class SceneError(ValueError):
    """A scene file that cannot be used; the message names the file, the key, the value and the unit."""


@dataclass(frozen=True)
class TextureSpec:
    name: str  # registry name, or "file:<absolute path>"
    repeat_m: tuple[float, float] | None  # [m] one texture repeat (width, height); None: once over the face
    offset_m: tuple[float, float] = (0.0, 0.0)  # [m] texture shift along the face's (right, down) axes
    contrast: float = 1.0  # deviation from the tile's mean grey is multiplied by this
    brightness: float = 0.0  # [grey levels] added after contrast


@dataclass(frozen=True)
class Face:
    """A textured rectangle: origin is the corner where the texture starts (top-left seen from the front); u_axis
    points along the texture's width ("right"), v_axis along its height ("down"); the front normal is v x u."""

    name: str
    origin_m: tuple[float, float, float]
    u_axis: tuple[float, float, float]
    v_axis: tuple[float, float, float]
    size_m: tuple[float, float]  # (along u, along v)
    texture: TextureSpec
    two_sided: bool
    shade: float  # lighting factor applied to the texture

    @property
    def normal(self) -> FloatArray:
        return np.cross(np.asarray(self.v_axis), np.asarray(self.u_axis))

    def corners_m(self) -> FloatArray:
        """(4, 3) corners in texture order: (0,0), (w,0), (w,h), (0,h)."""
        o, u, v = (np.asarray(a, dtype=np.float64) for a in (self.origin_m, self.u_axis, self.v_axis))
        w, h = self.size_m
        return np.array([o, o + w * u, o + w * u + h * v, o + h * v])


@dataclass(frozen=True)
class Wind:
    mean_speed_mps: float = 0.0  # [m/s]
    direction_rad: float = 0.0  # [rad] heading the wind blows towards, world frame (0 = +x)
    gust_rms_mps2: float = 0.0  # [m/s^2] RMS of gust accelerations on the drone
    turbulence_rms_mps2: float = 0.0  # [m/s^2] RMS of the correlated turbulence acceleration
    correlation_time_s: float = 1.0  # [s] correlation time of turbulence and gusts


@dataclass(frozen=True)
class Lighting:
    ambient: float = 0.7
    directional: float = 0.3
    direction: tuple[float, float, float] = (0.0, 0.0, 1.0)  # unit, towards the light

    def shade(self, normal: npt.ArrayLike, two_sided: bool) -> float:
        c = float(np.dot(np.asarray(normal, dtype=np.float64), np.asarray(self.direction)))
        return self.ambient + self.directional * max(0.0, abs(c) if two_sided else c)


@dataclass(frozen=True)
class Scene:
    name: str
    description: str
    faces: tuple[Face, ...]
    background: float = 0.0  # [grey level]
    lighting: Lighting = field(default_factory=Lighting)
    wind: Wind = field(default_factory=Wind)
    start_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_yaw_rad: float = 0.0
    takeoff_height_m: float = DEFAULT_TAKEOFF_HEIGHT_M
    fast_keypoints: tuple[int, int] | None = None
    path: Path | None = None

    def takeoff_camera_pose(self, height_m: float | None = None) -> FloatArray:
        """T_world_cam of the front camera when the drone hovers level over its start position after take-off."""
        h = self.takeoff_height_m if height_m is None else height_m
        c, s = math.cos(self.start_yaw_rad), math.sin(self.start_yaw_rad)
        R_world_body = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = R_world_body @ R_BODY_CAM_ARDRONE2
        T[:3, 3] = np.asarray(self.start_position_m) + np.array([0.0, 0.0, h])
        return T


# --- loading and validation ---------------------------------------------------------------------------------------


def builtin_scene_names() -> list[str]:
    return sorted(p.stem for p in SCENES_DIR.glob("*.toml"))


def load_scene(name_or_path: str | Path) -> Scene:
    """A built-in scene by name (see `builtin_scene_names()`) or a scene file by path."""
    path = Path(name_or_path)
    if not (path.suffix == ".toml" or path.exists()):
        path = SCENES_DIR / f"{name_or_path}.toml"
        if not path.exists():
            raise SceneError(
                f"no scene {str(name_or_path)!r}: not a file and not a built-in "
                f"(built-ins: {', '.join(builtin_scene_names())})"
            )
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SceneError(f"scene file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{path}: not valid TOML: {exc}") from None
    return parse_scene(data, source=path)


_UNITS = {
    "_m": "m",
    "_rad": "rad",
    "_mps": "m/s",
    "_mps2": "m/s^2",
    "_s": "s",
}


def _unit_of(key: str) -> str:
    for suffix, unit in sorted(_UNITS.items(), key=lambda kv: -len(kv[0])):
        if key.endswith(suffix):
            return unit
    if key in ("background", "brightness"):
        return "grey levels"
    return "-"


class _Ctx:
    """Where we are in the file, for error messages."""

    def __init__(self, source: Path | None):
        self.source = source

    def fail(self, where: str, msg: str) -> SceneError:
        prefix = f"{self.source}: " if self.source else ""
        return SceneError(f"{prefix}{where}: {msg}")

    def table(self, value: Any, where: str, allowed: dict[str, str]) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(where, f"expected a table, got {value!r}")
        for key in value:
            if key not in allowed:
                hint = difflib.get_close_matches(key, list(allowed), n=1)
                did = f" (did you mean {hint[0]!r} [{_unit_of(hint[0])}]?)" if hint else ""
                raise self.fail(
                    f"{where}.{key}",
                    f"unknown key{did}; allowed: "
                    + ", ".join(f"{k} [{u}]" if u != "-" else k for k, u in allowed.items()),
                )
        return value

    def number(
        self,
        tbl: dict[str, Any],
        key: str,
        where: str,
        default: float,
        lo: float = -math.inf,
        hi: float = math.inf,
        lo_open: bool = False,
    ) -> float:
        if key not in tbl:
            return default
        v = tbl[key]
        unit = _unit_of(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.fail(f"{where}.{key}", f"{v!r} must be a finite number [{unit}]")
        if v < lo or v > hi or (lo_open and v == lo):
            rng = f"{'(' if lo_open else '['}{lo}, {hi}]"
            raise self.fail(f"{where}.{key}", f"{v!r} [{unit}] is outside {rng} [{unit}]")
        return float(v)

    def vector(
        self,
        tbl: dict[str, Any],
        key: str,
        where: str,
        n: int,
        default: tuple[float, ...] | None,
        positive: bool = False,
    ) -> tuple[float, ...]:
        if key not in tbl:
            if default is None:
                raise self.fail(f"{where}.{key}", f"missing (a list of {n} numbers [{_unit_of(key)}])")
            return default
        v = tbl[key]
        unit = _unit_of(key)
        if (
            not isinstance(v, list)
            or len(v) != n
            or any(isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) for x in v)
        ):
            raise self.fail(f"{where}.{key}", f"{v!r} must be a list of {n} finite numbers [{unit}]")
        if positive and any(x <= 0 for x in v):
            raise self.fail(f"{where}.{key}", f"{v!r} [{unit}]: every entry must be > 0 {unit}")
        return tuple(float(x) for x in v)

    def string(self, tbl: dict[str, Any], key: str, where: str, default: str) -> str:
        v = tbl.get(key, default)
        if not isinstance(v, str):
            raise self.fail(f"{where}.{key}", f"{v!r} must be a string")
        return v

    def boolean(self, tbl: dict[str, Any], key: str, where: str, default: bool) -> bool:
        v = tbl.get(key, default)
        if not isinstance(v, bool):
            raise self.fail(f"{where}.{key}", f"{v!r} must be true or false")
        return v


_TOP_KEYS = {"scene": "-", "start": "-", "lighting": "-", "wind": "-", "floor": "-", "plane": "-", "box": "-"}
_SCENE_KEYS = {"name": "-", "description": "-", "background": "grey levels", "fast_keypoints": "-"}
_START_KEYS = {"position_m": "m", "yaw_rad": "rad", "takeoff_height_m": "m"}
_LIGHT_KEYS = {"ambient": "-", "directional": "-", "direction": "-"}
_WIND_KEYS = {
    "mean_speed_mps": "m/s",
    "direction_rad": "rad",
    "gust_rms_mps2": "m/s^2",
    "turbulence_rms_mps2": "m/s^2",
    "correlation_time_s": "s",
}
_FLOOR_KEYS = {"size_m": "m", "center_m": "m", "height_m": "m", "texture": "-", "name": "-"}
_PLANE_KEYS = {
    "name": "-",
    "center_m": "m",
    "size_m": "m",
    "yaw_rad": "rad",
    "pitch_rad": "rad",
    "two_sided": "-",
    "texture": "-",
}
_BOX_KEYS = {
    "name": "-",
    "center_m": "m",
    "size_m": "m",
    "yaw_rad": "rad",
    "inward": "-",
    "texture": "-",
    "faces": "-",
    "omit": "-",
}
_TEXTURE_KEYS = {"name": "-", "repeat_m": "m", "offset_m": "m", "contrast": "-", "brightness": "grey levels"}
_BOX_FACE_NAMES = ("+x", "-x", "+y", "-y", "+z", "-z")


def parse_scene(data: dict[str, Any], source: Path | None = None) -> Scene:
    """Validate a decoded TOML document and build the scene (see the module docstring for the keys)."""
    ctx = _Ctx(source)
    ctx.table(data, "(top level)", _TOP_KEYS)
    meta = ctx.table(data.get("scene", {}), "scene", _SCENE_KEYS)
    default_name = source.stem if source else "scene"
    name = ctx.string(meta, "name", "scene", default_name)
    description = ctx.string(meta, "description", "scene", "")
    background = ctx.number(meta, "background", "scene", 0.0, 0.0, 255.0)
    band: tuple[int, int] | None = None
    if "fast_keypoints" in meta:
        fk = meta["fast_keypoints"]
        if not (
            isinstance(fk, list) and len(fk) == 2 and all(isinstance(x, int) and not isinstance(x, bool) for x in fk)
        ) or not (0 <= fk[0] <= fk[1]):
            raise ctx.fail("scene.fast_keypoints", f"{fk!r} must be [low, high] integers with 0 <= low <= high")
        band = (fk[0], fk[1])

    start = ctx.table(data.get("start", {}), "start", _START_KEYS)
    start_pos = ctx.vector(start, "position_m", "start", 3, (0.0, 0.0, 0.0))
    start_yaw = ctx.number(start, "yaw_rad", "start", 0.0, -2 * math.pi, 2 * math.pi)
    takeoff_h = ctx.number(start, "takeoff_height_m", "start", DEFAULT_TAKEOFF_HEIGHT_M, 0.0, 10.0, lo_open=True)

    lt = ctx.table(data.get("lighting", {}), "lighting", _LIGHT_KEYS)
    direction = ctx.vector(lt, "direction", "lighting", 3, (0.0, 0.0, 1.0))
    norm = math.sqrt(sum(x * x for x in direction))
    if norm == 0.0:
        raise ctx.fail("lighting.direction", f"{list(direction)!r} must not be the zero vector")
    d3 = (direction[0] / norm, direction[1] / norm, direction[2] / norm)
    lighting = Lighting(
        ctx.number(lt, "ambient", "lighting", 0.7, 0.0, 2.0),
        ctx.number(lt, "directional", "lighting", 0.3, 0.0, 2.0),
        d3,
    )

    wd = ctx.table(data.get("wind", {}), "wind", _WIND_KEYS)
    wind = Wind(
        mean_speed_mps=ctx.number(wd, "mean_speed_mps", "wind", 0.0, 0.0, 30.0),
        direction_rad=ctx.number(wd, "direction_rad", "wind", 0.0, -2 * math.pi, 2 * math.pi),
        gust_rms_mps2=ctx.number(wd, "gust_rms_mps2", "wind", 0.0, 0.0, 20.0),
        turbulence_rms_mps2=ctx.number(wd, "turbulence_rms_mps2", "wind", 0.0, 0.0, 20.0),
        correlation_time_s=ctx.number(wd, "correlation_time_s", "wind", 1.0, 0.0, 100.0, lo_open=True),
    )

    base_dir = source.parent if source else Path.cwd()
    faces: list[Face] = []

    if "floor" in data:
        fl = ctx.table(data["floor"], "floor", _FLOOR_KEYS)
        sx, sy = ctx.vector(fl, "size_m", "floor", 2, None, positive=True)
        cx, cy = ctx.vector(fl, "center_m", "floor", 2, (0.0, 0.0))
        z = ctx.number(fl, "height_m", "floor", 0.0)
        tex = _texture(ctx, fl.get("texture"), "floor.texture", base_dir)
        n = np.array([0.0, 0.0, 1.0])
        u = np.array([0.0, 1.0, 0.0])
        faces.append(
            _face(ctx.string(fl, "name", "floor", "floor"), np.array([cx, cy, z]), u, n, (sy, sx), tex, False, lighting)
        )

    planes = data.get("plane", [])
    if not isinstance(planes, list):
        raise ctx.fail("plane", "must be an array of tables: write [[plane]]")
    for i, raw in enumerate(planes):
        where = f"plane[{i}]"
        pl = ctx.table(raw, where, _PLANE_KEYS)
        centre = np.array(ctx.vector(pl, "center_m", where, 3, None))
        w, h = ctx.vector(pl, "size_m", where, 2, None, positive=True)
        yaw = ctx.number(pl, "yaw_rad", where, 0.0, -2 * math.pi, 2 * math.pi)
        pitch = ctx.number(pl, "pitch_rad", where, 0.0, -math.pi / 2, math.pi / 2)
        n = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
        u = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        tex = _texture(ctx, pl.get("texture"), f"{where}.texture", base_dir)
        two = ctx.boolean(pl, "two_sided", where, True)
        faces.append(_face(ctx.string(pl, "name", where, where), centre, u, n, (w, h), tex, two, lighting))

    boxes = data.get("box", [])
    if not isinstance(boxes, list):
        raise ctx.fail("box", "must be an array of tables: write [[box]]")
    for i, raw in enumerate(boxes):
        where = f"box[{i}]"
        bx = ctx.table(raw, where, _BOX_KEYS)
        box_name = ctx.string(bx, "name", where, where)
        centre = np.array(ctx.vector(bx, "center_m", where, 3, None))
        size = ctx.vector(bx, "size_m", where, 3, None, positive=True)
        yaw = ctx.number(bx, "yaw_rad", where, 0.0, -2 * math.pi, 2 * math.pi)
        inward = ctx.boolean(bx, "inward", where, False)
        omit = bx.get("omit", [])
        if not isinstance(omit, list) or any(f not in _BOX_FACE_NAMES for f in omit):
            raise ctx.fail(f"{where}.omit", f"{omit!r} must be a list of face names from {list(_BOX_FACE_NAMES)}")
        overrides = bx.get("faces", {})
        ctx.table(overrides, f"{where}.faces", dict.fromkeys(_BOX_FACE_NAMES, "-"))
        if "texture" not in bx and set(_BOX_FACE_NAMES) - set(omit) - set(overrides):
            raise ctx.fail(f"{where}.texture", "missing (needed by the faces without an entry in 'faces')")
        default_tex = bx.get("texture")
        for fname, n, u, (w, h), offset in _box_faces(yaw, size):
            if fname in omit:
                continue
            key = f"{where}.faces.{fname}" if fname in overrides else f"{where}.texture"
            tex = _texture(ctx, overrides.get(fname, default_tex), key, base_dir)
            if inward:
                n, u = -n, -u
            faces.append(_face(f"{box_name}{fname}", centre + offset, u, n, (w, h), tex, False, lighting))

    return Scene(
        name=name,
        description=description,
        faces=tuple(faces),
        background=background,
        lighting=lighting,
        wind=wind,
        start_position_m=(start_pos[0], start_pos[1], start_pos[2]),
        start_yaw_rad=start_yaw,
        takeoff_height_m=takeoff_h,
        fast_keypoints=band,
        path=source,
    )


def _box_faces(
    yaw: float, size: tuple[float, ...]
) -> list[tuple[str, FloatArray, FloatArray, tuple[float, float], FloatArray]]:
    """(name, outward normal, texture-right axis, (width, height), centre offset) of a box's six faces."""
    sx, sy, sz = size
    ex = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    ey = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    ez = np.array([0.0, 0.0, 1.0])
    return [
        ("+x", ex, ey, (sy, sz), ex * sx / 2),
        ("-x", -ex, -ey, (sy, sz), -ex * sx / 2),
        ("+y", ey, -ex, (sx, sz), ey * sy / 2),
        ("-y", -ey, ex, (sx, sz), -ey * sy / 2),
        ("+z", ez, ey, (sy, sx), ez * sz / 2),
        ("-z", -ez, ey, (sy, sx), -ez * sz / 2),
    ]


def _face(
    name: str,
    centre: FloatArray,
    u: FloatArray,
    n: FloatArray,
    size: tuple[float, float],
    tex: TextureSpec,
    two_sided: bool,
    lighting: Lighting,
) -> Face:
    v = np.cross(u, n)
    w, h = size
    origin = centre - 0.5 * w * u - 0.5 * h * v

    def t3(a: FloatArray) -> tuple[float, float, float]:
        return (float(a[0]), float(a[1]), float(a[2]))

    return Face(name, t3(origin), t3(u), t3(v), (w, h), tex, two_sided, lighting.shade(n, two_sided))


def _texture(ctx: _Ctx, raw: Any, where: str, base_dir: Path) -> TextureSpec:
    if raw is None:
        raise ctx.fail(where, "missing (a texture name or { name = ..., repeat_m = ... })")
    if isinstance(raw, str):
        raw = {"name": raw}
    tbl = ctx.table(raw, where, _TEXTURE_KEYS)
    if "name" not in tbl:
        raise ctx.fail(f"{where}.name", "missing")
    name = ctx.string(tbl, "name", where, "")
    if name.startswith("file:"):
        p = Path(name[5:])
        p = p if p.is_absolute() else base_dir / p
        if not p.is_file():
            raise ctx.fail(f"{where}.name", f"{name!r}: texture file {p} does not exist")
        name = f"file:{p}"
        aspect = textures.load_texture_file(p)[1]
    else:
        try:
            aspect = textures.texture_aspect(name)
        except textures.TextureError as exc:
            raise ctx.fail(f"{where}.name", str(exc)) from None
    repeat: tuple[float, float] | None = None
    if "repeat_m" in tbl:
        r = tbl["repeat_m"]
        if isinstance(r, int | float) and not isinstance(r, bool):
            if not (math.isfinite(r) and r > 0):
                raise ctx.fail(f"{where}.repeat_m", f"{r!r} [m] must be > 0 m")
            repeat = (float(r), float(r) * aspect)
        else:
            rw, rh = ctx.vector(tbl, "repeat_m", where, 2, None, positive=True)
            repeat = (rw, rh)
    offset = ctx.vector(tbl, "offset_m", where, 2, (0.0, 0.0))
    return TextureSpec(
        name=name,
        repeat_m=repeat,
        offset_m=(offset[0], offset[1]),
        contrast=ctx.number(tbl, "contrast", where, 1.0, 0.0, 10.0),
        brightness=ctx.number(tbl, "brightness", where, 0.0, -255.0, 255.0),
    )


# --- what the drone's downward sensors see -------------------------------------------------------------------------

UNTEXTURED = frozenset({"plain"})  # textures the bottom camera cannot track (optical-flow dropouts)


def floor_functions(scene: Scene) -> tuple[Callable[[float, float], float], Callable[[float, float], float]]:
    """(height, texture quality) of what lies under (x, y) [m, world]: the highest up-facing horizontal face (floor,
    box tops, tables) — so the simulated ultrasound steps when the drone flies over a box — and 1.0 for a
    textured surface, 0.1 for an untextured one (the bottom camera then loses the speed)."""
    ups = []
    for f in scene.faces:
        n = f.normal
        if n[2] > 0.99:  # facing up
            o, u, v = (np.asarray(a, dtype=np.float64) for a in (f.origin_m, f.u_axis, f.v_axis))
            quality = 0.1 if f.texture.name in UNTEXTURED else 1.0
            ups.append((o, u, v, f.size_m, quality))

    def under(x: float, y: float) -> tuple[float, float]:
        best_h, best_q = 0.0, 1.0
        p = np.array([x, y, 0.0])
        for o, u, v, (w, h), q in ups:
            rel = p - o
            s, t = rel[0] * u[0] + rel[1] * u[1], rel[0] * v[0] + rel[1] * v[1]
            if 0.0 <= s <= w and 0.0 <= t <= h and o[2] >= best_h - 1e-9:
                best_h, best_q = float(o[2]), q
        return best_h, best_q

    return (lambda x, y: under(x, y)[0]), (lambda x, y: under(x, y)[1])
