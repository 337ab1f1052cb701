"""Benchmark of the fusion core's hot paths (`python -m services.fusion.bench [--quick] [--json FILE]`).

A SimDrone flight (services/fusion/simdata.py: 200 Hz navdata, 30 Hz oracle poses 135 ms late, 30 Hz commands) is
fed to a `FusionCore` as the service would, timing every call:

- `navdata_us`: one navdata packet on time — predict (5 ms) + the stacked navdata update + the snapshot;
- `ekf_predict_update_us`: the bare EKF (no buffer): predict 5 ms and fuse one navdata sample;
- `vision_rewind_ms`: one late pose — rewind to its sample time, fuse it, replay the ~27 newer navdata packets;
- `state_at_us`: the output predictor (mean only, 10 ms steps) to now + 0.2 s and the FusionState message;
- `realtime_fraction`: processing time / flight time (one core of this machine).

Targets (the brief): predict + update ≤ 0.2 ms, a full rewind-and-replay of a late pose ≤ 3 ms.
`run(quick)` returns the numbers as a dict (and the machine); `main()` prints a table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from schemas.control_command import ControlCommand
from schemas.navdata import Navdata
from schemas.vision_pose import VisionPose
from services.fusion.core import FusionCore, nav_sample
from services.fusion.simdata import simulate


def _stats(values: list[float]) -> dict[str, float]:
    from dronestab.bench.common import stats

    return {k: round(v, 4) if isinstance(v, float) else v for k, v in stats(values).items()}


def run(quick: bool = False) -> dict[str, Any]:
    flight_s = 8.0 if quick else 20.0
    sim = simulate(flight_s, seed=3)
    core = FusionCore()
    nav_us: list[float] = []
    vis_ms: list[float] = []
    state_us: list[float] = []
    total_ns = 0
    next_state = sim.vision_start_ns
    last_nav: Navdata | None = None
    pc = time.perf_counter_ns
    for arrival, kind, msg in sim.events:
        t0 = pc()
        if kind == "navdata":
            assert isinstance(msg, Navdata)
            core.on_navdata(msg, arrival)
            last_nav = msg
        elif kind == "vision":
            assert isinstance(msg, VisionPose)
            core.on_vision(msg, arrival)
        else:
            assert isinstance(msg, ControlCommand)
            core.on_command(msg)
        dt = pc() - t0
        total_ns += dt
        if arrival < sim.vision_start_ns + 1_000_000_000:
            continue
        if kind == "navdata":
            nav_us.append(dt * 1e-3)
        elif kind == "vision" and core.delayed.stats.late:
            vis_ms.append(dt * 1e-6)
        if arrival >= next_state:
            next_state += 20_000_000
            t0 = pc()
            core.state_at(arrival)
            dt = pc() - t0
            total_ns += dt
            state_us.append(dt * 1e-3)

    # The bare EKF: from one snapshot, predict 5 ms and fuse the last navdata sample again (shifted in time).
    assert last_nav is not None
    f = core.filter
    snap = f.snapshot()
    s = nav_sample(last_nav)
    ekf_us: list[float] = []
    for _ in range(200 if quick else 2000):
        f.restore(snap)
        shifted = type(s)(**{**{k: getattr(s, k) for k in s.__dataclass_fields__}, "t_ns": snap.logic.t_ns + 5_000_000})
        t0 = pc()
        f.process_navdata(shifted)
        ekf_us.append((pc() - t0) * 1e-3)
    f.restore(snap)

    from dronestab.bench.common import machine_info

    return {
        "flight_s": flight_s,
        "navdata_us": _stats(nav_us),
        "ekf_predict_update_us": _stats(ekf_us),
        "vision_rewind_ms": _stats(vis_ms),
        "state_at_us": _stats(state_us),
        "realtime_fraction": round(total_ns / float(sim.truth_t_ns[-1] - sim.truth_t_ns[0]), 4),
        "late_poses": core.delayed.stats.late,
        "machine": machine_info(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a shorter flight")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args(argv)
    res = run(args.quick)
    print(f"{'path':28s} {'median':>9s} {'p90':>9s} {'p99':>9s} {'max':>9s}")
    for key in ("navdata_us", "ekf_predict_update_us", "vision_rewind_ms", "state_at_us"):
        st = res[key]
        print(f"{key:28s} {st['median']:9.3f} {st['p90']:9.3f} {st['p99']:9.3f} {st['max']:9.3f}")
    print(f"processing / flight time: {res['realtime_fraction']:.3f} ({res['late_poses']} late poses)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
