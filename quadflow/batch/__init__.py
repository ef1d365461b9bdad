"""Batch processing of a folder of flight logs: one report per airborne mission and a summary of the folder.

One module per job, re-exported here (``from quadflow.batch import run_batch`` etc.): :mod:`.settings`
(BatchSettings), :mod:`.discovery` (which files are logs, output names), :mod:`.task` (one log: the worker's
unit), :mod:`.executors` (in-process, process pool, Dask), :mod:`.state` (output folder checks, lock, marker,
records, resuming), :mod:`.summary` (columns, summary.csv, index.html), :mod:`.fleet` (fleet plots),
:mod:`.consistency` (agreement across the flights of each vehicle, consistency.json) and :mod:`.run` (run_batch).

:func:`run_batch` finds every log under a folder (:func:`find_logs`), splits each into its airborne missions
(:func:`quadflow.pipeline.load_source`), identifies and reports each mission
(:func:`quadflow.pipeline.identify_flight`, :func:`quadflow.pipeline.write_mission`) and writes the summary: one
row per mission as CSV and as an HTML page with fleet plots. The CLI's ``quadflow batch`` calls it.

Work units and where they run. One task per log (it is read once, then each of its missions is identified in the
same task). Tasks run on a local process pool by default (``workers`` processes, spawned, each with its BLAS /
OpenMP / numba / torch threads limited so that the workers together use the machine's cores once), in this
process with ``workers=0``, or on an existing Dask distributed cluster (``scheduler="tcp://host:8786"``) through
``dask.distributed.Client``: the same task function, submitted as futures. The cluster's workers must see the
log folder and the output folder under the same paths (a shared file system) and have quadflow installed. Each
task returns small row dicts, never Flights; at most a few tasks per worker are in flight, so the parent's
memory grows only with the number of rows.

Output folder ``out_dir``::

    quadflow-batch.json         marker: settings, "complete": false while running, true once the summary is written
    .quadflow-batch.lock        held (an OS file lock) by the process running the batch: one batch at a time
    index.html                  the summary page (fleet plots, fleet statistics, one row per mission, links)
    summary.csv                 one row per mission (columns: :func:`summary_columns`)
    consistency.json            per vehicle with >= 2 missions, per method and quantity: do the missions agree
                                within their sigmas (:func:`vehicle_consistency`; a table per vehicle on index.html)
    fleet/*.png                 fleet plots (not with figures=False)
    <log id>/segment<N>/        the report folder of mission N of that log (write_mission; its own manifest;
                                the name identify gives segments; seg<N> folders of earlier versions are
                                renamed to it on the next run, see adopt_old_layout),
                                with its self-contained HTML page report.html (quadflow.html.mission_html)
    <log id>/batch-record.json  what was done for that log: file hash, settings fingerprint, its rows

``<log id>`` is made from the log's path relative to the folder (:func:`log_ids`): sub-folder parts joined
with ``__``, characters other than letters, digits, ``-``, ``_`` and ``.`` replaced, a short hash appended when
the name had to be changed or two logs would share it; it is always one plain folder name inside ``out_dir``.

Resuming. A log whose record holds the same file content (SHA-256) and the same settings fingerprint
(:meth:`BatchSettings.fingerprint`: methods, anchors, method configs, convention, hold-out, horizon, figures,
reader options, quadflow's version), and whose mission folders are complete, is not processed again: its rows
are taken from the record (``resumed`` True). ``force`` redoes every log. Each mission folder is written
atomically by write_mission; a log's record is removed before it is redone and written only after all of its
reports; the summary files are removed when a batch starts and written last, then the marker says
``"complete": true``. An interrupted batch therefore leaves no summary and no record that looks complete.
Logs that could not be read are tried again on every run.

Statuses. A value enters the summary (the CSV's value columns, the statistics, the plots) only when its status
is one of :data:`quadflow.identify.base.RELIABLE_STATUSES` and its fit converged; a fit that did not converge
labels every estimate "unreliable". Other estimates appear with their status only.
"""

from __future__ import annotations

from .consistency import CONSISTENCY_QUANTITIES, vehicle_consistency
from .discovery import (
    FLIGHT_EXTENSION,
    LOG_EXTENSIONS,
    find_logs,
    log_ids,
    safe_component,
)
from .executors import THREAD_ENV_VARS, limit_threads
from .fleet import PLOTTED, fleet_plots
from .run import run_batch
from .settings import BatchSettings
from .state import (
    CONSISTENCY_JSON,
    LOCK_NAME,
    MARKER_NAME,
    RECORD_NAME,
    SUMMARY_CSV,
    SUMMARY_HTML,
    batch_lock,
)
from .summary import (
    DERIVED_NAMES,
    RUN_COLUMNS,
    BatchResult,
    read_summary,
    summary_columns,
    write_summary,
)
from .task import REFERENCE_PRIORITY, LogTask, Outcome, file_sha256, process_log

__all__ = [
    "CONSISTENCY_JSON", "CONSISTENCY_QUANTITIES", "DERIVED_NAMES", "FLIGHT_EXTENSION", "LOCK_NAME", "LOG_EXTENSIONS",
    "MARKER_NAME", "PLOTTED", "RECORD_NAME", "REFERENCE_PRIORITY", "RUN_COLUMNS", "SUMMARY_CSV", "SUMMARY_HTML",
    "THREAD_ENV_VARS", "BatchResult", "BatchSettings", "LogTask", "Outcome", "batch_lock", "file_sha256", "find_logs",
    "fleet_plots", "limit_threads", "log_ids", "process_log", "read_summary", "run_batch", "safe_component",
    "summary_columns", "vehicle_consistency", "write_summary",
]
