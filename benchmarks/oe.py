"""Output-error least squares (multiple shooting) and the Cramér–Rao bound: the benchmarks' efficient reference.

Benchmark code, not an identifier of quadflow's: it is here so that the PINN and the EKF can be judged against the
statistically efficient estimator of the same problem and against the bound itself.

Problem: the record is cut into segments of ``segment_s`` seconds; segment ``j`` starts from its own unknown state
``s0_j`` (12,) and is simulated on the recorded commands (zero-order hold) with ``QuadModel.rk4_step`` (the one
dynamics definition); the five groups (log-parameterised) are shared. Residuals: every observed channel at every
sample, divided by that channel's noise sigma. Solved with ``scipy.optimize.least_squares`` (trust-region
reflective, sparse Jacobian: a residual depends on its segment's 12 initial states and the 5 groups only).
Sensitivities: forward differences of the simulation, all segments and all 17 perturbations batched in one
numpy simulation.

Cramér–Rao bound (:func:`crb`): the Fisher information ``J^T J`` of the same whitened residuals evaluated at the
truth (true segment-start states, true groups, the exact commands the simulation flew, the simulation's known
noise sigma); the bound on the groups is the group block of its inverse. It bounds estimators that treat each
segment's start as unknown; ``segment_s=None`` gives the bound of one trajectory over the whole record (the
tightest, for an estimator that uses the continuity of the whole flight and exact commands). Neither bound
includes the rounding of the commands a log stores (PWM in whole microseconds), which real estimators pay for.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from quadflow.model import STATE_NAMES, QuadModel
from quadflow.params import GROUP_NAMES

_WRAP = (6, 8)  # phi, psi: residuals wrapped to [-pi, pi)


@dataclass
class OEProblem:
    """Everything the residual needs: data ``Y`` (N, 12) (NaN where a sample is not used), commands ``U`` (N, 4),
    noise ``sigma`` (12,), segment starts ``starts`` (J,) and lengths ``lens`` (J,) in samples."""

    model: QuadModel
    Y: np.ndarray
    U: np.ndarray
    dt: float
    sigma: np.ndarray
    starts: np.ndarray
    lens: np.ndarray

    @property
    def J(self) -> int:
        return int(self.starts.size)

    @property
    def n_max(self) -> int:
        return int(self.lens.max())

    def seg_inputs(self) -> np.ndarray:
        """(J, n_max, 4) commands of each segment (padded with the last command)."""
        N = self.U.shape[0]
        idx = self.starts[:, None] + np.arange(self.n_max)[None, :]
        return self.U[np.minimum(idx, N - 1)]

    def seg_data(self) -> tuple[np.ndarray, np.ndarray]:
        """(J, n_max, 12) data and a (J, n_max, 12) bool mask of the residuals that count."""
        N = self.Y.shape[0]
        idx = self.starts[:, None] + np.arange(self.n_max)[None, :]
        inside = np.arange(self.n_max)[None, :] < self.lens[:, None]
        Yd = self.Y[np.minimum(idx, N - 1)]
        mask = inside[:, :, None] & np.isfinite(Yd)
        return np.where(mask, Yd, 0.0), mask


def segments(n: int, dt: float, segment_s: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Contiguous segments over ``n`` samples: starts and lengths (the last one takes the remainder)."""
    if segment_s is None:
        return np.array([0]), np.array([n])
    L = max(2, int(round(segment_s / dt)))
    J = max(1, n // L)
    starts = np.arange(J) * L
    lens = np.full(J, L)
    lens[-1] = n - starts[-1]
    return starts, lens


def simulate(pb: OEProblem, S0: np.ndarray, logth: np.ndarray) -> np.ndarray:
    """Simulate every segment: ``S0`` (J, B, 12) initial states, ``logth`` (J, B, 5) log-groups; returns
    (J, B, n_max, 12) states at the segment's samples."""
    U = pb.seg_inputs()
    th = np.exp(logth)
    J, B, _ = S0.shape
    out = np.empty((J, B, pb.n_max, 12))
    s = S0
    out[:, :, 0] = s
    with np.errstate(all="ignore"):
        for k in range(pb.n_max - 1):
            s = pb.model.rk4_step(s, U[:, k][:, None, :], th, pb.dt)
            out[:, :, k + 1] = s
    return out


def _resid_of(pb: OEProblem, Xs: np.ndarray, Yd: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Whitened residuals (J, B, n_max, 12) of simulated states ``Xs`` (J, B, n_max, 12)."""
    d = Xs - Yd[:, None]
    for c in _WRAP:
        d[..., c] = (d[..., c] + math.pi) % (2 * math.pi) - math.pi
    return np.where(mask[:, None], d / pb.sigma, 0.0)


def _pack(p: np.ndarray, J: int) -> tuple[np.ndarray, np.ndarray]:
    return p[:5], p[5:].reshape(J, 12)


def residual_and_jacobian(pb: OEProblem, p: np.ndarray, want_jac: bool = True
                          ) -> tuple[np.ndarray, Any]:
    """Residual vector (the counted entries, segment-major) and its sparse Jacobian (scipy CSR) at ``p`` =
    [log groups (5), s0 of each segment (J x 12)]."""
    import scipy.sparse as sp

    J = pb.J
    lth, S0 = _pack(p, J)
    Yd, mask = pb.seg_data()
    if not want_jac:
        X = simulate(pb, S0[:, None, :], np.broadcast_to(lth, (J, 1, 5)).copy())
        r = _resid_of(pb, X, Yd, mask)[:, 0]
        return r[mask], None
    B = 18  # nominal + 12 states + 5 groups
    scale = np.maximum(np.nanstd(pb.Y, axis=0), 1e-3)
    h_s = 1e-6 * np.maximum(np.abs(S0), scale)  # (J, 12)
    h_t = 1e-6
    S0b = np.repeat(S0[:, None, :], B, axis=1)
    Lb = np.repeat(np.broadcast_to(lth, (J, 1, 5)), B, axis=1).copy()
    for i in range(12):
        S0b[:, 1 + i, i] += h_s[:, i]
    for i in range(5):
        Lb[:, 13 + i, i] += h_t
    X = simulate(pb, S0b, Lb)
    R = _resid_of(pb, X, Yd, mask)  # (J, B, n_max, 12)
    r0 = R[:, 0]
    D = np.empty((J, pb.n_max, 12, 17))
    D[..., 12:] = (R[:, 13:] - r0[:, None]).transpose(0, 2, 3, 1) / h_t
    D[..., :12] = (R[:, 1:13] - r0[:, None]).transpose(0, 2, 3, 1) / h_s[:, None, None, :]
    rows_mask = mask.reshape(-1)
    r = r0.reshape(-1)[rows_mask]
    Dm = D.reshape(-1, 17)[rows_mask]
    seg_of_row = np.repeat(np.arange(J), pb.n_max * 12)[rows_mask]
    nr = r.size
    cols = np.empty((nr, 17), dtype=np.int64)
    cols[:, :5] = np.arange(5)[None, :]
    cols[:, 5:] = 5 + 12 * seg_of_row[:, None] + np.arange(12)[None, :]
    vals = np.concatenate([Dm[:, 12:], Dm[:, :12]], axis=1)
    Jm = sp.csr_matrix((vals.reshape(-1), (np.repeat(np.arange(nr), 17), cols.reshape(-1))), shape=(nr, 5 + 12 * J))
    return r, Jm


def _group_cov(Jm: Any, J: int) -> np.ndarray:
    """Group block (5, 5) of (J^T J)^-1 in log-groups, with the segments' initial states eliminated (Schur)."""
    A = (Jm.T @ Jm).toarray() if hasattr(Jm, "toarray") else Jm.T @ Jm
    Att = A[:5, :5]
    Ats = A[:5, 5:]
    S = Att.copy()
    for j in range(J):
        sl = slice(5 + 12 * j, 17 + 12 * j)
        Bj = A[sl, sl]
        Cj = Ats[:, 12 * j:12 * j + 12]
        S -= Cj @ np.linalg.solve(Bj, Cj.T)
    return np.linalg.inv(S)


def build(flight: Any, segment_s: float | None, *, sigma: np.ndarray | None = None, U: np.ndarray | None = None,
          every: int = 1) -> OEProblem:
    """An OE problem from a Flight: its 12 observed channels (a log's), its commands (or ``U``), sigma from
    ``meta.noise`` floored at 1e-4 of each channel's spread (or ``sigma``); ``every`` > 1 keeps one sample in
    ``every`` as data (the commands stay at the full rate)."""
    from quadflow.identify.base import model_for

    Y, sig = flight.observations(STATE_NAMES)
    Y = Y.copy()
    if every > 1:
        drop = np.ones(Y.shape[0], bool)
        drop[::every] = False
        Y[drop] = np.nan
    if sigma is None:
        spread = np.nanstd(Y, axis=0)
        sig = np.maximum(sig, 1e-4 * np.maximum(spread, 1e-6))
    else:
        sig = np.asarray(sigma, float)
    starts, lens = segments(Y.shape[0], flight.dt, segment_s)
    return OEProblem(model=model_for(flight), Y=Y, U=np.asarray(flight.U if U is None else U, float), dt=flight.dt,
                     sigma=sig, starts=starts, lens=lens)


@dataclass
class OEResult:
    theta: np.ndarray
    rel_std: np.ndarray  # (5,) standard deviation of log-groups (= relative sigma)
    chi2_dof: float
    nfev: int
    seconds: float
    status: int
    message: str


def fit_oe(flight: Any, theta0: np.ndarray, *, segment_s: float = 3.0, every: int = 1, max_nfev: int = 40
           ) -> OEResult:
    """Output-error fit from ``theta0`` (5,) (groups; the benchmarks start from quadflow's least squares) with the
    segment starts from the data (where a start sample is not a data sample, the nearest kept one)."""
    from scipy.optimize import least_squares

    t0 = time.perf_counter()
    pb = build(flight, segment_s, every=every)
    Yfill = pb.Y.copy()
    ok = np.isfinite(Yfill[:, 0])
    kept = np.flatnonzero(ok)
    S0 = np.empty((pb.J, 12))
    for j, a in enumerate(pb.starts):
        S0[j] = Yfill[kept[np.argmin(np.abs(kept - a))]]
    p0 = np.concatenate([np.log(theta0), S0.reshape(-1)])
    cache: dict[str, Any] = {}

    def fun(p: np.ndarray) -> np.ndarray:
        r, Jm = residual_and_jacobian(pb, p)
        cache["p"], cache["J"] = p.copy(), Jm
        return r

    def jac(p: np.ndarray) -> Any:
        if "p" in cache and np.array_equal(cache["p"], p):
            return cache["J"]
        return residual_and_jacobian(pb, p)[1]

    sol = least_squares(fun, p0, jac=jac, method="trf", tr_solver="lsmr", x_scale="jac", ftol=1e-10, xtol=1e-10,
                        gtol=1e-10, max_nfev=max_nfev)
    r, Jm = residual_and_jacobian(pb, sol.x)
    dof = max(r.size - sol.x.size, 1)
    chi2 = float(r @ r / dof)
    C = _group_cov(Jm, pb.J) * chi2
    return OEResult(theta=np.exp(sol.x[:5]), rel_std=np.sqrt(np.diag(C)), chi2_dof=chi2, nfev=int(sol.nfev),
                    seconds=time.perf_counter() - t0, status=int(sol.status), message=str(sol.message))


def crb(truth_flight: Any, theta_true: np.ndarray, noise: dict[str, float], *, segment_s: float | None = 3.0,
        every: int = 1) -> np.ndarray:
    """Cramér–Rao bound on the relative error of each group (5,) (= sigma of log-group): Fisher information of the
    whitened outputs (all 12 states measured with white noise ``noise``) at the truth of ``truth_flight`` (its
    true states and exact commands), segment starts unknown (``segment_s``) or one trajectory (None)."""
    sig = np.array([noise[c] for c in STATE_NAMES], float)
    S = truth_flight.S
    from quadflow.identify.base import model_for

    starts, lens = segments(S.shape[0], truth_flight.dt, segment_s)
    Y = S.copy()
    if every > 1:
        drop = np.ones(Y.shape[0], bool)
        drop[::every] = False
        Y[drop] = np.nan
    pb = OEProblem(model=model_for(truth_flight), Y=Y, U=np.asarray(truth_flight.U, float), dt=truth_flight.dt,
                   sigma=sig, starts=starts, lens=lens)
    p = np.concatenate([np.log(theta_true), S[starts].reshape(-1)])
    _, Jm = residual_and_jacobian(pb, p)
    return np.sqrt(np.diag(_group_cov(Jm, pb.J)))


__all__ = ["GROUP_NAMES", "OEProblem", "OEResult", "build", "crb", "fit_oe", "segments", "simulate"]
