"""Small helpers shared by the peer, scaling and run-all benchmarks: machine description, atomic result writing."""

from __future__ import annotations

import json
import os
import platform
import subprocess
from pathlib import Path
from typing import Any

from quadflow._atomic import atomic_write_text
from quadflow._validate import json_safe

REPO = Path(__file__).resolve().parents[1]


def git_commit() -> str:
    """The checkout's commit (with ``+dirty`` when the tree has changes), or ``unknown``."""
    try:
        c = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=20)
        d = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO, capture_output=True,
                           text=True, timeout=20)
        return c.stdout.strip() + ("+dirty" if d.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def machine() -> dict[str, Any]:
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return {"platform": platform.platform(), "machine": platform.machine(), "processor": platform.processor(),
            "python": platform.python_version(), "cpus": os.cpu_count(), "load_average_1min": load[0],
            "note": f"{os.cpu_count()}-core machine, load average {load[0]:.1f} at the time: wall times are "
                    "inflated on a shared machine; ratios measured in the same run are the headline"}


def write_atomic(path: Path, text: str) -> None:
    """``text`` to ``path`` atomically (quadflow's own writer: a temporary file renamed into place)."""
    atomic_write_text(path, text)


def write_result(path: Path, obj: dict[str, Any], md: str | None = None) -> None:
    """``obj`` as JSON at ``path`` (non-finite floats as null, arrays as lists) and ``md`` beside it (.md)."""
    write_atomic(path, json.dumps(json_safe(obj), indent=1) + "\n")
    if md is not None:
        write_atomic(path.with_suffix(".md"), md)
