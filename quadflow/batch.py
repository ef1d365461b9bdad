"""Batch processing of a folder of flight logs: one report per airborne mission and a summary of the folder.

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
    index.html                  the summary page (fleet plots, fleet statistics, one row per mission, links)
    summary.csv                 one row per mission (columns: :func:`summary_columns`)
    fleet/*.png                 fleet plots
    <log id>/seg<N>/            the report folder of mission N of that log (write_mission; its own manifest)
    <log id>/seg<N>.html        the mission's self-contained HTML page (quadflow.html.mission_html)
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

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import shutil
import sys
import time
import unicodedata
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any

from ._atomic import atomic_write_bytes, atomic_write_text, read_manifest
from .errors import ConfigError, QuadflowError

__all__ = [
    "BatchResult", "BatchSettings", "LOG_EXTENSIONS", "LogTask", "RUN_COLUMNS", "find_logs", "log_ids", "process_log",
    "fleet_plots", "read_summary", "run_batch", "safe_component", "summary_columns", "write_summary",
]

LOG_EXTENSIONS = (".tlog", ".bin", ".log", ".ulg")
"""Suffixes (any case) of files always taken as logs (the format is then told from the content)."""
FLIGHT_EXTENSION = ".npz"
"""Suffix of saved Flights (taken when the file is one :meth:`quadflow.Flight.save` wrote)."""

MARKER_NAME = "quadflow-batch.json"
RECORD_NAME = "batch-record.json"
SUMMARY_CSV = "summary.csv"
SUMMARY_HTML = "index.html"
FLEET_DIR = "fleet"
MARKER_SCHEMA = 1
RECORD_FORMAT = "quadflow.batch-record"

THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS",
                   "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
"""Environment variables that set the thread count of the numerical libraries in a worker."""

REFERENCE_PRIORITY = ("MOT_THST_HOVER", "hover_thrust_estimate_median", "MPC_THR_HOVER", "CTUN.ThH_median",
                      "THR_MID", "TRIM_THROTTLE", "CTUN.ThrOut_median", "CTUN.ThO_median",
                      "VFR_HUD.throttle_median")
"""The autopilot's own hover-thrust figures, preferred first (a learnt or estimated hover thrust before a
configured mid throttle, before the median logged output)."""

DERIVED_NAMES = ("hover_command", "hover_thrust", "thrust_to_weight", "Jy_over_Jx", "k_over_db")

_MAX_NAME = 96
_SKIP_DIRS = {"__pycache__", "node_modules"}


# ============================================================================================ settings
def _plain(v: Any) -> Any:
    """A JSON-able, order-stable form of a setting (dataclass configs as their fields)."""
    if is_dataclass(v) and not isinstance(v, type):
        return {"__type__": type(v).__name__, **{k: _plain(x) for k, x in asdict(v).items()}}
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in sorted(v.items(), key=lambda kv: str(kv[0]))}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, float):
        return float(repr(v)) if math.isfinite(v) else repr(v)
    if v is None or isinstance(v, (str, int, bool)):
        return v
    return repr(v)


@dataclass(frozen=True)
class BatchSettings:
    """What is done to every mission; its :meth:`fingerprint` decides whether a done mission is redone.

    Attributes
    ----------
    methods
        Identification methods, a subset of :data:`quadflow.identify.METHODS`, in report order.
    known
        Known physical parameters (anchors) given to every method, e.g. ``{"m": 0.65}`` [SI units].
    configs
        Method name -> its config object (e.g. :class:`quadflow.identify.pinn.PINNConfig`).
    convention
        Index convention, "integral" or "paper".
    holdout
        Fraction of each mission, at its end, held out for the free-run prediction, in [0, 0.5].
    horizon_s
        Length of the re-initialised free-run windows [s].
    figures
        Draw the figures of each mission report.
    read_options
        Keyword arguments for the log reader (:func:`quadflow.sources.logs.read_log`), e.g. ``{"rate": 50.0}``.
    """

    methods: tuple[str, ...] = ("lsq", "ekf", "pinn")
    known: Mapping[str, float] = field(default_factory=dict)
    configs: Mapping[str, Any] = field(default_factory=dict)
    convention: str = "integral"
    holdout: float = 0.2
    horizon_s: float = 1.0
    figures: bool = True
    read_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from .identify import METHODS
        from .identify.base import Prior
        from .metrics import CONVENTIONS

        methods = (self.methods,) if isinstance(self.methods, str) else tuple(self.methods)
        object.__setattr__(self, "methods", methods)
        bad = [m for m in methods if m not in METHODS]
        if bad or not methods or len(set(methods)) != len(methods):
            raise ConfigError(f"methods must be distinct names among {list(METHODS)}, got {list(methods)}")
        object.__setattr__(self, "known", dict(Prior.build(dict(self.known or {}), None, None).known))
        configs = dict(self.configs or {})
        unknown = [k for k in configs if k not in METHODS]
        if unknown:
            raise ConfigError(f"configs for unknown method(s) {unknown}; choose from {list(METHODS)}")
        object.__setattr__(self, "configs", configs)
        if self.convention not in CONVENTIONS:
            raise ConfigError(f"convention must be one of {sorted(CONVENTIONS)}, got {self.convention!r}")
        if not (isinstance(self.holdout, (int, float)) and 0.0 <= self.holdout <= 0.5):
            raise ConfigError(f"holdout must be within [0, 0.5], got {self.holdout!r}")
        if not (isinstance(self.horizon_s, (int, float)) and self.horizon_s > 0):
            raise ConfigError(f"horizon_s must be a number > 0 [s], got {self.horizon_s!r}")
        ro = dict(self.read_options or {})
        allowed = {"rate", "min_segment", "layout", "thrust_curve", "gap_factor", "idle_margin"}
        if set(ro) - allowed:
            raise ConfigError(f"unknown reader option(s) {sorted(set(ro) - allowed)}; choose from {sorted(allowed)}")
        object.__setattr__(self, "read_options", ro)

    def describe(self) -> dict[str, Any]:
        """The settings as a JSON-able dict (what the fingerprint hashes, plus quadflow's version)."""
        from . import __version__

        return {"quadflow": __version__, "methods": list(self.methods), "known": _plain(self.known),
                "configs": _plain(self.configs), "convention": self.convention, "holdout": float(self.holdout),
                "horizon_s": float(self.horizon_s), "figures": bool(self.figures),
                "read_options": _plain(self.read_options)}

    def fingerprint(self) -> str:
        """SHA-256 (hex, 16 characters) of :meth:`describe`: equal settings give equal fingerprints."""
        text = json.dumps(self.describe(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


# ============================================================================================ discovery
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
    from ._atomic import is_flight_file
    from .sources.logs import detect_kind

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


# ============================================================================================ one log (worker)
@dataclass(frozen=True)
class LogTask:
    """One unit of work: a log (absolute ``path``, its ``rel`` path for the summary, its folder name
    ``log_id``), the output folder, the settings and whether to redo it even when done."""

    path: str
    rel: str
    log_id: str
    out_dir: str
    settings: BatchSettings
    force: bool = False
    threads: int | None = None
    """Numerical threads to set in the process running the task (None: the pool's initializer did)."""


def file_sha256(path: str | os.PathLike[str]) -> str:
    """SHA-256 of the file's content (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _fnum(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _split_vehicle(meta: Any) -> tuple[str, str, str]:
    """(autopilot, firmware, vehicle) from a Flight's metadata."""
    autopilot = str(meta.extra.get("autopilot", "") or "")
    parts = [p.strip() for p in str(meta.vehicle or "").split(";") if p.strip()]
    firmware, rest = "", []
    for p in parts:
        if not firmware and not p.startswith(("board ", "frame ")):
            firmware = p
        else:
            rest.append(p)
    if autopilot and firmware.startswith(autopilot):
        firmware = firmware[len(autopilot):].strip()
    vehicle = "; ".join(rest) or autopilot or str(meta.vehicle or "") or meta.source_kind
    if autopilot and not vehicle.startswith(autopilot):
        vehicle = f"{autopilot}; {vehicle}"
    return autopilot, firmware, vehicle


def _reference(meta: Any) -> tuple[str, float | None, str]:
    """The autopilot's primary hover-thrust figure: (name, value, note)."""
    if meta.thrust_curve.get("u_mode", "sqrt_thrust") == "pwm":
        return "", None, "commands are PWM fractions: hover thrust not comparable with the autopilot's"
    refs = {k: _fnum(v) for k, v in meta.references.items() if not isinstance(v, bool)}
    refs = {k: v for k, v in refs.items() if v is not None and v > 0}
    for k in REFERENCE_PRIORITY:
        if k in refs:
            return k, refs[k], ""
    for k in sorted(refs):
        return k, refs[k], ""
    return "", None, "the log holds no hover-thrust figure of the autopilot"


def _base_row(task: LogTask) -> dict[str, Any]:
    import socket

    return {"source": task.rel, "log_id": task.log_id, "mission": "", "segment": 0, "outcome": "error",
            "reason": "", "resumed": False, "settings": task.settings.fingerprint(),
            "methods": ",".join(task.settings.methods), "worker": f"{socket.gethostname()}:{os.getpid()}",
            "threads": os.environ.get("OMP_NUM_THREADS", "")}


def _mission_row(task: LogTask, index: int, flight: Any, read_s: float, sha: str) -> dict[str, Any]:
    """Identify and report one mission; the row never raises for the mission's own problems."""
    from .html import mission_html
    from .identify.base import RELIABLE_STATUSES, FitStatus
    from .pipeline import identify_flight, write_mission

    s = task.settings
    meta = flight.meta
    autopilot, firmware, vehicle = _split_vehicle(meta)
    ref_name, ref_value, ref_note = _reference(meta)
    row = _base_row(task)
    row.update({"mission": meta.mission or f"segment {index}", "segment": index, "sha256": sha,
                "source_kind": meta.source_kind, "autopilot": autopilot, "firmware": firmware, "vehicle": vehicle,
                "duration_s": float(flight.duration), "t_start_s": float(meta.segment[0]),
                "t_end_s": float(meta.segment[1]), "sample_rate_hz": float(meta.sample_rate),
                "motor_rate_hz": _fnum(meta.extra.get("motor_output_rate")), "ref_name": ref_name,
                "ref_value": ref_value, "ref_note": ref_note, "read_s": read_s})
    t0 = time.perf_counter()
    seg = f"seg{index}"
    logdir = Path(task.out_dir) / task.log_id
    try:
        rep = identify_flight(flight, methods=s.methods, known=s.known or None, configs=s.configs or None,
                              convention=s.convention, holdout=s.holdout, horizon_s=s.horizon_s)
    except Exception as e:  # noqa: BLE001 - one mission's problem never stops the batch
        row.update(outcome="error", reason=f"identification raised {type(e).__name__}: {e}",
                   time_s=read_s + time.perf_counter() - t0)
        return row
    reasons = [f"{m}: {msg}" for m, msg in rep.failures.items()]
    for m in s.methods:
        r = rep.results.get(m)
        if r is None:
            row[f"{m}.fit"] = "failed"
            continue
        conv = r.status == FitStatus.CONVERGED
        row[f"{m}.fit"] = str(r.status)
        row[f"{m}.message"] = r.message
        row[f"{m}.time_s"] = float(r.elapsed_s)
        if r.status == FitStatus.FAILED:
            reasons.append(f"{m}: {r.message}")
        for name, e in list(r.groups.items()) + list(r.params.items()) + list(r.derived.items()):
            status = str(e.status)
            reliable = conv and e.status in RELIABLE_STATUSES and e.value is not None
            if not conv and e.status in RELIABLE_STATUSES and e.status != "known":
                status = "unreliable"
            row[f"{m}.{name}"] = float(e.value) if reliable else None
            row[f"{m}.{name}.std"] = _fnum(e.std) if reliable else None
            row[f"{m}.{name}.status"] = status
        h = row.get(f"{m}.hover_thrust")
        row[f"{m}.hover_vs_ref_pct"] = (100.0 * (h - ref_value) / ref_value
                                        if h is not None and ref_value else None)
        fr = rep.free_run.get(m)
        if fr is not None:
            mse = fr.indices["MSE"]
            pos = [mse[v] for v in ("x", "y", "z") if v in mse.index]
            att = [mse[v] for v in ("phi", "theta", "psi") if v in mse.index]
            row[f"{m}.freerun_pos_rmse_m"] = _fnum(math.sqrt(sum(pos) / len(pos))) if pos else None
            row[f"{m}.freerun_att_rmse_rad"] = _fnum(math.sqrt(sum(att) / len(att))) if att else None
            row[f"{m}.freerun_diverged"] = f"{fr.diverged_windows}/{len(fr.windows)}"
    warnings = []
    try:
        try:
            where = write_mission(rep, logdir / seg, figures=s.figures, force=task.force)
        except Exception as e:  # noqa: BLE001 - e.g. a figure that cannot be drawn for this flight
            if not s.figures:
                raise
            where = write_mission(rep, logdir / seg, figures=False, force=task.force)
            warnings.append(f"the report has no figures: drawing them failed ({type(e).__name__}: {e})")
        page = mission_html(rep, figures_dir=where / "figures",
                            links=[("summary", "../" + SUMMARY_HTML), ("report folder", f"{seg}/"),
                                   ("report.txt", f"{seg}/report.txt"), ("report.json", f"{seg}/report.json")])
        atomic_write_text(logdir / f"{seg}.html", page)
    except Exception as e:  # noqa: BLE001
        row.update(outcome="error", reason=f"the report could not be written: {e}",
                   time_s=read_s + time.perf_counter() - t0)
        return row
    row.update(outcome="failed" if reasons else "ok", reason="; ".join(reasons), warnings="; ".join(warnings),
               report=f"{task.log_id}/{seg}",
               report_html=f"{task.log_id}/{seg}.html", time_s=read_s + time.perf_counter() - t0)
    return row


def _cached_rows(logdir: Path, sha: str, settings: BatchSettings) -> list[dict[str, Any]] | None:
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


def _remove_stale(logdir: Path, keep: set[str]) -> None:
    """Remove mission folders (and pages) of this log's earlier runs that this run did not write: only quadflow's
    own report folders (they carry a manifest)."""
    if not logdir.is_dir():
        return
    for e in os.scandir(logdir):
        name = e.name
        if name in keep or not name.startswith("seg"):
            continue
        if e.is_dir(follow_symlinks=False) and read_manifest(e.path) is not None:
            shutil.rmtree(e.path, ignore_errors=True)
        elif name.endswith(".html") and name[:-5] not in keep and e.is_file(follow_symlinks=False):
            os.unlink(e.path)


def process_log(task: LogTask) -> list[dict[str, Any]]:
    """Do one log: skip it when done (same content and settings, unless ``task.force``), else read it, identify
    and report each airborne mission, and record what was done. Returns one small row dict per mission (a single
    row for a log that could not be read). Never raises for the log's own problems."""
    t0 = time.perf_counter()
    if task.threads is not None:
        limit_threads(task.threads, torch_too="pinn" in task.settings.methods)
    logdir = Path(task.out_dir) / task.log_id
    base = _base_row(task)
    try:
        sha = file_sha256(task.path)
    except OSError as e:
        return [{**base, "reason": f"cannot read the file ({e.strerror or e})", "time_s": time.perf_counter() - t0}]
    base["sha256"] = sha
    if not task.force:
        cached = _cached_rows(logdir, sha, task.settings)
        if cached is not None:
            return cached
    try:
        (logdir / RECORD_NAME).unlink(missing_ok=True)  # the log is being redone: no record until it is done
    except OSError:
        pass
    from .pipeline import load_source

    try:
        flights = load_source(task.path, **task.settings.read_options)
    except QuadflowError as e:
        return [{**base, "reason": str(e), "time_s": time.perf_counter() - t0}]
    except Exception as e:  # noqa: BLE001 - a reader bug on odd input must not stop the batch
        return [{**base, "reason": f"could not be read ({type(e).__name__}: {e})", "time_s": time.perf_counter() - t0}]
    read_s = time.perf_counter() - t0
    if not flights:
        return [{**base, "reason": "no airborne mission in the log", "time_s": read_s}]
    rows = []
    share = read_s / len(flights)
    while flights:
        flight = flights.pop(0)  # drop each Flight once done: one mission in memory at a time
        rows.append(_mission_row(task, len(rows) + 1, flight, share, sha))
        del flight
    _remove_stale(logdir, {f"seg{i}" for i in range(1, len(rows) + 1)} | {f"seg{i}.html" for i in
                                                                            range(1, len(rows) + 1)})
    if all(r["outcome"] != "error" for r in rows):
        doc = {"format": RECORD_FORMAT, "version": 1, "source": task.rel, "sha256": sha,
               "settings": task.settings.fingerprint(), "settings_doc": task.settings.describe(), "rows": rows}
        atomic_write_text(logdir / RECORD_NAME, json.dumps(_jsonable(doc), indent=1, allow_nan=False) + "\n")
    return rows


def _jsonable(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if hasattr(v, "item") and not isinstance(v, (str, bytes)):
        try:
            return _jsonable(v.item())
        except (TypeError, ValueError):
            pass
    return v


# ============================================================================================ executors
@contextlib.contextmanager
def _thread_env(threads: int) -> Iterator[None]:
    """Set :data:`THREAD_ENV_VARS` for the processes started inside the block (restored afterwards)."""
    old = {k: os.environ.get(k) for k in THREAD_ENV_VARS}
    os.environ.update({k: str(threads) for k in THREAD_ENV_VARS})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def limit_threads(threads: int, *, torch_too: bool = False) -> dict[str, int]:
    """Limit this process's numerical threads: the environment (libraries loaded later), numba and torch (when
    loaded, or when ``torch_too``). Called by the pool's worker initializer and by each task sent to Dask. Returns
    what was set."""
    threads = max(1, int(threads))
    for k in THREAD_ENV_VARS:
        os.environ[k] = str(threads)
    done = {"env": threads}
    if "numba" in sys.modules:
        try:
            import numba

            numba.set_num_threads(min(threads, int(numba.config.NUMBA_NUM_THREADS)))
            done["numba"] = int(numba.get_num_threads())
        except Exception:  # noqa: BLE001 - a numba without a threading layer: nothing to limit
            pass
    if torch_too or "torch" in sys.modules:
        import torch

        torch.set_num_threads(threads)
        with contextlib.suppress(RuntimeError):  # only possible before any parallel work has run
            torch.set_num_interop_threads(threads)
        done["torch"] = int(torch.get_num_threads())
    return done


def _error_rows(task: LogTask, reason: str) -> list[dict[str, Any]]:
    return [{**_base_row(task), "reason": reason}]


def _run_serial(tasks: Iterable[LogTask]) -> Iterator[tuple[LogTask, list[dict[str, Any]]]]:
    for t in tasks:
        yield t, process_log(t)


def _init_worker(threads: int, torch_too: bool) -> None:
    """Initializer of a pool worker: thread limits (:func:`limit_threads`); Ctrl-C is left to the parent, which
    stops the workers itself (no traceback from every worker)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    limit_threads(threads, torch_too=torch_too)


def _stop_pool(pool: Any, *, wait: bool) -> None:
    """Shut ``pool`` down; without ``wait`` (an interrupt, an error) its worker processes are terminated."""
    if wait:
        pool.shutdown(wait=True, cancel_futures=True)
        return
    procs = list((getattr(pool, "_processes", None) or {}).values())  # no public way to stop running workers
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(5)


def _run_pool(tasks: Sequence[LogTask], workers: int, threads: int, torch_too: bool
              ) -> Iterator[tuple[LogTask, list[dict[str, Any]]]]:
    """Tasks on a pool of ``workers`` spawned processes, at most 2 per worker in flight. When a worker process
    dies (killed, out of memory, a crash in a native library) the pool is replaced; the tasks that were running
    are run again at the end, one at a time, and one that kills its worker again becomes an error row."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = mp.get_context("spawn")  # no fork of a parent that may hold threads (torch, BLAS)
    suspects: list[LogTask] = []
    died = ("the worker process died while processing this log (killed, out of memory or a crash in a native "
            "library)")

    def run(queue: list[LogTask], n: int, win: int, alone: bool) -> Iterator[tuple[LogTask, list[dict]]]:
        while queue:
            pool = ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_init_worker,
                                       initargs=(threads, torch_too))
            inflight: dict[Future, LogTask] = {}
            clean = False
            try:
                broken = False
                while (queue and not broken) or inflight:
                    while queue and len(inflight) < win and not broken:
                        t = queue.pop(0)
                        try:
                            inflight[pool.submit(process_log, t)] = t
                        except BrokenProcessPool:
                            queue.insert(0, t)
                            broken = True
                    if not inflight:
                        break
                    done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
                    for fut in done:
                        t = inflight.pop(fut)
                        try:
                            rows = fut.result()
                        except BrokenProcessPool:
                            broken = True
                            if alone:
                                yield t, _error_rows(t, died)
                            else:
                                suspects.append(t)
                            continue
                        except Exception as e:  # noqa: BLE001 - e.g. a result that cannot be unpickled
                            rows = _error_rows(t, f"the worker failed: {type(e).__name__}: {e}")
                        yield t, rows
                    if broken and not alone:  # the tasks running beside the one that died: retry alone later
                        suspects.extend(inflight.values())
                        inflight.clear()
                clean = True
            finally:
                _stop_pool(pool, wait=clean)

    with _thread_env(threads):
        yield from run(list(tasks), workers, 2 * workers, alone=False)
        yield from run(suspects, 1, 1, alone=True)


def _dask_client(address: str, connect_timeout: float) -> Any:
    """A ``dask.distributed`` client of the cluster at ``address`` that has at least one worker."""
    try:
        from distributed import Client
    except ImportError as e:  # pragma: no cover - dask[distributed] is a dependency
        raise ConfigError(f"--scheduler needs dask.distributed ({e}); pip install 'dask[distributed]'") from None
    try:
        client = Client(address, timeout=connect_timeout, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        raise QuadflowError(f"cannot connect to the Dask scheduler at {address} ({type(e).__name__}: {e}); "
                            "start one with `dask scheduler` and workers with `dask worker ADDRESS`") from None
    try:
        client.wait_for_workers(1, timeout=connect_timeout)
    except (TimeoutError, OSError):
        client.close()
        raise QuadflowError(f"the Dask cluster at {address} has no workers (waited {connect_timeout:g} s); "
                            "start some with `dask worker ADDRESS`") from None
    except BaseException:
        client.close()
        raise
    return client


def _run_dask(tasks: Sequence[LogTask], client: Any) -> Iterator[tuple[LogTask, list[dict[str, Any]]]]:
    """Tasks on a Dask distributed cluster (``client``, closed at the end), at most 2 per worker thread in
    flight."""
    from distributed import as_completed

    try:
        window = 2 * max(1, sum(client.nthreads().values()))
        queue = list(tasks)
        owner: dict[str, LogTask] = {}

        def submit_one() -> Any:
            t = queue.pop(0)
            # one numerical thread per task: a Dask worker runs --nthreads tasks at once
            fut = client.submit(process_log, dataclasses.replace(t, threads=1), pure=False,
                                key=f"quadflow-batch-{t.log_id}-{os.urandom(4).hex()}")
            owner[fut.key] = t
            return fut

        first = [submit_one() for _ in range(min(window, len(queue)))]
        if not first:
            return
        ac = as_completed(first, loop=client.loop)
        for fut in ac:
            t = owner.pop(fut.key)
            try:
                rows = fut.result()
            except Exception as e:  # noqa: BLE001 - e.g. KilledWorker: the worker died on this log
                rows = _error_rows(t, f"the Dask task failed: {type(e).__name__}: {e}")
            fut.release()
            yield t, rows
            if queue:
                ac.add(submit_one())
    finally:
        client.close()


# ============================================================================================ progress
class _Progress:
    """A one-line progress bar on a terminal (counts, current file, elapsed and remaining time); silent
    otherwise."""

    def __init__(self, total: int, *, enabled: bool | None = None, stream: Any = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = (hasattr(self.stream, "isatty") and self.stream.isatty()) if enabled is None else enabled
        self.total, self.done, self.failed, self.t0 = total, 0, 0, time.perf_counter()

    def update(self, rel: str, rows: Sequence[Mapping[str, Any]]) -> None:
        self.done += 1
        self.failed += sum(1 for r in rows if r.get("outcome") != "ok")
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


# ============================================================================================ output folder
def _marker(out: Path, settings: BatchSettings, *, complete: bool, extra: Mapping[str, Any] | None = None) -> None:
    from . import __version__

    doc = {"tool": "quadflow", "kind": "batch", "schema": MARKER_SCHEMA, "version": __version__,
           "complete": complete, "settings": settings.fingerprint(), "settings_doc": settings.describe(),
           "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **dict(extra or {})}
    atomic_write_text(out / MARKER_NAME, json.dumps(_jsonable(doc), indent=1) + "\n")


def _read_marker(out: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads((out / MARKER_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and doc.get("tool") == "quadflow" and doc.get("kind") == "batch" else None


def _prepare_out_dir(out_dir: str | os.PathLike[str], source: Path, *, force: bool) -> Path:
    """Check the output folder (new, empty, a quadflow batch folder, or anything with ``force``), mark it
    incomplete and remove the previous summary."""
    from ._atomic import resolve_output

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
    if out.is_dir() and not force and _read_marker(out) is None:
        try:
            entries = sorted(e.name for e in os.scandir(out))
        except OSError as e:
            raise QuadflowError(f"{out}: cannot list the folder ({e.strerror or e})") from None
        if entries:
            shown = ", ".join(entries[:8]) + (", ..." if len(entries) > 8 else "")
            raise QuadflowError(f"{out}: the folder holds files that are not a quadflow batch output ({shown}); "
                                "choose a new or empty output folder, or add --force to write into it (only "
                                "quadflow's own files are replaced)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise QuadflowError(f"{out}: cannot create the output folder ({e.strerror or e})") from None
    return out


def _clear_summary(out: Path, settings: BatchSettings) -> None:
    """Mark the batch incomplete and remove its summary (the fleet plots stay: they are redrawn only when what
    they show has changed, see :func:`fleet_plots`)."""
    _marker(out, settings, complete=False)
    for name in (SUMMARY_HTML, SUMMARY_CSV):
        with contextlib.suppress(FileNotFoundError):
            (out / name).unlink()


# ============================================================================================ result, summary
@dataclass(frozen=True)
class BatchResult:
    """What a batch did. ``rows``: one dict per mission (columns: :func:`summary_columns`), sorted by source and
    mission; ``ignored``: up to 20 files under the folder that were not logs (``n_ignored`` in all)."""

    out_dir: Path
    rows: tuple[dict[str, Any], ...]
    summary_csv: Path
    summary_html: Path
    n_logs: int
    elapsed_s: float
    ignored: tuple[str, ...] = ()
    n_ignored: int = 0

    @property
    def n_missions(self) -> int:
        return sum(1 for r in self.rows if r.get("segment"))

    @property
    def failed(self) -> tuple[dict[str, Any], ...]:
        """Rows whose outcome is not "ok" (a log that could not be read, a mission whose method failed)."""
        return tuple(r for r in self.rows if r.get("outcome") != "ok")

    @property
    def n_resumed(self) -> int:
        return sum(1 for r in self.rows if r.get("resumed"))

    @property
    def ok(self) -> bool:
        return bool(self.rows) and not self.failed


_CORE_COLUMNS = ("source", "mission", "segment", "outcome", "reason", "warnings", "source_kind", "autopilot", "firmware",
                 "vehicle", "duration_s", "t_start_s", "t_end_s", "sample_rate_hz", "motor_rate_hz", "ref_name",
                 "ref_value", "ref_note")
_TAIL_COLUMNS = ("time_s", "read_s", "report", "report_html", "resumed", "log_id", "sha256", "settings",
                 "methods", "worker", "threads")
RUN_COLUMNS = ("time_s", "read_s", "resumed", "worker", "threads")
"""Columns that describe the run rather than the result (timings, where it ran): they differ between runs of
the same batch; ``<method>.time_s`` too."""


def _quantities() -> list[str]:
    from .params import GROUP_NAMES, PARAM_NAMES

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
        The output folder: new, empty or a quadflow batch folder (anything else only with ``force``).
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
        raise ConfigError(f"{src}: no such folder")
    t0 = time.perf_counter()
    client = _dask_client(scheduler, connect_timeout) if scheduler else None  # before touching the output
    try:
        out = _prepare_out_dir(out_dir, src, force=force)
    except BaseException:
        if client is not None:
            client.close()
        raise
    logs, ignored, n_ignored = find_logs(src, exclude=[out])
    root = src if src.is_dir() else src.parent
    rels = [p.relative_to(root).as_posix() for p in logs]
    ids = log_ids(rels)
    tasks = [LogTask(path=str(p.resolve()), rel=rel, log_id=ids[rel], out_dir=str(out), settings=settings,
                     force=force) for p, rel in zip(logs, rels)]
    _clear_summary(out, settings)
    torch_too = "pinn" in settings.methods
    if client is not None:
        runner = _run_dask(tasks, client)
    elif workers == 0 or not tasks:
        runner = _run_serial(tasks)
    else:
        n = min(workers, len(tasks))
        threads = max(1, (os.cpu_count() or 1) // n)
        runner = _run_pool(tasks, n, threads, torch_too)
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
        if client is not None:
            client.close()
    rows.sort(key=_sort_key)
    elapsed = time.perf_counter() - t0
    csv_path, html_path = write_summary(rows, out, settings=settings, source=str(src), ignored=ignored,
                                        n_ignored=n_ignored, elapsed_s=elapsed, n_logs=len(tasks))
    return BatchResult(out_dir=out, rows=tuple(rows), summary_csv=csv_path, summary_html=html_path,
                       n_logs=len(tasks), elapsed_s=elapsed, ignored=tuple(ignored), n_ignored=n_ignored)


def write_summary(rows: Sequence[Mapping[str, Any]], out_dir: str | os.PathLike[str], *, settings: BatchSettings,
                  source: str = "", ignored: Sequence[str] = (), n_ignored: int = 0, elapsed_s: float | None = None,
                  n_logs: int | None = None) -> tuple[Path, Path]:
    """Write the fleet plots, ``index.html`` and ``summary.csv`` for ``rows`` into ``out_dir``, then mark the
    folder complete. Returns the CSV and HTML paths."""
    import pandas as pd

    from .html import summary_page

    out = Path(out_dir)
    cols = summary_columns(settings.methods, rows)
    plots = fleet_plots(rows, settings.methods, out / FLEET_DIR)
    html = summary_page(rows, settings=settings, plots=[p.relative_to(out).as_posix() for p in plots],
                        source=source, ignored=ignored, n_ignored=n_ignored, elapsed_s=elapsed_s, n_logs=n_logs)
    html_path = atomic_write_text(out / SUMMARY_HTML, html)
    df = pd.DataFrame([{c: r.get(c) for c in cols} for r in rows], columns=cols)
    csv_path = atomic_write_text(out / SUMMARY_CSV, df.to_csv(index=False, float_format="%.10g"))
    n_bad = sum(1 for r in rows if r.get("outcome") != "ok")
    _marker(out, settings, complete=True, extra={"missions": len(rows), "not_ok": n_bad, "source": source})
    return csv_path, html_path


def read_summary(out_dir: str | os.PathLike[str]) -> Any:
    """The summary CSV of a batch folder as a pandas DataFrame (raises QuadflowError when the batch is not
    complete)."""
    import pandas as pd

    out = Path(out_dir)
    m = _read_marker(out)
    if m is None or not m.get("complete"):
        raise QuadflowError(f"{out}: no complete quadflow batch summary there (interrupted, or not a batch folder)")
    return pd.read_csv(out / SUMMARY_CSV)


# ============================================================================================ fleet plots
PLOTTED = ("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz", "Jz_over_Jx", "hover_thrust")
"""Quantities drawn across the missions (the five identifiable groups and the hover thrust fraction)."""


def _mission_label(r: Mapping[str, Any]) -> str:
    src = str(r.get("source", ""))
    src = src if len(src) <= 28 else "…" + src[-27:]
    return f"{src} #{r.get('segment')}" if r.get("segment") else src


def fleet_plots(rows: Sequence[Mapping[str, Any]], methods: Sequence[str], folder: str | os.PathLike[str]
                ) -> list[Path]:
    """Draw the fleet plots into ``folder`` (PNG) and return their paths.

    - ``<quantity>.png`` for each of :data:`PLOTTED`: every mission's value ±1σ per method, only where its status
      is reliable (:data:`quadflow.identify.base.RELIABLE_STATUSES` and the fit converged); missions without a
      reliable value are marked with a grey ``x`` on the axis (their status is in the table).
    - ``per_vehicle.png``: hover thrust fraction and b/m per vehicle, in log order, with the autopilot's own hover
      figure (hollow markers) where the log has one.
    Rows without a mission (logs that could not be read) are left out. The plots are drawn again only when
    what they show changed (a hash of it is kept in ``plots.json``), so resuming a finished batch is quick.
    """
    out = Path(folder)
    missions = [r for r in rows if r.get("segment")]
    if not missions:
        return []
    shown = [[r.get("source"), r.get("segment"), r.get("vehicle"), r.get("ref_value")]
             + [r.get(f"{m}.{q}{x}") for m in methods for q in PLOTTED for x in ("", ".std")] for r in missions]
    key = hashlib.sha256(json.dumps([_PLOTS_VERSION, list(methods), _jsonable(shown)], default=str).encode()
                         ).hexdigest()
    names = [f"{safe_component(q)}.png" for q in PLOTTED] + ["per_vehicle.png"]
    try:
        done = json.loads((out / "plots.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        done = None
    if isinstance(done, dict) and done.get("key") == key and all((out / n).is_file() for n in names):
        return [out / n for n in names]
    paths = _draw_fleet_plots(missions, methods, out)
    atomic_write_text(out / "plots.json", json.dumps({"key": key, "files": [p.name for p in paths]}) + "\n")
    return paths


_PLOTS_VERSION = 1


def _draw_fleet_plots(missions: Sequence[Mapping[str, Any]], methods: Sequence[str], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator
    from matplotlib.transforms import blended_transform_factory

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    x = list(range(1, len(missions) + 1))
    labels = [_mission_label(r) for r in missions]
    markers = "osD^v<>"
    for q in PLOTTED:
        fig, ax = plt.subplots(figsize=(max(6.0, min(16.0, 0.35 * len(missions) + 3)), 3.8))
        trans = blended_transform_factory(ax.transData, ax.transAxes)
        any_value = False
        for k, m in enumerate(methods):
            off = (k - (len(methods) - 1) / 2) * 0.12
            xs, ys, es, bad = [], [], [], []
            for xi, r in zip(x, missions):
                v, sd = r.get(f"{m}.{q}"), r.get(f"{m}.{q}.std")
                if v is None or (isinstance(v, float) and not math.isfinite(v)):
                    bad.append(xi + off)
                    continue
                xs.append(xi + off)
                ys.append(v)
                es.append(sd if sd is not None and math.isfinite(sd) else 0.0)
            if xs:
                any_value = True
                ax.errorbar(xs, ys, yerr=es, fmt=markers[k % len(markers)], ms=4, capsize=2, lw=1,
                            label=f"{m} (reliable, ±1σ)")
            if bad:
                ax.plot(bad, [0.02] * len(bad), "x", color="0.55", ms=5, transform=trans, clip_on=False,
                        label=f"{m}: not reliable / no value")
        if not any_value:
            ax.text(0.5, 0.5, "no reliable value in any mission", ha="center", va="center", transform=ax.transAxes,
                    color="0.4")
            ax.set_yticks([])
        ax.set_title(f"{q}: reliable estimates ±1σ per mission", fontsize=10)
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.set_xlim(0.4, len(missions) + 0.6)
        if len(missions) <= 40:
            ax.set_xticks(x)
            ax.set_xticklabels(labels, rotation=60, ha="right", fontsize=7)
        else:
            ax.set_xlabel("mission (summary order)")
        ax.legend(fontsize=7, loc="best")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = out / f"{safe_component(q)}.png"
        _save_png(fig, p)
        plt.close(fig)
        paths.append(p)

    # per vehicle, in log order
    vehicles: dict[str, list[Mapping[str, Any]]] = {}
    for r in missions:
        vehicles.setdefault(str(r.get("vehicle") or "unknown vehicle"), []).append(r)
    fig, axes = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    cmap = plt.get_cmap("tab10")
    for vi, (veh, rs) in enumerate(sorted(vehicles.items())):
        color = cmap(vi % 10)
        lab = veh if len(veh) <= 48 else veh[:45] + "..."
        for ax, q in zip(axes, ("hover_thrust", "b_over_m")):
            xs, ys, es = [], [], []
            for j, r in enumerate(rs, start=1):
                for m in methods:  # the first method with a reliable value
                    v = r.get(f"{m}.{q}")
                    if v is not None:
                        xs.append(j)
                        ys.append(v)
                        es.append(r.get(f"{m}.{q}.std") or 0.0)
                        break
            if xs:
                ax.errorbar(xs, ys, yerr=es, fmt="o-", ms=4, lw=0.8, capsize=2, color=color, label=lab)
            if q == "hover_thrust":
                rx = [j for j, r in enumerate(rs, start=1) if r.get("ref_value") is not None]
                ry = [r["ref_value"] for r in rs if r.get("ref_value") is not None]
                if rx:
                    ax.plot(rx, ry, "o", mfc="none", color=color, ms=6,
                            label=f"{lab}: autopilot's figure" if len(vehicles) <= 4 else None)
    axes[0].set_ylabel("hover thrust fraction")
    axes[1].set_ylabel("b/m [N/kg]")
    axes[1].set_xlabel("flight of the vehicle, in log order (file name, then segment)")
    axes[0].set_title("Per vehicle: identified (filled, ±1σ, reliable only) vs the autopilot's figure (hollow)",
                      fontsize=9)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        else:
            ax.text(0.5, 0.5, "no reliable value", ha="center", va="center", transform=ax.transAxes, color="0.4")
    fig.tight_layout()
    p = out / "per_vehicle.png"
    _save_png(fig, p)
    plt.close(fig)
    paths.append(p)
    return paths


def _save_png(fig: Any, path: Path) -> None:
    """Save a figure atomically (a half-written PNG never shows as a plot)."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    atomic_write_bytes(path, buf.getvalue())
