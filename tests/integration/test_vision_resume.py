"""A killed vision process comes back with its map (issue 7, services/vision/checkpoint.py).

`dronestab vision --resume-file FILE` on the mock link's rendered video, with fusion and control as real processes:
take off, initialise the map (`ops/init`), track; SIGKILL the tracker process (its `--watch-parent` mapper follows
it); start a new `dronestab vision` with the same file, as the supervisor would. The new tracker must publish a
`good` metric pose in the same map (same reset counter) without a new initialisation, its new mapper must publish
that map (a snapshot with the same reset counter, no "init" or "reset" event), and fusion must use vision again.
Every wait is on a message, a liveliness token or the file, never a fixed sleep.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from dronestab.bus import Bus
from schemas import FusionState, MapUpdate, Navdata, OpsRequest, SimTruth, VisionPose
from tests.integration.conftest import service_processes, wait_until

pytestmark = pytest.mark.integration

BACK_S = 12.0  # [s] process start (imports, bus) + the next H.264 IDR (GOP 30: <= 1 s) + the first tracked frame


@pytest.fixture
def stack(router_endpoint: str, bus_factory: Callable[[str], Bus]) -> Iterator[Bus]:
    bus = bus_factory("tester")
    argvs = [["link", "--mock", "college-room", "--seed", "2", "--navdata-mode", "full"], ["fusion"], ["control"]]
    with service_processes(router_endpoint, argvs, bus, alive=("link", "fusion", "control"), alive_timeout_s=40):
        yield bus


def test_a_killed_vision_resumes_its_map(stack: Bus, router_endpoint: str, tmp_path: Path) -> None:
    bus = stack
    path = tmp_path / "vision-map.npz"
    vision = [["vision", "--resume-file", str(path)]]
    nav = bus.subscribe_latest("link/navdata", Navdata)
    truth = bus.subscribe_latest("sim/truth", SimTruth)
    state = bus.subscribe_latest("fusion/state", FusionState)
    pose = bus.subscribe_latest("vision/pose", VisionPose)
    poses = bus.subscribe_fifo("vision/pose", VisionPose, maxlen=10_000)
    maps = bus.subscribe_fifo("vision/map", MapUpdate, maxlen=1_000)
    with service_processes(router_endpoint, vision, bus, alive=("vision", "mapper"), alive_timeout_s=40) as (first,):
        wait_until(lambda: (n := nav.get()) is not None and n.ctrl_state_name == "LANDED", 20, "landed navdata")
        up = bus.request("takeoff", OpsRequest(verb="takeoff", timeout_s=15), timeout_s=16)
        assert up.ok, up.message
        wait_until(lambda: (t := truth.get()) is not None and t.T_world_body.position.z > 0.7, 10, "hover height")
        init = bus.request("init", OpsRequest(verb="init", timeout_s=40), timeout_s=41)
        assert init.ok, init.message
        wait_until(lambda: (p := pose.get()) is not None and p.quality == "good", 5, "good tracking")
        p = pose.get()
        assert p is not None
        reset_counter = p.reset_counter
        wait_until(lambda: (s := state.get()) is not None and s.vision_used, 10, "fusion using the visual pose")
        wait_until(path.exists, 5, "the map's checkpoint")  # written at once after the initialisation
        first.kill()  # SIGKILL: no clean stop, the checkpoint stays
        first.wait()
        wait_until(lambda: "mapper" not in bus.alive_services(0.5), 10, "the orphaned mapper to exit")
    assert path.exists(), "a killed vision must leave its checkpoint"
    while poses.get() is not None:
        pass
    while maps.get() is not None:
        pass
    t_start = time.monotonic()
    with service_processes(router_endpoint, vision, bus, alive=("vision", "mapper"), alive_timeout_s=40):
        seen: list[VisionPose] = []

        def good_again() -> bool:
            while (q := poses.get()) is not None:
                seen.append(q)
            return any(q.quality == "good" for q in seen)

        wait_until(good_again, BACK_S, "a good pose from the restarted vision")
        took = time.monotonic() - t_start
        good = next(q for q in seen if q.quality == "good")
        assert good.reset_counter == reset_counter and good.scale_status == "metric", good
        assert took <= BACK_S
        updates: list[MapUpdate] = []

        def snapshot_in_same_map() -> bool:
            while (u := maps.get()) is not None:
                updates.append(u)
            return any(u.reset_counter == reset_counter and len(u.point_ids) >= 50 for u in updates)

        wait_until(snapshot_in_same_map, 10, "the restarted mapper's map")
        wait_until(lambda: (s := state.get()) is not None and s.vision_used, 10, "fusion using vision again")
        s = state.get()
        assert s is not None and s.map_reset_counter == reset_counter  # the same alignment: no new map
        while (u := maps.get()) is not None:
            updates.append(u)
        assert not [u.event for u in updates if u.event in ("init", "reset", "init_failed")], updates
        while (q := poses.get()) is not None:
            seen.append(q)
        assert {q.reset_counter for q in seen if q.quality != "lost"} == {reset_counter}
    assert not path.exists(), "a clean stop removes the checkpoint"
