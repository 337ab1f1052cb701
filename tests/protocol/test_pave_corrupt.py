"""Corrupted copies of the real PaVE capture: garbage, truncation, flipped header bytes, implausible sizes,
advertisements, and property tests. The stream parser must never raise, never wait forever and never
lose the intact records; parse_record may raise only PaveError.
"""

from __future__ import annotations

import itertools
import random
import struct
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.link.errors import PaveError
from services.link.pave import (
    MAX_PAVE_HEADER_SIZE,
    MAX_PAVE_PAYLOAD_SIZE,
    PAVE_SIGNATURE,
    FrameType,
    PaveControl,
    PaveRecord,
    PaveStreamParser,
    build_record,
    parse_record,
)

RECORD_COUNT = 5


@pytest.fixture(scope="module")
def capture(fixtures_dir: Path) -> bytes:
    return (fixtures_dir / "pave68_front_camera.bin").read_bytes()


@pytest.fixture(scope="module")
def records(capture: bytes) -> list[PaveRecord]:
    out = PaveStreamParser().feed(capture)
    assert len(out) == RECORD_COUNT
    return out


@pytest.fixture(scope="module")
def wires(records: list[PaveRecord]) -> list[bytes]:
    """Each record's own wire bytes."""
    return [r.pack() for r in records]


def _wire_size(record: PaveRecord) -> int:
    return record.header.header_size + len(record.payload)


def _feed_all(data: bytes, chunk: int | None = None) -> tuple[list[PaveRecord], PaveStreamParser]:
    parser = PaveStreamParser()
    if chunk is None:
        return parser.feed(data), parser
    out: list[PaveRecord] = []
    for i in range(0, len(data), chunk):
        out += parser.feed(data[i : i + chunk])
    return out, parser


def _assert_accounted(parser: PaveStreamParser, out: list[PaveRecord], total: int) -> None:
    """Every byte fed is in a returned record, counted as garbage, or still buffered."""
    assert sum(_wire_size(r) for r in out) + parser.stats.garbage_bytes + parser.buffered == total
    assert parser.buffered <= MAX_PAVE_HEADER_SIZE + MAX_PAVE_PAYLOAD_SIZE


def _garbage(rng: random.Random, n: int) -> bytes:
    """Random bytes with "PaV"-style near misses but no complete signature."""
    pieces: list[bytes] = []
    while sum(len(p) for p in pieces) < n:
        pieces.append(rng.choice((b"P", b"Pa", b"PaV", b"PPaV", b"aVE", b"PaVe", rng.randbytes(rng.randint(1, 9)))))
    data = b"".join(pieces)[:n]
    return data.replace(PAVE_SIGNATURE, b"PaVX")


@pytest.mark.parametrize("seed", range(12))
def test_garbage_before_and_between_records(wires: list[bytes], records: list[PaveRecord], seed: int) -> None:
    rng = random.Random(seed)
    junk = [_garbage(rng, rng.randint(1, 700)) for _ in range(len(wires) + 1)]
    data = junk[0] + b"".join(w + j for w, j in zip(wires, junk[1:], strict=True))
    out, parser = _feed_all(data, chunk=rng.choice((None, 1, 5, 333)))
    assert out == records
    # The last junk may end in a possible signature prefix, still buffered.
    assert parser.stats.garbage_bytes + parser.buffered == sum(map(len, junk))
    assert parser.buffered <= 3
    assert parser.stats.resyncs == len(junk)
    _assert_accounted(parser, out, len(data))


def test_fake_signatures_with_implausible_sizes_are_skipped(wires: list[bytes], records: list[PaveRecord]) -> None:
    fakes = [
        PAVE_SIGNATURE,  # followed by the real record's "PaVE": header_size reads as 0x4556
        PAVE_SIGNATURE + bytes(8),  # header_size 0
        PAVE_SIGNATURE + b"\x02\x04" + struct.pack("<HI", 1000, 10),
        PAVE_SIGNATURE + b"\x02\x04" + struct.pack("<HI", 68, 1 << 31),
        PAVE_SIGNATURE + b"\x02\x04" + struct.pack("<HI", 63, 0),
        PAVE_SIGNATURE + b"\x02\x04" + struct.pack("<HI", MAX_PAVE_HEADER_SIZE + 1, 0),
        b"PaVEPaVE",
    ]
    prefixes = [fakes[0], fakes[1], fakes[2] + fakes[6], fakes[3], fakes[4] + fakes[5]]
    data = b"".join(f + w for f, w in zip(prefixes, wires, strict=True))
    out, parser = _feed_all(data)
    assert out == records
    assert parser.stats.rejected_headers >= len(fakes)
    _assert_accounted(parser, out, len(data))


@pytest.mark.parametrize(
    ("header_size", "payload_size"), [(0, 100), (1000, 100), (68, 1 << 31), (63, 0), (68, MAX_PAVE_PAYLOAD_SIZE + 1)]
)
def test_implausible_header_resyncs(
    wires: list[bytes], records: list[PaveRecord], header_size: int, payload_size: int
) -> None:
    bad = bytearray(wires[2])
    struct.pack_into("<HI", bad, 6, header_size, payload_size)
    data = wires[0] + wires[1] + bytes(bad) + wires[3] + wires[4]
    out, parser = _feed_all(data)
    assert out == [records[0], records[1], records[3], records[4]]
    assert parser.stats.rejected_headers == 1
    assert parser.stats.resyncs == 1
    assert parser.stats.garbage_bytes == len(bad)
    with pytest.raises(PaveError):
        parse_record(bytes(bad))


def test_truncated_at_every_offset(capture: bytes, records: list[PaveRecord]) -> None:
    ends = []
    end = 0
    for r in records:
        end += _wire_size(r)
        ends.append(end)
    view = memoryview(capture)
    for cut in range(len(capture) + 1):
        parser = PaveStreamParser()
        out = parser.feed(view[:cut])
        complete = sum(1 for e in ends if e <= cut)
        assert out == records[:complete]
        assert parser.stats.garbage_bytes == 0
        assert parser.buffered == cut - (ends[complete - 1] if complete else 0)
        if cut < ends[0]:
            with pytest.raises(PaveError):
                parse_record(view[:cut])


def test_reset_drops_a_partial_record(capture: bytes, records: list[PaveRecord]) -> None:
    parser = PaveStreamParser()
    assert parser.feed(capture[:5000]) == []
    parser.reset()
    assert parser.stats.garbage_bytes == 5000
    assert parser.feed(capture) == records


def test_flipped_header_bytes_never_raise_and_recover(capture: bytes, records: list[PaveRecord]) -> None:
    """Flip each header byte of each record: no exception, every byte accounted for, and the records of a
    clean stream that follows come out again within MAX_PAVE_PAYLOAD_SIZE bytes (no hang)."""
    offsets = []
    pos = 0
    for r in records:
        offsets.append(pos)
        pos += _wire_size(r)
    clean_copies_needed = MAX_PAVE_PAYLOAD_SIZE // len(capture) + 2
    for k, base in enumerate(offsets):
        for byte in range(68):
            for mask in (0x01, 0x80, 0xFF):
                data = bytearray(capture)
                data[base + byte] ^= mask
                parser = PaveStreamParser()
                out = parser.feed(bytes(data))
                _assert_accounted(parser, out, len(data))
                assert out[:k] == records[:k]  # records before the damaged one are untouched
                if byte < 4:  # damaged signature: only that record is lost
                    assert out == records[:k] + records[k + 1 :]
                if mask == 0xFF and k == 0:
                    tail: list[PaveRecord] = []
                    for _ in range(clean_copies_needed):
                        tail = parser.feed(capture)
                        if tail == records:
                            break
                    assert tail == records, f"no recovery after flipping byte {byte}"


def test_advertisement_record_has_no_payload(wires: list[bytes], records: list[PaveRecord]) -> None:
    advert = build_record(
        b"\x00" * 5000,  # announced size; the bytes are not sent
        frame_type=FrameType.IDR,
        frame_number=7,
        timestamp_ms=1234,
        header_size=68,
        control=PaveControl.ADVERTISEMENT,
    )
    assert len(advert) == 68
    data = wires[0] + advert + b"".join(wires[1:])
    out, parser = _feed_all(data, chunk=7)
    assert parser.stats.advertisements == 1
    assert parser.stats.records == RECORD_COUNT + 1
    ad = out[1]
    assert ad.is_advertisement
    assert ad.payload == b""
    assert ad.header.payload_size == ad.header.advertised_size == 5000
    assert [r for r in out if not r.is_advertisement] == records
    record, size = parse_record(advert)
    assert size == 68
    assert record == ad


# --- property tests -------------------------------------------------------------------------------------

_PROPERTY_SETTINGS = settings(
    max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large]
)


@st.composite
def _header_like(draw: st.DrawFn) -> bytes:
    """A "PaVE" signature followed by boundary-value sizes, any control byte and a short tail."""
    header_size = draw(st.sampled_from((0, 63, 64, 68, 128, 129, 1000)))
    payload_size = draw(st.sampled_from((0, 1, 10, 300, MAX_PAVE_PAYLOAD_SIZE + 1, 1 << 31, 0xFFFFFFFF)))
    control = draw(st.integers(0, 255))
    head = PAVE_SIGNATURE + bytes([2, 4]) + struct.pack("<HI", header_size, payload_size)
    return head + draw(st.binary(min_size=19, max_size=19)) + bytes([control]) + draw(st.binary(max_size=100))


@st.composite
def _pave_like_streams(draw: st.DrawFn) -> bytes:
    parts = draw(
        st.lists(
            st.one_of(
                st.binary(max_size=200),
                st.sampled_from((b"P", b"Pa", b"PaV", PAVE_SIGNATURE)),
                _header_like(),
            ),
            max_size=20,
        )
    )
    return b"".join(parts)


def _chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in itertools.pairwise(points)]


def _check_parse_record(data: bytes) -> None:
    """parse_record at the start of data and at every signature in it: a record or PaveError, nothing else."""
    starts = {0}
    i = data.find(PAVE_SIGNATURE)
    while i >= 0:
        starts.add(i)
        i = data.find(PAVE_SIGNATURE, i + 1)
    for start in starts:
        try:
            record, size = parse_record(data[start:])
        except PaveError:
            continue
        assert record.header.header_size + len(record.payload) == size <= len(data) - start
        assert record.pack() == data[start : start + size]


def _check_stream(data: bytes, chunks: list[bytes]) -> None:
    parser = PaveStreamParser()
    out: list[PaveRecord] = []
    for chunk in chunks:
        out += parser.feed(chunk)
    _assert_accounted(parser, out, len(data))
    assert parser.stats.records == len(out)
    for record in out:  # whatever came out is a well-formed record that round-trips
        assert parse_record(record.pack()) == (record, _wire_size(record))
    _check_parse_record(data)


@_PROPERTY_SETTINGS
@given(data=st.one_of(st.binary(max_size=3000), _pave_like_streams()), cuts=st.lists(st.integers(0, 4000)))
def test_random_streams_never_raise(data: bytes, cuts: list[int]) -> None:
    _check_stream(data, _chunked(data, cuts))


def test_seeded_random_streams_never_raise(wires: list[bytes]) -> None:
    """Thousands more streams than hypothesis can generate in the time budget: random bytes, signature
    prefixes, boundary-size headers and slices of real records, spliced at random and fed in random chunks."""
    rng = random.Random(20150601)
    pieces = (b"P", b"Pa", b"PaV", PAVE_SIGNATURE, PAVE_SIGNATURE + bytes(8))
    for _ in range(4000):
        parts = []
        for _ in range(rng.randint(0, 12)):
            kind = rng.randrange(4)
            if kind == 0:
                parts.append(rng.randbytes(rng.randint(0, 300)))
            elif kind == 1:
                parts.append(rng.choice(pieces))
            elif kind == 2:
                head = (
                    PAVE_SIGNATURE
                    + rng.randbytes(2)
                    + struct.pack("<HI", rng.choice((0, 63, 64, 68, 128, 129, 65535)), rng.choice((0, 1, 50, 1 << 31)))
                )
                parts.append(head + rng.randbytes(rng.randint(0, 200)))
            else:
                wire = rng.choice(wires)
                a = rng.randrange(len(wire))
                parts.append(wire[a : a + rng.randint(1, 400)] if rng.random() < 0.7 else wire)
        data = b"".join(parts)
        cuts = sorted(rng.randrange(len(data) + 1) for _ in range(rng.randint(0, 6))) if data else []
        _check_stream(data, _chunked(data, cuts))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    mutations=st.lists(st.tuples(st.integers(0, 24970), st.integers(0, 255)), min_size=1, max_size=12),
    cuts=st.lists(st.integers(0, 25000), max_size=8),
)
def test_mutated_capture_never_raises(capture: bytes, mutations: list[tuple[int, int]], cuts: list[int]) -> None:
    data = bytearray(capture)
    for offset, value in mutations:
        data[offset % len(data)] = value
    mutated = bytes(data)
    parser = PaveStreamParser()
    out: list[PaveRecord] = []
    for chunk in _chunked(mutated, cuts):
        out += parser.feed(chunk)
    _assert_accounted(parser, out, len(mutated))
    _check_parse_record(mutated)
