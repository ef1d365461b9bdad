"""Settings of the rotational estimator (one job: :class:`RotationConfig`, its defaults and validation)."""

from __future__ import annotations

from dataclasses import dataclass

from ...errors import ConfigError

AXES = ("roll", "pitch", "yaw")
AXIS_GROUP = {"roll": "db_over_Jx", "pitch": "db_over_Jy", "yaw": "k_over_Jz"}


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
    estimator: str = "auto"
    """``"ols"`` (least squares), ``"iv"`` (two-stage least squares on the instruments) or ``"auto"``: 2SLS when the
    Durbin-Wu-Hausman test finds feedback (|t| >= :attr:`dwh_t`) with strong instruments (first-stage F >=
    :attr:`min_first_stage_F`) on roll or pitch, else least squares (package docstring, "Closed loop")."""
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

    def __post_init__(self) -> None:
        if not (0.0 < self.holdout < 0.9):
            raise ConfigError(f"RotationConfig.holdout must be in (0, 0.9), got {self.holdout!r}")
        if not self.lags or not self.delays or min(self.lags) < 0 or min(self.delays) < 0:
            raise ConfigError("RotationConfig.lags and delays must be non-empty and >= 0")
        if not (self.f_low > 0):
            raise ConfigError(f"RotationConfig.f_low must be > 0 Hz, got {self.f_low!r}")
        if self.prediction_target not in ("smoothed", "raw"):
            raise ConfigError(f"RotationConfig.prediction_target must be 'smoothed' or 'raw', got "
                              f"{self.prediction_target!r}")
        if self.gyro not in ("auto", "gyro", "rates"):
            raise ConfigError(f"RotationConfig.gyro must be 'auto', 'gyro' or 'rates', got {self.gyro!r}")
        if self.estimator not in ("auto", "ols", "iv"):
            raise ConfigError(f"RotationConfig.estimator must be 'auto', 'ols' or 'iv', got {self.estimator!r}")
        if self.instruments not in ("auto", "rate_sp", "lagged_commands") and not (
                self.instruments.startswith("stream:") and len(self.instruments) > 7):
            raise ConfigError(f"RotationConfig.instruments must be 'auto', 'rate_sp' or 'lagged_commands', got "
                              f"{self.instruments!r}")
        if self.commands not in ("auto", "motors", "mixer"):
            raise ConfigError(f"RotationConfig.commands must be 'auto', 'motors' or 'mixer', got {self.commands!r}")

