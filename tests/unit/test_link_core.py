"""LinkCore (services/link/core.py) driven by scripted navdata bytes and tick times, no sockets or bus: the
bootstrap and CONFIG/ack handshake, AT sequence numbers, REF/PCMD content and command freshness, COMWDG,
one-shots, navdata sequence checks, bad packets, the trigger timer and wait_for."""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections.abc import Callable, Iterable

import pytest

from schemas.control_command import ControlCommand
from services.link import navdata as nd
from services.link.at import REF_BASE, REF_SELECT_EMERGENCY, REF_START_TAKEOFF, AtCommand, parse_at_datagram
from services.link.config import DEFAULT_DEMO_OPTIONS, DEFAULT_DRONE_CONFIG, LinkConfig
from services.link.core import LinkCore

MS = 1_000_000
S = 1_000_000_000
T0 = 1_700_000_000 * S  # a realistic bus clock (time.time_ns())
S_ = nd.ArdroneState
BOOT_STATE = 0x4F800C10  # real bootstrap state word from the spec
LANDED_DEMO = S_.NAVDATA_DEMO | S_.ACQ_THREAD_ON | S_.NAVDATA_THREAD_ON | S_.VIDEO_THREAD_ON | S_.ATCODEC_THREAD_ON
REF_LAND, REF_TAKEOFF, REF_EMERGENCY = 290717696, 290718208, 290717952
MDEG = math.pi / 180_000.0


# --- helpers ----------------------------------------------------------------------------------------------------


def demo_option(major: int = nd.CtrlStateMajor.LANDED, minor: int = 0, battery: int = 80, theta: float = 0.0) -> bytes:
    return nd.Demo(
        ctrl_state=(major << 16) | minor,
        vbat_flying_percentage=battery,
        theta=theta,
        phi=0.0,
        psi=0.0,
        altitude=0,
        vx=0.0,
        vy=0.0,
        vz=0.0,
        num_frames=0,
        detection_raw=bytes(104),
    ).pack()


def packet(
    seq: int,
    state: int = LANDED_DEMO,
    drone_s: float | None = 100.0,
    major: int = nd.CtrlStateMajor.LANDED,
    battery: int = 80,
    theta: float = 0.0,
) -> bytes:
    options = [demo_option(major=major, battery=battery, theta=theta)]
    if drone_s is not None:
        whole = int(drone_s)
        options.append(nd.Time.from_parts(whole % 2048, round((drone_s - whole) * 1e6)).pack())
    return nd.build_packet(state, seq, 0, options)


def commands(datagrams: Iterable[bytes]) -> list[AtCommand]:
    out: list[AtCommand] = []
    for dgram in datagrams:
        assert len(dgram) <= 1024
        parsed = parse_at_datagram(dgram)
        assert parsed.malformed == 0, dgram
        out.extend(parsed.commands)
    return out


def named(cmds: list[AtCommand], name: str) -> list[AtCommand]:
    return [c for c in cmds if c.name == name]


def only(cmds: list[AtCommand], name: str) -> AtCommand:
    found = named(cmds, name)
    assert len(found) == 1, f"expected one AT*{name} in {cmds}"
    return found[0]


def configs_of(cmds: list[AtCommand]) -> list[tuple[str | int, ...]]:
    return [c.args for c in named(cmds, "CONFIG")]


def is_ack(cmd: AtCommand) -> bool:
    return cmd.name == "CTRL" and cmd.args == (5, 0)


class FakeDrone:
    """The drone side of the handshake, enough for LinkCore: CONFIG sets bit 6 (and leaves bootstrap),
    AT*CTRL=5 clears bit 6; every packet gets the next sequence number."""

    def __init__(self, seq: int = 1) -> None:
        self.bootstrap = True
        self.demo = True
        self.ack = False
        self.seq = seq
        self.configs: list[tuple[str | int, ...]] = []

    def receive(self, cmds: list[AtCommand]) -> None:
        for c in cmds:
            if c.name == "CONFIG":
                self.configs.append(c.args)
                if c.args[0] == "general:navdata_demo":
                    self.bootstrap = False
                    self.demo = c.args[1] == "TRUE"
                self.ack = True
            elif is_ack(c):
                self.ack = False

    def packet(self) -> bytes:
        self.seq += 1
        state = int(S_.ACQ_THREAD_ON | S_.NAVDATA_THREAD_ON)
        if self.ack:
            state |= S_.COMMAND_ACK
        if self.bootstrap:
            return nd.build_bootstrap_packet(state | S_.NAVDATA_BOOTSTRAP, self.seq)
        if self.demo:
            state |= S_.NAVDATA_DEMO
        return packet(self.seq, state)


def run_handshake(core: LinkCore, drone: FakeDrone, ticks: int = 60) -> list[list[AtCommand]]:
    """Alternate drone packet and link tick (33 ms apart); return every tick's commands."""
    history = []
    now = T0
    for _ in range(ticks):
        core.on_navdata(drone.packet(), now)
        now += 33 * MS
        cmds = commands(core.tick(now))
        drone.receive(cmds)
        history.append(cmds)
    return history


@pytest.fixture
def core() -> LinkCore:
    return LinkCore(LinkConfig())


def seen_landed(core: LinkCore) -> LinkCore:
    """Feed one landed packet: before the first navdata the core sends no REF at all."""
    core.on_navdata(packet(1), T0 - 10 * MS)
    return core


# --- handshake --------------------------------------------------------------------------------------------------


def test_bootstrap_first_tick_sends_navdata_demo_true(core: LinkCore) -> None:
    assert core.on_navdata(nd.build_bootstrap_packet(BOOT_STATE, 1), T0) is None
    assert core.navdata_mode == "bootstrap"
    cmds = commands(core.tick(T0 + 10 * MS))
    assert configs_of(cmds) == [("general:navdata_demo", "TRUE")]
    assert cmds[0].name == "CONFIG"  # the handshake goes first
    assert not any(is_ack(c) for c in cmds)


def test_no_tick_sends_config_before_the_first_navdata(core: LinkCore) -> None:
    cmds = commands(core.tick(T0))
    assert named(cmds, "CONFIG") == [] and named(cmds, "CTRL") == []
    assert core.config_pending == 0


def test_handshake_step_by_step(core: LinkCore) -> None:
    core.on_navdata(nd.build_bootstrap_packet(BOOT_STATE, 1), T0)
    assert configs_of(commands(core.tick(T0 + 10 * MS))) == [("general:navdata_demo", "TRUE")]
    # Still bootstrap, no ack: nothing new, no ack clear.
    core.on_navdata(nd.build_bootstrap_packet(BOOT_STATE, 2), T0 + 20 * MS)
    for k in range(3):
        cmds = commands(core.tick(T0 + (30 + 10 * k) * MS))
        assert named(cmds, "CONFIG") == [] and named(cmds, "CTRL") == []
    # The drone acks (bit 6) and leaves bootstrap: the link clears the ack, sends no CONFIG.
    core.on_navdata(packet(3, LANDED_DEMO | S_.COMMAND_ACK), T0 + 70 * MS)
    assert core.navdata_mode == "demo"
    assert core.counters.configs_acked == 1
    for k in range(2):  # CTRL 5 repeats while bit 6 stays up
        cmds = commands(core.tick(T0 + (80 + 10 * k) * MS))
        assert named(cmds, "CONFIG") == []
        assert [c.args for c in named(cmds, "CTRL")] == [(5, 0)]
        core.on_navdata(packet(4 + k, LANDED_DEMO | S_.COMMAND_ACK), T0 + (85 + 10 * k) * MS)
    # Bit 6 drops: the next CONFIG goes, and no further CTRL.
    core.on_navdata(packet(10, LANDED_DEMO), T0 + 100 * MS)
    cmds = commands(core.tick(T0 + 110 * MS))
    assert configs_of(cmds) == [("general:navdata_options", str(DEFAULT_DEMO_OPTIONS))]
    assert named(cmds, "CTRL") == []
    assert core.counters.configs_acked == 1


def test_whole_demo_handshake_in_order(core: LinkCore) -> None:
    drone = FakeDrone()
    history = run_handshake(core, drone)
    expected = [
        ("general:navdata_demo", "TRUE"),
        ("general:navdata_options", str(DEFAULT_DEMO_OPTIONS)),
        *DEFAULT_DRONE_CONFIG.items(),
    ]
    sent = [args for cmds in history for args in configs_of(cmds)]
    assert sent == expected
    assert drone.configs == expected
    assert core.config_pending == 0
    assert core.counters.configs_acked == len(expected)
    assert core.counters.config_resends == 0
    assert not drone.ack  # the last ack was cleared too
    # Each CONFIG is followed (after its ack) by CTRL 5 before the next CONFIG.
    flat = [c for cmds in history for c in cmds if c.name in ("CONFIG", "CTRL")]
    for first, second in itertools.pairwise(flat):
        if first.name == "CONFIG":
            assert is_ack(second)
    # Once done, the link stays quiet: no CONFIG, no CTRL.
    assert all(named(cmds, "CONFIG") == [] and named(cmds, "CTRL") == [] for cmds in history[-10:])


def test_full_mode_handshake_sends_false_and_no_navdata_options() -> None:
    core = LinkCore(LinkConfig(navdata_mode="full"))
    drone = FakeDrone()
    history = run_handshake(core, drone)
    sent = [args for cmds in history for args in configs_of(cmds)]
    assert sent == [("general:navdata_demo", "FALSE"), *DEFAULT_DRONE_CONFIG.items()]
    assert not any(args[0] == "general:navdata_options" for args in sent)
    assert core.navdata_mode == "full"


def test_custom_drone_config_sent_in_order() -> None:
    cfg = LinkConfig(drone_config={"video:video_channel": "1", "control:altitude_max": "2000"})
    core = LinkCore(cfg)
    history = run_handshake(core, FakeDrone(), ticks=30)
    sent = [args for cmds in history for args in configs_of(cmds)]
    assert sent[2:] == [("video:video_channel", "1"), ("control:altitude_max", "2000")]


def test_config_without_ack_is_resent_after_the_timeout(core: LinkCore) -> None:
    core.on_navdata(nd.build_bootstrap_packet(BOOT_STATE, 1), T0)
    first = only(commands(core.tick(T0)), "CONFIG")
    timeout_ns = int(core.cfg.config_ack_timeout_s * S)
    core.on_navdata(nd.build_bootstrap_packet(BOOT_STATE, 2), T0 + timeout_ns // 2)
    assert named(commands(core.tick(T0 + timeout_ns)), "CONFIG") == []  # not yet (needs > timeout)
    again = only(commands(core.tick(T0 + timeout_ns + MS)), "CONFIG")
    assert again.args == first.args == ("general:navdata_demo", "TRUE")
    assert again.seq > first.seq
    assert core.counters.config_resends == 1
    # The resend restarts the timer.
    assert named(commands(core.tick(T0 + timeout_ns + 2 * MS)), "CONFIG") == []
    assert only(commands(core.tick(T0 + 2 * timeout_ns + 3 * MS)), "CONFIG").args == first.args
    assert core.counters.config_resends == 2


def test_config_ids_precede_every_config_and_resend() -> None:
    ids = ("0a1b2c3d", "00000000", "DEADBEEF")
    core = LinkCore(LinkConfig(config_ids=ids))
    history = run_handshake(core, FakeDrone(), ticks=40)
    for cmds in history:
        for i, c in enumerate(cmds):
            if c.name == "CONFIG":
                assert i > 0 and cmds[i - 1].name == "CONFIG_IDS" and cmds[i - 1].args == ids
    assert sum(len(named(cmds, "CONFIG_IDS")) for cmds in history) == 2 + len(DEFAULT_DRONE_CONFIG)
    core2 = LinkCore(LinkConfig(config_ids=ids))
    core2.on_navdata(nd.build_bootstrap_packet(BOOT_STATE, 1), T0)
    core2.tick(T0)
    resent = commands(core2.tick(T0 + 2 * S))
    assert [c.name for c in resent[:2]] == ["CONFIG_IDS", "CONFIG"]


def test_leftover_ack_bit_is_cleared_before_any_config(core: LinkCore) -> None:
    core.on_navdata(nd.build_bootstrap_packet(BOOT_STATE | S_.COMMAND_ACK, 1), T0)
    cmds = commands(core.tick(T0 + MS))
    assert named(cmds, "CONFIG") == []
    assert [c.args for c in named(cmds, "CTRL")] == [(5, 0)]
    core.on_navdata(nd.build_bootstrap_packet(BOOT_STATE, 2), T0 + 2 * MS)
    assert configs_of(commands(core.tick(T0 + 3 * MS))) == [("general:navdata_demo", "TRUE")]
    assert core.counters.configs_acked == 0


def test_drone_reboot_back_to_bootstrap_restarts_the_handshake(core: LinkCore) -> None:
    drone = FakeDrone()
    run_handshake(core, drone, ticks=40)
    assert core.config_pending == 0
    # Reboot: silence, re-trigger, bootstrap packets again from sequence 1.
    core.mark_triggered(T0)
    core.mark_triggered(T0 + 5 * S)
    fresh = FakeDrone(seq=0)
    history = []
    now = T0 + 5 * S
    for _ in range(40):
        core.on_navdata(fresh.packet(), now)
        now += 33 * MS
        cmds = commands(core.tick(now))
        fresh.receive(cmds)
        history.append(cmds)
    sent = [args for cmds in history for args in configs_of(cmds)]
    assert sent[0] == ("general:navdata_demo", "TRUE")
    assert len(sent) == 2 + len(DEFAULT_DRONE_CONFIG)


# --- every tick -------------------------------------------------------------------------------------------------


def test_every_tick_has_one_ref_and_one_pcmd_and_sequences_strictly_increase(core: LinkCore) -> None:
    drone = FakeDrone()
    history = run_handshake(core, drone, ticks=20)
    core.send_ftrim()
    core.on_navdata(packet(500, LANDED_DEMO | S_.COM_WATCHDOG), T0 + 10 * S)
    history.append(commands(core.tick(T0 + 10 * S)))
    history.append(commands(core.tick(T0 + 11 * S)))
    seqs: list[int] = []
    for cmds in history:
        only(cmds, "REF")
        only(cmds, "PCMD")
        seqs.extend(c.seq for c in cmds)
    assert seqs[0] == 1
    assert all(b == a + 1 for a, b in itertools.pairwise(seqs)), seqs
    assert core.counters.datagrams_sent == len(history)


def test_ref_land_takeoff_and_back(core: LinkCore) -> None:
    seen_landed(core)
    assert only(commands(core.tick(T0)), "REF").args == (REF_LAND,)
    core.set_takeoff(True)
    assert only(commands(core.tick(T0 + 30 * MS)), "REF").args == (REF_TAKEOFF,)
    assert only(commands(core.tick(T0 + 60 * MS)), "REF").args == (REF_TAKEOFF,)
    core.set_takeoff(False)
    assert only(commands(core.tick(T0 + 90 * MS)), "REF").args == (REF_LAND,)
    assert (REF_LAND, REF_TAKEOFF, REF_EMERGENCY) == (
        REF_BASE,
        REF_BASE | REF_START_TAKEOFF,
        REF_BASE | REF_SELECT_EMERGENCY,
    )


@pytest.mark.parametrize("n_ticks", [1, 5, 7])
def test_emergency_bit_for_exactly_emergency_ticks(n_ticks: int) -> None:
    core = LinkCore(LinkConfig(emergency_ticks=n_ticks))
    core.on_navdata(packet(1), T0 - 10 * MS)
    core.set_takeoff(True)
    core.set_command(ControlCommand(hover=False, roll=0.5, t_sample_ns=T0), T0)
    core.trigger_emergency()
    refs = []
    pcmds = []
    for k in range(n_ticks + 4):
        cmds = commands(core.tick(T0 + k * MS))
        refs.append(only(cmds, "REF").args[0])
        pcmds.append(only(cmds, "PCMD").args)
    assert refs == [REF_EMERGENCY] * n_ticks + [REF_LAND] * 4  # take-off cleared too
    assert all(args == (0, 0, 0, 0, 0) for args in pcmds)  # the motion command was dropped


def test_takeoff_request_during_the_emergency_ticks_does_not_set_start() -> None:
    core = seen_landed(LinkCore(LinkConfig(emergency_ticks=3)))
    core.trigger_emergency()
    core.set_takeoff(True)  # e.g. a racing ops request
    refs = [only(commands(core.tick(T0 + k * MS)), "REF").args[0] for k in range(5)]
    assert refs == [REF_EMERGENCY] * 3 + [REF_TAKEOFF] * 2


def test_second_emergency_request_makes_its_own_edge() -> None:
    core = seen_landed(LinkCore(LinkConfig(emergency_ticks=3)))
    core.trigger_emergency()
    first = [only(commands(core.tick(T0 + k * MS)), "REF").args[0] for k in range(2)]
    core.trigger_emergency()  # while the SELECT bit is still high
    rest = [only(commands(core.tick(T0 + (2 + k) * MS)), "REF").args[0] for k in range(6)]
    assert first == [REF_EMERGENCY] * 2
    assert rest == [REF_LAND] + [REF_EMERGENCY] * 3 + [REF_LAND] * 2
    # After the bit went low again no gap is needed.
    core.trigger_emergency()
    assert only(commands(core.tick(T0 + 10 * MS)), "REF").args[0] == REF_EMERGENCY


def test_emergency_request_right_after_the_last_select_tick_still_gets_a_gap() -> None:
    core = seen_landed(LinkCore(LinkConfig(emergency_ticks=2)))
    core.trigger_emergency()
    assert [only(commands(core.tick(T0 + k * MS)), "REF").args[0] for k in range(2)] == [REF_EMERGENCY] * 2
    core.trigger_emergency()  # the plan is used up but the last REF had SELECT high
    refs = [only(commands(core.tick(T0 + (2 + k) * MS)), "REF").args[0] for k in range(4)]
    assert refs == [REF_LAND, REF_EMERGENCY, REF_EMERGENCY, REF_LAND]


# --- PCMD -------------------------------------------------------------------------------------------------------


def pcmd_of(core: LinkCore, now_ns: int) -> AtCommand:
    return only(commands(core.tick(now_ns)), "PCMD")


def decoded(cmd: AtCommand) -> tuple[int, float, float, float, float]:
    return (cmd.int_arg(0), cmd.float_arg(1), cmd.float_arg(2), cmd.float_arg(3), cmd.float_arg(4))


def test_no_command_means_hover(core: LinkCore) -> None:
    assert pcmd_of(core, T0).args == (0, 0, 0, 0, 0)
    assert core.counters.hover_fallbacks == 0


def test_fresh_command_becomes_progressive_pcmd_with_drone_signs(core: LinkCore) -> None:
    cmd = ControlCommand(hover=False, roll=0.25, pitch=0.5, yaw_rate=-0.75, vz=0.125, t_sample_ns=T0, ttl_ms=500)
    core.set_command(cmd, T0 + MS)
    pcmd = pcmd_of(core, T0 + 20 * MS)
    # roll same sign, pitch negated (nose down = forward is PCMD pitch < 0), gaz = vz, yaw negated (PCMD cw > 0).
    assert decoded(pcmd) == (1, 0.25, -0.5, 0.125, 0.75)
    # Repeated while fresh.
    assert decoded(pcmd_of(core, T0 + 100 * MS)) == (1, 0.25, -0.5, 0.125, 0.75)


@pytest.mark.parametrize(
    ("roll", "pitch", "yaw_rate", "vz"),
    [(-1.0, -1.0, 1.0, -1.0), (0.1, -0.3, 0.7, 0.9), (-0.8, 0.8, -0.2, 0.0)],
)
def test_pcmd_sign_conversion(core: LinkCore, roll: float, pitch: float, yaw_rate: float, vz: float) -> None:
    core.set_command(ControlCommand(hover=False, roll=roll, pitch=pitch, yaw_rate=yaw_rate, vz=vz, t_sample_ns=T0), T0)
    flag, r, p, g, y = decoded(pcmd_of(core, T0 + MS))
    assert flag == 1
    assert r == pytest.approx(roll, abs=1e-7)
    assert p == pytest.approx(-pitch, abs=1e-7)
    assert g == pytest.approx(vz, abs=1e-7)
    assert y == pytest.approx(-yaw_rate, abs=1e-7)


def test_zero_fractions_are_sent_as_plain_zero(core: LinkCore) -> None:
    core.set_command(ControlCommand(hover=False, roll=0.5, t_sample_ns=T0), T0)
    # pitch 0 and yaw 0 negated must not become -0.0 (bit pattern -2147483648) on the wire.
    assert pcmd_of(core, T0 + MS).args == (1, 1056964608, 0, 0, 0)


def test_hover_command_sends_flag_0(core: LinkCore) -> None:
    core.set_command(ControlCommand(hover=True, roll=0.5, t_sample_ns=T0), T0)
    assert pcmd_of(core, T0 + MS).args == (0, 0, 0, 0, 0)
    assert core.counters.hover_fallbacks == 0


def test_command_older_than_the_timeout_hovers_and_never_returns(core: LinkCore) -> None:
    timeout_ns = int(core.cfg.command_timeout_ms * MS)  # 150 ms < ttl 1000 ms
    core.set_command(ControlCommand(hover=False, roll=0.5, t_sample_ns=T0, ttl_ms=1000), T0)
    assert pcmd_of(core, T0 + timeout_ns).int_arg(0) == 1  # exactly at the limit: still fresh
    assert pcmd_of(core, T0 + timeout_ns + 1).args == (0, 0, 0, 0, 0)
    assert core.counters.hover_fallbacks == 1
    # Time going back (or a later tick) never brings the stale command back.
    for now in (T0, T0 + MS, T0 + timeout_ns // 2, T0 + 10 * S):
        assert pcmd_of(core, now).args == (0, 0, 0, 0, 0)
    assert core.counters.hover_fallbacks == 1


def test_ttl_shorter_than_the_timeout_wins(core: LinkCore) -> None:
    core.set_command(ControlCommand(hover=False, pitch=0.5, t_sample_ns=T0, ttl_ms=40), T0)
    assert pcmd_of(core, T0 + 40 * MS).int_arg(0) == 1
    assert pcmd_of(core, T0 + 41 * MS).args == (0, 0, 0, 0, 0)
    assert pcmd_of(core, T0 + 20 * MS).args == (0, 0, 0, 0, 0)


def test_command_sampled_long_ago_is_stale_at_receipt(core: LinkCore) -> None:
    core.set_command(ControlCommand(hover=False, roll=0.5, t_sample_ns=T0 - S), T0)
    assert pcmd_of(core, T0).args == (0, 0, 0, 0, 0)
    assert core.counters.hover_fallbacks == 1


def test_command_from_the_future_still_ages_by_receipt_time(core: LinkCore) -> None:
    core.set_command(ControlCommand(hover=False, roll=0.5, t_sample_ns=T0 + 60 * S, ttl_ms=1000), T0)
    assert pcmd_of(core, T0 + 150 * MS).int_arg(0) == 1
    assert pcmd_of(core, T0 + 151 * MS).args == (0, 0, 0, 0, 0)


def test_new_command_replaces_the_old_one(core: LinkCore) -> None:
    core.set_command(ControlCommand(hover=False, roll=0.5, t_sample_ns=T0), T0)
    core.set_command(ControlCommand(hover=False, roll=-0.25, t_sample_ns=T0 + 30 * MS), T0 + 30 * MS)
    assert decoded(pcmd_of(core, T0 + 40 * MS))[1] == -0.25
    assert pcmd_of(core, T0 + 181 * MS).args == (0, 0, 0, 0, 0)


def test_landing_drops_the_motion_command(core: LinkCore) -> None:
    core.set_takeoff(True)
    core.set_command(ControlCommand(hover=False, roll=0.5, t_sample_ns=T0), T0)
    core.set_takeoff(False)
    assert pcmd_of(core, T0 + MS).args == (0, 0, 0, 0, 0)


# --- COMWDG and one-shots ---------------------------------------------------------------------------------------


def test_comwdg_sent_once_per_packet_with_bit_30(core: LinkCore) -> None:
    core.on_navdata(packet(1), T0)
    assert named(commands(core.tick(T0 + MS)), "COMWDG") == []
    core.on_navdata(packet(2, LANDED_DEMO | S_.COM_WATCHDOG), T0 + 2 * MS)
    wdg = only(commands(core.tick(T0 + 3 * MS)), "COMWDG")
    assert wdg.args == ()
    assert named(commands(core.tick(T0 + 4 * MS)), "COMWDG") == []  # not again without a new packet
    core.on_navdata(packet(3, LANDED_DEMO | S_.COM_WATCHDOG), T0 + 5 * MS)
    core.on_navdata(packet(4, LANDED_DEMO), T0 + 6 * MS)  # bit dropped again before the tick
    assert named(commands(core.tick(T0 + 7 * MS)), "COMWDG") == []


def test_ftrim_and_calib_are_sent_exactly_once(core: LinkCore) -> None:
    core.send_ftrim()
    core.send_calib()
    cmds = commands(core.tick(T0))
    assert only(cmds, "FTRIM").args == ()
    assert only(cmds, "CALIB").args == (0,)
    for k in range(1, 4):
        later = commands(core.tick(T0 + k * MS))
        assert named(later, "FTRIM") == [] and named(later, "CALIB") == []


def test_answered_since_oneshot_needs_a_packet_after_the_send(core: LinkCore) -> None:
    core.on_navdata(packet(1), T0)
    core.send_ftrim()
    assert not core.answered_since_oneshot(core.snapshot)  # queued, not sent
    core.tick(T0 + 10 * MS)
    assert not core.answered_since_oneshot(core.snapshot)  # the snapshot is older than the send
    core.on_navdata(packet(2), T0 + 20 * MS)
    assert core.answered_since_oneshot(core.snapshot)
    core.send_calib()  # a new request starts over
    assert not core.answered_since_oneshot(core.snapshot)


# --- navdata ----------------------------------------------------------------------------------------------------


def test_demo_packet_gives_a_message_and_a_snapshot(core: LinkCore) -> None:
    msg = core.on_navdata(packet(7, LANDED_DEMO, drone_s=100.0, battery=64, theta=2974.0), T0)
    assert msg is not None
    assert msg.sequence == 7
    assert msg.drone_time_s == pytest.approx(100.0)
    assert msg.pitch == pytest.approx(-2974.0 * MDEG)
    # First sample: offset = receipt - drone, minus the configured least latency.
    assert msg.t_sample_ns == T0 - int(core.cfg.navdata_min_latency_ms * MS)
    snap = core.snapshot
    assert (snap.major, snap.battery_pct, snap.bootstrap, snap.receipt_ns) == (nd.CtrlStateMajor.LANDED, 64, False, T0)
    assert snap.pitch_rad == pytest.approx(msg.pitch)
    assert core.counters.navdata_packets == 1
    assert core.connected(T0 + S - 1) and not core.connected(T0 + S)


def test_packet_without_time_option_is_stamped_receipt_minus_min_latency(core: LinkCore) -> None:
    msg = core.on_navdata(packet(1, drone_s=None), T0)
    assert msg is not None and msg.drone_time_s is None
    assert msg.t_sample_ns == T0 - int(core.cfg.navdata_min_latency_ms * MS)


def test_stale_and_duplicate_sequences_are_dropped_and_counted(core: LinkCore) -> None:
    last = 2000
    assert core.on_navdata(packet(last), T0) is not None
    assert core.on_navdata(packet(last), T0 + MS) is None  # duplicate
    assert core.on_navdata(packet(last - 1), T0 + 2 * MS) is None  # older
    assert core.on_navdata(packet(last - core.cfg.stale_sequence_window), T0 + 3 * MS) is None  # at the window edge
    assert core.counters.navdata_stale == 3
    assert core.counters.navdata_packets == 1
    assert core.counters.navdata_resets == 0
    assert core.on_navdata(packet(last + 1), T0 + 4 * MS) is not None
    assert core.counters.navdata_packets == 2


def test_stale_packet_changes_no_state(core: LinkCore) -> None:
    core.on_navdata(packet(10, battery=90), T0)
    core.on_navdata(packet(5, LANDED_DEMO | S_.COM_WATCHDOG | S_.COMMAND_ACK, battery=10), T0 + MS)
    cmds = commands(core.tick(T0 + 2 * MS))
    assert named(cmds, "COMWDG") == [] and named(cmds, "CTRL") == []
    assert core.snapshot.battery_pct == 90
    assert core.snapshot.receipt_ns == T0


def test_big_backwards_jump_is_a_reset(core: LinkCore) -> None:
    core.on_navdata(packet(5000), T0)
    msg = core.on_navdata(packet(3), T0 + MS)
    assert msg is not None and msg.sequence == 3
    assert core.counters.navdata_resets == 1
    assert core.counters.navdata_stale == 0
    assert core.on_navdata(packet(4), T0 + 2 * MS) is not None
    assert core.on_navdata(packet(3), T0 + 3 * MS) is None  # the new counter is checked from there on
    assert core.counters.navdata_resets == 1


def test_retrigger_after_silence_resets_the_expected_sequence(core: LinkCore) -> None:
    core.mark_triggered(T0)
    core.on_navdata(packet(100), T0 + 10 * MS)
    assert core.on_navdata(packet(50), T0 + 20 * MS) is None  # without a re-trigger: stale
    later = T0 + 20 * MS + S
    assert core.needs_trigger(later)
    core.mark_triggered(later)
    assert core.counters.navdata_retriggers == 1
    assert core.on_navdata(packet(50), later + 5 * MS) is not None
    assert core.counters.navdata_resets == 0


BAD_PACKETS: dict[str, Callable[[bytes], bytes]] = {
    "bad checksum": lambda good: good[:20] + bytes([good[20] ^ 0x01]) + good[21:],
    "wrong checksum value": lambda good: good[:-4] + bytes([good[-4] ^ 0x80]) + good[-3:],
    "wrong magic": lambda good: b"\x89" + good[1:],
    "truncated option": lambda good: good[:100],
    "truncated checksum": lambda good: good[:-3],
    "short header": lambda good: good[:15],
    "empty": lambda good: b"",
    "no checksum option": lambda good: good[: -nd.CHECKSUM_OPTION_SIZE],
}


@pytest.mark.parametrize("damage", list(BAD_PACKETS), ids=list(BAD_PACKETS))
def test_bad_packets_are_counted_and_ignored(core: LinkCore, damage: str) -> None:
    bad = BAD_PACKETS[damage](packet(7, LANDED_DEMO | S_.COM_WATCHDOG))
    assert core.on_navdata(bad, T0) is None
    assert core.counters.navdata_bad == 1
    assert core.counters.navdata_packets == 0
    assert core.counters.last_error.startswith("navdata")
    assert not core.connected(T0)
    assert named(commands(core.tick(T0 + MS)), "COMWDG") == []
    assert core.on_navdata(packet(7), T0 + 2 * MS) is not None  # the sequence was not consumed


def test_packet_with_a_size_zero_terminator_instead_of_checksum_is_rejected(core: LinkCore) -> None:
    raw = nd.build_packet(int(LANDED_DEMO), 1, 0, [demo_option()])[: -nd.CHECKSUM_OPTION_SIZE] + bytes(4)
    assert nd.parse_packet(raw).checksum_ok is None
    assert core.on_navdata(raw, T0) is None
    assert core.counters.navdata_bad == 1


# --- trigger timer ----------------------------------------------------------------------------------------------


def test_needs_trigger_timing(core: LinkCore) -> None:
    period = int(core.cfg.navdata_retrigger_s * S)
    assert core.needs_trigger(T0)
    core.mark_triggered(T0)
    assert not core.needs_trigger(T0)
    assert not core.needs_trigger(T0 + period - 1)
    assert core.needs_trigger(T0 + period)  # no navdata came: trigger again
    core.on_navdata(packet(1), T0 + period // 2)
    assert not core.needs_trigger(T0 + period)  # navdata 0.5 s ago
    assert not core.needs_trigger(T0 + period // 2 + period - 1)
    assert core.needs_trigger(T0 + period // 2 + period)  # silent for the whole period
    assert core.counters.navdata_retriggers == 0


def test_needs_trigger_respects_the_configured_period() -> None:
    core = LinkCore(LinkConfig(navdata_retrigger_s=0.1))
    core.mark_triggered(T0)
    assert not core.needs_trigger(T0 + 99 * MS)
    assert core.needs_trigger(T0 + 100 * MS)


# --- wait_for ---------------------------------------------------------------------------------------------------


def test_wait_for_returns_true_when_a_matching_packet_arrives_from_another_thread(core: LinkCore) -> None:
    started = threading.Event()
    fed_at: list[float] = []

    def feed() -> None:
        started.set()
        core.on_navdata(packet(1, major=nd.CtrlStateMajor.LANDED), T0)
        time.sleep(0.05)
        fed_at.append(time.monotonic())
        core.on_navdata(packet(2, major=nd.CtrlStateMajor.HOVERING), T0 + 30 * MS)

    feeder = threading.Thread(target=feed, daemon=True)
    begin = time.monotonic()
    feeder.start()
    started.wait(1.0)
    assert core.wait_for(lambda snap: snap.major == nd.CtrlStateMajor.HOVERING, timeout_s=5.0)
    done = time.monotonic()
    feeder.join(1.0)
    assert fed_at and done - fed_at[0] < 1.0  # woken by the packet, not by the timeout
    assert done - begin < 2.0
    assert core.snapshot.flying_state


def test_wait_for_times_out_with_false(core: LinkCore) -> None:
    core.on_navdata(packet(1), T0)
    begin = time.monotonic()
    assert not core.wait_for(lambda snap: snap.major == nd.CtrlStateMajor.HOVERING, timeout_s=0.1)
    elapsed = time.monotonic() - begin
    assert 0.09 <= elapsed < 1.0


def test_wait_for_ignores_non_matching_packets_until_timeout(core: LinkCore) -> None:
    stop = threading.Event()

    def feed() -> None:
        seq = 1
        while not stop.is_set():
            core.on_navdata(packet(seq), T0 + seq * MS)
            seq += 1
            time.sleep(0.005)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        begin = time.monotonic()
        assert not core.wait_for(lambda snap: snap.major == nd.CtrlStateMajor.FLYING, timeout_s=0.15)
        assert time.monotonic() - begin >= 0.14
    finally:
        stop.set()
        feeder.join(1.0)
    assert core.counters.navdata_packets > 1


def test_wait_for_already_true_returns_at_once(core: LinkCore) -> None:
    core.on_navdata(packet(1), T0)
    begin = time.monotonic()
    assert core.wait_for(lambda snap: snap.major == nd.CtrlStateMajor.LANDED, timeout_s=5.0)
    assert time.monotonic() - begin < 0.5


def test_no_ref_before_the_first_navdata_and_a_flying_drone_is_kept_flying() -> None:
    """A link (re)started while the drone flies must not send REF land before it knows the drone's state."""
    core = LinkCore(LinkConfig())
    first = commands(core.tick(T0))
    assert named(first, "REF") == [] and only(first, "PCMD").args == (0, 0, 0, 0, 0)
    flying = LANDED_DEMO | S_.FLY
    core.on_navdata(packet(1, state=flying, major=nd.CtrlStateMajor.HOVERING), T0 + 5 * MS)
    assert only(commands(core.tick(T0 + 30 * MS)), "REF").args == (REF_TAKEOFF,)
    # A landed drone at start: REF land, and an emergency still goes out before any navdata.
    landed = LinkCore(LinkConfig())
    landed.on_navdata(packet(1), T0)
    assert only(commands(landed.tick(T0 + 30 * MS)), "REF").args == (REF_LAND,)
    blind = LinkCore(LinkConfig())
    blind.trigger_emergency()
    assert only(commands(blind.tick(T0)), "REF").args == (REF_EMERGENCY,)
