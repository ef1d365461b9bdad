"""The filter loop and the smoother (one job: run the EKF on a prepared problem; states-only RTS smoothing).

:func:`run_filter` runs the compiled loop (:mod:`.kernel`) when numba is installed, else (or with
``backend="numpy"``) :func:`_np_filter`, the same algorithm in numpy on :func:`transition_numpy` (the one
sensitivity core, :func:`quadflow.sensitivity.transition`); tests hold the two equal to 1e-9. Measurement model
``h(x) = H x`` with ``H`` a selection; yaw and roll innovations wrapped; Joseph-form update. :func:`smooth_states`
/ :func:`rts_smoother`: Rauch-Tung-Striebel on the stored run.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg as sla

from ...errors import ConfigError
from ...model import QuadModel
from ...sensitivity import HAVE_NUMBA, transition
from .kernel import k_filter, k_rts

if TYPE_CHECKING:
    from .problem import AugmentedSpec, EKFProblem

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class FilterOutput:
    """Raw output of one filter run: ``X`` (N, n) filtered states, ``Pdiag`` (N, n) their variances, ``Nu`` (N, m)
    innovations, ``Sd`` (N, m) their predicted variances and ``NIS`` (N,) (row 0 unused), ``Plast`` (n, n) final
    covariance; ``Xp, Pp, Pf, Phis`` the predicted states, covariances, filtered covariances and transition
    Jacobians when stored (smoother)."""

    X: np.ndarray
    Pdiag: np.ndarray
    Nu: np.ndarray
    NIS: np.ndarray
    loglik: float
    Plast: np.ndarray
    Xp: np.ndarray
    Pp: np.ndarray
    Pf: np.ndarray
    Phis: np.ndarray
    fail_step: int
    fail_code: int
    filter_s: float
    backend: str
    Sd: np.ndarray | None = None


def transition_numpy(model: QuadModel, x: np.ndarray, u: np.ndarray, spec: AugmentedSpec, dt: float,
                     discretization: str = "rk4") -> tuple[np.ndarray, np.ndarray]:
    """Augmented transition in plain numpy: ``(x_next (n,), Phi = dF/dx (n, n))``, ``x = [s (12), z (p)]``,
    command ``u`` (4,) held over ``dt`` [s]: :func:`quadflow.sensitivity.transition` with ``spec``'s map
    ``theta = exp(Lu z + c)`` (exact Jacobian, the one sensitivity core)."""
    return transition(model, x, u, spec.Lu, spec.c, dt, discretization, backend="numpy")


def input_matrix(model: QuadModel, s: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``B = df/d(u^2)`` (12, 4) at state ``s`` (12,) and groups ``theta`` (5,): column i is
    ``f(s, e_i) - f(s, 0)`` (exact: the model is affine in each ``u_i^2``)."""
    f0 = model.f(0.0, s, np.zeros(4), theta)
    return np.column_stack([model.f(0.0, s, np.eye(4)[i], theta) - f0 for i in range(4)])


def _np_filter(model: QuadModel, spec: AugmentedSpec, Y: np.ndarray, U: np.ndarray, Su: np.ndarray,
               obs: np.ndarray, wrap: np.ndarray, Rd: np.ndarray, x0: np.ndarray, P0: np.ndarray, Qd: np.ndarray,
               dt: float, disc: str, store: bool, X: np.ndarray, Pdiag: np.ndarray, Nu: np.ndarray,
               NIS: np.ndarray, Sd: np.ndarray, Xp: np.ndarray, Pp: np.ndarray, Pf: np.ndarray, Phis: np.ndarray,
               Plast: np.ndarray) -> tuple[int, int, float]:
    """Pure-numpy EKF loop, the same algorithm as :func:`_filter_impl` (the reference and the fallback)."""
    N = Y.shape[0]
    n = x0.shape[0]
    m = obs.shape[0]
    x = x0.copy()
    P = P0.copy()
    Rm = np.diag(Rd)
    I = np.eye(n)
    any_su = bool(np.any(np.diagonal(Su, axis1=1, axis2=2) > 0))
    loglik = 0.0
    c2pi = m * math.log(2.0 * math.pi)
    X[0] = x
    Pdiag[0] = np.diag(P)
    if store:
        Xp[0], Pp[0], Pf[0] = x, P, P
    for k in range(1, N):
        xn, Phi = transition_numpy(model, x, U[k - 1], spec, dt, disc)
        Pn = Phi @ P @ Phi.T
        Pn[np.diag_indices(n)] += Qd
        if any_su:
            B = input_matrix(model, x[:12], spec.theta(x[12:])) * (2.0 * U[k - 1] * dt)
            Pn[:12, :12] += B @ Su[k - 1] @ B.T
        if store:
            Phis[k - 1], Xp[k], Pp[k] = Phi, xn, Pn
        nu = Y[k] - xn[obs]
        nu[wrap] = (nu[wrap] + math.pi) % TWO_PI - math.pi
        S = Pn[np.ix_(obs, obs)] + Rm
        Sd[k] = np.diag(S)
        PHt = Pn[:, obs]
        try:
            cf = sla.cho_factor(S, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            return k, 2, loglik
        K = sla.cho_solve(cf, PHt.T, check_finite=False).T
        sol = sla.cho_solve(cf, nu, check_finite=False)
        nis = float(nu @ sol)
        NIS[k] = nis
        loglik += -0.5 * (nis + 2.0 * float(np.sum(np.log(np.diag(cf[0])))) + c2pi)
        Nu[k] = nu
        x = xn + K @ nu
        # Joseph form (see _filter_impl): symmetric positive semidefinite for any gain, robust to round-off in K.
        IKH = I.copy()
        IKH[:, obs] -= K
        P = IKH @ Pn @ IKH.T + (K * Rd) @ K.T
        P = 0.5 * (P + P.T)
        X[k] = x
        Pdiag[k] = np.diag(P)
        if store:
            Pf[k] = P
        if not np.all(np.isfinite(x)):
            return k, 1, loglik
        dP = np.diag(P)
        if not (np.all(dP >= 0.0) and np.all(np.isfinite(dP))):
            return k, 3, loglik
    Plast[:, :] = P
    return 0, 0, loglik


def rts_smoother(Xf: np.ndarray, Pf: np.ndarray, Xp: np.ndarray, Pp: np.ndarray,
                 Phis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel smoother on stored filter output.

    ``Xf, Xp`` (N, n) filtered and predicted states, ``Pf, Pp`` (N, n, n) their covariances, ``Phis`` (N, n, n)
    with ``Phis[k]`` the transition Jacobian from ``t_k`` to ``t_{k+1}``. Returns smoothed ``(Xs, Ps)``.
    Angle differences are not wrapped: the filter's angles are continuous (only innovations are wrapped).
    """
    N = Xf.shape[0]
    Xs = Xf.copy()
    Ps = Pf.copy()
    for k in range(N - 2, -1, -1):
        cf = sla.cho_factor(Pp[k + 1], lower=True, check_finite=False)
        C = sla.cho_solve(cf, Phis[k] @ Pf[k], check_finite=False).T  # Pf Phi' Pp^-1
        Xs[k] = Xf[k] + C @ (Xs[k + 1] - Xp[k + 1])
        Ps[k] = Pf[k] + C @ (Ps[k + 1] - Pp[k + 1]) @ C.T
    return Xs, Ps


def smooth_states(out: FilterOutput) -> np.ndarray:
    """RTS-smoothed augmented states (N, n) of a stored filter run (compiled when numba is available; else
    :func:`rts_smoother`)."""
    if out.Xp.shape[0] != out.X.shape[0]:
        raise ConfigError("smooth_states needs a filter run with store=True")
    if out.backend == "numba" and HAVE_NUMBA:
        Xs = np.empty_like(out.X)
        if k_rts(out.X, out.Pf, out.Xp, out.Pp, out.Phis, Xs):
            return Xs
    return rts_smoother(out.X, out.Pf, out.Xp, out.Pp, out.Phis)[0]


def run_filter(pb: EKFProblem, backend: str | None = None, *, store: bool | None = None) -> FilterOutput:
    """Run the EKF loop on a prepared problem; ``backend`` None: as ``pb.config.backend`` says; ``store`` (keep
    what the smoother needs) None: ``pb.config.smoother``."""
    cfg = pb.config
    want = cfg.backend if backend is None else backend
    if want not in ("auto", "numba", "numpy"):
        raise ConfigError(f"backend must be 'auto', 'numba' or 'numpy', got {want!r}")
    if want == "numba" and not HAVE_NUMBA:
        raise ConfigError("backend 'numba' requested but numba is not installed")
    be = "numba" if (want == "numba" or (want == "auto" and HAVE_NUMBA)) else "numpy"
    N, m = pb.Y.shape
    n = pb.x0.shape[0]
    X = np.zeros((N, n))
    Pdiag = np.zeros((N, n))
    Nu = np.zeros((N, m))
    Sd = np.ones((N, m))
    NIS = np.zeros(N)
    st = bool(cfg.smoother) if store is None else bool(store)
    shp = (N, n, n) if st else (1, n, n)
    Xp = np.zeros((N if st else 1, n))
    Pp, Pf, Phis = np.zeros(shp), np.zeros(shp), np.zeros(shp)
    Plast = np.zeros((n, n))
    Su = pb.Su if pb.Su is not None else np.zeros((N, 4, 4))
    Su = np.ascontiguousarray(Su, dtype=float)
    t0 = time.perf_counter()
    if be == "numba":
        mix = np.ascontiguousarray(pb.model.layout.mixer_matrix(), dtype=float)
        fk, fc, ll = k_filter(pb.Y, pb.U, Su, pb.obs, pb.wrap, np.ascontiguousarray(pb.Rd, dtype=float), pb.x0,
                              pb.P0, np.ascontiguousarray(pb.Qd, dtype=float), pb.spec.Lu, pb.spec.c, mix,
                              float(pb.dt), float(pb.model.gravity), bool(cfg.small_angle),
                              cfg.discretization == "rk4", st, X, Pdiag, Nu, NIS, Sd, Xp, Pp, Pf, Phis, Plast)
    else:
        with np.errstate(all="ignore"):  # a diverging filter is detected and reported, not warned about
            fk, fc, ll = _np_filter(pb.model, pb.spec, pb.Y, pb.U, Su, pb.obs, pb.wrap, pb.Rd, pb.x0, pb.P0, pb.Qd,
                                    pb.dt, cfg.discretization, st, X, Pdiag, Nu, NIS, Sd, Xp, Pp, Pf, Phis, Plast)
    filter_s = time.perf_counter() - t0
    return FilterOutput(X=X, Pdiag=Pdiag, Nu=Nu, NIS=NIS, loglik=float(ll), Plast=Plast, Xp=Xp, Pp=Pp, Pf=Pf,
                        Phis=Phis, fail_step=int(fk), fail_code=int(fc), filter_s=filter_s, backend=be, Sd=Sd)


__all__ = ["FilterOutput", "input_matrix", "rts_smoother", "run_filter", "smooth_states", "transition_numpy"]
