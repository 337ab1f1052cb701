"""Several drones in one rerun recording: `dronestab view --drone-id d2 --drone-id d3` (a list) or `--all`.

Role and threads: one Zenoh session, the first drone's `Bus`; every other drone gets a `Bus.sibling` on it, so each
drone sees its own `alive/viewer` token and the viewer subscribes under each drone's own prefix only. One `Bridge`
per drone logs under `<drone_id>/` (`blueprint.drone_prefix`: `d2/world/truth/body`, `d3/world/truth/body`), each on
its own logging thread: rerun's time cursor is per thread, so the drones' sample times never mix. The caller's
thread (`DronesViewer.run`) only adds drones and waits for the end.

`--all` (`drone_ids=None`) finds the drones on the bus: every drone's link publishes `link/status` about once a
second, so a subscriber on `dronestab/*/link/status` (its callback only queues the id) adds a bridge for each new
drone id and re-sends the blueprint with one tab per drone. Nothing is special to two drones; the cost is one
bridge (subscriptions + a logging thread) per drone, ~10-20 % of a core each with video (bridge.py).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Final

import rerun as rr
import zenoh

from dronestab.bus import Bus
from schemas import topics
from services.viewer import blueprint as bp
from services.viewer.bridge import Bridge, BridgeStats, Sinks, ViewerConfig, close_sinks, start_sinks, summary_line

ALL_NAME: Final = "all"  # the recording's name with --all


@dataclass
class _Drone:
    bus: Bus
    bridge: Bridge
    thread: threading.Thread
    stats: list[BridgeStats] = field(default_factory=list)  # the bridge's result, once its thread ends


class DronesViewer:
    """One recording, one bridge per drone. `add(id)` from the owning thread; `watch_bus()` for --all; `run()`."""

    def __init__(
        self,
        home: Bus,
        rec: rr.RecordingStream,
        cfg: ViewerConfig | None,
        stop: threading.Event,
        duration_s: float | None,
    ) -> None:
        self.home = home
        self.rec = rec
        self.cfg = cfg
        self.stop = stop
        self.deadline = None if duration_s is None else time.monotonic() + duration_s
        self.drones: dict[str, _Drone] = {}
        self._found: queue.Queue[str] = queue.Queue()
        self._watch: zenoh.Subscriber[None] | None = None

    def add(self, drone_id: str) -> bool:
        """Start logging one drone under `<drone_id>/`; False if it is logged already."""
        topics.validate_drone_id(drone_id)
        if drone_id in self.drones:
            return False
        home_free = drone_id == self.home.drone_id and all(d.bus is not self.home for d in self.drones.values())
        bus = self.home if home_free else self.home.sibling(drone_id)
        bridge = Bridge(bus, self.rec, self.cfg, entity_root=bp.drone_prefix(drone_id))
        bridge.subscribe()
        drone = _Drone(bus, bridge, threading.Thread(target=lambda: None))
        left = None if self.deadline is None else max(self.deadline - time.monotonic(), 0.0)
        drone.thread = threading.Thread(
            target=lambda: drone.stats.append(bridge.run(self.stop, left)), name=f"viewer-{drone_id}", daemon=True
        )
        self.drones[drone_id] = drone
        drone.thread.start()
        self.rec.send_blueprint(bp.drones_blueprint(list(self.drones)))
        return True

    def watch_bus(self) -> None:
        """--all: queue every drone id whose link publishes `link/status` (the callback only queues)."""

        def on_status(sample: zenoh.Sample) -> None:
            parts = str(sample.key_expr).split("/")
            if len(parts) >= 2:
                self._found.put(parts[1])

        self._watch = self.home.session.declare_subscriber(f"{topics.PREFIX}/*/{topics.LINK_STATUS}", on_status)

    def run(self, say: Callable[[str], None]) -> dict[str, tuple[Bridge, BridgeStats]]:
        """Until stop or the deadline: add the drones found on the bus. Then wait for every bridge to drain."""
        while not self.stop.is_set() and (self.deadline is None or time.monotonic() < self.deadline):
            try:
                drone_id = self._found.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                if self.add(drone_id):
                    say(f"viewer: found drone {drone_id} on the bus: logging it under /{bp.drone_prefix(drone_id)}/")
            except ValueError:  # a key that is not a drone id (foreign publisher): ignore it
                continue
        self.stop.set()  # the bridges stop at the same moment (their own deadlines are the same)
        if self._watch is not None:
            self._watch.undeclare()
        out: dict[str, tuple[Bridge, BridgeStats]] = {}
        for drone_id, d in self.drones.items():
            d.thread.join()
            if d.stats:
                out[drone_id] = (d.bridge, d.stats[0])
        return out

    def close(self) -> None:
        """Close the siblings' declarations (the home bus is its caller's)."""
        for d in self.drones.values():
            if d.bus is not self.home:
                d.bus.close()


def run_drones_viewer(
    home: Bus,
    drone_ids: Sequence[str] | None,
    sinks: Sinks,
    cfg: ViewerConfig | None = None,
    *,
    duration_s: float | None = None,
    stop: threading.Event | None = None,
    say: Callable[[str], None] = print,
) -> int:
    """`dronestab view` of several drones (`drone_ids`, or None: every drone found on the bus) into one recording,
    each under `<drone_id>/`; prints one summary line per drone."""
    ids = list(dict.fromkeys(drone_ids or ()))  # in order, once each
    for d in ids:
        topics.validate_drone_id(d)
    rec, web = start_sinks("+".join(ids) or ALL_NAME, sinks, say, bp.drones_blueprint(ids))
    viewer = DronesViewer(home, rec, cfg, stop or threading.Event(), duration_s)
    try:
        for d in ids:
            viewer.add(d)
        if drone_ids is None:
            viewer.watch_bus()
            say("viewer: --all: every drone whose link publishes link/status is logged under /<drone id>/")
        results = viewer.run(say)
    finally:
        viewer.stop.set()
        close_sinks(rec, web)
        viewer.close()
    for drone_id, (bridge, st) in results.items():
        say(f"viewer {drone_id}: {summary_line(bridge, st)}")
    if not results:
        say("viewer: no drone logged")
    return 0
