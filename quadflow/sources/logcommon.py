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

Airborne segments (:func:`find_segments`)
    armed (when the log says) AND mean throttle fraction ``a`` of motors 1-4 above ``idle_margin`` (default
    0.15 of the spin range above MOT_SPIN_MIN) AND not landed (where a land detector is logged). Runs of such
    motor samples closer than ``merge_gap`` seconds are merged; runs shorter than ``min_segment`` are dropped.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd

from ..errors import ConfigError, LogReadError
from ..flight import Flight, FlightMeta
from ..frames import T_FLIP, euler_ned_to_zup, rotation_zyx, vec_ned_to_zup  # noqa: F401 (re-exported)
from ..model import STATE_NAMES
from ..numerics import estimate_noise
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
    ``source`` the message/field it came from (for notes and errors).
    """

    t: np.ndarray
    v: np.ndarray
    names: tuple[str, ...]
    source: str

    @classmethod
    def make(cls, t: Sequence[float] | np.ndarray, v: Sequence[Any] | np.ndarray, names: Sequence[str],
             source: str) -> Series:
        """Build and clean: float64, rows with a non-finite time or value dropped, sorted, duplicates removed."""
        tt = np.asarray(t, dtype=np.float64).reshape(-1)
        vv = np.asarray(v, dtype=np.float64)
        if vv.ndim == 1:
            vv = vv.reshape(-1, 1)
        vv = vv.reshape(tt.shape[0], -1) if tt.shape[0] else np.zeros((0, len(names)))
        s = cls(tt, vv, tuple(names), source)
        s.clean()
        return s

    def clean(self) -> None:
        ok = np.isfinite(self.t) & np.all(np.isfinite(self.v), axis=1)
        t, v = self.t[ok], self.v[ok]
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

    def add(self, key: str, s: Series | None) -> None:
        if s is not None and s.n > 0:
            self.series[key] = s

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


# ---------------------------------------------------------------------------------------------------- segments
def _step_at(s: Series | None, t: np.ndarray, default: bool) -> np.ndarray:
    """A 0/1 step signal evaluated at times ``t`` (held; before the first sample: the first value)."""
    if s is None or s.n == 0:
        return np.full(t.shape, default)
    return resample_hold(s, t)[:, 0] > 0.5


def find_segments(raw: RawLog, *, min_segment: float, merge_gap: float = 1.0, idle_margin: float = 0.15,
                  split_gap: float | None = None) -> list[tuple[float, float]]:
    """Airborne segments ``(t0, t1)`` [s, log clock] (see module docstring).

    Active motor samples closer than ``max(merge_gap, 3 motor periods)`` (but not more than ``split_gap``) join
    one run; runs shorter than ``min_segment`` [s] are dropped.
    """
    m = raw.require_motors()
    a = raw.require_thrust_curve().throttle(m.v).mean(axis=1)
    active = (a > idle_margin) & _step_at(raw.series.get("armed"), m.t, True) & \
        ~_step_at(raw.series.get("landed"), m.t, False)
    join = max(merge_gap, 3.0 / max(m.median_rate(), 1e-9))
    if split_gap is not None:
        join = min(join, max(split_gap, merge_gap))
    idx = np.flatnonzero(active)
    if idx.size == 0:
        return []
    ta = m.t[idx]
    breaks = np.flatnonzero(np.diff(ta) > join)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [ta.size - 1]])
    runs = [(ta[s0], ta[e0]) for s0, e0 in zip(starts, ends)]
    return [(float(a0), float(a1)) for a0, a1 in runs if a1 - a0 >= min_segment]


def airborne_segments(raw: RawLog, *, min_segment: float, idle_margin: float = 0.15,
                      split_gap: float | None = None) -> list[tuple[float, float]]:
    """Airborne segments ``(t0, t1)`` [s, log clock], cut where the motor outputs or the attitude stop for
    more than ``split_gap`` [s] (default: 10 motor-output periods, at least 2 s)."""
    motors = raw.require_motors()
    if split_gap is None:
        split_gap = max(2.0, 10.0 / max(motors.median_rate(), 1e-9))
    essential = [motors] + ([raw.series["att"]] if "att" in raw.series else [])
    pieces: list[tuple[float, float]] = []
    for seg in find_segments(raw, min_segment=min_segment, idle_margin=idle_margin, split_gap=split_gap):
        pieces += split_on_gaps(seg, essential, split_gap, min_segment)
    return pieces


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
# estimate_noise: quadflow.numerics (MAD of third differences, rounding noise for quantised channels)


# ---------------------------------------------------------------------------------------------------- flights
_MEAS_SPECS: dict[str, tuple[tuple[str, ...], str, bool]] = {
    # key: (column names, unit, flip FRD->FLU)
    "gyro": (("gyro_x", "gyro_y", "gyro_z"), "rad/s", True),
    "acc": (("acc_x", "acc_y", "acc_z"), "m/s^2", True),
    "battery_voltage": (("battery_voltage",), "V", False),
    "rotor_speed": (("rotor1_speed", "rotor2_speed", "rotor3_speed", "rotor4_speed"), "rad/s", False),
}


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
    pieces = airborne_segments(raw, min_segment=min_segment, idle_margin=idle_margin, split_gap=split_gap)
    if not pieces:
        raise LogReadError(raw.path, f"no airborne segment of at least {min_segment} s (armed, motors above idle "
                                     f"+{idle_margin:.2f} of the spin range, not landed)",
                           looked_for=("airborne segment",), found=tuple(raw.messages))
    flights = []
    for i, seg in enumerate(pieces, start=1):
        flights.append(_one_flight(raw, seg, i, grid_rate, lay, gap_factor, r_att, r_mot))
    return flights


def _one_flight(raw: RawLog, seg: tuple[float, float], index: int, rate: float, lay: RotorLayout,
                gap_factor: float, r_att: float, r_mot: float) -> Flight:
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
        for nm, sig in zip(names, estimate_noise(inside.v)):
            if math.isfinite(sig):
                noise[nm] = float(sig)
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
        sig = estimate_noise(inside.v)
        for j, nm in enumerate(names[: vals.shape[1]]):
            meas[nm] = vals[:, j]
            units[nm] = unit
            if math.isfinite(sig[j]):
                noise[nm] = float(sig[j])
    missing = [k for k in ("att", "rates", "pos", "vel") if k not in raw.series]
    if missing:
        notes.append(f"log lacks {missing}: those states are NaN")
    notes.append(f"grid {rate:g} Hz (attitude {r_att:.3g} Hz, motor outputs {r_mot:.3g} Hz); commands held "
                 "between motor samples, states linearly interpolated (yaw unwrapped)")
    if r_mot < rate / 1.5:
        notes.append(f"motor outputs logged at only {r_mot:.3g} Hz: commands are piecewise constant over "
                     f"{rate / max(r_mot, 1e-9):.1f} grid samples; fast dynamics are not identifiable from them")
    notes.append(tc.describe()["u_definition"] + " (see meta.thrust_curve)")
    notes.append("noise estimated from third differences of the raw samples (an upper bound at low rates)")
    refs = segment_references(raw, seg)
    hover = hover_summary(raw, seg)
    gaps_sorted = tuple(sorted(set(gaps)))
    vehicle = "; ".join(x for x in (f"{raw.autopilot} {raw.firmware}".strip(), raw.board and f"board {raw.board}",
                                    raw.frame and f"frame {raw.frame}") if x)
    meta = FlightMeta(
        source_file=str(raw.path), source_kind=raw.kind, vehicle=vehicle, layout=lay, input_kind="normalized",
        sample_rate=float(rate), units=units, noise=noise, noise_estimated=True, segment=(float(grid[0]),
                                                                                          float(grid[-1])),
        state_source="autopilot_estimate", thrust_curve=_json(tc.describe()), references=_json(refs),
        gaps=gaps_sorted, mission=f"segment {index}", notes=tuple(notes),
        extra=_json({"hover": hover, "autopilot": raw.autopilot, "segment_index": index,
                     "motor_output_rate": r_mot, "attitude_rate": r_att, **raw.extra}),
    )
    inputs = pd.DataFrame(u, columns=["u1", "u2", "u3", "u4"])
    return Flight(tg, inputs, states, pd.DataFrame(meas) if meas else None, meta)
