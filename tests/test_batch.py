"""Batch processing of a folder of logs (quadflow.batch, ``quadflow batch``): discovery, safe output names, one
bad log never stopping the batch, exit codes, resuming, interrupted batches, the summary, and the HTML pages in a
real headless browser. Small budgets: least squares only, no figures except where figures are checked."""

from __future__ import annotations

import html.parser
import json
import os
import pickle
import shutil
import subprocess
from pathlib import Path
from urllib.parse import unquote, urlparse

import pandas as pd
import pytest

from quadflow.batch import (
    MARKER_NAME,
    RECORD_NAME,
    BatchSettings,
    find_logs,
    log_ids,
    run_batch,
    safe_component,
)
from quadflow.cli import main
from quadflow.errors import OutputLocked, QuadflowError
from quadflow.identify.base import RELIABLE_STATUSES

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "logs"
SHARED = REPO.parent / "shared" / "logs"
REAL_LOG = SHARED / "fleet" / "31-3-2015_83.BIN"  # a real ArduCopter flight, two airborne segments
LSQ = BatchSettings(methods=("lsq",), figures=False)

ODD_NAME = "ünï côde #1 ?.ulg"
BACKSLASH_NAME = "x\\..\\..\\evil.tlog"


def _make_mixed(root: Path) -> Path:
    """A folder mixing quadflow's sample logs (one under a misleading suffix), a real log, a corrupt and an
    empty file, a file that is no log, a hidden file, odd names and one name in two sub-folders."""
    (root / "a").mkdir(parents=True)
    (root / "b").mkdir()
    (root / "c").mkdir()
    (root / "bad").mkdir()
    shutil.copy(SAMPLES / "sample_ardupilot.bin", root / "a" / "x.bin")
    shutil.copy(SAMPLES / "sample_ardupilot.tlog", root / "b" / "x.bin")  # a tlog named .bin: told by content
    shutil.copy(SAMPLES / "sample_px4.ulg", root / "c" / ODD_NAME)
    shutil.copy(SAMPLES / "sample_ardupilot.tlog", root / "c" / BACKSLASH_NAME)
    if REAL_LOG.is_file():
        shutil.copy(REAL_LOG, root / "real.BIN")
    (root / "bad" / "corrupt.tlog").write_bytes(bytes(range(256)) * 20)
    (root / "bad" / "empty.ulg").write_bytes(b"")
    (root / "README.txt").write_text("not a log\n")
    shutil.copy(SAMPLES / "sample_px4.ulg", root / ".hidden.ulg")
    return root


@pytest.fixture(scope="module")
def mixed(tmp_path_factory) -> Path:
    return _make_mixed(tmp_path_factory.mktemp("mixed") / "logs folder")


@pytest.fixture(scope="module")
def mixed_run(mixed, tmp_path_factory):
    """The mixed folder through the CLI on a pool of 2 workers: (exit code, output folder, summary)."""
    out = tmp_path_factory.mktemp("mixed_out") / "out"
    rc = main(["batch", str(mixed), "-o", str(out), "--methods", "lsq", "--no-figures", "--workers", "2", "-q"])
    return rc, out, pd.read_csv(out / "summary.csv", keep_default_na=False, na_values=[""])


# ---------------------------------------------------------------------------------------------- names, discovery
@pytest.mark.parametrize("rel", ["../../etc/passwd", "/abs/path/log.bin", "..", "a/../../b.bin", "C:\\x\\y.bin",
                                 "ünï/côde.bin", "x\n\ty.tlog", "-rf.bin", ".bashrc", "a" * 400 + ".bin", ""])
def test_log_ids_are_one_plain_name(rel, tmp_path):
    name = log_ids([rel])[rel]
    assert name and "/" not in name and "\\" not in name and name not in (".", "..")
    assert not name.startswith((".", "-")) and len(name.encode()) < 255
    target = (tmp_path / name).resolve()
    assert target.parent == tmp_path.resolve()


def test_log_ids_unique_for_duplicates_and_collisions():
    rels = ["a/x.bin", "b/x.bin", "a__x.bin", "A/X.BIN", "c d.bin", "c_d.bin"]
    ids = log_ids(rels)
    assert len({v.lower() for v in ids.values()}) == len(rels)
    assert ids["c_d.bin"] == "c_d.bin"  # readable names stay as they are when nothing collides
    assert log_ids(["a/x.bin"]) == {"a/x.bin": "a__x.bin"}
    assert safe_component("ünï côde #1 ?.ulg") == "ünï_côde__1__.ulg"


def test_find_logs_by_suffix_and_content(mixed, tmp_path):
    logs, ignored, n_ignored = find_logs(mixed)
    rels = sorted(p.relative_to(mixed).as_posix() for p in logs)
    expect = ["a/x.bin", "b/x.bin", "bad/corrupt.tlog", "bad/empty.ulg", f"c/{BACKSLASH_NAME}", f"c/{ODD_NAME}"]
    if REAL_LOG.is_file():
        expect.append("real.BIN")
    assert rels == sorted(expect)
    assert ignored == ["README.txt"] and n_ignored == 1  # hidden files are skipped, other files listed
    # a log without a log suffix is found by its content; a saved Flight too; quadflow's output folders are not
    shutil.copy(SAMPLES / "sample_px4.ulg", tmp_path / "flight_without_suffix")
    from quadflow.pipeline import load_source

    load_source(SAMPLES / "sample_ardupilot.tlog")[0].save(tmp_path / "seg.npz")
    (tmp_path / "report").mkdir()
    (tmp_path / "report" / MARKER_NAME).write_text("{}")
    shutil.copy(SAMPLES / "sample_px4.ulg", tmp_path / "report" / "inside.ulg")
    found = sorted(p.name for p in find_logs(tmp_path)[0])
    assert found == ["flight_without_suffix", "seg.npz"]


# ---------------------------------------------------------------------------------------------- the mixed batch
def test_mixed_folder_every_mission_reported_bad_files_listed(mixed_run):
    rc, out, df = mixed_run
    assert rc == 1  # some failed
    by = {(r.source, r.segment): r for r in df.itertuples()}
    for src in ("a/x.bin", "b/x.bin", f"c/{ODD_NAME}", f"c/{BACKSLASH_NAME}"):
        r = by[(src, 1)]
        assert r.outcome == "ok", (src, r.reason)
        assert r.mission == "segment 1" and r.duration_s > 10
    assert by[("b/x.bin", 1)].source_kind == "tlog"  # told by content, not by its .bin suffix
    corrupt, empty = by[("bad/corrupt.tlog", 0)], by[("bad/empty.ulg", 0)]
    assert corrupt.outcome == "error" and "unknown log format" in corrupt.reason
    assert empty.outcome == "error" and "empty" in empty.reason
    if REAL_LOG.is_file():
        real = [r for r in df.itertuples() if r.source == "real.BIN"]
        assert [r.segment for r in real] == [1, 2]  # split into its airborne missions
        # the report folders are named as identify names a log's segments: DIR/<log>/segment<N>
        assert [r.report for r in real] == ["real.BIN/segment1", "real.BIN/segment2"]
        assert all(r.firmware.startswith("ArduCopter V3.3") and r.ref_name == "THR_MID" for r in real)
        assert all(r.outcome in ("ok", "failed") and (r.outcome == "ok" or r.reason) for r in real)
    assert "README.txt" not in set(df.source) and ".hidden.ulg" not in set(df.source)


def test_mixed_summary_columns_and_reliable_values_only(mixed_run):
    rc, out, df = mixed_run
    ok = df[df.outcome == "ok"]
    for col in ("source", "vehicle", "firmware", "duration_s", "lsq.b_over_m", "lsq.b_over_m.std",
                "lsq.b_over_m.status", "lsq.hover_thrust", "ref_name", "ref_value", "lsq.hover_vs_ref_pct",
                "lsq.freerun_pos_rmse_m", "time_s", "reason", "report", "report_html"):
        assert col in df.columns, col
    # the samples were flown with a known vehicle: hover thrust within 1 % of the autopilot's own figure (the real
    # log's missions may be ok with an unreliable hover thrust: they are not held to it)
    samples = ok[ok.source != "real.BIN"]
    assert len(samples) == 4 and (samples["lsq.hover_vs_ref_pct"].abs() < 1.0).all()
    assert (samples["lsq.freerun_pos_rmse_m"] < 0.05).all() and (ok["time_s"] > 0).all()
    # a value appears only with a reliable status; everything else has its status and no number
    for q in ("b_over_m", "db_over_Jx", "hover_thrust", "m", "Jx", "k"):
        st, v, sd = df[f"lsq.{q}.status"], df[f"lsq.{q}"], df[f"lsq.{q}.std"]
        has = v.notna()
        assert st[has].isin([str(s) for s in RELIABLE_STATUSES]).all(), q
        assert sd[has].notna().all() and sd[~has].isna().all()
    assert df.loc[df.outcome == "ok", "lsq.m.status"].eq("unidentifiable").all()
    assert df["lsq.m"].isna().all()
    failed_fit = df[df["lsq.fit"].isin(["failed", "not_converged"])]
    assert failed_fit["lsq.b_over_m"].isna().all()


def test_outputs_stay_inside_the_output_folder(mixed_run):
    rc, out, df = mixed_run
    root = out.resolve()
    for p in out.rglob("*"):
        assert root in p.resolve().parents, p
    reports = df.loc[df.outcome != "error", "report"].tolist()
    assert len(reports) == len(set(reports))  # a/x.bin and b/x.bin get different folders
    assert all(rel.split("/")[-1] == "segment1" for rel in reports if not rel.startswith("real.BIN/"))
    for rel in reports:
        folder = (out / rel).resolve()
        assert root in folder.parents and (folder / "report.json").is_file()
        assert (folder / "quadflow-manifest.json").is_file()
        assert json.loads((folder / "report.json").read_text())["parameters"]["lsq"]
    assert json.loads((out / MARKER_NAME).read_text())["complete"] is True


def test_rows_are_small_and_workers_limit_threads(mixed_run):
    rc, out, df = mixed_run
    rows = df.to_dict("records")
    assert len(pickle.dumps(rows)) / len(rows) < 16_000  # what workers return: small rows, no Flights
    ran = df[df.outcome != "error"]
    assert ran.worker.nunique() >= 1 and not ran.worker.str.endswith(f":{os.getpid()}").any()
    threads = max(1, (os.cpu_count() or 1) // 2)
    assert (df.threads.astype(int) == threads).all()  # OMP/MKL/OpenBLAS/numba threads per worker


# ---------------------------------------------------------------------------------------------- exit codes
def test_exit_codes(tmp_path, capsys):
    good = tmp_path / "good"
    good.mkdir()
    shutil.copy(SAMPLES / "sample_px4.ulg", good / "one.ulg")
    assert main(["batch", str(good), "-o", str(tmp_path / "o1"), "--methods", "lsq", "--no-figures",
                 "--workers", "0", "-q"]) == 0
    assert "1 mission(s) from 1 log(s): 1 ok, 0 not ok" in capsys.readouterr().out
    empty = tmp_path / "nothing"
    empty.mkdir()
    assert main(["batch", str(empty), "-o", str(tmp_path / "o2"), "--methods", "lsq", "-q"]) == 1
    # a missing folder is bad input like an unreadable log (1, the README's exit codes), not a usage error (2)
    assert main(["batch", str(tmp_path / "missing"), "-o", str(tmp_path / "o3"), "-q"]) == 1
    assert f"{tmp_path / 'missing'}: no such folder" in capsys.readouterr().err
    for argv in (["batch", str(good)], ["batch", str(good), "-o", "x", "--workers", "-1"],
                 ["batch", str(good), "-o", "x", "--methods", "nope"], ["batch", str(good), "-o", "x", "--bogus"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
    # an output folder holding other files is refused (1) unless --force
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("precious")
    assert main(["batch", str(good), "-o", str(foreign), "--methods", "lsq", "--no-figures", "--workers", "0",
                 "-q"]) == 1
    err = capsys.readouterr().err
    assert "not a quadflow batch output" in err
    assert "--force" in err and "force=True" not in err  # the CLI names its flag, not the library's argument
    with pytest.raises(QuadflowError, match=r"force=True") as refused:
        run_batch(good, foreign, settings=LSQ, workers=0)
    assert "--force" not in str(refused.value)  # and the library its argument
    assert main(["batch", str(good), "-o", str(foreign), "--methods", "lsq", "--no-figures", "--workers", "0",
                 "-q", "--force"]) == 0
    assert (foreign / "thesis.tex").read_text() == "precious"


# ---------------------------------------------------------------------------------------------- resume
def test_resume_skips_done_work_changed_setting_or_force_redoes(tmp_path):
    src = tmp_path / "logs"
    src.mkdir()
    shutil.copy(SAMPLES / "sample_ardupilot.tlog", src / "t.tlog")
    out = tmp_path / "out"
    first = run_batch(src, out, settings=LSQ, workers=0)
    assert first.ok and first.n_resumed == 0
    again = run_batch(src, out, settings=LSQ, workers=0)
    assert again.n_resumed == 1 and again.rows[0]["lsq.b_over_m"] == first.rows[0]["lsq.b_over_m"]
    assert again.elapsed_s < first.elapsed_s
    changed = run_batch(src, out, settings=BatchSettings(methods=("lsq",), figures=False, holdout=0.3), workers=0)
    assert changed.n_resumed == 0 and changed.rows[0]["settings"] != first.rows[0]["settings"]
    assert abs(changed.rows[0]["duration_s"] - first.rows[0]["duration_s"]) < 1e-9
    forced = run_batch(src, out, settings=BatchSettings(methods=("lsq",), figures=False, holdout=0.3), workers=0,
                       force=True)
    assert forced.n_resumed == 0
    # new content under the same name is redone too
    shutil.copy(SAMPLES / "sample_px4.ulg", src / "t.tlog")
    swapped = run_batch(src, out, settings=BatchSettings(methods=("lsq",), figures=False, holdout=0.3), workers=0)
    assert swapped.n_resumed == 0 and swapped.rows[0]["source_kind"] == "ulog"


def _to_old_layout(out: Path, log_id: str) -> None:
    """Make a batch output look like one of an earlier version: mission folders ``seg<N>`` (the record too)."""
    logdir = out / log_id
    for d in sorted(logdir.glob("segment*")):
        d.rename(logdir / ("seg" + d.name[len("segment"):]))
    rec = logdir / RECORD_NAME
    doc = json.loads(rec.read_text())
    for row in doc["rows"]:
        for key in ("report", "report_html"):
            row[key] = row[key].replace("/segment", "/seg")
    rec.write_text(json.dumps(doc))


def test_old_seg_folders_are_adopted_not_deleted(tmp_path, capsys):
    """An earlier version's output (DIR/<log>/seg<N>): a rerun renames quadflow's seg<N> report folders to
    segment<N> and resumes them (same content, nothing redone, nothing deleted), says so, and leaves anything it
    cannot adopt (not a quadflow report folder; segment<N> already there) where it is, also saying so."""
    src = tmp_path / "logs"
    src.mkdir()
    shutil.copy(SAMPLES / "sample_ardupilot.tlog", src / "t.tlog")
    shutil.copy(SAMPLES / "sample_px4.ulg", src / "u.ulg")
    out = tmp_path / "out"
    first = run_batch(src, out, settings=LSQ, workers=0)
    assert first.ok and [r["report"] for r in first.rows] == ["t.tlog/segment1", "u.ulg/segment1"]
    assert first.notes == ()
    before = (out / "t.tlog" / "segment1" / "report.json").read_bytes()
    _to_old_layout(out, "t.tlog")
    _to_old_layout(out, "u.ulg")
    (out / "u.ulg" / "segment1").mkdir()  # segment1 in the way of u.ulg's seg1 (with a user's file)
    (out / "u.ulg" / "segment1" / "mine.txt").write_text("mine")
    (out / "t.tlog" / "seg7").mkdir()  # a folder named like a report that quadflow did not make
    (out / "t.tlog" / "seg7" / "notes.txt").write_text("keep me")

    assert main(["batch", str(src), "-o", str(out), "--methods", "lsq", "--no-figures", "--workers", "0", "-q"]) == 0
    text = capsys.readouterr().out
    assert "renamed 1 mission folder(s)" in text and "t.tlog/seg1 -> t.tlog/segment1" in text
    assert "left 2 folder(s) named seg<N> in place" in text and "t.tlog/seg7 (not a quadflow report folder)" in text
    assert "u.ulg/seg1 (u.ulg/segment1 exists)" in text
    # t.tlog: adopted and resumed, its report untouched, the record pointing at the new name
    assert not (out / "t.tlog" / "seg1").exists()
    assert (out / "t.tlog" / "segment1" / "report.json").read_bytes() == before
    assert (out / "t.tlog" / "seg7" / "notes.txt").read_text() == "keep me"
    rows = {r["source"]: r for r in pd.read_csv(out / "summary.csv").to_dict("records")}
    assert rows["t.tlog"]["resumed"] and rows["t.tlog"]["report"] == "t.tlog/segment1"
    rec = json.loads((out / "t.tlog" / RECORD_NAME).read_text())
    assert [r["report"] for r in rec["rows"]] == ["t.tlog/segment1"]
    # u.ulg: its seg1 left where it was and still resumed from there (its record says so); the user's folder kept
    assert rows["u.ulg"]["resumed"] and rows["u.ulg"]["report"] == "u.ulg/seg1"
    assert (out / "u.ulg" / "seg1" / "report.json").is_file()
    assert (out / "u.ulg" / "segment1" / "mine.txt").read_text() == "mine"
    # a redo with other settings replaces the adopted report in place and still removes nothing else
    redo = run_batch(src, out, settings=BatchSettings(methods=("lsq",), figures=False, holdout=0.3), workers=0)
    by = {r["source"]: r for r in redo.rows}
    assert not any(r["resumed"] for r in redo.rows) and by["t.tlog"]["outcome"] == "ok"
    assert (out / "t.tlog" / "segment1" / "report.json").read_bytes() != before
    # u.ulg's segment1 holds a file quadflow did not write: refused (as any such folder), nothing replaced
    assert by["u.ulg"]["outcome"] == "error" and "mine.txt" in by["u.ulg"]["reason"]
    assert (out / "t.tlog" / "seg7" / "notes.txt").read_text() == "keep me"
    assert (out / "u.ulg" / "seg1" / "report.json").is_file()
    assert (out / "u.ulg" / "segment1" / "mine.txt").read_text() == "mine"
    assert any("u.ulg/seg1" in n for n in redo.notes)


def test_interrupted_batch_leaves_nothing_that_looks_complete(tmp_path):
    src = tmp_path / "logs"
    src.mkdir()
    shutil.copy(SAMPLES / "sample_ardupilot.tlog", src / "1.tlog")
    shutil.copy(SAMPLES / "sample_px4.ulg", src / "2.ulg")
    out = tmp_path / "out"
    run_batch(src, out, settings=LSQ, workers=0)
    assert (out / "index.html").is_file() and (out / "consistency.json").is_file()
    seen = []

    def stop(task, rows):
        seen.append(task.rel)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_batch(src, out, settings=BatchSettings(methods=("lsq",), figures=False, holdout=0.25), workers=0,
                  on_log=stop)
    assert seen == ["1.tlog"]
    assert not (out / "index.html").exists() and not (out / "summary.csv").exists()
    assert not (out / "consistency.json").exists()
    assert json.loads((out / MARKER_NAME).read_text())["complete"] is False
    # the log done before the interrupt has its record; the other one's old record (other settings) is not reused
    resumed = run_batch(src, out, settings=BatchSettings(methods=("lsq",), figures=False, holdout=0.25), workers=0)
    assert [r["resumed"] for r in resumed.rows] == [True, False]
    assert json.loads((out / MARKER_NAME).read_text())["complete"] is True
    # a log's record is written after its reports (an interrupt in between: no record): it is then redone
    (out / "1.tlog" / RECORD_NAME).unlink()
    again = run_batch(src, out, settings=BatchSettings(methods=("lsq",), figures=False, holdout=0.25), workers=0)
    assert [r["resumed"] for r in again.rows] == [False, True] and again.ok
    assert (out / "1.tlog" / RECORD_NAME).is_file()


# ---------------------------------------------------------------------------------------------- headless browser
def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


def _dom(path: Path) -> str:
    exe = _chromium()
    if exe is None:
        pytest.skip("no chromium binary found (CI installs Debian's chromium: apt-get install -y chromium)")
    res = subprocess.run([exe, "--headless", "--disable-gpu", "--no-sandbox", "--allow-file-access-from-files",
                          "--virtual-time-budget=5000", "--dump-dom", path.resolve().as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout


class _Links(html.parser.HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.hrefs, self.imgs, self.rows, self.body = [], [], [], {}
        self._cells = None
        self.tables: list[list[list[str]]] = []
        self._text = ""

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "a" and "href" in a:
            self.hrefs.append(a["href"])
        elif tag == "img":
            self.imgs.append(a)
        elif tag == "body":
            self.body = a
        elif tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self._cells = []
        elif tag in ("td", "th"):
            self._text = ""

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cells is not None:
            self._cells.append(self._text.strip())
        elif tag == "tr" and self._cells is not None:
            self.tables[-1].append(self._cells)
            self._cells = None

    def handle_data(self, data):
        self._text += data


def _check_links(page: Path, parsed: _Links) -> None:
    for h in parsed.hrefs:
        u = urlparse(h)
        assert not u.scheme and not u.netloc, h  # relative links only
        target = (page.parent / unquote(u.path)).resolve()
        assert target.exists(), f"broken link {h} in {page}"


def test_summary_and_mission_pages_in_a_headless_browser(mixed_run, tmp_path):
    rc, out, df = mixed_run
    page = out / "index.html"
    parsed = _Links()
    parsed.feed(_dom(page))
    # --no-figures: no fleet plots either
    assert not [i for i in parsed.imgs if i.get("src", "").startswith("fleet/")]
    assert not (out / "fleet").exists()
    missions = parsed.tables[-1]  # the last table: one row per mission
    assert len(missions) == len(df) + 1
    sources = [r[1] for r in missions[1:]]
    assert sources == df.source.tolist()
    for r, cells in zip(df.itertuples(), missions[1:]):
        assert cells[3] == r.outcome
    _check_links(page, parsed)
    assert sum(1 for h in parsed.hrefs if h.endswith(".html")) == int((df.outcome != "error").sum())

    # a mission page with its figures: renders, every figure loads, its table holds the numbers of report.json
    src = tmp_path / "one"
    src.mkdir()
    shutil.copy(SAMPLES / "sample_px4.ulg", src / "p.ulg")
    no_pos = SHARED / "fleet" / "22-12-2014_41.BIN"  # attitude only: no figures of x, y, z, but the others
    if no_pos.is_file():
        shutil.copy(no_pos, src / "no_position.BIN")
    res = run_batch(src, tmp_path / "out", settings=BatchSettings(methods=("lsq",), figures=True), workers=0)
    summary = _Links()
    summary.feed(_dom(res.summary_html))
    plots = [i for i in summary.imgs if i.get("src", "").startswith("fleet/")]
    assert len(plots) == 7 and all(i.get("data-loaded") == "1" for i in plots)
    assert summary.body.get("data-images-broken") == "0" and summary.body.get("data-images-ok") == "7"
    _check_links(res.summary_html, summary)
    for r in res.rows:
        if r["source"] == "no_position.BIN":  # the report is written with the figures the data allow
            assert r["report"] and (res.out_dir / r["report"] / "report.json").is_file(), r
            figs = {p.name for p in (res.out_dir / r["report"] / "figures").glob("fig*.png")}
            assert figs and not any(n.endswith(("_x.png", "_y.png", "_z.png")) for n in figs), figs
    (row,) = [r for r in res.rows if r["source"] == "p.ulg"]
    mpage = res.out_dir / row["report_html"]
    # the page is a file of the report folder (the manifest lists it), not a file beside it
    assert row["report_html"] == row["report"] + "/report.html"
    assert "report.html" in json.loads((res.out_dir / row["report"] / "quadflow-manifest.json").read_text())["files"]
    assert not list((res.out_dir / row["report"]).parent.glob("*.html"))
    m = _Links()
    m.feed(_dom(mpage))
    figs = list((res.out_dir / row["report"] / "figures").glob("*.png"))
    assert len(figs) >= 6 and len(m.imgs) == len(figs)
    assert m.body.get("data-images-ok") == str(len(figs)) and m.body.get("data-images-broken") == "0"
    _check_links(mpage, m)
    doc = json.loads((res.out_dir / row["report"] / "report.json").read_text())
    params = {r[0]: r for r in m.tables[0][1:]}
    header = m.tables[0][0]
    iv, ist = header.index("lsq value"), header.index("lsq status")
    from quadflow.report import _fmt_num

    for name, e in doc["parameters"]["lsq"].items():
        assert params[name][ist] == e["status"]
        assert params[name][iv] == (_fmt_num(e["value"]) if e["value"] is not None else "—"), name


# ---------------------------------------------------------------------------------------------- small pieces
def test_html_escapes_and_links_stay_relative():
    from quadflow.html import href, render_html
    from quadflow.report import Table

    t = Table(title="<b>t</b>", header=("a", "b"), rows=(("<script>x</script>", "1.5"),), notes=("n & m",))
    out = render_html(t, links={(0, 0): "dir with space/ü#1?.html"})
    assert "<script>" not in out and "&lt;script&gt;" in out and "&lt;b&gt;" in out and "n &amp; m" in out
    assert 'href="dir%20with%20space/%C3%BC%231%3F.html"' in out
    assert href("../index.html") == "../index.html"
    for bad in ("/etc/passwd", "a/../../b", "a\\b"):
        with pytest.raises(ValueError):
            href(bad)


def test_progress_bar_only_on_a_terminal_and_thread_env_restored(monkeypatch):
    import io

    from quadflow.batch import THREAD_ENV_VARS
    from quadflow.batch.executors import thread_env as _thread_env
    from quadflow.batch.run import _Progress

    buf = io.StringIO()
    bar = _Progress(3, enabled=True, stream=buf)
    bar.update("a/x.bin", [{"outcome": "ok"}])
    bar.update("b/y.bin", [{"outcome": "error"}])
    bar.close()
    text = buf.getvalue()
    assert "2/3 logs, 1 not ok" in text and "left" in text and "b/y.bin" in text
    quiet = io.StringIO()  # not a terminal: silent by default
    _Progress(3, stream=quiet).update("a", [])
    assert quiet.getvalue() == ""
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    with _thread_env(1):
        assert all(os.environ[k] == "1" for k in THREAD_ENV_VARS)
    assert os.environ["OMP_NUM_THREADS"] == "7" and "MKL_NUM_THREADS" not in os.environ


def test_settings_fingerprint_and_validation():
    a = BatchSettings(methods=("lsq",), figures=False)
    assert a.fingerprint() == BatchSettings(methods=["lsq"], figures=False).fingerprint()
    assert a.fingerprint() != BatchSettings(methods=("lsq",), figures=False, known={"m": 1.0}).fingerprint()
    assert a.fingerprint() != BatchSettings(methods=("lsq",), figures=True).fingerprint()
    from quadflow.errors import ConfigError

    for bad in ({"methods": ("nope",)}, {"holdout": 0.9}, {"convention": "x"}, {"known": {"mass": 1.0}},
                {"read_options": {"rat": 50}}):
        with pytest.raises(ConfigError):
            BatchSettings(**bad)


# ---------------------------------------------------------------------------------------------- one batch per folder
_HOLD_LOCK = """
import sys, time
from pathlib import Path
from quadflow.batch import batch_lock
with batch_lock(Path(sys.argv[1])):
    print("locked", flush=True)
    time.sleep(60)
"""


def test_a_second_batch_into_the_same_folder_is_refused_while_the_first_runs(tmp_path, capsys):
    import sys

    src = tmp_path / "logs"
    src.mkdir()
    shutil.copy(SAMPLES / "sample_px4.ulg", src / "one.ulg")
    out = tmp_path / "out"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(OutputLocked) as e:
            run_batch(src, out, settings=LSQ, workers=0)
        msg = str(e.value)
        assert str(out.resolve()) in msg and f"pid {holder.pid}" in msg and "another quadflow batch" in msg
        assert not (out / MARKER_NAME).exists()  # refused before it touched anything
        assert main(["batch", str(src), "-o", str(out), "--methods", "lsq", "--no-figures", "--workers", "0",
                     "-q"]) == 1
        assert f"pid {holder.pid}" in capsys.readouterr().err
    finally:
        holder.kill()
        holder.wait()
    # the lock goes with its process, however it ended (killed here): the next batch runs, and frees it again
    res = run_batch(src, out, settings=LSQ, workers=0)
    assert res.ok and not (out / ".quadflow-batch.lock").exists()
    res = run_batch(src, out, settings=LSQ, workers=0)
    assert res.n_resumed == 1


# ---------------------------------------------------------------------------------------------- fleet plots
def _fleet_rows() -> list[dict]:
    rows = []
    for i, v in enumerate((4.1, 4.3, None), start=1):
        rows.append({"source": f"log{i}.bin", "segment": 1, "vehicle": "ArduPilot; frame QUAD/X", "outcome": "ok",
                     "ref_value": 0.4, "lsq.b_over_m": v, "lsq.b_over_m.std": None if v is None else 0.05,
                     "lsq.hover_thrust": None if v is None else 9.81 / (4 * v), "lsq.hover_thrust.std": 0.01})
    return rows


def test_no_figures_means_no_fleet_plots_and_removes_old_ones(tmp_path):
    from quadflow.batch import write_summary

    out = tmp_path / "out"
    out.mkdir()
    rows = _fleet_rows()
    write_summary(rows, out, settings=BatchSettings(methods=("lsq",), figures=True))
    assert len(list((out / "fleet").glob("*.png"))) == 7 and "fleet/" in (out / "index.html").read_text()
    (out / "fleet" / "mine.txt").write_text("the user's")  # not quadflow's: stays
    write_summary(rows, out, settings=BatchSettings(methods=("lsq",), figures=False))
    assert not list((out / "fleet").glob("*.png")) and (out / "fleet" / "mine.txt").is_file()
    assert "fleet/" not in (out / "index.html").read_text()


_BACKEND_CHECK = """
import sys
import matplotlib
matplotlib.use("svg")
from quadflow.batch import fleet_plots
paths = fleet_plots(ROWS, ["lsq"], sys.argv[1])
assert len(paths) == 7, paths
print(matplotlib.get_backend(), "matplotlib.pyplot" in sys.modules)
"""


def test_fleet_plots_leave_the_callers_matplotlib_alone(tmp_path):
    import sys

    code = _BACKEND_CHECK.replace("ROWS", repr(_fleet_rows()))
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path / "fleet")], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split() == ["svg", "False"]  # the caller's backend kept, pyplot never imported


# ---------------------------------------------------------------------------------------------- summary facts
def test_vehicle_and_firmware_name_the_autopilot_and_the_frame_once():
    from types import SimpleNamespace

    from quadflow.batch.task import split_vehicle

    ardu = SimpleNamespace(extra={"autopilot": "ArduPilot"}, source_kind="dataflash_bin",
                           vehicle="ArduPilot ArduCopter V3.3-dev (bd817897); frame Frame: QUAD, quad X (FRAME=1)")
    assert split_vehicle(ardu) == ("ArduPilot", "ArduCopter V3.3-dev (bd817897)",
                                   "ArduPilot; frame QUAD, quad X (FRAME=1)")
    px4 = SimpleNamespace(extra={"autopilot": "PX4"}, source_kind="ulog",
                          vehicle="PX4 PX4 quadflow; board QUADFLOW_SIM")
    assert split_vehicle(px4) == ("PX4", "quadflow", "PX4; board QUADFLOW_SIM")


# ---------------------------------------------------------------------------------------------- consistency
@pytest.fixture(scope="module")
def one_vehicle(tmp_path_factory):
    """Simulated logs (measured values: sensor noise in the log) of one vehicle label, ArduCopter QUAD/X: two
    flights of the paper's airframe (different excitation and noise seeds), a third 25 % heavier (b/m and the
    hover thrust change, the torque groups do not), and a PX4 log of the first flight (another vehicle label,
    one mission). Batch with least squares, in this process."""
    from quadflow.control import Excitation
    from quadflow.params import ARDUPILOT_QUAD_X, TABLE1
    from quadflow.sources.cosim import fly
    from quadflow.writers import write_dataflash, write_ulog

    src = tmp_path_factory.mktemp("vehicle") / "logs"
    src.mkdir()
    for name, seed, params in (("a", 1, None), ("b", 2, None), ("heavy", 3, {"m": TABLE1.m * 1.25})):
        fl = fly("paper", layout=ARDUPILOT_QUAD_X, dt=0.01, duration=20.0, seed=seed, params=params,
                 excitation=Excitation(amplitude=0.02, f_min=0.3, f_max=5.0, t_start=1.0, seed=seed))
        write_dataflash(fl, src / f"{name}.bin", values="measured")
        if name == "a":
            write_ulog(fl, src / "px4.ulg", values="measured")
    res = run_batch(src, src.parent / "out", settings=LSQ, workers=0)
    return res, json.loads((res.out_dir / "consistency.json").read_text())


def test_consistency_per_vehicle_flags_the_heavier_airframe(one_vehicle):
    import itertools
    import math

    from quadflow.batch.consistency import CONSISTENCY_QUANTITIES

    res, doc = one_vehicle
    assert res.ok and doc["format"] == "quadflow.batch-consistency" and doc["n_sigma"] == 2.0
    by = {v["vehicle"]: v for v in doc["vehicles"]}
    (ardu,) = [v for k, v in by.items() if k.startswith("ArduPilot")]
    (px4,) = [v for k, v in by.items() if k.startswith("PX4")]
    assert px4["missions"] == ["px4.ulg #1"] and "methods" not in px4  # one mission: nothing compared
    assert ardu["missions"] == ["a.bin #1", "b.bin #1", "heavy.bin #1"]
    per_q = ardu["methods"]["lsq"]
    assert set(per_q) == set(CONSISTENCY_QUANTITIES)
    rows = {r["source"]: r for r in res.rows}
    for q, e in per_q.items():
        assert e["n"] == 3 and not e["left_out"], (q, e)  # every value identified from a converged fit here
        vals = {x["label"]: x for x in e["values"]}
        for src in ("a.bin", "b.bin", "heavy.bin"):  # the summary's numbers, not others
            assert vals[f"{src} #1"]["value"] == rows[src][f"lsq.{q}"]
            assert vals[f"{src} #1"]["std"] == rows[src][f"lsq.{q}.std"]
        # the two flights of one airframe agree (3 combined sigma: a calibrated sigma fails this 0.3 % of the time)
        za, zb = vals["a.bin #1"], vals["b.bin #1"]
        assert abs(za["value"] - zb["value"]) < 3 * math.hypot(za["std"], zb["std"]), (q, za, zb)
        # the flagged pairs are exactly those beyond 2 combined sigma
        for x, y in itertools.combinations(e["values"], 2):
            z = abs(x["value"] - y["value"]) / math.hypot(x["std"], y["std"])
            flagged = {(p["a"], p["b"]) for p in e["disagree"]}
            assert ((x["label"], y["label"]) in flagged) == (z > 2.0), (q, x, y, z)
        assert e["verdict"] == ("consistent" if not e["disagree"] else "disagree")
        assert e["expected_false_pairs"] == pytest.approx(3 * 0.0455, rel=1e-2)
    for q in ("b_over_m", "hover_thrust"):  # the heavier airframe: 25 % in b/m, thousands of sigma
        e = per_q[q]
        assert e["verdict"] == "disagree" and e["chi2_p"] < 1e-6, e
        assert {(p["a"], p["b"]) for p in e["disagree"] if p["z"] > 50} == {("a.bin #1", "heavy.bin #1"),
                                                                              ("b.bin #1", "heavy.bin #1")}
        assert 0.10 < e["rel_spread"] < 0.15  # sd of (1, 1, 1/1.25) relative to its mean
    for q in ("db_over_Jx", "db_over_Jy", "k_over_Jz", "Jz_over_Jx"):  # the same in all three
        assert all(p["z"] < 4 for p in per_q[q]["disagree"]), per_q[q]["disagree"]


def test_consistency_table_in_a_headless_browser(one_vehicle):
    res, doc = one_vehicle
    parsed = _Links()
    parsed.feed(_dom(res.summary_html))
    tables = [t for t in parsed.tables if t and "verdict" in t[0]]
    assert len(tables) == 1  # one vehicle with two missions or more
    header, *body = tables[0]
    assert len(body) == len(doc["quantities"])
    col = {h: header.index(h) for h in ("quantity", "verdict", "reliable / missions", "weighted mean ± σ")}
    col["pairs beyond 2σ"] = header.index("pairs beyond 2σ, largest first")
    per_q = next(v for v in doc["vehicles"] if "methods" in v)["methods"]["lsq"]
    for cells in body:
        e = per_q[cells[col["quantity"]]]
        assert cells[col["verdict"]] == e["verdict"] and cells[col["reliable / missions"]] == "3 / 3"
        assert "±" in cells[col["weighted mean ± σ"]]
        if e["verdict"] == "disagree":
            for p in e["disagree"]:
                assert f"{p['a']} vs {p['b']}" in cells[col["pairs beyond 2σ"]]
    b = next(c for c in body if c[col["quantity"]] == "b_over_m")
    assert "heavy.bin #1" in b[col["pairs beyond 2σ"]] and "a.bin #1 vs b.bin #1" not in b[col["pairs beyond 2σ"]]
    assert "consistency.json" in parsed.hrefs
    _check_links(res.summary_html, parsed)


def test_consistency_uses_identified_and_weak_values_only():
    import math

    from quadflow.batch.consistency import vehicle_consistency
    from quadflow.consistency import agreement

    def row(i, v, sd, status, vehicle="V"):
        return {"source": f"l{i}.bin", "segment": 1, "vehicle": vehicle, "outcome": "ok", "lsq.b_over_m": v,
                "lsq.b_over_m.std": sd, "lsq.b_over_m.status": status}

    rows = [row(1, 5.0, 0.1, "identified"), row(2, 5.1, 0.1, "weak"), row(3, 9.0, 0.1, "known"),
            row(4, 9.0, 0.1, "unreliable"), row(5, None, None, "unidentifiable"), row(6, float("nan"), 0.1, "weak"),
            row(7, 1.0, 0.1, "identified", vehicle="W"), {"source": "bad.bin", "segment": 0, "outcome": "error"}]
    doc = vehicle_consistency(rows, ["lsq"], quantities=("b_over_m",))
    v, w = doc["vehicles"]
    assert v["vehicle"] == "V" and v["n_missions"] == 6 and w["n_missions"] == 1 and "methods" not in w
    e = v["methods"]["lsq"]["b_over_m"]
    assert [x["label"] for x in e["values"]] == ["l1.bin #1", "l2.bin #1"] and e["verdict"] == "consistent"
    assert {x["label"]: x["status"] for x in e["left_out"]} == {"l3.bin #1": "known", "l4.bin #1": "unreliable",
                                                               "l5.bin #1": "unidentifiable",
                                                               "l6.bin #1": "weak"}
    assert e["mean"] == pytest.approx(5.05) and e["mean_std"] == pytest.approx(0.1 / 2 ** 0.5)
    assert e["chi2_dof"] == pytest.approx(0.5) and e["chi2_p"] == pytest.approx(0.4795, abs=1e-4)
    # three values, one off by 5 sigma: flagged against both, chi^2 with 2 dof
    a = agreement(["x", "y", "z"], [1.0, 1.0, 1.5], [0.1, 0.1, 0.1])
    assert [(p["a"], p["b"]) for p in a["disagree"]] == [("x", "z"), ("y", "z")] and not a["consistent"]
    # chi^2 = (5/3)^2 + (5/3)^2 + (10/3)^2 = 50/3; with 2 dof its tail is exp(-chi^2 / 2)
    assert a["n_pairs"] == 3 and a["chi2_dof"] == pytest.approx(25 / 3)
    assert a["chi2_p"] == pytest.approx(math.exp(-25 / 3), rel=1e-9)
    for bad in (([1.0, 2.0], [0.1, 0.0]), ([1.0, float("inf")], [0.1, 0.1]), ([1.0], [0.1, 0.1])):
        with pytest.raises(ValueError):
            agreement(["x", "y"], *bad)
