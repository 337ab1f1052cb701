"""Shared pieces of the benchmarks: robust statistics and a description of the machine the run was made on."""

from __future__ import annotations

import contextlib
import datetime
import importlib.metadata
import os
import platform
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("dronestab", "eclipse-zenoh", "msgspec", "av", "numpy", "opencv-python-headless")


def stats(values: Sequence[float]) -> dict[str, float]:
    """median, p90, p99, min, max and n of a sample (linear-interpolated percentiles)."""
    if not values:
        raise ValueError("no samples")
    arr = np.asarray(values, dtype=float)
    median, p90, p99 = (float(v) for v in np.percentile(arr, [50, 90, 99]))
    return {"median": median, "p90": p90, "p99": p99, "min": float(arr.min()), "max": float(arr.max()), "n": len(arr)}


def _cpu_model() -> str:
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def git_info() -> dict[str, Any]:
    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(
                ["git", "-C", str(REPO_ROOT), *args], capture_output=True, text=True, timeout=5, check=True
            )
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout.strip()

    status = git("status", "--porcelain")
    return {"commit": git("rev-parse", "HEAD"), "dirty": None if status is None else bool(status)}


def machine_info() -> dict[str, Any]:
    packages: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            packages[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            packages[name] = None
    import av  # already imported by video_decode

    return {
        "cpu_count": os.cpu_count(),
        "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "cpu_model": _cpu_model(),
        "loadavg_before": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "python_implementation": platform.python_implementation(),
        "ffmpeg": getattr(av, "ffmpeg_version_info", None),
        "packages": packages,
    }


def result_header(benchmark: str, quick: bool) -> dict[str, Any]:
    """The first fields of a benchmark's result: its name, the UTC date, quick or not, the machine and the git state."""
    return {
        "benchmark": benchmark,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "quick": quick,
        "machine": machine_info(),
        "git": git_info(),
    }
