"""`dronestab eval soak`'s pieces without the stack: windows, per-window statistics, memory growth, the trend test,
RSS of a process tree from /proc, and the services it starts."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from services.eval.soak import (
    Sample,
    SoakOptions,
    Window,
    battery_endurance_s,
    growth,
    product_growth,
    stack_specs,
    summarise_windows,
    tree_rss_kb,
    trend_test,
    vm_rss_kb,
    window_edges,
)


def test_windows_are_five_minutes_or_a_sixth_of_a_short_run() -> None:
    assert SoakOptions(minutes=30).window_s == 300.0
    assert SoakOptions(minutes=60).window_s == 300.0
    assert SoakOptions(minutes=2).window_s == 20.0
    assert window_edges(120.0, 20.0) == [(0, 20), (20, 40), (40, 60), (60, 80), (80, 100), (100, 120.0)]
    assert window_edges(1830.0, 300.0)[-1] == (1500, 1830.0)  # a short remainder joins the last window
    assert len(window_edges(1990.0, 300.0)) == 7
    assert SoakOptions(minutes=2).effective_warmup_s == 10.0  # never more than half the first window


def test_bad_options_are_refused() -> None:
    with pytest.raises(ValueError, match="mode"):
        SoakOptions(mode="onboard")
    with pytest.raises(ValueError, match="minutes"):
        SoakOptions(minutes=0.1)
    with pytest.raises(ValueError, match="push period"):
        SoakOptions(push_every_min=0.1)


def test_window_statistics_memory_and_map() -> None:
    t = np.arange(0.0, 60.0, 0.01)
    err = np.where(t < 30.0, 0.02, 0.04)
    samples = [Sample(s, {"a": 1024 * (100 + int(s))}, 0, 10 + int(s), 2) for s in np.arange(0.0, 61.0, 10.0)]
    samples[0].rss_kb = {"a": 1024 * 500}  # a start-up spike, inside the warm-up
    ticks = [(float(x), x < 50) for x in range(60)]
    ws = summarise_windows(window_edges(60.0, 30.0), t, err, samples, ticks, warmup_s=5.0)
    assert [w.error_p50_m for w in ws] == pytest.approx([0.02, 0.04])
    assert ws[0].error_n == 3000 and ws[1].error_max_m == pytest.approx(0.04)
    assert ws[0].rss_mb == pytest.approx(np.mean([110, 120])) and ws[1].rss_mb == pytest.approx(
        np.mean([130, 140, 150, 160])
    )
    assert ws[0].hold_share == 1.0 and ws[1].hold_share == pytest.approx(20 / 30)
    assert ws[1].map_points == 70  # the last sample (t = 60 s, the end) belongs to the last window
    assert growth(ws[0].rss_mb, ws[1].rss_mb) == pytest.approx(145 / 115 - 1)
    assert math.isnan(growth(math.nan, 1.0)) and math.isnan(growth(0.0, 1.0))
    # The criterion leaves the simulator out: it is the test equipment, not the product.
    first, last = Window(1, 0, 1), Window(2, 1, 2)
    first.rss_mb_by_service, last.rss_mb_by_service = {"sim": 100.0, "vision": 400.0}, {"sim": 200.0, "vision": 404.0}
    assert product_growth(first, last) == pytest.approx(0.01)


def test_trend_test_finds_a_drift_and_not_noise() -> None:
    mids = [150.0 + 300.0 * i for i in range(6)]
    drift = trend_test(mids, [0.02 + 0.004 * i for i in range(6)])  # +2 cm over 25 min
    assert drift.trend and drift.slope_m_per_min == pytest.approx(0.004 / 5.0)
    rng = np.random.default_rng(1)
    flat = trend_test(mids, list(0.03 + 0.003 * rng.standard_normal(6)))
    assert not flat.trend
    tiny = trend_test(mids, [0.02 + 0.0001 * i for i in range(6)])  # significant but 0.05 cm over the run
    assert not tiny.trend and "under 1 cm" in tiny.text
    assert not trend_test(mids[:2], [0.1, 0.2]).trend


def test_rss_of_a_process_tree() -> None:
    own = vm_rss_kb(os.getpid())
    assert own is not None and own > 1000
    child = subprocess.Popen([sys.executable, "-c", "import time; b = b'x' * 60_000_000; time.sleep(30)"])
    try:
        deadline = time.monotonic() + 20.0
        while (vm_rss_kb(child.pid) or 0) < 50_000:  # until the child has touched its 60 MB
            assert time.monotonic() < deadline, "the child never grew"
            time.sleep(0.01)
        total = tree_rss_kb(os.getpid())
        assert total is not None and total >= own + 50_000
    finally:
        child.kill()
        child.wait()
    assert vm_rss_kb(child.pid) is None and tree_rss_kb(child.pid) is None


def test_the_stack_is_up_s_services(tmp_path: Path) -> None:
    vision = stack_specs(SoakOptions(mode="vision", minutes=30), "127.0.0.9", tmp_path)
    assert [s.name for s in vision] == ["sim", "link", "vision", "fusion", "control"]
    # As under `up`: a killed service's successor resumes (the map checkpoint from a warm spare, fusion, control).
    resume = {s.name: s.argv[s.argv.index("--resume-file") + 1] for s in vision if "--resume-file" in s.argv}
    assert resume == {"vision": str(tmp_path / "vision-map.npz"), "fusion": str(tmp_path / "fusion-resume.json"),
                      "control": str(tmp_path / "control-resume.json")}  # fmt: skip
    assert [s.name for s in vision if s.standby] == ["vision"]
    # The simulated battery lasts the run (the real one's 12 min would land the drone 10 minutes in).
    cfg = Path(vision[0].argv[vision[0].argv.index("--config") + 1])
    assert "flight_endurance_s = 3360.0" in cfg.read_text()
    assert battery_endurance_s(120.0) == 720.0 and battery_endurance_s(36000.0) == 7200.0
    oracle = stack_specs(SoakOptions(mode="oracle"), "127.0.0.9", tmp_path)
    assert [s.name for s in oracle] == ["sim", "link", "fusion", "control"]
    assert "--oracle-vision" in oracle[0].argv and "--no-video" in oracle[1].argv


def test_the_hold_point_is_the_mean_truth_over_the_last_window() -> None:
    # Shared by eval hold, faults and soak: 1 s at (5, 5) then 2 s at (1, 2) (30 Hz): only the last 2 s count.
    from schemas.geometry import Pose, Vec3
    from schemas.sim_truth import SimTruth
    from services.eval.hold import HOLD_POINT_WINDOW_S, hold_point_xy

    def at(t_s: float, x: float, y: float) -> SimTruth:
        return SimTruth(t_sample_ns=round(t_s * 1e9), T_world_body=Pose(position=Vec3(x, y, 1.0)))

    truths = [at(k / 30, 5.0, 5.0) for k in range(30)] + [at(1.0 + k / 30, 1.0, 2.0 + (k % 2) * 0.1) for k in range(61)]
    assert HOLD_POINT_WINDOW_S == 2.0
    x, y = hold_point_xy(truths)
    assert x == pytest.approx(1.0) and y == pytest.approx(2.05, abs=0.002)
