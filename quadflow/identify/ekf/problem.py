"""The filter's problem (one job: from a flight and the anchors to everything the filter loop needs).

:class:`AugmentedSpec` says what is estimated (logs of the unknown physical parameters when the anchors
determine them, else the five groups); :func:`build_problem` validates the inputs and prepares
:class:`EKFProblem`: observed channels, starting R (:func:`.tuning.meas_sigma`), the initial state from the first
samples, the initial parameter guess (least squares, ``initial``, or the nominal guess), P0, the base Q and the
command-resolution covariance. Nothing is taken from the flight's truth or its ``meta.known_params``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ...errors import ConfigError, IdentificationError
from ...flight import Flight
from ...model import OUTPUT_NAMES, STATE_NAMES, QuadModel
from ...params import GROUP_NAMES, PARAM_NAMES, TABLE1
from ...sensitivity import transition
from ..base import LOG_GROUPS, Prior, check_flight, determined, model_for, physical_from_groups
from ..start import GroupStart, describe, partial_start
from .config import Q_BLOCKS, EKFConfig
from .tuning import command_covariance, command_resolution, is_log, meas_sigma

GYRO_CHANNELS: tuple[str, ...] = ("w1", "w2", "w3")
WRAP_CHANNELS: tuple[str, ...] = ("phi", "psi")
"""Angles a log reports in [-pi, pi): their innovations are wrapped."""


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
    initial_groups: Mapping[str, GroupStart] = field(default_factory=dict)
    """Where each group started when least squares withheld some (:func:`..start.partial_start`); empty when
    least squares gave all five, or when the start is the nominal guess or ``initial``."""

    def transition(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Numpy transition from ``t_k`` (command ``U[k]``): ``(x_next, Phi)``."""
        return transition(self.model, x, self.U[k], self.spec.Lu, self.spec.c, self.dt, self.config.discretization,
                          backend="numpy")

    def head(self, n: int) -> EKFProblem:
        """The same problem on the first ``n`` samples."""
        if n >= self.Y.shape[0]:
            return self
        su = None if self.Su is None else self.Su[:n]
        return replace(self, Y=self.Y[:n], U=self.U[:n], Su=su)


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
    sigma, floored, r_adapt = meas_sigma(flight, channels, cfg)
    if cfg.noise.adapt_meas_noise == "off" or (cfg.noise.adapt_meas_noise == "auto" and not is_log(flight)):
        r_adapt = np.zeros_like(r_adapt)
    elif cfg.noise.adapt_meas_noise == "on":
        r_adapt = np.array([c not in cfg.noise.meas_noise for c in channels], dtype=bool)
    U = np.ascontiguousarray(flight.U)
    dt = flight.dt
    kind = "log" if is_log(flight) else "simulation"
    z0, init_source, w_init, lsq_out, starts = _initial_guess(flight, spec, prior, cfg, model)
    warnings += w_init
    s0, sd0 = _initial_state(Y, channels, sigma, dt, cfg)
    x0 = np.concatenate([s0, z0])
    pstd = np.full(spec.n_par, cfg.init.initial_rel_std)
    if kind == "log" and lsq_out is not None and lsq_out[1] is not None and not spec.physical:
        # a log: the least-squares spread can exceed the default prior width; never start narrower than it
        th_l, cov_l = lsq_out
        assert cov_l is not None
        rel = np.sqrt(np.clip(np.diag(cov_l), 0.0, None)) / th_l
        rel = np.where(np.isfinite(rel), rel, 1.0)
        pstd = np.maximum(pstd, np.minimum(rel, 1.0))
    if starts:
        pstd = _withheld_prior(pstd, spec, prior, starts)
    P0 = np.diag(np.concatenate([sd0, pstd]) ** 2)
    qs = np.concatenate([np.repeat(cfg.process.base_q, 3), np.full(spec.n_par, cfg.process.q_param)])
    Qd = qs**2 * dt
    if cfg.process.input_noise == "auto" and flight.meta.input_kind == "normalized":
        var, res_info = command_resolution(U)
        Su = command_covariance(U, var)
    else:
        Su, res_info = np.zeros((U.shape[0], 4, 4)), {}
    q_info: dict[str, Any] = {"mode": "fixed" if cfg.process.process_noise == "fixed" else "adaptive",
                              "command_step": res_info,
                              "base_density": dict(zip(Q_BLOCKS, cfg.process.base_q.tolist()))}
    obs = np.array([STATE_NAMES.index(c) for c in channels], dtype=np.int64)
    wrap = np.array([c in WRAP_CHANNELS for c in channels], dtype=np.bool_)
    return EKFProblem(flight=flight, config=cfg, spec=spec, prior=prior, model=model, channels=channels,
                      sigma=sigma, Y=np.ascontiguousarray(Y), U=U, dt=dt, x0=x0, P0=P0, Qd=np.ascontiguousarray(Qd),
                      Rd=sigma**2, obs=obs, wrap=wrap, initial_source=init_source, known_note=known_note,
                      warnings=tuple(warnings), kind=kind, lsq=lsq_out, q_info=q_info, floored=tuple(floored),
                      Su=np.ascontiguousarray(Su), r_adapt=r_adapt, initial_groups=starts)


def _withheld_prior(pstd: np.ndarray, spec: AugmentedSpec, prior: Prior, starts: Mapping[str, GroupStart]
                    ) -> np.ndarray:
    """The prior std (log scale) widened to each withheld group's start width (one decade), so that the filter can
    move it; in the physical case on the parameters that enter only the withheld groups (else all of its own)."""
    pstd = pstd.copy()
    wide = {i: s.log_sd for i, (g, s) in enumerate(starts.items())
            if s.source != "lsq" and g not in prior.initial and math.isfinite(s.log_sd)}
    if not spec.physical:
        for i, sd in wide.items():
            pstd[i] = max(pstd[i], sd)
        return pstd
    used_by_lsq = np.any(spec.Lu[[i for i in range(5) if i not in wide]] != 0, axis=0)
    for i, sd in wide.items():
        cols = np.flatnonzero(spec.Lu[i] != 0)
        own = [j for j in cols if not used_by_lsq[j]]
        for j in own or cols:
            if spec.names[j] not in prior.initial:
                pstd[j] = max(pstd[j], sd)
    return pstd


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


def _channels(flight: Flight, cfg: EKFConfig) -> tuple[str, ...]:
    if cfg.channels is not None:
        return cfg.channels
    if hasattr(flight, "observed_channels"):  # what the flight holds as data (never a simulation's truth)
        observed = set(flight.observed_channels())
    else:  # pragma: no cover - older Flight
        observed = set(flight.measurements.columns) | (set(flight.available_states()) if is_log(flight) else set())
    if is_log(flight):
        chans = tuple(c for c in STATE_NAMES if c in observed)
        if chans:
            return chans
    return tuple(c for c in OUTPUT_NAMES if c in observed) + tuple(c for c in GYRO_CHANNELS if c in observed)


def _initial_state(Y: np.ndarray, channels: tuple[str, ...], sigma: np.ndarray, dt: float, cfg: EKFConfig
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Initial state (12,) and its std (12,) from the first measurements: observed channels from the first
    sample, velocities and (unobserved) rates from a straight-line fit over ``init_window``."""
    s0 = np.zeros(12)
    sd = np.zeros(12)
    nfit = int(min(max(5, round(cfg.init.init_window / dt) + 1), Y.shape[0]))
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
            s0[j], sd[j] = slope[ci[c]], cfg.init.vel_std0
        else:
            s0[j], sd[j] = 0.0, cfg.init.vel_std0
        if STATE_NAMES[a] not in ci:
            sd[a] = 10.0
    for a, c in enumerate(("phi", "theta", "psi")):
        j = 9 + a
        if STATE_NAMES[j] in ci:
            continue
        s0[j] = slope[ci[c]] if c in ci else 0.0  # small-angle: body rates ~ Euler-angle rates
        sd[j] = cfg.init.rate_std0
        if c not in ci:
            sd[6 + a] = 1.0
    return s0, sd


def _nominal_groups(flight: Flight, cfg: EKFConfig, model: QuadModel) -> np.ndarray:
    th = TABLE1.groups().copy()
    Usum = np.sum(flight.U**2, axis=1)
    if float(np.mean(Usum)) > 0:
        th[0] = model.gravity / float(np.mean(Usum))
    if cfg.init.nominal:
        from ..base import theta_from_prior

        th = theta_from_prior(Prior(known={}, initial=dict(cfg.init.nominal)), th)
    return th


def _initial_guess(flight: Flight, spec: AugmentedSpec, prior: Prior, cfg: EKFConfig, model: QuadModel
                   ) -> tuple[np.ndarray, str, list[str], tuple[np.ndarray, np.ndarray | None] | None,
                              dict[str, GroupStart]]:
    """Initial log-parameters (p,), where they came from, warnings, the least-squares (theta, cov) when that
    baseline ran, and the per-group starts when least squares withheld some groups (NaN in its theta): its
    finite positive groups are kept, the others start from the log (:func:`..start.partial_start`), never from
    Table 1."""
    warnings: list[str] = []
    starts: dict[str, GroupStart] = {}
    lsq_out: tuple[np.ndarray, np.ndarray | None] | None = None
    given = set(prior.initial)
    if spec.physical:
        needs_base = not set(spec.names) <= given
    else:
        needs_base = not (set(GROUP_NAMES) <= given)
    base_theta = None
    source = "initial"
    if needs_base and cfg.init.use_lsq:
        try:
            from .. import lsq  # the least-squares identifier beside this package

            res = lsq.fit(flight, known=dict(prior.known))
            th = np.asarray(res.theta, dtype=float)
            if th.shape == (5,) and np.all(np.isfinite(th)) and np.all(th > 0):
                base_theta, source = th, "lsq"
                cov = None if res.theta_cov is None else np.asarray(res.theta_cov, dtype=float)
                lsq_out = (th.copy(), cov)
            elif th.shape == (5,):
                base_theta, starts = partial_start(th, flight, model.gravity, prior.known)
                source = describe(starts)
                cov = None if res.theta_cov is None else np.asarray(res.theta_cov, dtype=float)
                lsq_out = (th.copy(), cov)  # NaN where withheld: no cross-check reason for those
                warnings.append("least squares withheld " + ", ".join(g for g, s in starts.items()
                                                                     if s.source != "lsq")
                                + "; the EKF starts them from the log, with a wide prior (" + source + ")")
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
                from ...params import QuadParams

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
    return z, source, warnings, lsq_out, starts


__all__ = ["AugmentedSpec", "EKFProblem", "GYRO_CHANNELS", "WRAP_CHANNELS", "build_problem", "is_log"]
