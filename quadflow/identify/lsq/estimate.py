"""The least-squares fit of a Flight (one job: assemble the blocks into an IdentificationResult).

:func:`fit`: reads the observed channels (never the truth), chooses the windows, builds and solves the
translational and rotational blocks (:mod:`.equations`, :mod:`.covariance`), maps them to the groups
(:mod:`.groups`), judges the status, and runs the free-run simulation (:func:`quadflow.sensitivity.simulate`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np
from scipy.signal import savgol_filter

from ... import sensitivity
from ...errors import ConfigError, IdentificationError
from ...flight import Flight
from ...model import OUTPUT_NAMES, STATE_NAMES
from ...numerics import noise_estimates, smooth_states
from ...numerics import samples as _samples
from ...numerics import sg_len as _sg_len
from ...params import GROUP_NAMES
from ..base import IdentificationResult, Prior, check_flight, make_result, model_for, theta_from_prior
from ..drift import translational_drift
from ..status import EstimateStatus
from .config import _ANG, _NO_INFO, _POS, _VEL, COVARIANCE_METHOD, LINEAR_NAMES, LSQConfig, choose_windows
from .covariance import _block_cov, _cond_scaled, _inv_scaled, _solve_block
from .equations import (
    _eiv_thrust,
    _kernel,
    _kernel_integral,
    _midpoints,
    _regressors,
    command_directions,
    command_resolution,
    eiv_commands,
)
from .groups import _to_groups, nonpositive_groups


def _status_message(beta: np.ndarray, theta: np.ndarray, theta_cov: np.ndarray | None, conds: dict[str, float],
                    unexcited: list[str], trans_src: str | None, rz_failed: bool, md_info: dict[str, Any],
                    inflation: dict[str, Any], n_rows: dict[str, int], cfg: LSQConfig, layout: str,
                    withheld: Mapping[str, Mapping[str, Any]] | None = None) -> tuple[str, str]:
    """Status and a message that says what happened and what to do (``failed`` / ``not_converged`` /
    ``converged``). ``withheld``: the non-positive groups (:func:`.groups.nonpositive_groups`), withheld one by
    one while the other groups stand; the message names them."""
    status, message = _status_core(beta, theta, theta_cov, conds, unexcited, trans_src, rz_failed, md_info,
                                   inflation, n_rows, cfg, layout, set(withheld or {}))
    if withheld:
        message += "; withheld: " + "; ".join(f"{g} {w['note']}" for g, w in withheld.items())
    return status, message


def _status_core(beta: np.ndarray, theta: np.ndarray, theta_cov: np.ndarray | None, conds: dict[str, float],
                 unexcited: list[str], trans_src: str | None, rz_failed: bool, md_info: dict[str, Any],
                 inflation: dict[str, Any], n_rows: dict[str, int], cfg: LSQConfig, layout: str,
                 withheld: set[str]) -> tuple[str, str]:
    axes = {"b_over_m": "translational (thrust)", "db_over_Jx": "roll", "db_over_Jy": "pitch", "k_over_Jz": "yaw"}
    for g, v in zip(("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz"), beta[:4]):
        if g in unexcited or g in withheld or (g == "b_over_m" and trans_src is None):
            continue
        if not (np.isfinite(v) and v > 0):
            hint = ("check the thrust curve that turned the motor outputs into commands (meta.thrust_curve) and the "
                    "frames (z up)" if g == "b_over_m" else
                    f"check that the rotor layout ({layout}) and the motor order match the vehicle: a '+' / 'X' "
                    "or motor-numbering mismatch flips or mixes the torques (pass layout= to the reader, --layout on "
                    "the command line)")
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
            est = (est_t + est_a)[j]
            assert est is not None  # sig_meta[j] == 0 for a channel in use: estimated above
            noise_how[c] = "estimated here: " + est.method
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
    # state-dependent factors over each sample interval (commands U[:-1] held over each): at its start, its
    # Hermite midpoint and its end, integrated against the kernel by Simpson's rule (_kernel_integral)
    S_m = _midpoints(t, Y, win["smooth_window"], cfg.smooth_polyorder, model)
    S_t, S_tm = S_s, S_m
    if win["smooth_window_trans"] != win["smooth_window"]:  # thrust direction R(alpha) e3: its own window
        S_t = smooth_states(t, Y, win["smooth_window_trans"], cfg.smooth_polyorder, model)
        S_tm = _midpoints(t, Y, win["smooth_window_trans"], cfg.smooth_polyorder, model)
    Uh = U[:-1]
    U0 = np.zeros_like(Uh)
    thr3 = [_regressors(model, X, Uh)["thrust"] for X in (S_t[:-1], S_tm, S_t[1:])]
    cpl3 = [_regressors(model, X, U0)["coupling"] for X in (S_s[:-1], S_m, S_s[1:])]
    torque = _regressors(model, S_m, Uh)["torque"]  # the torques depend on the held commands only
    # the commands' own errors (a log's whole PWM microseconds): errors in variables of the thrust and torques
    sig_u, cmd_how = command_resolution(U, flight.meta.thrust_curve)
    sig_u = sig_u[:-1]
    cdir = command_directions(model, S_tm, Uh)
    eiv_cmd: dict[str, float] = {}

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
    drag: dict[str, Any] | None = None
    drift: dict[str, Any] | None = None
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
        Xw, Lw, sw = [], [], []
        for a in range(3):
            L = np.correlate(T3[:, a], kern_t, mode="valid")
            if a == 2:
                L = L + model.gravity * wt.sum()
            cols = [_kernel_integral(thr3[0][:, a], thr3[1][:, a], thr3[2][:, a], Jt, dt)]
            if cfg.drag:  # linear drag: v' = ... - c v
                cols.append(-_kernel_integral(S_s[:-1, 3 + a], S_m[:, 3 + a], S_s[1:, 3 + a], Jt, dt))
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
        eiv_t = _eiv_thrust(model, S_tm, Uh, infl_rows, wt, float(beta_t[0]), sig[3:6], sgt,
                            cfg.smooth_polyorder)
        eiv = np.zeros((p_t, p_t))
        eiv[0, 0] = eiv_t
        C_u, rss_u = eiv_commands([Xw[a] @ Ai_t for a in range(3)],
                                  [wts[a] * beta_t[0] * cdir["thrust"][:, :, a].T for a in range(3)], wt, sig_u)
        eiv = eiv + C_u
        eiv_cmd["b_over_m"] = float(C_u[0, 0])
        bw_t = cfg.hac_factor * (2 * Jt + sgt)
        cov_t, info_t = _block_cov(Xw, es, sw, kern_t, bw_t, eiv, rss_u)
        beta[0], cov[0, 0] = beta_t[0], cov_t[0, 0]
        # b/m on each half of the flight (diagnostics only: the fit's numbers are unchanged by it)
        eiv_t_all, rss_t_all = eiv.copy(), float(rss_u)
        drift = translational_drift(Xw, Lw, lambda Xh, eh, ratio: float(
            _block_cov(Xh, eh, sw, kern_t, bw_t, eiv_t_all * ratio, 0.5 * rss_t_all)[0][0, 0]))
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
    # interval means of delta by Simpson's rule (ends and Hermite midpoint; the model's Euler kinematics give alpha')
    if model.small_angle:
        delta_bar = np.zeros((n - 1, 3))
    else:
        delta = S_s[:, 9:12] - angd_s
        th_any = np.broadcast_to(np.array([1.0, 1.0, 1.0, 1.0, 2.0]), (n - 1, 5)).copy()
        delta_m = S_m[:, 9:12] - model.f(0.0, S_m, U0, th_any)[:, 6:9]
        delta_bar = (delta[:-1] + 4.0 * delta_m + delta[1:]) / 6.0
    gnames = ("db_over_Jx", "db_over_Jy", "k_over_Jz")
    Ls, Xs = [], []
    for i in range(3):
        Ls.append(np.correlate(ang[:, i], c2r, mode="valid") - np.correlate(delta_bar[:, i], c1r, mode="valid"))
        Xs.append(np.column_stack([np.correlate(torque[:, i], wr, mode="valid"),
                                   _kernel_integral(cpl3[0][:, i], cpl3[1][:, i], cpl3[2][:, i], Jr, dt)]))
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
        lo_i, hi_i = bnd.get(gnames[i], (-np.inf, np.inf))
        b_i = np.array([1.0, 0.0])  # placeholders for dropped columns (uninformative variance below)
        C = np.diag([_NO_INFO**2, _NO_INFO**2])
        cond, res = math.inf, L
        info: dict[str, Any] = {}
        if keep.any():
            Xk = X[:, keep]
            bk, act = _solve_block(L, Xk, np.array([lo_i, -np.inf])[keep], np.array([hi_i, np.inf])[keep])
            if act:
                bound_active.append(gnames[i])
            cond = _cond_scaled(Xk.T @ Xk) if keep.all() else 1.0
            res = L - Xk @ bk
            Dk = (bk[0] * cdir["torque"][:, :, i].T if keep[0] else np.zeros_like(sig_u))
            C_u, rss_u = eiv_commands([Xk @ _inv_scaled(Xk.T @ Xk)], [Dk], wr, sig_u)
            eiv_cmd[gnames[i]] = float(C_u[0, 0])
            Ck, info = _block_cov([Xk], [res], [float(sig[3 + i])], c2r, bw_r, C_u, rss_u)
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
    # a group that comes out non-positive (a real log the model does not describe, or a group the data do not
    # determine) is withheld on its own, with the reason; the other groups stand (the blocks are separate
    # regressions). Never on a flight whose groups all come out positive: nothing below changes there.
    skip = set(unexcited) | ({"b_over_m"} if trans_src is None else set())
    withheld = nonpositive_groups(beta, cov, skip, flight.meta.layout.name)
    # Jz/Jx enters only through d b/Jx, d b/Jy and the roll/pitch coupling coefficients (_to_groups): it is mapped
    # unless one of those two is withheld; a withheld b/m or k/Jz gets a placeholder for the mapping only
    torque_withheld = [g for g in withheld if g in ("db_over_Jx", "db_over_Jy")]
    beta_map, cov_map = beta, cov
    if withheld and not torque_withheld:
        beta_map, cov_map = beta.copy(), cov.copy()
        for g in withheld:
            i = ("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz").index(g)
            beta_map[i] = 1.0
            cov_map[i, :] = 0.0
            cov_map[:, i] = 0.0
            cov_map[i, i] = _NO_INFO**2
    if torque_withheld:
        # the coupling coefficients map to Jz/Jx only through positive d b/Jx, d b/Jy: no minimum-distance step;
        # the torque groups are their linear estimates (the rotational blocks are separate), Jz/Jx withheld
        theta = np.append(beta[:4].copy(), 1.0)
        theta_cov = np.zeros((5, 5))
        theta_cov[:4, :4] = cov[:4, :4]
        theta_cov[4, 4] = _NO_INFO**2
        md_info = {"iterations": 0, "chi2": math.nan, "dof": 2, "rz_start": float(rz0), "rz_at_bound": False,
                   "skipped": f"{', '.join(torque_withheld)} not positive: Jz_over_Jx not mapped"}
    else:
        theta, theta_cov, md_info = _to_groups(beta_map, cov_map, rz0, bnd.get("Jz_over_Jx"))
    if withheld and theta_cov is not None:
        theta = theta.copy()
        theta_cov = theta_cov.copy()
        for g in withheld:
            i = GROUP_NAMES.index(g)
            theta[i] = 1.0  # placeholder with an uninformative variance (NaN in the returned theta, see below)
            theta_cov[i, :] = 0.0
            theta_cov[:, i] = 0.0
            theta_cov[i, i] = _NO_INFO**2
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
                                      inflation, n_rows, cfg, flight.meta.layout.name, withheld)
    for g, w in withheld.items():
        warnings.append(f"{g} {w['note']}")
    for g, cn in conds.items():
        if cfg.warn_condition < cn <= cfg.max_condition:
            warnings.append(f"weak excitation of {g}: condition number {cn:.3g} of its normal equations (torque and "
                            "gyroscopic-coupling regressors nearly collinear): fly faster rotations about the other "
                            "axes, or expect a large sigma")
    for g in bound_active:
        warnings.append(f"{g} estimate is at its bound")
    if md_info["rz_at_bound"]:
        warnings.append("Jz_over_Jx estimate is at its bound")
    if drag is not None and abs(drag["value"]) > 3.0 * drag["std"] and abs(drag["value"]) > cfg.drag_warn_per_s:
        warnings.append(f"the translational equations show linear drag c/m = {drag['value']:.3g} ± "
                        f"{drag['std']:.2g} 1/s, which the model lacks: least squares estimated it as a nuisance so "
                        "that b_over_m is not biased by it; identifiers using the drag-free model (EKF, PINN) may be "
                        "biased by it")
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
    elif (np.all(np.isfinite(theta)) and np.all(theta > 0) and not unexcited and not dropped[0] and not rz_failed
          and not withheld):
        Sf = sensitivity.simulate(model, s0, U[:-1], dt, theta)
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
        "eiv_var_commands": eiv_cmd,
        "command_resolution": {"method": cmd_how, "median_sigma": float(np.median(sig_u)) if sig_u.size else 0.0},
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
        "drift": drift,
        "withheld_groups": {g: {k: v for k, v in w.items()} for g, w in withheld.items()},
    }
    result = make_result("lsq", flight, theta, theta_cov, Sf, known=prior.known, status=status, message=message,
                         diagnostics=diagnostics, warnings=warnings, elapsed_s=elapsed, config=cfg.to_dict(),
                         gravity=model.gravity, states_kind="free_run")
    extra = _check_param_bounds(result, prior.bounds)
    if extra:
        result = replace(result, warnings=tuple(dict.fromkeys(list(result.warnings) + extra)))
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
            result = replace(result, theta=th_out, theta_cov=cov_out)
    if withheld:
        result = _label_withheld(result, withheld)
        result = _distrust_with_impossible(result, withheld)
    return result


def _distrust_with_impossible(result: IdentificationResult, withheld: Mapping[str, Mapping[str, Any]]
                              ) -> IdentificationResult:
    """A physically impossible group is evidence against the assumptions every group of its block shares: an
    impossible torque group points at the layout or motor order (which mix the torques of all three axes), an
    impossible b/m at the thrust curve or the frames (which scale every group). The groups that came out positive
    beside it are labelled ``unreliable`` (shown, never in a summary), as are the figures and parameters derived
    from them, and their theta is NaN, so the EKF and the PINN start them from the log
    (:func:`quadflow.identify.start.partial_start`), not from these values."""
    from ..identifiability import DERIVED_USES, depends_on

    impossible = [g for g, w in withheld.items() if w["impossible"]]
    if not impossible:
        return result
    if "b_over_m" in impossible:
        suspect = [g for g in GROUP_NAMES if g not in withheld]
        why = ("b_over_m came out physically impossible in the same fit: the thrust curve or the frames are "
               "suspect, so this value is not reliable")
    else:
        suspect = [g for g in ("db_over_Jx", "db_over_Jy", "k_over_Jz", "Jz_over_Jx") if g not in withheld]
        why = (f"{', '.join(impossible)} came out physically impossible in the same fit: the rotor layout or the "
               "motor order is suspect (it mixes the torques of every axis), so this value is not reliable")
    r = result
    theta = None if r.theta is None else np.array(r.theta, dtype=float)
    bad = set()
    for g in suspect:
        e = r.groups.get(g)
        if e is None or e.value is None:
            continue
        r = r.relabel(g, EstimateStatus.UNRELIABLE, why)
        bad.add(g)
        if theta is not None:
            theta[GROUP_NAMES.index(g)] = np.nan
    if not bad:
        return r
    for name, e in r.derived.items():
        if e.value is not None and DERIVED_USES.get(name, frozenset(GROUP_NAMES)) & bad:
            r = r.relabel(name, EstimateStatus.UNRELIABLE, why)
    for p, e in r.params.items():
        if e.value is not None and e.status != EstimateStatus.KNOWN and depends_on(p, r.known) & bad:
            r = r.relabel(p, EstimateStatus.UNRELIABLE, why)
    return r if theta is None else replace(r, theta=theta)


def _label_withheld(result: IdentificationResult, withheld: Mapping[str, Mapping[str, Any]]) -> IdentificationResult:
    """The non-positive groups with their own status (``physically impossible`` or ``not determined``, no number)
    and the reason; Jz/Jx, when the torque groups could not be mapped, says why it is withheld."""
    groups = dict(result.groups)
    for g, w in withheld.items():
        e = groups[g]
        st = EstimateStatus.IMPOSSIBLE if w["impossible"] else EstimateStatus.UNDETERMINED
        groups[g] = replace(e, value=None, std=None, status=st, note=str(w["note"]))
    torque = [g for g in withheld if g != "b_over_m"]
    rz = groups.get("Jz_over_Jx")
    if torque and rz is not None and rz.value is None:
        groups["Jz_over_Jx"] = replace(rz, status=EstimateStatus.UNDETERMINED,
                                       note=f"not mapped: it enters through d b/Jx and d b/Jy, and {', '.join(torque)} "
                                            "is withheld")
    return replace(result, groups=groups)


def _observed(flight: Flight) -> tuple[str, ...]:
    """The channels an identifier may fit (never a simulation's true states)."""
    if hasattr(flight, "observed_channels"):
        return tuple(flight.observed_channels())
    states = flight.available_states() if flight.meta.state_source == "autopilot_estimate" else ()
    return tuple(c for c in STATE_NAMES if c in flight.measurements.columns or c in states)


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

