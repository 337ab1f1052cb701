"""The simulator service's options (`dronestab sim`, the deployment file's `[sim]`): a module of their own so that
reading a configuration (dronestab/config.py, imported by every service at start) does not import the simulator
itself (its wire layer pulls in PyAV and the renderer: ~2 s of a restart under load, measured with -X importtime).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from dronestab.tunables import check_tunables, tunable
from services.sim.config import SimConfig


@dataclass(frozen=True)
class SimOptions:
    scene: str = "college-room"
    address: str = "127.0.0.1"
    seed: int = tunable(0, "-", 0, 2**63 - 1)
    wind_mean_mps: float | None = tunable(None, "m/s", 0.0, 15.0)  # None: the scene's wind
    scenario: Path | None = None
    truth_file: Path | None = None
    video: bool = True
    # The 60 ms WiFi latencies live in SimDrone (deterministic, in sim time); on top, the wire server may add
    # random jitter (uniform in [0, 2 x jitter], mean = jitter) and loss for navdata and AT datagrams.
    network_jitter_s: float = tunable(0.0, "s", 0.0, 0.5)
    navdata_loss: float = tunable(0.0, "-", 0.0, 1.0)  # fraction of navdata packets lost
    at_loss: float = tunable(0.0, "-", 0.0, 1.0)  # fraction of AT datagrams lost
    battery_pct: float | None = tunable(None, "%", 0.0, 100.0)  # charge at boot (None: the firmware default, full)
    oracle_vision: bool = False  # publish a stand-in vision/pose from ground truth (source "oracle")
    fault_log: Path | None = None  # JSON lines: fault starts/ends and every PCMD received (wall-clock arrival)
    # the simulated drone's physics, firmware, sensors and latencies (`[sim.physics.*]` of the deployment file)
    physics: SimConfig = field(default_factory=SimConfig)

    def __post_init__(self) -> None:
        check_tunables(self, ValueError, "sim")
