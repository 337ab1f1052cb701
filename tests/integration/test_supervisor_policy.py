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


def test_a_service_that_ran_for_a_while_is_restarted_at_once(tmp_path, monkeypatch) -> None:
    """A crash after STABLE_RUN_S of running (a killed service in flight) costs no restart delay; the crash loop
    above still backs off."""
    from services.supervisor import supervisor

    monkeypatch.setattr(supervisor, "STABLE_RUN_S", 0.5)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = io.StringIO()
    specs = [ServiceSpec("ends", (sys.executable, "-c", "import time; time.sleep(1.0)"))]
    sup = Supervisor(specs, router_listen=(endpoint,), connect=(endpoint,), drone_id="ardrone", run_dir=tmp_path,
                     max_restarts=10, restart_window_s=60.0, out=out)  # fmt: skip
    sup.run(duration_s=3.5)
    text = out.getvalue()
    assert "ends exited with 0; restarting in 0.0 s" in text, text
    assert "restarting in 0.5 s" not in text


SPARE_SCRIPT = """
import sys, time
if "--standby" in sys.argv and sys.stdin.readline().strip() != "go":
    sys.exit(0)
from dronestab.bus import Bus, BusOptions
bus = Bus.open(BusOptions(connect=(sys.argv[1],)), "ardrone", "svc")
print("joined", flush=True)
time.sleep(60)
"""


def test_a_standby_service_restarts_from_its_warm_spare(tmp_path, monkeypatch) -> None:
    """The spare starts once the service is alive, waits off the bus, and becomes the service at a SIGKILL; a new
    spare follows; the stop ends the waiting spare cleanly (EOF on its stdin)."""
    import signal
    import threading

    from services.supervisor import supervisor

    monkeypatch.setattr(supervisor, "SPARE_AFTER_S", 0.2)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = io.StringIO()
    spec = ServiceSpec("svc", (sys.executable, "-c", SPARE_SCRIPT, endpoint), standby=True)
    sup = Supervisor([spec], router_listen=(endpoint,), connect=(endpoint,), drone_id="ardrone", run_dir=tmp_path,
                     out=out)  # fmt: skip
    runner = threading.Thread(target=sup.run, daemon=True)
    runner.start()
    child = sup.children[0]
    try:
        wait_until(lambda: child.spare is not None, 30, "the warm spare")
        spare = child.spare
        assert spare is not None and spare.poll() is None
        wait_until(lambda: "[svc] joined" in out.getvalue(), 10, "the service's output")
        assert out.getvalue().count("[svc] joined") == 1  # the spare waits: it has not joined
        first = child.proc
        assert first is not None
        first.send_signal(signal.SIGKILL)
        wait_until(lambda: child.proc is spare, 10, "the spare taking over")
        wait_until(lambda: out.getvalue().count("[svc] joined") == 2, 30, "the spare joining the bus")
        assert "svc restarted (start #2) from its warm spare" in out.getvalue()
        wait_until(lambda: child.spare is not None and child.spare is not spare, 30, "a new warm spare")
        second_spare = child.spare
    finally:
        sup.stop_requested.set()
        runner.join(timeout=60)
    assert second_spare is not None and second_spare.returncode == 0  # told to stop while waiting: a clean exit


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
