"""Validation of the rotational fit (one job: the hold-out rate prediction and what the gates say): the model's
rate prediction against holding the rate, the best ratio the model structure allows, the gyro noise level, and
the notes of the closed-loop and prediction gates."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy import signal

from .config import AXES, RotationConfig
from .signals import _Signals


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



def _iv_gate(iv: Mapping[str, Any], axis: str, cfg: RotationConfig) -> str:
    """The closed-loop gate (package docstring, "Closed loop"): '' when the group may stand, else why not."""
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

