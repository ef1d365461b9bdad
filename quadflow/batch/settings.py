"""What a batch does to every mission (:class:`BatchSettings`) and the fingerprint that decides resuming."""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, is_dataclass
from typing import Any

from .._validate import check_number
from ..errors import ConfigError

__all__ = ["BatchSettings"]


def _plain(v: Any) -> Any:
    """A JSON-able, order-stable form of a setting (dataclass configs as their fields)."""
    if is_dataclass(v) and not isinstance(v, type):
        return {"__type__": type(v).__name__, **{k: _plain(x) for k, x in asdict(v).items()}}
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in sorted(v.items(), key=lambda kv: str(kv[0]))}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, float):
        return float(repr(v)) if math.isfinite(v) else repr(v)
    if v is None or isinstance(v, (str, int, bool)):
        return v
    return repr(v)


@dataclass(frozen=True)
class BatchSettings:
    """What is done to every mission; its :meth:`fingerprint` decides whether a done mission is redone.

    Attributes
    ----------
    methods
        Identification methods, a subset of :data:`quadflow.identify.METHODS`, in report order.
    known
        Known physical parameters (anchors) given to every method, e.g. ``{"m": 0.65}`` [SI units].
    configs
        Method name -> its config object (e.g. :class:`quadflow.identify.pinn.PINNConfig`).
    convention
        Index convention, "integral" or "paper".
    holdout
        Fraction of each mission, at its end, held out for the free-run prediction, in [0, 0.5].
    horizon_s
        Length of the re-initialised free-run windows [s].
    figures
        Draw the figures of each mission report.
    read_options
        Keyword arguments for the log reader (:func:`quadflow.sources.logs.read_log`), e.g. ``{"rate": 50.0}``.
    """

    methods: tuple[str, ...] = ("lsq", "ekf", "pinn")
    known: Mapping[str, float] = field(default_factory=dict)
    configs: Mapping[str, Any] = field(default_factory=dict)
    convention: str = "integral"
    holdout: float = 0.2
    horizon_s: float = 1.0
    figures: bool = True
    read_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from ..identify import METHODS
        from ..identify.base import Prior
        from ..metrics import CONVENTIONS

        methods = (self.methods,) if isinstance(self.methods, str) else tuple(self.methods)
        object.__setattr__(self, "methods", methods)
        bad = [m for m in methods if m not in METHODS]
        if bad or not methods or len(set(methods)) != len(methods):
            raise ConfigError(f"methods must be distinct names among {list(METHODS)}, got {list(methods)}")
        object.__setattr__(self, "known", dict(Prior.build(dict(self.known or {}), None, None).known))
        configs = dict(self.configs or {})
        unknown = [k for k in configs if k not in METHODS]
        if unknown:
            raise ConfigError(f"configs for unknown method(s) {unknown}; choose from {list(METHODS)}")
        object.__setattr__(self, "configs", configs)
        if self.convention not in CONVENTIONS:
            raise ConfigError(f"convention must be one of {sorted(CONVENTIONS)}, got {self.convention!r}")
        check_number(self.holdout, "holdout", lo=0.0, hi=0.5)
        check_number(self.horizon_s, "horizon_s", lo=0.0, lo_open=True, unit="s")
        if not isinstance(self.figures, bool):
            raise ConfigError(f"figures must be True or False, got {self.figures!r}")
        ro = dict(self.read_options or {})
        allowed = {"rate", "min_segment", "layout", "thrust_curve", "gap_factor", "idle_margin"}
        if set(ro) - allowed:
            raise ConfigError(f"unknown reader option(s) {sorted(set(ro) - allowed)}; choose from {sorted(allowed)}")
        object.__setattr__(self, "read_options", ro)

    def describe(self) -> dict[str, Any]:
        """The settings as a JSON-able dict (what the fingerprint hashes, plus quadflow's version)."""
        from .. import __version__

        return {"quadflow": __version__, "methods": list(self.methods), "known": _plain(self.known),
                "configs": _plain(self.configs), "convention": self.convention, "holdout": float(self.holdout),
                "horizon_s": float(self.horizon_s), "figures": bool(self.figures),
                "read_options": _plain(self.read_options)}

    def fingerprint(self) -> str:
        """SHA-256 (hex, 16 characters) of :meth:`describe`: equal settings give equal fingerprints."""
        text = json.dumps(self.describe(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]
