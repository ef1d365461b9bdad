"""The one dynamics definition: equilibrium, invariants, numpy = torch, exact Jacobians, integrator order."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from quadflow.errors import ConfigError
from quadflow.model import STATE_NAMES, QuadModel, deriv_into, jacobians_into
from quadflow.params import ARDUPILOT_QUAD_X, LAYOUTS, PLUS_PAPER, TABLE1, QuadParams, groups_from_params

LAYOUT_LIST = list(LAYOUTS.values())


def euler_to_R(phi: float, theta: float, psi: float) -> np.ndarray:
    """Paper eq. (6), written independently of the model code."""
    cf, sf, ct, st, cp, sp = (math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta), math.cos(psi),
                              math.sin(psi))
    return np.array([
        [ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
        [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
        [-st, sf * ct, cf * ct],
    ])


@pytest.mark.parametrize("layout", LAYOUT_LIST, ids=lambda lay: lay.name)
def test_hover_equilibrium(layout):
    model = QuadModel(layout=layout)
    th = TABLE1.groups()
    uh = model.hover_command(th)
    assert 4 * TABLE1.b * uh**2 == pytest.approx(TABLE1.m * 9.81, rel=1e-12)
    s = np.zeros(12)
    s[8] = 0.7  # any yaw
    ds = model.f(0.0, s, np.full(4, uh), th)
    np.testing.assert_allclose(ds, 0.0, atol=1e-12)


def test_paper_hover_command_value():
    # DESIGN §2: with Table 1, hover needs u ~ 0.68
    assert QuadModel().hover_command(TABLE1.groups()) == pytest.approx(0.6749, abs=1e-4)


@pytest.mark.parametrize("small_angle", [False, True])
def test_numpy_equals_torch(rng, small_angle):
    model = QuadModel(layout=ARDUPILOT_QUAD_X, small_angle=small_angle)
    s = rng.normal(scale=0.6, size=(64, 12))
    u = rng.uniform(0.0, 1.0, size=(64, 4))
    th = TABLE1.groups() * rng.uniform(0.5, 1.5, size=(64, 5))
    ref = model.f(0.0, s, u, th)
    got = model.f(0.0, torch.tensor(s), torch.tensor(u), torch.tensor(th)).numpy()
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    # physical-parameter entry point and RK4 too
    p = TABLE1.to_vector()
    np.testing.assert_allclose(model.f_params(0.0, torch.tensor(s), torch.tensor(u), torch.tensor(p)).numpy(),
                               model.f_params(0.0, s, u, TABLE1), atol=1e-12)
    np.testing.assert_allclose(model.rk4_step(torch.tensor(s), torch.tensor(u), torch.tensor(th), 0.01, 2).numpy(),
                               model.rk4_step(s, u, th, 0.01, 2), atol=1e-12)


def test_batched_equals_single(rng):
    model = QuadModel()
    s = rng.normal(size=(5, 12))
    u = rng.uniform(size=(5, 4))
    th = TABLE1.groups()
    batched = model.f(0.0, s, u, th)
    for i in range(5):
        np.testing.assert_array_equal(batched[i], model.f(0.0, s[i], u[i], th))


@pytest.mark.parametrize("layout", LAYOUT_LIST, ids=lambda lay: lay.name)
@pytest.mark.parametrize("small_angle", [False, True])
def test_jacobians_match_finite_differences(rng, layout, small_angle):
    model = QuadModel(layout=layout, small_angle=small_angle)
    for _ in range(10):
        s = rng.normal(scale=0.5, size=12)
        u = rng.uniform(0.2, 0.9, size=4)
        th = TABLE1.groups() * rng.uniform(0.7, 1.3, size=5)
        A, G = model.jacobians(s, u, th)
        h = 1e-6
        An = np.column_stack([(model.f(0, s + h * e, u, th) - model.f(0, s - h * e, u, th)) / (2 * h)
                              for e in np.eye(12)])
        Gn = np.column_stack([(model.f(0, s, u, th + h * e) - model.f(0, s, u, th - h * e)) / (2 * h)
                              for e in np.eye(5)])
        np.testing.assert_allclose(A, An, atol=2e-8, rtol=1e-6)
        np.testing.assert_allclose(G, Gn, atol=2e-8, rtol=1e-6)


def test_jacobian_matches_torch_autograd(rng):
    model = QuadModel(layout=ARDUPILOT_QUAD_X)
    s = rng.normal(scale=0.5, size=12)
    u = rng.uniform(0.2, 0.9, size=4)
    th = TABLE1.groups()
    A, G = model.jacobians(s, u, th)
    At = torch.autograd.functional.jacobian(lambda x: model.f(0, x, torch.tensor(u), torch.tensor(th)),
                                            torch.tensor(s))
    Gt = torch.autograd.functional.jacobian(lambda x: model.f(0, torch.tensor(s), torch.tensor(u), x),
                                            torch.tensor(th))
    np.testing.assert_allclose(A, At.numpy(), atol=1e-12)
    np.testing.assert_allclose(G, Gt.numpy(), atol=1e-12)


@pytest.mark.parametrize("layout", LAYOUT_LIST, ids=lambda lay: lay.name)
@pytest.mark.parametrize("small_angle", [False, True])
def test_deriv_into_equals_f(rng, layout, small_angle):
    """The one-sample plain-code derivative (what the compiled EKF runs) is QuadModel.f: to 1e-12 (relative to
    scale), on random states up to large angles and rates, with gravity other than the default."""
    model = QuadModel(layout=layout, small_angle=small_angle, gravity=9.7)
    mix = np.ascontiguousarray(layout.mixer_matrix())
    out = np.full(12, np.nan)
    for _ in range(20):
        s = rng.normal(size=12) * np.r_[np.ones(6), 0.5, 0.5, 2.0, np.full(3, 3.0)]
        u = rng.uniform(0.0, 1.0, size=4)
        th = TABLE1.groups() * rng.uniform(0.5, 1.5, size=5)
        deriv_into(out, s, u, th, mix, small_angle, model.gravity)
        ref = model.f(0.0, s, u, th)
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12 * (1 + np.abs(ref).max()))
        A, G = np.full((12, 12), np.nan), np.full((12, 5), np.nan)  # overwritten entirely, zeros included
        jacobians_into(A, G, s, u, th, mix, small_angle)
        A0, G0 = model.jacobians(s, u, th)
        np.testing.assert_array_equal(A, A0)
        np.testing.assert_array_equal(G, G0)


def test_torque_free_conserves_energy_and_angular_momentum():
    """With zero thrust the body spins freely: kinetic energy and world-frame angular momentum are invariants.

    This also checks the full Euler-rate matrix M(alpha): the world-frame momentum uses R(alpha) built from the
    integrated Euler angles.
    """
    p = TABLE1
    model = QuadModel()
    th = p.groups()
    J = np.diag([p.Jx, p.Jy, p.Jz])
    s = np.zeros(12)
    s[6:9] = [0.2, -0.3, 0.5]
    s[9:12] = [1.5, -2.0, 0.8]  # tumbling: strong gyroscopic coupling
    S = model.simulate(s, np.zeros((2000, 4)), 0.001, th)  # 2 s
    w = S[:, 9:12]
    energy = 0.5 * np.einsum("ni,ij,nj->n", w, J, w)
    Lw = np.array([euler_to_R(*row[6:9]) @ J @ row[9:12] for row in S])
    assert np.max(np.abs(energy - energy[0])) / energy[0] < 1e-9
    assert np.max(np.linalg.norm(Lw - Lw[0], axis=1)) / np.linalg.norm(Lw[0]) < 1e-8
    # and the coupling did act: the body rates changed substantially
    assert np.linalg.norm(w[-1] - w[0]) > 0.1


def test_free_fall_is_parabolic():
    model = QuadModel()
    s = np.zeros(12)
    s[3:6] = [1.0, -2.0, 3.0]
    S = model.simulate(s, np.zeros((100, 4)), 0.01, TABLE1.groups())
    t = 1.0
    np.testing.assert_allclose(S[-1, :3], [1.0 * t, -2.0 * t, 3.0 * t - 0.5 * 9.81 * t**2], atol=1e-12)


def test_rk4_is_fourth_order():
    model = QuadModel(layout=ARDUPILOT_QUAD_X)
    th = TABLE1.groups()
    s0 = np.zeros(12)
    s0[6:12] = [0.1, -0.1, 0.2, 0.5, -0.4, 0.3]
    u = np.array([0.70, 0.66, 0.69, 0.67])
    ref = model.rk4_step(s0, u, th, 0.5, substeps=4000)
    errs = [np.max(np.abs(model.rk4_step(s0, u, th, 0.5, substeps=n) - ref)) for n in (10, 20, 40)]
    orders = [math.log2(errs[i] / errs[i + 1]) for i in range(2)]
    assert all(3.7 < o < 4.3 for o in orders), orders


def test_mixer_signs_x_frame():
    """ArduPilot quad X: more thrust on the left rotors (2 rear-left, 3 front-left) rolls right-side down
    (positive roll about body x in FLU); more on front rotors (1, 3) pitches nose up, i.e. negative pitch rate
    about body y in FLU (y points left)."""
    model = QuadModel(layout=ARDUPILOT_QUAD_X)
    th = TABLE1.groups()
    uh = model.hover_command(th)
    s = np.zeros(12)
    left = np.array([uh, uh + 0.05, uh + 0.05, uh])
    front = np.array([uh + 0.05, uh, uh + 0.05, uh])
    ccw = np.array([uh + 0.05, uh + 0.05, uh, uh])  # motors 1, 2 spin CCW: reaction torque yaws clockwise
    assert model.f(0, s, left, th)[9] > 0
    assert model.f(0, s, front, th)[10] < 0
    assert model.f(0, s, ccw, th)[11] < 0


def test_paper_plus_torques_match_eq4():
    p = TABLE1
    model = QuadModel(layout=PLUS_PAPER)
    u = np.array([0.6, 0.7, 0.65, 0.72])
    U, tx, ty, tz = model.mix(u)
    F = p.b * u**2
    assert p.d * p.b * tx == pytest.approx(p.d * (F[1] - F[3]))
    assert p.d * p.b * ty == pytest.approx(p.d * (F[2] - F[0]))
    assert p.k * tz == pytest.approx(p.k * (u[0] ** 2 - u[1] ** 2 + u[2] ** 2 - u[3] ** 2))
    ds = model.f(0, np.zeros(12), u, p.groups())
    assert ds[9] == pytest.approx(p.d * (F[1] - F[3]) / p.Jx)
    assert ds[10] == pytest.approx(p.d * (F[2] - F[0]) / p.Jy)
    assert ds[11] == pytest.approx(p.k * tz / p.Jz)


def test_scaling_symmetries_leave_dynamics_unchanged(rng):
    """DESIGN §2: scaling (m, b, J, k) or (d, J, k) together changes no trajectory."""
    model = QuadModel()
    s = rng.normal(scale=0.5, size=12)
    u = rng.uniform(0.3, 0.9, size=4)
    p = TABLE1.to_vector()  # m d Jx Jy Jz b k
    a = np.array([2.0, 1, 2, 2, 2, 2, 2])
    b = np.array([1.0, 3, 3, 3, 3, 1, 3])
    ref = model.f(0, s, u, groups_from_params(p))
    np.testing.assert_allclose(model.f(0, s, u, groups_from_params(p * a)), ref, atol=1e-12)
    np.testing.assert_allclose(model.f(0, s, u, groups_from_params(p * b)), ref, atol=1e-12)


def test_small_angle_option_differs_at_large_tilt():
    s = np.zeros(12)
    s[6:9] = [0.5, 0.4, 0.0]
    s[9:12] = [0.0, 0.3, 0.6]
    full = QuadModel().f(0, s, np.full(4, 0.6), TABLE1.groups())
    small = QuadModel(small_angle=True).f(0, s, np.full(4, 0.6), TABLE1.groups())
    np.testing.assert_allclose(small[6:9], s[9:12])
    assert abs(full[8] - small[8]) > 0.1


def test_simulate_rejects_bad_step():
    with pytest.raises(ConfigError, match="dt"):
        QuadModel().simulate(np.zeros(12), np.zeros((3, 4)), 0.0, TABLE1.groups())
    with pytest.raises(ConfigError, match="dt"):
        QuadModel().simulate(np.zeros(12), np.zeros((3, 4)), float("nan"), TABLE1.groups())


def test_state_names_order():
    assert STATE_NAMES == ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "w1", "w2", "w3")


def test_params_groups_roundtrip():
    from quadflow.params import params_from_groups

    q = params_from_groups(TABLE1.groups(), TABLE1.m, TABLE1.d)
    np.testing.assert_allclose(q.to_vector(), TABLE1.to_vector(), rtol=1e-12)
    assert isinstance(q, QuadParams)
