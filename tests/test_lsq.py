"""Least-squares (equation-error) identifier: exactness of its pieces, recovery, uncertainty, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadflow.errors import ConfigError, IdentificationError
from quadflow.flight import Flight, FlightMeta
from quadflow.identify import lsq
from quadflow.identify.lsq import equations, groups
from quadflow.model import OUTPUT_NAMES, STATE_NAMES, QuadModel
from quadflow.numerics import rates_from_euler
from quadflow.params import GROUP_NAMES, PARAM_NAMES, TABLE1
from quadflow.sources import cosim

TRUTH = TABLE1.groups()
HELD_OUT_SEEDS = range(1000, 1004)
"""Noise seeds for the accuracy tests: not the seeds 0-19 that the LSQConfig defaults were tuned on."""
ZERO_NOISE = {c: 0.0 for c in OUTPUT_NAMES}


@pytest.fixture(scope="module")
def clean_flight() -> Flight:
    return cosim.fly("paper", noise=ZERO_NOISE, seed=0)


@pytest.fixture(scope="module")
def noisy_flights() -> list[Flight]:
    # the paper scenario: 15 s at 100 Hz, sigma 0.05 m on positions, 0.01 rad on angles; held-out seeds
    return [cosim.fly("paper", seed=s) for s in HELD_OUT_SEEDS]


@pytest.fixture(scope="module")
def noisy_fits(noisy_flights) -> list:
    return [lsq.fit(f, config=lsq.LSQConfig(free_run=False)) for f in noisy_flights]


# ---------------------------------------------------------------- the pieces are exact


def test_regressors_reproduce_model_f(rng):
    """The regressors come from QuadModel.f: f = thrust*b/m - g e3 and torque*G + coupling*c exactly."""
    m = QuadModel()
    S = rng.normal(size=(50, 12)) * 0.5
    U = rng.uniform(0.3, 0.9, size=(50, 4))
    th = TRUTH * rng.uniform(0.7, 1.3, size=5)
    reg = equations._regressors(m, S, U)
    f = m.f(0.0, S, U, th)
    c = groups.coupling_coefficients(th[1], th[2], th[4])
    np.testing.assert_allclose(reg["thrust"] * th[0] - np.array([0, 0, m.gravity]), f[:, 3:6], atol=1e-12)
    np.testing.assert_allclose(reg["torque"] * th[1:4] + reg["coupling"] * c, f[:, 9:12], atol=1e-12)


def test_coupling_jacobian_is_the_derivative_of_the_coupling_coefficients(rng):
    """groups.coupling_jacobian (read off the model's Jacobian) against central differences of the coefficients."""
    for _ in range(5):
        gx, gy, rz = TRUTH[[1, 2, 4]] * rng.uniform(0.5, 1.5, size=3)
        J = groups.coupling_jacobian(gx, gy, rz)
        fd = np.empty((3, 3))
        for j in range(3):
            v = np.array([gx, gy, rz])
            h = 1e-6 * v[j]
            vp, vm = v.copy(), v.copy()
            vp[j] += h
            vm[j] -= h
            fd[:, j] = (groups.coupling_coefficients(*vp) - groups.coupling_coefficients(*vm)) / (2 * h)
        np.testing.assert_allclose(J, fd, rtol=1e-7, atol=1e-10)


def test_thrust_regressor_angle_derivative_is_the_model_jacobian(rng):
    """What _eiv_thrust uses as d thrust / d alpha (the model's A at b/m = 1) is the derivative of the regressor."""
    from quadflow import sensitivity

    m = QuadModel()
    S = rng.normal(size=(20, 12)) * 0.5
    U = rng.uniform(0.3, 0.9, size=(20, 4))
    A, _ = sensitivity.model_jacobians(m, S, U, np.array([1.0, 1.0, 1.0, 1.0, 2.0]))
    for j in range(3):
        h = 1e-6
        Sp, Sm = S.copy(), S.copy()
        Sp[:, 6 + j] += h
        Sm[:, 6 + j] -= h
        fd = (equations._regressors(m, Sp, U)["thrust"] - equations._regressors(m, Sm, U)["thrust"]) / (2 * h)
        np.testing.assert_allclose(A[:, 3:6, 6 + j], fd, rtol=1e-7, atol=1e-8)


def test_rates_from_euler_inverts_model_euler_rate_matrix(rng):
    m = QuadModel()
    S = rng.normal(size=(40, 12)) * 0.6
    ad = m.f(0.0, S, np.full((40, 4), 0.5), TRUTH)[:, 6:9]
    np.testing.assert_allclose(rates_from_euler(S[:, 6:9], ad), S[:, 9:12], atol=1e-12)


@pytest.mark.parametrize("J", [4, 7, 30])
def test_kernel_discrete_identities(J):
    """sum c2 y = int g y'' exactly for y = a + b t + t^2/2 (y'' = 1: int g = sum w); -sum c1 dbar = int g delta'."""
    dt = 0.01
    c2, c1, w = equations._kernel(J, dt)
    tau = np.arange(-J, J + 1) * dt
    y = 3.0 + 2.0 * tau + 0.5 * tau**2
    assert float(c2 @ y) == pytest.approx(float(w.sum()), rel=1e-10)
    assert abs(float(c2.sum())) < 1e-10 and abs(float(c2 @ tau)) < 1e-12
    # delta = 1 + 2 tau (delta' = 2): interval means are the midpoints, and -sum c1 dbar = int g delta' = 2 int g
    dbar = 1.0 + 2.0 * 0.5 * (tau[1:] + tau[:-1])
    assert -float(c1 @ dbar) == pytest.approx(2.0 * float(w.sum()), rel=1e-10)


# ---------------------------------------------------------------- recovery


def test_noiseless_paper_mission_recovers_groups(clean_flight):
    """Tolerance: 0.05 % per group on exact data (the brief asks for 0.5 %; measured ~0.001 %)."""
    r = lsq.fit(clean_flight)
    assert r.status == "converged", r.message
    err = np.abs(r.theta - TRUTH) / TRUTH
    assert np.all(err < 5e-4), dict(zip(GROUP_NAMES, err))
    assert r.states.shape == (clean_flight.n, 13) and list(r.states.columns[:2]) == ["t", "x"]
    # a correct model started from the smoothed first state tracks for a while
    assert r.diagnostics["free_run_divergence_s"] is None or r.diagnostics["free_run_divergence_s"] > 3.0


def test_noiseless_x_frame_recovers_groups():
    """The regressors follow the layout's mixer (QuadModel.mix): PX4 quad-X, exact data, 0.05 % per group."""
    from quadflow.params import PX4_QUAD_X

    r = lsq.fit(cosim.fly("paper", layout=PX4_QUAD_X, noise=ZERO_NOISE, seed=0),
                config=lsq.LSQConfig(free_run=False))
    assert r.status == "converged"
    assert np.all(np.abs(r.theta - TRUTH) / TRUTH < 5e-4)


def test_noisy_paper_mission_within_reported_sigma(noisy_fits):
    """Paper noise: each group within 4 reported sigma for every seed; errors below 3 % (b/m below 0.1 %)."""
    for r in noisy_fits:
        assert r.status == "converged", r.message
        sd = np.sqrt(np.diag(r.theta_cov))
        z = (r.theta - TRUTH) / sd
        assert np.all(np.abs(z) < 4.0), dict(zip(GROUP_NAMES, z))
        err = np.abs(r.theta - TRUTH) / TRUTH
        assert np.all(err < 0.03) and err[0] < 1e-3, dict(zip(GROUP_NAMES, err))


def test_reported_sigma_is_not_absurdly_small(noisy_fits):
    """Over 4 seeds the RMS z-score of every group stays below 2.5 (a covariance that ignored the correlation of
    overlapping kernel windows would be ~10x too small and give z of ~10), and above 0.2 (not absurdly large)."""
    Z = np.array([(r.theta - TRUTH) / np.sqrt(np.diag(r.theta_cov)) for r in noisy_fits])
    rmsz = np.sqrt(np.mean(Z**2, axis=0))
    assert np.all(rmsz < 2.5) and np.all(rmsz > 0.2), dict(zip(GROUP_NAMES, rmsz))


def test_unidentifiable_without_anchors_determined_with_m_d(noisy_flights):
    f = noisy_flights[0]
    r0 = lsq.fit(f, known={}, config=lsq.LSQConfig(free_run=False))
    for p in PARAM_NAMES:
        assert r0.params[p].value is None and r0.params[p].status == "unidentifiable"
    r1 = lsq.fit(f, known={"m": 0.65, "d": 0.165}, config=lsq.LSQConfig(free_run=False))
    for p in PARAM_NAMES:
        e = r1.params[p]
        assert e.value is not None, p
        assert abs(e.value - getattr(TABLE1, p)) / getattr(TABLE1, p) < 0.03, (p, e.value)
    assert r1.params["m"].status == "known" and r1.known == {"m": 0.65, "d": 0.165}


def test_group_bounds_are_enforced(clean_flight):
    r = lsq.fit(clean_flight, bounds={"b_over_m": (5.0, 5.3)}, config=lsq.LSQConfig(free_run=False))
    assert r.theta[0] == pytest.approx(5.3, rel=1e-9)
    assert any("b_over_m estimate is at its bound" in w for w in r.warnings)


# ---------------------------------------------------------------- weak excitation and bad input


def _synthetic(U: np.ndarray, dt: float = 0.01, **meta) -> Flight:
    m = QuadModel()
    S = m.simulate(np.array([0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0]), U[:-1], dt, TRUTH)
    # the outputs measured without noise (a simulation's states are its truth, never data for an identifier)
    meas = {c: S[:, STATE_NAMES.index(c)] for c in OUTPUT_NAMES}
    return Flight(np.arange(len(U)) * dt, U, S, meas, FlightMeta(true_params=TABLE1, **meta))


def test_no_rotational_excitation_is_not_converged():
    """Equal commands on all rotors (vertical motion only): the torque groups are not excited."""
    n = 600
    u = QuadModel().hover_command(TRUTH) * (1.0 + 0.05 * np.sin(np.arange(n) * 0.05))
    r = lsq.fit(_synthetic(np.repeat(u[:, None], 4, axis=1)), config=lsq.LSQConfig(free_run=False))
    assert r.status == "not_converged" and "no excitation" in r.message
    assert r.groups["b_over_m"].value == pytest.approx(TRUTH[0], rel=1e-3)  # thrust still identified
    for g in ("db_over_Jx", "db_over_Jy", "k_over_Jz", "Jz_over_Jx"):
        assert r.groups[g].value is None and r.groups[g].std is None, g  # withheld, never a placeholder number
    assert r.derived["hover_command"].value is not None and r.derived["Jy_over_Jx"].value is None
    assert np.isfinite(r.theta[0]) and np.all(np.isnan(r.theta[1:]))  # no placeholder numbers in the raw vector
    lin = dict(zip(r.diagnostics["linear_names"], r.diagnostics["linear_estimate"]))
    assert lin["b_over_m"] == pytest.approx(TRUTH[0], rel=1e-3)
    for name in r.diagnostics["unexcited"]:  # dropped regressor columns: NaN, not the 1.0 / 0 placeholders
        assert np.isnan(lin[name]), name
    assert {"db_over_Jx", "db_over_Jy", "k_over_Jz"} <= set(r.diagnostics["unexcited"])


def test_bad_input_errors(clean_flight):
    with pytest.raises(ConfigError, match="unknown known parameter"):
        lsq.fit(clean_flight, known={"mass": 0.65})
    with pytest.raises(ConfigError, match="LSQConfig"):
        lsq.fit(clean_flight, config={"window_coef": 3})  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="window_coef"):
        lsq.LSQConfig(window_coef=-1.0)
    with pytest.raises(IdentificationError, match="lasts"):
        lsq.fit(clean_flight.slice(0.0, 0.5))
    n = 300
    with pytest.raises(IdentificationError, match="constant"):
        lsq.fit(_synthetic(np.full((n, 4), QuadModel().hover_command(TRUTH))))
    meas = clean_flight.measurements
    meas.loc[100, "theta"] = np.nan
    bad = Flight(clean_flight.t, clean_flight.inputs, clean_flight.states, meas, clean_flight.meta)
    with pytest.raises(IdentificationError, match="theta"):
        lsq.fit(bad)
    with pytest.raises(IdentificationError, match="input kind"):
        lsq.fit(clean_flight.with_meta(input_kind="rotor_speed"))


def test_short_flight_kernel_shrinks_to_fit():
    """A 2 s flight: kernels are clipped to duration/6 and the fit still runs."""
    f = cosim.fly("paper", duration=2.0, noise=ZERO_NOISE)
    r = lsq.fit(f, config=lsq.LSQConfig(free_run=False))
    w = r.diagnostics["windows_s"]
    assert w["h_trans"] <= 2.0 / 6 + 1e-9 and r.groups["b_over_m"].value is not None


def test_noise_estimate_from_data(rng):
    y = np.cumsum(rng.normal(size=(3000, 2)) * 1e-3, axis=0) * 0.01 + rng.normal(size=(3000, 2)) * [0.05, 0.01]
    np.testing.assert_allclose(lsq.estimate_noise(y), [0.05, 0.01], rtol=0.08)


# ---------------------------------------------------------------- what the flight has, model error, messages


class _DragPlant(cosim.PythonPlant):
    """The model plus linear drag ``-cd v`` on the velocities (RK4): what other simulators and real vehicles have."""

    def __init__(self, cd: float) -> None:
        super().__init__()
        self.cd = cd

    def step(self, u, dt):
        u = np.asarray(u, dtype=float)
        m, th, s = self._model, self._theta, self._s

        def f(x):
            d = np.array(m.f(0.0, x, u, th), dtype=float)
            d[3:6] -= self.cd * x[3:6]
            return d

        k1 = f(s)
        k2 = f(s + 0.5 * dt * k1)
        k3 = f(s + 0.5 * dt * k2)
        k4 = f(s + dt * k3)
        self._s = s + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return self._s.tolist()


def _with_channels(f: Flight, channels: tuple[str, ...], sigma: dict[str, float], seed: int) -> Flight:
    """The flight's truth measured on ``channels`` only, with white noise ``sigma``, declared in meta.noise."""
    rng = np.random.default_rng(seed)
    S = f.S
    meas = {c: S[:, STATE_NAMES.index(c)] + sigma[c] * rng.standard_normal(f.n) for c in channels}
    return Flight(f.t, f.inputs, f.states, meas, f.meta.__class__(**{
        **{k: getattr(f.meta, k) for k in f.meta.__dataclass_fields__}, "noise": {c: sigma[c] for c in channels}}))


SIG = {"x": 0.05, "y": 0.05, "z": 0.05, "vx": 0.05, "vy": 0.05, "vz": 0.05, "phi": 0.01, "theta": 0.01, "psi": 0.01}


def test_without_positions_b_over_m_comes_from_the_velocities(clean_flight):
    """No positions, velocities measured (0.05 m/s): b/m from int g v' = -int g' v, within 4 sigma and 0.1 %."""
    f = _with_channels(clean_flight, ("vx", "vy", "vz", "phi", "theta", "psi"), SIG, seed=1)
    r = lsq.fit(f, config=lsq.LSQConfig(free_run=False))
    assert r.status == "converged", r.message
    assert r.diagnostics["translational_data"] == "velocities"
    sd = np.sqrt(np.diag(r.theta_cov))
    z = (r.theta - TRUTH) / sd
    assert np.all(np.abs(z) < 4.0), dict(zip(GROUP_NAMES, z))
    assert abs(r.theta[0] / TRUTH[0] - 1) < 1e-3


def test_attitude_only_gives_the_torque_groups_and_says_why_not_b_over_m(clean_flight):
    f = _with_channels(clean_flight, ("phi", "theta", "psi"), SIG, seed=2)
    r = lsq.fit(f, config=lsq.LSQConfig(free_run=False))
    assert r.status == "not_converged" and "no positions or velocities" in r.message
    assert np.isnan(r.theta[0]) and np.all(np.isfinite(r.theta[1:4]))
    assert np.all(np.abs(r.theta[1:4] / TRUTH[1:4] - 1) < 0.03)
    with pytest.raises(IdentificationError, match="no attitude data"):
        lsq.fit(_with_channels(clean_flight, ("x", "y", "z"), SIG, seed=3))


def test_unmodelled_drag_is_estimated_and_does_not_bias_b_over_m():
    """Linear drag 0.3 1/s in the plant: least squares estimates it as a nuisance (warning) and b/m stays within 3
    sigma; without the drag column b/m is off by ~0.3 % (many sigma): why the default includes it."""
    f = cosim.fly("paper", plant=_DragPlant(0.3), seed=1001)
    r = lsq.fit(f, config=lsq.LSQConfig(free_run=False))
    d = r.diagnostics["drag"]
    assert d["value"] == pytest.approx(0.3, abs=4 * d["std"] + 0.01)
    assert any("linear drag" in w for w in r.warnings)
    sd0 = math.sqrt(r.theta_cov[0, 0])
    assert abs(r.theta[0] - TRUTH[0]) < 3 * sd0
    r0 = lsq.fit(f, config=lsq.LSQConfig(free_run=False, drag=False))
    assert abs(r0.theta[0] / TRUTH[0] - 1) > 0.002 and r0.diagnostics["drag"] is None


def test_messages_say_what_went_wrong_and_what_to_do(clean_flight, noisy_fits):
    """Converged: what was done. A motor order that flips the roll torque: d·b/Jx physically impossible (withheld,
    the other groups stand), the message naming the layout to check."""
    assert noisy_fits[0].message.startswith("converged: ") and "equation windows" in noisy_fits[0].message
    U = clean_flight.U[:, [0, 3, 2, 1]]  # motors 2 and 4 swapped: the roll torque changes sign
    bad = Flight(clean_flight.t, U, clean_flight.states, clean_flight.measurements, clean_flight.meta)
    r = lsq.fit(bad, config=lsq.LSQConfig(free_run=False))
    assert r.status == "converged" and r.groups["db_over_Jx"].status == "physically impossible"
    assert r.groups["b_over_m"].status == "identified"
    assert "db_over_Jx came out" in r.message and "not positive" in r.message and "layout" in r.message
    assert "well conditioned" not in r.message


def test_sigma_accounts_for_correlated_errors():
    """AR(1)-correlated measurement noise (coefficient 0.8 per sample, same marginal sigma as the paper's):
    the residual check sees the excess (variance ratio > 10, warning) and the groups stay within 3 sigma."""
    f = cosim.fly("paper", seed=1002, noise=ZERO_NOISE)
    rng = np.random.default_rng(9)
    sig = {c: SIG[c] for c in OUTPUT_NAMES}
    meas = {}
    for c in OUTPUT_NAMES:
        e = rng.standard_normal(f.n)
        x = np.empty(f.n)
        x[0] = e[0]
        for i in range(1, f.n):
            x[i] = 0.8 * x[i - 1] + 0.6 * e[i]
        meas[c] = f.S[:, STATE_NAMES.index(c)] + sig[c] * x
    fl = Flight(f.t, f.inputs, f.states, meas, f.meta.__class__(**{
        **{k: getattr(f.meta, k) for k in f.meta.__dataclass_fields__}, "noise": {}}))  # noise from the data
    r = lsq.fit(fl, config=lsq.LSQConfig(free_run=False))
    assert r.status == "converged", r.message
    infl = r.diagnostics["covariance_inflation"]
    assert max(infl[b]["hac_ratio_max"] for b in ("trans", "rot1", "rot2", "rot3")) > 10
    assert any("vary" in w and "than the measurement noise explains" in w for w in r.warnings)
    z = (r.theta - TRUTH) / np.sqrt(np.diag(r.theta_cov))
    assert np.all(np.abs(z) < 3.0), dict(zip(GROUP_NAMES, z))


# ---------------------------------------------------------------- noise-free logs: quadrature and command rounding


def test_kernel_integral_is_exact_for_quadratic_factors():
    """Simpson per interval: int g f for g the piecewise-linear kernel and f quadratic over each interval is exact;
    a factor held over each interval gives the interval weights w of _kernel."""
    J, dt = 7, 0.01
    n = 2 * J + 1
    _, _, w = equations._kernel(J, dt)
    t = np.arange(n) * dt
    f = lambda x: 0.3 + 2.0 * x - 5.0 * x**2  # noqa: E731
    got = equations._kernel_integral(f(t[:-1]), f(t[:-1] + 0.5 * dt), f(t[1:]), J, dt)
    s = np.arange(-J, J + 1) / J
    G = (1.0 - s * s) ** 4
    fine = np.linspace(0.0, t[-1], 200 * (n - 1) + 1)
    exact = np.trapezoid(np.interp(fine, t, G) * f(fine), fine)
    assert got.shape == (1,) and got[0] == pytest.approx(exact, rel=1e-7)
    c = np.linspace(1.0, 2.0, n - 1)
    assert equations._kernel_integral(c, c, c, J, dt)[0] == pytest.approx(float(c @ w), rel=1e-12)


def test_command_resolution_follows_the_readers_thrust_curve():
    """Whole PWM microseconds: sigma = |du/dPWM| / sqrt(12) from meta.thrust_curve (expo 1: u = a, 1/800 per us;
    expo 0.5: the curve's derivative, checked by finite differences); saturated samples 0; no curve: the grid."""
    pwm = np.arange(1200, 1900, 1, dtype=float)
    tc = {"kind": "ardupilot", "out_min": 1000.0, "out_max": 2000.0, "spin_min": 0.15, "spin_max": 0.95,
          "expo": 1.0, "u_mode": "sqrt_thrust"}
    a = ((pwm - 1000.0) / 1000.0 - 0.15) / 0.8
    U = np.column_stack([a] * 4)
    sig, how = equations.command_resolution(U, tc)
    assert np.allclose(sig, 1.0 / 800.0 / math.sqrt(12.0), rtol=1e-9) and "thrust curve" in how
    e = 0.5
    u_of = lambda p: np.sqrt((1 - e) * (((p - 1000.0) / 1000.0 - 0.15) / 0.8)  # noqa: E731
                             + e * (((p - 1000.0) / 1000.0 - 0.15) / 0.8) ** 2)
    U2 = np.column_stack([u_of(pwm)] * 4)
    sig2, _ = equations.command_resolution(U2, {**tc, "expo": e})
    fd = (u_of(pwm + 0.5) - u_of(pwm - 0.5)) / math.sqrt(12.0)
    assert np.allclose(sig2[:, 0], fd, rtol=1e-4)
    U3 = U.copy()
    U3[:3, 0] = 1.0
    assert np.all(equations.command_resolution(U3, tc)[0][:3, 0] == 0.0)
    sig4, how4 = equations.command_resolution(U[::7], {})  # no curve: the grid step of the data (7 us here)
    assert np.allclose(sig4, 7.0 / 800.0 / math.sqrt(12.0), rtol=1e-6) and "grid" in how4


def _exact_flight(seed: int, round_pwm: bool) -> Flight:
    """The paper mission's true states as noise-free measurements (noise from the data), commands optionally rounded
    to whole PWM microseconds with ArduPilot's mapping (as a tlog / DataFlash log holds them)."""
    from dataclasses import replace as _replace

    import pandas as pd

    from quadflow.control import Excitation

    exc = Excitation(kind="multisine", amplitude=0.003, f_min=0.5, f_max=8.0, n_freqs=12, t_start=2.0,
                     seed=10_000 + seed)
    f = cosim.fly("paper", seed=seed, excitation=exc)
    meas = {c: f.S[:, STATE_NAMES.index(c)] for c in OUTPUT_NAMES}
    U = f.U
    tc: dict = {}
    if round_pwm:
        U = (np.rint(1000.0 + 1000.0 * (0.15 + 0.8 * U)) / 1000.0 - 1.15) / 0.8
        tc = {"kind": "ardupilot", "out_min": 1000.0, "out_max": 2000.0, "spin_min": 0.15, "spin_max": 0.95,
              "expo": 1.0, "u_mode": "sqrt_thrust"}
    inputs = pd.DataFrame(U, columns=f.inputs.columns)
    return Flight(f.t, inputs, f.states, meas, _replace(f.meta, noise={}, noise_estimated=True, thrust_curve=tc))


def test_exact_data_has_no_quadrature_bias():
    """Exact float64 states and commands: the Simpson/Hermite interval quadrature leaves b/m within 2e-6 (the plain
    midpoint rule was off by 2.2e-5 here) and every group within 2e-5."""
    r = lsq.fit(_exact_flight(1001, round_pwm=False), config=lsq.LSQConfig(free_run=False))
    err = np.abs(r.theta - TRUTH) / TRUTH
    assert err[0] < 2e-6 and np.all(err < 2e-5), dict(zip(GROUP_NAMES, err))


def test_sigma_covers_pwm_rounding_of_noise_free_commands():
    """Noise-free channels, commands in whole PWM microseconds: sigma comes from the commands' rounding (errors in
    variables), not from the (float) resolution of the channels: |z| < 4 on every group of two flights (before
    the command term, z reached 10-40 and sigma ~2e-6 relative on b/m)."""
    for seed in (1001, 1003):
        r = lsq.fit(_exact_flight(seed, round_pwm=True), config=lsq.LSQConfig(free_run=False))
        assert r.status == "converged", r.message
        z = (r.theta - TRUTH) / np.sqrt(np.diag(r.theta_cov))
        assert np.all(np.abs(z) < 4.0), (seed, dict(zip(GROUP_NAMES, z)))
        assert r.diagnostics["eiv_var_commands"]["b_over_m"] > 0
        assert "thrust curve" in r.diagnostics["command_resolution"]["method"]


def test_an_impossible_torque_group_makes_the_other_torque_groups_unreliable(clean_flight):
    """Motors renumbered by a quarter turn (a layout/motor-order mismatch): some torque groups come out negative
    (physically impossible) and the positive one beside them is wrong; it must not be labelled identified or weak
    (it would enter summaries), and its theta is NaN so the EKF/PINN do not start from it. b/m stands."""
    U = clean_flight.U[:, [1, 2, 3, 0]]
    bad = Flight(clean_flight.t, U, clean_flight.states, clean_flight.measurements, clean_flight.meta)
    r = lsq.fit(bad, config=lsq.LSQConfig(free_run=False))
    torque = ("db_over_Jx", "db_over_Jy", "k_over_Jz", "Jz_over_Jx")
    st = {g: r.groups[g].status for g in torque}
    assert "physically impossible" in st.values(), st
    for g in torque:
        assert st[g] in ("physically impossible", "not determined", "unreliable"), (g, st[g])
        assert not np.isfinite(r.theta[GROUP_NAMES.index(g)]) or st[g] != "unreliable"
    assert r.groups["b_over_m"].status == "identified"
    assert r.derived["hover_thrust"].status == "identified"


def test_jz_over_jx_is_mapped_when_only_k_over_jz_is_withheld(clean_flight):
    """Jz/Jx enters through d·b/Jx, d·b/Jy and the roll/pitch coupling only: a yaw equation that does not fit
    (yaw spin directions flipped) withholds k/Jz and must leave Jz/Jx mapped."""
    import dataclasses

    lay = clean_flight.meta.layout
    flipped = dataclasses.replace(lay, yaw_sign=tuple(-s for s in lay.yaw_sign))
    meta = dataclasses.replace(clean_flight.meta, layout=flipped)
    bad = Flight(clean_flight.t, clean_flight.U, clean_flight.states, clean_flight.measurements, meta)
    r = lsq.fit(bad, config=lsq.LSQConfig(free_run=False))
    assert r.groups["k_over_Jz"].status == "physically impossible"
    assert r.groups["Jz_over_Jx"].value is not None and r.groups["Jz_over_Jx"].status != "not determined"
    truth = clean_flight.meta.true_params.groups()
    assert abs(r.groups["db_over_Jx"].value / truth[1] - 1) < 0.01
