"""Supervisor restart policy with real child processes: bounded backoff, a crash-looping service is left down
while the others keep running, and the exit status says a service failed."""

from __future__ import annotations

import io
import sys

import pytest

from services.supervisor.supervisor import ServiceSpec, Supervisor
from tests.conftest import free_port
from tests.integration.conftest import wait_until

pytestmark = pytest.mark.integration


def test_crash_loop_is_left_down_and_reported(tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = io.StringIO()
    specs = [
        ServiceSpec("steady", (sys.executable, "-c", "import time; time.sleep(60)")),
        ServiceSpec("crasher", (sys.executable, "-c", "import sys; print('boom'); sys.exit(3)")),
    ]
    sup = Supervisor(specs, router_listen=(endpoint,), connect=(endpoint,), drone_id="ardrone", run_dir=tmp_path,
                     max_restarts=2, restart_window_s=60.0, out=out)  # fmt: skip
    rc = sup.run(duration_s=6.0)
    text = out.getvalue()
    assert rc == 1, text
    assert text.count("crasher exited with 3; restarting in") == 2
    assert "restarting in 0.5 s" in text and "restarting in 1.0 s" in text  # backoff doubles
    assert "crasher exited with 3 3 times within 60 s: left down, the rest keep running" in text
    assert "[crasher] boom" in text  # one log stream with a per-service prefix
    assert "steady stopped" in text and "steady restarted" not in text
    assert (tmp_path / "run.log").read_text().count("[crasher] boom") == 3


def test_cpu_of_a_process_tree_counts_its_children() -> None:
    """A parent that only waits and a child that burns ~0.3 s of CPU: the tree's CPU time includes the child's."""
    import subprocess as sp
    import sys as _sys

    from services.supervisor.supervisor import process_tree_cpu_s

    code = (
        "import subprocess, sys; c = subprocess.Popen([sys.executable, '-c', "
        "'import time\\nt = time.process_time()\\nwhile time.process_time() - t < 0.3: pass\\ninput()'], "
        "stdin=subprocess.PIPE); print('go', flush=True); input(); c.communicate(b'\\n')"
    )
    parent = sp.Popen([_sys.executable, "-c", code], stdin=sp.PIPE, stdout=sp.PIPE)
    try:
        assert parent.stdout is not None and parent.stdout.readline().strip() == b"go"
        wait_until(lambda: (process_tree_cpu_s(parent.pid) or 0.0) >= 0.3, 10, "the child's CPU time")
    finally:
        parent.communicate(b"\n", timeout=10)
    assert process_tree_cpu_s(parent.pid) is None  # gone
