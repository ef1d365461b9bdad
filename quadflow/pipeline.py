"""Process one mission: identify it with each method, score it, and write its report files.

This is the layer the CLI calls (and the later batch/Dask layer will map over): library functions with
keyword-only options, returning result objects. Identifiers never open files; this module does the I/O.

- :func:`load_source` turns a Flight file or a flight log into Flights (one per airborne segment).
- :func:`identify_flight` fits each requested method on the training part of a flight (one failing method
  does not stop the others), computes the paper's indices of each reconstruction and the free-run prediction
  of each identified model on the held-out part, and returns a :class:`MissionReport`.
- :func:`write_mission` writes a mission's report directory safely: only into a new, empty or quadflow-made
  folder (see :mod:`quadflow._atomic`), staged, then committed; its self-contained HTML page
  (:data:`MISSION_PAGE`) is one of its files.
- :func:`run_demo` is the main job: fly the paper mission on quadflow's FMU, identify, report.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ._atomic import ReportFolder, check_report_folder
from ._validate import check_number
from .errors import ConfigError, QuadflowError
from .flight import Flight
from .identify import METHODS
from .identify import fit as fit_method
from .identify.base import (
    FitStatus,
    IdentificationResult,
    StatesKind,
    cross_check,
    model_for,
)
from .metrics import (
    CONVENTIONS,
    FreeRunResult,
    free_run_prediction,
    indices_from_result_states,
)
from .model import OUTPUT_NAMES

DEFAULT_METHODS: tuple[str, ...] = ("lsq", "ekf", "pinn")
MISSION_PAGE = "report.html"
"""The mission's self-contained HTML page inside its report folder (:func:`quadflow.html.mission_html`)."""
DEMO_KNOWN: dict[str, float] = {"m": 0.65, "d": 0.165}
"""Anchors the demo passes explicitly: m and d of the paper's Table 1 (its EKF is told them)."""
CONFIG_CLASSES: dict[str, tuple[str, str]] = {"ekf": ("ekf", "EKFConfig"), "pinn": ("pinn", "PINNConfig"),
                                              "lsq": ("lsq", "LSQConfig"), "rotation": ("rotation", "RotationConfig")}
"""Method name -> (module under :mod:`quadflow.identify`, config class name): what :func:`method_config` builds."""


def segment_folder(index: int) -> str:
    """The name of the report folder of airborne segment ``index`` (1-based) of a log: ``segment<N>``, the same for
    ``quadflow identify`` (a report set, :func:`identify_and_report`) and ``quadflow batch`` (``DIR/<log>/``)."""
    return f"segment{int(index)}"


def config_class(method: str) -> type:
    """The config class of ``method`` (imported on demand: the PINN's pulls in torch)."""
    import importlib

    if method not in CONFIG_CLASSES:
        raise ConfigError(f"no settings for method {method!r}; methods with settings: {sorted(CONFIG_CLASSES)}")
    mod, name = CONFIG_CLASSES[method]
    cls: type = getattr(importlib.import_module(f".identify.{mod}", __package__), name)
    return cls


def _flat_settings(cfg: Any) -> dict[str, Any]:
    """A config's settings by their flat names (grouped configs: :meth:`to_dict`; plain dataclasses: their fields)."""
    import dataclasses

    if hasattr(cfg, "to_dict"):
        return dict(cfg.to_dict())
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}


def config_settings(method: str) -> list[str]:
    """The names :func:`method_config` accepts for ``method`` (the flat settings of its config class)."""
    return sorted(config_defaults(method))


def config_defaults(method: str) -> dict[str, Any]:
    """``method``'s settings at their defaults, by flat name."""
    return _flat_settings(config_class(method)())


def method_config(method: str, settings: Mapping[str, Any], base: Any = None) -> Any:
    """``method``'s config object: ``base`` (default: the class's defaults) with ``settings`` (flat name -> value)
    applied, checked by the config's own validators (:func:`quadflow._validate.check_fields`). A name the config
    does not have, or a value its validator refuses, is a :class:`ConfigError` naming the method and (for a bad
    name) every allowed name."""
    import dataclasses

    cls = config_class(method)
    if base is None:
        base = cls()
    elif not isinstance(base, cls):
        raise ConfigError(f"the base config of {method} must be a {cls.__name__}, got {type(base).__name__}")
    allowed = sorted(_flat_settings(base))
    bad = [k for k in settings if k not in allowed]
    if bad:
        raise ConfigError(f"{method} ({cls.__name__}) has no setting {', '.join(map(repr, bad))}; its settings: "
                          f"{', '.join(allowed)}")
    if not settings:
        return base
    try:
        return dataclasses.replace(base, **dict(settings))
    except TypeError as e:  # a grouped config refusing a name the flat view showed: say which config
        raise ConfigError(f"{method} ({cls.__name__}): {e}") from None


def changed_settings(config: Any) -> dict[str, Any]:
    """The settings of a config object (or a mapping of settings) that differ from its class's defaults, by flat
    name: what a caller changed (recorded in the report)."""
    if config is None:
        return {}
    if isinstance(config, Mapping):
        return dict(config)
    try:
        default = _flat_settings(type(config)())
    except Exception:  # noqa: BLE001 - a config without defaults: record it whole
        return _flat_settings(config)
    mine = _flat_settings(config)
    return {k: v for k, v in mine.items() if k not in default or not _same(v, default[k])}


def _same(a: Any, b: Any) -> bool:
    try:
        if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
            return bool(np.array_equal(a, b))
        return bool(a == b)
    except Exception:  # noqa: BLE001 - values that do not compare: treat as changed
        return False



@dataclass(frozen=True)
class MissionReport:
    """Everything known about one identified mission.

    Attributes
    ----------
    flight
        The whole mission.
    train
        The part the identifiers were fitted on (``flight`` itself when ``holdout == 0``).
    results
        Method name -> IdentificationResult, for the methods that ran.
    failures
        Method name -> error message, for the methods that could not run on this flight.
    indices
        Method name -> index table of its reconstructed states vs the reference over the training part.
    free_run
        Method name -> free-run prediction of the identified model over the held-out part.
    convention
        "integral" or "paper" (see :mod:`quadflow.metrics`).
    holdout
        Fraction of the flight held out for the free-run prediction (0: in-sample, labelled so).
    elapsed_s
        Wall time of the whole mission [s].
    notes
        Notes on the mission (reading, anchors, settings) shown with the report.
    method_settings
        Method name -> the settings of its config that differ from the defaults (what the caller changed, e.g.
        ``--config ekf.q_vel=0.01``); recorded in ``report.json`` under ``meta.method_settings``.
    """

    flight: Flight
    train: Flight
    results: Mapping[str, IdentificationResult]
    failures: Mapping[str, str]
    indices: Mapping[str, pd.DataFrame]
    free_run: Mapping[str, FreeRunResult]
    convention: str
    holdout: float
    elapsed_s: float = 0.0
    notes: tuple[str, ...] = field(default_factory=tuple)
    method_settings: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    @property
    def name(self) -> str:
        m = self.flight.meta
        stem = Path(m.source_file).name if m.source_file else (m.mission or "mission")
        return stem if not m.source_file or not m.mission else f"{stem} {m.mission}"


def load_source(source: str | os.PathLike[str], **read_options: Any) -> list[Flight]:
    """Flights from ``source``: a Flight file (``.npz`` written by :meth:`Flight.save`) or a flight log
    (.tlog, .bin, .log, .ulg, detected by content): one Flight per airborne segment."""
    from .sources.logs import check_regular_file, read_head, read_log

    # a missing file, a folder, a FIFO (which would block forever), a device, a symlink loop: refused before opening
    path = check_regular_file(source)
    if read_head(path, 4) == b"PK\x03\x04":
        if read_options:
            raise ConfigError(f"{path}: a Flight file is already resampled and carries its layout; the reader "
                              f"options {sorted(read_options)} apply to logs only")
        return [Flight.load(path)]
    return read_log(path, **read_options)


def identify_flight(
    flight: Flight,
    *,
    methods: Sequence[str] = DEFAULT_METHODS,
    known: Mapping[str, float] | None = None,
    configs: Mapping[str, Any] | None = None,
    convention: str = "integral",
    holdout: float = 0.2,
    horizon_s: float = 1.0,
) -> MissionReport:
    """Identify ``flight`` with each of ``methods`` and score the results.

    Parameters
    ----------
    methods
        Subset of :data:`quadflow.identify.METHODS`.
    known
        Known physical parameters (anchors) for every method; None or {}: nothing is known (the methods estimate
        the identifiable groups). Anchors come only from here: no method reads a simulation's truth.
    configs
        Method name -> that method's config object (or mapping of its fields).
    convention
        Index convention, "integral" (default) or "paper" (the paper's sums over samples).
    holdout
        Fraction in [0, 0.5] of the flight, at its end, held out for the free-run prediction. 0 fits the whole
        record and scores the free run in-sample (labelled so).
    horizon_s
        Length of each re-initialised free-run window [s] (see :func:`quadflow.metrics.free_run_prediction`).
    """
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ConfigError(f"unknown method(s) {bad}; choose from {list(METHODS)}")
    if convention not in CONVENTIONS:
        raise ConfigError(f"convention must be one of {sorted(CONVENTIONS)}, got {convention!r}")
    check_number(holdout, "holdout", lo=0.0, hi=0.5)
    check_number(horizon_s, "horizon_s", lo=0.0, lo_open=True, unit="s")
    configs = dict(configs or {})
    unknown_cfg = [k for k in configs if k not in METHODS]
    if unknown_cfg:
        raise ConfigError(f"configs for unknown method(s) {unknown_cfg}; choose from {list(METHODS)}")
    t0 = time.perf_counter()
    from .sources.logs import reading_notes

    notes = reading_notes(flight)  # damage, truncation, airborne edges, invalid channels of a log's flight
    if holdout > 0:
        t_split = flight.t[0] + (1.0 - holdout) * flight.duration
        train = flight.slice(flight.t[0], t_split)
    else:
        t_split = float(flight.t[0])
        train = flight
        notes.append("holdout 0: the free-run prediction is in-sample")
    results: dict[str, IdentificationResult] = {}
    failures: dict[str, str] = {}
    indices: dict[str, pd.DataFrame] = {}
    free: dict[str, FreeRunResult] = {}
    known = dict(known or {})
    if known:
        notes.append("anchors given by the caller: " + ", ".join(f"{k} = {v:g}" for k, v in known.items()))
    method_settings = {m: changed_settings(configs.get(m)) for m in methods if configs.get(m) is not None}
    method_settings = {m: v for m, v in method_settings.items() if v}
    for m, changed in method_settings.items():
        notes.append(f"{m} settings changed from the defaults: "
                     + ", ".join(f"{k} = {v!r}" for k, v in changed.items()))
    truth = flight.meta.true_params
    if truth is None and flight.meta.extra.get("truth_note"):  # e.g. an FMU that does not expose b, d, k, J
        notes.append(str(flight.meta.extra["truth_note"]))
    for method in methods:
        try:
            r = fit_method(train, method, known=known, config=configs.get(method))
        except QuadflowError as e:
            failures[method] = str(e)
            continue
        except Exception as e:  # noqa: BLE001 - a bug in one method must not stop the others; it is named
            failures[method] = internal_error_text(e)
            continue
        # scoring only: the truth of a simulation is attached after the fit, never given to the identifier
        results[method] = r.with_truth(truth)
    results, disagreements = cross_check(results)
    notes.extend(disagreements)
    # the outputs a reconstruction can be scored on, and what a free run (started from the reference) needs
    have = set(flight.available_states()) if len(flight.available_states()) == 12 else set(flight.observed_channels())
    scored = tuple(c for c in OUTPUT_NAMES if c in have)
    lacking = [c for c in OUTPUT_NAMES if c not in have]
    for method, r in results.items():
        if r.status == FitStatus.FAILED:
            continue  # no estimate: its states are not a reconstruction worth scoring, and no model to free-run
        st = r.states
        vals = (st.drop(columns=["t"], errors="ignore").to_numpy(dtype=float) if isinstance(st, pd.DataFrame)
                else np.asarray(st, dtype=float) if st is not None else np.empty(0))
        if not bool(np.isfinite(vals).any()):
            why = ("the rotational estimator fits the logged rates" if method == "rotation" else
                   "some groups were withheld, so there is no model to run" if r.states_kind == StatesKind.FREE_RUN
                   else "its states are not finite")
            notes.append(f"{method}: no states ({why}): no index tables of states for it")
        elif r.states_kind != StatesKind.RECONSTRUCTION:
            notes.append(f"{method}: its states are a free run of the identified model over the whole fitted part "
                         "(an open-loop quadrotor drifts away in seconds); see the windowed free-run tables")
        elif not scored:
            notes.append(f"{method}: no index tables of states: the flight has none of {', '.join(OUTPUT_NAMES)} "
                         "to compare with")
        else:
            try:
                indices[method] = indices_from_result_states(train, r.states, names=scored, convention=convention,
                                                             label=method)
            except QuadflowError as e:
                failures[f"{method} indices"] = str(e)
        finite = r.theta is not None and bool(np.all(np.isfinite(r.theta)) and np.all(np.asarray(r.theta) > 0))
        if not finite:
            notes.append(f"{method}: no free-run prediction: the fit gave no complete set of positive groups "
                         f"({r.message})")
        elif lacking:
            notes.append(f"{method}: no free-run prediction: the flight has no {', '.join(lacking)} to start and score "
                         "the windows from")
        elif r.status != FitStatus.FAILED:
            # the model the groups belong to, as the identifier fitted it (layout, small-angle setting, gravity)
            model = r.model if r.model is not None else model_for(flight, gravity=r.gravity)
            try:
                free[method] = free_run_prediction(model, flight, r.theta, t_split=t_split, horizon_s=horizon_s,
                                                   convention=convention, label=method)
            except QuadflowError as e:
                failures[f"{method} free run"] = str(e)
    return MissionReport(flight=flight, train=train, results=results, failures=failures, indices=indices,
                         free_run=free, convention=convention, holdout=holdout,
                         elapsed_s=time.perf_counter() - t0, notes=tuple(notes), method_settings=method_settings)


def internal_error_text(e: BaseException) -> str:
    """One line for an unexpected exception in a method: its type, message and where in quadflow it was raised."""
    import traceback

    frames = traceback.extract_tb(e.__traceback__)
    mine = [f for f in frames if "quadflow" in f.filename.replace("\\", "/").split("/")]
    where = mine[-1] if mine else (frames[-1] if frames else None)
    at = ""
    if where is not None:
        parts = where.filename.replace("\\", "/").split("/")
        rel = "/".join(parts[parts.index("quadflow"):]) if "quadflow" in parts else parts[-1]
        at = f" at {rel}:{where.lineno}"
    return (f"internal error {type(e).__name__}: {e}{at} (a bug in quadflow, not a problem of the data; please "
            "report it)")


def mission_text(report: MissionReport, *, style: str = "text") -> str:
    """The parameter table, the per-variable index tables and the free-run tables as text or Markdown."""
    from .report import format_index_tables, format_parameter_table

    f = report.flight
    parts = []
    head = (f"Mission: {report.name}  ({f.meta.source_kind}, {f.duration:.2f} s at {f.meta.sample_rate:g} Hz, "
            f"layout {f.meta.layout.name})")
    parts.append(f"# {head}" if style == "markdown" else head)
    if report.results:
        labels = list(report.results)
        parts.append(format_parameter_table(list(report.results.values()), labels=labels, style=style))
        for method, r in report.results.items():
            status = f"{method}: {r.status} in {r.elapsed_s:.2f} s: {r.message}"
            parts.append(status)
            for w in r.warnings:
                parts.append(f"  warning: {w}")
    for method, msg in report.failures.items():
        parts.append(f"{method}: FAILED: {msg}")
    if report.indices:
        parts.append(f"Reconstructed states vs reference over the fitted part ({CONVENTIONS[report.convention]}):")
        parts.append(format_index_tables(report.indices, style=style))
    if report.free_run:
        fr = next(iter(report.free_run.values()))
        where = "in-sample" if report.holdout == 0 else f"held-out last {report.holdout:.0%}"
        parts.append(f"Free-run prediction on the commands alone ({where}, windows of {fr.horizon_s} s re-initialised "
                     f"from the reference):")
        parts.append(format_index_tables({m: v.indices for m, v in report.free_run.items()}, style=style))
    noise = noise_lines(report.flight)
    if noise:
        parts.append("Measurement noise per channel (sigma, how it was obtained):\n" + "\n".join(noise))
    refs = reference_comparison(report)
    if refs:
        parts.append("Hover thrust fraction (u^2 at hover) vs the autopilot's own estimates:\n" + "\n".join(refs))
    for n in report.notes:
        parts.append(f"note: {n}")
    return "\n\n".join(parts) + "\n"


def noise_lines(flight: Flight) -> list[str]:
    """One line per channel of ``flight.meta.noise``: sigma with its unit and how it was obtained."""
    m = flight.meta
    how = dict(getattr(m, "noise_method", {}) or {})
    default = "estimated from the data" if m.noise_estimated else "known (simulation setting)"
    lines = []
    for ch, sig in m.noise.items():
        unit = m.units.get(ch, "")
        lines.append(f"  {ch}: {sig:.4g} {unit}".rstrip() + f"  ({how.get(ch, default)})")
    return lines


def reference_comparison(report: MissionReport) -> list[str]:
    """Lines comparing each method's identified hover thrust with the autopilot's references in the flight."""
    if report.flight.meta.thrust_curve.get("u_mode", "sqrt_thrust") == "pwm":
        return ["  (commands are PWM fractions, not sqrt(thrust): hover thrust not comparable with the autopilot's)"]
    refs = {k: float(v) for k, v in report.flight.meta.references.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and float(v) > 0}
    lines = []
    for method, r in report.results.items():
        e = r.derived.get("hover_thrust")
        if e is None or e.value is None:
            lines.append(f"  {method}: hover thrust not determined")
            continue
        cmp = ", ".join(f"{k} {v:.3f} ({(e.value - v) / v:+.1%})" for k, v in refs.items())
        lines.append(f"  {method}: {e.value:.4f} ± {e.std or 0:.4f}" + (f"; {cmp}" if cmp else ""))
    return lines if refs else []


def _write_mission_files(report: MissionReport, folder: Path, *, figures: bool,
                         html_links: Sequence[tuple[str, str]] = ()) -> None:
    """Write the files of one mission report into ``folder`` (a staging folder of :class:`ReportFolder`)."""
    from .report import write_json

    meta = {"mission": report.name, "source_file": report.flight.meta.source_file,
            "source_kind": report.flight.meta.source_kind, "duration_s": report.flight.duration,
            "sample_rate_hz": report.flight.meta.sample_rate, "layout": report.flight.meta.layout.name,
            "convention": report.convention, "holdout": report.holdout, "failures": dict(report.failures),
            "elapsed_s": report.elapsed_s, "notes": list(report.notes),
            "method_settings": {m: dict(v) for m, v in report.method_settings.items()}}
    write_json(folder / "report.json", results=list(report.results.values()) or None,
               labels=list(report.results) or None, indices=report.indices or None,
               free_run=report.free_run or None, meta=meta)
    (folder / "report.txt").write_text(mission_text(report), encoding="utf-8")
    (folder / "report.md").write_text(mission_text(report, style="markdown"), encoding="utf-8")
    for method, r in report.results.items():
        r.states.to_csv(folder / f"states_{method}.csv", index=False)
    report.flight.save(folder / "flight.npz")
    if figures:
        from .viz import mission_figures

        mission_figures(report.train, report.results, folder / "figures")
    from .html import mission_html

    links = [*html_links, ("report.txt", "report.txt"), ("report.md", "report.md"), ("report.json", "report.json")]
    page = mission_html(report, figures_dir=folder / "figures" if figures else None, links=links)
    (folder / MISSION_PAGE).write_text(page, encoding="utf-8")


def write_mission(report: MissionReport, out_dir: str | os.PathLike[str], *, figures: bool = True,
                  force: bool = False, html_links: Sequence[tuple[str, str]] = ()) -> Path:
    """Write a mission's report directory: ``report.json``, ``report.txt``, ``report.md``, ``report.html`` (the
    self-contained page, figures embedded; ``html_links`` are ``(text, relative URL)`` pairs listed at its top,
    e.g. a batch summary), one CSV of reconstructed states per method, the flight itself (``flight.npz``), with
    ``figures`` the paper's Figures 3-8 and the identifier diagnostics as PNG, and ``quadflow-manifest.json``
    listing them.

    ``out_dir`` may be new, an empty folder or a report folder quadflow made (its manifest says so); a folder
    holding anything else is refused (:class:`QuadflowError`) unless ``force``, which replaces only quadflow's
    own files there; an existing file is always refused. The files are staged and committed by
    :class:`quadflow._atomic.ReportFolder`: an interrupted write leaves any previous report intact and nothing
    else behind. Returns the folder (resolved).
    """
    with ReportFolder(out_dir, force=force, kind="mission-report") as rf:
        _write_mission_files(report, rf.path, figures=figures, html_links=html_links)
    return rf.final


def identify_and_report(
    flights: Sequence[Flight],
    out_root: str | os.PathLike[str] | None,
    *,
    figures: bool = True,
    force: bool = False,
    **identify_options: Any,
) -> list[tuple[MissionReport, Path | None]]:
    """Identify each flight (e.g. each airborne segment of a log) and write its report.

    One report directory per flight: ``out_root`` itself for a single flight (:func:`write_mission`); for
    several, ``out_root`` becomes a report set (its own manifest, kind ``mission-report-set``) holding
    ``segment<N>`` report folders (:func:`segment_folder`, the name batch uses too), each with its own manifest,
    all written and committed together. The folder rules of :func:`write_mission` (and ``force``) apply to
    ``out_root``, checked before any fitting; None writes nothing. A flight whose identification fails in every
    method still gets its report (with the failures); ``identify_options`` go to :func:`identify_flight`.
    """
    root = check_report_folder(out_root, force=force) if out_root is not None else None
    reports = [identify_flight(flight, **identify_options) for flight in flights]
    if root is None or not reports:
        return [(rep, None) for rep in reports]
    if len(reports) == 1:
        return [(reports[0], write_mission(reports[0], root, figures=figures, force=force))]
    with ReportFolder(root, force=force, kind="mission-report-set") as rf:
        for i, rep in enumerate(reports, start=1):
            _write_mission_files(rep, rf.subreport(segment_folder(i)), figures=figures)
    return [(rep, rf.final / segment_folder(i)) for i, rep in enumerate(reports, start=1)]


def fly_paper_mission_on_fmu(*, seed: int = 0, fmu_path: str | os.PathLike[str] | None = None) -> Flight:
    """The paper scenario on quadflow's own FMU: Table 1 vehicle, paper mission, 100 Hz, noise 0.05 m/0.01 rad."""
    from .sources.cosim import fly
    from .sources.fmu import FmuPlant, build_fmu

    path = Path(fmu_path) if fmu_path is not None else build_fmu()
    with FmuPlant(path) as plant:
        return fly("paper", plant=plant, seed=seed)


def run_demo(out_dir: str | os.PathLike[str] = "quadflow-demo", *, methods: Sequence[str] = DEFAULT_METHODS,
             seed: int = 0, convention: str = "integral", holdout: float = 0.2, figures: bool = True,
             configs: Mapping[str, Any] | None = None, known: Mapping[str, float] | None = None,
             force: bool = False) -> tuple[MissionReport, Path]:
    """The main job: build quadflow's FMU, fly the paper mission on it in closed loop, identify with each
    method, and write the mission report into ``out_dir``. ``known`` (default :data:`DEMO_KNOWN`, Table 1's m
    and d) are the anchors, passed explicitly; the report's notes say so. The folder rules and ``force`` are
    those of :func:`write_mission`, checked before the flight."""
    check_report_folder(out_dir, force=force)
    flight = fly_paper_mission_on_fmu(seed=seed)
    ((report, where),) = identify_and_report([flight], out_dir, figures=figures, force=force, methods=methods,
                                             configs=configs,
                                             convention=convention, holdout=holdout,
                                             known=DEMO_KNOWN if known is None else known)
    assert where is not None
    return report, where


__all__ = ["CONFIG_CLASSES", "DEFAULT_METHODS", "DEMO_KNOWN", "MISSION_PAGE", "MissionReport", "changed_settings",
           "config_class", "config_defaults", "config_settings", "fly_paper_mission_on_fmu", "identify_and_report",
           "identify_flight", "internal_error_text", "load_source", "method_config", "mission_text",
           "reference_comparison", "run_demo", "segment_folder", "write_mission"]
