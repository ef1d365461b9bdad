"""Rotational dynamics from the fastest signals: equation error on the body angular acceleration (issue 10).

Numerical core only (no I/O, no plotting). Works on a :class:`~quadflow.flight.Flight`'s native-rate
``streams`` (``gyro`` FLU [rad/s], ``acc`` FLU specific force [m/s^2], ``motors`` commands u1..u4 at the motor
sample times; a log reader keeps them, :mod:`quadflow.sources.rawlog`) and falls back to the uniform grid
(``w1..w3`` observations, ``u1..u4``) when a stream is missing.

Model (per axis, body FLU, aerodynamic damping neglected)::

    T_i      = u_i^2 delayed by ``delay`` and through a first-order motor lag ``tau``: tau T_eff' = T(t - delay) - T_eff
    r        = A @ T_eff          (A = layout.mixer_matrix(): [sum T, roll, pitch, yaw] lever sums)
    w1'      = (d b / Jx) r_roll  + g1 w2 w3 + c1          (g1 = (Jy - Jz)/Jx, fitted as a nuisance)
    w2'      = (d b / Jy) r_pitch + g2 w1 w3 + c2          (g2 = (Jz - Jx)/Jy)
    w3'      = (k / Jz)   r_yaw   + g3 w1 w2 + c3          (g3 = (Jx - Jy)/Jz)
    acc_z    = (b / m)    r_sum                       (specific force along body z, drag neglected)

Estimation. The gyro is resampled (linearly) to a uniform grid at its own median rate; gyro and regressors go
through the *same* zero-phase band-pass (Butterworth, order 2, ``f_low``..``f_high``) before the gyro is
differentiated (central differences), so the filter cancels from the equation while offsets (the trim torques
c), drift and noise above the band are removed. ``f_high`` is chosen from the data: the highest frequency below
0.4 x the slower of the gyro and command rates up to which the magnitude-squared coherence between the roll and
pitch regressors and the angular accelerations stays at least :attr:`RotationConfig.coherence_min` (the report
says which band). The logged commands are reconstructed between samples by a cubic spline and lagged on a grid of
at least 200 Hz with the exact first-order-hold discretisation (:func:`.signals._effective`). Lag and delay: grid search
(as Eschmann et al. 2024) minimising the roll+pitch(+yaw) residual, each axis normalised by its own variance,
then refined continuously (Nelder-Mead on the profiled cost). Least squares per axis (gain and gyroscopic
coefficient) on the first ``1 - holdout`` of the flight. The standard deviations are the sandwich of the *joint*
problem (gains, gyroscopic coefficients, lag, delay; lag/delay columns of the Jacobian by central differences,
scores summed over the axes), so they include the lag/delay trade-off. Its meat is spectral (fixed regressors):
``sum_k g_ab(k) sum_t J_a(t)' J_b(t + k)`` with the residuals' auto- and cross-covariances ``g_ab`` from their
Welch spectra (segments of two periods of the band's low edge), so the sigma follows the residual's actual
spectrum in the band. The residual is mostly differentiated gyro noise, whose spectrum rises with frequency while
the regressors sit low: a white-noise (OLS) sigma is wrong for it, and Newey-West on the scores with a bandwidth
of a few tens of lags smears the scores' spectral dip at zero frequency and overstated k/Jz's sigma by 1.4x (200
noise draws on one flight, lag and delay fixed: spread 1.11 %, Newey-West 1.52 %, spectral 1.09 %). It assumes
residuals independent of the commands (noise, not feedback); b/m keeps Newey-West (its basis-point errors are
systematic, not noise, and the spectral sigma would not cover them). ``std_lag_delay_fixed`` keeps the per-axis
sigma at fixed lag/delay, ``hac_std_lag_delay_fixed`` the Newey-West one for comparison.

Controlled experiment (noise-free simulated log, lag and delay fixed at the truth; before these three steps the
gains came out 1.5-2.7 % low): neglecting the gyroscopic term -1.6 / -1.2 % (roll / pitch, 200 Hz); the
zero-order-hold form of the lag filter, ``y[k] = a y[k-1] + (1-a) x[k]`` (half a sample early), -1.0 / -1.3 % at
50 Hz; linear interpolation of 50 Hz commands (``sinc^2`` attenuation) +1.4 / +1.9 % once the lag is exact. With
all three fixed the noise-free errors are below 0.05 % at 50 Hz and 200 Hz, lag and delay exact.

Output-error refinement (:mod:`.output_error`, :attr:`RotationConfig.output_error`). From the equation-error
estimate, the same model integrated over consecutive 0.5 s windows of the training part (multiple shooting; each
window's start rate a nuisance, profiled out by demeaning model and gyro per window), gyro and model low-passed
zero-phase at the band's upper edge, fitted to the fit's gyro by :func:`scipy.optimize.least_squares` (gains,
gyroscopic coefficients, trims, lag, delay jointly). Sigma: sandwich with a window-cluster meat (neighbouring
windows' scores correlated with Bartlett weight 1/2). Both stages are reported (``diagnostics["output_error"]``:
``equation_error`` and ``estimate``, each with sigmas, lag, delay and its hold-out prediction score). Rule (no
truth read; said in the result's message): the output error replaces the equation error when it converged (least
squares succeeded, gains positive, sigmas finite), its hold-out prediction score (mean over the axes of model RMS /
null RMS at the shortest horizon, against the gate's target) is below 1, and at most the equation error's plus
:attr:`RotationConfig.oe_prediction_tol` (1 %: the score differs by ~1e-4 between the stages on simulated flights
whose gains differ by several per cent). Below-1 matters on real logs where neither stage predicts: there the
output error's optimum drifts toward the null model (gains shrunk toward zero), so the equation error stays. It
is not run after 2SLS (it is least squares and would bring the closed-loop bias back). bench_sim_rotation (20
flights x 2 motor rates, 50 Hz motors): worst error equation error 7.7 / 8.2 / 2.6 % (d·b/Jx, d·b/Jy, k/Jz),
output error 1.0 / 1.7 / 1.6 %; lag and delay worst 26 / 20 % vs 7.6 / 7.6 %; output error RMS z 0.90 / 1.02 / 1.09,
lag 1.05, delay 1.14, coverage 90-100 %; the rule chose it on all 40 fits (benchmarks/results/sim_rotation.md).

Validation. On the held-out last ``holdout`` of the flight the body rates are predicted over each horizon
(default 0.1 s and 0.3 s) from every start sample, initialised with the measured (raw, unfiltered) gyro at the
start and integrating the model on the recorded commands; the null model holds the rate. The ratio
RMS(null error) / RMS(model error) per axis is reported against two targets: the raw gyro, and the gyro
low-passed zero-phase at the band's upper edge (``prediction["smoothed"]``; start and end both smoothed), where
white gyro noise, which no model predicts, no longer caps the ratio. A torque group counts as identified only when
its axis ratio at the shortest horizon, against :attr:`RotationConfig.prediction_target` (default the smoothed
gyro), is at least :attr:`RotationConfig.min_prediction_gain` (else it is labelled unreliable, with the numbers).
The gyroscopic terms stay out of the prediction (the check is about the torque groups).

Closed loop. The controller feeds disturbance torques (wind, turbulence) back into the commands, so the
regressor correlates with the equation error and least squares is biased (low: the loop opposes the
disturbance). Per axis the fit also runs two-stage least squares (2SLS) with excluded instruments
(:attr:`RotationConfig.instruments`): the logged rate set-points of the axis (RATE.RDes/PDes/YDes,
vehicle_rates_setpoint; stream ``rate_sp``) at lags 0/40/80 ms, else the axis's torque regressor lagged
150/250/350 ms, or a named stream (``"stream:NAME"``, e.g. a logged injected excitation); the gyroscopic product is
an included instrument; all band-passed by the fit's filter. Lag and delay for 2SLS come from the same grid search
on the instrument-projected residual. Sigma: Newey-West sandwich ``(Xh'X)^-1 S (X'Xh)^-1`` at fixed lag/delay, plus
the lag/delay share of the OLS joint sandwich (approximation). Diagnostics (``diagnostics["iv"]``): first-stage
HAC-robust Wald F of the excluded instruments and their partial R^2; Durbin-Wu-Hausman t (control function: the
first-stage residual added to the OLS regression, HAC sigma).
Default (``estimator="ols"``): least squares, no instrument test (the DWH test also reacts to a slightly wrong
lag/delay model on clean simulated flights, and 2SLS on in-loop instruments did not remove the closed-loop bias).
Rule (``estimator="auto"``, on request): 2SLS replaces least squares when on roll or pitch the DWH |t| >= :attr:`dwh_t`
(1.96) with first-stage F >= :attr:`min_first_stage_F` (10); otherwise least squares stays (no feedback evidence).
Gate: a 2SLS group with F < 10 is unreliable (weak instruments, with F); a group whose axis shows feedback (DWH)
with loop-internal instruments (rate set-points, lagged commands) is unreliable too, because those are
themselves fed back when the disturbance has memory: simulated (tests/test_rotation_iv.py, 0.3-5 Hz turbulence
2 rad/s^2 RMS, 2 % multisine) least squares -15/-19 % (roll/pitch), 2SLS on rate set-points -15/-18 %, on lagged
commands -20/-21 %; DWH t -5.3/-3.9 flags it. Only an exogenous instrument (``"stream:NAME"``) lifts that gate;
the injected 2 % excitation gives -27 +- 13 % with F 4-7 (weak).

Modules (one job each)
----------------------
:mod:`.config` (settings and their validation), :mod:`.signals` (streams to a uniform grid, command
reconstruction, lag/delay filter, band choice and band-pass), :mod:`.regression` (HAC covariances, the joint
sandwich, the lag/delay search and refinement, instruments and 2SLS), :mod:`.prediction` (hold-out rate
prediction and the gates' notes), :mod:`.output_error` (the output-error refinement), :mod:`.fit` (:func:`estimate`,
the numerical core, and :func:`fit`, the result
with its gates), :mod:`.consistency` (hover check against the autopilot's figures, cross-flight consistency).
"""

from __future__ import annotations

from .config import AXES, AXIS_GROUP, RotationConfig
from .consistency import consistency, hover_check
from .fit import estimate, fit

__all__ = ["AXES", "AXIS_GROUP", "RotationConfig", "consistency", "estimate", "fit", "hover_check"]
