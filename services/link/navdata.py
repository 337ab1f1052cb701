"""Navdata codec: the telemetry packets the AR.Drone 2 sends on UDP 5554 (pure, no sockets, no I/O).

Role: the link service's navdata thread calls `parse_packet` on every datagram; `dronestab link inspect` reads
capture files with `parse_packet_prefix` and prints `describe`; the simulator writes packets with the option
dataclasses' `pack`, `build_packet` and `build_bootstrap_packet`. See the "Navdata" sections of
`shared/reference/ARDRONE2_PROTOCOL.md` (layouts of ARDroneLib SDK 2.0.1, little-endian, packed).

Values stay in the drone's **native units and frames** (milli-degrees, millimetres, mm/s, body frame x forward,
y right, z down); only `describe` converts to SI for humans, and says so in its key names. The conversion into
the project's frames belongs to the link service.

Robustness contract: for any input bytes the parsers return a packet or raise a `NavdataError` subclass, nothing
else. Unknown tags and options whose size differs from the SDK 2.0.1 struct are kept as `RawOption` (the latter
counted in `skipped`), never an error: firmware versions differ (tag 27 is a 12-byte struct in SDK 2.0.1 but a
216/480-byte GPS block on firmware 2.4.x). Every option dataclass round-trips byte for byte (`pack(unpack(b))
== b`, NaN payloads included).
"""

from __future__ import annotations

import dataclasses
import math
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any, ClassVar, Final, Self, TypeAlias, TypeVar, cast

from services.link.errors import (
    NavdataChecksumError,
    NavdataError,
    NavdataMagicError,
    NavdataTruncatedError,
)

NAVDATA_MAGIC: Final = 0x55667788
HEADER_SIZE: Final = 16
"""uint32 magic | uint32 ardrone_state | uint32 sequence | int32 vision_defined [bytes]."""
OPTION_HEADER_SIZE: Final = 4
"""uint16 tag | uint16 size; `size` counts these 4 bytes too [bytes]."""
CHECKSUM_OPTION_SIZE: Final = 8
BOOTSTRAP_PACKET_SIZE: Final = HEADER_SIZE + CHECKSUM_OPTION_SIZE
MAX_PACKET_BYTES: Final = 4096
"""Largest navdata datagram the drone sends [bytes] (receive-buffer size for the link service)."""

_HEADER: Final = struct.Struct("<IIIi")
_OPTION_HEADER: Final = struct.Struct("<HH")
_U32: Final = struct.Struct("<I")


class ArdroneState(IntFlag):
    """`ardrone_state` bits (SDK `def_ardrone_state_mask_t`)."""

    FLY = 1 << 0  # flying
    VIDEO = 1 << 1  # video enabled
    VISION = 1 << 2  # vision enabled
    CONTROL = 1 << 3  # 0 euler-angle control, 1 angular-speed control
    ALTITUDE = 1 << 4  # altitude control active
    USER_FEEDBACK_START = 1 << 5  # start button state
    COMMAND_ACK = 1 << 6  # command (CONFIG) ack, SDK ARDRONE_COMMAND_MASK; cleared by AT*CTRL=seq,5,0
    CAMERA = 1 << 7  # camera ready
    TRAVELLING = 1 << 8  # travelling mask
    USB = 1 << 9  # USB key ready
    NAVDATA_DEMO = 1 << 10  # 1 demo navdata only, 0 all options
    NAVDATA_BOOTSTRAP = 1 << 11  # navdata options not yet configured (bootstrap packets)
    MOTORS = 1 << 12  # motors problem
    COM_LOST = 1 << 13  # communication lost
    SOFTWARE_FAULT = 1 << 14  # software fault detected
    VBAT_LOW = 1 << 15  # battery too low
    USER_EL = 1 << 16  # user emergency landing
    TIMER_ELAPSED = 1 << 17  # timer elapsed
    MAGNETO_NEEDS_CALIB = 1 << 18  # magnetometer needs calibration
    ANGLES_OUT_OF_RANGE = 1 << 19  # angles out of range
    WIND = 1 << 20  # too much wind
    ULTRASOUND = 1 << 21  # ultrasound sensor deaf
    CUTOUT = 1 << 22  # cutout system detected
    PIC_VERSION = 1 << 23  # PIC version number OK
    ATCODEC_THREAD_ON = 1 << 24
    NAVDATA_THREAD_ON = 1 << 25
    VIDEO_THREAD_ON = 1 << 26
    ACQ_THREAD_ON = 1 << 27
    CTRL_WATCHDOG = 1 << 28  # control loop delayed (> 5 ms)
    ADC_WATCHDOG = 1 << 29  # uart2 (navboard) delayed
    COM_WATCHDOG = 1 << 30  # communication watchdog: client should send AT*COMWDG
    EMERGENCY = 1 << 31  # emergency landing


RUNNING_STATE: Final = (
    ArdroneState.ALTITUDE
    | ArdroneState.PIC_VERSION
    | ArdroneState.ATCODEC_THREAD_ON
    | ArdroneState.NAVDATA_THREAD_ON
    | ArdroneState.VIDEO_THREAD_ON
    | ArdroneState.ACQ_THREAD_ON
)
"""The bits a running AR.Drone 2 always reports. With NAVDATA_DEMO | NAVDATA_BOOTSTRAP | COM_WATCHDOG this is the
real bootstrap word 0x4F800C10; full mode, landed, with COMMAND_ACK | CAMERA | COM_WATCHDOG the real 0x4F8000D0."""


class CtrlStateMajor(IntEnum):
    """Major control state: `Demo.ctrl_state >> 16`."""

    DEFAULT = 0  # seen in emergency
    INIT = 1
    LANDED = 2
    FLYING = 3
    HOVERING = 4
    TEST = 5
    TRANS_TAKEOFF = 6
    TRANS_GOTOFIX = 7
    TRANS_LANDING = 8
    TRANS_LOOPING = 9


_CTRL_MINOR_NAMES: Final[dict[int, dict[int, str]]] = {
    CtrlStateMajor.FLYING: {6: "NO_VISION"},
    CtrlStateMajor.HOVERING: {
        8: "LOST_COM",
        9: "LOST_COM_LOST_ALT",
        10: "LOST_COM_LOST_ALT_TOO_LONG",
        11: "LOST_COM_ALT_OK",
        12: "MAGNETO_CALIB",
    },
    CtrlStateMajor.TRANS_LANDING: {0: "CLOSED_LOOP", 1: "OPEN_LOOP", 2: "OPEN_LOOP_FAST"},
}


def ctrl_state_names(ctrl_state: int) -> tuple[str, str]:
    """(major, minor) names of a `Demo.ctrl_state` word, e.g. 0x00020000 -> ("LANDED", "MINOR_0").

    Minor names are those the spec lists (HOVERING, FLYING, TRANS_LANDING); others read "MINOR_<n>", and an
    unknown major "MAJOR_<n>".
    """
    word = ctrl_state & 0xFFFFFFFF
    major, minor = word >> 16, word & 0xFFFF
    try:
        major_name = CtrlStateMajor(major).name
    except ValueError:
        major_name = f"MAJOR_{major}"
    minor_name = _CTRL_MINOR_NAMES.get(major, {}).get(minor, f"MINOR_{minor}")
    return major_name, minor_name


class OptionTag(IntEnum):
    """Navdata option tags (SDK `navdata_tag_t`)."""

    DEMO = 0
    TIME = 1
    RAW_MEASURES = 2
    PHYS_MEASURES = 3
    GYROS_OFFSETS = 4
    EULER_ANGLES = 5
    REFERENCES = 6
    TRIMS = 7
    RC_REFERENCES = 8
    PWM = 9
    ALTITUDE = 10
    VISION_RAW = 11
    VISION_OF = 12
    VISION = 13
    VISION_PERF = 14
    TRACKERS_SEND = 15
    VISION_DETECT = 16
    WATCHDOG = 17
    ADC_DATA_FRAME = 18
    VIDEO_STREAM = 19
    GAMES = 20
    PRESSURE_RAW = 21
    MAGNETO = 22
    WIND_SPEED = 23
    KALMAN_PRESSURE = 24
    HDVIDEO_STREAM = 25
    WIFI = 26
    ZIMMU_3000 = 27
    CHECKSUM = 0xFFFF


_KNOWN_TAGS: Final = frozenset(int(t) for t in OptionTag)

SDK201_OPTION_SIZES: Final[dict[int, int]] = {
    OptionTag.DEMO: 148,
    OptionTag.TIME: 8,
    OptionTag.RAW_MEASURES: 52,
    OptionTag.PHYS_MEASURES: 46,
    OptionTag.GYROS_OFFSETS: 16,
    OptionTag.EULER_ANGLES: 12,
    OptionTag.REFERENCES: 88,
    OptionTag.TRIMS: 16,
    OptionTag.RC_REFERENCES: 24,
    OptionTag.PWM: 76,
    OptionTag.ALTITUDE: 56,
    OptionTag.VISION_RAW: 16,
    OptionTag.VISION_OF: 44,
    OptionTag.VISION: 92,
    OptionTag.VISION_PERF: 108,
    OptionTag.TRACKERS_SEND: 364,
    OptionTag.VISION_DETECT: 328,
    OptionTag.WATCHDOG: 8,
    OptionTag.ADC_DATA_FRAME: 40,
    OptionTag.VIDEO_STREAM: 65,
    OptionTag.GAMES: 12,
    OptionTag.PRESSURE_RAW: 18,
    OptionTag.MAGNETO: 75,
    OptionTag.WIND_SPEED: 56,
    OptionTag.KALMAN_PRESSURE: 72,
    OptionTag.HDVIDEO_STREAM: 32,
    OptionTag.WIFI: 8,
    OptionTag.ZIMMU_3000: 12,
    OptionTag.CHECKSUM: CHECKSUM_OPTION_SIZE,
}
"""Size of every option struct in ARDroneLib SDK 2.0.1, including the 4-byte tag+size header [bytes].
A full-mode packet is 16 + the sum of these = 1916 bytes; a default demo packet 16 + 148 + 328 + 8 = 500."""


# --- float32 with exact bit round trip ------------------------------------------------------------------------
# struct's "f" format converts through C float <-> double casts, which quiet signalling NaNs and so would break
# pack(unpack(b)) == b on corrupted or exotic packets. NaNs are moved between float32 and float64 by hand.

_F32_EXP: Final = 0x7F800000
_F32_FRAC: Final = 0x007FFFFF
_F32_QUIET: Final = 0x00400000
_F64_NAN_EXP: Final = 0x7FF << 52
_F32_TO_F64_SHIFT: Final = 29  # 52 - 23 fraction bits


def _f32_from_bits(bits: int) -> float:
    if bits & _F32_EXP == _F32_EXP and bits & _F32_FRAC:
        bits64 = ((bits >> 31) << 63) | _F64_NAN_EXP | ((bits & _F32_FRAC) << _F32_TO_F64_SHIFT)
        (nan,) = struct.unpack("<d", struct.pack("<Q", bits64))
        return float(nan)
    (value,) = struct.unpack("<f", _U32.pack(bits))
    return float(value)


def _f32_to_bits(x: float) -> int:
    if math.isnan(x):
        (bits64,) = struct.unpack("<Q", struct.pack("<d", x))
        frac = (int(bits64) >> _F32_TO_F64_SHIFT) & _F32_FRAC
        return ((int(bits64) >> 63) << 31) | _F32_EXP | (frac or _F32_QUIET)
    (bits,) = _U32.unpack(struct.pack("<f", x))
    return int(bits)


# --- option dataclasses ---------------------------------------------------------------------------------------

_CODE_RE: Final = re.compile(r"([0-9]*)([bBhHiIfs])")


def _check_option_header(data: bytes, tag: int, size: int) -> None:
    if len(data) != size:
        raise NavdataError(f"option tag {tag} needs {size} bytes, got {len(data)}")
    got_tag, got_size = _OPTION_HEADER.unpack_from(data, 0)
    if got_tag != tag or got_size != size:
        raise NavdataError(f"option header (tag {got_tag}, size {got_size}) is not (tag {tag}, size {size})")


class _StructOption:
    """Base of the decoded options: a fixed SDK 2.0.1 layout declared as (field, struct code) pairs in `_LAYOUT`
    ("f" float32, "3f" float32[3], "I" uint32, "104s" bytes kept raw, ...), in wire order after the header."""

    TAG: ClassVar[int]
    SIZE: ClassVar[int]
    _LAYOUT: ClassVar[tuple[tuple[str, str], ...]]
    _FIELDS: ClassVar[tuple[tuple[str, int, str], ...]]  # (name, count, kind)
    _STRUCT: ClassVar[struct.Struct]  # floats read as uint32 bit patterns

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        parsed: list[tuple[str, int, str]] = []
        fmt = "<HH"
        for name, code in cls._LAYOUT:
            match = _CODE_RE.fullmatch(code)
            if match is None:
                raise TypeError(f"{cls.__name__}.{name}: bad struct code {code!r}")
            count = int(match.group(1) or "1")
            kind = match.group(2)
            parsed.append((name, count, kind))
            fmt += f"{count}{'I' if kind == 'f' else kind}"
        cls._FIELDS = tuple(parsed)
        cls._STRUCT = struct.Struct(fmt)
        cls.SIZE = cls._STRUCT.size

    @classmethod
    def unpack(cls, payload_with_header: bytes) -> Self:
        """Decode one whole option (tag + size + payload); NavdataError if tag or size do not match."""
        data = bytes(payload_with_header)
        _check_option_header(data, cls.TAG, cls.SIZE)
        raw = cls._STRUCT.unpack(data)[2:]
        values: list[Any] = []
        pos = 0
        for _name, count, kind in cls._FIELDS:
            if kind == "s":
                values.append(raw[pos])
                pos += 1
                continue
            items = raw[pos : pos + count]
            pos += count
            if kind == "f":
                items = tuple(_f32_from_bits(b) for b in items)
            values.append(items[0] if count == 1 else tuple(items))
        return cls(*values)

    def pack(self) -> bytes:
        """The whole option, tag + size + payload, exactly as on the wire. NavdataError for unpackable values."""
        flat: list[Any] = [self.TAG, self.SIZE]
        try:
            for name, count, kind in self._FIELDS:
                value = getattr(self, name)
                if kind == "s":
                    if len(value) != count:
                        raise NavdataError(f"{type(self).__name__}.{name} must be {count} bytes, got {len(value)}")
                    flat.append(bytes(value))
                    continue
                items = (value,) if count == 1 else tuple(value)
                if len(items) != count:
                    raise NavdataError(f"{type(self).__name__}.{name} must have {count} items, got {len(items)}")
                if kind == "f":
                    flat.extend(_f32_to_bits(float(v)) for v in items)
                else:
                    flat.extend(items)
            return self._STRUCT.pack(*flat)
        except (struct.error, OverflowError, TypeError, ValueError) as exc:
            raise NavdataError(f"cannot pack {type(self).__name__}: {exc}") from exc


@dataclass(frozen=True)
class Demo(_StructOption):
    """Tag 0 (148 B): the main flight telemetry, native units."""

    TAG: ClassVar[int] = OptionTag.DEMO
    _LAYOUT: ClassVar[tuple[tuple[str, str], ...]] = (
        ("ctrl_state", "I"),
        ("vbat_flying_percentage", "I"),
        ("theta", "f"),
        ("phi", "f"),
        ("psi", "f"),
        ("altitude", "i"),
        ("vx", "f"),
        ("vy", "f"),
        ("vz", "f"),
        ("num_frames", "I"),
        ("detection_raw", "104s"),
    )

    ctrl_state: int  # major << 16 | minor, see ctrl_state_names()
    vbat_flying_percentage: int  # [%] battery 0-100 (the SDK comment saying mV is wrong)
    theta: float  # [milli-degrees] pitch, > 0 nose up
    phi: float  # [milli-degrees] roll, > 0 right side down
    psi: float  # [milli-degrees] yaw in [-180000, 180000], > 0 clockwise from above; no fixed zero
    altitude: int  # [mm] above ground (the SDK comment saying cm is wrong); 0 while landed
    vx: float  # [mm/s] body frame, x forward (optical flow + IMU)
    vy: float  # [mm/s] body frame, y right
    vz: float  # [mm/s] body frame, z down; mostly 0 on the AR.Drone 2
    num_frames: int  # unused by the firmware
    detection_raw: bytes  # offsets 44-148: deprecated detection-camera matrices etc., kept verbatim

    @property
    def ctrl_state_major(self) -> int:
        return self.ctrl_state >> 16

    @property
    def ctrl_state_minor(self) -> int:
        return self.ctrl_state & 0xFFFF


_TIME_US_BITS: Final = 21


@dataclass(frozen=True)
class Time(_StructOption):
    """Tag 1 (8 B): drone clock, top 11 bits seconds, low 21 bits microseconds."""

    TAG: ClassVar[int] = OptionTag.TIME
    _LAYOUT: ClassVar[tuple[tuple[str, str], ...]] = (("raw", "I"),)

    raw: int  # uint32 as sent

    @property
    def seconds(self) -> int:
        """[s] whole seconds (wraps every 2048 s)."""
        return self.raw >> _TIME_US_BITS

    @property
    def microseconds(self) -> int:
        """[us] fraction of the second."""
        return self.raw & ((1 << _TIME_US_BITS) - 1)

    @property
    def total_s(self) -> float:
        """[s] seconds + microseconds."""
        return self.seconds + self.microseconds * 1e-6

    @classmethod
    def from_parts(cls, seconds: int, microseconds: int) -> Self:
        """Build from [s] (0..2047) and [us] (0..999999); NavdataError outside those ranges."""
        if not (0 <= seconds < 1 << 11 and 0 <= microseconds < 1_000_000):
            raise NavdataError(f"time {seconds} s {microseconds} us out of range")
        return cls(raw=(seconds << _TIME_US_BITS) | microseconds)


@dataclass(frozen=True)
class RawMeasures(_StructOption):
    """Tag 2 (52 B): raw sensor counts (field names as in the SDK)."""

    TAG: ClassVar[int] = OptionTag.RAW_MEASURES
    _LAYOUT: ClassVar[tuple[tuple[str, str], ...]] = (
        ("raw_accs", "3H"),
        ("raw_gyros", "3h"),
        ("raw_gyros_110", "2h"),
        ("vbat_raw", "I"),
        ("us_debut_echo", "H"),
        ("us_fin_echo", "H"),
        ("us_association_echo", "H"),
        ("us_distance_echo", "H"),
        ("us_courbe_temps", "H"),
        ("us_courbe_valeur", "H"),
        ("us_courbe_ref", "H"),
        ("flag_echo_ini", "H"),
        ("nb_echo", "H"),
        ("sum_echo", "I"),
        ("alt_temp_raw", "i"),
        ("gradient", "h"),
    )

    raw_accs: tuple[int, int, int]  # [ADC counts] filtered accelerometers x, y, z (offset 4)
    raw_gyros: tuple[int, int, int]  # [ADC counts] filtered gyrometers x, y, z (offset 10)
    raw_gyros_110: tuple[int, int]  # [ADC counts] x/y gyrometers, 110 deg/s range (offset 16)
    vbat_raw: int  # [mV] battery voltage (offset 20)
    us_debut_echo: int  # ultrasound fields, offsets 24-45 (undocumented counts)
    us_fin_echo: int
    us_association_echo: int
    us_distance_echo: int
    us_courbe_temps: int
    us_courbe_valeur: int
    us_courbe_ref: int
    flag_echo_ini: int
    nb_echo: int
    sum_echo: int
    alt_temp_raw: int  # [mm] raw ultrasound altitude (offset 46)
    gradient: int  # (offset 50)


@dataclass(frozen=True)
class PhysMeasures(_StructOption):
    """Tag 3 (46 B): calibrated IMU measurements."""

    TAG: ClassVar[int] = OptionTag.PHYS_MEASURES
    _LAYOUT: ClassVar[tuple[tuple[str, str], ...]] = (
        ("accs_temp", "f"),
        ("gyro_temp", "H"),
        ("phys_accs", "3f"),
        ("phys_gyros", "3f"),
        ("alim3v3", "I"),
        ("vref_epson", "I"),
        ("vref_idg", "I"),
    )

    accs_temp: float  # accelerometer temperature (unit not documented)
    gyro_temp: int  # gyrometer temperature (unit not documented)
    phys_accs: tuple[float, float, float]  # [mg] accelerations, body x, y, z
    phys_gyros: tuple[float, float, float]  # [deg/s] angular rates, body x, y, z
    alim3v3: int  # [LSB] 3.3 V supply
    vref_epson: int  # [LSB] Epson gyro reference voltage
    vref_idg: int  # [LSB] IDG gyro reference voltage


@dataclass(frozen=True)
class EulerAngles(_StructOption):
    """Tag 5 (12 B): Euler angles from the accelerometers (the SDK does not state the unit; values look like
    milli-degrees, as in the demo option)."""

    TAG: ClassVar[int] = OptionTag.EULER_ANGLES
    _LAYOUT: ClassVar[tuple[tuple[str, str], ...]] = (("theta_a", "f"), ("phi_a", "f"))

    theta_a: float  # pitch from accelerometers
    phi_a: float  # roll from accelerometers


@dataclass(frozen=True)
class Altitude(_StructOption):
    """Tag 10 (56 B): altitude estimator; the observer/estimator fields after offset 20 are kept raw."""

    TAG: ClassVar[int] = OptionTag.ALTITUDE
    _LAYOUT: ClassVar[tuple[tuple[str, str], ...]] = (
        ("altitude_vision", "i"),
        ("altitude_vz", "f"),
        ("altitude_ref", "i"),
        ("altitude_raw", "i"),
        ("rest_raw", "36s"),
    )

    altitude_vision: int  # [mm]
    altitude_vz: float  # [mm/s] (native sign)
    altitude_ref: int  # [mm]
    altitude_raw: int  # [mm]
    rest_raw: bytes  # offsets 20-56 (obs_accZ, obs_alt, obs_x, obs_state, est_vb, est_state), verbatim


@dataclass(frozen=True)
class PressureRaw(_StructOption):
    """Tag 21 (18 B): barometer."""

    TAG: ClassVar[int] = OptionTag.PRESSURE_RAW
    _LAYOUT: ClassVar[tuple[tuple[str, str], ...]] = (
        ("up", "i"),
        ("ut", "h"),
        ("temperature", "i"),
        ("pressure", "i"),
    )

    up: int  # raw pressure counts
    ut: int  # raw temperature counts
    temperature: int  # temperature_meas (SDK unit not documented; looks like 0.1 deg C)
    pressure: int  # [Pa] pression_meas


@dataclass(frozen=True)
class Magneto(_StructOption):
    """Tag 22 (75 B): magnetometer and heading."""

    TAG: ClassVar[int] = OptionTag.MAGNETO
    _LAYOUT: ClassVar[tuple[tuple[str, str], ...]] = (
        ("mx", "h"),
        ("my", "h"),
        ("mz", "h"),
        ("magneto_raw", "3f"),
        ("magneto_rectified", "3f"),
        ("magneto_offset", "3f"),
        ("heading_unwrapped", "f"),
        ("heading_gyro_unwrapped", "f"),
        ("heading_fusion_unwrapped", "f"),
        ("magneto_calibration_ok", "B"),
        ("magneto_state", "I"),
        ("magneto_radius", "f"),
        ("error_mean", "f"),
        ("error_var", "f"),
    )

    mx: int  # raw counts, body x (offset 4)
    my: int  # raw counts, body y (offset 6)
    mz: int  # raw counts, body z (offset 8)
    magneto_raw: tuple[float, float, float]  # [mG] body frame (offset 10)
    magneto_rectified: tuple[float, float, float]  # [mG] (offset 22)
    magneto_offset: tuple[float, float, float]  # [mG] (offset 34)
    heading_unwrapped: float  # [deg] (offset 46)
    heading_gyro_unwrapped: float  # [deg] (offset 50)
    heading_fusion_unwrapped: float  # [deg] (offset 54)
    magneto_calibration_ok: int  # char, 0/1 (offset 58)
    magneto_state: int  # (offset 59)
    magneto_radius: float  # (offset 63)
    error_mean: float  # (offset 67)
    error_var: float  # (offset 71)


@dataclass(frozen=True)
class WindSpeed(_StructOption):
    """Tag 23 (56 B): wind estimator; compensation/state/debug fields after offset 12 kept raw."""

    TAG: ClassVar[int] = OptionTag.WIND_SPEED
    _LAYOUT: ClassVar[tuple[tuple[str, str], ...]] = (
        ("wind_speed", "f"),
        ("wind_angle", "f"),
        ("rest_raw", "44s"),
    )

    wind_speed: float  # [m/s]
    wind_angle: float  # (SDK unit not documented)
    rest_raw: bytes  # offsets 12-56, verbatim


@dataclass(frozen=True)
class Wifi(_StructOption):
    """Tag 26 (8 B): WiFi link quality."""

    TAG: ClassVar[int] = OptionTag.WIFI
    _LAYOUT: ClassVar[tuple[tuple[str, str], ...]] = (("link_quality", "I"),)

    link_quality: int  # uint32 as sent


@dataclass(frozen=True)
class Checksum(_StructOption):
    """Tag 0xFFFF (8 B): unsigned 32-bit sum of every byte before this option. Always the last option."""

    TAG: ClassVar[int] = OptionTag.CHECKSUM
    _LAYOUT: ClassVar[tuple[tuple[str, str], ...]] = (("value", "I"),)

    value: int


@dataclass(frozen=True)
class RawOption:
    """An option kept undecoded: a tag without a dataclass here, an unknown tag, or a size that differs from
    the SDK 2.0.1 struct. `data` is the payload **without** the 4-byte tag+size header."""

    tag: int
    data: bytes

    @property
    def size(self) -> int:
        """[bytes] the option's wire size, header included."""
        return OPTION_HEADER_SIZE + len(self.data)

    @classmethod
    def unpack(cls, payload_with_header: bytes) -> Self:
        data = bytes(payload_with_header)
        if len(data) < OPTION_HEADER_SIZE:
            raise NavdataError(f"an option needs at least {OPTION_HEADER_SIZE} bytes, got {len(data)}")
        tag, size = _OPTION_HEADER.unpack_from(data, 0)
        if size != len(data):
            raise NavdataError(f"option tag {tag} declares {size} bytes but {len(data)} were given")
        return cls(tag=tag, data=data[OPTION_HEADER_SIZE:])

    def pack(self) -> bytes:
        try:
            return _OPTION_HEADER.pack(self.tag, self.size) + bytes(self.data)
        except struct.error as exc:
            raise NavdataError(f"cannot pack option tag {self.tag} of {self.size} bytes: {exc}") from exc


NavdataOption: TypeAlias = (
    Demo
    | Time
    | RawMeasures
    | PhysMeasures
    | EulerAngles
    | Altitude
    | PressureRaw
    | Magneto
    | WindSpeed
    | Wifi
    | Checksum
    | RawOption
)

DECODED_OPTIONS: Final[dict[int, type[_StructOption]]] = {
    cls.TAG: cls
    for cls in (
        Demo,
        Time,
        RawMeasures,
        PhysMeasures,
        EulerAngles,
        Altitude,
        PressureRaw,
        Magneto,
        WindSpeed,
        Wifi,
        Checksum,
    )
}
"""Tags decoded into dataclasses; every other tag stays a RawOption."""

_OptionT = TypeVar("_OptionT", bound=_StructOption)


# --- packets --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NavdataPacket:
    """One parsed navdata packet.

    `options` maps tag -> option for every option seen (decoded where a dataclass exists and the size matches,
    else a RawOption; the checksum option under 0xFFFF; a repeated tag keeps the last, as the SDK does).
    `ordered_options` keeps every option except the checksum in wire order, so
    `build_packet(state, sequence, vision_defined, [o.pack() for o in ordered_options])` rebuilds the packet.
    """

    state: ArdroneState
    sequence: int
    vision_defined: int
    options: dict[int, NavdataOption]
    unknown: tuple[RawOption, ...]  # options whose tag is not an OptionTag
    skipped: int  # options of a decoded tag whose size differs from the SDK 2.0.1 struct (kept as RawOption)
    checksum_ok: bool | None  # None: the packet had no (decodable) checksum option
    size: int  # [bytes] consumed: header + options through the checksum (or the size-0 terminator)
    ordered_options: tuple[NavdataOption, ...] = ()

    def option(self, cls: type[_OptionT]) -> _OptionT | None:
        """The decoded option of type `cls` (e.g. `packet.option(Demo)`), or None if absent or kept raw."""
        found = self.options.get(cls.TAG)
        return found if isinstance(found, cls) else None

    @property
    def demo(self) -> Demo | None:
        return self.option(Demo)


def _byte_sum(data: bytes) -> int:
    return sum(data) & 0xFFFFFFFF


def _parse(data: bytes, verify_checksum: bool) -> NavdataPacket:
    buf = bytes(data)
    if len(buf) < HEADER_SIZE:
        raise NavdataTruncatedError(f"navdata packet of {len(buf)} bytes is shorter than its {HEADER_SIZE}-byte header")
    magic, state, sequence, vision_defined = _HEADER.unpack_from(buf, 0)
    if magic != NAVDATA_MAGIC:
        raise NavdataMagicError(f"navdata magic 0x{magic:08X} is not 0x{NAVDATA_MAGIC:08X}")
    options: dict[int, NavdataOption] = {}
    ordered: list[NavdataOption] = []
    unknown: list[RawOption] = []
    skipped = 0
    checksum_ok: bool | None = None
    offset = HEADER_SIZE
    while offset < len(buf):
        if len(buf) - offset < OPTION_HEADER_SIZE:
            raise NavdataTruncatedError(f"option header at offset {offset} cut after {len(buf) - offset} bytes")
        tag, size = _OPTION_HEADER.unpack_from(buf, offset)
        if size == 0:  # the SDK stops here; the terminator's header counts as consumed
            offset += OPTION_HEADER_SIZE
            break
        if size < OPTION_HEADER_SIZE:
            raise NavdataError(f"option tag {tag} at offset {offset} has size {size} < {OPTION_HEADER_SIZE}")
        end = offset + size
        if end > len(buf):
            raise NavdataTruncatedError(f"option tag {tag} at offset {offset} runs {end - len(buf)} bytes past the end")
        chunk = buf[offset:end]
        decoder = DECODED_OPTIONS.get(tag)
        option: NavdataOption
        if decoder is not None and size == decoder.SIZE:
            option = cast(NavdataOption, decoder.unpack(chunk))  # every decoder is a member of the union
        else:
            option = RawOption(tag=tag, data=chunk[OPTION_HEADER_SIZE:])
            if decoder is not None:
                skipped += 1
            elif tag not in _KNOWN_TAGS:
                unknown.append(option)
        options[tag] = option
        if tag == OptionTag.CHECKSUM:
            if isinstance(option, Checksum):
                checksum_ok = option.value == _byte_sum(buf[:offset])
                if verify_checksum and not checksum_ok:
                    raise NavdataChecksumError(
                        f"navdata checksum 0x{option.value:08X} != byte sum 0x{_byte_sum(buf[:offset]):08X}"
                    )
            offset = end
            break
        ordered.append(option)
        offset = end
    return NavdataPacket(
        state=ArdroneState(state),
        sequence=sequence,
        vision_defined=vision_defined,
        options=options,
        unknown=tuple(unknown),
        skipped=skipped,
        checksum_ok=checksum_ok,
        size=offset,
        ordered_options=tuple(ordered),
    )


def parse_packet(data: bytes, *, verify_checksum: bool = True) -> NavdataPacket:
    """Parse one navdata datagram.

    Raises NavdataTruncatedError (under 16 bytes, a cut option header, an option running past the end),
    NavdataMagicError, NavdataChecksumError (only if `verify_checksum`; otherwise `checksum_ok` is False), or
    NavdataError (an option size 1-3). An option size 0 ends parsing without error. A packet without a
    checksum option is accepted with `checksum_ok` None, so callers that need integrity must check
    `checksum_ok is True`. Bytes after the checksum option are ignored (`size` says where the packet ended).
    """
    return _parse(data, verify_checksum)


def parse_packet_prefix(data: bytes, *, verify_checksum: bool = True) -> tuple[NavdataPacket, int]:
    """Parse the packet at the start of `data` (e.g. a capture of concatenated packets) and return it with the
    number of bytes it used: through its checksum option, or its size-0 terminator. A packet with neither runs
    to the end of `data`. Same errors as `parse_packet`."""
    packet = _parse(data, verify_checksum)
    return packet, packet.size


def build_packet(state: int, sequence: int, vision_defined: int, options: Sequence[bytes]) -> bytes:
    """Header + the given packed options (each a whole option, e.g. `Demo(...).pack()`) + the checksum option.

    NavdataError if a header value is out of range or an option's size field does not match its length.
    """
    try:
        header = _HEADER.pack(NAVDATA_MAGIC, state, sequence, vision_defined)
    except struct.error as exc:
        raise NavdataError(f"cannot pack navdata header: {exc}") from exc
    body = bytearray(header)
    for index, option in enumerate(options):
        raw = bytes(option)
        if len(raw) < OPTION_HEADER_SIZE:
            raise NavdataError(f"option {index} is {len(raw)} bytes, shorter than its header")
        tag, size = _OPTION_HEADER.unpack_from(raw, 0)
        if size != len(raw):
            raise NavdataError(f"option {index} (tag {tag}) declares {size} bytes but is {len(raw)}")
        body += raw
    body += Checksum(value=_byte_sum(bytes(body))).pack()
    return bytes(body)


def build_bootstrap_packet(state: int, sequence: int) -> bytes:
    """The 24-byte packet a freshly booted drone sends: header (vision_defined 0) + checksum option only."""
    return build_packet(state, sequence, 0, ())


# --- description for humans -----------------------------------------------------------------------------------

_MILLIDEG_TO_RAD: Final = math.pi / 180_000.0
_MM_TO_M: Final = 1e-3


def _json_value(value: object) -> object:
    if isinstance(value, float):
        return value if math.isfinite(value) else repr(value)
    if isinstance(value, tuple | list):
        return [_json_value(v) for v in value]
    return value


def _describe_option(option: NavdataOption) -> dict[str, object]:
    if isinstance(option, RawOption):
        described: dict[str, object] = {"size": option.size}
        decoder = DECODED_OPTIONS.get(option.tag)
        if decoder is not None:
            described["expected_size"] = decoder.SIZE
        return described
    out: dict[str, object] = {}
    for f in dataclasses.fields(option):
        value = getattr(option, f.name)
        out[f.name] = {"size": len(value)} if isinstance(value, bytes) else _json_value(value)
    if isinstance(option, Time):
        out.update(seconds=option.seconds, microseconds=option.microseconds, total_s=option.total_s)
    if isinstance(option, Demo):
        major, minor = ctrl_state_names(option.ctrl_state)
        out.update(ctrl_state_major=major, ctrl_state_minor=minor)
    return out


def _option_name(tag: int) -> str:
    return OptionTag(tag).name if tag in _KNOWN_TAGS else f"TAG_{tag}"


def describe(packet: NavdataPacket) -> dict[str, object]:
    """A JSON-serialisable summary (`dronestab link inspect`); non-finite floats become strings ("nan").

    The `demo_si` block converts the demo option to SI but keeps the drone's native frame and signs, which the
    key names say: body frame x forward, y right, z down; pitch > 0 nose up, roll > 0 right side down, yaw > 0
    clockwise from above.
    """
    demo = packet.demo
    ctrl: dict[str, object] | None = None
    demo_si: dict[str, object] | None = None
    if demo is not None:
        major, minor = ctrl_state_names(demo.ctrl_state)
        ctrl = {"raw": f"0x{demo.ctrl_state:08X}", "major": major, "minor": minor}
        demo_si = {
            "frame": "native: body x forward, y right, z down",
            "pitch_nose_up_rad": _json_value(demo.theta * _MILLIDEG_TO_RAD),
            "roll_right_down_rad": _json_value(demo.phi * _MILLIDEG_TO_RAD),
            "yaw_clockwise_rad": _json_value(demo.psi * _MILLIDEG_TO_RAD),
            "altitude_m": demo.altitude * _MM_TO_M,
            "vx_body_fwd_mps": _json_value(demo.vx * _MM_TO_M),
            "vy_body_right_mps": _json_value(demo.vy * _MM_TO_M),
            "vz_body_down_mps": _json_value(demo.vz * _MM_TO_M),
        }
    state = int(packet.state)
    return {
        "size": packet.size,
        "state": f"0x{state:08X}",
        "state_flags": [flag.name for flag in ArdroneState if state & flag],
        "sequence": packet.sequence,
        "vision_defined": packet.vision_defined,
        "checksum_ok": packet.checksum_ok,
        "skipped": packet.skipped,
        "unknown_tags": [option.tag for option in packet.unknown],
        "ctrl_state": ctrl,
        "battery_percent": None if demo is None else demo.vbat_flying_percentage,
        "demo_si": demo_si,
        "options": {_option_name(tag): _describe_option(option) for tag, option in packet.options.items()},
    }
