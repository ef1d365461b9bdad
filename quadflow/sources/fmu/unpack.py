"""Preparing an FMU for loading (one job): a ``.fmu`` archive is extracted into a temporary folder, removed when its
owner is garbage-collected or closed, and compiled from its ``sources/`` when it has no binary for this platform."""

from __future__ import annotations

import shutil
import tempfile
import weakref
import zipfile
from pathlib import Path
from typing import Any

from ...errors import FMUError
from .build import compile_source_fmu


def unpack_fmu(fmu_path: Path, md: Any, owner: object) -> tuple[Path, Any, bool]:
    """``(folder, cleanup, compiled_from_sources)`` for the FMU at ``fmu_path`` (model description ``md``).

    An archive is extracted into a fresh temporary folder; ``cleanup`` (a :class:`weakref.finalize` tied to
    ``owner``) removes it. Without a binary for this platform the binary is compiled from the archive's sources
    (:func:`~quadflow.sources.fmu.build.compile_source_fmu`); an :class:`FMUError` then names the platforms whose
    binaries the archive does hold. An extracted FMU folder is used in place (``cleanup`` None).
    """
    if not fmu_path.is_file():
        return fmu_path, None, False
    import fmpy
    from fmpy import extract

    with zipfile.ZipFile(fmu_path) as zf:
        names = zf.namelist()
    lib = f"binaries/{fmpy.platform}/{md.coSimulation.modelIdentifier}{fmpy.sharedLibraryExtension}"
    folder = Path(extract(str(fmu_path), unzipdir=tempfile.mkdtemp(prefix="quadflow_fmu_")))
    cleanup = weakref.finalize(owner, shutil.rmtree, str(folder), True)
    compiled = lib not in names
    if compiled:
        have = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2})
        try:
            compile_source_fmu(folder, md, fmu_path, lib)
        except FMUError as e:
            cleanup()
            raise FMUError(f"{e} (binaries inside: {', '.join(have) or 'none'})") from None
    return folder, cleanup, compiled
