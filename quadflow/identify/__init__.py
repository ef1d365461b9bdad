"""Identifiers: least squares (equation error), EKF (paper §3.1) and PINN (paper §3.2), one interface.

``fit(flight, method, known=..., bounds=..., initial=..., config=...)`` dispatches to the method's module; each
returns an :class:`~quadflow.identify.base.IdentificationResult`.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from ..errors import ConfigError
from ..flight import Flight
from .base import Estimate, IdentificationResult, Prior, determined

METHODS: tuple[str, ...] = ("lsq", "ekf", "pinn", "rotation")


def fit(
    flight: Flight,
    method: str,
    *,
    known: Mapping[str, float] | None = None,
    bounds: Mapping[str, tuple[float, float]] | None = None,
    initial: Mapping[str, float] | None = None,
    config: Any = None,
) -> IdentificationResult:
    """Identify ``flight`` with ``method`` (one of :data:`METHODS`)."""
    if method not in METHODS:
        raise ConfigError(f"unknown identification method {method!r}; choose from {list(METHODS)}")
    mod = importlib.import_module(f".{method}", __name__)
    return mod.fit(flight, known=known, bounds=bounds, initial=initial, config=config)


__all__ = ["METHODS", "Estimate", "IdentificationResult", "Prior", "determined", "fit"]
