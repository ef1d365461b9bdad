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


# ------------------------------------------------------------------------------------------- control allocation
PX4_CA_ROTOR_DEFAULTS: dict[str, float] = {"PX": 0.0, "PY": 0.0, "PZ": 0.0, "AX": 0.0, "AY": 0.0, "AZ": -1.0,
                                           "CT": 6.5, "KM": 0.05}
"""PX4's defaults of CA_ROTOR{i}_* (control_allocator/module.yaml): positions 0 m, axis (0, 0, -1) FRD (up), thrust
coefficient 6.5, moment ratio 0.05 (> 0: counter-clockwise)."""

PX4_ALLOC_AXES = ("roll", "pitch", "yaw", "thrust_x", "thrust_y", "thrust_z")
"""Columns of PX4's allocation matrix: the torque set-point (FRD, normalised) then the thrust set-point (FRD)."""


def px4_rotor_geometry(params: Mapping[str, float], layout: RotorLayout | None,
                       n_rotors: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, str]:
    """Rotor positions (n, 3) [m, FRD], axes (n, 3), thrust coefficients CT (n,) and moment ratios KM (n,).

    From CA_ROTOR{i}_PX/PY/PZ, _AX/AY/AZ, _CT, _KM (PX4's defaults for the missing ones) when every PX and PY is in
    ``params``; otherwise (PX4 < 1.13 logs have no CA_ROTOR*) from ``layout`` (FLU unit positions -> FRD, KM =
    0.05 with the sign of the spin: quadflow's reaction-torque sign -1 is PX4's counter-clockwise, KM > 0), axes up
    and CT 6.5. The source is returned as text."""
    have = all(f"CA_ROTOR{i}_PX" in params and f"CA_ROTOR{i}_PY" in params for i in range(n_rotors))
    if have:
        def get(i: int, k: str) -> float:
            return float(params.get(f"CA_ROTOR{i}_{k}", PX4_CA_ROTOR_DEFAULTS[k]))

        pos = np.array([[get(i, "PX"), get(i, "PY"), get(i, "PZ")] for i in range(n_rotors)])
        axis = np.array([[get(i, "AX"), get(i, "AY"), get(i, "AZ")] for i in range(n_rotors)])
        ct = np.array([get(i, "CT") for i in range(n_rotors)])
        km = np.array([get(i, "KM") for i in range(n_rotors)])
        return pos, axis, ct, km, "CA_ROTOR* parameters (PX4 defaults for those not in the log)"
    if layout is None or len(layout.xy) != n_rotors:
        raise ValueError(f"no CA_ROTOR0..{n_rotors - 1}_PX/PY parameters and no {n_rotors}-rotor layout: "
                         "the control allocation is unknown")
    pos = np.array([[x, -y, 0.0] for x, y in layout.xy])
    axis = np.tile([0.0, 0.0, -1.0], (n_rotors, 1))
    ct = np.full(n_rotors, PX4_CA_ROTOR_DEFAULTS["CT"])
    km = np.array([-PX4_CA_ROTOR_DEFAULTS["KM"] * s for s in layout.yaw_sign])
    return pos, axis, ct, km, f"layout {layout.name} (no CA_ROTOR* parameters; PX4 defaults CT 6.5, |KM| 0.05)"


def px4_effectiveness(pos: np.ndarray, axis: np.ndarray, ct: np.ndarray, km: np.ndarray) -> np.ndarray:
    """PX4's effectiveness matrix (6, n) of rotors (ActuatorEffectivenessRotors::computeEffectivenessMatrix): per
    rotor with unit axis ``a``, thrust ``CT a`` (rows 3..5) and moment ``CT (p x a) - CT KM a`` (rows 0..2), FRD.
    A rotor with a zero axis or CT = 0 has a zero column."""
    n = pos.shape[0]
    B = np.zeros((6, n))
    for i in range(n):
        nrm = float(np.linalg.norm(axis[i]))
        if nrm <= np.finfo(np.float32).eps or abs(ct[i]) < np.finfo(np.float32).eps:
            continue
        a = axis[i] / nrm
        B[3:6, i] = ct[i] * a
        B[0:3, i] = ct[i] * np.cross(pos[i], a) - ct[i] * km[i] * a
    return B


def px4_allocation_matrix(B: np.ndarray) -> np.ndarray:
    """PX4's normalised pseudo-inverse (n, 6) of the effectiveness ``B`` (6, n) for a multirotor
    (ControlAllocationPseudoInverse with normalize_rpy, PX4 >= 1.14 form):

    - roll and pitch columns divided by one scale, the larger of ``sqrt(|col|^2 / (m / 2))`` over the two, ``m``
      the number of entries above 1e-3 in that column;
    - the yaw column divided by its largest entry;
    - each thrust column divided by the mean magnitude of its non-zero entries (an axis without any takes the z
      scale; PX4 1.13 used the mean norm of the per-rotor thrust vectors, the same for parallel rotors);
    - entries below 1e-3 in magnitude set to 0.

    The motor set-points are then ``mix @ (torque_sp, thrust_sp)`` (trim 0 for multirotor motors)."""
    mix = np.linalg.pinv(B)
    n = mix.shape[0]
    scale = np.ones(6)
    nnz = [int(np.sum(np.abs(mix[:, j]) > 1e-3)) for j in (0, 1)]
    rp = [math.sqrt(float(mix[:, j] @ mix[:, j]) / (nnz[j] / 2.0)) if nnz[j] else 1.0 for j in (0, 1)]
    scale[0] = scale[1] = max(rp)
    scale[2] = float(np.max(mix[:, 2])) if n else 1.0
    eps = float(np.finfo(np.float32).eps)
    scale[5] = 1.0
    for ax in (2, 1, 0):
        col = np.abs(mix[:, 3 + ax])
        k = int(np.sum(col > eps))
        scale[3 + ax] = float(col.sum()) / k if k else scale[5]
    if scale[0] > eps:
        mix[:, 0:2] /= scale[0]
    if scale[2] > eps:
        mix[:, 2] /= scale[2]
    if scale[3] > eps:
        mix[:, 3:6] /= scale[3:6]
    mix[np.abs(mix) < 1e-3] = 0.0
    return mix


def px4_allocation(params: Mapping[str, float], layout: RotorLayout | None,
                   n_rotors: int = 4) -> tuple[np.ndarray, str]:
    """The multirotor allocation ``mix`` (n, 6; columns :data:`PX4_ALLOC_AXES`) from the parameters (or the layout,
    :func:`px4_rotor_geometry`) and where the geometry came from."""
    pos, axis, ct, km, src = px4_rotor_geometry(params, layout, n_rotors)
    return px4_allocation_matrix(px4_effectiveness(pos, axis, ct, km)), src


def px4_quad_mix(mix: np.ndarray) -> np.ndarray:
    """The (n, 4) part of ``mix`` that a multirotor uses: roll, pitch, yaw torque and the upward thrust
    ``-thrust_sp.z`` (columns 0, 1, 2 and minus column 5)."""
    return np.column_stack([mix[:, 0], mix[:, 1], mix[:, 2], -mix[:, 5]])


def px4_setpoints_from_thrust(mix: np.ndarray, thrust: np.ndarray) -> np.ndarray:
    """The torque set-point (FRD roll, pitch, yaw) and upward thrust (N, 4) that the allocation ``mix`` (4, 6)
    turns into the motor thrusts ``thrust`` (N, 4, actuator order): exact for an invertible quad allocation (the
    inverse the writers use for ``vehicle_torque_setpoint`` / ``vehicle_thrust_setpoint``)."""
    M = px4_quad_mix(mix)
    if M.shape != (4, 4) or np.linalg.matrix_rank(M) < 4:
        raise ValueError(f"PX4 allocation of shape {mix.shape} is not an invertible four-rotor allocation")
    return np.linalg.solve(M, np.asarray(thrust, dtype=float).T).T
