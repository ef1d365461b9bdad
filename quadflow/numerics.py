"""Numerical helpers shared by the identifiers, the metrics and the log readers (no I/O, no plotting).

- :func:`estimate_noise`: measurement-noise sigma per channel from the MAD of third differences;
- :func:`window_rule`: the ``h = c (sigma^2 dt)^(1/5)`` width rule behind the LSQ kernels and smoothing windows;
- :func:`smooth_states`: the 12-state trajectory from the six outputs by Savitzky-Golay smoothing.

(Named ``numerics`` rather than ``signal`` so that it can never shadow the standard library's :mod:`signal`.)
"""

from __future__ import annotations

import math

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


def estimate_noise(y: np.ndarray) -> np.ndarray:
    """Noise sigma (k,) of each column of ``y`` (N, k) from the MAD of third differences (same unit as ``y``).

    White noise of sigma gives a third difference of variance 20 sigma^2; a robust scale (1.4826 MAD) keeps
    manoeuvres from dominating. Smooth signals sampled fast contribute only ``~dt^3 y'''`` (negligible), so
    this is the measurement noise; at low sample rates real motion leaks in and the value is an upper bound.
    A channel whose estimate is 0 (quantised, e.g. a voltage in 10 mV steps, and slowly varying) gets its
    rounding noise, ``smallest step / sqrt(12)``. Fewer than 5 samples: NaN.
    """
    y = np.asarray(y, dtype=np.float64)
    if y.ndim == 1:
        y = y.reshape(-1, 1)
    if y.shape[0] < 5:
        return np.full(y.shape[1], np.nan)
    d3 = np.diff(y, 3, axis=0)
    mad = np.median(np.abs(d3 - np.median(d3, axis=0)), axis=0)
    sig = 1.4826 * mad / math.sqrt(20.0)
    for j in np.flatnonzero(sig == 0):
        steps = np.abs(np.diff(y[:, j]))
        steps = steps[steps > 0]
        if steps.size:
            sig[j] = float(steps.min()) / math.sqrt(12.0)
    return sig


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


def smooth_states(t: np.ndarray, Y: np.ndarray, window_s: float, polyorder: int = 3,
                  model: QuadModel | None = None) -> np.ndarray:
    """Smoothed 12-state trajectory (N, 12) from the six outputs ``Y`` (N, 6) = x y z [m], phi theta psi [rad].

    ``t`` (N,) [s], uniform. Savitzky-Golay over ``window_s`` [s] (odd number of samples, at least
    polyorder + 3): positions and angles smoothed, velocities = first derivative of the positions, body rates
    ``w = M(alpha)^-1 alpha'`` from the smoothed Euler angles and their derivative (``w = alpha'`` for a
    small-angle model). Yaw is unwrapped. States in the model's frames (z up, FLU).
    """
    Y = np.array(Y, dtype=float)
    Y[:, 5] = np.unwrap(Y[:, 5])
    dt = float(t[1] - t[0])
    n = Y.shape[0]
    win = sg_len(window_s, dt, polyorder, n)
    if win <= polyorder:
        raise IdentificationError(f"flight of {n} samples is too short to smooth with a cubic window")
    ys = savgol_filter(Y, win, polyorder, deriv=0, axis=0, mode="interp")
    yd = savgol_filter(Y, win, polyorder, deriv=1, delta=dt, axis=0, mode="interp")
    S = np.empty((n, 12))
    S[:, 0:3] = ys[:, 0:3]
    S[:, 3:6] = yd[:, 0:3]
    S[:, 6:9] = ys[:, 3:6]
    small = model.small_angle if model is not None else False
    S[:, 9:12] = yd[:, 3:6] if small else rates_from_euler(ys[:, 3:6], yd[:, 3:6])
    return S


def wrap_angle_error(ref: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """``ref`` moved by whole turns to lie within pi of ``pred`` (same shape, [rad]): an angle reference whose
    difference from ``pred`` is the error modulo 2 pi, in (-pi, pi]."""
    ref = np.asarray(ref, dtype=float)
    pred = np.asarray(pred, dtype=float)
    return pred + np.angle(np.exp(1j * (ref - pred)))


__all__ = ["H_MAX_S", "H_MIN_S", "SMOOTH_COEF", "estimate_noise", "rates_from_euler", "samples", "sg_len",
           "smooth_states", "smoothing_window", "window_rule", "wrap_angle_error"]
