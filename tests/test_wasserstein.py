"""The exact empirical W2 estimator: exact on cases with a known optimal plan, and against the Gaussian closed form."""

import numpy as np
import pytest
import scipy.linalg
from scipy.optimize import linear_sum_assignment

from drsil_mj.evaluation.wasserstein import empirical_w2, gaussian_w2

# Two Gaussians whose covariances do not commute (so the closed form's matrix square roots matter).
M1, M2 = np.array([0.0, 0.0]), np.array([0.3, -0.1])
S1 = np.array([[0.04, 0.01], [0.01, 0.02]])
S2 = np.array([[0.09, -0.02], [-0.02, 0.03]])


def test_gaussian_closed_form_special_cases():
    assert gaussian_w2([0, 0], S1, [0.3, -0.4], S1) == pytest.approx(0.5, rel=1e-9)  # pure translation
    # Scalars: W2 = sqrt((m1 - m2)^2 + (s1 - s2)^2).
    assert gaussian_w2([1.0], np.array([[4.0]]), [0.0], np.array([[1.0]])) == pytest.approx(np.sqrt(2.0))
    # the same with neither mean at the origin: the distance is that of their difference, not of their sum
    assert gaussian_w2([1.0, 2.0], S1, [1.3, 1.6], S1) == pytest.approx(0.5, rel=1e-9)
    assert gaussian_w2([3.0], np.array([[4.0]]), [2.0], np.array([[1.0]])) == pytest.approx(np.sqrt(2.0))


def test_a_gaussian_is_at_distance_zero_from_itself():
    """tr(S + S - 2 (S^1/2 S S^1/2)^1/2) is 0 only to rounding, and for these random covariances it rounds below
    0 (by 4e-16 to 3e-13, measured): the distance is 0 to sqrt(3e-13) ~ 5e-7, never the NaN of a negative root."""
    rng = np.random.default_rng(0)
    for _ in range(10):
        A, m = rng.normal(size=(3, 3)), rng.normal(size=3)
        assert gaussian_w2(m, A @ A.T, m, A @ A.T) == pytest.approx(0.0, abs=1e-5)


def test_gaussian_closed_form_equals_the_cost_of_the_optimal_map():
    """Non-commuting covariances: the optimal map x -> m2 + T (x - m1), T = S1^-1/2 (S1^1/2 S2 S1^1/2)^1/2 S1^-1/2,
    pushes N(m1, S1) onto N(m2, S2) (T S1 T = S2) at cost ||m1 - m2||^2 + tr S1 + tr S2 - 2 tr(T S1)."""
    assert not np.allclose(S1 @ S2, S2 @ S1)
    r1 = scipy.linalg.sqrtm(S1).real
    r1_inv = np.linalg.inv(r1)
    T = r1_inv @ scipy.linalg.sqrtm(r1 @ S2 @ r1).real @ r1_inv
    np.testing.assert_allclose(T @ S1 @ T, S2, atol=1e-14)
    cost = np.sum((M1 - M2) ** 2) + np.trace(S1) + np.trace(S2) - 2 * np.trace(T @ S1)
    assert gaussian_w2(M1, S1, M2, S2) == pytest.approx(np.sqrt(cost), rel=1e-12)
    # and the commuting simplification sqrt(S1) - sqrt(S2) does not hold here (differs in the 3rd digit)
    commuting = np.sqrt(np.sum((M1 - M2) ** 2) + np.sum((r1 - scipy.linalg.sqrtm(S2).real) ** 2))
    assert abs(commuting - gaussian_w2(M1, S1, M2, S2)) > 5e-4


def test_empirical_estimate_is_exact_where_the_optimal_plan_is_known():
    rng = np.random.default_rng(3)
    # 1-D: the monotone rearrangement is optimal, W2^2 = mean((sort X - sort Y)^2).
    x, y = rng.normal(size=300), rng.normal(0.5, 2.0, size=300)
    exact = np.sqrt(np.mean((np.sort(x) - np.sort(y)) ** 2))
    assert empirical_w2(x[:, None], y[:, None]) == pytest.approx(exact, rel=1e-12)
    # Equal sample sizes in any dimension: an optimal plan is a permutation (Birkhoff), found by the
    # Hungarian algorithm on the squared distances.
    X, Y = rng.normal(size=(120, 3)), rng.normal(size=(120, 3)) * [1.0, 2.0, 0.5] + 0.3
    cost = ((X[:, None] - Y[None]) ** 2).sum(-1)
    rows, cols = linear_sum_assignment(cost)
    assert empirical_w2(X, Y) == pytest.approx(np.sqrt(cost[rows, cols].mean()), rel=1e-12)
    # Unequal sizes: each point of X split evenly over two copies of itself in Y costs nothing (the
    # squared cost is zero to rounding, ~1e-16, so its square root to ~1e-8).
    assert empirical_w2(X, np.vstack([X, X])) == pytest.approx(0.0, abs=1e-7)


def test_empirical_estimate_matches_closed_form_within_sampling_error():
    rng = np.random.default_rng(0)
    ref = gaussian_w2(M1, S1, M2, S2)  # 0.348
    n = 1000
    est = empirical_w2(rng.multivariate_normal(M1, S1, n), rng.multivariate_normal(M2, S2, n))
    # Sampling error of the estimate at n = 1000, measured over 40 seeds: standard deviation 0.0104,
    # bias +0.002 (the largest error of the 40 was 0.031). 4 standard deviations:
    assert abs(est - ref) <= 0.042, (est, ref)


def test_identical_samples_and_translation_are_exact():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(50, 3))
    assert empirical_w2(X, X) == pytest.approx(0.0, abs=1e-12)
    shift = np.array([0.1, -0.2, 0.3])
    assert empirical_w2(X, X + shift) == pytest.approx(np.linalg.norm(shift), rel=1e-9)


def test_bad_inputs_and_unconverged_solver():
    with pytest.raises(ValueError, match="same d"):
        empirical_w2(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite"):
        empirical_w2(np.full((3, 2), np.nan), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="finite"):  # in either sample (the solver calls it infeasible)
        empirical_w2(np.zeros((3, 2)), np.array([[0.0, 0.0], [np.inf, 0.0], [0.0, 0.0]]))
    rng = np.random.default_rng(2)
    with pytest.raises(RuntimeError, match="optimality"):
        empirical_w2(rng.normal(size=(200, 2)), rng.normal(size=(200, 2)), num_itermax=5)
