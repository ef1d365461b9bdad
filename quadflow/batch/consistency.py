"""Consistency across the flights of one vehicle (issue 10 item 6): per vehicle with two or more missions, per
method and quantity, do the missions agree within their sigmas? Written as ``consistency.json`` beside the
summary and shown as a table per vehicle on ``index.html``.

The vehicle is the summary's ``vehicle`` column (autopilot, board, frame as the log names them; the key the
fleet plots group by, :func:`quadflow.batch.fleet.vehicle_key`). Logs of different airframes that name the same
autopilot, board and frame share it, so a disagreement can also mean "not one airframe". A mission's value
enters only when its status is identified or weak (:data:`quadflow.consistency.CONSISTENCY_STATUSES`) from a fit
that converged with a finite, positive sigma: the summary rows hold a value only in that case (``unreliable``,
``unidentifiable``, ``methods-disagree`` or a fit that did not converge: no value) and ``known`` anchors are left
out (they are the user's number, not an estimate). The figures are :func:`quadflow.consistency.agreement`'s.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from ..consistency import CONSISTENCY_STATUSES, agreement
from .fleet import vehicle_key

__all__ = ["CONSISTENCY_FORMAT", "CONSISTENCY_QUANTITIES", "mission_label", "vehicle_consistency"]

CONSISTENCY_FORMAT = "quadflow.batch-consistency"
CONSISTENCY_QUANTITIES = ("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz", "Jz_over_Jx", "hover_thrust")
"""The quantities compared across flights: the five identifiable groups and the hover thrust fraction."""


def mission_label(r: Mapping[str, Any]) -> str:
    """How a mission is named in the consistency figures: ``<source> #<segment>``."""
    return f"{r.get('source', '')} #{r.get('segment')}"


def _finite(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def vehicle_consistency(rows: Sequence[Mapping[str, Any]], methods: Sequence[str], n_sigma: float = 2.0,
                        quantities: Sequence[str] = CONSISTENCY_QUANTITIES) -> dict[str, Any]:
    """The consistency document (``consistency.json``) for summary ``rows``::

        {"format", "version", "n_sigma", "statuses", "quantities", "methods",
         "vehicles": [{"vehicle", "n_missions", "missions": [label, ...],
                       "methods": {method: {quantity: {"verdict", "n", "values": [{"label", "value", "std",
                                                       "status"}], "left_out": [{"label", "status"}],
                                                       ... agreement's figures when n >= 2}}}}]}

    Every vehicle is listed (sorted by name); ``methods`` only for a vehicle with two missions or more.
    ``verdict``: "consistent" (no pair beyond ``n_sigma`` combined sigma), "disagree" (some pair beyond it:
    ``disagree`` lists them) or "too few" (fewer than two reliable values)."""
    missions = [r for r in rows if r.get("segment")]
    by_vehicle: dict[str, list[Mapping[str, Any]]] = {}
    for r in missions:
        by_vehicle.setdefault(vehicle_key(r), []).append(r)
    vehicles = []
    for veh in sorted(by_vehicle):
        rs = by_vehicle[veh]
        entry: dict[str, Any] = {"vehicle": veh, "n_missions": len(rs), "missions": [mission_label(r) for r in rs]}
        if len(rs) >= 2:
            entry["methods"] = {m: {q: _quantity(rs, m, q, n_sigma) for q in quantities} for m in methods}
        vehicles.append(entry)
    return {"format": CONSISTENCY_FORMAT, "version": 1, "n_sigma": n_sigma, "statuses": list(CONSISTENCY_STATUSES),
            "quantities": list(quantities), "methods": list(methods), "vehicles": vehicles}


def _quantity(rs: Sequence[Mapping[str, Any]], m: str, q: str, n_sigma: float) -> dict[str, Any]:
    values: list[dict[str, Any]] = []
    left_out: list[dict[str, str]] = []
    for r in rs:
        v, sd, st = _finite(r.get(f"{m}.{q}")), _finite(r.get(f"{m}.{q}.std")), r.get(f"{m}.{q}.status")
        status = str(st) if st not in (None, "") and not (isinstance(st, float) and math.isnan(st)) else ""
        if v is not None and sd is not None and sd > 0 and status in CONSISTENCY_STATUSES:
            values.append({"label": mission_label(r), "value": v, "std": sd, "status": status})
        else:
            why = status or (str(r.get("outcome")) if r.get("outcome") not in (None, "ok") else "no value")
            if v is not None and status in CONSISTENCY_STATUSES:
                why = f"{status}, no finite sigma"
            left_out.append({"label": mission_label(r), "status": why})
    info = agreement([x["label"] for x in values], [x["value"] for x in values], [x["std"] for x in values],
                     n_sigma)
    verdict = "too few" if info["n"] < 2 else ("consistent" if info["consistent"] else "disagree")
    return {"verdict": verdict, **info, "values": values, "left_out": left_out}
