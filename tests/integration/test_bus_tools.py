"""`dronestab bus list|echo|hz|schema` and `dronestab alive` as real subprocesses against a running stack on a test
router: the mock link (the simulator inside the link: real navdata, H.264 video, status, truth) plus fusion."""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from dronestab.bus import Bus, BusOptions, open_router
from schemas import FusionState, topics
from tests.conftest import free_port
from tests.integration.conftest import service_processes

pytestmark = pytest.mark.integration

ENV = {**os.environ, "RUST_LOG": "error"}
MOCK_LINK = ["link", "--mock", "college-room", "--seed", "3"]  # demo navdata ≈15 Hz, video ≈30 fps


def dronestab(endpoint: str, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "dronestab", *args, "--connect", endpoint],
        env=ENV, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


@pytest.fixture(scope="module")
def stack() -> Iterator[str]:
    """A test router with the mock link and fusion running; yields the router endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_router((endpoint,)):
        bus = Bus.open(BusOptions(connect=(endpoint,)), "ardrone", "tester")
        try:
            with service_processes(endpoint, [MOCK_LINK, ["fusion"]], bus) as procs:
                fused = bus.subscribe_latest("fusion/state", FusionState)
                assert fused.wait_newer(0, 30.0)[0] is not None, "fusion never published fusion/state"
                yield endpoint
                assert all(p.poll() is None for p in procs), "a service died during the tests"
        finally:
            bus.close()


def _row(out: str, key: str) -> list[str]:
    line = next((ln for ln in out.splitlines() if ln.startswith(key + " ")), None)
    assert line is not None, f"{key} not listed:\n{out}"
    return line.split()


def test_bus_list_shows_live_keys_with_type_publisher_and_rate(stack: str) -> None:
    r = dronestab(stack, "bus", "list", "--window", "2")
    assert r.returncode == 0, r.stderr
    assert "services alive: fusion, link" in r.stdout
    host = topics.graph_key("x", "s", socket.gethostname(), 1, "T", "t").split("/")[4]  # as the token spells it
    _, typ, pub, rate, age_ms, _, bad = _row(r.stdout, "link/navdata")
    assert (typ, pub, bad) == ("Navdata", f"link@{host}", "0")  # from the link's publisher-graph token
    assert 8.0 < float(rate) < 25.0  # demo mode ≈15 Hz
    assert 30.0 < float(age_ms) < 500.0  # the simulator's 60 ms navdata latency is in t_sample_ns
    _, typ, pub, rate, *_ = _row(r.stdout, "link/video")
    assert (typ, pub) == ("VideoFrame", f"link@{host}") and 15.0 < float(rate) < 40.0
    _, typ, pub, rate, *_ = _row(r.stdout, "fusion/state")
    assert (typ, pub) == ("FusionState", f"fusion@{host}") and float(rate) > 5.0
    _, typ, pub, *_ = _row(r.stdout, "sim/truth")
    assert (typ, pub) == ("SimTruth", f"link@{host}")  # the mock link runs the simulator
    assert re.search(r"^silent: .*control/command", r.stdout, re.M)


def test_bus_echo_once_json_parses_with_the_navdata_fields(stack: str) -> None:
    r = dronestab(stack, "bus", "echo", "link/navdata", "--once", "--json")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 1
    rec = json.loads(lines[0])
    assert rec["key"] == "link/navdata" and rec["type"] == "Navdata"
    msg = rec["msg"]
    assert msg["ctrl_state_name"] == "LANDED" and 0.0 < msg["battery_pct"] <= 100.0
    assert len(msg["v_body"]) == 3 and msg["sequence"] > 0
    age_s = (rec["t_recv_ns"] - msg["t_sample_ns"]) * 1e-9
    assert 0.0 < age_s < 1.0


def test_bus_echo_video_summarises_the_h264_payload(stack: str) -> None:
    r = dronestab(stack, "bus", "echo", "link/video", "--once")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("--- link/video  VideoFrame")
    m = re.search(r"^data: <h264 (\d+) bytes>$", r.stdout, re.M)
    assert m is not None and int(m.group(1)) > 100, r.stdout
    assert "frame_number: " in r.stdout and "width: 640" in r.stdout
    assert len(r.stdout) < 2000  # the access unit is not dumped


def test_bus_hz_reports_rate_jitter_and_age(stack: str) -> None:
    r = dronestab(stack, "bus", "hz", "link/navdata", "--count", "3", "--window", "2")
    assert r.returncode == 0, r.stderr
    rates = [float(x) for x in re.findall(r"average rate ([\d.]+) Hz", r.stdout)]
    assert len(rates) == 3, r.stdout
    assert 8.0 < rates[-1] < 25.0
    jitter = re.findall(r"inter-arrival: min ([\d.]+) ms  max ([\d.]+) ms  std ([\d.]+) ms", r.stdout)
    lo, hi, std = (float(v) for v in jitter[-1])
    assert 0.0 <= lo <= 1000.0 / rates[-1] <= hi and std < hi
    ages = re.findall(r"age \(now - t_sample\): median ([\d.]+) ms  p95 ([\d.]+) ms", r.stdout)
    median, p95 = (float(v) for v in ages[-1])
    assert 30.0 < median <= p95 < 1000.0


def test_bus_schema_lists_fields_with_units_and_frames(stack: str) -> None:
    r = dronestab(stack, "bus", "schema", "FusionState")
    assert r.returncode == 0, r.stderr
    assert "keys: fusion/state" in r.stdout
    rows = {ln.split()[0]: ln.split() for ln in r.stdout.splitlines() if ln and not ln.startswith(" ")}
    assert rows["state.vx"][1:4] == ["float", "m/s", "world"]
    assert rows["state.roll"][1:4] == ["float", "rad", "body"]
    assert rows["t_predicted_ns"][1:5] == ["int", "ns", "-", ">="]


def test_alive_lists_the_running_services(stack: str) -> None:
    r = dronestab(stack, "alive")
    assert r.returncode == 0, r.stderr
    rows = {ln.split()[0]: ln for ln in r.stdout.splitlines()[2:] if ln.strip() and not ln.startswith("(")}
    assert {"link", "fusion"} <= set(rows), r.stdout
    assert rows["link"].split()[1] == "up"
    assert "start unknown" not in rows["link"] and " s ago)" in rows["link"]  # from the link's start token
    host = topics.graph_key("x", "s", socket.gethostname(), 1, "T", "t").split("/")[4]
    assert re.search(rf" {re.escape(host)}\[\d+\] ", rows["fusion"]), rows["fusion"]  # host[pid]
    assert not any(name.startswith("alive-") for name in rows)  # not itself


def test_unknown_key_type_and_silent_key_fail_clearly(stack: str) -> None:
    r = dronestab(stack, "bus", "echo", "link/navdat", "--once")
    assert r.returncode == 2
    assert "unknown key 'link/navdat' (did you mean link/navdata?)" in r.stderr
    r = dronestab(stack, "bus", "hz", "fusion/stat", "--count", "1")
    assert r.returncode == 2 and "did you mean fusion/state" in r.stderr
    r = dronestab(stack, "bus", "schema", "NoSuchType")
    assert r.returncode == 2 and "unknown message type 'NoSuchType'" in r.stderr and "FusionState" in r.stderr
    r = dronestab(stack, "bus", "echo", "control/command", "--once", "--timeout", "1")
    assert r.returncode == 1
    assert "no message on control/command (drone 'ardrone') within 1.0 s; services alive: fusion, link" in r.stderr


def test_alive_watch_counts_a_restart(router_endpoint: str, bus_factory: Callable[[str], Bus]) -> None:
    """A service whose token vanishes and comes back is counted as a restart seen while watching."""
    bus = bus_factory("tester")
    watcher = subprocess.Popen(
        [sys.executable, "-m", "dronestab", "alive", "--watch", "120", "--connect", router_endpoint],
        env=ENV, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    lines: queue.Queue[str] = queue.Queue()
    assert watcher.stdout is not None
    out = watcher.stdout

    def pump() -> None:
        for ln in out:
            lines.put(ln)

    threading.Thread(target=pump, daemon=True).start()

    def wait_line(pattern: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                ln = lines.get(timeout=left)
            except queue.Empty:
                break
            if re.search(pattern, ln):
                return ln
        raise AssertionError(f"no line matching {pattern!r} within {timeout_s} s")

    try:
        wait_line(r"^watching alive/\*", 30)
        with service_processes(router_endpoint, [MOCK_LINK], bus):
            wait_line(r" link up$", 10)
        wait_line(r" link DOWN \(token gone\)$", 10)
        with service_processes(router_endpoint, [MOCK_LINK], bus):
            wait_line(r" link up again \(restart 1 seen\)$", 10)
            watcher.send_signal(signal.SIGINT)
            assert watcher.wait(timeout=15) == 0
            row = wait_line(r"^link ", 5).split()
            assert row[1] == "up" and row[-1] == "1"
    finally:
        if watcher.poll() is None:
            watcher.kill()
            watcher.wait()
