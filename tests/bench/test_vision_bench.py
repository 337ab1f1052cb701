"""Smoke test of `dronestab bench vision` on a 30-frame sequence: the whole path runs (render + cache, the paper's
initialisation, tracking with the in-process mapper, the ground-truth-map tracker, baselines, bundle adjustment) and
the JSON holds every figure with sane values. No timing is asserted."""

from __future__ import annotations

import json
import math

import numpy as np

from dronestab.bench import vision


def _finite_positive(v: object) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v) and v > 0


def test_tiny_vision_bench_writes_every_figure(tmp_path) -> None:
    out = tmp_path / "vision.json"
    r = vision.run(out, 30, quick=True, cache_dir=tmp_path)
    data = json.loads(out.read_text())
    assert data["benchmark"] == "vision" and data["sequence"]["frames"] == 30
    assert list(tmp_path.glob("vision_seq_*.npy")), "the rendered sequence is cached"
    p = data["pipeline"]
    assert p["init"]["ok"] and p["init"]["scale_error"] < 0.02
    assert p["tracked_frames"] == 30 - 1 - vision.SequenceSpec().init_frames
    for key in ("track_ms", "track_cpu_ms", "on_frame_ms"):
        assert _finite_positive(p[key]["median"]) and p[key]["p99"] >= p[key]["median"]
    assert {"pyramid_fast", "projection", "fine_search", "fine_pose", "total"} <= set(p["stages_ms"])
    assert p["tracked_fraction"] > 0.8
    assert p["map"]["points"] >= 300
    acc = p["accuracy"]
    assert acc["position_rms_mm"] < 30.0 and acc["aligned_rms_mm"] <= acc["position_rms_mm"] + 1e-9
    assert acc["scale_error"] < 0.1 and acc["rotation_max_deg"] < 2.0
    t = data["truth_map"]
    assert t["map_points"] >= 300 and t["tracked_fraction"] > 0.9 and t["accuracy"]["position_rms_mm"] < 10.0
    for line in (p, t):  # the load-independent figure: the median over the same frames' pyramid + FAST stage
        ratio = line["stages_ms"]["total"] / line["stages_ms"]["pyramid_fast"]
        assert line["track_over_pyramid_fast"] == ratio and ratio > 1.0
    assert len(data["load_avg_start"]) == 3 and len(data["load_avg_end"]) == 3
    assert _finite_positive(data["baselines"]["pyramid_fast_ms"]["median"])
    for name in ("local", "global"):
        ba = data["bundle"][name]
        assert _finite_positive(ba["ms"]["median"]) and ba["points"] >= 900 and ba["final_rms_px"] < 1.0
    assert "peer" not in data
    table = vision.format_table(r)
    assert "tracker" in table and "bundle adjustment" in table
    assert "load average" in table and table.count("x its pyramid + FAST") == 2


def test_trajectory_is_the_paper_init_then_a_hover() -> None:
    spec = vision.SequenceSpec(frames=360)
    T0 = np.eye(4)
    T0[:3, :3] = vision.R_BODY_CAM_ARDRONE2
    kf2 = vision.camera_pose(spec, T0, spec.init_frames / spec.fps)
    assert np.allclose(kf2[:3, 3], 0.10 * T0[:3, 0], atol=1e-9)  # 10 cm to the right
    assert np.allclose(kf2[:3, :3], T0[:3, :3], atol=1e-9)  # level, as keyframe 1
    pos = np.array([vision.camera_pose(spec, T0, k / spec.fps)[:3, 3] for k in range(spec.frames)])
    hover = pos[spec.init_frames + 1 :] - kf2[:3, 3]
    assert 0.15 < np.abs(hover).max() < 0.26  # the 20 cm push plus a few cm of sway
    assert spec.is_push(spec.push_start_s + 1.0) and not spec.is_push(1.0)
