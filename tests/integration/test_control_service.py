"""The control service on a real Zenoh bus (in-process router and sessions): liveliness, ops/hold, ops/goto, ops/init,
commands timed to fusion states (latency), status, and silence after an emergency."""

from __future__ import annotations

import dataclasses
import itertools
import statistics
import threading
import time

import pytest

from schemas.base import now_ns
from schemas.control_command import ControlCommand
from schemas.control_status import ControlStatus
from schemas.fusion_state import FusionState
from schemas.geometry import StateVector
from schemas.navdata import Navdata
from schemas.ops import OpsRequest
from services.control.config import ControlConfig, InitConfig
from services.control.service import ControlService
from services.link.navdata import CtrlStateMajor

HOVERING = int(CtrlStateMajor.HOVERING) << 16


class Feeder:
    """Publishes link/navdata and fusion/state at 30 Hz, as the link and fusion would."""

    def __init__(self, bus: object) -> None:
        from dronestab.bus import Bus

        assert isinstance(bus, Bus)
        self.pub_state = bus.publisher("fusion/state", FusionState)
        self.pub_nav = bus.publisher("link/navdata", Navdata)
        self.emergency = False
        self.x = 0.0
        self.state_pub_ns: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Feeder:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _run(self) -> None:
        while not self._stop.wait(1.0 / 30.0):
            t = now_ns()
            self.pub_nav.put(Navdata(t_sample_ns=t - 20_000_000, flying=True, ctrl_state=HOVERING,
                                     ctrl_state_name="HOVERING", battery_pct=80.0, altitude=1.0,
                                     emergency=self.emergency))  # fmt: skip
            s = StateVector(x=self.x, y=0.0, z=1.0)
            t = now_ns()
            self.state_pub_ns.append(t)
            self.pub_state.put(FusionState(t_sample_ns=t - 100_000_000, state=s, predicted=s,
                                           t_predicted_ns=t + 200_000_000, vision_used=True,
                                           vision_lost=False))  # fmt: skip


def wait_for(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)


@pytest.fixture
def service(bus_factory):
    cfg = dataclasses.replace(ControlConfig(), init=InitConfig(settle_min_s=0.1, keyframe_timeout_s=0.5))
    svc = ControlService(cfg, bus_factory("control"))
    svc.start()
    try:
        yield svc
    finally:
        svc.stop()


def test_control_service_on_the_bus(service, bus_factory) -> None:
    tester = bus_factory("tester")
    assert tester.wait_alive("control", 10.0)
    received: list[tuple[int, ControlCommand]] = []
    lock = threading.Lock()

    def on_cmd(cmd: ControlCommand) -> None:
        with lock:
            received.append((now_ns(), cmd))

    tester.subscribe("control/command", ControlCommand, on_cmd)
    status = tester.subscribe_latest("control/status", ControlStatus)

    # No inputs yet: status keeps coming (≥ 20 Hz), no command.
    wait_for(lambda: status.count >= 5, 5.0, "control/status without inputs")
    assert status.get() is not None and status.get().mode == "idle"  # type: ignore[union-attr]

    with Feeder(tester) as feed:
        wait_for(lambda: service.ticks > 20, 5.0, "ticks on fusion states")
        time.sleep(0.3)
        with lock:
            assert received == []  # idle publishes nothing

        # Refusals with reasons.
        r = tester.request("goto", OpsRequest(verb="goto", x=10.0, y=0.0, z=1.0, timeout_s=2.0), timeout_s=3.0)
        assert not r.ok and "geofence" in r.message
        # The map-initialisation manoeuvre reports that nobody serves ops/keyframe.
        r = tester.request("init", OpsRequest(verb="init", timeout_s=5.0), timeout_s=6.0)
        assert not r.ok and "keyframe" in r.message and "unanswered" in r.message, r.message

        # Hold: commands on every fusion state, fast.
        r = tester.request("hold", OpsRequest(verb="hold", timeout_s=2.0), timeout_s=3.0)
        assert r.ok, r.message
        feed.x = -0.1  # 10 cm behind the hold point: pitch forward
        time.sleep(1.5)
        with lock:
            cmds = [c for _, c in received if not c.hover]
            arrivals = [t for t, c in received if not c.hover]
        assert len(cmds) > 30
        assert cmds[-1].pitch > 0.0 and cmds[-1].source == "control"
        assert all(b.sequence > a.sequence for a, b in itertools.pairwise(cmds))
        med, p99, n = service.latency_ms()
        pubs = list(feed.state_pub_ns)
        e2e = [(t - max(p for p in pubs if p <= t)) / 1e6 for t in arrivals[-30:] if any(p <= t for p in pubs)]
        print(f"state → command: median {med:.2f} ms, p99 {p99:.2f} ms in the service ({n} ticks); "
              f"state publish → command receipt median {statistics.median(e2e):.2f} ms")  # fmt: skip
        assert n > 20 and med < 5.0
        st = status.get()
        assert st is not None and st.mode == "hold" and st.error_xy == pytest.approx(0.1, abs=0.01)

        # Goto inside the fence: accepted; its reply waits for arrival (the feeder never moves: it times out).
        r = tester.request("goto", OpsRequest(verb="goto", x=0.5, y=0.0, z=1.0, timeout_s=0.5), timeout_s=2.0)
        assert not r.ok and "not finished" in r.message and "it goes on" in r.message

        # Emergency in navdata: no more commands at all.
        feed.emergency = True
        time.sleep(0.3)
        with lock:
            n_before = len(received)
        time.sleep(0.5)
        with lock:
            assert len(received) == n_before
        wait_for(lambda: status.get() is not None and status.get().mode == "emergency", 2.0, "emergency status")
        r = tester.request("hold", OpsRequest(verb="hold", timeout_s=2.0), timeout_s=3.0)
        assert not r.ok and "emergency" in r.message
