"""The vision service on the bus: `dronestab vision` (tracker process + the mapper process it starts) on the mock
link's rendered video, with `dronestab fusion` and `dronestab control` as real processes.

Take off; `ops/init` runs the control's map-initialisation maneuver (keyframe, 10 cm to the right, keyframe) and
the vision service answers with a map; the tracker then tracks every frame (quality good) and fusion uses it, with
the filter's position close to the simulator's truth. Then the lens is covered for 1 s (`ops/camera`, simulator
only): the tracker reports lost, fusion keeps publishing on navdata alone, and within 1 s of the view returning the
tracker is back (relocalised or tracking good). Every wait is on a message or liveliness, never a fixed sleep.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator

import pytest

from dronestab.bus import Bus
from schemas import FusionState, MapUpdate, Navdata, OpsRequest, PointStats, SimTruth, VisionPose
from tests.integration.conftest import service_processes, wait_until

pytestmark = pytest.mark.integration

SPREAD_MAX_M = 0.05  # [m] fusion − truth may wander this much over 2 s of visual hold (per axis, max − min;
# measured 1.5-3.4 cm: the map scale is still settling right after the initialisation)
JUMP_MAX_M = 0.05  # [m] and move this much across the 1 s of navdata-only flight under the cover
RECOVER_S = 1.0  # [s] the tracker is back within this long of the view returning (the target)


@pytest.fixture
def stack(router_endpoint: str, bus_factory: Callable[[str], Bus]) -> Iterator[Bus]:
    bus = bus_factory("tester")
    argvs = [["link", "--mock", "college-room", "--seed", "2", "--navdata-mode", "full"], ["vision"], ["fusion"],
             ["control"]]  # fmt: skip
    alive = ("link", "vision", "mapper", "fusion", "control")  # the vision service starts the mapper process
    with service_processes(router_endpoint, argvs, bus, alive=alive, alive_timeout_s=40):
        yield bus


def test_vision_initialises_tracks_and_recovers_from_a_covered_lens(stack: Bus) -> None:
    bus = stack
    nav = bus.subscribe_latest("link/navdata", Navdata)
    truth = bus.subscribe_latest("sim/truth", SimTruth)
    state = bus.subscribe_latest("fusion/state", FusionState)
    pose = bus.subscribe_latest("vision/pose", VisionPose)
    vmap = bus.subscribe_latest("vision/map", MapUpdate)
    stats = bus.subscribe_latest("vision/stats", PointStats)
    poses = bus.subscribe_fifo("vision/pose", VisionPose, maxlen=10_000)
    wait_until(lambda: (n := nav.get()) is not None and n.ctrl_state_name == "LANDED", 20, "landed navdata")
    wait_until(lambda: (p := pose.get()) is not None and p.quality == "lost", 20, "vision/pose before the map")
    up = bus.request("takeoff", OpsRequest(verb="takeoff", timeout_s=15), timeout_s=16)
    assert up.ok, up.message
    wait_until(lambda: (t := truth.get()) is not None and t.T_world_body.position.z > 0.7, 10, "hover height")
    wait_until(lambda: (n := nav.get()) is not None and n.ctrl_state_name in ("HOVERING", "FLYING"), 10, "hovering")
    init = bus.request("init", OpsRequest(verb="init", timeout_s=40), timeout_s=41)
    assert init.ok, init.message
    m = vmap.get()
    assert m is not None and m.event in ("init", "keyframe", "bundle") and len(m.point_ids) >= 100, m
    wait_until(lambda: (p := pose.get()) is not None and p.quality == "good" and p.scale_status == "metric", 5,
               "good metric tracking")  # fmt: skip
    # The tracker reports its point statistics on this map to the mapper (every TrackerConfig.stats_period_s = 1 s).
    wait_until(lambda: (st := stats.get()) is not None and st.reset_counter == m.reset_counter and
               len(st.point_ids) >= 30 and sum(st.found) > 0, 3, "vision/stats of the map's points")  # fmt: skip
    wait_until(lambda: (s := state.get()) is not None and s.vision_used, 5, "fusion using the visual pose")
    # Fusion may still drop the visual pose for a moment right after the map appears (its scale settles: the
    # navdata-only displacement the map was aligned with was biased): hold is granted once it uses it steadily.
    replies: list[str] = []

    def hold_granted() -> bool:
        r = bus.request("hold", OpsRequest(verb="hold", timeout_s=3), timeout_s=4)
        replies.append(r.message)
        return r.ok

    wait_until(hold_granted, 10, f"hold granted (replies: {replies[-3:]})", interval=0.5)

    def offset() -> tuple[float, float]:
        """fusion − truth, horizontal [m]: constant while vision holds the filter (the map was aligned to the
        filter's navdata-only frame when vision was first used, so a fixed offset from truth is expected)."""
        s, t = state.get(), truth.get()
        assert s is not None and t is not None
        return s.state.x - t.T_world_body.position.x, s.state.y - t.T_world_body.position.y

    def offsets_for(n: int) -> list[tuple[float, float]]:
        out: list[tuple[float, float]] = []
        seen = [0]

        def more() -> bool:
            _, count = state.wait_newer(seen[0], timeout=0.5)
            if count > seen[0]:
                seen[0] = count
                out.append(offset())
            return len(out) >= n

        wait_until(more, 10, f"{n} fusion states")
        return out

    held = offsets_for(100)  # 2 s at 50 Hz
    spread = max(max(o[i] for o in held) - min(o[i] for o in held) for i in (0, 1))
    assert spread < SPREAD_MAX_M, f"fusion − truth wanders by {spread:.3f} m while tracking"
    p = pose.get()
    assert p is not None and p.inliers >= 30 and len(p.tracked) >= 4 * p.inliers, p.inliers

    # Cover the lens for a second.
    assert bus.request("camera", OpsRequest(verb="camera", camera="covered"), timeout_s=3).ok
    wait_until(lambda: (p := pose.get()) is not None and p.quality == "lost", 2, "tracking lost under the cover")
    wait_until(lambda: (s := state.get()) is not None and not s.vision_used, 2, "fusion on navdata alone")
    time.sleep(1.0)  # the scenario: the lens stays covered for a second (not a wait for an event)
    s = state.get()
    assert s is not None and time.time_ns() - s.t_pub_ns < 0.2e9, "fusion stopped publishing under the cover"
    while poses.get() is not None:  # only the poses after the view returns count
        pass
    assert bus.request("camera", OpsRequest(verb="camera", camera="normal"), timeout_s=3).ok
    t_back = time.monotonic()
    recovered: list[VisionPose] = []

    def back() -> bool:
        while (q := poses.get()) is not None:
            if q.quality != "lost":
                recovered.append(q)
        return bool(recovered)

    wait_until(back, RECOVER_S + 1.0, "the tracker back after the cover")
    took = time.monotonic() - t_back
    assert took <= RECOVER_S, f"back after {took:.2f} s"
    wait_until(lambda: (s := state.get()) is not None and s.vision_used, 3, "fusion takes vision back")
    after = offsets_for(50)
    mean_before = [sum(o[i] for o in held) / len(held) for i in (0, 1)]
    mean_after = [sum(o[i] for o in after) / len(after) for i in (0, 1)]
    jump = math.hypot(mean_after[0] - mean_before[0], mean_after[1] - mean_before[1])
    assert jump < JUMP_MAX_M, f"the filter's frame moved by {jump:.3f} m across the cover"
