"""The compiled EKF loop (one job: the filter and the RTS smoother as numba kernels, and their cache keying).

The kernel has no dynamics of its own: the transition is :func:`quadflow.sensitivity.augmented_transition_into`
(one RK4 or Euler step of :func:`quadflow.model.deriv_into` with its exact chained Jacobian) and the command
effect :func:`quadflow.sensitivity.input_jacobian_into`; here are the filter's own algebra (Cholesky solves, the
Joseph update), the loop (:func:`_filter_impl`) and the states-only RTS recursion (:func:`_rts_impl`). Without
numba the same functions run as plain Python (slow; :mod:`.filter` has the numpy loop for that case).

Compilation: the entry points :data:`k_filter`, :data:`k_rts` and :data:`k_transition` use numba's on-disk cache
(``cache=True``) where numba puts it (``NUMBA_CACHE_DIR`` if the caller set it, else this package's
``__pycache__``, else numba's user-wide folder; nothing here sets an environment variable). numba keys a cached
function on its own source file only, so each entry point is a closure over :data:`KERNEL_KEY_INT`, a fingerprint
of the model.py and sensitivity.py code it compiles in (:func:`quadflow.sensitivity.core_code_key`): numba's cache
index includes a closure's cell values, so an edit there recompiles.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ...model import QuadModel
from ...sensitivity import (
    HAVE_NUMBA,
    augmented_transition_into,
    core_code_key,
    input_jacobian_into,
    matmul_into,
)

_numba: Any = None
if HAVE_NUMBA:
    import numba as _numba


def _jit(fn: Any) -> Any:
    """``numba.njit(nogil=True)`` (not cached itself: compiled into the cached entry points); without numba,
    ``fn`` itself."""
    if not HAVE_NUMBA:
        return fn
    return _numba.njit(nogil=True, error_model="numpy")(fn)


@_jit
def _k_mmt(A, B, C):  # pragma: no cover - compiled
    """C = A @ B.T."""
    n, r = A.shape
    c = B.shape[0]
    for i in range(n):
        for j in range(c):
            acc = 0.0
            for k in range(r):
                acc += A[i, k] * B[j, k]
            C[i, j] = acc


@_jit
def _k_chol(S, L):  # pragma: no cover - compiled
    """Cholesky S = L L' (lower); returns False if S is not positive definite."""
    m = S.shape[0]
    L[:, :] = 0.0
    for j in range(m):
        acc = S[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if not (acc > 0.0):
            return False
        L[j, j] = math.sqrt(acc)
        for i in range(j + 1, m):
            acc = S[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / L[j, j]
    return True


@_jit
def _k_cho_solve(L, B, X):  # pragma: no cover - compiled
    """Solve (L L') X = B for X (B, X: (m, r))."""
    m = L.shape[0]
    r = B.shape[1]
    for c in range(r):
        for i in range(m):  # forward
            acc = B[i, c]
            for k in range(i):
                acc -= L[i, k] * X[k, c]
            X[i, c] = acc / L[i, i]
        for i in range(m - 1, -1, -1):  # backward
            acc = X[i, c]
            for k in range(i + 1, m):
                acc -= L[k, i] * X[k, c]
            X[i, c] = acc / L[i, i]


@_jit
def _input_cov_impl(s, u, su, th, mix, gravity, small_angle, dt, Pn, f0, f1, ue, Bu, Gu, W):  # pragma: no cover
    """Add the command-resolution covariance ``Gu' su Gu`` to ``Pn[:12, :12]``: ``su`` (4, 4) the covariance of
    the commands' errors, row r of ``Gu`` (4, 12) ``dt df/du_r`` (``Bu`` from
    :func:`quadflow.sensitivity.input_jacobian_into`: ``2 u_r dt (f(s, e_r) - f(s, 0))``, exact); rows of
    commands without error are zero."""
    input_jacobian_into(Bu, s, u, th, mix, small_angle, gravity, dt, f0, f1, ue)  # Bu = dt df/du
    for r in range(4):
        ok = su[r, r] > 0.0
        for i in range(12):
            Gu[r, i] = Bu[i, r] if ok else 0.0
    matmul_into(su, Gu, W)  # W = su Gu (4, 12)
    for i in range(12):
        for r in range(4):
            g = Gu[r, i]
            if g == 0.0:
                continue
            for j in range(12):
                Pn[i, j] += g * W[r, j]


@_jit
def _filter_impl(Y, U, Su, obs, wrap, Rd, x0, P0, Qd, Lu, cvec, mix, dt, gravity, small_angle, rk4, store,
                 X, Pdiag, Nu, NIS, Sd, Xp, Pp, Pf, Phis, Plast):  # pragma: no cover - compiled
    """The whole EKF loop; returns (step where it failed or 0, failure code, log-likelihood)."""
    N = Y.shape[0]
    n = x0.shape[0]
    m = obs.shape[0]
    npar = n - 12
    x = x0.copy()
    P = P0.copy()
    xn = np.empty(n)
    Phi = np.empty((n, n))
    S = np.empty((m, m))
    L = np.empty((m, m))
    HP = np.empty((m, n))
    T1 = np.empty((n, n))
    Pn = np.empty((n, n))
    Pn2 = np.empty((n, n))
    Kt = np.empty((m, n))
    nu = np.empty(m)
    nu2 = np.empty((m, 1))
    sol = np.empty((m, 1))
    th = np.empty(5)
    f0 = np.empty(12)
    f1 = np.empty(12)
    ue = np.empty(4)
    Bu = np.empty((12, 4))
    Gu = np.empty((4, 12))
    W = np.empty((4, 12))
    any_su = False
    for k in range(N):
        for r in range(4):
            if Su[k, r, r] > 0.0:
                any_su = True
    loglik = 0.0
    c2pi = m * math.log(2.0 * math.pi)
    X[0] = x
    for i in range(n):
        Pdiag[0, i] = P[i, i]
    if store:
        Xp[0] = x
        Pp[0] = P
        Pf[0] = P
    for k in range(1, N):
        augmented_transition_into(x, U[k - 1], Lu, cvec, mix, dt, gravity, small_angle, rk4, xn, Phi)
        matmul_into(Phi, P, T1)
        _k_mmt(T1, Phi, Pn)
        for i in range(n):
            Pn[i, i] += Qd[i]
        if any_su:
            for i in range(5):
                acc = cvec[i]
                for j in range(npar):
                    acc += Lu[i, j] * x[12 + j]
                th[i] = math.exp(acc)
            _input_cov_impl(x, U[k - 1], Su[k - 1], th, mix, gravity, small_angle, dt, Pn, f0, f1, ue, Bu,
                            Gu, W)
        if store:
            Phis[k - 1] = Phi
            Xp[k] = xn
            Pp[k] = Pn
        # update: H selects the observed states
        for a in range(m):
            ia = obs[a]
            v = Y[k, a] - xn[ia]
            if wrap[a]:
                v = (v + math.pi) % (2.0 * math.pi) - math.pi
            nu[a] = v
            for b in range(m):
                S[a, b] = Pn[ia, obs[b]]
            S[a, a] += Rd[a]
            Sd[k, a] = S[a, a]
            for i in range(n):
                HP[a, i] = Pn[ia, i]
        ok = _k_chol(S, L)
        if not ok:
            return k, 2, loglik
        _k_cho_solve(L, HP, Kt)  # Kt = S^-1 H P = K'
        for a in range(m):
            nu2[a, 0] = nu[a]
        _k_cho_solve(L, nu2, sol)
        nis = 0.0
        logdet = 0.0
        for a in range(m):
            nis += nu[a] * sol[a, 0]
            logdet += 2.0 * math.log(L[a, a])
        NIS[k] = nis
        loglik += -0.5 * (nis + logdet + c2pi)
        for a in range(m):
            Nu[k, a] = nu[a]
        for i in range(n):
            acc = 0.0
            for a in range(m):
                acc += Kt[a, i] * nu[a]
            x[i] = xn[i] + acc
        # Joseph form P = (I - K H) P (I - K H)' + K R K': unlike the short form (I - K H) P it is symmetric
        # positive semidefinite for *any* gain, so round-off in K cannot make P indefinite - which matters here,
        # where the parameter variances shrink by orders of magnitude below those of the state block.
        # With H a selection, (I - K H) Pn = Pn - K (H Pn) and M (I - K H)' = M - (M H') K': the same Joseph
        # form at a third of the cost of forming I - K H.
        for i in range(n):
            for j in range(n):
                acc = Pn[i, j]
                for a in range(m):
                    acc -= Kt[a, i] * HP[a, j]
                T1[i, j] = acc
        for i in range(n):
            for j in range(n):
                acc = T1[i, j]
                for a in range(m):
                    acc += (Kt[a, i] * Rd[a] - T1[i, obs[a]]) * Kt[a, j]
                Pn2[i, j] = acc
        for i in range(n):
            for j in range(i, n):
                v = 0.5 * (Pn2[i, j] + Pn2[j, i])
                P[i, j] = v
                P[j, i] = v
        X[k] = x
        for i in range(n):
            Pdiag[k, i] = P[i, i]
        if store:
            Pf[k] = P
        for i in range(n):
            if not math.isfinite(x[i]):
                return k, 1, loglik
        for i in range(n):
            if not (P[i, i] >= 0.0 and math.isfinite(P[i, i])):
                return k, 3, loglik
    Plast[:, :] = P
    return 0, 0, loglik


@_jit
def _rts_impl(Xf, Pf, Xp, Pp, Phis, Xs):  # pragma: no cover - compiled
    """RTS smoother, states only: ``Xs[k] = Xf[k] + C_k (Xs[k+1] - Xp[k+1])``, ``C_k = Pf_k Phi_k' Pp_{k+1}^-1``
    (the state recursion needs no smoothed covariance). Returns False if some ``Pp`` is not positive definite."""
    N, n = Xf.shape
    L = np.empty((n, n))
    B = np.empty((n, n))
    Ct = np.empty((n, n))
    d = np.empty((n, 1))
    for i in range(n):
        Xs[N - 1, i] = Xf[N - 1, i]
    for k in range(N - 2, -1, -1):
        if not _k_chol(Pp[k + 1], L):
            return False
        matmul_into(Phis[k], Pf[k], B)  # Phi Pf = (Pf Phi')'
        _k_cho_solve(L, B, Ct)  # Ct = Pp^-1 Phi Pf = C'
        for i in range(n):
            d[i, 0] = Xs[k + 1, i] - Xp[k + 1, i]
        for i in range(n):
            acc = Xf[k, i]
            for j in range(n):
                acc += Ct[j, i] * d[j, 0]
            Xs[k, i] = acc
    return True


KERNEL_KEY: str = core_code_key()
"""Fingerprint of the model.py and sensitivity.py code compiled into the entry points."""
KERNEL_KEY_INT: int = int(KERNEL_KEY[:15], 16)  # a plain int: numba hashes a closure's cell values into its cache key


def _entry_points(key: int) -> tuple[Any, Any, Any]:
    """The compiled entry points called from Python, cached on disk (``cache=True``). Each is a closure over
    ``key`` (:data:`KERNEL_KEY_INT`): numba hashes a closure's cell values into the cache index, so changed
    model.py or sensitivity.py code misses the cache and recompiles. The functions they call are compiled into
    them (not cached separately)."""

    def k_filter(Y, U, Su, obs, wrap, Rd, x0, P0, Qd, Lu, cvec, mix, dt, gravity, small_angle, rk4, store,
                 X, Pdiag, Nu, NIS, Sd, Xp, Pp, Pf, Phis, Plast):  # pragma: no cover - compiled
        if key == -1:  # never true: references the key so that it is part of the closure
            return -1, -1, 0.0
        return _filter_impl(Y, U, Su, obs, wrap, Rd, x0, P0, Qd, Lu, cvec, mix, dt, gravity, small_angle, rk4,
                            store, X, Pdiag, Nu, NIS, Sd, Xp, Pp, Pf, Phis, Plast)

    def k_transition(x, u, Lu, cvec, mix, dt, gravity, small_angle, rk4, xn, Phi):  # pragma: no cover
        if key == -1:
            return
        augmented_transition_into(x, u, Lu, cvec, mix, dt, gravity, small_angle, rk4, xn, Phi)

    def k_rts(Xf, Pf, Xp, Pp, Phis, Xs):  # pragma: no cover - compiled
        if key == -1:
            return False
        return _rts_impl(Xf, Pf, Xp, Pp, Phis, Xs)

    if not HAVE_NUMBA:
        return k_filter, k_transition, k_rts
    # numpy's error model: a division by zero gives inf/nan (caught by the filter's divergence test and reported as
    # a divergence at that step) instead of raising ZeroDivisionError out of the compiled code
    jit = _numba.njit(nogil=True, cache=True, error_model="numpy")
    return jit(k_filter), jit(k_transition), jit(k_rts)


k_filter, k_transition, k_rts = _entry_points(KERNEL_KEY_INT)


def warm_up() -> None:
    """Compile (or load from the on-disk cache) the filter kernel on a tiny problem; no-op without numba."""
    if not HAVE_NUMBA:
        return
    from ...params import TABLE1 as _T
    from .problem import AugmentedSpec

    n, m, N = 17, 6, 3
    spec = AugmentedSpec.build({"m": _T.m, "d": _T.d})
    x0 = np.concatenate([np.zeros(12), np.log([_T.Jx, _T.Jy, _T.Jz, _T.b, _T.k])])
    z = np.zeros
    # store=False: the arrays of the stored trajectory may then be (1, ...); a run with store=True needs (N, ...)
    k_filter(z((N, m)), np.full((N, 4), 0.7), z((N, 4, 4)), np.array([0, 1, 2, 6, 7, 8], dtype=np.int64),
             np.array([False] * 5 + [True]), np.full(m, 1e-4), x0, np.eye(n), np.full(n, 1e-8), spec.Lu,
             spec.c, np.ascontiguousarray(QuadModel().layout.mixer_matrix(), dtype=float), 0.01, 9.81, False,
             True, False, z((N, n)), z((N, n)), z((N, m)), z(N), np.ones((N, m)), z((1, n)), z((1, n, n)),
             z((1, n, n)), z((1, n, n)), z((n, n)))
    eye = np.broadcast_to(np.eye(n), (N, n, n)).copy()
    k_rts(z((N, n)), eye, z((N, n)), eye.copy(), eye.copy(), z((N, n)))


__all__ = ["KERNEL_KEY", "KERNEL_KEY_INT", "k_filter", "k_rts", "k_transition", "warm_up"]
