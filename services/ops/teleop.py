"""`dronestab teleop`: keyboard flying in a terminal, commands at 30 Hz, hover the instant no key is held.

Keys: W/S or ↑/↓ pitch forward/back, A/D or ←/→ roll left/right, R/F climb/descend, Q/E yaw left/right,
T take off, L land, H hold here, K keyframe, I the paper's init procedure (keyframe, 10 cm right, keyframe —
served by control as ops/init), SPACE emergency, X or Ctrl-C quit (the link then falls back to hover).

A terminal reports key presses, never releases: a held key repeats (after the auto-repeat delay, ~0.25–0.6 s,
then ~30 per second). So a press drives its axis for `first_hold_s` (covering the repeat delay) and every repeat
for `repeat_hold_s` more; when nothing refreshes an axis it drops to zero, and with every axis at zero the
command is the firmware's hover (PCMD flag 0). Operator requests run on a worker thread so the 30 Hz loop never
waits. `TeleopState` is the bus-free core (tested with scripted keys); `run_teleop` wires it to curses and the bus.
"""

from __future__ import annotations

import curses
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from schemas import ControlCommand, Navdata, OpsReply, OpsRequest, now_ns

RATE_HZ = 30.0  # [Hz] command rate


@dataclass(frozen=True)
class TeleopConfig:
    """Tunables (units in the names)."""

    tilt_fraction: float = 0.3  # [-] 0-1: roll/pitch command while a key is held (of euler_angle_max)
    vz_fraction: float = 0.5  # [-] 0-1: climb/descend command (of control_vz_max)
    yaw_fraction: float = 0.5  # [-] 0-1: yaw command (of control_yaw)
    first_hold_s: float = 0.6  # [s] a first press drives its axis this long (the terminal's repeat delay)
    repeat_hold_s: float = 0.12  # [s] each auto-repeat extends it by this much

    def __post_init__(self) -> None:
        for name in ("tilt_fraction", "vz_fraction", "yaw_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"teleop.{name} = {getattr(self, name)} must be in [0, 1]")
        if not (0.05 <= self.repeat_hold_s <= self.first_hold_s <= 2.0):
            raise ValueError("teleop: need 0.05 <= repeat_hold_s <= first_hold_s <= 2 s")


# key -> (axis, sign); axes: pitch (+ forward = nose down), roll (+ right), vz (+ up), yaw (+ counter-clockwise)
AXIS_KEYS: dict[int, tuple[str, float]] = {
    ord("w"): ("pitch", 1.0), curses.KEY_UP: ("pitch", 1.0),
    ord("s"): ("pitch", -1.0), curses.KEY_DOWN: ("pitch", -1.0),
    ord("d"): ("roll", 1.0), curses.KEY_RIGHT: ("roll", 1.0),
    ord("a"): ("roll", -1.0), curses.KEY_LEFT: ("roll", -1.0),
    ord("r"): ("vz", 1.0), ord("f"): ("vz", -1.0),
    ord("q"): ("yaw_rate", 1.0), ord("e"): ("yaw_rate", -1.0),
}  # fmt: skip
VERB_KEYS: dict[int, str] = {
    ord("t"): "takeoff", ord("l"): "land", ord("h"): "hold", ord("k"): "keyframe", ord("i"): "init",
    ord(" "): "emergency",
}  # fmt: skip
QUIT_KEYS = {ord("x"), 3}


@dataclass
class TeleopState:
    """Keys in, one ControlCommand per tick out. Pure: time is passed in."""

    config: TeleopConfig = field(default_factory=TeleopConfig)
    _until: dict[str, float] = field(default_factory=dict)
    _sign: dict[str, float] = field(default_factory=dict)
    _last_key: tuple[int, float] | None = None
    sequence: int = 0

    def press(self, key: int, now: float) -> str | None:
        """Handle one key; return an ops verb to request, 'quit', or None."""
        if key in QUIT_KEYS:
            return "quit"
        if key in VERB_KEYS:
            return VERB_KEYS[key]
        if key in AXIS_KEYS:
            axis, sign = AXIS_KEYS[key]
            repeat = self._last_key is not None and self._last_key[0] == key and self._sign.get(axis) == sign
            hold = (
                self.config.repeat_hold_s if repeat and now < self._until.get(axis, 0.0) else self.config.first_hold_s
            )
            self._until[axis] = now + hold
            self._sign[axis] = sign
            self._last_key = (key, now)
        return None

    def stop_all(self) -> None:
        self._until.clear()

    def command(self, now: float) -> ControlCommand:
        c = self.config
        scale = {"pitch": c.tilt_fraction, "roll": c.tilt_fraction, "vz": c.vz_fraction, "yaw_rate": c.yaw_fraction}
        values = {axis: (self._sign[axis] * scale[axis] if now < t else 0.0) for axis, t in self._until.items()}
        self.sequence += 1
        moving = any(v != 0.0 for v in values.values())
        return ControlCommand(
            t_sample_ns=now_ns(),
            hover=not moving,
            roll=values.get("roll", 0.0),
            pitch=values.get("pitch", 0.0),
            yaw_rate=values.get("yaw_rate", 0.0),
            vz=values.get("vz", 0.0),
            ttl_ms=150,
            source="teleop",
            sequence=self.sequence,
        )


class _Requests:
    """Operator requests on one worker thread; the latest reply is shown on screen."""

    def __init__(self, bus: object) -> None:
        self.bus = bus
        self.last = "ready"
        self._busy = threading.Lock()

    def send(self, verb: str) -> None:
        if verb == "emergency":  # never queued behind another request
            threading.Thread(target=self._run, args=(verb,), daemon=True).start()
            return
        if not self._busy.acquire(blocking=False):
            self.last = f"{verb}: ignored, a request is still running"
            return

        def run() -> None:
            try:
                self._run(verb)
            finally:
                self._busy.release()

        threading.Thread(target=run, daemon=True).start()

    def _run(self, verb: str) -> None:
        self.last = f"{verb}: ..."
        req = OpsRequest(verb=verb, timeout_s=10.0, requester="teleop")  # type: ignore[arg-type]
        reply: OpsReply = self.bus.request(verb, req, timeout_s=11.0)  # type: ignore[attr-defined]
        self.last = f"{verb}: {'ok' if reply.ok else 'FAILED'}: {reply.message}"


def run_teleop(
    bus: object,
    read_key: Callable[[], int],
    draw: Callable[[list[str]], None],
    config: TeleopConfig | None = None,
    stop: threading.Event | None = None,
) -> int:
    """The 30 Hz loop: read every pending key (read_key returns -1 when none), publish one command, draw."""
    from dronestab.bus import Bus

    assert isinstance(bus, Bus)
    state = TeleopState(config or TeleopConfig())
    pub = bus.publisher("control/command", ControlCommand)
    nav = bus.subscribe_latest("link/navdata", Navdata)
    requests = _Requests(bus)
    stop = stop or threading.Event()
    period = 1.0 / RATE_HZ
    next_t = time.monotonic()
    while not stop.is_set():
        now = time.monotonic()
        while (key := read_key()) != -1:
            action = state.press(key, now)
            if action == "quit":
                pub.put(ControlCommand(t_sample_ns=now_ns(), hover=True, source="teleop"))
                return 0
            if action is not None:
                if action == "emergency":
                    state.stop_all()
                requests.send(action)
        cmd = state.command(now)
        pub.put(cmd)
        n = nav.get()
        lines = [
            "dronestab teleop — W/S A/D (arrows) tilt, R/F up/down, Q/E yaw, T take off, L land, H hold, "
            "I init, K keyframe, SPACE emergency, X quit",
            "",
            "drone   : no navdata" if n is None else
            f"drone   : {n.ctrl_state_name}, battery {n.battery_pct:.0f} %, altitude {n.altitude:.2f} m"
            + ("  [EMERGENCY]" if n.emergency else ""),
            "command : HOVER (firmware)" if cmd.hover else
            f"command : roll {cmd.roll:+.2f} pitch {cmd.pitch:+.2f} yaw {cmd.yaw_rate:+.2f} vz {cmd.vz:+.2f}",
            f"request : {requests.last}",
        ]  # fmt: skip
        draw(lines)
        next_t += period
        stop.wait(max(0.0, next_t - time.monotonic()))
    return 0


def run_in_terminal(bus: object, config: TeleopConfig | None = None) -> int:
    """curses front end for run_teleop."""

    def main(screen: curses.window) -> int:
        screen.nodelay(True)
        screen.keypad(True)
        curses.curs_set(0)

        def draw(lines: list[str]) -> None:
            screen.erase()
            height, width = screen.getmaxyx()
            for i, line in enumerate(lines[: height - 1]):
                screen.addnstr(i, 0, line, width - 1)
            screen.refresh()

        return run_teleop(bus, screen.getch, draw, config)

    return int(curses.wrapper(main))
