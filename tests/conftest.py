"""Shared pytest fixtures: where ../shared is, and a skip with a clear reason where it is not."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} not present: ../shared (real AR.Drone captures, datasets) exists only in the workplace")
    return path


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The read-only ../shared folder beside the checkout."""
    return _require(SHARED_DIR)


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    """Real AR.Drone 2.0 captures (navdata_full_landed.bin, pave68_front_camera.bin)."""
    return _require(SHARED_DIR / "fixtures")
