"""Identifiability bookkeeping shared by every identifier."""

from __future__ import annotations

import json

import numpy as np
import pytest

from quadflow.errors import ConfigError
from quadflow.flight import Flight, FlightMeta
from quadflow.identify.base import Prior, determined, make_result, physical_from_groups
from quadflow.model import QuadModel
from quadflow.params import PARAM_NAMES, TABLE1


def _flight() -> Flight:
    m = QuadModel()
    th = TABLE1.groups()
    n = 50
    U = np.full((n, 4), m.hover_command(th))
    S = m.simulate(np.zeros(12), U[:-1], 0.01, th)
    return Flight(np.arange(n) * 0.01, U, S, None, FlightMeta(true_params=TABLE1))


@pytest.mark.parametrize("known,expected", [
    ({}, set()),
    ({"m"}, {"m", "b"}),
    ({"d"}, {"d"}),
    ({"m", "d"}, set(PARAM_NAMES)),
    ({"b", "Jx"}, set(PARAM_NAMES)),
    ({"Jx"}, {"Jx", "Jy", "Jz", "k"}),
])
def test_determined_follows_scaling_symmetries(known, expected):
    det = determined(known)
    assert {p for p, v in det.items() if v} == expected | set(known)


def test_physical_from_groups_with_anchors_recovers_truth():
    th = TABLE1.groups()
    vals, stds = physical_from_groups(th, np.diag((0.01 * th) ** 2), {"m": 0.65, "d": 0.165})
    for p in PARAM_NAMES:
        assert vals[p] == pytest.approx(getattr(TABLE1, p), rel=1e-12)
    assert stds["m"] == 0.0 and stds["b"] == pytest.approx(0.035, rel=1e-9)  # b = (b/m) m: 1 % of b


def test_unidentifiable_quantities_never_get_numbers():
    th = TABLE1.groups()
    r = make_result("x", _flight(), th, np.diag((0.01 * th) ** 2), np.zeros((50, 12)), known={},
                    status="converged", message="")
    for p in PARAM_NAMES:
        e = r.params[p]
        assert e.value is None and e.std is None and e.ci95 is None and e.status == "unidentifiable"
        assert "anchor" in e.note or "m and d" in e.note
    d = json.loads(json.dumps(r.to_dict()))
    assert all(v["value"] is None for v in d["params"].values())
    assert d["derived"]["hover_command"]["value"] == pytest.approx(QuadModel().hover_command(th))


def test_poorly_determined_group_is_withheld():
    th = TABLE1.groups()
    cov = np.diag((0.01 * th) ** 2)
    cov[4, 4] = (0.9 * th[4]) ** 2  # Jz/Jx with 90 % std
    r = make_result("x", _flight(), th, cov, np.zeros((50, 12)), known={"m": 0.65, "d": 0.165},
                    status="converged", message="")
    assert r.groups["Jz_over_Jx"].value is None and r.groups["Jz_over_Jx"].status == "not determined"
    assert r.params["Jz"].value is None and r.params["k"].value is None
    assert r.params["Jx"].value == pytest.approx(0.03)


def test_weak_flag_and_warning():
    th = TABLE1.groups()
    cov = np.diag((0.01 * th) ** 2)
    cov[4, 4] = (0.2 * th[4]) ** 2
    r = make_result("x", _flight(), th, cov, np.zeros((50, 12)), known={}, status="converged", message="")
    assert r.groups["Jz_over_Jx"].status == "weak"
    assert any("Jz_over_Jx" in w for w in r.warnings)


def test_prior_validation():
    with pytest.raises(ConfigError, match="mass"):
        Prior.build({"mass": 1.0}, None, None)
    with pytest.raises(ConfigError, match="outside its bounds"):
        Prior.build({"m": 5.0}, {"m": (0.1, 2.0)}, None)
    with pytest.raises(ConfigError, match="contradicts"):
        Prior.build({"m": 1.0}, None, {"m": 2.0})
    with pytest.raises(ConfigError, match="> 0"):
        Prior.build({"d": -0.1}, None, None)
    p = Prior.build({"m": 0.65}, {"b_over_m": (1.0, 10.0)}, {"b_over_m": 5.0})
    assert p.known == {"m": 0.65}


def test_no_uncertainty_is_never_labelled_identified():
    th = TABLE1.groups()
    r = make_result("x", _flight(), th, None, np.zeros((50, 12)), known={}, status="converged", message="")
    assert r.groups["b_over_m"].status == "no uncertainty" and r.groups["b_over_m"].value is not None
    assert r.groups["Jz_over_Jx"].value is None  # weak by nature: withheld without an uncertainty
    assert all(e.status != "identified" for e in r.estimates().values())


def test_inconsistent_anchors_are_flagged():
    th = TABLE1.groups().copy()
    th[0] *= 1.2  # the data say b/m is 20 % higher than the anchors m, b imply
    r = make_result("x", _flight(), th, np.diag((0.001 * th) ** 2), np.zeros((50, 12)),
                    known={"m": 0.65, "d": 0.165, "b": 3.5}, status="converged", message="")
    assert any("inconsistent" in w and "b_over_m" in w for w in r.warnings)
    ok = make_result("x", _flight(), TABLE1.groups(), np.diag((0.001 * TABLE1.groups()) ** 2), np.zeros((50, 12)),
                     known={"m": 0.65, "d": 0.165, "b": 3.5}, status="converged", message="")
    assert not any("inconsistent" in w for w in ok.warnings)


def test_prior_rejects_malformed_bounds():
    with pytest.raises(ConfigError, match="pair"):
        Prior.build(None, {"m": 1.0}, None)
    with pytest.raises(ConfigError, match="bounds for m"):
        Prior.build(None, {"m": ("a", 2.0)}, None)
    with pytest.raises(ConfigError, match="must be a number"):
        Prior.build({"m": True}, None, None)
