"""The reader's container: a :class:`RawLog` of raw :class:`Series` in the autopilot's units and frames, the
thrust model of its motor outputs (:class:`ThrustCurve`), time-series helpers and estimator validity.

The conventions (frames, commands, validity) are described in :mod:`quadflow.sources.convert`, which turns a
RawLog into Flights.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ..errors import ConfigError, LogReadError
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
            turn = float(np.max(angle_dev(ws, ws[0]))) if ws.shape[0] > 1 else 0.0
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


def angle_dev(v: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """max over columns of |v - ref| wrapped to [-pi, pi] (n,)."""
    d = (v - ref + math.pi) % (2.0 * math.pi) - math.pi
    return np.max(np.abs(d), axis=1) if d.size else np.zeros(0)


def ratio_at(raw: RawLog, t: np.ndarray) -> np.ndarray | float:
    """Battery voltage ratio (n, 1) at times ``t`` when the thrust curve undoes battery compensation, else 1."""
    tc = raw.thrust_curve
    vr_s = raw.series.get("volt_ratio")
    if tc is None or not tc.battery_compensation or vr_s is None:
        return 1.0
    return resample_linear(vr_s, t)


def time_span(raw: RawLog) -> None:
    """Set ``raw.t_start`` / ``raw.t_end`` from the first and last sample of any series."""
    t0 = [s.t[0] for s in raw.series.values() if s.n]
    t1 = [s.t[-1] for s in raw.series.values() if s.n]
    if t0:
        raw.t_start, raw.t_end = float(min(t0)), float(max(t1))
