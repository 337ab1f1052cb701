"""Smoke test of `dronestab bench sim`: the code path runs and writes every figure (no speed assertions)."""

from __future__ import annotations

import json
import math

from dronestab.bench import sim


def test_quick_sim_bench_writes_every_figure(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(sim.bench_render, "builtin_scene_names", lambda: ["bare-wall"])
    out = tmp_path / "sim.json"
    r = sim.run(out, quick=True)
    data = json.loads(out.read_text())
    for key in ("render_ms", "encode_ms", "render_encode_ms"):
        v = data["render_encode"][key]["median"]
        assert math.isfinite(v) and v > 0
    assert data["physics"]["physics_step_us"]["median"] > 0
    assert "bare-wall" in data["render"]["scenes"]
    assert "render + encode" in sim.format_table(r)
