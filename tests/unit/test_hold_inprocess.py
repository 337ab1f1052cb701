"""The paper's hold experiment in one process (services/eval/hold_inprocess.py): simulator, oracle pose, the real
fusion core and controller. A golden-style check of the closed loop (it holds, the push happened, the filter stays
near truth) and of the fusion's reacquire rule on a seed whose oracle loses a burst of frames during the push."""

from __future__ import annotations

import dataclasses

import pytest

from services.eval.hold_inprocess import InprocessOptions, run_hold
from services.fusion.config import FusionConfig


def test_the_closed_loop_holds_after_a_push_and_the_filter_follows_it() -> None:
    r = run_hold(0, InprocessOptions(duration_s=8.0))
    assert r.ok, r.message
    assert 0.15 <= r.max_excursion_m <= 0.30, r.max_excursion_m  # the 20 cm push really moved the drone
    assert r.error_after_m < 0.06, r.error_after_m  # back at the hold point 8 s later
    assert r.settle_s < 4.0, r.settle_s
    assert r.filter_rms_m < 0.03, r.filter_rms_m
    # deterministic for a seed
    again = run_hold(0, InprocessOptions(duration_s=8.0))
    assert again.error_after_m == pytest.approx(r.error_after_m, abs=1e-12)


def test_reacquiring_vision_through_an_inflated_update_shortens_the_filters_error_after_a_burst() -> None:
    """Seed 1: the oracle drops ~11 frames right after the push. Without the accelerometer (navdata_accel off, e.g.
    demo-mode navdata) the estimate runs 7–10 cm from the truth on navdata alone and the returning poses are all
    outside the gate: with `reacquire_inflated` the agreeing poses are taken back after `reacquire_frames`, without
    it only by the re-base after `vision_reset_frames` (measured: filter RMS 33 mm against 46 mm over the 5 s after
    the push). With the accelerometer the hand's force is measured, the estimate stays inside the gate through the
    burst and neither rule is needed (31 mm, hold RMS 69 mm against 78 mm). Both figures were measured with the
    wind's random walk at 0.1 m/s/√s and the disturbance's σ at 0.04 m/s², pinned here: at the default 0.3 the wind
    state takes up the hand's push and the navdata-only estimate stays inside the gate even without the
    accelerometer (27 mm with the rule or without); the default σ_d 0.08 does the same (30 mm either way). The
    adaptive visual noise (vision_noise.py) is off here too: it lets the returning poses in by itself (37 mm without
    the rule, 30 with it)."""
    slow_wind = FusionConfig(wind_process_noise_m_s_sqrt_s=0.1, disturbance_sigma_m_s2=0.04, navdata_accel=False,
                             vision_noise_adapt=False)  # fmt: skip
    on = run_hold(1, InprocessOptions(duration_s=5.0, fusion=dataclasses.replace(slow_wind, reacquire_inflated=True)))
    off = run_hold(1, InprocessOptions(duration_s=5.0, fusion=dataclasses.replace(slow_wind, reacquire_inflated=False)))
    assert on.ok and off.ok
    assert on.filter_rms_m < 0.8 * off.filter_rms_m, (on.filter_rms_m, off.filter_rms_m)
    assert on.rms_m < off.rms_m
    acc = run_hold(1, InprocessOptions(duration_s=5.0, fusion=dataclasses.replace(slow_wind, navdata_accel=True)))
    assert acc.ok and acc.filter_rms_m <= on.filter_rms_m and acc.rms_m < 0.95 * on.rms_m, (acc.filter_rms_m, acc.rms_m)
    fast_wind = run_hold(1, InprocessOptions(duration_s=5.0, fusion=FusionConfig(navdata_accel=False)))
    assert fast_wind.ok and fast_wind.filter_rms_m < on.filter_rms_m, (fast_wind.filter_rms_m, on.filter_rms_m)
