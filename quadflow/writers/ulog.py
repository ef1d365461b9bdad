"""Write a Flight as a PX4 ULog (.ulg) (conventions: :mod:`quadflow.writers`)."""

from __future__ import annotations

import math
import os
import struct
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .._atomic import atomic_write_bytes
from ..autopilots.common import match_airframe
from ..autopilots.px4 import (
    PX4_DEFAULTS,
    PX4_FRAMES,
    PX4_NAV_STATE_OFFBOARD,
    check_px4_params,
    px4_allocation,
    px4_int_params,
    px4_pwm_from_u,
    px4_setpoints_from_thrust,
    px4_thrust_from_u,
)
from ..errors import ConfigError
from ..flight import Flight
from .common import (
    DEFAULT_BOOT_TIME_S,
    check_path,
    euler_to_quaternion,
    merge_params,
    prepare,
)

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
    "vehicle_torque_setpoint": (("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float[3]", "xyz")),
    "vehicle_thrust_setpoint": (("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float[3]", "xyz")),
}
_RATE_TOPICS = ("vehicle_attitude", "vehicle_angular_velocity", "vehicle_local_position", "actuator_motors",
                "actuator_outputs", "sensor_combined", "vehicle_torque_setpoint", "vehicle_thrust_setpoint")
"""Topics ``message_rates`` can log slower than the Flight's rate (the status topics are once a second)."""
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
    message_rates: Mapping[str, float] | None = None,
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
    - vehicle_torque_setpoint ``xyz`` (normalised FRD roll, pitch, yaw) and vehicle_thrust_setpoint ``xyz``
      (0, 0, -thrust): the control allocator's inputs that give ``actuator_motors`` through PX4's allocation from
      the CA_ROTOR* parameters (or the quad X layout when they are not given;
      :func:`quadflow.autopilots.px4.px4_setpoints_from_thrust`); every sample;
    - vehicle_land_detected (landed false), vehicle_status (arming_state ARMED, nav_state OFFBOARD),
      hover_thrust_estimate (hover thrust, valid), battery_status: once a second and at the last sample.

    Parameters: :data:`PX4_DEFAULTS` + MPC_THR_HOVER (hover thrust fraction: from ``meta.true_params`` when
    known, else the mean thrust fraction), overridable with ``params`` (ints are int32 parameters). Info:
    sys_name "PX4", ver_hw "QUADFLOW_SIM", and ``quadflow_note`` saying it is a simulated flight. Only quad X
    layouts (PX4 SYS_AUTOSTART 4001) are accepted. ``values`` and ``boot_time_s`` are those of
    :func:`write_tlog`. ``message_rates`` (optional) logs the named topics (:data:`_RATE_TOPICS`) at a lower rate
    [Hz] than the Flight's, every ``round(rate / hz)``-th sample, as a real logger does (e.g. actuator_motors
    10 Hz, set-points 50 Hz, sensor_combined 200 Hz).

    Raises
    ------
    ConfigError
        Rotor-speed inputs, commands outside [0, 1], missing states, a layout other than quad X, bad
        parameters, a path not ending in ``.ulg``.
    """
    from .. import __version__

    what = f"write_ulog({str(path)!r})"
    p = check_path(path, (".ulg",), what)
    tr = prepare(flight, values, boot_time_s, what)
    frame, perm = match_airframe(flight.meta.layout, PX4_FRAMES, False, what)
    prm = merge_params(PX4_DEFAULTS, {**frame.params, "MPC_THR_HOVER": tr.hover_thrust}, params, what)
    px4_int_params(prm, what)
    check_px4_params(prm, what)
    u = tr.u[:, perm]
    thrust = px4_thrust_from_u(u)
    try:
        mix, _ = px4_allocation({k: float(v) for k, v in prm.items()}, frame.layout, 4)
        sp = px4_setpoints_from_thrust(mix, thrust)  # torque FRD (roll, pitch, yaw), upward thrust
    except ValueError as e:
        raise ConfigError(f"{what}: {e}") from None
    fs = float(flight.meta.sample_rate)
    every = {}
    for name, hz in (message_rates or {}).items():
        if name not in _RATE_TOPICS or not (isinstance(hz, (int, float)) and math.isfinite(hz) and hz > 0):
            raise ConfigError(f"{what}: message_rates needs topic names of {list(_RATE_TOPICS)} and rates > 0 Hz, "
                              f"got {name}={hz!r}")
        every[name] = max(1, int(round(fs / float(hz))))

    def due(name: str, k: int) -> bool:
        return k % every.get(name, 1) == 0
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
        if due("vehicle_attitude", k):
            data("vehicle_attitude", tu, tu, *q[k].tolist(), 0.0, 0.0, 0.0, 0.0, 0)
        if due("vehicle_angular_velocity", k):
            data("vehicle_angular_velocity", tu, tu, *tr.rates[k].tolist(), *zeros12[:3])
        if due("vehicle_local_position", k):
            data("vehicle_local_position", tu, tu, True, True, True, True, *tr.pos[k].tolist(),
                 *tr.vel[k].tolist(), float(tr.vel[k, 2]), *acc[k].tolist(), float(tr.euler[k, 2]))
        if due("vehicle_torque_setpoint", k):
            data("vehicle_torque_setpoint", tu, tu, *sp[k, :3].tolist())
        if due("vehicle_thrust_setpoint", k):
            data("vehicle_thrust_setpoint", tu, tu, 0.0, 0.0, -float(sp[k, 3]))
        if due("actuator_motors", k):
            data("actuator_motors", tu, tu, 0, *thrust[k].tolist(), *nan8)
        if due("actuator_outputs", k):
            data("actuator_outputs", tu, 4, *pwm[k].tolist(), *zeros12)
        if due("sensor_combined", k):
            data("sensor_combined", tu, *tr.rates[k].tolist(), dt_us, 0, *tr.acc[k].tolist(), dt_us, 0)
        if k in status:
            data("vehicle_land_detected", tu, False, False, False, False, False)
            data("vehicle_status", tu, t_arm, t_arm, _ARMING_STATE_ARMED, PX4_NAV_STATE_OFFBOARD,
                 _VEHICLE_TYPE_ROTARY_WING, False)
            data("hover_thrust_estimate", tu, tu, float(tr.hover_thrust), 0.0, True)
            data("battery_status", tu, True, float(tr.voltage[k]), 0.0, 1.0)
    return atomic_write_bytes(p, bytes(out))
