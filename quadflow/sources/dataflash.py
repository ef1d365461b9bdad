"""ArduPilot DataFlash logs (.bin binary, .log text) via pymavlink: framing scan and RawLog extraction.


Each reader extracts a :class:`~quadflow.sources.rawlog.RawLog` in the autopilot's own frames (NED/FRD,
radians, metres) and raw motor outputs in motor order; every conversion to the model convention happens in
:func:`quadflow.sources.convert.build_flights`.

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
"""

from __future__ import annotations

import contextlib
import math
import re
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
    old_throttle_to_demand,
    volt_ratio_series,
)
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
    time_span,
    zero_validity,
)

DEG = math.pi / 180.0


_EKF = ("C", "Core", "PN", "PE", "PD", "VN", "VE", "VD")
DF_FIELDS: dict[str, tuple[str, ...] | None] = {
    "PARM": ("Name", "Value"), "MSG": ("Message",), "RCOU": None, "ATT": ("Roll", "Pitch", "Yaw"),
    "RATE": ("R", "P", "Y", "ROut", "POut", "YOut", "RDes", "PDes", "YDes"),
    "IMU": ("I", "Instance", "GyrX", "GyrY", "GyrZ", "AccX", "AccY", "AccZ"),
    "EKF1": _EKF, "NKF1": _EKF, "XKF1": _EKF, "CTUN": ("ThO", "ThH", "ThrOut"), "CURR": ("Volt",),
    "BAT": ("Inst", "Instance", "Volt"), "BATT": ("Inst", "Instance", "Volt"), "MOTB": ("BatVolt",),
    "EV": ("Id",), "ARM": ("ArmState",), "GPS": ("I", "Instance", "Status"),
}
"""DataFlash message types read and the fields taken from each (None: all; TimeUS/TimeMS always)."""
DF_TYPES = list(DF_FIELDS)
MOTOR_LOOKED_FOR_DF = ("RCOU (C1..C4 or Ch1..Ch4)",)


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
    # the attitude loop's rate set-points (FRD deg/s; kept native in Flight.streams as rate_sp)
    raw.add("rate_sp", _mk(rows.get("RATE", []), [("RDes",), ("PDes",), ("YDes",)], ("p", "q", "r"),
                           "RATE.RDes/PDes/YDes", DEG))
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
                raw.add("ref:CTUN.ThrOut", Series(s.t, np.asarray(old_throttle_to_demand(p, s.v)), s.names, s.source))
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
        te = np.array(ev_t)
        ve = np.array(ev_v)
        # before the first event the vehicle was in the opposite state
        t0 = min(te.min(), min((r[0] for rr in rows.values() for r in rr if math.isfinite(r[0])), default=te.min()))
        te = np.concatenate([[t0 - 1.0], te])
        ve = np.concatenate([[1.0 - ve[np.argmin(te[1:])]], ve])
        raw.add("armed", Series.make(te, ve, ("armed",), "EV 10/11, ARM"))
    else:
        raw.notes.append("no arming events (EV 10/11 or ARM) in the log: armed assumed throughout")
    raw.thrust_curve = ardupilot_thrust_curve(p, raw.notes, has_ratio=bool(motb) or "BAT" in rows or "CURR" in rows)
    volt_ratio_series(raw)
    if raw.thrust_curve.battery_compensation and "volt_ratio" not in raw.series:
        from dataclasses import replace

        raw.thrust_curve = replace(raw.thrust_curve, battery_compensation=False)
    raw.references = ardupilot_references(p)
    time_span(raw)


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
        sp = raw.series.get("rate_sp")
        if sp is not None:
            raw.series["rate_sp"] = Series(sp.t, sp.v * scale, sp.names, sp.source + " [cdeg/s]")
        raw.notes.append(f"RATE.R/P/Y logged in centidegrees/s ({why}): scaled by 1/100")
