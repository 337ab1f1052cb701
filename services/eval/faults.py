"""`dronestab eval faults`: scripted, repeatable fault experiments during a hold on the simulator, against truth.

Per fault (one `Plan`): a router in process, `dronestab sim` (with `--fault-log`, and `--oracle-vision` in oracle
mode), the link, fusion, control (and vision in vision mode), each its own process as in `dronestab eval hold`;
take off, hold (`ops/hold`; in vision mode after `ops/init`), settle, take the hold point from truth, then play the
plan's steps — sim-only `ops/fault` and `ops/camera` requests, a push, garbage on every bus key from this process,
an `ops/emergency` — and watch the bus until `observe_s` after the fault is over. One row per fault:

- injected: what and when (s after the hold point was taken);
- detected: the first flag that saw it, with its latency from the injection (link/status rate, connection, bad
  packet or garbage counters, vision/pose `lost`, fusion/state `vision_lost`, a control/status hovering reason or
  landing mode, navdata's emergency bit);
- drone did: the control modes seen from the injection on (`hold`, `hold: hovering (...)`, `geofence`, `land`),
  and the firmware's LOST_COM hover or a landing where they happened;
- worst_m: the largest horizontal distance from the hold point against `sim/truth` from the injection to the end;
- recovered_s: after the fault is over, how long until control is back in its own loop (hold, no hovering
  reason) for at least `STEADY_S`; any later tick out of it is a lapse (counted, the longest reported; one longer
  than `LAPSE_MAX_S` fails the row, one stale tick on a loaded 2-core machine does not); for video faults also
  `tracking_back_s` (first non-lost pose after the view returns), for the WiFi cut `reconnect_s` (first navdata
  after it) and `stale_commands` (PCMDs that reached the drone after the cut carrying a control/command older than
  the link's 150 ms, from the simulator's PCMD log matched to the commands on the bus);
- lost: what the fault dropped (simulator fault counters) and what the services counted (link/status deltas, bad
  bus messages from the log lines each service writes once per kind).

- baseline_m: the worst error over the settled hold just before the injection (what it wanders without a fault).

Process faults (`kill-<service>`, `stop-<service>`): the stack runs under the supervisor itself
(`services.supervisor.supervisor.Supervisor` on a thread of this process, its own router on a free port), as
`dronestab up` runs it, so a dead service is restarted as in production; the signal goes to the service's process
(the pid from the supervisor; vision's mapper is the tracker's child process). `kill-*`: SIGKILL during the hold;
`stop-*`: SIGSTOP for 3 s, then SIGCONT (hung, not dead). Extra per row: the liveliness token's disappearance as a
detector (`token-gone`), `back_s` (the kill or the SIGCONT → the service's token back: for a kill, the restart),
`recovered_s` counted from the kill or the SIGCONT, `link-ttl-hover` (the link turned a stale command into the
firmware hover: link/status hover_fallbacks), and what the supervisor did (restarts; for a merely stopped process
its policy is to log that the token vanished while the process runs and leave it alone). The sim is not signalled
(it is the drone); vision rows need `--mode vision`.

`ok` applies the issue's criteria to each row. The table goes to stdout, everything to `--json`.
"""

from __future__ import annotations

import collections
import json
import math
import os
import re
import signal
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from dronestab.bus import Bus, BusOptions, open_router
from dronestab.runner import interrupt_on_stop_signals
from schemas import (
    ControlCommand,
    ControlStatus,
    FusionState,
    LinkStatus,
    Navdata,
    OpsRequest,
    SimTruth,
    VisionPose,
    topics,
)
from services.eval.garbage import BusGarbage
from services.eval.hold import _free_port, _spawn, _stop, hold_point_xy
from services.link.convert import command_to_pcmd
from services.ops.mission import take_off_and_hold
from services.supervisor.supervisor import ServiceSpec, Supervisor, dronestab_argv

MODES = ("oracle", "vision")
SETTLE_S = 4.0  # [s] hold before the hold point is taken
STALE_COMMAND_MS = 150.0  # [ms] the link's command timeout: no older motion command may reach the drone
TRACKING_BACK_S = 1.0  # [s] the limit for the tracker after the view returns
RESTORE_S = 2.0  # [s] the controller must be back in its loop within this after a fault ends (hold faults)
STEADY_S = 1.0  # [s] "back in its loop": this long without a control status tick out of it
LAPSE_MAX_S = 0.25  # [s] after that, a longer lapse out of the loop fails the row (a tick or two under load do not)
NAVDATA_RATE_DROP = 0.9  # [-] a link/status rate below this fraction of the pre-fault rate flags navdata loss
RESTART_S = 2.0  # [s] the limit: a killed service is back (its liveliness token) within this
STOP_S = 3.0  # [s] how long a stop-* row keeps the process stopped (SIGSTOP → SIGCONT)
LEASE_S = 1.0  # [s] the bus's liveliness lease (dronestab/bus.py): a hung process's token vanishes after about this
DETECT_SLACK_S = 0.5  # [s] allowed on top of the lease for the hang to be seen (keep-alive period, a loaded machine)


@dataclass(frozen=True)
class Step:
    """One action of a plan, `t_s` after the injection starts."""

    t_s: float
    action: str  # fault | camera | push | bus-garbage | emergency
    fault: str = ""
    duration_s: float = 0.0
    probability: float | None = None
    rate_hz: float | None = None
    battery_pct: float | None = None
    camera: str = ""
    dy_m: float = 0.0
    service: str = ""  # kill | stop | cont: whose process


@dataclass(frozen=True)
class Plan:
    name: str
    what: str
    steps: tuple[Step, ...]
    window_s: float  # [s] from the injection until the fault is over
    observe_s: float  # [s] watched after that
    limit_m: float = math.nan  # worst horizontal error allowed (NaN: no error criterion)
    expect: str = "hold"  # hold | land | emergency: what the drone must end doing
    detectors: tuple[str, ...] = ()
    video: bool = False  # the fault needs the real video stream (bytes to damage)
    view: bool = False  # a video fault: measure tracking back after the view returns
    control_args: tuple[str, ...] = ()
    detect_from_s: float = 0.0  # [s] detection latency counted from this step time (the emergency request)
    process: str = ""  # kill | stop: a process fault on `service` (the stack runs under the supervisor)
    service: str = ""
    vision_only: bool = False  # the service exists only in vision mode


PROCESS_DETECTORS = ("token-gone", "control-hover", "link-ttl-hover")


def _kill_plan(service: str, vision_only: bool = False, detectors: tuple[str, ...] = ()) -> Plan:
    return Plan(f"kill-{service}", f"SIGKILL of the {service} process during the hold (the supervisor restarts it)",
                (Step(0, "kill", service=service),), 0.0, 8.0, 0.10, detectors=PROCESS_DETECTORS + detectors,
                process="kill", service=service, vision_only=vision_only)  # fmt: skip


def _stop_plan(service: str, vision_only: bool = False, detectors: tuple[str, ...] = ()) -> Plan:
    return Plan(f"stop-{service}", f"SIGSTOP of the {service} process for {STOP_S:.0f} s, then SIGCONT (hung)",
                (Step(0, "stop", service=service), Step(STOP_S, "cont", service=service)), STOP_S, 6.0,
                detectors=PROCESS_DETECTORS + detectors, process="stop", service=service,
                vision_only=vision_only)  # fmt: skip


def _fault(t: float, name: str, duration_s: float = 0.0, **kw: float) -> Step:
    return Step(t, "fault", fault=name, duration_s=duration_s, **kw)  # type: ignore[arg-type]


PLANS: dict[str, Plan] = {p.name: p for p in (
    Plan("navdata-loss", "20 % of navdata packets lost for 8 s", (_fault(0, "navdata-loss", 8.0, probability=0.2),),
         8.0, 4.0, 0.05, detectors=("navdata-rate", "control-hover")),
    Plan("navdata-burst", "navdata cut 500 ms, three times 2 s apart",
         tuple(_fault(t, "navdata-burst", 0.5) for t in (0.0, 2.0, 4.0)), 4.5, 4.0, 0.05,
         detectors=("control-hover", "navdata-rate")),
    Plan("video-freeze", "front camera frozen for 1 s", (Step(0, "camera", camera="frozen"),
         Step(1.0, "camera", camera="normal")), 1.0, 4.0, 0.10, detectors=("vision-lost", "fusion-vision-lost"),
         view=True),
    Plan("video-black", "front camera black for 1 s", (Step(0, "camera", camera="covered"),
         Step(1.0, "camera", camera="normal")), 1.0, 4.0, 0.10, detectors=("vision-lost", "fusion-vision-lost"),
         view=True),
    Plan("video-corrupt", "every H.264 record damaged for 1 s", (_fault(0, "video-corrupt", 1.0, probability=1.0),),
         1.0, 4.0, 0.10, detectors=("vision-lost", "fusion-vision-lost"), video=True, view=True),
    Plan("wifi-cut", "all drone traffic dropped both ways for 3 s", (_fault(0, "wifi-cut", 3.0),), 3.0, 6.0,
         detectors=("link-disconnected", "control-hover")),
    Plan("garbage-navdata", "50 random datagrams/s to the navdata port for 5 s",
         (_fault(0, "garbage-navdata", 5.0, rate_hz=50.0),), 5.0, 3.0, 0.10, detectors=("navdata-bad",)),
    Plan("garbage-video", "random bytes in the video stream, 20 chunks/s for 5 s",
         (_fault(0, "garbage-video", 5.0, rate_hz=20.0),), 5.0, 3.0, 0.10, detectors=("video-garbage",), video=True),
    Plan("garbage-bus", "bad payloads on every bus key, 20 rounds/s for 5 s", (Step(0, "bus-garbage", duration_s=5.0),),
         5.0, 3.0, 0.10, detectors=("commands-rejected",)),
    Plan("battery-low", "battery set to 10 %", (_fault(0, "battery", battery_pct=10.0),), 0.0, 12.0, expect="land",
         detectors=("control-land",)),
    Plan("geofence", "pushed 0.8 m out of a 0.5 m geofence", (Step(0, "push", dy_m=0.8),), 1.5, 12.0, expect="land",
         detectors=("control-geofence", "control-land"), control_args=("--geofence-radius", "0.5")),
    Plan("emergency", "ops/emergency during 20 % navdata loss + navdata garbage",
         (_fault(0, "navdata-loss", 6.0, probability=0.2), _fault(0, "garbage-navdata", 6.0, rate_hz=50.0),
          Step(2.0, "emergency")), 6.0, 2.0, expect="emergency", detectors=("navdata-emergency",), detect_from_s=2.0),
    *(_kill_plan(s) for s in ("link", "fusion", "control")),
    _kill_plan("vision", True, ("fusion-vision-lost",)),
    _kill_plan("mapper", True),
    *(_stop_plan(s) for s in ("link", "fusion", "control")),
    _stop_plan("vision", True, ("fusion-vision-lost",)),
)}  # fmt: skip
FAULT_NAMES = tuple(PLANS)


def default_faults(mode: str) -> tuple[str, ...]:
    """Every fault that applies in `mode` (the vision service's rows need the vision service)."""
    return tuple(n for n, p in PLANS.items() if mode == "vision" or not p.vision_only)


@dataclass(frozen=True)
class FaultOptions:
    faults: tuple[str, ...] = default_faults("oracle")
    mode: str = "oracle"
    seed: int = 0
    scene: str = "college-room"
    settle_s: float = SETTLE_S  # [s] hold before the hold point is taken
    observe_scale: float = 1.0  # [-] multiplies every plan's observe_s (tests shorten it)

    def __post_init__(self) -> None:
        bad = [f for f in self.faults if f not in PLANS]
        if bad:
            raise ValueError(f"unknown fault(s) {', '.join(bad)}; known: {', '.join(FAULT_NAMES)}")
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r} must be one of {', '.join(MODES)}")
        need_vision = [f for f in self.faults if PLANS[f].vision_only]
        if need_vision and self.mode != "vision":
            raise ValueError(f"fault(s) {', '.join(need_vision)} signal the vision service: use --mode vision")
        if not 0.1 <= self.observe_scale <= 10.0:
            raise ValueError(f"observe_scale {self.observe_scale} must be in [0.1, 10]")


@dataclass
class FaultRow:
    fault: str
    ok: bool = False
    message: str = ""
    injected: str = ""
    injected_at_s: float = math.nan  # [s] after the hold point was taken
    detected_by: str = ""
    detected_s: float = math.nan  # [s] injection → first flag
    flags: dict[str, float] = field(default_factory=dict)  # every detector that fired → latency [s]
    drone_did: str = ""
    worst_m: float = math.nan
    baseline_worst_m: float = math.nan  # [m] the same over the settled hold just before the fault (no fault)
    error_end_m: float = math.nan
    recovered_s: float = math.nan
    lapses: int = 0  # control status ticks out of its loop after recovered_s (e.g. one stale fusion state)
    longest_lapse_s: float = 0.0  # [s] the longest run of them
    tracking_back_s: float = math.nan
    reconnect_s: float = math.nan
    stale_commands: int = -1
    pcmds_after: int = 0  # motion PCMDs that reached the drone after the WiFi cut
    unmatched_pcmds: int = 0  # of those, how many match no control/command the evaluation saw on the bus
    lost: dict[str, int] = field(default_factory=dict)
    services_alive: bool = True
    back_s: float = math.nan  # [s] process faults: the kill / SIGCONT → the service's liveliness token back
    restarts: int = -1  # process faults: how often the supervisor (or the tracker, for the mapper) restarted it
    supervisor: str = ""  # process faults: what the supervisor did


@dataclass
class _Streams:
    truth: Any
    status: Any
    link: Any
    pose: Any
    fusion: Any
    command: Any
    nav: Any

    @staticmethod
    def open(bus: Bus) -> _Streams:
        return _Streams(
            truth=bus.subscribe_fifo("sim/truth", SimTruth, maxlen=100_000),
            status=bus.subscribe_fifo("control/status", ControlStatus, maxlen=100_000),
            link=bus.subscribe_fifo("link/status", LinkStatus, maxlen=1_000),
            pose=bus.subscribe_fifo("vision/pose", VisionPose, maxlen=20_000),
            fusion=bus.subscribe_fifo("fusion/state", FusionState, maxlen=100_000),
            command=bus.subscribe_fifo("control/command", ControlCommand, maxlen=100_000),
            nav=bus.subscribe_fifo("link/navdata", Navdata, maxlen=100_000),
        )

    def drain(self) -> dict[str, list[Any]]:
        out: dict[str, list[Any]] = {}
        for name in ("truth", "status", "link", "pose", "fusion", "command", "nav"):
            q, items = getattr(self, name), []
            while (m := q.get()) is not None:
                items.append(m)
            out[name] = items
        return out


def _services(plan: Plan, opts: FaultOptions, address: str, fault_log: Path, work: Path) -> list[tuple[str, list[str]]]:
    """(service, dronestab arguments) of the stack, in start order."""
    video = plan.video or opts.mode == "vision"
    sim = ["sim", "--scene", opts.scene, "--address", address, "--seed", str(opts.seed), "--fault-log", str(fault_log)]
    sim += ["--oracle-vision"] if opts.mode == "oracle" else []
    sim += [] if video else ["--no-video"]
    link = ["link", "--drone", address, "--navdata-mode", "full"] + ([] if video else ["--no-video"])
    control = ["control", *plan.control_args]
    fusion = ["fusion"]
    if plan.process:  # as `dronestab up` runs them: a restarted control / fusion resumes from its note ...
        control += ["--resume-file", str(work / f"{plan.name}.control-resume.json")]
        fusion += ["--resume-file", str(work / f"{plan.name}.fusion-resume.json")]
    vision = ["vision"]
    if plan.process:  # ... and a restarted vision (or its mapper) resumes the map's checkpoint
        vision += ["--resume-file", str(work / f"{plan.name}.vision-map.npz")]
    out = [("sim", sim), ("link", link), ("fusion", fusion), ("control", control)]
    return out + ([("vision", vision)] if opts.mode == "vision" else [])


def run_fault(plan: Plan, opts: FaultOptions, work: Path, say: Any = print) -> FaultRow:
    """One fault experiment on a fresh stack (under the supervisor for a process fault)."""
    work.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    address = f"127.0.0.{60 + (opts.seed * 13 + FAULT_NAMES.index(plan.name)) % 190}"
    log = work / f"{plan.name}.log"
    log.write_bytes(b"")
    fault_log = work / f"{plan.name}.faults.jsonl"
    services = _services(plan, opts, address, fault_log, work)
    row = FaultRow(plan.name, injected=plan.what)
    if plan.process:
        with _Supervised(services, endpoint, work / f"{plan.name}-run", log) as stack:
            bus = Bus.open(BusOptions(connect=(endpoint,)), "ardrone", "eval", wait_s=10.0)
            watch = bus.session.liveliness().declare_subscriber(topics.alive_key("ardrone", "*"), stack.on_token)
            try:
                commands = _fly(plan, opts, bus, row, say, stack)
                row.services_alive = stack.all_running()
                stack.report(plan.service, row)
            finally:
                stack.resume_stopped()
                watch.undeclare()
                bus.close()
    else:
        procs = []
        with open_router((endpoint,)):
            for _, args in services:
                procs.append(_spawn(args, endpoint, log))
            bus = Bus.open(BusOptions(connect=(endpoint,)), "ardrone", "eval", wait_s=10.0)
            try:
                commands = _fly(plan, opts, bus, row, say)
                row.services_alive = all(p.poll() is None for p in procs)
            finally:
                bus.close()
                _stop(procs)
    _read_fault_log(fault_log, row, commands)
    _count_bad_logs(log, row)
    _judge(plan, row)
    return row


@dataclass(frozen=True)
class _Token:
    t_ns: int  # bus clock at receipt
    service: str
    alive: bool  # PUT (declared) or DELETE (gone)


class _Supervised:
    """The stack under the supervisor on a thread of this process, as `dronestab up` runs it: the pids to signal,
    the restarts it made, the liveliness tokens seen (fed by the eval's bus), the signals sent."""

    def __init__(self, services: list[tuple[str, list[str]]], endpoint: str, run_dir: Path, log: Path) -> None:
        self._out = log.open("a")
        specs = [ServiceSpec(name, dronestab_argv(*args), standby=name == "vision") for name, args in services]  # as up
        self.sup = Supervisor(specs, router_listen=(endpoint,), connect=(endpoint,), drone_id="ardrone",
                              run_dir=run_dir, out=self._out)  # fmt: skip
        self._thread = threading.Thread(target=self.sup.run, name="faults-supervisor", daemon=True)
        self.tokens: list[_Token] = []
        self._lock = threading.Lock()
        self.signalled_ns: dict[str, int] = {}  # kill | stop | cont → bus clock when sent
        self._stopped: dict[str, int] = {}  # service → pid held by SIGSTOP
        self._starts: dict[str, int] = {}

    def __enter__(self) -> _Supervised:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.resume_stopped()
        self.sup.stop_requested.set()
        self._thread.join(timeout=90.0)
        self._out.close()

    def on_token(self, sample: zenoh.Sample) -> None:  # a Zenoh callback thread
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            self.tokens.append(_Token(time.time_ns(), name, sample.kind == zenoh.SampleKind.PUT))

    def token_events(self) -> list[_Token]:
        with self._lock:
            return list(self.tokens)

    def _child(self, service: str) -> Any:
        return next((c for c in self.sup.children if c.spec.name == service), None)

    def pid(self, service: str) -> int | None:
        """The running process of `service` (the mapper: the child of the vision tracker's process)."""
        if service == "mapper":
            parent = self.pid("vision")
            return None if parent is None else _child_pid(parent, "mapper")
        child = self._child(service)
        proc = None if child is None else child.proc
        return proc.pid if proc is not None and proc.poll() is None else None

    def signal(self, service: str, action: str) -> str:
        """Send SIGKILL (kill), SIGSTOP (stop) or SIGCONT (cont) to `service`; '' or why it could not."""
        child = self._child(service)
        if child is not None and service not in self._starts:
            self._starts[service] = child.starts
        pid = self._stopped.pop(service, None) if action == "cont" else self.pid(service)
        if pid is None:
            return f"{action} {service}: no running process"
        sig = {"kill": signal.SIGKILL, "stop": signal.SIGSTOP, "cont": signal.SIGCONT}[action]
        try:
            os.kill(pid, sig)
        except OSError as exc:
            return f"{action} {service} (pid {pid}): {exc}"
        self.signalled_ns[action] = time.time_ns()
        t = self.signalled_ns[action]  # in the services' log format, to line their timestamps up with the signal
        self._out.write(f"{time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(t / 1e9))},{t // 1_000_000 % 1000:03d} "
                        f"eval: {action} {service} (pid {pid})\n")  # fmt: skip
        self._out.flush()
        if action == "stop":
            self._stopped[service] = pid
        return ""

    def resume_stopped(self) -> None:
        for service in list(self._stopped):
            self.signal(service, "cont")

    def all_running(self) -> bool:
        return all(c.proc is not None and c.proc.poll() is None and not c.failed for c in self.sup.children)

    def report(self, service: str, row: FaultRow) -> None:
        """The supervisor's part: restarts of `service` since the fault, and what it logged about it."""
        child = self._child(service)
        if child is not None:
            row.restarts = child.starts - self._starts.get(service, child.starts)
        elif self.signalled_ns:  # the mapper: restarted by the tracker, seen as its token coming back
            t0 = min(self.signalled_ns.values())
            row.restarts = sum(1 for t in self.token_events() if t.service == service and t.alive and t.t_ns >= t0)
        text = (self.sup.run_dir / "run.log").read_text(errors="replace") if self.sup.run_dir.exists() else ""
        hung = text.count(f"] {service} lost its liveliness token while its process runs")
        said = []
        if child is not None:
            said.append(f"restarted it {row.restarts}x" if row.restarts else "did not restart it")
        else:
            said.append(f"the tracker restarted it {row.restarts}x")
        if hung and not row.restarts:  # a killed one's token may vanish a moment before its exit is seen
            said.append(f"logged {hung}x that its token vanished while its process runs (left it running)")
        row.supervisor = "; ".join(said)


def _child_pid(parent: int, word: str) -> int | None:
    """A live child process of `parent` with `word` in its command line (Linux /proc), or None."""
    for d in Path("/proc").glob("[0-9]*"):
        try:
            stat = (d / "stat").read_text()
            cmdline = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if int(stat[stat.rfind(")") + 2 :].split()[1]) == parent and word.encode() in cmdline:
            return int(d.name)
    return None


def _fly(
    plan: Plan, opts: FaultOptions, bus: Bus, row: FaultRow, say: Any, stack: _Supervised | None = None
) -> _Commands | None:
    """Fly the experiment and measure what the bus shows; returns the motion commands published (for the stale
    check against the simulator's PCMD log), None when it did not get that far."""
    streams = _Streams.open(bus)
    needed = ["sim", "link", "fusion", "control"] + (["vision"] if opts.mode == "vision" else [])
    if why := take_off_and_hold(bus, needed, with_map=opts.mode == "vision"):
        row.message = why
        return None
    time.sleep(opts.settle_s)
    before = streams.drain()
    truths = [t for t in before["truth"] if not t.camera_exposure]
    if not truths:
        row.message = "no ground truth"
        return None
    t_last = truths[-1].t_sample_ns
    hold_xy = hold_point_xy(truths)
    # The same measure over the settled hold before the fault: what the hold wanders without one.
    settled = [t.T_world_body.position for t in truths if t.t_sample_ns >= t_last - int((opts.settle_s - 1.0) * 1e9)]
    row.baseline_worst_m = max(math.hypot(p.x - hold_xy[0], p.y - hold_xy[1]) for p in settled)
    base_link = before["link"][-1] if before["link"] else LinkStatus()
    base_rate = float(np.median([s.navdata_rate_hz for s in before["link"][-3:]])) if before["link"] else 0.0
    t0_ns = time.time_ns()
    row.injected_at_s = opts.settle_s
    say(f"  [{plan.name}] injecting: {plan.what}")
    garbage_threads = _play(plan, bus, opts.seed, t0_ns, row, stack)
    t_end_ns = t0_ns + int((plan.window_s + plan.observe_s * opts.observe_scale) * 1e9)
    time.sleep(max(0.0, (t_end_ns - time.time_ns()) / 1e9))
    for th in garbage_threads:
        th.join(timeout=10.0)
    core = {"sim", "link", "fusion", "control"}
    alive = bus.alive_services(timeout_s=2.0, expect=core)  # a partial answer is asked again
    missing = core - alive
    if missing:
        row.services_alive = False
        row.message = f"not alive on the bus: {', '.join(sorted(missing))}"
    data = streams.drain()
    drained_ns = time.time_ns()
    bus.request("land", OpsRequest(verb="land", timeout_s=10.0), timeout_s=11.0)
    if stack is not None:
        data["tokens"] = [t for t in stack.token_events() if t.service == plan.service]
        t0_ns = stack.signalled_ns.get(plan.process, t0_ns)  # the signal itself, a moment after the plan's t0
        if "cont" in stack.signalled_ns:
            data["cont_ns"] = [stack.signalled_ns["cont"]]
    _measure(plan, row, data, hold_xy, t0_ns, base_link, base_rate)
    table = [(c.t_sample_ns, tuple(_f32(v) for v in p[1:])) for c in data["command"] if (p := command_to_pcmd(c))]
    return _Commands(table, t0_ns + int(plan.window_s * 1e9), drained_ns, t0_ns)


def _play(
    plan: Plan, bus: Bus, seed: int, t0_ns: int, row: FaultRow, stack: _Supervised | None = None
) -> list[threading.Thread]:
    threads = []
    for step in sorted(plan.steps, key=lambda s: s.t_s):
        wait = (t0_ns + step.t_s * 1e9 - time.time_ns()) / 1e9
        if wait > 0:
            time.sleep(wait)
        if step.action in ("kill", "stop", "cont"):
            if stack is None:
                raise ValueError(f"{plan.name}: a process fault needs the supervised stack")
            if why := stack.signal(step.service, step.action):
                row.message = why
            continue
        if step.action == "fault":
            req = OpsRequest(verb="fault", fault=step.fault, duration_s=step.duration_s, probability=step.probability,
                             rate_hz=step.rate_hz, battery_pct=step.battery_pct, timeout_s=2.0)  # fmt: skip
            reply = bus.request("fault", req, timeout_s=3.0)
        elif step.action == "camera":
            reply = bus.request("camera", OpsRequest(verb="camera", camera=step.camera, timeout_s=2.0), timeout_s=3.0)  # type: ignore[arg-type]
        elif step.action == "push":
            reply = bus.request("push", OpsRequest(verb="push", dx=0.0, dy=step.dy_m, timeout_s=2.0), timeout_s=3.0)
        elif step.action == "emergency":
            reply = bus.request("emergency", OpsRequest(verb="emergency", timeout_s=3.0), timeout_s=4.0)
            row.flags["emergency-reply-ok"] = float(reply.ok)
        else:  # bus-garbage, from a thread of its own
            garbage = BusGarbage(bus, seed)
            row.lost["bus_garbage_sent"] = 0

            def run(g: BusGarbage = garbage, d: float = step.duration_s) -> None:
                row.lost["bus_garbage_sent"] = g.run(d).total
                g.close()

            th = threading.Thread(target=run, name="bus-garbage", daemon=True)
            th.start()
            threads.append(th)
            continue
        if not reply.ok:
            row.message = f"{step.action} {step.fault or step.camera}: {reply.message}"
    return threads


def _first(items: list[Any], t0_ns: int, pred: Any, stamp: Any = lambda m: m.t_sample_ns) -> float:
    """[s] after t0 of the first item (by its stamp) at or after t0 that satisfies pred; NaN if none."""
    for m in items:
        if stamp(m) >= t0_ns and pred(m):
            return float(stamp(m) - t0_ns) / 1e9
    return math.nan


def _measure(
    plan: Plan,
    row: FaultRow,
    d: dict[str, list[Any]],
    hold_xy: tuple[float, float],
    t0_ns: int,
    base: LinkStatus,
    base_rate: float,
) -> None:
    end_ns = t0_ns + int(plan.window_s * 1e9)
    truth = [t for t in d["truth"] if not t.camera_exposure and t.t_sample_ns >= t0_ns]
    if truth:
        err = [
            math.hypot(t.T_world_body.position.x - hold_xy[0], t.T_world_body.position.y - hold_xy[1]) for t in truth
        ]
        row.worst_m = max(err)
        row.error_end_m = err[-1]
    status, link, pose, fusion, nav = d["status"], d["link"], d["pose"], d["fusion"], d["nav"]
    detectors = {
        "navdata-rate": lambda: _first(link, t0_ns, lambda s: s.navdata_rate_hz < NAVDATA_RATE_DROP * base_rate),
        "control-hover": lambda: _first(status, t0_ns, lambda s: bool(s.hovering_reason)),
        "vision-lost": lambda: _first(pose, t0_ns, lambda p: p.quality == "lost", lambda p: p.t_pub_ns),
        "fusion-vision-lost": lambda: _first(fusion, t0_ns, lambda s: s.vision_lost, lambda s: s.t_pub_ns),
        "link-disconnected": lambda: _first(link, t0_ns, lambda s: not s.connected),
        "navdata-bad": lambda: _first(link, t0_ns, lambda s: s.navdata_bad > base.navdata_bad),
        "video-garbage": lambda: _first(link, t0_ns, lambda s: s.video_garbage_bytes > base.video_garbage_bytes),
        "commands-rejected": lambda: _first(link, t0_ns, lambda s: s.commands_rejected > base.commands_rejected),
        "control-land": lambda: _first(status, t0_ns, lambda s: s.mode == "land"),
        "control-geofence": lambda: _first(status, t0_ns, lambda s: s.mode == "geofence"),
        "navdata-emergency": lambda: _first(nav, t0_ns, lambda n: n.emergency, lambda n: n.t_pub_ns),
        "token-gone": lambda: _first(d.get("tokens", []), t0_ns, lambda t: not t.alive, lambda t: t.t_ns),
        "link-ttl-hover": lambda: _first(link, t0_ns, lambda s: s.hover_fallbacks > base.hover_fallbacks),
    }
    for name in plan.detectors:
        latency = detectors[name]() - plan.detect_from_s
        if math.isfinite(latency):
            row.flags[name] = round(latency, 3)
    fired = [(v, k) for k, v in row.flags.items() if k in detectors]
    if fired:
        row.detected_s, row.detected_by = min(fired)
    # What the drone did: the control modes after the injection, in order of first appearance, with counts.
    seen: collections.Counter[str] = collections.Counter()
    for s in status:
        if s.t_sample_ns >= t0_ns:
            reason = re.split(r"[\d(:]", s.hovering_reason)[0].strip()  # "navdata 0.53 s old (...)" -> "navdata"
            seen[f"{s.mode}: hovering ({reason})" if reason else s.mode] += 1
    did = [f"{k} x{v}" for k, v in seen.items()][:5]
    final = nav[-1] if nav else None
    if final is not None and final.ctrl_state_name not in ("HOVERING", "FLYING"):
        did.append(f"ends {final.ctrl_state_name}" + (" (EMERGENCY)" if final.emergency else ""))
    row.drone_did = "; ".join(did)
    # Recovered: the start of the first STEADY_S of "hold in our own loop" after the fault's end; later lapses counted.
    if plan.expect == "hold":
        samples = [(s.t_sample_ns, s.mode == "hold" and not s.hovering_reason) for s in status]
        row.recovered_s, row.lapses, row.longest_lapse_s = recovery(samples, end_ns)
    if plan.process:
        row.back_s = _back_s(d.get("tokens", []), t0_ns, d.get("cont_ns", [end_ns])[0])
    if plan.view:
        row.tracking_back_s = _first(pose, end_ns, lambda p: p.quality != "lost", lambda p: p.t_pub_ns)
    if plan.name == "wifi-cut":
        row.reconnect_s = _first(nav, end_ns, lambda n: True, lambda n: n.t_pub_ns)
    last = link[-1] if link else base
    for key in ("navdata_bad", "navdata_stale", "video_garbage_bytes", "commands_rejected", "hover_fallbacks"):
        delta = getattr(last, key) - getattr(base, key)
        if delta:
            row.lost[f"link_{key}"] = delta


def _back_s(tokens: list[_Token], t_signal_ns: int, t_cont_ns: int) -> float:
    """[s] A process fault's service back on the bus: its token declared again after it vanished, from the kill
    (t_cont_ns = t_signal_ns) or the SIGCONT; 0 if the token never vanished, NaN if it never came back."""
    gone = [t.t_ns for t in tokens if t.t_ns >= t_signal_ns and not t.alive]
    if not gone:
        return 0.0
    back = [t.t_ns for t in tokens if t.t_ns >= gone[0] and t.alive]
    return max(back[0] - t_cont_ns, 0) / 1e9 if back else math.nan


def _f32(x: float) -> float:
    return float(np.float32(x))


@dataclass
class _Commands:
    table: list[tuple[int, tuple[float, ...]]]  # (t_sample ns, roll, pitch, gaz, yaw as the drone decodes them)
    fault_end_ns: int
    until_ns: int  # the commands were collected up to here: later PCMDs cannot be judged
    t0_ns: int = 0  # the injection


def stale_pcmds(
    arrivals: Sequence[tuple[int, tuple[float, ...]]],
    commands: Sequence[tuple[int, tuple[float, ...]]],
    after_ns: int,
    before_ns: int,
) -> tuple[int, int, int]:
    """(motion PCMDs that arrived between `after_ns` and `before_ns`, how many carried a control/command older
    than STALE_COMMAND_MS at arrival, how many match no command seen on the bus). `arrivals`: (arrival ns, (roll,
    pitch, gaz, yaw)) as the drone decoded them; `commands`: (t_sample ns, the same four values as float32) of the
    commands published. A PCMD's command is the youngest one with its values sampled before the arrival."""
    limit_ns = int(STALE_COMMAND_MS * 1e6)
    by_values: dict[tuple[float, ...], list[int]] = collections.defaultdict(list)
    for ts, v in commands:
        by_values[v].append(ts)
    n = stale = unmatched = 0
    for t_ns, values in arrivals:
        if not after_ns <= t_ns < before_ns:
            continue
        n += 1
        sampled = [ts for ts in by_values.get(values, ()) if ts <= t_ns]
        if not sampled:
            unmatched += 1
        elif t_ns - max(sampled) > limit_ns:
            stale += 1
    return n, stale, unmatched


def _read_fault_log(path: Path, row: FaultRow, commands: _Commands | None) -> None:
    if not path.exists():
        return
    arrivals: list[tuple[int, tuple[float, ...]]] = []
    hovers: list[int] = []  # arrival ns of hover PCMDs (flag 0): the firmware hover asked by control or the link
    lost: dict[str, int] = {}
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # the last line of a killed simulator
        if rec.get("event") == "pcmd" and rec.get("flag", 0) & 1:
            arrivals.append((int(rec["t_ns"]), (rec["roll"], rec["pitch"], rec["gaz"], rec["yaw"])))
        elif rec.get("event") == "pcmd":
            hovers.append(int(rec["t_ns"]))
        elif rec.get("event") in ("end", "counters"):
            counters = rec.get("counters", rec)
            lost = {k: int(v) for k, v in counters.items() if k not in ("event", "t_ns") and isinstance(v, int)}
    for key in ("navdata_dropped", "uplink_dropped", "video_records_dropped", "video_records_corrupted",
                "garbage_datagrams", "garbage_video_bytes"):  # fmt: skip
        if lost.get(key):
            row.lost[f"sim_{key}"] = lost[key]
    if commands is not None and row.fault.startswith(("kill-", "stop-")):
        first_hover = next((t for t in hovers if t >= commands.t0_ns), None)
        if first_hover is not None:
            row.flags["drone-hover-pcmd"] = round((first_hover - commands.t0_ns) / 1e9, 3)
    if commands is not None and row.fault == "wifi-cut":
        row.pcmds_after, row.stale_commands, row.unmatched_pcmds = stale_pcmds(
            arrivals, commands.table, commands.fault_end_ns, commands.until_ns
        )


_BAD_LINE = re.compile(r"dropping undecodable message on (\S+):")


def _count_bad_logs(path: Path, row: FaultRow) -> None:
    """Bad bus messages as the services logged them (once per topic and kind), and the firmware's LOST_COM."""
    if not path.exists():
        return
    text = path.read_text(errors="replace")
    kinds = len(_BAD_LINE.findall(text))
    if kinds:
        row.lost["bus_bad_kinds_logged"] = kinds
    if "LOST_COM" in text:
        row.drone_did = (row.drone_did + "; " if row.drone_did else "") + "firmware hovered (LOST_COM)"
    if "Traceback" in text:
        row.message = (row.message + "; " if row.message else "") + "a traceback in the service logs"


def recovery(samples: Sequence[tuple[int, bool]], end_ns: int, steady_s: float = STEADY_S) -> tuple[float, int, float]:
    """(recovered_s, lapses, longest_lapse_s) from control status samples (t_sample_ns, in its own loop).

    recovered_s: from `end_ns` to the first in-loop sample that starts `steady_s` of in-loop samples (nan if there
    is none, or no sample after `end_ns`); 0 if the loop was never left. Then every out-of-loop sample after it is a
    lapse, and the longest lapse is the time from a lapse's first sample to the next in-loop sample (or the last one).
    """
    after = sorted((t, ok) for t, ok in samples if t >= end_ns)
    if not after:
        return math.nan, 0, 0.0
    start: int | None = None
    for i, (t, ok) in enumerate(after):
        if not ok or (i > 0 and after[i - 1][1]):
            continue  # not the first sample of an in-loop run
        bad = next((u for u, good in after[i:] if not good), None)
        if bad is None or bad - t >= steady_s * 1e9:  # the run lasts steady_s, or to the end of the data
            start = i
            break
    if start is None:
        return math.nan, 0, 0.0
    recovered_s = 0.0 if start == 0 else (after[start][0] - end_ns) / 1e9
    lapses, longest_ns, lapse_t0 = 0, 0, None
    for t, ok in after[start:]:
        if not ok:
            lapses += 1
            lapse_t0 = t if lapse_t0 is None else lapse_t0
        elif lapse_t0 is not None:
            longest_ns, lapse_t0 = max(longest_ns, t - lapse_t0), None
    if lapse_t0 is not None:
        longest_ns = max(longest_ns, after[-1][0] - lapse_t0)
    return recovered_s, lapses, longest_ns / 1e9


def _judge(plan: Plan, row: FaultRow) -> None:
    why = [row.message] if row.message else []
    if not math.isfinite(row.worst_m):
        why.append("no ground truth measured")
    if math.isfinite(plan.limit_m) and row.worst_m > plan.limit_m:
        why.append(f"worst {row.worst_m:.3f} m > {plan.limit_m:.2f} m")
    if not row.detected_by:
        why.append("not detected")
    if not row.services_alive:
        why.append("a service died")
    restore_s = RESTORE_S + (row.back_s if plan.process and math.isfinite(row.back_s) else 0.0)
    if plan.expect == "hold" and not (math.isfinite(row.recovered_s) and row.recovered_s <= restore_s):
        why.append(f"hold not resumed within {restore_s:.1f} s")
    if plan.expect == "hold" and row.longest_lapse_s > LAPSE_MAX_S:
        why.append(f"left the hold again for {row.longest_lapse_s:.2f} s after resuming")
    if plan.process:
        why += _judge_process(plan, row)
    if plan.view and not row.tracking_back_s <= TRACKING_BACK_S:
        why.append(f"tracking back {row.tracking_back_s:.2f} s > {TRACKING_BACK_S:.0f} s")
    if plan.name == "wifi-cut":
        if not math.isfinite(row.reconnect_s):
            why.append("link never reconnected")
        if row.stale_commands != 0:
            why.append(f"{row.stale_commands} stale motion commands reached the drone")
    if plan.expect == "land" and "ends LANDED" not in row.drone_did:
        why.append("did not land")
    if plan.expect == "emergency" and "EMERGENCY" not in row.drone_did:
        why.append("no emergency")
    row.ok = not why
    row.message = "; ".join(why) if why else "ok"


def _judge_process(plan: Plan, row: FaultRow) -> list[str]:
    """The issue's criteria for a kill (back within RESTART_S) or a stop (seen within the lease, the drone told to
    hover, not restarted, back after SIGCONT)."""
    why = []
    if not math.isfinite(row.back_s):
        why.append(f"{plan.service} never came back on the bus")
    elif plan.process == "kill" and row.back_s > RESTART_S:
        why.append(f"restart took {row.back_s:.2f} s > {RESTART_S:.0f} s")
    if plan.process == "stop":
        gone = row.flags.get("token-gone", math.nan)
        if not gone <= LEASE_S + DETECT_SLACK_S:
            why.append(f"the hang was not seen within the lease ({gone:.2f} s > {LEASE_S + DETECT_SLACK_S:.1f} s)")
        if "control-hover" not in row.flags and "drone-hover-pcmd" not in row.flags:
            why.append("control never fell back to hover")
        if row.restarts > 0:
            why.append(f"the stopped {plan.service} was restarted {row.restarts}x")
    return why


def format_table(rows: list[FaultRow], mode: str, scene: str) -> str:
    def num(x: float, unit: str = "") -> str:
        return f"{x:.2f}{unit}" if math.isfinite(x) else "-"

    head = f"{'fault':<16} {'ok':<3} {'detected (latency)':<30} {'worst_m':>8} {'base_m':>7} {'recov_s':>8}"
    head += "  drone did | lost"
    lines = [f"faults during a hold in {scene}, mode {mode} (errors against ground truth)", head]
    for r in rows:
        det = f"{r.detected_by} ({r.detected_s:.2f} s)" if r.detected_by else "-"
        extra = []
        if math.isfinite(r.tracking_back_s):
            extra.append(f"tracking back {r.tracking_back_s:.2f} s")
        if math.isfinite(r.reconnect_s):
            extra.append(f"reconnect {r.reconnect_s:.2f} s, {r.stale_commands} stale of {r.pcmds_after} PCMDs"
                         + (f" ({r.unmatched_pcmds} unmatched)" if r.unmatched_pcmds else ""))  # fmt: skip
        if r.lapses:
            extra.append(f"{r.lapses} ticks out of the loop after recovering (longest {r.longest_lapse_s:.2f} s)")
        if r.fault.startswith(("kill-", "stop-")):
            if "drone-hover-pcmd" in r.flags:
                extra.append(f"hover PCMD at the drone {r.flags['drone-hover-pcmd']:.2f} s")
            extra.append(f"back on the bus {num(r.back_s, ' s')}; supervisor {r.supervisor or '-'}")
        lost = ", ".join(f"{k} {v}" for k, v in r.lost.items())
        did = r.drone_did + (f" [{'; '.join(extra)}]" if extra else "") + ("" if r.ok else f"  FAILED: {r.message}")
        nums = f"{num(r.worst_m):>8} {num(r.baseline_worst_m):>7} {num(r.recovered_s):>8}"
        lines.append(f"{r.fault:<16} {'yes' if r.ok else 'NO':<3} {det:<30} {nums}  {did} | {lost or '-'}")
    return "\n".join(lines)


def run_eval(opts: FaultOptions, out_json: Path | None, work: Path) -> int:
    rows: list[FaultRow] = []
    t0 = time.monotonic()
    for i, name in enumerate(opts.faults, 1):
        print(f"[{i}/{len(opts.faults)}] {name}: starting the stack ({time.monotonic() - t0:.0f} s)", flush=True)
        row = run_fault(PLANS[name], opts, work, say=lambda s: print(s, flush=True))
        rows.append(row)
        print(f"[{i}/{len(opts.faults)}] {name}: {'ok' if row.ok else 'FAILED'}, worst {row.worst_m:.3f} m; "
              f"{row.message}   ({time.monotonic() - t0:.0f} s)", flush=True)  # fmt: skip
    print(format_table(rows, opts.mode, opts.scene))
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        plans = {n: asdict(PLANS[n]) for n in opts.faults}
        doc = {"options": asdict(opts), "plans": plans, "rows": [asdict(r) for r in rows]}
        out_json.write_text(json.dumps(doc, indent=2, default=str) + "\n")
    return 0 if all(r.ok for r in rows) else 1


def main_args(args: Any) -> int:
    interrupt_on_stop_signals()  # a SIGTERM or SIGINT stops the processes this run started
    faults = tuple(args.fault or default_faults(args.mode))
    opts = FaultOptions(faults=faults, mode=args.mode, seed=args.seed, scene=args.scene)
    return run_eval(opts, args.json, args.work)
