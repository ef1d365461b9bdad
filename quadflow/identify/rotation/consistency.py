"""Checks across sources and flights (one job): the identified hover thrust against the autopilot's own figures
(:func:`hover_check`) and the cross-flight consistency of the groups (:func:`consistency`, defined in
:mod:`quadflow.consistency` so that the batch summary uses the same computation; re-exported here)."""

from __future__ import annotations

import math
from typing import Any

from ...consistency import consistency
from ...flight import Flight
from ...model import GRAVITY
from ..base import IdentificationResult

__all__ = ["consistency", "hover_check"]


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
