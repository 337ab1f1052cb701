"""A short history of timestamped samples (navdata attitude, the filter's position and yaw), read at another time.

The tracker process (core.py) takes the map initialisation's keyframe rotations from the navdata attitude and the
filter's yaw. Those must be the values at the keyframe image's exposure, not the newest ones: navdata reaches the
bus ~60 ms after its sample, video ~120 ms after its exposure (plus decoding), so the newest navdata when a frame
is processed was sampled 90-170 ms after that frame's exposure (measured on the bus, gymnasium, issue 6), and a
drone still tilting at 3-5 deg/s carries 0.3-0.5 deg of error into the relative rotation between the keyframes.

`SampleHistory.at(t_ns, half_window_ns)`: the mean of the samples within +-half_window_ns of `t_ns` when the history
covers that whole window and holds a sample in it (white navdata noise averages out; a linear change keeps its
centre value), else the linear interpolation between the two samples around `t_ns`; None when `t_ns` lies outside
the history (nothing is extrapolated). Columns listed in `angle_columns` [rad] are unwrapped as samples arrive (a
yaw crossing +-pi reads as a continuous angle). Samples must arrive in time order; one not newer than the newest is
ignored (the same latest-value message seen twice).

Thread-safety: none; its owner (TrackerCore) is called from one thread.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


class SampleHistory:
    """See the module docstring. `span_s` [s]: samples older than this before the newest are dropped."""

    def __init__(self, n_values: int, span_s: float, angle_columns: Sequence[int] = ()) -> None:
        if n_values < 1:
            raise ValueError(f"n_values {n_values} must be >= 1")
        if not (math.isfinite(span_s) and span_s > 0.0):
            raise ValueError(f"span_s {span_s} must be > 0 s")
        bad = [c for c in angle_columns if not 0 <= c < n_values]
        if bad:
            raise ValueError(f"angle_columns {bad} out of range for {n_values} values")
        self.n_values = n_values
        self.span_ns = int(span_s * 1e9)
        self._angles = tuple(angle_columns)
        self._t: deque[int] = deque()
        self._v: deque[FloatArray] = deque()

    def __len__(self) -> int:
        return len(self._t)

    def add(self, t_ns: int, values: Sequence[float]) -> None:
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        if len(v) != self.n_values:
            raise ValueError(f"{len(v)} values, expected {self.n_values}")
        if not np.all(np.isfinite(v)):
            return
        if self._t and t_ns <= self._t[-1]:
            return
        if self._v:
            prev = self._v[-1]
            for c in self._angles:  # the representative of v[c] nearest the previous sample's (unwrapped) angle
                v[c] = prev[c] + math.remainder(v[c] - prev[c], 2.0 * math.pi)
        self._t.append(int(t_ns))
        self._v.append(v)
        while self._t and self._t[0] < t_ns - self.span_ns:
            self._t.popleft()
            self._v.popleft()

    def at(self, t_ns: int, half_window_ns: int = 0) -> FloatArray | None:
        """The values at `t_ns` (see the module docstring), or None outside the history."""
        if not self._t or t_ns < self._t[0] or t_ns > self._t[-1]:
            return None
        t = np.fromiter(self._t, dtype=np.int64, count=len(self._t))
        v = np.stack(self._v)
        if half_window_ns > 0 and t[0] <= t_ns - half_window_ns and t_ns + half_window_ns <= t[-1]:
            inside = np.abs(t - t_ns) <= half_window_ns
            if inside.any():  # none: a gap in the samples wider than the window (interpolated below)
                out: FloatArray = v[inside].mean(axis=0)
                return out
        j = int(np.searchsorted(t, t_ns, side="left"))
        if t[j] == t_ns:
            exact: FloatArray = v[j].copy()
            return exact
        t0, t1 = float(t[j - 1]), float(t[j])
        w = (t_ns - t0) / (t1 - t0)
        interp: FloatArray = (1.0 - w) * v[j - 1] + w * v[j]
        return interp
