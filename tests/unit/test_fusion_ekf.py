"""FusionCore on scripted data (no simulator): delay compensation, yaw offset and jumps, floor steps, the gate,
vision lost and re-acquired, map resets.

The scripted truth is the process model itself driven by a smooth command sequence (commands take effect 60 ms
after they are sent, as on the drone); navdata (200 Hz, 60 ms late) and visual poses (30 Hz, 135 ms late) are
measured from it with small noise.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import msgspec
import numpy as np
import pytest

from dronestab.rotations import rotation_world_body
from schemas.base import Message
from schemas.control_command import ControlCommand
from schemas.geometry import Pose, Quat, Vec3
from schemas.navdata import Navdata
from schemas.vision_pose import VisionPose
from services.fusion import model as m
from services.fusion.buffer import CommandBuffer
from services.fusion.config import FusionConfig
from services.fusion.core import FusionCore, command_sample
from services.fusion.ekf import camera_mount
from services.fusion.model import ModelParams
from services.fusion.simdata import _quat_of, _rodrigues

T0 = 1_700_000_000_000_000_000
MS = 1_000_000
DT_NS = 5 * MS


@dataclass
class Script:
    """Scripted inputs: (arrival_ns, kind, message), plus the truth (16-state) at every 5 ms sample."""

    events: list[tuple[int, str, Message]] = field(default_factory=list)
    truth: dict[int, np.ndarray] = field(default_factory=dict)

    def on_time(self) -> list[tuple[int, str, Message]]:
        """The same inputs in sample-time order (what a filter without delays would see)."""
        return sorted(self.events, key=lambda e: (e[2].t_sample_ns, {"command": -1, "navdata": 0, "vision": 1}[e[1]]))


RESET_MAP_T = np.eye(4)  # world → map after a scripted map reset: a new map frame, turned 1.2 rad and shifted
RESET_MAP_T[:3, :3] = rotation_world_body(0.0, 0.0, 1.2)
RESET_MAP_T[:3, 3] = (3.0, -1.0, 0.5)


def camera_in_map(x: np.ndarray, map_T: np.ndarray, R_bc: np.ndarray, t_bc: np.ndarray) -> np.ndarray:
    """T_map_cam of the state x (16-state) through the world → map transform and the camera mount."""
    T_wb = np.eye(4)
    T_wb[:3, :3] = rotation_world_body(x[m.ROLL], x[m.PITCH], x[m.YAW])
    T_wb[:3, 3] = x[:3]
    T_bc = np.eye(4)
    T_bc[:3, :3], T_bc[:3, 3] = R_bc, t_bc
    result: np.ndarray = map_T @ T_wb @ T_bc
    return result


def scripted(
    duration_s: float,
    *,
    seed: int = 0,
    moving: bool = True,
    yaw_offset: float = 1.0,
    vision: bool = True,
    blackouts: tuple[tuple[float, float], ...] = (),
    outliers: tuple[float, ...] = (),
    yaw_jump_at: float | None = None,
    yaw_jump_rad: float = math.radians(160.0),
    floor_step_at: float | None = None,
    floor_step_m: float = 0.3,
    map_reset_at: float | None = None,
    lost_reports: tuple[float, ...] = (),
) -> Script:
    cfg = FusionConfig()
    p = ModelParams.from_config(cfg)
    rng = np.random.default_rng(seed)
    R_bc, t_bc = camera_mount(cfg)
    x = np.zeros(m.N_STATES)
    x[m.PZ] = 1.0
    x[m.YAW] = 0.4
    cmds = CommandBuffer(round(cfg.control_delay_s * 1e9))
    sc = Script()
    n = round(duration_s / 0.005)
    floor = 0.0
    reset_counter = 0
    map_T = np.eye(4)  # world → map after a map reset (a new, unrelated map frame)
    for k in range(n + 1):
        t_ns = T0 + k * DT_NS
        ts = k * 0.005
        if k % 6 == 0:  # 33.3 Hz commands
            if moving:
                u = (
                    0.3 * math.sin(0.7 * ts),
                    0.3 * math.sin(0.5 * ts + 1.0),
                    0.2 * math.sin(0.3 * ts),
                    0.2 * math.sin(0.4 * ts),
                )
                cmd = ControlCommand(t_sample_ns=t_ns, hover=False, roll=u[0], pitch=u[1], yaw_rate=u[2], vz=u[3])
            else:
                cmd = ControlCommand(t_sample_ns=t_ns, hover=True)
            cmds.add(t_ns, cmd.ttl_ms * MS, command_sample(cmd))
            sc.events.append((t_ns, "command", cmd))
        if k:
            x = m.step(x, cmds.at(t_ns - DT_NS), 0.005, p)
        sc.truth[t_ns] = x.copy()
        if floor_step_at is not None and ts >= floor_step_at:
            floor = floor_step_m
        off = yaw_offset + (yaw_jump_rad if yaw_jump_at is not None and ts >= yaw_jump_at else 0.0)
        c, s = math.cos(x[m.YAW]), math.sin(x[m.YAW])
        vx, vy = x[m.VX], x[m.VY]
        nav = Navdata(
            t_sample_ns=t_ns,
            flying=True,
            roll=x[m.ROLL] + 0.001 * rng.standard_normal(),
            pitch=x[m.PITCH] + 0.001 * rng.standard_normal(),
            yaw=m.wrap_angle(x[m.YAW] + off + 0.001 * rng.standard_normal()),
            altitude=round(x[m.PZ] - floor + 0.005 * rng.standard_normal(), 3),
            v_body=Vec3(
                c * vx + s * vy + 0.05 * rng.standard_normal(), -s * vx + c * vy + 0.05 * rng.standard_normal()
            ),
        )
        sc.events.append((t_ns + 60 * MS, "navdata", nav))
        if vision and k % 7 == 0 and ts > 0.5:  # ~28.6 Hz
            if map_reset_at is not None and ts >= map_reset_at and reset_counter == 0:
                reset_counter = 1
                map_T = RESET_MAP_T
            T_mc = camera_in_map(x, map_T, R_bc, t_bc)
            pos = T_mc[:3, 3] + 0.003 * rng.standard_normal(3)
            if any(abs(ts - to) < 0.02 for to in outliers):
                pos = pos + np.array([0.5, 0.4, -0.3])
            R = _rodrigues(0.002 * rng.standard_normal(3)) @ T_mc[:3, :3]
            lost = any(a <= ts < b for a, b in blackouts)
            if lost:
                continue  # no pose at all during a blackout
            quality = "lost" if any(abs(ts - tl) < 0.02 for tl in lost_reports) else "good"
            pose = VisionPose(
                t_sample_ns=t_ns,
                T_map_cam=Pose(position=Vec3(*map(float, pos)), orientation=Quat(*_quat_of(R))),
                covariance=np.diag([0.003**2] * 3 + [0.002**2] * 3).ravel().tolist(),
                quality=quality,
                reset_counter=reset_counter,
                source="oracle",
            )
            sc.events.append((t_ns + 135 * MS, "vision", pose))
    sc.events.sort(key=lambda e: e[0])
    return sc


def run_core(
    events: list[tuple[int, str, Message]], cfg: FusionConfig | None = None, probe: object = None
) -> FusionCore:
    core = FusionCore(cfg or FusionConfig(scale_estimation=False))
    for arrival, kind, msg in events:
        if kind == "navdata":
            assert isinstance(msg, Navdata)
            core.on_navdata(msg, arrival)
        elif kind == "vision":
            assert isinstance(msg, VisionPose)
            core.on_vision(msg, arrival)
        else:
            assert isinstance(msg, ControlCommand)
            core.on_command(msg)
        if probe is not None:
            probe(core, arrival, kind)  # type: ignore[operator]
    return core


def _truth(sc: Script, core: FusionCore) -> np.ndarray:
    return sc.truth[core.filter_time_ns()]


def test_a_late_pose_fused_by_rewind_equals_fusing_it_on_time() -> None:
    sc = scripted(4.0)
    late = run_core(sc.events)
    on_time = run_core(sc.on_time())
    assert late.delayed.stats.late > 80  # every pose came ~135 ms late and was fused by rewind + replay
    assert on_time.delayed.stats.late == 0
    assert late.filter_time_ns() == on_time.filter_time_ns()
    np.testing.assert_allclose(late.filter.x, on_time.filter.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(late.filter.P, on_time.filter.P, rtol=0, atol=1e-15)
    assert late.filter.logic.counters == on_time.filter.logic.counters  # a replay never counts twice


def test_scripted_flight_tracks_the_truth() -> None:
    sc = scripted(6.0)
    core = run_core(sc.events)
    x, xt = core.filter.x, _truth(sc, core)
    assert np.linalg.norm(x[:3] - xt[:3]) < 0.01
    assert np.linalg.norm(x[3:6] - xt[3:6]) < 0.03
    assert abs(m.wrap_angle(x[m.YAW] - xt[m.YAW])) < math.radians(0.5)
    st = core.state_at(core.filter_time_ns() + 60 * MS)
    assert st.vision_used and not st.vision_lost
    assert st.t_predicted_ns == core.filter_time_ns() + 60 * MS + round(core.config.prediction_horizon_s * 1e9)
    xp = sc.truth.get(st.t_predicted_ns)
    if xp is not None:
        assert abs(st.predicted.x - xp[0]) < 0.01 and abs(st.predicted.y - xp[1]) < 0.01
    # The disturbance estimate (for the controller's feed-forward): the external force per mass at the predicted
    # time, d + c_drag·w (the disturbance and the wind's drag), its variance carried to the same time, informed
    # (below the prior of the sum) but never below the filter's own variance of that sum.
    x_pred = core.predict(st.t_predicted_ns)
    c = core.config.drag_1_s
    assert st.disturbance_x == pytest.approx(x_pred[m.DX] + c * x_pred[m.WX])
    assert st.disturbance_y == pytest.approx(x_pred[m.DY] + c * x_pred[m.WY])
    prior = core.config.disturbance_sigma_m_s2**2 + (c * core.config.wind_sigma_m_s) ** 2
    P = core.filter.P
    for d, w, var in ((m.DX, m.WX, st.disturbance_var_x), (m.DY, m.WY, st.disturbance_var_y)):
        own = P[d, d] + c * c * P[w, w] + 2 * c * P[d, w]
        assert own <= var < 0.1 * prior


def test_yaw_offset_is_estimated_and_a_160_degree_jump_is_handled() -> None:
    sc = scripted(8.0, yaw_offset=1.0, yaw_jump_at=5.0)
    yaws: list[tuple[int, float, float]] = []

    def probe(core: FusionCore, arrival: int, kind: str) -> None:
        if kind == "navdata" and core.initialised:
            yaws.append((core.filter_time_ns(), float(core.filter.x[m.YAW]), float(core.filter.x[m.YAW_OFFSET])))

    core = run_core(sc.events, probe=probe)
    assert core.filter.logic.counters.yaw_jumps == 1
    before = [off for t, _, off in yaws if T0 + 4_000 * MS < t < T0 + 4_900 * MS]
    assert abs(m.wrap_angle(np.mean(before) - 1.0)) < math.radians(0.5)
    after = yaws[-1][2]
    assert abs(m.wrap_angle(after - (1.0 + math.radians(160.0)))) < math.radians(0.5)
    # The world yaw did not jump with the navdata yaw: it follows the truth throughout.
    errs = [abs(m.wrap_angle(y - sc.truth[t][m.YAW])) for t, y, _ in yaws if t > T0 + 2_000 * MS]
    assert max(errs) < math.radians(1.0)


def test_yaw_jump_without_vision_keeps_the_heading() -> None:
    sc = scripted(4.0, moving=False, vision=False, yaw_offset=-0.5, yaw_jump_at=2.0)
    yaws: list[float] = []
    core = run_core(sc.events, probe=lambda c, a, k: yaws.append(float(c.filter.x[m.YAW])) if c.initialised else None)
    assert core.filter.logic.counters.yaw_jumps == 1
    assert max(abs(m.wrap_angle(y - yaws[0])) for y in yaws) < math.radians(1.0)


def test_an_altitude_step_is_a_floor_change_not_a_climb() -> None:
    sc = scripted(4.0, moving=False, vision=False, floor_step_at=2.0, floor_step_m=0.3)
    zs: list[float] = []
    core = run_core(sc.events, probe=lambda c, a, k: zs.append(float(c.filter.x[m.PZ])) if c.initialised else None)
    assert core.filter.logic.counters.floor_steps == 1
    assert max(zs[100:]) - min(zs[100:]) < 0.02  # the altimeter dropped 0.3 m, the state did not move
    assert core.filter.x[m.FLOOR] == pytest.approx(0.3, abs=0.02)


def test_the_gate_rejects_an_outlier_pose() -> None:
    clean = run_core(scripted(4.0, seed=3).events)
    sc = scripted(4.0, seed=3, outliers=(3.0,))
    d2: list[float] = []
    core = run_core(sc.events, probe=lambda c, a, k: d2.append(c.filter.last_innovation.get("vision_d2", 0.0)))
    assert core.filter.logic.counters.vision_gated == 1
    assert max(d2) > FusionConfig().gate_chi2
    assert np.linalg.norm(core.filter.x[:3] - clean.filter.x[:3]) < 0.002
    assert core.filter.logic.tracking


def test_vision_lost_runs_on_navdata_with_growing_covariance_then_reacquires_after_three_frames() -> None:
    cfg = FusionConfig(scale_estimation=False)
    sc = scripted(7.0, blackouts=((3.0, 4.5),))
    trace: list[tuple[int, float, bool]] = []
    fused_after: list[int] = []

    def probe(core: FusionCore, arrival: int, kind: str) -> None:
        if not core.initialised:
            return
        L = core.filter.logic
        trace.append((core.filter_time_ns(), float(np.trace(core.filter.P[:3, :3])), L.tracking))
        if kind == "vision" and core.filter_time_ns() > T0 + 4_500 * MS:
            fused_after.append(L.counters.vision_fused)

    core = run_core(sc.events, cfg, probe)
    during = [(t, tr) for t, tr, tracking in trace if not tracking and T0 + 3_400 * MS < t < T0 + 4_500 * MS]
    assert during, "vision must be declared lost within the 0.3 s timeout"
    lost_at = min(t for t, _, tracking in trace if not tracking and t > T0 + 3_000 * MS)
    assert lost_at - (T0 + 3_000 * MS) < 400 * MS  # the last pose before the blackout + 0.3 s
    variances = [tr for _, tr in during]
    assert variances[-1] > 3 * variances[0]
    assert all(b >= a for a, b in itertools.pairwise(variances))  # grows monotonically
    st = core.state_at(core.filter_time_ns())
    assert st.vision_used and core.filter.logic.counters.vision_reacquired == 1
    # The first two frames after the blackout were not fused, the third was.
    first = fused_after[0]
    assert fused_after[:3] == [first, first, first + 1]
    assert np.linalg.norm(core.filter.x[:3] - _truth(sc, core)[:3]) < 0.01


def test_lost_quality_report_drops_vision_at_once() -> None:
    sc = scripted(3.0, lost_reports=(2.0,))
    states: list[bool] = []
    run_core(sc.events, probe=lambda c, a, k: states.append(c.filter.logic.tracking) if k == "vision" else None)
    assert False in states[20:]  # the report dropped tracking ...
    assert states[-1]  # ... and three good frames took it back


def test_a_new_map_is_aligned_onto_the_estimate_without_a_jump() -> None:
    sc = scripted(6.0, map_reset_at=3.0)
    xs: list[np.ndarray] = []
    core = run_core(sc.events, probe=lambda c, a, k: xs.append(c.filter.x[:3].copy()) if c.initialised else None)
    assert core.filter.logic.counters.map_alignments == 1
    steps = np.linalg.norm(np.diff(np.array(xs[200:]), axis=0), axis=1)
    assert steps.max() < 0.01
    assert np.linalg.norm(core.filter.x[:3] - _truth(sc, core)[:3]) < 0.02
    assert core.filter.logic.tracking


def test_the_state_is_published_in_the_visual_map_as_the_trackers_prior() -> None:
    """`FusionState.T_map_cam` is the inverse of the vision measurement model: after a map reset (a new map frame,
    rotated 1.2 rad and shifted) it equals the truth camera pose in that new map, to the filter's accuracy."""
    from schemas.fusion_state import FusionState

    before = FusionCore().state_at(T0)
    assert before.map_reset_counter == -1 and before.T_map_cam == [] and before.v_map_cam == []
    sc = scripted(6.0, map_reset_at=3.0)
    core = run_core(sc.events)
    st: FusionState = core.state_at(core.filter_time_ns())
    assert st.map_reset_counter == 1
    x = _truth(sc, core)
    R_bc, t_bc = camera_mount(FusionConfig())
    map_T = RESET_MAP_T
    truth = camera_in_map(x, map_T, R_bc, t_bc)
    T = np.array(st.T_map_cam).reshape(4, 4)
    assert np.linalg.norm(T[:3, 3] - truth[:3, 3]) < 0.02
    dR = T[:3, :3].T @ truth[:3, :3]
    assert math.degrees(math.acos(min(1.0, (np.trace(dR) - 1.0) / 2.0))) < 1.0
    v_truth = map_T[:3, :3] @ x[[m.VX, m.VY, m.VZ]]
    assert np.linalg.norm(np.array(st.v_map_cam) - v_truth) < 0.05


def test_state_before_any_navdata_is_flagged_lost() -> None:
    core = FusionCore()
    st = core.state_at(T0)
    assert st.vision_lost and not st.vision_used and st.t_sample_ns == 0
    # a pose before any navdata is ignored, not fused into nothing
    core.on_vision(VisionPose(t_sample_ns=T0, quality="good"))
    assert not core.initialised


def test_command_buffer_segments_and_expiry() -> None:
    buf = CommandBuffer(60 * MS)
    a, b = m.Command(0.1, 0, 0, 0, False), m.Command(0.2, 0, 0, 0, False)
    buf.add(T0, 150 * MS, a)
    buf.add(T0 + 100 * MS, 150 * MS, b)
    assert buf.at(T0 + 59 * MS) == m.HOVER and buf.at(T0 + 60 * MS) == a and buf.at(T0 + 160 * MS) == b
    assert buf.at(T0 + 310 * MS) == m.HOVER  # b's ttl ran out
    segs = buf.segments(T0, T0 + 400 * MS)
    assert [(s[0] - T0) // MS for s in segs] == [0, 60, 160, 310]
    assert [s[2] for s in segs] == [m.HOVER, a, b, m.HOVER]


def test_state_message_round_trips_the_codec() -> None:
    from schemas import codec
    from schemas.fusion_state import FusionState

    core = run_core(scripted(2.0).events)
    st = core.state_at(core.filter_time_ns() + 60 * MS)
    back = codec.decode(codec.encode(st), FusionState)
    assert back == st
    assert len(st.covariance) == 100 and np.all(np.diag(np.array(st.covariance).reshape(10, 10)) > 0)
    assert msgspec.structs.asdict(st.state)["z"] == pytest.approx(core.filter.x[m.PZ])


def test_a_numerical_failure_restarts_the_filter_instead_of_publishing_garbage() -> None:
    sc = scripted(2.0)
    core = run_core(sc.events[: len(sc.events) // 2])
    before = core.filter.logic.reset_counter
    core.filter.P[0, 0] = float("nan")
    rest = [e for e in sc.events[len(sc.events) // 2 :] if e[1] == "navdata"]
    assert isinstance(rest[0][2], Navdata)
    core.on_navdata(rest[0][2], rest[0][0])
    assert core.restarts == 1 and not core.initialised
    for arrival, _, msg in rest[1:5]:
        assert isinstance(msg, Navdata)
        core.on_navdata(msg, arrival)
    st = core.state_at(core.filter_time_ns())  # finite again: the message validates
    assert st.reset_counter == before + 1 and st.vision_lost


def _garbled_first_poses(events: list[tuple[int, str, Message]], map_counter: int, n: int) -> list:
    """The events with the first n poses of map `map_counter` turned "poor" and 1 km off (a tracker's first
    frames on a fresh map that have not converged: house frontage, session 7)."""
    out, left = [], n
    for arrival, kind, msg in events:
        if left and kind == "vision" and isinstance(msg, VisionPose) and msg.reset_counter == map_counter:
            p = msg.T_map_cam.position
            far = msgspec.structs.replace(p, x=p.x + 1000.0, y=p.y - 600.0)
            msg = msgspec.structs.replace(
                msg, quality="poor", T_map_cam=msgspec.structs.replace(msg.T_map_cam, position=far)
            )
            left -= 1
        out.append((arrival, kind, msg))
    return out


def test_a_new_map_is_taken_on_its_first_good_pose_not_on_a_poor_one() -> None:
    sc = scripted(6.0)
    first_map = next(m_.reset_counter for _, k, m_ in sc.events if k == "vision" and isinstance(m_, VisionPose))
    xs: list[np.ndarray] = []
    core = run_core(
        _garbled_first_poses(sc.events, first_map, 5),
        probe=lambda c, a, k: xs.append(c.filter.x[:3].copy()) if c.initialised else None,
    )
    assert core.filter.logic.counters.vision_new_map_waits == 5
    assert max(float(np.linalg.norm(x[:2])) for x in xs) < 5.0  # never near the garbled 1 km
    assert np.linalg.norm(core.filter.x[:3] - _truth(sc, core)[:3]) < 0.02
    assert core.filter.logic.tracking


def test_a_later_map_is_aligned_on_its_first_good_pose() -> None:
    sc = scripted(6.0, map_reset_at=3.0)
    counters = sorted({m_.reset_counter for _, k, m_ in sc.events if k == "vision" and isinstance(m_, VisionPose)})
    assert len(counters) == 2
    xs: list[np.ndarray] = []
    core = run_core(
        _garbled_first_poses(sc.events, counters[1], 4),
        probe=lambda c, a, k: xs.append(c.filter.x[:3].copy()) if c.initialised else None,
    )
    assert core.filter.logic.counters.vision_new_map_waits == 4
    assert core.filter.logic.counters.map_alignments == 1
    steps = np.linalg.norm(np.diff(np.array(xs[200:]), axis=0), axis=1)
    assert steps.max() < 0.01  # aligned on a good pose: no jump
    assert np.linalg.norm(core.filter.x[:3] - _truth(sc, core)[:3]) < 0.02
