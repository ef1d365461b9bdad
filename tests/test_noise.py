"""Noise from the data (issue 7, item 2): robust per-channel sigma with labels, whiteness and correlated errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadflow import numerics
from quadflow.numerics import (
    correlation_inflation,
    effective_sample_size,
    estimate_noise,
    noise_estimates,
    sandwich_covariance,
    whiteness_test,
)

T = np.arange(3000) * 0.01  # 30 s at 100 Hz


def _ar1(rng: np.random.Generator, n: int, rho: float) -> np.ndarray:
    e = rng.standard_normal(n)
    x = np.empty(n)
    x[0] = e[0]
    for i in range(1, n):
        x[i] = rho * x[i - 1] + e[i]
    return x


# ---------------------------------------------------------------- sigma and how it was obtained


def test_white_noise_recovered_within_5_percent():
    """Manoeuvring signals plus white noise: sigma within 5 % (3000 samples: the MAD's spread is ~2 %)."""
    rng = np.random.default_rng(7)
    walk = np.cumsum(rng.normal(size=T.size)) * 1e-4
    motion = np.column_stack([3.0 * np.sin(0.7 * T), 0.4 * np.sin(2.1 * T) + 0.1 * T, walk])
    sig = np.array([0.05, 0.01, 0.002])
    y = motion + rng.normal(size=motion.shape) * sig
    est = noise_estimates(y)
    np.testing.assert_allclose([e.sigma for e in est], sig, rtol=0.05)
    assert all(e.kind == "white" and e.method == "third differences (white)" for e in est)
    np.testing.assert_array_equal(estimate_noise(y), [e.sigma for e in est])  # the array API is the same numbers


def test_motion_leaking_into_third_differences_uses_a_higher_order():
    """10 Hz samples of a fast manoeuvre: third differences hold motion; the ladder levels off higher and the
    estimate stays within 10 % of the noise (the plain third-difference value is ~40 % high)."""
    rng = np.random.default_rng(3)
    t = np.arange(600) * 0.1
    y = np.sin(4.0 * t) + 0.01 * rng.standard_normal(t.size)
    e = noise_estimates(y)[0]
    assert e.kind == "white" and e.order > 3, e
    assert e.sigma == pytest.approx(0.01, rel=0.10)
    assert e.ladder[2] > 1.3 * 0.01  # what third differences alone would say
    assert "differences (white; lower orders include motion" in e.method


def test_smooth_channel_gets_a_floor_and_a_label_not_a_tiny_white_sigma():
    """A noise-free velocity stored as float32 (an autopilot's smooth estimate): no white noise is measurable;
    sigma is the float32 resolution floor, labelled as such, never a collapsed 'white' value."""
    v = (2.0 * np.sin(1.3 * T) + 0.5 * np.cos(0.4 * T)).astype(np.float32).astype(np.float64)
    e = noise_estimates(v)[0]
    assert e.kind == "smooth" and not e.is_white
    assert e.method.startswith("floor: float32 resolution, channel smooth")
    ulp = float(np.spacing(np.float32(np.max(np.abs(v)))))
    assert e.sigma == pytest.approx(ulp / math.sqrt(12.0)) and e.sigma == e.floor
    assert e.ladder[2] > 10 * e.sigma  # third differences (the old estimate) are motion, far above the floor
    # a noisy channel low-pass filtered (4th-order Butterworth at 5 Hz, as an estimator's output) is smooth too;
    # a moving average leaves white-looking differences, but their autocorrelation says "not white"
    from scipy.signal import butter, lfilter

    rng = np.random.default_rng(1)
    noisy = np.sin(T) + 0.05 * rng.standard_normal(T.size)
    lp = lfilter(*butter(4, 0.1), noisy)[100:]
    assert noise_estimates(lp.astype(np.float32).astype(np.float64))[0].kind == "smooth"
    box = np.convolve(noisy, np.ones(25) / 25, mode="same")[50:-50]
    assert noise_estimates(box)[0].kind == "coloured"


def test_quantised_channel_gets_its_rounding_noise():
    """A slowly varying value logged in 0.01 steps (e.g. a voltage in 10 mV): rounding dominates."""
    y = np.round((12.0 + 0.3 * np.sin(0.05 * T)) / 0.01) * 0.01
    e = noise_estimates(y)[0]
    assert e.kind == "quantised" and e.step == pytest.approx(0.01, rel=1e-6)
    assert e.sigma == pytest.approx(0.01 / math.sqrt(12.0), rel=1e-6)
    assert e.method.startswith("rounding: 0.01 step")
    # noise well above the step: white noise, the step does not matter
    rng = np.random.default_rng(2)
    yq = np.round((np.sin(T) + 0.05 * rng.standard_normal(T.size)) / 0.001) * 0.001
    eq = noise_estimates(yq)[0]
    assert eq.kind == "white" and eq.sigma == pytest.approx(0.05, rel=0.05)


def test_held_channel_is_estimated_on_its_updates():
    """Updated at 10 Hz, logged at 50 Hz (each value repeated 5 times): estimated on the 10 Hz updates."""
    rng = np.random.default_rng(4)
    tu = np.arange(400) * 0.1
    upd = np.sin(0.8 * tu) + 0.02 * rng.standard_normal(tu.size)
    y = np.repeat(upd, 5)
    e = noise_estimates(y)[0]
    assert e.kind == "held" and e.held_fraction == pytest.approx(0.8, abs=0.01)
    assert e.sigma == pytest.approx(0.02, rel=0.12)
    assert e.method.startswith("held: 80% of samples repeat the previous value; from the 400 updates")


def test_correlated_noise_is_labelled_not_white():
    """AR(1) noise (coefficient 0.8 per sample, as an exponentially filtered estimate): third differences look
    almost white and give a too small sigma; their lag-1 autocorrelation (-0.67 instead of -0.75) gives it away."""
    rng = np.random.default_rng(8)
    y = np.sin(T) + 0.02 * _ar1(rng, T.size, 0.8)
    e = noise_estimates(y)[0]
    assert e.kind == "coloured" and not e.is_white and "not white" in e.method
    assert e.sigma < 0.6 * 0.02 / 0.6  # the marginal sigma is 0.02 / sqrt(1 - 0.64) = 0.033: why the label matters


def test_constant_and_short_channels():
    c = noise_estimates(np.full(200, 11.1))[0]
    assert c.kind == "constant" and c.sigma > 0 and c.sigma == c.floor and c.method.startswith("floor:")
    s = noise_estimates(np.arange(4.0))[0]
    assert s.kind == "short" and math.isnan(s.sigma)
    assert np.isnan(estimate_noise(np.zeros((3, 2)))).all()


# ---------------------------------------------------------------- whiteness and correlated errors


def test_whiteness_test_rejects_ar1_and_accepts_white_noise():
    rng = np.random.default_rng(11)
    white = rng.standard_normal(1500)
    red = _ar1(rng, 1500, 0.5)
    w, r = whiteness_test(white), whiteness_test(red)
    assert w.white and w.p_value > 0.05 and w.inflation == pytest.approx(1.0, abs=0.1)
    assert not r.white and r.p_value < 1e-6 and r.acf[0] == pytest.approx(0.5, abs=0.06)
    assert "not white" in r.describe() and "Ljung-Box" in r.describe()
    # over 20 seeds the white-noise acceptance rate is near 1 - alpha
    acc = [whiteness_test(np.random.default_rng(100 + k).standard_normal(500)).white for k in range(20)]
    assert sum(acc) >= 16
    with pytest.raises(ValueError, match="at least 10"):
        whiteness_test(np.ones(5))


def test_effective_sample_size_and_inflation_for_ar1():
    """AR(1) with rho 0.6: n / n_eff = (1 + rho) / (1 - rho) = 4; the sigma of a mean is 2x the white value."""
    rng = np.random.default_rng(5)
    x = _ar1(rng, 20000, 0.6)
    ratio = x.size / effective_sample_size(x)
    assert ratio == pytest.approx(4.0, rel=0.15)
    assert correlation_inflation(x) == pytest.approx(ratio, rel=1e-9)  # for a mean: the same factor
    assert correlation_inflation(rng.standard_normal(5000)) == pytest.approx(1.0, abs=0.15)
    # HAC (Newey-West) covariance of a mean: sd = sqrt(4 / (1 - 0.36) / n)
    cov = sandwich_covariance(np.ones((x.size, 1)), x, bandwidth=60)
    assert math.sqrt(cov[0, 0]) == pytest.approx(math.sqrt(4.0 / 0.64 / x.size), rel=0.15)
    # bandwidth 0 on white residuals: White's covariance, = s^2 (X'X)^-1 for homoscedastic noise
    e = rng.standard_normal(4000)
    X = np.column_stack([np.ones(4000), np.linspace(-1, 1, 4000)])
    np.testing.assert_allclose(sandwich_covariance(X, e, 0), np.linalg.inv(X.T @ X) * float(e @ e) / 4000, rtol=0.15,
                               atol=3e-5)


def test_lagged_products_match_direct_sums():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(50, 2))
    S = numerics.cross_products(X, 5)
    for lag in (0, 1, 4):
        np.testing.assert_allclose(S[lag], X[: 50 - lag].T @ X[lag:], rtol=1e-10, atol=1e-10)
    g = numerics.autocovariance(X[:, 0], 3)
    assert g[2] == pytest.approx(float(X[:-2, 0] @ X[2:, 0]) / 50)


# ---------------------------------------------------------------- the reader records how each sigma was obtained


def test_log_reader_records_noise_method(tmp_path):
    """A tlog with white-noise positions/angles and noise-free (smooth) velocities: meta.noise_method says how each
    sigma was obtained, and the label survives a Flight save/load."""
    from quadflow import writers
    from quadflow.flight import Flight
    from quadflow.pipeline import load_source
    from quadflow.sources.cosim import fly

    noise = {"x": 0.05, "y": 0.05, "z": 0.05, "vx": 0.0, "vy": 0.0, "vz": 0.0, "phi": 0.01, "theta": 0.01,
             "psi": 0.01, "w1": 0.01, "w2": 0.01, "w3": 0.01}  # velocities recorded noise-free
    f = fly("paper", duration=8.0, noise=noise, seed=2)
    path = writers.write_tlog(f, tmp_path / "smooth.tlog", values="measured", remap_motors=True, boot_time_s=10.0)
    fl = load_source(path)[0]
    nm = fl.meta.noise_method
    assert nm["x"] == "third differences (white)" and nm["phi"] == "third differences (white)"
    assert fl.meta.noise["x"] == pytest.approx(0.05, rel=0.15)
    vel = [c for c in ("vx", "vy", "vz") if c in nm]  # (the reader drops a velocity stuck at exactly 0)
    assert "vz" in vel
    for c in vel:
        assert nm[c].startswith("floor:") and "channel smooth" in nm[c], nm[c]
        assert fl.meta.noise[c] < 1e-5
    back = Flight.load(fl.save(tmp_path / "f.npz"))
    assert dict(back.meta.noise_method) == dict(nm)
