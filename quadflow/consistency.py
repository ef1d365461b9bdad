"""Cross-flight consistency of identified quantities (issue 10 item 6): do several flights of one vehicle agree
within their sigmas? Numerical only (numpy and scipy; no I/O, no plotting), imported by
:mod:`quadflow.identify.rotation` (re-exported there as ``consistency``) and by :mod:`quadflow.batch`.

Per quantity, over the flights with a finite value and a positive sigma:

- ``mean``: the inverse-variance weighted mean ``sum(w v) / sum(w)``, ``w = 1 / sd^2``, and ``mean_std``
  ``= 1 / sqrt(sum w)``, its sigma if the flights agree (one vehicle, independent flights, calibrated sigmas);
- ``spread_std``: the standard deviation of the values (ddof 1), ``rel_spread`` the same over ``|mean of the
  values|``, and ``median_rel_std`` the flights' typical relative sigma, for comparison;
- ``chi2_dof``: ``sum(((v - mean) / sd)^2) / (n - 1)`` (about 1 when the sigmas describe the scatter, larger when
  the flights disagree or the sigmas are too small), and ``chi2_p``, the probability of a chi^2 at least this
  large with ``n - 1`` degrees of freedom if they agree;
- ``disagree``: every pair whose difference exceeds ``n_sigma`` times its combined sigma ``hypot(sd_a, sd_b)``
  (``a``, ``b``, ``z``), ``consistent`` when there is none; ``n_pairs`` the pairs tested and
  ``expected_false_pairs`` how many of them would be flagged on average by chance alone when every flight agrees
  with Gaussian errors (``n_pairs * P(|N(0,1)| > n_sigma)``: 4.55 % of the pairs at 2 sigma), so that a flag
  among many flights can be judged.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["CONSISTENCY_STATUSES", "DEFAULT_GROUPS", "agreement", "consistency"]

CONSISTENCY_STATUSES = ("identified", "weak")
"""The statuses whose values enter the ``identified`` figures of :func:`consistency` (the values of
:class:`quadflow.identify.base.EstimateStatus`; a known value is the user's anchor, not an estimate)."""

DEFAULT_GROUPS = ("db_over_Jx", "db_over_Jy", "k_over_Jz", "b_over_m")


def agreement(labels: Sequence[str], values: Sequence[float], stds: Sequence[float],
              n_sigma: float = 2.0) -> dict[str, Any]:
    """The agreement of ``values`` with sigmas ``stds`` (one per flight, named by ``labels``): the figures of the
    module text. Fewer than two values give ``{"n": n}`` only. Raises ValueError for lengths that differ, a
    sigma that is not finite and positive, or a value that is not finite."""
    n = len(values)
    if len(labels) != n or len(stds) != n:
        raise ValueError(f"agreement: {len(labels)} labels, {n} values and {len(stds)} sigmas must be as many")
    if not (math.isfinite(n_sigma) and n_sigma > 0):
        raise ValueError(f"agreement: n_sigma must be finite and > 0, got {n_sigma!r}")
    vals = np.asarray(values, dtype=float)
    sds = np.asarray(stds, dtype=float)
    if not (np.all(np.isfinite(vals)) and np.all(np.isfinite(sds)) and np.all(sds > 0)):
        raise ValueError("agreement: every value must be finite and every sigma finite and > 0")
    if n < 2:
        return {"n": n}
    from scipy.special import gammaincc

    w = 1.0 / sds ** 2
    mean = float(w @ vals / w.sum())
    chi2 = float(np.sum(((vals - mean) / sds) ** 2))
    pairs = []
    for i in range(n):
        for j in range(i + 1, n):
            z = abs(vals[i] - vals[j]) / math.hypot(sds[i], sds[j])
            if z > n_sigma:
                pairs.append({"a": str(labels[i]), "b": str(labels[j]), "z": float(z)})
    n_pairs = n * (n - 1) // 2
    mean_v = float(vals.mean())
    return {"n": n, "mean": mean, "mean_std": float(1.0 / math.sqrt(w.sum())),
            "spread_std": float(vals.std(ddof=1)),
            "rel_spread": float(vals.std(ddof=1) / abs(mean_v)) if mean_v != 0 else math.nan,
            "median_rel_std": float(np.median(sds / np.abs(vals))) if np.all(vals != 0) else math.nan,
            "chi2_dof": chi2 / (n - 1), "chi2_p": float(gammaincc((n - 1) / 2.0, chi2 / 2.0)),
            "disagree": pairs, "consistent": not pairs, "n_pairs": n_pairs,
            "expected_false_pairs": n_pairs * math.erfc(n_sigma / math.sqrt(2.0))}


def consistency(results: Sequence[Mapping[str, Any]], n_sigma: float = 2.0,
                groups: Sequence[str] = DEFAULT_GROUPS) -> dict[str, Any]:
    """Cross-flight consistency of the groups.

    ``results``: one mapping per flight with ``"label"`` and ``"groups"`` ``{group: {"value", "std", "status"}}``
    (as the benchmark rows, or ``{g: asdict(result.groups[g])}``). Per group: ``n`` and ``flights``, the flights
    with a finite value and a positive sigma; ``all``, :func:`agreement` over them; ``identified``, the same over
    those whose status is one of :data:`CONSISTENCY_STATUSES` (identified or weak) only."""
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
        for key, sel in (("all", rows), ("identified", [x for x in rows if x[3] in CONSISTENCY_STATUSES])):
            info[key] = agreement([x[0] for x in sel], [x[1] for x in sel], [x[2] for x in sel], n_sigma)
        out["groups"][g] = info
    return out
