"""`dronestab eval faults`, short: each test flies one fault experiment on the real stack (simulator on the wire
protocol, link, fusion, control as processes, the oracle pose) and checks it against ground truth — navdata loss:
the hold continues; WiFi cut: the link reconnects by itself and no motion command older than 150 ms
reaches the drone afterwards; garbage on every bus key: every service survives, counts it and the hold goes on;
fusion killed (under the supervisor): restarted within 2 s, the hold resumes; fusion stopped 3 s: control hovers
within ~1.5 s, the supervisor leaves it running, the hold resumes after SIGCONT. About 30 s each: marked slow."""

from __future__ import annotations

import dataclasses
import math

import pytest

from services.eval.faults import PLANS, FaultOptions, Plan, _fault, run_fault

pytestmark = [pytest.mark.integration, pytest.mark.slow]

QUICK = FaultOptions(settle_s=3.0, observe_scale=0.5)


def short(name: str, **changes: object) -> Plan:
    return dataclasses.replace(PLANS[name], **changes)  # type: ignore[arg-type]


def test_navdata_loss_the_hold_continues(tmp_path) -> None:
    plan = short("navdata-loss", steps=(_fault(0, "navdata-loss", 4.0, probability=0.2),), window_s=4.0)
    row = run_fault(plan, QUICK, tmp_path)
    assert row.services_alive, row.message
    assert row.lost.get("sim_navdata_dropped", 0) > 100  # ~20 % of 4 s at 200 Hz really went missing
    assert row.recovered_s <= 2.0, row  # control held in its own loop through it
    # The 5 cm is judged by `eval faults` (its table); here, on a machine loaded by the other tests, the hold
    # must stay within 10 cm of its point, the same order as it wanders without a fault.
    assert row.worst_m <= 0.10, row


def test_wifi_cut_the_link_reconnects_and_no_stale_command_reaches_the_drone(tmp_path) -> None:
    row = run_fault(PLANS["wifi-cut"], QUICK, tmp_path)
    assert row.services_alive, row.message
    assert row.lost.get("sim_uplink_dropped", 0) > 50 and row.lost.get("sim_navdata_dropped", 0) > 300
    assert "LOST_COM" in row.drone_did  # the firmware hovered on its own
    assert math.isfinite(row.reconnect_s) and row.reconnect_s < 2.0, row
    assert row.pcmds_after > 20  # our loop flew again after the cut ...
    assert row.stale_commands == 0, row  # ... and never with a command older than 150 ms
    assert row.unmatched_pcmds <= row.pcmds_after // 10, row  # nearly every PCMD was traced to its command


def test_garbage_on_every_bus_key_no_service_dies(tmp_path) -> None:
    plan = short("garbage-bus", steps=(dataclasses.replace(PLANS["garbage-bus"].steps[0], duration_s=3.0),),
                 window_s=3.0)  # fmt: skip
    row = run_fault(plan, QUICK, tmp_path)
    assert row.services_alive, row.message
    assert row.lost["bus_garbage_sent"] > 500
    assert row.lost.get("link_commands_rejected", 0) > 0  # counted in link/status
    assert row.lost.get("bus_bad_kinds_logged", 0) >= 4  # logged (once per topic and kind) by the services
    assert row.ok, row.message


def test_sigkill_of_fusion_restarted_within_2s_and_the_hold_resumes(tmp_path) -> None:
    row = run_fault(PLANS["kill-fusion"], QUICK, tmp_path)
    assert row.services_alive, row.message
    assert row.restarts == 1 and "restarted it 1x" in row.supervisor, row  # by the supervisor
    assert row.flags.get("token-gone", math.inf) <= 1.5, row  # the bus saw it die
    assert row.back_s <= 2.0, row  # its new process's token
    # control left fusion's loop on the old state: it coasted on navdata (services/control/coast.py)
    assert "control-hover" in row.flags and "hovering (coasting on navdata)" in row.drone_did, row
    assert row.recovered_s <= row.back_s + 2.0, row  # and flew its hold again on the new fusion's states
    assert row.worst_m <= 0.10, row


def test_sigstop_of_fusion_control_hovers_and_resumes_after_sigcont(tmp_path) -> None:
    row = run_fault(PLANS["stop-fusion"], QUICK, tmp_path)
    assert row.services_alive, row.message
    assert row.flags.get("control-hover", math.inf) <= 1.5, row  # the stale-state rule, within ~1.5 s
    assert "hold: hovering (coasting on navdata)" in row.drone_did, row  # coasted (then hovered after coast.max_s)
    assert row.flags.get("token-gone", math.inf) <= 1.5, row  # hung: its token vanished after the lease
    assert row.restarts == 0 and "did not restart it" in row.supervisor, row  # merely stopped: left running
    assert math.isfinite(row.back_s) and row.recovered_s <= row.back_s + 2.0, row  # the hold again after SIGCONT
