"""The batch output folder's state: its checks, the exclusive lock, the marker, per-log records and resuming.

Files (names below): ``quadflow-batch.json`` (the marker: settings, ``"complete"``), ``.quadflow-batch.lock``
(held by the process running the batch), ``<log id>/batch-record.json`` (what was done for a log).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import socket
import sys
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .._atomic import atomic_write_text, read_manifest
from .._validate import json_safe
from ..errors import ConfigError, OutputLocked, OutputRefused, QuadflowError

if TYPE_CHECKING:  # pragma: no cover
    from .settings import BatchSettings

__all__ = ["CONSISTENCY_JSON", "LOCK_NAME", "MARKER_NAME", "OLD_SEGMENT_RE", "RECORD_NAME", "SEGMENT_RE",
           "adopt_old_layout", "batch_lock", "cached_rows", "clear_summary", "prepare_out_dir", "read_marker",
           "remove_stale", "write_marker", "write_record"]

MARKER_NAME = "quadflow-batch.json"
RECORD_NAME = "batch-record.json"
LOCK_NAME = ".quadflow-batch.lock"
SUMMARY_CSV = "summary.csv"
SUMMARY_HTML = "index.html"
CONSISTENCY_JSON = "consistency.json"
FLEET_DIR = "fleet"
MARKER_SCHEMA = 1
RECORD_FORMAT = "quadflow.batch-record"
SEGMENT_RE = re.compile(r"segment([1-9][0-9]*)")
"""A mission's report folder in a log's folder: ``segment<N>`` (:func:`quadflow.pipeline.segment_folder`)."""
OLD_SEGMENT_RE = re.compile(r"seg([1-9][0-9]*)")
"""The name earlier versions gave it: ``seg<N>`` (adopted by :func:`adopt_old_layout`)."""


# ============================================================================================ the lock
def _try_lock(fd: int) -> bool:
    """Take an exclusive, non-blocking lock on the open file ``fd``; False when another process holds it."""
    if sys.platform == "win32":  # pragma: no cover - Windows (no fcntl)
        import msvcrt

        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        except OSError:
            return False
        return True
    import fcntl

    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError as e:  # a file system without locks: say so rather than run unprotected in silence
        raise QuadflowError(f"cannot lock {e.filename or 'the batch output folder'} ({e.strerror or e}); the "
                            "file system does not support file locks") from None
    return True


@contextlib.contextmanager
def batch_lock(out: Path) -> Iterator[Path]:
    """Hold the exclusive lock of the batch output folder ``out`` for the block (:data:`LOCK_NAME` inside it).

    A second batch into the same folder (another process, on this machine or one sharing the folder) gets
    :class:`~quadflow.errors.OutputLocked` naming the folder and the process holding it. The lock is an OS file
    lock (``flock``), so it is released when the holding process ends, however it ends; a lock file left behind
    by a killed process does not block the next batch.
    """
    path = out / LOCK_NAME
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        if not _try_lock(fd):
            try:
                holder = os.read(fd, 4096).decode("utf-8", "replace").strip() or "process unknown"
            finally:
                os.close(fd)
            raise OutputLocked(out, holder, path)
        try:  # the file we locked must still be the one at ``path`` (a holder removes it when done)
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        info = (f"pid {os.getpid()} on {socket.gethostname()}, started {time.strftime('%Y-%m-%d %H:%M:%S')}, "
                f"command: {' '.join(sys.argv)[:200]}")
        os.ftruncate(fd, 0)
        os.write(fd, info.encode("utf-8", "replace"))
        yield path
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)
        os.close(fd)


# ============================================================================================ marker, folder
def write_marker(out: Path, settings: BatchSettings, *, complete: bool, extra: Mapping[str, Any] | None = None) -> None:
    from .. import __version__

    doc = {"tool": "quadflow", "kind": "batch", "schema": MARKER_SCHEMA, "version": __version__,
           "complete": complete, "settings": settings.fingerprint(), "settings_doc": settings.describe(),
           "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **dict(extra or {})}
    atomic_write_text(out / MARKER_NAME, json.dumps(json_safe(doc), indent=1, allow_nan=False) + "\n")


def read_marker(out: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads((out / MARKER_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and doc.get("tool") == "quadflow" and doc.get("kind") == "batch" else None


def prepare_out_dir(out_dir: str | os.PathLike[str], source: Path, *, force: bool) -> Path:
    """Check the output folder (new, empty, a quadflow batch folder, or anything with ``force``) and create it."""
    from .._atomic import resolve_output

    out = resolve_output(out_dir)
    src = source.expanduser().resolve()
    if out == src:
        raise ConfigError(f"{out}: the output folder must not be the log folder itself; choose e.g. "
                          f"{src.parent / (src.name + '-reports')}")
    if os.path.lexists(out) and not out.is_dir():
        raise QuadflowError(f"{out}: exists and is not a folder; give a folder for the batch output (-o DIR)")
    for parent in out.parents:
        if os.path.lexists(parent):
            if not parent.is_dir():
                raise QuadflowError(f"{out}: cannot create it: {parent} is not a folder")
            break
    if out.is_dir() and not force and read_marker(out) is None:
        try:
            entries = sorted(e.name for e in os.scandir(out))
        except OSError as e:
            raise QuadflowError(f"{out}: cannot list the folder ({e.strerror or e})") from None
        entries = [e for e in entries if e != LOCK_NAME]  # a batch that stopped before writing its marker
        if entries:
            shown = ", ".join(entries[:8]) + (", ..." if len(entries) > 8 else "")
            raise OutputRefused(out, f"{out}: the folder holds files that are not a quadflow batch output ({shown}); "
                                "choose a new or empty output folder, or add {override} to write into it (only "
                                "quadflow's own files are replaced)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise QuadflowError(f"{out}: cannot create the output folder ({e.strerror or e})") from None
    return out


def clear_summary(out: Path, settings: BatchSettings) -> None:
    """Mark the batch incomplete and remove its summary (the fleet plots stay: they are redrawn only when what
    they show has changed, see :func:`fleet_plots`)."""
    write_marker(out, settings, complete=False)
    for name in (SUMMARY_HTML, SUMMARY_CSV, CONSISTENCY_JSON):
        with contextlib.suppress(FileNotFoundError):
            (out / name).unlink()


# ============================================================================================ per-log records
def cached_rows(logdir: Path, sha: str, settings: BatchSettings) -> list[dict[str, Any]] | None:
    """The rows of a log done before with the same content and settings, when all its reports are complete."""
    p = logdir / RECORD_NAME
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not (isinstance(doc, dict) and doc.get("format") == RECORD_FORMAT and doc.get("sha256") == sha
            and doc.get("settings") == settings.fingerprint() and isinstance(doc.get("rows"), list)):
        return None
    for row in doc["rows"]:
        if not isinstance(row, dict):
            return None
        rep = row.get("report")
        if rep:
            man = read_manifest(logdir.parent / rep)
            if man is None or not man.get("complete") or not (logdir.parent / row.get("report_html", "")).is_file():
                return None
    return [{**row, "resumed": True} for row in doc["rows"]]


def remove_stale(logdir: Path, keep: set[str]) -> None:
    """Remove mission folders ``segment<N>`` of this log's earlier runs that this run did not write (only
    quadflow's own report folders: they carry a manifest), and the ``seg<N>.html`` pages early versions wrote
    beside the folders. Folders of the ``seg<N>`` layout are never removed here (:func:`adopt_old_layout`)."""
    if not logdir.is_dir():
        return
    for e in os.scandir(logdir):
        name = e.name
        if name in keep:
            continue
        if SEGMENT_RE.fullmatch(name) and e.is_dir(follow_symlinks=False) and read_manifest(e.path) is not None:
            shutil.rmtree(e.path, ignore_errors=True)
        elif (name.endswith(".html") and OLD_SEGMENT_RE.fullmatch(name[:-5])
              and e.is_file(follow_symlinks=False)):  # pages beside the folders: the oldest layout
            os.unlink(e.path)


def adopt_old_layout(logdir: Path) -> tuple[list[str], list[str]]:
    """Rename the mission folders an earlier version named ``seg<N>`` in a log's folder to ``segment<N>`` (the
    name ``quadflow identify`` gives segments too), and the record's paths with them, so that a rerun resumes or
    redoes them like any other; nothing is removed. A ``seg<N>`` folder is left where it is, untouched, when it is
    not a quadflow report folder (no manifest) or ``segment<N>`` exists already.

    Returns (renamed, left): the paths, relative to the batch output folder, of the folders renamed
    (``"<log>/seg1 -> <log>/segment1"``) and of those left in place (with the reason).
    """
    renamed: list[str] = []
    left: list[str] = []
    if not logdir.is_dir():
        return renamed, left
    moves: dict[str, str] = {}
    for e in sorted(os.scandir(logdir), key=lambda e: e.name):
        m = OLD_SEGMENT_RE.fullmatch(e.name)
        if m is None or not e.is_dir(follow_symlinks=False):
            continue
        new = f"segment{m.group(1)}"
        where = f"{logdir.name}/{e.name}"
        if read_manifest(e.path) is None:
            left.append(f"{where} (not a quadflow report folder)")
        elif os.path.lexists(logdir / new):
            left.append(f"{where} ({logdir.name}/{new} exists)")
        else:
            try:
                os.rename(e.path, logdir / new)
            except OSError as err:
                left.append(f"{where} (cannot rename it: {err.strerror or err})")
                continue
            moves[e.name] = new
            renamed.append(f"{where} -> {logdir.name}/{new}")
    if moves:
        _rename_in_record(logdir, moves)
    return renamed, left


def _rename_in_record(logdir: Path, moves: Mapping[str, str]) -> None:
    """Point the rows of a log's record at the renamed mission folders (a record that cannot be read is left: the
    log is then redone, as it would be anyway)."""
    p = logdir / RECORD_NAME
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return
    if not isinstance(doc, dict) or not isinstance(doc.get("rows"), list):
        return
    prefix = f"{logdir.name}/"
    for row in doc["rows"]:
        if not isinstance(row, dict):
            continue
        for key in ("report", "report_html"):
            v = row.get(key)
            if isinstance(v, str) and v.startswith(prefix):
                head, _, tail = v[len(prefix):].partition("/")
                if head in moves:
                    row[key] = prefix + moves[head] + (f"/{tail}" if tail else "")
    write_record(logdir, doc)

def write_record(logdir: Path, doc: Mapping[str, Any]) -> None:
    """Write a log's record (:data:`RECORD_NAME`) atomically: the log is done with these rows."""
    atomic_write_text(logdir / RECORD_NAME, json.dumps(json_safe(dict(doc)), indent=1, allow_nan=False) + "\n")
