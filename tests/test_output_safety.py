"""Output folders and files are safe (issue 8, "Data loss"): quadflow only replaces what it made itself.

Each case builds its own fixture in a temporary folder: a folder of user notes and the input log as ``-o``,
``-o FILE``, ``-o .``, ``--force``, interrupted writes and commits, segment sets, hostile manifests, the
default output folder, and the exit code of a run whose every mission failed.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

import quadflow._atomic as atomic
from quadflow._atomic import MANIFEST_NAME, ReportFolder, check_report_folder, read_manifest
from quadflow.cli import main
from quadflow.errors import OutputRefused, QuadflowError
from quadflow.flight import Flight
from quadflow.pipeline import identify_and_report, identify_flight, write_mission
from quadflow.sources.cosim import fly

LOGS = Path(__file__).resolve().parents[1] / "logs"
FAST = ["--methods", "lsq", "--no-figures"]


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file below ``folder`` (hidden ones included) -> its bytes."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def no_debris(folder: Path) -> None:
    left = [p.name for p in folder.rglob("*") if ".quadflow-stage-" in p.name or ".old-" in p.name
            or p.name.endswith(".tmp")]
    assert left == [], left


@pytest.fixture(scope="module")
def flight_file(tmp_path_factory) -> Path:
    """A short simulated flight that least squares identifies (exit 0)."""
    p = tmp_path_factory.mktemp("src") / "f8.npz"
    fly("paper", duration=8, seed=1).save(p)
    return p


@pytest.fixture(scope="module")
def report(flight_file):
    return identify_flight(Flight.load(flight_file), methods=["lsq"])


@pytest.fixture
def fake_figures(monkeypatch):
    """Stand-in for the (slow) figures: two PNG files in ``figures/``, written like the real ones."""
    def figures(train, results, folder):
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        for name in ("fig3_x.png", "fig8_psi.png"):
            (folder / name).write_bytes(b"\x89PNG fake " + name.encode())
        return [folder / "fig3_x.png", folder / "fig8_psi.png"]

    monkeypatch.setattr("quadflow.viz.mission_figures", figures)


def user_folder(tmp_path: Path, flight_file: Path) -> Path:
    """A folder holding a user's notes, a sub-folder of theirs and input data: a log and a Flight file."""
    d = tmp_path / "d"
    (d / "mine").mkdir(parents=True)
    (d / "notes.txt").write_text("my notes\n")
    (d / "mine" / "data.csv").write_text("1,2\n")
    shutil.copy(LOGS / "sample_ardupilot.bin", d / "16.BIN")
    shutil.copy(flight_file, d / "input.npz")
    return d


# ------------------------------------------------------------------------------------------- refusals
def test_folder_with_user_files_and_the_input_log_is_refused(tmp_path, capsys, flight_file):
    d = user_folder(tmp_path, flight_file)
    before = snapshot(d)
    assert main(["identify", str(d / "16.BIN"), *FAST, "-o", str(d)]) == 1
    err = capsys.readouterr().err
    assert str(d) in err and "16.BIN" in err and "notes.txt" in err and "mine/" in err
    assert "--force" in err and "another output folder" in err
    assert "force=True" not in err  # the CLI names the flag the user must pass, not the library's argument
    assert snapshot(d) == before and sorted(p.name for p in d.iterdir()) == ["16.BIN", "input.npz", "mine",
                                                                             "notes.txt"]
    with pytest.raises(OutputRefused, match=r"force=True") as e:  # the library names its argument
        check_report_folder(d)
    assert "--force" not in str(e.value) and e.value.path == d.resolve()


def test_refused_before_any_work(tmp_path, monkeypatch, capsys, flight_file):
    d = user_folder(tmp_path, flight_file)

    def boom(*a, **k):
        raise AssertionError("identification ran although the folder is refused")

    monkeypatch.setattr("quadflow.pipeline.identify_flight", boom)
    assert main(["identify", str(flight_file), *FAST, "-o", str(d)]) == 1
    assert "did not write" in capsys.readouterr().err


def test_existing_file_as_output_is_refused_and_kept(tmp_path, capsys, flight_file):
    f = tmp_path / "results.txt"
    f.write_text("precious\n")
    for extra in ([], ["--force"]):
        assert main(["identify", str(flight_file), *FAST, "-o", str(f), *extra]) == 1
        assert "is a file, not a folder" in capsys.readouterr().err
        assert f.read_text() == "precious\n"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["results.txt"]  # nothing hidden, nothing staged
    with pytest.raises(QuadflowError, match="is a file"):
        check_report_folder(f / "sub")


def test_force_replaces_only_quadflows_files(tmp_path, capsys, flight_file):
    d = user_folder(tmp_path, flight_file)
    before = snapshot(d)
    assert main(["identify", str(d / "input.npz"), *FAST, "-o", str(d), "--force"]) == 0
    after = snapshot(d)
    assert {k: after[k] for k in before} == before  # every user file untouched
    man = read_manifest(d)
    assert man is not None and man["complete"] and man["kind"] == "mission-report" and man["schema"] == 1
    assert set(man["files"]) == set(after) - set(before) - {MANIFEST_NAME}
    assert "report.json" in man["files"] and not set(man["files"]) & set(before)
    # again with --force: the report is replaced, the user's files still untouched
    (d / "report.txt").write_text("stale")
    assert main(["identify", str(d / "input.npz"), *FAST, "-o", str(d), "--force"]) == 0
    again = snapshot(d)
    assert {k: again[k] for k in before} == before and again["report.txt"] != b"stale"
    # without --force the folder is still refused: it holds the user's files too
    assert main(["identify", str(d / "input.npz"), *FAST, "-o", str(d)]) == 1
    assert "notes.txt" in capsys.readouterr().err
    no_debris(d)


def test_force_keeps_user_files_inside_quadflows_subfolder(tmp_path, report, fake_figures):
    d = write_mission(report, tmp_path / "r", figures=True)
    (d / "figures" / "my_sketch.png").write_bytes(b"user")
    with pytest.raises(QuadflowError, match="figures/my_sketch.png"):
        write_mission(report, d, figures=True)
    write_mission(report, d, figures=True, force=True)
    assert (d / "figures" / "my_sketch.png").read_bytes() == b"user"
    figs = set(read_manifest(d)["files"])
    assert "figures/fig3_x.png" in figs and "figures/my_sketch.png" not in figs
    write_mission(report, d, figures=False, force=True)  # quadflow's figures go, the user's stays
    assert sorted(p.name for p in (d / "figures").iterdir()) == ["my_sketch.png"]


def test_a_folder_where_quadflow_writes_a_file_is_never_replaced(tmp_path, report):
    d = tmp_path / "r"
    (d / "report.txt").mkdir(parents=True)
    (d / "report.txt" / "keep.me").write_text("x")
    with pytest.raises(QuadflowError, match="is a folder where quadflow writes"):
        write_mission(report, d, figures=False, force=True)
    assert snapshot(d) == {"report.txt/keep.me": b"x"}
    no_debris(d)


def test_hostile_or_foreign_manifest_is_not_trusted(tmp_path, report):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    d = tmp_path / "r"
    d.mkdir()
    (d / "user.txt").write_text("mine")
    (d / MANIFEST_NAME).write_text(json.dumps({"tool": "quadflow", "kind": "mission-report", "schema": 1,
                                               "files": ["../victim.txt", "user.txt"], "complete": True}))
    assert read_manifest(d) is None
    with pytest.raises(QuadflowError, match="user.txt"):
        write_mission(report, d, figures=False)
    write_mission(report, d, figures=False, force=True)
    assert victim.read_text() == "keep" and (d / "user.txt").read_text() == "mine"
    for doc in ({"tool": "other", "kind": "mission-report", "schema": 1, "files": []},
                {"tool": "quadflow", "kind": "mission-report", "schema": 99, "files": []}, "not json {"):
        (d / MANIFEST_NAME).write_text(doc if isinstance(doc, str) else json.dumps(doc))
        assert read_manifest(d) is None


# ------------------------------------------------------------------------------------------- paths
def test_dot_relative_home_and_dotdot_outputs(tmp_path, monkeypatch, capsys, flight_file):
    here = tmp_path / "work"
    here.mkdir()
    monkeypatch.chdir(here)
    assert main(["identify", str(flight_file), *FAST, "-o", "."]) == 0  # empty folder: fine
    assert read_manifest(here)["complete"] and (here / "report.json").is_file()
    first = snapshot(here)
    assert main(["identify", str(flight_file), *FAST, "-o", "."]) == 0  # quadflow's own: replaced
    assert set(snapshot(here)) == set(first)
    no_debris(tmp_path)
    (here / "notes.txt").write_text("mine")
    assert main(["identify", str(flight_file), *FAST, "-o", "."]) == 1  # not any more
    assert "notes.txt" in capsys.readouterr().err
    # relative, several levels, created on the way
    assert main(["identify", str(flight_file), *FAST, "-o", "a/b/c"]) == 0
    assert read_manifest(here / "a" / "b" / "c") is not None
    # ~ expands to the home folder
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    (tmp_path / "home").mkdir()
    assert main(["identify", str(flight_file), *FAST, "-o", "~/rep"]) == 0
    assert read_manifest(tmp_path / "home" / "rep") is not None
    # .. resolves to the parent (here: `here`, which now holds notes.txt and a/: refused cleanly)
    monkeypatch.chdir(here / "a")
    assert main(["identify", str(flight_file), *FAST, "-o", ".."]) == 1
    err = capsys.readouterr().err
    assert str(here) in err and "Traceback" not in err
    no_debris(tmp_path)


def test_default_output_folder_follows_the_same_rules(tmp_path, monkeypatch, capsys, flight_file):
    monkeypatch.chdir(tmp_path)
    assert main(["identify", str(flight_file), *FAST]) == 0
    out = tmp_path / "quadflow-reports" / "f8_npz"
    assert read_manifest(out) is not None
    assert main(["identify", str(flight_file), *FAST]) == 0  # rerun replaces its own report
    (out / "notes.txt").write_text("mine")
    assert main(["identify", str(flight_file), *FAST]) == 1
    assert str(out) in capsys.readouterr().err and (out / "notes.txt").read_text() == "mine"


# ------------------------------------------------------------------------------------------- atomicity
def test_rerun_into_quadflow_folder_replaces_it(tmp_path, report, fake_figures):
    d = write_mission(report, tmp_path / "r", figures=True)
    assert (d / "figures" / "fig3_x.png").is_file()
    (d / "states_old_method.csv").write_text("x")  # a file an earlier quadflow wrote: listed, so quadflow's
    man = json.loads((d / MANIFEST_NAME).read_text())
    man["files"].append("states_old_method.csv")
    (d / MANIFEST_NAME).write_text(json.dumps(man))
    write_mission(report, d, figures=False)
    assert not (d / "figures").exists() and not (d / "states_old_method.csv").exists()
    assert set(read_manifest(d)["files"]) == set(snapshot(d)) - {MANIFEST_NAME}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]


@pytest.mark.parametrize("exc", [KeyboardInterrupt, OSError])
def test_interrupted_write_keeps_previous_report_and_leaves_no_debris(tmp_path, monkeypatch, capsys, flight_file,
                                                                      exc):
    d = tmp_path / "r"
    assert main(["identify", str(flight_file), *FAST, "-o", str(d)]) == 0
    (d / "notes.txt").write_text("mine")  # with --force, the user's file must survive too
    before = snapshot(d)

    def interrupted(self, path):  # report.json, .txt, .md and the CSV are written by then: mid-way
        raise exc(28, "No space left on device") if exc is OSError else exc()

    monkeypatch.setattr(Flight, "save", interrupted)
    rc = main(["identify", str(flight_file), *FAST, "-o", str(d), "--force"])
    assert rc == (130 if exc is KeyboardInterrupt else 1)
    assert snapshot(d) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]
    no_debris(tmp_path)
    # a new folder that was being created is removed again
    assert main(["identify", str(flight_file), *FAST, "-o", str(tmp_path / "new" / "deep")]) in (1, 130)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]


def test_interrupted_commit_is_rolled_back(tmp_path, monkeypatch, report, fake_figures):
    d = write_mission(report, tmp_path / "r", figures=False)
    (d / "notes.txt").write_text("mine")
    before = snapshot(d)
    real_move, calls = atomic._move, []

    def flaky(src, dst):
        calls.append(src)
        if len(calls) == 4:  # after some files have been swapped in
            raise KeyboardInterrupt
        real_move(src, dst)

    monkeypatch.setattr(atomic, "_move", flaky)
    with pytest.raises(KeyboardInterrupt):
        write_mission(report, d, figures=True, force=True)
    assert len(calls) == 4 and snapshot(d) == before
    no_debris(tmp_path)


def test_a_staged_report_is_never_complete_before_the_manifest(tmp_path, report, monkeypatch):
    """While the files are moved into place the manifest says complete: false."""
    d = write_mission(report, tmp_path / "r", figures=False)
    seen = []
    real_move = atomic._move

    def spy(src, dst):
        if dst.parent == d or dst.parent.parent == d:
            seen.append(json.loads((d / MANIFEST_NAME).read_text())["complete"])
        real_move(src, dst)

    monkeypatch.setattr(atomic, "_move", spy)
    write_mission(report, d, figures=False)
    assert seen and not any(seen) and read_manifest(d)["complete"] is True


def test_library_refuses_a_manifest_in_the_report_itself(tmp_path):
    with pytest.raises(QuadflowError, match="may not write its own"):
        with ReportFolder(tmp_path / "x") as rf:
            (rf.path / MANIFEST_NAME).write_text("{}")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------- segment sets
def test_segments_are_reports_of_a_report_set(tmp_path):
    flights = [fly("paper", duration=4, seed=s) for s in (1, 2)]  # whether the fits succeed does not matter
    root = tmp_path / "log"
    done = identify_and_report(flights, root, figures=False, methods=["lsq"])
    assert [w for _, w in done] == [root.resolve() / "segment1", root.resolve() / "segment2"]
    top = read_manifest(root)
    assert top["kind"] == "mission-report-set" and top["reports"] == ["segment1", "segment2"]
    assert "segment1/report.json" in top["files"] and f"segment2/{MANIFEST_NAME}" in top["files"]
    for seg in ("segment1", "segment2"):
        m = read_manifest(root / seg)
        assert m["kind"] == "mission-report" and "report.json" in m["files"]
    # one segment rewritten on its own: its own manifest makes it quadflow's, the set stays consistent
    write_mission(done[0][0], root / "segment1", figures=False)
    assert check_report_folder(root) == root.resolve()
    # a single mission now: the segment folders (quadflow's) are replaced by the one report
    identify_and_report(flights[:1], root, figures=False, methods=["lsq"])
    assert not (root / "segment1").exists() and not (root / "segment2").exists()
    assert read_manifest(root)["kind"] == "mission-report"
    # a user's file in a segment folder makes the whole set foreign
    identify_and_report(flights, root, figures=False, methods=["lsq"])
    (root / "segment2" / "notes.txt").write_text("mine")
    with pytest.raises(QuadflowError, match="segment2/notes.txt"):
        identify_and_report(flights, root, figures=False, methods=["lsq"])
    identify_and_report(flights[:1], root, figures=False, methods=["lsq"], force=True)
    assert sorted(p.name for p in root.rglob("*") if p.parent.name == "segment2") == ["notes.txt"]
    no_debris(tmp_path)


# ------------------------------------------------------------------------------------------- exit codes
def test_all_methods_failed_exits_1(tmp_path, capsys):
    f = tmp_path / "short.npz"
    fly("paper", duration=1, seed=1).save(f)  # 0.8 s to fit: too short for every method
    out = tmp_path / "r"
    assert main(["identify", str(f), *FAST, "-o", str(out)]) == 1
    cap = capsys.readouterr()
    assert "identification failed in 1 of 1 mission" in cap.err
    doc = json.loads((out / "report.json").read_text())
    assert doc["meta"]["failures"]  # the report still records why


def test_success_exits_0(tmp_path, flight_file):
    assert main(["identify", str(flight_file), *FAST, "-o", str(tmp_path / "r")]) == 0


def test_log_without_airborne_segment_exits_1_and_writes_nothing(tmp_path, capsys):
    cut = tmp_path / "cut.bin"
    data = (LOGS / "sample_ardupilot.bin").read_bytes()
    cut.write_bytes(data[: len(data) // 10])
    assert main(["identify", str(cut), *FAST, "-o", str(tmp_path / "r")]) == 1
    assert "cut.bin" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.bin"]


# ------------------------------------------------------------------------------------------- other writers
def test_simulate_refuses_to_overwrite_a_file_that_is_not_a_flight(tmp_path, capsys):
    f = tmp_path / "thesis.npz"
    f.write_bytes(b"not a flight")
    args = ["simulate", "--plant", "python", "--duration", "1", "-o", str(f)]
    assert main(args) == 1
    assert str(f) in capsys.readouterr().err and f.read_bytes() == b"not a flight"
    assert main([*args, "--force"]) == 0 and Flight.load(f).duration > 0.9
    first = f.read_bytes()
    assert main([*args, "--seed", "5"]) == 0 and f.read_bytes() != first  # a Flight file: replaced as asked
    assert main(["simulate", "--plant", "python", "--duration", "1", "-o", str(tmp_path)]) == 1  # a folder
    assert "is a folder" in capsys.readouterr().err


def test_ingest_refuses_to_overwrite_a_file_that_is_not_a_flight(tmp_path, capsys, monkeypatch):
    segment = fly("paper", duration=1, seed=1)
    monkeypatch.setattr("quadflow.sources.logs.read_log", lambda path, **kw: [segment])  # only the writing is tested
    d = tmp_path / "out"
    d.mkdir()
    target = d / "sample_ardupilot_bin_seg1.flight.npz"
    target.write_text("user data")
    log = str(LOGS / "sample_ardupilot.bin")
    assert main(["ingest", log, "-o", str(d)]) == 1
    assert str(target) in capsys.readouterr().err and target.read_text() == "user data"
    assert main(["ingest", log, "-o", str(d), "--force"]) == 0 and Flight.load(target).n > 0
    assert main(["ingest", log, "-o", str(d)]) == 0  # its own Flight file: replaced
    assert sorted(p.name for p in d.iterdir()) == [target.name]


def test_build_fmu_refuses_to_overwrite_a_foreign_file(tmp_path, capsys):
    d = tmp_path / "fmu"
    d.mkdir()
    (d / "quadflow_quadrotor.fmu").write_text("someone else's")
    if shutil.which(os.environ.get("CC", "gcc")) is None and shutil.which("cc") is None:
        pytest.skip("no C compiler")
    assert main(["build-fmu", "-o", str(d)]) == 1
    assert "not an FMU quadflow built" in capsys.readouterr().err
    assert (d / "quadflow_quadrotor.fmu").read_text() == "someone else's"
