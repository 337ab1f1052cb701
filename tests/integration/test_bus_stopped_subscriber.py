"""A SIGSTOPped subscriber must not stall the bus for everyone else (issue 7, stop-vision).

Real processes on a loopback router (the `router_endpoint` fixture, built by `make_config`): a *sink* process
subscribes, as the vision tracker does, to a large lossless stream (`lossless=True`, CongestionControl.BLOCK, like the
mapper's `vision/map`) and to `link/navdata`, and is SIGSTOPped; a *bulk* process keeps publishing the large stream;
the test publishes `link/navdata` (small, 200 Hz) from another session and measures it at a healthy subscriber.
A stopped process stops reading its socket. Once the router's queue to it is full, a lossless message waits for room,
and with zenoh 1.10 (when the wait catches the queue mid-fragment) the small messages for the same session wait
behind it, and so does the router's forwarding of the sessions that send them: measured before the fix, navdata
reached nobody for the rest of the stop (1.6-1.8 s), then came as a burst. `make_config` bounds that wait on a router
by `ROUTER_BLOCK_WAIT_BEFORE_CLOSE_US`, after which the router gives up on the stuck session.

The sink keeps a 20 s lease (the default 1 s lease ends such a session first, which bounds the stall by the lease) and
the bulk stream is ~30 MB/s, so that the loopback socket buffers (up to ~36 MB with this machine's tcp_rmem/tcp_wmem)
and the router's queue fill within about a second and a half of each 3 s stop.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator

import pytest
import zenoh

from dronestab.bus import ROUTER_BLOCK_WAIT_BEFORE_CLOSE_US, Bus, BusOptions, make_config
from schemas import Navdata, topics
from schemas.base import now_ns
from tests.integration.conftest import wait_until

STOP_S = 3.0  # [s] how long the sink stays SIGSTOPped (the fault row's stop)
STOPS = 3  # whether the router's wait holds up navdata depends on the batch it is in: one stop shows it about half
# the time (measured: 3 of 6 single stops stalled navdata for 1.6-1.8 s); three stops failed 3 runs of 3
NAV_PERIOD_S = 0.005  # [s] 200 Hz, the link's navdata rate
MAX_NAV_LATENCY_S = 0.35  # [s] publish -> receipt bound for navdata during the stop (control drops a state > 0.3 s)

SINK = textwrap.dedent(
    """
    import sys, threading
    from dronestab.bus import Bus, BusOptions
    from schemas import Navdata, VideoFrame
    bus = Bus.open(BusOptions(connect=(sys.argv[1],), lease_ms=20000), "ardrone", "sink")
    bus.subscribe("link/video", VideoFrame, lambda m: None)
    bus.subscribe("link/navdata", Navdata, lambda m: None)  # as the tracker: the small key too
    threading.Event().wait()
    """
)
BULK = textwrap.dedent(
    """
    import os, sys, threading
    from dronestab.bus import Bus, BusOptions
    from schemas import VideoFrame
    bus = Bus.open(BusOptions(connect=(sys.argv[1],)), "ardrone", "bulk")
    pub = bus.publisher("link/video", VideoFrame, lossless=True)
    data, n, tick = os.urandom(300_000), 0, threading.Event()
    while True:  # 300 kB at ~100 Hz: ~30 MB/s
        n += 1
        pub.put(VideoFrame(t_sample_ns=n, frame_number=n, data=data))
        tick.wait(0.01)
    """
)


def test_only_a_router_gives_up_on_a_stuck_session_early() -> None:
    key = "transport/link/tx/queue/congestion_control/block/wait_before_close"
    router = make_config(BusOptions(mode="router", connect=(), listen=("tcp/127.0.0.1:7447",)))
    assert json.loads(router.get_json(key)) == ROUTER_BLOCK_WAIT_BEFORE_CLOSE_US < 300_000  # below control's 0.3 s
    # A client is left at zenoh's default: its lossless puts wait on the router, which this bound keeps moving.
    assert json.loads(make_config(BusOptions()).get_json(key)) == 5_000_000


@pytest.fixture
def peers(router_endpoint: str) -> Iterator[tuple[subprocess.Popen[bytes], subprocess.Popen[bytes]]]:
    """The sink (20 s lease) and the bulk publisher, killed at the end."""
    env = {**os.environ, "RUST_LOG": "error"}
    sink = subprocess.Popen([sys.executable, "-c", SINK, router_endpoint], env=env)
    bulk = subprocess.Popen([sys.executable, "-c", BULK, router_endpoint], env=env)
    try:
        yield sink, bulk
    finally:
        for p in (bulk, sink):
            p.send_signal(signal.SIGCONT)
            p.kill()
            p.wait(timeout=10)


def test_a_stopped_subscriber_does_not_stall_other_keys(
    bus_factory: Callable[[str], Bus], peers: tuple[subprocess.Popen[bytes], subprocess.Popen[bytes]]
) -> None:
    sink, _bulk = peers
    me, nav_bus = bus_factory("tester"), bus_factory("nav")
    assert me.wait_alive("sink", 30.0) and me.wait_alive("bulk", 30.0), "sink or bulk never came up"

    arrivals: list[tuple[float, float]] = []  # (monotonic receipt [s], publish -> receipt [s])
    tokens: list[tuple[float, zenoh.SampleKind]] = []  # the sink's liveliness token: (monotonic time, PUT/DELETE)
    frames = [0]  # the bulk stream at the tester, counted undecoded
    lock = threading.Lock()

    def on_nav(msg: Navdata) -> None:
        with lock:
            arrivals.append((time.monotonic(), (now_ns() - msg.t_pub_ns) / 1e9))

    me.subscribe("link/navdata", Navdata, on_nav)
    token_sub = me.session.liveliness().declare_subscriber(
        topics.alive_key("ardrone", "sink"), lambda s: tokens.append((time.monotonic(), s.kind))
    )
    video_sub = me.session.declare_subscriber(
        topics.key("ardrone", "link/video"), lambda _: frames.__setitem__(0, frames[0] + 1)
    )
    pub = nav_bus.publisher("link/navdata", Navdata)
    stop_nav = threading.Event()

    def publish_nav() -> None:
        seq = 0
        while not stop_nav.wait(NAV_PERIOD_S):
            seq += 1
            pub.put(Navdata(t_sample_ns=now_ns(), sequence=seq))

    nav_thread = threading.Thread(target=publish_nav, daemon=True)
    nav_thread.start()

    def one_stop() -> tuple[float, float]:
        """SIGSTOP the sink for STOP_S while the bulk stream flows; (SIGSTOP, SIGCONT) monotonic times."""
        seen = frames[0]
        wait_until(lambda: frames[0] >= seen + 50, 20.0, "the bulk stream before the stop")
        os.kill(sink.pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        time.sleep(STOP_S)  # the fault itself: the sink stays stopped this long
        t_cont = time.monotonic()
        os.kill(sink.pid, signal.SIGCONT)
        wait_until(lambda: arrivals[-1][0] > t_cont + 0.5, 10.0, "navdata after the SIGCONT")
        # The resumed sink may find its session gone (the router's 1 s lease ran out on its side, or the router gave
        # up on it): it reconnects on its own, and the next stop starts once it is back.
        wait_until(lambda: not any(t > t_stop and k == zenoh.SampleKind.DELETE for t, k in tokens)
                   or tokens[-1][1] == zenoh.SampleKind.PUT, 20.0, "the resumed sink back on the bus")  # fmt: skip
        return t_stop, t_cont

    stops: list[tuple[float, float]] = []
    try:
        wait_until(lambda: len(arrivals) >= 50, 20.0, "navdata at the healthy subscriber before the stop")
        for _ in range(STOPS):
            stops.append(one_stop())
    finally:
        stop_nav.set()
        nav_thread.join(timeout=5.0)
        token_sub.undeclare()  # type: ignore[no-untyped-call]
        video_sub.undeclare()  # type: ignore[no-untyped-call]

    for i, (t_stop, t_cont) in enumerate(stops):
        with lock:
            during = [(t, lat) for t, lat in arrivals if t_stop <= t <= t_cont + 0.5]
        assert during, f"stop {i + 1}: no navdata arrived while the sink was stopped"
        gap = max(b[0] - a[0] for a, b in itertools.pairwise(during))
        worst = max(lat for _, lat in during)
        assert gap < MAX_NAV_LATENCY_S and worst < MAX_NAV_LATENCY_S, (
            f"stop {i + 1}: navdata stalled while a subscriber of a lossless key was stopped: longest gap {gap:.3f} s, "
            f"worst latency {worst:.3f} s (router bound {ROUTER_BLOCK_WAIT_BEFORE_CLOSE_US / 1e6:.2f} s)"
        )
