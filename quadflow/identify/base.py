"""The identifier interface: what every identifier module imports (one import line for lsq, ekf, pinn, ...).

Each identifier module (``lsq``, ``ekf``, ``pinn``, ``rotation``) exposes::

    fit(flight, *, known=None, bounds=None, initial=None, config=None) -> IdentificationResult

- ``known``: physical parameters taken as known, ``{"m": 0.65, "d": 0.165}`` (names of PARAM_NAMES).
- ``bounds``: ``{name: (lo, hi)}`` for physical parameters or groups (GROUP_NAMES).
- ``initial``: ``{name: value}`` initial guesses for physical parameters or groups.
- ``config``: the method's own frozen config dataclass.

The result always carries the five identifiable groups with their covariance and the model they belong to;
physical parameters are derived from the groups and the known anchors only where the anchors determine them
(:func:`determined`); anything else is reported with ``value=None`` and the reason.

The pieces live in one module each and are re-exported here: :mod:`.status` (FitStatus, EstimateStatus,
StatesKind, thresholds), :mod:`.inputs` (Prior, flight checks, the model for a flight), :mod:`.identifiability`
(groups, anchors, derived figures), :mod:`.result` (Estimate, IdentificationResult, make_result) and
:mod:`.crosscheck` (methods that disagree).
"""

from __future__ import annotations

from .crosscheck import cross_check
from .identifiability import (
    LOG_GROUPS,
    anchor_conflicts,
    anchor_hint,
    depends_on,
    derived_figures,
    determined,
    physical_from_groups,
)
from .inputs import (
    Prior,
    check_flight,
    model_for,
    saturation_fraction,
    theta_from_prior,
)
from .result import Estimate, IdentificationResult, make_result
from .status import (
    DISAGREE_N_SIGMA,
    RELIABLE_STATUSES,
    UNDETERMINED_REL_STD,
    WEAK_REL_STD,
    EstimateStatus,
    FitStatus,
    StatesKind,
    estimate_status,
)

STATUS_IDENTIFIED = EstimateStatus.IDENTIFIED
STATUS_WEAK = EstimateStatus.WEAK
STATUS_KNOWN = EstimateStatus.KNOWN
STATUS_UNIDENTIFIABLE = EstimateStatus.UNIDENTIFIABLE
STATUS_UNDETERMINED = EstimateStatus.UNDETERMINED
STATUS_NO_STD = EstimateStatus.NO_STD
STATUS_UNRELIABLE = EstimateStatus.UNRELIABLE
STATUS_DISAGREE = EstimateStatus.DISAGREE

__all__ = [
    "DISAGREE_N_SIGMA", "LOG_GROUPS", "RELIABLE_STATUSES", "UNDETERMINED_REL_STD", "WEAK_REL_STD", "Estimate",
    "EstimateStatus", "FitStatus", "IdentificationResult", "Prior", "StatesKind", "anchor_conflicts", "anchor_hint",
    "check_flight", "cross_check", "depends_on", "derived_figures", "determined", "estimate_status", "make_result",
    "model_for", "physical_from_groups", "saturation_fraction", "theta_from_prior",
]
