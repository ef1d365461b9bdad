"""MAVLink telemetry logs (.tlog) and ArduPilot DataFlash logs (.bin binary, .log text) via pymavlink.

Each reader extracts a :class:`~quadflow.sources.logcommon.RawLog` in the autopilot's own frames (NED/FRD,
radians, metres) and raw motor outputs in motor order; every conversion to the model convention happens in
:func:`quadflow.sources.logcommon.build_flights`.

DataFlash (ArduCopter 3.3 .. 4.x)
    Times from ``TimeUS`` [us] or ``TimeMS`` [ms] (messages without one take the time of the message before
    them). Motors ``RCOU`` ``C1..`` (4.x) or ``Ch1..`` (3.3), output channels of motors 1-4 from
    SERVOn_FUNCTION 33-36. Attitude ``ATT`` [deg]; body rates ``RATE`` R/P/Y [deg/s; centideg/s in 3.3, told
    from the IMU gyro], or the IMU gyro when RATE is missing; position/velocity from ``XKF1`` / ``NKF1`` /
    ``EKF1`` core 0 (PN, PE, PD, VN, VE, VD); raw IMU ``IMU`` instance 0 (GyrX.. [rad/s], AccX.. [m/s^2], FRD);
    battery ``BAT`` / ``CURR`` (centivolts in 3.3); ``MOTB.BatVolt`` battery ratio; ``CTUN`` ThO / ThH (0..1) or
    ThrOut (0..1000, converted to the 0..1 demand above THR_MIN, see :func:`old_throttle_to_demand`); arming
    from ``EV`` (10 armed, 11 disarmed) or ``ARM``; parameters from ``PARM`` Name/Value; firmware, board and
    frame from ``MSG``.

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

from ..errors import LogReadError
from ..params import ARDUPILOT_QUAD_PLUS, ARDUPILOT_QUAD_X, RotorLayout
from .logcommon import (VALIDITY_GROUPS, ByteScan, RawLog, RecordScanner, Series, ThrustCurve, combine_validity, mapped,
                        median_rate, scan_records, valid_copy, zero_validity)

DEG = math.pi / 180.0
G0 = 9.80665

ARDUPILOT_QUAD_H = RotorLayout(
    name="ardupilot_quad_h", xy=ARDUPILOT_QUAD_X.xy, yaw_sign=tuple(-s for s in ARDUPILOT_QUAD_X.yaw_sign),
    description="ArduPilot quad H (FRAME_TYPE 3): X positions, every spin direction reversed",
)

FRAME_CLASSES = {1: "quad", 2: "hexa", 3: "octa", 4: "octaquad", 5: "y6", 6: "heli", 7: "tri", 8: "singlecopter",
                 9: "coaxcopter", 10: "bicopter", 11: "heli_dual", 12: "dodecahexa", 13: "heliquad", 14: "deca"}
MAV_TYPES = {0: "generic", 1: "fixed_wing", 2: "quadrotor", 3: "coaxial", 4: "helicopter", 6: "gcs",
             10: "ground_rover", 11: "surface_boat", 12: "submarine", 13: "hexarotor", 14: "octorotor",
             15: "tricopter", 19: "vtol_tailsitter_duorotor", 20: "vtol_tailsitter_quadrotor", 21: "vtol_tiltrotor",
             22: "vtol_fixedrotor", 23: "vtol_tailsitter", 29: "dodecarotor"}

_EKF = ("C", "Core", "PN", "PE", "PD", "VN", "VE", "VD")
DF_FIELDS: dict[str, tuple[str, ...] | None] = {
    "PARM": ("Name", "Value"), "MSG": ("Message",), "RCOU": None, "ATT": ("Roll", "Pitch", "Yaw"),
    "RATE": ("R", "P", "Y", "ROut", "POut", "YOut"), "IMU": ("I", "Instance", "GyrX", "GyrY", "GyrZ", "AccX", "AccY", "AccZ"),
    "EKF1": _EKF, "NKF1": _EKF, "XKF1": _EKF, "CTUN": ("ThO", "ThH", "ThrOut"), "CURR": ("Volt",),
    "BAT": ("Inst", "Instance", "Volt"), "BATT": ("Inst", "Instance", "Volt"), "MOTB": ("BatVolt",),
    "EV": ("Id",), "ARM": ("ArmState",), "GPS": ("I", "Instance", "Status"),
}
"""DataFlash message types read and the fields taken from each (None: all; TimeUS/TimeMS always)."""
DF_TYPES = list(DF_FIELDS)
MOTOR_LOOKED_FOR_DF = ("RCOU (C1..C4 or Ch1..Ch4)",)
MOTOR_LOOKED_FOR_TLOG = ("SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS")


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
    """Hover-throttle parameters as thrust fractions (0..1): MOT_THST_HOVER; THR_MID / TRIM_THROTTLE (<= 3.3)."""
    refs = {}
    if "MOT_THST_HOVER" in params:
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


# ---------------------------------------------------------------------------------------------------- framing
DF_HEAD = b"\xa3\x95"
_DF_SIZES = {"b": 1, "B": 1, "h": 2, "H": 2, "i": 4, "I": 4, "f": 4, "d": 8, "n": 4, "N": 16, "Z": 64, "c": 2, "C": 2,
             "e": 4, "E": 4, "L": 4, "M": 1, "q": 8, "Q": 8, "a": 64}


class DataFlashScanner(RecordScanner):
    """DataFlash binary framing: ``0xA3 0x95 type body``, the length of each type from its FMT record (type 128).

    A FMT record is accepted only when its format string is made of DataFlash format characters whose sizes add
    up to its declared length; a record is valid when its type has such a format and it fits in the file.
    """

    unit = "record"

    def __init__(self) -> None:
        self.lengths = [0] * 256
        self.lengths[0x80] = 89

    @staticmethod
    def fmt_length(data: Any, pos: int) -> tuple[int, int] | None:
        """(type, length) declared by the FMT record at ``pos`` when it is self-consistent, else None."""
        body = data[pos + 3:pos + 89]
        if len(body) < 86:
            return None
        typ, ln = body[0], body[1]
        name = body[2:6].rstrip(b"\x00")
        fmt = body[6:22].rstrip(b"\x00")
        if not name or not all(48 <= c < 123 for c in name):
            return None
        try:
            size = 3 + sum(_DF_SIZES[chr(c)] for c in fmt)
        except KeyError:
            return None
        if size != ln or (typ == 0x80 and ln != 89):
            return None
        return typ, ln

    def run(self, data: Any, pos: int) -> tuple[int, int, str]:
        size = len(data)
        lengths = self.lengths
        n = 0
        while pos + 3 <= size:
            if data[pos] != 0xA3 or data[pos + 1] != 0x95:
                return pos, n, "damage"
            typ = data[pos + 2]
            ln = lengths[typ]
            if ln == 0:
                return pos, n, "damage"
            if pos + ln > size:
                return pos, n, "partial"
            if typ == 0x80:
                tl = self.fmt_length(data, pos)
                if tl is None:
                    return pos, n, "damage"
                lengths[tl[0]] = tl[1]
            pos += ln
            n += 1
        return pos, n, "eof" if pos == size else "partial"

    def peek(self, data: Any, pos: int) -> int | None:
        size = len(data)
        if pos + 3 > size or data[pos] != 0xA3 or data[pos + 1] != 0x95:
            return None
        ln = self.lengths[data[pos + 2]]
        if ln == 0 or pos + ln > size:
            return None
        if data[pos + 2] == 0x80 and self.fmt_length(data, pos) is None:
            return None
        return pos + ln

    def find(self, data: Any, pos: int, end: int) -> int:
        return data.find(DF_HEAD, pos, end)


class DataFlashTextScanner(RecordScanner):
    """DataFlash text (.log) framing: one ``NAME, v1, v2, ...`` line per record, printable ASCII."""

    unit = "line"
    MAX_LINE = 4096

    @staticmethod
    def _line_ok(line: bytes) -> bool:
        s = line.rstrip(b"\r")
        if not s or b"," not in s[:32]:
            return False
        head = s.split(b",", 1)[0].strip()
        return bool(head) and head.isalnum() and all(32 <= c < 127 or c == 9 for c in s)

    def peek(self, data: Any, pos: int) -> int | None:
        size = len(data)
        e = data.find(b"\n", pos, min(size, pos + self.MAX_LINE))
        if e < 0:
            if size - pos >= self.MAX_LINE:
                return None
            e = size - 1
        line = data[pos:e + 1].rstrip(b"\n")
        if not line.strip():
            return e + 1  # blank lines are harmless
        return e + 1 if self._line_ok(line) else None

    def run(self, data: Any, pos: int) -> tuple[int, int, str]:
        size = len(data)
        n = 0
        while pos < size:
            end = self.peek(data, pos)
            if end is None:
                return pos, n, "damage"
            pos = end
            n += 1
        return pos, n, "eof"

    def find(self, data: Any, pos: int, end: int) -> int:
        q = data.find(b"\n", max(pos - 1, 0), end)
        return q + 1 if q >= 0 and q + 1 < end else -1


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


def scan_dataflash(path: str | Path, kind: str) -> ByteScan:
    """Where the valid DataFlash records of ``path`` are (binary: from the first FMT record; text: lines)."""
    with mapped(path) as data:
        if kind == "dataflash_bin":
            start = 0 if data[:2] == DF_HEAD else data.find(DF_HEAD + b"\x80", 0, 4096)
            return scan_records(data, max(start, 0), DataFlashScanner())
        return scan_records(data, 0, DataFlashTextScanner())


# ---------------------------------------------------------------------------------------------------- DataFlash
def _open_dataflash(path: Path, kind: str) -> Any:
    from pymavlink import DFReader

    if kind == "dataflash_bin":
        return DFReader.DFReader_binary(str(path), zero_time_base=False)
    return DFReader.DFReader_text(str(path), zero_time_base=False)


def note_scan(raw: RawLog, scan: ByteScan) -> None:
    """Record what the framing scan skipped: problems (info prints them, Flight notes carry them), notes and
    ``extra["damage"]``."""
    raw.problems.extend(scan.problems())
    raw.notes.extend(scan.notes())
    if not scan.clean:
        raw.extra["damage"] = scan.summary()


def read_dataflash(path: str | Path, kind: str) -> RawLog:
    """Extract a RawLog from a DataFlash .bin (``kind="dataflash_bin"``) or text .log (``"dataflash_log"``).

    The file is first walked record by record (:func:`scan_dataflash`): damaged bytes are skipped up to the next
    valid record, a tail without valid records (zero padding) is not read, and pymavlink parses only the valid
    records (a temporary copy when something was dropped); what was skipped is in ``raw.problems``."""
    path = Path(path)
    scan = scan_dataflash(path, kind)
    if scan.records == 0:
        raise LogReadError(path, "no valid DataFlash record in the file", looked_for=("FMT record (0xA3 0x95 0x80)",))
    with valid_copy(path, scan) as src:
        raw = _read_dataflash(path, Path(src), kind)
    note_scan(raw, scan)
    return raw


def _read_dataflash(path: Path, src: Path, kind: str) -> RawLog:
    raw = RawLog(path=str(path), kind=kind, autopilot="ArduPilot", motor_looked_for=MOTOR_LOOKED_FOR_DF)
    try:
        log = _open_dataflash(src, kind)
    except Exception as e:  # pymavlink raises bare Exceptions, struct.error, IndexError... on corrupt files
        raise LogReadError(path, f"pymavlink cannot open it as a DataFlash log ({type(e).__name__}: {e})") from None
    try:
        return _read_dataflash_messages(path, log, raw)
    finally:
        with contextlib.suppress(Exception):
            log.close()


def _read_dataflash_messages(path: Path, log: Any, raw: RawLog) -> RawLog:
    rows: dict[str, list[tuple[float, dict[str, Any]]]] = defaultdict(list)
    texts: list[str] = []
    last_t = math.nan
    all_counts: dict[str, int] = {}
    fields: dict[str, list[str]] = {}
    try:
        counts = getattr(log, "counts", None)
        id_to_name = getattr(log, "id_to_name", None)
        if counts is not None and id_to_name is not None:
            for i, c in enumerate(counts):
                if c and i in id_to_name:
                    all_counts[id_to_name[i]] = int(c)
        while True:
            msg = log.recv_match(type=DF_TYPES)
            if msg is None:
                break
            typ = msg.get_type()
            names = fields.get(typ)
            if names is None:  # decoding only the fields used is ~2x faster than to_dict()
                want = DF_FIELDS.get(typ)
                names = [c for c in msg.get_fieldnames() if want is None or c in want or c in ("TimeUS", "TimeMS")]
                fields[typ] = names
            d = {c: getattr(msg, c) for c in names}
            tu = d.get("TimeUS")
            tm = d.get("TimeMS")
            if typ == "GPS":  # its TimeMS is GPS time of week in ArduCopter <= 3.3, not the boot clock
                rows[typ].append((last_t, d))
                continue
            if isinstance(tu, (int, float)):
                last_t = tu * 1e-6
            elif isinstance(tm, (int, float)):
                last_t = tm * 1e-3
            if typ == "PARM":
                name, val = d.get("Name"), d.get("Value")
                if isinstance(name, str) and isinstance(val, (int, float)) and math.isfinite(val):
                    raw.params[name] = float(val)
                continue
            if typ == "MSG":
                if isinstance(d.get("Message"), str):
                    texts.append(d["Message"])
                continue
            rows[typ].append((last_t, d))
    except LogReadError:
        raise
    except Exception as e:
        if not rows:
            raise LogReadError(path, f"pymavlink failed while reading it ({type(e).__name__}: {e})") from None
        raw.problems.append(f"reading stopped early at a corrupt record ({type(e).__name__}: {e}); "
                            "data before it kept")
    if not rows and not raw.params and not texts:
        raise LogReadError(path, "no DataFlash messages could be read", looked_for=DF_TYPES,
                           found=tuple(all_counts))
    for typ, rr in rows.items():
        all_counts.setdefault(typ, len(rr))
    ts = {typ: np.array([r[0] for r in rr], dtype=float) for typ, rr in rows.items()}
    raw.messages = {typ: (int(c), median_rate(ts[typ]) if typ in ts else math.nan) for typ, c in all_counts.items()}
    ardupilot_vehicle(raw, texts)
    _df_series(raw, rows)
    raw.extra["texts"] = texts[:20]
    return raw


def _field(d: Mapping[str, Any], *names: str) -> Any:
    for n in names:
        if n in d:
            return d[n]
    return None


def _instance0(rr: list[tuple[float, dict[str, Any]]], *keys: str) -> list[tuple[float, dict[str, Any]]]:
    for k in keys:
        if rr and k in rr[0][1]:
            return [r for r in rr if r[1].get(k) == 0]
    return rr


def _mk(rr: list[tuple[float, dict[str, Any]]], fields: list[tuple[str, ...]], names: tuple[str, ...], source: str,
        scale: float | list[float] = 1.0) -> Series | None:
    if not rr:
        return None
    t = np.array([r[0] for r in rr], dtype=float)
    cols = []
    for alts in fields:
        vals = [_field(r[1], *alts) for r in rr]
        if all(v is None for v in vals):
            return None
        cols.append(np.array([v if isinstance(v, (int, float)) else np.nan for v in vals], dtype=float))
    v = np.column_stack(cols) * np.asarray(scale, dtype=float)
    return Series.make(t, v, names, source, ordered=True)


def _df_series(raw: RawLog, rows: dict[str, list[tuple[float, dict[str, Any]]]]) -> None:
    p = raw.params
    # motors
    rc = rows.get("RCOU", [])
    if rc:
        chans = ardupilot_motor_channels(p, raw.notes)
        key = "C" if any(k.startswith("C") and k[1:].isdigit() for k in rc[0][1]) else "Ch"
        raw.add("motors", _mk(rc, [(f"{key}{c}",) for c in chans], ("m1", "m2", "m3", "m4"),
                              f"RCOU.{key}{chans[0]}..{key}{chans[-1]}"))
    raw.add("att", _mk(rows.get("ATT", []), [("Roll",), ("Pitch",), ("Yaw",)], ("roll", "pitch", "yaw"), "ATT",
                       DEG))
    raw.add("rates", _mk(rows.get("RATE", []), [("R",), ("P",), ("Y",)], ("p", "q", "r"), "RATE.R/P/Y", DEG))
    # the mixer's roll/pitch/yaw inputs at the attitude-loop rate (FRD sense; kept native in Flight.streams)
    raw.add("mixer", _mk(rows.get("RATE", []), [("ROut",), ("POut",), ("YOut",)], ("roll", "pitch", "yaw"),
                         "RATE.ROut/POut/YOut"))
    for ek in ("XKF1", "NKF1", "EKF1"):
        rr = _instance0(rows.get(ek, []), "C", "Core")
        if rr:
            raw.add("pos", _mk(rr, [("PN",), ("PE",), ("PD",)], ("n", "e", "d"), f"{ek}.PN/PE/PD"))
            raw.add("vel", _mk(rr, [("VN",), ("VE",), ("VD",)], ("vn", "ve", "vd"), f"{ek}.VN/VE/VD"))
            _df_validity(raw, rows, ek)
            break
    imu = _instance0(rows.get("IMU", []), "I", "Instance")
    raw.add("gyro", _mk(imu, [("GyrX",), ("GyrY",), ("GyrZ",)], ("gx", "gy", "gz"), "IMU.Gyr"))
    raw.add("acc", _mk(imu, [("AccX",), ("AccY",), ("AccZ",)], ("ax", "ay", "az"), "IMU.Acc"))
    _rate_units(raw)
    if "rates" not in raw.series and "gyro" in raw.series:
        g = raw.series["gyro"]
        raw.series["rates"] = Series(g.t, g.v, ("p", "q", "r"), "IMU.Gyr (no RATE message)")
        raw.notes.append("no RATE message: body-rate states taken from the IMU gyro (ArduPilot's rate estimate "
                         "is the bias-corrected gyro; bias not removed)")
    bat = _instance0(rows.get("BAT", []) or rows.get("BATT", []), "Inst", "Instance")
    bv = _mk(bat, [("Volt",)], ("V",), "BAT.Volt") if bat else None
    if bv is None:
        bv = _mk(rows.get("CURR", []), [("Volt",)], ("V",), "CURR.Volt")
        if bv is not None and bv.n and np.median(bv.v) > 100.0:  # 3.3: centivolts
            bv = Series(bv.t, bv.v / 100.0, bv.names, "CURR.Volt/100")
    if bv is not None:
        ok = bv.v[:, 0] > 0.5
        if not np.any(ok):
            raw.notes.append(f"{bv.source} reads 0 V throughout (no battery monitor): no battery_voltage")
        else:
            raw.add("battery_voltage", Series(bv.t[ok], bv.v[ok], bv.names, bv.source))
    motb = rows.get("MOTB", [])
    if motb:
        raw.add("volt_ratio", _mk(motb, [("BatVolt",)], ("ratio",), "MOTB.BatVolt"))
    ct = rows.get("CTUN", [])
    if ct:
        if "ThO" in ct[0][1]:
            raw.add("ref:CTUN.ThO", _mk(ct, [("ThO",)], ("ThO",), "CTUN.ThO"))
            raw.add("thrust_sp", _mk(ct, [("ThO",)], ("ThO",), "CTUN.ThO"))
        if "ThH" in ct[0][1]:
            raw.add("ref:CTUN.ThH", _mk(ct, [("ThH",)], ("ThH",), "CTUN.ThH"))
        if "ThrOut" in ct[0][1]:
            s = _mk(ct, [("ThrOut",)], ("ThrOut",), "CTUN.ThrOut above THR_MIN")
            if s is not None:
                raw.add("ref:CTUN.ThrOut", Series(s.t, old_throttle_to_demand(p, s.v), s.names, s.source))
    # arming
    ev_t, ev_v = [], []
    for t, d in rows.get("EV", []):
        if d.get("Id") in (10, 11):
            ev_t.append(t)
            ev_v.append(1.0 if d["Id"] == 10 else 0.0)
    for t, d in rows.get("ARM", []):
        s = d.get("ArmState")
        if isinstance(s, (int, float)):
            ev_t.append(t)
            ev_v.append(1.0 if s else 0.0)
    if ev_t:
        t = np.array(ev_t)
        v = np.array(ev_v)
        # before the first event the vehicle was in the opposite state
        t0 = min(t.min(), min((r[0] for rr in rows.values() for r in rr if math.isfinite(r[0])), default=t.min()))
        t = np.concatenate([[t0 - 1.0], t])
        v = np.concatenate([[1.0 - v[np.argmin(t[1:])]], v])
        raw.add("armed", Series.make(t, v, ("armed",), "EV 10/11, ARM"))
    else:
        raw.notes.append("no arming events (EV 10/11 or ARM) in the log: armed assumed throughout")
    raw.thrust_curve = ardupilot_thrust_curve(p, raw.notes, has_ratio=bool(motb) or "BAT" in rows or "CURR" in rows)
    volt_ratio_series(raw)
    if raw.thrust_curve.battery_compensation and "volt_ratio" not in raw.series:
        from dataclasses import replace

        raw.thrust_curve = replace(raw.thrust_curve, battery_compensation=False)
    raw.references = ardupilot_references(p)
    _time_span(raw)


HORIZONTAL_AIDING_DF = ("BCN", "VISP", "VISO", "VISV", "OF", "FLOW", "EXTN")
"""DataFlash message types whose presence shows a horizontal position or velocity source other than GPS (beacons,
vision / external navigation, optical flow)."""


def _df_validity(raw: RawLog, rows: Mapping[str, list[tuple[float, dict[str, Any]]]], ek: str) -> None:
    """Validity of the EKF position/velocity: estimates stuck at exactly 0 while the vehicle moves (no fix, or the
    EKF not running) are invalid; a log whose GPS never gets a 3D fix is noted."""
    for key, (series, cols, states) in VALIDITY_GROUPS.items():
        why = f"{ek} {'/'.join(states)} exactly 0: no estimate"
        combine_validity(raw, key, zero_validity(raw.series.get(series), cols, why, raw.series.get("att")))
    gps = [d.get("Status") for _, d in rows.get("GPS", [])]
    if gps and not any(isinstance(x, (int, float)) and x >= 3 for x in gps) and \
            not any(raw.messages.get(k, (0,))[0] for k in HORIZONTAL_AIDING_DF):
        raw.notes.append(f"GPS never reached a 3D fix and the log shows no beacon, vision or optical flow: the "
                         f"{ek} horizontal position is dead reckoning (kept where it is not exactly 0)")


def _firmware_version(fw: str) -> tuple[int, int] | None:
    m = re.search(r"V(\d+)\.(\d+)", fw)
    return (int(m.group(1)), int(m.group(2))) if m else None


def _rate_units(raw: RawLog) -> None:
    """RATE.R/P/Y is in centidegrees/s in ArduCopter <= 3.3 and in degrees/s later: tell from the IMU gyro.

    The least-squares ratio of RATE (read as deg/s) to the gyro is ~1 or ~100; without a gyro the firmware
    version decides.
    """
    r, g = raw.series.get("rates"), raw.series.get("gyro")
    if r is None or r.n < 10:
        return
    scale = None
    if g is not None and g.n >= 10:
        gi = np.column_stack([np.interp(r.t, g.t, g.v[:, j]) for j in range(3)])
        den = float(np.sum(gi * gi))
        if den > 0 and math.isfinite(den):
            k = float(np.sum(r.v * gi)) / den
            if math.isfinite(k) and 20.0 < k < 500.0:
                scale, why = 0.01, f"RATE/IMU gyro ratio {k:.0f}"
    if scale is None and g is None:
        ver = _firmware_version(raw.firmware)
        if ver is not None and ver < (3, 4):
            scale, why = 0.01, f"firmware {raw.firmware}"
    if scale is not None:
        raw.series["rates"] = Series(r.t, r.v * scale, r.names, r.source + " [cdeg/s]")
        raw.notes.append(f"RATE.R/P/Y logged in centidegrees/s ({why}): scaled by 1/100")


def _time_span(raw: RawLog) -> None:
    t0 = [s.t[0] for s in raw.series.values() if s.n]
    t1 = [s.t[-1] for s in raw.series.values() if s.n]
    if t0:
        raw.t_start, raw.t_end = float(min(t0)), float(max(t1))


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
    for t, m in by.get("PARAM_VALUE", []):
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
        from .ulog import px4_vehicle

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
        from .logcommon import quat_to_euler_zyx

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
        from .ulog import px4_thrust_curve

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
    _time_span(raw)
