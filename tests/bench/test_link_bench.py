"""Smoke test of the link benchmark: the code path runs end to end (two processes over a loopback router) and
writes every key with a finite positive number. No speed threshold is asserted."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from dronestab.bench import link

SMOKE = dataclasses.replace(
    link.QUICK,
    nav_batches=3,
    nav_batch_s=0.001,
    pave_repeat=5,
    pave_runs=2,
    h264_runs=1,
    zenoh_small=20,
    zenoh_large=5,
    zenoh_warmup=3,
    codec_batches=3,
    ready_timeout_s=20.0,
)


def _positive(value: object, where: str) -> None:
    assert isinstance(value, int | float) and not isinstance(value, bool), f"{where} = {value!r} is not a number"
    assert math.isfinite(value) and value > 0, f"{where} = {value!r} is not finite and positive"


def _stats_ok(stats: dict[str, float], where: str) -> None:
    for key in ("median", "p90", "p99", "min", "max", "n"):
        _positive(stats[key], f"{where}.{key}")


@pytest.mark.timeout(60)
def test_quick_run_writes_every_measurement(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "b.json"
    result = link.run(out, quick=True, counts=SMOKE)
    written = json.loads(out.read_text())
    assert written == json.loads(json.dumps(result))

    assert written["quick"] is True
    assert {"date", "machine", "git", "counts", "elapsed_s"} <= written.keys()
    machine = written["machine"]
    _positive(machine["cpu_count"], "machine.cpu_count")
    assert machine["python"].startswith("3.")
    assert machine["packages"]["eclipse-zenoh"] and machine["packages"]["msgspec"]

    packets = written["navdata_parse"]["packets"]
    assert set(packets) == {"full", "demo", "demo_time"}
    for name, row in packets.items():
        _stats_ok(row["parse_us"], f"navdata.{name}.parse_us")
        _stats_ok(row["baseline_us"], f"navdata.{name}.baseline_us")
        _positive(row["packets_per_s"], f"navdata.{name}.packets_per_s")
        _positive(row["ratio_vs_baseline"], f"navdata.{name}.ratio_vs_baseline")
    assert (packets["full"]["bytes"], packets["demo"]["bytes"], packets["demo_time"]["bytes"]) == (1916, 500, 180)

    pave = written["pave"]
    _stats_ok(pave["baseline_find_mb_s"], "pave.baseline_find_mb_s")
    for name in ("chunked", "one_shot"):
        _stats_ok(pave[name]["mb_s"], f"pave.{name}.mb_s")
        _positive(pave[name]["ratio_vs_baseline"], f"pave.{name}.ratio_vs_baseline")
    assert pave["records"] == 5 * SMOKE.pave_repeat

    h264 = written["h264_decode"]
    if "skipped" not in h264:  # only with the real capture
        for key in ("ms_per_frame", "idr_ms", "p_ms"):
            _stats_ok(h264[key], f"h264.{key}")

    zenoh = written["zenoh"]
    for kind, n in (("navdata", SMOKE.zenoh_small), ("video", SMOKE.zenoh_large)):
        row = zenoh[kind]
        assert row["n"] + row["lost"] == n
        _positive(row["payload_bytes"], f"zenoh.{kind}.payload_bytes")
        for key in (
            "rtt_us",
            "one_way_rtt_half_us",
            "stamp_one_way_forward_us",
            "stamp_one_way_back_us",
            "encode_decode_us",
        ):
            _stats_ok(row[key], f"zenoh.{kind}.{key}")
    assert zenoh["video"]["payload_bytes"] > link.VIDEO_PAYLOAD_BYTES
    assert zenoh["child_exitcode"] == 0

    printed = capsys.readouterr().out
    assert "navdata parse_packet" in printed and "PaVE framing" in printed and "Zenoh" in printed


def test_without_fixtures_builds_packets_and_says_so(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(link, "NAVDATA_FIXTURE", tmp_path / "absent.bin")
    monkeypatch.setattr(link, "PAVE_FIXTURE", tmp_path / "absent.bin")
    nav = link.bench_navdata(SMOKE)
    assert nav["source_full"].startswith("BUILT")
    assert nav["packets"]["full"]["bytes"] == 1916
    pave, h264 = link.bench_pave(SMOKE)
    assert pave["source"].startswith("BUILT")
    assert pave["records"] == 5 * SMOKE.pave_repeat
    assert "skipped" in h264
