"""`dronestab up --sim college-room --duration S --record out.rrd` end to end: every service a process, take off
and land on request, and the rerun recording holds the camera, the navdata series and the ground truth."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading

import pytest
from rerun.chunk import RrdReader

from dronestab.bus import Bus, BusOptions
from schemas import Navdata, OpsRequest
from tests.conftest import free_port
from tests.integration.conftest import wait_until

pytestmark = pytest.mark.integration


def _rows(path) -> dict[str, int]:
    rows: dict[str, int] = {}
    for chunk in RrdReader(path).stream():
        if not chunk.is_static:
            path = chunk.entity_path.lstrip("/")
            rows[path] = rows.get(path, 0) + chunk.num_rows
    return rows


def test_up_sim_records_a_flight(tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rrd = tmp_path / "out.rrd"
    address = f"127.0.0.{os.getpid() % 200 + 30}"
    sup = subprocess.Popen(
        [sys.executable, "-m", "dronestab", "up", "--sim", "college-room", "--sim-address", address,
         "--duration", "40", "--record", str(rrd), "--listen", endpoint, "--run-dir", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ, "RUST_LOG": "error"},
    )  # fmt: skip
    out: list[str] = []
    threading.Thread(target=lambda: out.extend(line.decode() for line in sup.stdout), daemon=True).start()
    bus = None
    try:
        bus = Bus.open(BusOptions(connect=(endpoint,)), "ardrone", "tester", wait_s=30.0)  # router: in `up`
        for service in ("sim", "link", "viewer"):
            assert bus.wait_alive(service, 30), f"{service} never came up:\n{''.join(out)}"
        nav = bus.subscribe_latest("link/navdata", Navdata)
        wait_until(lambda: (m := nav.get()) is not None and m.ctrl_state_name == "LANDED", 20, "navdata")
        up = bus.request("takeoff", OpsRequest(verb="takeoff", timeout_s=15), timeout_s=16)
        assert up.ok, up.message
        down = bus.request("land", OpsRequest(verb="land", timeout_s=15), timeout_s=16)
        assert down.ok, down.message
        sup.send_signal(signal.SIGTERM)  # --duration is the upper bound; stop as soon as the flight is done
        assert sup.wait(timeout=40) == 0, "".join(out)
    finally:
        if sup.poll() is None:
            sup.kill()
            sup.wait()
        if bus is not None:
            bus.close()
    rows = _rows(rrd)
    assert rows.get("camera/front", 0) > 30, rows
    assert rows.get("plots/navdata/battery_pct", 0) > 10 or rows.get("plots/altitude/navdata_m", 0) > 10, rows
    assert rows.get("world/truth/body", 0) > 10, rows
