"""`services.ops.businfo`: rate/jitter/age statistics, message summarising and formatting, schema tables, key and
type resolution, the liveliness tracker — all without a bus."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from schemas import ControlCommand, FusionState, KeyframeCandidate, Navdata, Vec3, VideoFrame, VisionPose, topics
from services.ops import businfo
from services.ops.businfo import AliveTracker, BusInfoError, TopicMeter


# --- statistics ---------------------------------------------------------------------------------------------------
def test_meter_rate_jitter_and_age_of_a_jittery_stream() -> None:
    rng = np.random.default_rng(1)
    m = TopicMeter(window_s=10.0)
    t = 100.0
    times = []
    for i in range(101):
        times.append(t)
        m.add(t, age_s=0.05 + 0.001 * (i % 10), transport_s=0.002, size_b=200)
        t += 0.05 + rng.normal(0.0, 0.005)  # 20 Hz with 5 ms jitter
    periods = np.diff(times)
    s = m.stats(now_s=times[-1])
    assert s.count == 101
    assert s.rate_hz == pytest.approx(1.0 / periods.mean(), rel=1e-9)
    assert s.period_std_s == pytest.approx(periods.std(), rel=1e-9)
    assert s.period_max_s == pytest.approx(periods.max())
    assert s.period_min_s == pytest.approx(periods.min())
    assert s.age_median_s == pytest.approx(np.median([0.05 + 0.001 * (i % 10) for i in range(101)]))
    assert s.age_p95_s == pytest.approx(np.percentile([0.05 + 0.001 * (i % 10) for i in range(101)], 95))
    assert s.transport_median_s == pytest.approx(0.002)
    assert s.bandwidth_bps == pytest.approx(101 * 200 / (times[-1] - times[0]))  # meter younger than its window
    assert m.stats(now_s=times[0] + 10.0).bandwidth_bps == pytest.approx(101 * 200 / 10.0)  # a full window


def test_meter_window_slides_and_a_silent_topic_reports_no_rate() -> None:
    m = TopicMeter(window_s=1.0)
    for i in range(20):  # 10 Hz for 2 s
        m.add(i * 0.1)
    s = m.stats(now_s=1.95)
    assert s.count == 10  # arrivals at 1.0 .. 1.9 s
    assert s.rate_hz == pytest.approx(10.0)
    assert m.stats(now_s=2.85).count == 1  # only 1.9 s left in the window
    assert m.stats(now_s=2.85).rate_hz is None
    quiet = m.stats(now_s=10.0)
    assert quiet.count == 0 and quiet.rate_hz is None and quiet.age_median_s is None
    assert m.total == 20


def test_meter_reports_a_gap_as_max_period_and_counts_bad() -> None:
    m = TopicMeter(window_s=5.0)
    for t in (0.0, 0.1, 0.2, 1.2, 1.3):
        m.add(t, bad=t == 0.2)
    s = m.stats(now_s=1.3)
    assert s.period_max_s == pytest.approx(1.0)
    assert s.bad == 1
    assert s.rate_hz == pytest.approx(4 / 1.3)
    with pytest.raises(ValueError, match="window"):
        TopicMeter(0.0)


def test_percentile_matches_numpy() -> None:
    vals = [3.0, 1.0, 4.0, 1.5, 9.0, 2.6, 5.0]
    for q in (0.0, 0.5, 0.95, 1.0):
        assert businfo.percentile(vals, q) == pytest.approx(float(np.percentile(vals, q * 100)))
    assert businfo.percentile([2.0], 0.95) == 2.0
    with pytest.raises(ValueError):
        businfo.percentile([], 0.5)


def test_ages_from_the_message_stamps() -> None:
    msg = Navdata(t_sample_ns=1_000_000_000, t_pub_ns=1_040_000_000)
    age, transport = businfo.ages_s(1_050_000_000, msg)
    assert age == pytest.approx(0.05) and transport == pytest.approx(0.01)
    assert businfo.ages_s(1_050_000_000, Navdata()) == (None, None)


def test_format_hz_shows_rate_jitter_and_age_in_ms() -> None:
    m = TopicMeter(window_s=2.0)
    for i in range(11):
        m.add(i * 0.1, age_s=0.06, transport_s=0.001)
    text = businfo.format_hz("link/navdata", m.stats(now_s=1.0))
    assert "average rate 10.00 Hz" in text
    assert "max 100.0 ms" in text and "std 0.0 ms" in text
    assert "median 60.0 ms" in text and "p95 60.0 ms" in text
    assert "no messages" in businfo.format_hz("x", TopicMeter(1.0).stats(5.0))


# --- summarising and formatting -----------------------------------------------------------------------------------
def test_video_bytes_are_summarised_not_dumped() -> None:
    frame = VideoFrame(frame_number=7, width=640, height=360, data=b"\x00\x00\x00\x01" + b"\xab" * 12341)
    view = businfo.summarise(frame)
    assert isinstance(view, dict)
    assert view["data"] == "<h264 12345 bytes>"
    assert view["frame_number"] == 7
    text = businfo.format_text("link/video", frame, t_recv_ns=1_700_000_000_000_000_000)
    assert "data: <h264 12345 bytes>" in text
    assert "\\xab" not in text and "qw" not in text and len(text) < 1000
    line = json.loads(businfo.format_json("link/video", frame, 1_700_000_000_000_000_000))
    assert line["msg"]["data"] == "<h264 12345 bytes>" and line["type"] == "VideoFrame"


def test_big_lists_and_images_are_summarised_small_ones_kept() -> None:
    kf = KeyframeCandidate(width=4, height=2, image_gray=bytes(8), measured_ids=[1, 2], measured_uv=[0.0, 1.0] * 2)
    view = businfo.summarise(kf)
    assert isinstance(view, dict)
    assert view["image_gray"] == "<8 bytes>"
    assert view["measured_ids"] == [1, 2]
    fs = businfo.summarise(FusionState())
    assert isinstance(fs, dict)
    assert fs["covariance"] == "<list of 100 float>"
    assert isinstance(fs["state"], dict) and fs["state"]["x"] == 0.0
    full = businfo.summarise(FusionState(), max_items=1000)
    assert isinstance(full, dict) and len(full["covariance"]) == 100


def test_json_line_is_valid_json_with_nested_structs_and_vectors() -> None:
    nd = Navdata(sequence=12, altitude=0.9, v_body=Vec3(0.1, -0.2, 0.0), t_sample_ns=5, ctrl_state_name="HOVERING")
    rec = json.loads(businfo.format_json("link/navdata", nd, 99))
    assert rec["key"] == "link/navdata" and rec["type"] == "Navdata" and rec["t_recv_ns"] == 99
    assert rec["msg"]["altitude"] == 0.9 and rec["msg"]["v_body"] == [0.1, -0.2, 0.0]
    assert rec["msg"]["acc_body"] is None and rec["msg"]["ctrl_state_name"] == "HOVERING"
    assert businfo.summarise(math.nan) is None  # JSON has no NaN: null


def test_text_is_one_field_per_line_with_times_readable() -> None:
    t = 1_700_000_000_123_000_000
    cmd = ControlCommand(roll=0.25, hover=False, t_sample_ns=t - 5_000_000, t_pub_ns=t - 1_000_000)
    text = businfo.format_text("control/command", cmd, t_recv_ns=t)
    lines = text.splitlines()
    assert lines[0].startswith("--- control/command  ControlCommand")
    assert "roll: 0.25" in lines
    assert "hover: False" in lines
    assert any(ln.startswith("t_sample_ns: ") and "5.0 ms before receipt" in ln for ln in lines)
    assert 'source: "control"' in lines


# --- keys, types, schemas -----------------------------------------------------------------------------------------
def test_resolve_key_relative_full_wildcard_and_unknown() -> None:
    assert businfo.resolve_key("link/navdata", "ardrone") == ("ardrone", "link/navdata")
    assert businfo.resolve_key("dronestab/d2/fusion/state", "ardrone") == ("d2", "fusion/state")
    assert businfo.resolve_key("link/*", "ardrone") == ("ardrone", "link/*")
    with pytest.raises(BusInfoError, match=r"unknown key 'link/navdat' \(did you mean link/navdata\?\)"):
        businfo.resolve_key("link/navdat", "ardrone")
    with pytest.raises(ValueError, match="drone id"):
        businfo.resolve_key("dronestab/bad id/link/navdata", "ardrone")


def test_resolve_type_by_name_or_key() -> None:
    assert businfo.resolve_type("FusionState") is FusionState
    assert businfo.resolve_type("navdata") is Navdata
    assert businfo.resolve_type("vision/pose") is VisionPose
    assert businfo.resolve_type("Vec3") is Vec3
    with pytest.raises(BusInfoError, match="did you mean FusionState"):
        businfo.resolve_type("FusionStat")


def test_schema_rows_carry_units_frames_and_ranges() -> None:
    rows = {r.name: r for r in businfo.schema_rows(FusionState)}
    assert rows["state.vx"].unit == "m/s" and rows["state.vx"].frame == "world"
    assert rows["state.roll"].unit == "rad" and rows["state.roll"].frame == "body"
    assert rows["disturbance_var_x"].unit == "m²/s⁴" and rows["disturbance_var_x"].range == ">= 0"
    assert rows["t_sample_ns"].unit == "ns" and rows["covariance"].type == "list[float]"
    nav = {r.name: r for r in businfo.schema_rows(Navdata)}
    assert nav["v_body"].type == "Vec3(x, y, z)" and nav["v_body"].frame == "body"
    assert nav["acc_body"].type == "Vec3(x, y, z) | None" and nav["acc_body"].unit == "m/s^2"
    pose = {r.name: r for r in businfo.schema_rows(VisionPose)}
    assert pose["T_map_cam"].frame == "map <- cam"
    assert pose["T_map_cam.position"].frame == "map" and pose["T_map_cam.position"].unit == "m"
    assert pose["quality"].type == "'good' | 'poor' | 'lost'"
    cmd = {r.name: r for r in businfo.schema_rows(ControlCommand)}
    assert cmd["roll"].range == "[-1.0, 1.0]"


def test_format_schema_has_header_and_every_field() -> None:
    text = businfo.format_schema(FusionState)
    assert text.startswith("FusionState  (schemas.fusion_state)")
    assert "keys: fusion/state" in text
    for name in ("state.x", "predicted.yaw_rate", "map_scale", "reset_counter"):
        assert any(line.split()[0] == name for line in text.splitlines()[5:] if line.strip())


# --- liveliness and publishers ------------------------------------------------------------------------------------
def test_alive_tracker_counts_restarts_and_knows_what_it_cannot() -> None:
    s = 1_000 * 10**9
    tr = AliveTracker(started_ns=s, own="alive-1")
    tr.seed({"link", "fusion", "alive-1"}, s)
    assert set(tr.services) == {"link", "fusion"}
    assert tr.on_token("link", True, s + 1) is None  # already known up
    assert "link DOWN" in (tr.on_token("link", False, s + 10**9) or "")
    assert "restart 1 seen" in (tr.on_token("link", True, s + 2 * 10**9) or "")
    assert "control up" in (tr.on_token("control", True, s + 3 * 10**9) or "")
    assert tr.on_token("alive-1", False, s + 4 * 10**9) is None
    assert tr.on_token("fusion", False, s + 5 * 10**9) is not None
    link, fusion, control = tr.services["link"], tr.services["fusion"], tr.services["control"]
    assert link.up and link.restarts_seen == 1 and link.since_ns == s + 2 * 10**9
    assert not fusion.up and fusion.restarts_seen == 0
    assert control.restarts_seen == 0 and control.since_ns == s + 3 * 10**9
    table = tr.table(s + 6 * 10**9).splitlines()
    row = {ln.split()[0]: ln for ln in table[1:]}
    assert " DOWN " in row["fusion"] and "down since" in row["fusion"]
    assert row["link"].rstrip().endswith(" 1") and "4.0 s ago" in row["link"]
    assert "start unknown" not in row["link"]
    tr2 = AliveTracker(started_ns=s)
    tr2.seed({"link"}, s)
    assert "start unknown" in tr2.table(s)  # no start token (an older session)
    tr3 = AliveTracker(started_ns=s)
    tr3.seed({"link", "fusion"}, s, {"link": topics.ServiceStart("link", s - 5 * 10**9, "pc1", 77)})
    row3 = {ln.split()[0]: ln for ln in tr3.table(s).splitlines()[1:]}
    assert "5.0 s ago" in row3["link"] and "pc1[77]" in row3["link"] and "start unknown" in row3["fusion"]
    tr3.on_token("link", False, s + 10**9)
    tr3.on_token("link", True, s + 2 * 10**9)
    tr3.on_start(topics.ServiceStart("link", s + 2 * 10**9 - 10**8, "pc1", 78))  # the restarted process
    assert "pc1[78]" in tr3.table(s + 3 * 10**9)
    assert AliveTracker(started_ns=s).table(s) == "no dronestab service is alive on the bus"


def test_publishers_come_from_the_graph_tokens_with_host_and_source() -> None:
    tok = topics.PublisherToken
    graph = [tok("link", "pc1", 10, "Navdata", "link/navdata"), tok("link", "pc1", 10, "VisionPose", "vision/pose"),
             tok("vision", "pc2", 20, "VisionPose", "vision/pose"), tok("teleop", "pc1", 30, "ControlCommand",
             "control/command"), tok("teleop", "pc1", 31, "ControlCommand", "control/command")]  # fmt: skip
    assert businfo.publishers_for("link/navdata", graph) == "link@pc1"
    assert businfo.publishers_for("vision/pose", graph, {"oracle"}) == "link@pc1, vision@pc2 (source: oracle)"
    assert businfo.publishers_for("control/command", graph) == "teleop@pc1[30], teleop@pc1[31]"  # two on one host
    assert businfo.publishers_for("fusion/state", graph) == "?"
    assert businfo.type_for("link/navdata", graph) == "Navdata"
    odd = [*graph, tok("fake", "pc3", 40, "Navdata", "fusion/state")]
    assert businfo.type_for("fusion/state", odd) == "FusionState (declared: Navdata)"
    assert businfo.type_for("x/y", [tok("a", "h", 1, "Foo", "x/y")]) == "Foo (not in schemas.topics)"
    assert businfo.type_for("x/y", []) == "? (not in schemas.topics)"


def test_graph_keys_round_trip_and_reject_others() -> None:
    k = topics.graph_key("d2", "vision", "my host#1", 42, "VisionPose", "vision/pose")
    assert k == "dronestab/d2/graph/vision/my_host_1/42/VisionPose/vision/pose"
    assert topics.parse_graph_key("d2", k) == topics.PublisherToken("vision", "my_host_1", 42, "VisionPose",
                                                                     "vision/pose")  # fmt: skip
    assert topics.parse_graph_key("d3", k) is None  # another drone's
    assert topics.parse_graph_key("d2", "dronestab/d2/graph/vision/h/notapid/T/x") is None
    assert topics.parse_graph_key("d2", "dronestab/d2/graph/vision/h/1/T") is None  # no topic
    since = topics.alive_since_key("d2", "ctl-7", 1234, "host a", 9)
    assert since == "dronestab/d2/alive/ctl-7/1234/host_a/9"
    assert topics.parse_alive_since_key("d2", since) == topics.ServiceStart("ctl-7", 1234, "host_a", 9)
    assert topics.parse_alive_since_key("d2", topics.alive_key("d2", "link")) is None  # the plain token
