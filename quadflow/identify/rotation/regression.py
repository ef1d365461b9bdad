"""Regression of the rotational fit (one job: the estimators and their covariances): the spectral (fixed-regressor)
sandwich of the least-squares fit, Newey-West (HAC) sandwiches (2SLS, b/m), the joint covariance of gains,
gyroscopic coefficients, lag and delay, the lag/delay grid search with its
continuous refinement, and the closed-loop instruments with two-stage least squares (first-stage F, DWH)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import optimize, signal

from .config import RotationConfig
from .signals import _Signals, _spline


def _joint_cov(bp: Any, lag: float, delay: float, lmax: float, dmax: float, Rb: np.ndarray, design: Any,
               coefs: Sequence[np.ndarray], resid: Sequence[np.ndarray], yvar: np.ndarray,
               axes_search: Sequence[int], nper: int) -> tuple[np.ndarray, int, int] | None:
    """Sandwich covariance of all parameters ``[theta_r, c_r, theta_p, c_p, theta_y, c_y, lag, delay]`` of the
    weighted (1 / var(y) per axis, as the search cost) least squares, with the lag and delay columns of the Jacobian
    from central differences of the band-passed regressors; the meat is the spectral one of :func:`_spectral_meat`
    (the residuals' auto- and cross-covariances over the three axes). Returns ``(cov, kp, nper)``."""
    h = 1e-3
    l0, l1 = max(lag - h, 0.0), min(lag + h, lmax) if lmax > lag else lag + h
    d0, d1 = max(delay - h, 0.0), min(delay + h, dmax) if dmax > delay else delay + h
    dRl = (bp(l1, delay) - bp(l0, delay)) / (l1 - l0)
    dRd = (bp(lag, d1) - bp(lag, d0)) / (d1 - d0)
    kp = len(coefs[0])
    n, npar = Rb.shape[0], 3 * kp + 2
    H = np.zeros((npar, npar))
    Js, ws = [], []
    for ax in range(3):
        J = np.zeros((n, npar))
        J[:, ax * kp:(ax + 1) * kp] = design(Rb, ax)
        if ax in axes_search:
            J[:, -2] = coefs[ax][0] * dRl[:, ax + 1]
            J[:, -1] = coefs[ax][0] * dRd[:, ax + 1]
        w = 1.0 / float(yvar[ax])
        H += w * (J.T @ J)
        Js.append(J)
        ws.append(w)
    try:
        Hi = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None
    S = _spectral_meat(Js, np.column_stack(resid), np.array(ws), nper)
    return Hi @ S @ Hi, kp, nper


def _spectral_nper(n: int, fs: float, f_low: float) -> int:
    """Welch segment length of the residual spectra [samples]: two periods of the band's low edge (the residual's
    spectrum is shaped on the scale of the band), at most a quarter of the fit's samples, at least 16."""
    return int(max(16, min(n // 4, math.ceil(2.0 * fs / f_low))))


def _residual_covariances(E: np.ndarray, nper: int) -> np.ndarray:
    """``g[K + k, a, b] = E[e_a(t) e_b(t + k)]`` for ``k = -K..K`` (``K = nper // 2``) of the residual columns ``E``
    (n, m): the inverse transform of their Welch cross-spectra (Hann, ``nper``, half overlap), i.e. the sample
    cross-covariances under Welch's lag window."""
    m = E.shape[1]
    K = nper // 2
    g = np.zeros((2 * K + 1, m, m))
    for a in range(m):
        for b in range(m):
            _, P = signal.csd(E[:, a], E[:, b], fs=1.0, nperseg=nper, return_onesided=False, detrend="constant")
            c = np.real(np.fft.ifft(P))  # c[k] = E[e_a(t) e_b(t + k)], c[-k] the negative lags
            g[K:, a, b] = c[:K + 1]
            g[:K, a, b] = c[-K:]
    return g


def _spectral_meat(Js: Sequence[np.ndarray], E: np.ndarray, w: np.ndarray, nper: int) -> np.ndarray:
    """Covariance of the summed scores ``sum_t sum_a w_a J_a(t) e_a(t)`` given the regressors (Jacobians ``Js[a]``,
    (n, p)) and the residuals' covariances (:func:`_residual_covariances`):
    ``sum_ab w_a w_b sum_k g_ab(k) sum_t J_a(t)' J_b(t + k)``, made symmetric positive semi-definite.

    Why not Newey-West on the scores: the residual is mostly differentiated, band-passed gyro noise, whose spectrum
    rises with frequency and vanishes at zero, while the regressors sit at low frequencies; the scores' spectrum
    then dips at zero frequency, and a Bartlett window of a few tens of lags (the HAC bandwidth rule) smears the dip
    and overstates the variance (k/Jz: sigma 1.5 % against 1.1 % from 200 noise draws on one flight, lag and delay
    fixed; bench_sim_rotation). Here the regressors' products are exact and only the residual's covariance is
    estimated, so the lag window can span the residual's correlation. It assumes residuals independent of the
    regressors (noise, not feedback; the closed-loop case is biased anyway and is what the prediction gate and the
    2SLS diagnostics are for)."""
    g = _residual_covariances(E, nper)
    K = (len(g) - 1) // 2
    n, p = Js[0].shape
    S = np.zeros((p, p))
    for a, Ja in enumerate(Js):
        for b, Jb in enumerate(Js):
            wab = float(w[a] * w[b])
            acc = g[K, a, b] * (Ja.T @ Jb)
            for k in range(1, min(K, n - 1) + 1):
                acc += g[K + k, a, b] * (Ja[:-k].T @ Jb[k:]) + g[K - k, a, b] * (Ja[k:].T @ Jb[:-k])
            S += wab * acc
    S = 0.5 * (S + S.T)
    ev, U = np.linalg.eigh(S)
    return (U * np.clip(ev, 0.0, None)) @ U.T


def _spectral_cov(X: np.ndarray, e: np.ndarray, nper: int) -> np.ndarray:
    """Fixed-regressor sandwich ``(X'X)^-1 X' Cov(e) X (X'X)^-1`` of the LSQ coefficients of ``X`` (n, p), with
    ``Cov(e)`` from the residual's spectrum (:func:`_spectral_meat`)."""
    Qi = np.linalg.pinv(X.T @ X)
    return Qi @ _spectral_meat([X], e[:, None], np.ones(1), nper) @ Qi


def _hac_scores(G: np.ndarray, max_lag: int) -> tuple[np.ndarray, int]:
    """Newey-West (Bartlett) long-run covariance of the score rows ``G`` (n, p); the kernel length is twice the
    largest (over the columns) first lag where a column's autocorrelation falls below 0.05."""
    G = G - G.mean(axis=0)
    n = len(G)
    lim = max(1, min(max_lag, n // 5))
    Ls = []
    for g in G.T:
        var0 = float(g @ g)
        L = lim
        if var0 > 0:
            for lag in range(1, lim):
                if abs(float(g[lag:] @ g[:-lag]) / var0) < 0.05:
                    L = lag
                    break
        Ls.append(L)
    L = min(max(2 * max(Ls), 1), lim)
    S = G.T @ G
    for lag in range(1, L + 1):
        C = G[lag:].T @ G[:-lag]
        S += (1.0 - lag / (L + 1.0)) * (C + C.T)
    return S, L


def _hac_var(x: np.ndarray, e: np.ndarray, max_lag: int) -> tuple[float, int]:
    """Newey-West variance of the one-regressor LSQ slope; kernel length from the autocorrelation of x e."""
    V, L = _hac_cov(x[:, None], e, max_lag)
    return float(V[0, 0]), L


def _hac_cov(X: np.ndarray, e: np.ndarray, max_lag: int) -> tuple[np.ndarray, int]:
    """Newey-West (Bartlett) sandwich covariance of the LSQ coefficients of ``X`` (n, p) with residual ``e``."""
    S, L = _hac_scores(X * e[:, None], max_lag)
    Qi = np.linalg.pinv(X.T @ X)
    return Qi @ S @ Qi, L


def _gyro_products(w: np.ndarray) -> np.ndarray:
    """The gyroscopic regressors of the three axes: ``(w2 w3, w1 w3, w1 w2)`` (quadflow.model: ``w1' = gx tx +
    (Jy - Jz)/Jx w2 w3`` etc.)."""
    return np.column_stack([w[:, 1] * w[:, 2], w[:, 0] * w[:, 2], w[:, 0] * w[:, 1]])


def _search(costs: Mapping[str, Any], bp: Any, cfg: RotationConfig) -> dict[str, tuple[Any, ...]]:
    """Grid search of (lag, delay) for each named cost of the band-passed regressors (one filtering per grid point
    shared by all costs), then a continuous refinement (Nelder-Mead) of each from its best grid point (the grid
    step, 5 ms, is a quarter of a 50 Hz sample: off-grid truths otherwise bias the gains by several per cent through
    the lag/delay trade-off). Returns per cost ``(lag, delay, cost, lag_range, delay_range, info)``."""
    grids = {k: np.full((len(cfg.lags), len(cfg.delays)), np.inf) for k in costs}
    for i, lag in enumerate(cfg.lags):
        for j, dl in enumerate(cfg.delays):
            Rb = bp(lag, dl)
            for k, fn in costs.items():
                grids[k][i, j] = fn(Rb)
    lmax, dmax = float(max(cfg.lags)), float(max(cfg.delays))
    out: dict[str, tuple[Any, ...]] = {}
    for k, fn in costs.items():
        grid = grids[k]
        i0, j0 = np.unravel_index(int(np.argmin(grid)), grid.shape)
        lag, delay = float(cfg.lags[i0]), float(cfg.delays[j0])
        cmin = float(grid[i0, j0])
        near = grid <= cmin * 1.01
        lag_range = (float(np.array(cfg.lags)[near.any(axis=1)].min()),
                     float(np.array(cfg.lags)[near.any(axis=1)].max()))
        delay_range = (float(np.array(cfg.delays)[near.any(axis=0)].min()),
                       float(np.array(cfg.delays)[near.any(axis=0)].max()))
        info: dict[str, Any] = {"grid_lag_s": lag, "grid_delay_s": delay, "grid_cost": cmin}
        if cfg.refine:
            def f(z: np.ndarray, fn: Any = fn) -> float:
                return fn(bp(float(np.clip(z[0], 0.0, lmax)), float(np.clip(z[1], 0.0, dmax))))

            st = 0.5 * min(np.diff(sorted(set(cfg.lags))).min() if len(cfg.lags) > 1 else 0.005,
                           np.diff(sorted(set(cfg.delays))).min() if len(cfg.delays) > 1 else 0.005)
            z0 = np.array([lag, delay])
            simplex = np.array([z0, z0 + [st, 0.0], z0 + [0.0, st]])
            opt = optimize.minimize(f, z0, method="Nelder-Mead",
                                    options={"initial_simplex": simplex, "xatol": 1e-4, "fatol": 1e-7 * cmin,
                                             "maxfev": 120})
            if opt.fun < cmin:
                lag, delay = float(np.clip(opt.x[0], 0.0, lmax)), float(np.clip(opt.x[1], 0.0, dmax))
                cmin = float(opt.fun)
            info.update({"evaluations": int(opt.nfev), "cost": cmin})
        out[k] = (lag, delay, cmin, lag_range, delay_range, info)
    return out


@dataclass
class _Instruments:
    Z: list[np.ndarray]        # per axis (n_train, q_excluded): the excluded instruments
    Q: list[np.ndarray]        # per axis orthonormal basis of [excluded, included (gyroscopic product)]
    source: str


def _instruments(sg: _Signals, sos: np.ndarray, tr: slice, Pb: np.ndarray | None,
                 cfg: RotationConfig) -> _Instruments | None:
    """The excluded instruments per axis (package docstring, "Closed loop"): the logged rate set-point of the axis
    at the lags :attr:`RotationConfig.iv_sp_lags`, or, without set-points, the axis's torque regressor (lag and
    delay 0) lagged by :attr:`RotationConfig.iv_cmd_lags`; band-passed by the fit's filter. None when
    ``cfg.estimator == "ols"`` or no instrument is available."""
    if cfg.estimator == "ols":
        return None
    n = len(sg.t)
    if sg.rate_sp is not None and cfg.instruments.startswith("stream:"):
        base, lags, src = sg.rate_sp, cfg.iv_sp_lags, sg.rate_sp_source
        cols = (0, 1, 2)
    elif sg.rate_sp is not None and cfg.instruments in ("auto", "rate_sp"):
        base, lags, src = sg.rate_sp, cfg.iv_sp_lags, f"rate set-points ({sg.rate_sp_source})"
        cols = (0, 1, 2)
    elif cfg.instruments in ("auto", "lagged_commands"):
        base, lags, src = _spline(sg.tu, sg.Rc, sg.t)[:, 1:4], cfg.iv_cmd_lags, "torque regressors"
        cols = (0, 1, 2)
    else:
        return None
    src += " lagged " + ", ".join(f"{1e3 * v:.0f}" for v in lags) + " ms"
    idx = np.arange(n)
    Zs, Qs = [], []
    for ax in range(3):
        Zc = []
        for L in lags:
            k = int(round(L * sg.fs))
            x = base[np.clip(idx - k, 0, n - 1), cols[ax]]
            Zc.append(signal.sosfiltfilt(sos, x)[tr])
        Z = np.column_stack(Zc)
        full = np.column_stack([Z, Pb[:, ax]]) if Pb is not None else Z
        q, _ = np.linalg.qr(full / np.maximum(full.std(axis=0), 1e-300))
        Zs.append(Z)
        Qs.append(q)
    return _Instruments(Zs, Qs, src)


def _iv_cost(Rb: np.ndarray, ydat: np.ndarray, design: Any, ins: _Instruments, axes_search: Sequence[int]) -> float:
    """Two-stage least squares as least squares on the instrument-projected data (P = Q Q'): the normalised
    residual of P y on P X, summed over the axes (profiled over the gains: the IV criterion for lag and delay)."""
    cost = 0.0
    for ax in axes_search:
        Q = ins.Q[ax]
        X, y = design(Rb, ax), ydat[:, ax]
        qx, qy = Q.T @ X, Q.T @ y
        c, *_ = np.linalg.lstsq(qx, qy, rcond=None)
        cost += float(np.sum((qy - qx @ c) ** 2)) / max(float(qy @ qy), 1e-300)
    return cost


def _iv_fit(X: np.ndarray, y: np.ndarray, Z: np.ndarray, Q: np.ndarray, max_lag: int) -> dict[str, Any]:
    """2SLS of ``y`` on ``X`` (column 0 endogenous, the rest included instruments) with excluded instruments ``Z``
    (``Q``: orthonormal basis of ``[Z, X[:, 1:]]``): coefficients, Newey-West sandwich ``(Xh'X)^-1 S (X'Xh)^-1``
    with ``S`` the HAC long-run covariance of ``Xh e``; first stage (HAC-robust Wald F of the excluded instruments
    and their partial R^2); Durbin-Wu-Hausman by control function (HAC t of the first-stage residual added to the
    OLS regression)."""
    Xh = Q @ (Q.T @ X)
    A = Xh.T @ X
    c = np.linalg.solve(A, Xh.T @ y)
    e = y - X @ c
    S, L = _hac_scores(Xh * e[:, None], max_lag)
    Ai = np.linalg.inv(A)
    V = Ai @ S @ Ai.T
    # first stage: X0 on [Z, included]
    W = np.column_stack([Z, X[:, 1:]])
    pi, *_ = np.linalg.lstsq(W, X[:, 0], rcond=None)
    v = X[:, 0] - W @ pi
    Vp, _ = _hac_cov(W, v, max_lag)
    q = Z.shape[1]
    pz, Vz = pi[:q], Vp[:q, :q]
    try:
        F = float(pz @ np.linalg.solve(Vz, pz)) / q
    except np.linalg.LinAlgError:
        F = math.nan
    if X.shape[1] > 1:
        g, *_ = np.linalg.lstsq(X[:, 1:], X[:, 0], rcond=None)
        rss_r = float(np.sum((X[:, 0] - X[:, 1:] @ g) ** 2))
    else:
        rss_r = float(X[:, 0] @ X[:, 0])
    partial_r2 = 1.0 - float(v @ v) / max(rss_r, 1e-300)
    # Durbin-Wu-Hausman (control function): y on [X, v]; t of v's coefficient (HAC)
    Xc = np.column_stack([X, v])
    cc, *_ = np.linalg.lstsq(Xc, y, rcond=None)
    ec = y - Xc @ cc
    Vc, _ = _hac_cov(Xc, ec, max_lag)
    t_dwh = float(cc[-1] / math.sqrt(max(float(Vc[-1, -1]), 1e-300)))
    r2 = 1.0 - float(e @ e) / float(y @ y) if float(y @ y) > 0 else math.nan
    return {"coef": c, "cov": V, "resid": e, "hac_lags": L, "first_stage_F": F, "partial_r2": partial_r2,
            "n_instruments": q, "dwh_t": t_dwh, "r2_in_band": r2}

