"""Extended Kalman filter identification (paper Section 3.1, eqs. 10-14; DESIGN.md §3, §8).

The filter runs on an *augmented* state ``x = [s, z]`` (shape (12 + p,)): the 12 model states ``s``
(:data:`quadflow.model.STATE_NAMES`, world z-up / body FLU, SI units) and ``p`` unknown parameters, constant over
the record, estimated as logarithms ``z = log(param)`` so that they stay positive by construction.

What is estimated (anchors only from ``known=``)
-------------------------------------------------
- **Anchored** (the paper's case): when ``known`` determines every physical parameter (m and d known,
  :func:`quadflow.identify.base.determined`), ``z`` holds the logs of the unknown physical parameters (with m, d
  known: Jx, Jy, Jz, b, k, a 17-state filter). The groups follow exactly: ``log(theta) = L_u z + L_k log(known)``
  with the constant exponent matrix of :data:`quadflow.params.GROUP_NAMES` (``theta = b/m, d b/Jx, ...``).
- **No anchors** (``known`` None or ``{}``): ``z`` holds the logs of the five identifiable groups; physical
  parameters are reported only where anchors determine them (``make_result`` applies the identifiability rules).

Nothing is ever taken from ``flight.meta.true_params`` (the truth of a simulation, for scoring only) nor from
``flight.meta.known_params``: a user's anchors are the ``known`` argument (``--known m=..,d=..``).

Transition and Jacobians
------------------------
``s_{k+1} = F(s_k, u_k, theta(z_k))`` with the command ``u_k`` held over ``[t_k, t_k + dt)``. ``F`` is one classical
RK4 step of :meth:`quadflow.model.QuadModel.f` (default) or the paper's first-order (explicit Euler) step
(``EKFConfig(discretization="euler")``; biased at 100 Hz), both from :mod:`quadflow.sensitivity`. The transition
Jacobian ``Phi = dF/dx`` (n, n) is
*exact*: the analytic ``A = df/ds`` and ``G = df/dtheta`` of :meth:`QuadModel.jacobians` chained through the four
RK4 stages - no finite differences anywhere in the loop.

Noise model
-----------
Measurement model: the observed channels are states (``h(x) = H x``, ``H`` a selection), by default every state
a log provides (``x y z vx vy vz phi theta psi w1 w2 w3``), or ``x y z phi theta psi`` plus the gyro for an
in-memory simulation. Yaw and roll innovations are wrapped to [-pi, pi).

- ``R`` (diagonal): the flight's noise levels (``meta.noise``). For a log (levels estimated by the reader) they
  are first raised to floors (``r_floor_*``), then refined by *covariance matching* on the filter's own
  innovations (``R_c <- R_c + mean(nu_c^2 - S_cc)``, kept within ``[r_min_*, 10 x start]``), so that a channel the
  reader saw as noisier or smoother than it is (an autopilot's smooth velocity) is weighted as it behaves.
- ``Q`` (per step) has two parts. (1) The *command resolution*: a logged command is quantised (PWM in whole
  microseconds: 1/800 of the range with ArduPilot's defaults), and the quantisation error acts through the
  model's input Jacobian: ``Q_u = dt^2 B D C_u D B'``, ``B = df/d(u^2)`` (exact: the model is affine in
  ``u_i^2``), ``D = diag(2 u)``, ``C_u`` the errors' covariance: variance the local step of the recorded levels
  squared over 12, and correlation 1 between commands recorded at the same level (rotors commanded alike round
  alike; :func:`command_covariance`). Its correlation across states (one rotor's error moves thrust and three
  torques) matters for calibrated sigma on b, Jz and k.
  (2) Diagonal densities per block (positions, velocities, angles, rates) for everything else the model misses.
  Both are chosen by *penalised maximum likelihood*: a few cyclic one-dimensional searches over the decade
  factors of the four densities and of ``sigma_u`` (within ``q_bounds`` / ``input_bounds``), starting from the
  least noise and charging ``adapt_penalty`` nats per decade above it, each point one filter run on the first
  ``adapt_max_steps`` samples (:func:`adapt_noise`).
  A fixed Q (the base densities, ``process_noise="fixed"``) is still available.

Parameters carry no random walk by default (``q_param = 0``): the final covariance of ``z`` is the filter's
information about constant parameters. It is reported as the parameter covariance, multiplied by
``max(1, mean NIS / m)``; for a log also by the AR(1) factor of coloured (normalised) innovations
(``whiteness_correction``) and widened by a disagreement with least squares when the innovations show model error.

States: the Rauch-Tung-Striebel smoother runs after the filter by default (``smoother=True``); the reported
states are the smoothed ones.

Verdict
-------
``converged`` only when: the mean NIS lies in the chi-square region of ``m (N - 1)`` degrees of freedom widened by
``nis_tol`` (the noise levels are estimated; the region narrows as ``sqrt(2 / (m N))``); every channel's mean
normalised innovation square and lag-1 autocorrelation are consistent (tolerances ``3 sqrt(2/N) + nis_channel_tol``
and ``3 / sqrt(N) + white_tol``); no process-noise factor sits at its upper bound; each estimated parameter's
relative std is below ``conv_max_rel_std``, shrank below ``conv_shrink`` of its prior and did not drift over the
last ``conv_tail`` of the record; and the estimates lie within their bounds. The message names every failed check.

A channel *more precise than the filter allows* (R matched down to its floor ``r_min_*`` and its normalised
innovation square still well below 1: an autopilot's smooth velocity estimate, noise-free in a simulation, float32
resolution ~3e-8 m/s) is used with that floor as an upper bound on its noise: conservative for the parameters. Its
innovations are not tested, and the mean-NIS test and the AR(1) factor then use the other channels only (sum of
their normalised innovation squares): the floored channels' squares (~0.5 on horizontal velocities; ~0.01 in
hover, where the prediction is exact to the floor) would otherwise pull the joint mean NIS below its band on every
such flight although every tested channel is consistent.

Real logs (model error: drag, motor lag, thrust curve, wind, the autopilot's own filtering): the same machinery
raises Q and the whiteness check fails (lag-1 autocorrelation 0.4-1.0): such a fit is ``not_converged`` with that
reason, its variances carry the AR(1) factor and the least-squares disagreement, and the hover thrust is compared
with the autopilot's references (``diagnostics["hover_check"]``).

Backends and compilation
------------------------
The filter loop runs in one compiled function when numba is installed (``backend="auto"`` or ``"numba"``);
otherwise (or with ``backend="numpy"``) a numpy loop runs the same algorithm (tests hold them equal to 1e-9). Neither
has dynamics of its own: both step the model with the one sensitivity core, :mod:`quadflow.sensitivity`
(:func:`~quadflow.sensitivity.augmented_transition_into` compiled, :func:`~quadflow.sensitivity.transition` in
numpy), which compiles :func:`quadflow.model.deriv_into` and :func:`quadflow.model.jacobians_into`.

The compiled entry points use numba's on-disk cache (``cache=True``), compiled once per installation, where numba
puts it: ``NUMBA_CACHE_DIR`` if the caller set it (:func:`quadflow.sensitivity.user_cache_dir` suggests a folder),
else this package's ``__pycache__``, else numba's own user-wide folder. Importing or calling this package sets no
environment variable. numba keys a cached function on its own source file only, so each entry point is a closure
over a fingerprint of the model.py and sensitivity.py code it compiles in (:data:`.kernel.KERNEL_KEY`): numba's
cache index includes the closure's values, and an edited model recompiles.

Modules
-------
:mod:`.config` (settings, grouped), :mod:`.problem` (from a flight to the filter's inputs), :mod:`.tuning`
(noise levels from the data), :mod:`.kernel` (the compiled loop and smoother), :mod:`.filter` (running the
loop, the numpy loop, the smoother), :mod:`.checks` (the tests behind the verdict), :mod:`.diagnostics` (the typed
diagnostics), :mod:`.fit` (the entry point), :mod:`.reference` (filterpy's EKF on the same problem).
"""

from __future__ import annotations

from ...sensitivity import HAVE_NUMBA, user_cache_dir
from .checks import cross_check_lsq, innovation_stats, nis_test
from .config import (
    Q_BLOCKS,
    AdaptationConfig,
    ConvergenceConfig,
    EKFConfig,
    InitialisationConfig,
    LogChecksConfig,
    MeasurementNoiseConfig,
    ProcessNoiseConfig,
)
from .diagnostics import EKFDiagnostics
from .filter import FilterOutput, input_matrix, rts_smoother, run_filter, smooth_states, transition_numpy
from .fit import FAILURE_REASONS, fit
from .kernel import KERNEL_KEY, KERNEL_KEY_INT, k_filter, k_rts, k_transition, warm_up
from .problem import AugmentedSpec, EKFProblem, build_problem
from .reference import run_filterpy_reference
from .tuning import adapt_noise, command_covariance, command_resolution

__all__ = ["FAILURE_REASONS", "HAVE_NUMBA", "KERNEL_KEY", "KERNEL_KEY_INT", "Q_BLOCKS", "AdaptationConfig",
           "AugmentedSpec", "ConvergenceConfig", "EKFConfig", "EKFDiagnostics", "EKFProblem", "FilterOutput",
           "InitialisationConfig", "LogChecksConfig", "MeasurementNoiseConfig", "ProcessNoiseConfig", "adapt_noise",
           "build_problem", "command_covariance", "command_resolution", "cross_check_lsq", "fit", "innovation_stats",
           "input_matrix", "k_filter", "k_rts", "k_transition", "nis_test", "rts_smoother", "run_filter",
           "run_filterpy_reference", "smooth_states", "transition_numpy", "user_cache_dir", "warm_up"]
