"""What an EKF fit reports besides its estimates (one job: the typed diagnostics record).

:class:`EKFDiagnostics` is a frozen dataclass, one typed field per item, and a read-only mapping of the items
that are present (``diag["nis_mean"]``, ``diag.get("hover_check")``, ``"whiteness" in diag``, ``dict(diag)``),
so code that read the earlier untyped dict keeps working; :meth:`EKFDiagnostics.to_dict` gives that dict. An
item is *absent* (not a key) when its field is None: the items of a converged fit are absent from a failed one
(which has ``failed_step`` and ``last_values`` instead), and the log-only items (``whiteness``,
``lsq_cross_check``, ``hover_check``) are absent for a simulation.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import pandas as pd


@dataclass(frozen=True, eq=False)
class EKFDiagnostics(Mapping[str, Any]):
    """Diagnostics of one EKF fit (also a read-only mapping of the items present; see the module docstring).

    Attributes
    ----------
    backend
        "numba" or "numpy": which loop ran.
    estimated, estimated_kind
        Names of the estimated quantities and "physical" (anchored) or "groups".
    initial_source, initial_values
        Where the initial parameter guess came from ("lsq", "nominal", "initial", ...) and its values.
    channels, meas_sigma, meas_floored
        Observed channels, the R used (sigma per channel) and the channels whose log estimate was raised to a floor.
    discretization, filter_s, n_steps, steps_per_s
        The transition ("rk4" / "euler"), seconds in the final filter run, updates and their rate.
    known_source, flight_kind
        Where the anchors came from; "log" (noise estimated) or "simulation".
    process_noise, process_noise_std_per_step
        How Q was chosen (mode, factors, densities, command term, search statistics); sqrt of its diagonal per state.
    param_history
        ``{name: DataFrame(t, value, std)}`` of the filtered estimates.
    innovations
        DataFrame ``t`` + channels (rows 1..N-1).
    nis, nis_mean, nis_channels, nis_mean_joint, nis_bounds, nis_consistent
        NIS per update (N-1,), its mean over the tested channels (``nis_channels`` of them), over all channels,
        the acceptance region and the verdict.
    innovation_stats, whiteness_ok
        Per channel mean normalised square and lag-1 autocorrelation with their tolerances; whether white.
    log_likelihood
        Of the final filter run.
    checks
        Per estimated quantity: relative std, drift, and which parameter checks passed.
    smoothed
        Whether the reported states are RTS-smoothed.
    param_log_cov
        The reported covariance of the log-parameters (after the inflations).
    sigma_inflation
        The factors applied to that covariance (``nis``, and ``whiteness`` for logs).
    whiteness, lsq_cross_check, hover_check
        Logs: AR(1) factors; comparison with least squares; hover thrust against the autopilot's references.
    failed_step, last_values
        A failed (diverged) run: the step where it failed and the last finite estimates.
    """

    backend: str
    estimated: list[str]
    estimated_kind: str
    initial_source: str
    initial_values: dict[str, float]
    channels: list[str]
    meas_sigma: dict[str, float]
    discretization: str
    filter_s: float
    n_steps: int
    steps_per_s: float
    known_source: str
    flight_kind: str
    process_noise: dict[str, Any]
    meas_floored: list[str]
    process_noise_std_per_step: dict[str, float]
    param_history: dict[str, pd.DataFrame] | None = None
    innovations: pd.DataFrame | None = None
    nis: np.ndarray | None = None
    nis_mean: float | None = None
    nis_channels: int | None = None
    nis_mean_joint: float | None = None
    nis_bounds: tuple[float, float] | None = None
    nis_consistent: bool | None = None
    innovation_stats: dict[str, Any] | None = None
    whiteness_ok: bool | None = None
    log_likelihood: float | None = None
    checks: dict[str, dict[str, Any]] | None = None
    smoothed: bool | None = None
    param_log_cov: np.ndarray | None = None
    sigma_inflation: dict[str, Any] | None = None
    whiteness: dict[str, Any] | None = None
    lsq_cross_check: dict[str, Any] | None = None
    hover_check: dict[str, Any] | None = None
    failed_step: int | None = None
    last_values: dict[str, float] | None = None

    def __getitem__(self, key: str) -> Any:
        v = getattr(self, key) if key in _NAME_SET else None
        if v is None:
            raise KeyError(key)
        return v

    def __iter__(self) -> Iterator[str]:
        return (k for k in _NAMES if getattr(self, k) is not None)

    def __len__(self) -> int:
        return sum(1 for _ in self)

    def to_dict(self) -> dict[str, Any]:
        """The items present as a plain dict (the values themselves, not copies)."""
        return {k: getattr(self, k) for k in self}


_NAMES: tuple[str, ...] = tuple(f.name for f in fields(EKFDiagnostics))
_NAME_SET = frozenset(_NAMES)

__all__ = ["EKFDiagnostics"]
