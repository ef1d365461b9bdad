"""The conventions an FMU mapping converts between: input adapters, frames, Euler orders, state keys, units (SI
signatures and factors, the FMU's declared units) and the attitude conversions of the plant."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from ...errors import MappingError
from ...frames import (
    NED_TO_ZUP_SIGN_BY_NAME,  # NED/FRD -> z-up/FLU sign per state (DESIGN.md 7)
)
from ...model import INPUT_NAMES, STATE_UNITS
from ...params import PARAM_NAMES, PARAM_UNITS

LAYOUT_PARAM_NAMES: tuple[str, ...] = tuple(
    [f"xhat{i}" for i in range(1, 5)] + [f"yhat{i}" for i in range(1, 5)] + [f"yaw_sign{i}" for i in range(1, 5)]
)
"""Mapping keys of the rotor layout (meaning as in :class:`quadflow.params.RotorLayout`)."""

MAPPABLE_PARAMS: tuple[str, ...] = PARAM_NAMES + LAYOUT_PARAM_NAMES
"""Keys allowed in a mapping's ``parameters`` section."""

FRAMES: dict[str, str] = {
    "flu": "world z up (x, y, z as in the model), body Front-Left-Up: no conversion",
    "zup": "the same as flu: world z up, body Front-Left-Up",
    "enu": "world East-North-Up, body Front-Left-Up: a z-up frame, no conversion",
    "ned": "world North-East-Down, body Front-Right-Down: converted by a rotation of pi about x (DESIGN.md 7)",
}
"""Frame conventions a mapping may declare (``"frame"``)."""

INPUT_ADAPTERS: dict[str, str] = {
    "rotor_command": "per-rotor normalised commands u1..u4 (thrust b u^2), passed through (scale/offset only)",
    "rotor_speed": "per-rotor speeds u1..u4 [rad/s or rpm]: omega_i = u_i omega_max (thrust kF omega^2, so "
                   "b = kF omega_max^2, k = kM omega_max^2)",
    "rotor_thrust": "per-rotor thrusts u1..u4 [N]: F_i = b u_i^2 (b from the mapping's parameters)",
    "thrust_torque": "collective thrust [N] and body torques tau_x, tau_y, tau_z [N m] from quadflow's mixer and the "
                     "layout: T = b sum u^2, tau = (d b sum yhat u^2, -d b sum xhat u^2, k sum yaw_sign u^2)",
    "thrust_attitude": "collective thrust command with roll/pitch set-points phi, theta [rad] and a yaw angle (psi) "
                       "or yaw-rate (yaw_rate) set-point: the FMU closes its own attitude loop, quadflow's controller "
                       "only the position and yaw outer loops",
}
"""Input adapters a mapping may declare (``"inputs": {"kind": ...}``)."""

SETPOINT_INPUT_KINDS: frozenset[str] = frozenset({"thrust_attitude"})
"""Adapters whose inputs are set-points (the Flight records them with ``input_kind = "setpoint"``)."""

EULER_ORDERS: dict[str, str] = {
    "ZYX": "R = Rz(psi) Ry(theta) Rx(phi) (yaw-pitch-roll, the model's)",
    "XYZ": "R = Rx(phi) Ry(theta) Rz(psi) (intrinsic x-y'-z'')",
}
"""Euler-angle orders of FMU attitude outputs (rotation body -> world)."""

_ROTOR_KEYS = INPUT_NAMES
INPUT_KEYS: dict[str, tuple[str, ...]] = {
    "rotor_command": _ROTOR_KEYS, "rotor_speed": _ROTOR_KEYS, "rotor_thrust": _ROTOR_KEYS,
    "thrust_torque": ("thrust", "tau_x", "tau_y", "tau_z"),
    "thrust_attitude": ("thrust", "phi", "theta", "psi"),  # or "yaw_rate" in place of "psi"
}
INPUT_OPTIONS: dict[str, tuple[str, ...]] = {
    "rotor_command": (), "rotor_thrust": (), "thrust_torque": (),
    "rotor_speed": ("omega_max", "thrust_coefficient", "torque_coefficient"),
    "thrust_attitude": ("thrust_curve", "hover_thrust"),
}
INPUT_UNIT: dict[str, dict[str, str]] = {
    "rotor_command": dict.fromkeys(_ROTOR_KEYS, "1"), "rotor_speed": dict.fromkeys(_ROTOR_KEYS, "rad/s"),
    "rotor_thrust": dict.fromkeys(_ROTOR_KEYS, "N"),
    "thrust_torque": {"thrust": "N", "tau_x": "N*m", "tau_y": "N*m", "tau_z": "N*m"},
    "thrust_attitude": {"thrust": "1", "phi": "rad", "theta": "rad", "psi": "rad", "yaw_rate": "rad/s"},
}
# NED/FRD -> z-up/FLU sign of each input key (rotor-level inputs are frame free)
INPUT_NED_SIGN: dict[str, float] = {**dict.fromkeys(_ROTOR_KEYS, 1.0), "thrust": 1.0, "tau_x": 1.0, "tau_y": -1.0,
                                     "tau_z": -1.0, "phi": 1.0, "theta": -1.0, "psi": -1.0, "yaw_rate": -1.0}

POS_KEYS = ("x", "y", "z", "vx", "vy", "vz")
ATTITUDES: dict[str, tuple[str, ...]] = {"euler": ("phi", "theta", "psi"), "quaternion": ("qw", "qx", "qy", "qz")}
RATES: dict[str, tuple[str, ...]] = {"body": ("w1", "w2", "w3"), "euler": ("dphi", "dtheta", "dpsi")}
STATE_KEY_UNIT: dict[str, str] = {**STATE_UNITS, "qw": "1", "qx": "1", "qy": "1", "qz": "1", "dphi": "rad/s",
                                   "dtheta": "rad/s", "dpsi": "rad/s"}
# NED/FRD -> z-up/FLU sign of each state key: a rotation by pi about x (DESIGN.md 7). Euler angles of either order
# and Euler rates flip like (phi, -theta, -psi) because T Rx(a) T = Rx(a), T Ry(b) T = Ry(-b), T Rz(c) T = Rz(-c);
# the quaternion of T R T is (w, x, -y, -z).
STATE_NED_SIGN: dict[str, float] = {**NED_TO_ZUP_SIGN_BY_NAME, "qw": 1.0, "qx": 1.0, "qy": -1.0, "qz": -1.0,
                                     "dphi": 1.0, "dtheta": -1.0, "dpsi": -1.0}

# SI signature (kg, m, s, A, K, mol, cd, rad) and factor to the coherent SI unit of each unit name quadflow knows
# (a unit the FMU defines in its UnitDefinitions is taken from there instead)
_L, _V, _ACC = (0, 1, 0, 0, 0, 0, 0, 0), (0, 1, -1, 0, 0, 0, 0, 0), (0, 1, -2, 0, 0, 0, 0, 0)
_ANG, _ANGV = (0, 0, 0, 0, 0, 0, 0, 1), (0, 0, -1, 0, 0, 0, 0, 1)
DIM_ONE, _MASS, _INERTIA = (0,) * 8, (1, 0, 0, 0, 0, 0, 0, 0), (1, 2, 0, 0, 0, 0, 0, 0)
DIM_FORCE, _TORQUE, _TIME, _FREQ = (1, 1, -2, 0, 0, 0, 0, 0), (1, 2, -2, 0, 0, 0, 0, 0), (0, 0, 1, 0, 0, 0, 0, 0), \
    (0, 0, -1, 0, 0, 0, 0, 0)
UNITS: dict[str, tuple[tuple[int, ...], float]] = {
    "m": (_L, 1.0), "mm": (_L, 1e-3), "cm": (_L, 1e-2), "km": (_L, 1e3), "ft": (_L, 0.3048),
    "m/s": (_V, 1.0), "m.s-1": (_V, 1.0), "mm/s": (_V, 1e-3), "cm/s": (_V, 1e-2), "km/h": (_V, 1.0 / 3.6),
    "ft/s": (_V, 0.3048),
    "m/s^2": (_ACC, 1.0), "m/s2": (_ACC, 1.0), "m.s-2": (_ACC, 1.0),
    "rad": (_ANG, 1.0), "deg": (_ANG, math.pi / 180.0),
    "rad/s": (_ANGV, 1.0), "rad.s-1": (_ANGV, 1.0), "deg/s": (_ANGV, math.pi / 180.0),
    "rpm": (_ANGV, 2.0 * math.pi / 60.0), "rev/min": (_ANGV, 2.0 * math.pi / 60.0),
    "1/s": (_FREQ, 1.0), "s-1": (_FREQ, 1.0), "Hz": (_FREQ, 1.0),
    "1": (DIM_ONE, 1.0), "": (DIM_ONE, 1.0), "-": (DIM_ONE, 1.0), "%": (DIM_ONE, 0.01),
    "kg": (_MASS, 1.0), "g": (_MASS, 1e-3),
    "kg*m^2": (_INERTIA, 1.0), "kg.m2": (_INERTIA, 1.0), "kg*m2": (_INERTIA, 1.0), "kg.m^2": (_INERTIA, 1.0),
    "N": (DIM_FORCE, 1.0), "kN": (DIM_FORCE, 1e3), "N*m": (_TORQUE, 1.0), "N.m": (_TORQUE, 1.0), "Nm": (_TORQUE, 1.0),
    "s": (_TIME, 1.0), "ms": (_TIME, 1e-3),
}

MODEL_UNITS: dict[str, str] = {**STATE_UNITS, **{n: "1" for n in INPUT_NAMES}, **PARAM_UNITS,
                                **{n: "1" for n in LAYOUT_PARAM_NAMES}}


def unit_factor(unit: str, model_unit: str, where: str, md: Any) -> float:
    """Factor from ``unit`` to ``model_unit`` (same dimension), else MappingError."""
    got = unit_info(unit, md)
    target = UNITS[model_unit]
    if got is None:
        known = ", ".join(sorted(k for k in UNITS if k))
        raise MappingError(f"{where}: unit {unit!r} is not one quadflow knows ({known}) and the FMU does not "
                           "define it")
    if got[0] != target[0]:
        raise MappingError(f"{where}: unit {unit!r} cannot be converted to {model_unit!r} (another dimension)")
    return got[1] / target[1]


def unit_info(unit: str, md: Any) -> tuple[tuple[int, ...], float] | None:
    """(SI signature, factor to coherent SI) of ``unit``: from the FMU's UnitDefinitions when it defines it
    (fmpy parses them), else from quadflow's table; None when unknown."""
    for u in (getattr(md, "unitDefinitions", None) or []):
        if u.name == unit and u.baseUnit is not None:
            b = u.baseUnit
            if b.offset:
                return None  # an affine unit (e.g. degC) has no factor
            return (b.kg, b.m, b.s, b.A, b.K, b.mol, b.cd, b.rad), float(b.factor)
    return UNITS.get(unit)


def same_unit(a: str, b: str, md: Any) -> bool:
    """Whether unit names ``a`` and ``b`` are the same unit: the same name, or two spellings quadflow (or the FMU's
    UnitDefinitions) knows with the same SI signature and factor (``rad/s`` and ``rad.s-1``)."""
    if a == b:
        return True
    ia, ib = unit_info(a, md), unit_info(b, md)
    return ia is not None and ib is not None and ia[0] == ib[0] and abs(ia[1] - ib[1]) <= 1e-12 * abs(ib[1])


def declared_unit(var: Any) -> str | None:
    if var.unit is not None:
        return str(var.unit)
    if var.declaredType is not None and getattr(var.declaredType, "unit", None) is not None:
        return str(var.declaredType.unit)
    return None


# ---------------------------------------------------------------------- attitude conversions (plain floats)
def rot_zyx(phi: float, theta: float, psi: float) -> tuple[float, ...]:
    cf, sf, ct, st, cp, sp = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta), math.cos(psi), \
        math.sin(psi)
    return (ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp,
            ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp,
            -st, sf * ct, cf * ct)


def rot_xyz(a: float, b: float, c: float) -> tuple[float, ...]:
    """Rx(a) Ry(b) Rz(c), row-major."""
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    return (cb * cc, -cb * sc, sb,
            ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb,
            sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb)


def rot_quat(w: float, x: float, y: float, z: float) -> tuple[float, ...]:
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0:
        return (math.nan,) * 9
    w, x, y, z = w / n, x / n, y / n, z / n
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


def zyx_of(R: Sequence[float]) -> tuple[float, float, float]:
    s = -R[6]
    theta = math.asin(1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))
    return math.atan2(R[7], R[8]), theta, math.atan2(R[3], R[0])


def body_rates_xyz(a: float, b: float, c: float, da: float, db: float, dc: float) -> tuple[float, float, float]:
    """Body rates of R = Rx(a) Ry(b) Rz(c) from the angle rates."""
    cb, sb, cc, sc = math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    return da * cb * cc + db * sc, -da * cb * sc + db * cc, da * sb + dc


def body_rates_zyx(phi: float, theta: float, dphi: float, dtheta: float, dpsi: float) -> tuple[float, float, float]:
    """Body rates from ZYX Euler rates: w = W(alpha) alpha' (W = M^-1)."""
    cf, sf, ct, st = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
    return dphi - st * dpsi, cf * dtheta + sf * ct * dpsi, -sf * dtheta + cf * ct * dpsi
