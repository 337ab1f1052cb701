"""The mission's map initialisation (services/ops/mission.py `init_map`): refusals are asked again after a pause
with the same baseline, failed manoeuvres with a longer one (1, 2, 3 x 10 cm), and the last reply is returned."""

from __future__ import annotations

from typing import Any

import pytest

from schemas.ops import OpsReply, OpsRequest
from services.ops import mission


class FakeBus:
    service = "mission"

    def __init__(self, replies: list[OpsReply]) -> None:
        self.replies = list(replies)
        self.requests: list[OpsRequest] = []

    def request(self, verb: str, req: OpsRequest, timeout_s: float) -> OpsReply:
        self.requests.append(req)
        return self.replies.pop(0)

    def subscribe_latest(self, key: str, t: Any) -> Any:
        raise AssertionError("init never succeeded: fusion is not watched")


def test_failed_manoeuvres_retry_with_a_longer_baseline_refusals_with_the_same(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mission, "INIT_RETRY_PAUSE_S", 0.0)
    bus = FakeBus([
        OpsReply(verb="init", ok=False, message="refused: the fusion state is 0.33 s old (> 0.30 s)"),
        OpsReply(verb="init", ok=False, message="map initialisation failed: too little parallax"),
        OpsReply(verb="init", ok=False, message="map initialisation failed at the second keyframe: too few points"),
    ])  # fmt: skip
    seen: list[OpsReply] = []
    last = mission.init_map(bus, seen.append, attempts=3)
    assert [r.baseline_m for r in bus.requests] == [None, None, pytest.approx(0.3)]
    assert len(seen) == 3 and last is seen[-1] and not last.ok
