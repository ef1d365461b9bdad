"""The integrated equations of least squares (one job: kernels and regressors, from the model itself).

:func:`_kernel`: the discrete modulating-function kernel and its exact companions; :func:`_regressors`: the
regressors of the affine-in-parameters model, by evaluating :meth:`quadflow.model.QuadModel.f` at chosen
parameter vectors; :func:`_eiv_thrust`: the errors-in-variables variance of b/m from the angle noise in the
thrust direction (its derivative is the model's exact Jacobian, :func:`quadflow.sensitivity.model_jacobians`).
"""

from __future__ import annotations

import numpy as np

from ... import sensitivity
from ...model import QuadModel
from .config import _Q


def _kernel(J: int, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discrete kernel on 2J+1 samples, ``G_j = (1 - (j/J)^2)^4`` (zero at both ends), and its exact companions.

    Summation by parts gives *exact* discrete identities for the piecewise-linear interpolant ``g`` of G:
    ``sum_j G_j (y_{j+1} - 2 y_j + y_{j-1}) = dt int g y''`` and, for a quantity held over each interval, the
    interval integral of ``g`` is ``dt (G_i + G_{i+1}) / 2``. Returns ``(c2, c1, w)``:

    - ``c2`` (2J+1,): ``(Delta^2 G)_j / dt``, so ``sum c2_j y_{k+j} = int g(tau) y''(t_k + tau) dtau`` exactly;
    - ``c1`` (2J,): ``G_{i+1} - G_i`` per interval, so ``-sum_i c1_i ybar_i = int g y'`` (``ybar`` interval mean);
    - ``w`` (2J,): ``dt (G_i + G_{i+1}) / 2``, so ``sum_i w_i phi_i = int g phi`` for ``phi`` held per interval.

    Constants and linear trends are annihilated exactly by ``c2`` (``sum c2 = 0``, ``sum j c2_j = 0``).
    """
    s = np.arange(-J, J + 1) / J
    G = (1.0 - s * s) ** _Q
    Gp = np.concatenate([[0.0], G, [0.0]])
    c2 = (Gp[2:] - 2.0 * Gp[1:-1] + Gp[:-2]) / dt
    c1 = G[1:] - G[:-1]
    w = dt * 0.5 * (G[1:] + G[:-1])
    return c2, c1, w


def _regressors(model: QuadModel, S: np.ndarray, U: np.ndarray) -> dict[str, np.ndarray]:
    """Regressors (N, ...) obtained by evaluating ``model.f`` at chosen parameter vectors.

    ``f`` is affine in b/m (translation) and in the torque groups (rotation); the coupling part at fixed w is
    ``(c1 w2 w3, c2 w1 w3, c3 w1 w2)``. Returns ``thrust`` (N, 3): d v/dt + g e3 per unit b/m; ``torque`` (N, 3):
    dw_i/dt per unit G_i; ``coupling`` (N, 3): dw_i/dt per unit c_i (torques off).
    """
    n = S.shape[0]
    z = np.zeros(n)
    one = np.ones(n)

    def th(bm, gx, gy, gz, rz):
        return np.stack(np.broadcast_arrays(bm, gx, gy, gz, rz), axis=-1)

    f_thr = model.f(0.0, S, U, th(one, one, one, one, 2.0))
    f_nothr = model.f(0.0, S, U, th(z, one, one, one, 2.0))
    thrust = f_thr[:, 3:6] - f_nothr[:, 3:6]
    S0 = S.copy()
    S0[:, 9:12] = 0.0  # w = 0: no coupling, pure torque
    tq1 = model.f(0.0, S0, U, th(one, one, one, one, 2.0))[:, 9:12]
    # coupling with zero commands: u = 0 gives no torque at all
    U0 = np.zeros_like(U)
    a = model.f(0.0, S, U0, th(one, one, one, one, 2.0))[:, 9:12]  # c = (-1, 1, 0): (-w2w3, w1w3, 0)
    b = model.f(0.0, S, U0, th(one, 2.0, one, one, 2.0))[:, 9:12]  # Jy/Jx = 2: c = (0, 1/2, -1/2)
    coupling = np.column_stack([-a[:, 0], a[:, 1], -2.0 * b[:, 2]])
    return {"thrust": thrust, "torque": tq1, "coupling": coupling}


def _eiv_thrust(model: QuadModel, S_mid: np.ndarray, U: np.ndarray, Xw: list[np.ndarray], w: np.ndarray,
                bm: float, sig_ang: np.ndarray, sg_len: int, polyorder: int) -> float:
    """Variance of ``sum_a Xw_a' dX_a * bm`` caused by white angle noise ``sig_ang`` (3,) [rad] passed through the
    Savitzky-Golay smoothing, the midpoint average and the kernel into the thrust regressor ``X_a``: with ``Xw_a``
    the influence of axis a's equations on b/m (``weight_a`` times row 0 of ``A^-1 X'``, weighted rows), this is
    the errors-in-variables variance of the b/m estimate (for the one-column design ``Xw_a = weight_a^2 X_a / A``).

    First-order propagation: ``dX_a = K_w (U d(R e3)_a/d alpha_j . S eps_j)``, so the score is linear in each
    ``eps_j`` with gradient ``S' M' q_j``, ``q_j = sum_a (K_w' Xw_a) * d thrust_a / d alpha_j``. The derivatives
    of the regressor are the model's exact Jacobian: the thrust regressor is ``dv'/d(b/m)``, so its angle
    derivative is ``A[3 + a, 6 + j] = dv_a'/d alpha_j`` at ``b/m = 1`` (:func:`quadflow.sensitivity.model_jacobians`).
    """
    if not np.any(sig_ang > 0):
        return 0.0
    from scipy.signal import savgol_coeffs

    coef = savgol_coeffs(sg_len, polyorder)
    z = [np.convolve(x, w, mode="full") for x in Xw]  # K_w' Xw_a, length N-1
    tot = 0.0
    A, _ = sensitivity.model_jacobians(model, S_mid, U, np.array([1.0, 1.0, 1.0, 1.0, 2.0]))
    for j in range(3):
        if sig_ang[j] <= 0:
            continue
        D = A[:, 3:6, 6 + j]  # d thrust_a / d alpha_j (N-1, 3)
        q = sum(z[a] * D[:, a] for a in range(3))
        pvec = 0.5 * (np.concatenate([[0.0], q]) + np.concatenate([q, [0.0]]))  # midpoint average, transposed
        g = np.convolve(pvec, coef[::-1], mode="same")  # smoothing, transposed (interior rows)
        tot += float(sig_ang[j] ** 2 * (g @ g))
    return tot * bm * bm

