"""Settings of the PINN identifier (one job: what can be configured, grouped and validated).

:class:`PINNConfig` holds seven small immutable sub-configs, one per concern:

- :class:`NetworkConfig` (``cfg.network``): windows, architecture, residual form, scaling;
- :class:`WeightsConfig` (``cfg.weights``): gamma and the other loss weights, hold-out, the training noise floor;
- :class:`PhysicsConfig` (``cfg.physics``): what physical quantities are trained, the initial guess, the model;
- :class:`StagesConfig` (``cfg.stages``): the training stages, their budgets and optimisers, the seed;
- :class:`RuntimeConfig` (``cfg.runtime``): device, dtype, torch CPU threads;
- :class:`PolishConfig` (``cfg.polish``): the output-error Gauss-Newton refinement;
- :class:`UncertaintyConfig` (``cfg.uncertainty``): the covariance.

Every field name is unique across the sub-configs, so the flat keyword form of the earlier single class keeps
working: ``PINNConfig(window=0.5, lbfgs_iters=100)`` routes each keyword to its sub-config; reading ``cfg.window``
reads ``cfg.network.window``; :meth:`PINNConfig.with_` and ``dataclasses.replace`` take flat keywords;
:meth:`PINNConfig.to_dict` is flat (the keys and order of the earlier class: results and reports are unchanged).
Each sub-config validates its fields with the configs' one validator (:func:`quadflow._validate.check_fields`);
errors name the flat field (``PINNConfig.gamma must be a finite number within [0, 1], got 1.5 (eq. 17; ...)``).

The meaning of each field is documented on :class:`PINNConfig`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, ClassVar

from ..._validate import Validated, assemble_groups, check_fields, flat_setting
from ...params import check_names

RESIDUALS = ("integrated", "pointwise", "second_order")
PARAMETERISATIONS = ("groups", "physical")
INITS = ("lsq", "nominal")
DEVICES = ("auto", "cpu", "cuda")
DTYPES = ("float64", "float32")


_GT0: dict[str, Any] = {"lo": 0.0, "lo_open": True}
_GE0: dict[str, Any] = {"lo": 0.0}


class _Validated(Validated):
    OWNER: ClassVar[str] = "PINNConfig"  # errors name the flat field: PINNConfig.gamma


@dataclass(frozen=True)
class NetworkConfig(_Validated):
    """Windows, architecture, residual form and scaling (fields documented on :class:`PINNConfig`)."""

    window: float | None = 0.25
    hidden: int = 16
    layers: int = 2
    first_scale: float = 2.0
    residual: str = "integrated"
    n_collocation: int | None = None
    scale: bool = True
    output_scale: str = "record"

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        "window": ("num?", _GT0, "seconds, or None for one network over the record"),
        "hidden": ("int", 1), "layers": ("int", 1), "first_scale": ("num", _GT0),
        "residual": ("choice", RESIDUALS), "n_collocation": ("int?", 1), "scale": ("bool",),
        "output_scale": ("choice", ("record", "window")),
    }


@dataclass(frozen=True)
class WeightsConfig(_Validated):
    """Loss weights, hold-out and the training noise floor (fields documented on :class:`PINNConfig`)."""

    gamma: float = 1.0
    physics_weight: float = 1.0e4
    continuity: float = 1.0
    holdout: float = 0.0
    sigma_floor: float = 0.01

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        "gamma": ("num", {"lo": 0.0, "hi": 1.0}, "eq. 17; scale the physics term with physics_weight instead"),
        "physics_weight": ("num", _GT0), "continuity": ("num", _GE0),
        "holdout": ("num", {"lo": 0.0, "hi": 0.5, "hi_open": True}),
        "sigma_floor": ("num", {"lo": 0.0, "hi": 1.0, "hi_open": True}, "a fraction of each channel's spread"),
    }


@dataclass(frozen=True)
class PhysicsConfig(_Validated):
    """The trained physical quantities, their initial guess and the model options (see :class:`PINNConfig`)."""

    parameterisation: str = "groups"
    init: str = "lsq"
    small_angle: bool = False
    rk4_substeps: int = 1

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        "parameterisation": ("choice", PARAMETERISATIONS), "init": ("choice", INITS), "small_angle": ("bool",),
        "rk4_substeps": ("int", 1),
    }


@dataclass(frozen=True)
class StagesConfig(_Validated):
    """The training stages, their budgets and optimisers, the seed (fields documented on :class:`PINNConfig`)."""

    pretrain_iters: int = 300
    ramp_optimizer: str = "lbfgs"
    ramp_levels: int = 4
    ramp_iters: int = 150
    theta_iters: int = 20
    ramp_start: float = 1.0e-4
    adam_iters: int = 0
    lbfgs_iters: int = 500
    refit_iters: int = 150
    refit_levels: int = 2
    refit_factor: float = 100.0
    refit_theta: bool = True
    lr: float = 3.0e-3
    lr_params: float = 3.0e-3
    seed: int = 0
    time_limit_s: float | None = None

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        **{n: ("int", 0) for n in ("pretrain_iters", "ramp_iters", "theta_iters", "adam_iters", "lbfgs_iters",
                                   "refit_iters", "seed")},
        "ramp_optimizer": ("choice", ("lbfgs", "adam")), "ramp_levels": ("int", 1), "refit_levels": ("int", 1),
        "ramp_start": ("num", {"lo": 0.0, "hi": 1.0, "lo_open": True}),
        "refit_factor": ("num", {"lo": 1.0}, "the refit stiffens the physics, never relaxes it"),
        "refit_theta": ("bool",), "lr": ("num", _GT0), "lr_params": ("num", _GT0),
        "time_limit_s": ("num?", _GT0, "seconds, or None"),
    }


@dataclass(frozen=True)
class RuntimeConfig(_Validated):
    """Device, dtype and torch CPU threads (fields documented on :class:`PINNConfig`)."""

    device: str = "auto"
    dtype: str = "float64"
    num_threads: int | None = 1

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        "device": ("choice", DEVICES), "dtype": ("choice", DTYPES), "num_threads": ("int?", 1),
    }


@dataclass(frozen=True)
class PolishConfig(_Validated):
    """The output-error Gauss-Newton refinement (fields documented on :class:`PINNConfig`)."""

    polish_iters: int = 12
    cov_segment: float | None = 3.0

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        "polish_iters": ("int", 0), "cov_segment": ("num?", _GT0, "seconds, or None (the whole record)"),
    }


@dataclass(frozen=True)
class UncertaintyConfig(_Validated):
    """The covariance of the groups (fields documented on :class:`PINNConfig`)."""

    covariance: bool = True
    cov_block: float = 0.5
    input_quantum: float | None = None

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        "covariance": ("bool",), "cov_block": ("num", _GT0, "seconds"),
        "input_quantum": ("num?", _GE0, "or None: detected from the commands"),
    }


_GROUPS: dict[str, type] = {
    "network": NetworkConfig, "weights": WeightsConfig, "physics": PhysicsConfig, "stages": StagesConfig,
    "runtime": RuntimeConfig, "polish": PolishConfig, "uncertainty": UncertaintyConfig,
}
_ROUTE: dict[str, str] = {f.name: g for g, cls in _GROUPS.items() for f in fields(cls)}
FLAT_NAMES: tuple[str, ...] = (
    "window", "hidden", "layers", "first_scale", "residual", "n_collocation", "continuity", "scale", "output_scale",
    "gamma", "physics_weight", "holdout", "parameterisation", "init", "pretrain_iters", "ramp_optimizer",
    "ramp_levels", "ramp_iters", "theta_iters", "ramp_start", "adam_iters", "lbfgs_iters", "refit_iters",
    "refit_levels", "refit_factor", "refit_theta", "lr", "lr_params", "seed", "time_limit_s", "device", "dtype",
    "num_threads", "small_angle", "rk4_substeps", "covariance", "cov_segment", "sigma_floor", "polish_iters",
    "cov_block", "input_quantum",
)
"""Every setting's flat name, in the order of the earlier single class (that of :meth:`PINNConfig.to_dict`)."""
assert sorted(FLAT_NAMES) == sorted(_ROUTE), "FLAT_NAMES and the sub-configs disagree"


@dataclass(frozen=True, init=False)
class PINNConfig:
    """Settings of the PINN identifier (frozen; unknown names are errors).

    Construct with flat keywords (``PINNConfig(window=0.5)``), with sub-configs
    (``PINNConfig(network=NetworkConfig(window=0.5))``), or both (flat keywords then override the sub-configs'
    fields). Read either way: ``cfg.window`` is ``cfg.network.window``.

    Architecture (``network``)
        ``window`` [s] length of one time window (None: one network over the whole record); ``hidden`` neurons
        per hidden layer; ``layers`` hidden layers (tanh); ``residual``: "integrated" (first order over each
        sample interval, 12 outputs; default), "pointwise" (first order at collocation points, 12 outputs) or
        "second_order" (the paper's: 6 outputs, accelerations at collocation points); ``n_collocation``
        collocation points in all for the pointwise residuals (None: one per data sample); ``scale``: scale time
        and outputs to O(1) (False: time in seconds and states in SI units straight out of the network);
        ``output_scale``: the scale of each state is its spread over the whole record ("record", default) or the
        median of its spread within the windows ("window"; both floored by 3 sigma of a measured channel); it
        also normalises the physics residual of that state; ``first_scale``: standard deviation of the
        first-layer weights and half-range of its biases (the input is tau in [-1, 1]).
    Loss (``weights``)
        ``gamma`` in [0, 1] (eq. 17); ``physics_weight`` internal normaliser of the physics term (> 0);
        ``continuity`` weight of the continuity terms between windows (0 switches them off); ``holdout``
        fraction of the data samples left out of the data term and scored afterwards (random search uses it to
        rank configurations); ``sigma_floor``: fraction of each channel's spread below which its stated noise
        is floored in the network stages (0 disables).
    Physical quantities (``physics``)
        ``parameterisation``: "groups" (train the five identifiable groups, default) or "physical" (train the
        logs of the unknown physical parameters, the known ones fixed; the groups are derived);
        ``init``: where the initial guess comes from when ``initial`` is not given: "lsq" (the least-squares
        baseline, falling back to "nominal" if it is unavailable or fails) or "nominal" (b/m from the mean
        thrust, the torque groups of the paper's Table 1); ``small_angle``: the model's M = I option;
        ``rk4_substeps`` per sample interval.
    Training (``stages``)
        ``pretrain_iters`` (stage "fit", Adam: data, smoothed-derivative pseudo data for the unmeasured states,
        physics at ``gamma * ramp_start``; groups frozen). Stage "ramp": gamma raised geometrically from
        ``gamma * ramp_start`` to ``gamma`` in ``ramp_levels`` L-BFGS runs of ``ramp_iters`` iterations on the
        networks (``ramp_optimizer="lbfgs"``), each followed by ``theta_iters`` L-BFGS iterations on the groups
        alone (an equation-error step on the current trajectory, which corrects a poor initial guess), or one
        Adam run of ``ramp_iters`` iterations (``ramp_optimizer="adam"``, groups frozen). ``adam_iters``
        (stage "adam": Adam at full gamma, everything trained), ``lbfgs_iters`` (stage "lbfgs": L-BFGS with
        strong-Wolfe line search on everything at gamma), ``refit_iters`` (stage "refit", after "lbfgs":
        ``refit_levels`` L-BFGS runs of ``refit_iters`` iterations with the physics and continuity weight raised
        geometrically to ``refit_factor`` x; 0 skips it), ``refit_theta`` (the refit trains the groups as well as
        the networks; False holds the groups); ``lr`` (network weights) and ``lr_params`` (logs of the physical
        quantities) for Adam; ``seed`` for the weight initialisation, collocation points and hold-out draw (a
        local torch.Generator; no global state); ``time_limit_s``: stop training when exceeded (checked in Adam
        and between L-BFGS runs; the result is then "not_converged").
    Runtime (``runtime``)
        ``device``: "auto" (CUDA when present, else CPU), "cpu" or "cuda"; ``dtype``; ``num_threads``: torch
        CPU threads during the fit (default 1: the batched networks are small and intra-op threads only add
        contention), set inside a context manager that restores the caller's setting on exit
        (:func:`quadflow.identify.pinn.training.torch_threads`); None leaves torch's setting alone.
    Refinement (``polish``)
        ``polish_iters``: Levenberg-Marquardt iterations of the output-error refinement (0: the networks' own
        estimate is reported, its distance to the output-error optimum added to its covariance);
        ``cov_segment`` [s]: segment length of the refinement and the covariance (None: the whole record, one
        segment).
    Uncertainty (``uncertainty``)
        ``covariance``: compute ``theta_cov``; ``cov_block`` [s]: block length of the block-score (sandwich)
        check; ``input_quantum``: the commands' quantisation step (None: detected from the commands; 0: none).
    """

    network: NetworkConfig
    weights: WeightsConfig
    physics: PhysicsConfig
    stages: StagesConfig
    runtime: RuntimeConfig
    polish: PolishConfig
    uncertainty: UncertaintyConfig

    def __init__(self, *, network: NetworkConfig | None = None, weights: WeightsConfig | None = None,
                 physics: PhysicsConfig | None = None, stages: StagesConfig | None = None,
                 runtime: RuntimeConfig | None = None, polish: PolishConfig | None = None,
                 uncertainty: UncertaintyConfig | None = None, **flat: Any) -> None:
        given = {"network": network, "weights": weights, "physics": physics, "stages": stages,
                 "runtime": runtime, "polish": polish, "uncertainty": uncertainty}
        assemble_groups(self, "PINNConfig", _GROUPS, _ROUTE, given, flat)

    def __getattr__(self, name: str) -> Any:
        """Flat read access (``cfg.window`` is ``cfg.network.window``), for callers of the earlier flat class."""
        return flat_setting(self, name, _ROUTE, "PINNConfig")

    @classmethod
    def setting_names(cls) -> tuple[str, ...]:
        """The flat setting names (what :meth:`from_mapping`, :meth:`with_` and a random-search space accept)."""
        return FLAT_NAMES

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any]) -> PINNConfig:
        """Build from a flat mapping; a misspelt key is a ConfigError naming the valid ones."""
        check_names(d.keys(), FLAT_NAMES, what="PINNConfig field")
        return cls(**dict(d))

    def with_(self, **changes: Any) -> PINNConfig:
        """A validated copy with (flat) settings changed (unknown names are a ConfigError)."""
        check_names(changes.keys(), FLAT_NAMES, what="PINNConfig field")
        return PINNConfig(**{g: getattr(self, g) for g in _GROUPS}, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Flat ``{setting: value}`` in the order of the earlier single class."""
        return {k: getattr(self, k) for k in FLAT_NAMES}

    @classmethod
    def paper(cls, **changes: Any) -> PINNConfig:
        """The paper's configuration (Section 4.2): one network of 4 hidden layers x 80 tanh neurons over the
        whole record, six outputs x y z phi theta psi, second-order residuals at random collocation points,
        all physical parameters trained (log-parameterised), no windows hence no continuity terms, no stiffening
        refit (ours, not the paper's).

        Time and outputs are still scaled to O(1) (the paper does not say; without scaling it does worse)."""
        base = cls(window=None, hidden=80, layers=4, residual="second_order", continuity=0.0,
                   parameterisation="physical", physics_weight=1.0, ramp_start=1.0e-3, pretrain_iters=1000,
                   ramp_optimizer="adam", ramp_iters=2000, adam_iters=1000, lbfgs_iters=500, lr=1.0e-3,
                   lr_params=3.0e-3, refit_iters=0)
        return base.with_(**changes)

    @classmethod
    def fast(cls, **changes: Any) -> PINNConfig:
        """Small budgets for tests and quick looks (a few seconds on a 3 s flight; the output-error refinement
        then decides the groups, the reconstruction is rougher than the default's)."""
        base = cls(pretrain_iters=100, ramp_levels=2, ramp_iters=30, lbfgs_iters=200, refit_iters=60)
        return base.with_(**changes)


__all__ = ["FLAT_NAMES", "NetworkConfig", "PINNConfig", "PhysicsConfig", "PolishConfig", "RuntimeConfig",
           "StagesConfig", "UncertaintyConfig", "WeightsConfig", "check_fields"]
