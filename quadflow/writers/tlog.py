"""Write a Flight as a MAVLink telemetry log (.tlog), ArduPilot or PX4 flavour
(conventions: :mod:`quadflow.writers`)."""

from __future__ import annotations

import math
import os
import struct
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .._atomic import atomic_write_bytes
from ..autopilots.ardupilot import (
    ARDUCOPTER_MODE_GUIDED,
    ARDUPILOT_DEFAULTS,
    ARDUPILOT_FRAMES,
    ardupilot_pwm_from_u,
    check_ardupilot_params,
)
from ..autopilots.common import match_airframe
from ..autopilots.px4 import (
    PX4_DEFAULTS,
    PX4_FRAMES,
    PX4_MAIN_MODE_OFFBOARD,
    check_px4_params,
    px4_int_params,
    px4_pwm_from_u,
)
from ..errors import ConfigError
from ..flight import Flight
from .common import (
    DEFAULT_BOOT_TIME_S,
    DEFAULT_EPOCH_S,
    SHORT_NOTE,
    STANDARD_G,
    check_path,
    i16,
    merge_params,
    prepare,
)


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
        ``meta.true_params`` when known, else the flight's mean thrust fraction ``mean(u^2)``) or "px4"
        (:data:`PX4_DEFAULTS` + MPC_THR_HOVER; quad X only; SERVO_OUTPUT_RAW from PWM_MAIN_MIN/MAX through
        THR_MDL_FAC).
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
    p = check_path(path, (".tlog",), what)
    if autopilot not in ("ardupilot", "px4"):
        raise ConfigError(f"{what}: autopilot must be 'ardupilot' or 'px4', got {autopilot!r}")
    if not (math.isfinite(epoch_s) and epoch_s >= 0):
        raise ConfigError(f"{what}: epoch_s must be finite and >= 0, got {epoch_s!r}")
    tr = prepare(flight, values, boot_time_s, what)
    if autopilot == "ardupilot":
        frame, perm = match_airframe(flight.meta.layout, ARDUPILOT_FRAMES, remap_motors, what)
        prm = merge_params(ARDUPILOT_DEFAULTS, {**frame.params, "MOT_THST_HOVER": tr.hover_thrust}, params, what)
        check_ardupilot_params(prm, what)
        pwm = ardupilot_pwm_from_u(tr.u[:, perm], prm)
        ap_id = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        custom_mode = ARDUCOPTER_MODE_GUIDED
    else:
        frame, perm = match_airframe(flight.meta.layout, PX4_FRAMES, remap_motors, what)
        prm = merge_params(PX4_DEFAULTS, {**frame.params, "MPC_THR_HOVER": tr.hover_thrust}, params, what)
        px4_int_params(prm, what)
        check_px4_params(prm, what)
        pwm = px4_pwm_from_u(tr.u[:, perm], prm)
        ap_id = mavlink.MAV_AUTOPILOT_PX4
        custom_mode = PX4_MAIN_MODE_OFFBOARD << 16
    if np.any(pwm < 0) or np.any(pwm > 65534):
        raise ConfigError(f"{what}: PWM values outside uint16 range")

    acc_mg = i16(tr.acc / STANDARD_G * 1000.0, what, "RAW_IMU acceleration [mG]")
    gyro_mrad = i16(tr.rates * 1000.0, what, "RAW_IMU rate [mrad/s]")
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
            emit(tu, mav.statustext_encode(mavlink.MAV_SEVERITY_INFO, SHORT_NOTE.encode("ascii")))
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
