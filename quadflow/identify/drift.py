"""Drift of the thrust coefficient within a flight (one job: b/m on the two halves of the translational equations).

The model holds ``b`` constant; on a real flight the thrust per unit command falls as the battery sags (the logs
often carry no voltage), so a constant-``b`` fit returns an average whose sigma - computed as if ``b`` were
constant - is far too small for any one moment of the flight. :func:`translational_drift` refits ``b/m`` by least
squares on the equation windows of the first and of the second half of the flight (the same weighted rows least
squares solves, split in time) and compares the two against their combined sigma. Each half's sigma is computed as
the whole fit's is (kernel-filtered noise, inflated by the half's own residual autocovariance, errors in variables),
so the test is calibrated as far as least squares' sigma is.

:func:`apply_drift` (used by :func:`quadflow.identify.crosscheck.cross_check`) downgrades ``b/m`` and what is
derived from it from ``identified`` to ``weak`` in every converged method when the check fires.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from ..params import PARAM_NAMES
from .identifiability import depends_on
from .result import IdentificationResult
from .status import EstimateStatus, FitStatus

__all__ = ["DRIFT_N_SIGMA", "apply_drift", "translational_drift"]

DRIFT_N_SIGMA = 3.0
"""The halves' b/m differing by more than this many combined sigmas is a drift (false alarms about 0.3 % for a
calibrated sigma, a few % where least squares' sigma is 1.3x small)."""

B_GROUPS = ("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz")
"""The groups proportional to the thrust (and rotor-drag) coefficient per unit command: a sagging battery scales
every rotor's force and torque per command alike, so all four drift together (Jz/Jx and the ratios do not)."""
B_DERIVED = (*B_GROUPS, "hover_command", "hover_thrust", "thrust_to_weight")
"""The groups and derived figures a drift of b moves."""


def translational_drift(X: Sequence[np.ndarray], L: Sequence[np.ndarray],
                        half_var: Callable[[list[np.ndarray], list[np.ndarray], float], float],
                        *, n_sigma: float = DRIFT_N_SIGMA) -> dict[str, Any] | None:
    """Compare b/m fitted on the two halves of the translational equations.

    ``X``, ``L``: per axis (x, y, z) the weighted regressors (rows, p) - column 0 the thrust regressor, any further
    columns nuisances such as drag - and left-hand sides (rows,) least squares solved, rows in time order.
    ``half_var(Xh, eh, ratio)``: the variance of b/m of a half from its regressors and residuals per axis, computed
    as the whole fit's is (least squares passes its own covariance with its noise levels; ``ratio`` is the whole
    fit's information on b/m over the half's, for terms that scale with it such as errors in variables). Each half's
    sigma thus comes from its own residuals: a drift inflates the whole fit's sigma (its residuals carry the drift),
    not the halves'. Returns None when a half has too few rows to fit; else the two estimates with sigmas, the
    relative change (second half against the first), its z-score and whether it exceeds ``n_sigma``.
    """
    n_rows = [x.shape[0] for x in X]
    p = X[0].shape[1]
    if min(n_rows) < 4 * p:
        return None
    info_all = _info_bm(np.concatenate(list(X)))
    est, sds = [], []
    for half in (0, 1):
        rows = [slice(0, r // 2) if half == 0 else slice(r // 2, r) for r in n_rows]
        Xh = [x[s] for x, s in zip(X, rows)]
        Lh = [y[s] for y, s in zip(L, rows)]
        sol = np.linalg.lstsq(np.concatenate(Xh), np.concatenate(Lh), rcond=None)[0]
        info_h = _info_bm(np.concatenate(Xh))
        if not (info_h > 0 and math.isfinite(info_h)):
            return None
        var = float(half_var(Xh, [y - x @ sol for x, y in zip(Xh, Lh)], info_all / info_h))
        if not (math.isfinite(var) and var > 0):
            return None
        est.append(float(sol[0]))
        sds.append(math.sqrt(var))
    comb = math.hypot(sds[0], sds[1])
    z = (est[1] - est[0]) / comb
    fires = bool(abs(z) > n_sigma)
    rel = (est[1] - est[0]) / abs(est[0]) if est[0] != 0 else math.nan
    text = (f"b/m on the first half {est[0]:.4g} ± {sds[0]:.2g}, on the second {est[1]:.4g} ± {sds[1]:.2g} "
            f"({rel:+.1%}, {z:+.1f} combined sigma; threshold {n_sigma:g})")
    return {"b_over_m_first": est[0], "std_first": sds[0], "b_over_m_second": est[1], "std_second": sds[1],
            "relative_change": rel, "z": z, "n_sigma": n_sigma, "fires": fires, "text": text}


def _info_bm(X: np.ndarray) -> float:
    """The information of the thrust column once the nuisance columns are profiled out: 1 / (X'X)^-1[0, 0]."""
    A = X.T @ X
    try:
        inv = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return math.nan
    return 1.0 / float(inv[0, 0]) if inv[0, 0] > 0 else math.nan


def apply_drift(results: Mapping[str, IdentificationResult], drift: Mapping[str, Any]
                ) -> tuple[dict[str, IdentificationResult], str]:
    """Relabel b/m, the torque groups (which scale with b alike), the figures derived from them and the physical
    parameters that hang on them from ``identified`` to ``weak`` in every converged method (a constant-b model
    fitted to a drifting b returns an average, whatever the method). Returns the results and the note."""
    note = ("b drifts within the flight (battery sag, temperature, a changing load): " + str(drift["text"])
            + "; the constant-b model's b/m, and the torque groups that scale with b, are averages over the flight: "
            "not labelled identified")
    short = "b drifts within the flight: " + str(drift["text"])
    out = dict(results)
    for m, r in results.items():
        if r.status != FitStatus.CONVERGED:
            continue
        for name in B_DERIVED:
            e = r.estimates().get(name)
            if e is not None and e.status == EstimateStatus.IDENTIFIED:
                r = r.relabel(name, EstimateStatus.WEAK, short)
        for p in PARAM_NAMES:
            pe = r.params.get(p)
            if pe is not None and pe.status == EstimateStatus.IDENTIFIED and depends_on(p, r.known) & set(B_GROUPS):
                r = r.relabel(p, EstimateStatus.WEAK, "derived from groups that scale with b; " + short)
        out[m] = r
    return out, note
