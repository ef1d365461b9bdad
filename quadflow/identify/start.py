"""Starting values for the groups least squares withholds (one job: a start that the log gives, never Table 1).

When least squares leaves a group out (non-positive: not determined or physically impossible, NaN in its
``theta``), the EKF and the PINN still need a starting value for it. :func:`partial_start` keeps least squares'
finite positive groups and gives each withheld one a start from the flight itself, with a wide log-normal prior:

* ``b_over_m``: the hover balance, g / mean(sum u^2) (the mean vertical thrust carries the weight);
* a torque group: the magnitude of the response, std(angular acceleration) / std(torque command) about that
  axis (the sign and the correlation, which least squares could not use, play no part; the measurement noise's
  share taken out, or the raw ratio as an upper bound when the noise explains it all), capped at the top of the
  rigid-body range ``b/m / (d * Jx/(m d^2))`` (arm length ``d`` from the anchors or the log's rotor geometry when
  known, else :data:`ARM_RANGE_M`; :data:`INERTIA_RANGE`, :data:`YAW_ARM_RANGE_M`); the geometric middle of that
  range when the flight holds no attitude data;
* ``Jz_over_Jx``: the geometric middle of :data:`JZ_JX_RANGE`.

A withheld group's prior is :data:`WITHHELD_LOG_SD` (one decade, 1 sigma) in the log. Nothing is read from the
flight's truth, its ``meta.known_params`` or the paper's Table 1. Numerical core: no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..flight import Flight
from ..model import STATE_NAMES
from ..params import GROUP_NAMES

ARM_RANGE_M: tuple[float, float] = (0.04, 0.5)
"""Plausible arm length d [m] of a quadrotor when neither the anchors nor the log give it (micro to large)."""
INERTIA_RANGE: tuple[float, float] = (0.1, 2.0)
"""Plausible Jx / (m d^2) (and Jy / (m d^2)): 0.15-0.3 for common frames, up to ~2 for heavy arms and payloads."""
JZ_JX_RANGE: tuple[float, float] = (1.0, 2.0)
"""Plausible Jz / Jx: at most 1 + Jy/Jx (perpendicular-axis bound), about 1 or more for a flat frame."""
YAW_ARM_RANGE_M: tuple[float, float] = (0.005, 0.05)
"""Plausible k / b [m]: reaction torque per unit thrust of a propeller."""
WITHHELD_LOG_SD: float = math.log(10.0)
"""Prior std (log scale) of a withheld group's start: one decade, so the filter can move it."""
HOVER_LOG_SD: float = math.log(1.5)
"""Prior std (log scale) of b/m from the hover balance (climbs, descents and tilt move the mean thrust)."""


@dataclass(frozen=True)
class GroupStart:
    """Where one group starts: ``value``, its prior ``log_sd`` (NaN for least squares' own groups: the caller's
    width applies), ``source`` ("lsq" or "log") and ``how`` (one phrase)."""

    value: float
    log_sd: float
    source: str
    how: str


def _mid(lo: float, hi: float) -> float:
    return math.sqrt(lo * hi)


def _arm(known: Mapping[str, float], flight: Flight) -> tuple[float | None, str]:
    if "d" in known and float(known["d"]) > 0:
        return float(known["d"]), f"arm d = {float(known['d']):.3g} m (anchor)"
    r = flight.meta.extra.get("rotor_radius_m") if flight.meta.extra else None
    if r is not None and math.isfinite(float(r)) and float(r) > 0:
        return float(r), f"arm d = {float(r):.3g} m (the log's rotor geometry)"
    return None, f"arm d {ARM_RANGE_M[0]:g}-{ARM_RANGE_M[1]:g} m (not known)"


def _response_ratios(flight: Flight) -> tuple[np.ndarray, np.ndarray]:
    """std(angular acceleration) / std(torque command) per body axis: ``(ratio, raw)`` (3,) each, NaN where the
    flight cannot say. ``ratio`` has the variance that the measurement noise adds to the differentiated signal
    taken out (NaN when the noise explains all of it); ``raw`` keeps it (an upper bound of the response)."""
    out = np.full(3, np.nan)
    raw = np.full(3, np.nan)
    chans = set(flight.observed_channels())
    n, dt = flight.n, flight.dt
    if n < 9 or not (dt > 0):
        return out, raw
    from scipy.signal import savgol_coeffs, savgol_filter

    from ..numerics import estimate_noise

    win = max(5, int(round(0.2 / dt)) | 1)
    win = min(win, n if n % 2 == 1 else n - 1)
    if win < 5:
        return out, raw
    A = flight.meta.layout.mixer_matrix()
    tau = (np.asarray(flight.U, dtype=float) ** 2) @ A.T  # (n, 4): thrust, roll, pitch, yaw commands
    for a in range(3):
        w, ang = STATE_NAMES[9 + a], STATE_NAMES[6 + a]
        name, order = (w, 1) if w in chans else (ang, 2) if ang in chans else (None, 0)
        if name is None:
            continue
        yy, sg = flight.observations((name,))
        y = yy[:, 0]
        ok = np.isfinite(y)
        if ok.sum() < max(9, n // 5):
            continue
        y = np.interp(np.arange(n), np.flatnonzero(ok), np.unwrap(y[ok]) if order == 2 else y[ok])
        # small angles: body rates ~ Euler-angle rates; angular acceleration by a cubic Savitzky-Golay (~0.2 s)
        acc = savgol_filter(y, win, 3, deriv=order, delta=dt, mode="interp")
        s_cmd = float(np.std(tau[:, 1 + a]))
        # the measurement noise's share of that derivative's variance (white noise through the filter) taken out
        sig = float(sg[0]) if float(sg[0]) > 0 else float(estimate_noise(y[:, None])[0])
        coef = savgol_coeffs(win, 3, deriv=order, delta=dt, use="dot")
        noise_var = (sig**2 * float(np.sum(coef**2))) if math.isfinite(sig) else 0.0
        s_acc = math.sqrt(max(float(np.var(acc)) - noise_var, 0.0))
        if s_cmd > 0 and math.isfinite(float(np.std(acc))):
            raw[a] = float(np.std(acc)) / s_cmd
            if s_acc > 0:
                out[a] = s_acc / s_cmd
    return out, raw


def partial_start(theta_lsq: np.ndarray, flight: Flight, gravity: float, known: Mapping[str, float]
                  ) -> tuple[np.ndarray, dict[str, GroupStart]]:
    """Start (5,) and per-group :class:`GroupStart`: least squares' finite positive groups as they are, every other
    group from the log (see the module docstring)."""
    th_l = np.asarray(theta_lsq, dtype=float).reshape(5)
    have = np.isfinite(th_l) & (th_l > 0)
    starts: dict[str, GroupStart] = {}
    for i, g in enumerate(GROUP_NAMES):
        if have[i]:
            starts[g] = GroupStart(float(th_l[i]), math.nan, "lsq", "least squares")
    if not have[0]:
        usum = float(np.mean(np.sum(np.asarray(flight.U, dtype=float) ** 2, axis=1)))
        bm = gravity / usum if usum > 0 and math.isfinite(usum) else math.nan
        if not (math.isfinite(bm) and bm > 0):
            bm = 1.0
            starts["b_over_m"] = GroupStart(bm, WITHHELD_LOG_SD, "log", "no thrust in the commands: 1, prior 1 decade")
        else:
            starts["b_over_m"] = GroupStart(bm, HOVER_LOG_SD, "log",
                                            f"hover balance g / mean(sum u^2) = {bm:.4g}, prior x/÷ 1.5")
    bm = starts["b_over_m"].value
    rz = starts["Jz_over_Jx"].value if have[4] else _mid(*JZ_JX_RANGE)
    if not have[4]:
        starts["Jz_over_Jx"] = GroupStart(rz, WITHHELD_LOG_SD, "log",
                                          f"middle of the plausible {JZ_JX_RANGE[0]:g}-{JZ_JX_RANGE[1]:g}, prior "
                                          "1 decade")
    if not np.all(have[1:4]):
        d, d_how = _arm(known, flight)
        dlo, dhi = (d, d) if d is not None else ARM_RANGE_M
        klo, khi = INERTIA_RANGE
        # physically plausible ranges of the torque groups, given b/m (and Jz/Jx for yaw)
        rng = {"db_over_Jx": (bm / (dhi * khi), bm / (dlo * klo)),
               "db_over_Jy": (bm / (dhi * khi), bm / (dlo * klo)),
               "k_over_Jz": (bm * YAW_ARM_RANGE_M[0] / (dhi**2 * khi * rz),
                             bm * YAW_ARM_RANGE_M[1] / (dlo**2 * klo * rz))}
        ratio, raw = _response_ratios(flight)
        for a, g in enumerate(("db_over_Jx", "db_over_Jy", "k_over_Jz")):
            if have[1 + a]:
                continue
            lo, hi = rng[g]
            r, r0 = float(ratio[a]), float(raw[a])
            # the log's own response magnitude comes first (the motors' lag and the autopilot's filtering can
            # make it far smaller than the rigid-body range says); above the range it is noise, so capped
            if math.isfinite(r) and r > 0:
                v, what = min(r, hi), f"response magnitude std(angular acceleration)/std(torque command) = {r:.4g}"
            elif math.isfinite(r0) and r0 > 0:
                v, what = min(r0, hi), (f"response magnitude at most {r0:.4g} (std(angular acceleration)/std(torque "
                                        "command); the measurement noise explains its whole variance)")
            else:
                v, what = _mid(lo, hi), "no attitude data"
            cap = f", capped at the plausible maximum {hi:.3g}" if v == hi else ""
            how = (f"{what}{cap}; rigid-body range {lo:.3g}-{hi:.3g} for {d_how}, prior 1 decade"
                   if what != "no attitude data" else
                   f"middle of the rigid-body range {lo:.3g}-{hi:.3g} for {d_how}, no attitude data; prior 1 decade")
            starts[g] = GroupStart(float(v), WITHHELD_LOG_SD, "log", how)
    th = np.array([starts[g].value for g in GROUP_NAMES], dtype=float)
    return th, {g: starts[g] for g in GROUP_NAMES}


def describe(starts: Mapping[str, GroupStart], withheld_note: str = "withheld by least squares") -> str:
    """One phrase: which groups started from least squares, which from the log and how."""
    lsq_g = [g for g, s in starts.items() if s.source == "lsq"]
    log_g = [(g, s) for g, s in starts.items() if s.source != "lsq"]
    parts = []
    if lsq_g:
        parts.append("least squares for " + ", ".join(lsq_g))
    if log_g:
        parts.append(f"the log (Table 1 not used) for the groups {withheld_note}: "
                     + "; ".join(f"{g} = {s.value:.4g} ({s.how})" for g, s in log_g))
    return "; ".join(parts)


__all__ = ["ARM_RANGE_M", "GroupStart", "HOVER_LOG_SD", "INERTIA_RANGE", "JZ_JX_RANGE", "WITHHELD_LOG_SD",
           "YAW_ARM_RANGE_M", "describe", "partial_start"]
