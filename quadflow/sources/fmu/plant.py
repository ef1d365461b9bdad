"""The FMU plant: step any FMI 2.0 co-simulation FMU through fmpy with a mapping (:class:`FmuPlant`)."""

from __future__ import annotations

import ctypes
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import ConfigError, FMUError, MappingError
from ...model import STATE_NAMES
from ...params import PARAM_NAMES, QuadParams, RotorLayout
from .build import build_fmu, open_fmu
from .conventions import (
    DIM_FORCE,
    INPUT_NED_SIGN,
    INPUT_UNIT,
    LAYOUT_PARAM_NAMES,
    MAPPABLE_PARAMS,
    RATES,
    STATE_KEY_UNIT,
    STATE_NED_SIGN,
    body_rates_xyz,
    body_rates_zyx,
    declared_unit,
    rot_quat,
    rot_xyz,
    unit_info,
    zyx_of,
)
from .mapping import Const, FmuMapping, VarMap, finite_number, resolve
from .unpack import unpack_fmu

# ====================================================================== the plant
_Real = ctypes.c_double
_VR = ctypes.c_uint


class FmuPlant:
    """A quadrotor plant stepped by FMI 2.0 co-simulation.

    Protocol (shared with the Python-model plant)::

        s = plant.reset(s0, params, layout)  # (re)initialise; returns the state it starts in (model convention)
        s = plant.step(u, dt)             # hold the 4 inputs u over dt [s]; state after, list of 12
        plant.close()                     # or use ``with FmuPlant(...) as plant:``

    Parameters
    ----------
    fmu_path
        The ``.fmu`` (or an extracted FMU folder); default: :func:`build_fmu` (quadflow's own FMU). An FMU without
        a binary for this platform but with ``sources/`` is compiled with ``fmpy.build.build_platform_binary``.
    mapping
        A :class:`FmuMapping`, a path to a mapping JSON file, or None for :meth:`FmuMapping.default`.
    start_values
        Extra FMU variables set (by FMU name) at every reset, before the mapped values, e.g. for quadflow's FMU
        ``{"step_size": 0.0025, "tau_motor": 0.03, "drag_x": 0.1, "small_angle": True, "ground_contact": False}``.
    instance_name
        FMI instance name.

    The inputs ``u`` of :meth:`step` depend on the mapping's input adapter (:data:`INPUT_ADAPTERS`): four
    normalised rotor commands for the rotor-level adapters (converted to rotor speeds, thrusts or thrust and
    torques as declared), or ``(thrust command, phi, theta, psi | yaw rate)`` set-points in the model convention
    for ``thrust_attitude``. After :meth:`reset`, :attr:`true_params` holds the FMU's own parameter values where
    the mapping names them (None unless all of m, d, Jx, Jy, Jz, b, k are known) and :attr:`layout` its rotor
    layout (or None). States are returned in the model convention (module docstring); an FMU error while
    stepping, NaN inputs (ConfigError) or ``dt <= 0`` (ConfigError) raise; FMU log messages at warning level or
    worse are kept in :attr:`log` and quoted in :class:`FMUError` messages.
    """

    source_kind = "fmu"
    """Flight source kind of data flown on this plant (see quadflow.flight)."""

    def __init__(
        self,
        fmu_path: str | os.PathLike[str] | None = None,
        mapping: FmuMapping | str | os.PathLike[str] | None = None,
        *,
        start_values: Mapping[str, float | bool | int] | None = None,
        instance_name: str = "quadflow",
    ) -> None:
        from fmpy import calloc, free
        from fmpy.fmi2 import (
            FMU2Slave,
            fmi2CallbackAllocateMemoryTYPE,
            fmi2CallbackFreeMemoryTYPE,
            fmi2CallbackFunctions,
            fmi2CallbackLoggerTYPE,
        )

        self._closed = True  # until fully open
        self._cleanup = None
        self.fmu_path = Path(fmu_path) if fmu_path is not None else build_fmu()
        self.model_description = md = open_fmu(self.fmu_path)
        if mapping is None:
            mapping = FmuMapping.default()
        elif not isinstance(mapping, FmuMapping):
            mapping = FmuMapping.load(mapping)
        self.mapping = mapping
        variables = {v.name: v for v in md.modelVariables}
        self._variables = variables
        src, fmu = mapping.source, self.fmu_path
        ned = mapping.frame == "ned"
        kind = mapping.input_kind
        units = dict(INPUT_UNIT[kind])
        if kind == "thrust_attitude":  # a thrust input in a force unit is a thrust [N], else a command
            tv = variables.get(mapping.inputs[0].name)
            tu = mapping.inputs[0].unit or (declared_unit(tv) if tv is not None else None)
            info = unit_info(tu, md) if tu else None
            units["thrust"] = "N" if info is not None and info[0] == DIM_FORCE else "1"
        self.thrust_unit = units.get("thrust", "")
        self._in = [resolve(v, n, variables, ("input",), "input", src, fmu,
                             INPUT_NED_SIGN[n] if ned else 1.0, units[n], md)
                    for n, v in zip(mapping.input_keys, mapping.inputs)]
        self._out = [resolve(v, n, variables, ("output", "local"), "state", src, fmu,
                              STATE_NED_SIGN[n] if ned else 1.0, STATE_KEY_UNIT[n], md)
                     for n, v in zip(mapping.state_keys, mapping.states)]
        self._init = [resolve(v, n, variables, ("parameter", "input"), "initial state", src, fmu,
                               STATE_NED_SIGN[n] if ned else 1.0, None, md)
                      for n, v in zip(STATE_NAMES, mapping.initial_state)]
        self._par = {n: resolve(v, n, variables, ("parameter",), "parameter", src, fmu, 1.0, None, md)
                     for n, v in mapping.parameters.items() if isinstance(v, VarMap)}
        self._const = {n: v.value for n, v in mapping.parameters.items() if isinstance(v, Const)}
        self._opt_var = {o: resolve(v, o, variables, ("parameter",), "input option", src, fmu, 1.0,
                                     {"omega_max": "rad/s"}.get(o, "1"), md)
                         for o, v in mapping.input_options.items() if isinstance(v, VarMap)}
        self._start_values: dict[str, Any] = {}
        for name, value in (start_values or {}).items():
            var = variables.get(name)
            if var is None:
                raise ConfigError(f"start_values names {name!r}, which {fmu.name} does not have; its parameters are: "
                                  + ", ".join(sorted(n for n, v in variables.items() if v.causality == "parameter")))
            if var.causality not in ("parameter", "input"):
                raise ConfigError(f"start_values[{name!r}]: {fmu.name} variable has causality {var.causality!r}; "
                                  "only parameters and inputs can be set")
            if var.type not in ("Real", "Boolean", "Integer"):
                raise ConfigError(f"start_values[{name!r}]: type {var.type} is not supported (Real, Boolean, Integer)")
            ok = (isinstance(value, bool) if var.type == "Boolean" else
                  isinstance(value, int) and not isinstance(value, bool) if var.type == "Integer" else
                  isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value))
            if not ok:
                raise ConfigError(f"start_values[{name!r}]: {fmu.name} variable is {var.type}, got {value!r}")
            self._start_values[name] = value

        # fast paths: identity conversions need no arithmetic per step; ZYX Euler + body rates need no trigonometry
        self._in_identity = kind == "rotor_command" and all(
            r.scale == 1.0 and r.offset == 0.0 and r.sign == 1.0 and r.lo == -math.inf and r.hi == math.inf
            for r in self._in)
        self._linear_out = mapping.attitude == "euler" and mapping.euler_order == "ZYX" \
            and mapping.state_keys[9:] == RATES["body"]
        self._out_identity = self._linear_out and all(r.scale == 1.0 and r.offset == 0.0 and r.sign == 1.0
                                                      for r in self._out)
        self._in_conv = [(r.sign, r.offset, r.scale, r.lo, r.hi) for r in self._in]
        self._out_conv = [(r.sign * r.scale, r.sign * r.offset) for r in self._out]
        self._n_out = len(self._out)
        self._vr_in = (_VR * 4)(*[r.vr for r in self._in])
        self._vr_out = (_VR * self._n_out)(*[r.vr for r in self._out])
        self._u_buf = (_Real * 4)()
        self._s_buf = (_Real * self._n_out)()
        self._psi_prev: float | None = None
        self._adapter: tuple[float, ...] = ()
        self._layout_override: RotorLayout | None = None
        self.param_values: dict[str, float] = {}
        """Model parameters known after :meth:`reset` (FMU values where mapped, constants, overrides)."""
        self.true_params: QuadParams | None = None
        """The FMU's parameters after :meth:`reset` when all seven are known, else None."""
        self.layout: RotorLayout | None = None
        """The FMU's rotor layout after :meth:`reset` (mapped layout parameters or the mapping's preset), or None."""
        self.adapter_values: dict[str, float] = {}
        """Adapter constants in use after :meth:`reset` (e.g. omega_max [rad/s])."""
        self.stop_time: float | None = None
        """Stop time passed to ``fmi2SetupExperiment`` at the next reset (None: undefined); :func:`fly` sets it to
        the flight's length, so FMUs with a default finish time (20-sim: 60 s) fly longer missions."""

        self._unzip, self._cleanup, self.compiled_from_sources = unpack_fmu(self.fmu_path, md, self)

        # callbacks: a logger that keeps the last 50 messages of this instance
        self.log: list[str] = []
        log = self.log

        def _logger(env: Any, instance: bytes, status: int, category: bytes, message: bytes) -> None:
            label = ["ok", "warning", "discard", "error", "fatal", "pending"][status] if 0 <= status < 6 else "?"
            log.append(f"[{label}] {(message or b'').decode('utf-8', 'replace')}")
            del log[:-50]

        # No fmpy.logging.addLoggerProxy: it keeps ONE process-wide logger, so a second plant would steal (and, once
        # closed, dangle) the first one's messages. Messages of FMUs that pass printf arguments therefore arrive
        # unformatted; quadflow's FMU formats its own.
        self._logger_cb = fmi2CallbackLoggerTYPE(_logger)
        self._callbacks = cb = fmi2CallbackFunctions()
        cb.logger = self._logger_cb
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        try:
            self._slave = FMU2Slave(guid=md.guid, unzipDirectory=str(self._unzip),
                                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName=instance_name)
        except Exception as e:
            raise FMUError(f"{self.fmu_path}: cannot load the FMU's shared library: {e}") from None
        try:
            self._slave.instantiate(callbacks=cb, loggingOn=False)
        except Exception as e:
            self._slave.freeLibrary()
            raise FMUError(f"{self.fmu_path}: fmi2Instantiate failed: {e}{self._log_tail()}") from None
        # fmpy's public FMI 2.0 calls on pre-built ctypes arrays (no per-step allocation); each raises
        # fmpy.fmi1.FMICallException when the FMU returns a status worse than fmi2Warning
        from fmpy.fmi1 import FMICallException

        self._fmi_error = FMICallException
        self._c = self._slave.component
        self._set_real = self._slave.fmi2SetReal
        self._get_real = self._slave.fmi2GetReal
        self._do_step = self._slave.fmi2DoStep
        self._t = 0.0
        self._ready = False
        self._needs_reset = False
        self._closed = False

    # ------------------------------------------------------------------ facts for the co-simulation master
    @property
    def input_kind(self) -> str:
        """The mapping's input adapter (:data:`INPUT_ADAPTERS`)."""
        return self.mapping.input_kind

    @property
    def input_keys(self) -> tuple[str, ...]:
        """Model names of the four inputs of :meth:`step`."""
        return self.mapping.input_keys

    @property
    def input_bounds(self) -> list[tuple[float, float]]:
        """Per input of :meth:`step`, the (low, high) bounds in model units that the mapping's min/max imply."""
        return [r.model_bounds() for r in self._in]

    @property
    def input_units(self) -> list[str]:
        """Model unit of each input of :meth:`step` (what a Flight records)."""
        if self.mapping.is_setpoint:
            return [self.thrust_unit] + [INPUT_UNIT["thrust_attitude"][k] for k in self.mapping.input_keys[1:]]
        return ["1"] * 4

    @property
    def declared_params(self) -> dict[str, float]:
        """Model parameters from the model description's start values (and the mapping's constants), before any
        initialisation; :attr:`param_values` after :meth:`reset` is what the FMU actually uses."""
        out = dict(self._const)
        for n, r in self._par.items():
            start = self._variables[self.mapping.parameters[n].name].start  # type: ignore[union-attr]
            try:
                out[n] = r.to_model(float(start))
            except (TypeError, ValueError):
                pass
        return {n: out[n] for n in MAPPABLE_PARAMS if n in out}

    # ------------------------------------------------------------------ helpers
    def _log_tail(self) -> str:
        msgs = [m for m in self.log if not m.startswith("[ok]")]
        return ("; FMU log: " + " | ".join(msgs[-5:])) if msgs else ""

    def _check_open(self) -> None:
        if self._closed:
            raise FMUError(f"{self.fmu_path}: the plant is closed (create a new FmuPlant)")

    def _call(self, what: str, fn: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except Exception as e:
            raise FMUError(f"{self.fmu_path}: {what} failed: {e}{self._log_tail()}") from None

    def _set_by_name(self, name: str, value: Any) -> None:
        var = self._variables[name]
        vr = [var.valueReference]
        if var.type == "Real":
            self._call(f"setting {name}", self._slave.setReal, vr, [float(value)])
        elif var.type == "Boolean":
            self._call(f"setting {name}", self._slave.setBoolean, vr, [bool(value)])
        else:
            self._call(f"setting {name}", self._slave.setInteger, vr, [int(value)])

    def _read_params(self, overrides: Mapping[str, float]) -> None:
        """After initialisation: the model parameters, layout and adapter constants the FMU now uses."""
        from ...params import LAYOUTS

        vals = dict(self._const)
        if self._par:
            names = list(self._par)
            got = self._call("reading the parameters", self._slave.getReal, [self._par[n].vr for n in names])
            vals.update({n: self._par[n].to_model(v) for n, v in zip(names, got)})
        vals.update({n: float(v) for n, v in overrides.items() if n in self._const})  # constants overridden
        opts: dict[str, float] = {}
        for o, v in self.mapping.input_options.items():
            if isinstance(v, Const):
                opts[o] = v.value
            elif isinstance(v, VarMap):
                opts[o] = self._opt_var[o].to_model(self._call(f"reading {v.name}", self._slave.getReal,
                                                               [self._opt_var[o].vr])[0])
        if self.mapping.input_kind == "rotor_speed":
            w = opts["omega_max"]
            if not (math.isfinite(w) and w > 0):
                raise MappingError(f"{self.mapping.source}: omega_max is {w!r} rad/s; it must be finite and > 0")
            for o, p in (("thrust_coefficient", "b"), ("torque_coefficient", "k")):
                if o in opts and p not in vals:
                    vals[p] = opts[o] * w * w  # F = kF omega^2 = (kF omega_max^2) u^2
        self.adapter_values = opts
        self.param_values = {n: vals[n] for n in MAPPABLE_PARAMS if n in vals}
        self.true_params = None
        if all(p in vals for p in PARAM_NAMES):
            try:
                self.true_params = QuadParams(**{p: vals[p] for p in PARAM_NAMES})
            except ConfigError as e:
                raise MappingError(f"{self.mapping.source}: the parameters of {self.fmu_path.name} after "
                                   f"initialisation are not a valid vehicle: {e}") from None
        self.layout = None
        if all(n in vals for n in LAYOUT_PARAM_NAMES):
            xy = tuple((vals[f"xhat{i}"], vals[f"yhat{i}"]) for i in range(1, 5))
            ys = tuple(int(round(vals[f"yaw_sign{i}"])) for i in range(1, 5))
            try:
                lay = RotorLayout(name=f"{self.fmu_path.stem} layout", xy=xy, yaw_sign=ys,
                                  description=f"read from {self.fmu_path.name}'s parameters")
            except ConfigError as e:
                raise MappingError(f"{self.mapping.source}: the rotor layout of {self.fmu_path.name}: {e}") from None
            same = [p for p in LAYOUTS.values() if p.yaw_sign == ys and
                    all(abs(a - b) < 1e-12 for q, r in zip(p.xy, xy) for a, b in zip(q, r))]
            self.layout = same[0] if same else lay
        elif self.mapping.layout is not None:
            self.layout = LAYOUTS[self.mapping.layout]
        if self._layout_override is not None:
            self.layout = self._layout_override
        if self.mapping.input_kind == "rotor_speed":
            self._adapter = (opts["omega_max"],)
        elif self.mapping.input_kind == "rotor_thrust":
            self._adapter = (vals["b"],)
        elif self.mapping.input_kind == "thrust_torque":
            if self.layout is None:
                raise MappingError(f"{self.mapping.source}: inputs of kind 'thrust_torque' need the rotor layout: map "
                                   "xhat1..4, yhat1..4, yaw_sign1..4, give \"layout\": a preset, or pass layout=")
            A = self.layout.mixer_matrix()
            b, d, k = vals["b"], vals["d"], vals["k"]
            self._adapter = tuple(float(v) for v in np.concatenate([A[0] * b, A[1] * d * b, A[2] * d * b, A[3] * k]))

    # ------------------------------------------------------------------ protocol
    def reset(self, s0: Sequence[float], params: QuadParams | Mapping[str, float] | None = None,
              layout: RotorLayout | None = None) -> list[float]:
        """(Re)initialise at time 0, aiming at state ``s0`` (12, model convention); returns the state the FMU
        actually starts in.

        ``params`` / ``layout`` None leave the FMU's own values (its start values after ``start_values``; nothing
        is carried over from an earlier reset). A :class:`QuadParams` sets all seven parameters, a mapping of some
        of them (e.g. ``{"m": 1.2}``) only those; each must be mapped (an FMU parameter or a constant of the
        mapping), else MappingError. ``s0`` is set through the mapping's initial_state when it has one; without,
        the FMU starts where it places itself, and the caller (:func:`quadflow.sources.cosim.fly`) reconciles
        the mission with the returned state. After the call :attr:`true_params`, :attr:`param_values` and
        :attr:`layout` hold what the FMU uses. The FMU is reset with ``fmi2Reset`` and initialised again; it is
        not re-extracted or re-instantiated.
        """
        self._check_open()
        try:
            s = [float(v) for v in s0]
        except (TypeError, ValueError):
            raise ConfigError(f"reset: s0 must be 12 numbers {list(STATE_NAMES)}, got {s0!r}") from None
        if len(s) != 12 or not all(math.isfinite(v) for v in s):
            raise ConfigError(f"reset: s0 must be 12 finite numbers {list(STATE_NAMES)}, got {s}")
        values: dict[str, float] = {}
        if isinstance(params, QuadParams):
            values.update(params.as_dict())
        elif isinstance(params, Mapping):
            bad = [k for k in params if k not in PARAM_NAMES]
            if bad:
                raise ConfigError(f"reset: unknown parameter(s) {bad}; valid: {list(PARAM_NAMES)}")
            for k, v in params.items():
                if not (finite_number(v) and v > 0):
                    raise ConfigError(f"reset: parameter {k} must be a finite number > 0, got {v!r}")
                values[k] = float(v)
        elif params is not None:
            raise ConfigError(f"reset: params must be a QuadParams, a mapping of some of them, or None, got "
                              f"{type(params).__name__}")
        if layout is not None and not isinstance(layout, RotorLayout):
            raise ConfigError(f"reset: layout must be a RotorLayout or None, got {type(layout).__name__}")
        self._layout_override = None
        if layout is not None:
            if layout.n_rotors != 4:
                raise ConfigError(f"reset: layout {layout.name!r} has {layout.n_rotors} rotors; the FMU has 4")
            if self.mapping.input_kind == "thrust_torque" and not all(n in self._par for n in LAYOUT_PARAM_NAMES):
                self._layout_override = layout  # the layout of quadflow's mixer, not of the FMU
            else:
                for i, ((xh, yh), ys) in enumerate(zip(layout.xy, layout.yaw_sign), start=1):
                    values.update({f"xhat{i}": xh, f"yhat{i}": yh, f"yaw_sign{i}": float(ys)})
        missing = [n for n in values if n not in self._par and n not in self._const]
        if missing:
            have = sorted(n for n, v in self._variables.items() if v.causality == "parameter")
            raise MappingError(f"{self.mapping.source}: the mapping names no FMU parameter for {missing}; map them "
                               "or pass params=None / layout=None to keep the FMU's own values; "
                               f"{self.fmu_path.name}'s parameters are: {', '.join(have) or '(none)'}")
        sl = self._slave
        if self._ready or self._needs_reset:
            self._call("fmi2Reset", sl.reset)
        self._ready = False
        self._needs_reset = True
        self._call("fmi2SetupExperiment", sl.setupExperiment, None, 0.0, self.stop_time)
        self._call("fmi2EnterInitializationMode", sl.enterInitializationMode)
        for name, value in self._start_values.items():
            self._set_by_name(name, value)
        to_set = [n for n in values if n in self._par]
        if to_set:
            rs = [self._par[n] for n in to_set]
            self._call("setting parameters", sl.setReal, [r.vr for r in rs],
                       [r.to_fmu(values[n]) for r, n in zip(rs, to_set)])
        if self._init:
            self._call("setting the initial state", sl.setReal, [r.vr for r in self._init],
                       [r.to_fmu(v) for r, v in zip(self._init, s)])
        self._call("fmi2ExitInitializationMode", sl.exitInitializationMode)
        self._read_params({n: v for n, v in values.items() if n in self._const})
        self._t = 0.0
        self._psi_prev = None
        self._ready = True
        return self.state

    def step(self, u: Sequence[float], dt: float) -> list[float]:
        """Hold inputs ``u`` (4, model convention, see the class docstring) for ``dt`` [s]; return the state after
        (list of 12, model convention)."""
        try:
            u1, u2, u3, u4 = u
        except (TypeError, ValueError):
            raise ConfigError(f"step: u must be 4 commands {list(self.mapping.input_keys)}, got {u!r}") from None
        isf = math.isfinite
        try:
            ok = isf(u1) and isf(u2) and isf(u3) and isf(u4)
        except TypeError:
            raise ConfigError(f"step: u must be 4 numbers, got {u!r}") from None
        if not ok:
            raise ConfigError(f"step: commands must be finite, got u = {list(u)} at t = {self._t:.6g} s")
        if not (dt > 0.0 and isf(dt)):
            raise ConfigError(f"step: dt must be finite and > 0, got {dt!r}")
        if not self._ready:
            self._check_open()
            raise FMUError(f"{self.fmu_path}: call reset(s0, params, layout) before step()"
                           + (" (the last step failed)" if self._needs_reset else ""))
        buf = self._u_buf
        if self._in_identity:  # float(): ctypes takes numpy float64 but not float32 / int types as they are
            buf[0] = float(u1)
            buf[1] = float(u2)
            buf[2] = float(u3)
            buf[3] = float(u4)
        else:
            vals = self._adapt(float(u1), float(u2), float(u3), float(u4))
            for i, (v, (sg, off, sc, lo, hi)) in enumerate(zip(vals, self._in_conv)):
                f = (sg * v - off) / sc
                buf[i] = lo if f < lo else (hi if f > hi else f)
        c = self._c
        try:
            self._set_real(c, self._vr_in, 4, buf)
            self._do_step(c, self._t, dt, 1)
        except self._fmi_error:
            self._ready = False
            raise FMUError(f"{self.fmu_path}: step at t = {self._t:.6g} s with u = {list(u)}, dt = {dt} failed"
                           f"{self._log_tail()}; call reset() to start again") from None
        self._t += dt
        sb = self._s_buf
        try:
            self._get_real(c, self._vr_out, self._n_out, sb)
        except self._fmi_error:
            self._ready = False
            raise FMUError(f"{self.fmu_path}: fmi2GetReal of the states failed{self._log_tail()}") from None
        if self._out_identity:
            return sb[:]
        if self._linear_out:
            return [a * v + b for v, (a, b) in zip(sb, self._out_conv)]
        return self._convert(sb)

    def _adapt(self, u1: float, u2: float, u3: float, u4: float) -> tuple[float, float, float, float]:
        """The FMU-side quantities (model units, z-up/FLU) of the four model inputs."""
        kind = self.mapping.input_kind
        if kind == "rotor_command" or kind == "thrust_attitude":
            return u1, u2, u3, u4
        if kind == "rotor_speed":
            w = self._adapter[0]
            return u1 * w, u2 * w, u3 * w, u4 * w
        if kind == "rotor_thrust":
            b = self._adapter[0]
            return b * u1 * u1, b * u2 * u2, b * u3 * u3, b * u4 * u4
        a = self._adapter  # thrust_torque: rows of diag(b, d b, d b, k) A applied to u^2
        q1, q2, q3, q4 = u1 * u1, u2 * u2, u3 * u3, u4 * u4
        return (a[0] * q1 + a[1] * q2 + a[2] * q3 + a[3] * q4, a[4] * q1 + a[5] * q2 + a[6] * q3 + a[7] * q4,
                a[8] * q1 + a[9] * q2 + a[10] * q3 + a[11] * q4, a[12] * q1 + a[13] * q2 + a[14] * q3 + a[15] * q4)

    def _convert(self, raw: Iterable[float]) -> list[float]:
        """Generic output adapter: units and frame per variable, then the attitude (any Euler order or a
        quaternion) to ZYX Euler angles and the rates (body or Euler-angle rates) to FLU body rates."""
        v = [a * r + b for r, (a, b) in zip(raw, self._out_conv)]
        m = self.mapping
        R: tuple[float, ...] | None
        angles: list[float] | None
        if m.attitude == "quaternion":
            qw, qx, qy, qz = v[6:10]
            if m.quaternion == "world_to_body":
                qx, qy, qz = -qx, -qy, -qz
            R = rot_quat(qw, qx, qy, qz)
            rates = v[10:13]
            angles = None
        else:
            angles = v[6:9]
            R = rot_xyz(*angles) if m.euler_order == "XYZ" else None
            rates = v[9:12]
        if R is not None:
            phi, theta, psi = zyx_of(R)
            prev = self._psi_prev  # continuous yaw: atan2 jumps at +-pi, the model's psi does not
            if prev is not None and math.isfinite(psi):
                psi = prev + ((psi - prev + math.pi) % (2.0 * math.pi) - math.pi)
            self._psi_prev = psi
        else:
            assert angles is not None  # R is None only for ZYX Euler angles
            phi, theta, psi = angles
        w: Sequence[float]
        if m.state_keys[-1] == "dpsi":
            assert angles is not None
            if m.euler_order == "XYZ":
                w = body_rates_xyz(angles[0], angles[1], angles[2], *rates)
            else:
                w = body_rates_zyx(angles[0], angles[1], *rates)
        else:
            w = rates
        return [v[0], v[1], v[2], v[3], v[4], v[5], phi, theta, psi, w[0], w[1], w[2]]

    @property
    def state(self) -> list[float]:
        """The current state (12, model convention); requires :meth:`reset` first."""
        self._check_open()
        sb = self._s_buf
        try:
            self._get_real(self._c, self._vr_out, self._n_out, sb)
        except self._fmi_error:
            raise FMUError(f"{self.fmu_path}: fmi2GetReal of the states failed{self._log_tail()}") from None
        if self._linear_out:
            return [a * v + b for v, (a, b) in zip(sb, self._out_conv)]
        return self._convert(sb)

    @property
    def description(self) -> str:
        """One line for reports: the FMU, its mapping, the input adapter and the start values set at each reset."""
        md = self.model_description
        sv = ", ".join(f"{k}={v!r}" for k, v in self._start_values.items())
        kind = self.mapping.input_kind
        tool = f", generated by {md.generationTool}" if getattr(md, "generationTool", None) else ""
        return (f"FMU {md.modelName} (FMI {md.fmiVersion} co-simulation{tool}, {self.fmu_path.name}"
                + (", compiled here from its sources" if self.compiled_from_sources else "") + "), mapping "
                f"{self.mapping.source}" + ("" if kind == "rotor_command" else f", inputs {kind}")
                + (f", start values {sv}" if sv else ""))

    @property
    def time(self) -> float:
        """Simulated time since the last reset [s]."""
        return self._t

    def get(self, name: str) -> float | bool | int:
        """The current value of any FMU variable by its FMU name (FMU units and frame, no conversion)."""
        self._check_open()
        var = self._variables.get(name)
        if var is None:
            raise ConfigError(f"{self.fmu_path.name} has no variable {name!r}")
        fn = {"Real": self._slave.getReal, "Boolean": self._slave.getBoolean, "Integer": self._slave.getInteger}
        if var.type not in fn:
            raise ConfigError(f"{name!r} has type {var.type}; get() reads Real, Boolean and Integer")
        value = self._call(f"reading {name}", fn[var.type], [var.valueReference])[0]
        return bool(value) if var.type == "Boolean" else value

    def close(self) -> None:
        """Terminate and free the FMU instance (this also unloads its library) and remove the extracted files."""
        if self._closed:
            return
        self._closed = True
        self._ready = False
        try:
            try:
                self._slave.terminate()
            except Exception:
                pass  # terminate is not allowed in every state; freeing still is
            self._slave.freeInstance()
        finally:
            if self._cleanup is not None:
                self._cleanup()

    def __enter__(self) -> FmuPlant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"FmuPlant({str(self.fmu_path)!r}, mapping={self.mapping.source!r}, t={self._t:.6g})"
