"""`dronestab link inspect FILE`: decode a navdata capture or a PaVE stream file, one JSON object per line.

Navdata captures are one or more packets back to back (magic 0x55667788); a damaged packet is reported as an
`{"error": ...}` line and the reader resynchronises at the next magic. PaVE files are records back to back
(garbage is reported and skipped); each record is decoded with the shared H.264 decoder and reported with
`decoded: true/false` and the frame size. Exit status: 0 all good, 1 some packets/records were bad, 2 the file
is neither kind (or unreadable).
"""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path
from typing import TextIO

from services.link import navdata as nd
from services.link import pave
from services.link.errors import LinkProtocolError, NavdataError, PaveError

MAGIC_BYTES = struct.pack("<I", nd.NAVDATA_MAGIC)
SNIFF_BYTES = 4096  # PaVE streams may start with garbage: look this far for the signature


def sniff(data: bytes) -> str | None:
    """'navdata', 'pave' or None."""
    if data.startswith(MAGIC_BYTES):
        return "navdata"
    if pave.PAVE_SIGNATURE in data[:SNIFF_BYTES]:
        return "pave"
    return None


def _emit(out: TextIO, obj: dict[str, object]) -> None:
    out.write(json.dumps(obj, sort_keys=False, default=str) + "\n")


def inspect_navdata(data: bytes, out: TextIO) -> int:
    offset = 0
    bad = 0
    index = 0
    while offset < len(data):
        try:
            packet, used = nd.parse_packet_prefix(data[offset:])
        except NavdataError as exc:
            bad += 1
            _emit(out, {"index": index, "offset": offset, "error": f"{type(exc).__name__}: {exc}"})
            nxt = data.find(MAGIC_BYTES, offset + 1)
            if nxt < 0:
                break
            offset = nxt
            index += 1
            continue
        desc = nd.describe(packet)
        _emit(out, {"index": index, "offset": offset, "kind": "navdata", **desc})
        if packet.checksum_ok is not True:
            bad += 1
        offset += max(used, 1)
        index += 1
    return 1 if bad else 0


def inspect_pave(data: bytes, out: TextIO) -> int:
    from services.link.video_decode import H264Decoder

    decoder = H264Decoder()
    offset = 0
    bad = 0
    index = 0
    while offset < len(data):
        start = data.find(pave.PAVE_SIGNATURE, offset)
        if start < 0:
            bad += 1
            _emit(out, {"offset": offset, "error": f"{len(data) - offset} trailing bytes without a PaVE record"})
            break
        if start > offset:
            bad += 1
            _emit(out, {"offset": offset, "error": f"{start - offset} garbage bytes before a PaVE signature"})
        try:
            record, used = pave.parse_record(data[start:])
        except PaveError as exc:
            bad += 1
            _emit(out, {"offset": start, "error": f"{type(exc).__name__}: {exc}"})
            offset = start + 1
            continue
        decoded: bool | None = None
        shape: tuple[int, ...] | None = None
        if not record.is_advertisement and record.payload:
            frames = decoder.decode(record.payload, record.header.frame_type)
            decoded = bool(frames)
            if frames:
                shape = frames[-1].image.shape
        _emit(out, {"index": index, "offset": start, "kind": "pave", **pave.describe(record, decoded, shape)})
        index += 1
        offset = start + used
    return 1 if bad else 0


def inspect_file(path: Path, out: TextIO | None = None, err: TextIO | None = None) -> int:
    out = out or sys.stdout
    err = err or sys.stderr
    try:
        data = path.read_bytes()
    except OSError as exc:
        err.write(f"dronestab link inspect: cannot read {path}: {exc.strerror or exc}\n")
        return 2
    kind = sniff(data)
    if kind is None:
        err.write(
            f"dronestab link inspect: {path} is neither a navdata capture (starts with magic 0x55667788) "
            f"nor a PaVE video stream (no 'PaVE' signature in its first {SNIFF_BYTES} bytes)\n"
        )
        return 2
    try:
        return inspect_navdata(data, out) if kind == "navdata" else inspect_pave(data, out)
    except LinkProtocolError as exc:  # defensive: parsers raise only these
        err.write(f"dronestab link inspect: {path}: {exc}\n")
        return 1
