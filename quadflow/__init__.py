"""quadflow: identify the dynamic model of a quadrotor from flight data (PINN, EKF, least squares)."""

from .errors import QuadflowError
from .flight import Flight, FlightMeta
from .model import INPUT_NAMES, OUTPUT_NAMES, STATE_NAMES, QuadModel
from .params import GROUP_NAMES, LAYOUTS, PARAM_NAMES, TABLE1, QuadParams, RotorLayout, get_layout

__version__ = "0.1.0"

__all__ = [
    "Flight", "FlightMeta", "GROUP_NAMES", "INPUT_NAMES", "LAYOUTS", "OUTPUT_NAMES", "PARAM_NAMES", "QuadModel",
    "QuadParams", "QuadflowError", "RotorLayout", "STATE_NAMES", "TABLE1", "get_layout",
]
