"""AT command codec: the text commands a client sends to the AR.Drone 2 on UDP 5556 (pure, no sockets).

Role: the link service's command thread turns typed flight commands into AT text with `AtEncoder` and sends
the datagrams `pack_datagrams` returns; the simulator and the tests' fake drone read them back with
`parse_at_datagram`. See the "AT commands" section of `shared/reference/ARDRONE2_PROTOCOL.md`.

Everything here is in the drone's **native** conventions: PCMD roll > 0 bends right, pitch < 0 bends nose
down (moves forward), gaz > 0 climbs, yaw > 0 spins clockwise seen from above, each a fraction in [-1, 1] of
the configured maximum. Converting from the project's conventions (`schemas.control_command`) is the link
service's job, not this module's.

Safety: the encoder never clamps or "fixes" an argument. A PCMD/PCMD_MAG float that is not finite or lies
outside [-1, 1], a string that would break the quoting, or a command that cannot fit in one datagram raises
`AtEncodeError` and does not consume a sequence number.
"""

from __future__ import annotations

import math
import numbers
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Final

from services.link.errors import AtEncodeError, AtParseError

MAX_DATAGRAM_BYTES: Final = 1024
"""Longest AT datagram the drone accepts [bytes]; a longer one is rejected whole."""

REF_BASE: Final = 0x11540000
"""AT*REF base bits 18, 20, 22, 24 and 28 that the SDK always sets (290717696 = land)."""
REF_SELECT_EMERGENCY: Final = 1 << 8
"""AT*REF bit 8 (SELECT): emergency toggle, acted on at a 0 -> 1 edge."""
REF_START_TAKEOFF: Final = 1 << 9
"""AT*REF bit 9 (START): 1 take off / keep flying, 0 land."""

SEQ_FIRST: Final = 1
"""The sequence number of a fresh encoder; the drone treats seq 1 as a counter reset."""
SEQ_MAX: Final = 2**31 - 1
"""Largest sequence number sent; the encoder wraps to SEQ_FIRST after it (the drone then resets too)."""

_INT32_MIN: Final = -(2**31)
_UINT32_END: Final = 2**32


class PcmdFlag(IntFlag):
    """AT*PCMD / AT*PCMD_MAG `flag` bits."""

    HOVER = 0  # no bit set: the firmware ignores the arguments and holds position
    PROGRESSIVE = 1  # bit 0: apply roll/pitch/gaz/yaw
    COMBINED_YAW = 2  # bit 1: combined yaw mode
    ABSOLUTE_CONTROL = 4  # bit 2: absolute (magnetometer) control


_PCMD_FLAG_MASK: Final = int(PcmdFlag.PROGRESSIVE | PcmdFlag.COMBINED_YAW | PcmdFlag.ABSOLUTE_CONTROL)


class CtrlMode(IntEnum):
    """AT*CTRL modes."""

    CFG_GET = 4  # send the configuration dump on TCP 5559
    ACK = 5  # acknowledge a CONFIG: clears state bit 6 (COMMAND ack)
    CUSTOM_CFG_GET = 6  # send the list of custom configurations


def float_to_int32(x: float) -> int:
    """The IEEE-754 float32 bit pattern of `x` read as a signed int32 (0.5 -> 1056964608, -0.8 -> -1085485875).

    Raises AtEncodeError when `x` is not a number or is finite but beyond the float32 range.
    """
    try:
        (value,) = struct.unpack("<i", struct.pack("<f", x))
    except (OverflowError, TypeError, struct.error) as exc:
        raise AtEncodeError(f"{x!r} cannot be encoded as a float32: {exc}") from exc
    return int(value)


def int32_to_float(i: int) -> float:
    """Inverse of `float_to_int32`: the float32 whose bit pattern is `i` (signed or unsigned 32-bit reading)."""
    if not _INT32_MIN <= i < _UINT32_END:
        raise AtParseError(f"{i} is not a 32-bit value")
    (value,) = struct.unpack("<f", struct.pack("<I", i & 0xFFFFFFFF))
    return float(value)


def _check_fraction(name: str, value: float) -> float:
    """A PCMD argument: a real number, finite, in [-1, 1]. Never clamped."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise AtEncodeError(f"{name} must be a float, got {type(value).__name__}")
    f = float(value)
    if not math.isfinite(f):
        raise AtEncodeError(f"{name} must be finite, got {f!r}")
    if not -1.0 <= f <= 1.0:
        raise AtEncodeError(f"{name} must lie in [-1, 1], got {f!r}")
    return f


def _check_int(name: str, value: int, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise AtEncodeError(f"{name} must be an int, got {type(value).__name__}")
    if not low <= value <= high:
        raise AtEncodeError(f"{name} must lie in [{low}, {high}], got {value}")
    return int(value)


def _check_string(name: str, value: str) -> str:
    """A quoted argument: printable ASCII without `"` (no escaping exists in the protocol)."""
    if not isinstance(value, str):
        raise AtEncodeError(f"{name} must be a str, got {type(value).__name__}")
    for ch in value:
        if ch == '"' or not " " <= ch <= "~":
            raise AtEncodeError(f"{name} {value!r} contains {ch!r}: only printable ASCII without '\"' is allowed")
    return value


_CONFIG_IDS_RE: Final = re.compile(r"[0-9a-fA-F]{8}")


class AtEncoder:
    """Builds AT command text with a running sequence number (one encoder per drone connection).

    Each method returns one complete command ending with "\\r" and advances the sequence number; an argument
    error raises `AtEncodeError` and leaves the sequence number untouched. Not thread-safe: owned by the
    link service's command thread.
    """

    def __init__(self) -> None:
        self._seq = SEQ_FIRST

    @property
    def next_seq(self) -> int:
        """The sequence number the next command will carry."""
        return self._seq

    def reset(self) -> None:
        """Start again at seq 1 (the drone resets its counter when it sees seq 1)."""
        self._seq = SEQ_FIRST

    def _emit(self, name: str, args: str = "") -> str:
        text = f"AT*{name}={self._seq}{args}\r"
        if len(text) > MAX_DATAGRAM_BYTES:
            raise AtEncodeError(f"AT*{name} is {len(text)} bytes, more than one datagram ({MAX_DATAGRAM_BYTES})")
        self._seq = SEQ_FIRST if self._seq >= SEQ_MAX else self._seq + 1
        return text

    def ref(self, takeoff: bool, emergency: bool = False) -> str:
        """`AT*REF`: take off / keep flying (`takeoff`) or land, optionally with the emergency SELECT bit."""
        value = REF_BASE
        if takeoff:
            value |= REF_START_TAKEOFF
        if emergency:
            value |= REF_SELECT_EMERGENCY
        return self._emit("REF", f",{value}")

    def pcmd(self, flag: int, roll: float, pitch: float, gaz: float, yaw: float) -> str:
        """`AT*PCMD`: move (flag PROGRESSIVE) with fractions in [-1, 1], native signs (see module docstring)."""
        return self._emit("PCMD", self._pcmd_args(flag, roll=roll, pitch=pitch, gaz=gaz, yaw=yaw))

    def hover(self) -> str:
        """`AT*PCMD=seq,0,0,0,0,0`: flag 0, the firmware holds position with its bottom camera."""
        return self._emit("PCMD", ",0,0,0,0,0")

    def pcmd_mag(
        self, flag: int, roll: float, pitch: float, gaz: float, yaw: float, psi: float, psi_accuracy: float
    ) -> str:
        """`AT*PCMD_MAG`: as `pcmd` plus compass heading `psi` and its accuracy, both in [-1, 1] too."""
        args = self._pcmd_args(flag, roll=roll, pitch=pitch, gaz=gaz, yaw=yaw, psi=psi, psi_accuracy=psi_accuracy)
        return self._emit("PCMD_MAG", args)

    @staticmethod
    def _pcmd_args(flag: int, **fractions: float) -> str:
        flag = _check_int("flag", flag, 0, _PCMD_FLAG_MASK)
        encoded = [float_to_int32(_check_fraction(name, value)) for name, value in fractions.items()]
        return f",{flag}" + "".join(f",{v}" for v in encoded)

    def ftrim(self) -> str:
        """`AT*FTRIM`: flat trim (on the ground only)."""
        return self._emit("FTRIM")

    def calib(self, device: int = 0) -> str:
        """`AT*CALIB`: calibrate `device` (0 = magnetometer; while flying)."""
        return self._emit("CALIB", f",{_check_int('device', device, 0, SEQ_MAX)}")

    def config(self, key: str, value: str) -> str:
        """`AT*CONFIG=seq,"section:key","value"` (all values are strings: "TRUE", "0.21", "700")."""
        _check_string("config key", key)
        section, sep, name = key.partition(":")
        if not (section and sep and name):
            raise AtEncodeError(f"config key {key!r} is not of the form 'section:key'")
        return self._emit("CONFIG", f',"{key}","{_check_string("config value", value)}"')

    def config_ids(self, session: str, profile: str, application: str) -> str:
        """`AT*CONFIG_IDS=seq,"session","profile","application"`, each 8 hex digits."""
        for label, ident in (("session", session), ("profile", profile), ("application", application)):
            if not isinstance(ident, str) or _CONFIG_IDS_RE.fullmatch(ident) is None:
                raise AtEncodeError(f"CONFIG_IDS {label} must be 8 hex digits, got {ident!r}")
        return self._emit("CONFIG_IDS", f',"{session}","{profile}","{application}"')

    def comwdg(self) -> str:
        """`AT*COMWDG`: reset the communication watchdog (state bit 30)."""
        return self._emit("COMWDG")

    def ctrl(self, mode: int, arg: int = 0) -> str:
        """`AT*CTRL=seq,mode,arg` (mode 4 config dump, 5 ack, 6 custom config list; arg is 0)."""
        mode = _check_int("mode", mode, 0, SEQ_MAX)
        return self._emit("CTRL", f",{mode},{_check_int('arg', arg, _INT32_MIN, SEQ_MAX)}")


def pack_datagrams(commands: Sequence[str]) -> list[bytes]:
    """Pack commands, in order, into as few datagrams of at most 1024 bytes as possible; none is split.

    Each command must be ASCII and end with "\\r" (as `AtEncoder` returns them). Raises AtEncodeError for a
    command longer than one datagram, a non-ASCII command, or one without its terminator.
    """
    datagrams: list[bytes] = []
    current = bytearray()
    for command in commands:
        try:
            raw = command.encode("ascii")
        except (UnicodeEncodeError, AttributeError) as exc:
            raise AtEncodeError(f"AT command {command!r} is not ASCII text") from exc
        if not raw.endswith(b"\r"):
            raise AtEncodeError(f"AT command {command!r} does not end with \\r")
        if len(raw) > MAX_DATAGRAM_BYTES:
            raise AtEncodeError(f"AT command of {len(raw)} bytes exceeds one datagram ({MAX_DATAGRAM_BYTES})")
        if len(current) + len(raw) > MAX_DATAGRAM_BYTES:
            datagrams.append(bytes(current))
            current.clear()
        current += raw
    if current:
        datagrams.append(bytes(current))
    return datagrams


@dataclass(frozen=True, slots=True)
class AtCommand:
    """One parsed AT command: `name` without the "AT*" prefix ("REF", "PCMD_MAG"), its sequence number, and
    the remaining arguments (quoted ones as str without the quotes, the others as int)."""

    name: str
    seq: int
    args: tuple[str | int, ...]

    def int_arg(self, index: int) -> int:
        """Argument `index` (0 = first after seq) as an int; AtParseError if absent or a string."""
        if not 0 <= index < len(self.args):
            raise AtParseError(f"AT*{self.name} has no argument {index}")
        value = self.args[index]
        if not isinstance(value, int):
            raise AtParseError(f"AT*{self.name} argument {index} is a string, not an int")
        return value

    def float_arg(self, index: int) -> float:
        """Argument `index` decoded from its float32 bit pattern (PCMD roll, pitch, ...)."""
        return int32_to_float(self.int_arg(index))


@dataclass(frozen=True, slots=True)
class AtParseResult:
    """The commands of one datagram in order, and how many malformed segments were skipped."""

    commands: tuple[AtCommand, ...]
    malformed: int


_SEGMENT_SPLIT_RE: Final = re.compile(rb"[\r\n\x00]")
_HEAD_RE: Final = re.compile(r"AT\*([A-Z][A-Z0-9_]*)=([0-9]{1,10})")
_ARG_RE: Final = re.compile(r',(?:"([^"]*)"|(-?[0-9]{1,10}))?(?=,|\Z)')


def _parse_command(segment: str) -> AtCommand | None:
    head = _HEAD_RE.match(segment)
    if head is None:
        return None
    name, seq_text = head.groups()
    seq = int(seq_text)
    if seq >= _UINT32_END:
        return None
    args: list[str | int] = []
    pos = head.end()
    while pos < len(segment):
        arg = _ARG_RE.match(segment, pos)
        if arg is None:
            return None
        quoted, number = arg.groups()
        pos = arg.end()
        if quoted is not None:
            args.append(quoted)
        elif number is not None:
            value = int(number)
            if not _INT32_MIN <= value < _UINT32_END:
                return None
            args.append(value)
        elif pos != len(segment):  # an empty argument is tolerated only as a trailing comma ("AT*FTRIM=5,")
            return None
    return AtCommand(name=name, seq=seq, args=tuple(args))


def parse_at_datagram(data: bytes) -> AtParseResult:
    """Parse one AT datagram as the drone does: commands separated by "\\r", "\\n" or NUL bytes.

    A malformed command (not `AT*NAME=<seq>[,arg]*`, non-ASCII, a 32-bit overflow) is skipped and counted;
    the others are kept. Raises AtParseError only for a datagram over 1024 bytes, which the drone rejects.
    Integers accept the signed and the unsigned 32-bit range; names are upper case; no spaces are allowed.
    """
    raw = bytes(data)
    if len(raw) > MAX_DATAGRAM_BYTES:
        raise AtParseError(f"AT datagram of {len(raw)} bytes exceeds {MAX_DATAGRAM_BYTES}: rejected whole")
    commands: list[AtCommand] = []
    malformed = 0
    for segment in _SEGMENT_SPLIT_RE.split(raw):
        if not segment:
            continue
        if not segment.isascii():
            malformed += 1
            continue
        command = _parse_command(segment.decode("ascii"))
        if command is None:
            malformed += 1
        else:
            commands.append(command)
    return AtParseResult(commands=tuple(commands), malformed=malformed)
