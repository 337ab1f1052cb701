"""Hand-off notes between a service's processes (control's and fusion's `--resume-file`): one JSON document written
atomically (a temporary file renamed over the note, so a reader never sees half of one) and removed when done."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def write_json_atomic(path: Path, doc: Any) -> None:
    """Write `doc` as one JSON line to `path` through `path.tmp` and a rename."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc) + "\n")
    os.replace(tmp, path)


def remove(path: Path) -> None:
    """Remove the note if there is one."""
    path.unlink(missing_ok=True)
