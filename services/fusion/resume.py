"""Fusion's hand-off note to its own next process: the last estimate, so that a restarted fusion resumes from it.

Role: the fusion service (service.py) owns one note file (`dronestab fusion --resume-file PATH`; `dronestab up` gives
`RUN_DIR/fusion-resume.json`). Its worker writes the note every `NOTE_PERIOD_S` while the filter has used a visual
map (atomically: a temporary file renamed over the note) and removes it on a clean stop; a process that dies
(SIGKILL, a crash) leaves it behind, and the next process (the supervisor restarts it in ~1 s) reads it once at
start. Without the note a new fusion starts from nothing: its first navdata defines a new world at (0, 0) and its
first visual pose re-bases it (reset_counter + 1), so control carries its hold target over by the frame jump it
sees — which measures the drift of the outage, not a frame change — and the drone holds wherever the firmware's hover
left it, on a filter whose biases, disturbance and yaw offset are not yet learnt.

With a fresh note (`FusionConfig.resume_within_s`) the first navdata starts the filter from the note instead
(ekf.py `FusionFilter.resume`): the same world frame, `reset_counter`, map alignment and scale, the slow states
(navdata yaw offset, floor, velocity bias, disturbance) carried over the gap as their models say; attitude, yaw and
velocity from that navdata sample; the position the note's with its uncertainty grown by the drift the gap allows —
at least `resume_position_sigma_m`, above the control's covariance bound, so control keeps the firmware hover until
the first visual poses have pinned the position down (re-acquired through the gate like a lost track, no re-base),
and then flies back to its original target. Nothing here reads a clock: times are passed in (bus clock, ns).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Final

from dronestab import notefile
from services.fusion import model as m

log = logging.getLogger(__name__)

NOTE_PERIOD_S: Final = 0.2  # [s] the note is rewritten at most this often (a restart resumes ≤ this much older)
NS_PER_S: Final = 1_000_000_000


@dataclass(frozen=True)
class FusionNote:
    """The estimate a fusion process had: the 20-state mean and variances at the filter's time, and the frame."""

    t_ns: int  # bus clock when written
    t_filter_ns: int  # sample time of the state (the newest fused sample)
    x: tuple[float, ...]  # (16,) the mean (model.py's state order)
    var: tuple[float, ...]  # (16,) the covariance's diagonal
    reset_counter: int  # FusionState.reset_counter of the world frame
    map_reset_counter: int | None  # the visual map the alignment below belongs to
    scale: float  # [m per map unit]
    align_yaw: float  # [rad]
    align_offset: tuple[float, float, float]  # [m]
    altitude_seen: bool  # the floor state is known from the altimeter

    def age_s(self, t_ns: int) -> float:
        """[s] From the note's state to t_ns."""
        return (t_ns - self.t_filter_ns) / NS_PER_S


def write_note(path: Path, note: FusionNote) -> None:
    notefile.write_json_atomic(path, asdict(note))


def remove_note(path: Path) -> None:
    notefile.remove(path)


def read_note(path: Path) -> FusionNote | None:
    """The note at `path`, or None if there is none or it is unreadable or not finite (logged)."""
    try:
        raw = json.loads(path.read_text())
        mrc = raw["map_reset_counter"]
        note = FusionNote(
            t_ns=int(raw["t_ns"]),
            t_filter_ns=int(raw["t_filter_ns"]),
            x=tuple(float(v) for v in raw["x"]),
            var=tuple(float(v) for v in raw["var"]),
            reset_counter=int(raw["reset_counter"]),
            map_reset_counter=None if mrc is None else int(mrc),
            scale=float(raw["scale"]),
            align_yaw=float(raw["align_yaw"]),
            align_offset=(float(raw["align_offset"][0]), float(raw["align_offset"][1]), float(raw["align_offset"][2])),
            altitude_seen=bool(raw["altitude_seen"]),
        )
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
        log.warning("ignoring the fusion resume note %s: %s", path, exc)
        return None
    numbers = (*note.x, *note.var, note.scale, note.align_yaw, *note.align_offset)
    if len(note.x) != m.N_STATES or len(note.var) != m.N_STATES or not all(map(math.isfinite, numbers)):
        log.warning("ignoring the fusion resume note %s: not %d finite states", path, m.N_STATES)
        return None
    if note.scale <= 0.0 or min(note.var) < 0.0:
        log.warning("ignoring the fusion resume note %s: scale %.3g, variances must be positive", path, note.scale)
        return None
    return note
