"""The UAV model of Section IV, its LQR loop, eq. (2) and the planner-rate model."""

import math

import numpy as np
import pytest
import scipy.linalg

from drsil_mj.model import UAVModel
from drsil_mj.plant.linear import LinearPlant
from drsil_mj.plant.uav import (EULER, POSITION, RATES, REFERENCE_STATE_INDEX, STATE_GROUPS, STATE_NAMES, VELOCITY,
                                UAVConfig)
from drsil_mj.timing import TimingConfig


def test_A_q_B_q_match_the_paper_entry_by_entry():
    cfg = UAVConfig(psi_0=0.3, mass=1.3, J_x=0.011, J_y=0.012, J_z=0.021, g=9.7, sigma_v=0.07, sigma_eta=0.13)
    m = UAVModel(cfg)
    s, c, g = math.sin(0.3), math.cos(0.3), 9.7
    A = np.zeros((12, 12))
    for i in range(3):
        A[i, 3 + i] = 1.0  # p' = v
        A[6 + i, 9 + i] = 1.0  # eta' = omega
    A[3, 6], A[3, 7] = s * g, c * g  # A_23, first row
    A[4, 6], A[4, 7] = -c * g, s * g  # A_23, second row
    np.testing.assert_array_equal(m.A_q, A)
    B = np.zeros((12, 4))
    B[5, 0], B[9, 1], B[10, 2], B[11, 3] = 1 / 1.3, 1 / 0.011, 1 / 0.012, 1 / 0.021
    np.testing.assert_array_equal(m.B_q, B)
    G = np.zeros((12, 6))
    for j, (row, sig) in enumerate(zip((3, 4, 5, 9, 10, 11), (0.07,) * 3 + (0.13,) * 3)):  # velocity, body rate
        G[row, j] = sig
    np.testing.assert_array_equal(m.A_sigma, G)


def test_the_inertia_vector_is_in_body_axis_order():
    """(J_x, J_y, J_z): the rigid body's aleatoric torque scales each axis by its own inertia (the defaults have
    J_x = J_y, which hides a swap)."""
    np.testing.assert_array_equal(UAVConfig(J_x=0.011, J_y=0.012, J_z=0.021).inertia, [0.011, 0.012, 0.021])


def test_state_groups_name_the_entries_of_the_state_layout():
    """x = (p, v, eta, omega): the named groups (used by the rho estimates) are the layout's slices."""
    for group, sl in (("position", POSITION), ("velocity", VELOCITY), ("attitude", EULER), ("rates", RATES)):
        assert STATE_GROUPS[group] == tuple(range(12))[sl], group
        assert [STATE_NAMES[i] for i in STATE_GROUPS[group]] == list(STATE_NAMES[sl]), group
    assert STATE_GROUPS["full"] == tuple(range(12))
    assert [STATE_NAMES[i] for i in REFERENCE_STATE_INDEX] == ["p_x", "p_y", "p_z", "psi"]


def test_closed_loop_is_hurwitz_and_euler_is_schur(model):
    assert np.linalg.eigvals(model.A_mu).real.max() < 0
    assert max(abs(np.linalg.eigvals(model.A))) < 1


def test_lqr_gain_equals_independent_riccati_solution(model):
    # the paper's weights (Section IV): Q = diag(10, 10, 100, 0, 0, 0, 0, 0, 10, 0, 0, 0), R = diag(1, 0.1, 0.1, 0.1)
    np.testing.assert_array_equal(model.Q, np.diag([10.0, 10, 100, 0, 0, 0, 0, 0, 10, 0, 0, 0]))
    np.testing.assert_array_equal(model.R, np.diag([1.0, 0.1, 0.1, 0.1]))
    P = scipy.linalg.solve_continuous_are(model.A_q, model.B_q, model.Q, model.R)
    K = np.linalg.solve(model.R, model.B_q.T @ P)
    np.testing.assert_allclose(model.K, K, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(model.L, model.K @ model.S)
    np.testing.assert_allclose(model.A_mu, model.A_q - model.B_q @ model.K)
    np.testing.assert_allclose(model.B_c, model.B_q @ model.L)


def test_reference_is_the_closed_loop_equilibrium(model, rng):
    d = rng.normal(size=4)
    x_eq = model.S @ d
    np.testing.assert_allclose(model.A_mu @ x_eq + model.B_c @ d, 0.0, atol=1e-12)
    np.testing.assert_allclose(model.A @ x_eq + model.B @ d, x_eq, atol=1e-12)
    # ... and it is the state at the reference: position d[:3] and yaw d[3], at rest (x = -S d would be an
    # equilibrium of its own gains too). The closed loop settles there from anywhere: -A_mu^-1 B_c = S.
    expected = np.zeros(12)
    expected[[0, 1, 2, 8]] = d
    np.testing.assert_array_equal(x_eq, expected)
    np.testing.assert_allclose(-np.linalg.solve(model.A_mu, model.B_c), model.S, rtol=0, atol=1e-9)


def test_euler_discretization(model):
    np.testing.assert_array_equal(model.A, np.eye(12) + model.A_mu * 0.01)
    np.testing.assert_array_equal(model.B, model.B_c * 0.01)


def test_changing_psi0_or_inertia_recomputes_everything():
    base = UAVModel()
    other = UAVModel(UAVConfig(psi_0=0.5, J_x=0.02))
    assert other.B_q[9, 1] == pytest.approx(50.0)
    assert other.A_q[3, 6] == pytest.approx(math.sin(0.5) * 9.81)
    for name in ("K", "L", "A_mu", "B_c", "A", "B", "A_p", "B_p"):
        assert not np.allclose(getattr(base, name), getattr(other, name)), name
    assert np.linalg.eigvals(other.A_mu).real.max() < 0


def test_planner_rate_model_reproduces_ten_fine_steps(model, rng):
    n = 7
    x = rng.normal(scale=0.3, size=(n, 12))
    d = rng.normal(scale=0.5, size=(n, 4))
    a = rng.normal(scale=0.1, size=(n, 4))
    plant = LinearPlant.nominal_deterministic(model, n)
    plant.reset(x)
    for _ in range(model.timing.steps_per_planner):
        xk = plant.step(d + a)[-1]
    s = np.hstack([x, d])
    s_next = s @ model.A_p.T + a @ model.B_p.T
    np.testing.assert_allclose(s_next[:, :12], xk, rtol=1e-13, atol=1e-14)
    np.testing.assert_array_equal(s_next[:, 12:], d + a)


def test_planner_rate_model_for_other_periods():
    m = UAVModel(timing=TimingConfig(dt=0.005, planner_period=0.05, horizon=1.0))
    assert m.timing.steps_per_planner == 10
    A_n = np.linalg.matrix_power(m.A, 10)
    np.testing.assert_allclose(m.A_p[:12, :12], A_n, rtol=1e-12)
    np.testing.assert_allclose(m.B_p[:12], sum(np.linalg.matrix_power(m.A, i) for i in range(10)) @ m.B, rtol=1e-12)


def test_model_dict_is_json_ready(model):
    import json

    d = json.loads(json.dumps(model.to_dict(), default=str))
    assert set(d["matrices"]) >= {"A_q", "B_q", "K", "L", "A_mu", "B_c", "A_sigma", "A", "B", "A_p", "B_p"}
    assert d["eigenvalues"]["A_spectral_radius"] < 1


def test_the_model_s_matrices_are_read_only(model):
    """The matrices are computed once and shared by every plant and planner: writing into one is an error, not a
    silent change of the model everyone else uses."""
    for name in ("A_q", "B_q", "K", "S", "L", "A_mu", "B_c", "A_sigma", "A", "B", "A_p", "B_p"):
        with pytest.raises(ValueError, match="read-only"):
            getattr(model, name)[0, 0] = 1.0


def test_the_model_dict_lists_A_mu_s_eigenvalues_by_real_then_imaginary_part(model):
    ev = model.to_dict()["eigenvalues"]["A_mu"]
    assert ev == sorted(ev)  # (real, imag) pairs, in lexicographic order
    assert any(im != 0 for _, im in ev)  # complex pairs: the order by imaginary part alone would differ
    np.testing.assert_allclose([complex(re, im) for re, im in ev],
                               sorted(np.linalg.eigvals(model.A_mu), key=lambda z: (z.real, z.imag)), rtol=1e-12)


def test_the_model_dict_s_spectral_radius_is_that_of_the_euler_step(model):
    """A = I + A_mu dt has the eigenvalues 1 + lambda dt: the reported radius is the largest |1 + lambda dt| (the
    slowest mode of eq. 2), not any other eigenvalue's modulus."""
    ev = model.to_dict()["eigenvalues"]
    radius = max(abs(1 + complex(re, im) * model.dt) for re, im in ev["A_mu"])
    assert ev["A_spectral_radius"] == pytest.approx(radius, rel=1e-12)
    assert 0.9 < ev["A_spectral_radius"] < 1  # Schur; the paper's model's slowest mode has |1 + lambda dt| ~ 0.978
