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


def free_port() -> int:
    """A free TCP/UDP port on 127.0.0.1 (bound then released)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def router_endpoint():
    """An in-process Zenoh router on a free loopback port; yields its endpoint for clients to connect to."""
    from dronestab.bus import open_router

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_router((endpoint,)):
        yield endpoint


@pytest.fixture
def bus_factory(router_endpoint):
    """Open Bus sessions (clients of the test router); all closed at teardown."""
    from dronestab.bus import Bus, BusOptions

    opened = []

    def make(service: str, drone_id: str = "ardrone"):
        bus = Bus.open(BusOptions(connect=(router_endpoint,)), drone_id, service)
        opened.append(bus)
        return bus

    yield make
    for bus in opened:
        bus.close()
