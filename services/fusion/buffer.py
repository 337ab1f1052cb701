"""Delay compensation as PX4 EKF2 does it: per-sensor ring buffers keyed by *sample* time, rewind and replay, and
an output predictor to now + horizon.

Role: `DelayedFusion` sits between the core (core.py) and the filter (ekf.py), on the core's one thread.

- Every sample is keyed by (t_sample_ns, sensor rank) — navdata rank 0, vision rank 1, so a pose and a navdata
  packet with the same sample time are always fused in the same order — and kept in its sensor's buffer for
  `buffer_length_s`. After every fused sample the whole filter (mean, covariance, logic) is snapshotted.
- A sample newer than the last fused one is fused at once (the filter predicts forward to its sample time).
- A late sample (a visual pose is ~135 ms old, navdata ~60 ms: the pose's sample time lies before the newest
  navdata) rewinds the filter to the snapshot just before its sample time and replays every buffered sample after
  that point, in key order, with the commands in force (the command buffer is keyed by the time a command takes
  effect on the drone). The result equals fusing every sample on time, to the last bit: the same operations in
  the same order (tests/unit/test_fusion_ekf.py checks it).
- `predict_mean` is the output predictor: the mean alone, propagated from the filter's time to any later time with
  the commands in force and then the newest command held until its ttl runs out (after that, the firmware's
  hover, as the link would send).

A sample older than the oldest snapshot cannot be fused and is dropped (counted): the buffer must be longer than
the largest delay (default 1 s against ~135 ms).
"""

from __future__ import annotations

import bisect
import itertools
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Final

from services.fusion import model as m
from services.fusion.config import FusionConfig
from services.fusion.ekf import FusionFilter, NavSample, Snapshot, VisionSample
from services.fusion.model import HOVER, Array, Command, ModelParams

RANK_NAVDATA: Final = 0
RANK_VISION: Final = 1
Key = tuple[int, int]


class CommandBuffer:
    """Commands keyed by the time they take effect (t_sample + control delay), each valid until its ttl ends."""

    def __init__(self, control_delay_ns: int) -> None:
        self.delay_ns = control_delay_ns
        self._effect: list[int] = []
        self._expire: list[int] = []
        self._cmds: list[Command] = []

    def __len__(self) -> int:
        return len(self._cmds)

    def add(self, t_sample_ns: int, ttl_ns: int, cmd: Command) -> None:
        effect = t_sample_ns + self.delay_ns
        i = bisect.bisect_right(self._effect, effect)
        self._effect.insert(i, effect)
        self._expire.insert(i, effect + ttl_ns)
        self._cmds.insert(i, cmd)

    def at(self, t_ns: int) -> Command:
        """The command in force on the drone at t_ns (the firmware's hover before any, or after the ttl)."""
        i = bisect.bisect_right(self._effect, t_ns) - 1
        if i < 0 or t_ns >= self._expire[i]:
            return HOVER
        return self._cmds[i]

    def segments(self, t0_ns: int, t1_ns: int) -> list[tuple[int, int, Command]]:
        """[(ta, tb, command)] covering [t0, t1) with one command in force on each piece."""
        effect, expire = self._effect, self._expire
        n = len(effect)
        i = bisect.bisect_right(effect, t0_ns) - 1
        cuts = []
        # a command's expiry matters only if it comes before the next command takes over
        for j in range(max(i, 0), n):
            if effect[j] >= t1_ns:
                break
            if effect[j] > t0_ns:
                cuts.append(effect[j])
            end = min(expire[j], effect[j + 1]) if j + 1 < n else expire[j]
            if t0_ns < end < t1_ns and end == expire[j]:
                cuts.append(end)
        if not cuts:
            return [(t0_ns, t1_ns, self.at(t0_ns))]
        bounds = [t0_ns, *sorted(set(cuts)), t1_ns]
        return [(a, b, self.at(a)) for a, b in itertools.pairwise(bounds) if b > a]

    def prune(self, before_ns: int) -> None:
        """Forget commands that no longer matter at or after `before_ns` (the one in force then is kept)."""
        i = bisect.bisect_right(self._effect, before_ns) - 1
        if i > 0:
            del self._effect[:i], self._expire[:i], self._cmds[:i]


class _SampleBuffer:
    """One sensor's samples sorted by key."""

    def __init__(self) -> None:
        self.keys: list[Key] = []
        self.samples: list[NavSample | VisionSample] = []

    def insert(self, key: Key, sample: NavSample | VisionSample) -> bool:
        i = bisect.bisect_left(self.keys, key)
        if i < len(self.keys) and self.keys[i] == key:
            return False  # a duplicate sample time
        self.keys.insert(i, key)
        self.samples.insert(i, sample)
        return True

    def contains(self, key: Key) -> bool:
        i = bisect.bisect_left(self.keys, key)
        return i < len(self.keys) and self.keys[i] == key

    def after(self, key: Key) -> Iterator[tuple[Key, NavSample | VisionSample]]:
        i = bisect.bisect_right(self.keys, key)
        return zip(self.keys[i:], self.samples[i:], strict=True)

    def prune(self, upto: Key) -> None:
        i = bisect.bisect_right(self.keys, upto)
        if i:
            del self.keys[:i], self.samples[:i]


@dataclass(slots=True)
class BufferStats:
    on_time: int = 0
    late: int = 0  # samples fused by a rewind
    replayed: int = 0  # samples re-fused during rewinds
    too_old: int = 0  # older than every snapshot: dropped
    duplicates: int = 0
    last_rewind_ms: float = 0.0
    max_rewind_ms: float = 0.0
    max_lateness_ms: float = 0.0  # how far before the newest sample a late one was


class DelayedFusion:
    """The delayed-fusion horizon (see module docstring)."""

    def __init__(self, cfg: FusionConfig, filt: FusionFilter, commands: CommandBuffer) -> None:
        self.cfg = cfg
        self.filter = filt
        self.commands = commands
        self._buffers = {RANK_NAVDATA: _SampleBuffer(), RANK_VISION: _SampleBuffer()}
        self._snap_keys: list[Key] = []
        self._snaps: list[Snapshot] = []
        self.last_key: Key | None = None
        self.stats = BufferStats()
        self._keep_ns = round(cfg.buffer_length_s * 1e9)

    def add_navdata(self, s: NavSample) -> bool:
        return self._add(s, RANK_NAVDATA)

    def add_vision(self, s: VisionSample) -> bool:
        return self._add(s, RANK_VISION)

    def _process(self, s: NavSample | VisionSample, rank: int) -> None:
        if rank == RANK_NAVDATA:
            assert isinstance(s, NavSample)
            self.filter.process_navdata(s)
        else:
            assert isinstance(s, VisionSample)
            self.filter.process_vision(s)

    def _add(self, s: NavSample | VisionSample, rank: int) -> bool:
        key = (s.t_ns, rank)
        buf = self._buffers[rank]
        st = self.stats
        if self.last_key is None or key > self.last_key:
            buf.insert(key, s)
            self._process(s, rank)
            self._snap_keys.append(key)
            self._snaps.append(self.filter.snapshot())
            self.last_key = key
            st.on_time += 1
            self._prune()
            return True
        if key == self.last_key or buf.contains(key):
            st.duplicates += 1
            return False
        i = bisect.bisect_left(self._snap_keys, key) - 1
        if i < 0:
            st.too_old += 1
            return False
        buf.insert(key, s)
        t0 = time.perf_counter_ns()
        base = self._snap_keys[i]
        self.filter.restore(self._snaps[i])
        del self._snap_keys[i + 1 :], self._snaps[i + 1 :]
        pending = sorted([(k, r, x) for r, b in self._buffers.items() for k, x in b.after(base)], key=lambda e: e[0])
        for k, r, x in pending:
            self._process(x, r)
            self._snap_keys.append(k)
            self._snaps.append(self.filter.snapshot())
        st.late += 1
        st.replayed += len(pending) - 1
        st.last_rewind_ms = (time.perf_counter_ns() - t0) * 1e-6
        st.max_rewind_ms = max(st.max_rewind_ms, st.last_rewind_ms)
        assert self.last_key is not None
        st.max_lateness_ms = max(st.max_lateness_ms, (self.last_key[0] - key[0]) * 1e-6)
        return True

    def _prune(self) -> None:
        assert self.last_key is not None
        horizon = self.last_key[0] - self._keep_ns
        keys = self._snap_keys
        k = bisect.bisect_left(keys, (horizon, -1))
        k = min(k, len(keys) - 1)  # always keep the newest snapshot
        if k > 0:
            del keys[:k], self._snaps[:k]
        oldest = keys[0]
        for b in self._buffers.values():
            b.prune(oldest)
        self.commands.prune(oldest[0])

    def snapshots(self) -> list[Snapshot]:
        """Every stored snapshot (for changes that must survive a rewind, e.g. the map scale)."""
        return self._snaps

    def filter_time_ns(self) -> int:
        return self.filter.logic.t_ns


def predict_mean(x: Array, t0_ns: int, t1_ns: int, commands: CommandBuffer, params: ModelParams, step_ns: int) -> Array:
    """The output predictor: the mean propagated from t0 to t1 under the commands in force (no covariance)."""
    if t1_ns <= t0_ns:
        return x.copy()
    for ta, tb, cmd in commands.segments(t0_ns, t1_ns):
        span = tb - ta
        n = -(-span // step_ns)
        for i in range(n):
            dt_ns = (span * (i + 1)) // n - (span * i) // n
            x = m.step(x, cmd, dt_ns * 1e-9, params)
    return x
