"""A wheel that works: build quadflow's wheel, install it (non-editable) into a fresh virtual environment, and from a
folder outside the checkout build the FMU from the package data and run ``quadflow demo``.

The venv uses ``--system-site-packages`` and ``pip install --no-deps`` so that torch, fmpy, ... are not installed
again (and nothing is downloaded); the check is that the installed ``quadflow`` (not the editable checkout) is the
one imported and that it finds the FMU's C sources and mappings inside itself. About 1-2 min.
"""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _run(cmd: list[str], cwd: Path, env: dict[str, str], timeout: float) -> subprocess.CompletedProcess[str]:
    res = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, (f"{' '.join(cmd)} failed (exit {res.returncode}):\n{res.stdout[-3000:]}\n"
                                 f"{res.stderr[-3000:]}")
    return res


@pytest.fixture(scope="module")
def venv(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(the venv's bin folder, a work folder outside the checkout) with quadflow's wheel installed."""
    root = tmp_path_factory.mktemp("wheel")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    wheels = root / "dist"
    # --no-build-isolation: build with the setuptools already installed (no download)
    _run([sys.executable, "-m", "pip", "wheel", str(REPO), "--no-deps", "--no-build-isolation", "-q", "-w",
          str(wheels)], root, env, 300)
    (whl,) = wheels.glob("quadflow-*.whl")
    with zipfile.ZipFile(whl) as zf:
        names = set(zf.namelist())
    assert {"quadflow/sources/fmu/quadrotor/modelDescription.xml", "quadflow/sources/fmu/quadrotor/src/quadrotor.c",
            "quadflow/sources/fmu/quadrotor/include/fmi2Functions.h",
            "quadflow/sources/fmu/mappings/quadflow_quadrotor.json"} <= names, sorted(names)
    _run([sys.executable, "-m", "venv", "--system-site-packages", str(root / "venv")], root, env, 300)
    bindir = root / "venv" / "bin"
    _run([str(bindir / "python"), "-m", "pip", "install", "-q", "--no-deps", str(whl)], root, env, 300)
    work = root / "elsewhere"
    work.mkdir()
    return bindir, work


def _env(work: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["XDG_CACHE_HOME"] = str(work / "cache")  # the default FMU cache of an installed (non-checkout) quadflow
    env["MPLBACKEND"] = "Agg"
    return env


def test_installed_wheel_builds_the_fmu_from_package_data(venv: tuple[Path, Path]) -> None:
    bindir, work = venv
    code = ("import quadflow, quadflow.sources.fmu as f; p = f.build_fmu(); "
            "print(quadflow.__file__); print(f.FMU_SOURCE_DIR); print(p)")
    out = _run([str(bindir / "python"), "-c", code], work, _env(work), 300).stdout.split("\n")
    qf, src, fmu = (Path(x) for x in out[:3])
    venv_root = bindir.parent.resolve()
    assert venv_root in qf.resolve().parents, f"imported {qf}, not the installed wheel"
    assert venv_root in src.resolve().parents and REPO not in src.resolve().parents
    assert fmu == work / "cache" / "quadflow" / "fmu" / "quadflow_quadrotor.fmu" and fmu.is_file()
    with zipfile.ZipFile(fmu) as zf:
        assert any(n.startswith("binaries/") and n.endswith(".so") for n in zf.namelist())


def test_installed_wheel_runs_quadflow_demo(venv: tuple[Path, Path]) -> None:
    bindir, work = venv
    res = _run([str(bindir / "quadflow"), "demo", "--methods", "lsq", "--no-figures", "-o", str(work / "demo")],
               work, _env(work), 600)
    assert "report written to" in res.stdout
    assert any((work / "demo").iterdir())
