"""The one dynamics definition of the quadrotor (paper Section 2, DESIGN.md §2).

State ``s = [x y z vx vy vz phi theta psi w1 w2 w3]`` (shape (..., 12)): position [m] and velocity [m/s] in the
world frame (z up, gravity along -z), ZYX Euler angles [rad], body rates [rad/s] in the body FLU frame.
Input ``u = [u1 u2 u3 u4]`` (shape (..., 4)): normalised motor commands in [0, 1] (or rotor speeds [rad/s]).
Parameters: the five identifiable groups ``theta`` (shape (..., 5), :data:`quadflow.params.GROUP_NAMES` order);
physical parameters enter through :func:`quadflow.params.groups_from_params`.

Equations::

    p'     = v
    v'     = R(alpha) e3 * (b/m) * sum(u_i^2) - g e3
    alpha' = M(alpha) w                      (M = I with small_angle=True)
    w'     = J^-1 (-w x J w + tau),  tau = (d b sum(yhat_i u_i^2), -d b sum(xhat_i u_i^2), k sum(s_i u_i^2))

The same lines run on numpy arrays and torch tensors (:func:`_ns` picks the namespace), batched over leading
dimensions: the EKF, the least-squares regressors, the PINN residual and the FMU reference all call
:meth:`QuadModel.f`. Its one-sample plain-code form (:func:`deriv_into`, :func:`jacobians_into`: ``math`` on
scalars, compilable by numba) shares the expressions (``_rhs``) and is what the compiled EKF runs; the exact
Jacobians of :meth:`QuadModel.jacobians` are :func:`jacobians_into`. Rotor gyroscopic torque (paper eq. 7-8)
is neglected: it needs rotor inertia and speeds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

from .errors import ConfigError
from .params import GROUP_NAMES, PLUS_PAPER, QuadParams, RotorLayout, groups_from_params

STATE_NAMES: tuple[str, ...] = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "w1", "w2", "w3")
STATE_UNITS: dict[str, str] = {
    "x": "m", "y": "m", "z": "m", "vx": "m/s", "vy": "m/s", "vz": "m/s",
    "phi": "rad", "theta": "rad", "psi": "rad", "w1": "rad/s", "w2": "rad/s", "w3": "rad/s",
}
INPUT_NAMES: tuple[str, ...] = ("u1", "u2", "u3", "u4")
OUTPUT_NAMES: tuple[str, ...] = ("x", "y", "z", "phi", "theta", "psi")
"""The paper's measured outputs."""
GRAVITY = 9.81
"""Gravitational acceleration [m/s^2] (the paper's value)."""

_NP = SimpleNamespace(sin=np.sin, cos=np.cos, tan=np.tan, stack=lambda xs: np.stack(np.broadcast_arrays(*xs), axis=-1))


def _ns(*arrays: Any) -> SimpleNamespace:
    """The array namespace of the inputs: numpy unless one of them is a torch tensor."""
    for a in arrays:
        if type(a).__module__.startswith("torch"):
            import torch

            return SimpleNamespace(sin=torch.sin, cos=torch.cos, tan=torch.tan,
                                   stack=lambda xs: torch.stack(torch.broadcast_tensors(*xs), dim=-1))
    return _NP


@dataclass(frozen=True)
class QuadModel:
    """The quadrotor equations of motion for one rotor layout.

    Parameters
    ----------
    layout
        Rotor positions and spin directions (the mixer as data).
    small_angle
        Use ``M(alpha) = I`` instead of the full Euler-rate matrix (the paper's approximation). Default False.
    gravity
        [m/s^2].
    """

    layout: RotorLayout = PLUS_PAPER
    small_angle: bool = False
    gravity: float = GRAVITY
    _mix: tuple[tuple[float, ...], ...] = field(init=False, repr=False, compare=False)
    _mix_array: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gravity) and self.gravity > 0):
            raise ConfigError(f"gravity must be finite and > 0, got {self.gravity!r}")
        mix = np.ascontiguousarray(self.layout.mixer_matrix(), dtype=float)
        mix.setflags(write=False)
        object.__setattr__(self, "_mix", tuple(tuple(r) for r in mix.tolist()))
        object.__setattr__(self, "_mix_array", mix)

    # ------------------------------------------------------------------ mixer
    def mix(self, u: Any) -> tuple[Any, Any, Any, Any]:
        """Normalised thrust and torques from commands ``u`` (..., 4).

        Returns ``(U, tx, ty, tz)`` each (...): ``U = sum u_i^2``, ``tx = sum yhat_i u_i^2``,
        ``ty = -sum xhat_i u_i^2``, ``tz = sum yaw_sign_i u_i^2``. Thrust is ``b U`` [N], torques are
        ``d b tx``, ``d b ty``, ``k tz`` [N m] in body FLU.
        """
        q = [u[..., i] * u[..., i] for i in range(4)]
        rows = []
        for r in self._mix:
            acc = 0.0
            for c, qi in zip(r, q):
                if c == 1.0:
                    acc = acc + qi
                elif c == -1.0:
                    acc = acc - qi
                elif c != 0.0:
                    acc = acc + c * qi
            rows.append(acc)
        return rows[0], rows[1], rows[2], rows[3]

    # ------------------------------------------------------------------ dynamics
    def f(self, t: Any, s: Any, u: Any, theta: Any) -> Any:
        """State derivative ``s'`` (..., 12) at time ``t`` [s] (unused: time-invariant), state ``s`` (..., 12),
        commands ``u`` (..., 4) and groups ``theta`` (..., 5). numpy or torch, broadcasting leading dims."""
        xp = _ns(s, u, theta)
        ph, th, ps = s[..., 6], s[..., 7], s[..., 8]
        trig = (xp.sin(ph), xp.cos(ph), xp.sin(th), xp.cos(th), xp.sin(ps), xp.cos(ps))
        return xp.stack(list(_rhs([s[..., i] for i in range(12)], [theta[..., i] for i in range(5)], trig,
                                  self.mix(u), self.small_angle, self.gravity)))

    def f_params(self, t: Any, s: Any, u: Any, params: QuadParams | Any) -> Any:
        """:meth:`f` with physical parameters: a :class:`QuadParams` or an array (..., 7) (numpy or torch)."""
        p = params.to_vector() if isinstance(params, QuadParams) else params
        return self.f(t, s, u, groups_from_params(p))

    def jacobians(self, s: np.ndarray, u: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact Jacobians of :meth:`f` for one sample (numpy).

        Returns ``(A, G)``: ``A = df/ds`` shape (12, 12) and ``G = df/dtheta`` shape (12, 5).
        """
        A = np.empty((12, 12))
        G = np.empty((12, 5))
        jacobians_into(A, G, np.asarray(s, dtype=float).tolist(), np.asarray(u, dtype=float).tolist(),
                       np.asarray(theta, dtype=float).tolist(), self._mix_array, self.small_angle)
        return A, G

    # ------------------------------------------------------------------ integration
    def rk4_step(self, s: Any, u: Any, theta: Any, dt: float, substeps: int = 1) -> Any:
        """Advance ``s`` (..., 12) by ``dt`` [s] with commands ``u`` held (zero-order hold), using ``substeps``
        classical RK4 steps of ``dt/substeps``. numpy or torch."""
        h = dt / substeps
        for _ in range(substeps):
            k1 = self.f(0.0, s, u, theta)
            k2 = self.f(0.0, s + 0.5 * h * k1, u, theta)
            k3 = self.f(0.0, s + 0.5 * h * k2, u, theta)
            k4 = self.f(0.0, s + h * k3, u, theta)
            s = s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return s

    def simulate(self, s0: np.ndarray, u: np.ndarray, dt: float, theta: np.ndarray, substeps: int = 1) -> np.ndarray:
        """Free-run simulation with zero-order-hold commands (numpy).

        ``s0`` (12,), ``u`` (N, 4) with ``u[k]`` held over ``[t_k, t_k + dt)``; returns states (N + 1, 12) at
        ``t_0 .. t_N``. Non-finite states (a diverging model) propagate as NaN/inf rather than raising.
        """
        if not (dt > 0 and math.isfinite(dt)):
            raise ConfigError(f"dt must be finite and > 0, got {dt!r}")
        if substeps < 1:
            raise ConfigError(f"substeps must be >= 1, got {substeps!r}")
        u = np.asarray(u, dtype=float)
        theta = np.asarray(theta, dtype=float)
        out = np.empty((u.shape[0] + 1, 12))
        out[0] = s = np.asarray(s0, dtype=float)
        with np.errstate(all="ignore"):
            for k in range(u.shape[0]):
                s = self.rk4_step(s, u[k], theta, dt, substeps)
                out[k + 1] = s
        return out

    # ------------------------------------------------------------------ derived figures
    def hover_command(self, theta: np.ndarray) -> float:
        """Equal command on all rotors that holds level hover: ``sqrt(g / (n b/m))``."""
        return math.sqrt(self.gravity / (self.layout.n_rotors * float(theta[0])))

    def thrust_to_weight(self, theta: np.ndarray) -> float:
        """Thrust at full command on all rotors over weight: ``n (b/m) / g``."""
        return self.layout.n_rotors * float(theta[0]) / self.gravity


# ------------------------------------------------------------------------------------------ one sample, plain code
# The functions below are the scalar form of the same equations: ONE sample, ``math`` on scalars, plain indexing,
# no objects, so that a compiler (numba, in quadflow.identify.ekf) can compile them unchanged. ``_rhs`` and
# ``_gyro_coefs`` also run on numpy arrays / torch tensors: QuadModel.f calls them, so the equations are written
# once. A compiler must compile the helpers too (:data:`KERNEL_HELPERS`).


def _sincos(s: Any) -> tuple[float, float, float, float, float, float]:
    """``(sin phi, cos phi, sin theta, cos theta, sin psi, cos psi)`` of ONE state ``s`` (12,) [rad]."""
    return math.sin(s[6]), math.cos(s[6]), math.sin(s[7]), math.cos(s[7]), math.sin(s[8]), math.cos(s[8])


def _mixed(u: Any, mix: np.ndarray) -> tuple[float, float, float, float]:
    """:meth:`QuadModel.mix` for ONE command ``u`` (4,) through ``mix`` (4, 4) float
    (:meth:`quadflow.params.RotorLayout.mixer_matrix`): ``(U, tx, ty, tz)``, same sums in the same order."""
    U = tx = ty = tz = 0.0
    for i in range(4):
        q = u[i] * u[i]
        U += mix[0, i] * q
        tx += mix[1, i] * q
        ty += mix[2, i] * q
        tz += mix[3, i] * q
    return U, tx, ty, tz


def _gyro_coefs(gx: Any, gy: Any, rz: Any) -> tuple[Any, Any, Any, Any]:
    """From the groups ``dbJx``, ``dbJy``, ``JzJx``: ``(Jy/Jx, (Jy - Jz)/Jx, (Jz - Jx)/Jy, (Jx - Jy)/Jz)``.
    Scalars or arrays."""
    jy_jx = gx / gy
    return jy_jx, jy_jx - rz, (rz - 1.0) / jy_jx, (1.0 - jy_jx) / rz


def _rhs(s: Any, theta: Any, trig: Any, mixed: Any, small_angle: bool, gravity: float) -> tuple[Any, ...]:
    """The 12 components of ``s'`` (module docstring's equations), for scalars or arrays alike.

    ``s``: the 12 state components (indexable), ``theta``: the 5 groups, ``trig``: :func:`_sincos` of the angles,
    ``mixed``: ``(U, tx, ty, tz)`` of :meth:`QuadModel.mix`; ``gravity`` [m/s^2].
    """
    bm, gx, gy, gz, rz = theta[0], theta[1], theta[2], theta[3], theta[4]
    w1, w2, w3 = s[9], s[10], s[11]
    sph, cph, sth, cth, sps, cps = trig
    U, tx, ty, tz = mixed
    a = bm * U
    ax = (cph * sth * cps + sph * sps) * a
    ay = (cph * sth * sps - sph * cps) * a
    az = cph * cth * a - gravity
    if small_angle:
        dph, dth, dps = w1, w2, w3
    else:
        tth = sth / cth
        q = sph * w2 + cph * w3
        dph = w1 + tth * q
        dth = cph * w2 - sph * w3
        dps = q / cth
    _, c1, c2, c3 = _gyro_coefs(gx, gy, rz)
    dw1 = c1 * w2 * w3 + gx * tx
    dw2 = c2 * w1 * w3 + gy * ty
    dw3 = c3 * w1 * w2 + gz * tz
    return s[3], s[4], s[5], ax, ay, az, dph, dth, dps, dw1, dw2, dw3


def deriv_into(out: np.ndarray, s: Any, u: Any, theta: Any, mix: np.ndarray, small_angle: bool,
               gravity: float) -> None:
    """State derivative of ONE sample into ``out`` (12,): :meth:`QuadModel.f` of ``s`` (12,), ``u`` (4,),
    ``theta`` (5,) for the layout whose :meth:`~quadflow.params.RotorLayout.mixer_matrix` is ``mix`` (4, 4),
    ``gravity`` [m/s^2]. Plain code: numba-compilable (with :data:`KERNEL_HELPERS`)."""
    r = _rhs(s, theta, _sincos(s), _mixed(u, mix), small_angle, gravity)
    for i in range(12):
        out[i] = r[i]


def jacobians_into(A: np.ndarray, G: np.ndarray, s: Any, u: Any, theta: Any, mix: np.ndarray,
                   small_angle: bool) -> None:
    """Exact Jacobians of :meth:`QuadModel.f` for ONE sample into ``A = df/ds`` (12, 12) and ``G = df/dtheta``
    (12, 5) (both overwritten): ``s`` (12,), ``u`` (4,), ``theta`` (5,), ``mix`` (4, 4) as in :func:`deriv_into`.
    Plain code: numba-compilable (with :data:`KERNEL_HELPERS`)."""
    bm, gx, gy, rz = theta[0], theta[1], theta[2], theta[4]  # theta[3] (gz) enters f linearly: only in G
    w1, w2, w3 = s[9], s[10], s[11]
    sph, cph, sth, cth, sps, cps = _sincos(s)
    U, tx, ty, tz = _mixed(u, mix)
    a = bm * U
    A[:, :] = 0.0
    G[:, :] = 0.0
    A[0, 3] = A[1, 4] = A[2, 5] = 1.0
    r0 = cph * sth * cps + sph * sps
    r1 = cph * sth * sps - sph * cps
    r2 = cph * cth
    A[3, 6] = (-sph * sth * cps + cph * sps) * a
    A[3, 7] = cph * cth * cps * a
    A[3, 8] = (-cph * sth * sps + sph * cps) * a
    A[4, 6] = (-sph * sth * sps - cph * cps) * a
    A[4, 7] = cph * cth * sps * a
    A[4, 8] = (cph * sth * cps + sph * sps) * a
    A[5, 6] = -sph * cth * a
    A[5, 7] = -cph * sth * a
    G[3, 0], G[4, 0], G[5, 0] = r0 * U, r1 * U, r2 * U
    if small_angle:
        A[6, 9] = A[7, 10] = A[8, 11] = 1.0
    else:
        tth = sth / cth
        q = sph * w2 + cph * w3
        dq = cph * w2 - sph * w3  # dq/dphi
        A[6, 6] = tth * dq
        A[6, 7] = q / cth**2
        A[6, 9] = 1.0
        A[6, 10] = sph * tth
        A[6, 11] = cph * tth
        A[7, 6] = -sph * w2 - cph * w3
        A[7, 10] = cph
        A[7, 11] = -sph
        A[8, 6] = dq / cth
        A[8, 7] = q * sth / cth**2
        A[8, 10] = sph / cth
        A[8, 11] = cph / cth
    jy_jx, c1, c2, c3 = _gyro_coefs(gx, gy, rz)
    A[9, 10], A[9, 11] = c1 * w3, c1 * w2
    A[10, 9], A[10, 11] = c2 * w3, c2 * w1
    A[11, 9], A[11, 10] = c3 * w2, c3 * w1
    # d c / d theta
    dc1 = (1.0 / gy, -gx / gy**2, -1.0)  # wrt gx, gy, rz
    dc2 = (-(rz - 1.0) * gy / gx**2, (rz - 1.0) / gx, gy / gx)
    dc3 = (-1.0 / (gy * rz), gx / (gy**2 * rz), -(1.0 - jy_jx) / rz**2)
    p23, p13, p12 = w2 * w3, w1 * w3, w1 * w2
    G[9, 1], G[9, 2], G[9, 4] = dc1[0] * p23 + tx, dc1[1] * p23, dc1[2] * p23
    G[10, 1], G[10, 2], G[10, 4] = dc2[0] * p13, dc2[1] * p13 + ty, dc2[2] * p13
    G[11, 1], G[11, 2], G[11, 4] = dc3[0] * p12, dc3[1] * p12, dc3[2] * p12
    G[11, 3] = tz


KERNEL_HELPERS = (_sincos, _mixed, _gyro_coefs, _rhs)
"""The plain functions :func:`deriv_into` and :func:`jacobians_into` call: a compiler compiling those two must be
able to compile these too (``numba.extending.register_jitable``)."""


def theta_from(params: QuadParams) -> np.ndarray:
    """The group vector (5,) of physical parameters (shortcut for ``params.groups()``)."""
    return params.groups()


__all__ = [
    "GRAVITY", "GROUP_NAMES", "INPUT_NAMES", "KERNEL_HELPERS", "OUTPUT_NAMES", "QuadModel", "STATE_NAMES",
    "STATE_UNITS", "deriv_into", "jacobians_into", "theta_from",
]
