"""Tests of the EKF identifier (quadflow.identify.ekf).

Flights are made here with QuadModel in closed loop (a PD controller on multisine references, small command
dither), 6 s at 100 Hz: short enough for the whole file to run in well under 90 s on 2 shared cores, long enough
to identify all five unknowns with m and d known. Tolerances are stated at each assertion.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from quadflow import Flight, FlightMeta, QuadModel, QuadParams
from quadflow.errors import ConfigError, IdentificationError, QuadflowError
from quadflow.model import STATE_NAMES
from quadflow.params import GROUP_NAMES, PLUS_PAPER, PX4_QUAD_X, TABLE1, groups_jacobian
from quadflow.identify import ekf
from quadflow.identify.ekf import EKFConfig

UNKNOWN = ("Jx", "Jy", "Jz", "b", "k")


# ------------------------------------------------------------------------------------------------ test flights
def make_flight(params: QuadParams = TABLE1, *, duration: float = 6.0, dt: float = 0.01, seed: int = 0,
                sig_pos: float = 0.05, sig_ang: float = 0.01, layout=PLUS_PAPER, gyro_sigma: float | None = None,
                psi0: float = 0.0, yaw_amp: float = 0.8) -> Flight:
    """A closed-loop flight of ``params`` (truth in meta.true_params), measured x y z phi theta psi (+ gyro)."""
    rng = np.random.default_rng(seed)
    model = QuadModel(layout=layout)
    bm, gx, gy, gz, _ = params.groups()
    Minv = np.linalg.pinv(layout.mixer_matrix())
    n = int(round(duration / dt)) + 1
    t = np.arange(n) * dt
    ph = rng.uniform(0, 2 * np.pi, size=(4, 3))
    fr = np.array([0.3, 0.5, 0.8])
    g = model.gravity
    s = np.zeros(12)
    s[8] = psi0
    S = np.zeros((n, 12))
    U = np.zeros((n, 4))
    for k in range(n):
        S[k] = s
        r = [0.4 * float(np.sum(np.sin(2 * np.pi * fr * t[k] + ph[i]))) for i in range(4)]
        ax = 2.0 * (r[0] - s[0]) - 2.5 * s[3]
        ay = 2.0 * (r[1] - s[1]) - 2.5 * s[4]
        az = 3.0 * (0.5 * r[2] - s[2]) - 3.0 * s[5]
        cps, sps = math.cos(s[8]), math.sin(s[8])
        th_d = float(np.clip((ax * cps + ay * sps) / g, -0.4, 0.4))
        ph_d = float(np.clip((ax * sps - ay * cps) / g, -0.4, 0.4))
        Ud = (g + az) / (bm * math.cos(s[6]) * math.cos(s[7]))
        al = (40.0 * (ph_d - s[6]) - 9.0 * s[9], 40.0 * (th_d - s[7]) - 9.0 * s[10],
              6.0 * (psi0 + yaw_amp * r[3] - s[8]) - 3.0 * s[11])
        u2 = np.clip(Minv @ np.array([Ud, al[0] / gx, al[1] / gy, al[2] / gz]), 0.0, 1.0)
        u = np.clip(np.sqrt(u2) + 0.02 * rng.standard_normal(4), 0.0, 1.0)
        U[k] = u
        s = model.rk4_step(s, u, params.groups(), dt)
    noise = {"x": sig_pos, "y": sig_pos, "z": sig_pos, "phi": sig_ang, "theta": sig_ang, "psi": sig_ang}
    if gyro_sigma:
        noise.update({"w1": gyro_sigma, "w2": gyro_sigma, "w3": gyro_sigma})
    meas = {c: S[:, STATE_NAMES.index(c)] + sg * rng.standard_normal(n) for c, sg in noise.items()}
    meas["psi"] = (meas["psi"] + np.pi) % (2 * np.pi) - np.pi  # a yaw sensor reports [-pi, pi)
    meta = FlightMeta(source_kind="python_model", layout=layout, noise=noise, true_params=params, mission="test")
    return Flight(t, U, S, meas, meta)


@pytest.fixture(scope="module")
def flight() -> Flight:
    return make_flight(seed=1)


@pytest.fixture(scope="module")
def result(flight):
    return ekf.fit(flight)


# ------------------------------------------------------------------------------------------------ the kernel
def _random_points(rng, k=20):
    for _ in range(k):
        s = rng.normal(size=12) * np.r_[np.ones(6), 0.4, 0.4, 2.0, np.full(3, 2.0)]
        u = rng.uniform(0.2, 1.0, size=4)
        th = TABLE1.groups() * rng.uniform(0.5, 1.5, size=5)
        yield s, u, th


@pytest.mark.parametrize("layout", [PLUS_PAPER, PX4_QUAD_X])
@pytest.mark.parametrize("small_angle", [False, True])
def test_kernel_dynamics_equal_quadmodel(layout, small_angle, rng):
    """The compiled dynamics are the model's own: f, A, G equal QuadModel to 1e-12 (relative to scale)."""
    model = QuadModel(layout=layout, small_angle=small_angle)
    mix = np.ascontiguousarray(layout.mixer_matrix())
    fo, A, G = np.empty(12), np.empty((12, 12)), np.empty((12, 5))
    for s, u, th in _random_points(rng):
        ekf._k_fjac(s, u, th, mix, model.gravity, small_angle, fo, A, G)
        A0, G0 = model.jacobians(s, u, th)
        np.testing.assert_allclose(fo, model.f(0.0, s, u, th), rtol=0, atol=1e-12 * (1 + np.abs(fo).max()))
        np.testing.assert_allclose(A, A0, rtol=0, atol=1e-12 * (1 + np.abs(A0).max()))
        np.testing.assert_allclose(G, G0, rtol=0, atol=1e-12 * (1 + np.abs(G0).max()))


def test_kernel_cache_key_follows_model_code(monkeypatch):
    """numba's on-disk cache of the kernel is keyed on model.py's kernel code too (numba alone keys it on ekf.py):
    the key is stable, and changes when a kernel function of model.py changes, even by one constant."""
    from quadflow import model

    k0 = ekf._model_code_key()
    assert k0 == ekf._model_code_key()

    def helper_a(x):
        return 2.0 * x

    def helper_b(x):
        return 3.0 * x

    monkeypatch.setattr(model, "KERNEL_HELPERS", (*model.KERNEL_HELPERS, helper_a))
    ka = ekf._model_code_key()
    monkeypatch.setattr(model, "KERNEL_HELPERS", (*model.KERNEL_HELPERS[:-1], helper_b))
    assert len({k0, ka, ekf._model_code_key()}) == 3
    if ekf.HAVE_NUMBA and ekf._ModelKeyedCache is not None:
        assert isinstance(ekf._k_filter._cache, ekf._ModelKeyedCache)


@pytest.mark.parametrize("disc", ["rk4", "euler"])
@pytest.mark.parametrize("known", [{"m": 0.65, "d": 0.165}, {}, {"m": 0.65, "d": 0.165, "Jz": 0.045}])
def test_transition_jacobian_exact(disc, known, rng):
    """Phi = dF/dx chained through the RK4 stages matches central differences of F to 1e-6 (FD error), and the
    compiled transition equals the numpy one to 1e-12."""
    model = QuadModel()
    spec = ekf.AugmentedSpec.build(known)
    mix = np.ascontiguousarray(model.layout.mixer_matrix())
    for s, u, th in _random_points(rng, 5):
        if spec.physical:
            p = dict(zip(("m", "d", "Jx", "Jy", "Jz", "b", "k"), TABLE1.to_vector() * rng.uniform(0.7, 1.3, 7)))
            p.update(known)
            z = np.log([p[nm] for nm in spec.names])
        else:
            z = np.log(th)
        x = np.concatenate([s, z])
        xn, Phi = ekf.transition_numpy(model, x, u, spec, 0.01, disc)
        xn2, Phi2 = np.empty_like(x), np.empty((x.size, x.size))
        ekf._k_transition(x, u, spec.Lu, spec.c, mix, 0.01, model.gravity, False, disc == "rk4", xn2, Phi2)
        np.testing.assert_allclose(xn2, xn, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Phi2, Phi, rtol=0, atol=1e-12)
        fd = np.empty_like(Phi)
        for j in range(x.size):
            h = 1e-6
            e = np.zeros_like(x)
            e[j] = h
            fd[:, j] = (ekf.transition_numpy(model, x + e, u, spec, 0.01, disc)[0]
                        - ekf.transition_numpy(model, x - e, u, spec, 0.01, disc)[0]) / (2 * h)
        np.testing.assert_allclose(Phi, fd, rtol=0, atol=1e-6)
        if disc == "rk4":
            np.testing.assert_allclose(xn[:12], model.rk4_step(s, u, spec.theta(z), 0.01), rtol=0, atol=1e-13)


def test_group_map_matches_groups_jacobian():
    """theta = exp(Lu z + c) reproduces groups_from_params and d theta/d log p = groups_jacobian * p."""
    spec = ekf.AugmentedSpec.build({"m": TABLE1.m, "d": TABLE1.d})
    p = TABLE1.to_vector()
    z = np.log(p[2:])
    np.testing.assert_allclose(spec.theta(z), TABLE1.groups(), rtol=1e-14)
    J = groups_jacobian(p)[:, 2:] * p[2:]
    np.testing.assert_allclose(spec.theta(z)[:, None] * spec.Lu, J, rtol=1e-13, atol=1e-13)


# ------------------------------------------------------------------------------------------------ identification
def test_recovers_parameters_within_uncertainty(result):
    """Simulate-then-identify: converged, each unknown within 4 sigma of the truth and within 3 % (6 s flight)."""
    assert result.method == "ekf"
    assert result.status == "converged", result.message
    assert "as in the paper" in result.message  # m, d taken from the truth and said so
    for p in UNKNOWN:
        e = result.params[p]
        assert e.value is not None and e.std is not None and e.std > 0
        assert abs(e.value - e.truth) < 4 * e.std, (p, e.value, e.truth, e.std)
        assert abs(e.rel_error) < 0.03, (p, e.rel_error)
    assert result.params["m"].status == "known" and result.params["m"].value == TABLE1.m
    for g in GROUP_NAMES:
        assert abs(result.groups[g].rel_error) < 0.03


def test_states_and_diagnostics(result, flight):
    """Filtered states beat the raw measurement noise; diagnostics have the documented shapes."""
    st = result.states
    assert list(st.columns) == ["t", *STATE_NAMES] and len(st) == flight.n
    S = flight.S
    mae_pos = np.abs(st[["x", "y", "z"]].to_numpy() - S[:, :3]).mean()
    mae_ang = np.abs(st[["phi", "theta", "psi"]].to_numpy() - S[:, 6:9]).mean()
    assert mae_pos < 0.02 and mae_ang < 0.003, (mae_pos, mae_ang)  # noise MAE would be 0.04 m / 0.008 rad
    d = result.diagnostics
    for p in UNKNOWN:
        h = d["param_history"][p]
        assert list(h.columns) == ["t", "value", "std"] and len(h) == flight.n
        assert h["std"].iloc[-1] < 0.3 * h["std"].iloc[0]  # the data informed it
        assert h["value"].iloc[-1] == pytest.approx(result.params[p].value, rel=1e-12)
    assert d["innovations"].shape == (flight.n - 1, 7)
    assert d["nis"].shape == (flight.n - 1,)
    assert d["steps_per_s"] > 0 and math.isfinite(d["log_likelihood"])
    assert d["estimated"] == list(UNKNOWN)


def test_nis_consistent_when_correctly_specified(result):
    """Correct model, R and Q: mean NIS within the 99 % chi-square region of 6 channels."""
    d = result.diagnostics
    lo, hi = d["nis_bounds"]
    assert d["nis_consistent"] and lo <= d["nis_mean"] <= hi
    assert 5.6 < d["nis_mean"] < 6.4


def test_nis_flags_wrong_noise(flight):
    """R too small by 3x in sigma: the NIS test fails and the verdict says so (the check can fail)."""
    cfg = EKFConfig(meas_noise={"x": 0.05 / 3, "y": 0.05 / 3, "z": 0.05 / 3})
    r = ekf.fit(flight, config=cfg)
    assert not r.diagnostics["nis_consistent"] and r.diagnostics["nis_mean"] > r.diagnostics["nis_bounds"][1]
    assert r.status == "not_converged" and "NIS" in r.message


def test_numpy_equals_numba(flight):
    """The compiled loop and the pure-numpy fallback give the same filter to 1e-9."""
    if not ekf.HAVE_NUMBA:
        pytest.skip("numba not installed: only the numpy backend exists")
    pb = ekf.build_problem(flight)
    a = ekf.run_filter(pb, "numba")
    b = ekf.run_filter(pb, "numpy")
    np.testing.assert_allclose(a.X, b.X, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.Plast, b.Plast, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(a.NIS, b.NIS, rtol=0, atol=1e-9)


def test_numpy_equals_filterpy(flight):
    """filterpy's ExtendedKalmanFilter on the same transition and Jacobian: same estimates to 1e-9."""
    pytest.importorskip("filterpy.kalman")
    pb = ekf.build_problem(flight.slice(0.0, 3.0))
    ours = ekf.run_filter(pb, "numpy")
    X, P, _ = ekf.run_filterpy_reference(pb)
    np.testing.assert_allclose(ours.X, X, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.Plast, P, rtol=1e-8, atol=1e-14)


def test_smoother(flight, result):
    """RTS smoother: smoothed states closer to the truth than filtered ones; parameters the final filtered."""
    r = ekf.fit(flight, config=EKFConfig(smoother=True))
    S = flight.S
    err_f = np.abs(result.states[["x", "y", "z"]].to_numpy() - S[:, :3]).mean()
    err_s = np.abs(r.states[["x", "y", "z"]].to_numpy() - S[:, :3]).mean()
    assert err_s < 0.8 * err_f, (err_s, err_f)
    for p in UNKNOWN:
        assert r.params[p].value == pytest.approx(result.params[p].value, rel=1e-12)
    assert r.diagnostics["smoothed"]


def test_no_anchors_gives_groups_only(flight):
    """known={}: the five groups are estimated (within 4 sigma); physical parameters are None.

    Jz_over_Jx enters only through the bilinear gyroscopic terms (w_i w_j), where the first-order EKF has a
    known bias from the rate uncertainty (E[w_i w_j] != w_i w_j): on this aggressive test flight up to ~0.5 %
    with 0.01 rad angle noise (it vanishes with 0.002 rad), a few reported sigma. The test allows 4 sigma + 0.6 %.
    """
    r = ekf.fit(flight, known={})
    assert r.diagnostics["estimated"] == list(GROUP_NAMES)
    for p in ("m", "d", "Jx", "Jy", "Jz", "b", "k"):
        assert r.params[p].value is None and r.params[p].status == "unidentifiable"
    for g in GROUP_NAMES:
        e = r.groups[g]
        slack = 0.006 * e.truth if g == "Jz_over_Jx" else 0.0
        assert e.value is not None and abs(e.value - e.truth) < 4 * e.std + slack, (g, e.value, e.truth, e.std)
    assert r.status == "converged", r.message


def test_known_from_meta_and_extra_anchor(flight):
    """meta.known_params are used when `known` is None; an extra anchor (Jz) shrinks the estimated set."""
    f2 = flight.with_meta(known_params={"m": 0.65, "d": 0.165, "Jz": 0.045})
    r = ekf.fit(f2)
    assert r.diagnostics["estimated"] == ["Jx", "Jy", "b", "k"]
    assert "meta.known_params" in r.message
    for p in ("Jx", "Jy", "b", "k"):
        e = r.params[p]
        assert abs(e.value - e.truth) < 4 * e.std


def test_gyro_channels_used_when_measured():
    f = make_flight(seed=2, duration=4.0, gyro_sigma=0.02)
    r = ekf.fit(f)
    assert r.diagnostics["channels"][-3:] == ["w1", "w2", "w3"]
    assert r.diagnostics["innovations"].shape[1] == 1 + 9
    assert r.status == "converged", r.message


def test_yaw_wrap():
    """Yaw flying across +-pi, measured wrapped: the innovation is wrapped, the filter tracks continuously."""
    f = make_flight(seed=3, duration=4.0, psi0=math.pi - 0.05, yaw_amp=0.8)
    psi = f.S[:, 8]
    assert psi.max() > math.pi and psi.min() < math.pi  # the truth crosses pi
    r = ekf.fit(f)
    nu = r.diagnostics["innovations"]["psi"].to_numpy()
    assert np.abs(nu).max() < 0.1
    assert np.abs(r.states["psi"].to_numpy() - psi).mean() < 0.005
    assert r.status == "converged", r.message


def test_bad_initial_guess_is_flagged_or_recovered(flight):
    """Bad initial guesses: either not_converged (or failed) with a reason, or converged to the truth (4 sigma)
    - never a 'converged' nonsense estimate."""
    truth = flight.meta.true_params
    cases = [
        ({"Jx": 3 * truth.Jx, "Jy": 0.3 * truth.Jy, "Jz": 2 * truth.Jz, "b": 1.5 * truth.b, "k": 0.4 * truth.k},
         EKFConfig()),
        # far off and over-confident (5 % prior std): the filter cannot move far enough
        ({"Jx": 2 * truth.Jx, "Jy": 2 * truth.Jy, "Jz": 2 * truth.Jz, "b": 0.8 * truth.b, "k": 2 * truth.k},
         EKFConfig(initial_rel_std=0.05)),
    ]
    flagged = 0
    for init, cfg in cases:
        r = ekf.fit(flight, initial=init, config=cfg)
        assert r.diagnostics["initial_source"] == "initial"
        if r.status == "converged":
            for p in UNKNOWN:
                e = r.params[p]
                assert abs(e.value - e.truth) < 4 * e.std, (init, p, e.value, e.truth, e.std)
        else:
            flagged += 1
            assert r.message.startswith("EKF did not converge") or r.message.startswith("EKF diverged")
    assert flagged >= 1  # the over-confident far-off case must be flagged


def test_divergence_is_failed_without_numbers(flight):
    """Positions only, far-off guess: if the filter diverges the result is 'failed' and reports no estimate."""
    r = ekf.fit(flight, initial={p: 4 * getattr(TABLE1, p) for p in UNKNOWN},
                config=EKFConfig(channels=("x", "y", "z")))
    assert r.status != "converged"
    if r.status == "failed":
        assert r.message.startswith("EKF diverged")
        assert all(e.value is None for e in r.params.values() if e.status != "known")
        assert all(e.value is None for e in r.groups.values())


def test_nominal_fallback_without_lsq(flight):
    r = ekf.fit(flight, config=EKFConfig(use_lsq=False))
    assert r.diagnostics["initial_source"] == "nominal"
    assert r.status == "converged", r.message


def test_bounds(flight):
    """An estimate outside its bounds is not_converged; a bad initial guess is clipped into them."""
    r = ekf.fit(flight, bounds={"Jx": (0.01, 0.02)})
    assert r.status == "not_converged" and "outside its bounds" in r.message
    assert any("clipped" in w for w in r.warnings)


# ------------------------------------------------------------------------------------------------ bad input
def test_bad_inputs(flight):
    meas = flight.measurements
    meas.loc[100, "x"] = np.nan
    bad = Flight(flight.t, flight.inputs, flight.states, meas, flight.meta)
    with pytest.raises(IdentificationError, match="'x' holds NaN"):
        ekf.fit(bad)
    with pytest.raises(ConfigError, match="unknown known parameter"):
        ekf.fit(flight, known={"mass": 0.65})
    with pytest.raises(ConfigError, match="initial-guess"):
        ekf.fit(flight, initial={"Jq": 0.1})
    with pytest.raises(IdentificationError, match="at least"):
        ekf.fit(flight.slice(0.0, 0.1))
    with pytest.raises(ConfigError, match="discretization"):
        EKFConfig(discretization="euler2")
    with pytest.raises(TypeError):
        EKFConfig(q_velocity=1.0)  # unknown keyword
    with pytest.raises(ConfigError, match="q_vel"):
        EKFConfig(q_vel=-1.0)
    with pytest.raises(ConfigError, match="channel"):
        EKFConfig(channels=("x", "height"))
    with pytest.raises(ConfigError, match="everything|nothing"):
        ekf.fit(flight, known=TABLE1.as_dict())
    nonoise = flight.with_meta(noise={})
    with pytest.raises(IdentificationError, match="meas_noise"):
        ekf.fit(nonoise)
    with pytest.raises(QuadflowError):
        ekf.fit(flight, config={"q_vel": 1.0})  # not an EKFConfig


def test_config_is_frozen():
    cfg = EKFConfig()
    with pytest.raises(Exception):
        cfg.q_vel = 1.0  # type: ignore[misc]
    assert replace(cfg, q_vel=0.1).q_vel == 0.1


# ------------------------------------------------------------------------------------------------ real logs
SHARED_LOGS = Path(__file__).resolve().parents[2] / "shared" / "logs"


def _log_flight(name: str, seconds: float) -> Flight:
    path = SHARED_LOGS / name
    if not path.is_file():
        pytest.skip(f"shared log {path} not found")
    from quadflow.sources.logs import read_log

    f = read_log(path)[0]
    return f.slice(0.0, seconds) if f.duration > seconds else f


@pytest.fixture(scope="module")
def log16() -> Flight:
    return _log_flight("16.BIN", 45.0)


@pytest.fixture(scope="module")
def log16_result(log16):
    return ekf.fit(log16, known={})


def test_real_log_honest_result(log16, log16_result):
    """16.BIN, first 45 s, no anchors (group mode): converged or not_converged with reasons - never 'failed'; each
    group finite with a std or withheld (None) with a reason; hover thrust within 15 % of CTUN.ThrOut_median
    (0.663; least squares gives 0.631, -5 %)."""
    r = log16_result
    assert log16.meta.noise_estimated
    assert r.status in ("converged", "not_converged"), r.message
    if r.status == "not_converged":
        assert r.message.startswith("EKF did not converge: ") and len(r.message) > 40
    d = r.diagnostics
    assert d["estimated"] == list(GROUP_NAMES) and d["flight_kind"] == "log"
    assert d["channels"] == list(STATE_NAMES)  # every state the log provides
    assert d["process_noise"]["source"] == "data"
    assert all(s >= f for s, f in zip(d["meas_sigma"].values(), (0.01,) * 3 + (0.02,) * 3 + (0.002,) * 3
                                      + (0.01,) * 3))
    for g in GROUP_NAMES:
        e = r.groups[g]
        if e.value is None:
            assert e.note  # withheld with its reason
        else:
            assert math.isfinite(e.value) and e.value > 0 and e.std is not None and math.isfinite(e.std)
    hov = r.derived["hover_thrust"]
    ref = log16.meta.references["CTUN.ThrOut_median"]
    assert hov.value is not None and abs(hov.value - ref) / ref < 0.15, (hov.value, ref)
    hc = d["hover_check"]
    assert hc["rel_diff"]["CTUN.ThrOut_median"] == pytest.approx((hov.value - ref) / ref, rel=1e-6)
    assert "CTUN.ThrOut_median" in r.message and "Hover thrust fraction" in r.message
    # colored innovations (model error): the reported variances carry the AR(1) factor, >= 1
    w = d["whiteness"]
    assert all(-1.0 <= v <= 1.0 for v in w["lag1_autocorrelation"].values())
    assert len(w["variance_factor"]) == 5 and all(v >= 1.0 for v in w["variance_factor"])
    # the result is JSON-clean
    assert r.to_dict()["status"] == r.status


def test_real_log_cross_check_enlarges_uncertainty(log16, log16_result):
    """Where EKF and least squares disagree beyond cross_check_sigma, the reported std covers the difference."""
    cc = log16_result.diagnostics["lsq_cross_check"]
    assert set(cc) == set(GROUP_NAMES)
    for g, c in cc.items():
        e = log16_result.groups[g]
        if c["variance_enlarged"] and e.value is not None:
            assert e.std >= 0.9 * abs(math.log1p(c["rel_diff"])) * e.value, (g, c, e.std)


def test_real_log_old_settings_diverge_with_time(log16):
    """The simulation's settings on a log (reader's noise as R, tiny fixed Q, 6 channels) diverge: the result
    is 'failed', says when, and prints no number."""
    cfg = EKFConfig(channels=("x", "y", "z", "phi", "theta", "psi"), process_noise="fixed", r_floor_pos=0.0,
                    r_floor_vel=0.0, r_floor_att=0.0, r_floor_rate=0.0)
    r = ekf.fit(log16.slice(0.0, 10.0), known={}, config=cfg)
    assert r.status == "failed"
    assert r.message.startswith("EKF diverged at step") and "t=" in r.message and "r_floor" in r.message
    assert all(e.value is None for e in r.groups.values())


def test_defaults_by_flight_kind(flight):
    """Simulation: 6 channels, fixed Q, meta.noise as R (unchanged). The same flight declared a log
    (noise_estimated): all available states, data-derived Q, floored R."""
    pb = ekf.build_problem(flight)
    cfg = pb.config
    assert pb.kind == "simulation" and pb.channels == ("x", "y", "z", "phi", "theta", "psi")
    q = np.array([cfg.q_pos] * 3 + [cfg.q_vel] * 3 + [cfg.q_att] * 3 + [cfg.q_rate] * 3 + [cfg.q_param] * 5)
    np.testing.assert_array_equal(pb.Qd, q**2 * flight.dt)
    np.testing.assert_array_equal(pb.sigma, [0.05] * 3 + [0.01] * 3)
    lg = flight.with_meta(noise_estimated=True, noise={"x": 1e-4, "y": 1e-4, "z": 1e-4, "phi": 0.01,
                                                       "theta": 0.01, "psi": 0.01})
    pl = ekf.build_problem(lg, known={})
    assert pl.kind == "log" and pl.channels == STATE_NAMES
    assert pl.q_info["source"] == "data" and set(pl.floored) >= {"x", "y", "z", "vx"}
    assert pl.sigma[0] == cfg.r_floor_pos and pl.sigma[6] == 0.01  # floor only raises
    # the truth states of a model-exact flight: one-step error ~ RK4 round-off, far below the fixed Q
    assert np.all(pl.Qd[:12] < q[:12] ** 2 * flight.dt)


def test_cross_check_unit():
    """_cross_check_lsq: a 50 % disagreement of 10 sigma is a reason and enlarges that group's variance; a 1 %
    one of 10 sigma only enlarges it; agreement changes nothing."""
    spec = ekf.AugmentedSpec.build({})
    th = TABLE1.groups()
    z = np.log(th * np.array([1.5, 1.0, 1.01, 1.0, 1.0]))
    Cz = np.diag([0.01**2, 0.01**2, 0.0005**2, 0.01**2, 0.01**2])
    cov_l = np.diag((0.001 * th) ** 2)
    out, reasons, Cz2 = ekf._cross_check_lsq(spec, z, Cz, (th, cov_l), 4.0, 0.05)
    assert len(reasons) == 1 and "b_over_m" in reasons[0] and "db_over_Jy" not in reasons[0]
    assert Cz2[0, 0] == pytest.approx(Cz[0, 0] + math.log(1.5) ** 2)
    assert Cz2[2, 2] == pytest.approx(Cz[2, 2] + math.log(1.01) ** 2)
    np.testing.assert_array_equal(np.diag(Cz2)[[1, 3, 4]], np.diag(Cz)[[1, 3, 4]])
    assert out["b_over_m"]["rel_diff"] == pytest.approx(0.5)


def test_log_config_validation():
    with pytest.raises(ConfigError, match="process_noise"):
        EKFConfig(process_noise="lsq")
    with pytest.raises(ConfigError, match="nis_band"):
        EKFConfig(nis_band=1.0)
    with pytest.raises(ConfigError, match="r_floor_pos"):
        EKFConfig(r_floor_pos=-0.1)
