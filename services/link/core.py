"""The link's protocol logic without sockets or bus: navdata bootstrap, config/ack handshake, sequence checks, the
AT sender tick, command freshness, and operator requests that wait on navdata.

Follows the AR.Drone 2 protocol reference (`../shared/reference/ARDRONE2_PROTOCOL.md`) and the SDK's behaviour.
Threads: the service's navdata thread calls `on_navdata`, its sender thread calls `tick` at `send_rate_hz`, bus
callbacks call `set_command` (non-blocking), ops worker threads call the `request_*`/`wait_*` methods. One lock
guards all state; waits use a condition variable notified on every navdata packet (no polling sleeps).

Safety rules enforced here: the PCMD of every tick comes from a command younger than `command_timeout_ms` (and
its own ttl) or is the firmware hover (flag 0) — never a repeat of an old motion command; no value outside
[-1, 1] is ever encoded; emergency is a REF with the SELECT bit for a few ticks (the firmware acts on the edge).
"""

from __future__ import annotations

import enum
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from schemas.control_command import ControlCommand
from schemas.navdata import Navdata
from services.link import navdata as nd
from services.link.at import AtEncoder, CtrlMode, pack_datagrams
from services.link.clock import DroneClock
from services.link.config import LinkConfig
from services.link.convert import command_to_pcmd, navdata_to_message
from services.link.errors import NavdataError

log = logging.getLogger(__name__)

NAVDATA_TRIGGER = b"\x01\x00\x00\x00"  # what the SDK sends (any datagram works)
NS_PER_MS = 1_000_000
NS_PER_S = 1_000_000_000
SEND_LATENCY_WINDOW = 512  # commands kept for the command → PCMD latency statistic
Major = nd.CtrlStateMajor


class ConfigPhase(enum.Enum):
    """Where the CONFIG / ack (state bit 6) / AT*CTRL=5 handshake stands."""

    IDLE = "idle"  # bit 6 low: the next CONFIG may go
    WAIT_ACK = "wait_ack"  # CONFIG sent, waiting for bit 6
    WAIT_CLEAR = "wait_clear"  # CTRL 5 sent, waiting for bit 6 to drop


@dataclass
class LinkCounters:
    """Totals since start, published in link/status."""

    navdata_packets: int = 0
    navdata_bad: int = 0
    navdata_stale: int = 0
    navdata_resets: int = 0
    navdata_retriggers: int = 0
    datagrams_sent: int = 0
    hover_fallbacks: int = 0
    commands_rejected: int = 0
    configs_acked: int = 0
    config_resends: int = 0
    last_error: str = ""


@dataclass(frozen=True)
class DroneSnapshot:
    """What the latest navdata says (for operator requests and status)."""

    state: nd.ArdroneState = nd.ArdroneState(0)  # noqa: RUF009 (an immutable IntFlag)
    major: int = -1
    minor: int = 0
    battery_pct: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    receipt_ns: int = 0
    bootstrap: bool = True

    @property
    def flying_state(self) -> bool:
        return self.major in (Major.FLYING, Major.HOVERING, Major.TRANS_GOTOFIX)

    @property
    def emergency(self) -> bool:
        return bool(self.state & nd.ArdroneState.EMERGENCY)


class LinkCore:
    """State of one drone connection. All times are bus-clock nanoseconds passed in by the caller."""

    def __init__(self, config: LinkConfig, clock: DroneClock | None = None) -> None:
        self.cfg = config
        self.clock = clock or DroneClock(config.clock_window_s, config.navdata_min_latency_ms / 1000.0)
        self.counters = LinkCounters()
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._enc = AtEncoder()
        self._last_seq: int | None = None
        self._last_navdata_ns: int | None = None
        self._last_trigger_ns: int | None = None
        self._snapshot = DroneSnapshot()
        self._packets_seen = 0
        self._config_queue: deque[tuple[str, str]] = deque()
        self._config_phase = ConfigPhase.IDLE
        self._config_sent_ns = 0
        self._config_in_flight: tuple[str, str] | None = None
        self._configured_for_bootstrap = False
        self._want_ack_clear = False
        self._comwdg_due = False
        self._takeoff_wanted = False
        self._state_known = False  # no REF is sent before the first navdata says whether the drone flies
        self._select_plan: deque[bool] = deque()  # REF SELECT bit for the coming ticks (emergency edges)
        self._last_select = False
        self._oneshots: list[Callable[[AtEncoder], str]] = []
        self._oneshots_sent_ns: int | None = None  # when the last one-shot (FTRIM, CALIB) went out
        self._command: ControlCommand | None = None
        self._command_receipt_ns = 0
        self._command_sent: ControlCommand | None = None  # the last command that went out in a PCMD
        self._send_latency_ns: deque[int] = deque(maxlen=SEND_LATENCY_WINDOW)
        self.navdata_mode = "none"

    # --- navdata -------------------------------------------------------------------------------------------
    def _initial_configs(self) -> list[tuple[str, str]]:
        demo = self.cfg.navdata_mode == "demo"
        configs = [("general:navdata_demo", "TRUE" if demo else "FALSE")]
        if demo:
            configs.append(("general:navdata_options", str(self.cfg.navdata_options)))
        configs.extend(self.cfg.drone_config.items())
        return configs

    def on_navdata(self, data: bytes, receipt_ns: int) -> Navdata | None:
        """Handle one navdata datagram; return the SI message to publish (None for bootstrap/bad/stale)."""
        try:
            packet = nd.parse_packet(data)
        except NavdataError as exc:
            with self._lock:
                self.counters.navdata_bad += 1
                self.counters.last_error = f"navdata: {exc}"
            return None
        if packet.checksum_ok is not True:
            # Every real packet (bootstrap included) ends with a checksum option; without one we cannot tell a
            # truncated or damaged packet from a good one.
            with self._lock:
                self.counters.navdata_bad += 1
                self.counters.last_error = "navdata: packet without a valid checksum option"
            return None
        with self._cond:
            state = packet.state
            bootstrap = bool(state & nd.ArdroneState.NAVDATA_BOOTSTRAP)
            if not self._accept_sequence(packet.sequence, bootstrap):
                self.counters.navdata_stale += 1
                return None
            self._last_navdata_ns = receipt_ns
            self.counters.navdata_packets += 1
            self._packets_seen += 1
            if bootstrap:
                self.navdata_mode = "bootstrap"
                if not self._configured_for_bootstrap:
                    # Fresh drone (or a rebooted one): configure navdata and the drone from the start.
                    self._configured_for_bootstrap = True
                    self._config_queue = deque(self._initial_configs())
                    self._config_phase = ConfigPhase.IDLE
                    self._config_in_flight = None
            else:
                self._configured_for_bootstrap = False
                self.navdata_mode = "demo" if state & nd.ArdroneState.NAVDATA_DEMO else "full"
            self._handle_ack_bit(bool(state & nd.ArdroneState.COMMAND_ACK), receipt_ns)
            self._comwdg_due = bool(state & nd.ArdroneState.COM_WATCHDOG)
            time_opt = packet.option(nd.Time)
            if time_opt is not None:
                t_sample = self.clock.update(time_opt.total_s, receipt_ns)
            else:
                t_sample = receipt_ns - self.clock.min_latency_ns
            demo = packet.demo
            if not self._state_known:
                # The first packet tells whether the drone is already flying (the link restarted mid-flight):
                # adopt it, so the REF we start sending keeps it in the air instead of landing it.
                self._state_known = True
                flying = bool(state & nd.ArdroneState.FLY) and not state & nd.ArdroneState.EMERGENCY
                self._takeoff_wanted = self._takeoff_wanted or flying
                if flying:
                    log.info("drone already flying at link start: keeping it in the air")
            if demo is not None:
                msg = navdata_to_message(packet, t_sample)
                self._snapshot = DroneSnapshot(
                    state=state,
                    major=demo.ctrl_state_major,
                    minor=demo.ctrl_state_minor,
                    battery_pct=msg.battery_pct if msg else 0.0,
                    roll_rad=msg.roll if msg else 0.0,
                    pitch_rad=msg.pitch if msg else 0.0,
                    receipt_ns=receipt_ns,
                    bootstrap=bootstrap,
                )
            else:
                msg = None
                self._snapshot = DroneSnapshot(state=state, receipt_ns=receipt_ns, bootstrap=bootstrap)
            self._cond.notify_all()
            return msg

    def _accept_sequence(self, seq: int, bootstrap: bool) -> bool:
        last = self._last_seq
        if last is None or seq > last:
            self._last_seq = seq
            return True
        if last - seq > self.cfg.stale_sequence_window or (bootstrap and seq <= 1 < last):
            # The drone restarted its counter (reboot, or a fresh navdata session): start over.
            self.counters.navdata_resets += 1
            self._last_seq = seq
            return True
        return False

    def _handle_ack_bit(self, ack: bool, now_ns: int) -> None:
        if self._config_phase is ConfigPhase.WAIT_ACK and ack:
            self.counters.configs_acked += 1
            if self._config_queue and self._config_queue[0] == self._config_in_flight:
                self._config_queue.popleft()
            self._config_in_flight = None
            self._config_phase = ConfigPhase.WAIT_CLEAR
        elif self._config_phase is ConfigPhase.WAIT_CLEAR and not ack:
            self._config_phase = ConfigPhase.IDLE
        # Bit 6 high while we are not waiting for an ack (a leftover): clear it.
        self._want_ack_clear = ack and self._config_phase is not ConfigPhase.WAIT_ACK

    def needs_trigger(self, now_ns: int) -> bool:
        """True when the navdata trigger must be (re)sent: never triggered, or silent for navdata_retrigger_s."""
        period = int(self.cfg.navdata_retrigger_s * NS_PER_S)
        with self._lock:
            if self._last_trigger_ns is not None and now_ns - self._last_trigger_ns < period:
                return False
            return self._last_navdata_ns is None or now_ns - self._last_navdata_ns >= period

    def mark_triggered(self, now_ns: int) -> None:
        with self._lock:
            if self._last_trigger_ns is not None:
                self.counters.navdata_retriggers += 1
                # As the SDK: after silence expect a fresh sequence.
                self._last_seq = None
            self._last_trigger_ns = now_ns

    def connected(self, now_ns: int) -> bool:
        with self._lock:
            return self._last_navdata_ns is not None and now_ns - self._last_navdata_ns < NS_PER_S

    # --- commands ------------------------------------------------------------------------------------------
    def set_command(self, cmd: ControlCommand, receipt_ns: int) -> None:
        """Latest control/command (called from a bus callback: only stores it)."""
        with self._lock:
            self._command = cmd
            self._command_receipt_ns = receipt_ns

    def send_latency_ms(self) -> float | None:
        """[ms] Median time from a control/command's publication (its t_pub_ns) to the first AT datagram carrying
        it, over the last SEND_LATENCY_WINDOW commands (None before any)."""
        with self._lock:
            data = sorted(self._send_latency_ns)
        return data[len(data) // 2] / 1e6 if data else None

    def count_rejected_command(self) -> None:
        with self._lock:
            self.counters.commands_rejected += 1

    def _fresh_pcmd(self, now_ns: int) -> tuple[int, float, float, float, float] | None:
        cmd = self._command
        if cmd is None:
            return None
        limit_ns = int(min(self.cfg.command_timeout_ms, float(cmd.ttl_ms)) * NS_PER_MS)
        # A sender whose clock runs ahead cannot make a command look younger than its receipt.
        age = max(now_ns - cmd.t_sample_ns, now_ns - self._command_receipt_ns)
        if age > limit_ns:
            self._command = None  # never repeated once stale
            self.counters.hover_fallbacks += 1
            return None
        return command_to_pcmd(cmd)

    def tick(self, now_ns: int) -> list[bytes]:
        """AT datagrams for one sender tick: handshake, REF, PCMD (or hover), COMWDG, one-shots."""
        with self._lock:
            cmds: list[str] = []
            enc = self._enc
            # Config handshake: one CONFIG in flight at a time, resent when its ack does not come.
            if self._config_phase is ConfigPhase.IDLE and self._config_queue and not self._want_ack_clear:
                key, value = self._config_queue[0]
                if self.cfg.config_ids is not None:
                    cmds.append(enc.config_ids(*self.cfg.config_ids))
                cmds.append(enc.config(key, value))
                self._config_in_flight = (key, value)
                self._config_phase = ConfigPhase.WAIT_ACK
                self._config_sent_ns = now_ns
            elif (
                self._config_phase is ConfigPhase.WAIT_ACK
                and now_ns - self._config_sent_ns > self.cfg.config_ack_timeout_s * NS_PER_S
                and self._config_in_flight is not None
            ):
                if self.cfg.config_ids is not None:
                    cmds.append(enc.config_ids(*self.cfg.config_ids))
                cmds.append(enc.config(*self._config_in_flight))
                self._config_sent_ns = now_ns
                self.counters.config_resends += 1
            if self._want_ack_clear or self._config_phase is ConfigPhase.WAIT_CLEAR:
                cmds.append(enc.ctrl(CtrlMode.ACK, 0))
            emergency = self._select_plan.popleft() if self._select_plan else False
            self._last_select = emergency
            if self._state_known or emergency:
                cmds.append(enc.ref(takeoff=self._takeoff_wanted and not emergency, emergency=emergency))
            pcmd = self._fresh_pcmd(now_ns)
            cmds.append(enc.hover() if pcmd is None else enc.pcmd(*pcmd))
            cmd = self._command
            if cmd is not None and cmd is not self._command_sent:  # a new command's first PCMD
                self._command_sent = cmd
                if cmd.t_pub_ns > 0:
                    self._send_latency_ns.append(now_ns - cmd.t_pub_ns)
            if self._comwdg_due:
                cmds.append(enc.comwdg())
                self._comwdg_due = False
            if self._oneshots:
                cmds.extend(make(enc) for make in self._oneshots)
                self._oneshots.clear()
                self._oneshots_sent_ns = now_ns
            datagrams = pack_datagrams(cmds)
            self.counters.datagrams_sent += len(datagrams)
            return datagrams

    # --- operator requests ---------------------------------------------------------------------------------
    @property
    def snapshot(self) -> DroneSnapshot:
        with self._lock:
            return self._snapshot

    def wait_for(self, predicate: Callable[[DroneSnapshot], bool], timeout_s: float) -> bool:
        """Block until the latest navdata satisfies predicate (checked on every packet) or timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate(self._snapshot):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def set_takeoff(self, wanted: bool) -> None:
        with self._lock:
            self._takeoff_wanted = wanted
            if not wanted:
                self._command = None

    def trigger_emergency(self) -> None:
        """REF with the SELECT bit for `emergency_ticks` ticks (the firmware toggles on the 0→1 edge).

        If the bit is still high from an earlier request, one tick without it comes first, so this request
        makes an edge of its own."""
        with self._lock:
            self._takeoff_wanted = False
            self._command = None
            gap = [False] if (self._last_select or any(self._select_plan)) else []
            self._select_plan = deque(gap + [True] * self.cfg.emergency_ticks)

    def send_ftrim(self) -> None:
        with self._lock:
            self._oneshots.append(lambda enc: enc.ftrim())
            self._oneshots_sent_ns = None

    def send_calib(self) -> None:
        with self._lock:
            self._oneshots.append(lambda enc: enc.calib(0))
            self._oneshots_sent_ns = None

    def answered_since_oneshot(self, snap: DroneSnapshot) -> bool:
        """True once the queued one-shots went out and `snap` comes from a packet received after that."""
        sent = self._oneshots_sent_ns
        return sent is not None and snap.receipt_ns > sent

    @property
    def config_pending(self) -> int:
        with self._lock:
            return len(self._config_queue)
