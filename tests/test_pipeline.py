"""The mission pipeline's use of typed results: the model a result carries, its statuses, its report page."""

from __future__ import annotations

import json

import numpy as np
import pytest

import quadflow.pipeline as pipeline
from quadflow.flight import Flight, FlightMeta
from quadflow.identify.base import FitStatus, StatesKind, make_result
from quadflow.model import QuadModel
from quadflow.params import TABLE1


def _flight(n: int = 400) -> Flight:
    m = QuadModel()
    th = TABLE1.groups()
    rng = np.random.default_rng(0)
    U = m.hover_command(th) + 0.02 * np.sin(np.arange(n)[:, None] * 0.05 * (1 + np.arange(4)[None, :]))
    U = np.clip(U + 0.002 * rng.standard_normal(U.shape), 0, 1)
    S = m.simulate(np.zeros(12), U[:-1], 0.01, th)
    return Flight(np.arange(n) * 0.01, U, S, None, FlightMeta(mission="test"))


def test_make_result_carries_the_model_from_the_config_or_as_given():
    f = _flight(50)
    th = TABLE1.groups()
    r = make_result("x", f, th, None, np.zeros((50, 12)), known={}, status="converged", message="",
                    config={"small_angle": True})
    assert r.model is not None and r.model.small_angle and r.model.layout == f.meta.layout
    assert r.status is FitStatus.CONVERGED and r.states_kind is StatesKind.RECONSTRUCTION
    given = QuadModel(layout=f.meta.layout, small_angle=False, gravity=9.8)
    r2 = make_result("x", f, th, None, np.zeros((50, 12)), known={}, status="converged", message="",
                     config={"small_angle": True}, model=given)
    assert r2.model is given and r2.gravity == 9.8  # the identifier's own model wins over its config
    assert r2.to_dict()["model"] == {"layout": f.meta.layout.name, "small_angle": False, "gravity": 9.8}
    with pytest.raises(ValueError, match="layout"):
        from quadflow.params import get_layout

        make_result("x", f, th, None, np.zeros((50, 12)), known={}, status="converged", message="",
                    model=QuadModel(layout=get_layout("px4_quad_x")))


def test_pipeline_free_runs_the_model_the_result_carries(monkeypatch):
    """The free run uses ``result.model``, not a model rebuilt from the config (which says nothing here)."""
    flight = _flight()
    small = QuadModel(layout=flight.meta.layout, small_angle=True)

    def fake_fit(train, method, *, known=None, config=None):
        th = TABLE1.groups()
        return make_result(method, train, th, np.diag((1e-3 * th) ** 2), train.states.to_numpy(), known={},
                           status="converged", message="canned", config={}, model=small)

    used = []
    real = pipeline.free_run_prediction

    def spy(model, *a, **kw):
        used.append(model)
        return real(model, *a, **kw)

    monkeypatch.setattr(pipeline, "fit_method", fake_fit)
    monkeypatch.setattr(pipeline, "free_run_prediction", spy)
    rep = pipeline.identify_flight(flight, methods=["lsq"], holdout=0.2)
    assert used == [small] and used[0].small_angle
    assert "lsq" in rep.free_run


def test_report_folder_holds_its_html_page(tmp_path):
    flight = _flight()
    rep = pipeline.identify_flight(flight, methods=["lsq"], holdout=0.2)
    where = pipeline.write_mission(rep, tmp_path / "rep", figures=False, html_links=[("summary", "../index.html")])
    page = (where / pipeline.MISSION_PAGE).read_text()
    assert "<h1>Mission:" in page and 'href="../index.html"' in page and 'href="report.json"' in page
    assert pipeline.MISSION_PAGE in json.loads((where / "quadflow-manifest.json").read_text())["files"]
    assert not list(tmp_path.glob("*.html"))  # nothing beside the folder


def test_mission_page_lists_each_note_once():
    """A note the flight carries and the mission repeats (e.g. a reader's "no positions" note) appears once."""
    import dataclasses

    from quadflow.html import mission_html

    flight = _flight()
    rep = pipeline.identify_flight(flight, methods=["lsq"], holdout=0.2)
    rep = dataclasses.replace(rep, notes=(*rep.notes, "a note said twice", "a note said twice"))
    page = mission_html(rep)
    assert page.count("a note said twice") == 1
