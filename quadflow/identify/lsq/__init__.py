"""Least-squares (equation-error) identification of the five groups: the classical, fast baseline.

Method (DESIGN.md §3, paper eq. 9)
----------------------------------
Given states and commands, :meth:`quadflow.model.QuadModel.f` is *affine* in the linear parameters

    beta = (b/m, Gx = d b/Jx, Gy = d b/Jy, Gz = k/Jz, c1 = (Jy-Jz)/Jx, c2 = (Jz-Jx)/Jy, c3 = (Jx-Jy)/Jz)

so the regressors are obtained by *evaluating the model itself* at unit parameter vectors (no second copy of
the equations): ``f(s, u, theta)`` with ``b/m = 1`` gives the thrust direction times ``U = sum u^2``, ``d b/Jx = 1``
gives the normalised roll torque, and so on; the coupling regressors ``w2 w3, w1 w3, w1 w2`` come from
``f`` with all torque groups zero and ``(c1, c2, c3)`` chosen through ``Jz/Jx`` and ``Jy/Jx``
(:func:`_regressors`). The equations decouple into four small problems: ``b/m`` from the three translational
equations, ``(Gx, c1)``, ``(Gy, c2)``, ``(Gz, c3)`` from the three rotational ones.

Derivatives of noisy data (the integrated, "modulating function" form)
---------------------------------------------------------------------
Instead of differentiating noisy positions twice, each equation ``y'' = phi(t) beta`` is multiplied by a smooth
kernel around every sample and integrated by parts. Discretely (:func:`_kernel`): with ``G_j = (1 - (j/J)^2)^4``
on ``2J + 1`` samples (half-width ``h = J dt``) and ``g`` its piecewise-linear interpolant, summation by parts
gives the *exact* identity::

    sum_j (Delta^2 G)_j y_{k+j} / dt  =  int g(tau) y''(t_k + tau) dtau  =  beta . int g(tau) phi(t_k + tau) dtau

The left side uses the *raw* measurements (no differentiation, no smoothing bias; constants and linear trends
cancel exactly); on the right the commands are held over each sample interval (zero-order hold), so the
interval weights ``int g = dt (G_i + G_{i+1}) / 2`` are exact for them, and the state-dependent factors (thrust
direction, rate products, drag velocity, the Euler-rate correction) are integrated against the linear ``g`` by
Simpson's rule on each interval, at its two ends and its midpoint from cubic Hermite interpolation of the smoothed
series (:func:`.equations._kernel_integral`, :func:`.equations._midpoints`). With true states this makes the
equations exact to < 1e-8; the midpoint rule it replaces was off by O(dt^2) -- b/m +2.2e-5, 30 sigma on exact data.
The rotational equations are handled the same way with
one integration by parts, ``int g w' = -int g' w``, where ``w = M(alpha)^-1 alpha'``: the dominant part
``alpha'`` again goes onto the kernel (``sum (Delta^2 G) alpha``, raw data) and only the small correction
``(M^-1 - I) alpha'`` uses smoothed derivatives.

Smoothing (only for the regressors: rotation matrix, Euler-rate correction, rate products, the initial state):
Savitzky-Golay (``scipy.signal.savgol_filter``, cubic) over a window chosen from the noise level and the
sample rate (:func:`choose_windows`). The kernel half-widths follow the same rule: the filtered noise of a
second derivative scales as ``sigma sqrt(dt) h^-5/2`` so ``h = c (sigma^2 dt)^(1/5)`` keeps it at a fixed
fraction of the signal; ``c`` was tuned on the paper mission (:class:`LSQConfig`) and clipped to
``[h_min, min(h_max, duration/6)]``. Noise sigma: ``meta.noise`` when given (a log reader's estimate, with how
it was obtained in ``meta.noise_method``), else estimated from the data (:func:`quadflow.numerics.noise_estimates`);
``diagnostics["noise_method"]`` says which, per channel. The kernel adds no smoothing bias (the identities are
exact); only the smoothed regressors do, and that bias is what limits the windows.

Covariance
----------
Overlapping kernels make neighbouring equations correlated, so the textbook ``s^2 (X'X)^-1`` would be far too
small. Each block's covariance (:func:`_block_cov`) has two parts, and each parameter gets the larger:

- *model part*: the exact sandwich for white measurement noise passed through the kernel,
  ``A^-1 (sum_a sigma_a^2 X_a' K K' X_a) A^-1`` (``K`` the kernel's convolution matrix, so the correlation between
  overlapping windows is accounted for exactly), inflated by the ratio of the observed residual variance to the
  variance the noise alone predicts when that ratio exceeds 1; for b/m the angle noise that reaches the thrust
  direction through the smoothing is propagated to first order as well (errors in variables, :func:`_eiv_thrust`);
  and for every block the rounding of the commands (a log holds whole PWM microseconds or ESC counts: ``sigma_u =
  |du/d raw| / sqrt(12)`` from the reader's ``meta.thrust_curve``, at least the grid step of the commands / sqrt(12))
  is propagated through the thrust and torque regressors (:func:`.equations.eiv_commands`), its expected residual
  variance being part of the prediction. On noise-free logs (``values="states"``) this, not the channels' float
  resolution, is what limits the torque groups (PWM rounding gives errors of ~0.05-0.2 %);
- *residual part*: the residuals' own autocovariance up to a bandwidth of ``hac_factor`` x (kernel length +
  smoothing window) gives the score covariance (Newey-West/Bartlett taper); its ratio ``R`` to what the same
  estimator gives for white noise alone is the excess variance the data show at the time scales the kernel
  integrates over -- correlated (filtered, interpolated) noise, errors in the smoothed regressors, model error.
  The white-noise variance times ``R`` is used where it is larger (the ratio, not the raw HAC, because with few
  independent kernel windows a raw HAC is biased low; the ratio shares that bias with its white-noise reference).

On the log path (``benchmarks/bench_lsq.py``, distinct flights per seed: 20 paper seeds and 20 random vehicles,
noisy and smooth velocity channels, four log formats, 80 flights) RMS z per group is 0.85-0.98 with 95 % coverage
98-99 % (0.73-1.17 and >= 90 % in each set of 20); with unmodelled linear drag the drag nuisance (below) keeps b/m
unbiased. On noise-free logs (``--states``: tlog / DataFlash / ULog written with ``values="states"``) RMS z went
from 4-32 to ~1 on tlog and DataFlash (``benchmarks/results/lsq.md``); ULog (float32 thrust, no rounding) keeps
a smoothing bias of the exact samples (b/m ~4e-7, db/Jy ~6e-6 relative) that no noise term covers.
Not covered: a 30 ms rotor lag biases b/m by ~0.05 % (~5 sigma) and leaves the torque groups' sigma
~3x conservative; quadratic drag 0.1 |v| v leaves b/m's sigma ~1.7x small.

The linear estimates are mapped to the five groups by a minimum-distance (weighted Gauss-Newton) fit of
``(b/m, Gx, Gy, Gz, c1(theta), c2(theta), c3(theta))`` with ``Jz/Jx`` in log space (kept positive),
whose inverse Fisher matrix is the group covariance (delta method).

What the flight has; drag
-------------------------
Only the angles are required. The translational equations use the positions (``sum c2 x = int g x''``), or, in
a log without positions, the velocities (``-sum c1 vbar = int g v'``, one integration by parts less); with
neither, b/m is not determined and the torque groups still are. Body rates are never needed (they come from the
attitude: ``w = M(alpha)^-1 alpha'``). A linear drag per unit mass ``c/m`` (``v' = ... - (c/m) v``) is estimated
as a nuisance parameter (``LSQConfig.drag``, default on): left out, 0.3 1/s of drag biases b/m by -0.3 %, ~5
sigma; on drag-free flights it costs ~10 % of b/m's sigma. It is reported in ``diagnostics["drag"]``, with a
warning when significant.

States
------
The result's ``states`` are the free-run simulation of the identified model from the first smoothed state with
the recorded commands. An open-loop quadrotor diverges within seconds on a long record; the diagnostics say
when (``free_run_divergence_s``) -- the smoothed states (``diagnostics["smoothed_states"]``) are the better
starting point for other identifiers.

Modules (one job each)
----------------------
:mod:`.config` (settings, window rule), :mod:`.equations` (kernels, regressors from the model),
:mod:`.covariance` (solving a block, its covariance), :mod:`.groups` (linear estimates to the five groups),
:mod:`.estimate` (:func:`fit`). The model is integrated and differentiated only through
:mod:`quadflow.sensitivity`.
"""

from __future__ import annotations

from ...numerics import estimate_noise, smooth_states
from .config import COVARIANCE_METHOD, LINEAR_NAMES, LSQConfig, choose_windows
from .estimate import fit

__all__ = ["COVARIANCE_METHOD", "LINEAR_NAMES", "LSQConfig", "choose_windows", "estimate_noise", "fit",
           "smooth_states"]
