"""`dronestab link inspect` on the real captures, corrupted copies, and files that are neither."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from dronestab.cli import main as cli_main


def _lines(capsys) -> list[dict]:
    return [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.strip()]


def test_navdata_capture(fixtures_dir, capsys) -> None:
    assert cli_main(["link", "inspect", str(fixtures_dir / "navdata_full_landed.bin")]) == 0
    (pkt,) = _lines(capsys)
    assert pkt["kind"] == "navdata" and pkt["state"] == "0x4F8000D0" and pkt["checksum_ok"] is True
    assert pkt["ctrl_state"]["major"] == "LANDED"
    assert pkt["battery_percent"] == 50
    assert math.isclose(pkt["demo_si"]["pitch_nose_up_rad"], math.radians(2.974), rel_tol=1e-5)
    assert math.isclose(pkt["demo_si"]["roll_right_down_rad"], math.radians(0.550), rel_tol=1e-5)
    assert "COM_WATCHDOG" in pkt["state_flags"]
    assert len(pkt["options"]) >= 28


def test_concatenated_navdata_with_a_damaged_packet(fixtures_dir, tmp_path, capsys) -> None:
    good = (fixtures_dir / "navdata_full_landed.bin").read_bytes()
    bad = bytearray(good)
    bad[100] ^= 0xFF  # checksum no longer matches
    f = tmp_path / "three.bin"
    f.write_bytes(good + bytes(bad) + good)
    assert cli_main(["link", "inspect", str(f)]) == 1
    lines = _lines(capsys)
    assert [("error" in x) for x in lines] == [False, True, False]
    assert "Checksum" in lines[1]["error"]
    assert lines[2]["offset"] == 2 * len(good)


def test_pave_capture(fixtures_dir, capsys) -> None:
    assert cli_main(["link", "inspect", str(fixtures_dir / "pave68_front_camera.bin")]) == 0
    recs = _lines(capsys)
    assert len(recs) == 5
    assert [r["frame_type"] for r in recs] == ["IDR", "P", "P", "P", "P"]
    assert all(r["decoded"] is True and (r["frame_width"], r["frame_height"]) == (640, 360) for r in recs)
    assert [r["frame_number"] for r in recs] == list(range(recs[0]["frame_number"], recs[0]["frame_number"] + 5))


def test_pave_with_garbage_reports_it_and_keeps_going(fixtures_dir, tmp_path, capsys) -> None:
    data = (fixtures_dir / "pave68_front_camera.bin").read_bytes()
    f = tmp_path / "g.bin"
    f.write_bytes(b"junk!" * 7 + data[:10248] + b"PaVx" + data[10248:])
    assert cli_main(["link", "inspect", str(f)]) == 1
    lines = _lines(capsys)
    assert sum("error" in x for x in lines) == 2
    assert sum(x.get("decoded") is True for x in lines) == 5


@pytest.mark.parametrize("content", [b"", b"hello world\n" * 100, bytes(range(256)) * 20])
def test_neither_kind_exits_2_with_a_clear_message(tmp_path, content) -> None:
    f = tmp_path / "x.bin"
    f.write_bytes(content)
    proc = subprocess.run(
        [sys.executable, "-m", "dronestab", "link", "inspect", str(f)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    assert "neither a navdata capture" in proc.stderr
    assert proc.stdout == ""


def test_missing_file_exits_2(tmp_path, capsys) -> None:
    assert cli_main(["link", "inspect", str(tmp_path / "nope.bin")]) == 2
    assert "cannot read" in capsys.readouterr().err
