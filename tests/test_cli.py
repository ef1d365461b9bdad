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
    with pytest.raises(SystemExit) as e:  # a step of 0 is a usage error, refused before flying
        main(["simulate", "--plant", "python", "--dt", "0", "-o", str(tmp_path / "y.npz")])
    assert e.value.code == 2 and "--dt" in capsys.readouterr().err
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


# ---------------------------------------------------------------------------------------------- a new user's mistakes
SAMPLES = __import__("pathlib").Path(__file__).resolve().parents[1] / "logs"


def _run(argv):
    """Exit code of ``quadflow ARGV`` (argparse's SystemExit included)."""
    try:
        return main(argv)
    except SystemExit as e:
        return e.code


def _mistakes(tmp):
    """(name, argv, expected exit code, words the one error line must hold)."""
    good = str(SAMPLES / "sample_px4.ulg")
    (tmp / "notes.txt").write_text("flight notes\n")
    (tmp / "adir").mkdir()
    (tmp / "existing.txt").write_text("precious")
    (tmp / "empty.tlog").write_bytes(b"")
    (tmp / "text.ulg").write_text("this is not a ULog\n" * 20)
    lsq = ["--methods", "lsq", "--no-figures", "-o", str(tmp / "never")]  # a mistake missed would write there
    return [
        ("wrong file type", ["identify", str(tmp / "notes.txt"), *lsq], 1, ["notes.txt", "unknown log format"]),
        ("missing file", ["identify", str(tmp / "absent.tlog"), *lsq], 1, ["absent.tlog", "no such file"]),
        ("a folder", ["identify", str(tmp / "adir"), *lsq], 1, ["adir", "is a folder", "quadflow batch"]),
        ("--known typo", ["identify", good, "--known", "m=1,jx=0.1", *lsq], 2, ["--known", "'jx'", "Jx"]),
        ("--holdout 1.5", ["identify", good, "--holdout", "1.5", *lsq], 2, ["--holdout", "1.5", "0.5"]),
        ("--methods with a space", ["identify", good, "--methods", "lsq,", "ekf", "-o", str(tmp / "never")], 2,
         ["ekf", "--methods", "comma-separated"]),
        ("-o an existing file", ["identify", good, "--methods", "lsq", "-o", str(tmp / "existing.txt")], 1,
         ["existing.txt", "is a file"]),
        ("zero-byte tlog", ["identify", str(tmp / "empty.tlog"), *lsq], 1, ["empty.tlog", "empty"]),
        ("ulg that is text", ["identify", str(tmp / "text.ulg"), *lsq], 1, ["text.ulg", "unknown log format"]),
        ("--rate 0", ["identify", good, "--rate", "0", *lsq], 2, ["--rate", "> 0", "Hz"]),
        ("batch --rate 0", ["batch", good, "-o", str(tmp / "b"), "--rate", "0", *lsq], 2, ["--rate"]),
        ("ingest --rate -1", ["ingest", good, "-o", str(tmp / "i"), "--rate", "-1"], 2, ["--rate"]),
        ("an unknown option", ["identify", good, "--frobnicate", *lsq], 2, ["--frobnicate", "--help"]),
        ("two sources", ["identify", good, good, *lsq], 2, ["unrecognized", "sample_px4.ulg"]),
        ("--config unknown key", ["identify", good, *lsq, "--config", "ekf.q_scale=3"], 2,
         ["--config", "ekf.q_scale=3", "EKFConfig", "has no setting 'q_scale'", "q_vel", "r_floor_att"]),
        ("--config bad value", ["identify", good, *lsq, "--config", "ekf.q_vel=-1"], 2,
         ["--config", "EKFConfig.q_vel", ">= 0", "-1"]),
        ("--config bad syntax", ["identify", good, *lsq, "--config", "q_vel=1"], 2, ["--config", "METHOD.NAME=VALUE"]),
        ("--config unknown method", ["identify", good, *lsq, "--config", "magic.x=1"], 2, ["--config", "'magic'"]),
        ("--config for a method not run", ["identify", good, *lsq, "--config", "ekf.q_vel=0.01"], 2,
         ["--config ekf.q_vel", "not among --methods"]),
    ]


@pytest.mark.parametrize("case", range(19))
def test_a_new_users_mistakes_give_one_clear_line(case, tmp_path, capsys):
    """Each mistake: one line on stderr naming the argument or file and what is wrong, exit 2 (usage) or 1 (input),
    no traceback, nothing written."""
    cases = _mistakes(tmp_path)
    assert len(cases) == 19
    name, argv, code, words = cases[case]
    before = sorted(p.name for p in tmp_path.iterdir())
    assert _run(argv) == code, name
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, (name, err)
    assert lines[0].startswith("quadflow "), lines[0]
    for w in words:
        assert w in lines[0], (name, w, lines[0])
    assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no report, no output folder
    assert (tmp_path / "existing.txt").read_text() == "precious"


def test_every_command_and_option_has_help(capsys):
    """``quadflow --help`` and each subcommand's: exit 0, and every argument says what it is."""
    import argparse

    from quadflow.cli import build_parser

    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "identify" in capsys.readouterr().out
    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert set(sub.choices) >= {"demo", "simulate", "identify", "info", "ingest", "build-fmu", "batch"}
    for name, p in sub.choices.items():
        with pytest.raises(SystemExit) as e:
            main([name, "--help"])
        assert e.value.code == 0
        assert capsys.readouterr().out.startswith(f"usage: quadflow {name}")
        missing = [a.dest for a in p._actions if not a.help]
        assert not missing, (name, missing)


def test_an_internal_error_in_one_method_is_one_line_and_the_others_run(paper_flight, monkeypatch):
    """A bug in a method (an exception that is not quadflow's) is that method's failure, named with where it was
    raised; the other methods still run and are reported."""
    import quadflow.pipeline as pl

    real = pl.fit_method

    def fit(flight, method, **kw):
        if method == "ekf":
            return 1 / 0
        return real(flight, method, **kw)

    monkeypatch.setattr(pl, "fit_method", fit)
    rep = identify_flight(paper_flight, methods=["ekf", "lsq"])
    assert "lsq" in rep.results and "ekf" not in rep.results
    msg = rep.failures["ekf"]
    assert msg.startswith("internal error ZeroDivisionError") and "test_cli.py" not in msg.split(" at ")[0]
    assert "\n" not in msg


# ---------------------------------------------------------------------------------------------- --config
def test_config_switch_sets_fields_and_is_recorded(paper_flight, tmp_path, capsys):
    """--config METHOD.NAME=VALUE reaches the method's config (checked by its validators), is recorded in
    report.json (meta.method_settings and the result's own config) and in the report's notes."""
    src = paper_flight.save(tmp_path / "f.npz")
    out = tmp_path / "rep"
    assert main(["identify", str(src), "--methods", "lsq", "--no-figures", "-o", str(out),
                 "--config", "lsq.h_max_s=1.5", "--config", "lsq.drag=false", "--config", "lsq.min_rows=60"]) == 0
    doc = json.loads((out / "report.json").read_text())
    assert doc["meta"]["method_settings"] == {"lsq": {"h_max_s": 1.5, "drag": False, "min_rows": 60}}
    cfg = doc["results"]["lsq"]["config"]
    assert cfg["h_max_s"] == 1.5 and cfg["drag"] is False and cfg["min_rows"] == 60
    assert "lsq settings changed from the defaults" in (out / "report.txt").read_text()
    # without --config nothing is recorded as changed
    out2 = tmp_path / "rep2"
    assert main(["identify", str(src), "--methods", "lsq", "--no-figures", "-o", str(out2)]) == 0
    assert json.loads((out2 / "report.json").read_text())["meta"]["method_settings"] == {}


def test_config_values_parse_as_json_or_words():
    from quadflow.cli import _config_item

    assert _config_item("ekf.q_vel=1e-2") == ("ekf", "q_vel", 0.01)
    assert _config_item("ekf.smoother=false") == ("ekf", "smoother", False)
    assert _config_item("ekf.backend=numpy") == ("ekf", "backend", "numpy")
    assert _config_item("ekf.q_bounds=[-1,2]") == ("ekf", "q_bounds", [-1, 2])
    assert _config_item("ekf.meas_noise={\"phi\": 0.01}") == ("ekf", "meas_noise", {"phi": 0.01})
    assert _config_item("lsq.smooth_window_s=None") == ("lsq", "smooth_window_s", None)


def test_config_switch_in_batch_is_part_of_the_settings_hash(tmp_path, capsys):
    """batch --config: the settings fingerprint changes (the missions are redone), the same --config resumes."""
    import shutil

    src = tmp_path / "logs"
    src.mkdir()
    shutil.copy(SAMPLES / "sample_px4.ulg", src / "one.ulg")
    out = tmp_path / "out"
    base = ["batch", str(src), "-o", str(out), "--methods", "lsq", "--no-figures", "--workers", "0", "-q", "--json"]

    def run(*extra):
        assert main([*base, *extra]) == 0
        doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        marker = json.loads((out / "quadflow-batch.json").read_text())
        return doc["resumed"], marker["settings"], marker["settings_doc"]["configs"]

    r0, fp0, _ = run()
    r1, fp1, cfg1 = run("--config", "lsq.h_max_s=1.5")
    r2, fp2, _ = run("--config", "lsq.h_max_s=1.5")
    assert (r0, r1, r2) == (0, 0, 1)
    assert fp0 != fp1 == fp2 and cfg1["lsq"]["h_max_s"] == 1.5
    report = json.loads((out / "one.ulg" / "segment1" / "report.json").read_text())
    assert report["meta"]["method_settings"] == {"lsq": {"h_max_s": 1.5}}


def test_identify_and_batch_name_segment_folders_alike(paper_flight, tmp_path):
    """Several airborne segments: identify writes DIR/segment<N>, batch DIR/<log>/segment<N> (one name)."""
    from quadflow.pipeline import identify_and_report, segment_folder

    a = paper_flight.slice(paper_flight.t[0], paper_flight.t[0] + 7.0)
    b = paper_flight.slice(paper_flight.t[0] + 7.0, paper_flight.t[-1])
    done = identify_and_report([a, b], tmp_path / "set", figures=False, methods=["lsq"])
    assert [w.name for _, w in done] == ["segment1", "segment2"] == [segment_folder(1), segment_folder(2)]
    assert all((w / "report.json").is_file() for _, w in done)


def test_messages_naming_config_fields_get_the_cli_switch():
    """A message naming EKFConfig fields (the EKF's divergence hint) gets a line naming --config with a real field."""
    from quadflow.cli import config_hints

    msg = ("EKF diverged at step 12 (t=0.120 s of 9.000 s): ...; initial guess from least squares (the EKF is "
           "sensitive to initial estimates: raise the measurement-noise floors (EKFConfig.r_floor_*) or the process "
           "noise (q_*): on a log the model error, not the reader's noise estimate, sets the scale)")
    (hint,) = config_hints([msg, "lsq: converged"])
    assert "--config ekf.NAME=VALUE" in hint and "--config ekf.r_floor_att=0.004" in hint
    assert config_hints(["EKFConfig.no_such_field is wrong", "plain text"]) == []
    assert config_hints(["EKFConfig.r_floor_* (e.g. --config ekf.r_floor_att=0.01)"]) == []
