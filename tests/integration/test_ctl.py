"""`dronestab ctl` against the link process and the fake drone: replies, exit codes, the status screen."""

from __future__ import annotations

import pytest

from dronestab.cli import main as cli_main
from services.link.navdata import CtrlStateMajor
from tests.integration.conftest import wait_until

pytestmark = pytest.mark.integration


def test_ctl_verbs_exit_codes_and_status(drone, link, router_endpoint, capsys) -> None:
    wait_until(lambda: drone.config.get("video:video_channel") == "0", 20, "config handshake")
    ep = ["--connect", router_endpoint]
    assert cli_main(["ctl", "status", *ep]) == 0
    out = capsys.readouterr().out
    assert "link      : connected to 127.0.0.1" in out and "LANDED, battery 80 %" in out
    assert cli_main(["ctl", "takeoff", *ep]) == 0
    assert "takeoff: ok" in capsys.readouterr().out
    assert drone.ctrl_state[0] in (CtrlStateMajor.HOVERING, CtrlStateMajor.FLYING)
    assert cli_main(["ctl", "land", *ep]) == 0
    assert drone.ctrl_state[0] == CtrlStateMajor.LANDED
    capsys.readouterr()
    # A verb nobody serves yet, a wrong argument count, an unknown drone id: clear failures.
    assert cli_main(["ctl", "hold", *ep, "--timeout", "0.5"]) == 1
    assert "no service answered ops/hold" in capsys.readouterr().out
    assert cli_main(["ctl", "goto", "1", "2", *ep]) == 2
    assert "usage: dronestab ctl goto X Y Z YAW" in capsys.readouterr().err
    assert cli_main(["ctl", "goto", "a", "b", "c", "d", *ep]) == 2
    assert cli_main(["ctl", "land", *ep, "--drone-id", "nobody"]) == 1
    assert "no dronestab service is alive for drone 'nobody'" in capsys.readouterr().out


def test_teleop_keys_reach_the_drone_and_release_hovers(drone, link) -> None:
    import threading
    import time

    from services.ops.teleop import run_teleop

    _, bus = link
    wait_until(lambda: drone.config.get("video:video_channel") == "0", 20, "config handshake")
    t0 = time.monotonic()
    script = [(0.0, ord("t"))] + [(6.0 + k / 30, ord("w")) for k in range(30)] + [(9.0, ord("x"))]
    screens: list[list[str]] = []

    def read_key() -> int:
        if script and time.monotonic() - t0 >= script[0][0]:
            return script.pop(0)[1]
        return -1

    th = threading.Thread(target=run_teleop, args=(bus, read_key, screens.append), daemon=True)
    th.start()
    th.join(timeout=30)
    assert not th.is_alive()
    assert any("takeoff: ok" in line for s in screens for line in s), screens[-1]
    pcmds = [c for c in drone.applied if c.name == "PCMD"]
    motion = [c for c in pcmds if c.int_arg(0) & 1]
    assert motion and all(c.float_arg(2) < 0 for c in motion)  # forward = nose down = native pitch < 0
    assert not (pcmds[-1].int_arg(0) & 1), "after the keys stop the last PCMD must be hover"
