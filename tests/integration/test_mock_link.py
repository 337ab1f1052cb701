"""`dronestab link --mock SCENE` as a real process on a test router: the link service flying the in-process
simulator, seen from the bus exactly as the real link is (alive/link, link/navdata, link/video, link/status,
control/command, ops/*) plus the simulator's sim/truth and ops/push."""

from __future__ import annotations

import itertools
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import msgspec
import numpy as np
import pytest

from dronestab.bus import Bus, TypedPublisher
from schemas import ControlCommand, LinkStatus, Navdata, OpsRequest, SimTruth, VideoFrame, now_ns
from services.link.video_decode import DecodedFrame, H264Decoder
from tests.integration.conftest import wait_until

pytestmark = pytest.mark.integration

StartMock = Callable[..., Bus]


@pytest.fixture
def start_mock(router_endpoint: str, bus_factory: Callable[[str], Bus]) -> Iterator[StartMock]:
    """Start `dronestab link --mock college-room ARGS...`; returns a tester bus once alive/link is up."""
    procs: list[subprocess.Popen[bytes]] = []

    def start(*args: str) -> Bus:
        proc = subprocess.Popen(
            [sys.executable, "-m", "dronestab", "link", "--mock", "college-room", "--seed", "3",
             "--connect", router_endpoint, *args], env={**os.environ, "RUST_LOG": "error"},
        )  # fmt: skip
        procs.append(proc)
        bus = bus_factory("tester")
        assert bus.wait_alive("link", 30), "the mock link never declared alive/link"
        return bus

    yield start
    for proc in procs:
        proc.send_signal(signal.SIGTERM)
    for proc in procs:
        try:
            assert proc.wait(timeout=15) == 0, f"mock link exited with {proc.returncode}"
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise


def yaw_of(t: SimTruth) -> float:
    q = t.T_world_body.orientation
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


def test_mock_link_takeoff_command_stale_hover_push_land(start_mock: StartMock) -> None:
    bus = start_mock("--no-video")
    nav = bus.subscribe_latest("link/navdata", Navdata)
    truth = bus.subscribe_latest("sim/truth", SimTruth)
    status = bus.subscribe_latest("link/status", LinkStatus)
    # The bootstrap handshake ran inside: demo navdata with the drone clock (general:navdata_options) arrives.
    wait_until(lambda: (m := nav.get()) is not None and m.ctrl_state_name == "LANDED" and m.drone_time_s, 15,
               "landed demo navdata with the drone clock")  # fmt: skip
    wait_until(lambda: (s := status.get()) is not None and s.connected and s.navdata_mode == "demo", 5, "status")
    s = status.get()
    assert s is not None and "in-process" in s.drone_address and not s.video_connected
    up = bus.request("takeoff", OpsRequest(verb="takeoff", timeout_s=10), timeout_s=12)
    assert up.ok, up.message
    wait_until(lambda: (n := nav.get()) is not None and n.ctrl_state_name == "HOVERING", 5, "HOVERING")
    wait_until(lambda: (t := truth.get()) is not None and t.T_world_body.position.z > 0.6, 5, "hover height")
    t0 = truth.get()
    assert t0 is not None and abs(yaw_of(t0)) < 0.1  # the scene starts at yaw 0: forward is +x world
    fallbacks0 = status.get().hover_fallbacks  # type: ignore[union-attr]

    # Pitch 0.3 (nose down, forward) for 1 s at 30 Hz, as the control service would send it.
    pub: TypedPublisher[ControlCommand] = bus.publisher("control/command")
    cmd = ControlCommand(hover=False, pitch=0.3, source="test")
    start = time.monotonic()
    seq = 0
    while time.monotonic() - start < 1.0:
        seq += 1
        pub.put(msgspec.structs.replace(cmd, t_sample_ns=now_ns(), sequence=seq))
        time.sleep(1 / 30)
    t1 = truth.get()
    assert t1 is not None
    dx = t1.T_world_body.position.x - t0.T_world_body.position.x
    dy = t1.T_world_body.position.y - t0.T_world_body.position.y
    assert dx > 0.1 and abs(dy) < 0.05, (dx, dy)
    assert t1.v_world.x > 0.2, t1.v_world

    # No more commands: they go stale, the link sends hover (PCMD flag 0) and the firmware brakes.
    wait_until(lambda: abs(truth.get().v_world.x) < 0.12, 4, "the firmware hover stopped the drift")  # type: ignore[union-attr]
    wait_until(lambda: status.get().hover_fallbacks > fallbacks0, 3, "a stale-command hover fallback in status")  # type: ignore[union-attr]
    n = nav.get()
    assert n is not None and n.ctrl_state_name == "HOVERING"

    # ops/push is the simulator's, on the same process.
    y0 = truth.get().T_world_body.position.y  # type: ignore[union-attr]
    push = bus.request("push", OpsRequest(verb="push", dx=0.0, dy=0.2, timeout_s=2), timeout_s=3)
    assert push.ok, push.message
    wait_until(lambda: truth.get().T_world_body.position.y - y0 > 0.12, 3, "the push moved the drone")  # type: ignore[union-attr]

    down = bus.request("land", OpsRequest(verb="land", timeout_s=10), timeout_s=12)
    assert down.ok, down.message
    wait_until(lambda: truth.get().T_world_body.position.z < 0.1, 3, "on the ground")  # type: ignore[union-attr]


def test_mock_link_video_decodes(start_mock: StartMock) -> None:
    bus = start_mock()
    video = bus.subscribe_fifo("link/video", VideoFrame, maxlen=500)
    status = bus.subscribe_latest("link/status", LinkStatus)
    dec = H264Decoder()
    frames: list[DecodedFrame] = []
    got: list[tuple[VideoFrame, int]] = []
    while len(frames) < 10:
        v = video.get(timeout=5.0)
        assert v is not None, "no video"
        got.append((v, now_ns()))
        frames.extend(dec.decode(v.data, v.frame_type))
    img = frames[-1].image
    assert img.shape == (360, 640) and float(np.std(img)) > 15.0  # the college room is textured
    v0 = got[0][0]
    assert (v0.width, v0.height, v0.encoded_height, v0.camera) == (640, 360, 368, "front")
    # Sample times: exposures 1/30 s apart, before receipt by the video latency (less the link's clock offset
    # estimate, which the simulated 60 ms navdata latency biases the same way as with `dronestab sim`).
    steps = [(b.t_sample_ns - a.t_sample_ns) / 1e9 for (a, _), (b, _) in itertools.pairwise(got)]
    assert statistics.median(steps) == pytest.approx(1 / 30, abs=0.005)
    ages = [(rx - v.t_sample_ns) / 1e9 for v, rx in got]
    assert all(a > 0.0 for a in ages) and 0.03 < statistics.median(ages) < 0.2, ages
    wait_until(lambda: (s := status.get()) is not None and s.video_connected and s.video_fps > 20, 5, "video fps")


def test_mock_link_lockstep_runs_on_simulation_time(start_mock: StartMock) -> None:
    bus = start_mock("--no-video", "--lockstep", "--speed", "3")
    nav = bus.subscribe_fifo("link/navdata", Navdata, maxlen=1000)
    truth = bus.subscribe_latest("sim/truth", SimTruth)
    wait_until(lambda: (t := truth.get()) is not None and t.sim_time_s > 0.5, 10, "sim/truth")
    sim0, wall0 = truth.get().sim_time_s, time.monotonic()  # type: ignore[union-attr]
    up = bus.request("takeoff", OpsRequest(verb="takeoff", timeout_s=10), timeout_s=12)
    assert up.ok, up.message
    rate = (truth.get().sim_time_s - sim0) / (time.monotonic() - wall0)  # type: ignore[union-attr]
    assert 2.0 < rate < 3.3, f"simulation ran at x{rate:.2f}"
    # Navdata sample times are simulation time: 15 Hz apart however fast they arrive.
    demo: list[Navdata] = []
    while not demo or demo[-1].ctrl_state_name != "HOVERING":
        m = nav.get(timeout=5.0)
        assert m is not None, "no HOVERING navdata after the take-off reply"
        if m.drone_time_s:
            demo.append(m)
    assert len(demo) > 20
    steps = [(b.t_sample_ns - a.t_sample_ns) / 1e9 for a, b in itertools.pairwise(demo)]
    assert statistics.median(steps) == pytest.approx(1 / 15, abs=0.006)
    down = bus.request("land", OpsRequest(verb="land", timeout_s=10), timeout_s=12)
    assert down.ok, down.message
