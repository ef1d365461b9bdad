"""Building FMUs: quadflow's own quadrotor FMU from the C sources shipped in the package (:func:`build_fmu`), and a
binary for a source-only FMU (:func:`compile_source_fmu`); opening and checking an FMU file (:func:`open_fmu`).

Both builds use fmpy's own compile helper, ``fmpy.build.build_platform_binary`` (CMake and the system C compiler),
in a child process so that CMake's output is captured for the error message instead of printed.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..._atomic import atomic_write
from ...errors import FMUError, OutputRefused

_HERE = Path(__file__).resolve().parent

FMU_SOURCE_DIR: Path = _HERE / "quadrotor"
"""The C sources (``src/``), FMI 2.0 headers (``include/``) and modelDescription.xml of quadflow's FMU (package
data: present in a wheel install as in a source checkout)."""

MAPPINGS_DIR: Path = _HERE / "mappings"
"""Mapping files (JSON) shipped with quadflow: its own FMU's, examples and third-party FMUs' (package data)."""

MODEL_IDENTIFIER = "quadflow_quadrotor"
"""modelIdentifier of quadflow's FMU (name of the shared library inside it)."""


def _default_build_dir() -> Path:
    root = _HERE.parents[2]  # the folder that holds the quadflow package
    if (root / "pyproject.toml").is_file() and (root / "quadflow" / "__init__.py").is_file():
        return root / "build" / "fmu"  # a source checkout (editable install)
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "quadflow" / "fmu"


DEFAULT_BUILD_DIR: Path = _default_build_dir()
"""Where :func:`build_fmu` caches the built FMU when no output directory is given: ``<checkout>/build/fmu`` in a
source checkout, else ``$XDG_CACHE_HOME/quadflow/fmu`` (``~/.cache/quadflow/fmu``)."""

CMAKE_OPTIONS: dict[str, str] = {
    "CMAKE_C_STANDARD:STRING": "99", "CMAKE_C_EXTENSIONS:BOOL": "OFF", "CMAKE_C_FLAGS:STRING": "-Wall -Werror",
    "CMAKE_C_FLAGS_RELEASE:STRING": "-O2", "CMAKE_C_STANDARD_LIBRARIES:STRING": "-lm",
}
"""CMake settings of :func:`build_fmu` (given to ``build_platform_binary``): ``-std=c99 -Wall -Werror -O2``, ``-lm``;
CMake adds ``-shared -fPIC``."""

BUILD_TIMEOUT_S = 600
"""Longest a build may take [s]."""


def _fmpy_build(unzipdir: Path, cmake_options: Mapping[str, str] | None, env: Mapping[str, str] | None = None,
                ) -> subprocess.CompletedProcess[str]:
    """Run ``fmpy.build.build_platform_binary(unzipdir)`` in a child process (output captured)."""
    code = ("import json, sys; from fmpy.build import build_platform_binary; "
            "build_platform_binary(sys.argv[1], build_dir=sys.argv[2], cmake_options=json.loads(sys.argv[3]) or None)")
    with tempfile.TemporaryDirectory(prefix="quadflow_fmu_cmake_") as bdir:
        return subprocess.run([sys.executable, "-c", code, str(unzipdir.resolve()), bdir,
                               json.dumps(dict(cmake_options or {}))], capture_output=True, text=True,
                              timeout=BUILD_TIMEOUT_S, env=None if env is None else dict(env))


# ====================================================================== build
def _source_files(src_dir: Path) -> tuple[Path, list[Path], list[Path]]:
    md = src_dir / "modelDescription.xml"
    c_files = sorted((src_dir / "src").glob("*.c"))
    headers = sorted((src_dir / "include").glob("*.h")) + sorted((src_dir / "src").glob("*.h"))
    if not md.is_file() or not c_files:
        raise FMUError(f"FMU sources not found in {src_dir} (need modelDescription.xml and src/*.c); "
                       "the package data of quadflow is incomplete (reinstall quadflow)")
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
        Folder for the ``.fmu``; default :data:`DEFAULT_BUILD_DIR`. An existing FMU there is reused when it was
        built from the same sources and build settings (a hash stored in the FMU's ``documentation/build.json``),
        otherwise rebuilt.
    force
        Rebuild even when the cached FMU is up to date.

    The sources come from the package (:data:`FMU_SOURCE_DIR`), so a wheel install builds it as a source checkout
    does. The shared library is compiled by fmpy's own helper, ``fmpy.build.build_platform_binary`` (CMake, with
    :data:`CMAKE_OPTIONS`: ``-std=c99 -Wall -Werror -O2``, ``-lm``; compiler $CC, else gcc, else cc). The FMU
    holds ``modelDescription.xml``, ``binaries/<platform>/quadflow_quadrotor.so`` and ``sources/`` (the C file and
    headers, listed in ``SourceFiles``). It is written atomically and checked with ``fmpy.validate_fmu``. Raises
    :class:`FMUError` with the compiler output when compilation fails, or when CMake or a C compiler is missing.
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
    h.update(json.dumps([Path(cc).name, CMAKE_OPTIONS, fmpy.platform, fmpy.__version__], sort_keys=True).encode())
    digest = h.hexdigest()
    if target.is_file() and not force and _built_hash(target) == digest:
        return target
    if os.path.lexists(target) and (not target.is_file() or (_built_hash(target) is None and not force)):
        raise OutputRefused(target, f"{target}: exists and is not an FMU quadflow built; quadflow does not overwrite "
                            "it: choose another output folder (-o DIR), or use {override} to replace it"
                            + ("" if target.is_file() else " (a folder is never replaced)"))
    if shutil.which("cmake") is None:
        raise FMUError("building the FMU with fmpy.build.build_platform_binary needs CMake on PATH "
                       "(pip install cmake)")

    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="quadflow_fmu_build_") as tmp:
        unz = Path(tmp) / "fmu"
        (unz / "sources").mkdir(parents=True)
        shutil.copyfile(md, unz / "modelDescription.xml")
        for p in [*c_files, *headers]:
            shutil.copyfile(p, unz / "sources" / p.name)
        try:
            res = _fmpy_build(unz, CMAKE_OPTIONS, env={**os.environ, "CC": cc})
        except OSError as e:
            raise FMUError(f"cannot run fmpy's build helper: {e}") from None
        except subprocess.TimeoutExpired:
            raise FMUError(f"building the FMU did not finish within {BUILD_TIMEOUT_S} s") from None
        so = unz / "binaries" / fmpy.platform / lib_name
        log = (res.stdout + res.stderr).strip()
        if res.returncode != 0 or not so.is_file():
            tail = "\n".join(log.splitlines()[-40:])
            raise FMUError(f"compiling the FMU failed (exit {res.returncode}; fmpy.build.build_platform_binary "
                           f"with {cc}):\n{tail}".rstrip())
        command = ["fmpy.build.build_platform_binary", f"CC={Path(cc).name}",
                   *(f"-D{k}={v}" for k, v in CMAKE_OPTIONS.items())]
        info = {"source_sha256": digest, "command": command,
                "builder": f"fmpy.build.build_platform_binary (fmpy {fmpy.__version__})",
                "compiler": Path(cc).name, "cmake_options": CMAKE_OPTIONS, "platform": fmpy.platform,
                "build_output": log[-4000:]}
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


def open_fmu(path: Path) -> Any:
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



def compile_source_fmu(unzipdir: Path, md: Any, fmu: Path, lib: str) -> None:
    """Compile the FMU's ``sources/`` into ``binaries/<platform>/`` of the extracted copy ``unzipdir`` with fmpy's
    own helper, ``fmpy.build.build_platform_binary`` (CMake and the system C compiler). When the model description
    lists no SourceFiles, every ``sources/*.c`` is compiled (the extracted copy's XML is told so; the FMU file
    itself is never changed). FMUError with the build output when it fails."""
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
    try:
        res = _fmpy_build(unzipdir, None)
    except subprocess.TimeoutExpired:
        raise FMUError(f"{fmu}: building its binary from sources/ took over {BUILD_TIMEOUT_S} s") from None
    if res.returncode != 0 or not (unzipdir / lib).is_file():
        tail = (res.stdout + res.stderr).strip().splitlines()[-15:]
        raise FMUError(f"{fmu}: no binary for this platform ({lib}); building one from its sources/ with "
                       f"fmpy.build.build_platform_binary failed (exit {res.returncode}):\n" + "\n".join(tail))
