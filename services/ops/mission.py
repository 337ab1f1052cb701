"""`dronestab mission NAME`: a scripted flight as a sequence of operator requests, with progress and a summary.

The main job (`dronestab up --sim college-room --mission hold-push ...`) runs this as one more supervised process:
it waits for the services it needs (liveliness tokens), then steps through the mission, printing one line per step,
and exits; the supervisor ends the run when it does (landing first if the drone still flies). It is only a client of
the bus — every step is an `ops/*` request the operator could type with `dronestab ctl` — so it flies a real drone
the same way (`push` is skipped there: only the simulator serves it).

Missions:
- `hold-push`: take off, wait for the climb, initialise the map (`ops/init`, when a vision service is alive), hold
  here, settle, push 20 cm sideways (simulator), hold for `--hold-s`, land. The paper's experiment.
- `hover`: take off, hold for `--hold-s`, land.

With ground truth on the bus (`sim/truth`) the summary (`--out DIR/summary.json`) has the hold error against truth:
`error_after_m` (horizontal distance from the hold point at the end of the hold), `rms_m`, `max_excursion_m`.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from schemas import FusionState, Navdata, OpsReply, OpsRequest, SimTruth

MISSIONS = ("hold-push", "hover")
WAIT_SERVICES_S = 60.0  # [s] how long to wait for the needed services' liveliness
CLIMB_S = 2.0  # [s] after the take-off reply, the firmware's climb settles
SETTLE_S = 4.0  # [s] hold before the push
INIT_ATTEMPTS = 4  # map initialisations tried before the mission gives up
INIT_RETRY_PAUSE_S = 1.0  # [s] between two init attempts (the drone settles, a stale state passes)
# [m] after n failed manoeuvres the next flies 10 cm + n x this sideways (10, 30, 50, 70 cm; paper: 10 cm). A far scene
# needs it: gymnasium (~10 m), ideal motion, rotation prior: 20 cm 1-2 of 8 seeds initialise, 30 cm 3 of 8, 50 cm 6
# of 8. 50 cm stays well inside the geofence (3 m radius).
INIT_BASELINE_GROWTH_M = 0.20
INIT_BASELINE_FIRST_M = 0.10  # [m] the control's default sideways move, which the first manoeuvre flies
# [m] After a failure that says the scene is too far for the move (the images do not fix its direction, too little
# parallax), the next manoeuvres fly at least these (the first, then the second onwards), alternately right and left
# (80 cm right, 1 m left, 1 m right: the drone stays within a metre of its start): in a deep scene the 30/50 cm steps
# are mostly wasted. Measured (gymnasium, ~20 m depth, recorded inits replayed against truth): the
# 50 cm manoeuvre's real moves were 0.44-0.50 m (the navdata-only move drifts), median parallax 1.2-1.5 deg; the
# images fixed the direction to 1.0-2.5 deg (1 sigma; its true error 1.9-7.6 deg), so 1 in 3 seeds never initialised
# at 10/30/50 cm. The control allows up to 1 m (controller.INIT_BASELINE_RANGE_M).
INIT_BASELINE_FAR_M = (0.8, 1.0)
# the failure reasons (vision/init.py) that mean "move farther": the scene is deep for the baseline flown
FAR_SCENE_REASONS = ("do not fix the direction of the move", "too little parallax")
# the failure reason (control/behaviours.py BASELINE_CHECK_REASON) that means "the move went wrong" (a gust, a filter
# jump), not "the scene needs a longer move": the next manoeuvre flies the same baseline
MOVE_CHECK_REASONS = ("the baseline move disagrees with the command",)
INIT_TIMEOUT_S = 60.0  # [s] one ops/init: ~12 s in-process (house-frontage), + up to two re-flown moves (~6 s each)
HOLD_RETRY_S = 10.0  # [s] how long a refused hold is asked again after the map initialisation
VISION_USED_WAIT_S = 5.0  # [s] after the map is made, how long fusion may take to use the visual pose
TAKEOFF_ATTEMPTS = 3  # take-off asked again while the link reports no navdata yet (a loaded machine at start)


@dataclass
class MissionOptions:
    name: str = "hold-push"
    push_m: float = 0.2  # [m] sideways (world +y) push
    hold_s: float = 20.0  # [s] hold after the push (the paper: 20 s)
    out: Path | None = None  # summary.json goes here

    def __post_init__(self) -> None:
        if self.name not in MISSIONS:
            raise ValueError(f"unknown mission {self.name!r}; known: {', '.join(MISSIONS)}")
        if not 0.0 <= abs(self.push_m) <= 1.0:
            raise ValueError(f"push {self.push_m} m must be within ±1 m")
        if not 1.0 <= self.hold_s <= 600.0:
            raise ValueError(f"hold {self.hold_s} s must be in [1, 600] s")


@dataclass
class MissionResult:
    ok: bool = False
    message: str = ""
    steps: list[dict[str, Any]] = field(default_factory=list)
    error_after_m: float = math.nan
    rms_m: float = math.nan
    max_excursion_m: float = math.nan
    truth_samples: int = 0


class _Step(Exception):
    """A step that failed: the mission stops (and lands if flying)."""


def next_init_baseline_m(failed: int, far: int) -> float | None:
    """[m] The sideways move of the next `ops/init` after `failed` failed manoeuvres, `far` of them for want of
    parallax (None: the control's default, the first manoeuvre; negative: to the left): 10, 30, 50, 70 cm, but at
    least `INIT_BASELINE_FAR_M` once a far scene showed, every second far retry to the left (10, 80, -100, 100 cm)."""
    if failed == 0:
        return None
    baseline = INIT_BASELINE_FIRST_M + INIT_BASELINE_GROWTH_M * failed
    if far == 0:
        return min(baseline, INIT_BASELINE_FAR_M[-1])
    baseline = min(max(baseline, INIT_BASELINE_FAR_M[min(far, len(INIT_BASELINE_FAR_M)) - 1]), INIT_BASELINE_FAR_M[-1])
    return baseline if far % 2 else -baseline


def init_map(bus: Any, on_reply: Callable[[OpsReply], None], attempts: int = INIT_ATTEMPTS) -> OpsReply:
    """`ops/init` (the control's map-initialisation maneuver), retried `INIT_RETRY_PAUSE_S` apart when refused or
    failed (a refusal, or a move that disagreed with its command, with the same baseline); after a success, wait
    (bounded) until fusion uses the new map — it takes the visual pose after a few consistent frames, and `hold`
    needs that. Every reply goes to `on_reply`; returns the last."""
    failed = far = 0
    for i in range(attempts):
        if i:
            time.sleep(INIT_RETRY_PAUSE_S)  # a refusal is instant (e.g. a state a moment old): let it pass
        baseline = next_init_baseline_m(failed, far)
        reply: OpsReply = bus.request(
            "init",
            OpsRequest(verb="init", baseline_m=baseline, timeout_s=INIT_TIMEOUT_S, requester=bus.service),
            timeout_s=INIT_TIMEOUT_S + 1.0,
        )
        on_reply(reply)
        if reply.ok:
            break
        if not reply.message.startswith("refused") and not any(why in reply.message for why in MOVE_CHECK_REASONS):
            failed += 1
            far += any(why in reply.message for why in FAR_SCENE_REASONS)
    if reply.ok:
        fusion = bus.subscribe_latest("fusion/state", FusionState)
        deadline = time.monotonic() + VISION_USED_WAIT_S
        while time.monotonic() < deadline:
            st, _ = fusion.wait_newer(fusion.count, timeout=0.5)
            if st is not None and st.vision_used:
                break
    return reply


def hold_here(bus: Any, on_reply: Callable[[OpsReply], None], within_s: float = HOLD_RETRY_S) -> OpsReply:
    """`ops/hold`, asked again (bounded) while refused: right after a new map fusion may still drop the visual pose
    for a moment (its scale settles). Every reply goes to `on_reply`; returns the last."""
    deadline = time.monotonic() + within_s
    while True:
        reply: OpsReply = bus.request(
            "hold", OpsRequest(verb="hold", timeout_s=5.0, requester=bus.service), timeout_s=6.0
        )
        on_reply(reply)
        if reply.ok or time.monotonic() > deadline:
            return reply
        time.sleep(0.5)


def take_off_and_hold(
    bus: Any, services: Sequence[str], *, with_map: bool, alive_timeout_s: float = 30.0, navdata_timeout_s: float = 20.0
) -> str:
    """The evaluations' start (eval faults, eval soak): every service in `services` alive, navdata on the bus,
    take-off (asked again while the link has no navdata yet), the climb, the map when `with_map`, hold here.
    '' or why it failed."""
    for service in services:
        if not bus.wait_alive(service, alive_timeout_s):
            return f"{service} never came up"
    first, _ = bus.subscribe_latest("link/navdata", Navdata).wait_newer(0, timeout=navdata_timeout_s)
    if first is None:
        return "no navdata reached the bus"
    for _ in range(TAKEOFF_ATTEMPTS):
        up: OpsReply = bus.request("takeoff", OpsRequest(verb="takeoff", timeout_s=15.0), timeout_s=16.0)
        if up.ok or "no navdata" not in up.message:
            break
        time.sleep(1.0)
    if not up.ok:
        return f"takeoff: {up.message}"
    time.sleep(CLIMB_S)
    if with_map and not (init := init_map(bus, lambda r: None)).ok:
        return f"init: {init.message}"
    hold = hold_here(bus, lambda r: None)
    return "" if hold.ok else f"hold: {hold.message}"


def run_mission(bus: Any, opts: MissionOptions, out: TextIO) -> MissionResult:
    """Fly the mission over `bus` (a dronestab.bus.Bus). Never raises for a refused step: the result says why."""
    res = MissionResult()
    t0 = time.monotonic()

    def say(msg: str) -> None:
        out.write(f"[mission {time.monotonic() - t0:6.1f} s] {msg}\n")
        out.flush()

    def record(reply: OpsReply) -> None:
        res.steps.append({"verb": reply.verb, "ok": reply.ok, "message": reply.message, "elapsed_s": reply.elapsed_s})
        say(f"{reply.verb}: {'ok' if reply.ok else 'FAILED'}: {reply.message}")

    def check(reply: OpsReply) -> None:
        if not reply.ok:
            raise _Step(f"{reply.verb}: {reply.message}")

    def request(verb: str, timeout_s: float, **kw: float) -> None:
        req = OpsRequest(verb=verb, timeout_s=timeout_s, requester="mission", **kw)  # type: ignore[arg-type]
        reply = bus.request(verb, req, timeout_s=timeout_s + 1.0)
        record(reply)
        check(reply)

    flying = False
    try:
        for service in ("link", "control"):
            say(f"waiting for {service} ...")
            if not bus.wait_alive(service, WAIT_SERVICES_S):
                raise _Step(f"{service} never came up on the bus")
        nav = bus.subscribe_latest("link/navdata", Navdata)
        first, _ = nav.wait_newer(0, timeout=20.0)
        if first is None:
            raise _Step("no navdata from the drone")
        say(f"navdata flowing: battery {first.battery_pct:.0f} %")
        alive = bus.alive_services(timeout_s=1.0, expect={"sim"})  # asks again while it is missing
        truth_q = bus.subscribe_fifo("sim/truth", SimTruth, maxlen=400_000) if "sim" in alive else None
        request("takeoff", 15.0)
        flying = True
        time.sleep(CLIMB_S)
        if "vision" not in alive:  # a partial answer, or a vision still starting, must not skip the init
            alive |= bus.alive_services(timeout_s=1.0, expect={"vision"})
        if "vision" in alive:
            check(init_map(bus, record))  # a refused initialisation is reported and retried
        check(hold_here(bus, record))
        if opts.name == "hold-push":
            time.sleep(SETTLE_S)
            hold_point = _latest_truth(truth_q)
            if "sim" in alive:
                request("push", 2.0, dx=0.0, dy=opts.push_m)
            else:
                say("push: skipped (no simulator on the bus)")
        else:
            hold_point = _latest_truth(truth_q)
        t_start_ns = time.time_ns()
        say(f"holding for {opts.hold_s:.0f} s ...")
        deadline = time.monotonic() + opts.hold_s
        while (left := deadline - time.monotonic()) > 0:
            time.sleep(min(5.0, left))
            if left > 5.0:
                say(f"  {left - 5.0:.0f} s to go")
        if truth_q is not None and hold_point is not None:
            _measure(res, truth_q, hold_point, t_start_ns)
            say(f"hold error against truth: {res.error_after_m:.3f} m after {opts.hold_s:.0f} s, rms {res.rms_m:.3f} m")
        request("land", 15.0)
        flying = False
        res.ok = True
        res.message = "mission complete"
    except _Step as e:
        res.message = str(e)
        say(f"mission stopped: {e}")
        if flying:
            with contextlib.suppress(_Step):
                request("land", 15.0)
    if opts.out is not None:
        opts.out.mkdir(parents=True, exist_ok=True)
        (opts.out / "summary.json").write_text(json.dumps(res.__dict__, indent=2, default=float) + "\n")
        say(f"summary in {opts.out / 'summary.json'}")
    return res


def _latest_truth(truth_q: Any) -> tuple[float, float] | None:
    if truth_q is None:
        return None
    last = None
    while (t := truth_q.get()) is not None:
        if not t.camera_exposure:
            last = t
    if last is None:
        return None
    return (last.T_world_body.position.x, last.T_world_body.position.y)


def _measure(res: MissionResult, truth_q: Any, hold_point: tuple[float, float], t_start_ns: int) -> None:
    errs: list[float] = []
    while (t := truth_q.get()) is not None:
        if t.camera_exposure or t.t_sample_ns < t_start_ns:
            continue
        p = t.T_world_body.position
        errs.append(math.hypot(p.x - hold_point[0], p.y - hold_point[1]))
    res.truth_samples = len(errs)
    if errs:
        res.error_after_m = errs[-1]
        res.rms_m = math.sqrt(sum(e * e for e in errs) / len(errs))
        res.max_excursion_m = max(errs)
