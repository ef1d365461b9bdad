"""PINN identifier: simulate-then-identify, the log path, identifiability rules, gamma, determinism, bad input.

Budgets are small (3-3.5 s flights, twelve to fourteen 0.25 s windows, ``PINNConfig.fast()``: a few seconds of CPU
per fit). The in-process flight is the paper mission's 6-9 s segment (co-simulation, Table-1 truth, x y z phi theta
psi measured with 0.05 m / 0.01 rad); the log-path flights are the 6-9.5 s segment of the same mission flown on an
ArduPilot quad X with all 12 states noisy (or the velocities noise-free), written as a tlog by quadflow's writer
and read back with ``load_source`` exactly as a user's log. The first seconds of the mission hover and do not
excite the torque groups.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from quadflow.errors import ConfigError, FlightError, IdentificationError
from quadflow.flight import Flight
from quadflow.identify import pinn
from quadflow.identify.pinn import PINNConfig
from quadflow.model import STATE_NAMES, QuadModel
from quadflow.params import ARDUPILOT_QUAD_X, GROUP_NAMES, PARAM_NAMES, TABLE1, QuadParams

cosim = pytest.importorskip("quadflow.sources.cosim")

FAST = PINNConfig.fast()
TINY = FAST.with_(pretrain_iters=40, ramp_levels=1, ramp_iters=20, lbfgs_iters=40, refit_iters=0, covariance=False,
                  polish_iters=0)  # for tests of plumbing only
TRUE = TABLE1.groups()
# Stated tolerances for the short test flight (3 s): relative error of each group. The output-error Cramer-Rao
# bound of this segment is 0.09 % (b/m), 0.6 %, 0.6 %, 0.3 %, 0.9 % (1 sigma); the small test budget adds
# optimisation error, so the test asks for the reported 4 sigma or these limits, whichever is larger.
TOL = np.array([0.005, 0.03, 0.03, 0.02, 0.05])


@pytest.fixture(scope="module")
def flight() -> Flight:
    return cosim.fly(mission="paper", seed=3, duration=9.5).slice(6.0, 9.0)


@pytest.fixture(scope="module")
def result(flight):
    return pinn.fit(flight, config=FAST)


def _rel(theta: np.ndarray) -> np.ndarray:
    return (np.asarray(theta) - TRUE) / TRUE


def test_recovers_groups_within_uncertainty_or_tolerance(result):
    assert result.method == "pinn"
    assert result.theta_cov is not None
    std = np.sqrt(np.diag(result.theta_cov))
    err = np.abs(result.theta - TRUE)
    allowed = np.maximum(4.0 * std, TOL * TRUE)
    assert np.all(err <= allowed), f"errors {_rel(result.theta)} allowed {allowed / TRUE}"
    # the reported standard deviations are plausible (not absurdly small or large)
    assert np.all(std / TRUE > 1e-5) and np.all(std / TRUE < 0.2)


def test_reconstructed_states_on_the_grid(result, flight):
    st = result.states
    assert list(st.columns) == ["t", *flight.states.columns]
    assert len(st) == flight.n
    S = st[list(flight.states.columns)].to_numpy()
    mae = np.mean(np.abs(S - flight.S), axis=0)
    # noise is 0.05 m / 0.01 rad: the reconstruction must beat it clearly
    assert np.all(mae[:3] < 0.015), mae[:3]
    assert np.all(mae[6:9] < 0.004), mae[6:9]


def test_diagnostics_and_status(result):
    d = result.diagnostics
    for key in ("history", "final_losses", "timing_s", "device", "n_windows", "theta_init", "init_source"):
        assert key in d
    assert set(d["history"]) >= {"fit", "ramp", "lbfgs"}
    assert d["history"]["lbfgs"].shape[1] == len(d["history_columns"])
    assert d["n_windows"] == 12  # 3 s in windows of 0.25 s
    assert d["device"] == "cpu" or d["device"].startswith("cuda")
    assert {"data", "physics", "continuity", "total"} <= set(d["final_losses"])
    assert result.status in ("converged", "not_converged")
    assert result.message
    # the output-error refinement ran and converged; the networks' own estimate is kept
    oe = d["output_error"]
    assert oe["applied"] and oe["converged"] and oe["step_over_std"] < 0.01
    np.testing.assert_array_equal(result.theta, oe["theta"])
    assert len(d["theta_pinn"]) == 5 and "output_error" in d["timing_s"]


def test_told_nothing_reports_groups_only(result):
    for p in PARAM_NAMES:
        assert result.params[p].value is None, p
        assert result.params[p].status == "unidentifiable"
    for g in GROUP_NAMES:
        assert result.groups[g].value is not None


def test_known_m_d_derives_physical_params(flight):
    r = pinn.fit(flight, known={"m": 0.65, "d": 0.165}, config=FAST.with_(parameterisation="physical", refit_iters=0))
    assert r.params["m"].value == 0.65 and r.params["m"].status == "known"
    for p, tol in (("b", 0.005), ("Jx", 0.03), ("Jy", 0.03)):
        v = r.params[p].value
        assert v is not None and abs(v - getattr(TABLE1, p)) / getattr(TABLE1, p) < tol, (p, v)
    assert r.params["Jx"].std is not None and r.params["Jx"].std > 0


def test_thirty_percent_off_start(flight):
    init = {g: float(v) * f for g, v, f in zip(GROUP_NAMES, TRUE, (1.3, 0.7, 1.3, 0.7, 1.3))}
    r = pinn.fit(flight, initial=init, config=FAST.with_(refit_iters=0))
    assert r.diagnostics["init_source"] == "initial"
    rel = np.abs(_rel(r.theta))
    assert np.all(rel < np.maximum(2 * TOL, [0.01, 0.05, 0.05, 0.03, 0.1])), rel


def test_gamma_zero_leaves_groups_at_initial_guess_and_physics_unenforced(flight, result):
    init = {g: float(v) * 1.2 for g, v in zip(GROUP_NAMES, TRUE)}
    r0 = pinn.fit(flight, initial=init, config=FAST.with_(gamma=0.0, covariance=False))
    np.testing.assert_allclose(r0.theta, TRUE * 1.2, rtol=1e-12)
    assert r0.status == "not_converged" and "gamma = 0" in r0.message
    # without the physics term the trajectory is not a solution of the dynamics: its one-step equation error
    # is far larger than with gamma > 0
    phys0 = r0.diagnostics["physics_drift_per_window"]
    phys1 = result.diagnostics["physics_drift_per_window"]
    assert np.mean(phys0) > 10 * np.mean(phys1)
    # and the physics term is what moved the groups from a 20 % error
    assert np.all(np.abs(_rel(result.theta)) < 0.1)


def test_seeded_determinism(flight):
    cfg = TINY.with_(polish_iters=12, covariance=True)  # the whole pipeline, small budget
    first = pinn.fit(flight, config=cfg)
    again = pinn.fit(flight, config=cfg)
    np.testing.assert_array_equal(again.theta, first.theta)
    np.testing.assert_array_equal(again.theta_cov, first.theta_cov)
    # another network seed gives other networks (compared before the refinement, which converges to the same
    # optimum from either)
    other = pinn.fit(flight, config=TINY.with_(seed=7))
    assert not np.array_equal(other.theta, first.diagnostics["theta_pinn"])


def test_threads_restored(flight):
    before = torch.get_num_threads()
    pinn.fit(flight, config=FAST.with_(num_threads=1, pretrain_iters=5, ramp_levels=1, ramp_iters=2,
                                       lbfgs_iters=2, covariance=False, polish_iters=0))
    assert torch.get_num_threads() == before


def test_paper_preset_runs(flight):
    cfg = PINNConfig.paper(pretrain_iters=20, ramp_iters=20, adam_iters=10, lbfgs_iters=10, covariance=False,
                           polish_iters=0)
    assert cfg.window is None and cfg.hidden == 80 and cfg.layers == 4 and cfg.residual == "second_order"
    r = pinn.fit(flight, config=cfg)
    assert r.diagnostics["n_windows"] == 1
    assert cfg.refit_iters == 0 and "refit" not in r.diagnostics["timing_s"]  # the paper has no refit stage
    assert r.states.shape == (flight.n, 13)
    assert np.all(np.isfinite(r.theta))


def test_pointwise_residual_option_runs(flight):
    cfg = FAST.with_(residual="pointwise", pretrain_iters=20, ramp_levels=1, ramp_iters=10, lbfgs_iters=10,
                     covariance=False, polish_iters=0)
    r = pinn.fit(flight, config=cfg)
    assert np.all(np.isfinite(r.theta))


def test_random_search_is_seeded_and_ranks_by_holdout(flight):
    base = FAST.with_(pretrain_iters=30, ramp_levels=1, ramp_iters=10, lbfgs_iters=20, covariance=False,
                      polish_iters=0, init="nominal")
    space = {"hidden": [8, 16], "lr": ("log", 1e-3, 1e-2)}
    a = pinn.random_search(flight, 2, space, seed=5, base=base, refit=False)
    b = pinn.random_search(flight, 2, space, seed=5, base=base, refit=False)
    assert [t["config"] for t in a.trials] == [t["config"] for t in b.trials]
    assert all(math.isfinite(t["score"]) for t in a.trials)
    assert a.best_config.holdout == 0.0
    with pytest.raises(ConfigError, match="space field"):
        pinn.random_search(flight, 1, {"hiden": [8]}, base=base)
    with pytest.raises(ConfigError, match="n_trials"):
        pinn.random_search(flight, 0, space, base=base)


def test_one_step_jacobians_match_autograd(flight):
    model = QuadModel()
    S, U = flight.S[:3], flight.U[:3]
    Phi, Gam = pinn.one_step_jacobians(model, S, U, TRUE, flight.dt, substeps=2)
    for k in range(3):
        J = torch.autograd.functional.jacobian(
            lambda s, t, k=k: model.rk4_step(s, torch.tensor(U[k]), t, flight.dt, 2),
            (torch.tensor(S[k]), torch.tensor(TRUE)))
        np.testing.assert_allclose(Phi[k], J[0].numpy(), atol=1e-12)
        np.testing.assert_allclose(Gam[k], J[1].numpy(), atol=1e-12)


# ------------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("gamma", [-0.1, 1.5, float("nan")])
def test_gamma_outside_unit_interval(gamma):
    with pytest.raises(ConfigError, match="gamma"):
        PINNConfig(gamma=gamma)


def test_unknown_config_keys(flight):
    with pytest.raises(TypeError):
        PINNConfig(gama=0.5)  # type: ignore[call-arg]
    with pytest.raises(ConfigError, match="gama"):
        pinn.fit(flight, config={"gama": 0.5})
    with pytest.raises(ConfigError, match="windw"):
        FAST.with_(windw=1.0)
    with pytest.raises(ConfigError, match="config must be"):
        pinn.fit(flight, config=42)  # type: ignore[arg-type]


@pytest.mark.parametrize("field,value", [("window", -1.0), ("hidden", 0), ("residual", "cubic"),
                                         ("device", "tpu"), ("physics_weight", 0.0), ("holdout", 0.7)])
def test_bad_config_values(field, value):
    with pytest.raises(ConfigError, match=field):
        PINNConfig(**{field: value})


def test_missing_samples_are_left_out(flight):
    """A NaN sample is a missing measurement: left out of the data term (formerly an error), with a warning; a
    channel with almost no data is dropped."""
    meas = flight.measurements
    meas.loc[10:40, "phi"] = np.nan
    meas.loc[:, "psi"] = np.nan
    meas.loc[5, "psi"] = 0.0
    gappy = Flight(flight.t, flight.inputs, flight.states, meas, flight.meta)
    r = pinn.fit(gappy, config=TINY)
    assert r.diagnostics["channels"] == ["x", "y", "z", "phi", "theta"]
    assert any("missing" in w and "phi" in w for w in r.warnings)
    assert any("psi" in w and "not fitted" in w for w in r.warnings)
    assert np.all(np.isfinite(r.theta))


def test_too_short(flight):
    with pytest.raises(IdentificationError, match="at least"):
        pinn.fit(flight.slice(0.0, 0.5), config=FAST)


def test_bad_known_name(flight):
    with pytest.raises(ConfigError, match="mass"):
        pinn.fit(flight, known={"mass": 0.65}, config=FAST)


def test_cuda_requested_without_cuda(flight):
    if torch.cuda.is_available():
        pytest.skip("CUDA present")
    with pytest.raises(ConfigError, match="cuda"):
        pinn.fit(flight, config=FAST.with_(device="cuda"))


def test_flight_error_type_is_quadflow():
    # a malformed Flight is rejected before the identifier sees it
    with pytest.raises(FlightError):
        Flight([0.0, 0.0], np.zeros((2, 4)))


def test_refit_stage_stiffens_physics_and_holds_groups_when_asked(flight, result):
    """The stiffening refit (default on) must leave a trajectory closer to the dynamics than the fit without it;
    with refit_theta=False it must not move the groups at all (only the networks are trained)."""
    assert "refit" in result.diagnostics["timing_s"]
    assert "L-BFGS (refit)" in result.diagnostics["lbfgs"]
    # the networks' stages alone (polish_iters=0): the output-error refinement would move both estimates
    base = pinn.fit(flight, config=FAST.with_(refit_iters=0, covariance=False, polish_iters=0))
    held = pinn.fit(flight, config=FAST.with_(refit_theta=False, covariance=False, polish_iters=0))
    assert "refit" not in base.diagnostics["timing_s"]
    np.testing.assert_array_equal(held.theta, base.theta)
    # implied drift over a window of the one-step equation error: the refit (10x, 100x physics) must lower it
    d_ref = np.asarray(result.diagnostics["physics_drift_per_window"])
    d_base = np.asarray(base.diagnostics["physics_drift_per_window"])
    assert np.all(d_ref < d_base), (d_ref, d_base)
    # and it must not make the reconstruction much worse against the truth. At the default budgets the refit
    # improves it (benchmarks/results/pinn.md); at FAST's 2 x 60 iterations the stiffer problem is not resolved
    # and the MAE may rise a little (measured +20 %): tolerance 30 % of the no-refit MAE (was 10 % with the old,
    # larger FAST budget)
    cols = list(flight.states.columns)
    mae = lambda r: np.mean(np.abs(r.states[cols].to_numpy() - flight.S), axis=0)[[0, 1, 2, 6, 7, 8]]  # noqa: E731
    assert np.mean(mae(result)) <= 1.3 * np.mean(mae(base)), (mae(result), mae(base))
    assert np.mean(mae(held)) <= 1.3 * np.mean(mae(base)), (mae(held), mae(base))


@pytest.mark.parametrize("field,value", [("refit_factor", 0.5), ("refit_iters", -1), ("refit_levels", 0),
                                         ("refit_theta", "yes")])
def test_bad_refit_values(field, value):
    with pytest.raises(ConfigError, match=field):
        PINNConfig(**{field: value})


# ------------------------------------------------------------------------------------------------ the log path
NOISY = {"x": 0.05, "y": 0.05, "z": 0.05, "vx": 0.05, "vy": 0.05, "vz": 0.05,
         "phi": 0.01, "theta": 0.01, "psi": 0.01, "w1": 0.01, "w2": 0.01, "w3": 0.01}
SMOOTH_VEL = {k: v for k, v in NOISY.items() if k not in ("vx", "vy", "vz")}
# Stated tolerances on the 3.5 s log flight (relative error per group; its 1-sigma output-error bound with all 12
# channels is about 0.03 %, 0.25 %, 0.35 %, 0.15 %, 0.6 %) and the bound on |error| / reported sigma.
LOG_TOL = np.array([0.003, 0.015, 0.02, 0.01, 0.04])
Z_MAX = 4.0


def _log_flight(folder: Path, noise: dict[str, float], name: str) -> Flight:
    """The 6-9.5 s segment of the paper mission on an ArduPilot quad X, written as a tlog with the measured values
    (quadflow's writer) and read back as a user's log."""
    from quadflow import writers
    from quadflow.pipeline import load_source

    fl = cosim.fly("paper", seed=3, duration=9.5, noise=noise, layout=ARDUPILOT_QUAD_X).slice(6.0, 9.5)
    path = writers.write_tlog(fl, folder / f"{name}.tlog", values="measured")
    read = load_source(path, min_segment=2.0)
    assert len(read) == 1
    return read[0]


@pytest.fixture(scope="module")
def log_noisy(tmp_path_factory) -> Flight:
    return _log_flight(tmp_path_factory.mktemp("logs"), NOISY, "noisy")


@pytest.fixture(scope="module")
def log_result(log_noisy):
    return pinn.fit(log_noisy, config=FAST)


def _check_log_fit(r, tol: np.ndarray = LOG_TOL) -> np.ndarray:
    rel = _rel(r.theta)
    std = np.sqrt(np.diag(r.theta_cov))
    z = np.abs(r.theta - TRUE) / std
    assert np.all(np.abs(rel) < tol), f"errors {rel} tolerances {tol}"
    assert np.all(z <= Z_MAX), f"|error| / sigma {z}"
    assert np.all(std / TRUE > 1e-5), std / TRUE
    return z


def test_log_path_all_channels_noise_from_the_data(log_noisy, log_result):
    """A tlog gives all 12 states (the autopilot's estimate) with noise estimated from the data; the fit uses them
    all, recovers the groups within the stated tolerances and reports sigma consistent with its errors."""
    assert log_noisy.meta.state_source == "autopilot_estimate"
    r = log_result
    assert r.diagnostics["channels"] == list(STATE_NAMES)
    sig = np.array(r.diagnostics["sigma"])
    np.testing.assert_allclose(sig, [NOISY[c] for c in STATE_NAMES], rtol=0.3)
    _check_log_fit(r)
    assert r.status == "converged", r.message
    oe = r.diagnostics["output_error"]
    assert oe["input_quantum"] == pytest.approx(1 / 800, rel=1e-3)  # PWM in whole microseconds


def test_log_with_smooth_velocities_sigma_not_absurd(tmp_path_factory):
    """Noise-free velocity channels (an autopilot's smooth estimate): their stated noise collapses, yet they do not
    dominate (floored in training, re-estimated from the residuals) and sigma stays consistent with the error."""
    fl = _log_flight(tmp_path_factory.mktemp("logs"), SMOOTH_VEL, "smooth")
    assert max(fl.meta.noise[c] for c in ("vx", "vy", "vz")) < 1e-3
    r = pinn.fit(fl, config=FAST)
    _check_log_fit(r)
    chans = r.diagnostics["channels"]
    used = np.array(r.diagnostics["output_error"]["sigma"])
    stated = np.array(r.diagnostics["sigma"])
    vel = [c for c in ("vx", "vy", "vz") if c in chans]  # the reader may drop a velocity it finds invalid
    assert vel
    for c in vel:
        i = chans.index(c)
        assert used[i] > 10 * stated[i], (c, used[i], stated[i])
    assert any("floored" in w for w in r.warnings)


@pytest.mark.parametrize("missing", [("vx", "vy", "vz"), ("w1", "w2", "w3")], ids=["no_velocities", "no_rates"])
def test_log_without_velocities_or_rates(log_noisy, missing):
    """A log without velocity (or rate) channels: they are reconstructed from the dynamics, the groups still
    recovered within the stated tolerances and sigma."""
    states = log_noisy.states.copy()
    states[list(missing)] = np.nan
    nov = Flight(log_noisy.t, log_noisy.inputs, states, log_noisy.measurements, log_noisy.meta)
    r = pinn.fit(nov, config=FAST)
    assert r.diagnostics["channels"] == [c for c in STATE_NAMES if c not in missing]
    assert any("not observed" in w for w in r.warnings)
    _check_log_fit(r)


def _scramble(f: Flight, rng: np.random.Generator) -> Flight:
    states = f.states.copy()
    states.loc[:, :] = rng.normal(size=states.shape)
    meta = f.meta.__class__(**{**{k: getattr(f.meta, k) for k in f.meta.__dataclass_fields__},
                               "true_params": QuadParams(m=1.7, d=0.31, Jx=0.2, Jy=0.11, Jz=0.09, b=9.0, k=0.3)})
    return Flight(f.t, f.inputs, states, f.measurements, meta)


def test_scrambled_truth_gives_identical_estimates(flight, result):
    """The truth of a simulation (its parameters and its true states) is never read."""
    r = pinn.fit(_scramble(flight, np.random.default_rng(0)), config=FAST)
    assert r.status == result.status
    np.testing.assert_array_equal(r.theta, result.theta)
    np.testing.assert_array_equal(r.theta_cov, result.theta_cov)
    assert {k: (e.value, e.std, str(e.status)) for k, e in r.estimates().items()} == \
        {k: (e.value, e.std, str(e.status)) for k, e in result.estimates().items()}
    pd.testing.assert_frame_equal(r.states, result.states)


def test_step_jacobians_are_exact(flight):
    model = QuadModel()
    S, U = flight.S[:4], flight.U[:4]
    A, G, B = pinn.step_jacobians(model, S, U, TRUE, flight.dt, 2, inputs=True)
    Phi, Gam = pinn.one_step_jacobians(model, S, U, TRUE, flight.dt, substeps=2)
    np.testing.assert_allclose(A, Phi, atol=1e-12)
    np.testing.assert_allclose(G, Gam, atol=1e-12)
    for k in range(2):
        Ju = torch.autograd.functional.jacobian(
            lambda u, k=k: model.rk4_step(torch.tensor(S[k]), u, torch.tensor(TRUE), flight.dt, 2), torch.tensor(U[k]))
        np.testing.assert_allclose(B[k], Ju.numpy(), atol=1e-12)


def test_input_quantum_detection():
    rng = np.random.default_rng(1)
    U = rng.uniform(0.3, 0.9, size=(600, 4))
    assert pinn.input_quantum(U) == 0.0
    assert pinn.input_quantum(np.round(U * 800) / 800) == pytest.approx(1 / 800, rel=1e-6)


def _simulate(model: QuadModel, s0: np.ndarray, U: np.ndarray, dt: float, drag: float) -> np.ndarray:
    """RK4 with held commands of the model plus a linear drag ``-drag * v`` (0: the model itself)."""
    def f(s, u):
        d = model.f(0.0, s, u, TRUE)
        d[3:6] -= drag * s[3:6]
        return d
    S = np.empty((U.shape[0], 12))
    S[0] = s = s0
    for k in range(U.shape[0] - 1):
        k1 = f(s, U[k])
        k2 = f(s + 0.5 * dt * k1, U[k])
        k3 = f(s + 0.5 * dt * k2, U[k])
        k4 = f(s + dt * k3, U[k])
        S[k + 1] = s = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return S


def test_output_error_refine_recovers_groups_and_flags_an_unmodelled_force(flight):
    """The refinement alone: from groups 5 % off it converges to the truth within its sigma on data of the model,
    and on data with an unmodelled drag force (-2 v) its residuals give the mismatch away (fit() then says
    not_converged: MISFIT_TOL)."""
    model = QuadModel()
    rng = np.random.default_rng(2)
    sig = np.array([NOISY[c] for c in STATE_NAMES])
    for drag in (0.0, 2.0):
        S = _simulate(model, flight.S[0], flight.U, flight.dt, drag)
        Y = S + rng.normal(size=S.shape) * sig
        oe = pinn.output_error_refine(model, Y, list(range(12)), flight.U, flight.dt, TRUE * 1.05, S, segment=1.0,
                                      sigma=sig, sigma_min=sig)
        assert oe.n_segments == 3 and oe.converged, oe.message
        misfit = oe.residual_rms / sig
        if drag == 0.0:
            z = np.abs(oe.theta - TRUE) / np.sqrt(np.diag(oe.cov))
            assert np.all(z < Z_MAX), z
            assert oe.gap_rms < pinn.GAP_TOL and np.all(misfit < pinn.MISFIT_TOL), (oe.gap_rms, misfit)
        else:
            assert np.max(misfit) > pinn.MISFIT_TOL, misfit


def test_not_converged_labels_nothing_identified(flight):
    r = pinn.fit(flight, config=TINY.with_(gamma=0.0))
    assert r.status == "not_converged"
    assert all(str(e.status) != "identified" for e in r.groups.values())


def test_command_rounding_term_predicts_the_rounding_error(flight):
    """Errors in the inputs (issue 7): a log stores the commands rounded to whole microseconds (1/800 of the
    command here); the covariance's input term (white rounding error q^2/12 propagated through the segment
    dynamics) must predict the error this rounding causes in the groups. Same data, the commands rounded on
    lattices with random offsets (independent rounding errors); the group error against the exact commands over
    the predicted input sigma has RMS ~1 (asserted within [0.5, 2] over 8 x 5 draws)."""
    model = QuadModel()
    rng = np.random.default_rng(5)
    sig = np.array([NOISY[c] for c in STATE_NAMES])
    S = _simulate(model, flight.S[0], flight.U, flight.dt, 0.0)
    Y = S + rng.normal(size=S.shape) * sig
    kw = dict(segment=1.0, sigma=sig, sigma_min=sig)
    exact = pinn.output_error_refine(model, Y, list(range(12)), flight.U, flight.dt, TRUE, S, **kw)
    q = 1.0 / 800
    ratios = []
    for _ in range(8):
        c = rng.uniform(0, q, size=4)
        Uq = np.round((flight.U + c) / q) * q - c
        assert pinn.input_quantum(Uq + c) == pytest.approx(q, rel=1e-6)
        oe = pinn.output_error_refine(model, Y, list(range(12)), Uq, flight.dt, TRUE, S, quantum=q, **kw)
        ratios.append((oe.theta - exact.theta) / np.asarray(oe.parts["input"]))
    rms = float(np.sqrt(np.mean(np.square(ratios))))
    assert 0.5 <= rms <= 2.0, (rms, np.round(ratios, 2))


# ------------------------------------------------------------------------------------------------ structure
def test_config_sub_configs_and_flat_keywords_agree():
    from dataclasses import replace

    from quadflow.identify.pinn import NetworkConfig, StagesConfig

    cfg = PINNConfig(network=NetworkConfig(window=0.5), lbfgs_iters=7)
    assert cfg.window == cfg.network.window == 0.5 and cfg.stages.lbfgs_iters == cfg.lbfgs_iters == 7
    assert cfg == PINNConfig(window=0.5, lbfgs_iters=7)
    assert replace(cfg, gamma=0.5).weights.gamma == 0.5 and cfg.with_(hidden=8).network.hidden == 8
    assert list(cfg.to_dict()) == list(PINNConfig.setting_names()) and cfg.to_dict()["window"] == 0.5
    assert PINNConfig.from_mapping(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="PINNConfig.stages must be a StagesConfig"):
        PINNConfig(stages=NetworkConfig())  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="lbfgs_iters"):
        StagesConfig(lbfgs_iters=-1)


def test_diagnostics_are_typed_and_read_as_a_mapping(result):
    from quadflow.identify.pinn import PINNDiagnostics

    d = result.diagnostics
    assert isinstance(d, PINNDiagnostics)
    assert d["theta_pinn"] == d.theta_pinn and d.get("holdout_mse") is None and "holdout_mse" in d
    assert d["history_columns"] == ["iteration", "total", "data", "physics", "continuity", "gamma"]
    assert all(h.shape[1] == 6 for h in d["history"].values())
    assert set(dict(d)) == set(d.to_dict()) and "output_error" in d
    with pytest.raises(KeyError):
        d["no_such_item"]
    assert result.to_dict()["diagnostics"]["n_windows"] == d.n_windows


def test_torch_threads_context_manager_restores_after_an_error():
    from quadflow.identify.pinn import torch_threads

    before = torch.get_num_threads()
    target = 1 if before != 1 else 2
    with pytest.raises(RuntimeError):
        with torch_threads(target) as n:
            assert n == target and torch.get_num_threads() == target
            raise RuntimeError("boom")
    assert torch.get_num_threads() == before
    with torch_threads(None) as n:
        assert n == before == torch.get_num_threads()
