"""What the three log writers share: a Flight validated and converted to the autopilot's frames (:class:`Track`),
parameter merging, path checks, quaternions and the accelerometer's specific force. Conventions:
:mod:`quadflow.writers`.
"""
from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..flight import Flight
from ..frames import NED_TO_ZUP_SIGN, rotation_zyx, vec_ned_to_zup
from ..model import GRAVITY, STATE_NAMES, QuadModel

DEFAULT_EPOCH_S = 1767225600.0
"""Wall-clock time of boot written into tlog timestamps: 2026-01-01T00:00:00Z (fixed: files are reproducible)."""

DEFAULT_BOOT_TIME_S = 10.0
"""Autopilot time since boot of the Flight's first sample [s]."""

SHORT_NOTE = "quadflow simulation: not a real vehicle"
"""Text of the STATUSTEXT (at most 50 characters) that marks a tlog as written by quadflow."""

STANDARD_G = 9.80665
"""[m/s^2] per g in MAVLink's mG fields (ArduPilot's GRAVITY_MSS); the model's own gravity is GRAVITY = 9.81."""

STATUS_PERIOD_S = 1.0
"""Period of heartbeat / status messages [s]."""

NOMINAL_BATTERY_V = 15.2
"""Battery voltage written where the Flight has no ``battery_voltage`` measurement (a constant, not simulated)."""


PARAM_NAME = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")


def euler_to_quaternion(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Scalar-first unit quaternions (N, 4) of the ZYX rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` (body to world)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.stack([cr * cp * cy + sr * sp * sy,
                     sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy], axis=-1)


def wrap_pi(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a, dtype=float) + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class Track:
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


def specific_force_frd(t: np.ndarray, v: np.ndarray, e: np.ndarray) -> np.ndarray:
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


def check_path(path: str | os.PathLike[str], suffixes: tuple[str, ...], what: str) -> Path:
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise ConfigError(f"{what}: path {str(p)!r} must end in {' or '.join(suffixes)} (pymavlink and most log "
                          "tools pick the format by the file extension)")
    if p.is_dir():
        raise ConfigError(f"{what}: path {str(p)!r} is a directory")
    return p


def prepare(flight: Flight, values: str, boot_time_s: float, what: str) -> Track:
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
    euler[:, 2] = wrap_pi(euler[:, 2])
    acc = specific_force_frd(t, s_zup[:, 3:6], s_zup[:, 6:9])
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
    track = Track(t_us=t_us, pos=pos, vel=vel, euler=euler, rates=rates, acc=acc, u=u, thrust=thrust,
                   hover_thrust=float(hover), status_idx=status_idx, voltage=volt,
                   note=note[:120])
    return track


def merge_params(defaults: Mapping[str, float | int], per_flight: Mapping[str, float | int],
                  user: Mapping[str, float | int] | None, what: str) -> dict[str, float | int]:
    out: dict[str, float | int] = {**defaults, **per_flight}
    for name, v in (user or {}).items():
        if not isinstance(name, str) or not PARAM_NAME.match(name):
            raise ConfigError(f"{what}: parameter name {name!r} is not an autopilot parameter name "
                              "(upper case, digits and '_', at most 16 characters)")
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
            raise ConfigError(f"{what}: parameter {name} must be a finite number, got {v!r}")
        out[name] = int(v) if isinstance(v, (int, np.integer)) else float(v)
    return out


def i16(x: np.ndarray, what: str, field: str) -> np.ndarray:
    v = np.rint(x).astype(np.int64)
    if np.any(v < -32768) or np.any(v > 32767):
        raise ConfigError(f"{what}: {field} exceeds the int16 range of its log field")
    return v
