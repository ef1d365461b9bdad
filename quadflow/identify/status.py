"""The statuses of identification results: fit outcomes, estimate statuses, the thresholds that assign them.

Enums compare equal to their string values (``FitStatus.CONVERGED == "converged"``), so rows, JSON files and
older code that hold the strings keep working; new code uses the members.
"""

from __future__ import annotations

import math
from enum import StrEnum

__all__ = [
    "DISAGREE_N_SIGMA", "RELIABLE_STATUSES", "UNDETERMINED_REL_STD", "WEAK_REL_STD", "EstimateStatus", "FitStatus",
    "StatesKind", "estimate_status",
]


class FitStatus(StrEnum):
    """Outcome of one identifier's fit (compares equal to its string value)."""

    CONVERGED = "converged"
    """The method's own convergence checks passed."""
    NOT_CONVERGED = "not_converged"
    """An estimate exists but the method's checks failed: its values are unreliable and labelled so."""
    FAILED = "failed"
    """No usable estimate."""


class EstimateStatus(StrEnum):
    """What a reported quantity is worth (compares equal to its string value)."""

    IDENTIFIED = "identified"
    """Converged method, calibrated sigma small, excited by the data, no disagreement between methods."""
    WEAK = "weak"
    """Converged, but the relative sigma is above WEAK_REL_STD."""
    KNOWN = "known"
    """Given by the caller as an anchor."""
    UNIDENTIFIABLE = "unidentifiable"
    """Not determined by motion data with the anchors given (scaling symmetry)."""
    UNDETERMINED = "not determined"
    """The data do not determine it (relative sigma above UNDETERMINED_REL_STD, or the estimate failed)."""
    NO_STD = "no uncertainty"
    """An estimate whose identifier gave no uncertainty: printed, never labelled identified."""
    UNRELIABLE = "unreliable"
    """The method did not converge, or the value failed a check of its own fit (another group of the fit physically
    impossible; the rotational estimator's rate-prediction gate): shown, with the reason, never in a summary."""
    DISAGREE = "methods disagree"
    """Converged methods disagree by more than their combined 3 sigma: none of them is called identified."""
    IMPOSSIBLE = "physically impossible"
    """The estimate came out negative by more than its uncertainty allows (a group of positive quantities): the data
    contradict the model; no number is reported, the note gives the value and the reason."""


class StatesKind(StrEnum):
    """What the ``states`` of a result are (compares equal to its string value)."""

    RECONSTRUCTION = "reconstruction"
    """An estimate of the flown states from the data (the EKF's filter/smoother, the PINN's networks)."""
    FREE_RUN = "free_run"
    """The identified model simulated on the commands alone from the first state (least squares)."""


RELIABLE_STATUSES = frozenset({EstimateStatus.IDENTIFIED, EstimateStatus.WEAK, EstimateStatus.KNOWN})
"""Statuses whose value may enter a summary as a result (weak ones flagged)."""

DISAGREE_N_SIGMA = 3.0
"""Two converged methods whose estimates differ by more than this many combined sigmas disagree."""

WEAK_REL_STD = 0.05
"""Relative standard deviation above which an estimate is flagged weak."""
UNDETERMINED_REL_STD = 0.5
"""Relative standard deviation above which the data do not determine a quantity (no number is reported)."""


def estimate_status(value: float, std: float | None) -> EstimateStatus:
    """The status of an estimate of a converged fit from its relative standard deviation alone."""
    if std is None:
        return EstimateStatus.NO_STD
    rel = abs(std / value) if value != 0 else math.inf
    if rel > UNDETERMINED_REL_STD:
        return EstimateStatus.UNDETERMINED
    if rel > WEAK_REL_STD:
        return EstimateStatus.WEAK
    return EstimateStatus.IDENTIFIED
