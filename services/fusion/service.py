"""`dronestab fusion`: the thin service that wires `FusionCore` to the bus.

Threads:
- Zenoh's callback threads: decode (dronestab.bus) and *only enqueue* `(kind, message, receipt time)` on one bounded
  FIFO — `link/navdata` (every packet matters: nothing is coalesced), `vision/pose`, `control/command`. A full queue
  drops and counts (it never blocks Zenoh).
- the worker (`fusion-worker`): the only thread that touches the core. It drains the FIFO in arrival order and
  publishes `fusion/state` every 1/publish_rate_hz (≥ 30 Hz, default 50) with the state predicted to now +
  horizon, once the filter has navdata. Every `STATUS_PERIOD_S` it logs the counters and measured input ages.
Liveliness: the bus session's token `alive/fusion`.

Restarts (resume.py): with a resume file the worker keeps a note of the estimate (every `NOTE_PERIOD_S`, once a
visual map was used) and a clean stop removes it; a process started while a fresh note lies there (its
predecessor was killed) resumes from it instead of starting a new world.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Final

from dronestab.runner import run_until_stopped
from schemas import topics
from schemas.base import Message
from schemas.control_command import ControlCommand
from schemas.fusion_state import FusionState
from schemas.navdata import Navdata
from schemas.vision_pose import VisionPose
from services.fusion.config import FusionConfig
from services.fusion.core import FusionCore
from services.fusion.resume import NOTE_PERIOD_S, read_note, remove_note, write_note

log = logging.getLogger(__name__)

SERVICE_NAME: Final = "fusion"
QUEUE_MAX: Final = 20_000  # inputs waiting for the worker (100 s of 200 Hz navdata: only a stalled worker fills it)
DRAIN_MAX: Final = 2_000  # inputs handled between two publish checks
STATUS_PERIOD_S: Final = 5.0  # [s] between status log lines


class FusionService:
    """Runs one FusionCore on the bus. `clock_ns` is the bus clock (time.time_ns)."""

    def __init__(
        self,
        cfg: FusionConfig,
        bus: object,
        clock_ns: Callable[[], int] = time.time_ns,
        resume_file: Path | None = None,
    ) -> None:
        from dronestab.bus import Bus  # local: keeps the core importable without zenoh

        assert isinstance(bus, Bus)
        self.cfg = cfg
        self.bus = bus
        self.now_ns = clock_ns
        self._resume_file = resume_file
        note = read_note(resume_file) if resume_file is not None else None
        if note is not None:
            log.info("found the previous fusion process's note (state %.2f s old): resuming from it if the first "
                     "navdata comes within %.1f s of it", note.age_s(clock_ns()), cfg.resume_within_s)  # fmt: skip
        self.core = FusionCore(cfg, resume=note)
        self._next_note = 0.0
        self.published = 0
        self.dropped = 0
        self.stopped = threading.Event()
        self._stop = threading.Event()
        self._q: queue.Queue[tuple[str, Message, int]] = queue.Queue(QUEUE_MAX)
        self._pub = bus.publisher(topics.FUSION_STATE, FusionState)
        bus.subscribe(topics.LINK_NAVDATA, Navdata, lambda m: self._enqueue("navdata", m))
        bus.subscribe(topics.VISION_POSE, VisionPose, lambda m: self._enqueue("vision", m))
        bus.subscribe(topics.CONTROL_COMMAND, ControlCommand, lambda m: self._enqueue("command", m))
        self._thread = threading.Thread(target=self._run, name="fusion-worker", daemon=True)

    def _enqueue(self, kind: str, msg: Message) -> None:
        """Zenoh callback: never blocks."""
        try:
            self._q.put_nowait((kind, msg, self.now_ns()))
        except queue.Full:
            self.dropped += 1

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        if self._resume_file is not None:  # a clean stop: nothing for a next process to resume
            remove_note(self._resume_file)

    def _keep_note(self, now: float) -> None:
        if self._resume_file is None or now < self._next_note:
            return
        self._next_note = now + NOTE_PERIOD_S
        note = self.core.note(self.now_ns())
        if note is None:
            return
        try:
            write_note(self._resume_file, note)
        except OSError as exc:
            log.warning("cannot write the resume note %s: %s", self._resume_file, exc)
            self._resume_file = None

    def _handle(self, kind: str, msg: Message, receipt_ns: int) -> None:
        assert isinstance(msg, Navdata | VisionPose | ControlCommand), kind
        self.core.on_message(msg, receipt_ns)

    def _run(self) -> None:
        period = 1.0 / self.cfg.publish_rate_hz
        next_pub = time.monotonic()
        next_status = next_pub + STATUS_PERIOD_S
        try:
            while not self._stop.is_set():
                try:
                    item = self._q.get(timeout=max(0.0, next_pub - time.monotonic()))
                    self._handle(*item)
                    for _ in range(DRAIN_MAX):
                        self._handle(*self._q.get_nowait())
                except queue.Empty:
                    pass
                now = time.monotonic()
                if now >= next_pub:
                    next_pub = next_pub + period if now - next_pub < period else now + period
                    if self.core.initialised:
                        self._pub.put(self.core.state_at(self.now_ns()))
                        self.published += 1
                        self._keep_note(now)
                if now >= next_status:
                    next_status = now + STATUS_PERIOD_S
                    log.info("fusion: %s, published %d, dropped %d", self.core.status(), self.published, self.dropped)
        except Exception:
            log.exception("fusion worker died")
        finally:
            self.stopped.set()


def run_fusion(
    cfg: FusionConfig,
    bus: object,
    duration_s: float | None = None,
    stop: threading.Event | None = None,
    resume_file: Path | None = None,
) -> int:
    """Run until `stop` is set, the duration ends, or the worker dies; 0 on a clean stop."""
    svc = FusionService(cfg, bus, resume_file=resume_file)
    return run_until_stopped(svc, duration_s, stop)
