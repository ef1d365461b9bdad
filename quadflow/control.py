"""Closed-loop controller, named missions and command excitation for co-simulation (DESIGN.md §1, §2).

Frames and units follow :mod:`quadflow.model`: world frame z up (gravity along -z), body Front-Left-Up, ZYX Euler
angles [rad], positions [m], time [s], commands ``u_i`` normalised in [0, 1].

Controller (:class:`Controller`, configured by the frozen :class:`ControllerConfig`), a cascade of

1. **position** PD (+ integral on z) with reference velocity/acceleration feed-forward -> desired acceleration
   (world) -> total thrust along the current body z and desired roll/pitch from the thrust direction and the
   reference yaw, with a tilt limit;
2. **attitude** P on the Euler-angle errors (yaw error wrapped to [-pi, pi)) -> desired Euler rates
   (+ yaw-rate feed-forward) -> desired body rates through ``W(alpha) = M(alpha)^-1``;
3. **rate** P on the body rates -> angular acceleration -> torque ``J a + w x J w`` (+ yaw-acceleration
   feed-forward), using the controller's *own nominal* parameters, never the truth;
4. **mixer**: the inverse of the layout's :meth:`~quadflow.params.RotorLayout.mixer_matrix` scaled by the
   nominal ``b``, ``d``, ``k`` gives ``u_i^2``; yaw is given up first when a rotor would leave [0.1, 0.99]
   (yaw demand is also capped at ``yaw_accel_fraction`` of the yaw authority), then the squares are clipped to
   [0, 1] and ``u_i = sqrt(.)``.

:class:`SetpointController` runs loop 1 alone (plus a yaw angle or yaw-rate set-point) for FMUs that take
thrust and attitude set-points and close their own attitude loop.

Gains are scaled to the vehicle: the attitude bandwidth follows from the control authority (angular
acceleration available around hover, per axis, from the nominal parameters and the layout), the position
bandwidth is a fixed fraction of it. The per-step path (:meth:`Controller.command`) runs on plain Python floats
(no numpy) so the co-simulation master reaches tens of thousands of closed-loop steps per second.

Missions (:func:`get_mission`): ``"paper"`` (15 s: take-off, climb, figure-eight, yaw sweep to +-60 deg, heave),
``"hover_steps"`` (hover with position and yaw steps) and user trajectory files (CSV of ``t,x,y,z[,psi]``
waypoints, interpolated by a clamped cubic spline; a densely sampled time series is read the same way).
A mission turns into a :class:`Reference` (arrays on the simulation grid) with :meth:`Mission.reference`.

Excitation (:class:`Excitation`): seeded multisine or band-limited noise added to the four commands (before
saturation) to enrich the data for identification. Off by default (see :data:`DEFAULT_EXCITATION_NOTE`).
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError
from .model import GRAVITY
from .params import PLUS_PAPER, QuadParams, RotorLayout

__all__ = [
    "DEFAULT_EXCITATION_NOTE", "DEFAULT_SETPOINT_POS_BANDWIDTH", "DEFAULT_SETPOINT_YAW_BANDWIDTH", "HOVER_STEPS",
    "MISSIONS", "PAPER", "Controller", "ControllerConfig", "Excitation", "Mission", "Reference", "SetpointController",
    "get_mission", "load_trajectory_csv", "mission_names", "random_quadrotor", "wrap_angle",
]

DEFAULT_EXCITATION_NOTE = (
    "No command excitation by default. The paper mission's figure-eight, yaw sweep and heave already excite "
    "roll, pitch, yaw and heave through the closed loop, and added excitation barely improves identifiability: "
    "the Cramer-Rao bound of the five groups (output error on x y z phi theta psi with the default noise, 1 s "
    "windows with free initial states, Table 1) is 0.39 / 0.74 / 1.7 / 1.3 / 2.9 % without excitation, changes "
    "by at most 5 % of those values with a 0.01-0.02 RMS multisine (0.5-8 Hz or 0.2-3 Hz) or band-limited noise "
    "on the commands, and by 6-12 % with a 0.05 RMS multisine (which takes the commands to 0.26-0.93). Pass "
    "Excitation(...) to fly() to add it anyway (e.g. for a mission of your own)."
)
"""Why :func:`quadflow.sources.cosim.fly` adds no excitation unless asked (measured on this code)."""


def wrap_angle(a: float) -> float:
    """``a`` [rad] wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# ====================================================================== reference trajectories


@dataclass(frozen=True)
class Reference:
    """A reference trajectory sampled on the simulation grid ``t_k = k dt``, ``k = 0..N-1``.

    Attributes (numpy float64 arrays, world frame z up)
    ----------
    t
        (N,) [s].
    pos, vel, acc
        (N, 3) position [m], velocity [m/s], acceleration [m/s^2].
    psi, dpsi, ddpsi
        (N,) yaw [rad], yaw rate [rad/s], yaw acceleration [rad/s^2].
    """

    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    psi: np.ndarray
    dpsi: np.ndarray
    ddpsi: np.ndarray

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    def rows(self) -> list[tuple[float, ...]]:
        """One plain-float tuple per sample: ``(x, y, z, vx, vy, vz, ax, ay, az, psi, dpsi, ddpsi)``."""
        arr = np.column_stack([self.pos, self.vel, self.acc, self.psi, self.dpsi, self.ddpsi])
        return [tuple(r) for r in arr.tolist()]


# A signal is (value, first derivative, second derivative), arrays over t.
_Sig = tuple[np.ndarray, np.ndarray, np.ndarray]


def _const(t: np.ndarray, c: float) -> _Sig:
    return np.full_like(t, c), np.zeros_like(t), np.zeros_like(t)


def _add(*sigs: _Sig) -> _Sig:
    return (sum(s[0] for s in sigs), sum(s[1] for s in sigs), sum(s[2] for s in sigs))  # type: ignore[return-value]


def _mul(a: _Sig, b: _Sig) -> _Sig:
    return (a[0] * b[0], a[1] * b[0] + a[0] * b[1], a[2] * b[0] + 2.0 * a[1] * b[1] + a[0] * b[2])


def _ramp(t: np.ndarray, t0: float, t1: float, a: float, b: float) -> _Sig:
    """Quintic (minimum-jerk) move from ``a`` at ``t0`` to ``b`` at ``t1``; C2, rest-to-rest."""
    T = t1 - t0
    tau = np.clip((t - t0) / T, 0.0, 1.0)
    inside = (t > t0) & (t < t1)
    s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    ds = np.where(inside, 30.0 * tau**2 * (1.0 - tau) ** 2 / T, 0.0)
    dds = np.where(inside, 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / T**2, 0.0)
    D = b - a
    return a + D * s, D * ds, D * dds


def _window(t: np.ndarray, t0: float, t1: float, ramp: float) -> _Sig:
    """Smooth window: 0 before ``t0``, up to 1 over ``ramp`` s, 1, down to 0 at ``t1``."""
    up = _ramp(t, t0, t0 + ramp, 0.0, 1.0)
    down = _ramp(t, t1 - ramp, t1, 0.0, 1.0)
    return up[0] - down[0], up[1] - down[1], up[2] - down[2]


def _sin(t: np.ndarray, amp: float, omega: float, t0: float) -> _Sig:
    ph = omega * (t - t0)
    return amp * np.sin(ph), amp * omega * np.cos(ph), -amp * omega**2 * np.sin(ph)


def _window_integral(t: np.ndarray, t0: float, t1: float, ramp: float) -> _Sig:
    """Integral of :func:`_window` from -inf to t (with its first two derivatives: the window and its slope)."""

    def ramp_int(t0_: float) -> np.ndarray:
        tau = np.clip((t - t0_) / ramp, 0.0, 1.0)
        full = np.maximum(t - (t0_ + ramp), 0.0)
        return ramp * (2.5 * tau**4 - 3.0 * tau**5 + tau**6) + full

    w = _window(t, t0, t1, ramp)
    return ramp_int(t0) - ramp_int(t1 - ramp), w[0], w[1]


def _figure_eight(t: np.ndarray, t0: float, t1: float, ramp: float, amp: float) -> tuple[_Sig, _Sig]:
    """A figure-eight ``x = amp sin(phi)``, ``y = amp/2 sin(2 phi)`` flown once between ``t0`` and ``t1``."""
    w8 = 2.0 * math.pi / ((t1 - t0) - ramp)
    ph, dph, ddph = (w8 * v for v in _window_integral(t, t0, t1, ramp))

    def sinus(a: float, n: float) -> _Sig:
        s, c = np.sin(n * ph), np.cos(n * ph)
        return a * s, a * n * c * dph, a * n * (c * ddph - n * s * dph**2)

    return sinus(amp, 1.0), sinus(0.5 * amp, 2.0)


def _paper_reference(t: np.ndarray) -> tuple[_Sig, _Sig, _Sig, _Sig]:
    # z: take-off 0 -> 1 m (0-2 s), climb 1 -> 2 m (2-3.5 s), heave +-0.25 m at 0.5 Hz (11.5-14.5 s).
    z = _add(_ramp(t, 0.0, 2.0, 0.0, 1.0), _ramp(t, 2.0, 3.5, 0.0, 1.0),
             _mul(_window(t, 11.5, 14.5, 1.0), _sin(t, 0.25, 2.0 * math.pi * 0.5, 11.5)))
    # figure-eight (3.5-11.5 s): x = A sin(phi(t)), y = A/2 sin(2 phi(t)), A = 1 m; the phase rate ramps smoothly
    # from 0 to 2 pi / 6 s and back (2 s ramps), so the eight starts and ends at the centre at rest; flown once.
    x, y = _figure_eight(t, 3.5, 11.5, 2.0, 1.0)
    # yaw sweep: 0 -> +60 deg (5.5-8 s) -> -60 deg (8-11.5 s) -> 0 (11.5-14 s), minimum-jerk segments.
    d60 = math.radians(60.0)
    psi = _add(_ramp(t, 5.5, 8.0, 0.0, d60), _ramp(t, 8.0, 11.5, 0.0, -2.0 * d60), _ramp(t, 11.5, 14.0, 0.0, d60))
    return x, y, z, psi


def _hover_steps_reference(t: np.ndarray) -> tuple[_Sig, _Sig, _Sig, _Sig]:
    def steps(times_values: Sequence[tuple[float, float]], v0: float) -> _Sig:
        val = np.full_like(t, v0)
        for tk, vk in times_values:
            val = np.where(t >= tk, vk, val)
        return val, np.zeros_like(t), np.zeros_like(t)

    x = steps([(2.0, 0.5), (10.0, 0.0)], 0.0)
    y = steps([(4.0, 0.5), (10.0, 0.0)], 0.0)
    z = steps([(6.0, 1.4), (10.0, 1.0)], 1.0)
    psi = steps([(8.0, math.radians(30.0)), (10.0, 0.0)], 0.0)
    return x, y, z, psi


@dataclass(frozen=True)
class Mission:
    """A named reference trajectory.

    Attributes
    ----------
    name
        Mission name (goes into ``Flight.meta.mission``).
    duration
        Default flight duration [s].
    description
        What the mission does, in words.
    build
        ``build(t) -> (x, y, z, psi)`` signals ``(value, d/dt, d2/dt2)`` over the time array ``t`` [s]; after the
        end of the trajectory the reference holds its last value.
    """

    name: str
    duration: float
    description: str
    build: Callable[[np.ndarray], tuple[_Sig, _Sig, _Sig, _Sig]] = field(repr=False, compare=False)

    def reference(self, n: int, dt: float) -> Reference:
        """The reference at ``t_k = k dt`` for ``k = 0..n-1`` (``n`` >= 1, ``dt`` > 0 [s])."""
        if not (isinstance(n, (int, np.integer)) and n >= 1):
            raise ConfigError(f"mission {self.name!r}: number of samples must be an integer >= 1, got {n!r}")
        if not (math.isfinite(dt) and dt > 0):
            raise ConfigError(f"dt must be finite and > 0, got {dt!r}")
        t = np.arange(int(n), dtype=np.float64) * dt
        x, y, z, psi = self.build(t)
        pos = np.column_stack([x[0], y[0], z[0]])
        vel = np.column_stack([x[1], y[1], z[1]])
        acc = np.column_stack([x[2], y[2], z[2]])
        ref = Reference(t=t, pos=pos, vel=vel, acc=acc, psi=np.asarray(psi[0], float),
                        dpsi=np.asarray(psi[1], float), ddpsi=np.asarray(psi[2], float))
        for nm in ("pos", "vel", "acc", "psi", "dpsi", "ddpsi"):
            arr = getattr(ref, nm)
            if not np.all(np.isfinite(arr)):
                raise ConfigError(f"mission {self.name!r}: reference {nm} holds NaN or inf")
        return ref

    def initial_state(self) -> list[float]:
        """At rest on the reference start: ``[x0, y0, z0, 0, 0, 0, 0, 0, psi0, 0, 0, 0]``."""
        x, y, z, psi = self.build(np.zeros(1))
        return [float(x[0][0]), float(y[0][0]), float(z[0][0]), 0.0, 0.0, 0.0, 0.0, 0.0, float(psi[0][0]), 0.0, 0.0,
                0.0]


PAPER = Mission(
    name="paper",
    duration=15.0,
    description="paper-like 15 s mission: take-off 0->1 m (0-2 s), climb to 2 m (2-3.5 s), figure-eight "
    "x = sin(p), y = 0.5 sin(2 p) m flown once (3.5-11.5 s, phase rate ramped in and out over 2 s), yaw sweep "
    "0 -> +60 -> -60 -> 0 deg (5.5-14 s), heave +-0.25 m at 0.5 Hz (11.5-14.5 s), hover to 15 s",
    build=_paper_reference,
)

HOVER_STEPS = Mission(
    name="hover_steps",
    duration=12.0,
    description="hover at (0, 0, 1) m; steps x +0.5 m at 2 s, y +0.5 m at 4 s, z +0.4 m at 6 s, yaw +30 deg at 8 s; "
    "all back at 10 s; hover to 12 s",
    build=_hover_steps_reference,
)

MISSIONS: dict[str, Mission] = {PAPER.name: PAPER, HOVER_STEPS.name: HOVER_STEPS}
"""The built-in named missions."""


def mission_names() -> list[str]:
    """Names accepted by :func:`get_mission` (besides a path to a trajectory CSV)."""
    return sorted(MISSIONS)


def get_mission(name: str | os.PathLike[str] | Mission) -> Mission:
    """A mission by name (:data:`MISSIONS`), or a trajectory CSV file (a path, or a name ending ``.csv``).

    Raises ConfigError for an unknown name (listing the valid ones) and for a bad file.
    """
    if isinstance(name, Mission):
        return name
    if isinstance(name, os.PathLike):
        return load_trajectory_csv(name)
    if not isinstance(name, str):
        raise ConfigError(f"mission must be a name, a path or a Mission, got {type(name).__name__}")
    if name in MISSIONS:
        return MISSIONS[name]
    if name.lower().endswith(".csv") or os.path.sep in name:
        return load_trajectory_csv(name)
    raise ConfigError(f"unknown mission {name!r}; valid missions are {mission_names()} or the path of a trajectory "
                      "CSV file (columns t,x,y,z[,psi])")


_CSV_REQUIRED = ("t", "x", "y", "z")
_CSV_ALLOWED = ("t", "x", "y", "z", "psi")


def load_trajectory_csv(path: str | os.PathLike[str]) -> Mission:
    """A mission from a CSV trajectory file.

    Format: a header row naming the columns ``t,x,y,z`` and optionally ``psi`` (any order; no other columns),
    then one row per waypoint: ``t`` [s] strictly increasing, positions [m] world frame z up, ``psi`` [rad]
    (0 when absent). Lines starting with ``#`` and blank lines are ignored. Time is re-based so that the first
    row is t = 0. The trajectory is a cubic spline through the rows with zero velocity at both ends (so sparse
    waypoints become a smooth rest-to-rest path, and a densely sampled time series is followed closely);
    after the last row it holds the last point. The mission's duration is the span of ``t``.

    Raises ConfigError naming the file, the line and the column for: a missing file, no header, unknown or
    missing columns, a non-number, NaN or inf, a wrong number of fields, non-increasing time, fewer than 2 rows.
    """
    from scipy.interpolate import CubicSpline

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"trajectory file {p}: no such file")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"trajectory file {p}: cannot be read as UTF-8 text ({e})") from None
    header: list[str] | None = None
    rows: list[list[float]] = []
    lines: list[int] = []
    for lineno, fields_ in enumerate(csv.reader(text.splitlines()), start=1):
        if not fields_ or all(not f.strip() for f in fields_) or fields_[0].lstrip().startswith("#"):
            continue
        cells = [f.strip() for f in fields_]
        if header is None:
            header = [c.lower() for c in cells]
            bad = [c for c in header if c not in _CSV_ALLOWED]
            if bad:
                raise ConfigError(f"trajectory file {p}, line {lineno}: unknown column(s) {bad} in the header; "
                                  f"allowed columns are {list(_CSV_ALLOWED)} (t, x, y, z required)")
            missing = [c for c in _CSV_REQUIRED if c not in header]
            if missing:
                raise ConfigError(f"trajectory file {p}, line {lineno}: header {cells} lacks column(s) {missing}; "
                                  "need t,x,y,z and optionally psi")
            dup = sorted({c for c in header if header.count(c) > 1})
            if dup:
                raise ConfigError(f"trajectory file {p}, line {lineno}: duplicate column(s) {dup} in the header")
            continue
        if len(cells) != len(header):
            raise ConfigError(f"trajectory file {p}, line {lineno}: {len(cells)} fields, the header has "
                              f"{len(header)} ({','.join(header)})")
        vals = []
        for col, c in zip(header, cells):
            try:
                v = float(c)
            except ValueError:
                raise ConfigError(f"trajectory file {p}, line {lineno}, column {col!r}: {c!r} is not a "
                                  "number") from None
            if not math.isfinite(v):
                raise ConfigError(f"trajectory file {p}, line {lineno}, column {col!r}: value {c!r} is not finite")
            vals.append(v)
        rows.append(vals)
        lines.append(lineno)
    if header is None:
        raise ConfigError(f"trajectory file {p}: empty; need a header t,x,y,z[,psi] and at least 2 rows")
    if len(rows) < 2:
        raise ConfigError(f"trajectory file {p}: {len(rows)} data row(s); need at least 2")
    arr = np.asarray(rows, dtype=np.float64)
    cols = {c: arr[:, i] for i, c in enumerate(header)}
    tt = cols["t"]
    dtt = np.diff(tt)
    if np.any(dtt <= 0):
        i = int(np.argmax(dtt <= 0)) + 1
        raise ConfigError(f"trajectory file {p}, line {lines[i]}, column 't': time {tt[i]!r} does not increase "
                          f"(previous row t={tt[i - 1]!r}); t must be strictly increasing")
    tt = tt - tt[0]
    psi_col = cols.get("psi", np.zeros_like(tt))
    splines = [CubicSpline(tt, cols[c], bc_type="clamped") for c in ("x", "y", "z")]
    spsi = CubicSpline(tt, psi_col, bc_type="clamped")
    t_end = float(tt[-1])

    def build(t: np.ndarray) -> tuple[_Sig, _Sig, _Sig, _Sig]:
        tc = np.clip(t, 0.0, t_end)
        inside = (t >= 0.0) & (t <= t_end)

        def sig(s: Any) -> _Sig:
            return s(tc), np.where(inside, s(tc, 1), 0.0), np.where(inside, s(tc, 2), 0.0)

        return sig(splines[0]), sig(splines[1]), sig(splines[2]), sig(spsi)

    return Mission(name=f"file:{p.name}", duration=t_end,
                   description=f"trajectory file {p} ({len(rows)} rows, {t_end:g} s, clamped cubic spline)",
                   build=build)


# ====================================================================== excitation


@dataclass(frozen=True)
class Excitation:
    """Persistent excitation added to the four commands (before saturation to [0, 1]).

    Attributes
    ----------
    kind
        ``"multisine"`` (sum of ``n_freqs`` sines log-spaced in [f_min, f_max], random phases per rotor) or
        ``"noise"`` (Gaussian noise band-limited to [f_min, f_max] by an FFT mask).
    amplitude
        RMS of the added signal per rotor, in command units (e.g. 0.02 = 2 % of full command).
    f_min, f_max
        Band [Hz]; ``f_max`` must be below the Nyquist frequency of the flight.
    n_freqs
        Number of sines (multisine only).
    t_start
        Excitation starts at this time [s] (ramped in over 0.5 s), e.g. after take-off.
    seed
        Seed of the excitation's own numpy Generator (independent of the measurement-noise seed, so that
        the flown trajectory does not change with the noise draw).
    """

    kind: str = "multisine"
    amplitude: float = 0.02
    f_min: float = 0.5
    f_max: float = 8.0
    n_freqs: int = 12
    t_start: float = 2.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("multisine", "noise"):
            raise ConfigError(f"Excitation.kind must be 'multisine' or 'noise', got {self.kind!r}")
        for nm in ("amplitude", "f_min", "f_max", "t_start"):
            v = getattr(self, nm)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"Excitation.{nm} must be a finite number >= 0, got {v!r}")
        if not self.f_max > self.f_min > 0:
            raise ConfigError(f"Excitation needs 0 < f_min < f_max, got f_min={self.f_min!r}, f_max={self.f_max!r}")
        if not (isinstance(self.n_freqs, int) and self.n_freqs >= 1):
            raise ConfigError(f"Excitation.n_freqs must be an integer >= 1, got {self.n_freqs!r}")

    def signal(self, n: int, dt: float) -> np.ndarray:
        """The added commands, shape (n, 4), at ``t_k = k dt``."""
        if self.f_max >= 0.5 / dt:
            raise ConfigError(f"Excitation.f_max={self.f_max} Hz must be below the Nyquist frequency {0.5 / dt:g} Hz")
        rng = np.random.default_rng(self.seed)
        t = np.arange(n) * dt
        if self.kind == "multisine":
            f = np.geomspace(self.f_min, self.f_max, self.n_freqs)
            ph = rng.uniform(0.0, 2.0 * np.pi, size=(4, self.n_freqs))
            sig = np.sin(2.0 * np.pi * f[None, None, :] * t[:, None, None] + ph[None, :, :]).sum(axis=2)
        else:
            white = rng.standard_normal((n, 4))
            spec = np.fft.rfft(white, axis=0)
            fr = np.fft.rfftfreq(n, dt)
            spec[(fr < self.f_min) | (fr > self.f_max)] = 0.0
            sig = np.fft.irfft(spec, n=n, axis=0)
        rms = np.sqrt(np.mean(sig**2, axis=0))
        sig = sig / np.where(rms > 0, rms, 1.0) * self.amplitude
        env = np.clip((t - self.t_start) / 0.5, 0.0, 1.0)
        return sig * env[:, None]

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "amplitude": self.amplitude, "f_min": self.f_min, "f_max": self.f_max,
                "n_freqs": self.n_freqs, "t_start": self.t_start, "seed": self.seed}


# ====================================================================== controller


@dataclass(frozen=True)
class ControllerConfig:
    """Settings of the cascaded controller (immutable).

    Attributes
    ----------
    nominal
        The controller's own guess of the vehicle's parameters; None: use the parameters the vehicle is flown
        with (co-simulation default). It need not equal the truth: the z integrator absorbs a thrust error and
        the loops tolerate tens of percent of inertia error.
    damping
        Damping ratio of every loop.
    att_bandwidth, yaw_bandwidth, pos_bandwidth
        Natural frequencies [rad/s] of the roll/pitch, yaw and position loops; None: scaled to the vehicle
        (see :meth:`Controller.gains`).
    authority_fraction
        Fraction of the angular acceleration available around hover that an error of ``angle_scale`` may ask
        for (sets the scaled attitude bandwidth).
    angle_scale, yaw_scale
        Typical roll/pitch and yaw errors [rad] used by the gain scaling.
    pos_ratio
        Position bandwidth = attitude bandwidth / pos_ratio (time-scale separation), capped at ``pos_max``.
    pos_max
        Cap of the scaled position bandwidth [rad/s].
    z_integral
        Integral gain of the z loop relative to ``pos_bandwidth**3`` (0 disables it).
    max_tilt
        Tilt limit of the desired attitude [rad].
    min_thrust_accel
        Lower limit of the commanded vertical specific force as a fraction of g (never command free fall).
    yaw_accel_fraction
        The yaw loop asks for at most this fraction of the yaw angular acceleration available around hover
        (yaw is the weakest axis; beyond it the yaw reference is followed late rather than driving rotors to 0
        or 1).
    """

    nominal: QuadParams | None = None
    damping: float = 0.8
    att_bandwidth: float | None = None
    yaw_bandwidth: float | None = None
    pos_bandwidth: float | None = None
    authority_fraction: float = 0.6
    angle_scale: float = 0.1
    yaw_scale: float = 0.3
    pos_ratio: float = 4.0
    pos_max: float = 2.0
    z_integral: float = 0.4
    max_tilt: float = math.radians(35.0)
    min_thrust_accel: float = 0.2
    yaw_accel_fraction: float = 0.7

    def __post_init__(self) -> None:
        if self.nominal is not None and not isinstance(self.nominal, QuadParams):
            raise ConfigError("ControllerConfig.nominal must be a QuadParams or None, got "
                              f"{type(self.nominal).__name__}")
        for nm in ("damping", "authority_fraction", "angle_scale", "yaw_scale", "pos_ratio", "pos_max", "max_tilt",
                   "yaw_accel_fraction"):
            v = getattr(self, nm)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"ControllerConfig.{nm} must be a finite number > 0, got {v!r}")
        for nm in ("att_bandwidth", "yaw_bandwidth", "pos_bandwidth"):
            v = getattr(self, nm)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"ControllerConfig.{nm} must be None or a finite number > 0, got {v!r}")
        if not (isinstance(self.z_integral, (int, float)) and math.isfinite(self.z_integral) and self.z_integral >= 0):
            raise ConfigError(f"ControllerConfig.z_integral must be finite and >= 0, got {self.z_integral!r}")
        if not self.max_tilt < math.radians(80.0):
            raise ConfigError(f"ControllerConfig.max_tilt must be below 80 deg (in rad), got {self.max_tilt!r}")
        if not 0 < self.min_thrust_accel < 1:
            raise ConfigError(f"ControllerConfig.min_thrust_accel must be in (0, 1), got {self.min_thrust_accel!r}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ControllerConfig:
        """From a mapping of field names (an unknown key is an error)."""
        from dataclasses import fields as _fields

        names = [f.name for f in _fields(cls)]
        bad = [k for k in d if k not in names]
        if bad:
            raise ConfigError(f"unknown controller setting(s) {bad}; valid settings are {names}")
        return cls(**dict(d))

    def to_dict(self) -> dict[str, Any]:
        from dataclasses import fields as _fields

        out = {f.name: getattr(self, f.name) for f in _fields(self)}
        out["nominal"] = None if self.nominal is None else self.nominal.as_dict()
        return out


class Controller:
    """The cascaded controller for one vehicle guess, layout and step size (see module docstring).

    Parameters
    ----------
    nominal
        Parameters the controller believes (``config.nominal`` overrides it when set).
    layout
        Rotor layout the commands refer to.
    config
        Immutable settings.
    dt
        Control period [s] (used by the z integrator).

    The configuration and gains are fixed at construction; the only state is the z integrator, cleared by
    :meth:`reset`. :meth:`command` is the per-step path (plain floats).
    """

    def __init__(self, nominal: QuadParams, layout: RotorLayout = PLUS_PAPER,
                 config: ControllerConfig | None = None, dt: float = 0.01) -> None:
        cfg = config if config is not None else ControllerConfig()
        if not isinstance(cfg, ControllerConfig):
            raise ConfigError(f"controller config must be a ControllerConfig, got {type(cfg).__name__}")
        p = cfg.nominal if cfg.nominal is not None else nominal
        if not isinstance(p, QuadParams):
            raise ConfigError(f"controller nominal parameters must be a QuadParams, got {type(p).__name__}")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ConfigError(f"dt must be finite and > 0, got {dt!r}")
        self.config = cfg
        self.nominal = p
        self.layout = layout
        self.dt = float(dt)
        A = layout.mixer_matrix()
        if abs(np.linalg.det(A)) < 1e-9:
            raise ConfigError(f"rotor layout {layout.name!r}: mixer matrix is singular; cannot control thrust, "
                              "roll, pitch and yaw independently")
        Ainv = np.linalg.inv(A)
        # u_i^2 = c[i][0] T + c[i][1] tau_x + c[i][2] tau_y + c[i][3] tau_z   (T [N], tau [N m])
        scale = np.array([1.0 / p.b, 1.0 / (p.d * p.b), 1.0 / (p.d * p.b), 1.0 / p.k])
        C = Ainv * scale[None, :]
        self._C = tuple(tuple(float(v) for v in row) for row in C)
        self._gains = self._compute_gains(C)
        g = self._gains
        self._kp_xy = g["pos_bandwidth"] ** 2
        self._kd_xy = 2.0 * cfg.damping * g["pos_bandwidth"]
        self._ki_z = cfg.z_integral * g["pos_bandwidth"] ** 3
        self._k_att = g["att_bandwidth"] / (2.0 * cfg.damping)
        self._k_rate = 2.0 * cfg.damping * g["att_bandwidth"]
        self._k_yaw = g["yaw_bandwidth"] / (2.0 * cfg.damping)
        self._k_yrate = 2.0 * cfg.damping * g["yaw_bandwidth"]
        self._tan_tilt = math.tan(cfg.max_tilt)
        self._a3_max = cfg.yaw_accel_fraction * g["acc_max_yaw"]
        self._iz = 0.0
        self._iz_max = 0.5 * GRAVITY

    # ------------------------------------------------------------------ gains
    def _compute_gains(self, C: np.ndarray) -> dict[str, float]:
        p, cfg = self.nominal, self.config
        T_hover = p.m * GRAVITY
        q_hover = C[:, 0] * T_hover
        if np.any(q_hover >= 1.0):
            raise ConfigError(f"vehicle cannot hover: nominal parameters {p.as_dict()} need u^2 = {q_hover.tolist()} "
                              "(> 1) at hover; thrust-to-weight ratio is below 1")
        if np.any(q_hover <= 0.0):
            raise ConfigError(f"rotor layout {self.layout.name!r}: hover needs a non-positive u^2 on some rotor "
                              f"({q_hover.tolist()}); the layout is not a usable quadrotor")
        margin = float(np.min(np.minimum(q_hover, 1.0 - q_hover)))
        # largest torque per axis keeping every rotor inside [0, 1] around hover, as angular acceleration
        J = (p.Jx, p.Jy, p.Jz)
        acc_max = [margin / float(np.max(np.abs(C[:, j + 1]))) / J[j] for j in range(3)]
        wa = math.sqrt(cfg.authority_fraction * min(acc_max[0], acc_max[1]) / cfg.angle_scale)
        wy = math.sqrt(cfg.authority_fraction * acc_max[2] / cfg.yaw_scale)
        wa = cfg.att_bandwidth if cfg.att_bandwidth is not None else min(max(wa, 2.0), 30.0)
        wy = cfg.yaw_bandwidth if cfg.yaw_bandwidth is not None else min(max(wy, 0.5), 15.0)
        wp = cfg.pos_bandwidth if cfg.pos_bandwidth is not None else min(wa / cfg.pos_ratio, cfg.pos_max)
        return {"att_bandwidth": wa, "yaw_bandwidth": wy, "pos_bandwidth": wp, "hover_u2": float(np.max(q_hover)),
                "hover_margin_u2": margin, "acc_max_roll": acc_max[0], "acc_max_pitch": acc_max[1],
                "acc_max_yaw": acc_max[2]}

    def gains(self) -> dict[str, float]:
        """The gains in use: bandwidths [rad/s] and the authority figures they were scaled from
        (``acc_max_*`` [rad/s^2], hover ``u^2`` and its margin to the command limits)."""
        return dict(self._gains)

    def reset(self) -> None:
        """Clear the z integrator."""
        self._iz = 0.0

    # ------------------------------------------------------------------ per-step path
    def command(self, s: Sequence[float], r: Sequence[float]) -> tuple[float, float, float, float]:
        """Commands ``(u1, u2, u3, u4)`` in [0, 1] for state ``s`` (12 floats, model convention) and reference row
        ``r = (x, y, z, vx, vy, vz, ax, ay, az, psi, dpsi, ddpsi)`` (see :meth:`Reference.rows`).

        Advances the z integrator by ``dt``. Plain Python floats only.
        """
        x, y, z, vx, vy, vz, ph, th, ps, w1, w2, w3 = s
        rx, ry, rz, rvx, rvy, rvz, rax, ray, raz, rpsi, rdpsi, rddpsi = r
        p = self.nominal
        kp, kd = self._kp_xy, self._kd_xy
        ez = rz - z
        evz = rvz - vz
        # integrate a clipped error, and only while the vertical speed follows the reference: absorbs a
        # thrust-coefficient error (a slowly varying offset) without winding up while a step is being flown
        iz = self._iz
        if -0.3 < evz < 0.3:
            iz += self._ki_z * (ez if -0.2 < ez < 0.2 else (0.2 if ez > 0 else -0.2)) * self.dt
        if iz > self._iz_max:
            iz = self._iz_max
        elif iz < -self._iz_max:
            iz = -self._iz_max
        self._iz = iz
        # desired specific force (world) = acceleration + g e3
        fx = rax + kp * (rx - x) + kd * (rvx - vx)
        fy = ray + kp * (ry - y) + kd * (rvy - vy)
        fz = raz + kp * ez + kd * evz + iz + GRAVITY
        fzmin = self.config.min_thrust_accel * GRAVITY
        if fz < fzmin:
            fz = fzmin
        fh = math.sqrt(fx * fx + fy * fy)
        fhmax = fz * self._tan_tilt
        if fh > fhmax:
            sc = fhmax / fh
            fx *= sc
            fy *= sc
        sph, cph = math.sin(ph), math.cos(ph)
        sth, cth = math.sin(th), math.cos(th)
        sps, cps = math.sin(ps), math.cos(ps)
        # thrust along the current body z axis
        b3x = cph * sth * cps + sph * sps
        b3y = cph * sth * sps - sph * cps
        b3z = cph * cth
        T = p.m * (fx * b3x + fy * b3y + fz * b3z)
        if T < 0.0:
            T = 0.0
        # desired roll/pitch from the force direction in the *current* heading (a lagging yaw then does not
        # misdirect the thrust)
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        a = (fx * sps - fy * cps) / fn
        phd = math.asin(a if -1.0 < a < 1.0 else (1.0 if a > 0 else -1.0))
        thd = math.atan2(fx * cps + fy * sps, fz)
        # attitude loop -> desired Euler rates -> desired body rates (W = M^-1)
        dph = self._k_att * (phd - ph)
        dth = self._k_att * (thd - th)
        dps = self._k_yaw * ((rpsi - ps + math.pi) % (2.0 * math.pi) - math.pi) + rdpsi
        wd1 = dph - sth * dps
        wd2 = cph * dth + sph * cth * dps
        wd3 = -sph * dth + cph * cth * dps
        # rate loop -> angular acceleration -> torque (nominal inertia, gyroscopic compensation)
        jx, jy, jz = p.Jx, p.Jy, p.Jz
        a1 = self._k_rate * (wd1 - w1)
        a2 = self._k_rate * (wd2 - w2)
        a3 = self._k_yrate * (wd3 - w3) + cph * cth * rddpsi
        if a3 > self._a3_max:  # yaw is the weakest axis: ask for at most a fraction of its authority
            a3 = self._a3_max
        elif a3 < -self._a3_max:
            a3 = -self._a3_max
        t1 = jx * a1 + (jz - jy) * w2 * w3
        t2 = jy * a2 + (jx - jz) * w1 * w3
        t3 = jz * a3 + (jy - jx) * w1 * w2
        # mixer: u^2 = C [T, t1, t2, t3]; give up yaw first (keeping u^2 inside [0.01, 0.98], i.e. u in
        # [0.1, 0.99], so that a yaw demand alone never drives a rotor to a limit), then clip to [0, 1]
        c = self._C
        q0 = c[0][0] * T + c[0][1] * t1 + c[0][2] * t2
        q1 = c[1][0] * T + c[1][1] * t1 + c[1][2] * t2
        q2 = c[2][0] * T + c[2][1] * t1 + c[2][2] * t2
        q3 = c[3][0] * T + c[3][1] * t1 + c[3][2] * t2
        y0, y1, y2, y3 = c[0][3] * t3, c[1][3] * t3, c[2][3] * t3, c[3][3] * t3
        k = 1.0
        for qb, qy in ((q0, y0), (q1, y1), (q2, y2), (q3, y3)):
            v = qb + qy
            if v > 0.98 and qy > 0.0:
                lim = (0.98 - qb) / qy
                if lim < k:
                    k = lim if lim > 0.0 else 0.0
            elif v < 0.01 and qy < 0.0:
                lim = (0.01 - qb) / qy
                if lim < k:
                    k = lim if lim > 0.0 else 0.0
        out = []
        for qb, qy in ((q0, y0), (q1, y1), (q2, y2), (q3, y3)):
            v = qb + k * qy
            out.append(0.0 if v <= 0.0 else (1.0 if v >= 1.0 else math.sqrt(v)))
        return out[0], out[1], out[2], out[3]


DEFAULT_SETPOINT_POS_BANDWIDTH = 1.5
"""Position-loop bandwidth [rad/s] of :class:`SetpointController` when ``ControllerConfig.pos_bandwidth`` is None:
the FMU's own attitude loop is unknown to quadflow, so the outer loop stays slow (a first-order attitude response
of 0.125 s costs it 11 deg of phase)."""

DEFAULT_SETPOINT_YAW_BANDWIDTH = 2.0
"""Yaw-loop gain [1/s] of :class:`SetpointController` for yaw-rate set-points when ``yaw_bandwidth`` is None."""


class SetpointController:
    """The outer loops of :class:`Controller` alone, for a plant that closes its own attitude loop.

    The position loop (PD + integral on z, reference feed-forward, tilt limit; the same law as
    :meth:`Controller.command`) gives the desired specific force; from it come the collective thrust command along
    the current body z axis and the roll/pitch set-points in the current heading. Yaw is passed as the reference
    angle (``yaw_mode="angle"``) or as a yaw-rate set-point ``k (psi_ref - psi) + psi_ref'`` (``"rate"``).

    Parameters
    ----------
    config
        :class:`ControllerConfig`; ``pos_bandwidth`` (default :data:`DEFAULT_SETPOINT_POS_BANDWIDTH`),
        ``yaw_bandwidth`` (default :data:`DEFAULT_SETPOINT_YAW_BANDWIDTH`), ``damping``, ``z_integral``,
        ``max_tilt`` and ``min_thrust_accel`` are used; ``nominal`` is not (no rotor-level model is needed).
    dt
        Control period [s] (the z integrator).
    hover_thrust
        The thrust command that holds the vehicle in hover (the mapping's ``hover_thrust`` or found by trimming);
        for a thrust input in newtons, the weight m g.
    thrust_curve
        ``"linear"``: thrust proportional to the command (command = hover * f / g); ``"quadratic"``: thrust
        proportional to its square (command = hover * sqrt(f / g)); ``f`` the specific thrust asked for.
    yaw_mode
        ``"angle"`` or ``"rate"``.
    bounds
        Optional (low, high) per output (thrust, phi, theta, yaw) in the plant's model units; outputs are clamped.
    """

    def __init__(self, config: ControllerConfig | None = None, dt: float = 0.01, *, hover_thrust: float,
                 thrust_curve: str = "linear", yaw_mode: str = "angle",
                 bounds: Sequence[tuple[float, float]] | None = None) -> None:
        cfg = config if config is not None else ControllerConfig()
        if not isinstance(cfg, ControllerConfig):
            raise ConfigError(f"controller config must be a ControllerConfig, got {type(cfg).__name__}")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ConfigError(f"dt must be finite and > 0, got {dt!r}")
        if not (isinstance(hover_thrust, (int, float)) and math.isfinite(hover_thrust) and hover_thrust > 0):
            raise ConfigError(f"hover_thrust must be a finite number > 0, got {hover_thrust!r}")
        if thrust_curve not in ("linear", "quadratic"):
            raise ConfigError(f"thrust_curve must be 'linear' or 'quadratic', got {thrust_curve!r}")
        if yaw_mode not in ("angle", "rate"):
            raise ConfigError(f"yaw_mode must be 'angle' or 'rate', got {yaw_mode!r}")
        self.config = cfg
        self.dt = float(dt)
        self.hover_thrust = float(hover_thrust)
        self.thrust_curve = thrust_curve
        self.yaw_mode = yaw_mode
        b = list(bounds) if bounds is not None else [(-math.inf, math.inf)] * 4
        if len(b) != 4:
            raise ConfigError(f"bounds must give (low, high) for 4 outputs, got {len(b)}")
        self.bounds = [(float(lo), float(hi)) for lo, hi in b]
        wp = cfg.pos_bandwidth if cfg.pos_bandwidth is not None else min(DEFAULT_SETPOINT_POS_BANDWIDTH, cfg.pos_max)
        wy = cfg.yaw_bandwidth if cfg.yaw_bandwidth is not None else DEFAULT_SETPOINT_YAW_BANDWIDTH
        self._gains = {"pos_bandwidth": wp, "yaw_bandwidth": wy, "hover_thrust": self.hover_thrust}
        self._kp = wp * wp
        self._kd = 2.0 * cfg.damping * wp
        self._ki_z = cfg.z_integral * wp ** 3
        self._k_yaw = wy
        self._tan_tilt = math.tan(cfg.max_tilt)
        self._iz = 0.0
        self._iz_max = 0.5 * GRAVITY

    def gains(self) -> dict[str, float]:
        """Position and yaw bandwidths [rad/s] and the hover thrust command in use."""
        return dict(self._gains)

    def reset(self) -> None:
        """Clear the z integrator."""
        self._iz = 0.0

    def command(self, s: Sequence[float], r: Sequence[float]) -> tuple[float, float, float, float]:
        """``(thrust, phi_sp, theta_sp, yaw_sp)`` for state ``s`` (12, model convention) and reference row ``r``
        (see :meth:`Reference.rows`); clamped to :attr:`bounds`. Advances the z integrator by ``dt``."""
        x, y, z, vx, vy, vz, ph, th, ps, _w1, _w2, _w3 = s
        rx, ry, rz, rvx, rvy, rvz, rax, ray, raz, rpsi, rdpsi, _rddpsi = r
        kp, kd = self._kp, self._kd
        ez = rz - z
        evz = rvz - vz
        iz = self._iz
        # integrate only near the reference (a slowly varying thrust error: battery, drag, the trim's miss), so a
        # step of the reference does not wind it up
        if -0.1 < evz < 0.1 and -0.1 < ez < 0.1:
            iz += self._ki_z * ez * self.dt
        iz = min(max(iz, -self._iz_max), self._iz_max)
        self._iz = iz
        fx = rax + kp * (rx - x) + kd * (rvx - vx)
        fy = ray + kp * (ry - y) + kd * (rvy - vy)
        fz = raz + kp * ez + kd * evz + iz + GRAVITY
        fz = max(fz, self.config.min_thrust_accel * GRAVITY)
        fh = math.sqrt(fx * fx + fy * fy)
        fhmax = fz * self._tan_tilt
        if fh > fhmax:
            fx *= fhmax / fh
            fy *= fhmax / fh
        sph, cph = math.sin(ph), math.cos(ph)
        sth, cth = math.sin(th), math.cos(th)
        sps, cps = math.sin(ps), math.cos(ps)
        f = max(fx * (cph * sth * cps + sph * sps) + fy * (cph * sth * sps - sph * cps) + fz * cph * cth, 0.0)
        ratio = f / GRAVITY
        thrust = self.hover_thrust * (ratio if self.thrust_curve == "linear" else math.sqrt(ratio))
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        a = (fx * sps - fy * cps) / fn
        phd = math.asin(a if -1.0 < a < 1.0 else (1.0 if a > 0 else -1.0))
        thd = math.atan2(fx * cps + fy * sps, fz)
        if self.yaw_mode == "angle":
            yaw = rpsi
        else:
            yaw = self._k_yaw * ((rpsi - ps + math.pi) % (2.0 * math.pi) - math.pi) + rdpsi
        out = []
        for v, (lo, hi) in zip((thrust, phd, thd, yaw), self.bounds):
            out.append(lo if v < lo else (hi if v > hi else v))
        return out[0], out[1], out[2], out[3]


# ====================================================================== random vehicles


def random_quadrotor(rng: np.random.Generator) -> QuadParams:
    """A random plausible quadrotor (normalised commands): mass 0.3-2 kg, arm 0.1-0.3 m, thrust-to-weight 1.8-3,
    ``Jx = m d^2 U(0.8, 2)``, ``Jy = Jx U(0.8, 1.25)``, ``Jz = (Jx + Jy) U(0.6, 0.95)``, ``k = b U(0.01, 0.03)`` m.
    Draws from the given Generator only."""
    if not isinstance(rng, np.random.Generator):
        raise ConfigError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    m = rng.uniform(0.3, 2.0)
    d = rng.uniform(0.1, 0.3)
    tw = rng.uniform(1.8, 3.0)
    b = tw * m * GRAVITY / 4.0
    jx = m * d * d * rng.uniform(0.8, 2.0)
    jy = jx * rng.uniform(0.8, 1.25)
    jz = (jx + jy) * rng.uniform(0.6, 0.95)
    k = b * rng.uniform(0.01, 0.03)
    return QuadParams(m=m, d=d, Jx=jx, Jy=jy, Jz=jz, b=b, k=k)
