"""The one sensitivity core (quadflow/sensitivity.py): equal to the copies in the EKF and the PINN, to the model's
own integrator, to finite differences; numpy and numba backends equal."""

from __future__ import annotations

import numpy as np
import pytest

from quadflow import sensitivity as sens
from quadflow.errors import ConfigError
from quadflow.model import QuadModel
from quadflow.params import ARDUPILOT_QUAD_X, PLUS_PAPER, TABLE1

BACKENDS = ["numpy"] + (["numba"] if sens.HAVE_NUMBA else [])
MODELS = [QuadModel(), QuadModel(layout=ARDUPILOT_QUAD_X), QuadModel(layout=PLUS_PAPER, small_angle=True)]
TOL = 1e-12


def _case(rng: np.random.Generator, n: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random states (angles up to ~1 rad, rates up to ~3 rad/s), commands in [0.1, 0.95], groups +-30 %."""
    S = rng.normal(size=(n, 12)) * np.r_[np.full(3, 2.0), np.full(3, 1.5), 0.4, 0.4, 1.5, np.full(3, 1.5)]
    U = rng.uniform(0.1, 0.95, size=(n, 4))
    th = TABLE1.groups() * rng.uniform(0.7, 1.3, size=5)
    return S, U, th


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


@pytest.mark.parametrize("disc", ["rk4", "euler"])
@pytest.mark.parametrize("known", [{}, {"m": 0.65, "d": 0.165}, {"m": 0.65, "d": 0.165, "Jz": 0.02}])
def test_augmented_transition_jacobian_and_backends(rng, disc, known):
    """The EKF's augmented transition (states + log-parameters): its Jacobian equals central differences of the
    transition itself, and the compiled kernel the EKF calls (``ekf.k_transition``) equals the numpy path."""
    from quadflow.identify import ekf

    model = MODELS[0]
    spec = ekf.AugmentedSpec.build(known)
    for _ in range(3):
        S, U, th = _case(rng, 1)
        z = np.linalg.lstsq(spec.Lu, np.log(th) - spec.c, rcond=None)[0] + rng.normal(size=spec.n_par) * 0.05
        x = np.concatenate([S[0], z])
        xn, Phi = sens.transition(model, x, U[0], spec.Lu, spec.c, 0.01, disc, backend="numpy")
        fd = np.empty_like(Phi)
        for c in range(x.size):
            h = 1e-6 * max(1.0, abs(x[c]))
            xp, xm = x.copy(), x.copy()
            xp[c] += h
            xm[c] -= h
            fd[:, c] = (sens.transition(model, xp, U[0], spec.Lu, spec.c, 0.01, disc, backend="numpy")[0]
                        - sens.transition(model, xm, U[0], spec.Lu, spec.c, 0.01, disc, backend="numpy")[0]) / (2 * h)
        np.testing.assert_allclose(Phi, fd, rtol=1e-6, atol=1e-8)
        xb, Pb = np.empty_like(x), np.empty((x.size, x.size))
        ekf.k_transition(x, U[0], spec.Lu, spec.c, model._mix_array, 0.01, model.gravity, model.small_angle,
                         disc == "rk4", xb, Pb)
        assert _rel(xb, xn) <= TOL and _rel(Pb, Phi) <= TOL


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("mi", range(len(MODELS)))
def test_step_and_free_run_equal_the_model_integrator(rng, backend, mi):
    model = MODELS[mi]
    S, U, th = _case(rng, 6)
    for k in range(S.shape[0]):
        sn, = sens.rk4_step(model, S[k], U[k], th, 0.02, 2, wrt=(), backend=backend)
        assert _rel(sn, model.rk4_step(S[k], U[k], th, 0.02, 2)) <= TOL
    s0 = np.zeros(12)
    s0[6:9] = [0.05, -0.03, 0.2]
    u = np.full((300, 4), model.hover_command(th)) + rng.normal(size=(300, 4)) * 0.01
    out = sens.simulate(model, s0, u, 0.01, th, backend=backend)
    ref = model.simulate(s0, u, 0.01, th)
    assert out.shape == (301, 12)
    assert _rel(out, ref) <= 1e-10  # 300 steps of an open-loop (unstable) model: rounding grows a little


@pytest.mark.parametrize("backend", BACKENDS)
def test_diverging_free_run_gives_nan_not_an_error(backend):
    model = QuadModel()
    th = TABLE1.groups()
    u = np.zeros((400, 4))
    u[:, 0] = 1.0  # full roll torque: the rates grow without bound, the Euler-rate matrix blows up
    out = sens.simulate(model, np.zeros(12), u, 0.05, th, backend=backend)
    assert np.all(np.isfinite(out[:5]))
    assert not np.all(np.isfinite(out[-1]))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("disc", ["rk4", "euler"])
def test_jacobians_match_central_differences(rng, backend, disc):
    """d s'/d (s, theta, u) against central differences of the step itself (h scaled per variable)."""
    model = MODELS[1]
    S, U, th = _case(rng, 3)
    for k in range(3):
        sn, Ds, Dt, Du = sens.rk4_step(model, S[k], U[k], th, 0.01, 1, wrt=("state", "theta", "input"),
                                       discretization=disc, backend=backend)
        base = [S[k], U[k], th]
        for which, D in ((0, Ds), (2, Dt), (1, Du)):
            v = base[which]
            fd = np.empty_like(D)
            for j in range(v.size):
                h = 1e-6 * max(1.0, abs(v[j]))
                ap, am = [b.copy() for b in base], [b.copy() for b in base]
                ap[which][j] += h
                am[which][j] -= h
                fp = sens.rk4_step(model, *ap, 0.01, wrt=(), discretization=disc, backend=backend)[0]
                fm = sens.rk4_step(model, *am, 0.01, wrt=(), discretization=disc, backend=backend)[0]
                fd[:, j] = (fp - fm) / (2 * h)
            np.testing.assert_allclose(D, fd, rtol=1e-6, atol=1e-7 * max(1.0, float(np.max(np.abs(D)))))


@pytest.mark.parametrize("backend", BACKENDS)
def test_euler_step_is_identity_plus_dt_times_the_model_jacobian(rng, backend):
    model = MODELS[0]
    S, U, th = _case(rng, 1)
    sn, Ds, Dt = sens.rk4_step(model, S[0], U[0], th, 0.01, discretization="euler", backend=backend)
    A, G = model.jacobians(S[0], U[0], th)
    np.testing.assert_allclose(sn, S[0] + 0.01 * model.f(0.0, S[0], U[0], th), rtol=0, atol=1e-14)
    np.testing.assert_allclose(Ds, np.eye(12) + 0.01 * A, rtol=0, atol=1e-14)
    np.testing.assert_allclose(Dt, 0.01 * G, rtol=0, atol=1e-14)


@pytest.mark.parametrize("backend", BACKENDS)
def test_model_jacobians_batched_equal_the_model(rng, backend):
    model = MODELS[2]
    S, U, th = _case(rng, 5)
    A, G = sens.model_jacobians(model, S, U, th, backend=backend)
    for k in range(5):
        Ak, Gk = model.jacobians(S[k], U[k], th)
        assert np.array_equal(A[k], Ak) and np.array_equal(G[k], Gk)


@pytest.mark.skipif(not sens.HAVE_NUMBA, reason="numba not installed")
def test_numba_equals_numpy(rng):
    model = MODELS[1]
    S, U, th = _case(rng, 8)
    a = sens.step_jacobians(model, S, U, th, 0.01, 2, inputs=True, next_states=True, backend="numpy")
    b = sens.step_jacobians(model, S, U, th, 0.01, 2, inputs=True, next_states=True, backend="numba")
    for x, y in zip(a, b):
        assert _rel(x, y) <= 1e-14


def test_bad_arguments_are_errors_naming_the_argument():
    model = QuadModel()
    th = TABLE1.groups()
    with pytest.raises(ConfigError, match="backend"):
        sens.rk4_step(model, np.zeros(12), np.zeros(4), th, 0.01, backend="cuda")
    with pytest.raises(ConfigError, match="dt"):
        sens.rk4_step(model, np.zeros(12), np.zeros(4), th, 0.0)
    with pytest.raises(ConfigError, match="substeps"):
        sens.step_jacobians(model, np.zeros((2, 12)), np.zeros((2, 4)), th, 0.01, 0)
    with pytest.raises(ConfigError, match="theta"):
        sens.simulate(model, np.zeros(12), np.zeros((3, 4)), 0.01, th[:4])
    with pytest.raises(ConfigError, match="wrt"):
        sens.rk4_step(model, np.zeros(12), np.zeros(4), th, 0.01, wrt=("states",))
    with pytest.raises(ConfigError, match="discretization"):
        sens.rk4_step(model, np.zeros(12), np.zeros(4), th, 0.01, discretization="rk45")
