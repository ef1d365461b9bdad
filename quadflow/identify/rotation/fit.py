"""The rotational fit (one job: :func:`estimate`, the equation-error fit as a plain dict, and :func:`fit`, the
:class:`~quadflow.identify.base.IdentificationResult` with the prediction and closed-loop gates applied); the
method is described in :mod:`quadflow.identify.rotation`."""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import asdict, replace
from typing import Any

import numpy as np
import pandas as pd
from scipy import signal

from ...flight import Flight
from ...model import GRAVITY, STATE_NAMES
from ..base import EstimateStatus, FitStatus, IdentificationResult, make_result
from .config import AXES, AXIS_GROUP, RotationConfig
from .output_error import refine
from .prediction import _best_possible, _iv_gate, _noise_rms, _predict, _why
from .regression import (
    _gyro_products,
    _hac_cov,
    _hac_var,
    _instruments,
    _iv_cost,
    _iv_fit,
    _joint_cov,
    _search,
    _spectral_cov,
    _spectral_nper,
)
from .signals import _bandpass, _choose_band, _deriv, _effective, _fit_gyro, _signals, _simpson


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
    nper = _spectral_nper(len(ydat), sg.fs, lo)
    axes: dict[str, dict[str, Any]] = {}
    gyro_coef = np.zeros(3)
    coefs, resid = [], []
    for ax, name in enumerate(AXES):
        X, y = design(Rb, ax), ydat[:, ax]
        c, *_ = np.linalg.lstsq(X, y, rcond=None)
        e = y - X @ c
        coefs.append(c)
        resid.append(e)
        V = _spectral_cov(X, e, nper)
        Vh, L = _hac_cov(X, e, max_lag)
        x = X[:, 0]
        sxx = float(x @ x)
        th = float(c[0])
        ols_sd = math.sqrt(float(e @ e) / max(len(e) - X.shape[1], 1) * float(np.linalg.pinv(X.T @ X)[0, 0]))
        r2 = 1.0 - float(e @ e) / float(y @ y) if float(y @ y) > 0 else math.nan
        axes[name] = {"value": th, "std": math.sqrt(max(float(V[0, 0]), 0.0)), "std_lag_delay_fixed":
                      math.sqrt(max(float(V[0, 0]), 0.0)), "ols_std": ols_sd,
                      "hac_std_lag_delay_fixed": math.sqrt(max(float(Vh[0, 0]), 0.0)), "hac_lags": L,
                      "r2_in_band": r2, "excitation_rms": float(np.sqrt(sxx / len(x)))}
        if Pb is not None:
            gyro_coef[ax] = float(c[1])
            axes[name]["gyroscopic_coef"] = float(c[1])
            axes[name]["gyroscopic_coef_std"] = math.sqrt(max(float(V[1, 1]), 0.0))
            axes[name]["gyroscopic_coef_physical"] = bool(abs(c[1]) <= 1.0)  # |(Jy - Jz) / Jx| <= 1 etc.
    # joint sandwich over (gains, gyroscopic coefficients, lag, delay), spectral meat (regression._spectral_meat):
    # the gains' sigma includes the lag/delay uncertainty (their trade-off is the dominant error at 50 Hz)
    joint = _joint_cov(bp, lag, delay, lmax, dmax, Rb, design, coefs, resid, yvar, axes_search, nper)
    if joint is not None:
        Vj, kp, Lj = joint
        for ax, name in enumerate(AXES):
            axes[name]["std"] = math.sqrt(max(float(Vj[ax * kp, ax * kp]), 0.0))
        lag_sd, delay_sd = math.sqrt(max(float(Vj[-2, -2]), 0.0)), math.sqrt(max(float(Vj[-1, -1]), 0.0))
        refine_info.update({"lag_std_s": lag_sd, "delay_std_s": delay_sd, "spectral_nperseg": Lj,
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
    w_s = signal.sosfiltfilt(sos_lp, sg.gyro, axis=0)
    pred = _predictions(sg, R, axes, bias, n_train, cfg, w_s, sos_lp, hi)
    # the output-error refinement on the rates and the rule that picks the stage (package docstring)
    oe_info, oe_pred, R_oe = _output_error(sg, sos_lp, tr, P, axes, gyro_coef, bias, lag, delay, lmax, dmax,
                                           iv_info, pred, n_train, cfg, w_s, hi)
    oe_info["equation_error"].update({k: refine_info.get(k) for k in ("lag_std_s", "delay_std_s")})
    if oe_info.get("used") and oe_pred is not None and R_oe is not None:
        oe = oe_info["estimate"]
        for name in AXES:
            a, o = axes[name], oe["axes"][name]
            a.update({"ee_value": a["value"], "ee_std": a["std"], "value": o["value"], "std": o["std"],
                      "estimator": "output error"})
            if Pb is not None:
                a.update({"gyroscopic_coef": o["gyroscopic_coef"], "gyroscopic_coef_std": o["gyroscopic_coef_std"]})
        refine_info = {**refine_info, "ee_lag_s": lag, "ee_delay_s": delay, "lag_std_s": oe["lag_std_s"],
                       "delay_std_s": oe["delay_std_s"], "corr_lag_delay": oe["corr_lag_delay"],
                       "criterion": "output error (multiple shooting on the rates)"}
        lag, delay, R, pred = oe["lag_s"], oe["delay_s"], R_oe, oe_pred
        bias, gyro_coef = np.array(oe["trim_torque"]), np.array(oe["gyro_coef"])
    # why a prediction may fail: closed-loop indicators (package docstring, "Diagnostics")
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
            "gyro_noise_rms": _noise_rms(sg.gyro).tolist(), "output_error": oe_info}


def _predictions(sg: Any, R: np.ndarray, axes: Mapping[str, Any], bias: np.ndarray, n_train: int,
                 cfg: RotationConfig, w_s: np.ndarray, sos_lp: np.ndarray, hi: float) -> dict[str, Any]:
    """The hold-out prediction against the raw gyro and, under ``"smoothed"``, against the gyro low-passed
    zero-phase at the band's upper edge (so that white gyro noise, which no model can predict, does not cap the
    ratio; it does for yaw, whose 0.1 s change is small)."""
    pred = _predict(sg, R, axes, bias, n_train, cfg)
    pred["smoothed"] = _predict(sg, R, axes, bias, n_train, cfg, w=w_s, smooth=sos_lp,
                                target=f"gyro low-passed zero-phase (Butterworth 2, {hi:.3g} Hz, forward-backward) at "
                                       "the end of each horizon; start: the same; the model's integrated "
                                       "acceleration through the same filter")
    pred["smoothed"]["cutoff_hz"] = hi
    return pred


def _score(pred: Mapping[str, Any], cfg: RotationConfig) -> float:
    """The stage-choice score: mean over the three axes of model RMS / null RMS at the shortest horizon, against the
    gate's target (lower is better; nan without a hold-out prediction)."""
    p = pred["smoothed"] if cfg.prediction_target == "smoothed" else pred
    hkey = next((k for k in p if k.endswith("s") and isinstance(p[k], dict)), None)
    return math.nan if hkey is None else float(np.mean(1.0 / np.asarray(p[hkey]["ratio"])))


def _output_error(sg: Any, sos_lp: np.ndarray, tr: slice, P: np.ndarray, axes: Mapping[str, Any],
                  gyro_coef: np.ndarray, bias: np.ndarray, lag: float, delay: float, lmax: float, dmax: float,
                  iv_info: Mapping[str, Any], pred: dict[str, Any], n_train: int, cfg: RotationConfig,
                  w_s: np.ndarray, hi: float) -> tuple[dict[str, Any], dict[str, Any] | None, np.ndarray | None]:
    """Run :func:`.output_error.refine` from the equation-error estimate and apply the choice rule (package
    docstring): returns the diagnostics (``used``, ``rule``, both stages' estimates and scores), the output-error
    prediction and regressors (None when it did not run)."""
    info: dict[str, Any] = {"config": cfg.output_error, "used": False}
    ee: dict[str, Any] = {"axes": {nm: {"value": axes[nm]["value"], "std": axes[nm]["std"]} for nm in AXES},
          "lag_s": lag,
          "delay_s": delay, "prediction_score": _score(pred, cfg)}
    info["equation_error"] = ee
    if cfg.output_error == "off":
        info["reason"] = "output_error='off'"
        return info, None, None
    if iv_info.get("used"):
        info["reason"] = ("2SLS used: the output-error refinement is least squares and would bring the closed-loop "
                          "bias back")
        return info, None, None
    try:
        oe = refine(sg, sos_lp, tr.start, tr.stop, P, [axes[nm]["value"] for nm in AXES], gyro_coef, bias, lag,
                    delay, lmax, dmax, cfg)
    except (ValueError, np.linalg.LinAlgError) as e:
        info["reason"] = f"output error failed: {e}"
        return info, None, None
    R_oe = _effective(sg, oe["lag_s"], oe["delay_s"])
    oe_pred = _predictions(sg, R_oe, oe["axes"], np.array(oe["trim_torque"]), n_train, cfg, w_s, sos_lp, hi)
    oe["prediction_score"] = _score(oe_pred, cfg)
    oe["prediction_0.1s_smoothed"] = next((v["ratio"] for k, v in oe_pred["smoothed"].items()
                                           if k.endswith("s") and isinstance(v, dict)), None)
    better = bool(oe["prediction_score"] <= ee["prediction_score"] * (1.0 + cfg.oe_prediction_tol))
    predicts = bool(oe["prediction_score"] < 1.0)  # else OE's own optimum drifts toward the null model
    use = bool(cfg.output_error == "auto" and oe["converged"] and better and predicts)
    info.update({"estimate": oe, "used": use, "rule": (
        "output error when it converged (least squares succeeded, gains positive, sigmas finite) and its hold-out "
        "prediction score (mean over the axes of model/null RMS at the shortest horizon) is below 1 (it predicts "
        f"better than holding the rate) and at most the equation error's (+{100 * cfg.oe_prediction_tol:g} %): "
        f"converged {oe['converged']}, score {oe['prediction_score']:.4f} vs {ee['prediction_score']:.4f}"
        + ("" if cfg.output_error == "auto" else "; output_error='report': reported only"))})
    return info, oe_pred, R_oe



def fit(flight: Flight, *, known: Mapping[str, float] | None = None, bounds: Any = None, initial: Any = None,
        config: RotationConfig | Mapping[str, Any] | None = None) -> IdentificationResult:
    """Identify b/m, d b/Jx, d b/Jy, k/Jz (plus motor lag and delay) from ``flight`` (package docstring)."""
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
    oe = res["output_error"]
    stage = (f"output error on the rates ({oe['estimate']['window_s']:.2g} s windows, low-passed at "
             f"{res['band_hz'][1]:.3g} Hz) from equation error" if oe["used"] else "equation error")
    msg = (f"{stage} in {res['band_hz'][0]:.2g}-{res['band_hz'][1]:.3g} Hz at {res['grid_rate_hz']:.3g} Hz; "
           f"lag {res['lag_s'] * 1e3:.0f} ms, delay {res['delay_s'] * 1e3:.0f} ms")
    if oe["config"] != "off":
        msg += "; " + (f"{'output error chosen' if oe['used'] else 'equation error kept'} by the rule: {oe['rule']}"
                       if oe.get("rule") else f"output error not used: {oe.get('reason')}")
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
    gated: list[str] = []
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
            gated.append(f"{g} not identified: {note}")
    if gated:  # the reason goes to the printout and the reports, not only to the JSON's group notes
        r = replace(r, warnings=(*r.warnings, *gated))
    return r

