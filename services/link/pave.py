"""PaVE record codec: the framing of the AR.Drone 2 video stream on TCP 5555 (pure, no sockets).

The drone sends a byte stream of records, each a little-endian packed header ("PaVE", version 2, 64 bytes
in the SDK, **68 bytes on real AR.Drone 2 firmware**; `header_size` says which) followed by `payload_size`
bytes of H.264 Annex-B (one access unit per record). See the PaVE section of
`shared/reference/ARDRONE2_PROTOCOL.md`.

- `PaveHeader.unpack` / `PaveHeader.pack`: one header, every field, byte-exact round trip (reserved and
  undocumented bytes are kept).
- `PaveStreamParser.feed`: the incremental reader used by the link service's video thread. It never raises:
  garbage is skipped by scanning for "PaVE", implausible headers are counted and resynchronised past.
- `parse_record`: the strict single-record reader (`dronestab link inspect`); raises `PaveError`.
- `build_record`: used by the simulator to write records (64- or 68-byte headers).
- `describe`: a JSON-serialisable summary of one record for `dronestab link inspect`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, fields
from enum import IntEnum, IntFlag
from typing import Final, TypeVar

from services.link.errors import PaveError

PAVE_SIGNATURE: Final = b"PaVE"
PAVE_VERSION: Final = 2
PAVE_HEADER_SIZE_SDK: Final = 64
"""Size of `parrot_video_encapsulation_t` in ARDroneLib 2.0.1."""
PAVE_HEADER_SIZE_FIRMWARE: Final = 68
"""What real AR.Drone 2 firmware sends (4 undocumented bytes after the SDK struct)."""
MAX_PAVE_HEADER_SIZE: Final = 128
"""Largest header_size accepted [bytes]; only 64 and 68 are known, anything above this is corruption."""
MAX_PAVE_PAYLOAD_SIZE: Final = 1 << 20
"""Largest payload_size accepted [bytes] (1 MiB). A 720p H.264 I frame at 4 Mbps is ~100 kB; larger sizes
mean a corrupt header, and bounding them keeps garbage from making the parser wait or allocate forever."""

_SDK_STRUCT: Final = struct.Struct("<4sBBHIHHHHIIBBBBIIHBBBB2sI12s")
_SIZES: Final = struct.Struct("<HI")  # header_size, payload_size at offset 6
_SIZES_END: Final = 12  # bytes needed to read the signature, header_size and payload_size
_CONTROL_OFFSET: Final = 31
assert _SDK_STRUCT.size == PAVE_HEADER_SIZE_SDK


class VideoCodec(IntEnum):
    """`video_codec` byte (ARDroneLib `parrot_video_encapsulation_codecs_t`)."""

    UNKNOWN = 0
    VLIB = 1
    P264 = 2
    MPEG4_VISUAL = 3
    H264 = 4  # MPEG-4 AVC: what the AR.Drone 2 sends
    MPEG4_AVC = 4  # the SDK's name; alias of H264


class FrameType(IntEnum):
    """`frame_type` byte (ARDroneLib `parrot_video_encapsulation_frametypes_t`)."""

    UNKNOWN = 0
    IDR = 1  # SPS + PPS + IDR slice: a decoder can start here
    I = 2  # noqa: E741 - the SDK's name (FRAME_TYPE_I_FRAME)
    P = 3
    HEADERS = 4  # parameter sets only


class PaveControl(IntFlag):
    """`control` byte bits."""

    NONE = 0
    ADVERTISEMENT = 1  # the header announces a frame; no payload bytes follow it in the stream
    LAST_FRAME = 2


_E = TypeVar("_E", bound=IntEnum)


def _as_enum(enum: type[_E], value: int) -> _E | int:
    try:
        return enum(value)
    except ValueError:
        return value


@dataclass(frozen=True, slots=True)
class PaveHeader:
    """One PaVE header, every field of the wire struct (offsets in the protocol reference).

    Enumerated fields hold the enum member when the value is known and the raw int otherwise, so garbage
    never fails to unpack; compare them with `FrameType.IDR` etc. either way.
    """

    version: int = PAVE_VERSION
    video_codec: VideoCodec | int = VideoCodec.H264
    header_size: int = PAVE_HEADER_SIZE_SDK  # [bytes] 64 or 68
    payload_size: int = 0  # [bytes]
    encoded_width: int = 640  # [px]
    encoded_height: int = 368  # [px] macroblock-aligned; the SPS crops to display_height
    display_width: int = 640  # [px]
    display_height: int = 360  # [px]
    frame_number: int = 0  # +1 per frame, jumps happen
    timestamp_ms: int = 0  # [ms] drone clock
    total_chunks: int = 1
    chunk_index: int = 0
    frame_type: FrameType | int = FrameType.P
    control: PaveControl = PaveControl.NONE
    stream_byte_position: int = 0
    """[bytes] cumulative payload offset (u64 from the low/high u32 pair). Real firmware does not count the
    SPS/PPS bytes of IDR records in it (header1_size + header2_size are left out)."""
    stream_id: int = 0
    total_slices: int = 1
    slice_index: int = 0
    header1_size: int = 0  # [bytes] SPS incl. its 4-byte start code; IDR only
    header2_size: int = 0  # [bytes] PPS incl. its 4-byte start code; IDR only
    reserved_46: bytes = bytes(2)
    advertised_size: int = 0  # [bytes]
    reserved_52: bytes = bytes(12)  # real firmware puts non-zero bytes here; kept for the round trip
    extra: bytes = b""  # header bytes past 64 (4 undocumented bytes in a 68-byte header)

    def __post_init__(self) -> None:
        if not PAVE_HEADER_SIZE_SDK <= self.header_size <= MAX_PAVE_HEADER_SIZE:
            raise PaveError(f"header_size {self.header_size} outside [{PAVE_HEADER_SIZE_SDK}, {MAX_PAVE_HEADER_SIZE}]")
        if len(self.extra) != self.header_size - PAVE_HEADER_SIZE_SDK:
            raise PaveError(
                f"extra holds {len(self.extra)} bytes, header_size {self.header_size} needs "
                f"{self.header_size - PAVE_HEADER_SIZE_SDK}"
            )
        if len(self.reserved_46) != 2 or len(self.reserved_52) != 12:
            raise PaveError("reserved_46 must be 2 bytes and reserved_52 12 bytes")
        if not 0 <= self.stream_byte_position < 1 << 64:
            raise PaveError(f"stream_byte_position {self.stream_byte_position} does not fit 64 bits")

    @property
    def is_advertisement(self) -> bool:
        return bool(self.control & PaveControl.ADVERTISEMENT)

    @property
    def wire_payload_size(self) -> int:
        """Payload bytes that follow this header in the stream (none for an advertisement)."""
        return 0 if self.is_advertisement else self.payload_size

    @classmethod
    def unpack(cls, data: bytes | bytearray | memoryview) -> PaveHeader:
        """Decode the header at the start of `data` (at least header_size bytes). Raises PaveError."""
        if len(data) < PAVE_HEADER_SIZE_SDK:
            raise PaveError(f"PaVE header truncated: {len(data)} bytes, need {PAVE_HEADER_SIZE_SDK}")
        (signature, version, codec, header_size, payload_size, enc_w, enc_h, disp_w, disp_h, frame_number,
         timestamp, total_chunks, chunk_index, frame_type, control, pos_low, pos_high, stream_id,
         total_slices, slice_index, header1, header2, reserved_46, advertised, reserved_52,
         ) = _SDK_STRUCT.unpack_from(data, 0)  # fmt: skip
        if signature != PAVE_SIGNATURE:
            raise PaveError(f"bad PaVE signature {bytes(signature)!r}")
        if not PAVE_HEADER_SIZE_SDK <= header_size <= MAX_PAVE_HEADER_SIZE:
            raise PaveError(f"implausible PaVE header_size {header_size}")
        if len(data) < header_size:
            raise PaveError(f"PaVE header truncated: {len(data)} bytes, header_size {header_size}")
        return cls(
            version=version,
            video_codec=_as_enum(VideoCodec, codec),
            header_size=header_size,
            payload_size=payload_size,
            encoded_width=enc_w,
            encoded_height=enc_h,
            display_width=disp_w,
            display_height=disp_h,
            frame_number=frame_number,
            timestamp_ms=timestamp,
            total_chunks=total_chunks,
            chunk_index=chunk_index,
            frame_type=_as_enum(FrameType, frame_type),
            control=PaveControl(control),
            stream_byte_position=pos_low | (pos_high << 32),
            stream_id=stream_id,
            total_slices=total_slices,
            slice_index=slice_index,
            header1_size=header1,
            header2_size=header2,
            reserved_46=bytes(reserved_46),
            advertised_size=advertised,
            reserved_52=bytes(reserved_52),
            extra=bytes(data[PAVE_HEADER_SIZE_SDK:header_size]),
        )

    def pack(self) -> bytes:
        """Encode to exactly header_size bytes. Raises PaveError when a field does not fit its width."""
        try:
            sdk = _SDK_STRUCT.pack(
                PAVE_SIGNATURE, self.version, int(self.video_codec), self.header_size, self.payload_size,
                self.encoded_width, self.encoded_height, self.display_width, self.display_height,
                self.frame_number, self.timestamp_ms, self.total_chunks, self.chunk_index,
                int(self.frame_type), int(self.control), self.stream_byte_position & 0xFFFFFFFF,
                self.stream_byte_position >> 32, self.stream_id, self.total_slices, self.slice_index,
                self.header1_size, self.header2_size, self.reserved_46, self.advertised_size,
                self.reserved_52,
            )  # fmt: skip
        except struct.error as exc:
            raise PaveError(f"PaVE header field out of range: {exc}") from exc
        return sdk + self.extra


@dataclass(frozen=True, slots=True)
class PaveRecord:
    """A header and its payload: one H.264 Annex-B access unit (empty for an advertisement)."""

    header: PaveHeader
    payload: bytes

    @property
    def is_advertisement(self) -> bool:
        return self.header.is_advertisement

    def pack(self) -> bytes:
        """Wire bytes: the header, then the payload unless the record is an advertisement."""
        return self.header.pack() + (b"" if self.is_advertisement else self.payload)


def _sizes_problem(header_size: int, payload_size: int) -> str | None:
    if not PAVE_HEADER_SIZE_SDK <= header_size <= MAX_PAVE_HEADER_SIZE:
        return f"implausible PaVE header_size {header_size}"
    if payload_size > MAX_PAVE_PAYLOAD_SIZE:
        return f"PaVE payload_size {payload_size} over the {MAX_PAVE_PAYLOAD_SIZE}-byte limit"
    return None


def parse_record(data: bytes | bytearray | memoryview) -> tuple[PaveRecord, int]:
    """Strictly decode the record at the start of `data`; return it and the number of bytes it spans.

    Raises PaveError (and nothing else) for a bad signature, an implausible header_size or payload_size,
    or data that ends before the record does.
    """
    if len(data) < _SIZES_END:
        raise PaveError(f"PaVE record truncated: {len(data)} bytes")
    if bytes(data[:4]) != PAVE_SIGNATURE:
        raise PaveError(f"bad PaVE signature {bytes(data[:4])!r}")
    header_size, payload_size = _SIZES.unpack_from(data, 6)
    problem = _sizes_problem(header_size, payload_size)
    if problem is not None:
        raise PaveError(problem)
    header = PaveHeader.unpack(data)
    end = header.header_size + header.wire_payload_size
    if len(data) < end:
        raise PaveError(f"PaVE record truncated: {len(data)} bytes, record needs {end}")
    return PaveRecord(header, bytes(data[header.header_size : end])), end


@dataclass(slots=True)
class PaveStreamStats:
    """Counters of a PaveStreamParser (monotonic; read them from the parser's own thread)."""

    records: int = 0  # records returned, advertisements included
    advertisements: int = 0  # of which advertisements (header only, empty payload)
    garbage_bytes: int = 0  # bytes skipped: not part of any returned record
    resyncs: int = 0  # times the parser lost sync (garbage where a signature was expected)
    rejected_headers: int = 0  # "PaVE" signatures whose header_size / payload_size were implausible


class PaveStreamParser:
    """Incremental reader of the TCP 5555 byte stream: `feed(chunk)` returns the records it completes.

    Never raises on any input. Bytes before a "PaVE" signature are skipped; a signature followed by an
    implausible header_size (not in [64, 128]) or payload_size (over 1 MiB) is skipped too and the scan
    resumes one byte later, so buffered data stays bounded by MAX_PAVE_HEADER_SIZE + MAX_PAVE_PAYLOAD_SIZE.
    A partial record waits for more bytes. Advertisement records (control bit 0: no payload follows) are
    returned with an empty payload and counted in `stats.advertisements`; consumers skip them.
    Not thread-safe: one parser per connection, fed from that connection's reader thread.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()
        self._in_sync = True
        self.stats = PaveStreamStats()

    @property
    def buffered(self) -> int:
        """Bytes held waiting for the rest of a record (or a possible signature prefix)."""
        return len(self._buffer)

    def reset(self) -> None:
        """Drop buffered bytes (counted as garbage), e.g. when the TCP connection is re-established:
        a partial record from the old connection must not be completed with the new one's bytes."""
        self.stats.garbage_bytes += len(self._buffer)
        self._buffer.clear()
        self._in_sync = True

    def _skip(self, count: int) -> None:
        if count <= 0:
            return
        if self._in_sync:
            self._in_sync = False
            self.stats.resyncs += 1
        self.stats.garbage_bytes += count

    def feed(self, data: bytes | bytearray | memoryview) -> list[PaveRecord]:
        buf = self._buffer
        buf += data
        out: list[PaveRecord] = []
        pos = 0
        while True:
            avail = len(buf) - pos
            if avail < len(PAVE_SIGNATURE):
                break
            if buf[pos : pos + 4] != PAVE_SIGNATURE:
                found = buf.find(PAVE_SIGNATURE, pos)
                if found < 0:
                    # Keep a tail that may be the start of a signature split across feeds.
                    keep = next((k for k in (3, 2, 1) if buf.endswith(PAVE_SIGNATURE[:k])), 0)
                    self._skip(len(buf) - keep - pos)
                    pos = len(buf) - keep
                    break
                self._skip(found - pos)
                pos = found
                continue
            if avail < _SIZES_END:
                break
            header_size, payload_size = _SIZES.unpack_from(buf, pos + 6)
            if _sizes_problem(header_size, payload_size) is not None:
                self.stats.rejected_headers += 1
                self._skip(1)
                pos += 1
                continue
            if avail < header_size:
                break
            advertisement = buf[pos + _CONTROL_OFFSET] & PaveControl.ADVERTISEMENT
            end = pos + header_size + (0 if advertisement else payload_size)
            if len(buf) < end:
                break
            header = PaveHeader.unpack(bytes(buf[pos : pos + header_size]))
            out.append(PaveRecord(header, bytes(buf[pos + header_size : end])))
            self.stats.records += 1
            self.stats.advertisements += header.is_advertisement
            self._in_sync = True
            pos = end
        if pos:
            del buf[:pos]
        return out


def _parameter_set_sizes(payload: bytes) -> tuple[int, int]:
    """(header1_size, header2_size): byte lengths of a leading SPS and PPS NAL incl. 4-byte start codes."""
    sizes: list[int] = []
    start = 0
    for nal_type in (7, 8):  # SPS, then PPS
        if payload[start : start + 4] != b"\x00\x00\x00\x01" or len(payload) <= start + 4:
            break
        if payload[start + 4] & 0x1F != nal_type:
            break
        nxt = payload.find(b"\x00\x00\x01", start + 4)
        if nxt < 0:
            break
        if payload[nxt - 1] == 0:
            nxt -= 1
        sizes.append(nxt - start)
        start = nxt
    sizes += [0] * (2 - len(sizes))
    return sizes[0], sizes[1]


def build_record(
    payload: bytes,
    *,
    frame_type: FrameType,
    frame_number: int,
    timestamp_ms: int,
    stream_byte_position: int = 0,
    header_size: int = PAVE_HEADER_SIZE_SDK,
    control: PaveControl = PaveControl.NONE,
    encoded_width: int = 640,
    encoded_height: int = 368,
    display_width: int = 640,
    display_height: int = 360,
    stream_id: int = 0,
) -> bytes:
    """Wire bytes of one record carrying `payload` (an Annex-B access unit), as the simulator writes them.

    payload_size and advertised_size are len(payload); header1_size / header2_size are measured from the
    leading SPS / PPS of IDR and HEADERS payloads. A 68-byte header gets 4 zero extra bytes. With
    ADVERTISEMENT in `control` only the header is written.
    """
    h1, h2 = _parameter_set_sizes(payload) if frame_type in (FrameType.IDR, FrameType.HEADERS) else (0, 0)
    header = PaveHeader(
        header_size=header_size,
        payload_size=len(payload),
        encoded_width=encoded_width,
        encoded_height=encoded_height,
        display_width=display_width,
        display_height=display_height,
        frame_number=frame_number,
        timestamp_ms=timestamp_ms,
        frame_type=frame_type,
        control=control,
        stream_byte_position=stream_byte_position,
        stream_id=stream_id,
        header1_size=h1,
        header2_size=h2,
        advertised_size=len(payload),
        extra=bytes(max(0, header_size - PAVE_HEADER_SIZE_SDK)),
    )
    return PaveRecord(header, payload).pack()


def _enum_name(value: int) -> str:
    return value.name if isinstance(value, IntEnum) and value.name else f"UNKNOWN({int(value)})"


def describe(
    record: PaveRecord, decoded: bool | None = None, frame_shape: tuple[int, ...] | None = None
) -> dict[str, object]:
    """JSON-serialisable summary for `dronestab link inspect`: every header field by name (enums by name,
    bytes as hex), the payload size, whether it decoded, and the decoded frame's width/height.

    `frame_shape` is the decoded image's numpy shape (height, width[, channels]).
    """
    out: dict[str, object] = {}
    for f in fields(PaveHeader):
        value = getattr(record.header, f.name)
        if isinstance(value, bytes):
            out[f.name] = value.hex()
        elif isinstance(value, PaveControl):
            out[f.name] = int(value)
            out["control_flags"] = [m.name for m in PaveControl if m and m in value]
        elif isinstance(value, IntEnum) or f.name in ("video_codec", "frame_type"):
            out[f.name] = _enum_name(value)
        else:
            out[f.name] = value
    out["payload_bytes"] = len(record.payload)
    out["decoded"] = decoded
    out["frame_width"] = frame_shape[1] if frame_shape is not None and len(frame_shape) >= 2 else None
    out["frame_height"] = frame_shape[0] if frame_shape is not None and len(frame_shape) >= 1 else None
    return out


__all__ = [
    "MAX_PAVE_HEADER_SIZE",
    "MAX_PAVE_PAYLOAD_SIZE",
    "PAVE_HEADER_SIZE_FIRMWARE",
    "PAVE_HEADER_SIZE_SDK",
    "PAVE_SIGNATURE",
    "FrameType",
    "PaveControl",
    "PaveHeader",
    "PaveRecord",
    "PaveStreamParser",
    "PaveStreamStats",
    "VideoCodec",
    "build_record",
    "describe",
    "parse_record",
]
