"""A restarted fusion resumes from its predecessor's note (services/fusion/resume.py): on a simulated flight, a core
killed mid-flight (its note kept), 1.2 s of inputs missed, a new core started from the note — same world frame and
reset_counter, uncertain position (control's covariance rule hovers) until the visual poses re-take it, then
centimetre-accurate again; without the note (or with a stale one) it starts a new world instead. And the note file:
written atomically, read back equal, malformed ones refused."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from schemas.fusion_state import FusionState
from services.fusion.config import FusionConfig
from services.fusion.core import FusionCore
from services.fusion.resume import FusionNote, read_note, remove_note, write_note
from services.fusion.simdata import SimRun, feed, simulate

KILL_AFTER_VISION_S = 6.0  # [s] the first process runs this long on vision
GAP_S = 1.2  # [s] inputs nobody received (the supervisor's restart)
CONTROL_TRACE_BOUND_M2 = 0.25  # ControlConfig().safety.max_position_cov_trace_m2


@pytest.fixture(scope="module")
def flight() -> SimRun:
    return simulate(12.0, seed=2)


def _truth_xy(run: SimRun, t_ns: int) -> np.ndarray:
    i = int(np.searchsorted(run.truth_t_ns, t_ns))
    return run.truth_position[min(i, len(run.truth_t_ns) - 1), :2]


def _split(run: SimRun) -> tuple[int, int]:
    kill = run.vision_start_ns + int(KILL_AFTER_VISION_S * 1e9)
    return kill, kill + int(GAP_S * 1e9)


def _trace(st: FusionState) -> float:
    c = np.asarray(st.covariance).reshape(10, 10)
    return float(c[0, 0] + c[1, 1] + c[2, 2])


def _restart(run: SimRun, note: FusionNote | None, cfg: FusionConfig | None = None) -> list[tuple[int, FusionState]]:
    """A new core from `note` fed from the end of the gap on; its state after every input, by arrival."""
    _, back = _split(run)
    core = FusionCore(cfg or FusionConfig(), resume=note)
    out = []
    for arrival, kind, msg in run.events:
        if arrival < back:
            continue
        feed(core, [(arrival, kind, msg)])
        if core.initialised:
            out.append((arrival, core.state_at(arrival)))
    return out


def _first_life(run: SimRun) -> tuple[FusionCore, FusionNote]:
    kill, _ = _split(run)
    core = FusionCore(FusionConfig())
    feed(core, run.events, until_ns=kill)
    note = core.note(kill)
    assert note is not None
    return core, note


def test_resumed_fusion_keeps_the_frame_and_waits_for_vision_before_it_is_trusted(flight: SimRun) -> None:
    old, note = _first_life(flight)
    old_rc = old.state_at(note.t_ns).reset_counter
    states = _restart(flight, note)
    assert all(st.reset_counter == old_rc for _, st in states)  # no frame jump for control to carry targets over
    before = [st for _, st in states if not st.vision_used]
    assert before, "the new process must not claim vision before it fused a pose"
    assert all(_trace(st) > CONTROL_TRACE_BOUND_M2 for st in before)  # control's safety rule hovers meanwhile
    assert all(not st.T_map_cam for st in before)  # and the tracker gets no prior from the drifted position
    used = [(t, st) for t, st in states if st.vision_used]
    assert used and used[0][0] - states[0][0] < 0.5e9  # re-acquired through the gate within 0.5 s
    late = [(t, st) for t, st in used if t > used[0][0] + 1e9]
    err = [np.hypot(*(np.array([st.state.x, st.state.y]) - _truth_xy(flight, st.t_sample_ns))) for _, st in late]
    assert max(err) < 0.03, max(err)  # and centimetre-accurate in the old world frame
    assert all(_trace(st) < 0.01 for _, st in late)
    assert all(st.T_map_cam and st.map_reset_counter == note.map_reset_counter for _, st in late)


def test_a_late_pose_rewinding_past_the_first_navdata_resumes_again(flight: SimRun) -> None:
    """The new process hears a pose first, then navdata, then a pose sampled between the two (vision is ~135 ms
    late, navdata ~60 ms): the rewind restores the filter from before its first navdata and replays it — from the
    note again, not as a new world (measured in `eval faults`: a reset 1 → 0 → 1 and the hold carried away)."""
    old, note = _first_life(flight)
    _, back = _split(flight)
    after = [e for e in flight.events if e[0] >= back]
    events = after[next(i for i, e in enumerate(after) if e[1] == "vision") :]  # a pose is the first input heard
    first_nav = next(i for i, e in enumerate(events) if e[1] == "navdata")
    first_vis = 0
    nav_t = events[first_nav][2].t_sample_ns
    late = next(e for e in events[first_nav + 1 :] if e[1] == "vision")
    assert events[first_vis][2].t_sample_ns < late[2].t_sample_ns < nav_t
    core = FusionCore(FusionConfig(), resume=note)
    feed(core, [events[first_vis], events[first_nav], late])
    assert core.delayed.stats.late >= 1  # the rewind happened
    assert core.filter.logic.resumed
    assert core.state_at(late[0]).reset_counter == old.state_at(note.t_ns).reset_counter


def test_without_a_note_a_new_world_starts_at_the_first_navdata(flight: SimRun) -> None:
    _, note = _first_life(flight)
    fresh = _restart(flight, None)
    first = fresh[0][1]
    assert first.state.x == 0.0 and first.state.y == 0.0  # the new world's origin: the old hold target means nothing
    stale = dataclasses.replace(note, t_filter_ns=note.t_filter_ns - int(10e9))  # older than resume_within_s
    assert _restart(flight, stale)[0][1].state.x == 0.0
    never = _restart(flight, note, dataclasses.replace(FusionConfig(), resume_within_s=0.0))
    assert never[0][1].state.x == 0.0


def test_the_note_file_round_trips_and_bad_files_are_refused(tmp_path: Path, flight: SimRun) -> None:
    _, note = _first_life(flight)
    path = tmp_path / "fusion-resume.json"
    write_note(path, note)
    assert read_note(path) == note
    assert not (tmp_path / "fusion-resume.json.tmp").exists()
    raw = json.loads(path.read_text())
    for broken in ({**raw, "x": raw["x"][:5]}, {**raw, "scale": -1.0}, {k: v for k, v in raw.items() if k != "var"}):
        path.write_text(json.dumps(broken))
        assert read_note(path) is None
    path.write_text("{not json")
    assert read_note(path) is None
    remove_note(path)
    assert read_note(path) is None
    remove_note(path)  # removing twice is fine


def test_no_note_before_a_visual_map(flight: SimRun) -> None:
    core = FusionCore(FusionConfig())
    feed(core, flight.events, until_ns=flight.vision_start_ns - int(0.2e9))
    assert core.initialised and core.note(flight.vision_start_ns) is None
