"""Under `dronestab up --sim`, SIGKILL of any service gets it restarted within 2 s, and the drone hovers on its
own meanwhile (the link falls back to hover on stale commands; a restarted link keeps a flying drone flying)."""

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
from schemas import Navdata, OpsRequest, topics
from tests.conftest import free_port
from tests.integration.conftest import wait_until

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("up")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    address = f"127.0.0.{os.getpid() % 200 + 31}"
    sup = subprocess.Popen(
        [sys.executable, "-m", "dronestab", "up", "--sim", "college-room", "--sim-address", address,
         "--mcap", str(run_dir / "run.mcap"), "--listen", endpoint, "--run-dir", str(run_dir)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "RUST_LOG": "error"},
    )  # fmt: skip
    bus = Bus.open(BusOptions(connect=(endpoint,)), "ardrone", "tester", wait_s=30.0)
    try:
        for name in ("sim", "link", "vision", "mapper", "fusion", "control", "recorder"):
            assert bus.wait_alive(name, 40), name
        nav = bus.subscribe_latest("link/navdata", Navdata)
        wait_until(lambda: (m := nav.get()) is not None and m.ctrl_state_name == "LANDED", 30, "navdata")
        assert bus.request("takeoff", OpsRequest(verb="takeoff", timeout_s=15), timeout_s=16).ok
        yield bus, nav, run_dir
    finally:
        sup.send_signal(signal.SIGTERM)
        try:
            sup.wait(timeout=60)
        except subprocess.TimeoutExpired:
            sup.kill()
            sup.wait()
        bus.close()


def _pid(run_dir, name: str) -> int:
    lines = [ln for ln in (run_dir / "run.log").read_text().splitlines() if f"] {name} " in ln and " pid " in ln]
    return int(lines[-1].rsplit("pid ", 1)[1])


@pytest.mark.parametrize("service", ["link", "vision", "fusion", "control", "recorder"])
def test_sigkill_restarts_within_2s_and_the_drone_keeps_hovering(stack, service) -> None:
    bus, nav, run_dir = stack
    gone, back = threading.Event(), threading.Event()

    def on_token(sample: zenoh.Sample) -> None:
        (gone if sample.kind == zenoh.SampleKind.DELETE else back).set()

    sub = bus.session.liveliness().declare_subscriber(topics.alive_key("ardrone", service), on_token)
    try:
        os.kill(_pid(run_dir, service), signal.SIGKILL)
        t_kill = time.monotonic()
        assert gone.wait(10), f"{service}: liveliness never went away"
        back.clear()
        assert back.wait(10), f"{service} never came back"
        assert time.monotonic() - t_kill <= 2.5, f"{service} restart took {time.monotonic() - t_kill:.2f} s"
    finally:
        sub.undeclare()
    m, _ = nav.wait_newer(nav.count, timeout=5)
    assert m is not None and m.flying and m.ctrl_state_name in ("HOVERING", "FLYING"), m
    if service == "vision":  # the killed tracker's mapper exits with it; the new tracker's mapper is the only one
        new_pid = _pid(run_dir, "vision")
        wait_until(lambda: _mappers(run_dir) == [new_pid], 10, f"one mapper, child of the new tracker {new_pid}")


def _mappers(run_dir) -> list[int]:
    """Parent pids of the `dronestab vision mapper` processes of this run (found by the run's endpoint)."""
    endpoint = next(a for a in _cmdline(_pid(run_dir, "vision")) if a.startswith("tcp/"))
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            args = _cmdline(int(d))
            if "mapper" in args and "vision" in args and endpoint in args:
                with open(f"/proc/{d}/stat") as f:
                    out.append(int(f.read().rsplit(")", 1)[1].split()[1]))
    return sorted(out)


def _cmdline(pid: int) -> list[str]:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return [a.decode() for a in f.read().split(b"\0") if a]
    except OSError:
        return []
