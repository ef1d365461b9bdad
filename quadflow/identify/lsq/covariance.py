"""Solving one block of least-squares equations and its covariance (one job: estimate +- sigma of a block).

:func:`_solve_block` (bounded least squares), :func:`_block_cov` (the exact sandwich for kernel-filtered white
noise, raised where the residuals' own autocovariance shows more: see the package docstring), and the helpers
they use (:func:`_residual_meats`, :func:`_inv_scaled`, :func:`_cond_scaled`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ...numerics import autocovariance, bartlett_weights, cross_products
from .config import _NO_INFO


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
               eiv: np.ndarray | None, eiv_rss: float = 0.0) -> tuple[np.ndarray, dict[str, Any]]:
    """Covariance (p, p) of one block's least-squares estimate and how it was obtained.

    ``Xs[a]`` (rows, p), ``es[a]`` (rows,), ``sigs[a]``: the (weighted) regressors, residuals and white-noise sigma
    of each independent equation set; ``kern`` the kernel that maps the raw channel to the equations' left side.

    1. *Model part*: the exact sandwich for white measurement noise through the kernel, ``A^-1 (sum sigma^2 Z'Z)
       A^-1`` with ``Z = K'X`` (the overlap of neighbouring windows exactly accounted for), times the lag-0 ratio
       ``max(1, observed / predicted residual variance)``, plus the errors-in-variables term ``eiv`` (errors of the
       smoothed angles and of the commands; ``eiv_rss`` is the residual sum of squares those errors add in
       expectation, part of the prediction).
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
    pred += eiv_rss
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

