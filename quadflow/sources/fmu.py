"""The quadrotor FMU: build quadflow's own FMU from ``fmu/`` and step any FMI 2.0 co-simulation FMU as a plant.

* :func:`build_fmu` compiles ``fmu/src/quadrotor.c`` with the system C compiler and zips it with
  ``fmu/modelDescription.xml`` and the sources into ``quadflow_quadrotor.fmu`` (cached, rebuilt when a source
  changes, validated with ``fmpy.validate_fmu``).
* :class:`FmuPlant` steps an FMU through fmpy's ``FMU2Slave`` with pre-built ctypes arrays (no per-step
  allocation besides the returned list): ``reset(s0, params, layout)``, ``step(u, dt) -> state``, ``close()``.
* :class:`FmuMapping` says which FMU variables are the four commands and the twelve states (with scale, offset,
  unit and frame), and optionally which are the physical parameters, rotor layout and initial state. A mapping
  file (JSON) makes any quadrotor FMU usable; :meth:`FmuMapping.default` fits quadflow's own FMU.

States are in the model convention (DESIGN.md section 2): ``[x y z vx vy vz phi theta psi w1 w2 w3]`` in m, m/s,
rad, rad/s; world frame z up, ZYX Euler angles, body rates in FLU. Commands ``u1..u4`` are normalised.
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
    "ned": "world North-East-Down, body Front-Right-Down: converted by a rotation of pi about x (DESIGN.md 7)",
}

# unit name -> (dimension, factor to the SI-coherent unit of that dimension)
_UNITS: dict[str, tuple[str, float]] = {
    "m": ("L", 1.0), "mm": ("L", 1e-3), "cm": ("L", 1e-2), "km": ("L", 1e3), "ft": ("L", 0.3048),
    "m/s": ("L/T", 1.0), "m.s-1": ("L/T", 1.0), "mm/s": ("L/T", 1e-3), "cm/s": ("L/T", 1e-2),
    "km/h": ("L/T", 1.0 / 3.6), "ft/s": ("L/T", 0.3048),
    "m/s^2": ("L/T2", 1.0), "m/s2": ("L/T2", 1.0), "m.s-2": ("L/T2", 1.0),
    "rad": ("A", 1.0), "deg": ("A", math.pi / 180.0),
    "rad/s": ("A/T", 1.0), "rad.s-1": ("A/T", 1.0), "deg/s": ("A/T", math.pi / 180.0),
    "rpm": ("A/T", 2.0 * math.pi / 60.0), "rev/min": ("A/T", 2.0 * math.pi / 60.0),
    "1": ("1", 1.0), "": ("1", 1.0), "-": ("1", 1.0), "%": ("1", 0.01),
    "kg": ("M", 1.0), "g": ("M", 1e-3),
    "kg*m^2": ("ML2", 1.0), "kg.m2": ("ML2", 1.0), "kg*m2": ("ML2", 1.0), "kg.m^2": ("ML2", 1.0),
    "N": ("F", 1.0), "N*m": ("FL", 1.0), "N.m": ("FL", 1.0), "Nm": ("FL", 1.0),
    "s": ("T", 1.0), "ms": ("T", 1e-3),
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
@dataclass(frozen=True)
class VarMap:
    """One FMU variable and its conversion to model units: ``model = scale * fmu + offset`` (then the frame).

    ``scale`` None means: derive it from the FMU variable's declared unit (1 when there is none). ``unit`` is the
    unit the mapping expects the FMU variable to have; it must agree with the unit the FMU declares.
    """

    name: str
    scale: float | None = None
    offset: float = 0.0
    unit: str | None = None

    @classmethod
    def parse(cls, spec: Any, where: str) -> VarMap:
        if isinstance(spec, str):
            return cls(spec)
        if not isinstance(spec, Mapping):
            raise MappingError(f"{where}: expected a variable name or an object with name/scale/offset/unit, "
                               f"got {spec!r}")
        bad = [k for k in spec if k not in ("name", "scale", "offset", "unit")]
        if bad:
            raise MappingError(f"{where}: unknown key(s) {bad}; allowed: name, scale, offset, unit")
        if not isinstance(spec.get("name"), str) or not spec["name"]:
            raise MappingError(f"{where}: 'name' (the FMU variable name) is required")
        scale = spec.get("scale")
        offset = spec.get("offset", 0.0)
        for k, v in (("scale", scale), ("offset", offset)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
                raise MappingError(f"{where}: {k} must be a finite number, got {v!r}")
        if scale is not None and scale == 0:
            raise MappingError(f"{where}: scale must not be 0")
        unit = spec.get("unit")
        if unit is not None and not isinstance(unit, str):
            raise MappingError(f"{where}: unit must be a string, got {unit!r}")
        return cls(spec["name"], None if scale is None else float(scale), float(offset), unit)

    def to_json(self) -> Any:
        if self.scale is None and self.offset == 0.0 and self.unit is None:
            return self.name
        d: dict[str, Any] = {"name": self.name}
        if self.scale is not None:
            d["scale"] = self.scale
        if self.offset != 0.0:
            d["offset"] = self.offset
        if self.unit is not None:
            d["unit"] = self.unit
        return d


_MAPPING_KEYS = ("format", "version", "description", "frame", "inputs", "states", "initial_state", "parameters")


@dataclass(frozen=True)
class FmuMapping:
    """Which FMU variables are the model's commands, states, parameters and initial state.

    Attributes
    ----------
    inputs
        4 :class:`VarMap`, for ``u1..u4`` (FMU causality ``input``).
    states
        12 :class:`VarMap`, for :data:`quadflow.model.STATE_NAMES` (causality ``output`` or ``local``).
    frame
        ``"flu"`` (model convention) or ``"ned"`` (NED world / FRD body, converted per DESIGN.md 7 after
        scale/offset: positions and velocities (x, -y, -z), rates (p, -q, -r), Euler (phi, -theta, -psi)).
    initial_state
        Empty, or 12 :class:`VarMap` of FMU parameters that set the initial state (same conversion, inverted).
    parameters
        FMU parameters for any of :data:`MAPPABLE_PARAMS` (m, d, Jx, Jy, Jz, b, k, xhat1..4, yhat1..4,
        yaw_sign1..4), converted with scale/offset only (layout values in quadflow's FLU convention).
    source
        The file the mapping came from, or ``"<default>"``.

    JSON file format (:meth:`load`; unknown keys are errors)::

        {"format": "quadflow.fmu_mapping", "version": 1, "frame": "ned",
         "inputs": {"u1": "cmd_1", ...},
         "states": {"x": "pos_n", "phi": {"name": "roll_deg", "unit": "deg"}, ...},
         "initial_state": {"x": "pos_n_0", ...},          (optional: all 12 or none)
         "parameters": {"m": "mass", "b": {"name": "kT", "scale": 2.0}}}   (optional)

    A variable is a name or ``{"name", "scale", "offset", "unit"}``; ``model = scale * fmu + offset``.
    """

    inputs: tuple[VarMap, ...]
    states: tuple[VarMap, ...]
    frame: str = "flu"
    initial_state: tuple[VarMap, ...] = ()
    parameters: Mapping[str, VarMap] = field(default_factory=dict)
    source: str = field(default="<code>", compare=False)

    def __post_init__(self) -> None:
        src = self.source
        if self.frame not in FRAMES:
            raise MappingError(f"{src}: frame {self.frame!r} is not one of {sorted(FRAMES)}")
        if len(self.inputs) != 4:
            raise MappingError(f"{src}: need 4 inputs {list(INPUT_NAMES)}, got {len(self.inputs)}")
        if len(self.states) != 12:
            raise MappingError(f"{src}: need 12 states {list(STATE_NAMES)}, got {len(self.states)}")
        if len(self.initial_state) not in (0, 12):
            raise MappingError(f"{src}: initial_state must name all 12 states {list(STATE_NAMES)} or none, got "
                               f"{len(self.initial_state)}")
        bad = [k for k in self.parameters if k not in MAPPABLE_PARAMS]
        if bad:
            raise MappingError(f"{src}: unknown parameter name(s) {bad}; valid: {list(MAPPABLE_PARAMS)}")
        object.__setattr__(self, "parameters", dict(self.parameters))
        names = [v.name for v in (*self.inputs, *self.states, *self.initial_state, *self.parameters.values())]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise MappingError(f"{src}: FMU variable(s) {dup} are mapped more than once")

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

        def section(key: str, names: Sequence[str], required: bool) -> tuple[VarMap, ...]:
            sec = d.get(key)
            if sec is None:
                if required:
                    raise MappingError(f"{source}: section {key!r} is missing; it maps {list(names)}")
                return ()
            if not isinstance(sec, Mapping):
                raise MappingError(f"{source}: section {key!r} must be an object {{model name: FMU variable}}")
            unknown = [k for k in sec if k not in names]
            if unknown:
                raise MappingError(f"{source}: {key} has unknown name(s) {unknown}; valid: {list(names)}")
            missing = [n for n in names if n not in sec]
            if missing:
                raise MappingError(f"{source}: {key} is missing {missing}")
            return tuple(VarMap.parse(sec[n], f"{source}: {key}.{n}") for n in names)

        params = d.get("parameters") or {}
        if not isinstance(params, Mapping):
            raise MappingError(f"{source}: section 'parameters' must be an object {{parameter: FMU variable}}")
        bad = [k for k in params if k not in MAPPABLE_PARAMS]
        if bad:
            raise MappingError(f"{source}: parameters has unknown name(s) {bad}; valid: {list(MAPPABLE_PARAMS)}")
        frame = d.get("frame", "flu")
        if not isinstance(frame, str) or frame.lower() not in FRAMES:
            raise MappingError(f"{source}: frame {frame!r} is not one of {sorted(FRAMES)}")
        return cls(
            inputs=section("inputs", INPUT_NAMES, True),
            states=section("states", STATE_NAMES, True),
            frame=frame.lower(),
            initial_state=section("initial_state", STATE_NAMES, False),
            parameters={k: VarMap.parse(v, f"{source}: parameters.{k}") for k, v in params.items()},
            source=source,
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
        d: dict[str, Any] = {"format": "quadflow.fmu_mapping", "version": 1, "frame": self.frame,
                             "inputs": {n: v.to_json() for n, v in zip(INPUT_NAMES, self.inputs)},
                             "states": {n: v.to_json() for n, v in zip(STATE_NAMES, self.states)}}
        if self.initial_state:
            d["initial_state"] = {n: v.to_json() for n, v in zip(STATE_NAMES, self.initial_state)}
        if self.parameters:
            d["parameters"] = {n: v.to_json() for n, v in self.parameters.items()}
        return d

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the mapping as JSON (atomic)."""
        return atomic_write_text(path, json.dumps(self.to_dict(), indent=2))


# ---------------------------------------------------------------------- resolving a mapping against an FMU
@dataclass(frozen=True)
class _Resolved:
    vr: int
    scale: float  # model = sign * (scale * fmu + offset)
    offset: float
    sign: float

    def to_model(self, v: float) -> float:
        return self.sign * (self.scale * v + self.offset)

    def to_fmu(self, v: float) -> float:
        return (self.sign * v - self.offset) / self.scale


def _declared_unit(var: Any) -> str | None:
    if var.unit is not None:
        return str(var.unit)
    if var.declaredType is not None and getattr(var.declaredType, "unit", None) is not None:
        return str(var.declaredType.unit)
    return None


def _resolve(vm: VarMap, model_name: str, variables: Mapping[str, Any], causalities: Sequence[str],
             what: str, src: str, fmu: Path, sign: float = 1.0) -> _Resolved:
    var = variables.get(vm.name)
    if var is None:
        same = sorted(n for n, v in variables.items() if v.causality in causalities)
        raise MappingError(f"{src}: {what} {model_name!r} is mapped to {vm.name!r}, which {fmu.name} does not "
                           f"have; its {'/'.join(causalities)} variables are: {', '.join(same) or '(none)'}")
    if var.causality not in causalities:
        raise MappingError(f"{src}: {what} {model_name!r} is mapped to {vm.name!r}, which has causality "
                           f"{var.causality!r} in {fmu.name}; {what} variables need causality "
                           f"{' or '.join(causalities)}")
    if var.type != "Real":
        raise MappingError(f"{src}: {vm.name!r} in {fmu.name} is of type {var.type}; {what} {model_name!r} needs "
                           "a Real variable")
    declared = _declared_unit(var)
    model_unit = _MODEL_UNITS[model_name]
    if vm.unit is not None and declared is not None and vm.unit != declared:
        raise MappingError(f"{src}: unit mismatch for {what} {model_name!r}: {fmu.name} declares {vm.name!r} in "
                           f"{declared!r}, the mapping says {vm.unit!r}")
    unit = declared if declared is not None else vm.unit
    scale = vm.scale
    if unit is not None:
        known, target = _UNITS.get(unit), _UNITS[model_unit]
        if known is None:
            if vm.unit is None:
                raise MappingError(f"{src}: {fmu.name} declares {vm.name!r} in {unit!r}, a unit quadflow does "
                                   f"not know; state \"unit\": {unit!r} and a \"scale\" to {model_unit!r} in the "
                                   f"mapping for {what} {model_name!r}")
        elif known[0] != target[0]:
            if vm.unit is None or vm.scale is None:
                raise MappingError(f"{src}: unit mismatch for {what} {model_name!r} [{model_unit}]: {vm.name!r} is "
                                   f"in {unit!r} in {fmu.name}; if that is intended (e.g. rotor speed for a "
                                   f"command), state \"unit\": {unit!r} and an explicit \"scale\" in the mapping")
        else:
            expected = known[1] / target[1]
            if scale is None:
                scale = expected
            elif target[0] == "1":
                pass  # a dimensionless command may be normalised by any scale (e.g. 0..1000 -> 0..1)
            elif abs(scale - expected) > 1e-9 * abs(expected):
                raise MappingError(f"{src}: unit mismatch for {what} {model_name!r}: {vm.name!r} is in {unit!r} in "
                                   f"{fmu.name}, which needs scale {expected:.12g} to {model_unit!r}, but the "
                                   f"mapping gives scale {scale!r}")
    return _Resolved(int(var.valueReference), 1.0 if scale is None else float(scale), vm.offset, sign)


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


class FmuPlant:
    """A quadrotor plant stepped by FMI 2.0 co-simulation.

    Protocol (shared with the Python-model plant)::

        plant.reset(s0, params, layout)   # (re)initialise; as often as needed, the FMU is extracted only once
        s = plant.step(u, dt)             # hold u (4 normalised commands) over dt [s]; state after, list of 12
        plant.close()                     # or use ``with FmuPlant(...) as plant:``

    Parameters
    ----------
    fmu_path
        The ``.fmu`` (or an extracted FMU folder); default: :func:`build_fmu` (quadflow's own FMU).
    mapping
        A :class:`FmuMapping`, a path to a mapping JSON file, or None for :meth:`FmuMapping.default`.
    start_values
        Extra FMU variables set (by FMU name) at every reset, before the mapped values, e.g. for quadflow's FMU
        ``{"step_size": 0.0025, "tau_motor": 0.03, "drag_x": 0.1, "small_angle": True, "ground_contact": False}``.
    instance_name
        FMI instance name.

    States are returned in the model convention (module docstring); an FMU error while stepping, NaN commands
    (ConfigError) or ``dt <= 0`` (ConfigError) raise; FMU log messages at warning level or worse are kept in
    :attr:`log` and quoted in :class:`FMUError` messages.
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
        sign = NED_TO_ZUP_SIGN_BY_NAME if mapping.frame == "ned" else dict.fromkeys(STATE_NAMES, 1.0)
        self._in = [_resolve(v, n, variables, ("input",), "input", src, fmu)
                    for n, v in zip(INPUT_NAMES, mapping.inputs)]
        self._out = [_resolve(v, n, variables, ("output", "local"), "state", src, fmu, sign[n])
                     for n, v in zip(STATE_NAMES, mapping.states)]
        self._init = [_resolve(v, n, variables, ("parameter", "input"), "initial state", src, fmu, sign[n])
                      for n, v in zip(STATE_NAMES, mapping.initial_state)]
        self._par = {n: _resolve(v, n, variables, ("parameter",), "parameter", src, fmu)
                     for n, v in mapping.parameters.items()}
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

        # fast paths: identity conversions need no arithmetic per step
        self._in_identity = all(r.scale == 1.0 and r.offset == 0.0 and r.sign == 1.0 for r in self._in)
        self._out_identity = all(r.scale == 1.0 and r.offset == 0.0 and r.sign == 1.0 for r in self._out)
        self._in_conv = [(r.sign, r.offset, r.scale) for r in self._in]
        self._out_conv = [(r.sign * r.scale, r.sign * r.offset) for r in self._out]
        self._vr_in = (_VR * 4)(*[r.vr for r in self._in])
        self._vr_out = (_VR * 12)(*[r.vr for r in self._out])
        self._u_buf = (_Real * 4)()
        self._s_buf = (_Real * 12)()

        if self.fmu_path.is_file():
            import fmpy

            with zipfile.ZipFile(self.fmu_path) as zf:
                names = zf.namelist()
            lib = f"binaries/{fmpy.platform}/{md.coSimulation.modelIdentifier}{fmpy.sharedLibraryExtension}"
            if lib not in names:
                have = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2})
                raise FMUError(f"{self.fmu_path}: no binary for this platform ({lib}); binaries for: "
                               f"{', '.join(have) or 'none'} (an FMU with sources/ can be compiled with "
                               "fmpy.util.compile_platform_binary)")
            self._unzip = Path(extract(str(self.fmu_path), unzipdir=tempfile.mkdtemp(prefix="quadflow_fmu_")))
            self._cleanup = weakref.finalize(self, shutil.rmtree, str(self._unzip), True)
        else:
            self._unzip = self.fmu_path  # an extracted FMU folder is used in place
            self._cleanup = None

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

    # ------------------------------------------------------------------ protocol
    def reset(self, s0: Sequence[float], params: QuadParams | None = None, layout: RotorLayout | None = None) -> None:
        """(Re)initialise at time 0 in state ``s0`` (12, model convention) with ``params`` and ``layout``.

        ``params`` / ``layout`` None leave those FMU parameters at their start values (after ``start_values``;
        nothing is carried over from an earlier reset); given, every one of them must be mapped (else
        MappingError). Without mapped initial-state parameters the FMU's own initial state must equal ``s0``.
        The FMU is reset with ``fmi2Reset`` and initialised again; it is not re-extracted or re-instantiated.
        """
        self._check_open()
        try:
            s = [float(v) for v in s0]
        except (TypeError, ValueError):
            raise ConfigError(f"reset: s0 must be 12 numbers {list(STATE_NAMES)}, got {s0!r}") from None
        if len(s) != 12 or not all(math.isfinite(v) for v in s):
            raise ConfigError(f"reset: s0 must be 12 finite numbers {list(STATE_NAMES)}, got {s}")
        if params is not None and not isinstance(params, QuadParams):
            raise ConfigError(f"reset: params must be a QuadParams or None, got {type(params).__name__}")
        if layout is not None and not isinstance(layout, RotorLayout):
            raise ConfigError(f"reset: layout must be a RotorLayout or None, got {type(layout).__name__}")
        values: dict[str, float] = {}
        if params is not None:
            values.update(params.as_dict())
        if layout is not None:
            if layout.n_rotors != 4:
                raise ConfigError(f"reset: layout {layout.name!r} has {layout.n_rotors} rotors; the FMU has 4")
            for i, ((xh, yh), ys) in enumerate(zip(layout.xy, layout.yaw_sign), start=1):
                values.update({f"xhat{i}": xh, f"yhat{i}": yh, f"yaw_sign{i}": float(ys)})
        missing = [n for n in values if n not in self._par]
        if missing:
            raise MappingError(f"{self.mapping.source}: the mapping names no FMU parameter for {missing}; map them "
                               "or pass params=None / layout=None to keep the FMU's own values")
        sl = self._slave
        if self._ready or self._needs_reset:
            self._call("fmi2Reset", sl.reset)
        self._ready = False
        self._needs_reset = True
        self._call("fmi2SetupExperiment", sl.setupExperiment, None, 0.0)
        self._call("fmi2EnterInitializationMode", sl.enterInitializationMode)
        for name, value in self._start_values.items():
            self._set_by_name(name, value)
        if values:
            rs = [self._par[n] for n in values]
            self._call("setting parameters", sl.setReal, [r.vr for r in rs],
                       [r.to_fmu(values[n]) for r, n in zip(rs, values)])
        if self._init:
            self._call("setting the initial state", sl.setReal, [r.vr for r in self._init],
                       [r.to_fmu(v) for r, v in zip(self._init, s)])
        self._call("fmi2ExitInitializationMode", sl.exitInitializationMode)
        self._t = 0.0
        self._ready = True
        got = self.state
        if not self._init:
            bad = [(n, a, b) for n, a, b in zip(STATE_NAMES, s, got) if abs(a - b) > 1e-9 * max(1.0, abs(a))]
            if bad:
                raise MappingError(f"{self.mapping.source}: the mapping has no initial_state, so s0 cannot be set, and "
                                   f"{self.fmu_path.name} starts elsewhere: "
                                   + ", ".join(f"{n} = {b!r} (s0 {a!r})" for n, a, b in bad))

    def step(self, u: Sequence[float], dt: float) -> list[float]:
        """Hold commands ``u`` (4, normalised) for ``dt`` [s]; return the state after (list of 12, model convention)."""
        try:
            u1, u2, u3, u4 = u
        except (TypeError, ValueError):
            raise ConfigError(f"step: u must be 4 commands {list(INPUT_NAMES)}, got {u!r}") from None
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
            for i, (v, (sg, off, sc)) in enumerate(zip((u1, u2, u3, u4), self._in_conv)):
                buf[i] = (sg * float(v) - off) / sc
        c = self._c
        if self._set_real(c, self._vr_in, 4, buf) > 1 or self._do_step(c, self._t, dt, 1) > 1:
            self._ready = False
            raise FMUError(f"{self.fmu_path}: step at t = {self._t:.6g} s with u = {list(u)}, dt = {dt} failed"
                           f"{self._log_tail()}; call reset() to start again")
        self._t += dt
        sb = self._s_buf
        if self._get_real(c, self._vr_out, 12, sb) > 1:
            self._ready = False
            raise FMUError(f"{self.fmu_path}: fmi2GetReal of the states failed{self._log_tail()}")
        if self._out_identity:
            return sb[:]
        return [a * v + b for v, (a, b) in zip(sb, self._out_conv)]

    @property
    def state(self) -> list[float]:
        """The current state (12, model convention); requires :meth:`reset` first."""
        self._check_open()
        sb = self._s_buf
        if self._get_real(self._c, self._vr_out, 12, sb) > 1:
            raise FMUError(f"{self.fmu_path}: fmi2GetReal of the states failed{self._log_tail()}")
        return [a * v + b for v, (a, b) in zip(sb, self._out_conv)]

    @property
    def description(self) -> str:
        """One line for reports: the FMU, its mapping and the start values set at each reset."""
        md = self.model_description
        sv = ", ".join(f"{k}={v!r}" for k, v in self._start_values.items())
        return (f"FMU {md.modelName} (FMI {md.fmiVersion} co-simulation, {self.fmu_path.name}), mapping "
                f"{self.mapping.source}" + (f", start values {sv}" if sv else ""))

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
    "CFLAGS", "DEFAULT_BUILD_DIR", "FMU_SOURCE_DIR", "FRAMES", "LAYOUT_PARAM_NAMES", "MAPPABLE_PARAMS",
    "MODEL_IDENTIFIER", "FmuMapping", "FmuPlant", "VarMap", "build_fmu",
]
