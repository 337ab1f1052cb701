"""services/eval/faults.py's `recovery`: when control is back in its own loop after a fault (a steady second of it),
and how later lapses out of the loop are counted, and what fails a hold row."""

from __future__ import annotations

import math

import pytest

from services.eval.faults import LAPSE_MAX_S, PLANS, FaultRow, _judge, recovery

S = 1_000_000_000
T0 = 1_700_000_000 * S
TICK = S // 30  # control's status rate


def _ticks(t0_s: float, t1_s: float, ok: bool) -> list[tuple[int, bool]]:
    n = round((t1_s - t0_s) * 30)
    return [(T0 + int(t0_s * S) + i * TICK, ok) for i in range(n)]


def test_never_left_the_loop() -> None:
    assert recovery(_ticks(0, 5, True), T0) == (0.0, 0, 0.0)


def test_back_after_a_hover() -> None:
    samples = _ticks(0, 0.5, False) + _ticks(0.5, 5, True)
    rec, lapses, longest = recovery(samples, T0)
    assert rec == pytest.approx(0.5, abs=1e-6) and lapses == 0 and longest == 0.0


def test_a_short_good_run_inside_the_hover_is_not_the_recovery() -> None:
    samples = _ticks(0, 0.5, False) + _ticks(0.5, 0.8, True) + _ticks(0.8, 1.5, False) + _ticks(1.5, 6, True)
    rec, lapses, _ = recovery(samples, T0)
    assert rec == pytest.approx(1.5, abs=1e-6) and lapses == 0


def test_a_later_stale_tick_is_a_lapse_not_a_late_recovery() -> None:
    samples = _ticks(0, 0.3, False) + _ticks(0.3, 4, True) + [(T0 + 4 * S, False)] + _ticks(4.05, 8, True)
    rec, lapses, longest = recovery(samples, T0)
    assert rec == pytest.approx(0.3, abs=1e-6)
    assert lapses == 1 and longest == pytest.approx(0.05, abs=1e-6)


def test_samples_before_the_end_are_ignored_and_none_after_is_nan() -> None:
    samples = [(T0 - S, False), *_ticks(0, 2, True)]
    assert recovery(samples, T0)[0] == 0.0
    assert math.isnan(recovery(_ticks(0, 2, True), T0 + 10 * S)[0])
    assert math.isnan(recovery(_ticks(0, 3, False), T0)[0])  # never back


def test_a_good_run_that_lasts_to_the_end_of_the_data_counts() -> None:
    rec, _, _ = recovery(_ticks(0, 2, False) + _ticks(2, 2.5, True), T0)
    assert rec == pytest.approx(2.0, abs=1e-6)


def _row(**kw: object) -> FaultRow:
    base: dict[str, object] = {"worst_m": 0.05, "recovered_s": 0.2, "detected_by": "link-rate"}
    base.update(kw)
    return FaultRow("navdata-loss", **base)  # type: ignore[arg-type]


def test_judge_fails_a_long_lapse_but_not_a_tick() -> None:
    plan = PLANS["navdata-loss"]
    assert plan.expect == "hold"
    row = _row(lapses=1, longest_lapse_s=0.04)
    _judge(plan, row)
    assert row.ok, row.message
    row = _row(lapses=40, longest_lapse_s=LAPSE_MAX_S + 1.0)
    _judge(plan, row)
    assert not row.ok and "left the hold again" in row.message
