"""Checks of user-given numbers and settings, and the one JSON sanitiser: shared by configs, settings and writers.

- :func:`is_number` / :func:`check_number`: one definition of "a real, finite number" (bools are not numbers,
  numpy scalars are), with optional bounds, each failure a :class:`~quadflow.errors.ConfigError` that names the
  field, the allowed range, its unit and the value given.
- :func:`check_fields` / :class:`Validated`: the one validator of the identifiers' configs (PINN, EKF, least
  squares, rotation): each field against a rule of a small table; errors name ``Owner.field``.
- :func:`json_safe`: a JSON-able copy of a value (mappings, sequences, numpy arrays and scalars, enums, paths);
  non-finite floats become ``None`` so that ``json.dumps(..., allow_nan=False)`` never fails and the files stay
  strict JSON.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from .errors import ConfigError

__all__ = ["Validated", "assemble_groups", "check_fields", "check_number", "flat_setting", "is_number",
           "json_safe"]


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
                 hi_open: bool = False, integer: bool = False, finite: bool = True, unit: str = "",
                 optional: bool = False) -> Any:
    """``v`` when it is a real number (an integer with ``integer``) within the bounds, else :class:`ConfigError`.

    ``lo``/``hi`` are inclusive unless ``lo_open``/``hi_open``; ``finite`` (default) refuses NaN and inf; ``unit``
    is named in the message; ``optional``: None is accepted (and returned). Returns ``v`` as a Python ``float``
    (``int`` with ``integer``).
    Example message: ``holdout must be a finite number within [0, 0.5], got 0.7``.
    """
    if optional and v is None:
        return None
    kind = "an integer" if integer else ("a finite number" if finite else "a number")
    kind = f"None or {kind}" if optional else kind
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



def _choices_text(options: Sequence[Any]) -> str:
    opts = [repr(o) for o in options]
    return opts[0] if len(opts) == 1 else ", ".join(opts[:-1]) + f" or {opts[-1]}"


def check_fields(obj: Any, rules: Mapping[str, tuple[Any, ...]], owner: str) -> None:
    """The one validator of the configs: each field of ``obj`` against its rule in ``rules``; a
    :class:`ConfigError` names ``owner.field``, the allowed values or range and the value given.

    Rules (a trailing ``?`` on the kind: None is accepted too):

    - ``("num", {check_number keywords}[, hint])``: a real number (:func:`check_number`); the hint, if any, is
      appended to the message in parentheses;
    - ``("int", lo[, hi])``: an integer (Python or numpy) within ``[lo, hi]``; stored as a Python ``int``;
    - ``("bool",)``: True or False (numpy bools too); stored as a Python ``bool``;
    - ``("choice", options)``: one of the options;
    - ``("pair", what)``: a pair ``(lo, hi)`` of finite numbers with ``lo <= hi``; stored as a tuple of floats;
    - ``("numbers", {check_number keywords})``: a non-empty sequence of numbers, each within the keywords'
      bounds; stored as a tuple of floats;
    - ``("mapping", allowed names, what)``: a mapping name -> finite number > 0, its names among ``allowed``
      (``what`` names them in the error); stored as a dict.

    Values are normalised in place (``object.__setattr__``, so frozen dataclasses work) only where stated.
    """
    from .params import check_names  # here: params imports this module

    for name, rule in rules.items():
        v = getattr(obj, name)
        label = f"{owner}.{name}"
        kind = rule[0]
        if kind.endswith("?"):
            if v is None:
                continue
            kind = kind[:-1]
        if kind == "num":
            try:
                check_number(v, label, **rule[1], optional=rule[0].endswith("?"))
            except ConfigError as e:
                hint = rule[2] if len(rule) > 2 else ""
                raise ConfigError(f"{e}{f' ({hint})' if hint else ''}") from None
        elif kind == "int":
            hi = rule[2] if len(rule) > 2 else None
            object.__setattr__(obj, name, check_number(v, label, lo=rule[1], hi=hi, integer=True))
        elif kind == "bool":
            if not isinstance(v, (bool, np.bool_)):
                raise ConfigError(f"{label} must be True or False, got {v!r}")
            object.__setattr__(obj, name, bool(v))
        elif kind == "choice":
            if isinstance(v, np.ndarray) or v not in rule[1]:
                raise ConfigError(f"{label} must be {_choices_text(rule[1])}, got {v!r}")
        elif kind == "pair":
            b = tuple(v) if isinstance(v, (tuple, list, np.ndarray)) else (v,)
            if len(b) != 2 or not all(is_number(x) and math.isfinite(float(x)) for x in b) or b[0] > b[1]:
                raise ConfigError(f"{label} must be (lo, hi) {rule[1]} with lo <= hi, got {v!r}")
            object.__setattr__(obj, name, (float(b[0]), float(b[1])))
        elif kind == "numbers":
            if isinstance(v, (str, bytes, Mapping)) or not isinstance(v, (Sequence, np.ndarray)) or len(v) == 0:
                raise ConfigError(f"{label} must be a non-empty sequence of numbers, got {v!r}")
            vals = tuple(check_number(x, f"{label}[{i}]", **rule[1]) for i, x in enumerate(v))
            object.__setattr__(obj, name, vals)
        elif kind == "mapping":
            if not isinstance(v, Mapping):
                raise ConfigError(f"{label} must be a mapping {{name: value}}, got {type(v).__name__}")
            check_names(v.keys(), rule[1], what=rule[2])
            for k, x in v.items():
                check_number(x, f"{label}[{k!r}]", lo=0.0, lo_open=True)
            object.__setattr__(obj, name, dict(v))
        else:  # pragma: no cover - a rule table error
            raise AssertionError(f"unknown rule {rule!r} for {name}")


class Validated:
    """Mixin of a config dataclass: ``__post_init__`` checks the fields against ``RULES``, naming ``OWNER``
    (default: the class's name) in the errors (:func:`check_fields`)."""

    RULES: ClassVar[dict[str, tuple[Any, ...]]] = {}
    OWNER: ClassVar[str] = ""

    def __post_init__(self) -> None:
        check_fields(self, self.RULES, self.OWNER or type(self).__name__)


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


def assemble_groups(obj: Any, owner: str, groups: Mapping[str, type], route: Mapping[str, str],
                    given: Mapping[str, Any], flat: Mapping[str, Any], top: Sequence[str] = ()) -> None:
    """Set the sub-configs of a grouped config ``obj`` (a frozen dataclass): each group ``g`` of ``groups``
    (name -> sub-config class) is ``given[g]`` (an instance, or None for the defaults) with the flat settings of
    ``flat`` that ``route`` sends to it (setting name -> group name) applied on top. A flat name that no group
    holds is a TypeError naming every setting (``top`` lists the config's own, ungrouped ones); a sub-config of
    the wrong class is a ConfigError."""
    unknown = [k for k in flat if k not in route]
    if unknown:
        raise TypeError(f"{owner} got unexpected keyword argument(s) {unknown}; settings: "
                        f"{sorted(list(top) + list(groups) + list(route))}")
    for g, cls in groups.items():
        sub = given.get(g)
        if sub is not None and not isinstance(sub, cls):
            raise ConfigError(f"{owner}.{g} must be a {cls.__name__}, got {type(sub).__name__}")
        mine = {k: v for k, v in flat.items() if route[k] == g}
        if sub is None:
            sub = cls(**mine)
        elif mine:
            sub = cls(**{**{f.name: getattr(sub, f.name) for f in dataclasses.fields(cls)}, **mine})
        object.__setattr__(obj, g, sub)


def flat_setting(obj: Any, name: str, route: Mapping[str, str], owner: str) -> Any:
    """Flat read access to a grouped config: ``name`` from the sub-config ``route`` sends it to (for
    ``__getattr__``; an unknown name is an AttributeError naming ``owner``)."""
    g = route.get(name)
    if g is None:
        raise AttributeError(f"{owner} has no setting {name!r}")
    return getattr(object.__getattribute__(obj, g), name)
