"""The result type every identifier returns: per-quantity estimates with statuses, and how they are assembled.

:func:`make_result` turns an identifier's group (or physical-parameter) estimate and covariance into an
:class:`IdentificationResult`, applying the identifiability rules (:mod:`.identifiability`) and the statuses
(:mod:`.status`); the result carries the model it belongs to.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from .._validate import json_safe
from ..flight import Flight
from ..model import GRAVITY, QuadModel
from ..params import (
    GROUP_NAMES,
    GROUP_UNITS,
    PARAM_NAMES,
    PARAM_UNITS,
    QuadParams,
    RotorLayout,
    groups_from_params,
    groups_jacobian,
)
from .identifiability import (
    anchor_conflicts,
    anchor_hint,
    depends_on,
    derived_figures,
    determined,
    physical_from_groups,
)
from .inputs import model_for
from .status import (
    UNDETERMINED_REL_STD,
    EstimateStatus,
    FitStatus,
    StatesKind,
    estimate_status,
)

__all__ = ["Estimate", "IdentificationResult", "make_result"]


@dataclass(frozen=True)
class Estimate:
    """One estimated (or known, or undetermined) quantity.

    ``value``/``std``/``ci95`` are None when the data and anchors do not determine the quantity; ``status`` is an
    :class:`EstimateStatus` (a string given is converted; an unknown one is an error); ``note`` says why.
    """

    name: str
    value: float | None
    std: float | None
    unit: str
    status: EstimateStatus
    note: str = ""
    truth: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.status, EstimateStatus):
            try:
                object.__setattr__(self, "status", EstimateStatus(self.status))
            except ValueError:
                raise ValueError(f"Estimate {self.name}: bad status {self.status!r}; one of "
                                 f"{[s.value for s in EstimateStatus]}") from None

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
        A :class:`FitStatus`: converged, not_converged or failed; ``message`` explains.
    warnings
        Problems worth reading (weak excitation, slow data, saturation, ...).
    known
        The anchors used.
    states_kind
        A :class:`StatesKind`: what ``states`` is, a reconstruction (filter estimate, network output) or a free run
        (the identified model simulated on the commands alone from the first state, as least squares reports).
    layout, gravity
        The flight's rotor layout and the gravity the model used.
    model
        The model the groups belong to (layout, small-angle setting, gravity): predictions with ``theta`` (the
        free run, figures) use this one, never a model rebuilt from the config.
    """

    method: str
    theta: np.ndarray
    theta_cov: np.ndarray | None
    groups: Mapping[str, Estimate]
    params: Mapping[str, Estimate]
    derived: Mapping[str, Estimate]
    states: pd.DataFrame
    diagnostics: Mapping[str, Any]
    status: FitStatus
    message: str
    warnings: tuple[str, ...] = ()
    known: Mapping[str, float] = field(default_factory=dict)
    elapsed_s: float = 0.0
    config: Mapping[str, Any] = field(default_factory=dict)
    states_kind: StatesKind = StatesKind.RECONSTRUCTION
    layout: RotorLayout | None = None
    gravity: float = GRAVITY
    model: QuadModel | None = None

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "status", FitStatus(self.status))
            object.__setattr__(self, "states_kind", StatesKind(self.states_kind))
        except ValueError as e:
            raise ValueError(f"IdentificationResult of {self.method}: {e}") from None
        if self.model is None and self.layout is not None:
            object.__setattr__(self, "model", QuadModel(layout=self.layout, gravity=self.gravity,
                                                        small_angle=bool(self.config.get("small_angle", False))))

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
        return {
            "method": self.method, "status": self.status.value, "message": self.message,
            "states_kind": self.states_kind.value,
            "warnings": list(self.warnings), "known": dict(self.known), "elapsed_s": self.elapsed_s,
            "groups": {k: e.to_dict() for k, e in self.groups.items()},
            "params": {k: e.to_dict() for k, e in self.params.items()},
            "derived": {k: e.to_dict() for k, e in self.derived.items()},
            "theta_cov": None if self.theta_cov is None else np.asarray(self.theta_cov).tolist(),
            "diagnostics": json_safe(dict(self.diagnostics), max_items=64),
            "config": json_safe(dict(self.config), max_items=64),
            "model": None if self.model is None else {"layout": self.model.layout.name,
                                                      "small_angle": self.model.small_angle,
                                                      "gravity": self.model.gravity},
        }


def make_result(
    method: str,
    flight: Flight,
    theta: np.ndarray | None,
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
    states_kind: StatesKind | str = StatesKind.RECONSTRUCTION,
    model: QuadModel | None = None,
) -> IdentificationResult:
    """Assemble an :class:`IdentificationResult` with the identifiability rules applied.

    ``model`` is the model the identifier fitted (its layout must be the flight's); None builds it from the flight's
    layout, ``gravity`` and ``config["small_angle"]`` (False when absent). Identifiers should pass their own.

    Identifiers that estimate physical parameters directly (the EKF with m, d known) pass ``param_values``
    (all 7, known included) and ``param_cov`` (7, 7, zeros for known rows); the groups and their covariance are
    then derived from them and ``theta``/``theta_cov`` may be None.
    """
    try:
        status = FitStatus(status)
    except ValueError:
        raise ValueError(f"bad status {status!r}; one of {[s.value for s in FitStatus]}") from None
    if model is None:
        model = model_for(flight, small_angle=bool((config or {}).get("small_angle", False)), gravity=gravity)
    elif model.layout != flight.meta.layout:
        raise ValueError(f"make_result: the model's layout {model.layout.name} is not the flight's "
                         f"({flight.meta.layout.name})")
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
            groups[g] = Estimate(g, None, None, GROUP_UNITS[g], EstimateStatus.UNDETERMINED, "estimate failed")
            continue
        sd = _std(theta_cov, i)
        st = estimate_status(float(theta[i]), sd)
        note = ""
        if g == "Jz_over_Jx":
            note = "enters only through the gyroscopic coupling terms: weakly identifiable"
            if sd is None:
                st = EstimateStatus.UNDETERMINED  # weak by nature: without an uncertainty it is not reported
        if st == EstimateStatus.UNDETERMINED:
            why = ("no uncertainty was estimated" if sd is None else
                   f"relative std {sd / abs(theta[i]):.0%} > {UNDETERMINED_REL_STD:.0%}")
            groups[g] = Estimate(g, None, None, GROUP_UNITS[g], st,
                                 (note + "; " if note else "") + f"{why}: the data do not determine it")
        else:
            groups[g] = Estimate(g, float(theta[i]), sd, GROUP_UNITS[g], st, note)

    det = determined(known)
    if param_values is not None:
        vals = {p: float(param_values[p]) for p in PARAM_NAMES if det[p]}
        stds: dict[str, float | None] = {
            p: (0.0 if p in known else (_std(param_cov, PARAM_NAMES.index(p)) if param_cov is not None else None))
            for p in vals}
    elif finite:
        vals, phys_stds = physical_from_groups(theta, theta_cov, known)
        stds = dict(phys_stds)
        warnings.extend(anchor_conflicts(theta, theta_cov, known))
    else:
        vals, stds = {}, {}
    undetermined_groups = {g for g, e in groups.items() if e.value is None}
    params = {}
    for p in PARAM_NAMES:
        if p in known:
            params[p] = Estimate(p, float(known[p]), 0.0, PARAM_UNITS[p], EstimateStatus.KNOWN, "given as known")
        elif not det[p]:
            params[p] = Estimate(p, None, None, PARAM_UNITS[p], EstimateStatus.UNIDENTIFIABLE,
                                 "not identifiable from motion data without anchors: "
                                 + anchor_hint(p, known))
        elif p not in vals:
            params[p] = Estimate(p, None, None, PARAM_UNITS[p], EstimateStatus.UNDETERMINED, "estimate failed")
        else:
            sd = stds.get(p)
            st = estimate_status(vals[p], sd)
            deps = depends_on(p, known)
            note = ""
            if deps & undetermined_groups:
                st = EstimateStatus.UNDETERMINED
            if p in ("Jz", "k") and "Jz" not in known:
                note = "via Jz/Jx, which hangs on the gyroscopic coupling"
            if st == EstimateStatus.UNDETERMINED:
                params[p] = Estimate(p, None, None, PARAM_UNITS[p], st,
                                     (note + "; " if note else "") + "the data do not determine it")
            else:
                params[p] = Estimate(p, vals[p], sd, PARAM_UNITS[p], st, note)

    derived = {}
    if finite:
        for name, (v, sd, unit, desc) in derived_figures(theta, theta_cov, flight.meta.layout, gravity).items():
            st = estimate_status(v, sd)
            if st == EstimateStatus.UNDETERMINED:
                derived[name] = Estimate(name, None, None, unit, st, desc + "; the data do not determine it")
            else:
                derived[name] = Estimate(name, v, sd, unit, st, desc)
    if status != FitStatus.CONVERGED:
        groups, params, derived = (_mark_unreliable(d, status, message) for d in (groups, params, derived))
    for e in list(groups.values()) + list(params.values()):
        if e.status == EstimateStatus.WEAK and e.std is not None and e.value is not None:
            warnings.append(f"{e.name} is weakly determined (relative std {e.std / abs(e.value):.1%})")

    if isinstance(states, np.ndarray):
        from ..model import STATE_NAMES

        states = pd.DataFrame(states, columns=list(STATE_NAMES))
        states.insert(0, "t", flight.t[: len(states)])
    return IdentificationResult(
        method=method, theta=theta, theta_cov=theta_cov, groups=groups, params=params, derived=derived,
        states=states, diagnostics=dict(diagnostics or {}), status=status, message=message,
        warnings=tuple(dict.fromkeys(warnings)), known=dict(known), elapsed_s=float(elapsed_s),
        config=dict(config or {}), states_kind=StatesKind(states_kind), layout=flight.meta.layout,
        gravity=model.gravity, model=model,
    )


def _mark_unreliable(ests: Mapping[str, Estimate], status: FitStatus, message: str) -> dict[str, Estimate]:
    """Relabel every estimate a non-converged fit produced as unreliable (known anchors stay known)."""
    out = {}
    why = f"the method did not converge ({status.value}: {message})" if message else \
        f"the method did not converge ({status.value})"
    for k, e in ests.items():
        if e.value is not None and e.status not in (EstimateStatus.KNOWN, EstimateStatus.UNIDENTIFIABLE,
                                                    EstimateStatus.UNDETERMINED):
            note = f"{why}; {e.note}" if e.note else why
            e = dataclasses.replace(e, status=EstimateStatus.UNRELIABLE, note=note)
        out[k] = e
    return out
