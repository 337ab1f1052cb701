"""Control's hand-off note to its own next process: the hold it was flying, so that a restarted control resumes it.

Role: the control service (service.py) owns one `ResumeNote` file (`dronestab control --resume-file PATH`;
`dronestab up` gives `RUN_DIR/control-resume.json`). From the control thread it writes the note while a hold or goto
program is active (at most every `NOTE_PERIOD_S`, atomically: a temporary file renamed over the note), removes it
when the program ends and when the service stops cleanly, and reads it once at start. A process that dies mid-hold
(SIGKILL, a crash) leaves the note behind; the supervisor restarts control (~0.5 s) and the new process asks the
hold itself — an `ops/hold` request at the note's target, through the same checks as an operator's — once the drone
flies and fusion's state is fresh, as long as the note is younger than `RESUME_WITHIN_S`. If fusion's frame changed
meanwhile (its reset_counter differs: a re-based map, a restarted fusion) the target means nothing any more: it
holds where the drone is instead. The map-initialisation manoeuvre is not resumed (the operator asks ops/init again);
an operator request arriving first wins. Nothing here reads a clock: times are passed in (bus clock, ns).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Final

from dronestab import notefile
from schemas.fusion_state import FusionState
from schemas.ops import OpsRequest

log = logging.getLogger(__name__)

RESUME_WITHIN_S: Final = 10.0  # [s] an older note is ignored (longer than the supervisor's first restart delays)
NOTE_PERIOD_S: Final = 0.5  # [s] the note is rewritten at most this often while a hold flies
RESUMABLE_PROGRAMS: Final = frozenset({"hold", "goto"})
NS_PER_S: Final = 1_000_000_000


@dataclass(frozen=True)
class ResumeNote:
    """The hold a control process was flying: its world-frame target and the fusion frame it was expressed in."""

    t_ns: int  # bus clock when written
    program: str  # hold | goto (either resumes as a hold at the target)
    x: float  # [m] world
    y: float  # [m] world
    z: float  # [m] world, up
    yaw: float  # [rad]
    reset_counter: int  # FusionState.reset_counter the target belongs to

    def age_s(self, now_ns: int) -> float:
        return (now_ns - self.t_ns) / NS_PER_S

    def fresh(self, now_ns: int) -> bool:
        return -1.0 <= self.age_s(now_ns) <= RESUME_WITHIN_S

    def request(self, state: FusionState | None) -> OpsRequest:
        """The ops/hold to ask: at the target if fusion's frame is the note's, else here (a bare hold)."""
        if state is not None and state.reset_counter == self.reset_counter:
            return OpsRequest(verb="hold", x=self.x, y=self.y, z=self.z, yaw=self.yaw, requester="control-resume")
        return OpsRequest(verb="hold", requester="control-resume")


def write_note(path: Path, note: ResumeNote) -> None:
    notefile.write_json_atomic(path, asdict(note))


def remove_note(path: Path) -> None:
    notefile.remove(path)


def read_note(path: Path) -> ResumeNote | None:
    """The note at `path`, or None if there is none or it is unreadable (logged)."""
    try:
        raw = json.loads(path.read_text())
        note = ResumeNote(
            t_ns=int(raw["t_ns"]),
            program=str(raw["program"]),
            x=float(raw["x"]),
            y=float(raw["y"]),
            z=float(raw["z"]),
            yaw=float(raw["yaw"]),
            reset_counter=int(raw["reset_counter"]),
        )
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("ignoring the resume note %s: %s", path, exc)
        return None
    if note.program not in RESUMABLE_PROGRAMS or not all(map(math.isfinite, (note.x, note.y, note.z, note.yaw))):
        log.warning("ignoring the resume note %s: %s", path, note)
        return None
    return note
