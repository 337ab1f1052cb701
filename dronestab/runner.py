"""The main loop every service process shares: start, run until a signal / the duration / the service's own
death, stop. Exit status 0 on a clean stop, 1 when the service died (so the supervisor restarts it)."""

from __future__ import annotations

import signal
import threading
import time
from typing import Any, Protocol


class Runnable(Protocol):
    """A service with its own threads: `stopped` is set when it dies on its own."""

    @property
    def stopped(self) -> threading.Event: ...

    def start(self) -> None: ...

    def stop(self) -> None: ...


POLL_S = 0.2  # [s] how often the main thread looks at the duration (signals and deaths wake it at once via stop)


def run_until_stopped(svc: Runnable, duration_s: float | None = None, stop: threading.Event | None = None) -> int:
    svc.start()
    deadline = None if duration_s is None else time.monotonic() + duration_s
    stop = stop or threading.Event()
    try:
        while not stop.is_set() and not svc.stopped.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            stop.wait(POLL_S)
    finally:
        died = svc.stopped.is_set()
        svc.stop()
    return 1 if died else 0


def interrupt_on_stop_signals() -> None:
    """From now on SIGTERM and SIGINT raise KeyboardInterrupt in the main thread, so a tool that starts processes
    (the evaluations) runs its `finally` blocks and stops them. SIGTERM's default action ends the process at once and
    leaves its children running (an `eval faults` stopped that way left a whole stack behind), and a shell that
    starts a job in the background has it ignore SIGINT, so Python's own KeyboardInterrupt never comes."""

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
