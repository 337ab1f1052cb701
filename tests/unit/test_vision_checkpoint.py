"""The visual map's checkpoint (services/vision/checkpoint.py): written and read back it is the same map (keyframe
images bit for bit, poses, points with patch sources, normals, observations and counts, version, reset counter); a
checkpoint of another drone or camera, a stale one and a corrupt one are refused with a log line (never an
exception); the mapper core and the tracker core resume from it in the same frame with the same reset counter."""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np
import pytest

from services.vision import checkpoint
from services.vision.camera import FovCamera
from services.vision.checkpoint import Identity, read_checkpoint, snapshot_map, write_snapshot
from services.vision.core import TrackerCore
from services.vision.init import build_keyframe
from services.vision.map import Keyframe, Map
from services.vision.mapper_core import MapperCore
from services.vision.mapsync import map_to_update
from services.vision.se3 import exp_so3, make_pose

CAMERA = FovCamera.ardrone2_front()
IDENTITY = Identity.of("ardrone", CAMERA)


def _image(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (CAMERA.height // 8, CAMERA.width // 8), dtype=np.uint8)
    return np.kron(small, np.ones((8, 8), dtype=np.uint8))  # blocky texture: corners to detect


def _make(kid: int, image: np.ndarray, T: np.ndarray, frame_number: int, t_ns: int) -> Keyframe:
    return build_keyframe(kid, image, T, CAMERA, frame_number=frame_number, t_sample_ns=t_ns)


def _map() -> Map:
    """Three keyframes (the first fixed, the second with a rotation prior) and 40 points seen by two or three."""
    rng = np.random.default_rng(1)
    m = Map(reset_counter=3, scale_metric=True)
    for k in range(3):
        T = make_pose(exp_so3(rng.normal(0, 0.05, 3)), [0.1 * k, 0.0, 0.02 * k])
        kf = build_keyframe(10 + k, _image(k), T, CAMERA, fixed=k == 0, frame_number=100 + k, t_sample_ns=10**9 * k)
        if k == 1:
            kf.rotation_prior = (exp_so3(np.array([0.01, 0.02, 0.03])), 0.004)
        m.add_keyframe(kf)
    for i in range(40):
        p = m.add_point(rng.normal(0, 1, 3) + np.array([0.0, 0.0, 3.0]), 10 + i % 3, i % 2, rng.uniform(0, 300, 2),
                        normal_world=rng.normal(0, 1, 3), point_id=5 + 2 * i)  # fmt: skip
        for k in range(3 if i % 4 else 2):
            p.observations[10 + k] = rng.uniform(0, 600, 2)
        p.n_found, p.n_attempted = i, 2 * i
    m.version = 77
    return m


def test_round_trip_gives_the_same_map(tmp_path: Path) -> None:
    m = _map()
    path = tmp_path / "map.npz"
    write_snapshot(path, snapshot_map(m, IDENTITY, "abc123", time.time_ns()))
    assert not (tmp_path / "map.npz.tmp").exists()
    ck = read_checkpoint(path, IDENTITY, _make)
    assert ck is not None and ck.map_uuid == "abc123" and 0.0 <= ck.age_s < 5.0
    r = ck.map
    assert (r.reset_counter, r.version, r.scale_metric) == (3, 77, True)
    assert (r._next_kf, r._next_point) == (m._next_kf, m._next_point)
    assert sorted(r.keyframes) == [10, 11, 12]
    for k, kf in m.keyframes.items():
        rk = r.keyframes[k]
        assert np.array_equal(rk.pyramid[0], kf.pyramid[0])  # PNG: lossless
        assert len(rk.pyramid) == len(kf.pyramid) and np.array_equal(rk.pyramid[-1], kf.pyramid[-1])
        np.testing.assert_array_equal(rk.T_world_cam, kf.T_world_cam)
        assert (rk.fixed, rk.frame_number, rk.t_sample_ns) == (kf.fixed, kf.frame_number, kf.t_sample_ns)
        assert len(rk.corners[0].uv) == len(kf.corners[0].uv)
    assert r.keyframes[10].rotation_prior is None and r.keyframes[12].rotation_prior is None
    rp = r.keyframes[11].rotation_prior
    assert rp is not None and rp[1] == 0.004
    np.testing.assert_array_equal(rp[0], exp_so3(np.array([0.01, 0.02, 0.03])))
    assert sorted(r.points) == sorted(m.points)
    for pid, p in m.points.items():
        q = r.points[pid]
        np.testing.assert_array_equal(q.p_world, p.p_world)
        np.testing.assert_array_equal(q.source_uv, p.source_uv)
        np.testing.assert_array_equal(q.normal_world, p.normal_world)
        assert (q.source_kf, q.source_level, q.n_found, q.n_attempted) == (p.source_kf, p.source_level, p.n_found,
                                                                           p.n_attempted)  # fmt: skip
        assert sorted(q.observations) == sorted(p.observations)
        for k, uv in p.observations.items():
            np.testing.assert_array_equal(q.observations[k], uv)
    # The snapshot the mapper would publish is the same message.
    assert map_to_update(r, 5) == map_to_update(m, 5)


def test_an_empty_map_keeps_its_reset_counter(tmp_path: Path) -> None:
    path = tmp_path / "map.npz"
    write_snapshot(path, snapshot_map(Map(reset_counter=4, version=9), IDENTITY, "", time.time_ns()))
    ck = read_checkpoint(path, IDENTITY, _make)
    assert ck is not None and not ck.map.keyframes and not ck.map.points and ck.map.reset_counter == 4
    core = MapperCore(CAMERA)
    core.resume(ck)
    assert core.mapper is None and core.snapshot(0) is None
    assert core._reset_counter == 4  # the next initialisation is map 5, never one fusion has aligned


def _written(tmp_path: Path) -> Path:
    path = tmp_path / "map.npz"
    write_snapshot(path, snapshot_map(_map(), IDENTITY, "abc123", time.time_ns()))
    return path


@pytest.mark.parametrize(
    ("identity", "why"),
    [
        (Identity.of("drone2", CAMERA), "drone 'ardrone'"),
        (Identity.of("ardrone", FovCamera.from_normalised(640, 360, 0.8, 1.4, 0.5, 0.5, 0.9)), "another camera"),
    ],
)
def test_another_runs_checkpoint_is_refused(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, identity: Identity, why: str
) -> None:
    path = _written(tmp_path)
    with caplog.at_level(logging.WARNING):
        assert read_checkpoint(path, identity, _make) is None
    assert why in caplog.text and "starting with an empty map" in caplog.text


def test_a_stale_checkpoint_is_refused_and_touching_keeps_it_fresh(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = _written(tmp_path)
    old_ns = time.time_ns() - round(2 * checkpoint.RESUME_WITHIN_S * 1e9)
    os.utime(path, ns=(old_ns, old_ns))
    with caplog.at_level(logging.WARNING):
        assert read_checkpoint(path, IDENTITY, _make) is None
    assert "stale" in caplog.text
    checkpoint.touch(path)
    assert read_checkpoint(path, IDENTITY, _make) is not None


@pytest.mark.parametrize("damage", ["garbage", "truncated", "flipped", "empty"])
def test_a_corrupt_checkpoint_is_refused_not_raised(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, damage: str
) -> None:
    path = _written(tmp_path)
    data = bytearray(path.read_bytes())
    if damage == "garbage":
        data = bytearray(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    elif damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "flipped":  # inside the stored arrays (np.savez stores them uncompressed): bytes change meaning
        for i in range(len(data) // 3, len(data) * 2 // 3, 97):
            data[i] ^= 0xFF
    else:
        data = bytearray()
    path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        ck = read_checkpoint(path, IDENTITY, _make)
    if ck is None:
        assert "ignoring the vision map checkpoint" in caplog.text
    else:  # flipped bytes inside an image's pixels can still decode: the map must at least be whole
        assert damage == "flipped" and all(p.source_kf in ck.map.keyframes for p in ck.map.points.values())


def test_missing_file_is_no_checkpoint(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        assert read_checkpoint(tmp_path / "none.npz", IDENTITY, _make) is None
    assert not caplog.text


def test_mapper_and_tracker_resume_the_same_map(tmp_path: Path) -> None:
    m = _map()
    path = tmp_path / "map.npz"
    write_snapshot(path, snapshot_map(m, IDENTITY, "abc123", time.time_ns()))
    mapper_ck = read_checkpoint(path, IDENTITY, _make)
    assert mapper_ck is not None
    mapper = MapperCore(CAMERA)
    mapper.resume(mapper_ck)
    assert mapper.mapper is not None and mapper.map_uuid == "abc123"
    assert not mapper.mapper.needs_global_ba()  # no full solve just for restarting
    up = mapper.snapshot(123)
    assert up is not None and up.event == "snapshot" and up.reset_counter == 3 and up.version == 77
    assert len(up.point_ids) == 40 and up.keyframe_ids == [10, 11, 12]

    tracker = TrackerCore(CAMERA)

    def make(kid: int, image: np.ndarray, T: np.ndarray, frame_number: int, t_ns: int) -> Keyframe:
        return tracker.tracker.make_keyframe(kid, image, T, t_sample_ns=t_ns, frame_number=frame_number)

    tracker_ck = read_checkpoint(path, IDENTITY, make)
    assert tracker_ck is not None
    tracker.resume(tracker_ck.map, 123)
    assert tracker.state == "tracking" and tracker.map.reset_counter == 3 and tracker.map.version == 77
    assert sorted(tracker.store) == [10, 11, 12] and all(k.thumbnail is not None for k in tracker.store.values())
    assert sorted(tracker.map.points) == sorted(m.points)  # every point's patch source is in the store
    # The resumed mapper's snapshot keeps the mirror whole; the next candidate gets a new id.
    tracker.on_map(up)
    assert len(tracker.map.points) == 40 and tracker.state == "tracking"
    assert tracker._next_kf_id >= 13
    pose, _ = tracker.on_frame(_image(1), 10**9, 1)
    assert pose.reset_counter == 3 and pose.scale_status == "metric"


def test_writer_writes_the_newest_and_flushes_on_close(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "map.npz"
    w = checkpoint.CheckpointWriter(path, period_s=0.05)
    m = _map()
    w.submit(snapshot_map(m, IDENTITY, "one", time.time_ns()))
    m.version = 78
    w.submit(snapshot_map(m, IDENTITY, "two", time.time_ns()))
    w.close()
    ck = read_checkpoint(path, IDENTITY, _make)
    assert ck is not None and ck.map_uuid == "two" and ck.map.version == 78
