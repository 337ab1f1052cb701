"""dronestab/priority.py: vision lowers its own CPU priority (every thread, and the autogroup of its session) so
that the control path is scheduled first; checked on real child processes."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from dronestab.priority import _autogroup_nice, lower_priority

CHILD = textwrap.dedent(
    """
    import json, os, sys, threading
    from dronestab.priority import lower_priority
    ev = threading.Event()
    t = threading.Thread(target=ev.wait, daemon=True)
    t.start()  # a thread that exists before: it must be lowered too
    before = os.getpriority(os.PRIO_PROCESS, 0)
    log = lower_priority(int(sys.argv[1]))
    later = []
    t2 = threading.Thread(target=lambda: later.append(os.getpriority(os.PRIO_PROCESS, 0)))
    t2.start(); t2.join()  # one started after inherits it
    tids = [int(x) for x in os.listdir("/proc/self/task")]
    nices = sorted({os.getpriority(os.PRIO_PROCESS, tid) for tid in tids})
    group = open("/proc/self/autogroup").read() if os.path.exists("/proc/self/autogroup") else ""
    print(json.dumps({"before": before, "nices": nices, "later": later[0], "group": group, "log": log}))
    """
)


def _run(by: int, new_session: bool) -> dict[str, object]:
    out = subprocess.run([sys.executable, "-c", CHILD, str(by)], capture_output=True, text=True, timeout=60,
                         start_new_session=new_session, check=True)  # fmt: skip
    return json.loads(out.stdout)  # type: ignore[no-any-return]


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_every_thread_is_lowered_and_new_threads_inherit_it() -> None:
    r = _run(3, new_session=False)
    want = min(19, int(r["before"]) + 3)  # type: ignore[call-overload]
    assert r["nices"] == [want] and r["later"] == want, r


@pytest.mark.skipif(
    not Path("/proc/sys/kernel/sched_autogroup_enabled").exists()
    or Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() != "1",
    reason="the kernel has no scheduler autogroups",
)
def test_a_session_leader_lowers_its_autogroup() -> None:
    r = _run(4, new_session=True)
    assert _autogroup_nice(str(r["group"])) == 4, r  # a new session's autogroup starts at nice 0
    lone = _run(4, new_session=False)  # not a session leader: the parent's group is left alone
    assert not any("autogroup" in line for line in lone["log"]), lone  # type: ignore[union-attr]


def test_bad_increments_are_refused_and_zero_does_nothing() -> None:
    with pytest.raises(ValueError, match="must be in"):
        lower_priority(-1)
    with pytest.raises(ValueError, match="must be in"):
        lower_priority(20)
    assert lower_priority(0) == []
    assert _autogroup_nice("/autogroup-1724 nice 7\n") == 7
    with pytest.raises(ValueError, match="unexpected"):
        _autogroup_nice("garbage")
