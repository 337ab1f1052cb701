"""DroneWireServer with a minimal fake DroneModel: simulated latency and loss on navdata, AT and video, the 5559
config dump, FTP version.txt, two drones on 127.0.0.2 / 127.0.0.3 at the standard ports, and the client quirks
(1-byte trigger, seq 0 start, REF without base bits, AT*CTRL=n,0, COMWDG-only keep-alive).

Every model call is checked against the threading contract (server lock held, t never decreasing). Waits are
polls bounded by deadlines, never fixed sleeps."""

from __future__ import annotations

import ftplib
import socket
import statistics
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import numpy.typing as npt
import pytest

from services.link import at, navdata
from services.link.navdata import ArdroneState, NavdataPacket, OptionTag
from services.link.pave import PaveRecord, PaveStreamParser
from services.sim.wire import (
    AT_PORT,
    CONTROL_PORT,
    FTP_PORT,
    NAVDATA_PORT,
    VIDEO_PORT,
    DroneWireServer,
    NetworkConfig,
)

HOST = "127.0.0.1"
WATCHDOG_S = 0.05  # [s] the fake model's COM_WATCHDOG threshold (the real drone's)
KEEPALIVE_S = 0.02  # [s] AT period of the test client while waiting
LATENCY_SLACK_S = 0.04  # [s] scheduling allowance above a configured latency on a loaded machine


def wait_until(pred: Callable[[], object], timeout: float = 2.0, interval: float = 0.002) -> bool:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval)
    return True


class FakeModel:
    """The least a DroneModel needs: records every call; COM_WATCHDOG after 50 ms without AT traffic; FLY while
    the last REF had bit 9; options and frames left to the server's defaults (a flat grey image)."""

    def __init__(self) -> None:
        self.lock: threading.Lock | None = None  # the server's, to check the contract
        self.violations: list[str] = []
        self.last_t = 0.0
        self.refs: list[tuple[int, float]] = []
        self.pcmds: list[tuple[tuple[int, float, float, float, float], float | None, float | None]] = []
        self.configs: list[tuple[str, str]] = []
        self.traffic: list[float] = []
        self.ftrims = 0
        self.calibs = 0
        self.reboots = 0
        self.frames: list[float] = []
        self.flying = False
        self.image = np.full((360, 640), 128, dtype=np.uint8)

    def _check(self, name: str, t: float) -> None:
        if self.lock is not None and not self.lock.locked():
            self.violations.append(f"{name} without the lock")
        if t < self.last_t:
            self.violations.append(f"{name}: t went back from {self.last_t} to {t}")
        self.last_t = t

    def advance(self, t: float) -> None:
        self._check("advance", t)

    def on_ref(self, value: int, t: float) -> None:
        self._check("on_ref", t)
        self.refs.append((value, t))
        self.flying = bool(value & at.REF_START_TAKEOFF)

    def on_pcmd(
        self,
        flag: int,
        roll: float,
        pitch: float,
        gaz: float,
        yaw: float,
        t: float,
        *,
        psi: float | None = None,
        psi_accuracy: float | None = None,
    ) -> None:
        self._check("on_pcmd", t)
        self.pcmds.append(((flag, roll, pitch, gaz, yaw), psi, psi_accuracy))

    def on_ftrim(self, t: float) -> None:
        self._check("on_ftrim", t)
        self.ftrims += 1

    def on_calib(self, t: float) -> None:
        self._check("on_calib", t)
        self.calibs += 1

    def on_config(self, key: str, value: str, t: float) -> None:
        self._check("on_config", t)
        self.configs.append((key, value))

    def on_at_traffic(self, t: float) -> None:
        self._check("on_at_traffic", t)
        self.traffic.append(t)

    def on_reboot(self, t: float) -> None:
        self._check("on_reboot", t)
        self.reboots += 1

    def state_bits(self, t: float) -> ArdroneState:
        self._check("state_bits", t)
        word = ArdroneState.NAVDATA_BOOTSTRAP  # server-owned: must be masked out
        if not self.traffic or t - self.traffic[-1] > WATCHDOG_S:
            word |= ArdroneState.COM_WATCHDOG
        if self.flying:
            word |= ArdroneState.FLY
        return word

    def option(self, tag: int, t: float) -> bytes | None:
        self._check("option", t)
        return None

    def frame(self, t: float) -> npt.NDArray[np.uint8]:
        self._check("frame", t)
        self.frames.append(t)
        return self.image


def make_server(model: FakeModel, address: str = HOST, **kwargs: object) -> DroneWireServer:
    options: dict[str, object] = {
        "navdata_port": 0, "at_port": 0, "video_port": 0, "control_port": 0, "ftp_port": 0,
        "video": False, "control": False, "ftp": False, "thread_prefix": "test-wire",
    }  # fmt: skip
    options.update(kwargs)
    server = DroneWireServer(model, address, **options)  # type: ignore[arg-type]
    model.lock = server._lock  # the threading contract is checked on every call
    return server


@pytest.fixture
def model() -> Iterator[FakeModel]:
    m = FakeModel()
    yield m
    assert not m.violations, m.violations[:5]


class Client:
    """Navdata socket (triggers from it) and AT socket towards one server."""

    def __init__(self, server: DroneWireServer) -> None:
        self.server = server
        self.nav = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.nav.bind((HOST, 0))
        self.at_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.seq = 0
        self.sources: set[tuple[str, int]] = set()

    def close(self) -> None:
        self.nav.close()
        self.at_sock.close()

    def trigger(self, data: bytes = b"\x01") -> None:
        self.nav.sendto(data, (self.server.address, self.server.navdata_port))

    def send(self, text: str) -> None:
        self.at_sock.sendto(text.encode("ascii"), (self.server.address, self.server.at_port))

    def command(self, name: str, *args: str | int) -> None:
        """One AT command with the next sequence number (starting at 1)."""
        self.seq += 1
        rendered = "".join(f',"{a}"' if isinstance(a, str) else f",{a}" for a in args)
        self.send(f"AT*{name}={self.seq}{rendered}\r")

    def recv(self, timeout: float) -> tuple[float, bytes] | None:
        """(time.monotonic() of receipt, datagram) or None."""
        self.nav.settimeout(max(timeout, 1e-4))
        try:
            data, source = self.nav.recvfrom(65535)
        except TimeoutError:
            return None
        self.sources.add((str(source[0]), int(source[1])))
        return time.monotonic(), data

    def packets(
        self, seconds: float, keepalive: Callable[[], object] | None = None
    ) -> list[tuple[float, NavdataPacket]]:
        """Every navdata packet received within `seconds`, with its receipt time."""
        out: list[tuple[float, NavdataPacket]] = []
        end = time.monotonic() + seconds
        next_keepalive = time.monotonic()
        while (now := time.monotonic()) < end:
            if keepalive is not None and now >= next_keepalive:
                keepalive()
                next_keepalive = now + KEEPALIVE_S
            got = self.recv(min(end - now, KEEPALIVE_S))
            if got is not None:
                out.append((got[0], navdata.parse_packet(got[1])))
        return out

    def wait_packet(self, pred: Callable[[NavdataPacket], bool], timeout: float = 2.0) -> NavdataPacket:
        deadline = time.monotonic() + timeout
        while (now := time.monotonic()) < deadline:
            got = self.recv(deadline - now)
            if got is not None and pred(packet := navdata.parse_packet(got[1])):
                return packet
        raise AssertionError("no matching navdata packet before the deadline")

    def full_mode(self) -> None:
        """Trigger until navdata flows, then switch to full mode (200 Hz, every option incl. TIME)."""
        deadline = time.monotonic() + 3.0
        while self.recv(0.1) is None:
            assert time.monotonic() < deadline, "no navdata after triggers"
            self.trigger()
        while True:
            self.command("CONFIG", "general:navdata_demo", "FALSE")
            try:
                self.wait_packet(lambda p: p.size > navdata.BOOTSTRAP_PACKET_SIZE, timeout=0.5)
                return
            except AssertionError:
                assert time.monotonic() < deadline, "full mode never came"


@pytest.fixture
def client_factory() -> Iterator[Callable[[DroneWireServer], Client]]:
    clients: list[Client] = []

    def make(server: DroneWireServer) -> Client:
        clients.append(Client(server))
        return clients[-1]

    yield make
    for c in clients:
        c.close()


# --- latency and loss ------------------------------------------------------------------------------------------


def test_navdata_is_built_at_t_and_sent_at_t_plus_latency(model, client_factory) -> None:
    latency = 0.06
    with make_server(model, latency=NetworkConfig(navdata_latency_s=latency)) as server:
        client = client_factory(server)
        client.full_mode()
        packets = client.packets(0.4)
    assert len(packets) >= 40  # ~80 at 200 Hz
    ages = []
    for receipt, packet in packets:
        option = packet.option(navdata.Time)
        assert option is not None  # the model left TIME to the server: its drone clock at build time
        ages.append(server.drone_time_s(receipt) - option.total_s)
    assert min(ages) >= latency - 1e-5  # time option truncates to microseconds
    assert statistics.median(ages) < latency + LATENCY_SLACK_S / 2
    sequences = [p.sequence for _, p in packets]
    assert sequences == sorted(set(sequences))


def test_at_datagrams_are_applied_after_the_at_latency(model, client_factory) -> None:
    latency = 0.08
    with make_server(model, latency=NetworkConfig(at_latency_s=latency)) as server:
        client = client_factory(server)
        delays = []
        for value in (512, 0, 512):
            count = len(model.refs)
            t_send = time.monotonic()
            client.command("REF", value)
            assert wait_until(lambda: len(model.refs) > count)  # noqa: B023
            applied = server.t_start + model.refs[-1][1]
            delays.append(applied - t_send)
            assert server.received[-1][0] == pytest.approx(applied, abs=1e-3)  # recorded when applied
    assert [v for v, _ in model.refs] == [512, 0, 512]
    assert all(latency <= d < latency + LATENCY_SLACK_S for d in delays), delays


def test_loss_fractions_and_order_under_jitter(model, client_factory) -> None:
    network = NetworkConfig(navdata_loss=0.3, navdata_jitter_s=0.01, navdata_latency_s=0.01)
    with make_server(model, latency=network, seed=7) as server:
        client = client_factory(server)
        client.full_mode()
        packets = client.packets(0.6)
    sequences = [p.sequence for _, p in packets]
    assert sequences == sorted(set(sequences))  # jitter (> the 5 ms period) never reorders
    span = sequences[-1] - sequences[0] + 1
    assert span >= 60
    assert 0.55 <= len(sequences) / span <= 0.85  # 0.7 expected
    assert server.navdata_lost > 0

    at_model = FakeModel()
    sent = 300
    with make_server(at_model, latency=NetworkConfig(at_loss=0.5), seed=3) as at_server:
        sock = client_factory(at_server).at_sock
        for seq in range(1, sent + 1):
            sock.sendto(f"AT*COMWDG={seq}\r".encode(), (HOST, at_server.at_port))
            if seq % 50 == 0:  # paced, so the kernel's socket buffer never overflows (that loss is not simulated)
                assert wait_until(lambda: len(at_server.received) + at_server.at_lost == seq)  # noqa: B023
    assert 0.38 <= at_server.at_lost / sent <= 0.62
    assert at_server.comwdg_count == len(at_server.received) == len(at_model.traffic)
    assert not at_model.violations


def test_video_frames_are_exposed_at_their_timestamp_and_written_later(model) -> None:
    latency = 0.15
    with make_server(model, video=True, latency=NetworkConfig(video_latency_s=latency)) as server:
        sock = socket.create_connection((HOST, server.video_port), timeout=2.0)
        parser = PaveStreamParser()
        arrivals: list[tuple[float, PaveRecord]] = []
        try:
            deadline = time.monotonic() + 3.0
            while len(arrivals) < 12 and time.monotonic() < deadline:
                data = sock.recv(65536)
                now = time.monotonic()
                arrivals += [(now, r) for r in parser.feed(data)]
        finally:
            sock.close()
    assert len(arrivals) >= 12
    exposures_ms = {round((server.drone_clock_start_s + t) * 1000.0) for t in model.frames}
    ages = []
    for now, record in arrivals:
        stamp = record.header.timestamp_ms
        assert any(abs(stamp - e) <= 1 for e in exposures_ms)  # PaVE timestamp = exposure time of frame()
        ages.append(server.drone_time_s(now) - stamp / 1000.0)
    assert min(ages) >= latency - 1e-3
    assert statistics.median(ages) < latency + LATENCY_SLACK_S


def test_network_config_is_validated() -> None:
    with pytest.raises(ValueError, match="navdata_loss"):
        NetworkConfig(navdata_loss=1.0)
    with pytest.raises(ValueError, match="at_latency_s"):
        NetworkConfig(at_latency_s=-0.01)


# --- TCP 5559 and 5551 -----------------------------------------------------------------------------------------


def read_until_nul(sock: socket.socket, timeout: float = 2.0) -> bytes:
    data = bytearray()
    deadline = time.monotonic() + timeout
    while not data.endswith(b"\0"):
        remaining = deadline - time.monotonic()
        assert remaining > 0, f"no NUL-terminated dump; got {bytes(data[-80:])!r}"
        sock.settimeout(remaining)
        chunk = sock.recv(65536)
        assert chunk, "control connection closed before the dump ended"
        data += chunk
    return bytes(data)


def test_config_dump_on_the_control_port(model, client_factory) -> None:
    with make_server(model, control=True) as server:
        client = client_factory(server)
        control = socket.create_connection((HOST, server.control_port), timeout=2.0)
        try:
            assert wait_until(lambda: server.control_connections == 1)
            client.command("CONFIG", "control:altitude_max", "2500")
            client.command("CONFIG", "custom:dronestab_test", "42")
            assert wait_until(lambda: len(model.configs) == 2)
            client.command("CTRL", 4, 0)
            dump = read_until_nul(control)
        finally:
            control.close()
    assert dump.count(b"\0") == 1 and dump.endswith(b"\n\0")
    lines = dump[:-1].decode().splitlines()
    entries = dict(line.split(" = ", 1) for line in lines)
    assert len(entries) == len(lines)  # every line is `section:key = value`
    assert all(":" in key for key in entries)
    assert entries["control:altitude_max"] == "2500"  # what was sent
    assert entries["custom:dronestab_test"] == "42"
    assert entries["general:num_version_soft"] == "2.4.8"
    for key in ("general:navdata_demo", "control:euler_angle_max", "control:control_vz_max", "control:control_yaw",
                "video:video_codec", "video:video_channel"):  # fmt: skip
        assert key in entries
    assert server.config_dump_requests == 1 and server.config_dumps_sent == 1
    assert model.configs == [("control:altitude_max", "2500"), ("custom:dronestab_test", "42")]


def test_ftp_serves_version_txt(model) -> None:
    with make_server(model, ftp=True) as server:
        ftp = ftplib.FTP()
        ftp.connect(HOST, server.ftp_port, timeout=2.0)
        try:
            ftp.login()  # anonymous: USER, PASS
            content = bytearray()
            ftp.retrbinary("RETR version.txt", content.extend)  # TYPE I, PASV, RETR
            assert bytes(content) == b"2.4.8\n"
            assert ftp.size("version.txt") == 6
            with pytest.raises(ftplib.error_perm, match="550"):
                ftp.retrbinary("RETR missing.txt", content.extend)
            ftp.retrbinary("RETR /version.txt", (again := bytearray()).extend)  # a second transfer works
            assert bytes(again) == b"2.4.8\n"
        finally:
            ftp.quit()
    assert server.ftp_sessions == 1


def test_ftp_only_on_loopback() -> None:
    assert DroneWireServer(FakeModel(), "127.0.0.5").ftp_enabled
    assert not DroneWireServer(FakeModel(), "0.0.0.0").ftp_enabled  # constructed only: nothing is bound


# --- several drones --------------------------------------------------------------------------------------------


def test_two_servers_on_their_own_addresses_at_the_standard_ports(client_factory) -> None:
    servers: list[DroneWireServer] = []
    models = [FakeModel(), FakeModel()]
    standard = True
    try:
        for model, address in zip(models, ("127.0.0.2", "127.0.0.3"), strict=True):
            server = DroneWireServer(model, address, video=True, thread_prefix="test-wire")
            try:
                server.start()
            except OSError:  # a standard port is taken on this machine: same test on free ports
                standard = False
                server = make_server(model, address, video=True, control=True, ftp=True).start()
            model.lock = server._lock
            servers.append(server)
        if standard:
            for server in servers:
                ports = (server.navdata_port, server.video_port, server.at_port, server.control_port, server.ftp_port)
                assert ports == (NAVDATA_PORT, VIDEO_PORT, AT_PORT, CONTROL_PORT, FTP_PORT)
                assert ports == (5554, 5555, 5556, 5559, 5551)
        for index, server in enumerate(servers):
            client = client_factory(server)
            client.trigger()
            packet = client.wait_packet(lambda p: True)
            assert packet.size == navdata.BOOTSTRAP_PACKET_SIZE
            assert client.sources == {(server.address, server.navdata_port)}  # each answers from its own port
            client.command("CONFIG", "test:drone", str(index))
            with socket.create_connection((server.address, server.video_port), timeout=2.0) as video:
                parser = PaveStreamParser()
                records: list[PaveRecord] = []
                while not records:
                    records = parser.feed(video.recv(65536))
            ftp = ftplib.FTP()
            ftp.connect(server.address, server.ftp_port, timeout=2.0)
            ftp.login()
            content = bytearray()
            ftp.retrbinary("RETR version.txt", content.extend)
            ftp.quit()
            assert bytes(content) == b"2.4.8\n"
        assert wait_until(lambda: all(s.config for s in servers))
        assert [s.config for s in servers] == [{"test:drone": "0"}, {"test:drone": "1"}]
    finally:
        for server in servers:
            server.stop()
    assert not [v for m in models for v in m.violations]


# --- client quirks ---------------------------------------------------------------------------------------------


def test_client_quirks(model, client_factory) -> None:
    with make_server(model) as server:
        client = client_factory(server)
        client.trigger(b"\x01")  # node's one-byte trigger
        packet = client.wait_packet(lambda p: True)
        assert int(packet.state) == 0x4F800C10  # the real bootstrap word
        assert server.navdata_triggers[0][2] == b"\x01"

        client.send("AT*REF=0,512\r")  # node: seq 0 first, plain 512 without the SDK base bits
        assert wait_until(lambda: len(model.refs) == 1)
        client.send("AT*REF=1,0\r")  # seq 1 resets the counter; plain 0 = land
        assert wait_until(lambda: len(model.refs) == 2)
        assert [v for v, _ in model.refs] == [512, 0]  # the model sees the raw value

        client.send('AT*CONFIG=2,"general:navdata_demo","TRUE"\n')  # \n terminator
        client.wait_packet(lambda p: bool(p.state & ArdroneState.COMMAND_ACK))
        client.send("AT*CTRL=3,0\x00")  # the one-argument ack, NUL-terminated
        packet = client.wait_packet(lambda p: not p.state & ArdroneState.COMMAND_ACK)
        assert packet.state & ArdroneState.NAVDATA_DEMO and OptionTag.DEMO in packet.options
        assert not packet.state & ArdroneState.NAVDATA_BOOTSTRAP  # the model's stray bit is masked out

        psi, accuracy = at.float_to_int32(0.25), at.float_to_int32(0.5)
        client.send(f"AT*PCMD_MAG=4,1,0,0,0,0,{psi},{accuracy}\r\rAT*FTRIM=5\rAT*CALIB=6,0\r")
        assert wait_until(lambda: model.pcmds and model.calibs == 1)
        assert model.pcmds[-1] == ((1, 0.0, 0.0, 0.0, 0.0), 0.25, 0.5) and model.ftrims == 1

        client.send("AT*REF=7,512\r" + "x" * 1100)  # over 1024 bytes: rejected whole
        assert wait_until(lambda: server.rejected_datagrams == 1)
        assert len(model.refs) == 2

        # COMWDG alone keeps the watchdog quiet: its bit clears while they come, and sets again after.
        client.seq = 7
        traffic = len(model.traffic)
        quiet = client.packets(0.4, keepalive=lambda: client.command("COMWDG"))
        calm = [p for _, p in quiet[1:] if not p.state & ArdroneState.COM_WATCHDOG]
        assert len(quiet) >= 4 and len(calm) >= 0.8 * len(quiet[1:])  # a stalled test client may miss one
        assert server.comwdg_count >= 10 and len(model.traffic) - traffic >= 10
        client.wait_packet(lambda p: bool(p.state & ArdroneState.COM_WATCHDOG))

        server.reset_sequence()
        packet = client.wait_packet(lambda p: bool(p.state & ArdroneState.NAVDATA_BOOTSTRAP))
        assert packet.sequence <= 2 and model.reboots == 1
