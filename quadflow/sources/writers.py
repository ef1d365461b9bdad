"""Write a Flight as real autopilot log files: MAVLink ``.tlog``, PX4 ULog ``.ulg``, ArduPilot DataFlash ``.bin``.

These writers let quadflow produce logs from its own co-simulation (``logs/``, ``logs/make_samples.py``) so that
the log readers and the batch pipeline have files whose truth is known. Each writer is the exact inverse of the
firmware's documented conventions, so a reader written against the firmware reads the Flight back:

Frames (DESIGN.md §7)
    The model's world frame is z-up (North-West-Up for a log) and its body frame Front-Left-Up. The logs get
    NED / FRD: positions and velocities ``(x, -y, -z)``, body rates ``(p, -q, -r)``, ZYX Euler angles
    ``(phi, -theta, -psi)``; yaw is wrapped to [-pi, pi) (ATT.Yaw to [0, 360) deg) as the autopilots log it.
    PX4 quaternions are scalar-first ``(w, x, y, z)`` and rotate FRD body vectors into NED.

Commands (the paper's normalised command ``u`` in [0, 1], thrust ``F = b u^2``, thrust fraction ``T = u^2``)
    ArduPilot (tlog, DataFlash): ``a`` solves ``(1 - e) a + e a^2 = T`` with ``e = MOT_THST_EXPO`` (ArduPilot's
    ``apply_thrust_curve_and_volt_scaling`` with ``lift_max = 1``, battery compensation disabled by
    ``MOT_BAT_VOLT_MAX = 0``), then ``actuator = MOT_SPIN_MIN + (MOT_SPIN_MAX - MOT_SPIN_MIN) a`` and
    ``PWM = MOT_PWM_MIN + (MOT_PWM_MAX - MOT_PWM_MIN) actuator`` rounded to whole microseconds
    (``output_to_pwm``). The default ``MOT_THST_EXPO = 1`` (ArduPilot wiki, Motor Thrust Scaling: 0 is a
    completely linear curve, 1.0 very curved) makes thrust quadratic in ``a``, so ``a = u`` exactly: the reader's
    normalisation
    ``a = ((PWM - PWM_MIN)/(PWM_MAX - PWM_MIN) - SPIN_MIN)/(SPIN_MAX - SPIN_MIN)`` gives ``u`` back whether or
    not it applies the thrust curve. With another expo only a reader that applies the curve (``u = sqrt(T)``)
    reads ``u`` back.
    PX4 (ULog): ``actuator_motors.control[i]`` is the *normalised thrust* (uORB ``actuator_motors.msg``: "1 means
    maximum positive thrust"), so it holds ``T = u^2``; the output driver turns it into a signal with the
    inverse of ``rel_thrust = f s^2 + (1 - f) s`` (``f = THR_MDL_FAC``, PX4 ``FunctionMotors::updateValues``),
    and ``actuator_outputs.output[i] = PWM_MAIN_MIN + (PWM_MAIN_MAX - PWM_MAIN_MIN) s`` (whole microseconds).
    The default ``THR_MDL_FAC = 1`` gives ``s = u``. A reader therefore gets ``u = sqrt(control)`` from
    ``actuator_motors`` and ``u = (PWM - MIN)/(MAX - MIN)`` from ``actuator_outputs``.

Motor numbering
    The Flight's rotor layout must be one the autopilot has: ArduPilot quad X (FRAME_CLASS 1, FRAME_TYPE 1) or
    quad + (FRAME_TYPE 0); PX4 quad X (SYS_AUTOSTART 4001). Layouts are compared by geometry and spin
    direction, not by name (``PX4_QUAD_X`` and ``ARDUPILOT_QUAD_X`` are the same vehicle). The paper's '+'
    (1 front, 2 left, 3 rear, 4 right) is ArduPilot's quad + with other motor numbers; with
    ``remap_motors=True`` the writer renumbers the motors (paper 1, 2, 3, 4 -> ArduPilot motors 3, 2, 4, 1) and
    the log then describes an ArduPilot quad + whose reader gives ``u`` in ArduPilot's numbering. Without it,
    or for a layout no permutation matches, the writer raises :class:`~quadflow.errors.ConfigError`.

IMU
    The gyro is the body rate. The accelerometer is the specific force in FRD: the world acceleration over
    ``[t_k, t_k+1)`` from the velocity difference (the mean under the held command, as a delta-velocity IMU
    reports it), plus g upwards, rotated into the body with the attitude at ``t_k`` (so -9.81 m/s^2 on z in
    hover). Rotation during the interval makes it differ from the instantaneous value by at most about
    ``|w| dt |f|``.

What is written is ``flight.states`` (``values="states"``, the truth of a simulation, standing in for the
autopilot's estimate) or, with ``values="measured"``, each state replaced by its measurement channel where the
Flight has one. Every state must be available. Inputs must be normalised commands in [0, 1]: a rotor-speed
Flight has no PWM equivalent (ConfigError). Every message is written at every sample of the Flight except
status messages (heartbeat, system status, land detector, battery), written once a second and at the last sample.

Quantisation (what a round trip through a reader loses)
    float32 fields (MAVLink ATTITUDE/LOCAL_POSITION_NED/HIGHRES_IMU, DataFlash 'f', every ULog float): relative
    6e-8. PWM in whole microseconds: u to 0.5 / ((PWM_MAX - PWM_MIN)(SPIN_MAX - SPIN_MIN)) = 6.25e-4 with the
    ArduPilot defaults, 5e-4 for PX4 actuator_outputs (PX4 actuator_motors is float32: ~1e-8). DataFlash
    ATT/XKF1 angles in centidegrees: 0.005 deg = 8.7e-5 rad; POS Lat/Lng 1e-7 deg (~1 cm). MAVLink RAW_IMU:
    1 mG (9.8e-3 m/s^2, standard g 9.80665) and 1 mrad/s. Times: whole microseconds (MAVLink time_boot_ms whole
    milliseconds; MAVLink time_usec of SERVO_OUTPUT_RAW is uint32 and wraps after 71.6 min since boot, as on
    the vehicle).

Files are built in memory and then written atomically (temporary file in the target folder, then
``os.replace``): a failed write leaves nothing behind. Output is deterministic (no wall clock): the same Flight
gives the same bytes. Every file says in its own text messages that quadflow wrote it from a simulation.
"""

from __future__ import annotations

import itertools
import math
import os
import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._atomic import atomic_write_bytes
from ..errors import ConfigError
from ..flight import Flight
from ..frames import NED_TO_ZUP_SIGN, rotation_zyx, vec_ned_to_zup
from ..model import GRAVITY, STATE_NAMES, QuadModel
from ..params import ARDUPILOT_QUAD_PLUS, ARDUPILOT_QUAD_X, PX4_QUAD_X, RotorLayout

__all__ = [
    "ARDUPILOT_DEFAULTS", "PX4_DEFAULTS", "write_dataflash", "write_tlog", "write_ulog",
    "ardupilot_pwm_from_u", "px4_thrust_from_u", "px4_pwm_from_u", "euler_to_quaternion",
]

DEFAULT_EPOCH_S = 1767225600.0
"""Wall-clock time of boot written into tlog timestamps: 2026-01-01T00:00:00Z (fixed: files are reproducible)."""

DEFAULT_BOOT_TIME_S = 10.0
"""Autopilot time since boot of the Flight's first sample [s]."""

_SHORT_NOTE = "quadflow simulation: not a real vehicle"
"""Text of the STATUSTEXT (at most 50 characters) that marks a tlog as written by quadflow."""

STANDARD_G = 9.80665
"""[m/s^2] per g in MAVLink's mG fields (ArduPilot's GRAVITY_MSS); the model's own gravity is GRAVITY = 9.81."""

STATUS_PERIOD_S = 1.0
"""Period of heartbeat / status messages [s]."""

NOMINAL_BATTERY_V = 15.2
"""Battery voltage written where the Flight has no ``battery_voltage`` measurement (a constant, not simulated)."""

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

_PARAM_NAME = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")

# ArduCopter GUIDED; PX4 OFFBOARD (main mode 6 -> custom_mode bits 16..23; nav_state 14).
_ARDUCOPTER_MODE = 4
_PX4_MAIN_MODE_OFFBOARD = 6
_PX4_NAV_STATE_OFFBOARD = 14


# ====================================================================== conversions (public, documented)
def _thrust_curve_inverse(thrust: np.ndarray, expo: float) -> np.ndarray:
    """Signal ``a`` in [0, 1] with ``(1 - expo) a + expo a^2 = thrust`` (ArduPilot and PX4 share this curve)."""
    thrust = np.asarray(thrust, dtype=float)
    if abs(expo) < 1e-9:
        return thrust.copy()
    disc = (1.0 - expo) ** 2 + 4.0 * expo * thrust
    return ((expo - 1.0) + np.sqrt(np.maximum(disc, 0.0))) / (2.0 * expo)


def ardupilot_pwm_from_u(u: np.ndarray, params: Mapping[str, float]) -> np.ndarray:
    """ArduPilot motor PWM [us] (integers, shape of ``u``) from normalised commands ``u`` in [0, 1].

    ``params`` needs MOT_PWM_MIN/MAX, MOT_SPIN_MIN/MAX and MOT_THST_EXPO (see the module docstring).
    """
    u = np.asarray(u, dtype=float)
    a = _thrust_curve_inverse(u * u, float(params["MOT_THST_EXPO"]))
    smin, smax = float(params["MOT_SPIN_MIN"]), float(params["MOT_SPIN_MAX"])
    pmin, pmax = float(params["MOT_PWM_MIN"]), float(params["MOT_PWM_MAX"])
    actuator = smin + (smax - smin) * a
    return np.rint(pmin + (pmax - pmin) * actuator).astype(np.int64)


def px4_thrust_from_u(u: np.ndarray) -> np.ndarray:
    """PX4 ``actuator_motors.control`` (normalised thrust in [0, 1]) from normalised commands: ``u**2``."""
    u = np.asarray(u, dtype=float)
    return u * u


def px4_pwm_from_u(u: np.ndarray, params: Mapping[str, float | int]) -> np.ndarray:
    """PX4 ``actuator_outputs`` PWM [us] (integer-valued) from normalised commands, via THR_MDL_FAC and
    PWM_MAIN_MIN/MAX (see the module docstring)."""
    s = _thrust_curve_inverse(px4_thrust_from_u(u), float(params["THR_MDL_FAC"]))
    pmin, pmax = float(params["PWM_MAIN_MIN"]), float(params["PWM_MAIN_MAX"])
    return np.rint(pmin + (pmax - pmin) * s).astype(np.int64)


def euler_to_quaternion(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Scalar-first unit quaternions (N, 4) of the ZYX rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` (body to world)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.stack([cr * cp * cy + sr * sp * sy,
                     sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy], axis=-1)


def _wrap_pi(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a, dtype=float) + math.pi) % (2.0 * math.pi) - math.pi


# ====================================================================== preparing a flight
@dataclass(frozen=True)
class _Frame:
    """An autopilot airframe the writers know: its own motor numbering and identifying parameters."""

    label: str
    layout: RotorLayout
    params: Mapping[str, float | int]
    text: str


_ARDUPILOT_FRAMES = (
    _Frame("ArduPilot quad X", ARDUPILOT_QUAD_X, {"FRAME_CLASS": 1.0, "FRAME_TYPE": 1.0}, "QUAD/X"),
    _Frame("ArduPilot quad +", ARDUPILOT_QUAD_PLUS, {"FRAME_CLASS": 1.0, "FRAME_TYPE": 0.0}, "QUAD/PLUS"),
)
_PX4_FRAMES = (_Frame("PX4 quad X (SYS_AUTOSTART 4001)", PX4_QUAD_X, {"SYS_AUTOSTART": 4001}, "quad_x"),)


def _same_rotor(a: tuple[float, float], sa: int, b: tuple[float, float], sb: int) -> bool:
    return sa == sb and abs(a[0] - b[0]) < 1e-6 and abs(a[1] - b[1]) < 1e-6


def _match_frame(layout: RotorLayout, frames: tuple[_Frame, ...], remap: bool,
                 what: str) -> tuple[_Frame, tuple[int, ...]]:
    """The frame and permutation ``perm`` with autopilot motor ``j`` = Flight rotor ``perm[j]``."""
    for fr in frames:
        ident = tuple(range(4))
        if all(_same_rotor(layout.xy[i], layout.yaw_sign[i], fr.layout.xy[i], fr.layout.yaw_sign[i]) for i in ident):
            return fr, ident
    for fr in frames:
        for perm in itertools.permutations(range(4)):
            if all(_same_rotor(layout.xy[perm[j]], layout.yaw_sign[perm[j]], fr.layout.xy[j], fr.layout.yaw_sign[j])
                   for j in range(4)):
                if remap:
                    return fr, tuple(perm)
                motors = ", ".join(f"{perm[j] + 1}->{j + 1}" for j in range(4))
                raise ConfigError(
                    f"{what}: the Flight's rotor layout {layout.name!r} is {fr.label} with other motor numbers "
                    f"(Flight rotor -> autopilot motor: {motors}); pass remap_motors=True to write it renumbered "
                    "as that frame, or fly the simulation with the autopilot's own layout")
    supported = ", ".join(f"{fr.label} ({fr.layout.name})" for fr in frames)
    raise ConfigError(f"{what}: the Flight's rotor layout {layout.name!r} (xy/d {layout.xy}, yaw_sign "
                      f"{layout.yaw_sign}) has no equivalent in this format; supported: {supported}")


@dataclass(frozen=True)
class _Track:
    """The Flight in the autopilot's conventions, one row per sample."""

    t_us: np.ndarray  # (N,) int64, time since boot [us]
    pos: np.ndarray  # (N, 3) NED [m]
    vel: np.ndarray  # (N, 3) NED [m/s]
    euler: np.ndarray  # (N, 3) roll, pitch, yaw [rad], NED/FRD, yaw in [-pi, pi)
    rates: np.ndarray  # (N, 3) FRD body rates [rad/s]
    acc: np.ndarray  # (N, 3) FRD specific force [m/s^2] (what an accelerometer reads: -g on z at rest)
    u: np.ndarray  # (N, 4) normalised commands in autopilot motor order
    thrust: np.ndarray  # (N,) mean thrust fraction sum(u^2)/4
    hover_thrust: float  # thrust fraction per rotor at hover: m g / (n b) from true params, else mean(u^2)
    status_idx: np.ndarray  # sample indices that get status messages
    voltage: np.ndarray  # (N,) [V]
    note: str


def _specific_force_frd(t: np.ndarray, v: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Accelerometer reading (N, 3) [m/s^2] in body FRD from z-up world velocities ``v`` (N, 3) [m/s] and ZYX
    Euler angles ``e`` (N, 3) [rad] (model convention).

    The world acceleration over ``[t_k, t_{k+1})`` is ``(v[k+1] - v[k]) / dt`` (the mean under the held command
    u_k, as a delta-velocity IMU reports it; the last sample repeats the one before); the specific force
    ``a + g e3`` is rotated into the body with the attitude at ``t_k`` and flipped FLU -> FRD.
    """
    n = t.shape[0]
    a = np.zeros((n, 3))
    if n > 1:
        a[:-1] = np.diff(v, axis=0) / np.diff(t)[:, None]
        a[-1] = a[-2]
    f_world = a + np.array([0.0, 0.0, GRAVITY])
    R = rotation_zyx(e[:, 0], e[:, 1], e[:, 2])  # (N, 3, 3) body -> world
    b = (R * f_world[:, :, None]).sum(axis=1)  # R^T f
    return vec_ned_to_zup(b)  # FLU -> FRD


def _check_path(path: str | os.PathLike[str], suffixes: tuple[str, ...], what: str) -> Path:
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise ConfigError(f"{what}: path {str(p)!r} must end in {' or '.join(suffixes)} (pymavlink and most log "
                          "tools pick the format by the file extension)")
    if p.is_dir():
        raise ConfigError(f"{what}: path {str(p)!r} is a directory")
    return p


def _prepare(flight: Flight, values: str, boot_time_s: float, what: str) -> _Track:
    """Validate ``flight`` for a log writer and convert it to the autopilot frames (commands in Flight order)."""
    if not isinstance(flight, Flight):
        raise ConfigError(f"{what}: flight must be a quadflow Flight, got {type(flight).__name__}")
    m = flight.meta
    if m.input_kind != "normalized":
        raise ConfigError(f"{what}: the Flight's inputs are {m.input_kind!r}; PWM and motor-output logs carry "
                          "normalised commands in [0, 1] only (input_kind='normalized')")
    if values not in ("states", "measured"):
        raise ConfigError(f"{what}: values must be 'states' or 'measured', got {values!r}")
    if not (math.isfinite(boot_time_s) and boot_time_s >= 0.0):
        raise ConfigError(f"{what}: boot_time_s must be finite and >= 0, got {boot_time_s!r}")
    u = flight.U
    bad = np.argwhere((u < 0.0) | (u > 1.0))
    if bad.size:
        r, c = bad[0]
        raise ConfigError(f"{what}: input u{c + 1} = {float(u[r, c])!r} at t = {float(flight.t[r])} s is outside "
                          "[0, 1]; a motor output log cannot carry it (saturate the commands first)")
    st = flight.states
    meas = flight.measurements
    cols = {}
    missing = []
    for c in STATE_NAMES:
        if values == "measured" and c in meas.columns:
            col = meas[c].to_numpy(dtype=float)
            if np.any(~np.isfinite(col)):
                raise ConfigError(f"{what}: measurement {c!r} holds NaN; a log sample needs a value")
            cols[c] = col
        else:
            col = st[c].to_numpy(dtype=float)
            if np.all(np.isnan(col)):
                missing.append(c)
            cols[c] = col
    if missing:
        raise ConfigError(f"{what}: the Flight lacks states {missing}; a log needs all of {list(STATE_NAMES)}")
    t = flight.t
    t_us = np.rint((boot_time_s + (t - t[0])) * 1e6).astype(np.int64)
    s_zup = np.column_stack([cols[c] for c in STATE_NAMES])
    s_ned = s_zup * NED_TO_ZUP_SIGN  # z-up/FLU -> NED/FRD (the flip is its own inverse)
    pos, vel, euler, rates = s_ned[:, 0:3], s_ned[:, 3:6], s_ned[:, 6:9].copy(), s_ned[:, 9:12]
    euler[:, 2] = _wrap_pi(euler[:, 2])
    acc = _specific_force_frd(t, s_zup[:, 3:6], s_zup[:, 6:9])
    thrust = np.mean(u * u, axis=1)
    tp = m.true_params
    if tp is not None:
        hover = QuadModel(m.layout).hover_command(tp.groups()) ** 2  # m g / (n b)
    else:
        hover = float(np.mean(thrust))
    if "battery_voltage" in meas.columns and np.all(np.isfinite(meas["battery_voltage"].to_numpy())):
        volt = meas["battery_voltage"].to_numpy(dtype=float)
    else:
        volt = np.full(flight.n, NOMINAL_BATTERY_V)
    tt = t - t[0]
    k = np.floor(tt / STATUS_PERIOD_S + 1e-9).astype(np.int64)
    first = np.flatnonzero(np.r_[True, np.diff(k) > 0])
    status_idx = np.unique(np.r_[first, flight.n - 1])
    src = m.source_file or m.mission or "in-memory"
    note = f"quadflow simulated flight, not a real vehicle ({m.source_kind}: {src})"
    track = _Track(t_us=t_us, pos=pos, vel=vel, euler=euler, rates=rates, acc=acc, u=u, thrust=thrust,
                   hover_thrust=float(hover), status_idx=status_idx, voltage=volt,
                   note=note[:120])
    return track


def _merge_params(defaults: Mapping[str, float | int], per_flight: Mapping[str, float | int],
                  user: Mapping[str, float | int] | None, what: str) -> dict[str, float | int]:
    out: dict[str, float | int] = {**defaults, **per_flight}
    for name, v in (user or {}).items():
        if not isinstance(name, str) or not _PARAM_NAME.match(name):
            raise ConfigError(f"{what}: parameter name {name!r} is not an autopilot parameter name "
                              "(upper case, digits and '_', at most 16 characters)")
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
            raise ConfigError(f"{what}: parameter {name} must be a finite number, got {v!r}")
        out[name] = int(v) if isinstance(v, (int, np.integer)) else float(v)
    return out


def _check_ardupilot_params(p: Mapping[str, float | int], what: str) -> None:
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


def _px4_int_params(p: dict[str, float | int], what: str) -> None:
    """PX4's int32 parameters stay int32 when overridden with a float (PWM_MAIN_MIN=1100.0 -> 1100)."""
    for name, default in PX4_DEFAULTS.items():
        v = p[name]
        if isinstance(default, int) and not isinstance(v, int):
            if float(v) != round(float(v)):
                raise ConfigError(f"{what}: PX4 parameter {name} is an int32, got {v!r}")
            p[name] = int(round(float(v)))


def _check_px4_params(p: Mapping[str, float | int], what: str) -> None:
    pmin, pmax = float(p["PWM_MAIN_MIN"]), float(p["PWM_MAIN_MAX"])
    if not (500.0 <= pmin < pmax <= 2500.0):
        raise ConfigError(f"{what}: need 500 <= PWM_MAIN_MIN < PWM_MAIN_MAX <= 2500 us, got {pmin}, {pmax}")
    f = float(p["THR_MDL_FAC"])
    if not (0.0 <= f <= 1.0):
        raise ConfigError(f"{what}: THR_MDL_FAC must be in [0, 1] (PX4's range), got {f}")


def _i16(x: np.ndarray, what: str, field: str) -> np.ndarray:
    v = np.rint(x).astype(np.int64)
    if np.any(v < -32768) or np.any(v > 32767):
        raise ConfigError(f"{what}: {field} exceeds the int16 range of its log field")
    return v


# ====================================================================== MAVLink .tlog
def write_tlog(
    flight: Flight,
    path: str | os.PathLike[str],
    *,
    autopilot: str = "ardupilot",
    params: Mapping[str, float | int] | None = None,
    remap_motors: bool = False,
    values: str = "states",
    boot_time_s: float = DEFAULT_BOOT_TIME_S,
    epoch_s: float = DEFAULT_EPOCH_S,
) -> Path:
    """Write ``flight`` as a MAVLink 2 telemetry log (``.tlog``, ardupilotmega dialect) and return its path.

    A tlog is a sequence of records ``[uint64 big-endian: microseconds since the Unix epoch][MAVLink packet]``.
    Messages (system 1, component 1):

    - HEARTBEAT (type QUADROTOR, autopilot ARDUPILOTMEGA or PX4, base_mode CUSTOM_MODE_ENABLED | SAFETY_ARMED
      | STABILIZE | GUIDED, custom_mode GUIDED / OFFBOARD, state ACTIVE), SYS_STATUS (battery voltage [mV]),
      EXTENDED_SYS_STATE (landed_state IN_AIR): once a second and at the last sample;
    - STATUSTEXT saying quadflow wrote the file from a simulation; PARAM_VALUE for every parameter (ArduPilot:
      value cast to float; PX4: int32 parameters byte-wise in the float field, as PX4 sends them);
    - ATTITUDE (roll, pitch, yaw [rad] NED/FRD, body rates [rad/s] FRD; time_boot_ms), LOCAL_POSITION_NED
      (x, y, z [m], vx, vy, vz [m/s]), SERVO_OUTPUT_RAW (servo1..4 PWM [us], time_usec), and the IMU (FRD
      gyro = body rates, accelerometer = specific force, see below): ArduPilot RAW_IMU (scaled as ArduPilot
      sends it: mG and mrad/s, int16), PX4 HIGHRES_IMU (m/s^2, rad/s, float32): every sample.

    Parameters
    ----------
    flight
        Normalised-command Flight with all 12 states (see the module docstring for the conventions).
    path
        Output file, ending in ``.tlog``. Written atomically.
    autopilot
        "ardupilot" (parameters :data:`ARDUPILOT_DEFAULTS` + FRAME_CLASS/FRAME_TYPE + MOT_THST_HOVER; quad X or
        quad +; MOT_THST_HOVER, like MPC_THR_HOVER, is the hover thrust fraction per rotor ``m g / (4 b)`` from
        ``meta.true_params`` when known, else the flight's mean thrust fraction ``mean(u^2)``) or "px4" (:data:`PX4_DEFAULTS` + MPC_THR_HOVER; quad X only; SERVO_OUTPUT_RAW from
        PWM_MAIN_MIN/MAX through THR_MDL_FAC).
    params
        Parameters to add or override (names as the autopilot spells them). The PWM conversion uses the merged
        values; a combination the writer cannot invert raises ConfigError.
    remap_motors
        Allow renumbering the motors when the Flight's layout is a supported frame with other motor numbers
        (the paper's '+' written as ArduPilot quad +).
    values
        "states" or "measured" (see the module docstring).
    boot_time_s
        Autopilot time since boot of the first sample [s] (time_boot_ms, time_usec).
    epoch_s
        Unix time of boot [s] for the record timestamps (fixed default so files are reproducible).

    Raises
    ------
    ConfigError
        Rotor-speed inputs, commands outside [0, 1], missing states, an unsupported layout, bad parameters,
        a path not ending in ``.tlog``.
    """
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    what = f"write_tlog({str(path)!r})"
    p = _check_path(path, (".tlog",), what)
    if autopilot not in ("ardupilot", "px4"):
        raise ConfigError(f"{what}: autopilot must be 'ardupilot' or 'px4', got {autopilot!r}")
    if not (math.isfinite(epoch_s) and epoch_s >= 0):
        raise ConfigError(f"{what}: epoch_s must be finite and >= 0, got {epoch_s!r}")
    tr = _prepare(flight, values, boot_time_s, what)
    if autopilot == "ardupilot":
        frame, perm = _match_frame(flight.meta.layout, _ARDUPILOT_FRAMES, remap_motors, what)
        prm = _merge_params(ARDUPILOT_DEFAULTS, {**frame.params, "MOT_THST_HOVER": tr.hover_thrust}, params, what)
        _check_ardupilot_params(prm, what)
        pwm = ardupilot_pwm_from_u(tr.u[:, perm], prm)
        ap_id = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        custom_mode = _ARDUCOPTER_MODE
    else:
        frame, perm = _match_frame(flight.meta.layout, _PX4_FRAMES, remap_motors, what)
        prm = _merge_params(PX4_DEFAULTS, {**frame.params, "MPC_THR_HOVER": tr.hover_thrust}, params, what)
        _px4_int_params(prm, what)
        _check_px4_params(prm, what)
        pwm = px4_pwm_from_u(tr.u[:, perm], prm)
        ap_id = mavlink.MAV_AUTOPILOT_PX4
        custom_mode = _PX4_MAIN_MODE_OFFBOARD << 16
    if np.any(pwm < 0) or np.any(pwm > 65534):
        raise ConfigError(f"{what}: PWM values outside uint16 range")

    acc_mg = _i16(tr.acc / STANDARD_G * 1000.0, what, "RAW_IMU acceleration [mG]")
    gyro_mrad = _i16(tr.rates * 1000.0, what, "RAW_IMU rate [mrad/s]")
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out = bytearray()
    epoch_us = int(round(epoch_s * 1e6))

    def emit(t_us: int, msg: object) -> None:
        buf = msg.pack(mav)  # type: ignore[attr-defined]
        mav.seq = (mav.seq + 1) % 256
        out.extend(struct.pack(">Q", epoch_us + int(t_us)))
        out.extend(buf)

    base_mode = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
                 | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED)
    status = set(tr.status_idx.tolist())
    names = sorted(prm)
    for k in range(flight.n):
        tu = int(tr.t_us[k])
        tms = int(round(tu / 1000.0))
        if k in status:
            emit(tu, mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, ap_id, base_mode, custom_mode,
                                          mavlink.MAV_STATE_ACTIVE))
            emit(tu, mav.sys_status_encode(0, 0, 0, 0, int(round(tr.voltage[k] * 1000.0)), -1, -1,
                                           0, 0, 0, 0, 0, 0))
            emit(tu, mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                   mavlink.MAV_LANDED_STATE_IN_AIR))
        if k == 0:
            emit(tu, mav.statustext_encode(mavlink.MAV_SEVERITY_INFO, _SHORT_NOTE.encode("ascii")))
            emit(tu, mav.statustext_encode(mavlink.MAV_SEVERITY_INFO, f"Frame: {frame.text}".encode("ascii")))
            for i, name in enumerate(names):
                v = prm[name]
                if autopilot == "px4" and isinstance(v, int):
                    fv = struct.unpack("<f", struct.pack("<i", v))[0]
                    ptype = mavlink.MAV_PARAM_TYPE_INT32
                else:
                    fv = float(v)
                    ptype = mavlink.MAV_PARAM_TYPE_REAL32
                emit(tu, mav.param_value_encode(name.encode("ascii"), fv, ptype, len(names), i))
        r, pch, y = tr.euler[k]
        p_, q_, r_ = tr.rates[k]
        emit(tu, mav.attitude_encode(tms, float(r), float(pch), float(y), float(p_), float(q_), float(r_)))
        x, yy, z = tr.pos[k]
        vx, vy, vz = tr.vel[k]
        emit(tu, mav.local_position_ned_encode(tms, float(x), float(yy), float(z), float(vx), float(vy), float(vz)))
        s = [int(v) for v in pwm[k]]
        emit(tu, mav.servo_output_raw_encode(tu % (1 << 32), 0, s[0], s[1], s[2], s[3], 0, 0, 0, 0))
        if autopilot == "ardupilot":
            emit(tu, mav.raw_imu_encode(tu, *[int(v) for v in acc_mg[k]], *[int(v) for v in gyro_mrad[k]], 0, 0, 0,
                                        0, 0))
        else:
            emit(tu, mav.highres_imu_encode(tu, *[float(v) for v in tr.acc[k]], *[float(v) for v in tr.rates[k]],
                                            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0b111111, 0))
    return atomic_write_bytes(p, bytes(out))


# ====================================================================== ArduPilot DataFlash .bin
# name: (type id, format chars, columns) -- the definitions of ArduCopter 3.6 (dataflash-sample-1.bin's FMTs).
_DF_MESSAGES: dict[str, tuple[int, str, str]] = {
    "PARM": (129, "QNf", "TimeUS,Name,Value"),
    "MSG": (134, "QZ", "TimeUS,Message"),
    "RCOU": (136, "QHHHHHHHHHHHHHH", "TimeUS,C1,C2,C3,C4,C5,C6,C7,C8,C9,C10,C11,C12,C13,C14"),
    "ATT": (163, "QccccCCCC", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw"),
    "BAT": (164, "Qfffffcf", "TimeUS,Volt,VoltR,Curr,CurrTot,EnrgTot,Temp,Res"),
    "MODE": (171, "QMBB", "TimeUS,Mode,ModeNum,Rsn"),
    "EV": (4, "QB", "TimeUS,Id"),
    "CTUN": (2, "Qffffffefcfhh", "TimeUS,ThI,ABst,ThO,ThH,DAlt,Alt,BAlt,DSAlt,SAlt,TAlt,DCRt,CRt"),
    "POS": (182, "QLLfff", "TimeUS,Lat,Lng,Alt,RelHomeAlt,RelOriginAlt"),
    "ORGN": (193, "QBLLe", "TimeUS,Type,Lat,Lng,Alt"),
    "XKF1": (76, "QccCfffffffccce", "TimeUS,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH"),
    "RATE": (216, "Qffffffffffff", "TimeUS,RDes,R,ROut,PDes,P,POut,YDes,Y,YOut,ADes,A,AOut"),
    "IMU": (133, "QffffffIIfBBHH", "TimeUS,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz"),
}
_DF_STRUCT = {"b": "b", "B": "B", "h": "h", "H": "H", "i": "i", "I": "I", "f": "f", "d": "d", "n": "4s",
              "N": "16s", "Z": "64s", "c": "h", "C": "H", "e": "i", "E": "I", "L": "i", "M": "b", "q": "q",
              "Q": "Q"}
_DF_HEAD = b"\xa3\x95"
_EV_ARMED = 10
_EARTH_RADIUS_M = 6378137.0


def _df_struct(fmt: str) -> struct.Struct:
    return struct.Struct("<" + "".join(_DF_STRUCT[c] for c in fmt))


def write_dataflash(
    flight: Flight,
    path: str | os.PathLike[str],
    *,
    params: Mapping[str, float | int] | None = None,
    remap_motors: bool = False,
    values: str = "states",
    boot_time_s: float = DEFAULT_BOOT_TIME_S,
    origin: tuple[float, float, float] = (52.0, 5.0, 10.0),
    message_rates: Mapping[str, float] | None = None,
) -> Path:
    """Write ``flight`` as an ArduPilot DataFlash binary log (``.bin``, ArduCopter 3.6 message definitions).

    The file is FMT messages (one per type, 0xA3 0x95 header, type 128) and then, all with ``TimeUS`` [us since
    boot]: MSG (quadflow note, "Frame: QUAD/X"), PARM for every parameter, MODE (GUIDED), EV (ARMED), ORGN;
    at every sample ATT (Roll, Pitch [cdeg int16 -> deg], Yaw [cdeg uint16, 0..360 deg]), RATE (R, P, Y body
    rates [deg/s] float, A vertical acceleration [cm/s^2] up), XKF1 (Roll/Pitch/Yaw as ATT; VN, VE, VD [m/s],
    PN, PE, PD [m] NED float; dPD, GX..GZ, OH 0), POS (Lat/Lng [1e-7 deg int32] of the NED position about
    ``origin`` on a flat earth, Alt [m] AMSL, RelHomeAlt/RelOriginAlt [m] up), RCOU (C1..C4 PWM [us],
    C5..C14 0), CTUN (ThO = mean thrust fraction, ThH = MOT_THST_HOVER, Alt [m] up, CRt [cm/s] up), IMU
    (GyrX..Z body rates [rad/s], AccX..Z specific force [m/s^2], FRD, float); BAT once a second. Fields
    quadflow has no value for (desired attitudes and rates, controller outputs) are 0.

    Parameters are those of :func:`write_tlog` with ``autopilot="ardupilot"``; ``origin`` is
    (latitude [deg], longitude [deg], altitude AMSL [m]) of the NED origin. ``message_rates`` (optional) logs
    the named messages (ATT, RATE, XKF1, POS, RCOU, IMU, CTUN) at a lower rate [Hz] than the Flight's, as real
    logs do (e.g. ``{"RCOU": 50, "ATT": 50}``): every ``round(rate_flight / rate)``-th sample. Returns the path.

    Raises
    ------
    ConfigError
        As :func:`write_tlog`; also a path not ending in ``.bin`` or a value overflowing its int16 field.
    """
    what = f"write_dataflash({str(path)!r})"
    p = _check_path(path, (".bin",), what)
    lat0, lon0, alt0 = (float(v) for v in origin)
    if not (-85.0 <= lat0 <= 85.0 and -180.0 <= lon0 <= 180.0 and math.isfinite(alt0)):
        raise ConfigError(f"{what}: origin must be (lat in [-85, 85], lon in [-180, 180], finite alt), got {origin}")
    tr = _prepare(flight, values, boot_time_s, what)
    frame, perm = _match_frame(flight.meta.layout, _ARDUPILOT_FRAMES, remap_motors, what)
    prm = _merge_params(ARDUPILOT_DEFAULTS, {**frame.params, "MOT_THST_HOVER": tr.hover_thrust}, params, what)
    _check_ardupilot_params(prm, what)
    pwm = ardupilot_pwm_from_u(tr.u[:, perm], prm)
    if np.any(pwm < 0) or np.any(pwm > 65535):
        raise ConfigError(f"{what}: PWM values outside uint16 range")

    structs = {name: _df_struct(fmt) for name, (_, fmt, _) in _DF_MESSAGES.items()}
    out = bytearray()
    fmt_struct = struct.Struct("<BB4s16s64s")
    out += _DF_HEAD + bytes([128]) + fmt_struct.pack(128, 89, b"FMT", b"BBnNZ", b"Type,Length,Name,Format,Columns")
    for name, (tid, fmt, cols) in _DF_MESSAGES.items():
        length = 3 + structs[name].size
        out += _DF_HEAD + bytes([128]) + fmt_struct.pack(tid, length, name.encode(), fmt.encode(), cols.encode())

    def emit(name: str, *vals: object) -> None:
        out.extend(_DF_HEAD)
        out.append(_DF_MESSAGES[name][0])
        out.extend(structs[name].pack(*vals))

    n = flight.n
    deg = 180.0 / math.pi
    roll_c = _i16(tr.euler[:, 0] * deg * 100.0, what, "ATT.Roll")
    pitch_c = _i16(tr.euler[:, 1] * deg * 100.0, what, "ATT.Pitch")
    yaw_c = np.rint(np.mod(tr.euler[:, 2] * deg, 360.0) * 100.0).astype(np.int64) % 36000
    rates_d = tr.rates * deg
    up = -tr.pos[:, 2]
    vz_up = -tr.vel[:, 2]
    acc_up = np.gradient(vz_up, flight.t) * 100.0 if n > 2 else np.zeros(n)
    crt = _i16(vz_up * 100.0, what, "CTUN.CRt")
    lat = lat0 + tr.pos[:, 0] / _EARTH_RADIUS_M * deg
    lon = lon0 + tr.pos[:, 1] / (_EARTH_RADIUS_M * math.cos(math.radians(lat0))) * deg
    lat_i = np.rint(lat * 1e7).astype(np.int64)
    lon_i = np.rint(lon * 1e7).astype(np.int64)
    status = set(tr.status_idx.tolist())
    imu_hz = int(round(min(flight.meta.sample_rate, 65535.0)))

    fs = float(flight.meta.sample_rate)
    every = {}
    for name, hz in (message_rates or {}).items():
        if name not in _DF_MESSAGES or not (isinstance(hz, (int, float)) and math.isfinite(hz) and hz > 0):
            raise ConfigError(f"{what}: message_rates needs known message names and rates > 0 Hz, got {name}={hz!r}")
        every[name] = max(1, int(round(fs / float(hz))))

    def due(name: str, k: int) -> bool:
        return k % every.get(name, 1) == 0

    t0 = int(tr.t_us[0])
    emit("MSG", t0, tr.note[:64].encode("ascii", "replace"))
    emit("MSG", t0, f"Frame: {frame.text}".encode("ascii"))
    for name in sorted(prm):
        emit("PARM", t0, name.encode("ascii"), float(prm[name]))
    emit("MODE", t0, _ARDUCOPTER_MODE, _ARDUCOPTER_MODE, 0)
    emit("EV", t0, _EV_ARMED)
    emit("ORGN", t0, 0, int(round(lat0 * 1e7)), int(round(lon0 * 1e7)), int(round(alt0 * 100.0)))
    for k in range(n):
        tu = int(tr.t_us[k])
        if k in status:
            emit("BAT", tu, float(tr.voltage[k]), float(tr.voltage[k]), 0.0, 0.0, 0.0, 2500, 0.0)
        if due("ATT", k):
            emit("ATT", tu, 0, int(roll_c[k]), 0, int(pitch_c[k]), 0, int(yaw_c[k]), 0, 0)
        if due("RATE", k):
            emit("RATE", tu, 0.0, float(rates_d[k, 0]), 0.0, 0.0, float(rates_d[k, 1]), 0.0, 0.0, float(rates_d[k, 2]),
                 0.0, 0.0, float(acc_up[k]), 0.0)
        if due("XKF1", k):
            emit("XKF1", tu, int(roll_c[k]), int(pitch_c[k]), int(yaw_c[k]),
                 float(tr.vel[k, 0]), float(tr.vel[k, 1]), float(tr.vel[k, 2]), 0.0,
                 float(tr.pos[k, 0]), float(tr.pos[k, 1]), float(tr.pos[k, 2]), 0, 0, 0, 0)
        if due("POS", k):
            emit("POS", tu, int(lat_i[k]), int(lon_i[k]), float(alt0 + up[k]), float(up[k]), float(up[k]))
        if due("RCOU", k):
            emit("RCOU", tu, *[int(v) for v in pwm[k]], *([0] * 10))
        if due("IMU", k):
            emit("IMU", tu, *[float(v) for v in tr.rates[k]], *[float(v) for v in tr.acc[k]], 0, 0, 25.0, 1, 1,
                 imu_hz, imu_hz)
        if due("CTUN", k):
            emit("CTUN", tu, float(tr.thrust[k]), 0.0, float(tr.thrust[k]), float(tr.hover_thrust), float(up[k]),
                 float(up[k]), int(round(up[k] * 100.0)), 0.0, 0, 0.0, 0, int(crt[k]))
    return atomic_write_bytes(p, bytes(out))


# ====================================================================== PX4 ULog .ulg
_ULOG_MAGIC = b"ULog\x01\x12\x35"
_ULOG_TYPES = {"uint8_t": "B", "int8_t": "b", "uint16_t": "H", "int16_t": "h", "uint32_t": "I", "int32_t": "i",
               "uint64_t": "Q", "int64_t": "q", "float": "f", "double": "d", "bool": "?", "char": "c"}

# Field lists follow the uORB definitions of PX4 v1.14 (a subset: the fields a reader needs).
_ULOG_TOPICS: dict[str, tuple[tuple[str, str], ...]] = {
    "vehicle_attitude": (("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float[4]", "q"),
                         ("float[4]", "delta_q_reset"), ("uint8_t", "quat_reset_counter")),
    "vehicle_angular_velocity": (("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float[3]", "xyz"),
                                 ("float[3]", "xyz_derivative")),
    "vehicle_local_position": (("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("bool", "xy_valid"),
                               ("bool", "z_valid"), ("bool", "v_xy_valid"), ("bool", "v_z_valid"), ("float", "x"),
                               ("float", "y"), ("float", "z"), ("float", "vx"), ("float", "vy"), ("float", "vz"),
                               ("float", "z_deriv"), ("float", "ax"), ("float", "ay"), ("float", "az"),
                               ("float", "heading")),
    "actuator_motors": (("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
                        ("uint16_t", "reversible_flags"), ("float[12]", "control")),
    "actuator_outputs": (("uint64_t", "timestamp"), ("uint32_t", "noutputs"), ("float[16]", "output")),
    "vehicle_land_detected": (("uint64_t", "timestamp"), ("bool", "freefall"), ("bool", "ground_contact"),
                              ("bool", "maybe_landed"), ("bool", "landed"), ("bool", "in_ground_effect")),
    "vehicle_status": (("uint64_t", "timestamp"), ("uint64_t", "armed_time"), ("uint64_t", "takeoff_time"),
                       ("uint8_t", "arming_state"), ("uint8_t", "nav_state"), ("uint8_t", "vehicle_type"),
                       ("bool", "failsafe")),
    "hover_thrust_estimate": (("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
                              ("float", "hover_thrust"), ("float", "hover_thrust_var"), ("bool", "valid")),
    "sensor_combined": (("uint64_t", "timestamp"), ("float[3]", "gyro_rad"), ("uint32_t", "gyro_integral_dt"),
                        ("int32_t", "accelerometer_timestamp_relative"), ("float[3]", "accelerometer_m_s2"),
                        ("uint32_t", "accelerometer_integral_dt"), ("uint8_t", "accelerometer_clipping")),
    "battery_status": (("uint64_t", "timestamp"), ("bool", "connected"), ("float", "voltage_v"),
                       ("float", "current_a"), ("float", "remaining")),
}
_ARMING_STATE_ARMED = 2  # vehicle_status.msg: ARMING_STATE_ARMED = 2 (v1.14; also 2 in older releases)
_VEHICLE_TYPE_ROTARY_WING = 1


def _ulog_struct(fields: tuple[tuple[str, str], ...]) -> struct.Struct:
    codes = []
    for typ, _ in fields:
        base, _, rest = typ.partition("[")
        count = int(rest[:-1]) if rest else 1
        codes.append(f"{count}{_ULOG_TYPES[base]}" if count > 1 else _ULOG_TYPES[base])
    return struct.Struct("<" + "".join(codes))


def _ulog_msg(mtype: str, payload: bytes) -> bytes:
    if len(payload) > 0xFFFF:
        raise ConfigError(f"ULog message of {len(payload)} bytes exceeds the 65535-byte limit")
    return struct.pack("<HB", len(payload), ord(mtype)) + payload


def _ulog_kv(key: str, value: bytes) -> bytes:
    kb = key.encode("ascii")
    return struct.pack("<B", len(kb)) + kb + value


def write_ulog(
    flight: Flight,
    path: str | os.PathLike[str],
    *,
    params: Mapping[str, float | int] | None = None,
    values: str = "states",
    boot_time_s: float = DEFAULT_BOOT_TIME_S,
) -> Path:
    """Write ``flight`` as a PX4 ULog file (``.ulg``, file format version 1) and return its path.

    Written directly to the ULog specification (header, flag bits, formats, info, parameters, subscriptions,
    data): pyulog's ``ULog.write_ulog`` can only re-write a ULog it has parsed (its in-memory model is private
    attributes), so it is not fed here; pyulog reads the result and re-writes it losslessly (tested).

    Topics (instance 0, ``timestamp`` [us since boot], all float fields float32):

    - vehicle_attitude: ``q[0..3]`` scalar-first, FRD body to NED; every sample;
    - vehicle_angular_velocity: ``xyz[0..2]`` FRD body rates [rad/s]; every sample;
    - vehicle_local_position: x, y, z [m], vx, vy, vz [m/s] NED, heading [rad], valid flags true; every sample;
    - actuator_motors: ``control[0..3]`` = normalised thrust ``u**2`` (PX4 convention), ``control[4..11]`` NaN;
      every sample;
    - actuator_outputs: ``noutputs`` 4, ``output[0..3]`` PWM [us] (whole numbers) via THR_MDL_FAC and
      PWM_MAIN_MIN/MAX; every sample;
    - sensor_combined: ``gyro_rad[0..2]`` [rad/s] and ``accelerometer_m_s2[0..2]`` (specific force) FRD,
      integral dt = the sample interval; every sample;
    - vehicle_land_detected (landed false), vehicle_status (arming_state ARMED, nav_state OFFBOARD),
      hover_thrust_estimate (hover thrust, valid), battery_status: once a second and at the last sample.

    Parameters: :data:`PX4_DEFAULTS` + MPC_THR_HOVER (hover thrust fraction: from ``meta.true_params`` when
    known, else the mean thrust fraction), overridable with ``params`` (ints are int32 parameters). Info:
    sys_name "PX4", ver_hw "QUADFLOW_SIM", and ``quadflow_note`` saying it is a simulated flight. Only quad X
    layouts (PX4 SYS_AUTOSTART 4001) are accepted. ``values`` and ``boot_time_s`` are those of
    :func:`write_tlog`.

    Raises
    ------
    ConfigError
        Rotor-speed inputs, commands outside [0, 1], missing states, a layout other than quad X, bad
        parameters, a path not ending in ``.ulg``.
    """
    from .. import __version__

    what = f"write_ulog({str(path)!r})"
    p = _check_path(path, (".ulg",), what)
    tr = _prepare(flight, values, boot_time_s, what)
    frame, perm = _match_frame(flight.meta.layout, _PX4_FRAMES, False, what)
    prm = _merge_params(PX4_DEFAULTS, {**frame.params, "MPC_THR_HOVER": tr.hover_thrust}, params, what)
    _px4_int_params(prm, what)
    _check_px4_params(prm, what)
    u = tr.u[:, perm]
    thrust = px4_thrust_from_u(u)
    pwm = px4_pwm_from_u(u, prm).astype(float)
    q = euler_to_quaternion(tr.euler[:, 0], tr.euler[:, 1], tr.euler[:, 2])
    n = flight.n
    acc = np.gradient(tr.vel, flight.t, axis=0) if n > 2 else np.zeros((n, 3))

    out = bytearray()
    out += _ULOG_MAGIC + struct.pack("<BQ", 1, int(tr.t_us[0]))
    out += _ulog_msg("B", bytes(8) + bytes(8) + struct.pack("<3Q", 0, 0, 0))
    structs = {}
    for name, fields in _ULOG_TOPICS.items():
        structs[name] = _ulog_struct(fields)
        body = name + ":" + "".join(f"{typ} {fname};" for typ, fname in fields)
        out += _ulog_msg("F", body.encode("ascii"))
    info = {"sys_name": "PX4", "ver_hw": "QUADFLOW_SIM", "ver_sw": f"quadflow {__version__}",
            "quadflow_note": tr.note}
    for key, val in info.items():
        vb = val.encode("ascii", "replace")
        out += _ulog_msg("I", _ulog_kv(f"char[{len(vb)}] {key}", vb))
    for name in sorted(prm):
        v = prm[name]
        if isinstance(v, int):
            out += _ulog_msg("P", _ulog_kv(f"int32_t {name}", struct.pack("<i", v)))
        else:
            out += _ulog_msg("P", _ulog_kv(f"float {name}", struct.pack("<f", v)))
    msg_ids = {name: i for i, name in enumerate(_ULOG_TOPICS)}
    for name, mid in msg_ids.items():
        out += _ulog_msg("A", struct.pack("<BH", 0, mid) + name.encode("ascii"))

    def data(name: str, *vals: object) -> None:
        out.extend(_ulog_msg("D", struct.pack("<H", msg_ids[name]) + structs[name].pack(*vals)))

    nan8 = [math.nan] * 8
    zeros12 = [0.0] * 12
    status = set(tr.status_idx.tolist())
    t_arm = int(tr.t_us[0])
    dt_us = int(round(flight.dt * 1e6))
    for k in range(n):
        tu = int(tr.t_us[k])
        data("vehicle_attitude", tu, tu, *q[k].tolist(), 0.0, 0.0, 0.0, 0.0, 0)
        data("vehicle_angular_velocity", tu, tu, *tr.rates[k].tolist(), *zeros12[:3])
        data("vehicle_local_position", tu, tu, True, True, True, True, *tr.pos[k].tolist(), *tr.vel[k].tolist(),
             float(tr.vel[k, 2]), *acc[k].tolist(), float(tr.euler[k, 2]))
        data("actuator_motors", tu, tu, 0, *thrust[k].tolist(), *nan8)
        data("actuator_outputs", tu, 4, *pwm[k].tolist(), *zeros12)
        data("sensor_combined", tu, *tr.rates[k].tolist(), dt_us, 0, *tr.acc[k].tolist(), dt_us, 0)
        if k in status:
            data("vehicle_land_detected", tu, False, False, False, False, False)
            data("vehicle_status", tu, t_arm, t_arm, _ARMING_STATE_ARMED, _PX4_NAV_STATE_OFFBOARD,
                 _VEHICLE_TYPE_ROTARY_WING, False)
            data("hover_thrust_estimate", tu, tu, float(tr.hover_thrust), 0.0, True)
            data("battery_status", tu, True, float(tr.voltage[k]), 0.0, 1.0)
    return atomic_write_bytes(p, bytes(out))
