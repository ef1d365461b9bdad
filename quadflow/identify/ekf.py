"""Extended Kalman filter identification (paper Section 3.1, eqs. 10-14; DESIGN.md §3).

The filter runs on an *augmented* state ``x = [s, z]`` (shape (12 + p,)): the 12 model states ``s``
(:data:`quadflow.model.STATE_NAMES`, world z-up / body FLU, SI units) and ``p`` unknown parameters as random walks,
estimated as logarithms ``z = log(param)`` so that they stay positive by construction.

What is estimated
-----------------
- **Anchored (the paper's case)**: when the known parameters determine every physical parameter (m and d known,
  :func:`quadflow.identify.base.determined`), ``z`` holds the logs of the unknown physical parameters (with m, d
  known: Jx, Jy, Jz, b, k, a 17-state filter). The groups follow exactly: ``log(theta) = L_u z + L_k log(known)``
  with the constant exponent matrix of :data:`quadflow.params.GROUP_NAMES` (``theta = b/m, d b/Jx, ...``).
- **No anchors**: ``z`` holds the logs of the five identifiable groups (17 states too); physical parameters are
  reported only where the anchors determine them (``make_result`` applies the identifiability rules).

Default anchors: ``known`` if given; else ``flight.meta.known_params``; else, for a simulation with
``meta.true_params``, m and d from the truth as in the paper (the result message says so).

Transition and Jacobians
------------------------
``s_{k+1} = F(s_k, u_k, theta(z_k))`` with the command ``u_k`` held over ``[t_k, t_k + dt)``. ``F`` is one classical
RK4 step of :meth:`quadflow.model.QuadModel.f` (default) or the paper's first-order (explicit Euler) step
(``EKFConfig(discretization="euler")``). The transition Jacobian ``Phi = dF/dx`` (n, n) is *exact*: the analytic
``A = df/ds`` and ``G = df/dtheta`` of :meth:`QuadModel.jacobians` are chained through the four RK4 stages
(``dk_i/dx = A_i (E + c_i h dk_{i-1}/dx) + G_i dtheta/dz``) - no finite differences anywhere in the loop.
First-order Euler at 100 Hz biases the estimates (its local error is O(dt^2) against data from a smooth plant):
on the paper scenario the mean Jy error is 0.42 % (RK4: 0.17 %) at the default process noise, and Jx, Jy, Jz, k are
off by 1.1-1.5 % once the process noise is small enough not to hide it (benchmarks/results/ekf.md; the verdict then
says not_converged through the NIS test), which is why RK4 is the default.

Known limitation: a first-order EKF propagates the mean of the bilinear gyroscopic terms as ``w_i w_j`` instead of
``E[w_i w_j]``; on aggressive flights with 0.01 rad angle noise this biases ``Jz/Jx`` (and so Jz, k) by up to ~0.5 %,
several reported sigma (it vanishes with 0.002 rad noise). On the paper mission the errors are consistent with the
reported sigma (RMS error/sigma <= 1.05). A second-order (Hessian) mean correction would remove it.

Measurement model: the observed channels are states (``h(x) = H x`` with ``H`` a selection matrix, exact and
linear): by default ``x y z phi theta psi`` plus the gyro ``w1 w2 w3`` when the flight measures them. ``R`` is
diagonal from ``flight.meta.noise`` (overrides: ``EKFConfig.meas_noise``). The roll and yaw innovations are
wrapped to [-pi, pi) so that a measured angle that wraps around does not look like a 2 pi jump (the state's
angles stay continuous).

Real logs (``meta.noise_estimated`` True)
-----------------------------------------
A log's "observations" are the autopilot's own state estimates: smooth, so the reader's noise estimate (jitter
of the samples, ~1e-4 m / 1e-4 rad) is far below their error, while the model (no drag, no motor lag, an
approximate thrust curve, wind) is misspecified. With the simulation's settings the filter trusts both to
round-off and diverges within seconds (16.BIN: at 0.94 s). The defaults therefore depend on the flight's kind
(:class:`EKFConfig`; simulations are unchanged):

- channels: every state the log provides (``x y z vx vy vz phi theta psi w1 w2 w3``);
- ``R``: the reader's estimate, floored per block (``r_floor_*``: 1 cm, 2 cm/s, 0.002 rad, 0.01 rad/s);
- ``Q``: from the data - the mean square one-step equation error ``s_{k+1} - F(s_k, u_k, theta_lsq)`` of the
  observed states under the least-squares groups (``process_noise="data"``);
- the initial parameter std is at least the least-squares relative std;
- the NIS check is a band (mean NIS within ``[m / nis_band, m * nis_band]``) instead of the exact chi-square
  test, which assumes known Q and R;
- each group is cross-checked against least squares: a disagreement beyond ``cross_check_sigma`` enlarges the
  reported variance by the squared difference, and beyond ``cross_check_rel`` too it is a reason for
  ``not_converged``;
- the hover thrust fraction ``g / (4 b/m)`` is compared with the autopilot's references (``meta.references``)
  in the message and ``diagnostics["hover_check"]``.

On the shared logs the groups' reported uncertainty is dominated by these model-error terms; b/m (hence the
hover thrust) is the one group that comes out well determined (benchmarks/results/real_logs.json).

Backends
--------
The whole filter loop runs in one compiled function when numba is installed (``backend="auto"`` or ``"numba"``);
otherwise (or with ``backend="numpy"``) a pure-numpy loop that calls :meth:`QuadModel.f` / :meth:`QuadModel.jacobians`
themselves runs the same algorithm. Both give the same estimates to round-off (tests hold them to 1e-9). The
kernel has no dynamics of its own: it compiles :func:`quadflow.model.deriv_into` and
:func:`quadflow.model.jacobians_into`, the one-sample plain-code form of :class:`QuadModel` (the tests hold them
equal to :class:`QuadModel` to 1e-12).
"""

from __future__ import annotations

import hashlib
import math
import time
import types
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import scipy.linalg as sla
from scipy import stats

from .. import model as _model
from ..errors import ConfigError, IdentificationError
from ..flight import Flight
from ..model import OUTPUT_NAMES, STATE_NAMES, QuadModel
from ..params import GROUP_NAMES, PARAM_NAMES, TABLE1, check_names
from .base import (
    LOG_GROUPS,
    IdentificationResult,
    Prior,
    check_flight,
    determined,
    make_result,
    model_for,
    physical_from_groups,
)


def _model_code_key() -> str:
    """Fingerprint (sha256 hex) of the model.py code the kernel compiles: bytecode, constants and names of
    :func:`quadflow.model.deriv_into`, :func:`quadflow.model.jacobians_into` and :data:`quadflow.model.KERNEL_HELPERS`.

    numba keys a cached function on its own source file only ("Cache invalidation fails to recognize changes in
    functions defined in a different file", numba docs on ``cache=True``), so without this key an edit of the
    dynamics in model.py would leave the EKF running the old compiled dynamics from ``__pycache__``.
    """
    h = hashlib.sha256()

    def add(code: types.CodeType) -> None:
        h.update(code.co_code)
        h.update(repr((code.co_names, code.co_varnames)).encode())
        for c in code.co_consts:
            if isinstance(c, types.CodeType):
                add(c)
            else:
                h.update(repr(c).encode())

    for fn in (_model.deriv_into, _model.jacobians_into, *_model.KERNEL_HELPERS):
        add(fn.__code__)
    return h.hexdigest()


try:  # optional accelerator: the same algorithm compiled; pure-numpy fallback below
    import numba as _numba
    import numba.extending  # noqa: F401  (register_jitable)

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - depends on the environment
    _numba = None
    HAVE_NUMBA = False

_ModelKeyedCache: Any = None
if HAVE_NUMBA:
    try:  # numba's on-disk cache, keyed on the model code too (numba.core.caching is not public API)
        from numba.core.caching import FunctionCache as _FunctionCache

        _MODEL_KEY = _model_code_key()

        class _ModelKeyedCache(_FunctionCache):  # type: ignore[no-redef]
            def _index_key(self, sig: Any, codegen: Any) -> Any:
                return (*super()._index_key(sig, codegen), _MODEL_KEY)

    except (ImportError, AttributeError):  # pragma: no cover - other numba versions: compile per process
        _ModelKeyedCache = None


def _jit(fn: Any, inline: str = "never") -> Any:
    """``numba.njit(nogil=True)`` with the on-disk cache keyed on the source file and on the model code
    (:func:`_model_code_key`); without the cache class, no on-disk cache (correct, compiled once per process).
    Without numba: ``fn`` itself."""
    if not HAVE_NUMBA:
        return fn
    disp = _numba.njit(nogil=True, inline=inline)(fn)
    if _ModelKeyedCache is not None:
        disp._cache = _ModelKeyedCache(disp.py_func)  # what njit(cache=True) does, with the model-aware key
    return disp


GYRO_CHANNELS: tuple[str, ...] = ("w1", "w2", "w3")
_WRAP_CHANNELS = ("phi", "psi")  # angles a log reports in [-pi, pi)
_TWO_PI = 2.0 * math.pi


# ====================================================================================================== config
@dataclass(frozen=True)
class EKFConfig:
    """Settings of the EKF identifier (frozen; unknown keywords are errors).

    Process noise is continuous-time white noise, given as a standard deviation per square-root second on each
    state block; the per-step covariance is ``Q = diag(q**2) * dt``.

    Attributes
    ----------
    discretization
        "rk4" (default: one classical RK4 step per sample, Jacobian exact through the stages) or "euler" (the
        paper's first-order step; biased at 100 Hz, kept for comparison).
    channels
        Observed state channels; None: chosen by the flight's kind. Simulation (``meta.noise_estimated`` False):
        ``x y z phi theta psi`` plus ``w1 w2 w3`` where the flight measures them. Log (noise estimated): every
        state the flight provides (``x y z vx vy vz phi theta psi w1 w2 w3`` where available: the autopilot's
        estimates, or a measurement of the same name).
    meas_noise
        Measurement noise sigma per channel (channel unit), overriding ``flight.meta.noise`` (used as given, no
        floor).
    r_floor_pos, r_floor_vel, r_floor_att, r_floor_rate
        Logs only (``meta.noise_estimated``): floors of the measurement sigma [m, m/s, rad, rad/s]. The reader's
        noise estimate measures the sample-to-sample jitter of the autopilot's *smoothed* state estimate
        (1e-4 m, 1e-4 rad on 16.BIN), not its error as a measurement of the state; used as R it makes the
        filter trust the log to round-off and the innovation covariance loses positive definiteness within a
        second. Defaults 0.01 m, 0.02 m/s, 0.002 rad, 0.01 rad/s (centimetre / 0.1 degree level). Simulations
        keep ``meta.noise`` as the truth.
    process_noise
        "auto" (default): "fixed" for simulations, "data" for logs. "fixed": the constant densities
        ``q_pos .. q_rate`` below. "data": the per-step process noise of each state is the mean square of the
        one-step equation error ``s_{k+1} - F(s_k, u_k, theta_0)`` of the observed states under the initial
        guess ``theta_0`` (the least-squares groups), times ``q_data_scale**2``: on a log the model error
        (drag, motor lag, thrust curve, wind, the autopilot's own filtering) dominates and this measures it
        where it occurs. Needs all 12 states in the flight; otherwise the fixed densities times
        ``q_log_fallback`` are used and a warning says so.
    q_data_scale
        Multiplier of the data-derived process-noise standard deviations.
    q_log_fallback
        Multiplier of the fixed densities for a log that lacks some states (process_noise "data" impossible).
    q_pos, q_vel, q_att, q_rate
        Process-noise densities of position [m/sqrt(s)], velocity [m/s/sqrt(s)], Euler angles [rad/sqrt(s)] and
        body rates [rad/s/sqrt(s)]. They stand for model error (unmodelled forces and torques, discretisation and
        linearisation error). Defaults: ``q_vel = q_rate = 1e-3``, a white acceleration of about 0.01 m/s^2
        (rad/s^2) RMS over the 50 Hz band of 100 Hz data; position and angle only integrate velocity and rate
        (1e-4). Chosen as the *smallest* density for which the parameter errors stay consistent with the
        reported sigma (normalised-error RMS <= 1) on model-exact simulations held out from the benchmark
        (seeds 100-109 of the paper mission): 1e-4 makes the filter over-confident (error/sigma RMS 1.4-2.6,
        linearisation error), 1e-2 wastes information (errors ~2x larger). Real logs (wind, drag, motor lag)
        need larger values: the NIS check says when they are too small.
    q_param
        Random-walk density of the log-parameters [1/sqrt(s)]. The physical parameters are constant over a
        mission; the random walk only keeps the filter from becoming over-confident through linearisation
        error. 1e-4 allows a 0.04 % drift over 15 s, well below what 15 s of data determine.
    initial_rel_std
        Relative standard deviation of the initial parameter guess (std of the log-parameter), default 0.3 (30 %).
    vel_std0, rate_std0
        Initial standard deviation of velocities [m/s] and body rates [rad/s] (estimated from the first
        measurements).
    init_window
        Duration [s] of the start of the record used to initialise velocities and rates (a straight-line fit).
    use_lsq
        Take the initial parameter guess from the least-squares baseline (:mod:`quadflow.identify.lsq`) where
        ``initial`` does not give it; fall back to ``nominal`` if that is unavailable or fails.
    nominal
        Fallback initial guess (physical names or group names); None: the paper's Table 1 groups with ``b/m``
        replaced by the hover value ``g / mean(sum u_i^2)`` of the flight.
    smoother
        Run a Rauch-Tung-Striebel smoother after the filter (offline use): the reported states are smoothed.
        The parameter estimate is the final filtered one, which is also the smoothed estimate at the last
        sample (for constant parameters the smoothed parameter trajectory is flat at that value).
    backend
        "auto" (numba when installed, else numpy), "numba" or "numpy".
    small_angle
        Use the model's small-angle kinematics (M = I).
    nis_alpha
        Significance level of the two-sided chi-square test of the mean NIS.
    conv_max_rel_std
        Converged only if every estimated parameter's final relative std is below this.
    conv_shrink
        ... and has shrunk below this fraction of its initial std (the data informed it).
    conv_tail
        Fraction of the record at the end whose parameter trajectory must be stable.
    conv_drift_sigma
        Stable: over the tail, ``|z(t) - z_final| <= conv_drift_sigma * std(t)`` for every parameter.
    require_nis
        Converged only if the NIS is consistent (chi-square test).
    nis_band
        Logs (noise estimated): the chi-square test of the mean NIS assumes R and Q are known, which they are
        not; the check is then that the mean NIS per channel lies in ``[1/nis_band, nis_band]`` (a gross
        consistency check: a filter that tracks the data with honest Q and R sits near 1).
    cross_check_sigma
        Logs: each group's EKF estimate is compared with the least-squares estimate (when that was the
        initial guess); a difference larger than ``cross_check_sigma`` combined standard deviations (log
        scale) means the two methods see the misspecified model differently: the result is ``not_converged``
        with that reason and the group's reported variance is enlarged by the squared difference (a
        systematic-error term), so no over-confident number is printed.
    cross_check_rel
        ... a difference beyond ``cross_check_sigma`` but below this relative size (default 5 %) only enlarges
        the variance; it is not a reason for ``not_converged`` (two methods on a misspecified model differ by
        a percent or so even for the best-determined group, b/m, whose reported sigma is ~0.1 %).
    whiteness_correction
        Logs: the filter's parameter covariance assumes white innovations; on a log they are strongly
        correlated (lag-1 autocorrelation 0.4-1.0 on the shared logs, ~0 on simulations), so each step carries
        less information than the filter counts. True: each group's reported variance (and the std of its
        trajectory) is multiplied by the AR(1) effective-sample-size factor ``(1 + rho) / (1 - rho)`` of the
        innovations that carry it (velocities for b/m, the axis' rate for the torque groups; rho clipped to
        [0, 0.99]); ``diagnostics["whiteness"]`` lists rho per channel.
    hover_tolerance
        Logs: relative difference of the identified hover thrust fraction from the autopilot's references
        (``meta.references``: MOT_THST_HOVER, CTUN.ThH, ThrOut, MPC_THR_HOVER, ...) above which a warning says
        none of them agrees. Always reported in ``diagnostics["hover_check"]`` and the message.
    """

    discretization: str = "rk4"
    channels: tuple[str, ...] | None = None
    meas_noise: Mapping[str, float] = field(default_factory=dict)
    q_pos: float = 1e-4
    q_vel: float = 1e-3
    q_att: float = 1e-4
    q_rate: float = 1e-3
    q_param: float = 1e-4
    initial_rel_std: float = 0.3
    vel_std0: float = 0.5
    rate_std0: float = 0.5
    init_window: float = 0.1
    use_lsq: bool = True
    nominal: Mapping[str, float] | None = None
    smoother: bool = False
    backend: str = "auto"
    small_angle: bool = False
    nis_alpha: float = 0.01
    conv_max_rel_std: float = 0.1
    conv_shrink: float = 0.5
    conv_tail: float = 0.2
    conv_drift_sigma: float = 4.0
    require_nis: bool = True
    r_floor_pos: float = 0.01
    r_floor_vel: float = 0.02
    r_floor_att: float = 0.002
    r_floor_rate: float = 0.01
    process_noise: str = "auto"
    q_data_scale: float = 1.0
    q_log_fallback: float = 30.0
    nis_band: float = 3.0
    cross_check_sigma: float = 3.0
    cross_check_rel: float = 0.05
    hover_tolerance: float = 0.15
    whiteness_correction: bool = True

    def __post_init__(self) -> None:
        if self.discretization not in ("rk4", "euler"):
            raise ConfigError(f"EKFConfig.discretization must be 'rk4' or 'euler', got {self.discretization!r}")
        if self.backend not in ("auto", "numba", "numpy"):
            raise ConfigError(f"EKFConfig.backend must be 'auto', 'numba' or 'numpy', got {self.backend!r}")
        if self.backend == "numba" and not HAVE_NUMBA:
            raise ConfigError("EKFConfig.backend='numba' but numba is not installed (pip install numba), "
                              "or use backend='auto'/'numpy'")
        if self.channels is not None:
            ch = tuple(self.channels)
            check_names(ch, STATE_NAMES, what="EKF channel")
            if len(ch) == 0 or len(set(ch)) != len(ch):
                raise ConfigError(f"EKFConfig.channels must be distinct state names, got {ch}")
            object.__setattr__(self, "channels", ch)
        check_names(self.meas_noise.keys(), STATE_NAMES, what="EKFConfig.meas_noise channel")
        for k, v in self.meas_noise.items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"EKFConfig.meas_noise[{k!r}] must be a finite number > 0, got {v!r}")
        object.__setattr__(self, "meas_noise", dict(self.meas_noise))
        for name in ("q_pos", "q_vel", "q_att", "q_rate", "q_param"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"EKFConfig.{name} must be a finite number >= 0, got {v!r}")
        if self.process_noise not in ("auto", "fixed", "data"):
            raise ConfigError(f"EKFConfig.process_noise must be 'auto', 'fixed' or 'data', got {self.process_noise!r}")
        for name in ("r_floor_pos", "r_floor_vel", "r_floor_att", "r_floor_rate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"EKFConfig.{name} must be a finite number >= 0, got {v!r}")
        if not (isinstance(self.nis_band, (int, float)) and math.isfinite(self.nis_band) and self.nis_band > 1):
            raise ConfigError(f"EKFConfig.nis_band must be a finite number > 1, got {self.nis_band!r}")
        for name in ("initial_rel_std", "vel_std0", "rate_std0", "init_window", "conv_max_rel_std",
                     "conv_drift_sigma", "q_data_scale", "q_log_fallback", "cross_check_sigma",
                     "cross_check_rel", "hover_tolerance"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"EKFConfig.{name} must be a finite number > 0, got {v!r}")
        for name in ("nis_alpha", "conv_shrink", "conv_tail"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v < 1):
                raise ConfigError(f"EKFConfig.{name} must lie in (0, 1), got {v!r}")
        if self.nominal is not None:
            check_names(self.nominal.keys(), PARAM_NAMES + GROUP_NAMES, what="EKFConfig.nominal parameter")
            for k, v in self.nominal.items():
                if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                    raise ConfigError(f"EKFConfig.nominal[{k!r}] must be a finite number > 0, got {v!r}")
            object.__setattr__(self, "nominal", dict(self.nominal))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"] = None if self.channels is None else list(self.channels)
        return d


# ====================================================================================================== spec
@dataclass(frozen=True)
class AugmentedSpec:
    """What the augmented filter estimates (derived from the anchors; immutable).

    Attributes
    ----------
    names
        Names of the estimated log-quantities, ``p`` entries (physical names or group names).
    physical
        True when ``names`` are physical parameters (anchored case), False for groups.
    Lu
        (5, p) exponents: ``log(theta) = Lu @ z + c``.
    c
        (5,) constant part from the known anchors.
    known
        The anchors.
    """

    names: tuple[str, ...]
    physical: bool
    Lu: np.ndarray
    c: np.ndarray
    known: Mapping[str, float]

    @classmethod
    def build(cls, known: Mapping[str, float]) -> AugmentedSpec:
        det = determined(known)
        if all(det.values()):
            unk = tuple(p for p in PARAM_NAMES if p not in known)
            if not unk:
                raise ConfigError("every parameter is given as known: there is nothing for the EKF to estimate")
            ui = [PARAM_NAMES.index(p) for p in unk]
            ki = [PARAM_NAMES.index(p) for p in PARAM_NAMES if p in known]
            Lu = LOG_GROUPS[:, ui].copy()
            c = LOG_GROUPS[:, ki] @ np.log([float(known[p]) for p in PARAM_NAMES if p in known])
            return cls(unk, True, np.ascontiguousarray(Lu), np.ascontiguousarray(c), dict(known))
        return cls(GROUP_NAMES, False, np.eye(5), np.zeros(5), dict(known))

    @property
    def n_par(self) -> int:
        return len(self.names)

    def theta(self, z: np.ndarray) -> np.ndarray:
        """Groups (5,) from the log-parameters ``z`` (p,)."""
        return np.exp(self.Lu @ z + self.c)


# ====================================================================================================== numba kernel
# The dynamics are model.py's own plain-code functions (deriv_into, jacobians_into and the helpers they call),
# compiled here: the kernel has no copy of the equations. tests/test_ekf.py holds _k_fjac equal to QuadModel.
if HAVE_NUMBA:
    for _helper in _model.KERNEL_HELPERS:  # let compiled code call model.py's plain helpers
        _numba.extending.register_jitable(_helper)
# inlined into _k_fjac at numba IR level: measurably faster than two compiled calls per RK4 stage
_k_deriv = _jit(_model.deriv_into, inline="always")
_k_jacobians = _jit(_model.jacobians_into, inline="always")


@_jit
def _k_fjac(s, u, th, mix, gravity, small_angle, fo, A, G):  # pragma: no cover - compiled
    """``fo = f(s, u, th)`` (12,), ``A = df/ds`` (12, 12), ``G = df/dth`` (12, 5) of ONE sample (model.py's code)."""
    _k_deriv(fo, s, u, th, mix, small_angle, gravity)
    _k_jacobians(A, G, s, u, th, mix, small_angle)


@_jit
def _k_transition(x, u, Lu, cvec, mix, dt, gravity, small_angle, rk4, xn, Phi):  # pragma: no cover - compiled
    """Augmented transition: xn = F(x), Phi = dF/dx (exact)."""
    n = x.shape[0]
    npar = n - 12
    th = np.empty(5)
    for i in range(5):
        acc = cvec[i]
        for j in range(npar):
            acc += Lu[i, j] * x[12 + j]
        th[i] = math.exp(acc)
    Gz = np.empty((5, npar))
    for i in range(5):
        for j in range(npar):
            Gz[i, j] = th[i] * Lu[i, j]
    s = x[:12].copy()
    fo = np.empty(12)
    A = np.empty((12, 12))
    G = np.empty((12, 5))
    GG = np.empty((12, npar))
    Phi[:, :] = 0.0
    for i in range(n):
        Phi[i, i] = 1.0
    if not rk4:
        _k_fjac(s, u, th, mix, gravity, small_angle, fo, A, G)
        _k_mm(G, Gz, GG)
        for i in range(12):
            xn[i] = s[i] + dt * fo[i]
            for j in range(12):
                Phi[i, j] += dt * A[i, j]
            for j in range(npar):
                Phi[i, 12 + j] = dt * GG[i, j]
        for j in range(npar):
            xn[12 + j] = x[12 + j]
        return
    h = dt
    ksum = np.zeros(12)
    Dsum = np.zeros((12, n))
    Dprev = np.zeros((12, n))
    Ds = np.zeros((12, n))
    st = s.copy()
    coef = (0.0, 0.5, 0.5, 1.0)
    wgt = (1.0, 2.0, 2.0, 1.0)
    kprev = np.zeros(12)
    for stage in range(4):
        cst = coef[stage]
        if stage > 0:
            for i in range(12):
                st[i] = s[i] + cst * h * kprev[i]
            # dS/dx = E + c h Dprev
            for i in range(12):
                for j in range(n):
                    Ds[i, j] = cst * h * Dprev[i, j]
                Ds[i, i] += 1.0
        _k_fjac(st, u, th, mix, gravity, small_angle, fo, A, G)
        _k_mm(G, Gz, GG)
        if stage == 0:
            for i in range(12):
                for j in range(12):
                    Dprev[i, j] = A[i, j]
                for j in range(npar):
                    Dprev[i, 12 + j] = GG[i, j]
        else:
            _k_mm(A, Ds, Dprev)  # Ds was built from the previous Dprev above
            for i in range(12):
                for j in range(npar):
                    Dprev[i, 12 + j] += GG[i, j]
        w = wgt[stage]
        for i in range(12):
            kprev[i] = fo[i]
            ksum[i] += w * fo[i]
            for j in range(n):
                Dsum[i, j] += w * Dprev[i, j]
    for i in range(12):
        xn[i] = s[i] + (h / 6.0) * ksum[i]
        for j in range(n):
            Phi[i, j] += (h / 6.0) * Dsum[i, j]
    for j in range(npar):
        xn[12 + j] = x[12 + j]


@_jit
def _k_mm(A, B, C):  # pragma: no cover - compiled
    """C = A @ B (plain loops: small matrices, and much faster to compile than numba's BLAS binding)."""
    n, r = A.shape
    c = B.shape[1]
    for i in range(n):
        for j in range(c):
            acc = 0.0
            for k in range(r):
                acc += A[i, k] * B[k, j]
            C[i, j] = acc


@_jit
def _k_mmt(A, B, C):  # pragma: no cover - compiled
    """C = A @ B.T."""
    n, r = A.shape
    c = B.shape[0]
    for i in range(n):
        for j in range(c):
            acc = 0.0
            for k in range(r):
                acc += A[i, k] * B[j, k]
            C[i, j] = acc


@_jit
def _k_chol(S, L):  # pragma: no cover - compiled
    """Cholesky S = L L' (lower); returns False if S is not positive definite."""
    m = S.shape[0]
    L[:, :] = 0.0
    for j in range(m):
        acc = S[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if not (acc > 0.0):
            return False
        L[j, j] = math.sqrt(acc)
        for i in range(j + 1, m):
            acc = S[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / L[j, j]
    return True


@_jit
def _k_cho_solve(L, B, X):  # pragma: no cover - compiled
    """Solve (L L') X = B for X (B, X: (m, r))."""
    m = L.shape[0]
    r = B.shape[1]
    for c in range(r):
        for i in range(m):  # forward
            acc = B[i, c]
            for k in range(i):
                acc -= L[i, k] * X[k, c]
            X[i, c] = acc / L[i, i]
        for i in range(m - 1, -1, -1):  # backward
            acc = X[i, c]
            for k in range(i + 1, m):
                acc -= L[k, i] * X[k, c]
            X[i, c] = acc / L[i, i]


@_jit
def _k_filter(Y, U, obs, wrap, Rd, x0, P0, Qd, Lu, cvec, mix, dt, gravity, small_angle, rk4, store,
              X, Pdiag, Nu, NIS, Xp, Pp, Pf, Phis, Plast):  # pragma: no cover - compiled
    """The whole EKF loop; returns (step where it failed or 0, failure code, log-likelihood)."""
    N = Y.shape[0]
    n = x0.shape[0]
    m = obs.shape[0]
    x = x0.copy()
    P = P0.copy()
    xn = np.empty(n)
    Phi = np.empty((n, n))
    S = np.empty((m, m))
    L = np.empty((m, m))
    HP = np.empty((m, n))
    T1 = np.empty((n, n))
    Pn = np.empty((n, n))
    Pn2 = np.empty((n, n))
    Kt = np.empty((m, n))
    nu = np.empty(m)
    nu2 = np.empty((m, 1))
    sol = np.empty((m, 1))
    loglik = 0.0
    c2pi = m * math.log(2.0 * math.pi)
    X[0] = x
    for i in range(n):
        Pdiag[0, i] = P[i, i]
    if store:
        Xp[0] = x
        Pp[0] = P
        Pf[0] = P
    for k in range(1, N):
        _k_transition(x, U[k - 1], Lu, cvec, mix, dt, gravity, small_angle, rk4, xn, Phi)
        _k_mm(Phi, P, T1)
        _k_mmt(T1, Phi, Pn)
        for i in range(n):
            Pn[i, i] += Qd[i]
        if store:
            Phis[k - 1] = Phi
            Xp[k] = xn
            Pp[k] = Pn
        # update: H selects the observed states
        for a in range(m):
            ia = obs[a]
            v = Y[k, a] - xn[ia]
            if wrap[a]:
                v = (v + math.pi) % (2.0 * math.pi) - math.pi
            nu[a] = v
            for b in range(m):
                S[a, b] = Pn[ia, obs[b]]
            S[a, a] += Rd[a]
            for i in range(n):
                HP[a, i] = Pn[ia, i]
        ok = _k_chol(S, L)
        if not ok:
            return k, 2, loglik
        _k_cho_solve(L, HP, Kt)  # Kt = S^-1 H P = K'
        for a in range(m):
            nu2[a, 0] = nu[a]
        _k_cho_solve(L, nu2, sol)
        nis = 0.0
        logdet = 0.0
        for a in range(m):
            nis += nu[a] * sol[a, 0]
            logdet += 2.0 * math.log(L[a, a])
        NIS[k] = nis
        loglik += -0.5 * (nis + logdet + c2pi)
        for a in range(m):
            Nu[k, a] = nu[a]
        for i in range(n):
            acc = 0.0
            for a in range(m):
                acc += Kt[a, i] * nu[a]
            x[i] = xn[i] + acc
        # Joseph form P = (I - K H) P (I - K H)' + K R K': unlike the short form (I - K H) P it is symmetric
        # positive semidefinite for *any* gain, so round-off in K cannot make P indefinite - which matters here,
        # where the parameter variances shrink by orders of magnitude below those of the state block.
        # With H a selection, (I - K H) Pn = Pn - K (H Pn) and M (I - K H)' = M - (M H') K': the same Joseph
        # form at a third of the cost of forming I - K H.
        for i in range(n):
            for j in range(n):
                acc = Pn[i, j]
                for a in range(m):
                    acc -= Kt[a, i] * HP[a, j]
                T1[i, j] = acc
        for i in range(n):
            for j in range(n):
                acc = T1[i, j]
                for a in range(m):
                    acc += (Kt[a, i] * Rd[a] - T1[i, obs[a]]) * Kt[a, j]
                Pn2[i, j] = acc
        for i in range(n):
            for j in range(i, n):
                v = 0.5 * (Pn2[i, j] + Pn2[j, i])
                P[i, j] = v
                P[j, i] = v
        X[k] = x
        for i in range(n):
            Pdiag[k, i] = P[i, i]
        if store:
            Pf[k] = P
        for i in range(n):
            if not math.isfinite(x[i]):
                return k, 1, loglik
        for i in range(n):
            if not (P[i, i] >= 0.0 and math.isfinite(P[i, i])):
                return k, 3, loglik
    Plast[:, :] = P
    return 0, 0, loglik


# ====================================================================================================== numpy path
def transition_numpy(model: QuadModel, x: np.ndarray, u: np.ndarray, spec: AugmentedSpec, dt: float,
                     discretization: str = "rk4") -> tuple[np.ndarray, np.ndarray]:
    """Augmented transition with :class:`QuadModel` itself: ``(x_next (n,), Phi = dF/dx (n, n))``.

    ``x = [s (12), z (p)]``, command ``u`` (4,) held over the step of ``dt`` [s]. The Jacobian is exact: the
    analytic ``A, G`` of :meth:`QuadModel.jacobians` chained through the RK4 stages (or Euler's one stage).
    """
    n = x.shape[0]
    s = x[:12]
    th = spec.theta(x[12:])
    Gz = th[:, None] * spec.Lu
    Phi = np.eye(n)
    xn = x.copy()
    E = np.eye(12, n)
    if discretization == "euler":
        k1 = model.f(0.0, s, u, th)
        A, G = model.jacobians(s, u, th)
        xn[:12] = s + dt * k1
        Phi[:12, :12] += dt * A
        Phi[:12, 12:] = dt * (G @ Gz)
        return xn, Phi
    h = dt
    ksum = np.zeros(12)
    Dsum = np.zeros((12, n))
    kprev = np.zeros(12)
    Dprev = np.zeros((12, n))
    for stage, (cst, w) in enumerate(((0.0, 1.0), (0.5, 2.0), (0.5, 2.0), (1.0, 1.0))):
        if stage == 0:
            st = s
            Ds = E
        else:
            st = s + cst * h * kprev
            Ds = E + cst * h * Dprev
        k = model.f(0.0, st, u, th)
        A, G = model.jacobians(st, u, th)
        D = A @ Ds
        D[:, 12:] += G @ Gz
        kprev, Dprev = k, D
        ksum += w * k
        Dsum += w * D
    xn[:12] = s + (h / 6.0) * ksum
    Phi[:12, :] += (h / 6.0) * Dsum
    return xn, Phi


def _np_filter(model: QuadModel, spec: AugmentedSpec, Y: np.ndarray, U: np.ndarray, obs: np.ndarray,
               wrap: np.ndarray, Rd: np.ndarray, x0: np.ndarray, P0: np.ndarray, Qd: np.ndarray, dt: float,
               disc: str, store: bool, X: np.ndarray, Pdiag: np.ndarray, Nu: np.ndarray, NIS: np.ndarray,
               Xp: np.ndarray, Pp: np.ndarray, Pf: np.ndarray, Phis: np.ndarray,
               Plast: np.ndarray) -> tuple[int, int, float]:
    """Pure-numpy EKF loop, the same algorithm as :func:`_k_filter` (the reference and the fallback)."""
    N = Y.shape[0]
    n = x0.shape[0]
    m = obs.shape[0]
    x = x0.copy()
    P = P0.copy()
    Rm = np.diag(Rd)
    I = np.eye(n)
    loglik = 0.0
    c2pi = m * math.log(2.0 * math.pi)
    X[0] = x
    Pdiag[0] = np.diag(P)
    if store:
        Xp[0], Pp[0], Pf[0] = x, P, P
    for k in range(1, N):
        xn, Phi = transition_numpy(model, x, U[k - 1], spec, dt, disc)
        Pn = Phi @ P @ Phi.T
        Pn[np.diag_indices(n)] += Qd
        if store:
            Phis[k - 1], Xp[k], Pp[k] = Phi, xn, Pn
        nu = Y[k] - xn[obs]
        nu[wrap] = (nu[wrap] + math.pi) % _TWO_PI - math.pi
        S = Pn[np.ix_(obs, obs)] + Rm
        PHt = Pn[:, obs]
        try:
            cf = sla.cho_factor(S, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            return k, 2, loglik
        K = sla.cho_solve(cf, PHt.T, check_finite=False).T
        sol = sla.cho_solve(cf, nu, check_finite=False)
        nis = float(nu @ sol)
        NIS[k] = nis
        loglik += -0.5 * (nis + 2.0 * float(np.sum(np.log(np.diag(cf[0])))) + c2pi)
        Nu[k] = nu
        x = xn + K @ nu
        # Joseph form (see _k_filter): symmetric positive semidefinite for any gain, robust to round-off in K.
        IKH = I.copy()
        IKH[:, obs] -= K
        P = IKH @ Pn @ IKH.T + (K * Rd) @ K.T
        P = 0.5 * (P + P.T)
        X[k] = x
        Pdiag[k] = np.diag(P)
        if store:
            Pf[k] = P
        if not np.all(np.isfinite(x)):
            return k, 1, loglik
        dP = np.diag(P)
        if not (np.all(dP >= 0.0) and np.all(np.isfinite(dP))):
            return k, 3, loglik
    Plast[:, :] = P
    return 0, 0, loglik


def rts_smoother(Xf: np.ndarray, Pf: np.ndarray, Xp: np.ndarray, Pp: np.ndarray,
                 Phis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel smoother on stored filter output.

    ``Xf, Xp`` (N, n) filtered and predicted states, ``Pf, Pp`` (N, n, n) their covariances, ``Phis`` (N, n, n)
    with ``Phis[k]`` the transition Jacobian from ``t_k`` to ``t_{k+1}``. Returns smoothed ``(Xs, Ps)``.
    """
    N = Xf.shape[0]
    Xs = Xf.copy()
    Ps = Pf.copy()
    for k in range(N - 2, -1, -1):
        cf = sla.cho_factor(Pp[k + 1], lower=True, check_finite=False)
        C = sla.cho_solve(cf, Phis[k] @ Pf[k], check_finite=False).T  # Pf Phi' Pp^-1
        Xs[k] = Xf[k] + C @ (Xs[k + 1] - Xp[k + 1])
        Ps[k] = Pf[k] + C @ (Ps[k + 1] - Pp[k + 1]) @ C.T
    return Xs, Ps


# ====================================================================================================== helpers
def _resolve_known(flight: Flight, known: Mapping[str, float] | None) -> tuple[dict[str, float], str]:
    if known is not None:
        if not known:
            return {}, "no anchors (known={} given): the identifiable groups are estimated"
        return dict(known), "anchors given by the caller"
    if flight.meta.known_params:
        return dict(flight.meta.known_params), "anchors from flight.meta.known_params"
    tp = flight.meta.true_params
    if tp is not None:
        return ({"m": tp.m, "d": tp.d},
                "m and d taken as known from the simulation's true parameters, as in the paper")
    return {}, "no anchors: the identifiable groups are estimated"


def _is_log(flight: Flight) -> bool:
    """A flight whose noise levels were estimated from the data (a log), as opposed to a simulation's known noise."""
    return bool(flight.meta.noise_estimated)


def _channels(flight: Flight, cfg: EKFConfig) -> tuple[str, ...]:
    if cfg.channels is not None:
        return cfg.channels
    meas = set(flight.measurements.columns)
    if _is_log(flight):
        avail = set(flight.available_states()) | meas
        chans = tuple(c for c in STATE_NAMES if c in avail)
        if chans:
            return chans
    return OUTPUT_NAMES + tuple(c for c in GYRO_CHANNELS if c in meas)


def _floor_of(channel: str, cfg: EKFConfig) -> float:
    j = STATE_NAMES.index(channel)
    return (cfg.r_floor_pos, cfg.r_floor_vel, cfg.r_floor_att, cfg.r_floor_rate)[j // 3]


def _meas_sigma(flight: Flight, channels: tuple[str, ...], cfg: EKFConfig) -> tuple[np.ndarray, list[str]]:
    """Measurement sigma (m,) per channel and the channels whose log-estimated sigma was raised to its floor."""
    out, floored = [], []
    log = _is_log(flight)
    for c in channels:
        if c in cfg.meas_noise:
            out.append(float(cfg.meas_noise[c]))
            continue
        v = flight.meta.noise.get(c)
        fl = _floor_of(c, cfg) if log else 0.0
        if (v is None or not (float(v) > 0 and math.isfinite(float(v)))) and not fl > 0:
            raise IdentificationError(
                f"flight {flight.meta.source_file or flight.meta.mission!r}: no positive measurement noise for "
                f"channel {c!r} (meta.noise has {dict(flight.meta.noise)}); give it in "
                f"EKFConfig(meas_noise={{{c!r}: sigma}})")
        v = float(v) if v is not None and math.isfinite(float(v)) else 0.0
        if v < fl:
            floored.append(c)
            v = fl
        out.append(v)
    return np.asarray(out), floored


def _data_process_noise(flight: Flight, model: QuadModel, theta: np.ndarray, cfg: EKFConfig
                        ) -> tuple[np.ndarray | None, dict[str, Any]]:
    """Per-step process-noise variances (12,) from the one-step equation error of the observed states.

    ``r_k = s_{k+1} - F(s_k, u_k, theta)`` over the record (``F`` the filter's own discretisation, angles
    wrapped); the variance of state ``i`` is ``q_data_scale**2 * mean(r_i**2)`` (bias included: a systematic
    misfit is model error too). Returns (None, info) when the flight lacks some of the 12 states.
    """
    avail = set(flight.available_states())
    missing = [c for c in STATE_NAMES if c not in avail]
    if missing:
        return None, {"source": "fixed", "reason": f"states {missing} not in the flight"}
    S = flight.S
    U = flight.U
    dt = flight.dt
    with np.errstate(all="ignore"):
        if cfg.discretization == "rk4":
            Sn = model.rk4_step(S[:-1], U[:-1], theta, dt)
        else:
            Sn = S[:-1] + dt * model.f(0.0, S[:-1], U[:-1], theta)
        r = S[1:] - Sn
    for j in (6, 8):
        r[:, j] = (r[:, j] + math.pi) % _TWO_PI - math.pi
    ok = np.all(np.isfinite(r), axis=1)
    if ok.sum() < 10:
        return None, {"source": "fixed", "reason": "one-step equation error not finite"}
    ms = np.mean(r[ok] ** 2, axis=0)
    qd = np.maximum(cfg.q_data_scale**2 * ms, 1e-16)
    info = {"source": "data", "one_step_rms": dict(zip(STATE_NAMES, np.sqrt(ms).tolist())),
            "one_step_mean": dict(zip(STATE_NAMES, np.mean(r[ok], axis=0).tolist())),
            "density": dict(zip(STATE_NAMES, np.sqrt(qd / dt).tolist()))}
    return qd, info


def _initial_state(Y: np.ndarray, channels: tuple[str, ...], sigma: np.ndarray, dt: float, cfg: EKFConfig
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Initial state (12,) and its std (12,) from the first measurements: observed channels from the first
    sample, velocities and (unobserved) rates from a straight-line fit over ``init_window``."""
    s0 = np.zeros(12)
    sd = np.zeros(12)
    nfit = int(min(max(5, round(cfg.init_window / dt) + 1), Y.shape[0]))
    tt = np.arange(nfit) * dt
    Yw = Y[:nfit].copy()
    ci = {c: i for i, c in enumerate(channels)}
    if "psi" in ci:
        Yw[:, ci["psi"]] = np.unwrap(Yw[:, ci["psi"]])
    slope = np.polyfit(tt, Yw, 1)[0] if nfit >= 2 else np.zeros(Y.shape[1])
    for c, i in ci.items():
        j = STATE_NAMES.index(c)
        s0[j] = Y[0, i]
        sd[j] = sigma[i]
    for a, c in enumerate(("x", "y", "z")):
        j = 3 + a
        if STATE_NAMES[j] in ci:
            s0[j], sd[j] = Y[0, ci[STATE_NAMES[j]]], sigma[ci[STATE_NAMES[j]]]
        elif c in ci:
            s0[j], sd[j] = slope[ci[c]], cfg.vel_std0
        else:
            s0[j], sd[j] = 0.0, cfg.vel_std0
        if STATE_NAMES[a] not in ci:
            sd[a] = 10.0
    for a, c in enumerate(("phi", "theta", "psi")):
        j = 9 + a
        if STATE_NAMES[j] in ci:
            continue
        s0[j] = slope[ci[c]] if c in ci else 0.0  # small-angle: body rates ~ Euler-angle rates
        sd[j] = cfg.rate_std0
        if c not in ci:
            sd[6 + a] = 1.0
    return s0, sd


def _nominal_groups(flight: Flight, cfg: EKFConfig, model: QuadModel) -> np.ndarray:
    th = TABLE1.groups().copy()
    Usum = np.sum(flight.U**2, axis=1)
    if float(np.mean(Usum)) > 0:
        th[0] = model.gravity / float(np.mean(Usum))
    if cfg.nominal:
        from .base import theta_from_prior

        th = theta_from_prior(Prior(known={}, initial=dict(cfg.nominal)), th)
    return th


def _initial_guess(flight: Flight, spec: AugmentedSpec, prior: Prior, cfg: EKFConfig, model: QuadModel
                   ) -> tuple[np.ndarray, str, list[str], tuple[np.ndarray, np.ndarray | None] | None]:
    """Initial log-parameters (p,), where they came from, warnings, and the least-squares (theta, cov) when
    that baseline ran."""
    warnings: list[str] = []
    lsq_out: tuple[np.ndarray, np.ndarray | None] | None = None
    given = set(prior.initial)
    if spec.physical:
        needs_base = not set(spec.names) <= given
    else:
        needs_base = not (set(GROUP_NAMES) <= given)
    base_theta = None
    source = "initial"
    if needs_base and cfg.use_lsq:
        try:
            from . import lsq  # written beside this module; optional at run time

            res = lsq.fit(flight, known=dict(prior.known))
            th = np.asarray(res.theta, dtype=float)
            if th.shape == (5,) and np.all(np.isfinite(th)) and np.all(th > 0):
                base_theta, source = th, "lsq"
                cov = None if res.theta_cov is None else np.asarray(res.theta_cov, dtype=float)
                lsq_out = (th.copy(), cov)
            else:
                warnings.append("least-squares initial guess unusable (non-finite or non-positive groups); "
                                "used the nominal guess")
        except ImportError:
            warnings.append("least-squares baseline not available; initial guess from the nominal parameters")
        except Exception as e:  # the baseline failing must not stop the EKF: fall back, and say so
            warnings.append(f"least-squares initial guess failed ({type(e).__name__}: {e}); used the nominal guess")
    if needs_base and base_theta is None:
        base_theta, source = _nominal_groups(flight, cfg, model), "nominal"
    if base_theta is None:
        base_theta = _nominal_groups(flight, cfg, model)
    # group-level overrides from `initial`
    th = base_theta.copy()
    for i, g in enumerate(GROUP_NAMES):
        if g in prior.initial:
            th[i] = float(prior.initial[g])
    phys_init = {k: float(v) for k, v in prior.initial.items() if k in PARAM_NAMES}
    if given and needs_base:
        source = f"{source} + initial"
    if spec.physical:
        vals, _ = physical_from_groups(th, None, spec.known)
        vals.update(phys_init)
        z = np.log([vals[p] for p in spec.names])
    else:
        if phys_init:
            full = {**phys_init, **spec.known}
            if all(p in full for p in PARAM_NAMES):
                from ..params import QuadParams

                th2 = QuadParams.from_dict(full).groups()
                for i, g in enumerate(GROUP_NAMES):
                    if g not in prior.initial:
                        th[i] = th2[i]
            else:
                raise ConfigError(
                    f"initial guesses {sorted(phys_init)} are physical parameters, but without m and d known the "
                    "EKF estimates the groups: give group guesses (names in GROUP_NAMES) or all 7 parameters")
        z = np.log(th)
    # respect bounds on the initial guess
    for i, nme in enumerate(spec.names):
        if nme in prior.bounds:
            lo, hi = prior.bounds[nme]
            v = float(np.exp(z[i]))
            if not (lo <= v <= hi):
                vv = min(max(v, lo), hi)
                if vv <= 0:
                    vv = hi / 2
                warnings.append(f"initial {nme}={v:.4g} outside bounds {prior.bounds[nme]}; clipped to {vv:.4g}")
                z[i] = math.log(vv)
    return z, source, warnings, lsq_out


def _nis_test(nis: np.ndarray, m: int, alpha: float) -> tuple[float, tuple[float, float], bool]:
    """Mean NIS and its two-sided chi-square acceptance region: sum(NIS) ~ chi2(m * K) if consistent."""
    K = nis.shape[0]
    mean = float(np.mean(nis))
    lo = float(stats.chi2.ppf(alpha / 2, m * K)) / K
    hi = float(stats.chi2.ppf(1 - alpha / 2, m * K)) / K
    return mean, (lo, hi), bool(lo <= mean <= hi)


# ====================================================================================================== problem
@dataclass(frozen=True)
class EKFProblem:
    """Everything the filter loop needs, prepared from a flight (shared by :func:`fit`, the tests and the
    filterpy comparison in benchmarks/bench_ekf.py).

    Attributes
    ----------
    Y
        (N, m) observations of ``channels`` (state units); ``Y[0]`` initialises the state, updates use 1..N-1.
    U
        (N, 4) commands, ``U[k]`` held over ``[t_k, t_{k+1})``.
    x0, P0
        Initial augmented state (n,) and covariance (n, n), ``n = 12 + p``.
    Qd
        (n,) diagonal of the per-step process noise.
    Rd
        (m,) diagonal of the measurement noise (sigma^2).
    obs
        (m,) state index of each channel (``H`` selects them); ``wrap`` (m,) bool: innovation wrapped (yaw).
    """

    flight: Flight
    config: EKFConfig
    spec: AugmentedSpec
    prior: Prior
    model: QuadModel
    channels: tuple[str, ...]
    sigma: np.ndarray
    Y: np.ndarray
    U: np.ndarray
    dt: float
    x0: np.ndarray
    P0: np.ndarray
    Qd: np.ndarray
    Rd: np.ndarray
    obs: np.ndarray
    wrap: np.ndarray
    initial_source: str
    known_note: str
    warnings: tuple[str, ...]
    kind: str = "simulation"
    lsq: tuple[np.ndarray, np.ndarray | None] | None = None
    q_info: Mapping[str, Any] = field(default_factory=dict)
    floored: tuple[str, ...] = ()

    def transition(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Numpy transition from ``t_k`` (command ``U[k]``): ``(x_next, Phi)``."""
        return transition_numpy(self.model, x, self.U[k], self.spec, self.dt, self.config.discretization)


@dataclass(frozen=True)
class FilterOutput:
    """Raw output of one filter run: ``X`` (N, n) filtered states, ``Pdiag`` (N, n) their variances, ``Nu`` (N, m)
    innovations and ``NIS`` (N,) (row 0 unused), ``Plast`` (n, n) final covariance; ``Xp, Pp, Pf, Phis`` the
    predicted states, covariances, filtered covariances and transition Jacobians when stored (smoother)."""

    X: np.ndarray
    Pdiag: np.ndarray
    Nu: np.ndarray
    NIS: np.ndarray
    loglik: float
    Plast: np.ndarray
    Xp: np.ndarray
    Pp: np.ndarray
    Pf: np.ndarray
    Phis: np.ndarray
    fail_step: int
    fail_code: int
    filter_s: float
    backend: str


def build_problem(
    flight: Flight,
    *,
    known: Mapping[str, float] | None = None,
    bounds: Mapping[str, tuple[float, float]] | None = None,
    initial: Mapping[str, float] | None = None,
    config: EKFConfig | None = None,
) -> EKFProblem:
    """Validate the inputs and prepare the filter (arguments as :func:`fit`)."""
    cfg = config if config is not None else EKFConfig()
    if not isinstance(cfg, EKFConfig):
        raise ConfigError(f"config must be an EKFConfig, got {type(cfg).__name__}")
    if not isinstance(flight, Flight):
        raise IdentificationError(f"flight must be a quadflow Flight, got {type(flight).__name__}")
    prior0 = Prior.build(known, bounds, initial)  # validates names and values
    kn, known_note = _resolve_known(flight, None if known is None else prior0.known)
    prior = Prior.build(kn, prior0.bounds, {k: v for k, v in prior0.initial.items() if k not in kn})
    spec = AugmentedSpec.build(prior.known)
    channels = _channels(flight, cfg)
    if flight.n < 20:
        raise IdentificationError(f"flight {flight.meta.source_file or flight.meta.mission!r} has {flight.n} "
                                  "samples; the EKF needs at least 20")
    warnings = check_flight(flight, channels=channels)
    model = model_for(flight, small_angle=cfg.small_angle)
    Y, _ = flight.observations(channels)
    sigma, floored = _meas_sigma(flight, channels, cfg)
    U = np.ascontiguousarray(flight.U)
    dt = flight.dt
    log = _is_log(flight)
    kind = "log" if log else "simulation"
    z0, init_source, w_init, lsq_out = _initial_guess(flight, spec, prior, cfg, model)
    warnings += w_init
    s0, sd0 = _initial_state(Y, channels, sigma, dt, cfg)
    x0 = np.concatenate([s0, z0])
    pstd = np.full(spec.n_par, cfg.initial_rel_std)
    if log and lsq_out is not None and lsq_out[1] is not None and not spec.physical:
        # a log: the least-squares spread can exceed the default prior width; never start narrower than it
        th_l, cov_l = lsq_out
        rel = np.sqrt(np.clip(np.diag(cov_l), 0.0, None)) / th_l
        rel = np.where(np.isfinite(rel), rel, 1.0)
        pstd = np.maximum(pstd, np.minimum(rel, 1.0))
    P0 = np.diag(np.concatenate([sd0, pstd]) ** 2)
    qs = np.array([cfg.q_pos] * 3 + [cfg.q_vel] * 3 + [cfg.q_att] * 3 + [cfg.q_rate] * 3
                  + [cfg.q_param] * spec.n_par)
    Qd = qs**2 * dt
    mode = cfg.process_noise if cfg.process_noise != "auto" else ("data" if log else "fixed")
    q_info: dict[str, Any] = {"source": "fixed", "mode": mode}
    if mode == "data":
        qd, info = _data_process_noise(flight, model, spec.theta(z0), cfg)
        q_info = {**info, "mode": mode}
        if qd is not None:
            Qd[:12] = qd
        else:
            Qd[:12] *= cfg.q_log_fallback**2
            q_info["source"] = f"fixed x {cfg.q_log_fallback:g}"
            warnings.append(f"process noise from the data impossible ({info['reason']}): used the fixed densities "
                            f"x {cfg.q_log_fallback:g}")
    obs = np.array([STATE_NAMES.index(c) for c in channels], dtype=np.int64)
    wrap = np.array([c in _WRAP_CHANNELS for c in channels], dtype=np.bool_)
    return EKFProblem(flight=flight, config=cfg, spec=spec, prior=prior, model=model, channels=channels,
                      sigma=sigma, Y=np.ascontiguousarray(Y), U=U, dt=dt, x0=x0, P0=P0, Qd=np.ascontiguousarray(Qd),
                      Rd=sigma**2, obs=obs, wrap=wrap, initial_source=init_source, known_note=known_note,
                      warnings=tuple(warnings), kind=kind, lsq=lsq_out, q_info=q_info, floored=tuple(floored))


def run_filter(pb: EKFProblem, backend: str | None = None) -> FilterOutput:
    """Run the EKF loop on a prepared problem; ``backend`` None: as ``pb.config.backend`` says."""
    cfg = pb.config
    want = cfg.backend if backend is None else backend
    if want not in ("auto", "numba", "numpy"):
        raise ConfigError(f"backend must be 'auto', 'numba' or 'numpy', got {want!r}")
    if want == "numba" and not HAVE_NUMBA:
        raise ConfigError("backend 'numba' requested but numba is not installed")
    be = "numba" if (want == "numba" or (want == "auto" and HAVE_NUMBA)) else "numpy"
    N, m = pb.Y.shape
    n = pb.x0.shape[0]
    X = np.zeros((N, n))
    Pdiag = np.zeros((N, n))
    Nu = np.zeros((N, m))
    NIS = np.zeros(N)
    store = bool(cfg.smoother)
    shp = (N, n, n) if store else (1, n, n)
    Xp = np.zeros((N if store else 1, n))
    Pp, Pf, Phis = np.zeros(shp), np.zeros(shp), np.zeros(shp)
    Plast = np.zeros((n, n))
    t0 = time.perf_counter()
    if be == "numba":
        mix = np.ascontiguousarray(pb.model.layout.mixer_matrix())
        fk, fc, ll = _k_filter(pb.Y, pb.U, pb.obs, pb.wrap, pb.Rd, pb.x0, pb.P0, pb.Qd, pb.spec.Lu, pb.spec.c, mix,
                               pb.dt, float(pb.model.gravity), bool(cfg.small_angle), cfg.discretization == "rk4",
                               store, X, Pdiag, Nu, NIS, Xp, Pp, Pf, Phis, Plast)
    else:
        with np.errstate(all="ignore"):  # a diverging filter is detected and reported, not warned about
            fk, fc, ll = _np_filter(pb.model, pb.spec, pb.Y, pb.U, pb.obs, pb.wrap, pb.Rd, pb.x0, pb.P0, pb.Qd,
                                    pb.dt, cfg.discretization, store, X, Pdiag, Nu, NIS, Xp, Pp, Pf, Phis, Plast)
    filter_s = time.perf_counter() - t0
    return FilterOutput(X=X, Pdiag=Pdiag, Nu=Nu, NIS=NIS, loglik=float(ll), Plast=Plast, Xp=Xp, Pp=Pp, Pf=Pf,
                        Phis=Phis, fail_step=int(fk), fail_code=int(fc), filter_s=filter_s, backend=be)


def warm_up() -> None:
    """Compile (or load from numba's cache) the filter kernel on a tiny problem; no-op without numba."""
    if not HAVE_NUMBA:
        return
    from ..params import TABLE1 as _T

    n, m, N = 17, 6, 3
    spec = AugmentedSpec.build({"m": _T.m, "d": _T.d})
    x0 = np.concatenate([np.zeros(12), np.log([_T.Jx, _T.Jy, _T.Jz, _T.b, _T.k])])
    z = np.zeros
    _k_filter(z((N, m)), np.full((N, 4), 0.7), np.array([0, 1, 2, 6, 7, 8], dtype=np.int64),
              np.array([False] * 5 + [True]), np.full(m, 1e-4), x0, np.eye(n), np.full(n, 1e-8), spec.Lu, spec.c,
              np.ascontiguousarray(QuadModel().layout.mixer_matrix()), 0.01, 9.81, False, True, False,
              z((N, n)), z((N, n)), z((N, m)), z(N), z((1, n)), z((1, n, n)), z((1, n, n)), z((1, n, n)), z((n, n)))


# ====================================================================================================== fit
def run_filterpy_reference(pb: EKFProblem) -> tuple[np.ndarray, np.ndarray, float]:
    """filterpy's ExtendedKalmanFilter on the same problem (transition, Jacobian, Q, R, x0, P0), for checking and
    timing :func:`run_filter` against an independent filter. Returns ``(X (N, n), P_last, seconds)``.

    filterpy is optional (a test dependency): without it this raises ConfigError.
    """
    try:
        from filterpy.kalman import ExtendedKalmanFilter
    except ImportError:
        raise ConfigError("run_filterpy_reference needs filterpy (pip install filterpy)") from None

    N, m = pb.Y.shape
    n = pb.x0.size

    class _EKF(ExtendedKalmanFilter):
        def predict_x(self, u=0):
            xn, self.F = pb.transition(self.x[:, 0], u)
            self.x = xn[:, None]

    f = _EKF(dim_x=n, dim_z=m)
    f.x, f.P, f.Q, f.R = pb.x0[:, None].copy(), pb.P0.copy(), np.diag(pb.Qd), np.diag(pb.Rd)
    H = np.zeros((m, n))
    H[np.arange(m), pb.obs] = 1.0
    wrap = pb.wrap

    def resid(a, b):
        r = a - b
        r[wrap] = (r[wrap] + np.pi) % (2 * np.pi) - np.pi
        return r

    def hj(x):
        return H

    def hx(x):
        return H @ x

    X = np.zeros((N, n))
    X[0] = pb.x0
    t0 = time.perf_counter()
    for k in range(1, N):
        f.predict(u=k - 1)
        f.update(pb.Y[k][:, None], HJacobian=hj, Hx=hx, residual=resid)
        X[k] = f.x[:, 0]
    return X, f.P, time.perf_counter() - t0


def fit(
    flight: Flight,
    *,
    known: Mapping[str, float] | None = None,
    bounds: Mapping[str, tuple[float, float]] | None = None,
    initial: Mapping[str, float] | None = None,
    config: EKFConfig | None = None,
) -> IdentificationResult:
    """Identify the quadrotor model of ``flight`` with an augmented EKF (method "ekf").

    Parameters
    ----------
    flight
        The mission: commands ``u1..u4`` (normalised, held over each sample), measured channels with their noise
        in ``meta.noise``.
    known
        Anchors ``{name: value}`` (SI units); None: ``flight.meta.known_params``, else m and d from the truth of a
        simulation (as in the paper), else none (groups estimated).
    bounds
        ``{name: (lo, hi)}`` for estimated quantities: the initial guess is clipped into them and a final
        estimate outside them makes the result ``not_converged``.
    initial
        Initial guesses (physical or group names); the rest from the least-squares baseline or the nominal guess.
    config
        :class:`EKFConfig`.

    Returns
    -------
    IdentificationResult
        ``states``: filtered (or smoothed) states, DataFrame ``t`` + 12 states. ``diagnostics``: ``param_history``
        ({name: DataFrame t, value, std} in the quantity's unit), ``innovations`` (DataFrame t + channels),
        ``nis`` (N-1,), ``nis_mean``, ``nis_bounds``, ``nis_consistent``, ``log_likelihood``, ``steps_per_s``,
        ``filter_s``, ``backend``, ``estimated``, ``initial_source``, ``initial_values``, ``checks``,
        ``flight_kind`` ("simulation" or "log"), ``process_noise`` (source and, for "data", the one-step error
        per state), ``process_noise_std_per_step``, ``meas_sigma``, ``meas_floored``, ``nis_test``; for logs
        also ``lsq_cross_check`` ({group: ekf, lsq, rel_diff, sigma_units, variance_enlarged}) and
        ``hover_check`` (hover thrust fraction, std, references, rel_diff, closest, within_tolerance) and
        ``whiteness`` (lag-1 autocorrelation of the innovations, variance factor per group); on a log the
        reported covariance, ``param_log_cov`` and the ``param_history`` std include those factors and the
        cross-check term.
        A failed (diverged) run says at which step and time, and why.
    """
    t_start = time.perf_counter()
    pb = build_problem(flight, known=known, bounds=bounds, initial=initial, config=config)
    cfg, spec, prior, channels, sigma = pb.config, pb.spec, pb.prior, pb.channels, pb.sigma
    warnings, init_source, known_note, z0 = list(pb.warnings), pb.initial_source, pb.known_note, pb.x0[12:]
    N, m = pb.Y.shape
    out = run_filter(pb)
    X, Pdiag, Nu, NIS, loglik = out.X, out.Pdiag, out.Nu, out.NIS, out.loglik
    Xp, Pp, Pf, Phis, Plast = out.Xp, out.Pp, out.Pf, out.Phis, out.Plast
    fail_k, fail_code, filter_s, backend = out.fail_step, out.fail_code, out.filter_s, out.backend
    store = bool(cfg.smoother)

    cfg_dict = {**cfg.to_dict(), "channels": list(channels)}
    t = flight.t
    base_diag: dict[str, Any] = {
        "backend": backend, "estimated": list(spec.names), "estimated_kind": "physical" if spec.physical else "groups",
        "initial_source": init_source, "initial_values": dict(zip(spec.names, np.exp(z0).tolist())),
        "channels": list(channels), "meas_sigma": dict(zip(channels, sigma.tolist())),
        "discretization": cfg.discretization, "filter_s": filter_s, "n_steps": N - 1,
        "steps_per_s": (N - 1) / filter_s if filter_s > 0 else float("inf"), "known_source": known_note,
        "flight_kind": pb.kind, "process_noise": dict(pb.q_info), "meas_floored": list(pb.floored),
        "process_noise_std_per_step": dict(zip(STATE_NAMES, np.sqrt(pb.Qd[:12]).tolist())),
    }
    if fail_code:
        why = {1: "the state became non-finite",
               2: "the innovation covariance lost positive definiteness",
               3: "the state covariance lost positive semi-definiteness (round-off)"}.get(fail_code, "unknown")
        kb = max(fail_k - 1, 1)
        worst = ""
        if kb < N:
            zn = np.abs(Nu[kb]) / sigma
            if np.all(np.isfinite(zn)) and zn.size:
                j = int(np.argmax(zn))
                worst = (f"; the last good step's largest innovation was {channels[j]} at {zn[j]:.3g} "
                         "measurement sigma")
        hint = ("raise the measurement-noise floors (EKFConfig.r_floor_*) or q_data_scale: on a log the model "
                "error, not the reader's noise estimate, sets the scale" if pb.kind == "log" else
                "give a better `initial`, or raise the process noise")
        msg = (f"EKF diverged at step {fail_k} (t={t[fail_k]:.3f} s of {t[-1]:.3f} s): {why}{worst}; initial "
               f"guess from {init_source} (the EKF is sensitive to initial estimates: {hint})")
        last = dict(zip(spec.names, np.exp(X[max(fail_k - 1, 0), 12:]).tolist()))
        states = pd.DataFrame(X[:fail_k, :12], columns=list(STATE_NAMES))
        states.insert(0, "t", t[:fail_k])
        # No number is reported as an estimate: the groups are NaN, so every quantity reads "estimate failed".
        return make_result("ekf", flight, np.full(5, np.nan), None, states, known=prior.known, status="failed",
                           message=msg, diagnostics={**base_diag, "failed_step": fail_k, "last_values": last},
                           warnings=warnings, elapsed_s=time.perf_counter() - t_start, config=cfg_dict)

    # ---------------------------------------------------------------- results
    Xs = X
    if store:
        Xs, _Ps = rts_smoother(X, Pf, Xp, Pp, Phis)
    zf = X[-1, 12:].copy()
    Cz = Plast[12:, 12:].copy()
    nis = NIS[1:]
    nis_mean, nis_bounds, nis_ok = _nis_test(nis, m, cfg.nis_alpha)
    zstd = np.sqrt(np.maximum(Pdiag[:, 12:], 0.0))
    white: dict[str, Any] = {}
    if pb.kind == "log" and cfg.whiteness_correction:
        white = _whiteness(spec, channels, Nu[1:])
        fac = np.sqrt(np.asarray(white["variance_factor"]))
        Cz = Cz * np.outer(fac, fac)
        zstd = zstd * fac
    hist = {}
    for i, nme in enumerate(spec.names):
        val = np.exp(X[:, 12 + i])
        hist[nme] = pd.DataFrame({"t": t, "value": val, "std": val * zstd[:, i]})
    innov = pd.DataFrame(Nu[1:], columns=list(channels))
    innov.insert(0, "t", t[1:])

    # ---------------------------------------------------------------- convergence verdict
    reasons = []
    rel_std = np.sqrt(np.maximum(np.diag(Cz), 0.0))
    ntail = max(2, int(round(cfg.conv_tail * N)))
    tail = slice(N - ntail, N)
    drift = np.max(np.abs(X[tail, 12:] - zf) / np.maximum(zstd[tail], 1e-300), axis=0)
    checks = {}
    for i, nme in enumerate(spec.names):
        c_std = rel_std[i] <= cfg.conv_max_rel_std
        c_shr = rel_std[i] <= cfg.conv_shrink * cfg.initial_rel_std
        c_drf = drift[i] <= cfg.conv_drift_sigma
        checks[nme] = {"rel_std": float(rel_std[i]), "drift_sigma": float(drift[i]),
                       "std_ok": bool(c_std), "shrunk": bool(c_shr), "stable": bool(c_drf)}
        if not c_std:
            reasons.append(f"{nme} relative std {rel_std[i]:.1%} > {cfg.conv_max_rel_std:.0%}")
        elif not c_shr:
            reasons.append(f"{nme} std barely shrank ({rel_std[i]:.1%}, initial {cfg.initial_rel_std:.0%}): the "
                           "data hardly inform it")
        if not c_drf:
            reasons.append(f"{nme} still drifting over the last {cfg.conv_tail:.0%} of the record "
                           f"({drift[i]:.1f} sigma > {cfg.conv_drift_sigma:g})")
    nis_test = "chi-square"
    if pb.kind == "log":
        # R and Q are estimated: the exact chi-square region (width ~1 % of m for thousands of steps) would fail
        # any real log; a gross band around m says whether the filter tracks the data with honest Q and R
        nis_test = f"band 1/{cfg.nis_band:g}..{cfg.nis_band:g} x channels"
        nis_bounds = (m / cfg.nis_band, m * cfg.nis_band)
        nis_ok = bool(nis_bounds[0] <= nis_mean <= nis_bounds[1])
    if not nis_ok:
        side = "too large: innovations exceed what P and R predict (model error, bad initial guess or Q too small)" \
            if nis_mean > nis_bounds[1] else "too small: Q or R larger than the data need"
        note = f"mean NIS {nis_mean:.3f} outside [{nis_bounds[0]:.3f}, {nis_bounds[1]:.3f}] for {m} channels, {side}"
        if cfg.require_nis:
            reasons.append(note)
        else:
            warnings.append(note)
    for i, nme in enumerate(spec.names):
        if nme in prior.bounds:
            lo, hi = prior.bounds[nme]
            v = float(np.exp(zf[i]))
            if not (lo <= v <= hi):
                reasons.append(f"{nme}={v:.4g} outside its bounds {prior.bounds[nme]}")
    cross: dict[str, Any] = {}
    if pb.kind == "log" and pb.lsq is not None:
        cross, extra, Cz = _cross_check_lsq(spec, zf, Cz, pb.lsq, cfg.cross_check_sigma, cfg.cross_check_rel)
        reasons += extra
    hover = _hover_check(flight, spec, zf, Cz, pb.model, cfg.hover_tolerance) if pb.kind == "log" else {}
    tail_note = ""
    if hover.get("text"):
        tail_note = " " + hover["text"]
        if not hover["within_tolerance"] and hover.get("references"):
            warnings.append(f"hover thrust fraction {hover['hover_thrust']:.3f} differs from every autopilot "
                            f"reference by more than {cfg.hover_tolerance:.0%} ({hover['text']})")
    if pb.kind == "log":
        tail_note += (f" Log: channels {', '.join(channels)}; R from the reader's noise estimate with floors"
                      f"{' (raised: ' + ', '.join(pb.floored) + ')' if pb.floored else ''}; process noise "
                      f"{pb.q_info.get('source', 'fixed')}.")
    if reasons:
        status = "not_converged"
        message = ("EKF did not converge: " + "; ".join(reasons) + f". Initial guess from {init_source}; "
                   f"{known_note}." + tail_note)
    else:
        status = "converged"
        message = (f"EKF converged ({N - 1} steps, {cfg.discretization}, mean NIS {nis_mean:.2f} for {m} channels); "
                   f"initial guess from {init_source}; {known_note}." + tail_note)
    diag = {**base_diag, "param_history": hist, "innovations": innov, "nis": nis, "nis_mean": nis_mean,
            "nis_bounds": nis_bounds, "nis_consistent": nis_ok, "nis_test": nis_test,
            "log_likelihood": float(loglik), "checks": checks, "smoothed": store, "param_log_cov": Cz}
    if white:
        diag["whiteness"] = white
    if cross:
        diag["lsq_cross_check"] = cross
    if hover:
        diag["hover_check"] = {k: v for k, v in hover.items() if k != "text"}
    # group-level bounds in the physical case
    if spec.physical and prior.bounds:
        th = spec.theta(zf)
        for i, g in enumerate(GROUP_NAMES):
            if g in prior.bounds and not (prior.bounds[g][0] <= th[i] <= prior.bounds[g][1]):
                status = "not_converged"
                message += f" {g}={th[i]:.4g} outside its bounds {prior.bounds[g]}."
    return _assemble(flight, spec, zf, Cz, Xs[:, :12], t, known=prior.known, status=status, message=message,
                     diagnostics=diag, warnings=warnings, elapsed=time.perf_counter() - t_start, cfg=cfg_dict)


# channels whose innovations carry each group's information (groups case), for the whiteness correction
_GROUP_CHANNELS = {"b_over_m": ("vx", "vy", "vz", "x", "y", "z"), "db_over_Jx": ("w1", "phi"),
                   "db_over_Jy": ("w2", "theta"), "k_over_Jz": ("w3", "psi"),
                   "Jz_over_Jx": ("w1", "w2", "w3", "phi", "theta", "psi")}
_RHO_MAX = 0.99


def _whiteness(spec: AugmentedSpec, channels: tuple[str, ...], nu: np.ndarray) -> dict[str, Any]:
    """Lag-1 autocorrelation of the innovations (K, m) per channel and the variance factor per estimated quantity.

    The filter's covariance assumes white innovations; model error on a log makes them strongly correlated, so
    each step carries less information than the filter counts. The AR(1) effective-sample-size factor
    ``(1 + rho) / (1 - rho)`` (``rho`` clipped to [0, 0.99]) of the channels that carry a group's information
    (rates for the torque groups, velocities for b/m; the first observed of them) multiplies that group's variance;
    physical parameters (anchored case) get the largest factor.
    """
    nu = nu - np.mean(nu, axis=0)
    rho = {}
    for j, c in enumerate(channels):
        a, b = nu[:-1, j], nu[1:, j]
        den = math.sqrt(float(a @ a) * float(b @ b))
        rho[c] = float(a @ b) / den if den > 0 else 0.0

    def factor(chs: tuple[str, ...]) -> float:
        r = [rho[c] for c in chs if c in rho]
        if not r:
            r = list(rho.values())
        rr = min(max(max(r), 0.0), _RHO_MAX)
        return (1.0 + rr) / (1.0 - rr)

    if spec.physical:
        f_all = factor(tuple(rho))
        vf = [f_all] * spec.n_par
    else:
        vf = []
        for g in spec.names:
            chs = _GROUP_CHANNELS[g]
            # velocities carry b/m where observed; the torque groups their rate, else the angle
            first = tuple(c for c in chs if c in rho)
            prim = first[:3] if g in ("b_over_m", "Jz_over_Jx") else first[:1]
            vf.append(factor(prim))
    return {"lag1_autocorrelation": rho, "variance_factor": vf,
            "note": "reported parameter variances multiplied by the AR(1) effective-sample-size factor"}


def _cross_check_lsq(spec: AugmentedSpec, z: np.ndarray, Cz: np.ndarray, lsq_out: tuple[np.ndarray, np.ndarray | None],
                     nsig: float, rel_tol: float) -> tuple[dict[str, Any], list[str], np.ndarray]:
    """Compare the EKF's groups with the least-squares groups on the log scale.

    Returns per-group ``{ekf, lsq, rel_diff, sigma_units}``, the reasons for groups that differ by more than
    ``nsig`` combined sigma *and* more than ``rel_tol`` relatively, and ``Cz`` with the squared log-difference
    added to the variance of every group beyond ``nsig`` sigma (groups case only: the reported uncertainty then
    covers the disagreement between the two methods).
    """
    th_l, cov_l = lsq_out
    lg_e = spec.Lu @ z + spec.c
    C_e = spec.Lu @ Cz @ spec.Lu.T
    var_l = (np.diag(cov_l) / th_l**2) if cov_l is not None else np.zeros(5)
    var_l = np.where(np.isfinite(var_l), var_l, np.inf)
    out: dict[str, Any] = {}
    reasons: list[str] = []
    Cz2 = Cz.copy()
    bad = []
    for i, g in enumerate(GROUP_NAMES):
        d = float(lg_e[i] - math.log(th_l[i]))
        sd = math.sqrt(max(C_e[i, i], 0.0) + var_l[i]) if np.isfinite(var_l[i]) else math.inf
        zs = abs(d) / sd if sd > 0 else math.inf
        out[g] = {"ekf": float(math.exp(lg_e[i])), "lsq": float(th_l[i]), "rel_diff": math.expm1(d),
                  "sigma_units": zs, "variance_enlarged": bool(zs > nsig and not spec.physical)}
        if zs > nsig:
            if abs(math.expm1(d)) > rel_tol:
                bad.append(g)
            if not spec.physical:
                Cz2[i, i] += d * d
    if bad:
        reasons.append("EKF and least squares disagree on " + ", ".join(
            f"{g} ({out[g]['ekf']:.4g} vs {out[g]['lsq']:.4g}, {out[g]['rel_diff']:+.0%}, "
            f"{out[g]['sigma_units']:.1f} sigma)" for g in bad)
            + ": the misspecified model (drag, motor lag, thrust curve, the autopilot's filtering) is seen "
            "differently by the two methods" + ("; their uncertainty includes the difference" if not spec.physical
                                                else ""))
    return out, reasons, Cz2


def _hover_check(flight: Flight, spec: AugmentedSpec, z: np.ndarray, Cz: np.ndarray, model: QuadModel,
                 tol: float) -> dict[str, Any]:
    """Hover thrust fraction ``g / (n b/m)`` of the estimate against the autopilot's references."""
    lg = spec.Lu @ z + spec.c
    bm = math.exp(lg[0])
    rel_sd = math.sqrt(max((spec.Lu @ Cz @ spec.Lu.T)[0, 0], 0.0))
    n = flight.meta.layout.n_rotors
    hov = model.gravity / (n * bm)
    refs = {k: float(v) for k, v in flight.meta.references.items()
            if isinstance(v, (int, float)) and math.isfinite(float(v)) and float(v) > 0}
    rel = {k: (hov - v) / v for k, v in refs.items()}
    closest = min(rel, key=lambda k: abs(rel[k])) if rel else None
    within = bool(closest is not None and abs(rel[closest]) <= tol)
    if rel:
        text = (f"Hover thrust fraction {hov:.3f} (+-{hov * rel_sd:.3f}) vs references: "
                + ", ".join(f"{k} {refs[k]:.3f} ({rel[k]:+.0%})" for k in refs) + ".")
    else:
        text = f"Hover thrust fraction {hov:.3f} (+-{hov * rel_sd:.3f}); the log has no autopilot reference."
    return {"hover_thrust": hov, "std": hov * rel_sd, "references": refs, "rel_diff": rel, "closest": closest,
            "within_tolerance": within, "tolerance": tol, "text": text}


def _assemble(flight: Flight, spec: AugmentedSpec, z: np.ndarray, Cz: np.ndarray | None, S: np.ndarray,
              t: np.ndarray, *, known: Mapping[str, float], status: str, message: str,
              diagnostics: Mapping[str, Any], warnings: list[str], elapsed: float,
              cfg: Mapping[str, Any]) -> IdentificationResult:
    states = pd.DataFrame(S, columns=list(STATE_NAMES))
    states.insert(0, "t", t[: len(states)])
    vals = np.exp(z)
    if spec.physical:
        pv = {**{p: float(v) for p, v in known.items()}, **dict(zip(spec.names, vals.tolist()))}
        pcov = None
        if Cz is not None:
            pcov = np.zeros((7, 7))
            idx = [PARAM_NAMES.index(p) for p in spec.names]
            pcov[np.ix_(idx, idx)] = Cz * np.outer(vals, vals)
        return make_result("ekf", flight, None, None, states, known=known, status=status, message=message,
                           diagnostics=diagnostics, warnings=warnings, elapsed_s=elapsed, config=cfg,
                           param_values=pv, param_cov=pcov)
    th_cov = None if Cz is None else Cz * np.outer(vals, vals)
    return make_result("ekf", flight, vals, th_cov, states, known=known, status=status, message=message,
                       diagnostics=diagnostics, warnings=warnings, elapsed_s=elapsed, config=cfg)


__all__ = ["AugmentedSpec", "EKFConfig", "EKFProblem", "FilterOutput", "HAVE_NUMBA", "build_problem", "fit",
           "run_filter", "rts_smoother", "transition_numpy", "warm_up"]
