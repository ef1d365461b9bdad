"""Identifiability bookkeeping: which quantities the groups and the anchors determine, and their values.

Motion data with normalised commands fix the five groups (:data:`quadflow.params.GROUP_NAMES`) and leave two
scale symmetries, (m, b, J, k)*alpha and (d, J, k)*beta; known anchors fix some of them (:func:`determined`).
:func:`physical_from_groups` derives the determined physical parameters (delta-method sigma),
:func:`derived_figures` the figures the groups alone determine (hover command, thrust-to-weight, ...),
:func:`anchor_conflicts` warns when anchors over-determine a group and disagree with the data.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..model import GRAVITY
from ..params import GROUP_NAMES, PARAM_NAMES, RotorLayout

__all__ = ["LOG_GROUPS", "anchor_conflicts", "anchor_hint", "depends_on", "derived_figures", "determined",
           "physical_from_groups"]

# Exponents of the two scaling symmetries (m, b, J, k) * alpha and (d, J, k) * beta per parameter.
_SCALE = {"m": (1, 0), "d": (0, 1), "Jx": (1, 1), "Jy": (1, 1), "Jz": (1, 1), "b": (1, 0), "k": (1, 1)}

# log(groups) = L @ log(params), rows GROUP_NAMES, columns PARAM_NAMES
LOG_GROUPS = np.array([
    # m  d  Jx Jy Jz b  k
    [-1, 0, 0, 0, 0, 1, 0],  # b/m
    [0, 1, -1, 0, 0, 1, 0],  # d b / Jx
    [0, 1, 0, -1, 0, 1, 0],  # d b / Jy
    [0, 0, 0, 0, -1, 0, 1],  # k / Jz
    [0, 0, -1, 0, 1, 0, 0],  # Jz / Jx
], dtype=float)


def determined(known: Mapping[str, float] | set[str] | tuple[str, ...]) -> dict[str, bool]:
    """Which physical parameters the groups plus the ``known`` anchors determine.

    Motion data fix the groups, leaving two scale symmetries (m, b, J, k)*alpha and (d, J, k)*beta; a parameter
    is determined when its scale exponents lie in the span of the known parameters' exponents.
    """
    names = set(known)
    rows = np.array([_SCALE[n] for n in names], dtype=float).reshape(-1, 2)
    rank = np.linalg.matrix_rank(rows) if len(rows) else 0
    out = {}
    for p in PARAM_NAMES:
        if p in names:
            out[p] = True
            continue
        e = np.array(_SCALE[p], dtype=float)
        aug = np.vstack([rows, e]) if len(rows) else e[None, :]
        out[p] = bool(np.linalg.matrix_rank(aug) == rank)
    return out


def physical_from_groups(theta: np.ndarray, theta_cov: np.ndarray | None,
                         known: Mapping[str, float]) -> tuple[dict[str, float], dict[str, float]]:
    """Values and standard deviations of the determined physical parameters (known ones: std 0).

    Works in log space: log(groups) = L log(params); known anchors fix rows. Delta method for the std.
    """
    det = determined(known)
    theta = np.asarray(theta, dtype=float)
    if np.any(theta <= 0) or not np.all(np.isfinite(theta)):
        return {}, {}
    kn = [p for p in PARAM_NAMES if p in known]
    E = np.zeros((len(kn), 7))
    for i, p in enumerate(kn):
        E[i, PARAM_NAMES.index(p)] = 1.0
    Amat = np.vstack([LOG_GROUPS, E])
    rhs = np.concatenate([np.log(theta), np.log([known[p] for p in kn])])
    pinv = np.linalg.pinv(Amat)
    logp = pinv @ rhs
    if theta_cov is not None:
        cov_lg = np.asarray(theta_cov) / np.outer(theta, theta)
        Cfull = np.zeros((Amat.shape[0], Amat.shape[0]))
        Cfull[:5, :5] = cov_lg
        cov_lp = pinv @ Cfull @ pinv.T
    else:
        cov_lp = None
    vals, stds = {}, {}
    for i, p in enumerate(PARAM_NAMES):
        if not det[p]:
            continue
        v = float(np.exp(logp[i]))
        vals[p] = float(known[p]) if p in known else v
        if p in known:
            stds[p] = 0.0
        elif cov_lp is not None:
            stds[p] = v * math.sqrt(max(cov_lp[i, i], 0.0))
    return vals, stds


def anchor_conflicts(theta: np.ndarray, theta_cov: np.ndarray | None, known: Mapping[str, float],
                     *, rel_tol: float = 0.05, n_sigma: float = 3.0) -> list[str]:
    """Warnings for known values that over-determine a group and disagree with the data's estimate of it.

    With more anchors than the two scale symmetries need (e.g. m, d and b), some groups are fixed by the
    anchors alone; a group whose anchor value differs from the identified one by more than ``rel_tol`` and
    ``n_sigma`` standard deviations is reported.
    """
    kn = [p for p in PARAM_NAMES if p in known]
    if len(kn) < 3:
        return []
    out = []
    for i, g in enumerate(GROUP_NAMES):
        row = LOG_GROUPS[i]
        used = [PARAM_NAMES[j] for j in np.flatnonzero(row)]
        if not all(p in known for p in used):
            continue
        anchor = float(np.exp(sum(row[PARAM_NAMES.index(p)] * math.log(known[p]) for p in used)))
        rel = (theta[i] - anchor) / anchor
        sd = math.sqrt(theta_cov[i, i]) / anchor if theta_cov is not None else 0.0
        if abs(rel) > rel_tol and abs(rel) > n_sigma * sd:
            out.append(f"known {', '.join(used)} give {g} = {anchor:.5g} but the data give {theta[i]:.5g} "
                       f"({rel:+.1%}): the anchors are inconsistent with the flight; derived parameters mix them")
    return out


def _numjac(fun: Any, x: np.ndarray) -> np.ndarray:
    """Central-difference Jacobian of a cheap scalar-vector function (post-processing only, not a hot loop)."""
    x = np.asarray(x, dtype=float)
    f0 = np.atleast_1d(fun(x))
    jac = np.zeros((f0.size, x.size))
    for j in range(x.size):
        h = 1e-6 * max(abs(x[j]), 1e-8)
        e = np.zeros_like(x)
        e[j] = h
        jac[:, j] = (np.atleast_1d(fun(x + e)) - np.atleast_1d(fun(x - e))) / (2 * h)
    return jac


DERIVED_USES: dict[str, frozenset[str]] = {
    "hover_command": frozenset({"b_over_m"}), "hover_thrust": frozenset({"b_over_m"}),
    "thrust_to_weight": frozenset({"b_over_m"}), "Jy_over_Jx": frozenset({"db_over_Jx", "db_over_Jy"}),
    "k_over_db": frozenset({"db_over_Jx", "k_over_Jz", "Jz_over_Jx"}),
}
"""The groups each figure of :func:`derived_figures` is computed from."""


def derived_figures(theta: np.ndarray, theta_cov: np.ndarray | None, layout: RotorLayout,
                    gravity: float = GRAVITY) -> dict[str, tuple[float, float | None, str, str]]:
    """Physically meaningful figures that the groups alone determine: ``{name: (value, std, unit, description)}``."""
    n = layout.n_rotors
    funcs = {
        "hover_command": (lambda g: math.sqrt(gravity / (n * g[0])), "1",
                          "equal command on all rotors that holds level hover"),
        "hover_thrust": (lambda g: gravity / (n * g[0]), "1",
                         "thrust fraction u^2 at hover (the figure autopilots log: MOT_THST_HOVER, CTUN.ThH, "
                         "hover_thrust_estimate)"),
        "thrust_to_weight": (lambda g: n * g[0] / gravity, "1", "thrust at full command over weight"),
        "Jy_over_Jx": (lambda g: g[1] / g[2], "1", "pitch over roll inertia"),
        "k_over_db": (lambda g: g[3] * g[4] / g[1], "1", "yaw torque coefficient over (arm * thrust coefficient)"),
    }
    out = {}
    for name, (fn, unit, desc) in funcs.items():
        try:
            v = float(fn(theta))
        except (ValueError, ZeroDivisionError):
            continue
        std = None
        if theta_cov is not None:
            J = _numjac(lambda g: np.array([fn(g)]), theta)  # noqa: B023 -- called here, within the iteration
            std = float(math.sqrt(max((J @ theta_cov @ J.T)[0, 0], 0.0)))
        out[name] = (v, std, unit, desc)
    return out


def depends_on(p: str, known: Mapping[str, float]) -> set[str]:
    """Groups the derivation of physical parameter ``p`` uses (conservative)."""
    dep = {"m": {"b_over_m"}, "b": {"b_over_m"}, "d": {"b_over_m", "db_over_Jx"},
           "Jx": {"b_over_m", "db_over_Jx"}, "Jy": {"b_over_m", "db_over_Jy"},
           "Jz": {"b_over_m", "db_over_Jx", "Jz_over_Jx"},
           "k": {"b_over_m", "db_over_Jx", "Jz_over_Jx", "k_over_Jz"}}
    return dep[p]


def anchor_hint(p: str, known: Mapping[str, float]) -> str:
    if not known:
        return "give m and d (e.g. --known m=0.65,d=0.165) to determine it"
    return f"the anchors {sorted(known)} do not fix its scale; m and d together suffice"
