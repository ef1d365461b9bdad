"""What a PINN fit reports besides its estimates (one job: the typed diagnostics record).

:class:`PINNDiagnostics` is a frozen dataclass, one typed field per item, and a read-only mapping of all its
items (``diag["theta_pinn"]``, ``diag.get("holdout_mse")``, ``"history" in diag``, ``dict(diag)``), so code that
read the earlier untyped dict keeps working; :meth:`PINNDiagnostics.to_dict` gives that dict. Every item is
present in every fit (``holdout_mse`` is None without a hold-out, ``output_error`` empty without the refinement).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

HISTORY_COLUMNS: tuple[str, ...] = ("iteration", "total", "data", "physics", "continuity", "gamma")
"""Columns of each stage's loss history rows."""


@dataclass(frozen=True, eq=False)
class PINNDiagnostics(Mapping[str, Any]):
    """Diagnostics of one PINN fit (also a read-only mapping of its items; see the module docstring).

    Attributes
    ----------
    history, history_columns
        Loss history per stage (``{"fit": array (rows, 6), "ramp": ..., ...}``), rows ``history_columns``
        (:data:`HISTORY_COLUMNS`).
    final_losses
        The loss terms at gamma after training (``{"data", "physics", "continuity", "total"[, "pseudo"]}``).
    timing_s
        Seconds per stage ("fit", "ramp", "adam", "lbfgs", "refit", "output_error") and "total".
    device, torch_threads
        The torch device and the CPU thread count in effect during training.
    n_windows, window_samples
        Number of time windows and sample intervals per window.
    channels, sigma, sigma_stated, sigma_train
        The fitted channels; their noise sigma (stated, estimated from the data where unknown), as stated by the
        flight (0: unknown) and as used in the network stages (floored at ``sigma_floor`` of the spread).
    residual_sigma, data_residual_over_sigma, physics_drift_per_window
        Post-hoc checks of the networks' reconstruction: RMS data residual per channel, its ratio to the
        training sigma, the drift implied by the one-step physics residual over a window.
    theta_init, init_source, theta_pinn, trained
        The initial guess of the groups and where it came from; the networks' own estimate of the groups; the
        names of the trained physical quantities.
    lbfgs
        The messages of the L-BFGS stages.
    holdout_mse
        Sigma-normalised MSE at the held-out samples (None without a hold-out).
    output_error
        The refinement (:class:`~.polish.OutputErrorFit` as a dict: "theta", "converged", "message",
        "iterations", "history", "segments", "segment_s", "sigma", "autocorr_factor", "last_step",
        "step_over_std", "junction_gap_rms", "input_quantum", "residual_over_stated_sigma", "std_parts",
        "applied"); empty when it did not run.
    covariance_method
        How ``theta_cov`` was obtained, in words.
    """

    history: dict[str, np.ndarray]
    final_losses: dict[str, float]
    timing_s: dict[str, float]
    device: str
    torch_threads: int
    n_windows: int
    window_samples: int
    channels: list[str]
    sigma: list[float]
    sigma_stated: list[float]
    sigma_train: list[float]
    residual_sigma: list[float]
    data_residual_over_sigma: list[float]
    physics_drift_per_window: list[float]
    theta_init: list[float]
    theta_pinn: list[float]
    init_source: str
    lbfgs: str
    holdout_mse: float | None
    trained: list[str]
    output_error: dict[str, Any]
    covariance_method: str
    history_columns: list[str] = None  # type: ignore[assignment]  # set in __post_init__

    def __post_init__(self) -> None:
        if self.history_columns is None:
            object.__setattr__(self, "history_columns", list(HISTORY_COLUMNS))

    def __getitem__(self, key: str) -> Any:
        if key not in _NAME_SET:
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(_NAMES)

    def __len__(self) -> int:
        return len(_NAMES)

    def to_dict(self) -> dict[str, Any]:
        """All items as a plain dict (the values themselves, not copies)."""
        return {k: getattr(self, k) for k in _NAMES}


_NAMES: tuple[str, ...] = tuple(f.name for f in fields(PINNDiagnostics))
_NAME_SET = frozenset(_NAMES)

__all__ = ["HISTORY_COLUMNS", "PINNDiagnostics"]
