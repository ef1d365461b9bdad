"""Autopilot conventions, apart from any file format: parameters, frames, motor order and thrust models of
ArduPilot (:mod:`quadflow.autopilots.ardupilot`) and PX4 (:mod:`quadflow.autopilots.px4`), and what both share
(:mod:`quadflow.autopilots.common`: MAVLink vehicle types, the thrust-curve inverse, airframe matching).

The log readers (:mod:`quadflow.sources`) and writers (:mod:`quadflow.writers`) use them; nothing here imports a
reader or a writer.
"""

