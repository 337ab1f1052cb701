"""`dronestab.runner.interrupt_on_stop_signals` (used by `eval hold`, `eval faults` and `eval soak`): a SIGTERM,
or a SIGINT to a process that a shell started in the background (SIGINT ignored), still runs the tool's `finally`
blocks — where the evaluations stop the stack they started — instead of ending the process at once (issue 7: an
`eval faults` stopped by SIGTERM left its sim, link, fusion, control and vision running)."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

CHILD = """
import signal, sys, time
if sys.argv[2] == "ignore-int":
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # as a shell's background job starts
if sys.argv[3] == "install":
    from dronestab.runner import interrupt_on_stop_signals
    interrupt_on_stop_signals()
try:
    print("ready", flush=True)
    time.sleep(60)
finally:
    open(sys.argv[1], "w").write("cleaned up")
"""


def _run(tmp_path: Path, sig: signal.Signals, ignore_int: bool, install: bool) -> tuple[str | None, int]:
    marker = tmp_path / f"marker-{sig.name}-{ignore_int}-{install}"
    args = [
        sys.executable,
        "-c",
        CHILD,
        str(marker),
        "ignore-int" if ignore_int else "-",
        "install" if install else "-",
    ]
    root = Path(__file__).resolve().parents[2]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, text=True, cwd=root)
    try:
        assert p.stdout is not None
        assert p.stdout.readline().strip() == "ready"  # the handler is in place: signal now
        p.send_signal(sig)
        try:
            code = p.wait(timeout=10 if install else 3)  # without the handler an ignored SIGINT never ends it
        except subprocess.TimeoutExpired:  # the signal was ignored
            p.kill()
            code = p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    return (marker.read_text() if marker.exists() else None), code


@pytest.mark.parametrize(("sig", "ignore_int"), [(signal.SIGTERM, False), (signal.SIGINT, True)])
def test_a_stop_signal_runs_the_finally_blocks(tmp_path: Path, sig: signal.Signals, ignore_int: bool) -> None:
    text, code = _run(tmp_path, sig, ignore_int, install=True)
    assert text == "cleaned up"
    assert code != 0  # still reported as interrupted


@pytest.mark.parametrize(("sig", "ignore_int"), [(signal.SIGTERM, False), (signal.SIGINT, True)])
def test_without_it_the_process_ends_without_cleaning_up(tmp_path: Path, sig: signal.Signals, ignore_int: bool) -> None:
    text, _ = _run(tmp_path, sig, ignore_int, install=False)
    assert text is None  # what the evaluations did before
