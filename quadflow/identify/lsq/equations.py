"""The integrated equations of least squares (one job: kernels and regressors, from the model itself).

:func:`_kernel`: the discrete modulating-function kernel and its exact companions; :func:`_regressors`: the
regressors of the affine-in-parameters model, by evaluating :meth:`quadflow.model.QuadModel.f` at chosen
parameter vectors; :func:`_eiv_thrust`: the errors-in-variables variance of b/m from the angle noise in the
thrust direction (its derivative is the model's exact Jacobian, :func:`quadflow.sensitivity.model_jacobians`);
:func:`_midpoints` and :func:`_kernel_integral`: the interval quadrature of the state-dependent factors (Simpson on
each sample interval, midpoints from cubic Hermite interpolation of the smoothed series); :func:`command_resolution`,
:func:`command_directions` and :func:`eiv_commands`: the errors-in-variables covariance of the commands' rounding
(whole PWM microseconds in a log).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ... import sensitivity
from ...model import QuadModel
from ...numerics import noise_estimates, smoothed_outputs, states_from_outputs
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



def _midpoints(t: np.ndarray, Y: np.ndarray, window_s: float, polyorder: int, model: QuadModel) -> np.ndarray:
    """States (N-1, 12) at the interval midpoints ``t_k + dt/2`` from the six outputs ``Y`` (N, 6) (x y z phi theta
    psi), smoothed exactly as :func:`quadflow.numerics.smooth_states` does (Savitzky-Golay over ``window_s``).

    Each interval is the cubic Hermite interpolant of the smoothed values and their smoothed derivatives at its
    two ends: ``y_m = (y0 + y1)/2 + dt (y0' - y1')/8``, ``y_m' = 3 (y1 - y0)/(2 dt) - (y0' + y1')/4`` (exact for
    cubics). The plain average of the end states is off by ``dt^2 y''/8``, which biases the interval integrals of
    the thrust direction by O(dt^2) -- relative 2e-5 on b/m for the paper mission, 30 sigma on exact data.
    Velocities are ``y_m'`` of the positions, body rates ``M(alpha_m)^-1 alpha_m'``.
    """
    ys, yd, dt = smoothed_outputs(t, Y, window_s, polyorder)
    y0, y1, d0, d1 = ys[:-1], ys[1:], yd[:-1], yd[1:]
    ym = 0.5 * (y0 + y1) + 0.125 * dt * (d0 - d1)
    dm = 1.5 * (y1 - y0) / dt - 0.25 * (d0 + d1)
    return states_from_outputs(ym, dm, model.small_angle)


def _interval_weights(f0: np.ndarray, fm: np.ndarray, f1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Simpson weights of one interval's factor for the two kernel nodes that bound it: with ``g`` linear from
    ``G_i`` to ``G_{i+1}`` and ``f`` taking ``f0, fm, f1`` at the start, middle and end,
    ``int g f = dt (G_i a + G_{i+1} b)`` with ``a = f0/6 + fm/3``, ``b = fm/3 + f1/6`` (exact for f quadratic)."""
    return f0 / 6.0 + fm / 3.0, fm / 3.0 + f1 / 6.0


def _kernel_integral(f0: np.ndarray, fm: np.ndarray, f1: np.ndarray, J: int, dt: float) -> np.ndarray:
    """``int g(tau) f(t_k + tau) dtau`` over every kernel window (rows N - 2J, and the columns of ``f``) for a
    factor ``f`` given per sample interval at its start ``f0``, midpoint ``fm`` and end ``f1`` (N-1, ...): Simpson on
    each interval (:func:`_interval_weights`), so the O(dt^2) error of a midpoint or trapezoid rule is gone.
    A factor constant over each interval (a held command) gives exactly ``sum_i w_i f_i`` of :func:`_kernel`."""
    s = np.arange(-J, J + 1) / J
    G = (1.0 - s * s) ** _Q
    a, b = _interval_weights(f0, fm, f1)
    if a.ndim == 1:
        return dt * (np.correlate(a, G[:-1], mode="valid") + np.correlate(b, G[1:], mode="valid"))
    return np.column_stack([dt * (np.correlate(a[:, j], G[:-1], mode="valid")
                                  + np.correlate(b[:, j], G[1:], mode="valid")) for j in range(a.shape[1])])


_INTEGER_OUTPUTS = ("ardupilot", "px4_pwm", "px4_uavcan")
"""Thrust-curve kinds whose raw motor outputs are whole numbers (PWM microseconds, ESC counts)."""


def command_resolution(U: np.ndarray, thrust_curve: Mapping[str, Any]) -> tuple[np.ndarray, str]:
    """Standard deviation (N, m) of the rounding error of each command sample, and how it was obtained.

    A log holds the motor outputs, not the commands: whole PWM microseconds (ArduPilot ``SERVO_OUTPUT_RAW`` /
    ``RCOU``, PX4 ``actuator_outputs``) or ESC counts, from which the reader computes ``u``. The rounding of the
    raw output to 1 is uniform, ``sigma = |du/d raw| / sqrt(12)``, with the derivative of the reader's own curve
    (``meta.thrust_curve``: ``u = sqrt((1-e) a + e a^2)``, ``a = ((raw - out_min)/(out_max - out_min) - spin_min) /
    (spin_max - spin_min)``; ``u = a`` for ``u_mode == "pwm"``). Independently, commands that lie on a grid (the
    changes are multiples of one step, :func:`quadflow.numerics.noise_estimates`) have at least ``step / sqrt(12)``;
    otherwise their float resolution. Each sample gets the larger. Saturated samples (u at 0 or 1) are clipped
    by the reader, not rounded: 0.
    """
    U = np.asarray(U, dtype=np.float64)
    est = noise_estimates(U)
    sig = np.broadcast_to(np.array([e.floor for e in est]), U.shape).copy()
    how = [f"grid {e.step:.3g}" if e.step > 0 else "float resolution" for e in est]
    what = "commands: " + ", ".join(sorted(set(how)))
    tc = thrust_curve or {}
    if tc.get("kind") in _INTEGER_OUTPUTS:
        span = float(tc.get("out_max", 0.0)) - float(tc.get("out_min", 0.0))
        spin = float(tc.get("spin_max", 1.0)) - float(tc.get("spin_min", 0.0)) if tc.get("kind") == "ardupilot" else 1.0
        if span > 0 and spin > 0:
            da = 1.0 / (span * spin)  # throttle per unit raw output
            if tc.get("u_mode") == "pwm":
                du = np.full(U.shape, da)
            else:  # u = sqrt(T(a)): du = T'(a) da / (2 u), a from T = u^2
                e = float(tc.get("expo", 0.0))
                T = U * U
                a = T if abs(e) < 1e-12 else ((e - 1.0) + np.sqrt((1.0 - e) ** 2 + 4.0 * e * T)) / (2.0 * e)
                with np.errstate(divide="ignore", invalid="ignore"):
                    du = np.where(U > 0, ((1.0 - e) + 2.0 * e * a) * da / (2.0 * U), 0.0)
            sig = np.maximum(sig, np.abs(du) / np.sqrt(12.0))
            what += f"; {tc.get('kind')} outputs in whole units over {span:g} (thrust curve: |du/d raw| / sqrt(12))"
    sig[(U <= 0.0) | (U >= 1.0)] = 0.0
    return sig, what


def command_directions(model: QuadModel, S: np.ndarray, U: np.ndarray) -> dict[str, np.ndarray]:
    """Derivatives of the thrust and torque regressors with respect to each command, ``(m, N, 3)`` each, at states
    ``S`` (N, 12) and commands ``U`` (N, m): the regressors are linear in the ``u_i^2`` (``F_i = b u_i^2``), so
    ``d reg / d u_i = 2 u_i reg(e_i)`` with ``reg(e_i)`` the model's regressor for rotor i alone at full command
    (:func:`_regressors`, no second copy of the equations)."""
    m = U.shape[1]
    thr, tq = [], []
    for i in range(m):
        E = np.zeros_like(U)
        E[:, i] = 1.0
        r = _regressors(model, S, E)
        thr.append(2.0 * U[:, i:i + 1] * r["thrust"])
        tq.append(2.0 * U[:, i:i + 1] * r["torque"])
    return {"thrust": np.array(thr), "torque": np.array(tq)}


def eiv_commands(P: list[np.ndarray], D: list[np.ndarray], w: np.ndarray, sig_u: np.ndarray
                 ) -> tuple[np.ndarray, float]:
    """Covariance (p, p) of one block's estimate caused by independent errors of the commands, and the residual
    sum of squares they add in expectation.

    ``P[a]`` (rows, p): ``X_a A^-1`` of equation set ``a`` (weighted rows), so that ``d beta = A^-1 sum_a X_a' e_a``
    for an equation error ``e_a``; ``D[a]`` (N-1, m): the error of equation set a's (weighted) right side per unit
    error of command i over each interval, ``weight_a sum_c beta_c d phi_ac / d u_i``; ``w`` the interval weights
    of the kernel (:func:`_kernel`); ``sig_u`` (N-1, m) each command sample's error sigma
    (:func:`command_resolution`). A command error ``du_i(k)`` moves the regressors by ``K_w (D_i du_i)`` and the
    estimate by ``-A^-1 sum_a X_a' K_w (D_ai du_i)`` (first order): the covariance is
    ``sum_i sum_k sigma_ik^2 g_ik g_ik'`` with ``g_i = sum_a (K_w' P_a) * D_ai``. White errors (rounding of a
    changing output); errors held over several samples are the residual check's job.
    """
    p = P[0].shape[1]
    C = np.zeros((p, p))
    rss = 0.0
    Z = [np.column_stack([np.convolve(Pa[:, j], w, mode="full") for j in range(p)]) for Pa in P]
    w2 = w * w
    for i in range(sig_u.shape[1]):
        s2 = sig_u[:, i] ** 2
        if not np.any(s2 > 0):
            continue
        g = sum(Za * Da[:, i:i + 1] for Za, Da in zip(Z, D))
        C += (g * s2[:, None]).T @ g
        rss += float(sum(np.correlate(s2 * Da[:, i] ** 2, w2, mode="valid").sum() for Da in D))
    return 0.5 * (C + C.T), rss
