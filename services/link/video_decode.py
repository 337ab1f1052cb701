"""The one H.264 decoding helper every consumer of the AR.Drone 2 video shares (link, sim, viewer, tools).

- `H264Decoder.decode(access_unit)`: one PaVE payload (an Annex-B access unit) in, its frame out, right
  away: FFmpeg's `low_delay` flag and slice threading (no frame threading, which holds frames back), so the
  frame of a record comes out of the call that is given that record. P and I frames before the first IDR
  are skipped without failing (a decoder joining mid-stream has no reference picture). Corrupt units are
  counted in `stats`; by default nothing is raised and the decoder drops frames until the next IDR, with
  `strict=True` it raises `VideoDecodeError` (and still resynchronises at the next IDR).
- `iter_annexb_nal_types(data)`: the NAL unit types of an Annex-B buffer (5 IDR slice, 7 SPS, 8 PPS).
- `Mp4Writer`: remuxes (no re-encode) access units into an MP4 file, starting at the first IDR.

Measured with PyAV 18.1.1 / FFmpeg 8.1 on the real capture: the decoder applies the SPS cropping itself
(640x368 coded, 640x360 frames out), and each of the 5 records yields its frame in the same call.
Called from whichever thread owns the decoder; one decoder per stream, not thread-safe.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from types import TracebackType
from typing import Final, Literal, cast

import av
import av.error
import numpy as np
import numpy.typing as npt
from av.codec.context import Flags
from av.stream import Stream

from services.link.errors import VideoDecodeError
from services.link.pave import FrameType

NAL_IDR_SLICE: Final = 5
NAL_SPS: Final = 7
NAL_PPS: Final = 8
MP4_TIME_BASE: Final = Fraction(1, 1000)
"""MP4 track time base: PaVE timestamps are milliseconds."""
DEFAULT_FPS: Final = 30
"""Nominal AR.Drone 2 front-camera rate [frames/s], written as the MP4 stream's average rate."""

ImageFormat = Literal["gray", "bgr24"]


def iter_annexb_nal_types(data: bytes) -> list[int]:
    """NAL unit types (nal_unit_type, low 5 bits of the NAL header byte) in Annex-B `data`, in order.

    Accepts 3- and 4-byte start codes; bytes before the first start code are ignored.
    """
    types: list[int] = []
    i = data.find(b"\x00\x00\x01")
    while 0 <= i < len(data) - 3:
        types.append(data[i + 3] & 0x1F)
        i = data.find(b"\x00\x00\x01", i + 3)
    return types


def _is_idr(access_unit: bytes, frame_type: FrameType | int | None, nal_types: list[int] | None = None) -> bool:
    """Whether a decoder can start at this unit: PaVE IDR, or (frame type unknown, or I, which some
    firmware may use for IDR pictures) an IDR slice NAL in the bytes. PaVE P units are rejected at once."""
    if frame_type == FrameType.IDR:
        return True
    if frame_type in (FrameType.P, FrameType.HEADERS):
        return False
    return NAL_IDR_SLICE in (iter_annexb_nal_types(access_unit) if nal_types is None else nal_types)


@dataclass(frozen=True, slots=True)
class DecodedFrame:
    """One decoded picture: gray uint8 (height, width) or bgr24 uint8 (height, width, 3)."""

    image: npt.NDArray[np.uint8]
    width: int  # [px] after SPS cropping (640 for the AR.Drone 2 front camera)
    height: int  # [px] after SPS cropping (360)
    key_frame: bool


@dataclass(slots=True)
class DecoderStats:
    """Counters of an H264Decoder (monotonic)."""

    units: int = 0  # access units given to decode()
    frames: int = 0  # frames returned
    skipped_before_idr: int = 0  # units dropped while waiting for an IDR (at start, or after an error)
    empty_units: int = 0  # zero-length units ignored (an empty packet would flush FFmpeg for good)
    errors: int = 0  # units FFmpeg rejected
    corrupt: int = 0  # frames FFmpeg decoded with concealed errors (AVFrame corrupt flag)
    resets: int = 0  # codec contexts recreated after FFmpeg entered its end-of-stream state


class H264Decoder:
    """Low-latency H.264 (Annex-B) decoder over a PyAV CodecContext.

    `fmt` is "gray" (H x W) or "bgr24" (H x W x 3); both go through FFmpeg's colour conversion, which reads
    the stream as limited-range video (the AR.Drone's luma actually spans 0..255, so ~2 % of real pixels
    clip at 0/255; a gray image converted the same way, encoded losslessly with libx264 and decoded comes
    back within 1 grey level).
    """

    def __init__(self, fmt: ImageFormat = "gray", *, strict: bool = False, drop_corrupt: bool = False) -> None:
        if fmt not in ("gray", "bgr24"):
            raise ValueError(f"fmt must be 'gray' or 'bgr24', not {fmt!r}")
        self.fmt: ImageFormat = fmt
        self.strict = strict
        # A frame FFmpeg flags corrupt (damaged slices it concealed) is dropped and the decoder waits for the next
        # IDR: the P-frames after it predict from the damaged picture and carry its errors, unflagged, to the end
        # of the GOP (measured on the simulator's stream: 4 damaged records flagged, the 16 after them not). For a
        # tracker, a wrong picture is worse than none (the vision service sets it; viewers keep showing them).
        self.drop_corrupt = drop_corrupt
        self.stats = DecoderStats()
        self._synced = False
        self._ctx = self._open()

    @staticmethod
    def _open() -> av.VideoCodecContext:
        ctx = av.CodecContext.create("h264", "r")
        ctx.flags |= Flags.low_delay
        ctx.thread_type = "SLICE"  # frame threading would delay output by thread_count - 1 frames
        return ctx

    @property
    def synced(self) -> bool:
        """True once an IDR has been decoded and no error has happened since."""
        return self._synced

    def decode(self, access_unit: bytes, frame_type: FrameType | int | None = None) -> list[DecodedFrame]:
        """Decode one access unit; return the frames it completes (one for the AR.Drone stream).

        `frame_type` is the PaVE header's; without it an IDR is recognised by an IDR slice NAL (type 5).
        Units before the first IDR (and after an error, until the next IDR) return [] and are counted.
        """
        self.stats.units += 1
        if not access_unit:
            self.stats.empty_units += 1
            return []
        if not self._synced:
            if frame_type == FrameType.HEADERS:
                return self._send(access_unit)  # SPS/PPS only: worth giving to the decoder, yields no frame
            if not _is_idr(access_unit, frame_type):
                self.stats.skipped_before_idr += 1
                return []
            self._synced = True
        return self._send(access_unit)

    def _send(self, access_unit: bytes) -> list[DecodedFrame]:
        try:
            frames = self._ctx.decode(av.Packet(access_unit))
            out = [
                DecodedFrame(
                    image=cast(npt.NDArray[np.uint8], frame.to_ndarray(format=self.fmt)),
                    width=frame.width,
                    height=frame.height,
                    key_frame=bool(frame.key_frame),
                )
                for frame in frames
            ]
        except av.error.FFmpegError as exc:
            self.stats.errors += 1
            self._synced = False
            if isinstance(exc, av.error.EOFError):
                self._ctx = self._open()
                self.stats.resets += 1
            if self.strict:
                raise VideoDecodeError(f"H.264 access unit of {len(access_unit)} bytes: {exc}") from exc
            return []
        if self.drop_corrupt and any(f.is_corrupt for f in frames):
            self.stats.corrupt += 1
            self._synced = False
            return []
        self.stats.frames += len(out)
        return out


class Mp4Writer:
    """Remux Annex-B H.264 access units into an MP4 file without re-encoding (FFmpeg's mov muxer builds
    the avcC box from the first IDR's SPS/PPS and converts start codes to length prefixes).

    Units before the first IDR, and units with no start code, are dropped; the file is opened at the first
    IDR, whose frame size is read by decoding it once. Timestamps are PaVE milliseconds, rebased to start at
    0 and forced strictly increasing. If no IDR ever arrives, close() writes no file.
    """

    def __init__(self, path: str | Path, fps: int = DEFAULT_FPS) -> None:
        self.path = Path(path)
        self.fps = fps
        self.frames_written = 0
        self._container: av.container.OutputContainer | None = None
        self._stream: Stream | None = None
        self._t0_ms = 0
        self._last_pts = -1
        self._closed = False

    def _start(self, idr_unit: bytes) -> Stream:
        probe = av.CodecContext.create("h264", "r")
        frames = probe.decode(av.Packet(idr_unit))
        width, height = (frames[0].width, frames[0].height) if frames else (0, 0)
        container = av.open(str(self.path), "w", format="mp4")
        stream = container.add_mux_stream("h264", rate=self.fps, width=width, height=height)
        stream.time_base = MP4_TIME_BASE
        self._container = container
        self._stream = stream
        return stream

    def write(self, access_unit: bytes, timestamp_ms: int, frame_type: FrameType | int | None = None) -> bool:
        """Append one access unit; return False when it was dropped (before the first IDR, or holding no
        Annex-B NAL unit). The payload is not otherwise validated: it is copied as is."""
        if self._closed:
            raise ValueError("Mp4Writer is closed")
        nal_types = iter_annexb_nal_types(access_unit)
        if not nal_types:
            return False
        is_idr = _is_idr(access_unit, frame_type, nal_types)
        stream = self._stream
        if stream is None:
            if not is_idr:
                return False
            stream = self._start(access_unit)
            self._t0_ms = timestamp_ms
        pts = max(timestamp_ms - self._t0_ms, self._last_pts + 1)
        self._last_pts = pts
        packet = av.Packet(access_unit)
        packet.stream = stream
        packet.time_base = MP4_TIME_BASE
        packet.pts = pts
        packet.dts = pts
        packet.is_keyframe = is_idr
        assert self._container is not None
        self._container.mux(packet)
        self.frames_written += 1
        return True

    def close(self) -> None:
        """Finalise the file (writes the moov box). Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._container is not None:
            self._container.close()

    def __enter__(self) -> Mp4Writer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
