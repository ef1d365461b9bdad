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
(``EKFConfig(discretization="euler")``; biased at 100 Hz). The transition Jacobian ``Phi = dF/dx`` (n, n) is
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
otherwise (or with ``backend="numpy"``) a pure-numpy loop that calls :meth:`QuadModel.f` / :meth:`QuadModel.jacobians`
themselves runs the same algorithm (tests hold them equal to 1e-9). The kernel has no dynamics of its own: it
compiles :func:`quadflow.model.deriv_into` and :func:`quadflow.model.jacobians_into`.

The compiled entry points use numba's on-disk cache (``cache=True``), compiled once per installation: the cache
lives in the user cache folder (``NUMBA_CACHE_DIR`` is set to ``<user cache>/quadflow/numba`` when this module is
imported, unless it is already set or numba was imported before; ``QUADFLOW_CACHE_DIR`` moves it). numba keys a
cached function on its own source file only, so each entry point is a closure over a fingerprint of model.py's
kernel code (:func:`_model_code_key`): numba's cache index includes the closure's values, and an edited model
recompiles.
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
import time
import types
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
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


# ====================================================================================================== compile cache
def user_cache_dir() -> str:
    """Folder of quadflow's numba cache: ``$QUADFLOW_CACHE_DIR/numba`` if set, else the platform's user cache
    folder (``$XDG_CACHE_HOME`` or ``~/.cache`` on Linux, ``~/Library/Caches`` on macOS, ``%LOCALAPPDATA%`` on
    Windows) + ``quadflow/numba``."""
    base = os.environ.get("QUADFLOW_CACHE_DIR")
    if base:
        return os.path.join(base, "numba")
    if sys.platform == "win32":
        root = os.environ.get("LOCALAPPDATA") or os.path.join(os.path.expanduser("~"), "AppData", "Local")
    elif sys.platform == "darwin":
        root = os.path.join(os.path.expanduser("~"), "Library", "Caches")
    else:
        root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(root, "quadflow", "numba")


if "NUMBA_CACHE_DIR" not in os.environ and "numba" not in sys.modules:
    # numba reads NUMBA_CACHE_DIR once, at import; if the folder cannot be created numba falls back to its own
    # locations (the package's __pycache__, then its user-wide cache)
    os.environ["NUMBA_CACHE_DIR"] = user_cache_dir()


def _model_code_key() -> str:
    """Fingerprint (sha256 hex) of the model.py code the kernel compiles: bytecode, constants and names of
    :func:`quadflow.model.deriv_into`, :func:`quadflow.model.jacobians_into` and :data:`quadflow.model.KERNEL_HELPERS`.

    numba keys a cached function on its own source file only ("Cache invalidation fails to recognize changes in
    functions defined in a different file", numba docs on ``cache=True``), so without this key an edit of the
    dynamics in model.py would leave the EKF running the old compiled dynamics from the cache.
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

_MODEL_KEY = _model_code_key()
_MODEL_KEY_INT = int(_MODEL_KEY[:15], 16)  # a plain int: numba hashes a closure's cell values into its cache key


def _jit(fn: Any, inline: str = "never") -> Any:
    """``numba.njit(nogil=True)`` (not cached itself: compiled into the cached entry points); without numba,
    ``fn`` itself."""
    if not HAVE_NUMBA:
        return fn
    return _numba.njit(nogil=True, inline=inline)(fn)


GYRO_CHANNELS: tuple[str, ...] = ("w1", "w2", "w3")
_WRAP_CHANNELS = ("phi", "psi")  # angles a log reports in [-pi, pi)
_TWO_PI = 2.0 * math.pi
Q_BLOCKS: tuple[str, ...] = ("pos", "vel", "att", "rate")
"""The state blocks with one process-noise density each (3 states each, in STATE_NAMES order)."""


# ====================================================================================================== config
@dataclass(frozen=True)
class EKFConfig:
    """Settings of the EKF identifier (frozen; unknown keywords are errors).

    Process noise is continuous-time white noise, given as a standard deviation per square-root second on each
    state block; the per-step covariance is ``Q = diag(q**2) * dt`` (plus the command-resolution term).

    Attributes
    ----------
    discretization
        "rk4" (default) or "euler" (the paper's first-order step; biased at 100 Hz, kept for comparison).
    channels
        Observed state channels; None: by the flight's kind. Log (``meta.noise_estimated``): every state the
        flight provides. Simulation: ``x y z phi theta psi`` plus ``w1 w2 w3`` where measured.
    meas_noise
        Measurement noise sigma per channel (channel unit), overriding ``flight.meta.noise``; used as given (no
        floor, not adapted).
    q_pos, q_vel, q_att, q_rate
        Base process-noise densities of position [m/sqrt(s)], velocity [m/s/sqrt(s)], Euler angles [rad/sqrt(s)]
        and body rates [rad/s/sqrt(s)]: the fixed Q (``process_noise="fixed"``) and the reference of the adapted
        factors. 1e-3 on velocities and rates is a white acceleration of about 0.01 m/s^2 (rad/s^2) RMS over the
        50 Hz band of 100 Hz data; the smallest density for which the parameter errors stay consistent with the
        reported sigma on model-exact simulations (linearisation error).
    q_param
        Random-walk density of the log-parameters [1/sqrt(s)]; default 0 (constant parameters: the final
        covariance is the information of the whole record).
    process_noise
        "auto" / "adaptive" (default): maximum-likelihood decade factors of the four densities and of the
        command-resolution term (module docstring). "fixed": the base densities (and the resolution term as
        measured).
    q_bounds
        Range of the adapted density factors, in decades of the standard deviation relative to the base.
    input_noise
        "auto": the command-resolution term from the recorded levels of each command (zero when the commands
        are not quantised); "off": none.
    input_bounds
        Range of the adapted factor of the command-resolution sigma [decades].
    adapt_meas_noise
        "auto": covariance matching of R for logs (noise estimated), R as given for simulations (noise known);
        "on" / "off".
    adapt_max_steps
        Samples (from the start) used by each likelihood evaluation of the adaptation.
    adapt_sweeps, adapt_tol
        At most this many cyclic sweeps over the factors; stop when a sweep gains less than ``adapt_tol``
        in log-likelihood.
    adapt_penalty
        Nats of log-likelihood a factor must gain per decade above its lower bound (the search starts there):
        2 is about the 95 % likelihood-ratio threshold for one more parameter per decade.
    r_floor_pos, r_floor_vel, r_floor_att, r_floor_rate
        Logs: floors of the reader's noise estimate [m, m/s, rad, rad/s] before covariance matching. A reader's
        estimate of a smooth channel (an autopilot's estimate) can be ~1e-5: used as R from the start it makes
        the filter trust the log to round-off and diverge; matching then finds the level the innovations show.
    r_min_pos, r_min_vel, r_min_att, r_min_rate
        Logs: lowest sigma covariance matching may reach, and never below half the reader's own estimate (which
        for a smooth channel is its resolution floor). A noise-free channel (an autopilot's smooth estimate in a
        simulation) needs R near its resolution, or its innovations come out coloured.
    initial_rel_std
        Relative standard deviation of the initial parameter guess (std of the log-parameter), default 0.3.
    vel_std0, rate_std0
        Initial std of unobserved velocities [m/s] and body rates [rad/s].
    init_window
        Duration [s] of the start of the record used to initialise unobserved velocities and rates.
    use_lsq
        Take the initial parameter guess from the least-squares baseline where ``initial`` does not give it.
    nominal
        Fallback initial guess (physical or group names); None: the paper's Table 1 groups with ``b/m`` from the
        flight's mean command (``g / mean(sum u_i^2)``).
    smoother
        Report the RTS-smoothed states (default True); False: the filtered ones.
    backend
        "auto" (numba when installed, else numpy), "numba" or "numpy".
    small_angle
        Use the model's small-angle kinematics (M = I).
    nis_alpha
        Significance of the two-sided chi-square region of the mean NIS.
    nis_tol
        Allowance added to both ends of that region (relative to m): the noise levels are estimated.
    nis_channel_tol, white_tol
        Per channel: allowed ``|mean(nu^2/S) - 1|`` beyond ``3 sqrt(2/N)``, allowed ``|lag-1 autocorrelation|``
        of ``nu/sqrt(S)`` beyond ``3/sqrt(N)``.
    require_nis, require_white
        Make the NIS / whiteness checks reasons for not_converged (else warnings).
    conv_max_rel_std, conv_shrink, conv_tail, conv_drift_sigma
        Converged only if each estimated parameter's final relative std <= ``conv_max_rel_std``, <=
        ``conv_shrink`` x its prior std, and over the last ``conv_tail`` of the record ``|z(t) - z_final| <=
        conv_drift_sigma * std(t)``.
    cross_check_sigma, cross_check_rel
        Logs: a group differing from least squares by more than ``cross_check_sigma`` combined sigma *and*
        ``cross_check_rel`` relatively is a reason for not_converged; when the innovations are coloured (model
        error) the squared difference is added to that group's variance (groups case).
    whiteness_correction
        Logs: multiply each group's reported variance by the AR(1) factor ``(1 + rho) / (1 - rho)`` of the
        innovations that carry it (``rho`` clipped to [0, 0.99]).
    hover_tolerance
        Logs: relative difference of the identified hover thrust from the autopilot's references above which a
        warning says none agrees.
    """

    discretization: str = "rk4"
    channels: tuple[str, ...] | None = None
    meas_noise: Mapping[str, float] = field(default_factory=dict)
    q_pos: float = 1e-4
    q_vel: float = 1e-3
    q_att: float = 1e-4
    q_rate: float = 1e-3
    q_param: float = 0.0
    process_noise: str = "auto"
    q_bounds: tuple[float, float] = (-2.0, 3.0)
    input_noise: str = "auto"
    input_bounds: tuple[float, float] = (0.0, 2.0)
    adapt_meas_noise: str = "auto"
    adapt_max_steps: int = 1000
    adapt_sweeps: int = 3
    adapt_tol: float = 1.0
    adapt_penalty: float = 2.0
    r_floor_pos: float = 0.01
    r_floor_vel: float = 0.02
    r_floor_att: float = 0.002
    r_floor_rate: float = 0.01
    r_min_pos: float = 1e-6
    r_min_vel: float = 1e-6
    r_min_att: float = 1e-7
    r_min_rate: float = 1e-6
    initial_rel_std: float = 0.3
    vel_std0: float = 0.5
    rate_std0: float = 0.5
    init_window: float = 0.1
    use_lsq: bool = True
    nominal: Mapping[str, float] | None = None
    smoother: bool = True
    backend: str = "auto"
    small_angle: bool = False
    nis_alpha: float = 0.01
    nis_tol: float = 0.1
    nis_channel_tol: float = 0.3
    white_tol: float = 0.1
    require_nis: bool = True
    require_white: bool = True
    conv_max_rel_std: float = 0.1
    conv_shrink: float = 0.5
    conv_tail: float = 0.2
    conv_drift_sigma: float = 4.0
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
        if self.process_noise not in ("auto", "adaptive", "fixed"):
            raise ConfigError(f"EKFConfig.process_noise must be 'auto', 'adaptive' or 'fixed', got "
                              f"{self.process_noise!r}")
        if self.input_noise not in ("auto", "off"):
            raise ConfigError(f"EKFConfig.input_noise must be 'auto' or 'off', got {self.input_noise!r}")
        if self.adapt_meas_noise not in ("auto", "on", "off"):
            raise ConfigError(f"EKFConfig.adapt_meas_noise must be 'auto', 'on' or 'off', got "
                              f"{self.adapt_meas_noise!r}")
        for name in ("q_bounds", "input_bounds"):
            b = tuple(getattr(self, name))
            if len(b) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in b) or b[0] > b[1]:
                raise ConfigError(f"EKFConfig.{name} must be (lo, hi) decades with lo <= hi, got {b!r}")
            object.__setattr__(self, name, (float(b[0]), float(b[1])))
        for name in ("q_pos", "q_vel", "q_att", "q_rate", "q_param", "adapt_tol", "adapt_penalty", "nis_tol",
                     "nis_channel_tol", "white_tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"EKFConfig.{name} must be a finite number >= 0, got {v!r}")
        for name in ("r_floor_pos", "r_floor_vel", "r_floor_att", "r_floor_rate", "r_min_pos", "r_min_vel",
                     "r_min_att", "r_min_rate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"EKFConfig.{name} must be a finite number >= 0, got {v!r}")
        for name in ("adapt_max_steps", "adapt_sweeps"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= (20 if name == "adapt_max_steps" else 0)):
                raise ConfigError(f"EKFConfig.{name} must be an integer >= "
                                  f"{20 if name == 'adapt_max_steps' else 0}, got {v!r}")
        for name in ("initial_rel_std", "vel_std0", "rate_std0", "init_window", "conv_max_rel_std",
                     "conv_drift_sigma", "cross_check_sigma", "cross_check_rel", "hover_tolerance"):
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
        d["q_bounds"], d["input_bounds"] = list(self.q_bounds), list(self.input_bounds)
        return d

    @property
    def base_q(self) -> np.ndarray:
        """Base densities (4,) of :data:`Q_BLOCKS`."""
        return np.array([self.q_pos, self.q_vel, self.q_att, self.q_rate], dtype=float)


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
# inlined into the callers at numba IR level: measurably faster than compiled calls per RK4 stage
_k_deriv = _jit(_model.deriv_into, inline="always")
_k_jacobians = _jit(_model.jacobians_into, inline="always")


@_jit
def _fjac_impl(s, u, th, mix, gravity, small_angle, fo, A, G):  # pragma: no cover - compiled
    """``fo = f(s, u, th)`` (12,), ``A = df/ds`` (12, 12), ``G = df/dth`` (12, 5) of ONE sample (model.py's code)."""
    _k_deriv(fo, s, u, th, mix, small_angle, gravity)
    _k_jacobians(A, G, s, u, th, mix, small_angle)


@_jit
def _k_mm(A, B, C):  # pragma: no cover - compiled
    """C = A @ B (plain loops: small matrices, and much faster to compile than numba's BLAS binding; the zeros
    of A are skipped - the model's Jacobian and the transition are sparse)."""
    n, r = A.shape
    c = B.shape[1]
    for i in range(n):
        for j in range(c):
            C[i, j] = 0.0
        for k in range(r):
            a = A[i, k]
            if a == 0.0:
                continue
            for j in range(c):
                C[i, j] += a * B[k, j]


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
def _transition_impl(x, u, Lu, cvec, mix, dt, gravity, small_angle, rk4, xn, Phi):  # pragma: no cover - compiled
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
        _fjac_impl(s, u, th, mix, gravity, small_angle, fo, A, G)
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
        _fjac_impl(st, u, th, mix, gravity, small_angle, fo, A, G)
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
def _input_cov_impl(s, u, su, th, mix, gravity, small_angle, dt, Pn, f0, f1, ue, Gu, W):  # pragma: no cover
    """Add the command-resolution covariance ``Gu' su Gu`` to ``Pn[:12, :12]``: ``su`` (4, 4) the covariance of
    the commands' errors, row r of ``Gu`` (4, 12) ``dt 2 u_r B_r`` with ``B_r = f(s, e_r) - f(s, 0)`` the exact
    effect of ``u_r^2`` (the model is affine in each ``u_r^2``)."""
    for i in range(4):
        ue[i] = 0.0
    _k_deriv(f0, s, ue, th, mix, small_angle, gravity)
    for r in range(4):
        if not (su[r, r] > 0.0):
            for i in range(12):
                Gu[r, i] = 0.0
            continue
        ue[r] = 1.0
        _k_deriv(f1, s, ue, th, mix, small_angle, gravity)
        ue[r] = 0.0
        c = 2.0 * u[r] * dt
        for i in range(12):
            Gu[r, i] = c * (f1[i] - f0[i])
    _k_mm(su, Gu, W)  # W = su Gu (4, 12)
    for i in range(12):
        for r in range(4):
            g = Gu[r, i]
            if g == 0.0:
                continue
            for j in range(12):
                Pn[i, j] += g * W[r, j]


@_jit
def _filter_impl(Y, U, Su, obs, wrap, Rd, x0, P0, Qd, Lu, cvec, mix, dt, gravity, small_angle, rk4, store,
                 X, Pdiag, Nu, NIS, Sd, Xp, Pp, Pf, Phis, Plast):  # pragma: no cover - compiled
    """The whole EKF loop; returns (step where it failed or 0, failure code, log-likelihood)."""
    N = Y.shape[0]
    n = x0.shape[0]
    m = obs.shape[0]
    npar = n - 12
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
    th = np.empty(5)
    f0 = np.empty(12)
    f1 = np.empty(12)
    ue = np.empty(4)
    Gu = np.empty((4, 12))
    W = np.empty((4, 12))
    any_su = False
    for k in range(N):
        for r in range(4):
            if Su[k, r, r] > 0.0:
                any_su = True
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
        _transition_impl(x, U[k - 1], Lu, cvec, mix, dt, gravity, small_angle, rk4, xn, Phi)
        _k_mm(Phi, P, T1)
        _k_mmt(T1, Phi, Pn)
        for i in range(n):
            Pn[i, i] += Qd[i]
        if any_su:
            for i in range(5):
                acc = cvec[i]
                for j in range(npar):
                    acc += Lu[i, j] * x[12 + j]
                th[i] = math.exp(acc)
            _input_cov_impl(x, U[k - 1], Su[k - 1], th, mix, gravity, small_angle, dt, Pn, f0, f1, ue, Gu, W)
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
            Sd[k, a] = S[a, a]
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


@_jit
def _rts_impl(Xf, Pf, Xp, Pp, Phis, Xs):  # pragma: no cover - compiled
    """RTS smoother, states only: ``Xs[k] = Xf[k] + C_k (Xs[k+1] - Xp[k+1])``, ``C_k = Pf_k Phi_k' Pp_{k+1}^-1``
    (the state recursion needs no smoothed covariance). Returns False if some ``Pp`` is not positive definite."""
    N, n = Xf.shape
    L = np.empty((n, n))
    B = np.empty((n, n))
    Ct = np.empty((n, n))
    d = np.empty((n, 1))
    for i in range(n):
        Xs[N - 1, i] = Xf[N - 1, i]
    for k in range(N - 2, -1, -1):
        if not _k_chol(Pp[k + 1], L):
            return False
        _k_mm(Phis[k], Pf[k], B)  # Phi Pf = (Pf Phi')'
        _k_cho_solve(L, B, Ct)  # Ct = Pp^-1 Phi Pf = C'
        for i in range(n):
            d[i, 0] = Xs[k + 1, i] - Xp[k + 1, i]
        for i in range(n):
            acc = Xf[k, i]
            for j in range(n):
                acc += Ct[j, i] * d[j, 0]
            Xs[k, i] = acc
    return True


def _entry_points(key: int) -> tuple[Any, Any, Any, Any]:
    """The compiled entry points called from Python, cached on disk (``cache=True``). Each is a closure over
    ``key`` (:data:`_MODEL_KEY_INT`, the model-code fingerprint): numba hashes a closure's cell values into the
    cache index, so a changed model.py misses the cache and recompiles. The functions they call are compiled
    into them (not cached separately)."""

    def k_filter(Y, U, Su, obs, wrap, Rd, x0, P0, Qd, Lu, cvec, mix, dt, gravity, small_angle, rk4, store,
                 X, Pdiag, Nu, NIS, Sd, Xp, Pp, Pf, Phis, Plast):  # pragma: no cover - compiled
        if key == -1:  # never true: references the key so that it is part of the closure
            return -1, -1, 0.0
        return _filter_impl(Y, U, Su, obs, wrap, Rd, x0, P0, Qd, Lu, cvec, mix, dt, gravity, small_angle, rk4,
                            store, X, Pdiag, Nu, NIS, Sd, Xp, Pp, Pf, Phis, Plast)

    def k_fjac(s, u, th, mix, gravity, small_angle, fo, A, G):  # pragma: no cover - compiled
        if key == -1:
            return
        _fjac_impl(s, u, th, mix, gravity, small_angle, fo, A, G)

    def k_transition(x, u, Lu, cvec, mix, dt, gravity, small_angle, rk4, xn, Phi):  # pragma: no cover
        if key == -1:
            return
        _transition_impl(x, u, Lu, cvec, mix, dt, gravity, small_angle, rk4, xn, Phi)

    def k_rts(Xf, Pf, Xp, Pp, Phis, Xs):  # pragma: no cover - compiled
        if key == -1:
            return False
        return _rts_impl(Xf, Pf, Xp, Pp, Phis, Xs)

    if not HAVE_NUMBA:
        return k_filter, k_fjac, k_transition, k_rts
    jit = _numba.njit(nogil=True, cache=True)
    return jit(k_filter), jit(k_fjac), jit(k_transition), jit(k_rts)


_k_filter, _k_fjac, _k_transition, _k_rts = _entry_points(_MODEL_KEY_INT)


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


def input_matrix(model: QuadModel, s: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``B = df/d(u^2)`` (12, 4) at state ``s`` (12,) and groups ``theta`` (5,): column i is
    ``f(s, e_i) - f(s, 0)`` (exact: the model is affine in each ``u_i^2``)."""
    f0 = model.f(0.0, s, np.zeros(4), theta)
    return np.column_stack([model.f(0.0, s, np.eye(4)[i], theta) - f0 for i in range(4)])


def _np_filter(model: QuadModel, spec: AugmentedSpec, Y: np.ndarray, U: np.ndarray, Su: np.ndarray,
               obs: np.ndarray, wrap: np.ndarray, Rd: np.ndarray, x0: np.ndarray, P0: np.ndarray, Qd: np.ndarray,
               dt: float, disc: str, store: bool, X: np.ndarray, Pdiag: np.ndarray, Nu: np.ndarray,
               NIS: np.ndarray, Sd: np.ndarray, Xp: np.ndarray, Pp: np.ndarray, Pf: np.ndarray, Phis: np.ndarray,
               Plast: np.ndarray) -> tuple[int, int, float]:
    """Pure-numpy EKF loop, the same algorithm as :func:`_filter_impl` (the reference and the fallback)."""
    N = Y.shape[0]
    n = x0.shape[0]
    m = obs.shape[0]
    x = x0.copy()
    P = P0.copy()
    Rm = np.diag(Rd)
    I = np.eye(n)
    any_su = bool(np.any(np.diagonal(Su, axis1=1, axis2=2) > 0))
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
        if any_su:
            B = input_matrix(model, x[:12], spec.theta(x[12:])) * (2.0 * U[k - 1] * dt)
            Pn[:12, :12] += B @ Su[k - 1] @ B.T
        if store:
            Phis[k - 1], Xp[k], Pp[k] = Phi, xn, Pn
        nu = Y[k] - xn[obs]
        nu[wrap] = (nu[wrap] + math.pi) % _TWO_PI - math.pi
        S = Pn[np.ix_(obs, obs)] + Rm
        Sd[k] = np.diag(S)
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
        # Joseph form (see _filter_impl): symmetric positive semidefinite for any gain, robust to round-off in K.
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
    Angle differences are not wrapped: the filter's angles are continuous (only innovations are wrapped).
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


def smooth_states(out: FilterOutput) -> np.ndarray:
    """RTS-smoothed augmented states (N, n) of a stored filter run (compiled when numba is available; else
    :func:`rts_smoother`)."""
    if out.Xp.shape[0] != out.X.shape[0]:
        raise ConfigError("smooth_states needs a filter run with store=True")
    if out.backend == "numba" and HAVE_NUMBA:
        Xs = np.empty_like(out.X)
        if _k_rts(out.X, out.Pf, out.Xp, out.Pp, out.Phis, Xs):
            return Xs
    return rts_smoother(out.X, out.Pf, out.Xp, out.Pp, out.Phis)[0]


# ====================================================================================================== helpers
def _resolve_known(flight: Flight, known: Mapping[str, float] | None) -> tuple[dict[str, float], str]:
    """The anchors: ``known`` only (never the flight's truth or metadata)."""
    if known:
        return dict(known), "anchors given by the caller (" + ", ".join(f"{k} = {v:g}" for k, v in known.items()) + ")"
    note = ("no anchors: the identifiable groups are estimated (pass known={'m': ..., 'd': ...}, on the command "
            "line --known m=..,d=.., to estimate the physical parameters)")
    if flight.meta.known_params:
        note += (f"; flight.meta.known_params {dict(flight.meta.known_params)} are not used as anchors (give them "
                 "as known=)")
    return {}, note


def _is_log(flight: Flight) -> bool:
    """A flight whose noise levels were estimated from the data (a log), as opposed to a simulation's known noise."""
    return bool(flight.meta.noise_estimated)


def _channels(flight: Flight, cfg: EKFConfig) -> tuple[str, ...]:
    if cfg.channels is not None:
        return cfg.channels
    if hasattr(flight, "observed_channels"):  # what the flight holds as data (never a simulation's truth)
        observed = set(flight.observed_channels())
    else:  # pragma: no cover - older Flight
        observed = set(flight.measurements.columns) | (set(flight.available_states()) if _is_log(flight) else set())
    if _is_log(flight):
        chans = tuple(c for c in STATE_NAMES if c in observed)
        if chans:
            return chans
    return tuple(c for c in OUTPUT_NAMES if c in observed) + tuple(c for c in GYRO_CHANNELS if c in observed)


def _block_value(channel: str, values: tuple[float, float, float, float]) -> float:
    return values[STATE_NAMES.index(channel) // 3]


def _meas_sigma(flight: Flight, channels: tuple[str, ...], cfg: EKFConfig
                ) -> tuple[np.ndarray, list[str], np.ndarray]:
    """Starting measurement sigma (m,) per channel, the channels whose log-estimated sigma was raised to its
    floor, and which channels covariance matching may adapt (m,) bool (logs, not given in ``meas_noise``)."""
    out, floored, adapt = [], [], []
    log = _is_log(flight)
    floors = (cfg.r_floor_pos, cfg.r_floor_vel, cfg.r_floor_att, cfg.r_floor_rate)
    for c in channels:
        if c in cfg.meas_noise:
            out.append(float(cfg.meas_noise[c]))
            adapt.append(False)
            continue
        v = flight.meta.noise.get(c)
        fl = _block_value(c, floors) if log else 0.0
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
        adapt.append(log)
    return np.asarray(out), floored, np.asarray(adapt, dtype=bool)


def command_resolution(U: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """Per-sample variance (N, 4) of the quantisation error of the recorded commands ``U`` (N, 4) [u^2].

    A command recorded in whole PWM microseconds takes a discrete set of levels; the local step between
    neighbouring levels ``q`` (median of the gaps between the sorted distinct values around each value, so that a
    non-linear PWM-to-command map is followed) gives the rounding variance ``q^2 / 12``. A column with almost as
    many distinct values as samples is not quantised (variance 0); so are samples at 0 or 1 and at a lowest or
    highest level held on more than 1 % of the samples (a saturated command is exact). Returns the variances
    and ``{column: median step}``.
    """
    N = U.shape[0]
    out = np.zeros_like(U, dtype=float)
    info: dict[str, Any] = {}
    for j in range(U.shape[1]):
        u = U[:, j]
        lv = np.unique(u)
        if lv.size < 3 or lv.size > 0.5 * N:
            info[f"u{j + 1}"] = 0.0
            continue
        gaps = np.diff(lv)
        w = 9
        pad = np.pad(gaps, (w // 2, w // 2), mode="edge")
        loc = np.array([np.median(pad[i:i + w]) for i in range(gaps.size)])  # step around each gap
        lev_step = np.empty(lv.size)
        lev_step[:-1] = loc
        lev_step[-1] = loc[-1]
        idx = np.searchsorted(lv, u)
        q = lev_step[np.clip(idx, 0, lv.size - 1)]
        var = q * q / 12.0
        var[(u <= 1e-9) | (u >= 1.0 - 1e-9)] = 0.0
        for end in (lv[0], lv[-1]):  # a level held on many samples is a clip (a controller's limit): exact
            at = u == end
            if at.sum() > max(5, 0.01 * N):
                var[at] = 0.0
        out[:, j] = var
        info[f"u{j + 1}"] = float(np.median(gaps))
    return out, info


def command_covariance(U: np.ndarray, var: np.ndarray) -> np.ndarray:
    """Per-sample covariance (N, 4, 4) of the commands' quantisation errors from their variances ``var`` (N, 4):
    commands recorded at the *same* level are taken to share their error (correlation 1), others independent.

    Rotors commanded alike (hover, no attitude demand: a quarter of the paper mission) round alike: on the paper
    mission the errors of two commands at the same recorded level correlate at 0.8-0.9, at different levels at
    ~0. Ignoring it understates the thrust's error (vertical velocity: by a factor 1.5 in variance) and
    overstates the torques'.
    """
    N = U.shape[0]
    sd = np.sqrt(np.maximum(var, 0.0))
    C = np.zeros((N, 4, 4))
    for i in range(4):
        C[:, i, i] = var[:, i]
        for j in range(i + 1, 4):
            same = (U[:, i] == U[:, j]) & (sd[:, i] > 0) & (sd[:, j] > 0)
            c = np.where(same, sd[:, i] * sd[:, j], 0.0)
            C[:, i, j] = C[:, j, i] = c
    return C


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


def _nis_test(nis: np.ndarray, m: int, alpha: float, tol: float) -> tuple[float, tuple[float, float], bool]:
    """Mean NIS and its acceptance region: the two-sided chi-square region of ``sum(NIS) ~ chi2(m K)`` (width
    ~ ``sqrt(2 / (m K))`` relative), widened by ``tol * m`` on both ends (estimated noise levels)."""
    K = nis.shape[0]
    mean = float(np.mean(nis))
    lo = float(stats.chi2.ppf(alpha / 2, m * K)) / K - tol * m
    hi = float(stats.chi2.ppf(1 - alpha / 2, m * K)) / K + tol * m
    return mean, (lo, hi), bool(lo <= mean <= hi)


def _innovation_stats(Nu: np.ndarray, Sd: np.ndarray, channels: tuple[str, ...]) -> dict[str, Any]:
    """Per channel: mean of ``nu^2 / S`` and the lag-1 autocorrelation of ``nu / sqrt(S)`` (rows 1.. of the
    filter output)."""
    e = Nu[1:] / np.sqrt(np.maximum(Sd[1:], 1e-300))
    K = e.shape[0]
    nis_c = np.mean(e * e, axis=0)
    ec = e - e.mean(axis=0)
    den = np.sum(ec * ec, axis=0)
    rho = np.where(den > 0, np.sum(ec[1:] * ec[:-1], axis=0) / np.maximum(den, 1e-300), 0.0)
    return {"K": K, "nis": dict(zip(channels, nis_c.tolist())), "lag1": dict(zip(channels, rho.tolist()))}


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
    Su
        (N, 4, 4) covariance of the recorded commands' errors (command resolution) [u^2], already scaled.
    x0, P0
        Initial augmented state (n,) and covariance (n, n), ``n = 12 + p``.
    Qd
        (n,) diagonal of the per-step process noise (the command term ``Su`` comes on top).
    Rd
        (m,) diagonal of the measurement noise (sigma^2).
    obs
        (m,) state index of each channel (``H`` selects them); ``wrap`` (m,) bool: innovation wrapped (yaw).
    r_adapt
        (m,) bool: channels whose R covariance matching may change.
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
    Su: np.ndarray | None = None
    r_adapt: np.ndarray | None = None

    def transition(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Numpy transition from ``t_k`` (command ``U[k]``): ``(x_next, Phi)``."""
        return transition_numpy(self.model, x, self.U[k], self.spec, self.dt, self.config.discretization)

    def head(self, n: int) -> EKFProblem:
        """The same problem on the first ``n`` samples."""
        if n >= self.Y.shape[0]:
            return self
        su = None if self.Su is None else self.Su[:n]
        return replace(self, Y=self.Y[:n], U=self.U[:n], Su=su)


@dataclass(frozen=True)
class FilterOutput:
    """Raw output of one filter run: ``X`` (N, n) filtered states, ``Pdiag`` (N, n) their variances, ``Nu`` (N, m)
    innovations, ``Sd`` (N, m) their predicted variances and ``NIS`` (N,) (row 0 unused), ``Plast`` (n, n) final
    covariance; ``Xp, Pp, Pf, Phis`` the predicted states, covariances, filtered covariances and transition
    Jacobians when stored (smoother)."""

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
    Sd: np.ndarray | None = None


def build_problem(
    flight: Flight,
    *,
    known: Mapping[str, float] | None = None,
    bounds: Mapping[str, tuple[float, float]] | None = None,
    initial: Mapping[str, float] | None = None,
    config: EKFConfig | None = None,
) -> EKFProblem:
    """Validate the inputs and prepare the filter (arguments as :func:`fit`) with the base noise levels (before
    :func:`adapt_noise`)."""
    cfg = config if config is not None else EKFConfig()
    if not isinstance(cfg, EKFConfig):
        raise ConfigError(f"config must be an EKFConfig, got {type(cfg).__name__}")
    if not isinstance(flight, Flight):
        raise IdentificationError(f"flight must be a quadflow Flight, got {type(flight).__name__}")
    prior0 = Prior.build(known, bounds, initial)  # validates names and values
    kn, known_note = _resolve_known(flight, prior0.known)
    prior = Prior.build(kn, prior0.bounds, {k: v for k, v in prior0.initial.items() if k not in kn})
    spec = AugmentedSpec.build(prior.known)
    channels = _channels(flight, cfg)
    if flight.n < 20:
        raise IdentificationError(f"flight {flight.meta.source_file or flight.meta.mission!r} has {flight.n} "
                                  "samples; the EKF needs at least 20")
    warnings = check_flight(flight, channels=channels)
    model = model_for(flight, small_angle=cfg.small_angle)
    Y, _ = flight.observations(channels)
    sigma, floored, r_adapt = _meas_sigma(flight, channels, cfg)
    if cfg.adapt_meas_noise == "off" or (cfg.adapt_meas_noise == "auto" and not _is_log(flight)):
        r_adapt = np.zeros_like(r_adapt)
    elif cfg.adapt_meas_noise == "on":
        r_adapt = np.array([c not in cfg.meas_noise for c in channels], dtype=bool)
    U = np.ascontiguousarray(flight.U)
    dt = flight.dt
    kind = "log" if _is_log(flight) else "simulation"
    z0, init_source, w_init, lsq_out = _initial_guess(flight, spec, prior, cfg, model)
    warnings += w_init
    s0, sd0 = _initial_state(Y, channels, sigma, dt, cfg)
    x0 = np.concatenate([s0, z0])
    pstd = np.full(spec.n_par, cfg.initial_rel_std)
    if kind == "log" and lsq_out is not None and lsq_out[1] is not None and not spec.physical:
        # a log: the least-squares spread can exceed the default prior width; never start narrower than it
        th_l, cov_l = lsq_out
        rel = np.sqrt(np.clip(np.diag(cov_l), 0.0, None)) / th_l
        rel = np.where(np.isfinite(rel), rel, 1.0)
        pstd = np.maximum(pstd, np.minimum(rel, 1.0))
    P0 = np.diag(np.concatenate([sd0, pstd]) ** 2)
    qs = np.concatenate([np.repeat(cfg.base_q, 3), np.full(spec.n_par, cfg.q_param)])
    Qd = qs**2 * dt
    if cfg.input_noise == "auto" and flight.meta.input_kind == "normalized":
        var, res_info = command_resolution(U)
        Su = command_covariance(U, var)
    else:
        Su, res_info = np.zeros((U.shape[0], 4, 4)), {}
    q_info: dict[str, Any] = {"mode": "fixed" if cfg.process_noise == "fixed" else "adaptive",
                              "command_step": res_info,
                              "base_density": dict(zip(Q_BLOCKS, cfg.base_q.tolist()))}
    obs = np.array([STATE_NAMES.index(c) for c in channels], dtype=np.int64)
    wrap = np.array([c in _WRAP_CHANNELS for c in channels], dtype=np.bool_)
    return EKFProblem(flight=flight, config=cfg, spec=spec, prior=prior, model=model, channels=channels,
                      sigma=sigma, Y=np.ascontiguousarray(Y), U=U, dt=dt, x0=x0, P0=P0, Qd=np.ascontiguousarray(Qd),
                      Rd=sigma**2, obs=obs, wrap=wrap, initial_source=init_source, known_note=known_note,
                      warnings=tuple(warnings), kind=kind, lsq=lsq_out, q_info=q_info, floored=tuple(floored),
                      Su=np.ascontiguousarray(Su), r_adapt=r_adapt)


def run_filter(pb: EKFProblem, backend: str | None = None, *, store: bool | None = None) -> FilterOutput:
    """Run the EKF loop on a prepared problem; ``backend`` None: as ``pb.config.backend`` says; ``store`` (keep
    what the smoother needs) None: ``pb.config.smoother``."""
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
    Sd = np.ones((N, m))
    NIS = np.zeros(N)
    st = bool(cfg.smoother) if store is None else bool(store)
    shp = (N, n, n) if st else (1, n, n)
    Xp = np.zeros((N if st else 1, n))
    Pp, Pf, Phis = np.zeros(shp), np.zeros(shp), np.zeros(shp)
    Plast = np.zeros((n, n))
    Su = pb.Su if pb.Su is not None else np.zeros((N, 4, 4))
    Su = np.ascontiguousarray(Su, dtype=float)
    t0 = time.perf_counter()
    if be == "numba":
        mix = np.ascontiguousarray(pb.model.layout.mixer_matrix(), dtype=float)
        fk, fc, ll = _k_filter(pb.Y, pb.U, Su, pb.obs, pb.wrap, np.ascontiguousarray(pb.Rd, dtype=float), pb.x0,
                               pb.P0, np.ascontiguousarray(pb.Qd, dtype=float), pb.spec.Lu, pb.spec.c, mix,
                               float(pb.dt), float(pb.model.gravity), bool(cfg.small_angle),
                               cfg.discretization == "rk4", st, X, Pdiag, Nu, NIS, Sd, Xp, Pp, Pf, Phis, Plast)
    else:
        with np.errstate(all="ignore"):  # a diverging filter is detected and reported, not warned about
            fk, fc, ll = _np_filter(pb.model, pb.spec, pb.Y, pb.U, Su, pb.obs, pb.wrap, pb.Rd, pb.x0, pb.P0, pb.Qd,
                                    pb.dt, cfg.discretization, st, X, Pdiag, Nu, NIS, Sd, Xp, Pp, Pf, Phis, Plast)
    filter_s = time.perf_counter() - t0
    return FilterOutput(X=X, Pdiag=Pdiag, Nu=Nu, NIS=NIS, loglik=float(ll), Plast=Plast, Xp=Xp, Pp=Pp, Pf=Pf,
                        Phis=Phis, fail_step=int(fk), fail_code=int(fc), filter_s=filter_s, backend=be, Sd=Sd)


# ============================================================================================= noise adaptation
def _with_noise(pb: EKFProblem, fq: np.ndarray, fu: float, Rd: np.ndarray, Su0: np.ndarray) -> EKFProblem:
    cfg = pb.config
    qs = np.concatenate([np.repeat(cfg.base_q * 10.0 ** fq, 3), np.full(pb.spec.n_par, cfg.q_param)])
    return replace(pb, Qd=np.ascontiguousarray(qs**2 * pb.dt), Rd=np.ascontiguousarray(Rd),
                   Su=np.ascontiguousarray(Su0 * 10.0 ** (2.0 * fu)))


def adapt_noise(pb: EKFProblem) -> tuple[EKFProblem, dict[str, Any]]:
    """Choose Q (and, for logs, R) from the data: maximum likelihood over decade factors, covariance matching.

    Factors (decades of a standard deviation): one per process-noise block (:data:`Q_BLOCKS`, relative to the
    base densities, within ``q_bounds``) and one of the command-resolution sigma (within ``input_bounds``; only
    when the commands are quantised). They start at their lower bounds and the objective is the log-likelihood
    less ``adapt_penalty`` nats per decade above them: the likelihood is often flat in a density the data cannot
    see (velocity process noise under 5 cm/s velocity noise: 2 nats over 1.5 decades) while the parameters' sigma
    is not (b's grows 3x), so a density rises only when the data ask for it. Each sweep first matches R of the
    adaptable channels to the innovations
    (``R_c <- R_c + mean(nu_c^2 - S_cc)``, clipped to ``[r_min^2, (10 sigma_start)^2]``, kept only if the
    likelihood rises), then runs a one-dimensional search per factor (steps of a decade, then a half, then a
    quarter; parabolic refinement). Each point is one filter run on the first ``adapt_max_steps`` samples.

    Returns the problem with the chosen noise and ``info`` (factors, densities, R per channel, log-likelihood
    gain, evaluations, seconds, which factors ended at a bound).
    """
    cfg = pb.config
    t0 = time.perf_counter()
    sub = pb.head(cfg.adapt_max_steps)
    Su0 = pb.Su if pb.Su is not None else np.zeros((pb.U.shape[0], 4, 4))
    have_u = bool(np.any(np.diagonal(Su0, axis1=1, axis2=2) > 0))
    lo_q, hi_q = cfg.q_bounds
    lo_u, hi_u = cfg.input_bounds
    fq = np.full(4, lo_q)  # start at the least process noise; the data must ask for more
    fu = lo_u if have_u else 0.0
    Rd = pb.Rd.copy()
    r_adapt = pb.r_adapt if pb.r_adapt is not None else np.zeros(len(pb.channels), dtype=bool)
    reader = pb.flight.meta.noise
    rmins = np.array([max(_block_value(c, (cfg.r_min_pos, cfg.r_min_vel, cfg.r_min_att, cfg.r_min_rate)),
                          0.5 * float(reader.get(c, 0.0) or 0.0)) ** 2 for c in pb.channels])
    rmaxs = 100.0 * pb.Rd
    n_eval = 0

    def evaluate(fq_: np.ndarray, fu_: float, Rd_: np.ndarray) -> tuple[float, FilterOutput]:
        """Penalised log-likelihood: ``ll - adapt_penalty * (decades above the lower bounds)``."""
        nonlocal n_eval
        n_eval += 1
        o = run_filter(_with_noise(sub, fq_, fu_, Rd_, Su0[: sub.Y.shape[0]]), store=False)
        ll = o.loglik if o.fail_code == 0 and math.isfinite(o.loglik) else -math.inf
        up = float(np.sum(fq_ - lo_q)) + ((fu_ - lo_u) if have_u else 0.0)
        return ll - cfg.adapt_penalty * up, o

    best, out = evaluate(fq, fu, Rd)
    ll_start = best
    # factor index: 0..3 the Q blocks, 4 the command term; order: rates and velocities carry the information
    order = [3, 1] + ([4] if have_u else []) + [2, 0]

    def get(i: int) -> float:
        return fu if i == 4 else float(fq[i])

    def bounds_of(i: int) -> tuple[float, float]:
        return (lo_u, hi_u) if i == 4 else (lo_q, hi_q)

    def trial(i: int, v: float) -> tuple[float, FilterOutput]:
        if i == 4:
            return evaluate(fq, v, Rd)
        f2 = fq.copy()
        f2[i] = v
        return evaluate(f2, fu, Rd)

    def setv(i: int, v: float) -> None:
        nonlocal fu
        if i == 4:
            fu = v
        else:
            fq[i] = v

    for sweep in range(cfg.adapt_sweeps):
        ll_sweep = best
        if np.any(r_adapt) and out.Sd is not None:
            for _ in range(2):
                Sd, Nu = out.Sd[1:], out.Nu[1:]
                r_new = Rd + np.mean(Nu * Nu - Sd, axis=0)
                r_new = np.where(r_adapt, np.clip(r_new, rmins, rmaxs), Rd)
                if np.allclose(r_new, Rd, rtol=0.02, atol=0.0):
                    break
                l2, o2 = evaluate(fq, fu, r_new)
                if l2 > best:
                    best, out, Rd = l2, o2, r_new
                else:
                    break
        h = (1.0, 0.5, 0.25)[min(sweep, 2)]
        for i in order:
            lo, hi = bounds_of(i)
            x0 = get(i)
            pts = {x0: best}
            outs = {x0: out}
            for d in (+1.0, -1.0):
                x = min(max(x0 + d * h, lo), hi)
                if x in pts:
                    continue
                pts[x], outs[x] = trial(i, x)
                if pts[x] > best:  # walk on in this direction while it improves
                    while True:
                        x2 = min(max(x + d * h, lo), hi)
                        if x2 in pts:
                            break
                        pts[x2], outs[x2] = trial(i, x2)
                        if pts[x2] <= pts[x]:
                            break
                        x = x2
                    break
            xs = sorted(pts)
            xb = max(pts, key=lambda v: pts[v])
            j = xs.index(xb)
            if 0 < j < len(xs) - 1:  # parabola through the best and its neighbours
                xa, xc = xs[j - 1], xs[j + 1]
                la, lb, lc = pts[xa], pts[xb], pts[xc]
                den = (xb - xa) * (lb - lc) - (xb - xc) * (lb - la)
                if den != 0 and all(math.isfinite(v) for v in (la, lb, lc)):
                    xv = xb - 0.5 * ((xb - xa) ** 2 * (lb - lc) - (xb - xc) ** 2 * (lb - la)) / den
                    xv = min(max(xv, xa), xc)
                    if abs(xv - xb) > 0.02:
                        lv, ov = trial(i, xv)
                        pts[xv], outs[xv] = lv, ov
                        if lv > pts[xb]:
                            xb = xv
            if pts[xb] > best or xb == x0:
                setv(i, xb)
                best, out = pts[xb], outs[xb]
        if best - ll_sweep < cfg.adapt_tol:
            break
    at_upper = [Q_BLOCKS[i] for i in range(4) if fq[i] >= hi_q - 1e-9]
    if have_u and fu >= hi_u - 1e-9:
        at_upper.append("command")
    info = {
        "mode": "adaptive", "factors_decades": {**dict(zip(Q_BLOCKS, fq.tolist())), "command": fu if have_u else None},
        "density": dict(zip(Q_BLOCKS, (cfg.base_q * 10.0 ** fq).tolist())),
        "command_sigma_scale": 10.0 ** fu if have_u else 0.0,
        "meas_sigma_adapted": {c: float(math.sqrt(Rd[a])) for a, c in enumerate(pb.channels) if r_adapt[a]},
        "meas_sigma_at_floor": [c for a, c in enumerate(pb.channels) if r_adapt[a] and Rd[a] <= rmins[a] * 1.0001],
        "objective_gain": float(best - ll_start) if math.isfinite(best - ll_start) else None,
        "evaluations": n_eval, "samples": int(sub.Y.shape[0]), "seconds": time.perf_counter() - t0,
        "at_upper_bound": at_upper,
    }
    pb2 = _with_noise(pb, fq, fu, Rd, Su0)
    return replace(pb2, sigma=np.sqrt(Rd), q_info={**pb.q_info, **info}), info


def warm_up() -> None:
    """Compile (or load from the on-disk cache) the filter kernel on a tiny problem; no-op without numba."""
    if not HAVE_NUMBA:
        return
    from ..params import TABLE1 as _T

    n, m, N = 17, 6, 3
    spec = AugmentedSpec.build({"m": _T.m, "d": _T.d})
    x0 = np.concatenate([np.zeros(12), np.log([_T.Jx, _T.Jy, _T.Jz, _T.b, _T.k])])
    z = np.zeros
    # store=False: the arrays of the stored trajectory may then be (1, ...); a run with store=True needs (N, ...)
    _k_filter(z((N, m)), np.full((N, 4), 0.7), z((N, 4, 4)), np.array([0, 1, 2, 6, 7, 8], dtype=np.int64),
              np.array([False] * 5 + [True]), np.full(m, 1e-4), x0, np.eye(n), np.full(n, 1e-8), spec.Lu,
              spec.c, np.ascontiguousarray(QuadModel().layout.mixer_matrix(), dtype=float), 0.01, 9.81, False,
              True, False, z((N, n)), z((N, n)), z((N, m)), z(N), np.ones((N, m)), z((1, n)), z((1, n, n)),
              z((1, n, n)), z((1, n, n)), z((n, n)))
    eye = np.broadcast_to(np.eye(n), (N, n, n)).copy()
    _k_rts(z((N, n)), eye, z((N, n)), eye.copy(), eye.copy(), z((N, n)))


# ====================================================================================================== fit
def run_filterpy_reference(pb: EKFProblem) -> tuple[np.ndarray, np.ndarray, float]:
    """filterpy's ExtendedKalmanFilter on the same problem (transition, Jacobian, Q, R, x0, P0), for checking and
    timing :func:`run_filter` against an independent filter. Returns ``(X (N, n), P_last, seconds)``.

    The command-resolution term makes Q depend on the step; filterpy's Q is then set before each predict.
    filterpy is optional (a test dependency): without it this raises ConfigError.
    """
    try:
        from filterpy.kalman import ExtendedKalmanFilter
    except ImportError:
        raise ConfigError("run_filterpy_reference needs filterpy (pip install filterpy)") from None

    N, m = pb.Y.shape
    n = pb.x0.size
    Su = pb.Su if pb.Su is not None else np.zeros((N, 4, 4))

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
        if np.any(Su[k - 1] != 0):
            Q = np.diag(pb.Qd)
            x = f.x[:, 0]
            B = input_matrix(pb.model, x[:12], pb.spec.theta(x[12:])) * (2.0 * pb.U[k - 1] * pb.dt)
            Q[:12, :12] += B @ Su[k - 1] @ B.T
            f.Q = Q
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
        Anchors ``{name: value}`` (SI units). None or ``{}``: none - the five groups are estimated. Never taken
        from the flight's truth or metadata.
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
        ``states``: RTS-smoothed (or filtered) states, DataFrame ``t`` + 12 states. ``diagnostics``:
        ``param_history`` ({name: DataFrame t, value, std}), ``innovations`` (DataFrame t + channels), ``nis``
        (N-1,), ``nis_mean``, ``nis_bounds``, ``nis_consistent``, ``innovation_stats`` (per channel mean
        normalised square and lag-1 autocorrelation, with their tolerances), ``whiteness_ok``,
        ``log_likelihood``, ``steps_per_s``, ``filter_s``, ``backend``, ``estimated``, ``initial_source``,
        ``initial_values``, ``checks``, ``flight_kind``, ``process_noise`` (how Q was chosen: factors,
        densities, command term), ``process_noise_std_per_step``, ``meas_sigma`` (the R used), ``meas_floored``,
        ``sigma_inflation`` (the factors applied to the parameter covariance), ``param_log_cov``; for logs also
        ``lsq_cross_check``, ``hover_check`` and ``whiteness``.
        A failed (diverged) run says at which step and time, and why, and reports no number.
    """
    t_start = time.perf_counter()
    pb = build_problem(flight, known=known, bounds=bounds, initial=initial, config=config)
    cfg = pb.config
    if cfg.process_noise != "fixed":
        pb, _ = adapt_noise(pb)
    spec, prior, channels, sigma = pb.spec, pb.prior, pb.channels, np.sqrt(pb.Rd)
    warnings, init_source, known_note, z0 = list(pb.warnings), pb.initial_source, pb.known_note, pb.x0[12:]
    N, m = pb.Y.shape
    out = run_filter(pb)
    X, Pdiag, Nu, NIS, loglik = out.X, out.Pdiag, out.Nu, out.NIS, out.loglik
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
        hint = ("raise the measurement-noise floors (EKFConfig.r_floor_*) or the process noise (q_*): on a log the "
                "model error, not the reader's noise estimate, sets the scale" if pb.kind == "log" else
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

    # ---------------------------------------------------------------- states and parameter covariance
    Xs = X
    if store:
        Xs = smooth_states(out)
    zf = X[-1, 12:].copy()
    Cz = out.Plast[12:, 12:].copy()
    nis = NIS[1:]
    K = nis.shape[0]
    nis_mean, nis_bounds, nis_ok = _nis_test(nis, m, cfg.nis_alpha, cfg.nis_tol)
    ist = _innovation_stats(Nu, out.Sd, channels)
    nis_c_tol = 3.0 * math.sqrt(2.0 / K) + cfg.nis_channel_tol
    rho_tol = 3.0 / math.sqrt(K) + cfg.white_tol
    # a channel more precise than the lowest noise the filter allows (R matched down to its floor and still
    # NIS well below 1: a noise-free simulated channel) is used conservatively; its innovations are not tested
    floor_ch = set(pb.q_info.get("meas_sigma_at_floor", []) or [])
    precise = {c for c in floor_ch if ist["nis"].get(c, 1.0) < 1.0 - nis_c_tol}
    nis_joint, m_test = nis_mean, m
    if precise:
        # the joint NIS counts the precise channels, whose R is a floor above their noise (an upper bound: their
        # normalised squares sit well below 1 by construction); the consistency test is then that of the tested
        # channels alone: the sum of their normalised innovation squares (a channel at a floor is no evidence
        # on Q or on the model)
        tested = [j for j, c in enumerate(channels) if c not in precise]
        e = Nu[1:, tested] / np.sqrt(np.maximum(out.Sd[1:, tested], 1e-300))
        m_test = len(tested)
        nis_mean, nis_bounds, nis_ok = _nis_test(np.sum(e * e, axis=1), m_test, cfg.nis_alpha, cfg.nis_tol)
        ist["nis_test_channels"] = [channels[j] for j in tested]
    bad_nis_c = {c: v for c, v in ist["nis"].items() if abs(v - 1.0) > nis_c_tol and c not in precise}
    bad_rho = {c: v for c, v in ist["lag1"].items() if abs(v) > rho_tol and c not in precise}
    white_ok = not bad_rho
    if precise:
        warnings.append("channels " + ", ".join(sorted(precise, key=STATE_NAMES.index)) + " are more precise than "
                        "the lowest measurement noise the filter allows (mean normalised innovation square "
                        + ", ".join(f"{ist['nis'][c]:.2f}" for c in sorted(precise, key=STATE_NAMES.index))
                        + " at the floor r_min_*): used conservatively, their innovations are not tested")
    ist["untested_precise_channels"] = sorted(precise, key=STATE_NAMES.index)
    ist.update({"nis_tolerance": nis_c_tol, "lag1_tolerance": rho_tol})
    zstd = np.sqrt(np.maximum(Pdiag[:, 12:], 0.0))
    nis_ratio = max(1.0, nis_mean / m_test)
    inflation: dict[str, Any] = {"nis": nis_ratio}
    Cz = Cz * nis_ratio
    zstd = zstd * math.sqrt(nis_ratio)
    white: dict[str, Any] = {}
    if pb.kind == "log" and cfg.whiteness_correction:
        e_all = Nu[1:] / np.sqrt(np.maximum(out.Sd[1:], 1e-300))
        keep = [j for j, c in enumerate(channels) if c not in precise] or list(range(len(channels)))
        white = _whiteness(spec, tuple(channels[j] for j in keep), e_all[:, keep])
        fac = np.sqrt(np.asarray(white["variance_factor"]))
        Cz = Cz * np.outer(fac, fac)
        zstd = zstd * fac
        inflation["whiteness"] = list(white["variance_factor"])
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
        c_shr = rel_std[i] <= cfg.conv_shrink * math.sqrt(pb.P0[12 + i, 12 + i])
        c_drf = drift[i] <= cfg.conv_drift_sigma
        checks[nme] = {"rel_std": float(rel_std[i]), "drift_sigma": float(drift[i]),
                       "std_ok": bool(c_std), "shrunk": bool(c_shr), "stable": bool(c_drf)}
        if not c_std:
            reasons.append(f"{nme} relative std {rel_std[i]:.1%} > {cfg.conv_max_rel_std:.0%}")
        elif not c_shr:
            reasons.append(f"{nme} std barely shrank ({rel_std[i]:.1%}, prior "
                           f"{math.sqrt(pb.P0[12 + i, 12 + i]):.0%}): the data hardly inform it")
        if not c_drf:
            reasons.append(f"{nme} still drifting over the last {cfg.conv_tail:.0%} of the record "
                           f"({drift[i]:.1f} sigma > {cfg.conv_drift_sigma:g})")
    notes = []
    if not nis_ok:
        side = ("too large: innovations exceed what P and R predict (model error, bad initial guess or Q too small)"
                if nis_mean > nis_bounds[1] else "too small: Q or R larger than the data need")
        notes.append(f"mean NIS {nis_mean:.3f} outside [{nis_bounds[0]:.3f}, {nis_bounds[1]:.3f}] for {m_test} "
                     f"channels and {K} steps, {side}")
    if bad_nis_c:
        notes.append("normalised innovation square off 1 by more than "
                     f"{nis_c_tol:.2f} on " + ", ".join(f"{c} ({v:.2f})" for c, v in bad_nis_c.items()))
    for nt in notes:
        (reasons if cfg.require_nis else warnings).append(nt)
    if bad_rho:
        wn = ("innovations not white (lag-1 autocorrelation beyond " f"{rho_tol:.2f}: "
              + ", ".join(f"{c} {v:+.2f}" for c, v in bad_rho.items())
              + "): the model or the noise levels do not describe the data")
        (reasons if cfg.require_white else warnings).append(wn)
    for blk in pb.q_info.get("at_upper_bound", []) or []:
        reasons.append(f"process noise of the {blk} block at the upper end of its search range: the model does "
                       "not describe the data")
    for i, nme in enumerate(spec.names):
        if nme in prior.bounds:
            lo, hi = prior.bounds[nme]
            v = float(np.exp(zf[i]))
            if not (lo <= v <= hi):
                reasons.append(f"{nme}={v:.4g} outside its bounds {prior.bounds[nme]}")
    cross: dict[str, Any] = {}
    if pb.kind == "log" and pb.lsq is not None:
        cross, extra, Cz2 = _cross_check_lsq(spec, zf, Cz, pb.lsq, cfg.cross_check_sigma, cfg.cross_check_rel)
        reasons += extra
        if not white_ok:  # model error evident: the spread between two methods is part of the uncertainty
            Cz = Cz2
        else:
            for g in cross.values():
                g["variance_enlarged"] = False
    hover = _hover_check(flight, spec, zf, Cz, pb.model, cfg.hover_tolerance) if pb.kind == "log" else {}
    tail_note = ""
    if hover.get("text"):
        tail_note = " " + hover["text"]
        if not hover["within_tolerance"] and hover.get("references"):
            warnings.append(f"hover thrust fraction {hover['hover_thrust']:.3f} differs from every autopilot "
                            f"reference by more than {cfg.hover_tolerance:.0%} ({hover['text']})")
    qi = pb.q_info
    if qi.get("mode") == "adaptive":
        dens = ", ".join(f"{b} {v:.2g}" for b, v in qi["density"].items())
        cmd = (f", command resolution x{qi['command_sigma_scale']:.2g}" if qi.get("command_sigma_scale") else "")
        noise_note = f" Q by maximum likelihood (densities {dens}{cmd})"
    else:
        noise_note = " Q fixed"
    if qi.get("meas_sigma_adapted"):
        noise_note += "; R from the reader's noise estimate with floors, matched to the innovations"
    elif pb.kind == "log":
        noise_note += "; R from the reader's noise estimate with floors"
    noise_note += "."
    if reasons:
        status = "not_converged"
        message = ("EKF did not converge: " + "; ".join(reasons) + f". Initial guess from {init_source}; "
                   f"{known_note}." + noise_note + tail_note)
    else:
        status = "converged"
        message = (f"EKF converged ({N - 1} steps, {cfg.discretization}, mean NIS {nis_mean / m_test:.3f} x {m_test} "
                   "channels, "
                   f"innovations white: max |lag-1| "
                   f"{max(abs(v) for c, v in ist['lag1'].items() if c not in precise):.2f}"
                   + (f", {', '.join(sorted(precise, key=STATE_NAMES.index))} at their noise floor not tested"
                      if precise else "") + "); initial guess "
                   f"from {init_source}; {known_note}." + noise_note + tail_note)
    diag = {**base_diag, "param_history": hist, "innovations": innov, "nis": nis, "nis_mean": nis_mean,
            "nis_channels": m_test, "nis_mean_joint": nis_joint,
            "nis_bounds": nis_bounds, "nis_consistent": nis_ok, "innovation_stats": ist, "whiteness_ok": white_ok,
            "log_likelihood": float(loglik), "checks": checks, "smoothed": store, "param_log_cov": Cz,
            "sigma_inflation": inflation}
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
    """Lag-1 autocorrelation of the normalised innovations ``nu / sqrt(S)`` (K, m) per channel and the variance
    factor per estimated quantity. Normalised, because the filter weights each innovation by ``S^-1``: the raw
    innovations of a channel whose ``S`` changes over the record (a precise channel in hover and in manoeuvres)
    have an autocorrelation that the steps the filter counts least dominate (on smooth velocities raw 0.74 where
    the normalised ones show 0.2).

    The filter's covariance assumes white innovations; model error on a log makes them correlated, so each step
    carries less information than the filter counts. The AR(1) effective-sample-size factor
    ``(1 + rho) / (1 - rho)`` (``rho`` clipped to [0, 0.99]) of the channels that carry a group's information
    (rates for the torque groups, velocities for b/m; the first observed of them) multiplies that group's variance;
    physical parameters (anchored case) get the largest factor. A rho within the sampling spread of white noise
    (``2 / sqrt(K)``) counts as 0.
    """
    nu = nu - np.mean(nu, axis=0)
    K = max(nu.shape[0], 1)
    rho = {}
    for j, c in enumerate(channels):
        a, b = nu[:-1, j], nu[1:, j]
        den = math.sqrt(float(a @ a) * float(b @ b))
        rho[c] = float(a @ b) / den if den > 0 else 0.0
    noise_level = 2.0 / math.sqrt(K)

    def factor(chs: tuple[str, ...]) -> float:
        r = [rho[c] for c in chs if c in rho]
        if not r:
            r = list(rho.values())
        rr = max(r)
        rr = 0.0 if rr <= noise_level else min(rr, _RHO_MAX)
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


__all__ = ["AugmentedSpec", "EKFConfig", "EKFProblem", "FilterOutput", "HAVE_NUMBA", "Q_BLOCKS", "adapt_noise",
           "build_problem", "command_covariance", "command_resolution", "fit", "input_matrix", "run_filter", "rts_smoother",
           "transition_numpy", "user_cache_dir", "warm_up"]
