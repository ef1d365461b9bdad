"""Settings of the least-squares identifier and the window rule (one job: what can be configured, validated).

:class:`LSQConfig` (immutable, validated by the configs' one validator :func:`quadflow._validate.check_fields`)
and :func:`choose_windows` (kernel half-widths and smoothing windows from the noise level); the names and
constants shared by the other ``lsq`` modules.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any, ClassVar

from ..._validate import check_fields
from ...errors import ConfigError
from ...numerics import H_MAX_S, H_MIN_S, SMOOTH_COEF, smoothing_window
from ...numerics import window_rule as _rule

LINEAR_NAMES: tuple[str, ...] = ("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz", "c1", "c2", "c3")
"""Order of the linear parameters: the four effectiveness groups and the coupling coefficients
c1 = (Jy-Jz)/Jx, c2 = (Jz-Jx)/Jy, c3 = (Jx-Jy)/Jz."""

_POS: tuple[str, ...] = ("x", "y", "z")
_VEL: tuple[str, ...] = ("vx", "vy", "vz")
_ANG: tuple[str, ...] = ("phi", "theta", "psi")
COVARIANCE_METHOD = (
    "per block: exact sandwich for kernel-filtered white measurement noise (overlapping windows), x max(1, "
    "observed/predicted residual variance), + first-order errors-in-variables terms: angle noise in the thrust "
    "direction (b_over_m) and the commands' rounding (whole PWM us, from meta.thrust_curve or the command grid) in "
    "the thrust and torque regressors (every block); each variance "
    "raised to the white-noise variance x R where R, the ratio of the score variance implied by the residuals' own "
    "autocovariance (Bartlett, bandwidth hac_factor x (kernel + smoothing window)) to that implied by white noise, "
    "is larger (correlated noise, errors in the smoothed regressors, model error)")

_NO_INFO = 1e8
"""Standard deviation given to a parameter whose regressor is absent (no information): far above any value."""
_Q = 4  # kernel exponent: g = (1 - s^2)^4 has g, g', g'', g''' = 0 at s = +-1


@dataclass(frozen=True)
class LSQConfig:
    """Settings of the least-squares identifier (immutable; all optional).

    Attributes
    ----------
    kernel_halfwidth_trans_s, kernel_halfwidth_rot_s
        Half-widths h [s] of the integration kernel of the translational / rotational equations; None: from the
        noise level (:func:`choose_windows`).
    smooth_window_s
        Savitzky-Golay window [s] for the smoothed angles and rates used in the rotational regressors, the
        Euler-rate correction and the initial state; None: from the noise.
    smooth_window_trans_s
        Savitzky-Golay window [s] for the angles in the thrust direction ``R(alpha) e3``; None: from the noise.
    smooth_polyorder
        Savitzky-Golay polynomial order.
    window_coef, smooth_coef, smooth_coef_trans
        ``c`` of the rule ``h = c (sigma^2 dt)^(1/5)`` for the kernels and the two smoothing windows (the
        windows are ``2 c (sigma_ang^2 dt)^(1/5)``). Defaults 15, 4.5, 3 were chosen on the paper mission over
        20 noise seeds (errors fall as the kernels widen up to ``h_max_s``; at 100 Hz with 0.05 m / 0.01 rad
        noise: h = 1.8 s translational, 0.95 s rotational, smoothing 0.57 s / 0.38 s). With exact data the
        rule gives the minimum widths (``h_min_s``).
    h_min_s, h_max_s
        Clip of the automatic half-widths [s] (at least 4 samples are used in any case).
    small_angle
        Use the model with ``M(alpha) = I`` (the paper's approximation).
    max_condition
        Condition number (of the column-scaled normal matrix of a block) above which the fit is
        "not_converged".
    warn_condition
        Condition number above which a weak-excitation warning is raised.
    divergence_pos_m, divergence_ang_rad
        Free-run error thresholds that define divergence in the diagnostics.
    min_rows
        Minimum number of kernel windows (equations per block).
    free_run
        Simulate the identified model for ``result.states`` (about 0.2 s for 1500 samples). False: ``states``
        holds the smoothed data instead (fast path for bootstraps and for seeding other identifiers).
    drag
        Estimate a linear drag per unit mass ``c/m`` [1/s] in the translational equations as a nuisance parameter
        (``v' = (b/m) u^2 R e3 - g e3 - (c/m) v``): real vehicles and other simulators have it and, left out, it
        biases b/m by ~0.3 % per 0.3 1/s; on drag-free data it costs ~10 % of b/m's sigma. Reported in
        ``diagnostics["drag"]``; a warning when it exceeds ``drag_warn_per_s`` and 3 sigma.
    hac_factor
        Bandwidth of the residual-autocovariance check, in units of (kernel length + smoothing window).
    misfit_warn_ratio
        Variance ratio (equation errors over what the noise explains) above which a warning is raised.
    """

    kernel_halfwidth_trans_s: float | None = None
    kernel_halfwidth_rot_s: float | None = None
    smooth_window_s: float | None = None
    smooth_window_trans_s: float | None = None
    smooth_polyorder: int = 3
    window_coef: float = 15.0
    smooth_coef: float = SMOOTH_COEF
    smooth_coef_trans: float = 3.0
    h_min_s: float = H_MIN_S
    h_max_s: float = H_MAX_S
    small_angle: bool = False
    max_condition: float = 1e8
    warn_condition: float = 1e4
    divergence_pos_m: float = 1.0
    divergence_ang_rad: float = 0.5
    min_rows: int = 50
    free_run: bool = True
    drag: bool = True
    drag_warn_per_s: float = 0.02
    hac_factor: int = 2
    misfit_warn_ratio: float = 10.0

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        **{nm: ("num?", {"lo": 0.0, "lo_open": True, "unit": "s"})
           for nm in ("kernel_halfwidth_trans_s", "kernel_halfwidth_rot_s", "smooth_window_s",
                      "smooth_window_trans_s")},
        **{nm: ("num", {"lo": 0.0, "lo_open": True})
           for nm in ("window_coef", "smooth_coef", "smooth_coef_trans", "h_min_s", "h_max_s", "max_condition",
                      "warn_condition", "divergence_pos_m", "divergence_ang_rad", "drag_warn_per_s",
                      "misfit_warn_ratio")},
        "smooth_polyorder": ("int", 2, 6), "min_rows": ("int", 10), "hac_factor": ("int", 1, 8),
        "free_run": ("bool",), "small_angle": ("bool",), "drag": ("bool",),
    }

    def __post_init__(self) -> None:
        check_fields(self, self.RULES, "LSQConfig")
        if not self.h_min_s < self.h_max_s:
            raise ConfigError(f"LSQConfig needs h_min_s < h_max_s, got {self.h_min_s} and {self.h_max_s}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def choose_windows(sigma_pos: float, sigma_ang: float, dt: float, config: LSQConfig | None = None,
                   duration: float | None = None) -> dict[str, float]:
    """Kernel half-widths and smoothing window [s] from the noise sigmas (m, rad) and the sample interval dt [s].

    Rule: ``h = c (sigma^2 dt)^(1/5)`` clipped to ``[h_min_s, h_max_s]`` (the filtered noise of a second
    derivative is ``~ sigma sqrt(dt) h^-5/2``); the smoothing window is ``2 c_s (sigma_ang^2 dt)^(1/5)``.
    The automatic half-widths are also kept below ``duration / 6`` [s] so that a short flight keeps most of
    its equations. Overrides in ``config`` win. Returns ``{"h_trans", "h_rot", "smooth_window"}`` in seconds.
    """
    cfg = config or LSQConfig()
    if duration is not None:
        cfg = replace(cfg, h_max_s=max(cfg.h_min_s * 1.0001, min(cfg.h_max_s, duration / 6.0)))
    h_t = cfg.kernel_halfwidth_trans_s or _rule(sigma_pos, dt, cfg.window_coef, cfg.h_min_s, cfg.h_max_s)
    h_r = cfg.kernel_halfwidth_rot_s or _rule(sigma_ang, dt, cfg.window_coef, cfg.h_min_s, cfg.h_max_s)
    sw = cfg.smooth_window_s or smoothing_window(sigma_ang, dt, cfg.smooth_coef, cfg.h_min_s, cfg.h_max_s)
    swt = cfg.smooth_window_trans_s or smoothing_window(sigma_ang, dt, cfg.smooth_coef_trans, cfg.h_min_s,
                                                        cfg.h_max_s)
    return {"h_trans": float(h_t), "h_rot": float(h_r), "smooth_window": float(sw), "smooth_window_trans": float(swt)}

