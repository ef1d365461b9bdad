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


def test_ekf_and_pinn_start_withheld_groups_from_the_log_not_table1(paper_flights, monkeypatch):
    """Least squares withholds db_over_Jx (mirrored motor order: physically impossible, so its other torque groups
    are unreliable and NaN too): the EKF and the PINN keep its b/m as their start and start the torque groups from
    the log with a one-decade prior; Table 1 is never read."""
    import math

    from quadflow.identify.base import Prior
    from quadflow.identify.ekf import problem
    from quadflow.identify.pinn import data as pinn_data
    from quadflow.identify.pinn.config import PINNConfig
    from quadflow.model import QuadModel
    from quadflow.params import GROUP_NAMES

    f = paper_flights[0]
    xy = np.asarray(f.meta.layout.xy)
    perm = [int(np.argmin(np.hypot(xy[:, 0] - x, xy[:, 1] + y))) for x, y in xy]
    g = Flight(f.t, f.U[:, perm], f.states, f.measurements, f.meta, streams=f.streams)
    rl = lsq.fit(g)
    th_l = np.asarray(rl.theta, dtype=float)
    assert rl.groups["db_over_Jx"].status == "physically impossible"
    assert rl.groups["db_over_Jy"].status == "unreliable" and rl.groups["k_over_Jz"].status == "unreliable"
    assert np.isfinite(th_l[0]) and not np.any(np.isfinite(th_l[1:4]))

    def no_table1(*a, **k):
        raise AssertionError("Table 1 / the nominal guess was read")

    monkeypatch.setattr(problem, "_nominal_groups", no_table1)
    monkeypatch.setattr(pinn_data, "nominal_theta", no_table1)
    pb = problem.build_problem(g)
    start = np.exp(pb.x0[12:])
    src = {n: s.source for n, s in pb.initial_groups.items()}
    assert src == {"b_over_m": "lsq", "db_over_Jx": "log", "db_over_Jy": "log", "k_over_Jz": "log",
                   "Jz_over_Jx": "log"}, src
    np.testing.assert_allclose(start[0], th_l[0], rtol=1e-12)  # the partial result, as it is
    sd = np.sqrt(np.diag(pb.P0)[12:])
    assert sd[1] == pytest.approx(math.log(10.0)) and sd[0] == pytest.approx(0.3)  # wide only where withheld
    truth = f.meta.true_params.groups()  # the test may read the truth; the start must not have
    assert abs(math.log(start[1] / truth[1])) < math.log(10.0), start  # within its prior's 1 sigma
    assert start[1] != pytest.approx(truth[1], rel=1e-3)  # not Table 1 (= this flight's truth)
    assert "db_over_Jx" in pb.initial_source and "Table 1 not used" in pb.initial_source
    assert any("least squares withheld db_over_Jx" in w for w in pb.warnings)
    warnings: list[str] = []
    th_p, src_p = pinn_data.initial_theta(g, Prior.build(None, None, None), PINNConfig(), QuadModel(), warnings)
    assert np.isclose(th_p[0], th_l[0]) and th_p[1] == pytest.approx(start[1])
    assert "Table 1 not used" in src_p and any("PINN starts them from the log" in w for w in warnings)
    assert list(GROUP_NAMES) == list(pb.initial_groups)


def test_a_log_without_positions_scores_the_angles_and_does_not_fail():
    """A fleet log whose EKF1 positions are all zero (no position source): the EKF runs on the attitude channels; the
    mission scores the channels the log has and skips the free run with a note, instead of failing the mission on
    x/y/z it does not have."""
    from quadflow.pipeline import identify_flight
    from quadflow.sources.logs import read_log

    f = read_log(LOGS / "fleet" / "30-3-2015_73.BIN")[0]
    assert "x" not in f.observed_channels()
    rep = identify_flight(f, methods=("ekf",))
    assert not rep.failures, rep.failures
    assert any("no free-run prediction: the flight has no x" in n for n in rep.notes)
    assert set(rep.indices["ekf"].index) == {"phi", "theta", "psi"}
