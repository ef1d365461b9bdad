"""The paper's random search over PINN hyper-parameters (one job: draw configurations, fit, rank by hold-out).

Section 4.1 of the paper: :func:`random_search` draws the fields of a search space (:data:`DEFAULT_SPACE`), fits
each with part of the samples held out and ranks the trials by the held-out misfit; the truth is never used.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ...errors import ConfigError, IdentificationError
from ...flight import Flight
from ...params import check_names
from ..base import IdentificationResult
from .config import PINNConfig
from .fit import fit

DEFAULT_SPACE: dict[str, Any] = {
    "window": [0.5, 0.75, 1.0],
    "hidden": [16, 32, 48],
    "layers": [2, 3],
    "lr": ("log", 1.0e-3, 1.0e-2),
    "physics_weight": ("log", 1.0e3, 1.0e5),
    "gamma": [0.5, 1.0],
}
"""Default random-search space: a list is a set of choices, ``("log", lo, hi)`` log-uniform, ``("uniform", lo,
hi)`` uniform, ``("int", lo, hi)`` integers in [lo, hi]."""


@dataclass(frozen=True)
class RandomSearchResult:
    """Trials of :func:`random_search`: ``trials`` rows ``{"config": {...changed fields}, "score": float,
    "status": str, "elapsed_s": float}``; ``best`` the refitted (or best trial's) result and its config."""

    best_config: PINNConfig
    best: IdentificationResult
    trials: tuple[dict[str, Any], ...] = field(default_factory=tuple)


def _sample(spec: Any, rng: np.random.Generator, name: str) -> Any:
    if isinstance(spec, (list, tuple)) and spec and spec[0] in ("log", "uniform", "int") and len(spec) == 3:
        kind, lo, hi = spec
        if kind == "log":
            return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
        if kind == "uniform":
            return float(rng.uniform(lo, hi))
        return int(rng.integers(int(lo), int(hi) + 1))
    if isinstance(spec, (list, tuple)) and len(spec) > 0:
        v = spec[int(rng.integers(len(spec)))]
        return v.item() if isinstance(v, np.generic) else v
    raise ConfigError(f"random_search space[{name!r}]: need a non-empty list of choices or ('log'|'uniform'|'int', "
                      f"lo, hi), got {spec!r}")


def random_search(flight: Flight, n_trials: int, space: Mapping[str, Any] | None = None, seed: int = 0, *,
                  known: Mapping[str, float] | None = None, initial: Mapping[str, float] | None = None,
                  bounds: Mapping[str, tuple[float, float]] | None = None, base: PINNConfig | None = None,
                  holdout: float = 0.1, refit: bool = True) -> RandomSearchResult:
    """The paper's random search over hyper-parameters (Section 4.1).

    Each trial draws the fields of ``space`` (default :data:`DEFAULT_SPACE`) with ``numpy.random.default_rng(seed)``
    (trial ``i`` also uses network seed ``seed + i``), fits with ``holdout`` of the samples left out of the data
    term, and is scored by the sigma-normalised MSE at the held-out samples (lower is better; a trial that is not
    converged is ranked after every converged one). The best configuration is refitted on all the data when
    ``refit`` is True. The truth is never used.
    """
    if isinstance(n_trials, bool) or not isinstance(n_trials, int) or n_trials < 1:
        raise ConfigError(f"random_search n_trials must be an integer >= 1, got {n_trials!r}")
    space = dict(DEFAULT_SPACE if space is None else space)
    base = base or PINNConfig()
    check_names(space.keys(), PINNConfig.setting_names(), what="random-search space field")
    rng = np.random.default_rng(seed)
    trials: list[dict[str, Any]] = []
    best_key, best_cfg, best_res = None, None, None
    for i in range(n_trials):
        changes = {k: _sample(v, rng, k) for k, v in space.items()}
        cfg = base.with_(**changes, holdout=holdout, seed=int(seed) + i)
        res = fit(flight, known=known, bounds=bounds, initial=initial, config=cfg)
        score = res.diagnostics.get("holdout_mse")
        score = float("inf") if score is None or not math.isfinite(score) else float(score)
        trials.append({"config": changes, "score": score, "status": res.status, "elapsed_s": res.elapsed_s,
                       "theta": res.theta.tolist()})
        key = (0 if res.converged else 1, score)
        if best_key is None or key < best_key:
            best_key, best_cfg, best_res = key, cfg, res
    if best_cfg is None or best_res is None:  # unreachable: n_trials >= 1 was checked
        raise IdentificationError("random_search ran no trial")
    final_cfg = best_cfg.with_(holdout=0.0)
    if refit:
        best_res = fit(flight, known=known, bounds=bounds, initial=initial, config=final_cfg)
    return RandomSearchResult(best_config=final_cfg, best=best_res, trials=tuple(trials))


__all__ = ["DEFAULT_SPACE", "RandomSearchResult", "random_search"]
