"""What the co-simulation master needs for plants that place themselves or fly their own attitude loop.

An FMU may start where it places itself (:func:`reconcile_start`: the mission offset that makes its start the
mission's, or an error with the numbers), and a set-point FMU (thrust and attitude set-points in, its own
attitude loop inside) needs its hover thrust trimmed (:func:`trim_hover`) and hides its rotors: what its data do
determine is estimated from the measurements alone by :func:`setpoint_response` and worded by
:func:`setpoint_text`. Used by :func:`quadflow.sources.cosim.fly`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..model import GRAVITY, STATE_NAMES
from ..params import PLUS_PAPER, RotorLayout

__all__ = ["NO_ROTOR_LAYOUT", "START_TOLERANCE", "TRIM_SECONDS", "plant_name", "reconcile_start",
           "setpoint_response", "setpoint_text", "trim_hover"]


START_TOLERANCE: dict[str, float] = {"v": 0.05, "angle": 0.05, "rate": 0.05}
"""How far the FMU's own start may differ from the mission's start in velocity [m/s], roll/pitch [rad] and body
rates [rad/s] for :func:`fly` to still fly the mission from there (position and yaw are absorbed by offsetting
the mission)."""

TRIM_SECONDS = 0.1
"""Length of the full-thrust trial with which :func:`fly` finds the hover thrust of a set-point FMU."""

NO_ROTOR_LAYOUT = RotorLayout(
    name="none (set-point inputs)", xy=PLUS_PAPER.xy, yaw_sign=PLUS_PAPER.yaw_sign,
    description="the FMU takes thrust and attitude set-points and closes its own attitude loop: its rotors are not "
    "visible to quadflow (placeholder geometry, not used)")
"""The layout a Flight of a set-point FMU carries (it has no rotor-level commands)."""

_ROTOR_GROUPS_TEXT = "b/m, d*b/Jx, d*b/Jy, k/Jz and Jz/Jx (and so m, d, Jx, Jy, Jz, b, k)"


def plant_name(plant: Any) -> str:
    p = getattr(plant, "fmu_path", None)
    return Path(p).name if p else type(plant).__name__


def reconcile_start(plant: Any, want: Sequence[float], got: Sequence[float]) -> dict[str, float]:
    """The mission offset that makes a plant's own start state the mission's start, or ConfigError with the
    numbers when the two cannot be reconciled (a different velocity, tilt or rotation)."""
    d = [g - w for g, w in zip(got, want)]
    tol = START_TOLERANCE
    limits = [None, None, None] + [tol["v"]] * 3 + [tol["angle"]] * 2 + [None] + [tol["rate"]] * 3
    bad = [(STATE_NAMES[i], got[i], want[i]) for i, lim in enumerate(limits)
           if lim is not None and not abs(d[i]) <= lim]
    if bad:
        units = {"vx": "m/s", "vy": "m/s", "vz": "m/s", "phi": "rad", "theta": "rad", "w1": "rad/s", "w2": "rad/s",
                 "w3": "rad/s"}
        raise ConfigError(
            f"{plant_name(plant)} starts in a state the mission cannot be moved to: "
            + ", ".join(f"{n} = {g:.6g} {units[n]} (mission start {w:.6g})" for n, g, w in bad)
            + f"; a different position and yaw are absorbed by offsetting the mission, a velocity, tilt or rotation "
            f"beyond {tol['v']:g} m/s / {tol['angle']:g} rad / {tol['rate']:g} rad/s is not (map the FMU's initial "
            "state in the mapping's initial_state, or pass s0= with the FMU's start)")
    off = {"x": d[0], "y": d[1], "z": d[2], "psi": d[8]}
    return {k: float(v) for k, v in off.items() if abs(v) > 1e-12}


def trim_hover(plant: Any, s_start: Sequence[float], dt: float, keys: Sequence[str], bounds: Sequence[Any],
                curve: str) -> tuple[float, str]:
    """The hover thrust command of a set-point plant from a full-thrust trial of :data:`TRIM_SECONDS` from its
    start state (attitude held level, no yaw rate): a_z + g = c * command (linear) or c * command^2."""
    hi = bounds[0][1]
    full = hi if math.isfinite(hi) else 1.0
    n = max(1, int(round(TRIM_SECONDS / dt)))
    yaw = s_start[8] if keys[3] == "psi" else 0.0
    s = list(s_start)
    for _ in range(n):
        s = plant.step((full, 0.0, 0.0, yaw), dt)
    a = (s[5] - s_start[5]) / (n * dt)
    lift = a + GRAVITY
    if not (math.isfinite(lift) and lift > GRAVITY):
        raise ConfigError(f"{plant_name(plant)}: a full-thrust trial (command {full:g} for {n * dt:g} s) gave a "
                          f"vertical acceleration of {a:.4g} m/s^2: the vehicle cannot lift off, so no hover thrust "
                          "can be trimmed (give \"hover_thrust\" in the mapping's inputs, or check the thrust "
                          "input's scale)")
    hover = full * GRAVITY / lift if curve == "linear" else full * math.sqrt(GRAVITY / lift)
    note = (f"hover thrust command {hover:.4g} found by trimming: a full-thrust trial (command {full:g} for "
            f"{n * dt:g} s from the start state) accelerated the vehicle upward at {a:.4g} m/s^2, thrust taken "
            f"{curve} in the command; the z integrator absorbs what the trial misses")
    return hover, note


def _first_order_fit(y: np.ndarray, u: np.ndarray, dt: float, integrate: bool = False) -> tuple[float, float, float]:
    """Output-error fit of a first-order response ``x' = (K u - x) / tau`` (``y = x``, or ``y = integral of x``
    when ``integrate``) to measurements ``y``: returns (tau [s], K, RMS residual)."""
    from scipy.optimize import minimize

    def sim(p: np.ndarray) -> np.ndarray:
        tau, gain = math.exp(p[0]), p[1]
        a = math.exp(-dt / tau)
        from scipy.signal import lfilter

        if integrate:
            x = lfilter([0.0, 1.0 - a], [1.0, -a], gain * u)
            return y[0] + np.concatenate([[0.0], np.cumsum(x[:-1]) * dt])
        x = lfilter([0.0, 1.0 - a], [1.0, -a], gain * u, zi=[a * y[0]])[0]
        x[0] = y[0]
        return x

    def cost(p: np.ndarray) -> float:
        r = y - sim(p)
        return float(np.dot(r, r))

    best = min((minimize(cost, np.array([math.log(t0), 1.0]), method="Nelder-Mead",
                         options={"xatol": 1e-6, "fatol": 1e-12, "maxiter": 800}) for t0 in (0.05, 0.3)),
               key=lambda r: r.fun)
    return math.exp(best.x[0]), float(best.x[1]), math.sqrt(best.fun / len(y))


def setpoint_response(flight_t: np.ndarray, U: np.ndarray, meas: Mapping[str, np.ndarray], keys: Sequence[str],
                      curve: str, thrust_unit: str) -> dict[str, Any]:
    """What the measurements of a set-point flight determine, estimated from them alone (never from the truth):
    first-order time constants (and gains) from each attitude set-point to the measured angle, the yaw response,
    and the hover thrust command from the measured heave (a regression of the vertical acceleration, smoothed from
    the measured height, on the thrust command along the measured tilt). Channels that were not measured are
    left out."""
    from scipy.signal import savgol_filter

    dt = float(flight_t[1] - flight_t[0])
    out: dict[str, Any] = {"method": "output-error fits on the measured channels (first-order responses); hover "
                                     "from the measured heave"}
    for j, ch in ((1, "phi"), (2, "theta")):
        if ch in meas:
            tau, gain, rms = _first_order_fit(np.asarray(meas[ch]), U[:, j], dt)
            out[ch] = {"tau_s": tau, "gain": gain, "rms_residual_rad": rms}
    if "psi" in meas:
        tau, gain, rms = _first_order_fit(np.asarray(meas["psi"]), U[:, 3], dt, integrate=keys[3] == "yaw_rate")
        out["psi"] = {"tau_s": tau, "gain": gain, "rms_residual_rad": rms,
                      "input": "yaw-rate set-point" if keys[3] == "yaw_rate" else "yaw set-point"}
    if "z" in meas and thrust_unit != "N":
        win = int(round(0.5 / dt)) | 1
        if len(flight_t) > 3 * win:
            az = savgol_filter(np.asarray(meas["z"]), win, 3, deriv=2, delta=dt)
            tilt = np.ones_like(az)
            if "phi" in meas and "theta" in meas:
                tilt = np.cos(meas["phi"]) * np.cos(meas["theta"])
            x = U[:, 0] if curve == "linear" else U[:, 0] ** 2
            x = x * tilt
            sl = slice(win, len(az) - win)
            c = float(np.dot(x[sl], az[sl] + GRAVITY) / np.dot(x[sl], x[sl]))
            if c > 0:
                hover = GRAVITY / c if curve == "linear" else math.sqrt(GRAVITY / c)
                out["hover_thrust"] = {"value": hover, "thrust_curve": curve,
                                       "note": "flight mean, battery and drag included"}
    return out


def setpoint_text(resp: Mapping[str, Any], keys: Sequence[str]) -> str:
    can = []
    if "hover_thrust" in resp:
        can.append(f"the hover thrust command ({resp['hover_thrust']['value']:.4g}, {resp['hover_thrust']['note']})")
    ang = [f"{ch} {resp[ch]['tau_s']:.3g} s (gain {resp[ch]['gain']:.3g})" for ch in ("phi", "theta") if ch in resp]
    if ang:
        can.append("first-order attitude responses from the set-points, time constants " + ", ".join(ang))
    if "psi" in resp:
        p = resp["psi"]
        can.append(f"the yaw response to the {p['input']} (time constant {p['tau_s']:.3g} s, gain {p['gain']:.3g})")
    what = "; ".join(can) if can else "the response of the FMU's own attitude loop to its set-points"
    return (f"set-point inputs ({', '.join(keys)}) pass through the FMU's own attitude loop, so the rotor-level "
            f"groups {_ROTOR_GROUPS_TEXT} cannot be determined from them; what these data determine, estimated "
            f"from the measurements: {what}")
