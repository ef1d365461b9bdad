"""Fixed-step co-simulation master: fly a mission in closed loop on a plant and record a :class:`~quadflow.Flight`.

One job: the master loop (:func:`fly`, :func:`fly_fmu`, :func:`simulate_to_file`) and the measurement noise. The
plant protocol and the Python model as a plant are in :mod:`quadflow.sources.python_plant` (:class:`PythonPlant`
is re-exported here); what the master needs for FMUs that place themselves or fly their own attitude loop (start
reconciliation, hover trim, set-point response) in :mod:`quadflow.sources.setpoint`.

Master loop at the fixed step ``dt`` (default 0.01 s = 100 Hz): at ``t_k = k dt`` read the state ``s_k``, the
controller computes ``u_k`` (held over ``[t_k, t_k + dt)``, zero-order hold), ``plant.step(u_k, dt)`` returns
``s_{k+1}``. The Flight holds N samples: ``t_k``, ``u_k`` and ``s_k`` (the state *before* ``u_k`` acts), so row
k of the inputs and row k of the states are aligned as :class:`~quadflow.Flight` requires; the state after the
last command is not recorded. Measurements are the true states plus Gaussian noise drawn from the given seed or
Generator, after the flight (so the trajectory never depends on the noise draw).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..control import (
    DEFAULT_EXCITATION_NOTE,
    Controller,
    ControllerConfig,
    Excitation,
    Mission,
    Reference,
    SetpointController,
    get_mission,
)
from ..errors import ConfigError, FMUError, MappingError, QuadflowError
from ..flight import Flight, FlightMeta
from ..model import GRAVITY, INPUT_NAMES, STATE_NAMES
from ..params import PARAM_NAMES, PLUS_PAPER, TABLE1, QuadParams, RotorLayout
from .python_plant import PythonPlant
from .setpoint import (
    NO_ROTOR_LAYOUT,
    START_TOLERANCE,
    TRIM_SECONDS,
    plant_name,
    reconcile_start,
    setpoint_response,
    setpoint_text,
    trim_hover,
)

__all__ = ["DEFAULT_NOISE", "NO_ROTOR_LAYOUT", "START_TOLERANCE", "PythonPlant", "fly", "fly_fmu", "setpoint_response",
           "simulate_to_file"]

DEFAULT_NOISE: dict[str, float] = {"x": 0.05, "y": 0.05, "z": 0.05, "phi": 0.01, "theta": 0.01, "psi": 0.01}
"""Measurement noise standard deviations of the identifier scenario: 0.05 m on positions, 0.01 rad on angles."""


def _check_noise(noise: Mapping[str, float] | None) -> dict[str, float]:
    if noise is None:
        return dict(DEFAULT_NOISE)
    if not isinstance(noise, Mapping):
        raise ConfigError(f"noise must be a mapping channel -> sigma, got {type(noise).__name__}")
    out: dict[str, float] = {}
    for k, v in noise.items():
        if k not in STATE_NAMES:
            raise ConfigError(f"noise names unknown channel {k!r}; measured channels must be state names "
                              f"{list(STATE_NAMES)}")
        try:
            fv = float(v)
        except (TypeError, ValueError):
            raise ConfigError(f"noise[{k!r}] must be a number (sigma in the channel's unit), got {v!r}") from None
        if not (math.isfinite(fv) and fv >= 0):
            raise ConfigError(f"noise[{k!r}] must be finite and >= 0, got {v!r}")
        out[k] = fv
    # keep the model's channel order
    return {k: out[k] for k in STATE_NAMES if k in out}


def _rng(seed: int | np.random.Generator) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0:
        return np.random.default_rng(int(seed))
    raise ConfigError(f"seed must be a non-negative integer or a numpy.random.Generator, got {seed!r}")


def fly(
    mission: str | os.PathLike[str] | Mission = "paper",
    *,
    plant: Any = None,
    params: QuadParams | Mapping[str, float] | None = None,
    layout: RotorLayout | None = None,
    dt: float = 0.01,
    duration: float | None = None,
    noise: Mapping[str, float] | None = None,
    seed: int | np.random.Generator = 0,
    controller_params: ControllerConfig | Mapping[str, Any] | None = None,
    excitation: Excitation | None = None,
    s0: Sequence[float] | None = None,
) -> Flight:
    """Fly ``mission`` in closed loop and return the recorded Flight.

    Parameters
    ----------
    mission
        A mission name (``"paper"``, ``"hover_steps"``), a trajectory CSV path, or a :class:`Mission`.
    plant
        Object following the plant protocol (:mod:`quadflow.sources.python_plant`); None: a fresh
        :class:`PythonPlant`, closed at the end. A plant passed in is reset here and left open (its owner closes it).
    params
        The flown vehicle's parameters. For the Python model: a :class:`QuadParams` (default Table 1) or a
        mapping of some of them replacing Table 1's. For an FMU plant (:class:`~quadflow.sources.fmu.FmuPlant`)
        None (default) keeps the FMU's own values; a QuadParams or a mapping sets those (each must be mapped).
        The truth recorded in ``meta.true_params`` is what the plant then uses (None when the FMU does not expose
        all of m, d, Jx, Jy, Jz, b, k); it is also the controller's nominal guess unless
        ``controller_params.nominal`` is set.
    layout
        Rotor layout the commands u1..u4 refer to; None: the FMU's own (Python model: the paper's '+').
    dt
        Fixed master step [s] (> 0); the Flight's sample interval.
    duration
        Flight length [s]; None: the mission's own duration. ``N = round(duration / dt)`` samples, ``t_k = k dt``.
    noise
        Measurement noise sigma per channel (state names; m, m/s, rad or rad/s); the measured channels are its
        keys (add ``w1, w2, w3`` for a gyro). None: :data:`DEFAULT_NOISE`. Sigma 0 records the truth.
    seed
        Integer seed or a numpy Generator for the measurement noise.
    controller_params
        A :class:`~quadflow.control.ControllerConfig` or a mapping of its fields.
    excitation
        Optional :class:`~quadflow.control.Excitation` added to the commands (default None: none).
    s0
        Initial state (12,); None: at rest on the mission's start point.

    A plant that places itself (an FMU whose mapping has no initial_state, or one that ignores it) starts where it
    is: the mission is offset by the difference in position and yaw (``meta.extra["mission_offset"]``); a start
    that differs in velocity, tilt or rotation beyond :data:`START_TOLERANCE` is refused with the numbers. For a
    set-point FMU (mapping inputs ``thrust_attitude``) only the position and yaw loops run
    (:class:`~quadflow.control.SetpointController`), the hover thrust comes from the mapping or a trim trial, and
    the Flight records the set-points with ``meta.input_kind = "setpoint"`` and, in ``meta.extra``, what its
    measurements can and cannot determine.

    Returns
    -------
    Flight
        N samples: ``t`` (N,) [s]; inputs u1..u4 (the saturated commands actually applied, held over
        ``[t_k, t_k + dt)``); states (N, 12) the truth at ``t_k``; measurements (N, k) the noisy channels of
        ``noise``; meta with source_kind ``"python_model"`` or ``"fmu"``, true params, noise (not estimated),
        layout, mission, sample rate and the controller/excitation settings in ``meta.extra``.

    Raises
    ------
    ConfigError
        Bad argument (named), an unknown nominal or layout, an irreconcilable start. QuadflowError when the plant
        diverges (non-finite state).
    """
    from .fmu import SETPOINT_INPUT_KINDS

    if isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating)) or not (math.isfinite(dt) and dt > 0):
        raise ConfigError(f"dt must be a finite number > 0 [s], got {dt!r}")
    dt = float(dt)
    m = get_mission(mission)
    if duration is None:
        duration = m.duration
    if isinstance(duration, bool) or not isinstance(duration, (int, float, np.floating)) or not (
            math.isfinite(duration) and duration > 0):
        raise ConfigError(f"duration must be a finite number > 0 [s] or None, got {duration!r}")
    n = int(round(float(duration) / dt))
    if n < 2:
        raise ConfigError(f"duration {duration!r} s with dt {dt!r} s gives {n} sample(s); need at least 2")
    if params is not None and not isinstance(params, (QuadParams, Mapping)):
        raise ConfigError(f"params must be a QuadParams, a mapping of some of them, or None, got "
                          f"{type(params).__name__}")
    if isinstance(params, Mapping):
        bad = [k for k in params if k not in PARAM_NAMES]
        if bad:
            raise ConfigError(f"params names unknown parameter(s) {bad}; valid: {list(PARAM_NAMES)}")
    if layout is not None and not isinstance(layout, RotorLayout):
        raise ConfigError(f"layout must be a RotorLayout or None, got {type(layout).__name__}")
    sig = _check_noise(noise)
    rng = _rng(seed)
    if controller_params is None:
        cfg = ControllerConfig()
    elif isinstance(controller_params, ControllerConfig):
        cfg = controller_params
    elif isinstance(controller_params, Mapping):
        cfg = ControllerConfig.from_dict(controller_params)
    else:
        raise ConfigError(f"controller_params must be a ControllerConfig, a mapping or None, got "
                          f"{type(controller_params).__name__}")
    if excitation is not None and not isinstance(excitation, Excitation):
        raise ConfigError(f"excitation must be an Excitation or None, got {type(excitation).__name__}")
    if s0 is None:
        s_init = m.initial_state()
    else:
        arr = np.asarray(s0, dtype=np.float64).reshape(-1)
        if arr.shape != (12,) or not np.all(np.isfinite(arr)):
            raise ConfigError(f"s0 must be 12 finite numbers {list(STATE_NAMES)}, got shape {arr.shape}")
        s_init = arr.tolist()

    own = plant is None
    if own:
        plant = PythonPlant()
    for attr in ("reset", "step", "close"):
        if not callable(getattr(plant, attr, None)):
            raise ConfigError(f"plant {type(plant).__name__} lacks method {attr}(); see the plant protocol in "
                              "quadflow.sources.cosim")
    # an FMU plant knows its own parameters (true_params after reset); other plants are told them
    own_values = hasattr(plant, "true_params")
    input_kind = str(getattr(plant, "input_kind", "rotor_command"))
    setpoint = input_kind in SETPOINT_INPUT_KINDS
    if setpoint and excitation is not None:
        raise ConfigError(f"excitation is added to rotor commands; {plant_name(plant)} takes set-points "
                          f"({input_kind}): fly it without excitation")
    if own_values:
        reset_args: tuple[Any, Any] = (params, layout)
    else:
        reset_args = (TABLE1 if params is None else params if isinstance(params, QuadParams)
                      else TABLE1.replace(**params), layout if layout is not None else PLUS_PAPER)
    ref = m.reference(n, dt)  # checked (finite) before the plant is touched
    exc_rows = excitation.signal(n, dt).tolist() if excitation is not None else None
    states: list[Any] = [None] * n
    inputs: list[Any] = [None] * n
    n_sat = 0
    notes: list[str] = []
    extra_more: dict[str, Any] = {}
    if hasattr(plant, "stop_time"):
        plant.stop_time = n * dt + TRIM_SECONDS + 1.0  # what fmi2SetupExperiment is told
    try:
        got = plant.reset(s_init, *reset_args)
        s_start = list(s_init) if got is None else [float(v) for v in got]
        if own_values:
            truth = plant.true_params
            flown_layout = layout if layout is not None else plant.layout
        else:
            truth, flown_layout = reset_args
        offset = reconcile_start(plant, s_init, s_start)
        if setpoint:
            mp = plant.mapping
            curve = str(mp.input_options.get("thrust_curve", "linear"))
            bounds = plant.input_bounds
            keys = plant.input_keys
            hover = mp.input_options.get("hover_thrust")
            trim_note = ""
            if hover is None and plant.thrust_unit == "N":
                if truth is None and "m" not in plant.param_values:
                    raise ConfigError(f"{plant_name(plant)}: its thrust input is in newtons, so the controller "
                                      "needs the mass: map m in the mapping's parameters (or give hover_thrust)")
                hover = plant.param_values["m"] * GRAVITY
                trim_note = f"hover thrust m g = {hover:.4g} N from the FMU's mass"
            elif hover is None:
                hover, trim_note = trim_hover(plant, s_start, dt, keys, bounds, curve)
                got = plant.reset(s_init, *reset_args)
                s_start = list(s_init) if got is None else [float(v) for v in got]
            else:
                trim_note = f"hover thrust command {float(hover):.4g} from the mapping"
            notes.append(trim_note)
            ctrl: Any = SetpointController(cfg, dt, hover_thrust=float(hover), thrust_curve=curve,
                                           yaw_mode="rate" if keys[3] == "yaw_rate" else "angle", bounds=bounds)
        else:
            if flown_layout is None:
                raise ConfigError(f"{plant_name(plant)}: the rotor layout the commands refer to is unknown: map "
                                  "xhat1..4, yhat1..4, yaw_sign1..4 or give \"layout\": a preset in the mapping, or "
                                  "pass layout= (--layout)")
            nominal = cfg.nominal if cfg.nominal is not None else truth
            if nominal is None:
                known = dict(getattr(plant, "param_values", {}))
                missing = [p for p in PARAM_NAMES if p not in known]
                raise ConfigError(
                    f"{plant_name(plant)}: the controller needs a nominal guess of the vehicle, and {missing} are "
                    "not known (the mapping names neither an FMU parameter nor a value for them): add them to the "
                    "mapping's \"parameters\" (an FMU parameter or a number), or pass controller_params="
                    "{'nominal': QuadParams(...)}")
            if cfg.nominal is None and own_values:
                notes.append("controller nominal: the FMU's own parameter values after initialisation")
            ctrl = Controller(nominal, flown_layout, cfg, dt)
        if offset:
            ref = Reference(t=ref.t, pos=ref.pos + np.array([offset.get("x", 0.0), offset.get("y", 0.0),
                                                             offset.get("z", 0.0)]),
                            vel=ref.vel, acc=ref.acc, psi=ref.psi + offset.get("psi", 0.0), dpsi=ref.dpsi,
                            ddpsi=ref.ddpsi)
            notes.append(f"{plant_name(plant)} starts where it places itself; the mission is offset by "
                         + ", ".join(f"{k} {v:+.6g} {'rad' if k == 'psi' else 'm'}" for k, v in offset.items()))
        ref_rows = ref.rows()
        s = s_start
        command = ctrl.command
        step = plant.step
        isfinite = math.isfinite
        if setpoint:
            lo_hi = [(lo, hi) for lo, hi in plant.input_bounds]
        rsp: list[Any] | None = [None] * n if hasattr(ctrl, "rate_setpoint") else None
        for k in range(n):
            states[k] = s
            u = command(s, ref_rows[k])
            if rsp is not None:
                rsp[k] = ctrl.rate_setpoint
            if exc_rows is not None and not setpoint:
                e = exc_rows[k]
                u = tuple(min(1.0, max(0.0, ui + ei)) for ui, ei in zip(u, e))
            if setpoint:
                if any(v <= lo or v >= hi for v, (lo, hi) in zip(u, lo_hi)):
                    n_sat += 1
            elif u[0] <= 0.0 or u[0] >= 1.0 or u[1] <= 0.0 or u[1] >= 1.0 or u[2] <= 0.0 or u[2] >= 1.0 \
                    or u[3] <= 0.0 or u[3] >= 1.0:
                n_sat += 1
            inputs[k] = u
            try:
                s = step(u, dt)
            except QuadflowError as e:
                cls = type(e) if type(e) in (FMUError, ConfigError, MappingError) else QuadflowError
                raise cls(f"co-simulation of mission {m.name!r} failed at t={k * dt:.4f} s of "
                              f"{n * dt:g} s: {e}") from None
            if not isfinite(sum(s)):  # any of the 12 states NaN or infinite
                raise QuadflowError(f"co-simulation of mission {m.name!r} diverged at t={(k + 1) * dt:.4f} s: "
                                    f"non-finite state {list(s)}")
    finally:
        if own:
            plant.close()

    t = np.arange(n, dtype=np.float64) * dt
    S = np.asarray(states, dtype=np.float64)
    U = np.asarray(inputs, dtype=np.float64)
    meas: dict[str, np.ndarray] = {}
    if sig:
        draws = rng.standard_normal((n, len(sig)))
        for j, (ch, sd) in enumerate(sig.items()):
            meas[ch] = S[:, STATE_NAMES.index(ch)] + sd * draws[:, j]
    tilt = np.degrees(np.arccos(np.clip(np.cos(S[:, 6]) * np.cos(S[:, 7]), -1.0, 1.0)))
    kind = getattr(plant, "source_kind", "python_model" if isinstance(plant, PythonPlant) else "fmu")
    if kind not in ("python_model", "fmu"):
        kind = "fmu"
    plant_desc = str(getattr(plant, "description", type(plant).__name__))
    name = plant_name(plant)
    units: dict[str, str] = {}
    if truth is not None:
        vehicle = f"quadrotor m={truth.m:g} kg, d={truth.d:g} m, layout " \
                  f"{(flown_layout or NO_ROTOR_LAYOUT).name}; plant: {plant_desc}"
    else:
        vehicle = f"quadrotor, parameters unknown; plant: {plant_desc}"
        known = dict(getattr(plant, "param_values", {}))
        kn = {p: known[p] for p in PARAM_NAMES if p in known}
        extra_more["truth_note"] = (
            f"the true parameters of {name} are unknown: it exposes "
            + (", ".join(f"{p} = {v:g}" for p, v in kn.items()) if kn else "none of m, d, Jx, Jy, Jz, b, k")
            + " through the mapping, so the report has no truth column")
        notes.append(extra_more["truth_note"])
    if setpoint:
        keys = plant.input_keys
        units = dict(zip(INPUT_NAMES, plant.input_units))
        extra_more["inputs"] = {u_: f"{k_} set-point [{un}]" if k_ != "thrust" else
                                f"thrust command [{un}] ({curve} in thrust)"
                                for u_, k_, un in zip(INPUT_NAMES, keys, plant.input_units)}
        resp = setpoint_response(t, U, meas, keys, curve, plant.thrust_unit)
        extra_more["setpoint_response"] = resp
        extra_more["identifiability"] = setpoint_text(resp, keys)
        notes.append(extra_more["identifiability"])
    elif own_values and input_kind != "rotor_command":
        from .fmu import INPUT_ADAPTERS

        extra_more["inputs"] = {"kind": input_kind, "adapter": INPUT_ADAPTERS[input_kind],
                                **dict(getattr(plant, "adapter_values", {}))}
        notes.append(f"inputs u1..u4 are quadflow's normalised rotor commands, converted for {name} by the "
                     f"{input_kind} adapter: {INPUT_ADAPTERS[input_kind]}")
    extra = {
        "controller": cfg.to_dict(),
        "controller_gains": ctrl.gains(),
        "excitation": None if excitation is None else excitation.to_dict(),
        "s0": list(map(float, s_start)),
        "max_tilt_deg": float(np.max(tilt)),
        "u_min": float(U.min()),
        "u_max": float(U.max()),
        "saturated_samples": int(n_sat),
        "mission_description": m.description,
        "plant": plant_desc,
        **({"mission_offset": offset} if offset else {}),
        **extra_more,
    }
    meta = FlightMeta(
        source_file=str(getattr(plant, "fmu_path", "") or ""),
        source_kind=kind,
        vehicle=vehicle,
        layout=NO_ROTOR_LAYOUT if setpoint else flown_layout,
        input_kind="setpoint" if setpoint else "normalized",
        sample_rate=1.0 / dt,
        units=units,
        noise=sig,
        noise_estimated=False,
        known_params={},
        true_params=truth,
        segment=(0.0, float(t[-1])),
        state_source="truth",
        mission=m.name,
        notes=(f"closed-loop co-simulation at {1.0 / dt:g} Hz, zero-order-hold commands; measurements = truth + "
               "Gaussian noise (meta.noise)",
               ("no command excitation (set-point inputs)" if setpoint else DEFAULT_EXCITATION_NOTE)
               if excitation is None else
               f"command excitation: {excitation.kind}, RMS {excitation.amplitude:g} per rotor, "
               f"{excitation.f_min:g}-{excitation.f_max:g} Hz, from t = {excitation.t_start:g} s", *notes),
        extra=extra,
    )
    # the controller's body-rate set-points at the sample times (an autopilot logs them: RATE.RDes/PDes/YDes)
    streams = None
    if rsp is not None:
        from ..flight import Stream

        streams = {"rate_sp": Stream(t, np.asarray(rsp, dtype=np.float64), ("wd1", "wd2", "wd3"), "rad/s",
                                     "controller rate set-points")}
    return Flight(t, U, S, meas if meas else None, meta, streams=streams)


def fly_fmu(mission: str | os.PathLike[str] | Mission = "paper", *, fmu: str | os.PathLike[str] | None = None,
            mapping: Any = None, start_values: Mapping[str, Any] | None = None, **kwargs: Any) -> Flight:
    """:func:`fly` on an :class:`~quadflow.sources.fmu.FmuPlant` of ``fmu`` (default: quadflow's own, built if
    needed) through ``mapping`` (a file, an FmuMapping or None for the default), closed at the end."""
    from .fmu import FmuPlant

    with FmuPlant(fmu, mapping, start_values=start_values) as plant:
        return fly(mission, plant=plant, **kwargs)


def simulate_to_file(path: str | os.PathLike[str], mission: str | os.PathLike[str] | Mission = "paper",
                     **kwargs: Any) -> Path:
    """:func:`fly` and save the Flight to ``path`` (``.npz``, atomic write); returns the path."""
    return fly(mission, **kwargs).save(path)
