"""Round trips, strictness and JSON Schema export of every bus message type."""

from __future__ import annotations

import json
import math

import msgspec
import pytest

import schemas as s
from dronestab.cli import main as cli_main
from schemas import topics
from schemas.export import export_all

POSE = s.Pose(position=s.Vec3(1.0, -2.0, 0.5), orientation=s.Quat(math.cos(0.3), 0.0, 0.0, math.sin(0.3)))
STATE = s.StateVector(x=1.0, y=2.0, z=0.9, vx=0.1, vy=-0.1, vz=0.0, roll=0.01, pitch=-0.02, yaw=1.5, yaw_rate=0.1)

EXAMPLES: dict[type[s.Message], s.Message] = {
    s.Navdata: s.Navdata(
        t_sample_ns=1_700_000_000_000_000_000,
        t_pub_ns=1_700_000_000_010_000_000,
        sequence=300711,
        drone_time_s=362.979125,
        state_flags=0x4F8000D0,
        ctrl_state=0x20000,
        ctrl_state_name="LANDED",
        battery_pct=50.0,
        roll=0.0096,
        pitch=-0.0519,
        yaw=-0.0337,
        altitude=0.0,
        v_body=s.Vec3(5.85e-5, 8.8e-4, 0.0),
        acc_body=s.Vec3(0.1, 0.2, 9.8),
        gyro_body=s.Vec3(0.0, 0.01, 0.0),
        pressure_pa=101586.0,
        wifi_link_quality=3,
    ),
    s.VideoFrame: s.VideoFrame(
        t_sample_ns=5,
        frame_number=245401,
        drone_timestamp_ms=8015353,
        frame_type=1,
        width=640,
        height=360,
        encoded_width=640,
        encoded_height=368,
        data=b"\x00\x00\x00\x01\x67" + bytes(range(256)),
    ),
    s.LinkStatus: s.LinkStatus(
        drone_address="127.0.0.1",
        connected=True,
        navdata_mode="demo",
        navdata_rate_hz=15.0,
        navdata_bad=3,
        last_error="navdata: bad checksum",
    ),
    s.VisionPose: s.VisionPose(
        T_map_cam=POSE,
        covariance=[float(i) for i in range(36)],
        quality="good",
        inliers=250,
        attempted=300,
        scale_status="metric",
    ),
    s.KeyframeCandidate: s.KeyframeCandidate(
        keyframe_id=3, T_map_cam=POSE, width=4, height=2, image_gray=bytes(range(8)), reason="init1"
    ),
    s.MapUpdate: s.MapUpdate(
        version=7,
        reset_counter=1,
        point_ids=[1, 2],
        points=[0.0, 1.0, 2.0, 3.0, 4.0, 5.0],
        keyframe_ids=[0],
        keyframe_poses=[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
    ),
    s.PointStats: s.PointStats(
        reset_counter=1, map_version=7, period_s=1.0, frames=30, point_ids=[1, 2], found=[3, 0], attempted=[30, 29]
    ),
    s.FusionState: s.FusionState(
        state=STATE,
        predicted=STATE,
        t_predicted_ns=10,
        covariance=[0.01] * 100,
        vision_used=True,
        vision_lost=False,
        map_scale=1.02,
    ),
    s.ControlCommand: s.ControlCommand(hover=False, roll=0.25, pitch=-1.0, yaw_rate=1.0, vz=-0.5, sequence=9),
    s.ControlStatus: s.ControlStatus(mode="hold", target=STATE, error_xy=0.05, hovering_reason=""),
    s.SimTruth: s.SimTruth(
        T_world_body=POSE,
        v_world=s.Vec3(0.1, 0, 0),
        omega_body=s.Vec3(0, 0, 0.2),
        sim_time_s=12.5,
        camera_exposure=True,
    ),
    s.OpsRequest: s.OpsRequest(verb="goto", x=1.0, y=2.0, z=1.0, yaw=0.5, requester="cli"),
    s.OpsReply: s.OpsReply(verb="takeoff", ok=False, message="battery 10 % is below 20 %", elapsed_s=0.01),
}


def test_every_message_type_has_an_example() -> None:
    assert set(EXAMPLES) == set(topics.ALL_MESSAGE_TYPES)


@pytest.mark.parametrize("msg_type", topics.ALL_MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_round_trip(msg_type: type[s.Message]) -> None:
    msg = EXAMPLES[msg_type]
    data = s.encode(msg)
    back = s.decode(data, msg_type)
    assert back == msg
    assert back.schema_version == msg_type.SCHEMA_VERSION


@pytest.mark.parametrize("msg_type", topics.ALL_MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_wrong_schema_version_is_rejected(msg_type: type[s.Message]) -> None:
    raw = msgspec.to_builtins(EXAMPLES[msg_type], builtin_types=(bytes,))
    raw["schema_version"] = msg_type.SCHEMA_VERSION + 1
    with pytest.raises(s.SchemaError, match="schema_version"):
        s.decode(msgspec.msgpack.encode(raw), msg_type)


@pytest.mark.parametrize("msg_type", topics.ALL_MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_unknown_field_and_garbage_rejected(msg_type: type[s.Message]) -> None:
    raw = msgspec.to_builtins(EXAMPLES[msg_type], builtin_types=(bytes,))
    raw["not_a_field"] = 1
    with pytest.raises(s.SchemaError, match="unknown field"):
        s.decode(msgspec.msgpack.encode(raw), msg_type)
    for junk in (b"", b"\xc1", b"\x93\x01\x02", bytes(range(40))):
        with pytest.raises(s.SchemaError):
            s.decode(junk, msg_type)


def test_a_message_decoded_as_another_type_is_rejected() -> None:
    with pytest.raises(s.SchemaError):
        s.decode(s.encode(EXAMPLES[s.ControlCommand]), s.Navdata)


@pytest.mark.parametrize("field", ["roll", "pitch", "yaw_rate", "vz"])
@pytest.mark.parametrize("value", [1.0001, -1.5, math.inf, math.nan])
def test_command_fractions_outside_unit_range_rejected(field: str, value: float) -> None:
    raw = msgspec.to_builtins(s.ControlCommand(hover=False))
    raw[field] = value
    with pytest.raises(s.SchemaError):
        s.decode(msgspec.msgpack.encode(raw), s.ControlCommand)
    with pytest.raises(ValueError):
        s.ControlCommand(hover=False, **{field: value})


def test_shape_checks() -> None:
    with pytest.raises(ValueError, match="36"):
        s.VisionPose(covariance=[0.0] * 35)
    with pytest.raises(ValueError, match="100"):
        s.FusionState(covariance=[0.0] * 10)
    with pytest.raises(ValueError, match="3 floats"):
        s.MapUpdate(point_ids=[1], points=[0.0])
    with pytest.raises(ValueError, match="width"):
        s.KeyframeCandidate(width=2, height=2, image_gray=b"abc")
    with pytest.raises(ValueError, match="one count per point id"):
        s.PointStats(point_ids=[1, 2], found=[0], attempted=[1, 1])
    with pytest.raises(ValueError, match="found 5 must be in"):
        s.PointStats(point_ids=[1], found=[5], attempted=[3])
    with pytest.raises(ValueError, match="unit length"):
        s.Quat(1.0, 1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        s.Vec3(math.nan, 0.0, 0.0)
    with pytest.raises(ValueError, match="timestamps"):
        s.Navdata(t_sample_ns=-1)


def test_keys_and_drone_ids() -> None:
    assert topics.key("ardrone", topics.LINK_NAVDATA) == "dronestab/ardrone/link/navdata"
    assert topics.ops_key("d2", "takeoff") == "dronestab/d2/ops/takeoff"
    assert topics.alive_key("d2", "link") == "dronestab/d2/alive/link"
    for bad in ("", "a/b", "a*", "x" * 65, "é"):
        with pytest.raises(ValueError, match="drone id"):
            topics.key(bad, topics.LINK_NAVDATA)
    with pytest.raises(ValueError, match="unknown ops verb"):
        topics.ops_key("ardrone", "fly-to-the-moon")


def test_json_schema_export(tmp_path) -> None:
    paths = export_all(tmp_path)
    assert {p.name for p in paths} == {f"{t.__name__}.schema.json" for t in topics.ALL_MESSAGE_TYPES}
    nav = json.loads((tmp_path / "Navdata.schema.json").read_text())
    assert nav["x-dronestab-topics"] == ["link/navdata"]
    assert nav["x-dronestab-schema-version"] == 1
    props = nav["$defs"]["Navdata"]["properties"]
    assert "[rad]" in props["roll"]["description"]
    assert "[ns]" in props["t_sample_ns"]["description"]
    cmd = json.loads((tmp_path / "ControlCommand.schema.json").read_text())
    roll = cmd["$defs"]["ControlCommand"]["properties"]["roll"]
    assert roll["minimum"] == -1.0 and roll["maximum"] == 1.0


def test_schemas_export_cli(tmp_path, capsys) -> None:
    assert cli_main(["schemas", "export", str(tmp_path / "out")]) == 0
    assert len(list((tmp_path / "out").glob("*.schema.json"))) == len(topics.ALL_MESSAGE_TYPES)
    assert "VideoFrame.schema.json" in capsys.readouterr().out
