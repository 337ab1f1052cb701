"""LinkCore across a WiFi cut (no sockets): navdata goes silent, the link re-triggers by itself and accepts the new
session's sequence, and the first PCMDs after the reconnection never carry a motion command older than
`command_timeout_ms` (the stamp check at send time) — whether it was received before the cut or sampled long ago
and delivered late after it."""

from __future__ import annotations

from schemas.control_command import ControlCommand
from services.link import navdata as nd
from services.link.config import LinkConfig
from services.link.core import LinkCore
from tests.unit.test_link_core import MS, T0, S, commands, only, packet

FLYING = nd.CtrlStateMajor.HOVERING
FLY_STATE = int(nd.ArdroneState.FLY | nd.ArdroneState.NAVDATA_DEMO | nd.ArdroneState.NAVDATA_THREAD_ON)


def pcmd_args(core: LinkCore, now_ns: int) -> tuple[str | int, ...]:
    return only(commands(core.tick(now_ns)), "PCMD").args


def test_no_stale_motion_command_reaches_the_drone_after_a_cut() -> None:
    core = LinkCore(LinkConfig())
    timeout_ns = int(core.cfg.command_timeout_ms * MS)
    core.mark_triggered(T0)
    now = T0
    for seq in range(1, 30):  # flying, navdata at ~30 Hz, a motion command every tick
        now += 33 * MS
        core.on_navdata(packet(seq, FLY_STATE, drone_s=100 + seq * 0.033, major=FLYING), now)
        core.set_command(ControlCommand(hover=False, roll=0.3, t_sample_ns=now, ttl_ms=1000), now)
        assert pcmd_args(core, now + MS)[0] == 1
    cut_start = now
    # The cut: 3 s without navdata. The sender keeps ticking (its datagrams are lost); control, cut off too, sends
    # nothing new. The last command stops going out 150 ms after it was sampled.
    for k in range(1, 91):
        now = cut_start + k * 33 * MS
        args = pcmd_args(core, now)
        assert args[0] == (1 if now - cut_start <= timeout_ns else 0)
        if core.needs_trigger(now):
            core.mark_triggered(now)
    assert not core.connected(now)
    assert core.counters.navdata_retriggers >= 2  # the link asked again by itself (every navdata_retrigger_s)
    # The drone answers the trigger with a fresh navdata session (sequence from 1 again): accepted.
    now += 10 * MS
    assert core.on_navdata(packet(1, FLY_STATE, drone_s=103.2, major=FLYING), now) is not None
    assert core.connected(now)
    # A command sampled before the cut, delivered late (a bus backlog), is too old at send time: hover.
    core.set_command(ControlCommand(hover=False, roll=0.3, t_sample_ns=cut_start, ttl_ms=1000), now)
    assert pcmd_args(core, now + MS) == (0, 0, 0, 0, 0)
    # A fresh command goes out at once; the moment it is older than the timeout, hover again.
    core.set_command(ControlCommand(hover=False, roll=0.3, t_sample_ns=now, ttl_ms=1000), now)
    assert pcmd_args(core, now + MS)[0] == 1
    assert pcmd_args(core, now + timeout_ns + 1) == (0, 0, 0, 0, 0)


def test_a_sender_that_stalls_does_not_resume_with_its_old_command() -> None:
    """The sender thread suspended (SIGSTOP, a long GC pause) for 3 s: the next tick is hover, not the command."""
    core = LinkCore(LinkConfig())
    core.on_navdata(packet(1, FLY_STATE, major=FLYING), T0)
    core.set_command(ControlCommand(hover=False, pitch=-0.2, t_sample_ns=T0, ttl_ms=1000), T0)
    assert pcmd_args(core, T0 + 20 * MS)[0] == 1
    assert pcmd_args(core, T0 + 3 * S) == (0, 0, 0, 0, 0)
    assert core.counters.hover_fallbacks == 1
