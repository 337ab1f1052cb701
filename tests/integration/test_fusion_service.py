"""`dronestab fusion` as a real process on a test router: liveliness, navdata + poses in, fusion/state out at
≥ 30 Hz with the prediction to now + the configured horizon."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from schemas import topics
from schemas.base import now_ns
from schemas.control_command import ControlCommand
from schemas.fusion_state import FusionState
from schemas.geometry import Pose, Quat, Vec3
from schemas.navdata import Navdata
from schemas.vision_pose import VisionPose
from services.fusion.config import FusionConfig
from services.fusion.simdata import _quat_of
from tests.integration.conftest import wait_until

pytestmark = pytest.mark.integration

# the camera of a drone hovering at (0.5, -0.2, 1.0) facing +x: camera z forward = body x
R_WORLD_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
P_WORLD_CAM = np.array([0.5 + 0.10, -0.2, 1.0])


@pytest.fixture
def fusion_proc(router_endpoint):
    proc = subprocess.Popen(
        [sys.executable, "-m", "dronestab", "fusion", "--connect", router_endpoint, "--duration", "30"],
        env={**os.environ, "RUST_LOG": "error"},
    )
    yield proc
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def test_fusion_service_publishes_the_predicted_state(fusion_proc, bus_factory) -> None:
    bus = bus_factory("tester")
    assert bus.wait_alive("fusion", timeout_s=20.0), "alive/fusion never appeared"
    states = bus.subscribe_fifo(topics.FUSION_STATE, FusionState, maxlen=5000)
    nav_pub = bus.publisher(topics.LINK_NAVDATA, Navdata)
    vis_pub = bus.publisher(topics.VISION_POSE, VisionPose)
    cmd_pub = bus.publisher(topics.CONTROL_COMMAND, ControlCommand)
    q = Quat(*_quat_of(R_WORLD_CAM))
    t_end = time.monotonic() + 3.0
    k = 0
    while time.monotonic() < t_end:
        now = now_ns()
        nav_pub.put(
            Navdata(t_sample_ns=now - 60_000_000, flying=True, yaw=math.radians(40.0), altitude=0.95, v_body=Vec3())
        )
        if k % 7 == 0:
            vis_pub.put(
                VisionPose(
                    t_sample_ns=now - 135_000_000,
                    T_map_cam=Pose(position=Vec3(*map(float, P_WORLD_CAM)), orientation=q),
                    covariance=np.diag([0.005**2] * 3 + [0.003**2] * 3).ravel().tolist(),
                    quality="good",
                )
            )
        if k % 6 == 0:
            cmd_pub.put(ControlCommand(t_sample_ns=now, hover=True))
        k += 1
        time.sleep(0.005)

    got: list[FusionState] = []
    wait_until(lambda: len(states) > 30, 5.0, "fusion/state messages")
    while (s := states.get()) is not None:
        got.append(s)
    # ≥ 30 Hz over the last second of the run
    t_pub = np.array([s.t_pub_ns for s in got])
    last = t_pub[t_pub > t_pub[-1] - 1_000_000_000]
    assert len(last) >= 30
    final = got[-1]
    assert final.vision_used and not final.vision_lost
    assert abs(final.state.x - 0.5) < 0.02 and abs(final.state.y + 0.2) < 0.02 and abs(final.state.z - 1.0) < 0.02
    assert abs(final.state.yaw) < math.radians(1.0)  # world yaw from vision; the navdata yaw zero is an offset
    assert abs(final.yaw_offset - math.radians(40.0)) < math.radians(1.0)
    # predicted to publish time + the horizon, from a filtered state about 60 ms old
    horizon_ns = round(FusionConfig().prediction_horizon_s * 1e9)
    assert abs((final.t_predicted_ns - final.t_pub_ns) - horizon_ns) < 20_000_000
    assert 0 < final.t_pub_ns - final.t_sample_ns < 300_000_000
