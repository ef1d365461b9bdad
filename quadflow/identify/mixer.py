"""Motor commands from the mixer inputs: ArduPilot's motor matrix, checked against the logged motor outputs (issue 10).

Numerical core only (no I/O). ArduPilot logs the mixer's roll/pitch/yaw inputs (``RATE.ROut/POut/YOut``) at the
attitude-loop rate (25-50 Hz) while the motor outputs (``RCOU``) are often logged at 10 Hz. AP_MotorsMatrix mixes
in thrust space::

    thrust_i = throttle + roll_i * R + pitch_i * P + yaw_i * Y          (then the thrust curve to PWM)

with the frame's factors (roll ``cos(angle + 90 deg)``, pitch ``cos(angle)``, yaw +-1, each set normalised to a
largest magnitude of 0.5, ``AP_MotorsMatrix::normalise_rpy_factors``; an autopilot convention, so they live in
:func:`quadflow.autopilots.ardupilot.ardupilot_factors`, re-exported here). quadflow's thrust fraction is
``T_i = u_i**2`` (the reader inverts the thrust curve), so the torque regressors ``r = A @ T``
(:meth:`quadflow.params.RotorLayout.mixer_matrix`) are linear in the mixer inputs: ``r_axis = G0 @ (R, P, Y)``
with the nominal ``G0 = 0.5 A[1:] @ F.T``. In flight ArduPilot scales the inputs by its compensation gain
(battery voltage, air density) and limits them when motors saturate, so the gain is *calibrated* on the logged
motor outputs at their own sample times: per axis a least-squares fit ``r_axis(t_motor) = g @ mixer(t_motor) + c``.
The calibrated gain, its ratio to the nominal one, and the residual (RMS and R^2 at the motor sample times) are
reported; the reconstruction is used only when it reproduces the logged outputs (:data:`MIN_R2`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..autopilots.ardupilot import ardupilot_factors, ardupilot_mixer_inputs
from ..params import RotorLayout

MIN_R2 = 0.8
"""Smallest R^2 (per roll and pitch axis, at the motor sample times) for the reconstruction to be used."""


def nominal_gain(layout: RotorLayout) -> np.ndarray:
    """``G0`` (3, 3): torque regressors (roll, pitch, yaw lever sums, FLU) per unit FLU mixer input."""
    A = layout.mixer_matrix()
    F = ardupilot_factors(layout) * np.array([1.0, -1.0, -1.0])[:, None]  # FLU-sense factors
    return A[1:4] @ F.T


@dataclass
class Reconstruction:
    """Torque regressors at the mixer sample times, and the check against the logged motor outputs."""

    t: np.ndarray            # mixer sample times [s]
    r: np.ndarray            # (m, 3) roll, pitch, yaw lever sums (thrust-fraction units, FLU)
    gain: np.ndarray         # (3, 3) calibrated
    offset: np.ndarray       # (3,)
    info: dict[str, Any]

    @property
    def usable(self) -> bool:
        return bool(self.info["usable"])


def reconstruct(t_mix: np.ndarray, mix: np.ndarray, t_mot: np.ndarray, T_mot: np.ndarray,
                layout: RotorLayout) -> Reconstruction:
    """Calibrate the mixer inputs (``t_mix``, ``mix`` (m, 3) FLU) on the motor thrust fractions (``t_mot``,
    ``T_mot`` (k, 4)) and return the torque regressors at the mixer rate (module docstring)."""
    A = layout.mixer_matrix()
    inside = (t_mot >= t_mix[0]) & (t_mot <= t_mix[-1])
    tm, Tm = t_mot[inside], T_mot[inside]
    if tm.size < 20:
        raise ValueError(f"only {tm.size} motor samples overlap the mixer stream: cannot calibrate it")
    X = np.column_stack([np.interp(tm, t_mix, mix[:, j]) for j in range(3)] + [np.ones(tm.size)])
    Y = Tm @ A[1:4].T
    coef, *_ = np.linalg.lstsq(X, Y, rcond=None)
    E = Y - X @ coef
    G, c = coef[:3].T, coef[3]
    G0 = nominal_gain(layout)
    r2 = [1.0 - float(E[:, j] @ E[:, j]) / max(float(((Y[:, j] - Y[:, j].mean()) ** 2).sum()), 1e-300)
          for j in range(3)]
    rms = np.sqrt(np.mean(E ** 2, axis=0))
    ratio = [float(G[j, j] / G0[j, j]) if G0[j, j] else float("nan") for j in range(3)]
    usable = bool(min(r2[0], r2[1]) >= MIN_R2)
    rate_mix = float(1.0 / np.median(np.diff(t_mix)))
    rate_mot = float(1.0 / np.median(np.diff(t_mot)))
    info = {"mixer_rate_hz": rate_mix, "motor_rate_hz": rate_mot, "checked_at": int(tm.size),
            "r2": r2, "residual_rms": rms.tolist(), "regressor_std": Y.std(axis=0).tolist(),
            "gain_over_nominal": ratio, "nominal_gain_diag": np.diag(G0).tolist(), "usable": usable,
            "rule": f"used when R^2 >= {MIN_R2} on roll and pitch at the motor sample times"}
    r = mix @ G.T + c
    return Reconstruction(np.asarray(t_mix, dtype=float), r, G, c, info)


__all__ = ["MIN_R2", "Reconstruction", "ardupilot_factors", "ardupilot_mixer_inputs", "nominal_gain", "reconstruct"]
