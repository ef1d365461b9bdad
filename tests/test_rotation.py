"""Rotational identification from native-rate log streams (issue 10): simulated log, real log, streams I/O."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from quadflow.control import Excitation
from quadflow.errors import FlightError
from quadflow.flight import Flight, Stream
from quadflow.identify import fit
from quadflow.identify.base import EstimateStatus, FitStatus
from quadflow.params import ARDUPILOT_QUAD_X
from quadflow.sources.cosim import PythonPlant, fly
from quadflow.sources.logs import read_log
from quadflow.writers import write_dataflash

LOGS = Path(__file__).resolve().parents[2] / "shared" / "logs"
LAG, DELAY_STEPS, DT = 0.03, 4, 0.005


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    fl = fly("paper", plant=PythonPlant(motor_lag=LAG, delay_steps=DELAY_STEPS), layout=ARDUPILOT_QUAD_X, dt=DT,
             duration=40.0, excitation=Excitation(amplitude=0.02, f_min=0.3, f_max=8.0, t_start=1.0, seed=1))
    p = tmp_path_factory.mktemp("rot") / "sim.bin"
    # realistic rates: IMU 200 Hz, motors / attitude 50 Hz, position and CTUN 10 Hz
    write_dataflash(fl, p, message_rates={"RCOU": 50, "ATT": 50, "RATE": 50, "XKF1": 10, "POS": 10, "CTUN": 10})
    return fl.meta.true_params.groups(), read_log(p, min_segment=5)[0]


def test_streams_native_rate_and_roundtrip(sim_log, tmp_path):
    _, f = sim_log
    st = f.streams
    assert round(st["gyro"].median_rate()) == 200 and round(st["motors"].median_rate()) == 50
    assert f.meta.sample_rate == 50
    g = Flight.load(f.save(tmp_path / "f.npz"))
    assert set(g.streams) == set(st)
    for k in st:
        np.testing.assert_array_equal(g.streams[k].t, st[k].t)
        np.testing.assert_array_equal(g.streams[k].v, st[k].v)
        assert g.streams[k].names == st[k].names and g.streams[k].unit == st[k].unit
    s = f.slice(5.0, 10.0)
    assert s.streams["gyro"].t[0] >= -1e-9 and s.streams["gyro"].t[-1] <= 5.0 + 1e-9
    with pytest.raises(FlightError):
        Stream(np.array([0.0, 0.0]), np.zeros((2, 1)), ("a",))


def test_simulated_log_recovery(sim_log):
    truth, f = sim_log
    r = fit(f, "rotation")
    assert r.status == FitStatus.CONVERGED
    d = r.diagnostics
    for i, g, tol in ((0, "b_over_m", 0.02), (1, "db_over_Jx", 0.05), (2, "db_over_Jy", 0.05),
                      (3, "k_over_Jz", 0.10)):
        e = r.groups[g]
        assert e.status == EstimateStatus.IDENTIFIED, (g, e)
        assert abs(e.value / truth[i] - 1) < tol, (g, e.value, truth[i])
    assert abs(d["lag_s"] / LAG - 1) <= 0.2
    eff_delay = DELAY_STEPS * DT + DT / 2  # the plant holds each command over its step
    assert abs(d["delay_s"] / eff_delay - 1) <= 0.2
    assert d["prediction"]["0.1s"]["ratio_roll_pitch"] > 10


@pytest.fixture(scope="module")
def sim_slow_log(tmp_path_factory):
    """Realistic rates: RCOU 10 Hz, mixer inputs and rates (RATE) 50 Hz, IMU 200 Hz; gyro noise on the rates."""
    fl = fly("paper", plant=PythonPlant(motor_lag=0.04, delay_steps=4), layout=ARDUPILOT_QUAD_X, dt=DT,
             duration=40.0, noise={"w1": 0.02, "w2": 0.02, "w3": 0.02}, seed=3,
             excitation=Excitation(amplitude=0.02, f_min=0.3, f_max=8.0, t_start=1.0, seed=3))
    p = tmp_path_factory.mktemp("rot") / "slow.bin"
    write_dataflash(fl, p, values="measured", message_rates={"RCOU": 10, "RATE": 50, "ATT": 50, "IMU": 200,
                                                             "XKF1": 10, "POS": 10, "CTUN": 10})
    return fl.meta.true_params.groups(), read_log(p, min_segment=5)[0]


def test_mixer_reconstruction_at_realistic_rates(sim_slow_log):
    truth, f = sim_slow_log
    assert round(f.streams["mixer"].median_rate()) == 50 and round(f.streams["motors"].median_rate()) == 10
    r = fit(f, "rotation", config={"gyro": "rates"})
    d = r.diagnostics
    mc = d["mixer_check"]
    assert mc["used"] and min(mc["r2"]) > 0.99, mc  # the writer's mixer inputs reproduce RCOU (PWM rounding only)
    assert d["command_source"].startswith("mixer") and d["grid_rate_hz"] == pytest.approx(50, rel=0.02)
    for i, g, tol in ((1, "db_over_Jx", 0.05), (2, "db_over_Jy", 0.05), (3, "k_over_Jz", 0.10)):
        e = r.groups[g]
        assert abs(e.value / truth[i] - 1) < tol, (g, e.value, truth[i])
    assert min(d["prediction"]["0.1s"]["ratio"][:2]) > 2


def test_sigma_covers_error_at_realistic_rates(sim_slow_log):
    truth, f = sim_slow_log
    r = fit(f, "rotation", config={"gyro": "rates"})
    d = r.diagnostics
    fitld = d["lag_delay_fit"]
    assert abs(d["lag_s"] / 0.04 - 1) <= 0.2 and abs(d["delay_s"] / (4 * DT + DT / 2) - 1) <= 0.2, fitld
    assert abs(d["lag_s"] - 0.04) < 4 * fitld["lag_std_s"] + 1e-3, fitld
    for i, g in ((1, "db_over_Jx"), (2, "db_over_Jy")):
        e = r.groups[g]
        assert abs(e.value - truth[i]) < 3 * e.std, (g, e.value, e.std, truth[i])
        assert e.std < 0.05 * truth[i], (g, e.std)  # the joint sigma is not inflated into meaninglessness


def test_output_error_refinement_recovers_truth(sim_slow_log):
    """The output-error stage (rotation.output_error: multiple shooting on the rates from the equation-error
    estimate), run in report mode so that it is scored whatever the choice rule says: converged, every sigma positive
    and finite, the gains, lag and delay within 3 sigma of the truth; report mode leaves the result to the equation
    error, and the default (auto) reports the stage the rule chose, saying so in the message."""
    truth, f = sim_slow_log
    r = fit(f, "rotation", config={"gyro": "rates", "output_error": "report"})
    oe = r.diagnostics["output_error"]
    assert not oe["used"] and "reported only" in oe["rule"], oe.get("rule")
    est = oe["estimate"]
    assert est["converged"], est["message"]
    for i, ax in enumerate(("roll", "pitch", "yaw")):
        a = est["axes"][ax]
        assert np.isfinite(a["std"]) and 0 < a["std"] < 0.05 * truth[i + 1], (ax, a)
        assert abs(a["value"] - truth[i + 1]) < 3 * a["std"], (ax, a["value"], a["std"], truth[i + 1])
    for q, true in (("lag", 0.04), ("delay", 4 * DT + DT / 2)):
        sd = est[f"{q}_std_s"]
        assert np.isfinite(sd) and sd > 0 and abs(est[f"{q}_s"] - true) < 3 * sd, (q, est[f"{q}_s"], sd, true)
    r_off = fit(f, "rotation", config={"gyro": "rates", "output_error": "off"})
    assert r_off.groups["db_over_Jx"].value == r.groups["db_over_Jx"].value
    assert r_off.diagnostics["output_error"]["reason"] == "output_error='off'"
    r_auto = fit(f, "rotation", config={"gyro": "rates"})
    used = r_auto.diagnostics["output_error"]["used"]
    ref = est["axes"]["roll"]["value"] if used else r_off.groups["db_over_Jx"].value
    assert r_auto.groups["db_over_Jx"].value == pytest.approx(ref, rel=1e-12)
    assert r_auto.message.startswith("output error" if used else "equation error") and "score" in r_auto.message


def test_spectral_sigma_matches_the_spread_of_differentiated_noise():
    """The torque gains' sigma (regression._spectral_cov): a low-frequency regressor (0.35-0.8 Hz, as the yaw
    commands) against differentiated band-passed white noise (the gyro noise in the equation). Over 300 noise draws
    the estimate's spread is matched within 15 %; Newey-West with its bandwidth rule overstates it (the scores'
    spectrum dips at zero frequency), which is why the fit does not use it there."""
    from scipy import signal

    from quadflow.identify.rotation.regression import _hac_cov, _spectral_cov, _spectral_nper

    fs, n, pad = 50.0, 1400, 100
    rng = np.random.default_rng(7)
    sos = signal.butter(2, [0.3, 3.75], btype="bandpass", fs=fs, output="sos")
    tt = np.arange(n + 2 * pad) / fs
    x = signal.sosfiltfilt(sos, sum(np.sin(2 * np.pi * f * tt + rng.uniform(0, 2 * np.pi))
                                    for f in (0.35, 0.5, 0.65, 0.8)))[pad:-pad]
    nper = _spectral_nper(n, fs, 0.3)
    est, spec, hac = [], [], []
    for k in range(300):
        e = np.gradient(signal.sosfiltfilt(sos, rng.normal(0.0, 0.02, n + 2 * pad)), 1.0 / fs)[pad:-pad]
        y = 2.0 * x + e
        th = float(x @ y / (x @ x))
        est.append(th)
        if k < 60:
            spec.append(float(np.sqrt(_spectral_cov(x[:, None], y - th * x, nper)[0, 0])))
            hac.append(float(np.sqrt(_hac_cov(x[:, None], y - th * x, 250)[0][0, 0])))
    sd = float(np.std(est, ddof=1))
    assert abs(np.mean(spec) / sd - 1) < 0.15, (np.mean(spec), sd)
    assert np.mean(hac) / sd > 1.3, (np.mean(hac), sd)  # the case discriminates


def test_gate_withholds_unexcited_flight(tmp_path):
    """Hover without excitation: the commands barely move, so no torque group may be called identified."""
    fl = fly("hover_steps", plant=PythonPlant(motor_lag=0.03, delay_steps=4), layout=ARDUPILOT_QUAD_X, dt=DT,
             duration=30.0, noise={"w1": 0.02, "w2": 0.02, "w3": 0.02}, seed=5)
    p = tmp_path / "hover.bin"
    write_dataflash(fl, p, values="measured", message_rates={"RCOU": 10, "RATE": 50, "ATT": 50, "IMU": 200,
                                                             "XKF1": 10, "POS": 10, "CTUN": 10})
    f = read_log(p, min_segment=5)[0]
    r = fit(f, "rotation", config={"gyro": "rates"})
    for g in ("db_over_Jx", "db_over_Jy"):
        e = r.groups[g]
        assert e.status != EstimateStatus.IDENTIFIED, (g, e)
        assert "prediction" in e.note and "hold-out itself" in e.note, e.note


def test_consistency_flags_disagreement():
    from quadflow.identify.rotation import consistency

    rows = [{"label": "a", "groups": {"db_over_Jx": {"value": 10.0, "std": 0.5, "status": "identified"}}},
            {"label": "b", "groups": {"db_over_Jx": {"value": 10.4, "std": 0.5, "status": "identified"}}},
            {"label": "c", "groups": {"db_over_Jx": {"value": 14.0, "std": 0.5, "status": "unreliable"}}}]
    c = consistency(rows, groups=("db_over_Jx",))["groups"]["db_over_Jx"]
    assert c["identified"]["consistent"] and c["identified"]["n"] == 2
    assert not c["all"]["consistent"]
    assert {frozenset((p["a"], p["b"])) for p in c["all"]["disagree"]} == {frozenset("ac"), frozenset("bc")}


@pytest.mark.skipif(not (LOGS / "log171.bin").is_file(), reason="shared logs not present")
def test_log171_prediction_gate_is_honest():
    f = read_log(LOGS / "log171.bin")[0]
    r = fit(f, "rotation")
    d = r.diagnostics
    assert d["grid_rate_hz"] == pytest.approx(50, rel=0.05)
    p = d["prediction"]["smoothed"]["0.1s"]  # the gate's target (RotationConfig.prediction_target)
    assert p["starts"] > 1000 and d["prediction"]["0.1s"]["starts"] == p["starts"]
    for i, g in enumerate(("db_over_Jx", "db_over_Jy", "k_over_Jz")):
        e = r.groups[g]
        if p["ratio"][i] < r.config["min_prediction_gain"]:
            assert e.status == EstimateStatus.UNRELIABLE and "prediction" in e.note, (g, e)
        else:
            assert e.status in (EstimateStatus.IDENTIFIED, EstimateStatus.WEAK), (g, e)
    assert d["b_over_m"]["std"] > 0 and np.isfinite(d["b_over_m"]["value"])


def test_pipeline_reports_no_state_indices_for_rotation(sim_log):
    """The rotational estimator reconstructs no states: the mission has no index table for it and no failure
    (it used to fail the mission with "y_ref holds NaN"), and says why in a note."""
    from quadflow.pipeline import identify_flight

    _, f = sim_log
    rep = identify_flight(f.slice(0.0, 20.0), methods=("rotation",))
    assert "rotation" in rep.results and not rep.failures, rep.failures
    assert "rotation" not in rep.indices
    assert any("rotation: no states (the rotational estimator" in n for n in rep.notes)
