"""A service started with a bad deployment file exits at once, non-zero, with every problem, before the bus."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import free_port

pytestmark = pytest.mark.integration


def test_fusion_with_a_bad_config_exits_before_touching_the_bus(tmp_path: Path) -> None:
    bad = tmp_path / "dronestab.toml"
    bad.write_text("[fusion]\ntilt_gain = 99.0\nno_such_key = 1\n")
    # Nothing listens on this port: a service that opened its bus would wait for the router, never exit by itself.
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.run(
        [sys.executable, "-m", "dronestab", "fusion", "--config", str(bad), "--connect", endpoint],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert f"{bad}: [fusion] tilt_gain = 99.0 is out of range [0.3, 3.0] (unitless)" in proc.stderr
    assert f"{bad}: unknown key [fusion] no_such_key" in proc.stderr
