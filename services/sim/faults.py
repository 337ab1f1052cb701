"""Scripted faults of the simulated drone's WiFi and camera stream, applied in the wire layer.

Role: `WireFaults` holds the faults in force (each for a window of time on the server's monotonic clock) and answers
the wire server's threads packet by packet: drop this navdata packet? (`navdata-loss`: with a probability;
`navdata-burst`: all of them; `wifi-cut`: all of them), drop this datagram from the client? (`wifi-cut`: AT
commands and navdata triggers), hold the video? (`wifi-cut`: nothing is written to the TCP stream and the records
made meanwhile are dropped, so the stream stalls as over a dead radio link and resumes at the next IDR),
damage this video record? (`video-corrupt`: random bytes of the H.264 payload replaced, the PaVE header kept so the
stream stays framed), and which garbage to send now (`garbage-navdata`: random datagrams from the navdata port to
the client, some with the navdata magic in front; `garbage-video`: random bytes, some starting with a PaVE
signature, between two records). `battery` is not a wire fault: the simulator sets the firmware's charge.

Faults come from the scenario file (`[[events]] t = 5, fault = "wifi-cut", duration_s = 3`) or, at run time,
from the sim-only `ops/fault` request (`dronestab ctl fault wifi-cut 3`). Every decision that draws a random number
uses its own seeded `random.Random`, so a run is repeatable for a seed and a schedule.

Threads: `start` is called by the simulator's truth or ops threads, the `drop_*`/`corrupt_*`/`garbage_*` hooks by
the wire server's navdata, AT and video threads; one lock guards the windows, the counters are plain integers
updated under it. The hooks never block.
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Final

from services.link import navdata, pave

WIRE_FAULTS: Final = ("navdata-loss", "navdata-burst", "video-corrupt", "wifi-cut", "garbage-navdata", "garbage-video")
FAULTS: Final = (*WIRE_FAULTS, "battery")
MAX_DURATION_S: Final = 600.0  # [s] longest fault window a request may ask for
DEFAULT_PROBABILITY: Final = {"navdata-loss": 0.2, "video-corrupt": 0.5}  # [-] per packet / per video record
DEFAULT_RATE_HZ: Final = {"garbage-navdata": 50.0, "garbage-video": 20.0}  # [1/s] garbage datagrams / chunks
MAX_RATE_HZ: Final = 1000.0  # [1/s]
GARBAGE_DATAGRAM_BYTES: Final = (1, 2048)  # [bytes] length range of a garbage datagram (the drone sends <= 4096)
GARBAGE_CHUNK_BYTES: Final = (16, 4096)  # [bytes] length range of a garbage chunk in the video stream
CORRUPT_FRACTION: Final = 0.02  # [-] fraction of a damaged record's payload bytes replaced (at least 1)
MAX_GARBAGE_PER_CALL: Final = 64  # most garbage items one hook call returns (a thread that fell behind)
PAVE_HEADER_SIZE_OFFSET: Final = 6  # byte offset of the u16 header_size in a PaVE header


class FaultError(ValueError):
    """A fault request that cannot be carried out; the message says which value and why."""


@dataclass(frozen=True)
class FaultSpec:
    """One fault: what, for how long, and its strength (each field only where the fault uses it)."""

    name: str
    duration_s: float = 1.0  # [s] window length (battery: ignored, the charge stays set)
    probability: float | None = None  # [0, 1] navdata-loss: per packet; video-corrupt: per record
    rate_hz: float | None = None  # [1/s] garbage-navdata: datagrams; garbage-video: chunks
    battery_pct: float | None = None  # [%] battery: the charge to set

    def __post_init__(self) -> None:
        if self.name not in FAULTS:
            raise FaultError(f"unknown fault {self.name!r}; known: {', '.join(FAULTS)}")
        if not 0.0 <= self.duration_s <= MAX_DURATION_S:
            raise FaultError(f"fault {self.name}: duration {self.duration_s} s must be in [0, {MAX_DURATION_S:.0f}] s")
        if self.probability is not None and not 0.0 <= self.probability <= 1.0:
            raise FaultError(f"fault {self.name}: probability {self.probability} must be in [0, 1]")
        if self.rate_hz is not None and not 0.0 < self.rate_hz <= MAX_RATE_HZ:
            raise FaultError(f"fault {self.name}: rate {self.rate_hz} Hz must be in (0, {MAX_RATE_HZ:.0f}] Hz")
        if self.name == "battery" and (self.battery_pct is None or not 0.0 <= self.battery_pct <= 100.0):
            raise FaultError(f"fault battery: battery_pct {self.battery_pct!r} must be a charge in [0, 100] %")

    @property
    def p(self) -> float:
        """The probability in force (the fault's default where none was given)."""
        return self.probability if self.probability is not None else DEFAULT_PROBABILITY.get(self.name, 1.0)

    @property
    def rate(self) -> float:
        """[1/s] the garbage rate in force."""
        return self.rate_hz if self.rate_hz is not None else DEFAULT_RATE_HZ.get(self.name, 1.0)

    def describe(self) -> str:
        extra = [f"p {self.p:.2f}"] if self.name in DEFAULT_PROBABILITY else []
        extra += [f"{self.rate:.0f} Hz"] if self.name in DEFAULT_RATE_HZ else []
        if self.name == "battery":
            return f"battery set to {self.battery_pct:.0f} %"
        return f"{self.name} for {self.duration_s:.2f} s" + (f" ({', '.join(extra)})" if extra else "")


@dataclass
class FaultCounters:
    """What the faults did so far (totals since start)."""

    navdata_dropped: int = 0  # navdata packets the faults lost
    uplink_dropped: int = 0  # AT datagrams and navdata triggers lost by a WiFi cut
    video_records_dropped: int = 0  # PaVE records not written (WiFi cut)
    video_records_corrupted: int = 0
    garbage_datagrams: int = 0
    garbage_video_bytes: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class WireFaults:
    """The faults in force on one wire server. `clock` is the server's (time.monotonic)."""

    def __init__(self, seed: int = 0, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self.counters = FaultCounters()
        self._lock = threading.Lock()
        self._windows: dict[str, tuple[float, float, FaultSpec]] = {}  # name -> (start, end, spec)
        self._rng = {k: random.Random(f"{seed}:fault:{k}") for k in ("navdata", "video", "garbage-nav", "garbage-vid")}
        self._garbage_due: dict[str, float] = {}  # name -> clock time of the next garbage item
        self._ended: list[FaultSpec] = []

    # --- schedule ----------------------------------------------------------------------------------------------
    def start(self, spec: FaultSpec, now: float | None = None) -> None:
        """Put `spec` in force from now for its duration (a running fault of the same name is replaced)."""
        if spec.name not in WIRE_FAULTS:
            raise FaultError(f"{spec.name} is not a wire fault (wire faults: {', '.join(WIRE_FAULTS)})")
        t = self.clock() if now is None else now
        with self._lock:
            self._windows[spec.name] = (t, t + spec.duration_s, spec)
            self._garbage_due[spec.name] = t

    def clear(self) -> None:
        """End every fault now."""
        with self._lock:
            self._ended += [spec for _, _, spec in self._windows.values()]
            self._windows.clear()

    def _active_locked(self, name: str, t: float) -> FaultSpec | None:
        window = self._windows.get(name)
        if window is None:
            return None
        start, end, spec = window
        if t >= end:
            del self._windows[name]
            self._ended.append(spec)
            return None
        return spec if t >= start else None

    def active(self, name: str, now: float | None = None) -> FaultSpec | None:
        """The fault `name` if it is in force at `now` (default: the clock's now)."""
        t = self.clock() if now is None else now
        with self._lock:
            return self._active_locked(name, t)

    def active_names(self, now: float | None = None) -> list[str]:
        t = self.clock() if now is None else now
        with self._lock:
            return [n for n in list(self._windows) if self._active_locked(n, t) is not None]

    def pop_ended(self, now: float | None = None) -> list[FaultSpec]:
        """The faults whose window closed since the last call (for the simulator's fault log)."""
        t = self.clock() if now is None else now
        with self._lock:
            for name in list(self._windows):
                self._active_locked(name, t)
            ended, self._ended = self._ended, []
            return ended

    # --- hooks of the wire threads -------------------------------------------------------------------------------
    def drop_navdata(self, now: float) -> bool:
        """Lose this navdata packet? (WiFi cut, burst, or a loss draw.)"""
        with self._lock:
            lose = self._active_locked("wifi-cut", now) is not None
            lose = lose or self._active_locked("navdata-burst", now) is not None
            if not lose and (loss := self._active_locked("navdata-loss", now)) is not None:
                lose = self._rng["navdata"].random() < loss.p
            if lose:
                self.counters.navdata_dropped += 1
            return bool(lose)

    def drop_uplink(self, now: float) -> bool:
        """Lose this datagram from the client (AT command or navdata trigger)? Only a WiFi cut does."""
        with self._lock:
            cut = self._active_locked("wifi-cut", now) is not None
            if cut:
                self.counters.uplink_dropped += 1
            return cut

    def video_blocked(self, now: float) -> bool:
        """Is the video stream stalled (WiFi cut)? Nothing is written while it is."""
        with self._lock:
            return self._active_locked("wifi-cut", now) is not None

    def count_video_dropped(self) -> None:
        with self._lock:
            self.counters.video_records_dropped += 1

    def corrupt_record(self, record: bytes, now: float) -> bytes:
        """The PaVE `record` with random payload bytes replaced while `video-corrupt` draws it (header kept)."""
        with self._lock:
            spec = self._active_locked("video-corrupt", now)
            rng = self._rng["video"]
            if spec is None or rng.random() >= spec.p:
                return record
            self.counters.video_records_corrupted += 1
            header = int.from_bytes(record[PAVE_HEADER_SIZE_OFFSET : PAVE_HEADER_SIZE_OFFSET + 2], "little")
            header = min(max(header, 0), len(record))
            out = bytearray(record)
            payload = len(record) - header
            for _ in range(max(1, int(payload * CORRUPT_FRACTION)) if payload > 0 else 0):
                out[header + rng.randrange(payload)] = rng.randrange(256)
            return bytes(out)

    def _due_items_locked(self, name: str, now: float) -> int:
        spec = self._active_locked(name, now)
        if spec is None:
            return 0
        due = self._garbage_due.get(name, now)
        n = 0
        while due <= now and n < MAX_GARBAGE_PER_CALL:
            due += 1.0 / spec.rate
            n += 1
        self._garbage_due[name] = max(due, now) if n == MAX_GARBAGE_PER_CALL else due
        return n

    def garbage_datagrams(self, now: float) -> list[bytes]:
        """Garbage datagrams due now for the navdata client: random bytes, half behind the navdata magic."""
        with self._lock:
            n = self._due_items_locked("garbage-navdata", now)
            rng = self._rng["garbage-nav"]
            out = []
            for _ in range(n):
                body = rng.randbytes(rng.randint(*GARBAGE_DATAGRAM_BYTES))
                if rng.random() < 0.5:
                    body = navdata.NAVDATA_MAGIC.to_bytes(4, "little") + body
                out.append(body)
            self.counters.garbage_datagrams += len(out)
            return out

    def garbage_video(self, now: float) -> bytes:
        """Garbage bytes due now for the video stream (between records): random, some behind a PaVE signature."""
        with self._lock:
            n = self._due_items_locked("garbage-video", now)
            rng = self._rng["garbage-vid"]
            out = bytearray()
            for _ in range(n):
                chunk = rng.randbytes(rng.randint(*GARBAGE_CHUNK_BYTES))
                out += (pave.PAVE_SIGNATURE + chunk) if rng.random() < 0.5 else chunk
            self.counters.garbage_video_bytes += len(out)
            return bytes(out)


__all__ = [
    "FAULTS",
    "WIRE_FAULTS",
    "FaultCounters",
    "FaultError",
    "FaultSpec",
    "WireFaults",
]
