"""The mission's map initialisation (services/ops/mission.py `init_map`): refusals are asked again after a pause
with the same baseline, failed manoeuvres with a longer one (10, 30, 50, 70 cm; once a failure said the scene is too
far for the move, at least 80 cm, then 1 m alternately left and right), and the last reply is returned."""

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
        OpsReply(verb="init", ok=False, message="map initialisation failed at the second keyframe: too few points"),
        OpsReply(verb="init", ok=False, message="map initialisation failed at the second keyframe: too few points"),
    ])  # fmt: skip
    seen: list[OpsReply] = []
    last = mission.init_map(bus, seen.append, attempts=3)
    assert [r.baseline_m for r in bus.requests] == [None, None, pytest.approx(0.3)]
    assert len(seen) == 3 and last is seen[-1] and not last.ok


FAR = (
    "map initialisation failed at the second keyframe: ops/keyframe unanswered or refused (the images do not fix the "
    "direction of the move: +-2.8 deg (1 sigma) > 1.5 deg from 192 inliers, median parallax 0.76 deg (the scene is "
    "too far for this baseline, or its texture too sparse); move farther between the keyframes)"
)


def test_a_far_scene_failure_jumps_to_the_long_baselines(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mission, "INIT_RETRY_PAUSE_S", 0.0)
    bus = FakeBus([
        OpsReply(verb="init", ok=False, message=FAR),
        OpsReply(verb="init", ok=False, message="map initialisation failed: too few correspondences tracked"),
        OpsReply(verb="init", ok=False, message="map initialisation failed: too little parallax: median 0.30 deg"),
        OpsReply(verb="init", ok=False, message=FAR),
    ])  # fmt: skip
    last = mission.init_map(bus, lambda r: None)
    assert mission.INIT_ATTEMPTS == 4
    # 10 cm (the control's default), then >= 80 cm after the far-scene failure (the plain schedule says 30 and 50
    # cm), then 1 m after the second one, to the left (back past the start); never beyond the control's 1 m limit.
    assert [r.baseline_m for r in bus.requests] == [None, pytest.approx(0.8), pytest.approx(0.8), pytest.approx(-1.0)]
    assert last.message == FAR


def test_the_baseline_schedule() -> None:
    assert mission.next_init_baseline_m(0, 0) is None
    assert [mission.next_init_baseline_m(n, 0) for n in (1, 2, 3)] == [pytest.approx(x) for x in (0.3, 0.5, 0.7)]
    assert mission.next_init_baseline_m(1, 1) == pytest.approx(0.8)
    assert mission.next_init_baseline_m(3, 2) == pytest.approx(-1.0)
    assert mission.next_init_baseline_m(3, 3) == pytest.approx(1.0)
    assert mission.next_init_baseline_m(9, 0) == pytest.approx(1.0)  # capped at the control's limit
