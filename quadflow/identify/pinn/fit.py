"""The PINN identifier's entry point (one job: run the stages of one fit and judge the result).

:func:`fit` prepares the data (:mod:`.data`), trains the networks (:mod:`.training`), refines the groups and
computes their covariance on the exact dynamics (:mod:`.polish`), and sets the status from the checks listed in
the package docstring; the diagnostics are a :class:`~.diagnostics.PINNDiagnostics`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from ...errors import ConfigError, IdentificationError
from ...flight import Flight
from ...model import STATE_NAMES
from ..base import IdentificationResult, Prior, check_flight, make_result, model_for
from .config import PINNConfig
from .data import OUT6, free_groups, group_bounds, initial_theta, noise_from_data, observations, spread
from .diagnostics import HISTORY_COLUMNS, PINNDiagnostics
from .polish import GAP_TOL, MISFIT_TOL, input_quantum, output_error_refine
from .training import Diverged, Fitter, resolve_device, torch_threads

METHOD = "pinn"


def fit(flight: Flight, *, known: Mapping[str, float] | None = None,
        bounds: Mapping[str, tuple[float, float]] | None = None, initial: Mapping[str, float] | None = None,
        config: PINNConfig | Mapping[str, Any] | None = None) -> IdentificationResult:
    """Identify the groups (and, with anchors, the physical parameters) of ``flight`` with a PINN.

    Parameters
    ----------
    flight
        The mission; its observed state channels (:meth:`Flight.observed_channels`: measured channels, or a log's
        own state estimate; a channel without data is missing, a NaN sample is left out) are the data, with the
        noise of ``meta.noise`` (estimated from the data where unknown). The truth of a simulation is never read.
    known, bounds, initial
        See :mod:`quadflow.identify.base`. Group bounds are enforced by projection (with
        ``parameterisation="physical"`` the physical-parameter bounds too, in the network stages).
    config
        :class:`PINNConfig` (or a mapping of its fields). Default: the windowed, integrated-residual PINN followed
        by the output-error refinement.

    Returns
    -------
    IdentificationResult
        ``method="pinn"``; ``states`` the networks' reconstruction on the data grid (t and 12 states);
        ``theta_cov`` the calibrated covariance (module docstring); ``diagnostics``: loss history per stage
        (``[iteration, total, data, physics, continuity, gamma]`` rows), final losses, timing per stage [s],
        device, windows, initial guess, the PINN's own estimate (``theta_pinn``), the refinement
        (``output_error``), per-channel noise (stated, used in training, re-estimated) and residual checks.
    """
    t_all = time.perf_counter()
    if config is None:
        cfg = PINNConfig()
    elif isinstance(config, PINNConfig):
        cfg = config
    elif isinstance(config, Mapping):
        cfg = PINNConfig.from_mapping(config)
    else:
        raise ConfigError(f"config must be a PINNConfig or a mapping of its fields, got {type(config).__name__}")
    if not isinstance(flight, Flight):
        raise ConfigError(f"flight must be a quadflow Flight, got {type(flight).__name__}")
    prior = Prior.build(known, bounds, initial)
    warnings = check_flight(flight, min_duration=1.0)
    if flight.n < 20:
        raise IdentificationError(f"flight {flight.meta.mission!r} has {flight.n} samples; the PINN needs >= 20")
    chans, Y, sig_meta = observations(flight, warnings)
    if cfg.residual == "second_order" and not all(STATE_NAMES[i] in chans for i in OUT6):
        raise IdentificationError(
            f"residual='second_order' needs the six outputs {[STATE_NAMES[i] for i in OUT6]} measured; flight "
            f"measures {list(chans)}")
    missing = [c for c in STATE_NAMES if c not in chans]
    if missing:
        warnings.append(f"channels {missing} are not observed: the PINN reconstructs them from the dynamics")
    # noise: the flight's figure (estimated from the data where unknown), floored for training at a fraction of
    # the channel's spread so that a smooth (filtered) channel with a tiny stated sigma cannot dominate the loss
    sig0 = sig_meta.copy()
    est = []
    for i, c in enumerate(chans):
        if not sig0[i] > 0:
            sig0[i] = noise_from_data(Y[:, i])
            est.append(c)
    if est:
        warnings.append(f"noise of {est} unknown: estimated from the data")
    spread_ = np.array([spread(Y[:, i]) for i in range(len(chans))])
    sig_train = np.maximum(sig0, np.maximum(cfg.sigma_floor * spread_, 1e-9))
    floored = [c for c, a, t in zip(chans, sig0, sig_train) if t > a * (1 + 1e-9)]
    if floored:
        warnings.append(f"stated noise of {floored} is below {cfg.sigma_floor:.0%} of the channel's spread (a smooth "
                        "or filtered channel): floored there in the network stages, re-estimated from the "
                        "output-error residuals")
    sig_min = np.maximum(sig0, 1e-7 * spread_)
    device = resolve_device(cfg.device)
    model = model_for(flight, small_angle=cfg.small_angle)
    theta0, init_source = initial_theta(flight, prior, cfg, model, warnings)

    with torch_threads(cfg.num_threads) as n_threads:  # the caller's thread count is restored on exit
        fitter = Fitter(flight, prior, cfg, theta0, chans, Y, sig_train, device)
        try:
            lb_ok, lb_msg, stage_t = fitter.train()
            diverged = None
        except Diverged as e:
            lb_ok, lb_msg, stage_t, diverged = False, str(e), {}, str(e)
        theta_pinn = fitter.theta().detach().cpu().numpy().astype(float)
        final = {k: float(v.detach()) for k, v in fitter.losses(cfg.gamma, 0.0).items()}
        S = fitter.grid_states()
        holdout = fitter.holdout_score()
    # post-hoc residual checks of the networks' reconstruction on the data grid
    with torch.no_grad():
        pred = model.rk4_step(torch.tensor(S[:-1], dtype=torch.float64), torch.tensor(flight.U[:-1]),
                              torch.tensor(theta_pinn, dtype=torch.float64), flight.dt, cfg.rk4_substeps).numpy()
    r = S[1:] - pred  # (N-1, 12) one-step equation error of the reconstruction
    steps = fitter.prob.L if cfg.window is not None else int(round(1.0 / flight.dt))
    ch = fitter.prob.ch
    drift = np.sqrt(np.mean(r[:, ch] ** 2, axis=0)) * math.sqrt(steps)
    fin = np.isfinite(Y)
    fit_res = np.where(fin, S[:, ch] - np.where(fin, Y, 0.0), 0.0)
    sig_hat = np.sqrt(np.sum(fit_res**2, axis=0) / np.maximum(fin.sum(axis=0) - 1, 1))
    data_ratio = sig_hat / sig_train
    finite_pinn = bool(np.all(np.isfinite(theta_pinn)) and np.all(theta_pinn > 0) and np.all(np.isfinite(S)))

    # output-error refinement (and the covariance)
    t_oe = time.perf_counter()
    theta, cov, oe, oe_msg = theta_pinn.copy(), None, None, ""
    polish = cfg.polish_iters > 0 and cfg.gamma > 0
    quantum = input_quantum(flight.U) if cfg.input_quantum is None else float(cfg.input_quantum)
    if finite_pinn and cfg.gamma > 0 and (polish or cfg.covariance):
        try:
            oe = output_error_refine(
                model, Y, ch, flight.U, flight.dt, theta_pinn, S, segment=cfg.cov_segment or flight.duration,
                sigma=sig_train, sigma_min=sig_min, free=free_groups(prior.known), bounds=group_bounds(prior),
                iters=cfg.polish_iters if polish else 3, substeps=cfg.rk4_substeps, hold_theta=not polish,
                block=cfg.cov_block, quantum=quantum)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError) as e:
            oe_msg = f"output-error refinement failed ({type(e).__name__}: {e})"
            warnings.append(oe_msg)
        if oe is not None:
            if polish and np.all(np.isfinite(oe.theta)) and np.all(oe.theta > 0):
                theta = oe.theta.copy()
            if cfg.covariance and np.all(np.isfinite(oe.cov)):
                cov = oe.cov.copy()
                if not polish:
                    # the PINN's estimate is not the output-error optimum: its distance to it is part of its error
                    cov = cov + np.outer(oe.step, oe.step)
            elif cfg.covariance:
                warnings.append("covariance not finite")
    stage_t = {**stage_t, "output_error": time.perf_counter() - t_oe}

    finite = bool(np.all(np.isfinite(theta)) and np.all(theta > 0) and np.all(np.isfinite(S)))
    reasons = []
    if diverged:
        reasons.append(diverged)
    if not lb_ok:
        reasons.append(lb_msg)
    if fitter.stopped_early:
        reasons.append(f"time limit {cfg.time_limit_s} s reached before training finished")
    if cfg.gamma == 0:
        reasons.append("gamma = 0: no physics, the groups are the initial guess")
    if oe_msg:
        reasons.append(oe_msg)
    if oe is not None:
        if polish and not oe.converged:
            reasons.append(oe.message)
        if oe.gap_rms is not None and oe.gap_rms > GAP_TOL:
            reasons.append(f"the model does not explain the data: the state jumps between the {oe.n_segments} "
                           f"output-error segments are {oe.gap_rms:.1f} x their expected size (> {GAP_TOL:g})")
        judged = sig_train <= sig0 * (1 + 1e-9)  # channels whose stated noise is a usable white-noise level
        mis = oe.residual_rms / sig0
        bad = [f"{c} {q:.2f}x" for c, q, j in zip(chans, mis, judged) if j and q > MISFIT_TOL]
        if bad:
            reasons.append("the model does not fit the data: output-error residuals above the stated noise on "
                           + ", ".join(bad) + f" (> {MISFIT_TOL:g}x)")
        if not polish and oe.step_over_std > 1.0:
            reasons.append(f"the PINN's estimate lies {oe.step_over_std:.1f} std from the output-error optimum "
                           "(no refinement: polish_iters=0)")
    if not polish:
        physics_ok = bool(np.all(drift <= 0.5 * sig_train))
        if not physics_ok:
            worst = int(np.argmax(drift / sig_train))
            reasons.append(f"physics residual above noise level: implied drift of {chans[worst]} over a window "
                           f"{drift[worst]:.3g} > 0.5 sigma ({0.5 * sig_train[worst]:.3g})")
        if not bool(np.all(data_ratio <= 1.5)):
            worst = int(np.argmax(data_ratio))
            reasons.append(f"data residual of {chans[worst]} is {data_ratio[worst]:.2f} x its noise sigma")
    if not finite:
        reasons.append("non-finite estimate")
    status = "converged" if not reasons else "not_converged"
    if status == "converged":
        message = f"converged: {oe.message if (oe is not None and polish) else lb_msg}"
        if oe is not None and oe.gap_rms is not None:
            message += f"; segment junction gaps {oe.gap_rms:.2f} x expected"
    else:
        message = "; ".join(reasons)
    if status == "not_converged" and not finite:
        status = "failed"
    if oe is not None:
        ratio = oe.sigma / sig0
        hi = [f"{c} {a:.3g} (stated {b:.3g})" for c, a, b, q in zip(chans, oe.sigma, sig0, ratio) if q > 3.0]
        if hi:
            warnings.append("residuals of " + ", ".join(hi) + " exceed the stated noise > 3x (smooth, filtered or "
                            "mis-stated channels): the residual level is used")
        corr = [f"{c} ({t:.1f})" for c, t in zip(chans, oe.tau) if t > 3.0]
        if corr:
            warnings.append("autocorrelated residuals (variance inflation factor) on " + ", ".join(corr)
                            + ": their weight and information are reduced accordingly")
    elapsed = time.perf_counter() - t_all
    oe_diag: dict[str, Any] = {}
    if oe is not None:
        oe_diag = {
            "theta": oe.theta.tolist(), "converged": oe.converged, "message": oe.message,
            "iterations": oe.iterations, "history": np.asarray(oe.history), "segments": oe.n_segments,
            "segment_s": cfg.cov_segment or flight.duration, "sigma": oe.sigma.tolist(),
            "autocorr_factor": oe.tau.tolist(), "last_step": oe.step.tolist(), "step_over_std": oe.step_over_std,
            "junction_gap_rms": oe.gap_rms, "input_quantum": oe.quantum,
            "residual_over_stated_sigma": (oe.residual_rms / sig0).tolist(),
            "std_parts": oe.parts, "applied": bool(polish),
        }
    diagnostics = PINNDiagnostics(
        history={k: np.asarray(v) for k, v in fitter.history.items()},
        history_columns=list(HISTORY_COLUMNS),
        final_losses=final,
        timing_s={**stage_t, "total": elapsed},
        device=str(device),
        torch_threads=n_threads,
        n_windows=fitter.prob.nw,
        window_samples=fitter.prob.L,
        channels=list(chans),
        sigma=sig0.tolist(),
        sigma_stated=sig_meta.tolist(),
        sigma_train=sig_train.tolist(),
        residual_sigma=sig_hat.tolist(),
        data_residual_over_sigma=data_ratio.tolist(),
        physics_drift_per_window=drift.tolist(),
        theta_init=theta0.tolist(),
        theta_pinn=theta_pinn.tolist(),
        init_source=init_source,
        lbfgs=lb_msg,
        holdout_mse=holdout,
        trained=fitter.names,
        output_error=oe_diag,
        covariance_method=(
            f"output-error Gauss-Newton at the {'refined' if polish else 'PINN'} estimate: free initial state per "
            f"{cfg.cov_segment or flight.duration:g} s segment (Schur complement), per-channel noise from the "
            "residuals with an autocorrelation (effective sample size) factor, inflated where the block-score "
            f"(sandwich, {cfg.cov_block:g} s blocks) estimate is larger, plus command rounding (quantum "
            f"{quantum:.3g})" + ("" if polish else "; plus the step to the output-error optimum")),
    )
    result = make_result(METHOD, flight, theta, cov, S, known=prior.known, status=status, message=message,
                         diagnostics=diagnostics, warnings=warnings, elapsed_s=elapsed, config=cfg.to_dict(),
                         gravity=model.gravity)
    # make_result copies the diagnostics into a dict: the result carries the typed record itself
    return dataclasses.replace(result, diagnostics=diagnostics)

