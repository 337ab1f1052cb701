"""`dronestab bench flood`'s measures without the stack: state→command pairing and command sequence gaps."""

from __future__ import annotations

import pytest

from dronestab.bench.flood import FloodOptions, sequence_gaps, state_to_command_latencies_ms
from schemas import ControlCommand, FusionState

MS = 1_000_000


def test_each_command_is_paired_with_the_newest_state_before_its_sample_time() -> None:
    states = [FusionState(t_pub_ns=t * MS, t_sample_ns=t * MS) for t in (100, 110, 120)]
    commands = [
        ControlCommand(hover=False, t_sample_ns=111 * MS, t_pub_ns=113 * MS),  # answers the 110 ms state: 3 ms
        ControlCommand(hover=False, t_sample_ns=125 * MS, t_pub_ns=126 * MS),  # the 120 ms state: 6 ms
        ControlCommand(hover=True, t_sample_ns=125 * MS, t_pub_ns=126 * MS),  # hover: not the loop
        ControlCommand(hover=False, t_sample_ns=99 * MS, t_pub_ns=101 * MS),  # before any state: unpaired
    ]
    assert state_to_command_latencies_ms(states, commands) == pytest.approx([3.0, 6.0])
    assert state_to_command_latencies_ms([], commands) == []


def test_sequence_gaps_and_steps_back() -> None:
    assert sequence_gaps([1, 2, 3, 4]) == (0, 0)
    assert sequence_gaps([1, 2, 5, 6]) == (2, 0)
    assert sequence_gaps([5, 6, 1, 2]) == (0, 1)


def test_options_are_checked() -> None:
    with pytest.raises(ValueError, match="rate"):
        FloodOptions(rate_hz=0.0)
    with pytest.raises(ValueError, match="processes"):
        FloodOptions(processes=0)
