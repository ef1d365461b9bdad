"""The tutorial notebooks in tutorials/: stored without outputs, each runs top to bottom (nbclient, kernel python3,
cwd tutorials/), the same seed gives the same results, and a bad path in a notebook's parameters fails with the
message the command line gives for it.

Needs the ``tutorials`` extra (nbclient, nbformat, ipykernel), which the ``test`` extra includes.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
from nbclient.exceptions import CellExecutionError  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TUTORIALS = REPO / "tutorials"
SAMPLE_LOGS = REPO / "logs"
NOTEBOOKS = ("01_fmu_cosimulation", "02_flight_logs", "03_pinn_vs_ekf", "04_identifiability", "05_batch")
CELL_TIMEOUT_S = 600  # per cell; a whole notebook takes ~0.5-2.5 min on 2 cores


def _all_notebooks() -> list[Path]:
    return sorted(TUTORIALS.glob("*.ipynb"))


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """The kernel runs this interpreter (the kernel spec says `python`), writes its scratch files under pytest's
    temporary folder, and keeps the debugger quiet."""
    tmp = tmp_path_factory.mktemp("tutorials")
    saved = {k: os.environ.get(k) for k in ("PATH", "TMPDIR", "PYDEVD_DISABLE_FILE_VALIDATION", "MPLBACKEND")}
    os.environ["PATH"] = str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", "")
    os.environ["TMPDIR"] = str(tmp)
    os.environ["PYDEVD_DISABLE_FILE_VALIDATION"] = "1"
    os.environ.pop("MPLBACKEND", None)  # ipykernel's inline backend
    yield tmp
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def execute(name: str, params: dict[str, Any] | None = None, *, stop_before: str | None = None) -> tuple[Any, float]:
    """Run notebook ``name`` top to bottom with cwd tutorials/; ``params`` are assigned in a cell right after the
    notebook's parameters cell (as papermill injects them); ``stop_before``: run only the cells before the first
    markdown cell with a line that starts with this text. Returns the executed notebook and its wall time."""
    nb = nbformat.read(TUTORIALS / f"{name}.ipynb", as_version=4)
    if stop_before is not None:
        end = next(i for i, c in enumerate(nb.cells) if c.cell_type == "markdown"
                   and any(line.startswith(stop_before) for line in c.source.splitlines()))
        nb.cells = nb.cells[:end]
    if params:
        i = next(i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", []))
        src = "\n".join(f"{k} = {v!r}" for k, v in params.items())
        nb.cells.insert(i + 1, nbformat.v4.new_code_cell(src, metadata={"tags": ["injected-parameters"]}))
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT_S, startup_timeout=180, kernel_name="python3",
                                     resources={"metadata": {"path": str(TUTORIALS)}})
    t0 = time.perf_counter()
    client.execute()
    return nb, time.perf_counter() - t0


def summary_of(nb: Any) -> dict[str, Any]:
    """The JSON the notebook's last cell (tag "summary") prints."""
    (cell,) = [c for c in nb.cells if "summary" in c.metadata.get("tags", [])]
    text = "".join(o.get("text", "") for o in cell.outputs if o.output_type == "stream")
    return json.loads(text)


def images_in(nb: Any) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)


def cli_error(argv: list[str]) -> str:
    """What ``quadflow ARGV`` prints as its error, without the ``quadflow CMD: error: `` prefix."""
    from quadflow.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(argv)
    assert rc in (1, 2), err.getvalue()  # 1: an input failed; `quadflow batch` answers a missing folder with 2
    text = err.getvalue().strip()
    prefix = f"quadflow {argv[0]}: error: "
    assert text.startswith(prefix), text
    return text[len(prefix):]


# ------------------------------------------------------------------------------------------------ stored form
def test_the_tutorials_are_there_and_listed() -> None:
    names = [p.stem for p in _all_notebooks()]
    assert all(n in names for n in NOTEBOOKS), names
    index = (TUTORIALS / "README.md").read_text(encoding="utf-8")
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    for n in names:
        assert f"{n}.ipynb" in index, f"tutorials/README.md does not list {n}.ipynb"
    assert "tutorials/" in readme and 'pip install -e ".[tutorials]"' in readme


@pytest.mark.parametrize("path", _all_notebooks(), ids=lambda p: p.stem)
def test_stored_without_outputs(path: Path) -> None:
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert nb.metadata.kernelspec.name == "python3"
    code = [c for c in nb.cells if c.cell_type == "code"]
    for c in code:
        assert c.outputs == [], f"{path.name}: a cell holds outputs: {c.source[:60]!r}"
        assert c.execution_count is None, f"{path.name}: a cell holds an execution count: {c.source[:60]!r}"
    tagged = [i for i, c in enumerate(code) if "parameters" in c.metadata.get("tags", [])]
    assert tagged == [0], f"{path.name}: the first code cell, and only it, must be tagged 'parameters'"
    assert sum("summary" in c.metadata.get("tags", []) for c in code) == 1


# ------------------------------------------------------------------------------------------------ execution
@pytest.fixture(scope="module")
def executed(kernel_env: Any) -> dict[str, tuple[Any, float]]:
    return {}


def run_once(executed: dict[str, tuple[Any, float]], name: str) -> Any:
    if name not in executed:
        executed[name] = execute(name)
        print(f"{name}: {executed[name][1]:.0f} s")
    return executed[name][0]


def test_01_fmu_cosimulation_runs(executed: dict[str, tuple[Any, float]]) -> None:
    nb = run_once(executed, "01_fmu_cosimulation")
    s = summary_of(nb)
    assert s["samples"] == 1500 and s["fmu_vs_python_below_1e-9"] and s["vendor_vs_own_below_1e-9"]
    assert images_in(nb) >= 2


def test_02_flight_logs_runs(executed: dict[str, tuple[Any, float]]) -> None:
    nb = run_once(executed, "02_flight_logs")
    s = summary_of(nb)
    assert len(s) == 2 and all(v["segments"] and v["samples"] > 100 for v in s.values()), s
    assert images_in(nb) >= 5


def test_02_flight_logs_runs_on_the_sample_logs(kernel_env: Any) -> None:
    """What a clone without ../shared runs: quadflow's own sample logs in logs/."""
    nb, _ = execute("02_flight_logs", {"ARDUPILOT_LOG": str(SAMPLE_LOGS / "sample_ardupilot.bin"),
                                       "PX4_LOG": str(SAMPLE_LOGS / "sample_px4.ulg")})
    s = summary_of(nb)
    assert set(s) == {"sample_ardupilot.bin", "sample_px4.ulg"}
    # the samples fly Table 1's vehicle: mean thrust fraction in hover-dominated flight near m g / (4 b) = 0.455
    assert all(0.4 < v["mean_u2"] < 0.52 for v in s.values()), s


def test_03_pinn_vs_ekf_runs(executed: dict[str, tuple[Any, float]]) -> None:
    nb = run_once(executed, "03_pinn_vs_ekf")
    s = summary_of(nb)
    assert s["samples"] == 1500 and set(s["status"]) == {"ekf", "lsq", "pinn"}
    assert all(v == "refused" for v in s["one_percent_status"].values()), s  # 15 samples: every method says no
    assert images_in(nb) >= 5


def _texts(cells: list[Any]) -> list[str]:
    """The text a reader sees in each code cell (streams and plain-text results; no images)."""
    out = []
    for c in cells:
        if c.cell_type == "code":
            out.append("".join(o.get("text", "") + o.get("data", {}).get("text/plain", "") for o in c.outputs))
    return out


def test_04_identifiability_runs_and_is_deterministic(executed: dict[str, tuple[Any, float]]) -> None:
    nb = run_once(executed, "04_identifiability")
    s = summary_of(nb)
    sym = s["symmetric_vehicles_max_state_difference_below_1e-9"]
    assert sym == {"B: (m, b, J, k) x 1.7": True, "C: (d, J, k) x 0.6": True, "D: m x 1.1 only": False}
    assert s["determined_with_m_d"]
    # no estimator beats the Cramer-Rao bound: least squares' sigma lies above the whole-record bound
    assert all(s["lsq_sigma_pct"][g] > s["crb_whole_record_pct"][g] for g in s["crb_whole_record_pct"]), s
    # the same seed gives the same notebook: run its simulated sections again (in a new kernel) and compare
    # every text output, tables included
    part, _ = execute("04_identifiability", stop_before="## 5.")
    again, first = _texts(part.cells), _texts(nb.cells[:len(part.cells)])
    assert len(again) >= 8 and again == first


def test_05_batch_runs(executed: dict[str, tuple[Any, float]]) -> None:
    nb = run_once(executed, "05_batch")
    s = summary_of(nb)
    assert s["logs"] >= 3 and s["missions"] >= s["logs"] - s["not_ok"]
    assert s["resumed_on_second_run"] >= s["missions"]  # nothing redone on the second run
    assert s["dask_equals_pool"]


# ------------------------------------------------------------------------------------------------ bad paths
@pytest.mark.parametrize("name, param, argv", [
    ("02_flight_logs", "ARDUPILOT_LOG", ["info", "{bad}"]),
    ("01_fmu_cosimulation", "FMU_PATH", ["simulate", "--fmu", "{bad}", "-o", "{tmp}/flight.npz"]),
    ("03_pinn_vs_ekf", "FLIGHT", ["identify", "{bad}", "-o", "{tmp}/report"]),
    ("04_identifiability", "REAL_LOG", ["info", "{bad}"]),
    ("05_batch", "FOLDER", ["batch", "{bad}", "-o", "{tmp}/batch"]),
], ids=["02-log", "01-fmu", "03-flight", "04-log", "05-folder"])
def test_a_bad_path_gives_the_cli_error(kernel_env: Any, tmp_path: Path, name: str, param: str,
                                        argv: list[str]) -> None:
    bad = tmp_path / "no_such_file.bin"
    expected = cli_error([a.format(bad=bad, tmp=tmp_path) for a in argv])
    assert str(bad) in expected
    with pytest.raises(CellExecutionError) as info:
        execute(name, {param: str(bad)})
    # the notebook raises quadflow's own error, with the CLI's text (`quadflow batch` words a missing folder as
    # "no such folder or file", the library as "no such folder": the same message, the CLI's a little longer)
    got = info.value.evalue
    assert got == expected or (name == "05_batch" and expected.startswith(got + " ")), (info.value.ename, got)
    assert info.value.ename in ("LogReadError", "FMUError", "ConfigError")
