"""Fixed-step co-simulation master: fly a mission in closed loop on a plant and record a :class:`~quadflow.Flight`.

Plant protocol (shared with :class:`quadflow.sources.fmu.FmuPlant`)::

    plant.reset(s0, params, layout) -> None      # s0: 12 floats (model convention), params: QuadParams
    plant.step(u, dt) -> list[float]             # hold the 4 commands u over dt [s]; the 12 states after
    plant.close() -> None                        # also usable as a context manager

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

from ..control import DEFAULT_EXCITATION_NOTE, Controller, ControllerConfig, Excitation, Mission, get_mission
from ..errors import ConfigError, QuadflowError
from ..flight import Flight, FlightMeta
from ..model import STATE_NAMES, QuadModel
from ..params import PLUS_PAPER, TABLE1, QuadParams, RotorLayout

__all__ = ["DEFAULT_NOISE", "PythonPlant", "fly", "simulate_to_file"]

DEFAULT_NOISE: dict[str, float] = {"x": 0.05, "y": 0.05, "z": 0.05, "phi": 0.01, "theta": 0.01, "psi": 0.01}
"""Measurement noise standard deviations of the identifier scenario: 0.05 m on positions, 0.01 rad on angles."""


class PythonPlant:
    """The quadrotor model as a plant: :meth:`quadflow.model.QuadModel.rk4_step` (classical RK4, ``substeps``
    steps per ``dt``) on the one dynamics definition, commands held over each step.

    Parameters
    ----------
    substeps
        RK4 steps per master step (>= 1), used when ``max_step`` is None.
    max_step
        Largest RK4 substep [s]: each ``step(u, dt)`` then takes ``ceil(dt / max_step)`` equal substeps, the rule
        of quadflow's FMU (whose ``step_size`` defaults to 0.001 s: ``PythonPlant(max_step=0.001)`` reproduces
        ``FmuPlant()`` to rounding; ``PythonPlant()`` reproduces ``FmuPlant(start_values={"step_size": dt})``).
    small_angle
        Passed to :class:`~quadflow.model.QuadModel` (default False: full Euler-rate matrix).

    The default, one RK4 step per 0.01 s master step, has a local error ~1e-9 on this vehicle; it is the
    fastest (one dynamics evaluation costs ~20 us in numpy).
    """

    source_kind = "python_model"

    def __init__(self, substeps: int = 1, max_step: float | None = None, small_angle: bool = False) -> None:
        if not (isinstance(substeps, (int, np.integer)) and substeps >= 1):
            raise ConfigError(f"PythonPlant substeps must be an integer >= 1, got {substeps!r}")
        if max_step is not None and not (isinstance(max_step, (int, float)) and math.isfinite(max_step)
                                         and max_step > 0):
            raise ConfigError(f"PythonPlant max_step must be None or a finite number > 0 [s], got {max_step!r}")
        self.substeps = int(substeps)
        self.max_step = None if max_step is None else float(max_step)
        self.small_angle = bool(small_angle)
        self._model: QuadModel | None = None
        self._theta: np.ndarray | None = None
        self._s: np.ndarray | None = None

    @property
    def description(self) -> str:
        steps = f"{self.substeps} substep(s)" if self.max_step is None else f"substeps <= {self.max_step:g} s"
        return f"quadflow Python model (RK4, {steps}, small_angle={self.small_angle})"

    def reset(self, s0: Sequence[float], params: QuadParams, layout: RotorLayout) -> None:
        """Set the initial state ``s0`` (12,), the parameters and the layout."""
        s = np.asarray(s0, dtype=np.float64).reshape(-1)
        if s.shape != (12,) or not np.all(np.isfinite(s)):
            raise ConfigError(f"initial state s0 must be 12 finite numbers {STATE_NAMES}, got {list(s)}")
        if not isinstance(params, QuadParams):
            raise ConfigError(f"params must be a QuadParams, got {type(params).__name__}")
        if not isinstance(layout, RotorLayout):
            raise ConfigError(f"layout must be a RotorLayout, got {type(layout).__name__}")
        self._model = QuadModel(layout=layout, small_angle=self.small_angle)
        self._theta = params.groups()
        self._s = s.copy()

    def step(self, u: Sequence[float], dt: float) -> list[float]:
        """Hold commands ``u`` (4,) over ``dt`` [s]; return the 12 states after."""
        if self._model is None or self._s is None:
            raise QuadflowError("PythonPlant.step called before reset()")
        n = self.substeps
        if self.max_step is not None:
            # same rule as the FMU's doStep (1e-12 relative slack against rounding of dt / max_step)
            n = max(1, math.ceil(dt / self.max_step * (1.0 - 1e-12)))
        self._s = self._model.rk4_step(self._s, np.asarray(u, dtype=np.float64), self._theta, dt, n)
        return self._s.tolist()

    def close(self) -> None:
        self._model = None
        self._s = None

    def __enter__(self) -> PythonPlant:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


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
    params: QuadParams = TABLE1,
    layout: RotorLayout = PLUS_PAPER,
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
        Object following the plant protocol (module docstring); None: a fresh :class:`PythonPlant`, closed at
        the end. A plant passed in is reset here and left open (its owner closes it).
    params
        True parameters of the flown vehicle (also the controller's nominal guess unless
        ``controller_params.nominal`` is set). Recorded in ``meta.true_params``.
    layout
        Rotor layout the commands u1..u4 refer to.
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
        Bad argument (named). QuadflowError when the plant diverges (non-finite state).
    """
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
    if not isinstance(params, QuadParams):
        raise ConfigError(f"params must be a QuadParams, got {type(params).__name__}")
    if not isinstance(layout, RotorLayout):
        raise ConfigError(f"layout must be a RotorLayout, got {type(layout).__name__}")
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

    ctrl = Controller(params, layout, cfg, dt)
    ref_rows = m.reference(n, dt).rows()
    exc_rows = excitation.signal(n, dt).tolist() if excitation is not None else None

    own = plant is None
    if own:
        plant = PythonPlant()
    for attr in ("reset", "step", "close"):
        if not callable(getattr(plant, attr, None)):
            raise ConfigError(f"plant {type(plant).__name__} lacks method {attr}(); see the plant protocol in "
                              "quadflow.sources.cosim")
    states: list[Any] = [None] * n
    inputs: list[Any] = [None] * n
    n_sat = 0
    try:
        plant.reset(s_init, params, layout)
        s = list(s_init)
        command = ctrl.command
        step = plant.step
        isfinite = math.isfinite
        for k in range(n):
            states[k] = s
            u = command(s, ref_rows[k])
            if exc_rows is not None:
                e = exc_rows[k]
                u = tuple(min(1.0, max(0.0, ui + ei)) for ui, ei in zip(u, e))
            if u[0] <= 0.0 or u[0] >= 1.0 or u[1] <= 0.0 or u[1] >= 1.0 or u[2] <= 0.0 or u[2] >= 1.0 \
                    or u[3] <= 0.0 or u[3] >= 1.0:
                n_sat += 1
            inputs[k] = u
            s = step(u, dt)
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
    vehicle = (f"quadrotor m={params.m:g} kg, d={params.d:g} m, layout {layout.name}; plant: {plant_desc}")
    source_file = str(getattr(plant, "fmu_path", "") or "")
    extra = {
        "controller": cfg.to_dict(),
        "controller_gains": ctrl.gains(),
        "excitation": None if excitation is None else excitation.to_dict(),
        "s0": list(map(float, s_init)),
        "max_tilt_deg": float(np.max(tilt)),
        "u_min": float(U.min()),
        "u_max": float(U.max()),
        "saturated_samples": int(n_sat),
        "mission_description": m.description,
        "plant": plant_desc,
    }
    meta = FlightMeta(
        source_file=source_file,
        source_kind=kind,
        vehicle=vehicle,
        layout=layout,
        input_kind="normalized",
        sample_rate=1.0 / dt,
        noise=sig,
        noise_estimated=False,
        known_params={},
        true_params=params,
        segment=(0.0, float(t[-1])),
        state_source="truth",
        mission=m.name,
        notes=(f"closed-loop co-simulation at {1.0 / dt:g} Hz, zero-order-hold commands; measurements = truth + "
               "Gaussian noise (meta.noise)",
               DEFAULT_EXCITATION_NOTE if excitation is None else
               f"command excitation: {excitation.kind}, RMS {excitation.amplitude:g} per rotor, "
               f"{excitation.f_min:g}-{excitation.f_max:g} Hz, from t = {excitation.t_start:g} s"),
        extra=extra,
    )
    return Flight(t, U, S, meas if meas else None, meta)


def simulate_to_file(path: str | os.PathLike[str], mission: str | os.PathLike[str] | Mission = "paper",
                     **kwargs: Any) -> Path:
    """:func:`fly` and save the Flight to ``path`` (``.npz``, atomic write); returns the path."""
    return fly(mission, **kwargs).save(path)
