"""Figures (matplotlib, imported lazily): the paper's Figures 3-8 and identifier diagnostics.

Each ``plot_*`` function draws on axes it is given (or creates a figure when ``ax`` is None) and returns the
axes/figure; :func:`mission_figures` writes a mission's figures as PNG files. Nothing here computes an estimate.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .flight import Flight
from .identify.base import FitStatus, IdentificationResult, StatesKind
from .model import OUTPUT_NAMES, STATE_UNITS

_LABELS = {"x": "x", "y": "y", "z": "z", "phi": "roll φ", "theta": "pitch θ", "psi": "yaw ψ"}


def _figure(figsize: tuple[float, float], nrows: int = 1, sharex: bool = False) -> tuple[Any, Any]:
    """A matplotlib Figure with an Agg canvas, outside pyplot: no global backend or figure registry touched."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, 1, sharex=sharex)
    return fig, axes


def _tight(fig: Any) -> None:
    """``fig.tight_layout()``, then the figure left without a layout engine.

    ``Figure.tight_layout`` fixes the subplot positions once but leaves a placeholder layout engine behind, and
    ``savefig`` treats any engine as a reason to draw the whole figure once more (text layout, ticks, legend,
    rendering disabled) before the real draw. The positions are final here, so that extra draw only costs time
    (about a fifth of a figure's); without the engine the saved PNG is the same, byte for byte.
    """
    import matplotlib as mpl

    fig.tight_layout()
    # set_layout_engine(None) consults these rcParams; pinned so that a user's rc cannot turn a layout engine back on
    with mpl.rc_context({"figure.autolayout": False, "figure.constrained_layout.use": False}):
        fig.set_layout_engine(None)


def _save(fig: Any, path: Path) -> Path:
    import io

    from ._atomic import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return atomic_write_bytes(path, buf.getvalue())


def reference_of(flight: Flight, name: str) -> tuple[np.ndarray, str]:
    """The reference trajectory of output ``name``: true state when available, else the observation."""
    if name in flight.available_states():
        return flight.S[:, flight.states.columns.get_loc(name)], (
            "true" if flight.meta.state_source == "truth" else "autopilot estimate")
    y, _ = flight.observations([name])
    return y[:, 0], "measured"


def _limit(ax: Any, v: np.ndarray, pad: float = 0.15) -> None:
    """Set ``ax``'s y range to the values ``v`` with a margin (nothing when ``v`` is empty or flat)."""
    if v.size == 0:
        return
    lo, hi = float(np.min(v)), float(np.max(v))
    span = hi - lo
    if not np.isfinite(span):
        return
    m = pad * span if span > 0 else max(abs(hi), 1e-3) * pad
    ax.set_ylim(lo - m, hi + m)


DIVERGENCE_BAND = 0.5
"""A free run has diverged once it is further outside the reference's range than this fraction of that range (or
non-finite): :func:`divergence_index`."""


def divergence_index(y: np.ndarray, ref: np.ndarray, band: float = DIVERGENCE_BAND) -> int:
    """The first sample where the free run ``y`` leaves the reference's range widened by ``band`` times its span on
    each side (or is not finite); ``len(y)`` when it never does."""
    r = ref[np.isfinite(ref)]
    if r.size == 0:
        return len(y)
    lo, hi = float(np.min(r)), float(np.max(r))
    span = max(hi - lo, 1e-3 * max(abs(lo), abs(hi), 1.0))
    with np.errstate(invalid="ignore"):
        out = ~np.isfinite(y) | (y < lo - band * span) | (y > hi + band * span)
    hits = np.flatnonzero(out)
    return int(hits[0]) if hits.size else len(y)


def plot_output(flight: Flight, results: Mapping[str, IdentificationResult], name: str,
                axes: Sequence[Any] | None = None) -> Sequence[Any]:
    """One of the paper's Figures 3-8: output ``name`` of each method against the reference, and the errors.

    ``axes``: two matplotlib axes (trajectory, error), created when None. A free run of the identified model
    (least squares' states) is drawn up to where it diverges (:func:`divergence_index`), that point marked in both
    panels; both panels are scaled to what is drawn, so an open-loop drift never flattens the rest.
    """
    if axes is None:
        _, axes = _figure((7, 5), 2, sharex=True)
    ref, kind = reference_of(flight, name)
    t = flight.t
    ax0, ax1 = axes
    if name in flight.measurements.columns:
        ax0.plot(t, flight.measurements[name].to_numpy(), ".", ms=1.5, color="0.7", label="measured")
    ax0.plot(t, ref, "k-", lw=1.2, label=kind)
    keep0 = [ref[np.isfinite(ref)]]
    keep1: list[np.ndarray] = []
    diverged = []
    for method, r in results.items():
        if name not in r.states.columns or r.status == FitStatus.FAILED:
            continue
        y = r.states[name].to_numpy(dtype=float)[: len(t)]
        if not np.isfinite(y).any():
            continue  # no states at all (e.g. least squares withheld groups: no free run): nothing to draw
        free = r.states_kind == StatesKind.FREE_RUN
        lab = method.upper() + (" (free run)" if free else "")
        n = divergence_index(y, ref[: len(y)]) if free else len(y)
        if free and n < len(y):
            lab += f", diverges at {t[n]:.1f} s"
            diverged.append(method.upper())
        e = y[:n] - ref[:n]
        line = ax0.plot(t[:n], y[:n], lw=1.0, label=lab)[0]
        ax1.plot(t[:n], e, lw=0.9, color=line.get_color(), label=lab)
        if n < len(y):
            for ax in (ax0, ax1):
                ax.axvline(t[n], color=line.get_color(), lw=0.8, ls="--")
            if n > 0:
                ax0.plot([t[n - 1]], [y[n - 1]], "x", color=line.get_color(), ms=6)
        keep0.append(y[:n][np.isfinite(y[:n])])
        keep1.append(e[np.isfinite(e)])
    # the axes follow what is drawn: the reference, the reconstructions and each free run up to its divergence
    _limit(ax0, np.concatenate(keep0))
    errs = np.concatenate(keep1) if keep1 else np.zeros(0)
    if errs.size:
        _limit(ax1, errs)
    else:
        ax1.text(0.5, 0.5, "no estimate of this output to compare", ha="center", va="center",
                 transform=ax1.transAxes, fontsize=8, color="0.4")
    if diverged:
        ax0.set_title(f"{', '.join(diverged)} free run (open loop) diverges: drawn up to the dashed line",
                      fontsize=8)
    unit = STATE_UNITS.get(name, "")
    ax0.set_ylabel(f"{_LABELS.get(name, name)} [{unit}]")
    ax1.set_ylabel(f"error [{unit}]")
    ax1.set_xlabel("t [s]")
    ax0.legend(loc="best", fontsize=8)
    ax1.axhline(0.0, color="k", lw=0.5)
    return axes


def plot_param_history(result: IdentificationResult, ax: Any = None) -> Any:
    """Parameter trajectories (EKF) with their +-1 sigma band, relative to the truth (or the final estimate).

    ``result.diagnostics["param_history"]``: ``{name: DataFrame with columns t, value, std}``.
    """
    hist = result.diagnostics.get("param_history")
    if ax is None:
        _, ax = _figure((7, 4))
    if not hist:
        ax.text(0.5, 0.5, "no parameter history", ha="center", transform=ax.transAxes)
        return ax
    truth_used = False
    for name, df in hist.items():
        t = np.asarray(df["t"], dtype=float)
        v = np.asarray(df["value"], dtype=float)
        sd = np.asarray(df["std"], dtype=float)
        est = result.estimates().get(name)
        scale = est.truth if est is not None and est.truth else (v[-1] if v[-1] != 0 else 1.0)
        truth_used |= bool(est is not None and est.truth)
        line = ax.plot(t, v / scale, lw=1.0, label=name)[0]
        ax.fill_between(t, (v - sd) / scale, (v + sd) / scale, color=line.get_color(), alpha=0.2)
    ax.axhline(1.0, color="k", lw=0.5)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("estimate / truth" if truth_used else "estimate / final estimate")
    ax.legend(fontsize=8, ncol=3)
    return ax


LOSS_HISTORY_KEYS = ("loss_history", "history")
"""Diagnostics keys that hold a training-loss history (the PINN's: ``history``, one array per loss term)."""


def _loss_history(result: IdentificationResult) -> Any:
    for key in LOSS_HISTORY_KEYS:
        h = result.diagnostics.get(key)
        if h is not None and (isinstance(h, Mapping) or np.ndim(h) == 1):
            return h
    return None


def plot_loss_history(result: IdentificationResult, ax: Any = None) -> Any:
    """PINN (or any method with ``diagnostics['loss_history']``) loss curves on a log scale."""
    hist = _loss_history(result)
    if ax is None:
        _, ax = _figure((7, 4))
    if hist is None:
        ax.text(0.5, 0.5, "no loss history", ha="center", transform=ax.transAxes)
        return ax
    items = list(hist.items()) if isinstance(hist, Mapping) else [("loss", hist)]
    cols = list(result.diagnostics.get("history_columns") or [])
    stages = [(k, np.asarray(v, dtype=float)) for k, v in items]
    if cols and stages and all(v.ndim == 2 and v.shape[1] == len(cols) for _, v in stages if v.size):
        # one table per training stage (rows: iterations; columns: history_columns): one curve per loss term over
        # the stages in order, the stage boundaries marked
        table = np.vstack([v for _, v in stages if v.size])
        x = np.arange(table.shape[0])
        for j, name in enumerate(cols):
            if name in ("iteration", "step", "gamma"):
                continue
            ax.semilogy(x, np.abs(table[:, j]) + 1e-30, lw=1.0, label=name)
        at = 0
        for k, v in stages:
            if v.size:
                ax.axvline(at, color="0.8", lw=0.6)
                ax.text(at, 1.0, f" {k}", transform=ax.get_xaxis_transform(), fontsize=7, va="top", color="0.4")
                at += v.shape[0]
        ax.set_xlabel("logged step (stages in order)")
    else:
        for key, vals in stages:
            if key in ("iteration", "step"):
                continue
            if vals.ndim == 1 and vals.size:
                ax.semilogy(np.arange(vals.size), np.abs(vals) + 1e-30, lw=1.0, label=str(key))
        ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    return ax


def mission_figures(flight: Flight, results: Mapping[str, IdentificationResult], out_dir: str | Path,
                    outputs: Sequence[str] = OUTPUT_NAMES) -> list[Path]:
    """Write the paper's Figures 3-8 (one PNG per output) and the diagnostics figures into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    have = set(flight.available_states()) | set(flight.observed_channels())
    for i, name in enumerate(outputs):
        if name not in have:
            continue  # the flight holds no data for this output (e.g. a log without positions): no figure
        fig, axes = _figure((7, 5), 2, sharex=True)
        plot_output(flight, results, name, axes)
        fig.suptitle(f"Figure {3 + i}: {_LABELS.get(name, name)} and its error")
        _tight(fig)
        paths.append(_save(fig, out / f"fig{3 + i}_{name}.png"))
    for method, r in results.items():
        for key, draw, title, suffix in (("param_history", plot_param_history, "parameter estimates ±1σ",
                                          "param_history"),
                                         ("loss_history", plot_loss_history, "training loss", "loss")):
            present = _loss_history(r) is not None if key == "loss_history" else key in r.diagnostics
            if present:
                fig, ax = _figure((7, 4))
                draw(r, ax)
                ax.set_title(f"{method.upper()} {title}")
                _tight(fig)
                paths.append(_save(fig, out / f"{method}_{suffix}.png"))
    return paths
