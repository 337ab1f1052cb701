"""The secure bus profile on loopback: certificates from `dronestab certs`, the router with TLS, mTLS and access
control. Every negative check is paired with a positive one from an authorised peer over the same router, so no
test can pass because nothing was routed at all."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgspec
import pytest

from dronestab.bus import Bus, BusError, BusOptions, Fifo, make_config, open_router
from schemas import ControlCommand, OpsReply, OpsRequest, codec, now_ns, topics
from services.link.at import float_to_int32
from services.link.fakedrone import FakeDrone
from tests.conftest import free_port
from tests.integration.conftest import service_processes, wait_until

pytestmark = pytest.mark.integration

ENV = {**os.environ, "RUST_LOG": "error"}
POSITIVE_TIMEOUT_S = 10.0  # [s] bound on waiting for an authorised message (the positive control)


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A CA and every identity, made by the real command line."""
    d = tmp_path_factory.mktemp("certs") / "bus"
    subprocess.run([sys.executable, "-m", "dronestab", "certs", str(d), "--operators", "2"], check=True, env=ENV)
    return d


@pytest.fixture
def secure_router(certs: Path) -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_router((endpoint,), secure_dir=certs):
        yield endpoint


@pytest.fixture
def join(secure_router: str, certs: Path) -> Iterator[Callable[..., Bus]]:
    """Open a Bus on the secure router as an identity of `certs`; all closed at teardown."""
    opened: list[Bus] = []

    def make(identity: str, service: str | None = None, cert_dir: Path | None = None) -> Bus:
        opts = BusOptions(connect=(secure_router,), secure_dir=cert_dir or certs, identity=identity)
        bus = Bus.open(opts, "ardrone", service or identity, wait_s=POSITIVE_TIMEOUT_S)
        opened.append(bus)
        return bus

    yield make
    for bus in opened:
        bus.close()


def _deliver_until(pub_put: Callable[[int], None], inbox: Fifo[ControlCommand], got: list[int], seq: int) -> None:
    """Publish `seq` until it arrives (bounded): the positive control that the route works right now."""

    def arrived() -> bool:
        while (m := inbox.get()) is not None:
            got.append(m.sequence)
        return seq in got

    deadline = time.monotonic() + POSITIVE_TIMEOUT_S
    while not arrived():
        assert time.monotonic() < deadline, f"authorised command {seq} never arrived: the route itself is broken"
        pub_put(seq)
        time.sleep(0.02)


def _cmd(seq: int) -> ControlCommand:
    return ControlCommand(t_sample_ns=now_ns(), sequence=seq)


def test_a_client_without_a_valid_certificate_cannot_join(secure_router: str, certs: Path, join, tmp_path) -> None:
    link, control = join("link"), join("control")
    inbox = link.subscribe_fifo(topics.CONTROL_COMMAND, ControlCommand)
    ctl_pub = control.publisher(topics.CONTROL_COMMAND)
    got: list[int] = []
    _deliver_until(lambda s: ctl_pub.put(_cmd(s)), inbox, got, 1)

    # A forged identity: a `control` certificate from another CA, beside the real CA certificate (so the client
    # trusts the router and only the router's check of the client can refuse it).
    forged = tmp_path / "forged"
    subprocess.run([sys.executable, "-m", "dronestab", "certs", str(forged), "--services", "control"], check=True,
                   env=ENV)  # fmt: skip
    shutil.copy(certs / "ca.crt", forged / "ca.crt")
    port = secure_router.rsplit(":", 1)[1]
    attempts = (
        BusOptions(connect=(secure_router,)),  # plain tcp: the router speaks TLS only
        BusOptions(connect=(secure_router,), secure_dir=forged, identity="control"),  # another CA's certificate
    )
    for opts in attempts:
        with pytest.raises(BusError, match="no Zenoh router reachable"):
            Bus.open(opts, "ardrone", "intruder", wait_s=2.0)

    # TLS with the CA but no client certificate, as a peer (a peer session opens without its endpoint): its
    # commands must never reach the link, while control's next command does.
    import zenoh

    conf = make_config(BusOptions(mode="peer", connect=(f"tls/127.0.0.1:{port}",)))
    conf.insert_json5("transport/link/tls/root_ca_certificate", f'"{certs / "ca.crt"}"')
    with zenoh.open(conf) as intruder:
        for k in range(20):
            intruder.put(topics.key("ardrone", topics.CONTROL_COMMAND), codec.encode(_cmd(1000 + k)))
            time.sleep(0.01)
        _deliver_until(lambda s: ctl_pub.put(_cmd(s)), inbox, got, 2)
    assert all(s < 1000 for s in got), f"an unauthenticated peer's command reached the link: {got}"


@pytest.mark.parametrize("intruder", ["viewer", "operator", "link"])
def test_only_control_may_command(join, intruder: str) -> None:
    link = join("link", "link-under-test")
    inbox = link.subscribe_fifo(topics.CONTROL_COMMAND, ControlCommand)
    control, other = join("control"), join(intruder, f"{intruder}-intruder")
    ctl_pub, bad_pub = control.publisher(topics.CONTROL_COMMAND), other.publisher(topics.CONTROL_COMMAND)
    got: list[int] = []
    _deliver_until(lambda s: ctl_pub.put(_cmd(s)), inbox, got, 1)
    for k in range(30):  # interleaved: the intruder's commands travel the same router at the same time
        bad_pub.put(_cmd(1000 + k))
        ctl_pub.put(_cmd(10 + k))
        time.sleep(0.01)
    _deliver_until(lambda s: ctl_pub.put(_cmd(s)), inbox, got, 99)
    assert len([s for s in got if 10 <= s < 40]) >= 25, f"control's commands were lost: {got}"
    assert all(s < 1000 for s in got), f"{intruder}'s command reached the link: {sorted(set(got))}"


def test_ops_only_for_operators_and_only_served_by_their_owner(join) -> None:
    link = join("link")
    asked: list[str] = []

    def takeoff(req: OpsRequest) -> OpsReply:
        asked.append(req.requester)
        return OpsReply(verb="takeoff", ok=True, message="up")

    link.serve_ops("takeoff", takeoff)
    link.serve_ops("land", lambda req: OpsReply(verb="land", ok=True, message=f"landed for {req.requester}"))
    operator, viewer, supervisor = join("operator", "ctl-1"), join("viewer"), join("supervisor")
    second = join("operator-2", "ctl-2")
    for who, bus in (("operator", operator), ("operator-2", second)):
        reply = bus.request("takeoff", OpsRequest(verb="takeoff", requester=who, timeout_s=3.0), timeout_s=5.0)
        assert reply.ok and reply.message == "up", reply
    for who, bus in (("viewer", viewer), ("supervisor", supervisor)):
        reply = bus.request("takeoff", OpsRequest(verb="takeoff", requester=who, timeout_s=1.0), timeout_s=1.5)
        assert not reply.ok and "no service answered" in reply.message, f"{who}: {reply}"
    assert asked == ["operator", "operator-2"]
    reply = supervisor.request("land", OpsRequest(verb="land", requester="supervisor", timeout_s=3.0), timeout_s=5.0)
    assert reply.ok and reply.message == "landed for supervisor"  # the supervisor may land the drone, nothing else
    # A viewer serving ops/emergency (the link's verb) is never asked: the operator's request finds no server.
    viewer.serve_ops("emergency", lambda req: OpsReply(verb="emergency", ok=True, message="impostor"))
    reply = operator.request("emergency", OpsRequest(verb="emergency", timeout_s=1.0), timeout_s=1.5)
    assert not reply.ok and "impostor" not in reply.message, reply


def test_link_gop_answered_by_the_link_to_vision_only(join) -> None:
    from schemas import VideoFrame

    unit = VideoFrame(frame_number=7, frame_type=1, data=b"\x00\x00\x00\x01\x65")
    control, link, vision, viewer = join("control"), join("link"), join("vision"), join("viewer")
    # An impostor queryable (declared first, by a role that may not answer link/gop) is never asked.
    control.serve_query(topics.LINK_GOP, VideoFrame, lambda: [msgspec.structs.replace(unit, frame_number=99)])
    link.serve_query(topics.LINK_GOP, VideoFrame, lambda: [unit])
    wait_until(lambda: [u.frame_number for u in vision.query(topics.LINK_GOP, VideoFrame, 1.0)] == [7],
               POSITIVE_TIMEOUT_S, "vision's link/gop query answered by the link alone")  # fmt: skip
    assert [u.frame_number for u in vision.query(topics.LINK_GOP, VideoFrame, 1.0)] == [7]
    assert viewer.query(topics.LINK_GOP, VideoFrame, 1.0) == [], "a viewer's link/gop query was answered"


def test_liveliness_tokens_only_under_ones_own_name(join) -> None:
    supervisor = join("supervisor")
    viewer = join("viewer")
    fake = viewer.session.liveliness().declare_token(topics.alive_key("ardrone", "control"))
    try:
        assert supervisor.wait_alive("viewer", POSITIVE_TIMEOUT_S)  # the viewer's own token is seen
        join("operator", "ctl-4242")
        assert supervisor.wait_alive("ctl-4242", POSITIVE_TIMEOUT_S)
        assert not supervisor.wait_alive("control", 1.0), "a viewer posed as control on the bus"
    finally:
        fake.undeclare()


def test_publisher_graph_tokens_only_for_ones_own_topics(join) -> None:
    supervisor = join("supervisor")
    control = join("control")
    control.publisher(topics.CONTROL_COMMAND)  # allowed: its graph token reaches the others
    viewer = join("viewer")
    fake = viewer.session.liveliness().declare_token(
        topics.graph_key("ardrone", "viewer", "h", 1, "ControlCommand", topics.CONTROL_COMMAND)
    )
    posing = viewer.session.liveliness().declare_token(
        topics.graph_key("ardrone", "control", "h", 2, "ControlCommand", topics.CONTROL_COMMAND)
    )
    try:
        deadline = time.monotonic() + POSITIVE_TIMEOUT_S
        while not any(t.service == "control" for t in supervisor.publishers()):
            assert time.monotonic() < deadline, "control's own publisher token never arrived"
        seen = supervisor.publishers(timeout_s=1.0)
        assert [(t.service, t.pid) for t in seen if t.topic == topics.CONTROL_COMMAND] == [("control", os.getpid())]
    finally:
        fake.undeclare()
        posing.undeclare()


def test_router_command_and_real_link_refuse_a_viewers_command(certs: Path) -> None:
    """`dronestab router --secure` and `dronestab link --secure` as processes, a fake drone on UDP: the viewer's
    stick command never becomes a PCMD on the wire, control's does."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "dronestab", "router", "--secure", str(certs), "--listen",
                               endpoint], env=ENV)  # fmt: skip
    buses: list[Bus] = []

    def join_as(identity: str) -> Bus:
        opts = BusOptions(connect=(endpoint,), secure_dir=certs, identity=identity)
        buses.append(Bus.open(opts, "ardrone", identity, wait_s=POSITIVE_TIMEOUT_S))
        return buses[-1]

    try:
        with FakeDrone("127.0.0.1", navdata_port=0, at_port=0, video_port=0) as drone:
            operator = join_as("operator")
            argv = ["link", "--drone", "127.0.0.1", "--navdata-port", str(drone.navdata_port), "--at-port",
                    str(drone.at_port), "--video-port", str(drone.video_port), "--secure", str(certs)]  # fmt: skip
            with service_processes(endpoint, [argv], operator):  # waits for alive/link: identity `link` by default
                wait_until(lambda: drone.config.get("video:video_channel") == "0", 20, "config handshake")
                wait_until(lambda: operator.request("takeoff", timeout_s=10).ok, 15, "take-off by the operator")
                good = ControlCommand(hover=False, roll=0.25)
                bad = ControlCommand(hover=False, roll=0.5)
                ctl_pub = join_as("control").publisher(topics.CONTROL_COMMAND)
                view_pub = join_as("viewer").publisher(topics.CONTROL_COMMAND)
                t0 = time.monotonic()
                for seq in range(1, 46):  # 1.5 s at 30 Hz, both at once
                    view_pub.put(msgspec.structs.replace(bad, t_sample_ns=now_ns(), sequence=seq))
                    ctl_pub.put(msgspec.structs.replace(good, t_sample_ns=now_ns(), sequence=seq))
                    time.sleep(1 / 30)
                pcmds = [c for t, d in list(drone.received) if t >= t0 for c in d.decode("ascii").split("\r")
                         if c.startswith("AT*PCMD=")]  # fmt: skip
                assert operator.request("land", timeout_s=10).ok
        good_args, bad_args = f",1,{float_to_int32(0.25)},", f",1,{float_to_int32(0.5)},"
        assert sum(good_args in c for c in pcmds) >= 20, f"control's commands did not reach the drone: {pcmds[:5]}"
        assert not any(bad_args in c for c in pcmds), "the viewer's command reached the drone"
    finally:
        for b in buses:
            b.close()
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=10)


def test_up_secure_gives_each_service_its_role(certs: Path, tmp_path) -> None:
    """`dronestab up --secure`: the supervisor's router runs the policy and each child joins with its role (the
    link's token and its ops answers would be refused under any other identity)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sup = subprocess.Popen(
        [sys.executable, "-m", "dronestab", "up", "--fake-drone", "--listen", endpoint, "--run-dir", str(tmp_path),
         "--secure", str(certs)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=ENV,
    )  # fmt: skip
    output: list[str] = []
    threading.Thread(target=lambda: output.extend(line.decode() for line in sup.stdout), daemon=True).start()  # type: ignore[union-attr]
    bus = None
    try:
        opts = BusOptions(connect=(endpoint,), secure_dir=certs, identity="operator")
        bus = Bus.open(opts, "ardrone", "ctl-up", wait_s=30.0)
        assert bus.wait_alive("link", 30), "".join(output)
        assert bus.wait_alive("supervisor", 5), "".join(output)
        wait_until(lambda: bus.request("takeoff", timeout_s=10).ok, 20, "take-off through the secure link")
        with pytest.raises(BusError):  # and the plain-tcp default is not served on the secure router
            Bus.open(BusOptions(connect=(endpoint,)), "ardrone", "plain", wait_s=1.5)
    finally:
        if bus is not None:
            bus.close()
        sup.send_signal(signal.SIGTERM)
        rc = sup.wait(timeout=40)
    assert rc == 0, "".join(output)
    assert "drone is flying: landing before stopping" in "".join(output)
    assert "land: ok" in "".join(output), "".join(output)  # the supervisor's own ops/land was allowed
