"""ArduPilot (ArduCopter) conventions: vehicle and frame from FRAME_CLASS/FRAME_TYPE and the log's texts, motor
output channels (SERVOn_FUNCTION), the thrust curve (MOT_PWM_*, MOT_SPIN_*, MOT_THST_EXPO, battery compensation;
ArduCopter <= 3.3 THR_MIN/MOT_THST_MAX), hover references, the inverse used by the writers (PWM from ``u``), and
the motor matrix (AP_MotorsMatrix roll/pitch/yaw factors; the mixer inputs that give a set of thrusts).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping

import numpy as np

from ..errors import ConfigError
from ..params import ARDUPILOT_QUAD_PLUS, ARDUPILOT_QUAD_X, RotorLayout
from ..sources.rawlog import RawLog, Series, ThrustCurve
from .common import MAV_TYPES, Airframe, thrust_curve_inverse

ARDUPILOT_QUAD_H = RotorLayout(
    name="ardupilot_quad_h", xy=ARDUPILOT_QUAD_X.xy, yaw_sign=tuple(-s for s in ARDUPILOT_QUAD_X.yaw_sign),
    description="ArduPilot quad H (FRAME_TYPE 3): X positions, every spin direction reversed",
)

FRAME_CLASSES = {1: "quad", 2: "hexa", 3: "octa", 4: "octaquad", 5: "y6", 6: "heli", 7: "tri", 8: "singlecopter",
                 9: "coaxcopter", 10: "bicopter", 11: "heli_dual", 12: "dodecahexa", 13: "heliquad", 14: "deca"}


ARDUPILOT_DEFAULTS: dict[str, float] = {
    "MOT_PWM_MIN": 1000.0,
    "MOT_PWM_MAX": 2000.0,
    "MOT_PWM_TYPE": 0.0,
    "MOT_SPIN_ARM": 0.10,
    "MOT_SPIN_MIN": 0.15,
    "MOT_SPIN_MAX": 0.95,
    "MOT_THST_EXPO": 1.0,
    "MOT_BAT_VOLT_MAX": 0.0,
    "MOT_BAT_VOLT_MIN": 0.0,
    "MOT_HOVER_LEARN": 0.0,
    "RC3_MIN": 1000.0,
    "RC3_MAX": 2000.0,
    "SERVO1_FUNCTION": 33.0,
    "SERVO2_FUNCTION": 34.0,
    "SERVO3_FUNCTION": 35.0,
    "SERVO4_FUNCTION": 36.0,
    "SYSID_THISMAV": 1.0,
}
"""ArduPilot parameters written unless overridden (FRAME_CLASS/FRAME_TYPE and MOT_THST_HOVER are added per flight).

``MOT_THST_EXPO = 1``: thrust quadratic in the throttle fraction, the paper's ``F = b u^2``.
``MOT_BAT_VOLT_MAX = 0``: no battery-voltage compensation (ArduPilot then uses lift_max = 1)."""


ARDUCOPTER_MODE_GUIDED = 4
"""ArduCopter flight mode number of GUIDED (HEARTBEAT custom_mode, DataFlash MODE)."""

ARDUPILOT_FRAMES = (
    Airframe("ArduPilot quad X", ARDUPILOT_QUAD_X, {"FRAME_CLASS": 1.0, "FRAME_TYPE": 1.0}, "QUAD/X"),
    Airframe("ArduPilot quad +", ARDUPILOT_QUAD_PLUS, {"FRAME_CLASS": 1.0, "FRAME_TYPE": 0.0}, "QUAD/PLUS"),
)
"""Airframes the writers can describe (identifying parameters and the frame text of the log)."""


# ---------------------------------------------------------------------------------------------------- ArduPilot
def ardupilot_vehicle(raw: RawLog, texts: list[str], mav_type: int | None = None) -> None:
    """Firmware, board, vehicle type, frame and layout of an ArduPilot log from its texts and parameters."""
    p = raw.params
    for tx in texts:
        m = re.search(r"(ArduCopter|APM:Copter|ArduPlane|APM:Plane|ArduRover|APM:Rover|ArduSub|AntennaTracker|"
                      r"Blimp|ArduHeli)\s*V?[\w.\-]*( \([0-9a-f]+\))?", tx)
        if m and not raw.firmware:
            raw.firmware = m.group(0)
        if re.match(r"^(PX4v\d|Pixhawk|CubeOrange|CubeBlack|Cube|fmuv|PXF|Erle|Navio|MatekH|ChibiOS|NuttX|"
                    r"Linux|[A-Za-z0-9_\-]+ [0-9A-F]{8} [0-9A-F]{8} [0-9A-F]{8})", tx) and not raw.board:
            raw.board = tx.strip()
        fm = re.match(r"^Frame: (\S+)", tx)
        if fm and not raw.frame:
            raw.frame = tx.strip()
    fw = raw.firmware
    if any(k in fw for k in ("Plane", "Rover", "Sub", "Tracker", "Blimp")):
        raw.vehicle_type = {"Plane": "fixed_wing (ArduPlane)", "Rover": "ground_rover (ArduRover)",
                            "Sub": "submarine (ArduSub)", "Tracker": "antenna_tracker", "Blimp": "blimp"}[
            next(k for k in ("Plane", "Rover", "Sub", "Tracker", "Blimp") if k in fw)]
        raw.is_quad = False
        return
    if mav_type is not None and mav_type not in (2, 0):
        raw.vehicle_type = MAV_TYPES.get(mav_type, f"MAV_TYPE {mav_type}")
        raw.is_quad = False
        return
    fc = p.get("FRAME_CLASS")
    ft = p.get("FRAME_TYPE")
    if fc is not None and int(fc) != 1 and int(fc) != 0:
        raw.vehicle_type = f"multicopter {FRAME_CLASSES.get(int(fc), 'class ' + str(int(fc)))} (FRAME_CLASS={int(fc)})"
        raw.is_quad = False
        return
    if raw.frame and re.search(r"HEXA|OCTA|Y6|TRI|HELI|DECA|DODECA", raw.frame.upper()):
        raw.vehicle_type = f"multicopter ({raw.frame})"
        raw.is_quad = False
        return
    raw.vehicle_type = "quadrotor" if (fc is not None or mav_type == 2 or "QUAD" in raw.frame.upper()) else \
        "copter (assumed quadrotor)"
    raw.is_quad = True
    kind = ft if ft is not None else p.get("FRAME")
    src = "FRAME_TYPE" if ft is not None else "FRAME"
    if kind is None:
        raw.layout = ARDUPILOT_QUAD_X
        raw.notes.append("no FRAME/FRAME_TYPE parameter in the log: ArduPilot quad X numbering assumed")
        desc = "X (assumed)"
    else:
        k = int(kind)
        lay = {0: ARDUPILOT_QUAD_PLUS, 1: ARDUPILOT_QUAD_X, 3: ARDUPILOT_QUAD_H}.get(k)
        raw.layout = lay
        desc = {0: "+", 1: "X", 3: "H"}.get(k, f"type {k} (no preset)")
        if lay is None:
            raw.problems.append(f"{src}={k}: no rotor-layout preset for this quad frame type; pass layout=")
    raw.frame = f"{raw.frame + ', ' if raw.frame else ''}quad {desc} ({src}={'?' if kind is None else int(kind)}" \
                f"{', FRAME_CLASS=' + str(int(fc)) if fc is not None else ''})"


def ardupilot_motor_channels(params: Mapping[str, float], notes: list[str]) -> list[int]:
    """Output channel (1-based) of motors 1..4 from SERVOn_FUNCTION (33..36); channels 1..4 when absent."""
    chans: dict[int, int] = {}
    for n in range(1, 17):
        f = params.get(f"SERVO{n}_FUNCTION")
        if f is not None and 33 <= int(f) <= 36:
            chans.setdefault(int(f) - 32, n)
    if len(chans) == 4:
        out = [chans[i] for i in range(1, 5)]
        if out != [1, 2, 3, 4]:
            notes.append(f"motors 1-4 on outputs {out} (SERVOn_FUNCTION 33-36)")
        return out
    if any(k.startswith("SERVO") and k.endswith("_FUNCTION") for k in params):
        notes.append("SERVOn_FUNCTION does not assign all of motors 1-4 (33-36): outputs 1-4 assumed")
    return [1, 2, 3, 4]


def ardupilot_thrust_curve(params: Mapping[str, float], notes: list[str], *, has_ratio: bool) -> ThrustCurve:
    """The ArduPilot thrust model from the log's parameters (fallbacks noted)."""
    src: dict[str, str] = {}

    def pick(*names: str, default: float, positive: bool = False) -> float:
        for n in names:
            v = params.get(n)
            if v is not None and math.isfinite(v) and (not positive or v > 0):
                src[names[0]] = n
                return float(v)
        src[names[0]] = f"default {default}"
        return default

    lo = pick("MOT_PWM_MIN", "RC3_MIN", default=1000.0, positive=True)
    hi = pick("MOT_PWM_MAX", "RC3_MAX", default=2000.0, positive=True)
    if not hi > lo:
        notes.append(f"PWM range [{lo}, {hi}] from the log is empty: 1000..2000 used")
        lo, hi = 1000.0, 2000.0
    if "MOT_SPIN_MIN" in params:
        smin = pick("MOT_SPIN_MIN", default=0.15)
        smax = pick("MOT_SPIN_MAX", default=0.95)
    else:
        # ArduCopter <= 3.3 (AP_Motors::apply_thrust_curve_and_volt_scaling): the curve runs from
        # RC3_MIN + THR_MIN/1000 of the range to MOT_THST_MAX * RC3_MAX
        smin = old_spin_min(params)
        src["MOT_SPIN_MIN"] = "THR_MIN/1000 (ArduCopter <= 3.3)" if "THR_MIN" in params else "0 (not in log)"
        tmax = params.get("MOT_THST_MAX")
        if tmax is not None and math.isfinite(tmax) and 0 < tmax <= 1:
            smax = (tmax * hi - lo) / (hi - lo)
            src["MOT_SPIN_MAX"] = "(MOT_THST_MAX*RC3_MAX - RC3_MIN)/(RC3_MAX - RC3_MIN) (ArduCopter <= 3.3)"
        else:
            smax = 1.0
            src["MOT_SPIN_MAX"] = "1 (not in log)"
    if "MOT_THST_EXPO" in params:
        expo = pick("MOT_THST_EXPO", default=0.0)
    else:
        expo = 0.0
        src["MOT_THST_EXPO"] = "0 (not in log: linear)"
        if params.get("MOT_TCRV_ENABLE"):
            notes.append("MOT_TCRV_* thrust curve (pre-3.3) not modelled: thrust taken linear in throttle")
        else:
            notes.append("MOT_THST_EXPO not in log: thrust taken linear in throttle")
    smin = min(max(smin, 0.0), 0.9)
    smax = min(max(smax, smin + 0.05), 1.0)
    expo = min(max(expo, -1.0), 1.0)
    vmax = params.get("MOT_BAT_VOLT_MAX", params.get("MOT_THST_BAT_MAX", 0.0)) or 0.0
    comp = bool(has_ratio and vmax > 0)
    if vmax > 0 and not has_ratio:
        notes.append("battery compensation configured but no battery voltage logged: not undone")
    return ThrustCurve(kind="ardupilot", out_min=lo, out_max=hi, spin_min=smin, spin_max=smax, expo=expo,
                       battery_compensation=comp, sources=src)


def old_spin_min(params: Mapping[str, float]) -> float:
    """ArduCopter <= 3.3 (no MOT_SPIN_MIN): the lowest flying output, THR_MIN on its 0..1000 scale."""
    v = params.get("THR_MIN", 0.0)
    return min(max(float(v) / 1000.0, 0.0), 0.9) if math.isfinite(v) else 0.0


def old_throttle_to_demand(params: Mapping[str, float], x: float | np.ndarray) -> float | np.ndarray:
    """An ArduCopter <= 3.3 throttle on the 0..1000 scale (CTUN.ThrOut, THR_MID, TRIM_THROTTLE) as the thrust
    demand of the curve, 0..1 above THR_MIN: ``(x/1000 - THR_MIN/1000) / (1 - THR_MIN/1000)``.

    That demand is ``T / lift_max``: with battery compensation it exceeds the thrust fraction T by the battery
    factor (5-10 % on a partly drained pack)."""
    m = old_spin_min(params)
    return (np.asarray(x, dtype=float) / 1000.0 - m) / (1.0 - m)


def ardupilot_references(params: Mapping[str, float]) -> dict[str, float]:
    """Hover-throttle parameters as thrust fractions (0..1): MOT_THST_HOVER; THR_MID / TRIM_THROTTLE (<= 3.3).

    With MOT_HOVER_LEARN 1 or 2 the parameter is named ``MOT_THST_HOVER_at_boot``: the value stored before the
    flight, not this flight's learned figure (CTUN.ThH)."""
    refs = {}
    if "MOT_THST_HOVER" in params:
        learn = params.get("MOT_HOVER_LEARN")
        if learn is not None and int(round(float(learn))) in (1, 2):
            # learning on: the logged parameter is the figure stored before this flight (learned on earlier flights,
            # another pack or payload); this flight's learned figure is CTUN.ThH, compared under its own name
            refs["MOT_THST_HOVER_at_boot"] = float(params["MOT_THST_HOVER"])
        else:
            refs["MOT_THST_HOVER"] = float(params["MOT_THST_HOVER"])
    for n in ("THR_MID", "TRIM_THROTTLE"):
        if n in params:
            refs[n] = float(old_throttle_to_demand(params, params[n]))
    return refs


def volt_ratio_series(raw: RawLog) -> None:
    """ArduPilot battery ratio V/MOT_BAT_VOLT_MAX from the voltage when MOTB is not logged."""
    if "volt_ratio" in raw.series:
        return
    vmax = raw.params.get("MOT_BAT_VOLT_MAX", raw.params.get("MOT_THST_BAT_MAX", 0.0)) or 0.0
    vmin = raw.params.get("MOT_BAT_VOLT_MIN", raw.params.get("MOT_THST_BAT_MIN", 0.0)) or 0.0
    bv = raw.series.get("battery_voltage")
    if vmax > 0 and bv is not None and bv.n > 1:
        r = np.clip(bv.v[:, 0], vmin, vmax) / vmax
        raw.series["volt_ratio"] = Series(bv.t, r.reshape(-1, 1), ("ratio",), bv.source + "/MOT_BAT_VOLT_MAX")
        raw.notes.append("battery compensation undone with measured voltage / MOT_BAT_VOLT_MAX (ArduPilot uses a "
                         "filtered resting-voltage estimate: approximate)")


def ardupilot_pwm_from_u(u: np.ndarray, params: Mapping[str, float]) -> np.ndarray:
    """ArduPilot motor PWM [us] (integers, shape of ``u``) from normalised commands ``u`` in [0, 1].

    ``params`` needs MOT_PWM_MIN/MAX, MOT_SPIN_MIN/MAX and MOT_THST_EXPO (see the module docstring).
    """
    u = np.asarray(u, dtype=float)
    a = thrust_curve_inverse(u * u, float(params["MOT_THST_EXPO"]))
    smin, smax = float(params["MOT_SPIN_MIN"]), float(params["MOT_SPIN_MAX"])
    pmin, pmax = float(params["MOT_PWM_MIN"]), float(params["MOT_PWM_MAX"])
    actuator = smin + (smax - smin) * a
    return np.rint(pmin + (pmax - pmin) * actuator).astype(np.int64)


def check_ardupilot_params(p: Mapping[str, float | int], what: str) -> None:
    pmin, pmax = float(p["MOT_PWM_MIN"]), float(p["MOT_PWM_MAX"])
    if not (500.0 <= pmin < pmax <= 2500.0):
        raise ConfigError(f"{what}: need 500 <= MOT_PWM_MIN < MOT_PWM_MAX <= 2500 us, got {pmin}, {pmax} "
                          "(0 means 'use RC3_MIN/MAX' in ArduPilot; give the values explicitly)")
    smin, smax = float(p["MOT_SPIN_MIN"]), float(p["MOT_SPIN_MAX"])
    if not (0.0 <= smin < smax <= 1.0):
        raise ConfigError(f"{what}: need 0 <= MOT_SPIN_MIN < MOT_SPIN_MAX <= 1, got {smin}, {smax}")
    e = float(p["MOT_THST_EXPO"])
    if not (0.0 <= e <= 1.0):
        raise ConfigError(f"{what}: MOT_THST_EXPO must be in [0, 1] for a monotonic thrust curve, got {e}")
    if float(p["MOT_BAT_VOLT_MAX"]) > 0.0:
        raise ConfigError(f"{what}: MOT_BAT_VOLT_MAX > 0 enables battery-voltage compensation, which the writer "
                          "does not model; leave it 0")


# ------------------------------------------------------------------------------------------------ motor matrix
def ardupilot_factors(layout: RotorLayout) -> np.ndarray:
    """ArduPilot's roll, pitch, yaw factors (3, n_rotors) in its own (FRD) sense, each row normalised to 0.5.

    Roll factor ~ the rotor's y to the left (a positive, right-side-down roll input raises the left rotors), pitch
    factor ~ its x forward (nose up raises the front rotors), yaw factor = minus quadflow's reaction-torque sign
    (a positive, clockwise yaw input raises the counter-clockwise rotors)."""
    A = layout.mixer_matrix()
    rows = [A[1], -A[2], -A[3]]
    return np.vstack([0.5 * r / np.max(np.abs(r)) for r in rows])


def ardupilot_mixer_inputs(layout: RotorLayout, thrust: np.ndarray) -> np.ndarray:
    """Throttle and the roll, pitch, yaw mixer inputs (N, 4; FRD sense as RATE.ROut/POut/YOut) that give the thrust
    fractions ``thrust`` (N, 4, motor order of ``layout``) through :func:`ardupilot_factors`: exact for a quad."""
    thrust = np.asarray(thrust, dtype=float)
    if thrust.ndim != 2 or thrust.shape[1] != 4 or len(layout.xy) != 4:
        raise ValueError(f"ardupilot_mixer_inputs needs a four-rotor layout and thrust of shape (N, 4), got "
                         f"{len(layout.xy)} rotors and {thrust.shape}")
    M = np.column_stack([np.ones(4), ardupilot_factors(layout).T])
    return np.linalg.solve(M, thrust.T).T
