"""A service off the control path (vision) yields the CPU to the one on it (link → fusion → control).

On a loaded 2-core machine the link's navdata thread was runnable but not scheduled for up to a second (issue 7,
stop-vision: its UDP buffer filled, the kernel dropped 71-1090 packets, navdata reached fusion 0.3-1 s old and
control hovered on "fusion state old"). A late visual pose costs little (fusion predicts through it); late navdata
stops the hold. So vision lowers its own priority at start, by `TrackerConfig.process_nice`, relative to the priority
it was started with (under `nice -n 10` it runs at 15, the rest of the stack at 10).

Linux keeps a nice value per thread, and each session has its own scheduler *autogroup* whose weight is shared by its
threads (`/proc/sys/kernel/sched_autogroup_enabled`); the supervisor starts every service in a session of its own, so
between services only the autogroup's nice counts. `lower_priority` therefore sets every existing thread of this
process (threads started later inherit their creator's), and, when this process leads its session, its autogroup.
Raising a nice value needs no privilege; failures are reported, never raised (a priority is not worth a dead service).
"""

from __future__ import annotations

import os
from pathlib import Path

NICE_MAX = 19
_AUTOGROUP_ENABLED = Path("/proc/sys/kernel/sched_autogroup_enabled")


def _autogroup_nice(text: str) -> int:
    """The nice value of a /proc/<pid>/autogroup line ("/autogroup-1724 nice 0")."""
    parts = text.split()
    if len(parts) != 3 or parts[1] != "nice":
        raise ValueError(f"unexpected autogroup line {text.strip()!r}")
    return int(parts[2])


def lower_priority(by: int, proc: Path = Path("/proc/self")) -> list[str]:
    """Lower this process's CPU priority by `by` nice steps (0..19; 0: nothing). What was done, as log lines."""
    if not 0 <= by <= NICE_MAX:
        raise ValueError(f"nice increment {by} must be in [0, {NICE_MAX}]")
    if by == 0:
        return []
    done: list[str] = []
    try:
        tids = [int(t) for t in os.listdir(proc / "task")]
    except OSError:
        tids = [0]  # no /proc: the calling thread only
    for tid in tids:
        try:
            now = os.getpriority(os.PRIO_PROCESS, tid)
            os.setpriority(os.PRIO_PROCESS, tid, min(NICE_MAX, now + by))
        except OSError as e:  # a thread that just ended, or a system that refuses
            done.append(f"thread {tid}: nice not changed ({e})")
    done.append(f"nice +{by} on {len(tids)} thread(s), now {os.getpriority(os.PRIO_PROCESS, 0)}")
    try:
        leads_session = os.getsid(0) == os.getpid()
        enabled = _AUTOGROUP_ENABLED.read_text().strip() == "1"
    except OSError:
        return done
    if leads_session and enabled:
        group = proc / "autogroup"
        try:
            now = _autogroup_nice(group.read_text())
            group.write_text(f"{min(NICE_MAX, now + by)}\n")
            done.append(f"autogroup nice {now} -> {_autogroup_nice(group.read_text())}")
        except (OSError, ValueError) as e:
            done.append(f"autogroup nice not changed ({e})")
    return done
