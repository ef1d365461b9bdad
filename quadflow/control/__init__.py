"""Closed-loop co-simulation inputs: controllers, missions, command excitation (DESIGN.md §1, §2).

One module per job, re-exported here (``from quadflow.control import Controller, get_mission`` etc.):
:mod:`.controllers` (the cascaded :class:`Controller`, :class:`SetpointController`, :class:`ControllerConfig`),
:mod:`.missions` (:class:`Mission`, :class:`Reference`, the named missions, trajectory CSV files),
:mod:`.excitation` (:class:`Excitation`) and :mod:`.vehicles` (:func:`random_quadrotor`).
"""

from __future__ import annotations

from .controllers import (
    DEFAULT_SETPOINT_POS_BANDWIDTH,
    DEFAULT_SETPOINT_YAW_BANDWIDTH,
    Controller,
    ControllerConfig,
    SetpointController,
    wrap_angle,
)
from .excitation import DEFAULT_EXCITATION_NOTE, Excitation
from .missions import (
    HOVER_STEPS,
    MISSIONS,
    PAPER,
    Mission,
    Reference,
    get_mission,
    load_trajectory_csv,
    mission_names,
)
from .vehicles import random_quadrotor

__all__ = [
    "DEFAULT_EXCITATION_NOTE", "DEFAULT_SETPOINT_POS_BANDWIDTH", "DEFAULT_SETPOINT_YAW_BANDWIDTH", "HOVER_STEPS",
    "MISSIONS", "PAPER", "Controller", "ControllerConfig", "Excitation", "Mission", "Reference", "SetpointController",
    "get_mission", "load_trajectory_csv", "mission_names", "random_quadrotor", "wrap_angle",
]
