"""Physics-Informed Neural Network identifier (paper Section 3, eqs. 15-19; DESIGN.md §3).

A network of time represents the state trajectory; the loss is (eq. 17)::

    MSE = MSE_data + gamma * MSE_physics        (+ continuity between time windows)

with MSE_data over the N_t measured samples (eq. 18) and MSE_physics over the N_l residual points (eq. 19). The
unknown physical quantities are trained with the weights, positive by construction (log-parameterised).

Default configuration (:class:`PINNConfig`, what identifies the paper's mission; DESIGN.md §3):

- the record is split into windows of ``window`` seconds; each window has its own small tanh network of its own
  normalised time ``tau in [-1, 1]`` (all windows are batched: one ``torch.baddbmm`` per layer trains them at
  once); all windows share one set of physical quantities;
- the networks output all 12 states (scaled: ``s = offset_window + scale_channel * net(tau)``);
- the physics residual is first order and *integrated* over each sample interval: the commands are held over the
  interval (zero-order hold), so ``r_k = s(t_{k+1}) - RK4(s(t_k), u_k, theta, dt)`` is exact up to the RK4
  truncation (``QuadModel.rk4_step``, the one dynamics definition);
- continuity of the states between consecutive windows is a loss term of its own;
- the five identifiable groups (``quadflow.params.GROUP_NAMES``) are the trained physical quantities;
- training in stages: fit the data (Adam, weak physics, smoothed-derivative pseudo data for the unmeasured
  states), raise gamma geometrically (L-BFGS on the networks, each level followed by a few L-BFGS steps on the
  groups alone), then L-BFGS on everything at the final gamma, then a stiffening refit: L-BFGS on everything
  with the physics weight raised 10x and 100x (stage "refit").

Architecture defaults (windows of 0.25 s, 2 x 16 tanh per window, physics_weight 1e4, first-layer weights of
scale 2; the refit stage ``refit_levels=2``, ``refit_factor=100``, ``refit_theta=True``) were chosen on the paper
mission and on validation seeds, before the output-error refinement below existed; the ablations measured then are
not repeated here. The accuracy, calibration and cost of the current code are measured by
``benchmarks/bench_pinn.py`` and ``benchmarks/bench_log_path.py`` and collected in ``benchmarks/RESULTS.md``
(``python benchmarks/run_all.py``).

``PINNConfig.paper()`` is the paper's own configuration, kept as a baseline: one 4 x 80 tanh network of time over
the whole record, six outputs (x y z phi theta psi), second-order residuals (translational and rotational
accelerations, derivatives by exact forward-mode differentiation of the network) at random collocation points.

Data and noise (the user's path, DESIGN.md §8): the data are every state channel the flight observes
(:meth:`Flight.observed_channels`: a log gives all 12 from the autopilot's estimate; a channel without data is
missing and reconstructed from the dynamics; a NaN sample is left out of the data term), with the noise sigma of
``meta.noise`` (estimated from the data where unknown). The truth of a simulation is never read. In the network
stages each channel's residual is divided by ``max(sigma, sigma_floor * spread)`` (``sigma_floor`` = 1 % of the
channel's standard deviation over the record): a smooth or filtered channel (an autopilot's velocity estimate,
whose noise estimate collapses to ~1e-6) would otherwise dominate the loss, leave the physics unenforced and bias
the groups by 5-60 %. The physics residual is expressed as a rate error in network units: ``r_hat = r / (scale_c
* dt / h)`` (integrated), ``(ds/dt - f) * h / scale_c`` (pointwise) with ``h`` the time scale (half the window),
and multiplied by ``physics_weight`` (the internal normaliser that makes gamma = 1 an effectively hard
constraint).

Output-error refinement (stage "output_error", ``polish_iters`` > 0, default): the PINN's trajectory satisfies
the dynamics only to its residual, and at gamma = 1 its groups still sit several standard deviations from the
optimum of the exact-dynamics problem it approximates (``benchmarks/bench_pinn.py`` reports the networks' own
estimate beside the refined groups). The last stage therefore solves that problem
itself, from the PINN's trajectory and groups (:func:`output_error_refine`): the record is cut into segments of
``cov_segment`` (3 s) seconds, each segment's initial state is free and the segment is simulated with the
held-command RK4; Levenberg-Marquardt Gauss-Newton on the initial states and the groups, exact sensitivities
(the one sensitivity core, :func:`quadflow.sensitivity.step_jacobians`), initial states eliminated by the Schur
complement; after every step each channel's noise is re-estimated from its residuals (never below the flight's
own figure) together with an autocorrelation factor tau (integrated autocorrelation of the residuals), and the
channel weighted by ``1 / (sigma^2 tau)`` -- so a smooth channel counts exactly as much as the model achieves on
it. ``diagnostics["theta_pinn"]`` keeps the networks' own estimate; ``polish_iters=0`` reports it instead.

Uncertainty (``theta_cov``): the Gauss-Newton covariance of that problem at the solution with the re-estimated
per-channel noise and autocorrelation factors; each group's variance is raised to the block-score (sandwich)
estimate over ``cov_block`` (0.5 s) blocks where that is larger (correlated or misfitting residuals); plus the
propagated white rounding error of quantised commands (a log stores PWM in whole microseconds: the command moves
in steps of ~1/800, :func:`input_quantum`; on the paper mission it is the largest part of Jz/Jx's sigma, which the
noise-only covariance does not cover). Without refinement the step from the PINN's estimate
to the output-error optimum is added to the covariance as an error of its own.

Calibration: ``benchmarks/bench_pinn.py --calibration`` counts RMS error/sigma and the 95 % coverage over
distinct flights through the log path (paper vehicle, smooth velocities, random vehicles); the current figures are
in ``benchmarks/RESULTS.md``. Flown with identical commands for every noise seed (the exact paper scenario) the
seeds share one rounding error, and a coverage count over them sees that one draw; ``tests/test_pinn.py`` checks
the input term's prediction of the groups' rounding error against the exact commands.

Status: "converged" only when the network stages finished (no divergence, no failed L-BFGS run, no time limit),
the output-error Gauss-Newton step on the groups is below 1 % of their standard deviation, and the state jumps
between consecutive segments are consistent with their expected size (noise plus rounding-driven drift; RMS <=
``GAP_TOL``): a flight the model does not explain (unmodelled drag, motor lag, slow or misaligned logs) fails the
last check. Otherwise "not_converged" with the reasons in ``message``.

Modules (one job each)
----------------------
- :mod:`.config`: :class:`PINNConfig` and its sub-configs, one validator;
- :mod:`.data`: observed channels, noise, pseudo states, the initial guess;
- :mod:`.networks`: the batched per-window networks;
- :mod:`.residuals`: the tensors of one fit and the loss terms (physics through :mod:`quadflow.model`);
- :mod:`.training`: the stages and optimisers (:class:`~.training.Fitter`), the torch thread context manager;
- :mod:`.polish`: the output-error refinement and the covariance;
- :mod:`.diagnostics`: :class:`PINNDiagnostics`;
- :mod:`.fit`: :func:`fit`, the status checks;
- :mod:`.search`: the paper's random search.

Threads: ``PINNConfig.num_threads`` (default 1) is set for the duration of a fit only and the caller's setting is
restored (:func:`~.training.torch_threads`); None leaves torch's setting to the caller.
"""

from __future__ import annotations

from ...sensitivity import step_jacobians
from .config import (
    NetworkConfig,
    PhysicsConfig,
    PINNConfig,
    PolishConfig,
    RuntimeConfig,
    StagesConfig,
    UncertaintyConfig,
    WeightsConfig,
)
from .data import (
    euler_rates_to_body,
    fill_missing,
    free_groups,
    group_bounds,
    initial_theta,
    noise_from_data,
    observations,
    pseudo_states,
    spread,
)
from .diagnostics import HISTORY_COLUMNS, PINNDiagnostics
from .fit import METHOD, fit
from .polish import GAP_TOL, MISFIT_TOL, OutputErrorFit, input_quantum, output_error_covariance, output_error_refine
from .search import DEFAULT_SPACE, RandomSearchResult, random_search
from .training import torch_threads

one_step_jacobians = step_jacobians
"""Former name of the PINN's per-sample Jacobian chain: now :func:`quadflow.sensitivity.step_jacobians`
(``(model, S, U, theta, dt, substeps)`` -> ``(dPhi/ds, dPhi/dtheta)``), the one sensitivity core."""

__all__ = [
    "DEFAULT_SPACE", "euler_rates_to_body", "fill_missing", "fit", "free_groups", "GAP_TOL", "group_bounds",
    "HISTORY_COLUMNS", "initial_theta", "input_quantum", "METHOD", "MISFIT_TOL", "NetworkConfig", "noise_from_data",
    "observations", "one_step_jacobians", "output_error_covariance", "output_error_refine", "OutputErrorFit",
    "PhysicsConfig", "PINNConfig", "PINNDiagnostics", "PolishConfig", "pseudo_states", "random_search",
    "RandomSearchResult", "RuntimeConfig", "spread", "StagesConfig", "step_jacobians", "torch_threads",
    "UncertaintyConfig", "WeightsConfig",
]
