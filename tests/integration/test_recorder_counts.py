"""The recording count check on a live run: `dronestab record` beside a separate counting subscriber while the mock
link (`link --mock college-room --oracle-vision`), fusion and control take off and hold; the MCAP summary's
per-key counts must equal what the counter saw, and control/command's sequence must have no gap in the file.

Both listeners are up before the first publisher starts and stop after the last one has exited, so whole-run counts
compare exactly; the windowed comparison (`dronestab eval record-check`'s) is checked on the same data. Every wait
is on an event or a condition (messages counted, the counter going quiet, processes exiting), never a fixed sleep."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import pytest

from dronestab.bus import Bus
from schemas import ControlStatus, Navdata, OpsRequest, topics
from services.recorder.counts import BusCounter, check_counts, format_report, summary_counts
from tests.integration.conftest import service_processes, wait_until

pytestmark = pytest.mark.integration

COMMANDS_WANTED = 200  # control/command messages (~30 Hz: several seconds of holding) before the run stops
KEYS_EXPECTED = ("link/navdata", "link/status", "fusion/state", "control/command", "control/status", "sim/truth")


def _quiet(counter: BusCounter, still_s: float, timeout_s: float) -> None:
    """Wait until the counter has seen nothing new for `still_s` (the last messages have arrived), bounded."""
    deadline = time.monotonic() + timeout_s
    last, since = counter.total, time.monotonic()
    while time.monotonic() - since < still_s:
        assert time.monotonic() < deadline, "the bus never went quiet after the services stopped"
        time.sleep(0.05)
        if counter.total != last:
            last, since = counter.total, time.monotonic()


def test_recording_holds_every_message_the_bus_carried(
    router_endpoint: str, bus_factory: Callable[[str], Bus], tmp_path: Path
) -> None:
    bus = bus_factory("tester")
    counter_bus = bus_factory("counter")  # its own session: a subscriber separate from the recorder's and the test's
    mcap = tmp_path / "run.mcap"
    with service_processes(router_endpoint, [["record", str(mcap)]], bus, alive=["recorder"]) as (recorder,):
        counter = BusCounter(counter_bus.session, f"{topics.PREFIX}/ardrone/**")
        link = ["link", "--mock", "college-room", "--seed", "2", "--oracle-vision", "--no-video"]
        with service_processes(router_endpoint, [link, ["fusion"], ["control"]], bus):
            nav = bus.subscribe_latest("link/navdata", Navdata)
            status = bus.subscribe_latest("control/status", ControlStatus)
            wait_until(lambda: (n := nav.get()) is not None and n.ctrl_state_name == "LANDED", 20, "landed navdata")
            up = bus.request("takeoff", OpsRequest(verb="takeoff", timeout_s=15), timeout_s=16)
            assert up.ok, up.message

            def ask_hold() -> bool:
                return bus.request("hold", OpsRequest(verb="hold", timeout_s=3), timeout_s=4).ok

            wait_until(ask_hold, 15, "control accepting ops/hold", interval=0.2)
            wait_until(lambda: (s := status.get()) is not None and s.mode == "hold", 5, "holding")
            n0 = len(counter.stamps().get(topics.key("ardrone", "control/command"), []))
            wait_until(
                lambda: len(counter.stamps().get(topics.key("ardrone", "control/command"), [])) >= n0 + COMMANDS_WANTED,
                20,
                f"{COMMANDS_WANTED} more control/command messages",
                interval=0.1,
            )
        _quiet(counter, 0.5, 10.0)  # every publisher has exited: what is in flight arrives
        counter.close()
    assert recorder.returncode == 0, "the recorder reported lost messages or failed"

    summary = summary_counts(mcap)
    assert summary is not None, "the recording has no summary"
    seen = counter.stamps()
    for rel in KEYS_EXPECTED:
        assert summary.get(topics.key("ardrone", rel), 0) > 0, f"nothing recorded on {rel}"
    report = check_counts(mcap, seen, counter.sequences())
    assert report.source == "summary" and report.complete
    assert report.ok, format_report(report)
    cmd = next(k for k in report.keys if k.key.endswith("/control/command"))
    assert cmd.sequence_gaps == 0 and cmd.recorded >= COMMANDS_WANTED
    nav_row = next(k for k in report.keys if k.key.endswith("/link/navdata"))
    assert nav_row.sequence_gaps >= 0 and nav_row.sequences_match

    # The windowed comparison (a counter that did not listen to the whole run) agrees on the same data.
    stamps = sorted(t for v in seen.values() for t in v)
    window = (stamps[len(stamps) // 4], stamps[3 * len(stamps) // 4])
    windowed = check_counts(mcap, seen, counter.sequences(), window)
    assert windowed.ok and windowed.source == "messages", format_report(windowed)
    assert 0 < windowed.recorded_total < report.recorded_total

    # And the check fails when one message is missing on either side.
    key = topics.key("ardrone", "control/command")
    short = {**seen, key: seen[key][:-1]}
    broken = check_counts(mcap, short, counter.sequences())
    assert not broken.ok and any(key in f for f in broken.failures())
