"""Motor commands from the mixer inputs: ArduPilot's motor matrix and PX4's control allocation, checked against the
logged motor outputs (issue 10).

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

PX4 (:func:`reconstruct_px4`): the control allocator's inputs, the normalised torque set-point and the thrust
set-point (``vehicle_torque_setpoint`` / ``vehicle_thrust_setpoint``, ~50 Hz; ``actuator_controls_0`` before 1.13),
give the motor thrust fractions through the allocation matrix built from CA_ROTOR*
(:func:`quadflow.autopilots.px4.px4_allocation`): ``T = mix @ (roll, pitch, yaw, thrust)``. ``actuator_motors`` is
that thrust (the input of the THR_MDL_FAC thrust model; from ``actuator_outputs`` the reader inverts the model), so
``T`` compares with quadflow's ``u**2`` directly. When a motor saturates PX4 desaturates (reduces thrust, then
roll/pitch, then yaw; airmode may raise thrust) and the linear map no longer holds: motor samples where the
nominal allocation leaves [0, 1] at either neighbouring set-point sample, or a logged motor sits at 0 or 1, are
left out of the calibration and of R^2 (their count is reported). The gain is calibrated as for ArduPilot (torque
regressors against the set-points, and the thrust sum against the thrust set-point) and reported over the nominal
one.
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
    tsum: np.ndarray | None = None  # (m,) sum of thrust fractions at t (PX4: from the thrust set-point), if known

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


SAT_EPS = 1e-3
"""A logged motor thrust fraction within this of 0 or 1 counts as saturated (:func:`reconstruct_px4`)."""


def px4_nominal_gain(layout: RotorLayout, mix: np.ndarray) -> np.ndarray:
    """``G0`` (3, 3): torque regressors (roll, pitch, yaw lever sums, FLU) per unit FLU torque set-point through
    PX4's allocation ``mix`` (4, 4: motors x (roll, pitch, yaw FRD, upward thrust))."""
    A = layout.mixer_matrix()
    return A[1:4] @ (np.asarray(mix, dtype=float)[:, :3] * np.array([1.0, -1.0, -1.0]))


def _r2(Y: np.ndarray, E: np.ndarray) -> list[float]:
    return [1.0 - float(E[:, j] @ E[:, j]) / max(float(((Y[:, j] - Y[:, j].mean()) ** 2).sum()), 1e-300)
            for j in range(Y.shape[1])]


def reconstruct_px4(t_sp: np.ndarray, sp: np.ndarray, t_mot: np.ndarray, T_mot: np.ndarray, layout: RotorLayout,
                    mix: np.ndarray) -> Reconstruction:
    """Calibrate PX4's allocator inputs (``t_sp``, ``sp`` (m, 4): FLU torque set-point (roll, -pitch, -yaw as the
    Flight's ``mixer`` stream holds it) and upward thrust) on the motor thrust fractions (``t_mot``, ``T_mot``
    (k, 4), actuator order) through the allocation ``mix`` (4, 4; module docstring); the torque regressors and the
    thrust sum at the set-point rate."""
    sp = np.asarray(sp, dtype=float)
    mix = np.asarray(mix, dtype=float)
    if sp.ndim != 2 or sp.shape[1] < 4 or mix.shape != (4, 4) or T_mot.shape[1] != 4:
        raise ValueError(f"PX4 reconstruction needs set-points (m, 4), a (4, 4) allocation and four motors, got "
                         f"{sp.shape}, {mix.shape}, {T_mot.shape}")
    A = layout.mixer_matrix()
    frd = sp[:, :4] * np.array([1.0, -1.0, -1.0, 1.0])
    That = frd @ mix.T                                    # nominal motor thrusts at the set-point times
    sat_sp = np.any((That < 0.0) | (That > 1.0), axis=1)
    inside = (t_mot >= t_sp[0]) & (t_mot <= t_sp[-1])
    tm, Tm = t_mot[inside], T_mot[inside]
    # a motor sample is saturated when a bracketing set-point sample is (linear interpolation > 0) or it sits at 0/1
    sat = (np.interp(tm, t_sp, sat_sp.astype(float)) > 0.0) | np.any((Tm <= SAT_EPS) | (Tm >= 1.0 - SAT_EPS), axis=1)
    keep = ~sat
    if int(keep.sum()) < 20:
        raise ValueError(f"only {int(keep.sum())} unsaturated motor samples ({tm.size} overlap the set-points): "
                         "cannot calibrate the allocation")
    tk, Tk = tm[keep], Tm[keep]
    Xs = np.column_stack([np.interp(tk, t_sp, sp[:, j]) for j in range(4)])
    Th = np.column_stack([np.interp(tk, t_sp, That[:, j]) for j in range(4)])
    X = np.column_stack([Xs[:, :3], np.ones(tk.size)])
    Y = Tk @ A[1:4].T
    coef, *_ = np.linalg.lstsq(X, Y, rcond=None)
    E = Y - X @ coef
    G, c = coef[:3].T, coef[3]
    Xt = np.column_stack([Xs[:, 3], np.ones(tk.size)])
    ysum = Tk.sum(axis=1)
    ct, *_ = np.linalg.lstsq(Xt, ysum, rcond=None)
    esum = ysum - Xt @ ct
    G0 = px4_nominal_gain(layout, mix)
    r2 = _r2(Y, E)
    r2_sum = _r2(ysum[:, None], esum[:, None])[0]
    En = Y - Th @ A[1:4].T                                # the nominal allocation, uncalibrated
    ratio = [float(G[j, j] / G0[j, j]) if G0[j, j] else float("nan") for j in range(3)]
    thrust_nominal = float(mix[:, 3].sum())
    usable = bool(min(r2[0], r2[1]) >= MIN_R2)
    info = {"autopilot": "PX4", "mixer_rate_hz": float(1.0 / np.median(np.diff(t_sp))),
            "motor_rate_hz": float(1.0 / np.median(np.diff(t_mot))), "checked_at": int(tk.size),
            "saturated_excluded": int(sat.sum()), "set_point_saturated_fraction": float(sat_sp.mean()),
            "r2": r2, "residual_rms": np.sqrt(np.mean(E ** 2, axis=0)).tolist(),
            "regressor_std": Y.std(axis=0).tolist(), "gain_over_nominal": ratio,
            "nominal_gain_diag": np.diag(G0).tolist(),
            "nominal_r2": _r2(Y, En), "nominal_motor_rms": np.sqrt(np.mean((Tk - Th) ** 2, axis=0)).tolist(),
            "thrust_sum_r2": r2_sum, "thrust_sum_residual_rms": float(np.sqrt(np.mean(esum ** 2))),
            "thrust_gain_over_nominal": float(ct[0] / thrust_nominal) if thrust_nominal else float("nan"),
            "usable": usable,
            "rule": f"used when R^2 >= {MIN_R2} on roll and pitch at the unsaturated motor sample times"}
    r = sp[:, :3] @ G.T + c
    # the thrust sum at the set-point rate only where the thrust set-point reproduces it
    info["thrust_sum_used"] = bool(r2_sum >= MIN_R2)
    tsum = sp[:, 3] * ct[0] + ct[1] if info["thrust_sum_used"] else None
    return Reconstruction(np.asarray(t_sp, dtype=float), r, G, c, info, tsum)


__all__ = ["MIN_R2", "SAT_EPS", "Reconstruction", "ardupilot_factors", "ardupilot_mixer_inputs", "nominal_gain",
           "px4_nominal_gain", "reconstruct", "reconstruct_px4"]
