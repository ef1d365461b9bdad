"""The one sensitivity core: a held-command RK4 (or Euler) step of the model with its exact chained Jacobians.

One job: advance the state of :mod:`quadflow.model` by one sample interval and differentiate that step exactly
with respect to the state, the five groups ``theta`` and the commands. Every identifier that integrates or
differentiates the discrete-time model calls this module (least squares now; the EKF's transition and the PINN's
covariance map onto it, see below), so the step and its Jacobian are written once.

The step (:func:`step_into`, one sample, plain code)
----------------------------------------------------
``s_{k+1} = Phi(s_k, u_k, theta)``: ``substeps`` classical RK4 steps of ``dt / substeps`` with the command held
(zero-order hold), or explicit Euler (``rk4=False``). The derivatives are propagated through the stages by the
chain rule on the model's own analytic Jacobians (:func:`quadflow.model.jacobians_into`, ``A = df/ds``,
``G = df/dtheta``) and, for the commands, on the exact effect of each ``u_r^2`` (the model is affine in it:
``df/du_r = 2 u_r (f(s, e_r) - f(s, 0))``, from :func:`quadflow.model.deriv_into`). No finite differences, no
second copy of the equations: the stage derivatives come from ``deriv_into`` and ``jacobians_into``.

``D`` (12, nd) receives ``d s_{k+1} / d (s_k, theta, u_k)``, columns ``[0:12]`` state, ``[12:17]`` groups,
``[17:21]`` commands; ``nd`` (0, 12, 17 or 21) chooses what is computed (0: the step only).

Backends
--------
The same function runs as plain Python on numpy arrays (``backend="numpy"``) and compiled by numba
(``backend="numba"``; ``"auto"`` picks numba when installed). Its helpers are model.py's plain functions
(registered with ``numba.extending.register_jitable``) and one matrix product :func:`_mm` whose compiled form
is an ``numba.extending.overload`` (loops skipping the zeros of the sparse ``A``; numpy's ``dot`` in Python).
The compiled entry points use numba's on-disk cache (``cache=True``), where numba puts it: ``NUMBA_CACHE_DIR``
when the *caller* set it (:func:`user_cache_dir` suggests a folder), else the package's ``__pycache__``, else
numba's own user-wide cache folder. quadflow sets no environment variable (no process-wide side effect); numba's
public API has no per-function cache folder. Each entry point is a closure over a fingerprint of model.py's
kernel code (:func:`model_code_key`) because numba keys a cached function on its own source file only (an
edited model.py must recompile); compiled callers in other files use :func:`core_code_key`.

Python API
----------
:func:`rk4_step` (one sample), :func:`step_jacobians` (batched over samples: the PINN covariance's many
segments), :func:`transition` (the EKF's augmented form with log-parameters ``theta = exp(c + L z)``),
:func:`simulate` (free run, states only), :func:`model_jacobians` (batched continuous-time ``A, G``).

How the existing copies map onto it (tests/test_sensitivity.py holds them equal to 1e-12)
----------------------------------------------------------------------------------------
- ``ekf._transition_impl(x, u, Lu, cvec, mix, dt, gravity, small_angle, rk4, xn, Phi)`` =
  :func:`augmented_transition_into` (same arguments, same order); ``ekf.transition_numpy(model, x, u, spec, dt,
  discretization)`` = :func:`transition` ``(model, x, u, spec.Lu, spec.c, dt, discretization)``;
  ``ekf._fjac_impl`` = ``deriv_into`` + ``jacobians_into`` (what :func:`step_into` calls per stage).
- ``pinn.one_step_jacobians(model, S, U, theta, dt, substeps)`` and ``pinn.step_jacobians(..., inputs=)`` =
  :func:`step_jacobians` (same arguments).
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
import types
from typing import Any

import numpy as np

from . import model as _model
from .errors import ConfigError
from .model import QuadModel, deriv_into, jacobians_into

ND_STATE, ND_THETA, ND_INPUT = 12, 17, 21
"""Column counts of ``D`` for: state Jacobian only, state + groups, state + groups + commands."""


# ====================================================================================================== compile cache
def user_cache_dir() -> str:
    """A folder for quadflow's numba cache, for a caller (an application's entry point, a benchmark) to set as
    ``NUMBA_CACHE_DIR`` before numba is imported: ``$QUADFLOW_CACHE_DIR/numba`` if set, else the platform's user
    cache folder (``$XDG_CACHE_HOME`` or ``~/.cache`` on Linux, ``~/Library/Caches`` on macOS, ``%LOCALAPPDATA%``
    on Windows) + ``quadflow/numba``. The library itself sets nothing."""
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


def code_key(functions: Any) -> str:
    """Fingerprint (sha256 hex) of the code of ``functions``: bytecode, constants (nested code included) and
    names, in order. numba keys a cached function on its own source file only ("Cache invalidation fails to
    recognize changes in functions defined in a different file", numba docs on ``cache=True``): an entry point
    that compiles functions of other files is made a closure over such a key so that an edit recompiles."""
    h = hashlib.sha256()

    def add(code: types.CodeType) -> None:
        h.update(code.co_code)
        h.update(repr((code.co_names, code.co_varnames)).encode())
        for c in code.co_consts:
            if isinstance(c, types.CodeType):
                add(c)
            else:
                h.update(repr(c).encode())

    for fn in functions:
        add(fn.__code__)
    return h.hexdigest()


def model_code_key() -> str:
    """:func:`code_key` of the model.py code compiled here: :func:`quadflow.model.deriv_into`,
    :func:`quadflow.model.jacobians_into` and :data:`quadflow.model.KERNEL_HELPERS` (read at call time)."""
    return code_key((deriv_into, jacobians_into, *_model.KERNEL_HELPERS))


def core_code_key() -> str:
    """:func:`code_key` of everything a compiled caller of this module's plain functions compiles in: model.py's
    kernel code and this module's step (:data:`CORE_FUNCTIONS`). For entry points defined in other files (the
    EKF's kernel), whose numba cache would not see an edit here or in model.py."""
    return code_key((deriv_into, jacobians_into, *_model.KERNEL_HELPERS, *CORE_FUNCTIONS))


try:  # optional accelerator: the same functions compiled
    import numba as _numba
    import numba.extending as _nbext

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - depends on the environment
    _numba = None  # type: ignore[assignment]  # the module or None: HAVE_NUMBA says which
    _nbext = None  # type: ignore[assignment]
    HAVE_NUMBA = False


# ====================================================================================================== the step
def _mm(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> None:
    """``C = A @ B`` (numpy's dot in Python; compiled: :func:`_mm_loops`)."""
    np.dot(A, B, out=C)


def _mm_loops(A, B, C):  # pragma: no cover - compiled (same signature as the overload)
    """``C = A @ B`` with plain loops skipping the zeros of ``A`` (the model's Jacobian is sparse; faster to
    compile and to run for 12 x 21 than a BLAS call)."""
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


def _input_jacobian_into(B: np.ndarray, s: np.ndarray, u: np.ndarray, th: np.ndarray, mix: np.ndarray,
                         small_angle: bool, gravity: float, f0: np.ndarray, f1: np.ndarray, ue: np.ndarray) -> None:
    """``B = df/du`` (12, 4) at ONE sample: ``2 u_r (f(s, e_r) - f(s, 0))`` (exact: f is affine in each
    ``u_r^2``). ``f0``, ``f1`` (12,), ``ue`` (4,): work arrays."""
    input_jacobian_into(B, s, u, th, mix, small_angle, gravity, 1.0, f0, f1, ue)


def input_jacobian_into(B: np.ndarray, s: np.ndarray, u: np.ndarray, th: np.ndarray, mix: np.ndarray,
                        small_angle: bool, gravity: float, scale: float, f0: np.ndarray, f1: np.ndarray,
                        ue: np.ndarray) -> None:
    """``B = scale df/du`` (12, 4) at ONE sample, column r ``(2 u_r scale) (f(s, e_r) - f(s, 0))`` (exact: f is
    affine in each ``u_r^2``; ``scale = dt`` gives the effect of the command over one step, the EKF's
    command-resolution term). ``f0``, ``f1`` (12,), ``ue`` (4,): work arrays. Plain code."""
    for r in range(4):
        ue[r] = 0.0
    deriv_into(f0, s, ue, th, mix, small_angle, gravity)
    for r in range(4):
        ue[r] = 1.0
        deriv_into(f1, s, ue, th, mix, small_angle, gravity)
        ue[r] = 0.0
        c = 2.0 * u[r] * scale
        for i in range(12):
            B[i, r] = c * (f1[i] - f0[i])


def step_into(sn: np.ndarray, D: np.ndarray, s: np.ndarray, u: np.ndarray, th: np.ndarray, mix: np.ndarray,
              dt: float, substeps: int, gravity: float, small_angle: bool, rk4: bool) -> None:
    """ONE sample: ``sn`` (12,) = the state after ``dt`` [s] from ``s`` (12,) with command ``u`` (4,) held and
    groups ``th`` (5,), ``mix`` (4, 4) the layout's mixer matrix; ``D`` (12, nd) = ``d sn / d (s, th, u)``
    (module docstring; nd = 0 computes the step only). ``substeps`` RK4 steps of ``dt / substeps`` (``rk4``
    True) or explicit Euler steps. Plain code (numpy in Python, compiled by numba)."""
    _step_core(sn, D, s, u, th, np.empty((5, 0)), mix, dt, substeps, gravity, small_angle, rk4)


def _step_core(sn: np.ndarray, D: np.ndarray, s: np.ndarray, u: np.ndarray, th: np.ndarray, Gz: np.ndarray,
               mix: np.ndarray, dt: float, substeps: int, gravity: float, small_angle: bool, rk4: bool) -> None:
    """:func:`step_into` with the parameter columns optionally taken with respect to other parameters ``z``:
    ``Gz`` (5, q) = ``d theta / d z``; q = 0: none (columns ``[12:17]`` are ``d/d theta``); q > 0: columns
    ``[12:12+q]`` are ``d sn / d z``, the chain applied in every stage (``df/dz = G Gz``), as the EKF's
    augmented transition has always propagated it (:func:`augmented_transition_into`); input columns, if any,
    follow the parameter columns."""
    nd = D.shape[1]
    q = Gz.shape[1]
    npar = q if q > 0 else 5
    GG = np.empty((12, npar))
    fo = np.empty(12)
    A = np.empty((12, 12))
    G = np.empty((12, 5))
    Bu = np.empty((12, 4))
    f0 = np.empty(12)
    f1 = np.empty(12)
    ue = np.empty(4)
    Dk = np.empty((12, nd))
    Dx = np.empty((12, nd))
    Dsum = np.empty((12, nd))
    ksum = np.empty(12)
    kprev = np.zeros(12)
    x = np.empty(12)
    sn[:] = s
    if nd > 0:
        D[:, :] = 0.0
        for i in range(12):
            D[i, i] = 1.0
    h = dt / substeps
    ns = 4 if rk4 else 1
    for _ in range(substeps):
        ksum[:] = 0.0
        if nd > 0:
            Dsum[:, :] = 0.0
        for stage in range(ns):
            c = 0.0 if stage == 0 else (1.0 if stage == 3 else 0.5)
            w = 1.0 if (stage == 0 or stage == 3) else 2.0
            if stage == 0:
                x[:] = sn
            else:
                x[:] = sn + (c * h) * kprev
            deriv_into(fo, x, u, th, mix, small_angle, gravity)
            if nd > 0:
                jacobians_into(A, G, x, u, th, mix, small_angle)
                if stage == 0:
                    Dx[:, :] = D
                else:
                    Dx[:, :] = D + (c * h) * Dk
                _mm(A, Dx, Dk)  # Dk = A dx/d(s, th, u) + the explicit parts below
                if nd > 12:
                    if q > 0:
                        _mm(G, Gz, GG)
                        Dk[:, 12:12 + q] += GG
                    else:
                        Dk[:, 12:17] += G
                if nd > 12 + npar:
                    _input_jacobian_into(Bu, x, u, th, mix, small_angle, gravity, f0, f1, ue)
                    Dk[:, 12 + npar:16 + npar] += Bu
                Dsum += w * Dk
            kprev[:] = fo
            ksum += w * fo
        if rk4:
            sn[:] = sn + (h / 6.0) * ksum
            if nd > 0:
                D[:, :] = D + (h / 6.0) * Dsum
        else:
            sn[:] = sn + h * ksum
            if nd > 0:
                D[:, :] = D + h * Dsum


def augmented_transition_into(x: np.ndarray, u: np.ndarray, Lu: np.ndarray, cvec: np.ndarray, mix: np.ndarray,
                              dt: float, gravity: float, small_angle: bool, rk4: bool, xn: np.ndarray,
                              Phi: np.ndarray) -> None:
    """The EKF's augmented transition of ONE sample: ``x = [s (12), z (p)]`` with groups
    ``theta = exp(cvec + Lu z)`` (``Lu`` (5, p), ``cvec`` (5,)), parameters constant: ``xn`` (n,) the next state,
    ``Phi`` (n, n) = ``d xn / d x`` exact (``d s'/d z`` chained through every stage with ``d theta / d z =
    diag(theta) Lu``: the EKF's arithmetic, bit for bit). Plain code."""
    n = x.shape[0]
    npar = n - 12
    th = np.empty(5)
    for i in range(5):
        acc = cvec[i]
        for j in range(npar):
            acc += Lu[i, j] * x[12 + j]
        th[i] = math.exp(acc)
    Gz = np.empty((5, npar))  # d theta / d z = diag(theta) Lu
    for i in range(5):
        for j in range(npar):
            Gz[i, j] = th[i] * Lu[i, j]
    D = np.empty((12, n))
    sn = np.empty(12)
    _step_core(sn, D, x[:12], u, th, Gz, mix, dt, 1, gravity, small_angle, rk4)
    Phi[:, :] = 0.0
    for i in range(n):
        Phi[i, i] = 1.0
    Phi[:12, :] = D
    xn[:12] = sn
    xn[12:] = x[12:]


def steps_into(Sn: np.ndarray, D: np.ndarray, S: np.ndarray, U: np.ndarray, th: np.ndarray, mix: np.ndarray,
               dt: float, substeps: int, gravity: float, small_angle: bool, rk4: bool) -> None:
    """:func:`step_into` for every sample: ``Sn`` (N, 12), ``D`` (N, 12, nd) from ``S`` (N, 12), ``U`` (N, 4)."""
    for k in range(S.shape[0]):
        step_into(Sn[k], D[k], S[k], U[k], th, mix, dt, substeps, gravity, small_angle, rk4)


def simulate_into(out: np.ndarray, s0: np.ndarray, U: np.ndarray, th: np.ndarray, mix: np.ndarray, dt: float,
                  substeps: int, gravity: float, small_angle: bool, progress: np.ndarray) -> None:
    """Free run: ``out[0] = s0``, ``out[k + 1]`` = RK4 step of ``out[k]`` with ``U[k]`` held (``out`` (N + 1, 12),
    ``U`` (N, 4)). From the first non-finite state on, the rows are NaN. ``progress[0]`` (int array (1,)) is the
    row being computed (N + 1 when done), so a caller can NaN the rest if plain-Python ``math`` raised."""
    D = np.empty((12, 0))
    out[0] = s0
    n = U.shape[0]
    for k in range(n):
        progress[0] = k + 1
        ok = True
        for i in range(12):
            if not math.isfinite(out[k, i]):
                ok = False
        if not ok:
            out[k:, :] = np.nan
            progress[0] = n + 1
            return
        step_into(out[k + 1], D, out[k], U[k], th, mix, dt, substeps, gravity, small_angle, True)
    progress[0] = n + 1


def jacobians_batch_into(A: np.ndarray, G: np.ndarray, S: np.ndarray, U: np.ndarray, th: np.ndarray,
                         mix: np.ndarray, small_angle: bool) -> None:
    """:func:`quadflow.model.jacobians_into` at every sample: ``A`` (N, 12, 12), ``G`` (N, 12, 5)."""
    for k in range(S.shape[0]):
        jacobians_into(A[k], G[k], S[k], U[k], th, mix, small_angle)


matmul_into = _mm
"""Public name of :func:`_mm` (``C = A @ B`` into ``C``; compiled: loops skipping the zeros of ``A``)."""


CORE_FUNCTIONS: tuple[Any, ...] = (_mm_loops, input_jacobian_into, _input_jacobian_into, _step_core, step_into,
                                   augmented_transition_into)
"""This module's plain functions that compiled callers compile in (part of :func:`core_code_key`)."""


# ====================================================================================================== compiled
if HAVE_NUMBA:
    for _helper in (deriv_into, jacobians_into, *_model.KERNEL_HELPERS, input_jacobian_into, _input_jacobian_into,
                    _step_core, step_into,
                    augmented_transition_into, simulate_into):
        _nbext.register_jitable(_helper)

    @_nbext.overload(_mm)
    def _mm_overload(A, B, C):  # pragma: no cover - compiled
        return _mm_loops


_MODEL_KEY_INT = int(model_code_key()[:15], 16)


def _entry_points(key: int) -> dict[str, Any]:
    """Compiled entry points (closures over the model-code ``key`` so that numba's cache index changes with
    model.py), cached on disk; without numba, empty."""

    def k_step(sn, D, s, u, th, mix, dt, substeps, gravity, small_angle, rk4):  # pragma: no cover - compiled
        if key == -1:  # never true: references the key so that it is part of the closure
            return
        step_into(sn, D, s, u, th, mix, dt, substeps, gravity, small_angle, rk4)

    def k_steps(Sn, D, S, U, th, mix, dt, substeps, gravity, small_angle, rk4):  # pragma: no cover - compiled
        if key == -1:
            return
        for k in range(S.shape[0]):
            step_into(Sn[k], D[k], S[k], U[k], th, mix, dt, substeps, gravity, small_angle, rk4)

    def k_transition(x, u, Lu, cvec, mix, dt, gravity, small_angle, rk4, xn, Phi):  # pragma: no cover
        if key == -1:
            return
        augmented_transition_into(x, u, Lu, cvec, mix, dt, gravity, small_angle, rk4, xn, Phi)

    def k_simulate(out, s0, U, th, mix, dt, substeps, gravity, small_angle, progress):  # pragma: no cover
        if key == -1:
            return
        simulate_into(out, s0, U, th, mix, dt, substeps, gravity, small_angle, progress)

    def k_jacobians(A, G, S, U, th, mix, small_angle):  # pragma: no cover - compiled
        if key == -1:
            return
        for k in range(S.shape[0]):
            jacobians_into(A[k], G[k], S[k], U[k], th, mix, small_angle)

    fns = {"step": k_step, "steps": k_steps, "transition": k_transition, "simulate": k_simulate,
           "jacobians": k_jacobians}
    if not HAVE_NUMBA:
        return {}
    jit = _numba.njit(nogil=True, cache=True, error_model="numpy")  # inf/nan, not ZeroDivisionError (kernel.py)
    return {k: jit(f) for k, f in fns.items()}


_COMPILED = _entry_points(_MODEL_KEY_INT)


def _use_numba(backend: str) -> bool:
    if backend not in ("auto", "numpy", "numba"):
        raise ConfigError(f"backend must be 'auto', 'numpy' or 'numba', got {backend!r}")
    if backend == "numba" and not HAVE_NUMBA:
        raise ConfigError("backend='numba' needs numba installed (pip install numba); use backend='numpy'")
    return backend != "numpy" and HAVE_NUMBA


def _f64(a: Any, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.ascontiguousarray(a, dtype=np.float64)
    if arr.shape[arr.ndim - len(shape_tail):] != shape_tail:
        raise ConfigError(f"{name} must have trailing shape {shape_tail}, got {arr.shape}")
    return arr


def _check_dt(dt: float, substeps: int) -> None:
    if not (isinstance(dt, (int, float, np.floating)) and math.isfinite(dt) and dt > 0):
        raise ConfigError(f"dt must be a finite number > 0 [s], got {dt!r}")
    if not (isinstance(substeps, (int, np.integer)) and not isinstance(substeps, bool) and substeps >= 1):
        raise ConfigError(f"substeps must be an integer >= 1, got {substeps!r}")


def _nd(wrt: tuple[str, ...] | str) -> int:
    wrt = (wrt,) if isinstance(wrt, str) else tuple(wrt)
    bad = [w for w in wrt if w not in ("state", "theta", "input")]
    if bad:
        raise ConfigError(f"wrt must name 'state', 'theta', 'input', got {bad}")
    return ND_INPUT if "input" in wrt else (ND_THETA if "theta" in wrt else (ND_STATE if "state" in wrt else 0))


# ====================================================================================================== Python API
def rk4_step(model: QuadModel, s: Any, u: Any, theta: Any, dt: float, substeps: int = 1, *,
             wrt: tuple[str, ...] = ("state", "theta"), discretization: str = "rk4",
             backend: str = "auto") -> tuple[np.ndarray, ...]:
    """One held-command step of ONE sample and its exact Jacobians.

    ``s`` (12,), ``u`` (4,), ``theta`` (5,), ``dt`` [s]. Returns ``(s_next (12,), d/ds (12, 12)[, d/dtheta (12, 5)
    [, d/du (12, 4)]])`` as far as ``wrt`` asks (``()``: only ``s_next``). ``discretization`` "rk4" or "euler".
    """
    _check_dt(dt, substeps)
    if discretization not in ("rk4", "euler"):
        raise ConfigError(f"discretization must be 'rk4' or 'euler', got {discretization!r}")
    nd = _nd(wrt) if wrt else 0
    s, u, th = _f64(s, (12,), "s"), _f64(u, (4,), "u"), _f64(theta, (5,), "theta")
    sn = np.empty(12)
    D = np.empty((12, nd))
    args = (sn, D, s, u, th, model._mix_array, float(dt), int(substeps), float(model.gravity),
            bool(model.small_angle), discretization == "rk4")
    (_COMPILED["step"] if _use_numba(backend) else step_into)(*args)
    return (sn,) + _split(D, nd)


def _split(D: np.ndarray, nd: int) -> tuple[np.ndarray, ...]:
    out: tuple[np.ndarray, ...] = ()
    if nd >= ND_STATE:
        out += (D[..., :12],)
    if nd >= ND_THETA:
        out += (D[..., 12:17],)
    if nd >= ND_INPUT:
        out += (D[..., 17:21],)
    return out


def step_jacobians(model: QuadModel, S: Any, U: Any, theta: Any, dt: float, substeps: int = 1, *,
                   inputs: bool = False, backend: str = "auto", next_states: bool = False) -> tuple[np.ndarray, ...]:
    """Exact Jacobians of the held-command RK4 step at every sample (batched: e.g. the PINN covariance).

    ``S`` (N, 12), ``U`` (N, 4), ``theta`` (5,), ``dt`` [s]. Returns ``(dPhi/ds (N, 12, 12), dPhi/dtheta (N, 12, 5))``,
    with ``inputs=True`` also ``dPhi/du (N, 12, 4)``, and with ``next_states=True`` the stepped states (N, 12)
    first.
    """
    _check_dt(dt, substeps)
    S, U, th = _f64(S, (12,), "S"), _f64(U, (4,), "U"), _f64(theta, (5,), "theta")
    if S.ndim != 2 or U.shape != (S.shape[0], 4):
        raise ConfigError(f"S must be (N, 12) and U (N, 4), got {S.shape} and {U.shape}")
    nd = ND_INPUT if inputs else ND_THETA
    Sn = np.empty_like(S)
    D = np.empty((S.shape[0], 12, nd))
    args = (Sn, D, S, U, th, model._mix_array, float(dt), int(substeps), float(model.gravity),
            bool(model.small_angle), True)
    with np.errstate(all="ignore"):
        (_COMPILED["steps"] if _use_numba(backend) else steps_into)(*args)
    return ((Sn,) if next_states else ()) + _split(D, nd)


def transition(model: QuadModel, x: Any, u: Any, Lu: Any, cvec: Any, dt: float, discretization: str = "rk4", *,
               backend: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """The EKF's augmented transition ``(x_next (n,), Phi = d x_next / d x (n, n))`` for ``x = [s (12), z (p)]``,
    ``theta = exp(cvec + Lu z)`` (``Lu`` (5, p), ``cvec`` (5,)), command ``u`` (4,) held over ``dt`` [s]."""
    _check_dt(dt, 1)
    if discretization not in ("rk4", "euler"):
        raise ConfigError(f"discretization must be 'rk4' or 'euler', got {discretization!r}")
    x = np.ascontiguousarray(x, dtype=np.float64)
    if x.ndim != 1 or x.shape[0] < 12:
        raise ConfigError(f"x must be (12 + p,), got {x.shape}")
    u, cvec = _f64(u, (4,), "u"), _f64(cvec, (5,), "cvec")
    Lu = _f64(Lu, (x.shape[0] - 12,), "Lu").reshape(5, x.shape[0] - 12)
    xn = np.empty_like(x)
    Phi = np.empty((x.shape[0], x.shape[0]))
    args = (x, u, Lu, cvec, model._mix_array, float(dt), float(model.gravity), bool(model.small_angle),
            discretization == "rk4", xn, Phi)
    (_COMPILED["transition"] if _use_numba(backend) else augmented_transition_into)(*args)
    return xn, Phi


def simulate(model: QuadModel, s0: Any, U: Any, dt: float, theta: Any, substeps: int = 1, *,
             backend: str = "auto") -> np.ndarray:
    """Free-run simulation (states only): ``s0`` (12,), ``U`` (N, 4) with ``U[k]`` held over ``[t_k, t_k + dt)``;
    returns states (N + 1, 12) at ``t_0 .. t_N`` (:meth:`QuadModel.simulate`'s contract, the same RK4 to
    rounding). A diverging model gives NaN from the first non-finite state on."""
    _check_dt(dt, substeps)
    s0, U, th = _f64(s0, (12,), "s0"), _f64(U, (4,), "U"), _f64(theta, (5,), "theta")
    if U.ndim != 2:
        raise ConfigError(f"U must be (N, 4), got {U.shape}")
    out = np.empty((U.shape[0] + 1, 12))
    progress = np.zeros(1, dtype=np.int64)
    args = (out, s0, U, th, model._mix_array, float(dt), int(substeps), float(model.gravity),
            bool(model.small_angle), progress)
    if _use_numba(backend):
        _COMPILED["simulate"](*args)
        return out
    with np.errstate(all="ignore"):
        try:
            simulate_into(*args)
        except (ValueError, OverflowError, ZeroDivisionError):  # plain-Python math on inf: the model diverged
            out[int(progress[0]):] = np.nan
    return out


def model_jacobians(model: QuadModel, S: Any, U: Any, theta: Any, *, backend: str = "auto"
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time Jacobians of :meth:`QuadModel.f` at every sample: ``(A (N, 12, 12), G (N, 12, 5))``."""
    S, U, th = _f64(S, (12,), "S"), _f64(U, (4,), "U"), _f64(theta, (5,), "theta")
    A = np.empty((S.shape[0], 12, 12))
    G = np.empty((S.shape[0], 12, 5))
    args = (A, G, S, U, th, model._mix_array, bool(model.small_angle))
    (_COMPILED["jacobians"] if _use_numba(backend) else jacobians_batch_into)(*args)
    return A, G


def warm_up() -> None:
    """Compile (or load from the on-disk cache) the entry points on a tiny problem; no-op without numba."""
    if not HAVE_NUMBA:
        return
    m = QuadModel()
    th = np.array([5.0, 20.0, 20.0, 1.0, 1.5])
    s = np.zeros(12)
    u = np.full(4, 0.5)
    rk4_step(m, s, u, th, 0.01, wrt=("state", "theta", "input"))
    step_jacobians(m, s[None], u[None], th, 0.01, inputs=True)
    transition(m, np.zeros(14), u, np.zeros((5, 2)), np.log(th), 0.01)
    simulate(m, s, u[None], 0.01, th)
    model_jacobians(m, s[None], u[None], th)


__all__ = ["CORE_FUNCTIONS", "HAVE_NUMBA", "ND_INPUT", "ND_STATE", "ND_THETA", "augmented_transition_into",
           "code_key", "core_code_key", "input_jacobian_into", "matmul_into", "model_code_key",
           "model_jacobians", "rk4_step", "simulate", "simulate_into", "step_into", "step_jacobians", "steps_into",
           "transition", "user_cache_dir", "warm_up"]
