"""SimModel (the simulator's DroneModel) without sockets: navdata options from the physics, client quirks,
scenario parsing."""

from __future__ import annotations

import math

import pytest

from services.link import navdata as nd
from services.sim.drone import SimDrone
from services.sim.model import SimModel
from services.sim.service import ScenarioError, load_scenario

TAGS = list(range(28))


def _packet(model: SimModel, t: float, seq: int = 1) -> nd.NavdataPacket:
    model.advance(t)
    options = [o for tag in TAGS if (o := model.option(tag, t)) is not None]
    return nd.parse_packet(nd.build_packet(int(model.state_bits(t)), seq, 0, options))


def _fly(model: SimModel, t0: float, t1: float, ref: int, keepalive: str = "pcmd") -> float:
    """Send what a client would at 30 Hz from t0 to t1; return t1."""
    t = t0
    while t < t1:
        model.advance(t)
        model.on_at_traffic(t)
        if keepalive == "pcmd":
            model.on_ref(ref, t)
            model.on_pcmd(0, 0.0, 0.0, 0.0, 0.0, t)
        t += 1 / 30
    model.advance(t1)
    return t1


def test_navdata_options_decode_to_the_true_state() -> None:
    drone = SimDrone(seed=3)
    model = SimModel(drone, renderer=None)
    landed = _packet(model, 0.5)
    demo = landed.demo
    assert demo is not None and demo.ctrl_state_major == nd.CtrlStateMajor.LANDED and demo.altitude == 0
    assert landed.checksum_ok is True and landed.skipped == 0
    t = _fly(model, 0.5, 10.0, ref=1 << 9)  # plain 512, without the SDK base bits (node-ar-drone)
    pkt = _packet(model, t, seq=2)
    demo = pkt.demo
    assert demo is not None and demo.ctrl_state_major in (nd.CtrlStateMajor.HOVERING, nd.CtrlStateMajor.FLYING)
    truth = drone.truth()
    assert abs(demo.altitude / 1000 - truth.height_above_floor_m) < 0.1
    assert 0.75 <= truth.position_world[2] <= 1.05
    assert pkt.state & nd.ArdroneState.FLY
    # Navdata angles are the truth in the drone's conventions, up to sensor noise, bias and trim (< ~2 deg).
    assert abs(demo.phi / 1000 - math.degrees(truth.roll_rad)) < 2.0
    assert abs(demo.theta / 1000 + math.degrees(truth.pitch_rad)) < 2.0
    time_opt = pkt.option(nd.Time)
    assert time_opt is not None
    assert abs(time_opt.total_s - (drone.drone_time_s() - drone.config.latency.navdata_latency_s) % 2048) < 0.02
    phys = pkt.option(nd.PhysMeasures)
    assert phys is not None and -1100 < phys.phys_accs[2] < -900  # ~1 g on native z (down), as the real capture
    assert pkt.option(nd.PressureRaw) is not None and pkt.option(nd.Magneto) is not None


def test_comwdg_only_keepalive_keeps_the_drone_flying_and_silence_loses_it() -> None:
    drone = SimDrone(seed=1)
    model = SimModel(drone, renderer=None)
    t = _fly(model, 0.0, 8.0, ref=0x11540000 | (1 << 9))
    # 5 s of COMWDG only (no REF/PCMD): traffic, so no LOST_COM.
    t = _fly(model, t, t + 5.0, ref=0, keepalive="comwdg")
    demo = _packet(model, t).demo
    assert demo is not None and demo.ctrl_state_major in (nd.CtrlStateMajor.HOVERING, nd.CtrlStateMajor.FLYING)
    assert demo.ctrl_state_minor != 8
    # Silence: ~2 s later the firmware reports LOST_COM, later it lands.
    model.advance(t + 3.0)
    demo = _packet(model, t + 3.0).demo
    assert demo is not None and demo.ctrl_state_major == nd.CtrlStateMajor.HOVERING and demo.ctrl_state_minor == 8
    model.advance(t + 15.0)
    demo = _packet(model, t + 15.0).demo
    assert demo is not None and demo.ctrl_state_major == nd.CtrlStateMajor.LANDED


def test_scenario_files(tmp_path) -> None:
    f = tmp_path / "s.toml"
    f.write_text('[[events]]\nt = 5\npush = [0.2, 0.0]\n[[events]]\nt = 2.5\ncamera = "covered"\n'
                 '[[events]]\nt = 9\nwind_mean_mps = 2.0\n')  # fmt: skip
    events = load_scenario(f)
    assert [e.t_s for e in events] == [2.5, 5.0, 9.0]
    assert events[1].push_m == (0.2, 0.0) and events[0].camera == "covered" and events[2].wind_mean_mps == 2.0
    for bad, msg in [
        ("[[events]]\nt = -1\npush = [0.1, 0]\n", "t = -1"),
        ("[[events]]\nt = 1\npush = [9, 0]\n", "push"),
        ("[[events]]\nt = 1\nshove = 1\n", "unknown key"),
        ('[[events]]\nt = 1\ncamera = "blurry"\n', "camera"),
        ("[[events]]\nt = 1\nwind_mean_mps = 99\n", "wind_mean_mps"),
        ("not toml [", "scenario"),
    ]:
        f.write_text(bad)
        with pytest.raises(ScenarioError, match=msg):
            load_scenario(f)
