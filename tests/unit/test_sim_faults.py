"""Fault injection pieces: FaultSpec validation, WireFaults windows and draws on a stepped clock (loss fraction,
bursts, the WiFi cut, corrupted records with their header kept, garbage that the link's parsers reject), the
scenario's fault events, `ctl fault` parsing, the bus garbage payloads, the stale-PCMD matcher of `eval faults`,
and a WiFi cut through a real DroneWireServer on loopback."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from schemas import codec, topics
from schemas.ops import OpsRequest
from services.eval.faults import stale_pcmds
from services.eval.garbage import KINDS, BusGarbage
from services.link import navdata, pave
from services.link.config import LinkConfig
from services.link.core import LinkCore
from services.ops.ctl import build_request
from services.sim.faults import FaultError, FaultSpec, WireFaults
from services.sim.service import ScenarioError, load_scenario
from tests.unit.test_sim_wire import FakeModel, make_server, wait_until


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def clock() -> Clock:
    return Clock()


def test_fault_spec_is_validated() -> None:
    for kwargs, msg in [
        ({"name": "meteor"}, "unknown fault"),
        ({"name": "wifi-cut", "duration_s": -1.0}, "duration"),
        ({"name": "navdata-loss", "probability": 1.5}, "probability"),
        ({"name": "garbage-navdata", "rate_hz": 0.0}, "rate"),
        ({"name": "battery"}, "battery_pct"),
    ]:
        with pytest.raises(FaultError, match=msg):
            FaultSpec(**kwargs)  # type: ignore[arg-type]
    assert FaultSpec("navdata-loss").p == 0.2 and FaultSpec("garbage-video").rate == 20.0
    with pytest.raises(FaultError, match="not a wire fault"):
        WireFaults().start(FaultSpec("battery", battery_pct=10.0))


def test_window_opens_and_closes_and_is_reported_once(clock: Clock) -> None:
    f = WireFaults(clock=clock)
    f.start(FaultSpec("navdata-burst", duration_s=0.5))
    assert f.drop_navdata(clock.t) and f.drop_navdata(clock.t + 0.499)
    assert not f.drop_uplink(clock.t)  # a burst is navdata only
    clock.t += 0.5
    assert not f.drop_navdata(clock.t)
    assert [s.name for s in f.pop_ended()] == ["navdata-burst"]
    assert f.pop_ended() == []
    assert f.counters.navdata_dropped == 2


def test_navdata_loss_fraction_is_repeatable_for_a_seed(clock: Clock) -> None:
    def draws(seed: int) -> list[bool]:
        f = WireFaults(seed, clock=clock)
        f.start(FaultSpec("navdata-loss", duration_s=10.0, probability=0.2))
        return [f.drop_navdata(clock.t + i * 0.005) for i in range(2000)]

    a = draws(1)
    assert a == draws(1) and a != draws(2)
    assert 0.17 <= sum(a) / len(a) <= 0.23


def test_wifi_cut_drops_everything_both_ways(clock: Clock) -> None:
    f = WireFaults(clock=clock)
    f.start(FaultSpec("wifi-cut", duration_s=3.0))
    assert f.drop_navdata(clock.t + 1) and f.drop_uplink(clock.t + 1) and f.video_blocked(clock.t + 1)
    assert not (f.drop_navdata(clock.t + 3) or f.drop_uplink(clock.t + 3) or f.video_blocked(clock.t + 3))
    assert f.counters.uplink_dropped == 1


def test_corrupted_record_keeps_its_header_and_changes_its_payload(clock: Clock) -> None:
    payload = bytes(range(256)) * 8
    record = pave.build_record(payload, frame_type=pave.FrameType.IDR, frame_number=1, timestamp_ms=5)
    f = WireFaults(3, clock=clock)
    assert f.corrupt_record(record, clock.t) == record  # no fault in force
    f.start(FaultSpec("video-corrupt", duration_s=1.0, probability=1.0))
    damaged = f.corrupt_record(record, clock.t)
    header = pave.PaveHeader.unpack(record)
    assert len(damaged) == len(record) and damaged[: header.header_size] == record[: header.header_size]
    assert damaged[header.header_size :] != payload
    parsed = list(pave.PaveStreamParser().feed(damaged + record))
    assert [r.header.frame_number for r in parsed] == [1, 1]  # still framed: the next record is found
    assert f.counters.video_records_corrupted == 1


def test_garbage_comes_at_its_rate_and_the_link_rejects_every_datagram(clock: Clock) -> None:
    f = WireFaults(5, clock=clock)
    f.start(FaultSpec("garbage-navdata", duration_s=1.0, rate_hz=50.0))
    datagrams: list[bytes] = []
    for _ in range(100):  # 1 s in 10 ms steps
        datagrams += f.garbage_datagrams(clock.t)
        clock.t += 0.01
    assert 49 <= len(datagrams) <= 51
    assert any(d.startswith(navdata.NAVDATA_MAGIC.to_bytes(4, "little")) for d in datagrams)
    core = LinkCore(LinkConfig())
    assert all(core.on_navdata(d, 1) is None for d in datagrams)
    assert core.counters.navdata_bad == len(datagrams) and core.counters.navdata_packets == 0


def test_garbage_in_the_video_stream_is_skipped_by_the_parser(clock: Clock) -> None:
    f = WireFaults(9, clock=clock)
    f.start(FaultSpec("garbage-video", duration_s=1.0, rate_hz=20.0))
    clock.t += 0.5
    garbage = f.garbage_video(clock.t)
    assert f.counters.garbage_video_bytes == len(garbage) > 0
    good = [pave.build_record(bytes([0, 0, 0, 1, 0x65]) + bytes(300), frame_type=pave.FrameType.P,
                              frame_number=n, timestamp_ms=n) for n in (7, 8)]  # fmt: skip
    parser = pave.PaveStreamParser()
    frames = [r.header.frame_number for r in parser.feed(good[0] + garbage + good[1]) if r.payload]
    assert frames[0] == 7 and frames[-1] == 8
    assert parser.stats.garbage_bytes > 0


def test_scenario_fault_events(tmp_path) -> None:
    f = tmp_path / "s.toml"
    f.write_text('[[events]]\nt = 5\nfault = "wifi-cut"\nduration_s = 3\n'
                 '[[events]]\nt = 1\nfault = "navdata-loss"\nduration_s = 10\nprobability = 0.2\n'
                 '[[events]]\nt = 2\nfault = "battery"\nbattery_pct = 12\n')  # fmt: skip
    events = load_scenario(f)
    assert [(e.t_s, e.fault) for e in events] == [
        (1.0, FaultSpec("navdata-loss", 10.0, probability=0.2)),
        (2.0, FaultSpec("battery", battery_pct=12.0)),
        (5.0, FaultSpec("wifi-cut", 3.0)),
    ]
    for bad, msg in [
        ('[[events]]\nt = 1\nfault = "meteor"\n', "fault = 'meteor'"),
        ("[[events]]\nt = 1\nduration_s = 3\n", "without fault"),
        ('[[events]]\nt = 1\nfault = "wifi-cut"\nduration_s = "long"\n', "must be a number"),
        ('[[events]]\nt = 1\nfault = "navdata-loss"\nprobability = 2\n', "probability"),
    ]:
        f.write_text(bad)
        with pytest.raises(ScenarioError, match=msg):
            load_scenario(f)


def test_ctl_fault_requests() -> None:
    req = build_request("fault", ["navdata-loss", "10", "0.3"], 5.0)
    assert (req.verb, req.fault, req.duration_s, req.probability, req.rate_hz) == (
        "fault",
        "navdata-loss",
        10,
        0.3,
        None,
    )
    req = build_request("fault", ["garbage-video", "5", "40"], 5.0)
    assert (req.rate_hz, req.probability) == (40.0, None)
    assert build_request("fault", ["battery", "12"], 5.0).battery_pct == 12.0
    for words in ([], ["meteor", "1"], ["wifi-cut"], ["wifi-cut", "x"], ["battery"]):
        with pytest.raises(ValueError, match=r"usage|fault"):
            build_request("fault", words, 5.0)


def test_bus_garbage_never_decodes_as_the_keys_type() -> None:
    fake_session = SimpleNamespace(declare_publisher=lambda key: SimpleNamespace(put=None, undeclare=None))
    g = BusGarbage(SimpleNamespace(session=fake_session, key=lambda t: t, drone_id="ardrone"), seed=1)
    for msg_type in [*topics.TOPICS.values(), OpsRequest]:
        good = codec.encode(msg_type())
        for kind in KINDS * 5:
            data = g.payload(msg_type, good, kind)
            assert data, "an empty ops payload would be a default request"
            with pytest.raises(codec.SchemaError):
                codec.decode(data, msg_type)


def test_stale_pcmd_matching() -> None:
    ms = 1_000_000
    f32 = float(np.float32(0.1))
    commands = [(1000 * ms, (f32, 0.0, 0.0, 0.0)), (2000 * ms, (0.2, 0.0, 0.0, 0.0))]
    arrivals = [
        (900 * ms, (0.3, 0.0, 0.0, 0.0)),  # before the cut ended: not counted
        (1100 * ms, (f32, 0.0, 0.0, 0.0)),  # 100 ms old: fresh
        (1200 * ms, (f32, 0.0, 0.0, 0.0)),  # 200 ms old: stale
        (1300 * ms, (0.2, 0.0, 0.0, 0.0)),  # its command is sampled later: unmatched (never seen on the bus)
        (2100 * ms, (0.5, 0.0, 0.0, 0.0)),  # after the commands were collected: not judged
    ]
    assert stale_pcmds(arrivals, commands, after_ns=1000 * ms, before_ns=2050 * ms) == (3, 1, 1)


def test_wifi_cut_through_the_wire_server() -> None:
    """Navdata stops, AT datagrams and triggers vanish for the cut, and everything flows again after it."""
    from tests.unit.test_sim_wire import Client

    model = FakeModel()
    with make_server(model) as server:
        client = Client(server)
        try:
            client.full_mode()
            server.faults.start(FaultSpec("wifi-cut", duration_s=0.5))
            client.packets(0.05)  # what was already in the socket buffer
            received_before = len(server.received)
            during = client.packets(0.3, keepalive=lambda: client.command("COMWDG"))
            assert during == []
            assert len(server.received) == received_before
            assert server.faults.counters.uplink_dropped > 0 and server.faults.counters.navdata_dropped > 0
            assert wait_until(lambda: not server.faults.active("wifi-cut"), timeout=1.0)
            after = client.packets(0.2, keepalive=lambda: client.command("COMWDG"))
            assert len(after) > 10 and len(server.received) > received_before
        finally:
            client.close()
    assert not model.violations
