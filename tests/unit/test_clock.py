"""Drone clock → bus clock (services/link/clock.py): the running minimum-offset estimate against a simulated
drone (offset, random latencies above the least one, drift, the 2048-s navdata wrap, reboots), PaVE times on
the same clock, and the Unwrapper."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from services.link.clock import NAVDATA_TIME_WRAP_S, DroneClock, Unwrapper

S = 1_000_000_000
MS = 1_000_000
US = 1_000
T0 = 1_700_000_000 * S  # bus clock at the start of the simulation
MIN_LAT_MS = 2.0


class SimDrone:
    """A drone clock `boot_s` seconds after boot at bus time T0, running at `rate` drone-s per bus-s; navdata
    travels with latency min + exponential(mean_extra). Time option values wrap at 2048 s and have us steps."""

    def __init__(self, seed: int, boot_s: float = 100.0, rate: float = 1.0, mean_extra_ms: float = 5.0) -> None:
        self.rng = np.random.default_rng(seed)
        self.boot_us = round(boot_s * 1e6)
        self.rate = rate
        self.mean_extra_ns = mean_extra_ms * MS

    def drone_us(self, bus_ns: int) -> int:
        """Drone microseconds since boot when the bus clock reads `bus_ns` (sample instant)."""
        return self.boot_us + round((bus_ns - T0) / US * self.rate)

    def true_bus_ns(self, drone_us: int) -> int:
        """Bus time of drone time `drone_us` (inverse of drone_us)."""
        return T0 + round((drone_us - self.boot_us) * US / self.rate)

    def sample(self, bus_ns: int) -> tuple[float, int, int]:
        """(time option value [s], receipt on the bus [ns], true sample time on the bus [ns])."""
        d_us = self.drone_us(bus_ns)
        latency = int(MIN_LAT_MS * MS + self.rng.exponential(self.mean_extra_ns))
        wrapped = (d_us // 1_000_000) % NAVDATA_TIME_WRAP_S + (d_us % 1_000_000) * 1e-6
        return wrapped, bus_ns + latency, self.true_bus_ns(d_us)


def run(clock: DroneClock, drone: SimDrone, seconds: float, rate_hz: float, start_ns: int = T0) -> list[int]:
    """Feed `seconds` of navdata; return the error of every returned sample time [ns]."""
    errors = []
    step = int(S / rate_hz)
    for k in range(int(seconds * rate_hz)):
        time_s, receipt, truth = drone.sample(start_ns + k * step)
        errors.append(clock.update(time_s, receipt) - truth)
    return errors


def test_estimate_converges_to_the_true_offset() -> None:
    clock = DroneClock(window_s=10.0, min_latency_s=MIN_LAT_MS / 1000)
    drone = SimDrone(seed=1)
    errors = run(clock, drone, seconds=20, rate_hz=200)
    true_offset = T0 - drone.boot_us * US  # bus - drone
    # Latencies never go below the configured least one, so the estimate is never early, and with many packets
    # some travel close to the minimum.
    assert 0 <= clock.offset_ns - true_offset < 0.5 * MS
    after_1s = np.array(errors[200:])
    assert np.all(after_1s >= -US)  # microsecond rounding of the time option only
    assert np.max(after_1s) < 2 * MS
    # The very first sample can be off by at most its own extra latency, but it is still bounded.
    assert 0 <= errors[0] < 100 * MS
    assert clock.resets == 0 and clock.synced


def test_estimate_with_sparse_demo_rate_and_larger_latencies() -> None:
    clock = DroneClock(window_s=10.0, min_latency_s=MIN_LAT_MS / 1000)
    drone = SimDrone(seed=7, mean_extra_ms=20.0)
    errors = run(clock, drone, seconds=30, rate_hz=15)  # demo mode
    assert np.max(np.abs(errors[150:])) < 5 * MS  # within min latency + a few ms


def test_latencies_equal_to_the_minimum_give_the_exact_offset() -> None:
    clock = DroneClock(window_s=5.0, min_latency_s=0.010)
    for k in range(50):
        drone_s = 12.0 + k * 0.005
        clock.update(drone_s, T0 + k * 5 * MS + 10 * MS)
    assert clock.offset_ns == pytest.approx(T0 - 12 * S, abs=US)


def test_offset_before_any_update_is_zero_and_unsynced() -> None:
    clock = DroneClock()
    assert clock.offset_ns == 0
    assert not clock.synced
    assert clock.drone_ms_to_bus_ns(1000.0) is None


@pytest.mark.parametrize("rate", [1 - 1e-4, 1 + 1e-4])  # +-100 ppm, far more than two crystals drift
def test_follows_a_slow_drift_within_the_window(rate: float) -> None:
    window_s = 10.0
    clock = DroneClock(window_s=window_s, min_latency_s=MIN_LAT_MS / 1000)
    drone = SimDrone(seed=3, rate=rate)
    errors = run(clock, drone, seconds=300, rate_hz=50)
    offset_change_ms = 300 * abs(1 - rate) * 1e3  # 30 ms over the run
    assert offset_change_ms == pytest.approx(30.0)
    # Lag bounded by drift x window (1 ms) plus the latency noise, far below the 30 ms total change.
    lag_bound = abs(1 - rate) * window_s * S + 2 * MS
    assert np.max(np.abs(errors[500:])) < lag_bound
    assert abs(errors[-1]) < lag_bound


def test_without_a_window_drift_would_accumulate() -> None:
    # Control for the test above: a window as long as the run keeps the oldest minimum and lags by the drift.
    clock = DroneClock(window_s=600.0, min_latency_s=MIN_LAT_MS / 1000)
    drone = SimDrone(seed=3, rate=1 - 1e-4)
    errors = run(clock, drone, seconds=300, rate_hz=50)
    assert abs(errors[-1]) > 20 * MS


def test_unwraps_the_2048_s_time_option_wrap() -> None:
    clock = DroneClock(window_s=10.0, min_latency_s=MIN_LAT_MS / 1000)
    drone = SimDrone(seed=5, boot_s=NAVDATA_TIME_WRAP_S - 10.0)  # wraps 10 s into the run
    samples = [drone.sample(T0 + k * 5 * MS) for k in range(4000)]
    assert any(s[0] < 1.0 for s in samples[2000:]) and samples[0][0] > 2000  # the option really wrapped
    stamps = []
    for time_s, receipt, truth in samples:
        stamp = clock.update(time_s, receipt)
        stamps.append(stamp)
        assert abs(stamp - truth) < 50 * MS
    errors = np.array(stamps[400:]) - np.array([s[2] for s in samples[400:]])
    assert np.max(np.abs(errors)) < 2 * MS
    assert all(b > a for a, b in itertools.pairwise(stamps[400:]))
    assert clock.resets == 0


def test_drone_reboot_resets_the_estimate() -> None:
    clock = DroneClock(window_s=10.0, min_latency_s=MIN_LAT_MS / 1000)
    old = SimDrone(seed=11, boot_s=600.0)
    run(clock, old, seconds=5, rate_hz=200)
    # Back 3 s later (a restarted simulator; well inside the 10-s window, so the old minimum would still be
    # there): its clock reads 8 s.
    reboot_ns = T0 + 8 * S
    new = SimDrone(seed=12, boot_s=0.0)  # drone time 0 at T0, so 8 s at reboot_ns
    time_s, receipt, _ = new.sample(reboot_ns)
    assert 8.0 <= time_s < 8.001
    stamp = clock.update(time_s, receipt)
    assert clock.resets == 1
    # The first sample after the reboot already uses the new clock (receipt - least latency), not the old
    # offset that would put it ~600 s off.
    assert stamp == receipt - int(MIN_LAT_MS * MS)
    errors = [clock.update(t, r) - truth for t, r, truth in (new.sample(reboot_ns + k * 5 * MS) for k in range(1, 400))]
    assert max(abs(e) for e in errors[200:]) < 2 * MS
    assert clock.resets == 1


def test_small_reordering_is_not_a_reboot() -> None:
    clock = DroneClock(window_s=10.0, min_latency_s=0.0)
    clock.update(100.0, T0)
    clock.update(100.010, T0 + 10 * MS)
    clock.update(100.005, T0 + 11 * MS)  # a late packet
    assert clock.resets == 0
    assert clock.offset_ns == T0 - 100 * S


# --- PaVE milliseconds on the same clock ------------------------------------------------------------------------


def sync(clock: DroneClock, drone: SimDrone, seconds: float = 5.0, start_ns: int = T0) -> None:
    run(clock, drone, seconds=seconds, rate_hz=200, start_ns=start_ns)


def test_drone_ms_maps_on_the_navdata_clock() -> None:
    clock = DroneClock(window_s=10.0, min_latency_s=MIN_LAT_MS / 1000)
    drone = SimDrone(seed=21, boot_s=300.0)
    sync(clock, drone)
    for bus in (T0 + 4 * S, T0 + 4_900 * MS, T0 + 5_500 * MS):
        pave_ms = drone.drone_us(bus) / 1000
        mapped = clock.drone_ms_to_bus_ns(pave_ms)
        assert mapped is not None
        assert abs(mapped - drone.true_bus_ns(drone.drone_us(bus))) < 2 * MS


@pytest.mark.parametrize("boot_s", [3000.0, 2048.0 * 5 + 17.0, 4096.0 - 2.0])
def test_drone_ms_beyond_the_navdata_wrap(boot_s: float) -> None:
    """PaVE ms count since boot and run past 2048 s; the navdata seconds wrapped (several times) before the link
    started. The last case crosses a navdata wrap (at 4096 s) while syncing."""
    clock = DroneClock(window_s=10.0, min_latency_s=MIN_LAT_MS / 1000)
    drone = SimDrone(seed=31, boot_s=boot_s)
    sync(clock, drone)
    for bus in (T0 + 3 * S, T0 + 4_990 * MS, T0 + 5_800 * MS):
        d_us = drone.drone_us(bus)
        mapped = clock.drone_ms_to_bus_ns(d_us / 1000)
        assert mapped is not None
        assert abs(mapped - drone.true_bus_ns(d_us)) < 2 * MS, (boot_s, bus - T0)


def test_drone_ms_follows_a_wrap_during_video() -> None:
    clock = DroneClock(window_s=10.0, min_latency_s=MIN_LAT_MS / 1000)
    drone = SimDrone(seed=41, boot_s=4096.0 - 1.0)  # navdata wraps 1 s in
    sync(clock, drone, seconds=0.5)  # last navdata before the wrap
    # A video frame just after the wrap (PaVE ms past 4096 s) still maps next to the navdata clock.
    d_us = drone.drone_us(T0 + 1_200 * MS)
    mapped = clock.drone_ms_to_bus_ns(d_us / 1000)
    assert mapped is not None and abs(mapped - drone.true_bus_ns(d_us)) < 10 * MS
    sync(clock, drone, seconds=1.5, start_ns=T0 + 500 * MS)  # navdata after the wrap
    d_us = drone.drone_us(T0 + 1_900 * MS)  # a frame slightly older than the latest navdata
    mapped = clock.drone_ms_to_bus_ns(d_us / 1000)
    assert mapped is not None and abs(mapped - drone.true_bus_ns(d_us)) < 10 * MS


def test_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError):
        DroneClock(window_s=0.0)
    with pytest.raises(ValueError):
        DroneClock(min_latency_s=-0.001)


# --- Unwrapper --------------------------------------------------------------------------------------------------


def unwrap_all(values: list[float], period: float = 2048.0) -> list[float]:
    u = Unwrapper(period)
    return [u(v) for v in values]


def test_unwrapper_counts_wraps() -> None:
    assert unwrap_all([0, 1000, 2000, 10, 1000, 2000, 5]) == [0, 1000, 2000, 2058, 3048, 4048, 4101]


def test_unwrapper_small_backward_step_is_not_a_wrap() -> None:
    assert unwrap_all([1000, 500, 1500]) == [1000, 500, 1500]


def test_unwrapper_handles_reordering_across_a_wrap() -> None:
    assert unwrap_all([2047, 1, 2046.5, 2]) == [2047, 2049, 2046.5, 2050]


def test_unwrapper_never_unwraps_below_the_first_turn() -> None:
    # A forward jump of more than half a period before any wrap is taken as is.
    assert unwrap_all([1, 2047, 3]) == [1, 2047, 2051]


def test_unwrapper_reset_and_other_periods() -> None:
    u = Unwrapper(100.0)
    assert [u(v) for v in (90, 5, 95)] == [90, 105, 95]
    u.reset()
    assert u(5) == 5
    assert u(3) == 3
