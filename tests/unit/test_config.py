"""The deployment file (dronestab/config.py, dronestab/tables.py, dronestab/tunables.py): every error path names the
file, section, key, value and the allowed range with its unit; all errors at once; sources; the CLI commands."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

import pytest

from dronestab import cli, config
from dronestab.tables import ConfigErrors
from services.control.config import ControlConfig, ControlConfigError, SafetyConfig
from services.fusion.config import FusionConfig, FusionConfigError
from services.link.config import LinkConfig

EXAMPLE = Path(__file__).resolve().parents[2] / "config" / "dronestab.example.toml"


def _problems(tmp_path: Path, text: str) -> list[str]:
    path = tmp_path / "dronestab.toml"
    path.write_text(text)
    with pytest.raises(ConfigErrors) as info:
        config.load(path)
    return info.value.problems


# --- error paths -------------------------------------------------------------------------------------------------


def test_out_of_range_names_file_section_key_value_range_and_unit(tmp_path: Path) -> None:
    (msg,) = _problems(tmp_path, "[fusion]\ntilt_gain = 99.0\n")
    assert msg == f"{tmp_path / 'dronestab.toml'}: [fusion] tilt_gain = 99.0 is out of range [0.3, 3.0] (unitless)"
    (msg,) = _problems(tmp_path, "[control.safety]\nmax_state_age_s = 5\n")
    assert msg.endswith("[control.safety] max_state_age_s = 5 is out of range [0.05, 2.0] (s)")
    (msg,) = _problems(tmp_path, "[link]\nsend_rate_hz = 5.0\n")
    assert msg.endswith("[link] send_rate_hz = 5.0 is out of range [10, 100] (Hz)")


def test_unknown_key_suggests_the_nearest(tmp_path: Path) -> None:
    (msg,) = _problems(tmp_path, "[control]\nrate_hzz = 30\n")
    assert msg.endswith("unknown key [control] rate_hzz (did you mean rate_hz?)")
    (msg,) = _problems(tmp_path, "[control]\nmax_state_age_s = 0.2\n")  # a key of a sub-table
    assert msg.endswith("unknown key [control] max_state_age_s (it belongs in the safety table)")


def test_unknown_section(tmp_path: Path) -> None:
    (msg,) = _problems(tmp_path, "[fusoin]\ntilt_gain = 1.0\n")
    assert msg.endswith("unknown section [fusoin] (did you mean [fusion]?)")
    (msg,) = _problems(tmp_path, "[vision.trackr]\nfast_threshold = 10\n")
    assert msg.endswith("unknown section [vision.trackr] (did you mean [vision.tracker]?)")
    (msg,) = _problems(tmp_path, "[control.safty]\nmax_state_age_s = 0.2\n")
    assert msg.endswith("unknown section [control.safty] (did you mean safety?)")


def test_wrong_types(tmp_path: Path) -> None:
    problems = _problems(
        tmp_path,
        '[link]\nsend_rate_hz = "abc"\nemergency_ticks = 2.5\nvideo_enabled = 1\n'
        "[vision.tracker]\nkeyframe_max_corners = 5\n[control]\nsafety = 3\n",
    )
    assert [p.split(": ", 1)[1] for p in problems] == [
        'wrong type for [link] send_rate_hz: expected float, got str "abc"',
        "wrong type for [link] emergency_ticks: expected int, got float 2.5",
        "wrong type for [link] video_enabled: expected bool, got int 1",
        "wrong type for [vision.tracker] keyframe_max_corners: expected list of int, got int 5",
        "wrong type for [control] safety: expected a table [control.safety], got int 3",
    ]


def test_choice_and_class_rules(tmp_path: Path) -> None:
    problems = _problems(
        tmp_path, '[link]\nnavdata_mode = "fast"\n[control.init]\nsettle_min_s = 10.0\n[bus]\nmode = "bridge"\n'
    )
    assert problems[0].endswith('[link] navdata_mode = "fast" is not one of "demo", "full"')
    assert "[control.init]" in problems[1] and "settle_min_s must not exceed settle_max_s" in problems[1]
    assert problems[2].endswith('[bus] mode = "bridge" is not one of "peer", "client", "router"')


def test_every_error_is_reported_not_just_the_first(tmp_path: Path) -> None:
    problems = _problems(
        tmp_path,
        "[fusion]\ntilt_gain = 99.0\ndrag_1_s = -1.0\nno_such = 1\n[sim]\nnavdata_loss = 2.0\n[nope]\n",
    )
    assert len(problems) == 5
    assert any("[sim] navdata_loss = 2.0 is out of range [0.0, 1.0] (unitless)" in p for p in problems)


def test_cross_field_rules_see_the_combined_values(tmp_path: Path) -> None:
    # settle_min_s = 10 alone breaks settle_min <= settle_max (5 s by default); with settle_max_s = 20 it is fine
    path = tmp_path / "ok.toml"
    path.write_text("[control.init]\nsettle_min_s = 10.0\nsettle_max_s = 20.0\n")
    assert config.load(path).deployment.control.init.settle_min_s == 10.0


def test_bad_calibration_path(tmp_path: Path) -> None:
    (msg,) = _problems(tmp_path, '[vision.camera]\nfile = "cam.yaml"\n')
    assert msg.endswith(f'[vision.camera] file = "{tmp_path / "cam.yaml"}": no such calibration file')
    (tmp_path / "cam.yaml").write_text("not: a calibration\n")  # exists, but is no calibration
    path = tmp_path / "dronestab.toml"
    path.write_text('[vision.camera]\nfile = "cam.yaml"\nmodel = "fov"\n')
    (msg,) = config.check(path)
    assert "[vision.camera]" in msg and "fov_parameters" in msg


def test_unreadable_and_malformed_files(tmp_path: Path) -> None:
    assert "cannot read" in config.check(tmp_path / "missing.toml")[0]
    (tmp_path / "bad.toml").write_text("[fusion\n")
    assert "not valid TOML" in config.check(tmp_path / "bad.toml")[0]


def test_calibration_file_plugs_in(tmp_path: Path) -> None:
    from services.vision.calibrate import format_calibration  # noqa: F401 - the writer of these files
    from services.vision.camera import PinholeRadTanCamera

    yaml = tmp_path / "sensor.yaml"
    yaml.write_text(
        "camera_model: pinhole\nintrinsics: [500.0, 501.0, 320.0, 180.0]\ndistortion_model: radial-tangential\n"
        "distortion_coefficients: [0.01, -0.02, 0.0, 0.0]\nresolution: [640, 360]\n"
    )
    path = tmp_path / "dronestab.toml"
    path.write_text('[vision.camera]\nfile = "sensor.yaml"\nmodel = "radtan"\n')
    assert config.check(path) == []
    cam = config.load(path).deployment.camera.build()
    assert isinstance(cam, PinholeRadTanCamera) and cam.fx == 500.0


# --- sources, --set, show ----------------------------------------------------------------------------------------


def test_sources_default_file_and_command_line(tmp_path: Path) -> None:
    path = tmp_path / "d.toml"
    path.write_text("[fusion]\ntilt_gain = 1.1\ndrag_1_s = 0.6\n[control.xy]\nkp = 2.5\n")
    loaded = config.load(
        path, ["fusion.drag_1_s=0.7", "vision.tracker.fast_threshold=10", "link.drone_address=10.0.0.2"]
    )
    d, src = loaded.deployment, loaded.sources
    assert (d.fusion.tilt_gain, d.fusion.drag_1_s, d.control.xy.kp, d.tracker.fast_threshold) == (1.1, 0.7, 2.5, 10)
    assert d.link.drone_address == "10.0.0.2"  # a bare string on the command line
    assert src["fusion.tilt_gain"] == str(path)
    assert src["fusion.drag_1_s"] == "command line"
    assert src["control.xy.kp"] == str(path)
    assert src["vision.tracker.fast_threshold"] == "command line"
    assert src["fusion.publish_rate_hz"] == "default"
    assert d.control.xy.kd == ControlConfig().xy.kd  # the rest of the table keeps its defaults


def test_set_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigErrors) as info:
        config.load(None, ["fusion.tilt_gain", "fusion.tilt_gain=9", "nope.x=1"])
    p = info.value.problems
    assert p[0].startswith("--set 'fusion.tilt_gain': expected section.key=value")
    assert p[1] == "--set: [fusion] tilt_gain = 9 is out of range [0.3, 3.0] (unitless)"
    assert p[2] == "--set: unknown section [nope]"


def test_show_lists_every_tunable_with_unit_range_and_source(tmp_path: Path, capsys: Any) -> None:
    path = tmp_path / "d.toml"
    path.write_text("[fusion]\ntilt_gain = 1.1\n")
    assert cli.main(["config", "show", "--file", str(path), "--set", "control.rate_hz=40"]) == 0
    out = capsys.readouterr().out
    assert "tilt_gain = 1.1" in out and f"[0.3, 3.0] (unitless)  <- {path}" in out
    assert "rate_hz = 40.0" in out and "[5.0, 100.0] (Hz)  <- command line" in out
    assert "max_state_age_s = 0.3" in out and "(s)  <- default" in out
    assert cli.main(["config", "show", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    keys = {r["key"]: r for r in rows}
    assert len(rows) == len(list(config.leaves(config.Deployment())))
    assert keys["fusion.tilt_gain"] == {
        "key": "fusion.tilt_gain", "value": 1.0, "type": "float", "unit": "-", "low": 0.3, "high": 3.0,
        "choices": None, "source": "default",
    }  # fmt: skip
    assert keys["vision.bundle.sigma_px"]["unit"] == "level px"
    assert "vision.mapper.bundle.sigma_px" not in keys  # shown once, as [vision.bundle]


def test_show_with_a_bad_file_exits_non_zero(tmp_path: Path, capsys: Any) -> None:
    path = tmp_path / "d.toml"
    path.write_text("[fusion]\ntilt_gain = 99.0\n")
    assert cli.main(["config", "show", "--file", str(path)]) == 1
    assert "tilt_gain = 99.0 is out of range" in capsys.readouterr().err


# --- check, init, the example ------------------------------------------------------------------------------------


def test_check_exit_codes(tmp_path: Path, capsys: Any) -> None:
    good, bad = tmp_path / "good.toml", tmp_path / "bad.toml"
    good.write_text("[fusion]\ntilt_gain = 1.2\n")
    bad.write_text("[fusion]\ntilt_gain = 99.0\n[link]\nsend_rate_hz = 'x'\n")
    assert cli.main(["config", "check", str(good)]) == 0
    assert capsys.readouterr().out.strip() == f"{good}: ok"
    assert cli.main(["config", "check", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "tilt_gain = 99.0 is out of range" in err and "wrong type for [link] send_rate_hz" in err
    assert "2 problem(s)" in err


def test_init_writes_a_file_that_checks_and_equals_the_defaults(tmp_path: Path) -> None:
    path = tmp_path / "new.toml"
    assert cli.main(["config", "init", str(path)]) == 0
    assert cli.main(["config", "init", str(path)]) == 2  # no silent overwrite
    assert config.check(path) == []
    assert config.load(path).deployment == config.Deployment()
    text = path.read_text()
    assert "tilt_gain = 1.0  # steady tilt / (fraction × euler_angle_max); [0.3, 3.0] (unitless)" in text
    assert "max_state_age_s = 0.3  # [0.05, 2.0] (s)" in text


def test_the_shipped_example_is_the_defaults() -> None:
    assert EXAMPLE.read_text() == config.render(), (
        "config/dronestab.example.toml is out of date: `dronestab config init --force config/dronestab.example.toml`"
    )
    assert config.check(EXAMPLE) == []
    assert config.load(EXAMPLE).deployment == config.Deployment()


# --- the service classes keep their APIs ------------------------------------------------------------------------


def test_fusion_from_mapping_reports_every_problem() -> None:
    with pytest.raises(FusionConfigError) as info:
        FusionConfig.from_mapping({"tilt_gain": 99.0, "nope": 1, "reacquire_frames": 2.5})
    lines = str(info.value).splitlines()
    assert len(lines) == 3 and "tilt_gain = 99.0 is out of range [0.3, 3.0]" in lines[0]
    assert FusionConfig.from_mapping({"drag_1_s": 1}).drag_1_s == 1.0  # an integer for a float


def test_dataclasses_still_check_on_construction() -> None:
    with pytest.raises(
        ControlConfigError, match=r"SafetyConfig\.max_state_age_s = 5\.0 s is outside \[0\.05, 2\.0\] s"
    ):
        SafetyConfig(max_state_age_s=5.0)
    with pytest.raises(ValueError, match=r"TrackerConfig\.fast_threshold"):
        from services.vision.config import TrackerConfig

        TrackerConfig(fast_threshold=0)


# --- services take the file ------------------------------------------------------------------------------------


@contextlib.contextmanager
def _no_bus(*args: Any, **kwargs: Any) -> Any:
    yield object()


def test_service_commands_read_their_section_flags_win(tmp_path: Path, monkeypatch: Any) -> None:
    import services.control.service as control_service
    import services.link.service as link_service
    from dronestab.bus import Bus

    seen: dict[str, Any] = {}
    monkeypatch.setattr(Bus, "open", _no_bus)
    monkeypatch.setattr(control_service, "run_control", lambda cfg, bus, **kw: seen.setdefault("control", cfg) and 0)
    monkeypatch.setattr(link_service, "run_link", lambda cfg, bus, **kw: seen.setdefault("link", cfg) and 0)
    path = tmp_path / "d.toml"
    path.write_text(
        "[control]\nrate_hz = 40.0\n[control.safety]\ngeofence_radius_m = 5.0\n"
        '[link]\nsend_rate_hz = 50.0\ndrone_address = "127.0.0.3"\n'
    )
    assert cli.main(["control", "--config", str(path), "--geofence-altitude", "2.0"]) == 0
    c = seen["control"]
    assert (c.rate_hz, c.safety.geofence_radius_m, c.safety.geofence_altitude_m) == (40.0, 5.0, 2.0)
    assert cli.main(["link", "--config", str(path), "--send-rate-hz", "30"]) == 0  # the flag beats the file
    link: LinkConfig = seen["link"]
    assert (link.send_rate_hz, link.drone_address, link.command_timeout_ms) == (30.0, "127.0.0.3", 150.0)


def test_bus_section_and_the_old_zenoh_config_flag(tmp_path: Path) -> None:
    path = tmp_path / "d.toml"
    path.write_text('[bus]\nconnect = ["tcp/127.0.0.1:7999"]\nlease_ms = 2000\n')
    args = cli.build_parser().parse_args(["fusion", "--config", str(path)])
    opts: Any = cli._bus_options(args)
    assert (opts.connect, opts.lease_ms, opts.config_file) == (("tcp/127.0.0.1:7999",), 2000, None)
    args = cli.build_parser().parse_args(["fusion", "--config", str(path), "--connect", "tcp/127.0.0.1:7000"])
    assert cli._bus_options(args).connect == ("tcp/127.0.0.1:7000",)  # type: ignore[attr-defined]
    zenoh = tmp_path / "zenoh.json5"
    zenoh.write_text("{}\n")
    args = cli.build_parser().parse_args(["fusion", "--config", str(zenoh)])  # the flag's old meaning
    opts = cli._bus_options(args)
    assert opts.config_file == zenoh and opts.connect == ("tcp/127.0.0.1:7447",)


def test_up_passes_the_file_to_every_service(tmp_path: Path, monkeypatch: Any) -> None:
    import services.supervisor.supervisor as supervisor

    captured: list[Any] = []

    class FakeSupervisor:
        def __init__(self, specs: list[Any], **kwargs: Any) -> None:
            captured.extend(specs)
            self.stop_requested = None

        def run(self, duration_s: float | None = None) -> int:
            return 0

    monkeypatch.setattr(supervisor, "Supervisor", FakeSupervisor)
    path = tmp_path / "d.toml"
    path.write_text("[fusion]\ntilt_gain = 1.2\n")
    assert cli.main(["up", "--sim", "college-room", "--config", str(path), "--run-dir", str(tmp_path / "run")]) == 0
    names = {s.name for s in captured}
    assert {"sim", "link", "vision", "fusion", "control"} <= names
    for spec in captured:
        assert list(spec.argv[-2:]) == ["--config", str(path.resolve())], spec.name
    bad = tmp_path / "bad.toml"
    bad.write_text("[fusion]\ntilt_gain = 99.0\n")
    captured.clear()
    assert cli.main(["up", "--sim", "college-room", "--config", str(bad), "--run-dir", str(tmp_path / "r2")]) == 2
    assert captured == []  # nothing started
