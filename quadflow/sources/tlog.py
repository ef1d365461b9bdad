"""MAVLink telemetry logs (.tlog, ArduPilot or PX4) via pymavlink: framing scan and RawLog extraction.

Each reader extracts a :class:`~quadflow.sources.rawlog.RawLog` in the autopilot's own frames; every conversion
happens in :func:`quadflow.sources.convert.build_flights`.

tlog (ArduPilot or PX4)
    The vehicle is the system whose HEARTBEAT is not a GCS (autopilot != MAV_AUTOPILOT_INVALID); only the
    messages of that system are used (any component: a router may answer the parameter requests). Times from
    ``time_boot_ms`` / ``time_usec`` (boot clock); messages without one (HEARTBEAT, SYS_STATUS, PARAM_VALUE...)
    are placed on the boot clock through the tlog's own 8-byte timestamps; a reboot (boot clock jumping back)
    shifts the later boot to continue after the earlier one. Armed from HEARTBEAT
    ``base_mode & MAV_MODE_FLAG_SAFETY_ARMED``; attitude ATTITUDE or ATTITUDE_QUATERNION; LOCAL_POSITION_NED;
    SERVO_OUTPUT_RAW port 0 (or ACTUATOR_OUTPUT_STATUS); PARAM_VALUE (PX4's integer parameters are decoded
    from their byte-wise float encoding); HIGHRES_IMU > SCALED_IMU > RAW_IMU (ArduPilot's RAW_IMU is scaled
    like SCALED_IMU: mG and mrad/s); SYS_STATUS / BATTERY_STATUS voltage [mV]; VFR_HUD throttle [%].
"""

from __future__ import annotations

import contextlib
import math
import re
import struct
from collections import defaultdict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..autopilots.ardupilot import (
    ardupilot_motor_channels,
    ardupilot_references,
    ardupilot_thrust_curve,
    ardupilot_vehicle,
    volt_ratio_series,
)
from ..autopilots.common import MAV_TYPES
from ..autopilots.px4 import px4_thrust_curve, px4_vehicle
from ..errors import LogReadError
from .bytescan import (
    ByteScan,
    RecordScanner,
    mapped,
    note_scan,
    scan_records,
    valid_copy,
)
from .rawlog import (
    VALIDITY_GROUPS,
    RawLog,
    Series,
    combine_validity,
    median_rate,
    quat_to_euler_zyx,
    time_span,
    zero_validity,
)

G0 = 9.80665


MOTOR_LOOKED_FOR_TLOG = ("SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS")


class TlogScanner(RecordScanner):
    """tlog framing: an 8-byte big-endian microsecond timestamp, then one MAVLink v1 (0xFE) or v2 (0xFD) frame.

    Only the framing is checked here (lengths, v2 incompatibility flags, timestamps within a day of the last
    good record on resynchronisation); pymavlink checks each frame's CRC."""

    chain = 3
    unit = "record"
    DAY_US = 86_400_000_000

    def __init__(self) -> None:
        self.last_ts: int | None = None
        self._pattern: Any = None
        self._key: bytes | None = None

    @staticmethod
    def _frame_end(data: Any, pos: int, size: int) -> int | str | None:
        if pos + 10 > size:
            return "partial"
        stx = data[pos + 8]
        if stx == 0xFE:
            end = pos + 16 + data[pos + 9]
        elif stx == 0xFD:
            if data[pos + 10] & 0xFE:
                return None
            end = pos + 20 + data[pos + 9] + (13 if data[pos + 10] & 0x01 else 0)
        else:
            return None
        return end if end <= size else "partial"

    def run(self, data: Any, pos: int) -> tuple[int, int, str]:
        size = len(data)
        n = 0
        last = pos
        while pos < size:
            r = self._frame_end(data, pos, size)
            if r is None:
                break
            if r == "partial":
                self._remember(data, last, n)
                return pos, n, "partial"
            last = pos
            pos = int(r)
            n += 1
        self._remember(data, last, n)
        return pos, n, "eof" if pos >= size else "damage"

    def _remember(self, data: Any, pos: int, n: int) -> None:
        if n:
            self.last_ts = int.from_bytes(data[pos:pos + 8], "big")

    def peek(self, data: Any, pos: int) -> int | None:
        r = self._frame_end(data, pos, len(data))
        if not isinstance(r, int):
            return None
        if self.last_ts is not None and abs(int.from_bytes(data[pos:pos + 8], "big") - self.last_ts) > self.DAY_US:
            return None
        return r

    def find(self, data: Any, pos: int, end: int) -> int:
        key = self.last_ts.to_bytes(8, "big")[:2] if self.last_ts is not None else b""
        if self._pattern is None or key != self._key:
            self._key = key
            self._pattern = re.compile(re.escape(key) + rb".{%d}[\xfe\xfd]" % (8 - len(key)), re.DOTALL)
        m = self._pattern.search(data, pos, min(end + 8, len(data)))
        return m.start() if m and m.start() < end else -1


def scan_tlog(path: str | Path) -> ByteScan:
    """Where the valid tlog records of ``path`` are (from the first offset in the first 4 kB where three
    records follow each other: a tlog cut at an arbitrary byte)."""
    with mapped(path) as data:
        sc = TlogScanner()
        start = 0
        if not sc.chains(data, 0):
            start = next((o for o in range(1, min(len(data), 4096)) if data[o + 8:o + 9] in (b"\xfe", b"\xfd")
                          and sc.chains(data, o)), 0)
        return scan_records(data, start, sc)


# ---------------------------------------------------------------------------------------------------- tlog
_TIMED = {"ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW", "RAW_IMU", "SCALED_IMU",
          "SCALED_IMU2", "SCALED_IMU3", "HIGHRES_IMU", "ACTUATOR_OUTPUT_STATUS", "GLOBAL_POSITION_INT",
          "SYSTEM_TIME", "AHRS2", "VFR_HUD", "ESC_TELEMETRY_1_TO_4", "SCALED_PRESSURE"}
_TLOG_KEEP = {"HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW",
              "ACTUATOR_OUTPUT_STATUS", "HIGHRES_IMU", "SCALED_IMU", "RAW_IMU", "SYS_STATUS", "BATTERY_STATUS",
              "PARAM_VALUE", "STATUSTEXT", "VFR_HUD", "AUTOPILOT_VERSION", "ESC_TELEMETRY_1_TO_4",
              "EKF_STATUS_REPORT", "ESTIMATOR_STATUS"}


def read_tlog(path: str | Path) -> RawLog:
    """Extract a RawLog from a MAVLink telemetry log (ArduPilot or PX4)."""
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import ardupilotmega as dialect

    path = Path(path)
    # walk the records first: damaged bytes are skipped to the next valid record, a tail without valid records
    # (zero padding) is not read; pymavlink parses only the valid records
    scan = scan_tlog(path)
    if scan.records == 0:
        raise LogReadError(path, "no valid tlog record in the file",
                           looked_for=("8-byte timestamp + MAVLink 0xFE/0xFD frame",))
    with valid_copy(path, scan) as src:
        raw = _read_tlog(path, src, mavutil, dialect)
    note_scan(raw, scan)
    return raw


def _read_tlog(path: Path, src: str, mavutil: Any, dialect: Any) -> RawLog:
    raw = RawLog(path=str(path), kind="tlog", motor_looked_for=MOTOR_LOOKED_FOR_TLOG)
    try:
        log = mavutil.mavlogfile(src, robust_parsing=True)
        # the ardupilotmega dialect given explicitly (no mavutil.set_dialect: that changes pymavlink's global
        # state). Its MAVLink 2 parser reads MAVLink 1 and 2 frames; declaring the connection 2.0 also stops
        # pymavlink's protocol auto-switch, which would call set_dialect and replace this parser.
        log.mav = dialect.MAVLink(log, srcSystem=log.source_system, srcComponent=log.source_component)
        log.mav.robust_parsing = True
        log.WIRE_PROTOCOL_VERSION = dialect.WIRE_PROTOCOL_VERSION
    except Exception as e:
        raise LogReadError(path, f"pymavlink cannot open it as a tlog ({type(e).__name__}: {e})") from None
    msgs: list[tuple[str, int, int, float, float, Any]] = []  # type, sys, comp, tlog time, boot time, msg
    hb: dict[tuple[int, int], int] = defaultdict(int)
    bad_frames = 0
    try:
        while True:
            m = log.recv_match()
            if m is None:
                break
            typ = m.get_type()
            if typ == "BAD_DATA":
                bad_frames += 1
                continue
            sysid, comp = m.get_srcSystem(), m.get_srcComponent()
            tb = math.nan
            if typ in _TIMED:
                if hasattr(m, "time_boot_ms"):
                    tb = m.time_boot_ms * 1e-3
                elif hasattr(m, "time_usec") and 0 < m.time_usec < 1e11:
                    tb = m.time_usec * 1e-6
            if typ == "HEARTBEAT" and m.type != 6 and m.autopilot != 8:
                hb[(sysid, comp)] += 1
            msgs.append((typ, sysid, comp, float(getattr(m, "_timestamp", math.nan)), tb,
                         m if typ in _TLOG_KEEP else None))
    except Exception as e:
        if not msgs:
            raise LogReadError(path, f"pymavlink failed while reading it ({type(e).__name__}: {e})") from None
        raw.problems.append(f"reading stopped early ({type(e).__name__}: {e}); data before it kept")
    finally:
        with contextlib.suppress(Exception):
            log.close()
    if bad_frames:
        raw.problems.append(f"{bad_frames} MAVLink frame(s) failed their checksum or were not understood: skipped")
    found = sorted({m[0] for m in msgs})
    if not hb:
        raise LogReadError(path, "no vehicle HEARTBEAT (only GCS or none) in the MAVLink stream",
                           looked_for=("HEARTBEAT from an autopilot",), found=found)
    vsys, _vcomp = max(hb, key=lambda k: hb[k])
    mine = [m for m in msgs if m[1] == vsys]  # all components: parameters may come from another one
    # boot clock for every message: last known offset between boot and tlog time (first one applied backwards)
    # a vehicle reboot restarts the boot clock: later boots are shifted to continue after the earlier ones
    shift, top, resets = 0.0, -math.inf, 0
    boots: list[float] = []
    for i, (typ, sy, co, tl, tb, mm) in enumerate(mine):
        if not math.isfinite(tb):
            continue
        if tb + shift < top - 2.0:
            shift = top + 1.0 - tb
            resets += 1
            boots.append(tb + shift)
        tb += shift
        top = max(top, tb)
        mine[i] = (typ, sy, co, tl, tb, mm)
    if boots:
        raw.extra["reboots"] = boots  # continuous-clock times at which a new boot begins: no segment spans one
    if resets:
        raw.notes.append(f"the boot clock restarted {resets} time(s) (vehicle reboot): later boots are placed "
                         "after the earlier ones on one continuous clock")
    offs = [m[4] - m[3] for m in mine if math.isfinite(m[4]) and math.isfinite(m[3])]
    timed: list[tuple[str, float, Any]] = []
    if offs:
        off = offs[0]  # boot time - tlog time of the latest message that has both (the first one backwards)
        for typ, _s, _c, tl, tb, mm in mine:
            if math.isfinite(tb):
                if math.isfinite(tl):
                    off = tb - tl
                timed.append((typ, tb, mm))
            else:
                timed.append((typ, tl + off, mm))
    else:
        raw.notes.append("no boot-clock timestamps: tlog receive times used")
        timed = [(typ, tl, mm) for typ, _s, _c, tl, _tb, mm in mine]
    by: dict[str, list[tuple[float, Any]]] = defaultdict(list)
    for typ, t, mm in timed:
        by[typ].append((t, mm))
    raw.messages = {typ: (len(rr), median_rate(np.array([r[0] for r in rr]))) for typ, rr in by.items()}
    _tlog_series(raw, by)
    return raw


def _arr(rr: list[tuple[float, Any]], fn: Any, names: tuple[str, ...], source: str) -> Series | None:
    if not rr:
        return None
    t, v = [], []
    for tt, m in rr:
        try:
            val = fn(m)
        except (AttributeError, IndexError, TypeError):
            continue
        if val is None:
            continue
        t.append(tt)
        v.append(val)
    if not t:
        return None
    return Series.make(np.array(t), np.array(v, dtype=float).reshape(len(t), -1), names, source, ordered=True)


# EKF_STATUS_REPORT / ESTIMATOR_STATUS flags (MAVLink ESTIMATOR_STATUS_FLAGS)
_EKF_FLAGS = {"vel_xy": (0x02, "velocity_horiz"), "vel_z": (0x04, "velocity_vert"),
              "pos_xy": (0x08 | 0x10, "pos_horiz_rel/abs"), "pos_z": (0x20 | 0x40, "pos_vert_abs/agl")}


def _tlog_validity(raw: RawLog, by: Mapping[str, list[tuple[float, Any]]]) -> None:
    """Validity of LOCAL_POSITION_NED from the estimator's status flags (ArduPilot EKF_STATUS_REPORT, PX4
    ESTIMATOR_STATUS: a flag cleared, or constant-position mode for the horizontal position) and exactly-zero
    estimates."""
    for typ in ("EKF_STATUS_REPORT", "ESTIMATOR_STATUS"):
        rr = [(t, m) for t, m in by.get(typ, []) if m is not None]
        if not rr:
            continue
        for key, (bits, name) in _EKF_FLAGS.items():
            def ok(m: Any, bits: int = bits, key: str = key) -> float:
                good = bool(m.flags & bits) and not (key == "pos_xy" and m.flags & 0x80)
                return 1.0 if good else 0.0
            v = _arr(rr, ok, ("valid",), f"{typ}.flags {name} not set" + (" or const_pos_mode" if key == "pos_xy"
                                                                              else ""))
            if v is not None and np.any(v.v < 0.5):
                combine_validity(raw, key, v)
        break
    for key, (series, cols, states) in VALIDITY_GROUPS.items():
        why = f"LOCAL_POSITION_NED {'/'.join(states)} exactly 0: no estimate"
        combine_validity(raw, key, zero_validity(raw.series.get(series), cols, why, raw.series.get("att")))


def _tlog_series(raw: RawLog, by: dict[str, list[tuple[float, Any]]]) -> None:
    hbs = [(t, m) for t, m in by.get("HEARTBEAT", []) if m is not None and m.type != 6 and m.autopilot != 8]
    mav_type = None
    if hbs:
        types = [m.type for _, m in hbs]
        mav_type = max(set(types), key=types.count)
        ap = max(set(m.autopilot for _, m in hbs), key=[m.autopilot for _, m in hbs].count)
        raw.autopilot = {3: "ArduPilot", 12: "PX4"}.get(ap, f"MAV_AUTOPILOT {ap}")
        raw.add("armed", _arr(hbs, lambda m: float(bool(m.base_mode & 128)), ("armed",), "HEARTBEAT.base_mode"))
    bytewise = raw.autopilot == "PX4"  # PX4 sends integer parameters bit-cast into the float (ArduPilot: cast)
    for _t, m in by.get("PARAM_VALUE", []):
        if m is None:
            continue
        v = float(m.param_value)
        if bytewise and getattr(m, "param_type", 9) in (1, 2, 3, 4, 5, 6):
            bits = struct.pack("<f", v)
            v = float(struct.unpack("<I" if m.param_type in (1, 3, 5) else "<i", bits)[0])
        if math.isfinite(v):
            raw.params[str(m.param_id)] = v
    texts = [m.text for _, m in by.get("STATUSTEXT", []) if m is not None]
    raw.extra["texts"] = texts[:20]
    for _, m in by.get("AUTOPILOT_VERSION", [])[:1]:
        v = int(m.flight_sw_version)
        raw.extra["flight_sw_version"] = f"{(v >> 24) & 0xFF}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}"
    if raw.autopilot == "PX4":
        px4_vehicle(raw, mav_type)
        if not raw.firmware and "flight_sw_version" in raw.extra:
            raw.firmware = "PX4 v" + raw.extra["flight_sw_version"]
    else:
        ardupilot_vehicle(raw, texts, mav_type)
    if raw.vehicle_type in ("unknown", "") and mav_type is not None:
        raw.vehicle_type = MAV_TYPES.get(mav_type, f"MAV_TYPE {mav_type}")
    # states
    att = by.get("ATTITUDE", [])
    if att:
        raw.add("att", _arr(att, lambda m: (m.roll, m.pitch, m.yaw), ("roll", "pitch", "yaw"), "ATTITUDE"))
        raw.add("rates", _arr(att, lambda m: (m.rollspeed, m.pitchspeed, m.yawspeed), ("p", "q", "r"),
                              "ATTITUDE.rollspeed.."))
    elif by.get("ATTITUDE_QUATERNION"):
        aq = by["ATTITUDE_QUATERNION"]
        s = _arr(aq, lambda m: (m.q1, m.q2, m.q3, m.q4), ("w", "x", "y", "z"), "ATTITUDE_QUATERNION")
        if s is not None:
            e = Series.make(s.t, quat_to_euler_zyx(s.v), ("roll", "pitch", "yaw"), s.source)
            e.dropped = s.dropped
            raw.add("att", e)
        raw.add("rates", _arr(aq, lambda m: (m.rollspeed, m.pitchspeed, m.yawspeed), ("p", "q", "r"),
                              "ATTITUDE_QUATERNION.rollspeed.."))
    lp = by.get("LOCAL_POSITION_NED", [])
    raw.add("pos", _arr(lp, lambda m: (m.x, m.y, m.z), ("n", "e", "d"), "LOCAL_POSITION_NED.x/y/z"))
    raw.add("vel", _arr(lp, lambda m: (m.vx, m.vy, m.vz), ("vn", "ve", "vd"), "LOCAL_POSITION_NED.vx/vy/vz"))
    _tlog_validity(raw, by)
    if by.get("HIGHRES_IMU"):
        hi = by["HIGHRES_IMU"]
        raw.add("gyro", _arr(hi, lambda m: (m.xgyro, m.ygyro, m.zgyro), ("gx", "gy", "gz"), "HIGHRES_IMU"))
        raw.add("acc", _arr(hi, lambda m: (m.xacc, m.yacc, m.zacc), ("ax", "ay", "az"), "HIGHRES_IMU"))
    else:
        key = "SCALED_IMU" if by.get("SCALED_IMU") else ("RAW_IMU" if raw.autopilot == "ArduPilot" else "")
        rr = by.get(key, []) if key else []
        raw.add("gyro", _arr(rr, lambda m: (m.xgyro * 1e-3, m.ygyro * 1e-3, m.zgyro * 1e-3), ("gx", "gy", "gz"),
                             f"{key} [mrad/s]"))
        raw.add("acc", _arr(rr, lambda m: (m.xacc * G0 * 1e-3, m.yacc * G0 * 1e-3, m.zacc * G0 * 1e-3),
                            ("ax", "ay", "az"), f"{key} [mG]"))
    bv = _arr(by.get("SYS_STATUS", []), lambda m: (m.voltage_battery * 1e-3
                                                   if 0 < m.voltage_battery < 65535 else None), ("V",),
              "SYS_STATUS.voltage_battery")
    if bv is None:
        bv = _arr(by.get("BATTERY_STATUS", []), lambda m: (m.voltages[0] * 1e-3
                                                           if 0 < m.voltages[0] < 65535 else None), ("V",),
                  "BATTERY_STATUS.voltages[0]")
    raw.add("battery_voltage", bv)
    vfr = by.get("VFR_HUD", [])
    raw.add("ref:VFR_HUD.throttle", _arr(vfr, lambda m: m.throttle / 100.0, ("thr",), "VFR_HUD.throttle/100"))
    # motors
    sv = [(t, m) for t, m in by.get("SERVO_OUTPUT_RAW", []) if m is not None and getattr(m, "port", 0) == 0]
    p = raw.params
    if raw.autopilot == "PX4":
        chans = [1, 2, 3, 4]
    else:
        chans = ardupilot_motor_channels(p, raw.notes)
    if sv:
        raw.add("motors", _arr(sv, lambda m: tuple(float(getattr(m, f"servo{c}_raw")) for c in chans),
                               ("m1", "m2", "m3", "m4"), f"SERVO_OUTPUT_RAW.servo{chans[0]}..{chans[-1]}_raw"))
    elif by.get("ACTUATOR_OUTPUT_STATUS"):
        raw.add("motors", _arr(by["ACTUATOR_OUTPUT_STATUS"], lambda m: tuple(float(m.actuator[c - 1]) for c in chans),
                               ("m1", "m2", "m3", "m4"), "ACTUATOR_OUTPUT_STATUS.actuator[0..3]"))
    mot = raw.series.get("motors")
    if raw.autopilot == "PX4":
        big = mot is not None and mot.n and float(np.nanmax(mot.v)) > 2500.0
        normalized = mot is not None and mot.n and float(np.nanmax(np.abs(mot.v))) <= 1.0 + 1e-6
        raw.thrust_curve = px4_thrust_curve(p, raw.notes, uavcan=bool(big), normalized=bool(normalized))
        if "MPC_THR_HOVER" in p:
            raw.references["MPC_THR_HOVER"] = p["MPC_THR_HOVER"]
    else:
        raw.thrust_curve = ardupilot_thrust_curve(p, raw.notes, has_ratio="battery_voltage" in raw.series)
        volt_ratio_series(raw)
        raw.references = ardupilot_references(p)
    time_span(raw)
