"""Noise levels from the data (one job: R's starting point, the command-resolution term and the Q search).

- :func:`meas_sigma`: the starting measurement sigma per channel - the flight's noise levels, for a log (levels
  estimated by the reader) raised to the floors ``r_floor_*``; which channels covariance matching may adapt.
- :func:`command_resolution` / :func:`command_covariance`: the quantisation of logged commands (PWM in whole
  microseconds) as a per-sample covariance of the commands' errors, correlated between commands recorded at the
  same level (rotors commanded alike round alike).
- :func:`adapt_noise`: penalised maximum likelihood over decade factors of the four process-noise densities and
  of the command-resolution sigma, with covariance matching of R for logs; each point one filter run on the
  first ``adapt_max_steps`` samples.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from ...errors import IdentificationError
from ...flight import Flight
from ...model import STATE_NAMES
from .config import Q_BLOCKS, EKFConfig
from .filter import FilterOutput, run_filter

if TYPE_CHECKING:
    from .problem import EKFProblem


def is_log(flight: Flight) -> bool:
    """A flight whose noise levels were estimated from the data (a log), as opposed to a simulation's known noise."""
    return bool(flight.meta.noise_estimated)


def _block_value(channel: str, values: tuple[float, float, float, float]) -> float:
    return values[STATE_NAMES.index(channel) // 3]


def meas_sigma(flight: Flight, channels: tuple[str, ...], cfg: EKFConfig
                ) -> tuple[np.ndarray, list[str], np.ndarray]:
    """Starting measurement sigma (m,) per channel, the channels whose log-estimated sigma was raised to its
    floor, and which channels covariance matching may adapt (m,) bool (logs, not given in ``meas_noise``)."""
    out, floored, adapt = [], [], []
    log = is_log(flight)
    floors = cfg.noise.floors
    for c in channels:
        if c in cfg.noise.meas_noise:
            out.append(float(cfg.noise.meas_noise[c]))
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


def _with_noise(pb: EKFProblem, fq: np.ndarray, fu: float, Rd: np.ndarray, Su0: np.ndarray) -> EKFProblem:
    cfg = pb.config
    qs = np.concatenate([np.repeat(cfg.process.base_q * 10.0 ** fq, 3), np.full(pb.spec.n_par, cfg.process.q_param)])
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
    sub = pb.head(cfg.adaptation.adapt_max_steps)
    Su0 = pb.Su if pb.Su is not None else np.zeros((pb.U.shape[0], 4, 4))
    have_u = bool(np.any(np.diagonal(Su0, axis1=1, axis2=2) > 0))
    lo_q, hi_q = cfg.process.q_bounds
    lo_u, hi_u = cfg.process.input_bounds
    fq = np.full(4, lo_q)  # start at the least process noise; the data must ask for more
    fu = lo_u if have_u else 0.0
    Rd = pb.Rd.copy()
    r_adapt = pb.r_adapt if pb.r_adapt is not None else np.zeros(len(pb.channels), dtype=bool)
    reader = pb.flight.meta.noise
    rmins = np.array([max(_block_value(c, cfg.noise.minima),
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
        return ll - cfg.adaptation.adapt_penalty * up, o

    best, out = evaluate(fq, fu, Rd)
    ll_start = best
    escaped_from = None
    if not math.isfinite(best):
        # the filter diverges at the least process noise (a real log the model does not describe closely): no
        # single factor can leave such a start (one density raised alone still diverges, and every point scores
        # -inf), so raise the four densities together a decade at a time until the filter runs, then search on
        level = lo_q + 1.0
        while level <= hi_q + 1e-9:
            f2 = np.full(4, min(level, hi_q))
            l2, o2 = evaluate(f2, fu, Rd)
            if math.isfinite(l2):
                escaped_from = float(f2[0])
                fq, best, out = f2, l2, o2
                break
            level += 1.0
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

    for sweep in range(cfg.adaptation.adapt_sweeps):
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
        if best - ll_sweep < cfg.adaptation.adapt_tol:
            break
    at_upper = [Q_BLOCKS[i] for i in range(4) if fq[i] >= hi_q - 1e-9]
    if have_u and fu >= hi_u - 1e-9:
        at_upper.append("command")
    info = {
        "mode": "adaptive", "factors_decades": {**dict(zip(Q_BLOCKS, fq.tolist())), "command": fu if have_u else None},
        "density": dict(zip(Q_BLOCKS, (cfg.process.base_q * 10.0 ** fq).tolist())),
        "command_sigma_scale": 10.0 ** fu if have_u else 0.0,
        "meas_sigma_adapted": {c: float(math.sqrt(Rd[a])) for a, c in enumerate(pb.channels) if r_adapt[a]},
        "meas_sigma_at_floor": [c for a, c in enumerate(pb.channels) if r_adapt[a] and Rd[a] <= rmins[a] * 1.0001],
        "objective_gain": float(best - ll_start) if math.isfinite(best - ll_start) else None,
        "evaluations": n_eval, "samples": int(sub.Y.shape[0]), "seconds": time.perf_counter() - t0,
        "at_upper_bound": at_upper,
        "diverged_at_lower_bounds": escaped_from is not None or not math.isfinite(ll_start),
        "restart_decades": escaped_from,
    }
    pb2 = _with_noise(pb, fq, fu, Rd, Su0)
    return replace(pb2, sigma=np.sqrt(Rd), q_info={**pb.q_info, **info}), info


__all__ = ["adapt_noise", "command_covariance", "command_resolution", "is_log", "meas_sigma"]
