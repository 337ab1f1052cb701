"""services/control/resume.py: the hand-off note of a control process to its restarted successor — round trip,
freshness, the hold it asks (at the target in the same fusion frame, here in another), bad notes ignored."""

from __future__ import annotations

import json

import pytest

from schemas.fusion_state import FusionState
from services.control.resume import RESUME_WITHIN_S, ResumeNote, read_note, remove_note, write_note

NS = 1_000_000_000
T0 = 1_700_000_000 * NS
NOTE = ResumeNote(T0, "hold", 0.5, -0.25, 1.1, 0.3, reset_counter=2)


def test_round_trip_and_remove(tmp_path) -> None:
    path = tmp_path / "note.json"
    assert read_note(path) is None
    write_note(path, NOTE)
    assert read_note(path) == NOTE
    assert not (tmp_path / "note.json.tmp").exists()  # written through a rename
    remove_note(path)
    remove_note(path)  # twice: no error
    assert read_note(path) is None


def test_freshness_window() -> None:
    assert NOTE.fresh(T0 + NS)
    assert NOTE.fresh(T0 + int(RESUME_WITHIN_S * NS))
    assert not NOTE.fresh(T0 + int((RESUME_WITHIN_S + 0.1) * NS))
    assert not NOTE.fresh(T0 - 5 * NS)  # from the future: another clock, not ours
    assert NOTE.age_s(T0 + 3 * NS) == pytest.approx(3.0)


def test_the_hold_asked_depends_on_the_fusion_frame() -> None:
    same = NOTE.request(FusionState(reset_counter=2))
    assert same.verb == "hold" and (same.x, same.y, same.z, same.yaw) == (0.5, -0.25, 1.1, 0.3)
    other = NOTE.request(FusionState(reset_counter=3))  # fusion re-based: the target means nothing now
    assert other.verb == "hold" and (other.x, other.y, other.z, other.yaw) == (None, None, None, None)
    assert NOTE.request(None).x is None


@pytest.mark.parametrize(
    "text",
    [
        "not json",
        json.dumps({"t_ns": 1, "program": "hold"}),  # fields missing
        json.dumps({"t_ns": 1, "program": "init", "x": 0, "y": 0, "z": 1, "yaw": 0, "reset_counter": 0}),
        json.dumps({"t_ns": 1, "program": "hold", "x": "nan", "y": 0, "z": 1, "yaw": 0, "reset_counter": 0}),
    ],
)
def test_bad_notes_are_ignored(tmp_path, text: str) -> None:
    path = tmp_path / "note.json"
    path.write_text(text)
    assert read_note(path) is None
