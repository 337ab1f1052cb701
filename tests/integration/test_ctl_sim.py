"""`dronestab ctl` verbs against the simulator (+ link + control processes), including the refusals: take-off
with the battery too low, goto while landed, a push too large, an unknown drone id."""

from __future__ import annotations

import random
import re

import pytest

from dronestab.cli import main as cli_main
from schemas import Navdata
from tests.integration.conftest import service_processes, wait_until

pytestmark = pytest.mark.integration


def test_ctl_verbs_and_refusals_against_the_simulator(router_endpoint, bus_factory, capsys) -> None:
    address = f"127.0.0.{random.randint(20, 250)}"
    ep = ["--connect", router_endpoint]
    argvs = [["sim", "--address", address, "--no-video", "--battery", "12"],
             ["link", "--drone", address, "--no-video"], ["control"]]  # fmt: skip
    bus = bus_factory("tester")
    with service_processes(router_endpoint, argvs, bus, stop_timeout_s=20):
        nav = bus.subscribe_latest("link/navdata", Navdata)
        wait_until(lambda: (m := nav.get()) is not None and m.ctrl_state_name == "LANDED", 30, "landed navdata")
        assert cli_main(["ctl", "status", *ep]) == 0
        assert re.search(r"LANDED, battery 1[0-2] %", capsys.readouterr().out)
        assert cli_main(["ctl", "takeoff", *ep]) == 1
        assert re.search(r"battery 1[0-2] % is below the take-off minimum 20 %", capsys.readouterr().out)
        assert cli_main(["ctl", "goto", "1", "0", "1", "0", *ep]) == 1
        assert "not flying" in capsys.readouterr().out  # before the map: test_control_controller.py
        assert cli_main(["ctl", "trim", *ep]) == 0
        assert cli_main(["ctl", "push", "0.1", "0", *ep]) == 0
        assert "pushed the drone" in capsys.readouterr().out
        assert cli_main(["ctl", "push", "5", "0", *ep]) == 1
        assert cli_main(["ctl", "land", *ep, "--drone-id", "nobody"]) == 1
        assert "no dronestab service is alive for drone 'nobody'" in capsys.readouterr().out


def test_ctl_goto_before_the_map_and_vision_verbs_without_vision(router_endpoint, bus_factory, capsys) -> None:
    """Flying on navdata alone (no visual map yet): goto and hold are refused with the reason, keyframe says no
    service serves it (the vision service is not running), emergency is honoured."""
    address = f"127.0.0.{random.randint(20, 250)}"
    ep = ["--connect", router_endpoint]
    argvs = [["sim", "--address", address, "--no-video"], ["link", "--drone", address, "--no-video"], ["fusion"],
             ["control"]]  # fmt: skip
    bus = bus_factory("tester")
    with service_processes(router_endpoint, argvs, bus, stop_timeout_s=20):
        nav = bus.subscribe_latest("link/navdata", Navdata)
        wait_until(lambda: (m := nav.get()) is not None and m.ctrl_state_name == "LANDED", 30, "landed navdata")
        assert cli_main(["ctl", "takeoff", "--timeout", "15", *ep]) == 0
        capsys.readouterr()
        assert cli_main(["ctl", "goto", "0.5", "0", "1", "0", *ep]) == 1
        assert "map" in capsys.readouterr().out
        assert cli_main(["ctl", "hold", *ep]) == 1
        assert "map" in capsys.readouterr().out
        assert cli_main(["ctl", "keyframe", "--timeout", "1", *ep]) == 1
        assert "no service answered ops/keyframe" in capsys.readouterr().out
        assert cli_main(["ctl", "emergency", *ep]) == 0
        wait_until(lambda: (m := nav.get()) is not None and not m.flying, 10, "motors cut")
