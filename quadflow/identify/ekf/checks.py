"""Consistency and convergence checks of a filter run (one job: the tests behind the verdict).

- :func:`nis_test`: the mean NIS against the two-sided chi-square region of ``m (N - 1)`` degrees of freedom
  widened by ``nis_tol``; :func:`innovation_stats`: per channel mean normalised innovation square and lag-1
  autocorrelation; :func:`assess_innovations`: both, with channels *more precise than the filter allows* (R matched
  down to its floor, normalised square well below 1) left untested and out of the joint test;
  :func:`innovation_reasons`: what fails, as reasons or warnings.
- :func:`parameter_checks`: each estimated parameter's relative std, shrinkage from its prior and drift over the
  last ``conv_tail`` of the record.
- Logs: :func:`whiteness` (AR(1) variance factors of coloured innovations), :func:`cross_check_lsq` (agreement
  with least squares), :func:`hover_check` (hover thrust against the autopilot's references).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from ...flight import Flight
from ...model import STATE_NAMES, QuadModel
from ...params import GROUP_NAMES
from .config import ConvergenceConfig
from .problem import AugmentedSpec


def nis_test(nis: np.ndarray, m: int, alpha: float, tol: float) -> tuple[float, tuple[float, float], bool]:
    """Mean NIS and its acceptance region: the two-sided chi-square region of ``sum(NIS) ~ chi2(m K)`` (width
    ~ ``sqrt(2 / (m K))`` relative), widened by ``tol * m`` on both ends (estimated noise levels)."""
    K = nis.shape[0]
    mean = float(np.mean(nis))
    lo = float(stats.chi2.ppf(alpha / 2, m * K)) / K - tol * m
    hi = float(stats.chi2.ppf(1 - alpha / 2, m * K)) / K + tol * m
    return mean, (lo, hi), bool(lo <= mean <= hi)


def innovation_stats(Nu: np.ndarray, Sd: np.ndarray, channels: tuple[str, ...]) -> dict[str, Any]:
    """Per channel: mean of ``nu^2 / S`` and the lag-1 autocorrelation of ``nu / sqrt(S)`` (rows 1.. of the
    filter output)."""
    e = Nu[1:] / np.sqrt(np.maximum(Sd[1:], 1e-300))
    K = e.shape[0]
    nis_c = np.mean(e * e, axis=0)
    ec = e - e.mean(axis=0)
    den = np.sum(ec * ec, axis=0)
    rho = np.where(den > 0, np.sum(ec[1:] * ec[:-1], axis=0) / np.maximum(den, 1e-300), 0.0)
    return {"K": K, "nis": dict(zip(channels, nis_c.tolist())), "lag1": dict(zip(channels, rho.tolist()))}


@dataclass
class InnovationAssessment:
    """What :func:`assess_innovations` found: the (tested channels') NIS test, the joint NIS of all channels,
    the per-channel statistics with their tolerances, the untested precise channels and the failures."""

    nis_mean: float
    nis_bounds: tuple[float, float]
    nis_ok: bool
    nis_joint: float
    m_test: int
    stats: dict[str, Any]
    nis_channel_tol: float
    lag1_tol: float
    precise: set[str]
    bad_nis: dict[str, float]
    bad_lag1: dict[str, float]
    warnings: list[str] = field(default_factory=list)

    @property
    def white_ok(self) -> bool:
        return not self.bad_lag1


def assess_innovations(Nu: np.ndarray, Sd: np.ndarray, NIS: np.ndarray, channels: tuple[str, ...],
                       at_floor: set[str], cfg: ConvergenceConfig) -> InnovationAssessment:
    """The NIS and whiteness tests of a run (``Nu``, ``Sd`` (N, m) innovations and their variances, ``NIS`` (N,);
    row 0 unused). ``at_floor``: channels whose R covariance matching took down to its floor ``r_min_*``; those
    with a mean normalised square well below 1 are *precise* (more precise than the filter allows): used with the
    floor as an upper bound on their noise, their innovations are not tested and the mean-NIS test uses the other
    channels only (the sum of their normalised squares)."""
    m = len(channels)
    nis = NIS[1:]
    K = nis.shape[0]
    nis_mean, nis_bounds, nis_ok = nis_test(nis, m, cfg.nis_alpha, cfg.nis_tol)
    ist = innovation_stats(Nu, Sd, channels)
    nis_c_tol = 3.0 * math.sqrt(2.0 / K) + cfg.nis_channel_tol
    rho_tol = 3.0 / math.sqrt(K) + cfg.white_tol
    precise = {c for c in at_floor if ist["nis"].get(c, 1.0) < 1.0 - nis_c_tol}
    nis_joint, m_test = nis_mean, m
    if precise and len(precise) == m:
        # every channel is more precise than its floor: nothing is left to test on its own, so the joint test
        # stands (its NIS sits below 1 by construction: the test will say Q or R is larger than the data need)
        precise = set()
    if precise:
        # the joint NIS counts the precise channels, whose R is a floor above their noise (an upper bound: their
        # normalised squares sit well below 1 by construction); the consistency test is then that of the tested
        # channels alone: the sum of their normalised innovation squares (a channel at a floor is no evidence
        # on Q or on the model)
        tested = [j for j, c in enumerate(channels) if c not in precise]
        e = Nu[1:, tested] / np.sqrt(np.maximum(Sd[1:, tested], 1e-300))
        m_test = len(tested)
        nis_mean, nis_bounds, nis_ok = nis_test(np.sum(e * e, axis=1), m_test, cfg.nis_alpha, cfg.nis_tol)
        ist["nis_test_channels"] = [channels[j] for j in tested]
    bad_nis_c = {c: v for c, v in ist["nis"].items() if abs(v - 1.0) > nis_c_tol and c not in precise}
    bad_rho = {c: v for c, v in ist["lag1"].items() if abs(v) > rho_tol and c not in precise}
    warnings = []
    if precise:
        warnings.append("channels " + ", ".join(sorted(precise, key=STATE_NAMES.index)) + " are more precise than "
                        "the lowest measurement noise the filter allows (mean normalised innovation square "
                        + ", ".join(f"{ist['nis'][c]:.2f}" for c in sorted(precise, key=STATE_NAMES.index))
                        + " at the floor r_min_*): used conservatively, their innovations are not tested")
    ist["untested_precise_channels"] = sorted(precise, key=STATE_NAMES.index)
    ist.update({"nis_tolerance": nis_c_tol, "lag1_tolerance": rho_tol})
    return InnovationAssessment(nis_mean=nis_mean, nis_bounds=nis_bounds, nis_ok=nis_ok, nis_joint=nis_joint,
                                m_test=m_test, stats=ist, nis_channel_tol=nis_c_tol, lag1_tol=rho_tol,
                                precise=precise, bad_nis=bad_nis_c, bad_lag1=bad_rho, warnings=warnings)


def innovation_reasons(a: InnovationAssessment, K: int, cfg: ConvergenceConfig) -> tuple[list[str], list[str]]:
    """The failed NIS / whiteness tests as ``(reasons, warnings)`` (``require_nis`` / ``require_white`` say
    which list each goes to); ``K`` the number of updates."""
    reasons: list[str] = []
    warnings: list[str] = []
    notes = []
    if not a.nis_ok:
        side = ("too large: innovations exceed what P and R predict (model error, bad initial guess or Q too small)"
                if a.nis_mean > a.nis_bounds[1] else "too small: Q or R larger than the data need")
        notes.append(f"mean NIS {a.nis_mean:.3f} outside [{a.nis_bounds[0]:.3f}, {a.nis_bounds[1]:.3f}] for "
                     f"{a.m_test} channels and {K} steps, {side}")
    if a.bad_nis:
        notes.append("normalised innovation square off 1 by more than "
                     f"{a.nis_channel_tol:.2f} on " + ", ".join(f"{c} ({v:.2f})" for c, v in a.bad_nis.items()))
    for nt in notes:
        (reasons if cfg.require_nis else warnings).append(nt)
    if a.bad_lag1:
        wn = ("innovations not white (lag-1 autocorrelation beyond " f"{a.lag1_tol:.2f}: "
              + ", ".join(f"{c} {v:+.2f}" for c, v in a.bad_lag1.items())
              + "): the model or the noise levels do not describe the data")
        (reasons if cfg.require_white else warnings).append(wn)
    return reasons, warnings


def parameter_checks(names: tuple[str, ...], Z: np.ndarray, zstd: np.ndarray, Cz: np.ndarray, prior_std: np.ndarray,
                     cfg: ConvergenceConfig) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """Per estimated log-parameter: final relative std (``sqrt(diag(Cz))``) <= ``conv_max_rel_std``, <=
    ``conv_shrink`` x its prior std (``prior_std``), and ``|z(t) - z_final| <= conv_drift_sigma std(t)`` over the
    last ``conv_tail`` of the record (``Z``, ``zstd`` (N, p) the filtered log-parameters and their std).
    Returns ``({name: check values}, reasons)``."""
    N = Z.shape[0]
    zf = Z[-1]
    reasons = []
    rel_std = np.sqrt(np.maximum(np.diag(Cz), 0.0))
    ntail = max(2, int(round(cfg.conv_tail * N)))
    tail = slice(N - ntail, N)
    drift = np.max(np.abs(Z[tail] - zf) / np.maximum(zstd[tail], 1e-300), axis=0)
    checks = {}
    for i, nme in enumerate(names):
        c_std = rel_std[i] <= cfg.conv_max_rel_std
        c_shr = rel_std[i] <= cfg.conv_shrink * prior_std[i]
        c_drf = drift[i] <= cfg.conv_drift_sigma
        checks[nme] = {"rel_std": float(rel_std[i]), "drift_sigma": float(drift[i]),
                       "std_ok": bool(c_std), "shrunk": bool(c_shr), "stable": bool(c_drf)}
        if not c_std:
            reasons.append(f"{nme} relative std {rel_std[i]:.1%} > {cfg.conv_max_rel_std:.0%}")
        elif not c_shr:
            reasons.append(f"{nme} std barely shrank ({rel_std[i]:.1%}, prior "
                           f"{prior_std[i]:.0%}): the data hardly inform it")
        if not c_drf:
            reasons.append(f"{nme} still drifting over the last {cfg.conv_tail:.0%} of the record "
                           f"({drift[i]:.1f} sigma > {cfg.conv_drift_sigma:g})")
    return checks, reasons


# channels whose innovations carry each group's information (groups case), for the whiteness correction
_GROUP_CHANNELS = {"b_over_m": ("vx", "vy", "vz", "x", "y", "z"), "db_over_Jx": ("w1", "phi"),
                   "db_over_Jy": ("w2", "theta"), "k_over_Jz": ("w3", "psi"),
                   "Jz_over_Jx": ("w1", "w2", "w3", "phi", "theta", "psi")}
_RHO_MAX = 0.99


def whiteness(spec: AugmentedSpec, channels: tuple[str, ...], nu: np.ndarray) -> dict[str, Any]:
    """Lag-1 autocorrelation of the normalised innovations ``nu / sqrt(S)`` (K, m) per channel and the variance
    factor per estimated quantity. Normalised, because the filter weights each innovation by ``S^-1``: the raw
    innovations of a channel whose ``S`` changes over the record (a precise channel in hover and in manoeuvres)
    have an autocorrelation that the steps the filter counts least dominate (on smooth velocities raw 0.74 where
    the normalised ones show 0.2).

    The filter's covariance assumes white innovations; model error on a log makes them correlated, so each step
    carries less information than the filter counts. The AR(1) effective-sample-size factor
    ``(1 + rho) / (1 - rho)`` (``rho`` clipped to [0, 0.99]) of the channels that carry a group's information
    (rates for the torque groups, velocities for b/m; the first observed of them) multiplies that group's variance;
    physical parameters (anchored case) get the largest factor. A rho within the sampling spread of white noise
    (``2 / sqrt(K)``) counts as 0.
    """
    nu = nu - np.mean(nu, axis=0)
    K = max(nu.shape[0], 1)
    rho = {}
    for j, c in enumerate(channels):
        a, b = nu[:-1, j], nu[1:, j]
        den = math.sqrt(float(a @ a) * float(b @ b))
        rho[c] = float(a @ b) / den if den > 0 else 0.0
    noise_level = 2.0 / math.sqrt(K)

    def factor(chs: tuple[str, ...]) -> float:
        r = [rho[c] for c in chs if c in rho]
        if not r:
            r = list(rho.values())
        rr = max(r)
        rr = 0.0 if rr <= noise_level else min(rr, _RHO_MAX)
        return (1.0 + rr) / (1.0 - rr)

    if spec.physical:
        f_all = factor(tuple(rho))
        vf = [f_all] * spec.n_par
    else:
        vf = []
        for g in spec.names:
            chs = _GROUP_CHANNELS[g]
            # velocities carry b/m where observed; the torque groups their rate, else the angle
            first = tuple(c for c in chs if c in rho)
            prim = first[:3] if g in ("b_over_m", "Jz_over_Jx") else first[:1]
            vf.append(factor(prim))
    return {"lag1_autocorrelation": rho, "variance_factor": vf,
            "note": "reported parameter variances multiplied by the AR(1) effective-sample-size factor"}


def cross_check_lsq(spec: AugmentedSpec, z: np.ndarray, Cz: np.ndarray, lsq_out: tuple[np.ndarray, np.ndarray | None],
                     nsig: float, rel_tol: float) -> tuple[dict[str, Any], list[str], np.ndarray]:
    """Compare the EKF's groups with the least-squares groups on the log scale.

    Returns per-group ``{ekf, lsq, rel_diff, sigma_units}``, the reasons for groups that differ by more than
    ``nsig`` combined sigma *and* more than ``rel_tol`` relatively, and ``Cz`` with the squared log-difference
    added to the variance of every group beyond ``nsig`` sigma (groups case only: the reported uncertainty then
    covers the disagreement between the two methods).
    """
    th_l, cov_l = lsq_out
    lg_e = spec.Lu @ z + spec.c
    C_e = spec.Lu @ Cz @ spec.Lu.T
    var_l = (np.diag(cov_l) / th_l**2) if cov_l is not None else np.zeros(5)
    var_l = np.where(np.isfinite(var_l), var_l, np.inf)
    out: dict[str, Any] = {}
    reasons: list[str] = []
    Cz2 = Cz.copy()
    bad = []
    for i, g in enumerate(GROUP_NAMES):
        d = float(lg_e[i] - math.log(th_l[i]))
        sd = math.sqrt(max(C_e[i, i], 0.0) + var_l[i]) if np.isfinite(var_l[i]) else math.inf
        zs = abs(d) / sd if sd > 0 else math.inf
        out[g] = {"ekf": float(math.exp(lg_e[i])), "lsq": float(th_l[i]), "rel_diff": math.expm1(d),
                  "sigma_units": zs, "variance_enlarged": bool(zs > nsig and not spec.physical)}
        if zs > nsig:
            if abs(math.expm1(d)) > rel_tol:
                bad.append(g)
            if not spec.physical:
                Cz2[i, i] += d * d
    if bad:
        reasons.append("EKF and least squares disagree on " + ", ".join(
            f"{g} ({out[g]['ekf']:.4g} vs {out[g]['lsq']:.4g}, {out[g]['rel_diff']:+.0%}, "
            f"{out[g]['sigma_units']:.1f} sigma)" for g in bad)
            + ": the misspecified model (drag, motor lag, thrust curve, the autopilot's filtering) is seen "
            "differently by the two methods" + ("; their uncertainty includes the difference" if not spec.physical
                                                else ""))
    return out, reasons, Cz2


def hover_check(flight: Flight, spec: AugmentedSpec, z: np.ndarray, Cz: np.ndarray, model: QuadModel,
                 tol: float) -> dict[str, Any]:
    """Hover thrust fraction ``g / (n b/m)`` of the estimate against the autopilot's references."""
    lg = spec.Lu @ z + spec.c
    bm = math.exp(lg[0])
    rel_sd = math.sqrt(max((spec.Lu @ Cz @ spec.Lu.T)[0, 0], 0.0))
    n = flight.meta.layout.n_rotors
    hov = model.gravity / (n * bm)
    refs = {k: float(v) for k, v in flight.meta.references.items()
            if isinstance(v, (int, float)) and math.isfinite(float(v)) and float(v) > 0}
    rel = {k: (hov - v) / v for k, v in refs.items()}
    closest = min(rel, key=lambda k: abs(rel[k])) if rel else None
    within = bool(closest is not None and abs(rel[closest]) <= tol)
    if rel:
        text = (f"Hover thrust fraction {hov:.3f} (+-{hov * rel_sd:.3f}) vs references: "
                + ", ".join(f"{k} {refs[k]:.3f} ({rel[k]:+.0%})" for k in refs) + ".")
    else:
        text = f"Hover thrust fraction {hov:.3f} (+-{hov * rel_sd:.3f}); the log has no autopilot reference."
    return {"hover_thrust": hov, "std": hov * rel_sd, "references": refs, "rel_diff": rel, "closest": closest,
            "within_tolerance": within, "tolerance": tol, "text": text}


__all__ = ["InnovationAssessment", "assess_innovations", "cross_check_lsq", "hover_check", "innovation_reasons",
           "innovation_stats", "nis_test", "parameter_checks", "whiteness"]
