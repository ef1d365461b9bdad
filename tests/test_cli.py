"""The command line and the mission pipeline, end to end (small budgets)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from quadflow.cli import main
from quadflow.flight import Flight
from quadflow.pipeline import identify_flight, load_source, write_mission
from quadflow.sources.cosim import fly


@pytest.fixture(scope="module")
def paper_flight() -> Flight:
    return fly("paper", seed=3)


def test_simulate_then_identify_lsq(tmp_path, capsys):
    out = tmp_path / "run one" / "paper.npz"
    assert main(["simulate", "--plant", "python", "--seed", "1", "-o", str(out)]) == 0
    f = Flight.load(out)
    assert f.n == 1500 and f.meta.mission == "paper" and f.meta.true_params is not None
    rep = tmp_path / "rep"
    assert main(["identify", str(out), "--methods", "lsq", "-o", str(rep), "--no-figures"]) == 0
    text = capsys.readouterr().out
    assert "b_over_m" in text and "unidentifiable" in text
    doc = json.loads((rep / "report.json").read_text())
    lsq = doc["parameters"]["lsq"]
    assert lsq["m"]["value"] is None and lsq["Jx"]["value"] is None  # told nothing: no absolute numbers
    assert abs(lsq["b_over_m"]["rel_error"]) < 0.002
    assert (rep / "report.txt").is_file() and (rep / "states_lsq.csv").is_file()
    assert Flight.load(rep / "flight.npz").n == 1500


def test_identify_with_anchors_gives_physical_parameters(paper_flight, tmp_path):
    rep = identify_flight(paper_flight, methods=["lsq"], known={"m": 0.65, "d": 0.165}, holdout=0.2)
    r = rep.results["lsq"]
    assert r.params["Jx"].value == pytest.approx(0.03, rel=0.02)
    assert r.params["m"].status == "known"
    assert rep.train.duration == pytest.approx(0.8 * paper_flight.duration, abs=0.011)
    fr = rep.free_run["lsq"]
    assert fr.t_split == pytest.approx(rep.train.duration, abs=0.011)
    # the identified model predicts the held-out 3 s within a few noise levels (1 s windows)
    assert fr.indices.loc["z", "MAE"] < 0.05 and fr.indices.loc["phi", "MAE"] < 0.02


def test_paper_convention_switch(paper_flight):
    a = identify_flight(paper_flight, methods=["lsq"], convention="integral")
    b = identify_flight(paper_flight, methods=["lsq"], convention="paper")
    ia, ib = a.free_run["lsq"].indices, b.free_run["lsq"].indices
    np.testing.assert_allclose(ib["IAE"] * paper_flight.dt, ia["IAE"], rtol=1e-9)
    np.testing.assert_allclose(ib["MAE"], ia["MAE"], rtol=1e-12)


def test_write_mission_is_atomic_and_replaces(paper_flight, tmp_path):
    rep = identify_flight(paper_flight, methods=["lsq"])
    d = write_mission(rep, tmp_path / "m", figures=True)
    figs = sorted(p.name for p in (d / "figures").iterdir())
    assert "fig3_x.png" in figs and "fig8_psi.png" in figs
    d2 = write_mission(rep, tmp_path / "m", figures=False)
    assert d2 == d and not (d / "figures").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]  # no staging folders left behind


def test_bad_inputs_give_clear_errors(tmp_path, capsys):
    assert main(["identify", str(tmp_path / "absent.npz"), "--methods", "lsq"]) == 1
    assert "absent.npz" in capsys.readouterr().err
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x00" * 100)
    assert main(["identify", str(junk), "--methods", "lsq"]) == 1
    assert "junk.bin" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # usage errors exit 2 before any work
        main(["identify", str(junk), "--methods", "magic"])
    assert e.value.code == 2 and "magic" in capsys.readouterr().err
    assert main(["simulate", "--plant", "python", "--mission", "loop-the-loop", "-o", str(tmp_path / "x.npz")]) == 1
    assert "loop-the-loop" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()
    assert main(["simulate", "--plant", "python", "--dt", "0", "-o", str(tmp_path / "y.npz")]) == 1
    assert not (tmp_path / "y.npz").exists()
    for bad, word in ((["--known", "mass=1"], "mass"), (["--holdout", "0.9"], "0.5"), (["--gamma", "2"], "[0.0, 1.0]")):
        with pytest.raises(SystemExit) as e:
            main(["identify", str(junk), *bad])
        assert e.value.code == 2 and word in capsys.readouterr().err
    assert main(["identify"]) == 2
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    assert main(["simulate", "--plant", "python", "--duration", "1", "-o", str(blocker / "x.npz")]) == 1
    assert "cannot write" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["frobnicate"])
    assert e.value.code == 2


def test_load_source_reads_flight_files_and_logs(paper_flight, tmp_path):
    p = paper_flight.save(tmp_path / "f.npz")
    assert load_source(p)[0].n == paper_flight.n
    with pytest.raises(Exception, match="folder"):
        load_source(tmp_path)


def test_demo_main_job_on_the_fmu(tmp_path, capsys):
    """The README's main job (PINN left out here for time: it has its own tests)."""
    out = tmp_path / "demo"
    assert main(["demo", "--methods", "lsq,ekf", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Flight(fmu paper" in text and "ekf: converged" in text
    doc = json.loads((out / "report.json").read_text())
    ekf = doc["parameters"]["ekf"]
    assert doc["meta"]["source_kind"] == "fmu"
    assert ekf["m"]["status"] == "known" and abs(ekf["Jx"]["rel_error"]) < 0.02  # paper default: m, d known
    names = {p.name for p in (out / "figures").iterdir()}
    assert {"fig3_x.png", "fig8_psi.png", "ekf_param_history.png"} <= names


def test_reader_options_on_the_command_line(paper_flight, tmp_path, capsys):
    """--layout / --rate reach the log reader; they are refused for a Flight file and for --mission."""
    from pathlib import Path

    from quadflow.errors import ConfigError

    p = paper_flight.save(tmp_path / "f.npz")
    with pytest.raises(ConfigError, match="layout"):
        load_source(p, layout="plus")
    assert main(["identify", "--mission", "paper", "--layout", "plus"]) == 2
    assert "--layout" in capsys.readouterr().err
    log = Path(__file__).resolve().parents[2] / "shared" / "logs" / "log171.bin"
    if not log.is_file():
        pytest.skip(f"{log} not present")
    (f,) = load_source(log, layout="ardupilot_quad_plus", rate=25.0)
    assert f.meta.layout.name == "ardupilot_quad_plus" and abs(f.meta.sample_rate - 25.0) < 1e-9
    with pytest.raises(SystemExit) as e:
        main(["identify", str(log), "--methods", ""])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "no method given" in err
    with pytest.raises(SystemExit):
        main(["identify", str(log), "--known", "m=abc"])
    err = capsys.readouterr().err
    assert "'abc'" in err and "--known: --known" not in err
