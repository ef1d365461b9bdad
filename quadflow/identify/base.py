"""What every identifier shares: prior specification, the result type, and the identifiability bookkeeping.

Each identifier module (``lsq``, ``ekf``, ``pinn``) exposes::

    fit(flight, *, known=None, bounds=None, initial=None, config=None) -> IdentificationResult

- ``known``: physical parameters taken as known, ``{"m": 0.65, "d": 0.165}`` (names of PARAM_NAMES).
- ``bounds``: ``{name: (lo, hi)}`` for physical parameters or groups (GROUP_NAMES).
- ``initial``: ``{name: value}`` initial guesses for physical parameters or groups.
- ``config``: the method's own frozen config dataclass.

The result always carries the five identifiable groups with their covariance; physical parameters are
derived from the groups and the known anchors only where the anchors determine them (:func:`determined`);
anything else is reported with ``value=None`` and the reason.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
import pandas as pd

from ..errors import ConfigError, IdentificationError
from ..flight import Flight
from ..model import GRAVITY, QuadModel
from ..params import (
    GROUP_NAMES,
    GROUP_UNITS,
    PARAM_NAMES,
    PARAM_UNITS,
    QuadParams,
    RotorLayout,
    check_names,
    groups_from_params,
    groups_jacobian,
)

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
    """The method did not converge: the value is shown, with the reason, and never enters a summary."""
    DISAGREE = "methods disagree"
    """Converged methods disagree by more than their combined 3 sigma: none of them is called identified."""


STATUS_IDENTIFIED = EstimateStatus.IDENTIFIED
STATUS_WEAK = EstimateStatus.WEAK
STATUS_KNOWN = EstimateStatus.KNOWN
STATUS_UNIDENTIFIABLE = EstimateStatus.UNIDENTIFIABLE
STATUS_UNDETERMINED = EstimateStatus.UNDETERMINED
STATUS_NO_STD = EstimateStatus.NO_STD
STATUS_UNRELIABLE = EstimateStatus.UNRELIABLE
STATUS_DISAGREE = EstimateStatus.DISAGREE
RELIABLE_STATUSES = frozenset({EstimateStatus.IDENTIFIED, EstimateStatus.WEAK, EstimateStatus.KNOWN})
"""Statuses whose value may enter a summary as a result (weak ones flagged)."""

DISAGREE_N_SIGMA = 3.0
"""Two converged methods whose estimates differ by more than this many combined sigmas disagree."""

WEAK_REL_STD = 0.05
"""Relative standard deviation above which an estimate is flagged weak."""
UNDETERMINED_REL_STD = 0.5
"""Relative standard deviation above which the data do not determine a quantity (no number is reported)."""

# Exponents of the two scaling symmetries (m, b, J, k) * alpha and (d, J, k) * beta per parameter.
_SCALE = {"m": (1, 0), "d": (0, 1), "Jx": (1, 1), "Jy": (1, 1), "Jz": (1, 1), "b": (1, 0), "k": (1, 1)}

# log(groups) = L @ log(params), rows GROUP_NAMES, columns PARAM_NAMES
LOG_GROUPS = np.array([
    # m  d  Jx Jy Jz b  k
    [-1, 0, 0, 0, 0, 1, 0],  # b/m
    [0, 1, -1, 0, 0, 1, 0],  # d b / Jx
    [0, 1, 0, -1, 0, 1, 0],  # d b / Jy
    [0, 0, 0, 0, -1, 0, 1],  # k / Jz
    [0, 0, -1, 0, 1, 0, 0],  # Jz / Jx
], dtype=float)


@dataclass(frozen=True)
class Estimate:
    """One estimated (or known, or undetermined) quantity.

    ``value``/``std``/``ci95`` are None when the data and anchors do not determine the quantity; ``status`` is
    one of "identified", "weak", "known", "unidentifiable", "not determined"; ``note`` says why.
    """

    name: str
    value: float | None
    std: float | None
    unit: str
    status: str
    note: str = ""
    truth: float | None = None

    @property
    def ci95(self) -> tuple[float, float] | None:
        if self.value is None or self.std is None:
            return None
        return (self.value - 1.959963984540054 * self.std, self.value + 1.959963984540054 * self.std)

    @property
    def rel_error(self) -> float | None:
        """(value - truth)/truth when both are known."""
        if self.value is None or self.truth is None or self.truth == 0:
            return None
        return (self.value - self.truth) / self.truth

    def to_dict(self) -> dict[str, Any]:
        ci = self.ci95
        return {"name": self.name, "value": self.value, "std": self.std, "ci95": None if ci is None else list(ci),
                "unit": self.unit, "status": self.status, "note": self.note, "truth": self.truth,
                "rel_error": self.rel_error}


@dataclass(frozen=True)
class Prior:
    """Validated known values, bounds and initial guesses (physical names or group names)."""

    known: Mapping[str, float] = field(default_factory=dict)
    bounds: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    initial: Mapping[str, float] = field(default_factory=dict)

    @classmethod
    def build(cls, known: Mapping[str, float] | None, bounds: Mapping[str, tuple[float, float]] | None,
              initial: Mapping[str, float] | None) -> Prior:
        known = dict(known or {})
        given = dict(bounds or {})
        bounds = {}
        for k, v in given.items():
            try:
                bounds[k] = tuple(v)
            except TypeError:
                raise ConfigError(f"bounds for {k} must be a pair (lo, hi), got {v!r}") from None
        initial = dict(initial or {})
        check_names(known, PARAM_NAMES, what="known parameter")
        check_names(bounds, PARAM_NAMES + GROUP_NAMES, what="bounded parameter")
        check_names(initial, PARAM_NAMES + GROUP_NAMES, what="initial-guess parameter")
        for k, v in known.items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"known {k}={v!r}: must be a finite number > 0 ({PARAM_UNITS[k]})")
        for k, v in known.items():
            if isinstance(v, bool):
                raise ConfigError(f"known {k}={v!r}: must be a number ({PARAM_UNITS[k]})")
        for k, b in bounds.items():
            if (len(b) != 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in b)
                    or not all(math.isfinite(x) for x in b) or not (0 <= b[0] < b[1])):
                raise ConfigError(f"bounds for {k} must be (lo, hi) with 0 <= lo < hi, finite; got {b!r}")
            if k in known and not (b[0] <= known[k] <= b[1]):
                raise ConfigError(f"known {k}={known[k]} lies outside its bounds {b}")
        for k, v in initial.items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"initial {k}={v!r}: must be a finite number > 0")
            if k in bounds and not (bounds[k][0] <= v <= bounds[k][1]):
                raise ConfigError(f"initial {k}={v} lies outside its bounds {bounds[k]}")
            if k in known and v != known[k]:
                raise ConfigError(f"initial {k}={v} contradicts known {k}={known[k]}")
        return cls(known=known, bounds=bounds, initial=initial)


def determined(known: Mapping[str, float] | set[str] | tuple[str, ...]) -> dict[str, bool]:
    """Which physical parameters the groups plus the ``known`` anchors determine.

    Motion data fix the groups, leaving two scale symmetries (m, b, J, k)*alpha and (d, J, k)*beta; a parameter
    is determined when its scale exponents lie in the span of the known parameters' exponents.
    """
    names = set(known)
    rows = np.array([_SCALE[n] for n in names], dtype=float).reshape(-1, 2)
    rank = np.linalg.matrix_rank(rows) if len(rows) else 0
    out = {}
    for p in PARAM_NAMES:
        if p in names:
            out[p] = True
            continue
        e = np.array(_SCALE[p], dtype=float)
        aug = np.vstack([rows, e]) if len(rows) else e[None, :]
        out[p] = bool(np.linalg.matrix_rank(aug) == rank)
    return out


def physical_from_groups(theta: np.ndarray, theta_cov: np.ndarray | None,
                         known: Mapping[str, float]) -> tuple[dict[str, float], dict[str, float]]:
    """Values and standard deviations of the determined physical parameters (known ones: std 0).

    Works in log space: log(groups) = L log(params); known anchors fix rows. Delta method for the std.
    """
    det = determined(known)
    theta = np.asarray(theta, dtype=float)
    if np.any(theta <= 0) or not np.all(np.isfinite(theta)):
        return {}, {}
    kn = [p for p in PARAM_NAMES if p in known]
    E = np.zeros((len(kn), 7))
    for i, p in enumerate(kn):
        E[i, PARAM_NAMES.index(p)] = 1.0
    Amat = np.vstack([LOG_GROUPS, E])
    rhs = np.concatenate([np.log(theta), np.log([known[p] for p in kn])])
    pinv = np.linalg.pinv(Amat)
    logp = pinv @ rhs
    if theta_cov is not None:
        cov_lg = np.asarray(theta_cov) / np.outer(theta, theta)
        Cfull = np.zeros((Amat.shape[0], Amat.shape[0]))
        Cfull[:5, :5] = cov_lg
        cov_lp = pinv @ Cfull @ pinv.T
    else:
        cov_lp = None
    vals, stds = {}, {}
    for i, p in enumerate(PARAM_NAMES):
        if not det[p]:
            continue
        v = float(np.exp(logp[i]))
        vals[p] = float(known[p]) if p in known else v
        if p in known:
            stds[p] = 0.0
        elif cov_lp is not None:
            stds[p] = v * math.sqrt(max(cov_lp[i, i], 0.0))
    return vals, stds


def anchor_conflicts(theta: np.ndarray, theta_cov: np.ndarray | None, known: Mapping[str, float],
                     *, rel_tol: float = 0.05, n_sigma: float = 3.0) -> list[str]:
    """Warnings for known values that over-determine a group and disagree with the data's estimate of it.

    With more anchors than the two scale symmetries need (e.g. m, d and b), some groups are fixed by the
    anchors alone; a group whose anchor value differs from the identified one by more than ``rel_tol`` and
    ``n_sigma`` standard deviations is reported.
    """
    kn = [p for p in PARAM_NAMES if p in known]
    if len(kn) < 3:
        return []
    out = []
    for i, g in enumerate(GROUP_NAMES):
        row = LOG_GROUPS[i]
        used = [PARAM_NAMES[j] for j in np.flatnonzero(row)]
        if not all(p in known for p in used):
            continue
        anchor = float(np.exp(sum(row[PARAM_NAMES.index(p)] * math.log(known[p]) for p in used)))
        rel = (theta[i] - anchor) / anchor
        sd = math.sqrt(theta_cov[i, i]) / anchor if theta_cov is not None else 0.0
        if abs(rel) > rel_tol and abs(rel) > n_sigma * sd:
            out.append(f"known {', '.join(used)} give {g} = {anchor:.5g} but the data give {theta[i]:.5g} "
                       f"({rel:+.1%}): the anchors are inconsistent with the flight; derived parameters mix them")
    return out


def _status(value: float, std: float | None) -> str:
    if std is None:
        return STATUS_NO_STD
    rel = abs(std / value) if value != 0 else math.inf
    if rel > UNDETERMINED_REL_STD:
        return STATUS_UNDETERMINED
    if rel > WEAK_REL_STD:
        return STATUS_WEAK
    return STATUS_IDENTIFIED


def _numjac(fun: Any, x: np.ndarray) -> np.ndarray:
    """Central-difference Jacobian of a cheap scalar-vector function (post-processing only, not a hot loop)."""
    x = np.asarray(x, dtype=float)
    f0 = np.atleast_1d(fun(x))
    jac = np.zeros((f0.size, x.size))
    for j in range(x.size):
        h = 1e-6 * max(abs(x[j]), 1e-8)
        e = np.zeros_like(x)
        e[j] = h
        jac[:, j] = (np.atleast_1d(fun(x + e)) - np.atleast_1d(fun(x - e))) / (2 * h)
    return jac


def derived_figures(theta: np.ndarray, theta_cov: np.ndarray | None, layout: RotorLayout,
                    gravity: float = GRAVITY) -> dict[str, tuple[float, float | None, str, str]]:
    """Physically meaningful figures that the groups alone determine: ``{name: (value, std, unit, description)}``."""
    n = layout.n_rotors
    funcs = {
        "hover_command": (lambda g: math.sqrt(gravity / (n * g[0])), "1",
                          "equal command on all rotors that holds level hover"),
        "hover_thrust": (lambda g: gravity / (n * g[0]), "1",
                         "thrust fraction u^2 at hover (the figure autopilots log: MOT_THST_HOVER, CTUN.ThH, "
                         "hover_thrust_estimate)"),
        "thrust_to_weight": (lambda g: n * g[0] / gravity, "1", "thrust at full command over weight"),
        "Jy_over_Jx": (lambda g: g[1] / g[2], "1", "pitch over roll inertia"),
        "k_over_db": (lambda g: g[3] * g[4] / g[1], "1", "yaw torque coefficient over (arm * thrust coefficient)"),
    }
    out = {}
    for name, (fn, unit, desc) in funcs.items():
        try:
            v = float(fn(theta))
        except (ValueError, ZeroDivisionError):
            continue
        std = None
        if theta_cov is not None:
            J = _numjac(lambda g: np.array([fn(g)]), theta)
            std = float(math.sqrt(max((J @ theta_cov @ J.T)[0, 0], 0.0)))
        out[name] = (v, std, unit, desc)
    return out


@dataclass(frozen=True)
class IdentificationResult:
    """What an identifier returns (one type for all methods).

    Attributes
    ----------
    method
        "lsq", "ekf", "pinn", ...
    theta, theta_cov
        Group estimates (5,) in GROUP_NAMES order and their covariance (5, 5) (None when unavailable).
    groups, params, derived
        Per-quantity :class:`Estimate` (physical params undetermined by the anchors have value None).
    states
        Reconstructed state trajectory: DataFrame with ``t`` and the 12 states (the filter's estimate for the
        EKF, the network's output for the PINN, the free-run simulation for least squares).
    diagnostics
        Method-specific: loss history, innovations, NIS, parameter trajectories, timing [s].
    status
        "converged", "not_converged" or "failed"; ``message`` explains.
    warnings
        Problems worth reading (weak excitation, slow data, saturation, ...).
    known
        The anchors used.
    states_kind
        What ``states`` is: "reconstruction" (filter estimate, network output) or "free_run" (the identified
        model simulated on the commands alone from the first state, as least squares reports).
    """

    method: str
    theta: np.ndarray
    theta_cov: np.ndarray | None
    groups: Mapping[str, Estimate]
    params: Mapping[str, Estimate]
    derived: Mapping[str, Estimate]
    states: pd.DataFrame
    diagnostics: Mapping[str, Any]
    status: str
    message: str
    warnings: tuple[str, ...] = ()
    known: Mapping[str, float] = field(default_factory=dict)
    elapsed_s: float = 0.0
    config: Mapping[str, Any] = field(default_factory=dict)
    states_kind: str = "reconstruction"
    layout: RotorLayout | None = None
    gravity: float = GRAVITY

    @property
    def converged(self) -> bool:
        return self.status == FitStatus.CONVERGED

    def with_truth(self, truth: QuadParams | None) -> IdentificationResult:
        """A copy whose estimates carry ``truth`` (the simulation's true parameters) for scoring and reports.

        Identifiers never see the truth; the pipeline attaches it after the fit so that reports can print the
        error of each estimate.
        """
        if truth is None:
            return self
        tg = truth.groups()
        true_der = derived_figures(tg, None, self.layout, self.gravity) if self.layout is not None else {}

        def attach(ests: Mapping[str, Estimate], values: Mapping[str, float]) -> dict[str, Estimate]:
            return {k: dataclasses.replace(e, truth=values.get(k)) for k, e in ests.items()}

        return dataclasses.replace(
            self,
            groups=attach(self.groups, {g: float(tg[i]) for i, g in enumerate(GROUP_NAMES)}),
            params=attach(self.params, {p: float(getattr(truth, p)) for p in PARAM_NAMES}),
            derived=attach(self.derived, {k: float(v[0]) for k, v in true_der.items()}),
        )

    def relabel(self, name: str, status: EstimateStatus, note: str) -> IdentificationResult:
        """A copy in which estimate ``name`` (group, parameter or derived figure) has ``status`` and ``note``
        prepended to its note (used by the cross-method check)."""
        def fix(ests: Mapping[str, Estimate]) -> dict[str, Estimate]:
            out = dict(ests)
            if name in out:
                e = out[name]
                out[name] = dataclasses.replace(e, status=status, note=f"{note}; {e.note}" if e.note else note)
            return out
        return dataclasses.replace(self, groups=fix(self.groups), params=fix(self.params), derived=fix(self.derived))

    def estimates(self) -> dict[str, Estimate]:
        """Groups, physical parameters and derived figures in one mapping."""
        return {**self.groups, **self.params, **self.derived}

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable summary (no arrays of states; diagnostics reduced to scalars and short lists)."""
        def _clean(v: Any) -> Any:
            if isinstance(v, np.ndarray):
                return v.tolist() if v.size <= 64 else f"array{v.shape}"
            if isinstance(v, (np.floating, np.integer)):
                v = v.item()
            if isinstance(v, float) and not math.isfinite(v):
                return None
            if isinstance(v, pd.DataFrame):
                return f"table{v.shape}"
            if isinstance(v, Mapping):
                return {str(k): _clean(x) for k, x in v.items()}
            if isinstance(v, (list, tuple)):
                return [_clean(x) for x in v] if len(v) <= 64 else f"list[{len(v)}]"
            return v
        return {
            "method": self.method, "status": self.status, "message": self.message, "states_kind": self.states_kind,
            "warnings": list(self.warnings), "known": dict(self.known), "elapsed_s": self.elapsed_s,
            "groups": {k: e.to_dict() for k, e in self.groups.items()},
            "params": {k: e.to_dict() for k, e in self.params.items()},
            "derived": {k: e.to_dict() for k, e in self.derived.items()},
            "theta_cov": None if self.theta_cov is None else np.asarray(self.theta_cov).tolist(),
            "diagnostics": _clean(dict(self.diagnostics)), "config": _clean(dict(self.config)),
        }


def make_result(
    method: str,
    flight: Flight,
    theta: np.ndarray,
    theta_cov: np.ndarray | None,
    states: pd.DataFrame | np.ndarray,
    *,
    known: Mapping[str, float],
    status: str,
    message: str,
    diagnostics: Mapping[str, Any] | None = None,
    warnings: tuple[str, ...] | list[str] = (),
    elapsed_s: float = 0.0,
    config: Mapping[str, Any] | None = None,
    param_values: Mapping[str, float] | None = None,
    param_cov: np.ndarray | None = None,
    gravity: float = GRAVITY,
    states_kind: str = "reconstruction",
) -> IdentificationResult:
    """Assemble an :class:`IdentificationResult` with the identifiability rules applied.

    Identifiers that estimate physical parameters directly (the EKF with m, d known) pass ``param_values``
    (all 7, known included) and ``param_cov`` (7, 7, zeros for known rows); the groups and their covariance are
    then derived from them and ``theta``/``theta_cov`` may be None.
    """
    try:
        status = FitStatus(status)
    except ValueError:
        raise ValueError(f"bad status {status!r}; one of {[s.value for s in FitStatus]}") from None
    warnings = list(warnings)
    # The truth of a simulation is never read here: scoring attaches it afterwards (IdentificationResult.with_truth).
    if param_values is not None:
        pv = np.array([param_values[p] for p in PARAM_NAMES], dtype=float)
        theta = groups_from_params(pv)
        if param_cov is not None:
            Jg = groups_jacobian(pv)
            theta_cov = Jg @ param_cov @ Jg.T
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (5,):
        raise ValueError(f"theta must have shape (5,), got {theta.shape}")
    if theta_cov is not None:
        theta_cov = np.asarray(theta_cov, dtype=float)
    finite = bool(np.all(np.isfinite(theta)) and np.all(theta > 0))
    if not finite and status == FitStatus.CONVERGED:
        status, message = FitStatus.FAILED, message + " (non-positive or non-finite group estimate)"

    def _std(cov: np.ndarray | None, i: int) -> float | None:
        if cov is None or not np.isfinite(cov[i, i]):
            return None
        return float(math.sqrt(max(cov[i, i], 0.0)))

    groups = {}
    for i, g in enumerate(GROUP_NAMES):
        if not finite:
            groups[g] = Estimate(g, None, None, GROUP_UNITS[g], STATUS_UNDETERMINED, "estimate failed")
            continue
        sd = _std(theta_cov, i)
        st = _status(float(theta[i]), sd)
        note = ""
        if g == "Jz_over_Jx":
            note = "enters only through the gyroscopic coupling terms: weakly identifiable"
            if sd is None:
                st = STATUS_UNDETERMINED  # weak by nature: without an uncertainty it is not reported
        if st == STATUS_UNDETERMINED:
            why = ("no uncertainty was estimated" if sd is None else
                   f"relative std {sd / abs(theta[i]):.0%} > {UNDETERMINED_REL_STD:.0%}")
            groups[g] = Estimate(g, None, None, GROUP_UNITS[g], st,
                                 (note + "; " if note else "") + f"{why}: the data do not determine it")
        else:
            groups[g] = Estimate(g, float(theta[i]), sd, GROUP_UNITS[g], st, note)

    det = determined(known)
    if param_values is not None:
        vals = {p: float(param_values[p]) for p in PARAM_NAMES if det[p]}
        stds = {p: (0.0 if p in known else (_std(param_cov, PARAM_NAMES.index(p)) if param_cov is not None else None))
                for p in vals}
    elif finite:
        vals, stds = physical_from_groups(theta, theta_cov, known)
        warnings.extend(anchor_conflicts(theta, theta_cov, known))
    else:
        vals, stds = {}, {}
    undetermined_groups = {g for g, e in groups.items() if e.value is None}
    params = {}
    for p in PARAM_NAMES:
        if p in known:
            params[p] = Estimate(p, float(known[p]), 0.0, PARAM_UNITS[p], STATUS_KNOWN, "given as known")
        elif not det[p]:
            params[p] = Estimate(p, None, None, PARAM_UNITS[p], STATUS_UNIDENTIFIABLE,
                                 "not identifiable from motion data without anchors: "
                                 + _anchor_hint(p, known))
        elif p not in vals:
            params[p] = Estimate(p, None, None, PARAM_UNITS[p], STATUS_UNDETERMINED, "estimate failed")
        else:
            sd = stds.get(p)
            st = _status(vals[p], sd)
            deps = _depends_on(p, known)
            note = ""
            if deps & undetermined_groups:
                st = STATUS_UNDETERMINED
            if p in ("Jz", "k") and "Jz" not in known:
                note = "via Jz/Jx, which hangs on the gyroscopic coupling"
            if st == STATUS_UNDETERMINED:
                params[p] = Estimate(p, None, None, PARAM_UNITS[p], st,
                                     (note + "; " if note else "") + "the data do not determine it")
            else:
                params[p] = Estimate(p, vals[p], sd, PARAM_UNITS[p], st, note)

    derived = {}
    if finite:
        for name, (v, sd, unit, desc) in derived_figures(theta, theta_cov, flight.meta.layout, gravity).items():
            st = _status(v, sd)
            if st == STATUS_UNDETERMINED:
                derived[name] = Estimate(name, None, None, unit, st, desc + "; the data do not determine it")
            else:
                derived[name] = Estimate(name, v, sd, unit, st, desc)
    if status != FitStatus.CONVERGED:
        groups, params, derived = (_mark_unreliable(d, status, message) for d in (groups, params, derived))
    for e in list(groups.values()) + list(params.values()):
        if e.status == STATUS_WEAK:
            warnings.append(f"{e.name} is weakly determined (relative std {e.std / abs(e.value):.1%})")

    if isinstance(states, np.ndarray):
        from ..model import STATE_NAMES

        states = pd.DataFrame(states, columns=list(STATE_NAMES))
        states.insert(0, "t", flight.t[: len(states)])
    return IdentificationResult(
        method=method, theta=theta, theta_cov=theta_cov, groups=groups, params=params, derived=derived,
        states=states, diagnostics=dict(diagnostics or {}), status=status, message=message,
        warnings=tuple(dict.fromkeys(warnings)), known=dict(known), elapsed_s=float(elapsed_s),
        config=dict(config or {}), states_kind=states_kind, layout=flight.meta.layout, gravity=gravity,
    )


def _mark_unreliable(ests: Mapping[str, Estimate], status: FitStatus, message: str) -> dict[str, Estimate]:
    """Relabel every estimate a non-converged fit produced as unreliable (known anchors stay known)."""
    out = {}
    why = f"the method did not converge ({status.value}: {message})" if message else \
        f"the method did not converge ({status.value})"
    for k, e in ests.items():
        if e.value is not None and e.status not in (STATUS_KNOWN, STATUS_UNIDENTIFIABLE, STATUS_UNDETERMINED):
            note = f"{why}; {e.note}" if e.note else why
            e = dataclasses.replace(e, status=STATUS_UNRELIABLE, note=note)
        out[k] = e
    return out


def _depends_on(p: str, known: Mapping[str, float]) -> set[str]:
    """Groups the derivation of physical parameter ``p`` uses (conservative)."""
    dep = {"m": {"b_over_m"}, "b": {"b_over_m"}, "d": {"b_over_m", "db_over_Jx"},
           "Jx": {"b_over_m", "db_over_Jx"}, "Jy": {"b_over_m", "db_over_Jy"},
           "Jz": {"b_over_m", "db_over_Jx", "Jz_over_Jx"},
           "k": {"b_over_m", "db_over_Jx", "Jz_over_Jx", "k_over_Jz"}}
    return dep[p]


def _anchor_hint(p: str, known: Mapping[str, float]) -> str:
    if not known:
        return "give m and d (e.g. --known m=0.65,d=0.165) to determine it"
    return f"the anchors {sorted(known)} do not fix its scale; m and d together suffice"


def theta_from_prior(prior: Prior, fallback: np.ndarray) -> np.ndarray:
    """Initial group vector: group guesses from ``prior.initial``, physical guesses converted where complete."""
    th = np.array(fallback, dtype=float)
    phys = {**{k: v for k, v in prior.initial.items() if k in PARAM_NAMES}, **prior.known}
    if all(p in phys for p in PARAM_NAMES):
        th = QuadParams.from_dict(phys).groups()
    for i, g in enumerate(GROUP_NAMES):
        if g in prior.initial:
            th[i] = prior.initial[g]
    return th


def check_flight(flight: Flight, *, min_duration: float = 1.0, channels: tuple[str, ...] | None = None) -> list[str]:
    """Common input checks; raises IdentificationError for unusable flights, returns warnings otherwise."""
    warnings = []
    if flight.meta.input_kind != "normalized":
        raise IdentificationError(
            f"flight {flight.meta.source_file or flight.meta.mission!r}: input kind {flight.meta.input_kind!r}; the "
            "identifiers model normalised commands (F = b u^2 with u in [0, 1])"
            + (f"; {flight.meta.extra['identifiability']}" if flight.meta.extra.get("identifiability") else ""))
    if flight.duration < min_duration:
        raise IdentificationError(f"flight {flight.meta.source_file or flight.meta.mission!r} lasts "
                                  f"{flight.duration:.2f} s; at least {min_duration} s is needed")
    U = flight.U
    if float(np.ptp(U, axis=0).max()) < 1e-6:
        raise IdentificationError(
            f"flight {flight.meta.source_file or flight.meta.mission!r}: commands are constant (no excitation): the "
            "torque groups cannot be identified")
    if channels is not None:
        Y, _ = flight.observations(channels)
        bad = ~np.isfinite(Y)
        if bad.any():
            c = channels[int(np.argwhere(bad)[0][1])]
            raise IdentificationError(f"flight {flight.meta.source_file or flight.meta.mission!r}: observation "
                                      f"{c!r} holds NaN; drop the gap or split the segment")
    sat = saturation_fraction(U)
    if sat > 0.01:
        warnings.append(f"motor saturation: a command sits at 0 or 1 on {sat:.1%} of the samples; the thrust model "
                        "F = b u^2 is then unobserved there (estimates lean on the unsaturated part)")
    if flight.meta.gaps:
        warnings.append(f"the flight has {len(flight.meta.gaps)} data gap(s) where values were held")
    if flight.meta.sample_rate < 20:
        warnings.append(f"sample rate {flight.meta.sample_rate:g} Hz is low for rotational dynamics; torque groups "
                        "may be poorly determined")
    return warnings


def model_for(flight: Flight, *, small_angle: bool = False) -> QuadModel:
    """The QuadModel for a flight's rotor layout."""
    return QuadModel(layout=flight.meta.layout, small_angle=small_angle)


__all__ = [
    "DISAGREE_N_SIGMA", "RELIABLE_STATUSES", "Estimate", "EstimateStatus", "FitStatus", "IdentificationResult",
    "Prior", "check_flight", "cross_check", "derived_figures", "determined", "make_result", "model_for",
    "physical_from_groups", "saturation_fraction", "theta_from_prior",
]


def cross_check(results: Mapping[str, IdentificationResult], *, n_sigma: float = DISAGREE_N_SIGMA
                ) -> tuple[dict[str, IdentificationResult], list[str]]:
    """Compare the methods that converged, group by group (and derived figure by derived figure).

    Where two converged methods' estimates of a quantity differ by more than ``n_sigma`` combined standard
    deviations, every such method's estimate is relabelled :attr:`EstimateStatus.DISAGREE` (none of them is
    called identified) and a note says by how much. Physical parameters derived from a disputed group are
    relabelled too. Returns the new results and the notes.
    """
    out = dict(results)
    notes: list[str] = []
    ok = {m: r for m, r in results.items() if r.status == FitStatus.CONVERGED}
    names = list(GROUP_NAMES) + ["hover_thrust"]
    for name in names:
        vals = {}
        for m, r in ok.items():
            e = r.estimates().get(name)
            if e is not None and e.value is not None and e.std is not None and e.status in RELIABLE_STATUSES:
                vals[m] = (e.value, e.std)
        worst = None
        ms = list(vals)
        for i in range(len(ms)):
            for j in range(i + 1, len(ms)):
                (va, sa), (vb, sb) = vals[ms[i]], vals[ms[j]]
                comb = math.hypot(sa, sb)
                k = abs(va - vb) / comb if comb > 0 else (math.inf if va != vb else 0.0)
                if k > n_sigma and (worst is None or k > worst[0]):
                    worst = (k, ms[i], ms[j], va, vb)
        if worst is None:
            continue
        k, ma, mb, va, vb = worst
        note = (f"methods disagree on {name}: {ma} {va:.5g} vs {mb} {vb:.5g} "
                f"({(vb - va) / abs(va):+.1%}, {k:.1f} combined sigma > {n_sigma:g})")
        notes.append(note)
        for m in vals:
            r = out[m].relabel(name, STATUS_DISAGREE, note)
            if name in GROUP_NAMES:
                for p in PARAM_NAMES:
                    pe = r.params.get(p)
                    if (pe is not None and pe.status in RELIABLE_STATUSES and pe.status != STATUS_KNOWN
                            and name in _depends_on(p, r.known)):
                        r = r.relabel(p, STATUS_DISAGREE, f"derived from {name}, on which the methods disagree")
            out[m] = r
    return out, notes


def saturation_fraction(U: np.ndarray, *, eps: float = 1e-6) -> float:
    """Fraction of samples (rows of the commands ``U`` (N, n_rotors) in [0, 1]) with a rotor at 0 or 1."""
    U = np.asarray(U, dtype=float)
    if U.size == 0:
        return 0.0
    return float(np.mean(np.any((U <= eps) | (U >= 1.0 - eps), axis=1)))
