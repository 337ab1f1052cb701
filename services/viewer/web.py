"""The rerun web viewer on loopback (`dronestab view --web`): serves the viewer's HTML/wasm over HTTP on 127.0.0.1 so
a browser shows the live recording without a native viewer.

Role: started by `services.viewer.bridge.run_viewer` (the bridge's main thread) after the recording's in-process gRPC
server exists; stopped when the bridge stops. Why a child process: rerun-sdk 0.41's in-process
`rr.serve_web_viewer` always binds 0.0.0.0 (measured with `ss -ltn`), which would offer the recording to the whole
network; the bundled `rerun` CLI takes `--bind`, so this module runs
`rerun --serve-web --bind 127.0.0.1 --web-viewer-port PORT <grpc url>`, which serves only the web viewer (no gRPC
server of its own) pointed at the bridge's gRPC server (also on 127.0.0.1). The browser then talks gRPC-web to that
server directly; every entity the bridge logs is in the page, live, and a late page gets the buffered history.
"""

from __future__ import annotations

import os
import socket
import subprocess
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Final

LOOPBACK: Final = "127.0.0.1"  # the web viewer binds here only
DEFAULT_WEB_PORT: Final = 9090  # rerun's default web viewer port
START_TIMEOUT_S: Final = 20.0  # [s] longest wait for the HTTP port to accept connections
STOP_TIMEOUT_S: Final = 5.0  # [s] SIGTERM, then SIGKILL after this long
POLL_S: Final = 0.05  # [s] readiness poll period


class WebViewerError(RuntimeError):
    """The web viewer cannot be served (port taken, no rerun executable, the server exited)."""


def viewer_url(web_port: int, grpc_url: str) -> str:
    """The page to open: the web viewer on loopback, told which gRPC server to connect to."""
    return f"http://{LOOPBACK}:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"


def _rerun_binary(rerun_executable: str) -> str:
    """The viewer binary itself: rerun-sdk's `rerun` script only runs `rerun_cli/rerun` as its child, and a SIGTERM
    to the script would leave that child serving."""
    try:
        import rerun_cli
    except ImportError:
        return rerun_executable
    binary = Path(rerun_cli.__file__).parent / "rerun"
    return str(binary) if binary.is_file() else rerun_executable


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((LOOPBACK, port))
        except OSError:
            return False
    return True


def _accepts(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex((LOOPBACK, port)) == 0


@dataclass
class WebViewer:
    """A running `rerun --serve-web` child process serving the web viewer on 127.0.0.1:`web_port`."""

    process: subprocess.Popen[bytes]
    web_port: int
    url: str

    @classmethod
    def start(cls, rerun_executable: str, grpc_url: str, web_port: int = DEFAULT_WEB_PORT) -> WebViewer:
        """Start the server and wait until its HTTP port accepts connections; raise WebViewerError if it cannot."""
        if not 1 <= web_port <= 65535:
            raise WebViewerError(f"web port must be in [1, 65535], got {web_port}")
        if not _port_free(web_port):
            raise WebViewerError(f"web port {LOOPBACK}:{web_port} is already in use; choose another with --web-port")
        argv = [
            _rerun_binary(rerun_executable),
            "--serve-web",
            "--bind",
            LOOPBACK,
            "--web-viewer-port",
            str(web_port),
            grpc_url,
        ]
        env = {**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "warn")}
        proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        deadline = time.monotonic() + START_TIMEOUT_S
        while not _accepts(web_port):
            if proc.poll() is not None:
                raise WebViewerError(f"the rerun web viewer server exited with {proc.returncode} ({' '.join(argv)})")
            if time.monotonic() > deadline:
                cls._terminate(proc)
                raise WebViewerError(f"the rerun web viewer did not listen on {LOOPBACK}:{web_port} within "
                                     f"{START_TIMEOUT_S:.0f} s")  # fmt: skip
            time.sleep(POLL_S)
        return cls(proc, web_port, viewer_url(web_port, grpc_url))

    def stop(self) -> None:
        """SIGTERM the server (SIGKILL if it lingers) and reap it."""
        self._terminate(self.process)

    @staticmethod
    def _terminate(proc: subprocess.Popen[bytes]) -> None:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
