"""Safe writes: the helpers every writer uses, so a failed write never leaves a half-written file and no write
ever replaces data quadflow did not make.

Files (:func:`atomic_write`): data go to a temporary file in the destination folder, which is then renamed over
the destination (``os.replace``, atomic on POSIX). The new file gets mode 0644 (or the mode of the file it
replaces); ``OSError`` becomes :class:`~quadflow.errors.QuadflowError` naming the path. Writers that take a file
name from the user check it first with :func:`check_file_replaceable`: an existing file is only replaced when it
is one quadflow wrote (e.g. a Flight file), unless ``force``.

Report folders (:class:`ReportFolder`): a folder quadflow made holds a manifest, ``quadflow-manifest.json``::

    {"tool": "quadflow", "kind": "mission-report" | "mission-report-set", "schema": 1, "version": "0.1.0",
     "created": "<UTC ISO time>", "complete": true, "files": ["report.json", "figures/fig3_x.png", ...],
     "reports": ["segment1", ...]}                                  # "reports": sets of segment reports only

``files`` lists, relative to the folder, every file quadflow wrote there (a set also lists its segments' files
and their own manifests). A destination is accepted when it does not exist, is an empty folder, or holds nothing
but what its manifest (or a sub-folder's own manifest) lists. Anything else is refused, naming the folder and
what is in it, unless ``force``; even then only quadflow's own files (those the old manifest lists and the names
quadflow writes now) are replaced, and a folder in the way of a file quadflow writes is always refused. An
existing file is never turned into a report folder.

Staging: the new report is written into a hidden folder ``.quadflow-stage-<pid>-<random>/new`` inside the
destination (so it works for ``.`` and for folders holding user files) while the previous report stays as it
is. Only once every file is written is it committed: the manifest is first rewritten as ``"complete": false``
listing old and new files, each new file is renamed into place (a file it replaces goes to the stage's
``old/``), old report files the new report does not have are moved away, the segments' manifests are placed, and
the top manifest is written last with ``"complete": true``. An exception or KeyboardInterrupt while writing
leaves the previous report untouched; one during the commit is rolled back; either way the stage is removed (and
a destination folder created for the run is removed again), so nothing is left behind.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import stat
import tempfile
import zipfile
from collections.abc import Callable, Iterable
from pathlib import Path, PurePosixPath
from typing import IO, Any, Literal

from .errors import OutputRefused, QuadflowError

DEFAULT_FILE_MODE = 0o644
DEFAULT_DIR_MODE = 0o755

MANIFEST_NAME = "quadflow-manifest.json"
MANIFEST_SCHEMA = 1
REPORT_KINDS = ("mission-report", "mission-report-set")
_STAGE_PREFIX = ".quadflow-stage-"
_MAX_LISTED = 8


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


# ---------------------------------------------------------------------------------------------- paths
def resolve_output(path: str | os.PathLike[str]) -> Path:
    """``path`` with ``~`` expanded, made absolute and free of ``.``/``..``/symlinks (``.`` -> the working folder)."""
    try:
        return Path(os.path.expanduser(os.fspath(path))).resolve()
    except (OSError, RuntimeError) as e:  # RuntimeError: a symlink loop
        raise QuadflowError(f"{path}: cannot resolve the output path ({e})") from None


def _what_is(path: Path) -> str:
    if path.is_symlink():
        return "a symbolic link"
    if path.is_dir():
        return "a folder"
    if path.is_file():
        return "a file"
    return "not a regular file or folder"


def _check_ancestors(path: Path) -> None:
    """Refuse a path below something that is not a folder (``-o notes.txt/report``)."""
    for parent in path.parents:
        if os.path.lexists(parent):
            if not parent.is_dir():
                raise QuadflowError(f"{path}: cannot write there: {parent} is {_what_is(parent)}, not a folder; "
                                    "choose another output path")
            return


def is_flight_file(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a file :meth:`quadflow.Flight.save` wrote (a cheap check of its header, no full load)."""
    try:
        with zipfile.ZipFile(path) as zf, zf.open("header.npy") as fh:
            return b'"format": "quadflow.flight"' in fh.read(1 << 16)
    except Exception:  # not a zip, no header, unreadable: not a Flight file
        return False


def check_file_replaceable(path: str | os.PathLike[str], *, force: bool = False,
                           is_ours: Callable[[Path], bool] = is_flight_file,
                           what: str = "a quadflow Flight file") -> Path:
    """Check that quadflow may write the file ``path``; returns it resolved.

    An existing folder (or anything not a regular file) is always refused; an existing file only when
    ``is_ours(path)`` is false and not ``force``. Raises :class:`QuadflowError` naming the path and the fix.
    """
    p = resolve_output(path)
    _check_ancestors(p)
    if os.path.lexists(p):
        if p.is_dir() or not p.is_file():
            raise QuadflowError(f"{p}: exists and is {_what_is(p)}; give a file name for the output")
        if not force and not is_ours(p):
            raise OutputRefused(p, f"{p}: exists and is not {what}; quadflow does not overwrite it: choose another "
                                "name, or use {override} to replace it")
    return p


# ---------------------------------------------------------------------------------------------- manifests
def _safe_rel(name: object) -> bool:
    if not isinstance(name, str) or not name or "\\" in name or "\0" in name:
        return False
    p = PurePosixPath(name)
    return (not p.is_absolute() and str(p) == name and all(part not in ("", ".", "..") for part in p.parts)
            and not p.parts[0].startswith(_STAGE_PREFIX) and name != MANIFEST_NAME)


def read_manifest(folder: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The manifest of a report folder quadflow made, or None (no manifest, or one quadflow cannot trust:
    unreadable, not quadflow's, a newer schema, or listing paths outside the folder)."""
    p = Path(folder) / MANIFEST_NAME
    if p.is_symlink() or not p.is_file():
        return None
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("tool") != "quadflow" or doc.get("kind") not in REPORT_KINDS:
        return None
    schema, files = doc.get("schema"), doc.get("files")
    if not isinstance(schema, int) or isinstance(schema, bool) or not 1 <= schema <= MANIFEST_SCHEMA:
        return None
    if not isinstance(files, list) or not all(_safe_rel(f) for f in files):
        return None
    return doc


def _ancestors(rel: str) -> list[str]:
    parts = PurePosixPath(rel).parts
    return ["/".join(parts[:i]) for i in range(1, len(parts))]


def _accounted(manifest: dict[str, Any] | None, prefix: str = "") -> tuple[set[str], set[str]]:
    """(files, folders) a manifest accounts for, as paths relative to the scanned root."""
    if manifest is None:
        return set(), set()
    files = {prefix + f for f in manifest["files"]} | {prefix + MANIFEST_NAME}
    dirs = {prefix + a for f in manifest["files"] for a in _ancestors(f)}
    return files, dirs


def _is_stage(name: str) -> bool:
    return name.startswith(_STAGE_PREFIX)


def foreign_entries(folder: str | os.PathLike[str], *, limit: int = _MAX_LISTED + 1) -> list[str]:
    """Up to ``limit`` paths in ``folder`` that no quadflow manifest accounts for (folders end in ``/``).

    Only folders a manifest mentions are searched into; any other non-empty folder counts as one entry, so the
    scan stays bounded even for ``-o ~``. Empty folders and quadflow's own stage folders are not counted.
    """
    root = Path(folder)
    out: list[str] = []

    def scan(d: Path, rel: str, files: set[str], dirs: set[str]) -> None:
        try:
            with os.scandir(d) as it:
                entries = sorted(it, key=lambda e: e.name)
        except OSError as err:
            raise QuadflowError(f"{d}: cannot list the folder ({err.strerror or err})") from None
        for e in entries:
            if len(out) >= limit:
                return
            r = rel + e.name
            if not rel and _is_stage(e.name):
                continue
            if e.is_dir(follow_symlinks=False):
                sub = read_manifest(e.path)
                if sub is not None:
                    f2, d2 = _accounted(sub, r + "/")
                    scan(Path(e.path), r + "/", files | f2, dirs | d2)
                elif r in dirs:
                    scan(Path(e.path), r + "/", files, dirs)
                else:
                    try:
                        with os.scandir(e.path) as it:
                            nonempty = next(it, None) is not None
                    except OSError:
                        nonempty = True
                    if nonempty:
                        out.append(r + "/")
            elif r not in files:
                out.append(r)

    scan(root, "", *_accounted(read_manifest(root)))
    return out


def _refusal(folder: Path, foreign: list[str]) -> OutputRefused:
    shown = ", ".join(foreign[:_MAX_LISTED]) + (", ..." if len(foreign) > _MAX_LISTED else "")
    return OutputRefused(folder,
        f"{folder}: the folder holds files quadflow did not write ({shown}); quadflow only replaces a report "
        f"folder it made itself (marked by its {MANIFEST_NAME}). Choose another output folder (e.g. "
        f"{folder / 'quadflow-report'}), or add {{override}} to write the report into this folder: only "
        "quadflow's own report files are then replaced, everything else is left as it is")


def check_report_folder(dest: str | os.PathLike[str], *, force: bool = False) -> Path:
    """Check that a report may be written to the folder ``dest`` (see the module text); returns it resolved.

    Raises :class:`QuadflowError` for an existing file (never replaced by a folder), a path below a file, and,
    unless ``force``, a folder holding anything quadflow's manifest does not list.
    """
    final = resolve_output(dest)
    _check_ancestors(final)
    if os.path.lexists(final) and not final.is_dir():
        raise QuadflowError(f"{final}: exists and is {_what_is(final)}, not a folder; quadflow never turns it into "
                            "a report folder: give a folder name for the report (-o DIR)")
    if final.is_dir() and not force:
        foreign = foreign_entries(final)
        if foreign:
            raise _refusal(final, foreign)
    return final


def _write_manifest(folder: Path, kind: str, files: Iterable[str], *, complete: bool,
                    reports: Iterable[str] = ()) -> None:
    from . import __version__

    doc: dict[str, Any] = {"tool": "quadflow", "kind": kind, "schema": MANIFEST_SCHEMA, "version": __version__,
                           "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                           "complete": complete, "files": sorted(files)}
    if kind == "mission-report-set":
        doc["reports"] = sorted(reports)
    atomic_write_text(folder / MANIFEST_NAME, json.dumps(doc, indent=1) + "\n")


def _files_under(root: Path) -> list[str]:
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        rel = Path(dirpath).relative_to(root)
        for n in filenames + [d for d in dirnames if os.path.islink(os.path.join(dirpath, d))]:
            out.append((rel / n).as_posix())
    return sorted(out)


def _move(src: Path, dst: Path) -> None:
    """Rename ``src`` to ``dst`` (same file system), creating ``dst``'s parents."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.rename(src, dst)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


class ReportFolder:
    """Write a report folder safely: ``with ReportFolder(dest) as rf:`` write files under ``rf.path``; on leaving
    the block they are committed into ``dest`` (see the module text), or, on an exception, thrown away.

    Parameters
    ----------
    dest
        The report folder (``.``, ``..``, ``~/x``, relative and absolute paths are resolved first).
    force
        Write into a folder that holds other files too, replacing only quadflow's own.
    kind
        ``"mission-report"`` or ``"mission-report-set"`` (a folder of segment reports, see :meth:`subreport`).
    """

    def __init__(self, dest: str | os.PathLike[str], *, force: bool = False, kind: str = "mission-report") -> None:
        if kind not in REPORT_KINDS:
            raise ValueError(f"kind must be one of {REPORT_KINDS}, got {kind!r}")
        self.final = check_report_folder(dest, force=force)
        self.force, self.kind = force, kind
        self._subreports: list[str] = []
        self._created: list[Path] = []
        self._stage: Path | None = None

    @property
    def path(self) -> Path:
        """The staging folder to write the new report's files into."""
        if self._stage is None:
            raise RuntimeError("ReportFolder.path is only available inside its with block")
        return self._stage / "new"

    def subreport(self, name: str) -> Path:
        """Register the sub-folder ``name`` of a set as a report of its own (it gets its own manifest); returns
        its staging path."""
        if self.kind != "mission-report-set" or not _safe_rel(name) or "/" in name:
            raise ValueError(f"subreport({name!r}): only plain sub-folder names of a mission-report-set")
        self._subreports.append(name)
        p = self.path / name
        p.mkdir(exist_ok=True)
        return p

    # -------------------------------------------------------------------------------------- lifecycle
    def __enter__(self) -> ReportFolder:
        missing = [p for p in [self.final, *self.final.parents] if not os.path.lexists(p)]
        try:
            for p in reversed(missing):
                p.mkdir(mode=DEFAULT_DIR_MODE)
                self._created.append(p)
            self._stage = Path(tempfile.mkdtemp(prefix=f"{_STAGE_PREFIX}{os.getpid()}-", dir=self.final))
            (self._stage / "new").mkdir()
            (self._stage / "old").mkdir()
        except OSError as e:
            self._cleanup()
            raise QuadflowError(f"{self.final}: cannot create the report folder ({e.strerror or e})") from None
        except BaseException:
            self._cleanup()
            raise
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> Literal[False]:
        if exc is not None:
            self._cleanup()
            if isinstance(exc, OSError):
                raise QuadflowError(f"{self.final}: cannot write the report ({exc.strerror or exc})") from None
            return False
        try:
            self._commit()
        except BaseException as e:
            self._cleanup()
            if isinstance(e, OSError):
                raise QuadflowError(f"{self.final}: cannot move the finished report into place "
                                    f"({e.strerror or e}); the previous report was restored") from None
            raise
        self._cleanup(failed=False)
        return False

    def _cleanup(self, *, failed: bool = True) -> None:
        if self._stage is not None and self._stage.exists():
            shutil.rmtree(self._stage, ignore_errors=True)
        self._stage = None
        if failed:
            for p in reversed(self._created):  # the folders made for this run, innermost first, if still empty
                try:
                    p.rmdir()
                except OSError:
                    break
            self._created = []

    # -------------------------------------------------------------------------------------- commit
    def _commit(self) -> None:
        assert self._stage is not None
        new, old, final = self._stage / "new", self._stage / "old", self.final
        if os.path.lexists(new / MANIFEST_NAME):
            raise QuadflowError(f"{final}: a report may not write its own {MANIFEST_NAME}")
        for sub in self._subreports:
            _write_manifest(new / sub, "mission-report", _files_under(new / sub), complete=True)
        files = _files_under(new)
        manifests = [f for f in files if PurePosixPath(f).name == MANIFEST_NAME]
        data = [f for f in files if f not in manifests]

        # check again now that the names are known (the folder may have changed while the report was computed)
        if not self.force:
            foreign = foreign_entries(final)
            if foreign:
                raise _refusal(final, foreign)
        prev = read_manifest(final)
        prev_files = [f for f in (prev or {}).get("files", [])]
        ours = set(prev_files)
        for rel in files:
            target = final / rel
            if target.is_dir() and not target.is_symlink():
                raise QuadflowError(f"{target}: is a folder where quadflow writes its report file {rel}; move it "
                                    "away or choose another output folder")
            for a in _ancestors(rel):
                p = final / a
                if os.path.lexists(p) and (p.is_symlink() or not p.is_dir()) and not (self.force or a in ours):
                    raise QuadflowError(f"{p}: is {_what_is(p)} where quadflow writes its report folder {a}/; "
                                        "move it away, choose another output folder, or use --force")
        mpath = final / MANIFEST_NAME
        prev_bytes = mpath.read_bytes() if mpath.is_file() and not mpath.is_symlink() else None
        if os.path.lexists(mpath) and prev_bytes is None:
            raise QuadflowError(f"{mpath}: is {_what_is(mpath)}; move it away or choose another output folder")

        journal: list[tuple[str, str]] = []
        try:
            _write_manifest(final, self.kind, set(prev_files) | set(files), complete=False,
                            reports=self._subreports)
            for rel in [f for f in prev_files if PurePosixPath(f).name == MANIFEST_NAME]:
                if os.path.lexists(final / rel) and not (final / rel).is_dir():
                    _move(final / rel, old / rel)
                    journal.append(("old", rel))
            for rel in data + manifests:
                self._place(rel, journal)
            keep = set(files)
            for rel in prev_files:
                p = final / rel
                if rel not in keep and os.path.lexists(p) and (p.is_symlink() or not p.is_dir()) \
                        and not os.path.lexists(old / rel):
                    _move(p, old / rel)
                    journal.append(("old", rel))
            _write_manifest(final, self.kind, files, complete=True, reports=self._subreports)
        except BaseException as err:
            problems = self._rollback(journal, prev_bytes)
            if problems:  # keep the stage: it holds what could not be put back
                kept, self._stage = self._stage, None
                raise QuadflowError(f"{final}: writing the report failed and the previous report could not be "
                                    f"fully restored ({'; '.join(problems)}); its files are in {kept / 'old'}") from err
            raise
        # tidy: folders emptied by removed old files, stage folders of runs that died
        for rel in prev_files:
            for a in reversed(_ancestors(rel)):
                try:
                    (final / a).rmdir()
                except OSError:
                    break
        for e in os.scandir(final):
            if _is_stage(e.name) and e.is_dir(follow_symlinks=False) and Path(e.path) != self._stage:
                pid = e.name[len(_STAGE_PREFIX):].split("-", 1)[0]
                if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
                    shutil.rmtree(e.path, ignore_errors=True)

    def _place(self, rel: str, journal: list[tuple[str, str]]) -> None:
        assert self._stage is not None
        new, old, final = self._stage / "new", self._stage / "old", self.final
        for a in _ancestors(rel):
            p = final / a
            if os.path.lexists(p) and (p.is_symlink() or not p.is_dir()):
                _move(p, old / a)
                journal.append(("old", a))
            if not os.path.lexists(p):
                p.mkdir(mode=DEFAULT_DIR_MODE)
                journal.append(("mkdir", a))
        target = final / rel
        if os.path.lexists(target):
            _move(target, old / rel)
            journal.append(("old", rel))
        _move(new / rel, target)
        journal.append(("new", rel))

    def _rollback(self, journal: list[tuple[str, str]], prev_manifest: bytes | None) -> list[str]:
        assert self._stage is not None
        old, final = self._stage / "old", self.final
        problems = []
        for what, rel in reversed(journal):
            try:
                if what == "new":
                    os.unlink(final / rel)
                elif what == "old":
                    os.rename(old / rel, final / rel)
                else:  # mkdir
                    os.rmdir(final / rel)
            except OSError as e:
                if what != "mkdir":
                    problems.append(f"{final / rel}: {e.strerror or e}")
        try:
            if prev_manifest is not None:
                atomic_write_bytes(final / MANIFEST_NAME, prev_manifest)
            else:
                (final / MANIFEST_NAME).unlink(missing_ok=True)
        except (OSError, QuadflowError) as e:
            problems.append(f"{final / MANIFEST_NAME}: {e}")
        return problems


__all__ = ["MANIFEST_NAME", "MANIFEST_SCHEMA", "ReportFolder", "atomic_write", "atomic_write_bytes",
           "atomic_write_text", "check_file_replaceable", "check_report_folder", "foreign_entries", "is_flight_file",
           "read_manifest", "resolve_output"]
