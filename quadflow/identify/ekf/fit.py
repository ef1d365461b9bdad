"""The EKF identifier's entry point (one job: from a flight to an :class:`IdentificationResult`).

:func:`fit` prepares the problem (:func:`.problem.build_problem`), chooses the noise (:func:`.tuning.adapt_noise`),
runs the filter (:func:`.filter.run_filter`) and the smoother, applies the checks (:mod:`.checks`), inflates the
parameter covariance where the checks say the filter's own is optimistic (mean NIS above m; for a log the AR(1)
factor of coloured innovations and the disagreement with least squares) and assembles the result with typed
diagnostics (:class:`.diagnostics.EKFDiagnostics`). A diverged run is ``failed`` and reports no number.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from ...flight import Flight
from ...model import STATE_NAMES
from ...params import GROUP_NAMES, PARAM_NAMES
from ..base import IdentificationResult, make_result
from .checks import (
    InnovationAssessment,
    assess_innovations,
    cross_check_lsq,
    hover_check,
    innovation_reasons,
    parameter_checks,
    whiteness,
)
from .config import EKFConfig
from .diagnostics import EKFDiagnostics
from .filter import FilterOutput, run_filter, smooth_states
from .problem import AugmentedSpec, EKFProblem, build_problem
from .tuning import adapt_noise

FAILURE_REASONS: dict[int, str] = {
    1: "the state became non-finite",
    2: "the innovation covariance lost positive definiteness",
    3: "the state covariance lost positive semi-definiteness (round-off)",
}
"""The kernel's failure codes (``FilterOutput.fail_code``) and what they mean."""


def fit(
    flight: Flight,
    *,
    known: Mapping[str, float] | None = None,
    bounds: Mapping[str, tuple[float, float]] | None = None,
    initial: Mapping[str, float] | None = None,
    config: EKFConfig | None = None,
) -> IdentificationResult:
    """Identify the quadrotor model of ``flight`` with an augmented EKF (method "ekf").

    Parameters
    ----------
    flight
        The mission: commands ``u1..u4`` (normalised, held over each sample), measured channels with their noise
        in ``meta.noise``.
    known
        Anchors ``{name: value}`` (SI units). None or ``{}``: none - the five groups are estimated. Never taken
        from the flight's truth or metadata.
    bounds
        ``{name: (lo, hi)}`` for estimated quantities: the initial guess is clipped into them and a final
        estimate outside them makes the result ``not_converged``.
    initial
        Initial guesses (physical or group names); the rest from the least-squares baseline or the nominal guess.
    config
        :class:`EKFConfig`.

    Returns
    -------
    IdentificationResult
        ``states``: RTS-smoothed (or filtered) states, DataFrame ``t`` + 12 states. ``diagnostics``: an
        :class:`EKFDiagnostics` (also a mapping: ``diagnostics["nis_mean"]``): parameter histories, innovations,
        NIS and its test, per-channel innovation statistics, log-likelihood, timing, how Q and R were chosen, the
        covariance inflations, the convergence checks; for logs also the least-squares cross-check, the hover
        check and the whiteness factors. A failed (diverged) run says at which step and time, and why, and
        reports no number.
    """
    t_start = time.perf_counter()
    pb = build_problem(flight, known=known, bounds=bounds, initial=initial, config=config)
    cfg = pb.config
    if cfg.process.process_noise != "fixed":
        pb, _ = adapt_noise(pb)
    out = run_filter(pb)
    sigma = np.sqrt(pb.Rd)
    base = _base_diagnostics(pb, out, sigma)
    cfg_dict = {**cfg.to_dict(), "channels": list(pb.channels)}
    if out.fail_code:
        return _failed(pb, out, sigma, base, cfg_dict, t_start)
    return _converged_or_not(pb, out, base, cfg_dict, t_start)


def _base_diagnostics(pb: EKFProblem, out: FilterOutput, sigma: np.ndarray) -> dict[str, Any]:
    cfg, spec, N = pb.config, pb.spec, pb.Y.shape[0]
    return {
        "backend": out.backend, "estimated": list(spec.names),
        "estimated_kind": "physical" if spec.physical else "groups",
        "initial_source": pb.initial_source, "initial_values": dict(zip(spec.names, np.exp(pb.x0[12:]).tolist())),
        "channels": list(pb.channels), "meas_sigma": dict(zip(pb.channels, sigma.tolist())),
        "discretization": cfg.discretization, "filter_s": out.filter_s, "n_steps": N - 1,
        "steps_per_s": (N - 1) / out.filter_s if out.filter_s > 0 else float("inf"), "known_source": pb.known_note,
        "flight_kind": pb.kind, "process_noise": dict(pb.q_info), "meas_floored": list(pb.floored),
        "process_noise_std_per_step": dict(zip(STATE_NAMES, np.sqrt(pb.Qd[:12]).tolist())),
    }


def _failed(pb: EKFProblem, out: FilterOutput, sigma: np.ndarray, base: dict[str, Any], cfg_dict: dict[str, Any],
            t_start: float) -> IdentificationResult:
    """The result of a diverged run: where and why, and no number (the groups are NaN)."""
    t, N, fail_k, X, Nu = pb.flight.t, pb.Y.shape[0], out.fail_step, out.X, out.Nu
    why = FAILURE_REASONS.get(out.fail_code, "unknown")
    kb = max(fail_k - 1, 1)
    worst = ""
    if kb < N:
        zn = np.abs(Nu[kb]) / sigma
        if np.all(np.isfinite(zn)) and zn.size:
            j = int(np.argmax(zn))
            worst = (f"; the last good step's largest innovation was {pb.channels[j]} at {zn[j]:.3g} "
                     "measurement sigma")
    hint = ("raise the measurement-noise floors (EKFConfig.r_floor_*, e.g. --config ekf.r_floor_att=0.01 on the "
            "command line) or the process noise (q_*, tuned on the log unless --config ekf.process_noise=fixed): on a "
            "log the model error, not the reader's noise estimate, sets the scale" if pb.kind == "log" else
            "give a better `initial`, or fix a larger process noise (--config ekf.process_noise=fixed "
            "--config ekf.q_vel=0.01)")
    msg = (f"EKF diverged at step {fail_k} (t={t[fail_k]:.3f} s of {t[-1]:.3f} s): {why}{worst}; initial "
           f"guess from {pb.initial_source} (the EKF is sensitive to initial estimates: {hint})")
    qi = pb.q_info
    if qi.get("diverged_at_lower_bounds") and qi.get("restart_decades") is None:
        msg += ("; the noise search found no process noise within its range (q_bounds) at which the filter runs "
                "through the first samples: the model does not describe this flight closely enough for the EKF")
    last = dict(zip(pb.spec.names, np.exp(X[max(fail_k - 1, 0), 12:]).tolist()))
    states = pd.DataFrame(X[:fail_k, :12], columns=list(STATE_NAMES))
    states.insert(0, "t", t[:fail_k])
    diag = EKFDiagnostics(**base, failed_step=fail_k, last_values=last)
    r = make_result("ekf", pb.flight, np.full(5, np.nan), None, states, known=pb.prior.known, status="failed",
                    message=msg, diagnostics=diag, warnings=list(pb.warnings),
                    elapsed_s=time.perf_counter() - t_start, config=cfg_dict)
    return dataclasses.replace(r, diagnostics=diag)


def _converged_or_not(pb: EKFProblem, out: FilterOutput, base: dict[str, Any], cfg_dict: dict[str, Any],
                      t_start: float) -> IdentificationResult:
    cfg, spec, prior, channels, flight = pb.config, pb.spec, pb.prior, pb.channels, pb.flight
    conv, logc = cfg.convergence, cfg.log_checks
    warnings = list(pb.warnings)
    X, Pdiag, Nu, t = out.X, out.Pdiag, out.Nu, flight.t
    N, m = pb.Y.shape
    assert out.Sd is not None
    Xs = smooth_states(out) if cfg.smoother else X
    zf = X[-1, 12:].copy()
    Cz = out.Plast[12:, 12:].copy()

    # ---------------------------------------------------------------- innovation tests, covariance inflation
    ia = assess_innovations(Nu, out.Sd, out.NIS, channels, set(pb.q_info.get("meas_sigma_at_floor", []) or []),
                            conv)
    warnings += ia.warnings
    zstd = np.sqrt(np.maximum(Pdiag[:, 12:], 0.0))
    nis_ratio = max(1.0, ia.nis_mean / ia.m_test)
    inflation: dict[str, Any] = {"nis": nis_ratio}
    Cz = Cz * nis_ratio
    zstd = zstd * math.sqrt(nis_ratio)
    white: dict[str, Any] = {}
    if pb.kind == "log" and logc.whiteness_correction:
        e_all = Nu[1:] / np.sqrt(np.maximum(out.Sd[1:], 1e-300))
        keep = [j for j, c in enumerate(channels) if c not in ia.precise] or list(range(len(channels)))
        white = whiteness(spec, tuple(channels[j] for j in keep), e_all[:, keep])
        fac = np.sqrt(np.asarray(white["variance_factor"]))
        Cz = Cz * np.outer(fac, fac)
        zstd = zstd * fac
        inflation["whiteness"] = list(white["variance_factor"])
    hist = {}
    for i, nme in enumerate(spec.names):
        val = np.exp(X[:, 12 + i])
        hist[nme] = pd.DataFrame({"t": t, "value": val, "std": val * zstd[:, i]})
    innov = pd.DataFrame(Nu[1:], columns=list(channels))
    innov.insert(0, "t", t[1:])

    # ---------------------------------------------------------------- convergence verdict
    checks, reasons = parameter_checks(spec.names, X[:, 12:], zstd, Cz, np.sqrt(np.diag(pb.P0)[12:]), conv)
    r_inn, w_inn = innovation_reasons(ia, N - 1, conv)
    reasons += r_inn
    warnings += w_inn
    if pb.q_info.get("restart_decades") is not None:
        # not a convergence failure by itself: the densities the search then chose are judged like any others
        rise = pb.q_info["restart_decades"] - pb.config.process.q_bounds[0]
        warnings.append("the filter diverged at the least process noise: the noise search restarted with all four "
                        f"densities raised together by {rise:g} decade(s); the model describes this flight only "
                        "with large process noise")
    for blk in pb.q_info.get("at_upper_bound", []) or []:
        reasons.append(f"process noise of the {blk} block at the upper end of its search range: the model does "
                       "not describe the data")
    for i, nme in enumerate(spec.names):
        if nme in prior.bounds:
            lo, hi = prior.bounds[nme]
            v = float(np.exp(zf[i]))
            if not (lo <= v <= hi):
                reasons.append(f"{nme}={v:.4g} outside its bounds {prior.bounds[nme]}")
    cross: dict[str, Any] = {}
    if pb.kind == "log" and pb.lsq is not None:
        cross, extra, Cz2 = cross_check_lsq(spec, zf, Cz, pb.lsq, logc.cross_check_sigma, logc.cross_check_rel)
        reasons += extra
        if not ia.white_ok:  # model error evident: the spread between two methods is part of the uncertainty
            Cz = Cz2
        else:
            for g in cross.values():
                g["variance_enlarged"] = False
    hover = hover_check(flight, spec, zf, Cz, pb.model, logc.hover_tolerance) if pb.kind == "log" else {}
    tail_note = ""
    if hover.get("text"):
        tail_note = " " + hover["text"]
        if not hover["within_tolerance"] and hover.get("references"):
            warnings.append(f"hover thrust fraction {hover['hover_thrust']:.3f} differs from every autopilot "
                            f"reference by more than {logc.hover_tolerance:.0%} ({hover['text']})")
    status, message = _verdict(pb, reasons, ia, N, tail_note)
    diag = EKFDiagnostics(
        **base, param_history=hist, innovations=innov, nis=out.NIS[1:], nis_mean=ia.nis_mean,
        nis_channels=ia.m_test, nis_mean_joint=ia.nis_joint, nis_bounds=ia.nis_bounds, nis_consistent=ia.nis_ok,
        innovation_stats=ia.stats, whiteness_ok=ia.white_ok, log_likelihood=float(out.loglik), checks=checks,
        smoothed=bool(cfg.smoother), param_log_cov=Cz, sigma_inflation=inflation, whiteness=white or None,
        lsq_cross_check=cross or None, hover_check={k: v for k, v in hover.items() if k != "text"} or None)
    # group-level bounds in the physical case
    if spec.physical and prior.bounds:
        th = spec.theta(zf)
        for i, g in enumerate(GROUP_NAMES):
            if g in prior.bounds and not (prior.bounds[g][0] <= th[i] <= prior.bounds[g][1]):
                status = "not_converged"
                message += f" {g}={th[i]:.4g} outside its bounds {prior.bounds[g]}."
    return _assemble(flight, spec, zf, Cz, Xs[:, :12], t, known=prior.known, status=status, message=message,
                     diagnostics=diag, warnings=warnings, elapsed=time.perf_counter() - t_start, cfg=cfg_dict)


def _verdict(pb: EKFProblem, reasons: list[str], ia: InnovationAssessment, N: int, tail_note: str) -> tuple[str, str]:
    """Status and message: not_converged naming every failed check, else converged with the NIS summary."""
    cfg, qi = pb.config, pb.q_info
    if qi.get("mode") == "adaptive":
        dens = ", ".join(f"{b} {v:.2g}" for b, v in qi["density"].items())
        cmd = (f", command resolution x{qi['command_sigma_scale']:.2g}" if qi.get("command_sigma_scale") else "")
        noise_note = f" Q by maximum likelihood (densities {dens}{cmd})"
    else:
        noise_note = " Q fixed"
    if qi.get("meas_sigma_adapted"):
        noise_note += "; R from the reader's noise estimate with floors, matched to the innovations"
    elif pb.kind == "log":
        noise_note += "; R from the reader's noise estimate with floors"
    noise_note += "."
    if reasons:
        return "not_converged", ("EKF did not converge: " + "; ".join(reasons) + f". Initial guess from "
                                 f"{pb.initial_source}; {pb.known_note}." + noise_note + tail_note)
    precise = ia.precise
    return "converged", (
        f"EKF converged ({N - 1} steps, {cfg.discretization}, mean NIS {ia.nis_mean / ia.m_test:.3f} x {ia.m_test} "
        "channels, "
        f"innovations white: max |lag-1| "
        f"{max(abs(v) for c, v in ia.stats['lag1'].items() if c not in precise):.2f}"
        + (f", {', '.join(sorted(precise, key=STATE_NAMES.index))} at their noise floor not tested"
           if precise else "") + "); initial guess "
        f"from {pb.initial_source}; {pb.known_note}." + noise_note + tail_note)


def _assemble(flight: Flight, spec: AugmentedSpec, z: np.ndarray, Cz: np.ndarray | None, S: np.ndarray,
              t: np.ndarray, *, known: Mapping[str, float], status: str, message: str,
              diagnostics: EKFDiagnostics, warnings: list[str], elapsed: float,
              cfg: Mapping[str, Any]) -> IdentificationResult:
    """The result from the final log-parameters ``z`` and their covariance ``Cz`` (physical parameters with the
    anchors, or groups); ``diagnostics`` kept as the typed record."""
    states = pd.DataFrame(S, columns=list(STATE_NAMES))
    states.insert(0, "t", t[: len(states)])
    vals = np.exp(z)
    if spec.physical:
        pv = {**{p: float(v) for p, v in known.items()}, **dict(zip(spec.names, vals.tolist()))}
        pcov = None
        if Cz is not None:
            pcov = np.zeros((7, 7))
            idx = [PARAM_NAMES.index(p) for p in spec.names]
            pcov[np.ix_(idx, idx)] = Cz * np.outer(vals, vals)
        r = make_result("ekf", flight, None, None, states, known=known, status=status, message=message,
                        diagnostics=diagnostics, warnings=warnings, elapsed_s=elapsed, config=cfg,
                        param_values=pv, param_cov=pcov)
        return dataclasses.replace(r, diagnostics=diagnostics)
    th_cov = None if Cz is None else Cz * np.outer(vals, vals)
    r = make_result("ekf", flight, vals, th_cov, states, known=known, status=status, message=message,
                    diagnostics=diagnostics, warnings=warnings, elapsed_s=elapsed, config=cfg)
    return dataclasses.replace(r, diagnostics=diagnostics)


__all__ = ["FAILURE_REASONS", "fit"]
