"""The link as a real process against the scripted fake drone on real loopback sockets, through a real bus.

bootstrap → demo → ack → 30 Hz commands → stale command → hover, asserting the exact bytes the link sends (the
fake drone records every datagram) and the messages it publishes. Waits are bounded polls on conditions.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import msgspec
import pytest

from schemas import ControlCommand, LinkStatus, Navdata, VideoFrame, now_ns
from services.link.at import float_to_int32
from services.link.config import DEFAULT_DEMO_OPTIONS, DEFAULT_DRONE_CONFIG
from services.link.fakedrone import FakeDrone
from services.link.navdata import CtrlStateMajor
from services.link.video_decode import H264Decoder
from tests.integration.conftest import wait_until

pytestmark = pytest.mark.integration


def _texts(drone: FakeDrone, since: float = 0.0) -> list[tuple[float, str]]:
    return [(t, d.decode("ascii")) for t, d in list(drone.received) if t >= since]


def _commands(drone: FakeDrone, name: str, since: float = 0.0) -> list[tuple[float, str]]:
    out = []
    for t, text in _texts(drone, since):
        out.extend((t, c) for c in text.split("\r") if c.startswith(f"AT*{name}="))
    return out


def test_bootstrap_config_handshake_and_navdata(drone, link) -> None:
    _, bus = link
    nav = bus.subscribe_fifo("link/navdata", Navdata)
    wait_until(lambda: drone.config.get("video:video_channel") == "0", 20, "the whole config handshake")
    # The trigger is the SDK's 4 bytes, sent from the link's navdata socket.
    assert drone.navdata_triggers[0][2] == b"\x01\x00\x00\x00"
    # CONFIGs in order, one at a time, each followed by the ack clear AT*CTRL=n,5,0 before the next.
    expected = [("general:navdata_demo", "TRUE"), ("general:navdata_options", str(DEFAULT_DEMO_OPTIONS))]
    expected += list(DEFAULT_DRONE_CONFIG.items())
    configs = [c for c in drone.applied if c.name in ("CONFIG", "CTRL")]
    sent_keys = [(c.args[0], c.args[1]) for c in configs if c.name == "CONFIG"]
    assert [k for i, k in enumerate(sent_keys) if i == 0 or k != sent_keys[i - 1]] == expected
    for i, c in enumerate(configs[:-1]):
        if c.name == "CONFIG" and configs[i + 1].name == "CONFIG":
            assert configs[i + 1].args == c.args, "a new CONFIG went out before the previous one was acked"
    assert any(c.name == "CTRL" and c.args == (5, 0) for c in configs)
    # Exact text of the first CONFIG.
    first = next(text for _, text in _commands(drone, "CONFIG"))
    assert re.fullmatch(r'AT\*CONFIG=\d+,"general:navdata_demo","TRUE"', first)
    # Navdata reaches the bus in SI units with a drone-clock sample time.
    msg = None
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        m = nav.get(timeout=1.0)
        if m is not None and m.drone_time_s is not None:
            msg = m
            break
    assert msg is not None, "no navdata with the drone clock (time option) on the bus"
    assert msg.ctrl_state_name == "LANDED" and msg.battery_pct == 80.0 and not msg.flying
    assert abs(msg.t_sample_ns - now_ns()) < 2e9
    assert msg.t_pub_ns >= msg.t_sample_ns


def test_commands_at_30hz_then_stale_becomes_hover(drone, link) -> None:
    _, bus = link
    pub = bus.publisher("control/command")
    wait_until(lambda: drone.config.get("video:video_channel") == "0", 20, "config handshake")
    wait_until(lambda: bus.request("takeoff", timeout_s=10).ok, 15, "take-off")
    cmd = ControlCommand(hover=False, roll=0.5, pitch=0.25, yaw_rate=-0.5, vz=0.1)
    t_first = time.monotonic()
    t_last_pub = t_first
    seq = 0
    while time.monotonic() - t_first < 1.5:
        seq += 1
        pub.put(msgspec.structs.replace(cmd, t_sample_ns=now_ns(), sequence=seq))
        t_last_pub = time.monotonic()
        time.sleep(1 / 30)
    wait_until(lambda: any(c.endswith(",0,0,0,0,0") for t, c in _commands(drone, "PCMD", t_last_pub)), 2, "hover")
    time.sleep(0.5)  # observe what follows the hover (assertions below, not a wait for a condition)
    # The exact motion PCMD: roll same sign, pitch and yaw negated (drone conventions), gaz = vz.
    motion_args = f",1,{float_to_int32(0.5)},{float_to_int32(-0.25)},{float_to_int32(0.1)},{float_to_int32(0.5)}"
    pcmds = _commands(drone, "PCMD", t_first)
    motion = [(t, c) for t, c in pcmds if c.endswith(motion_args)]
    assert motion, f"no PCMD with args {motion_args}; got {pcmds[:3]}"
    assert all(re.fullmatch(r"AT\*PCMD=\d+" + re.escape(motion_args), c) for _, c in motion)
    assert {c.split(",", 1)[1] for _, c in pcmds} <= {motion_args[1:], "0,0,0,0,0"}
    # Rate: one REF + PCMD datagram every ~33 ms.
    steady = [t for t, _ in _commands(drone, "REF", t_first + 0.2) if t < t_first + 1.2]
    assert 25 <= len(steady) <= 35, f"{len(steady)} REF per second, expected ~30"
    # Stale: the last motion PCMD left within command_timeout (150 ms) + one tick of the last command...
    last_motion_t = motion[-1][0]
    assert last_motion_t - t_last_pub < 0.150 + 0.034 + 0.05
    # ... and after the first hover not one motion command follows (never a repeat of an old command).
    first_hover_after = min(t for t, c in pcmds if c.endswith(",0,0,0,0,0") and t > last_motion_t - 1e-9)
    assert all(t < first_hover_after for t, _ in motion)
    # REF keeps the take-off bit while flying; sequence numbers strictly increase across datagrams.
    refs = _commands(drone, "REF", t_first)
    assert all(c.endswith(",290718208") for _, c in refs)
    seqs = [int(re.match(r"AT\*\w+=(\d+)", c).group(1)) for _, text in _texts(drone) for c in text.split("\r") if c]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_old_or_future_stamped_command_never_moves_the_drone(drone, link) -> None:
    _, bus = link
    pub = bus.publisher("control/command")
    wait_until(lambda: drone.config.get("video:video_channel") == "0", 20, "config handshake")
    t0 = time.monotonic()
    for _ in range(30):
        pub.put(ControlCommand(hover=False, roll=0.9, t_sample_ns=now_ns() - 400_000_000))  # 400 ms old
        time.sleep(1 / 30)
    wait_until(lambda: len(_commands(drone, "PCMD", t0)) > 30, 5, "PCMDs")
    assert all(c.endswith(",0,0,0,0,0") for _, c in _commands(drone, "PCMD", t0))


def test_ops_takeoff_land_emergency_and_refusals(drone, link) -> None:
    _, bus = link
    wait_until(lambda: drone.config.get("video:video_channel") == "0", 20, "config handshake")
    nav = bus.subscribe_latest("link/navdata", Navdata)
    drone.battery_percent = 10
    wait_until(lambda: (m := nav.get()) is not None and m.battery_pct == 10 and m.low_battery, 10, "10 % navdata")
    low = bus.request("takeoff", timeout_s=5)
    assert not low.ok and "battery 10 % is below the take-off minimum 20 %" in low.message
    assert drone.ctrl_state[0] == CtrlStateMajor.LANDED
    drone.battery_percent = 80
    trim = bus.request("trim", timeout_s=5)
    assert trim.ok and drone.ftrim_count >= 1
    calib = bus.request("calibrate_magneto", timeout_s=5)
    assert not calib.ok and "flying" in calib.message
    up = bus.request("takeoff", timeout_s=10)
    assert up.ok and drone.ctrl_state[0] in (CtrlStateMajor.HOVERING, CtrlStateMajor.FLYING)
    trim_air = bus.request("trim", timeout_s=5)
    assert not trim_air.ok and "ground" in trim_air.message
    calib = bus.request("calibrate_magneto", timeout_s=10)
    assert calib.ok, calib.message
    down = bus.request("land", timeout_s=10)
    assert down.ok and drone.ctrl_state[0] == CtrlStateMajor.LANDED
    assert bus.request("takeoff", timeout_s=10).ok
    em = bus.request("emergency", timeout_s=5)
    assert em.ok and "EMERGENCY" in em.message
    refused = bus.request("takeoff", timeout_s=5)
    assert not refused.ok and "emergency" in refused.message
    reset = bus.request("emergency", timeout_s=5)
    assert reset.ok and "cleared" in reset.message


def test_video_status_and_recovery(drone, link) -> None:
    _, bus = link
    video = bus.subscribe_fifo("link/video", VideoFrame, maxlen=1000)
    status = bus.subscribe_latest("link/status", LinkStatus)
    dec = H264Decoder()
    frames = []
    deadline = time.monotonic() + 20
    while len(frames) < 10 and time.monotonic() < deadline:
        v = video.get(timeout=1.0)
        if v is not None:
            frames.extend(dec.decode(v.data, v.frame_type))
    assert len(frames) >= 10 and frames[0].image.shape == (360, 640)
    wait_until(lambda: (s := status.get()) is not None and s.video_fps > 20 and s.navdata_rate_hz > 10, 10,
               "status with ~30 fps video and ~15 Hz navdata")  # fmt: skip
    # Garbage in the stream is skipped and counted; a dropped connection is re-made.
    assert drone.inject_video_garbage(b"\x00PaV" * 300)
    assert drone.drop_video_client()
    wait_until(lambda: (s := status.get()) is not None and s.video_reconnects >= 1 and s.video_connected, 15,
               "video reconnect")  # fmt: skip
    n = video.get(timeout=5.0)
    assert n is not None
    # Navdata silence → re-trigger; a drone reboot (sequence back to 1, bootstrap) → recovered, config re-sent.
    triggers = len(drone.navdata_triggers)
    drone.pause_navdata(1.6)
    wait_until(lambda: len(drone.navdata_triggers) > triggers, 10, "navdata re-trigger")
    drone.config.clear()
    drone.reset_sequence()
    wait_until(lambda: drone.config.get("general:navdata_demo") == "TRUE", 10, "config after reboot")
    wait_until(lambda: (s := status.get()) is not None and s.navdata_mode == "demo" and s.connected, 10,
               "demo navdata after reboot")  # fmt: skip
    # Corrupt navdata is counted, not fatal.
    bad = status.get().navdata_bad
    for _ in range(5):
        drone.send_raw_navdata(b"\x88\x77\x66\x55" + b"\xff" * 40)
    wait_until(lambda: status.get().navdata_bad >= bad + 5, 10, "bad navdata counted")


def test_full_mode_navdata_carries_raw_sensors(drone, router_endpoint, bus_factory) -> None:
    bus = bus_factory("tester")
    nav = bus.subscribe_fifo("link/navdata", Navdata, maxlen=10_000)
    status = bus.subscribe_latest("link/status", LinkStatus)
    proc = subprocess.Popen(
        [sys.executable, "-m", "dronestab", "link", "--drone", "127.0.0.1", "--no-video", "--navdata-mode", "full",
         "--navdata-port", str(drone.navdata_port), "--at-port", str(drone.at_port), "--connect", router_endpoint],
        env={**os.environ, "RUST_LOG": "error"},
    )  # fmt: skip
    try:
        wait_until(lambda: drone.config.get("general:navdata_demo") == "FALSE", 20, "full-mode CONFIG")
        assert "general:navdata_options" not in drone.config
        m = None
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and (m is None or m.acc_body is None):
            m = nav.get(timeout=1.0)
        assert m is not None and m.acc_body is not None and m.gyro_body is not None and m.pressure_pa is not None
        wait_until(lambda: (s := status.get()) is not None and s.navdata_mode == "full" and s.navdata_rate_hz > 150,
                   10, "~200 Hz full-mode navdata")  # fmt: skip
        assert not drone.video_client_connected
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
