"""What a least-squares run costs beyond reading the log and the fit: no unused heavy imports, no figure drawn
twice, the program's collector settings.

The import checks run in fresh processes (``sys.modules`` of a new interpreter): an import cached by an earlier
test in this process would hide one.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

HEAVY_UNUSED_BY_LSQ = ("torch", "dask", "distributed", "fmpy", "pyulog")


def _python(code: str, *args: str, cwd: str | None = None) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, cwd=cwd,
                          timeout=600)


def test_import_quadflow_loads_no_method_or_plotting_library():
    p = _python("import sys, json, quadflow; print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    assert p.returncode == 0, p.stderr
    loaded = set(json.loads(p.stdout.strip().splitlines()[-1]))
    assert not loaded & {*HEAVY_UNUSED_BY_LSQ, "matplotlib", "numba", "scipy"}, sorted(loaded)


@pytest.fixture(scope="module")
def small_tlog(tmp_path_factory):
    from quadflow.sources.cosim import fly
    from quadflow.writers import write_tlog

    folder = tmp_path_factory.mktemp("lean")
    sim = fly("paper", seed=2, duration=6.0)
    return write_tlog(sim, folder / "paper.tlog", values="measured", remap_motors=True)


def test_identify_lsq_as_a_program_imports_no_torch_dask_or_other_readers(small_tlog, tmp_path):
    """``python -m quadflow identify LOG --methods lsq`` (the program path: main() reading sys.argv, figures
    drawn): torch (the PINN), dask (batch), fmpy (co-simulation) and the other formats' readers stay unimported,
    and the run leaves the collector as the program sets it."""
    out = tmp_path / "rep"
    code = ("import sys, json, gc, runpy\n"
            "sys.argv = ['quadflow', *sys.argv[1:]]\n"
            "try:\n"
            "    runpy.run_module('quadflow', run_name='__main__')\n"
            "except SystemExit as e:\n"
            "    rc = e.code\n"
            "print(json.dumps({'rc': rc, 'mods': sorted({m.split('.')[0] for m in sys.modules}),\n"
            "                  'thresholds': gc.get_threshold(), 'frozen': gc.get_freeze_count()}))\n")
    p = _python(code, "identify", str(small_tlog), "--methods", "lsq", "-o", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    doc = json.loads(p.stdout.strip().splitlines()[-1])
    assert doc["rc"] == 0, p.stdout[-3000:]
    loaded = set(doc["mods"])
    assert "matplotlib" in loaded and "pymavlink" in loaded  # the run did draw its figures and read the tlog
    assert not loaded & set(HEAVY_UNUSED_BY_LSQ), sorted(loaded & set(HEAVY_UNUSED_BY_LSQ))
    from quadflow.cli import RUN_GC_THRESHOLDS

    assert tuple(doc["thresholds"]) == RUN_GC_THRESHOLDS and doc["frozen"] > 0
    assert (out / "figures" / "fig3_x.png").is_file() and (out / "report.json").is_file()


def test_main_with_argv_leaves_the_collector_alone(tmp_path):
    """A library caller (tests, notebooks) passing argv keeps its own collector settings."""
    import gc

    from quadflow.cli import main

    before, frozen = gc.get_threshold(), gc.get_freeze_count()
    with pytest.raises(SystemExit):
        main(["identify", "--help"])
    assert gc.get_threshold() == before and gc.get_freeze_count() == frozen


def test_mission_figure_is_drawn_once_and_saves_the_same_png(tmp_path, monkeypatch):
    """The figures are saved with one draw each (tight_layout leaves no layout engine that makes savefig draw
    everything twice), and the PNG is the one tight_layout + savefig gives with the engine left in place."""
    from matplotlib.figure import Figure

    from quadflow import viz
    from quadflow.pipeline import identify_flight
    from quadflow.sources.cosim import fly

    flight = fly("paper", seed=1, duration=5.0)
    rep = identify_flight(flight, methods=["lsq"], holdout=0.2)
    draws = []
    real_draw = Figure.draw

    def counting_draw(self, renderer):
        draws.append(id(self))
        return real_draw(self, renderer)

    monkeypatch.setattr(Figure, "draw", counting_draw)
    paths = viz.mission_figures(rep.train, rep.results, tmp_path / "new")
    assert len(paths) == 6 and len(draws) == len(paths) == len(set(draws))
    monkeypatch.setattr(Figure, "draw", real_draw)

    # the same figure the old way: tight_layout and savefig, the placeholder engine left on the figure
    import io

    import matplotlib.image as mimg

    fig, axes = viz._figure((7, 5), 2, sharex=True)
    viz.plot_output(rep.train, rep.results, "x", axes)
    fig.suptitle("Figure 3: x and its error")
    fig.tight_layout()
    assert fig.get_layout_engine() is not None  # the engine whose extra draw _tight avoids
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    new = (tmp_path / "new" / "fig3_x.png").read_bytes()
    assert buf.getvalue() == new or np.array_equal(mimg.imread(io.BytesIO(buf.getvalue())),
                                                   mimg.imread(io.BytesIO(new)))
