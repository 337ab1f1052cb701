"""Map <-> `vision/map` messages: how the mapper process publishes its map and the tracker keeps a mirror of it.

The mapper owns the map. After every change it publishes a `MapUpdate` snapshot: point positions with each point's
patch source (keyframe id, pyramid level, level-0 pixel) and normal, and every keyframe's pose. The tracker holds the
images of the keyframes it sent as candidates (they never travel back), so `apply_update` rebuilds the mirror's
points and keyframe poses from the snapshot and keeps the keyframes' pyramids; the tracker's per-point statistics
(found/attempted) survive updates for points that stay. A snapshot with a higher reset counter replaces everything.
Culling travels the same way: a keyframe the mapper removed is missing from the snapshot's keyframe ids and leaves
the mirror (core.py then drops its stored image), its points arrive with their new patch source, and points the
mapper culled (from the tracker's `vision/stats`, or with a keyframe) are simply absent; the tracker keeps tracking
on the new mirror from the next frame.
Points whose source keyframe the tracker does not hold (it restarted) are dropped from the mirror and counted.
"""

from __future__ import annotations

import numpy as np

from schemas.geometry import Pose, Quat, Vec3
from schemas.map_update import MapUpdate
from services.vision.map import Keyframe, Map, MapPoint
from services.vision.se3 import make_pose


def pose_msg(T: np.ndarray) -> Pose:
    """4x4 T_a_b -> Pose."""
    from dronestab.rotations import quaternion_from_matrix

    w, x, y, z = quaternion_from_matrix(np.asarray(T, dtype=np.float64)[:3, :3])
    p = T[:3, 3]
    return Pose(position=Vec3(float(p[0]), float(p[1]), float(p[2])), orientation=Quat(w, x, y, z))


def quat_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> 3x3 rotation (normalised first)."""
    q = np.array([w, x, y, z], dtype=np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_matrix(p: Pose) -> np.ndarray:
    """Pose -> 4x4."""
    q = p.orientation
    return make_pose(quat_matrix(q.w, q.x, q.y, q.z), [p.position.x, p.position.y, p.position.z])


def map_to_update(m: Map, t_sample_ns: int, scale: float = 1.0) -> MapUpdate:
    """The full snapshot of a map (good points only)."""
    from dronestab.rotations import quaternion_from_matrix

    pts = [p for p in sorted(m.points.values(), key=lambda p: p.id) if not p.bad]
    kf_ids = sorted(m.keyframes)
    poses: list[float] = []
    for k in kf_ids:
        T = m.keyframes[k].T_world_cam
        poses += [float(v) for v in T[:3, 3]] + [float(v) for v in quaternion_from_matrix(T[:3, :3])]
    return MapUpdate(
        t_sample_ns=t_sample_ns,
        version=m.version,
        reset_counter=m.reset_counter,
        point_ids=[p.id for p in pts],
        points=[float(v) for p in pts for v in p.p_world],
        keyframe_ids=kf_ids,
        keyframe_poses=poses,
        scale=scale,
        point_source_kf=[p.source_kf for p in pts],
        point_source_level=[p.source_level for p in pts],
        point_source_uv=[float(v) for p in pts for v in p.source_uv],
        point_normals=[float(v) for p in pts for v in p.normal_world],
    )


def apply_update(mirror: Map, update: MapUpdate, store: dict[int, Keyframe]) -> int:
    """Make `mirror` match the snapshot, with keyframe images from `store` (id -> the Keyframe the tracker built).
    Returns the number of points dropped because their source keyframe is not in the store."""
    if update.reset_counter != mirror.reset_counter:
        mirror.keyframes.clear()
        mirror.points.clear()
        mirror.reset_counter = update.reset_counter
    poses = np.asarray(update.keyframe_poses, dtype=np.float64).reshape(-1, 7)
    keep_kfs: dict[int, Keyframe] = {}
    for kid, row in zip(update.keyframe_ids, poses, strict=True):
        kf = store.get(kid)
        if kf is None:
            continue
        kf.T_world_cam = make_pose(quat_matrix(*row[3:]), row[:3])
        keep_kfs[kid] = kf
    mirror.keyframes = keep_kfs
    if not update.point_source_kf and update.point_ids:
        raise ValueError("a vision/map update without patch sources cannot drive the tracker")
    xyz = np.asarray(update.points, dtype=np.float64).reshape(-1, 3)
    uv = np.asarray(update.point_source_uv, dtype=np.float64).reshape(-1, 2)
    nrm = np.asarray(update.point_normals, dtype=np.float64).reshape(-1, 3)
    old = mirror.points
    new: dict[int, MapPoint] = {}
    dropped = 0
    for i, pid in enumerate(update.point_ids):
        src = update.point_source_kf[i]
        if src not in keep_kfs:
            dropped += 1
            continue
        prev = old.get(pid)
        mp = MapPoint(pid, xyz[i].copy(), src, update.point_source_level[i], uv[i].copy(), nrm[i].copy())
        if prev is not None:
            mp.n_found, mp.n_attempted = prev.n_found, prev.n_attempted
        new[pid] = mp
    mirror.points = new
    mirror.version = update.version
    mirror._next_point = max([mirror._next_point, *[p + 1 for p in new]])
    mirror._next_kf = max([mirror._next_kf, *[k + 1 for k in keep_kfs]])
    return dropped
