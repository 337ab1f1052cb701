"""`dronestab view` (the rerun bridge): the link against the fake drone plus synthetic truth / fusion / command / map
messages on a test router, the viewer as its own process writing an .rrd, read back with rerun 0.41's chunk reader.

Also, without processes: the bridge's geometry helpers, truth-vs-estimate matching, rate gates, sink checks, and the
bridge itself logging scripted messages into a file (no bus).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from schemas import topics
from schemas.base import Message, now_ns
from schemas.control_command import ControlCommand
from schemas.fusion_state import FusionState
from schemas.geometry import STATE_DIM, Pose, Quat, StateVector, Vec3
from schemas.map_update import MapUpdate
from schemas.navdata import Navdata
from schemas.sim_truth import SimTruth
from schemas.video import VideoFrame
from schemas.vision_pose import VisionPose
from services.viewer import blueprint as bp
from services.viewer.bridge import (
    Bridge,
    ErrorTracker,
    RateGate,
    Sinks,
    Trajectory,
    ViewerConfig,
    ViewerError,
    covariance_ellipsoid,
    frustum_strips,
    matrices_from_quats_wxyz,
    open_recording,
    quat_xyzw_from_rpy,
)
from tests.integration.conftest import wait_until

MS = 1_000_000  # [ns]


# --- reading an .rrd back (rerun 0.41: rerun.chunk.RrdReader; the CLI equivalent is `rerun rrd stats FILE`) ----------


def rrd_rows(path: Path) -> dict[str, int]:
    """Temporal rows per entity path (static chunks left out)."""
    rows: dict[str, int] = {}
    for chunk in RrdReader(path).stream():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def rrd_column(path: Path, entity: str, column: str) -> list[object]:
    """Every value of one column (a timeline or a component like 'Scalars:scalars') of an entity, in file order."""
    out: list[object] = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == entity and not chunk.is_static:
            batch = chunk.to_record_batch()
            if column in batch.schema.names:
                col = batch.column(column)
                if pa.types.is_timestamp(col.type):
                    col = col.cast(pa.int64())
                out += col.to_pylist()
    return out


# --- pure helpers -------------------------------------------------------------------------------------------------


def _rotate(q_xyzw: np.ndarray, v: list[float]) -> np.ndarray:
    x, y, z, w = q_xyzw
    return matrices_from_quats_wxyz(np.array([[w, x, y, z]]))[0] @ np.array(v)


def test_rpy_quaternion_follows_the_project_signs() -> None:
    np.testing.assert_allclose(_rotate(quat_xyzw_from_rpy(0, 0, math.pi / 2), [1, 0, 0]), [0, 1, 0], atol=1e-12)
    nose = _rotate(quat_xyzw_from_rpy(0, 0.3, 0), [1, 0, 0])  # pitch > 0: nose down
    assert nose[2] < 0
    right_wing = _rotate(quat_xyzw_from_rpy(0.3, 0, 0), [0, -1, 0])  # roll > 0: right side down
    assert right_wing[2] < 0
    q = quat_xyzw_from_rpy(0.1, -0.2, 2.5)
    assert math.isclose(float(np.linalg.norm(q)), 1.0, rel_tol=1e-12)


def test_covariance_ellipsoid_axes_and_orientation() -> None:
    half, q = covariance_ellipsoid(np.diag([4.0, 1.0, 9.0]), 2.0)
    np.testing.assert_allclose(sorted(half), [2.0, 4.0, 6.0])
    r = matrices_from_quats_wxyz(np.array([[q[3], q[0], q[1], q[2]]]))[0]
    assert np.linalg.det(r) == pytest.approx(1.0)
    # each ellipsoid axis (column of r) with half-size h spans sqrt(var) * n along a coordinate axis
    var = np.array([4.0, 1.0, 9.0])
    for k in range(3):
        axis = int(np.argmax(np.abs(r[:, k])))
        assert half[k] == pytest.approx(2.0 * math.sqrt(var[axis]))
    half, _ = covariance_ellipsoid(np.array([[1.0, 0, 0], [0, -1e-12, 0], [0, 0, 0]]), 3.0)  # noise clipped
    assert np.all(np.isfinite(half)) and np.all(half >= 0)


def test_frustum_strips_join_corners_to_the_apex() -> None:
    poses = np.array([[1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
    strips = frustum_strips(poses, 640, 360, 560.0, 0.5)
    assert len(strips) == 6
    rect = strips[0]
    assert rect.shape == (5, 3) and np.allclose(rect[0], rect[-1])
    np.testing.assert_allclose(rect[:4, 2], 3.5)  # identity rotation: the image plane at z + depth
    np.testing.assert_allclose(strips[1][1], [1.0, 2.0, 3.0])  # apex = camera centre


def test_error_tracker_interpolates_truth_and_waits_for_it() -> None:
    tr = ErrorTracker(window_ns=100 * MS)
    assert tr.add_estimate(50 * MS, "filtered", np.array([1.0, 0, 0])) == []  # no truth yet: waits
    assert tr.add_truth(0, np.zeros(3)) == []
    out = tr.add_truth(100 * MS, np.array([2.0, 0, 0]))  # brackets t = 50 ms: truth (1, 0, 0)
    assert len(out) == 1 and out[0].t_ns == 50 * MS
    np.testing.assert_allclose(out[0].error, [0, 0, 0], atol=1e-12)
    out = tr.add_estimate(100 * MS, "predicted", np.array([2.5, 0, 0]))  # exactly on a truth sample
    np.testing.assert_allclose(out[0].error, [0.5, 0, 0])
    assert tr.add_truth(500 * MS, np.zeros(3)) == []
    assert tr.add_estimate(300 * MS, "filtered", np.zeros(3)) == []  # gap wider than the window: dropped
    assert tr.add_truth(90 * MS, np.zeros(3)) == []  # out of order truth ignored


def test_rate_gate_and_trajectory() -> None:
    gate = RateGate(30.0)
    passed = [gate.due("a", i * 33 * MS + (i % 2) * 3 * MS) for i in range(30)]  # ~30 Hz with jitter
    assert all(passed)
    fast = [gate.due("b", i * 5 * MS) for i in range(200)]  # 200 Hz in, about 30 Hz out
    assert 25 <= sum(fast) <= 45
    assert gate.due("b", 0)  # time went back (a replay, a reset): the gate reopens
    traj = Trajectory(max_points=100, min_step_m=0.01, rate_hz=5.0)
    for i in range(300):
        traj.add(i, (0.001 * i, 0.0, 0.0))  # 1 mm steps: one point kept per 1 cm
    assert 28 <= len(traj) <= 30  # steps of exactly 1 cm fall either side in floating point
    assert traj.due(0) and not traj.due(100 * MS)  # paced to 5 Hz
    traj.add(301, (5.0, 0.0, 0.0))
    assert traj.due(250 * MS)
    for i in range(200):
        traj.add(400 + i, (float(i), 1.0, 0.0))
    assert len(traj) == 100  # capped, oldest dropped
    assert traj.points().shape == (100, 3)


def test_config_and_sink_errors(monkeypatch, tmp_path) -> None:
    with pytest.raises(ViewerError, match="video must be"):
        ViewerConfig(video="mpeg")  # type: ignore[arg-type]
    with pytest.raises(ViewerError, match="pose_rate_hz"):
        ViewerConfig(pose_rate_hz=0.0)
    with pytest.raises(ViewerError, match="nothing to do"):
        Sinks()
    if sys.platform.startswith("linux"):
        monkeypatch.delenv("DISPLAY", raising=False)
        monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
        with pytest.raises(ViewerError, match="--spawn needs a display"):
            Sinks(spawn=True)
    from dronestab.cli import main as cli_main

    assert cli_main(["view", "--connect", "tcp/127.0.0.1:9"]) == 2  # no sink: a clear error, no traceback


# --- the bridge without a bus: scripted messages into a file -----------------------------------------------------


class _NoBus:
    """Stands in for dronestab.bus.Bus: the test feeds the bridge's inbox directly."""

    drone_id = "ardrone"

    def subscribe(self, *args: object) -> None:
        pass


def test_bridge_logs_scripted_messages_on_sample_time(tmp_path) -> None:
    path = tmp_path / "scripted.rrd"
    rec, _ = open_recording("ardrone", Sinks(save=path))
    bridge = Bridge(_NoBus(), rec, ViewerConfig(video="off"))  # type: ignore[arg-type]
    bridge.subscribe()
    t0 = now_ns()
    cov = [0.0] * (STATE_DIM * STATE_DIM)
    for k in range(STATE_DIM):
        cov[k * (STATE_DIM + 1)] = 0.04  # sigma 0.2 m
    msgs: list[tuple[str, Message]] = []
    for i in range(20):
        t = t0 + i * 33 * MS
        truth = Pose(position=Vec3(0.1 * i, 0.0, 1.0), orientation=Quat())
        msgs.append((topics.SIM_TRUTH, SimTruth(t_sample_ns=t, T_world_body=truth)))
        state = StateVector(x=0.1 * i + 0.05, y=0.0, z=1.0)
        msgs.append((topics.FUSION_STATE, FusionState(t_sample_ns=t, state=state, covariance=cov)))
        msgs.append((topics.LINK_NAVDATA, Navdata(t_sample_ns=t, battery_pct=77.0, altitude=1.0, roll=0.01)))
    msgs.append((topics.VISION_MAP, MapUpdate(t_sample_ns=t0, point_ids=[1, 2], points=[0, 0, 1, 1, 1, 1])))
    tracked = [100.0, 50.0, 0, 1, 200.0, 60.0, 2, 1, 300.0, 70.0, 1, 0]  # u, v, level, inlier
    msgs.append((topics.VISION_POSE, VisionPose(t_sample_ns=t0, quality="good", tracked=tracked)))
    for topic, msg in msgs:
        bridge.inbox.put(topic, msg)
    stats = bridge.run(threading.Event(), duration_s=0.2)
    rec.flush()
    rec.disconnect()
    assert stats.handler_errors == 0 and stats.messages[topics.FUSION_STATE] == 20
    rows = rrd_rows(path)
    features = bp.features_entity("front")
    for entity in (bp.TRUTH_BODY, bp.FUSION_BODY, bp.FUSION_COVARIANCE, bp.NAVDATA_BATTERY, bp.MAP_POINTS, features):
        assert rows.get("/" + entity, 0) > 0, f"{entity} missing: {sorted(rows)}"
    errors = rrd_column(path, "/" + bp.ERROR_POSITION, "Scalars:scalars")
    assert len(errors) == 20
    np.testing.assert_allclose(np.array(errors), [[0.05, 0.0, 0.0, 0.05]] * 20, atol=1e-9)
    times = rrd_column(path, "/" + bp.NAVDATA_BATTERY, bp.SAMPLE_TIMELINE)
    assert sorted(times) == [t0 + i * 33 * MS for i in range(20)]  # logged at t_sample_ns, not receipt time
    (uv,) = rrd_column(path, "/" + features, "Points2D:positions")
    np.testing.assert_allclose(np.asarray(uv).reshape(-1, 2), [[100, 50], [200, 60], [300, 70]])
    sigma = rrd_column(path, "/" + bp.FUSION_SIGMA, "Scalars:scalars")
    np.testing.assert_allclose(sigma[0], [0.2, 0.2, 0.2])


# --- the real thing: link + fake drone + `dronestab view` as a process ----------------------------------------------


@pytest.mark.integration
def test_view_process_records_video_navdata_truth_and_map(drone, link, router_endpoint, tmp_path) -> None:
    _, bus = link
    out = tmp_path / "out.rrd"
    video_times: set[int] = set()
    bus.subscribe(topics.LINK_VIDEO, VideoFrame, lambda m: video_times.add(m.t_sample_ns))
    view = subprocess.Popen(
        [sys.executable, "-m", "dronestab", "view", "--save", str(out), "--duration", "4",
         "--connect", router_endpoint],
        env={**os.environ, "RUST_LOG": "error"},
        stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        assert bus.wait_alive("viewer", 20.0), "the viewer never declared alive/viewer"
        wait_until(lambda: len(video_times) > 0, 10, "video on the bus")
        truth_pub = bus.publisher(topics.SIM_TRUTH)
        fusion_pub = bus.publisher(topics.FUSION_STATE)
        cmd_pub = bus.publisher(topics.CONTROL_COMMAND)
        map_pub = bus.publisher(topics.VISION_MAP)
        truth_times: list[int] = []
        end = time.monotonic() + 2.0  # well inside the viewer's 4 s
        i = 0
        while time.monotonic() < end:
            t = now_ns()
            a = 0.1 * i
            truth_pub.put(SimTruth(t_sample_ns=t, T_world_body=Pose(position=Vec3(math.cos(a), math.sin(a), 1.0))))
            truth_times.append(t)
            st = StateVector(x=math.cos(a) + 0.02, y=math.sin(a), z=1.0, yaw=a)
            fusion_pub.put(FusionState(t_sample_ns=t - 20 * MS, state=st, predicted=st, t_predicted_ns=t + 200 * MS))
            cmd_pub.put(ControlCommand(t_sample_ns=t, hover=False, roll=0.1, yaw_rate=-0.2))
            if i % 10 == 0:
                map_pub.put(
                    MapUpdate(t_sample_ns=t, version=i, point_ids=[0, 1, 2], points=[1, 0, 0, 0, 1, 0, 0, 0, 1],
                              keyframe_ids=[7], keyframe_poses=[0, 0, 1, 1, 0, 0, 0])
                )  # fmt: skip
            i += 1
            time.sleep(1 / 30)
        stdout, _ = view.communicate(timeout=20)
    finally:
        if view.poll() is None:
            view.send_signal(signal.SIGTERM)
            view.wait(10)
    assert view.returncode == 0, stdout
    assert "CPU" in stdout and "handler errors 0" in stdout, stdout

    rows = rrd_rows(out)
    expected = (bp.FRONT_CAMERA, bp.NAVDATA_BATTERY, bp.NAVDATA_ATTITUDE, bp.TRUTH_BODY, bp.MAP_POINTS,
                bp.MAP_KEYFRAMES, bp.FUSION_BODY, bp.COMMAND_FRACTIONS, bp.ERROR_POSITION, bp.LINK_RATES)  # fmt: skip
    for entity in expected:
        assert rows.get("/" + entity, 0) > 0, f"{entity} has no rows; entities: {sorted(rows)}"
    # The timeline is the sample time: the camera samples sit at the link's t_sample_ns, the truth at ours.
    cam_times = rrd_column(out, "/" + bp.FRONT_CAMERA, bp.SAMPLE_TIMELINE)
    assert cam_times and set(cam_times) <= video_times
    truth_logged = rrd_column(out, "/" + bp.TRUTH_BODY, bp.SAMPLE_TIMELINE)
    assert truth_logged and set(truth_logged) <= set(truth_times)
    assert "log_time" in {n for c in RrdReader(out).stream() for n in c.timeline_names}
