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
scale 2) were chosen on the paper mission (in-process flights, six outputs): windows of 1 s miss d*b/Jy by ~40 %,
windows of 0.5 s by 2-16 % (the larger figure with Xavier-scaled first layers, whose features are nearly linear in
tau); with 0.25 s windows the first-layer scale matters little. Without continuity terms the groups miss by up to
33 %, without scaling by ~100 %. The refit stage (``refit_levels=2``, ``refit_factor=100``, ``refit_theta=True``)
was chosen on validation seeds 50-54: at the final gamma alone the reconstruction still follows part of the noise
(state MAE over the targets 4 mm / 1 mrad); the refit brings it to ~2.3 mm / 0.6 mrad. With the output-error
refinement deciding the groups, the network budgets were cut (``lbfgs_iters`` 1500 -> 500, ``refit_iters`` 300 ->
150: ~40 s -> ~30 s of CPU on the 15 s log flight): on the log path (seed 0, noisy and smooth velocities) the
refined groups are unchanged to the digits printed and the reconstruction stays at 2.4-2.9 mm / 0.43-0.48 mrad.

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
optimum of the exact-dynamics problem it approximates (on the log path, paper mission, noisy velocities: d*b/Jy
-1.2 % at 9 sigma; smooth velocities: 3-6 % on every torque group). The last stage therefore solves that problem
itself, from the PINN's trajectory and groups (:func:`output_error_refine`): the record is cut into segments of
``cov_segment`` (3 s) seconds, each segment's initial state is free and the segment is simulated with the
held-command RK4; Levenberg-Marquardt Gauss-Newton on the initial states and the groups, exact sensitivities
(complex-step derivatives of the RK4 step, :func:`step_jacobians`), initial states eliminated by the Schur
complement; after every step each channel's noise is re-estimated from its residuals (never below the flight's
own figure) together with an autocorrelation factor tau (integrated autocorrelation of the residuals), and the
channel weighted by ``1 / (sigma^2 tau)`` -- so a smooth channel counts exactly as much as the model achieves on
it. ``diagnostics["theta_pinn"]`` keeps the networks' own estimate; ``polish_iters=0`` reports it instead.

Uncertainty (``theta_cov``): the Gauss-Newton covariance of that problem at the solution with the re-estimated
per-channel noise and autocorrelation factors; each group's variance is raised to the block-score (sandwich)
estimate over ``cov_block`` (0.5 s) blocks where that is larger (correlated or misfitting residuals); plus the
propagated white rounding error of quantised commands (a log stores PWM in whole microseconds: the command moves
in steps of ~1/800, :func:`input_quantum`; on the paper mission it is the largest part of Jz/Jx's sigma, 0.24 %
of 0.29 %, which the noise-only covariance does not cover). Without refinement the step from the PINN's estimate
to the output-error optimum is added to the covariance as an error of its own.

Calibration (``benchmarks/bench_pinn.py``, section "calibration": distinct flights through the log path, 30 paper
/ 15-20 smooth-velocity / 15-20 random-vehicle flights): RMS error/sigma 0.55-1.2 and 95 % coverage >= 90 % on
every group and on Jx, Jy, Jz, b, k with m, d given. Flown with identical commands for every noise seed (the exact
paper scenario) the seeds share one rounding error (Jz/Jx -1.25 input sigma on every seed), and a coverage count
over them sees that one draw (Jz, k 70 %); the rounding error of the groups against the exact commands is
predicted by the input term to within RMS 0.9-1.4 (``tests/test_pinn.py``: 1.1 on a 3 s flight).

Status: "converged" only when the network stages finished (no divergence, no failed L-BFGS run, no time limit),
the output-error Gauss-Newton step on the groups is below 1 % of their standard deviation, and the state jumps
between consecutive segments are consistent with their expected size (noise plus rounding-driven drift; RMS <=
``GAP_TOL``): a flight the model does not explain (unmodelled drag, motor lag, slow or misaligned logs) fails the
last check. Otherwise "not_converged" with the reasons in ``message``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np
import torch

from ..errors import ConfigError, IdentificationError
from ..flight import Flight
from ..model import STATE_NAMES, QuadModel
from ..params import GROUP_NAMES, PARAM_NAMES, TABLE1, check_names, groups_from_params
from .base import IdentificationResult, Prior, check_flight, make_result, model_for, theta_from_prior

METHOD = "pinn"

_RESIDUALS = ("integrated", "pointwise", "second_order")
_PARAMETERISATIONS = ("groups", "physical")
_INITS = ("lsq", "nominal")
_DEVICES = ("auto", "cpu", "cuda")
_DTYPES = ("float64", "float32")
_POS = (0, 1, 2)
_ANG = (6, 7, 8)
_OUT6 = (0, 1, 2, 6, 7, 8)


@dataclass(frozen=True)
class PINNConfig:
    """Settings of the PINN identifier (frozen; unknown names are errors).

    Architecture
        ``window`` [s] length of one time window (None: one network over the whole record); ``hidden`` neurons
        per hidden layer; ``layers`` hidden layers (tanh); ``residual``: "integrated" (first order over each
        sample interval, 12 outputs; default), "pointwise" (first order at collocation points, 12 outputs) or
        "second_order" (the paper's: 6 outputs, accelerations at collocation points); ``n_collocation``
        collocation points in all for the pointwise residuals (None: one per data sample); ``continuity``
        weight of the continuity terms between windows (0 switches them off); ``scale``: scale time and outputs
        to O(1) (False: time in seconds and states in SI units straight out of the network); ``output_scale``:
        the scale of each state is its spread over the whole record ("record", default) or the median of its
        spread within the windows ("window"; both floored by 3 sigma of a measured channel); it also normalises
        the physics residual of that state.
    Loss
        ``gamma`` in [0, 1] (eq. 17); ``physics_weight`` internal normaliser of the physics term (> 0);
        ``holdout`` fraction of the data samples left out of the data term and scored afterwards (random
        search uses it to rank configurations).
    Physical quantities
        ``parameterisation``: "groups" (train the five identifiable groups, default) or "physical" (train the
        logs of the unknown physical parameters, the known ones fixed; the groups are derived);
        ``init``: where the initial guess comes from when ``initial`` is not given: "lsq" (the least-squares
        baseline, falling back to "nominal" if it is unavailable or fails) or "nominal" (b/m from the mean
        thrust, the torque groups of the paper's Table 1).
    Training
        ``pretrain_iters`` (stage "fit", Adam: data, smoothed-derivative pseudo data for the unmeasured states,
        physics at ``gamma * ramp_start``; groups frozen). Stage "ramp": gamma raised geometrically from
        ``gamma * ramp_start`` to ``gamma`` in ``ramp_levels`` L-BFGS runs of ``ramp_iters`` iterations on the
        networks (``ramp_optimizer="lbfgs"``), each followed by ``theta_iters`` L-BFGS iterations on the groups
        alone (an equation-error step on the current trajectory, which corrects a poor initial guess), or one
        Adam run of ``ramp_iters`` iterations (``ramp_optimizer="adam"``, groups frozen). ``adam_iters``
        (stage "adam": Adam at full gamma, everything trained), ``lbfgs_iters`` (stage "lbfgs": L-BFGS with
        strong-Wolfe line search on everything at gamma), ``refit_iters`` (stage "refit", after "lbfgs":
        ``refit_levels`` L-BFGS runs of ``refit_iters`` iterations with the physics and continuity weight raised
        geometrically to ``refit_factor`` x; 0 skips it), ``refit_theta`` (the refit trains the groups as well as
        the networks; False holds the groups); ``lr`` (network weights) and ``lr_params`` (logs of the physical
        quantities) for Adam; ``first_scale``: standard deviation of the first-layer weights and
        half-range of its biases (the input is tau in [-1, 1]); ``seed`` for the weight initialisation,
        collocation points and hold-out draw (a local torch.Generator; no global state); ``time_limit_s``:
        stop training when exceeded (checked in Adam and between L-BFGS runs; the result is then
        "not_converged").
    Runtime
        ``device``: "auto" (CUDA when present, else CPU), "cpu" or "cuda"; ``dtype``; ``num_threads``: torch
        CPU threads during the fit (default 1: the batched networks are small and intra-op threads only add
        contention; restored afterwards; None leaves torch's setting alone); ``small_angle``: the model's M = I
        option; ``rk4_substeps`` per sample interval.
    Noise, refinement, uncertainty
        ``sigma_floor``: fraction of each channel's spread below which its stated noise is floored in the
        network stages (0 disables); ``polish_iters``: Levenberg-Marquardt iterations of the output-error
        refinement (0: the networks' own estimate is reported, its distance to the output-error optimum added to
        its covariance); ``cov_segment`` [s]: segment length of the refinement and the covariance (None: the
        whole record, one segment); ``covariance``: compute ``theta_cov``; ``cov_block`` [s]: block length of
        the block-score (sandwich) check; ``input_quantum``: the commands' quantisation step (None: detected
        from the commands; 0: none).
    """

    window: float | None = 0.25
    hidden: int = 16
    layers: int = 2
    first_scale: float = 2.0
    residual: str = "integrated"
    n_collocation: int | None = None
    continuity: float = 1.0
    scale: bool = True
    output_scale: str = "record"
    gamma: float = 1.0
    physics_weight: float = 1.0e4
    holdout: float = 0.0
    parameterisation: str = "groups"
    init: str = "lsq"
    pretrain_iters: int = 300
    ramp_optimizer: str = "lbfgs"
    ramp_levels: int = 4
    ramp_iters: int = 150
    theta_iters: int = 20
    ramp_start: float = 1.0e-4
    adam_iters: int = 0
    lbfgs_iters: int = 500
    refit_iters: int = 150
    refit_levels: int = 2
    refit_factor: float = 100.0
    refit_theta: bool = True
    lr: float = 3.0e-3
    lr_params: float = 3.0e-3
    seed: int = 0
    time_limit_s: float | None = None
    device: str = "auto"
    dtype: str = "float64"
    num_threads: int | None = 1
    small_angle: bool = False
    rk4_substeps: int = 1
    covariance: bool = True
    cov_segment: float | None = 3.0
    sigma_floor: float = 0.01
    polish_iters: int = 12
    cov_block: float = 0.5
    input_quantum: float | None = None

    def __post_init__(self) -> None:
        def bad(name: str, what: str) -> ConfigError:
            return ConfigError(f"PINNConfig.{name}={getattr(self, name)!r}: {what}")

        def num(name: str) -> float:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise bad(name, "must be a finite number")
            return float(v)

        def integer(name: str, lo: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise bad(name, f"must be an integer >= {lo}")

        if not 0.0 <= num("gamma") <= 1.0:
            raise bad("gamma", "must lie in [0, 1] (eq. 17); scale the physics term with physics_weight instead")
        if self.window is not None and num("window") <= 0:
            raise bad("window", "must be > 0 seconds, or None for one network over the record")
        if self.cov_segment is not None and num("cov_segment") <= 0:
            raise bad("cov_segment", "must be > 0 seconds or None (the whole record)")
        if num("refit_factor") < 1:
            raise bad("refit_factor", "must be >= 1 (the refit stiffens the physics, never relaxes it)")
        for n in ("physics_weight", "lr", "lr_params", "first_scale"):
            if num(n) <= 0:
                raise bad(n, "must be > 0")
        if num("continuity") < 0:
            raise bad("continuity", "must be >= 0")
        if not 0.0 < num("ramp_start") <= 1.0:
            raise bad("ramp_start", "must lie in (0, 1]")
        if not 0.0 <= num("holdout") < 0.5:
            raise bad("holdout", "must lie in [0, 0.5)")
        if not 0.0 <= num("sigma_floor") < 1.0:
            raise bad("sigma_floor", "must lie in [0, 1) (a fraction of each channel's spread)")
        if num("cov_block") <= 0:
            raise bad("cov_block", "must be > 0 seconds")
        if self.input_quantum is not None and num("input_quantum") < 0:
            raise bad("input_quantum", "must be >= 0 or None (detected from the commands)")
        for n, lo in (("hidden", 1), ("layers", 1), ("ramp_levels", 1), ("theta_iters", 0), ("pretrain_iters", 0),
                      ("ramp_iters", 0), ("adam_iters", 0), ("polish_iters", 0),
                      ("lbfgs_iters", 0), ("refit_iters", 0), ("refit_levels", 1), ("seed", 0), ("rk4_substeps", 1)):
            integer(n, lo)
        if self.n_collocation is not None:
            integer("n_collocation", 1)
        if self.num_threads is not None:
            integer("num_threads", 1)
        if self.time_limit_s is not None and num("time_limit_s") <= 0:
            raise bad("time_limit_s", "must be > 0 or None")
        for n, allowed in (("residual", _RESIDUALS), ("ramp_optimizer", ("lbfgs", "adam")),
                           ("parameterisation", _PARAMETERISATIONS), ("init", _INITS),
                           ("output_scale", ("record", "window")),
                           ("device", _DEVICES), ("dtype", _DTYPES)):
            if getattr(self, n) not in allowed:
                raise bad(n, f"must be one of {list(allowed)}")
        for n in ("scale", "small_angle", "covariance", "refit_theta"):
            if not isinstance(getattr(self, n), bool):
                raise bad(n, "must be True or False")

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any]) -> PINNConfig:
        """Build from a mapping; a misspelt key is a ConfigError naming the valid ones."""
        check_names(d.keys(), [f.name for f in fields(cls)], what="PINNConfig field")
        return cls(**dict(d))

    def with_(self, **changes: Any) -> PINNConfig:
        """A validated copy with fields changed (unknown names are a ConfigError)."""
        check_names(changes.keys(), [f.name for f in fields(self)], what="PINNConfig field")
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def paper(cls, **changes: Any) -> PINNConfig:
        """The paper's configuration (Section 4.2): one network of 4 hidden layers x 80 tanh neurons over the
        whole record, six outputs x y z phi theta psi, second-order residuals at random collocation points,
        all physical parameters trained (log-parameterised), no windows hence no continuity terms, no stiffening
        refit (ours, not the paper's).

        Time and outputs are still scaled to O(1) (the paper does not say; without scaling it does worse)."""
        base = cls(window=None, hidden=80, layers=4, residual="second_order", continuity=0.0,
                   parameterisation="physical", physics_weight=1.0, ramp_start=1.0e-3, pretrain_iters=1000,
                   ramp_optimizer="adam", ramp_iters=2000, adam_iters=1000, lbfgs_iters=500, lr=1.0e-3,
                   lr_params=3.0e-3, refit_iters=0)
        return base.with_(**changes)

    @classmethod
    def fast(cls, **changes: Any) -> PINNConfig:
        """Small budgets for tests and quick looks (a few seconds on a 3 s flight; the output-error refinement
        then decides the groups, the reconstruction is rougher than the default's)."""
        base = cls(pretrain_iters=100, ramp_levels=2, ramp_iters=30, lbfgs_iters=200, refit_iters=60)
        return base.with_(**changes)


# ---------------------------------------------------------------------------------------------------- helpers
def _resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("PINNConfig.device='cuda' but torch sees no CUDA device; use 'auto' or 'cpu'")
    return torch.device(name)


def _measured_channels(flight: Flight) -> tuple[str, ...]:
    """The state channels the flight observes (:meth:`Flight.observed_channels`: measured columns named like states,
    and a log's own state estimate; never a simulation's true states). Channels without any data are missing."""
    chans = tuple(flight.observed_channels())
    if not chans:
        raise IdentificationError(
            f"flight {flight.meta.source_file or flight.meta.mission!r}: no observed state channels (measurement "
            f"columns {list(flight.measurements.columns)}, state source {flight.meta.state_source!r})")
    return chans


MIN_FINITE_FRACTION = 0.2
"""A channel with less than this fraction of finite samples is dropped (too little data to fit)."""


def _observations(flight: Flight, warnings: list[str]) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """``(channels, Y, sigma_meta)``: the observed channels, their data (N, k) with NaN where a sample is missing,
    and the flight's noise sigma per channel (0 where unknown)."""
    chans = _measured_channels(flight)
    Y, sig = flight.observations(chans)
    frac = np.mean(np.isfinite(Y), axis=0)
    keep = frac >= MIN_FINITE_FRACTION
    if not np.all(keep):
        dropped = [c for c, k in zip(chans, keep) if not k]
        warnings.append(f"channels {dropped} hold finite data on < {MIN_FINITE_FRACTION:.0%} of the samples: "
                        "not fitted")
    if not np.any(keep):
        raise IdentificationError(f"flight {flight.meta.source_file or flight.meta.mission!r}: no channel holds "
                                  "enough finite data to fit")
    gaps = [c for c, f, k in zip(chans, frac, keep) if k and f < 1.0]
    if gaps:
        warnings.append(f"channels {gaps} have missing (NaN) samples: those samples are left out of the data term")
    chans = tuple(c for c, k in zip(chans, keep) if k)
    return chans, Y[:, keep], np.asarray(sig, dtype=float)[keep]


def _noise_from_data(y: np.ndarray) -> float:
    """White-noise sigma of one channel from the data (quadflow.numerics.estimate_noise; missing samples skipped)."""
    y = np.asarray(y, dtype=float)
    y = y[np.isfinite(y)]
    if y.size < 8:
        return float(np.std(y)) if y.size > 1 else 1e-6
    try:
        from ..numerics import estimate_noise

        v = float(np.asarray(estimate_noise(y[:, None])).ravel()[0])
    except Exception:  # the shared estimator must not stop the PINN: MAD of second differences
        d2 = np.diff(y, 2)
        v = float(np.median(np.abs(d2 - np.median(d2))) / 0.6745 / math.sqrt(6.0))
    return v if math.isfinite(v) and v > 0 else 0.0


def _spread(y: np.ndarray) -> float:
    """Robust spread of one channel (standard deviation of its finite samples, at least 1e-12)."""
    y = np.asarray(y, dtype=float)
    y = y[np.isfinite(y)]
    return max(float(np.std(y)) if y.size > 1 else 0.0, 1e-12)


def _fill_missing(Y: np.ndarray) -> np.ndarray:
    """Missing samples (NaN) of each column filled by linear interpolation (for smoothing and scales only)."""
    Y = np.array(Y, dtype=float, copy=True)
    x = np.arange(Y.shape[0])
    for j in range(Y.shape[1]):
        bad = ~np.isfinite(Y[:, j])
        if bad.any() and not bad.all():
            Y[bad, j] = np.interp(x[bad], x[~bad], Y[~bad, j])
        elif bad.all():
            Y[:, j] = 0.0
    return Y


def _savgol_derivative(y: np.ndarray, dt: float, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed value and first derivative (Savitzky-Golay, cubic) of each column of ``y`` (N, k)."""
    from scipy.signal import savgol_filter

    n = y.shape[0]
    w = min(window, n if n % 2 == 1 else n - 1)
    if w < 5:
        return y.copy(), np.gradient(y, dt, axis=0)
    return (savgol_filter(y, w, 3, axis=0, mode="interp"),
            savgol_filter(y, w, 3, deriv=1, delta=dt, axis=0, mode="interp"))


def _euler_rates_to_body(ang: np.ndarray, dang: np.ndarray, small_angle: bool) -> np.ndarray:
    """Body rates (N, 3) from ZYX Euler angles and their rates (N, 3): ``w = M(alpha)^-1 alpha'``."""
    if small_angle:
        return dang.copy()
    ph, th = ang[:, 0], ang[:, 1]
    dph, dth, dps = dang[:, 0], dang[:, 1], dang[:, 2]
    w1 = dph - np.sin(th) * dps
    w2 = np.cos(ph) * dth + np.sin(ph) * np.cos(th) * dps
    w3 = -np.sin(ph) * dth + np.cos(ph) * np.cos(th) * dps
    return np.column_stack([w1, w2, w3])


def _pseudo_states(flight: Flight, chans: Sequence[str], Y: np.ndarray, small_angle: bool) -> np.ndarray:
    """A rough 12-state trajectory (N, 12) from the measured channels (smoothing, derivatives); used for scales,
    offsets and the stage-1 pseudo data of unmeasured states. States neither measured nor derivable are 0
    (position/attitude) or derived from their derivative (velocity/rates)."""
    dt = flight.dt
    n = flight.n
    S = np.zeros((n, 12))
    have = {c: Y[:, i] for i, c in enumerate(chans)}
    win = int(round(0.21 / dt)) | 1
    for group_pos, group_vel in (((0, 1, 2), (3, 4, 5)),):
        for p_i, v_i in zip(group_pos, group_vel):
            pname, vname = STATE_NAMES[p_i], STATE_NAMES[v_i]
            if pname in have:
                sm, der = _savgol_derivative(have[pname][:, None], dt, win)
                S[:, p_i] = sm[:, 0]
                S[:, v_i] = der[:, 0]
            if vname in have:
                S[:, v_i] = have[vname]
    ang = np.zeros((n, 3))
    dang = np.zeros((n, 3))
    for j, a_i in enumerate(_ANG):
        name = STATE_NAMES[a_i]
        if name in have:
            sm, der = _savgol_derivative(have[name][:, None], dt, win)
            ang[:, j], dang[:, j] = sm[:, 0], der[:, 0]
    S[:, 6:9] = ang
    S[:, 9:12] = _euler_rates_to_body(ang, dang, small_angle)
    for j in range(9, 12):
        if STATE_NAMES[j] in have:
            S[:, j] = have[STATE_NAMES[j]]
    return S


def _nominal_theta(flight: Flight, model: QuadModel) -> np.ndarray:
    """Data-based b/m (mean vertical thrust balances gravity) and the paper's Table-1 torque groups."""
    th = TABLE1.groups().copy()
    U = flight.U
    Usum = np.sum(U**2, axis=1)
    if float(np.mean(Usum)) > 0:
        th[0] = model.gravity / float(np.mean(Usum))
    return th


def _initial_theta(flight: Flight, prior: Prior, cfg: PINNConfig, model: QuadModel,
                   warnings: list[str]) -> tuple[np.ndarray, str]:
    nominal = _nominal_theta(flight, model)
    fallback, source = nominal, "nominal"
    if cfg.init == "lsq" and not any(g in prior.initial for g in GROUP_NAMES):
        try:
            from . import lsq  # written by another engineer; optional at run time

            r = lsq.fit(flight, known=dict(prior.known))
            th = np.asarray(r.theta, dtype=float)
            if th.shape == (5,) and np.all(np.isfinite(th)) and np.all(th > 0):
                fallback, source = th, "lsq"
            else:
                warnings.append("least-squares initial guess unusable (non-finite or non-positive); nominal used")
        except ImportError:
            warnings.append("least-squares baseline (quadflow.identify.lsq) not available; nominal initial guess")
        except Exception as e:  # the baseline failing must not stop the PINN
            warnings.append(f"least-squares initial guess failed ({type(e).__name__}: {e}); nominal used")
    th = theta_from_prior(prior, fallback)
    if prior.initial:
        source = "initial"
    return th, source


# ---------------------------------------------------------------------------------------------------- network
class _WindowNets(torch.nn.Module):
    """``nw`` independent tanh MLPs R -> R^k, batched: weights (nw, fan_in, fan_out), one baddbmm per layer."""

    def __init__(self, nw: int, hidden: int, layers: int, k: int, gen: torch.Generator,
                 dtype: torch.dtype, first_scale: float = 1.0) -> None:
        super().__init__()
        dims = [1] + [hidden] * layers + [k]
        self.W = torch.nn.ParameterList()
        self.b = torch.nn.ParameterList()
        for i, (a, c) in enumerate(zip(dims[:-1], dims[1:])):
            std = math.sqrt(2.0 / (a + c))
            b = torch.zeros(nw, 1, c, dtype=torch.float64)
            if i == 0:
                # one input in [-1, 1]: weights O(first_scale) and biases spread over the same range put the tanh
                # transitions across the window (Xavier's ~0.25 leaves every feature nearly linear in tau)
                std = first_scale
                b = (2.0 * torch.rand(nw, 1, c, generator=gen, dtype=torch.float64) - 1.0) * first_scale
            if i == len(dims) - 2:
                std *= 0.1  # small output layer: the trajectory starts near the window offsets
            w = torch.randn(nw, a, c, generator=gen, dtype=torch.float64) * std
            self.W.append(torch.nn.Parameter(w.to(dtype)))
            self.b.append(torch.nn.Parameter(b.to(dtype)))

    def forward(self, tau: torch.Tensor, order: int = 0) -> list[torch.Tensor]:
        """Outputs at ``tau`` (nw, n, 1) and their first ``order`` time derivatives (exact forward mode), each
        (nw, n, k), in network units (derivatives w.r.t. tau)."""
        h = tau
        dh = torch.ones_like(tau) if order >= 1 else None
        d2h = torch.zeros_like(tau) if order >= 2 else None
        nl = len(self.W)
        for i in range(nl):
            W, b = self.W[i], self.b[i]
            z = torch.baddbmm(b, h, W)
            dz = torch.bmm(dh, W) if dh is not None else None
            d2z = torch.bmm(d2h, W) if d2h is not None else None
            if i == nl - 1:
                h, dh, d2h = z, dz, d2z
                break
            a = torch.tanh(z)
            g = 1.0 - a * a
            if d2z is not None:
                d2h = g * d2z - 2.0 * a * g * dz * dz
            if dz is not None:
                dh = g * dz
            h = a
        out = [h]
        if order >= 1:
            out.append(dh)
        if order >= 2:
            out.append(d2h)
        return out


@dataclass
class _Problem:
    """Tensors of one fit (windows, scaling, data, masks)."""

    nw: int
    L: int  # sample intervals per window
    idx: torch.Tensor  # (nw, L+1) sample index (clipped)
    valid: torch.Tensor  # (nw, L+1) bool: a real sample
    tau: torch.Tensor  # (nw, L+1, 1)
    h: float  # time scale [s] (tau = (t - c_w)/h)
    centre: torch.Tensor  # (nw,)
    offset: torch.Tensor  # (nw, 1, k) output offset per window (network units -> SI)
    sc: torch.Tensor  # (k,) output scale
    sc12: torch.Tensor  # (12,) state scale
    Y: torch.Tensor  # (N, nout) observations (missing samples 0, see obs)
    obs: torch.Tensor  # (N, nout) 1.0 where the sample is observed, 0.0 where missing
    sig: torch.Tensor  # (nout,)
    ch: list[int]  # state indices of the observed channels
    data_mask: torch.Tensor  # (nw, L+1) included in the data term
    hold_mask: torch.Tensor  # (nw, L+1) held out
    pseudo: torch.Tensor  # (N, 12)
    pseudo_ch: list[int]  # unmeasured state indices with pseudo data
    U: torch.Tensor  # (N, 4)
    phys_mask: torch.Tensor  # (nw, L) interval k -> k+1 inside the record
    tau_col: torch.Tensor | None  # (nw, nc, 1) collocation points
    u_col: torch.Tensor | None  # (nw, nc, 4)
    col_mask: torch.Tensor | None  # (nw, nc)


# ---------------------------------------------------------------------------------------------------- fit
class _Fitter:
    def __init__(self, flight: Flight, prior: Prior, cfg: PINNConfig, theta0: np.ndarray,
                 chans: tuple[str, ...], Y: np.ndarray, sig: np.ndarray, device: torch.device) -> None:
        self.flight, self.prior, self.cfg = flight, prior, cfg
        self.dev = device
        self.dt_ = torch.float64 if cfg.dtype == "float64" else torch.float32
        self.model = model_for(flight, small_angle=cfg.small_angle)
        self.gen = torch.Generator(device="cpu").manual_seed(int(cfg.seed))
        self.chans = chans
        self.k = 6 if cfg.residual == "second_order" else 12
        self.dt = flight.dt
        self.prob = self._build(Y, sig)
        self.nets = _WindowNets(self.prob.nw, cfg.hidden, cfg.layers, self.k, self.gen, self.dt_,
                                cfg.first_scale).to(device)
        # physical quantities, log-parameterised
        self.known_vec = None
        if cfg.parameterisation == "groups":
            lv0 = np.log(theta0)
            self.names = list(GROUP_NAMES)
        else:
            p0 = _physical_from_theta(theta0, prior.known)
            self.free = [i for i, p in enumerate(PARAM_NAMES) if p not in prior.known]
            self.known_vec = torch.tensor(np.log(p0), dtype=self.dt_, device=device)
            lv0 = np.log(p0[self.free])
            self.names = [PARAM_NAMES[i] for i in self.free]
        self.bounds = self._log_bounds()
        self.logp = torch.nn.Parameter(torch.tensor(self._z_from_log(lv0), dtype=self.dt_, device=device))
        self.history: dict[str, list[list[float]]] = {}
        self.t_start = time.perf_counter()
        self.stopped_early = False

    # -------------------------------------------------------------- setup
    def _build(self, Y_np: np.ndarray, sig_np: np.ndarray) -> _Problem:
        cfg, fl = self.cfg, self.flight
        n, dt = fl.n, self.dt
        dev, dty = self.dev, self.dt_
        if cfg.window is None:
            L = n - 1
        else:
            L = max(2, int(round(cfg.window / dt)))
            L = min(L, n - 1)
        nw = int(math.ceil((n - 1) / L))
        raw = np.arange(nw)[:, None] * L + np.arange(L + 1)[None, :]
        valid = raw <= n - 1
        idx = np.minimum(raw, n - 1)
        t_raw = fl.t[0] + raw * dt  # extrapolated time for padded points
        centre = fl.t[0] + (np.arange(nw) * L + 0.5 * L) * dt
        h = 0.5 * L * dt if cfg.scale else 1.0
        tau = (t_raw - centre[:, None]) / h if cfg.scale else t_raw - 0.0 * centre[:, None]
        if not cfg.scale:
            centre = np.zeros(nw)
        ch = [STATE_NAMES.index(c) for c in self.chans]
        obs = np.isfinite(Y_np)
        Y_np = _fill_missing(Y_np)
        pseudo = _pseudo_states(fl, self.chans, Y_np, cfg.small_angle)
        # scales of the 12 states: spread of the (pseudo) trajectory, floored by the noise and a small absolute
        if cfg.output_scale == "window" and nw > 1:
            sc12 = np.median(np.stack([pseudo[idx[w][valid[w]]].std(axis=0) for w in range(nw)]), axis=0)
        else:
            sc12 = np.std(pseudo, axis=0)
        floor = np.array([0.05] * 3 + [0.05] * 3 + [0.01] * 3 + [0.02] * 3)
        for i, c in enumerate(ch):
            floor[c] = max(floor[c], 3.0 * sig_np[i])
        sc12 = np.maximum(sc12, floor)
        out_idx = list(range(12)) if self.k == 12 else list(_OUT6)
        if cfg.scale:
            off = np.stack([pseudo[idx[w][valid[w]]].mean(axis=0) for w in range(nw)])[:, None, out_idx]
            sc = sc12[out_idx]
        else:
            off = np.zeros((nw, 1, self.k))
            sc = np.ones(self.k)
            sc12 = np.ones(12)
        # data masks (hold-out drawn with the local generator)
        data_mask = valid.copy()
        hold = np.zeros_like(valid)
        if cfg.holdout > 0:
            r = torch.rand(n, generator=self.gen, dtype=torch.float64).numpy()
            held = r < cfg.holdout
            hold = valid & held[idx]
            data_mask = valid & ~held[idx]
        phys_mask = raw[:, 1:] <= n - 1
        U = fl.U
        tau_col = u_col = col_mask = None
        if cfg.residual != "integrated":
            nc_total = cfg.n_collocation or (n - 1)
            nc = max(1, int(math.ceil(nc_total / nw)))
            tc = torch.rand(nw, nc, generator=self.gen, dtype=torch.float64).numpy()  # in [0, 1)
            t_col = fl.t[0] + (np.arange(nw)[:, None] * L + tc * L) * dt
            col_mask = t_col <= fl.t[-1]
            k_col = np.clip(np.floor((t_col - fl.t[0]) / dt + 1e-9).astype(int), 0, n - 2)
            u_col = U[k_col]
            tcol = (t_col - centre[:, None]) / h if cfg.scale else t_col
            tau_col = torch.tensor(tcol[..., None], dtype=dty, device=dev)
            u_col = torch.tensor(u_col, dtype=dty, device=dev)
            col_mask = torch.tensor(col_mask, device=dev)
        unmeasured = [i for i in range(12) if i not in ch]
        T = lambda a: torch.tensor(a, dtype=dty, device=dev)  # noqa: E731
        return _Problem(
            nw=nw, L=L, idx=torch.tensor(idx, device=dev), valid=torch.tensor(valid, device=dev),
            tau=T(tau[..., None]), h=h, centre=T(centre), offset=T(off), sc=T(sc), sc12=T(sc12), Y=T(Y_np),
            obs=T(obs.astype(float)), sig=T(sig_np), ch=ch, data_mask=torch.tensor(data_mask, device=dev),
            hold_mask=torch.tensor(hold, device=dev), pseudo=T(pseudo), pseudo_ch=unmeasured, U=T(U),
            phys_mask=torch.tensor(phys_mask, device=dev), tau_col=tau_col, u_col=u_col, col_mask=col_mask)

    def _log_bounds(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        b = self.prior.bounds
        lo = np.full(len(self.names), -np.inf)
        hi = np.full(len(self.names), np.inf)
        anyb = False
        for i, nme in enumerate(self.names):
            if nme in b:
                lo[i] = math.log(b[nme][0]) if b[nme][0] > 0 else -np.inf
                hi[i] = math.log(b[nme][1])
                anyb = True
        if not anyb:
            return None
        return (torch.tensor(lo, dtype=self.dt_, device=self.dev), torch.tensor(hi, dtype=self.dt_, device=self.dev))

    # -------------------------------------------------------------- model pieces
    def log_values(self) -> torch.Tensor:
        """Logs of the trained quantities; bounds enforced smoothly (sigmoid between two bounds, softplus
        below an upper bound) so that every optimiser, L-BFGS included, respects them."""
        z = self.logp
        if self.bounds is None:
            return z
        lo, hi = self.bounds
        both = torch.isfinite(lo) & torch.isfinite(hi)
        upper = ~torch.isfinite(lo) & torch.isfinite(hi)
        lo0 = torch.where(both, lo, torch.zeros_like(lo))
        hi0 = torch.where(both | upper, hi, torch.zeros_like(hi))
        return torch.where(both, lo0 + (hi0 - lo0) * torch.sigmoid(z),
                           torch.where(upper, hi0 - torch.nn.functional.softplus(hi0 - z), z))

    def _z_from_log(self, lv: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`log_values` for the initial guess (clipped inside the bounds)."""
        if self.bounds is None:
            return lv
        lo, hi = (b.cpu().numpy() for b in self.bounds)
        z = lv.copy()
        for i in range(len(z)):
            if np.isfinite(lo[i]) and np.isfinite(hi[i]):
                q = np.clip((lv[i] - lo[i]) / (hi[i] - lo[i]), 1e-6, 1 - 1e-6)
                z[i] = math.log(q / (1 - q))
            elif np.isfinite(hi[i]):
                gap = max(hi[i] - lv[i], 1e-6)
                z[i] = hi[i] - math.log(math.expm1(gap)) if gap < 30 else lv[i]
        return z

    def theta(self) -> torch.Tensor:
        lv = self.log_values()
        if self.cfg.parameterisation == "groups":
            return torch.exp(lv)
        lp = self.known_vec.clone()
        lp[self.free] = lv
        return groups_from_params(torch.exp(lp))

    def _to_si(self, outs: list[torch.Tensor]) -> list[torch.Tensor]:
        """Network units -> SI: value ``offset + scale * n``, j-th time derivative ``scale * n^(j) / h^j``."""
        p = self.prob
        res = [p.offset + p.sc * outs[0]]
        for j, d in enumerate(outs[1:], start=1):
            res.append(p.sc * d / (p.h ** j))
        return res

    def states_on(self, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """SI states (nw, n, 12) at ``tau``; for the 6-output network also returns d(states)/dt of p-dot and w
        (nw, n, 6) for the second-order residual."""
        if self.k == 12:
            return self._to_si(self.nets(tau))[0], None
        y, dy, d2y = self._to_si(self.nets(tau, order=2))
        pos, ang = y[..., 0:3], y[..., 3:6]
        vel, dang = dy[..., 0:3], dy[..., 3:6]
        acc, d2ang = d2y[..., 0:3], d2y[..., 3:6]
        if self.cfg.small_angle:
            w, dw = dang, d2ang
        else:
            ph, th = ang[..., 0], ang[..., 1]
            dph, dth, dps = dang[..., 0], dang[..., 1], dang[..., 2]
            d2ph, d2th, d2ps = d2ang[..., 0], d2ang[..., 1], d2ang[..., 2]
            sf, cf, st, ct = torch.sin(ph), torch.cos(ph), torch.sin(th), torch.cos(th)
            w = torch.stack([dph - st * dps, cf * dth + sf * ct * dps, -sf * dth + cf * ct * dps], dim=-1)
            dw = torch.stack([
                d2ph - ct * dth * dps - st * d2ps,
                -sf * dph * dth + cf * d2th + (cf * ct * dph - sf * st * dth) * dps + sf * ct * d2ps,
                -cf * dph * dth - sf * d2th + (-sf * ct * dph - cf * st * dth) * dps + cf * ct * d2ps,
            ], dim=-1)
        s = torch.cat([pos, vel, ang, w], dim=-1)
        return s, torch.cat([acc, dw], dim=-1)

    def losses(self, gamma_eff: float, pseudo_w: float) -> dict[str, torch.Tensor]:
        p, cfg = self.prob, self.cfg
        th = self.theta()
        S, _ = self.states_on(p.tau)  # (nw, L+1, 12)
        # data term (eq. 18), sigma-normalised
        Yw = p.Y[p.idx]  # (nw, L+1, nout)
        e = (S[..., p.ch] - Yw) / p.sig
        m = p.data_mask.to(e.dtype)[..., None] * p.obs[p.idx]
        data = (e * e * m).sum() / m.sum()
        out = {"data": data}
        if pseudo_w > 0 and p.pseudo_ch:
            ep = (S[..., p.pseudo_ch] - p.pseudo[p.idx][..., p.pseudo_ch]) / p.sc12[p.pseudo_ch]
            mv = p.valid.to(e.dtype)[..., None]
            out["pseudo"] = (ep * ep * mv).sum() / (mv.sum() * ep.shape[-1])
        # physics term (eq. 19)
        if cfg.residual == "integrated":
            u = p.U[p.idx[:, :-1]]
            pred = self.model.rk4_step(S[:, :-1], u, th, self.dt, cfg.rk4_substeps)
            r = (S[:, 1:] - pred) / (p.sc12 * self.dt / p.h)
            mp = p.phys_mask.to(r.dtype)[..., None]
        else:
            Sc, acc = self.states_on(p.tau_col)
            f = self.model.f(0.0, Sc, p.u_col, th)
            if cfg.residual == "pointwise":
                dS = self._to_si(self.nets(p.tau_col, order=1))[1]
                r = (dS - f) * p.h / p.sc12
            else:
                fr = torch.cat([f[..., 3:6], f[..., 9:12]], dim=-1)
                scr = torch.cat([p.sc12[0:3], p.sc12[6:9]]) / (p.h * p.h)
                r = (acc - fr) / scr
            mp = p.col_mask.to(r.dtype)[..., None]
        phys = (r * r * mp).sum() / (mp.sum() * r.shape[-1])
        out["physics"] = phys
        if p.nw > 1 and cfg.continuity > 0:
            c = (S[:-1, -1] - S[1:, 0]) / (p.sc12 * self.dt / p.h)
            out["continuity"] = (c * c).mean()
        else:
            out["continuity"] = torch.zeros((), dtype=self.dt_, device=self.dev)
        total = data + pseudo_w * out.get("pseudo", 0.0) + gamma_eff * cfg.physics_weight * (
            phys + cfg.continuity * out["continuity"])
        out["total"] = total
        return out

    # -------------------------------------------------------------- training
    def _record(self, stage: str, it: int, ls: dict[str, torch.Tensor], gamma_eff: float) -> None:
        self.history.setdefault(stage, []).append(
            [it, float(ls["total"].detach()), float(ls["data"].detach()), float(ls["physics"].detach()),
             float(ls["continuity"].detach()), gamma_eff])

    def _over_time(self) -> bool:
        lim = self.cfg.time_limit_s
        if lim is not None and time.perf_counter() - self.t_start > lim:
            self.stopped_early = True
            return True
        return False

    def _adam(self, stage: str, iters: int, gam: Any, pseudo_w: float, train_theta: bool) -> None:
        if iters <= 0 or self.stopped_early:
            return
        groups = [{"params": list(self.nets.parameters()), "lr": self.cfg.lr}]
        if train_theta:
            groups.append({"params": [self.logp], "lr": self.cfg.lr_params})
        opt = torch.optim.Adam(groups)
        every = max(1, iters // 50)
        for it in range(iters):
            g = gam(it)
            opt.zero_grad(set_to_none=True)
            ls = self.losses(g, pseudo_w)
            if not torch.isfinite(ls["total"]):
                raise _Diverged(f"loss became non-finite in stage {stage} at iteration {it}")
            ls["total"].backward()
            if not train_theta:
                self.logp.grad = None
            opt.step()
            if it % every == 0 or it == iters - 1:
                self._record(stage, it, ls, g)
            if it % 20 == 0 and self._over_time():
                break

    def _lbfgs(self, stage: str, iters: int, gamma: float, train_theta: bool,
               train_nets: bool = True) -> tuple[bool, str]:
        if iters <= 0 or self.stopped_early or self._over_time():
            return True, f"L-BFGS ({stage}) skipped"
        params = (list(self.nets.parameters()) if train_nets else []) + ([self.logp] if train_theta else [])
        saved = [q.detach().clone() for q in params]
        opt = torch.optim.LBFGS(params, lr=1.0, max_iter=iters, max_eval=int(iters * 1.25) + 10, history_size=50,
                                tolerance_grad=1e-12, tolerance_change=1e-15, line_search_fn="strong_wolfe")
        n_eval = [0]

        def closure() -> torch.Tensor:
            opt.zero_grad(set_to_none=True)
            ls = self.losses(gamma, 0.0)
            ls["total"].backward()
            if n_eval[0] % 10 == 0:
                self._record(stage, n_eval[0], ls, gamma)
            n_eval[0] += 1
            return ls["total"]

        before = float(self.losses(gamma, 0.0)["total"].detach())
        try:
            opt.step(closure)
        except RuntimeError as e:  # pragma: no cover - numerical breakdown
            self._restore(params, saved)
            return False, f"L-BFGS ({stage}) failed ({e}); previous state kept"
        after = float(self.losses(gamma, 0.0)["total"].detach())
        if not math.isfinite(after) or after > before * (1 + 1e-9):
            self._restore(params, saved)
            return False, (f"L-BFGS ({stage}) did not decrease the loss ({before:.4g} -> {after:.4g}); previous "
                           "state kept")
        st = opt.state[opt._params[0]]
        n_iter = int(st.get("n_iter", 0))
        return True, f"L-BFGS ({stage}) {n_iter} iterations, {n_eval[0]} evaluations"

    @staticmethod
    def _restore(params: list[torch.Tensor], saved: list[torch.Tensor]) -> None:
        with torch.no_grad():
            for q, s in zip(params, saved):
                q.copy_(s)

    def train(self) -> tuple[bool, str, dict[str, float]]:
        """Stages: "fit" (Adam: data, pseudo data, weak physics; groups frozen), "ramp" (gamma raised
        geometrically from gamma * ramp_start to gamma with the groups frozen: ``ramp_levels`` L-BFGS runs of
        ``ramp_iters`` iterations, or one Adam run of ``ramp_iters`` iterations), "adam" (Adam, groups trained),
        "lbfgs" (L-BFGS on everything at gamma), "refit" (L-BFGS at gamma x refit_factor^(j/refit_levels),
        j = 1..refit_levels; groups trained if refit_theta)."""
        cfg = self.cfg
        gamma = cfg.gamma
        stage_t: dict[str, float] = {}
        t0 = time.perf_counter()
        g1 = gamma * cfg.ramp_start
        self._adam("fit", cfg.pretrain_iters, lambda it: g1, 1.0, train_theta=False)
        stage_t["fit"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        msgs = []
        ok_all = True
        if gamma > 0:
            if cfg.ramp_optimizer == "adam":
                n = max(cfg.ramp_iters, 1)
                self._adam("ramp", cfg.ramp_iters, lambda it: gamma * cfg.ramp_start ** (1.0 - it / n), 0.0,
                           train_theta=False)
            else:
                for j in range(0, cfg.ramp_levels + 1):
                    gj = gamma * cfg.ramp_start ** (1.0 - j / cfg.ramp_levels)
                    if j > 0:
                        ok, msg = self._lbfgs("ramp", cfg.ramp_iters, gj, train_theta=False)
                        ok_all &= ok
                        if not ok:
                            msgs.append(msg)
                    if cfg.theta_iters > 0:
                        # block step: the groups alone on the current trajectory (an equation-error estimate
                        # that corrects a poor initial guess before the trajectory is bent to it)
                        ok, msg = self._lbfgs("ramp_theta", cfg.theta_iters, gj, train_theta=True, train_nets=False)
        stage_t["ramp"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        self._adam("adam", cfg.adam_iters, lambda it: gamma, 0.0, train_theta=gamma > 0)
        stage_t["adam"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if gamma > 0:
            ok, msg = self._lbfgs("lbfgs", cfg.lbfgs_iters, gamma, train_theta=True)
            ok_all &= ok
            msgs.append(msg)
            if cfg.refit_iters > 0:
                # stiffening refit: the physics (and continuity) weight raised geometrically to refit_factor x,
                # L-BFGS on the networks (and the groups unless refit_theta=False): the trajectory moves towards
                # the model-consistent (output-error) reconstruction, which averages the noise over many samples
                # instead of partly following it within each window. Started from the converged fit at gamma,
                # the stiffer problem stays within what L-BFGS resolves in a few hundred iterations
                t1 = time.perf_counter()
                stage_t["lbfgs"] = t1 - t0
                for j in range(1, cfg.refit_levels + 1):
                    gj = gamma * cfg.refit_factor ** (j / cfg.refit_levels)
                    ok, msg = self._lbfgs("refit", cfg.refit_iters, gj, train_theta=cfg.refit_theta)
                    msgs.append(msg)
                    # a refit run that does not lower its loss keeps the previous state (see _lbfgs): not a failure
                stage_t["refit"] = time.perf_counter() - t1
                return ok_all, "; ".join(msgs), stage_t
        else:
            msgs.append("gamma = 0: the physical quantities receive no gradient and stay at their initial guess")
        stage_t["lbfgs"] = time.perf_counter() - t0
        return ok_all, "; ".join(msgs), stage_t

    # -------------------------------------------------------------- outputs
    @torch.no_grad()
    def grid_states(self) -> np.ndarray:
        """Reconstructed states (N, 12) on the data grid: each sample from the window that starts at or before it
        (the shared boundary point from the later window), the last sample from the last window."""
        p = self.prob
        S, _ = self.states_on_nograd(p.tau)
        n = self.flight.n
        out = np.empty((n, 12))
        Sn = S.detach().cpu().numpy()
        idx = p.idx.cpu().numpy()
        val = p.valid.cpu().numpy()
        for w in range(p.nw):
            sel = val[w].copy()
            out[idx[w][sel]] = Sn[w][sel]
        return out

    def states_on_nograd(self, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        with torch.enable_grad():  # forward-mode derivatives are explicit; grad mode is irrelevant but harmless
            s, a = self.states_on(tau)
        return s.detach(), None if a is None else a.detach()

    @torch.no_grad()
    def holdout_score(self) -> float | None:
        p = self.prob
        if not bool(p.hold_mask.any()):
            return None
        S, _ = self.states_on_nograd(p.tau)
        e = (S[..., p.ch] - p.Y[p.idx]) / p.sig
        m = p.hold_mask.to(e.dtype)[..., None] * p.obs[p.idx]
        return float((e * e * m).sum() / m.sum().clamp_min(1.0))


class _Diverged(Exception):
    pass


def _physical_from_theta(theta: np.ndarray, known: Mapping[str, float]) -> np.ndarray:
    """A physical parameter vector (7,) consistent with the groups, anchored by the known values (else Table-1's
    m and d, which only fix the unidentifiable scale)."""
    from ..params import params_from_groups

    m = float(known.get("m", TABLE1.m))
    d = float(known.get("d", TABLE1.d))
    p = params_from_groups(theta, m, d).to_vector()
    for i, n in enumerate(PARAM_NAMES):
        if n in known:
            p[i] = float(known[n])
    return p


# ---------------------------------------------------------------------------------------------------- uncertainty
def one_step_jacobians(model: QuadModel, S: np.ndarray, U: np.ndarray, theta: np.ndarray, dt: float,
                       substeps: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Exact Jacobians of the held-command RK4 step ``s_{k+1} = Phi(s_k, u_k, theta)`` at every sample:
    ``(dPhi/ds (N, 12, 12), dPhi/dtheta (N, 12, 5))`` for states ``S`` (N, 12) and commands ``U`` (N, 4).

    The chain rule through the four RK4 stages (and ``substeps``) on the model's exact analytic Jacobians
    (:meth:`QuadModel.jacobians`); no finite differences."""
    theta = np.asarray(theta, dtype=float)
    n = S.shape[0]
    Phi = np.empty((n, 12, 12))
    Gam = np.empty((n, 12, 5))
    E = np.hstack([np.eye(12), np.zeros((12, 5))])
    h = dt / substeps
    for i in range(n):
        s, u = np.asarray(S[i], dtype=float), np.asarray(U[i], dtype=float)
        D = E.copy()  # d s / d (s0, theta)
        for _ in range(substeps):
            k1 = model.f(0.0, s, u, theta)
            A1, G1 = model.jacobians(s, u, theta)
            dk1 = A1 @ D
            dk1[:, 12:] += G1
            s2 = s + 0.5 * h * k1
            k2 = model.f(0.0, s2, u, theta)
            A2, G2 = model.jacobians(s2, u, theta)
            dk2 = A2 @ (D + 0.5 * h * dk1)
            dk2[:, 12:] += G2
            s3 = s + 0.5 * h * k2
            k3 = model.f(0.0, s3, u, theta)
            A3, G3 = model.jacobians(s3, u, theta)
            dk3 = A3 @ (D + 0.5 * h * dk2)
            dk3[:, 12:] += G3
            s4 = s + h * k3
            k4 = model.f(0.0, s4, u, theta)
            A4, G4 = model.jacobians(s4, u, theta)
            dk4 = A4 @ (D + h * dk3)
            dk4[:, 12:] += G4
            D = D + (h / 6.0) * (dk1 + 2.0 * dk2 + 2.0 * dk3 + dk4)
            s = s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        Phi[i], Gam[i] = D[:, :12], D[:, 12:]
    return Phi, Gam


def output_error_covariance(model: QuadModel, S: np.ndarray, U: np.ndarray, ch: Sequence[int],
                            sigma: np.ndarray, theta: np.ndarray, dt: float, segment: int,
                            substeps: int = 1,
                            jacobians: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Gauss-Newton covariance (5, 5) of the groups for the output-error problem linearised along a given
    trajectory, noise white and known (the former ``theta_cov``; kept for comparison -- :func:`fit` now uses
    :func:`output_error_refine`, which also accounts for the residuals' level, autocorrelation and command rounding).

    ``S`` (N, 12) reconstructed states, ``U`` (N, 4) commands, ``ch`` the state indices of the measured channels,
    ``sigma`` (k,) their noise standard deviation, ``theta`` (5,) the groups, ``segment`` samples per segment.
    The output sensitivities of each segment to its initial state and the groups are chained from the exact
    one-step Jacobians along the reconstructed trajectory; each segment's initial state is a nuisance parameter
    eliminated by the Schur complement. ``jacobians``: precomputed :func:`one_step_jacobians` output.
    """
    n = S.shape[0]
    segment = max(2, min(segment, n - 1))
    ns = (n - 1) // segment
    if ns < 1:
        raise IdentificationError("flight too short for the covariance computation")
    Phi, Gam = jacobians if jacobians is not None else one_step_jacobians(model, S, U, theta, dt, substeps)
    chs = list(ch)
    w = 1.0 / np.asarray(sigma, dtype=float) ** 2
    starts = np.arange(ns) * segment
    X = np.zeros((ns, 12, 17))
    X[:, :, :12] = np.eye(12)
    A = np.zeros((ns, 17, 17))
    for j in range(segment):
        Xo = X[:, chs, :]  # (ns, k, 17)
        A += np.einsum("skp,k,skq->spq", Xo, w, Xo)
        if j < segment - 1:
            k = starts + j
            Xn = np.einsum("sab,sbp->sap", Phi[k], X)
            Xn[:, :, 12:] += Gam[k]
            X = Xn
    Att, Ats, Ass = A[:, 12:, 12:], A[:, 12:, :12], A[:, :12, :12]
    F = np.zeros((5, 5))
    for i in range(ns):
        reg = 1e-12 * np.trace(Ass[i]) * np.eye(12)
        F += Att[i] - Ats[i] @ np.linalg.solve(Ass[i] + reg, Ats[i].T)
    # groups the data do not excite have (numerically) zero information: a tiny ridge turns them into huge
    # variances, which make_result reports as "not determined", instead of a singular-matrix failure
    F = 0.5 * (F + F.T)
    ridge = 1e-12 * max(float(np.max(np.abs(np.diag(F)))), 1e-300)
    return np.linalg.inv(F + ridge * np.eye(5))


# ---------------------------------------------------------------------------------------------------- output error
def step_jacobians(model: QuadModel, S: np.ndarray, U: np.ndarray, theta: np.ndarray, dt: float,
                   substeps: int = 1, *, inputs: bool = False) -> tuple[np.ndarray, ...]:
    """Exact Jacobians of the held-command RK4 step at every sample, batched: ``(dPhi/ds (N, 12, 12),
    dPhi/dtheta (N, 12, 5))`` and, with ``inputs=True``, also ``dPhi/du (N, 12, 4)``.

    Complex-step differentiation of :meth:`QuadModel.rk4_step` (the model is analytic: sin, cos, tan, products),
    exact to rounding and vectorised over samples and directions -- not a finite difference (no truncation
    error). Equal to :func:`one_step_jacobians` (which chains the analytic Jacobians sample by sample) to 1e-15.
    """
    S = np.asarray(S, dtype=float)
    U = np.asarray(U, dtype=float)
    n = S.shape[0]
    h = 1e-30
    nd = 17 + (4 if inputs else 0)
    E = np.eye(nd) * (1j * h)
    s = S[None, :, :] + E[:, None, :12]
    th = np.asarray(theta, dtype=float)[None, None, :] + E[:, None, 12:17]
    u = U[None, :, :] + (E[:, None, 17:21] if inputs else 0.0)
    with np.errstate(all="ignore"):
        out = model.rk4_step(s, np.broadcast_to(u, (nd, n, 4)), th, dt, substeps)
    D = np.transpose(np.imag(out) / h, (1, 2, 0))  # (n, 12, nd)
    if inputs:
        return D[:, :, :12], D[:, :, 12:17], D[:, :, 17:21]
    return D[:, :, :12], D[:, :, 12:17]


def input_quantum(U: np.ndarray) -> float:
    """Quantisation step of the commands (0 when they are not on a lattice): logs store PWM in whole
    microseconds, so the normalised command moves in steps of 1/(PWM range x spin range), e.g. 1/800."""
    U = np.asarray(U, dtype=float)
    qs = []
    for j in range(U.shape[1]):
        v = U[:, j]
        v = v[np.isfinite(v)]
        if v.size < 20:
            continue
        d = np.diff(np.unique(np.round(v, 12)))
        d = d[d > 1e-9]
        if d.size < 5:
            continue
        q = float(np.min(d))
        r = (v - v.min()) / q
        if np.mean(np.abs(r - np.round(r)) < 0.02) >= 0.99:
            qs.append(q)
        else:
            return 0.0
    return float(np.median(qs)) if qs else 0.0


def _autocorr_factor(e: np.ndarray, m: np.ndarray, max_lag: int) -> np.ndarray:
    """Integrated autocorrelation factor ``1 + 2 sum rho_l`` (summed until the first non-positive rho) of each
    channel of residuals ``e`` (segments, samples, k) with mask ``m``: the variance inflation of a mean of
    correlated residuals, i.e. N / N_effective."""
    ns, L, k = e.shape
    out = np.ones(k)
    for c in range(k):
        x = np.where(m[:, :, c], e[:, :, c], 0.0)
        cnt = m[:, :, c].sum()
        if cnt < 10:
            continue
        v = float(np.sum(x * x) / cnt)
        if v <= 0:
            continue
        acc = 0.0
        for lag in range(1, min(max_lag, L - 1)):
            mm = m[:, :-lag, c] & m[:, lag:, c]
            nm = mm.sum()
            if nm < 10:
                break
            rho = float(np.sum(x[:, :-lag] * x[:, lag:]) / nm / v)
            if rho <= 0.0:
                break
            acc += rho
        out[c] = 1.0 + 2.0 * acc
    return out


REWEIGHT_ITERS = 3
"""Accepted output-error steps after which the per-channel noise and autocorrelation factors are re-estimated."""


@dataclass
class OutputErrorFit:
    """Result of :func:`output_error_refine`.

    ``theta`` (5,) groups; ``cov`` (5, 5) their covariance (``parts``: the standard deviations of its pieces:
    "gauss_newton" with the residual variance and autocorrelation of each channel, "hac" the block-score
    (sandwich) check, "input" the command-quantisation term, and the factor applied); ``states`` (N, 12) the
    segment simulations on the data grid; ``sigma`` (k,) the per-channel noise used (re-estimated from the
    residuals, never below the flight's own figure), ``tau`` (k,) their autocorrelation factors; ``step`` the
    last Gauss-Newton step on the groups (5,) and ``step_over_std`` its size in standard deviations;
    ``gap_rms`` the state jumps between consecutive segments in units of their expected size (None with one
    segment); ``residual_rms`` (k,) the RMS residual of each channel at the solution; ``converged``/``message``;
    ``history`` rows ``[iteration, cost, lambda, max step/std]``.
    """

    theta: np.ndarray
    cov: np.ndarray
    parts: dict[str, Any]
    states: np.ndarray
    sigma: np.ndarray
    tau: np.ndarray
    step: np.ndarray
    step_over_std: float
    gap_rms: float | None
    residual_rms: np.ndarray
    converged: bool
    message: str
    iterations: int
    history: list[list[float]]
    n_segments: int
    quantum: float


def output_error_refine(model: QuadModel, Y: np.ndarray, ch: Sequence[int], U: np.ndarray, dt: float,
                        theta0: np.ndarray, S0: np.ndarray, *, segment: float, sigma: np.ndarray,
                        sigma_min: np.ndarray, free: np.ndarray | None = None,
                        bounds: tuple[np.ndarray, np.ndarray] | None = None, iters: int = 12,
                        substeps: int = 1, hold_theta: bool = False, block: float = 0.5,
                        quantum: float = 0.0, tol: float = 0.01) -> OutputErrorFit:
    """The output-error (maximum-likelihood, exact-dynamics) problem that the PINN approximates as gamma -> hard,
    solved by Levenberg-Marquardt Gauss-Newton from the PINN's trajectory and groups.

    The record is cut into segments of about ``segment`` seconds; each segment's initial state (12 values) is free
    and the segment is simulated with the held-command RK4 of the model; the measured channels ``ch`` of ``Y``
    (N, k; NaN = missing) are fitted with weights ``1 / (sigma_c^2 tau_c)``. After every accepted step each
    channel's sigma is re-estimated from the residuals (never below ``sigma_min``) and its autocorrelation factor
    tau from their autocorrelation, so that a smooth (filtered) channel whose stated noise is tiny cannot dominate
    beyond what the model actually achieves on it. The sensitivities to the initial states and the groups are
    chained from exact one-step Jacobians (:func:`step_jacobians`); the initial states are eliminated by the
    Schur complement. ``free`` (5,) bool: groups estimated (others held, e.g. fixed by anchors); ``bounds``:
    (lo, hi) of the groups (steps are clipped to them); ``hold_theta``: only the initial states are fitted and the
    step on the groups is reported but not taken (the PINN's own estimate assessed). ``block`` [s]: block length
    of the sandwich check; ``quantum``: command quantisation step (its white rounding error, variance q^2/12,
    propagated to the groups).

    Converged when the Gauss-Newton step on the groups is below ``tol`` standard deviations.
    """
    Y = np.asarray(Y, dtype=float)
    U = np.asarray(U, dtype=float)
    ch = list(ch)
    n, k = Y.shape
    free = np.ones(5, dtype=bool) if free is None else np.asarray(free, dtype=bool)
    fi = np.flatnonzero(free)
    nf = fi.size
    L0 = max(2, int(round(segment / dt)))
    ns = max(1, int(round((n - 1) / L0)))
    edges = np.linspace(0, n - 1, ns + 1).round().astype(int)
    starts = edges[:-1]
    lens = np.diff(edges) + 1
    L = int(lens.max())
    jj = np.arange(L)[None, :]
    idx = np.minimum(starts[:, None] + jj, n - 1)  # (ns, L)
    own = jj < lens[:, None]
    last = np.arange(ns) < ns - 1
    own[last, lens[last] - 1] = False  # a boundary sample belongs to the later segment
    fin = np.isfinite(Y)
    Yz = np.where(fin, Y, 0.0)
    M = own[:, :, None] & fin[idx]  # (ns, L, k)
    Useg = U[idx]  # (ns, L, 4)
    sig = np.maximum(np.asarray(sigma, dtype=float), np.asarray(sigma_min, dtype=float))
    sig_min = np.asarray(sigma_min, dtype=float)
    tau = np.ones(k)
    th = np.asarray(theta0, dtype=float).copy()
    X0 = np.asarray(S0, dtype=float)[starts].copy()
    lo, hi = (np.full(5, 0.0), np.full(5, np.inf)) if bounds is None else bounds
    n_obs = max(int(M.sum()), 1)
    n_par = 12 * ns + nf
    dof_fac = n_obs / max(n_obs - n_par, 1)

    def simulate(x0: np.ndarray, theta: np.ndarray) -> np.ndarray:
        Ss = np.empty((ns, L, 12))
        Ss[:, 0] = x0
        st = x0
        with np.errstate(all="ignore"):
            for j in range(1, L):
                st = model.rk4_step(st, Useg[:, j - 1], theta, dt, substeps)
                Ss[:, j] = st
        return Ss

    def residual(Ss: np.ndarray) -> np.ndarray:
        with np.errstate(all="ignore"):
            return np.where(M, Yz[idx] - Ss[:, :, ch], 0.0)

    def cost(e: np.ndarray, w: np.ndarray) -> float:
        with np.errstate(all="ignore"):  # a diverging trial simulation is rejected, not an error
            c = float(np.sum(w * e * e))
        return c if math.isfinite(c) else math.inf

    def linearise(Ss: np.ndarray, theta: np.ndarray, w: np.ndarray, e: np.ndarray, want_u: bool = False
                  ) -> dict[str, Any]:
        jac = step_jacobians(model, Ss.reshape(-1, 12), Useg.reshape(-1, 4), theta, dt, substeps, inputs=want_u)
        A = jac[0].reshape(ns, L, 12, 12)
        G = jac[1].reshape(ns, L, 12, 5)
        X = np.zeros((ns, 12, 17))
        X[:, :, :12] = np.eye(12)
        H = np.zeros((ns, 17, 17))
        b = np.zeros((ns, 17))
        XO = np.empty((ns, L, k, 17))
        for j in range(L):
            Xo = X[:, ch, :] * M[:, j, :, None]
            XO[:, j] = Xo
            H += np.einsum("skp,k,skq->spq", Xo, w, Xo)
            b += np.einsum("skp,k,sk->sp", Xo, w, e[:, j])
            if j < L - 1:
                Xn = np.einsum("sab,sbp->sap", A[:, j], X)
                Xn[:, :, 12:] += G[:, j]
                X = Xn
        out = {"A": A, "H": H, "b": b, "XO": XO}
        if want_u:
            out["B"] = jac[2].reshape(ns, L, 12, 4)
        return out

    def solve(lin: dict[str, Any], lam: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
        H, b = lin["H"], lin["b"]
        F = np.zeros((nf, nf))
        g = np.zeros(nf)
        Ks = []
        sel = np.concatenate([np.arange(12), 12 + fi])
        for i in range(ns):
            Hi = H[i][np.ix_(sel, sel)]
            Hss = Hi[:12, :12]
            D = lam * np.diag(np.diag(Hss)) + 1e-12 * np.trace(Hss) * np.eye(12)
            K = np.linalg.solve(Hss + D, np.column_stack([Hi[:12, 12:], b[i, :12]]))
            Ks.append(K)
            if nf:
                F += Hi[12:, 12:] - Hi[12:, :12] @ K[:, :nf]
                g += b[i, 12 + fi] - Hi[12:, :12] @ K[:, nf]
        F = 0.5 * (F + F.T)
        dth = np.zeros(5)
        if nf:
            Fl = F + lam * np.diag(np.diag(F)) + 1e-14 * max(float(np.max(np.abs(np.diag(F)))), 1e-300) * np.eye(nf)
            dth[fi] = np.linalg.solve(Fl, g)
        dX = np.stack([Ks[i][:, nf] - Ks[i][:, :nf] @ dth[fi] for i in range(ns)])
        return dth, dX, F, Ks

    w = 1.0 / (sig**2 * tau)
    Ss = simulate(X0, th)
    e = residual(Ss)
    lam = 1e-3
    history: list[list[float]] = []
    converged, msg = False, ""
    it = 0
    ratio = math.inf
    dth = np.zeros(5)
    for it in range(iters + 1):
        c0 = cost(e, w)
        if not math.isfinite(c0):
            msg = "the segment simulations diverged (non-finite residuals)"
            break
        lin = linearise(Ss, th, w, e)
        dth0, _, F, _ = solve(lin, 0.0)
        try:
            std = np.sqrt(np.maximum(np.diag(np.linalg.inv(F)), 1e-300)) if nf else np.ones(0)
        except np.linalg.LinAlgError:
            msg = "the output-error information matrix is singular"
            break
        ratio = float(np.max(np.abs(dth0[fi]) / std)) if nf else 0.0
        dth = dth0
        history.append([it, c0, lam, ratio])
        if (ratio < tol or hold_theta) and it >= 1:
            converged = True
            msg = (f"output-error Gauss-Newton converged in {it} iteration(s) (last step {ratio:.2g} std)"
                   if not hold_theta else "initial states fitted with the groups held")
            break
        if it == iters:
            msg = (f"output-error Gauss-Newton did not converge in {iters} iterations (last step on the groups "
                   f"{ratio:.2g} std)")
            break
        accepted = False
        for _ in range(12):
            dthl, dX, _, _ = solve(lin, lam)
            if hold_theta:
                dthl = np.zeros(5)
                dX = np.stack([np.linalg.solve(lin["H"][i, :12, :12] * (1 + lam) + 1e-12 * np.eye(12),
                                               lin["b"][i, :12]) for i in range(ns)])
            th_n = np.clip(th + dthl, lo, hi)
            th_n = np.where(th_n > 0, th_n, 0.5 * th)
            Sn = simulate(X0 + dX, th_n)
            en = residual(Sn)
            if cost(en, w) <= c0:
                accepted = True
                lam = max(lam / 10.0, 1e-9)
                th, X0, Ss, e = th_n, X0 + dX, Sn, en
                break
            lam *= 10.0
        if not accepted:
            converged = ratio < 10 * tol
            msg = ("output-error Gauss-Newton: no further decrease (step " f"{ratio:.2g} std)")
            break
        # re-estimate each channel's noise from its residuals (never below sigma_min) and their autocorrelation;
        # the weights are then frozen (after REWEIGHT_ITERS steps) so that the last iterations converge
        if it < REWEIGHT_ITERS:
            cnt = np.maximum(M.sum(axis=(0, 1)), 1)
            rms = np.sqrt(np.sum(e * e, axis=(0, 1)) / cnt * dof_fac)
            sig = np.maximum(rms, sig_min)
            tau = _autocorr_factor(e, M, max_lag=min(L - 1, int(round(2.0 / dt))))
            w = 1.0 / (sig**2 * tau)
    # covariance at the final linearisation point (weights of that point)
    w = 1.0 / (sig**2 * tau)
    lin = linearise(Ss, th, w, e, want_u=quantum > 0)
    dth_f, _, F, Ks = solve(lin, 0.0)
    cov = np.zeros((5, 5))
    parts: dict[str, Any] = {}
    if nf:
        Finv = np.linalg.inv(F)
        # block-score (sandwich) check: scores of the groups with the initial states eliminated, summed over
        # blocks of `block` seconds inside each segment
        B = max(1, int(round(block / dt)))
        XO = lin["XO"]
        scores = np.zeros((ns, L, nf))
        Jt_all = np.zeros((ns, L, k, nf))
        for i in range(ns):
            Jt = XO[i][:, :, 12 + fi] - XO[i][:, :, :12] @ Ks[i][:, :nf]
            Jt_all[i] = Jt
            scores[i] = np.einsum("jkp,k,jk->jp", Jt, w, e[i])
        nb = int(math.ceil(L / B))
        pad = nb * B - L
        sc = np.concatenate([scores, np.zeros((ns, pad, nf))], axis=1).reshape(ns, nb, B, nf).sum(axis=2)
        sc = sc.reshape(-1, nf)
        cov_hac = Finv @ (sc.T @ sc) @ Finv
        gn_var = np.diag(Finv)
        fac = np.sqrt(np.maximum(1.0, np.diag(cov_hac) / np.maximum(gn_var, 1e-300)))
        C = Finv * np.outer(fac, fac)
        cov_u = np.zeros((nf, nf))
        if quantum > 0:
            Bu = lin["B"]
            A = lin["A"]
            umask = (Useg > 0.0) & (Useg < 1.0)  # a saturated command is exact
            lamv = np.zeros((ns, 12, nf))
            Mu = np.zeros((nf, nf))
            for j in range(L - 1, -1, -1):
                if j < L - 1:
                    Gu = np.einsum("sap,sau->spu", lamv, Bu[:, j]) * umask[:, j, None, :]
                    Mu += np.einsum("spu,squ->pq", Gu, Gu)
                    lamv = np.einsum("sba,sbp->sap", A[:, j], lamv)
                lamv[:, ch, :] += w[None, :, None] * Jt_all[:, j]
            cov_u = Finv @ Mu @ Finv * (quantum**2 / 12.0)
        cov[np.ix_(fi, fi)] = C + cov_u
        parts = {"gauss_newton": _embed(np.sqrt(gn_var), fi), "hac": _embed(np.sqrt(np.diag(cov_hac)), fi),
                 "input": _embed(np.sqrt(np.diag(cov_u)), fi), "hac_factor": _embed(fac, fi, fill=1.0)}
        std_f = np.sqrt(np.maximum(np.diag(cov)[fi], 1e-300))
        ratio = float(np.max(np.abs(dth_f[fi]) / std_f))
    # junction gaps against their expected size: the noise of the channel plus the spread the command rounding
    # error accumulates over a segment
    gap_rms = None
    if ns > 1:
        P_e = np.zeros((ns, 12, 12))
        if quantum > 0 and "B" in lin:
            A, Bu = lin["A"], lin["B"]
            P = np.zeros((ns, 12, 12))
            for j in range(L - 1):
                Bj = Bu[:, j] * ((Useg[:, j] > 0.0) & (Useg[:, j] < 1.0))[:, None, :]
                P = np.einsum("sab,sbc,sdc->sad", A[:, j], P, A[:, j]) + (quantum**2 / 12.0) * np.einsum(
                    "sau,sbu->sab", Bj, Bj)
                done = lens - 1 == j + 1
                P_e[done] = P[done]
        gaps = []
        for i in range(ns - 1):
            end = Ss[i, lens[i] - 1, ch]
            nxt = X0[i + 1, ch]
            var = sig**2 + np.diag(P_e[i])[ch]
            gaps.append((end - nxt) / np.sqrt(var))
        gap_rms = float(np.sqrt(np.mean(np.square(gaps))))
    # states on the grid
    Sg = np.empty((n, 12))
    for i in range(ns):
        sel = own[i].copy()
        if i == ns - 1:
            sel[: lens[i]] = True
        Sg[idx[i][sel]] = Ss[i][sel]
    cnt = np.maximum(M.sum(axis=(0, 1)), 1)
    rms_final = np.sqrt(np.sum(e * e, axis=(0, 1)) / cnt * dof_fac)
    return OutputErrorFit(theta=th, cov=cov, parts=parts, states=Sg, sigma=sig, tau=tau, step=dth_f,
                          step_over_std=ratio, gap_rms=gap_rms, residual_rms=rms_final, converged=converged,
                          message=msg, iterations=it,
                          history=history, n_segments=ns, quantum=quantum)


def _embed(v: np.ndarray, fi: np.ndarray, fill: float = 0.0) -> list[float]:
    out = np.full(5, fill)
    out[fi] = v
    return out.tolist()


# ---------------------------------------------------------------------------------------------------- API
MISFIT_TOL = 1.5
"""RMS output-error residual of a channel over its stated noise above which the model is taken not to fit that
channel (status not_converged; channels whose stated noise was floored -- smooth ones -- are not judged)."""
GAP_TOL = 3.0
"""Junction gaps between output-error segments (RMS, in units of their expected size) above which the model is
taken not to explain the data (status not_converged)."""


def _free_groups(known: Mapping[str, float]) -> np.ndarray:
    """Groups the data must estimate: those not fixed by the anchors alone (a group all of whose parameters are
    known is fixed)."""
    from .base import LOG_GROUPS

    free = np.ones(5, dtype=bool)
    for i in range(5):
        used = [PARAM_NAMES[j] for j in np.flatnonzero(LOG_GROUPS[i])]
        free[i] = not all(p in known for p in used)
    return free


def _group_bounds(prior: Prior) -> tuple[np.ndarray, np.ndarray] | None:
    if not any(g in prior.bounds for g in GROUP_NAMES):
        return None
    lo, hi = np.zeros(5), np.full(5, np.inf)
    for i, g in enumerate(GROUP_NAMES):
        if g in prior.bounds:
            lo[i], hi[i] = prior.bounds[g]
    return lo, hi


def fit(flight: Flight, *, known: Mapping[str, float] | None = None,
        bounds: Mapping[str, tuple[float, float]] | None = None, initial: Mapping[str, float] | None = None,
        config: PINNConfig | Mapping[str, Any] | None = None) -> IdentificationResult:
    """Identify the groups (and, with anchors, the physical parameters) of ``flight`` with a PINN.

    Parameters
    ----------
    flight
        The mission; its observed state channels (:meth:`Flight.observed_channels`: measured channels, or a log's
        own state estimate; a channel without data is missing, a NaN sample is left out) are the data, with the
        noise of ``meta.noise`` (estimated from the data where unknown). The truth of a simulation is never read.
    known, bounds, initial
        See :mod:`quadflow.identify.base`. Group bounds are enforced by projection (with
        ``parameterisation="physical"`` the physical-parameter bounds too, in the network stages).
    config
        :class:`PINNConfig` (or a mapping of its fields). Default: the windowed, integrated-residual PINN followed
        by the output-error refinement.

    Returns
    -------
    IdentificationResult
        ``method="pinn"``; ``states`` the networks' reconstruction on the data grid (t and 12 states);
        ``theta_cov`` the calibrated covariance (module docstring); ``diagnostics``: loss history per stage
        (``[iteration, total, data, physics, continuity, gamma]`` rows), final losses, timing per stage [s],
        device, windows, initial guess, the PINN's own estimate (``theta_pinn``), the refinement
        (``output_error``), per-channel noise (stated, used in training, re-estimated) and residual checks.
    """
    t_all = time.perf_counter()
    if config is None:
        cfg = PINNConfig()
    elif isinstance(config, PINNConfig):
        cfg = config
    elif isinstance(config, Mapping):
        cfg = PINNConfig.from_mapping(config)
    else:
        raise ConfigError(f"config must be a PINNConfig or a mapping of its fields, got {type(config).__name__}")
    if not isinstance(flight, Flight):
        raise ConfigError(f"flight must be a quadflow Flight, got {type(flight).__name__}")
    prior = Prior.build(known, bounds, initial)
    warnings = check_flight(flight, min_duration=1.0)
    if flight.n < 20:
        raise IdentificationError(f"flight {flight.meta.mission!r} has {flight.n} samples; the PINN needs >= 20")
    chans, Y, sig_meta = _observations(flight, warnings)
    if cfg.residual == "second_order" and not all(STATE_NAMES[i] in chans for i in _OUT6):
        raise IdentificationError(
            f"residual='second_order' needs the six outputs {[STATE_NAMES[i] for i in _OUT6]} measured; flight "
            f"measures {list(chans)}")
    missing = [c for c in STATE_NAMES if c not in chans]
    if missing:
        warnings.append(f"channels {missing} are not observed: the PINN reconstructs them from the dynamics")
    # noise: the flight's figure (estimated from the data where unknown), floored for training at a fraction of
    # the channel's spread so that a smooth (filtered) channel with a tiny stated sigma cannot dominate the loss
    sig0 = sig_meta.copy()
    est = []
    for i, c in enumerate(chans):
        if not sig0[i] > 0:
            sig0[i] = _noise_from_data(Y[:, i])
            est.append(c)
    if est:
        warnings.append(f"noise of {est} unknown: estimated from the data")
    spread = np.array([_spread(Y[:, i]) for i in range(len(chans))])
    sig_train = np.maximum(sig0, np.maximum(cfg.sigma_floor * spread, 1e-9))
    floored = [c for c, a, t in zip(chans, sig0, sig_train) if t > a * (1 + 1e-9)]
    if floored:
        warnings.append(f"stated noise of {floored} is below {cfg.sigma_floor:.0%} of the channel's spread (a smooth "
                        "or filtered channel): floored there in the network stages, re-estimated from the "
                        "output-error residuals")
    sig_min = np.maximum(sig0, 1e-7 * spread)
    device = _resolve_device(cfg.device)
    model = model_for(flight, small_angle=cfg.small_angle)
    theta0, init_source = _initial_theta(flight, prior, cfg, model, warnings)

    old_threads = torch.get_num_threads()
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    try:
        fitter = _Fitter(flight, prior, cfg, theta0, chans, Y, sig_train, device)
        try:
            lb_ok, lb_msg, stage_t = fitter.train()
            diverged = None
        except _Diverged as e:
            lb_ok, lb_msg, stage_t, diverged = False, str(e), {}, str(e)
        theta_pinn = fitter.theta().detach().cpu().numpy().astype(float)
        final = {k: float(v.detach()) for k, v in fitter.losses(cfg.gamma, 0.0).items()}
        S = fitter.grid_states()
        holdout = fitter.holdout_score()
    finally:
        if cfg.num_threads is not None:
            torch.set_num_threads(old_threads)
    # post-hoc residual checks of the networks' reconstruction on the data grid
    with torch.no_grad():
        pred = model.rk4_step(torch.tensor(S[:-1], dtype=torch.float64), torch.tensor(flight.U[:-1]),
                              torch.tensor(theta_pinn, dtype=torch.float64), flight.dt, cfg.rk4_substeps).numpy()
    r = S[1:] - pred  # (N-1, 12) one-step equation error of the reconstruction
    steps = fitter.prob.L if cfg.window is not None else int(round(1.0 / flight.dt))
    ch = fitter.prob.ch
    drift = np.sqrt(np.mean(r[:, ch] ** 2, axis=0)) * math.sqrt(steps)
    fin = np.isfinite(Y)
    fit_res = np.where(fin, S[:, ch] - np.where(fin, Y, 0.0), 0.0)
    sig_hat = np.sqrt(np.sum(fit_res**2, axis=0) / np.maximum(fin.sum(axis=0) - 1, 1))
    data_ratio = sig_hat / sig_train
    finite_pinn = bool(np.all(np.isfinite(theta_pinn)) and np.all(theta_pinn > 0) and np.all(np.isfinite(S)))

    # output-error refinement (and the covariance)
    t_oe = time.perf_counter()
    theta, cov, oe, oe_msg = theta_pinn.copy(), None, None, ""
    polish = cfg.polish_iters > 0 and cfg.gamma > 0
    quantum = input_quantum(flight.U) if cfg.input_quantum is None else float(cfg.input_quantum)
    if finite_pinn and cfg.gamma > 0 and (polish or cfg.covariance):
        try:
            oe = output_error_refine(
                model, Y, ch, flight.U, flight.dt, theta_pinn, S, segment=cfg.cov_segment or flight.duration,
                sigma=sig_train, sigma_min=sig_min, free=_free_groups(prior.known), bounds=_group_bounds(prior),
                iters=cfg.polish_iters if polish else 3, substeps=cfg.rk4_substeps, hold_theta=not polish,
                block=cfg.cov_block, quantum=quantum)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError) as e:
            oe_msg = f"output-error refinement failed ({type(e).__name__}: {e})"
            warnings.append(oe_msg)
        if oe is not None:
            if polish and np.all(np.isfinite(oe.theta)) and np.all(oe.theta > 0):
                theta = oe.theta.copy()
            if cfg.covariance and np.all(np.isfinite(oe.cov)):
                cov = oe.cov.copy()
                if not polish:
                    # the PINN's estimate is not the output-error optimum: its distance to it is part of its error
                    cov = cov + np.outer(oe.step, oe.step)
            elif cfg.covariance:
                warnings.append("covariance not finite")
    stage_t = {**stage_t, "output_error": time.perf_counter() - t_oe}

    finite = bool(np.all(np.isfinite(theta)) and np.all(theta > 0) and np.all(np.isfinite(S)))
    reasons = []
    if diverged:
        reasons.append(diverged)
    if not lb_ok:
        reasons.append(lb_msg)
    if fitter.stopped_early:
        reasons.append(f"time limit {cfg.time_limit_s} s reached before training finished")
    if cfg.gamma == 0:
        reasons.append("gamma = 0: no physics, the groups are the initial guess")
    if oe_msg:
        reasons.append(oe_msg)
    if oe is not None:
        if polish and not oe.converged:
            reasons.append(oe.message)
        if oe.gap_rms is not None and oe.gap_rms > GAP_TOL:
            reasons.append(f"the model does not explain the data: the state jumps between the {oe.n_segments} "
                           f"output-error segments are {oe.gap_rms:.1f} x their expected size (> {GAP_TOL:g})")
        judged = sig_train <= sig0 * (1 + 1e-9)  # channels whose stated noise is a usable white-noise level
        mis = oe.residual_rms / sig0
        bad = [f"{c} {q:.2f}x" for c, q, j in zip(chans, mis, judged) if j and q > MISFIT_TOL]
        if bad:
            reasons.append("the model does not fit the data: output-error residuals above the stated noise on "
                           + ", ".join(bad) + f" (> {MISFIT_TOL:g}x)")
        if not polish and oe.step_over_std > 1.0:
            reasons.append(f"the PINN's estimate lies {oe.step_over_std:.1f} std from the output-error optimum "
                           "(no refinement: polish_iters=0)")
    if not polish:
        physics_ok = bool(np.all(drift <= 0.5 * sig_train))
        if not physics_ok:
            worst = int(np.argmax(drift / sig_train))
            reasons.append(f"physics residual above noise level: implied drift of {chans[worst]} over a window "
                           f"{drift[worst]:.3g} > 0.5 sigma ({0.5 * sig_train[worst]:.3g})")
        if not bool(np.all(data_ratio <= 1.5)):
            worst = int(np.argmax(data_ratio))
            reasons.append(f"data residual of {chans[worst]} is {data_ratio[worst]:.2f} x its noise sigma")
    if not finite:
        reasons.append("non-finite estimate")
    status = "converged" if not reasons else "not_converged"
    if status == "converged":
        message = f"converged: {oe.message if (oe is not None and polish) else lb_msg}"
        if oe is not None and oe.gap_rms is not None:
            message += f"; segment junction gaps {oe.gap_rms:.2f} x expected"
    else:
        message = "; ".join(reasons)
    if status == "not_converged" and not finite:
        status = "failed"
    if oe is not None:
        ratio = oe.sigma / sig0
        hi = [f"{c} {a:.3g} (stated {b:.3g})" for c, a, b, q in zip(chans, oe.sigma, sig0, ratio) if q > 3.0]
        if hi:
            warnings.append("residuals of " + ", ".join(hi) + " exceed the stated noise > 3x (smooth, filtered or "
                            "mis-stated channels): the residual level is used")
        corr = [f"{c} ({t:.1f})" for c, t in zip(chans, oe.tau) if t > 3.0]
        if corr:
            warnings.append("autocorrelated residuals (variance inflation factor) on " + ", ".join(corr)
                            + ": their weight and information are reduced accordingly")
    elapsed = time.perf_counter() - t_all
    oe_diag: dict[str, Any] = {}
    if oe is not None:
        oe_diag = {
            "theta": oe.theta.tolist(), "converged": oe.converged, "message": oe.message,
            "iterations": oe.iterations, "history": np.asarray(oe.history), "segments": oe.n_segments,
            "segment_s": cfg.cov_segment or flight.duration, "sigma": oe.sigma.tolist(),
            "autocorr_factor": oe.tau.tolist(), "last_step": oe.step.tolist(), "step_over_std": oe.step_over_std,
            "junction_gap_rms": oe.gap_rms, "input_quantum": oe.quantum,
            "residual_over_stated_sigma": (oe.residual_rms / sig0).tolist(),
            "std_parts": oe.parts, "applied": bool(polish),
        }
    diagnostics = {
        "history": {k: np.asarray(v) for k, v in fitter.history.items()},
        "history_columns": ["iteration", "total", "data", "physics", "continuity", "gamma"],
        "final_losses": final,
        "timing_s": {**stage_t, "total": elapsed},
        "device": str(device),
        "torch_threads": cfg.num_threads if cfg.num_threads is not None else old_threads,
        "n_windows": fitter.prob.nw,
        "window_samples": fitter.prob.L,
        "channels": list(chans),
        "sigma": sig0.tolist(),
        "sigma_stated": sig_meta.tolist(),
        "sigma_train": sig_train.tolist(),
        "residual_sigma": sig_hat.tolist(),
        "data_residual_over_sigma": data_ratio.tolist(),
        "physics_drift_per_window": drift.tolist(),
        "theta_init": theta0.tolist(),
        "theta_pinn": theta_pinn.tolist(),
        "init_source": init_source,
        "lbfgs": lb_msg,
        "holdout_mse": holdout,
        "trained": fitter.names,
        "output_error": oe_diag,
        "covariance_method": (
            f"output-error Gauss-Newton at the {'refined' if polish else 'PINN'} estimate: free initial state per "
            f"{cfg.cov_segment or flight.duration:g} s segment (Schur complement), per-channel noise from the "
            "residuals with an autocorrelation (effective sample size) factor, inflated where the block-score "
            f"(sandwich, {cfg.cov_block:g} s blocks) estimate is larger, plus command rounding (quantum "
            f"{quantum:.3g})" + ("" if polish else "; plus the step to the output-error optimum")),
    }
    return make_result(METHOD, flight, theta, cov, S, known=prior.known, status=status, message=message,
                       diagnostics=diagnostics, warnings=warnings, elapsed_s=elapsed, config=cfg.to_dict(),
                       gravity=model.gravity)


# ---------------------------------------------------------------------------------------------------- search
DEFAULT_SPACE: dict[str, Any] = {
    "window": [0.5, 0.75, 1.0],
    "hidden": [16, 32, 48],
    "layers": [2, 3],
    "lr": ("log", 1.0e-3, 1.0e-2),
    "physics_weight": ("log", 1.0e3, 1.0e5),
    "gamma": [0.5, 1.0],
}
"""Default random-search space: a list is a set of choices, ``("log", lo, hi)`` log-uniform, ``("uniform", lo,
hi)`` uniform, ``("int", lo, hi)`` integers in [lo, hi]."""


@dataclass(frozen=True)
class RandomSearchResult:
    """Trials of :func:`random_search`: ``trials`` rows ``{"config": {...changed fields}, "score": float,
    "status": str, "elapsed_s": float}``; ``best`` the refitted (or best trial's) result and its config."""

    best_config: PINNConfig
    best: IdentificationResult
    trials: tuple[dict[str, Any], ...] = field(default_factory=tuple)


def _sample(spec: Any, rng: np.random.Generator, name: str) -> Any:
    if isinstance(spec, (list, tuple)) and spec and spec[0] in ("log", "uniform", "int") and len(spec) == 3:
        kind, lo, hi = spec
        if kind == "log":
            return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
        if kind == "uniform":
            return float(rng.uniform(lo, hi))
        return int(rng.integers(int(lo), int(hi) + 1))
    if isinstance(spec, (list, tuple)) and len(spec) > 0:
        v = spec[int(rng.integers(len(spec)))]
        return v.item() if isinstance(v, np.generic) else v
    raise ConfigError(f"random_search space[{name!r}]: need a non-empty list of choices or ('log'|'uniform'|'int', "
                      f"lo, hi), got {spec!r}")


def random_search(flight: Flight, n_trials: int, space: Mapping[str, Any] | None = None, seed: int = 0, *,
                  known: Mapping[str, float] | None = None, initial: Mapping[str, float] | None = None,
                  bounds: Mapping[str, tuple[float, float]] | None = None, base: PINNConfig | None = None,
                  holdout: float = 0.1, refit: bool = True) -> RandomSearchResult:
    """The paper's random search over hyper-parameters (Section 4.1).

    Each trial draws the fields of ``space`` (default :data:`DEFAULT_SPACE`) with ``numpy.random.default_rng(seed)``
    (trial ``i`` also uses network seed ``seed + i``), fits with ``holdout`` of the samples left out of the data
    term, and is scored by the sigma-normalised MSE at the held-out samples (lower is better; a trial that is not
    converged is ranked after every converged one). The best configuration is refitted on all the data when
    ``refit`` is True. The truth is never used.
    """
    if isinstance(n_trials, bool) or not isinstance(n_trials, int) or n_trials < 1:
        raise ConfigError(f"random_search n_trials must be an integer >= 1, got {n_trials!r}")
    space = dict(DEFAULT_SPACE if space is None else space)
    base = base or PINNConfig()
    check_names(space.keys(), [f.name for f in fields(PINNConfig)], what="random-search space field")
    rng = np.random.default_rng(seed)
    trials: list[dict[str, Any]] = []
    best_key, best_cfg, best_res = None, None, None
    for i in range(n_trials):
        changes = {k: _sample(v, rng, k) for k, v in space.items()}
        cfg = base.with_(**changes, holdout=holdout, seed=int(seed) + i)
        res = fit(flight, known=known, bounds=bounds, initial=initial, config=cfg)
        score = res.diagnostics.get("holdout_mse")
        score = float("inf") if score is None or not math.isfinite(score) else float(score)
        trials.append({"config": changes, "score": score, "status": res.status, "elapsed_s": res.elapsed_s,
                       "theta": res.theta.tolist()})
        key = (0 if res.converged else 1, score)
        if best_key is None or key < best_key:
            best_key, best_cfg, best_res = key, cfg, res
    if best_cfg is None or best_res is None:  # unreachable: n_trials >= 1 was checked
        raise IdentificationError("random_search ran no trial")
    final_cfg = best_cfg.with_(holdout=0.0)
    if refit:
        best_res = fit(flight, known=known, bounds=bounds, initial=initial, config=final_cfg)
    return RandomSearchResult(best_config=final_cfg, best=best_res, trials=tuple(trials))


__all__ = [
    "DEFAULT_SPACE", "GAP_TOL", "MISFIT_TOL", "OutputErrorFit", "PINNConfig", "RandomSearchResult", "fit",
    "input_quantum", "one_step_jacobians", "output_error_covariance", "output_error_refine", "random_search",
    "step_jacobians",
]
