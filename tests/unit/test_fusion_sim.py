"""FusionCore replayed on a simulated flight (SimDrone in process, services/fusion/simdata.py): filter consistency
(NEES), the 0.2 s prediction against ground truth, the disturbance states, the map scale, demo-rate navdata.

The flight: take-off, then 25 s of a PD pilot between random waypoints (±0.6 m, 0.8–1.4 m high, ±0.6 rad of yaw,
command noise), indoor turbulence (0.05 m/s² RMS, 1 s). Navdata at 200 Hz, 60 ms late; an oracle visual pose at
30 Hz, 135 ms late, σ 5 mm / 0.17°. The truth is never given to the filter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from schemas.navdata import Navdata
from services.fusion.config import FusionConfig
from services.fusion.core import FusionCore
from services.fusion.model import BX, BY
from services.fusion.simdata import SimRun, feed, rescale_map, simulate

CHI2_3DOF_95 = (0.2158, 9.3484)  # two-sided 95 % band of a χ²(3) variable
HORIZON_NS = 200_000_000


@pytest.fixture(scope="module")
def flight() -> SimRun:
    return simulate(25.0, seed=4)


@dataclass
class Replay:
    nees_position: np.ndarray
    nees_velocity: np.ndarray
    predicted_position_rms: float  # [m] predicted(now + 0.2 s) − truth(now + 0.2 s)
    unpredicted_position_rms: float  # [m] filtered state (its own time) − truth(now + 0.2 s)
    predicted_velocity_rms: float
    unpredicted_velocity_rms: float
    core: FusionCore


def replay(run: SimRun, cfg: FusionConfig) -> Replay:
    """Feed the flight in arrival order; evaluate after vision has run 2 s (NEES at every navdata packet, the
    prediction every 50 ms)."""
    core = FusionCore(cfg)
    nees_p, nees_v, pe, ue, pve, uve = [], [], [], [], [], []
    start = run.vision_start_ns + 2_000_000_000
    next_eval = start
    for arrival, kind, msg in run.events:
        feed(core, [(arrival, kind, msg)])
        if kind != "navdata" or arrival < start:
            continue
        k = run.index(core.filter_time_ns())
        x, P = core.filter.x, core.filter.P
        e = x[:3] - run.truth_position[k]
        ev = x[3:6] - run.truth_velocity[k]
        nees_p.append(float(e @ np.linalg.solve(P[:3, :3], e)))
        nees_v.append(float(ev @ np.linalg.solve(P[3:6, 3:6], ev)))
        if arrival >= next_eval and arrival + HORIZON_NS <= run.truth_t_ns[-1]:
            next_eval += 50_000_000
            st = core.state_at(arrival)  # what the service publishes at this instant
            kk = run.index(st.t_predicted_ns)
            xp = np.array(st.predicted.as_list())
            pe.append(xp[:3] - run.truth_position[kk])
            ue.append(x[:3] - run.truth_position[kk])
            pve.append(xp[3:6] - run.truth_velocity[kk])
            uve.append(x[3:6] - run.truth_velocity[kk])

    def rms(a: list[np.ndarray]) -> float:
        return float(np.sqrt(np.mean(np.sum(np.array(a) ** 2, axis=1))))

    return Replay(np.array(nees_p), np.array(nees_v), rms(pe), rms(ue), rms(pve), rms(uve), core)


@pytest.fixture(scope="module")
def fused(flight: SimRun) -> Replay:
    return replay(flight, FusionConfig())


def _in_band(nees: np.ndarray) -> float:
    lo, hi = CHI2_3DOF_95
    return float(np.mean((nees >= lo) & (nees <= hi)))


def test_filter_is_consistent_nees_inside_the_95_percent_band(fused: Replay) -> None:
    assert len(fused.nees_position) > 3000
    assert _in_band(fused.nees_position) >= 0.90
    assert _in_band(fused.nees_velocity) >= 0.90
    # and not grossly conservative either: the mean NEES of a 3-dof error is 3 when consistent
    assert 1.0 < fused.nees_position.mean() < 6.0
    assert 1.0 < fused.nees_velocity.mean() < 6.0


def test_prediction_beats_the_unpredicted_state(fused: Replay) -> None:
    assert fused.predicted_position_rms < 0.4 * fused.unpredicted_position_rms
    assert fused.predicted_velocity_rms < 0.6 * fused.unpredicted_velocity_rms
    assert fused.predicted_position_rms < 0.02  # [m]
    st = fused.core.delayed.stats
    assert st.late > 500 and st.too_old == 0  # every pose arrived late and was fused at its sample time
    counters = fused.core.filter.logic.counters
    assert counters.vision_fused >= 0.98 * counters.vision


def test_disturbance_states_improve_the_prediction(flight: SimRun, fused: Replay) -> None:
    # The force states together: the fast disturbance d and the slow wind w (indoors w takes the trim error and the
    # slow part of the turbulence, which d alone carried before the wind states; d alone now adds ~nothing here).
    # The wind's random walk is set for house-frontage's gusts (wind_process_noise_m_s_sqrt_s 0.3): indoors that
    # costs some of the gain — 0.031 m/s against 0.034 without the force states (0.026 at the former 0.1).
    without = replay(flight, FusionConfig(disturbance_states=False, wind_states=False))
    assert fused.predicted_velocity_rms < 0.93 * without.predicted_velocity_rms
    assert fused.predicted_position_rms < without.predicted_position_rms


def test_the_published_state_carries_the_navdata_velocity_bias_states(fused: Replay) -> None:
    # Control's coasting subtracts them from navdata's velocity (services/control/coast.py).
    core = fused.core
    st = core.state_at(core.filter_time_ns())
    assert (st.nav_velocity_bias_x, st.nav_velocity_bias_y) == (core.filter.x[BX], core.filter.x[BY])
    assert max(abs(st.nav_velocity_bias_x), abs(st.nav_velocity_bias_y)) < 0.15  # [m/s] 5σ of the bias prior
    assert (st.nav_velocity_bias_x, st.nav_velocity_bias_y) != (0.0, 0.0)


def test_scale_converges_from_a_map_20_percent_wrong(flight: SimRun) -> None:
    true_scale = 1.25  # [m per map unit]; the filter starts at 1.0 (20 % low)
    core = FusionCore(FusionConfig(scale_initial_m_per_unit=1.0))
    events = rescale_map(flight.events, true_scale)
    mid = flight.vision_start_ns + 15_000_000_000
    feed(core, [e for e in events if e[0] <= mid])
    x1, k1 = core.filter.x[:3].copy(), flight.index(core.filter_time_ns())
    feed(core, [e for e in events if e[0] > mid])
    x2, k2 = core.filter.x[:3].copy(), flight.index(core.filter_time_ns())
    est = core.filter.logic.scale
    assert core.scale.used_pairs >= 5
    assert abs(est / true_scale - 1.0) < 0.05
    st = core.state_at(core.filter_time_ns())
    assert st.map_scale == est and st.vision_used
    # Once the scale is known the motion is metric again (scale changes re-base the map's offset so the estimate
    # never jumps: the world origin moves, displacements are right).
    d_est, d_true = x2 - x1, flight.truth_position[k2] - flight.truth_position[k1]
    assert np.linalg.norm(d_est - d_true) < 0.05 * np.linalg.norm(d_true) + 0.01


def test_demo_rate_navdata_is_enough(flight: SimRun) -> None:
    """~15 Hz navdata (the link's default demo mode): every 13th packet of the 200 Hz stream."""
    nav = [e for e in flight.events if e[1] == "navdata"]
    keep = {id(e[2]) for e in nav[::13]}
    events = [e for e in flight.events if e[1] != "navdata" or id(e[2]) in keep]
    until = flight.vision_start_ns + 12_000_000_000
    core = FusionCore()
    feed(core, events, until_ns=until)
    k = flight.index(core.filter_time_ns())
    assert np.linalg.norm(core.filter.x[:3] - flight.truth_position[k]) < 0.02
    assert np.linalg.norm(core.filter.x[3:6] - flight.truth_velocity[k]) < 0.1
    assert isinstance(nav[0][2], Navdata)


@pytest.fixture(scope="module")
def tracked_flight() -> SimRun:
    """A flight with the simulator's own stand-in tracker (services/sim/oracle.py, as `dronestab sim
    --oracle-vision` runs it in the college room): depth-dependent noise (~1 cm at the far wall), 135 ± 5 ms late,
    3 % dropouts and bursts of 10 lost frames. Generated deterministically (seeded) each time: a golden replay."""
    from services.sim.oracle import OracleVision
    from services.sim.scene import load_scene

    return simulate(15.0, seed=2, tracker=OracleVision(load_scene("college-room"), seed=2))


def test_filter_is_consistent_on_the_simulators_tracker(tracked_flight: SimRun) -> None:
    """NEES of position and velocity inside the two-sided 95 % χ²(3) band for ≥ 90 % of the samples, with the
    poses as noisy, late and gappy as the hold experiment's."""
    run = tracked_flight
    poses = [m for _, k, m in run.events if k == "vision"]
    frames = (run.truth_t_ns[-1] - run.vision_start_ns) / 1e9 * 30.0
    assert 0.85 * frames < len(poses) < 0.99 * frames  # the dropouts are there
    r = replay(run, FusionConfig())
    assert len(r.nees_position) > 1500
    assert _in_band(r.nees_position) >= 0.90, _in_band(r.nees_position)
    assert _in_band(r.nees_velocity) >= 0.90, _in_band(r.nees_velocity)
    # neither over- nor under-confident (a 3-dof NEES averages 3): a vision covariance floor of 3 cm gives 1.6, five
    # times the velocity process noise 1.7
    assert 2.0 < r.nees_position.mean() < 4.5
    assert 2.0 < r.nees_velocity.mean() < 4.5
    counters = r.core.filter.logic.counters
    assert counters.vision_resets == 1  # only the first map: no re-base after the bursts
    assert counters.vision_fused >= 0.97 * len(poses)
