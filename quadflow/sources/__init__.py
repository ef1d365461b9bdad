"""Where Flights come from: flight logs (pymavlink, pyulog) and FMU co-simulation (fmpy).

- :mod:`quadflow.sources.logs`: ``read_log``, ``inspect_log``, ``ingest``, ``detect_kind`` (.tlog, .bin, .log, .ulg)
  - format parsers, each filling a RawLog: :mod:`~quadflow.sources.tlog`, :mod:`~quadflow.sources.dataflash`,
    :mod:`~quadflow.sources.ulog` (autopilot conventions: :mod:`quadflow.autopilots`)
  - :mod:`~quadflow.sources.rawlog` (RawLog, Series, ThrustCurve), :mod:`~quadflow.sources.bytescan` (damaged
    input), :mod:`~quadflow.sources.airborne` (segments), :mod:`~quadflow.sources.convert` (RawLog -> Flights)
- :mod:`quadflow.sources.cosim`: ``fly`` (closed-loop co-simulation); :mod:`~quadflow.sources.python_plant`
  (the plant protocol, ``PythonPlant``), :mod:`~quadflow.sources.setpoint` (start and trim of FMUs that fly
  themselves)
- :mod:`quadflow.sources.fmu`: ``build_fmu``, ``FmuPlant``, ``FmuMapping``

The log writers (sinks) are :mod:`quadflow.writers`.

Names are imported on first use, so ``import quadflow.sources`` loads neither fmpy nor pymavlink.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "read_log": "logs", "inspect_log": "logs", "ingest": "logs", "detect_kind": "logs", "format_info": "logs",
    "fly": "cosim", "PythonPlant": "cosim", "simulate_to_file": "cosim",
    "build_fmu": "fmu", "FmuPlant": "fmu", "FmuMapping": "fmu",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
