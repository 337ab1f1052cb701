"""`dronestab control`: the controller on the bus.

Threads:
- Zenoh's callback threads only fill the latest-value slots of `fusion/state` and `link/navdata` (bus.py);
- the **control thread** (the one owner of the `Controller`) wakes on every new fusion state, computes and
  publishes `control/command` and `control/status` at once (at most `rate_hz`; at least every 1.5 periods without
  a new state, so the stale-state rule fires and the status keeps coming);
- the bus's ops workers run the `ops/hold`, `ops/goto`, `ops/init` handlers: they hand the request to the control
  thread (a queue drained every tick) and wait for its ticket, then — for goto and init — for the manoeuvre's end;
- a small executor sends the controller's own requests (`ops/land` to the link, `ops/keyframe` to vision).

Publishing: a command only while a flying mode is active (idle publishes nothing but one explicit hover when a
flying mode ends; after an emergency nothing at all); the status on every tick. The state → command latency
(fusion's `t_pub_ns` to our publish) is recorded per tick; `latency_ms()` gives its median and p99.
Liveliness: the bus declares `alive/control`.
Restarts (resume.py): with a resume file the control thread keeps a note of the hold it flies; a process started
while a fresh note lies there (the supervisor restarting a killed control) asks that hold itself.
"""

from __future__ import annotations

import logging
import queue
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from pathlib import Path

from schemas.control_command import ControlCommand
from schemas.control_status import ControlStatus
from schemas.fusion_state import FusionState
from schemas.navdata import Navdata
from schemas.ops import OpsReply, OpsRequest
from services.control.config import ControlConfig
from services.control.controller import Controller, Ticket
from services.control.resume import NOTE_PERIOD_S, RESUMABLE_PROGRAMS, ResumeNote, read_note, remove_note, write_note

log = logging.getLogger(__name__)

SERVICE_NAME = "control"
TICKET_WAIT_S = 1.0  # [s] an ops handler waits this long for the control thread to accept or refuse
MIN_TICK_FRACTION = (
    0.6  # ticks on new states are at least this fraction of a period apart (rate cap; fusion's timer jitters)
)
MAX_TICK_PERIODS = 1.5  # without a new state, tick after this many periods anyway
LATENCY_WINDOW = 3000  # ticks kept for the latency statistics


class BusOpsPort:
    """The controller's `OpsPort`: each request runs `bus.request` on a worker thread."""

    def __init__(self, bus: object) -> None:
        from dronestab.bus import Bus

        assert isinstance(bus, Bus)
        self._bus = bus
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="control-req")

    def submit(self, verb: str, timeout_s: float, restart: bool = False) -> Future[OpsReply]:
        # The service's own wait ends (with a clear reply) before the query's timeout does.
        req = OpsRequest(verb=verb, timeout_s=max(timeout_s - 0.5, 0.1), requester=SERVICE_NAME,  # type: ignore[arg-type]
                         restart=restart)  # fmt: skip
        return self._pool.submit(self._bus.request, verb, req, timeout_s)

    def shutdown(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


@dataclass
class _PendingOp:
    request: OpsRequest
    ticket: Future[Ticket] = field(default_factory=Future)


class ControlService:
    """Wires a `Controller` to the bus (see the module docstring). `clock_ns` is the bus clock."""

    def __init__(
        self,
        cfg: ControlConfig,
        bus: object,
        clock_ns: Callable[[], int] = time.time_ns,
        resume_file: Path | None = None,
    ) -> None:
        from dronestab.bus import Bus

        assert isinstance(bus, Bus)
        self.cfg = cfg
        self.bus = bus
        self.now_ns = clock_ns
        self._port = BusOpsPort(bus)
        self.controller = Controller(cfg, self._port)
        self._state = bus.subscribe_latest("fusion/state", FusionState)
        self._nav = bus.subscribe_latest("link/navdata", Navdata)
        self._pub_cmd = bus.publisher("control/command", ControlCommand, express=True)
        self._pub_status = bus.publisher("control/status", ControlStatus)
        self._ops: queue.SimpleQueue[_PendingOp] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._latency_ns: deque[int] = deque(maxlen=LATENCY_WINDOW)
        self._lock = threading.Lock()  # guards _latency_ns and the counters below (read by other threads)
        self.ticks = 0
        self.commands = 0
        self.last_status: ControlStatus | None = None
        self._died = threading.Event()
        self._resume_file = resume_file
        self._resume = read_note(resume_file) if resume_file is not None else None  # the previous process's hold
        self._resume_refusal = ""
        self._note_written_ns = 0  # when this process last wrote the note (0: it has none out)
        if self._resume is not None:
            log.info("found the previous control process's note (%s): resuming it once the drone flies", self._resume)
        for verb in ("hold", "goto", "init"):
            bus.serve_ops(verb, self._handle_op)

    # --- lifecycle ---------------------------------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self._guarded_loop, name="control-loop", daemon=True)
        self._thread.start()
        log.info("control running at %.0f Hz", self.cfg.rate_hz)

    @property
    def died(self) -> threading.Event:
        return self._died

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        # Last words: if we were flying the drone, hand it to the firmware hover now (not at the command's ttl).
        if self.controller.queue.active and not self.controller.emergency:
            try:
                self._pub_cmd.put(ControlCommand(hover=True, t_sample_ns=self.now_ns(), ttl_ms=self.cfg.command_ttl_ms))
            except Exception:  # the session may be closing
                log.debug("final hover not published", exc_info=True)
        if self._resume_file is not None:  # a clean stop: nothing for a next process to resume
            remove_note(self._resume_file)
        self._port.shutdown()

    def latency_ms(self) -> tuple[float, float, int]:
        """(median, p99, count) of the state → command latency [ms] over the last ticks on new states."""
        with self._lock:
            data = sorted(self._latency_ns)
        if not data:
            return float("nan"), float("nan"), 0
        p99 = data[min(len(data) - 1, int(0.99 * len(data)))]
        return statistics.median(data) / 1e6, p99 / 1e6, len(data)

    # --- the control thread -------------------------------------------------------------------------------------

    def _guarded_loop(self) -> None:
        try:
            self._loop()
        except Exception:
            log.exception("control loop died; the link hovers once the last command expires")
            self._died.set()

    def _loop(self) -> None:
        period = self.cfg.period_s
        seen = 0
        last = time.monotonic() - period  # the last tick of either kind (for the at-least-every rule)
        last_fresh = last  # the last tick on a new state (for the rate cap: a keep-alive tick never delays one)
        while not self._stop.is_set():
            # Coasting (no new states, flying on navdata dead reckoning): every period, not every 1.5.
            every = period if self.controller.coasting else MAX_TICK_PERIODS * period
            wait = last + every - time.monotonic()
            _, count = self._state.wait_newer(seen, timeout=max(wait, 0.0))
            fresh = count > seen
            now = time.monotonic()
            if fresh:
                early = last_fresh + MIN_TICK_FRACTION * period - now
                if early > 0.0 and self._stop.wait(early):
                    return
                seen = self._state.count
            elif now - last < every:
                continue
            last = time.monotonic()
            if fresh:
                last_fresh = last
            self._tick(fresh)

    def _tick(self, fresh: bool) -> None:
        state = self._state.get()
        nav = self._nav.get()
        now = self.now_ns()
        out = self.controller.tick(state, nav, now)
        # Requests after the tick: they are judged on this tick's inputs (not the previous tick's navdata, which
        # may still say TRANS_TAKEOFF a moment after the drone reports hovering); they act from the next tick on.
        self._drain_ops(now)
        if self._resume_file is not None:
            self._resume_step(state, now, self._resume_file)
        if out.command is not None:
            self._pub_cmd.put(out.command)
        if fresh and state is not None and out.command is not None and state.t_pub_ns > 0:
            with self._lock:
                self._latency_ns.append(self.now_ns() - state.t_pub_ns)
        self._pub_status.put(out.status)
        self.last_status = out.status  # an immutable message: other threads may read the reference
        with self._lock:
            self.ticks += 1
            self.commands += out.command is not None

    def _resume_step(self, state: FusionState | None, now_ns: int, path: Path) -> None:
        """Resume the previous process's hold (until it is done, superseded or too old); keep our own note."""
        note = self._resume
        if note is not None:
            if self.controller.queue.active:
                log.info("not resuming the previous control process's hold: an operator request came first")
                self._resume = None
            elif not note.fresh(now_ns):
                log.warning("not resuming the previous control process's hold: its note is %.1f s old (%s)",
                            note.age_s(now_ns), self._resume_refusal or "the drone never flew")  # fmt: skip
                self._resume = None
                remove_note(path)
            else:
                ticket = self.controller.request(note.request(state), now_ns)
                if ticket.accepted:
                    log.warning("resumed the previous control process's %s (note %.2f s old): %s", note.program,
                                note.age_s(now_ns), ticket.message)  # fmt: skip
                    self._resume = None
                else:
                    self._resume_refusal = ticket.message  # asked again on the next tick
                return
        queue = self.controller.queue
        target = queue.current.target() if queue.active and queue.current is not None else None
        if queue.name not in RESUMABLE_PROGRAMS or target is None or state is None:
            if self._note_written_ns:
                remove_note(path)
                self._note_written_ns = 0
        elif now_ns - self._note_written_ns >= NOTE_PERIOD_S * 1e9:
            note = ResumeNote(now_ns, queue.name, target.x, target.y, target.z, target.yaw, state.reset_counter)
            try:
                write_note(path, note)
                self._note_written_ns = now_ns
            except OSError as exc:
                log.warning("cannot write the resume note %s: %s", path, exc)
                self._note_written_ns = now_ns  # retried after NOTE_PERIOD_S

    def _drain_ops(self, now_ns: int) -> None:
        while True:
            try:
                op = self._ops.get_nowait()
            except queue.Empty:
                return
            try:
                op.ticket.set_result(self.controller.request(op.request, now_ns))
            except Exception as exc:  # a bug must still answer the operator
                log.exception("ops/%s failed in the controller", op.request.verb)
                op.ticket.set_result(Ticket(False, f"internal error: {exc}"))

    # --- operator requests (bus ops worker threads) ---------------------------------------------------------------

    def _handle_op(self, req: OpsRequest) -> OpsReply:
        t0 = time.monotonic()
        if self._thread is None or not self._thread.is_alive():
            return OpsReply(verb=req.verb, ok=False, message="the control loop is not running")
        pending = _PendingOp(req)
        self._ops.put(pending)
        try:
            ticket = pending.ticket.result(timeout=TICKET_WAIT_S)
        except FutureTimeout:
            return OpsReply(verb=req.verb, ok=False, message=f"the control loop did not answer in {TICKET_WAIT_S} s")
        if not ticket.accepted:
            return OpsReply(verb=req.verb, ok=False, message=f"refused: {ticket.message}")
        if req.verb == "hold" or ticket.done is None:
            return OpsReply(verb=req.verb, ok=True, message=ticket.message)
        left = max(req.timeout_s - (time.monotonic() - t0), 0.0)
        try:
            ok, message = ticket.done.result(timeout=left)
        except FutureTimeout:
            status = self._what_now()
            return OpsReply(
                verb=req.verb,
                ok=False,
                message=f"{ticket.message}; not finished after {req.timeout_s:.1f} s ({status}); it goes on",
            )
        return OpsReply(verb=req.verb, ok=ok, message=message)

    def _what_now(self) -> str:
        st = self.last_status
        if st is None:
            return "no status yet"
        return f"mode {st.mode}, {st.error_xy:.2f} m from the target" + (
            f", hovering: {st.hovering_reason}" if st.hovering_reason else ""
        )


def run_control(
    cfg: ControlConfig,
    bus: object,
    duration_s: float | None = None,
    stop: threading.Event | None = None,
    resume_file: Path | None = None,
) -> int:
    """Run the control service until `stop` is set, the duration ends, or its loop dies; 0 on a clean stop."""
    svc = ControlService(cfg, bus, resume_file=resume_file)
    svc.start()
    deadline = None if duration_s is None else time.monotonic() + duration_s
    stop = stop or threading.Event()
    next_report = time.monotonic() + 10.0
    try:
        while not stop.is_set() and not svc.died.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            stop.wait(0.2)
            if time.monotonic() >= next_report:
                med, p99, n = svc.latency_ms()
                if n:
                    log.info("state → command latency: median %.2f ms, p99 %.2f ms (%d ticks)", med, p99, n)
                next_report += 10.0
    finally:
        died = svc.died.is_set()
        svc.stop()
    return 1 if died else 0
