"""The link process flies the simulator process through the real sockets and a real bus: connect, take off,
hover, sensible navdata and video, a push, land; ground truth on sim/truth and in the TUM file."""

from __future__ import annotations

import math
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from schemas import LinkStatus, Navdata, OpsRequest, SimTruth, VideoFrame
from services.link.video_decode import H264Decoder
from tests.integration.conftest import wait_until

pytestmark = pytest.mark.integration


@pytest.fixture
def sim_and_link(router_endpoint, bus_factory, tmp_path):
    address = f"127.0.0.{random.randint(20, 250)}"
    env = {**os.environ, "RUST_LOG": "error"}
    truth_file = tmp_path / "truth.tum"
    sim = subprocess.Popen(
        [sys.executable, "-m", "dronestab", "sim", "--scene", "college-room", "--address", address, "--seed", "7",
         "--truth-file", str(truth_file), "--connect", router_endpoint], env=env,
    )  # fmt: skip
    link = subprocess.Popen(
        [sys.executable, "-m", "dronestab", "link", "--drone", address, "--connect", router_endpoint], env=env
    )
    bus = bus_factory("tester")
    try:
        assert bus.wait_alive("sim", 30) and bus.wait_alive("link", 30)
        yield bus, truth_file
    finally:
        for p in (link, sim):
            p.send_signal(signal.SIGTERM)
        for p in (link, sim):
            try:
                assert p.wait(timeout=20) == 0
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                raise


def test_link_flies_the_simulator(sim_and_link) -> None:
    bus, truth_file = sim_and_link
    nav = bus.subscribe_latest("link/navdata", Navdata)
    video = bus.subscribe_fifo("link/video", VideoFrame, maxlen=2000)
    truth = bus.subscribe_latest("sim/truth", SimTruth)
    status = bus.subscribe_latest("link/status", LinkStatus)
    wait_until(lambda: (m := nav.get()) is not None and m.ctrl_state_name == "LANDED" and m.drone_time_s, 30,
               "landed demo navdata with the drone clock")  # fmt: skip
    m = nav.get()
    assert m is not None and 90 <= m.battery_pct <= 100 and m.altitude == 0.0
    up = bus.request("takeoff", OpsRequest(verb="takeoff", timeout_s=10), timeout_s=12)
    assert up.ok, up.message
    wait_until(lambda: (t := truth.get()) is not None and t.T_world_body.position.z > 0.75, 15, "hover height")
    wait_until(lambda: (n := nav.get()) is not None and n.altitude > 0.6, 10, "navdata altitude")
    n, t = nav.get(), truth.get()
    assert n is not None and t is not None
    assert abs(n.altitude - t.T_world_body.position.z) < 0.15
    assert math.hypot(n.v_body.x, n.v_body.y) < 0.6  # bottom-camera speed while hovering
    # Video: decodes to 640x360 textured frames (the college room has plenty of corners).
    dec = H264Decoder()
    frames = []
    while len(frames) < 5:
        v = video.get(timeout=5.0)
        assert v is not None, "no video"
        frames.extend(dec.decode(v.data, v.frame_type))
    img = frames[-1].image
    assert img.shape == (360, 640) and float(np.std(img)) > 15.0
    wait_until(lambda: (s := status.get()) is not None and s.video_fps > 20 and s.navdata_rate_hz > 12, 10,
               "link rates")  # fmt: skip
    # A 20 cm push to the left moves the true position; the firmware's own hover then holds (drifting).
    y0 = truth.get().T_world_body.position.y
    push = bus.request("push", OpsRequest(verb="push", dx=0.0, dy=0.2, timeout_s=2), timeout_s=3)
    assert push.ok, push.message
    wait_until(lambda: truth.get().T_world_body.position.y - y0 > 0.12, 5, "the push moved the drone")
    down = bus.request("land", OpsRequest(verb="land", timeout_s=15), timeout_s=17)
    assert down.ok, down.message
    wait_until(lambda: truth.get().T_world_body.position.z < 0.1, 5, "on the ground")

    # Ground truth at every physics step in the TUM file (5 ms steps), timestamps on the bus clock.
    def tum_lines() -> list[list[str]]:
        return [ln.split() for ln in truth_file.read_text().splitlines() if not ln.startswith("#")]

    wait_until(lambda: len(tum_lines()) > 1000, 20, "the TUM file (buffered writes)")
    lines = tum_lines()
    assert all(len(ln) == 8 for ln in lines[:100])
    stamps = np.array([float(ln[0]) for ln in lines[-400:]])
    assert np.allclose(np.diff(stamps), 0.005, atol=1e-4)


def test_oracle_vision_is_degraded_truth(router_endpoint, bus_factory) -> None:
    """`--oracle-vision` publishes vision/pose at ~30 Hz, ~135 ms late, a few mm off the true camera pose."""
    address = f"127.0.0.{random.randint(20, 250)}"
    sim = subprocess.Popen(
        [sys.executable, "-m", "dronestab", "sim", "--address", address, "--oracle-vision", "--no-video",
         "--connect", router_endpoint], env={**os.environ, "RUST_LOG": "error"},
    )  # fmt: skip
    bus = bus_factory("tester")
    try:
        from schemas import VisionPose

        poses = bus.subscribe_fifo("vision/pose", VisionPose, maxlen=1000)
        truths = bus.subscribe_fifo("sim/truth", SimTruth, maxlen=10000)
        assert bus.wait_alive("sim", 30)
        got = []
        while len(got) < 60:
            p = poses.get(timeout=5.0)
            assert p is not None, "no oracle pose"
            got.append((p, time.time_ns()))
        exposures = {}
        while (t := truths.get()) is not None:
            if t.camera_exposure:
                exposures[t.sim_time_s] = t
        ages = np.array([(rx - p.t_sample_ns) / 1e9 for p, rx in got])
        assert all(p.source == "oracle" and p.quality == "good" for p, _ in got)
        assert 0.11 < float(np.median(ages)) < 0.2
        span = (got[-1][0].t_sample_ns - got[0][0].t_sample_ns) / 1e9
        assert 20 < (len(got) - 1) / span <= 31  # ~30 Hz with a few dropouts
        # The camera sits 0.10 m ahead of the landed drone at the start pose; the pose is within a few cm.
        p0 = got[-1][0].T_map_cam.position
        assert abs(p0.x - 0.10) < 0.05 and abs(p0.y) < 0.05 and 0.0 < p0.z < 0.3
    finally:
        sim.send_signal(signal.SIGTERM)
        assert sim.wait(timeout=20) == 0
