"""What every log reader shares: frames, angles, thrust curves, time alignment, segments, noise.

The readers (:mod:`quadflow.sources.mavlink`, :mod:`quadflow.sources.ulog`) only *extract*: each fills a
:class:`RawLog` with time series in the autopilot's own units and frames (NED world, FRD body, radians, metres,
raw motor outputs in motor order) on the log's own clock [s]. :func:`build_flights` then does every conversion
once, here:

Frames (DESIGN.md §7)
    PX4 and ArduPilot log a North-East-Down world frame and a Front-Right-Down body frame. The model uses z up
    and a Front-Left-Up body. Both frames are rotated by pi about x, ``T = diag(1, -1, -1)``:

    - positions and velocities ``(x, y, z)_NED -> (x, -y, -z)`` (North-West-Up),
    - body rates and body vectors (gyro, accelerometer) ``(p, q, r)_FRD -> (p, -q, -r)`` (FLU),
    - ZYX Euler angles ``(phi, theta, psi) -> (phi, -theta, -psi)``, because ``T R(phi, theta, psi) T =
      R(phi, -theta, -psi)`` for the ZYX rotation matrix ``R`` (body to world). Yaw is unwrapped (continuous,
      no 2 pi jumps) before it is interpolated.

    Quaternions are scalar first ``(w, x, y, z)``, body FRD to world NED (PX4 ``vehicle_attitude.q``,
    MAVLink ATTITUDE_QUATERNION, ArduPilot XKQ/NKQ); :func:`quat_to_euler_zyx` gives ZYX Euler angles.
    The accelerometer channels keep the specific force (what an IMU measures: +g upwards at rest, so
    ``acc_z ~ +9.81`` in FLU).

Commands (:class:`ThrustCurve`)
    The paper's rotor model is ``F_i = b u_i^2`` with ``b`` the thrust of one rotor at full command. From the
    raw output the reader computes the PWM (or ESC) fraction ``p``, then the autopilot's own thrust model gives
    the thrust fraction ``T = F / F_max`` in [0, 1]:

    - ArduPilot: ``a = (p - spin_min) / (spin_max - spin_min)`` clipped to [0, 1] (MOT_SPIN_MIN/MAX; ArduCopter
      <= 3.3: ``spin_min = THR_MIN/1000``, ``spin_max = (MOT_THST_MAX RC3_MAX - RC3_MIN)/(RC3_MAX - RC3_MIN)``,
      from its AP_Motors::apply_thrust_curve_and_volt_scaling); battery compensation undone
      with the voltage ratio ``r`` (MOTB.BatVolt, else battery voltage / MOT_BAT_VOLT_MAX): ``a' = a r``;
      ``T = (1 - e) a' + e a'^2`` with ``e = MOT_THST_EXPO``: the thrust as a fraction of the full-battery
      maximum, ArduPilot's own model (AP_Motors thrust linearisation), so ``b`` stays constant as the battery
      sags. (ArduPilot's motor thrust demand is ``T / lift_max``; its collective CTUN.ThO is ``~ T``.)
    - PX4: ``actuator_motors`` already is ``T``; ``actuator_outputs`` PWM ``p = (pwm - PWM_MAIN_MIN) /
      (PWM_MAIN_MAX - PWM_MAIN_MIN)`` or a UAVCAN ESC command ``p = out / 8191``, ``T = (1 - f) p + f p^2`` with
      ``f = THR_MDL_FAC``.

    The input written to the Flight is **u = sqrt(T)**, so that ``F_i = b u_i^2`` holds exactly under the log's
    thrust model and hover needs ``sum(u_i^2) = m g / b``. ``meta.thrust_curve`` records every constant used and
    ``thrust_curve="pwm"`` switches to ``u = a`` (the bare throttle fraction, i.e. thrust assumed ``~ a^2``).

Time alignment
    One uniform grid per segment at ``rate`` Hz (default: the faster of the attitude and motor-output median
    rates, rounded to a nearby round number, see :func:`choose_rate`). Commands are a zero-order hold of the
    last motor output (the autopilot holds its outputs too); states and measurements are linearly
    interpolated (angles on the unwrapped yaw). A channel with no sample for more than ``gap_factor`` of its
    own median periods has a gap: it is listed in ``meta.gaps`` (segment time) and ``meta.notes`` and the values
    across it are held/interpolated, never silently. A gap in the motor outputs or attitude longer than
    ``split_gap`` seconds splits the segment.

Airborne segments (:func:`detect_airborne`)
    From the motion and the thrust, not from arming flags or land detectors alone. Motor runs (armed when the
    log says, mean throttle of motors 1-4 above ``idle_margin`` of the spin range, not landed where a land
    detector is logged) are only candidates: a quadrotor leaves the ground only when its thrust nears its
    weight, so the vehicle can be airborne only while the mean thrust fraction is at least
    :data:`LIFT_FRACTION` of the run's hover thrust; after motor activity below that (spin-up, attitude-
    controller wind-up on the ground) the take-off is when the roll/pitch leaves the attitude it had at rest or
    the vehicle climbs (:data:`DEPARTURE_ATT`, :data:`DEPARTURE_CLIMB`), the landing when it comes to rest
    again; a lift phase without any such motion is a ground run. Runs shorter than ``min_segment`` are dropped.

Damaged input
    The readers walk each file's framing first (:func:`scan_records` with a :class:`RecordScanner` per format):
    damaged bytes are skipped up to the next offset where valid records chain, a tail without valid records
    (zero padding, however long) is not read, and the parsers see only the valid records, so time and memory
    are bounded by the valid content. Samples whose timestamps run backwards or lie isolated far from the rest
    (:func:`damaged_times`) and physically impossible values (:data:`PLAUSIBLE`) are dropped; what was dropped
    is in ``RawLog.problems`` (``quadflow info``, the Flight's notes and its report).

Validity (:data:`VALIDITY_GROUPS`)
    An estimate the estimator marks invalid (PX4 ``xy_valid`` ... = 0, MAVLink estimator flags) or that is stuck
    at exactly 0 while the vehicle moves (an EKF without a fix) does not become a state: the channel is missing
    (all NaN) for the segment, with the reason in the notes.
"""

from __future__ import annotations

import contextlib
import math
import mmap
import os
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..errors import ConfigError, LogReadError
from ..flight import Flight, FlightMeta
from ..frames import T_FLIP, euler_ned_to_zup, rotation_zyx, vec_ned_to_zup  # noqa: F401 (re-exported)
from ..model import STATE_NAMES
from ..numerics import noise_estimates
from ..params import RotorLayout

NICE_RATES: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0, 5.0, 10.0, 20.0, 25.0, 50.0, 100.0, 200.0, 250.0, 400.0,
                                 500.0, 1000.0)
MAX_GRID_SAMPLES = 4_000_000
"""No segment grid is built larger than this (bounds memory on corrupt clocks)."""


# ---------------------------------------------------------------------------------------------------- frames
# rotation_zyx, vec_ned_to_zup, euler_ned_to_zup, T_FLIP: quadflow.frames (one definition for readers, writers, FMU)


def quat_to_euler_zyx(q: np.ndarray) -> np.ndarray:
    """Scalar-first unit quaternions (..., 4) ``(w, x, y, z)`` -> ZYX Euler angles (..., 3) [rad].

    Same frames in and out (a body->NED quaternion gives NED/FRD Euler angles). Quaternions are normalised
    first; a zero quaternion gives NaN.
    """
    q = np.asarray(q, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    phi = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    theta = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    psi = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([phi, theta, psi], axis=-1)


def unwrap_angle(a: np.ndarray) -> np.ndarray:
    """Remove 2 pi jumps from an angle sequence (N,) [rad]."""
    a = np.asarray(a, dtype=np.float64)
    return np.unwrap(a) if a.size else a


# ---------------------------------------------------------------------------------------------------- series
@dataclass
class Series:
    """Samples of one signal group on the log's clock.

    ``t`` (n,) [s], strictly increasing after :meth:`clean`; ``v`` (n, k); ``names`` the k column names;
    ``source`` the message/field it came from (for notes and errors); ``dropped`` how many samples
    :meth:`clean` removed because their timestamps were damaged (see :func:`damaged_times`).
    """

    t: np.ndarray
    v: np.ndarray
    names: tuple[str, ...]
    source: str
    dropped: int = 0

    @classmethod
    def make(cls, t: Sequence[float] | np.ndarray, v: Sequence[Any] | np.ndarray, names: Sequence[str],
             source: str, *, ordered: bool = False) -> Series:
        """Build and clean: float64, rows with a non-finite time or value dropped, sorted, duplicates removed.

        ``ordered``: the samples are in the order the log recorded them, whose clock never runs backwards: the
        samples whose timestamps break that order or lie isolated far from the rest are damaged and dropped
        (:func:`damaged_times`) instead of being sorted into place."""
        tt = np.asarray(t, dtype=np.float64).reshape(-1)
        vv = np.asarray(v, dtype=np.float64)
        if vv.ndim == 1:
            vv = vv.reshape(-1, 1)
        vv = vv.reshape(tt.shape[0], -1) if tt.shape[0] else np.zeros((0, len(names)))
        s = cls(tt, vv, tuple(names), source)
        s.clean(ordered=ordered)
        return s

    def clean(self, *, ordered: bool = False) -> None:
        ok = np.isfinite(self.t) & np.all(np.isfinite(self.v), axis=1)
        t, v = self.t[ok], self.v[ok]
        if ordered and t.size > 1:
            bad = damaged_times(t)
            if np.any(bad):
                self.dropped += int(bad.sum())
                t, v = t[~bad], v[~bad]
        if t.size > 1 and np.any(np.diff(t) <= 0):
            order = np.argsort(t, kind="stable")
            t, v = t[order], v[order]
            keep = np.concatenate([[True], np.diff(t) > 0])
            t, v = t[keep], v[keep]
        self.t, self.v = t, v

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    def median_rate(self) -> float:
        """Median sample rate [Hz] (0 with fewer than 2 samples)."""
        return median_rate(self.t)

    def window(self, t0: float, t1: float) -> Series:
        m = (self.t >= t0) & (self.t <= t1)
        return Series(self.t[m], self.v[m], self.names, self.source)


ISOLATION_GAP_S = 60.0
"""A run of samples separated from the rest of its series by more than this [s] (and 1000 median periods) and
holding under 1 % of the samples is taken to carry damaged timestamps."""


def damaged_times(t: np.ndarray) -> np.ndarray:
    """Mask (n,) of samples whose timestamps are damaged, for ``t`` in recording order.

    A log's clock does not run backwards within one message type, so the samples outside the longest
    non-decreasing subsequence are damaged (a flipped timestamp byte shows as a spike forwards or backwards);
    then runs of samples isolated from the bulk by a jump of more than :data:`ISOLATION_GAP_S` and 1000 median
    periods that hold fewer than 1 % of the samples (at most 50) are damaged too (a spike at either end, or a
    jump of 2^32 us)."""
    n = t.shape[0]
    bad = np.zeros(n, dtype=bool)
    if n < 2:
        return bad
    d = np.diff(t)
    if np.any(d < 0):
        keep = _longest_nondecreasing(t)
        bad = ~keep
    if n < 20:
        return bad
    idx = np.flatnonzero(~bad)
    tk = t[idx]
    dk = np.diff(tk)
    pos = dk[dk > 0]
    if pos.size == 0:
        return bad
    lim = max(ISOLATION_GAP_S, 1000.0 * float(np.median(pos)))
    cuts = np.flatnonzero(dk > lim)
    if cuts.size == 0:
        return bad
    starts = np.concatenate([[0], cuts + 1])
    ends = np.concatenate([cuts + 1, [tk.size]])
    sizes = ends - starts
    small = sizes < min(50, max(1, int(0.01 * tk.size)) + 1)
    if np.all(small):
        return bad
    for a, b, sm in zip(starts, ends, small):
        if sm:
            bad[idx[a:b]] = True
    return bad


def _longest_nondecreasing(t: np.ndarray) -> np.ndarray:
    """Mask of one longest non-decreasing subsequence of ``t`` (patience sorting, O(n log n))."""
    import bisect

    n = t.shape[0]
    tails: list[float] = []
    tails_i: list[int] = []
    prev = np.full(n, -1, dtype=np.int64)
    for i, x in enumerate(t.tolist()):
        j = bisect.bisect_right(tails, x)
        if j == len(tails):
            tails.append(x)
            tails_i.append(i)
        else:
            tails[j] = x
            tails_i[j] = i
        prev[i] = tails_i[j - 1] if j > 0 else -1
    keep = np.zeros(n, dtype=bool)
    k = tails_i[-1]
    while k >= 0:
        keep[k] = True
        k = int(prev[k])
    return keep


def median_rate(t: np.ndarray) -> float:
    """Median sample rate [Hz] of sample times ``t`` (n,) [s]; 0 when it cannot be told."""
    if t.shape[0] < 2:
        return 0.0
    d = np.diff(t)
    d = d[d > 0]
    if d.size == 0:
        return 0.0
    med = float(np.median(d))
    return 1.0 / med if med > 0 else 0.0


def choose_rate(*rates: float) -> float:
    """The grid rate [Hz]: the fastest of ``rates`` rounded to the nearest (in log ratio) of :data:`NICE_RATES`.

    The attitude estimate and the motor outputs are what identification needs; sampling faster than the
    faster of the two only interpolates, slower throws information away.
    """
    r = max([x for x in rates if x > 0 and math.isfinite(x)], default=0.0)
    if r <= 0:
        return 0.0
    return min(NICE_RATES, key=lambda n: abs(math.log(n / r)))


def resample_linear(s: Series, grid: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``s`` on ``grid`` (m,), shape (m, k); the ends are held."""
    out = np.empty((grid.shape[0], s.v.shape[1]))
    for j in range(s.v.shape[1]):
        out[:, j] = np.interp(grid, s.t, s.v[:, j])
    return out


def resample_hold(s: Series, grid: np.ndarray) -> np.ndarray:
    """Zero-order hold of the last sample at or before each grid time, shape (m, k); before the first: first."""
    idx = np.searchsorted(s.t, grid, side="right") - 1
    return s.v[np.clip(idx, 0, s.n - 1)]


def find_gaps(t: np.ndarray, t0: float, t1: float, max_gap: float) -> list[tuple[float, float]]:
    """Intervals inside ``[t0, t1]`` longer than ``max_gap`` [s] with no sample in ``t`` (sorted)."""
    inside = t[(t >= t0) & (t <= t1)]
    edges = np.concatenate([[t0], inside, [t1]])
    d = np.diff(edges)
    idx = np.flatnonzero(d > max_gap)
    return [(float(edges[i]), float(edges[i + 1])) for i in idx]


def state_gap_limit(s: Series, gap_factor: float) -> float:
    """Gap threshold [s] of a series: ``gap_factor`` median periods (at least 0.05 s)."""
    r = s.median_rate()
    return max(gap_factor / r, 0.05) if r > 0 else math.inf


# ---------------------------------------------------------------------------------------------------- damaged files
RESYNC_WINDOW = 1 << 20
"""After damage, the next valid record is searched for in this many bytes [B] before the rest is only sampled."""
TAIL_PROBES = 16
"""Evenly spaced samples of the file beyond the resync window checked for valid records (a zero tail stops)."""
PROBE_BYTES = 64 * 1024


@dataclass
class ByteScan:
    """Where the valid records of a log file lie (see :func:`scan_records`).

    ``spans`` are the byte ranges ``[a, b)`` of unbroken chains of valid records; ``damaged`` the
    ``(offset, length)`` of bytes skipped between them (no valid record could start there); ``lead`` the bytes
    before the first record; ``tail`` ``(offset, length)`` of an end of the file in which no valid record was
    found within :data:`RESYNC_WINDOW` bytes nor in :data:`TAIL_PROBES` samples of the rest (zero padding, a
    wiped card): not read; ``partial`` the bytes of a last record that runs past the end of the file.
    """

    size: int
    spans: list[tuple[int, int]] = field(default_factory=list)
    damaged: list[tuple[int, int]] = field(default_factory=list)
    lead: int = 0
    tail: tuple[int, int] | None = None
    tail_zero: bool = False
    partial: int = 0
    records: int = 0
    unit: str = "record"

    @property
    def clean(self) -> bool:
        """True when the valid records are the whole file, in one chain (no copy needed)."""
        return (len(self.spans) == 1 and self.spans[0] == (0, self.size)) or (self.size == 0)

    @property
    def damaged_bytes(self) -> int:
        return sum(n for _, n in self.damaged)

    @property
    def valid_bytes(self) -> int:
        return sum(b - a for a, b in self.spans)

    def summary(self) -> dict[str, Any]:
        """JSON-ready facts for ``Flight.meta.extra["damage"]``."""
        return {"file_bytes": self.size, "valid_bytes": self.valid_bytes, "records": self.records,
                "damaged_spans": len(self.damaged), "damaged_bytes": self.damaged_bytes,
                "first_damage_offset": self.damaged[0][0] if self.damaged else None,
                "leading_bytes_skipped": self.lead, "tail_offset": self.tail[0] if self.tail else None,
                "tail_bytes_not_read": self.tail[1] if self.tail else 0, "partial_last_record_bytes": self.partial}

    def problems(self) -> list[str]:
        """What was skipped, in words (for ``raw.problems``: ``info`` prints them, Flight notes carry them)."""
        out = []
        if self.lead:
            out.append(f"{self.lead} byte(s) before the first valid {self.unit} skipped")
        if self.damaged:
            off = ", ".join(f"{o:,}" for o, _ in self.damaged[:3]) + (", ..." if len(self.damaged) > 3 else "")
            mean = self.valid_bytes / max(self.records, 1)
            out.append(f"damaged data: {self.damaged_bytes:,} byte(s) in {len(self.damaged)} span(s) skipped (at byte "
                       f"{off}; about {max(1, round(self.damaged_bytes / max(mean, 1.0))):,} {self.unit}(s) lost); "
                       f"reading resumed at the next valid {self.unit} each time")
        if self.tail and not self.tail_zero:
            out.append(f"the last {self.tail[1]:,} byte(s) of the file (from byte {self.tail[0]:,}) hold no valid "
                       f"{self.unit}: not read")
        return out

    def notes(self) -> list[str]:
        out = []
        if self.tail and self.tail_zero:
            out.append(f"the file ends with {self.tail[1]:,} byte(s) of zeros (from byte {self.tail[0]:,}; padding "
                       "or a wiped end): not read")
        if self.partial:
            out.append(f"the file ends inside a {self.unit} ({self.partial} byte(s) of an incomplete last "
                       f"{self.unit}): cut while being written or copied")
        return out


class RecordScanner:
    """The framing of one log format, for :func:`scan_records` (subclasses: DataFlash, tlog, ULog, text).

    ``run(data, pos)`` walks valid records from ``pos`` (registering formats as it goes) and returns
    ``(stop, n, why)`` with ``why`` "eof", "partial" (a record runs past the end) or "damage";
    ``peek(data, pos)`` is the end of the valid record at ``pos`` or None, without side effects;
    ``find(data, pos, end)`` the first offset in ``[pos, end)`` where a record might start, or -1.
    """

    chain = 2
    unit = "record"

    def run(self, data: Any, pos: int) -> tuple[int, int, str]:  # pragma: no cover - interface
        raise NotImplementedError

    def peek(self, data: Any, pos: int) -> int | None:  # pragma: no cover - interface
        raise NotImplementedError

    def find(self, data: Any, pos: int, end: int) -> int:  # pragma: no cover - interface
        raise NotImplementedError

    def chains(self, data: Any, pos: int) -> bool:
        """``chain`` valid records in a row start at ``pos`` (or valid records up to the end of the file)."""
        size = len(data)
        for _ in range(self.chain):
            if pos == size:
                return True
            end = self.peek(data, pos)
            if end is None:
                return False
            pos = end
        return True


def _next_valid(data: Any, pos: int, sc: RecordScanner) -> int | None:
    """The first offset >= ``pos`` where a chain of valid records starts: searched in :data:`RESYNC_WINDOW` bytes,
    then in :data:`TAIL_PROBES` evenly spaced samples of the rest; None when neither finds one."""
    size = len(data)

    def search(a: int, b: int) -> int | None:
        while a < b:
            q = sc.find(data, a, b)
            if q < 0:
                return None
            if sc.chains(data, q):
                return q
            a = q + 1
        return None

    limit = min(size, pos + RESYNC_WINDOW)
    q = search(pos, limit)
    if q is not None or limit >= size:
        return q
    rest = size - limit
    for k in range(TAIL_PROBES + 1):
        a = limit + (rest * k) // (TAIL_PROBES + 1) if k < TAIL_PROBES else max(limit, size - PROBE_BYTES)
        q = search(a, min(size, a + PROBE_BYTES))
        if q is not None:
            return q
    return None


def _looks_zero(data: Any, pos: int) -> bool:
    """Whether the file from ``pos`` is zeros: its first :data:`RESYNC_WINDOW` bytes and :data:`TAIL_PROBES`
    samples of 4 kB of the rest."""
    size = len(data)
    first = data[pos:min(size, pos + RESYNC_WINDOW)]
    if first.count(0) != len(first):
        return False
    rest0 = pos + len(first)
    for k in range(TAIL_PROBES + 1):
        a = rest0 + ((size - rest0) * k) // TAIL_PROBES
        chunk = data[max(rest0, min(a, size - 4096)):min(size, a + 4096)]
        if chunk.count(0) != len(chunk):
            return False
    return True


def scan_records(data: Any, start: int, sc: RecordScanner) -> ByteScan:
    """Walk the records of ``data`` (bytes or an mmap) from ``start`` and resynchronise after damage.

    Time and memory are bounded by the valid content: damage is skipped by searching for the next offset where
    ``sc.chain`` valid records follow each other, at most :data:`RESYNC_WINDOW` bytes ahead and then in
    :data:`TAIL_PROBES` samples of the rest of the file; when neither finds a record the rest is the tail.
    """
    size = len(data)
    scan = ByteScan(size=size, lead=start, unit=sc.unit)
    pos = span0 = start
    while pos < size:
        stop, n, why = sc.run(data, pos)
        scan.records += n
        pos = stop
        if why == "eof" or pos >= size:
            break
        if why == "partial":
            # a last record cut by the end of the file, or damage that looks like one: resynchronise if there
            # is a valid record further on, else it is the end
            nxt = _next_valid(data, pos + 1, sc)
            if nxt is None:
                scan.partial = size - pos
                break
        else:
            nxt = _next_valid(data, pos + 1, sc)
        if pos > span0:
            scan.spans.append((span0, pos))
        if nxt is None:
            scan.tail = (pos, size - pos)
            scan.tail_zero = _looks_zero(data, pos)
            span0 = pos = size
            break
        scan.damaged.append((pos, nxt - pos))
        pos = span0 = nxt
    end = min(pos, size) if not scan.partial else size - scan.partial
    if end > span0:
        scan.spans.append((span0, end))
    return scan


@contextlib.contextmanager
def valid_copy(path: str | os.PathLike[str], scan: ByteScan, prefix: bytes = b"") -> Iterator[str]:
    """The path of a file holding only the valid records of ``path`` (``prefix`` first): ``path`` itself when the
    scan found nothing to drop, else a temporary copy of the valid spans (removed afterwards)."""
    if scan.clean and not prefix:
        yield str(path)
        return
    fd, tmp = tempfile.mkstemp(prefix="quadflow-valid-", suffix=Path(path).suffix)
    try:
        with os.fdopen(fd, "wb") as out, open(path, "rb") as src:
            out.write(prefix)
            for a, b in scan.spans:
                src.seek(a)
                left = b - a
                while left > 0:
                    chunk = src.read(min(left, 1 << 20))
                    if not chunk:
                        break
                    out.write(chunk)
                    left -= len(chunk)
        yield tmp
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


@contextlib.contextmanager
def mapped(path: str | os.PathLike[str]) -> Iterator[Any]:
    """A read-only mmap of ``path`` (b"" for an empty file): the scanners read it without loading the file."""
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size == 0:
            yield b""
            return
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            yield mm
        finally:
            mm.close()


# ---------------------------------------------------------------------------------------------------- thrust
@dataclass(frozen=True)
class ThrustCurve:
    """Raw motor output -> PWM fraction ``p`` -> throttle ``a`` -> thrust fraction ``T`` -> command u = sqrt(T).

    ``kind`` "ardupilot" (PWM, spin range, MOT_THST_EXPO, battery compensation), "px4_pwm" (PWM_MAIN_MIN/MAX,
    THR_MDL_FAC), "px4_uavcan" (0..8191 ESC command, THR_MDL_FAC), "px4_normalized" (actuator_motors, already
    T). ``u_mode`` "sqrt_thrust" (default, u = sqrt(T)) or "pwm" (u = a).
    """

    kind: str
    out_min: float = 1000.0
    out_max: float = 2000.0
    spin_min: float = 0.0
    spin_max: float = 1.0
    expo: float = 0.0
    battery_compensation: bool = False
    u_mode: str = "sqrt_thrust"
    sources: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (self.out_max > self.out_min):
            raise ConfigError(f"thrust curve: output range [{self.out_min}, {self.out_max}] is empty")
        if not (0.0 <= self.spin_min < self.spin_max <= 1.0):
            raise ConfigError(f"thrust curve: spin range [{self.spin_min}, {self.spin_max}] must lie in [0, 1]")
        if not (-1.0 <= self.expo <= 1.0):
            raise ConfigError(f"thrust curve: expo {self.expo} must lie in [-1, 1]")
        if self.u_mode not in ("sqrt_thrust", "pwm"):
            raise ConfigError(f"thrust curve: u_mode {self.u_mode!r} must be 'sqrt_thrust' or 'pwm'")

    def fraction(self, raw: np.ndarray) -> np.ndarray:
        """Output fraction ``p`` in [0, 1] of raw outputs (PWM us, ESC counts or normalised), same shape."""
        if self.kind == "px4_normalized":
            return np.clip(raw, 0.0, 1.0)
        return np.clip((np.asarray(raw, dtype=np.float64) - self.out_min) / (self.out_max - self.out_min), 0.0, 1.0)

    def throttle(self, raw: np.ndarray) -> np.ndarray:
        """Throttle ``a`` in [0, 1]: the fraction above the spin range (ArduPilot) or ``p`` (PX4)."""
        p = self.fraction(raw)
        return np.clip((p - self.spin_min) / (self.spin_max - self.spin_min), 0.0, 1.0)

    def thrust(self, raw: np.ndarray, volt_ratio: np.ndarray | float = 1.0) -> np.ndarray:
        """Thrust fraction ``T = F / F_max`` in [0, 1] of raw outputs (n, k); ``volt_ratio`` (n, 1) or scalar."""
        a = self.throttle(raw)
        if self.kind == "px4_normalized":
            return a
        e = self.expo
        if self.battery_compensation:
            a = np.clip(a * np.clip(np.asarray(volt_ratio, dtype=np.float64), 0.1, 1.0), 0.0, 1.0)
        return np.clip((1.0 - e) * a + e * a * a, 0.0, 1.0)

    def command(self, raw: np.ndarray, volt_ratio: np.ndarray | float = 1.0) -> np.ndarray:
        """The Flight input u in [0, 1] (see module docstring)."""
        if self.u_mode == "pwm":
            return self.throttle(raw)
        return np.sqrt(self.thrust(raw, volt_ratio))

    def describe(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "kind": self.kind, "out_min": self.out_min, "out_max": self.out_max, "spin_min": self.spin_min,
            "spin_max": self.spin_max, "expo": self.expo, "battery_compensation": self.battery_compensation,
            "u_mode": self.u_mode, "sources": dict(self.sources),
        }
        if self.u_mode == "pwm":
            d["u_definition"] = "u = a, the throttle fraction of the spin range (thrust curve not applied)"
        else:
            d["u_definition"] = ("u = sqrt(T), T = thrust fraction from the log's thrust model "
                                 "(T = (1-e) a + e a^2 of the throttle a), so F_i = b u_i^2 with b = full thrust")
        return d


def apply_thrust_curve_option(tc: ThrustCurve, option: Any) -> ThrustCurve:
    """Apply the user's ``thrust_curve`` override: None (the log's own), "pwm", a float expo or a dict."""
    try:
        return _apply_option(tc, option)
    except TypeError as e:
        raise ConfigError(f"thrust_curve={option!r}: {e}") from None


def _apply_option(tc: ThrustCurve, option: Any) -> ThrustCurve:
    if option is None:
        return tc
    if isinstance(option, str):
        if option == "pwm":
            return replace(tc, u_mode="pwm")
        if option in ("log", "sqrt_thrust"):
            return tc
        raise ConfigError(f"thrust_curve={option!r} is not one of None, 'log', 'pwm', an expo float or a dict")
    if isinstance(option, (int, float)) and not isinstance(option, bool):
        return replace(tc, expo=float(option), sources={**tc.sources, "expo": "user"})
    if isinstance(option, Mapping):
        allowed = ("out_min", "out_max", "spin_min", "spin_max", "expo", "battery_compensation", "u_mode")
        bad = [k for k in option if k not in allowed]
        if bad:
            raise ConfigError(f"thrust_curve keys {bad} unknown; allowed: {list(allowed)}")
        return replace(tc, **dict(option), sources={**tc.sources, **{k: "user" for k in option}})
    raise ConfigError(f"thrust_curve={option!r} is not one of None, 'log', 'pwm', an expo float or a dict")


# ---------------------------------------------------------------------------------------------------- raw log
PLAUSIBLE: dict[str, tuple[float, float]] = {
    "motors": (-1.0, 10000.0), "att": (-7.0, 7.0), "rates": (-50.0, 50.0), "gyro": (-50.0, 50.0),
    "acc": (-500.0, 500.0), "pos": (-1e6, 1e6), "vel": (-300.0, 300.0), "battery_voltage": (0.0, 200.0),
    "volt_ratio": (0.0, 5.0), "rotor_speed": (-1e4, 1e4), "armed": (0.0, 1.0), "landed": (0.0, 1.0),
}
"""Physically possible range of each RawLog series (autopilot units: rad, rad/s, m/s^2, m, m/s, V, PWM or
normalised outputs); samples outside are damaged records."""


@dataclass
class RawLog:
    """What a reader extracts, in the autopilot's units and frames (see module docstring).

    ``series`` keys (all optional except ``motors``): ``motors`` raw outputs (n, 4) in motor order 1..4,
    ``att`` ZYX Euler NED/FRD [rad] (n, 3), ``rates`` FRD [rad/s], ``pos`` / ``vel`` NED [m, m/s], ``gyro`` FRD
    [rad/s], ``acc`` FRD [m/s^2], ``battery_voltage`` [V] (n, 1), ``volt_ratio`` (n, 1) (ArduPilot
    MOTB.BatVolt or V / MOT_BAT_VOLT_MAX), ``rotor_speed`` [rad/s] (n, 4), ``armed`` and ``landed`` (n, 1) 0/1
    step signals, and ``ref:<name>`` reference signals in thrust-fraction units whose segment median goes into
    references.
    """

    path: str
    kind: str
    autopilot: str = "unknown"
    firmware: str = ""
    board: str = ""
    vehicle_type: str = "unknown"
    is_quad: bool | None = None
    frame: str = ""
    layout: RotorLayout | None = None
    params: dict[str, float] = field(default_factory=dict)
    series: dict[str, Series] = field(default_factory=dict)
    messages: dict[str, tuple[int, float]] = field(default_factory=dict)
    thrust_curve: ThrustCurve | None = None
    references: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    motor_looked_for: tuple[str, ...] = ()
    t_start: float = math.nan
    t_end: float = math.nan
    extra: dict[str, Any] = field(default_factory=dict)
    dropped_times: dict[str, int] = field(default_factory=dict)
    dropped_values: dict[str, int] = field(default_factory=dict)

    def add(self, key: str, s: Series | None) -> None:
        """Keep ``s`` as ``series[key]`` after dropping physically impossible samples (:data:`PLAUSIBLE`, e.g. a
        flipped byte in a record that still framed correctly); what was dropped goes to ``problems``."""
        if s is None or s.n == 0:
            return
        if key != "rates":  # RATE may still be in centidegrees here (mavlink._rate_units): checked in sanitize()
            s = self._plausible(key, s)
        if s.dropped:
            self.dropped_times[s.source] = self.dropped_times.get(s.source, 0) + s.dropped
        if s.n > 0:
            self.series[key] = s

    def _plausible(self, key: str, s: Series) -> Series:
        lim = PLAUSIBLE.get(key)
        if lim is None:
            return s
        ok = np.all((s.v >= lim[0]) & (s.v <= lim[1]), axis=1)
        if np.all(ok):
            return s
        self.dropped_values[s.source] = self.dropped_values.get(s.source, 0) + int((~ok).sum())
        return Series(s.t[ok], s.v[ok], s.names, s.source, s.dropped)

    def sanitize(self) -> None:
        """After extraction (units final): drop the physically impossible samples of every series
        (:data:`PLAUSIBLE`) and put one line per kind of damage in ``problems``."""
        for key in list(self.series):
            s = self._plausible(key, self.series[key])
            if s.n:
                self.series[key] = s
            else:
                del self.series[key]
        self.problems.extend(self.damage_problems())

    def damage_problems(self) -> list[str]:
        """One line each for the samples :meth:`add` dropped (damaged timestamps, impossible values)."""
        out = []
        for what, d in (("with damaged timestamps (running backwards, or isolated far from the rest)",
                         self.dropped_times),
                        ("with physically impossible values (damaged records)", self.dropped_values)):
            if d:
                items = sorted(d.items(), key=lambda kv: -kv[1])
                out.append(f"{sum(d.values())} sample(s) {what} dropped: "
                           + ", ".join(f"{k} {v}" for k, v in items[:6]) + (", ..." if len(items) > 6 else ""))
        return out

    def require_quad(self) -> None:
        """Raise LogReadError unless the vehicle is (or may be) a quadrotor."""
        if self.is_quad is False:
            raise LogReadError(self.path, f"not a quadrotor: the log describes a {self.vehicle_type} "
                                          f"({self.frame or 'frame unknown'}); quadflow models quadrotors only",
                               looked_for=("multirotor with 4 motors",), found=(self.vehicle_type,))

    def require_thrust_curve(self) -> ThrustCurve:
        if self.thrust_curve is None:
            raise LogReadError(self.path, "the reader found motor outputs but no thrust model for them")
        return self.thrust_curve

    def require_motors(self) -> Series:
        m = self.series.get("motors")
        if m is None or m.n < 2:
            raise LogReadError(self.path, "no motor outputs in the log", looked_for=self.motor_looked_for,
                               found=tuple(self.messages))
        return m


# ---------------------------------------------------------------------------------------------------- validity
VALIDITY_GROUPS: dict[str, tuple[str, tuple[int, ...], tuple[str, ...]]] = {
    # validity key: (RawLog series, its columns, the Flight states they become)
    "pos_xy": ("pos", (0, 1), ("x", "y")), "pos_z": ("pos", (2,), ("z",)),
    "vel_xy": ("vel", (0, 1), ("vx", "vy")), "vel_z": ("vel", (2,), ("vz",)),
}
"""The estimator channels that carry validity (``RawLog.series["valid:<key>"]``, a 0/1 step signal whose
``source`` says why it is 0): PX4 ``vehicle_local_position.xy_valid`` ..., ArduPilot ``EKF_STATUS_REPORT``
flags, and estimates stuck at exactly zero (:func:`zero_validity`)."""
ZERO_RUN_S = 0.5
"""An estimate that is exactly zero in every component for this long [s] (and 3 samples) while the vehicle
tilts or turns by more than :data:`ZERO_MOTION` is not an estimate."""
ZERO_MOTION = math.radians(2.0)


def _moving_average(v: np.ndarray, k: int) -> np.ndarray:
    """Trailing running mean of the rows of ``v`` (n, m) over ``k`` samples ('valid' part; ``v`` if shorter)."""
    if k <= 1 or v.shape[0] < k:
        return v
    c = np.cumsum(np.vstack([np.zeros((1, v.shape[1])), v]), axis=0)
    return (c[k:] - c[:-k]) / k


def zero_validity(s: Series | None, cols: Sequence[int], why: str, att: Series | None = None) -> Series | None:
    """A validity step series for ``s[:, cols]``: 0 where all the columns are exactly 0.0 for at least
    :data:`ZERO_RUN_S` and 3 samples in a row while the attitude shows motion (roll or pitch beyond
    :data:`ZERO_MOTION`, or roll/pitch/yaw changing by more: a tilted or turning vehicle accelerates, so its
    estimate cannot stay exactly 0; an EKF without a fix, or not running, logs zeros), else 1; None when that
    never happens. Without an attitude, any such run counts."""
    if s is None or s.n < 3:
        return None
    z = np.all(s.v[:, list(cols)] == 0.0, axis=1)
    if not np.any(z):
        return None
    bad = np.zeros(s.n, dtype=bool)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], z.astype(np.int8), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        if b - a < 3 or s.t[b - 1] - s.t[a] < ZERO_RUN_S:
            continue
        if att is not None and att.n:
            # the motion inside the run (a quarter second in from its ends: the touchdown or take-off instant
            # of a vehicle whose estimate is legitimately near 0 at rest does not count)
            m = (att.t >= s.t[a] + 0.25) & (att.t <= s.t[b - 1] - 0.25)
            w = att.v[m]
            if w.shape[0] == 0:
                continue
            tilt = float(np.median(np.max(np.abs(w[:, :2]), axis=1)))
            # the turn from a 0.2 s moving average: attitude noise alone (0.01 rad white) must not count as motion
            ws = _moving_average(np.unwrap(w, axis=0), max(1, int(round(0.2 * att.median_rate()))))
            turn = float(np.max(_angle_dev(ws, ws[0]))) if ws.shape[0] > 1 else 0.0
            if tilt <= ZERO_MOTION and turn <= ZERO_MOTION:
                continue
        bad[a:b] = True
    if not np.any(bad):
        return None
    return Series(s.t.copy(), (~bad).astype(float).reshape(-1, 1), ("valid",), why)


def combine_validity(raw: RawLog, key: str, v: Series | None) -> None:
    """AND ``v`` into ``raw.series["valid:" + key]`` (reasons joined)."""
    if v is None or v.n == 0:
        return
    old = raw.series.get("valid:" + key)
    if old is None:
        raw.series["valid:" + key] = v
        return
    t = np.union1d(old.t, v.t)
    val = np.minimum(resample_hold(old, t)[:, 0], resample_hold(v, t)[:, 0])
    raw.series["valid:" + key] = Series(t, val.reshape(-1, 1), ("valid",), f"{old.source}; {v.source}")


def invalid_channels(raw: RawLog, seg: tuple[float, float]) -> list[tuple[tuple[str, ...], str, float]]:
    """The state groups that are invalid somewhere in ``seg``: ``(states, reason, seconds invalid)``.

    A state is a segment-long column (Flight states are all there or all missing), so a group invalid for any
    part of the segment is missing for all of it; the caller notes the reason."""
    out = []
    for key, (series, _cols, states) in VALIDITY_GROUPS.items():
        v = raw.series.get("valid:" + key)
        if v is None or series not in raw.series:
            continue
        inside = (v.t >= seg[0]) & (v.t <= seg[1])
        t = np.concatenate([[seg[0]], v.t[inside], [seg[1]]])
        val = np.concatenate([resample_hold(v, np.array([seg[0]]))[:, 0], v.v[inside, 0],
                              resample_hold(v, np.array([seg[1]]))[:, 0]])
        bad = val < 0.5
        if not np.any(bad):
            continue
        secs = float(np.sum(np.diff(t)[bad[:-1]]))
        out.append((states, v.source, max(secs, 0.0)))
    return out


# ---------------------------------------------------------------------------------------------------- segments
def _step_at(s: Series | None, t: np.ndarray, default: bool) -> np.ndarray:
    """A 0/1 step signal evaluated at times ``t`` (held; before the first sample: the first value)."""
    if s is None or s.n == 0:
        return np.full(t.shape, default)
    return resample_hold(s, t)[:, 0] > 0.5


LIFT_FRACTION = 0.6
"""A quadrotor can leave the ground only when its thrust nears its weight: airborne needs the mean thrust fraction
of motors 1-4 at or above this fraction of the hover thrust (estimated from the same motor run)."""
LIFT_JOIN_S = 2.0
"""Dips below lift thrust shorter than this [s] are part of the flight (a brisk descent or manoeuvre)."""
DEPARTURE_ATT = math.radians(1.0)
"""Roll or pitch moving this far [rad] from the attitude at rest on the ground means the vehicle has left it."""
DEPARTURE_CLIMB = 0.5
"""A climb of this many metres above the altitude at rest means the vehicle has left the ground."""
REST_WINDOW_S = 1.0
"""Resting on the ground: roll and pitch within :data:`REST_ATT` for at least this long [s] at low thrust."""
REST_ATT = math.radians(0.5)


@dataclass(frozen=True)
class AirborneSegment:
    """One airborne segment ``[t0, t1]`` [s, log clock] and how its edges were found (see :func:`detect_airborne`).

    ``hover_thrust`` is the thrust fraction the segment's motor run hovers at (median of the samples at lift);
    ``ground_before`` / ``ground_after`` the seconds of motor activity (armed, above idle) before the take-off
    and after the landing that were on the ground; ``starts_at_log_start`` / ``ends_at_log_end``: the log holds
    no ground phase before / after it (it begins or ends in flight: recording started late, or the file is
    truncated)."""

    t0: float
    t1: float
    hover_thrust: float
    ground_before: float = 0.0
    ground_after: float = 0.0
    starts_at_log_start: bool = False
    ends_at_log_end: bool = False
    takeoff_from: str = ""
    landing_from: str = ""

    @property
    def span(self) -> tuple[float, float]:
        return (self.t0, self.t1)

    def notes(self) -> list[str]:
        out = []
        if self.starts_at_log_start:
            out.append("the log begins in flight (motors at lift thrust from its first sample): the segment starts "
                       "at the first sample")
        else:
            g = f"; the {self.ground_before:.1f} s of motor activity before it were on the ground, not flight" \
                if self.ground_before > 0.05 else ""
            how = (f"the {self.takeoff_from} left its rest on the ground"
                   if self.takeoff_from in ("attitude", "altitude") else self.takeoff_from)
            out.append(f"take-off at {self.t0:.2f} s (log clock): {how}{g}")
        if self.ends_at_log_end:
            out.append("the log ends while the vehicle is airborne (motors at lift thrust to the last sample): the "
                       "file is truncated or the recording stopped in flight; the segment ends at the last sample")
        else:
            g = f"; the {self.ground_after:.1f} s of motor activity after it were on the ground" \
                if self.ground_after > 0.05 else ""
            how = (f"the {self.landing_from} came to rest on the ground"
                   if self.landing_from in ("attitude", "altitude") else self.landing_from)
            out.append(f"landing at {self.t1:.2f} s (log clock): {how}{g}")
        return out


def _angle_dev(v: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """max over columns of |v - ref| wrapped to [-pi, pi] (n,)."""
    d = (v - ref + math.pi) % (2.0 * math.pi) - math.pi
    return np.max(np.abs(d), axis=1) if d.size else np.zeros(0)


def _rest_ref(s: Series | None, a: float, b: float, cols: slice) -> np.ndarray | None:
    """Median of ``s[:, cols]`` over ``[a, b]`` (the nearest sample when none lies inside), None without data."""
    if s is None or s.n == 0:
        return None
    m = (s.t >= a) & (s.t <= b)
    if not np.any(m):
        i = int(np.clip(np.searchsorted(s.t, 0.5 * (a + b)), 0, s.n - 1))
        if abs(s.t[i] - 0.5 * (a + b)) > 2.0 * (b - a) + 1.0:
            return None
        return s.v[i, cols]
    return np.median(s.v[m][:, cols], axis=0)


def _departures(raw: RawLog, ref_t: tuple[float, float], t_lo: float, t_hi: float) -> list[tuple[np.ndarray, np.ndarray,
                                                                                                   float, str]]:
    """For each rest indicator: (times, deviation, threshold, name) over ``[t_lo, t_hi]`` relative to the rest
    reference measured over ``ref_t``: roll/pitch [rad] from the attitude, climb [m] from the position."""
    out = []
    att = raw.series.get("att")
    ref = _rest_ref(att, *ref_t, slice(0, 2))
    if att is not None and ref is not None:
        m = (att.t >= t_lo) & (att.t <= t_hi)
        out.append((att.t[m], _angle_dev(att.v[m][:, :2], ref), DEPARTURE_ATT, "attitude"))
    pos = raw.series.get("pos")
    zref = _rest_ref(pos, *ref_t, slice(2, 3))
    if pos is not None and zref is not None:
        m = (pos.t >= t_lo) & (pos.t <= t_hi)
        out.append((pos.t[m], zref[0] - pos.v[m][:, 2], DEPARTURE_CLIMB, "altitude"))
    return out


def _rests(raw: RawLog, g0: float, g1: float) -> bool:
    """Whether the vehicle rests on the ground somewhere in ``[g0, g1]``: roll and pitch within :data:`REST_ATT`
    for :data:`REST_WINDOW_S` (and the specific force near 1 g there, when an accelerometer is logged). True
    without an attitude (nothing says the vehicle kept flying)."""
    att = raw.series.get("att")
    if att is None or att.n < 3:
        return True
    m = (att.t >= g0) & (att.t <= g1)
    t, v = att.t[m], att.v[m][:, :2]
    if t.size < 2 or t[-1] - t[0] < REST_WINDOW_S:
        return t.size < 2
    acc = raw.series.get("acc")
    hi = np.searchsorted(t, t + REST_WINDOW_S, side="right")
    for i in range(t.size):
        j = hi[i]
        if j - i < 2 or t[j - 1] - t[i] < 0.9 * REST_WINDOW_S:
            continue
        w = v[i:j]
        if _angle_dev(w, w[0]).max() > REST_ATT:
            continue
        if acc is not None and acc.n:
            am = (acc.t >= t[i]) & (acc.t <= t[j - 1])
            if np.any(am):
                f = float(np.linalg.norm(np.mean(acc.v[am], axis=0)))
                if not (0.85 * 9.80665 <= f <= 1.15 * 9.80665):
                    continue
        return True
    return False


def _edge(dep: list[tuple[np.ndarray, np.ndarray, float, str]], forward: bool) -> tuple[float, str] | None:
    """The first (``forward``) or last departure time among the indicators, refined to the moment the indicator
    left (entered) its rest band (a quarter of the threshold); None when no indicator departs."""
    best: tuple[float, str] | None = None
    for t, d, thr, name in dep:
        over = np.flatnonzero(d > thr)
        if over.size == 0:
            continue
        if forward:
            k = int(over[0])
            quiet = np.flatnonzero(d[:k] <= 0.25 * thr)
            te = float(t[quiet[-1]]) if quiet.size else float(t[0])
            if best is None or te < best[0]:
                best = (te, name)
        else:
            k = int(over[-1])
            quiet = np.flatnonzero(d[k + 1:] <= 0.25 * thr)
            te = float(t[k + 1 + quiet[0]]) if quiet.size else float(t[-1])
            if best is None or te > best[0]:
                best = (te, name)
    return best


def hover_thrust_estimate(thrust: np.ndarray) -> float:
    """The thrust fraction a motor run hovers at: the median of its samples above half its 90th percentile
    (idle and spin-up samples excluded)."""
    if thrust.size == 0:
        return math.nan
    q = float(np.percentile(thrust, 90))
    sel = thrust[thrust >= 0.5 * q]
    return float(np.median(sel)) if sel.size else q


def detect_airborne(raw: RawLog, *, min_segment: float, merge_gap: float = 1.0, idle_margin: float = 0.15,
                    split_gap: float | None = None) -> tuple[list[AirborneSegment], list[str]]:
    """Airborne segments from the motion and the thrust, and notes on the motor activity that was on the ground.

    1. Motor runs: armed (when the log says), mean throttle of motors 1-4 above ``idle_margin`` of the spin range
       and not landed (when a land detector is logged); samples closer than ``max(merge_gap, 3 periods)`` (at most
       ``split_gap``) join one run.
    2. Lift: in each run the hover thrust ``T_h`` is estimated (:func:`hover_thrust_estimate`); the vehicle can
       be airborne only while the mean thrust fraction is at least :data:`LIFT_FRACTION` ``T_h``. Lift dips
       shorter than :data:`LIFT_JOIN_S`, or longer ones during which the vehicle never came to rest
       (:func:`_rests`), stay in the flight.
    3. Take-off: when the lift phase follows motor activity below lift (a spin-up, attitude-controller wind-up on
       the ground), the vehicle rests until its roll or pitch leaves the attitude it had at rest by
       :data:`DEPARTURE_ATT` or it climbs :data:`DEPARTURE_CLIMB`; the take-off is the moment that indicator left
       its rest band. No departure at all: a ground run, not airborne. A log that begins at lift thrust begins
       in flight.
    4. Landing: the same backwards from the end of the lift phase against the attitude at rest after it; a log
       that ends at lift thrust ends in flight (truncated, or the recording stopped).
    """
    m = raw.require_motors()
    tc = raw.require_thrust_curve()
    a = tc.throttle(m.v).mean(axis=1)
    thrust = tc.thrust(m.v, _ratio_at(raw, m.t)).mean(axis=1)
    active = (a > idle_margin) & _step_at(raw.series.get("armed"), m.t, True) & \
        ~_step_at(raw.series.get("landed"), m.t, False)
    period = 1.0 / max(m.median_rate(), 1e-9)
    join = max(merge_gap, 3.0 * period)
    # a pause in the samples (a telemetry dropout) is no evidence of landing: active samples with no inactive
    # sample between them stay in one run up to split_gap (default 10 periods); the gap itself is split off later
    hold = max(join, split_gap if split_gap is not None else 10.0 * period)
    notes: list[str] = []
    out: list[AirborneSegment] = []
    idx = np.flatnonzero(active)
    if idx.size == 0:
        return out, notes
    dt_active = np.diff(m.t[idx])
    between = np.diff(idx) > 1
    # a reboot (a new boot of the autopilot's clock) ends the log for the samples before it and starts it anew
    reboots = np.array(sorted(float(x) for x in raw.extra.get("reboots", ()) if isinstance(x, (int, float))))
    boot_of = np.searchsorted(reboots, m.t, side="right") if reboots.size else np.zeros(m.n, dtype=np.int64)
    breaks = np.flatnonzero((between & (dt_active > join)) | (dt_active > hold) | (np.diff(boot_of[idx]) != 0))
    t_first, t_last = float(m.t[0]), float(m.t[-1])
    for s0, e0 in zip(np.concatenate([[0], breaks + 1]), np.concatenate([breaks, [idx.size - 1]])):
        run = idx[s0:e0 + 1]
        c0, c1 = float(m.t[run[0]]), float(m.t[run[-1]])
        th = thrust[run]
        t_h = hover_thrust_estimate(th)
        lift_i = run[th >= LIFT_FRACTION * t_h] if math.isfinite(t_h) and t_h > 0 else run[:0]
        if lift_i.size == 0:
            if c1 - c0 >= min_segment:
                notes.append(f"motors active {c0:.1f}..{c1:.1f} s without lift thrust: on the ground")
            continue
        lt = m.t[lift_i]
        lj = max(LIFT_JOIN_S, 3.0 * period)
        dips = np.flatnonzero((np.diff(lt) > lj) & (np.diff(lift_i) > 1))
        cuts = [k for k in dips if _rests(raw, float(lt[k]), float(lt[k + 1]))]
        starts = [0] + [k + 1 for k in cuts]
        ends = [k for k in cuts] + [lt.size - 1]
        for ls, le in zip(starts, ends):
            l0, l1 = float(lt[ls]), float(lt[le])
            i0, i1 = int(lift_i[ls]), int(lift_i[le])
            begins = i0 == 0 or boot_of[i0 - 1] != boot_of[i0]
            finishes = i1 == m.n - 1 or boot_of[i1 + 1] != boot_of[i1]
            if begins:
                t0, how0 = l0, "the first sample"
            else:
                # on the ground at the last motor sample below lift (t_prev): the attitude and altitude there are
                # the rest reference; the take-off lies after t_prev, when an indicator leaves its rest band
                t_prev = float(m.t[i0 - 1])
                dep = _departures(raw, (t_prev - REST_WINDOW_S, t_prev), t_prev, l1)
                e = _edge(dep, forward=True) if dep else \
                    (l0, "motors reaching lift thrust (no attitude or position logged)")
                if e is None:
                    if l1 - l0 >= min_segment:
                        notes.append(f"motors at lift thrust {l0:.1f}..{l1:.1f} s but the vehicle did not move "
                                     "(attitude and altitude at rest): a ground run, not airborne")
                    continue
                t0, how0 = max(t_prev, e[0]), e[1]
            if finishes:
                t1, how1 = l1, "the last sample"
            else:
                # at rest again at the first motor sample below lift after the flight (t_next)
                t_next = float(m.t[i1 + 1])
                dep = _departures(raw, (t_next, t_next + REST_WINDOW_S), t0, t_next)
                e = _edge(dep, forward=False) if dep else \
                    (l1, "motors leaving lift thrust (no attitude or position logged)")
                if e is None:
                    continue
                t1, how1 = min(t_next, e[0]), e[1]
            if t1 - t0 < min_segment:
                continue
            out.append(AirborneSegment(
                t0=t0, t1=t1, hover_thrust=t_h, ground_before=max(0.0, t0 - c0) if not begins else 0.0,
                ground_after=max(0.0, c1 - t1) if not finishes else 0.0, starts_at_log_start=begins,
                ends_at_log_end=finishes, takeoff_from=how0, landing_from=how1))
    return out, notes


def find_segments(raw: RawLog, *, min_segment: float, merge_gap: float = 1.0, idle_margin: float = 0.15,
                  split_gap: float | None = None) -> list[tuple[float, float]]:
    """Airborne segments ``(t0, t1)`` [s, log clock] (:func:`detect_airborne`, without the notes)."""
    segs, _ = detect_airborne(raw, min_segment=min_segment, merge_gap=merge_gap, idle_margin=idle_margin,
                              split_gap=split_gap)
    return [sg.span for sg in segs]


def airborne_segments(raw: RawLog, *, min_segment: float, idle_margin: float = 0.15,
                      split_gap: float | None = None) -> list[tuple[float, float]]:
    """Airborne segments ``(t0, t1)`` [s, log clock], cut where the motor outputs or the attitude stop for
    more than ``split_gap`` [s] (default: 10 motor-output periods, at least 2 s)."""
    return [(a, b) for a, b, _ in airborne_pieces(raw, min_segment=min_segment, idle_margin=idle_margin,
                                                  split_gap=split_gap)[0]]


def airborne_pieces(raw: RawLog, *, min_segment: float, idle_margin: float = 0.15, split_gap: float | None = None,
                    ) -> tuple[list[tuple[float, float, AirborneSegment]], list[str]]:
    """:func:`airborne_segments` with, for each piece, the :class:`AirborneSegment` it came from, and the notes."""
    motors = raw.require_motors()
    if split_gap is None:
        split_gap = max(2.0, 10.0 / max(motors.median_rate(), 1e-9))
    essential = [motors] + ([raw.series["att"]] if "att" in raw.series else [])
    pieces: list[tuple[float, float, AirborneSegment]] = []
    segs, notes = detect_airborne(raw, min_segment=min_segment, idle_margin=idle_margin, split_gap=split_gap)
    for sg in segs:
        pieces += [(a, b, sg) for a, b in split_on_gaps(sg.span, essential, split_gap, min_segment)]
    return pieces, notes


def split_on_gaps(seg: tuple[float, float], series: Sequence[Series], split_gap: float,
                  min_segment: float) -> list[tuple[float, float]]:
    """Cut ``seg`` where any essential series has no sample for more than ``split_gap`` [s]."""
    cuts: list[tuple[float, float]] = []
    for s in series:
        cuts += find_gaps(s.t, seg[0], seg[1], split_gap)
    pieces = [seg]
    for g0, g1 in sorted(cuts):
        new = []
        for p0, p1 in pieces:
            if g1 <= p0 or g0 >= p1:
                new.append((p0, p1))
                continue
            if g0 > p0:
                new.append((p0, g0))
            if g1 < p1:
                new.append((g1, p1))
        pieces = new
    return [p for p in pieces if p[1] - p[0] >= min_segment]


# ---------------------------------------------------------------------------------------------------- noise
# noise_estimates: quadflow.numerics (robust difference scales; floors and labels for smooth, quantised, held channels)


# ---------------------------------------------------------------------------------------------------- flights
_MEAS_SPECS: dict[str, tuple[tuple[str, ...], str, bool]] = {
    # key: (column names, unit, flip FRD->FLU)
    "gyro": (("gyro_x", "gyro_y", "gyro_z"), "rad/s", True),
    "acc": (("acc_x", "acc_y", "acc_z"), "m/s^2", True),
    "battery_voltage": (("battery_voltage",), "V", False),
    "rotor_speed": (("rotor1_speed", "rotor2_speed", "rotor3_speed", "rotor4_speed"), "rad/s", False),
}


_STREAM_SPECS: dict[str, tuple[str, str, str]] = {
    # RawLog series key: (Flight stream name, unit, frame conversion: "flip" FRD->FLU, "rpy" mixer roll/pitch/yaw
    # inputs FRD->FLU (columns 0..2 as (r, -p, -y), further columns unchanged), "" none)
    "gyro": ("gyro", "rad/s", "flip"),
    "acc": ("acc", "m/s^2", "flip"),
    "rates": ("rates", "rad/s", "flip"),
    "battery_voltage": ("battery_voltage", "V", ""),
    "rotor_speed": ("rotor_speed", "rad/s", ""),
    "mixer": ("mixer", "1", "rpy"),
    "torque_sp": ("torque_sp", "1", "rpy"),
    "thrust_sp": ("thrust_sp", "1", ""),
}
"""Which RawLog series a Flight keeps at its native rate in ``Flight.streams`` (plus ``motors``: the commands
u1..u4 at the motor-output sample times, through the same thrust curve as the grid's inputs)."""


def segment_streams(raw: RawLog, seg: tuple[float, float]) -> dict[str, Any]:
    """The native-rate streams of one segment (model frames, time from ``seg[0]``): see :data:`_STREAM_SPECS`."""
    from ..flight import Stream

    out: dict[str, Any] = {}
    m = raw.series.get("motors")
    if m is not None and raw.thrust_curve is not None:
        w = m.window(*seg)
        if w.n >= 2:
            u = raw.thrust_curve.command(w.v, _ratio_at(raw, w.t))
            out["motors"] = Stream(w.t - seg[0], u, ("u1", "u2", "u3", "u4"), "1", w.source)
    for key, (name, unit, conv) in _STREAM_SPECS.items():
        s = raw.series.get(key)
        if s is None:
            continue
        w = s.window(*seg)
        if w.n < 2:
            continue
        v = np.array(w.v, dtype=np.float64)
        if conv == "flip":
            v = vec_ned_to_zup(v)
        elif conv == "rpy" and v.shape[1] >= 3:
            v[:, 1:3] = -v[:, 1:3]
        out[name] = Stream(w.t - seg[0], v, w.names, unit, w.source)
    return out


def _to_zup(key: str, v: np.ndarray) -> np.ndarray:
    if key == "att":
        e = euler_ned_to_zup(v)
        e[:, 2] = unwrap_angle(e[:, 2])
        return e
    if key in ("rates", "pos", "vel"):
        return vec_ned_to_zup(v)
    return v


def _json(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json(v) for v in x]
    if isinstance(x, (np.floating, float)):
        f = float(x)
        return f if math.isfinite(f) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def segment_references(raw: RawLog, seg: tuple[float, float]) -> dict[str, float]:
    """Static references plus the median of each ``ref:<name>`` series inside the segment."""
    refs: dict[str, float] = dict(raw.references)
    for key, s in raw.series.items():
        if key.startswith("ref:"):
            w = s.window(*seg)
            if w.n:
                refs[key[4:] + "_median"] = float(np.median(w.v[:, 0]))
    return refs


def hover_summary(raw: RawLog, seg: tuple[float, float]) -> dict[str, float]:
    """Mean thrust fraction, throttle and command of motors 1-4 over the segment (raw motor samples)."""
    m = raw.require_motors().window(*seg)
    tc = raw.require_thrust_curve()
    if m.n == 0:
        return {}
    vr = _ratio_at(raw, m.t)
    thrust = tc.thrust(m.v, vr)
    return {"thrust_fraction_mean": float(thrust.mean()), "throttle_mean": float(tc.throttle(m.v).mean()),
            "u_mean": float(tc.command(m.v, vr).mean()),
            "pwm_fraction_mean": float(tc.fraction(m.v).mean())}


def _ratio_at(raw: RawLog, t: np.ndarray) -> np.ndarray | float:
    """Battery voltage ratio (n, 1) at times ``t`` when the thrust curve undoes battery compensation, else 1."""
    tc = raw.thrust_curve
    vr_s = raw.series.get("volt_ratio")
    if tc is None or not tc.battery_compensation or vr_s is None:
        return 1.0
    return resample_linear(vr_s, t)


def build_flights(raw: RawLog, *, rate: float | None, min_segment: float, layout: RotorLayout | None,
                  thrust_curve: Any, gap_factor: float = 5.0, split_gap: float | None = None,
                  idle_margin: float = 0.15) -> list[Flight]:
    """One Flight per airborne segment of ``raw`` (conversions of the module docstring)."""
    raw.require_quad()
    motors = raw.require_motors()
    if raw.thrust_curve is None:
        raise LogReadError(raw.path, "internal: reader gave motors without a thrust curve")
    raw.thrust_curve = apply_thrust_curve_option(raw.thrust_curve, thrust_curve)
    lay = layout if layout is not None else raw.layout
    if lay is None:
        raise LogReadError(raw.path, f"rotor layout unknown ({raw.frame or 'no frame parameters'}); pass layout=",
                           looked_for=("FRAME", "FRAME_CLASS", "FRAME_TYPE", "SYS_AUTOSTART", "CA_ROTOR*"))
    if rate is not None and not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
        raise ConfigError(f"rate must be a positive number of Hz, got {rate!r}")
    if not (isinstance(min_segment, (int, float)) and min_segment >= 0):
        raise ConfigError(f"min_segment must be >= 0 s, got {min_segment!r}")
    att = raw.series.get("att")
    r_mot = motors.median_rate()
    r_att = att.median_rate() if att is not None else 0.0
    grid_rate = float(rate) if rate is not None else choose_rate(r_att, r_mot)
    if grid_rate <= 0:
        raise LogReadError(raw.path, "cannot tell a sample rate from the motor outputs (fewer than 2 samples)")
    pieces, ground_notes = airborne_pieces(raw, min_segment=min_segment, idle_margin=idle_margin,
                                           split_gap=split_gap)
    if not pieces:
        why = "; ".join(ground_notes + [n for n in raw.notes if n.startswith("the file ends")]
                        + [p for p in raw.problems if p.startswith("damaged data")])
        raise LogReadError(raw.path, f"no airborne segment of at least {min_segment} s (a take-off: motors at lift "
                                     "thrust and the vehicle leaving its rest)" + (f"; {why}" if why else ""),
                           looked_for=("airborne segment",), found=tuple(raw.messages))
    flights = []
    for i, (a, b, sg) in enumerate(pieces, start=1):
        flights.append(_one_flight(raw, (a, b), i, grid_rate, lay, gap_factor, r_att, r_mot, sg, ground_notes))
    return flights


def truncated(raw: RawLog, sg: AirborneSegment) -> bool:
    """Whether the file is cut while the vehicle is airborne: the segment runs to the end of the log and the file
    ends inside a record (damage summary ``partial_last_record_bytes``)."""
    dmg = raw.extra.get("damage") or {}
    return bool(sg.ends_at_log_end and dmg.get("partial_last_record_bytes"))


def airborne_facts(raw: RawLog, sg: AirborneSegment, piece: tuple[float, float]) -> dict[str, Any]:
    """JSON-ready facts on how the segment ``piece`` of ``sg`` was found (``meta.extra["airborne"]``)."""
    return {"takeoff": sg.t0, "landing": sg.t1, "piece": list(piece), "takeoff_from": sg.takeoff_from,
            "landing_from": sg.landing_from, "run_hover_thrust": sg.hover_thrust,
            "lift_thrust": LIFT_FRACTION * sg.hover_thrust, "ground_before_s": sg.ground_before,
            "ground_after_s": sg.ground_after, "starts_in_flight": sg.starts_at_log_start,
            "ends_in_flight": sg.ends_at_log_end, "truncated": truncated(raw, sg)}


def _one_flight(raw: RawLog, seg: tuple[float, float], index: int, rate: float, lay: RotorLayout,
                gap_factor: float, r_att: float, r_mot: float, sg: AirborneSegment | None = None,
                ground_notes: Sequence[str] = ()) -> Flight:
    n = int(math.floor((seg[1] - seg[0]) * rate + 1e-9)) + 1
    if n > MAX_GRID_SAMPLES:
        raise LogReadError(raw.path, f"segment {index} ({seg[1] - seg[0]:.1f} s at {rate} Hz) would need {n} "
                                     f"samples (> {MAX_GRID_SAMPLES}); the log clock is probably corrupt")
    if n < 2:
        raise LogReadError(raw.path, f"segment {index} is shorter than one sample at {rate} Hz")
    tg = np.arange(n) / rate
    grid = seg[0] + tg
    tc = raw.require_thrust_curve()
    motors = raw.require_motors()
    raw_u = resample_hold(motors, grid)
    u = tc.command(raw_u, _ratio_at(raw, grid))
    notes = list(raw.notes) + [f"problem while reading: {pr}" for pr in raw.problems]
    # what a report on this flight must say (damage, truncation, the airborne edges, invalid channels)
    findings = [f"problem while reading: {pr}" for pr in raw.problems]
    if sg is not None:
        notes += sg.notes() + list(ground_notes)
        findings += sg.notes()
        if truncated(raw, sg):
            notes.append("problem while reading: the file is truncated (it ends inside a record while the vehicle "
                         "is airborne): the flight's end is missing")
            findings.append(notes[-1])
    gaps: list[tuple[float, float]] = []

    def note_gaps(s: Series, what: str, hold: bool) -> None:
        lim = state_gap_limit(s, gap_factor)
        for g0, g1 in find_gaps(s.t, grid[0], grid[-1], lim):
            gaps.append((g0 - seg[0], g1 - seg[0]))
            notes.append(f"gap in {what} ({s.source}): no sample for {g1 - g0:.2f} s from t={g0 - seg[0]:.2f} s "
                         f"(limit {lim:.2f} s = {gap_factor:g} periods); values {'held' if hold else 'interpolated'}")

    note_gaps(motors, "motor outputs", True)
    states = pd.DataFrame(np.full((n, 12), np.nan), columns=list(STATE_NAMES))
    noise: dict[str, float] = {}
    noise_method: dict[str, str] = {}
    cols = {"pos": ("x", "y", "z"), "vel": ("vx", "vy", "vz"), "att": ("phi", "theta", "psi"),
            "rates": ("w1", "w2", "w3")}
    for key, names in cols.items():
        s = raw.series.get(key)
        if s is None or s.n < 2:
            continue
        w = s.window(seg[0] - 5.0, seg[1] + 5.0)
        if w.n < 2:
            notes.append(f"{key} ({s.source}) has no samples in this segment: states {names} left NaN")
            continue
        zs = Series(w.t, _to_zup(key, w.v), w.names, w.source)
        states.loc[:, list(names)] = resample_linear(zs, grid)
        note_gaps(s, f"states {'/'.join(names)}", False)
        inside = zs.window(*seg)
        for nm, est in zip(names, noise_estimates(inside.v)):
            if math.isfinite(est.sigma):
                noise[nm], noise_method[nm] = float(est.sigma), est.method
    for names_bad, why, secs in invalid_channels(raw, seg):
        have = [c for c in names_bad if not np.all(np.isnan(states[c].to_numpy()))]
        if not have:
            continue
        states.loc[:, have] = np.nan
        for c in have:
            noise.pop(c, None)
            noise_method.pop(c, None)
        notes.append(f"states {'/'.join(have)} missing: the estimate is invalid for {secs:.1f} s of this "
                     f"{seg[1] - seg[0]:.1f} s segment ({why})")
        findings.append(notes[-1])
    meas: dict[str, np.ndarray] = {}
    units: dict[str, str] = {}
    for key, (names, unit, flip) in _MEAS_SPECS.items():
        s = raw.series.get(key)
        if s is None or s.n < 2:
            continue
        w = s.window(seg[0] - 5.0, seg[1] + 5.0)
        if w.n < 2:
            continue
        v = vec_ned_to_zup(w.v) if flip else w.v
        zs = Series(w.t, v, w.names, w.source)
        vals = resample_linear(zs, grid)
        note_gaps(s, "measurements " + "/".join(names), False)
        inside = zs.window(*seg)
        ests = noise_estimates(inside.v)
        for j, nm in enumerate(names[: vals.shape[1]]):
            meas[nm] = vals[:, j]
            units[nm] = unit
            if math.isfinite(ests[j].sigma):
                noise[nm], noise_method[nm] = float(ests[j].sigma), ests[j].method
    missing = [k for k in ("att", "rates", "pos", "vel") if k not in raw.series]
    if missing:
        notes.append(f"log lacks {missing}: those states are NaN")
    notes.append(f"grid {rate:g} Hz (attitude {r_att:.3g} Hz, motor outputs {r_mot:.3g} Hz); commands held "
                 "between motor samples, states linearly interpolated (yaw unwrapped)")
    if r_mot < rate / 1.5:
        notes.append(f"motor outputs logged at only {r_mot:.3g} Hz: commands are piecewise constant over "
                     f"{rate / max(r_mot, 1e-9):.1f} grid samples; fast dynamics are not identifiable from them")
    notes.append(tc.describe()["u_definition"] + " (see meta.thrust_curve)")
    notes.append("noise estimated from the raw samples (robust scale of their differences; floors for smooth, "
                 "quantised and held channels): how, per channel, in meta.noise_method")
    refs = segment_references(raw, seg)
    hover = hover_summary(raw, seg)
    gaps_sorted = tuple(sorted(set(gaps)))
    vehicle = "; ".join(x for x in (f"{raw.autopilot} {raw.firmware}".strip(), raw.board and f"board {raw.board}",
                                    raw.frame and f"frame {raw.frame}") if x)
    meta = FlightMeta(
        source_file=str(raw.path), source_kind=raw.kind, vehicle=vehicle, layout=lay, input_kind="normalized",
        sample_rate=float(rate), units=units, noise=noise, noise_estimated=True, noise_method=noise_method,
        segment=(float(grid[0]), float(grid[-1])),
        state_source="autopilot_estimate", thrust_curve=_json(tc.describe()), references=_json(refs),
        gaps=gaps_sorted, mission=f"segment {index}", notes=tuple(notes),
        extra=_json({"hover": hover, "autopilot": raw.autopilot, "segment_index": index,
                     "motor_output_rate": r_mot, "attitude_rate": r_att, **raw.extra,
                     **({"airborne": airborne_facts(raw, sg, seg)} if sg is not None else {}),
                     "log_findings": findings}),
    )
    inputs = pd.DataFrame(u, columns=["u1", "u2", "u3", "u4"])
    return Flight(tg, inputs, states, pd.DataFrame(meas) if meas else None, meta,
                  streams=segment_streams(raw, (float(grid[0]), float(grid[-1]))))
