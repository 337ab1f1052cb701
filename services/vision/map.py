"""The visual map: keyframes and map points (PTAM's KeyFrame / MapPoint / Map), shared by tracker, mapper and init.

Pure data with a few array views; no bus. The mapper process owns the authoritative map; the tracker keeps a mirror
rebuilt from `vision/map` updates plus the images of the keyframes it sent.

Conventions: world (map) frame as in DESIGN.md (z up after gravity alignment, origin at the first keyframe);
`T_world_cam` maps camera coordinates (OpenCV: x right, y down, z forward) to world; pixel coordinates are level-0
pixels, pixel-centre convention (camera.py), unless a name says `_level`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from services.vision.camera import FovCamera, PinholeRadTanCamera
from services.vision.features import Corners
from services.vision.se3 import inverse

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]
Camera = FovCamera | PinholeRadTanCamera


@dataclass
class Keyframe:
    """One keyframe: pose, camera, image pyramid and its FAST corners per level."""

    id: int
    T_world_cam: FloatArray  # 4x4
    camera: Camera
    pyramid: list[Image]
    corners: list[Corners] = field(default_factory=list)  # per level, level pixels
    frame_number: int = 0
    t_sample_ns: int = 0
    thumbnail: npt.NDArray[np.float32] | None = None  # relocaliser's small blurred zero-mean image
    fixed: bool = False  # held fixed in bundle adjustment (the first keyframe)
    # (R_world_cam, 1-sigma [rad]) another sensor gave this keyframe's rotation (the navdata attitude at the second
    # init keyframe): bundle adjustment holds the rotation near it softly (bundle.py); None: free
    rotation_prior: tuple[FloatArray, float] | None = None

    @property
    def T_cam_world(self) -> FloatArray:
        return inverse(self.T_world_cam)

    @property
    def centre(self) -> FloatArray:
        """Camera centre in the world frame [m]."""
        c: FloatArray = self.T_world_cam[:3, 3].copy()
        return c


def new_keyframe(
    kf_id: int,
    T_world_cam: npt.ArrayLike,
    camera: Camera,
    pyramid: list[Image],
    corners: list[Corners],
    *,
    frame_number: int = 0,
    t_sample_ns: int = 0,
    fixed: bool = False,
    thumbnail: npt.NDArray[np.float32] | None = None,
) -> Keyframe:
    """A Keyframe with its own float64 copy of T_world_cam (the caller's array may change afterwards)."""
    return Keyframe(
        id=kf_id,
        T_world_cam=np.asarray(T_world_cam, dtype=np.float64).copy(),
        camera=camera,
        pyramid=pyramid,
        corners=corners,
        frame_number=frame_number,
        t_sample_ns=t_sample_ns,
        thumbnail=thumbnail,
        fixed=fixed,
    )


@dataclass
class MapPoint:
    """A 3D point with the keyframe patch it was made from and its observations."""

    id: int
    p_world: FloatArray  # (3,) [m]
    source_kf: int  # keyframe the patch comes from
    source_level: int  # pyramid level of the patch in the source keyframe
    source_uv: FloatArray  # (2,) level-0 px in the source keyframe
    normal_world: FloatArray  # (3,) unit; patch plane normal, pointing towards the source camera
    observations: dict[int, FloatArray] = field(default_factory=dict)  # keyframe id -> level-0 px measured there
    n_found: int = 0  # tracker statistics: times found / times searched
    n_attempted: int = 0
    bad: bool = False  # marked for removal by outlier culling


@dataclass
class Map:
    """Keyframes and points with a version (+1 per change) and a reset counter (+1 per reset)."""

    keyframes: dict[int, Keyframe] = field(default_factory=dict)
    points: dict[int, MapPoint] = field(default_factory=dict)
    version: int = 0
    reset_counter: int = 0
    scale_metric: bool = False  # the scale was fixed from a known baseline / the filter
    _next_kf: int = 0
    _next_point: int = 0

    # --- ids and changes --------------------------------------------------------------------------------------------
    def new_keyframe_id(self) -> int:
        i = self._next_kf
        self._next_kf += 1
        return i

    def add_keyframe(self, kf: Keyframe) -> None:
        if kf.id in self.keyframes:
            raise ValueError(f"keyframe {kf.id} already in the map")
        self.keyframes[kf.id] = kf
        self._next_kf = max(self._next_kf, kf.id + 1)
        self.version += 1

    def add_point(
        self,
        p_world: npt.ArrayLike,
        source_kf: int,
        source_level: int,
        source_uv: npt.ArrayLike,
        normal_world: npt.ArrayLike | None = None,
        point_id: int | None = None,
    ) -> MapPoint:
        """Add a point; the normal defaults to the unit vector from the point to the source camera centre."""
        if source_kf not in self.keyframes:
            raise KeyError(f"source keyframe {source_kf} not in the map")
        p = np.asarray(p_world, dtype=np.float64).reshape(3).copy()
        if normal_world is None:
            n = self.keyframes[source_kf].centre - p
        else:
            n = np.asarray(normal_world, dtype=np.float64).reshape(3).copy()
        n /= max(float(np.linalg.norm(n)), 1e-12)
        pid = self._next_point if point_id is None else int(point_id)
        if pid in self.points:
            raise ValueError(f"point {pid} already in the map")
        self._next_point = max(self._next_point, pid + 1)
        mp = MapPoint(
            pid, p, source_kf, int(source_level), np.asarray(source_uv, dtype=np.float64).reshape(2).copy(), n
        )
        self.points[pid] = mp
        self.version += 1
        return mp

    def remove_point(self, point_id: int) -> None:
        if self.points.pop(point_id, None) is not None:
            self.version += 1

    def remove_bad_points(self) -> int:
        bad = [i for i, p in self.points.items() if p.bad]
        for i in bad:
            del self.points[i]
        if bad:
            self.version += 1
        return len(bad)

    def remove_keyframe(self, kf_id: int, min_observations: int = 2) -> tuple[int, int]:
        """Remove a keyframe and its observations (keyframe culling). A point whose patch came from it is re-sourced
        to the observing keyframe whose camera centre is nearest the removed one (its measurement there becomes the
        patch centre, same pyramid level, same normal: the view most like the old source); a point left with fewer
        than `min_observations` observations is removed. Returns (points removed, points re-sourced)."""
        kf = self.keyframes.pop(kf_id, None)
        if kf is None:
            raise KeyError(f"keyframe {kf_id} not in the map")
        if kf.fixed:
            self.keyframes[kf_id] = kf
            raise ValueError(f"keyframe {kf_id} is fixed (the map's gauge): it is never removed")
        c = kf.centre
        removed: list[int] = []
        resourced = 0
        for pid, p in self.points.items():
            if p.observations.pop(kf_id, None) is None and p.source_kf != kf_id:
                continue
            live = [k for k in p.observations if k in self.keyframes]
            if len(live) < min_observations:
                removed.append(pid)
                continue
            if p.source_kf == kf_id:
                k = min(live, key=lambda k: float(np.linalg.norm(self.keyframes[k].centre - c)))
                p.source_kf = k
                p.source_uv = np.asarray(p.observations[k], dtype=np.float64).reshape(2).copy()
                resourced += 1
        for pid in removed:
            del self.points[pid]
        self.version += 1
        return len(removed), resourced

    def reset(self) -> None:
        """Throw everything away (the reset counter tells consumers that poses jump)."""
        self.keyframes.clear()
        self.points.clear()
        self.scale_metric = False
        self.reset_counter += 1
        self.version += 1

    # --- array views ------------------------------------------------------------------------------------------------
    def point_arrays(self) -> tuple[npt.NDArray[np.int64], FloatArray]:
        """(ids (N,), positions (N, 3) [m]) of the good points, in id order."""
        ids = np.array(sorted(i for i, p in self.points.items() if not p.bad), dtype=np.int64)
        if len(ids) == 0:
            return ids, np.zeros((0, 3))
        return ids, np.array([self.points[int(i)].p_world for i in ids])

    def nearest_keyframes(self, T_world_cam: npt.ArrayLike, n: int, exclude: int | None = None) -> list[int]:
        """Ids of the n keyframes whose camera centres are closest to the given pose's centre."""
        c = np.asarray(T_world_cam, dtype=np.float64)[:3, 3]
        ranked = sorted(
            (float(np.linalg.norm(kf.centre - c)), kid) for kid, kf in self.keyframes.items() if kid != exclude
        )
        return [kid for _, kid in ranked[:n]]
