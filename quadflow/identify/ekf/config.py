"""Settings of the EKF identifier (one job: what can be configured, grouped and validated).

:class:`EKFConfig` holds five top-level settings (discretisation, channels, smoother, backend, small-angle) and
six small immutable sub-configs, one per concern:

- :class:`MeasurementNoiseConfig` (``cfg.noise``): R - given sigmas, floors and covariance matching;
- :class:`ProcessNoiseConfig` (``cfg.process``): Q - base densities, parameter random walk, command resolution;
- :class:`AdaptationConfig` (``cfg.adaptation``): the maximum-likelihood search over the Q factors;
- :class:`InitialisationConfig` (``cfg.init``): initial state and parameter guess;
- :class:`ConvergenceConfig` (``cfg.convergence``): the NIS / whiteness / parameter checks of the verdict;
- :class:`LogChecksConfig` (``cfg.log_checks``): what a log (estimated noise) gets on top (cross-check, hover).

Every field name is unique across the sub-configs, so the flat keyword form of the earlier single class keeps
working: ``EKFConfig(q_vel=1e-3, smoother=False)`` routes ``q_vel`` to ``process``; reading ``cfg.q_vel`` reads
``cfg.process.q_vel``; ``dataclasses.replace(cfg, q_vel=...)`` works; :meth:`EKFConfig.to_dict` is flat (the keys
of the earlier class: results and reports are unchanged). Each sub-config validates its fields in one place
(the configs' one validator, :func:`quadflow._validate.check_fields`); errors name the flat field
(``EKFConfig.q_vel must be a finite number >= 0, got -1.0``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any, ClassVar

import numpy as np

from ..._validate import Validated, assemble_groups, check_fields, flat_setting
from ...errors import ConfigError
from ...model import STATE_NAMES
from ...params import GROUP_NAMES, PARAM_NAMES, check_names
from ...sensitivity import HAVE_NUMBA

Q_BLOCKS: tuple[str, ...] = ("pos", "vel", "att", "rate")
"""The state blocks with one process-noise density each (3 states each, in STATE_NAMES order)."""


_GE0: dict[str, Any] = {"lo": 0.0}
_GT0: dict[str, Any] = {"lo": 0.0, "lo_open": True}
_UNIT: dict[str, Any] = {"lo": 0.0, "hi": 1.0, "lo_open": True, "hi_open": True}


class _Validated(Validated):
    OWNER: ClassVar[str] = "EKFConfig"  # errors name the flat field: EKFConfig.q_vel


@dataclass(frozen=True)
class MeasurementNoiseConfig(_Validated):
    """R: the measurement noise (attributes documented on :class:`EKFConfig`)."""

    meas_noise: Mapping[str, float] = field(default_factory=dict)
    adapt_meas_noise: str = "auto"
    r_floor_pos: float = 0.01
    r_floor_vel: float = 0.02
    r_floor_att: float = 0.002
    r_floor_rate: float = 0.01
    r_min_pos: float = 1e-6
    r_min_vel: float = 1e-6
    r_min_att: float = 1e-7
    r_min_rate: float = 1e-6

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        "meas_noise": ("mapping", STATE_NAMES, "EKFConfig.meas_noise channel"),
        "adapt_meas_noise": ("choice", ("auto", "on", "off")),
        **{f"r_{w}_{b}": ("num", _GE0) for w in ("floor", "min") for b in Q_BLOCKS},
    }

    @property
    def floors(self) -> tuple[float, float, float, float]:
        """``r_floor_*`` per :data:`Q_BLOCKS`."""
        return (self.r_floor_pos, self.r_floor_vel, self.r_floor_att, self.r_floor_rate)

    @property
    def minima(self) -> tuple[float, float, float, float]:
        """``r_min_*`` per :data:`Q_BLOCKS`."""
        return (self.r_min_pos, self.r_min_vel, self.r_min_att, self.r_min_rate)


@dataclass(frozen=True)
class ProcessNoiseConfig(_Validated):
    """Q: the process noise and the command-resolution term (attributes documented on :class:`EKFConfig`)."""

    q_pos: float = 1e-4
    q_vel: float = 1e-3
    q_att: float = 1e-4
    q_rate: float = 1e-3
    q_param: float = 0.0
    process_noise: str = "auto"
    q_bounds: tuple[float, float] = (-2.0, 3.0)
    input_noise: str = "auto"
    input_bounds: tuple[float, float] = (0.0, 2.0)

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        **{f"q_{b}": ("num", _GE0) for b in (*Q_BLOCKS, "param")},
        "process_noise": ("choice", ("auto", "adaptive", "fixed")),
        "q_bounds": ("pair", "decades"),
        "input_noise": ("choice", ("auto", "off")),
        "input_bounds": ("pair", "decades"),
    }

    @property
    def base_q(self) -> np.ndarray:
        """Base densities (4,) of :data:`Q_BLOCKS`."""
        return np.array([self.q_pos, self.q_vel, self.q_att, self.q_rate], dtype=float)


@dataclass(frozen=True)
class AdaptationConfig(_Validated):
    """The maximum-likelihood search over the noise factors (attributes documented on :class:`EKFConfig`)."""

    adapt_max_steps: int = 1000
    adapt_sweeps: int = 3
    adapt_tol: float = 1.0
    adapt_penalty: float = 2.0

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        "adapt_max_steps": ("int", 20), "adapt_sweeps": ("int", 0),
        "adapt_tol": ("num", _GE0), "adapt_penalty": ("num", _GE0),
    }


@dataclass(frozen=True)
class InitialisationConfig(_Validated):
    """Initial state and parameter guess (attributes documented on :class:`EKFConfig`)."""

    initial_rel_std: float = 0.3
    vel_std0: float = 0.5
    rate_std0: float = 0.5
    init_window: float = 0.1
    use_lsq: bool = True
    nominal: Mapping[str, float] | None = None

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        **{k: ("num", _GT0) for k in ("initial_rel_std", "vel_std0", "rate_std0", "init_window")},
        "use_lsq": ("bool",),
        "nominal": ("mapping?", PARAM_NAMES + GROUP_NAMES, "EKFConfig.nominal parameter"),
    }


@dataclass(frozen=True)
class ConvergenceConfig(_Validated):
    """The checks of the verdict (attributes documented on :class:`EKFConfig`)."""

    nis_alpha: float = 0.01
    nis_tol: float = 0.1
    nis_channel_tol: float = 0.3
    white_tol: float = 0.1
    require_nis: bool = True
    require_white: bool = True
    conv_max_rel_std: float = 0.1
    conv_shrink: float = 0.5
    conv_tail: float = 0.2
    conv_drift_sigma: float = 4.0

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        **{k: ("num", _GE0) for k in ("nis_tol", "nis_channel_tol", "white_tol")},
        **{k: ("num", _UNIT) for k in ("nis_alpha", "conv_shrink", "conv_tail")},
        **{k: ("num", _GT0) for k in ("conv_max_rel_std", "conv_drift_sigma")},
        "require_nis": ("bool",), "require_white": ("bool",),
    }


@dataclass(frozen=True)
class LogChecksConfig(_Validated):
    """What a log (noise estimated from the data) gets on top (attributes documented on :class:`EKFConfig`)."""

    cross_check_sigma: float = 3.0
    cross_check_rel: float = 0.05
    hover_tolerance: float = 0.15
    whiteness_correction: bool = True

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        **{k: ("num", _GT0) for k in ("cross_check_sigma", "cross_check_rel", "hover_tolerance")},
        "whiteness_correction": ("bool",),
    }


_GROUPS: dict[str, type] = {"noise": MeasurementNoiseConfig, "process": ProcessNoiseConfig,
                            "adaptation": AdaptationConfig, "init": InitialisationConfig,
                            "convergence": ConvergenceConfig, "log_checks": LogChecksConfig}
_TOP = ("discretization", "channels", "smoother", "backend", "small_angle")
_TOP_RULES: dict[str, tuple[Any, ...]] = {"discretization": ("choice", ("rk4", "euler")),
                                          "backend": ("choice", ("auto", "numba", "numpy")),
                                          "smoother": ("bool",), "small_angle": ("bool",)}
_ROUTE: dict[str, str] = {f.name: g for g, cls in _GROUPS.items() for f in fields(cls)}
"""Flat field name -> the sub-config holding it."""
assert not set(_ROUTE) & set(_TOP) and len(_ROUTE) == sum(len(fields(c)) for c in _GROUPS.values())


@dataclass(frozen=True, init=False)
class EKFConfig:
    """Settings of the EKF identifier (frozen; unknown keywords are errors).

    Construct with sub-configs (``EKFConfig(process=ProcessNoiseConfig(q_vel=1e-2))``), with flat keywords
    (``EKFConfig(q_vel=1e-2)``), or both (flat keywords then override the sub-configs' fields).

    Process noise is continuous-time white noise, given as a standard deviation per square-root second on each
    state block; the per-step covariance is ``Q = diag(q**2) * dt`` (plus the command-resolution term).

    Attributes
    ----------
    discretization
        "rk4" (default) or "euler" (the paper's first-order step; biased at 100 Hz, kept for comparison).
    channels
        Observed state channels; None: by the flight's kind. Log (``meta.noise_estimated``): every state the
        flight provides. Simulation: ``x y z phi theta psi`` plus ``w1 w2 w3`` where measured.
    smoother
        Report the RTS-smoothed states (default True); False: the filtered ones.
    backend
        "auto" (numba when installed, else numpy), "numba" or "numpy".
    small_angle
        Use the model's small-angle kinematics (M = I).
    noise.meas_noise
        Measurement noise sigma per channel (channel unit), overriding ``flight.meta.noise``; used as given (no
        floor, not adapted).
    noise.adapt_meas_noise
        "auto": covariance matching of R for logs (noise estimated), R as given for simulations (noise known);
        "on" / "off".
    noise.r_floor_pos, r_floor_vel, r_floor_att, r_floor_rate
        Logs: floors of the reader's noise estimate [m, m/s, rad, rad/s] before covariance matching. A reader's
        estimate of a smooth channel (an autopilot's estimate) can be ~1e-5: used as R from the start it makes
        the filter trust the log to round-off and diverge; matching then finds the level the innovations show.
    noise.r_min_pos, r_min_vel, r_min_att, r_min_rate
        Logs: lowest sigma covariance matching may reach, and never below half the reader's own estimate (which
        for a smooth channel is its resolution floor). A noise-free channel (an autopilot's smooth estimate in a
        simulation) needs R near its resolution, or its innovations come out coloured.
    process.q_pos, q_vel, q_att, q_rate
        Base process-noise densities of position [m/sqrt(s)], velocity [m/s/sqrt(s)], Euler angles [rad/sqrt(s)]
        and body rates [rad/s/sqrt(s)]: the fixed Q (``process_noise="fixed"``) and the reference of the adapted
        factors. 1e-3 on velocities and rates is a white acceleration of about 0.01 m/s^2 (rad/s^2) RMS over the
        50 Hz band of 100 Hz data; the smallest density for which the parameter errors stay consistent with the
        reported sigma on model-exact simulations (linearisation error).
    process.q_param
        Random-walk density of the log-parameters [1/sqrt(s)]; default 0 (constant parameters: the final
        covariance is the information of the whole record).
    process.process_noise
        "auto" / "adaptive" (default): maximum-likelihood decade factors of the four densities and of the
        command-resolution term (package docstring). "fixed": the base densities (and the resolution term as
        measured).
    process.q_bounds
        Range of the adapted density factors, in decades of the standard deviation relative to the base.
    process.input_noise
        "auto": the command-resolution term from the recorded levels of each command (zero when the commands
        are not quantised); "off": none.
    process.input_bounds
        Range of the adapted factor of the command-resolution sigma [decades].
    adaptation.adapt_max_steps
        Samples (from the start) used by each likelihood evaluation of the adaptation.
    adaptation.adapt_sweeps, adapt_tol
        At most this many cyclic sweeps over the factors; stop when a sweep gains less than ``adapt_tol``
        in log-likelihood.
    adaptation.adapt_penalty
        Nats of log-likelihood a factor must gain per decade above its lower bound (the search starts there):
        2 is about the 95 % likelihood-ratio threshold for one more parameter per decade.
    init.initial_rel_std
        Relative standard deviation of the initial parameter guess (std of the log-parameter), default 0.3.
    init.vel_std0, rate_std0
        Initial std of unobserved velocities [m/s] and body rates [rad/s].
    init.init_window
        Duration [s] of the start of the record used to initialise unobserved velocities and rates.
    init.use_lsq
        Take the initial parameter guess from the least-squares baseline where ``initial`` does not give it.
    init.nominal
        Fallback initial guess (physical or group names); None: the paper's Table 1 groups with ``b/m`` from the
        flight's mean command (``g / mean(sum u_i^2)``).
    convergence.nis_alpha
        Significance of the two-sided chi-square region of the mean NIS.
    convergence.nis_tol
        Allowance added to both ends of that region (relative to m): the noise levels are estimated.
    convergence.nis_channel_tol, white_tol
        Per channel: allowed ``|mean(nu^2/S) - 1|`` beyond ``3 sqrt(2/N)``, allowed ``|lag-1 autocorrelation|``
        of ``nu/sqrt(S)`` beyond ``3/sqrt(N)``.
    convergence.require_nis, require_white
        Make the NIS / whiteness checks reasons for not_converged (else warnings).
    convergence.conv_max_rel_std, conv_shrink, conv_tail, conv_drift_sigma
        Converged only if each estimated parameter's final relative std <= ``conv_max_rel_std``, <=
        ``conv_shrink`` x its prior std, and over the last ``conv_tail`` of the record ``|z(t) - z_final| <=
        conv_drift_sigma * std(t)``.
    log_checks.cross_check_sigma, cross_check_rel
        Logs: a group differing from least squares by more than ``cross_check_sigma`` combined sigma *and*
        ``cross_check_rel`` relatively is a reason for not_converged; when the innovations are coloured (model
        error) the squared difference is added to that group's variance (groups case).
    log_checks.whiteness_correction
        Logs: multiply each group's reported variance by the AR(1) factor ``(1 + rho) / (1 - rho)`` of the
        innovations that carry it (``rho`` clipped to [0, 0.99]).
    log_checks.hover_tolerance
        Logs: relative difference of the identified hover thrust from the autopilot's references above which a
        warning says none agrees.
    """

    discretization: str
    channels: tuple[str, ...] | None
    smoother: bool
    backend: str
    small_angle: bool
    noise: MeasurementNoiseConfig
    process: ProcessNoiseConfig
    adaptation: AdaptationConfig
    init: InitialisationConfig
    convergence: ConvergenceConfig
    log_checks: LogChecksConfig

    def __init__(self, *, discretization: str = "rk4", channels: tuple[str, ...] | None = None,
                 smoother: bool = True, backend: str = "auto", small_angle: bool = False,
                 noise: MeasurementNoiseConfig | None = None, process: ProcessNoiseConfig | None = None,
                 adaptation: AdaptationConfig | None = None, init: InitialisationConfig | None = None,
                 convergence: ConvergenceConfig | None = None, log_checks: LogChecksConfig | None = None,
                 **flat: Any) -> None:
        given = {"noise": noise, "process": process, "adaptation": adaptation, "init": init,
                 "convergence": convergence, "log_checks": log_checks}
        assemble_groups(self, "EKFConfig", _GROUPS, _ROUTE, given, flat, _TOP)
        for k, v in (("discretization", discretization), ("channels", channels), ("smoother", smoother),
                     ("backend", backend), ("small_angle", small_angle)):
            object.__setattr__(self, k, v)
        self._validate_top()

    def _validate_top(self) -> None:
        check_fields(self, _TOP_RULES, "EKFConfig")
        if self.backend == "numba" and not HAVE_NUMBA:
            raise ConfigError("EKFConfig.backend='numba' but numba is not installed (pip install numba), "
                              "or use backend='auto'/'numpy'")
        if self.channels is not None:
            ch = tuple(self.channels)
            check_names(ch, STATE_NAMES, what="EKF channel")
            if len(ch) == 0 or len(set(ch)) != len(ch):
                raise ConfigError(f"EKFConfig.channels must be distinct state names, got {ch}")
            object.__setattr__(self, "channels", ch)

    def __getattr__(self, name: str) -> Any:
        """Flat read access (``cfg.q_vel`` is ``cfg.process.q_vel``), for callers of the earlier flat class."""
        return flat_setting(self, name, _ROUTE, "EKFConfig")

    def to_dict(self) -> dict[str, Any]:
        """Flat ``{setting: value}`` (JSON-able lists for tuples), the keys of the earlier flat class."""
        d: dict[str, Any] = {k: getattr(self, k) for k in _TOP}
        for g in _GROUPS:
            d.update(asdict(getattr(self, g)))
        d["channels"] = None if self.channels is None else list(self.channels)
        d["q_bounds"], d["input_bounds"] = list(self.process.q_bounds), list(self.process.input_bounds)
        return d

    @property
    def base_q(self) -> np.ndarray:
        """Base densities (4,) of :data:`Q_BLOCKS`."""
        return self.process.base_q


__all__ = ["AdaptationConfig", "ConvergenceConfig", "EKFConfig", "InitialisationConfig", "LogChecksConfig",
           "MeasurementNoiseConfig", "ProcessNoiseConfig", "Q_BLOCKS"]
