"""The current group of pictures (GOP) of the video stream, for a decoder that joins mid-stream (`link/gop`).

An H.264 decoder can only start at an IDR picture: a vision service started mid-GOP used to skip every P unit
until the drone's next IDR (up to a GOP, one second in the simulator: `services/sim/wire.py` VIDEO_GOP_FRAMES;
the AR.Drone 2 sends PaVE frame types 1 IDR / 2 I / 3 P, ARDRONE2_PROTOCOL.md). `GopBuffer` keeps the access units
since the last IDR, in arrival order: a joining decoder asks the link for them (`Bus.serve_query` on `link/gop`),
decodes them (about a millisecond each) and holds the newest picture at once; then it takes the live units whose
frame number is above the last one it was given (`LiveJoin`).

Bounded: at most `max_units` units and `max_bytes` bytes. A GOP that outgrows either (a drone that sends IDRs
rarely) is dropped whole, since the units after it do not decode without its start; the buffer then serves nothing
until the next IDR (the joining decoder waits for it, as before). Only an IDR (PaVE type 1, or an IDR slice NAL in a
unit of unknown type) starts a GOP: a type-2 I picture without the stream's SPS/PPS in front is not a safe start.
A camera switch or a new video connection (`clear`) starts over. Thread-safe: `add` runs on the link's video thread,
`units` on a bus worker.
"""

from __future__ import annotations

import threading
from typing import Final

from schemas.video import VideoFrame
from services.link.pave import FrameType

GOP_MAX_UNITS: Final = 150  # [units] 5 s at 30 frames/s: the simulator's GOP is 30, the drone's about as long
GOP_MAX_BYTES: Final = 4_000_000  # [bytes] ~5 s at the drone's 4 Mbit/s ceiling
NAL_IDR_SLICE: Final = 5


def starts_gop(unit: VideoFrame) -> bool:
    """Whether a decoder can start at this unit: a PaVE IDR, or (type unknown) an IDR slice NAL in the bytes."""
    if unit.frame_type == FrameType.IDR:
        return True
    if unit.frame_type != FrameType.UNKNOWN:
        return False
    data = unit.data
    i = data.find(b"\x00\x00\x01")
    while 0 <= i < len(data) - 3:
        if data[i + 3] & 0x1F == NAL_IDR_SLICE:
            return True
        i = data.find(b"\x00\x00\x01", i + 3)
    return False


class GopBuffer:
    """The access units from the newest IDR on (bounded; see the module docstring)."""

    def __init__(self, max_units: int = GOP_MAX_UNITS, max_bytes: int = GOP_MAX_BYTES) -> None:
        if max_units < 1 or max_bytes < 1:
            raise ValueError(f"GOP bounds must be positive, got {max_units} units, {max_bytes} bytes")
        self.max_units = max_units
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self._units: list[VideoFrame] = []
        self._bytes = 0
        self._camera = ""
        self.overflows = 0  # GOPs dropped for outgrowing a bound

    def add(self, unit: VideoFrame) -> None:
        """One live unit, in stream order."""
        with self._lock:
            if unit.camera != self._camera:
                self._units, self._bytes, self._camera = [], 0, unit.camera
            if starts_gop(unit):
                self._units, self._bytes = [], 0
            elif not self._units:
                return  # no IDR since the start, an overflow or a camera switch: nothing decodable to keep
            if len(self._units) >= self.max_units or self._bytes + len(unit.data) > self.max_bytes:
                self._units, self._bytes = [], 0
                self.overflows += 1
                return
            self._units.append(unit)
            self._bytes += len(unit.data)

    def units(self) -> list[VideoFrame]:
        """The current GOP, oldest (its IDR) first; [] when there is none to start from."""
        with self._lock:
            return list(self._units)

    def clear(self) -> None:
        """A new video connection: the old stream's units must not be mixed with the new one's."""
        with self._lock:
            self._units, self._bytes = [], 0

    @property
    def nbytes(self) -> int:
        return self._bytes

    def __len__(self) -> int:
        return len(self._units)


class LiveJoin:
    """Joins a queried GOP to the live stream without duplicates or steps back in time: `given(units)` records the
    GOP's last frame number; `keep(unit)` is False for a live unit the GOP already held (a frame number at most
    `window` below the last one, up to it), until the first newer live unit; from then on every unit is kept (the
    drone's frame numbers jump, and restart low with a new stream: the filter covers the overlap only).
    Single-threaded (the decoder thread)."""

    def __init__(self, window: int = GOP_MAX_UNITS) -> None:
        self.window = window
        self._last: int | None = None
        self.duplicates = 0  # live units dropped as already given

    def given(self, units: list[VideoFrame]) -> None:
        self._last = units[-1].frame_number if units else None

    def keep(self, unit: VideoFrame) -> bool:
        if self._last is None:
            return True
        if self._last - self.window < unit.frame_number <= self._last:
            self.duplicates += 1
            return False
        self._last = None
        return True
