"""What an identifier is given besides the flight: the prior (anchors, bounds, initial guesses), checks of the
flight every identifier runs, and the model for the flight's rotor layout."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._validate import check_number
from ..errors import ConfigError, IdentificationError
from ..flight import Flight
from ..model import GRAVITY, QuadModel
from ..params import GROUP_NAMES, PARAM_NAMES, PARAM_UNITS, QuadParams, check_names

__all__ = ["Prior", "check_flight", "model_for", "saturation_fraction", "theta_from_prior"]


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
        pairs: dict[str, Any] = {}  # (lo, hi) once checked below
        for k, pair in given.items():
            try:
                pairs[k] = tuple(pair)
            except TypeError:
                raise ConfigError(f"bounds for {k} must be a pair (lo, hi), got {pair!r}") from None
        bounds = pairs
        initial = dict(initial or {})
        check_names(known, PARAM_NAMES, what="known parameter")
        check_names(bounds, PARAM_NAMES + GROUP_NAMES, what="bounded parameter")
        check_names(initial, PARAM_NAMES + GROUP_NAMES, what="initial-guess parameter")
        for k, v in known.items():
            check_number(v, f"known {k}", lo=0.0, lo_open=True, unit=PARAM_UNITS[k])
        for k, b in bounds.items():
            if len(b) != 2:
                raise ConfigError(f"bounds for {k} must be (lo, hi) with 0 <= lo < hi, finite; got {b!r}")
            check_number(b[0], f"bounds for {k}: lo", lo=0.0)
            check_number(b[1], f"bounds for {k}: hi", lo=0.0)
            if not b[0] < b[1]:
                raise ConfigError(f"bounds for {k} must be (lo, hi) with 0 <= lo < hi, finite; got {b!r}")
            if k in known and not (b[0] <= known[k] <= b[1]):
                raise ConfigError(f"known {k}={known[k]} lies outside its bounds {b}")
        for k, v in initial.items():
            check_number(v, f"initial {k}", lo=0.0, lo_open=True)
            if k in bounds and not (bounds[k][0] <= v <= bounds[k][1]):
                raise ConfigError(f"initial {k}={v} lies outside its bounds {bounds[k]}")
            if k in known and v != known[k]:
                raise ConfigError(f"initial {k}={v} contradicts known {k}={known[k]}")
        return cls(known=known, bounds=bounds, initial=initial)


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


def model_for(flight: Flight, *, small_angle: bool = False, gravity: float = GRAVITY) -> QuadModel:
    """The QuadModel for a flight's rotor layout."""
    return QuadModel(layout=flight.meta.layout, small_angle=small_angle, gravity=gravity)


def saturation_fraction(U: np.ndarray, *, eps: float = 1e-6) -> float:
    """Fraction of samples (rows of the commands ``U`` (N, n_rotors) in [0, 1]) with a rotor at 0 or 1."""
    U = np.asarray(U, dtype=float)
    if U.size == 0:
        return 0.0
    return float(np.mean(np.any((U <= eps) | (U >= 1.0 - eps), axis=1)))
