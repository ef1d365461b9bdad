"""Numerical helpers shared by the identifiers, the metrics and the log readers (no I/O, no plotting).

- :func:`noise_estimates` / :func:`estimate_noise`: measurement-noise sigma per channel from the robust scale of
  its differences, with floors and labels for smooth, quantised, held and constant channels;
- :func:`whiteness_test`, :func:`effective_sample_size`, :func:`correlation_inflation`, :func:`hac_meat`,
  :func:`sandwich_covariance`: residual whiteness and covariances that account for correlated errors (all
  identifiers);
- :func:`window_rule`: the ``h = c (sigma^2 dt)^(1/5)`` width rule behind the LSQ kernels and smoothing windows;
- :func:`smooth_states`: the 12-state trajectory from the six outputs by Savitzky-Golay smoothing.

(Named ``numerics`` rather than ``signal`` so that it can never shadow the standard library's :mod:`signal`.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import savgol_filter

from .errors import IdentificationError
from .model import QuadModel

SMOOTH_COEF = 4.5
"""Default ``c`` of the smoothing window rule (``window = 2 c (sigma_ang^2 dt)^(1/5)``), tuned with the LSQ."""
H_MIN_S = 0.05
"""Default lower clip [s] of the automatic half-widths."""
H_MAX_S = 2.0
"""Default upper clip [s] of the automatic half-widths."""


# ====================================================================== noise estimation
_D_NORM = {k: math.comb(2 * k, k) for k in range(1, 9)}
"""Variance of the k-th difference of unit white noise: C(2k, k) (2, 6, 20, 70, 252, 924, ...)."""
NOISE_MAX_ORDER = 6
"""Highest difference order tried by :func:`noise_estimates` before a channel is called smooth."""
NOISE_LEVEL_RATIO = 0.8
"""``s_{k+1} / s_k`` at or above which the difference-order ladder has levelled off (white noise reached)."""
HELD_FRACTION = 0.5
"""Fraction of samples repeating the previous value above which a channel counts as held (slower updates)."""
RESOLUTION_MARGIN = 3.0
"""A white-noise level within this factor of the resolution floor is rounding, not measurement noise."""


@dataclass(frozen=True)
class NoiseEstimate:
    """How one channel's noise sigma was obtained (:func:`noise_estimates`).

    Attributes
    ----------
    sigma
        The estimate [channel unit]: what :func:`estimate_noise` returns. NaN with fewer than 5 samples.
    kind
        ``"white"`` (the difference-order ladder levelled off: white noise at ``sigma``), ``"coloured"`` (levelled
        off, but the differences are autocorrelated unlike white noise: correlated noise or motion; ``sigma`` is
        uncertain), ``"smooth"`` (no
        white noise above the motion's own differences: ``sigma`` is the resolution floor, the channel's
        errors, if any, are correlated and not measurable from it alone), ``"quantised"`` (rounding
        dominates: ``sigma = step / sqrt(12)``), ``"held"`` (values repeat: estimated on the updates),
        ``"constant"`` (no change at all: the floor) or ``"short"``.
    method
        One line for reports and ``FlightMeta.noise_method``, e.g. ``"third differences (white)"``,
        ``"floor: float32 resolution, channel smooth (...)"``, ``"rounding: 0.01 step"``.
    order
        Difference order the value came from (0 when it is a floor).
    ladder
        Robust scale ``s_k = 1.4826 MAD(diff^k) / sqrt(C(2k, k))`` for k = 1..6 (white noise: all equal sigma;
        smooth motion: falling with k).
    floor
        Resolution floor [channel unit]: ``max(ulp / sqrt(12), step / sqrt(12))`` (ulp of float32 when every
        value is a float32, else of float64, at the channel's largest magnitude; ``step`` the quantisation step).
    step
        Detected quantisation step (0 when the values are not on a grid).
    held_fraction
        Fraction of samples equal to the previous one.
    white_bound
        Upper bound of any white noise on the channel: the smallest ``s_k`` of the ladder.
    n
        Samples used.
    """

    sigma: float
    kind: str
    method: str
    order: int = 0
    ladder: tuple[float, ...] = ()
    floor: float = 0.0
    step: float = 0.0
    held_fraction: float = 0.0
    white_bound: float = math.nan
    n: int = 0

    @property
    def is_white(self) -> bool:
        """True when ``sigma`` is a white-noise level measured on the data (not a floor, a rounding or a bound)."""
        return self.kind == "white"


def _robust_scale(d: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(d - np.median(d))))


def _diff_ladder(y: np.ndarray, max_order: int = NOISE_MAX_ORDER) -> list[float]:
    """``s_k`` for k = 1..max_order (as many as the length allows; at least 2 differences each)."""
    out = []
    d = y
    for k in range(1, max_order + 1):
        d = np.diff(d)
        if d.size < 3:
            break
        out.append(_robust_scale(d) / math.sqrt(_D_NORM[k]))
    return out


def _quantum(steps: np.ndarray, ulp: float) -> float:
    """The grid step of a channel whose changes ``steps`` (> 0) are integer multiples of one step, else 0.

    The candidate is the smallest change; it is accepted when at least 95 % of the changes lie within 5 % of
    an integer multiple of it, it is well above the floating-point resolution (> 4 ulp) and the changes are
    not spread over more than 10^4 steps (continuous data have arbitrary small changes)."""
    if steps.size < 3:
        return 0.0
    q = float(np.min(steps))
    if not q > 4.0 * ulp:
        return 0.0
    r = steps / q
    if float(np.median(r)) > 1e4:
        return 0.0
    frac = np.abs(r - np.rint(r))
    return q if float(np.mean(frac < 0.05)) >= 0.95 else 0.0


def _fmt(x: float) -> str:
    return f"{x:.3g}"


def _lag1_check(y: np.ndarray, order: int) -> tuple[float, float, float]:
    """Lag-1 autocorrelation of the ``order``-th differences of ``y`` (clipped at 5 robust sigmas), the value for
    white noise ``-k / (k + 1)`` and the tolerance ``5 x 0.46 / sqrt(n)`` (0.46 / sqrt(n): its spread for white
    noise, measured; an AR(1) noise of coefficient 0.9 gives -0.667 instead of -0.75 at k = 3)."""
    d = np.diff(y, order)
    sc = _robust_scale(d)
    if not sc > 0 or d.size < 10:
        return -1.0, 0.0, math.inf
    d = np.clip(d - np.median(d), -5 * sc, 5 * sc)
    r1 = float(np.dot(d[:-1], d[1:]) / np.dot(d, d))
    return r1, -order / (order + 1.0), 5.0 * 0.46 / math.sqrt(d.size)


def _noise_one(y: np.ndarray, *, held_ok: bool = True) -> NoiseEstimate:
    y = np.asarray(y, dtype=np.float64)
    y = y[np.isfinite(y)]
    n = int(y.size)
    if n < 5:
        return NoiseEstimate(math.nan, "short", f"too few samples ({n} < 5): no estimate", n=n)
    mag = float(np.max(np.abs(y)))
    is32 = bool(np.all(y.astype(np.float32).astype(np.float64) == y))
    ulp = float(np.spacing(np.float32(mag))) if is32 else float(np.spacing(mag))
    res_name = "float32 resolution" if is32 else "float64 resolution"
    res_floor = ulp / math.sqrt(12.0)
    d1 = np.diff(y)
    moving = d1 != 0.0
    held = 1.0 - float(np.mean(moving))
    if not moving.any():
        return NoiseEstimate(res_floor, "constant", f"floor: {res_name}, channel constant ({n} equal samples)",
                             floor=res_floor, held_fraction=held, white_bound=0.0, n=n)
    q = _quantum(np.abs(d1[moving]), ulp)
    floor = max(res_floor, q / math.sqrt(12.0))
    ladder = _diff_ladder(y)
    s3 = ladder[2] if len(ladder) >= 3 else (ladder[-1] if ladder else math.nan)
    bound = float(min(ladder)) if ladder else math.nan
    common: dict[str, Any] = dict(ladder=tuple(ladder), floor=floor, step=q, held_fraction=held, white_bound=bound, n=n)
    # rounding dominates: a quantised channel whose third-difference scale does not exceed its step
    if q > 0 and not s3 > q:
        return NoiseEstimate(floor, "quantised", f"rounding: {_fmt(q)} step (third-difference scale {_fmt(s3)} "
                             "is not above the step)", **common)
    # held: most samples repeat the previous value (updated more slowly than logged): use the updates only
    if held_ok and held > HELD_FRACTION:
        upd = y[np.concatenate([[True], moving])]
        inner = _noise_one(upd, held_ok=False)
        sig = inner.sigma if math.isfinite(inner.sigma) else floor
        sig = max(sig, floor)
        return NoiseEstimate(sig, "held", f"held: {held:.0%} of samples repeat the previous value; from the "
                             f"{upd.size} updates: {inner.method}", order=inner.order, **common)
    # difference-order ladder: white noise gives s_k = sigma for every k, smooth motion falls with k
    order = 0
    if len(ladder) < 4:
        order = len(ladder) if ladder else 0
    else:
        for k in range(3, len(ladder)):  # k is the order (1-based) of ladder[k - 1]
            if ladder[k] >= NOISE_LEVEL_RATIO * ladder[k - 1]:
                order = k
                break
    names = {3: "third", 4: "fourth", 5: "fifth", 6: "sixth", 2: "second", 1: "first"}
    what = res_name if q == 0 else f"{_fmt(q)} step"
    if order:
        sig = float(ladder[order - 1])
        if order == 3:
            method = "third differences (white)"
        else:
            method = (f"{names.get(order, str(order) + 'th')} differences (white; lower orders include motion: "
                      f"third-difference scale {_fmt(s3)})")
        if sig > RESOLUTION_MARGIN * floor:
            r1, expected, tol = _lag1_check(y, order)
            if r1 > expected + tol:
                return NoiseEstimate(sig, "coloured", f"{names.get(order, str(order) + 'th')} differences, not white "
                                     f"(their lag-1 autocorrelation {r1:+.3f}, white noise gives {expected:+.3f}: "
                                     "correlated noise or motion in the differences; sigma uncertain)",
                                     order=order, **common)
            return NoiseEstimate(sig, "white", method, order=order, **common)
        if order == 3:  # white, but at the resolution: rounding of the stored values
            return NoiseEstimate(max(sig, floor), "white", f"floor: {what} ({_fmt(floor)}); third differences "
                                 f"give {_fmt(sig)}, white noise at the resolution of the values", order=order,
                                 **common)
        # the ladder levelled only at the resolution: a smooth channel whose rounding is its only white part
    return NoiseEstimate(floor, "smooth", f"floor: {what}, channel smooth (differences of order 3 to "
                         f"{len(ladder)} fall from {_fmt(s3)} to {_fmt(ladder[-1])}: no white noise above the "
                         "resolution; the errors of a smoothed or filtered channel are correlated and not "
                         "measured from it alone)", **common)


def noise_estimates(y: np.ndarray) -> list[NoiseEstimate]:
    """Noise of each column of ``y`` (N, k) (or (N,)) with how it was obtained (:class:`NoiseEstimate`).

    Robust to what autopilot estimates are (DESIGN.md §8: the noise comes from the data):

    - **white noise**: the robust scale of the k-th differences, ``s_k = 1.4826 MAD(diff^k y) / sqrt(C(2k, k))``,
      equals sigma for every k (third differences remove motion up to a quadratic); motion leaking in (low
      sample rates) makes the low orders larger, so the lowest order ``k >= 3`` at which the ladder levels off
      (``s_{k+1} >= 0.8 s_k``) is used;
    - **smooth or filtered** channels (an autopilot's velocity estimate): the ladder keeps falling up to order 6
      (each difference multiplies the motion by ~ omega dt): no white noise is measurable, sigma is the resolution
      floor and the label says so (never a tiny "white" value);
    - **quantised** channels (values on a grid of step q, e.g. centidegrees or 10 mV): when the third-difference
      scale does not exceed q, rounding dominates and sigma is ``q / sqrt(12)``;
    - **held** channels (most samples repeat the previous value: updated more slowly than logged): estimated on
      the sequence of updates;
    - **constant** channels: the floor;
    - a levelled-off ladder whose differences are autocorrelated unlike white noise's (lag-1 ``-k/(k+1)``) is
      labelled ``coloured`` (correlated noise, e.g. an exponentially filtered estimate, or motion): sigma from the
      ladder, uncertain. Noise filtered by a first-order low-pass is white at high frequency and only weakly
      detectable from the channel alone; identifiers must still check their residuals (:func:`whiteness_test`).

    The floor is ``ulp / sqrt(12)`` of the channel's largest magnitude (float32 when every value is a float32,
    as in MAVLink, DataFlash and ULog fields) or ``q / sqrt(12)``; no sigma is below it. NaN values are ignored;
    fewer than 5 samples: NaN.
    """
    y = np.asarray(y, dtype=np.float64)
    if y.ndim == 1:
        y = y.reshape(-1, 1)
    return [_noise_one(y[:, j]) for j in range(y.shape[1])]


def estimate_noise(y: np.ndarray) -> np.ndarray:
    """Noise sigma (k,) of each column of ``y`` (N, k) [same unit as ``y``]: :func:`noise_estimates` ``.sigma``.

    White noise of sigma gives third differences of variance 20 sigma^2 (a robust scale keeps manoeuvres from
    dominating); channels that are smooth, quantised, held or constant get the floor of their resolution instead
    of a collapsed value (the labels: :func:`noise_estimates`). Fewer than 5 samples: NaN.
    """
    return np.array([e.sigma for e in noise_estimates(y)], dtype=np.float64)


# ====================================================================== correlated errors
@dataclass(frozen=True)
class WhitenessTest:
    """Result of :func:`whiteness_test` on one residual series.

    ``acf`` (lags 1..max_lag) autocorrelation; ``q``/``p_value`` the Ljung-Box statistic and its chi-square
    p-value on ``dof`` degrees of freedom; ``white`` = ``p_value >= alpha``; ``n_eff`` the effective sample size
    ``n / (1 + 2 sum_k rho_k)`` (sum over the lags up to the first non-positive autocorrelation, Geyer's initial
    positive sequence, at most ``max_lag``); ``inflation`` = ``sqrt(n / n_eff)`` >= 1, the factor by which a
    standard deviation computed as if the residuals were white is too small (for a mean; for a regression
    coefficient use :func:`correlation_inflation`).
    """

    n: int
    acf: np.ndarray
    q: float
    dof: int
    p_value: float
    alpha: float
    white: bool
    n_eff: float
    inflation: float

    def describe(self) -> str:
        verdict = "white" if self.white else "not white"
        return (f"{verdict} (Ljung-Box Q {self.q:.1f} on {self.dof} lags, p {self.p_value:.2g}; lag-1 "
                f"autocorrelation {self.acf[0]:+.2f}; n_eff {self.n_eff:.0f} of {self.n}, sigma x{self.inflation:.2f})")


def autocorrelation(r: np.ndarray, max_lag: int, *, demean: bool = True) -> np.ndarray:
    """Sample autocorrelation (max_lag,) of ``r`` (n,) at lags 1..max_lag (biased estimator, FFT)."""
    r = np.asarray(r, dtype=np.float64).reshape(-1)
    r = r[np.isfinite(r)]
    if demean:
        r = r - r.mean()
    g = autocovariance(r, max_lag)
    return g[1:] / g[0] if g[0] > 0 else np.zeros(max_lag)


def autocovariance(r: np.ndarray, max_lag: int) -> np.ndarray:
    """``g_l = (1/n) sum_k r_k r_{k+l}`` (max_lag + 1,) for l = 0..max_lag (not demeaned; zero beyond n - 1)."""
    r = np.asarray(r, dtype=np.float64).reshape(-1)
    n = r.size
    out = np.zeros(max_lag + 1)
    if n == 0:
        return out
    m = min(max_lag, n - 1)
    nfft = 1 << int(math.ceil(math.log2(max(2 * n, 2))))
    f = np.fft.rfft(r, nfft)
    ac = np.fft.irfft(f * np.conj(f), nfft)[: m + 1]
    out[: m + 1] = ac / n
    return out


def cross_products(X: np.ndarray, max_lag: int) -> np.ndarray:
    """``S_l = sum_k x_k x_{k+l}'`` (max_lag + 1, p, p) of the rows of ``X`` (n, p), l = 0..max_lag (FFT)."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim == 1:
        X = X[:, None]
    n, p = X.shape
    out = np.zeros((max_lag + 1, p, p))
    if n == 0:
        return out
    m = min(max_lag, n - 1)
    nfft = 1 << int(math.ceil(math.log2(max(2 * n, 2))))
    F = np.fft.rfft(X, nfft, axis=0)
    for i in range(p):
        for j in range(p):
            # sum_k x_{k,i} x_{k+l,j}
            c = np.fft.irfft(np.conj(F[:, i]) * F[:, j], nfft)[: m + 1]
            out[: m + 1, i, j] = c
    return out


def _chi2_sf(q: float, dof: int) -> float:
    from scipy.stats import chi2

    return float(chi2.sf(q, dof))


def whiteness_test(r: np.ndarray, max_lag: int | None = None, *, alpha: float = 0.05, fitted: int = 0
                   ) -> WhitenessTest:
    """Ljung-Box test of ``r`` (n,) for whiteness, with the effective sample size and a sigma inflation factor.

    ``Q = n (n + 2) sum_{k=1}^{h} rho_k^2 / (n - k)`` is chi-square with ``h - fitted`` degrees of freedom for
    white residuals (``fitted``: ARMA-type parameters fitted to them, usually 0); ``h = max_lag`` (default
    ``min(20, n // 5)``). NaNs are dropped; at least 10 samples. Usable by every identifier on its residuals
    (equation errors, innovations, data residuals); see :class:`WhitenessTest` for the fields.
    """
    r = np.asarray(r, dtype=np.float64).reshape(-1)
    r = r[np.isfinite(r)]
    n = int(r.size)
    if n < 10:
        raise ValueError(f"whiteness_test needs at least 10 finite residuals, got {n}")
    h = int(max_lag) if max_lag is not None else min(20, n // 5)
    h = max(1, min(h, n - 2))
    rho = autocorrelation(r, h)
    k = np.arange(1, h + 1)
    q = float(n * (n + 2) * np.sum(rho * rho / (n - k)))
    dof = max(1, h - int(fitted))
    p = _chi2_sf(q, dof)
    n_eff = effective_sample_size(r, h, rho=rho)
    return WhitenessTest(n=n, acf=rho, q=q, dof=dof, p_value=p, alpha=float(alpha), white=bool(p >= alpha),
                         n_eff=n_eff, inflation=float(math.sqrt(n / n_eff)))


def _geyer_cutoff(rho: np.ndarray) -> int:
    """Number of leading lags in Geyer's initial positive sequence: pairs ``rho_k + rho_{k+1}`` (k = 1, 3, ...)
    are summed while positive."""
    k = 0
    while k + 1 < rho.size and rho[k] + rho[k + 1] > 0:
        k += 2
    return k


def effective_sample_size(r: np.ndarray, max_lag: int | None = None, *, rho: np.ndarray | None = None) -> float:
    """``n_eff = n / (1 + 2 sum_{k=1}^{K} rho_k)`` of a series ``r`` (n,), at most n.

    The sum runs over Geyer's initial positive sequence of autocorrelations (pairs of adjacent lags while their
    sum is positive), at most ``max_lag`` lags (default ``n // 4``); negative sums never raise n_eff above n."""
    r = np.asarray(r, dtype=np.float64).reshape(-1)
    r = r[np.isfinite(r)]
    n = int(r.size)
    if n < 4:
        return float(n)
    h = int(max_lag) if max_lag is not None else max(2, n // 4)
    if rho is None or rho.size < h:
        rho = autocorrelation(r, h)
    k = _geyer_cutoff(rho[:h])
    tau = max(1.0, 1.0 + 2.0 * float(np.sum(rho[:k])))
    return float(n / tau)


def bartlett_weights(bandwidth: int) -> np.ndarray:
    """Newey-West (Bartlett) lag weights ``1 - l / (bandwidth + 1)`` for l = 0..bandwidth."""
    b = max(0, int(bandwidth))
    return 1.0 - np.arange(b + 1) / (b + 1.0)


def hac_meat(scores: np.ndarray, bandwidth: int, weights: np.ndarray | None = None) -> np.ndarray:
    """Newey-West long-run covariance (p, p) of score rows ``scores`` (n, p): ``sum_{|l|<=B} w_l Gamma_l``,
    ``Gamma_l = sum_k s_k s_{k+l}'`` (``Gamma_{-l} = Gamma_l'``), Bartlett weights unless ``weights`` (B + 1,).

    For a least-squares or Gauss-Newton fit with Jacobian rows ``j_k`` and residuals ``e_k`` the scores are
    ``j_k e_k`` and the covariance is ``A^-1 M A^-1`` (:func:`sandwich_covariance`). The bandwidth must cover the
    residuals' correlation length (e.g. the smoothing or kernel window in samples)."""
    S = np.asarray(scores, dtype=np.float64)
    if S.ndim == 1:
        S = S[:, None]
    w = bartlett_weights(bandwidth) if weights is None else np.asarray(weights, dtype=np.float64)
    G = cross_products(S, w.size - 1)
    M = w[0] * G[0]
    for lag in range(1, w.size):
        M = M + w[lag] * (G[lag] + G[lag].T)
    return 0.5 * (M + M.T)


def sandwich_covariance(jac: np.ndarray, resid: np.ndarray, bandwidth: int) -> np.ndarray:
    """HAC (Newey-West) covariance ``A^-1 M A^-1`` of least-squares parameters: ``jac`` (n, p) the Jacobian of the
    residuals ``resid`` (n,) (unweighted rows in time order), ``A = J'J``, ``M`` = :func:`hac_meat` of ``J e``.

    With white residuals and ``bandwidth=0`` this is White's heteroscedasticity-robust covariance; with
    correlated residuals it accounts for the correlation up to ``bandwidth`` lags."""
    J = np.asarray(jac, dtype=np.float64)
    if J.ndim == 1:
        J = J[:, None]
    e = np.asarray(resid, dtype=np.float64).reshape(-1)
    A = J.T @ J
    Ainv = np.linalg.pinv(A, hermitian=True)
    M = hac_meat(J * e[:, None], bandwidth)
    C = Ainv @ M @ Ainv
    return 0.5 * (C + C.T)


def correlation_inflation(resid: np.ndarray, regressor: np.ndarray | None = None, max_lag: int | None = None
                          ) -> float:
    """Variance inflation (>= 1) of a least-squares coefficient whose residuals ``resid`` (n,) are correlated:
    ``1 + 2 sum_{k=1}^{K} rho_e(k) rho_x(k)``, with ``rho_x`` the autocorrelation of the ``regressor`` (n,)
    (about zero, not demeaned) or 1 (a mean: then ``n / n_eff``). ``K`` = ``max_lag``, or by default the end of
    the residuals' initial positive sequence (:func:`effective_sample_size`). Multiply a variance computed for
    white residuals by it (a standard deviation by its square root)."""
    e = np.asarray(resid, dtype=np.float64).reshape(-1)
    n = e.size
    h = int(max_lag) if max_lag is not None else max(2, n // 4)
    h = max(1, min(h, n - 2))
    re = autocorrelation(e, h)
    k = h if max_lag is not None else _geyer_cutoff(re)
    if regressor is None:
        rx = np.ones(h)
    else:
        x = np.asarray(regressor, dtype=np.float64).reshape(-1)
        gx = autocovariance(x, h)
        rx = gx[1:] / gx[0] if gx[0] > 0 else np.zeros(h)
    return float(max(1.0, 1.0 + 2.0 * np.sum(re[:k] * rx[:k])))


def window_rule(sigma: float, dt: float, coef: float, lo: float = H_MIN_S, hi: float = H_MAX_S) -> float:
    """Half-width [s] ``h = coef (sigma^2 dt)^(1/5)`` clipped to ``[lo, hi]``, for noise ``sigma`` and sample
    interval ``dt`` [s] (the filtered noise of a second derivative scales as ``sigma sqrt(dt) h^-5/2``);
    ``lo`` when ``sigma <= 0``."""
    if sigma <= 0:
        return lo
    return float(min(hi, max(lo, coef * (sigma * sigma * dt) ** 0.2)))


def smoothing_window(sigma_ang: float, dt: float, coef: float = SMOOTH_COEF, lo: float = H_MIN_S,
                     hi: float = H_MAX_S) -> float:
    """Savitzky-Golay window [s] for :func:`smooth_states`: ``2 window_rule(sigma_ang, dt, coef, lo, hi)``,
    ``sigma_ang`` the angle noise [rad]."""
    return 2.0 * window_rule(sigma_ang, dt, coef, lo, hi)


def samples(window_s: float, dt: float, minimum: int) -> int:
    """``window_s`` [s] in samples of ``dt`` [s], at least ``minimum``."""
    return max(minimum, int(round(window_s / dt)))


def sg_len(window_s: float, dt: float, polyorder: int, n: int) -> int:
    """Odd Savitzky-Golay window length in samples for ``window_s`` [s], at least polyorder + 3, at most n."""
    win = samples(window_s, dt, polyorder + 3)
    win += 1 - win % 2
    return min(win, n - (1 - n % 2))


def rates_from_euler(a: np.ndarray, ad: np.ndarray) -> np.ndarray:
    """Body rates w (N, 3) [rad/s] = M(alpha)^-1 alpha' (ZYX), angles a (N, 3) [rad] and their rates ad (N, 3).

    M^-1 = [[1,0,-s_th],[0,c_ph,s_ph c_th],[0,-s_ph,c_ph c_th]] is the inverse of the model's Euler-rate matrix
    (checked against QuadModel.f in the tests)."""
    ph, th = a[:, 0], a[:, 1]
    sph, cph, sth, cth = np.sin(ph), np.cos(ph), np.sin(th), np.cos(th)
    w1 = ad[:, 0] - sth * ad[:, 2]
    w2 = cph * ad[:, 1] + sph * cth * ad[:, 2]
    w3 = -sph * ad[:, 1] + cph * cth * ad[:, 2]
    return np.column_stack([w1, w2, w3])


def smoothed_outputs(t: np.ndarray, Y: np.ndarray, window_s: float, polyorder: int = 3
                     ) -> tuple[np.ndarray, np.ndarray, float]:
    """The six outputs ``Y`` (N, 6) = x y z [m], phi theta psi [rad] smoothed by Savitzky-Golay over ``window_s``
    [s] (odd number of samples, at least polyorder + 3; yaw unwrapped) and their first derivative: ``(ys, yd, dt)``.
    The one smoothing that :func:`smooth_states` and least squares' interval midpoints share."""
    Y = np.array(Y, dtype=float)
    Y[:, 5] = np.unwrap(Y[:, 5])
    dt = float(t[1] - t[0])
    n = Y.shape[0]
    win = sg_len(window_s, dt, polyorder, n)
    if win <= polyorder:
        raise IdentificationError(f"flight of {n} samples is too short to smooth with a cubic window")
    ys = savgol_filter(Y, win, polyorder, deriv=0, axis=0, mode="interp")
    yd = savgol_filter(Y, win, polyorder, deriv=1, delta=dt, axis=0, mode="interp")
    return ys, yd, dt


def states_from_outputs(y: np.ndarray, yd: np.ndarray, small_angle: bool = False) -> np.ndarray:
    """States (N, 12) from outputs ``y`` (N, 6) and their time derivatives ``yd``: positions, velocities = the
    positions' derivative, Euler angles, body rates ``w = M(alpha)^-1 alpha'`` (``alpha'`` for a small-angle
    model)."""
    S = np.empty((y.shape[0], 12))
    S[:, 0:3] = y[:, 0:3]
    S[:, 3:6] = yd[:, 0:3]
    S[:, 6:9] = y[:, 3:6]
    S[:, 9:12] = yd[:, 3:6] if small_angle else rates_from_euler(y[:, 3:6], yd[:, 3:6])
    return S


def smooth_states(t: np.ndarray, Y: np.ndarray, window_s: float, polyorder: int = 3,
                  model: QuadModel | None = None) -> np.ndarray:
    """Smoothed 12-state trajectory (N, 12) from the six outputs ``Y`` (N, 6) = x y z [m], phi theta psi [rad].

    ``t`` (N,) [s], uniform. Savitzky-Golay over ``window_s`` [s] (odd number of samples, at least
    polyorder + 3): positions and angles smoothed, velocities = first derivative of the positions, body rates
    ``w = M(alpha)^-1 alpha'`` from the smoothed Euler angles and their derivative (``w = alpha'`` for a
    small-angle model). Yaw is unwrapped. States in the model's frames (z up, FLU).
    """
    ys, yd, _ = smoothed_outputs(t, Y, window_s, polyorder)
    return states_from_outputs(ys, yd, model.small_angle if model is not None else False)


def wrap_angle_error(ref: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """``ref`` moved by whole turns to lie within pi of ``pred`` (same shape, [rad]): an angle reference whose
    difference from ``pred`` is the error modulo 2 pi, in (-pi, pi]. Where ``pred`` is not finite (a diverged
    prediction) ``ref`` is left as it is: the reference never takes on the prediction's NaN."""
    ref = np.asarray(ref, dtype=float)
    pred = np.asarray(pred, dtype=float)
    with np.errstate(invalid="ignore"):
        moved = pred + np.angle(np.exp(1j * (ref - pred)))
    return np.where(np.isfinite(pred), moved, ref)


__all__ = ["H_MAX_S", "H_MIN_S", "NoiseEstimate", "SMOOTH_COEF", "WhitenessTest", "autocorrelation", "autocovariance",
           "bartlett_weights", "correlation_inflation", "cross_products", "effective_sample_size", "estimate_noise",
           "hac_meat", "noise_estimates", "rates_from_euler", "samples", "sandwich_covariance", "sg_len",
           "smooth_states", "smoothed_outputs", "smoothing_window", "states_from_outputs", "whiteness_test",
           "window_rule", "wrap_angle_error"]
