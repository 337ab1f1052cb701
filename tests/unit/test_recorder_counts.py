"""The recording count check on files written by the recorder's own MCAP sink: equal counts pass; a message
missing on either side, a gap in control/command's sequence, or a navdata sequence the counter did not see fail."""

from __future__ import annotations

from pathlib import Path

from schemas import ControlCommand, Navdata, codec, topics
from services.recorder.counts import check_counts, sequence_gaps, sequence_of, summary_counts
from services.recorder.record import McapSink

CMD = topics.key("ardrone", "control/command")
NAV = topics.key("ardrone", "link/navdata")


def _record(path: Path, cmd_seqs: list[int], nav_seqs: list[int], finish: bool = True) -> dict[str, list[int]]:
    """Write the messages; return the publish times a counter would have seen, per key."""
    seen: dict[str, list[int]] = {CMD: [], NAV: []}
    with path.open("wb") as f:
        sink = McapSink(f)
        t = 1_000_000_000
        for s in cmd_seqs:
            t += 1000
            sink.write(CMD, codec.encode(ControlCommand(hover=False, sequence=s, t_pub_ns=t, t_sample_ns=t)), t + 5)
            seen[CMD].append(t)
        for s in nav_seqs:
            t += 1000
            sink.write(NAV, codec.encode(Navdata(sequence=s, t_pub_ns=t, t_sample_ns=t)), t + 5)
            seen[NAV].append(t)
        if finish:
            sink.finish()
        else:
            sink.flush()
    return seen


def test_equal_counts_pass_from_the_summary(tmp_path: Path) -> None:
    seen = _record(tmp_path / "a.mcap", [1, 2, 3, 4], [10, 11, 13])  # the drone skipped 12: allowed on navdata
    assert summary_counts(tmp_path / "a.mcap") == {CMD: 4, NAV: 3}
    nav_seen = [(t, s) for t, s in zip(seen[NAV], [10, 11, 13], strict=True)]
    cmd_seen = [(t, s) for t, s in zip(seen[CMD], [1, 2, 3, 4], strict=True)]
    r = check_counts(tmp_path / "a.mcap", seen, {NAV: nav_seen, CMD: cmd_seen})
    assert r.ok and r.source == "summary" and r.complete, r.failures()
    nav = next(k for k in r.keys if k.key == NAV)
    assert nav.sequence_gaps == 1 and nav.ok


def test_a_missing_message_fails_on_either_side(tmp_path: Path) -> None:
    seen = _record(tmp_path / "a.mcap", [1, 2, 3], [])
    r = check_counts(tmp_path / "a.mcap", {CMD: seen[CMD][:-1]})
    assert not r.ok and r.failures() == [f"{CMD}: recorded 3, seen 2"]
    r = check_counts(tmp_path / "a.mcap", {CMD: [*seen[CMD], seen[CMD][-1] + 1]})
    assert not r.ok


def test_a_gap_in_the_command_sequence_fails(tmp_path: Path) -> None:
    seen = _record(tmp_path / "a.mcap", [1, 2, 4, 5], [])  # command 3 never reached anyone
    r = check_counts(tmp_path / "a.mcap", seen)
    row = next(k for k in r.keys if k.key == CMD)
    assert row.recorded == row.seen == 4 and row.sequence_gaps == 1 and not r.ok


def test_navdata_sequences_must_match_the_counter(tmp_path: Path) -> None:
    seen = _record(tmp_path / "a.mcap", [], [1, 2, 3])
    wrong = [(t, s) for t, s in zip(seen[NAV], [1, 2, 4], strict=True)]
    assert not check_counts(tmp_path / "a.mcap", seen, {NAV: wrong}).ok


def test_window_and_a_file_cut_short(tmp_path: Path) -> None:
    seen = _record(tmp_path / "b.mcap", [1, 2, 3, 4, 5, 6], [], finish=False)  # a crashed recorder: no summary
    assert summary_counts(tmp_path / "b.mcap") is None
    r = check_counts(tmp_path / "b.mcap", seen)
    assert r.ok and r.source == "messages" and not r.complete
    window = (seen[CMD][2], seen[CMD][4])
    w = check_counts(tmp_path / "b.mcap", {CMD: seen[CMD][2:]}, window_ns=window)  # the counter started late
    assert w.ok and w.recorded_total == 3
    assert not check_counts(tmp_path / "b.mcap", {CMD: seen[CMD][3:]}, window_ns=window).ok  # started too late


def test_sequence_helpers() -> None:
    assert sequence_gaps([1, 2, 5, 6, 1, 3]) == 3  # 3, 4 missing; restart at 1; 2 missing
    assert sequence_of(b"\xff\x00garbage") is None
    assert sequence_of(codec.encode(ControlCommand(sequence=7))) == 7
