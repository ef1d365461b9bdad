"""Fleet plots of a batch: each identifiable group and the hover thrust across missions, and per vehicle.

Drawn on Agg canvases with matplotlib's object API: nothing here selects a backend or touches pyplot, so a
batch run from an application (a notebook, a GUI) leaves its matplotlib state alone.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .._atomic import atomic_write_bytes, atomic_write_text
from .._validate import json_safe
from .discovery import safe_component

__all__ = ["PLOTTED", "fleet_plots", "remove_fleet_plots", "vehicle_key"]

PLOTTED = ("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz", "Jz_over_Jx", "hover_thrust")
"""Quantities drawn across the missions (the five identifiable groups and the hover thrust fraction)."""


def vehicle_key(r: Mapping[str, Any]) -> str:
    """The vehicle a mission row belongs to (its ``vehicle`` column, "unknown vehicle" when empty): the key the
    per-vehicle plot and the consistency figures (:mod:`quadflow.batch.consistency`) group by."""
    return str(r.get("vehicle") or "unknown vehicle")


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
    key = hashlib.sha256(json.dumps([_PLOTS_VERSION, list(methods), json_safe(shown)]).encode()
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


def _figure(figsize: tuple[float, float], nrows: int = 1) -> tuple[Any, Any]:
    """A Figure on an Agg canvas, outside pyplot: no backend is chosen and no figure registered in the caller's
    process (a library call must not change the application's matplotlib state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, 1, sharex=nrows > 1)


def _draw_fleet_plots(missions: Sequence[Mapping[str, Any]], methods: Sequence[str], out: Path) -> list[Path]:
    import matplotlib
    from matplotlib.ticker import MaxNLocator
    from matplotlib.transforms import blended_transform_factory

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    x = list(range(1, len(missions) + 1))
    labels = [_mission_label(r) for r in missions]
    markers = "osD^v<>"
    for q in PLOTTED:
        fig, ax = _figure((max(6.0, min(16.0, 0.35 * len(missions) + 3)), 3.8))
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
        paths.append(p)

    # per vehicle, in log order
    vehicles: dict[str, list[Mapping[str, Any]]] = {}
    for r in missions:
        vehicles.setdefault(vehicle_key(r), []).append(r)
    fig, axes = _figure((8, 6.5), nrows=2)
    cmap = matplotlib.colormaps["tab10"]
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
    paths.append(p)
    return paths


def _save_png(fig: Any, path: Path) -> None:
    """Save a figure atomically (a half-written PNG never shows as a plot)."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    atomic_write_bytes(path, buf.getvalue())


def remove_fleet_plots(folder: str | os.PathLike[str]) -> None:
    """Remove the fleet plots an earlier run drew into ``folder`` (those its ``plots.json`` lists), and the list."""
    out = Path(folder)
    try:
        done = json.loads((out / "plots.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return
    names = done.get("files", []) if isinstance(done, dict) else []
    for n in names:
        if isinstance(n, str) and n == safe_component(n) and n.endswith(".png"):
            with contextlib.suppress(OSError):
                (out / n).unlink()
    with contextlib.suppress(OSError):
        (out / "plots.json").unlink()
    with contextlib.suppress(OSError):
        out.rmdir()  # only when empty
