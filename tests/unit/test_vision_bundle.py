"""Bundle adjustment (services/vision/bundle.py) on synthetic maps with known truth: accuracy to the noise floor, the
gauge (first keyframe and scale held), robustness to gross outliers, abort between iterations, local-BA timing."""

from __future__ import annotations

import copy
import time

import numpy as np
import pytest

from services.vision.bundle import bundle_adjust, global_bundle_adjust, local_bundle_adjust, local_keyframes
from services.vision.camera import FovCamera
from services.vision.map import Map
from services.vision.mapper_config import BundleConfig
from services.vision.se3 import inverse, transform
from services.vision.synthetic import ba_truth_map, perturb_map

CAMERA = FovCamera.ardrone2_front()
NOISE_PX = 0.5


def _truth_map(n_kf: int = 5, n_points: int = 1000, seed: int = 0) -> Map:
    """Keyframes 10 cm apart sideways (and a little up/forward), looking along world +x into a 2-4.5 m deep volume;
    every point observed (exactly) in every keyframe whose image it falls in. Keyframe 0 is fixed."""
    return ba_truth_map(np.random.default_rng(seed), n_kf, n_points, camera=CAMERA)


def _noisy(m: Map, noise_px: float, seed: int) -> Map:
    rng = np.random.default_rng(seed)
    out = copy.deepcopy(m)
    for p in out.points.values():
        for k in p.observations:
            p.observations[k] = p.observations[k] + rng.normal(0.0, noise_px, 2)
        p.source_uv = p.observations[p.source_kf].copy()
    return out


def _perturb(m: Map, seed: int, pose_m: float = 0.01, pose_deg: float = 0.5, point_m: float = 0.02) -> Map:
    """A perturbed copy: every non-fixed pose (keyframe 1's distance from keyframe 0 kept: it is the scale gauge)
    and every point."""
    out = copy.deepcopy(m)
    perturb_map(out, np.random.default_rng(seed), pose_m, pose_deg, point_m)
    return out


def _rms_vs(m: Map, reference: Map) -> float:
    """RMS reprojection error of `m`'s measurements against `reference`'s geometry (level-0 px)."""
    e = []
    for pid, p in m.points.items():
        q = reference.points[pid]
        for k, uv in p.observations.items():
            kf = reference.keyframes[k]
            e.append(np.linalg.norm(CAMERA.project(transform(kf.T_cam_world, q.p_world))[0] - uv))
    return float(np.sqrt(np.mean(np.square(e))))


def _pose_errors(m: Map, truth: Map) -> tuple[float, float]:
    """Largest keyframe position [m] and rotation [deg] error."""
    dp, dr = 0.0, 0.0
    for k, kf in m.keyframes.items():
        D = inverse(truth.keyframes[k].T_world_cam) @ kf.T_world_cam
        dp = max(dp, float(np.linalg.norm(kf.centre - truth.keyframes[k].centre)))
        dr = max(dr, float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))))
    return dp, dr


def _point_errors(m: Map, ref: Map) -> np.ndarray:
    return np.array([np.linalg.norm(p.p_world - ref.points[i].p_world) for i, p in m.points.items() if i in ref.points])


@pytest.fixture(scope="module")
def truth() -> Map:
    return _truth_map()


@pytest.fixture(scope="module")
def measured(truth: Map) -> Map:
    """The truth's geometry with 0.5 px noise on every measurement."""
    return _noisy(truth, NOISE_PX, seed=1)


@pytest.fixture(scope="module")
def optimum(measured: Map) -> Map:
    """The least-squares optimum for the noisy measurements: BA started at the true geometry."""
    m = copy.deepcopy(measured)
    global_bundle_adjust(m)
    return m


def test_global_ba_reaches_the_noise_floor_and_holds_the_gauge(truth: Map, measured: Map, optimum: Map):
    """Poses perturbed by ~1 cm / 0.5 deg, points by ~2 cm: BA brings the RMS reprojection error down to the noise
    floor: within 10 % of the truth's RMS against the same noisy measurements, once corrected for the degrees of
    freedom the fit absorbs (x sqrt(1 - dof / residuals): points seen twice absorb 3 of their 4 residuals). Keyframe 0
    does not move at all, the distance of keyframe 1 from keyframe 0 (the scale gauge) is kept, and poses/points come
    back to the truth: to the optimum reached from the truth itself (the points' errors vs truth are the
    triangulation noise of 0.5 px at 2-4.5 m over 10-40 cm baselines, ~3 cm)."""
    m = _perturb(measured, seed=2)
    rms_truth = _rms_vs(measured, truth)
    T0 = m.keyframes[0].T_world_cam.copy()
    d01 = np.linalg.norm(m.keyframes[1].centre - m.keyframes[0].centre)
    res = global_bundle_adjust(m)
    print(
        f"\nBA: RMS {res.initial_rms_px:.2f} -> {res.final_rms_px:.3f} px (truth {rms_truth:.3f} px), "
        f"{res.iterations} iterations ({res.huber_iterations} Huber + {res.tukey_iterations} Tukey), "
        f"{res.time_ms:.0f} ms, {res.n_points} points, {res.n_measurements} measurements"
    )
    dof = 3 * res.n_points + 6 * res.n_adjustable - 1  # the range prior takes one
    floor = rms_truth * np.sqrt(1.0 - dof / (2.0 * res.n_measurements))
    print(f"noise floor corrected for {dof} dof: {floor:.3f} px")
    assert res.initial_rms_px > 5 * rms_truth
    assert abs(res.final_rms_px - floor) <= 0.1 * floor
    assert res.final_rms_px < rms_truth
    assert res.scale_gauge == "range 0-1"
    assert np.array_equal(m.keyframes[0].T_world_cam, T0)
    assert abs(np.linalg.norm(m.keyframes[1].centre - m.keyframes[0].centre) - d01) < 1e-5
    dp, dr = _pose_errors(m, truth)
    assert dp < 2e-3 and dr < 0.05, (dp, dr)
    dp, dr = _pose_errors(m, optimum)
    assert dp < 2e-4 and dr < 5e-3, (dp, dr)
    common = [i for i in m.points if i in optimum.points]
    err_opt = np.array([np.linalg.norm(m.points[i].p_world - optimum.points[i].p_world) for i in common])
    assert np.median(err_opt) < 1e-3 and np.percentile(err_opt, 95) < 5e-3
    err = _point_errors(m, truth)
    assert np.median(err) < 0.05
    assert res.culled_points <= 0.01 * res.n_points
    assert not res.aborted


def test_huber_then_tukey_copes_with_gross_outliers(truth: Map, measured: Map, optimum: Map):
    """10 % of the measurements moved by 10-40 px: the estimate still comes back to the truth, and the culling
    afterwards drops (nearly) exactly those observations."""
    rng = np.random.default_rng(5)
    m = _perturb(measured, seed=3)
    rows = [(pid, k) for pid, p in m.points.items() for k in p.observations if k != p.source_kf]
    bad = set(map(tuple, np.array(rows)[rng.choice(len(rows), size=len(rows) // 10, replace=False)].tolist()))
    for pid, k in bad:
        d = rng.normal(size=2)
        m.points[pid].observations[k] = m.points[pid].observations[k] + d / np.linalg.norm(d) * rng.uniform(10, 40)
    res = global_bundle_adjust(m)
    print(
        f"\nBA with 10 % outliers: RMS {res.initial_rms_px:.1f} -> {res.final_rms_px:.1f} px (inliers "
        f"{res.final_inlier_rms_px:.3f} px), {res.culled_observations} observations culled of {len(bad)} outliers"
    )
    dp, dr = _pose_errors(m, truth)
    assert dp < 3e-3 and dr < 0.08, (dp, dr)
    err = _point_errors(m, optimum)
    assert np.median(err) < 5e-3
    assert res.final_inlier_rms_px < 1.1 * _rms_vs(measured, truth)
    remaining = sum(1 for pid, k in bad if pid in m.points and k in m.points[pid].observations)
    assert remaining <= 0.02 * len(bad)
    assert res.culled_observations <= 1.1 * len(bad)


def test_huber_only_is_biased_by_outliers_that_tukey_removes(measured: Map, optimum: Map):
    """The Tukey phase matters: with Huber alone the outliers still pull the solution (larger errors)."""
    rng = np.random.default_rng(7)
    base = _perturb(measured, seed=4)
    for p in base.points.values():
        for k in list(p.observations):
            if k != p.source_kf and rng.random() < 0.1:
                p.observations[k] = p.observations[k] + rng.uniform(8, 20, 2)  # one-sided: a bias
    huber = copy.deepcopy(base)
    both = copy.deepcopy(base)
    global_bundle_adjust(huber, config=BundleConfig(tukey_iterations=0, huber_iterations=20))
    global_bundle_adjust(both)
    e_h = float(np.median(_point_errors(huber, optimum)))
    e_b = float(np.median(_point_errors(both, optimum)))
    print(
        f"\nmedian point error vs the outlier-free optimum: Huber only {e_h * 1e3:.1f} mm, "
        f"Huber+Tukey {e_b * 1e3:.1f} mm"
    )
    assert e_b < 0.7 * e_h, (e_b, e_h)


def test_abort_between_iterations(measured: Map):
    """should_abort is polled before every LM iteration: returning True on the 3rd poll stops after 2 iterations;
    the partial result is written back and is better than the start."""
    m = _perturb(measured, seed=6)
    calls = []

    def should_abort() -> bool:
        calls.append(1)
        return len(calls) >= 3

    res = global_bundle_adjust(m, should_abort=should_abort)
    assert res.aborted
    assert res.iterations == 2
    assert res.final_rms_px < res.initial_rms_px


def test_local_ba_moves_only_the_local_window(truth: Map, measured: Map):
    """Local BA on keyframe 4 with 2 neighbours: keyframes 4, 3, 2 move; 0 and 1 (which see the same points) are held
    and are not written back; the held pair fixes the scale (no range prior)."""
    m = _perturb(measured, seed=8)
    before = {k: kf.T_world_cam.copy() for k, kf in m.keyframes.items()}
    cfg = BundleConfig(local_neighbours=2)
    assert local_keyframes(m, 4, 2) == [4, 3, 2]
    res = local_bundle_adjust(m, 4, config=cfg)
    assert res.n_adjustable == 3 and res.n_keyframes == 5
    assert res.scale_gauge == "held keyframes"
    for k in (0, 1):
        assert np.array_equal(m.keyframes[k].T_world_cam, before[k])
    for k in (2, 3, 4):
        assert not np.array_equal(m.keyframes[k].T_world_cam, before[k])
    assert res.final_rms_px < 0.5 * res.initial_rms_px


def test_no_adjustable_keyframe_is_a_no_op(measured: Map):
    m = copy.deepcopy(measured)
    res = bundle_adjust(m, [0])  # keyframe 0 is fixed
    assert res.n_points == 0 and res.iterations == 0


def test_local_ba_timing_5_keyframes_1000_points(measured: Map):
    """Timing printout (not asserted): local BA of the newest of 5 keyframes with ~1000 points (PTAM's window: it
    + 4 nearest; keyframe 0 held). Target <= 150 ms."""
    base = _perturb(measured, seed=9)
    times = []
    for _ in range(3):  # the machine is shared: report the best and the median of three
        m = copy.deepcopy(base)
        t0 = time.perf_counter()
        res = local_bundle_adjust(m, 4)
        times.append((time.perf_counter() - t0) * 1e3)
    print(
        f"\nlocal BA 5 keyframes x {res.n_points} points ({res.n_measurements} measurements): "
        f"best {min(times):.0f} ms, median {np.median(times):.0f} ms (target <= 150 ms), "
        f"{res.iterations} iterations ({res.huber_iterations} Huber + {res.tukey_iterations} Tukey), "
        f"RMS {res.initial_rms_px:.2f} -> {res.final_rms_px:.3f} px"
    )
    assert res.n_points >= 900
