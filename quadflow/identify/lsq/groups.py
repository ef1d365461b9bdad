"""From the seven linear estimates to the five groups (one job: the minimum-distance map and its covariance).

:func:`_to_groups`: weighted Gauss-Newton on ``(b/m, Gx, Gy, Gz, c1, c2, c3)(theta)`` with ``Jz/Jx`` in log space;
the coupling coefficients and their derivatives are the model's (:func:`quadflow.model._gyro_coefs` and its
Jacobian), not a copy.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ...model import QuadModel, _gyro_coefs, jacobians_into
from .covariance import _inv_scaled

_MIX = QuadModel()._mix_array  # any layout: with zero commands the mixer does not enter


def coupling_coefficients(gx: float, gy: float, rz: float) -> np.ndarray:
    """``(c1, c2, c3)`` (3,) of the gyroscopic coupling from ``(d b/Jx, d b/Jy, Jz/Jx)``: the model's own formulas
    (:func:`quadflow.model._gyro_coefs`)."""
    _, c1, c2, c3 = _gyro_coefs(gx, gy, rz)
    return np.array([c1, c2, c3])


_UNIT_RATES = np.array([0.0] * 9 + [1.0, 1.0, 1.0])
_NO_COMMAND = np.zeros(4)


def coupling_jacobian(gx: float, gy: float, rz: float) -> np.ndarray:
    """``d (c1, c2, c3) / d (d b/Jx, d b/Jy, Jz/Jx)`` (3, 3), read off the model's exact Jacobian
    (:func:`quadflow.model.jacobians_into`): at unit body rates and zero commands ``dw_i'/dtheta`` is exactly the
    derivative of ``c_i`` (the rate products are 1, the torques 0)."""
    A = np.empty((12, 12))
    G = np.empty((12, 5))
    jacobians_into(A, G, _UNIT_RATES, _NO_COMMAND, np.array([1.0, gx, gy, 1.0, rz]), _MIX, False)
    return G[9:12][:, [1, 2, 4]].copy()


def _to_groups(beta: np.ndarray, cov: np.ndarray, rz_init: float, rz_bounds: tuple[float, float] | None
               ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Minimum-distance map of the 7 linear estimates to the 5 groups (weighted Gauss-Newton, log Jz/Jx).

    Minimises ``(h(theta) - beta)' C^-1 (h(theta) - beta)``, ``h = (bm, Gx, Gy, Gz, c1, c2, c3)(theta)``;
    covariance ``(H' C^-1 H)^-1`` (delta method).
    """
    bm, gx, gy, gz = beta[:4]
    c = beta[4:]
    rho = gx / gy if gy != 0 else 1.0
    if not (np.isfinite(rz_init) and rz_init > 0):
        cands = [rho - c[0], 1.0 + rho * c[1]]
        if abs(c[2]) > 1e-9:
            cands.append((1.0 - rho) / c[2])
        pos = [x for x in cands if np.isfinite(x) and x > 0]
        rz_init = float(np.median(pos)) if pos else 1.0
    lo, hi = rz_bounds if rz_bounds is not None else (1e-6, 1e6)
    lo = max(lo, 1e-6)
    # weights: regularised inverse of the (block-diagonal) covariance
    scale = np.sqrt(np.clip(np.diag(cov), 0, None))
    floor = 1e-12 * np.maximum(np.abs(beta), 1e-12)
    scale = np.maximum(scale, floor)
    Cn = cov / np.outer(scale, scale) + 1e-12 * np.eye(7)
    W = np.linalg.inv(Cn) / np.outer(scale, scale)

    def h(p):  # p = (bm, gx, gy, gz, log rz)
        return np.concatenate([p[:4], coupling_coefficients(p[1], p[2], math.exp(p[4]))])

    def jac(p):
        Hm = np.zeros((7, 5))
        Hm[:4, :4] = np.eye(4)
        rz = math.exp(p[4])
        dc = coupling_jacobian(p[1], p[2], rz)  # dc/d(gx, gy, rz); log rz: times rz
        Hm[4:7, 1], Hm[4:7, 2], Hm[4:7, 4] = dc[:, 0], dc[:, 1], dc[:, 2] * rz
        return Hm

    p = np.array([bm, gx, gy, gz, math.log(min(max(rz_init, lo), hi))])
    ok = bool(np.all(np.isfinite(p)) and gx > 0 and gy > 0)
    at_bound = False
    it = 0
    if ok:
        for _ in range(50):
            r = beta - h(p)
            Hm = jac(p)
            Fi = Hm.T @ W @ Hm
            step = np.linalg.lstsq(Fi, Hm.T @ W @ r, rcond=None)[0]
            # keep gx, gy positive
            lam = 1.0
            while lam > 1e-4 and (p[1] + lam * step[1] <= 0 or p[2] + lam * step[2] <= 0):
                lam *= 0.5
            p = p + lam * step
            p[4] = min(max(p[4], math.log(lo)), math.log(hi))
            if np.max(np.abs(lam * step) / np.maximum(np.abs(p), 1e-12)) < 1e-12:
                break
        at_bound = bool(p[4] <= math.log(lo) + 1e-12 or p[4] >= math.log(hi) - 1e-12) and rz_bounds is not None
        Hm = jac(p)
        cov_p = _inv_scaled(Hm.T @ W @ Hm)
        rz = math.exp(p[4])
        T = np.diag([1, 1, 1, 1, rz])  # d theta / d p
        theta = np.array([p[0], p[1], p[2], p[3], rz])
        theta_cov = T @ cov_p @ T
        chi2 = float((beta - h(p)) @ W @ (beta - h(p)))
    else:
        theta = np.array([bm, gx, gy, gz, np.nan])
        theta_cov = None
        chi2 = math.nan
    info = {"iterations": it + 1, "chi2": chi2, "dof": 2, "rz_start": float(rz_init), "rz_at_bound": at_bound}
    return theta, theta_cov, info



NEGATIVE_N_SIGMA = 2.0
"""A non-positive linear estimate more than this many of its sigmas below zero is physically impossible (the data
contradict the model); one within it is merely not determined (consistent with a small positive value)."""

_AXES = {"b_over_m": "translational (thrust)", "db_over_Jx": "roll", "db_over_Jy": "pitch", "k_over_Jz": "yaw"}


def nonpositive_groups(beta: np.ndarray, cov: np.ndarray, skip: set[str], layout: str
                       ) -> dict[str, dict[str, Any]]:
    """The groups among ``(b/m, d b/Jx, d b/Jy, k/Jz)`` whose linear estimate is not positive (or not finite).

    Each entry: ``value``, ``std``, ``n_sigma`` (how far below zero), ``impossible`` (more than
    :data:`NEGATIVE_N_SIGMA` below zero: the equation contradicts the model, not just a group the data do not
    determine) and ``note``, the reason a report shows. ``skip``: groups already handled (not excited, no data).
    """
    out: dict[str, dict[str, Any]] = {}
    for i, g in enumerate(("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz")):
        v = float(beta[i])
        if g in skip or (math.isfinite(v) and v > 0):
            continue
        var = float(cov[i, i]) if np.isfinite(cov[i, i]) else math.nan
        sd = math.sqrt(var) if var >= 0 else math.nan
        ns = (-v / sd) if (math.isfinite(v) and math.isfinite(sd) and sd > 0) else math.inf
        impossible = not (ns <= NEGATIVE_N_SIGMA)
        hint = ("check the thrust curve that turned the motor outputs into commands (meta.thrust_curve), the frames "
                "(z up) and the position/velocity source (an estimate that drifts or jumps)" if g == "b_over_m" else
                f"check that the rotor layout ({layout}) and the motor order match the vehicle (a '+' / 'X' or "
                "motor-numbering mismatch flips or mixes the torques: --layout), and that the log's attitude and "
                "motor outputs are fast enough for the rotational dynamics")
        got = f"came out {v:.4g} ± {sd:.2g}" if math.isfinite(sd) else f"came out {v:.4g}"
        if impossible:
            note = (f"{got}, not positive ({ns:.1f} sigma below zero): physically impossible, the {_AXES[g]} "
                    f"equation does not fit the model F = b u^2 with these commands; withheld ({hint})")
        else:
            note = (f"{got}, within {NEGATIVE_N_SIGMA:g} sigma of zero: not positive, so not a physical value; the "
                    f"data do not determine it")
        out[g] = {"value": v, "std": sd, "n_sigma": ns, "impossible": impossible, "note": note}
    return out
