"""The quadrotor FMU: build quadflow's own FMU from ``fmu/`` and step any FMI 2.0 co-simulation FMU as a plant.

* :func:`build_fmu` compiles ``fmu/src/quadrotor.c`` with the system C compiler and zips it with
  ``fmu/modelDescription.xml`` and the sources into ``quadflow_quadrotor.fmu`` (cached, rebuilt when a source
  changes, validated with ``fmpy.validate_fmu``).
* :class:`FmuPlant` steps an FMU through fmpy's ``FMU2Slave`` with pre-built ctypes arrays (no per-step
  allocation besides the returned list): ``reset(s0, params, layout)``, ``step(u, dt) -> state``, ``close()``.
* :class:`FmuMapping` says which FMU variables are the four inputs and the states (with scale, offset, unit and
  frame), which adapter turns quadflow's commands into the FMU's inputs (rotor commands, rotor speeds, rotor
  thrusts, thrust and torques, or thrust and attitude set-points: :data:`INPUT_ADAPTERS`) and its outputs into the
  model's states (Euler angles of either order or a quaternion; body or Euler-angle rates; NED or z-up frames), and
  optionally which are the physical parameters, rotor layout and initial state. A mapping file (JSON) makes any
  quadrotor FMU usable; :meth:`FmuMapping.default` fits quadflow's own FMU; ``fmu/mappings/`` holds examples.

States are in the model convention (DESIGN.md section 2): ``[x y z vx vy vz phi theta psi w1 w2 w3]`` in m, m/s,
rad, rad/s; world frame z up, ZYX Euler angles, body rates in FLU. Commands ``u1..u4`` are normalised.
An FMU without a binary for this platform is compiled from its ``sources/`` with ``fmpy.build.build_platform_binary``.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import math
import os
import shutil
import subprocess
import tempfile
import weakref
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._atomic import atomic_write, atomic_write_text
from ..errors import ConfigError, FMUError, MappingError
from ..frames import NED_TO_ZUP_SIGN_BY_NAME  # NED/FRD -> z-up/FLU sign per state (DESIGN.md 7)
from ..model import INPUT_NAMES, STATE_NAMES, STATE_UNITS
from ..params import PARAM_NAMES, PARAM_UNITS, QuadParams, RotorLayout

FMU_SOURCE_DIR: Path = Path(__file__).resolve().parents[2] / "fmu"
"""The C sources, headers and modelDescription.xml of quadflow's FMU."""

MODEL_IDENTIFIER = "quadflow_quadrotor"
"""modelIdentifier of quadflow's FMU (name of the shared library inside it)."""

DEFAULT_BUILD_DIR: Path = Path(__file__).resolve().parents[2] / "build" / "fmu"
"""Where :func:`build_fmu` caches the built FMU when no output directory is given."""

CFLAGS: tuple[str, ...] = ("-std=c99", "-Wall", "-Werror", "-O2", "-shared", "-fPIC")
"""Compiler flags of :func:`build_fmu` (``-lm`` is appended after the sources)."""

LAYOUT_PARAM_NAMES: tuple[str, ...] = tuple(
    [f"xhat{i}" for i in range(1, 5)] + [f"yhat{i}" for i in range(1, 5)] + [f"yaw_sign{i}" for i in range(1, 5)]
)
"""Mapping keys of the rotor layout (meaning as in :class:`quadflow.params.RotorLayout`)."""

MAPPABLE_PARAMS: tuple[str, ...] = PARAM_NAMES + LAYOUT_PARAM_NAMES
"""Keys allowed in a mapping's ``parameters`` section."""

FRAMES: dict[str, str] = {
    "flu": "world z up (x, y, z as in the model), body Front-Left-Up: no conversion",
    "zup": "the same as flu: world z up, body Front-Left-Up",
    "enu": "world East-North-Up, body Front-Left-Up: a z-up frame, no conversion",
    "ned": "world North-East-Down, body Front-Right-Down: converted by a rotation of pi about x (DESIGN.md 7)",
}
"""Frame conventions a mapping may declare (``"frame"``)."""

INPUT_ADAPTERS: dict[str, str] = {
    "rotor_command": "per-rotor normalised commands u1..u4 (thrust b u^2), passed through (scale/offset only)",
    "rotor_speed": "per-rotor speeds u1..u4 [rad/s or rpm]: omega_i = u_i omega_max (thrust kF omega^2, so "
                   "b = kF omega_max^2, k = kM omega_max^2)",
    "rotor_thrust": "per-rotor thrusts u1..u4 [N]: F_i = b u_i^2 (b from the mapping's parameters)",
    "thrust_torque": "collective thrust [N] and body torques tau_x, tau_y, tau_z [N m] from quadflow's mixer and the "
                     "layout: T = b sum u^2, tau = (d b sum yhat u^2, -d b sum xhat u^2, k sum yaw_sign u^2)",
    "thrust_attitude": "collective thrust command with roll/pitch set-points phi, theta [rad] and a yaw angle (psi) "
                       "or yaw-rate (yaw_rate) set-point: the FMU closes its own attitude loop, quadflow's controller "
                       "only the position and yaw outer loops",
}
"""Input adapters a mapping may declare (``"inputs": {"kind": ...}``)."""

SETPOINT_INPUT_KINDS: frozenset[str] = frozenset({"thrust_attitude"})
"""Adapters whose inputs are set-points (the Flight records them with ``input_kind = "setpoint"``)."""

EULER_ORDERS: dict[str, str] = {
    "ZYX": "R = Rz(psi) Ry(theta) Rx(phi) (yaw-pitch-roll, the model's)",
    "XYZ": "R = Rx(phi) Ry(theta) Rz(psi) (intrinsic x-y'-z'')",
}
"""Euler-angle orders of FMU attitude outputs (rotation body -> world)."""

_ROTOR_KEYS = INPUT_NAMES
_INPUT_KEYS: dict[str, tuple[str, ...]] = {
    "rotor_command": _ROTOR_KEYS, "rotor_speed": _ROTOR_KEYS, "rotor_thrust": _ROTOR_KEYS,
    "thrust_torque": ("thrust", "tau_x", "tau_y", "tau_z"),
    "thrust_attitude": ("thrust", "phi", "theta", "psi"),  # or "yaw_rate" in place of "psi"
}
_INPUT_OPTIONS: dict[str, tuple[str, ...]] = {
    "rotor_command": (), "rotor_thrust": (), "thrust_torque": (),
    "rotor_speed": ("omega_max", "thrust_coefficient", "torque_coefficient"),
    "thrust_attitude": ("thrust_curve", "hover_thrust"),
}
_INPUT_UNIT: dict[str, dict[str, str]] = {
    "rotor_command": dict.fromkeys(_ROTOR_KEYS, "1"), "rotor_speed": dict.fromkeys(_ROTOR_KEYS, "rad/s"),
    "rotor_thrust": dict.fromkeys(_ROTOR_KEYS, "N"),
    "thrust_torque": {"thrust": "N", "tau_x": "N*m", "tau_y": "N*m", "tau_z": "N*m"},
    "thrust_attitude": {"thrust": "1", "phi": "rad", "theta": "rad", "psi": "rad", "yaw_rate": "rad/s"},
}
# NED/FRD -> z-up/FLU sign of each input key (rotor-level inputs are frame free)
_INPUT_NED_SIGN: dict[str, float] = {**dict.fromkeys(_ROTOR_KEYS, 1.0), "thrust": 1.0, "tau_x": 1.0, "tau_y": -1.0,
                                     "tau_z": -1.0, "phi": 1.0, "theta": -1.0, "psi": -1.0, "yaw_rate": -1.0}

_POS_KEYS = ("x", "y", "z", "vx", "vy", "vz")
_ATTITUDES: dict[str, tuple[str, ...]] = {"euler": ("phi", "theta", "psi"), "quaternion": ("qw", "qx", "qy", "qz")}
_RATES: dict[str, tuple[str, ...]] = {"body": ("w1", "w2", "w3"), "euler": ("dphi", "dtheta", "dpsi")}
_STATE_KEY_UNIT: dict[str, str] = {**STATE_UNITS, "qw": "1", "qx": "1", "qy": "1", "qz": "1", "dphi": "rad/s",
                                   "dtheta": "rad/s", "dpsi": "rad/s"}
# NED/FRD -> z-up/FLU sign of each state key: a rotation by pi about x (DESIGN.md 7). Euler angles of either order
# and Euler rates flip like (phi, -theta, -psi) because T Rx(a) T = Rx(a), T Ry(b) T = Ry(-b), T Rz(c) T = Rz(-c);
# the quaternion of T R T is (w, x, -y, -z).
_STATE_NED_SIGN: dict[str, float] = {**NED_TO_ZUP_SIGN_BY_NAME, "qw": 1.0, "qx": 1.0, "qy": -1.0, "qz": -1.0,
                                     "dphi": 1.0, "dtheta": -1.0, "dpsi": -1.0}

# SI signature (kg, m, s, A, K, mol, cd, rad) and factor to the coherent SI unit of each unit name quadflow knows
# (a unit the FMU defines in its UnitDefinitions is taken from there instead)
_L, _V, _ACC = (0, 1, 0, 0, 0, 0, 0, 0), (0, 1, -1, 0, 0, 0, 0, 0), (0, 1, -2, 0, 0, 0, 0, 0)
_ANG, _ANGV = (0, 0, 0, 0, 0, 0, 0, 1), (0, 0, -1, 0, 0, 0, 0, 1)
_ONE, _MASS, _INERTIA = (0,) * 8, (1, 0, 0, 0, 0, 0, 0, 0), (1, 2, 0, 0, 0, 0, 0, 0)
_FORCE, _TORQUE, _TIME, _FREQ = (1, 1, -2, 0, 0, 0, 0, 0), (1, 2, -2, 0, 0, 0, 0, 0), (0, 0, 1, 0, 0, 0, 0, 0), \
    (0, 0, -1, 0, 0, 0, 0, 0)
_UNITS: dict[str, tuple[tuple[int, ...], float]] = {
    "m": (_L, 1.0), "mm": (_L, 1e-3), "cm": (_L, 1e-2), "km": (_L, 1e3), "ft": (_L, 0.3048),
    "m/s": (_V, 1.0), "m.s-1": (_V, 1.0), "mm/s": (_V, 1e-3), "cm/s": (_V, 1e-2), "km/h": (_V, 1.0 / 3.6),
    "ft/s": (_V, 0.3048),
    "m/s^2": (_ACC, 1.0), "m/s2": (_ACC, 1.0), "m.s-2": (_ACC, 1.0),
    "rad": (_ANG, 1.0), "deg": (_ANG, math.pi / 180.0),
    "rad/s": (_ANGV, 1.0), "rad.s-1": (_ANGV, 1.0), "deg/s": (_ANGV, math.pi / 180.0),
    "rpm": (_ANGV, 2.0 * math.pi / 60.0), "rev/min": (_ANGV, 2.0 * math.pi / 60.0),
    "1/s": (_FREQ, 1.0), "s-1": (_FREQ, 1.0), "Hz": (_FREQ, 1.0),
    "1": (_ONE, 1.0), "": (_ONE, 1.0), "-": (_ONE, 1.0), "%": (_ONE, 0.01),
    "kg": (_MASS, 1.0), "g": (_MASS, 1e-3),
    "kg*m^2": (_INERTIA, 1.0), "kg.m2": (_INERTIA, 1.0), "kg*m2": (_INERTIA, 1.0), "kg.m^2": (_INERTIA, 1.0),
    "N": (_FORCE, 1.0), "kN": (_FORCE, 1e3), "N*m": (_TORQUE, 1.0), "N.m": (_TORQUE, 1.0), "Nm": (_TORQUE, 1.0),
    "s": (_TIME, 1.0), "ms": (_TIME, 1e-3),
}

_MODEL_UNITS: dict[str, str] = {**STATE_UNITS, **{n: "1" for n in INPUT_NAMES}, **PARAM_UNITS,
                                **{n: "1" for n in LAYOUT_PARAM_NAMES}}


# ====================================================================== build
def _source_files(src_dir: Path) -> tuple[Path, list[Path], list[Path]]:
    md = src_dir / "modelDescription.xml"
    c_files = sorted((src_dir / "src").glob("*.c"))
    headers = sorted((src_dir / "include").glob("*.h")) + sorted((src_dir / "src").glob("*.h"))
    if not md.is_file() or not c_files:
        raise FMUError(f"FMU sources not found in {src_dir} (need modelDescription.xml and src/*.c); "
                       "build_fmu needs a source checkout of quadflow")
    return md, c_files, headers


def _find_compiler() -> str:
    for cc in (os.environ.get("CC"), "gcc", "cc"):
        if cc and shutil.which(cc):
            return str(shutil.which(cc))
    raise FMUError("no C compiler found (looked for $CC, gcc, cc on PATH); install gcc to build the FMU")


def build_fmu(output_dir: Path | str | None = None, *, force: bool = False) -> Path:
    """Build quadflow's quadrotor FMU and return the path of ``quadflow_quadrotor.fmu``.

    Parameters
    ----------
    output_dir
        Folder for the ``.fmu``; default :data:`DEFAULT_BUILD_DIR` (``<repo>/build/fmu``). An existing FMU there
        is reused when it was built from the same sources and compiler command (a hash stored in the FMU's
        ``documentation/build.json``), otherwise rebuilt.
    force
        Rebuild even when the cached FMU is up to date.

    The shared library is compiled with ``gcc -std=c99 -Wall -Werror -O2 -shared -fPIC -I fmu/include ... -lm``
    ($CC, else gcc, else cc). The FMU holds ``modelDescription.xml``, ``binaries/<platform>/quadflow_quadrotor.so``
    and ``sources/`` (the C file and headers, listed in ``SourceFiles``). It is written atomically and checked with
    ``fmpy.validate_fmu``. Raises :class:`FMUError` with the compiler output when compilation fails.
    """
    import fmpy
    from fmpy.validation import validate_fmu

    md, c_files, headers = _source_files(FMU_SOURCE_DIR)
    out_dir = Path(output_dir) if output_dir is not None else DEFAULT_BUILD_DIR
    out_dir = out_dir.resolve()
    target = out_dir / f"{MODEL_IDENTIFIER}.fmu"
    cc = _find_compiler()
    lib_name = MODEL_IDENTIFIER + fmpy.sharedLibraryExtension
    h = hashlib.sha256()
    for p in [md, *c_files, *headers]:
        h.update(p.name.encode() + b"\0" + p.read_bytes() + b"\0")
    h.update(" ".join((Path(cc).name, *CFLAGS, fmpy.platform)).encode())
    digest = h.hexdigest()
    if target.is_file() and not force and _built_hash(target) == digest:
        return target
    if os.path.lexists(target) and (not target.is_file() or (_built_hash(target) is None and not force)):
        raise FMUError(f"{target}: exists and is not an FMU quadflow built; quadflow does not overwrite it: choose "
                       "another output folder (-o DIR), or use --force (force=True) to replace it"
                       + ("" if target.is_file() else " (a folder is never replaced)"))

    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="quadflow_fmu_build_") as tmp:
        so = Path(tmp) / lib_name
        cmd = [cc, *CFLAGS, "-I", str(FMU_SOURCE_DIR / "include"), *map(str, c_files), "-o", str(so), "-lm"]
        try:
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        except OSError as e:
            raise FMUError(f"cannot run the C compiler {cc}: {e}") from None
        except subprocess.TimeoutExpired:
            raise FMUError(f"the C compiler {cc} did not finish within 300 s: {' '.join(cmd)}") from None
        if res.returncode != 0 or not so.is_file():
            raise FMUError(f"compiling the FMU failed (exit {res.returncode}): {' '.join(cmd)}\n"
                           f"{res.stdout}{res.stderr}".rstrip())
        info = {"source_sha256": digest, "command": cmd[:1] + list(CFLAGS) + ["-I", "include", "src/*.c", "-lm"],
                "platform": fmpy.platform, "compiler_output": (res.stdout + res.stderr).strip()}
        staged = Path(tmp) / target.name  # assembled and validated in the build folder, then written atomically
        with zipfile.ZipFile(staged, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.write(md, "modelDescription.xml")
            zf.write(so, f"binaries/{fmpy.platform}/{lib_name}")
            for p in [*c_files, *headers]:
                zf.write(p, f"sources/{p.name}")
            zf.writestr("documentation/build.json", json.dumps(info, indent=1))
        problems = validate_fmu(str(staged))
        if problems:
            raise FMUError(f"the built FMU does not validate ({FMU_SOURCE_DIR / 'modelDescription.xml'}): "
                           + "; ".join(problems))
        with staged.open("rb") as src:
            atomic_write(target, lambda fh: shutil.copyfileobj(src, fh))
    return target


def _built_hash(path: Path) -> str | None:
    try:
        with zipfile.ZipFile(path) as zf:
            return str(json.loads(zf.read("documentation/build.json"))["source_sha256"])
    except Exception:  # a missing, foreign or broken file simply gets rebuilt
        return None



# ====================================================================== mapping
def _finite(v: Any) -> bool:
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
            if v is not None and not _finite(v):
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
        if _finite(spec):
            return cls(float(spec))
        if isinstance(spec, Mapping) and "value" in spec:
            bad = [k for k in spec if k not in ("value", "unit")]
            if bad:
                raise MappingError(f"{where}: unknown key(s) {bad} in a constant; allowed: value, unit")
            v, unit = spec["value"], spec.get("unit")
            if not _finite(v):
                raise MappingError(f"{where}: value must be a finite number, got {v!r}")
            if unit is None:
                return cls(float(v))
            factor = _unit_factor(str(unit), model_unit, where, None)
            return cls(float(v) * factor)
        raise MappingError(f"{where}: expected a number, {{\"value\": v, \"unit\": u}} or an FMU variable, "
                           f"got {spec!r}")

    def to_json(self) -> Any:
        return self.value


def _unit_factor(unit: str, model_unit: str, where: str, md: Any) -> float:
    """Factor from ``unit`` to ``model_unit`` (same dimension), else MappingError."""
    got = _unit_info(unit, md)
    target = _UNITS[model_unit]
    if got is None:
        known = ", ".join(sorted(k for k in _UNITS if k))
        raise MappingError(f"{where}: unit {unit!r} is not one quadflow knows ({known}) and the FMU does not "
                           "define it")
    if got[0] != target[0]:
        raise MappingError(f"{where}: unit {unit!r} cannot be converted to {model_unit!r} (another dimension)")
    return got[1] / target[1]


def _unit_info(unit: str, md: Any) -> tuple[tuple[int, ...], float] | None:
    """(SI signature, factor to coherent SI) of ``unit``: from the FMU's UnitDefinitions when it defines it
    (fmpy parses them), else from quadflow's table; None when unknown."""
    for u in (getattr(md, "unitDefinitions", None) or []):
        if u.name == unit and u.baseUnit is not None:
            b = u.baseUnit
            if b.offset:
                return None  # an affine unit (e.g. degC) has no factor
            return (b.kg, b.m, b.s, b.A, b.K, b.mol, b.cd, b.rad), float(b.factor)
    return _UNITS.get(unit)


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
        keys = tuple(self.input_keys) or _INPUT_KEYS[self.input_kind]
        ok_keys = {_INPUT_KEYS[self.input_kind]}
        if self.input_kind == "thrust_attitude":
            ok_keys.add(("thrust", "phi", "theta", "yaw_rate"))
        if keys not in ok_keys:
            raise MappingError(f"{src}: inputs of kind {self.input_kind!r} are {' or '.join(map(str, ok_keys))}, "
                               f"got {keys}")
        object.__setattr__(self, "input_keys", keys)
        if len(self.inputs) != 4:
            raise MappingError(f"{src}: need 4 inputs {list(keys)}, got {len(self.inputs)}")
        bad = [k for k in self.input_options if k not in _INPUT_OPTIONS[self.input_kind]]
        if bad:
            raise MappingError(f"{src}: inputs of kind {self.input_kind!r} take no option(s) {bad}; its options: "
                               f"{list(_INPUT_OPTIONS[self.input_kind]) or 'none'}")
        object.__setattr__(self, "input_options", dict(self.input_options))
        opts = self.input_options
        if self.input_kind == "rotor_speed" and "omega_max" not in opts:
            raise MappingError(f"{src}: inputs of kind 'rotor_speed' need \"omega_max\" (the rotor speed of command "
                               "1: a number in rad/s, {\"value\": v, \"unit\": \"rpm\"}, or an FMU parameter)")
        if opts.get("thrust_curve", "linear") not in ("linear", "quadratic"):
            raise MappingError(f"{src}: thrust_curve must be 'linear' or 'quadratic', got {opts['thrust_curve']!r}")
        if "hover_thrust" in opts and not (_finite(opts["hover_thrust"]) and opts["hover_thrust"] > 0):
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
            from ..params import LAYOUTS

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
        in_groups = [_INPUT_KEYS[kind]] + ([("thrust", "phi", "theta", "yaw_rate")]
                                           if kind == "thrust_attitude" else [])
        in_valid = sorted({k for g in in_groups for k in g})
        options = list(_INPUT_OPTIONS[kind])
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
        st_groups = [(*_POS_KEYS, *a, *r) for a in _ATTITUDES.values() for r in _RATES.values()]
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
                       else Const.parse(v, where, _MODEL_UNITS[k]))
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
    for att, ak in _ATTITUDES.items():
        for rates, rk in _RATES.items():
            if tuple(keys) == (*_POS_KEYS, *ak, *rk):
                if att == "quaternion" and rates == "euler":
                    raise MappingError(f"{src}: Euler-angle rates need Euler-angle outputs (the states give a "
                                       "quaternion): map the body rates w1 w2 w3")
                return att
    raise MappingError(f"{src}: states must be {list(_POS_KEYS)}, then phi theta psi or qw qx qy qz, then w1 w2 w3 or "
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


def _declared_unit(var: Any) -> str | None:
    if var.unit is not None:
        return str(var.unit)
    if var.declaredType is not None and getattr(var.declaredType, "unit", None) is not None:
        return str(var.declaredType.unit)
    return None


def _listing(variables: Mapping[str, Any], causalities: Sequence[str]) -> str:
    """The FMU's variables of these causalities (its interface first: inputs, outputs, then parameters and locals),
    with their declared units, for error messages."""
    order = {"input": 0, "output": 1, "parameter": 2, "calculatedParameter": 3, "local": 4}
    same = sorted((n for n, v in variables.items() if v.causality in causalities),
                  key=lambda n: (order.get(variables[n].causality, 5), n))
    shown = [f"{n} [{_declared_unit(variables[n])}]" if _declared_unit(variables[n]) else n for n in same[:80]]
    more = f" (+{len(same) - 80} more)" if len(same) > 80 else ""
    return ", ".join(shown) + more if shown else "(none)"


def _did_you_mean(name: str, variables: Mapping[str, Any], causalities: Sequence[str]) -> str:
    import difflib

    cands = [n for n, v in variables.items() if v.causality in causalities]
    close = difflib.get_close_matches(name, cands, n=3, cutoff=0.6)
    low = [n for n in cands if n.lower() == name.lower()]
    close = list(dict.fromkeys(low + close))[:3]
    return f" (did you mean {' or '.join(map(repr, close))}?)" if close else ""


def _resolve(vm: VarMap, model_name: str, variables: Mapping[str, Any], causalities: Sequence[str],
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
    declared = _declared_unit(var)
    model_unit = model_unit if model_unit is not None else _MODEL_UNITS[model_name]
    if vm.unit is not None and declared is not None and vm.unit != declared:
        raise MappingError(f"{src}: unit mismatch for {what} {model_name!r}: {fmu.name} declares {vm.name!r} in "
                           f"{declared!r}, the mapping says {vm.unit!r}")
    unit = declared if declared is not None else vm.unit
    scale = vm.scale
    if unit is not None:
        known, target = _unit_info(unit, md), _UNITS[model_unit]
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
            elif target[0] == _ONE:
                pass  # a dimensionless command may be normalised by any scale (e.g. 0..1000 -> 0..1)
            elif abs(scale - expected) > 1e-9 * abs(expected):
                raise MappingError(f"{src}: unit mismatch for {what} {model_name!r}: {vm.name!r} is in {unit!r} in "
                                   f"{fmu.name}, which needs scale {expected:.12g} to {model_unit!r}, but the "
                                   f"mapping gives scale {scale!r}")
    return _Resolved(int(var.valueReference), 1.0 if scale is None else float(scale), vm.offset, sign,
                     -math.inf if vm.min is None else vm.min, math.inf if vm.max is None else vm.max)


# ---------------------------------------------------------------------- attitude conversions (plain floats)
def _rot_zyx(phi: float, theta: float, psi: float) -> tuple[float, ...]:
    cf, sf, ct, st, cp, sp = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta), math.cos(psi), \
        math.sin(psi)
    return (ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp,
            ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp,
            -st, sf * ct, cf * ct)


def _rot_xyz(a: float, b: float, c: float) -> tuple[float, ...]:
    """Rx(a) Ry(b) Rz(c), row-major."""
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    return (cb * cc, -cb * sc, sb,
            ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb,
            sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb)


def _rot_quat(w: float, x: float, y: float, z: float) -> tuple[float, ...]:
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0:
        return (math.nan,) * 9
    w, x, y, z = w / n, x / n, y / n, z / n
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


def _zyx_of(R: Sequence[float]) -> tuple[float, float, float]:
    s = -R[6]
    theta = math.asin(1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))
    return math.atan2(R[7], R[8]), theta, math.atan2(R[3], R[0])


def _body_rates_xyz(a: float, b: float, c: float, da: float, db: float, dc: float) -> tuple[float, float, float]:
    """Body rates of R = Rx(a) Ry(b) Rz(c) from the angle rates."""
    cb, sb, cc, sc = math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    return da * cb * cc + db * sc, -da * cb * sc + db * cc, da * sb + dc


def _body_rates_zyx(phi: float, theta: float, dphi: float, dtheta: float, dpsi: float) -> tuple[float, float, float]:
    """Body rates from ZYX Euler rates: w = W(alpha) alpha' (W = M^-1)."""
    cf, sf, ct, st = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
    return dphi - st * dpsi, cf * dtheta + sf * ct * dpsi, -sf * dtheta + cf * ct * dpsi


# ====================================================================== the plant
_Real = ctypes.c_double
_VR = ctypes.c_uint


def _open_fmu(path: Path) -> Any:
    """Read and check an FMU's model description (FMUError naming the file on any problem)."""
    from fmpy import read_model_description

    if not path.exists():
        raise FMUError(f"{path}: no such FMU file")
    if path.is_dir():
        if not (path / "modelDescription.xml").is_file():
            raise FMUError(f"{path}: a folder without modelDescription.xml is not an extracted FMU")
    elif not zipfile.is_zipfile(path):
        raise FMUError(f"{path}: not an FMU (an FMU is a zip archive; this file is not a zip)")
    else:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
        if "modelDescription.xml" not in names:
            shown = ", ".join(names[:20]) + (f" (+{len(names) - 20} more)" if len(names) > 20 else "")
            raise FMUError(f"{path}: not an FMU: the zip holds no modelDescription.xml "
                           f"(it holds: {shown or 'nothing'})")
    # the version first: an FMI 3.0 description would otherwise fail FMI 2.0 expectations with a confusing message
    try:
        if path.is_dir():
            xml = (path / "modelDescription.xml").read_bytes()
        else:
            with zipfile.ZipFile(path) as zf:
                xml = zf.read("modelDescription.xml")
        import xml.etree.ElementTree as ET

        version = ET.fromstring(xml).get("fmiVersion")
    except Exception as e:
        raise FMUError(f"{path}: modelDescription.xml is not readable XML ({type(e).__name__}: {e})") from None
    if version is not None and version.startswith("3"):
        raise FMUError(f"{path}: FMI {version} FMUs are not supported yet; quadflow steps FMI 2.0 "
                       "co-simulation FMUs (export the model as FMI 2.0 co-simulation)")
    if version != "2.0":
        raise FMUError(f"{path}: FMI version {version!r} is not supported; quadflow steps FMI 2.0 co-simulation FMUs")
    try:
        md = read_model_description(str(path), validate=True)
    except Exception as e:
        probs = getattr(e, "problems", None)
        detail = "; ".join(map(str, probs)) if probs else f"{type(e).__name__}: {e}"
        raise FMUError(f"{path}: invalid modelDescription.xml: {detail}") from None
    if md.coSimulation is None:
        raise FMUError(f"{path}: the FMU has no CoSimulation element (model exchange only); quadflow steps FMI 2.0 "
                       "co-simulation FMUs (export it with co-simulation, or wrap it, e.g. with fmpy's "
                       "'add-cswrapper')")
    return md



def _compile_source_fmu(unzipdir: Path, md: Any, fmu: Path, lib: str) -> None:
    """Compile the FMU's ``sources/`` into ``binaries/<platform>/`` of the extracted copy ``unzipdir`` with fmpy's
    own helper, ``fmpy.build.build_platform_binary`` (CMake and the system C compiler). When the model description
    lists no SourceFiles, every ``sources/*.c`` is compiled (the extracted copy's XML is told so; the FMU file
    itself is never changed). FMUError with the build output when it fails."""
    import sys

    src = unzipdir / "sources"
    c_files = sorted(p.name for p in src.glob("*.c")) if src.is_dir() else []
    if not c_files:
        raise FMUError(f"{fmu}: no binary for this platform ({lib}) and no C sources (sources/*.c) to build one from")
    if not md.buildConfigurations or not md.buildConfigurations[0].sourceFileSets:
        import re

        xml_path = unzipdir / "modelDescription.xml"
        raw = xml_path.read_bytes()
        enc = re.search(rb'encoding="([^"]+)"', raw[:200])
        text = raw.decode(enc.group(1).decode() if enc else "utf-8")
        files = "".join(f'<File name="{n}"/>' for n in c_files)
        new, n = re.subn(r"(<CoSimulation\b[^>]*?)\s*/>", rf"\1><SourceFiles>{files}</SourceFiles></CoSimulation>",
                         text, count=1)
        if n == 0:
            new, n = re.subn(r"(<CoSimulation\b[^>]*>)", rf"\1<SourceFiles>{files}</SourceFiles>", text, count=1)
        xml_path.write_bytes(new.encode(enc.group(1).decode() if enc else "utf-8"))
    if shutil.which("cmake") is None:
        raise FMUError(f"{fmu}: no binary for this platform ({lib}); compiling its sources/ with "
                       "fmpy.build.build_platform_binary needs CMake on PATH (pip install cmake)")
    # in a child process: fmpy's helper prints CMake's output to stdout; keep it for the error message instead
    code = ("import sys; from fmpy.build import build_platform_binary; "
            "build_platform_binary(sys.argv[1], build_dir=sys.argv[2])")
    with tempfile.TemporaryDirectory(prefix="quadflow_fmu_cmake_") as bdir:
        try:
            res = subprocess.run([sys.executable, "-c", code, str(unzipdir.resolve()), bdir], capture_output=True,
                                 text=True, timeout=600)
        except subprocess.TimeoutExpired:
            raise FMUError(f"{fmu}: building its binary from sources/ took over 600 s") from None
    if res.returncode != 0 or not (unzipdir / lib).is_file():
        tail = (res.stdout + res.stderr).strip().splitlines()[-15:]
        raise FMUError(f"{fmu}: no binary for this platform ({lib}); building one from its sources/ with "
                       f"fmpy.build.build_platform_binary failed (exit {res.returncode}):\n" + "\n".join(tail))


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
        from fmpy import extract
        from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
        from fmpy.fmi2 import fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE
        from fmpy import calloc, free

        self._closed = True  # until fully open
        self._cleanup = None
        self.fmu_path = Path(fmu_path) if fmu_path is not None else build_fmu()
        self.model_description = md = _open_fmu(self.fmu_path)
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
        units = dict(_INPUT_UNIT[kind])
        if kind == "thrust_attitude":  # a thrust input in a force unit is a thrust [N], else a command
            tv = variables.get(mapping.inputs[0].name)
            tu = mapping.inputs[0].unit or (_declared_unit(tv) if tv is not None else None)
            info = _unit_info(tu, md) if tu else None
            units["thrust"] = "N" if info is not None and info[0] == _FORCE else "1"
        self.thrust_unit = units.get("thrust", "")
        self._in = [_resolve(v, n, variables, ("input",), "input", src, fmu,
                             _INPUT_NED_SIGN[n] if ned else 1.0, units[n], md)
                    for n, v in zip(mapping.input_keys, mapping.inputs)]
        self._out = [_resolve(v, n, variables, ("output", "local"), "state", src, fmu,
                              _STATE_NED_SIGN[n] if ned else 1.0, _STATE_KEY_UNIT[n], md)
                     for n, v in zip(mapping.state_keys, mapping.states)]
        self._init = [_resolve(v, n, variables, ("parameter", "input"), "initial state", src, fmu,
                               _STATE_NED_SIGN[n] if ned else 1.0, None, md)
                      for n, v in zip(STATE_NAMES, mapping.initial_state)]
        self._par = {n: _resolve(v, n, variables, ("parameter",), "parameter", src, fmu, 1.0, None, md)
                     for n, v in mapping.parameters.items() if isinstance(v, VarMap)}
        self._const = {n: v.value for n, v in mapping.parameters.items() if isinstance(v, Const)}
        self._opt_var = {o: _resolve(v, o, variables, ("parameter",), "input option", src, fmu, 1.0,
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
            and mapping.state_keys[9:] == _RATES["body"]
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

        self._unzip: Path
        if self.fmu_path.is_file():
            import fmpy

            with zipfile.ZipFile(self.fmu_path) as zf:
                names = zf.namelist()
            lib = f"binaries/{fmpy.platform}/{md.coSimulation.modelIdentifier}{fmpy.sharedLibraryExtension}"
            self._unzip = Path(extract(str(self.fmu_path), unzipdir=tempfile.mkdtemp(prefix="quadflow_fmu_")))
            self._cleanup = weakref.finalize(self, shutil.rmtree, str(self._unzip), True)
            self.compiled_from_sources = lib not in names
            if self.compiled_from_sources:
                have = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2})
                try:
                    _compile_source_fmu(self._unzip, md, self.fmu_path, lib)
                except FMUError as e:
                    self._cleanup()
                    raise FMUError(f"{e} (binaries inside: {', '.join(have) or 'none'})") from None
        else:
            self._unzip = self.fmu_path  # an extracted FMU folder is used in place
            self.compiled_from_sources = False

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
        fns = self._slave._functions
        self._c = self._slave.component
        self._set_real = fns["fmi2SetReal"]
        self._get_real = fns["fmi2GetReal"]
        self._do_step = fns["fmi2DoStep"]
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
            return [self.thrust_unit] + [_INPUT_UNIT["thrust_attitude"][k] for k in self.mapping.input_keys[1:]]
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
        from ..params import LAYOUTS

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
        p = vals
        if self.mapping.input_kind == "rotor_speed":
            self._adapter = (opts["omega_max"],)
        elif self.mapping.input_kind == "rotor_thrust":
            self._adapter = (p["b"],)
        elif self.mapping.input_kind == "thrust_torque":
            if self.layout is None:
                raise MappingError(f"{self.mapping.source}: inputs of kind 'thrust_torque' need the rotor layout: map "
                                   "xhat1..4, yhat1..4, yaw_sign1..4, give \"layout\": a preset, or pass layout=")
            A = self.layout.mixer_matrix()
            b, d, k = p["b"], p["d"], p["k"]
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
                if not (_finite(v) and v > 0):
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
        if self._set_real(c, self._vr_in, 4, buf) > 1 or self._do_step(c, self._t, dt, 1) > 1:
            self._ready = False
            raise FMUError(f"{self.fmu_path}: step at t = {self._t:.6g} s with u = {list(u)}, dt = {dt} failed"
                           f"{self._log_tail()}; call reset() to start again")
        self._t += dt
        sb = self._s_buf
        if self._get_real(c, self._vr_out, self._n_out, sb) > 1:
            self._ready = False
            raise FMUError(f"{self.fmu_path}: fmi2GetReal of the states failed{self._log_tail()}")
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

    def _convert(self, raw: Sequence[float]) -> list[float]:
        """Generic output adapter: units and frame per variable, then the attitude (any Euler order or a
        quaternion) to ZYX Euler angles and the rates (body or Euler-angle rates) to FLU body rates."""
        v = [a * r + b for r, (a, b) in zip(raw, self._out_conv)]
        m = self.mapping
        if m.attitude == "quaternion":
            qw, qx, qy, qz = v[6:10]
            if m.quaternion == "world_to_body":
                qx, qy, qz = -qx, -qy, -qz
            R = _rot_quat(qw, qx, qy, qz)
            rates = v[10:13]
            angles = None
        else:
            angles = v[6:9]
            R = _rot_xyz(*angles) if m.euler_order == "XYZ" else None
            rates = v[9:12]
        if R is not None:
            phi, theta, psi = _zyx_of(R)
            prev = self._psi_prev  # continuous yaw: atan2 jumps at +-pi, the model's psi does not
            if prev is not None and math.isfinite(psi):
                psi = prev + ((psi - prev + math.pi) % (2.0 * math.pi) - math.pi)
            self._psi_prev = psi
        else:
            phi, theta, psi = angles  # type: ignore[misc]
        if m.state_keys[-1] == "dpsi":
            assert angles is not None
            if m.euler_order == "XYZ":
                w = _body_rates_xyz(angles[0], angles[1], angles[2], *rates)
            else:
                w = _body_rates_zyx(angles[0], angles[1], *rates)
        else:
            w = rates
        return [v[0], v[1], v[2], v[3], v[4], v[5], phi, theta, psi, w[0], w[1], w[2]]

    @property
    def state(self) -> list[float]:
        """The current state (12, model convention); requires :meth:`reset` first."""
        self._check_open()
        sb = self._s_buf
        if self._get_real(self._c, self._vr_out, self._n_out, sb) > 1:
            raise FMUError(f"{self.fmu_path}: fmi2GetReal of the states failed{self._log_tail()}")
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


__all__ = [
    "CFLAGS", "DEFAULT_BUILD_DIR", "EULER_ORDERS", "FMU_SOURCE_DIR", "FRAMES", "INPUT_ADAPTERS",
    "LAYOUT_PARAM_NAMES", "MAPPABLE_PARAMS", "MODEL_IDENTIFIER", "SETPOINT_INPUT_KINDS", "Const", "FmuMapping",
    "FmuPlant", "VarMap", "build_fmu",
]
