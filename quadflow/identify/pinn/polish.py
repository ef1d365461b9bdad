"""The PINN's output-error stage (one job: refine the groups on the exact dynamics and give their covariance).

:func:`output_error_refine` solves the output-error (maximum-likelihood, exact-dynamics) problem that the PINN
approximates, from the PINN's trajectory and groups: segments with free initial states, Levenberg-Marquardt
Gauss-Newton with the exact sensitivities of the one sensitivity core (:func:`quadflow.sensitivity.step_jacobians`),
per-channel noise and autocorrelation re-estimated from the residuals; then the covariance (Gauss-Newton,
block-score check, command rounding :func:`input_quantum`) and the segment-junction check (:data:`GAP_TOL`,
:data:`MISFIT_TOL`). :func:`output_error_covariance` is the earlier white-noise covariance, kept for comparison.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...errors import IdentificationError
from ...model import QuadModel
from ...sensitivity import step_jacobians

MISFIT_TOL = 1.5
"""RMS output-error residual of a channel over its stated noise above which the model is taken not to fit that
channel (status not_converged; channels whose stated noise was floored -- smooth ones -- are not judged)."""
GAP_TOL = 3.0
"""Junction gaps between output-error segments (RMS, in units of their expected size) above which the model is
taken not to explain the data (status not_converged)."""


def input_quantum(U: np.ndarray) -> float:
    """Quantisation step of the commands (0 when they are not on a lattice): logs store PWM in whole
    microseconds, so the normalised command moves in steps of 1/(PWM range x spin range), e.g. 1/800."""
    U = np.asarray(U, dtype=float)
    qs = []
    for j in range(U.shape[1]):
        v = U[:, j]
        v = v[np.isfinite(v)]
        if v.size < 20:
            continue
        d = np.diff(np.unique(np.round(v, 12)))
        d = d[d > 1e-9]
        if d.size < 5:
            continue
        q = float(np.min(d))
        r = (v - v.min()) / q
        if np.mean(np.abs(r - np.round(r)) < 0.02) >= 0.99:
            qs.append(q)
        else:
            return 0.0
    return float(np.median(qs)) if qs else 0.0


def _autocorr_factor(e: np.ndarray, m: np.ndarray, max_lag: int) -> np.ndarray:
    """Integrated autocorrelation factor ``1 + 2 sum rho_l`` (summed until the first non-positive rho) of each
    channel of residuals ``e`` (segments, samples, k) with mask ``m``: the variance inflation of a mean of
    correlated residuals, i.e. N / N_effective."""
    ns, L, k = e.shape
    out = np.ones(k)
    for c in range(k):
        x = np.where(m[:, :, c], e[:, :, c], 0.0)
        cnt = m[:, :, c].sum()
        if cnt < 10:
            continue
        v = float(np.sum(x * x) / cnt)
        if v <= 0:
            continue
        acc = 0.0
        for lag in range(1, min(max_lag, L - 1)):
            mm = m[:, :-lag, c] & m[:, lag:, c]
            nm = mm.sum()
            if nm < 10:
                break
            rho = float(np.sum(x[:, :-lag] * x[:, lag:]) / nm / v)
            if rho <= 0.0:
                break
            acc += rho
        out[c] = 1.0 + 2.0 * acc
    return out


REWEIGHT_ITERS = 3
"""Accepted output-error steps after which the per-channel noise and autocorrelation factors are re-estimated."""


@dataclass
class OutputErrorFit:
    """Result of :func:`output_error_refine`.

    ``theta`` (5,) groups; ``cov`` (5, 5) their covariance (``parts``: the standard deviations of its pieces:
    "gauss_newton" with the residual variance and autocorrelation of each channel, "hac" the block-score
    (sandwich) check, "input" the command-quantisation term, and the factor applied); ``states`` (N, 12) the
    segment simulations on the data grid; ``sigma`` (k,) the per-channel noise used (re-estimated from the
    residuals, never below the flight's own figure), ``tau`` (k,) their autocorrelation factors; ``step`` the
    last Gauss-Newton step on the groups (5,) and ``step_over_std`` its size in standard deviations;
    ``gap_rms`` the state jumps between consecutive segments in units of their expected size (None with one
    segment); ``residual_rms`` (k,) the RMS residual of each channel at the solution; ``converged``/``message``;
    ``history`` rows ``[iteration, cost, lambda, max step/std]``.
    """

    theta: np.ndarray
    cov: np.ndarray
    parts: dict[str, Any]
    states: np.ndarray
    sigma: np.ndarray
    tau: np.ndarray
    step: np.ndarray
    step_over_std: float
    gap_rms: float | None
    residual_rms: np.ndarray
    converged: bool
    message: str
    iterations: int
    history: list[list[float]]
    n_segments: int
    quantum: float


def output_error_refine(model: QuadModel, Y: np.ndarray, ch: Sequence[int], U: np.ndarray, dt: float,
                        theta0: np.ndarray, S0: np.ndarray, *, segment: float, sigma: np.ndarray,
                        sigma_min: np.ndarray, free: np.ndarray | None = None,
                        bounds: tuple[np.ndarray, np.ndarray] | None = None, iters: int = 12,
                        substeps: int = 1, hold_theta: bool = False, block: float = 0.5,
                        quantum: float = 0.0, tol: float = 0.01) -> OutputErrorFit:
    """The output-error (maximum-likelihood, exact-dynamics) problem that the PINN approximates as gamma -> hard,
    solved by Levenberg-Marquardt Gauss-Newton from the PINN's trajectory and groups.

    The record is cut into segments of about ``segment`` seconds; each segment's initial state (12 values) is free
    and the segment is simulated with the held-command RK4 of the model; the measured channels ``ch`` of ``Y`` (N,
    k; NaN = missing) are fitted with weights ``1 / (sigma_c^2 tau_c)``. After every accepted step each channel's
    sigma is re-estimated from the residuals (never below ``sigma_min``) and its autocorrelation factor tau from
    their autocorrelation, so that a smooth (filtered) channel whose stated noise is tiny cannot dominate beyond
    what the model actually achieves on it. The sensitivities to the initial states and the groups are chained from
    exact one-step Jacobians (:func:`quadflow.sensitivity.step_jacobians`); the initial states are eliminated by the
    Schur complement. ``free`` (5,) bool: groups estimated (others held, e.g. fixed by anchors); ``bounds``: (lo,
    hi) of the groups (steps are clipped to them); ``hold_theta``: only the initial states are fitted and the step
    on the groups is reported but not taken (the PINN's own estimate assessed). ``block`` [s]: block length of the
    sandwich check; ``quantum``: command quantisation step (its white rounding error, variance q^2/12, propagated to
    the groups).

    Converged when the Gauss-Newton step on the groups is below ``tol`` standard deviations.
    """
    Y = np.asarray(Y, dtype=float)
    U = np.asarray(U, dtype=float)
    ch = list(ch)
    n, k = Y.shape
    free = np.ones(5, dtype=bool) if free is None else np.asarray(free, dtype=bool)
    fi = np.flatnonzero(free)
    nf = fi.size
    L0 = max(2, int(round(segment / dt)))
    ns = max(1, int(round((n - 1) / L0)))
    edges = np.linspace(0, n - 1, ns + 1).round().astype(int)
    starts = edges[:-1]
    lens = np.diff(edges) + 1
    L = int(lens.max())
    jj = np.arange(L)[None, :]
    idx = np.minimum(starts[:, None] + jj, n - 1)  # (ns, L)
    own = jj < lens[:, None]
    last = np.arange(ns) < ns - 1
    own[last, lens[last] - 1] = False  # a boundary sample belongs to the later segment
    fin = np.isfinite(Y)
    Yz = np.where(fin, Y, 0.0)
    M = own[:, :, None] & fin[idx]  # (ns, L, k)
    Useg = U[idx]  # (ns, L, 4)
    sig = np.maximum(np.asarray(sigma, dtype=float), np.asarray(sigma_min, dtype=float))
    sig_min = np.asarray(sigma_min, dtype=float)
    tau = np.ones(k)
    th = np.asarray(theta0, dtype=float).copy()
    X0 = np.asarray(S0, dtype=float)[starts].copy()
    lo, hi = (np.full(5, 0.0), np.full(5, np.inf)) if bounds is None else bounds
    n_obs = max(int(M.sum()), 1)
    n_par = 12 * ns + nf
    dof_fac = n_obs / max(n_obs - n_par, 1)

    def simulate(x0: np.ndarray, theta: np.ndarray) -> np.ndarray:
        Ss = np.empty((ns, L, 12))
        Ss[:, 0] = x0
        st = x0
        with np.errstate(all="ignore"):
            for j in range(1, L):
                st = model.rk4_step(st, Useg[:, j - 1], theta, dt, substeps)
                Ss[:, j] = st
        return Ss

    def residual(Ss: np.ndarray) -> np.ndarray:
        with np.errstate(all="ignore"):
            return np.where(M, Yz[idx] - Ss[:, :, ch], 0.0)

    def cost(e: np.ndarray, w: np.ndarray) -> float:
        with np.errstate(all="ignore"):  # a diverging trial simulation is rejected, not an error
            c = float(np.sum(w * e * e))
        return c if math.isfinite(c) else math.inf

    def linearise(Ss: np.ndarray, theta: np.ndarray, w: np.ndarray, e: np.ndarray, want_u: bool = False
                  ) -> dict[str, Any]:
        jac = step_jacobians(model, Ss.reshape(-1, 12), Useg.reshape(-1, 4), theta, dt, substeps, inputs=want_u)
        A = jac[0].reshape(ns, L, 12, 12)
        G = jac[1].reshape(ns, L, 12, 5)
        X = np.zeros((ns, 12, 17))
        X[:, :, :12] = np.eye(12)
        H = np.zeros((ns, 17, 17))
        b = np.zeros((ns, 17))
        XO = np.empty((ns, L, k, 17))
        for j in range(L):
            Xo = X[:, ch, :] * M[:, j, :, None]
            XO[:, j] = Xo
            H += np.einsum("skp,k,skq->spq", Xo, w, Xo)
            b += np.einsum("skp,k,sk->sp", Xo, w, e[:, j])
            if j < L - 1:
                Xn = np.einsum("sab,sbp->sap", A[:, j], X)
                Xn[:, :, 12:] += G[:, j]
                X = Xn
        out = {"A": A, "H": H, "b": b, "XO": XO}
        if want_u:
            out["B"] = jac[2].reshape(ns, L, 12, 4)
        return out

    def solve(lin: dict[str, Any], lam: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
        H, b = lin["H"], lin["b"]
        F = np.zeros((nf, nf))
        g = np.zeros(nf)
        Ks = []
        sel = np.concatenate([np.arange(12), 12 + fi])
        for i in range(ns):
            Hi = H[i][np.ix_(sel, sel)]
            Hss = Hi[:12, :12]
            D = lam * np.diag(np.diag(Hss)) + 1e-12 * np.trace(Hss) * np.eye(12)
            K = np.linalg.solve(Hss + D, np.column_stack([Hi[:12, 12:], b[i, :12]]))
            Ks.append(K)
            if nf:
                F += Hi[12:, 12:] - Hi[12:, :12] @ K[:, :nf]
                g += b[i, 12 + fi] - Hi[12:, :12] @ K[:, nf]
        F = 0.5 * (F + F.T)
        dth = np.zeros(5)
        if nf:
            Fl = F + lam * np.diag(np.diag(F)) + 1e-14 * max(float(np.max(np.abs(np.diag(F)))), 1e-300) * np.eye(nf)
            dth[fi] = np.linalg.solve(Fl, g)
        dX = np.stack([Ks[i][:, nf] - Ks[i][:, :nf] @ dth[fi] for i in range(ns)])
        return dth, dX, F, Ks

    w = 1.0 / (sig**2 * tau)
    Ss = simulate(X0, th)
    e = residual(Ss)
    lam = 1e-3
    history: list[list[float]] = []
    converged, msg = False, ""
    it = 0
    ratio = math.inf
    for it in range(iters + 1):
        c0 = cost(e, w)
        if not math.isfinite(c0):
            msg = "the segment simulations diverged (non-finite residuals)"
            break
        lin = linearise(Ss, th, w, e)
        dth0, _, F, _ = solve(lin, 0.0)
        try:
            std = np.sqrt(np.maximum(np.diag(np.linalg.inv(F)), 1e-300)) if nf else np.ones(0)
        except np.linalg.LinAlgError:
            msg = "the output-error information matrix is singular"
            break
        ratio = float(np.max(np.abs(dth0[fi]) / std)) if nf else 0.0
        history.append([it, c0, lam, ratio])
        if (ratio < tol or hold_theta) and it >= 1:
            converged = True
            msg = (f"output-error Gauss-Newton converged in {it} iteration(s) (last step {ratio:.2g} std)"
                   if not hold_theta else "initial states fitted with the groups held")
            break
        if it == iters:
            msg = (f"output-error Gauss-Newton did not converge in {iters} iterations (last step on the groups "
                   f"{ratio:.2g} std)")
            break
        accepted = False
        for _ in range(12):
            dthl, dX, _, _ = solve(lin, lam)
            if hold_theta:
                dthl = np.zeros(5)
                dX = np.stack([np.linalg.solve(lin["H"][i, :12, :12] * (1 + lam) + 1e-12 * np.eye(12),
                                               lin["b"][i, :12]) for i in range(ns)])
            th_n = np.clip(th + dthl, lo, hi)
            th_n = np.where(th_n > 0, th_n, 0.5 * th)
            Sn = simulate(X0 + dX, th_n)
            en = residual(Sn)
            if cost(en, w) <= c0:
                accepted = True
                lam = max(lam / 10.0, 1e-9)
                th, X0, Ss, e = th_n, X0 + dX, Sn, en
                break
            lam *= 10.0
        if not accepted:
            converged = ratio < 10 * tol
            msg = ("output-error Gauss-Newton: no further decrease (step " f"{ratio:.2g} std)")
            break
        # re-estimate each channel's noise from its residuals (never below sigma_min) and their autocorrelation;
        # the weights are then frozen (after REWEIGHT_ITERS steps) so that the last iterations converge
        if it < REWEIGHT_ITERS:
            cnt = np.maximum(M.sum(axis=(0, 1)), 1)
            rms = np.sqrt(np.sum(e * e, axis=(0, 1)) / cnt * dof_fac)
            sig = np.maximum(rms, sig_min)
            tau = _autocorr_factor(e, M, max_lag=min(L - 1, int(round(2.0 / dt))))
            w = 1.0 / (sig**2 * tau)
    # covariance at the final linearisation point (weights of that point)
    w = 1.0 / (sig**2 * tau)
    lin = linearise(Ss, th, w, e, want_u=quantum > 0)
    dth_f, _, F, Ks = solve(lin, 0.0)
    cov = np.zeros((5, 5))
    parts: dict[str, Any] = {}
    if nf:
        Finv = np.linalg.inv(F)
        # block-score (sandwich) check: scores of the groups with the initial states eliminated, summed over
        # blocks of `block` seconds inside each segment
        B = max(1, int(round(block / dt)))
        XO = lin["XO"]
        scores = np.zeros((ns, L, nf))
        Jt_all = np.zeros((ns, L, k, nf))
        for i in range(ns):
            Jt = XO[i][:, :, 12 + fi] - XO[i][:, :, :12] @ Ks[i][:, :nf]
            Jt_all[i] = Jt
            scores[i] = np.einsum("jkp,k,jk->jp", Jt, w, e[i])
        nb = int(math.ceil(L / B))
        pad = nb * B - L
        sc = np.concatenate([scores, np.zeros((ns, pad, nf))], axis=1).reshape(ns, nb, B, nf).sum(axis=2)
        sc = sc.reshape(-1, nf)
        cov_hac = Finv @ (sc.T @ sc) @ Finv
        gn_var = np.diag(Finv)
        fac = np.sqrt(np.maximum(1.0, np.diag(cov_hac) / np.maximum(gn_var, 1e-300)))
        C = Finv * np.outer(fac, fac)
        cov_u = np.zeros((nf, nf))
        if quantum > 0:
            Bu = lin["B"]
            A = lin["A"]
            umask = (Useg > 0.0) & (Useg < 1.0)  # a saturated command is exact
            lamv = np.zeros((ns, 12, nf))
            Mu = np.zeros((nf, nf))
            for j in range(L - 1, -1, -1):
                if j < L - 1:
                    Gu = np.einsum("sap,sau->spu", lamv, Bu[:, j]) * umask[:, j, None, :]
                    Mu += np.einsum("spu,squ->pq", Gu, Gu)
                    lamv = np.einsum("sba,sbp->sap", A[:, j], lamv)
                lamv[:, ch, :] += w[None, :, None] * Jt_all[:, j]
            cov_u = Finv @ Mu @ Finv * (quantum**2 / 12.0)
        cov[np.ix_(fi, fi)] = C + cov_u
        parts = {"gauss_newton": _embed(np.sqrt(gn_var), fi), "hac": _embed(np.sqrt(np.diag(cov_hac)), fi),
                 "input": _embed(np.sqrt(np.diag(cov_u)), fi), "hac_factor": _embed(fac, fi, fill=1.0)}
        std_f = np.sqrt(np.maximum(np.diag(cov)[fi], 1e-300))
        ratio = float(np.max(np.abs(dth_f[fi]) / std_f))
    # junction gaps against their expected size: the noise of the channel plus the spread the command rounding
    # error accumulates over a segment
    gap_rms = None
    if ns > 1:
        P_e = np.zeros((ns, 12, 12))
        if quantum > 0 and "B" in lin:
            A, Bu = lin["A"], lin["B"]
            P = np.zeros((ns, 12, 12))
            for j in range(L - 1):
                Bj = Bu[:, j] * ((Useg[:, j] > 0.0) & (Useg[:, j] < 1.0))[:, None, :]
                P = np.einsum("sab,sbc,sdc->sad", A[:, j], P, A[:, j]) + (quantum**2 / 12.0) * np.einsum(
                    "sau,sbu->sab", Bj, Bj)
                done = lens - 1 == j + 1
                P_e[done] = P[done]
        gaps = []
        for i in range(ns - 1):
            end = Ss[i, lens[i] - 1, ch]
            nxt = X0[i + 1, ch]
            var = sig**2 + np.diag(P_e[i])[ch]
            gaps.append((end - nxt) / np.sqrt(var))
        gap_rms = float(np.sqrt(np.mean(np.square(gaps))))
    # states on the grid
    Sg = np.empty((n, 12))
    for i in range(ns):
        sel = own[i].copy()
        if i == ns - 1:
            sel[: lens[i]] = True
        Sg[idx[i][sel]] = Ss[i][sel]
    cnt = np.maximum(M.sum(axis=(0, 1)), 1)
    rms_final = np.sqrt(np.sum(e * e, axis=(0, 1)) / cnt * dof_fac)
    return OutputErrorFit(theta=th, cov=cov, parts=parts, states=Sg, sigma=sig, tau=tau, step=dth_f,
                          step_over_std=ratio, gap_rms=gap_rms, residual_rms=rms_final, converged=converged,
                          message=msg, iterations=it,
                          history=history, n_segments=ns, quantum=quantum)



def _embed(v: np.ndarray, fi: np.ndarray, fill: float = 0.0) -> list[float]:
    out = np.full(5, fill)
    out[fi] = v
    return out.tolist()



def output_error_covariance(model: QuadModel, S: np.ndarray, U: np.ndarray, ch: Sequence[int],
                            sigma: np.ndarray, theta: np.ndarray, dt: float, segment: int,
                            substeps: int = 1,
                            jacobians: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Gauss-Newton covariance (5, 5) of the groups for the output-error problem linearised along a given
    trajectory, noise white and known (the former ``theta_cov``; kept for comparison -- :func:`fit` now uses
    :func:`output_error_refine`, which also accounts for the residuals' level, autocorrelation and command rounding).

    ``S`` (N, 12) reconstructed states, ``U`` (N, 4) commands, ``ch`` the state indices of the measured channels,
    ``sigma`` (k,) their noise standard deviation, ``theta`` (5,) the groups, ``segment`` samples per segment.
    The output sensitivities of each segment to its initial state and the groups are chained from the exact
    one-step Jacobians along the reconstructed trajectory; each segment's initial state is a nuisance parameter
    eliminated by the Schur complement. ``jacobians``: precomputed
    :func:`quadflow.sensitivity.step_jacobians` output.
    """
    n = S.shape[0]
    segment = max(2, min(segment, n - 1))
    ns = (n - 1) // segment
    if ns < 1:
        raise IdentificationError("flight too short for the covariance computation")
    Phi, Gam = jacobians if jacobians is not None else step_jacobians(model, S, U, theta, dt, substeps)
    chs = list(ch)
    w = 1.0 / np.asarray(sigma, dtype=float) ** 2
    starts = np.arange(ns) * segment
    X = np.zeros((ns, 12, 17))
    X[:, :, :12] = np.eye(12)
    A = np.zeros((ns, 17, 17))
    for j in range(segment):
        Xo = X[:, chs, :]  # (ns, k, 17)
        A += np.einsum("skp,k,skq->spq", Xo, w, Xo)
        if j < segment - 1:
            k = starts + j
            Xn = np.einsum("sab,sbp->sap", Phi[k], X)
            Xn[:, :, 12:] += Gam[k]
            X = Xn
    Att, Ats, Ass = A[:, 12:, 12:], A[:, 12:, :12], A[:, :12, :12]
    F = np.zeros((5, 5))
    for i in range(ns):
        reg = 1e-12 * np.trace(Ass[i]) * np.eye(12)
        F += Att[i] - Ats[i] @ np.linalg.solve(Ass[i] + reg, Ats[i].T)
    # groups the data do not excite have (numerically) zero information: a tiny ridge turns them into huge
    # variances, which make_result reports as "not determined", instead of a singular-matrix failure
    F = 0.5 * (F + F.T)
    ridge = 1e-12 * max(float(np.max(np.abs(np.diag(F)))), 1e-300)
    return np.linalg.inv(F + ridge * np.eye(5))

