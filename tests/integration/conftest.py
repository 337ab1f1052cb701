"""Fixtures for integration tests: the scripted fake drone and the real link process on a test router, and
`service_processes` to run `dronestab` services as real processes for the length of a test."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager

import pytest

from dronestab.bus import Bus
from services.link.fakedrone import FakeDrone


def wait_until(pred: Callable[[], object], timeout: float, what: str, interval: float = 0.01) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


@contextmanager
def service_processes(
    router_endpoint: str,
    argvs: Sequence[Sequence[str]],
    bus: Bus,
    *,
    alive: Sequence[str] | None = None,
    alive_timeout_s: float = 30.0,
    stop_timeout_s: float = 15.0,
) -> Iterator[list[subprocess.Popen[bytes]]]:
    """Start `dronestab ARGV... --connect router_endpoint` for every argv (RUST_LOG=error), wait until each service
    in `alive` (default: the first word of every argv) has declared its liveliness token on `bus`, and yield the
    processes. At the end every one still running gets SIGTERM, last started first, and is killed if it has not
    exited within `stop_timeout_s`."""
    env = {**os.environ, "RUST_LOG": "error"}
    procs: list[subprocess.Popen[bytes]] = []
    try:
        for argv in argvs:
            procs.append(
                subprocess.Popen([sys.executable, "-m", "dronestab", *argv, "--connect", router_endpoint], env=env)
            )
        for service in alive if alive is not None else [argv[0] for argv in argvs]:
            assert bus.wait_alive(service, alive_timeout_s), f"{service} never declared alive/{service}"
        yield procs
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=stop_timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture
def drone():
    with FakeDrone("127.0.0.1", navdata_port=0, at_port=0, video_port=0) as d:
        yield d


@pytest.fixture
def link(drone, router_endpoint, bus_factory):
    bus = bus_factory("tester")
    argv = ["link", "--drone", "127.0.0.1", "--navdata-port", str(drone.navdata_port), "--at-port",
            str(drone.at_port), "--video-port", str(drone.video_port)]  # fmt: skip
    with service_processes(router_endpoint, [argv], bus) as (proc,):
        yield proc, bus
    assert proc.returncode == 0, f"link exited with {proc.returncode}"
