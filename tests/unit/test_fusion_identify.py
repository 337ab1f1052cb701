"""`dronestab fusion identify`: the model constants identified from a simulated log come out within 15 % of the
simulator's own (services/sim/config.py), from JSONL and from MCAP, and the TOML snippet loads as a FusionConfig."""

from __future__ import annotations

import io
from pathlib import Path

import pytest

from dronestab.cli import main
from schemas import codec, topics
from schemas.base import Message
from services.fusion import identify as idf
from services.fusion.config import FusionConfig
from services.fusion.simdata import ExcitationPilot, simulate
from services.sim.config import SimConfig

SIM = SimConfig()


@pytest.fixture(scope="module")
def log_messages() -> list[tuple[str, Message]]:
    run = simulate(40.0, seed=2, pilot=ExcitationPilot(seed=2), oracle=None)
    kinds = {"navdata": topics.LINK_NAVDATA, "command": topics.CONTROL_COMMAND}
    msgs: list[tuple[str, Message]] = [(kinds[k], m) for _, k, m in run.events]
    msgs += [(topics.SIM_TRUTH, m) for m in run.truth_messages(every=2)]
    return msgs


@pytest.fixture(scope="module")
def jsonl_log(log_messages: list[tuple[str, Message]], tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ident") / "flight.jsonl"
    idf.write_jsonl(path, log_messages)
    return path


def test_constants_within_15_percent_of_the_simulator(jsonl_log: Path, tmp_path: Path) -> None:
    toml = tmp_path / "model.toml"
    out = io.StringIO()
    assert idf.run(jsonl_log, toml, out) == 0
    text = out.getvalue()
    assert "tilt_time_constant_s" in text and "[fusion]" in text
    cfg = FusionConfig.from_toml(toml)
    il = SIM.inner_loops
    expected = {
        "tilt_time_constant_s": il.tilt_time_constant_s,
        "tilt_gain": 1.0,
        "control_delay_s": SIM.latency.command_latency_s,
        "drag_1_s": SIM.airframe.rotor_drag_per_mass_1_s,
        "tilt_accel_gain": 1.0,
        "yaw_rate_time_constant_s": il.yaw_rate_time_constant_s,
        "yaw_rate_gain": 1.0,
        "vz_time_constant_s": il.vertical_speed_time_constant_s,
        "vz_gain": 1.0,
        "vz_descent_gain": il.descent_speed_gain,
    }
    for name, want in expected.items():
        got = getattr(cfg, name)
        assert got == pytest.approx(want, rel=0.15), f"{name}: identified {got}, simulator {want}"


def test_mcap_log_reads_the_same_messages(log_messages: list[tuple[str, Message]], tmp_path: Path) -> None:
    from services.recorder.record import McapSink

    path = tmp_path / "flight.mcap"
    with open(path, "wb") as f:
        sink = McapSink(f)
        for topic, msg in log_messages[:3000]:
            sink.write(topics.key("ardrone", topic), codec.encode(msg), msg.t_sample_ns)
        sink.finish()
    back = idf.read_messages(path)
    assert [(t, m) for t, m in back] == log_messages[:3000]


def test_cli_identify_and_errors(jsonl_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    assert main(["fusion", "identify", str(empty)]) == 2
    assert "too little" in capsys.readouterr().out
    assert main(["fusion", "identify", str(tmp_path / "missing.jsonl")]) == 2
