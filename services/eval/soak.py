"""`dronestab eval soak`: one long hold on the whole stack — memory, restarts, map size and error, per window.

The stack is the one `dronestab up --sim` runs (the simulator on the wire protocol, the link, vision with its tracker
and mapper processes — or the simulator's stand-in pose in `oracle` mode —, fusion, control), started by the
supervisor itself (`services.supervisor.supervisor.Supervisor`, on a thread of this process, with its own router on
a free loopback port), so a crashed service is restarted as in production and the restart is counted. The flight
is `dronestab eval hold`'s: take off, climb, initialise the map (`ops/init`, vision mode), hold (`ops/hold`),
settle, take the hold point from `sim/truth` (the mean true position over 2 s). Then it holds for `minutes`, with
no push by default (`push_every_min` pushes `push_m` sideways every so many minutes; the error windows then
include the recoveries).

Every `sample_s` (10 s) it samples: each service's resident memory (VmRSS from /proc, the whole process tree of the
service: vision's mapper is a child of its tracker), the supervisor's restart count, the map size (points and
keyframes of the latest `vision/map`), and the control mode. The horizontal error is every `sim/truth` sample's
distance from the hold point. The report is per window (5 minutes, or a sixth of the run when that is shorter):
error p50 / p95 / max, the share of control ticks holding in its own loop, the total RSS (mean over the window's
samples), the map size at its end. Memory growth = the last window's mean RSS / the first window's − 1, the first
window's samples from the first `warmup_s` left out (start-up allocations, the map's first keyframes); the criterion
is on the product's services (the simulator is test equipment: its growth is reported beside it, not judged). The trend
test fits a line to the window medians of the error against the window mid-time: the slope [m/min] with its 95 %
confidence interval, and "no trend" when the interval holds 0 or the fitted change over the whole run is under
`trend_floor_m`.

Criteria (issue 7): growth ≤ 5 %, 0 restarts, map bounded, no error trend. A progress line per window, a table at
the end, everything (every sample too) to `--json`.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dronestab.bus import Bus, BusOptions
from dronestab.runner import interrupt_on_stop_signals
from schemas import ControlStatus, MapUpdate, OpsRequest, SimTruth
from services.eval.hold import _free_port, hold_point_xy
from services.ops.mission import SETTLE_S, take_off_and_hold
from services.supervisor.supervisor import ServiceSpec, Supervisor, dronestab_argv

MODES = ("vision", "oracle")
DRONE_ID = "ardrone"
WINDOW_MAX_S = 300.0  # [s] the report's window: 5 minutes, or a sixth of a shorter run
WINDOWS_SHORT_RUN = 6  # windows in a run shorter than 30 minutes
GROWTH_LIMIT = 0.05  # [-] the issue's limit on resident memory growth
TREND_FLOOR_M = 0.01  # [m] a fitted change over the whole run below this is no trend, whatever its significance
BATTERY_MARGIN = 1.6  # [-] the simulated battery lasts this many times the run (VBAT_LOW lands it at 20 %)
SETUP_S = 300.0  # [s] take-off, map initialisation, settling and landing, counted into the battery's endurance
ENDURANCE_MAX_S = 7200.0  # [s] the simulator's limit on flight_endurance_s
TEST_EQUIPMENT = ("sim",)  # services left out of the product's memory growth (the simulated drone is not flown)
# Student t, two-sided 95 %, by degrees of freedom (the trend test has windows − 2 of them); 1.96 beyond the table.
_T95 = (12.71, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131)


@dataclass(frozen=True)
class SoakOptions:
    minutes: float = 30.0  # [min] of holding, after take-off, map initialisation and settling
    mode: str = "vision"
    scene: str = "college-room"
    seed: int = 0
    sample_s: float = 10.0  # [s] between memory / map / restart samples
    warmup_s: float = 60.0  # [s] from the start of the hold: left out of the first window's memory
    push_every_min: float = 0.0  # [min] a push every so often; 0: no push (a pure hold)
    push_m: float = 0.2  # [m] world +y, as `eval hold`

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r} must be one of {', '.join(MODES)}")
        if not 0.5 <= self.minutes <= 600.0:
            raise ValueError(f"minutes {self.minutes} must be in [0.5, 600]")
        if not 1.0 <= self.sample_s <= 60.0:
            raise ValueError(f"sample period {self.sample_s} s must be in [1, 60] s")
        if not 0.0 <= self.warmup_s <= 600.0:
            raise ValueError(f"warm-up {self.warmup_s} s must be in [0, 600] s")
        if self.push_every_min < 0.0 or (0.0 < self.push_every_min < 0.5):
            raise ValueError(f"push period {self.push_every_min} min must be 0 (no push) or ≥ 0.5 min")
        if not 0.0 < abs(self.push_m) <= 1.0:
            raise ValueError(f"push {self.push_m} m must be within ±1 m and not 0")

    @property
    def duration_s(self) -> float:
        return self.minutes * 60.0

    @property
    def window_s(self) -> float:
        """[s] the report's window: 5 minutes, or a sixth of a shorter run."""
        return min(WINDOW_MAX_S, self.duration_s / WINDOWS_SHORT_RUN)

    @property
    def effective_warmup_s(self) -> float:
        """[s] the warm-up, never more than half the first window (a short run keeps samples to compare)."""
        return min(self.warmup_s, self.window_s / 2.0)


@dataclass
class Sample:
    t_s: float  # [s] since the hold point was taken
    rss_kb: dict[str, int]  # [KiB] per service, its whole process tree
    restarts: int
    map_points: int = -1  # -1: no vision/map seen (oracle mode)
    map_keyframes: int = -1
    map_resets: int = 0

    @property
    def rss_total_kb(self) -> int:
        return sum(self.rss_kb.values())


@dataclass
class Window:
    index: int
    t0_s: float
    t1_s: float
    error_n: int = 0
    error_p50_m: float = math.nan
    error_p95_m: float = math.nan
    error_max_m: float = math.nan
    hold_share: float = math.nan  # [-] control/status ticks in `hold` with no hovering reason
    rss_mb: float = math.nan  # [MB] mean total RSS over the window's samples (warm-up left out of the first)
    rss_mb_by_service: dict[str, float] = field(default_factory=dict)
    map_points: int = -1  # at the window's last sample
    map_keyframes: int = -1
    restarts: int = 0  # at the window's last sample (cumulative)


@dataclass
class Trend:
    slope_m_per_min: float = math.nan
    ci95_m_per_min: float = math.nan  # half-width of the 95 % interval
    change_m: float = math.nan  # fitted change over the run
    trend: bool = False
    text: str = ""


@dataclass
class SoakResult:
    ok: bool = False
    message: str = ""
    windows: list[Window] = field(default_factory=list)
    memory_growth: float = math.nan  # [-] last window's mean RSS / first window's − 1, every service
    memory_growth_product: float = math.nan  # [-] the same without the simulator (TEST_EQUIPMENT): the criterion
    memory_growth_by_service: dict[str, float] = field(default_factory=dict)
    restarts: int = 0
    restarts_by_service: dict[str, int] = field(default_factory=dict)
    map_points_max: int = -1
    map_keyframes_max: int = -1
    map_resets: int = 0
    trend: Trend = field(default_factory=Trend)
    pushes: int = 0
    cpu_share_pct: dict[str, float] = field(default_factory=dict)
    criteria: dict[str, bool] = field(default_factory=dict)
    samples: list[Sample] = field(default_factory=list)


# --- /proc ---------------------------------------------------------------------------------------------------------
def _children_map() -> dict[int, list[int]]:
    """ppid -> pids of every live process (one scan of /proc)."""
    out: dict[int, list[int]] = {}
    for d in Path("/proc").glob("[0-9]*"):
        try:
            raw = (d / "stat").read_text()
        except OSError:
            continue
        ppid = int(raw[raw.rfind(")") + 2 :].split()[1])
        out.setdefault(ppid, []).append(int(d.name))
    return out


def vm_rss_kb(pid: int) -> int | None:
    """[KiB] VmRSS of one process (/proc/PID/status); None if it is gone or has no RSS line (a zombie)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def tree_rss_kb(pid: int, children: dict[int, list[int]] | None = None) -> int | None:
    """[KiB] VmRSS summed over a process and its live descendants; None if the process itself is gone."""
    children = _children_map() if children is None else children
    own = vm_rss_kb(pid)
    if own is None:
        return None
    total, todo = own, list(children.get(pid, []))
    while todo:
        p = todo.pop()
        total += vm_rss_kb(p) or 0
        todo += children.get(p, [])
    return total


# --- statistics (pure) ---------------------------------------------------------------------------------------------
def window_edges(duration_s: float, window_s: float) -> list[tuple[float, float]]:
    """[(t0, t1)] covering [0, duration_s] in steps of window_s; the last one ends at duration_s (a remainder under
    half a window goes to the last window, a longer one is a window of its own)."""
    n = max(1, round(duration_s / window_s))
    return [*((i * window_s, (i + 1) * window_s) for i in range(n - 1)), ((n - 1) * window_s, duration_s)]


def summarise_windows(
    edges: list[tuple[float, float]],
    err_t_s: np.ndarray,
    err_m: np.ndarray,
    samples: list[Sample],
    hold_ticks: list[tuple[float, bool]],
    warmup_s: float,
) -> list[Window]:
    """Per window: error percentiles from (t, error) pairs, the hold share, RSS means and the map at its end."""
    out = []
    for i, (t0, t1) in enumerate(edges):
        w = Window(i + 1, t0, t1)
        last = i == len(edges) - 1
        sel = (err_t_s >= t0) & ((err_t_s < t1) | last)  # the last window takes everything after its start
        e = err_m[sel]
        w.error_n = len(e)
        if len(e):
            w.error_p50_m, w.error_p95_m = (float(v) for v in np.percentile(e, [50, 95]))
            w.error_max_m = float(e.max())
        ticks = [ok for t, ok in hold_ticks if t0 <= t and (t < t1 or last)]
        if ticks:
            w.hold_share = sum(ticks) / len(ticks)
        in_w = [s for s in samples if t0 <= s.t_s and (s.t_s < t1 or last)]
        mem = [s for s in in_w if s.t_s >= warmup_s] if i == 0 else in_w
        if mem:
            w.rss_mb = float(np.mean([s.rss_total_kb for s in mem])) / 1024.0
            names = sorted({n for s in mem for n in s.rss_kb})
            w.rss_mb_by_service = {n: float(np.mean([s.rss_kb.get(n, 0) for s in mem])) / 1024.0 for n in names}
        if in_w:
            w.map_points, w.map_keyframes, w.restarts = in_w[-1].map_points, in_w[-1].map_keyframes, in_w[-1].restarts
        out.append(w)
    return out


def growth(first: float, last: float) -> float:
    """last / first − 1; NaN when either is missing or first is not positive."""
    if not (math.isfinite(first) and math.isfinite(last)) or first <= 0:
        return math.nan
    return last / first - 1.0


def product_growth(first: Window, last: Window) -> float:
    """Memory growth of the product's services: every service but the test equipment (the simulator)."""

    def total(w: Window) -> float:
        return sum(v for k, v in w.rss_mb_by_service.items() if k not in TEST_EQUIPMENT) or math.nan

    return growth(total(first), total(last))


def trend_test(mid_t_s: list[float], medians_m: list[float], floor_m: float = TREND_FLOOR_M) -> Trend:
    """Least-squares line through the window medians: slope [m/min] ± 95 % half-width, and whether it is a trend
    (the interval excludes 0 *and* the fitted change over the run is at least `floor_m`)."""
    pts = [(t, m) for t, m in zip(mid_t_s, medians_m, strict=True) if math.isfinite(m)]
    if len(pts) < 3:
        return Trend(text=f"too few windows ({len(pts)}) for a trend test")
    t = np.array([p[0] for p in pts]) / 60.0
    y = np.array([p[1] for p in pts])
    slope, intercept = np.polyfit(t, y, 1)
    resid = y - (slope * t + intercept)
    dof = len(pts) - 2
    sxx = float(np.sum((t - t.mean()) ** 2))
    se = math.sqrt(float(np.sum(resid**2)) / dof / sxx) if sxx > 0 else math.inf
    tq = _T95[dof - 1] if dof <= len(_T95) else 1.96
    half = tq * se
    change = float(slope) * float(t.max() - t.min())
    significant = abs(float(slope)) > half
    is_trend = significant and abs(change) >= floor_m
    if is_trend:
        text = f"TREND: {slope * 1000:+.2f} ± {half * 1000:.2f} mm/min ({change * 100:+.1f} cm over the run)"
    else:
        why = "interval holds 0" if not significant else f"change under {floor_m * 100:.0f} cm"
        text = f"no trend: {slope * 1000:+.2f} ± {half * 1000:.2f} mm/min ({change * 100:+.1f} cm; {why})"
    return Trend(float(slope), half, change, is_trend, text)


# --- the run -------------------------------------------------------------------------------------------------------
def battery_endurance_s(duration_s: float) -> float:
    """[s] the simulated battery's hover endurance for a soak of `duration_s`: the real one's 12 min would land the
    drone (VBAT_LOW, control's `land`) 10 minutes in; never less than the real one."""
    return min(ENDURANCE_MAX_S, max(12.0 * 60.0, BATTERY_MARGIN * (duration_s + SETUP_S)))


def sim_config(opts: SoakOptions, path: Path) -> Path:
    """The simulator's deployment file for the soak: only the battery's endurance differs from the defaults."""
    path.write_text(f"# dronestab eval soak: a battery that lasts the run\n[sim.physics.firmware]\n"
                    f"flight_endurance_s = {battery_endurance_s(opts.duration_s):.1f}\n")  # fmt: skip
    return path


def stack_specs(opts: SoakOptions, address: str, work: Path) -> list[ServiceSpec]:
    """The services of `dronestab up --sim SCENE` (with `--oracle-vision` in oracle mode), no viewer or recorder:
    the same resume files and warm vision spare; the simulator with a battery that lasts the run (`sim_config`)."""
    sim = ["sim", "--scene", opts.scene, "--address", address, "--seed", str(opts.seed), "--truth-file",
           str(work / "truth.tum"), "--config", str(sim_config(opts, work / "sim.toml").resolve())]  # fmt: skip
    link = ["link", "--drone", address, "--navdata-mode", "full"]
    if opts.mode == "oracle":
        sim += ["--oracle-vision", "--no-video"]
        link += ["--no-video"]
    specs = [ServiceSpec("sim", dronestab_argv(*sim)), ServiceSpec("link", dronestab_argv(*link))]
    if opts.mode == "vision":  # as `up`: a successor resumes the map's checkpoint, from a warm spare
        vision = dronestab_argv("vision", "--resume-file", str(work / "vision-map.npz"))
        specs.append(ServiceSpec("vision", vision, standby=True))
    for name in ("fusion", "control"):
        specs.append(ServiceSpec(name, dronestab_argv(name, "--resume-file", str(work / f"{name}-resume.json"))))
    return specs


class _Stack:
    """The supervisor on a thread of this process; its children's pids and start counts read from here."""

    def __init__(self, opts: SoakOptions, work: Path) -> None:
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        address = f"127.0.0.{80 + opts.seed % 150}"
        self._devnull = open(os.devnull, "w")  # noqa: SIM115 - closed in stop(); the supervisor logs to run.log
        self.sup = Supervisor(stack_specs(opts, address, work), router_listen=(self.endpoint,),
                              connect=(self.endpoint,), drone_id=DRONE_ID, run_dir=work,
                              out=self._devnull)  # fmt: skip
        self.rc: int | None = None
        self._thread = threading.Thread(target=self._run, name="soak-supervisor", daemon=True)

    def _run(self) -> None:
        self.rc = self.sup.run()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self.sup.stop_requested.set()
        self._thread.join(timeout=60.0)
        self._devnull.close()

    def rss_kb(self) -> dict[str, int]:
        children = _children_map()
        out = {}
        for c in self.sup.children:
            proc = c.proc
            if proc is not None and (kb := tree_rss_kb(proc.pid, children)) is not None:
                out[c.spec.name] = kb
        return out

    def restarts(self) -> dict[str, int]:
        return {c.spec.name: max(0, c.starts - 1) + int(c.failed) for c in self.sup.children}


def _take_off(bus: Bus, opts: SoakOptions) -> str:
    """Take off, initialise the map (vision), hold; '' or why it failed."""
    needed = ["sim", "link", "fusion", "control"] + (["vision"] if opts.mode == "vision" else [])
    return take_off_and_hold(bus, needed, with_map=opts.mode == "vision", alive_timeout_s=60.0, navdata_timeout_s=30.0)


def run_soak(opts: SoakOptions, work: Path, say: Any = print) -> SoakResult:
    work.mkdir(parents=True, exist_ok=True)
    res = SoakResult()
    stack = _Stack(opts, work)
    stack.start()
    bus: Bus | None = None
    try:
        bus = Bus.open(BusOptions(connect=(stack.endpoint,)), DRONE_ID, "eval", wait_s=20.0)
        truth_q = bus.subscribe_fifo("sim/truth", SimTruth, maxlen=200_000)
        status_q = bus.subscribe_fifo("control/status", ControlStatus, maxlen=50_000)
        map_latest = bus.subscribe_latest("vision/map", MapUpdate)
        say(f"soak: {opts.minutes:g} min, mode {opts.mode}, {opts.scene}; stack on {stack.endpoint}, logs {work}")
        why = _take_off(bus, opts)
        if why:
            res.message = why
            return res
        time.sleep(SETTLE_S)
        truths = _drain(truth_q)
        if not truths:
            res.message = "no ground truth"
            return res
        hold_xy = hold_point_xy([t for t in truths if not t.camera_exposure] or truths)
        _drain(status_q)
        say(f"soak: holding at ({hold_xy[0]:.3f}, {hold_xy[1]:.3f}) m for {opts.minutes:g} min; a line per "
            f"{opts.window_s:.0f} s window")  # fmt: skip
        _hold(opts, bus, stack, truth_q, status_q, map_latest, hold_xy, res, say)
        bus.request("land", OpsRequest(verb="land", timeout_s=15.0), timeout_s=16.0)
    finally:
        if bus is not None:
            bus.close()
        stack.stop()
    with contextlib.suppress(OSError, ValueError):
        res.cpu_share_pct = json.loads((work / "cpu.json").read_text())
    _judge(res)
    return res


def _drain(q: Any) -> list[Any]:
    items = []
    while (m := q.get()) is not None:
        items.append(m)
    return items


def _hold(
    opts: SoakOptions,
    bus: Bus,
    stack: _Stack,
    truth_q: Any,
    status_q: Any,
    map_latest: Any,
    hold_xy: tuple[float, float],
    res: SoakResult,
    say: Any,
) -> None:
    t0_ns = time.time_ns()
    t0 = time.monotonic()
    edges = window_edges(opts.duration_s, opts.window_s)
    err_t: list[float] = []
    err_m: list[float] = []
    ticks: list[tuple[float, bool]] = []
    next_push = opts.push_every_min * 60.0 if opts.push_every_min > 0 else math.inf
    reported = 0
    while True:
        now = time.monotonic() - t0
        for t in _drain(truth_q):
            if not t.camera_exposure and t.t_sample_ns >= t0_ns:
                p = t.T_world_body.position
                err_t.append((t.t_sample_ns - t0_ns) / 1e9)
                err_m.append(math.hypot(p.x - hold_xy[0], p.y - hold_xy[1]))
        for s in _drain(status_q):
            if s.t_sample_ns >= t0_ns:
                ticks.append(((s.t_sample_ns - t0_ns) / 1e9, s.mode == "hold" and not s.hovering_reason))
        m = map_latest.get()
        restarts = stack.restarts()
        sample = Sample(now, stack.rss_kb(), sum(restarts.values()))
        if m is not None:
            sample.map_points, sample.map_keyframes, sample.map_resets = (
                len(m.point_ids), len(m.keyframe_ids), m.reset_counter)  # fmt: skip
        res.samples.append(sample)
        res.restarts, res.restarts_by_service = sample.restarts, restarts
        while reported < len(edges) and now >= edges[reported][1] - 1e-6:
            w = summarise_windows([edges[reported]], np.array(err_t), np.array(err_m), res.samples, ticks,
                                  opts.effective_warmup_s if reported == 0 else -1.0)[0]  # fmt: skip
            w.index = reported + 1
            say(_progress(w, len(edges), sample))
            reported += 1
        if now >= opts.duration_s - 1e-6:
            break
        if now >= next_push:
            push = bus.request("push", OpsRequest(verb="push", dx=0.0, dy=opts.push_m, timeout_s=2.0), timeout_s=3.0)
            res.pushes += int(push.ok)
            next_push += opts.push_every_min * 60.0
        time.sleep(max(0.0, min(opts.sample_s, opts.duration_s - now)))
    res.windows = summarise_windows(edges, np.array(err_t), np.array(err_m), res.samples, ticks,
                                    opts.effective_warmup_s)  # fmt: skip
    first, last = res.windows[0], res.windows[-1]
    res.memory_growth = growth(first.rss_mb, last.rss_mb)
    res.memory_growth_product = product_growth(first, last)
    res.memory_growth_by_service = {
        n: growth(first.rss_mb_by_service.get(n, math.nan), last.rss_mb_by_service.get(n, math.nan))
        for n in last.rss_mb_by_service
    }
    res.map_points_max = max((s.map_points for s in res.samples), default=-1)
    res.map_keyframes_max = max((s.map_keyframes for s in res.samples), default=-1)
    res.map_resets = max((s.map_resets for s in res.samples), default=0)
    res.trend = trend_test([(w.t0_s + w.t1_s) / 2 for w in res.windows], [w.error_p50_m for w in res.windows])
    if not err_m:
        res.message = "no ground truth during the hold"


def _progress(w: Window, n: int, s: Sample) -> str:
    mp = f", map {w.map_points} points / {w.map_keyframes} keyframes" if w.map_points >= 0 else ""
    return (f"[window {w.index}/{n}] {w.t0_s / 60:5.1f}-{w.t1_s / 60:5.1f} min: error p50 {w.error_p50_m:.3f} "
            f"p95 {w.error_p95_m:.3f} max {w.error_max_m:.3f} m, holding {100 * w.hold_share:.0f} %, RSS "
            f"{w.rss_mb:.0f} MB{mp}, restarts {s.restarts}")  # fmt: skip


def _judge(res: SoakResult) -> None:
    map_bounded = True
    if res.map_keyframes_max >= 0 and len(res.windows) >= 3:
        # Bounded: no keyframes or points added in the second half of the hold (a still drone needs no new ones).
        half = res.windows[len(res.windows) // 2 - 1]
        map_bounded = res.windows[-1].map_keyframes <= half.map_keyframes
    res.criteria = {
        "memory_growth_le_5pct": math.isfinite(res.memory_growth_product) and res.memory_growth_product <= GROWTH_LIMIT,
        "no_restarts": res.restarts == 0,
        "map_bounded": map_bounded,
        "no_error_trend": not res.trend.trend,
    }
    failed = [k for k, v in res.criteria.items() if not v]
    res.ok = not res.message and not failed
    if not res.message:
        res.message = "ok" if not failed else "failed: " + ", ".join(failed)


def format_table(res: SoakResult, opts: SoakOptions) -> str:
    def f(x: float, spec: str = ".3f") -> str:
        return format(x, spec) if math.isfinite(x) else "-"

    head = (f"{'window':>6} {'min':>11} {'err p50':>8} {'p95':>7} {'max':>7} {'hold %':>7} {'RSS MB':>8} "
            f"{'points':>7} {'kfs':>5} {'restarts':>8}")  # fmt: skip
    lines = [f"soak: {opts.minutes:g} min hold in {opts.scene}, mode {opts.mode}, "
             f"{'no push' if not opts.push_every_min else f'push every {opts.push_every_min:g} min'}; "
             "errors [m] against ground truth", head]  # fmt: skip
    for w in res.windows:
        lines.append(
            f"{w.index:>6} {w.t0_s / 60:5.1f}-{w.t1_s / 60:<5.1f} {f(w.error_p50_m):>8} {f(w.error_p95_m):>7} "
            f"{f(w.error_max_m):>7} {f(100 * w.hold_share, '.0f'):>7} {f(w.rss_mb, '.0f'):>8} "
            f"{w.map_points if w.map_points >= 0 else '-':>7} {w.map_keyframes if w.map_keyframes >= 0 else '-':>5} "
            f"{w.restarts:>8}"
        )
    by = ", ".join(f"{k} {100 * v:+.1f} %" for k, v in res.memory_growth_by_service.items() if math.isfinite(v))
    lines.append(f"memory growth (last window / first after {opts.effective_warmup_s:.0f} s warm-up − 1): "
                 f"{100 * res.memory_growth_product:+.1f} % without the simulator (limit +{100 * GROWTH_LIMIT:.0f} %), "
                 f"{100 * res.memory_growth:+.1f} % with it; {by}")  # fmt: skip
    rs = ", ".join(f"{k} {v}" for k, v in res.restarts_by_service.items() if v)
    lines.append(f"restarts: {res.restarts}" + (f" ({rs})" if rs else ""))
    if res.map_keyframes_max >= 0:
        lines.append(f"map: at most {res.map_points_max} points, {res.map_keyframes_max} keyframes, "
                     f"{res.map_resets} resets")  # fmt: skip
    lines.append(f"error trend (window medians): {res.trend.text}")
    if res.cpu_share_pct:
        lines.append("CPU, % of one core: " + ", ".join(f"{k} {v:.0f}" for k, v in res.cpu_share_pct.items()))
    lines.append(f"result: {res.message}")
    return "\n".join(lines)


def run_eval(opts: SoakOptions, out_json: Path | None, work: Path) -> int:
    res = run_soak(opts, work, say=lambda s: print(s, flush=True))
    print(format_table(res, opts), flush=True)
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        doc = {"options": asdict(opts), "window_s": opts.window_s, **asdict(res)}
        out_json.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    return 0 if res.ok else 1


def main_args(args: Any) -> int:
    interrupt_on_stop_signals()  # run_soak's finally stops the stack (its services run in sessions of their own)
    opts = SoakOptions(minutes=args.minutes, mode=args.mode, scene=args.scene, seed=args.seed,
                       push_every_min=args.push_every)  # fmt: skip
    return run_eval(opts, args.json, args.work)
