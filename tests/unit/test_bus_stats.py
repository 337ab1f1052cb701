"""BusStats (dronestab/bus.py): undecodable messages are counted per topic and logged once per *kind* of fault —
the same fault with other numbers or values is the same kind; a different fault is logged again."""

from __future__ import annotations

import logging

import msgspec
import pytest

from dronestab.bus import BusStats
from schemas import codec
from schemas.navdata import Navdata


def _error(data: bytes) -> codec.SchemaError:
    with pytest.raises(codec.SchemaError) as info:
        codec.decode(data, Navdata)
    return info.value


def test_bad_messages_are_counted_per_topic_and_logged_once_per_kind(caplog: pytest.LogCaptureFixture) -> None:
    stats = BusStats()
    enc = msgspec.msgpack.encode
    samples = [enc({"schema_version": v}) for v in (2, 7, 9)] + [b"\xc1", b"\xc1\xc1", enc({"t_sample_ns": "x"})]
    with caplog.at_level(logging.WARNING, logger="dronestab.bus"):
        for data in samples:
            stats.count_bad("link/navdata", _error(data))
        stats.count_bad("fusion/state", _error(b"\xc1"))
    assert stats.bad["link/navdata"] == 6 and stats.bad["fusion/state"] == 1
    logged = [r.getMessage() for r in caplog.records]
    # three kinds on link/navdata (wrong version, malformed, wrong field type) + one on fusion/state
    assert len(logged) == 4, logged
    assert sum("schema_version" in m for m in logged) == 1
