"""The map consistency guard (services/fusion/consistency.py): a visual map whose motion disagrees with navdata is
refused — by the guard alone on scripted displacements, and in the whole fusion core on a scripted flight whose
visual poses turn the wrong way; a correct map on the same flight is never refused, and control hovers on it."""

from __future__ import annotations

import msgspec
import numpy as np

from schemas.geometry import Vec3
from services.fusion.config import FusionConfig
from services.fusion.consistency import MapConsistency
from tests.unit.test_fusion_ekf import run_core, scripted

MS = 1_000_000
T0 = 1_000_000_000_000


def _feed(mc: MapConsistency, v_nav: tuple[float, float], v_vis: tuple[float, float], seconds: float,
          reset_counter: int = 0, t0: int = T0) -> list[bool]:  # fmt: skip
    """Navdata at 200 Hz and vision at 30 Hz (sample times, vision 135 ms older than the newest navdata)."""
    out = []
    for k in range(int(seconds * 200)):
        t = t0 + k * 5 * MS
        mc.add_navdata(t, v_nav[0], v_nav[1], True)
        if k % 7 == 0 and k * 5 * MS > 135 * MS:
            tv = t - 135 * MS
            s = (tv - t0) * 1e-9
            out.append(mc.add_vision(tv, v_vis[0] * s, v_vis[1] * s, reset_counter))
    return out


def test_agreeing_motion_is_never_refused_and_a_hover_never_judged() -> None:
    mc = MapConsistency(FusionConfig())
    assert not any(_feed(mc, (0.4, -0.2), (0.42, -0.19), 8.0))  # 5 % optical-flow scale error: fine
    assert mc.comparisons >= 10 and mc.failing == 0 and not mc.refused
    assert mc.last is not None and mc.last.error_m < mc.last.limit_m


def test_opposite_motion_refuses_the_map_after_the_configured_windows_and_a_new_map_starts_afresh() -> None:
    cfg = FusionConfig()
    mc = MapConsistency(cfg)
    verdicts = _feed(mc, (0.3, 0.0), (-0.3, 0.0), 6.0)
    assert verdicts.count(True) == 1 and 0 in mc.refused
    # window 1.5 s + two more 0.5 s steps of disagreement, after the first window filled (vision starts at 0.135 s)
    k = verdicts.index(True)
    t_refused = (k * 7 * 5 + 135) * 1e-3 - 0.135
    assert 2.3 <= t_refused <= 3.2, t_refused
    assert "disagrees with navdata" in mc.reason and "+0.45" in mc.reason and "-0.45" in mc.reason
    # a refused map stays refused; the next map is judged on its own
    assert not any(_feed(mc, (0.3, 0.0), (0.3, 0.0), 4.0, reset_counter=1, t0=T0 + 10_000_000_000))
    assert mc.refused == {0}


def test_a_dropout_of_navdata_velocity_during_a_push_does_not_refuse() -> None:
    """Over untextured floor the bottom camera reports 0 while a 20 cm push moves the drone (0.15 m/s)."""
    mc = MapConsistency(FusionConfig())
    assert not any(_feed(mc, (0.0, 0.0), (0.0, 0.15), 3.0))


def _turned(events: list, after_s: float) -> list:
    """The scripted flight with its visual positions turned 180° about the vertical after `after_s`: a map whose
    motion points the wrong way (the orientation left as it was, as a mis-initialised map shows it)."""
    out = []
    anchor: np.ndarray | None = None
    t_start = events[0][2].t_sample_ns
    for arrival, kind, msg in events:
        if kind == "vision" and (msg.t_sample_ns - t_start) * 1e-9 >= after_s:
            p = msg.T_map_cam.position
            v = np.array([p.x, p.y, p.z])
            if anchor is None:
                anchor = v.copy()
            w = anchor + np.array([-(v[0] - anchor[0]), -(v[1] - anchor[1]), v[2] - anchor[2]])
            msg = msgspec.structs.replace(msg, T_map_cam=msgspec.structs.replace(msg.T_map_cam, position=Vec3(*w)))
        out.append((arrival, kind, msg))
    return out


def test_the_fusion_core_refuses_a_map_turning_the_wrong_way_and_keeps_a_right_one() -> None:
    sc = scripted(14.0, seed=3)
    right = run_core(sc.events, FusionConfig(scale_estimation=False))
    assert right.filter.logic.counters.vision_refused == 0 and not right.consistency.refused
    assert right.consistency.comparisons > 10
    st = right.state_at(right.filter_time_ns())
    assert st.vision_used and not st.vision_refused

    wrong = run_core(_turned(sc.events, 4.0), FusionConfig(scale_estimation=False))
    assert wrong.consistency.refused == {0}, wrong.consistency.last
    assert wrong.filter.logic.counters.vision_refused > 0
    st = wrong.state_at(wrong.filter_time_ns())
    assert st.vision_refused and not st.vision_used and st.vision_lost
    assert "disagrees with navdata" in str(wrong.status()["map_refused"])
    # with the check off the same flight is fused as it comes (what the guard prevents)
    off = run_core(_turned(sc.events, 4.0), FusionConfig(scale_estimation=False, map_check=False))
    assert not off.consistency.refused and off.state_at(off.filter_time_ns()).vision_used


def test_control_hovers_on_a_refused_map_and_says_why() -> None:
    from schemas.fusion_state import FusionState
    from schemas.navdata import Navdata
    from services.control.config import SafetyConfig
    from services.control.safety import Safety

    nav = Navdata(t_sample_ns=T0, flying=True, ctrl_state=(4 << 16), battery_pct=80.0)
    cov = np.diag([1e-4] * 10).ravel().tolist()
    st = FusionState(t_sample_ns=T0, covariance=cov, vision_used=False, vision_lost=True, vision_refused=True)
    a = Safety(SafetyConfig()).assess(st, nav, T0 + 10 * MS)
    assert "disagrees with navdata" in a.hover_vision
    ok = msgspec.structs.replace(st, vision_refused=False, vision_used=True, vision_lost=False)
    assert Safety(SafetyConfig()).assess(ok, nav, T0 + 10 * MS).hover_vision == ""


def _cut(hole: bool) -> MapConsistency:
    """A 3 s WiFi cut: the drone drifts 0.4 m/s on its own, vision sees it. `hole`: navdata is missing during the
    cut (as it is); else navdata reports zero velocity throughout (what a filter integrating across the hole sees)."""
    mc = MapConsistency(FusionConfig())
    for k in range(int(8.0 * 200)):
        t = T0 + k * 5 * MS
        ts = k * 0.005
        if not (hole and 3.0 <= ts < 6.0):
            mc.add_navdata(t, 0.0, 0.0, True)
        if k % 7 == 0 and ts > 0.135:
            tv = t - 135 * MS
            sv = (tv - T0) * 1e-9
            mc.add_vision(tv, 0.0, 0.4 * min(max(sv - 3.0, 0.0), 3.0), 0)
    return mc


def test_a_hole_in_navdata_gives_no_verdict_across_it() -> None:
    mc = _cut(hole=True)
    assert not mc.refused
    assert mc.comparisons >= 4  # verdicts before and after the hole
    assert _cut(hole=False).refused == {0}  # the same drift against a navdata that claims no motion is refused
