"""One log, the unit of work a batch worker runs: read it, identify and report each mission, return its rows.

:func:`process_log` never raises for the log's own problems: a log that cannot be read becomes one row with
its reason (outcome :attr:`Outcome.ERROR`), a mission whose method failed a row with outcome
:attr:`Outcome.FAILED`. Rows are small dicts of plain values (columns: :func:`quadflow.batch.summary_columns`).
"""

from __future__ import annotations

import hashlib
import math
import os
import time
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

from ..errors import QuadflowError
from ..flight import autopilot_text, frame_text
from ..pipeline import MISSION_PAGE, segment_folder
from .executors import limit_threads
from .settings import BatchSettings
from .state import (
    RECORD_FORMAT,
    RECORD_NAME,
    SUMMARY_HTML,
    cached_rows,
    remove_stale,
    write_record,
)

__all__ = ["LogTask", "Outcome", "file_sha256", "hover_reference", "process_log", "split_vehicle"]

REFERENCE_PRIORITY = ("MOT_THST_HOVER", "hover_thrust_estimate_median", "MPC_THR_HOVER", "CTUN.ThH_median",
                      "THR_MID", "TRIM_THROTTLE", "CTUN.ThrOut_median", "CTUN.ThO_median",
                      "VFR_HUD.throttle_median")
"""The autopilot's own hover-thrust figures, preferred first (a learnt or estimated hover thrust before a
configured mid throttle, before the median logged output)."""


class Outcome(StrEnum):
    """What became of a mission (a row of the summary); compares equal to its string value."""

    OK = "ok"
    """Every method ran (converged or not) and the report was written."""
    FAILED = "failed"
    """Some method failed on the mission (raised, or returned no estimate); the report was written."""
    ERROR = "error"
    """The log could not be read, or the mission could not be identified or reported."""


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


def fnum(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def split_vehicle(meta: Any) -> tuple[str, str, str]:
    """(autopilot, firmware, vehicle) from a Flight's metadata (``meta.vehicle`` as the readers write it:
    ``"<autopilot> <firmware>; board <board>; frame <frame>"``). The firmware never repeats the autopilot's name
    and the vehicle never says "frame Frame:" (older Flight files hold such strings)."""
    autopilot = str(meta.extra.get("autopilot", "") or "")
    parts = [p.strip() for p in str(meta.vehicle or "").split(";") if p.strip()]
    firmware, rest = "", []
    for p in parts:
        if not firmware and not p.startswith(("board ", "frame ")):
            firmware = p
        elif p.startswith("frame "):
            fr = frame_text(p)
            if fr:
                rest.append(f"frame {fr}")
        else:
            rest.append(p)
    if autopilot:
        firmware = autopilot_text(autopilot, firmware)[len(autopilot):].strip()
    vehicle = "; ".join(rest) or autopilot or str(meta.vehicle or "") or meta.source_kind
    if autopilot and not vehicle.startswith(autopilot):
        vehicle = f"{autopilot}; {vehicle}"
    return autopilot, firmware, vehicle


def hover_reference(meta: Any) -> tuple[str, float | None, str]:
    """The autopilot's primary hover-thrust figure: (name, value, note)."""
    if meta.thrust_curve.get("u_mode", "sqrt_thrust") == "pwm":
        return "", None, "commands are PWM fractions: hover thrust not comparable with the autopilot's"
    refs = {k: fnum(v) for k, v in meta.references.items() if not isinstance(v, bool)}
    refs = {k: v for k, v in refs.items() if v is not None and v > 0}
    for k in REFERENCE_PRIORITY:
        if k in refs:
            return k, refs[k], ""
    for k in sorted(refs):
        return k, refs[k], ""
    return "", None, "the log holds no hover-thrust figure of the autopilot"


def _base_row(task: LogTask) -> dict[str, Any]:
    import socket

    return {"source": task.rel, "log_id": task.log_id, "mission": "", "segment": 0, "outcome": Outcome.ERROR,
            "reason": "", "resumed": False, "settings": task.settings.fingerprint(),
            "methods": ",".join(task.settings.methods), "worker": f"{socket.gethostname()}:{os.getpid()}",
            "threads": os.environ.get("OMP_NUM_THREADS", "")}


def _mission_row(task: LogTask, index: int, flight: Any, read_s: float, sha: str) -> dict[str, Any]:
    """Identify and report one mission; the row never raises for the mission's own problems."""
    from ..identify.base import RELIABLE_STATUSES, EstimateStatus, FitStatus
    from ..pipeline import identify_flight, write_mission

    s = task.settings
    meta = flight.meta
    autopilot, firmware, vehicle = split_vehicle(meta)
    ref_name, ref_value, ref_note = hover_reference(meta)
    row = _base_row(task)
    row.update({"mission": meta.mission or f"segment {index}", "segment": index, "sha256": sha,
                "source_kind": meta.source_kind, "autopilot": autopilot, "firmware": firmware, "vehicle": vehicle,
                "duration_s": float(flight.duration), "t_start_s": float(meta.segment[0]),
                "t_end_s": float(meta.segment[1]), "sample_rate_hz": float(meta.sample_rate),
                "motor_rate_hz": fnum(meta.extra.get("motor_output_rate")), "ref_name": ref_name,
                "ref_value": ref_value, "ref_note": ref_note, "read_s": read_s})
    t0 = time.perf_counter()
    seg = segment_folder(index)
    logdir = Path(task.out_dir) / task.log_id
    try:
        rep = identify_flight(flight, methods=s.methods, known=s.known or None, configs=s.configs or None,
                              convention=s.convention, holdout=s.holdout, horizon_s=s.horizon_s)
    except Exception as e:  # noqa: BLE001 - one mission's problem never stops the batch
        row.update(outcome=Outcome.ERROR, reason=f"identification raised {type(e).__name__}: {e}",
                   time_s=read_s + time.perf_counter() - t0)
        return row
    reasons = [f"{m}: {msg}" for m, msg in rep.failures.items()]
    for m in s.methods:
        r = rep.results.get(m)
        if r is None:
            row[f"{m}.fit"] = FitStatus.FAILED.value
            continue
        conv = r.status == FitStatus.CONVERGED
        row[f"{m}.fit"] = FitStatus(r.status).value
        row[f"{m}.message"] = r.message
        row[f"{m}.time_s"] = float(r.elapsed_s)
        if r.status == FitStatus.FAILED:
            reasons.append(f"{m}: {r.message}")
        for name, est in list(r.groups.items()) + list(r.params.items()) + list(r.derived.items()):
            status = EstimateStatus(est.status)
            reliable = conv and status in RELIABLE_STATUSES and est.value is not None
            if not conv and status in RELIABLE_STATUSES and status != EstimateStatus.KNOWN:
                status = EstimateStatus.UNRELIABLE
            row[f"{m}.{name}"] = float(est.value) if reliable and est.value is not None else None
            row[f"{m}.{name}.std"] = fnum(est.std) if reliable else None
            row[f"{m}.{name}.status"] = status.value
        h = row.get(f"{m}.hover_thrust")
        row[f"{m}.hover_vs_ref_pct"] = (100.0 * (h - ref_value) / ref_value
                                        if h is not None and ref_value else None)
        fr = rep.free_run.get(m)
        if fr is not None:
            mse = fr.indices["MSE"]
            pos = [mse[v] for v in ("x", "y", "z") if v in mse.index]
            att = [mse[v] for v in ("phi", "theta", "psi") if v in mse.index]
            row[f"{m}.freerun_pos_rmse_m"] = fnum(math.sqrt(sum(pos) / len(pos))) if pos else None
            row[f"{m}.freerun_att_rmse_rad"] = fnum(math.sqrt(sum(att) / len(att))) if att else None
            row[f"{m}.freerun_diverged"] = f"{fr.diverged_windows}/{len(fr.windows)}"
    warnings = []
    links = [("summary", "../../" + SUMMARY_HTML)]
    try:
        try:
            write_mission(rep, logdir / seg, figures=s.figures, force=task.force, html_links=links)
        except Exception as e:  # noqa: BLE001 - e.g. a figure that cannot be drawn for this flight
            if not s.figures:
                raise
            write_mission(rep, logdir / seg, figures=False, force=task.force, html_links=links)
            warnings.append(f"the report has no figures: drawing them failed ({type(e).__name__}: {e})")
    except Exception as e:  # noqa: BLE001
        row.update(outcome=Outcome.ERROR, reason=f"the report could not be written: {e}",
                   time_s=read_s + time.perf_counter() - t0)
        return row
    row.update(outcome=Outcome.FAILED if reasons else Outcome.OK, reason="; ".join(reasons),
               warnings="; ".join(warnings), report=f"{task.log_id}/{seg}",
               report_html=f"{task.log_id}/{seg}/{MISSION_PAGE}", time_s=read_s + time.perf_counter() - t0)
    return row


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
        cached = cached_rows(logdir, sha, task.settings)
        if cached is not None:
            return cached
    try:
        (logdir / RECORD_NAME).unlink(missing_ok=True)  # the log is being redone: no record until it is done
    except OSError:
        pass
    from ..pipeline import load_source

    try:
        flights = load_source(task.path, **task.settings.read_options)
    except QuadflowError as e:
        return [{**base, "reason": str(e), "time_s": time.perf_counter() - t0}]
    except Exception as e:  # noqa: BLE001 - a reader bug on odd input must not stop the batch
        return [{**base, "reason": f"could not be read ({type(e).__name__}: {e})", "time_s": time.perf_counter() - t0}]
    read_s = time.perf_counter() - t0
    if not flights:
        return [{**base, "reason": "no airborne mission in the log", "time_s": read_s}]
    rows: list[dict[str, Any]] = []
    share = read_s / len(flights)
    while flights:
        flight = flights.pop(0)  # drop each Flight once done: one mission in memory at a time
        rows.append(_mission_row(task, len(rows) + 1, flight, share, sha))
        del flight
    n = len(rows)
    remove_stale(logdir, {segment_folder(i) for i in range(1, n + 1)})
    if all(r["outcome"] != Outcome.ERROR for r in rows):
        write_record(logdir, {"format": RECORD_FORMAT, "version": 1, "source": task.rel, "sha256": sha,
                              "settings": task.settings.fingerprint(), "settings_doc": task.settings.describe(),
                              "rows": rows})
    return rows
