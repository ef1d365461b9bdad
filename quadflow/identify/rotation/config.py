"""Settings of the rotational estimator (one job: :class:`RotationConfig`, its defaults and validation).

Validated by the configs' one validator, :func:`quadflow._validate.check_fields`; errors name
``RotationConfig.field``, the allowed values and the value given.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from ..._validate import check_fields
from ...errors import ConfigError

AXES = ("roll", "pitch", "yaw")
AXIS_GROUP = {"roll": "db_over_Jx", "pitch": "db_over_Jy", "yaw": "k_over_Jz"}
_GE0: dict[str, Any] = {"lo": 0.0}
_GT0: dict[str, Any] = {"lo": 0.0, "lo_open": True}


@dataclass(frozen=True)
class RotationConfig:
    """Settings of the rotational equation-error estimator (defaults suit 10-400 Hz logs)."""

    lags: tuple[float, ...] = tuple(round(0.005 * i, 3) for i in range(0, 25))
    """First-order motor time constants searched [s] (0: no lag)."""
    delays: tuple[float, ...] = tuple(round(0.005 * i, 3) for i in range(0, 21))
    """Input delays searched [s]."""
    f_low: float = 0.3
    """Low edge of the band [Hz] (removes trim torques, drift, gyro bias)."""
    f_high: float | None = None
    """High edge [Hz]; None: chosen from the data (coherence, package docstring)."""
    f_high_cap: float = 20.0
    coherence_min: float = 0.5
    holdout: float = 0.25
    horizons: tuple[float, ...] = (0.1, 0.3)
    min_prediction_gain: float = 1.25
    prediction_target: str = "smoothed"
    """What the gate compares with: ``"smoothed"`` (the gyro low-passed zero-phase at the band's upper edge; white
    gyro noise then does not cap the ratio) or ``"raw"`` (the gyro as logged). Both are always reported."""
    """Axis prediction ratio (null RMS / model RMS) at the shortest horizon needed to call its group identified."""
    edge_s: float = 1.0
    """Samples this close to either end are left out of the fit (filter transients) [s]."""
    use_yaw_in_search: bool = True
    refine: bool = True
    """Refine lag and delay continuously (Nelder-Mead on the profiled cost) from the best grid point."""
    gyroscopic: bool = True
    """Fit the gyroscopic coupling ``c_i (w_j w_k)`` of each axis as a nuisance regressor (its coefficient, e.g.
    ``(Jy - Jz) / Jx`` for roll, is reported but not a group). Neglecting it biases the gains 1-2 % low in a
    manoeuvring flight, because in closed loop the products correlate with the commands."""
    estimator: str = "ols"
    """``"ols"`` (least squares, the default), ``"iv"`` (two-stage least squares on the instruments) or ``"auto"``:
    2SLS when the Durbin-Wu-Hausman test finds feedback (|t| >= :attr:`dwh_t`) with strong instruments (first-stage
    F >= :attr:`min_first_stage_F`) on roll or pitch, else least squares (package docstring, "Closed loop").
    Least squares is the default because the test also fires on a clean simulated flight when the lag/delay
    model is slightly off (bench_sim_rotation, seed 3: ``auto`` switched to 2SLS and went from -5.1 % to
    -10.5 % on d·b/Jx), and the in-loop instruments the logs offer did not remove the bias they are for."""
    instruments: str = "auto"
    """``"rate_sp"`` (logged rate set-points), ``"lagged_commands"``, ``"auto"`` (the set-points when logged) or
    ``"stream:NAME"``: the first three columns (roll, pitch, yaw) of ``flight.streams[NAME]``, e.g. an injected
    excitation as ArduPilot's system-identification mode logs it (SIDD) -- the one kind that is exogenous."""
    iv_sp_lags: tuple[float, ...] = (0.0, 0.04, 0.08)
    """Lags of the rate set-point instruments [s]."""
    iv_cmd_lags: tuple[float, ...] = (0.15, 0.25, 0.35)
    """Lags of the command instruments [s] (longer than the rate loop's reaction)."""
    min_first_stage_F: float = 10.0
    dwh_t: float = 1.96
    gyro: str = "auto"
    """Body-rate stream: ``"gyro"`` (IMU), ``"rates"`` (the autopilot's rate message), ``"auto"``: the faster."""
    commands: str = "auto"
    """Torque regressors from ``"motors"`` (logged outputs), ``"mixer"`` (mixer inputs calibrated on the motors,
    :mod:`quadflow.identify.mixer`) or ``"auto"``: the mixer when it is logged faster than the motors and reproduces
    them (R^2 >= :data:`quadflow.identify.mixer.MIN_R2`)."""

    output_error: str = "auto"
    """The output-error refinement after the equation-error fit (:mod:`.output_error`): ``"off"`` (not run),
    ``"report"`` (run and reported in ``diagnostics["output_error"]``, never used) or ``"auto"`` (used when it
    converged and its hold-out rate prediction is at least as good as the equation error's; package docstring)."""
    oe_window_s: float = 0.5
    """Multiple-shooting window of the output-error refinement [s] (each re-initialised: its start is a nuisance)."""
    oe_prediction_tol: float = 0.01
    """How much worse (relative) the output error's hold-out prediction score may be and still count as "at least
    as good" as the equation error's: the score moves by ~1e-4 between the two stages on simulated flights whose
    gains differ by 1-5 %, i.e. it is dominated by what neither model predicts."""
    oe_max_nfev: int = 60
    """Most residual evaluations of the output-error least squares."""

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {
        "lags": ("numbers", _GE0), "delays": ("numbers", _GE0),
        "f_low": ("num", {**_GT0, "unit": "Hz"}), "f_high": ("num?", {**_GT0, "unit": "Hz"}),
        "f_high_cap": ("num", {**_GT0, "unit": "Hz"}), "coherence_min": ("num", {"lo": 0.0, "hi": 1.0}),
        "holdout": ("num", {"lo": 0.0, "hi": 0.9, "lo_open": True, "hi_open": True}),
        "horizons": ("numbers", {**_GT0, "unit": "s"}), "min_prediction_gain": ("num", _GE0),
        "prediction_target": ("choice", ("smoothed", "raw")), "edge_s": ("num", {**_GE0, "unit": "s"}),
        "use_yaw_in_search": ("bool",), "refine": ("bool",), "gyroscopic": ("bool",),
        "estimator": ("choice", ("auto", "ols", "iv")),
        "iv_sp_lags": ("numbers", {**_GE0, "unit": "s"}), "iv_cmd_lags": ("numbers", {**_GE0, "unit": "s"}),
        "min_first_stage_F": ("num", _GE0), "dwh_t": ("num", _GE0),
        "output_error": ("choice", ("off", "report", "auto")), "oe_window_s": ("num", {**_GT0, "unit": "s"}),
        "oe_max_nfev": ("int", 1),
        "oe_prediction_tol": ("num", _GE0),
        "gyro": ("choice", ("auto", "gyro", "rates")), "commands": ("choice", ("auto", "motors", "mixer")),
    }

    def __post_init__(self) -> None:
        check_fields(self, self.RULES, "RotationConfig")
        if self.f_high is not None and not self.f_high > self.f_low:
            raise ConfigError(f"RotationConfig.f_high must be None or above f_low ({self.f_low:g} Hz), got "
                              f"{self.f_high!r}")
        ins = self.instruments
        if not isinstance(ins, str) or (ins not in ("auto", "rate_sp", "lagged_commands") and not (
                ins.startswith("stream:") and len(ins) > 7)):
            raise ConfigError(f"RotationConfig.instruments must be 'auto', 'rate_sp', 'lagged_commands' or "
                              f"'stream:NAME', got {ins!r}")
