"""Atomic file writes: the one helper every writer uses, so a failed write never leaves a half-written file.

Data go to a temporary file in the destination folder, which is then renamed over the destination
(``os.replace``, atomic on POSIX). The new file gets mode 0644 (or the mode of the file it replaces);
``OSError`` becomes :class:`~quadflow.errors.QuadflowError` naming the path.
"""

from __future__ import annotations

import os
import shutil
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

from .errors import QuadflowError

DEFAULT_FILE_MODE = 0o644
DEFAULT_DIR_MODE = 0o755


def _mode_for(path: Path, default: int) -> int:
    try:
        return stat.S_IMODE(path.stat().st_mode)
    except OSError:
        return default


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], object]) -> Path:
    """Call ``write(fh)`` on a temporary binary file next to ``path``, then rename it to ``path``."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        mode = _mode_for(path, DEFAULT_FILE_MODE)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise QuadflowError(f"{path}: cannot write ({e.strerror or e})") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException as e:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError):
            raise QuadflowError(f"{path}: cannot write ({e.strerror or e})") from None
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically."""
    return atomic_write(path, lambda fh: fh.write(text.encode(encoding)))


def staged_directory(final: str | os.PathLike[str]) -> Path:
    """A fresh staging folder next to ``final`` (mode 0755) for :func:`commit_directory`."""
    final = Path(final)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
        os.chmod(stage, DEFAULT_DIR_MODE)
    except OSError as e:
        raise QuadflowError(f"{final}: cannot create the output folder ({e.strerror or e})") from None
    return stage


def commit_directory(stage: Path, final: str | os.PathLike[str]) -> Path:
    """Move a fully written staging folder to ``final``, replacing a previous one only once the new one is complete."""
    final = Path(final)
    try:
        if final.exists():
            old = final.with_name(f".{final.name}.old-{os.getpid()}")
            os.replace(final, old)
            os.replace(stage, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(stage, final)
    except OSError as e:
        shutil.rmtree(stage, ignore_errors=True)
        raise QuadflowError(f"{final}: cannot move the finished output into place ({e.strerror or e})") from None
    return final


__all__ = ["atomic_write", "atomic_write_bytes", "atomic_write_text", "commit_directory", "staged_directory"]
