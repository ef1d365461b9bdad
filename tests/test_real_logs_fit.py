"""Real-log behaviour of the identifiers: non-positive groups withheld (not a failed fit), the EKF's noise search
leaving a divergent start, the drift check of b within a flight, the hover reference of a learning autopilot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from quadflow.flight import Flight
from quadflow.identify import fit, lsq
from quadflow.identify.base import EstimateStatus, FitStatus, cross_check
from quadflow.identify.lsq.groups import nonpositive_groups

LOGS = Path(__file__).resolve().parents[2] / "shared" / "logs"


@pytest.fixture(scope="module")
def paper_flights():
    from quadflow.sources import cosim

    return [cosim.fly("paper", seed=s) for s in range(4)]


def _ramp(f: Flight, drop: float) -> Flight:
    """The flight as a vehicle whose b falls linearly by ``drop`` would log it: F = b0 u^2 = b(t) u_rec^2."""
    s = 1.0 - drop * (f.t - f.t[0]) / (f.t[-1] - f.t[0])
    return Flight(f.t, f.U / np.sqrt(s)[:, None], f.states, f.measurements, f.meta, streams=f.streams)


def test_drift_check_fires_on_a_ramp_of_b_and_not_on_a_constant_b(paper_flights):
    zs = []
    for f in paper_flights:
        d = lsq.fit(f).diagnostics["drift"]
        zs.append(d["z"])
        assert not d["fires"], d["text"]
    assert max(abs(z) for z in zs) < 2.5, zs
    r = lsq.fit(_ramp(paper_flights[0], 0.02))
    d = r.diagnostics["drift"]
    assert d["fires"] and d["relative_change"] < 0, d["text"]
    assert r.groups["b_over_m"].status == EstimateStatus.IDENTIFIED  # the fit itself is unchanged ...
    out, notes = cross_check({"lsq": r})
    assert out["lsq"].groups["b_over_m"].status == EstimateStatus.WEAK  # ... the cross-check downgrades it
    assert "b drifts" in out["lsq"].groups["b_over_m"].note and any("b drifts" in n for n in notes)
    const, notes0 = cross_check({"lsq": lsq.fit(paper_flights[1])})
    assert const["lsq"].groups["b_over_m"].status == EstimateStatus.IDENTIFIED and not notes0


def test_nonpositive_groups_are_classified():
    beta = np.array([5.0, -0.1, -1.0, 0.3, 0, 0, 0])
    cov = np.diag([0.01, 0.1, 0.1, 0.01, 1, 1, 1]) ** 2
    w = nonpositive_groups(beta, cov, set(), "x")
    assert set(w) == {"db_over_Jx", "db_over_Jy"}
    assert not w["db_over_Jx"]["impossible"] and w["db_over_Jy"]["impossible"]
    assert "physically impossible" in w["db_over_Jy"]["note"]
    assert nonpositive_groups(beta, cov, {"db_over_Jx", "db_over_Jy"}, "x") == {}


def test_a_mirrored_motor_order_withholds_the_torque_group_and_keeps_b_over_m(paper_flights):
    f = paper_flights[0]
    xy = np.asarray(f.meta.layout.xy)
    # the motor that sits at (x, -y) of each: roll torques flip sign, thrust unchanged
    perm = [int(np.argmin(np.hypot(xy[:, 0] - x, xy[:, 1] + y))) for x, y in xy]
    g = Flight(f.t, f.U[:, perm], f.states, f.measurements, f.meta, streams=f.streams)
    r = lsq.fit(g)
    assert r.status != FitStatus.FAILED, r.message
    assert r.groups["db_over_Jx"].status == EstimateStatus.IMPOSSIBLE and r.groups["db_over_Jx"].value is None
    assert "withheld" in r.message and "db_over_Jx" in r.message
    assert r.groups["b_over_m"].status == EstimateStatus.IDENTIFIED
    assert not np.isfinite(r.theta[1])  # no number for a caller to mistake for an estimate
    assert r.states.drop(columns="t").isna().all().all()  # no free run with a placeholder


@pytest.mark.skipif(not (LOGS / "esc_status_log.ulg").exists(), reason="shared real logs not present")
def test_ekf_noise_search_leaves_a_divergent_start_on_a_real_ulog():
    from quadflow.pipeline import load_source

    f = load_source(LOGS / "esc_status_log.ulg")[0]
    train = f.slice(f.t[0], f.t[0] + 0.8 * f.duration)
    r = fit(train, "ekf")
    q = r.diagnostics["process_noise"]
    assert q["diverged_at_lower_bounds"] and q["restart_decades"] is not None
    assert r.status != FitStatus.FAILED, r.message  # it was: diverged at 4.9 s from the lowest process noise
    assert any("noise search restarted" in w for w in r.warnings)


def test_learned_hover_parameter_is_named_as_the_value_stored_before_the_flight():
    from quadflow.autopilots.ardupilot import ardupilot_references

    assert ardupilot_references({"MOT_THST_HOVER": 0.4, "MOT_HOVER_LEARN": 2}) == {"MOT_THST_HOVER_at_boot": 0.4}
    assert ardupilot_references({"MOT_THST_HOVER": 0.4, "MOT_HOVER_LEARN": 0}) == {"MOT_THST_HOVER": 0.4}
    assert ardupilot_references({"MOT_THST_HOVER": 0.4}) == {"MOT_THST_HOVER": 0.4}
