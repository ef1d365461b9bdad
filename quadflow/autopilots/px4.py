"""PX4 conventions: vehicle, frame and layout from MAV_TYPE / SYS_AUTOSTART / CA_ROTOR* parameters, the thrust
model of the motor outputs (PWM_MAIN_MIN/MAX, UAVCAN 0..8191, THR_MDL_FAC), and the inverse used by the writers
(``actuator_motors`` / ``actuator_outputs`` from ``u``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from ..errors import ConfigError
from ..params import PX4_QUAD_X, RotorLayout
from ..sources.rawlog import RawLog, ThrustCurve
from .common import MAV_TYPES, Airframe, thrust_curve_inverse

UAVCAN_MAX = 8191.0


PX4_DEFAULTS: dict[str, float | int] = {
    "SYS_AUTOSTART": 4001,
    "MAV_TYPE": 2,
    "CA_AIRFRAME": 0,
    "CA_ROTOR_COUNT": 4,
    "PWM_MAIN_MIN": 1000,
    "PWM_MAIN_MAX": 2000,
    "PWM_MAIN_DISARM": 900,
    "THR_MDL_FAC": 1.0,
}
"""PX4 parameters written unless overridden (MPC_THR_HOVER is added per flight). Python ints are int32 parameters."""


PX4_MAIN_MODE_OFFBOARD = 6
"""PX4 main mode OFFBOARD (HEARTBEAT custom_mode bits 16..23)."""
PX4_NAV_STATE_OFFBOARD = 14
"""vehicle_status.nav_state of OFFBOARD."""

PX4_FRAMES = (Airframe("PX4 quad X (SYS_AUTOSTART 4001)", PX4_QUAD_X, {"SYS_AUTOSTART": 4001}, "quad_x"),)
"""Airframes the writers can describe."""


def px4_vehicle(raw: RawLog, mav_type: int | None = None) -> None:
    """Vehicle type, frame and layout of a PX4 log from MAV_TYPE / SYS_AUTOSTART / CA_ROTOR* parameters."""
    p = raw.params
    mt = mav_type if mav_type is not None else (int(p["MAV_TYPE"]) if "MAV_TYPE" in p else None)
    ast = int(p["SYS_AUTOSTART"]) if "SYS_AUTOSTART" in p else None
    frame = []
    if ast is not None:
        frame.append(f"SYS_AUTOSTART={ast}")
    if mt is not None:
        frame.append(f"MAV_TYPE={mt}")
    raw.frame = ", ".join(frame)
    nrot = int(p["CA_ROTOR_COUNT"]) if "CA_ROTOR_COUNT" in p else None
    if mt is not None and mt not in (0, 2):
        raw.vehicle_type = MAV_TYPES.get(mt, f"MAV_TYPE {mt}")
        raw.is_quad = False
        return
    if nrot is not None and nrot != 4:
        raw.vehicle_type = f"multirotor with {nrot} rotors (CA_ROTOR_COUNT)"
        raw.is_quad = False
        return
    if ast is not None and not (4000 <= ast < 5000) and mt is None:
        raw.vehicle_type = f"airframe {ast} (not in the 4xxx quadrotor range)"
        raw.is_quad = False
        return
    raw.vehicle_type = "quadrotor"
    raw.is_quad = True
    if nrot == 4 and all(f"CA_ROTOR{i}_PX" in p and f"CA_ROTOR{i}_PY" in p for i in range(4)):
        xy_frd = [(p[f"CA_ROTOR{i}_PX"], p[f"CA_ROTOR{i}_PY"]) for i in range(4)]
        d = float(np.mean([math.hypot(x, y) for x, y in xy_frd])) or 1.0
        km = [p.get(f"CA_ROTOR{i}_KM", 0.05) for i in range(4)]
        # PX4's parameter defaults are +-1 (a normalised square), not metres: only an airframe file that sets
        # them gives the geometry; the directions (hence the layout) hold either way
        normalised = all(abs(abs(v) - 1.0) < 1e-6 for xy in xy_frd for v in xy)
        raw.layout = RotorLayout(
            name="px4_ca_rotors", xy=tuple((x / d, -y / d) for x, y in xy_frd),
            yaw_sign=tuple(-1 if k > 0 else 1 for k in km),
            description=("from CA_ROTOR0..3_PX/PY/KM (FRD -> FLU; KM > 0 = CCW); positions "
                         + ("normalised (+-1 defaults, not metres)" if normalised else f"/ {d:.3f} m")))
        if normalised:
            raw.extra["rotor_geometry"] = "normalised (CA_ROTOR*_PX/PY = +-1, PX4's defaults): no arm length"
            raw.frame += ", CA_ROTOR* geometry normalised (PX/PY = +-1, the defaults: directions only, no arm length)"
            raw.notes.append("CA_ROTOR*_PX/PY hold PX4's normalised defaults (+-1): the rotor directions give the "
                             "layout, but they are not metres and give no arm length")
        else:
            raw.extra["rotor_radius_m"] = d
            raw.frame += f", CA_ROTOR* geometry (mean radius {d:.3f} m, from the airframe's parameters)"
        return
    raw.layout = PX4_QUAD_X
    if ast is not None and ast != 4001:
        raw.notes.append(f"SYS_AUTOSTART={ast} is a 4xxx (quadrotor) airframe other than 4001: PX4 quad X motor "
                         "numbering assumed (1 front-right, 2 rear-left, 3 front-left, 4 rear-right)")
    elif ast is None:
        raw.notes.append("no SYS_AUTOSTART in the log: PX4 quad X numbering assumed")


def px4_thrust_curve(params: Mapping[str, float], notes: list[str], *, uavcan: bool,
                     normalized: bool = False) -> ThrustCurve:
    """PX4 thrust model: PWM_MAIN_MIN/MAX (or 0..8191 UAVCAN, or already normalised) and THR_MDL_FAC."""
    f = float(params.get("THR_MDL_FAC", 0.0))
    f = min(max(f, 0.0), 1.0)
    src = {"expo": "THR_MDL_FAC" if "THR_MDL_FAC" in params else "default 0"}
    if normalized:
        return ThrustCurve(kind="px4_normalized", out_min=0.0, out_max=1.0, expo=0.0,
                           sources={"out": "actuator_motors (thrust fraction)"})
    if uavcan:
        notes.append("motor outputs on the UAVCAN ESC scale 0..8191")
        return ThrustCurve(kind="px4_uavcan", out_min=0.0, out_max=UAVCAN_MAX, expo=f,
                           sources={**src, "out": "UAVCAN 0..8191"})
    lo = params.get("PWM_MAIN_MIN", params.get("PWM_MAIN_MIN1", 1000.0))
    hi = params.get("PWM_MAIN_MAX", params.get("PWM_MAIN_MAX1", 2000.0))
    if not (hi > lo > 0):
        lo, hi = 1000.0, 2000.0
    return ThrustCurve(kind="px4_pwm", out_min=float(lo), out_max=float(hi), expo=f,
                       sources={**src, "out_min": "PWM_MAIN_MIN", "out_max": "PWM_MAIN_MAX"})


def px4_thrust_from_u(u: np.ndarray) -> np.ndarray:
    """PX4 ``actuator_motors.control`` (normalised thrust in [0, 1]) from normalised commands: ``u**2``."""
    u = np.asarray(u, dtype=float)
    return u * u


def px4_pwm_from_u(u: np.ndarray, params: Mapping[str, float | int]) -> np.ndarray:
    """PX4 ``actuator_outputs`` PWM [us] (integer-valued) from normalised commands, via THR_MDL_FAC and
    PWM_MAIN_MIN/MAX (see the module docstring)."""
    s = thrust_curve_inverse(px4_thrust_from_u(u), float(params["THR_MDL_FAC"]))
    pmin, pmax = float(params["PWM_MAIN_MIN"]), float(params["PWM_MAIN_MAX"])
    return np.rint(pmin + (pmax - pmin) * s).astype(np.int64)


def px4_int_params(p: dict[str, float | int], what: str) -> None:
    """PX4's int32 parameters stay int32 when overridden with a float (PWM_MAIN_MIN=1100.0 -> 1100)."""
    for name, default in PX4_DEFAULTS.items():
        v = p[name]
        if isinstance(default, int) and not isinstance(v, int):
            if float(v) != round(float(v)):
                raise ConfigError(f"{what}: PX4 parameter {name} is an int32, got {v!r}")
            p[name] = int(round(float(v)))


def check_px4_params(p: Mapping[str, float | int], what: str) -> None:
    pmin, pmax = float(p["PWM_MAIN_MIN"]), float(p["PWM_MAIN_MAX"])
    if not (500.0 <= pmin < pmax <= 2500.0):
        raise ConfigError(f"{what}: need 500 <= PWM_MAIN_MIN < PWM_MAIN_MAX <= 2500 us, got {pmin}, {pmax}")
    f = float(p["THR_MDL_FAC"])
    if not (0.0 <= f <= 1.0):
        raise ConfigError(f"{what}: THR_MDL_FAC must be in [0, 1] (PX4's range), got {f}")
