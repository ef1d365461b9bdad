"""Output-error refinement of the rotational fit (one job: :func:`refine`, multiple shooting on the body rates,
started from the equation-error estimate; the method and the rule that chooses between the two stages are in
:mod:`quadflow.identify.rotation`).

Model: the equation-error fit's own, integrated. Per axis ``a`` (roll, pitch, yaw)::

    w_a(t) = w_a(t_s) + theta_a I_a(t; lag, delay) + g_a IP_a(t) + c_a (t - t_s)

with ``I`` the running integral of :func:`.signals._effective`'s regressors (:func:`.signals._integrated`: the same
spline reconstruction, delay and first-order-hold lag), ``IP`` that of the gyroscopic products of the fit's gyro
(:func:`.regression._gyro_products`), ``c`` the trim acceleration. The training part (the equation-error fit's,
edges left out) is cut into consecutive windows of :attr:`RotationConfig.oe_window_s`; each window's start rate is a
nuisance parameter (profiled out: model and gyro are demeaned per window, the variable-projection form, so that
the start never carries one noisy gyro sample into the whole window). Gyro and model go through the same
zero-phase low-pass at the band's upper edge (the "same band": the demeaning removes what the band's low edge
removes, offsets, on the window's scale). :func:`scipy.optimize.least_squares` (trust region, bounds on lag and
delay as the grid's) fits gains, gyroscopic coefficients, trims, lag and delay jointly, each axis weighted by
the inverse RMS of its residual at the start; the linear parameters' Jacobian is exact, lag's and delay's are
central differences.

Sigma: sandwich ``H^-1 S H^-1`` with ``H = J'J`` and a window-cluster meat: ``S = G/(G-1) sum_k [s_k s_k' +
(s_k s_{k+1}' + s_{k+1} s_k') / 2]``, ``s_k`` the score (``J' e``) of window ``k`` over the three axes (Bartlett
weight on the neighbour, whose low-passed residual is correlated across the boundary). Within a window the
residuals' correlation (low-passed gyro noise, integrated model error) is taken as it is; windows further apart
are assumed independent.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import optimize, signal

from .config import AXES, RotationConfig
from .signals import _fit_gyro, _integrated, _Signals

_H = 1e-4
"""Step of the lag/delay central differences [s]."""


def _windows(start: int, stop: int, fs: float, cfg: RotationConfig) -> np.ndarray:
    """Sample indices (K, L) of the consecutive windows in ``[start, stop)``."""
    L = max(4, int(round(cfg.oe_window_s * fs)))
    K = (stop - start) // L
    if K < 8:
        raise ValueError(f"too few output-error windows ({K} of {L / fs:.2g} s)")
    return start + np.arange(K * L).reshape(K, L)


def _demean(x: np.ndarray) -> np.ndarray:
    return x - x.mean(axis=1, keepdims=True)


def refine(sg: _Signals, sos_lp: np.ndarray, start: int, stop: int, P: np.ndarray, theta0: Sequence[float],
           gyro0: Sequence[float] | np.ndarray, trim0: Sequence[float] | np.ndarray, lag0: float, delay0: float,
           lmax: float, dmax: float, cfg: RotationConfig) -> dict[str, Any]:
    """Output-error least squares on ``[start, stop)`` of the grid (module docstring) from the equation-error
    estimate (``theta0`` gains, ``gyro0`` gyroscopic coefficients, ``trim0`` trim accelerations [rad/s^2], lag and
    delay [s]); ``P`` (n, 3) the gyroscopic products, ``sos_lp`` the low-pass. Returns the estimates with sigmas,
    the covariance (order: gains, gyroscopic coefficients, trims, lag, delay), ``converged`` and the optimiser's
    message; raises ValueError when the training part holds too few windows."""
    idx = _windows(start, stop, sg.fs, cfg)
    K = idx.shape[0]
    tt = sg.t - sg.t[0]
    IP = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (P[1:] + P[:-1]), axis=0) / sg.fs])

    def lp(x: np.ndarray) -> np.ndarray:
        return np.asarray(signal.sosfiltfilt(sos_lp, x, axis=0))

    y = _demean(lp(_fit_gyro(sg))[idx])                                   # (K, L, 3)
    IPd = _demean(lp(IP)[idx])
    Td = _demean(lp(tt)[idx])                                             # (K, L)
    cache: dict[tuple[float, float], np.ndarray] = {}

    def Id(lag: float, delay: float) -> np.ndarray:
        key = (lag, delay)
        if key not in cache:
            if len(cache) > 64:
                cache.clear()
            cache[key] = _demean(lp(_integrated(sg, lag, delay)[:, 1:4])[idx])
        return cache[key]

    def model(x: np.ndarray) -> np.ndarray:
        return x[0:3] * Id(float(x[9]), float(x[10])) + x[3:6] * IPd + x[6:9] * Td[..., None]

    x0 = np.array([*theta0, *gyro0, *trim0, lag0, delay0], dtype=float)
    if not cfg.gyroscopic:
        x0[3:6] = 0.0
    lb = np.array([-np.inf] * 9 + [0.0, 0.0])
    ub = np.array([np.inf] * 9 + [lmax, dmax])
    x0[9:] = np.clip(x0[9:], lb[9:], ub[9:])
    e0 = y - model(x0)
    wgt = 1.0 / np.maximum(np.sqrt(np.mean(e0 ** 2, axis=(0, 1))), 1e-300)

    def fun(x: np.ndarray) -> np.ndarray:
        return np.ravel((y - model(x)) * wgt)

    def diff(x: np.ndarray, j: int) -> np.ndarray:
        lo, hi = max(float(x[j]) - _H, lb[j]), min(float(x[j]) + _H, ub[j])
        a, b = x.copy(), x.copy()
        a[j], b[j] = lo, hi
        return (Id(float(b[9]), float(b[10])) - Id(float(a[9]), float(a[10]))) / (hi - lo) * x[0:3]

    def jac(x: np.ndarray) -> np.ndarray:
        J = np.zeros((K, idx.shape[1], 3, 11))
        I0 = Id(float(x[9]), float(x[10]))
        for a in range(3):
            J[:, :, a, a] = -I0[..., a]
            J[:, :, a, 3 + a] = -IPd[..., a]
            J[:, :, a, 6 + a] = -Td
        J[..., 9] = -diff(x, 9)
        J[..., 10] = -diff(x, 10)
        J *= wgt[None, None, :, None]
        return J.reshape(-1, 11)

    free = np.array([j for j in range(11) if cfg.gyroscopic or not 3 <= j < 6])  # gyroscopic off: g fixed at 0

    def full(z: np.ndarray) -> np.ndarray:
        x = x0.copy()
        x[free] = z
        return x

    def fun_free(z: np.ndarray) -> np.ndarray:
        return fun(full(z))

    def jac_free(z: np.ndarray) -> np.ndarray:
        return jac(full(z))[:, free]

    opt = optimize.least_squares(fun_free, x0[free], jac=jac_free,
                                 bounds=(lb[free], ub[free]), method="trf", x_scale="jac",
                                 max_nfev=cfg.oe_max_nfev, xtol=1e-10, ftol=1e-10)
    x = full(opt.x)
    e = fun(x).reshape(K, -1)
    J = jac(x)[:, free]
    p = len(free)
    s = np.einsum("kmp,km->kp", J.reshape(K, -1, p), e)                   # window scores (K, p)
    S = s.T @ s + 0.5 * (s[1:].T @ s[:-1] + s[:-1].T @ s[1:])
    S *= K / max(K - 1, 1)
    V = np.zeros((11, 11))
    try:
        Hi = np.linalg.inv(J.T @ J)
        V[np.ix_(free, free)] = Hi @ S @ Hi
    except np.linalg.LinAlgError:
        V[np.ix_(free, free)] = np.nan
    sd = np.sqrt(np.clip(np.diag(V), 0.0, None))
    sd[~np.isfinite(np.diag(V))] = math.nan
    ok = bool(opt.success and opt.status > 0 and np.all(np.isfinite(x)) and np.all(x[0:3] > 0)
              and np.all(np.isfinite(sd)) and np.all(sd[0:3] > 0))
    cost0 = float(np.sum((e0 * wgt) ** 2))
    axes = {nm: {"value": float(x[i]), "std": float(sd[i]), "gyroscopic_coef": float(x[3 + i]),
                 "gyroscopic_coef_std": float(sd[3 + i]), "trim": float(x[6 + i]), "trim_std": float(sd[6 + i]),
                 "start_value": float(x0[i]), "rms_residual_rate": float(np.sqrt(np.mean(e[:, i::3] ** 2)) / wgt[i])}
            for i, nm in enumerate(AXES)}
    return {"converged": ok, "message": str(opt.message), "status": int(opt.status), "nfev": int(opt.nfev),
            "axes": axes, "lag_s": float(x[9]), "delay_s": float(x[10]), "lag_std_s": float(sd[9]),
            "delay_std_s": float(sd[10]), "corr_lag_delay": float(V[9, 10] / max(sd[9] * sd[10], 1e-300)),
            "start": {"lag_s": float(x0[9]), "delay_s": float(x0[10])}, "cost_start": cost0,
            "cost": float(2.0 * opt.cost), "windows": int(K), "window_s": float(idx.shape[1] / sg.fs),
            "cov": V.tolist(), "trim_torque": [float(v) for v in x[6:9]], "gyro_coef": [float(v) for v in x[3:6]]}
