"""Which files under a folder are logs, and the output folder name of each (one plain, unique name)."""

from __future__ import annotations

import hashlib
import os
import unicodedata
from collections.abc import Iterable, Sequence
from pathlib import Path

from .._atomic import read_manifest
from ..errors import ConfigError, QuadflowError
from .state import MARKER_NAME

__all__ = ["FLIGHT_EXTENSION", "LOG_EXTENSIONS", "find_logs", "log_ids", "safe_component"]

LOG_EXTENSIONS = (".tlog", ".bin", ".log", ".ulg")
"""Suffixes (any case) of files always taken as logs (the format is then told from the content)."""
FLIGHT_EXTENSION = ".npz"
"""Suffix of saved Flights (taken when the file is one :meth:`quadflow.Flight.save` wrote)."""

_MAX_NAME = 96
_SKIP_DIRS = {"__pycache__", "node_modules"}


def _is_output_dir(d: Path) -> bool:
    return (d / MARKER_NAME).is_file() or read_manifest(d) is not None


def find_logs(folder: str | os.PathLike[str], *, exclude: Iterable[str | os.PathLike[str]] = (),
              max_ignored: int = 20) -> tuple[list[Path], list[str], int]:
    """The logs under ``folder`` (a folder, or one log file), in sorted path order.

    A file is a log when its suffix is one of :data:`LOG_EXTENSIONS` (its format is told from its content when
    it is read: a corrupt or empty one becomes a failure row), a ``.npz`` that :meth:`quadflow.Flight.save`
    wrote, or any other file whose first bytes are those of a log (:func:`quadflow.sources.logs.detect_kind`).
    Hidden files and folders, folders in ``exclude`` and folders quadflow wrote (report folders, batch output
    folders) are skipped; symbolic links to folders are not followed.

    Returns ``(logs, ignored, n_ignored)``: the logs, up to ``max_ignored`` paths (relative to ``folder``) of the
    other files, and how many other files there were.
    """
    from .._atomic import is_flight_file
    from ..sources.logs import detect_kind

    root = Path(folder).expanduser()
    if root.is_file():
        return [root], [], 0
    if not root.is_dir():
        raise ConfigError(f"{root}: no such folder")
    skip = {Path(p).expanduser().resolve() for p in exclude}
    logs: list[Path] = []
    ignored: list[str] = []
    n_ignored = 0
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        d = Path(dirpath)
        keep = []
        for name in sorted(dirnames):
            sub = d / name
            if name.startswith(".") or name in _SKIP_DIRS or sub.resolve() in skip or _is_output_dir(sub):
                continue
            keep.append(name)
        dirnames[:] = keep
        for name in sorted(filenames):
            p = d / name
            if name.startswith(".") or not p.is_file():
                continue
            suffix = p.suffix.lower()
            if suffix in LOG_EXTENSIONS:
                logs.append(p)
                continue
            if suffix == FLIGHT_EXTENSION:
                ok = is_flight_file(p)
            else:
                try:
                    detect_kind(p)
                    ok = True
                except QuadflowError:
                    ok = False
            if ok:
                logs.append(p)
            else:
                n_ignored += 1
                if len(ignored) < max_ignored:
                    ignored.append(p.relative_to(root).as_posix())
    return sorted(logs, key=lambda p: p.relative_to(root).as_posix()), ignored, n_ignored


def safe_component(text: str) -> str:
    """``text`` as one plain file name: NFC-normalised, characters other than letters, digits, ``-``, ``_`` and
    ``.`` replaced by ``_``, no leading dot, not empty, at most 96 characters."""
    t = unicodedata.normalize("NFC", str(text))
    out = "".join(c if (c.isalnum() or c in "-_.") and c.isprintable() else "_" for c in t)
    out = out.lstrip(".") or "_"
    if out.startswith("-"):
        out = "_" + out[1:]
    return out[:_MAX_NAME]


def _short_hash(text: str) -> str:
    return hashlib.sha1(text.encode("utf-8", "surrogateescape")).hexdigest()[:8]


def log_ids(rels: Sequence[str]) -> dict[str, str]:
    """Map each relative log path (POSIX, as :func:`find_logs` gives them relative to the folder) to its output
    folder name: one plain, unique name whatever the path holds (``..``, absolute paths, backslashes, control
    characters, unicode, the same file name in different sub-folders)."""
    first: dict[str, str] = {}
    for rel in rels:
        parts = [p for p in str(rel).replace("\\", "/").split("/") if p not in ("", ".")]
        natural = "__".join(parts) or "_"
        name = "__".join(safe_component(p) for p in parts) or "_"
        if name != natural or len(name) > _MAX_NAME:
            name = f"{name[:_MAX_NAME]}~{_short_hash(str(rel))}"
        first[rel] = name
    counts: dict[str, int] = {}
    for n in first.values():
        counts[n.lower()] = counts.get(n.lower(), 0) + 1
    out = {}
    for rel, n in first.items():
        if counts[n.lower()] > 1:  # also case-insensitive file systems
            n = f"{n[:_MAX_NAME]}~{_short_hash(str(rel))}"
        out[rel] = n
    return out
