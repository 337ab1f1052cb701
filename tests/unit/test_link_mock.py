"""The mock link's in-process transport: LinkCore through `SimTransport` to a `DroneEndpoint` sends exactly the AT
bytes it sends through the real sockets (`UdpTcpTransport`) to a `DroneWireServer`, and the endpoint applies them
the same way; `DroneSide` schedules navdata and video as the wire server does (video records due
`video_latency_s` after exposure, stamped with the drone clock at exposure)."""

from __future__ import annotations

import time
from collections.abc import Callable

import msgspec
import numpy as np
import numpy.typing as npt
import pytest

from schemas.control_command import ControlCommand
from services.link import navdata as nd
from services.link.config import LinkConfig
from services.link.core import NAVDATA_TRIGGER, LinkCore
from services.link.mock import DroneSide, MockOptions, SimTransport, SteppedClock
from services.link.pave import PaveStreamParser
from services.link.service import DroneTransport, UdpTcpTransport
from services.sim.wire import DroneEndpoint, DroneWireServer, NavdataMode

TICK_NS = 33_333_333  # one sender tick at 30 Hz
STEPS = 40


class LevelModel:
    """A landed drone that never moves: state bits 0, every option the server's zero/time option."""

    def __init__(self) -> None:
        self.image = np.tile(np.arange(640, dtype=np.uint8), (360, 1))

    def advance(self, t: float) -> None: ...
    def on_ref(self, value: int, t: float) -> None: ...
    def on_pcmd(self, flag: int, roll: float, pitch: float, gaz: float, yaw: float, t: float, **_: object) -> None: ...
    def on_ftrim(self, t: float) -> None: ...
    def on_calib(self, t: float) -> None: ...
    def on_config(self, key: str, value: str, t: float) -> None: ...
    def on_at_traffic(self, t: float) -> None: ...
    def on_reboot(self, t: float) -> None: ...

    def state_bits(self, t: float) -> nd.ArdroneState:
        return nd.ArdroneState(0)

    def option(self, tag: int, t: float) -> bytes | None:
        return None

    def frame(self, t: float) -> npt.NDArray[np.uint8]:
        return self.image


def operator_actions(core: LinkCore, step: int, now_ns: int) -> None:
    """What an operator and a controller do during the scripted run (the config handshake runs first)."""
    if 20 <= step < 24:
        cmd = ControlCommand(hover=False, pitch=0.3, roll=-0.2, yaw_rate=0.1, vz=0.05, t_sample_ns=now_ns)
        core.set_command(msgspec.structs.replace(cmd, sequence=step), now_ns)
    elif step == 26:
        core.send_ftrim()
    elif step == 28:
        core.set_takeoff(True)
    elif step == 32:
        core.trigger_emergency()


def run_script(transport: DroneTransport, next_packet: Callable[[int, int], bytes]) -> list[bytes]:
    """Drive a LinkCore through `transport` for STEPS sender ticks on a synthetic bus clock, feeding it after each
    tick one navdata packet built after the tick's datagrams were applied. Returns every AT datagram sent."""
    core = LinkCore(LinkConfig(drone_address="127.0.0.1"))
    sent: list[bytes] = []
    triggers = 0
    for step in range(STEPS):
        now = (step + 1) * TICK_NS
        operator_actions(core, step, now)
        if core.needs_trigger(now):  # what LinkService.send_tick does
            transport.send_navdata_trigger(NAVDATA_TRIGGER)
            core.mark_triggered(now)
            triggers += 1
        for dgram in core.tick(now):
            transport.send_at(dgram)
            sent.append(dgram)
        core.on_navdata(next_packet(len(sent), triggers), now)
    assert core.config_pending == 0, "the config handshake did not finish"
    return sent


def test_sim_transport_sends_the_socket_paths_at_bytes() -> None:
    # In process: the endpoint on a stepped clock; each packet built right after the tick.
    clock = SteppedClock()
    endpoint = DroneEndpoint(LevelModel(), video=False, clock=clock).power_on()
    transport = SimTransport(endpoint, "test", video=False)

    def next_in_process(_sent: int, _triggers: int) -> bytes:
        clock.advance(TICK_NS / 1e9)
        packet = endpoint.build_navdata().packet
        assert packet is not None
        return packet

    sent_sim = run_script(transport, next_in_process)

    # Over sockets: a wire server on loopback, navdata fast so each wait is short.
    server = DroneWireServer(LevelModel(), "127.0.0.1", navdata_port=0, at_port=0, video=False, control=False,
                             ftp=False, bootstrap_rate_hz=200, demo_rate_hz=200, thread_prefix="test-mock")  # fmt: skip
    with server:
        cfg = LinkConfig(drone_address="127.0.0.1", navdata_port=server.navdata_port, at_port=server.at_port)
        udp = UdpTcpTransport(cfg)

        def next_over_udp(sent: int, triggers: int) -> bytes:
            deadline = time.monotonic() + 5.0
            while len(server.received) < sent or len(server.navdata_triggers) < triggers:
                assert time.monotonic() < deadline, "the wire server did not get the datagrams"
                time.sleep(0.001)
            first_after = server.next_sequence  # packets from here on were built after the datagrams applied
            while True:
                assert time.monotonic() < deadline, "no navdata from the wire server"
                data = udp.recv_navdata(0.5)
                if data is not None and nd.parse_packet(data).sequence >= first_after:
                    return data

        try:
            sent_udp = run_script(udp, next_over_udp)
        finally:
            udp.close()

    assert sent_sim == sent_udp
    assert [d for _, d in endpoint.received] == sent_sim == [d for _, d in server.received]
    assert endpoint.applied == server.applied and endpoint.config == server.config
    assert endpoint.ftrim_count == server.ftrim_count == 1
    assert endpoint.navdata_mode is server.navdata_mode is NavdataMode.DEMO
    # The exact bytes: no REF before the first navdata, then the bootstrap handshake, commands, take-off, emergency.
    assert sent_sim[0] == b"AT*PCMD=1,0,0,0,0,0\r"
    assert sent_sim[1] == b'AT*CONFIG=2,"general:navdata_demo","TRUE"\rAT*REF=3,290717696\rAT*PCMD=4,0,0,0,0,0\r'
    pcmds = [c for c in endpoint.applied if c.name == "PCMD" and c.args[0] == 1]
    # Four commands 33 ms apart, the last one valid for 150 ms more: 8 motion PCMDs, then hover again.
    assert len(pcmds) == 8 and all(c.args[1:] == pcmds[0].args[1:] for c in pcmds)
    assert [c for c in endpoint.applied if c.name == "PCMD"][-1].args == (0, 0, 0, 0, 0)
    refs = [int(c.args[0]) for c in endpoint.applied if c.name == "REF"]
    start = [i for i, r in enumerate(refs) if r & (1 << 9)]  # START: take-off wanted
    select = [i for i, r in enumerate(refs) if r & (1 << 8)]  # SELECT: the emergency edge, emergency_ticks long
    assert start and len(select) == LinkConfig().emergency_ticks and start[0] < select[0]
    assert endpoint.config["general:navdata_options"] == str(LinkConfig().navdata_options)


def test_drone_side_schedules_navdata_and_delays_video() -> None:
    clock = SteppedClock()
    endpoint = DroneEndpoint(LevelModel(), video=True, clock=clock, drone_clock_start_s=1000.0).power_on()
    drone = DroneSide(endpoint, video=True, video_latency_s=0.12)
    assert drone.poll_navdata(0.0) is None  # no trigger yet: nothing is sent
    endpoint.receive_trigger(("in-process", 0), NAVDATA_TRIGGER)
    packets = []
    records: list[tuple[float, bytes]] = []
    for _ in range(1000):  # 1 s in 1 ms ticks
        clock.advance(0.001)
        now = clock()
        if (packet := drone.poll_navdata(now)) is not None:
            packets.append(packet)
        records += [(now, rec) for rec, _ in drone.poll_video(now)]
    assert 14 <= len(packets) <= 16  # bootstrap at 15 Hz
    assert all(nd.parse_packet(p).state & nd.ArdroneState.NAVDATA_BOOTSTRAP for p in packets)
    assert 26 <= len(records) <= 27  # 30 fps, the first one 120 ms after its exposure
    parser = PaveStreamParser()
    for i, (delivered, data) in enumerate(records):
        (record,) = parser.feed(data)
        exposure_s = record.header.timestamp_ms / 1000.0 - 1000.0  # PaVE stamp: the drone clock at exposure
        assert delivered - exposure_s == pytest.approx(0.12, abs=0.0015)
        assert record.header.frame_number == i + 1
    assert parser.feed(b"") == []


def test_sim_transport_video_stream_and_navdata_inbox() -> None:
    endpoint = DroneEndpoint(LevelModel(), video=True, clock=SteppedClock())
    transport = SimTransport(endpoint, "test", video=True)
    transport.deliver_video(b"lost", True)  # nobody connected
    stream = transport.open_video()
    assert stream.recv(0.0) is None
    transport.deliver_video(b"idr", True)
    transport.deliver_video(b"p", False)
    assert stream.recv(0.0) == b"idrp"
    assert transport.video_records_dropped == 1 and transport.video_records_delivered == 2
    second = transport.open_video()  # one client at a time: the first one sees the stream closed
    assert stream.recv(0.0) == b"" and second.recv(0.0) is None
    transport.deliver_navdata(b"one")
    transport.deliver_navdata(b"two")
    assert transport.recv_navdata(0.0) == b"one" and transport.recv_navdata(0.0) == b"two"
    assert transport.recv_navdata(0.01) is None
    transport.close()
    assert second.recv(0.0) == b""
    with pytest.raises(OSError):
        transport.send_at(b"AT*COMWDG=1\r")
    with pytest.raises(ConnectionRefusedError):
        SimTransport(endpoint, "test", video=False).open_video()


@pytest.mark.parametrize(("field", "value"), [("speed", -1.0), ("speed", 1000.0), ("tick_s", 0.0), ("tick_s", 1.0)])
def test_mock_options_ranges(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=f"mock.{field}"):
        MockOptions(**{field: value})  # type: ignore[arg-type]
