"""`dronestab docs`: the generated documentation is current (docs/architecture.svg and the generated blocks of
docs/services/*.md are exactly what the code gives today), the bus-call scanner reads what it claims to, and the
declarations it cannot derive (the recorder's raw subscriber) match the code."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest

from dronestab.config import SECTIONS
from dronestab.docgen import arch_svg, build, pages
from dronestab.docgen.wiring import ANY, REPO_ROOT, SERVICES, scan, scan_source
from schemas import topics


def test_generated_docs_are_current() -> None:
    old = build.stale()
    assert not old, f"out of date (run `dronestab docs`): {', '.join(map(str, old))}"


def test_architecture_svg_is_well_formed_and_names_every_service_and_topic() -> None:
    text = (REPO_ROOT / build.ARCHITECTURE).read_text()
    root = ET.fromstring(text)
    assert root.tag.endswith("svg")
    words = {el.text for el in root.iter() if el.tag.endswith("text")}
    for s in SERVICES:
        assert s.name in words
    for t, cls in topics.TOPICS.items():
        assert f"{t}  ·  {cls.__name__}" in words


def test_scanner_reads_the_services_bus_calls() -> None:
    w = scan()
    assert w["fusion"].subscribes == {topics.LINK_NAVDATA, topics.VISION_POSE, topics.CONTROL_COMMAND}
    assert w["fusion"].publishes == {topics.FUSION_STATE}
    assert w["link"].subscribes == {topics.CONTROL_COMMAND}
    assert {"takeoff", "land", "emergency"} <= w["link"].serves  # a loop over a literal tuple
    assert w["control"].serves == {"hold", "goto", "init"}
    assert w["control"].requests == {"land", "keyframe"}  # through its OpsPort
    assert topics.SIM_TRUTH in w["viewer"].subscribes  # a loop over self._handlers, a dict literal
    assert topics.VISION_KEYFRAME not in w["viewer"].subscribes
    assert w["mapper"].subscribes == {topics.VISION_KEYFRAME, topics.VISION_STATS}  # one class of a two-class module
    assert ANY in w["ops"].requests  # `dronestab ctl VERB`


def test_scanner_on_scripted_source() -> None:
    src = """
from schemas import topics
class S:
    def __init__(self, bus, port):
        self._h = {topics.LINK_STATUS: 1, "vision/map": 2}
        for t in self._h:
            bus.subscribe(t, object, print)
        bus.publisher(topics.FUSION_STATE)
        for verb, fn in (("hold", 1), ("goto", 2)):
            bus.serve_ops(verb, fn)
        self.bus.request(self.verb)
        self.controller.request("land")  # not a bus: ignored
        port.submit("keyframe", 1.0)
"""
    w = scan_source(src, "S")
    assert w.subscribes == {topics.LINK_STATUS, topics.VISION_MAP}
    assert w.publishes == {topics.FUSION_STATE}
    assert w.serves == {"hold", "goto"}
    assert w.requests == {ANY, "keyframe"}
    with pytest.raises(ValueError, match="class T"):
        scan_source(src, "T")


def test_recorder_declaration_matches_its_key_expression() -> None:
    from services.recorder.record import RecorderConfig

    spec = next(s for s in SERVICES if s.name == "recorder")
    assert ANY in spec.extra_subscribes
    assert RecorderConfig(path=REPO_ROOT / "x.mcap").key_expr == f"{topics.PREFIX}/{topics.DEFAULT_DRONE_ID}/**"


def test_every_deployment_section_and_service_is_documented() -> None:
    specs = [spec for p in (REPO_ROOT / build.SERVICE_PAGES).glob("*.md") for spec in pages.block_specs(p.read_text())]
    documented = {spec.split(" ", 1)[1] for spec in specs if spec.startswith("params ")}
    sections = set(SECTIONS) - {"bus"}
    assert sections <= documented, f"sections without a parameter table: {sorted(sections - documented)}"
    on_pages = {spec.split(" ", 1)[1] for spec in specs if spec.startswith("bus ")}
    assert {s.name for s in SERVICES} == on_pages


def test_bad_block_specs_are_reported() -> None:
    with pytest.raises(pages.DocgenError, match="unknown generated block"):
        pages.render_block("tables fusion", {})
    with pytest.raises(pages.DocgenError, match="no such section"):
        pages.render_block("params nosuch", {})
    with pytest.raises(pages.DocgenError, match="no command"):
        pages.render_block("cli nosuch", {})


def test_render_is_deterministic() -> None:
    w = scan()
    assert arch_svg.render(w) == arch_svg.render(scan())
