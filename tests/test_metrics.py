"""Performance indices (both conventions) and free-run prediction."""

from __future__ import annotations

import numpy as np
import pytest

from quadflow.errors import ConfigError
from quadflow.flight import Flight, FlightMeta
from quadflow.metrics import (
    INDEX_NAMES,
    PAPER_TABLES,
    free_run_prediction,
    indices_from_result_states,
    paper_ratios,
    performance_indices,
)
from quadflow.model import OUTPUT_NAMES, QuadModel
from quadflow.params import TABLE1

DT = 0.01
N = 1500  # 15 s at 100 Hz, the paper's mission
T = np.arange(N) * DT


def test_constant_error_analytic():
    e = 0.02
    ref = np.zeros((N, 2))
    y = ref - e
    ti = performance_indices(T, ref, y, names=["a", "b"])
    tp = performance_indices(T, ref, y, names=["a", "b"], convention="paper")
    sum_t = T.sum()  # = dt N (N - 1) / 2
    for tab, scale in ((ti, DT), (tp, 1.0)):
        assert tab.loc["a", "MAE"] == pytest.approx(e, rel=1e-12)
        assert tab.loc["a", "MSE"] == pytest.approx(e * e, rel=1e-12)
        assert tab.loc["a", "IAE"] == pytest.approx(e * N * scale, rel=1e-12)
        assert tab.loc["a", "ISE"] == pytest.approx(e * e * N * scale, rel=1e-12)
        assert tab.loc["a", "ITAE"] == pytest.approx(e * sum_t * scale, rel=1e-12)
    # integral convention on the rectangle rule: IAE = e T_total with T_total = N dt = 15 s
    assert ti.loc["a", "IAE"] == pytest.approx(e * 15.0, rel=1e-12)
    assert ti.attrs["convention"] == "integral" and tp.attrs["convention"] == "paper"
    assert list(ti.columns) == list(INDEX_NAMES)


def test_conventions_differ_by_dt_exactly(rng):
    ref = rng.normal(size=(N, 6))
    y = ref + rng.normal(size=(N, 6)) * 0.05
    ti = performance_indices(T, ref, y)
    tp = performance_indices(T, ref, y, convention="paper")
    np.testing.assert_allclose(ti[["MAE", "MSE"]], tp[["MAE", "MSE"]], rtol=0, atol=0)
    np.testing.assert_allclose(ti[["ISE", "IAE", "ITAE"]].to_numpy(), DT * tp[["ISE", "IAE", "ITAE"]].to_numpy(),
                               rtol=1e-13)
    assert list(ti.index) == list(OUTPUT_NAMES)


def test_paper_convention_ratios_on_15s_100hz(rng):
    """Paper convention on a 15 s, 100 Hz series: IAE/MAE = ISE/MSE = N = 1500 and ITAE/IAE = the |e|-weighted
    mean time in seconds (7.5 s for a stationary error), as in the paper's Tables 2-7."""
    e = rng.normal(size=N) * 0.05
    tp = performance_indices(T, e, np.zeros(N), names=["x"], convention="paper")
    assert tp.loc["x", "IAE"] / tp.loc["x", "MAE"] == pytest.approx(1500.0, rel=1e-12)
    assert tp.loc["x", "ISE"] / tp.loc["x", "MSE"] == pytest.approx(1500.0, rel=1e-12)
    assert 7.0 < tp.loc["x", "ITAE"] / tp.loc["x", "IAE"] < 8.0
    ti = performance_indices(T, e, np.zeros(N), names=["x"])
    assert ti.loc["x", "IAE"] / ti.loc["x", "MAE"] == pytest.approx(15.0, rel=1e-12)


def test_paper_tables_are_sums_over_samples():
    """The finding documented in quadflow.metrics: IAE/MAE ~ 1500 for all 12 rows of Tables 2-7 (so the paper
    sums over samples) and ITAE/IAE in [7, 9] s (t in seconds, no dt)."""
    r = paper_ratios()
    assert len(r) == 12 == sum(len(v) for v in PAPER_TABLES.values())
    assert r["IAE/MAE"].between(1495, 1510).all()
    assert r["ITAE/IAE"].between(7.0, 9.0).all()
    # ISE/MSE ~ 1500 except in the phi and psi rows, which are inconsistent in the paper itself
    ok = r.loc[[i for i in r.index if not i.startswith(("phi", "psi"))], "ISE/MSE"]
    assert ok.between(1440, 1525).all()


def test_nonfinite_prediction_gives_nan_and_bad_input_raises():
    ref = np.zeros(N)
    y = np.zeros(N)
    y[100] = np.inf
    assert np.isnan(performance_indices(T, ref, y, names=["x"]).loc["x"]).all()
    with pytest.raises(ConfigError, match="convention"):
        performance_indices(T, ref, ref, names=["x"], convention="sum")
    with pytest.raises(ConfigError, match="same shape"):
        performance_indices(T, np.zeros((N, 2)), np.zeros((N, 3)))
    with pytest.raises(ConfigError, match="uniform"):
        performance_indices(np.r_[T[:-1], T[-1] + 1.0], ref, ref, names=["x"])
    with pytest.raises(ConfigError, match="samples"):
        performance_indices(T[:10], ref, ref, names=["x"])
    with pytest.raises(ConfigError, match="y_ref"):
        performance_indices(T, y, ref, names=["x"])


def _flight(seconds: float = 6.0) -> Flight:
    """Open-loop simulated flight with small differential commands (all axes excited), truth states."""
    m = QuadModel()
    th = TABLE1.groups()
    n = int(seconds / DT)
    t = np.arange(n) * DT
    h = m.hover_command(th)
    U = h + 0.01 * np.column_stack([np.sin(3 * t), np.sin(4 * t + 1), np.sin(5 * t + 2), np.sin(6 * t + 3)])
    S = m.simulate(np.array([0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0]), U[:-1], DT, th)
    return Flight(t, U, S, None, FlightMeta(true_params=TABLE1))


def test_free_run_with_true_model_is_exact():
    f = _flight()
    fr = free_run_prediction(QuadModel(), f, TABLE1.groups(), fraction=0.5, horizon_s=1.0)
    assert fr.reference == "states" and fr.horizon_s == 1.0
    assert len(fr.windows) == 3 and fr.t_split == pytest.approx(3.0)
    assert fr.indices.to_numpy().max() < 1e-10  # same model, same integrator: zero error
    assert fr.y_pred.shape == (300, 6) and fr.indices.attrs["horizon_s"] == 1.0


def test_free_run_windows_limit_divergence_of_a_wrong_model():
    """A 5 % wrong roll effectiveness: one long free run drifts much more than re-initialised 0.5 s windows."""
    f = _flight()
    th = TABLE1.groups() * np.array([1.0, 1.05, 1.0, 1.0, 1.0])
    short = free_run_prediction(QuadModel(), f, th, t_split=1.0, horizon_s=0.5)
    long = free_run_prediction(QuadModel(), f, th, t_split=1.0, horizon_s=None)
    assert len(long.windows) == 1
    assert short.indices.loc["y", "IAE"] < 0.5 * long.indices.loc["y", "IAE"]
    assert short.indices.loc["phi", "MAE"] > 0  # the error is seen


def test_free_run_bad_arguments():
    f = _flight(2.0)
    th = TABLE1.groups()
    with pytest.raises(ConfigError, match="not both"):
        free_run_prediction(QuadModel(), f, th, t_split=1.0, fraction=0.5)
    with pytest.raises(ConfigError, match="horizon_s"):
        free_run_prediction(QuadModel(), f, th, horizon_s=-1.0)
    with pytest.raises(ConfigError, match="theta"):
        free_run_prediction(QuadModel(), f, th[:4])
    with pytest.raises(ConfigError, match="fewer than 2"):
        free_run_prediction(QuadModel(), f, th, t_split=5.0)


def test_indices_from_result_states_uses_reference():
    f = _flight(2.0)
    tab = indices_from_result_states(f, f.S, convention="paper")
    assert tab.to_numpy().max() == 0.0 and tab.attrs["convention"] == "paper"


def test_free_run_reference_observations_for_logs(rng):
    """Without full states (a log), the reference is the measured outputs and the windows start from their
    smoothing: a correct model then predicts within a few noise sigmas."""
    f = _flight()
    Y = f.S[:, [0, 1, 2, 6, 7, 8]] + rng.normal(size=(f.n, 6)) * [0.01, 0.01, 0.01, 0.002, 0.002, 0.002]
    meas = dict(zip(OUTPUT_NAMES, Y.T))
    g = Flight(f.t, f.inputs, None, meas, FlightMeta(noise=dict(zip(OUTPUT_NAMES, [0.01] * 3 + [0.002] * 3))))
    fr = free_run_prediction(QuadModel(), g, TABLE1.groups(), fraction=0.5, horizon_s=0.5)
    assert fr.reference == "observations"
    assert fr.indices.loc["x", "MAE"] < 0.05 and fr.indices.loc["phi", "MAE"] < 0.01


def test_free_run_default_holds_out_last_20_percent():
    """Default split: fraction 0.8 (the pipeline's 20 % held out): 6 s flight -> t_split 4.8 s, 120 samples."""
    f = _flight()
    fr = free_run_prediction(QuadModel(), f, TABLE1.groups())
    assert fr.t_split == pytest.approx(0.8 * f.duration, abs=DT)
    assert fr.y_pred.shape[0] == f.n - int(np.searchsorted(f.t, fr.t_split - 1e-9))
    assert abs(fr.y_pred.shape[0] - 0.2 * f.n) <= 2


def test_indices_from_result_states_wraps_yaw_and_checks_length():
    f = _flight(2.0)
    S = f.S.copy()
    S[:, 8] += 2.0 * np.pi  # the same yaw, one turn away: no error
    tab = indices_from_result_states(f, S, convention="paper")
    assert tab.loc["psi"].to_numpy().max() < 1e-9
    with pytest.raises(ConfigError, match="rows"):
        indices_from_result_states(f, f.S[:-3])


def test_a_diverging_free_run_is_scored_not_blamed_on_the_reference():
    """A model so wrong that a window overflows to NaN (Jz/Jx 0.002, as a PINN gave on a real ULog) is counted as
    diverged; the yaw wrap must not copy the prediction's NaN into the reference ("y_ref holds NaN"), and the
    reference is unchanged where the prediction is not finite."""
    from quadflow.numerics import wrap_angle_error

    ref = np.array([0.1, 6.5, -0.2])
    pred = np.array([0.0, np.nan, np.inf])
    out = wrap_angle_error(ref, pred)
    assert out[1] == ref[1] and out[2] == ref[2] and out[0] == pytest.approx(0.1)
    assert wrap_angle_error(np.array([6.4]), np.array([0.1]))[0] == pytest.approx(6.4 - 2 * np.pi)
    f = _flight()

    class Overflowing(QuadModel):
        def simulate(self, *a, **k):  # a window that overflows in its second half, as a diverging model does
            seg = np.array(super().simulate(*a, **k), dtype=float)
            seg[seg.shape[0] // 2:] = np.nan
            return seg

    fr = free_run_prediction(Overflowing(), f, TABLE1.groups(), t_split=1.0, horizon_s=1.0)
    assert fr.diverged_windows == len(fr.windows) and np.all(np.isfinite(fr.y_ref))
