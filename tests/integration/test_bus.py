"""The bus helper between real processes on loopback: pub/sub, strict decoding, ops queries, liveliness."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import pytest
import zenoh

from dronestab.bus import BusError, BusOptions, make_config
from schemas import ControlCommand, LinkStatus, OpsReply, OpsRequest, topics

CHILD = textwrap.dedent(
    """
    import sys, threading
    from dronestab.bus import Bus, BusOptions
    from schemas import LinkStatus, OpsReply
    bus = Bus.open(BusOptions(connect=(sys.argv[1],)), "ardrone", "child")
    pub = bus.publisher("link/status")
    bus.serve_ops("status", lambda req: OpsReply(verb="status", ok=True, message="child says hi " + req.requester))
    stop = threading.Event()
    n = 0
    while not stop.wait(0.02):
        n += 1
        pub.put(LinkStatus(t_sample_ns=n, drone_address="127.0.0.9", navdata_packets=n))
    """
)


@pytest.fixture
def child(router_endpoint):
    proc = subprocess.Popen([sys.executable, "-c", CHILD, router_endpoint], env={**os.environ, "RUST_LOG": "error"})
    yield proc
    proc.kill()
    proc.wait(timeout=10)


def test_config_is_loopback_only_and_explicit() -> None:
    conf = make_config(BusOptions())
    import json

    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 1000
    with pytest.raises(BusError, match="endpoint"):
        BusOptions(connect=("127.0.0.1:7447",))
    with pytest.raises(BusError, match="lease"):
        BusOptions(lease_ms=5)
    with pytest.raises(BusError, match="does not exist"):
        BusOptions(config_file="/nonexistent.json5")


def test_config_file_is_applied_then_overridden(tmp_path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:0"] }, queries_default_timeout: 1234 }')
    conf = make_config(BusOptions(config_file=f, listen=("tcp/127.0.0.1:9999",)))
    import json

    assert json.loads(conf.get_json("queries_default_timeout")) == 1234
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:9999"]


def test_messages_liveliness_and_ops_between_processes(bus_factory, child) -> None:
    me = bus_factory("tester")
    assert me.wait_alive("child", timeout_s=20.0), "child never declared its liveliness token"
    latest = me.subscribe_latest("link/status", LinkStatus)
    msg, count = latest.wait_newer(0, timeout=10.0)
    assert msg is not None and msg.drone_address == "127.0.0.9"
    assert msg.t_pub_ns >= msg.t_sample_ns > 0
    msg2, count2 = latest.wait_newer(count, timeout=10.0)
    assert count2 > count and msg2 is not None and msg2.navdata_packets > msg.navdata_packets

    reply = me.request("status", OpsRequest(verb="status", requester="pytest"), timeout_s=10.0)
    assert reply.ok and reply.message == "child says hi pytest"
    assert "child" in me.alive_services(timeout_s=5.0)  # the liveliness query: slow on a loaded machine

    # SIGKILL: the token disappears within about the 1 s lease (event, not sleep).
    gone = threading.Event()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            gone.set()

    sub = me.session.liveliness().declare_subscriber(topics.alive_key("ardrone", "child"), on_token)
    t0 = time.monotonic()
    child.send_signal(signal.SIGKILL)
    assert gone.wait(10.0), "liveliness token of a killed process never went away"
    assert time.monotonic() - t0 < 5.0
    sub.undeclare()


def test_fifo_keeps_order_and_garbage_is_counted_not_delivered(bus_factory) -> None:
    a = bus_factory("a")
    b = bus_factory("b")
    fifo = b.subscribe_fifo("control/command", ControlCommand, maxlen=100)
    assert b.wait_alive("a", 10.0)
    pub = a.publisher("control/command")
    raw = a.session.declare_publisher(topics.key("ardrone", "control/command"))
    deadline = time.monotonic() + 10.0
    while len(fifo) == 0 and time.monotonic() < deadline:  # first message proves the route exists
        pub.put(ControlCommand(sequence=0))
        fifo.get(timeout=0.05)
        if b.stats.received["control/command"]:
            break
    while fifo.get() is not None:
        pass
    for i in range(1, 21):
        raw.put(b"garbage")
        pub.put(ControlCommand(sequence=i, hover=False, roll=i / 40))
    got = []
    while len(got) < 20:
        m = fifo.get(timeout=5.0)
        assert m is not None, f"only {len(got)} of 20 commands arrived"
        got.append(m.sequence)
    assert got == list(range(1, 21))
    assert b.stats.bad["control/command"] == 20


def test_request_without_server_is_a_clear_failure(bus_factory) -> None:
    a = bus_factory("a")
    reply = a.request("land", timeout_s=0.5)
    assert isinstance(reply, OpsReply) and not reply.ok
    assert "no service answered ops/land" in reply.message


def test_ops_handler_errors_become_replies(bus_factory) -> None:
    srv = bus_factory("srv")
    cli = bus_factory("cli")

    def boom(req: OpsRequest) -> OpsReply:
        raise RuntimeError("kaput")

    srv.serve_ops("trim", boom)
    assert cli.wait_alive("srv", 10.0)
    deadline = time.monotonic() + 10
    reply = cli.request("trim", timeout_s=2.0)
    while "no service" in reply.message and time.monotonic() < deadline:  # queryable declaration propagating
        reply = cli.request("trim", timeout_s=2.0)
    assert not reply.ok and "internal error: kaput" in reply.message
    wrong = cli.request("trim", OpsRequest(verb="land"), timeout_s=2.0)
    assert not wrong.ok and "sent to ops/trim" in wrong.message


def test_publisher_type_is_checked(bus_factory) -> None:
    a = bus_factory("a")
    with pytest.raises(BusError, match="carries"):
        a.publisher("link/navdata", LinkStatus)
    pub = a.publisher("link/status")
    with pytest.raises(TypeError):
        pub.put(ControlCommand())  # type: ignore[arg-type]


def test_publisher_graph_names_who_publishes_and_forgets_a_closed_one(bus_factory) -> None:
    watcher, link, viewer = bus_factory("tester"), bus_factory("link"), bus_factory("viewer")
    link.publisher(topics.LINK_NAVDATA)
    link.publisher(topics.LINK_STATUS)

    def graph() -> set[tuple[str, str, str]]:
        return {(t.service, t.type_name, t.topic) for t in watcher.publishers(timeout_s=1.0)}

    expected = {("link", "Navdata", "link/navdata"), ("link", "LinkStatus", "link/status")}
    deadline = time.monotonic() + 10.0
    while (g := graph()) != expected:  # tokens propagate through the router: poll the query, bounded
        assert time.monotonic() < deadline, f"publisher graph {g}, expected {expected}"
    tok = next(t for t in watcher.publishers() if t.topic == "link/navdata")
    assert tok.pid == os.getpid() and tok.host  # this process (the test opens every session)
    assert all(t.service != "viewer" for t in watcher.publishers())  # subscribing declares nothing
    assert viewer.publishers() != []  # any session can read the graph
    link.close()
    deadline = time.monotonic() + 10.0
    while graph():
        assert time.monotonic() < deadline, "a closed publisher stayed in the graph"
