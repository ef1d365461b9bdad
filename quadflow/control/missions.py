"""Missions flown in co-simulation: named reference trajectories, trajectory files, the sampled reference.

Frames and units follow :mod:`quadflow.model`: world frame z up (gravity along -z), body Front-Left-Up, ZYX Euler
angles [rad], positions [m], time [s], commands ``u_i`` normalised in [0, 1].

Missions (:func:`get_mission`): ``"paper"`` (15 s: take-off, climb, figure-eight, yaw sweep to +-60 deg, heave),
``"hover_steps"`` (hover with position and yaw steps) and user trajectory files (CSV of ``t,x,y,z[,psi]``
waypoints, interpolated by a clamped cubic spline; a densely sampled time series is read the same way).
A mission turns into a :class:`Reference` (arrays on the simulation grid) with :meth:`Mission.reference`.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError

__all__ = ["HOVER_STEPS", "MISSIONS", "PAPER", "Mission", "Reference", "get_mission", "load_trajectory_csv",
           "mission_names"]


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
