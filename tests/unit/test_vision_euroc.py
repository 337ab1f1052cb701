"""Real images: map initialisation from the first cam0/cam1 frames of EuRoC V1_01 (euroc_v101_head in ../shared),
a stereo-style "known baseline" like the paper's 10 cm move, then tracking all 95 cam0 frames against that map.

Truth: the cameras' extrinsics T_BS (sensor.yaml) give cam1's pose relative to cam0 (the baseline, ~11 cm); the
ground truth gives the body pose, camera pose = T_world_body @ T_BS. The vehicle is almost still in these frames,
so tracking checks millimetre jitter on a real camera, not tracking under motion.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from services.vision.camera import PinholeRadTanCamera, parse_simple_yaml
from services.vision.init import Initialiser, InitResult
from services.vision.se3 import inverse, log_so3, make_pose


def _T_BS(path: Path) -> np.ndarray:
    f = parse_simple_yaml(path.read_text())
    block = f["T_BS"]
    assert isinstance(block, dict)
    data = block["data"]
    assert isinstance(data, list)
    return np.array(data, dtype=np.float64).reshape(4, 4)


def _quat_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    x, y, z, w = np.array([qx, qy, qz, qw]) / np.linalg.norm([qx, qy, qz, qw])
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@pytest.fixture(scope="module")
def euroc(shared_dir: Path):
    root = shared_dir / "datasets" / "euroc_v101_head"
    if not root.exists():
        pytest.skip(f"{root} not present (the EuRoC head lives in ../shared/datasets)")
    names = [ln.split(",")[1].strip() for ln in (root / "cam0" / "data.csv").read_text().splitlines()[1:] if ln]
    stamps = [int(n.split(".")[0]) for n in names]
    gt = np.loadtxt(root / "groundtruth_tum.txt", comments="#")
    T_BS0, T_BS1 = _T_BS(root / "cam0" / "sensor.yaml"), _T_BS(root / "cam1" / "sensor.yaml")

    def T_world_cam0(t_ns: int) -> np.ndarray:
        row = gt[int(np.argmin(np.abs(gt[:, 0] - t_ns * 1e-9)))]
        assert abs(row[0] - t_ns * 1e-9) < 2e-3
        return make_pose(_quat_matrix(*row[4:8]), row[1:4]) @ T_BS0

    def load(cam: str, name: str) -> np.ndarray:
        img = cv2.imread(str(root / cam / "data" / name), cv2.IMREAD_GRAYSCALE)
        assert img is not None
        return np.asarray(img, dtype=np.uint8)

    return {
        "cam0": PinholeRadTanCamera.from_euroc_yaml(root / "cam0" / "sensor.yaml"),
        "cam1": PinholeRadTanCamera.from_euroc_yaml(root / "cam1" / "sensor.yaml"),
        "T_c0_c1": inverse(T_BS0) @ T_BS1,  # cam1 pose in cam0 coordinates
        "stamps": stamps,
        "frames": [load("cam0", n) for n in names],
        "img1_0": load("cam1", names[0]),
        "T_world_cam0": [T_world_cam0(t) for t in stamps],
    }


@pytest.fixture(scope="module")
def init_result(euroc) -> InitResult:
    baseline = float(np.linalg.norm(euroc["T_c0_c1"][:3, 3]))
    ini = Initialiser()
    ini.start(euroc["frames"][0], euroc["cam0"], euroc["T_world_cam0"][0][:3, :3])
    return ini.finish(euroc["img1_0"], euroc["cam1"], baseline)


def test_euroc_stereo_initialisation(euroc, init_result: InitResult):
    """The two-camera map: > 100 points, BA RMS < 1 px, the keyframe distance = the true baseline (the scale gauge),
    and the relative pose from the images close to T_BS. Measured: translation error ~10 % of the ~11 cm baseline
    (1 cm, mostly vertical), rotation 0.34 deg, the structure ~8 % shallower than triangulating the same
    correspondences with the calibrated T_BS: two views of a scene whose texture clusters on one side leave a weak
    pan/depth direction that a ~0.1 px systematic bias of the LK correspondences moves (the true pose fits them at
    0.21 px RMS, the estimate at 0.18 px). The bounds below are the measured values with a margin."""
    res = init_result
    assert res.ok, res.reason
    m = res.map
    assert m is not None and res.ba is not None and res.T_cam2_cam1 is not None
    T_true = inverse(euroc["T_c0_c1"])  # cam0 -> cam1 coordinates, as T_cam2_cam1
    baseline = float(np.linalg.norm(T_true[:3, 3]))
    t_err = float(np.linalg.norm(res.T_cam2_cam1[:3, 3] - T_true[:3, 3])) / baseline
    r_err = float(np.degrees(np.linalg.norm(log_so3(res.T_cam2_cam1[:3, :3] @ T_true[:3, :3].T))))
    dist_err = abs(np.linalg.norm(m.keyframes[1].centre - m.keyframes[0].centre) - baseline) / baseline
    depth = np.median([np.linalg.norm(p.p_world) for p in m.points.values()])
    # Structure scale: the same correspondences triangulated with the calibrated relative pose.
    from services.vision.epipolar import triangulate

    pts = list(m.points.values())
    x0 = euroc["cam0"].unproject(np.array([p.observations[0] for p in pts]))
    x1 = euroc["cam1"].unproject(np.array([p.observations[1] for p in pts]))
    p_cal = triangulate(np.eye(4), x0, euroc["T_c0_c1"], x1)
    p_est = np.array([p.p_world for p in pts]) @ euroc["T_world_cam0"][0][:3, :3]  # map -> cam0 axes
    depth_ratio = float(np.median(np.linalg.norm(p_est, axis=1) / np.linalg.norm(p_cal, axis=1)))
    print(
        f"\nEuRoC init: {res.n_tracked} tracked, {res.n_inliers} inliers, {res.n_points} points (median depth "
        f"{depth:.2f} m), parallax {res.median_parallax_deg:.2f} deg, baseline {baseline * 100:.2f} cm: distance error "
        f"{dist_err * 100:.3f} %, translation error {t_err * 100:.2f} % of the baseline, "
        f"rotation error {r_err:.3f} deg, "
        f"structure scale vs calibrated triangulation {depth_ratio:.3f}, "
        f"BA RMS {res.ba.initial_rms_px:.3f} -> {res.ba.final_inlier_rms_px:.3f} px, {res.time_ms:.0f} ms"
    )
    assert res.n_points > 100
    assert res.ba.final_inlier_rms_px < 1.0
    assert dist_err < 1e-3
    assert t_err <= 0.15
    assert r_err < 0.5
    assert abs(depth_ratio - 1.0) <= 0.12
    # Gravity-aligned: keyframe 1 keeps the given world rotation.
    np.testing.assert_allclose(m.keyframes[0].T_world_cam[:3, :3], euroc["T_world_cam0"][0][:3, :3], atol=1e-9)


def test_euroc_track_all_95_frames(euroc, init_result: InitResult):
    """Track every cam0 frame against the stereo map (no new keyframes): never lost, and the camera positions,
    aligned at the first frame, jitter <= 3 mm RMS against the ground truth."""
    tracker_mod = pytest.importorskip("services.vision.tracker")
    assert init_result.ok and init_result.map is not None
    m = init_result.map
    tracker = tracker_mod.Tracker(m, euroc["cam0"])
    T_gt0 = euroc["T_world_cam0"][0]
    errs, qualities, ms = [], [], []
    for i, (img, t_ns) in enumerate(zip(euroc["frames"], euroc["stamps"], strict=True)):
        r = tracker.track(img, t_ns, frame_number=i)
        qualities.append(r.quality)
        ms.append(sum(r.timings.values()))
        # Map frame = world rotation, origin at the first camera: compare displacements from frame 0.
        d_est = r.T_world_cam[:3, 3] - m.keyframes[0].centre
        d_gt = euroc["T_world_cam0"][i][:3, 3] - T_gt0[:3, 3]
        errs.append(np.linalg.norm(d_est - d_gt))
    errs_a = np.array(errs)
    rms = float(np.sqrt(np.mean(errs_a**2)))
    n_good = sum(q == "good" for q in qualities)
    print(
        f"\nEuRoC tracking: {n_good}/{len(qualities)} good, {sum(q == 'lost' for q in qualities)} lost, position "
        f"error RMS {rms * 1e3:.2f} mm (max {errs_a.max() * 1e3:.2f} mm), median {np.median(ms):.1f} ms/frame"
    )
    assert "lost" not in qualities
    assert rms <= 3e-3
