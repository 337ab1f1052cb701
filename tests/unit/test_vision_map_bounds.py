"""A bounded map for long hovers (issue 6): keyframe culling (ORB-SLAM's redundancy rule and the hard cap), the
tracker's point statistics (`vision/stats`) culling the points it never finds (PTAM's bad points), and the tracker
applying the culled maps while it tracks (mapsync). The long hovers are `services.vision.hover.hover_run`: the real
TrackerCore and MapperCore on rendered college-room frames, their messages through MessagePack."""

from __future__ import annotations

import copy
from types import SimpleNamespace

import numpy as np
import pytest

from schemas.codec import decode, encode
from schemas.map_update import MapUpdate
from schemas.point_stats import PointStats
from services.vision.bundle import global_bundle_adjust
from services.vision.camera import FovCamera
from services.vision.core import TrackerCore
from services.vision.hover import hover_run
from services.vision.map import Keyframe, Map
from services.vision.mapper import Mapper
from services.vision.mapper_config import MapperConfig
from services.vision.mapper_core import MapperCore
from services.vision.mapsync import apply_update, map_to_update
from services.vision.synthetic import ba_truth_map

CAM = FovCamera.ardrone2_front()


# --- long hovers ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def hover():
    """2 minutes of hover, a keyframe forced every second (120), statistics every second; one frame a second (the
    hover wanders a few mm between them: tracked as at 30 Hz, and the mapper's time dominates anyway)."""
    return hover_run(120.0, frame_rate_hz=1.0, keyframe_every_s=1.0, stats_every_s=1.0, idle_every_s=20.0)


def test_two_minute_hover_with_a_keyframe_every_second_keeps_the_map_bounded(hover) -> None:
    r = hover
    cfg = MapperConfig()
    kfs = [s.mapper_keyframes for s in r.samples]
    pts = [s.mapper_points for s in r.samples]
    print(f"\n{r.keyframes_requested} keyframes forced, {r.keyframes_culled} culled: keyframes max {max(kfs)}, end "
          f"{kfs[-1]}; points start {pts[0]}, end {pts[-1]}; RMS first 20 s {r.rms_mm(first_s=20, rate_hz=1):.2f} mm, "
          f"last 20 s {r.rms_mm(last_s=20, rate_hz=1):.2f} mm; mapper {np.median(r.keyframe_ms):.0f} ms per "
          f"keyframe; {r.wall_s:.1f} s")  # fmt: skip
    assert r.keyframes_requested >= 118
    assert max(kfs) <= cfg.max_keyframes and max(kfs) <= 8  # far below the cap: the redundancy rule did it
    assert r.keyframes_culled >= r.keyframes_requested - 8
    half = len(pts) // 2
    assert max(pts[half:]) <= max(pts[:half])  # no growth either
    for s in r.samples:  # the tracker's mirror follows, and it holds no image of a keyframe the map dropped
        assert s.tracker_keyframes == s.mapper_keyframes and s.tracker_points == s.mapper_points
        assert s.tracker_store <= s.mapper_keyframes + 1
    assert r.lost_frames == 0  # the culled maps were applied between frames without losing track
    first, last = r.rms_mm(first_s=20, rate_hz=1), r.rms_mm(last_s=20, rate_hz=1)
    assert last < 10.0 and last <= 1.5 * first + 1.0  # accuracy unchanged


def test_the_hard_cap_alone_bounds_the_keyframes() -> None:
    """Without the redundancy rule the map grows by one keyframe a second up to `max_keyframes`, then stays."""
    cfg = MapperConfig(keyframe_culling=False, max_keyframes=6)
    r = hover_run(14.0, frame_rate_hz=2.0, keyframe_every_s=1.0, idle_every_s=100.0, mapper_config=cfg)
    kfs = [s.mapper_keyframes for s in r.samples]
    assert kfs[:3] == [3, 4, 5] and max(kfs) == 6 and kfs[-1] == 6, kfs
    assert r.keyframes_culled == r.keyframes_requested + 2 - 6  # 2 init keyframes
    assert r.lost_frames == 0 and r.rms_mm() < 10.0


def test_bad_points_are_culled_once_the_tracker_statistics_arrive() -> None:
    """40 points at half their depth (wrong: never found where the tracker searches them), no keyframes: without
    the tracker's reports they stay; with them they go from the mapper's map and the tracker's mirror (all but those
    not yet searched `cull_min_attempts` times), and the tracker never lost track meanwhile."""
    cfg = MapperConfig()
    kw = dict(frame_rate_hz=4.0, keyframe_every_s=1e6, idle_every_s=1e6, bad_points=40)
    blind = hover_run(12.0, stats_every_s=1e6, **kw)  # type: ignore[arg-type]
    assert len(blind.injected) == 40 and blind.injected_left == 40 and blind.cull_updates == 0
    r = hover_run(12.0, stats_every_s=1.0, **kw)  # type: ignore[arg-type]
    print(f"\n{len(r.injected)} injected, {r.injected_left} left ({r.injected_in_tracker} in the tracker), "
          f"{r.points_culled} points culled in all, {r.cull_updates} cull updates")  # fmt: skip
    assert r.injected_left <= 0.3 * len(r.injected) and r.injected_in_tracker == r.injected_left
    for found, attempted in r.injected_counts.values():  # left: not searched often enough yet (or found)
        assert attempted < cfg.cull_min_attempts or found >= cfg.cull_min_found_ratio * attempted
    assert r.cull_updates >= 1 and r.lost_frames == 0 and r.rms_mm() < 10.0


# --- keyframe culling on an exact synthetic map -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def exact_map() -> Map:
    """8 keyframes 10 cm apart looking into the same volume, 800 points measured exactly in every keyframe that sees
    them: most keyframes are redundant."""
    return ba_truth_map(np.random.default_rng(3), n_kf=8, n_points=800)


def test_redundant_keyframes_are_culled_but_never_the_first_or_the_newest(exact_map) -> None:
    m = copy.deepcopy(exact_map)
    sources_before = {pid: p.source_kf for pid, p in m.points.items()}
    mp = Mapper(m)
    red = mp.keyframe_redundancy()
    assert max(red.values()) >= 0.9
    v = m.version
    removed, n_points = mp.cull_keyframes()
    assert removed and 0 in m.keyframes and {5, 6, 7} <= set(m.keyframes) and m.version > v
    assert not set(removed) & set(m.keyframes)
    red = mp.keyframe_redundancy()
    assert all(red[k] < 0.9 for k in mp.cullable_keyframes())  # what is left of the cullable ones is needed
    resourced = 0
    for pid, p in m.points.items():
        live = [k for k in p.observations if k in m.keyframes]
        assert len(live) == len(p.observations) >= 2 and p.source_kf in p.observations
        np.testing.assert_array_equal(p.source_uv, p.observations[p.source_kf])
        resourced += p.source_kf != sources_before[pid]
    assert resourced > 0  # points whose source keyframe went have a patch from an observing keyframe
    assert len(m.points) == len(exact_map.points) - n_points
    # Bundle adjustment still works on the culled map, with the first keyframe held (the gauge) and the scale kept.
    b = min(k for k in m.keyframes if k != 0)
    d = np.linalg.norm(m.keyframes[b].centre - m.keyframes[0].centre)
    T0 = m.keyframes[0].T_world_cam.copy()
    res = global_bundle_adjust(m)
    assert not res.aborted and res.n_adjustable == len(m.keyframes) - 1 and res.final_inlier_rms_px < 1e-3
    np.testing.assert_array_equal(m.keyframes[0].T_world_cam, T0)
    assert abs(np.linalg.norm(m.keyframes[b].centre - m.keyframes[0].centre) - d) < 1e-9


def test_the_cap_removes_the_most_redundant_and_culling_off_removes_nothing(exact_map) -> None:
    m = copy.deepcopy(exact_map)
    removed, _ = Mapper(m, MapperConfig(keyframe_culling=False, max_keyframes=10000)).cull_keyframes()
    assert removed == [] and len(m.keyframes) == 8
    mp = Mapper(m, MapperConfig(keyframe_culling=False, max_keyframes=5, keyframe_keep_newest=3))
    red = mp.keyframe_redundancy()
    first = max(mp.cullable_keyframes(), key=lambda k: (red[k], -k))
    removed, _ = mp.cull_keyframes()
    assert len(m.keyframes) == 5 and removed[0] == first and {0, 5, 6, 7} <= set(m.keyframes)
    with pytest.raises(ValueError, match="fixed"):
        m.remove_keyframe(0)
    with pytest.raises(KeyError):
        m.remove_keyframe(99)
    with pytest.raises(ValueError, match="max_keyframes"):
        MapperConfig(max_keyframes=3, keyframe_keep_newest=3)


def test_the_tracker_mirror_follows_a_culled_map_and_drops_the_images(exact_map) -> None:
    """A keyframe-culling snapshot through MessagePack: the mirror drops the keyframe, re-sourced points carry their
    new patch source, statistics survive; TrackerCore forgets the images of keyframes the map no longer has but
    keeps one still in flight (newer than the map's newest)."""
    m = copy.deepcopy(exact_map)
    img = np.zeros((CAM.height, CAM.width), np.uint8)
    core = TrackerCore(CAM)
    core.store = {k: Keyframe(k, kf.T_world_cam.copy(), CAM, [img]) for k, kf in m.keyframes.items()}
    core.store[8] = Keyframe(8, np.eye(4), CAM, [img])  # a candidate the mapper has not added yet
    core.on_map(decode(encode(map_to_update(m, 1)), MapUpdate))
    pid = next(p.id for p in m.points.values() if p.source_kf == 1)
    core.map.points[pid].n_found, core.map.points[pid].n_attempted = 4, 9
    m.remove_keyframe(1)
    core.on_map(decode(encode(map_to_update(m, 2)), MapUpdate))
    assert 1 not in core.map.keyframes and 1 not in core.store and 8 in core.store
    assert set(core.map.points) == set(m.points)
    q = core.map.points[pid]
    assert q.source_kf == m.points[pid].source_kf != 1
    np.testing.assert_allclose(q.source_uv, m.points[pid].source_uv)
    assert (q.n_found, q.n_attempted) == (4, 9)
    mirror = Map()
    assert apply_update(mirror, map_to_update(m, 3), core.store) == 0  # every patch source is held


# --- statistics: tracker -> mapper ----------------------------------------------------------------------------------


def _res(attempted: list[int], found: list[int]) -> SimpleNamespace:
    return SimpleNamespace(attempted_ids=np.array(attempted, np.int64), found=SimpleNamespace(ids=np.array(found)))


def test_the_tracker_reports_counts_since_its_last_report() -> None:
    core = TrackerCore(CAM)
    assert core.point_stats(0) is None
    core._count(_res([1, 2, 3], [1, 3]), 1_000_000_000)  # type: ignore[arg-type]
    core._count(_res([1, 3, 7], [1]), 1_500_000_000)  # type: ignore[arg-type]
    s = core.point_stats(2_000_000_000)
    assert s is not None and s.frames == 2 and abs(s.period_s - 1.0) < 1e-9 and s.reset_counter == 0
    assert dict(zip(s.point_ids, zip(s.found, s.attempted, strict=True), strict=True)) == {
        1: (2, 2), 2: (0, 1), 3: (1, 2), 7: (0, 1)
    }  # fmt: skip
    assert core.point_stats(3_000_000_000) is None  # nothing since
    core._count(_res([1], [1]), 3_100_000_000)  # type: ignore[arg-type]
    core.map.reset_counter = 1  # the map was reset before the report: those counts are worthless
    assert core.point_stats(4_000_000_000) is None


def test_lost_frames_are_not_counted() -> None:
    """A lost frame searched from a wrong pose: its misses must not make the map's points look bad (a covered lens
    for a second would otherwise cull the whole map)."""
    import dataclasses

    core = TrackerCore(CAM)
    core.state = "tracking"
    core.map.keyframes[0] = Keyframe(0, np.eye(4), CAM, [np.zeros((CAM.height, CAM.width), np.uint8)])
    core.map.add_point([0.0, 0.0, 3.0], 0, 0, [320.0, 180.0])
    lost = core.tracker._lost_result(np.eye(4), 0, 0)
    lost.attempted_ids = np.array([0], np.int64)
    results = iter([lost, dataclasses.replace(lost, quality="poor")])
    core.tracker.track = lambda *a, **k: next(results)  # type: ignore[method-assign]
    image = np.zeros((CAM.height, CAM.width), np.uint8)
    core.on_frame(image, 1_000_000_000, 1)  # lost: not counted
    assert core.point_stats(1_100_000_000) is None
    core.on_frame(image, 1_200_000_000, 2)  # poor: counted
    s = core.point_stats(1_300_000_000)
    assert s is not None and (s.point_ids, s.found, s.attempted, s.frames) == ([0], [0], [1], 1)


def test_the_mapper_adds_the_reports_and_culls_at_the_threshold(exact_map) -> None:
    mc = MapperCore(CAM, MapperConfig(cull_min_attempts=20, cull_min_found_ratio=0.3))
    mc.map = copy.deepcopy(exact_map)
    mc.mapper = Mapper(mc.map, mc.mapper_config)
    bad, good = sorted(mc.map.points)[:3], sorted(mc.map.points)[3:6]
    ids = [*bad, *good, 10**9]  # and an id the map does not have (removed since)

    def report(n: int, reset: int = 0) -> PointStats:
        return PointStats(reset_counter=reset, point_ids=ids, found=[0] * 3 + [n] * 3 + [0], attempted=[n] * 7)

    assert mc.on_stats(report(10, reset=5)) is None and mc.stats.stats_ignored == 1  # another map's counts
    assert mc.on_stats(report(10)) is None  # 10 searches: not trusted yet
    assert all(mc.map.points[i].n_attempted == 10 for i in bad)
    up = mc.on_stats(report(10))  # 20 in all, none found: bad
    assert up is not None and up.event == "cull" and mc.stats.points_culled == 3
    assert not set(bad) & set(up.point_ids) and set(good) <= set(up.point_ids)
    assert up.version == mc.map.version
