"""The batch summary: its rows' columns, ``summary.csv`` and ``index.html``, and the result of a batch."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .._atomic import atomic_write_text
from .._validate import json_safe
from ..errors import QuadflowError
from .consistency import vehicle_consistency
from .fleet import fleet_plots, remove_fleet_plots
from .settings import BatchSettings
from .state import CONSISTENCY_JSON, FLEET_DIR, SUMMARY_CSV, SUMMARY_HTML, read_marker, write_marker
from .task import Outcome

__all__ = ["DERIVED_NAMES", "RUN_COLUMNS", "BatchResult", "read_summary", "summary_columns", "write_summary"]

DERIVED_NAMES = ("hover_command", "hover_thrust", "thrust_to_weight", "Jy_over_Jx", "k_over_db")


@dataclass(frozen=True)
class BatchResult:
    """What a batch did. ``rows``: one dict per mission (columns: :func:`summary_columns`), sorted by source and
    mission; ``ignored``: up to 20 files under the folder that were not logs (``n_ignored`` in all); ``notes``: what
    the batch did to the output folder beyond its reports (e.g. mission folders of an earlier version renamed from
    ``seg<N>`` to ``segment<N>``, or left in place)."""

    out_dir: Path
    rows: tuple[dict[str, Any], ...]
    summary_csv: Path
    summary_html: Path
    n_logs: int
    elapsed_s: float
    ignored: tuple[str, ...] = ()
    n_ignored: int = 0
    notes: tuple[str, ...] = ()

    @property
    def n_missions(self) -> int:
        return sum(1 for r in self.rows if r.get("segment"))

    @property
    def failed(self) -> tuple[dict[str, Any], ...]:
        """Rows whose outcome is not "ok" (a log that could not be read, a mission whose method failed)."""
        return tuple(r for r in self.rows if r.get("outcome") != Outcome.OK)

    @property
    def n_resumed(self) -> int:
        return sum(1 for r in self.rows if r.get("resumed"))

    @property
    def ok(self) -> bool:
        return bool(self.rows) and not self.failed


_CORE_COLUMNS = ("source", "mission", "segment", "outcome", "reason", "warnings", "source_kind", "autopilot",
                 "firmware", "vehicle", "duration_s", "t_start_s", "t_end_s", "sample_rate_hz", "motor_rate_hz",
                 "ref_name", "ref_value", "ref_note")
_TAIL_COLUMNS = ("time_s", "read_s", "report", "report_html", "resumed", "log_id", "sha256", "settings",
                 "methods", "worker", "threads")
RUN_COLUMNS = ("time_s", "read_s", "resumed", "worker", "threads")
"""Columns that describe the run rather than the result (timings, where it ran): they differ between runs of
the same batch; ``<method>.time_s`` too."""


def _quantities() -> list[str]:
    from ..params import GROUP_NAMES, PARAM_NAMES

    return list(GROUP_NAMES) + list(DERIVED_NAMES) + list(PARAM_NAMES)


def summary_columns(methods: Sequence[str], rows: Iterable[Mapping[str, Any]] = ()) -> list[str]:
    """The summary's column order: the mission's facts, then per method its fit status, each quantity's value,
    std and status (value and std empty unless reliable), hover thrust vs the autopilot's figure, free-run errors
    and time, then timings, links and bookkeeping; columns only some rows have come last."""
    cols = list(_CORE_COLUMNS)
    for m in methods:
        cols += [f"{m}.fit"]
        for q in _quantities():
            cols += [f"{m}.{q}", f"{m}.{q}.std", f"{m}.{q}.status"]
        cols += [f"{m}.hover_vs_ref_pct", f"{m}.freerun_pos_rmse_m", f"{m}.freerun_att_rmse_rad",
                 f"{m}.freerun_diverged", f"{m}.time_s", f"{m}.message"]
    cols += list(_TAIL_COLUMNS)
    seen = set(cols)
    for r in rows:
        for k in r:
            if k not in seen:
                cols.append(k)
                seen.add(k)
    return cols


def _sort_key(r: Mapping[str, Any]) -> tuple[str, int]:
    return (str(r.get("source", "")), int(r.get("segment") or 0))


def write_summary(rows: Sequence[Mapping[str, Any]], out_dir: str | os.PathLike[str], *, settings: BatchSettings,
                  source: str = "", ignored: Sequence[str] = (), n_ignored: int = 0, elapsed_s: float | None = None,
                  n_logs: int | None = None) -> tuple[Path, Path]:
    """Write the fleet plots, ``consistency.json`` (:func:`quadflow.batch.consistency.vehicle_consistency`),
    ``index.html`` and ``summary.csv`` for ``rows`` into ``out_dir``, then mark the folder complete. Returns the
    CSV and HTML paths."""
    import pandas as pd

    from ..html import summary_page

    out = Path(out_dir)
    cols = summary_columns(settings.methods, rows)
    if settings.figures:
        plots = fleet_plots(rows, settings.methods, out / FLEET_DIR)
    else:  # --no-figures: no fleet plots either, and none left from an earlier run that would not match
        remove_fleet_plots(out / FLEET_DIR)
        plots = []
    cons = vehicle_consistency(rows, settings.methods)
    atomic_write_text(out / CONSISTENCY_JSON, json.dumps(json_safe(cons), indent=1, allow_nan=False) + "\n")
    html = summary_page(rows, settings=settings, plots=[p.relative_to(out).as_posix() for p in plots],
                        consistency=cons, source=source, ignored=ignored, n_ignored=n_ignored, elapsed_s=elapsed_s,
                        n_logs=n_logs)
    html_path = atomic_write_text(out / SUMMARY_HTML, html)
    df = pd.DataFrame([{c: r.get(c) for c in cols} for r in rows], columns=cols)
    csv_path = atomic_write_text(out / SUMMARY_CSV, df.to_csv(index=False, float_format="%.10g"))
    n_bad = sum(1 for r in rows if r.get("outcome") != Outcome.OK)
    write_marker(out, settings, complete=True, extra={"missions": len(rows), "not_ok": n_bad, "source": source})
    return csv_path, html_path


def read_summary(out_dir: str | os.PathLike[str]) -> Any:
    """The summary CSV of a batch folder as a pandas DataFrame (raises QuadflowError when the batch is not
    complete)."""
    import pandas as pd

    out = Path(out_dir)
    m = read_marker(out)
    if m is None or not m.get("complete"):
        raise QuadflowError(f"{out}: no complete quadflow batch summary there (interrupted, or not a batch folder)")
    return pd.read_csv(out / SUMMARY_CSV)
