"""Reports: undetermined quantities never get a number; truth columns only with truth; JSON round-trips."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from quadflow import report
from quadflow.errors import ConfigError
from quadflow.flight import Flight, FlightMeta
from quadflow.identify.base import make_result
from quadflow.metrics import performance_indices
from quadflow.model import OUTPUT_NAMES, QuadModel
from quadflow.params import PARAM_NAMES, TABLE1

TH = TABLE1.groups()


def _flight(truth: bool = True) -> Flight:
    m = QuadModel()
    n = 50
    U = np.full((n, 4), m.hover_command(TH))
    S = m.simulate(np.zeros(12), U[:-1], 0.01, TH)
    return Flight(np.arange(n) * 0.01, U, S, None, FlightMeta(true_params=TABLE1 if truth else None))


def _results(truth: bool = True):
    f = _flight(truth)
    cov = np.diag((0.01 * TH) ** 2)
    cov_bad = cov.copy()
    cov_bad[4, 4] = (0.9 * TH[4]) ** 2  # Jz/Jx not determined (relative std 90 %)
    r_free = make_result("pinn", f, TH * 1.01, cov_bad, np.zeros((50, 12)), known={}, status="converged",
                         message="ok")
    r_anch = make_result("ekf", f, TH, cov, np.zeros((50, 12)), known={"m": 0.65, "d": 0.165},
                         status="converged", message="ok")
    # identifiers never see the truth; the pipeline attaches it for scoring
    return [r.with_truth(f.meta.true_params) for r in (r_free, r_anch)]


def _row(text: str, name: str) -> str:
    return next(line for line in text.splitlines() if re.match(rf"^\|?\s*{name}\s", line))


UNDET = ["Jz_over_Jx"] + list(PARAM_NAMES)  # in the "pinn" result (no anchors, Jz/Jx withheld)


def test_parameter_table_dash_for_undetermined():
    df = report.parameter_table(_results())
    for q in UNDET:
        for f in ("value", "std", "ci95_low", "ci95_high", "error_%"):
            assert df.loc[q, ("pinn", f)] == report.DASH, (q, f)
    assert df.loc["m", ("pinn", "status")] == "unidentifiable"
    assert df.loc["Jz_over_Jx", ("pinn", "status")] == "not determined"
    assert df.loc["Jx", ("ekf", "value")] == pytest.approx(0.03)
    assert df.loc["b_over_m", ("pinn", "error_%")] == pytest.approx(1.0)


@pytest.mark.parametrize("style", ["text", "markdown"])
def test_text_and_markdown_never_print_numbers_for_undetermined(style):
    txt = report.format_parameter_table(_results()[:1], style=style)
    for q in UNDET:
        row = _row(txt, q)
        cells = [c.strip() for c in (row.strip("|").split("|") if style == "markdown" else re.split(r"\s{2,}", row))]
        # quantity, unit, truth, then the method's value, std, CI, status, error: all but status are dashes
        value_cells = cells[3:6] + cells[7:8]
        assert all(c == report.DASH for c in value_cells), (q, cells)
        assert cells[6] in ("unidentifiable", "not determined")
    if style == "markdown":
        assert txt.startswith("**Identified parameters**") and "|---|" in txt


def test_truth_columns_only_when_truth_known():
    with_t = report.format_parameter_table(_results(truth=True))
    without = report.format_parameter_table(_results(truth=False))
    assert "truth" in with_t and "error %" in with_t
    assert "truth" not in without and "error %" not in without
    df = report.parameter_table(_results(truth=False))
    assert ("truth", "value") not in df.columns and ("pinn", "error_%") not in df.columns


def test_json_round_trip_and_nulls(tmp_path):
    res = _results()
    t = np.arange(1500) * 0.01
    ref = np.zeros((1500, 6))
    ind = {"pinn": performance_indices(t, ref, ref + 0.01, convention="paper"),
           "ekf": performance_indices(t, ref, ref + 0.02, convention="paper")}
    ind["ekf"].loc["x", "MAE"] = np.nan  # a diverged prediction: null in JSON, not NaN
    s = report.to_json(results=res, indices=ind, meta={"mission": "paper"})
    d = json.loads(s)
    assert "NaN" not in s
    for q in UNDET:
        e = d["parameters"]["pinn"][q]
        assert e["value"] is None and e["std"] is None and e["ci95"] is None
        assert d["results"]["pinn"]["params" if q in PARAM_NAMES else "groups"][q]["value"] is None
    assert d["parameters"]["ekf"]["Jx"]["value"] == pytest.approx(0.03)
    assert d["index_tables"]["x"]["convention"] == "paper"
    assert d["index_tables"]["x"]["rows"]["ekf"]["MAE"] is None
    assert d["index_tables"]["z"]["rows"]["pinn"]["IAE"] == pytest.approx(15.0)
    p = report.write_json(tmp_path / "sub" / "r.json", results=res)
    assert json.loads(p.read_text())["parameters"]["pinn"]["m"]["value"] is None
    assert [x.name for x in p.parent.iterdir()] == ["r.json"]  # no temp file left


def test_index_tables_like_paper():
    t = np.arange(1500) * 0.01
    ref = np.zeros((1500, 6))
    ind = {"EKF": performance_indices(t, ref, ref + 0.02, convention="paper"),
           "PINN": performance_indices(t, ref, ref + 0.01, convention="paper")}
    tabs = report.index_tables(ind)
    assert list(tabs) == list(OUTPUT_NAMES)
    assert list(tabs["x"].index) == ["EKF", "PINN"] and "paper convention" in tabs["x"].attrs["title"]
    assert tabs["phi"].attrs["unit"] == "rad"
    txt = report.format_index_tables(ind, variables=["x"])
    assert "sums over samples" in txt and "EKF" in txt
    md = report.format_index_tables(ind, style="markdown")
    assert md.count("**Performance indices") == 6
    ind["PINN"] = performance_indices(t, ref, ref + 0.01)  # integral convention
    with pytest.raises(ConfigError, match="mix conventions"):
        report.index_tables(ind)
    with pytest.raises(ConfigError, match="style"):
        report.format_parameter_table(_results(), style="html")
