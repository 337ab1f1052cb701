"""The bounds on fusion's inflated update (services/fusion/ekf.py `_inflate_on_consistent_rejections`; issue 6,
house-frontage seed 0, where a map from a wrong init move left fusion gating and re-basing until its position
covariance trace reached 88 m²): consecutive agreeing poses outside the gate are fused inflated when their
innovation is push-sized, with the velocity σ raised to at most `vision_inflate_max_speed_m_s`; an innovation longer
than `vision_inflate_max_m` (a broken map) is never inflated into, it waits for the re-base."""

from __future__ import annotations

import math

import msgspec

from schemas.vision_pose import VisionPose
from services.fusion import model as m
from services.fusion.config import FusionConfig
from services.fusion.core import FusionCore
from tests.unit.test_fusion_ekf import MS, T0, run_core, scripted

JUMP_AT_NS = T0 + 3_000 * MS  # [ns] sample time from which every visual pose is shifted


def _shifted(offset_m: tuple[float, float, float], duration_s: float = 5.0) -> list[tuple[int, str, object]]:
    """A hovering scripted flight whose visual poses jump by `offset_m` (map frame) from 3 s on and stay there: a
    push the model missed (short) or a map that went wrong (long)."""
    out: list[tuple[int, str, object]] = []
    for arrival, kind, msg in scripted(duration_s, seed=2, moving=False).events:
        if kind == "vision" and isinstance(msg, VisionPose) and msg.t_sample_ns >= JUMP_AT_NS:
            p = msg.T_map_cam.position
            pos = msgspec.structs.replace(p, x=p.x + offset_m[0], y=p.y + offset_m[1], z=p.z + offset_m[2])
            msg = msgspec.structs.replace(msg, T_map_cam=msgspec.structs.replace(msg.T_map_cam, position=pos))
        out.append((arrival, kind, msg))
    return out


def _run(offset_m: tuple[float, float, float], cfg: FusionConfig) -> tuple[FusionCore, float]:
    """The core after the flight and the largest horizontal velocity σ [m/s] an inflation left (navdata's speed
    pulls it back within a few samples, so it is watched inside the filter)."""
    worst = {"sv": 0.0}

    def probe(core: FusionCore, arrival: int, kind: str) -> None:
        f = core.filter
        if "wrapped" not in worst:  # watch the inflation itself (the filter object lives as long as the core)
            worst["wrapped"] = 1.0
            inflate = f._inflate_on_consistent_rejections

            def watched(*a: object) -> object:
                out = inflate(*a)  # type: ignore[arg-type]
                if out is not None:
                    worst["sv"] = max(worst["sv"], math.sqrt(max(f.P[m.VX, m.VX], f.P[m.VY, m.VY])))
                return out

            f._inflate_on_consistent_rejections = watched  # type: ignore[method-assign, assignment]

    core = run_core(_shifted(offset_m), cfg, probe)  # type: ignore[arg-type]
    return core, worst["sv"]


def _cfg(**kw: float) -> FusionConfig:
    return FusionConfig(scale_estimation=False, **kw)  # type: ignore[arg-type]


def test_a_push_sized_jump_is_inflated_into_with_the_velocity_sigma_capped() -> None:
    core, sv = _run((0.3, 0.0, 0.0), _cfg())
    c = core.filter.logic.counters
    assert c.vision_inflations >= 1 and c.vision_resets == 1  # only the first map's re-base
    assert abs(core.filter.x[m.PX] - 0.3) < 0.05  # it follows the poses
    assert 1.0 < sv <= FusionConfig().vision_inflate_max_speed_m_s + 1e-9  # 2·0.3/(2/30 s) = 9 m/s, capped at 3
    uncapped, sv_uncapped = _run((0.3, 0.0, 0.0), _cfg(vision_inflate_max_speed_m_s=100.0))
    assert uncapped.filter.logic.counters.vision_inflations >= 1 and sv_uncapped > 5.0


def test_a_map_sized_jump_is_not_inflated_into_and_waits_for_the_rebase() -> None:
    core, _ = _run((2.0, -1.0, 0.0), _cfg())
    c = core.filter.logic.counters
    assert c.vision_inflations == 0
    assert c.vision_resets == 2  # the first map, then the re-base after vision_reset_frames poses outside the gate
    assert c.vision_gated >= FusionConfig().vision_reset_frames
    assert abs(core.filter.x[m.PX] - 2.0) < 0.05 and abs(core.filter.x[m.PY] + 1.0) < 0.05
    # without the bounds the same poses were inflated into, with a velocity σ of ~57 m/s
    loose, sv_loose = _run((2.0, -1.0, 0.0), _cfg(vision_inflate_max_m=100.0, vision_inflate_max_speed_m_s=100.0))
    assert loose.filter.logic.counters.vision_inflations >= 1 and sv_loose > 20.0
