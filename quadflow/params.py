"""Physical parameters, rotor layouts and the identifiable parameter groups.

Conventions (DESIGN.md §2): body frame Front-Left-Up, world frame with z up. Rotor ``i`` sits at body position
``d * (xhat_i, yhat_i, 0)`` and produces thrust ``F_i = b * u_i**2`` along body +z, where ``u_i`` is the
normalised motor command in [0, 1] (or a rotor speed in rad/s, with ``b`` in N/(rad/s)^2). Its reaction torque
about body +z is ``yaw_sign_i * k * u_i**2``: ``yaw_sign = +1`` for a propeller that spins clockwise seen from
above, -1 for counter-clockwise.

With normalised commands the equations of motion hold the parameters only through five groups
(:data:`GROUP_NAMES`)::

    b_over_m    = b / m         [m/s^2]   thrust acceleration of one rotor at full command
    db_over_Jx  = d * b / Jx    [rad/s^2] roll effectiveness of one rotor at unit lever arm
    db_over_Jy  = d * b / Jy    [rad/s^2] pitch effectiveness
    k_over_Jz   = k / Jz        [rad/s^2] yaw effectiveness
    Jz_over_Jx  = Jz / Jx       [-]       enters only through the gyroscopic coupling (weakly identifiable)

Absolute m, d, J, b, k are *not* identifiable from motion data: scaling (m, b, J, k) together or (d, J, k)
together changes no trajectory. Knowing m and d anchors all of them (:func:`params_from_groups`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from ._validate import check_number
from .errors import ConfigError

PARAM_NAMES: tuple[str, ...] = ("m", "d", "Jx", "Jy", "Jz", "b", "k")
"""Fixed order of the physical parameters in vectors."""

PARAM_UNITS: dict[str, str] = {
    "m": "kg",
    "d": "m",
    "Jx": "kg*m^2",
    "Jy": "kg*m^2",
    "Jz": "kg*m^2",
    "b": "N",
    "k": "N*m",
}
"""Units for normalised commands; with rotor speeds b is N/(rad/s)^2 and k is N*m/(rad/s)^2."""

PARAM_DESCRIPTIONS: dict[str, str] = {
    "m": "mass",
    "d": "arm length (centre of mass to rotor shaft)",
    "Jx": "roll moment of inertia",
    "Jy": "pitch moment of inertia",
    "Jz": "yaw moment of inertia",
    "b": "thrust coefficient (thrust of one rotor at full command)",
    "k": "drag (yaw-torque) coefficient",
}

GROUP_NAMES: tuple[str, ...] = ("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz", "Jz_over_Jx")
"""Fixed order of the identifiable groups in vectors."""

GROUP_UNITS: dict[str, str] = {
    "b_over_m": "m/s^2",
    "db_over_Jx": "rad/s^2",
    "db_over_Jy": "rad/s^2",
    "k_over_Jz": "rad/s^2",
    "Jz_over_Jx": "1",
}

GROUP_DESCRIPTIONS: dict[str, str] = {
    "b_over_m": "b/m: thrust acceleration of one rotor at full command",
    "db_over_Jx": "d*b/Jx: roll control effectiveness",
    "db_over_Jy": "d*b/Jy: pitch control effectiveness",
    "k_over_Jz": "k/Jz: yaw control effectiveness",
    "Jz_over_Jx": "Jz/Jx: inertia ratio (gyroscopic coupling only)",
}


@dataclass(frozen=True)
class QuadParams:
    """Physical parameters of a quadrotor (units in :data:`PARAM_UNITS`).

    Frozen; use :meth:`replace` for a modified copy. All values must be finite and positive.
    """

    m: float
    d: float
    Jx: float
    Jy: float
    Jz: float
    b: float
    k: float

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            try:
                fv = float(v)
            except (TypeError, ValueError):
                raise ConfigError(f"QuadParams.{f.name} must be a number, got {v!r}") from None
            if isinstance(v, bool):
                raise ConfigError(f"QuadParams.{f.name} must be a number, got {v!r}")
            check_number(fv, f"QuadParams.{f.name}", lo=0.0, lo_open=True, unit=PARAM_UNITS.get(f.name, ""))
            object.__setattr__(self, f.name, fv)

    @classmethod
    def paper_table1(cls) -> QuadParams:
        """Table 1 of the paper: m 0.65 kg, d 0.165 m, Jx 0.03, Jy 0.025, Jz 0.045 kg m^2, b 3.5 N, k 0.06 N m."""
        return cls(m=0.65, d=0.165, Jx=0.03, Jy=0.025, Jz=0.045, b=3.50, k=0.06)

    def to_vector(self) -> np.ndarray:
        """Values in :data:`PARAM_NAMES` order, shape (7,)."""
        return np.array([getattr(self, n) for n in PARAM_NAMES], dtype=float)

    @classmethod
    def from_vector(cls, v: Sequence[float] | np.ndarray) -> QuadParams:
        """Inverse of :meth:`to_vector`; ``v`` has shape (7,)."""
        arr = np.asarray(v, dtype=float).reshape(-1)
        if arr.shape != (len(PARAM_NAMES),):
            raise ConfigError(f"QuadParams.from_vector needs {len(PARAM_NAMES)} values {PARAM_NAMES}, got {arr.shape}")
        return cls(**dict(zip(PARAM_NAMES, arr.tolist())))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> QuadParams:
        """Build from a mapping with exactly the keys of :data:`PARAM_NAMES` (a misspelt key is an error)."""
        check_names(d.keys(), PARAM_NAMES, what="parameter")
        missing = [n for n in PARAM_NAMES if n not in d]
        if missing:
            raise ConfigError(f"QuadParams is missing {missing}; give all of {list(PARAM_NAMES)}")
        return cls(**{n: d[n] for n in PARAM_NAMES})

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    def replace(self, **changes: float) -> QuadParams:
        check_names(changes.keys(), PARAM_NAMES, what="parameter")
        return QuadParams(**{**self.as_dict(), **changes})

    def groups(self) -> np.ndarray:
        """The identifiable groups, shape (5,), :data:`GROUP_NAMES` order."""
        return groups_from_params(self.to_vector())


def check_names(given: Any, allowed: Sequence[str], *, what: str) -> None:
    """Raise ConfigError naming every key of ``given`` that is not in ``allowed``."""
    bad = [str(k) for k in given if k not in allowed]
    if bad:
        raise ConfigError(f"unknown {what} name(s) {bad}; valid names are {list(allowed)}")


def groups_from_params(p: Any) -> Any:
    """Identifiable groups from physical parameters.

    ``p`` is an array (numpy or torch) of shape (..., 7) in :data:`PARAM_NAMES` order; returns (..., 5) in
    :data:`GROUP_NAMES` order, same array type.
    """
    m, d, jx, jy, jz, b, k = (p[..., i] for i in range(7))
    out = (b / m, d * b / jx, d * b / jy, k / jz, jz / jx)
    if isinstance(p, np.ndarray):
        return np.stack(out, axis=-1)
    import torch  # only reached with a torch tensor

    return torch.stack(out, dim=-1)


def groups_jacobian(p: np.ndarray) -> np.ndarray:
    """d(groups)/d(params), shape (5, 7), at parameters ``p`` (shape (7,), :data:`PARAM_NAMES` order)."""
    m, d, jx, jy, jz, b, k = np.asarray(p, dtype=float)
    jac = np.zeros((5, 7))
    # b/m
    jac[0, 0] = -b / m**2
    jac[0, 5] = 1.0 / m
    # d b / Jx
    jac[1, 1] = b / jx
    jac[1, 5] = d / jx
    jac[1, 2] = -d * b / jx**2
    # d b / Jy
    jac[2, 1] = b / jy
    jac[2, 5] = d / jy
    jac[2, 3] = -d * b / jy**2
    # k / Jz
    jac[3, 6] = 1.0 / jz
    jac[3, 4] = -k / jz**2
    # Jz / Jx
    jac[4, 4] = 1.0 / jx
    jac[4, 2] = -jz / jx**2
    return jac


def params_from_groups(g: Sequence[float] | np.ndarray, m: float, d: float) -> QuadParams:
    """Physical parameters from the five groups and the two anchors m [kg] and d [m]."""
    bm, gx, gy, gz, rz = np.asarray(g, dtype=float).reshape(5)
    b = bm * m
    jx = d * b / gx
    jy = d * b / gy
    jz = rz * jx
    k = gz * jz
    return QuadParams(m=m, d=d, Jx=jx, Jy=jy, Jz=jz, b=b, k=k)


@dataclass(frozen=True)
class RotorLayout:
    """Where the rotors are and which way they spin: the mixer as data.

    Attributes
    ----------
    name
        Preset name or a user label.
    xy
        Rotor positions in the body FLU frame divided by the arm length d, one ``(xhat, yhat)`` per rotor in the
        vehicle's motor numbering (motor 1 first). A '+' rotor on the front arm is (1, 0); an 'X' front-right
        rotor is (1/sqrt2, -1/sqrt2).
    yaw_sign
        Sign of each rotor's reaction torque about body +z: +1 for a propeller spinning clockwise seen from
        above, -1 for counter-clockwise.
    description
        Free text (numbering convention, source).
    """

    name: str
    xy: tuple[tuple[float, float], ...]
    yaw_sign: tuple[int, ...]
    description: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        xy = tuple((float(a), float(b)) for a, b in self.xy)
        ys = tuple(int(s) for s in self.yaw_sign)
        if len(xy) != 4 or len(ys) != 4:
            raise ConfigError(f"rotor layout {self.name!r}: quadflow models quadrotors, need 4 rotors, got {len(xy)}")
        if any(s not in (-1, 1) for s in ys):
            raise ConfigError(f"rotor layout {self.name!r}: yaw_sign entries must be +1 or -1, got {ys}")
        if any(not (math.isfinite(a) and math.isfinite(b)) for a, b in xy):
            raise ConfigError(f"rotor layout {self.name!r}: rotor positions must be finite, got {xy}")
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "yaw_sign", ys)

    @property
    def n_rotors(self) -> int:
        return len(self.xy)

    def mixer_matrix(self) -> np.ndarray:
        """Matrix ``A`` (4, n) with ``[sum F/b, tau_x/(d b), tau_y/(d b), tau_z/k] = A @ u**2``.

        Rows: total normalised thrust, roll torque (sum yhat u^2), pitch torque (-sum xhat u^2), yaw torque
        (sum yaw_sign u^2). Body FLU frame.
        """
        xh = np.array([p[0] for p in self.xy])
        yh = np.array([p[1] for p in self.xy])
        return np.vstack([np.ones(4), yh, -xh, np.array(self.yaw_sign, dtype=float)])

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "xy": [list(p) for p in self.xy], "yaw_sign": list(self.yaw_sign),
                "description": self.description}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RotorLayout:
        check_names(d.keys(), ("name", "xy", "yaw_sign", "description"), what="rotor layout field")
        try:
            return cls(name=str(d["name"]), xy=tuple(tuple(p) for p in d["xy"]),
                       yaw_sign=tuple(d["yaw_sign"]), description=str(d.get("description", "")))
        except KeyError as e:
            raise ConfigError(f"rotor layout is missing field {e.args[0]!r}") from None


_S2 = 1.0 / math.sqrt(2.0)

PLUS_PAPER = RotorLayout(
    name="plus",
    xy=((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)),
    yaw_sign=(1, -1, 1, -1),
    description="the paper's '+' (eq. 4): 1 front, 2 left, 3 rear, 4 right; tau1=d(F2-F4), tau2=d(F3-F1), "
    "tau3=k(u1^2-u2^2+u3^2-u4^2)",
)
"""The paper's '+' configuration, eq. (4)."""

PX4_QUAD_X = RotorLayout(
    name="px4_quad_x",
    xy=((_S2, -_S2), (-_S2, _S2), (_S2, _S2), (-_S2, -_S2)),
    yaw_sign=(-1, -1, 1, 1),
    description="PX4 quad X (SYS_AUTOSTART 4001): 1 front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW",
)

ARDUPILOT_QUAD_X = RotorLayout(
    name="ardupilot_quad_x",
    xy=((_S2, -_S2), (-_S2, _S2), (_S2, _S2), (-_S2, -_S2)),
    yaw_sign=(-1, -1, 1, 1),
    description="ArduPilot quad X (FRAME_CLASS 1, FRAME_TYPE 1): 1 front-right CCW, 2 rear-left CCW, "
    "3 front-left CW, 4 rear-right CW",
)

ARDUPILOT_QUAD_PLUS = RotorLayout(
    name="ardupilot_quad_plus",
    xy=((0.0, -1.0), (0.0, 1.0), (1.0, 0.0), (-1.0, 0.0)),
    yaw_sign=(-1, -1, 1, 1),
    description="ArduPilot quad + (FRAME_CLASS 1, FRAME_TYPE 0): 1 right CCW, 2 left CCW, 3 front CW, 4 rear CW",
)

LAYOUTS: dict[str, RotorLayout] = {
    lay.name: lay for lay in (PLUS_PAPER, PX4_QUAD_X, ARDUPILOT_QUAD_X, ARDUPILOT_QUAD_PLUS)
}


def get_layout(name: str) -> RotorLayout:
    """A preset rotor layout by name (see :data:`LAYOUTS`)."""
    try:
        return LAYOUTS[name]
    except KeyError:
        raise ConfigError(f"unknown rotor layout {name!r}; presets are {sorted(LAYOUTS)}") from None


TABLE1 = QuadParams.paper_table1()
"""The paper's Table 1 parameters."""
