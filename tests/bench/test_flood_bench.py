"""`dronestab bench flood`'s flooder and sink as real processes on a test router (no stack): the sink receives
every message the flooder put, at the asked rate, on keys only `flood/**` matches."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

from dronestab.bench.flood import _result, _role, _wait_ready

pytestmark = pytest.mark.integration


def test_the_sink_counts_every_flood_message(router_endpoint: str, tmp_path: Path) -> None:
    log = tmp_path / "flood.log"
    sink = _role(["sink"], router_endpoint, log)
    try:
        _wait_ready(sink, "the sink")
        flooder = _role(["flooder", "--rate", "2000", "--seconds", "2", "--keys", "7"], router_endpoint, log)
        _wait_ready(flooder, "the flooder")
        sent = _result(flooder, 30.0)
    finally:
        sink.send_signal(signal.SIGTERM)
    got = _result(sink, 15.0)
    assert 3900 <= sent["sent"] <= 4000 and sent["rate_hz"] == pytest.approx(2000, rel=0.05)
    assert got["received"] == sent["sent"]
