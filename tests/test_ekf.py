"""Tests of the EKF identifier (quadflow.identify.ekf).

Two kinds of flight:

- in-memory: made here with QuadModel in closed loop (a PD controller on multisine references, small command
  dither), 6 s at 100 Hz, measured x y z phi theta psi (a development aid: the kernel, the filter's algebra);
- the user's path: the paper mission flown by ``quadflow.sources.cosim.fly`` (8 s), written as an ArduPilot tlog
  with ``write_tlog(values="measured")`` and read back with ``quadflow.pipeline.load_source``; the noise is the
  reader's estimate, the truth stays here for scoring (``result.with_truth``).

Tolerances are stated at each assertion. The file runs in well under a minute on 2 cores once numba's on-disk
cache holds the kernel (the first run of a fresh installation compiles it).
"""

from __future__ import annotations

import math
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from quadflow import Flight, FlightMeta, QuadModel, QuadParams
from quadflow.errors import ConfigError, IdentificationError, QuadflowError
from quadflow.identify import ekf
from quadflow.identify.ekf import EKFConfig
from quadflow.model import STATE_NAMES
from quadflow.params import GROUP_NAMES, PLUS_PAPER, PX4_QUAD_X, TABLE1, groups_jacobian

UNKNOWN = ("Jx", "Jy", "Jz", "b", "k")
MD = {"m": TABLE1.m, "d": TABLE1.d}
OTHER = QuadParams(m=1.7, d=0.31, Jx=0.2, Jy=0.11, Jz=0.09, b=9.0, k=0.3)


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
    return ekf.fit(flight, known=MD).with_truth(flight.meta.true_params)


LOG_NOISE = {"x": 0.05, "y": 0.05, "z": 0.05, "vx": 0.05, "vy": 0.05, "vz": 0.05,
             "phi": 0.01, "theta": 0.01, "psi": 0.01, "w1": 0.01, "w2": 0.01, "w3": 0.01}
BOOT_S = 10.0


def log_path_case(folder: Path, seed: int, *, velocities: str = "noisy", duration: float = 8.0,
                  params: QuadParams = TABLE1, distinct: bool = False) -> tuple[Flight, Flight]:
    """Fly the paper mission, write it as an ArduPilot tlog (measured values; velocities noise-free with
    ``velocities="smooth"``), read it back as a user would. Returns (simulation, the flight read from the log).
    ``distinct``: a 0.3 % multisine command dither with phases from the seed makes each seed its own flight
    (else the seeds differ only in measurement noise and share one PWM-rounding error)."""
    from quadflow.control import Excitation
    from quadflow.pipeline import load_source
    from quadflow.sources.cosim import fly
    from quadflow.writers import write_tlog

    noise = dict(LOG_NOISE) if velocities == "noisy" else {k: v for k, v in LOG_NOISE.items() if k[0] != "v"}
    exc = (Excitation(kind="multisine", amplitude=0.003, f_min=0.5, f_max=8.0, n_freqs=12, t_start=2.0,
                      seed=10_000 + seed) if distinct else None)
    sim = fly("paper", params=params, layout=PLUS_PAPER, noise=noise, seed=seed, duration=duration, excitation=exc)
    path = write_tlog(sim, folder / f"s{seed}-{velocities}.tlog", values="measured", remap_motors=True,
                      boot_time_s=BOOT_S)
    read = load_source(path)
    assert len(read) == 1
    return sim, read[0]


def true_states_at(sim: Flight, read: Flight) -> np.ndarray:
    """The simulation's true states (N, 12) at the read flight's samples (log time = sim time + boot)."""
    ts = read.meta.segment[0] + read.t - BOOT_S
    return np.column_stack([np.interp(ts, sim.t, sim.S[:, j]) for j in range(12)])


def state_mae(res, S: np.ndarray) -> tuple[float, float]:
    st = res.states
    pos = float(np.mean(np.abs(st[["x", "y", "z"]].to_numpy() - S[:, :3])))
    ang = float(np.mean(np.abs(np.angle(np.exp(1j * (st[["phi", "theta", "psi"]].to_numpy() - S[:, 6:9]))))))
    return pos, ang


@pytest.fixture(scope="module")
def log_cases(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ekf_logs")
    return {seed: log_path_case(folder, seed) for seed in (0, 1)}


@pytest.fixture(scope="module")
def log_results(log_cases):
    return {seed: ekf.fit(read, known=MD).with_truth(sim.meta.true_params) for seed, (sim, read) in log_cases.items()}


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
    """The compiled transition (the one sensitivity core) steps the model's own dynamics: its Euler step is
    ``s + dt f`` with ``Phi = I + dt A`` and ``dt G diag(theta)`` on the log-groups, f, A, G of QuadModel (1e-12)."""
    model = QuadModel(layout=layout, small_angle=small_angle)
    mix = np.ascontiguousarray(layout.mixer_matrix())
    spec = ekf.AugmentedSpec.build({})
    dt = 0.01
    for s, u, th in _random_points(rng):
        x = np.concatenate([s, np.log(th)])
        xn, Phi = np.empty(17), np.empty((17, 17))
        ekf.k_transition(x, u, spec.Lu, spec.c, mix, dt, model.gravity, small_angle, False, xn, Phi)
        f = model.f(0.0, s, u, th)
        A0, G0 = model.jacobians(s, u, th)
        np.testing.assert_allclose((xn[:12] - s) / dt, f, rtol=0, atol=1e-9 * (1 + np.abs(f).max()))
        np.testing.assert_allclose((Phi[:12, :12] - np.eye(12)) / dt, A0, rtol=0, atol=1e-12 * (1 + np.abs(A0).max()))
        np.testing.assert_allclose(Phi[:12, 12:] / dt, G0 * th, rtol=0, atol=1e-12 * (1 + np.abs(G0 * th).max()))


def test_kernel_cache_key_follows_model_code(monkeypatch):
    """numba's on-disk cache of the kernel is keyed on the model.py and sensitivity.py code it compiles in too
    (numba alone keys it on kernel.py): the key is stable, changes when a kernel function of model.py changes
    (even by one constant), and is a cell of every compiled entry point's closure (numba hashes closure cells
    into its cache index). The entry points are cached (cache=True: numba reports a cache folder)."""
    from quadflow import model
    from quadflow import sensitivity as sens

    k0 = sens.core_code_key()
    assert k0 == sens.core_code_key() == ekf.KERNEL_KEY

    def helper_a(x):
        return 2.0 * x

    def helper_b(x):
        return 3.0 * x

    monkeypatch.setattr(model, "KERNEL_HELPERS", (*model.KERNEL_HELPERS, helper_a))
    ka = sens.core_code_key()
    monkeypatch.setattr(model, "KERNEL_HELPERS", (*model.KERNEL_HELPERS[:-1], helper_b))
    assert len({k0, ka, sens.core_code_key()}) == 3
    monkeypatch.setattr(sens, "CORE_FUNCTIONS", (*sens.CORE_FUNCTIONS[:-1], helper_a))
    assert sens.core_code_key() not in {k0, ka}
    assert ekf.KERNEL_KEY_INT == int(k0[:15], 16)
    for fn in (ekf.k_filter, ekf.k_transition, ekf.k_rts):
        py = getattr(fn, "py_func", fn)
        assert [c.cell_contents for c in py.__closure__] == [ekf.KERNEL_KEY_INT]
        if ekf.HAVE_NUMBA:
            assert fn.stats.cache_path  # cache=True (numba's NullCache has no folder)


def test_import_sets_no_environment_variable(tmp_path):
    """Importing and running the EKF changes no process-wide setting: no NUMBA_CACHE_DIR (numba's own cache
    locations, or the caller's NUMBA_CACHE_DIR)."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "QUADFLOW_CACHE_DIR")}
    code = ("import os; before = dict(os.environ); from quadflow.identify import ekf; ekf.warm_up(); "
            "print(sorted(set(os.environ.items()) ^ set(before.items())))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600,
                         cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_warm_up_compiles_or_loads_the_kernel():
    """warm_up() runs the compiled entry points on a tiny problem (it must not write outside its arrays)."""
    ekf.warm_up()
    ekf.warm_up()


def test_input_matrix_is_exact(rng):
    """B = df/d(u^2) from f(s, e_i) - f(s, 0) equals central differences of f in u, divided by 2 u, to 1e-6."""
    model = QuadModel(layout=PX4_QUAD_X)
    for s, u, th in _random_points(rng, 5):
        B = ekf.input_matrix(model, s, th)
        fd = np.empty((12, 4))
        for i in range(4):
            e = np.zeros(4)
            e[i] = 1e-6
            fd[:, i] = (model.f(0.0, s, u + e, th) - model.f(0.0, s, u - e, th)) / 2e-6 / (2 * u[i])
        np.testing.assert_allclose(B, fd, rtol=0, atol=1e-6 * (1 + np.abs(B).max()))


def test_command_resolution():
    """Whole-microsecond PWM through a spin range gives variance step^2/12 (step 1/800 here); float commands and a
    held clip level give 0."""
    rng = np.random.default_rng(3)
    n = 2000
    u = np.clip(0.6 + 0.2 * np.sin(np.linspace(0, 20, n))[:, None] + 0.02 * rng.standard_normal((n, 4)), 0.1, 0.99)
    u[:40, 0] = 0.1  # a controller's clip, held
    pwm = np.rint(1000 + 1000 * (0.15 + 0.8 * u))
    uq = ((pwm - 1000) / 1000 - 0.15) / 0.8
    var, info = ekf.command_resolution(uq)
    step = 1 / 800
    assert info["u2"] == pytest.approx(step, rel=1e-6)
    np.testing.assert_allclose(np.median(var[40:], axis=0), step**2 / 12, rtol=1e-6)
    assert np.all(var[:40, 0] == 0.0)
    var2, _ = ekf.command_resolution(u + 1e-7 * rng.standard_normal(u.shape))
    assert np.all(var2 == 0.0)
    # commands at the same recorded level share their error: covariance = variance, others 0
    uq[:, 1] = np.where(np.arange(n) % 2 == 0, uq[:, 0], uq[:, 1])
    C = ekf.command_covariance(uq, var)
    same = (uq[:, 0] == uq[:, 1]) & (var[:, 0] > 0)
    np.testing.assert_allclose(C[same, 0, 1], np.sqrt(var[same, 0] * var[same, 1]))
    assert np.all(C[~same & (uq[:, 0] != uq[:, 1]), 0, 1] == 0.0)
    np.testing.assert_array_equal(C[:, 2, 2], var[:, 2])
    assert np.all(np.linalg.eigvalsh(C[100]) >= -1e-18)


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
        ekf.k_transition(x, u, spec.Lu, spec.c, mix, 0.01, model.gravity, False, disc == "rk4", xn2, Phi2)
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


def _su_problem(flight):
    """The in-memory flight's problem with a command-resolution term switched on (PWM-like 1/800 steps)."""
    pb = ekf.build_problem(flight.slice(0.0, 3.0), known=MD)
    U = np.round(pb.U * 50) / 50  # coarse levels, so that some commands share one (correlated errors)
    return replace(pb, Su=ekf.command_covariance(U, np.full_like(U, (1 / 800) ** 2 / 12)))


def test_numpy_equals_numba(flight):
    """The compiled loop and the pure-numpy fallback give the same filter to 1e-9, command term included; the
    compiled RTS smoother equals the numpy one."""
    if not ekf.HAVE_NUMBA:
        pytest.skip("numba not installed: only the numpy backend exists")
    pb = _su_problem(flight)
    a = ekf.run_filter(pb, "numba", store=True)
    b = ekf.run_filter(pb, "numpy", store=True)
    np.testing.assert_allclose(a.X, b.X, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.Plast, b.Plast, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(a.NIS, b.NIS, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.Sd, b.Sd, rtol=1e-9, atol=0)
    np.testing.assert_allclose(ekf.smooth_states(a), ekf.rts_smoother(b.X, b.Pf, b.Xp, b.Pp, b.Phis)[0],
                               rtol=0, atol=1e-9)


def test_numpy_equals_filterpy(flight):
    """filterpy's ExtendedKalmanFilter on the same transition, Jacobian and (step-dependent) Q: same estimates
    to 1e-9."""
    pytest.importorskip("filterpy.kalman")
    pb = _su_problem(flight)
    ours = ekf.run_filter(pb, "numpy")
    X, P, _ = ekf.run_filterpy_reference(pb)
    np.testing.assert_allclose(ours.X, X, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.Plast, P, rtol=1e-8, atol=1e-14)


# ------------------------------------------------------------------------------------------------ in-memory flight
def test_recovers_parameters_within_uncertainty(result):
    """Simulate-then-identify (6 s, 6 channels): converged, each unknown within 4 sigma and 3 % of the truth."""
    assert result.method == "ekf"
    assert result.status == "converged", result.message
    assert "anchors given by the caller" in result.message
    for p in UNKNOWN:
        e = result.params[p]
        assert e.value is not None and e.std is not None and e.std > 0
        assert abs(e.value - e.truth) < 4 * e.std, (p, e.value, e.truth, e.std)
        assert abs(e.rel_error) < 0.03, (p, e.rel_error)
    assert result.params["m"].status == "known" and result.params["m"].value == TABLE1.m
    for g in GROUP_NAMES:
        assert abs(result.groups[g].rel_error) < 0.03


def test_states_and_diagnostics(result, flight):
    """Smoothed states well below the raw noise; diagnostics have the documented shapes; Q was adapted."""
    st = result.states
    assert list(st.columns) == ["t", *STATE_NAMES] and len(st) == flight.n
    mae_pos, mae_ang = state_mae(result, flight.S)
    assert mae_pos < 0.01 and mae_ang < 0.0015, (mae_pos, mae_ang)  # noise MAE would be 0.04 m / 0.008 rad
    d = result.diagnostics
    assert d["smoothed"]
    for p in UNKNOWN:
        h = d["param_history"][p]
        assert list(h.columns) == ["t", "value", "std"] and len(h) == flight.n
        assert h["std"].iloc[-1] < 0.3 * h["std"].iloc[0]  # the data informed it
        assert h["value"].iloc[-1] == pytest.approx(result.params[p].value, rel=1e-12)
    assert d["innovations"].shape == (flight.n - 1, 7)
    assert d["nis"].shape == (flight.n - 1,)
    assert d["steps_per_s"] > 0 and math.isfinite(d["log_likelihood"])
    assert d["estimated"] == list(UNKNOWN)
    pn = d["process_noise"]
    assert pn["mode"] == "adaptive" and set(pn["density"]) == {"pos", "vel", "att", "rate"}
    assert pn["command_sigma_scale"] == 0.0  # float commands: no resolution term


def test_smoother_beats_filter(flight, result):
    """RTS smoother (default) closer to the truth than the filtered states; same parameters."""
    r = ekf.fit(flight, known=MD, config=EKFConfig(smoother=False)).with_truth(flight.meta.true_params)
    err_f = state_mae(r, flight.S)[0]
    err_s = state_mae(result, flight.S)[0]
    assert err_s < 0.8 * err_f, (err_s, err_f)
    for p in UNKNOWN:
        assert r.params[p].value == pytest.approx(result.params[p].value, rel=1e-12)
    assert not r.diagnostics["smoothed"]


def test_nis_consistent_when_correctly_specified(result):
    """Correct model and R: mean NIS within its region, every channel's NIS and lag-1 autocorrelation too."""
    d = result.diagnostics
    lo, hi = d["nis_bounds"]
    assert d["nis_consistent"] and lo <= d["nis_mean"] <= hi
    assert 5.6 < d["nis_mean"] < 6.4
    ist = d["innovation_stats"]
    assert all(abs(v - 1) < 0.15 for v in ist["nis"].values()), ist["nis"]
    assert all(abs(v) < ist["lag1_tolerance"] for v in ist["lag1"].values()) and d["whiteness_ok"]


def test_nis_region_narrows_with_record_length():
    """The acceptance region is the chi-square region of m K degrees of freedom widened by nis_tol: its width
    falls as 1/sqrt(K) towards 2 nis_tol m; mean NIS 3.8 for m = 4 passes at K = 1500 (it did not before)."""
    widths = []
    for K in (100, 1000, 10000):
        _, (lo, hi), _ = ekf.nis_test(np.full(K, 4.0), 4, 0.01, 0.1)
        widths.append(hi - lo)
    assert widths[0] > widths[1] > widths[2] > 0.8
    assert (widths[0] - 0.8) / (widths[2] - 0.8) == pytest.approx(10.0, rel=0.05)
    assert ekf.nis_test(np.full(1500, 3.8), 4, 0.01, 0.1)[2]
    assert not ekf.nis_test(np.full(1500, 3.8), 4, 0.01, 0.0)[2]


def test_wrong_noise_is_flagged(flight):
    """R too small by 3x in sigma: with a fixed Q the NIS test fails; with the adapted Q (which can absorb it) the
    position innovations are coloured or their NIS is off - either way not_converged, with the reason."""
    mn = {"x": 0.05 / 3, "y": 0.05 / 3, "z": 0.05 / 3}
    r = ekf.fit(flight, known=MD, config=EKFConfig(meas_noise=mn, process_noise="fixed"))
    assert not r.diagnostics["nis_consistent"] and r.diagnostics["nis_mean"] > r.diagnostics["nis_bounds"][1]
    assert r.status == "not_converged" and "NIS" in r.message
    r2 = ekf.fit(flight, known=MD, config=EKFConfig(meas_noise=mn))
    assert r2.status == "not_converged", r2.message
    assert "not white" in r2.message or "NIS" in r2.message or "normalised innovation" in r2.message


def test_no_anchors_gives_groups_only(flight):
    """known None or {}: the five groups are estimated (within 4 sigma); physical parameters are None; the message
    says how to give anchors.

    Jz_over_Jx enters only through the bilinear gyroscopic terms (w_i w_j), where the first-order EKF has a
    known bias from the rate uncertainty (E[w_i w_j] != w_i w_j): on this aggressive flight measured by angles
    only, up to ~0.5 % (a few reported sigma). The test allows 4 sigma + 0.6 %.
    """
    for kn in (None, {}):
        r = ekf.fit(flight, known=kn).with_truth(flight.meta.true_params)
        assert r.diagnostics["estimated"] == list(GROUP_NAMES)
        assert "--known m=..,d=.." in r.message
        for p in ("m", "d", "Jx", "Jy", "Jz", "b", "k"):
            assert r.params[p].value is None and r.params[p].status == "unidentifiable"
        for g in GROUP_NAMES:
            e = r.groups[g]
            slack = 0.006 * e.truth if g == "Jz_over_Jx" else 0.0
            assert e.value is not None and abs(e.value - e.truth) < 4 * e.std + slack, (g, e.value, e.truth, e.std)
        assert r.status == "converged", r.message
        if kn is None:
            break


def test_anchors_only_from_known(flight, result):
    """meta.known_params and meta.true_params are never anchors: a flight carrying them is fitted like one that
    does not (groups), and the message says known_params were not used; an extra anchor given as known (Jz)
    shrinks the estimated set. Scrambled truth: identical estimates, sigma, status and states."""
    f2 = flight.with_meta(known_params={"m": 0.65, "d": 0.165, "Jz": 0.045})
    r = ekf.fit(f2, config=EKFConfig(process_noise="fixed"))
    assert r.diagnostics["estimated"] == list(GROUP_NAMES) and "not used as anchors" in r.message
    r = ekf.fit(flight, known={**MD, "Jz": 0.045}).with_truth(flight.meta.true_params)
    assert r.diagnostics["estimated"] == ["Jx", "Jy", "b", "k"]
    for p in ("Jx", "Jy", "b", "k"):
        e = r.params[p]
        assert abs(e.value - e.truth) < 4 * e.std
    r3 = ekf.fit(flight.with_meta(true_params=OTHER), known=MD)
    assert r3.status == result.status and r3.message == result.message
    for p in UNKNOWN:
        assert (r3.params[p].value, r3.params[p].std) == (result.params[p].value, result.params[p].std)
    pd.testing.assert_frame_equal(r3.states, result.states)


def test_gyro_channels_used_when_measured():
    f = make_flight(seed=2, duration=4.0, gyro_sigma=0.02)
    r = ekf.fit(f, known=MD)
    assert r.diagnostics["channels"][-3:] == ["w1", "w2", "w3"]
    assert r.diagnostics["innovations"].shape[1] == 1 + 9
    assert r.status == "converged", r.message


def test_yaw_wrap():
    """Yaw flying across +-pi, measured wrapped: the innovation is wrapped, the filter tracks continuously."""
    f = make_flight(seed=3, duration=4.0, psi0=math.pi - 0.05, yaw_amp=0.8)
    psi = f.S[:, 8]
    assert psi.max() > math.pi and psi.min() < math.pi  # the truth crosses pi
    r = ekf.fit(f, known=MD)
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
         EKFConfig(process_noise="fixed")),
        # far off and over-confident (5 % prior std): the filter cannot move far enough
        ({"Jx": 2 * truth.Jx, "Jy": 2 * truth.Jy, "Jz": 2 * truth.Jz, "b": 0.8 * truth.b, "k": 2 * truth.k},
         EKFConfig(initial_rel_std=0.05)),
    ]
    flagged = 0
    for init, cfg in cases:
        r = ekf.fit(flight, known=MD, initial=init, config=cfg).with_truth(truth)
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
    r = ekf.fit(flight, known=MD, initial={p: 4 * getattr(TABLE1, p) for p in UNKNOWN},
                config=EKFConfig(channels=("x", "y", "z"), process_noise="fixed"))
    assert r.status != "converged"
    if r.status == "failed":
        assert r.message.startswith("EKF diverged")
        assert all(e.value is None for e in r.params.values() if e.status != "known")
        assert all(e.value is None for e in r.groups.values())


def test_nominal_fallback_without_lsq(flight):
    r = ekf.fit(flight, known=MD, config=EKFConfig(use_lsq=False))
    assert r.diagnostics["initial_source"] == "nominal"
    assert r.status == "converged", r.message


def test_bounds(flight):
    """An estimate outside its bounds is not_converged; a bad initial guess is clipped into them."""
    r = ekf.fit(flight, known=MD, bounds={"Jx": (0.01, 0.02)}, config=EKFConfig(process_noise="fixed"))
    assert r.status == "not_converged" and "outside its bounds" in r.message
    assert any("clipped" in w for w in r.warnings)


# ------------------------------------------------------------------------------------------------ the user's path
def test_log_path_accuracy_and_calibration(log_cases, log_results):
    """tlog written from the simulation, read back, noise from the reader, m and d given: converged; errors within
    0.6 % (Jx, Jy), 1.5 % (Jz, k), 0.02 % (b) on 8 s flights (the benchmark's 15 s RMS: 0.08-0.26 %, b 0.003 %);
    |error| / sigma <= 3.5 for every parameter; smoothed states within 5 mm / 1 mrad MAE of the truth."""
    tol = {"Jx": 0.006, "Jy": 0.006, "Jz": 0.015, "b": 0.0002, "k": 0.015}
    for seed, r in log_results.items():
        sim, read = log_cases[seed]
        assert read.meta.noise_estimated and read.meta.true_params is None
        assert r.status == "converged", (seed, r.message)
        assert r.diagnostics["channels"] == list(STATE_NAMES)
        for p in UNKNOWN:
            e = r.params[p]
            assert abs(e.rel_error) < tol[p], (seed, p, e.rel_error)
            assert abs(e.value - e.truth) / e.std < 3.5, (seed, p, e.rel_error, e.std / e.value)
        pos, ang = state_mae(r, true_states_at(sim, read))
        assert pos < 0.005 and ang < 0.001, (seed, pos, ang)
        pn = r.diagnostics["process_noise"]
        assert pn["command_sigma_scale"] >= 1.0  # PWM in whole microseconds: the resolution term is on
        assert pn["command_step"]["u1"] == pytest.approx(1 / 800, rel=0.02)


def test_log_path_scrambled_truth_identical(log_cases, log_results):
    """The same log-read flight with other true parameters attached: identical estimates, sigma and status."""
    sim, read = log_cases[0]
    r = ekf.fit(read.with_meta(true_params=OTHER), known=MD)
    ref = log_results[0]
    assert r.status == ref.status
    for p in UNKNOWN:
        assert (r.params[p].value, r.params[p].std) == (ref.params[p].value, ref.params[p].std)


def test_log_without_velocities(log_cases):
    """The log's velocities removed (a log with attitude, rates and positions only): the filter uses the other
    channels, initialises the velocities from the positions, and still identifies (errors within 1 % / 2 %)."""
    sim, read = log_cases[1]
    states = read.states.copy()
    states[["vx", "vy", "vz"]] = np.nan
    meta = replace(read.meta, noise={k: v for k, v in read.meta.noise.items() if k not in ("vx", "vy", "vz")})
    f = Flight(read.t, read.inputs, states, read.measurements, meta)
    r = ekf.fit(f, known=MD).with_truth(sim.meta.true_params)
    assert "vx" not in r.diagnostics["channels"] and len(r.diagnostics["channels"]) == 9
    assert r.status in ("converged", "not_converged") and r.message
    tol = {"Jx": 0.01, "Jy": 0.01, "Jz": 0.02, "b": 0.002, "k": 0.02}
    for p in UNKNOWN:
        e = r.params[p]
        assert abs(e.rel_error) < tol[p] and abs(e.value - e.truth) < 4 * e.std, (p, e.rel_error, e.std)


def test_log_with_smooth_velocities(tmp_path):
    """Velocities written noise-free (an autopilot's smooth estimate): the reader's noise estimate for them is their
    float32 resolution; R starts at the floor (2 cm/s) and covariance matching lowers it to its lowest allowed
    value (r_min_vel, 1e-6 m/s). The horizontal velocities are then more precise than the filter allows (normalised
    innovation squares ~0.5: an upper bound on R, used conservatively) and are not tested; the other channels are
    consistent, so the fit converges (before: every such fit was not_converged, its joint mean NIS pulled below the
    band by the floored channels). Errors within the targets and |error| / sigma <= 3.5."""
    sim, read = log_path_case(tmp_path, 2, velocities="smooth")
    r = ekf.fit(read, known=MD).with_truth(sim.meta.true_params)
    d = r.diagnostics
    assert r.status == "converged", r.message
    ms = d["meas_sigma"]
    vch = [c for c in ("vx", "vy", "vz") if c in ms]
    assert vch and all(ms[c] < 0.002 for c in vch), ms
    untested = d["innovation_stats"]["untested_precise_channels"]
    assert untested and set(untested) <= set(vch), untested
    assert d["nis_channels"] == len(d["channels"]) - len(untested)
    lo, hi = d["nis_bounds"]
    assert lo <= d["nis_mean"] <= hi  # the tested channels' sum (per channel ~1)
    assert d["nis_mean_joint"] / len(d["channels"]) < d["nis_mean"] / d["nis_channels"]  # the floored pull it down
    assert all(f == 1.0 for f in d["sigma_inflation"]["whiteness"])  # normalised innovations of tested channels
    target = {"Jx": 0.005, "Jy": 0.005, "Jz": 0.01, "b": 0.0005, "k": 0.015}
    for p in UNKNOWN:
        e = r.params[p]
        assert abs(e.rel_error) <= target[p], (p, e.rel_error)
        assert abs(e.value - e.truth) <= 3.5 * e.std, (p, e.rel_error, e.std / e.value)


def test_log_path_calibration_distinct_flights(tmp_path):
    """Calibration on a few distinct flights (per-seed command dither), smooth and noisy velocities, 8 s each:
    every fit converged, every |error| / sigma <= 3.5, and RMS(error / sigma) over the 5 parameters x 3 flights
    of each mode within [0.3, 2.5] (the benchmark's 10 + 5 flights x 15 s: benchmarks/results/ekf.md)."""
    for vel in ("smooth", "noisy"):
        zs = []
        for seed in (11, 12, 13):
            sim, read = log_path_case(tmp_path, seed, velocities=vel, distinct=True)
            r = ekf.fit(read, known=MD).with_truth(sim.meta.true_params)
            assert r.status == "converged", (vel, seed, r.message)
            for p in UNKNOWN:
                e = r.params[p]
                z = (e.value - e.truth) / e.std
                assert abs(z) <= 3.5, (vel, seed, p, e.rel_error, e.std / e.value)
                zs.append(z)
        rms = math.sqrt(float(np.mean(np.square(zs))))
        assert 0.3 <= rms <= 2.5, (vel, rms, zs)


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


def test_config_is_frozen_and_validated():
    import dataclasses

    cfg = EKFConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.q_vel = 1.0  # type: ignore[misc]
    assert replace(cfg, q_vel=0.1).q_vel == 0.1
    with pytest.raises(ConfigError, match="process_noise"):
        EKFConfig(process_noise="data")
    with pytest.raises(ConfigError, match="q_bounds"):
        EKFConfig(q_bounds=(1.0, -1.0))
    with pytest.raises(ConfigError, match="adapt_max_steps"):
        EKFConfig(adapt_max_steps=5)
    with pytest.raises(ConfigError, match="r_floor_pos"):
        EKFConfig(r_floor_pos=-0.1)
    with pytest.raises(ConfigError, match="input_noise"):
        EKFConfig(input_noise="pwm")


def test_config_groups_and_flat_keywords():
    """Sub-configs and flat keywords build the same config; flat keywords override a given sub-config; to_dict
    is flat with every setting once; every sub-config validates its own fields."""
    from quadflow.identify.ekf import ConvergenceConfig, MeasurementNoiseConfig, ProcessNoiseConfig

    a = EKFConfig(q_vel=2e-3, r_floor_pos=0.02, conv_tail=0.3, smoother=False)
    b = EKFConfig(process=ProcessNoiseConfig(q_vel=2e-3), noise=MeasurementNoiseConfig(r_floor_pos=0.02),
                  convergence=ConvergenceConfig(conv_tail=0.3), smoother=False)
    assert a.to_dict() == b.to_dict() and a.process.q_vel == a.q_vel == 2e-3
    c = EKFConfig(process=ProcessNoiseConfig(q_vel=5.0, q_pos=3.0), q_vel=1.0)
    assert (c.process.q_vel, c.process.q_pos) == (1.0, 3.0)
    d = EKFConfig().to_dict()
    assert len(d) == 48 and d["q_bounds"] == [-2.0, 3.0] and d["channels"] is None
    with pytest.raises(ConfigError, match="conv_tail"):
        ConvergenceConfig(conv_tail=1.0)
    with pytest.raises(ConfigError, match="smoother"):
        EKFConfig(smoother="yes")
    with pytest.raises(ConfigError, match="process"):
        EKFConfig(process=MeasurementNoiseConfig())  # type: ignore[arg-type]


def test_diagnostics_are_typed_and_a_mapping(result):
    """The diagnostics are an EKFDiagnostics: typed fields, and a read-only mapping of the items present (log-only
    and failure items absent for a converged simulation fit)."""
    d = result.diagnostics
    assert isinstance(d, ekf.EKFDiagnostics)
    assert d["nis_mean"] == d.nis_mean and d.get("hover_check") is None and "whiteness" not in d
    assert "failed_step" not in d and set(d) == set(d.to_dict()) and len(d) == len(d.to_dict())
    with pytest.raises(KeyError):
        d["hover_check"]
    assert result.to_dict()["diagnostics"]["nis_mean"] == pytest.approx(d.nis_mean)


def test_defaults_by_flight_kind(flight):
    """Simulation: 6 channels, R = meta.noise as given (known), not adapted. The same flight declared a log
    (noise_estimated): every observed state (here the measured ones); R floored, adaptable."""
    pb = ekf.build_problem(flight, known=MD)
    assert pb.kind == "simulation" and pb.channels == ("x", "y", "z", "phi", "theta", "psi")
    np.testing.assert_array_equal(pb.sigma, [0.05] * 3 + [0.01] * 3)
    assert not np.any(pb.r_adapt)
    q = np.array([1e-4] * 3 + [1e-3] * 3 + [1e-4] * 3 + [1e-3] * 3 + [0.0] * 5)
    np.testing.assert_allclose(pb.Qd, q**2 * flight.dt)
    lg = flight.with_meta(noise_estimated=True, noise={"x": 1e-4, "y": 1e-4, "z": 1e-4, "phi": 0.01,
                                                       "theta": 0.01, "psi": 0.01})
    pl = ekf.build_problem(lg, known={})
    assert pl.kind == "log" and set(pl.floored) == {"x", "y", "z"} and np.all(pl.r_adapt)
    assert pl.sigma[0] == EKFConfig().r_floor_pos and pl.sigma[3] == 0.01  # the floor only raises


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
    assert d["process_noise"]["mode"] == "adaptive"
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
    """Where EKF and least squares disagree beyond cross_check_sigma on a log with coloured innovations, the
    reported std covers the difference."""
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
                    r_floor_vel=0.0, r_floor_att=0.0, r_floor_rate=0.0, input_noise="off")
    r = ekf.fit(log16.slice(0.0, 10.0), known={}, config=cfg)
    assert r.status == "failed"
    assert r.message.startswith("EKF diverged at step") and "t=" in r.message and "r_floor" in r.message
    assert all(e.value is None for e in r.groups.values())


def test_cross_check_unit():
    """cross_check_lsq: a 50 % disagreement of 10 sigma is a reason and enlarges that group's variance; a 1 %
    one of 10 sigma only enlarges it; agreement changes nothing."""
    spec = ekf.AugmentedSpec.build({})
    th = TABLE1.groups()
    z = np.log(th * np.array([1.5, 1.0, 1.01, 1.0, 1.0]))
    Cz = np.diag([0.01**2, 0.01**2, 0.0005**2, 0.01**2, 0.01**2])
    cov_l = np.diag((0.001 * th) ** 2)
    out, reasons, Cz2 = ekf.cross_check_lsq(spec, z, Cz, (th, cov_l), 4.0, 0.05)
    assert len(reasons) == 1 and "b_over_m" in reasons[0] and "db_over_Jy" not in reasons[0]
    assert Cz2[0, 0] == pytest.approx(Cz[0, 0] + math.log(1.5) ** 2)
    assert Cz2[2, 2] == pytest.approx(Cz[2, 2] + math.log(1.01) ** 2)
    np.testing.assert_array_equal(np.diag(Cz2)[[1, 3, 4]], np.diag(Cz)[[1, 3, 4]])
    assert out["b_over_m"]["rel_diff"] == pytest.approx(0.5)
