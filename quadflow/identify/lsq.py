"""Least-squares (equation-error) identification of the five groups: the classical, fast baseline.

Method (DESIGN.md §3, paper eq. 9)
----------------------------------
Given states and commands, :meth:`quadflow.model.QuadModel.f` is *affine* in the linear parameters

    beta = (b/m, Gx = d b/Jx, Gy = d b/Jy, Gz = k/Jz, c1 = (Jy-Jz)/Jx, c2 = (Jz-Jx)/Jy, c3 = (Jx-Jy)/Jz)

so the regressors are obtained by *evaluating the model itself* at unit parameter vectors (no second copy of
the equations): ``f(s, u, theta)`` with ``b/m = 1`` gives the thrust direction times ``U = sum u^2``, ``d b/Jx = 1``
gives the normalised roll torque, and so on; the coupling regressors ``w2 w3, w1 w3, w1 w2`` come from
``f`` with all torque groups zero and ``(c1, c2, c3)`` chosen through ``Jz/Jx`` and ``Jy/Jx``
(:func:`_regressors`). The equations decouple into four small problems: ``b/m`` from the three translational
equations, ``(Gx, c1)``, ``(Gy, c2)``, ``(Gz, c3)`` from the three rotational ones.

Derivatives of noisy data (the integrated, "modulating function" form)
---------------------------------------------------------------------
Instead of differentiating noisy positions twice, each equation ``y'' = phi(t) beta`` is multiplied by a smooth
kernel around every sample and integrated by parts. Discretely (:func:`_kernel`): with ``G_j = (1 - (j/J)^2)^4``
on ``2J + 1`` samples (half-width ``h = J dt``) and ``g`` its piecewise-linear interpolant, summation by parts
gives the *exact* identity::

    sum_j (Delta^2 G)_j y_{k+j} / dt  =  int g(tau) y''(t_k + tau) dtau  =  beta . int g(tau) phi(t_k + tau) dtau

The left side uses the *raw* measurements (no differentiation, no smoothing bias; constants and linear trends
cancel exactly); on the right the commands are held over each sample interval (zero-order hold), so the
interval weights ``int g = dt (G_i + G_{i+1}) / 2`` are exact and only the state-dependent factors (taken at
the interval midpoints) are approximate, to O(dt^2). The rotational equations are handled the same way with
one integration by parts, ``int g w' = -int g' w``, where ``w = M(alpha)^-1 alpha'``: the dominant part
``alpha'`` again goes onto the kernel (``sum (Delta^2 G) alpha``, raw data) and only the small correction
``(M^-1 - I) alpha'`` uses smoothed derivatives.

Smoothing (only for the regressors: rotation matrix, Euler-rate correction, rate products, the initial state):
Savitzky-Golay (``scipy.signal.savgol_filter``, cubic) over a window chosen from the noise level and the
sample rate (:func:`choose_windows`). The kernel half-widths follow the same rule: the filtered noise of a
second derivative scales as ``sigma sqrt(dt) h^-5/2`` so ``h = c (sigma^2 dt)^(1/5)`` keeps it at a fixed
fraction of the signal; ``c`` was tuned on the paper mission (:class:`LSQConfig`) and clipped to
``[h_min, min(h_max, duration/6)]``. Noise sigma: ``meta.noise`` when given (a log reader's estimate, with how
it was obtained in ``meta.noise_method``), else estimated from the data (:func:`quadflow.numerics.noise_estimates`);
``diagnostics["noise_method"]`` says which, per channel. The kernel adds no smoothing bias (the identities are
exact); only the smoothed regressors do, and that bias is what limits the windows.

Covariance
----------
Overlapping kernels make neighbouring equations correlated, so the textbook ``s^2 (X'X)^-1`` would be far too
small. Each block's covariance (:func:`_block_cov`) has two parts, and each parameter gets the larger:

- *model part*: the exact sandwich for white measurement noise passed through the kernel,
  ``A^-1 (sum_a sigma_a^2 X_a' K K' X_a) A^-1`` (``K`` the kernel's convolution matrix, so the correlation between
  overlapping windows is accounted for exactly), inflated by the ratio of the observed residual variance to the
  variance the noise alone predicts when that ratio exceeds 1; for b/m the angle noise that reaches the thrust
  direction through the smoothing is propagated to first order as well (errors in variables, :func:`_eiv_thrust`);
- *residual part*: the residuals' own autocovariance up to a bandwidth of ``hac_factor`` x (kernel length +
  smoothing window) gives the score covariance (Newey-West/Bartlett taper); its ratio ``R`` to what the same
  estimator gives for white noise alone is the excess variance the data show at the time scales the kernel
  integrates over -- correlated (filtered, interpolated) noise, errors in the smoothed regressors, model error.
  The white-noise variance times ``R`` is used where it is larger (the ratio, not the raw HAC, because with few
  independent kernel windows a raw HAC is biased low; the ratio shares that bias with its white-noise reference).

On the log path (``benchmarks/bench_lsq.py``: 10 paper seeds and 10 random vehicles, noisy and smooth velocity
channels, four log formats, 40 flights) RMS z per group is 0.81-1.00 with 95 % coverage 95-100 % (0.64-1.22 and
>= 90 % in each set of 10); with unmodelled drag in the plant the drag nuisance (below) keeps b/m unbiased. Not
covered: a 30 ms rotor lag biases b/m by ~0.05 % (~5 sigma) without a trace in the residuals. The linear estimates are mapped to the five groups by a
minimum-distance (weighted Gauss-Newton) fit of ``(b/m, Gx, Gy, Gz, c1(theta), c2(theta), c3(theta))`` with
``Jz/Jx`` in log space (kept positive), whose inverse Fisher matrix is the group covariance (delta method).

What the flight has; drag
-------------------------
Only the angles are required. The translational equations use the positions (``sum c2 x = int g x''``), or, in
a log without positions, the velocities (``-sum c1 vbar = int g v'``, one integration by parts less); with
neither, b/m is not determined and the torque groups still are. Body rates are never needed (they come from the
attitude: ``w = M(alpha)^-1 alpha'``). A linear drag per unit mass ``c/m`` (``v' = ... - (c/m) v``) is estimated
as a nuisance parameter (``LSQConfig.drag``, default on): left out, 0.3 1/s of drag biases b/m by -0.3 %, ~5
sigma; on drag-free flights it costs ~10 % of b/m's sigma. It is reported in ``diagnostics["drag"]``, with a
warning when significant.

States
------
The result's ``states`` are the free-run simulation of the identified model from the first smoothed state with
the recorded commands. An open-loop quadrotor diverges within seconds on a long record; the diagnostics say
when (``free_run_divergence_s``) -- the smoothed states (``diagnostics["smoothed_states"]``) are the better
starting point for other identifiers.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from scipy.signal import savgol_filter

from ..errors import ConfigError, IdentificationError
from ..flight import Flight
from ..model import OUTPUT_NAMES, STATE_NAMES, QuadModel
from ..params import GROUP_NAMES
from ..numerics import H_MAX_S, H_MIN_S, SMOOTH_COEF, estimate_noise, smooth_states, smoothing_window
from ..numerics import autocovariance, bartlett_weights, cross_products, noise_estimates
from ..numerics import rates_from_euler as _rates_from_euler
from ..numerics import samples as _samples
from ..numerics import sg_len as _sg_len
from ..numerics import window_rule as _rule
from .base import IdentificationResult, Prior, check_flight, make_result, model_for, theta_from_prior

__all__ = ["LINEAR_NAMES", "LSQConfig", "choose_windows", "estimate_noise", "fit", "smooth_states"]

LINEAR_NAMES: tuple[str, ...] = ("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz", "c1", "c2", "c3")
"""Order of the linear parameters: the four effectiveness groups and the coupling coefficients
c1 = (Jy-Jz)/Jx, c2 = (Jz-Jx)/Jy, c3 = (Jx-Jy)/Jz."""

_POS: tuple[str, ...] = ("x", "y", "z")
_VEL: tuple[str, ...] = ("vx", "vy", "vz")
_ANG: tuple[str, ...] = ("phi", "theta", "psi")
COVARIANCE_METHOD = (
    "per block: exact sandwich for kernel-filtered white measurement noise (overlapping windows), x max(1, "
    "observed/predicted residual variance), + first-order errors-in-variables term for b_over_m; each variance "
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

    def __post_init__(self) -> None:
        for nm in ("kernel_halfwidth_trans_s", "kernel_halfwidth_rot_s", "smooth_window_s", "smooth_window_trans_s"):
            v = getattr(self, nm)
            if v is not None and not (_is_num(v) and math.isfinite(v) and v > 0):
                raise ConfigError(f"LSQConfig.{nm} must be None or a finite number > 0 [s], got {v!r}")
        for nm in ("window_coef", "smooth_coef", "smooth_coef_trans", "h_min_s", "h_max_s", "max_condition",
                   "warn_condition", "divergence_pos_m", "divergence_ang_rad"):
            v = getattr(self, nm)
            if not (_is_num(v) and math.isfinite(v) and v > 0):
                raise ConfigError(f"LSQConfig.{nm} must be a finite number > 0, got {v!r}")
        if not self.h_min_s < self.h_max_s:
            raise ConfigError(f"LSQConfig needs h_min_s < h_max_s, got {self.h_min_s} and {self.h_max_s}")
        if not (isinstance(self.smooth_polyorder, int) and 2 <= self.smooth_polyorder <= 6):
            raise ConfigError(f"LSQConfig.smooth_polyorder must be an integer in [2, 6], got {self.smooth_polyorder!r}")
        if not (isinstance(self.min_rows, int) and self.min_rows >= 10):
            raise ConfigError(f"LSQConfig.min_rows must be an integer >= 10, got {self.min_rows!r}")
        if not isinstance(self.free_run, bool):
            raise ConfigError(f"LSQConfig.free_run must be a bool, got {self.free_run!r}")
        if not isinstance(self.small_angle, bool):
            raise ConfigError(f"LSQConfig.small_angle must be a bool, got {self.small_angle!r}")
        if not isinstance(self.drag, bool):
            raise ConfigError(f"LSQConfig.drag must be a bool, got {self.drag!r}")
        hf = self.hac_factor
        if not (isinstance(hf, int) and not isinstance(hf, bool) and 1 <= hf <= 8):
            raise ConfigError(f"LSQConfig.hac_factor must be an integer in [1, 8], got {self.hac_factor!r}")
        for nm in ("drag_warn_per_s", "misfit_warn_ratio"):
            v = getattr(self, nm)
            if not (_is_num(v) and math.isfinite(v) and v > 0):
                raise ConfigError(f"LSQConfig.{nm} must be a finite number > 0, got {v!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)


# ====================================================================== noise and windows
# noise_estimates / estimate_noise (robust difference scales, floors and labels) and the width rule: quadflow.numerics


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


def _kernel(J: int, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discrete kernel on 2J+1 samples, ``G_j = (1 - (j/J)^2)^4`` (zero at both ends), and its exact companions.

    Summation by parts gives *exact* discrete identities for the piecewise-linear interpolant ``g`` of G:
    ``sum_j G_j (y_{j+1} - 2 y_j + y_{j-1}) = dt int g y''`` and, for a quantity held over each interval, the
    interval integral of ``g`` is ``dt (G_i + G_{i+1}) / 2``. Returns ``(c2, c1, w)``:

    - ``c2`` (2J+1,): ``(Delta^2 G)_j / dt``, so ``sum c2_j y_{k+j} = int g(tau) y''(t_k + tau) dtau`` exactly;
    - ``c1`` (2J,): ``G_{i+1} - G_i`` per interval, so ``-sum_i c1_i ybar_i = int g y'`` (``ybar`` interval mean);
    - ``w`` (2J,): ``dt (G_i + G_{i+1}) / 2``, so ``sum_i w_i phi_i = int g phi`` for ``phi`` held per interval.

    Constants and linear trends are annihilated exactly by ``c2`` (``sum c2 = 0``, ``sum j c2_j = 0``).
    """
    s = np.arange(-J, J + 1) / J
    G = (1.0 - s * s) ** _Q
    Gp = np.concatenate([[0.0], G, [0.0]])
    c2 = (Gp[2:] - 2.0 * Gp[1:-1] + Gp[:-2]) / dt
    c1 = G[1:] - G[:-1]
    w = dt * 0.5 * (G[1:] + G[:-1])
    return c2, c1, w


# ====================================================================== smoothing
# smooth_states, the Savitzky-Golay window length and the Euler-rate inverse live in quadflow.numerics


# ====================================================================== regressors from the model


def _regressors(model: QuadModel, S: np.ndarray, U: np.ndarray) -> dict[str, np.ndarray]:
    """Regressors (N, ...) obtained by evaluating ``model.f`` at chosen parameter vectors.

    ``f`` is affine in b/m (translation) and in the torque groups (rotation); the coupling part at fixed w is
    ``(c1 w2 w3, c2 w1 w3, c3 w1 w2)``. Returns ``thrust`` (N, 3): d v/dt + g e3 per unit b/m; ``torque`` (N, 3):
    dw_i/dt per unit G_i; ``coupling`` (N, 3): dw_i/dt per unit c_i (torques off).
    """
    n = S.shape[0]
    z = np.zeros(n)
    one = np.ones(n)

    def th(bm, gx, gy, gz, rz):
        return np.stack(np.broadcast_arrays(bm, gx, gy, gz, rz), axis=-1)

    f_thr = model.f(0.0, S, U, th(one, one, one, one, 2.0))
    f_nothr = model.f(0.0, S, U, th(z, one, one, one, 2.0))
    thrust = f_thr[:, 3:6] - f_nothr[:, 3:6]
    S0 = S.copy()
    S0[:, 9:12] = 0.0  # w = 0: no coupling, pure torque
    tq1 = model.f(0.0, S0, U, th(one, one, one, one, 2.0))[:, 9:12]
    # coupling with zero commands: u = 0 gives no torque at all
    U0 = np.zeros_like(U)
    a = model.f(0.0, S, U0, th(one, one, one, one, 2.0))[:, 9:12]  # c = (-1, 1, 0): (-w2w3, w1w3, 0)
    b = model.f(0.0, S, U0, th(one, 2.0, one, one, 2.0))[:, 9:12]  # Jy/Jx = 2: c = (0, 1/2, -1/2)
    coupling = np.column_stack([-a[:, 0], a[:, 1], -2.0 * b[:, 2]])
    return {"thrust": thrust, "torque": tq1, "coupling": coupling}


# ====================================================================== the fit


def _eiv_thrust(model: QuadModel, S_mid: np.ndarray, U: np.ndarray, Xw: list[np.ndarray], w: np.ndarray,
                bm: float, sig_ang: np.ndarray, sg_len: int, polyorder: int) -> float:
    """Variance of ``sum_a Xw_a' dX_a * bm`` caused by white angle noise ``sig_ang`` (3,) [rad] passed through the
    Savitzky-Golay smoothing, the midpoint average and the kernel into the thrust regressor ``X_a``: with ``Xw_a``
    the influence of axis a's equations on b/m (``weight_a`` times row 0 of ``A^-1 X'``, weighted rows), this is
    the errors-in-variables variance of the b/m estimate (for the one-column design ``Xw_a = weight_a^2 X_a / A``).

    First-order propagation: ``dX_a = K_w (U d(R e3)_a/d alpha_j . S eps_j)``, so the score is linear in each
    ``eps_j`` with gradient ``S' M' q_j``, ``q_j = sum_a (K_w' Xw_a) * d thrust_a / d alpha_j``. The derivatives
    of the regressor come from the model (central differences of :func:`_regressors`, post-processing only).
    """
    if not np.any(sig_ang > 0):
        return 0.0
    from scipy.signal import savgol_coeffs

    coef = savgol_coeffs(sg_len, polyorder)
    z = [np.convolve(x, w, mode="full") for x in Xw]  # K_w' Xw_a, length N-1
    tot = 0.0
    for j in range(3):
        if sig_ang[j] <= 0:
            continue
        h = 1e-6
        Sp, Sm = S_mid.copy(), S_mid.copy()
        Sp[:, 6 + j] += h
        Sm[:, 6 + j] -= h
        D = (_regressors(model, Sp, U)["thrust"] - _regressors(model, Sm, U)["thrust"]) / (2 * h)
        q = sum(z[a] * D[:, a] for a in range(3))
        pvec = 0.5 * (np.concatenate([[0.0], q]) + np.concatenate([q, [0.0]]))  # midpoint average, transposed
        g = np.convolve(pvec, coef[::-1], mode="same")  # smoothing, transposed (interior rows)
        tot += float(sig_ang[j] ** 2 * (g @ g))
    return tot * bm * bm


def _solve_block(L: np.ndarray, X: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, bool]:
    """Least squares L ~ X beta (rows stacked), with optional box bounds; returns (beta, bound_active)."""
    beta, *_ = np.linalg.lstsq(X, L, rcond=None)
    if np.all(beta >= lo) and np.all(beta <= hi):
        return beta, False
    from scipy.optimize import lsq_linear

    res = lsq_linear(X, L, bounds=(lo, hi))
    return res.x, True


def _cond_scaled(A: np.ndarray) -> float:
    d = np.sqrt(np.clip(np.diag(A), 1e-300, None))
    As = A / np.outer(d, d)
    ev = np.linalg.eigvalsh(As)
    return float(ev[-1] / ev[0]) if ev[0] > 0 else math.inf


def _adjoint(v: np.ndarray, c: np.ndarray) -> np.ndarray:
    """K' v for K = np.correlate(., c, 'valid')."""
    return np.convolve(v, c, mode="full")


def _residual_meats(Xs: list[np.ndarray], es: list[np.ndarray], sigs: list[float], c2: np.ndarray, bandwidth: int,
                    taper: str = "bartlett") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Score covariances of one block from its residuals, and what the same estimator gives for white noise.

    Each item ``a`` of the lists is one independent set of equations in time order: regressors ``Xs[a]``
    (rows, p), least-squares residuals ``es[a]`` (rows,) of the block's joint fit, measurement-noise sigma
    ``sigs[a]`` of the raw channel (already weighted); ``c2`` the kernel from the raw channel to the equations.
    The residuals are taken as stationary with autocovariance ``gamma(l)`` (unbiased estimate from the residuals,
    lags up to ``bandwidth``, tapered by Bartlett weights or flat); the score ``X'e`` then has covariance
    ``M = sum_l w_l gamma(l) S_l`` with ``S_l = sum_k x_k x_{k+l}'`` (both signs of l). Returns
    ``(A, M_res, M_null)``: ``A = X'X``, ``M_res`` from the residuals and ``M_null`` the *expectation of the same
    estimator* if the errors were only the kernel-filtered white noise, ``E = sigma^2 K K'``, including the
    projection of the fit, ``E[e_hat e_hat'] = (I - H) E (I - H)``, ``H = X A^-1 X'`` (its lag sums by FFT, no
    rows x rows matrix). The ratio of the two is how much more the errors vary, at the time scales that matter,
    than the white measurement noise alone explains (errors in the smoothed regressors, correlated noise, model
    error); it is ~1 for white noise.
    """
    p = Xs[0].shape[1]
    A = sum(X.T @ X for X in Xs)
    Ainv = _inv_scaled(A)
    Zs = [np.column_stack([_adjoint(X[:, j], c2) for j in range(p)]) for X in Xs]
    Q = Ainv @ sum(sg * sg * (Z.T @ Z) for Z, sg in zip(Zs, sigs)) @ Ainv  # the white-noise covariance
    M_res = np.zeros((p, p))
    M_null = np.zeros((p, p))
    w = bartlett_weights(bandwidth) if taper == "bartlett" else np.ones(bandwidth + 1)
    rho_c = autocovariance(c2, bandwidth) * c2.size  # sum_j c_j c_{j+l}
    for X, e, sg, Z in zip(Xs, es, sigs, Zs):
        rows = X.shape[0]
        B = min(bandwidth, rows - 1)
        lags = np.arange(B + 1)
        S = cross_products(X, B)
        g = autocovariance(e, B) * rows / (rows - lags)  # unbiased gamma(l)
        # E[sum_k e_k e_{k+l}] under white noise, after the projection: sum over the l-th diagonal of
        # E - H E - E H + H E H, with E X = sigma^2 K K' X and H E H = X Q X'
        P = sg * sg * np.column_stack([np.correlate(Z[:, j], c2, mode="valid") for j in range(p)]) @ Ainv
        D = sg * sg * (rows - lags) * rho_c[: B + 1]
        for j in range(p):
            D = D - _xcorr(P[:, j], X[:, j], B) - _xcorr(X[:, j], P[:, j], B)
        D = D + np.einsum("ij,lij->l", Q, S)
        g0 = D / (rows - lags)
        for lag in range(B + 1):
            Sl = S[lag] if lag == 0 else S[lag] + S[lag].T
            M_res += w[lag] * g[lag] * Sl
            M_null += w[lag] * g0[lag] * Sl
    return A, M_res, M_null


def _xcorr(u: np.ndarray, v: np.ndarray, max_lag: int) -> np.ndarray:
    """``sum_k u_k v_{k+l}`` for l = 0..max_lag (FFT)."""
    n = u.size
    nfft = 1 << int(math.ceil(math.log2(max(2 * n, 2))))
    c = np.fft.irfft(np.conj(np.fft.rfft(u, nfft)) * np.fft.rfft(v, nfft), nfft)[: max_lag + 1]
    return c


def _ratio(Ainv: np.ndarray, M_res: np.ndarray, M_null: np.ndarray) -> np.ndarray:
    """Per-parameter variance ratio ``diag(A^-1 M_res A^-1) / diag(A^-1 M_null A^-1)`` (inf when the null is 0)."""
    vr = np.diag(Ainv @ M_res @ Ainv)
    vn = np.diag(Ainv @ M_null @ Ainv)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(vn > 0, vr / vn, np.inf)


def _block_cov(Xs: list[np.ndarray], es: list[np.ndarray], sigs: list[float], kern: np.ndarray, bandwidth: int,
               eiv: np.ndarray | None) -> tuple[np.ndarray, dict[str, Any]]:
    """Covariance (p, p) of one block's least-squares estimate and how it was obtained.

    ``Xs[a]`` (rows, p), ``es[a]`` (rows,), ``sigs[a]``: the (weighted) regressors, residuals and white-noise sigma
    of each independent equation set; ``kern`` the kernel that maps the raw channel to the equations' left side.

    1. *Model part*: the exact sandwich for white measurement noise through the kernel, ``A^-1 (sum sigma^2 Z'Z)
       A^-1`` with ``Z = K'X`` (the overlap of neighbouring windows exactly accounted for), times the lag-0 ratio
       ``max(1, observed / predicted residual variance)``, plus the errors-in-variables term ``eiv``.
    2. *Residual part* (correlated errors, errors in the smoothed regressors, model error): the residuals' own
       autocovariance up to ``bandwidth`` lags (Bartlett taper) gives the score covariance; its ratio ``R_j`` to
       what the same estimator gives for the white-noise residuals alone is the variance inflation the data
       show at the time scales the kernel integrates over. Parameter j gets ``max(model_jj, white_jj R_j)``
       (the correlations of the model part kept).

    With no noise level at all (exact data, sigma 0) the residual-based covariance is used directly.
    """
    p = Xs[0].shape[1]
    A = sum(X.T @ X for X in Xs)
    Ainv = _inv_scaled(A)
    meat_w = np.zeros((p, p))
    pred = 0.0
    rss = 0.0
    for X, e, sg in zip(Xs, es, sigs):
        Z = np.column_stack([_adjoint(X[:, j], kern) for j in range(p)])
        meat_w += sg * sg * (Z.T @ Z)
        pred += sg * sg * float(kern @ kern) * len(e)
        rss += float(e @ e)
    _, M_res, M_null = _residual_meats(Xs, es, sigs, kern, bandwidth)
    info: dict[str, Any] = {"bandwidth_samples": int(bandwidth)}
    if pred > 0:
        infl0 = max(1.0, rss / pred)
        C_w = Ainv @ meat_w @ Ainv
        C_model = C_w * infl0 + (eiv if eiv is not None else 0.0)
        R = _ratio(Ainv, M_res, M_null)
        var = np.maximum(np.diag(C_model), np.diag(C_w) * np.where(np.isfinite(R), R, 0.0))
        d = np.sqrt(np.where(np.diag(C_model) > 0, var / np.diag(C_model), 1.0))
        C = C_model * np.outer(d, d)
        info.update({"residual_over_noise_variance": infl0, "hac_ratio": [float(x) for x in R],
                     "hac_ratio_max": float(np.max(R)) if np.all(np.isfinite(R)) else math.inf,
                     "sigma_factor_vs_white": [float(x) for x in np.sqrt(var / np.maximum(np.diag(C_w), 1e-300))],
                     "source": "kernel-filtered white noise, inflated by the residual autocovariance where larger"})
    else:
        C = Ainv @ M_res @ Ainv
        info.update({"residual_over_noise_variance": math.inf, "hac_ratio": None, "hac_ratio_max": None,
                     "source": "residual autocovariance only (no measurement-noise level: exact data)"})
    return 0.5 * (C + C.T), info


def _status_message(beta: np.ndarray, theta: np.ndarray, theta_cov: np.ndarray | None, conds: dict[str, float],
                    unexcited: list[str], trans_src: str | None, rz_failed: bool, md_info: dict[str, Any],
                    inflation: dict[str, Any], n_rows: dict[str, int], cfg: LSQConfig, layout: str
                    ) -> tuple[str, str]:
    """Status and a message that says what happened and what to do (``failed`` / ``not_converged`` /
    ``converged``)."""
    axes = {"b_over_m": "translational (thrust)", "db_over_Jx": "roll", "db_over_Jy": "pitch", "k_over_Jz": "yaw"}
    for g, v in zip(("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz"), beta[:4]):
        if g in unexcited or (g == "b_over_m" and trans_src is None):
            continue
        if not (np.isfinite(v) and v > 0):
            hint = ("check the thrust curve that turned the motor outputs into commands (meta.thrust_curve) and the "
                    "frames (z up)" if g == "b_over_m" else
                    f"check that the rotor layout ({layout}) and the motor order match the vehicle: a '+' / 'X' "
                    "or motor-numbering mismatch flips or mixes the torques (pass layout= to the reader)")
            return "failed", (f"{g} came out {v:.4g}, not positive: the {axes[g]} equation does not fit the model "
                              f"F = b u^2 with these commands; {hint}")
    if theta_cov is None or not np.all(np.isfinite(theta[:4])) or not np.all(theta[:4] > 0):
        return "failed", ("the linear estimates could not be mapped to the five groups (torque groups not positive "
                          "and finite): the rotational data do not fit the model; check the layout and motor order")
    problems = []
    if trans_src is None:
        problems.append("no positions or velocities: b_over_m not determined (read a log with LOCAL_POSITION_NED / "
                        "POS / vehicle_local_position)")
    if unexcited:
        problems.append(f"no excitation of {', '.join(unexcited)}: those regressors are zero (no torque about that "
                        "axis, or no rotation about the other two); fly roll, pitch and yaw manoeuvres (steps, "
                        "doublets or a multisine) to determine the groups that depend on them")
    worst = max(conds, key=lambda k: conds[k]) if conds else None
    if worst is not None and conds[worst] > cfg.max_condition and worst not in unexcited:
        problems.append(f"normal equations of {worst} ill-conditioned (condition {conds[worst]:.3g} > "
                        f"{cfg.max_condition:g}): its torque and gyroscopic-coupling regressors are nearly collinear; "
                        "fly faster rotations about the other two axes")
    if rz_failed:
        problems.append("the gyroscopic-coupling estimates give no positive Jz_over_Jx (minimum-distance map did not "
                        "reach a valid value): Jz_over_Jx is withheld, the other groups stand")
    if problems:
        return "not_converged", "; ".join(problems)
    n_eq = sum(n_rows.values())
    factors = [max(i.get("sigma_factor_vs_white") or [1.0]) for i in inflation.values() if i]
    fac = max(factors) if factors else 1.0
    return "converged", (f"converged: {n_eq} equation windows, condition numbers <= "
                         f"{max(conds.values()):.3g}; sigma from the kernel-filtered measurement noise"
                         + (f", inflated up to x{fac:.2g} where the equation errors vary more than the noise explains"
                            if fac > 1.05 else ""))


def fit(
    flight: Flight,
    *,
    known: Mapping[str, float] | None = None,
    bounds: Mapping[str, tuple[float, float]] | None = None,
    initial: Mapping[str, float] | None = None,
    config: LSQConfig | None = None,
) -> IdentificationResult:
    """Equation-error least squares on a Flight's observations (x y z phi theta psi).

    Parameters
    ----------
    flight
        Uniformly sampled mission with normalised commands; the six outputs are read with
        :meth:`Flight.observations` (measurements when present, else states).
    known
        Physical anchors (e.g. ``{"m": 0.65, "d": 0.165}``): passed to :func:`make_result`, which derives the
        physical parameters they determine. They do not change the group estimates.
    bounds
        ``{name: (lo, hi)}``; bounds on the groups ``b_over_m``, ``db_over_Jx``, ``db_over_Jy``, ``k_over_Jz``,
        ``Jz_over_Jx`` are enforced (bounded least squares); bounds on physical parameters are checked after the
        fit (a warning when violated).
    initial
        Accepted for the common interface; only ``Jz_over_Jx`` (or a complete physical guess) seeds the
        minimum-distance step. Linear least squares needs no initial guess.
    config
        :class:`LSQConfig`.

    Returns
    -------
    IdentificationResult
        method "lsq"; ``states`` = free-run simulation from the first smoothed state; diagnostics hold the
        windows, noise, linear estimates and their covariance, condition numbers, residual RMS, inflation factors,
        the smoothed states (N, 12) and the free-run divergence time.

    Raises
    ------
    IdentificationError
        Too short, constant commands, NaN observations, rotor-speed inputs.
    ConfigError
        Unknown parameter names or bad bounds/config.
    """
    t0 = time.perf_counter()
    cfg = config if config is not None else LSQConfig()
    if not isinstance(cfg, LSQConfig):
        raise ConfigError(f"config must be an LSQConfig or None, got {type(cfg).__name__}")
    if not isinstance(flight, Flight):
        raise ConfigError(f"flight must be a quadflow Flight, got {type(flight).__name__}")
    prior = Prior.build(known, bounds, initial)
    where = flight.meta.source_file or flight.meta.mission or "<in-memory flight>"
    have = set(_observed(flight))
    if not all(c in have for c in _ANG):
        missing = [c for c in _ANG if c not in have]
        raise IdentificationError(
            f"flight {where!r} has no attitude data {missing} (observed channels: {sorted(have)}): least squares "
            "needs the Euler angles for the thrust direction and the rotational equations; read a log that holds "
            "ATTITUDE / ATT / vehicle_attitude (a simulated Flight: measure phi, theta, psi)")
    if all(c in have for c in _POS):
        trans_src = "positions"
    elif all(c in have for c in _VEL):
        trans_src = "velocities"
    else:
        trans_src = None
    trans_chans = _POS if trans_src == "positions" else (_VEL if trans_src == "velocities" else ())
    warnings = check_flight(flight, min_duration=1.0, channels=_ANG + trans_chans)
    model = model_for(flight, small_angle=cfg.small_angle)

    t = flight.t
    dt = flight.dt
    n = flight.n
    U = flight.U
    A6, sig_meta_a = flight.observations(_ANG)
    A6 = A6.copy()
    A6[:, 2] = np.unwrap(A6[:, 2])
    if trans_src is not None:
        T3, sig_meta_t = flight.observations(trans_chans)
    else:
        T3, sig_meta_t = np.zeros((n, 3)), np.zeros(3)
    est_t = noise_estimates(T3) if trans_src is not None else [None] * 3
    est_a = noise_estimates(A6)
    sig_meta = np.concatenate([sig_meta_t, sig_meta_a])
    sig_data = np.array([e.sigma if e is not None else 0.0 for e in est_t + est_a])
    sig = np.where(sig_meta > 0, sig_meta, np.nan_to_num(sig_data))
    names_used = list(trans_chans) + list(_ANG)
    off = 3 - len(trans_chans)  # entries 0..2 of sig belong to the translational channels (zeros when absent)
    noise_how = {}
    for jj, c in enumerate(names_used):
        j = jj + off
        if sig_meta[j] > 0:
            noise_how[c] = ("given in meta.noise" + (f" ({flight.meta.noise_method[c]})"
                                                     if c in flight.meta.noise_method else ""))
        else:
            noise_how[c] = "estimated here: " + (est_t + est_a)[j].method
    # positions for the smoothed states: measured, or the integral of the velocities (relative to the start)
    if trans_src == "velocities":
        P3 = np.vstack([np.zeros((1, 3)), np.cumsum(0.5 * (T3[1:] + T3[:-1]) * dt, axis=0)])
    else:
        P3 = T3
    Y = np.column_stack([P3, A6])
    sig_ang = float(np.max(sig[3:]))
    # the rule h = c (sigma^2 dt)^(1/5) is for positions; a velocity channel of sigma_v over ~1 s acts like
    # positions of sigma_v * 1 s (noise of int g v' ~ sigma_v sqrt(dt) h^-1/2 against h^-3/2 for y'')
    sig_pos = float(np.max(sig[:3]))
    win = choose_windows(sig_pos, sig_ang, dt, cfg, flight.duration)
    Jt = _samples(win["h_trans"], dt, 4)
    Jr = _samples(win["h_rot"], dt, 4)
    rows_t, rows_r = n - 2 * Jt, n - 2 * Jr
    if min(rows_t, rows_r) < cfg.min_rows:
        raise IdentificationError(
            f"flight {where!r}: {n} samples ({flight.duration:.2f} s) give {min(rows_t, rows_r)} equation windows "
            f"with kernel half-widths {win['h_trans']:.3f}/{win['h_rot']:.3f} s; at least {cfg.min_rows} are needed: "
            "use a longer airborne segment or smaller widths (LSQConfig(kernel_halfwidth_trans_s=..., "
            "kernel_halfwidth_rot_s=...))")

    # ---------------------------------------------------------------- smoothed states and regressors
    S_s = smooth_states(t, Y, win["smooth_window"], cfg.smooth_polyorder, model)
    S_mid = 0.5 * (S_s[:-1] + S_s[1:])  # interval midpoints (commands U[:-1] held over each)
    reg = _regressors(model, S_mid, U[:-1])
    S_t_mid = S_mid
    if win["smooth_window_trans"] != win["smooth_window"]:  # thrust direction R(alpha) e3: its own window
        S_t = smooth_states(t, Y, win["smooth_window_trans"], cfg.smooth_polyorder, model)
        S_t_mid = 0.5 * (S_t[:-1] + S_t[1:])
        reg["thrust"] = _regressors(model, S_t_mid, U[:-1])["thrust"]
    # rate products at the midpoints: average of the products at both ends (O(dt^2))
    reg_c_ends = _regressors(model, S_s, np.zeros_like(U))["coupling"]
    reg["coupling"] = 0.5 * (reg_c_ends[:-1] + reg_c_ends[1:])

    n_rows: dict[str, int] = {}
    conds: dict[str, float] = {}
    bound_active: list[str] = []
    resid_rms: dict[str, float] = {}
    inflation: dict[str, Any] = {}
    beta = np.zeros(7)
    cov = np.zeros((7, 7))
    dropped = np.zeros(7, dtype=bool)  # linear parameters whose regressor column was dropped (no excitation)
    unexcited: list[str] = []
    bnd = prior.bounds
    eiv_t = 0.0
    drag = None
    sgt = _sg_len(win["smooth_window_trans"], dt, cfg.smooth_polyorder, n)
    # ---------------------------------------------------------------- translational block: b/m (+ drag)
    c2t, c1t, wt = _kernel(Jt, dt)
    if trans_src is None:
        beta[0], cov[0, 0], dropped[0] = 1.0, _NO_INFO**2, True
        warnings.append("the flight has neither positions nor velocities: b_over_m is not determined (the torque "
                        "groups come from the attitude alone)")
    else:
        if trans_src == "positions":
            kern_t = c2t  # sum c2 y = int g y''
        else:  # -sum c1 vbar = int g v', vbar the interval means: one kernel on the samples
            kern_t = -0.5 * (np.concatenate([c1t, [0.0]]) + np.concatenate([[0.0], c1t]))
        wts = np.array([1.0 / s if s > 0 else 1.0 for s in sig[:3]])
        vel_mid = 0.5 * (S_s[:-1, 3:6] + S_s[1:, 3:6])
        Xw, Lw, sw = [], [], []
        for a in range(3):
            L = np.correlate(T3[:, a], kern_t, mode="valid")
            if a == 2:
                L = L + model.gravity * wt.sum()
            cols = [np.correlate(reg["thrust"][:, a], wt, mode="valid")]
            if cfg.drag:
                cols.append(-np.correlate(vel_mid[:, a], wt, mode="valid"))  # linear drag: v' = ... - c v
            Xw.append(wts[a] * np.column_stack(cols))
            Lw.append(wts[a] * L)
            sw.append(float(wts[a] * sig[a]))
        p_t = Xw[0].shape[1]
        lo_bm, hi_bm = bnd.get("b_over_m", (-np.inf, np.inf))
        lo = np.array([lo_bm] + [-np.inf] * (p_t - 1))
        hi = np.array([hi_bm] + [np.inf] * (p_t - 1))
        XA, LA = np.concatenate(Xw), np.concatenate(Lw)
        beta_t, act_bm = _solve_block(LA, XA, lo, hi)
        if act_bm:
            bound_active.append("b_over_m")
        es = [Lw[a] - Xw[a] @ beta_t for a in range(3)]
        Ai_t = _inv_scaled(XA.T @ XA)
        # errors in the thrust regressor: angle noise, smoothed, enters R(alpha) e3 (first order), seen through
        # the influence of each equation on b/m (row 0 of A^-1 X')
        infl_rows = [wts[a] * (Xw[a] @ Ai_t[:, 0]) for a in range(3)]
        eiv_t = _eiv_thrust(model, S_t_mid, U[:-1], infl_rows, wt, float(beta_t[0]), sig[3:6], sgt,
                            cfg.smooth_polyorder)
        eiv = np.zeros((p_t, p_t))
        eiv[0, 0] = eiv_t
        bw_t = cfg.hac_factor * (2 * Jt + sgt)
        cov_t, info_t = _block_cov(Xw, es, sw, kern_t, bw_t, eiv)
        beta[0], cov[0, 0] = beta_t[0], cov_t[0, 0]
        n_rows["b_over_m"] = int(XA.shape[0])
        conds["b_over_m"] = _cond_scaled(XA.T @ XA) if p_t > 1 else 1.0
        resid_rms["trans"] = float(np.sqrt(np.mean(np.concatenate(es) ** 2)))
        inflation["trans"] = info_t
        if cfg.drag:
            drag = {"value": float(beta_t[1]), "std": float(math.sqrt(max(cov_t[1, 1], 0.0))),
                    "unit": "1/s", "what": "linear drag per unit mass c/m in v' = (b/m) u^2 R e3 - g e3 - (c/m) v "
                                           "(nuisance: not part of the model; estimated so b/m is not biased by it)"}

    # ---------------------------------------------------------------- rotational blocks: (G_i, c_i)
    c2r, c1r, wr = _kernel(Jr, dt)
    ang = A6
    # w = alpha' + delta, delta = (M^-1 - I) alpha' from the smoothed series (zero for a small-angle model)
    win_n = _sg_len(win["smooth_window"], dt, cfg.smooth_polyorder, n)
    angd_s = savgol_filter(ang, win_n, cfg.smooth_polyorder, deriv=1, delta=dt, axis=0, mode="interp")
    delta = S_s[:, 9:12] - angd_s if not model.small_angle else np.zeros_like(angd_s)
    delta_mid = 0.5 * (delta[:-1] + delta[1:])
    gnames = ("db_over_Jx", "db_over_Jy", "k_over_Jz")
    Ls, Xs = [], []
    for i in range(3):
        Ls.append(np.correlate(ang[:, i], c2r, mode="valid") - np.correlate(delta_mid[:, i], c1r, mode="valid"))
        Xs.append(np.column_stack([np.correlate(reg["torque"][:, i], wr, mode="valid"),
                                   np.correlate(reg["coupling"][:, i], wr, mode="valid")]))
    # a regressor column with (numerically) no energy carries no information: it is dropped and its parameter
    # reported with an uninformative variance (make_result then withholds it as "not determined")
    col_scale = np.max([np.linalg.norm(X, axis=0) for X in Xs], axis=0)
    bw_r = cfg.hac_factor * (2 * Jr + win_n)
    for i in range(3):
        L, X = Ls[i], Xs[i]
        keep = np.linalg.norm(X, axis=0) > 1e-8 * np.maximum(col_scale, 1e-300)
        keep &= col_scale > 0
        idx_all = np.array([1 + i, 4 + i])
        if not keep[0]:
            unexcited.append(gnames[i])
        if not keep[1]:
            unexcited.append(f"c{i + 1}")
        dropped[idx_all[~keep]] = True
        lo, hi = bnd.get(gnames[i], (-np.inf, np.inf))
        b_i = np.array([1.0, 0.0])  # placeholders for dropped columns (uninformative variance below)
        C = np.diag([_NO_INFO**2, _NO_INFO**2])
        cond, info, res = math.inf, {}, L
        if keep.any():
            Xk = X[:, keep]
            bk, act = _solve_block(L, Xk, np.array([lo, -np.inf])[keep], np.array([hi, np.inf])[keep])
            if act:
                bound_active.append(gnames[i])
            cond = _cond_scaled(Xk.T @ Xk) if keep.all() else 1.0
            res = L - Xk @ bk
            Ck, info = _block_cov([Xk], [res], [float(sig[3 + i])], c2r, bw_r, None)
            b_i[keep] = bk
            C[np.ix_(keep, keep)] = Ck
        idx = tuple(idx_all.tolist())
        beta[list(idx)] = b_i
        cov[np.ix_(idx, idx)] = C
        conds[gnames[i]] = cond
        resid_rms[f"rot{i + 1}"] = float(np.sqrt(np.mean(res**2)))
        inflation[f"rot{i + 1}"] = info
        n_rows[gnames[i]] = int(len(L))

    # ---------------------------------------------------------------- map to the five groups
    rz0 = theta_from_prior(prior, np.array([np.nan] * 5))[4]
    theta, theta_cov, md_info = _to_groups(beta, cov, rz0, bnd.get("Jz_over_Jx"))
    rz_failed = False
    if theta_cov is not None and np.all(np.isfinite(theta[:4])) and not (np.isfinite(theta[4]) and theta[4] > 0):
        rz_failed = True  # the coupling gave no usable Jz/Jx: withheld, the other groups stand
        theta = theta.copy()
        theta[4] = 1.0
        theta_cov = theta_cov.copy()
        theta_cov[4, :] = 0.0
        theta_cov[:, 4] = 0.0
        theta_cov[4, 4] = _NO_INFO**2

    # ---------------------------------------------------------------- status and warnings
    status, message = _status_message(beta, theta, theta_cov, conds, unexcited, trans_src, rz_failed, md_info,
                                      inflation, n_rows, cfg, flight.meta.layout.name)
    for g, c in conds.items():
        if cfg.warn_condition < c <= cfg.max_condition:
            warnings.append(f"weak excitation of {g}: condition number {c:.3g} of its normal equations (torque and "
                            "gyroscopic-coupling regressors nearly collinear): fly faster rotations about the other "
                            "axes, or expect a large sigma")
    for g in bound_active:
        warnings.append(f"{g} estimate is at its bound")
    if md_info["rz_at_bound"]:
        warnings.append("Jz_over_Jx estimate is at its bound")
    if drag is not None and abs(drag["value"]) > 3.0 * drag["std"] and abs(drag["value"]) > cfg.drag_warn_per_s:
        warnings.append(f"the translational equations show linear drag c/m = {drag['value']:.3g} ± "
                        f"{drag['std']:.2g} 1/s, which the model lacks: least squares estimated it as a nuisance so "
                        "that b_over_m is not biased by it; identifiers using the drag-free model (EKF, PINN) may be")
    for name, info in inflation.items():
        r = info.get("hac_ratio_max") if info else None
        if r is not None and math.isfinite(r) and r > cfg.misfit_warn_ratio:
            what = "translational" if name == "trans" else f"rotational ({gnames[int(name[-1]) - 1]})"
            warnings.append(f"{what} equation errors vary {r:.3g} x more (in variance, at the kernel's time scales) "
                            "than the measurement noise explains (correlated noise, model error such as motor lag, "
                            "or errors in the smoothed regressors): sigma inflated accordingly")

    # ---------------------------------------------------------------- free run from the first smoothed state
    s0 = S_s[0].copy()
    if not cfg.free_run:
        Sf = S_s
    elif np.all(np.isfinite(theta)) and np.all(theta > 0) and not unexcited and not dropped[0] and not rz_failed:
        Sf = model.simulate(s0, U[:-1], dt, theta)
    else:
        Sf = np.full((n, 12), np.nan)
    div = _divergence_time(t, Sf, Y, cfg) if cfg.free_run else None
    if div is not None:
        warnings.append(f"free-run simulation of the identified model departs from the data after {div:.2f} s "
                        "(open-loop quadrotor; the states are a free-run prediction, not a filter estimate)")
    elapsed = time.perf_counter() - t0
    diagnostics: dict[str, Any] = {
        "windows_s": win,
        "kernel_samples": {"trans": 2 * Jt + 1, "rot": 2 * Jr + 1},
        "translational_data": trans_src or "none",
        "noise_meta": dict(zip(names_used, sig_meta[off:].tolist())),
        "noise_estimated": dict(zip(names_used, sig_data[off:].tolist())),
        "noise_used": dict(zip(names_used, sig[off:].tolist())),
        "noise_method": noise_how,
        "linear_names": list(LINEAR_NAMES),
        "linear_estimate": np.where(dropped, np.nan, beta).tolist(),  # NaN: not determined (dropped column)
        "linear_cov": cov.tolist(),
        "eiv_var_b_over_m": float(eiv_t),
        "drag": drag,
        "condition": conds,
        "n_equations": n_rows,
        "unexcited": unexcited,
        "residual_rms": resid_rms,
        "covariance_inflation": inflation,
        "covariance_method": COVARIANCE_METHOD,
        "min_distance": md_info,
        "smoothed_states": S_s,
        "states_kind": "free_run" if cfg.free_run else "smoothed",
        "free_run_divergence_s": div,
        "free_run_rms": _rms_err(Sf, Y) if cfg.free_run else None,
        "timing_s": {"fit": elapsed},
        "initial_use": "only as the Jz_over_Jx start of the minimum-distance step (linear LS needs no guess)",
    }
    res = make_result("lsq", flight, theta, theta_cov, Sf, known=prior.known, status=status, message=message,
                      diagnostics=diagnostics, warnings=warnings, elapsed_s=elapsed, config=cfg.to_dict(),
                      gravity=model.gravity, states_kind="free_run")
    extra = _check_param_bounds(res, prior.bounds)
    if extra:
        res = replace(res, warnings=tuple(dict.fromkeys(list(res.warnings) + extra)))
    if theta_cov is not None:
        # groups without any information (unexcited regressors) carry a placeholder through make_result (which
        # needs 5 positive numbers); the raw vector says NaN so that no caller mistakes it for an estimate
        sd = np.sqrt(np.clip(np.diag(theta_cov), 0.0, None))
        noinfo = sd > 1e3 * np.maximum(np.abs(theta), 1e-12)
        if noinfo.any():
            th_out = theta.copy()
            cov_out = theta_cov.copy()
            th_out[noinfo] = np.nan
            cov_out[noinfo, :] = np.nan
            cov_out[:, noinfo] = np.nan
            res = replace(res, theta=th_out, theta_cov=cov_out)
    return res


def _observed(flight: Flight) -> tuple[str, ...]:
    """The channels an identifier may fit (never a simulation's true states)."""
    if hasattr(flight, "observed_channels"):
        return tuple(flight.observed_channels())
    states = flight.available_states() if flight.meta.state_source == "autopilot_estimate" else ()
    return tuple(c for c in STATE_NAMES if c in flight.measurements.columns or c in states)


def _c_of(th: np.ndarray) -> np.ndarray:
    """(c1, c2, c3) from (Gx, Gy, rz): the model's own formulas (QuadModel.f)."""
    gx, gy, rz = th
    rho = gx / gy
    return np.array([rho - rz, (rz - 1.0) / rho, (1.0 - rho) / rz])


def _to_groups(beta: np.ndarray, cov: np.ndarray, rz_init: float, rz_bounds: tuple[float, float] | None
               ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Minimum-distance map of the 7 linear estimates to the 5 groups (weighted Gauss-Newton, log Jz/Jx).

    Minimises ``(h(theta) - beta)' C^-1 (h(theta) - beta)``, ``h = (bm, Gx, Gy, Gz, c1, c2, c3)(theta)``;
    covariance ``(H' C^-1 H)^-1`` (delta method).
    """
    bm, gx, gy, gz = beta[:4]
    c = beta[4:]
    rho = gx / gy if gy != 0 else 1.0
    if not (np.isfinite(rz_init) and rz_init > 0):
        cands = [rho - c[0], 1.0 + rho * c[1]]
        if abs(c[2]) > 1e-9:
            cands.append((1.0 - rho) / c[2])
        pos = [x for x in cands if np.isfinite(x) and x > 0]
        rz_init = float(np.median(pos)) if pos else 1.0
    lo, hi = rz_bounds if rz_bounds is not None else (1e-6, 1e6)
    lo = max(lo, 1e-6)
    # weights: regularised inverse of the (block-diagonal) covariance
    scale = np.sqrt(np.clip(np.diag(cov), 0, None))
    floor = 1e-12 * np.maximum(np.abs(beta), 1e-12)
    scale = np.maximum(scale, floor)
    Cn = cov / np.outer(scale, scale) + 1e-12 * np.eye(7)
    W = np.linalg.inv(Cn) / np.outer(scale, scale)

    def h(p):  # p = (bm, gx, gy, gz, log rz)
        return np.concatenate([p[:4], _c_of(np.array([p[1], p[2], math.exp(p[4])]))])

    def jac(p):
        Hm = np.zeros((7, 5))
        Hm[:4, :4] = np.eye(4)
        g1, g2, rz = p[1], p[2], math.exp(p[4])
        r = g1 / g2
        # dc/d(gx, gy, log rz)
        Hm[4, 1], Hm[4, 2], Hm[4, 4] = 1.0 / g2, -g1 / g2**2, -rz
        Hm[5, 1], Hm[5, 2], Hm[5, 4] = -(rz - 1.0) * g2 / g1**2, (rz - 1.0) / g1, rz / r
        Hm[6, 1], Hm[6, 2], Hm[6, 4] = -1.0 / (g2 * rz), g1 / (g2**2 * rz), -(1.0 - r) / rz
        return Hm

    p = np.array([bm, gx, gy, gz, math.log(min(max(rz_init, lo), hi))])
    ok = bool(np.all(np.isfinite(p)) and gx > 0 and gy > 0)
    at_bound = False
    it = 0
    if ok:
        for it in range(50):
            r = beta - h(p)
            Hm = jac(p)
            Fi = Hm.T @ W @ Hm
            step = np.linalg.lstsq(Fi, Hm.T @ W @ r, rcond=None)[0]
            # keep gx, gy positive
            lam = 1.0
            while lam > 1e-4 and (p[1] + lam * step[1] <= 0 or p[2] + lam * step[2] <= 0):
                lam *= 0.5
            p = p + lam * step
            p[4] = min(max(p[4], math.log(lo)), math.log(hi))
            if np.max(np.abs(lam * step) / np.maximum(np.abs(p), 1e-12)) < 1e-12:
                break
        at_bound = bool(p[4] <= math.log(lo) + 1e-12 or p[4] >= math.log(hi) - 1e-12) and rz_bounds is not None
        Hm = jac(p)
        cov_p = _inv_scaled(Hm.T @ W @ Hm)
        rz = math.exp(p[4])
        T = np.diag([1, 1, 1, 1, rz])  # d theta / d p
        theta = np.array([p[0], p[1], p[2], p[3], rz])
        theta_cov = T @ cov_p @ T
        chi2 = float((beta - h(p)) @ W @ (beta - h(p)))
    else:
        theta = np.array([bm, gx, gy, gz, np.nan])
        theta_cov = None
        chi2 = math.nan
    info = {"iterations": it + 1, "chi2": chi2, "dof": 2, "rz_start": float(rz_init), "rz_at_bound": at_bound}
    return theta, theta_cov, info


def _inv_scaled(F: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric PSD information matrix, scaled to unit diagonal first (entries span many decades:
    a plain pinv would truncate the small information of a weakly excited group to zero *variance*). A
    direction without information gets variance _NO_INFO**2."""
    dg = np.diag(F).copy()
    bad = ~(dg > 0)
    d = np.where(bad, 1.0, 1.0 / np.sqrt(np.where(bad, 1.0, dg)))
    Fs = F * np.outer(d, d)
    Fs[bad, :] = 0.0
    Fs[:, bad] = 0.0
    Fs[bad, bad] = 1.0
    C = np.linalg.pinv(Fs, rcond=1e-12, hermitian=True) * np.outer(d, d)
    C[bad, :] = 0.0
    C[:, bad] = 0.0
    C[bad, bad] = _NO_INFO**2
    return C


def _rms_err(Sf: np.ndarray, Y: np.ndarray) -> dict[str, float | None]:
    idx = [STATE_NAMES.index(c) for c in OUTPUT_NAMES]
    n = min(len(Sf), len(Y))
    with np.errstate(all="ignore"):
        e = Sf[:n, idx] - Y[:n]
        out = np.sqrt(np.mean(e**2, axis=0))
    return {c: (float(v) if np.isfinite(v) else None) for c, v in zip(OUTPUT_NAMES, out)}


def _divergence_time(t: np.ndarray, Sf: np.ndarray, Y: np.ndarray, cfg: LSQConfig) -> float | None:
    idx = [STATE_NAMES.index(c) for c in OUTPUT_NAMES]
    n = min(len(Sf), len(Y))
    with np.errstate(all="ignore"):
        e = np.abs(Sf[:n, idx] - Y[:n])
        bad = (e[:, :3] > cfg.divergence_pos_m).any(axis=1) | (e[:, 3:] > cfg.divergence_ang_rad).any(axis=1)
        bad |= ~np.isfinite(e).all(axis=1)
    if not bad.any():
        return None
    return float(t[int(np.argmax(bad))])


def _check_param_bounds(res: IdentificationResult, bounds: Mapping[str, tuple[float, float]]) -> list[str]:
    out = []
    for k, (lo, hi) in bounds.items():
        if k in GROUP_NAMES:
            continue
        e = res.params.get(k)
        if e is not None and e.value is not None and not (lo <= e.value <= hi):
            out.append(f"{k} = {e.value:.4g} lies outside its bounds ({lo:g}, {hi:g}); least squares does not "
                       "enforce bounds on physical parameters")
    return out
