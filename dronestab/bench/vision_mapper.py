"""The mapper's parts of `dronestab bench vision`: the epipolar search (one corner at a time vs batched) on the
bench's frames, and the map size over a long synthetic hover with and without keyframe culling.

- `bench_epipolar(seq, spec)`: the map initialised from the sequence's two init frames (the bench's 10 cm move, true
  baseline), then the frame farthest from keyframe 2 (the push) as a third keyframe with its true pose; for each
  pyramid level the `max_new_points_per_level` best corners not near an existing measurement (what the mapper
  searches) go through `epipolar_search` one at a time (the reference, what the mapper ran before) and through
  `epipolar_search_batch` (what it runs now), `repeats` times each, alternating, in the same process: median ms per
  level and in all, matches found by each, decisions that differ, and the largest target-position difference.
- `bench_hover(duration_s)`: `services.vision.hover.hover_run` (college-room, a keyframe forced every second,
  statistics every second, idle global BA every 10 s) with the default mapper config and with keyframe culling off
  (`keyframe_culling = false`, no cap): keyframes and points over time, mapper ms per keyframe and per global BA,
  position RMS against truth at the start and the end.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from services.vision.camera import FovCamera
from services.vision.mapper_config import MapperConfig

CAMERA = FovCamera.ardrone2_front()


def bench_epipolar(seq: dict[str, Any], init_frames: int, repeats: int = 3) -> dict[str, Any]:
    """See the module docstring. `seq`: the bench sequence (images, poses); keyframe 2 is frame `init_frames`."""
    import cv2

    from services.vision.epipolar import epipolar_search, epipolar_search_batch
    from services.vision.features import zero_to_level
    from services.vision.init import Initialiser, build_keyframe
    from services.vision.mapper import Mapper

    images, poses = seq["images"], np.asarray(seq["poses"], dtype=np.float64)
    T1 = poses[0]
    ini = Initialiser()
    ini.start(np.ascontiguousarray(images[0]), CAMERA, T1[:3, :3])
    baseline = float(np.linalg.norm(poses[init_frames][:3, 3] - T1[:3, 3]))
    res = ini.finish(np.ascontiguousarray(images[init_frames]), CAMERA, baseline)
    if not res.ok or res.map is None:
        return {"error": f"initialisation failed: {res.reason}"}
    m = res.map
    k = int(np.argmax(np.linalg.norm(poses[:, :3, 3] - poses[init_frames][:3, 3], axis=1)))
    T_map = poses[k].copy()
    T_map[:3, 3] -= T1[:3, 3]
    kf = build_keyframe(m.new_keyframe_id(), np.ascontiguousarray(images[k]), T_map, CAMERA)
    mapper = Mapper(m)
    cfg = mapper.config
    m.add_keyframe(kf)
    target = mapper._epipolar_target(kf)
    assert target is not None
    d_min, d_max, _ = mapper._depth_range(kf)
    kw = dict(line_px=cfg.epipolar_line_px, max_zmssd=64 * cfg.epipolar_max_rms_grey**2,
              ambiguity_ratio=cfg.ambiguity_ratio, ambiguity_exclusion_px=cfg.ambiguity_exclusion_px,
              min_parallax_deg=cfg.min_parallax_deg, max_reprojection_px=cfg.max_reprojection_px,
              subpixel_iterations=cfg.subpixel_iterations)  # fmt: skip
    existing = np.array([p.observations[kf.id] for p in m.points.values() if kf.id in p.observations]).reshape(-1, 2)
    levels: list[dict[str, Any]] = []
    for level in cfg.new_point_levels:
        if level >= len(kf.pyramid):
            continue
        corners = kf.corners[level]
        h, w = kf.pyramid[level].shape
        mask = np.zeros((h, w), np.uint8)
        for q in zero_to_level(existing, level):
            cv2.circle(mask, (round(q[0]), round(q[1])), max(1, round(cfg.exclusion_px)), 255, -1)
        order = np.argsort(-corners.score)
        xy = np.round(corners.uv[order]).astype(np.int64)
        free = mask[np.clip(xy[:, 1], 0, h - 1), np.clip(xy[:, 0], 0, w - 1)] == 0
        cs = corners.uv[order[free][: cfg.max_new_points_per_level]]
        one_ms, batch_ms = [], []
        one: list[Any] = []
        batch: list[Any] = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            one = [epipolar_search(kf, level, c, target, d_min, d_max, **kw) for c in cs]  # type: ignore[arg-type]
            t1 = time.perf_counter()
            batch = epipolar_search_batch(kf, level, cs, target, d_min, d_max, **kw)  # type: ignore[arg-type]
            t2 = time.perf_counter()
            one_ms.append((t1 - t0) * 1e3)
            batch_ms.append((t2 - t1) * 1e3)
        both = [(a, b) for a, b in zip(one, batch, strict=True) if a is not None and b is not None]
        levels.append({
            "level": level,
            "corners": len(cs),
            "one_at_a_time_ms": float(np.median(one_ms)),
            "batch_ms": float(np.median(batch_ms)),
            "matches_one": sum(a is not None for a in one),
            "matches_batch": sum(b is not None for b in batch),
            "decisions_differ": sum((a is None) != (b is None) for a, b in zip(one, batch, strict=True)),
            "max_uv_diff_px": max((float(np.linalg.norm(a.uv_target - b.uv_target)) for a, b in both), default=0.0),
        })  # fmt: skip
    total_one = sum(lv["one_at_a_time_ms"] for lv in levels)
    total_batch = sum(lv["batch_ms"] for lv in levels)
    return {"keyframe_frame": k, "target_kf": target.id, "baseline_m": float(np.linalg.norm(kf.centre - target.centre)),
            "levels": levels, "one_at_a_time_ms": total_one, "batch_ms": total_batch,
            "speedup": total_one / max(total_batch, 1e-9), "repeats": repeats}  # fmt: skip


def bench_hover(duration_s: float) -> dict[str, Any]:
    """See the module docstring."""
    from services.vision.hover import hover_run

    out: dict[str, Any] = {"duration_s": duration_s}
    configs = {"culling": MapperConfig(), "no_culling": MapperConfig(keyframe_culling=False, max_keyframes=10000)}
    for name, cfg in configs.items():
        r = hover_run(duration_s, frame_rate_hz=2.0, keyframe_every_s=1.0, idle_every_s=10.0, mapper_config=cfg)
        every = max(1, len(r.samples) // 6)
        out[name] = {
            "keyframes_forced": r.keyframes_requested,
            "keyframes_culled": r.keyframes_culled,
            "points_culled_by_stats": r.points_culled,
            "series": [(s.t_s, s.mapper_keyframes, s.mapper_points) for s in r.samples[every - 1 :: every]],
            "keyframes_max": max(s.mapper_keyframes for s in r.samples),
            "points_end": r.samples[-1].mapper_points,
            "lost_frames": r.lost_frames,
            "rms_first_30s_mm": r.rms_mm(first_s=30, rate_hz=2.0),
            "rms_last_30s_mm": r.rms_mm(last_s=30, rate_hz=2.0),
            "keyframe_ms_median": float(np.median(r.keyframe_ms)),
            "keyframe_ms_last_30": float(np.median(r.keyframe_ms[-30:])),
            "global_ba_ms_last": r.idle_ms[-1] if r.idle_ms else float("nan"),
            "wall_s": r.wall_s,
        }
    return out


def format_lines(r: dict[str, Any]) -> list[str]:
    """Table lines for the bench's output."""
    lines: list[str] = []
    e = r.get("epipolar")
    if e is not None and "error" not in e:
        lines += ["", f"epipolar search (new points of frame {e['keyframe_frame']} against keyframe {e['target_kf']}, "
                      f"baseline {e['baseline_m'] * 100:.1f} cm; median of {e['repeats']}, same run):",
                  "   level  corners  one-at-a-time ms  batch ms  matches (one/batch)  differ  max duv px"]  # fmt: skip
        for lv in e["levels"]:
            lines.append(f"   {lv['level']:5d}  {lv['corners']:7d}  {lv['one_at_a_time_ms']:16.1f}  "
                         f"{lv['batch_ms']:8.1f}  {lv['matches_one']:9d}/{lv['matches_batch']:<9d}  "
                         f"{lv['decisions_differ']:6d}  {lv['max_uv_diff_px']:10.4f}")  # fmt: skip
        lines.append(f"   all           {e['one_at_a_time_ms']:16.1f}  {e['batch_ms']:8.1f}  "
                     f"(x{e['speedup']:.1f})")  # fmt: skip
    elif e is not None:
        lines += ["", f"epipolar search: {e['error']}"]
    h = r.get("hover")
    if h is not None:
        lines += ["", f"hover {h['duration_s']:.0f} s, a keyframe forced every second (keyframes, points over time):"]
        for name in ("culling", "no_culling"):
            x = h[name]
            series = ", ".join(f"{t:.0f}s {k}/{p}" for t, k, p in x["series"])
            lines += [
                f"   {name:10s} kf max {x['keyframes_max']}, culled {x['keyframes_culled']}; points end "
                f"{x['points_end']} ({x['points_culled_by_stats']} culled by the tracker's statistics); RMS "
                f"{x['rms_first_30s_mm']:.2f} -> {x['rms_last_30s_mm']:.2f} mm; lost {x['lost_frames']}",
                f"              mapper {x['keyframe_ms_median']:.0f} ms/keyframe (last 30: "
                f"{x['keyframe_ms_last_30']:.0f}), last global BA {x['global_ba_ms_last']:.0f} ms",
                f"              {series}",
            ]
    return lines
