"""Rotational dynamics from the fastest signals: equation error on the body angular acceleration (issue 10).

Numerical core only (no I/O, no plotting). Works on a :class:`~quadflow.flight.Flight`'s native-rate
``streams`` (``gyro`` FLU [rad/s], ``acc`` FLU specific force [m/s^2], ``motors`` commands u1..u4 at the motor
sample times; a log reader keeps them, :mod:`quadflow.sources.rawlog`) and falls back to the uniform grid
(``w1..w3`` observations, ``u1..u4``) when a stream is missing.

Model (per axis, body FLU, aerodynamic damping neglected)::

    T_i      = u_i^2 delayed by ``delay`` and through a first-order motor lag ``tau``: tau T_eff' = T(t - delay) - T_eff
    r        = A @ T_eff          (A = layout.mixer_matrix(): [sum T, roll, pitch, yaw] lever sums)
    w1'      = (d b / Jx) r_roll  + g1 w2 w3 + c1          (g1 = (Jy - Jz)/Jx, fitted as a nuisance)
    w2'      = (d b / Jy) r_pitch + g2 w1 w3 + c2          (g2 = (Jz - Jx)/Jy)
    w3'      = (k / Jz)   r_yaw   + g3 w1 w2 + c3          (g3 = (Jx - Jy)/Jz)
    acc_z    = (b / m)    r_sum                       (specific force along body z, drag neglected)

Estimation. The gyro is resampled (linearly) to a uniform grid at its own median rate; gyro and regressors go
through the *same* zero-phase band-pass (Butterworth, order 2, ``f_low``..``f_high``) before the gyro is
differentiated (central differences), so the filter cancels from the equation while offsets (the trim torques
c), drift and noise above the band are removed. ``f_high`` is chosen from the data: the highest frequency below
0.4 x the slower of the gyro and command rates up to which the magnitude-squared coherence between the roll and
pitch regressors and the angular accelerations stays at least :attr:`RotationConfig.coherence_min` (the report
says which band). The logged commands are reconstructed between samples by a cubic spline and lagged on a grid of
at least 200 Hz with the exact first-order-hold discretisation (:func:`_effective`). Lag and delay: grid search
(as Eschmann et al. 2024) minimising the roll+pitch(+yaw) residual, each axis normalised by its own variance,
then refined continuously (Nelder-Mead on the profiled cost). Least squares per axis (gain and gyroscopic
coefficient) on the first ``1 - holdout`` of the flight. The standard deviations are the Newey-West (HAC,
Bartlett kernel) sandwich of the *joint* problem (gains, gyroscopic coefficients, lag, delay; lag/delay columns
of the Jacobian by central differences, scores summed over the axes), so they include the lag/delay trade-off;
the kernel length comes from the score autocorrelation (filtered residuals are strongly correlated: an OLS
sigma would be several times too small). ``std_lag_delay_fixed`` keeps the per-axis sigma at fixed lag/delay.

Controlled experiment (noise-free simulated log, lag and delay fixed at the truth; before these three steps the
gains came out 1.5-2.7 % low): neglecting the gyroscopic term -1.6 / -1.2 % (roll / pitch, 200 Hz); the
zero-order-hold form of the lag filter, ``y[k] = a y[k-1] + (1-a) x[k]`` (half a sample early), -1.0 / -1.3 % at
50 Hz; linear interpolation of 50 Hz commands (``sinc^2`` attenuation) +1.4 / +1.9 % once the lag is exact. With
all three fixed the noise-free errors are below 0.05 % at 50 Hz and 200 Hz, lag and delay exact.

Validation. On the held-out last ``holdout`` of the flight the body rates are predicted over each horizon
(default 0.1 s and 0.3 s) from every start sample, initialised with the measured (raw, unfiltered) gyro at the
start and integrating the model on the recorded commands; the null model holds the rate. The ratio
RMS(null error) / RMS(model error) per axis is reported against two targets: the raw gyro, and the gyro
low-passed zero-phase at the band's upper edge (``prediction["smoothed"]``; start and end both smoothed), where
white gyro noise, which no model predicts, no longer caps the ratio. A torque group counts as identified only when
its axis ratio at the shortest horizon, against :attr:`RotationConfig.prediction_target` (default the smoothed
gyro), is at least :attr:`RotationConfig.min_prediction_gain` (else it is labelled unreliable, with the numbers).
The gyroscopic terms stay out of the prediction (the check is about the torque groups).

Closed loop. The controller feeds disturbance torques (wind, turbulence) back into the commands, so the
regressor correlates with the equation error and least squares is biased (low: the loop opposes the
disturbance). Per axis the fit also runs two-stage least squares (2SLS) with excluded instruments
(:attr:`RotationConfig.instruments`): the logged rate set-points of the axis (RATE.RDes/PDes/YDes,
vehicle_rates_setpoint; stream ``rate_sp``) at lags 0/40/80 ms, else the axis's torque regressor lagged
150/250/350 ms, or a named stream (``"stream:NAME"``, e.g. a logged injected excitation); the gyroscopic product is
an included instrument; all band-passed by the fit's filter. Lag and delay for 2SLS come from the same grid search
on the instrument-projected residual. Sigma: Newey-West sandwich ``(Xh'X)^-1 S (X'Xh)^-1`` at fixed lag/delay, plus
the lag/delay share of the OLS joint sandwich (approximation). Diagnostics (``diagnostics["iv"]``): first-stage
HAC-robust Wald F of the excluded instruments and their partial R^2; Durbin-Wu-Hausman t (control function: the
first-stage residual added to the OLS regression, HAC sigma).
Rule (``estimator="auto"``): 2SLS replaces least squares when on roll or pitch the DWH |t| >= :attr:`dwh_t`
(1.96) with first-stage F >= :attr:`min_first_stage_F` (10); otherwise least squares stays (no feedback evidence).
Gate: a 2SLS group with F < 10 is unreliable (weak instruments, with F); a group whose axis shows feedback (DWH)
with loop-internal instruments (rate set-points, lagged commands) is unreliable too, because those are
themselves fed back when the disturbance has memory: simulated (tests/test_rotation_iv.py, 0.3-5 Hz turbulence
2 rad/s^2 RMS, 2 % multisine) least squares -15/-19 % (roll/pitch), 2SLS on rate set-points -15/-18 %, on lagged
commands -20/-21 %; DWH t -5.3/-3.9 flags it. Only an exogenous instrument (``"stream:NAME"``) lifts that gate;
the injected 2 % excitation gives -27 +- 13 % with F 4-7 (weak).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy import optimize, signal

from ..errors import ConfigError
from ..flight import Flight
from ..model import GRAVITY, STATE_NAMES
from .base import EstimateStatus, FitStatus, IdentificationResult, make_result
from .mixer import reconstruct

AXES = ("roll", "pitch", "yaw")
AXIS_GROUP = {"roll": "db_over_Jx", "pitch": "db_over_Jy", "yaw": "k_over_Jz"}


@dataclass(frozen=True)
class RotationConfig:
    """Settings of the rotational equation-error estimator (defaults suit 10-400 Hz logs)."""

    lags: tuple[float, ...] = tuple(round(0.005 * i, 3) for i in range(0, 25))
    """First-order motor time constants searched [s] (0: no lag)."""
    delays: tuple[float, ...] = tuple(round(0.005 * i, 3) for i in range(0, 21))
    """Input delays searched [s]."""
    f_low: float = 0.3
    """Low edge of the band [Hz] (removes trim torques, drift, gyro bias)."""
    f_high: float | None = None
    """High edge [Hz]; None: chosen from the data (coherence, module docstring)."""
    f_high_cap: float = 20.0
    coherence_min: float = 0.5
    holdout: float = 0.25
    horizons: tuple[float, ...] = (0.1, 0.3)
    min_prediction_gain: float = 1.25
    prediction_target: str = "smoothed"
    """What the gate compares with: ``"smoothed"`` (the gyro low-passed zero-phase at the band's upper edge; white
    gyro noise then does not cap the ratio) or ``"raw"`` (the gyro as logged). Both are always reported."""
    """Axis prediction ratio (null RMS / model RMS) at the shortest horizon needed to call its group identified."""
    edge_s: float = 1.0
    """Samples this close to either end are left out of the fit (filter transients) [s]."""
    use_yaw_in_search: bool = True
    refine: bool = True
    """Refine lag and delay continuously (Nelder-Mead on the profiled cost) from the best grid point."""
    gyroscopic: bool = True
    """Fit the gyroscopic coupling ``c_i (w_j w_k)`` of each axis as a nuisance regressor (its coefficient, e.g.
    ``(Jy - Jz) / Jx`` for roll, is reported but not a group). Neglecting it biases the gains 1-2 % low in a
    manoeuvring flight, because in closed loop the products correlate with the commands."""
    estimator: str = "auto"
    """``"ols"`` (least squares), ``"iv"`` (two-stage least squares on the instruments) or ``"auto"``: 2SLS when the
    Durbin-Wu-Hausman test finds feedback (|t| >= :attr:`dwh_t`) with strong instruments (first-stage F >=
    :attr:`min_first_stage_F`) on roll or pitch, else least squares (module docstring, "Closed loop")."""
    instruments: str = "auto"
    """``"rate_sp"`` (logged rate set-points), ``"lagged_commands"``, ``"auto"`` (the set-points when logged) or
    ``"stream:NAME"``: the first three columns (roll, pitch, yaw) of ``flight.streams[NAME]``, e.g. an injected
    excitation as ArduPilot's system-identification mode logs it (SIDD) -- the one kind that is exogenous."""
    iv_sp_lags: tuple[float, ...] = (0.0, 0.04, 0.08)
    """Lags of the rate set-point instruments [s]."""
    iv_cmd_lags: tuple[float, ...] = (0.15, 0.25, 0.35)
    """Lags of the command instruments [s] (longer than the rate loop's reaction)."""
    min_first_stage_F: float = 10.0
    dwh_t: float = 1.96
    gyro: str = "auto"
    """Body-rate stream: ``"gyro"`` (IMU), ``"rates"`` (the autopilot's rate message), ``"auto"``: the faster."""
    commands: str = "auto"
    """Torque regressors from ``"motors"`` (logged outputs), ``"mixer"`` (mixer inputs calibrated on the motors,
    :mod:`quadflow.identify.mixer`) or ``"auto"``: the mixer when it is logged faster than the motors and reproduces
    them (R^2 >= :data:`quadflow.identify.mixer.MIN_R2`)."""

    def __post_init__(self) -> None:
        if not (0.0 < self.holdout < 0.9):
            raise ConfigError(f"RotationConfig.holdout must be in (0, 0.9), got {self.holdout!r}")
        if not self.lags or not self.delays or min(self.lags) < 0 or min(self.delays) < 0:
            raise ConfigError("RotationConfig.lags and delays must be non-empty and >= 0")
        if not (self.f_low > 0):
            raise ConfigError(f"RotationConfig.f_low must be > 0 Hz, got {self.f_low!r}")
        if self.prediction_target not in ("smoothed", "raw"):
            raise ConfigError(f"RotationConfig.prediction_target must be 'smoothed' or 'raw', got "
                              f"{self.prediction_target!r}")
        if self.gyro not in ("auto", "gyro", "rates"):
            raise ConfigError(f"RotationConfig.gyro must be 'auto', 'gyro' or 'rates', got {self.gyro!r}")
        if self.estimator not in ("auto", "ols", "iv"):
            raise ConfigError(f"RotationConfig.estimator must be 'auto', 'ols' or 'iv', got {self.estimator!r}")
        if self.instruments not in ("auto", "rate_sp", "lagged_commands") and not (
                self.instruments.startswith("stream:") and len(self.instruments) > 7):
            raise ConfigError(f"RotationConfig.instruments must be 'auto', 'rate_sp' or 'lagged_commands', got "
                              f"{self.instruments!r}")
        if self.commands not in ("auto", "motors", "mixer"):
            raise ConfigError(f"RotationConfig.commands must be 'auto', 'motors' or 'mixer', got {self.commands!r}")


# ------------------------------------------------------------------------------------------------ signals
@dataclass
class _Signals:
    t: np.ndarray          # uniform grid [s]
    fs: float
    gyro: np.ndarray       # (n, 3) FLU rad/s on the grid
    gyro_source: str
    acc_z: np.ndarray | None
    tu: np.ndarray         # command sample times
    Rc: np.ndarray         # (m, 4) regressors at tu: [sum T, roll, pitch, yaw lever sums] (T = u^2)
    cmd_source: str
    cmd_rate: float
    mixer_check: dict[str, Any] | None
    base: np.ndarray | None = None   # regressors interpolated onto the grid (cache)
    rate_sp: np.ndarray | None = None  # (n, 3) FLU rate set-points on the grid (instruments), if logged
    rate_sp_source: str = ""


def _rate(tt: np.ndarray) -> float:
    return float(1.0 / np.median(np.diff(tt)))


def _signals(flight: Flight, cfg: RotationConfig | None = None) -> _Signals:
    cfg = cfg or RotationConfig()
    st = flight.streams
    cands = [k for k in ("gyro", "rates") if k in st and st[k].n > 50 and cfg.gyro in ("auto", k)]
    if cfg.gyro != "auto" and not cands:
        raise ValueError(f"RotationConfig.gyro={cfg.gyro!r}: the flight has no such stream (streams: {sorted(st)})")
    if cands:
        k = max(cands, key=lambda c: (st[c].median_rate(), c == "gyro"))
        g = st[k]
        tg, vg, gsrc = g.t, g.v[:, :3], f"stream {k} ({g.source}, {g.median_rate():.3g} Hz)"
    else:
        y, _ = flight.observations(("w1", "w2", "w3"))
        tg, vg, gsrc = flight.t, y, f"grid w1..w3 ({flight.meta.sample_rate:.3g} Hz)"
    fs = _rate(tg)
    n = int(math.floor((tg[-1] - tg[0]) * fs)) + 1
    t = tg[0] + np.arange(n) / fs
    gyro = np.column_stack([np.interp(t, tg, vg[:, j]) for j in range(3)])
    acc_z = None
    if "acc" in st and st["acc"].n > 50:
        a = st["acc"]
        acc_z = np.interp(t, a.t, a.v[:, 2])
    elif "acc_z" in flight.measurements.columns:
        acc_z = np.interp(t, flight.t, flight.measurements["acc_z"].to_numpy())
    A = flight.meta.layout.mixer_matrix()
    if "motors" in st and st["motors"].n > 10:
        m = st["motors"]
        tu, U, csrc = m.t, m.v[:, :4], f"stream motors ({m.source}, {m.median_rate():.3g} Hz)"
    else:
        tu, U, csrc = flight.t, flight.U, f"grid u1..u4 ({flight.meta.sample_rate:.3g} Hz)"
    T = np.clip(U, 0.0, None) ** 2
    Rc = T @ A.T
    check = None
    want_mix = cfg.commands in ("auto", "mixer")
    if want_mix and "mixer" in st and st["mixer"].n > 50 and len(flight.meta.layout.xy) == 4:
        mx = st["mixer"]
        try:
            rec = reconstruct(mx.t, mx.v[:, :3], tu, T, flight.meta.layout)
        except ValueError as e:
            check = {"usable": False, "error": str(e)}
            rec = None
        if rec is not None:
            check = dict(rec.info)
            faster = rec.info["mixer_rate_hz"] > 1.2 * _rate(tu)
            check["used"] = bool(cfg.commands == "mixer" or (rec.usable and faster))
            if check["used"]:
                tsum = np.interp(mx.t, tu, Rc[:, 0])
                Rc = np.column_stack([tsum, rec.r])
                tu = rec.t
                csrc = (f"mixer ({mx.source}, {rec.info['mixer_rate_hz']:.3g} Hz) calibrated on {csrc}: R^2 "
                        + ", ".join(f"{v:.3f}" for v in rec.info["r2"]))
    elif cfg.commands == "mixer":
        raise ValueError(f"RotationConfig.commands='mixer': the flight has no four-rotor mixer stream "
                         f"(streams: {sorted(st)})")
    out = _Signals(t, fs, gyro, gsrc, acc_z, tu, Rc, csrc, _rate(tu), check)
    key = cfg.instruments[7:] if cfg.instruments.startswith("stream:") else "rate_sp"
    sp = st.get(key)
    if key != "rate_sp" and (sp is None or sp.v.shape[1] < 3):
        raise ValueError(f"RotationConfig.instruments={cfg.instruments!r}: the flight has no such stream with three "
                         f"columns (streams: {sorted(st)})")
    if sp is not None and sp.n > 50 and np.any(np.abs(sp.v[:, :3]) > 0):
        out.rate_sp = _interp(sp.t, sp.v[:, :3], t)
        out.rate_sp_source = f"stream {key} ({sp.source}, {sp.median_rate():.3g} Hz)"
    return out


def _hold(tu: np.ndarray, v: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Zero-order hold of samples (tu, v) at times t (before the first sample: the first value)."""
    i = np.searchsorted(tu, t, side="right") - 1
    return v[np.clip(i, 0, len(tu) - 1)]


def _interp(tu: np.ndarray, v: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t, tu, v[:, j]) for j in range(v.shape[1])])


def _spline(tu: np.ndarray, v: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Cubic-spline interpolation of samples (tu, v) at t (held at the end values outside): the reconstruction of a
    sampled, band-limited signal whose response stays flat to ~0.1 % up to a tenth of the sample rate, where linear
    interpolation loses ``1 - (2 + cos wh) / 3`` between samples (1-3 % at 5 Hz from 50 Hz samples)."""
    from scipy.interpolate import CubicSpline

    keep = np.concatenate([[True], np.diff(tu) > 0])
    cs = CubicSpline(tu[keep], v[keep], axis=0, bc_type="natural", extrapolate=False)
    out = cs(np.clip(t, tu[0], tu[-1]))
    return out


def _effective(sg: _Signals, lag: float, delay: float) -> np.ndarray:
    """Regressors (n, 4: sum of thrust fractions, roll, pitch, yaw lever sums) on the grid, delayed and through
    the first-order lag (linear, so the same as lagging each rotor's thrust).

    The logged commands are samples of a signal the autopilot updates faster than it logs it; they are
    reconstructed by a cubic spline (linear interpolation would attenuate them by ``sinc^2(f / f_s)``, 2 % at 4 Hz
    from 50 Hz samples, which reads as a gain 2 % high), delayed, and lagged on a grid of at least 200 Hz (the lag's
    discretisation error then stays below 0.1 %) before being taken at the grid times. The fit passes the gyro
    through the same sample-and-reconstruct operator when the commands are logged slower (:func:`_fit_gyro`)."""
    m = max(1, int(math.ceil(_FINE_HZ / sg.fs - 1e-9)))
    if lag <= 0 or m == 1:
        Td = _spline(sg.tu, sg.Rc, sg.t - delay)
        return Td if lag <= 0 else _lag_filter(Td, sg.fs, lag)
    tf = sg.t[0] + np.arange((len(sg.t) - 1) * m + 1) / (sg.fs * m)
    return _lag_filter(_spline(sg.tu, sg.Rc, tf - delay), sg.fs * m, lag)[::m]


_FINE_HZ = 200.0
"""Smallest rate at which the motor lag is applied [Hz] (:func:`_effective`)."""


def _lag_filter(x: np.ndarray, fs: float, lag: float) -> np.ndarray:
    """First-order lag ``lag y' = x - y`` of samples ``x`` (n, p) at ``fs``, exact for an input linear between
    samples (first-order-hold equivalent: ``y[k] = a y[k-1] + b0 x[k] + b1 x[k-1]``). The zero-order-hold form
    ``y[k] = a y[k-1] + (1 - a) x[k]`` would advance the lagged signal by about half a sample (10 ms at 50 Hz),
    which in the fit reads as a gain 1-2 % low."""
    h = 1.0 / fs
    a = math.exp(-h / lag)
    c = (lag / h) * (1.0 - a)
    b = np.array([1.0 - c, c - a])
    den = np.array([1.0, -a])
    zi = signal.lfilter_zi(b, den)[:, None] * x[0][None, :]
    out, _ = signal.lfilter(b, den, x, axis=0, zi=zi)
    return out


def _base_regressors(sg: _Signals) -> np.ndarray:
    if sg.base is None:
        sg.base = _spline(sg.tu, sg.Rc, sg.t)
    return sg.base


def _fit_gyro(sg: _Signals) -> np.ndarray:
    """The gyro as the fit sees it: sampled at the command times and interpolated back when the commands are
    logged slower than the gyro (the same operator the commands went through)."""
    if sg.cmd_rate >= 0.75 * sg.fs:
        return sg.gyro
    inside = (sg.tu >= sg.t[0]) & (sg.tu <= sg.t[-1])
    return _spline(sg.tu[inside], _interp(sg.t, sg.gyro, sg.tu[inside]), sg.t)


def _bandpass(fs: float, lo: float, hi: float) -> np.ndarray:
    return signal.butter(2, [lo, hi], btype="bandpass", fs=fs, output="sos")


def _deriv(x: np.ndarray, fs: float) -> np.ndarray:
    return np.gradient(x, 1.0 / fs, axis=0)


def _simpson(x: np.ndarray) -> np.ndarray:
    """The regressor as the central difference sees it: ``(w[k+1] - w[k-1]) / 2h`` is exactly the mean of ``w'`` over
    ``[t-h, t+h]``, i.e. ``theta`` times the mean of ``r`` there, which Simpson's rule ``(r[k-1] + 4 r[k] +
    r[k+1]) / 6`` gives (response ``(2 + cos wh) / 3`` against the exact ``sin(wh) / wh``: 0.05 % apart at
    ``wh = 0.5``); without it the differentiated gyro loses ``1 - sin(wh)/wh`` (4 % at 3.75 Hz and 50 Hz)."""
    y = x.copy()
    y[1:-1] = (x[:-2] + 4.0 * x[1:-1] + x[2:]) / 6.0
    return y


def _choose_band(sg: _Signals, R: np.ndarray, cfg: RotationConfig) -> tuple[float, float, dict[str, Any]]:
    cap = min(cfg.f_high_cap, 0.4 * sg.fs, 0.4 * sg.cmd_rate)
    lo = cfg.f_low
    if cfg.f_high is not None:
        return lo, min(float(cfg.f_high), 0.45 * sg.fs), {"rule": "given"}
    wdot = _deriv(_fit_gyro(sg), sg.fs)
    nper = int(min(len(sg.t) // 4, max(64, 4 * sg.fs)))
    cohs = []
    for j, col in ((0, 1), (1, 2)):
        f, c = signal.coherence(R[:, col], wdot[:, j], fs=sg.fs, nperseg=nper)
        cohs.append(c)
    c = np.minimum(*cohs)
    ok = (f >= max(lo, 0.5)) & (f <= cap)
    hi = cap
    above = f[ok][c[ok] >= cfg.coherence_min]
    info: dict[str, Any] = {"rule": f"coherence >= {cfg.coherence_min} (roll and pitch), capped at {cap:.3g} Hz",
                            "cap_hz": cap}
    if above.size:
        # highest frequency up to which the coherence stays above the threshold (first drop after 1 Hz)
        fo, co = f[ok], c[ok]
        drop = np.flatnonzero((co < cfg.coherence_min) & (fo > 1.0))
        hi = float(fo[drop[0]]) if drop.size else cap
        hi = max(hi, min(2.0, cap))
    else:
        info["rule"] += "; coherence never reached the threshold: cap used"
        hi = cap
    info["coherence_median_in_band"] = float(np.median(c[(f >= lo) & (f <= hi)])) if np.any((f >= lo) & (f <= hi)) \
        else math.nan
    return lo, float(hi), info


def _joint_cov(bp: Any, lag: float, delay: float, lmax: float, dmax: float, Rb: np.ndarray, design: Any,
               coefs: Sequence[np.ndarray], resid: Sequence[np.ndarray], yvar: np.ndarray,
               axes_search: Sequence[int], max_lag: int) -> tuple[np.ndarray, int, int] | None:
    """Sandwich (HAC) covariance of all parameters ``[theta_r, c_r, theta_p, c_p, theta_y, c_y, lag, delay]`` of the
    weighted (1 / var(y) per axis, as the search cost) least squares, with the lag and delay columns of the Jacobian
    from central differences of the band-passed regressors; scores are summed over the axes at each sample."""
    h = 1e-3
    l0, l1 = max(lag - h, 0.0), min(lag + h, lmax) if lmax > lag else lag + h
    d0, d1 = max(delay - h, 0.0), min(delay + h, dmax) if dmax > delay else delay + h
    dRl = (bp(l1, delay) - bp(l0, delay)) / (l1 - l0)
    dRd = (bp(lag, d1) - bp(lag, d0)) / (d1 - d0)
    kp = len(coefs[0])
    n, npar = Rb.shape[0], 3 * kp + 2
    H = np.zeros((npar, npar))
    G = np.zeros((n, npar))
    for ax in range(3):
        J = np.zeros((n, npar))
        J[:, ax * kp:(ax + 1) * kp] = design(Rb, ax)
        if ax in axes_search:
            J[:, -2] = coefs[ax][0] * dRl[:, ax + 1]
            J[:, -1] = coefs[ax][0] * dRd[:, ax + 1]
        w = 1.0 / float(yvar[ax])
        H += w * (J.T @ J)
        G += w * J * resid[ax][:, None]
    try:
        Hi = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None
    S, L = _hac_scores(G, max_lag)
    return Hi @ S @ Hi, kp, L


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
    """The excluded instruments per axis (module docstring, "Closed loop"): the logged rate set-point of the axis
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


# ------------------------------------------------------------------------------------------------ the fit
def estimate(flight: Flight, config: RotationConfig | None = None) -> dict[str, Any]:
    """The numerical core: groups, lag, delay, band, sigmas and the prediction check as a plain dict."""
    cfg = config or RotationConfig()
    sg = _signals(flight, cfg)
    n = len(sg.t)
    n_train = int(round(n * (1.0 - cfg.holdout)))
    edge = int(round(cfg.edge_s * sg.fs))
    if n_train - 2 * edge < 10 * sg.fs or n - n_train < 2 * sg.fs:
        raise ValueError(f"flight too short for the rotation estimator ({n / sg.fs:.1f} s at {sg.fs:.3g} Hz)")
    tr = slice(edge, n_train - edge)
    R0 = _effective(sg, 0.0, 0.0)
    lo, hi, band_info = _choose_band(sg, R0, cfg)
    sos = _bandpass(sg.fs, lo, hi)
    wdot_bp = _deriv(signal.sosfiltfilt(sos, _fit_gyro(sg), axis=0), sg.fs)
    ydat = wdot_bp[tr]
    yvar = ydat.var(axis=0)
    axes_search = (0, 1, 2) if cfg.use_yaw_in_search else (0, 1)
    P = _gyro_products(_fit_gyro(sg))
    Pb = signal.sosfiltfilt(sos, _simpson(P), axis=0)[tr] if cfg.gyroscopic else None

    def design(Rb: np.ndarray, ax: int) -> np.ndarray:
        return np.column_stack([Rb[:, ax + 1], Pb[:, ax]]) if Pb is not None else Rb[:, ax + 1:ax + 2]

    def bp(lag: float, dl: float) -> np.ndarray:
        return signal.sosfiltfilt(sos, _simpson(_effective(sg, lag, dl)), axis=0)[tr]

    def cost_of(Rb: np.ndarray) -> float:
        cost = 0.0
        for ax in axes_search:
            X, y = design(Rb, ax), ydat[:, ax]
            c, *_ = np.linalg.lstsq(X, y, rcond=None)
            cost += float(np.mean((y - X @ c) ** 2)) / yvar[ax]
        return cost

    instr = _instruments(sg, sos, tr, Pb, cfg)
    costs: dict[str, Any] = {"ols": cost_of}
    if instr is not None:
        costs["iv"] = lambda Rb: _iv_cost(Rb, ydat, design, instr, axes_search)
    srch = _search(costs, bp, cfg)
    lag, delay, cmin, lag_range, delay_range, refine_info = srch["ols"]
    lmax, dmax = float(max(cfg.lags)), float(max(cfg.delays))
    R = _effective(sg, lag, delay)
    Rb = signal.sosfiltfilt(sos, _simpson(R), axis=0)[tr]
    max_lag = int(5 * sg.fs)
    axes: dict[str, dict[str, Any]] = {}
    gyro_coef = np.zeros(3)
    coefs, resid = [], []
    for ax, name in enumerate(AXES):
        X, y = design(Rb, ax), ydat[:, ax]
        c, *_ = np.linalg.lstsq(X, y, rcond=None)
        e = y - X @ c
        coefs.append(c)
        resid.append(e)
        V, L = _hac_cov(X, e, max_lag)
        x = X[:, 0]
        sxx = float(x @ x)
        th = float(c[0])
        ols_sd = math.sqrt(float(e @ e) / max(len(e) - X.shape[1], 1) * float(np.linalg.pinv(X.T @ X)[0, 0]))
        r2 = 1.0 - float(e @ e) / float(y @ y) if float(y @ y) > 0 else math.nan
        axes[name] = {"value": th, "std": math.sqrt(max(float(V[0, 0]), 0.0)), "std_lag_delay_fixed":
                      math.sqrt(max(float(V[0, 0]), 0.0)), "ols_std": ols_sd, "hac_lags": L,
                      "r2_in_band": r2, "excitation_rms": float(np.sqrt(sxx / len(x)))}
        if Pb is not None:
            gyro_coef[ax] = float(c[1])
            axes[name]["gyroscopic_coef"] = float(c[1])
            axes[name]["gyroscopic_coef_std"] = math.sqrt(max(float(V[1, 1]), 0.0))
            axes[name]["gyroscopic_coef_physical"] = bool(abs(c[1]) <= 1.0)  # |(Jy - Jz) / Jx| <= 1 etc.
    # joint sandwich over (gains, gyroscopic coefficients, lag, delay): the gains' sigma includes the lag/delay
    # uncertainty (their trade-off is the dominant error at 50 Hz)
    joint = _joint_cov(bp, lag, delay, lmax, dmax, Rb, design, coefs, resid, yvar, axes_search, max_lag)
    if joint is not None:
        Vj, kp, Lj = joint
        for ax, name in enumerate(AXES):
            axes[name]["std"] = math.sqrt(max(float(Vj[ax * kp, ax * kp]), 0.0))
        lag_sd, delay_sd = math.sqrt(max(float(Vj[-2, -2]), 0.0)), math.sqrt(max(float(Vj[-1, -1]), 0.0))
        refine_info.update({"lag_std_s": lag_sd, "delay_std_s": delay_sd, "hac_lags": Lj,
                            "corr_lag_delay": float(Vj[-2, -1] / max(lag_sd * delay_sd, 1e-300))})
    # closed loop: two-stage least squares on instruments, the Durbin-Wu-Hausman test and the choice (docstring)
    iv_info: dict[str, Any] = {"estimator_config": cfg.estimator, "used": False}
    if instr is None:
        iv_info["reason"] = ("estimator='ols'" if cfg.estimator == "ols" else
                             "no instrument: no rate set-points logged and lagged commands not allowed")
    else:
        lag_iv, delay_iv, cost_iv, lr_iv, dr_iv, info_iv = srch["iv"]
        R_iv = _effective(sg, lag_iv, delay_iv)
        Rb_iv = signal.sosfiltfilt(sos, _simpson(R_iv), axis=0)[tr]
        per: dict[str, Any] = {}
        for ax, name in enumerate(AXES):
            fi = _iv_fit(design(Rb_iv, ax), ydat[:, ax], instr.Z[ax], instr.Q[ax], max_lag)
            sd_fixed = math.sqrt(max(float(fi["cov"][0, 0]), 0.0))
            # lag/delay share of the variance: taken from the OLS joint sandwich (approximation, docstring)
            extra = max(axes[name]["std"] ** 2 - axes[name]["std_lag_delay_fixed"] ** 2, 0.0)
            per[name] = {"value": float(fi["coef"][0]), "std": math.sqrt(sd_fixed ** 2 + extra),
                         "std_lag_delay_fixed": sd_fixed, "hac_lags": fi["hac_lags"],
                         "first_stage_F": fi["first_stage_F"], "partial_r2": fi["partial_r2"],
                         "n_instruments": fi["n_instruments"], "dwh_t": fi["dwh_t"], "r2_in_band": fi["r2_in_band"],
                         "strong": bool(fi["first_stage_F"] >= cfg.min_first_stage_F),
                         "feedback": bool(abs(fi["dwh_t"]) >= cfg.dwh_t),
                         "gyroscopic_coef": float(fi["coef"][1]) if Pb is not None else 0.0}
        rp = [per[nm] for nm in AXES[:2]]
        if cfg.estimator == "iv":
            use = True
            why = "estimator='iv'"
        else:
            use = any(p_["strong"] and p_["feedback"] for p_ in rp)
            why = (f"Durbin-Wu-Hausman |t| >= {cfg.dwh_t:g} with first-stage F >= {cfg.min_first_stage_F:g} on roll "
                   "or pitch" if use else
                   "no feedback evidence with strong instruments on roll or pitch "
                   f"(|t_DWH| < {cfg.dwh_t:g} or F < {cfg.min_first_stage_F:g})")
        iv_info.update({"used": bool(use), "rule": why, "instruments": instr.source, "lag_s": lag_iv,
                        "delay_s": delay_iv, "lag_range_s": lr_iv, "delay_range_s": dr_iv, "search": info_iv,
                        "axes": per, "ols": {nm: {"value": axes[nm]["value"], "std": axes[nm]["std"]} for nm in AXES},
                        "ols_lag_s": lag, "ols_delay_s": delay})
        if use:
            lag, delay, lag_range, delay_range, cmin = lag_iv, delay_iv, lr_iv, dr_iv, cost_iv
            refine_info = {**info_iv, "criterion": "2SLS (instrument-projected residual)",
                           **{k: refine_info[k] for k in ("lag_std_s", "delay_std_s") if k in refine_info},
                           "std_note": "lag/delay sigma from the OLS joint sandwich (approximation)"}
            R, Rb = R_iv, Rb_iv
            for ax, name in enumerate(AXES):
                axes[name].update({"ols_value": axes[name]["value"], "ols_value_std": axes[name]["std"],
                                   "value": per[name]["value"], "std": per[name]["std"],
                                   "std_lag_delay_fixed": per[name]["std_lag_delay_fixed"],
                                   "r2_in_band": per[name]["r2_in_band"], "estimator": "2SLS"})
                if Pb is not None:
                    gyro_coef[ax] = per[name]["gyroscopic_coef"]
                    axes[name]["gyroscopic_coef"] = per[name]["gyroscopic_coef"]
    # trim torques (offsets) from the training part, unfiltered: mean of w' - theta r (gyro derivative, low-passed)
    sos_lp = signal.butter(2, hi, btype="lowpass", fs=sg.fs, output="sos")
    wdot_lp = _deriv(signal.sosfiltfilt(sos_lp, _fit_gyro(sg), axis=0), sg.fs)
    bias = np.array([float(np.mean(wdot_lp[tr, ax] - axes[nm]["value"] * R[tr, ax + 1] - gyro_coef[ax] * P[tr, ax]))
                     for ax, nm in enumerate(AXES)])
    # hover thrust: acc_z = (b/m) sum(T) on the training part, low-passed (keeps DC)
    bm: dict[str, Any] | None = None
    if sg.acc_z is not None:
        az = signal.sosfiltfilt(sos_lp, sg.acc_z)[tr]
        s = signal.sosfiltfilt(sos_lp, R[:, 0])[tr]
        th = float(s @ az) / float(s @ s)
        var, L = _hac_var(s, az - th * s, max_lag)
        bm = {"value": th, "std": math.sqrt(var), "hac_lags": L,
              "hover_thrust_fraction": float(GRAVITY / th / 4.0) if th > 0 else math.nan}
    # the gyroscopic terms are a nuisance of the fit and stay out of the prediction check: it tests the torque
    # groups (on real logs the fitted coefficients can leave the physical range |c| <= 1 and would "predict"
    # through the other axes' rates)
    pred = _predict(sg, R, axes, bias, n_train, cfg)
    # the same check against the zero-phase low-passed gyro (cut-off: the band's upper edge), so that white gyro
    # noise, which no model can predict, does not cap the ratio (it does for yaw, whose 0.1 s change is small)
    w_s = signal.sosfiltfilt(sos_lp, sg.gyro, axis=0)
    pred["smoothed"] = _predict(sg, R, axes, bias, n_train, cfg, w=w_s, smooth=sos_lp,
                                target=f"gyro low-passed zero-phase (Butterworth 2, {hi:.3g} Hz, forward-backward) at "
                                       "the end of each horizon; start: the same; the model's integrated "
                                       "acceleration through the same filter")
    pred["smoothed"]["cutoff_hz"] = hi
    # why a prediction may fail: closed-loop indicators (module docstring, "Diagnostics")
    wb = signal.sosfiltfilt(sos, _fit_gyro(sg), axis=0)[tr]
    closed = {}
    for ax, name in enumerate(AXES):
        x = Rb[:, ax + 1]
        closed[name] = {"corr_regressor_rate": float(np.corrcoef(x, wb[:, ax])[0, 1]),
                        "corr_regressor_acceleration": float(np.corrcoef(x, ydat[:, ax])[0, 1]),
                        "unexplained_share": float(1.0 - axes[name]["r2_in_band"])}
    best = _best_possible(sg, R, n_train, cfg, w_s if cfg.prediction_target == "smoothed" else sg.gyro)
    return {"axes": axes, "b_over_m": bm, "lag_s": lag, "delay_s": delay, "lag_range_s": lag_range,
            "delay_range_s": delay_range, "lag_delay_fit": refine_info, "band_hz": [lo, hi], "band_rule": band_info,
            "grid_rate_hz": sg.fs,
            "command_rate_hz": sg.cmd_rate, "gyro_source": sg.gyro_source, "command_source": sg.cmd_source,
            "trim_torque": bias.tolist(), "prediction": pred, "train_s": float((n_train - 2 * edge) / sg.fs),
            "holdout_s": float((n - n_train) / sg.fs), "search_cost_min": cmin, "mixer_check": sg.mixer_check,
            "closed_loop": closed, "iv": iv_info, "best_possible_ratio": best,
            "gyro_noise_rms": _noise_rms(sg.gyro).tolist()}


def _noise_rms(w: np.ndarray) -> np.ndarray:
    """White-noise level of each gyro axis from third differences (var(d3) = 20 sigma^2)."""
    d3 = np.diff(w, n=3, axis=0)
    return np.sqrt(np.mean(d3 ** 2, axis=0) / 20.0)


def _best_possible(sg: _Signals, R: np.ndarray, n_train: int, cfg: RotationConfig,
                   w: np.ndarray | None = None) -> dict[str, Any]:
    """Upper bound of the model structure: the shortest-horizon prediction ratio with the gain and trim fitted *on
    the hold-out itself* (least squares of the rate change over the horizon on the integrated regressor and a
    constant). When even this stays near 1, no torque gain can improve on holding the rate: the rate changes over
    the horizon are not explained by the commands (disturbance torques, closed-loop feedback, noise)."""
    H = cfg.horizons[0]
    h = max(1, int(round(H * sg.fs)))
    k = np.arange(n_train, len(sg.t) - h)
    if k.size < 10:
        return {}
    C = np.concatenate([np.zeros((1, 4)), np.cumsum(0.5 * (R[1:] + R[:-1]) / sg.fs, axis=0)])
    out: dict[str, Any] = {"horizon_s": h / sg.fs}
    for ax, name in enumerate(AXES):
        ww = sg.gyro if w is None else w
        dw = ww[k + h, ax] - ww[k, ax]
        X = np.column_stack([C[k + h, ax + 1] - C[k, ax + 1], np.full(k.size, h / sg.fs)])
        th, *_ = np.linalg.lstsq(X, dw, rcond=None)
        e = dw - X @ th
        out[name] = {"ratio": float(np.sqrt(np.mean(dw ** 2)) / max(float(np.sqrt(np.mean(e ** 2))), 1e-300)),
                     "gain": float(th[0])}
    return out


def _predict(sg: _Signals, R: np.ndarray, axes: Mapping[str, Mapping[str, Any]], bias: np.ndarray, n_train: int,
             cfg: RotationConfig, extra: np.ndarray | float = 0.0, w: np.ndarray | None = None,
             smooth: np.ndarray | None = None,
             target: str = "raw gyro (unfiltered) at the end of each horizon; start: raw gyro") -> dict[str, Any]:
    """Rate prediction on the hold-out: model (integrated from the measured rate) vs the rate held; ``extra``: terms
    added to the angular acceleration, taken at the start and held over the horizon (no measured rate after the
    start is used); ``w``: the rates the prediction starts from and is compared with (default the raw gyro)."""
    th = np.array([axes[nm]["value"] for nm in AXES])
    wdot = R[:, 1:4] * th + bias
    extra = np.broadcast_to(np.asarray(extra, dtype=float), (len(sg.t), 3))
    F = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (wdot[1:] + wdot[:-1]) / sg.fs, axis=0)])
    if smooth is not None:  # the target is low-passed: so is the model's integrated acceleration (a linear operator)
        F = signal.sosfiltfilt(smooth, F, axis=0)
    w = sg.gyro if w is None else w
    out: dict[str, Any] = {"target": target}
    for H in cfg.horizons:
        h = max(1, int(round(H * sg.fs)))
        k = np.arange(n_train, len(sg.t) - h)
        if k.size < 10:
            continue
        w0, w1 = w[k], w[k + h]
        e_null = w1 - w0
        e_mod = w1 - (w0 + F[k + h] - F[k] + extra[k] * (h / sg.fs))  # gyroscopic terms held from the start
        rn = np.sqrt(np.mean(e_null ** 2, axis=0))
        rm = np.sqrt(np.mean(e_mod ** 2, axis=0))
        rp_n = math.sqrt(float(np.mean(e_null[:, :2] ** 2)))
        rp_m = math.sqrt(float(np.mean(e_mod[:, :2] ** 2)))
        out[f"{H:g}s"] = {"horizon_s": h / sg.fs, "rms_null": rn.tolist(), "rms_model": rm.tolist(),
                          "ratio": (rn / np.maximum(rm, 1e-300)).tolist(),
                          "ratio_roll_pitch": rp_n / max(rp_m, 1e-300), "starts": int(k.size)}
    return out


def fit(flight: Flight, *, known: Mapping[str, float] | None = None, bounds: Any = None, initial: Any = None,
        config: RotationConfig | Mapping[str, Any] | None = None) -> IdentificationResult:
    """Identify b/m, d b/Jx, d b/Jy, k/Jz (plus motor lag and delay) from ``flight`` (module docstring)."""
    t0 = time.perf_counter()
    if isinstance(config, Mapping):
        config = RotationConfig(**config)
    cfg = config or RotationConfig()
    known = dict(known or {})
    warnings: list[str] = []
    states = pd.DataFrame(np.full((flight.n, 12), np.nan), columns=list(STATE_NAMES))
    states.insert(0, "t", flight.t)
    try:
        res = estimate(flight, cfg)
    except (ValueError, np.linalg.LinAlgError) as e:
        return make_result("rotation", flight, np.full(5, np.nan), None, states, known=known, status="failed",
                           message=str(e), elapsed_s=time.perf_counter() - t0, config=asdict(cfg))
    ax = res["axes"]
    bm = res["b_over_m"]
    theta = np.array([bm["value"] if bm else 1.0, ax["roll"]["value"], ax["pitch"]["value"], ax["yaw"]["value"], 1.0])
    sd = np.array([bm["std"] if bm else 1e6, ax["roll"]["std"], ax["pitch"]["std"], ax["yaw"]["std"], 1e6])
    cov = np.diag(sd ** 2)
    ok = bool(np.all(np.isfinite(theta)) and np.all(theta[1:4] > 0))
    status = FitStatus.CONVERGED if ok else FitStatus.NOT_CONVERGED
    msg = (f"equation error in {res['band_hz'][0]:.2g}-{res['band_hz'][1]:.3g} Hz at {res['grid_rate_hz']:.3g} Hz; "
           f"lag {res['lag_s'] * 1e3:.0f} ms, delay {res['delay_s'] * 1e3:.0f} ms")
    if not ok:
        msg += "; a torque gain came out non-positive or non-finite (wrong layout, or no excitation)"
        theta = np.where(np.isfinite(theta) & (theta > 0), theta, 1.0)
    if res["command_rate_hz"] < 20:
        warnings.append(f"commands logged at only {res['command_rate_hz']:.3g} Hz: the band is capped at "
                        f"{res['band_hz'][1]:.3g} Hz and lag/delay below ~{1e3 / res['command_rate_hz']:.0f} ms are "
                        "not resolved")
    diag = {**res, "config": asdict(cfg)}
    r = make_result("rotation", flight, theta, cov, states, known=known, status=status, message=msg,
                    diagnostics=diag, warnings=warnings, elapsed_s=time.perf_counter() - t0, config=asdict(cfg))
    r = r.relabel("Jz_over_Jx", EstimateStatus.UNDETERMINED, "not estimated by the rotation method")
    if bm is None:
        r = r.relabel("b_over_m", EstimateStatus.UNDETERMINED, "no accelerometer: b/m not estimated")
    # the prediction gate: a torque group is identified only when it improves the short-horizon rate prediction
    pred = res["prediction"]
    pred = pred["smoothed"] if cfg.prediction_target == "smoothed" else pred
    hkey = next((k for k in pred if k.endswith("s") and isinstance(pred[k], dict)), None)
    for i, name in enumerate(AXES):
        g = AXIS_GROUP[name]
        if hkey is None:
            r = r.relabel(g, EstimateStatus.UNRELIABLE, "no hold-out prediction possible")
            continue
        ratio = pred[hkey]["ratio"][i]
        note = _iv_gate(res["iv"], name, cfg)
        if ratio < cfg.min_prediction_gain:
            note = "; ".join(x for x in (note, _why(res, name, hkey, ratio, cfg)) if x)
        if note:
            r = r.relabel(g, EstimateStatus.UNRELIABLE, note)
    return r


def _iv_gate(iv: Mapping[str, Any], axis: str, cfg: RotationConfig) -> str:
    """The closed-loop gate (module docstring, "Closed loop"): '' when the group may stand, else why not."""
    a = (iv.get("axes") or {}).get(axis)
    if a is None:
        return ""
    F, t = a["first_stage_F"], a["dwh_t"]
    if iv.get("used") and not a["strong"]:
        return (f"2SLS with weak instruments ({iv['instruments']}): first-stage F {F:.1f} < {cfg.min_first_stage_F:g}"
                f" (partial R^2 {a['partial_r2']:.2f})")
    exogenous = cfg.instruments.startswith("stream:")
    if a["feedback"] and a["strong"] and not exogenous:
        o = iv["ols"][axis]
        return (f"closed-loop feedback: Durbin-Wu-Hausman t {t:+.1f} (|t| >= {cfg.dwh_t:g}; first-stage F {F:.0f}) "
                f"-- least squares {o['value']:.4g} +- {o['std']:.2g} is biased, and the 2SLS instruments "
                f"({iv['instruments']}) come from inside the loop, so they are fed back too when the disturbance "
                f"has memory (2SLS {a['value']:.4g} +- {a['std']:.2g}); an exogenous instrument "
                "(RotationConfig.instruments='stream:NAME', e.g. a logged injected excitation) is needed")
    return ""


def _why(res: Mapping[str, Any], axis: str, hkey: str, ratio: float, cfg: RotationConfig) -> str:
    """The gate's note: the numbers that say why the group does not improve the prediction."""
    tgt = "low-passed gyro" if cfg.prediction_target == "smoothed" else "raw gyro"
    txt = (f"does not improve the {hkey} rate prediction ({tgt}) enough (null/model RMS {ratio:.2f} < "
           f"{cfg.min_prediction_gain})")
    best = res.get("best_possible_ratio", {}).get(axis)
    cl = res.get("closed_loop", {}).get(axis)
    ax = AXES.index(axis)
    if best is not None:
        txt += f"; even the gain fitted on the hold-out itself reaches only {best['ratio']:.2f}"
        if best["ratio"] < cfg.min_prediction_gain:
            txt += " (the rate changes over the horizon are not explained by the commands"
            if cl is not None:
                txt += (f": in band the regressor correlates {cl['corr_regressor_rate']:+.2f} with the rate itself "
                        f"(feedback) and explains {100 * (1 - cl['unexplained_share']):.0f} % of the angular "
                        "acceleration")
            txt += ")"
    if res["command_rate_hz"] < 20:
        txt += f"; commands at {res['command_rate_hz']:.3g} Hz"
    nz = res.get("gyro_noise_rms")
    if nz is not None:
        txt += f"; gyro noise {nz[ax]:.3g} rad/s per sample at {res['grid_rate_hz']:.3g} Hz"
    return txt


def hover_check(result: IdentificationResult, flight: Flight) -> dict[str, Any]:
    """The identified hover thrust fraction ``g / (4 b/m)`` against the autopilot's own figures in
    ``flight.meta.references`` (MOT_THST_HOVER, CTUN.ThH, THR_MID, MPC_THR_HOVER, hover_thrust_estimate, ...):
    relative differences; ``within_5pct`` against the first learned figure present."""
    d = result.diagnostics or {}
    bm = d.get("b_over_m")
    if not bm:
        return {"hover": None, "note": "no b/m (no accelerometer)"}
    n_rot = len(flight.meta.layout.xy)
    h = float(GRAVITY / bm["value"] / n_rot) if bm["value"] > 0 else math.nan
    h_sd = h * bm["std"] / bm["value"] if bm["value"] > 0 else math.nan
    refs = {k: float(v) for k, v in (flight.meta.references or {}).items() if isinstance(v, (int, float))}
    rel = {k: h / v - 1.0 for k, v in refs.items() if v > 0}
    # learned figures first, then the median throttle in flight, then set-up parameters (THR_MID is a stick setting)
    learned = next((k for k in ("MOT_THST_HOVER", "CTUN.ThH_median", "hover_thrust_estimate", "CTUN.ThO_median",
                                "CTUN.ThrOut_median", "MPC_THR_HOVER", "TRIM_THROTTLE", "THR_MID") if k in rel), None)
    return {"hover": h, "hover_std": h_sd, "references": refs, "rel_diff": rel, "compared_with": learned,
            "within_5pct": (abs(rel[learned]) <= 0.05) if learned else None}


def consistency(results: Sequence[Mapping[str, Any]], n_sigma: float = 2.0,
                groups: Sequence[str] = ("db_over_Jx", "db_over_Jy", "k_over_Jz", "b_over_m")) -> dict[str, Any]:
    """Cross-flight consistency of the groups (issue 10 item 6).

    ``results``: one mapping per flight with ``"label"`` and ``"groups"`` ``{group: {"value", "std", "status"}}``
    (as the benchmark rows, or ``{g: asdict(result.groups[g])}``). Per group: the flights with a finite value and
    sigma, the inverse-variance mean and its sigma, the spread (standard deviation of the values), chi^2 / dof about
    the mean, and every pair whose difference exceeds ``n_sigma`` times its combined sigma (flagged). Only
    flights where the group is identified or weak enter the ``identified_*`` figures."""
    out: dict[str, Any] = {"n_sigma": n_sigma, "groups": {}}
    for g in groups:
        rows = []
        for r in results:
            e = (r.get("groups") or {}).get(g)
            if not e or e.get("value") is None or e.get("std") is None:
                continue
            v, sd = float(e["value"]), float(e["std"])
            if math.isfinite(v) and math.isfinite(sd) and sd > 0:
                rows.append((str(r.get("label", "?")), v, sd, str(e.get("status", ""))))
        info: dict[str, Any] = {"n": len(rows), "flights": [{"label": a, "value": v, "std": sd, "status": st}
                                                            for a, v, sd, st in rows]}
        for key, sel in (("all", rows), ("identified", [x for x in rows if x[3] in ("identified", "weak")])):
            if len(sel) < 2:
                info[key] = {"n": len(sel)}
                continue
            vals = np.array([x[1] for x in sel])
            sds = np.array([x[2] for x in sel])
            w = 1.0 / sds ** 2
            mean = float(w @ vals / w.sum())
            chi2 = float(np.sum(((vals - mean) / sds) ** 2))
            pairs = []
            for i in range(len(sel)):
                for j in range(i + 1, len(sel)):
                    z = abs(vals[i] - vals[j]) / math.hypot(sds[i], sds[j])
                    if z > n_sigma:
                        pairs.append({"a": sel[i][0], "b": sel[j][0], "z": float(z)})
            info[key] = {"n": len(sel), "mean": mean, "mean_std": float(1.0 / math.sqrt(w.sum())),
                         "spread_std": float(vals.std(ddof=1)),
                         "rel_spread": float(vals.std(ddof=1) / abs(vals.mean())),
                         "median_rel_std": float(np.median(sds / np.abs(vals))), "chi2_dof": chi2 / (len(sel) - 1),
                         "disagree": pairs, "consistent": not pairs}
        out["groups"][g] = info
    return out


__all__ = ["RotationConfig", "consistency", "estimate", "fit", "hover_check"]
