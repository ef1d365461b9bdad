"""Identifiers never read the truth (issue 7, item 1).

A simulated Flight carries its true parameters and true states for scoring only. Scrambling them must leave every
estimate, sigma and status unchanged; anchors come only from ``known=``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import quadflow
from quadflow.flight import Flight
from quadflow.identify import fit
from quadflow.params import QuadParams
from quadflow.pipeline import identify_flight
from quadflow.sources.cosim import fly

PKG = Path(quadflow.__file__).resolve().parent
SCRAMBLED = QuadParams(m=1.7, d=0.31, Jx=0.2, Jy=0.11, Jz=0.09, b=9.0, k=0.3)


@pytest.fixture(scope="module")
def flight() -> Flight:
    return fly("paper", duration=6.0, seed=3)


def _scramble(f: Flight, rng: np.random.Generator) -> Flight:
    """The same data with other true parameters and garbage true states in every column not measured."""
    states = f.states.copy()
    states.loc[:, :] = rng.normal(size=states.shape)
    return Flight(f.t, f.inputs, states, f.measurements, f.meta.__class__(**{
        **{k: getattr(f.meta, k) for k in f.meta.__dataclass_fields__}, "true_params": SCRAMBLED}))


def _table(r) -> dict:
    return {k: (e.value, e.std, str(e.status)) for k, e in r.estimates().items()}


def test_identifier_modules_never_mention_the_truth():
    """No identifier (or the noise estimator they use) reads ``true_params`` or the states of a simulation."""
    for path in list((PKG / "identify").glob("*.py")) + [PKG / "numerics.py"]:
        tree = ast.parse(path.read_text(encoding="utf-8"))
        names = {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
        assert "true_params" not in names, f"{path.name} reads true_params"


@pytest.mark.parametrize("method", ["lsq", "ekf"])
def test_scrambled_truth_gives_identical_estimates(flight, method):
    rng = np.random.default_rng(0)
    known = {"m": 0.65, "d": 0.165} if method == "ekf" else None
    a = fit(flight, method, known=known)
    b = fit(_scramble(flight, rng), method, known=known)
    assert a.status == b.status
    np.testing.assert_array_equal(a.theta, b.theta)
    assert _table(a) == _table(b)
    pd.testing.assert_frame_equal(a.states, b.states)


def test_pipeline_attaches_truth_for_scoring_only(flight):
    rep = identify_flight(flight, methods=["lsq"], holdout=0.0)
    r = rep.results["lsq"]
    assert r.groups["b_over_m"].truth == pytest.approx(flight.meta.true_params.groups()[0])
    rep2 = identify_flight(_scramble(flight, np.random.default_rng(1)), methods=["lsq"], holdout=0.0)
    r2 = rep2.results["lsq"]
    assert r2.groups["b_over_m"].truth == pytest.approx(SCRAMBLED.groups()[0])
    assert r2.groups["b_over_m"].value == r.groups["b_over_m"].value


def test_anchors_only_from_the_caller(flight):
    """Told nothing, no physical parameter is reported from a simulation (its truth is not an anchor)."""
    rep = identify_flight(flight, methods=["lsq"], holdout=0.0)
    assert all(e.value is None for e in rep.results["lsq"].params.values())
    rep = identify_flight(flight, methods=["lsq"], holdout=0.0, known={"m": 0.65, "d": 0.165})
    assert rep.results["lsq"].params["Jx"].value is not None
    assert any("anchors given by the caller" in n for n in rep.notes)
