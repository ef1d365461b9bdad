"""Performance indices (paper Section 4.2) and free-run prediction error (DESIGN.md §4). numpy/pandas only, no I/O.

Indices per output variable, error ``e_k = y_ref(t_k) - y(t_k)`` over N samples of a uniform grid (step dt)::

    MAE = (1/N) sum |e_k|          MSE = (1/N) sum e_k^2
    convention "integral" (default; rectangle rule on the uniform grid, t measured from the first sample):
        ISE = sum e_k^2 dt         IAE = sum |e_k| dt         ITAE = sum t_k |e_k| dt
    convention "paper" (what the paper's Tables 2-7 hold: sums over samples, t_k in seconds):
        ISE = sum e_k^2            IAE = sum |e_k|            ITAE = sum t_k |e_k|

so ISE, IAE and ITAE of the two conventions differ by exactly the factor dt. Evidence for the paper's
convention (Tables 2-7, a 15 s mission at 100 Hz; :func:`paper_ratios` recomputes it): IAE/MAE = 1498.7-1505.6
in all 12 rows (an integral would give 15, the duration in s), i.e. sums over N = 1500 samples; ISE/MSE =
1447-1519 in 8 rows, but 944/948 (phi) and 845/1054 (psi): those four rows are internally inconsistent in the
paper (ISE and MSE cannot both be over the same 1500 samples), so they cannot be reproduced exactly by any
convention. ITAE/IAE = 7.29-8.49 (mean 7.92): a time-weighted mean time in seconds inside the 15 s record (a
sample index k would give ~750, an integral ITAE over a summed IAE ~0.08), so ITAE = sum t_k |e_k| with t_k in
seconds, not multiplied by dt.

Free-run prediction (:func:`free_run_prediction`): the identified model simulated on the commands alone over a
held-out segment. An open-loop quadrotor is unstable (a small attitude error integrates twice into position),
so a single free run over many seconds measures the instability rather than the model: the segment is cut
into consecutive windows of ``horizon_s`` seconds (default 1 s), each re-initialised from the reference state
at its start, and the indices are computed over the concatenated predictions. ``horizon_s=None`` runs one free
run over the whole segment.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from ._validate import check_number
from .errors import ConfigError
from .flight import Flight
from .model import OUTPUT_NAMES, STATE_NAMES, QuadModel
from .numerics import estimate_noise, smooth_states, smoothing_window, wrap_angle_error

__all__ = [
    "CONVENTIONS", "FreeRunResult", "INDEX_NAMES", "PAPER_TABLES", "free_run_prediction", "indices_from_result_states",
    "paper_ratios", "performance_indices",
]

INDEX_NAMES: tuple[str, ...] = ("MAE", "MSE", "ISE", "IAE", "ITAE")
CONVENTIONS: dict[str, str] = {
    "integral": "integrals over time (rectangle rule, x dt): ISE = sum e^2 dt, IAE = sum |e| dt, "
                "ITAE = sum t |e| dt",
    "paper": "the paper's sums over samples: ISE = sum e^2, IAE = sum |e|, ITAE = sum t_k |e_k| (t in s)",
}

PAPER_TABLES: dict[str, dict[str, tuple[float, float, float, float, float]]] = {
    # variable: {method: (MAE, MSE, ISE, IAE, ITAE)}  -- paper Tables 2-7, 15 s mission at 100 Hz
    "x": {"EKF": (0.0514, 0.0039, 5.8711, 77.17, 599.94), "PINNs": (0.0367, 0.0022, 3.3427, 55.07, 432.52)},
    "y": {"EKF": (0.0533, 0.0047, 7.0927, 79.96, 638.23), "PINNs": (0.0426, 0.0033, 4.8822, 64.0, 543.46)},
    "z": {"EKF": (0.0198, 5.85e-04, 0.8786, 29.71, 229.05), "PINNs": (0.0135, 2.99e-04, 0.4491, 20.3, 147.99)},
    "phi": {"EKF": (0.0133, 4.4527e-04, 0.4204, 20.02, 163.38),
            "PINNs": (0.0103, 2.801e-04, 0.2656, 15.44, 128.97)},
    "theta": {"EKF": (0.0107, 1.81e-04, 0.2718, 16.11, 130.64),
              "PINNs": (0.0085, 1.27e-04, 0.1838, 12.78, 102.45)},
    "psi": {"EKF": (0.0234, 8.92e-04, 0.7541, 35.07, 269.87), "PINNs": (0.0149, 5.53e-04, 0.5828, 22.39, 170.66)},
}
"""The paper's Tables 2-7 (x, y, z in m; phi, theta, psi in rad), for checking the convention."""


def paper_ratios() -> pd.DataFrame:
    """IAE/MAE, ISE/MSE and ITAE/IAE of every row of the paper's Tables 2-7 (rows "var/method")."""
    rows = {}
    for var, d in PAPER_TABLES.items():
        for meth, (mae, mse, ise, iae, itae) in d.items():
            rows[f"{var}/{meth}"] = {"IAE/MAE": iae / mae, "ISE/MSE": ise / mse, "ITAE/IAE": itae / iae}
    return pd.DataFrame.from_dict(rows, orient="index")


def _as_2d(a: Any, what: str) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ConfigError(f"{what} must have shape (N,) or (N, k), got {arr.shape}")
    return arr


def performance_indices(
    t: Sequence[float] | np.ndarray,
    y_ref: Sequence[float] | np.ndarray,
    y: Sequence[float] | np.ndarray,
    *,
    names: Sequence[str] = OUTPUT_NAMES,
    convention: str = "integral",
    label: str = "",
    time_tolerance: float = 1e-6,
) -> pd.DataFrame:
    """MAE, MSE, ISE, IAE, ITAE of ``y`` against ``y_ref`` per variable.

    Parameters
    ----------
    t
        (N,) sample times [s], uniform step dt (N >= 2). ITAE weights by ``t_k - t_0`` (time from the first
        sample of the evaluated series).
    y_ref, y
        (N, k) or (N,): reference and model output, in the variables' units (m, rad).
    names
        k variable names (rows of the result); default x y z phi theta psi.
    convention
        "integral" (default, x dt) or "paper" (sums over samples); see the module docstring.
    label
        Free text stored in ``attrs["label"]`` (e.g. the method and the segment).

    Returns
    -------
    pandas.DataFrame
        Rows = variables, columns MAE MSE ISE IAE ITAE (units: u, u^2, u^2 s, u s, u s^2 for "integral";
        u, u^2, u^2, u, u s for "paper"). ``attrs``: convention, convention_description, label, dt, n.
        A non-finite prediction (diverged model) gives NaN indices for that variable.
    """
    if convention not in CONVENTIONS:
        raise ConfigError(f"convention must be one of {sorted(CONVENTIONS)}, got {convention!r}")
    tt = np.asarray(t, dtype=float).reshape(-1)
    yr = _as_2d(y_ref, "y_ref")
    yy = _as_2d(y, "y")
    names = list(names)
    if yr.shape != yy.shape:
        raise ConfigError(f"y_ref {yr.shape} and y {yy.shape} must have the same shape")
    if yr.shape[0] != tt.shape[0]:
        raise ConfigError(f"t has {tt.shape[0]} samples but y has {yr.shape[0]}")
    if yr.shape[1] != len(names):
        if yr.shape[1] == 1 and len(names) != 1:
            names = names[:1] if names else ["y"]
        if yr.shape[1] != len(names):
            raise ConfigError(f"names has {len(names)} entries but y has {yr.shape[1]} columns")
    if tt.shape[0] < 2:
        raise ConfigError(f"performance indices need at least 2 samples, got {tt.shape[0]}")
    if not np.all(np.isfinite(tt)):
        raise ConfigError("t holds NaN or inf")
    d = np.diff(tt)
    dt = float(np.median(d))
    if dt <= 0 or np.max(np.abs(d - dt)) > time_tolerance * max(1.0, dt) + 1e-9 * dt:
        raise ConfigError("t must be strictly increasing with a uniform step (the indices use the rectangle rule)")
    if not np.all(np.isfinite(yr)):
        raise ConfigError("y_ref holds NaN or inf: the reference must be complete")
    e = yr - yy
    ae = np.abs(e)
    tw = (tt - tt[0])[:, None]
    with np.errstate(invalid="ignore", over="ignore"):
        mae = ae.mean(axis=0)
        mse = (e * e).mean(axis=0)
        ise = (e * e).sum(axis=0)
        iae = ae.sum(axis=0)
        itae = (tw * ae).sum(axis=0)
    if convention == "integral":
        ise, iae, itae = ise * dt, iae * dt, itae * dt
    out = pd.DataFrame({"MAE": mae, "MSE": mse, "ISE": ise, "IAE": iae, "ITAE": itae}, index=names)
    out = out.where(np.isfinite(out.to_numpy()), np.nan)
    out.index.name = "variable"
    out.attrs.update({"convention": convention, "convention_description": CONVENTIONS[convention],
                      "label": str(label), "dt": dt, "n": int(tt.shape[0])})
    return out


@dataclass(frozen=True)
class FreeRunResult:
    """Free-run prediction over a held-out segment.

    Attributes
    ----------
    indices
        :func:`performance_indices` table of the prediction against the reference.
    t
        (M,) times [s] of the segment (flight time base).
    y_pred, y_ref
        (M, k) predicted and reference outputs.
    states_pred
        (M, 12) predicted states.
    windows
        ``(t_start, t_end)`` [s] of each re-initialised free-run window.
    horizon_s
        Window length [s] (None: one free run over the segment).
    t_split
        Start of the held-out segment [s].
    reference
        "states" (the flight's full state, e.g. the simulation truth) or "observations" (the measured outputs,
        initial states from their smoothing).
    diverged_windows
        Number of windows in which the prediction became non-finite.
    names
        Output variables.
    """

    indices: pd.DataFrame
    t: np.ndarray
    y_pred: np.ndarray
    y_ref: np.ndarray
    states_pred: np.ndarray
    windows: tuple[tuple[float, float], ...]
    horizon_s: float | None
    t_split: float
    reference: str
    diverged_windows: int
    names: tuple[str, ...] = field(default=OUTPUT_NAMES)

    def to_dict(self) -> dict[str, Any]:
        return {"horizon_s": self.horizon_s, "t_split": self.t_split, "reference": self.reference,
                "n_windows": len(self.windows), "diverged_windows": self.diverged_windows,
                "convention": self.indices.attrs.get("convention"),
                "indices": {v: {c: _num(self.indices.loc[v, c]) for c in self.indices.columns}
                            for v in self.indices.index}}


def _num(v: Any) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def free_run_prediction(
    model: QuadModel,
    flight: Flight,
    theta: Sequence[float] | np.ndarray,
    *,
    t_split: float | None = None,
    fraction: float | None = None,
    horizon_s: float | None = 1.0,
    names: Sequence[str] = OUTPUT_NAMES,
    convention: str = "integral",
    reference: str = "auto",
    substeps: int = 1,
    label: str = "",
) -> FreeRunResult:
    """Simulate the identified model on the commands alone over a held-out segment and score it.

    Parameters
    ----------
    model
        The dynamics (layout as the flight's).
    flight
        The mission; its commands drive the model.
    theta
        (5,) identified groups (GROUP_NAMES order).
    t_split, fraction
        Start of the held-out segment: time [s] or fraction of the flight (default fraction 0.8: the last 20 %, as
        the pipeline holds out).
        Give at most one.
    horizon_s
        Length [s] of each free-run window, re-initialised from the reference state at its start (default 1 s;
        None: one free run over the whole segment). The open-loop quadrotor is unstable: see the module docstring.
    names
        Output variables scored (state names).
    convention
        Of the indices ("integral" or "paper").
    reference
        "states" (the flight's 12 states, e.g. simulation truth or autopilot estimate), "observations"
        (``flight.observations(names)``, initial states from the least-squares Savitzky-Golay smoothing of the
        six outputs, :func:`quadflow.numerics.smooth_states`) or
        "auto" (states when all 12 are available).
    substeps
        RK4 substeps per sample.

    Returns
    -------
    FreeRunResult
        Indices over the concatenated windows (ITAE weights by the time from the segment start), the
        predicted and reference outputs, the predicted states and the windows.
    """
    if t_split is not None and fraction is not None:
        raise ConfigError("give t_split or fraction, not both")
    if fraction is None and t_split is None:
        fraction = 0.8
    if fraction is not None:
        check_number(fraction, "fraction", lo=0.0, hi=1.0, hi_open=True)
    if fraction is not None:  # here exactly when t_split is None
        t_split = float(flight.t[0] + fraction * flight.duration)
    t_split = check_number(t_split, "t_split", unit="s")
    if horizon_s is not None:
        check_number(horizon_s, "horizon_s (None or a number)", lo=0.0, lo_open=True, unit="s")
    th = np.asarray(theta, dtype=float).reshape(-1)
    if th.shape != (5,) or not np.all(np.isfinite(th)):
        raise ConfigError(f"theta must be 5 finite group values, got {th!r}")
    names = tuple(names)
    for c in names:
        if c not in STATE_NAMES:
            raise ConfigError(f"free-run variable {c!r} is not a state name {STATE_NAMES}")
    if reference not in ("auto", "states", "observations"):
        raise ConfigError(f"reference must be 'auto', 'states' or 'observations', got {reference!r}")
    full = len(flight.available_states()) == 12
    if reference == "auto":
        reference = "states" if full else "observations"
    if reference == "states" and not full:
        raise ConfigError(f"reference='states' needs all 12 states; the flight has {list(flight.available_states())}")
    t = flight.t
    i0 = int(np.searchsorted(t, t_split - 1e-9))
    if flight.n - i0 < 2:
        raise ConfigError(f"held-out segment from t_split={t_split:.3f} s holds fewer than 2 samples of a "
                          f"{flight.duration:.3f} s flight")
    if reference == "states":
        S_ref = flight.S
        Y_ref = S_ref[:, [STATE_NAMES.index(c) for c in names]]
    else:
        Y6, sig = flight.observations(OUTPUT_NAMES)
        sig = np.where(sig > 0, sig, estimate_noise(Y6))
        window = smoothing_window(float(sig[3:].max()), flight.dt)  # the LSQ's default smoothing window
        S_ref = smooth_states(t, Y6, window, 3, model)
        Y_ref, _ = flight.observations(names)
    U = flight.U
    step = flight.n if horizon_s is None else max(1, int(round(horizon_s / flight.dt)))
    pred = np.empty((flight.n - i0, 12))
    windows = []
    n_div = 0
    k = i0
    while k < flight.n:
        k1 = min(flight.n, k + step)
        seg = model.simulate(S_ref[k], U[k:k1 - 1], flight.dt, th, substeps=substeps)
        if not np.all(np.isfinite(seg)):
            n_div += 1
        pred[k - i0:k1 - i0] = seg
        windows.append((float(t[k]), float(t[k1 - 1])))
        k = k1
    idx = [STATE_NAMES.index(c) for c in names]
    yp = pred[:, idx]
    yr = Y_ref[i0:]
    yr = _wrap_yaw(yr, yp, names)
    ind = performance_indices(t[i0:], yr, yp, names=names, convention=convention,
                              label=label or f"free run, windows of {horizon_s} s from t={t[i0]:.2f} s")
    ind.attrs.update({"horizon_s": horizon_s, "t_split": float(t[i0]), "reference": reference})
    return FreeRunResult(indices=ind, t=t[i0:].copy(), y_pred=yp, y_ref=yr, states_pred=pred,
                         windows=tuple(windows), horizon_s=horizon_s, t_split=float(t[i0]), reference=reference,
                         diverged_windows=n_div, names=names)


def _wrap_yaw(ref: np.ndarray, pred: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """``ref`` (N, k) with its yaw column (if ``"psi"`` is in ``names``) moved by whole turns next to ``pred``
    (N, k), so that yaw is compared modulo 2 pi; a copy when changed."""
    names = tuple(names)
    if "psi" not in names:
        return ref
    j = names.index("psi")
    ref = np.array(ref, dtype=float)
    ref[:, j] = wrap_angle_error(ref[:, j], pred[:, j])
    return ref


def indices_from_result_states(flight: Flight, states: pd.DataFrame | np.ndarray, *,
                               names: Sequence[str] = OUTPUT_NAMES, convention: str = "integral",
                               reference: str = "auto", label: str = "") -> pd.DataFrame:
    """Indices of an identifier's reconstructed states (``IdentificationResult.states``) against the flight.

    ``reference``: "states" (the flight's states), "observations" (the measured outputs) or "auto" (states when
    the flight has them all). This is how the paper's Tables 2-7 compare the EKF and the PINN. ``states`` must
    have one row per flight sample (ConfigError otherwise); yaw is compared modulo 2 pi.
    """
    names = tuple(names)
    if isinstance(states, pd.DataFrame):
        missing = [c for c in names if c not in states.columns]
        if missing:
            raise ConfigError(f"states table lacks columns {missing}")
        Y = states[list(names)].to_numpy(dtype=float)
    else:
        arr = np.asarray(states, dtype=float)
        if arr.ndim != 2 or arr.shape[1] != 12:
            raise ConfigError(f"states must be a DataFrame or an (N, 12) array, got {arr.shape}")
        Y = arr[:, [STATE_NAMES.index(c) for c in names]]
    full = len(flight.available_states()) == 12
    if reference == "auto":
        reference = "states" if full else "observations"
    if reference == "states":
        if not all(c in flight.available_states() for c in names):
            raise ConfigError(f"flight lacks states {names} for reference='states'")
        R = flight.S[:, [STATE_NAMES.index(c) for c in names]]
    elif reference == "observations":
        R, _ = flight.observations(names)
    else:
        raise ConfigError(f"reference must be 'auto', 'states' or 'observations', got {reference!r}")
    if len(Y) != len(R):
        raise ConfigError(f"states hold {len(Y)} rows but the flight has {len(R)} samples; give one state row per "
                          "flight sample")
    R = _wrap_yaw(R, Y, names)
    return performance_indices(flight.t, R, Y, names=names, convention=convention, label=label)

