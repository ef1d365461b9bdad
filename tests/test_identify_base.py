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
    with pytest.raises(ConfigError, match="known m must be a finite number"):
        Prior.build({"m": True}, None, None)  # a bool is not a number


# ------------------------------------------------------------------ statuses, truth, cross-check
from quadflow.identify.base import (  # noqa: E402
    RELIABLE_STATUSES,
    EstimateStatus,
    FitStatus,
    cross_check,
    saturation_fraction,
)


def _res(method: str, theta: np.ndarray, rel_sd: float, status: str = "converged", known=None):
    cov = np.diag((rel_sd * theta) ** 2)
    return make_result(method, _flight(), theta, cov, np.zeros((50, 12)), known=known or {}, status=status,
                       message="test fit")


def test_status_is_typed_and_compares_with_strings():
    r = _res("lsq", TABLE1.groups(), 0.01)
    assert r.status is FitStatus.CONVERGED and r.status == "converged" and r.converged
    assert r.groups["b_over_m"].status is EstimateStatus.IDENTIFIED
    assert json.loads(json.dumps(r.to_dict()))["status"] == "converged"
    with pytest.raises(ValueError, match="bad status"):
        _res("lsq", TABLE1.groups(), 0.01, status="nearly")


def test_not_converged_fit_labels_nothing_identified():
    r = _res("pinn", TABLE1.groups(), 0.001, status="not_converged", known={"m": 0.65, "d": 0.165})
    labels = {e.status for e in r.estimates().values()}
    assert EstimateStatus.IDENTIFIED not in labels and EstimateStatus.WEAK not in labels
    assert r.groups["db_over_Jx"].status is EstimateStatus.UNRELIABLE
    assert r.groups["db_over_Jx"].value is not None  # shown, labelled
    assert "did not converge" in r.groups["db_over_Jx"].note
    assert r.params["m"].status is EstimateStatus.KNOWN  # anchors stay what they are
    assert not any(e.status in RELIABLE_STATUSES - {EstimateStatus.KNOWN} for e in r.estimates().values())


def test_make_result_never_reads_the_truth():
    f = _flight()
    th = TABLE1.groups() * 1.02
    a = make_result("lsq", f, th, np.diag((0.01 * th) ** 2), np.zeros((50, 12)), known={}, status="converged",
                    message="")
    other = TABLE1.replace(m=2.0, Jx=0.5)
    b = make_result("lsq", f.with_meta(true_params=other), th, np.diag((0.01 * th) ** 2), np.zeros((50, 12)),
                    known={}, status="converged", message="")
    assert all(e.truth is None for e in a.estimates().values())
    assert {k: (e.value, e.std, e.status) for k, e in a.estimates().items()} == \
        {k: (e.value, e.std, e.status) for k, e in b.estimates().items()}
    scored = a.with_truth(TABLE1)
    assert scored.groups["b_over_m"].rel_error == pytest.approx(0.02)
    assert scored.derived["hover_thrust"].truth == pytest.approx(0.65 * 9.81 / (4 * 3.5))


def test_cross_check_flags_disagreeing_methods():
    th = TABLE1.groups()
    far = th.copy()
    far[1] *= 1.10  # d*b/Jx 10 % off, sigmas 1 %: ~7 combined sigma
    rs = {"lsq": _res("lsq", th, 0.01, known={"m": 0.65, "d": 0.165}),
          "ekf": _res("ekf", far, 0.01, known={"m": 0.65, "d": 0.165})}
    out, notes = cross_check(rs)
    assert len(notes) == 1 and "db_over_Jx" in notes[0] and "lsq" in notes[0] and "ekf" in notes[0]
    for m in out:
        assert out[m].groups["db_over_Jx"].status is EstimateStatus.DISAGREE
        assert out[m].params["Jx"].status is EstimateStatus.DISAGREE  # derived from the disputed group
        assert out[m].groups["b_over_m"].status is EstimateStatus.IDENTIFIED
    # agreement within the combined sigma: nothing relabelled
    close = th.copy()
    close[1] *= 1.02
    out, notes = cross_check({"lsq": _res("lsq", th, 0.01), "ekf": _res("ekf", close, 0.01)})
    assert notes == [] and out["ekf"].groups["db_over_Jx"].status is EstimateStatus.IDENTIFIED
    # a method that did not converge takes no part
    out, notes = cross_check({"lsq": _res("lsq", th, 0.01), "pinn": _res("pinn", far, 0.01, "not_converged")})
    assert notes == [] and out["lsq"].groups["db_over_Jx"].status is EstimateStatus.IDENTIFIED


def test_saturation_fraction_counts_rows_at_the_limits():
    U = np.full((100, 4), 0.5)
    U[:7, 2] = 1.0
    U[10:13, 0] = 0.0
    assert saturation_fraction(U) == pytest.approx(0.10)
