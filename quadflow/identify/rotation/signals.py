"""Signals of the rotational fit (one job: the flight's streams on a uniform grid and the operators applied to
them): gyro and torque regressors from the streams (or the mixer reconstruction), cubic-spline command
reconstruction, input delay and first-order motor lag, Simpson weighting, band choice (coherence) and band-pass."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import signal

from ...autopilots.px4 import px4_allocation, px4_quad_mix
from ...flight import Flight
from ..mixer import reconstruct, reconstruct_px4
from .config import RotationConfig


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
        alloc = (flight.meta.extra or {}).get("px4_allocation")
        try:
            if alloc is not None and mx.v.shape[1] >= 4:  # PX4: torque/thrust set-points through CA_ROTOR*
                mix = np.asarray(alloc["mix"])
                if alloc.get("from_layout"):  # no CA_ROTOR* in the log: the allocation of the flight's own layout
                    mix = px4_quad_mix(px4_allocation({}, flight.meta.layout, 4)[0])
                rec = reconstruct_px4(mx.t, mx.v[:, :4], tu, T, flight.meta.layout, mix)
            else:
                rec = reconstruct(mx.t, mx.v[:, :3], tu, T, flight.meta.layout)
        except ValueError as e:
            check = {"usable": False, "error": str(e)}
            rec = None
        if rec is not None:
            check = dict(rec.info)
            faster = rec.info["mixer_rate_hz"] > 1.2 * _rate(tu)
            check["used"] = bool(cfg.commands == "mixer" or (rec.usable and faster))
            if check["used"]:
                tsum = rec.tsum if rec.tsum is not None else np.interp(mx.t, tu, Rc[:, 0])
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

_INT_HZ = 400.0
"""Smallest rate at which :func:`_integrated` integrates the regressors [Hz]: the cumulative trapezoid's gain error
``(wh)^2 / 12`` is then below 0.2 % up to 10 Hz (3 % at 5 Hz if it integrated 50 Hz samples)."""


def _integrated(sg: _Signals, lag: float, delay: float) -> np.ndarray:
    """The running integral (n, 4) of :func:`_effective`'s regressors on the grid, from the grid's first time [s]:
    the same reconstruction (cubic spline), delay and exact first-order-hold lag, applied and integrated
    (trapezoid) on a grid of at least :data:`_INT_HZ`, then taken at the grid times (the output-error model,
    :mod:`.output_error`)."""
    m = max(1, int(math.ceil(_INT_HZ / sg.fs - 1e-9)))
    tf = sg.t[0] + np.arange((len(sg.t) - 1) * m + 1) / (sg.fs * m)
    x = _spline(sg.tu, sg.Rc, tf - delay)
    if lag > 0:
        x = _lag_filter(x, sg.fs * m, lag)
    c = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(0.5 * (x[1:] + x[:-1]), axis=0) / (sg.fs * m)])
    return c[::m]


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
