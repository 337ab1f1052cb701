"""`dronestab up`: launches every service as its own OS process, watches them, restarts the ones that crash.

Role and threads: the main thread runs `Supervisor.run()`; one thread per child waits on its exit and turns it into
an event on a queue; one thread per child copies its output to the run's single log stream with a `[name]`
prefix (and to `run.log` in the run folder). The supervisor also holds the bus router (an in-process router-mode
Zenoh session) so the services find each other — unless `router_listen` is empty: then everything joins a router
that runs elsewhere (`dronestab up --connect EP` without `--listen`, one `dronestab router` for several drones, each
stack under its own `--drone-id`) — and a bus session of its own to watch liveliness tokens and to land the drone
before stopping. With `secure_dir` (`dronestab up --secure DIR`) the router runs the secure profile
(TLS, mTLS, access control: dronestab/security.py) and every `dronestab` child gets `--secure DIR`, so it joins with
its subcommand's role (link → `link`, view → `viewer`, mission → `operator`, ...); the supervisor is `supervisor`.

Policy: a service that exits is restarted with bounded exponential backoff (0.5 s doubling to 8 s), except that
one which had run for STABLE_RUN_S is restarted at once (a crash in flight, not a crash loop: every 0.1 s of it is
an outage, e.g. a killed vision's); one that exits more than `max_restarts` times within `restart_window_s` is
reported and left down while the rest keep running. A `standby` service (vision, under `up`) has a warm spare: a
second process of the same command line with `--standby`, started SPARE_AFTER_S after the service is alive, that
has done its imports (about 1.5 s of a restart on a loaded machine) and waits off the bus for "go" on its stdin; a
restart hands over to it (a new spare follows), the stop closes its stdin. SIGINT/SIGTERM or the end of
`--duration`: if the drone is flying, land it first (wait for LANDED, bounded), then stop services in reverse
start order (SIGTERM, then SIGKILL after a grace period). Exit status 1 if any service failed for good or exited
non-zero at stop.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

log = logging.getLogger(__name__)

BACKOFF_START_S = 0.5  # [s] first restart delay
BACKOFF_MAX_S = 8.0  # [s] longest restart delay
STABLE_RUN_S = 10.0  # [s] a process that ran this long before it exited is restarted without a delay
# A spare's imports take ~0.5 s of CPU: right at a takeover they slowed the recovering stack (hovers on stale fusion).
SPARE_AFTER_S = 10.0  # [s] a standby service's warm spare starts this long after the service is alive
STOP_GRACE_S = 5.0  # [s] SIGTERM → SIGKILL
LAND_TIMEOUT_S = 15.0  # [s] how long to wait for LANDED before stopping anyway


@dataclass(frozen=True)
class ServiceSpec:
    """One service process: its name (also its liveliness token `alive/<name>`) and its command line."""

    name: str
    argv: tuple[str, ...]
    restart: bool = True
    ends_run: bool = False  # when it exits (a scripted mission), the run ends: land, stop the rest
    standby: bool = False  # keep a warm spare (argv + --standby): imported, off the bus, it takes over at an exit


@dataclass
class _Child:
    spec: ServiceSpec
    proc: subprocess.Popen[bytes] | None = None
    starts: int = 0
    exits: deque[float] = field(default_factory=deque)
    next_start: float = 0.0
    backoff_s: float = BACKOFF_START_S
    failed: bool = False
    stopping: bool = False
    started_at: float | None = None  # monotonic time of the current process's start
    spare: subprocess.Popen[bytes] | None = None  # spec.standby: the warm spare waiting on its stdin
    spare_due: float | None = None  # monotonic time to start the next spare


def _proc_stat(pid: int) -> list[str] | None:
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return raw[raw.rfind(")") + 2 :].split()  # fields from the state on (the name may hold spaces)


def process_tree_cpu_s(pid: int) -> float | None:
    """User + system CPU time [s] of a process and its live descendants (Linux /proc), None if unreadable."""
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    stats: dict[int, list[str]] = {}
    for d in Path("/proc").glob("[0-9]*"):
        f = _proc_stat(int(d.name))
        if f is not None:
            stats[int(d.name)] = f
    if pid not in stats:
        return None
    children: dict[int, list[int]] = {}
    for p, f in stats.items():
        children.setdefault(int(f[1]), []).append(p)  # f[1] = ppid
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        f = stats.get(p)
        if f is None:
            continue
        total += (int(f[11]) + int(f[12])) / tick  # utime, stime
        todo += children.get(p, [])
    return total


def dronestab_argv(*args: str) -> tuple[str, ...]:
    """The command line of a dronestab subcommand run with this interpreter."""
    return (sys.executable, "-m", "dronestab", *args)


class Supervisor:
    """Starts, watches and stops the services of one drone."""

    def __init__(
        self,
        specs: list[ServiceSpec],
        *,
        router_listen: tuple[str, ...],  # () = no router here: join the one at `connect`
        connect: tuple[str, ...],
        drone_id: str,
        run_dir: Path,
        max_restarts: int = 5,
        restart_window_s: float = 60.0,
        out: TextIO | None = None,
        secure_dir: Path | None = None,
    ) -> None:
        self.children = [_Child(s) for s in specs]
        self.secure_dir = secure_dir  # secure bus: each dronestab child joins with its subcommand's role
        self.router_listen = router_listen
        self.connect = connect
        self.drone_id = drone_id
        self.run_dir = run_dir
        self.max_restarts = max_restarts
        self.restart_window_s = restart_window_s
        self.out = out or sys.stdout
        self.events: queue.Queue[tuple[str, object]] = queue.Queue()
        self._log_lock = threading.Lock()
        self._log_file: TextIO | None = None
        self.stop_requested = threading.Event()

    # --- output ----------------------------------------------------------------------------------------------
    def say(self, name: str, line: str) -> None:
        text = f"[{name}] {line.rstrip()}\n"
        with self._log_lock:
            self.out.write(text)
            self.out.flush()
            if self._log_file is not None:
                self._log_file.write(f"{time.strftime('%H:%M:%S')} {text}")
                self._log_file.flush()

    def _pump_output(self, name: str, stream: object) -> None:
        assert hasattr(stream, "readline")
        for raw in iter(stream.readline, b""):
            self.say(name, raw.decode("utf-8", "replace"))

    # --- children --------------------------------------------------------------------------------------------
    def _argv(self, spec: ServiceSpec) -> list[str]:
        argv = list(spec.argv)
        if argv[:3] == [sys.executable, "-m", "dronestab"] and spec.name not in ("router",):
            for ep in self.connect:
                argv += ["--connect", ep]
            argv += ["--drone-id", self.drone_id]
            if self.secure_dir is not None:  # the child's identity is its subcommand's role (security.DEFAULT_IDENTITY)
                argv += ["--secure", str(self.secure_dir)]
        return argv

    def _popen(self, argv: list[str], stdin: int | None = None) -> subprocess.Popen[bytes]:
        env = {**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "error"), "PYTHONUNBUFFERED": "1"}
        return subprocess.Popen(argv, stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)  # fmt: skip

    def _start_spare(self, child: _Child) -> None:
        """A warm spare of a `standby` service: the same command line with --standby (it imports, then waits for
        "go" on its stdin, off the bus). Started once the running one is alive, so the two never start at once."""
        if not child.spec.standby or child.stopping or (child.spare is not None and child.spare.poll() is None):
            return
        child.spare = self._popen([*self._argv(child.spec), "--standby"], stdin=subprocess.PIPE)
        threading.Thread(target=self._pump_output, args=(child.spec.name, child.spare.stdout), daemon=True).start()
        self.say("supervisor", f"{child.spec.name}: warm spare started, pid {child.spare.pid}")

    def _take_spare(self, child: _Child) -> subprocess.Popen[bytes] | None:
        """The spare told to go (it becomes the service), or None: no spare, or it died waiting."""
        spare, child.spare = child.spare, None
        if spare is None or spare.poll() is not None or spare.stdin is None:
            return None
        try:
            spare.stdin.write(b"go\n")
            spare.stdin.close()
        except OSError:
            return None
        return spare

    def _stop_spare(self, child: _Child) -> None:
        spare, child.spare = child.spare, None
        if spare is None:
            return
        if spare.stdin is not None:
            with contextlib.suppress(OSError):
                spare.stdin.close()  # EOF: the spare exits 0 without joining the bus
        try:
            spare.wait(timeout=STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            spare.kill()
            spare.wait()

    def _start(self, child: _Child) -> None:
        spec = child.spec
        spare = self._take_spare(child)
        child.proc = spare if spare is not None else self._popen(self._argv(spec))
        child.starts += 1
        child.started_at = time.monotonic()
        proc = child.proc
        if spare is None:
            threading.Thread(target=self._pump_output, args=(spec.name, proc.stdout), daemon=True).start()

        def wait_exit() -> None:
            rc = proc.wait()
            self.events.put(("exit", (child, proc, rc)))

        threading.Thread(target=wait_exit, daemon=True).start()
        what = "started" if child.starts == 1 else f"restarted (start #{child.starts})"
        what += " from its warm spare" if spare is not None else ""
        self.say("supervisor", f"{spec.name} {what}, pid {proc.pid}")

    def _on_exit(self, child: _Child, proc: subprocess.Popen[bytes], rc: int) -> None:
        if proc is not child.proc or child.stopping:
            return
        now = time.monotonic()
        child.exits.append(now)
        while child.exits and child.exits[0] < now - self.restart_window_s:
            child.exits.popleft()
        if not child.spec.restart:
            self.say("supervisor", f"{child.spec.name} exited with {rc} (not restarted)")
            child.failed = rc != 0
            child.proc = None
            if child.spec.ends_run:
                self.say("supervisor", f"{child.spec.name} finished: ending the run")
                self.stop_requested.set()
            return
        if len(child.exits) > self.max_restarts:
            child.failed = True
            child.proc = None
            self.say("supervisor", f"{child.spec.name} exited with {rc} {len(child.exits)} times within "
                                   f"{self.restart_window_s:.0f} s: left down, the rest keep running")  # fmt: skip
            return
        ran_s = now - child.started_at if child.started_at is not None else 0.0
        delay_s = 0.0 if ran_s >= STABLE_RUN_S else child.backoff_s
        child.next_start = now + delay_s
        self.say("supervisor", f"{child.spec.name} exited with {rc}; restarting in {delay_s:.1f} s")
        if delay_s > 0.0:
            child.backoff_s = min(child.backoff_s * 2, BACKOFF_MAX_S)
        child.proc = None

    # --- run -------------------------------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> int:
        from dronestab.bus import Bus, BusOptions, open_router

        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._log_file = (self.run_dir / "run.log").open("a")
        deadline = None if duration_s is None else time.monotonic() + duration_s
        identity = "supervisor" if self.secure_dir is not None else None
        with open_router(self.router_listen, secure_dir=self.secure_dir) if self.router_listen else nullcontext():
            where = f"bus router on {', '.join(self.router_listen)}" if self.router_listen else (
                f"no router of its own: the services join the bus at {', '.join(self.connect)}")  # fmt: skip
            self.say("supervisor", f"{where}; drone id {self.drone_id}; logs in {self.run_dir}/run.log")
            opts = BusOptions(connect=self.connect, secure_dir=self.secure_dir, identity=identity)
            bus = Bus.open(opts, self.drone_id, "supervisor")
            rc = 1
            watch = self._watch_liveliness(bus)
            try:
                for child in self.children:
                    self._start(child)
                self._watch(deadline)
                self._land_if_flying(bus)
            finally:
                watch.undeclare()
                rc = self._stop_all()
                bus.close()
        if self._log_file is not None:
            self._log_file.close()
        return rc

    def _watch_liveliness(self, bus: object) -> Any:
        """Turn the children's liveliness tokens appearing and vanishing into events (a hung process keeps
        running but loses its token after the lease)."""
        import zenoh

        from schemas import topics

        assert hasattr(bus, "session")
        prefix = topics.alive_key(self.drone_id, "")

        def on_token(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr)[len(prefix) :]
            self.events.put(("alive", (name, sample.kind == zenoh.SampleKind.PUT)))

        return bus.session.liveliness().declare_subscriber(topics.alive_key(self.drone_id, "*"), on_token)

    def _on_alive(self, name: str, alive: bool) -> None:
        child = next((c for c in self.children if c.spec.name == name), None)
        if child is None or child.stopping:
            return
        running = child.proc is not None and child.proc.poll() is None
        if alive:
            child.backoff_s = BACKOFF_START_S  # it came up: the next crash starts the backoff again
            self.say("supervisor", f"{name} is alive on the bus")
            if child.spec.standby:
                child.spare_due = time.monotonic() + SPARE_AFTER_S
        elif running and child.spec.restart:
            self.say("supervisor", f"{name} lost its liveliness token while its process runs: hung or cut off?")

    def _watch(self, deadline: float | None) -> None:
        while not self.stop_requested.is_set():
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                self.say("supervisor", "duration reached")
                return
            for child in self.children:
                if child.proc is None and not child.failed and child.next_start and now >= child.next_start:
                    child.next_start = 0.0
                    self._start(child)
                if child.spare_due is not None and now >= child.spare_due and child.proc is not None:
                    child.spare_due = None
                    self._start_spare(child)
            try:
                kind, payload = self.events.get(timeout=0.1)
            except queue.Empty:
                continue
            assert isinstance(payload, tuple)
            if kind == "exit":
                exited_child, exited_proc, code = payload
                self._on_exit(exited_child, exited_proc, int(code))
            elif kind == "alive":
                self._on_alive(str(payload[0]), bool(payload[1]))

    def _land_if_flying(self, bus: object) -> None:
        from dronestab.bus import Bus
        from schemas import Navdata

        assert isinstance(bus, Bus)
        nav = bus.subscribe_latest("link/navdata", Navdata)
        m, _ = nav.wait_newer(0, timeout=1.0)
        if m is None or not m.flying:
            return
        self.say("supervisor", "drone is flying: landing before stopping")
        reply = bus.request("land", timeout_s=LAND_TIMEOUT_S)
        self.say("supervisor", f"land: {'ok' if reply.ok else 'FAILED'}: {reply.message}")

    def cpu_report(self) -> dict[str, float]:
        """CPU share of each running service since it started [% of one core], its child processes included (the
        vision tracker's mapper). Read from /proc; empty where /proc does not exist."""
        out: dict[str, float] = {}
        for child in self.children:
            proc = child.proc
            if proc is None or proc.poll() is not None or child.started_at is None:
                continue
            cpu_s = process_tree_cpu_s(proc.pid)
            wall = time.monotonic() - child.started_at
            if cpu_s is not None and wall > 0:
                out[child.spec.name] = 100.0 * cpu_s / wall
        return out

    def _stop_all(self) -> int:
        rc = 0
        cpu = self.cpu_report()
        if cpu:
            self.say("supervisor", "CPU share, % of one core: " + ", ".join(f"{k} {v:.0f}" for k, v in cpu.items()))
            import json

            (self.run_dir / "cpu.json").write_text(json.dumps(cpu, indent=2) + "\n")
        for child in reversed(self.children):
            child.stopping = True
            self._stop_spare(child)
            proc = child.proc
            if proc is None:
                rc |= int(child.failed)
                continue
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            try:
                code = proc.wait(timeout=STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                self.say("supervisor", f"{child.spec.name} ignored SIGTERM for {STOP_GRACE_S:.0f} s: killing it")
                proc.kill()
                code = proc.wait()
            self.say("supervisor", f"{child.spec.name} stopped ({code})")
            if code not in (0, -signal.SIGTERM) or child.failed:
                rc = 1
        return rc
