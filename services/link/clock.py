"""Drone clock → bus clock: a running estimate of the offset, so messages carry sample time, not receipt time.

Called from the link's navdata thread (update) and video thread (to_bus_ns). Model: for each packet,
receipt_ns = drone_ns + offset + latency, latency >= `min_latency`. The packets that travelled fastest bound the
offset, so the estimate is min(receipt - drone) over a sliding window minus the configured minimum latency
(the same idea as NTP's minimum-delay filter). The window lets it follow the crystals' relative drift. Drone time
wraps (navdata time option every 2048 s, PaVE every 2^32 ms) and is unwrapped here. A drone reset (time jumps
back) restarts the estimate.
"""

from __future__ import annotations

import collections
import threading

NS_PER_S = 1_000_000_000
NAVDATA_TIME_WRAP_S = 2048  # the time option's 11-bit seconds field


class Unwrapper:
    """Unwraps a counter that wraps at `period`; a backward step of more than half a period is a wrap."""

    def __init__(self, period: float) -> None:
        self.period = period
        self._last: float | None = None
        self._turns = 0

    def __call__(self, value: float) -> float:
        if self._last is not None:
            step = value - self._last
            if step < -self.period / 2:
                self._turns += 1
            elif step > self.period / 2 and self._turns > 0:
                self._turns -= 1
        self._last = value
        return value + self._turns * self.period

    def reset(self) -> None:
        self._last = None
        self._turns = 0


class DroneClock:
    """Maps the drone's clock (seconds) to the bus clock (ns). Thread-safe."""

    def __init__(self, window_s: float = 10.0, min_latency_s: float = 0.002, reset_jump_s: float = 5.0) -> None:
        if window_s <= 0 or min_latency_s < 0:
            raise ValueError("window_s must be > 0 and min_latency_s >= 0")
        self.window_ns = int(window_s * NS_PER_S)
        self.min_latency_ns = int(min_latency_s * NS_PER_S)
        self.reset_jump_ns = int(reset_jump_s * NS_PER_S)
        self._lock = threading.Lock()
        self._samples: collections.deque[tuple[int, int]] = collections.deque()  # (receipt_ns, offset_ns)
        self._unwrap = Unwrapper(NAVDATA_TIME_WRAP_S)
        self._last_drone_ns: int | None = None
        self.resets = 0

    def update(self, drone_time_s: float, receipt_ns: int) -> int:
        """Add one (drone time option, receipt) pair; return the sample time on the bus clock [ns]."""
        with self._lock:
            drone_ns = round(self._unwrap(drone_time_s) * NS_PER_S)
            if self._last_drone_ns is not None and drone_ns < self._last_drone_ns - self.reset_jump_ns:
                # The drone rebooted (its clock went back): forget the old offset.
                self._samples.clear()
                self._unwrap.reset()
                drone_ns = round(self._unwrap(drone_time_s) * NS_PER_S)
                self.resets += 1
            self._last_drone_ns = drone_ns
            offset = receipt_ns - drone_ns
            # Keep a monotone deque of minima (classic sliding-window minimum).
            while self._samples and self._samples[-1][1] >= offset:
                self._samples.pop()
            self._samples.append((receipt_ns, offset))
            while self._samples[0][0] < receipt_ns - self.window_ns:
                self._samples.popleft()
            return drone_ns + self._offset_locked()

    def _offset_locked(self) -> int:
        return self._samples[0][1] - self.min_latency_ns

    @property
    def synced(self) -> bool:
        return bool(self._samples)

    @property
    def offset_ns(self) -> int:
        """[ns] bus clock - drone clock (0 until the first update)."""
        with self._lock:
            return self._offset_locked() if self._samples else 0

    def drone_ms_to_bus_ns(self, drone_ms: float) -> int | None:
        """Map a drone time in ms (PaVE timestamp, same clock as navdata) to the bus clock; None if not synced.

        Assumes, as the simulator does, that the PaVE millisecond timestamp and the navdata time option read one
        drone clock. The navdata seconds wrap at 2048 s while PaVE's run on, so the PaVE time is taken modulo
        2048 s and placed at the wrap nearest the navdata clock's current (unwrapped) time.
        """
        with self._lock:
            if not self._samples or self._last_drone_ns is None:
                return None
            wrap_ns = NAVDATA_TIME_WRAP_S * NS_PER_S
            drone_ns = round(drone_ms * 1_000_000) % wrap_ns
            drone_ns += round((self._last_drone_ns - drone_ns) / wrap_ns) * wrap_ns
            return drone_ns + self._offset_locked()
