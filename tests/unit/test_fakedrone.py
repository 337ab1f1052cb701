"""FakeDrone driven by a plain raw-socket client: navdata bootstrap / demo / full, CONFIG ack, the flight script,
AT sequence rules, the watchdogs, the fault hooks, and the PaVE/H.264 video stream, all on 127.0.0.1 free ports.

Waits are polling loops bounded by deadlines (`wait_until`, `NavClient.wait_packet`), never fixed sleeps."""

from __future__ import annotations

import itertools
import socket
import threading
import time
from collections.abc import Callable, Iterator

import av
import pytest

from services.link import at, navdata
from services.link.fakedrone import FakeDrone, NavdataMode, main, read_frame_code
from services.link.navdata import ArdroneState, CtrlStateMajor, NavdataPacket, OptionTag
from services.link.pave import FrameType, PaveRecord, PaveStreamParser
from services.link.video_decode import H264Decoder

HOST = "127.0.0.1"
TRIGGER = b"\x01\x00\x00\x00"  # what the SDK sends
KEEPALIVE_S = 0.03  # [s] AT period of the test client while waiting (the SDK sends every 20-30 ms)


def wait_until(pred: Callable[[], bool], timeout: float = 2.0, interval: float = 0.005) -> bool:
    """Poll `pred` until it holds or `timeout` [s] passes; return whether it held."""
    deadline = time.monotonic() + timeout
    while True:
        if pred():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval)


class NavClient:
    """A minimal drone client: one UDP socket for navdata (triggers from it), one for AT commands."""

    def __init__(self, drone: FakeDrone) -> None:
        self.drone = drone
        self.nav = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.nav.bind((HOST, 0))
        self.at_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.enc = at.AtEncoder()
        self.sources: set[tuple[str, int]] = set()

    def close(self) -> None:
        self.nav.close()
        self.at_sock.close()

    def trigger(self, data: bytes = TRIGGER) -> None:
        self.nav.sendto(data, (HOST, self.drone.navdata_port))

    def send(self, *commands: str) -> bytes:
        datagram = "".join(commands).encode("ascii")
        self.at_sock.sendto(datagram, (HOST, self.drone.at_port))
        return datagram

    def send_and_wait(self, *commands: str) -> bytes:
        """Send one datagram and wait until the drone has recorded it."""
        count = len(self.drone.received)
        datagram = self.send(*commands)
        assert wait_until(lambda: len(self.drone.received) > count)
        return datagram

    def recv_raw(self, timeout: float) -> bytes | None:
        self.nav.settimeout(max(timeout, 1e-4))
        try:
            data, source = self.nav.recvfrom(65535)
        except TimeoutError:
            return None
        self.sources.add(source)
        return data

    def wait_packet(
        self,
        pred: Callable[[NavdataPacket], bool] = lambda p: True,
        timeout: float = 2.0,
        keepalive: Callable[[], object] | None = None,
    ) -> NavdataPacket:
        """The first navdata packet satisfying `pred` within `timeout` [s]; `keepalive` runs every KEEPALIVE_S."""
        deadline = time.monotonic() + timeout
        next_keepalive = time.monotonic()
        while (now := time.monotonic()) < deadline:
            if keepalive is not None and now >= next_keepalive:
                keepalive()
                next_keepalive = now + KEEPALIVE_S
            data = self.recv_raw(min(deadline - now, KEEPALIVE_S))
            if data is None:
                continue
            packet = navdata.parse_packet(data)  # verifies the checksum
            if pred(packet):
                return packet
        raise AssertionError("no matching navdata packet before the deadline")

    def fly_keepalive(self, takeoff: bool) -> Callable[[], object]:
        return lambda: self.send(self.enc.ref(takeoff), self.enc.hover())


def major(packet: NavdataPacket) -> int:
    demo = packet.demo
    assert demo is not None
    return demo.ctrl_state_major


@pytest.fixture
def drone() -> Iterator[FakeDrone]:
    with FakeDrone(HOST, navdata_port=0, at_port=0, video_port=0, video=False) as fake:
        yield fake


@pytest.fixture
def client(drone: FakeDrone) -> Iterator[NavClient]:
    c = NavClient(drone)
    yield c
    c.close()


def go_demo(client: NavClient) -> None:
    client.trigger()
    client.wait_packet()
    client.send(client.enc.config("general:navdata_demo", "TRUE"))
    client.wait_packet(lambda p: not p.state & ArdroneState.NAVDATA_BOOTSTRAP)


def test_free_ports_are_exposed(drone: FakeDrone) -> None:
    assert drone.navdata_port > 0 and drone.at_port > 0
    assert drone.navdata_port != drone.at_port


def test_bootstrap_packets_after_any_trigger(drone: FakeDrone, client: NavClient) -> None:
    client.trigger(b"\x01")  # node's one-byte trigger
    packets = [client.wait_packet() for _ in range(3)]
    for packet in packets:
        assert packet.size == navdata.BOOTSTRAP_PACKET_SIZE == 24
        assert packet.checksum_ok is True
        assert packet.state & ArdroneState.NAVDATA_BOOTSTRAP
        assert packet.state & ArdroneState.COM_WATCHDOG  # no AT yet
        assert int(packet.state) == 0x4F800C10  # the real bootstrap word
    assert [p.sequence for p in packets] == sorted({p.sequence for p in packets})
    assert client.sources == {(HOST, drone.navdata_port)}  # sent from the navdata port (pyardrone needs it)
    assert drone.navdata_triggers[0][1:] == (client.nav.getsockname(), b"\x01")
    assert drone.navdata_client == client.nav.getsockname()


def test_demo_config_ack_and_options(drone: FakeDrone, client: NavClient) -> None:
    client.trigger()
    client.wait_packet()
    sent = client.send_and_wait(client.enc.config("general:navdata_demo", "TRUE"))
    assert drone.received[-1][1] == sent  # exact bytes recorded
    packet = client.wait_packet(lambda p: not p.state & ArdroneState.NAVDATA_BOOTSTRAP)
    assert packet.state & ArdroneState.NAVDATA_DEMO
    assert packet.state & ArdroneState.COMMAND_ACK
    assert packet.size == 500  # default options: DEMO | VISION_DETECT
    assert set(packet.options) == {OptionTag.DEMO, OptionTag.VISION_DETECT, OptionTag.CHECKSUM}
    demo = packet.demo
    assert demo is not None
    assert demo.ctrl_state_major == CtrlStateMajor.LANDED
    assert demo.vbat_flying_percentage == 80
    assert demo.altitude == 0
    assert drone.config == {"general:navdata_demo": "TRUE"}
    assert drone.navdata_mode is NavdataMode.DEMO

    client.send(client.enc.ctrl(at.CtrlMode.ACK))
    client.wait_packet(lambda p: not p.state & ArdroneState.COMMAND_ACK)

    mask = (1 << OptionTag.DEMO) | (1 << OptionTag.TIME)
    client.send(client.enc.config("general:navdata_options", str(mask)))
    packet = client.wait_packet(lambda p: bool(p.state & ArdroneState.COMMAND_ACK))  # every CONFIG acks again
    packet = client.wait_packet(lambda p: OptionTag.TIME in p.options)
    assert packet.size == 16 + 148 + 8 + 8
    assert set(packet.options) == {OptionTag.DEMO, OptionTag.TIME, OptionTag.CHECKSUM}
    client.send(f"AT*CTRL={client.enc.next_seq},0\r")  # the one-argument ack some clients send
    client.wait_packet(lambda p: not p.state & ArdroneState.COMMAND_ACK)


def test_time_option_is_the_drone_clock(drone: FakeDrone, client: NavClient) -> None:
    t_started = time.monotonic()
    go_demo(client)
    client.send(client.enc.config("general:navdata_options", str((1 << OptionTag.DEMO) | (1 << OptionTag.TIME))))
    packet = client.wait_packet(lambda p: OptionTag.TIME in p.options)
    elapsed = time.monotonic() - t_started
    option = packet.option(navdata.Time)
    assert option is not None
    assert 1000.0 <= option.total_s <= 1000.0 + elapsed + 0.1


def test_full_mode_every_option_at_200_hz(drone: FakeDrone, client: NavClient) -> None:
    client.trigger()
    client.wait_packet()
    client.send(client.enc.config("general:navdata_demo", "FALSE"))
    packet = client.wait_packet(lambda p: not p.state & ArdroneState.NAVDATA_BOOTSTRAP)
    assert packet.size == 1916
    assert not packet.state & ArdroneState.NAVDATA_DEMO
    assert packet.skipped == 0 and not packet.unknown
    assert [int(o.tag) if isinstance(o, navdata.RawOption) else o.TAG for o in packet.ordered_options] == list(
        range(28)
    )
    raw = packet.option(navdata.RawMeasures)
    assert raw is not None and raw.vbat_raw > 10_000
    packet = client.wait_packet(lambda p: bool(p.state & ArdroneState.COM_WATCHDOG))
    assert int(packet.state) == 0x4F8000D0 & ~ArdroneState.CAMERA  # the real landed full-mode word, no video
    start, count = time.monotonic(), 0
    while time.monotonic() - start < 0.3:
        client.wait_packet()
        count += 1
    assert count >= 30  # ~60 at 200 Hz; loose bound for a loaded machine


def test_takeoff_hover_fly_land(drone: FakeDrone, client: NavClient) -> None:
    go_demo(client)
    fly = client.fly_keepalive(takeoff=True)
    t0 = time.monotonic()
    packet = client.wait_packet(lambda p: major(p) == CtrlStateMajor.TRANS_TAKEOFF, keepalive=fly)
    assert packet.state & ArdroneState.FLY
    packet = client.wait_packet(lambda p: major(p) == CtrlStateMajor.HOVERING, keepalive=fly)
    assert time.monotonic() - t0 < 1.5
    assert packet.state & ArdroneState.FLY
    assert packet.demo is not None and packet.demo.altitude == 800

    def move() -> None:
        client.send(client.enc.ref(True), client.enc.pcmd(at.PcmdFlag.PROGRESSIVE, 0.5, -0.8, 0.0, 1.0))

    client.wait_packet(lambda p: major(p) == CtrlStateMajor.FLYING, keepalive=move)
    pcmd = drone.last_pcmd
    assert pcmd is not None
    assert (pcmd.flag, pcmd.roll, pcmd.gaz, pcmd.yaw) == (1, 0.5, 0.0, 1.0)
    assert pcmd.pitch == pytest.approx(-0.8)
    client.wait_packet(lambda p: major(p) == CtrlStateMajor.HOVERING, keepalive=fly)  # flag 0: hover

    land = client.fly_keepalive(takeoff=False)
    client.wait_packet(lambda p: major(p) == CtrlStateMajor.TRANS_LANDING, keepalive=land)
    packet = client.wait_packet(lambda p: major(p) == CtrlStateMajor.LANDED, keepalive=land)
    assert not packet.state & ArdroneState.FLY
    assert packet.demo is not None and packet.demo.altitude == 0


def test_emergency_edge_and_reset(drone: FakeDrone, client: NavClient) -> None:
    go_demo(client)
    client.send(client.enc.ref(False, emergency=True))
    packet = client.wait_packet(lambda p: bool(p.state & ArdroneState.EMERGENCY))
    assert major(packet) == CtrlStateMajor.DEFAULT
    assert not packet.state & ArdroneState.FLY
    client.send(client.enc.ref(False, emergency=True))  # held high: no new edge
    client.send(client.enc.ref(True))  # take-off refused in emergency
    client.wait_packet(lambda p: bool(p.state & ArdroneState.EMERGENCY) and major(p) == CtrlStateMajor.DEFAULT)
    client.send(client.enc.ref(False), client.enc.ref(False, emergency=True))  # a new 0 -> 1 edge: reset
    packet = client.wait_packet(lambda p: not p.state & ArdroneState.EMERGENCY)
    assert major(packet) == CtrlStateMajor.LANDED


def test_emergency_in_flight(drone: FakeDrone, client: NavClient) -> None:
    go_demo(client)
    client.wait_packet(lambda p: major(p) == CtrlStateMajor.HOVERING, keepalive=client.fly_keepalive(True))
    client.send(client.enc.ref(True, emergency=True))
    packet = client.wait_packet(lambda p: bool(p.state & ArdroneState.EMERGENCY))
    assert not packet.state & ArdroneState.FLY
    assert packet.demo is not None and packet.demo.altitude == 0


def test_at_sequence_rules(drone: FakeDrone, client: NavClient) -> None:
    client.send_and_wait('AT*CONFIG=0,"test:a","0"\r')  # seq 0 accepted by a fresh drone (node starts at 0)
    client.send_and_wait('AT*CONFIG=10,"test:b","10"\r')
    client.send_and_wait('AT*CONFIG=9,"test:c","9"\r')  # stale: ignored
    client.send_and_wait('AT*CONFIG=10,"test:d","10"\r')  # not greater: ignored
    client.send_and_wait('AT*CONFIG=1,"test:e","1"\r\nAT*CONFIG=2,"test:f","2"\r')  # seq 1 resets the counter
    assert drone.config == {"test:a": "0", "test:b": "10", "test:e": "1", "test:f": "2"}
    assert [c.seq for c in drone.commands] == [0, 10, 9, 10, 1, 2]
    assert [c.seq for c in drone.applied] == [0, 10, 1, 2]
    client.send_and_wait("AT*REF=3,garbage\rAT*COMWDG=3\r" + "x" * 2000)  # over 1024 bytes: rejected whole
    assert drone.rejected_datagrams == 1
    assert drone.comwdg_count == 0
    client.send_and_wait("AT*BOGUS\rAT*COMWDG=3\rAT*PMODE=4,2\r")  # malformed skipped, unknown ignored
    assert drone.comwdg_count == 1
    assert drone.malformed_commands == 1
    assert [raw for _, raw in drone.received][-1] == b"AT*BOGUS\rAT*COMWDG=3\rAT*PMODE=4,2\r"
    times = [t for t, _ in drone.received]
    assert times == sorted(times)


def test_com_watchdog_bit(drone: FakeDrone, client: NavClient) -> None:
    client.trigger()
    client.wait_packet()
    client.send(client.enc.config("general:navdata_demo", "FALSE"))  # 200 Hz: watchdog changes are seen
    keep = lambda: client.send(client.enc.comwdg())  # noqa: E731
    client.wait_packet(lambda p: not p.state & ArdroneState.COM_WATCHDOG, keepalive=keep)
    client.wait_packet(lambda p: bool(p.state & ArdroneState.COM_WATCHDOG))  # silence > 50 ms
    assert drone.comwdg_count >= 1


def test_lost_com_hovers_then_lands() -> None:
    with FakeDrone(
        HOST, navdata_port=0, at_port=0, video=False, lost_com_s=0.2, lost_com_land_s=0.2, takeoff_s=0.2, land_s=0.2
    ) as drone:
        client = NavClient(drone)
        try:
            go_demo(client)
            client.wait_packet(lambda p: major(p) == CtrlStateMajor.HOVERING, keepalive=client.fly_keepalive(True))
            t_silent = time.monotonic()
            packet = client.wait_packet(lambda p: p.demo is not None and p.demo.ctrl_state_minor == 8)
            assert major(packet) == CtrlStateMajor.HOVERING  # LOST_COM
            assert packet.state & ArdroneState.COM_LOST
            assert time.monotonic() - t_silent >= 0.15
            client.wait_packet(lambda p: major(p) == CtrlStateMajor.TRANS_LANDING)
            packet = client.wait_packet(lambda p: major(p) == CtrlStateMajor.LANDED)
            assert not packet.state & ArdroneState.FLY
        finally:
            client.close()


def test_ftrim_and_calib(drone: FakeDrone, client: NavClient) -> None:
    drone.magneto_calib_s = 0.3  # settable script timing (1 s by default)
    go_demo(client)
    drone.theta_mdeg, drone.phi_mdeg, drone.psi_mdeg = 2974.0, 550.0, 1933.0
    packet = client.wait_packet(lambda p: p.demo is not None and p.demo.theta == 2974.0)
    assert packet.demo is not None and packet.demo.psi == 1933.0
    client.send_and_wait(client.enc.ftrim())
    assert drone.ftrim_count == 1
    packet = client.wait_packet(lambda p: p.demo is not None and p.demo.theta == 0.0)
    assert packet.demo is not None and packet.demo.phi == 0.0

    fly = client.fly_keepalive(True)
    client.wait_packet(lambda p: major(p) == CtrlStateMajor.HOVERING, keepalive=fly)
    drone.theta_mdeg = 1000.0
    client.send_and_wait(client.enc.ftrim())  # in the air: counted, attitude untouched
    assert drone.ftrim_count == 2 and drone.theta_mdeg == 1000.0
    client.send(client.enc.calib(0))
    packet = client.wait_packet(lambda p: p.demo is not None and p.demo.ctrl_state_minor == 12, keepalive=fly)
    assert major(packet) == CtrlStateMajor.HOVERING
    client.wait_packet(lambda p: p.demo is not None and p.demo.ctrl_state_minor == 0, keepalive=fly)
    assert drone.calib_count == 1


def test_battery_low_bit(drone: FakeDrone, client: NavClient) -> None:
    go_demo(client)
    drone.battery_percent = 15
    packet = client.wait_packet(lambda p: bool(p.state & ArdroneState.VBAT_LOW))
    assert packet.demo is not None and packet.demo.vbat_flying_percentage == 15


def test_pause_raw_and_reboot_hooks(drone: FakeDrone, client: NavClient) -> None:
    go_demo(client)
    before = client.wait_packet().sequence
    t_pause = time.monotonic()
    drone.pause_navdata(0.3)
    client.trigger()  # a re-trigger during the pause is recorded
    arrivals: list[tuple[float, int]] = []
    while (now := time.monotonic()) < t_pause + 0.6:
        data = client.recv_raw(t_pause + 0.6 - now)
        if data is not None:
            arrivals.append((time.monotonic() - t_pause, navdata.parse_packet(data).sequence))
    # At most one packet already on its way when the pause began; then nothing until it ends, then ~15 Hz.
    assert not [t for t, _ in arrivals if 0.02 < t < 0.28]
    assert [t for t, _ in arrivals if t >= 0.28]
    sequences = [before] + [seq for _, seq in arrivals]
    assert sequences == sorted(set(sequences))  # monotonic across the pause
    assert len(drone.navdata_triggers) == 2

    assert drone.send_raw_navdata(b"\x88\x77\x66\x55junk")
    assert wait_until(lambda: client.recv_raw(0.1) == b"\x88\x77\x66\x55junk")

    drone.reset_sequence()
    packet = client.wait_packet(lambda p: bool(p.state & ArdroneState.NAVDATA_BOOTSTRAP))
    assert packet.size == 24 and packet.sequence <= 2
    assert drone.navdata_mode is NavdataMode.BOOTSTRAP


def test_stop_leaves_nothing_behind() -> None:
    drone = FakeDrone(HOST, navdata_port=0, at_port=0, video_port=0)
    drone.start()
    ports = (drone.navdata_port, drone.at_port, drone.video_port)
    assert wait_until(lambda: drone.video_stats.frames_encoded > 0)
    t0 = time.monotonic()
    drone.stop()
    assert time.monotonic() - t0 < 0.5
    assert not [t for t in threading.enumerate() if t.name.startswith("fakedrone-")]
    drone.stop()  # idempotent
    for kind, port in zip((socket.SOCK_DGRAM, socket.SOCK_DGRAM, socket.SOCK_STREAM), ports, strict=True):
        with socket.socket(socket.AF_INET, kind) as sock:
            sock.bind((HOST, port))  # free again


def test_main_runs_for_duration() -> None:
    t0 = time.monotonic()
    assert main(["--navdata-port", "0", "--at-port", "0", "--no-video", "--duration", "0.2"]) == 0
    assert time.monotonic() - t0 < 2.0


# --- video -----------------------------------------------------------------------------------------------------


class VideoClient:
    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection((HOST, port), timeout=2.0)
        self.parser = PaveStreamParser()
        self.eof = False

    def read_records(self, count: int, timeout: float = 3.0) -> list[PaveRecord]:
        out: list[PaveRecord] = []
        deadline = time.monotonic() + timeout
        while len(out) < count and time.monotonic() < deadline and not self.eof:
            self.sock.settimeout(max(1e-3, deadline - time.monotonic()))
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                break
            except ConnectionResetError:
                data = b""
            if not data:
                self.eof = True
            out += self.parser.feed(data)
        return out

    def wait_eof(self, timeout: float = 2.0) -> bool:
        deadline = time.monotonic() + timeout
        while not self.eof and time.monotonic() < deadline:
            self.read_records(10**6, timeout=deadline - time.monotonic())
        return self.eof

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def video_drone() -> Iterator[FakeDrone]:
    with FakeDrone(HOST, navdata_port=0, at_port=0, video_port=0) as fake:
        yield fake


def test_video_stream_is_real_h264(video_drone: FakeDrone) -> None:
    drone = video_drone
    client = VideoClient(drone.video_port)
    try:
        assert wait_until(lambda: drone.video_client_connected)
        records = client.read_records(45)  # 1.5 s at 30 fps: contains an IDR
        assert len(records) == 45
        headers = [r.header for r in records]
        assert all(h.header_size == 68 and h.version == 2 and h.video_codec == 4 for h in headers)
        assert all((h.encoded_width, h.encoded_height, h.display_width, h.display_height) == (640, 368, 640, 360)
                   for h in headers)  # fmt: skip
        numbers = [h.frame_number for h in headers]
        assert numbers == list(range(numbers[0], numbers[0] + 45))
        gaps = [b.timestamp_ms - a.timestamp_ms for a, b in itertools.pairwise(headers)]
        assert 25 <= sum(gaps) / len(gaps) <= 45  # ~33 ms
        assert headers[-1].timestamp_ms / 1000.0 == pytest.approx(drone.drone_time_s(), abs=0.5)  # drone clock
        for a, b in itertools.pairwise(records):
            h = a.header
            assert b.header.stream_byte_position == h.stream_byte_position + h.payload_size - h.header1_size - (
                h.header2_size
            )
        idrs = [r for r in records if r.header.frame_type == FrameType.IDR]
        assert idrs and all(r.header.header1_size > 4 and r.header.header2_size > 4 for r in idrs)
        assert all(r.header.header1_size == 0 for r in records if r.header.frame_type == FrameType.P)
        assert {r.header.frame_type for r in records} <= {FrameType.IDR, FrameType.P}

        # SPS codes 640x368 and crops to 640x360, as the real stream does.
        probe = av.CodecContext.create("h264", "r")
        (frame,) = probe.decode(av.Packet(idrs[0].payload))
        assert (frame.width, frame.height, probe.coded_height) == (640, 360, 368)

        decoder = H264Decoder()
        decoded = 0
        for record in records:
            for out in decoder.decode(record.payload, record.header.frame_type):
                assert out.image.shape == (360, 640)
                assert read_frame_code(out.image) == record.header.frame_number - 1  # the frame drawn for it
                decoded += 1
        assert decoded >= 15 and decoder.stats.errors == 0
        assert drone.video_stats.mean_encode_ms < 10.0
    finally:
        client.close()


def test_video_garbage_drop_and_replace(video_drone: FakeDrone) -> None:
    drone = video_drone
    first = VideoClient(drone.video_port)
    try:
        assert wait_until(lambda: drone.video_client_connected)
        assert len(first.read_records(3)) == 3
        assert drone.inject_video_garbage(b"\xde\xad" * 50)
        after = first.read_records(5)
        assert first.parser.stats.garbage_bytes == 100 and first.parser.stats.resyncs == 1
        assert len(after) == 5
        assert drone.drop_video_client()
        assert first.wait_eof()
    finally:
        first.close()
    assert wait_until(lambda: not drone.video_client_connected)

    second = VideoClient(drone.video_port)
    assert wait_until(lambda: drone.video_stats.connections == 2)
    third = VideoClient(drone.video_port)  # replaces the second
    try:
        assert wait_until(lambda: drone.video_stats.connections == 3)
        assert second.wait_eof()
        records = third.read_records(35)
        assert records and records[0].header.header_size == 68
        decoder = H264Decoder()
        frames = [f for r in records for f in decoder.decode(r.payload, r.header.frame_type)]
        assert frames and decoder.stats.errors == 0  # P frames before the first IDR were skipped
    finally:
        second.close()
        third.close()


def test_video_sdk_header_size() -> None:
    with FakeDrone(HOST, navdata_port=0, at_port=0, video_port=0, video_header_size=64) as drone:
        client = VideoClient(drone.video_port)
        try:
            records = client.read_records(3)
            assert len(records) == 3 and all(r.header.header_size == 64 for r in records)
        finally:
            client.close()
