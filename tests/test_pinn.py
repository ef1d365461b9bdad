"""PINN identifier: simulate-then-identify, identifiability rules, gamma, determinism, bad input.

Budgets are small (3 s flights, twelve 0.25 s windows, a few hundred iterations: a few seconds per fit on 2 loaded
cores). The flight is the paper mission's 6-9 s segment (co-simulation, Table-1 truth, noise 0.05 m / 0.01 rad):
the first seconds of that mission hover and do not excite the torque groups.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from quadflow.errors import ConfigError, FlightError, IdentificationError
from quadflow.flight import Flight
from quadflow.identify import pinn
from quadflow.identify.pinn import PINNConfig
from quadflow.model import QuadModel
from quadflow.params import GROUP_NAMES, PARAM_NAMES, TABLE1

cosim = pytest.importorskip("quadflow.sources.cosim")

FAST = PINNConfig.fast()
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


def test_told_nothing_reports_groups_only(result):
    for p in PARAM_NAMES:
        assert result.params[p].value is None, p
        assert result.params[p].status == "unidentifiable"
    for g in GROUP_NAMES:
        assert result.groups[g].value is not None


def test_known_m_d_derives_physical_params(flight):
    r = pinn.fit(flight, known={"m": 0.65, "d": 0.165}, config=FAST.with_(parameterisation="physical"))
    assert r.params["m"].value == 0.65 and r.params["m"].status == "known"
    for p, tol in (("b", 0.005), ("Jx", 0.03), ("Jy", 0.03)):
        v = r.params[p].value
        assert v is not None and abs(v - getattr(TABLE1, p)) / getattr(TABLE1, p) < tol, (p, v)
    assert r.params["Jx"].std is not None and r.params["Jx"].std > 0


def test_thirty_percent_off_start(flight):
    init = {g: float(v) * f for g, v, f in zip(GROUP_NAMES, TRUE, (1.3, 0.7, 1.3, 0.7, 1.3))}
    r = pinn.fit(flight, initial=init, config=FAST)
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


def test_seeded_determinism(flight, result):
    again = pinn.fit(flight, config=FAST)
    np.testing.assert_array_equal(again.theta, result.theta)
    other = pinn.fit(flight, config=FAST.with_(seed=7, lbfgs_iters=50, covariance=False))
    assert not np.array_equal(other.theta, result.theta)


def test_threads_restored(flight):
    before = torch.get_num_threads()
    pinn.fit(flight, config=FAST.with_(num_threads=1, pretrain_iters=5, ramp_levels=1, ramp_iters=2,
                                       lbfgs_iters=2, covariance=False))
    assert torch.get_num_threads() == before


def test_paper_preset_runs(flight):
    cfg = PINNConfig.paper(pretrain_iters=20, ramp_iters=20, adam_iters=10, lbfgs_iters=10, covariance=False)
    assert cfg.window is None and cfg.hidden == 80 and cfg.layers == 4 and cfg.residual == "second_order"
    r = pinn.fit(flight, config=cfg)
    assert r.diagnostics["n_windows"] == 1
    assert cfg.refit_iters == 0 and "refit" not in r.diagnostics["timing_s"]  # the paper has no refit stage
    assert r.states.shape == (flight.n, 13)
    assert np.all(np.isfinite(r.theta))


def test_pointwise_residual_option_runs(flight):
    cfg = FAST.with_(residual="pointwise", pretrain_iters=20, ramp_levels=1, ramp_iters=10, lbfgs_iters=10,
                     covariance=False)
    r = pinn.fit(flight, config=cfg)
    assert np.all(np.isfinite(r.theta))


def test_random_search_is_seeded_and_ranks_by_holdout(flight):
    base = FAST.with_(pretrain_iters=30, ramp_levels=1, ramp_iters=10, lbfgs_iters=20, covariance=False)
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
            lambda s, t: model.rk4_step(s, torch.tensor(U[k]), t, flight.dt, 2),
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


def test_nan_observations(flight):
    meas = flight.measurements
    meas.loc[10, "phi"] = np.nan
    bad = Flight(flight.t, flight.inputs, flight.states, meas, flight.meta)
    with pytest.raises(IdentificationError, match="phi"):
        pinn.fit(bad, config=FAST)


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
    base = pinn.fit(flight, config=FAST.with_(refit_iters=0, covariance=False))
    held = pinn.fit(flight, config=FAST.with_(refit_theta=False, covariance=False))
    assert "refit" not in base.diagnostics["timing_s"]
    np.testing.assert_array_equal(held.theta, base.theta)
    # implied drift over a window of the one-step equation error: the refit (10x, 100x physics) must lower it
    d_ref = np.asarray(result.diagnostics["physics_drift_per_window"])
    d_base = np.asarray(base.diagnostics["physics_drift_per_window"])
    assert np.all(d_ref < d_base), (d_ref, d_base)
    # and it must not make the reconstruction worse against the truth (tolerance: 10 % of the no-refit MAE)
    cols = list(flight.states.columns)
    mae = lambda r: np.mean(np.abs(r.states[cols].to_numpy() - flight.S), axis=0)[[0, 1, 2, 6, 7, 8]]  # noqa: E731
    assert np.mean(mae(result)) <= 1.1 * np.mean(mae(base)), (mae(result), mae(base))
    assert np.mean(mae(held)) <= 1.1 * np.mean(mae(base)), (mae(held), mae(base))


@pytest.mark.parametrize("field,value", [("refit_factor", 0.5), ("refit_iters", -1), ("refit_levels", 0),
                                         ("refit_theta", "yes")])
def test_bad_refit_values(field, value):
    with pytest.raises(ConfigError, match=field):
        PINNConfig(**{field: value})
