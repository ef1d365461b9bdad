"""Write a Flight as an ArduPilot DataFlash binary log (.bin) (conventions: :mod:`quadflow.writers`)."""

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
    ardupilot_mixer_inputs,
    ardupilot_pwm_from_u,
    check_ardupilot_params,
)
from ..autopilots.common import match_airframe
from ..errors import ConfigError
from ..flight import Flight
from .common import DEFAULT_BOOT_TIME_S, check_path, i16, merge_params, prepare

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
    quadflow has no value for (desired attitudes) are 0; RATE.RDes/PDes/YDes are the Flight's ``rate_sp`` stream
    (the simulated controller's rate set-points) where it has one, else 0; RATE.ROut/POut/YOut are the mixer inputs that
    give the commands through ArduPilot's motor matrix (:func:`quadflow.autopilots.ardupilot.ardupilot_mixer_inputs`).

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
    p = check_path(path, (".bin",), what)
    lat0, lon0, alt0 = (float(v) for v in origin)
    if not (-85.0 <= lat0 <= 85.0 and -180.0 <= lon0 <= 180.0 and math.isfinite(alt0)):
        raise ConfigError(f"{what}: origin must be (lat in [-85, 85], lon in [-180, 180], finite alt), got {origin}")
    tr = prepare(flight, values, boot_time_s, what)
    frame, perm = match_airframe(flight.meta.layout, ARDUPILOT_FRAMES, remap_motors, what)
    prm = merge_params(ARDUPILOT_DEFAULTS, {**frame.params, "MOT_THST_HOVER": tr.hover_thrust}, params, what)
    check_ardupilot_params(prm, what)
    pwm = ardupilot_pwm_from_u(tr.u[:, perm], prm)
    if np.any(pwm < 0) or np.any(pwm > 65535):
        raise ConfigError(f"{what}: PWM values outside uint16 range")
    mix = ardupilot_mixer_inputs(frame.layout, tr.u[:, perm] ** 2)  # RATE.ROut/POut/YOut (issue 10)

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
    roll_c = i16(tr.euler[:, 0] * deg * 100.0, what, "ATT.Roll")
    pitch_c = i16(tr.euler[:, 1] * deg * 100.0, what, "ATT.Pitch")
    yaw_c = np.rint(np.mod(tr.euler[:, 2] * deg, 360.0) * 100.0).astype(np.int64) % 36000
    rates_d = tr.rates * deg
    # rate set-points (RATE.RDes/PDes/YDes, FRD deg/s) from the Flight's ``rate_sp`` stream (the simulated
    # controller records it), interpolated at the sample times; 0 when the Flight has none
    des_d = np.zeros((n, 3))
    rsp = flight.streams.get("rate_sp")
    if rsp is not None and rsp.n >= 2:
        des_d = np.column_stack([np.interp(flight.t, rsp.t, rsp.v[:, j]) for j in range(3)]) * deg
        des_d[:, 1:] = -des_d[:, 1:]  # FLU -> FRD
    up = -tr.pos[:, 2]
    vz_up = -tr.vel[:, 2]
    acc_up = np.gradient(vz_up, flight.t) * 100.0 if n > 2 else np.zeros(n)
    crt = i16(vz_up * 100.0, what, "CTUN.CRt")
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
    emit("MODE", t0, ARDUCOPTER_MODE_GUIDED, ARDUCOPTER_MODE_GUIDED, 0)
    emit("EV", t0, _EV_ARMED)
    emit("ORGN", t0, 0, int(round(lat0 * 1e7)), int(round(lon0 * 1e7)), int(round(alt0 * 100.0)))
    for k in range(n):
        tu = int(tr.t_us[k])
        if k in status:
            emit("BAT", tu, float(tr.voltage[k]), float(tr.voltage[k]), 0.0, 0.0, 0.0, 2500, 0.0)
        if due("ATT", k):
            emit("ATT", tu, 0, int(roll_c[k]), 0, int(pitch_c[k]), 0, int(yaw_c[k]), 0, 0)
        if due("RATE", k):
            emit("RATE", tu, float(des_d[k, 0]), float(rates_d[k, 0]), float(mix[k, 1]), float(des_d[k, 1]),
                 float(rates_d[k, 1]), float(mix[k, 2]), float(des_d[k, 2]), float(rates_d[k, 2]), float(mix[k, 3]),
                 0.0, float(acc_up[k]), 0.0)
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
