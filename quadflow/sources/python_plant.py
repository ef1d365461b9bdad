"""The plant protocol of the co-simulation master and the Python model as a plant (:class:`PythonPlant`).

Plant protocol (shared with :class:`quadflow.sources.fmu.FmuPlant`; the master is :func:`quadflow.sources.cosim.fly`)::

    plant.reset(s0, params, layout) -> None | list[float]   # s0: 12 floats (model convention), params: QuadParams;
                                                 # may return the state it actually starts in
    plant.step(u, dt) -> list[float]             # hold the 4 commands u over dt [s]; the 12 states after
    plant.close() -> None                        # also usable as a context manager

A plant with a ``true_params`` attribute (:class:`quadflow.sources.fmu.FmuPlant`) knows its own parameters: it
gets ``params`` / ``layout`` None unless the caller sets them, and tells the truth after ``reset``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import ConfigError, QuadflowError
from ..model import STATE_NAMES, QuadModel
from ..params import QuadParams, RotorLayout

__all__ = ["PythonPlant"]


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
    motor_lag
        Optional first-order motor time constant [s] (default 0: none): the rotors' thrust fractions ``u_i^2``
        follow the commanded ones through ``tau T' = T_cmd - T`` (exact per substep for the held command), i.e. the
        model's ``u`` becomes ``sqrt(T)``. For identifiers that model the lag (issue 10); the Flight still
        records the *commanded* u.
    delay_steps
        Optional transport delay of the commands, in master steps (default 0).

    The default, one RK4 step per 0.01 s master step, has a local error ~1e-9 on this vehicle; it is the
    fastest (one dynamics evaluation costs ~20 us in numpy).
    """

    source_kind = "python_model"

    def __init__(self, substeps: int = 1, max_step: float | None = None, small_angle: bool = False,
                 motor_lag: float = 0.0, delay_steps: int = 0) -> None:
        if not (isinstance(motor_lag, (int, float)) and math.isfinite(motor_lag) and motor_lag >= 0):
            raise ConfigError(f"PythonPlant motor_lag must be a finite number >= 0 [s], got {motor_lag!r}")
        if not (isinstance(delay_steps, (int, np.integer)) and delay_steps >= 0):
            raise ConfigError(f"PythonPlant delay_steps must be an integer >= 0, got {delay_steps!r}")
        self.motor_lag = float(motor_lag)
        self.delay_steps = int(delay_steps)
        self._queue: list[np.ndarray] = []
        self._T: np.ndarray | None = None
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
        extra = (f", motor lag {self.motor_lag:g} s, delay {self.delay_steps} step(s)"
                 if self.motor_lag or self.delay_steps else "")
        return f"quadflow Python model (RK4, {steps}, small_angle={self.small_angle}{extra})"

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
        self._queue = []
        self._T = None

    def step(self, u: Sequence[float], dt: float) -> list[float]:
        """Hold commands ``u`` (4,) over ``dt`` [s]; return the 12 states after."""
        if self._model is None or self._s is None:
            raise QuadflowError("PythonPlant.step called before reset()")
        n = self.substeps
        if self.max_step is not None:
            # same rule as the FMU's doStep (1e-12 relative slack against rounding of dt / max_step)
            n = max(1, math.ceil(dt / self.max_step * (1.0 - 1e-12)))
        uu = np.asarray(u, dtype=np.float64)
        if not (self.motor_lag or self.delay_steps):
            self._s = self._model.rk4_step(self._s, uu, self._theta, dt, n)
            return self._s.tolist()
        self._queue.append(uu.copy())
        cmd = self._queue[0]  # the command of delay_steps steps ago (the first one until the queue fills)
        if len(self._queue) > self.delay_steps:
            self._queue.pop(0)
        tc = np.clip(cmd, 0.0, None) ** 2
        if self._T is None:
            self._T = tc.copy()
        h = dt / n
        a = math.exp(-h / self.motor_lag) if self.motor_lag > 0 else 0.0
        for _ in range(n):  # thrust fraction at the substep's midpoint, held over the substep
            t_mid = tc + (self._T - tc) * math.sqrt(a)
            self._s = self._model.rk4_step(self._s, np.sqrt(np.clip(t_mid, 0.0, None)), self._theta, h, 1)
            self._T = tc + (self._T - tc) * a
        return self._s.tolist()

    def close(self) -> None:
        self._model = None
        self._s = None

    def __enter__(self) -> PythonPlant:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
