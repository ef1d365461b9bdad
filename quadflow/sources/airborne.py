"""Airborne segments of a RawLog: when the vehicle flew, from its motion and thrust (:func:`detect_airborne`),
and the pieces a segment is cut into at long channel gaps (:func:`airborne_pieces`).

See :mod:`quadflow.sources.convert` ("Airborne segments") for the rule.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .rawlog import RawLog, Series, angle_dev, find_gaps, ratio_at, resample_hold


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
        out.append((att.t[m], angle_dev(att.v[m][:, :2], ref), DEPARTURE_ATT, "attitude"))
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
        if angle_dev(w, w[0]).max() > REST_ATT:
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
    thrust = tc.thrust(m.v, ratio_at(raw, m.t)).mean(axis=1)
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
