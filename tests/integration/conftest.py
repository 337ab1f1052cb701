"""Fixtures for integration tests: the scripted fake drone and the real link process on a test router."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable

import pytest

from services.link.fakedrone import FakeDrone


def wait_until(pred: Callable[[], object], timeout: float, what: str, interval: float = 0.01) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


@pytest.fixture
def drone():
    with FakeDrone("127.0.0.1", navdata_port=0, at_port=0, video_port=0) as d:
        yield d


@pytest.fixture
def link(drone, router_endpoint, bus_factory):
    bus = bus_factory("tester")
    proc = subprocess.Popen(
        [sys.executable, "-m", "dronestab", "link", "--drone", "127.0.0.1",
         "--navdata-port", str(drone.navdata_port), "--at-port", str(drone.at_port),
         "--video-port", str(drone.video_port), "--connect", router_endpoint],
        env={**os.environ, "RUST_LOG": "error"},
    )  # fmt: skip
    try:
        assert bus.wait_alive("link", 30.0), "link process never declared alive/link"
        yield proc, bus
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, f"link exited with {proc.returncode}"
