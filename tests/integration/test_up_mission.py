"""The main job end to end: `dronestab up --sim college-room --oracle-vision --mission hold-push --record --mcap`
flies the paper's experiment by itself (take off, hold, push, hold, land), the run ends when the mission does,
and it leaves a summary with the hold error against ground truth, a rerun recording and an MCAP file."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest
from mcap.reader import make_reader
from rerun.chunk import RrdReader

from services.ops.mission import MissionOptions
from tests.conftest import free_port

pytestmark = pytest.mark.integration


def test_mission_options_are_checked() -> None:
    with pytest.raises(ValueError, match="unknown mission"):
        MissionOptions("loop-the-loop")
    with pytest.raises(ValueError, match="push"):
        MissionOptions(push_m=3.0)
    with pytest.raises(ValueError, match="hold"):
        MissionOptions(hold_s=0.1)


def test_up_flies_the_hold_push_mission(tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    address = f"127.0.0.{os.getpid() % 200 + 31}"
    rrd, mcap_path = tmp_path / "flight.rrd", tmp_path / "flight.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "dronestab", "up", "--sim", "college-room", "--sim-address", address, "--oracle-vision",
         "--mission", "hold-push", "--hold", "6", "--push", "0.2", "--record", str(rrd), "--mcap", str(mcap_path),
         "--listen", endpoint, "--run-dir", str(tmp_path), "--duration", "120"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ, "RUST_LOG": "error"}, timeout=150,
    )  # fmt: skip
    log = proc.stdout.decode()
    assert proc.returncode == 0, log
    assert "mission finished: ending the run" in log and "duration reached" not in log, log
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["ok"], summary
    assert [s["verb"] for s in summary["steps"]] == ["takeoff", "hold", "push", "land"], summary
    # 6 s after a 20 cm push the closed loop has brought the drone most of the way back (onboard hover would not).
    assert math.isfinite(summary["error_after_m"]) and summary["error_after_m"] < 0.12, summary
    assert summary["truth_samples"] > 500, summary
    assert (tmp_path / "truth.tum").stat().st_size > 10_000
    entities = {c.entity_path.lstrip("/") for c in RrdReader(rrd).stream() if not c.is_static}
    assert {"camera/front", "world/truth/body"} <= entities, entities
    assert any(e.startswith("world/fusion") or e.startswith("plots/fusion") for e in entities), entities
    with open(mcap_path, "rb") as f:
        topics = {ch.topic for ch in make_reader(f).get_summary().channels.values()}
    assert any(t.endswith("fusion/state") for t in topics) and any(t.endswith("control/command") for t in topics)
