"""Running a batch: :func:`run_batch` ties discovery, the output folder's state and lock, the executors and the
summary together, with a progress bar on a terminal."""

from __future__ import annotations

import os
import shutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .discovery import find_logs, log_ids
from .executors import dask_client, run_dask, run_pool, run_serial
from .settings import BatchSettings
from .state import adopt_old_layout, batch_lock, clear_summary, prepare_out_dir
from .summary import BatchResult, write_summary
from .task import LogTask, Outcome

__all__ = ["run_batch"]


class _Progress:
    """A one-line progress bar on a terminal (counts, current file, elapsed and remaining time); silent
    otherwise."""

    def __init__(self, total: int, *, enabled: bool | None = None, stream: Any = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = (hasattr(self.stream, "isatty") and self.stream.isatty()) if enabled is None else enabled
        self.total, self.done, self.failed, self.t0 = total, 0, 0, time.perf_counter()

    def update(self, rel: str, rows: Sequence[Mapping[str, Any]]) -> None:
        self.done += 1
        self.failed += sum(1 for r in rows if r.get("outcome") != Outcome.OK)
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        eta = el / self.done * (self.total - self.done) if self.done else 0.0
        width = 24
        fill = int(width * self.done / max(self.total, 1))
        line = (f"\r[{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} logs, {self.failed} not ok, "
                f"{_hms(el)} elapsed, {_hms(eta)} left  {rel[-40:]}")
        cols = shutil.get_terminal_size((120, 20)).columns
        self.stream.write(line[:cols - 1].ljust(cols - 1))
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _sort_key(r: Mapping[str, Any]) -> tuple[str, int]:
    return (str(r.get("source", "")), int(r.get("segment") or 0))


def run_batch(
    folder: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    settings: BatchSettings | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    force: bool = False,
    progress: bool | None = None,
    connect_timeout: float = 30.0,
    on_log: Callable[[LogTask, list[dict[str, Any]]], None] | None = None,
) -> BatchResult:
    """Process every log under ``folder`` into ``out_dir`` (see the module text) and write the summary.

    Parameters
    ----------
    folder
        The folder of logs (searched recursively, :func:`find_logs`), or one log file.
    out_dir
        The output folder: new, empty or a quadflow batch folder (anything else only with ``force``). One batch
        at a time writes into it: a second one raises :class:`~quadflow.errors.OutputLocked`.
    settings
        What is done to each mission (default :class:`BatchSettings`).
    workers
        Local processes (default ``os.cpu_count()``); 0 runs every log in this process, one after the other.
        Ignored with ``scheduler``.
    scheduler
        Address of a Dask distributed scheduler (``tcp://host:8786``): run the tasks on that cluster.
    force
        Redo every log even when done with the same content and settings, and write into an output folder that
        holds other files (only quadflow's files are replaced).
    progress
        Show a progress bar on stderr (default: when stderr is a terminal).
    connect_timeout
        Seconds to wait for the Dask scheduler and its first worker.
    on_log
        Called in this process with each finished task and its rows (e.g. to log progress elsewhere).
    """
    settings = settings if settings is not None else BatchSettings()
    if not isinstance(settings, BatchSettings):
        raise ConfigError(f"settings must be a BatchSettings, got {type(settings).__name__}")
    if workers is None:
        workers = os.cpu_count() or 1
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 0:
        raise ConfigError(f"workers must be an integer >= 0, got {workers!r}")
    src = Path(folder).expanduser()
    if not src.exists():
        raise ConfigError(f"{src}: no such folder or file")
    t0 = time.perf_counter()
    client = dask_client(scheduler, connect_timeout) if scheduler else None  # before touching the output
    try:
        out = prepare_out_dir(out_dir, src, force=force)
        with batch_lock(out):  # a second batch into the same folder stops here, before it changes anything
            return _run_locked(src, out, settings, force=force, client=client, workers=workers, progress=progress,
                               on_log=on_log, t0=t0)
    finally:
        if client is not None:
            client.close()


def _run_locked(src: Path, out: Path, settings: BatchSettings, *, force: bool, client: Any, workers: int,
                progress: bool | None, on_log: Callable[[LogTask, list[dict[str, Any]]], None] | None,
                t0: float) -> BatchResult:
    """The body of :func:`run_batch`, run while this process holds the output folder's lock."""
    logs, ignored, n_ignored = find_logs(src, exclude=[out])
    root = src if src.is_dir() else src.parent
    rels = [p.relative_to(root).as_posix() for p in logs]
    ids = log_ids(rels)
    tasks = [LogTask(path=str(p.resolve()), rel=rel, log_id=ids[rel], out_dir=str(out), settings=settings,
                     force=force) for p, rel in zip(logs, rels)]
    clear_summary(out, settings)
    notes = _adopt_old_layout(out, [t.log_id for t in tasks])
    torch_too = "pinn" in settings.methods
    if client is not None:
        runner = run_dask(tasks, client)
    elif workers == 0 or not tasks:
        runner = run_serial(tasks)
    else:
        n = min(workers, len(tasks))
        threads = max(1, (os.cpu_count() or 1) // n)
        runner = run_pool(tasks, n, threads, torch_too)
    rows: list[dict[str, Any]] = []
    bar = _Progress(len(tasks), enabled=progress)
    try:
        for task, task_rows in runner:
            rows.extend(task_rows)
            bar.update(task.rel, task_rows)
            if on_log is not None:
                on_log(task, task_rows)
    finally:
        bar.close()
        close = getattr(runner, "close", None)
        if close is not None:
            close()
    rows.sort(key=_sort_key)
    elapsed = time.perf_counter() - t0
    csv_path, html_path = write_summary(rows, out, settings=settings, source=str(src), ignored=ignored,
                                        n_ignored=n_ignored, elapsed_s=elapsed, n_logs=len(tasks))
    return BatchResult(out_dir=out, rows=tuple(rows), summary_csv=csv_path, summary_html=html_path,
                       n_logs=len(tasks), elapsed_s=elapsed, ignored=tuple(ignored), n_ignored=n_ignored,
                       notes=tuple(notes))


def _adopt_old_layout(out: Path, log_ids: Sequence[str]) -> list[str]:
    """Adopt the ``seg<N>`` mission folders of an earlier version in these logs' folders (:func:`adopt_old_layout`)
    and say what was done: renamed to ``segment<N>``, or left in place (never removed)."""
    renamed: list[str] = []
    left: list[str] = []
    for log_id in log_ids:
        r, keep = adopt_old_layout(out / log_id)
        renamed += r
        left += keep
    notes = []
    if renamed:
        notes.append(f"renamed {len(renamed)} mission folder(s) of an earlier quadflow version from seg<N> to "
                     f"segment<N> (nothing removed): {', '.join(renamed[:5])}{', ...' if len(renamed) > 5 else ''}")
    if left:
        notes.append(f"left {len(left)} folder(s) named seg<N> in place, untouched and not part of this summary: "
                     f"{', '.join(left[:5])}{', ...' if len(left) > 5 else ''}")
    return notes
