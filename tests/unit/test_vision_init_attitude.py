"""The init keyframes' attitude at the image's exposure (issue 6): sample_history.py and TrackerCore.

On the bus the newest navdata, when a frame is processed, was sampled 90-170 ms after that frame's exposure; a drone
still tilting carries that into the relative rotation the mapper takes as known. These tests feed navdata and fusion
states the way the bus delivers them (up to ~120 ms past the frame) and check the keyframes carry the values at
the exposure.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dronestab.rotations import rotation_world_body
from schemas.fusion_state import FusionState
from schemas.geometry import StateVector
from schemas.navdata import Navdata
from services.vision.camera import R_BODY_CAM_ARDRONE2, FovCamera
from services.vision.core import InitProcedure, TrackerCore
from services.vision.mapsync import pose_matrix
from services.vision.sample_history import SampleHistory

CAM = FovCamera.ardrone2_front()
MS = 1_000_000


def test_history_means_within_the_window_and_interpolates_otherwise() -> None:
    h = SampleHistory(2, span_s=1.0)
    for k in range(0, 101):  # 200 Hz, values linear in time plus an alternating +-1 "noise" on column 1
        h.add(k * 5 * MS, (0.01 * k, 0.01 * k + (1.0 if k % 2 else -1.0)))
    v = h.at(250 * MS, 20 * MS)  # samples 46..54: 9 samples, the noise mostly cancels
    assert v is not None and v[0] == pytest.approx(0.50, abs=1e-12)
    assert v[1] == pytest.approx(0.50 - 1.0 / 9.0, abs=1e-9)  # 5 even (-1), 4 odd (+1)
    w = h.at(252 * MS)  # between samples 50 and 51 (0.4 of the way)
    assert w is not None and w[0] == pytest.approx(0.504, abs=1e-12)
    assert h.at(-1) is None and h.at(501 * MS) is None  # nothing extrapolated
    edge = h.at(490 * MS, 20 * MS)  # the window would reach past the newest sample: interpolated instead
    assert edge is not None and edge[0] == pytest.approx(0.98)
    h.add(500 * MS, (9.0, 9.0))  # not newer than the newest: ignored
    assert len(h) == 101
    h.add(1600 * MS, (0.0, 0.0))  # older than 1 s before this one: dropped
    assert len(h) == 1


def test_history_unwraps_angles() -> None:
    h = SampleHistory(1, span_s=5.0, angle_columns=(0,))
    h.add(0, (math.pi - 0.01,))
    h.add(10 * MS, (-math.pi + 0.01,))  # crossed +-pi: 0.02 rad further, not 2 pi back
    v = h.at(5 * MS)
    assert v is not None and v[0] == pytest.approx(math.pi, abs=1e-12)
    with pytest.raises(ValueError, match="angle_columns"):
        SampleHistory(2, 1.0, angle_columns=(2,))
    with pytest.raises(ValueError, match="span_s"):
        SampleHistory(2, 0.0)


def _roll_pitch(T: np.ndarray) -> tuple[float, float]:
    R_body = T[:3, :3] @ R_BODY_CAM_ARDRONE2.T
    return math.atan2(R_body[2, 1], R_body[2, 2]), -math.asin(R_body[2, 0])


def _R_world_cam(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return rotation_world_body(roll, pitch, yaw) @ R_BODY_CAM_ARDRONE2


ROLL_RATE = math.radians(4.0)  # [rad/s] still tilting at the keyframe (the end of the baseline move)
PITCH_RATE = math.radians(-3.0)
YAW_RATE = math.radians(2.0)  # [rad/s] the filter's yaw turning
VX = 0.05  # [m/s] the filter still drifting right (world x)


def _feed_until(core: TrackerCore, t_from_ns: int, t_to_ns: int) -> None:
    """Navdata and fusion states at 200 Hz, sampled in [t_from, t_to) — what has reached the tracker by then."""
    for t in range(t_from_ns, t_to_ns, 5 * MS):
        s = t * 1e-9
        core.on_navdata(Navdata(t_sample_ns=t, roll=ROLL_RATE * s, pitch=PITCH_RATE * s, yaw=0.0))
        yaw = math.remainder(3.0 + YAW_RATE * s, 2.0 * math.pi)  # wraps past pi during the test
        core.on_fusion(FusionState(t_sample_ns=t, state=StateVector(x=VX * s, y=0.0, z=1.0, yaw=yaw)))


def test_init_keyframes_take_the_attitude_and_filter_at_the_exposure() -> None:
    """Navdata reaches the tracker 120+ ms past the frame's exposure: the old code took the newest (roll 0.5 deg,
    pitch 0.4 deg, yaw 0.24 deg further); the keyframes must carry the exposure's (the 200 Hz mean over
    +-50 ms of a linear ramp is its centre value)."""
    core = TrackerCore(CAM, init=InitProcedure(min_baseline_m=0.03))
    image = np.random.default_rng(0).integers(0, 255, (CAM.height, CAM.width), dtype=np.uint8)
    latency_ns = 125 * MS
    t1 = 1_000 * MS
    _feed_until(core, 0, t1 + latency_ns)
    core.on_frame(image, t1, 30)
    first = core.request_keyframe()
    assert first.ok and first.candidate is not None and first.candidate.reason == "init1"
    roll1, pitch1 = _roll_pitch(pose_matrix(first.candidate.T_map_cam))
    assert math.degrees(abs(roll1 - ROLL_RATE * 1.0)) < 0.005, math.degrees(roll1)
    assert math.degrees(abs(pitch1 - PITCH_RATE * 1.0)) < 0.005, math.degrees(pitch1)

    t2 = 2_500 * MS  # the yaw wraps past pi between the two (3.0 rad + 2 deg/s)
    _feed_until(core, t1 + latency_ns, t2 + latency_ns)
    core.on_frame(image, t2, 75)
    second = core.request_keyframe()
    assert second.ok and second.candidate is not None and second.candidate.reason == "init2", second.message
    T2 = pose_matrix(second.candidate.T_map_cam)
    # The relative rotation the mapper takes as known: the truth at the two exposures.
    R_rel = T2[:3, :3].T @ pose_matrix(first.candidate.T_map_cam)[:3, :3]
    R_rel_true = (_R_world_cam(ROLL_RATE * 2.5, PITCH_RATE * 2.5, YAW_RATE * 1.5).T
                  @ _R_world_cam(ROLL_RATE * 1.0, PITCH_RATE * 1.0, 0.0))  # fmt: skip
    err_deg = math.degrees(math.acos(np.clip((np.trace(R_rel @ R_rel_true.T) - 1) / 2, -1, 1)))
    assert err_deg < 0.01, f"relative rotation {err_deg:.3f} deg off"
    # The baseline: the filter's move between the exposures (7.5 cm in its x), turned into the map (yaw 0 at kf 1).
    assert "7.5 cm" in second.message, second.message
    yaw1 = 3.0 + YAW_RATE * 1.0
    expected = np.array([math.cos(-yaw1), math.sin(-yaw1), 0.0]) * VX * 1.5
    assert np.allclose(T2[:3, 3], expected, atol=1e-6), (T2[:3, 3], expected)


def test_without_history_around_the_exposure_the_newest_attitude_is_used() -> None:
    core = TrackerCore(CAM)
    image = np.zeros((CAM.height, CAM.width), np.uint8)
    core.on_navdata(Navdata(t_sample_ns=5_000 * MS, roll=0.02, pitch=-0.01))
    core.on_frame(image, 1_000 * MS, 1)  # long before the only navdata: not in the history
    first = core.request_keyframe()
    assert first.ok and first.candidate is not None
    roll, pitch = _roll_pitch(pose_matrix(first.candidate.T_map_cam))
    assert roll == pytest.approx(0.02, abs=1e-9) and pitch == pytest.approx(-0.01, abs=1e-9)
    with pytest.raises(ValueError, match="attitude_half_window_ms"):
        InitProcedure(attitude_half_window_ms=-1.0)
