"""The closed loop on the mock link: `dronestab link --mock college-room --oracle-vision` (the simulator in process
behind the link's own code), `dronestab fusion` and `dronestab control` as real processes on a test router. Take
off, hold, push the drone 20 cm sideways (ops/push), and check against the simulator's ground truth that it comes
back and holds: fusion's estimate, the controller's target and the truth all agree within a few centimetres.
Every wait is on an event (a message or a condition on the latest one), never a fixed sleep."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from dronestab.bus import Bus
from schemas import ControlStatus, FusionState, Navdata, OpsRequest, SimTruth
from tests.integration.conftest import service_processes, wait_until

pytestmark = pytest.mark.integration

PUSH_M = 0.20  # [m] world +y, as `dronestab eval hold`
BACK_WITHIN_M = 0.05  # [m] from the hold target ...
BACK_WITHIN_S = 6.0  # [s] ... this long after the push
HOLD_SAMPLES = 300  # sim/truth messages (100 Hz: 3 s) of holding after the return
HOLD_RMS_M = 0.06  # [m] truth − target, RMS over those (~3–5 cm in the simulator: turbulence, trim)
HOLD_MAX_M = 0.12  # [m] and at worst
FILTER_MAX_M = 0.04  # [m] fusion's horizontal estimate − truth at the end


@pytest.fixture
def stack(router_endpoint: str, bus_factory: Callable[[str], Bus]) -> Iterator[Bus]:
    bus = bus_factory("tester")
    link = ["link", "--mock", "college-room", "--seed", "1", "--oracle-vision", "--no-video"]
    with service_processes(router_endpoint, [link, ["fusion"], ["control"]], bus):
        yield bus


def _xy(t: SimTruth) -> np.ndarray:
    return np.array([t.T_world_body.position.x, t.T_world_body.position.y])


def test_fusion_and_control_hold_the_mock_drone_after_a_push(stack: Bus) -> None:
    bus = stack
    nav = bus.subscribe_latest("link/navdata", Navdata)
    truth = bus.subscribe_latest("sim/truth", SimTruth)
    state = bus.subscribe_latest("fusion/state", FusionState)
    status = bus.subscribe_latest("control/status", ControlStatus)
    truth_q = bus.subscribe_fifo("sim/truth", SimTruth, maxlen=100_000)
    wait_until(lambda: (n := nav.get()) is not None and n.ctrl_state_name == "LANDED", 20, "landed navdata")
    up = bus.request("takeoff", OpsRequest(verb="takeoff", timeout_s=15), timeout_s=16)
    assert up.ok, up.message
    wait_until(lambda: (t := truth.get()) is not None and t.T_world_body.position.z > 0.7, 10, "hover height")
    # Vision in use (the oracle's map is the world) before hold may be asked.
    wait_until(lambda: (s := state.get()) is not None and s.vision_used, 10, "fusion using the visual pose")

    def ask_hold() -> bool:
        return bus.request("hold", OpsRequest(verb="hold", timeout_s=3), timeout_s=4).ok

    wait_until(ask_hold, 10, "control accepting ops/hold", interval=0.2)
    wait_until(lambda: (s := status.get()) is not None and s.mode == "hold" and s.target is not None, 5, "holding")
    st = status.get()
    assert st is not None and st.target is not None
    target = np.array([st.target.x, st.target.y])

    push = bus.request("push", OpsRequest(verb="push", dx=0.0, dy=PUSH_M, timeout_s=2), timeout_s=3)
    assert push.ok, push.message
    t_push = truth.get()
    assert t_push is not None
    while truth_q.get() is not None:  # only what follows the push
        pass
    peak = 0.0

    def back() -> bool:
        nonlocal peak
        t = truth.get()
        assert t is not None
        err = float(np.linalg.norm(_xy(t) - target))
        peak = max(peak, err)
        return peak > 0.12 and err < BACK_WITHIN_M

    wait_until(back, BACK_WITHIN_S, f"the drone back within {BACK_WITHIN_M} m of the hold target")
    assert peak < PUSH_M + 0.08  # the push was resisted, not amplified
    while truth_q.get() is not None:
        pass
    errs: list[float] = []

    def held() -> bool:
        while (t := truth_q.get()) is not None:
            if not t.camera_exposure:
                errs.append(float(np.linalg.norm(_xy(t) - target)))
        return len(errs) >= HOLD_SAMPLES

    wait_until(held, 10, f"{HOLD_SAMPLES} truth samples of holding")
    e = np.array(errs)
    rms = float(np.sqrt(np.mean(e**2)))
    assert rms < HOLD_RMS_M, f"hold RMS {rms:.3f} m"
    assert e.max() < HOLD_MAX_M, f"hold max {e.max():.3f} m"
    s, t = state.get(), truth.get()
    assert s is not None and t is not None and s.vision_used and not s.vision_lost
    # fusion's filtered state (its own sample time, ~60 ms old) against the truth now: the drone barely moves
    est_err = math.hypot(s.state.x - t.T_world_body.position.x, s.state.y - t.T_world_body.position.y)
    assert est_err < FILTER_MAX_M, f"filter error {est_err:.3f} m"
    final = status.get()
    assert final is not None and final.mode == "hold" and final.hovering_reason == ""
    down = bus.request("land", OpsRequest(verb="land", timeout_s=15), timeout_s=16)
    assert down.ok, down.message
