"""The paper's hold experiment in one process, faster than real time: simulator + oracle pose + fusion + control.

Role: a deterministic model of `dronestab eval hold --mode oracle` for tuning and for a regression test, without
processes, sockets or a clock. The pieces are the product's own cores — `SimDrone` (services/sim/drone.py, the
scene's start pose, wind and floor), `SimModel` navdata built and parsed through the wire codec exactly as the link
does (services/fusion/simdata.py `_navdata`), `OracleVision` (services/sim/oracle.py, what `dronestab sim
--oracle-vision` publishes), `FusionCore`, `Controller` and the link's `command_to_pcmd` — stepped together:

- physics at the simulator's 200 Hz; navdata handed out 60 ms late at every step (full mode), the oracle's poses
  when their latency (120 ms + 15 ± 5 ms) has elapsed;
- control at `ControlConfig.rate_hz` (50 Hz) on the state fusion publishes at that instant, the command applied by
  the drone after its own 60 ms latency;
- what the real processes add is not modelled: scheduling jitter, the bus (~1 ms), a loaded CPU. So this is the
  best case of the process version; the README reports both.

Fusion outage (`InprocessOptions.outage_s`, from `outage_at_s` after the push): control is handed the last state
it got before it, as the service's latest-value slot does when fusion dies or hangs (fusion itself runs on, so
afterwards its states come back at once, as after a SIGSTOP; a killed fusion's successor would add its note's
uncertain moment). Vision outage (`vision_outage_s`, from the same `outage_at_s`): no visual pose reaches fusion (a
killed or restarting vision service, a covered lens), fusion and control run on. `outage_worst_m`: the largest error
from the outage's start to the end.

Sequence as `eval hold`: take off, wait for the filter to use vision, `hold` here, settle, take the hold point as the
mean truth over the 2 s before the push, push `push_m` sideways (world y), measure `duration_s`. Metrics as
services/eval/hold.py: `error_after_m`, `rms_m`, `max_excursion_m`, `settle_s`, `filter_rms_m`.
"""

from __future__ import annotations

import json
import math
import time
from collections import deque
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from schemas.control_command import ControlCommand
from schemas.ops import OpsReply, OpsRequest
from services.control.config import ControlConfig
from services.control.controller import Controller
from services.eval.hold import hold_metrics
from services.fusion.config import FusionConfig
from services.fusion.core import FusionCore
from services.fusion.simdata import _navdata
from services.link.convert import command_to_pcmd
from services.link.navdata import CtrlStateMajor
from services.sim.config import SimConfig, WindConfig
from services.sim.drone import SimDrone
from services.sim.model import EXPOSURE_S, SimModel
from services.sim.oracle import OracleConfig, OracleVision
from services.sim.scene import Scene, floor_functions, load_scene
from services.sim.service import wind_config

NS = 1_000_000_000
T0_NS = 1_700_000_000 * NS  # the bus clock at sim time 0
FRAME_PERIOD_S = 1.0 / 30.0
HOLD_POINT_WINDOW_S = 2.0  # [s] as services/eval/hold.py


class _NoOps:
    """The controller's OpsPort: nothing else on this 'bus' (hold needs no other service)."""

    def submit(self, verb: str, timeout_s: float, restart: bool = False) -> Future[OpsReply]:
        fut: Future[OpsReply] = Future()
        fut.set_result(OpsReply(verb=verb, ok=False, message="no services in process"))  # type: ignore[arg-type]
        return fut


@dataclass
class InprocessResult:
    seed: int
    ok: bool
    message: str = ""
    error_after_m: float = math.nan
    rms_m: float = math.nan
    max_excursion_m: float = math.nan
    settle_s: float = math.nan
    filter_rms_m: float = math.nan
    err_series: list[tuple[float, float]] = field(default_factory=list)  # (t after push [s], error [m])
    # (t after push [s], filter − truth x, y [m]) of the filtered state at its own time
    filter_series: list[tuple[float, float, float]] = field(default_factory=list)
    offset_series: list[tuple[float, float]] = field(default_factory=list)  # truth − hold point (x, y) [m]
    outage_worst_m: float = math.nan  # [m] the largest error from the fusion outage's start to the end


@dataclass(frozen=True)
class InprocessOptions:
    scene: str = "college-room"
    push_m: float = 0.2  # [m] sideways (world y)
    duration_s: float = 20.0  # [s] measured after the push
    settle_before_push_s: float = 4.0  # [s] holding before the push (the last 2 s give the hold point)
    settle_band_m: float = 0.05  # [m] as eval hold
    fusion: FusionConfig = field(default_factory=FusionConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    oracle: OracleConfig = field(default_factory=OracleConfig)
    wind: WindConfig | None = None  # None: the scene's
    sim: SimConfig | None = None  # None: the simulator's defaults
    outage_at_s: float = 0.0  # [s] after the push: control gets no new fusion state from then ...
    outage_s: float = 0.0  # [s] ... for this long (0: no outage)
    vision_outage_s: float = 0.0  # [s] from `outage_at_s` after the push no visual pose reaches fusion (0: none)


def _sim_ns(t: float) -> int:
    return T0_NS + round(t * NS)


def run_hold(seed: int, opts: InprocessOptions | None = None, scene: Scene | None = None) -> InprocessResult:
    """One run of the experiment (see the module docstring); deterministic for a seed."""
    o = opts or InprocessOptions()
    sc = scene if scene is not None else load_scene(o.scene)
    cfg = o.sim if o.sim is not None else SimConfig()
    x0, y0, _ = sc.start_position_m
    floor, texture = floor_functions(sc)
    wind = o.wind if o.wind is not None else wind_config(sc)
    drone = SimDrone(cfg, wind, seed, floor, texture, position_xy=(x0, y0), yaw_rad=sc.start_yaw_rad)
    model = SimModel(drone, renderer=None, noise_seed=seed)
    oracle = OracleVision(sc, o.oracle, seed=seed)
    core = FusionCore(o.fusion)
    ctrl = Controller(o.control, _NoOps())
    h = cfg.physics_dt_s
    ctrl_period = o.control.period_s
    keepalive_period = 1.0 / 30.0
    next_ctrl = next_keep = next_frame = 0.0
    frame = 0
    step_i = 0
    phase = "takeoff"
    t_phase = 0.0
    t_push = math.nan
    hold_buf: list[tuple[float, float, float]] = []
    hold_point = (math.nan, math.nan)
    errs: list[tuple[float, float]] = []
    offsets: list[tuple[float, float]] = []
    est: list[tuple[float, float, float, float, float]] = []  # (t after push, est x, y, truth x, y)
    nav = None
    truth_t: deque[float] = deque(maxlen=200)
    truth_xy: deque[tuple[float, float]] = deque(maxlen=200)
    last_st = None  # the last state control was handed (its latest-value slot during an outage)
    drone.on_ftrim()
    while True:
        t = drone.t
        if t >= next_keep - 1e-9:
            next_keep += keepalive_period
            drone.on_at_traffic()
            if phase == "takeoff":
                drone.on_ref(1 << 9)
        if t >= next_frame - 1e-9:
            next_frame += FRAME_PERIOD_S
            mid = EXPOSURE_S / 2
            oracle.on_exposure(drone.camera_pose(-mid), t - mid, _sim_ns(t - mid), frame)
            frame += 1
        for pose in oracle.due(t):
            if not (
                o.vision_outage_s > 0.0 and phase == "after" and 0.0 <= t - t_push - o.outage_at_s < o.vision_outage_s
            ):
                core.on_vision(pose, _sim_ns(t))
        if t >= next_ctrl - 1e-9:
            next_ctrl += ctrl_period
            now = _sim_ns(t)
            st = core.state_at(now) if core.initialised else None
            if o.outage_s > 0.0 and phase == "after" and 0.0 <= t - t_push - o.outage_at_s < o.outage_s:
                st = last_st
            last_st = st
            if phase == "takeoff" and drone.firmware.major in (CtrlStateMajor.HOVERING, CtrlStateMajor.FLYING):
                phase, t_phase = "wait_vision", t
            out = ctrl.tick(st, nav, now)
            cmd: ControlCommand | None = out.command
            if cmd is not None:
                core.on_command(cmd)
                pcmd = command_to_pcmd(cmd)
                drone.on_pcmd(*(pcmd if pcmd is not None else (0, 0.0, 0.0, 0.0, 0.0)))
            if phase == "wait_vision" and st is not None and st.vision_used and t - t_phase > 1.0:
                ticket = ctrl.request(OpsRequest(verb="hold"), now)  # on this tick's inputs, as the service does
                if not ticket.accepted:
                    if t - t_phase > 20.0:
                        return InprocessResult(seed, False, f"hold refused: {ticket.message}")
                else:
                    phase, t_phase = "hold", t
        drone.step(h)
        step_i += 1
        t = drone.t
        nav = _navdata(model, t, step_i)
        if nav is not None:
            core.on_navdata(nav, _sim_ns(t))
        tr = drone.truth()
        px, py = float(tr.position_world[0]), float(tr.position_world[1])
        truth_t.append(t)
        truth_xy.append((px, py))
        if phase == "hold":
            if t - t_phase >= o.settle_before_push_s - HOLD_POINT_WINDOW_S:
                hold_buf.append((t, px, py))
            if t - t_phase >= o.settle_before_push_s:
                hold_point = (float(np.mean([b[1] for b in hold_buf])), float(np.mean([b[2] for b in hold_buf])))
                drone.push(0.0, o.push_m)
                phase, t_push = "after", t
        elif phase == "after":
            errs.append((t - t_push, math.hypot(px - hold_point[0], py - hold_point[1])))
            offsets.append((px - hold_point[0], py - hold_point[1]))
            if step_i % 4 == 0 and core.initialised:  # the filtered state against truth at its own time
                s = core.filter.x
                tf = (core.filter_time_ns() - T0_NS) / NS
                k = max(0, len(truth_t) - 1 - round((t - tf) / h))
                est.append((t - t_push, float(s[0]), float(s[1]), truth_xy[k][0], truth_xy[k][1]))
            if t - t_push >= o.duration_s:
                break
        if t > 60.0 + o.duration_s + o.settle_before_push_s:
            return InprocessResult(seed, False, f"stuck in phase {phase} at t = {t:.1f} s")
    e = np.array([v for _, v in errs])
    tr_ = np.array([a for a, _ in errs])
    d = np.array([(a[1] - a[3], a[2] - a[4]) for a in est]) if est else np.zeros((0, 2))
    filt = float(np.sqrt(np.mean(np.sum((d - d.mean(axis=0)) ** 2, axis=1)))) if len(d) else math.nan
    return InprocessResult(
        seed,
        True,
        "",
        **hold_metrics(tr_, e, o.settle_band_m),
        filter_rms_m=filt,
        err_series=[(float(a), float(b)) for a, b in errs[::20]],
        filter_series=[(a[0], a[1] - a[3], a[2] - a[4]) for a in est],
        offset_series=offsets[::20],
        outage_worst_m=float(e[tr_ >= o.outage_at_s].max())
        if max(o.outage_s, o.vision_outage_s) > 0.0 and np.any(tr_ >= o.outage_at_s)
        else math.nan,
    )


def run_seeds(opts: InprocessOptions, seeds: tuple[int, ...], out_json: Path | None) -> int:
    """`dronestab eval hold --in-process`: every seed, a progress line each, the median table, JSON."""
    scene = load_scene(opts.scene)
    results: list[InprocessResult] = []
    for i, seed in enumerate(seeds):
        t0 = time.monotonic()
        r = run_hold(seed, opts, scene)
        results.append(r)
        what = (
            f"error after {r.error_after_m:.3f} m, rms {r.rms_m:.3f} m, filter {r.filter_rms_m:.3f} m"
            if r.ok
            else f"FAILED: {r.message}"
        )
        print(f"[{i + 1}/{len(seeds)}] in-process oracle seed {seed}: {what} ({time.monotonic() - t0:.1f} s)",
              flush=True)  # fmt: skip
    ok = [r for r in results if r.ok]
    keys = ("error_after_m", "rms_m", "max_excursion_m", "settle_s", "filter_rms_m")
    med = {k: float(np.median([getattr(r, k) for r in ok])) if ok else math.nan for k in keys}
    print(f"{'mode':<18} {'runs':>5} " + " ".join(f"{k:>15}" for k in keys))
    print(f"{'oracle in-process':<18} {len(ok)}/{len(results):<3} " + " ".join(f"{med[k]:>15.3f}" for k in keys))
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        runs = [{k: v for k, v in asdict(r).items() if k not in ("err_series", "filter_series", "offset_series")}
                for r in results]  # fmt: skip
        doc = {"scene": opts.scene, "mode": "oracle-inprocess", "push_m": opts.push_m,
               "duration_s": opts.duration_s, "median": med, "runs": runs}  # fmt: skip
        out_json.write_text(json.dumps(doc, indent=2))
        print(f"wrote {out_json}")
    return 0 if len(ok) == len(results) else 1
