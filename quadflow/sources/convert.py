"""RawLog -> Flights: every conversion of a log reader's raw series to the model convention, done once here.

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

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from .._validate import json_safe
from ..errors import ConfigError, LogReadError
from ..flight import Flight, FlightMeta, vehicle_text
from ..frames import euler_ned_to_zup, vec_ned_to_zup
from ..model import STATE_NAMES
from ..numerics import noise_estimates
from ..params import RotorLayout
from .airborne import LIFT_FRACTION, AirborneSegment, airborne_pieces
from .rawlog import (
    MAX_GRID_SAMPLES,
    RawLog,
    Series,
    apply_thrust_curve_option,
    choose_rate,
    find_gaps,
    invalid_channels,
    ratio_at,
    resample_hold,
    resample_linear,
    state_gap_limit,
    unwrap_angle,
)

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
    "rate_sp": ("rate_sp", "rad/s", "flip"),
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
            u = raw.thrust_curve.command(w.v, ratio_at(raw, w.t))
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
    vr = ratio_at(raw, m.t)
    thrust = tc.thrust(m.v, vr)
    return {"thrust_fraction_mean": float(thrust.mean()), "throttle_mean": float(tc.throttle(m.v).mean()),
            "u_mean": float(tc.command(m.v, vr).mean()),
            "pwm_fraction_mean": float(tc.fraction(m.v).mean())}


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
    u = tc.command(raw_u, ratio_at(raw, grid))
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
    for key, (mnames, unit, flip) in _MEAS_SPECS.items():
        s = raw.series.get(key)
        if s is None or s.n < 2:
            continue
        w = s.window(seg[0] - 5.0, seg[1] + 5.0)
        if w.n < 2:
            continue
        v = vec_ned_to_zup(w.v) if flip else w.v
        zs = Series(w.t, v, w.names, w.source)
        vals = resample_linear(zs, grid)
        note_gaps(s, "measurements " + "/".join(mnames), False)
        inside = zs.window(*seg)
        ests = noise_estimates(inside.v)
        for j, nm in enumerate(mnames[: vals.shape[1]]):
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
    vehicle = vehicle_text(raw.autopilot, raw.firmware, raw.board, raw.frame)
    meta = FlightMeta(
        source_file=str(raw.path), source_kind=raw.kind, vehicle=vehicle, layout=lay, input_kind="normalized",
        sample_rate=float(rate), units=units, noise=noise, noise_estimated=True, noise_method=noise_method,
        segment=(float(grid[0]), float(grid[-1])),
        state_source="autopilot_estimate", thrust_curve=json_safe(tc.describe()), references=json_safe(refs),
        gaps=gaps_sorted, mission=f"segment {index}", notes=tuple(notes),
        extra=json_safe({"hover": hover, "autopilot": raw.autopilot, "segment_index": index,
                     "motor_output_rate": r_mot, "attitude_rate": r_att, **raw.extra,
                     **({"airborne": airborne_facts(raw, sg, seg)} if sg is not None else {}),
                     "log_findings": findings}),
    )
    inputs = pd.DataFrame(u, columns=["u1", "u2", "u3", "u4"])
    return Flight(tg, inputs, states, pd.DataFrame(meas) if meas else None, meta,
                  streams=segment_streams(raw, (float(grid[0]), float(grid[-1]))))
