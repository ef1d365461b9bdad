"""Frame conventions shared by the log readers, the log writers and the FMU mapping (DESIGN.md §7).

The model uses a z-up world frame and a Front-Left-Up (FLU) body frame; autopilots log North-East-Down (NED)
world and Front-Right-Down (FRD) body frames. Both pairs differ by a rotation of pi about x,
``T = diag(1, -1, -1)`` (its own inverse, so every conversion here works in both directions):

- positions and velocities ``(x, y, z)_NED -> (x, -y, -z)`` (North-West-Up),
- body rates and body vectors ``(p, q, r)_FRD -> (p, -q, -r)`` (FLU),
- ZYX Euler angles ``(phi, theta, psi) -> (phi, -theta, -psi)``, because ``T R(phi, theta, psi) T =
  R(phi, -theta, -psi)`` for the ZYX rotation matrix ``R`` (body to world).

Pure numpy, no I/O.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .model import STATE_NAMES

T_FLIP = np.diag([1.0, -1.0, -1.0])
"""Rotation by pi about x: NED -> North-West-Up and FRD -> FLU (its own inverse), shape (3, 3)."""

NED_TO_ZUP_SIGN = np.array([1.0, -1.0, -1.0] * 4)
"""Sign per state (12,), :data:`quadflow.model.STATE_NAMES` order (x y z, vx vy vz, phi theta psi, w1 w2 w3):
``s_zup = NED_TO_ZUP_SIGN * s_ned`` and back. Every triple is ``(1, -1, -1)``, the diagonal of :data:`T_FLIP`."""

NED_TO_ZUP_SIGN_BY_NAME: dict[str, float] = dict(zip(STATE_NAMES, NED_TO_ZUP_SIGN.tolist()))
""":data:`NED_TO_ZUP_SIGN` keyed by state name."""

_SIGN3 = NED_TO_ZUP_SIGN[:3]


def vec_ned_to_zup(v: Any) -> np.ndarray:
    """World vectors (..., 3) NED -> North-West-Up, or body vectors FRD -> FLU: ``(a, -b, -c)`` (and back)."""
    return np.asarray(v, dtype=np.float64) * _SIGN3


def euler_ned_to_zup(e: Any) -> np.ndarray:
    """ZYX Euler angles (..., 3) [rad] of FRD-in-NED -> FLU-in-NWU: ``(phi, -theta, -psi)`` (and back)."""
    return np.asarray(e, dtype=np.float64) * _SIGN3


def rotation_zyx(phi: Any, theta: Any, psi: Any) -> np.ndarray:
    """ZYX (3-2-1) rotation matrix body -> world, ``Rz(psi) Ry(theta) Rx(phi)``, angles [rad].

    Scalars give shape (3, 3); arrays of one broadcast shape ``(...)`` give ``(..., 3, 3)``. The third column
    ``R[..., :, 2]`` is the body z axis in the world frame (the thrust direction of :class:`~quadflow.model.QuadModel`).
    """
    phi, theta, psi = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (phi, theta, psi)))
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(theta), np.sin(theta)
    cp, sp = np.cos(psi), np.sin(psi)
    rows = [
        [ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
        [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
        [-st, sf * ct, cf * ct],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


__all__ = ["NED_TO_ZUP_SIGN", "NED_TO_ZUP_SIGN_BY_NAME", "T_FLIP", "euler_ned_to_zup", "rotation_zyx",
           "vec_ned_to_zup"]
