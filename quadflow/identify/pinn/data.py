"""The PINN's data preparation (one job: what the networks are fitted to, and where they start).

The observed channels and their noise (:func:`observations`, :func:`noise_from_data`, :func:`spread`), missing
samples (:func:`fill_missing`), a rough 12-state trajectory from the data for scales, offsets and pseudo data
(:func:`pseudo_states`), the initial guess of the groups (:func:`initial_theta`) and the prior's consequences for
the groups (:func:`free_groups`, :func:`group_bounds`, :func:`physical_from_theta`). Never reads a simulation's
truth.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from ...errors import IdentificationError
from ...flight import Flight
from ...model import STATE_NAMES, QuadModel
from ...numerics import rates_from_euler
from ...params import GROUP_NAMES, PARAM_NAMES, TABLE1
from ..base import Prior, theta_from_prior
from .config import PINNConfig

ANG = (6, 7, 8)
OUT6 = (0, 1, 2, 6, 7, 8)
"""State indices of the Euler angles, and of the six outputs of the paper's second-order network."""


def measured_channels(flight: Flight) -> tuple[str, ...]:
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


def observations(flight: Flight, warnings: list[str]) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """``(channels, Y, sigma_meta)``: the observed channels, their data (N, k) with NaN where a sample is missing,
    and the flight's noise sigma per channel (0 where unknown)."""
    chans = measured_channels(flight)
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


def noise_from_data(y: np.ndarray) -> float:
    """White-noise sigma of one channel from the data (quadflow.numerics.estimate_noise; missing samples skipped)."""
    y = np.asarray(y, dtype=float)
    y = y[np.isfinite(y)]
    if y.size < 8:
        return float(np.std(y)) if y.size > 1 else 1e-6
    try:
        from ...numerics import estimate_noise

        v = float(np.asarray(estimate_noise(y[:, None])).ravel()[0])
    except Exception:  # the shared estimator must not stop the PINN: MAD of second differences
        d2 = np.diff(y, 2)
        v = float(np.median(np.abs(d2 - np.median(d2))) / 0.6745 / math.sqrt(6.0))
    return v if math.isfinite(v) and v > 0 else 0.0


def spread(y: np.ndarray) -> float:
    """Robust spread of one channel (standard deviation of its finite samples, at least 1e-12)."""
    y = np.asarray(y, dtype=float)
    y = y[np.isfinite(y)]
    return max(float(np.std(y)) if y.size > 1 else 0.0, 1e-12)


def fill_missing(Y: np.ndarray) -> np.ndarray:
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


def savgol_derivative(y: np.ndarray, dt: float, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed value and first derivative (Savitzky-Golay, cubic) of each column of ``y`` (N, k)."""
    from scipy.signal import savgol_filter

    n = y.shape[0]
    w = min(window, n if n % 2 == 1 else n - 1)
    if w < 5:
        return y.copy(), np.gradient(y, dt, axis=0)
    return (savgol_filter(y, w, 3, axis=0, mode="interp"),
            savgol_filter(y, w, 3, deriv=1, delta=dt, axis=0, mode="interp"))


def euler_rates_to_body(ang: np.ndarray, dang: np.ndarray, small_angle: bool) -> np.ndarray:
    """Body rates (N, 3) from ZYX Euler angles and their rates (N, 3): ``w = M(alpha)^-1 alpha'``
    (:func:`quadflow.numerics.rates_from_euler`; the identity with the small-angle model)."""
    return dang.copy() if small_angle else rates_from_euler(ang, dang)


def pseudo_states(flight: Flight, chans: Sequence[str], Y: np.ndarray, small_angle: bool) -> np.ndarray:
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
                sm, der = savgol_derivative(have[pname][:, None], dt, win)
                S[:, p_i] = sm[:, 0]
                S[:, v_i] = der[:, 0]
            if vname in have:
                S[:, v_i] = have[vname]
    ang = np.zeros((n, 3))
    dang = np.zeros((n, 3))
    for j, a_i in enumerate(ANG):
        name = STATE_NAMES[a_i]
        if name in have:
            sm, der = savgol_derivative(have[name][:, None], dt, win)
            ang[:, j], dang[:, j] = sm[:, 0], der[:, 0]
    S[:, 6:9] = ang
    S[:, 9:12] = euler_rates_to_body(ang, dang, small_angle)
    for j in range(9, 12):
        if STATE_NAMES[j] in have:
            S[:, j] = have[STATE_NAMES[j]]
    return S


def nominal_theta(flight: Flight, model: QuadModel) -> np.ndarray:
    """Data-based b/m (mean vertical thrust balances gravity) and the paper's Table-1 torque groups."""
    th = TABLE1.groups().copy()
    U = flight.U
    Usum = np.sum(U**2, axis=1)
    if float(np.mean(Usum)) > 0:
        th[0] = model.gravity / float(np.mean(Usum))
    return th


def initial_theta(flight: Flight, prior: Prior, cfg: PINNConfig, model: QuadModel,
                   warnings: list[str]) -> tuple[np.ndarray, str]:
    """Initial groups (5,) and where they came from: least squares (``cfg.init == "lsq"``; the groups it withholds
    start from the log, :func:`quadflow.identify.start.partial_start`), else :func:`nominal_theta`; ``initial``
    overrides either."""
    fallback: np.ndarray | None = None
    source = "nominal"
    if cfg.init == "lsq" and not any(g in prior.initial for g in GROUP_NAMES):
        try:
            from .. import lsq  # written by another engineer; optional at run time

            r = lsq.fit(flight, known=dict(prior.known))
            th = np.asarray(r.theta, dtype=float)
            if th.shape == (5,) and np.all(np.isfinite(th)) and np.all(th > 0):
                fallback, source = th, "lsq"
            elif th.shape == (5,):
                # groups least squares withheld (NaN): its finite positive ones stand, the others start from the
                # log (hover balance, response magnitude, plausible ranges), never from Table 1
                from ..start import describe, partial_start

                fallback, starts = partial_start(th, flight, model.gravity, prior.known)
                source = describe(starts)
                warnings.append("least squares withheld " + ", ".join(g for g, s in starts.items()
                                                                     if s.source != "lsq")
                                + "; the PINN starts them from the log (" + source + ")")
            else:
                warnings.append("least-squares initial guess unusable (non-finite or non-positive); nominal used")
        except ImportError:
            warnings.append("least-squares baseline (quadflow.identify.lsq) not available; nominal initial guess")
        except Exception as e:  # the baseline failing must not stop the PINN
            warnings.append(f"least-squares initial guess failed ({type(e).__name__}: {e}); nominal used")
    if fallback is None:
        fallback = nominal_theta(flight, model)
    th = theta_from_prior(prior, fallback)
    if prior.initial:
        source = "initial"
    return th, source


def physical_from_theta(theta: np.ndarray, known: Mapping[str, float]) -> np.ndarray:
    """A physical parameter vector (7,) consistent with the groups, anchored by the known values (else Table-1's
    m and d, which only fix the unidentifiable scale)."""
    from ...params import params_from_groups

    m = float(known.get("m", TABLE1.m))
    d = float(known.get("d", TABLE1.d))
    p = params_from_groups(theta, m, d).to_vector()
    for i, n in enumerate(PARAM_NAMES):
        if n in known:
            p[i] = float(known[n])
    return p


def free_groups(known: Mapping[str, float]) -> np.ndarray:
    """Groups the data must estimate: those not fixed by the anchors alone (a group all of whose parameters are
    known is fixed)."""
    from ..base import LOG_GROUPS

    free = np.ones(5, dtype=bool)
    for i in range(5):
        used = [PARAM_NAMES[j] for j in np.flatnonzero(LOG_GROUPS[i])]
        free[i] = not all(p in known for p in used)
    return free


def group_bounds(prior: Prior) -> tuple[np.ndarray, np.ndarray] | None:
    if not any(g in prior.bounds for g in GROUP_NAMES):
        return None
    lo, hi = np.zeros(5), np.full(5, np.inf)
    for i, g in enumerate(GROUP_NAMES):
        if g in prior.bounds:
            lo[i], hi[i] = prior.bounds[g]
    return lo, hi


