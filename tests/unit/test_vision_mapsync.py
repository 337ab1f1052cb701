"""The map snapshot the mapper publishes round-trips into the tracker's mirror (through MessagePack)."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.codec import decode, encode
from schemas.map_update import MapUpdate
from services.vision.camera import FovCamera
from services.vision.map import Keyframe, Map
from services.vision.mapsync import apply_update, map_to_update, pose_matrix, pose_msg
from services.vision.se3 import exp_se3


def _map() -> tuple[Map, dict[int, Keyframe]]:
    m = Map()
    cam = FovCamera.ardrone2_front()
    img = np.zeros((360, 640), np.uint8)
    store = {}
    for k in range(3):
        kf = Keyframe(m.new_keyframe_id(), exp_se3([0.1 * k, 0.02, 0, 0.01, 0.2 * k, 0.0]), cam, [img])
        m.add_keyframe(kf)
        store[kf.id] = kf
    rng = np.random.default_rng(1)
    for i in range(50):
        m.add_point(rng.normal(size=3) + np.array([0.0, 0.0, 3.0]), i % 3, i % 4, rng.uniform(0, 300, 2))
    return m, store


def test_pose_round_trip() -> None:
    T = exp_se3([0.3, -0.2, 1.0, 0.5, -1.2, 2.9])
    assert np.allclose(pose_matrix(pose_msg(T)), T, atol=1e-9)


def test_snapshot_rebuilds_the_mirror_and_keeps_statistics() -> None:
    m, store = _map()
    m.points[3].bad = True
    upd = decode(encode(map_to_update(m, 123)), MapUpdate)
    assert len(upd.point_ids) == 49 and 3 not in upd.point_ids
    mirror = Map()
    mirror_store = {k: Keyframe(k, np.eye(4), kf.camera, kf.pyramid) for k, kf in store.items()}
    assert apply_update(mirror, upd, mirror_store) == 0
    assert set(mirror.points) == set(upd.point_ids) and mirror.version == m.version
    for pid, p in mirror.points.items():
        src = m.points[pid]
        assert np.allclose(p.p_world, src.p_world) and p.source_kf == src.source_kf
        assert p.source_level == src.source_level and np.allclose(p.source_uv, src.source_uv)
        assert np.allclose(p.normal_world, src.normal_world)
    for k, kf in mirror.keyframes.items():
        assert np.allclose(kf.T_world_cam, m.keyframes[k].T_world_cam, atol=1e-9)
    mirror.points[5].n_found, mirror.points[5].n_attempted = 7, 9
    m.points[5].p_world = m.points[5].p_world + 0.01
    apply_update(mirror, map_to_update(m, 124), mirror_store)
    assert (mirror.points[5].n_found, mirror.points[5].n_attempted) == (7, 9)
    assert np.allclose(mirror.points[5].p_world, m.points[5].p_world)


def test_unknown_source_keyframes_are_dropped_and_resets_replace_everything() -> None:
    m, store = _map()
    mirror = Map()
    partial = {0: store[0], 1: store[1]}
    dropped = apply_update(mirror, map_to_update(m, 1), partial)
    assert dropped == sum(1 for p in m.points.values() if p.source_kf == 2) and 2 not in mirror.keyframes
    m.reset()
    apply_update(mirror, map_to_update(m, 2), partial)
    assert mirror.reset_counter == 1 and not mirror.points and not mirror.keyframes
    with pytest.raises(ValueError, match="patch sources"):
        apply_update(mirror, MapUpdate(point_ids=[1], points=[0.0, 0.0, 1.0]), partial)
