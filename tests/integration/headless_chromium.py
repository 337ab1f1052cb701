"""Headless Chromium driven over the Chrome DevTools protocol on a pipe, for end-to-end tests of web pages.

No websocket or browser-automation package: Chromium's `--remote-debugging-pipe` reads JSON commands, each ended by
a NUL byte, on its fd 3 and writes replies and events the same way on its fd 4 (the transport Playwright and
Puppeteer use). One page (a flattened target session); calls are synchronous, events are dropped. The browser is
Debian's `chromium` (`/usr/bin/chromium`, installed by `.ci/run`); it gets a fresh profile in a temporary folder and
every flag that stops it reaching past loopback on its own (updates, sync, QUIC, background networking).
"""

from __future__ import annotations

import base64
import contextlib
import fcntl
import itertools
import json
import os
import select
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from types import TracebackType
from typing import Any, Final

import cv2
import numpy as np
import numpy.typing as npt

CHROMIUM: Final = Path("/usr/bin/chromium")
WINDOW_SIZE_PX: Final = (640, 400)  # [px] width, height of the viewport: SwiftShader draws every pixel on the CPU
# (measured: the rerun viewer showed the live camera after 12 s at 640x400, 55 s at 960x600 on the loaded machine)
CALL_TIMEOUT_S: Final = 30.0  # [s] longest wait for one reply
QUIT_TIMEOUT_S: Final = 10.0  # [s]

# Software WebGL: no GPU here, so SwiftShader draws (rerun's web viewer uses WebGPU, else WebGL 2).
FLAGS: Final = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--disable-dev-shm-usage",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--mute-audio",
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1, EXCLUDE localhost",  # the page reaches loopback only
)


class ChromiumError(RuntimeError):
    """The browser died, timed out or answered a command with an error."""


def _high_pipe() -> tuple[int, int]:
    """A pipe whose ends are numbered 10 or more, so the shell redirection to fds 3 and 4 cannot clobber them."""
    pair = []
    for fd in os.pipe():
        pair.append(fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10))
        os.close(fd)
    return pair[0], pair[1]


class HeadlessChromium:
    """`with HeadlessChromium() as b: b.navigate(url); png = b.screenshot()`."""

    def __init__(self, executable: Path = CHROMIUM, extra_flags: tuple[str, ...] = ()) -> None:
        self._profile = tempfile.mkdtemp(prefix="dronestab-chromium-")
        cmd_r, self._cmd_w = _high_pipe()  # we write commands, the browser reads them on its fd 3
        self._out_r, out_w = _high_pipe()  # the browser writes on its fd 4, we read
        argv = [str(executable), *FLAGS, *extra_flags, f"--user-data-dir={self._profile}",
                f"--window-size={WINDOW_SIZE_PX[0]},{WINDOW_SIZE_PX[1]}", "--remote-debugging-pipe",
                "about:blank"]  # fmt: skip
        # The pipe ends go to fds 3 and 4 by a bash redirection (no preexec_fn: this process has Zenoh threads).
        wire = f'exec 3<&{cmd_r} 4>&{out_w} {cmd_r}<&- {out_w}>&-; exec "$@"'
        self.process = subprocess.Popen(
            ["/bin/bash", "-c", wire, "bash", *argv],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            pass_fds=(cmd_r, out_w),
        )
        os.close(cmd_r)
        os.close(out_w)
        self._ids = itertools.count(1)
        self._buf = b""
        self._session: str | None = None
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self._session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        self.call("Page.enable")
        # No Runtime.enable: it would stream every console message over the pipe (the rerun viewer logs ~60 debug
        # lines a second under SwiftShader, ~17 000 in 4 min); Runtime.evaluate works without it.

    # --- the protocol -------------------------------------------------------------------------------------------
    def call(self, method: str, params: dict[str, Any] | None = None, timeout_s: float = CALL_TIMEOUT_S) -> Any:
        """Send one command (to the page session once attached) and return its result."""
        msg_id = next(self._ids)
        msg: dict[str, Any] = {"id": msg_id, "method": method, "params": params or {}}
        if self._session is not None:
            msg["sessionId"] = self._session
        self._send(msg)
        deadline = time.monotonic() + timeout_s
        while True:
            reply = self._read(deadline, method)
            if reply.get("id") == msg_id:
                if "error" in reply:
                    raise ChromiumError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def _send(self, msg: dict[str, Any]) -> None:
        os.write(self._cmd_w, json.dumps(msg).encode() + b"\0")

    def _read(self, deadline: float, what: str) -> dict[str, Any]:
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ChromiumError(f"no reply to {what} within the timeout")
            ready, _, _ = select.select([self._out_r], [], [], left)
            if ready:
                chunk = os.read(self._out_r, 1 << 20)
                if not chunk:
                    raise ChromiumError(f"chromium closed the pipe (exit {self.process.poll()}) during {what}")
                self._buf += chunk
        raw, self._buf = self._buf.split(b"\0", 1)
        out: dict[str, Any] = json.loads(raw)
        return out

    # --- conveniences -------------------------------------------------------------------------------------------
    def navigate(self, url: str) -> None:
        result = self.call("Page.navigate", {"url": url})
        if result.get("errorText"):
            raise ChromiumError(f"navigating to {url}: {result['errorText']}")

    def evaluate(self, expression: str) -> Any:
        """The JSON value of a JavaScript expression in the page."""
        result = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True})
        if "exceptionDetails" in result:
            raise ChromiumError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def screenshot(self) -> npt.NDArray[np.uint8]:
        """The viewport as an (H, W, 3) BGR image."""
        data = base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"})["data"])
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ChromiumError("the screenshot is not a PNG")
        return img.astype(np.uint8)

    def close(self) -> None:
        try:
            if self.process.poll() is None:
                try:
                    self._send({"id": next(self._ids), "method": "Browser.close"})  # the browser, not the page
                    self.process.wait(timeout=QUIT_TIMEOUT_S)
                except (OSError, subprocess.TimeoutExpired):
                    self.process.kill()
                    self.process.wait()
        finally:
            for fd in (self._cmd_w, self._out_r):
                with contextlib.suppress(OSError):
                    os.close(fd)
            shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> HeadlessChromium:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
