"""FMU mappings: which FMU variable is which model quantity (:class:`FmuMapping`, JSON), and resolving a mapping
against an FMU's model description (value references, scale from the declared units, frame signs)."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..._atomic import atomic_write_text
from ...errors import MappingError
from ...model import INPUT_NAMES, STATE_NAMES
from .conventions import (
    ATTITUDES,
    DIM_ONE,
    EULER_ORDERS,
    FRAMES,
    INPUT_ADAPTERS,
    INPUT_KEYS,
    INPUT_OPTIONS,
    MAPPABLE_PARAMS,
    MODEL_UNITS,
    POS_KEYS,
    RATES,
    SETPOINT_INPUT_KINDS,
    UNITS,
    declared_unit,
    same_unit,
    unit_factor,
    unit_info,
)


# ====================================================================== mapping
def finite_number(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


@dataclass(frozen=True)
class VarMap:
    """One FMU variable and its conversion to model units: ``model = scale * fmu + offset`` (then the frame).

    ``scale`` None means: derive it from the FMU variable's declared unit (1 when there is none). ``unit`` is the
    unit the mapping expects the FMU variable to have; it must agree with the unit the FMU declares. ``min`` /
    ``max`` (inputs only, in FMU units) clamp what quadflow sets; the Flight records the clamped value.
    """

    name: str
    scale: float | None = None
    offset: float = 0.0
    unit: str | None = None
    min: float | None = None
    max: float | None = None

    @classmethod
    def parse(cls, spec: Any, where: str) -> VarMap:
        if isinstance(spec, str):
            if not spec:
                raise MappingError(f"{where}: the FMU variable name is empty")
            return cls(spec)
        if not isinstance(spec, Mapping):
            raise MappingError(f"{where}: expected a variable name or an object with name/scale/offset/unit, "
                               f"got {spec!r}")
        allowed = ("name", "scale", "offset", "unit", "min", "max")
        bad = [k for k in spec if k not in allowed]
        if bad:
            raise MappingError(f"{where}: unknown key(s) {bad}; allowed: {', '.join(allowed)}")
        if not isinstance(spec.get("name"), str) or not spec["name"]:
            raise MappingError(f"{where}: 'name' (the FMU variable name) is required")
        scale = spec.get("scale")
        offset = spec.get("offset", 0.0)
        for k, v in (("scale", scale), ("offset", offset), ("min", spec.get("min")), ("max", spec.get("max"))):
            if v is not None and not finite_number(v):
                raise MappingError(f"{where}: {k} must be a finite number, got {v!r}")
        if scale is not None and scale == 0:
            raise MappingError(f"{where}: scale must not be 0")
        lo, hi = spec.get("min"), spec.get("max")
        if lo is not None and hi is not None and not lo < hi:
            raise MappingError(f"{where}: min {lo!r} must be below max {hi!r}")
        unit = spec.get("unit")
        if unit is not None and not isinstance(unit, str):
            raise MappingError(f"{where}: unit must be a string, got {unit!r}")
        return cls(spec["name"], None if scale is None else float(scale), float(offset), unit,
                   None if lo is None else float(lo), None if hi is None else float(hi))

    def to_json(self) -> Any:
        if self.scale is None and self.offset == 0.0 and self.unit is None and self.min is None and self.max is None:
            return self.name
        d: dict[str, Any] = {"name": self.name}
        for k in ("scale", "offset", "unit", "min", "max"):
            v = getattr(self, k)
            if v is not None and not (k == "offset" and v == 0.0):
                d[k] = v
        return d


@dataclass(frozen=True)
class Const:
    """A constant of the mapping (a parameter or adapter constant the FMU has no variable for), in model units."""

    value: float

    @classmethod
    def parse(cls, spec: Any, where: str, model_unit: str) -> Const:
        """A JSON number (model units) or ``{"value": v, "unit": u}`` (converted from ``u``)."""
        if finite_number(spec):
            return cls(float(spec))
        if isinstance(spec, Mapping) and "value" in spec:
            bad = [k for k in spec if k not in ("value", "unit")]
            if bad:
                raise MappingError(f"{where}: unknown key(s) {bad} in a constant; allowed: value, unit")
            v, unit = spec["value"], spec.get("unit")
            if not finite_number(v):
                raise MappingError(f"{where}: value must be a finite number, got {v!r}")
            if unit is None:
                return cls(float(v))
            factor = unit_factor(str(unit), model_unit, where, None)
            return cls(float(v) * factor)
        raise MappingError(f"{where}: expected a number, {{\"value\": v, \"unit\": u}} or an FMU variable, "
                           f"got {spec!r}")

    def to_json(self) -> Any:
        return self.value


_MAPPING_KEYS = ("format", "version", "description", "frame", "inputs", "states", "initial_state", "parameters",
                 "euler_order", "quaternion", "layout")


@dataclass(frozen=True)
class FmuMapping:
    """Which FMU variables are the model's commands, states, parameters and initial state, and how they convert.

    Attributes
    ----------
    inputs
        4 :class:`VarMap` (FMU causality ``input``) in the order of :attr:`input_keys`.
    states
        :class:`VarMap` (causality ``output`` or ``local``) in the order of :attr:`state_keys`.
    frame
        One of :data:`FRAMES`: ``"flu"`` / ``"zup"`` / ``"enu"`` (z-up world, FLU body: no conversion) or ``"ned"``
        (NED world / FRD body, converted by a rotation of pi about x after scale/offset, DESIGN.md 7).
    initial_state
        Empty, or 12 :class:`VarMap` of FMU parameters that set the initial state (ZYX Euler and body rates only).
    parameters
        FMU parameters (:class:`VarMap`) or constants (:class:`Const`, model units) for any of
        :data:`MAPPABLE_PARAMS` (m, d, Jx, Jy, Jz, b, k, xhat1..4, yhat1..4, yaw_sign1..4; FLU layout).
    input_kind
        One of :data:`INPUT_ADAPTERS` (default ``"rotor_command"``).
    input_keys
        The model names of the 4 inputs: u1..u4 for rotor-level adapters, ``thrust tau_x tau_y tau_z`` for
        ``thrust_torque``, ``thrust phi theta psi|yaw_rate`` for ``thrust_attitude``.
    input_options
        Adapter constants: ``omega_max`` (rotor_speed; rad/s, a Const or a VarMap of an FMU parameter),
        ``thrust_coefficient`` / ``torque_coefficient`` (rotor_speed: kF, kM per (rad/s)^2, giving b and k),
        ``thrust_curve`` (``"linear"`` or ``"quadratic"``) and ``hover_thrust`` (thrust_attitude).
    state_keys
        x y z vx vy vz, then ``phi theta psi`` (Euler, :attr:`euler_order`) or ``qw qx qy qz`` (quaternion,
        :attr:`quaternion`), then ``w1 w2 w3`` (body rates) or ``dphi dtheta dpsi`` (rates of the Euler angles).
    euler_order
        ``"ZYX"`` (default, the model's) or ``"XYZ"`` (see :data:`EULER_ORDERS`).
    quaternion
        ``"body_to_world"`` (default: q rotates body vectors into the world) or ``"world_to_body"``.
    layout
        Name of a preset rotor layout (:data:`quadflow.params.LAYOUTS`) when the FMU has no layout parameters.
    source
        The file the mapping came from, or ``"<default>"``.

    JSON file format (:meth:`load`; unknown keys are errors)::

        {"format": "quadflow.fmu_mapping", "version": 1, "frame": "ned",
         "inputs": {"kind": "rotor_speed", "omega_max": {"value": 9500, "unit": "rpm"},
                    "u1": {"name": "rpm_1", "unit": "rpm"}, ...},
         "states": {"x": "pos_n", ..., "qw": "q0", ..., "w1": {"name": "p", "unit": "deg/s"}, ...},
         "parameters": {"m": "mass", "b": 6.0, "d": {"name": "arm", "unit": "mm"}},
         "layout": "px4_quad_x"}

    A variable is a name or ``{"name", "scale", "offset", "unit", "min", "max"}``; ``model = scale * fmu + offset``.
    """

    inputs: tuple[VarMap, ...]
    states: tuple[VarMap, ...]
    frame: str = "flu"
    initial_state: tuple[VarMap, ...] = ()
    parameters: Mapping[str, VarMap | Const] = field(default_factory=dict)
    source: str = field(default="<code>", compare=False)
    input_kind: str = "rotor_command"
    input_keys: tuple[str, ...] = ()
    input_options: Mapping[str, Any] = field(default_factory=dict)
    state_keys: tuple[str, ...] = ()
    euler_order: str = "ZYX"
    quaternion: str = "body_to_world"
    layout: str | None = None

    def __post_init__(self) -> None:
        src = self.source
        if self.frame not in FRAMES:
            raise MappingError(f"{src}: frame {self.frame!r} is not one of {sorted(FRAMES)}")
        if self.input_kind not in INPUT_ADAPTERS:
            raise MappingError(f"{src}: inputs kind {self.input_kind!r} is not one of {list(INPUT_ADAPTERS)}")
        keys = tuple(self.input_keys) or INPUT_KEYS[self.input_kind]
        ok_keys = {INPUT_KEYS[self.input_kind]}
        if self.input_kind == "thrust_attitude":
            ok_keys.add(("thrust", "phi", "theta", "yaw_rate"))
        if keys not in ok_keys:
            raise MappingError(f"{src}: inputs of kind {self.input_kind!r} are {' or '.join(map(str, ok_keys))}, "
                               f"got {keys}")
        object.__setattr__(self, "input_keys", keys)
        if len(self.inputs) != 4:
            raise MappingError(f"{src}: need 4 inputs {list(keys)}, got {len(self.inputs)}")
        bad = [k for k in self.input_options if k not in INPUT_OPTIONS[self.input_kind]]
        if bad:
            raise MappingError(f"{src}: inputs of kind {self.input_kind!r} take no option(s) {bad}; its options: "
                               f"{list(INPUT_OPTIONS[self.input_kind]) or 'none'}")
        object.__setattr__(self, "input_options", dict(self.input_options))
        opts = self.input_options
        if self.input_kind == "rotor_speed" and "omega_max" not in opts:
            raise MappingError(f"{src}: inputs of kind 'rotor_speed' need \"omega_max\" (the rotor speed of command "
                               "1: a number in rad/s, {\"value\": v, \"unit\": \"rpm\"}, or an FMU parameter)")
        if opts.get("thrust_curve", "linear") not in ("linear", "quadratic"):
            raise MappingError(f"{src}: thrust_curve must be 'linear' or 'quadratic', got {opts['thrust_curve']!r}")
        if "hover_thrust" in opts and not (finite_number(opts["hover_thrust"]) and opts["hover_thrust"] > 0):
            raise MappingError(f"{src}: hover_thrust must be a number > 0, got {opts['hover_thrust']!r}")
        skeys = tuple(self.state_keys) or STATE_NAMES
        att = _attitude_of(skeys, src)
        object.__setattr__(self, "state_keys", skeys)
        if len(self.states) != len(skeys):
            raise MappingError(f"{src}: need {len(skeys)} states {list(skeys)}, got {len(self.states)}")
        if self.euler_order not in EULER_ORDERS:
            raise MappingError(f"{src}: euler_order {self.euler_order!r} is not one of {list(EULER_ORDERS)}")
        if self.quaternion not in ("body_to_world", "world_to_body"):
            raise MappingError(f"{src}: quaternion must be 'body_to_world' or 'world_to_body', got "
                               f"{self.quaternion!r}")
        if len(self.initial_state) not in (0, 12):
            raise MappingError(f"{src}: initial_state must name all 12 states {list(STATE_NAMES)} or none, got "
                               f"{len(self.initial_state)}")
        if self.initial_state and (skeys != STATE_NAMES or self.euler_order != "ZYX"):
            raise MappingError(f"{src}: initial_state is supported for ZYX Euler angles and body rates only (this "
                               f"mapping's states are {att}); leave it out and the mission starts where the FMU does")
        bad = [k for k in self.parameters if k not in MAPPABLE_PARAMS]
        if bad:
            raise MappingError(f"{src}: unknown parameter name(s) {bad}; valid: {list(MAPPABLE_PARAMS)}")
        object.__setattr__(self, "parameters", dict(self.parameters))
        if self.layout is not None:
            from ...params import LAYOUTS

            if self.layout not in LAYOUTS:
                raise MappingError(f"{src}: layout {self.layout!r} is not a preset; presets: {sorted(LAYOUTS)}")
        need = {"rotor_thrust": ("b",), "thrust_torque": ("b", "d", "k")}.get(self.input_kind, ())
        missing = [p for p in need if p not in self.parameters]
        if missing:
            raise MappingError(f"{src}: inputs of kind {self.input_kind!r} need the virtual rotor's {missing} in "
                               "\"parameters\" (a number, or the FMU parameter that holds it): "
                               + INPUT_ADAPTERS[self.input_kind])
        names = [v.name for v in (*self.inputs, *self.states, *self.initial_state,
                                  *(p for p in self.parameters.values() if isinstance(p, VarMap)))]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise MappingError(f"{src}: FMU variable(s) {dup} are mapped more than once")

    @property
    def is_setpoint(self) -> bool:
        """True when the inputs are set-points (the FMU closes its own attitude loop)."""
        return self.input_kind in SETPOINT_INPUT_KINDS

    @property
    def attitude(self) -> str:
        """``"euler"`` or ``"quaternion"``."""
        return _attitude_of(self.state_keys, self.source)

    # ------------------------------------------------------------------ construction
    @classmethod
    def default(cls) -> FmuMapping:
        """The mapping of quadflow's own FMU (names as in fmu/README.md, frame flu, unit scale)."""
        return cls(
            inputs=tuple(VarMap(n) for n in INPUT_NAMES),
            states=tuple(VarMap(n) for n in STATE_NAMES),
            frame="flu",
            initial_state=tuple(VarMap(f"{n}_0") for n in STATE_NAMES),
            parameters={n: VarMap(n) for n in MAPPABLE_PARAMS},
            source="<default>",
        )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "<dict>") -> FmuMapping:
        """Build from the JSON structure described in the class docstring; errors name ``source``."""
        if not isinstance(d, Mapping):
            raise MappingError(f"{source}: a mapping is a JSON object, got {type(d).__name__}")
        bad = [k for k in d if k not in _MAPPING_KEYS]
        if bad:
            raise MappingError(f"{source}: unknown key(s) {bad}; allowed: {list(_MAPPING_KEYS)}")
        if d.get("format", "quadflow.fmu_mapping") != "quadflow.fmu_mapping":
            raise MappingError(f"{source}: format {d.get('format')!r} is not 'quadflow.fmu_mapping'")
        if d.get("version", 1) != 1:
            raise MappingError(f"{source}: mapping version {d.get('version')!r}; this quadflow reads version 1")

        def section(key: str, valid: Sequence[str], groups: Sequence[Sequence[str]], required: bool,
                    skip: Sequence[str] = ()) -> tuple[tuple[str, ...], tuple[VarMap, ...]]:
            """``groups``: alternatives, one of which must be complete (keys in ``valid``)."""
            sec = d.get(key)
            if sec is None:
                if required:
                    raise MappingError(f"{source}: section {key!r} is missing; it maps {list(groups[0])}")
                return (), ()
            if not isinstance(sec, Mapping):
                raise MappingError(f"{source}: section {key!r} must be an object {{model name: FMU variable}}")
            unknown = [k for k in sec if k not in valid and k not in skip]
            if unknown:
                raise MappingError(f"{source}: {key} has unknown name(s) {unknown}; valid: {list(valid)}"
                                   + (f" and options {list(skip)}" if skip else ""))
            given = [k for k in sec if k in valid]
            for g in groups:
                if set(given) == set(g):
                    return tuple(g), tuple(VarMap.parse(sec[n], f"{source}: {key}.{n}") for n in g)
            best = min(groups, key=lambda g: len(set(g) ^ set(given)))
            missing = [n for n in best if n not in given]
            extra = [n for n in given if n not in best]
            raise MappingError(f"{source}: {key} is missing {missing}" if missing and not extra else
                               f"{source}: {key} mixes {sorted(given)}; give one of: "
                               + " | ".join(" ".join(g) for g in groups))

        inp = d.get("inputs")
        kind = inp.get("kind", "rotor_command") if isinstance(inp, Mapping) else "rotor_command"
        if kind not in INPUT_ADAPTERS:
            raise MappingError(f"{source}: inputs kind {kind!r} is not one of {list(INPUT_ADAPTERS)}")
        in_groups = [INPUT_KEYS[kind]] + ([("thrust", "phi", "theta", "yaw_rate")]
                                           if kind == "thrust_attitude" else [])
        in_valid = sorted({k for g in in_groups for k in g})
        options = list(INPUT_OPTIONS[kind])
        in_keys, inputs = section("inputs", in_valid, in_groups, True, skip=["kind", *options])
        opts: dict[str, Any] = {}
        for o in options:
            if isinstance(inp, Mapping) and o in inp:
                v = inp[o]
                if o in ("omega_max", "thrust_coefficient", "torque_coefficient"):
                    unit = {"omega_max": "rad/s"}.get(o, "1")
                    opts[o] = (VarMap.parse(v, f"{source}: inputs.{o}") if isinstance(v, str) or
                               (isinstance(v, Mapping) and "name" in v) else Const.parse(v, f"{source}: inputs.{o}",
                                                                                           unit))
                else:
                    opts[o] = v
        st_groups = [(*POS_KEYS, *a, *r) for a in ATTITUDES.values() for r in RATES.values()]
        st_valid = sorted({k for g in st_groups for k in g})
        st_keys, states = section("states", st_valid, st_groups, True)
        _, init = section("initial_state", STATE_NAMES, [STATE_NAMES], False)

        params = d.get("parameters") or {}
        if not isinstance(params, Mapping):
            raise MappingError(f"{source}: section 'parameters' must be an object {{parameter: FMU variable}}")
        bad = [k for k in params if k not in MAPPABLE_PARAMS]
        if bad:
            raise MappingError(f"{source}: parameters has unknown name(s) {bad}; valid: {list(MAPPABLE_PARAMS)}")
        pmap: dict[str, VarMap | Const] = {}
        for k, v in params.items():
            where = f"{source}: parameters.{k}"
            pmap[k] = (VarMap.parse(v, where) if isinstance(v, str) or (isinstance(v, Mapping) and "name" in v)
                       else Const.parse(v, where, MODEL_UNITS[k]))
        frame = d.get("frame", "flu")
        if not isinstance(frame, str) or frame.lower() not in FRAMES:
            raise MappingError(f"{source}: frame {frame!r} is not one of {sorted(FRAMES)}")
        order = d.get("euler_order", "ZYX")
        if not isinstance(order, str) or order.upper() not in EULER_ORDERS:
            raise MappingError(f"{source}: euler_order {order!r} is not one of {list(EULER_ORDERS)}")
        return cls(
            inputs=inputs,
            states=states,
            frame=frame.lower(),
            initial_state=init,
            parameters=pmap,
            source=source,
            input_kind=kind,
            input_keys=in_keys,
            input_options=opts,
            state_keys=st_keys,
            euler_order=order.upper(),
            quaternion=d.get("quaternion", "body_to_world"),
            layout=d.get("layout"),
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> FmuMapping:
        """Read a JSON mapping file (format in the class docstring)."""
        p = Path(path)
        if not p.is_file():
            raise MappingError(f"{p}: no such mapping file")
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise MappingError(f"{p}: not a readable JSON mapping file ({type(e).__name__}: {e})") from None
        return cls.from_dict(d, source=str(p))

    def to_dict(self) -> dict[str, Any]:
        inputs: dict[str, Any] = {} if self.input_kind == "rotor_command" else {"kind": self.input_kind}
        inputs.update({n: v.to_json() for n, v in zip(self.input_keys, self.inputs)})
        inputs.update({k: (v.to_json() if isinstance(v, (VarMap, Const)) else v)
                       for k, v in self.input_options.items()})
        d: dict[str, Any] = {"format": "quadflow.fmu_mapping", "version": 1, "frame": self.frame,
                             "inputs": inputs, "states": {n: v.to_json() for n, v in zip(self.state_keys, self.states)}}
        if self.euler_order != "ZYX":
            d["euler_order"] = self.euler_order
        if self.quaternion != "body_to_world":
            d["quaternion"] = self.quaternion
        if self.initial_state:
            d["initial_state"] = {n: v.to_json() for n, v in zip(STATE_NAMES, self.initial_state)}
        if self.parameters:
            d["parameters"] = {n: v.to_json() for n, v in self.parameters.items()}
        if self.layout is not None:
            d["layout"] = self.layout
        return d

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the mapping as JSON (atomic)."""
        return atomic_write_text(path, json.dumps(self.to_dict(), indent=2))


def _attitude_of(keys: Sequence[str], src: str) -> str:
    for att, ak in ATTITUDES.items():
        for rates, rk in RATES.items():
            if tuple(keys) == (*POS_KEYS, *ak, *rk):
                if att == "quaternion" and rates == "euler":
                    raise MappingError(f"{src}: Euler-angle rates need Euler-angle outputs (the states give a "
                                       "quaternion): map the body rates w1 w2 w3")
                return att
    raise MappingError(f"{src}: states must be {list(POS_KEYS)}, then phi theta psi or qw qx qy qz, then w1 w2 w3 or "
                       f"dphi dtheta dpsi; got {list(keys)}")


# ---------------------------------------------------------------------- resolving a mapping against an FMU
@dataclass(frozen=True)
class _Resolved:
    vr: int
    scale: float  # model = sign * (scale * fmu + offset)
    offset: float
    sign: float
    lo: float = -math.inf  # clamp of the FMU value (inputs)
    hi: float = math.inf

    def to_model(self, v: float) -> float:
        return self.sign * (self.scale * v + self.offset)

    def to_fmu(self, v: float) -> float:
        return (self.sign * v - self.offset) / self.scale

    def model_bounds(self) -> tuple[float, float]:
        a, b = self.to_model(self.lo), self.to_model(self.hi)
        a = -math.inf if math.isnan(a) else a
        b = math.inf if math.isnan(b) else b
        return (min(a, b), max(a, b))


def _listing(variables: Mapping[str, Any], causalities: Sequence[str]) -> str:
    """The FMU's variables of these causalities (its interface first: inputs, outputs, then parameters and locals),
    with their declared units, for error messages."""
    order = {"input": 0, "output": 1, "parameter": 2, "calculatedParameter": 3, "local": 4}
    same = sorted((n for n, v in variables.items() if v.causality in causalities),
                  key=lambda n: (order.get(variables[n].causality, 5), n))
    shown = [f"{n} [{declared_unit(variables[n])}]" if declared_unit(variables[n]) else n for n in same[:80]]
    more = f" (+{len(same) - 80} more)" if len(same) > 80 else ""
    return ", ".join(shown) + more if shown else "(none)"


def _did_you_mean(name: str, variables: Mapping[str, Any], causalities: Sequence[str]) -> str:
    import difflib

    cands = [n for n, v in variables.items() if v.causality in causalities]
    close = difflib.get_close_matches(name, cands, n=3, cutoff=0.6)
    low = [n for n in cands if n.lower() == name.lower()]
    close = list(dict.fromkeys(low + close))[:3]
    return f" (did you mean {' or '.join(map(repr, close))}?)" if close else ""


def resolve(vm: VarMap, model_name: str, variables: Mapping[str, Any], causalities: Sequence[str],
             what: str, src: str, fmu: Path, sign: float = 1.0, model_unit: str | None = None,
             md: Any = None) -> _Resolved:
    var = variables.get(vm.name)
    kinds = "/".join(causalities)
    if var is None:
        raise MappingError(f"{src}: {what} {model_name!r} is mapped to {vm.name!r}, which {fmu.name} does not "
                           f"have{_did_you_mean(vm.name, variables, causalities)}; its {kinds} variables are: "
                           f"{_listing(variables, causalities)}")
    if var.causality not in causalities:
        raise MappingError(f"{src}: {what} {model_name!r} is mapped to {vm.name!r}, which has causality "
                           f"{var.causality!r} in {fmu.name}; {what} variables need causality "
                           f"{' or '.join(causalities)}; its {kinds} variables are: "
                           f"{_listing(variables, causalities)}")
    if var.type != "Real":
        raise MappingError(f"{src}: {vm.name!r} in {fmu.name} is of type {var.type}; {what} {model_name!r} needs "
                           "a Real variable")
    declared = declared_unit(var)
    model_unit = model_unit if model_unit is not None else MODEL_UNITS[model_name]
    if vm.unit is not None and declared is not None and not same_unit(vm.unit, declared, md):
        shown = getattr(var, "displayUnit", None) or getattr(var.declaredType, "displayUnit", None)
        hint = (f" ({vm.unit!r} is only its displayUnit: FMI values are exchanged in the unit, {declared!r})"
                if shown is not None and str(shown) == vm.unit else "")
        raise MappingError(f"{src}: unit mismatch for {what} {model_name!r}: {fmu.name} declares {vm.name!r} in "
                           f"{declared!r}, the mapping says {vm.unit!r}{hint}")
    unit = declared if declared is not None else vm.unit
    scale = vm.scale
    if unit is not None:
        known, target = unit_info(unit, md), UNITS[model_unit]
        if known is None:
            if vm.unit is None or vm.scale is None:
                raise MappingError(f"{src}: {vm.name!r} is in {unit!r}, a unit quadflow cannot convert (not in its "
                                   f"table nor in {fmu.name}'s UnitDefinitions); state \"unit\": {unit!r} and a "
                                   f"\"scale\" to {model_unit!r} in the mapping for {what} {model_name!r}; "
                                   f"{fmu.name}'s {kinds} variables are: {_listing(variables, causalities)}")
        elif known[0] != target[0]:
            if vm.unit is None or vm.scale is None:
                raise MappingError(f"{src}: unit mismatch for {what} {model_name!r} [{model_unit}]: {vm.name!r} is "
                                   f"in {unit!r} in {fmu.name}, which cannot be converted to {model_unit!r}; if "
                                   f"that is intended (e.g. rotor speed for a command), state \"unit\": {unit!r} and "
                                   f"an explicit \"scale\" in the mapping; {fmu.name}'s {kinds} variables are: "
                                   f"{_listing(variables, causalities)}")
        else:
            expected = known[1] / target[1]
            if scale is None:
                scale = expected
            elif target[0] == DIM_ONE:
                pass  # a dimensionless command may be normalised by any scale (e.g. 0..1000 -> 0..1)
            elif abs(scale - expected) > 1e-9 * abs(expected):
                raise MappingError(f"{src}: unit mismatch for {what} {model_name!r}: {vm.name!r} is in {unit!r} in "
                                   f"{fmu.name}, which needs scale {expected:.12g} to {model_unit!r}, but the "
                                   f"mapping gives scale {scale!r}")
    return _Resolved(int(var.valueReference), 1.0 if scale is None else float(scale), vm.offset, sign,
                     -math.inf if vm.min is None else vm.min, math.inf if vm.max is None else vm.max)
