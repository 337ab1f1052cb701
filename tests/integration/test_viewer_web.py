"""`dronestab view --web` end to end: the mock link flies the simulator in college-room, the viewer bridge serves
the rerun web viewer on loopback, and headless Chromium (Debian's, driven over the DevTools pipe) opens it.

Loads: the page is the rerun viewer and, under SwiftShader (~10-20 s at 640x400), shows the drone's front camera —
found in the screenshot by matching a picture decoded from `link/video` in this test. Updates: after that the time
panel's current time moves on as new data arrive (in live mode the viewer follows the newest sample). Also the web
server listens on 127.0.0.1 only, and the argument checks of `--web`.
"""

from __future__ import annotations

import threading
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from schemas import topics
from schemas.video import VideoFrame
from services.link.video_decode import H264Decoder
from services.viewer.bridge import Sinks, ViewerError
from services.viewer.web import LOOPBACK, WebViewer, WebViewerError, viewer_url
from tests.conftest import free_port
from tests.integration.conftest import service_processes, wait_until
from tests.integration.headless_chromium import CHROMIUM, HeadlessChromium

VIDEO_TIMEOUT_S = 120.0  # [s] software-rendered viewer on a shared 2-core machine: measured 12 s at 640x400
UPDATE_TIMEOUT_S = 60.0  # [s]
MATCH_MIN = 0.7  # normalised cross-correlation of the camera picture found in the page
SCALES = np.linspace(0.2, 1.0, 33)  # the camera panel's size relative to 640x360, searched


def camera_match(page_bgr: npt.NDArray[np.uint8], picture_grey: npt.NDArray[np.uint8]) -> float:
    """Best normalised correlation of the camera picture, at any scale in SCALES, anywhere in the page."""
    page = cv2.cvtColor(page_bgr, cv2.COLOR_BGR2GRAY)
    best = -1.0
    for s in SCALES:
        w, h = int(picture_grey.shape[1] * s), int(picture_grey.shape[0] * s)
        if w < 32 or h < 18 or w > page.shape[1] or h > page.shape[0]:
            continue
        tmpl = cv2.resize(picture_grey, (w, h), interpolation=cv2.INTER_AREA)
        best = max(best, float(cv2.matchTemplate(page, tmpl, cv2.TM_CCOEFF_NORMED).max()))
    return best


def timeline_area(page: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """The right half of the bottom time panel: the data-density bar and the current time (`22:00:53.861552Z`),
    which in live mode follows the newest sample time, so it changes only when new data reach the page."""
    h, w = page.shape[:2]
    return page[int(0.9 * h) :, int(0.45 * w) :]


def listening_addresses(port: int) -> set[str]:
    """IPv4 addresses with a TCP socket listening on `port` (from /proc/net/tcp)."""
    out: set[str] = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr_hex, port_hex = local.split(":")
        if state == "0A" and int(port_hex, 16) == port:  # 0A: LISTEN
            out.add(".".join(str(b) for b in reversed(bytes.fromhex(addr_hex))))
    return out


def test_web_sink_arguments_are_checked() -> None:
    with pytest.raises(ViewerError, match="differ from the serve port"):
        Sinks(web=True, web_port=9876, serve_port=9876)
    with pytest.raises(ViewerError, match="web port"):
        Sinks(web=True, web_port=70000)
    sinks = Sinks(web=True, serve_port=12345)
    assert sinks.grpc_url == "rerun+http://127.0.0.1:12345/proxy"
    expected = "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A12345%2Fproxy"
    assert viewer_url(9090, sinks.grpc_url) == expected


def test_web_viewer_refuses_a_taken_port() -> None:
    import socket

    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        s.listen()
        with pytest.raises(WebViewerError, match="already in use"):
            WebViewer.start("rerun", "rerun+http://127.0.0.1:1/proxy", s.getsockname()[1])


@pytest.mark.integration
def test_web_viewer_shows_the_live_flight_in_headless_chromium(router_endpoint, bus_factory, tmp_path) -> None:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is absent (Debian's chromium package; .ci/run installs it)")
    bus = bus_factory("tester")
    units: list[VideoFrame] = []
    lock = threading.Lock()

    def keep(frame: VideoFrame) -> None:  # Zenoh thread: append and return
        with lock:
            if len(units) < 120:
                units.append(frame)

    bus.subscribe(topics.LINK_VIDEO, VideoFrame, keep)
    grpc_port, web_port = free_port(), free_port()
    argvs = [["link", "--mock", "college-room"],
             ["view", "--web", "--web-port", str(web_port), "--serve-port", str(grpc_port)]]  # fmt: skip
    with service_processes(router_endpoint, argvs, bus, alive=["link", "viewer"]):
        url = viewer_url(web_port, f"rerun+http://{LOOPBACK}:{grpc_port}/proxy")

        def page_served() -> bool:
            try:
                with urllib.request.urlopen(url, timeout=2) as r:
                    return b"Rerun" in r.read()
            except OSError:
                return False

        wait_until(page_served, 30, "the web viewer's page on loopback", interval=0.2)
        assert listening_addresses(web_port) == {LOOPBACK}, "the web viewer must listen on 127.0.0.1 only"
        assert listening_addresses(grpc_port) == {LOOPBACK}, "the gRPC server must listen on 127.0.0.1 only"

        # One picture of the live video, decoded here, to look for in the page.
        wait_until(lambda: len(units) >= 60, 30, "video on link/video")
        decoder = H264Decoder("gray")
        with lock:
            frames = [f for u in units for f in decoder.decode(u.data, u.frame_type)]
        assert frames, f"no picture decoded from {len(units)} video units"
        picture = frames[-1].image

        with HeadlessChromium() as browser:
            browser.navigate(url)
            wait_until(lambda: browser.evaluate("document.title") == "Rerun Viewer", 60, "the viewer page", 0.5)
            assert browser.evaluate("document.querySelectorAll('canvas').length") >= 1

            scores: list[float] = []

            def camera_visible() -> bool:
                page = browser.screenshot()
                cv2.imwrite(str(tmp_path / "loaded.png"), page)
                scores.append(camera_match(page, picture))
                return scores[-1] >= MATCH_MIN

            wait_until(camera_visible, VIDEO_TIMEOUT_S, f"the front camera in the page ({tmp_path})", 1.0)
            loaded = cv2.imread(str(tmp_path / "loaded.png"))
            assert float(loaded.std()) > 20, "the page is blank"

            def time_moved() -> bool:
                page = browser.screenshot()
                cv2.imwrite(str(tmp_path / "later.png"), page)
                diff = np.abs(timeline_area(page).astype(np.int16) - timeline_area(loaded).astype(np.int16))
                return bool((diff.max(axis=2) > 40).mean() > 0.005)

            t0 = time.monotonic()
            wait_until(time_moved, UPDATE_TIMEOUT_S, f"the viewer's time to move with new data ({tmp_path})", 1.0)
            print(f"camera match {scores[-1]:.2f} after {len(scores)} screenshots; time moved in "
                  f"{time.monotonic() - t0:.1f} s; screenshots in {tmp_path}")  # fmt: skip
