"""services/eval/faults.py's process faults without a stack: which rows apply in which mode, the time a signalled
service is back on the bus (from its liveliness tokens), and the issue's criteria on kill and stop rows."""

from __future__ import annotations

import math

import pytest

from services.eval.faults import PLANS, FaultOptions, FaultRow, _back_s, _judge, _Token, default_faults

S = 1_000_000_000
T0 = 1_700_000_000 * S


def test_vision_rows_need_the_vision_mode() -> None:
    oracle = default_faults("oracle")
    assert {"kill-link", "kill-fusion", "kill-control", "stop-link", "stop-fusion", "stop-control"} <= set(oracle)
    assert not {"kill-vision", "kill-mapper", "stop-vision"} & set(oracle)
    assert {"kill-vision", "kill-mapper", "stop-vision"} <= set(default_faults("vision"))
    assert not any(n.endswith("-sim") for n in PLANS)  # the simulator is the drone: never signalled
    with pytest.raises(ValueError, match=r"kill-mapper.*--mode vision"):
        FaultOptions(faults=("kill-mapper",), mode="oracle")
    FaultOptions(faults=("kill-mapper",), mode="vision")


def test_back_s_from_the_tokens() -> None:
    kill = [_Token(T0 + S // 100, "fusion", False), _Token(T0 + int(1.3 * S), "fusion", True)]
    assert _back_s(kill, T0, T0) == pytest.approx(1.3)
    stop = [_Token(T0 + int(1.1 * S), "fusion", False), _Token(T0 + int(3.4 * S), "fusion", True)]
    assert _back_s(stop, T0, T0 + 3 * S) == pytest.approx(0.4)  # counted from the SIGCONT
    assert _back_s([], T0, T0) == 0.0  # the token never went away
    assert math.isnan(_back_s(kill[:1], T0, T0))  # it never came back
    assert _back_s([_Token(T0 - S, "fusion", False)], T0, T0) == 0.0  # before the fault: not this one


def _row(name: str, **kw: object) -> FaultRow:
    base: dict[str, object] = {"worst_m": 0.05, "recovered_s": 1.0, "detected_by": "token-gone", "restarts": 1}
    base.update(kw)
    return FaultRow(name, **base)  # type: ignore[arg-type]


def test_kill_rows_judged_on_the_restart_and_the_hold() -> None:
    plan = PLANS["kill-fusion"]
    ok = _row("kill-fusion", back_s=1.2, recovered_s=2.5)  # hold back within 2 s of the restart
    _judge(plan, ok)
    assert ok.ok, ok.message
    slow = _row("kill-fusion", back_s=2.4, recovered_s=3.0)
    _judge(plan, slow)
    assert not slow.ok and "restart took 2.40 s" in slow.message
    never = _row("kill-fusion", back_s=1.0, recovered_s=8.0)
    _judge(plan, never)
    assert not never.ok and "hold not resumed" in never.message
    far = _row("kill-fusion", back_s=1.0, worst_m=0.14)
    _judge(plan, far)
    assert not far.ok and "worst 0.140 m > 0.10 m" in far.message


def test_stop_rows_judged_on_detection_hover_and_no_restart() -> None:
    plan = PLANS["stop-fusion"]
    flags = {"token-gone": 1.1, "control-hover": 0.5}
    ok = _row("stop-fusion", back_s=0.3, restarts=0, flags=dict(flags))
    _judge(plan, ok)
    assert ok.ok, ok.message
    restarted = _row("stop-fusion", back_s=0.3, restarts=1, flags=dict(flags))
    _judge(plan, restarted)
    assert not restarted.ok and "restarted 1x" in restarted.message
    unseen = _row("stop-fusion", back_s=0.0, restarts=0, flags={"control-hover": 0.5})
    _judge(plan, unseen)
    assert not unseen.ok and "not seen within the lease" in unseen.message
    no_hover = _row("stop-fusion", back_s=0.3, restarts=0, flags={"token-gone": 1.0})
    _judge(plan, no_hover)
    assert not no_hover.ok and "never fell back to hover" in no_hover.message
