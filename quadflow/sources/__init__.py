"""Where Flights come from: flight logs (pymavlink, pyulog), FMU co-simulation (fmpy), and log writers.

- :mod:`quadflow.sources.logs`: ``read_log``, ``inspect_log``, ``ingest``, ``detect_kind`` (.tlog, .bin, .log, .ulg)
- :mod:`quadflow.sources.cosim`: ``fly`` (closed-loop co-simulation), ``PythonPlant``
- :mod:`quadflow.sources.fmu`: ``build_fmu``, ``FmuPlant``, ``FmuMapping``
- :mod:`quadflow.sources.writers`: ``write_tlog``, ``write_dataflash``, ``write_ulog``

Names are imported on first use, so ``import quadflow.sources`` loads neither fmpy nor pymavlink.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "read_log": "logs", "inspect_log": "logs", "ingest": "logs", "detect_kind": "logs", "format_info": "logs",
    "fly": "cosim", "PythonPlant": "cosim", "simulate_to_file": "cosim",
    "build_fmu": "fmu", "FmuPlant": "fmu", "FmuMapping": "fmu",
    "write_tlog": "writers", "write_dataflash": "writers", "write_ulog": "writers",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
