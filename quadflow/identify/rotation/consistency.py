"""Checks across sources and flights (one job): the identified hover thrust against the autopilot's own figures
(:func:`hover_check`) and the cross-flight consistency of the groups (:func:`consistency`)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ...flight import Flight
from ...model import GRAVITY
from ..base import IdentificationResult


def hover_check(result: IdentificationResult, flight: Flight) -> dict[str, Any]:
    """The identified hover thrust fraction ``g / (4 b/m)`` against the autopilot's own figures in
    ``flight.meta.references`` (MOT_THST_HOVER, CTUN.ThH, THR_MID, MPC_THR_HOVER, hover_thrust_estimate, ...):
    relative differences; ``within_5pct`` against the first learned figure present."""
    d = result.diagnostics or {}
    bm = d.get("b_over_m")
    if not bm:
        return {"hover": None, "note": "no b/m (no accelerometer)"}
    n_rot = len(flight.meta.layout.xy)
    h = float(GRAVITY / bm["value"] / n_rot) if bm["value"] > 0 else math.nan
    h_sd = h * bm["std"] / bm["value"] if bm["value"] > 0 else math.nan
    refs = {k: float(v) for k, v in (flight.meta.references or {}).items() if isinstance(v, (int, float))}
    rel = {k: h / v - 1.0 for k, v in refs.items() if v > 0}
    # learned figures first, then the median throttle in flight, then set-up parameters (THR_MID is a stick setting)
    learned = next((k for k in ("MOT_THST_HOVER", "CTUN.ThH_median", "hover_thrust_estimate", "CTUN.ThO_median",
                                "CTUN.ThrOut_median", "MPC_THR_HOVER", "TRIM_THROTTLE", "THR_MID") if k in rel), None)
    return {"hover": h, "hover_std": h_sd, "references": refs, "rel_diff": rel, "compared_with": learned,
            "within_5pct": (abs(rel[learned]) <= 0.05) if learned else None}


def consistency(results: Sequence[Mapping[str, Any]], n_sigma: float = 2.0,
                groups: Sequence[str] = ("db_over_Jx", "db_over_Jy", "k_over_Jz", "b_over_m")) -> dict[str, Any]:
    """Cross-flight consistency of the groups (issue 10 item 6).

    ``results``: one mapping per flight with ``"label"`` and ``"groups"`` ``{group: {"value", "std", "status"}}``
    (as the benchmark rows, or ``{g: asdict(result.groups[g])}``). Per group: the flights with a finite value and
    sigma, the inverse-variance mean and its sigma, the spread (standard deviation of the values), chi^2 / dof about
    the mean, and every pair whose difference exceeds ``n_sigma`` times its combined sigma (flagged). Only
    flights where the group is identified or weak enter the ``identified_*`` figures."""
    out: dict[str, Any] = {"n_sigma": n_sigma, "groups": {}}
    for g in groups:
        rows = []
        for r in results:
            e = (r.get("groups") or {}).get(g)
            if not e or e.get("value") is None or e.get("std") is None:
                continue
            v, sd = float(e["value"]), float(e["std"])
            if math.isfinite(v) and math.isfinite(sd) and sd > 0:
                rows.append((str(r.get("label", "?")), v, sd, str(e.get("status", ""))))
        info: dict[str, Any] = {"n": len(rows), "flights": [{"label": a, "value": v, "std": sd, "status": st}
                                                            for a, v, sd, st in rows]}
        for key, sel in (("all", rows), ("identified", [x for x in rows if x[3] in ("identified", "weak")])):
            if len(sel) < 2:
                info[key] = {"n": len(sel)}
                continue
            vals = np.array([x[1] for x in sel])
            sds = np.array([x[2] for x in sel])
            w = 1.0 / sds ** 2
            mean = float(w @ vals / w.sum())
            chi2 = float(np.sum(((vals - mean) / sds) ** 2))
            pairs = []
            for i in range(len(sel)):
                for j in range(i + 1, len(sel)):
                    z = abs(vals[i] - vals[j]) / math.hypot(sds[i], sds[j])
                    if z > n_sigma:
                        pairs.append({"a": sel[i][0], "b": sel[j][0], "z": float(z)})
            info[key] = {"n": len(sel), "mean": mean, "mean_std": float(1.0 / math.sqrt(w.sum())),
                         "spread_std": float(vals.std(ddof=1)),
                         "rel_spread": float(vals.std(ddof=1) / abs(vals.mean())),
                         "median_rel_std": float(np.median(sds / np.abs(vals))), "chi2_dof": chi2 / (len(sel) - 1),
                         "disagree": pairs, "consistent": not pairs}
        out["groups"][g] = info
    return out

