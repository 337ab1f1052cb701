"""The main job (`make run` = `dronestab demo`) end to end, shortened: it must exit 0 and leave its recordings."""

from __future__ import annotations

import json

import av
import pytest

from dronestab.demo import run_demo

pytestmark = pytest.mark.integration


def test_demo_flies_the_simulator_and_leaves_its_recordings(tmp_path) -> None:
    assert run_demo(tmp_path, 2.0, scene="college-room", address="127.0.0.77") == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["takeoff"]["ok"] and summary["land"]["ok"] and summary["link_exit_code"] == 0
    assert summary["onboard_hover"]["window_s"] > 1.0
    assert len((tmp_path / "truth.tum").read_text().splitlines()) > 1000
    with av.open(str(tmp_path / "video.mp4")) as c:
        frames = sum(1 for _ in c.decode(video=0))
    assert frames > 100


def test_demo_with_the_fake_drone(tmp_path) -> None:
    assert run_demo(tmp_path, 1.0, scene=None) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["pcmd_motion"] > 20 and summary["pcmd_hover"] > 0
