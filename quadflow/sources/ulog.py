"""PX4 ULog (.ulg) via pyulog.

Extracts a :class:`~quadflow.sources.rawlog.RawLog` in PX4's frames (NED world, FRD body) on the log's clock
(``timestamp`` [us] since boot, converted to s here); :func:`quadflow.sources.convert.build_flights` converts.

Topics used (first instance unless said): motors ``actuator_motors`` (control[0..3], thrust fractions 0..1,
newer PX4) else ``actuator_outputs`` (the instance whose first four outputs vary most; PWM with PWM_MAIN_MIN/MAX,
or a UAVCAN ESC command on the 0..8191 scale when values exceed 2500); attitude ``vehicle_attitude.q``
(scalar-first, body FRD -> NED); body rates ``vehicle_angular_velocity.xyz`` else ``vehicle_attitude``
rollspeed/pitchspeed/yawspeed (PX4 <= 1.9) else ``vehicle_rates``; ``vehicle_local_position`` x..vz; raw IMU
``sensor_combined`` gyro_rad / accelerometer_m_s2; ``battery_status.voltage_v``; ``esc_status`` esc[i].esc_rpm
(ESC i taken as motor i+1) -> rotor speed [rad/s]; ``vehicle_status.arming_state`` (2 = armed);
``vehicle_land_detected.landed``; ``hover_thrust_estimate.hover_thrust``; parameters (initial values); the
control allocator's inputs ``vehicle_torque_setpoint.xyz`` and ``-vehicle_thrust_setpoint.xyz[2]`` (PX4 <= 1.13:
``actuator_controls_0.control[0..3]``) at their native rate, also as the ``mixer`` series with the allocation
matrix from CA_ROTOR* in ``extra["px4_allocation"]`` (issue 10).
"""

from __future__ import annotations

import math
import re
import struct
from pathlib import Path
from typing import Any

import numpy as np

from ..autopilots.px4 import px4_allocation, px4_quad_mix, px4_thrust_curve, px4_vehicle
from ..errors import LogReadError
from .bytescan import ByteScan, RecordScanner, mapped, scan_records, valid_copy
from .rawlog import (
    VALIDITY_GROUPS,
    RawLog,
    Series,
    combine_validity,
    median_rate,
    quat_to_euler_zyx,
    zero_validity,
)

MOTOR_LOOKED_FOR_ULOG = ("actuator_motors", "actuator_outputs")


# ---------------------------------------------------------------------------------------------------- framing
ULOG_SYNC = b"\x2f\x73\x13\x20\x25\x0c\xbb\x12"
_ULOG_BASE = {"int8_t": 1, "uint8_t": 1, "int16_t": 2, "uint16_t": 2, "int32_t": 4, "uint32_t": 4, "int64_t": 8,
              "uint64_t": 8, "float": 4, "double": 8, "bool": 1, "char": 1}
_ULOG_FIELD = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d{1,5})\])? ([A-Za-z_][A-Za-z0-9_]*)$")
_ULOG_DEFS = re.compile(rb"(?s)..[FIMPQABLC]")


class ULogScanner(RecordScanner):
    """ULog framing: ``uint16 size, uint8 type, payload``; formats (F) and subscriptions (A) are tracked, so a
    data message (D) is valid only when its size is that of its subscribed format."""

    unit = "message"
    TYPES = frozenset(b"BFIMPQARDLCSO")

    def __init__(self) -> None:
        self.formats: dict[str, list[tuple[str, int, str]]] = {}
        self.subs: dict[int, int] = {}
        self._pattern: Any = None

    def _size(self, name: str, depth: int = 0) -> int | None:
        """Bytes of a logged ``name``; at the top level without trailing ``_padding`` fields (the logger drops
        them)."""
        if name in _ULOG_BASE:
            return _ULOG_BASE[name]
        fields = self.formats.get(name)
        if fields is None or depth > 8:
            return None
        if depth == 0:
            while fields and fields[-1][2].startswith("_padding"):
                fields = fields[:-1]
        total = 0
        for typ, count, _ in fields:
            s = self._size(typ, depth + 1)
            if s is None:
                return None
            total += s * max(count, 1)
        return total

    def _check(self, data: Any, pos: int, accept: bool) -> int | str | None:
        size = len(data)
        if pos + 3 > size:
            return "partial"
        ln = data[pos] | (data[pos + 1] << 8)
        typ = data[pos + 2]
        if typ not in self.TYPES or ln == 0:
            return None
        end = pos + 3 + ln
        if end > size:
            return "partial"
        if typ == 0x44:  # D
            mid = data[pos + 3] | (data[pos + 4] << 8) if ln >= 2 else -1
            return end if self.subs.get(mid) == ln else None
        body = data[pos + 3:end]
        if typ == 0x41:  # A
            if ln < 4:
                return None
            mid = body[1] | (body[2] << 8)
            try:
                name = body[3:].decode("ascii")
            except UnicodeDecodeError:
                return None
            s = self._size(name)
            if s is None:
                return None
            if accept:
                self.subs[mid] = 2 + s
                self._pattern = None
            return end
        if typ == 0x46:  # F
            try:
                text = body.decode("ascii")
            except UnicodeDecodeError:
                return None
            name, sep, rest = text.partition(":")
            if not sep or not name or not name.replace("_", "a").isalnum():
                return None
            fields = []
            for f in rest.split(";"):
                if not f:
                    continue
                m = _ULOG_FIELD.match(f)
                if m is None:
                    return None
                fields.append((m.group(1), int(m.group(2)) if m.group(2) else 0, m.group(3)))
            if accept:
                self.formats[name] = fields
            return end
        if typ == 0x52:  # R
            if ln != 2:
                return None
            if accept:
                self.subs.pop(body[0] | (body[1] << 8), None)
                self._pattern = None
            return end
        if typ == 0x53:  # S
            return end if body == ULOG_SYNC else None
        if typ == 0x4F:  # O
            return end if ln == 2 else None
        if typ in (0x49, 0x50):  # I, P
            return end if 1 + body[0] <= ln and body[0] > 0 else None
        if typ in (0x4D, 0x51):  # M, Q
            return end if ln >= 2 and 2 + body[1] <= ln and body[1] > 0 else None
        if typ == 0x4C:  # L
            return end if ln >= 9 else None
        if typ == 0x43:  # C
            return end if ln >= 11 else None
        if typ == 0x42:  # B
            return end if ln >= 40 else None
        return None

    def run(self, data: Any, pos: int) -> tuple[int, int, str]:
        size = len(data)
        subs = self.subs
        n = 0
        while pos < size:
            # fast path: a data message of a known subscription
            if pos + 5 <= size and data[pos + 2] == 0x44:
                ln = data[pos] | (data[pos + 1] << 8)
                if subs.get(data[pos + 3] | (data[pos + 4] << 8)) == ln and pos + 3 + ln <= size:
                    pos += 3 + ln
                    n += 1
                    continue
            r = self._check(data, pos, True)
            if r is None:
                return pos, n, "damage"
            if r == "partial":
                return pos, n, "partial"
            pos = int(r)
            n += 1
        return pos, n, "eof"

    def peek(self, data: Any, pos: int) -> int | None:
        r = self._check(data, pos, False)
        return r if isinstance(r, int) else None

    def find(self, data: Any, pos: int, end: int) -> int:
        if not self.subs:
            m = _ULOG_DEFS.search(data, pos, end)
            return m.start() if m else -1
        if self._pattern is None:
            pats = [struct.pack("<HBH", ln, 0x44, mid) for mid, ln in self.subs.items()]
            pats.append(struct.pack("<HB", 8, 0x53) + ULOG_SYNC)
            self._pattern = re.compile(b"|".join(re.escape(p) for p in pats))
        m = self._pattern.search(data, pos, end)
        return m.start() if m else -1


def scan_ulog(path: str | Path) -> ByteScan:
    """Where the valid ULog messages of ``path`` are (the 16-byte file header is kept in front)."""
    with mapped(path) as data:
        scan = scan_records(data, 16, ULogScanner())
    scan.lead = 0
    if scan.spans and scan.spans[0][0] == 16:
        scan.spans[0] = (0, scan.spans[0][1])
    else:
        scan.spans.insert(0, (0, min(16, scan.size)))
    return scan


def _topic(ulog: Any, name: str, multi_id: int | None = 0) -> Any:
    cands = [d for d in ulog.data_list if d.name == name]
    if not cands:
        return None
    if multi_id is None:
        return cands
    for d in cands:
        if d.multi_id == multi_id:
            return d
    return cands[0]


def _series(d: Any, fields: list[str], names: tuple[str, ...], source: str, scale: float = 1.0) -> Series | None:
    if d is None or any(f not in d.data for f in fields):
        return None
    t = d.data["timestamp"].astype(np.float64) * 1e-6
    v = np.column_stack([d.data[f].astype(np.float64) for f in fields]) * scale
    return Series.make(t, v, names, source, ordered=True)


def _mixer_stream(raw: RawLog, ts: Series | None, th: Series | None) -> None:
    """The control allocator's inputs as the ``mixer`` series (issue 10): the torque set-point (FRD roll, pitch,
    yaw, normalised) and the upward thrust at the torque set-point's own times (the thrust set-point interpolated
    there when logged apart), and in ``raw.extra["px4_allocation"]`` the allocation that turns them into motor
    thrusts (:func:`quadflow.autopilots.px4.px4_allocation` from CA_ROTOR*, or from the layout for PX4 < 1.13,
    whose multirotor mixer has the same matrix for a symmetric frame)."""
    if ts is None or th is None or ts.n < 2 or th.n < 2 or not raw.is_quad:
        return
    try:
        mix, src = px4_allocation(raw.params, raw.layout, 4)
    except ValueError as e:
        raw.notes.append(f"torque set-points not used for the motor reconstruction: {e}")
        return
    thrust = th.v[:, 0] if np.array_equal(th.t, ts.t) else np.interp(ts.t, th.t, th.v[:, 0])
    raw.add("mixer", Series(ts.t, np.column_stack([ts.v[:, :3], thrust]), ("roll", "pitch", "yaw", "thrust"),
                            f"{ts.source} + {th.source}"))
    tilted = bool(np.any(mix[:, 3:5] != 0.0))
    raw.extra["px4_allocation"] = {
        "mix": px4_quad_mix(mix).tolist(), "columns": ["roll", "pitch", "yaw", "thrust_up"], "geometry": src,
        # no CA_ROTOR*: the matrix is the layout's, so a user's layout override (read_log(layout=...)) replaces it
        "from_layout": not src.startswith("CA_ROTOR"),
        "rule": "motor thrust fractions = mix @ (torque set-point FRD, -thrust set-point z) (PX4 "
                "ControlAllocationPseudoInverse, normalised; desaturation not modelled)"
                + ("; tilted rotors: thrust set-point x/y taken 0" if tilted else "")}


def read_ulog(path: str | Path) -> RawLog:
    """Extract a RawLog from a PX4 ULog file."""
    from pyulog import ULog

    path = Path(path)
    raw = RawLog(path=str(path), kind="ulog", autopilot="PX4", motor_looked_for=MOTOR_LOOKED_FOR_ULOG)
    # walk the messages first: damaged bytes are skipped to the next valid message, a tail without valid
    # messages (zero padding) is not read; pyulog parses only the valid messages
    scan = scan_ulog(path)
    try:
        with valid_copy(path, scan) as src:
            ulog = ULog(src)
    except Exception as e:  # pyulog raises bare Exception, struct.error, IndexError... on corrupt files
        raise LogReadError(path, f"pyulog cannot parse it ({type(e).__name__}: {e})") from None
    raw.problems.extend(scan.problems())
    raw.notes.extend(scan.notes())
    if not scan.clean:
        raw.extra["damage"] = scan.summary()
    if getattr(ulog, "file_corruption", False):
        raw.problems.append("pyulog reports file corruption: data up to the damage kept")
    raw.params = {k: float(v) for k, v in ulog.initial_parameters.items()
                  if isinstance(v, (int, float)) and math.isfinite(float(v))}
    info = ulog.msg_info_dict
    raw.firmware = " ".join(str(x) for x in (info.get("sys_name", "PX4"), info.get("ver_sw_branch", ""),
                                             str(info.get("ver_sw", ""))[:8]) if x)
    rel = info.get("ver_sw_release")
    if isinstance(rel, int) and rel:
        raw.firmware += f" v{(rel >> 24) & 0xFF}.{(rel >> 16) & 0xFF}.{(rel >> 8) & 0xFF}"
    raw.board = str(info.get("ver_hw", ""))
    if raw.board in ("SITL", "PX4_SITL"):
        raw.notes.append("ver_hw says SITL: a simulated flight")
    raw.messages = {}
    damaged = [d.name for d in ulog.data_list if "timestamp" not in d.data]
    if damaged:
        raw.problems.append(f"topics without a timestamp field ignored (damaged definitions): {sorted(set(damaged))}")
        ulog.data_list = [d for d in ulog.data_list if "timestamp" in d.data]
    for d in ulog.data_list:
        key = d.name if d.multi_id == 0 else f"{d.name}[{d.multi_id}]"
        ts = d.data["timestamp"].astype(np.float64) * 1e-6
        raw.messages[key] = (int(ts.shape[0]), median_rate(ts))
    px4_vehicle(raw)
    # motors
    am = _topic(ulog, "actuator_motors")
    normalized = False
    if am is not None and all(f"control[{i}]" in am.data for i in range(4)):
        raw.add("motors", _series(am, [f"control[{i}]" for i in range(4)], ("m1", "m2", "m3", "m4"),
                                  "actuator_motors.control[0..3]"))
        normalized = True
        mot = raw.series.get("motors")
        if mot is not None:  # NaN = disarmed/stopped in actuator_motors: Series.make dropped them; keep as 0
            d = am.data
            t = d["timestamp"].astype(np.float64) * 1e-6
            v = np.column_stack([d[f"control[{i}]"].astype(np.float64) for i in range(4)])
            del raw.series["motors"]
            raw.add("motors", Series.make(t, np.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0), mot.names,
                                          mot.source, ordered=True))
    else:
        outs = _topic(ulog, "actuator_outputs", None) or []
        best, score = None, -1.0
        for d in outs:
            if not all(f"output[{i}]" in d.data for i in range(4)) or d.data["timestamp"].shape[0] < 2:
                continue
            v = np.column_stack([d.data[f"output[{i}]"].astype(np.float64) for i in range(4)])
            v = v[np.all(np.isfinite(v), axis=1)]
            sc = float(np.mean(np.std(v, axis=0))) if v.shape[0] > 1 else 0.0
            if sc > score:
                best, score = d, sc
        if best is not None:
            raw.add("motors", _series(best, [f"output[{i}]" for i in range(4)], ("m1", "m2", "m3", "m4"),
                                      f"actuator_outputs[{best.multi_id}].output[0..3]"))
            if len(outs) > 1:
                raw.notes.append(f"motor outputs from actuator_outputs instance {best.multi_id} (the one whose "
                                 "first four outputs vary most)")
    mot = raw.series.get("motors")
    uavcan = bool(mot is not None and mot.n and not normalized and float(np.max(mot.v)) > 2500.0)
    raw.thrust_curve = px4_thrust_curve(raw.params, raw.notes, uavcan=uavcan, normalized=normalized)
    # states
    va = _topic(ulog, "vehicle_attitude")
    q = _series(va, ["q[0]", "q[1]", "q[2]", "q[3]"], ("w", "x", "y", "z"), "vehicle_attitude.q")
    if q is not None:
        att = Series.make(q.t, quat_to_euler_zyx(q.v), ("roll", "pitch", "yaw"), q.source)
        att.dropped = q.dropped
        raw.add("att", att)
    rates = _series(_topic(ulog, "vehicle_angular_velocity"), ["xyz[0]", "xyz[1]", "xyz[2]"], ("p", "q", "r"),
                    "vehicle_angular_velocity.xyz")
    if rates is None:
        rates = _series(va, ["rollspeed", "pitchspeed", "yawspeed"], ("p", "q", "r"), "vehicle_attitude.*speed")
    if rates is None:
        rates = _series(_topic(ulog, "vehicle_rates"), ["rollspeed", "pitchspeed", "yawspeed"], ("p", "q", "r"),
                        "vehicle_rates")
    raw.add("rates", rates)
    lp = _topic(ulog, "vehicle_local_position")
    raw.add("pos", _series(lp, ["x", "y", "z"], ("n", "e", "d"), "vehicle_local_position.x/y/z"))
    raw.add("vel", _series(lp, ["vx", "vy", "vz"], ("vn", "ve", "vd"), "vehicle_local_position.vx/vy/vz"))
    # the estimator's own validity flags: dead reckoning (xy_valid = 0) is not a position
    for key, fld in (("pos_xy", "xy_valid"), ("pos_z", "z_valid"), ("vel_xy", "v_xy_valid"), ("vel_z", "v_z_valid")):
        valid = _series(lp, [fld], ("valid",), f"vehicle_local_position.{fld} = 0")
        if valid is not None and np.any(valid.v < 0.5):
            combine_validity(raw, key, valid)
    for key, (series, cols, _states) in VALIDITY_GROUPS.items():
        why = f"vehicle_local_position {'/'.join(_states)} exactly 0: no estimate"
        combine_validity(raw, key, zero_validity(raw.series.get(series), cols, why, raw.series.get("att")))
    # torque / thrust set-points at the rate controller's log rate (FRD; kept native in Flight.streams)
    ts = _series(_topic(ulog, "vehicle_torque_setpoint"), ["xyz[0]", "xyz[1]", "xyz[2]"], ("roll", "pitch", "yaw"),
                 "vehicle_torque_setpoint.xyz")
    th = _series(_topic(ulog, "vehicle_thrust_setpoint"), ["xyz[2]"], ("thrust",), "-vehicle_thrust_setpoint.xyz[2]")
    if ts is None:  # PX4 <= 1.13: actuator_controls_0 control[0..2] roll/pitch/yaw, control[3] thrust
        ac = _topic(ulog, "actuator_controls_0")
        ts = _series(ac, ["control[0]", "control[1]", "control[2]"], ("roll", "pitch", "yaw"),
                     "actuator_controls_0.control[0..2]")
        th = _series(ac, ["control[3]"], ("thrust",), "actuator_controls_0.control[3]")
    elif th is not None:
        th = Series(th.t, -th.v, th.names, th.source)
    raw.add("torque_sp", ts)
    _mixer_stream(raw, ts, th)
    raw.add("rate_sp", _series(_topic(ulog, "vehicle_rates_setpoint"), ["roll", "pitch", "yaw"], ("p", "q", "r"),
                               "vehicle_rates_setpoint.roll/pitch/yaw"))
    raw.add("thrust_sp", th)
    sc = _topic(ulog, "sensor_combined")
    raw.add("gyro", _series(sc, ["gyro_rad[0]", "gyro_rad[1]", "gyro_rad[2]"], ("gx", "gy", "gz"),
                            "sensor_combined.gyro_rad"))
    raw.add("acc", _series(sc, ["accelerometer_m_s2[0]", "accelerometer_m_s2[1]", "accelerometer_m_s2[2]"],
                           ("ax", "ay", "az"), "sensor_combined.accelerometer_m_s2"))
    bs = _topic(ulog, "battery_status")
    bv = _series(bs, ["voltage_v"], ("V",), "battery_status.voltage_v")
    if bv is not None:
        ok = bv.v[:, 0] > 0.5
        if np.any(ok):
            raw.add("battery_voltage", Series(bv.t[ok], bv.v[ok], bv.names, bv.source))
    es = _topic(ulog, "esc_status")
    if es is not None and all(f"esc[{i}].esc_rpm" in es.data for i in range(4)):
        raw.add("rotor_speed", _series(es, [f"esc[{i}].esc_rpm" for i in range(4)], ("r1", "r2", "r3", "r4"),
                                       "esc_status.esc[0..3].esc_rpm", 2.0 * math.pi / 60.0))
        raw.notes.append("rotor speeds from esc_status rpm (ESC i taken as motor i+1), kept as measurements "
                         "rotor1_speed..rotor4_speed [rad/s]")
    vs = _topic(ulog, "vehicle_status")
    if vs is not None and "arming_state" in vs.data:
        raw.add("armed", Series.make(vs.data["timestamp"] * 1e-6, (vs.data["arming_state"] == 2).astype(float),
                                     ("armed",), "vehicle_status.arming_state", ordered=True))
    ld = _topic(ulog, "vehicle_land_detected")
    if ld is not None and "landed" in ld.data:
        raw.add("landed", Series.make(ld.data["timestamp"] * 1e-6, ld.data["landed"].astype(float), ("landed",),
                                      "vehicle_land_detected.landed", ordered=True))
    hte = _topic(ulog, "hover_thrust_estimate")
    if hte is not None and "hover_thrust" in hte.data:
        raw.add("ref:hover_thrust_estimate", _series(hte, ["hover_thrust"], ("h",), "hover_thrust_estimate"))
    if "MPC_THR_HOVER" in raw.params:
        raw.references["MPC_THR_HOVER"] = raw.params["MPC_THR_HOVER"]
    # the span of the data read (ulog.last_timestamp is the largest timestamp of any message, damaged or not)
    t0 = [s.t[0] for s in raw.series.values() if s.n]
    t1 = [s.t[-1] for s in raw.series.values() if s.n]
    if t0:
        raw.t_start, raw.t_end = float(min(t0)), float(max(t1))
        head = ulog.start_timestamp * 1e-6
        if 0 <= raw.t_start - head < 3600.0:
            raw.t_start = head
    else:
        raw.t_start = raw.t_end = ulog.start_timestamp * 1e-6
    return raw
