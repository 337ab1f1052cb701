"""`dronestab up` as a real process: restart of a SIGKILLed service within 2 s while the drone keeps hovering,
and landing before stopping on SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from dronestab.bus import Bus, BusOptions
from schemas import Navdata, topics
from tests.conftest import free_port
from tests.integration.conftest import wait_until

pytestmark = pytest.mark.integration


def _pid_of(run_log: str, name: str) -> int:
    pids = [int(line.rsplit("pid ", 1)[1]) for line in run_log.splitlines() if f"] {name} " in line and "pid" in line]
    return pids[-1]


def test_up_restarts_a_killed_link_and_lands_before_stopping(tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sup = subprocess.Popen(
        [sys.executable, "-m", "dronestab", "up", "--fake-drone", "--listen", endpoint, "--run-dir", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ, "RUST_LOG": "error"},
    )  # fmt: skip
    output: list[str] = []
    threading.Thread(target=lambda: output.extend(line.decode() for line in sup.stdout), daemon=True).start()
    bus = None
    try:
        bus = Bus.open(BusOptions(connect=(endpoint,)), "ardrone", "tester", wait_s=30.0)  # router: in `up`
        assert bus.wait_alive("link", 30), "".join(output)
        nav = bus.subscribe_latest("link/navdata", Navdata)
        wait_until(lambda: (m := nav.get()) is not None and m.ctrl_state_name == "LANDED", 20, "landed navdata")
        assert bus.request("takeoff", timeout_s=10).ok
        # SIGKILL the link: its token goes, a new link comes up within 2 s, and the drone never stops hovering.
        gone, back = threading.Event(), threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            (gone if sample.kind == zenoh.SampleKind.DELETE else back).set()

        sub = bus.session.liveliness().declare_subscriber(topics.alive_key("ardrone", "link"), on_token)
        link_pid = _pid_of((tmp_path / "run.log").read_text(), "link")
        os.kill(link_pid, signal.SIGKILL)
        t_kill = time.monotonic()
        assert gone.wait(10)
        back.clear()
        assert back.wait(10), "link never came back"
        assert time.monotonic() - t_kill <= 2.5, f"restart took {time.monotonic() - t_kill:.2f} s"
        sub.undeclare()
        seen = nav.count
        m, _ = nav.wait_newer(seen, timeout=5)
        assert m is not None and m.flying and m.ctrl_state_name in ("HOVERING", "FLYING"), m
        time.sleep(1.0)  # watch what the restarted link does for a second (assertion follows)
        assert nav.get().flying, "the restarted link landed the drone"
        # SIGTERM: the supervisor lands the drone first, then stops everything, exit 0.
        sup.send_signal(signal.SIGTERM)
        assert sup.wait(timeout=40) == 0, "".join(output)
    finally:
        if sup.poll() is None:
            sup.kill()
            sup.wait()
        if bus is not None:
            bus.close()
    text = "".join(output)
    assert "drone is flying: landing before stopping" in text and "land: ok: LANDED" in text
    assert "link restarted (start #2)" in text
