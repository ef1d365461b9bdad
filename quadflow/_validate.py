"""Checks of user-given numbers and the one JSON sanitiser: shared by configs, settings and report writers.

- :func:`is_number` / :func:`check_number`: one definition of "a real, finite number" (bools are not numbers,
  numpy scalars are), with optional bounds, each failure a :class:`~quadflow.errors.ConfigError` that names the
  field, the allowed range, its unit and the value given.
- :func:`json_safe`: a JSON-able copy of a value (mappings, sequences, numpy arrays and scalars, enums, paths);
  non-finite floats become ``None`` so that ``json.dumps(..., allow_nan=False)`` never fails and the files stay
  strict JSON.
"""

from __future__ import annotations

import enum
import math
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from .errors import ConfigError

__all__ = ["check_number", "is_number", "json_safe"]


def is_number(v: Any) -> bool:
    """True for a real number (int, float, numpy integer or floating); False for bools and everything else."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _range_text(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    if lo is not None and hi is not None:
        return f"within {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi:g}"
    return ""


def check_number(v: Any, name: str, *, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
                 hi_open: bool = False, integer: bool = False, finite: bool = True, unit: str = "") -> Any:
    """``v`` when it is a real number (an integer with ``integer``) within the bounds, else :class:`ConfigError`.

    ``lo``/``hi`` are inclusive unless ``lo_open``/``hi_open``; ``finite`` (default) refuses NaN and inf; ``unit``
    is named in the message. Returns ``v`` as a Python ``float`` (``int`` with ``integer``).
    Example message: ``holdout must be a finite number within [0, 0.5], got 0.7``.
    """
    kind = "an integer" if integer else ("a finite number" if finite else "a number")
    rng = _range_text(lo, hi, lo_open, hi_open)
    what = f"{name} must be {kind}{' ' + rng if rng else ''}{f' [{unit}]' if unit else ''}, got {v!r}"
    ok = is_number(v) and (not integer or isinstance(v, (int, np.integer)))
    if ok:
        f = float(v)
        if finite and not math.isfinite(f):
            ok = False
        elif math.isnan(f):
            ok = False
        elif lo is not None and (f < lo or (lo_open and f == lo)):
            ok = False
        elif hi is not None and (f > hi or (hi_open and f == hi)):
            ok = False
    if not ok:
        raise ConfigError(what)
    return int(v) if integer else float(v)


def json_safe(v: Any, *, max_items: int | None = None) -> Any:
    """A JSON-able copy of ``v``.

    Mappings become dicts with string keys, lists/tuples/sets and numpy arrays lists, numpy scalars Python
    scalars, non-finite floats ``None``, enums their value, paths strings, pandas tables ``"table(rows, cols)"``;
    any other object its ``str``. With ``max_items``, an array or sequence longer than that is replaced by a
    short description (``"array(1500, 12)"``, ``"list[1500]"``), for diagnostics that should stay small.
    """
    if v is None or isinstance(v, (bool, str)):
        return str(v) if isinstance(v, str) and type(v) is not str else v
    if isinstance(v, enum.Enum):
        return json_safe(v.value, max_items=max_items)
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, Mapping):
        return {str(k): json_safe(x, max_items=max_items) for k, x in v.items()}
    if isinstance(v, np.ndarray):
        if max_items is not None and v.size > max_items:
            return f"array{v.shape}"
        return json_safe(v.tolist(), max_items=max_items)
    if isinstance(v, (list, tuple, set, frozenset)):
        items = sorted(v, key=str) if isinstance(v, (set, frozenset)) else v
        if max_items is not None and len(items) > max_items:
            return f"list[{len(items)}]"
        return [json_safe(x, max_items=max_items) for x in items]
    if isinstance(v, os.PathLike):
        return os.fspath(v)
    shape = getattr(v, "shape", None)
    if shape is not None and hasattr(v, "columns"):  # a pandas DataFrame, without importing pandas here
        return f"table{tuple(shape)}"
    return str(v)
