"""services/eval/hold.py's table: each scene's header quotes the paper's figure for that scene, not another's."""

from __future__ import annotations

from services.eval.hold import format_table

ROW = {"ok": 5, "runs": 5, "error_after_m": 0.0123, "rms_m": 0.04, "max_excursion_m": 0.2, "settle_s": 1.5,
       "filter_rms_m": 0.01, "latency_state_to_send_ms": 0.7}  # fmt: skip


def test_the_header_quotes_the_papers_figure_for_the_scene() -> None:
    assert "0.03 m" in format_table({"vision": ROW}, "gymnasium").splitlines()[0]
    assert "0.10 m" in format_table({"vision": ROW}, "house-frontage").splitlines()[0]
    assert "0.07 m" in format_table({"vision": ROW}, "college-room").splitlines()[0]
    assert "lost" in format_table({"vision": ROW}, "bare-wall").splitlines()[0]
    assert "not flown" in format_table({"vision": ROW}, "a-new-scene").splitlines()[0]
    row = format_table({"vision": ROW}, "gymnasium").splitlines()[2]
    assert row.split()[:3] == ["vision", "5/5", "0.012"]
