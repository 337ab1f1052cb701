"""A restarted control resumes the hold of the process before it (services/control/resume.py), on a real Zenoh bus:
a holding service keeps its note and removes it on a clean stop; a service started on a fresh note holds the note's
target without any operator request (or here, when fusion's frame changed since); a stale note is not resumed."""

from __future__ import annotations

import dataclasses
import time

import pytest

from schemas.base import now_ns
from schemas.control_status import ControlStatus
from schemas.ops import OpsRequest
from services.control.config import ControlConfig
from services.control.resume import RESUME_WITHIN_S, ResumeNote, read_note, write_note
from services.control.service import ControlService
from tests.integration.conftest import wait_until
from tests.integration.test_control_service import Feeder

pytestmark = pytest.mark.integration


@pytest.fixture
def start_control(bus_factory, tmp_path):
    started: list[ControlService] = []

    def start(note: ResumeNote | None = None) -> tuple[ControlService, object]:
        path = tmp_path / "control-resume.json"
        if note is not None:
            write_note(path, note)
        svc = ControlService(ControlConfig(), bus_factory(f"control{len(started)}"), resume_file=path)
        svc.start()
        started.append(svc)
        return svc, path

    yield start
    for svc in started:
        svc.stop()


def _holding(svc: ControlService) -> ControlStatus | None:
    st = svc.last_status
    return st if st is not None and st.mode == "hold" and not st.hovering_reason else None


def test_a_holding_control_keeps_a_note_and_removes_it_on_a_clean_stop(start_control, bus_factory) -> None:
    tester = bus_factory("tester")
    svc, path = start_control()
    with Feeder(tester) as feed:
        feed.x = 0.3
        wait_until(lambda: svc.ticks > 10, 5.0, "ticks on fusion states")
        assert read_note(path) is None  # idle: nothing to resume
        assert tester.request("hold", OpsRequest(verb="hold", timeout_s=2.0), timeout_s=3.0).ok
        wait_until(lambda: read_note(path) is not None, 3.0, "the note")
        note = read_note(path)
        assert note is not None and note.program == "hold" and note.x == pytest.approx(0.3) and note.fresh(now_ns())
        svc.stop()
    assert not path.exists()


def test_a_restarted_control_resumes_the_hold_at_the_note_target(start_control, bus_factory) -> None:
    tester = bus_factory("tester")
    with Feeder(tester) as feed:  # the drone flies, 5 cm from where the dead process held it
        feed.x = 0.05
        svc, path = start_control(ResumeNote(now_ns() - 1_000_000_000, "hold", 0.0, 0.0, 1.0, 0.0, reset_counter=0))
        wait_until(lambda: _holding(svc) is not None, 5.0, "the hold resumed without a request")
        st = _holding(svc)
        assert st is not None and st.target is not None and st.target.x == pytest.approx(0.0)
        assert st.error_xy == pytest.approx(0.05, abs=0.01)
        wait_until(lambda: (n := read_note(path)) is not None and n.age_s(now_ns()) < 0.9, 3.0, "the note, ours now")


def test_another_fusion_frame_holds_here_and_a_stale_note_is_not_resumed(start_control, bus_factory) -> None:
    tester = bus_factory("tester")
    with Feeder(tester) as feed:
        feed.x = 0.2
        moved = ResumeNote(now_ns(), "goto", 1.0, 1.0, 1.0, 0.0, reset_counter=5)  # fusion's counter is 0
        svc, _ = start_control(moved)
        wait_until(lambda: _holding(svc) is not None, 5.0, "a hold resumed")
        st = _holding(svc)
        assert st is not None and st.target is not None and st.target.x == pytest.approx(0.2)  # here
        svc.stop()
        old = dataclasses.replace(moved, reset_counter=0, t_ns=now_ns() - int((RESUME_WITHIN_S + 1) * 1e9))
        svc2, path = start_control(old)
        wait_until(lambda: svc2.ticks > 15, 5.0, "ticks")
        time.sleep(0.3)  # a resumed hold would have shown by now (it is asked on the first tick)
        assert svc2.last_status is not None and svc2.last_status.mode == "idle"
        assert not path.exists()  # given up: removed
